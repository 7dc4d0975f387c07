name: noisy-expert-short
description: >
  The noisy-expert experiment at laptop size: the settings of noisy-expert.yml (the paper's Fig. 6: the first N
  transitions of the CartPole expert with epsilon 0.1, the quantum agent against MLPs of 4, 18, 50 and 100 nodes,
  AMSGrad, no early stopping) on five datasets and one training seed per agent, 75 trials in all.
env: CartPole-v1
datasets: {kind: noisy_expert, size: [25, 50, 100], epsilon: 0.1, seeds: [0, 1, 2, 3, 4]}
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
  mlp50:
    policy: MlpPolicy
    learning_rate: 0.0003
    policy_kwargs: {net_arch: [50, 50], optimizer_kwargs: {amsgrad: true}}
  mlp100:
    policy: MlpPolicy
    learning_rate: 0.0003
    policy_kwargs: {net_arch: [100, 100], optimizer_kwargs: {amsgrad: true}}
seeds: [0]
steps: 60000
evaluation: {every: 1000, episodes: 10, seed: 1000}
