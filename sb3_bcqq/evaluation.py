"""Seeded evaluation of a policy: the paper's "10 validation environments"."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np


def evaluate_seeded(
    model: Any,
    env: str | gym.Env = "CartPole-v1",
    n_episodes: int = 10,
    seed: int = 0,
    max_episode_steps: int | None = None,
) -> np.ndarray:
    """Returns of ``n_episodes`` episodes, episode ``i`` reset with seed ``seed + i``.

    :param model: anything with SB3's ``predict(obs, deterministic=True)`` (a BCQQ model, a policy) or a callable
        ``obs -> action``
    :param env: environment or id (an id is made with ``max_episode_steps`` if given)
    :param n_episodes: number of episodes
    :param seed: seed of the first episode
    :param max_episode_steps: time limit for an env made from an id (``None``: the registered one)
    """
    own = isinstance(env, str)
    if own:
        env = gym.make(env, max_episode_steps=max_episode_steps) if max_episode_steps else gym.make(env)
    act = (lambda o: model.predict(o, deterministic=True)[0]) if hasattr(model, "predict") else model
    returns = np.zeros(n_episodes)
    try:
        for i in range(n_episodes):
            obs, _ = env.reset(seed=seed + i)
            done = False
            while not done:
                obs, reward, terminated, truncated, _ = env.step(int(np.asarray(act(obs)).reshape(-1)[0]))
                returns[i] += float(reward)
                done = terminated or truncated
    finally:
        if own:
            env.close()
    return returns
