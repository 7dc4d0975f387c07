"""Run an experiment's trials on Ray Tune: a local Ray with N workers, or an existing Ray cluster.

``OUT`` holds everything: ``spec.json`` (the spec the folder belongs to; ``spec.<n>.json``, the specs it had before a
resumed run's spec added trials), ``trials/<key>/`` (each trial's checkpoints and results,
:mod:`~sb3_bcqq.experiments.trial`), ``datasets/`` (the datasets, made once), ``ray/`` (Tune's own records),
``failures.csv`` (trials that failed, with their errors), and the results that :mod:`~sb3_bcqq.experiments.results`
writes: ``evaluations.csv``, ``summary.md``, the plots.

On a cluster every node needs this package installed and ``OUT`` on a shared filesystem (the trials write their
checkpoints there). Start one with ``ray start --head --num-cpus N`` on the head node, ``ray start --address
HEAD:6379`` on every other node, then ``sb3-bcqq experiment run SPEC --out DIR --address HEAD:6379`` (or ``auto``).
"""

from __future__ import annotations

import contextlib
import csv
import itertools
import json
import logging
import os
import pathlib
import signal
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any

from sb3_bcqq.common.imports import require, require_in_background
from sb3_bcqq.experiments.spec import ExperimentSpec, Trial, load_spec
from sb3_bcqq.experiments.trial import DATASET_CACHE, is_complete, run_trial, trial_dir, trial_error

EXTRA = "pip install 'sb3-bcqq[experiments]' (Ray Tune, rliable, PyYAML)"


class ExperimentError(ValueError):
    """An experiment folder or run that cannot go on as asked; the message says what to do."""


@dataclass
class RunSummary:
    """What :func:`run_experiment` did."""

    out: pathlib.Path
    trials: int
    already_done: int
    completed: list[str] = field(default_factory=list)
    failed: dict[str, str] = field(default_factory=dict)
    wall_s: float = 0.0
    left: int = 0  # trials outside ``agents``, neither done nor run: a later run continues them
    unfinished: list[str] = field(default_factory=list)  # started, then stopped without a result or an error
    not_started: list[str] = field(default_factory=list)  # pending when the run was interrupted
    added: int = 0  # trials that a resumed run's spec added to the folder's


@contextmanager
def _environment(**values: str) -> Iterator[None]:
    """``os.environ`` with ``values`` set while the block runs, and as it was afterwards."""
    before = {key: os.environ.get(key) for key in values}
    os.environ.update(values)
    try:
        yield
    finally:
        for key, value in before.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value


@contextmanager
def _terminate_as_interrupt() -> Iterator[None]:
    """SIGTERM (a batch system's time limit, ``kill PID``) taken as Ctrl-C while the block runs in the main thread:
    Tune stops its trials (each keeps its last checkpoint) and the run ends with its summary and report, which
    ``--resume`` continues; Ray's own handler would end the process at once. The handler before is put back after."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.getsignal(signal.SIGTERM)
    signal.signal(signal.SIGTERM, lambda signum, frame: signal.raise_signal(signal.SIGINT))
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, signal.SIG_DFL if previous is None else previous)


def _env_module_path(env_id: str) -> dict[str, str]:
    """``PYTHONPATH`` with the folder the module of an env id such as ``my_module:MyEnv-v0`` is imported from first,
    so that worker processes import it as the driver did; nothing for a registered id or a module already found
    there."""
    import importlib.util
    import sysconfig

    module = env_id.rpartition(":")[0]
    found = importlib.util.find_spec(module.split(".")[0]) if module else None
    if found is None or found.origin is None:
        return {}
    origin = pathlib.Path(found.origin)
    root = str((origin.parent.parent if origin.name == "__init__.py" else origin.parent).resolve())
    paths = [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]
    installed = [sysconfig.get_paths()[key] for key in ("stdlib", "platstdlib", "purelib", "platlib")]
    if root in {str(pathlib.Path(p).resolve()) for p in [*paths, *installed]}:  # every process finds it already
        return {}
    return {"PYTHONPATH": os.pathsep.join([root, *paths])}


class _WithoutRestoreHint(logging.Filter):
    """Drops Tune's closing advice after an interruption, to resume with ``Tuner.restore(...)``: a spec's run resumes
    with ``--resume`` (``run_experiment(..., resume=True)``), which the run's summary names."""

    def filter(self, record: logging.LogRecord) -> bool:
        return "Tuner.restore(" not in record.getMessage()


@contextmanager
def _without_tune_loggers() -> Iterator[None]:
    """Tune's own CSV / JSON / TensorBoard result loggers off while it runs (each trial writes its rows and checkpoints
    itself; Tune's copies cost time per result), the environment restored afterwards. Tune's closing warning that it
    found none of those copies is silenced with them, and its advice to resume with ``Tuner.restore``; the run's own
    summary says what completed and what ``--resume`` continues."""
    analysis = logging.getLogger("ray.tune.analysis.experiment_analysis")
    level = analysis.level
    analysis.setLevel(logging.ERROR)
    tune_log, hint = logging.getLogger("ray.tune.tune"), _WithoutRestoreHint()
    tune_log.addFilter(hint)
    try:
        with _environment(TUNE_DISABLE_AUTO_CALLBACK_LOGGERS="1"):
            yield
    finally:
        analysis.setLevel(level)
        tune_log.removeFilter(hint)


@contextmanager
def _tune_quiet(verbose: int) -> Iterator[None]:
    """At ``verbose=0`` Tune prints nothing of its own but warnings: its newer console output prints the experiment's
    configuration and results folder at every verbosity, so the block runs Tune's older one, silent at 0
    (``RAY_AIR_NEW_OUTPUT=0``), and leaves out Tune's INFO lines (the state files it wrote). Other verbosities are
    Tune's own."""
    if verbose != 0:
        yield
        return
    tune_log = logging.getLogger("ray.tune.tune")
    level = tune_log.level
    tune_log.setLevel(logging.WARNING)
    try:
        with _environment(RAY_AIR_NEW_OUTPUT="0"):
            yield
    finally:
        tune_log.setLevel(level)


def _tune_trial(config: dict) -> None:
    """The Ray Tune trainable: one trial, its metrics reported to Tune after every evaluation."""
    from ray import tune

    run_trial(config["trial"], config["out"], report=tune.report)


def prepare_folder(spec: ExperimentSpec, out: pathlib.Path, resume: bool) -> int:
    """Record the spec in ``out`` on the first run; refuse to mix runs of two different specs in one folder, and to
    write a run into a folder that holds other files (its ``summary.md``, ``evaluations.csv``, ... would replace
    theirs). A ``datasets/`` folder may be there already: the run's own dataset cache, filled in advance.

    A resumed run may take a spec that adds trials (more training seeds, dataset seeds or sizes, agents, search
    points) and leaves every trial of the folder as it was: the folder's spec is then the new one (the one it
    replaces is kept as ``spec.<n>.json``). Returns the number of trials the spec adds (0 on a first run)."""
    out.mkdir(parents=True, exist_ok=True)
    recorded = out / "spec.json"
    if not recorded.exists() and any(p.name != DATASET_CACHE for p in out.iterdir()):
        raise ExperimentError(
            f"{out} holds other files and no experiment; give --out an empty or new folder (the run writes its "
            "checkpoints, evaluations.csv, summary.md and plots there)"
        )
    saved = json.loads(recorded.read_text()) if recorded.exists() else None
    if saved is not None and not resume:
        raise ExperimentError(
            f"{out} holds a run of the experiment {saved.get('name')!r}; pass --resume to continue it, or choose another --out"
        )
    added = 0
    if saved != spec.raw:
        if saved is not None:
            added = _added_trials(spec, out, saved)
            previous = next(out / f"spec.{n}.json" for n in itertools.count(1) if not (out / f"spec.{n}.json").exists())
            previous.write_text(recorded.read_text())
        written = out / "spec.json.tmp"  # replaced in one step: the folder always names its spec
        written.write_text(json.dumps(spec.raw, indent=1, sort_keys=True) + "\n")
        written.replace(recorded)
    (out / "trials.json").write_text(json.dumps([t.as_dict() for t in spec.trials()], indent=1) + "\n")
    return added


def _added_trials(spec: ExperimentSpec, out: pathlib.Path, saved: dict) -> int:
    """The number of trials ``spec`` adds to the run in ``out`` (recorded with the spec ``saved``); an
    :class:`ExperimentError` where it changes or leaves out any of the run's trials."""
    changed = sorted(k for k in set(saved) | set(spec.raw) if saved.get(k) != spec.raw.get(k))
    listed = out / "trials.json"
    before: dict = {t["key"]: t for t in json.loads(listed.read_text())} if listed.exists() else {}
    now = {t.key: t.as_dict() for t in spec.trials()}
    if not before or any(now.get(key) != trial for key, trial in before.items()):
        kept = [key for key in before if key in now and now[key] != before[key]]
        dropped = [key for key in before if key not in now]
        example = f"; e.g. {(kept or dropped)[0]} {'differs' if kept else 'is left out'}" if kept or dropped else ""
        raise ExperimentError(
            f"{out} holds a run of another spec (the keys {', '.join(changed)} differ from {spec.source}{example}); "
            "resume it with the same spec or one that only adds trials (seeds, datasets, sizes, agents, search "
            "points), or choose another --out"
        )
    return len(now) - len(before)


def _record_failures(out: pathlib.Path, failed: dict[str, str]) -> None:
    path = out / "failures.csv"
    if not failed:
        path.unlink(missing_ok=True)
        return
    with open(path, "w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(["trial", "error"])
        for key, error in sorted(failed.items()):
            writer.writerow([key, error])


def _shutdown(ray: Any, local: bool) -> None:
    """Stop the Ray this run started.

    On a local Ray the autoscaler monitor is stopped first: ``ray.shutdown`` stops the GCS before it, and the monitor
    then waits on the GCS until Ray kills it after a one-second grace. A local Ray has nothing to autoscale.
    """
    if local:  # through Ray's internal node object, where this Ray has one
        worker = getattr(getattr(ray, "_private", None), "worker", None)
        kill_monitor = getattr(getattr(worker, "_global_node", None), "kill_monitor", None)
        if kill_monitor is not None:
            try:
                kill_monitor(check_alive=False)
            except Exception as error:  # a shortcut only: ray.shutdown stops the monitor as well
                logging.getLogger(__name__).debug("Ray's monitor was not stopped first: %s", error)
    ray.shutdown()


def run_experiment(
    spec_path: str | pathlib.Path,
    out: str | pathlib.Path,
    workers: int | None = None,
    address: str | None = None,
    resume: bool = False,
    verbose: int = 1,
    report: bool = True,
    agents: list[str] | None = None,
) -> RunSummary:
    """Run every trial of a spec that ``out`` does not hold yet, on Ray Tune, then write the results.

    :param spec_path: a spec file or the name of a shipped spec
    :param out: the experiment's folder
    :param workers: trials at a time on a local Ray, at most the CPU count (its default); one torch thread each
    :param address: join this Ray cluster instead of starting a local Ray (``"auto"``, ``"HOST:PORT"``)
    :param resume: continue the run that ``out`` holds (finished trials are kept, interrupted ones continue from
        their checkpoints), with its spec or one that adds trials to it (:func:`prepare_folder`)
    :param verbose: Tune's verbosity (0 quiet but for warnings, 1 status tables)
    :param report: write ``evaluations.csv``, ``summary.md`` and the plots at the end
    :param agents: run only these agents' trials (default: all); the others stay pending for a later ``resume``, and
        the report covers what is complete
    """
    ray = require("ray", EXTRA)
    spec = load_spec(spec_path)
    out = pathlib.Path(out).resolve()
    _check_agents(spec, agents)
    started = not ray.is_initialized()
    local = started and address is None
    cpus = _cpu_count()
    if local and workers is not None and workers > cpus:
        raise ExperimentError(
            f"workers={workers} is more than the {cpus} CPUs of this machine: each trial is a busy process of its own "
            f"(with torch and its data), so more at a time only slow each other down and fill the memory; give at most "
            f"{cpus}, or join a cluster (address=, --address)"
        )
    # a cluster is joined first: a wrong address ends here, before anything is written
    with _joined(ray, address) if started and address is not None else contextlib.nullcontext():
        added = prepare_folder(spec, out, resume)
        trials = spec.trials()
        # training seed first: a run stopped part-way has sampled every dataset with the first seeds
        incomplete = sorted((t for t in trials if not is_complete(out, t)), key=lambda t: spec.seeds.index(t.seed))
        pending = [t for t in incomplete if agents is None or t.agent in agents]
        summary = RunSummary(
            out=out,
            trials=len(trials),
            already_done=len(trials) - len(incomplete),
            left=len(incomplete) - len(pending),
            added=added,
        )
        start = time.perf_counter()
        if pending:
            _run_trials(ray, spec, pending, out, workers, verbose, local)
        _record_outcomes(summary, pending, out)
        summary.wall_s = time.perf_counter() - start
        if report:
            from sb3_bcqq.experiments.results import write_report

            write_report(out)
        return summary


def _check_agents(spec: ExperimentSpec, agents: list[str] | None) -> None:
    """Refuse an ``agents`` selection that is empty or names an agent the spec does not have."""
    if agents is None:
        return
    unknown = sorted(set(agents) - set(spec.agents))
    if unknown or not agents:
        raise ExperimentError(
            f"{spec.source} has no agent {', '.join(unknown) or '(none given)'}; its agents: {', '.join(spec.agents)}"
        )


def _cpu_count() -> int:
    """The CPUs this process may run on."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def _run_trials(
    ray: Any, spec: ExperimentSpec, pending: list[Trial], out: pathlib.Path, workers: int | None, verbose: int, local: bool
) -> None:
    """Run ``pending`` on Tune, ``workers`` at a time (``None``: as many as the CPUs allow): on a local Ray of
    ``workers`` CPUs (default: all) that it starts and stops (``local``), else on the Ray this process is connected
    to."""
    # Tune's large import runs while ray.init waits for Ray's daemons to start
    tune_module = require_in_background("ray.tune", EXTRA) if local else (lambda: require("ray.tune", EXTRA))
    if local:
        with _environment(**_env_module_path(spec.env)):  # Ray's workers inherit it from its daemons
            ray.init(
                address="local",
                num_cpus=workers or _cpu_count(),
                include_dashboard=False,
                log_to_driver=False,
                logging_level=logging.WARNING if verbose == 0 else logging.INFO,
            )
    try:
        _fit(tune_module(), spec, pending, out, workers, verbose)
    finally:
        if local:  # before the report: Ray's daemons stop now, not after it
            _shutdown(ray, local=True)


def _record_outcomes(summary: RunSummary, pending: list[Trial], out: pathlib.Path) -> None:
    """Sort the trials that were run into completed, failed (with their errors, also written to ``out``), unfinished
    and not started."""
    for t in pending:
        if is_complete(out, t):
            summary.completed.append(t.key)
        elif (error := trial_error(out, t)) is not None:
            summary.failed[t.key] = error
        elif trial_dir(out, t).exists():
            summary.unfinished.append(t.key)
        else:
            summary.not_started.append(t.key)
    _record_failures(out, summary.failed)


def _fit(tune: Any, spec: ExperimentSpec, pending: list[Trial], out: pathlib.Path, workers: int | None, verbose: int) -> None:
    """Run ``pending`` as Tune trials of one grid on the Ray this process is connected to, ``workers`` at a time
    (default: as many as Ray's CPUs allow), each trial named by its key (its folder under ``out``)."""
    tuner = tune.Tuner(
        tune.with_resources(_tune_trial, {"cpu": 1}),
        param_space=dict(trial=tune.grid_search([t.as_dict() for t in pending]), out=str(out)),
        tune_config=tune.TuneConfig(
            max_concurrent_trials=workers,
            reuse_actors=True,
            trial_name_creator=lambda t: t.config["trial"]["key"],
            trial_dirname_creator=lambda t: t.config["trial"]["key"],
        ),
        run_config=tune.RunConfig(
            name=spec.name,
            storage_path=str(out / "ray"),
            failure_config=tune.FailureConfig(max_failures=1),  # a killed worker: its trial continues once
            verbose=verbose,
        ),
    )
    with _without_tune_loggers(), _tune_quiet(verbose), _terminate_as_interrupt():
        tuner.fit()


@contextmanager
def _joined(ray: Any, address: str) -> Iterator[None]:
    """Connected to the Ray cluster at ``address`` for the block (``ray.init(address=...)``, then ``ray.shutdown``),
    failing at once, in one line, where no cluster answers (Ray itself waits a minute for a ``HOST:PORT`` that does
    not answer, logging retries)."""
    import socket

    where = address.removeprefix("ray://")
    if where != "auto":
        host, _, port = where.rpartition(":")
        if not host or not port.isdigit():
            raise ExperimentError(f"--address must be auto or HOST:PORT (e.g. 10.0.0.5:6379), got {address!r}")
        try:
            socket.create_connection((host, int(port)), timeout=5).close()
        except OSError as err:
            raise ExperimentError(
                f"No Ray cluster answers at {address} ({err}); start one there with `ray start --head --port={port}`, "
                "or leave out --address for a local Ray"
            ) from err
    try:
        ray.init(address=address, log_to_driver=False)
    except ConnectionError as err:
        raise ExperimentError(
            f"No Ray cluster to join at {address!r} ({err}); start one with `ray start --head`, or leave out --address "
            "for a local Ray"
        ) from err
    try:
        yield
    finally:
        _shutdown(ray, local=False)  # the cluster goes on; this driver leaves it


def run_in_process_pool(spec_path: str | pathlib.Path, out: str | pathlib.Path, workers: int) -> RunSummary:
    """The same trials in a plain ``multiprocessing`` pool (no Ray): the baseline of the engine-overhead benchmark.

    Its workers start with the thread setting that Ray gives the worker of a one-CPU trial, ``OMP_NUM_THREADS=1``
    (unless the variable is set already), so that both sides run the same processes: without it numpy's OpenBLAS
    starts a second thread in every worker, which spins for a while after each call that wakes it."""
    import multiprocessing as mp

    spec = load_spec(spec_path)
    out = pathlib.Path(out).resolve()
    prepare_folder(spec, out, resume=False)
    trials = spec.trials()
    start = time.perf_counter()
    threads = os.environ.get("OMP_NUM_THREADS", "1")
    with _environment(OMP_NUM_THREADS=threads), mp.get_context("spawn").Pool(workers) as pool:
        pool.starmap(run_trial, [(t.as_dict(), str(out)) for t in trials])
    return RunSummary(
        out=out, trials=len(trials), already_done=0, completed=[t.key for t in trials], wall_s=time.perf_counter() - start
    )


def pending_trials(out: str | pathlib.Path) -> list[Trial]:
    """The trials of the run in ``out`` that are not complete."""
    out = pathlib.Path(out)
    return [t for t in (Trial.from_dict(d) for d in json.loads((out / "trials.json").read_text())) if not is_complete(out, t)]
