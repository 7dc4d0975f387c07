"""An experiment's results: every evaluation row in one CSV, rliable summaries (IQM and mean with stratified-bootstrap
confidence intervals, Agarwal et al. 2021), learning curves with CI bands and performance profiles.

A *run* is one (dataset, training seed) pair of an agent configuration: its score is the mean return of its last
evaluation (``final``; with a held-out test in the spec, ``evaluation.test``, the test's mean return instead) or the
mean of its evaluations in the last quarter of the step budget (``last quarter``).
The confidence intervals resample the runs (datasets x seeds) with a fixed random state, so a report is the same
every time it is made from the same rows.
"""

from __future__ import annotations

import csv
import json
import pathlib
import warnings
from collections import defaultdict
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np

from sb3_bcqq.common.imports import require
from sb3_bcqq.experiments.spec import Trial, registered_threshold
from sb3_bcqq.experiments.trial import COLUMNS, EVALUATION, TEST, is_complete, trial_dir, why_incomplete

EXTRA = "pip install 'sb3-bcqq[experiments]'"


def collect_rows(out: pathlib.Path) -> list[dict]:
    """The evaluation rows of every complete trial, in the spec's trial order."""
    trials = [Trial.from_dict(d) for d in json.loads((out / "trials.json").read_text())]
    rows: list[dict] = []
    for t in trials:
        if not is_complete(out, t):
            continue
        with open(trial_dir(out, t) / "evaluations.csv", newline="") as fh:
            rows.extend(dict(r, split=r.get("split") or EVALUATION) for r in csv.DictReader(fh))  # older rows: evaluations
    return rows


def write_evaluations(out: pathlib.Path, rows: list[dict]) -> pathlib.Path:
    path = out / "evaluations.csv"
    with open(path, "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=COLUMNS)
        writer.writeheader()
        writer.writerows(rows)
    return path


def _is_test(row: dict) -> bool:
    return row.get("split") == TEST  # rows written without the column are evaluations


def _runs(rows: list[dict]) -> dict[tuple, dict[tuple, list[tuple[int, float]]]]:
    """(agent, config, size) -> (dataset seed, seed) -> [(step, mean return)] of the evaluations (no test rows)."""
    groups: dict = defaultdict(lambda: defaultdict(list))
    for r in rows:
        if not _is_test(r):
            groups[(r["agent"], r["config"], r["dataset_size"])][(int(r["dataset_seed"]), int(r["seed"]))].append(
                (int(r["step"]), float(r["mean_return"]))
            )
    return groups


def _finals(rows: list[dict]) -> dict[tuple, dict[tuple, float]]:
    """(agent, config, size) -> (dataset seed, seed) -> the run's final score: the mean return of its held-out test
    where it has one, else of its last evaluation."""
    finals = {key: {run: max(points)[1] for run, points in runs.items()} for key, runs in _runs(rows).items()}
    for r in rows:
        if _is_test(r):
            finals[(r["agent"], r["config"], r["dataset_size"])][(int(r["dataset_seed"]), int(r["seed"]))] = float(
                r["mean_return"]
            )
    return finals


def _size_order(size) -> str:
    """Dataset sizes in numeric order (they are strings in the rows)."""
    return str(size).zfill(12)


def _interval(scores: dict[str, np.ndarray], func, reps: int, seed: int = 0):
    rly = require("rliable.library", EXTRA)
    with _numpy_global_seed(seed), warnings.catch_warnings():
        warnings.simplefilter("ignore", FutureWarning)  # arch's note on RandomState, which rliable passes on
        point, ci = rly.get_interval_estimates(
            {k: v.reshape(-1, 1) for k, v in scores.items()}, func, reps=reps, random_state=np.random.RandomState(seed)
        )
    return point, ci


@contextmanager
def _numpy_global_seed(seed: int) -> Iterator[None]:
    """rliable's bootstraps draw their resamples from numpy's global generator, whatever ``random_state`` says: seed
    it for the call and put the caller's state back, so that a report is the same in every process."""
    state = np.random.get_state()
    np.random.seed(seed)
    try:
        yield
    finally:
        np.random.set_state(state)


def _grid(record: dict) -> str:
    """``datasets x seeds``, or the seed counts per dataset where they differ (a run stopped part-way)."""
    if record["runs"] == record["datasets"] * record["seeds"]:
        return f"{record['datasets']} x {record['seeds']}"
    return f"{record['datasets']} datasets, 1-{record['seeds']} seeds each"


def _last_quarter(points: list[tuple[int, float]], steps: int, final: float) -> float:
    """A run's mean evaluation after 75% of its ``steps``; a run that stopped before them holds its policy from the
    stop on, so its score there is its ``final`` one (its held-out test's, where it has one, not the evaluation that
    stopped it)."""
    late = [v for s, v in points if s > 0.75 * steps]
    return float(np.mean(late)) if late else final


def summary_table(rows: list[dict], trials: list[Trial], threshold: float, reps: int) -> tuple[str, list[dict]]:
    """``summary.md``'s table and its rows as dicts."""
    metrics = require("rliable.metrics", EXTRA)
    budget = {(t.agent, t.config): t.steps for t in trials}
    finals = _finals(rows)
    records = []
    for (agent, config, size), runs in _runs(rows).items():
        final = np.array([finals[(agent, config, size)][run] for run in runs])
        steps = budget.get((agent, config), max(s for points in runs.values() for s, _ in points))
        quarter = np.array([_last_quarter(points, steps, finals[(agent, config, size)][run]) for run, points in runs.items()])
        scores = dict(final=final, quarter=quarter)
        iqm, iqm_ci = _interval(scores, lambda x: np.array([metrics.aggregate_iqm(x)]), reps)
        mean, mean_ci = _interval(scores, lambda x: np.array([metrics.aggregate_mean(x)]), reps)
        records.append(
            dict(
                agent=agent,
                config=config,
                dataset_size=size,
                runs=len(final),
                datasets=len({d for d, _ in runs}),
                seeds=len({s for _, s in runs}),
                final_iqm=float(iqm["final"][0]),
                final_iqm_ci=[float(c) for c in iqm_ci["final"][:, 0]],
                final_mean=float(mean["final"][0]),
                final_mean_ci=[float(c) for c in mean_ci["final"][:, 0]],
                solved=int((final >= threshold).sum()),
                quarter_iqm=float(iqm["quarter"][0]),
                quarter_iqm_ci=[float(c) for c in iqm_ci["quarter"][:, 0]],
                steps=steps,
            )
        )
    records.sort(key=lambda r: (_size_order(r["dataset_size"]), r["agent"], r["config"]))
    lines = [
        f"| agent | config | dataset size | runs (datasets x seeds) | final IQM [95% CI] | final mean [95% CI] "
        f"| runs >= {threshold:g} | last-quarter IQM [95% CI] |",
        "|---|---|---|---|---|---|---|---|",
    ]
    scale = max([abs(threshold)] + [abs(v) for r in records for v in (r["final_mean"], *r["final_mean_ci"])])
    digits = 1 if scale >= 10 else 3  # returns of hundreds (CartPole) or of a fraction of one (FrozenLake)

    def score(r: dict, key: str) -> str:
        low, high = r[f"{key}_ci"]
        return f"{r[key]:.{digits}f} [{low:.{digits}f}, {high:.{digits}f}]"

    for r in records:
        lines.append(
            f"| {r['agent']} | {r['config']} | {r['dataset_size'] or 'all'} | {r['runs']} ({_grid(r)}) "
            f"| {score(r, 'final_iqm')} | {score(r, 'final_mean')} "
            f"| {r['solved']}/{r['runs']} ({r['solved'] / r['runs']:.0%}) | {score(r, 'quarter_iqm')} |"
        )
    return "\n".join(lines) + "\n", records


def dataset_seed_table(rows: list[dict], threshold: float) -> str:
    """``summary.md``'s second table: where the spread of the final scores lies, for every agent configuration and
    dataset size with more than one training seed on some dataset (empty if there is none). Over the datasets with
    two or more seeds: how many are solved (final score at or above ``threshold``) by every seed, by some, by none,
    and the datasets' share of the variance of the final scores, ``eta^2 = SS_between / SS_total`` (one-way: 1 when
    the seeds of a dataset always agree, 0 when the datasets do not differ on average; ``-`` for one dataset, or
    where every score is the same)."""
    lines = []
    for (agent, config, size), runs in sorted(_finals(rows).items(), key=lambda kv: (_size_order(kv[0][2]), kv[0][:2])):
        per_dataset: dict[int, list[float]] = defaultdict(list)
        for (dataset, _), final in runs.items():
            per_dataset[dataset].append(final)
        groups = [np.array(v) for _, v in sorted(per_dataset.items()) if len(v) > 1]
        if not groups:
            continue
        solved = [int((g >= threshold).sum()) for g in groups]
        every = sum(k == len(g) for k, g in zip(solved, groups, strict=True))
        none = sum(k == 0 for k in solved)
        scores = np.concatenate(groups)
        total = float(((scores - scores.mean()) ** 2).sum())
        between = float(sum(len(g) * (g.mean() - scores.mean()) ** 2 for g in groups))
        share = f"{between / total:.2f}" if total > 0 and len(groups) > 1 else "-"  # one dataset: nothing between
        lines.append(
            f"| {agent} | {config} | {size or 'all'} | {len(groups)} ({len(scores)} runs) | {every} "
            f"| {len(groups) - every - none} | {none} | {share} |"
        )
    if not lines:
        return ""
    head = (
        "| agent | config | dataset size | datasets with 2+ seeds | solved by every seed | by some | by none "
        "| datasets' share of the variance (eta^2) |\n|---|---|---|---|---|---|---|---|\n"
    )
    return head + "\n".join(lines) + "\n"


def _curves(rows: list[dict]) -> dict[tuple, tuple[np.ndarray, np.ndarray]]:
    """(agent, config, size) -> (steps, scores (runs, steps)); a run that stopped early keeps its last value."""
    out = {}
    for key, runs in _runs(rows).items():
        steps = sorted({s for points in runs.values() for s, _ in points})
        matrix = []
        for points in runs.values():
            values = dict(points)
            last, row = np.nan, []
            for s in steps:
                last = values.get(s, last)
                row.append(last)
            matrix.append(row)
        out[key] = (np.array(steps), np.array(matrix, dtype=float))
    return out


def plot_results(out: pathlib.Path, rows: list[dict], reps: int = 500) -> list[pathlib.Path]:
    """``learning_curves.png`` (IQM over runs with 95% CI bands, one panel per dataset size) and
    ``performance_profiles.png`` (fraction of runs with a final return above tau, with CI bands)."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("matplotlib is not installed (pip install 'sb3-bcqq[plots]'): no plots")
        return []
    curves = _curves(rows)
    sizes = sorted({k[2] for k in curves}, key=_size_order)
    top = max(float(r["mean_return"]) for r in rows)
    finals = {key: np.array(list(runs.values())).reshape(-1, 1) for key, runs in _finals(rows).items()}
    return [
        _plot_learning_curves(plt, curves, sizes, reps, out / "learning_curves.png"),
        _plot_profiles(plt, finals, sizes, np.linspace(0.0, max(top, 1.0), 101), reps, out / "performance_profiles.png"),
    ]


def _label(agent: str, config: str) -> str:
    return agent if config == "default" else f"{agent} ({config})"


def _plot_learning_curves(plt: Any, curves: dict, sizes: list, reps: int, path: pathlib.Path) -> pathlib.Path:
    """Per dataset size, each agent's IQM over runs at every evaluation with its 95% CI band."""
    metrics = require("rliable.metrics", EXTRA)
    fig, axes = plt.subplots(1, len(sizes), figsize=(5 * len(sizes), 3.8), squeeze=False, sharey=True)
    for ax, size in zip(axes[0], sizes, strict=True):
        for (agent, config, s), (steps, matrix) in curves.items():
            if s != size:
                continue
            matrix = np.where(np.isnan(matrix), np.nanmean(matrix, axis=0, keepdims=True), matrix)
            iqm, bounds = [], []
            for j in range(matrix.shape[1]):
                point, interval = _interval({"x": matrix[:, j]}, lambda x: np.array([metrics.aggregate_iqm(x)]), reps, seed=j)
                iqm.append(point["x"][0])
                bounds.append(interval["x"][:, 0])
            ci = np.array(bounds)
            runs = matrix.shape[0]
            # a marker per evaluation where there are few of them (a single one is no line)
            ax.plot(
                steps,
                iqm,
                marker="o" if len(steps) <= 20 else None,
                ms=3,
                label=f"{_label(agent, config)}, {runs} run{'s' * (runs != 1)}",
            )
            ax.fill_between(steps, ci[:, 0], ci[:, 1], alpha=0.2)
        ax.set_title(f"dataset size {size or 'all'}")
        ax.set_xlabel("gradient steps")
        ax.legend(fontsize=7, loc="lower right")  # per panel: the run counts differ between sizes
    axes[0][0].set_ylabel("IQM of the mean return (95% CI)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _plot_profiles(plt: Any, finals: dict, sizes: list, taus: np.ndarray, reps: int, path: pathlib.Path) -> pathlib.Path:
    """Per dataset size, rliable's performance profiles of the final scores ``finals`` ((agent, config, size) ->
    (runs, 1)): the fraction of runs above each tau."""
    from matplotlib.lines import Line2D

    rly = require("rliable.library", EXTRA)
    plot_utils = require("rliable.plot_utils", EXTRA)
    fig, axes = plt.subplots(1, len(sizes), figsize=(5 * len(sizes), 3.8), squeeze=False)
    with _numpy_global_seed(0):
        for ax, size in zip(axes[0], sizes, strict=True):
            scores = {_label(agent, config): final.copy() for (agent, config, s), final in finals.items() if s == size}
            profiles, cis = rly.create_performance_profile(scores, taus, reps=reps)
            colors = {label: f"C{i}" for i, label in enumerate(scores)}  # the learning curves' colours
            plot_utils.plot_performance_profiles(
                profiles, taus, performance_profile_cis=cis, colors=colors, ax=ax, xlabel="return (tau)"
            )
            ax.set_title(f"dataset size {size or 'all'}: final returns")
            handles = [Line2D([0], [0], color=color, label=label) for label, color in colors.items()]
            ax.legend(handles=handles, fontsize=7)  # the bands are artists too: name the lines only
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_report(out: str | pathlib.Path, plots: bool = True) -> str:
    """Rebuild ``evaluations.csv``, ``summary.md`` (and ``summary.json``) and the plots from the trials in ``out``;
    returns the summary's text."""
    out = pathlib.Path(out)
    if not (out / "trials.json").exists():
        raise FileNotFoundError(f"{out} holds no experiment (no trials.json); run one with `sb3-bcqq experiment run`")
    spec = json.loads((out / "spec.json").read_text())
    trials = [Trial.from_dict(d) for d in json.loads((out / "trials.json").read_text())]
    rows = collect_rows(out)
    write_evaluations(out, rows)
    summary = spec.get("summary") or {}
    given = summary["threshold"] if "threshold" in summary else registered_threshold(spec["env"])
    if given is None:
        raise ValueError(
            f"{out / 'spec.json'} gives no summary.threshold and env {spec['env']} registers no reward_threshold: add "
            '"summary": {"threshold": ...} to it, the return its runs are counted solved at'
        )
    threshold = float(given)
    reps = int(summary.get("bootstrap", 2000))
    complete = sum(is_complete(out, t) for t in trials)
    counts = f"{complete} of {len(trials)} trials complete; {len(rows)} evaluation row{'s' * (len(rows) != 1)}"
    made = ", ".join(f"{k}={v!r}" for k, v in (spec.get("env_kwargs") or {}).items())
    env = f"{spec['env']}" + (f" ({made})" if made else "")
    header = f"# {spec['name']}\n\nEnv {env}; {counts}.\n\n"
    # from the folder, not from failures.csv: a trial completed on a later --resume is not listed
    unfinished = [f"* {t.key}: {why_incomplete(out, t)}\n" for t in trials if not is_complete(out, t)]
    failed = "\nTrials not complete:\n\n" + "".join(unfinished) if unfinished else ""
    if not rows:
        text = header + "No trial is complete yet.\n" + failed
        (out / "summary.md").write_text(text)
        return text
    table, records = summary_table(rows, trials, threshold, reps)
    test = (spec.get("evaluation") or {}).get("test")
    final = (
        f"the mean return of each run's held-out test ({test['episodes']} episodes from reset seeds {test['seed']}-"
        f"{test['seed'] + test['episodes'] - 1}, which no evaluation sees) of its last model (final)"
        if test
        else "the mean return of each run's last evaluation (final)"
    )
    note = (
        f"Scores: {final} and of its evaluations after 75% of the steps (last quarter); IQM and mean over the runs "
        f"(datasets x seeds) with 95% stratified-bootstrap intervals ({reps} resamples, rliable).\n\n"
    )
    spread = dataset_seed_table(rows, threshold)
    if spread:
        spread = (
            f"\nDatasets against training seeds (solved: final score >= {threshold:g}; eta^2: the share of the final "
            f"scores' variance that lies between the datasets' means):\n\n{spread}"
        )
    text = header + note + table + spread + failed
    (out / "summary.md").write_text(text)
    (out / "summary.json").write_text(json.dumps(records, indent=1) + "\n")
    if plots:
        plot_results(out, rows)
    return text
