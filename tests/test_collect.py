"""Collecting datasets: exactly N seeded transitions, the CartPole expert, SB3 models as behaviour policies, evaluation."""

import pickle

import gymnasium as gym
import numpy as np
import pytest
import torch as th

from sb3_bcqq import BCQQ, CartPoleExpert, collect_transitions
from sb3_bcqq.data import buffer_arrays, n_transitions
from sb3_bcqq.evaluation import evaluate_seeded


def test_collect_exactly_n_and_seeded():
    a = collect_transitions("CartPole-v1", 123, seed=5)
    b = collect_transitions("CartPole-v1", 123, seed=5)
    c = collect_transitions("CartPole-v1", 123, seed=6)
    assert n_transitions(a) == 123
    da, db, dc = buffer_arrays(a), buffer_arrays(b), buffer_arrays(c)
    for key in da:
        assert np.array_equal(da[key], db[key])
    assert not np.array_equal(da["obs"], dc["obs"])
    # consecutive rows chain s' -> s except across episode ends
    cont = ~(da["terminated"] | da["truncated"])[:-1]
    assert np.allclose(da["next_obs"][:-1][cont], da["obs"][1:][cont])


def test_expert_scores_500_and_epsilon_noise():
    expert = CartPoleExpert()
    assert evaluate_seeded(expert, "CartPole-v1", 10, seed=0).tolist() == [500.0] * 10
    assert evaluate_seeded(expert, "CartPole-v1", 50, seed=100).tolist() == [500.0] * 50
    with pytest.raises(ValueError, match=r"CartPoleExpert acts on CartPole's 4 observation features, .* shape \(6,\)"):
        collect_transitions("Acrobot-v1", 5, policy=expert)
    data = buffer_arrays(collect_transitions("CartPole-v1", 2000, policy=expert, epsilon=0.1, seed=0))
    greedy = np.array([expert(o) for o in data["obs"]])
    disagree = (greedy != data["action"]).mean()
    assert 0.02 < disagree < 0.09  # epsilon 0.1, half of the random actions equal the expert's
    clean = buffer_arrays(collect_transitions("CartPole-v1", 50, policy=expert, seed=0))
    assert np.array_equal(clean["action"], [expert(o) for o in clean["obs"]])


def test_a_policy_must_return_one_action_index_in_the_space():
    from stable_baselines3.common.env_util import make_vec_env

    for value in (0.7, [0.2, 0.8], np.array([0.1, 0.9]), "1"):
        with pytest.raises(ValueError, match=r"A policy must return one action index \(an integer\), got .*argmax"):
            collect_transitions("CartPole-v1", 5, policy=lambda obs, v=value: v)
    with pytest.raises(ValueError, match=r"The policy gave action 5, outside the env's Discrete\(2\)"):
        collect_transitions("CartPole-v1", 5, policy=lambda obs: 5)
    # what a policy may return: ints of any kind, whole floats, one-element arrays and tensors, bools (push right?)
    for value in (1, np.int32(1), 1.0, np.array([1]), th.tensor(1), True):
        data = buffer_arrays(collect_transitions("CartPole-v1", 5, policy=lambda obs, v=value: v, seed=0))
        assert data["action"].tolist() == [1] * 5
    for n in (2.5, "10", 0):
        with pytest.raises(ValueError, match=f"n must be an integer >= 1 \\(transitions\\), got {n!r}"):
            collect_transitions("CartPole-v1", n)
    with pytest.raises(ValueError, match="epsilon must lie in"):
        collect_transitions("CartPole-v1", 5, epsilon="0.1")
    with pytest.raises(TypeError, match=r"env must be one gymnasium env or its id .* got DummyVecEnv"):
        collect_transitions(make_vec_env("CartPole-v1", n_envs=2), 5)


def test_sb3_model_as_behaviour_policy(cartpole_buffer):
    model = BCQQ("MlpPolicy", None, replay_buffer=cartpole_buffer, policy_kwargs=dict(net_arch=[8]))
    data = buffer_arrays(collect_transitions("CartPole-v1", 20, policy=model, seed=0))
    assert np.array_equal(data["action"], model.predict(data["obs"])[0])


def test_a_policy_trained_on_normalised_observations_sees_them_and_the_data_keeps_the_envs(tmp_path):
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    stats = VecNormalize(DummyVecEnv([lambda: gym.make("CartPole-v1")]))
    stats.obs_rms.mean, stats.obs_rms.var = np.array([0.1, 0.2, -0.1, 0.3]), np.array([4.0, 9.0, 0.25, 1.0])
    stats.save(tmp_path / "vecnormalize.pkl")
    seen = []

    def policy(obs):
        seen.append(np.array(obs))
        return int(obs[2] > 0.2)

    data = buffer_arrays(collect_transitions("CartPole-v1", 30, policy, seed=0, vec_normalize=tmp_path / "vecnormalize.pkl"))
    expected = (data["obs"] - np.array([0.1, 0.2, -0.1, 0.3])) / np.sqrt(np.array([4.0, 9.0, 0.25, 1.0]) + 1e-8)
    np.testing.assert_allclose(np.array(seen), expected, rtol=1e-6, atol=1e-6)
    np.testing.assert_array_equal(data["action"], (expected[:, 2] > 0.2).astype(int))
    raw = buffer_arrays(collect_transitions("CartPole-v1", 30, policy, seed=0, vec_normalize=stats))  # the object
    np.testing.assert_array_equal(raw["obs"], data["obs"])
    acrobot = VecNormalize(DummyVecEnv([lambda: gym.make("Acrobot-v1")]))
    with pytest.raises(ValueError, match=r"statistics are of observations of shape \(6,\), the env's are Box"):
        collect_transitions("CartPole-v1", 5, policy, vec_normalize=acrobot)
    with pytest.raises(ValueError, match="a random policy sees nothing: leave it out"):
        collect_transitions("CartPole-v1", 5, vec_normalize=stats)
    with pytest.raises(ValueError, match="no file"):
        collect_transitions("CartPole-v1", 5, policy, vec_normalize=tmp_path / "missing.pkl")
    (tmp_path / "other.pkl").write_bytes(pickle.dumps({"obs_rms": 1}))
    with pytest.raises(ValueError, match="holds a dict, not an SB3 VecNormalize"):
        collect_transitions("CartPole-v1", 5, policy, vec_normalize=tmp_path / "other.pkl")


def test_collect_rejects_bad_input():
    with pytest.raises(ValueError, match="discrete action space"):
        collect_transitions("Pendulum-v1", 10)
    with pytest.raises(ValueError, match="n must be"):
        collect_transitions("CartPole-v1", 0)
    with pytest.raises(ValueError, match="epsilon"):
        collect_transitions("CartPole-v1", 5, epsilon=2.0)
    with pytest.raises(ValueError, match="policy must be"):
        collect_transitions(gym.make("CartPole-v1"), 5, policy=42)
    for seed in (-1, 1.5, True):
        with pytest.raises(ValueError, match=f"seed must be a non-negative integer \\(or None\\), got {seed!r}"):
            collect_transitions("CartPole-v1", 5, seed=seed)


def test_side_by_side_evaluation_equals_one_after_another(cartpole_buffer):
    model = BCQQ("VQCPolicy", None, replay_buffer=cartpole_buffer, learning_rate=0.01, seed=0)
    model.learn(100, log_interval=0)
    side_by_side = evaluate_seeded(model, "CartPole-v1", 6, seed=50)
    one_by_one = evaluate_seeded(model, gym.make("CartPole-v1"), 6, seed=50)
    assert side_by_side.tolist() == one_by_one.tolist()
    assert len(set(side_by_side.tolist())) > 1  # different seeds, different episodes
    with pytest.raises(ValueError, match="n_episodes"):
        evaluate_seeded(model, "CartPole-v1", 0)


def test_evaluation_refuses_an_env_whose_spaces_the_model_does_not_have(cartpole_buffer):
    from sb3_bcqq.evaluation import run_until_failure

    model = BCQQ("MlpPolicy", None, replay_buffer=cartpole_buffer, seed=0)
    message = r"The model's spaces .*\(4,\).* do not match the env Acrobot-v1's .*\(6,\).*; evaluate it in the env"
    for evaluate in (lambda env: evaluate_seeded(model, env, 2), lambda env: evaluate_seeded(model.policy, env, 2)):
        with pytest.raises(ValueError, match=message):
            evaluate("Acrobot-v1")
    with pytest.raises(ValueError, match="do not match the env"):
        evaluate_seeded(model, gym.make("Acrobot-v1"), 1)
    with pytest.raises(ValueError, match="do not match the env MountainCar-v0's"):
        run_until_failure(model, "MountainCar-v0")
    assert evaluate_seeded(lambda obs: 0, "Acrobot-v1", 1).tolist() == [-500.0]  # a callable states no spaces


class _Endless(gym.Env):
    """Reward 1 a step, never ends (no time limit)."""

    observation_space = gym.spaces.Box(-1.0, 1.0, (2,))
    action_space = gym.spaces.Discrete(2)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return np.zeros(2, dtype=np.float32), {}

    def step(self, action):
        return np.zeros(2, dtype=np.float32), 1.0, False, False, {}


def test_evaluation_applies_the_time_limit_to_a_given_env():
    env = _Endless()
    assert evaluate_seeded(lambda obs: 0, env, 3, seed=0, max_episode_steps=7).tolist() == [7.0, 7.0, 7.0]
    limited = gym.wrappers.TimeLimit(_Endless(), max_episode_steps=4)  # its own limit, when shorter, stays
    assert evaluate_seeded(lambda obs: 1, limited, 2, max_episode_steps=10).tolist() == [4.0, 4.0]
    assert evaluate_seeded(lambda obs: 0, "CartPole-v1", 2, max_episode_steps=5).tolist() == [5.0, 5.0]
    for bad in (0, -3, True, 7.5):  # 7.5 is not read as 7
        with pytest.raises(ValueError, match="max_episode_steps must be a positive integer or None"):
            evaluate_seeded(lambda obs: 0, env, 1, max_episode_steps=bad)


def test_noisy_expert_buffers_have_n_transitions_and_the_experts_epsilon():
    from sb3_bcqq.data import noisy_expert_transitions

    for n in (25, 50, 100):
        data = buffer_arrays(noisy_expert_transitions(n, epsilon=0.1, seed=0))
        assert n_transitions(noisy_expert_transitions(n, seed=0)) == n == len(data["action"])
        assert np.array_equal(data["obs"], buffer_arrays(noisy_expert_transitions(100, seed=0))["obs"][:n])
    # epsilon 0.1 with 2 actions: the recorded action differs from the expert's with probability 0.05
    data = buffer_arrays(noisy_expert_transitions(20_000, epsilon=0.1, seed=1))
    expert = CartPoleExpert()
    differs = np.mean([expert(o) != a for o, a in zip(data["obs"], data["action"], strict=True)])
    assert abs(differs - 0.05) < 4 * np.sqrt(0.05 * 0.95 / 20_000), differs
    clean = buffer_arrays(noisy_expert_transitions(2_000, epsilon=0.0, seed=1))
    assert all(expert(o) == a for o, a in zip(clean["obs"], clean["action"], strict=True))


def test_globality_runner_stops_at_the_fall_or_the_cap_with_the_exact_return():
    from sb3_bcqq.evaluation import run_until_failure

    # always pushing left: the pole falls; the return is the number of steps until termination, counted by hand
    env = gym.make("CartPole-v1")
    env.reset(seed=3)
    steps = 0
    while True:
        steps += 1
        if env.step(0)[2]:
            break
    assert run_until_failure(lambda o: 0, "CartPole-v1", seed=3, max_return=100_000) == (float(steps), steps, True)
    # the expert never drops the pole: the test runs past CartPole's 500-step limit and stops exactly at the cap
    assert run_until_failure(CartPoleExpert(), "CartPole-v1", seed=0, max_return=2_000) == (2000.0, 2000, False)
    # a return that does not grow (-1 per step, never reaching the goal by pushing nowhere) stops at the step cap
    assert run_until_failure(lambda o: 1, "MountainCar-v0", seed=0, max_steps=300) == (-300.0, 300, False)
    with pytest.raises(ValueError, match=r"max_steps must be an integer >= 1 \(or None\), got 0"):
        run_until_failure(lambda o: 1, "MountainCar-v0", max_steps=0)


def test_actions_counted_from_one_are_refused_and_the_named_wrapper_fixes_them():
    class FromOne(gym.Env):  # actions 1, 2, 3; the reward says which one was taken
        observation_space = gym.spaces.Box(-1, 1, (2,), np.float32)
        action_space = gym.spaces.Discrete(3, start=1)

        def reset(self, *, seed=None, options=None):
            super().reset(seed=seed)
            self.t = 0
            return np.zeros(2, np.float32), {}

        def step(self, action):
            assert self.action_space.contains(action)
            self.t += 1
            return np.zeros(2, np.float32), float(action), self.t >= 5, False, {}

    message = r"counts actions from 0 .* got Discrete\(3, start=1\).*TransformAction\(env, lambda a: a \+ 1"
    with pytest.raises(ValueError, match=message):  # random actions would be 0, 1, 2: one outside the env
        collect_transitions(FromOne(), 10, seed=0)
    with pytest.raises(ValueError, match=message):
        BCQQ("MlpPolicy", FromOne())
    wrapped = gym.wrappers.TransformAction(FromOne(), lambda a: a + 1, gym.spaces.Discrete(3))
    buffer = collect_transitions(wrapped, 10, policy=lambda obs: 2, seed=0)
    data = buffer_arrays(buffer)
    assert data["action"].tolist() == [2] * 10 and data["reward"].tolist() == [3.0] * 10  # stored 2 is the env's 3
    model = BCQQ("MlpPolicy", wrapped, replay_buffer=buffer, policy_kwargs=dict(net_arch=[8]), seed=0)
    model.learn(20)
    assert evaluate_seeded(model, wrapped, 1).tolist() == [5.0 * (model.predict(np.zeros(2))[0] + 1)]
    with pytest.raises(ValueError, match=message):  # the model's action 0 is no action of the unwrapped env
        evaluate_seeded(model, FromOne(), 1)
    assert evaluate_seeded(lambda obs: 3, FromOne(), 1).tolist() == [15.0]  # a callable gives the env's own actions
