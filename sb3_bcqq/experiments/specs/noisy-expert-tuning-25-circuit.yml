name: noisy-expert-tuning-25-circuit
description: >
  The smallest noisy-expert buffer again, on the tuning datasets (dataset seeds 100-104, never used by
  noisy-expert.yml): the circuit depth (5 layers as in the paper, or 8) and the mini-batch size (32, or 64 transitions
  drawn from the 25), with the settings noisy-expert-tuning.yml and noisy-expert-tuning-25.yml chose (cartpole angle
  scaling, learning rate 0.001, polyak tau 0.005, AMSGrad, BCQ threshold 0.3); two training seeds.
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
    policy_kwargs.vqc_kwargs.n_layers: [5, 8]
    batch_size: [32, 64]
seeds: [0, 1]
steps: 40000
evaluation: {every: 2000, episodes: 10, seed: 1000}
