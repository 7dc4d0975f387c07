import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.callbacks import (
    CheckpointCallback,
    ConvertCallback,
    EvalCallback,
    EveryNTimesteps,
    StopTrainingOnRewardThreshold,
)
from stable_baselines3.common.monitor import Monitor

from sb3_bcqq import BCQQ, collect_transitions
from sb3_bcqq.bcqq import bcq_target
from sb3_bcqq.data.buffers import arrays_to_buffer, buffer_arrays
from sb3_bcqq.policies import allowed_actions


class ExplodingEnv(gym.Env):
    """CartPole's spaces; running it is an error."""

    observation_space = gym.make("CartPole-v1").observation_space
    action_space = spaces.Discrete(2)

    def reset(self, *, seed=None, options=None):
        raise AssertionError("learn() must not reset the env")

    def step(self, action):
        raise AssertionError("learn() must not step the env")


def test_target_on_hand_built_batch():
    q_online = th.tensor([[1.0, 5.0], [2.0, 0.0], [0.0, 3.0]])
    q_target = th.tensor([[10.0, 20.0], [30.0, 40.0], [50.0, 60.0]])
    logits = th.log(th.tensor([[0.9, 0.1], [0.5, 0.5], [0.2, 0.8]]))
    rewards = th.tensor([1.0, 1.0, 1.0])
    terminated = th.tensor([0.0, 1.0, 0.0])  # row 1 terminal; a truncation is terminated = 0
    y, mask = bcq_target(q_online, logits, q_target, rewards, terminated, 0.9, 0.3)
    # row 0: action 1 has ratio 0.1/0.9 < 0.3 -> only action 0 -> Q_target 10; row 2: both allowed, argmax online 1
    assert mask.tolist() == [[True, False], [True, True], [False, True]]
    th.testing.assert_close(y, th.tensor([1.0 + 0.9 * 10.0, 1.0, 1.0 + 0.9 * 60.0]))
    # threshold 0: plain Double-DQN (online argmax, target value)
    y0, mask0 = bcq_target(q_online, logits, q_target, rewards, th.zeros(3), 0.9, 0.0)
    assert mask0.all()
    th.testing.assert_close(y0, th.tensor([1.0 + 0.9 * 20.0, 1.0 + 0.9 * 30.0, 1.0 + 0.9 * 60.0]))
    # threshold 1: only the generator's argmax (row 1: a tie keeps both)
    _, mask1 = bcq_target(q_online, logits, q_target, rewards, th.zeros(3), 0.9, 1.0)
    assert mask1.tolist() == [[True, False], [True, True], [False, True]]
    assert allowed_actions(th.log(th.tensor([[0.6, 0.4]])), 1.0).tolist() == [[True, False]]


def test_truncation_bootstraps_and_termination_does_not(cartpole_buffer):
    data = buffer_arrays(collect_transitions(gym.make("CartPole-v1", max_episode_steps=5), 12, seed=0))
    assert data["truncated"].any() and not (data["truncated"] & data["terminated"]).any()
    model = BCQQ("MlpPolicy", None, replay_buffer=cartpole_buffer, seed=0)
    model._setup_data()
    assert model._data["terminated"].sum().item() == buffer_arrays(cartpole_buffer)["terminated"].sum()


def test_generator_excludes_an_action_never_in_the_data():
    env = gym.make("CartPole-v1")
    buffer = collect_transitions(env, 300, policy=lambda obs: 0, seed=0)
    model = BCQQ("MlpPolicy", None, replay_buffer=buffer, learning_rate=1e-3, seed=0, policy_kwargs=dict(net_arch=[32, 32]))
    model.learn(400)
    states = np.random.default_rng(0).normal(scale=[1.0, 1.0, 0.1, 1.0], size=(500, 4)).astype(np.float32)
    actions, _ = model.predict(states)
    assert (actions == 0).all()


def test_learn_never_touches_env_and_logs(cartpole_buffer, tmp_path):
    model = BCQQ("MlpPolicy", ExplodingEnv(), replay_buffer=cartpole_buffer, seed=0, tensorboard_log=str(tmp_path))
    model.learn(50, log_interval=0)
    values = dict(model.logger.name_to_value)
    assert model.num_timesteps == 50
    for key in ("train/q_loss", "train/generator_loss", "train/q_mean", "train/allowed_actions", "train/learning_rate"):
        assert key in values
    assert values["train/allowed_actions"] >= 1.0 and values["train/allowed_actions"] <= 2.0
    model.learn(20, reset_num_timesteps=False, log_interval=10)
    assert model.num_timesteps == 70
    assert sorted(p.name for p in tmp_path.iterdir()) == ["BCQQ_1"]


@pytest.mark.parametrize("policy", ["MlpPolicy", "VQCPolicy"])
def test_save_load_identical_predictions(policy, cartpole_buffer, tmp_path):
    kwargs = dict(angle_scaling="minmax") if policy == "VQCPolicy" else dict(net_arch=[16, 16])
    model = BCQQ(policy, None, replay_buffer=cartpole_buffer, learning_rate=1e-2, seed=0, policy_kwargs=kwargs)
    model.learn(60)
    obs = np.random.default_rng(1).normal(size=(64, 4)).astype(np.float32)
    actions, _ = model.predict(obs)
    model.save(tmp_path / "m.zip")
    for env in (None, gym.make("CartPole-v1")):
        loaded = BCQQ.load(tmp_path / "m.zip", env=env)
        assert np.array_equal(loaded.predict(obs)[0], actions)
        q = model.policy.q_net(model.policy.features(th.as_tensor(obs)))
        th.testing.assert_close(loaded.policy.q_net(loaded.policy.features(th.as_tensor(obs))), q)
    if policy == "VQCPolicy":
        th.testing.assert_close(loaded.policy.q_net.scaling.data_max, model.policy.q_net.scaling.data_max)
        assert loaded.policy.q_net.scaling.is_fitted
    # the data is not in the zip
    with pytest.raises(ValueError, match="replay buffer is empty"):
        loaded.learn(1)
    model.save_replay_buffer(tmp_path / "rb.pkl")
    loaded.load_replay_buffer(tmp_path / "rb.pkl")
    loaded.learn(5)
    single, _ = loaded.predict(obs[0])
    assert single.shape == () and loaded.action_space.contains(int(single))
    with pytest.raises(ValueError):
        loaded.predict(gym.make("CartPole-v1").reset(seed=0))


def test_same_seed_same_parameters(cartpole_buffer):
    params = []
    for _ in range(2):
        model = BCQQ("VQCPolicy", None, replay_buffer=cartpole_buffer, learning_rate=1e-2, seed=7)
        model.learn(30)
        params.append(th.cat([p.detach().reshape(-1) for p in model.policy.parameters()]))
    assert th.equal(params[0], params[1])
    other = BCQQ("VQCPolicy", None, replay_buffer=cartpole_buffer, learning_rate=1e-2, seed=8)
    other.learn(30)
    assert not th.equal(params[0], th.cat([p.detach().reshape(-1) for p in other.policy.parameters()]))


def test_callbacks(cartpole_buffer, tmp_path):
    calls = []

    def on_step(_locals, _globals):
        calls.append(1)
        return True

    eval_cb = EvalCallback(
        Monitor(gym.make("CartPole-v1")),
        callback_on_new_best=StopTrainingOnRewardThreshold(reward_threshold=0.0),
        n_eval_episodes=2,
        eval_freq=10,
    )
    model = BCQQ("MlpPolicy", None, replay_buffer=cartpole_buffer, seed=0, policy_kwargs=dict(net_arch=[16]))
    model.learn(100, callback=eval_cb)
    assert model.num_timesteps == 10  # the first evaluation beats threshold 0 and stops training
    checkpoint = CheckpointCallback(save_freq=20, save_path=str(tmp_path), name_prefix="bcqq")
    every = EveryNTimesteps(n_steps=25, callback=CheckpointCallback(save_freq=1, save_path=str(tmp_path / "every")))
    model.learn(60, callback=[checkpoint, every, ConvertCallback(on_step)], progress_bar=True)
    assert len(calls) == 60 == model.num_timesteps == checkpoint.n_calls
    assert sorted(p.name for p in tmp_path.glob("bcqq_*.zip")) == [
        "bcqq_20_steps.zip",
        "bcqq_40_steps.zip",
        "bcqq_60_steps.zip",
    ]
    assert len(list((tmp_path / "every").glob("*.zip"))) == 2


def test_buffer_smaller_than_batch_and_mixed_policy():
    buffer = collect_transitions("CartPole-v1", 25, seed=0)
    model = BCQQ("VQCPolicy", None, replay_buffer=buffer, batch_size=32, seed=0, policy_kwargs=dict(generator_network="mlp"))
    model.learn(5)
    assert model.policy.q_network == "vqc" and model.policy.generator_network == "mlp"
    reverse = BCQQ("MlpPolicy", None, replay_buffer=buffer, seed=0, policy_kwargs=dict(generator_network="vqc"))
    reverse.learn(5)


def test_parameter_counts_of_the_paper():
    buffer = collect_transitions("CartPole-v1", 10, seed=0)
    count = lambda m: sum(p.numel() for p in m.parameters())  # noqa: E731
    big = BCQQ("MlpPolicy", None, replay_buffer=buffer)
    small = BCQQ("MlpPolicy", None, replay_buffer=buffer, policy_kwargs=dict(net_arch=[5, 5]))
    quantum = BCQQ("VQCPolicy", None, replay_buffer=buffer)
    assert (count(big.q_net), count(big.generator)) == (67586, 67586)
    assert (count(small.q_net), count(small.generator)) == (67, 67)
    assert (count(quantum.q_net), count(quantum.generator)) == (42, 42)


def test_bad_input_errors(cartpole_buffer):
    with pytest.raises(ValueError, match="discrete action space"):
        BCQQ("MlpPolicy", gym.make("Pendulum-v1"))
    dict_env = gym.make("CartPole-v1")
    dict_env.observation_space = spaces.Dict({"x": spaces.Box(-1, 1, (2,))})
    with pytest.raises(ValueError, match="Box observation space"):
        BCQQ("MlpPolicy", dict_env)
    with pytest.raises(ValueError, match="env= or replay_buffer="):
        BCQQ("MlpPolicy", None)
    with pytest.raises(ValueError, match="threshold"):
        BCQQ("MlpPolicy", None, replay_buffer=cartpole_buffer, threshold=1.5)
    with pytest.raises(ValueError, match="batch_size"):
        BCQQ("MlpPolicy", None, replay_buffer=cartpole_buffer, batch_size=0)
    with pytest.raises(ValueError, match="do not match"):
        BCQQ("MlpPolicy", gym.make("Acrobot-v1"), replay_buffer=cartpole_buffer)
    empty = ReplayBuffer(10, cartpole_buffer.observation_space, cartpole_buffer.action_space)
    with pytest.raises(ValueError, match="empty"):
        BCQQ("MlpPolicy", None, replay_buffer=empty).learn(1)
    with pytest.raises(ValueError, match="replay buffer is empty"):
        BCQQ("MlpPolicy", "CartPole-v1").learn(1)
    data = buffer_arrays(cartpole_buffer)
    data["next_obs"][7, 2] = np.nan
    nan_buffer = arrays_to_buffer(data, cartpole_buffer.observation_space, cartpole_buffer.action_space)
    with pytest.raises(ValueError, match=r"NaN or inf in 'next_obs' .first at transition 7"):
        BCQQ("MlpPolicy", None, replay_buffer=nan_buffer).learn(1)
    assert np.isnan(nan_buffer.next_observations[7, 0, 2])  # the data is reported, never altered
    before = cartpole_buffer.dones.copy()
    BCQQ("MlpPolicy", None, replay_buffer=cartpole_buffer, policy_kwargs=dict(net_arch=[8])).learn(3)
    assert np.array_equal(before, cartpole_buffer.dones)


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
