"""The dataset of a trial, made from its spec entry (and cached: every trial on the same data reads one file)."""

from __future__ import annotations

import fcntl
import json
import pathlib
from typing import Any, cast

import numpy as np
from stable_baselines3.common.buffers import ReplayBuffer

from sb3_bcqq.common.spaces import env_spaces
from sb3_bcqq.data.adapters import from_arrays, from_minari, load_file, load_npz, save_npz
from sb3_bcqq.data.buffers import buffer_arrays, check_matching_spaces, record_env_id
from sb3_bcqq.data.collect import collect_transitions
from sb3_bcqq.data.experts import CartPoleExpert
from sb3_bcqq.data.subsets import sample_subset


def dataset_name(dataset: dict) -> str:
    """A file-name-safe name of a dataset entry (kind, size, seed and settings)."""
    size = "all" if dataset.get("size") is None else dataset["size"]
    extra = ""
    if dataset["kind"] == "noisy_expert":
        extra = f"_eps{dataset.get('epsilon', 0.1):g}"
    elif dataset["kind"] in ("minari", "file"):
        source = str(dataset.get("id") or dataset.get("path"))
        extra = "_" + "".join(c if c.isalnum() else "-" for c in pathlib.Path(source).name)
        if dataset.get("sample"):
            extra += f"_{dataset['sample']}"
    return f"{dataset['kind']}{extra}_n{size}_d{dataset['seed']}"


def _first(buffer: ReplayBuffer, size: int | None) -> ReplayBuffer:
    if size is None:
        return buffer
    data = buffer_arrays(buffer)
    if size > len(data["action"]):
        raise ValueError(f"The dataset has {len(data['action'])} transitions, fewer than the size {size} asked for")
    part: dict[str, Any] = {k: v[:size] for k, v in data.items()}
    return from_arrays(**part, action_space=buffer.action_space, observation_space=buffer.observation_space)


def read_file(path: str | pathlib.Path, env_id: str, env_kwargs: dict | None = None) -> ReplayBuffer:
    """A ``file`` dataset (:func:`~sb3_bcqq.data.adapters.load_file`); a d3rlpy dump, which records neither, gets the
    spaces of the env (made with ``env_kwargs``)."""
    observation_space, action_space = env_spaces(env_id, env_kwargs)
    if pathlib.Path(path).suffix in (".h5", ".hdf5"):
        return load_file(path, n_actions=int(cast(Any, action_space).n), observation_space=observation_space)
    return load_file(path)


def build_dataset(dataset: dict, env_id: str, env_kwargs: dict | None = None) -> ReplayBuffer:
    """The transitions of a dataset entry: ``random`` and ``noisy_expert`` are collected in ``env_id`` (made with
    ``env_kwargs``) with the dataset seed (the first ``size`` transitions of the behaviour policy: partial episodes as
    they come), ``minari`` and ``file`` read: their first ``size`` transitions, or with ``sample`` (``episodes``,
    ``transitions``) ``size`` of them drawn with the dataset seed (:func:`~sb3_bcqq.data.subsets.sample_subset`)."""
    kind, size, seed = dataset["kind"], cast(Any, dataset.get("size")), int(dataset["seed"])
    if kind == "random":
        return collect_transitions(env_id, int(size), policy="random", seed=seed, env_kwargs=env_kwargs)
    if kind == "noisy_expert":
        expert, epsilon = CartPoleExpert(), float(dataset["epsilon"])
        return collect_transitions(env_id, int(size), policy=expert, epsilon=epsilon, seed=seed, env_kwargs=env_kwargs)
    if kind in ("minari", "file"):
        buffer = from_minari(dataset["id"]) if kind == "minari" else read_file(dataset["path"], env_id, env_kwargs)
        check_matching_spaces(buffer, *env_spaces(env_id, env_kwargs), owner=f"env {env_id}")
        if dataset.get("sample"):
            return sample_subset(buffer, int(size), seed, unit=dataset["sample"])
        return _first(buffer, size)
    raise ValueError(f"Unknown dataset kind {kind!r}")


def load_dataset(dataset: dict, env_id: str, cache: pathlib.Path, env_kwargs: dict | None = None) -> ReplayBuffer:
    """The dataset from ``cache`` (a ``.npz`` per dataset entry; one run's trials share an env), made once under a
    file lock when it is missing (trials that run in parallel on one machine share it). The buffer records the
    env's id and ``env_kwargs``, which its models record in turn."""
    cache.mkdir(parents=True, exist_ok=True)
    path = cache / f"{dataset_name(dataset)}.npz"
    with open(cache / ".lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not path.exists():
            buffer = build_dataset(dataset, env_id, env_kwargs)
            tmp = save_npz(buffer, path.with_suffix(".tmp.npz"), env_id=env_id, env_kwargs=env_kwargs or {})
            tmp.replace(path)
            (cache / f"{path.stem}.json").write_text(json.dumps(dataset, sort_keys=True) + "\n")
    return record_env_id(load_npz(path), env_id, env_kwargs)


def dataset_transitions(buffer: ReplayBuffer) -> int:
    return int(np.asarray(buffer_arrays(buffer)["action"]).size)
