name: noisy-expert-tuning
description: >
  Settings of the quantum agent chosen on tuning datasets (dataset seeds 100-104, never used by noisy-expert.yml):
  the angle scaling, the learning rate and the target update rate, AMSGrad throughout; one training seed.
env: CartPole-v1
datasets: {kind: noisy_expert, size: [25, 50, 100], epsilon: 0.1, seeds: [100, 101, 102, 103, 104]}
agents:
  vqc:
    policy: VQCPolicy
    learning_rate: 0.001
    policy_kwargs: {angle_scaling: cartpole, optimizer_kwargs: {amsgrad: true}}
search:
  grid:
    policy_kwargs.angle_scaling: [cartpole, fitted]
    learning_rate: [0.001, 0.0003]
    tau: [0.005, 0.001]
seeds: [0]
steps: 40000
evaluation: {every: 2000, episodes: 10, seed: 1000}
