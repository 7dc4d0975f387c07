"""The paper's noisy-expert experiment: learning curves of BCQQ on 25, 50 and 100 noisy-expert CartPole-v1
transitions, VQC cyclic DRU (42x2) against MLPs with two hidden layers of 4, 18, 50 and 100 nodes.

    python scripts/paper_expert_buffers.py --out results/expert_buffers            # 45 runs (about 3 h on 2 cores)
    python scripts/paper_expert_buffers.py --plot-only --out results/expert_buffers

Settings are the paper's: no early stopping; quantum: exact gradients (backprop; parameter-shift gives the same
gradient at 2 x 42 circuit evaluations) with Adam, learning rate 0.001 for 25 and 100 transitions and 0.01 for 50;
classical: Adam 0.0003; batch 32, gamma 0.99, threshold 0.3; 3 runs each (seeds 0, 1, 2); the datasets are the
first N transitions of the expert with epsilon 0.1 (dataset seed 0). Every ``--eval-every`` gradient steps the
agent plays 10 seeded episodes (seeds 1000..1009) and the mean is recorded.

``--steps`` (default 30,000) gradient steps: the quantum agent first reaches a 10-episode mean of 500 within 2,000
steps on 50 transitions and within 7,000 on 25, but on 100 transitions (learning rate 0.001) only after 11,000 and
14,500 steps in two of three runs (measured, see README), so the last quarter of 30,000 steps shows whether each
agent holds the policy; the paper does not state its budget. The README's figure uses ``--steps 60000 --eval-every
1000 --quantum-lr 50=0.001 --amsgrad``: the classical nets are still improving at 30,000 steps, the quantum agent
drifts at the paper's 0.01 on 50 transitions, and with plain Adam also at 0.001 (its normalised step keeps moving the
output weights, the Q-value scale, by about the learning rate per step long after the policy is learnt); AMSGrad,
the optimizer of the paper's authors' code, holds it. ``--output-lr-scale`` gives the VQC's output weights their
own learning rate.

Output: ``evaluations.csv`` (every evaluation), ``runs.csv`` (one row per run: final mean, mean over the last
quarter), ``summary.md`` and, with matplotlib, ``expert_buffers.png`` (three panels, mean +- std over runs).
Runs already in ``runs.csv`` are skipped (resume).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
from _experiments import append_rows, check_settings, pyplot, read_rows

AGENTS = {
    "vqc": dict(label="VQC cyclic DRU (42x2)"),
    "mlp4": dict(label="MLP 4x4 (50x2)", arch=[4, 4]),
    "mlp18": dict(label="MLP 18x18 (470x2)", arch=[18, 18]),
    "mlp50": dict(label="MLP 50x50 (2902x2)", arch=[50, 50]),
    "mlp100": dict(label="MLP 100x100 (10802x2)", arch=[100, 100]),
}
QUANTUM_LR = {25: 0.001, 50: 0.01, 100: 0.001}
CLASSICAL_LR = 0.0003
VALIDATION_SEED = 1000


def run_one(
    agent: str,
    n: int,
    seed: int,
    steps: int,
    eval_every: int,
    data_seed: int,
    angle_scaling: str,
    quantum_lr: dict[int, float],
    output_lr_scale: float = 1.0,
    amsgrad: bool = False,
):
    import torch as th
    from stable_baselines3.common.callbacks import BaseCallback

    from sb3_bcqq import BCQQ
    from sb3_bcqq.data import noisy_expert_transitions
    from sb3_bcqq.evaluation import evaluate_seeded

    th.set_num_threads(1)
    buffer = noisy_expert_transitions(n, epsilon=0.1, seed=data_seed)
    if agent == "vqc":
        model = BCQQ(
            "VQCPolicy",
            None,
            replay_buffer=buffer,
            learning_rate=quantum_lr[n],
            seed=seed,
            device="cpu",
            policy_kwargs=dict(
                angle_scaling=angle_scaling,
                output_lr_scale=output_lr_scale,
                optimizer_kwargs=dict(amsgrad=amsgrad),
            ),
        )  # cartpole: the authors' scaling
    else:
        model = BCQQ(
            "MlpPolicy",
            None,
            replay_buffer=buffer,
            learning_rate=CLASSICAL_LR,
            seed=seed,
            device="cpu",
            policy_kwargs=dict(net_arch=AGENTS[agent]["arch"], optimizer_kwargs=dict(amsgrad=amsgrad)),
        )
    name = f"{agent}_n{n}_s{seed}"
    rows = []

    class Evaluate(BaseCallback):
        def _on_step(self) -> bool:
            if self.num_timesteps % eval_every == 0:
                returns = evaluate_seeded(model, "CartPole-v1", 10, seed=VALIDATION_SEED)
                rows.append(
                    dict(
                        run=name,
                        agent=agent,
                        buffer=n,
                        seed=seed,
                        step=self.num_timesteps,
                        mean=float(returns.mean()),
                        min=float(returns.min()),
                    )
                )
            return True

    start = time.perf_counter()
    model.learn(steps, callback=Evaluate(), log_interval=0)
    means = np.array([r["mean"] for r in rows])
    last_quarter = means[[r["step"] > 0.75 * steps for r in rows]]
    summary = dict(
        run=name,
        agent=agent,
        buffer=n,
        seed=seed,
        steps=steps,
        final=float(means[-1]),
        last_quarter_mean=float(last_quarter.mean()),
        last_quarter_min=float(last_quarter.min()),
        best=float(means.max()),
        wall_s=round(time.perf_counter() - start, 1),
    )
    return summary, rows


def _worker(job):
    return run_one(*job)


def summarise(out: Path) -> str:
    runs = read_rows(out / "runs.csv")
    lines = [
        "| agent | buffer | runs | final 10-episode mean | mean over last quarter | worst last-quarter evaluation "
        "| runs >= 475 at the end |",
        "|---|---|---|---|---|---|---|",
    ]
    for agent in AGENTS:
        for n in (25, 50, 100):
            rs = [r for r in runs if r["agent"] == agent and int(r["buffer"]) == n]
            if not rs:
                continue
            final = np.array([float(r["final"]) for r in rs])
            quarter = np.array([float(r["last_quarter_mean"]) for r in rs])
            worst = min(float(r["last_quarter_min"]) for r in rs)
            lines.append(
                f"| {AGENTS[agent]['label']} | {n} | {len(rs)} | {final.mean():.1f} +- {final.std():.1f} "
                f"| {quarter.mean():.1f} +- {quarter.std():.1f} | {worst:.1f} | {(final >= 475).sum()}/{len(rs)} |"
            )
    text = "\n".join(lines) + "\n"
    (out / "summary.md").write_text(text)
    return text


def plot(out: Path) -> None:
    plt = pyplot()
    if plt is None:
        return
    rows = read_rows(out / "evaluations.csv")
    fig, axes = plt.subplots(1, 3, figsize=(15, 4), sharey=True)
    for ax, n in zip(axes, (25, 50, 100), strict=True):
        for agent, spec in AGENTS.items():
            rs = [r for r in rows if r["agent"] == agent and int(r["buffer"]) == n]
            if not rs:
                continue
            steps = sorted({int(r["step"]) for r in rs})
            curves = {}
            for r in rs:
                curves.setdefault(r["run"], {})[int(r["step"])] = float(r["mean"])
            matrix = np.array([[c.get(s, np.nan) for s in steps] for c in curves.values()])
            mean, std = np.nanmean(matrix, 0), np.nanstd(matrix, 0)
            ax.plot(steps, mean, label=spec["label"], lw=2 if agent == "vqc" else 1)
            ax.fill_between(steps, mean - std, mean + std, alpha=0.2)
        ax.set_title(f"{n} noisy-expert transitions")
        ax.set_xlabel("gradient steps")
        ax.set_ylim(0, 520)
    axes[0].set_ylabel("10-episode mean return")
    for ax in axes[::-1]:  # the legend goes on the last panel that has curves (runs on some buffers only)
        if ax.lines:
            ax.legend(fontsize=8, loc="lower right")
            break
    fig.tight_layout()
    fig.savefig(out / "expert_buffers.png", dpi=120)
    print(f"wrote {out / 'expert_buffers.png'}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=Path("results/expert_buffers"))
    parser.add_argument("--buffers", type=int, nargs="+", default=[25, 50, 100])
    parser.add_argument("--agents", nargs="+", default=list(AGENTS), choices=list(AGENTS))
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--steps", type=int, default=30_000)
    parser.add_argument("--eval-every", type=int, default=500)
    parser.add_argument("--data-seed", type=int, default=0)
    parser.add_argument("--angle-scaling", default="cartpole", help="the VQC's observation -> angle scaling")
    parser.add_argument(
        "--quantum-lr",
        nargs="+",
        default=[],
        metavar="N=LR",
        help="the VQC's learning rate on N transitions, instead of the paper's (e.g. 50=0.001)",
    )
    parser.add_argument(
        "--output-lr-scale",
        type=float,
        default=1.0,
        help="the VQC's output weights learn at this multiple of its learning rate (the Q-values' scale grows by at "
        "most about lr per Adam step)",
    )
    parser.add_argument(
        "--amsgrad",
        action="store_true",
        help="every agent's Adam uses AMSGrad (as the paper's authors' code does): the step then shrinks with the largest "
        "gradient seen instead of following the current one",
    )
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--plot-only", action="store_true")
    args = parser.parse_args()
    quantum_lr = dict(QUANTUM_LR)
    for item in args.quantum_lr:
        n, _, lr = item.partition("=")
        try:
            quantum_lr[int(n)] = float(lr)
        except ValueError:
            parser.error(f"--quantum-lr takes N=LR pairs such as 50=0.001, got {item!r}")
    args.out.mkdir(parents=True, exist_ok=True)
    if not args.plot_only:
        settings = dict(
            steps=args.steps,
            eval_every=args.eval_every,
            data_seed=args.data_seed,
            angle_scaling=args.angle_scaling,
            quantum_lr={str(n): lr for n, lr in sorted(quantum_lr.items())},
            output_lr_scale=args.output_lr_scale,
            amsgrad=args.amsgrad,
        )
        check_settings(args.out / "settings.json", settings)
        done = {r["run"] for r in read_rows(args.out / "runs.csv")}
        jobs = [
            (
                a,
                n,
                s,
                args.steps,
                args.eval_every,
                args.data_seed,
                args.angle_scaling,
                quantum_lr,
                args.output_lr_scale,
                args.amsgrad,
            )
            for n in args.buffers
            for a in args.agents
            for s in args.seeds
            if f"{a}_n{n}_s{s}" not in done
        ]
        print(f"{len(jobs)} runs to do ({len(done)} done)", flush=True)
        if args.workers > 1:
            import multiprocessing as mp

            with mp.get_context("spawn").Pool(args.workers) as pool:
                results = pool.imap_unordered(_worker, jobs)
                for i, (summary, rows) in enumerate(results, 1):
                    append_rows(args.out / "evaluations.csv", rows)
                    append_rows(args.out / "runs.csv", [summary])
                    print(f"[{i}/{len(jobs)}] {summary}", flush=True)
        else:
            for i, job in enumerate(jobs, 1):
                summary, rows = _worker(job)
                append_rows(args.out / "evaluations.csv", rows)
                append_rows(args.out / "runs.csv", [summary])
                print(f"[{i}/{len(jobs)}] {summary}", flush=True)
    print(summarise(args.out))
    plot(args.out)


if __name__ == "__main__":
    main()
