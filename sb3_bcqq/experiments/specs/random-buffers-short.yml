name: random-buffers-short
description: >
  Table I at laptop size: the settings of random-buffers.yml (random-policy CartPole-v1 buffers; the quantum agent
  with min-max scaling, SPSA and AMSGrad 0.01 against MLPs 256x256 and 5x5 with Adam 0.01; the paper's early
  stopping) on the 1e2 and 1e4 buffers only, five datasets each and one training seed per agent, 30 trials in all.
env: CartPole-v1
datasets:
  kind: random
  size: [100, 10000]
  seeds: [0, 1, 2, 3, 4]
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
seeds: [0]
steps: 100000
evaluation: {every: 500, episodes: 10, seed: 1000}
early_stopping: {rule: paper, threshold: 500}
