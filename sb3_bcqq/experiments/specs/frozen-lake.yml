name: frozen-lake
description: >
  An env with Discrete observations (FrozenLake-v1, slippery, 16 states seen one-hot) from 1,000 random-policy
  transitions: the quantum agent with the best setting of frozen-lake-tuning.yml on its datasets (8 qubits, AMSGrad
  0.01) against an MLP of its size class (4x4) and the default MLP (256x256), on five other datasets with two training
  seeds each, 5,000 steps, 100 evaluation episodes. Solved: gymnasium's reward_threshold of the env (0.7).
env: FrozenLake-v1
datasets: {kind: random, size: [1000], seeds: [0, 1, 2, 3, 4]}
agents:
  vqc:
    policy: VQCPolicy
    learning_rate: 0.01
    policy_kwargs: {vqc_kwargs: {n_qubits: 8}, optimizer_kwargs: {amsgrad: true}}
  mlp4: {policy: MlpPolicy, learning_rate: 0.003, policy_kwargs: {net_arch: [4, 4]}}
  mlp256: {policy: MlpPolicy, learning_rate: 0.0003}
seeds: [0, 1]
steps: 5000
evaluation: {every: 1000, episodes: 100, seed: 1000}
