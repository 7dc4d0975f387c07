"""Behaviour policies for the paper's datasets."""

from __future__ import annotations

import numpy as np


class CartPoleExpert:
    """A CartPole-v1 expert: the linear state-feedback rule ``push right iff w . (x, x_dot, theta, theta_dot) > 0``
    with ``w = (0.1, 0.5, 1.0, 0.5)``.

    How it was made: a PD controller on the pole (``theta + 0.5 theta_dot``) balances the pole but lets the cart
    drift out of bounds; adding small cart terms (``0.1 x + 0.5 x_dot``) keeps it centred. The weights were chosen by
    hand and checked on seeded episodes (500 on seeds 0-9 and 100-149, see ``tests/test_collect.py``). No training and
    no randomness: ``expert(obs)`` is deterministic; the paper's noise comes from ``epsilon`` in
    :func:`~sb3_bcqq.data.collect.collect_transitions`.
    """

    weights = np.array([0.1, 0.5, 1.0, 0.5])

    def __call__(self, obs: np.ndarray) -> int:
        x = np.asarray(obs, dtype=np.float64).reshape(-1)
        if x.shape != self.weights.shape:
            raise ValueError(
                f"CartPoleExpert acts on CartPole's 4 observation features, got an observation of shape {np.shape(obs)}"
            )
        return int(x @ self.weights > 0.0)


def noisy_expert_transitions(n: int, epsilon: float = 0.1, seed: int = 0, env_id: str = "CartPole-v1"):
    """The paper's noisy-expert buffers: the first ``n`` transitions of :class:`CartPoleExpert` acting in ``env_id``,
    each action replaced by a uniformly random one with probability ``epsilon`` (partial trajectories: 25, 50 and
    100 transitions are the start of one episode)."""
    from sb3_bcqq.data.collect import collect_transitions

    return collect_transitions(env_id, n, policy=CartPoleExpert(), epsilon=epsilon, seed=seed)
