name: noisy-expert-tuning-25-stopping
description: >
  The quantum agent of noisy-expert.yml on the 25-transition tuning datasets (seeds 100-104, two training seeds,
  40,000 steps, as noisy-expert-tuning-25.yml) with the paper's early stopping: stop at the first evaluation whose ten
  episodes all reach 500. The stopped (or last) model is scored on a held-out test of 100 episodes from reset seeds
  2000-2099, which neither the evaluations nor the stopping rule see.
env: CartPole-v1
datasets: {kind: noisy_expert, size: [25], epsilon: 0.1, seeds: [100, 101, 102, 103, 104]}
agents:
  vqc:
    policy: VQCPolicy
    learning_rate: 0.001
    policy_kwargs: {angle_scaling: cartpole, optimizer_kwargs: {amsgrad: true}}
seeds: [0, 1]
steps: 40000
evaluation: {every: 1000, episodes: 10, seed: 1000, test: {episodes: 100, seed: 2000}}
early_stopping: {rule: paper}
