name: noisy-expert-25-stopping
description: >
  The quantum agent of noisy-expert.yml on its 25-transition datasets (seeds 0-9, three training seeds, 60,000
  steps) with the paper's early stopping (stop at the first evaluation whose ten episodes all reach 500), tried first
  on the tuning datasets (noisy-expert-tuning-25-stopping.yml). The stopped (or last) model is scored on a held-out
  test of 100 episodes from reset seeds 2000-2099, which neither the evaluations nor the stopping rule see.
env: CartPole-v1
datasets: {kind: noisy_expert, size: [25], epsilon: 0.1, seeds: [0, 1, 2, 3, 4, 5, 6, 7, 8, 9]}
agents:
  vqc:
    policy: VQCPolicy
    learning_rate: 0.001
    policy_kwargs: {angle_scaling: cartpole, optimizer_kwargs: {amsgrad: true}}
seeds: [0, 1, 2]
steps: 60000
evaluation: {every: 1000, episodes: 10, seed: 1000, test: {episodes: 100, seed: 2000}}
early_stopping: {rule: paper}
