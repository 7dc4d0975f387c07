name: noisy-expert-tuning-25
description: >
  The smallest noisy-expert buffer, where the quantum agent is weakest: the BCQ threshold searched on the tuning
  datasets (dataset seeds 100-104, never used by noisy-expert.yml), with the settings noisy-expert-tuning.yml chose
  (cartpole angle scaling, learning rate 0.001, polyak tau 0.005, AMSGrad); two training seeds.
env: CartPole-v1
datasets: {kind: noisy_expert, size: [25], epsilon: 0.1, seeds: [100, 101, 102, 103, 104]}
agents:
  vqc:
    policy: VQCPolicy
    learning_rate: 0.001
    policy_kwargs: {angle_scaling: cartpole, optimizer_kwargs: {amsgrad: true}}
search:
  grid:
    threshold: [0.1, 0.3, 0.5, 0.8]
seeds: [0, 1]
steps: 40000
evaluation: {every: 2000, episodes: 10, seed: 1000}
