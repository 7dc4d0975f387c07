"""Saving and loading: SB3's .zip habits, exact resume for every gradient method, refusals."""

import io
import json
import zipfile

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3 import DQN

from sb3_bcqq import BCQQ, collect_transitions


@pytest.mark.parametrize("policy", ["MlpPolicy", "VQCPolicy"])
def test_save_load_gives_identical_predictions(policy, cartpole_buffer, tmp_path):
    kwargs = dict(angle_scaling="minmax") if policy == "VQCPolicy" else dict(net_arch=[16, 16])
    model = BCQQ(policy, None, replay_buffer=cartpole_buffer, learning_rate=1e-2, seed=0, policy_kwargs=kwargs)
    model.learn(60)
    obs = np.random.default_rng(1).normal(size=(64, 4)).astype(np.float32)
    actions, _ = model.predict(obs)
    model.save(tmp_path / "m.zip")
    for env in (None, gym.make("CartPole-v1"), "CartPole-v1"):  # an env id, as BCQQ(policy, env) takes one
        loaded = BCQQ.load(tmp_path / "m.zip", env=env)
        assert np.array_equal(loaded.predict(obs)[0], actions)
        if env is not None:
            assert type(loaded.get_env().envs[0].unwrapped).__name__ == "CartPoleEnv"
    loaded.set_env("CartPole-v1")
    with pytest.raises(ValueError, match="Observation spaces do not match"):
        loaded.set_env("Acrobot-v1")
        features = th.as_tensor(obs)
        th.testing.assert_close(loaded.policy.q_net(features), model.policy.q_net(features), rtol=0, atol=0)
    if policy == "VQCPolicy":
        th.testing.assert_close(loaded.policy.q_net.scaling.data_max, model.policy.q_net.scaling.data_max)
        assert loaded.policy.q_net.scaling.is_fitted
    single, _ = loaded.predict(obs[0])
    assert single.shape == () and loaded.action_space.contains(int(single))
    with pytest.raises(ValueError):
        loaded.predict(gym.make("CartPole-v1").reset(seed=0))  # the (obs, info) tuple of reset()


def test_the_data_is_not_in_the_zip_and_comes_back_at_load(cartpole_buffer, tmp_path):
    model = BCQQ("MlpPolicy", None, replay_buffer=cartpole_buffer, seed=0, policy_kwargs=dict(net_arch=[8]))
    model.learn(5)
    model.save(tmp_path / "m.zip")
    loaded = BCQQ.load(tmp_path / "m.zip")
    with pytest.raises(ValueError, match=r"replay buffer is empty.*BCQQ.load\(path, replay_buffer=...\)"):
        loaded.learn(1)
    model.save_replay_buffer(tmp_path / "rb.pkl")
    loaded.load_replay_buffer(tmp_path / "rb.pkl")
    loaded.learn(5)
    assert BCQQ.load(tmp_path / "m.zip", replay_buffer=cartpole_buffer).replay_buffer is cartpole_buffer
    acrobot = collect_transitions("Acrobot-v1", 20, seed=0)
    with pytest.raises(ValueError, match="do not match the model"):
        BCQQ.load(tmp_path / "m.zip", replay_buffer=acrobot)
    with pytest.raises(TypeError, match="must be a stable_baselines3 ReplayBuffer"):
        BCQQ.load(tmp_path / "m.zip", replay_buffer={"obs": np.zeros((3, 4))})


def test_saving_to_a_file_object_and_a_str_path(cartpole_buffer, tmp_path):
    model = BCQQ("MlpPolicy", None, replay_buffer=cartpole_buffer, seed=0, policy_kwargs=dict(net_arch=[8]))
    buffer = io.BytesIO()
    model.save(buffer)
    buffer.seek(0)
    loaded = BCQQ.load(buffer)
    model.save(str(tmp_path / "m"))
    assert (tmp_path / "m.zip").exists()
    for a, b in zip(loaded.policy.parameters(), BCQQ.load(str(tmp_path / "m")).policy.parameters(), strict=True):
        assert th.equal(a, b)


RESUME_CASES = {
    "mlp": ("MlpPolicy", dict(net_arch=[16, 16])),
    "backprop": ("VQCPolicy", dict(vqc_kwargs=dict(n_layers=2))),
    "parameter-shift": ("VQCPolicy", dict(vqc_kwargs=dict(n_layers=2, gradient_method="parameter-shift"))),
    "spsa": ("VQCPolicy", dict(vqc_kwargs=dict(n_layers=2, gradient_method="spsa")), dict(amsgrad=True)),
    "spsa-fixed": ("VQCPolicy", dict(vqc_kwargs=dict(n_layers=2, gradient_method="spsa")), {}, True),
    # shot noise is drawn from torch's random stream: the zip keeps its state, as the uninterrupted run goes on with it
    "spsa-shots": ("VQCPolicy", dict(vqc_kwargs=dict(n_layers=2, gradient_method="spsa", shots=64))),
    "parameter-shift-shots": ("VQCPolicy", dict(vqc_kwargs=dict(n_layers=1, gradient_method="parameter-shift", shots=32))),
}


@pytest.mark.parametrize("case", list(RESUME_CASES))
def test_save_load_continue_equals_uninterrupted_training(case, cartpole_buffer, tmp_path):
    policy, policy_kwargs, *rest = RESUME_CASES[case]
    optimizer = rest[0] if rest else {}
    fixed = rest[1] if len(rest) > 1 else False

    def make():
        kwargs = dict(policy_kwargs, optimizer_kwargs=optimizer)
        return BCQQ(
            policy,
            None,
            replay_buffer=cartpole_buffer,
            learning_rate=1e-2,
            seed=3,
            spsa_fixed_directions=fixed,
            policy_kwargs=kwargs,
        )

    straight = make()
    straight.learn(40)
    first = make()
    first.learn(20)
    first.save(tmp_path / "half.zip")
    resumed = BCQQ.load(tmp_path / "half.zip", replay_buffer=cartpole_buffer)
    resumed.learn(20, reset_num_timesteps=False)
    assert resumed.num_timesteps == straight.num_timesteps == 40
    a, b = straight.policy.state_dict(), resumed.policy.state_dict()
    for name in a:
        assert th.equal(a[name], b[name]), name
    opt_a, opt_b = straight.policy.optimizer.state_dict()["state"], resumed.policy.optimizer.state_dict()["state"]
    for key in opt_a:
        assert all(th.equal(opt_a[key][k], opt_b[key][k]) for k in opt_a[key])


def test_loading_another_algorithms_zip_names_it(tmp_path):
    DQN("MlpPolicy", "CartPole-v1", learning_starts=0, buffer_size=100).save(tmp_path / "dqn.zip")
    with pytest.raises(ValueError, match="holds a DQN model, not a BCQQ one"):
        BCQQ.load(tmp_path / "dqn.zip")


def test_a_zip_saved_by_version_0_1_loads(cartpole_buffer, tmp_path):
    """Zips of sb3-bcqq 0.1: the policies lived in ``sb3_bcqq.policies`` and VQCPolicy's scaling defaulted to arctan."""
    model = BCQQ("VQCPolicy", None, replay_buffer=cartpole_buffer, seed=0, policy_kwargs=dict(angle_scaling="arctan"))
    model.learn(10)
    model.save(tmp_path / "new.zip")
    with zipfile.ZipFile(tmp_path / "new.zip") as src, zipfile.ZipFile(tmp_path / "old.zip", "w") as dst:
        for item in src.namelist():
            payload = src.read(item)
            if item == "data":
                data = json.loads(payload)
                data["policy_class"]["__module__"] = "sb3_bcqq.policies"
                data["policy_kwargs"] = {}  # 0.1 did not store its default scaling
                payload = json.dumps(data).encode()
            dst.writestr(item, payload)
    old = BCQQ.load(tmp_path / "old.zip")
    assert old.policy.angle_scaling == "arctan"
    obs = th.randn(16, 4)
    th.testing.assert_close(old.policy.q_net(obs), model.policy.q_net(obs), rtol=0, atol=0)


def test_sb3_parameter_and_save_options(cartpole_buffer, tmp_path):
    model = BCQQ("MlpPolicy", None, replay_buffer=cartpole_buffer, seed=0, gamma=0.9, policy_kwargs=dict(net_arch=[8]))
    params = model.get_parameters()
    assert set(params) == {"policy", "policy.optimizer"}
    other = BCQQ("MlpPolicy", None, replay_buffer=cartpole_buffer, seed=1, policy_kwargs=dict(net_arch=[8]))
    other.set_parameters(params, exact_match=True)
    for key, value in model.policy.state_dict().items():
        assert th.equal(value, other.policy.state_dict()[key])
    with pytest.raises(ValueError):
        other.set_parameters({"policy": params["policy"]}, exact_match=True)  # the optimizer is missing
    with pytest.raises(ValueError):
        other.set_parameters({**params, "not_a_module": {}}, exact_match=True)
    model.save(tmp_path / "m.zip", exclude=["gamma"])
    loaded = BCQQ.load(tmp_path / "m.zip", custom_objects=dict(learning_rate=0.5, threshold=0.7))
    assert loaded.gamma == 0.99  # excluded from the zip: the constructor default
    assert loaded.learning_rate == 0.5 and loaded.threshold == 0.7 and loaded.policy.threshold == 0.7
    model.save(tmp_path / "full.zip")
    assert BCQQ.load(tmp_path / "full.zip").gamma == 0.9
