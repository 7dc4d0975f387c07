"""BCQQ as an SB3 algorithm: offline learning, logging, callbacks, determinism, the settings it refuses."""

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from conftest import capture_logs
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.callbacks import (
    CallbackList,
    CheckpointCallback,
    ConvertCallback,
    EvalCallback,
    EveryNTimesteps,
    StopTrainingOnMaxEpisodes,
    StopTrainingOnRewardThreshold,
)
from stable_baselines3.common.monitor import Monitor

from sb3_bcqq import BCQQ, collect_transitions, from_arrays
from sb3_bcqq.data import PackedTransitions, buffer_arrays


class ExplodingEnv(gym.Env):
    """CartPole's spaces; running it is an error."""

    observation_space = gym.make("CartPole-v1").observation_space
    action_space = spaces.Discrete(2)

    def reset(self, *, seed=None, options=None):
        raise AssertionError("learn() must not reset the env")

    def step(self, action):
        raise AssertionError("learn() must not step the env")


def test_learn_never_touches_the_env_and_logs_the_train_values(cartpole_buffer):
    model = BCQQ("MlpPolicy", ExplodingEnv(), replay_buffer=cartpole_buffer, seed=0, policy_kwargs=dict(net_arch=[16]))
    logs = capture_logs(model)
    model.learn(50, log_interval=20)
    assert model.num_timesteps == 50
    assert [step for step, _ in logs.dumps] == [20, 40, 50]  # every log_interval, and the last step
    last = logs.dumps[-1][1]
    for key in ("train/q_loss", "train/generator_loss", "train/q_mean", "train/allowed_actions", "train/learning_rate"):
        assert np.isfinite(last[key]), key
    for threshold, size in ((0.0, 2.0), (1.0, 1.0)):  # every action allowed; only the generator's argmax
        ends = BCQQ("MlpPolicy", None, replay_buffer=cartpole_buffer, seed=0, threshold=threshold)
        ends_logs = capture_logs(ends)
        ends.learn(10, log_interval=10)
        assert ends_logs.dumps[-1][1]["train/allowed_actions"] == size
    assert last["train/learning_rate"] == 3e-4  # the default, as logged
    model.learn(20, reset_num_timesteps=False, log_interval=0)
    assert model.num_timesteps == 70 and logs.dumps[-1][0] == 70


def test_tensorboard_gets_the_last_step_of_learn(cartpole_buffer, tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    model = BCQQ("MlpPolicy", None, replay_buffer=cartpole_buffer, seed=0, tensorboard_log=str(tmp_path))
    model.learn(500)  # fewer steps than the default log_interval of 1000
    model.learn(100, reset_num_timesteps=False)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["BCQQ_1"]  # continuing writes into the same run
    events = EventAccumulator(str(tmp_path / "BCQQ_1"))
    events.Reload()
    assert [e.step for e in events.Scalars("train/q_loss")] == [500, 600]
    assert [e.step for e in events.Scalars("train/allowed_actions")] == [500, 600]


def test_truncation_bootstraps_and_termination_does_not():
    data = buffer_arrays(collect_transitions(gym.make("CartPole-v1", max_episode_steps=5), 12, seed=0))
    assert data["truncated"].any() and not (data["truncated"] & data["terminated"]).any()
    packed = PackedTransitions(data)
    assert th.equal(packed.terminated, th.as_tensor(data["terminated"], dtype=th.float32))  # truncations stay 0


def test_the_generator_excludes_an_action_never_in_the_data():
    buffer = collect_transitions("CartPole-v1", 300, policy=lambda obs: 0, seed=0)
    model = BCQQ("MlpPolicy", None, replay_buffer=buffer, learning_rate=1e-3, seed=0, policy_kwargs=dict(net_arch=[32, 32]))
    model.learn(400)
    states = np.random.default_rng(0).normal(scale=[1.0, 1.0, 0.1, 1.0], size=(500, 4)).astype(np.float32)
    actions, _ = model.predict(states)
    assert (actions == 0).all()


@pytest.mark.parametrize("policy", ["MlpPolicy", "VQCPolicy"])
def test_same_seed_same_parameters_and_another_seed_others(cartpole_buffer, policy):
    def trained(seed):
        model = BCQQ(policy, None, replay_buffer=cartpole_buffer, learning_rate=1e-2, seed=seed)
        model.learn(30)
        return th.cat([p.detach().reshape(-1) for p in model.policy.parameters()])

    assert th.equal(trained(7), trained(7))
    assert not th.equal(trained(7), trained(8))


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
    # counting episodes means nothing offline: named before training, wherever the callback sits
    episodes = StopTrainingOnMaxEpisodes(max_episodes=3)
    nested = EvalCallback(Monitor(gym.make("CartPole-v1")), callback_after_eval=episodes)
    for callback in (episodes, [checkpoint, episodes], CallbackList([EveryNTimesteps(5, episodes)]), nested):
        with pytest.raises(ValueError, match="StopTrainingOnMaxEpisodes counts the episodes of the training env"):
            model.learn(10, callback=callback, reset_num_timesteps=False)
    assert model.num_timesteps == 60 and checkpoint.n_calls == 60


def test_buffer_smaller_than_a_batch_and_mixed_policies_train():
    buffer = collect_transitions("CartPole-v1", 25, seed=0)
    for policy, kwargs in (("VQCPolicy", dict(generator_network="mlp")), ("MlpPolicy", dict(generator_network="vqc"))):
        model = BCQQ(policy, None, replay_buffer=buffer, batch_size=32, seed=0, policy_kwargs=kwargs)
        logs = capture_logs(model)
        before = {name: p.detach().clone() for name, p in model.policy.named_parameters()}
        model.learn(5)
        changed = {name for name, p in model.policy.named_parameters() if not th.equal(p, before[name])}
        kinds = (model.policy.q_network, model.policy.generator_network)
        assert kinds == (("vqc", "mlp") if policy == "VQCPolicy" else ("mlp", "vqc"))
        # every parameter of both networks moved, and the target followed (polyak)
        assert changed == set(before)
        assert np.isfinite(logs.last("train/q_loss")) and np.isfinite(logs.last("train/generator_loss"))


def test_bad_settings_are_refused_with_their_name(cartpole_buffer):
    cases = [
        (dict(gamma=1.5), "gamma must lie in"),
        (dict(gamma=-0.1), "gamma must lie in"),
        (dict(learning_rate=0), "learning_rate must be > 0"),
        (dict(learning_rate=lambda progress: -1.0), "learning_rate must be > 0"),
        (dict(threshold=1.5), "threshold must lie in"),
        (dict(batch_size=0), "batch_size must be an integer >= 1, got 0"),
        (dict(batch_size=2.5), "batch_size must be an integer >= 1, got 2.5"),
        (dict(batch_size="32"), "batch_size must be an integer >= 1, got '32'"),
        (dict(gamma="0.9"), r"gamma must lie in \[0, 1\], got '0.9'"),
        (dict(threshold=True), r"threshold must lie in \[0, 1\], got True"),
        (dict(tau=None), r"tau must lie in \(0, 1\], got None"),
        (dict(learning_rate=float("nan")), "learning_rate must be > 0"),
        (dict(tau=0.0), "tau must lie in"),
        (dict(target_update_interval=0), "target_update_interval"),
        (dict(loss="l1"), "loss must be one of"),
        (dict(target_action_state="previous"), "target_action_state"),
        (dict(seed=-1), r"seed must be an integer in \[0, 2\*\*32\) or None, got -1"),
        (dict(seed=1.5), "seed must be an integer"),
        (dict(policy_kwargs=dict(threshold=0.5)), r"threshold is an argument of BCQQ: BCQQ\(..., threshold=0.5\), not"),
    ]
    for kwargs, message in cases:
        with pytest.raises(ValueError, match=message):
            BCQQ("MlpPolicy", None, replay_buffer=cartpole_buffer, **kwargs)


def test_unknown_policy_names_the_known_ones(cartpole_buffer):
    with pytest.raises(ValueError, match=r"Policy 'CnnPolicy' unknown: BCQQ's policies are 'MlpPolicy', 'VQCPolicy'"):
        BCQQ("CnnPolicy", None, replay_buffer=cartpole_buffer)


def test_learn_takes_whole_numbers_of_steps(cartpole_buffer):
    model = BCQQ("MlpPolicy", None, replay_buffer=cartpole_buffer, batch_size=8, seed=0)
    model.learn(3.0)  # 1e4 as SB3 takes it
    assert model.num_timesteps == 3
    model.learn(np.int64(2), reset_num_timesteps=False)
    assert model.num_timesteps == 5
    for bad in (-1, 2.5, "x"):  # -1 logged every step, "x" was a TypeError
        with pytest.raises(
            ValueError, match=f"log_interval must be an integer >= 0 \\(0: log at the end only\\), got {bad!r}"
        ):
            model.learn(1, log_interval=bad)
    for bad in (2.5, -1, True, "10", float("inf")):
        with pytest.raises(ValueError, match=f"total_timesteps must be a whole number of gradient steps >= 0, got {bad!r}"):
            model.learn(bad)
    assert model.num_timesteps == 5


def test_bad_data_and_spaces_are_refused(cartpole_buffer):
    with pytest.raises(ValueError, match="discrete action space"):
        BCQQ("MlpPolicy", gym.make("Pendulum-v1"))
    dict_env = gym.make("CartPole-v1")
    dict_env.observation_space = spaces.Dict({"x": spaces.Box(-1, 1, (2,))})
    with pytest.raises(ValueError, match="Box, Discrete, MultiDiscrete or MultiBinary observation space") as err:
        BCQQ("MlpPolicy", dict_env)
    assert "FlattenObservation" in str(err.value) and "--env my_module:MyEnv-v0" in str(err.value)
    with pytest.raises(ValueError, match="env= or replay_buffer="):
        BCQQ("MlpPolicy", None)
    with pytest.raises(ValueError, match="do not match the env"):
        BCQQ("MlpPolicy", gym.make("Acrobot-v1"), replay_buffer=cartpole_buffer)
    with pytest.raises(TypeError, match=r"from_minari.*from_d3rlpy"):
        BCQQ("MlpPolicy", None, replay_buffer=buffer_arrays(cartpole_buffer))
    empty = ReplayBuffer(10, cartpole_buffer.observation_space, cartpole_buffer.action_space)
    with pytest.raises(ValueError, match="empty"):
        BCQQ("MlpPolicy", None, replay_buffer=empty).learn(1)
    with pytest.raises(ValueError, match="replay buffer is empty"):
        BCQQ("MlpPolicy", "CartPole-v1").learn(1)
    data = buffer_arrays(cartpole_buffer)
    data["next_obs"][7, 2] = np.nan
    nan_buffer = from_arrays(**data, n_actions=2)
    with pytest.raises(ValueError, match=r"NaN or inf in 'next_obs' .first at transition 7"):
        BCQQ("MlpPolicy", None, replay_buffer=nan_buffer).learn(1)
    assert np.isnan(nan_buffer.next_observations[7, 0, 2])  # the data is reported, never altered


def test_learn_leaves_the_buffer_untouched(cartpole_buffer):
    before = {k: v.copy() for k, v in buffer_arrays(cartpole_buffer).items()}
    BCQQ("VQCPolicy", None, replay_buffer=cartpole_buffer, seed=0).learn(3)
    BCQQ("MlpPolicy", None, replay_buffer=cartpole_buffer, policy_kwargs=dict(net_arch=[8])).learn(3)
    after = buffer_arrays(cartpole_buffer)
    assert all(np.array_equal(before[k], after[k]) for k in before)


def test_missing_optional_packages_name_the_extra(cartpole_buffer, monkeypatch):
    import builtins

    real_import = builtins.__import__

    def without(*names):
        def fake(name, *args, **kwargs):
            if name.split(".")[0] in names:
                raise ImportError(f"No module named {name!r}")
            return real_import(name, *args, **kwargs)

        return fake

    model = BCQQ("MlpPolicy", None, replay_buffer=cartpole_buffer, policy_kwargs=dict(net_arch=[8]))
    monkeypatch.setattr(builtins, "__import__", without("rich"))
    with pytest.raises(ImportError, match=r"progress_bar=True needs tqdm and rich: pip install 'sb3-bcqq\[extra\]'"):
        model.learn(2, progress_bar=True)
    monkeypatch.setattr(builtins, "__import__", without("tensorboard"))
    model.tensorboard_log = "runs"
    with pytest.raises(ImportError, match=r"tensorboard_log needs the tensorboard package: pip install 'sb3-bcqq\[extra\]'"):
        model.learn(2)
