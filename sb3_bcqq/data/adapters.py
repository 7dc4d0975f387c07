"""Datasets in and out: arrays, ``.npz`` files, Minari datasets and d3rlpy datasets to SB3 ``ReplayBuffer`` objects, and
our data to a local Minari dataset.

Every adapter returns a ``ReplayBuffer`` with ``handle_timeout_termination=True`` (time-limit truncations bootstrap)
that BCQQ takes as ``replay_buffer=``. The number of actions is never guessed from the data (a dataset that never used
the last action would give a model with too few): it comes from the dataset's own action space or from
``n_actions=`` / ``action_space=``.

``.npz`` format (one row per transition, ``N`` rows): the arrays of :mod:`sb3_bcqq.data.buffers` (``obs``,
``action``, ``reward``, ``next_obs``, ``terminated``, ``truncated``) plus ``n_actions`` (int64 scalar) and optionally
``obs_low``, ``obs_high`` (the bounds of a ``Box`` observation space), ``obs_space`` (a string: ``Discrete``,
``MultiDiscrete`` or ``MultiBinary`` for data of such a space, absent for a ``Box``) with ``obs_nvec`` (int64: ``n``
of a ``Discrete``, ``nvec`` of a ``MultiDiscrete``, the shape of a ``MultiBinary``), ``env_id`` (a string) and
``env_kwargs`` (a JSON string: the keyword arguments the env was made with beyond the id's registered ones).
"""

from __future__ import annotations

import json
import pathlib
import re
import warnings
import zipfile
from typing import Any, cast

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer

from sb3_bcqq.common.envs import check_env_kwargs, made_with, make_env
from sb3_bcqq.common.imports import require
from sb3_bcqq.common.seeds import is_count
from sb3_bcqq.common.spaces import check_spaces, env_spaces, invalid_observation_rows, spaces_match, stored_shape
from sb3_bcqq.data.buffers import (
    arrays_to_buffer,
    buffer_arrays,
    env_id_of,
    env_kwargs_of,
    episode_bounds,
    n_transitions,
    record_env_id,
)

_MINARI_EXTRA = "pip install 'sb3-bcqq[data]' (or: pip install 'minari[hdf5,create]')"
_H5_EXTRA = "pip install 'sb3-bcqq[data]' (or: pip install h5py)"


def _column(name: str, values: Any, n: int | None, dtype: Any) -> np.ndarray:
    """``(N,)`` from an ``(N,)`` or ``(N, 1)`` array (SB3's own column layout)."""
    array = np.asarray(values)
    if array.ndim == 2 and array.shape[1] == 1:
        array = array[:, 0]
    if array.ndim != 1:
        raise ValueError(f"{name} must have shape (N,) or (N, 1), got {array.shape}")
    if n is not None and array.shape[0] != n:
        raise ValueError(f"{name} has {array.shape[0]} rows, obs has {n}: give one row per transition")
    if dtype is bool and array.dtype != bool:
        flags = np.isin(array, (0, 1))  # a flag given as a number: 0 or 1 only, never cast (0.3 would read as True)
        if not flags.all():
            row = int(np.flatnonzero(~flags)[0])
            raise ValueError(f"{name} must hold booleans or 0 / 1, got {array[row].item()!r} in row {row}")
    return array.astype(dtype)


def _action_space(n_actions: int | None, action_space: spaces.Space | None) -> spaces.Discrete:
    if action_space is not None:
        if n_actions is not None and (not isinstance(action_space, spaces.Discrete) or int(action_space.n) != n_actions):
            raise ValueError(f"n_actions={n_actions} and action_space={action_space} disagree; give one of them")
        if not isinstance(action_space, spaces.Discrete):
            check_spaces(spaces.Box(-1, 1), action_space)  # raises the discrete-actions error
        return action_space  # type: ignore[return-value]
    if n_actions is None:
        raise ValueError(
            "The number of actions is unknown: pass n_actions= (or action_space=gymnasium.spaces.Discrete(n)). It is not "
            "taken from the data, where an action that never occurs would give a model with too few actions"
        )
    if not is_count(n_actions):
        raise ValueError(f"n_actions must be an integer >= 1, got {n_actions!r}")
    return spaces.Discrete(int(n_actions))


def from_arrays(
    obs: Any,
    action: Any,
    reward: Any,
    next_obs: Any = None,
    terminated: Any = None,
    truncated: Any = None,
    n_actions: int | None = None,
    action_space: spaces.Space | None = None,
    observation_space: spaces.Space | None = None,
    device: str = "cpu",
) -> ReplayBuffer:
    """Transitions given as arrays -> SB3 ``ReplayBuffer``.

    Columns may be ``(N,)`` or ``(N, 1)`` (SB3's layout). Without ``next_obs`` the rows are taken as consecutive steps
    of episodes: the next observation of row ``i`` is ``obs[i + 1]`` unless row ``i`` ends an episode. A terminal
    row needs no next observation (it is not bootstrapped); a row whose next observation is unknown (a truncated row,
    or the last row when it ends no episode) is left out, with a warning that says how many.

    :param obs: observations ``(N, *obs_shape)``
    :param action: integer actions ``(N,)`` or ``(N, 1)``
    :param reward: rewards ``(N,)`` or ``(N, 1)``
    :param next_obs: next observations ``(N, *obs_shape)``, or ``None`` to derive them from the episode order
    :param terminated: episode ended in a terminal state ``(N,)`` (default: never; needed without ``next_obs``)
    :param truncated: episode cut by a time limit ``(N,)`` (default: never)
    :param n_actions: number of discrete actions (or give ``action_space``); required
    :param action_space: a ``gymnasium.spaces.Discrete`` action space
    :param observation_space: a ``Box`` (default: unbounded, float32, the observations' shape), or the ``Discrete``,
        ``MultiDiscrete`` or ``MultiBinary`` space of integer observations (state indices ``(N,)``, ``(N, k)``
        indices, bits); it is never guessed from the data
    :param device: device of the buffer
    """
    observations = np.asarray(obs, dtype=np.float32)
    if observations.ndim < 2:
        observations = observations.reshape(-1, 1)
    n = observations.shape[0]
    if n == 0:
        raise ValueError("obs is empty: a dataset needs at least one transition")
    actions = _column("action", action, n, np.float64)
    if not np.all(np.isfinite(actions)) or not np.all(actions == np.round(actions)):
        raise ValueError("action must hold integer action indices (discrete actions)")
    actions = actions.astype(np.int64)
    rewards = _column("reward", reward, n, np.float32)
    terminal = np.zeros(n, dtype=bool) if terminated is None else _column("terminated", terminated, n, bool)
    cut = np.zeros(n, dtype=bool) if truncated is None else _column("truncated", truncated, n, bool)
    cut &= ~terminal
    space = _action_space(n_actions, action_space)
    if actions.min() < 0 or actions.max() >= space.n:
        raise ValueError(f"actions must lie in 0..{space.n - 1} for {space.n} actions, got {actions.min()}..{actions.max()}")
    if next_obs is None:
        if terminated is None and truncated is None:
            raise ValueError(
                "Without next_obs the episodes' ends must be known: pass terminated= (and truncated=), or next_obs="
            )
        next_observations, keep = _next_in_episode_order(observations, terminal, cut)
        observations, next_observations = observations[keep], next_observations[keep]
        actions, rewards, terminal, cut = actions[keep], rewards[keep], terminal[keep], cut[keep]
    else:
        next_observations = np.asarray(next_obs, dtype=np.float32)
        if next_observations.ndim < 2:
            next_observations = next_observations.reshape(-1, 1)
        if next_observations.shape != observations.shape:
            raise ValueError(
                f"next_obs must have the shape of obs {observations.shape} (one next observation per row), got "
                f"{next_observations.shape}"
            )
    observation_space = _checked_observation_space(observation_space, observations, next_observations, space)
    data = dict(
        obs=observations, action=actions, reward=rewards, next_obs=next_observations, terminated=terminal, truncated=cut
    )
    return arrays_to_buffer(data, observation_space, space, device=device)


def _checked_observation_space(
    observation_space: spaces.Space | None,
    observations: np.ndarray,
    next_observations: np.ndarray,
    action_space: spaces.Discrete,
) -> spaces.Space:
    """The observation space of :func:`from_arrays` (as given, or an unbounded ``Box`` of the observations' shape),
    checked against the action space, the observations' shape and every observation and next observation."""
    if observation_space is None:
        shape = observations.shape[1:]
        observation_space = spaces.Box(-np.inf, np.inf, shape=shape, dtype=np.float32)
    check_spaces(observation_space, action_space)
    shape = stored_shape(observation_space)
    if shape != observations.shape[1:]:
        raise ValueError(
            f"observation_space {observation_space} stores observations of shape {shape}, the observations have "
            f"{observations.shape[1:]}"
        )
    for key, values in (("obs", observations), ("next_obs", next_observations)):
        rows = invalid_observation_rows(values, observation_space)
        if rows.size:
            raise ValueError(
                f"{key}[{rows[0]}] = {values[rows[0]].tolist()} is no state of the observation space {observation_space}; "
                "give integer states in its range"
            )
    return observation_space


def _from_episode_rows(parts: list[dict[str, np.ndarray]], **options: Any) -> ReplayBuffer:
    """:func:`from_arrays` of episodes' transitions given one dict of columns (``obs``, ``action``, ``reward``,
    ``next_obs``, ``terminated``, ``truncated``) per episode; ``options``: its spaces and device."""
    data = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    return from_arrays(
        data["obs"],
        data["action"],
        data["reward"],
        next_obs=data["next_obs"],
        terminated=data["terminated"],
        truncated=data["truncated"],
        **options,
    )


def _next_in_episode_order(observations: np.ndarray, terminal: np.ndarray, cut: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The next observations of rows that are consecutive steps of episodes (row ``i + 1``'s observation, unless row
    ``i`` ends one) and the indices of the rows whose next observation is known: terminal rows (not bootstrapped) and
    rows that neither are truncated nor are the last; the others are counted in a warning."""
    n = observations.shape[0]
    next_observations = np.empty_like(observations)
    next_observations[:-1] = observations[1:]
    next_observations[-1] = observations[-1]
    next_observations[terminal] = observations[terminal]  # not used: a terminal row is not bootstrapped
    known = terminal | ~(cut | (np.arange(n) == n - 1))
    if not known.all():
        warnings.warn(
            f"{int((~known).sum())} of {n} rows have no known next observation (truncated, or the last row) and are "
            "left out; pass next_obs= to keep them",
            stacklevel=3,
        )
    keep = np.flatnonzero(known)
    if keep.size == 0:
        raise ValueError("No row has a known next observation; pass next_obs=")
    return next_observations, keep


def npz_path(path: str | pathlib.Path) -> pathlib.Path:
    """The file :func:`save_npz` writes for ``path``: ``path`` itself when it ends in ``.npz``, else ``path.npz``."""
    path = pathlib.Path(path)
    return path if path.suffix == ".npz" else path.with_suffix(path.suffix + ".npz")


def save_npz(
    buffer: ReplayBuffer, path: str | pathlib.Path, env_id: str | None = None, env_kwargs: dict | None = None
) -> pathlib.Path:
    """Write the buffer's transitions to a ``.npz`` file (format in the module docstring); returns the path written
    (``.npz`` is appended when missing). ``env_id`` and ``env_kwargs`` (default: the buffer's, which the collectors
    and adapters record) are recorded."""
    kwargs = check_env_kwargs(env_kwargs if env_kwargs is not None else env_kwargs_of(buffer))
    path = npz_path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    obs_space = buffer.observation_space
    arrays: dict[str, Any] = dict(buffer_arrays(buffer))
    arrays["n_actions"] = np.int64(cast(spaces.Discrete, buffer.action_space).n)
    if isinstance(obs_space, spaces.Box):
        arrays.update(
            obs_low=np.asarray(obs_space.low, dtype=np.float32), obs_high=np.asarray(obs_space.high, dtype=np.float32)
        )
    else:
        arrays.update(obs_space=np.array(type(obs_space).__name__), obs_nvec=_space_sizes(obs_space))
    env_id = env_id if env_id is not None else env_id_of(buffer)
    if env_id is not None:
        arrays["env_id"] = np.array(env_id)
    if kwargs:
        arrays["env_kwargs"] = np.array(json.dumps(kwargs, sort_keys=True))
    np.savez(path, **arrays)
    return path


def npz_env_id(path: str | pathlib.Path) -> str | None:
    """The environment id recorded in a ``.npz`` dataset, if any."""
    with np.load(path) as f:
        return str(f["env_id"]) if "env_id" in f.files else None


def load_npz(
    path: str | pathlib.Path, n_actions: int | None = None, action_space: spaces.Space | None = None, device: str = "cpu"
) -> ReplayBuffer:
    """Read a ``.npz`` dataset (format in the module docstring) into an SB3 ``ReplayBuffer``. A file without
    ``n_actions`` needs ``n_actions=`` or ``action_space=``; without ``next_obs`` the episode order is used
    (:func:`from_arrays`)."""
    if pathlib.Path(path).is_file() and not zipfile.is_zipfile(path):  # np.load would try it as a pickle
        raise ValueError(f"{path} is not an .npz file (a zip archive of arrays, as save_npz and numpy.savez write)")
    with np.load(path) as f:
        missing = {"obs", "action", "reward"} - set(f.files)
        if missing:
            raise ValueError(f"{path} is not a BCQQ dataset: missing arrays {sorted(missing)}")
        data = {k: f[k] for k in f.files}
    env_id = str(data["env_id"]) if "env_id" in data else None
    env_kwargs = json.loads(str(data["env_kwargs"])) if "env_kwargs" in data else {}
    if "n_actions" in data:
        stored = int(data["n_actions"])
        if n_actions is not None and int(n_actions) != stored:
            raise ValueError(f"{path} records n_actions={stored}, got n_actions={n_actions}")
        if action_space is None:
            n_actions = stored
    elif n_actions is None and action_space is None:
        raise ValueError(
            f"{path} does not record the number of actions: pass n_actions= (or action_space=); it is not taken from "
            "max(action) + 1, which is too small when an action never occurs"
        )
    if "obs_space" in data:
        observation_space = _space_from_sizes(str(data["obs_space"]), data.get("obs_nvec"), path)
    else:
        shape = data["obs"].shape[1:]
        low = data.get("obs_low", np.full(shape, -np.inf, dtype=np.float32))
        high = data.get("obs_high", np.full(shape, np.inf, dtype=np.float32))
        observation_space = spaces.Box(low=low, high=high, shape=shape, dtype=np.float32)
    buffer = from_arrays(
        data["obs"],
        data["action"],
        data["reward"],
        next_obs=data.get("next_obs"),
        terminated=data.get("terminated"),
        truncated=data.get("truncated"),
        n_actions=n_actions,
        action_space=action_space,
        observation_space=observation_space,
        device=device,
    )
    return record_env_id(buffer, env_id, env_kwargs)


_DISCRETE_KINDS = ("Discrete", "MultiDiscrete", "MultiBinary")


DATA_FILES = (".npz", ".pkl", ".h5", ".hdf5")


def load_file(
    path: str | pathlib.Path,
    n_actions: int | None = None,
    observation_space: spaces.Space | None = None,
    device: str = "cpu",
) -> ReplayBuffer:
    """A dataset file by its suffix: ``.npz`` (ours: :func:`load_npz`), ``.pkl`` (an SB3 ``ReplayBuffer``, as
    ``model.save_replay_buffer`` writes it) or ``.h5`` / ``.hdf5`` (a d3rlpy dump: :func:`from_d3rlpy`).

    :param path: the file
    :param n_actions: number of actions, for files that do not record it (a d3rlpy dump; a ``.npz`` without
        ``n_actions``); refused where it disagrees with the file's own
    :param observation_space: a d3rlpy dump's observation space (default: an unbounded ``Box``)
    :param device: device of the buffer
    """
    p = pathlib.Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"No dataset file {p}")
    if p.suffix == ".npz":
        return load_npz(p, n_actions=n_actions, device=device)
    if p.suffix in (".h5", ".hdf5"):
        return from_d3rlpy(p, n_actions=n_actions, observation_space=observation_space, device=device)
    if p.suffix == ".pkl":
        from stable_baselines3.common.save_util import load_from_pkl

        buffer = load_from_pkl(p)
        if not isinstance(buffer, ReplayBuffer):
            raise ValueError(f"{p} holds a {type(buffer).__name__}, not an SB3 ReplayBuffer")
        known = int(getattr(buffer.action_space, "n", -1))
        if n_actions is not None and int(n_actions) != known:
            raise ValueError(f"{p} holds data of the action space {buffer.action_space}, got n_actions={n_actions}")
        return buffer
    raise ValueError(
        f"{p}: unknown dataset format {p.suffix!r}; use {', '.join(DATA_FILES)} (ours, an SB3 ReplayBuffer, d3rlpy)"
    )


def _space_sizes(space: spaces.Space) -> np.ndarray:
    """``obs_nvec`` of a ``.npz`` file: ``n`` of a ``Discrete``, ``nvec`` of a ``MultiDiscrete``, ``n`` of a
    ``MultiBinary`` (an int, or its shape)."""
    if isinstance(space, spaces.MultiDiscrete):
        return np.asarray(space.nvec, dtype=np.int64)
    return np.asarray(cast(spaces.Discrete | spaces.MultiBinary, space).n, dtype=np.int64)


def _space_from_sizes(kind: str, sizes: Any, path: Any) -> spaces.Space:
    if kind not in _DISCRETE_KINDS or sizes is None:
        raise ValueError(
            f"{path} records obs_space={kind!r}{'' if sizes is not None else ' without obs_nvec'}; a BCQQ dataset "
            f"records one of {sorted(_DISCRETE_KINDS)} with its obs_nvec (or no obs_space, for a Box)"
        )
    sizes = np.asarray(sizes, dtype=np.int64)
    if kind == "Discrete":
        return spaces.Discrete(int(sizes))
    if kind == "MultiDiscrete":
        return spaces.MultiDiscrete(sizes)
    return spaces.MultiBinary(int(sizes) if sizes.ndim == 0 else [int(k) for k in sizes])  # n as it was given


# ---------------------------------------------------------------------------------------------------------- Minari
def _episode_arrays(
    observations: np.ndarray, actions: np.ndarray, rewards: np.ndarray, terminations: np.ndarray, truncations: np.ndarray
) -> dict[str, np.ndarray]:
    """The transitions of one Minari episode (``T + 1`` observations, ``T`` of everything else)."""
    return dict(
        obs=observations[:-1],
        next_obs=observations[1:],
        action=actions,
        reward=rewards,
        terminated=terminations,
        truncated=truncations,
    )


def open_minari(dataset: str | pathlib.Path, download: bool = False) -> Any:
    """The ``minari.MinariDataset`` of a dataset id in the local Minari store or of a dataset folder (the one holding
    ``data/``), opened: its spaces and sizes are read, its episodes not yet."""
    minari = require("minari", _MINARI_EXTRA)
    path = pathlib.Path(dataset)
    if path.is_dir():
        return minari.MinariDataset(path / "data" if (path / "data").is_dir() else path)
    return minari.load_dataset(str(dataset), download=download)


def from_minari(dataset: Any, device: str = "cpu", download: bool = False) -> ReplayBuffer:
    """A Minari dataset -> SB3 ``ReplayBuffer`` (every transition of every episode, in order).

    :param dataset: a ``minari.MinariDataset``, a dataset id in the local Minari store (``minari list local``) or the
        path of a dataset folder (the one holding ``data/``)
    :param device: device of the buffer
    :param download: for an id not in the local store, download it from the Farama server first
    """
    if isinstance(dataset, (str, pathlib.Path)):
        dataset = open_minari(dataset, download=download)
    check_spaces(dataset.observation_space, dataset.action_space)
    parts = [
        _episode_arrays(
            np.asarray(ep.observations), ep.actions, ep.rewards, np.asarray(ep.terminations), np.asarray(ep.truncations)
        )
        for ep in dataset.iterate_episodes()
    ]
    if not parts:
        raise ValueError(f"The Minari dataset {dataset.spec.dataset_id!r} has no episodes")
    buffer = _from_episode_rows(
        parts, action_space=dataset.action_space, observation_space=dataset.observation_space, device=device
    )
    env_spec = getattr(dataset.spec, "env_spec", None)
    return record_env_id(buffer, getattr(env_spec, "id", None), made_with(env_spec) if env_spec is not None else None)


def buffer_episodes(buffer: ReplayBuffer) -> list[dict[str, np.ndarray]]:
    """The buffer's transitions cut into episodes (:func:`~sb3_bcqq.data.buffers.episode_bounds`). Each episode has
    ``T + 1`` observations."""
    data = buffer_arrays(buffer)
    return [
        dict(
            observations=np.concatenate([data["obs"][start:end], data["next_obs"][end - 1 : end]]),
            actions=data["action"][start:end],
            rewards=data["reward"][start:end],
            terminations=data["terminated"][start:end],
            truncations=data["truncated"][start:end],
        )
        for start, end in episode_bounds(data)
    ]


def check_new_minari_id(dataset_id: Any) -> None:
    """Raise ``ValueError`` unless ``dataset_id`` names a Minari dataset that :func:`to_minari` can create: of the form
    ``NAMESPACE/NAME-vVERSION`` and not in the local store yet (Minari does not replace a dataset)."""
    if not isinstance(dataset_id, str) or not re.fullmatch(r"([\w.\-]+/)*[\w.\-]+-v\d+", dataset_id):
        raise ValueError(
            f"A Minari dataset id is NAMESPACE/NAME-vVERSION, e.g. 'cartpole/noisy-expert-v0', got {dataset_id!r}"
        )
    storage = require("minari.storage", _MINARI_EXTRA)
    if storage.get_dataset_path(dataset_id).exists():
        raise ValueError(
            f"The local Minari store holds a dataset {dataset_id!r} already; choose another name or version (Minari "
            "does not replace a dataset)"
        )


def _env_name(env: Any) -> str:
    """An env's id (from an id, an ``EnvSpec`` or a made env), else its class name."""
    if isinstance(env, str):
        return env
    spec_id = getattr(env, "id", None) or getattr(getattr(env, "spec", None), "id", None)
    return str(spec_id or type(env).__name__)


def to_minari(
    buffer: ReplayBuffer,
    dataset_id: str,
    env: Any = None,
    algorithm_name: str | None = None,
    author: str | None = None,
    description: str | None = None,
) -> Any:
    """Our transitions as a local Minari dataset (``minari.create_dataset_from_buffers``); returns the
    ``MinariDataset``. The episodes are rebuilt from the rows (:func:`buffer_episodes`); a partial last episode is
    kept as it is (neither terminated nor truncated at its end).

    :param buffer: the data
    :param dataset_id: Minari id, e.g. ``"cartpole/noisy-expert-v0"`` (namespace/name-version)
    :param env: the gymnasium env, its id or its ``EnvSpec`` (recorded as the dataset's env spec, with its keyword
        arguments; an id that the buffer records is made with the ``env_kwargs`` it records); ``None`` records only
        the spaces
    :param algorithm_name: the behaviour policy's name, recorded in the metadata
    :param author: recorded in the metadata
    :param description: recorded in the metadata
    """
    minari = require("minari", _MINARI_EXTRA)
    check_new_minari_id(dataset_id)
    if buffer.optimize_memory_usage:
        warnings.warn(
            "A memory-optimised SB3 buffer keeps no episode's last observation (SB3 stores the next episode's first "
            "there) and no time limits: in the Minari dataset a finished episode ends on the next one's first "
            "observation, terminated; collect with optimize_memory_usage=False to keep both",
            stacklevel=2,
        )
    own = isinstance(env, str)
    if isinstance(env, str):  # recorded with the arguments the data's env was made with
        env = make_env(env, env_kwargs_of(buffer) if env == env_id_of(buffer) else None)
    try:
        return _write_minari(minari, buffer, dataset_id, env, algorithm_name, author, description)
    finally:
        if own:
            env.close()


def _write_minari(
    minari: Any,
    buffer: ReplayBuffer,
    dataset_id: str,
    env: Any,
    algorithm_name: str | None,
    author: str | None,
    description: str | None,
) -> Any:
    """:func:`to_minari` once its env is made."""
    if env is not None:  # the dataset records this env: its data must be of its spaces
        made = env if isinstance(env, gym.Env) else None
        observation_space, action_space = (made.observation_space, made.action_space) if made else env_spaces(env)
        if not spaces_match(buffer.observation_space, buffer.action_space, observation_space, action_space):
            raise ValueError(
                f"The buffer's spaces ({buffer.observation_space}, {buffer.action_space}) are not those of the env "
                f"{_env_name(env)} ({observation_space}, {action_space}); record the env the data came from"
            )
    kwargs: dict[str, Any] = dict(
        observation_space=buffer.observation_space,
        action_space=buffer.action_space,
        algorithm_name=algorithm_name,
        author=author,
        description=description or f"{n_transitions(buffer)} transitions written by sb3-bcqq",
    )
    if env is not None:
        kwargs["env"] = env
    from minari.data_collector import EpisodeBuffer

    episodes = [
        EpisodeBuffer(
            id=i,
            observations=ep["observations"]
            .reshape(len(ep["observations"]), *(buffer.observation_space.shape or ()))
            .astype(buffer.observation_space.dtype),
            actions=ep["actions"],
            rewards=ep["rewards"],
            terminations=ep["terminations"],
            truncations=ep["truncations"],
        )
        for i, ep in enumerate(buffer_episodes(buffer))
    ]
    with warnings.catch_warnings():  # Minari's reminders of optional metadata (author, e-mail, code link)
        warnings.filterwarnings("ignore", category=UserWarning, module="minari")
        return minari.create_dataset_from_buffers(dataset_id, episodes, **{k: v for k, v in kwargs.items() if v is not None})


# ---------------------------------------------------------------------------------------------------------- d3rlpy
def _d3rlpy_episodes_from_file(path: pathlib.Path) -> list[dict[str, Any]]:
    """Episodes of a file written by d3rlpy's ``dataset.dump(path)`` (its HDF5 layout, version 2.x), read with h5py
    (d3rlpy itself is not needed)."""
    h5py = require("h5py", _H5_EXTRA)
    episodes = []
    if not path.is_file():
        raise FileNotFoundError(f"No d3rlpy dataset file at {path}")
    if not h5py.is_hdf5(path):
        raise ValueError(f"{path} is not a d3rlpy dataset file (an HDF5 file, as d3rlpy's dataset.dump writes)")
    with h5py.File(path, "r") as h5:
        if "columns" not in h5 or "num_episodes" not in h5:
            raise ValueError(
                f"{path} is not a d3rlpy dataset file (no 'columns' / 'num_episodes'); write it with dataset.dump"
            )
        columns = [c.decode() if isinstance(c, bytes) else str(c) for c in h5["columns"][()]]
        for key in ("observations", "actions", "rewards", "terminated"):
            if key not in columns:
                raise ValueError(f"{path} has no '{key}' column; it is not a d3rlpy episode dataset")
        for i in range(int(h5["num_episodes"][()])):
            if f"observations_{i}" not in h5:
                raise ValueError(f"{path}: tuple observations are not supported (flatten them into one array first)")
            episodes.append({key: h5[f"{key}_{i}"][()] for key in ("observations", "actions", "rewards", "terminated")})
    return episodes


def from_d3rlpy(
    dataset: Any, n_actions: int | None = None, observation_space: spaces.Space | None = None, device: str = "cpu"
) -> ReplayBuffer:
    """A d3rlpy dataset (``MDPDataset`` / ``ReplayBuffer`` object, or the file its ``dump`` wrote) -> SB3
    ``ReplayBuffer``, without importing d3rlpy.

    d3rlpy keeps ``T`` observations per episode and no next observation: row ``t`` gets ``obs[t + 1]``; the last row
    of a terminated episode is terminal; the last row of an episode that was not terminated (a time limit) has no
    next observation and is left out, as d3rlpy's own transition picker does, and the row before it ends the episode
    as a truncation (bootstrapped, as a time limit is).

    :param dataset: the dataset object, or the path of a file written by ``dataset.dump(path)``
    :param n_actions: number of discrete actions (an object knows it: ``dataset.dataset_info.action_size``; a file
        does not record it, so it is required there)
    :param observation_space: a ``Box`` (default: unbounded), or the discrete space of integer observations (see
        :func:`from_arrays`)
    :param device: device of the buffer
    """
    episodes, n_actions = _d3rlpy_episodes(dataset, n_actions)
    if not episodes:
        raise ValueError("The d3rlpy dataset has no episodes")
    _action_space(n_actions, None)  # the action count is known before any work
    parts = [rows for rows in map(_d3rlpy_rows, episodes) if rows is not None]
    if not parts:
        raise ValueError("Every episode of the d3rlpy dataset is a single non-terminal step: no transition is complete")
    dropped = sum(1 for ep in episodes if not bool(np.asarray(ep["terminated"]).reshape(-1)[0]))
    if dropped:
        warnings.warn(
            f"{dropped} episode(s) end without termination: their last row has no next observation and is left out "
            "(as d3rlpy does)",
            stacklevel=2,
        )
    return _from_episode_rows(parts, n_actions=n_actions, observation_space=observation_space, device=device)


def _d3rlpy_episodes(dataset: Any, n_actions: int | None) -> tuple[list[dict], int | None]:
    """The episodes of a d3rlpy dataset object or dump file (their arrays), and the action count: the object's
    ``dataset_info.action_size`` where it has one (refused if ``n_actions`` differs), else ``n_actions``."""
    if isinstance(dataset, (str, pathlib.Path)):
        return _d3rlpy_episodes_from_file(pathlib.Path(dataset)), n_actions
    if not hasattr(dataset, "episodes"):
        raise TypeError(f"Expected a d3rlpy dataset (with .episodes) or the path of its dump file, got {type(dataset)}")
    episodes = [
        dict(observations=e.observations, actions=e.actions, rewards=e.rewards, terminated=e.terminated)
        for e in dataset.episodes
    ]
    info = getattr(dataset, "dataset_info", None)
    known = None if info is None else getattr(info, "action_size", None)
    if known is not None:
        if n_actions is not None and int(n_actions) != int(known):
            raise ValueError(f"The dataset has action_size={known}, got n_actions={n_actions}")
        n_actions = int(known)
    return episodes, n_actions


def _d3rlpy_rows(episode: dict) -> dict[str, np.ndarray] | None:
    """One d3rlpy episode's transitions (row ``t`` gets ``obs[t + 1]``; the last row of an episode that was not
    terminated is left out and the row before it ends the episode as a truncation), or ``None`` if it has none."""
    obs = np.asarray(episode["observations"])
    if isinstance(episode["observations"], (list, tuple)):
        raise ValueError("Tuple observations are not supported: flatten them into one array first")
    t = obs.shape[0]
    terminal = bool(np.asarray(episode["terminated"]).reshape(-1)[0])
    rows = t if terminal else t - 1
    if rows <= 0:
        return None
    flags, cut = np.zeros(rows, dtype=bool), np.zeros(rows, dtype=bool)
    (flags if terminal else cut)[-1] = True  # the episode's end, bootstrapped unless terminal
    return dict(
        obs=obs[:rows],
        next_obs=np.concatenate([obs[1:], obs[-1:]])[:rows],
        action=np.asarray(episode["actions"]).reshape(t, -1)[:rows, 0],
        reward=np.asarray(episode["rewards"]).reshape(t, -1)[:rows, 0],
        terminated=flags,
        truncated=cut,
    )
