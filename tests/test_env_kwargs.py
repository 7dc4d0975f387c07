"""An env made with keyword arguments (rl-zoo's ``env_kwargs``): collected in, recorded with the data and the model,
evaluated in, through the API, the command line and specs. CartPole's ``sutton_barto_reward=True`` pays 0 per step
and -1 when the pole falls, so every return says which env it came from."""

import csv
import json

import gymnasium as gym
import numpy as np
import pytest
import yaml

from sb3_bcqq import BCQQ, collect_transitions, evaluate_seeded, load_npz, save_npz
from sb3_bcqq.cli import main
from sb3_bcqq.common.envs import check_env_kwargs, made_with, make_env
from sb3_bcqq.data import buffer_arrays, sample_subset
from sb3_bcqq.evaluation import SeededEvalCallback, run_until_failure
from sb3_bcqq.experiments import SpecError, load_spec
from sb3_bcqq.experiments.results import write_report
from sb3_bcqq.experiments.trial import run_trial

SUTTON = {"sutton_barto_reward": True}


def seeded_returns(act, env_kwargs, n, seed):
    """Returns of ``n`` episodes (episode i reset with seed + i) stepped by hand in gymnasium's env."""
    out = []
    for i in range(n):
        env = gym.make("CartPole-v1", **env_kwargs)
        obs, _ = env.reset(seed=seed + i)
        total, done = 0.0, False
        while not done:
            obs, reward, terminated, truncated, _ = env.step(act(obs))
            total, done = total + float(reward), terminated or truncated
        out.append(total)
    return np.array(out)


def test_make_env_names_what_is_wrong_and_made_with_reads_the_arguments_back():
    with pytest.raises(ValueError, match=r"CartPole-v1 takes no argument 'gravity'; it takes sutton_barto_reward"):
        make_env("CartPole-v1", {"gravity": -5.0})
    with pytest.raises(ValueError, match="must be a mapping of the env's argument names"):
        check_env_kwargs(["sutton_barto_reward"])
    with pytest.raises(ValueError, match=r"reward=<object .*> is not a number, string.*record the env's arguments as JSON"):
        check_env_kwargs({"reward": object()})
    env = make_env("CartPole-v1", SUTTON, max_episode_steps=50)
    assert made_with(env) == {"sutton_barto_reward": True, "max_episode_steps": 50}
    assert made_with(make_env("CartPole-v1", render_mode="rgb_array")) == {}  # registered, shown another way
    assert made_with(gym.make("CartPole-v1", max_episode_steps=500)) == {}  # the registered limit
    assert made_with(None) == {}


def test_collected_data_records_its_env_arguments_through_files_and_subsets(tmp_path):
    plain = collect_transitions("CartPole-v1", 300, seed=3)
    buffer = collect_transitions("CartPole-v1", 300, seed=3, env_kwargs=SUTTON)
    data, base = buffer_arrays(buffer), buffer_arrays(plain)
    np.testing.assert_array_equal(data["obs"], base["obs"])  # the same episodes: only the rewards differ
    np.testing.assert_array_equal(data["reward"], np.where(base["terminated"], -1.0, 0.0))
    assert set(np.unique(base["reward"])) == {1.0}
    assert (buffer.env_id, buffer.env_kwargs, plain.env_kwargs) == ("CartPole-v1", SUTTON, {})
    back = load_npz(save_npz(buffer, tmp_path / "d.npz"))
    assert (back.env_id, back.env_kwargs) == ("CartPole-v1", SUTTON)
    assert "env_kwargs" not in np.load(save_npz(plain, tmp_path / "plain.npz")).files  # as before for plain data
    assert sample_subset(buffer, 100, seed=0).env_kwargs == SUTTON
    made = make_env("CartPole-v1", SUTTON)  # an env made with them records them too
    assert collect_transitions(made, 20, seed=0).env_kwargs == SUTTON
    with pytest.raises(ValueError, match="env is an env already made: pass its id instead"):
        collect_transitions(made, 20, env_kwargs=SUTTON)


def test_evaluations_make_the_env_with_its_arguments():
    def act(obs):
        return int(obs[2] + obs[3] > 0)

    returns = evaluate_seeded(act, "CartPole-v1", 4, seed=7, env_kwargs=SUTTON)
    np.testing.assert_array_equal(returns, seeded_returns(act, SUTTON, 4, 7))
    assert set(returns) <= {0.0, -1.0}
    np.testing.assert_array_equal(evaluate_seeded(act, "CartPole-v1", 4, seed=7), seeded_returns(act, {}, 4, 7))
    total, steps, terminated = run_until_failure(lambda obs: 0, "CartPole-v1", env_kwargs=SUTTON)
    assert (total, terminated) == (-1.0, True) and steps < 20
    callback = SeededEvalCallback("CartPole-v1", env_kwargs=SUTTON, n_eval_episodes=2)
    assert callback.eval_env.envs[0].unwrapped._sutton_barto_reward is True
    with pytest.raises(ValueError, match="env is an env already made: pass its id instead"):
        evaluate_seeded(act, gym.make("CartPole-v1"), 1, env_kwargs=SUTTON)
    limited = evaluate_seeded(act, "CartPole-v1", 3, seed=7, max_episode_steps=20, env_kwargs={"max_episode_steps": 400})
    np.testing.assert_array_equal(limited, [20.0, 20.0, 20.0])  # the call's own limit wins over the env's arguments


def test_a_model_records_its_datas_env_arguments_and_keeps_them_in_its_zip(tmp_path):
    buffer = collect_transitions("CartPole-v1", 200, seed=0, env_kwargs=SUTTON)
    model = BCQQ("MlpPolicy", None, replay_buffer=buffer, seed=0)
    assert (model.env_id, model.env_kwargs) == ("CartPole-v1", SUTTON)
    model.learn(5)
    model.save(tmp_path / "m.zip")
    loaded = BCQQ.load(tmp_path / "m.zip", env="CartPole-v1")  # the id is made with the recorded arguments
    assert loaded.env_kwargs == SUTTON and loaded.get_env().envs[0].unwrapped._sutton_barto_reward is True
    other = BCQQ("MlpPolicy", "CartPole-v1", replay_buffer=buffer, env_kwargs={"max_episode_steps": 50}, seed=0)
    assert other.env_kwargs == {"max_episode_steps": 50} and other.get_env().envs[0].spec.max_episode_steps == 50
    with pytest.raises(ValueError, match="env is an env already made: pass its id instead"):
        BCQQ("MlpPolicy", gym.make("CartPole-v1"), replay_buffer=buffer, env_kwargs=SUTTON)
    # evaluations of the model in its data's env id make it with the model's arguments; {} asks for the registered env
    assert evaluate_seeded(model, "CartPole-v1", 3, seed=0).max() <= 0
    assert evaluate_seeded(model, "CartPole-v1", 3, seed=0, env_kwargs={}).min() > 0
    assert run_until_failure(model, "CartPole-v1", max_steps=50)[0] in (-1.0, 0.0)
    callback = SeededEvalCallback("CartPole-v1", n_eval_episodes=2, eval_freq=5)
    model.learn(5, callback=callback, reset_num_timesteps=False)
    assert callback.eval_env.envs[0].unwrapped._sutton_barto_reward is True and callback.last_mean_reward <= 0
    del model.env_kwargs  # a zip written before models recorded them
    model.save(tmp_path / "old.zip")
    assert BCQQ.load(tmp_path / "old.zip").env_kwargs == {}


def test_the_command_line_collects_trains_and_evaluates_in_the_env_with_its_arguments(tmp_path, capsys):
    data, model = tmp_path / "d.npz", tmp_path / "m.zip"
    main(["collect", "--n", "300", "--env-kwargs", "sutton_barto_reward:True", "--out", str(data)])
    assert "transitions of CartPole-v1 {'sutton_barto_reward': True}" in capsys.readouterr().out
    assert load_npz(data).env_kwargs == SUTTON
    training = ["--policy", "MlpPolicy", "--steps", "20", "--seed", "0", "--eval-freq", "10", "--eval-episodes", "2"]
    main(["train", "--data", str(data), *training, "--out", str(model)])
    assert BCQQ.load(model).env_kwargs == SUTTON
    with np.load(tmp_path / "m_eval" / "evaluations.npz") as evaluations:  # evaluated during training in the data's env
        assert evaluations["results"].shape == (2, 2) and evaluations["results"].max() <= 0
    main(["evaluate", "--model", str(model), "--episodes", "3"])
    printed = capsys.readouterr().out
    assert "CartPole-v1 {'sutton_barto_reward': True}, 3 episodes" in printed
    expected = evaluate_seeded(BCQQ.load(model), "CartPole-v1", 3, seed=1000, env_kwargs=SUTTON)
    assert f"mean {expected.mean():.1f} " in printed and expected.max() <= 0
    main(["evaluate", "--model", str(model), "--episodes", "3", "--env-kwargs", "sutton_barto_reward:False"])
    printed = capsys.readouterr().out
    assert "note: the model's data came from its env with {'sutton_barto_reward': True}; evaluating with" in printed
    assert "CartPole-v1 {'sutton_barto_reward': False}, 3 episodes" in printed
    # as rl-zoo's enjoy: the pairs given update the model's, the others stay; the option alone: the registered env
    main(["evaluate", "--model", str(model), "--episodes", "3", "--env-kwargs", "max_episode_steps:7"])
    printed = capsys.readouterr().out
    assert "CartPole-v1 {'sutton_barto_reward': True, 'max_episode_steps': 7}, 3 episodes" in printed
    expected = evaluate_seeded(BCQQ.load(model), "CartPole-v1", 3, seed=1000, env_kwargs={**SUTTON, "max_episode_steps": 7})
    assert f"mean {expected.mean():.1f} " in printed and expected.max() <= 0
    main(["evaluate", "--model", str(model), "--episodes", "3", "--env-kwargs"])
    printed = capsys.readouterr().out
    assert "evaluating with the registered arguments" in printed and "CartPole-v1, 3 episodes" in printed
    registered = evaluate_seeded(BCQQ.load(model), "CartPole-v1", 3, seed=1000, env_kwargs={})
    assert f"mean {registered.mean():.1f} " in printed and registered.min() > 0
    conf = tmp_path / "conf.yml"  # a conf file's env_kwargs are the env's, as --env-kwargs are
    conf.write_text(yaml.safe_dump(dict(batch_size=16, env_kwargs=dict(max_episode_steps=60))))
    other = tmp_path / "conf_model.zip"
    train_conf = ["train", "--data", str(data), "--policy", "MlpPolicy", "--steps", "5", "--conf-file", str(conf), "--out"]
    main([*train_conf, str(other)])
    assert BCQQ.load(other).env_kwargs == {**SUTTON, "max_episode_steps": 60}  # over the data's
    main([*train_conf, str(tmp_path / "over.zip"), "--env-kwargs", "max_episode_steps:70"])
    assert BCQQ.load(tmp_path / "over.zip").env_kwargs == {**SUTTON, "max_episode_steps": 70}  # then --env-kwargs
    main([*train_conf, str(tmp_path / "plain.zip"), "--env-kwargs"])
    assert BCQQ.load(tmp_path / "plain.zip").env_kwargs == {}
    for args, message in [
        (
            ["train", "--data", str(data), "--hyperparams", "env_id:'Acrobot-v1'", "--out", str(tmp_path / "y.zip")],
            "env_id is a command-line option of train (--env)",
        ),
        (["collect", "--env-kwargs", "gravity:-5", "--out", str(tmp_path / "x.npz")], "takes no argument 'gravity'"),
        (["collect", "--env-kwargs", "sutton_barto_reward", "--out", str(tmp_path / "x.npz")], "takes KEY:VALUE pairs"),
        (["evaluate", "--model", str(model), "--env-kwargs", "gravity:-5"], "takes no argument 'gravity'"),
    ]:
        with pytest.raises(SystemExit) as exit_info:
            main(args)
        assert exit_info.value.code == 2 and message in capsys.readouterr().err


def _spec(tmp_path, **changes):
    raw = dict(
        name="sutton",
        env="CartPole-v1",
        env_kwargs=SUTTON,
        datasets=dict(kind="random", size=200, seeds=[0]),
        agents=dict(mlp=dict(policy="MlpPolicy", policy_kwargs=dict(net_arch=[8]))),
        seeds=[0],
        steps=40,
        evaluation=dict(every=20, episodes=3),
        summary=dict(threshold=-0.5),
    )
    raw.update(changes)
    raw = {k: v for k, v in raw.items() if v is not None}
    path = tmp_path / "spec.yml"
    path.write_text(yaml.safe_dump(raw))
    return path


def test_a_spec_collects_and_evaluates_in_the_env_with_its_arguments(tmp_path):
    spec = load_spec(_spec(tmp_path))
    (trial,) = spec.trials()
    assert trial.env_kwargs == SUTTON and trial.as_dict()["env_kwargs"] == SUTTON
    result = run_trial(trial.as_dict(), tmp_path / "out")
    assert result["evaluations"] == 2
    (rows,) = [list(csv.DictReader(path.open())) for path in (tmp_path / "out").rglob("evaluations.csv")]
    returns = [float(r) for row in rows for r in row["returns"].split()]
    assert len(returns) == 6 and set(returns) <= {0.0, -1.0}  # evaluated in the env the spec names
    (tmp_path / "out" / "spec.json").write_text(json.dumps(spec.raw))  # as the runner records the run
    (tmp_path / "out" / "trials.json").write_text(json.dumps([t.as_dict() for t in spec.trials()]))
    summary = write_report(tmp_path / "out", plots=False)
    assert "Env CartPole-v1 (sutton_barto_reward=True); 1 of 1 trials complete" in summary
    cached = next((tmp_path / "out").rglob("random_n200_d0.npz"))
    data = load_npz(cached)
    assert data.env_kwargs == SUTTON and set(np.unique(buffer_arrays(data)["reward"])) <= {0.0, -1.0}
    plain = load_spec(_spec(tmp_path, env_kwargs=None, summary=None))
    assert "env_kwargs" not in plain.trials()[0].as_dict()  # a spec without them gives the trials it always gave
    assert json.loads(json.dumps(plain.trials()[0].as_dict())) == plain.trials()[0].as_dict()


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        (dict(env_kwargs=dict(gravity=-5.0)), "'env_kwargs' .*CartPole-v1 takes no argument 'gravity'"),
        (dict(env_kwargs=[1]), "'env_kwargs' must be a mapping"),
        (dict(summary=None), r"'summary.threshold' is needed with env_kwargs \{'sutton_barto_reward': True\}"),
        (dict(early_stopping=dict(rule="paper")), "'early_stopping.threshold' is needed for env CartPole-v1 with env_kwargs"),
        (dict(agents=dict(a=dict(policy="MlpPolicy", env_kwargs={}))), "'agents.a.env_kwargs' is the spec's, for every agent"),
        (
            dict(search=dict(grid={"env_kwargs.sutton_barto_reward": [True, False]})),
            "'search.grid.env_kwargs.sutton_barto_reward' is the spec's env, the same for every trial",
        ),
    ],
)
def test_spec_env_arguments_are_checked_when_it_loads(tmp_path, changes, message):
    with pytest.raises(SpecError, match=message):
        load_spec(_spec(tmp_path, **changes))


def test_an_env_of_ones_own_module_names_the_arguments_it_takes(tmp_path, monkeypatch):
    (tmp_path / "walk_module.py").write_text(
        "import gymnasium as gym\n"
        "from gymnasium.envs.classic_control import CartPoleEnv\n"
        "class Walk(CartPoleEnv):\n"
        "    def __init__(self, length: float = 0.5, render_mode=None):\n"
        "        super().__init__(render_mode=render_mode)\n"
        "        self.length = length\n"
        "gym.register('Walk-v0', entry_point=Walk, max_episode_steps=100)\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    with pytest.raises(ValueError, match=r"walk_module:Walk-v0 takes no argument 'lenght'; it takes length, render_mode"):
        make_env("walk_module:Walk-v0", {"lenght": 1.0})
    buffer = collect_transitions("walk_module:Walk-v0", 30, seed=0, env_kwargs={"length": 1.0})
    assert (buffer.env_id, buffer.env_kwargs) == ("walk_module:Walk-v0", {"length": 1.0})  # a later process finds it
