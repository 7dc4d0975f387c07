name: noisy-expert-25-huber
description: >
  The quantum agent of noisy-expert.yml on its 25-transition datasets (seeds 0-9, three training seeds, 60,000 steps)
  with the Huber Q loss, the best-scoring setting of noisy-expert-tuning-25-loss.yml on the tuning datasets (seeds
  100-104): whether its gain there holds on the reported datasets.
env: CartPole-v1
datasets: {kind: noisy_expert, size: [25], epsilon: 0.1, seeds: [0, 1, 2, 3, 4, 5, 6, 7, 8, 9]}
agents:
  vqc_huber:
    policy: VQCPolicy
    learning_rate: 0.001
    loss: huber
    policy_kwargs: {angle_scaling: cartpole, optimizer_kwargs: {amsgrad: true}}
seeds: [0, 1, 2]
steps: 60000
evaluation: {every: 1000, episodes: 10, seed: 1000}
