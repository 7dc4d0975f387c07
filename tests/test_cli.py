"""The command line as an experiment tool (rl-zoo's conventions): collect -> train -> evaluate, options, errors."""

import collections
import json
import re
import shutil
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3 import DQN, PPO

from sb3_bcqq import BCQQ, cli, evaluate_seeded, load_npz
from sb3_bcqq.cli import main, parse_hyperparams
from sb3_bcqq.data import buffer_arrays


def run_cli(*args, ok=True):
    """(stdout, stderr) of ``python -m sb3_bcqq ARGS`` in a fresh process."""
    out = subprocess.run([sys.executable, "-m", "sb3_bcqq", *map(str, args)], capture_output=True, text=True, check=False)
    assert (out.returncode == 0) is ok, out.stderr[-3000:]
    return out.stdout, out.stderr


# runs ``main`` on each argument list in turn, as ``python -m sb3_bcqq`` would, and prints (exit code, stderr) of each
_CASES_DRIVER = """
import contextlib, io, json, sys
from sb3_bcqq.cli import main
results = []
for args in json.loads(sys.argv[1]):
    err, code = io.StringIO(), 0
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        try:
            main(args)
        except SystemExit as exit:
            code = exit.code
    results.append((code, err.getvalue()))
print(json.dumps(results))
"""


def run_cli_cases(cases: list[list]) -> list[tuple[int, str]]:
    """(exit code, stderr) of the command line on each argument list, all in one fresh process."""
    args = json.dumps([[str(a) for a in case] for case in cases])
    out = subprocess.run([sys.executable, "-c", _CASES_DRIVER, args], capture_output=True, text=True, check=False)
    assert out.returncode == 0, out.stderr[-3000:]
    return [tuple(r) for r in json.loads(out.stdout)]


def test_collect_from_a_dqn_zip_train_with_hyperparams_and_evaluate_without_env(tmp_path, capsys):
    DQN("MlpPolicy", "Acrobot-v1", learning_starts=0, buffer_size=500, seed=0).learn(100).save(tmp_path / "dqn.zip")
    data, model = tmp_path / "acrobot.npz", tmp_path / "model.zip"
    main(
        [
            "collect",
            "--env",
            "Acrobot-v1",
            "--policy",
            str(tmp_path / "dqn.zip"),
            "--n",
            "200",
            "--epsilon",
            "0.2",
            "--out",
            str(data),
        ]
    )
    main(
        [
            "train",
            "--data",
            str(data),
            "--steps",
            "30",
            "--policy",
            "MlpPolicy",
            "--hyperparams",
            "batch_size:64",
            "gamma:0.95",
            "policy_kwargs:{'net_arch': [16]}",
            "--out",
            str(model),
        ]
    )
    trained = BCQQ.load(model)
    assert (trained.batch_size, trained.gamma, trained.policy.net_arch) == (64, 0.95, [16])
    assert trained.env_id == "Acrobot-v1" and trained.action_space.n == 3
    main(["evaluate", "--model", str(model), "--episodes", "2"])
    out = capsys.readouterr().out
    assert "saved 200 transitions of Acrobot-v1" in out and "Acrobot-v1, 2 episodes (seeds 1000..1001)" in out


def test_collect_normalises_what_an_rl_zoo_model_sees_with_its_saved_statistics(tmp_path, capsys):
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    run = tmp_path / "logs" / "ppo" / "CartPole-v1_1"  # rl-zoo's layout
    (run / "CartPole-v1").mkdir(parents=True)
    PPO("MlpPolicy", "CartPole-v1", n_steps=64, batch_size=32, seed=0).save(run / "CartPole-v1.zip")
    stats = VecNormalize(DummyVecEnv([lambda: gym.make("CartPole-v1")]))
    stats.obs_rms.mean, stats.obs_rms.var = np.full(4, 3.0), np.full(4, 0.01)  # every observation seen far off
    stats.save(run / "CartPole-v1" / "vecnormalize.pkl")
    common = ["collect", "--policy", str(run / "CartPole-v1.zip"), "--n", "40"]
    main([*common, "--out", str(tmp_path / "zoo.npz")])
    assert f"normalised with {run / 'CartPole-v1' / 'vecnormalize.pkl'}" in capsys.readouterr().out
    main([*common, "--vecnormalize", "none", "--out", str(tmp_path / "raw.npz")])
    assert "normalised" not in capsys.readouterr().out
    zoo, raw = buffer_arrays(load_npz(tmp_path / "zoo.npz")), buffer_arrays(load_npz(tmp_path / "raw.npz"))
    assert np.abs(zoo["obs"]).max() < 3 and not np.array_equal(zoo["action"], raw["action"])  # the env's own data
    # the behaviour policy evaluated on the episodes a BCQQ model is evaluated on, seeing what it saw in training
    main(["evaluate", "--model", str(run / "CartPole-v1.zip"), "--env", "CartPole-v1", "--episodes", "3"])
    printed = capsys.readouterr().out
    ppo = PPO.load(run / "CartPole-v1.zip")
    expected = evaluate_seeded(
        lambda obs: ppo.predict(stats.normalize_obs(obs), deterministic=True)[0], "CartPole-v1", 3, 1000
    )
    assert "normalised with" in printed and f"mean {expected.mean():.1f} +- {expected.std():.1f}" in printed
    assert f"mean {evaluate_seeded(ppo, 'CartPole-v1', 3, 1000).mean():.1f} " not in printed  # raw: another policy
    with pytest.raises(SystemExit) as exit_info:
        main(["evaluate", "--model", str(run / "CartPole-v1.zip"), "--episodes", "3"])
    assert (
        exit_info.value.code == 2 and "is not a BCQQ model and records no environment: pass --env" in capsys.readouterr().err
    )
    for extra, message in [
        (["--vecnormalize", str(tmp_path / "no.pkl")], "--vecnormalize: no file"),
        (["--policy", "random", "--vecnormalize", str(run / "CartPole-v1" / "vecnormalize.pkl")], "sees none"),
    ]:
        with pytest.raises(SystemExit) as exit_info:
            main([*common, *extra, "--out", str(tmp_path / "x.npz")])
        assert exit_info.value.code == 2 and message in capsys.readouterr().err


def test_collect_and_evaluate_make_the_env_an_rl_zoo_model_was_trained_in(tmp_path, capsys):
    import yaml

    run = tmp_path / "logs" / "ppo" / "CartPole-v1_1"  # rl-zoo's layout; args.yml as its ExperimentManager dumps it
    (run / "CartPole-v1").mkdir(parents=True)
    PPO("MlpPolicy", "CartPole-v1", n_steps=64, batch_size=32, seed=0).save(run / "CartPole-v1.zip")
    saved = dict(algo="ppo", env="CartPole-v1", env_kwargs=dict(sutton_barto_reward=True), seed=0, n_timesteps=-1)
    (run / "CartPole-v1" / "args.yml").write_text(yaml.dump(collections.OrderedDict(sorted(saved.items()))))
    assert (run / "CartPole-v1" / "args.yml").read_text().startswith("!!python/object/apply:collections.OrderedDict")
    common = ["collect", "--policy", str(run / "CartPole-v1.zip"), "--n", "60", "--out"]
    main([*common, str(tmp_path / "zoo.npz")])
    assert "the policy's rl-zoo run made CartPole-v1 with {'sutton_barto_reward': True}" in capsys.readouterr().out
    data = load_npz(tmp_path / "zoo.npz")
    assert data.env_kwargs == {"sutton_barto_reward": True} and buffer_arrays(data)["reward"].max() <= 0
    main([*common, str(tmp_path / "limit.npz"), "--env-kwargs", "max_episode_steps:9"])  # updates the run's, as enjoy
    assert load_npz(tmp_path / "limit.npz").env_kwargs == {"sutton_barto_reward": True, "max_episode_steps": 9}
    main([*common, str(tmp_path / "plain.npz"), "--env-kwargs"])  # the option alone: the registered env
    plain = load_npz(tmp_path / "plain.npz")
    assert plain.env_kwargs == {} and buffer_arrays(plain)["reward"].min() == 1
    main(["evaluate", "--model", str(run / "CartPole-v1.zip"), "--env", "CartPole-v1", "--episodes", "2"])
    printed = capsys.readouterr().out
    ppo = PPO.load(run / "CartPole-v1.zip")
    expected = evaluate_seeded(ppo, "CartPole-v1", 2, 1000, env_kwargs={"sutton_barto_reward": True})
    assert "CartPole-v1 {'sutton_barto_reward': True}, 2 episodes" in printed and f"mean {expected.mean():.1f} " in printed
    for text, message in [
        ("env_kwargs: [1, 2]\n", "args.yml's env_kwargs must be a mapping of the env's argument names"),
        ("!!python/object/apply:os.getcwd []\n", "args.yml: not the args.yml rl-zoo saves (could not determine a"),
    ]:
        (run / "CartPole-v1" / "args.yml").write_text(text)
        with pytest.raises(SystemExit) as exit_info:
            main([*common, str(tmp_path / "x.npz")])
        assert exit_info.value.code == 2 and message in capsys.readouterr().err


def test_the_yaml_rl_zoo_saves_with_a_run_reads_as_plain_values_and_nothing_runs():
    import yaml

    from sb3_bcqq.common.yaml_files import load_yaml

    saved = collections.OrderedDict([("env_kwargs", {"size": (2, 3)}), ("learning_rate", 1e-3), ("seed", 0)])
    assert load_yaml(yaml.dump(saved)) == {"env_kwargs": {"size": (2, 3)}, "learning_rate": 0.001, "seed": 0}
    for text in ("!!python/object/apply:os.getcwd []", "!!python/object/apply:collections.OrderedDict [[1, 2], [3]]"):
        with pytest.raises(yaml.YAMLError):
            load_yaml(text)


def test_collect_with_any_sb3_algorithm_and_into_minari(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    PPO("MlpPolicy", "CartPole-v1", n_steps=64, batch_size=32, seed=0).save(tmp_path / "ppo.zip")
    main(["collect", "--policy", str(tmp_path / "ppo.zip"), "--n", "50", "--out", "minari:cartpole/ppo-v0"])
    main(["collect", "--policy", str(tmp_path / "ppo.zip"), "--algo", "ppo", "--n", "20", "--out", str(tmp_path / "p.pkl")])
    assert "to the local Minari dataset 'cartpole/ppo-v0'" in capsys.readouterr().out
    with pytest.raises(SystemExit) as exit_info:  # DQN's load failed on PPO's settings
        main(["collect", "--policy", str(tmp_path / "ppo.zip"), "--algo", "dqn", "--out", str(tmp_path / "q.pkl")])
    assert exit_info.value.code == 2 and "ppo.zip holds a PPO model, not a DQN one; leave out" in capsys.readouterr().err
    for out, message in [  # refused before collecting (after it, Minari refused an existing id, and failed on this one)
        ("minari:cartpole/ppo-v0", "The local Minari store holds a dataset 'cartpole/ppo-v0' already"),
        ("minari:cartpole/ppo", "A Minari dataset id is NAMESPACE/NAME-vVERSION"),
    ]:
        with pytest.raises(SystemExit) as exit_info:
            main(["collect", "--n", "100000", "--out", out])
        assert exit_info.value.code == 2 and message in capsys.readouterr().err
    main(["train", "--data", "minari:cartpole/ppo-v0", "--steps", "5", "--out", str(tmp_path / "m")])
    main(["train", "--data", str(tmp_path / "p.pkl"), "--steps", "5", "--policy", "MlpPolicy", "--out", str(tmp_path / "p")])
    assert BCQQ.load(tmp_path / "m.zip").env_id == "CartPole-v1"
    with pytest.raises(SystemExit) as exit_info:  # the command line has no download=True, which Minari suggests
        main(["train", "--data", "minari:cartpole/none-v0", "--steps", "5", "--out", str(tmp_path / "n")])
    message = "Dataset cartpole/none-v0 not found locally at .*: download it first \\(`minari download cartpole/none-v0`\\)"
    assert exit_info.value.code == 2 and re.search(message, capsys.readouterr().err)


def test_the_cli_defaults_are_the_apis(tmp_path):
    main(["collect", "--n", "40", "--out", str(tmp_path / "d.npz")])
    main(["train", "--data", str(tmp_path / "d.npz"), "--steps", "2", "--policy", "MlpPolicy", "--out", str(tmp_path / "m")])
    cli = BCQQ.load(tmp_path / "m.zip")
    api = BCQQ("MlpPolicy", None, replay_buffer=cli.replay_buffer or load_npz(tmp_path / "d.npz"))
    for key in ("learning_rate", "batch_size", "gamma", "threshold", "tau", "target_update_interval", "loss", "generator_l2"):
        assert getattr(cli, key) == getattr(api, key), key


def test_train_options_eval_stop_checkpoints_tensorboard_and_conf_file(tmp_path, capsys):
    main(["collect", "--n", "200", "--policy", "expert", "--epsilon", "0.1", "--out", str(tmp_path / "d.npz")])
    (tmp_path / "conf.yml").write_text(
        'CartPole-v1:\n  learning_rate: 1e-3\n  policy_kwargs: "dict(net_arch=[8], activation_fn=nn.Tanh)"\n'  # rl-zoo's form
    )
    main(
        [
            "train",
            "--data",
            str(tmp_path / "d.npz"),
            "--policy",
            "MlpPolicy",
            "--steps",
            "60",
            "--conf-file",
            str(tmp_path / "conf.yml"),
            "--hyperparams",
            "tau:0.01",
            "--eval-freq",
            "20",
            "--eval-episodes",
            "2",
            "--stop-at",
            "0",
            "--save-freq",
            "10",
            "--tensorboard-log",
            str(tmp_path / "tb"),
            "--seed",
            "3",
            "--out",
            str(tmp_path / "run" / "model.zip"),
        ]
    )
    model = BCQQ.load(tmp_path / "run" / "model.zip")
    assert model.num_timesteps == 20  # the first evaluation beats --stop-at 0
    assert model.learning_rate == 0.001 and model.tau == 0.01 and model.seed == 3  # 1e-3: a float, as in YAML 1.2
    assert model.policy.activation_fn.__name__ == "Tanh"
    assert sorted(p.name for p in (tmp_path / "run" / "model_checkpoints").iterdir()) == [
        "bcqq_10_steps.zip",
        "bcqq_20_steps.zip",
        "run.json",  # what --resume checks
    ]
    assert sorted(p.name for p in (tmp_path / "run" / "model_eval").iterdir()) == ["best_model.zip", "evaluations.npz"]
    assert list((tmp_path / "tb").iterdir())
    assert "trained 20 gradient steps" in capsys.readouterr().out


def test_rl_zoo_linear_schedules_are_read_as_sb3_schedules(tmp_path):
    main(["collect", "--n", "50", "--out", str(tmp_path / "d.npz")])
    (tmp_path / "zoo.yml").write_text("CartPole-v1:\n  learning_rate: lin_7.3e-4\n  policy: MlpPolicy\n")  # rl-zoo's form
    train = ["train", "--data", str(tmp_path / "d.npz"), "--steps", "40", "--policy", "MlpPolicy", "--out"]
    main([*train, str(tmp_path / "conf.zip"), "--conf-file", str(tmp_path / "zoo.yml")])
    main([*train, str(tmp_path / "options.zip"), "--hyperparams", "learning_rate:lin_7.3e-4"])
    for name in ("conf.zip", "options.zip"):
        model = BCQQ.load(tmp_path / name)
        assert model.learning_rate(1.0) == 7.3e-4 and model.learning_rate(0.5) == pytest.approx(3.65e-4)
        assert model.policy.optimizer.param_groups[0]["lr"] == pytest.approx(7.3e-4 / 40)  # the last of 40 steps


def test_any_evaluation_option_turns_evaluations_on(tmp_path, capsys):
    """--eval-episodes or --eval-seed alone run evaluations (every 1000 steps); a schedule beyond --steps is said."""
    run_cli("collect", "--n", "30", "--out", tmp_path / "d.npz")
    data = str(tmp_path / "d.npz")
    common = ["train", "--data", data, "--policy", "MlpPolicy", "--hyperparams", "policy_kwargs.net_arch:[4]"]
    main([*common, "--steps", "1000", "--eval-episodes", "2", "--out", str(tmp_path / "a.zip")])
    with np.load(tmp_path / "a_eval" / "evaluations.npz") as log:
        assert log["timesteps"].tolist() == [1000] and log["results"].shape == (1, 2)  # every 1000 steps, 2 episodes
    main([*common, "--steps", "20", "--stop-at", "100", "--out", str(tmp_path / "b.zip")])
    note = "note: evaluations run every 1000 steps, beyond --steps 20: none will run (set --eval-freq)"
    assert note in capsys.readouterr().err


def test_hyperparameter_values_are_python_literals_or_names():
    parsed = parse_hyperparams(
        ["gamma:0.95", "loss:huber", "policy_kwargs.net_arch:[64, 64]", "policy_kwargs.activation_fn:Tanh", "fast_paths:False"]
    )
    assert parsed["gamma"] == 0.95 and parsed["loss"] == "huber" and parsed["fast_paths"] is False
    assert parsed["policy_kwargs"]["net_arch"] == [64, 64] and parsed["policy_kwargs"]["activation_fn"].__name__ == "Tanh"
    # rl-zoo's own form, as its --hyperparams and its hyperparameter files write policy_kwargs: read, never executed
    zoo = "dict(net_arch=[32], activation_fn=nn.ELU, optimizer_class=th.optim.SGD, optimizer_kwargs=dict(momentum=0.9))"
    assert parse_hyperparams([f"policy_kwargs:{zoo}"])["policy_kwargs"] == dict(
        net_arch=[32], activation_fn=th.nn.ELU, optimizer_class=th.optim.SGD, optimizer_kwargs=dict(momentum=0.9)
    )
    assert parse_hyperparams(['loss:__import__("os")']) == {"loss": '__import__("os")'}  # text, as any other string
    with pytest.raises(cli.CliError, match=r"cannot be read \(nn.Mish is not an activation or optimizer class known"):
        parse_hyperparams(["policy_kwargs:dict(activation_fn=nn.Mish)"])
    with pytest.raises(cli.CliError, match="optimizer_class 'Adamax' is not a class known by name here; use one of Adam,"):
        parse_hyperparams(["policy_kwargs.optimizer_class:Adamax"])  # refused where it is read


def test_bad_values_give_one_line_and_no_traceback(tmp_path):
    run_cli("collect", "--n", "30", "--out", tmp_path / "d.npz")
    (tmp_path / "dqn.yml").write_text(
        "CartPole-v1:\n  policy: MlpPolicy\n  buffer_size: 100000\n  learning_starts: 1000\n  train_freq: 256\n  gamma: 0.99\n"
    )
    cases = [
        (["train", "--data", tmp_path / "d.npz", "--hyperparams", "threshold:1.5"], "threshold must lie in [0, 1], got 1.5"),
        (["train", "--data", tmp_path / "d.npz", "--hyperparams", "learning_rate:0"], "learning_rate must be > 0"),
        (["train", "--data", tmp_path / "d.npz", "--hyperparams", "learning_rate:lin_x"], "written lin_X, X its initial"),
        (["train", "--data", tmp_path / "nothing.npz"], "no dataset at"),
        (["train", "--data", tmp_path / "d.npz", "--hyperparams", "nonsense"], "KEY:VALUE pairs"),
        (
            ["train", "--data", tmp_path / "d.npz", "--hyperparams", "colour:1"],
            "colour is not among BCQQ's settings (batch_size",
        ),
        (
            ["train", "--data", tmp_path / "d.npz", "--hyperparams", "net_arch:[8]", "vqc_kwargs.n_layers:2"],
            "net_arch, vqc_kwargs are policy options: set policy_kwargs.net_arch, policy_kwargs.vqc_kwargs instead",
        ),
        (
            ["train", "--data", tmp_path / "d.npz", "--conf-file", tmp_path / "dqn.yml"],  # rl-zoo's DQN settings
            "buffer_size, learning_starts, train_freq configure an online algorithm's data collection, which BCQQ",
        ),
        (["collect", "--n", "0"], "--n must be >= 1"),
        (["collect", "--n", "5", "--out", tmp_path / "d.csv"], "d.csv: collect writes FILE.npz, FILE.pkl (an SB3 Repl"),
        (["collect", "--n", "5", "--seed", "-1"], "seed must be a non-negative integer"),
        (["demo", "--data-seed", "-1"], "--data-seed must be >= 0, got -1"),
        (["demo", "--steps", "0"], "--steps must be >= 1, got 0"),
        (["collect", "--policy", "missing.zip"], "no file 'missing.zip'"),
        (["evaluate", "--model", tmp_path / "none.zip"], "no model at"),
        (["train", "--data", tmp_path / "d.npz", "--steps", "x"], "invalid int value: 'x'"),
        (["experiment", "run", "no-such-spec", "--out", tmp_path / "x"], "No spec at no-such-spec"),
        (["experiment", "run", "noisy-expert", "--out", tmp_path / "x", "--agents", "vqc,dqn"], "has no agent dqn"),
        (["experiment", "run", "noisy-expert", "--out", tmp_path / "x", "-v", "7"], "--verbose must lie in 0..3"),
        (["experiment", "report", tmp_path, "--out", tmp_path / "x"], "experiment report takes no --out (options of exp"),
        (["experiment", "list", "noisy-expert"], "experiment list takes no argument, got 'noisy-expert'"),  # not ignored
        (["collect", "--env", "CartPole-v9", "--n", "5"], "Environment version `v9` for environment `CartPole`"),
        (["train", "--data", tmp_path / "d.npz", "--eval-env", "cartpole-v1"], "Did you mean: `CartPole`?"),
        (["train", "--data", tmp_path / "d.npz", "--env", "Acrobot-v1"], "do not match the --env Acrobot-v1's"),
        (["train", "--data", tmp_path / "d.npz", "--eval-freq", "-5"], "--eval-freq must be >= 0, got -5"),
        (["train", "--data", tmp_path / "d.npz", "--save-freq", "-5"], "--save-freq must be >= 0, got -5"),
        (["train", "--data", tmp_path / "d.npz", "--eval-episodes", "0"], "--eval-episodes must be >= 1, got 0"),
        (["train", "--data", tmp_path / "d.npz", "--eval-seed", "-1"], "--eval-seed must be >= 0, got -1"),
    ]
    for (args, message), (code, err) in zip(cases, run_cli_cases([args for args, _ in cases]), strict=True):
        assert code == 2 and err.count("\n") == 1 and message in err and "Traceback" not in err, (args, code, err)
    _, err = run_cli("train", "--data", tmp_path / "d.npz", "--hyperparams", "threshold:1.5", ok=False)  # on its own
    assert err == "sb3-bcqq train: error: threshold must lie in [0, 1], got 1.5\n"


def test_no_command_replaces_an_earlier_file_without_overwrite(tmp_path, capsys):
    data, model = tmp_path / "d.npz", tmp_path / "m.zip"
    main(["collect", "--n", "30", "--out", str(data)])
    main(["train", "--data", str(data), "--steps", "2", "--policy", "MlpPolicy", "--out", str(model)])
    (tmp_path / "n_eval").mkdir()
    (tmp_path / "n_eval" / "evaluations.npz").write_bytes(b"an earlier run's")
    saved = {p: p.read_bytes() for p in (data, model, tmp_path / "n_eval" / "evaluations.npz")}
    cases = [
        (["collect", "--n", "20", "--out", data], f"{data} exists; pass --overwrite to replace it, or choose another --out"),
        (["collect", "--n", "20", "--out", tmp_path / "d"], f"{data} exists"),  # the file .npz is appended for
        (["train", "--data", data, "--out", data], f"--out {data}: a model is saved as a .zip file; use --out {data}.zip"),
        (["train", "--data", data, "--out", tmp_path / "m"], f"{model} exists; pass --overwrite"),
        (["train", "--data", data, "--out", tmp_path / "n.zip", "--eval-freq", "5"], "n_eval holds earlier output"),
        (["demo", "--out", model], f"{model} exists; pass --overwrite"),
    ]
    for (args, message), (code, err) in zip(cases, run_cli_cases([args for args, _ in cases]), strict=True):
        assert code == 2 and err.count("\n") == 1 and message in err, (args, code, err)
    assert {p: p.read_bytes() for p in saved} == saved and not (tmp_path / "n.zip").exists()
    main(["collect", "--n", "20", "--out", str(data), "--overwrite"])
    main(["train", "--data", str(data), "--steps", "3", "--policy", "MlpPolicy", "--out", str(model), "--overwrite"])
    assert BCQQ.load(model).num_timesteps == 3
    assert load_npz(data).size() == 20
    assert f"saved the model to {model}" in capsys.readouterr().out


def test_train_resume_continues_exactly_and_evaluations_are_seeded(tmp_path, capsys):
    data = tmp_path / "d.npz"
    main(["collect", "--n", "200", "--policy", "expert", "--epsilon", "0.3", "--out", str(data)])
    common = ["train", "--data", str(data), "--policy", "MlpPolicy", "--hyperparams", "policy_kwargs.net_arch:[8]"]
    common += ["--eval-freq", "20", "--eval-episodes", "2", "--save-freq", "20", "--seed", "1"]
    main([*common, "--steps", "60", "--out", str(tmp_path / "full.zip")])
    main([*common, "--steps", "40", "--out", str(tmp_path / "part.zip")])  # stopped at 40 ...
    (tmp_path / "part.zip").unlink()
    (tmp_path / "part_checkpoints" / "bcqq_40_steps.zip").unlink()  # ... before its last checkpoint was written
    main([*common, "--steps", "60", "--out", str(tmp_path / "part.zip"), "--resume"])
    assert "trained 40 gradient steps (from step 20)" in capsys.readouterr().out
    full, part = BCQQ.load(tmp_path / "full.zip"), BCQQ.load(tmp_path / "part.zip")
    assert part.num_timesteps == 60
    weights = full.policy.state_dict(), part.policy.state_dict()
    assert weights[0].keys() == weights[1].keys() and all(th.equal(weights[0][k], weights[1][k]) for k in weights[0])
    logs = [np.load(tmp_path / f"{name}_eval" / "evaluations.npz") for name in ("full", "part")]
    assert logs[0]["timesteps"].tolist() == logs[1]["timesteps"].tolist() == [20, 40, 60]
    np.testing.assert_array_equal(logs[0]["results"], logs[1]["results"])
    # each evaluation's episodes are evaluate_seeded's: reset seeds 1000, 1001 (--eval-seed's default)
    np.testing.assert_array_equal(logs[0]["results"][-1], evaluate_seeded(full, "CartPole-v1", 2, seed=1000))
    main([*common, "--steps", "60", "--out", str(tmp_path / "part.zip"), "--resume"])
    assert "is at 60 steps (--steps 60): nothing to train" in capsys.readouterr().out
    with pytest.raises(SystemExit) as exit_info:
        main([*common[:-1], "2", "--steps", "80", "--out", str(tmp_path / "part.zip"), "--resume"])
    err = capsys.readouterr().err
    assert exit_info.value.code == 2 and "differs from the run in" in err and "seed: the run's 1, this command's 2" in err
    main([*common, "--steps", "20", "--out", str(tmp_path / "full.zip"), "--overwrite"])  # a new, shorter run
    assert sorted(p.name for p in (tmp_path / "full_checkpoints").iterdir()) == ["bcqq_20_steps.zip", "run.json"]
    # as if it had stopped before saving its model, and the 60-step model of the run it replaced were still there
    shutil.copy(tmp_path / "part.zip", tmp_path / "full.zip")
    record = json.loads((tmp_path / "full_checkpoints" / "run.json").read_text())
    (tmp_path / "full_checkpoints" / "run.json").write_text(json.dumps({k: v for k, v in record.items() if k != "final"}))
    main([*common, "--steps", "60", "--out", str(tmp_path / "full.zip"), "--resume"])
    assert "trained 40 gradient steps (from step 20)" in capsys.readouterr().out
    main([*common, "--stop-at", "0", "--steps", "60", "--out", str(tmp_path / "stop.zip")])
    main([*common, "--stop-at", "0", "--steps", "60", "--out", str(tmp_path / "stop.zip"), "--resume"])
    assert "stopped at 20 steps on its --stop-at: nothing to train" in capsys.readouterr().out


def test_an_interrupted_train_names_its_newest_checkpoint_and_resumes(tmp_path, capsys, monkeypatch):
    data = tmp_path / "d.npz"
    main(["collect", "--n", "100", "--out", str(data)])
    command = ["train", "--data", str(data), "--policy", "MlpPolicy", "--save-freq", "10", "--out", str(tmp_path / "m")]
    original, calls = BCQQ.train_on_batch, []

    def interrupted(self, batch):  # Ctrl-C during the 35th gradient step
        calls.append(1)
        if len(calls) == 35:
            raise KeyboardInterrupt
        return original(self, batch)

    monkeypatch.setattr(BCQQ, "train_on_batch", interrupted)
    with pytest.raises(SystemExit) as exit_info:
        main([*command, "--steps", "60"])
    checkpoint = tmp_path / "m_checkpoints" / "bcqq_30_steps.zip"
    assert exit_info.value.code == 130 and not (tmp_path / "m.zip").exists()
    assert capsys.readouterr().err == (
        f"\nsb3-bcqq train: interrupted at step 34, the newest checkpoint {checkpoint}; the same command with --resume "
        "continues from it\n"
    )
    main([*command, "--steps", "60", "--resume"])
    assert "trained 30 gradient steps (from step 30)" in capsys.readouterr().out
    assert BCQQ.load(tmp_path / "m.zip").num_timesteps == 60

    def stopped(args):
        raise KeyboardInterrupt

    monkeypatch.setattr(cli, "cmd_evaluate", stopped)  # any other command: one line
    with pytest.raises(SystemExit) as exit_info:
        main(["evaluate", "--model", str(tmp_path / "m.zip")])
    assert exit_info.value.code == 130 and capsys.readouterr().err == "\nsb3-bcqq evaluate: interrupted\n"


def test_out_without_suffix_reports_the_file_written_and_evaluate_refuses_another_env(tmp_path):
    run_cli("collect", "--env", "Acrobot-v1", "--n", "30", "--out", tmp_path / "a.npz")
    out, _ = run_cli(
        "train", "--data", tmp_path / "a.npz", "--steps", "3", "--policy", "MlpPolicy", "--out", tmp_path / "noext"
    )
    assert f"saved the model to {tmp_path / 'noext.zip'}" in out and (tmp_path / "noext.zip").exists()
    model = tmp_path / "noext.zip"
    cases = [["evaluate", "--model", model, "--env", "CartPole-v1"], ["evaluate", "--model", model, "--seed", "-1"]]
    (code, err), (seed_code, seed_err) = run_cli_cases(cases)
    assert code == 2 and "was trained on data of Acrobot-v1, not CartPole-v1" in err and err.count("\n") == 1
    assert seed_code == 2 and "--seed must be >= 0 (episode i is reset with seed + i), got -1" in seed_err


def test_the_demo_runs_end_to_end(tmp_path, capsys):
    main(["demo", "--steps", "30", "--out", str(tmp_path / "demo.zip")])
    out = capsys.readouterr().out
    assert "| BCQQ VQCPolicy (cyclic DRU) | 42+42 |" in out and "| BCQQ MlpPolicy 4x4 | 50+50 |" in out
    assert "reset seeds 10000..10009" in out and (tmp_path / "demo.zip").exists()


def test_the_demo_takes_another_dataset(tmp_path, capsys):
    main(["demo", "--steps", "30", "--data-seed", "3", "--out", str(tmp_path / "d3.zip")])
    assert "(epsilon 0.1, data seed 3)" in capsys.readouterr().out
    main(["demo", "--steps", "30", "--out", str(tmp_path / "d0.zip")])
    assert "(epsilon 0.1, data seed 0)" in capsys.readouterr().out
    # the same initialisation (training seed 0), trained on two datasets: the circuit weights differ
    w3, w0 = (BCQQ.load(tmp_path / f"d{i}.zip").policy.q_net.vqc.weights.detach() for i in (3, 0))
    assert w3.shape == w0.shape and not (w3 == w0).all()


@pytest.mark.parametrize("args", [["--help"], ["train", "--help"], ["experiment", "--help"]])
def test_help(args):
    with pytest.raises(SystemExit) as exit_info:
        main(args)
    assert exit_info.value.code == 0
