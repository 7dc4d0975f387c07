name: noisy-expert-tuning-25-loss
description: >
  The smallest noisy-expert buffer again, on the tuning datasets (dataset seeds 100-104, never used by
  noisy-expert.yml): the Q loss (the paper's mean squared TD error, or the Huber loss of SB3's DQN) and the
  generator's logit penalty (none, or Fujimoto's 0.01), with the settings noisy-expert-tuning.yml and
  noisy-expert-tuning-25.yml chose (cartpole angle scaling, learning rate 0.001, polyak tau 0.005, AMSGrad, BCQ
  threshold 0.3, 5 layers, batch 32); two training seeds.
env: CartPole-v1
datasets: {kind: noisy_expert, size: [25], epsilon: 0.1, seeds: [100, 101, 102, 103, 104]}
agents:
  vqc:
    policy: VQCPolicy
    learning_rate: 0.001
    threshold: 0.3
    policy_kwargs: {angle_scaling: cartpole, optimizer_kwargs: {amsgrad: true}}
search:
  grid:
    loss: [mse, huber]
    generator_l2: [0.0, 0.01]
seeds: [0, 1]
steps: 40000
evaluation: {every: 2000, episodes: 10, seed: 1000}
