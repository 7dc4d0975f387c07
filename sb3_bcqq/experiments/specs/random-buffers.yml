name: random-buffers
description: >
  The paper's Table I: random-policy CartPole-v1 buffers of 1e2, 1e4 and 1e6 transitions; the quantum agent (VQC
  cyclic DRU, min-max angle scaling as in the algorithm box, SPSA with 32 directions and AMSGrad 0.01, at most 25,000
  steps) against MLPs 256x256 (67586x2 parameters) and 5x5 (67x2) with Adam 0.01 (at most 100,000 steps); the
  paper's early stopping (all ten validation episodes at 500), evaluated every 500 steps.
env: CartPole-v1
datasets:
  kind: random
  size: [100, 10000, 1000000]
  seeds: {100: [0, 1, 2, 3, 4], 10000: [0, 1, 2, 3, 4], 1000000: [0, 1, 2]}
agents:
  vqc:
    policy: VQCPolicy
    learning_rate: 0.01
    steps: 25000
    policy_kwargs:
      angle_scaling: minmax
      vqc_kwargs: {gradient_method: spsa}
      optimizer_kwargs: {amsgrad: true}
  mlp256:
    policy: MlpPolicy
    learning_rate: 0.01
    policy_kwargs: {net_arch: [256, 256]}
  mlp5:
    policy: MlpPolicy
    learning_rate: 0.01
    policy_kwargs: {net_arch: [5, 5]}
seeds: [0, 1, 2]
steps: 100000
evaluation: {every: 500, episodes: 10, seed: 1000}
early_stopping: {rule: paper, threshold: 500}
