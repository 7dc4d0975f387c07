"""Seeded evaluation of a policy: the paper's "10 validation environments"."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from sb3_bcqq.common.actions import action_function
from sb3_bcqq.common.spaces import spaces_match


def _check_fits(model: Any, env: gym.Env, name: str) -> None:
    """Raise ``ValueError`` unless a model that states its spaces (a BCQQ or SB3 model, a policy) has the env's
    observations and actions; a plain callable is taken as it is."""
    observation_space, action_space = getattr(model, "observation_space", None), getattr(model, "action_space", None)
    if observation_space is None or action_space is None:
        return
    if not spaces_match(observation_space, action_space, env.observation_space, env.action_space):
        raise ValueError(
            f"The model's spaces ({observation_space}, {action_space}) do not match the env {name}'s "
            f"({env.observation_space}, {env.action_space}); evaluate it in the env its data came from"
        )


def evaluate_seeded(
    model: Any,
    env: str | gym.Env = "CartPole-v1",
    n_episodes: int = 10,
    seed: int = 0,
    max_episode_steps: int | None = None,
) -> np.ndarray:
    """Returns of ``n_episodes`` episodes, episode ``i`` reset with seed ``seed + i``.

    For an environment id the episodes run side by side, one environment each, and a model's ``predict`` gets the
    observations of all running episodes in one call (the result is the same as running them one after another; a
    10-episode CartPole evaluation then costs about one episode's worth of network calls). A given env instance runs
    the episodes one after another.

    :param model: a BCQQ model or policy, anything with SB3's ``predict(obs, deterministic=True)`` or a callable
        ``obs -> action`` (called on one observation at a time): see :func:`~sb3_bcqq.common.actions.action_function`
    :param env: environment or id
    :param n_episodes: number of episodes
    :param seed: seed of the first episode
    :param max_episode_steps: time limit of every episode: an id is made with it, a given env is truncated after that
        many steps as well as by its own limit (``None``: the registered limit, or the env's own)
    """
    if n_episodes < 1:
        raise ValueError(f"n_episodes must be >= 1, got {n_episodes}")
    if max_episode_steps is not None and (
        isinstance(max_episode_steps, bool) or int(max_episode_steps) != max_episode_steps or max_episode_steps < 1
    ):
        raise ValueError(f"max_episode_steps must be a positive integer or None, got {max_episode_steps!r}")
    act = action_function(model, batched=True)
    if isinstance(env, str):
        kwargs: dict[str, Any] = dict(max_episode_steps=int(max_episode_steps)) if max_episode_steps is not None else {}
        envs = [gym.make(env, **kwargs) for _ in range(n_episodes)]
        try:
            _check_fits(model, envs[0], env)
            return _run_side_by_side(envs, act, seed)
        finally:
            for e in envs:
                e.close()
    _check_fits(model, env, str(env))
    if max_episode_steps is not None:  # a wrapper of the given env for these episodes only
        env = gym.wrappers.TimeLimit(env, max_episode_steps=int(max_episode_steps))
    return np.array([_run_side_by_side([env], act, seed + i)[0] for i in range(n_episodes)])


def _run_side_by_side(envs: list[gym.Env], act, seed: int) -> np.ndarray:
    """One episode in each env (env ``i`` reset with ``seed + i``), actions for all running episodes in one call."""
    obs = [e.reset(seed=seed + i)[0] for i, e in enumerate(envs)]
    returns = np.zeros(len(envs))
    running = list(range(len(envs)))
    while running:
        actions = act(np.stack([obs[i] for i in running]))
        still = []
        for i, action in zip(running, actions, strict=True):
            obs[i], reward, terminated, truncated, _ = envs[i].step(int(action))
            returns[i] += float(reward)
            if not (terminated or truncated):
                still.append(i)
        running = still
    return returns


def run_until_failure(
    model: Any, env: str | gym.Env = "CartPole-v1", seed: int = 0, max_return: float = 100_000.0
) -> tuple[float, int, bool]:
    """The paper's globality test: one episode with the time limit lifted, until the episode terminates (the pole
    falls) or the return reaches ``max_return``. Returns ``(return, steps, terminated)``.

    :param model: a BCQQ model or policy, anything with ``predict``, or a callable ``obs -> action``
    :param env: environment id (made without its time limit) or an environment (used as it is: lift its limit
        yourself, e.g. ``gym.make(id, max_episode_steps=None).unwrapped``)
    :param seed: reset seed
    :param max_return: cap of the return
    """
    own = isinstance(env, str)
    # an id is made without its TimeLimit: a 500-step truncation would end the test early
    environment: gym.Env = gym.make(env).unwrapped if isinstance(env, str) else env
    act = action_function(model)
    total, steps, terminated = 0.0, 0, False
    try:
        _check_fits(model, environment, str(env))
        obs, _ = environment.reset(seed=seed)
        while total < max_return:
            obs, reward, terminated, truncated, _ = environment.step(act(obs))
            total += float(reward)
            steps += 1
            if terminated or truncated:
                break
    finally:
        if own:
            environment.close()
    return total, steps, bool(terminated)
