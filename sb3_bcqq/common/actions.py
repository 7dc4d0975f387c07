"""One adapter from "anything that acts" to an action function."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import torch as th


def action_function(actor: Any, batched: bool = False) -> Callable[[np.ndarray], Any]:
    """An ``obs -> action`` function for ``actor``.

    * a BCQQ model or policy: its batch-constrained greedy action, computed on the policy directly (no SB3
      ``predict`` bookkeeping, about 10x less overhead per call);
    * any other object with SB3's ``predict(obs, deterministic=True)`` (an SB3 or sb3-contrib model);
    * a callable ``obs -> action`` (called on one observation at a time).

    :param actor: the model, policy or callable
    :param batched: ``False``: the function takes one observation and returns an ``int``; ``True``: it takes a
        batch ``(N, *obs_shape)`` and returns an ``(N,)`` integer array
    """
    policy = getattr(actor, "policy", actor)
    if hasattr(policy, "constrained_actions"):
        device = next(policy.parameters()).device
        policy.set_training_mode(False)

        def greedy(obs: np.ndarray) -> np.ndarray:
            with th.no_grad():
                x = th.as_tensor(np.asarray(obs), dtype=th.float32, device=device)
                return policy.constrained_actions(x.reshape(-1, *policy.observation_space.shape)).cpu().numpy()

        if batched:
            return greedy
        return lambda obs: int(greedy(obs)[0])
    if hasattr(actor, "predict"):

        def predicted(obs: np.ndarray) -> np.ndarray:
            return np.asarray(actor.predict(obs, deterministic=True)[0]).reshape(-1).astype(np.int64)

        if batched:
            return predicted
        return lambda obs: int(predicted(obs)[0])
    if callable(actor):
        if batched:
            return lambda obs: np.array([int(np.asarray(actor(o)).reshape(-1)[0]) for o in obs], dtype=np.int64)
        return lambda obs: int(np.asarray(actor(obs)).reshape(-1)[0])
    raise ValueError(f"Expected an SB3 model, a BCQQ policy or a callable obs -> action, got {actor!r}")
