"""Smaller datasets drawn from a stored one, a seed choosing which transitions or episodes: so that an experiment on a
user's collection samples datasets as it samples collected ones, instead of reading the same first rows for every
dataset seed."""

from __future__ import annotations

from typing import Any, cast

import numpy as np
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer

from sb3_bcqq.common.seeds import is_count, is_seed
from sb3_bcqq.data.buffers import (
    arrays_to_buffer,
    buffer_arrays,
    env_id_of,
    env_kwargs_of,
    episode_bounds,
    record_env_id,
)

SAMPLE_UNITS = ("episodes", "transitions")


def sample_subset(buffer: ReplayBuffer, n: int, seed: int, unit: str = "episodes") -> ReplayBuffer:
    """``n`` transitions of ``buffer`` drawn with ``seed`` (numpy's ``default_rng``), as a new buffer.

    * ``"episodes"``: whole episodes (:func:`~sb3_bcqq.data.buffers.episode_bounds`) in an order drawn with the seed,
      until ``n`` rows; the last one taken is cut after its first rows, as a collection's first ``n`` transitions end
      in a partial episode (every row keeps its own next observation, so nothing is bootstrapped wrongly);
    * ``"transitions"``: ``n`` distinct rows drawn uniformly, in their stored order.

    :param buffer: the dataset to draw from
    :param n: transitions to draw, fewer than the buffer holds
    :param seed: which subset
    :param unit: ``"episodes"`` or ``"transitions"``
    """
    if unit not in SAMPLE_UNITS:
        raise ValueError(f"unit must be one of {SAMPLE_UNITS}, got {unit!r}")
    if not is_seed(seed):
        raise ValueError(f"seed must be an integer >= 0, got {seed!r}")
    data = buffer_arrays(buffer)
    total = len(data["action"])
    if not is_count(n) or n >= total:
        raise ValueError(
            f"n must be an integer in 1..{total - 1} (fewer than the {total} transitions of the buffer: all of them are "
            f"the same data whatever the seed), got {n!r}"
        )
    rng = np.random.default_rng(seed)
    if unit == "transitions":
        rows = np.sort(rng.choice(total, size=n, replace=False))
    else:
        bounds = episode_bounds(data)
        if len(bounds) == 1:
            raise ValueError(
                "The buffer holds one episode, so every seed would draw the same rows by episodes; use unit='transitions'"
            )
        rows = np.concatenate([np.arange(*bounds[i]) for i in rng.permutation(len(bounds))])[:n]
    part: dict[str, Any] = {key: values[rows] for key, values in data.items()}
    action_space = cast(spaces.Discrete, buffer.action_space)
    subset = arrays_to_buffer(part, buffer.observation_space, action_space, device=str(buffer.device))
    return record_env_id(subset, env_id_of(buffer), env_kwargs_of(buffer))
