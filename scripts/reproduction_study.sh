#!/usr/bin/env bash
# The reproduction study of issue 4: the quantum agent on 100 random CartPole-v1 transitions (3 seeds, 25,000 steps,
# both stopping protocols), the paper's configuration changed one choice at a time. Results land next to Table I in
# results/random_buffers (variant column); `python scripts/paper_random_buffers.py --table-only` prints them all.
set -euo pipefail
cd "$(dirname "$0")/.."
run() { python scripts/paper_random_buffers.py --out results/random_buffers --agents vqc --buffers 100 --quiet "$@"; }
# the authors' code: its defects and choices together (a' from s, frozen SPSA directions, one shared output scale,
# the CartPole angle scaling, AMSGrad 3e-4 with 5e-4 for the output scale)
run --variant authors --lrs 0.0003 --option target_action_state='"current"' --option spsa_fixed_directions=true \
    --option output_scaling='"shared"' --option angle_scaling='"cartpole"' --option output_lr_scale=1.6667
run --variant no_constraint --option threshold=0
run --variant exact_adam --option gradient_method='"backprop"' --option amsgrad=false
run --variant output_lr_x10 --option output_lr_scale=10
run --variant cartpole_scaling --option angle_scaling='"cartpole"'
run --variant arctan_scaling --option angle_scaling='"arctan"'
run --variant generator_l2 --option generator_l2=0.01
# the set-up that learns from noisy-expert data (exact gradients, Adam 0.001, CartPole scaling), on random data
run --variant exact_cartpole --lrs 0.001 --option gradient_method='"backprop"' --option amsgrad=false \
    --option angle_scaling='"cartpole"'
# the target update: a hard copy every 100 steps instead of polyak 0.005 every step
run --variant hard_target --option tau=1 --option target_update_interval=100
