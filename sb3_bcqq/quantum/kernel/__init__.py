"""Gate list -> compiled plan -> torch simulation, by one of two paths.

* :mod:`~sb3_bcqq.quantum.kernel.plan`: the :class:`KernelPlan` (segments, readout, idle weights) and
  :func:`choose_path`, the one place that decides which path simulates a circuit;
* :mod:`~sb3_bcqq.quantum.kernel.fused`: dense unitaries per segment, a hand-written backward (few qubits);
* :mod:`~sb3_bcqq.quantum.kernel.statevector`: gates applied to the state vector in fused stages (more qubits);
* :mod:`~sb3_bcqq.quantum.kernel.autograd`: what both share with autograd and ``torch.func``.

:class:`CircuitKernel` is what the rest of the package uses: it compiles the plan, builds the chosen path and
forwards to it. Both paths take weights with leading parameter-set dimensions ``(P, n_weights)`` (several circuits on
the same inputs in one call, forward and backward) and give the same values to round-off.
"""

from __future__ import annotations

from typing import Any

import torch as th

from sb3_bcqq.quantum.circuit import Circuit
from sb3_bcqq.quantum.kernel.fused import DenseOp, DiagonalOp, FusedPath
from sb3_bcqq.quantum.kernel.plan import FUSED_MAX_QUBITS, PATHS, KernelPlan, Segment, choose_path
from sb3_bcqq.quantum.kernel.statevector import StageOp, StatevectorPath

__all__ = [
    "FUSED_MAX_QUBITS",
    "PATHS",
    "CircuitKernel",
    "DenseOp",
    "DiagonalOp",
    "FusedPath",
    "KernelPlan",
    "Segment",
    "StageOp",
    "StatevectorPath",
    "choose_path",
]


class CircuitKernel:
    """Compiled simulator of a :class:`~sb3_bcqq.quantum.circuit.Circuit`: exact expectation values with gradients,
    outcome probabilities, and the per-segment operators the density-matrix kernel applies.

    :param circuit: the gate list to compile
    :param path: ``"fused"``, ``"statevector"`` or ``None`` (:func:`~sb3_bcqq.quantum.kernel.plan.choose_path`)
    """

    def __init__(self, circuit: Circuit, path: str | None = None):
        self.plan = KernelPlan(circuit, path or "")
        self.path: FusedPath | StatevectorPath = (
            FusedPath(self.plan) if self.plan.path == "fused" else StatevectorPath(self.plan)
        )
        self.circuit = circuit
        self.n_qubits, self.dim = circuit.n_qubits, 2**circuit.n_qubits
        self.n_weights, self.n_features = circuit.n_weights, circuit.n_features
        self.idle_weights = self.plan.idle_weights

    @property
    def path_name(self) -> str:
        """``"fused"`` or ``"statevector"``."""
        return self.plan.path

    def expectations(self, angles: th.Tensor, weights: th.Tensor, single_set: bool = False) -> th.Tensor:
        """Exact expectation values ``(..., B, n_obs)``, differentiable in the angles and the weights.

        :param angles: input angles ``(B, n_features)``
        :param weights: ``(..., n_weights)`` (leading dimensions are parameter sets), or with ``single_set`` one
            parameter set in any shape (e.g. a VQC's ``(n_layers, n_qubits, 2)``; the gradient keeps the shape)
        :param single_set: see ``weights``
        :return: ``(..., B, n_obs)``, or ``(B, n_obs)`` with ``single_set``
        """
        return self.path.expectations(angles, weights, single_set=single_set)

    def expectations_with_next(
        self, angles: th.Tensor, weights: th.Tensor, next_angles: th.Tensor, extra_weights: th.Tensor
    ) -> tuple[th.Tensor, th.Tensor]:
        """A training step's two evaluations: the sets ``weights`` ``(P, n_weights)`` on ``angles`` ``(B, n_features)``,
        differentiable, ``(P, B, n_obs)``; and without gradient the same sets followed by ``extra_weights``
        ``(E, n_weights)`` on ``next_angles`` ``(B', n_features)``, ``(P + E, B', n_obs)``. The statevector path shares
        the weight-only work of ``weights`` between them; the fused path makes two calls."""
        if isinstance(self.path, StatevectorPath):
            return self.path.expectations_with_next(angles, weights, next_angles, extra_weights)
        values = self.path.expectations(angles, weights)
        with th.no_grad():
            next_values = self.path.expectations(next_angles, th.cat([weights.detach(), extra_weights]))
        return values, next_values

    def statevector(self, angles: th.Tensor, weights: th.Tensor) -> th.Tensor:
        """The final state ``(..., B, D)`` in the computational basis (no gradient)."""
        with th.no_grad():
            psi = self.path.statevector(angles, weights)
        return psi[0] if isinstance(psi, tuple) else psi

    def prepare(self, weights: th.Tensor) -> Any:
        """The weight-dependent part of a no-gradient evaluation, for :meth:`probabilities` to reuse."""
        return self.path.prepare(weights)

    def probabilities(self, angles: th.Tensor, weights: th.Tensor, prepared: Any = None) -> th.Tensor:
        """Exact outcome probabilities ``(..., B, D)`` (no gradient); ``prepared``: :meth:`prepare` of ``weights``."""
        if isinstance(self.path, FusedPath):
            return self.path.probabilities(angles, weights, mats=prepared)
        return self.path.probabilities(angles, weights, prepared=prepared)

    def signs(self, like: th.Tensor) -> th.Tensor:
        """``(D, n_obs)`` eigenvalues of the observables on the basis states (dtype and device of ``like``)."""
        return self.path.signs(like)

    def initial_state(self, dtype: th.dtype, device: th.device) -> th.Tensor:
        """The state ``(D,)`` the segment operators start from."""
        return self.path.initial_state(dtype, device)

    def segment_operators(self, angles: th.Tensor, weights: th.Tensor) -> list[list[Any]]:
        """Per segment of :attr:`plan` (``plan.segments``), the operators that evolve a density matrix through it
        (each with ``on_density(rho)``), for one parameter set ``(n_weights,)``."""
        ops = self.path.segment_operators(angles, weights)
        return [[op] if isinstance(op, (DiagonalOp, DenseOp)) else list(op) for op in ops]
