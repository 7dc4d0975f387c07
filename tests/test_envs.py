"""VQCPolicy beyond CartPole: other discrete envs train with the defaults, through the API and the command line."""

import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces

from sb3_bcqq import BCQQ, collect_transitions, from_arrays
from sb3_bcqq.cli import main

ENVS = {"MountainCar-v0": (2, 3), "Acrobot-v1": (6, 3), "LunarLander-v3": (8, 4)}


@pytest.mark.parametrize("env_id", list(ENVS))
def test_envs_train_with_the_vqc_defaults(env_id):
    features, actions = ENVS[env_id]
    buffer = collect_transitions(env_id, 200, seed=0)
    model = BCQQ("VQCPolicy", None, replay_buffer=buffer, seed=0)
    vqc = model.policy.q_net.vqc
    assert (vqc.n_inputs, vqc.n_outputs) == (features, actions)
    assert len({frozenset(o) for o in vqc.circuit.observables}) == actions  # distinct readouts
    before = vqc.weights.detach().clone()
    model.learn(20)
    assert not th.equal(before, vqc.weights) and model.env_id == env_id
    obs = buffer.observations[:50, 0]
    angles = model.policy.angles(obs)
    assert angles.shape == (50, features) and np.all(np.abs(angles) < np.pi)
    actions_taken, _ = model.predict(obs, deterministic=True)
    assert set(actions_taken.tolist()) <= set(range(actions))
    returns = __import__("sb3_bcqq").evaluate_seeded(model, env_id, 1, seed=0)
    assert np.isfinite(returns).all()


def test_fewer_qubits_than_features_upload_every_feature():
    buffer = collect_transitions("LunarLander-v3", 100, seed=1)
    cyclic = BCQQ("VQCPolicy", None, replay_buffer=buffer, seed=0, policy_kwargs=dict(vqc_kwargs=dict(n_qubits=4)))
    fmap = cyclic.policy.q_net.vqc.circuit.feature_map()
    assert {f for layer in fmap for f in layer.values()} == set(range(8))
    linear = BCQQ(
        "VQCPolicy", None, replay_buffer=buffer, seed=0, policy_kwargs=dict(vqc_kwargs=dict(n_qubits=4), input_map="linear")
    )
    assert linear.policy.angles(buffer.observations[:5, 0]).shape == (5, 4)
    before = linear.policy.q_net.input_map.weight.detach().clone()
    linear.learn(10)
    assert not th.equal(before, linear.policy.q_net.input_map.weight)  # the input map trains with the circuit
    with pytest.raises(ValueError, match="input_map='linear' is trained through the circuit's input gradient"):
        BCQQ(
            "VQCPolicy",
            None,
            replay_buffer=buffer,
            policy_kwargs=dict(input_map="linear", vqc_kwargs=dict(gradient_method="spsa")),
        )


def test_many_features_warn_that_one_qubit_each_is_slow():
    states = np.eye(16, dtype=np.float32)  # one-hot observations of 16 states (FlattenObservation of Discrete(16))
    buffer = from_arrays(
        states[np.arange(20) % 16], np.arange(20) % 4, np.zeros(20), states[np.arange(1, 21) % 16], n_actions=4
    )
    with pytest.warns(UserWarning, match="16 observation features a qubit by default: 16 qubits") as record:
        BCQQ("VQCPolicy", None, replay_buffer=buffer, seed=0)
    assert "vqc_kwargs=dict(n_qubits=8)" in str(record[0].message)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        model = BCQQ("VQCPolicy", None, replay_buffer=buffer, seed=0, policy_kwargs=dict(vqc_kwargs=dict(n_qubits=4)))
        assert model.policy.q_net.vqc.n_qubits == 4
    with pytest.raises(ValueError, match="n_qubits and n_layers must be >= 1, got 0"):  # a given 0 is not the default
        BCQQ("VQCPolicy", None, replay_buffer=buffer, seed=0, policy_kwargs=dict(vqc_kwargs=dict(n_qubits=0)))


def test_five_actions_on_two_features_train():
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(120, 2)).astype(np.float32)
    action = rng.integers(0, 5, 120)
    reward = (action == (obs[:, 0] > 0) * 4).astype(np.float32)
    buffer = from_arrays(obs, action, reward, next_obs=np.roll(obs, -1, axis=0), terminated=rng.random(120) < 0.1, n_actions=5)
    model = BCQQ("VQCPolicy", None, replay_buffer=buffer, seed=0)
    vqc = model.policy.q_net.vqc
    assert vqc.n_qubits == 3 and vqc.circuit.observables == ((0,), (1,), (2,), (0, 1), (0, 2))
    model.learn(30)
    q = model.policy.q_net(th.as_tensor(obs[:20]))
    assert q.shape == (20, 5) and th.isfinite(q).all()


def test_other_envs_through_the_command_line(tmp_path, capsys):
    for env_id in ("MountainCar-v0", "Acrobot-v1"):
        data, model = tmp_path / f"{env_id}.npz", tmp_path / f"{env_id}.zip"
        main(["collect", "--env", env_id, "--n", "100", "--out", str(data)])
        main(["train", "--data", str(data), "--steps", "10", "--out", str(model)])
        main(["evaluate", "--model", str(model), "--episodes", "1"])
        assert BCQQ.load(model).policy.q_net.vqc.n_outputs == gym.make(env_id).action_space.n
    out = capsys.readouterr().out
    assert "MountainCar-v0, 1 episodes" in out and "Acrobot-v1, 1 episodes" in out


def test_a_discrete_observation_env_through_the_command_line(tmp_path, capsys):
    data, model = tmp_path / "lake.npz", tmp_path / "lake.zip"
    main(["collect", "--env", "FrozenLake-v1", "--n", "50", "--out", str(data)])
    main(["train", "--data", str(data), "--policy", "MlpPolicy", "--steps", "10", "--out", str(model)])
    main(["evaluate", "--model", str(model), "--episodes", "2"])
    loaded = BCQQ.load(model)
    assert loaded.observation_space == spaces.Discrete(16) and loaded.policy.n_features == 16  # one-hot
    assert "FrozenLake-v1, 2 episodes" in capsys.readouterr().out
    with pytest.raises(SystemExit):  # a model of FrozenLake's 16 states cannot act in Taxi's 500
        main(["collect", "--env", "Taxi-v4", "--policy", str(model), "--n", "10", "--out", str(tmp_path / "taxi.npz")])
    assert "acts on observations of Discrete(16), Taxi-v4 has Discrete(500)" in capsys.readouterr().err


def test_a_tuple_observation_env_through_the_command_line_as_the_error_says(tmp_path, capsys, monkeypatch):
    with pytest.raises(SystemExit):  # Blackjack's Tuple of Discrete spaces: refused, with the way out
        main(["collect", "--env", "Blackjack-v1", "--n", "10", "--out", str(tmp_path / "refused.npz")])
    assert "--env my_module:MyEnv-v0" in capsys.readouterr().err
    (tmp_path / "my_tables.py").write_text(
        "import gymnasium as gym\n"
        "from gymnasium.wrappers import FlattenObservation\n"
        "gym.register(id='FlatBlackjackForTests-v1', entry_point='gymnasium.envs.toy_text.blackjack:BlackjackEnv',\n"
        "             additional_wrappers=(FlattenObservation.wrapper_spec(),))\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    data, model = tmp_path / "blackjack.npz", tmp_path / "blackjack.zip"
    main(["collect", "--env", "my_tables:FlatBlackjackForTests-v1", "--n", "50", "--out", str(data)])
    main(["train", "--data", str(data), "--policy", "MlpPolicy", "--steps", "10", "--out", str(model)])
    main(["evaluate", "--model", str(model), "--episodes", "2"])
    assert BCQQ.load(model).observation_space.shape == (32 + 11 + 2,)  # the one-hots of the three parts
    assert "my_tables:FlatBlackjackForTests-v1, 2 episodes" in capsys.readouterr().out
