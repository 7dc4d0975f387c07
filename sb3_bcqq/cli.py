"""Command line: ``python -m sb3_bcqq {collect,train,evaluate,demo}`` (also ``sb3-bcqq``)."""

from __future__ import annotations

import argparse
import pathlib
import sys
import time

import numpy as np
import torch as th

from sb3_bcqq.bcqq import BCQQ
from sb3_bcqq.data import CartPoleExpert, collect_transitions, load_npz, save_npz
from sb3_bcqq.evaluation import evaluate_seeded


def _load_data(path: str):
    p = pathlib.Path(path)
    if not p.exists():
        raise SystemExit(f"error: no dataset at {p}; make one with `python -m sb3_bcqq collect --out {p}`")
    if p.suffix == ".npz":
        return load_npz(p)
    from stable_baselines3.common.save_util import load_from_pkl

    return load_from_pkl(p)


def _behaviour(name: str, env_id: str):
    if name == "random":
        return "random"
    if name == "expert":
        if env_id != "CartPole-v1":
            raise SystemExit("error: the built-in expert is for CartPole-v1; use --policy random or a saved SB3 model")
        return CartPoleExpert()
    from stable_baselines3.common.base_class import BaseAlgorithm  # an SB3 model .zip

    for cls in BaseAlgorithm.__subclasses__():
        try:
            return cls.load(name)
        except Exception:
            continue
    raise SystemExit(f"error: --policy must be 'random', 'expert' or a loadable SB3 model .zip, got {name!r}")


def cmd_collect(args: argparse.Namespace) -> None:
    buffer = collect_transitions(args.env, args.n, _behaviour(args.policy, args.env), args.epsilon, args.seed)
    out = pathlib.Path(args.out)
    if out.suffix == ".npz":
        save_npz(buffer, out)
    else:
        from stable_baselines3.common.save_util import save_to_pkl

        save_to_pkl(out, buffer)
    print(f"saved {args.n} transitions of {args.env} ({args.policy}, epsilon={args.epsilon}, seed={args.seed}) to {out}")


def _train(buffer, args: argparse.Namespace) -> BCQQ:
    policy_kwargs: dict = {}
    if args.policy == "VQCPolicy":
        policy_kwargs = dict(vqc_kwargs=dict(gradient_method=args.gradient_method))
    if args.amsgrad:
        policy_kwargs["optimizer_kwargs"] = dict(amsgrad=True)
    model = BCQQ(
        args.policy,
        None,
        replay_buffer=buffer,
        learning_rate=args.lr,
        threshold=args.threshold,
        seed=args.seed,
        device="cpu",
        policy_kwargs=policy_kwargs,
        verbose=0,
    )
    model.learn(args.steps, progress_bar=args.progress, log_interval=0)
    return model


def cmd_train(args: argparse.Namespace) -> None:
    model = _train(_load_data(args.data), args)
    model.save(args.out)
    print(f"saved the model to {args.out}")


def cmd_evaluate(args: argparse.Namespace) -> None:
    model = BCQQ.load(args.model, device="cpu")
    returns = evaluate_seeded(model, args.env, args.episodes, args.seed)
    print(
        f"{args.episodes} episodes (seeds {args.seed}..{args.seed + args.episodes - 1}): mean {returns.mean():.1f} "
        f"+- {returns.std():.1f}, min {returns.min():.0f}, max {returns.max():.0f}"
    )


def cmd_demo(args: argparse.Namespace) -> None:
    th.set_num_threads(max(1, min(2, th.get_num_threads())))
    env_id = "CartPole-v1"
    print(f"1/3 collecting {args.n} random-policy transitions of {env_id} (seed {args.seed})")
    buffer = collect_transitions(env_id, args.n, "random", seed=args.seed)
    print(
        f"2/3 training BCQQ {args.policy} for {args.steps} gradient steps (lr {args.lr}, batch 32, threshold {args.threshold})"
    )
    start = time.perf_counter()
    model = _train(buffer, args)
    seconds = time.perf_counter() - start
    print("3/3 evaluating on 10 seeded episodes (seeds 1000..1009)")
    trained = evaluate_seeded(model, env_id, 10, seed=1000)
    rng = np.random.default_rng(0)
    random_returns = evaluate_seeded(lambda o: int(rng.integers(2)), env_id, 10, seed=1000)
    model.save(args.out)
    params = sum(p.numel() for p in model.q_net.parameters()), sum(p.numel() for p in model.generator.parameters())
    print()
    print("| agent | parameters | mean return (10 episodes) | min | max |")
    print("|---|---|---|---|---|")
    print(f"| random policy | - | {random_returns.mean():.1f} | {random_returns.min():.0f} | {random_returns.max():.0f} |")
    print(
        f"| BCQQ {args.policy} | {params[0]}+{params[1]} | {trained.mean():.1f} | {trained.min():.0f} | {trained.max():.0f} |"
    )
    print()
    print(f"trained in {seconds:.0f} s; model saved to {args.out} (reload with BCQQ.load('{args.out}'))")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="sb3-bcqq", description="Offline discrete BCQ with VQCs (BCQQ)")
    parser.add_argument(
        "--threads",
        type=int,
        default=1,
        help="torch intra-op threads (default 1: these networks are too small to gain from more, and extra threads "
        "spin badly on a busy machine)",
    )
    sub = parser.add_subparsers(dest="command", required=True)

    def training_args(p: argparse.ArgumentParser, steps: int, policy: str) -> None:
        p.add_argument("--policy", default=policy, choices=["MlpPolicy", "VQCPolicy"])
        p.add_argument("--steps", type=int, default=steps, help="gradient steps")
        p.add_argument("--lr", type=float, default=0.01)
        p.add_argument("--threshold", type=float, default=0.3)
        p.add_argument("--gradient-method", default="backprop", choices=["backprop", "parameter-shift", "spsa"])
        p.add_argument("--amsgrad", action="store_true")
        p.add_argument("--seed", type=int, default=0)
        p.add_argument("--progress", action="store_true", help="show a progress bar")

    p = sub.add_parser("collect", help="collect a dataset")
    p.add_argument("--env", default="CartPole-v1")
    p.add_argument("--n", type=int, default=100, help="number of transitions")
    p.add_argument("--policy", default="random", help="'random', 'expert' (CartPole-v1) or an SB3 model .zip")
    p.add_argument("--epsilon", type=float, default=0.0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="data.npz", help=".npz (documented format) or .pkl (SB3 ReplayBuffer)")
    p.set_defaults(func=cmd_collect)

    p = sub.add_parser("train", help="train BCQQ on a dataset")
    p.add_argument("--data", required=True)
    p.add_argument("--out", default="bcqq_model.zip")
    training_args(p, 5000, "VQCPolicy")
    p.set_defaults(func=cmd_train)

    p = sub.add_parser("evaluate", help="evaluate a saved model on seeded episodes")
    p.add_argument("--model", required=True)
    p.add_argument("--env", default="CartPole-v1")
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--seed", type=int, default=1000)
    p.set_defaults(func=cmd_evaluate)

    p = sub.add_parser("demo", help="end-to-end demo: 100 random CartPole transitions -> BCQQ -> evaluation")
    p.add_argument("--n", type=int, default=100)
    p.add_argument("--out", default="bcqq_demo.zip")
    training_args(p, 5000, "VQCPolicy")
    p.set_defaults(func=cmd_demo)
    return parser


def main(argv: list[str] | None = None) -> None:
    args = build_parser().parse_args(argv)
    if args.threads < 1:
        raise SystemExit(f"--threads must be >= 1, got {args.threads}")
    th.set_num_threads(args.threads)
    args.func(args)


if __name__ == "__main__":
    main(sys.argv[1:])
