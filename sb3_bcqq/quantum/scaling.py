"""Observation -> rotation-angle scalings. Each is a small ``nn.Module`` whose state (fitted ranges) lives in its
buffers, so it is saved and loaded with the model. Out-of-range inputs are clipped, never wrapped around."""

from __future__ import annotations

import copy
import math

import numpy as np
import torch as th
from torch import nn


class AngleScaling(nn.Module):
    """Base class: ``forward(obs)`` maps ``(B, n_features)`` observations to rotation angles in radians."""

    def __init__(self, n_features: int):
        super().__init__()
        self.n_features = n_features

    def fit(self, observations: np.ndarray | th.Tensor) -> None:
        """Fit the scaling to the data (only data-dependent scalings do anything)."""

    @property
    def is_fitted(self) -> bool:
        return True


class IdentityScaling(AngleScaling):
    """Angles are the observations themselves."""

    def forward(self, obs: th.Tensor) -> th.Tensor:
        return obs


class ArctanScaling(AngleScaling):
    """``arctan(x)`` on every feature: angles in ``(-pi/2, pi/2)``."""

    def forward(self, obs: th.Tensor) -> th.Tensor:
        return th.atan(obs)


class CartPoleScaling(AngleScaling):
    """The scaling of the paper's authors (after Franz et al. 2022) for CartPole's ``(x, x_dot, theta, theta_dot)``:
    cart position ``(x / 4.8 + 1) pi``, pole angle ``(theta / 0.4189 + 1) pi`` (both clipped to their termination
    range first), both velocities ``arctan``.
    """

    X_LIMIT = 4.8
    THETA_LIMIT = 0.4189

    def __init__(self, n_features: int = 4):
        if n_features != 4:
            raise ValueError(f"CartPoleScaling expects CartPole's 4 observation features, got {n_features}")
        super().__init__(n_features)

    def forward(self, obs: th.Tensor) -> th.Tensor:
        x = (obs[:, 0].clamp(-self.X_LIMIT, self.X_LIMIT) / self.X_LIMIT + 1.0) * math.pi
        theta = (obs[:, 2].clamp(-self.THETA_LIMIT, self.THETA_LIMIT) / self.THETA_LIMIT + 1.0) * math.pi
        return th.stack([x, th.atan(obs[:, 1]), theta, th.atan(obs[:, 3])], dim=1)


class FittedScaling(AngleScaling):
    """The default: each feature's data range, fitted on the buffer, spread over ``[-angle, angle]`` (``pi/2`` by
    default), values beyond it drawn smoothly toward ``+-pi`` without reaching it:
    ``2 arctan(tan(angle / 2) (x - mid) / half)`` with ``mid`` and ``half`` the centre and half-width of the range.

    The map is strictly increasing on all reals and its values lie in ``(-pi, pi)``, an interval shorter than ``2 pi``,
    so no two distinct values of a feature give the same rotation (``Rx(-pi)`` and ``Rx(pi)`` differ only by a
    global phase), inside the data range or outside it, where an agent acting offline meets states its data never
    had (nothing is clipped). A constant feature gets a half-width of 1. The fitted range lives in the module's
    buffers and is saved with the model.

    :param n_features: number of features
    :param angle: the angle of the data range's ends (``0 < angle < pi``)
    """

    range_low: th.Tensor
    range_high: th.Tensor
    scale: th.Tensor
    offset: th.Tensor
    fitted: th.Tensor

    def __init__(self, n_features: int, angle: float = 0.5 * math.pi):
        super().__init__(n_features)
        if not 0.0 < angle < math.pi:
            raise ValueError(f"angle must lie in (0, pi): the map's values must stay inside (-pi, pi), got {angle}")
        self.angle = float(angle)
        self.register_buffer("range_low", th.zeros(n_features))
        self.register_buffer("range_high", th.ones(n_features))
        self.register_buffer("scale", th.ones(n_features))  # angle = 2 arctan(obs * scale + offset)
        self.register_buffer("offset", th.zeros(n_features))
        self.register_buffer("fitted", th.zeros(()))

    @property
    def is_fitted(self) -> bool:
        return bool(self.fitted.item() != 0)

    def fit(self, observations: np.ndarray | th.Tensor) -> None:
        obs = th.as_tensor(np.asarray(observations), dtype=th.float64).reshape(-1, self.n_features)
        if obs.shape[0] == 0:
            raise ValueError("Cannot fit the angle scaling on an empty set of observations")
        lo, hi = obs.min(dim=0).values, obs.max(dim=0).values
        half = 0.5 * (hi - lo)
        half = th.where(half > 0, half, th.ones_like(half))
        mid = 0.5 * (hi + lo)
        self.range_low.copy_(mid - half)
        self.range_high.copy_(mid + half)
        scale = math.tan(0.5 * self.angle) / half
        self.scale.copy_(scale)
        self.offset.copy_(-mid * scale)
        self.fitted.fill_(1.0)

    def forward(self, obs: th.Tensor) -> th.Tensor:
        if not self.is_fitted:
            raise RuntimeError("The angle scaling was never fitted: call .fit(observations) (BCQQ does it on its buffer)")
        return 2.0 * th.atan(th.addcmul(self.offset, obs, self.scale))


class MinMaxScaling(AngleScaling):
    """Min-max scaling fitted on the buffer to ``[low, high]`` (the paper's algorithm box: ``[-pi, pi]``); inputs
    outside the fitted range are clipped to it.

    Note that ``Rx(-pi)`` and ``Rx(pi)`` differ only by a global phase: with the default target range the smallest
    and the largest value of a feature give the same circuit. ``low=-pi/2, high=pi/2`` avoids that; the default
    scaling (:class:`FittedScaling`) never wraps.
    """

    data_min: th.Tensor
    data_max: th.Tensor
    fitted: th.Tensor

    def __init__(self, n_features: int, low: float = -math.pi, high: float = math.pi):
        super().__init__(n_features)
        if not high > low:
            raise ValueError(f"MinMaxScaling needs high > low, got low={low}, high={high}")
        self.low, self.high = float(low), float(high)
        self.register_buffer("data_min", th.zeros(n_features))
        self.register_buffer("data_max", th.ones(n_features))
        self.register_buffer("fitted", th.zeros(()))

    @property
    def is_fitted(self) -> bool:
        return bool(self.fitted.item() != 0)

    def fit(self, observations: np.ndarray | th.Tensor) -> None:
        obs = th.as_tensor(np.asarray(observations), dtype=self.data_min.dtype).reshape(-1, self.n_features)
        if obs.shape[0] == 0:
            raise ValueError("Cannot fit MinMaxScaling on an empty set of observations")
        self.data_min.copy_(obs.min(dim=0).values)
        self.data_max.copy_(obs.max(dim=0).values)
        self.fitted.fill_(1.0)

    def forward(self, obs: th.Tensor) -> th.Tensor:
        if not self.is_fitted:
            raise RuntimeError("MinMaxScaling was never fitted: call .fit(observations) (BCQQ does it on its buffer)")
        span = (self.data_max - self.data_min).clamp_min(1e-8)
        unit = ((obs - self.data_min) / span).clamp(0.0, 1.0)
        return self.low + (self.high - self.low) * unit


SCALINGS: dict[str, type[AngleScaling]] = {
    "fitted": FittedScaling,
    "identity": IdentityScaling,
    "arctan": ArctanScaling,
    "cartpole": CartPoleScaling,
    "minmax": MinMaxScaling,
}


def make_scaling(name: str | AngleScaling, n_features: int) -> AngleScaling:
    """Scaling by name (``fitted``, ``identity``, ``arctan``, ``cartpole``, ``minmax``), or a copy of an instance: each
    network gets its own, so that a scaling with trainable parameters is trained with its network alone (the target
    network's copy follows by the polyak update, and freezing the target freezes only its copy)."""
    if isinstance(name, AngleScaling):
        if name.n_features != n_features:
            raise ValueError(
                f"The angle scaling {type(name).__name__} was made for {name.n_features} features; the observations "
                f"have {n_features}"
            )
        return copy.deepcopy(name)
    if name not in SCALINGS:
        raise ValueError(f"Unknown angle scaling {name!r}; use one of {sorted(SCALINGS)} or an AngleScaling instance")
    return SCALINGS[name](n_features)
