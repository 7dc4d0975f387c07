"""The spaces BCQQ supports: ``Discrete`` actions; ``Box`` observations, and ``Discrete``, ``MultiDiscrete`` and
``MultiBinary`` ones, which the networks see as SB3 does (one-hot for the discrete kinds, ``0/1`` floats for binary).

A dataset stores an observation as SB3's buffers do (:func:`stored_shape`): a ``Box`` in its own shape, a
``Discrete`` state as its index ``(1,)``, a ``MultiDiscrete`` one as its ``k`` indices ``(k,)``."""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces
from stable_baselines3.common.preprocessing import get_flattened_obs_dim, get_obs_shape

OBSERVATION_SPACES = (spaces.Box, spaces.Discrete, spaces.MultiDiscrete, spaces.MultiBinary)


def check_spaces(observation_space: spaces.Space, action_space: spaces.Space) -> None:
    """Raise ``ValueError`` unless the actions are ``Discrete`` and the observations one of
    :data:`OBSERVATION_SPACES` (discrete kinds counted from 0, actions too; a one-dimensional ``MultiDiscrete``)."""
    if not isinstance(action_space, spaces.Discrete):
        raise ValueError(
            f"BCQQ needs a discrete action space (gymnasium.spaces.Discrete), got {action_space}. "
            "Discrete BCQ chooses among a finite set of actions; for continuous control use a continuous offline algorithm."
        )
    check_actions_from_zero(action_space)
    if not isinstance(observation_space, OBSERVATION_SPACES):
        raise ValueError(
            f"BCQQ needs a Box, Discrete, MultiDiscrete or MultiBinary observation space, got {observation_space}; "
            "flatten the observations first (gymnasium.wrappers.FlattenObservation: Dict and Tuple spaces become one "
            "Box, their Discrete parts one-hot). On the command line, register the wrapped env in a module of yours, "
            "gymnasium.register(id='MyEnv-v0', entry_point=..., additional_wrappers=(FlattenObservation.wrapper_spec(),)), "
            "and pass --env my_module:MyEnv-v0"
        )
    if isinstance(observation_space, spaces.MultiDiscrete) and np.asarray(observation_space.nvec).ndim != 1:
        raise ValueError(
            f"BCQQ needs a one-dimensional MultiDiscrete observation space, got nvec of shape "
            f"{np.asarray(observation_space.nvec).shape}; flatten it first (gymnasium.wrappers.FlattenObservation)"
        )
    if isinstance(observation_space, (spaces.Discrete, spaces.MultiDiscrete)) and np.any(
        np.asarray(observation_space.start) != 0
    ):
        raise ValueError(
            f"BCQQ one-hot encodes discrete observations counted from 0, got {observation_space} (start="
            f"{observation_space.start}); shift them to start at 0 (gymnasium.wrappers.TransformObservation with the "
            "space counted from 0) or flatten them (gymnasium.wrappers.FlattenObservation)"
        )


def check_actions_from_zero(action_space: spaces.Discrete) -> None:
    """Raise ``ValueError`` for a ``Discrete`` action space with a ``start``: the networks' outputs, the stored actions
    and ``predict`` count actions from 0, as SB3's DQN does."""
    if int(action_space.start) != 0:
        n, start = int(action_space.n), int(action_space.start)
        raise ValueError(
            f"BCQQ counts actions from 0 (as SB3 does), got {action_space}; wrap the env so that its actions start at "
            f"0: gymnasium.wrappers.TransformAction(env, lambda a: a + {start}, gymnasium.spaces.Discrete({n})) (stored "
            f"data: subtract {start} from its actions)"
        )


def n_features(observation_space: spaces.Space) -> int:
    """The number of features the networks see: a ``Box``'s flattened size, ``n`` for ``Discrete(n)`` (one-hot),
    ``sum(nvec)`` for ``MultiDiscrete``, the number of bits for ``MultiBinary``."""
    return int(get_flattened_obs_dim(observation_space))


def stored_shape(observation_space: spaces.Space) -> tuple[int, ...]:
    """The shape of one stored observation (SB3's buffers): a ``Box``'s shape, ``(1,)`` for ``Discrete``, ``(k,)``
    for a ``MultiDiscrete`` of ``k`` parts, a ``MultiBinary``'s shape."""
    return tuple(get_obs_shape(observation_space))  # type: ignore[arg-type]


def observations_match(a: spaces.Space, b: spaces.Space) -> bool:
    """Whether data of one observation space fits a model of the other: two ``Box`` spaces of one shape (their bounds
    may differ), or equal spaces of the other kinds (the same number of states)."""
    if isinstance(a, spaces.Box) or isinstance(b, spaces.Box):
        return isinstance(a, spaces.Box) and isinstance(b, spaces.Box) and a.shape == b.shape
    return type(a) is type(b) and a == b


def spaces_match(
    observation_space: spaces.Space, action_space: spaces.Space, other_observations: spaces.Space, other_actions: spaces.Space
) -> bool:
    """Whether two pairs of spaces (data, model, env) fit each other: :func:`observations_match` and two ``Discrete``
    action spaces of the same size (the one space match of a dataset, a model and an environment)."""
    return (
        observations_match(observation_space, other_observations)
        and isinstance(action_space, spaces.Discrete)
        and isinstance(other_actions, spaces.Discrete)
        and int(action_space.n) == int(other_actions.n)
    )


def check_one_env(env: Any, name: str, instead: str) -> None:
    """Raise ``TypeError`` unless ``env`` is an env id or one gymnasium env: a VecEnv resets its envs itself, with
    seeds of its own, so its episodes cannot be seeded or run back to back one by one. ``instead``: what to pass."""
    import gymnasium as gym

    if not isinstance(env, (str, gym.Env)):
        raise TypeError(
            f"{name} must be one gymnasium env or its id (its episodes are reset with seeds one after another), got "
            f"{type(env).__name__}; {instead}"
        )


def env_spaces(env_id: str, env_kwargs: dict[str, Any] | None = None) -> tuple[spaces.Space, spaces.Space]:
    """The observation and action spaces of a gymnasium id made with ``env_kwargs`` (the env is made for them and
    closed)."""
    from sb3_bcqq.common.envs import make_env

    env = make_env(env_id, env_kwargs)
    try:
        return env.observation_space, env.action_space
    finally:
        env.close()


def invalid_observation_rows(observations: np.ndarray, observation_space: spaces.Space) -> np.ndarray:
    """The rows of stored observations ``(N, *stored_shape)`` that are no state of a ``Discrete``, ``MultiDiscrete``
    or ``MultiBinary`` space (not an integer in range, or not 0/1); a ``Box`` has none (its bounds are not
    enforced, as SB3 does not)."""
    values = np.asarray(observations, dtype=np.float64).reshape(len(observations), -1)
    if isinstance(observation_space, spaces.Discrete):
        high = np.full(values.shape[1], int(observation_space.n))
    elif isinstance(observation_space, spaces.MultiDiscrete):
        high = np.asarray(observation_space.nvec, dtype=np.int64).reshape(-1)
    elif isinstance(observation_space, spaces.MultiBinary):
        high = np.full(values.shape[1], 2)
    else:
        return np.zeros(0, dtype=np.int64)
    with np.errstate(invalid="ignore"):
        bad = ~((values == np.round(values)) & (values >= 0) & (values < high))
    return np.flatnonzero(bad.any(axis=1))
