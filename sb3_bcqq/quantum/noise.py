"""Noisy simulation of the gate list with density matrices (tiny at 4 qubits), and zero-noise extrapolation.

Noise model (segment level): the circuit runs as the segments of its kernel plan (maximal runs of encoding gates and
of the other gates); after every segment each qubit it touched gets a depolarizing channel, and each pair of qubits
joined by a two-qubit gate in it gets a two-qubit depolarizing channel. A depolarizing channel of parameter
``lam`` on qubits ``S`` is ``rho -> (1 - lam) rho + lam Tr_S(rho) (x) I_S / 2^|S|`` (Qiskit's
``depolarizing_error(lam, |S|)``). Depolarizing channels commute with single-qubit unitaries on their qubits, so the
only simplification against gate-by-gate noise is where the two-qubit noise sits inside an entangling layer.
Measurement: each qubit's outcome is flipped by the readout confusion matrix ``[[1 - p01, p10], [p01, 1 - p10]]``
(``p01``: read 1 given 0).

Zero-noise extrapolation here scales the gate noise (``lam -> c lam``, readout unchanged) and extrapolates the
expectation values to ``c = 0`` with Richardson's formula; on hardware the scaling is done by gate folding instead
(:mod:`sb3_bcqq.hardware`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import torch as th

from sb3_bcqq.quantum.budget import check_qubit_budget
from sb3_bcqq.quantum.circuit import Circuit
from sb3_bcqq.quantum.kernel import CircuitKernel


def _is_probability(value: Any) -> bool:
    """A real number in ``[0, 1]`` (Python or numpy; not a bool, not NaN)."""
    number = isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool)
    return number and 0.0 <= value <= 1.0


@dataclass(frozen=True)
class NoiseModel:
    """Depolarizing and readout noise.

    :param depolarizing_1q: parameter of the single-qubit depolarizing channel after every step, on every qubit it acts on
    :param depolarizing_2q: parameter of the two-qubit depolarizing channel on every entangled pair of a block
    :param readout: symmetric readout flip probability, or ``(p01, p10)``
    """

    depolarizing_1q: float = 0.0
    depolarizing_2q: float = 0.0
    readout: float | tuple[float, float] = 0.0

    def __post_init__(self) -> None:
        for name in ("depolarizing_1q", "depolarizing_2q"):
            if not _is_probability(getattr(self, name)):
                raise ValueError(f"{name} must be a number in [0, 1], got {getattr(self, name)!r}")
        readout: Any = self.readout  # a number or a pair, as given
        pair = isinstance(readout, (tuple, list)) and len(readout) == 2
        if not (all(map(_is_probability, readout)) if pair else _is_probability(readout)):
            raise ValueError(
                f"readout must be a flip probability in [0, 1] or a pair of them (p01, p10), got {self.readout!r}"
            )
        if pair:
            object.__setattr__(self, "readout", tuple(readout))  # hashable, as a frozen dataclass is

    @property
    def readout_pair(self) -> tuple[float, float]:
        if not isinstance(self.readout, tuple):
            return float(self.readout), float(self.readout)
        p01, p10 = self.readout
        return float(p01), float(p10)

    def scaled(self, factor: float) -> NoiseModel:
        """The gate noise multiplied by ``factor`` (capped at 1), readout unchanged: the knob of zero-noise
        extrapolation."""
        if factor < 0:
            raise ValueError(f"noise scale factor must be >= 0, got {factor}")
        return replace(
            self,
            depolarizing_1q=min(1.0, self.depolarizing_1q * factor),
            depolarizing_2q=min(1.0, self.depolarizing_2q * factor),
        )


def depolarize(rho: th.Tensor, wires: tuple[int, ...], lam: float, n_qubits: int) -> th.Tensor:
    """``(1 - lam) rho + lam Tr_S(rho) (x) I_S / 2^|S|`` on density matrices ``(B, D, D)``."""
    if lam == 0.0:
        return rho
    batch, n = rho.shape[0], n_qubits
    rest = [k for k in range(n) if k not in wires]
    perm = [0] + [1 + k for k in rest] + [1 + n + k for k in rest] + [1 + k for k in wires] + [1 + n + k for k in wires]
    inverse = np.argsort(perm).tolist()
    d_s, d_r = 2 ** len(wires), 2 ** len(rest)
    t = rho.reshape(batch, *([2] * (2 * n))).permute(perm).reshape(batch, d_r, d_r, d_s, d_s)
    traced = th.diagonal(t, dim1=-2, dim2=-1).sum(-1)
    eye = th.eye(d_s, dtype=rho.dtype, device=rho.device) / d_s
    mixed = (1.0 - lam) * t + lam * traced[..., None, None] * eye
    return mixed.reshape(batch, *([2] * (2 * n))).permute(inverse).reshape(batch, 2**n, 2**n)


class DensityMatrixKernel:
    """Density-matrix simulation of a :class:`~sb3_bcqq.quantum.circuit.Circuit` under a :class:`NoiseModel`, through
    the statevector kernel's public plan (:class:`~sb3_bcqq.quantum.kernel.CircuitKernel`): its segments and, per
    segment, the operators of whichever path it chose (dense unitaries and diagonals, or fused stages). Plain autograd
    ops: differentiable, so noisy training works too.

    :param circuit: the gate list
    :param noise: the noise model
    :param kernel: the circuit's compiled statevector kernel, if one exists already (a VQC passes its own)
    """

    def __init__(self, circuit: Circuit, noise: NoiseModel, kernel: CircuitKernel | None = None):
        check_qubit_budget(circuit.n_qubits, density_matrix=True)
        self.circuit, self.noise = circuit, noise
        self.kernel = CircuitKernel(circuit) if kernel is None else kernel
        self.n_qubits, self.dim = circuit.n_qubits, 2**circuit.n_qubits

    def density_matrix(self, angles: th.Tensor, weights: th.Tensor, noise: NoiseModel | None = None) -> th.Tensor:
        """Final state ``(B, D, D)`` in the computational basis."""
        noise = self.noise if noise is None else noise
        if weights.dim() != 1:
            raise ValueError("The density-matrix kernel takes one parameter set (weights of shape (n_weights,))")
        start = self.kernel.initial_state(weights.dtype, weights.device)
        rho = (start[:, None] * start.conj()[None, :]).expand(angles.shape[0], self.dim, self.dim)
        segments = self.kernel.plan.segments
        for segment, operators in zip(segments, self.kernel.segment_operators(angles, weights), strict=True):
            for op in operators:
                rho = op.on_density(rho)
            for w in segment.wires:
                rho = depolarize(rho, (w,), noise.depolarizing_1q, self.n_qubits)
            for pair in segment.pairs:
                rho = depolarize(rho, pair, noise.depolarizing_2q, self.n_qubits)
        return rho

    def probabilities(self, angles: th.Tensor, weights: th.Tensor, noise: NoiseModel | None = None) -> th.Tensor:
        """Measured outcome probabilities ``(B, D)``, readout error included."""
        noise = self.noise if noise is None else noise
        probs = th.diagonal(self.density_matrix(angles, weights, noise), dim1=-2, dim2=-1).real
        p01, p10 = noise.readout_pair
        if p01 or p10:
            confusion = th.tensor([[1 - p01, p10], [p01, 1 - p10]], dtype=probs.dtype, device=probs.device)
            n = self.n_qubits
            t = probs.reshape(-1, *([2] * n))
            for k in range(n):
                t = th.movedim(th.tensordot(t, confusion, dims=([k + 1], [1])), -1, k + 1)
            probs = t.reshape(-1, self.dim)
        return probs

    def expectations(self, angles: th.Tensor, weights: th.Tensor, noise: NoiseModel | None = None) -> th.Tensor:
        """Noisy ``<O>`` ``(B, n_obs)``."""
        return self.probabilities(angles, weights, noise) @ self.kernel.signs(weights)


def richardson_extrapolate(scales: Sequence[float] | np.ndarray, values: Any) -> Any:
    """Richardson extrapolation to zero noise: ``sum_i gamma_i E(c_i)`` with
    ``gamma_i = prod_{j != i} c_j / (c_j - c_i)`` (exact for a polynomial of degree ``len(scales) - 1`` in ``c``).

    :param scales: distinct noise scale factors ``c_i``
    :param values: ``E(c_i)`` stacked on the first dimension
    """
    c = np.asarray(scales, dtype=np.float64)
    if len(set(c.tolist())) != len(c) or len(c) < 2:
        raise ValueError(f"Richardson extrapolation needs two or more scale factors, each given once, got {c.tolist()}")
    gammas = [math.prod(c[j] / (c[j] - c[i]) for j in range(len(c)) if j != i) for i in range(len(c))]
    if isinstance(values, th.Tensor):
        return sum(g * values[i] for i, g in enumerate(gammas))
    return sum(g * np.asarray(values)[i] for i, g in enumerate(gammas))


def zne_expectations(
    kernel: DensityMatrixKernel, angles: th.Tensor, weights: th.Tensor, scales: tuple[float, ...] = (1.0, 2.0, 3.0)
) -> th.Tensor:
    """Zero-noise-extrapolated ``<O>``: the circuit at gate noise ``c * lam`` for each scale ``c``, Richardson to 0."""
    values = th.stack([kernel.expectations(angles, weights, kernel.noise.scaled(c)) for c in scales])
    return richardson_extrapolate(scales, values)
