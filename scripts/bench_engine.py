"""The experiment engine's overhead: the same trials on Ray Tune (``sb3-bcqq experiment run``) and in a plain
``multiprocessing`` pool, same number of workers, in one run.

    python scripts/bench_engine.py [--trials 8] [--steps 5000] [--workers 2] [--rounds 3] [--out /tmp/bench_engine]

The trials: the quantum agent on noisy-expert CartPole data (50 transitions), evaluated every 1,000 steps on 10
episodes; ``--trials`` of them (datasets x seeds). Both runs write every checkpoint and row, so they do the same work.
Each side runs in a fresh interpreter, and its wall time includes importing Ray and starting it (or starting the
pool's workers). Every round runs the four sides pool, Ray Tune, Ray Tune, pool (an ABBA block) and its ratio is
Ray Tune's two times over the pool's two: a drift in the machine's load that is linear over the block, and any cost
of running second, fall on both sides alike. Prints every side's time, every round's ratio and the median ratio.
Each side's time is also split, from the file times of every trial's first and last file, into its start-up (until
the first trial starts), the trials' mean duration and the rest (from the last trial's end), so that the engine's
fixed cost can be told from the load's effect on the trials.
"""

from __future__ import annotations

import argparse
import pathlib
import shutil
import statistics
import subprocess
import sys
import time

import yaml
from _common import script_parser

KEYS = ("start_unix", "wall_s")  # what a side prints for the parent


def _run_side(side: str, spec: pathlib.Path, out: pathlib.Path, workers: int) -> None:
    """One side in this interpreter; prints its start (Unix time) and wall time (Ray not yet imported)."""
    from sb3_bcqq.experiments.runner import run_experiment, run_in_process_pool

    print(f"start_unix={time.time():.6f}", flush=True)
    start = time.perf_counter()
    if side == "ray":
        run_experiment(spec, out, workers=workers, verbose=0, report=False)
    else:
        run_in_process_pool(spec, out, workers=workers)
    print(f"wall_s={time.perf_counter() - start:.3f}", flush=True)


def _split(out: pathlib.Path, start: float, wall: float) -> str:
    """A side's wall time split by its trials' file times: ``trial.json`` is written as a trial starts, ``result.json``
    as it ends."""
    spans = [
        ((d / "trial.json").stat().st_mtime - start, (d / "result.json").stat().st_mtime - start)
        for d in (out / "trials").iterdir()
    ]
    first, last = min(s for s, _ in spans), max(e for _, e in spans)
    mean = statistics.mean(e - s for s, e in spans)
    return f"start-up {first:.1f} s, trials {mean:.1f} s each, after the last {wall - last:.1f} s"


def main() -> None:
    parser = script_parser(__doc__)
    parser.add_argument("--trials", type=int, default=8, help="trials per side (datasets x seeds)")
    parser.add_argument("--steps", type=int, default=5000, help="gradient steps per trial")
    parser.add_argument("--workers", type=int, default=2, help="workers of both sides")
    parser.add_argument("--rounds", type=int, default=3, help="ABBA rounds")
    parser.add_argument("--out", type=pathlib.Path, default=pathlib.Path("/tmp/bench_engine"), help="scratch folder")
    parser.add_argument("--side", choices=["pool", "ray"], help=argparse.SUPPRESS)  # one side, in a child process
    args = parser.parse_args()
    if args.side is not None:
        _run_side(args.side, args.out / "spec.yml", args.out / args.side, args.workers)
        return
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
    (args.out / "spec.yml").write_text(yaml.safe_dump(spec))
    # the datasets once, outside both timings (both runs read the same cache)
    from sb3_bcqq.experiments.datasets import load_dataset

    for d in datasets:
        load_dataset(dict(kind="noisy_expert", size=50, epsilon=0.1, seed=d), "CartPole-v1", args.out / "cache")
    ratios = []
    for r in range(args.rounds):
        times: dict[str, list[float]] = {"pool": [], "ray": []}
        lines = []
        for side in ("pool", "ray", "ray", "pool"):  # ABBA: a linear drift in load moves both sides alike
            out = args.out / side
            shutil.rmtree(out, ignore_errors=True)
            shutil.copytree(args.out / "cache", out / "datasets")
            command = [sys.executable, __file__, "--side", side, "--out", str(args.out), "--workers", str(args.workers)]
            result = subprocess.run(command, capture_output=True, text=True, check=False)
            values = {k: v for k, _, v in (line.partition("=") for line in result.stdout.splitlines()) if k in KEYS}
            if result.returncode != 0 or "wall_s" not in values:
                sys.exit(f"the {side} run failed:\n{result.stderr[-4000:]}")
            wall = float(values["wall_s"])
            times[side].append(wall)
            name = "Ray Tune" if side == "ray" else "pool"
            lines.append(f"  {name} {wall:.1f} s: {_split(out, float(values['start_unix']), wall)}")
        ratios.append(sum(times["ray"]) / sum(times["pool"]))
        print(
            f"round {r + 1}: {len(seeds) * len(datasets)} trials of {args.steps} steps on {args.workers} workers, "
            f"pool / Ray Tune / Ray Tune / pool: ratio {ratios[-1]:.3f}x\n" + "\n".join(lines),
            flush=True,
        )
    print(f"Ray Tune / process pool, median of {args.rounds} rounds: {statistics.median(ratios):.3f}x")


if __name__ == "__main__":
    main()
