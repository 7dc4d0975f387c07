"""One adapter from "anything that acts" to an action function."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import torch as th


def action_index(value: Any) -> int:
    """The action index a callable policy returned: one integer (Python, numpy, a one-element array or tensor, or a
    bool); anything else (a fraction, several values) is refused rather than truncated."""
    a = np.asarray(value.detach().cpu() if isinstance(value, th.Tensor) else value)
    whole = a.size == 1 and (a.dtype == np.bool_ or np.issubdtype(a.dtype, np.integer))
    if not whole and a.size == 1 and np.issubdtype(a.dtype, np.floating):
        whole = float(a.reshape(-1)[0]).is_integer()
    if not whole:
        raise ValueError(
            f"A policy must return one action index (an integer), got {value!r}; for Q-values or probabilities "
            "return their argmax"
        )
    return int(a.reshape(-1)[0])


def check_action(action: int, action_space: Any) -> int:
    """``action`` if the env's action space holds it; else a ``ValueError`` naming it and the space (gymnasium's own
    check is an ``AssertionError`` from inside ``step``)."""
    if not action_space.contains(action):
        raise ValueError(f"The policy gave action {action}, outside the env's {action_space}")
    return action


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
            return lambda obs: np.array([action_index(actor(o)) for o in obs], dtype=np.int64)
        return lambda obs: action_index(actor(obs))
    raise ValueError(f"Expected an SB3 model, a BCQQ policy or a callable obs -> action, got {actor!r}")
