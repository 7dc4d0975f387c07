"""The experiment engine's overhead: the same trials on Ray Tune (``sb3-bcqq experiment run``) and in a plain
``multiprocessing`` pool, same number of workers, in one run.

    python scripts/bench_engine.py [--trials 8] [--steps 5000] [--workers 2] [--out /tmp/bench_engine]

The trials: the quantum agent on noisy-expert CartPole data (50 transitions), evaluated every 1,000 steps on 10
episodes; ``--trials`` of them (datasets x seeds). Both runs write every checkpoint and row, so they do the same work;
the wall times include starting the workers (and Ray). Prints both times and their ratio.
"""

from __future__ import annotations

import argparse
import pathlib
import shutil
import time

import yaml

from sb3_bcqq.experiments.runner import run_experiment, run_in_process_pool


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=8)
    parser.add_argument("--steps", type=int, default=5000)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", type=pathlib.Path, default=pathlib.Path("/tmp/bench_engine"))
    args = parser.parse_args()
    seeds = list(range(args.trials // 2)) if args.trials % 2 == 0 else list(range(args.trials))
    datasets = [0, 1] if args.trials % 2 == 0 else [0]
    spec = dict(
        name="engine-overhead",
        env="CartPole-v1",
        datasets=dict(kind="noisy_expert", size=[50], epsilon=0.1, seeds=datasets),
        agents=dict(vqc=dict(policy="VQCPolicy", learning_rate=0.001, policy_kwargs=dict(angle_scaling="cartpole"))),
        seeds=seeds,
        steps=args.steps,
        evaluation=dict(every=1000, episodes=10, seed=1000),
    )
    shutil.rmtree(args.out, ignore_errors=True)
    args.out.mkdir(parents=True)
    path = args.out / "spec.yml"
    path.write_text(yaml.safe_dump(spec))
    # the datasets once, outside both timings (both runs read the same cache)
    from sb3_bcqq.experiments.datasets import load_dataset

    for d in datasets:
        load_dataset(dict(kind="noisy_expert", size=50, epsilon=0.1, seed=d), "CartPole-v1", args.out / "cache")
    times = {}
    for name in ("pool", "ray"):
        out = args.out / name
        out.mkdir()
        shutil.copytree(args.out / "cache", out / "datasets")
        start = time.perf_counter()
        if name == "ray":
            summary = run_experiment(path, out, workers=args.workers, verbose=0, report=False)
        else:
            summary = run_in_process_pool(path, out, workers=args.workers)
        times[name] = time.perf_counter() - start
        print(
            f"{name:5s}: {summary.trials} trials of {args.steps} steps on {args.workers} workers in {times[name]:.1f} s",
            flush=True,
        )
    print(f"Ray Tune / process pool: {times['ray'] / times['pool']:.3f}x")


if __name__ == "__main__":
    main()
