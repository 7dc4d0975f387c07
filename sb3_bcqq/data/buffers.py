"""SB3 replay buffers as BCQQ's datasets: validation, conversion to and from flat arrays, and the packed tensors that
training samples from.

A dataset is an SB3 ``ReplayBuffer`` (``handle_timeout_termination=True``: a time-limit truncation is stored as a
timeout and bootstrapped through). Its transitions as flat arrays (:func:`buffer_arrays`, :func:`arrays_to_buffer`):

============== ============== =====================================================
key            dtype, shape   meaning
============== ============== =====================================================
``obs``        float32 (N, *) observation ``s`` (as stored: the index of a ``Discrete`` state, ``(N, 1)``)
``action``     int64 (N,)     action ``a``
``reward``     float32 (N,)   reward ``r``
``next_obs``   float32 (N, *) next observation ``s'``
``terminated`` bool (N,)      the episode ended in a terminal state (no bootstrap)
``truncated``  bool (N,)      the episode was cut by a time limit (bootstrap from ``s'``)
============== ============== =====================================================
"""

from __future__ import annotations

import copy
import hashlib
import math
from typing import Any, NamedTuple, cast

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer

from sb3_bcqq.common.spaces import check_spaces, invalid_observation_rows, spaces_match


def env_id_of(buffer: object) -> str | None:
    """The gymnasium id that :mod:`sb3_bcqq.data` recorded on a buffer it made (``None`` if unknown)."""
    return getattr(buffer, "env_id", None)


def env_kwargs_of(buffer: object) -> dict:
    """The keyword arguments of the environment that :mod:`sb3_bcqq.data` recorded on a buffer it made (``{}``: the
    id's registered ones)."""
    return dict(getattr(buffer, "env_kwargs", None) or {})


def record_env_id(buffer: ReplayBuffer, env_id: str | None, env_kwargs: dict | None = None) -> ReplayBuffer:
    """Record the id of the environment the data comes from, and the keyword arguments it was made with beyond the
    id's registered ones, on the buffer (kept when SB3 pickles it)."""
    buffer.env_id = env_id  # type: ignore[attr-defined]
    buffer.env_kwargs = dict(env_kwargs or {})  # type: ignore[attr-defined]
    return buffer


ADAPTERS = (
    "sb3_bcqq.data.from_arrays(obs=..., action=..., reward=..., terminated=..., n_actions=...), "
    "sb3_bcqq.data.load_npz(path), sb3_bcqq.data.from_minari(dataset_or_id), sb3_bcqq.data.from_d3rlpy(dataset_or_path) "
    "or sb3_bcqq.data.collect_transitions(env, n)"
)


def check_replay_buffer(buffer: object) -> None:
    """Raise ``TypeError`` unless ``buffer`` is an SB3 ``ReplayBuffer``, naming the adapters that make one."""
    if buffer is not None and not isinstance(buffer, ReplayBuffer):
        raise TypeError(
            f"replay_buffer must be a stable_baselines3 ReplayBuffer, got {type(buffer).__module__}.{type(buffer).__name__}; "
            f"convert the data first with {ADAPTERS}"
        )


def _time_order(buffer: ReplayBuffer) -> np.ndarray:
    """The storage rows that hold transitions, oldest first (a full buffer has wrapped at ``pos``). A full
    memory-optimised buffer leaves out the row at ``pos``: its observation is the next observation of the row before
    it (SB3 samples it neither)."""
    if not buffer.full:
        return np.arange(buffer.pos)
    order = np.roll(np.arange(buffer.buffer_size), -buffer.pos)
    return order[1:] if buffer.optimize_memory_usage else order


def n_transitions(buffer: ReplayBuffer) -> int:
    """Number of stored transitions (all environments together)."""
    return len(_time_order(buffer)) * buffer.n_envs


def buffer_arrays(buffer: ReplayBuffer) -> dict[str, np.ndarray]:
    """The stored transitions as flat arrays ``obs, action, reward, next_obs, terminated, truncated`` (a copy).

    The rows come environment by environment, each environment's oldest first, so that every episode is a run of
    consecutive rows (a buffer that SB3 filled from a ``VecEnv`` stores its environments' steps side by side, and a
    full one has wrapped). A memory-optimised buffer (``optimize_memory_usage=True``) keeps each next observation as
    the following row's observation; at the end of an episode SB3 has stored the next episode's first observation
    there (not bootstrapped from: that transition is terminal, since such a buffer cannot tell time limits apart)."""
    if isinstance(buffer.observations, dict):
        raise ValueError(
            f"A {type(buffer).__name__} of dict observations holds no flat transitions; collect the data in the env "
            "wrapped in gymnasium.wrappers.FlattenObservation (one Box), as BCQQ trains on it"
        )
    rows = _time_order(buffer)
    size = len(rows)

    def flat(a: np.ndarray, at: np.ndarray = rows) -> np.ndarray:
        return np.swapaxes(a[at], 0, 1).reshape(size * buffer.n_envs, *a.shape[2:])

    if buffer.optimize_memory_usage:
        next_obs = flat(buffer.observations, (rows + 1) % buffer.buffer_size)
    else:
        next_obs = flat(buffer.next_observations)
    dones = flat(buffer.dones).astype(bool)
    timeouts = flat(buffer.timeouts).astype(bool) if buffer.handle_timeout_termination else np.zeros_like(dones)
    return dict(
        obs=flat(buffer.observations).astype(np.float32),
        action=flat(buffer.actions).reshape(-1).astype(np.int64),
        reward=flat(buffer.rewards).astype(np.float32),
        next_obs=next_obs.astype(np.float32),
        terminated=dones & ~timeouts,
        truncated=timeouts,
    )


def buffer_fingerprint(buffer: ReplayBuffer) -> str:
    """A SHA-256 of the stored transitions (:func:`buffer_arrays`: values, shapes and dtypes), to tell whether two
    buffers hold the same data, e.g. that a run is continued on the data it started on."""
    digest = hashlib.sha256()
    for name, array in sorted(buffer_arrays(buffer).items()):
        digest.update(f"{name}:{array.dtype.str}:{array.shape};".encode())
        digest.update(np.ascontiguousarray(array).tobytes())
    return digest.hexdigest()


def check_matching_spaces(
    buffer: ReplayBuffer, observation_space: spaces.Space, action_space: spaces.Space, owner: str = "model"
) -> None:
    """Raise ``ValueError`` unless the buffer's spaces fit the model's or the environment's
    (:func:`~sb3_bcqq.common.spaces.spaces_match`: a ``Box`` of the same shape or the same discrete space, and the
    same number of actions)."""
    if not spaces_match(buffer.observation_space, buffer.action_space, observation_space, action_space):
        raise ValueError(
            f"The replay buffer's spaces ({buffer.observation_space}, {buffer.action_space}) do not match the {owner}'s "
            f"({observation_space}, {action_space}); use data collected in the same environment"
        )


def validate_buffer(buffer: ReplayBuffer | None, observation_space: spaces.Space, action_space: spaces.Space) -> dict:
    """Check the data and return it as arrays (see :func:`buffer_arrays`); raise ``ValueError`` naming the problem."""
    if buffer is None or n_transitions(buffer) == 0:
        raise ValueError(
            "The replay buffer is empty: BCQQ learns from a fixed dataset. Pass replay_buffer= to BCQQ(...) or to "
            f"BCQQ.load(path, replay_buffer=...), or call model.load_replay_buffer(path); make one with {ADAPTERS}"
        )
    check_replay_buffer(buffer)
    check_spaces(observation_space, action_space)
    check_matching_spaces(buffer, observation_space, action_space)
    data = buffer_arrays(buffer)
    for key in ("obs", "reward", "next_obs"):
        bad = ~np.isfinite(data[key])
        if bad.any():
            row = int(np.argwhere(bad.reshape(bad.shape[0], -1).any(axis=1))[0, 0])
            raise ValueError(
                f"The replay buffer holds NaN or inf in '{key}' (first at transition {row}); clean the data first"
            )
    for key in ("obs", "next_obs"):
        rows = invalid_observation_rows(data[key], observation_space)
        if rows.size:
            raise ValueError(
                f"The replay buffer holds {data[key][rows[0]].tolist()} in '{key}' at transition {rows[0]}, which is no "
                f"state of the observation space {observation_space}; use data collected in that space"
            )
    actions, n_actions = data["action"], int(cast(spaces.Discrete, action_space).n)
    if actions.min() < 0 or actions.max() >= n_actions:
        raise ValueError(f"Buffer actions must lie in 0..{n_actions - 1}, got range {actions.min()}..{actions.max()}")
    return data


def episode_bounds(data: dict[str, np.ndarray]) -> list[tuple[int, int]]:
    """The rows ``[start, end)`` of each episode in transitions given as arrays (:func:`buffer_arrays`): a new
    episode starts after a terminal or truncated row and wherever a row's next observation is not the following row's
    observation."""
    n = len(data["action"])
    done = data["terminated"] | data["truncated"]
    chained = np.zeros(n, dtype=bool)
    if n > 1:
        chained[:-1] = ~done[:-1] & np.all((data["next_obs"][:-1] == data["obs"][1:]).reshape(n - 1, -1), axis=1)
    ends = np.flatnonzero(~chained) + 1
    return list(zip([0, *ends[:-1].tolist()], ends.tolist(), strict=True))


def arrays_to_buffer(
    data: dict[str, np.ndarray], observation_space: spaces.Space, action_space: spaces.Discrete, device: str = "cpu"
) -> ReplayBuffer:
    """An SB3 ``ReplayBuffer`` (``handle_timeout_termination=True``) holding exactly the given transitions (arrays
    already in the layout of the module docstring; :func:`~sb3_bcqq.data.adapters.from_arrays` checks and converts
    user arrays)."""
    size = len(data["action"])
    if size == 0:
        raise ValueError("Cannot build a replay buffer from zero transitions")
    buffer = ReplayBuffer(size, observation_space, action_space, device=device, n_envs=1, handle_timeout_termination=True)
    buffer.observations[:, 0] = data["obs"].reshape(size, *buffer.obs_shape)
    buffer.next_observations[:, 0] = data["next_obs"].reshape(size, *buffer.obs_shape)
    buffer.actions[:, 0] = np.asarray(data["action"]).reshape(size, *buffer.actions.shape[2:])
    buffer.rewards[:, 0] = np.asarray(data["reward"]).reshape(size)
    terminated = np.asarray(data["terminated"], dtype=bool).reshape(size)
    truncated = np.asarray(data["truncated"], dtype=bool).reshape(size)
    buffer.dones[:, 0] = terminated | truncated
    buffer.timeouts[:, 0] = truncated & ~terminated
    buffer.pos, buffer.full = 0, True
    return buffer


class TransitionBatch(NamedTuple):
    """A mini-batch of transitions as tensors (``B`` rows)."""

    observations: th.Tensor  # (B, *obs_shape) float32
    actions: th.Tensor  # (B,) int64
    rewards: th.Tensor  # (B,) float32
    next_observations: th.Tensor  # (B, *obs_shape) float32
    terminated: th.Tensor  # (B,) float32: 1 for a terminal transition (a truncation is 0: it bootstraps)


class PackedTransitions:
    """The dataset as torch tensors for fast sampling (the buffer itself is left untouched).

    ``obs``, ``next_obs``, ``reward`` and ``terminated`` (float32) are the columns of one ``packed`` tensor
    ``(N, 2 F + 2)`` (``F`` the flattened observation size), so that a mini-batch is two index operations
    (``packed`` and the int64 actions) instead of five.

    :param data: the transitions as arrays (:func:`buffer_arrays` or :func:`validate_buffer`)
    :param device: device of the tensors
    """

    def __init__(self, data: dict[str, np.ndarray], device: th.device | str = "cpu"):
        self.observation_shape = tuple(data["obs"].shape[1:])
        n = len(data["obs"])
        self.n_features = f = math.prod(self.observation_shape)
        columns = [
            data["obs"].reshape(n, f),
            data["next_obs"].reshape(n, f),
            np.asarray(data["reward"]).reshape(n, 1),
            np.asarray(data["terminated"]).reshape(n, 1),
        ]
        self.packed = th.as_tensor(np.concatenate([c.astype(np.float32) for c in columns], axis=1), device=device)
        self.actions = th.as_tensor(np.asarray(data["action"]).reshape(-1).astype(np.int64), device=device)

    def __len__(self) -> int:
        return int(self.actions.shape[0])

    @property
    def observations(self) -> th.Tensor:
        """All observations ``(N, *obs_shape)`` (a view of the packed tensor)."""
        return self.packed[:, : self.n_features].unflatten(1, self.observation_shape)

    @property
    def terminated(self) -> th.Tensor:
        """The terminal flags ``(N,)`` as float32 (a view)."""
        return self.packed[:, 2 * self.n_features + 1]

    def sample(self, batch_size: int, rng: np.random.Generator) -> TransitionBatch:
        """A mini-batch drawn uniformly with replacement (the row indices from ``rng``)."""
        return self.rows(th.from_numpy(rng.integers(0, len(self), size=batch_size)))

    def rows(self, index: th.Tensor) -> TransitionBatch:
        """The mini-batch of the given row indices (int64)."""
        index = index.to(self.packed.device)
        f, shape = self.n_features, self.observation_shape
        obs, next_obs, reward, terminated = self.packed.index_select(0, index).split([f, f, 1, 1], dim=1)
        if len(shape) > 1:
            obs, next_obs = obs.unflatten(1, shape), next_obs.unflatten(1, shape)
        actions = self.actions.index_select(0, index)
        return TransitionBatch(obs, actions, reward.squeeze(1), next_obs, terminated.squeeze(1))


class RowSampler:
    """Row indices of uniform mini-batches (with replacement) drawn from ``rng`` ``chunk`` batches at a time.

    numpy draws bounded integers one after another from the bit generator, so a chunk holds exactly the indices that
    drawing its batches one by one gives, and :meth:`sync` leaves ``rng`` exactly where that would have left it after
    the batches handed out so far (the rest of the chunk is dropped; the next batch is drawn again, the same). Where
    numpy does not behave so (checked at construction on a copy of ``rng``), every batch is drawn on its own. One
    call into numpy per chunk instead of per batch: the first numpy call of a training step costs several times its
    work.

    :param rng: the generator, advanced in place
    :param n_rows: the number of rows to draw from
    :param batch_size: rows per batch
    :param chunk: batches per draw
    """

    def __init__(self, rng: np.random.Generator, n_rows: int, batch_size: int, chunk: int = 64):
        self.rng, self.n_rows, self.batch_size = rng, n_rows, batch_size
        self.chunk = chunk if chunk > 1 and _chunks_match_single_draws(rng, n_rows, batch_size) else 1
        self._start: Any = None  # the generator's state before the current chunk
        self._rows: th.Tensor | None = None
        self._used = 0  # batches of the current chunk handed out

    def next(self) -> th.Tensor:
        """The next batch's row indices ``(batch_size,)`` (int64)."""
        if self._rows is None or self._used == self.chunk:
            self._start = self.rng.bit_generator.state if self.chunk > 1 else None
            self._rows = th.from_numpy(self.rng.integers(0, self.n_rows, size=self.chunk * self.batch_size))
            self._used = 0
        out = self._rows.narrow(0, self._used * self.batch_size, self.batch_size)
        self._used += 1
        return out

    def sync(self) -> None:
        """Leave the generator where drawing the batches handed out so far one by one would have left it."""
        if self._rows is not None and self._used < self.chunk:
            assert self._start is not None
            self.rng.bit_generator.state = self._start
            if self._used:
                self.rng.integers(0, self.n_rows, size=self._used * self.batch_size)
        self._rows, self._start, self._used = None, None, 0


def _chunks_match_single_draws(rng: np.random.Generator, n_rows: int, batch_size: int) -> bool:
    """Whether one draw of two batches equals two draws of one batch each, from the same state (on copies)."""
    one, two = copy.deepcopy(rng), copy.deepcopy(rng)
    together = one.integers(0, n_rows, size=2 * batch_size)
    apart = np.concatenate([two.integers(0, n_rows, size=batch_size) for _ in range(2)])
    return bool(np.array_equal(together, apart)) and one.bit_generator.state == two.bit_generator.state
