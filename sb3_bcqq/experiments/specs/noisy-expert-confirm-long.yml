name: noisy-expert-confirm-long
description: >
  Whether the MLP of the quantum agent's size catches up with a longer budget: noisy-expert-confirm.yml's MLP 4x4 on
  its datasets (seeds 20-29, 50 and 100 transitions) and training seeds (3-5), trained for 120,000 steps instead of
  60,000.
  Training is deterministic, so its first 60,000 steps repeat that spec's runs evaluation for evaluation.
env: CartPole-v1
datasets: {kind: noisy_expert, size: [50, 100], epsilon: 0.1, seeds: [20, 21, 22, 23, 24, 25, 26, 27, 28, 29]}
agents:
  mlp4:
    policy: MlpPolicy
    learning_rate: 0.0003
    policy_kwargs: {net_arch: [4, 4], optimizer_kwargs: {amsgrad: true}}
seeds: [3, 4, 5]
steps: 120000
evaluation: {every: 1000, episodes: 10, seed: 1000}
