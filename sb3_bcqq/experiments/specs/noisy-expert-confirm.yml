name: noisy-expert-confirm
description: >
  A second look at the noisy-expert claims on data no earlier run has seen: the quantum agent and the MLP of its
  size with noisy-expert.yml's settings, on ten other datasets (seeds 20-29) and training seeds of their own (3-5), at
  the two sizes where the quantum agent solves CartPole across the reported datasets (50 and 100 transitions).
env: CartPole-v1
datasets: {kind: noisy_expert, size: [50, 100], epsilon: 0.1, seeds: [20, 21, 22, 23, 24, 25, 26, 27, 28, 29]}
agents:
  vqc:
    policy: VQCPolicy
    learning_rate: 0.001
    policy_kwargs: {angle_scaling: cartpole, optimizer_kwargs: {amsgrad: true}}
  mlp4:
    policy: MlpPolicy
    learning_rate: 0.0003
    policy_kwargs: {net_arch: [4, 4], optimizer_kwargs: {amsgrad: true}}
seeds: [3, 4, 5]
steps: 60000
evaluation: {every: 1000, episodes: 10, seed: 1000}
