"""Experiments as specs on Ray Tune: the rows a grid gives, exact resume after a kill, failures, spec errors, a
Ray cluster joined by address, the rliable report."""

import csv
import json
import os
import pathlib
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time

import numpy as np
import pytest
import yaml

from sb3_bcqq.experiments import SpecError, load_spec, shipped_specs
from sb3_bcqq.experiments.results import write_report
from sb3_bcqq.experiments.runner import ExperimentError, run_experiment

SPEC = dict(
    name="tiny",
    env="CartPole-v1",
    datasets=dict(kind="noisy_expert", size=[25], epsilon=0.1, seeds=[0, 1]),
    agents=dict(
        vqc=dict(
            policy="VQCPolicy", learning_rate=0.001, policy_kwargs=dict(angle_scaling="cartpole", vqc_kwargs=dict(n_layers=2))
        ),
        mlp=dict(policy="MlpPolicy", learning_rate=0.0003, policy_kwargs=dict(net_arch=[4, 4])),
    ),
    seeds=[0],
    steps=400,
    evaluation=dict(every=100, episodes=2, seed=1000),
)


def write_spec(path, **changes):
    spec = json.loads(json.dumps(SPEC))
    spec.update(changes)
    path.write_text(yaml.safe_dump(spec))
    return path


def rows_of(out):
    with open(out / "evaluations.csv", newline="") as fh:
        return list(csv.DictReader(fh))


def session_processes(sid):
    """The processes left in a session (a driver's Ray head and workers share it), but this one."""
    listing = subprocess.run(["ps", "-eo", "pid=,sid="], capture_output=True, text=True).stdout.split("\n")
    pairs = [line.split() for line in listing if len(line.split()) == 2]
    return [int(pid) for pid, s in pairs if int(s) == sid and int(pid) != os.getpid()]


def kill_session(sid):
    """Kill every process of a session (a killed driver's Ray head and workers, which share it)."""
    for pid in session_processes(sid):
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass


def test_a_grid_gives_exactly_the_expected_rows_and_a_summary(tmp_path, capsys):
    spec = write_spec(tmp_path / "tiny.yml")
    with pytest.raises(ExperimentError, match="has no agent dqn; its agents: mlp, vqc"):
        run_experiment(spec, tmp_path / "out", agents=["mlp", "dqn"])
    assert not (tmp_path / "out").exists()  # refused before anything is written
    capsys.readouterr()
    first = run_experiment(spec, tmp_path / "out", workers=2, verbose=0, agents=["mlp"])
    printed = capsys.readouterr()
    assert "Configuration for experiment" not in printed.out + printed.err and "Trial status" not in printed.out  # quiet
    assert sorted(first.completed) == ["mlp__default__n25__d0__s0", "mlp__default__n25__d1__s0"] and first.left == 2
    assert "* vqc__default__n25__d1__s0: not run yet (continue with --resume)" in (tmp_path / "out" / "summary.md").read_text()
    summary = run_experiment(spec, tmp_path / "out", workers=2, verbose=0, resume=True)
    assert summary.already_done == 2 and len(summary.completed) == 2 and not summary.failed and summary.left == 0
    rows = rows_of(tmp_path / "out")
    keys = [(r["agent"], r["dataset_size"], r["dataset_seed"], r["seed"], r["step"]) for r in rows]
    expected = [(a, "25", str(d), "0", str(s)) for a in ("vqc", "mlp") for d in (0, 1) for s in (100, 200, 300, 400)]
    assert sorted(keys) == sorted(expected) and len(keys) == len(set(keys)) == 16
    for column in ("agent", "dataset_size", "dataset_seed", "seed", "step", "mean_return"):
        assert column in rows[0]
    text = (tmp_path / "out" / "summary.md").read_text()
    assert (
        "final IQM [95% CI]" in text
        and "| vqc | default | 25 | 2 (2 x 1) |" in text
        and "| mlp | default | 25 | 2 (2 x 1) |" in text
    )
    records = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert {r["agent"] for r in records} == {"vqc", "mlp"} and all(0 <= r["final_iqm"] <= 500 for r in records)
    assert (tmp_path / "out" / "learning_curves.png").exists() and (tmp_path / "out" / "performance_profiles.png").exists()
    assert write_report(tmp_path / "out") == text  # the report is rebuilt identically
    with pytest.raises(ExperimentError, match="pass --resume to continue it"):
        run_experiment(spec, tmp_path / "out", workers=1, verbose=0)
    other = write_spec(tmp_path / "other.yml", steps=500)
    with pytest.raises(ExperimentError, match="the keys steps differ"):
        run_experiment(other, tmp_path / "out", workers=1, verbose=0, resume=True)
    again = run_experiment(spec, tmp_path / "out", workers=1, verbose=0, resume=True)
    assert again.already_done == 4 and not again.completed and rows_of(tmp_path / "out") == rows
    # a spec that adds a training seed continues the run: its trials are added, the others kept as they are
    grown = write_spec(tmp_path / "grown.yml", seeds=[0, 1])
    more = run_experiment(grown, tmp_path / "out", workers=2, verbose=0, resume=True, agents=["mlp"])
    assert more.added == 4 and more.already_done == 4 and more.left == 2
    assert sorted(more.completed) == ["mlp__default__n25__d0__s1", "mlp__default__n25__d1__s1"]
    grown_rows = rows_of(tmp_path / "out")
    assert [r for r in grown_rows if r["seed"] == "0"] == rows and len(grown_rows) == 24
    assert json.loads((tmp_path / "out" / "spec.1.json").read_text()) == json.loads(json.dumps(SPEC))  # kept
    with pytest.raises(ExperimentError, match=r"keys seeds differ .*; e.g. mlp__default__n25__d0__s1 is left out\)"):
        run_experiment(spec, tmp_path / "out", workers=1, verbose=0, resume=True)  # it would drop the added trials


@pytest.mark.slow
def test_a_run_killed_mid_trial_and_resumed_gives_the_uninterrupted_table(tmp_path):
    spec = write_spec(
        tmp_path / "tiny.yml",
        steps=1200,
        evaluation=dict(every=200, episodes=2, seed=1000),
        datasets=dict(kind="noisy_expert", size=[25], epsilon=0.1, seeds=[0]),
    )
    run_experiment(spec, tmp_path / "straight", workers=1, verbose=0)

    def start(out, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL):
        """The run on the command line, in a session of its own (its Ray head and workers join it)."""
        command = [sys.executable, "-m", "sb3_bcqq", "experiment", "run", str(spec), "--out", str(out), "--workers", "1"]
        return subprocess.Popen([*command, "-v", "0"], start_new_session=True, stdout=stdout, stderr=stderr, text=True)

    out = tmp_path / "killed"
    process = start(out)
    first = out / "trials" / "vqc__default__n25__d0__s0" / "checkpoint" / "state.json"
    try:
        deadline = time.time() + 300
        while time.time() < deadline:  # kill after the first trial's second checkpoint, before its end
            if first.exists() and len(json.loads(first.read_text())["rows"]) >= 2:
                break
            time.sleep(0.05)
        else:
            pytest.fail("no checkpoint appeared")
    finally:
        kill_session(process.pid)
        process.wait()
    state = json.loads(first.read_text())
    assert 2 <= len(state["rows"]) < 6 and not (first.parent.parent / "result.json").exists()
    resumed = run_experiment(spec, out, workers=1, verbose=0, resume=True)
    assert not resumed.failed
    assert rows_of(out) == rows_of(tmp_path / "straight")  # no row lost, none twice, the same values
    assert (out / "summary.md").read_text() == (tmp_path / "straight" / "summary.md").read_text()
    # SIGTERM (a batch system's time limit) stops the run as Ctrl-C does: Tune ends its trials, the summary says what
    # is left, Ray's processes end with the run, and --resume goes on from the checkpoints
    out = tmp_path / "stopped"
    process = start(out, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    first = out / "trials" / "vqc__default__n25__d0__s0" / "checkpoint" / "state.json"
    try:
        deadline = time.time() + 300
        while not first.exists() and time.time() < deadline:
            time.sleep(0.05)
        process.send_signal(signal.SIGTERM)
        text = process.communicate(timeout=120)[0]
        deadline = time.time() + 10
        while session_processes(process.pid) and time.time() < deadline:
            time.sleep(0.1)
        left = session_processes(process.pid)
    finally:
        kill_session(process.pid)
    assert process.returncode == 1 and "1 stopped before their end (--resume continues them)" in text, text
    assert "Experiment has been interrupted" not in text and "Tuner.restore" not in text  # Tune's own advice: not ours
    assert not left
    run_experiment(spec, out, workers=1, verbose=0, resume=True)
    assert rows_of(out) == rows_of(tmp_path / "straight")


FAULTY_ENV = """
import gymnasium as gym
from gymnasium.envs.classic_control import CartPoleEnv


class FaultyCartPole(CartPoleEnv):
    def reset(self, *, seed=None, options=None):
        if seed == BAD_SEED:
            raise RuntimeError(f"cannot start from seed {seed}")
        return super().reset(seed=seed, options=options)


gym.register("FaultyCartPole-v1", entry_point=FaultyCartPole, max_episode_steps=500, reward_threshold=475.0)
"""


def test_a_failing_trial_is_reported_and_the_others_finish(tmp_path, monkeypatch):
    # a user's env (a module of theirs, on the driver's sys.path, imported by the workers too) with a fault that only
    # one trial meets: the first reset of collecting dataset seed 7 (collect_transitions draws it from default_rng(7))
    bad_seed = int(np.random.default_rng(7).integers(2**31))
    (tmp_path / "faulty_env.py").write_text(f"BAD_SEED = {bad_seed}\n" + FAULTY_ENV)
    monkeypatch.syspath_prepend(str(tmp_path))
    spec = write_spec(
        tmp_path / "bad.yml",
        env="faulty_env:FaultyCartPole-v1",
        agents=dict(
            good=dict(policy="MlpPolicy", policy_kwargs=dict(net_arch=[4]), dataset_seeds=[0]),
            bad=dict(policy="MlpPolicy", policy_kwargs=dict(net_arch=[4]), dataset_seeds=[7]),
        ),
        datasets=dict(kind="random", size=[25], seeds=[0, 7]),
        steps=200,
    )
    summary = run_experiment(spec, tmp_path / "out", workers=2, verbose=0)
    assert summary.completed == ["good__default__n25__d0__s0"]
    assert (
        list(summary.failed) == ["bad__default__n25__d7__s0"]
        and f"cannot start from seed {bad_seed}" in summary.failed["bad__default__n25__d7__s0"]
    )
    with open(tmp_path / "out" / "failures.csv", newline="") as fh:
        assert [r["trial"] for r in csv.DictReader(fh)] == ["bad__default__n25__d7__s0"]
    assert {r["agent"] for r in rows_of(tmp_path / "out")} == {"good"}
    listed = (tmp_path / "out" / "summary.md").read_text().split("Trials not complete:")[1]
    assert "bad__default__n25__d7__s0: " in listed and "cannot start from seed" in listed and "good__" not in listed
    # a record left by an earlier, interrupted run does not outlive the trial's completion
    with open(tmp_path / "out" / "failures.csv", "a", newline="") as fh:
        csv.writer(fh).writerow(["good__default__n25__d0__s0", "did not finish (interrupted: continue with --resume)"])
    assert "good__" not in write_report(tmp_path / "out", plots=False).split("Trials not complete:")[1]
    # with no trial complete the summary still lists why
    shutil.rmtree(tmp_path / "out" / "trials" / "good__default__n25__d0__s0")
    text = write_report(tmp_path / "out", plots=False)
    assert "Env faulty_env:FaultyCartPole-v1; 0 of 2 trials complete" in text and "No trial is complete yet." in text
    assert "bad__default__n25__d7__s0: " in text.split("Trials not complete:")[1] and "cannot start from seed" in text


def test_a_held_out_test_scores_each_runs_last_model_and_is_made_once(tmp_path):
    """With ``evaluation.test`` every trial ends with one test row of its last model (here at an early stop), on
    reset seeds no evaluation saw; the summary's final scores are the tests'; a trial killed after its last
    checkpoint tests the same model again, without a second row."""
    from sb3_bcqq import BCQQ, evaluate_seeded
    from sb3_bcqq.experiments.runner import run_in_process_pool
    from sb3_bcqq.experiments.trial import run_trial, trial_dir

    spec_path = write_spec(
        tmp_path / "tiny.yml",
        agents=dict(mlp=SPEC["agents"]["mlp"]),
        evaluation=dict(every=100, episodes=2, seed=1000, test=dict(episodes=3, seed=2000)),
        early_stopping=dict(rule="paper", threshold=1),  # every return reaches 1: the first evaluation stops
    )
    out = tmp_path / "out"
    run_in_process_pool(spec_path, out, workers=1)
    text = write_report(out, plots=False)
    rows = rows_of(out)
    spec = load_spec(spec_path)
    for trial in spec.trials():
        mine = [r for r in rows if r["trial"] == trial.key]
        assert [(r["step"], r["split"]) for r in mine] == [("100", "evaluation"), ("100", "test")]
        model = BCQQ.load(trial_dir(out, trial) / "checkpoint" / "model.zip")
        expected = evaluate_seeded(model, "CartPole-v1", 3, seed=2000)
        assert mine[1]["returns"] == " ".join(f"{r:g}" for r in expected)
        assert float(mine[1]["mean_return"]) == pytest.approx(float(np.mean(expected)))
    tests = np.array([float(r["mean_return"]) for r in rows if r["split"] == "test"])
    records = json.loads((out / "summary.json").read_text())
    assert len(records) == 1 and records[0]["final_mean"] == pytest.approx(tests.mean())
    assert records[0]["quarter_iqm"] == records[0]["final_iqm"]  # stopped at step 100 of 400: the policy held, tested
    assert "held-out test (3 episodes from reset seeds 2000-2002, which no evaluation sees)" in text
    # killed after the last checkpoint, before the result: the rerun tests the checkpoint's model, once
    trial = spec.trials()[0]
    before = (trial_dir(out, trial) / "evaluations.csv").read_text()
    (trial_dir(out, trial) / "result.json").unlink()
    (trial_dir(out, trial) / "evaluations.csv").unlink()
    run_trial(trial, out)
    assert (trial_dir(out, trial) / "evaluations.csv").read_text() == before


def test_spec_errors_name_the_file_and_the_key(tmp_path):
    cases = [
        (dict(steps=0), "'steps' must be a positive integer"),
        (dict(colour="red"), "'colour' is not a spec key"),
        (dict(datasets=dict(kind="expert", size=[25])), "'datasets.kind' must be one of"),
        (dict(datasets=dict(kind="random")), "'datasets.size' is required"),
        (dict(agents=dict(a=dict(policy="CnnPolicy"))), "'agents.a.policy' must be MlpPolicy or VQCPolicy"),
        (dict(agents=dict(a=dict(policy="MlpPolicy", learnin_rate=0.1))), "'agents.a.learnin_rate' is not a BCQQ argument"),
        (dict(evaluation=dict(every=0)), "'evaluation.every' must be a positive integer"),
        (dict(early_stopping=dict(rule="never")), "'early_stopping.rule' must be one of"),
        (dict(evaluation=dict(test=dict(episodes=10))), r"'evaluation.test' takes the keys episodes and seed \(e.g."),
        (dict(evaluation=dict(test=dict(episodes=0, seed=2000))), "'evaluation.test.episodes' must be a positive integer"),
        (
            dict(evaluation=dict(seed=1000, episodes=10, test=dict(episodes=20, seed=995))),
            r"'evaluation.test.seed' its reset seeds 995-1014 overlap the evaluations' \(1000-1009\): a held-out test",
        ),
        (
            dict(early_stopping=dict(rule="authors"), evaluation=dict(test=dict(episodes=10, seed=5004))),
            r"'evaluation.test.seed' its reset seeds 5004-5013 overlap the authors' early stopping's \(5000-5007\)",
        ),
        (dict(search=dict(grid=dict(learning_rate=[]))), "'search.grid.learning_rate' must be a non-empty list"),
        (dict(datasets=dict(kind="file", path="missing.npz")), "'datasets.path' names"),
        (dict(seeds="zero"), "'seeds' must be an integer or a list of integers"),
        (dict(agents=dict(a=dict(policy="MlpPolicy", net_arch=[4]))), "'agents.a.net_arch' is a policy option: put it un"),
        (dict(search=dict(grid={"vqc_kwargs.n_layers": [1]})), "'search.grid.vqc_kwargs.n_layers' is a policy option: wri"),
        (dict(seeds=[0, 1, 0]), "'seeds' lists 0 more than once; give each value once"),  # named as such
        (dict(datasets=dict(kind="random", size=[25, 25])), "'datasets.size' lists 25 more than once"),
        (dict(datasets=dict(kind="random", size=[25], seeds=[3, 3])), "'datasets.seeds' lists 3 more than once"),
        (dict(search=dict(grid=dict(tau=[0.1, 0.1]))), "'search.grid.tau' lists 0.1 more than once"),
        (
            dict(search=dict(grid={"policy_kwargs.angle_scaling": ["a b", "a_b"]})),
            r"two trials share the name mlp__angle_scaling=a_b__n25__d0__s0 \(a trial's name keeps only the letters",
        ),
        (
            dict(datasets=dict(kind="random", size=[25], epsilon=0.1)),  # a random buffer has no epsilon: refused, not ignored
            "'datasets.epsilon' applies to kind 'noisy_expert' only, not 'random'; leave it out",
        ),
        (dict(datasets=dict(kind="random", size=[25], path="d.npz")), "'datasets.path' applies to kind 'file' only"),
        (
            dict(agents=dict(a=dict(policy="VQCPolicy", policy_kwargs=dict(vqc_kwargs=dict(n_layer=3))))),
            r"'agents.a' vqc_kwargs 'n_layer': not an argument of the VQC",  # at load, before any trial
        ),
        (dict(seeds=[0, -1]), r"'seeds' must be an integer or a list of integers, each >= 0, got \[0, -1\]"),
        (dict(datasets=dict(kind="random", size=[0], seeds=[0])), "'datasets.size' must be an integer .* each >= 1"),
        (dict(datasets=dict(kind="random", size=[25], seeds=[-3])), "'datasets.seeds' must be .* each >= 0"),
        (dict(env="CartPol-v1"), "'env' is not a registered gymnasium id .*Did you mean: `CartPole`"),
        (dict(env="no_such_module:Env-v0"), "'env' is not a registered gymnasium id .*No module named 'no_such_module'"),
        (dict(agents=dict(a=dict(policy="MlpPolicy", gamma="0.9"))), "'agents.a.gamma' must be a number, got the string"),
        (dict(name="runs/tiny"), r"'name' must be a name without '/' \(it names a folder\), got 'runs/tiny'"),
        (dict(agents={"my/agent": dict(policy="MlpPolicy")}), r"'agents.my/agent' must be named without '/'"),
        (dict(agents={"..": dict(policy="MlpPolicy")}), r"'agents...' must be named without '/'"),
        (dict(agents=dict(a=dict(policy="MlpPolicy", policy_kwargs=[4]))), "'agents.a.policy_kwargs' must be a mapping"),
        (dict(evaluation=dict(seed=-1)), r"'evaluation.seed' must be an integer >= 0 \(a reset seed\), got -1"),
        (dict(early_stopping=dict(rule="paper", threshold="high")), "'early_stopping.threshold' must be a number"),
        (  # the paper's rule checks at the evaluations: an every of its own would be ignored
            dict(early_stopping=dict(rule="paper", every=100)),
            "'early_stopping.every' applies to the rule 'authors' only .* every evaluation.every steps",
        ),
        (  # Acrobot's returns lie in -500..0: the default 500 would never stop a run
            dict(
                env="Acrobot-v1",
                datasets=dict(kind="random", size=[20]),
                early_stopping=dict(rule="paper"),
                agents=dict(a=dict(policy="MlpPolicy")),
            ),
            "'early_stopping.threshold' is needed for env Acrobot-v1: the default, 500, is the registered CartPole-v1's "
            "largest return",
        ),
        (dict(summary=dict(bootstrap=0)), "'summary.bootstrap' must be a positive integer, got 0"),
        (dict(agents=dict(a=dict(policy="MlpPolicy", threshold=1.5))), r"'agents.a' threshold must lie in \[0, 1\], got 1.5"),
        (dict(search=dict(grid=dict(tau=[0.5, 0.0]))), r"'agents.mlp \(search point tau=0.0\)' tau must lie in \(0, 1\]"),
        (dict(search=dict(grid=dict(threshold=[0.3, "0.1"]))), "'search.grid.threshold' must be a number, got the string"),
        (
            dict(agents=dict(a=dict(policy="MlpPolicy", policy_kwargs=dict(net_arh=[4])))),
            r"'agents.a' policy_kwargs 'net_arh': not an option of the policy BCQQPolicy; did you mean 'net_arch'\? \(its "
            r"options: activation_fn, .*net_arch",
        ),
        (
            dict(agents=dict(a=dict(policy="VQCPolicy", policy_kwargs=dict(exploration_rate=2)))),
            r"'agents.a' exploration_rate must lie in \[0, 1\], got 2",
        ),
        (
            dict(search=dict(grid={"policy_kwargs.net_arch": [[4], [0]]})),
            r"'agents.mlp \(search point net_arch=\[0\]\)' net_arch must be a list of hidden-layer sizes",
        ),
        # a search over what every trial sets itself, or over a policy that does not exist
        (dict(search=dict(grid=dict(seed=[1, 2]))), r"'search.grid.seed' is set by the runner, not the spec \(training"),
        (dict(search=dict(grid=dict(policy=["MlpPolicy", "CnnPolicy"]))), "'search.grid.policy' must list MlpPolicy or"),
        # values only building the networks refuses: at load, not in every trial of the grid
        (
            dict(agents=dict(a=dict(policy="VQCPolicy", policy_kwargs=dict(vqc_kwargs=dict(n_layers=0))))),
            "'agents.a' n_qubits and n_layers must be >= 1, got 4 and 0",
        ),
        (
            dict(agents=dict(a=dict(policy="VQCPolicy", policy_kwargs=dict(angle_scaling="cartpol")))),
            "'agents.a' Unknown angle scaling 'cartpol'; use one of",
        ),
        (
            dict(agents=dict(a=dict(policy="VQCPolicy", policy_kwargs=dict(vqc_kwargs=dict(n_qubits=30))))),
            "'agents.a' A VQC on 30 qubits .* over the simulator's limit of 20 qubits",
        ),
        (
            dict(agents=dict(a=dict(policy="MlpPolicy", policy_kwargs=dict(optimizer_kwargs=dict(amsgrd=True))))),
            r"'agents.a' optimizer_kwargs 'amsgrd': not an argument of Adam \(its arguments: amsgrad,",
        ),
        (
            dict(agents=dict(a=dict(policy="MlpPolicy", policy_kwargs=dict(optimizer_class="Adamax")))),
            "'agents.a' optimizer_class 'Adamax' is not a class known by name here; use one of Adam, AdamW, SGD, RMSprop",
        ),
        (  # a VQC option on an MLP agent would be ignored
            dict(agents=dict(a=dict(policy="MlpPolicy", policy_kwargs=dict(angle_scaling="cartpole")))),
            r"'agents.a' angle_scaling shapes networks this policy does not have \(Q-network 'mlp', .* leave it out",
        ),
    ]
    for changes, message in cases:
        path = write_spec(tmp_path / "spec.yml", **changes)
        with pytest.raises(SpecError, match=message) as err:
            load_spec(path)
        assert str(path) in str(err.value)
    missing = tmp_path / "missing.yml"
    missing.write_text(yaml.safe_dump({k: v for k, v in SPEC.items() if k != "env"}))
    with pytest.raises(SpecError, match="'env' is required"):
        load_spec(missing)
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "summary.md").write_text("a file of the user's")
    with pytest.raises(ExperimentError, match="mine holds other files and no experiment; give --out an empty or new"):
        run_experiment(write_spec(tmp_path / "spec.yml"), tmp_path / "mine")
    assert (tmp_path / "mine" / "summary.md").read_text() == "a file of the user's"
    assert [p.name for p in (tmp_path / "mine").iterdir()] == ["summary.md"]
    cpus = len(os.sched_getaffinity(0))  # one busy process per trial: more than the CPUs only competes for them
    with pytest.raises(ExperimentError, match=f"workers={cpus + 1} is more than the {cpus} CPUs of this machine"):
        run_experiment(write_spec(tmp_path / "spec.yml"), tmp_path / "many", workers=cpus + 1)
    assert not (tmp_path / "many").exists()
    # a dataset cache filled in advance is the run's own (the engine benchmark fills one for both of its sides)
    from sb3_bcqq.experiments.runner import prepare_folder

    (tmp_path / "cached" / "datasets").mkdir(parents=True)
    prepare_folder(load_spec(write_spec(tmp_path / "spec.yml")), tmp_path / "cached", resume=False)
    assert sorted(p.name for p in (tmp_path / "cached").iterdir()) == ["datasets", "spec.json", "trials.json"]


def test_a_stored_dataset_is_checked_against_the_env_when_the_spec_loads(tmp_path, monkeypatch):
    from sb3_bcqq import collect_transitions, load_npz, save_npz
    from sb3_bcqq.data import buffer_arrays
    from sb3_bcqq.experiments.runner import run_in_process_pool

    save_npz(collect_transitions("Acrobot-v1", 30, seed=0), tmp_path / "acrobot.npz")
    monkeypatch.chdir(tmp_path)
    file_data = dict(kind="file", path="acrobot.npz", size=[20])
    agents = dict(mlp=dict(policy="MlpPolicy", policy_kwargs=dict(net_arch=[8])))  # SPEC's VQC has CartPole's scaling
    spec = load_spec(write_spec(tmp_path / "spec.yml", env="Acrobot-v1", datasets=file_data, agents=agents))
    assert spec.datasets["path"] == str(tmp_path / "acrobot.npz")  # absolute: trials run in other folders
    cases = [
        (dict(datasets=file_data), r"'datasets.path' holds data of the spaces Box.*not those of env CartPole-v1"),
        (dict(env="Acrobot-v1", datasets=dict(file_data, size=[40])), "'datasets.size' asks for 40 transitions; .* 30"),
        (dict(datasets=dict(kind="minari", id="cartpole/none-v0")), "'datasets.id' cannot be read: Dataset cartpole/none"),
        (  # every dataset seed would read the same first 20 rows: three "datasets" of one
            dict(env="Acrobot-v1", datasets=dict(file_data, seeds=[0, 1, 2])),
            "'datasets.seeds' names 3 datasets of one file dataset, and without 'sample' every one would read the same",
        ),
        (dict(env="Acrobot-v1", datasets=dict(file_data, sample="rows")), "'datasets.sample' must be one of"),
        (dict(env="Acrobot-v1", datasets=dict(file_data, size=[30], sample="episodes")), "asks for 30 of the dataset's 30"),
        (dict(datasets=dict(kind="random", size=[20], sample="episodes")), "'datasets.sample' applies to kind 'minari' and"),
        (  # 30 steps of Acrobot are part of one episode
            dict(env="Acrobot-v1", datasets=dict(file_data, sample="episodes")),
            "'datasets.sample' episodes: the dataset holds one episode, the same for every seed; use transitions",
        ),
    ]
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    for changes, message in cases:
        with pytest.raises(SpecError, match=message):
            load_spec(write_spec(tmp_path / "spec.yml", agents=agents, **changes))
    # with sample, each dataset seed trains on its own draw from the file
    sampled = dict(file_data, seeds=[0, 1], sample="transitions")
    path = write_spec(tmp_path / "spec.yml", env="Acrobot-v1", datasets=sampled, agents=agents, steps=20)
    run_in_process_pool(path, tmp_path / "out", workers=1)
    write_report(tmp_path / "out", plots=False)
    assert sorted((r["dataset_seed"], r["step"]) for r in rows_of(tmp_path / "out")) == [("0", "20"), ("1", "20")]
    cached = {p.stem: buffer_arrays(load_npz(p))["obs"] for p in (tmp_path / "out" / "datasets").glob("*.npz")}
    assert sorted(cached) == ["file_acrobot-npz_transitions_n20_d0", "file_acrobot-npz_transitions_n20_d1"]
    first, second = cached.values()
    assert len(first) == len(second) == 20 and not np.array_equal(first, second)


@pytest.mark.filterwarnings("ignore:1 episode.s. end without termination")  # the d3rlpy dump's last, as d3rlpy reads it
def test_an_sb3_replay_buffer_and_a_d3rlpy_dump_are_file_datasets_sampled_by_episodes(tmp_path):
    from stable_baselines3 import DQN
    from stable_baselines3.common.env_util import make_vec_env

    from sb3_bcqq.data.buffers import buffer_arrays, episode_bounds
    from sb3_bcqq.experiments.datasets import build_dataset, read_file

    # a DQN's buffer of two envs side by side (it acts at random before learning starts)
    dqn = DQN("MlpPolicy", make_vec_env("CartPole-v1", n_envs=2, seed=0), buffer_size=2000, learning_starts=5000, seed=0)
    dqn.learn(400)
    dqn.save_replay_buffer(tmp_path / "dqn_buffer.pkl")
    h5 = pathlib.Path(__file__).parent / "data" / "d3rlpy_cartpole.h5"
    for path, size in ((tmp_path / "dqn_buffer.pkl", 60), (h5, 20)):
        datasets = dict(kind="file", path=str(path), size=[size], seeds=[0, 1], sample="episodes")
        spec = load_spec(write_spec(tmp_path / "spec.yml", datasets=datasets))
        whole = buffer_arrays(read_file(path, spec.env))
        episodes = {whole["obs"][start].tobytes(): whole["obs"][start:end] for start, end in episode_bounds(whole)}
        assert 2 < len(episodes) < 30  # whole episodes of 400 rows of two envs, not one-row pieces
        drawn = []
        for trial in spec.trials()[:2]:  # dataset seeds 0 and 1
            data = buffer_arrays(build_dataset(trial.dataset, spec.env))
            assert len(data["action"]) == size
            for start, end in episode_bounds(data)[:-1]:  # whole episodes of the file, each one env's steps in order
                np.testing.assert_array_equal(data["obs"][start:end], episodes[data["obs"][start].tobytes()])
            drawn.append(data["obs"])
        assert not np.array_equal(*drawn)
    with pytest.raises(SpecError, match=r"'datasets.path' cannot be read: .*unknown dataset format '.csv'"):
        (tmp_path / "d.csv").write_text("obs,action\n")
        load_spec(write_spec(tmp_path / "spec.yml", datasets=dict(kind="file", path=str(tmp_path / "d.csv"))))


def test_activation_and_optimizer_classes_and_schedules_are_named_in_a_spec(tmp_path):
    import torch as th

    from sb3_bcqq import BCQQ
    from sb3_bcqq.experiments.trial import run_trial

    named = dict(net_arch=[4], activation_fn="Tanh", optimizer_class="torch.optim.RMSprop", optimizer_kwargs=dict(alpha=0.9))
    agent = dict(policy="MlpPolicy", learning_rate="lin_1e-3", policy_kwargs=named)  # rl-zoo's linear schedule
    spec = load_spec(write_spec(tmp_path / "spec.yml", agents=dict(m=agent), steps=10))
    assert spec.trials()[0].kwargs["policy_kwargs"]["activation_fn"] == "Tanh"  # trial.json keeps the names
    assert spec.trials()[0].kwargs["learning_rate"] == "lin_1e-3"
    for rate, message in (("lin_0", "'agents.m' learning_rate 'lin_0': a linear schedule is written"), ("1e-3x", "string")):
        with pytest.raises(SpecError, match=message):
            load_spec(write_spec(tmp_path / "bad.yml", agents=dict(m=dict(agent, learning_rate=rate)), steps=10))
    (tmp_path / "trials.json").write_text(json.dumps([t.as_dict() for t in spec.trials()]))
    run_trial(spec.trials()[0], tmp_path)
    model = BCQQ.load(tmp_path / "trials" / spec.trials()[0].key / "checkpoint" / "model.zip")
    assert [type(m) for m in model.q_net.modules() if not isinstance(m, (th.nn.Linear, th.nn.Sequential))][-1:] == [th.nn.Tanh]
    assert isinstance(model.policy.optimizer, th.optim.RMSprop) and model.policy.optimizer.defaults["alpha"] == 0.9
    assert model.learning_rate(0.5) == pytest.approx(5e-4) and model.policy.optimizer.param_groups[0]["lr"] == pytest.approx(
        1e-4
    )


def test_exponent_floats_in_a_spec_are_numbers(tmp_path):
    """PyYAML alone reads ``1e-3`` (no dot: a YAML 1.1 string) as text; a spec reads it as YAML 1.2 and JSON do."""
    text = write_spec(tmp_path / "spec.yml").read_text().replace("learning_rate: 0.001", "learning_rate: 1e-3")
    assert "learning_rate: 1e-3" in text and yaml.safe_load(text)["agents"]["vqc"]["learning_rate"] == "1e-3"
    (tmp_path / "spec.yml").write_text(text + "search: {grid: {tau: [5e-3, 1E-2]}, agents: [mlp]}\n")
    spec = load_spec(tmp_path / "spec.yml")
    assert spec.agents["vqc"]["learning_rate"] == 0.001 and spec.search["grid"]["tau"] == [0.005, 0.01]
    assert yaml.safe_load("x: 1e-3") == {"x": "1e-3"}  # PyYAML's own loader is left as it is


def test_the_summary_counts_runs_solved_at_the_envs_registered_threshold(tmp_path):
    mlp = dict(mlp=SPEC["agents"]["mlp"])  # the VQC agent's CartPole angle scaling needs CartPole's 4 features
    lake = dict(env="FrozenLake-v1", datasets=dict(kind="random", size=[25], seeds=[0]), agents=mlp)
    envs = [("CartPole-v1", 475.0), ("FrozenLake-v1", 0.7)]
    envs.append(("gymnasium.envs.toy_text:FrozenLake-v1", 0.7))  # gymnasium.make's module:id form
    for env, threshold in envs:
        spec = load_spec(write_spec(tmp_path / "spec.yml", env=env, datasets=lake["datasets"], agents=mlp))
        assert spec.summary["threshold"] == threshold
    given = write_spec(tmp_path / "spec.yml", **lake, summary=dict(threshold=0.5))
    assert load_spec(given).summary["threshold"] == 0.5
    # an env that registers none (CliffWalking-v1, a user's own env): the spec must give it
    message = r"'summary.threshold' is needed: env CliffWalking-v1 registers no reward_threshold"
    with pytest.raises(SpecError, match=message):
        load_spec(write_spec(tmp_path / "spec.yml", env="CliffWalking-v1", datasets=lake["datasets"], agents=mlp))
    cliff = write_spec(
        tmp_path / "spec.yml", env="CliffWalking-v1", datasets=lake["datasets"], agents=mlp, summary=dict(threshold=1)
    )
    assert load_spec(cliff).summary["threshold"] == 1


def test_the_shipped_specs_load_and_expand():
    names = shipped_specs()
    assert {"noisy-expert", "noisy-expert-tuning", "random-buffers", "reproduction-study"} <= set(names)
    for name in names:
        spec = load_spec(name)
        assert spec.trials()
    noisy = load_spec("noisy-expert")
    trials = noisy.trials()
    vqc = {(t.dataset["size"], t.dataset["seed"], t.seed) for t in trials if t.agent == "vqc"}
    assert len(vqc) == 3 * 10 * 3  # three sizes, 10 datasets, 3 seeds
    reported = {t.dataset["seed"] for t in trials}
    confirming = {t.dataset["seed"] for t in load_spec("noisy-expert-confirm").trials()}
    assert len(confirming) == 10 and not confirming & reported  # a second look, on datasets of its own
    tuning_specs = [name for name in names if name.startswith("noisy-expert-tuning")]
    assert len(tuning_specs) >= 3
    for name in tuning_specs:  # settings chosen on other datasets than reported on
        assert not {t.dataset["seed"] for t in load_spec(name).trials()} & (reported | confirming), name
    lake = {t.dataset["seed"] for t in load_spec("frozen-lake").trials()}
    assert lake and not {t.dataset["seed"] for t in load_spec("frozen-lake-tuning").trials()} & lake
    table = load_spec("random-buffers").trials()
    assert {
        (t.dataset["size"], len({u.dataset["seed"] for u in table if u.dataset["size"] == t.dataset["size"]})) for t in table
    } == {(100, 5), (10_000, 5), (1_000_000, 3)}


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_joining_a_ray_cluster_by_address(tmp_path):
    """``ray start --head`` on this machine, the experiment joins it with --address, the cluster is stopped after;
    an address where no cluster answers ends at once (Ray waits a minute), before anything is written."""
    port = _free_port()
    spec = write_spec(tmp_path / "tiny.yml", agents=dict(mlp=SPEC["agents"]["mlp"]), steps=200)
    for address, message in [
        (f"127.0.0.1:{port}", f"No Ray cluster answers at 127.0.0.1:{port} .*; start one there with `ray start --head"),
        ("head-node", "--address must be auto or HOST:PORT"),
    ]:
        with pytest.raises(ExperimentError, match=message):
            run_experiment(spec, tmp_path / "out", address=address)
        assert not (tmp_path / "out").exists()
    head = subprocess.Popen(
        [
            os.path.join(os.path.dirname(sys.executable), "ray"),
            "start",
            "--head",
            f"--port={port}",
            "--num-cpus=2",
            "--include-dashboard=false",
            "--block",
        ],
        start_new_session=True,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        for _ in range(60):
            out = subprocess.run(
                [
                    sys.executable,
                    "-m",
                    "sb3_bcqq",
                    "experiment",
                    "run",
                    str(spec),
                    "--out",
                    str(tmp_path / "out"),
                    "--address",
                    f"127.0.0.1:{port}",
                    "-v",
                    "0",
                ],
                capture_output=True,
                text=True,
                check=False,
            )
            if out.returncode == 0 or not any(m in out.stderr for m in ("Failed to connect", "No Ray cluster answers")):
                break
            time.sleep(1)  # the head is still starting
        assert out.returncode == 0, out.stderr[-2000:]
        assert "2 trials run, 0 already done, 0 failed" in out.stdout
        assert len(rows_of(tmp_path / "out")) == 4
    finally:
        kill_session(head.pid)
        head.wait()
        address_file = pathlib.Path(tempfile.gettempdir(), "ray", "ray_current_cluster")
        if address_file.exists() and address_file.read_text().strip().endswith(f":{port}"):
            address_file.unlink()  # the killed head's address: a later ray.init() would try to join it


def test_a_local_ray_is_stopped_monitor_first_and_a_joined_cluster_is_left_alone():
    from types import SimpleNamespace

    import ray._private.node

    from sb3_bcqq.experiments.runner import _shutdown

    calls = []
    node = SimpleNamespace(kill_monitor=lambda check_alive: calls.append(f"kill_monitor(check_alive={check_alive})"))
    fake = SimpleNamespace(
        _private=SimpleNamespace(worker=SimpleNamespace(_global_node=node)), shutdown=lambda: calls.append("shutdown")
    )
    _shutdown(fake, local=True)
    assert calls == ["kill_monitor(check_alive=False)", "shutdown"]
    calls.clear()
    _shutdown(fake, local=False)  # a cluster joined by address keeps its monitor
    assert calls == ["shutdown"]
    calls.clear()
    fake._private.worker._global_node = None  # a Ray without a local node still shuts down
    _shutdown(fake, local=True)
    assert calls == ["shutdown"]
    calls.clear()

    def refuse(check_alive):
        raise RuntimeError("no such process")

    fake._private.worker._global_node = SimpleNamespace(kill_monitor=refuse)  # so does one whose monitor cannot be stopped
    _shutdown(fake, local=True)
    assert calls == ["shutdown"]
    del fake._private.worker  # and one without that module
    _shutdown(fake, local=True)
    assert calls == ["shutdown", "shutdown"]
    # the installed Ray has the node method this relies on, and the module attribute that holds the node
    assert callable(ray._private.node.Node.kill_monitor) and hasattr(ray._private.worker, "_global_node")


def test_environment_settings_hold_inside_the_block_and_are_undone_after_it(monkeypatch):
    from sb3_bcqq.experiments.runner import _environment

    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    monkeypatch.setenv("TUNE_DISABLE_AUTO_CALLBACK_LOGGERS", "0")
    with _environment(OMP_NUM_THREADS="1", TUNE_DISABLE_AUTO_CALLBACK_LOGGERS="1"):
        assert os.environ["OMP_NUM_THREADS"] == "1" and os.environ["TUNE_DISABLE_AUTO_CALLBACK_LOGGERS"] == "1"
    assert "OMP_NUM_THREADS" not in os.environ and os.environ["TUNE_DISABLE_AUTO_CALLBACK_LOGGERS"] == "0"
    with pytest.raises(KeyError), _environment(OMP_NUM_THREADS="1"):
        raise KeyError("inside")
    assert "OMP_NUM_THREADS" not in os.environ  # undone after an error too


def test_confidence_intervals_do_not_depend_on_numpy_global_state():
    import numpy as np
    from rliable import metrics

    from sb3_bcqq.experiments.results import _interval

    scores = dict(final=np.array([347.9, 281.0, 500.0, 220.3, 473.4, 104.3, 500.0]))
    iqm = lambda x: np.array([metrics.aggregate_iqm(x)])  # noqa: E731
    found = []
    for global_seed in (1, 2):
        np.random.seed(global_seed)
        expected_next = np.random.RandomState(global_seed).random_sample(2)[1]
        np.random.random_sample()
        found.append(_interval(scores, iqm, reps=500)[1]["final"][:, 0])
        assert np.random.random_sample() == expected_next  # the caller's stream goes on where it was
    assert np.array_equal(found[0], found[1]) and found[0][0] < found[0][1]


def test_the_spread_between_datasets_and_seeds():
    from sb3_bcqq.experiments.results import dataset_seed_table

    def row(agent, dataset, seed, value, step=1000):
        return dict(
            agent=agent,
            config="default",
            dataset_size="25",
            dataset_seed=str(dataset),
            seed=str(seed),
            step=str(step),
            mean_return=str(value),
        )

    # dataset 0 solved by both seeds, dataset 1 by neither, dataset 2 (one seed) left out; an early row is not final
    finals = {(0, 0): 500.0, (0, 1): 500.0, (1, 0): 100.0, (1, 1): 300.0, (2, 0): 480.0}
    rows = [row("vqc", d, s, v) for (d, s), v in finals.items()] + [row("vqc", 1, 1, 500.0, step=500)]
    # grand mean 350 over the four runs: SS_total 110,000, SS_between 2 (150^2 + 150^2) = 90,000
    assert dataset_seed_table(rows, 475.0).splitlines()[2] == "| vqc | default | 25 | 2 (4 runs) | 1 | 0 | 1 | 0.82 |"
    mixed = [*rows, row("vqc", 1, 2, 490.0)]
    assert dataset_seed_table(mixed, 475.0).splitlines()[2].endswith("| 2 (5 runs) | 1 | 1 | 0 | 0.39 |")
    assert dataset_seed_table([row("mlp", d, 0, 200.0) for d in range(3)], 475.0) == ""  # one seed per dataset
    one = [row("vqc", 0, s, v) for s, v in enumerate((100.0, 300.0))]  # one dataset has no variance between datasets
    assert dataset_seed_table(one, 475.0).splitlines()[2] == "| vqc | default | 25 | 1 (2 runs) | 0 | 0 | 1 | - |"


def test_the_summary_shows_scores_of_a_fraction_of_one_with_their_digits():
    from sb3_bcqq.experiments.results import summary_table

    def rows(values, scale):
        return [
            dict(
                agent="a",
                config="default",
                dataset_size="1000",
                dataset_seed=str(d),
                seed="0",
                step="1000",
                mean_return=str(v * scale),
            )
            for d, v in enumerate(values)
        ]

    lake, _ = summary_table(rows([0.74, 0.5, 0.625, 0.7], 1.0), [], threshold=0.7, reps=200)
    assert "| runs >= 0.7 |" in lake.splitlines()[0]
    assert lake.splitlines()[2].startswith("| a | default | 1000 | 4 (4 x 1) | 0.662 [") and "| 2/4 (50%) |" in lake
    cart, _ = summary_table(rows([0.74, 0.5, 0.625, 0.7], 500.0), [], threshold=475.0, reps=200)
    assert cart.splitlines()[2].startswith("| a | default | 1000 | 4 (4 x 1) | 331.2 [") and "| 0/4 (0%) |" in cart
