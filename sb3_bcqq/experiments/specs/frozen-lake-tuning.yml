name: frozen-lake-tuning
description: >
  An env with Discrete observations (FrozenLake-v1, slippery, 16 states seen one-hot): settings of the quantum agent
  and of MLPs tried on 1,000 random-policy transitions of the tuning datasets (seeds 100-102), one training seed, 5,000
  steps, 100 evaluation episodes. frozen-lake.yml reports the chosen ones on other datasets.
env: FrozenLake-v1
datasets: {kind: random, size: [1000], seeds: [100, 101, 102]}
agents:
  mlp256: {policy: MlpPolicy, learning_rate: 0.0003}
  mlp16: {policy: MlpPolicy, learning_rate: 0.003, policy_kwargs: {net_arch: [16, 16]}}
  mlp4: {policy: MlpPolicy, learning_rate: 0.003, policy_kwargs: {net_arch: [4, 4]}}
  vqc4:
    policy: VQCPolicy
    learning_rate: 0.003
    policy_kwargs: {vqc_kwargs: {n_qubits: 4}, optimizer_kwargs: {amsgrad: true}}
  vqc4_deep:
    policy: VQCPolicy
    learning_rate: 0.01
    policy_kwargs: {vqc_kwargs: {n_qubits: 4, n_layers: 10}, optimizer_kwargs: {amsgrad: true}}
  vqc8:
    policy: VQCPolicy
    learning_rate: 0.003
    policy_kwargs: {vqc_kwargs: {n_qubits: 8}, optimizer_kwargs: {amsgrad: true}}
  vqc8_lr01:
    policy: VQCPolicy
    learning_rate: 0.01
    policy_kwargs: {vqc_kwargs: {n_qubits: 8}, optimizer_kwargs: {amsgrad: true}}
seeds: [0]
steps: 5000
evaluation: {every: 1000, episodes: 100, seed: 1000}
