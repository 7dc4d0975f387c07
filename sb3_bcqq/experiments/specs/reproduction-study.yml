name: reproduction-study
description: >
  The quantum agent of Table I on 100 random transitions, the paper's configuration changed one choice at a time
  (the authors' code: all of its choices at once), three datasets x three seeds, 25,000 steps, the paper's early
  stopping.
env: CartPole-v1
datasets: {kind: random, size: [100], seeds: [0, 1, 2]}
agents:
  paper:
    policy: VQCPolicy
    learning_rate: 0.01
    policy_kwargs: {angle_scaling: minmax, vqc_kwargs: {gradient_method: spsa}, optimizer_kwargs: {amsgrad: true}}
  authors:
    policy: VQCPolicy
    learning_rate: 0.0003
    target_action_state: current
    spsa_fixed_directions: true
    policy_kwargs:
      angle_scaling: cartpole
      output_lr_scale: 1.6667
      vqc_kwargs: {gradient_method: spsa, output_scaling: shared}
      optimizer_kwargs: {amsgrad: true}
  no_constraint:
    policy: VQCPolicy
    learning_rate: 0.01
    threshold: 0.0
    policy_kwargs: {angle_scaling: minmax, vqc_kwargs: {gradient_method: spsa}, optimizer_kwargs: {amsgrad: true}}
  exact_adam:
    policy: VQCPolicy
    learning_rate: 0.01
    policy_kwargs: {angle_scaling: minmax}
  output_lr_x10:
    policy: VQCPolicy
    learning_rate: 0.01
    policy_kwargs: {angle_scaling: minmax, output_lr_scale: 10, vqc_kwargs: {gradient_method: spsa}, optimizer_kwargs: {amsgrad: true}}
  cartpole_scaling:
    policy: VQCPolicy
    learning_rate: 0.01
    policy_kwargs: {angle_scaling: cartpole, vqc_kwargs: {gradient_method: spsa}, optimizer_kwargs: {amsgrad: true}}
  fitted_scaling:
    policy: VQCPolicy
    learning_rate: 0.01
    policy_kwargs: {angle_scaling: fitted, vqc_kwargs: {gradient_method: spsa}, optimizer_kwargs: {amsgrad: true}}
  generator_l2:
    policy: VQCPolicy
    learning_rate: 0.01
    generator_l2: 0.01
    policy_kwargs: {angle_scaling: minmax, vqc_kwargs: {gradient_method: spsa}, optimizer_kwargs: {amsgrad: true}}
  exact_cartpole:
    policy: VQCPolicy
    learning_rate: 0.001
    policy_kwargs: {angle_scaling: cartpole}
  hard_target:
    policy: VQCPolicy
    learning_rate: 0.01
    tau: 1.0
    target_update_interval: 100
    policy_kwargs: {angle_scaling: minmax, vqc_kwargs: {gradient_method: spsa}, optimizer_kwargs: {amsgrad: true}}
seeds: [0, 1, 2]
steps: 25000
evaluation: {every: 500, episodes: 10, seed: 1000}
early_stopping: {rule: paper, threshold: 500}
