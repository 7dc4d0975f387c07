"""Collect exactly N transitions from a gymnasium environment with a behaviour policy."""

from __future__ import annotations

import os
import pathlib
import pickle
from collections.abc import Callable
from typing import Any, cast

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.vec_env import VecNormalize

from sb3_bcqq.common.actions import action_function, check_action
from sb3_bcqq.common.envs import env_kwargs_for, made_with, make_env
from sb3_bcqq.common.seeds import is_count, is_number, is_seed
from sb3_bcqq.common.spaces import check_one_env, check_spaces, stored_shape
from sb3_bcqq.data.buffers import arrays_to_buffer, record_env_id


def collect_transitions(
    env: gym.Env | str,
    n: int,
    policy: Any = "random",
    epsilon: float = 0.0,
    seed: int | None = None,
    device: str = "cpu",
    vec_normalize: VecNormalize | str | os.PathLike | None = None,
    env_kwargs: dict[str, Any] | None = None,
) -> ReplayBuffer:
    """Run a behaviour policy and store exactly ``n`` transitions in an SB3 ``ReplayBuffer``.

    Episodes run back to back (the first ``n`` transitions: a partial last episode is kept as it is). A time-limit
    truncation is stored as a timeout (``handle_timeout_termination=True``), so training bootstraps through it.

    :param env: a gymnasium environment or its id
    :param n: number of transitions
    :param policy: ``"random"`` (uniform), a callable ``obs -> action`` or an SB3 model (its deterministic action)
    :param epsilon: probability of replacing the policy's action by a uniformly random one
    :param seed: fixes the dataset (environment resets, random actions, epsilon draws)
    :param device: device of the returned buffer
    :param vec_normalize: the observation statistics a policy was trained with (an SB3 ``VecNormalize`` or the file
        ``VecNormalize.save`` wrote, rl-zoo's ``<log folder>/<env id>/vecnormalize.pkl``): the policy sees the
        normalised observations, the data keeps the env's own
    :param env_kwargs: the keyword arguments an id is made with (:func:`~sb3_bcqq.common.envs.make_env`); the buffer
        records them (``env_kwargs``) with the id, as it records those of a given env
    """
    if not is_count(n):
        raise ValueError(f"n must be an integer >= 1 (transitions), got {n!r}")
    if not is_number(epsilon) or not 0.0 <= epsilon <= 1.0:
        raise ValueError(f"epsilon must lie in [0, 1], got {epsilon!r}")
    check_one_env(env, "env", "pass the env id")
    if seed is not None and not is_seed(seed):
        raise ValueError(f"seed must be a non-negative integer (or None), got {seed!r}")
    own_env = isinstance(env, str)
    kwargs = env_kwargs_for(env, env_kwargs)
    environment: gym.Env = make_env(env, kwargs) if isinstance(env, str) else env
    try:
        check_spaces(environment.observation_space, environment.action_space)
        act = _behaviour(policy, vec_normalize, environment.observation_space)
        data = _transitions(environment, act, n, epsilon, np.random.default_rng(seed), seeded=seed is not None)
        action_space = cast(spaces.Discrete, environment.action_space)
        buffer = arrays_to_buffer(data, environment.observation_space, action_space, device=device)
        # an id as given (a module:Id names the module that registers it, for a later process)
        env_id = env if isinstance(env, str) else getattr(environment.spec, "id", None)
        return record_env_id(buffer, env_id, made_with(environment))
    finally:
        if own_env:
            environment.close()


def _behaviour(
    policy: Any, vec_normalize: VecNormalize | str | os.PathLike | None, observation_space: spaces.Space
) -> Callable[[np.ndarray], int] | None:
    """The behaviour policy's ``obs -> action`` (:func:`normalised_actor`), or ``None`` for the uniform one."""
    if policy is None or (isinstance(policy, str) and policy == "random"):
        if vec_normalize is not None:
            raise ValueError("vec_normalize normalises what a policy sees; a random policy sees nothing: leave it out")
        return None
    if callable(policy) or hasattr(policy, "predict"):
        return normalised_actor(policy, vec_normalize, observation_space)
    raise ValueError(f"policy must be 'random', a callable obs -> action or an SB3 model, got {policy!r}")


def _transitions(
    environment: gym.Env,
    act: Callable[[np.ndarray], int] | None,
    n: int,
    epsilon: float,
    rng: np.random.Generator,
    seeded: bool,
) -> dict[str, np.ndarray]:
    """The first ``n`` transitions of episodes run back to back, as arrays: ``act``'s action (uniform where it is
    ``None``), replaced by a uniform one with probability ``epsilon``; the first reset is seeded from ``rng`` when
    ``seeded``, the later ones continue the env's own generator."""
    action_space = cast(spaces.Discrete, environment.action_space)
    n_actions = int(action_space.n)
    obs_shape = stored_shape(environment.observation_space)
    data: dict[str, np.ndarray] = dict(
        obs=np.empty((n, *obs_shape), dtype=np.float32),
        next_obs=np.empty((n, *obs_shape), dtype=np.float32),
        action=np.empty(n, dtype=np.int64),
        reward=np.empty(n, dtype=np.float32),
        terminated=np.zeros(n, dtype=bool),
        truncated=np.zeros(n, dtype=bool),
    )
    obs, _ = environment.reset(seed=int(rng.integers(2**31)) if seeded else None)
    for i in range(n):
        if act is None or rng.random() < epsilon:
            action = int(rng.integers(n_actions))
        else:
            action = check_action(act(obs), action_space)
        next_obs, reward, terminated, truncated, _ = environment.step(action)
        data["obs"][i], data["next_obs"][i], data["action"][i], data["reward"][i] = obs, next_obs, action, reward
        data["terminated"][i], data["truncated"][i] = terminated, truncated and not terminated
        obs = next_obs
        if terminated or truncated:
            obs, _ = environment.reset()
    return data


def normalised_actor(
    actor: Any, vec_normalize: VecNormalize | str | os.PathLike | None, observation_space: spaces.Space
) -> Callable[[np.ndarray], int]:
    """``obs -> action`` of ``actor`` (what :func:`~sb3_bcqq.common.actions.action_function` takes) that sees each
    observation normalised with the given statistics (:func:`observation_normalizer`; ``None``: as it is)."""
    act = action_function(actor)
    normalize = observation_normalizer(vec_normalize, observation_space)
    return act if normalize is None else (lambda obs: act(normalize(obs)))


def observation_normalizer(
    vec_normalize: VecNormalize | str | os.PathLike | None, observation_space: spaces.Space
) -> Callable[[np.ndarray], np.ndarray] | None:
    """``VecNormalize.normalize_obs`` of the given statistics (an object or the file ``VecNormalize.save`` wrote),
    checked against the env's observation space; ``None`` for none (or statistics that leave observations as they
    are)."""
    if vec_normalize is None:
        return None
    if not isinstance(vec_normalize, VecNormalize):
        if not isinstance(vec_normalize, (str, os.PathLike)):
            raise TypeError(f"vec_normalize must be an SB3 VecNormalize or its file, got {type(vec_normalize).__name__}")
        path = pathlib.Path(vec_normalize)
        if not path.is_file():
            raise ValueError(f"vec_normalize: no file {path}")
        with open(path, "rb") as fh:
            try:
                loaded = pickle.load(fh)
            except Exception as error:
                raise ValueError(f"{path} is not a pickled VecNormalize (VecNormalize.save's file): {error}") from error
        if not isinstance(loaded, VecNormalize):
            raise ValueError(f"{path} holds a {type(loaded).__name__}, not an SB3 VecNormalize (VecNormalize.save's file)")
        vec_normalize = loaded
    if not vec_normalize.norm_obs:
        return None
    rms = vec_normalize.obs_rms
    shape = rms.mean.shape if hasattr(rms, "mean") else f"of the keys {sorted(rms)}"  # a dict space's, per key
    if not isinstance(observation_space, spaces.Box) or shape != observation_space.shape:
        raise ValueError(
            f"The VecNormalize statistics are of observations of shape {shape}, the env's are {observation_space}; "
            "use the statistics saved with the policy, in its env"
        )
    return cast(Callable[[np.ndarray], np.ndarray], vec_normalize.normalize_obs)  # a Box's statistics: arrays
