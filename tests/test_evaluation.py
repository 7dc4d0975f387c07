"""Seeded evaluation during training: SeededEvalCallback's episodes are evaluate_seeded's, the same in every run."""

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3.common.env_util import make_vec_env

from sb3_bcqq import BCQQ, SeededEvalCallback, evaluate_seeded, noisy_expert_transitions


def test_every_evaluation_resets_the_same_seeded_episodes(tmp_path):
    buffer = noisy_expert_transitions(100, epsilon=0.1, seed=0)
    runs = []
    for run in range(2):
        model = BCQQ("MlpPolicy", None, replay_buffer=buffer, seed=0, learning_rate=3e-3, policy_kwargs=dict(net_arch=[16]))
        callback = SeededEvalCallback(
            "CartPole-v1", seed=7, eval_freq=100, n_eval_episodes=3, log_path=str(tmp_path / str(run)), verbose=0
        )
        model.learn(300, callback=callback)
        assert callback.evaluations_timesteps == [100, 200, 300]
        # the last evaluation saw the final model on the episodes reset with seeds 7, 8, 9 (and not 8, 9, 10)
        last = np.array(callback.evaluations_results[-1])
        np.testing.assert_array_equal(last, evaluate_seeded(model, "CartPole-v1", 3, seed=7))
        assert not np.array_equal(last, evaluate_seeded(model, "CartPole-v1", 3, seed=8))
        runs.append(np.array(callback.evaluations_results))
    np.testing.assert_array_equal(runs[0], runs[1])
    with pytest.raises(ValueError, match="seed must be a non-negative integer, got -1"):
        SeededEvalCallback("CartPole-v1", seed=-1)
    with pytest.raises(TypeError, match=r"eval_env must be one gymnasium env or its id .* got DummyVecEnv"):
        SeededEvalCallback(make_vec_env("CartPole-v1", n_envs=2))


def test_a_continued_run_keeps_the_earlier_evaluations_and_the_schedule(tmp_path):
    buffer = noisy_expert_transitions(50, epsilon=0.1, seed=0)
    model = BCQQ("MlpPolicy", None, replay_buffer=buffer, seed=0, policy_kwargs=dict(net_arch=[8]))
    settings = dict(eval_freq=10, n_eval_episodes=2, log_path=str(tmp_path), verbose=0)
    model.learn(30, callback=SeededEvalCallback("CartPole-v1", **settings))
    logged = np.load(tmp_path / "evaluations.npz")
    callback = SeededEvalCallback("CartPole-v1", **settings)
    callback.continue_from(20)  # the step-30 evaluation is dropped, to be made again
    assert callback.n_calls == 20 and callback.evaluations_timesteps == [10, 20]
    assert callback.best_mean_reward == max(float(np.mean(r)) for r in logged["results"][:2])
    np.testing.assert_array_equal(callback.evaluations_results, logged["results"][:2])


def test_evaluations_refuse_a_vec_env_and_bad_counts():
    from sb3_bcqq.evaluation import run_until_failure

    def policy(obs):
        return 0

    venv = make_vec_env("CartPole-v1", n_envs=1)
    with pytest.raises(TypeError, match=r"env must be one gymnasium env or its id .* got DummyVecEnv; .*evaluate_policy"):
        evaluate_seeded(policy, venv)
    with pytest.raises(TypeError, match=r"env must be one gymnasium env or its id .* got DummyVecEnv; pass the env id"):
        run_until_failure(policy, venv)
    for n in (0, 2.5, True):
        with pytest.raises(ValueError, match=f"n_episodes must be an integer >= 1, got {n!r}"):
            evaluate_seeded(policy, "CartPole-v1", n_episodes=n)
    with pytest.raises(ValueError, match="seed must be a non-negative integer, got -1"):
        evaluate_seeded(policy, "CartPole-v1", seed=-1)
    with pytest.raises(ValueError, match=r"seed must be a non-negative integer, got 0\.5"):
        run_until_failure(policy, "CartPole-v1", seed=0.5)
    # a numpy integer is a seed as a Python one is (gymnasium's reset takes Python ints only)
    for env in ("CartPole-v1", gym.make("CartPole-v1")):
        assert evaluate_seeded(policy, env, 2, seed=np.int64(5)).tolist() == evaluate_seeded(policy, env, 2, seed=5).tolist()
    assert run_until_failure(policy, "CartPole-v1", seed=np.int64(3)) == run_until_failure(policy, "CartPole-v1", seed=3)
    assert SeededEvalCallback("CartPole-v1", seed=np.int64(7)).reset_seed == 7
    buffer = noisy_expert_transitions(30, seed=0)
    numpy_seeded = BCQQ("MlpPolicy", None, replay_buffer=buffer, seed=np.int64(3), policy_kwargs=dict(net_arch=[4]))
    python_seeded = BCQQ("MlpPolicy", None, replay_buffer=buffer, seed=3, policy_kwargs=dict(net_arch=[4]))
    numpy_seeded.learn(5)
    python_seeded.learn(5)
    assert all(
        th.equal(a, b) for a, b in zip(numpy_seeded.policy.parameters(), python_seeded.policy.parameters(), strict=True)
    )


def test_an_action_outside_the_space_and_an_eval_env_of_other_spaces_are_named():
    from sb3_bcqq.evaluation import run_until_failure

    for evaluate in (  # gymnasium's own check is an AssertionError from inside step
        lambda: evaluate_seeded(lambda obs: 2, "CartPole-v1", n_episodes=2),
        lambda: run_until_failure(lambda obs: -1, "CartPole-v1"),
    ):
        with pytest.raises(ValueError, match=r"The policy gave action -?\d, outside the env's Discrete\(2\)"):
            evaluate()
    model = BCQQ("MlpPolicy", None, replay_buffer=noisy_expert_transitions(30, seed=0), policy_kwargs=dict(net_arch=[4]))
    callback = SeededEvalCallback("Acrobot-v1", eval_freq=5)  # named before training, not at the first evaluation
    with pytest.raises(ValueError, match=r"The model's spaces .* do not match the env Acrobot-v1's"):
        model.learn(10, callback=callback)
    assert model.num_timesteps == 0
    with pytest.raises(ValueError, match="n_eval_episodes must be an integer >= 1, got 0"):  # NaN means otherwise
        SeededEvalCallback("CartPole-v1", n_eval_episodes=0)
