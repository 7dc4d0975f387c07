"""Replay-buffer helpers: validation, the dataset as tensors, and a documented ``.npz`` format.

``.npz`` format (one row per transition, ``N`` rows):

============== ============== =====================================================
key            dtype, shape   meaning
============== ============== =====================================================
``obs``        float32 (N, *) observation ``s``
``action``     int64 (N,)     action ``a``
``reward``     float32 (N,)   reward ``r``
``next_obs``   float32 (N, *) next observation ``s'``
``terminated`` bool (N,)      the episode ended in a terminal state (no bootstrap)
``truncated``  bool (N,)      the episode was cut by a time limit (bootstrap from ``s'``)
``n_actions``  int64 ()       size of the discrete action space
``obs_low``    float32 (*)    observation-space bounds
``obs_high``   float32 (*)
============== ============== =====================================================
"""

from __future__ import annotations

import pathlib

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer


def check_spaces(observation_space: spaces.Space, action_space: spaces.Space) -> None:
    """Raise ``ValueError`` unless the spaces are a ``Box`` of observations and ``Discrete`` actions."""
    if not isinstance(action_space, spaces.Discrete):
        raise ValueError(
            f"BCQQ needs a discrete action space (gymnasium.spaces.Discrete), got {action_space}. "
            "Discrete BCQ chooses among a finite set of actions; for continuous control use a continuous offline algorithm."
        )
    if not isinstance(observation_space, spaces.Box):
        raise ValueError(
            f"BCQQ needs a Box observation space, got {observation_space}; flatten or encode the observations first "
            "(e.g. gymnasium.wrappers.FlattenObservation)"
        )


def n_transitions(buffer: ReplayBuffer) -> int:
    """Number of stored transitions (all environments together)."""
    return (buffer.buffer_size if buffer.full else buffer.pos) * buffer.n_envs


def buffer_arrays(buffer: ReplayBuffer) -> dict[str, np.ndarray]:
    """The stored transitions as flat arrays ``obs, action, reward, next_obs, terminated, truncated``."""
    size = buffer.buffer_size if buffer.full else buffer.pos
    if buffer.optimize_memory_usage:
        raise ValueError("Buffers with optimize_memory_usage=True are not supported: they do not keep next_observations")
    flat = lambda a: a[:size].reshape(size * buffer.n_envs, *a.shape[2:])  # noqa: E731
    dones = flat(buffer.dones).astype(bool)
    timeouts = flat(buffer.timeouts).astype(bool) if buffer.handle_timeout_termination else np.zeros_like(dones)
    return dict(
        obs=flat(buffer.observations).astype(np.float32),
        action=flat(buffer.actions).reshape(-1).astype(np.int64),
        reward=flat(buffer.rewards).astype(np.float32),
        next_obs=flat(buffer.next_observations).astype(np.float32),
        terminated=dones & ~timeouts,
        truncated=timeouts,
    )


def validate_buffer(buffer: ReplayBuffer, observation_space: spaces.Space, action_space: spaces.Space) -> dict:
    """Check the data and return it as arrays (see :func:`buffer_arrays`); raise ``ValueError`` naming the problem."""
    if buffer is None or n_transitions(buffer) == 0:
        raise ValueError(
            "The replay buffer is empty: BCQQ learns from a fixed dataset. Pass replay_buffer= to BCQQ(...), call "
            "model.load_replay_buffer(path), or collect one with sb3_bcqq.data.collect_transitions(env, n)"
        )
    check_spaces(observation_space, action_space)
    if buffer.observation_space.shape != observation_space.shape or (
        isinstance(buffer.action_space, spaces.Discrete) and buffer.action_space.n != action_space.n
    ):
        raise ValueError(
            f"The buffer's spaces ({buffer.observation_space}, {buffer.action_space}) do not match the model's "
            f"({observation_space}, {action_space}); collect the data in the same environment"
        )
    data = buffer_arrays(buffer)
    for key in ("obs", "reward", "next_obs"):
        bad = ~np.isfinite(data[key])
        if bad.any():
            row = int(np.argwhere(bad.reshape(bad.shape[0], -1).any(axis=1))[0, 0])
            raise ValueError(
                f"The replay buffer holds NaN or inf in '{key}' (first at transition {row}); clean the data first"
            )
    actions = data["action"]
    if actions.min() < 0 or actions.max() >= action_space.n:
        raise ValueError(f"Buffer actions must lie in 0..{action_space.n - 1}, got range {actions.min()}..{actions.max()}")
    return data


def arrays_to_tensors(data: dict[str, np.ndarray], device: th.device | str = "cpu") -> dict[str, th.Tensor]:
    """The dataset as torch tensors for fast sampling (the buffer itself is left untouched): ``obs``, ``next_obs``,
    ``reward`` and ``terminated`` (float32) are column views of one ``packed`` tensor ``(N, 2 F + 2)``, so that a
    mini-batch is two index operations (``packed`` and ``action``, int64) instead of five."""
    obs = data["obs"].reshape(len(data["obs"]), -1)
    n_features = obs.shape[1]
    columns = [
        obs,
        data["next_obs"].reshape(len(obs), -1),
        data["reward"].reshape(-1, 1),
        data["terminated"].reshape(-1, 1),
    ]
    packed = th.as_tensor(np.concatenate([c.astype(np.float32) for c in columns], axis=1), device=device)
    shape = data["obs"].shape[1:]
    return dict(
        packed=packed,
        obs=packed[:, :n_features].unflatten(1, shape),
        next_obs=packed[:, n_features : 2 * n_features].unflatten(1, shape),
        reward=packed[:, 2 * n_features],
        terminated=packed[:, 2 * n_features + 1],
        action=th.as_tensor(data["action"].reshape(-1).astype(np.int64), device=device),
    )


def arrays_to_buffer(
    data: dict[str, np.ndarray], observation_space: spaces.Box, action_space: spaces.Discrete, device: str = "cpu"
) -> ReplayBuffer:
    """An SB3 ``ReplayBuffer`` (``handle_timeout_termination=True``) holding exactly the given transitions."""
    size = len(data["action"])
    if size == 0:
        raise ValueError("Cannot build a replay buffer from zero transitions")
    buffer = ReplayBuffer(size, observation_space, action_space, device=device, n_envs=1, handle_timeout_termination=True)
    buffer.observations[:, 0] = data["obs"].reshape(size, *observation_space.shape)
    buffer.next_observations[:, 0] = data["next_obs"].reshape(size, *observation_space.shape)
    buffer.actions[:, 0] = np.asarray(data["action"]).reshape(size, *buffer.actions.shape[2:])
    buffer.rewards[:, 0] = data["reward"]
    terminated = np.asarray(data["terminated"], dtype=bool)
    truncated = np.asarray(data["truncated"], dtype=bool)
    buffer.dones[:, 0] = terminated | truncated
    buffer.timeouts[:, 0] = truncated
    buffer.pos, buffer.full = 0, True
    return buffer


def save_npz(buffer: ReplayBuffer, path: str | pathlib.Path) -> pathlib.Path:
    """Write the buffer's transitions to a ``.npz`` file (format in the module docstring)."""
    path = pathlib.Path(path)
    if path.suffix != ".npz":
        path = path.with_suffix(path.suffix + ".npz")
    path.parent.mkdir(parents=True, exist_ok=True)
    data = buffer_arrays(buffer)
    obs_space = buffer.observation_space
    np.savez(
        path,
        **data,
        n_actions=np.int64(buffer.action_space.n),
        obs_low=np.asarray(obs_space.low, dtype=np.float32),
        obs_high=np.asarray(obs_space.high, dtype=np.float32),
    )
    return path


def load_npz(path: str | pathlib.Path, device: str = "cpu") -> ReplayBuffer:
    """Read a ``.npz`` dataset (format in the module docstring) into an SB3 ``ReplayBuffer``."""
    with np.load(path) as f:
        missing = {"obs", "action", "reward", "next_obs", "terminated", "truncated"} - set(f.files)
        if missing:
            raise ValueError(f"{path} is not a BCQQ dataset: missing arrays {sorted(missing)}")
        data = {k: f[k] for k in f.files}
    n_actions = int(data["n_actions"]) if "n_actions" in data else int(data["action"].max()) + 1
    shape = data["obs"].shape[1:]
    low = data.get("obs_low", np.full(shape, -np.inf, dtype=np.float32))
    high = data.get("obs_high", np.full(shape, np.inf, dtype=np.float32))
    obs_space = spaces.Box(low=low, high=high, shape=shape, dtype=np.float32)
    return arrays_to_buffer(data, obs_space, spaces.Discrete(n_actions), device=device)
