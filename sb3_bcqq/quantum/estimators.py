"""Hardware-faithful estimators: shot sampling, the parameter-shift rule and SPSA.

All functions take a *batched* evaluation function ``fn(weights)`` that maps parameter sets ``(P, n_weights)`` to
values ``(P, ...)`` in one call, so that every shifted or perturbed circuit of one gradient estimate is simulated
together.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import torch as th


def sample_expectations(probs: th.Tensor, signs: th.Tensor, shots: int, generator: th.Generator | None = None) -> th.Tensor:
    """Estimate ``<O>`` from ``shots`` measurement outcomes drawn from ``probs``.

    :param probs: outcome probabilities ``(..., D)``
    :param signs: eigenvalue of each observable on each basis state ``(D, n_obs)``
    :param shots: number of measurements per circuit (>= 1)
    :param generator: random generator (``None``: torch's global one)
    :return: ``(..., n_obs)`` unbiased estimates; the variance of each is ``(1 - <O>^2) / shots``
    """
    if shots < 1:
        raise ValueError(f"shots must be a positive integer, got {shots}")
    flat = probs.reshape(-1, probs.shape[-1]).clamp_min(0.0)
    outcomes = th.multinomial(flat, shots, replacement=True, generator=generator)
    counts = th.zeros_like(flat).scatter_add_(1, outcomes, th.ones_like(outcomes, dtype=flat.dtype))
    return (counts / shots).reshape(probs.shape) @ signs


def parameter_shift_jacobian(
    fn: Callable[[th.Tensor], th.Tensor], weights: th.Tensor, shift: float = math.pi / 2
) -> th.Tensor:
    """Jacobian ``d fn / d weights`` by the two-term parameter-shift rule, exact for gates ``exp(-i t P / 2)``
    where each weight drives one gate: ``(fn(w + s e_j) - fn(w - s e_j)) / (2 sin s)``.

    :param fn: batched evaluation ``(P, n_weights) -> (P, ...)``
    :param weights: the point ``(n_weights,)``
    :param shift: the shift ``s``
    :return: ``(n_weights, ...)``
    """
    n = weights.shape[0]
    eye = th.eye(n, dtype=weights.dtype, device=weights.device) * shift
    values = fn(th.cat([weights + eye, weights - eye], dim=0))
    return (values[:n] - values[n:]) / (2.0 * math.sin(shift))


def spsa_directions(n_directions: int, n_weights: int, like: th.Tensor, generator: th.Generator | None = None) -> th.Tensor:
    """``(n_directions, n_weights)`` Rademacher (+-1) perturbation directions."""
    signs = th.randint(0, 2, (n_directions, n_weights), generator=generator, device=like.device)
    return (2 * signs - 1).to(like.dtype)


@dataclass(frozen=True)
class SPSAPerturbation:
    """One SPSA estimate: ``K`` directions ``d_k`` and the perturbation size ``eps``.

    The estimate of the gradient of ``f`` at ``w`` is ``mean_k (f(w + eps d_k) - f(w - eps d_k)) / (2 eps) d_k``:
    :meth:`points` gives the ``2 K`` points ``w + eps d_k`` then ``w - eps d_k`` to evaluate (in one batched call),
    :meth:`gradient` turns their values into the estimate.

    :param directions: ``(K, n_weights)`` directions (Rademacher for SPSA)
    :param epsilon: perturbation size (> 0)
    """

    directions: th.Tensor
    epsilon: float

    def __post_init__(self) -> None:
        if self.epsilon <= 0:
            raise ValueError(f"SPSA epsilon must be > 0, got {self.epsilon}")

    @classmethod
    def draw(
        cls, weights: th.Tensor, epsilon: float, n_directions: int, generator: th.Generator | None = None
    ) -> SPSAPerturbation:
        """Fresh Rademacher directions for the flat ``weights`` ``(n_weights,)``."""
        if n_directions < 1:
            raise ValueError(f"SPSA needs at least one direction, got n_directions={n_directions}")
        return cls(spsa_directions(n_directions, weights.shape[-1], weights, generator), float(epsilon))

    def points(self, weights: th.Tensor) -> th.Tensor:
        """The ``2 K`` perturbed parameter sets ``(2 K, n_weights)`` around the flat ``weights``."""
        step = self.epsilon * self.directions
        return th.cat([weights + step, weights - step], dim=0)

    def gradient(self, values: th.Tensor) -> th.Tensor:
        """The estimate ``(n_weights,)`` from the ``2 K`` values ``(2 K,)`` of :meth:`points`, in their order."""
        k = self.directions.shape[0]
        slopes = (values[:k] - values[k:]) / (2.0 * self.epsilon)
        return (slopes[:, None] * self.directions).mean(dim=0)


def spsa_gradient(
    fn: Callable[[th.Tensor], th.Tensor],
    weights: th.Tensor,
    epsilon: float = 0.1,
    n_directions: int = 32,
    generator: th.Generator | None = None,
    directions: th.Tensor | None = None,
) -> th.Tensor:
    """SPSA estimate of the gradient of a scalar function, averaged over ``n_directions`` random directions:
    ``mean_k (f(w + eps d_k) - f(w - eps d_k)) / (2 eps) * d_k`` with Rademacher ``d_k``; all ``2 K`` perturbed
    evaluations in one batched call (:class:`SPSAPerturbation`).

    :param fn: batched evaluation ``(P, n_weights) -> (P,)``
    :param weights: the point ``(n_weights,)``
    :param epsilon: perturbation size
    :param n_directions: number of directions ``K`` averaged
    :param generator: random generator for the directions (``None``: torch's global one)
    :param directions: explicit directions ``(K, n_weights)`` instead of random ones
    """
    if directions is None:
        perturbation = SPSAPerturbation.draw(weights, epsilon, n_directions, generator)
    else:
        perturbation = SPSAPerturbation(directions, float(epsilon))
    return perturbation.gradient(fn(perturbation.points(weights)))
