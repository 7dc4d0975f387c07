"""The paper's globality test: trained agents in CartPole-v1 with the time limit lifted, until the pole falls or the
return reaches 100,000.

    python scripts/globality_test.py --models results/random_buffers/models --out results/globality

Loads every ``.zip`` saved by ``scripts/paper_random_buffers.py`` (the model at the paper protocol's stop, or at
the end of its budget), plays one episode per model and episode seed (``--episode-seeds``, default 0), and writes
``globality.csv``, ``globality.md`` (per agent and buffer: returns over seeds, how many reached the cap) and, with
matplotlib, ``globality.png`` (return per run, log scale, the paper's figure). Results already in the CSV are
skipped. Each step calls the policy directly on one observation (no SB3 ``predict`` bookkeeping).
"""

from __future__ import annotations

import argparse
import re
import time
from pathlib import Path

import numpy as np
import torch as th
from _experiments import append_rows, pyplot, read_rows

from sb3_bcqq import BCQQ
from sb3_bcqq.evaluation import run_until_failure

NAME = re.compile(r"(?P<variant>.+)_(?P<agent>vqc|mlp256|mlp5)_n(?P<buffer>\d+)_lr(?P<lr>[^_]+)_s(?P<seed>\d+)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--models", type=Path, default=Path("results/random_buffers/models"))
    parser.add_argument("--out", type=Path, default=Path("results/globality"))
    parser.add_argument("--cap", type=float, default=100_000)
    parser.add_argument("--episode-seeds", type=int, nargs="+", default=[0])
    parser.add_argument("--plot-only", action="store_true")
    args = parser.parse_args()
    th.set_num_threads(1)
    args.out.mkdir(parents=True, exist_ok=True)
    csv_path = args.out / "globality.csv"
    if not args.plot_only:
        done = {(r["model"], int(r["episode_seed"])) for r in read_rows(csv_path)}
        files = sorted(args.models.glob("*.zip"))
        if not files:
            raise SystemExit(f"No models in {args.models}: run scripts/paper_random_buffers.py first")
        for path in files:
            match = NAME.fullmatch(path.stem)
            for seed in args.episode_seeds:
                if (path.stem, seed) in done:
                    continue
                model = BCQQ.load(path, device="cpu")
                start = time.perf_counter()
                total, steps, fell = run_until_failure(model, "CartPole-v1", seed=seed, max_return=args.cap)
                wall = time.perf_counter() - start
                row = dict(
                    model=path.stem,
                    episode_seed=seed,
                    **(match.groupdict() if match else {}),
                    episode_return=total,
                    steps=steps,
                    pole_fell=fell,
                    wall_s=round(wall, 2),
                )
                append_rows(csv_path, [row])
                print(
                    f"{path.stem:45s} seed {seed}: return {total:9.0f} ({'fell' if fell else 'cap'}) {wall:6.1f} s", flush=True
                )
    rows = read_rows(csv_path)
    groups: dict[tuple, list[float]] = {}
    for r in rows:
        groups.setdefault((r.get("variant", ""), r.get("agent", r["model"]), int(r.get("buffer") or 0)), []).append(
            float(r["episode_return"])
        )
    lines = ["| variant | agent | buffer | runs | returns | reached the cap |", "|---|---|---|---|---|---|"]
    for (variant, agent, n), values in sorted(groups.items()):
        lines.append(
            f"| {variant} | {agent} | {n:.0e} | {len(values)} | {', '.join(f'{v:.0f}' for v in values)} "
            f"| {sum(v >= args.cap for v in values)}/{len(values)} |"
        )
    text = "\n".join(lines) + "\n"
    (args.out / "globality.md").write_text(text)
    print(text)
    plt = pyplot()
    if plt is None:
        return
    fig, ax = plt.subplots(figsize=(10, 4))
    labels = [f"{a} {n:.0e}" for (_, a, n) in sorted(groups)]
    for i, key in enumerate(sorted(groups)):
        values = groups[key]
        ax.scatter(np.full(len(values), i), values, color="tab:purple" if key[1] == "vqc" else "tab:gray")
    ax.set_xticks(range(len(labels)), labels, rotation=30, ha="right")
    ax.set_yscale("log")
    ax.axhline(args.cap, ls="--", color="k", lw=0.8)
    ax.axhline(500, ls=":", color="k", lw=0.8)
    ax.set_ylabel("return until the pole falls (cap dashed, 500 dotted)")
    fig.tight_layout()
    fig.savefig(args.out / "globality.png", dpi=120)
    print(f"wrote {args.out / 'globality.png'}")


if __name__ == "__main__":
    main()
