"""The paper's globality test: trained agents in CartPole-v1 with the time limit lifted, until the pole falls or the
return reaches 100,000 (an experiment of another env: its episodes without their time limit, until they terminate,
reach the return cap or ``--max-steps``).

    python scripts/globality_test.py --experiment results/random-buffers --out results/globality

Reads every complete trial of an experiment run (``sb3-bcqq experiment run``): its last checkpoint, the model at the
early stop or at the end of its budget. Plays one episode per model and episode seed (``--episode-seeds``, default
0), and writes ``globality.csv``, ``globality.md`` (per agent and dataset size: returns over the runs, how many
reached the cap) and, with matplotlib, ``globality.png`` (return per run, log scale, the paper's figure). Results
already in the CSV are skipped, so an interrupted run continues where it stopped; ``--workers N`` plays N episodes
at a time (one process and one torch thread each).
"""

from __future__ import annotations

import json
import multiprocessing
import time
from collections.abc import Iterable
from pathlib import Path

import numpy as np
import torch as th
from _common import append_rows, pyplot, read_rows, script_parser

from sb3_bcqq import BCQQ
from sb3_bcqq.evaluation import run_until_failure


def trained_models(experiment: Path) -> list[tuple[dict, Path]]:
    """(trial, model path) of every complete trial of a run."""
    out = []
    for trial_dir in sorted((experiment / "trials").iterdir()):
        model = trial_dir / "checkpoint" / "model.zip"
        if (trial_dir / "result.json").exists() and model.exists():
            out.append((json.loads((trial_dir / "trial.json").read_text()), model))
    return out


def play(job: tuple[dict, Path, int, float, int]) -> dict:
    """One episode of one model in its trial's env with the time limit lifted: the CSV row."""
    trial, path, seed, cap, max_steps = job
    th.set_num_threads(1)
    model = BCQQ.load(path, device="cpu")
    start = time.perf_counter()
    env, env_kwargs = trial["env"], trial.get("env_kwargs")  # the spec's env, with its arguments
    total, steps, fell = run_until_failure(model, env, seed=seed, max_return=cap, max_steps=max_steps, env_kwargs=env_kwargs)
    return dict(
        trial=trial["key"],
        agent=trial["agent"],
        dataset_size=trial["dataset"].get("size"),
        dataset_seed=trial["dataset"]["seed"],
        seed=trial["seed"],
        episode_seed=seed,
        episode_return=total,
        steps=steps,
        pole_fell=fell,
        wall_s=round(time.perf_counter() - start, 2),
    )


def main() -> None:
    parser = script_parser(__doc__)
    parser.add_argument("--experiment", type=Path, required=True, help="the folder of an experiment run")
    parser.add_argument("--out", type=Path, default=Path("results/globality"), help="output folder")
    parser.add_argument("--cap", type=float, default=100_000, help="return at which an episode stops")
    parser.add_argument("--max-steps", type=int, default=1_000_000, help="steps at which an episode stops")
    parser.add_argument("--episode-seeds", type=int, nargs="+", default=[0], help="reset seeds, one episode each")
    parser.add_argument("--workers", type=int, default=1, help="episodes at a time, one process each")
    args = parser.parse_args()
    if args.workers < 1:
        parser.error(f"--workers takes a whole number of at least 1, got {args.workers}")
    if not (args.experiment / "trials").is_dir():
        parser.error(
            f"{args.experiment} is not the folder of an experiment run (it has no trials/): give the --out of "
            "sb3-bcqq experiment run"
        )
    if args.cap <= 0:
        parser.error(f"--cap must be > 0, got {args.cap:g}")
    if args.max_steps < 1:
        parser.error(f"--max-steps must be >= 1, got {args.max_steps}")
    th.set_num_threads(1)
    args.out.mkdir(parents=True, exist_ok=True)
    csv_path = args.out / "globality.csv"
    done = {(r["trial"], int(r["episode_seed"])) for r in read_rows(csv_path)}
    models = trained_models(args.experiment)
    if not models:
        raise SystemExit(f"No complete trial in {args.experiment}: run `sb3-bcqq experiment run` first")
    jobs = [
        (trial, path, seed, args.cap, args.max_steps)
        for trial, path in models
        for seed in args.episode_seeds
        if (trial["key"], seed) not in done
    ]

    def record(results: Iterable[dict]) -> None:
        for row in results:  # each row written as it comes: an interrupted run loses none
            append_rows(csv_path, [row])
            outcome = "terminated" if row["pole_fell"] else "a cap"
            episode = f"episode seed {row['episode_seed']}: return {row['episode_return']:9.0f} ({outcome})"
            print(f"{row['trial']:45s} {episode}", flush=True)

    if args.workers > 1:
        with multiprocessing.get_context("spawn").Pool(args.workers) as pool:
            record(pool.imap_unordered(play, jobs))
    else:
        record(map(play, jobs))
    # in the order of the trials (the CSV's order depends on which worker finished first)
    rows = sorted(read_rows(csv_path), key=lambda r: (r["trial"], int(r["episode_seed"])))
    groups: dict[tuple, list[float]] = {}
    capped: dict[tuple, int] = {}
    for r in rows:
        key = (r["agent"], int(r["dataset_size"] or 0))
        groups.setdefault(key, []).append(float(r["episode_return"]))
        capped[key] = capped.get(key, 0) + (r["pole_fell"] != "True")  # stopped by a cap, not by termination
    lines = ["| agent | dataset size | runs | returns | reached a cap |", "|---|---|---|---|---|"]
    for key, values in sorted(groups.items()):
        agent, n = key
        lines.append(
            f"| {agent} | {n:g} | {len(values)} | {', '.join(f'{v:.0f}' for v in values)} | {capped[key]}/{len(values)} |"
        )
    text = "\n".join(lines) + "\n"
    (args.out / "globality.md").write_text(text)
    print(text)
    plt = pyplot()
    if plt is None:
        return
    fig, ax = plt.subplots(figsize=(10, 4))
    keys = sorted(groups)
    for i, key in enumerate(keys):
        values = groups[key]
        ax.scatter(np.full(len(values), i), values, color="tab:purple" if key[0].startswith("vqc") else "tab:gray", s=12)
    ax.set_xticks(range(len(keys)), [f"{a} {n:g}" for a, n in keys], rotation=30, ha="right")
    returns = [v for values in groups.values() for v in values]
    ax.set_yscale("log" if min(returns) > 0 else "symlog")  # a return of 0 or less has no logarithm
    ax.axhline(args.cap, ls="--", color="k", lw=0.8)
    envs = {trial["env"] for trial, _ in models}
    limit = ""
    if envs == {"CartPole-v1"} and not any(trial.get("env_kwargs") for trial, _ in models):  # as registered
        ax.axhline(500, ls=":", color="k", lw=0.8)
        limit = "; dotted: 500, the time limit"
    ax.set_ylabel("return until the episode terminates")
    ax.set_title(
        f"{', '.join(sorted(envs))}: one episode per trained model, time limit lifted (dashed: the cap {args.cap:g}{limit})"
    )
    fig.tight_layout()
    fig.savefig(args.out / "globality.png", dpi=120)
    print(f"wrote {args.out / 'globality.png'}")


if __name__ == "__main__":
    main()
