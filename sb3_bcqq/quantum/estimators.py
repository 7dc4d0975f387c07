"""Hardware-faithful estimators: shot sampling, the parameter-shift rule and SPSA.

All functions take a *batched* evaluation function ``fn(weights)`` that maps parameter sets ``(P, n_weights)`` to
values ``(P, ...)`` in one call, so that every shifted or perturbed circuit of one gradient estimate is simulated
together.
"""

from __future__ import annotations

import math
from collections.abc import Callable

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
    evaluations in one batched call.

    :param fn: batched evaluation ``(P, n_weights) -> (P,)``
    :param weights: the point ``(n_weights,)``
    :param epsilon: perturbation size
    :param n_directions: number of directions ``K`` averaged
    :param generator: random generator for the directions (``None``: torch's global one)
    :param directions: explicit directions ``(K, n_weights)`` instead of random ones
    """
    if epsilon <= 0:
        raise ValueError(f"SPSA epsilon must be > 0, got {epsilon}")
    if directions is None:
        if n_directions < 1:
            raise ValueError(f"SPSA needs at least one direction, got n_directions={n_directions}")
        directions = spsa_directions(n_directions, weights.shape[0], weights, generator)
    perturbed = th.cat([weights + epsilon * directions, weights - epsilon * directions], dim=0)
    values = fn(perturbed)
    k = directions.shape[0]
    slopes = (values[:k] - values[k:]) / (2.0 * epsilon)
    return (slopes[:, None] * directions).mean(dim=0)
