"""The paper's Table I: BCQQ on random-policy CartPole-v1 buffers, quantum (VQC cyclic DRU, 42x2) against classical
(MLP 256x256, 67586x2; MLP 5x5, 67x2), under two stopping protocols at once.

    python scripts/paper_random_buffers.py --out results/random_buffers            # the whole table (hours on 2 cores)
    python scripts/paper_random_buffers.py --buffers 100 --agents vqc --seeds 0    # one run
    python scripts/paper_random_buffers.py --table-only --out results/random_buffers

Every training run is scored by two protocols side by side, so one run answers both:

* ``paper``: every ``--eval-every`` gradient steps, 10 validation episodes (seeds 1000..1009); the run stops when all
  ten reach 500 (the paper's early stopping). Its score is the 10-episode mean at the stop, or at the last
  evaluation when the budget runs out.
* ``authors``: every 50 gradient steps one episode (a fresh seed each time, 5000 + evaluation index); it stops at the
  first 500, as the paper's authors' code does. Its score is that one episode.

At each protocol's stop the model is also scored on 10 held-out episodes (seeds 2000..2009) never used for stopping.
Training continues until both protocols have stopped or the step budget is spent.

Output in ``--out``: ``evaluations.csv`` (every evaluation), ``runs.csv`` (one row per run), ``table.md`` (the paper's
layout with its figures beside ours), ``models/<run>.zip`` (the model at the paper protocol's stop, or at the end:
the globality test loads them) and the datasets ``buffers/random_<N>.npz``. Runs already in ``runs.csv`` are
skipped, so an interrupted command resumes where it stopped (a run in progress restarts from its beginning).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from _experiments import append_rows, read_rows

PAPER = {  # Table I of the paper: average reward for buffer sizes 1e6 / 1e4 / 1e2
    "vqc": {1_000_000: 500.0, 10_000: 500.0, 100: 500.0},
    "mlp256": {1_000_000: 500.0, 10_000: 348.55, 100: 69.33},
    "mlp5": {1_000_000: 342.22, 10_000: 336.33, 100: 12.88},
}
AGENTS = {
    "vqc": dict(policy="VQCPolicy", label="VQC cyclic DRU", params="42x2", steps="quantum"),
    "mlp256": dict(policy="MlpPolicy", label="MLP 256x256", params="67586x2", steps="classical"),
    "mlp5": dict(policy="MlpPolicy", label="MLP 5x5", params="67x2", steps="classical"),
}
VALIDATION_SEED, HELD_OUT_SEED, AUTHORS_SEED = 1000, 2000, 5000


@dataclass
class RunConfig:
    agent: str
    buffer: int
    seed: int
    learning_rate: float
    steps: int
    variant: str = "paper"
    options: dict = field(default_factory=dict)

    @property
    def name(self) -> str:
        return f"{self.variant}_{self.agent}_n{self.buffer}_lr{self.learning_rate:g}_s{self.seed}"


def buffer_path(out: Path, n: int) -> Path:
    return out / "buffers" / f"random_{n}.npz"


def make_buffer(out: Path, n: int, data_seed: int):
    """The random-policy dataset of ``n`` transitions, generated once and reused by every run."""
    from sb3_bcqq import collect_transitions, load_npz, save_npz

    path = buffer_path(out, n)
    if path.exists():
        return load_npz(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    buffer = collect_transitions("CartPole-v1", n, seed=data_seed)
    save_npz(buffer, path)
    return buffer


def model_kwargs(cfg: RunConfig) -> dict:
    """BCQQ arguments of one run: the paper's settings, changed only by the variant's options."""
    opts = dict(cfg.options)
    agent = AGENTS[cfg.agent]
    if cfg.agent == "vqc":
        vqc = dict(encoding="cyclic", n_layers=5, gradient_method=opts.pop("gradient_method", "spsa"))
        if "output_scaling" in opts:
            vqc["output_scaling"] = opts.pop("output_scaling")
        policy_kwargs = dict(
            angle_scaling=opts.pop("angle_scaling", "minmax"),
            vqc_kwargs=vqc,
            output_lr_scale=opts.pop("output_lr_scale", 1.0),
            optimizer_kwargs=dict(amsgrad=opts.pop("amsgrad", True)),
        )
    else:
        policy_kwargs = dict(net_arch=[256, 256] if cfg.agent == "mlp256" else [5, 5])
    return dict(
        policy=agent["policy"],
        learning_rate=cfg.learning_rate,
        batch_size=32,
        gamma=0.99,
        threshold=opts.pop("threshold", 0.3),
        generator_l2=opts.pop("generator_l2", 0.0),
        target_action_state=opts.pop("target_action_state", "next"),
        spsa_fixed_directions=opts.pop("spsa_fixed_directions", False),
        tau=opts.pop("tau", 0.005),
        policy_kwargs=policy_kwargs,
        seed=cfg.seed,
        device="cpu",
        **opts,
    )


def run_one(
    cfg: RunConfig, out: Path, data_seed: int, eval_every: int, authors_every: int, verbose: bool
) -> tuple[dict, list[dict]]:
    """Train one agent, scoring it by both protocols; returns its row of ``runs.csv`` and its evaluations."""
    import torch as th
    from stable_baselines3.common.callbacks import BaseCallback

    from sb3_bcqq import BCQQ
    from sb3_bcqq.evaluation import evaluate_seeded

    th.set_num_threads(1)
    buffer = make_buffer(out, cfg.buffer, data_seed)
    kwargs = model_kwargs(cfg)
    model = BCQQ(kwargs.pop("policy"), None, replay_buffer=buffer, **kwargs)
    rows: list[dict] = []
    state = dict(
        paper_stop=None,
        paper_score=None,
        paper_held_out=None,
        authors_stop=None,
        authors_score=None,
        authors_held_out=None,
        best_validation=-1.0,
    )
    model_file = out / "models" / f"{cfg.name}.zip"
    model_file.parent.mkdir(parents=True, exist_ok=True)

    def record(step: int, protocol: str, returns: np.ndarray) -> None:
        rows.append(
            dict(
                run=cfg.name,
                step=step,
                protocol=protocol,
                mean=float(returns.mean()),
                std=float(returns.std()),
                min=float(returns.min()),
                returns=" ".join(f"{r:g}" for r in returns),
            )
        )

    class Protocols(BaseCallback):
        def _on_step(self) -> bool:
            step = self.num_timesteps
            if state["authors_stop"] is None and step % authors_every == 0:
                episode = evaluate_seeded(model, "CartPole-v1", 1, seed=AUTHORS_SEED + step // authors_every)
                record(step, "authors", episode)
                if episode[0] >= 500:
                    state["authors_stop"], state["authors_score"] = step, float(episode[0])
                    held_out = evaluate_seeded(model, "CartPole-v1", 10, seed=HELD_OUT_SEED)
                    record(step, "authors_held_out", held_out)
                    state["authors_held_out"] = float(held_out.mean())
            if state["paper_stop"] is None and (step % eval_every == 0 or step == cfg.steps):
                returns = evaluate_seeded(model, "CartPole-v1", 10, seed=VALIDATION_SEED)
                record(step, "paper", returns)
                state["paper_score"] = float(returns.mean())
                state["best_validation"] = max(state["best_validation"], float(returns.mean()))
                if verbose:
                    print(
                        f"  {cfg.name} step {step:6d}: validation mean {returns.mean():6.1f} min {returns.min():5.0f}",
                        flush=True,
                    )
                if (returns >= 500).all() or step == cfg.steps:
                    if (returns >= 500).all():
                        state["paper_stop"] = step
                    held_out = evaluate_seeded(model, "CartPole-v1", 10, seed=HELD_OUT_SEED)
                    record(step, "paper_held_out", held_out)
                    state["paper_held_out"] = float(held_out.mean())
                    model.save(model_file)
            return state["paper_stop"] is None or state["authors_stop"] is None

    start = time.perf_counter()
    model.learn(cfg.steps, callback=Protocols(), log_interval=0)
    wall = time.perf_counter() - start
    if state["paper_held_out"] is None:  # stopped by the authors' protocol after the paper's: nothing left to score
        held_out = evaluate_seeded(model, "CartPole-v1", 10, seed=HELD_OUT_SEED)
        record(model.num_timesteps, "paper_held_out", held_out)
        state["paper_held_out"] = float(held_out.mean())
        model.save(model_file)
    summary = dict(
        run=cfg.name,
        variant=cfg.variant,
        agent=cfg.agent,
        buffer=cfg.buffer,
        seed=cfg.seed,
        learning_rate=cfg.learning_rate,
        budget=cfg.steps,
        steps_done=model.num_timesteps,
        wall_s=round(wall, 1),
        options=json.dumps(cfg.options, sort_keys=True),
        **state,
    )
    return summary, rows


def _worker(job):
    cfg, out, data_seed, eval_every, authors_every, verbose = job
    return run_one(cfg, out, data_seed, eval_every, authors_every, verbose)


def read_runs(out: Path) -> list[dict]:
    return read_rows(out / "runs.csv")


def append_run(out: Path, result: tuple[dict, list[dict]]) -> dict:
    """Evaluations first, then the run's row: a run in ``runs.csv`` is complete."""
    summary, rows = result
    append_rows(out / "evaluations.csv", rows)
    append_rows(out / "runs.csv", [summary])
    return summary


def _num(value) -> float | None:
    return None if value in (None, "", "None") else float(value)


def write_table(out: Path) -> str:
    """``table.md``: per variant, agent and buffer size the mean +- std over seeds of each protocol's score."""
    runs = read_runs(out)
    lines = [
        "| variant | function approximator | parameters | buffer | lr | seeds | paper protocol (10-episode mean) "
        "| held-out (10 other seeds) | stopped at 500 | best 10-episode mean in training | authors' protocol (1 episode) "
        "| its held-out | paper's Table I | wall time |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    groups: dict[tuple, list[dict]] = {}
    for r in runs:
        groups.setdefault((r["variant"], r["agent"], int(r["buffer"]), float(r["learning_rate"])), []).append(r)
    order = {a: i for i, a in enumerate(AGENTS)}
    for (variant, agent, n, lr), rs in sorted(groups.items(), key=lambda kv: (kv[0][0], order[kv[0][1]], -kv[0][2], kv[0][3])):

        def stat(key, rs=rs):
            values = [v for v in (_num(r[key]) for r in rs) if v is not None]
            return f"{np.mean(values):.1f} +- {np.std(values):.1f}" if values else "n/a"

        stopped = sum(_num(r["paper_stop"]) is not None for r in rs)
        authors_stopped = sum(_num(r["authors_stop"]) is not None for r in rs)
        # the authors' protocol reports 500 at its stop, otherwise its last single episode is not a score: n/a
        authors = f"{authors_stopped}/{len(rs)} reached 500"
        wall = sum(float(r["wall_s"]) for r in rs)
        lines.append(
            f"| {variant} | {AGENTS[agent]['label']} | {AGENTS[agent]['params']} | {n:.0e} | {lr:g} | {len(rs)} "
            f"| {stat('paper_score')} | {stat('paper_held_out')} | {stopped}/{len(rs)} | {stat('best_validation')} "
            f"| {authors} "
            f"| {stat('authors_held_out')} | {PAPER[agent].get(n, float('nan')):g} | {wall / 60:.1f} min |"
        )
    text = "\n".join(lines) + "\n"
    (out / "table.md").write_text(text)
    return text


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=Path("results/random_buffers"))
    parser.add_argument("--buffers", type=int, nargs="+", default=[1_000_000, 10_000, 100])
    parser.add_argument("--agents", nargs="+", default=list(AGENTS), choices=list(AGENTS))
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument(
        "--lrs",
        type=float,
        nargs="+",
        default=None,
        help="learning rates to sweep (default: the paper's 0.01 for every agent); e.g. 0.01 0.001 0.0003",
    )
    parser.add_argument("--quantum-steps", type=int, default=25_000)
    parser.add_argument("--classical-steps", type=int, default=100_000)
    parser.add_argument("--eval-every", type=int, default=500, help="gradient steps between paper-protocol evaluations")
    parser.add_argument("--authors-every", type=int, default=50, help="gradient steps between authors'-protocol episodes")
    parser.add_argument("--data-seed", type=int, default=0, help="seed of the random-policy datasets")
    parser.add_argument("--variant", default="paper", help="name of this configuration in the outputs")
    parser.add_argument(
        "--option",
        action="append",
        default=[],
        metavar="KEY=JSON",
        help="override a setting, e.g. threshold=0 target_action_state='\"current\"' "
        "spsa_fixed_directions=true output_scaling='\"shared\"' output_lr_scale=10 gradient_method="
        "'\"backprop\"' angle_scaling='\"cartpole\"' generator_l2=0.01 tau=1 amsgrad=false",
    )
    parser.add_argument("--workers", type=int, default=1, help="runs in parallel (one thread each)")
    parser.add_argument("--table-only", action="store_true")
    parser.add_argument("--quiet", action="store_true")
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    if args.table_only:
        print(write_table(args.out))
        return
    options = {}
    for item in args.option:
        key, _, value = item.partition("=")
        try:
            options[key] = json.loads(value)
        except json.JSONDecodeError as err:
            raise SystemExit(f"--option {item!r}: the value must be JSON (strings in double quotes): {err}") from err
    done = {r["run"] for r in read_runs(args.out)}
    configs = []
    for n in args.buffers:
        for agent in args.agents:
            for lr in args.lrs or [0.01]:
                for seed in args.seeds:
                    steps = args.quantum_steps if AGENTS[agent]["steps"] == "quantum" else args.classical_steps
                    cfg = RunConfig(agent, n, seed, lr, steps, args.variant, options)
                    if cfg.name not in done:
                        configs.append(cfg)
    for n in args.buffers:  # datasets first, once, so that parallel workers only read them
        make_buffer(args.out, n, args.data_seed)
    (args.out / "machine.json").write_text(
        json.dumps(
            dict(machine=platform.processor() or platform.machine(), cpus=os.cpu_count(), date=time.strftime("%Y-%m-%d")),
            indent=1,
        )
    )
    print(f"{len(configs)} runs to do ({len(done)} already in {args.out / 'runs.csv'})", flush=True)
    jobs = [(c, args.out, args.data_seed, args.eval_every, args.authors_every, not args.quiet) for c in configs]
    start = time.perf_counter()
    if args.workers > 1:
        import multiprocessing as mp

        with mp.get_context("spawn").Pool(args.workers) as pool:
            results = pool.imap_unordered(_worker, jobs)
            for i, result in enumerate(results, 1):
                summary = append_run(args.out, result)
                print(
                    f"[{i}/{len(jobs)}] {summary['run']}: paper {summary['paper_score']} (held-out "
                    f"{summary['paper_held_out']}), stop {summary['paper_stop']}, {summary['wall_s']} s",
                    flush=True,
                )
    else:
        for i, job in enumerate(jobs, 1):
            summary = append_run(args.out, _worker(job))
            print(
                f"[{i}/{len(jobs)}] {summary['run']}: paper {summary['paper_score']} (held-out "
                f"{summary['paper_held_out']}), stop {summary['paper_stop']}, {summary['wall_s']} s "
                f"({(time.perf_counter() - start) / 60:.1f} min so far)",
                flush=True,
            )
    print(write_table(args.out))


if __name__ == "__main__":
    main()
