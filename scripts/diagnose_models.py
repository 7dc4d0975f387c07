"""What a trained BCQQ agent does: Q-value scale, how often the batch constraint removes an action, how well the
generator fits the buffer's actions, and how often the greedy action agrees with the expert.

    python scripts/diagnose_models.py results/random-buffers/trials/vqc__default__n100__d0__s0/checkpoint/model.zip \
        [more.zip ...] --buffer results/random-buffers/datasets/random_n100_d0.npz

(the models and datasets of an experiment run, ``sb3-bcqq experiment run random-buffers --out results/random-buffers``).

Two sets of states: the buffer's, and 2,000 states visited by the CartPole expert (seed 5), i.e. states a good
policy reaches. On random data the behaviour policy is 50/50, so a generator that predicts the buffer's actions
much better than chance has memorised noise, and a constraint built on it removes actions at random.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch as th
from _common import script_parser

from sb3_bcqq import BCQQ, CartPoleExpert, collect_transitions, load_npz
from sb3_bcqq.bcqq.losses import allowed_actions
from sb3_bcqq.common.spaces import env_spaces, spaces_match
from sb3_bcqq.data import buffer_arrays


def main() -> None:
    parser = script_parser(__doc__)
    parser.add_argument("models", type=Path, nargs="+", help="saved BCQQ models (.zip)")
    parser.add_argument("--buffer", type=Path, required=True, help="the dataset they were trained on (.npz)")
    args = parser.parse_args()
    for path in [args.buffer, *args.models]:
        if not path.exists():
            parser.error(f"no file {path}")
    th.set_num_threads(1)
    buffer = load_npz(args.buffer)
    cartpole = env_spaces("CartPole-v1")
    if not spaces_match(buffer.observation_space, buffer.action_space, *cartpole):
        parser.error(f"{args.buffer} holds data of other spaces than CartPole-v1's: the diagnosis compares with its expert")
    models = [BCQQ.load(path, device="cpu") for path in args.models]
    for path, model in zip(args.models, models, strict=True):
        if not spaces_match(model.observation_space, model.action_space, *cartpole):
            parser.error(f"{path} is a model of other spaces than CartPole-v1's: the diagnosis compares with its expert")
    data = buffer_arrays(buffer)
    expert = CartPoleExpert()
    visited = buffer_arrays(collect_transitions("CartPole-v1", 2000, policy=expert, seed=5))["obs"]
    print(
        "| model | states | mean Q | mean abs(Q0 - Q1) | constraint removes an action | generator accuracy on buffer "
        "actions | greedy = expert |"
    )
    print("|---|---|---|---|---|---|---|")
    for path, model in zip(args.models, models, strict=True):
        policy = model.policy
        for label, obs in (("buffer", data["obs"]), ("expert-visited", visited)):
            x = th.as_tensor(obs, dtype=th.float32)
            with th.no_grad():
                q, logits = policy.q_net(x), policy.generator(x)
                greedy = policy.constrained_actions(x).numpy()
            masked = (~allowed_actions(logits, model.threshold)).any(dim=1).float().mean().item()
            fit = f"{(logits.argmax(1).numpy() == data['action']).mean():.2f}" if label == "buffer" else ""
            agree = np.mean(greedy == np.array([expert(o) for o in obs]))
            print(
                f"| {path.stem} | {label} | {q.mean().item():.3g} | {(q[:, 0] - q[:, 1]).abs().mean().item():.3g} "
                f"| {masked:.0%} | {fit} | {agree:.0%} |"
            )


if __name__ == "__main__":
    main()
