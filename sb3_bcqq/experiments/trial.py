"""One trial of an experiment: train an agent on its dataset, evaluate it as it goes, checkpoint, resume exactly.

A trial owns a folder ``OUT/trials/<key>/``:

* ``checkpoint/``: ``model.zip`` (the model with its optimizer and random generators) and ``state.json`` (the
  evaluation rows so far, the early-stopping state), replaced atomically after every ``checkpoint_every``
  evaluations;
* ``evaluations.csv`` and ``result.json`` once the trial is complete (one row per evaluation, ``split``
  ``evaluation``; with ``evaluation.test`` in the spec, a last row, ``split`` ``test``, of the held-out test of the
  last model); ``error.txt`` if it failed.

A trial that finds a checkpoint continues from it: the model, the mini-batch stream and the SPSA directions are the
saved ones, so its rows equal an uninterrupted trial's, and the rows after the checkpoint are made again, once. It
runs in any process: Ray Tune's workers (:mod:`sb3_bcqq.experiments.runner`) or a plain process pool.
"""

from __future__ import annotations

import csv
import json
import os
import pathlib
import shutil
import time
import traceback
from collections.abc import Callable
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.callbacks import BaseCallback

from sb3_bcqq.bcqq.bcqq import BCQQ
from sb3_bcqq.common.classes import with_classes
from sb3_bcqq.common.schedules import with_schedules
from sb3_bcqq.evaluation import evaluate_seeded
from sb3_bcqq.experiments.datasets import load_dataset
from sb3_bcqq.experiments.spec import AUTHORS_SEED, Trial

COLUMNS = (
    "trial",
    "agent",
    "config",
    "dataset_kind",
    "dataset_size",
    "dataset_seed",
    "seed",
    "step",
    "mean_return",
    "min_return",
    "max_return",
    "returns",
    "split",
)
DATASET_CACHE = "datasets"  # in an experiment's folder: each dataset made once, read by every trial on it
EVALUATION, TEST = "evaluation", "test"  # a row's split: an evaluation in training, or the held-out test at the end


def trial_dir(out: pathlib.Path, trial: Trial) -> pathlib.Path:
    return out / "trials" / trial.key


def is_complete(out: pathlib.Path, trial: Trial) -> bool:
    return (trial_dir(out, trial) / "result.json").exists()


def why_incomplete(out: pathlib.Path, trial: Trial) -> str:
    """For a trial without a result: the last line of its error, that it did not finish, or that it never started."""
    if not trial_dir(out, trial).exists():
        return "not run yet (continue with --resume)"
    return trial_error(out, trial) or "did not finish (interrupted: continue with --resume)"


def trial_error(out: pathlib.Path, trial: Trial) -> str | None:
    """The last line of the error a trial raised, or ``None`` if it raised none."""
    error = trial_dir(out, trial) / "error.txt"
    lines = [line for line in error.read_text().splitlines() if line.strip()] if error.exists() else []
    return lines[-1] if lines else None


class _Protocol(BaseCallback):
    """Evaluations every ``evaluation.every`` steps (and at the last step), early stopping, checkpoints."""

    def __init__(self, runner: TrialRunner):
        super().__init__()
        self.runner = runner

    def _on_step(self) -> bool:
        return self.runner.on_step(self.num_timesteps)


class TrialRunner:
    """Runs one :class:`~sb3_bcqq.experiments.spec.Trial` in ``out`` (see the module docstring).

    :param trial: the trial
    :param out: the experiment's folder
    :param report: called with a dict of metrics after every evaluation (Ray Tune's ``tune.report``), or ``None``
    """

    def __init__(self, trial: Trial, out: pathlib.Path, report: Callable[[dict], Any] | None = None):
        self.trial, self.out, self.report = trial, pathlib.Path(out), report
        self.dir = trial_dir(self.out, trial)
        self.rows: list[dict] = []
        self.state: dict = dict(evaluations=0, stopped_at=None, authors_checks=0)
        self.model: BCQQ | None = None

    # ------------------------------------------------------------------ evaluation and checkpoints
    def _row(self, step: int, returns: np.ndarray, split: str = EVALUATION) -> dict:
        t = self.trial
        return dict(
            trial=t.key,
            agent=t.agent,
            config=t.config,
            dataset_kind=t.dataset["kind"],
            dataset_size="" if t.dataset.get("size") is None else t.dataset["size"],
            dataset_seed=t.dataset["seed"],
            seed=t.seed,
            step=step,
            mean_return=float(returns.mean()),
            min_return=float(returns.min()),
            max_return=float(returns.max()),
            returns=" ".join(f"{r:g}" for r in returns),
            split=split,
        )

    def _evaluate(self, step: int) -> np.ndarray:
        ev = self.trial.evaluation
        returns = evaluate_seeded(
            self.model, self.trial.env, ev["episodes"], seed=ev["seed"], env_kwargs=self.trial.env_kwargs
        )
        self.rows.append(self._row(step, returns))
        self.state["evaluations"] += 1
        if self.report is not None:
            self.report(dict(step=step, mean_return=float(returns.mean()), trial=self.trial.key))
        return returns

    def on_step(self, step: int) -> bool:
        """After gradient step ``step``: early-stopping checks, evaluations, checkpoints; ``False`` stops."""
        early, last = self.trial.early_stopping, step >= self.trial.steps
        stop = False
        if early is not None and early["rule"] == "authors" and step % early["every"] == 0:
            index = self.state["authors_checks"]
            episode = evaluate_seeded(
                self.model, self.trial.env, 1, seed=AUTHORS_SEED + index, env_kwargs=self.trial.env_kwargs
            )
            self.state["authors_checks"] = index + 1
            stop = bool(episode[0] >= early["threshold"])
        if step % self.trial.evaluation["every"] == 0 or last or stop:
            returns = self._evaluate(step)
            if early is not None and early["rule"] == "paper" and bool((returns >= early["threshold"]).all()):
                stop = True
            if stop:
                self.state["stopped_at"] = step
            if stop or last or self.state["evaluations"] % self.trial.checkpoint_every == 0:
                self._checkpoint()
        return not stop

    def _checkpoint(self) -> None:
        """Write the model and the rows to ``checkpoint/``, replacing the previous one atomically."""
        assert self.model is not None
        tmp = self.dir / "checkpoint.tmp"
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
        self.model.save(tmp / "model.zip")
        (tmp / "state.json").write_text(json.dumps(dict(state=self.state, rows=self.rows)))
        final = self.dir / "checkpoint"
        old = self.dir / "checkpoint.old"
        if final.exists():
            final.rename(old)
        tmp.rename(final)
        shutil.rmtree(old, ignore_errors=True)

    def _test(self, test: dict) -> None:
        """The held-out test of the last model (``evaluation.test``), after the last checkpoint: a trial killed before
        its result is written tests the checkpoint's model again, which is the same model."""
        assert self.model is not None
        returns = evaluate_seeded(
            self.model, self.trial.env, test["episodes"], seed=test["seed"], env_kwargs=self.trial.env_kwargs
        )
        self.rows.append(self._row(int(self.model.num_timesteps), returns, TEST))

    # ------------------------------------------------------------------ the run
    def _model(self, buffer) -> BCQQ:
        checkpoint = self.dir / "checkpoint"
        if not (checkpoint / "state.json").exists() and (self.dir / "checkpoint.old" / "state.json").exists():
            checkpoint = self.dir / "checkpoint.old"  # killed between the two renames
        if (checkpoint / "state.json").exists():
            saved = json.loads((checkpoint / "state.json").read_text())
            self.state, self.rows = saved["state"], saved["rows"]
            return BCQQ.load(checkpoint / "model.zip", replay_buffer=buffer, device="cpu")
        kwargs = dict(self.trial.kwargs)
        policy = kwargs.pop("policy")
        if "policy_kwargs" in kwargs:
            kwargs["policy_kwargs"] = with_classes(kwargs["policy_kwargs"])  # names in the spec: Tanh, RMSprop
        kwargs = with_schedules(kwargs)  # rl-zoo's lin_X
        return BCQQ(policy, None, replay_buffer=buffer, seed=self.trial.seed, device="cpu", verbose=0, **kwargs)

    def run(self) -> dict:
        """Train (or continue) the trial to its end; returns its result (also written to ``result.json``)."""
        if (self.dir / "result.json").exists():
            return json.loads((self.dir / "result.json").read_text())
        th.set_num_threads(1)
        self.dir.mkdir(parents=True, exist_ok=True)
        (self.dir / "trial.json").write_text(json.dumps(self.trial.as_dict(), indent=1, sort_keys=True))
        start = time.perf_counter()
        try:
            buffer = load_dataset(self.trial.dataset, self.trial.env, self.out / DATASET_CACHE, self.trial.env_kwargs)
            self.model = self._model(buffer)
            done = self.model.num_timesteps
            if self.state["stopped_at"] is None and done < self.trial.steps:
                self.model.learn(
                    self.trial.steps - done, callback=_Protocol(self), log_interval=0, reset_num_timesteps=done == 0
                )
            test = self.trial.evaluation.get("test")
            if test is not None:
                self._test(test)
        except Exception:
            (self.dir / "error.txt").write_text(traceback.format_exc())
            raise
        result = dict(
            trial=self.trial.key,
            steps=int(self.model.num_timesteps),
            stopped_at=self.state["stopped_at"],
            evaluations=len(self.rows),
            final_mean_return=self.rows[-1]["mean_return"] if self.rows else None,  # the test's, where there is one
            wall_s=round(time.perf_counter() - start, 2),
            pid=os.getpid(),
        )
        with open(self.dir / "evaluations.csv", "w", newline="") as fh:
            writer = csv.DictWriter(fh, fieldnames=COLUMNS)
            writer.writeheader()
            writer.writerows(self.rows)
        (self.dir / "result.json").write_text(json.dumps(result, indent=1))
        (self.dir / "error.txt").unlink(missing_ok=True)
        return result


def run_trial(trial: Trial | dict, out: str | pathlib.Path, report: Callable[[dict], Any] | None = None) -> dict:
    """Run (or continue) one trial in ``out``; see :class:`TrialRunner`."""
    return TrialRunner(trial if isinstance(trial, Trial) else Trial.from_dict(trial), pathlib.Path(out), report).run()
