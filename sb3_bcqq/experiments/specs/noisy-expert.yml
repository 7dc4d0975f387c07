name: noisy-expert
description: >
  The paper's noisy-expert experiment (its Fig. 6): the first N transitions of the CartPole expert with epsilon 0.1,
  the quantum agent (VQC cyclic DRU, 42x2 parameters) against MLPs with two hidden layers of 4, 18, 50 and 100 nodes;
  no early stopping. Every agent uses AMSGrad; the quantum agent's settings were chosen with noisy-expert-tuning.yml
  on other datasets (seeds 100-104); ten datasets for the quantum agent and the MLP of its size, five for the others.
env: CartPole-v1
datasets: {kind: noisy_expert, size: [25, 50, 100], epsilon: 0.1, seeds: [0, 1, 2, 3, 4, 5, 6, 7, 8, 9]}
agents:
  vqc:
    policy: VQCPolicy
    learning_rate: 0.001
    policy_kwargs: {angle_scaling: cartpole, optimizer_kwargs: {amsgrad: true}}
  mlp4:
    policy: MlpPolicy
    learning_rate: 0.0003
    policy_kwargs: {net_arch: [4, 4], optimizer_kwargs: {amsgrad: true}}
  mlp18:
    policy: MlpPolicy
    learning_rate: 0.0003
    policy_kwargs: {net_arch: [18, 18], optimizer_kwargs: {amsgrad: true}}
    dataset_seeds: [0, 1, 2, 3, 4]
  mlp50:
    policy: MlpPolicy
    learning_rate: 0.0003
    policy_kwargs: {net_arch: [50, 50], optimizer_kwargs: {amsgrad: true}}
    dataset_seeds: [0, 1, 2, 3, 4]
  mlp100:
    policy: MlpPolicy
    learning_rate: 0.0003
    policy_kwargs: {net_arch: [100, 100], optimizer_kwargs: {amsgrad: true}}
    dataset_seeds: [0, 1, 2, 3, 4]
seeds: [0, 1, 2]
steps: 60000
evaluation: {every: 1000, episodes: 10, seed: 1000}
