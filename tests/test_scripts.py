"""The scripts that are not experiment grids, end to end on tiny budgets; they read models from experiment runs."""

import csv
import json
import subprocess
import sys
from pathlib import Path

import pytest

from sb3_bcqq import collect_transitions, save_npz
from sb3_bcqq.experiments.spec import validate
from sb3_bcqq.experiments.trial import run_trial

SCRIPTS = Path(__file__).parent.parent / "scripts"


def run(script, *args, ok=True, cwd=None):
    """stdout of a successful run, or (``ok=False``) stderr of a run that must fail."""
    command = [sys.executable, str(SCRIPTS / script), *map(str, args)]
    out = subprocess.run(command, capture_output=True, text=True, check=False, cwd=cwd)
    assert (out.returncode == 0) is ok, out.stderr[-2000:]
    return out.stdout if ok else out.stderr


@pytest.fixture(scope="module")
def experiment(tmp_path_factory):
    """An experiment folder with two complete trials, run in this process (no Ray needed)."""
    out = tmp_path_factory.mktemp("experiment")
    spec = validate(
        dict(
            name="tiny",
            env="CartPole-v1",
            datasets=dict(kind="random", size=[40], seeds=[0]),
            agents=dict(
                vqc=dict(policy="VQCPolicy", policy_kwargs=dict(vqc_kwargs=dict(n_layers=2))),
                mlp5=dict(policy="MlpPolicy", policy_kwargs=dict(net_arch=[5, 5])),
            ),
            seeds=[0],
            steps=60,
            evaluation=dict(every=30, episodes=2),
        )
    )
    (out / "trials.json").write_text(json.dumps([t.as_dict() for t in spec.trials()]))
    for trial in spec.trials():
        run_trial(trial, out)
    return out


def test_globality_test_reads_the_runs_of_an_experiment(experiment, tmp_path):
    text = run("globality_test.py", "--experiment", experiment, "--out", tmp_path, "--cap", 1000)
    assert "| vqc | 40 | 1 |" in text and "| mlp5 | 40 | 1 |" in text and "reached a cap" in text
    assert len((tmp_path / "globality.csv").read_text().splitlines()) == 3
    again = run("globality_test.py", "--experiment", experiment, "--out", tmp_path, "--cap", 1000)
    assert "episode seed" not in again and len((tmp_path / "globality.csv").read_text().splitlines()) == 3  # resumed
    (tmp_path / "empty" / "trials").mkdir(parents=True)
    assert "No complete trial" in run("globality_test.py", "--experiment", tmp_path / "empty", "--out", tmp_path, ok=False)
    # two episodes at a time: the same rows (but their timing) and the same report as one at a time
    run("globality_test.py", "--experiment", experiment, "--out", tmp_path / "two", "--cap", 1000, "--workers", 2)

    def played(folder):
        with open(folder / "globality.csv", newline="") as fh:
            return sorted(tuple(v for k, v in r.items() if k != "wall_s") for r in csv.DictReader(fh))

    assert played(tmp_path / "two") == played(tmp_path) and len(played(tmp_path)) == 2
    assert (tmp_path / "two" / "globality.md").read_text() == (tmp_path / "globality.md").read_text()
    assert "--workers takes a whole number of at least 1, got 0" in run(
        "globality_test.py", "--experiment", experiment, "--workers", 0, ok=False
    )


def one_trial_run(out, env, size, steps, **spec_keys):
    """An experiment folder holding one complete trial of a small MLP in ``env``, run in this process."""
    spec = validate(
        dict(
            name="one",
            env=env,
            datasets=dict(kind="random", size=[size], seeds=[0]),
            agents=dict(mlp=dict(policy="MlpPolicy", policy_kwargs=dict(net_arch=[4]))),
            seeds=[0],
            steps=steps,
            evaluation=dict(every=steps, episodes=1),
            **spec_keys,
        )
    )
    (out / "trials.json").write_text(json.dumps([t.as_dict() for t in spec.trials()]))
    run_trial(spec.trials()[0], out)


def test_globality_test_plays_each_trial_in_its_own_env(tmp_path):
    one_trial_run(tmp_path, "FrozenLake-v1", size=40, steps=20)
    run("globality_test.py", "--experiment", tmp_path, "--out", tmp_path / "out", "--max-steps", 50, "--episode-seeds", 0, 1)
    with open(tmp_path / "out" / "globality.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    # FrozenLake's return is 0 or 1 (never the cap): an episode ends in a hole or at the goal, or after 50 steps
    assert len(rows) == 2 and all(r["episode_return"] in ("0.0", "1.0") for r in rows)
    assert all(r["pole_fell"] == "True" or r["steps"] == "50" for r in rows)
    assert "--max-steps must be >= 1, got 0" in run("globality_test.py", "--experiment", tmp_path, "--max-steps", 0, ok=False)


def test_globality_test_plays_in_the_env_with_the_specs_arguments(tmp_path):
    # CartPole with sutton_barto_reward pays 0 a step and -1 when the pole falls: the registered env pays 1 a step
    one_trial_run(
        tmp_path, "CartPole-v1", size=40, steps=20, env_kwargs=dict(sutton_barto_reward=True), summary=dict(threshold=0)
    )
    run("globality_test.py", "--experiment", tmp_path, "--out", tmp_path / "out", "--max-steps", 50, "--episode-seeds", 0, 1)
    with open(tmp_path / "out" / "globality.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 2 and all(r["episode_return"] == ("-1.0" if r["pole_fell"] == "True" else "0.0") for r in rows)


LINE_ENV = """
import gymnasium as gym
import numpy as np


class Line(gym.Env):
    observation_space = gym.spaces.Box(0, 4, (1,), np.float32)
    action_space = gym.spaces.Discrete(2)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x = 0
        return np.array([0.0], np.float32), {}

    def step(self, action):
        self.x = max(0, min(4, self.x + (1 if action == 1 else -1)))
        return np.array([self.x], np.float32), float(self.x == 4), self.x == 4, False, {}


gym.register("Line-v0", entry_point=Line, max_episode_steps=20, reward_threshold=1.0)
"""


def test_a_script_finds_a_users_env_module_in_the_working_directory(tmp_path, monkeypatch):
    (tmp_path / "line_env.py").write_text(LINE_ENV)
    monkeypatch.syspath_prepend(str(tmp_path))
    one_trial_run(tmp_path, "line_env:Line-v0", size=30, steps=10)
    # run from the folder that holds the module, as python -m would find it (the script's own folder comes first)
    run("globality_test.py", "--experiment", tmp_path, "--out", tmp_path / "out", "--max-steps", 30, cwd=tmp_path)
    with open(tmp_path / "out" / "globality.csv", newline="") as fh:
        (row,) = csv.DictReader(fh)
    assert row["episode_return"] in ("0.0", "1.0") and (row["pole_fell"] == "True" or row["steps"] == "30")


def test_diagnosis_of_trained_models(experiment, tmp_path):
    models = sorted(experiment.glob("trials/*/checkpoint/model.zip"))
    buffer = next(experiment.glob("datasets/*.npz"))
    text = run("diagnose_models.py", *models, "--buffer", buffer)
    assert text.count("| buffer |") == 2 and text.count("| expert-visited |") == 2
    lake = save_npz(collect_transitions("FrozenLake-v1", 20, seed=0), tmp_path / "lake")
    message = "holds data of other spaces than CartPole-v1's: the diagnosis compares with its expert"
    assert message in run("diagnose_models.py", *models, "--buffer", lake, ok=False)


def test_effective_dimension_script(tmp_path):
    text = run("effective_dimension.py", "--out", tmp_path, "--states", 20, "--sets", 3)
    assert "| VQC cyclic | 42 |" in text and "| MLP 4-4-4-2 | 50 |" in text
    assert (tmp_path / "effective_dimension.csv").exists()


@pytest.mark.slow
def test_hardware_validation_on_a_fake_device_and_resumed(tmp_path):
    from sb3_bcqq import BCQQ, noisy_expert_transitions

    model = BCQQ("VQCPolicy", None, replay_buffer=noisy_expert_transitions(20, seed=0), seed=0)
    model.save(tmp_path / "agent.zip")
    common = ("--model", tmp_path / "agent.zip", "--out", tmp_path, "--devices", "FakeMumbaiV2", "--shots", 32)
    text = run("paper_hardware_validation.py", *common, "--episodes", 1)
    with open(tmp_path / "hardware.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert [(r["estimator"], r["device"], r["shots"], r["zne"]) for r in rows] == [
        ("exact", "-", "0", "False"),
        ("shots", "ideal", "32", "False"),
        ("device", "FakeMumbaiV2", "32", "False"),
        ("device", "FakeMumbaiV2", "32", "True"),
    ]
    assert all(float(r["mean"]) >= 8 for r in rows) and "| FakeMumbaiV2 + ZNE (1, 3) |" in text
    assert (
        "FakeMumbaiV2" not in run("paper_hardware_validation.py", *common, "--episodes", 1).split("| estimator")[0]
    )  # resumed
    assert len((tmp_path / "hardware.csv").read_text().splitlines()) == 5
    # a misspelt --model was trained and written there
    assert "no model at" in run(
        "paper_hardware_validation.py", "--model", tmp_path / "missing.zip", "--out", tmp_path / "bad", ok=False
    )
    assert not (tmp_path / "missing.zip").exists() and not (tmp_path / "bad").exists()
    for policy, buffer, message in (
        ("MlpPolicy", noisy_expert_transitions(20, seed=0), "has no VQC (an MlpPolicy?)"),
        ("VQCPolicy", collect_transitions("Acrobot-v1", 20, seed=0), "is a model of other spaces than CartPole-v1's"),
    ):
        BCQQ(policy, None, replay_buffer=buffer).save(tmp_path / "other.zip")
        assert message in run("paper_hardware_validation.py", "--model", tmp_path / "other.zip", "--out", tmp_path, ok=False)


@pytest.mark.slow
def test_engine_benchmark_runs_both_sides(tmp_path):
    """The engine-overhead benchmark on one trial: both sides run (each reads the dataset cache filled for both) and
    the round's ratio is printed."""
    text = run("bench_engine.py", "--trials", 1, "--steps", 1000, "--rounds", 1, "--workers", 1, "--out", tmp_path)
    assert text.count("  pool ") == 2 and text.count("  Ray Tune ") == 2 and "start-up" in text
    ratio = float(text.split("median of 1 rounds: ")[1].split("x")[0])
    assert ratio > 0
    assert all(len(list((tmp_path / side / "trials").iterdir())) == 1 for side in ("pool", "ray"))


def test_simulator_benchmark_refuses_sizes_it_cannot_run():
    assert "--qubits must lie in 1..20 (the simulator's budget), got [4, 25]" in run(
        "bench_simulator.py", "--qubits", 4, 25, ok=False
    )
    assert "--batches must be >= 1, got [32, 0]" in run("bench_simulator.py", "--batches", 32, 0, ok=False)
    assert "--repeats must be >= 1, got 0" in run("bench_simulator.py", "--repeats", 0, ok=False)


def test_script_help_shows_the_whole_docstring_and_the_defaults():
    sys.path.insert(0, str(SCRIPTS))
    try:
        from _common import script_parser
    finally:
        sys.path.remove(str(SCRIPTS))
    parser = script_parser("What it does, over\ntwo lines.\n\n    python scripts/x.py --seed 3\n\nMore about it.\n")
    parser.add_argument("--seed", type=int, default=0, help="the seed")
    parser.add_argument("--model", default=None, help="a model (default: train one)")
    parser.add_argument("--fast", action="store_true", help="go fast")
    text = parser.format_help()
    assert "What it does, over\ntwo lines." in text and "    python scripts/x.py --seed 3\n\nMore about it." in text
    assert "the seed (default: 0)" in text and "a model (default: train one)\n" in text and "go fast\n" in text
    assert "(default: None)" not in text and "(default: False)" not in text
    help_text = run("globality_test.py", "--help")
    assert (
        "until the pole falls or the\nreturn reaches 100,000 (an experiment" in help_text
        and "--workers N`` plays N episodes" in help_text
    )
