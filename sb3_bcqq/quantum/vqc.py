"""The ``VQC`` torch module: the paper's circuit with trainable output weights and a choice of gradient estimator."""

from __future__ import annotations

import math
import numbers
from typing import Any

import torch as th
from torch import nn

from sb3_bcqq.quantum.budget import check_qubit_budget
from sb3_bcqq.quantum.circuit import Circuit, build_circuit
from sb3_bcqq.quantum.estimators import parameter_shift_jacobian, sample_expectations, spsa_gradient
from sb3_bcqq.quantum.kernel import CircuitKernel
from sb3_bcqq.quantum.kernel.autograd import check_first_order
from sb3_bcqq.quantum.noise import DensityMatrixKernel, NoiseModel, richardson_extrapolate

GRADIENT_METHODS = ("backprop", "parameter-shift", "spsa")
OUTPUT_SCALINGS = ("per_output", "shared", "none")


class VQC(nn.Module):
    """Variational quantum circuit with data re-uploading, simulated exactly in torch.

    ``vqc(angles)`` maps ``(B, n_qubits)`` rotation angles (radians) to ``(B, n_outputs)`` values
    ``output_weights * <O_a>``. Per layer: ``Rx(angle)`` on every qubit (feature ``(k - l) mod n`` on qubit ``k`` for
    ``"cyclic"``, feature ``k`` for ``"standard"``, layer 0 only for ``"none"``), ``Ry(weights[l, k, 0])`` and
    ``Rz(weights[l, k, 1])`` on every qubit, CZ on the nearest-neighbour chain (or ring).

    :param n_qubits: number of qubits
    :param n_layers: number of layers
    :param n_outputs: number of outputs (actions)
    :param encoding: ``"cyclic"``, ``"standard"`` or ``"none"`` re-uploading
    :param entanglement: ``"chain"`` or ``"ring"`` of CZ gates
    :param observables: Z-strings (``"ZZII"``, character k is qubit k), wire tuples or wires, one per output; ``None`` for
        the default rule (:func:`~sb3_bcqq.quantum.circuit.default_observables`: Z0Z1, Z2Z3 for 4 qubits, 2 outputs)
    :param output_scaling: ``"per_output"`` (one trainable weight per output, the paper's 40 + 2 = 42 parameters),
        ``"shared"`` (one trainable scale, the authors' code: 41) or ``"none"``
    :param shots: ``None`` for exact expectations, else the number of measurements per circuit
    :param gradient_method: ``"backprop"`` (exact, autograd), ``"parameter-shift"`` or ``"spsa"``
    :param spsa_epsilon: SPSA perturbation size
    :param spsa_directions: number of random SPSA directions averaged per gradient
    :param generator: random generator for shots and SPSA directions (``None``: torch's global one, seeded by SB3)
    :param noise: a :class:`~sb3_bcqq.quantum.noise.NoiseModel` to simulate with density matrices (``None``: ideal)
    :param zne_scales: with ``noise``, estimate every value by zero-noise extrapolation over these noise scale
        factors (e.g. ``(1, 2, 3)``; each scaled circuit sampled with ``shots`` when given)
    :param n_inputs: number of input angles (default ``n_qubits``); with more inputs than qubits the ``"cyclic"``
        encoding spreads them over the layers (:func:`~sb3_bcqq.quantum.circuit.layer_feature_map`)
    :param path: the simulation path, ``"fused"`` or ``"statevector"``; ``None`` lets
        :func:`~sb3_bcqq.quantum.kernel.choose_path` decide by the number of qubits

    A circuit too large to simulate (:func:`~sb3_bcqq.quantum.budget.check_qubit_budget`) is refused before anything
    is built.
    """

    def __init__(
        self,
        n_qubits: int = 4,
        n_layers: int = 5,
        n_outputs: int = 2,
        encoding: str = "cyclic",
        entanglement: str = "chain",
        observables: list | tuple | None = None,
        output_scaling: str = "per_output",
        shots: int | None = None,
        gradient_method: str = "backprop",
        spsa_epsilon: float = 0.1,
        spsa_directions: int = 32,
        generator: th.Generator | None = None,
        noise: NoiseModel | None = None,
        zne_scales: tuple[float, ...] | None = None,
        n_inputs: int | None = None,
        path: str | None = None,
    ):
        super().__init__()
        check_qubit_budget(int(n_qubits), density_matrix=noise is not None)
        if gradient_method not in GRADIENT_METHODS:
            raise ValueError(f"gradient_method must be one of {GRADIENT_METHODS}, got {gradient_method!r}")
        if output_scaling not in OUTPUT_SCALINGS:
            raise ValueError(f"output_scaling must be one of {OUTPUT_SCALINGS}, got {output_scaling!r}")
        self.circuit: Circuit = build_circuit(n_qubits, n_layers, n_outputs, encoding, entanglement, observables, n_inputs)
        self.kernel = CircuitKernel(self.circuit, path)
        self.set_estimator(shots=shots, noise=noise, zne_scales=zne_scales)
        self.n_qubits, self.n_layers, self.n_outputs = n_qubits, n_layers, n_outputs
        self.n_inputs = self.circuit.n_features
        self.encoding, self.entanglement, self.output_scaling = encoding, entanglement, output_scaling
        self.gradient_method = gradient_method
        epsilon: Any = spsa_epsilon  # whatever was passed, before it is known to be a number
        if isinstance(epsilon, bool) or not isinstance(epsilon, numbers.Real) or not float(epsilon) > 0:
            raise ValueError(f"spsa_epsilon must be a number > 0 (the perturbation size), got {spsa_epsilon!r}")
        if isinstance(spsa_directions, bool) or int(spsa_directions) != spsa_directions or spsa_directions < 1:
            raise ValueError(f"spsa_directions must be a positive integer, got {spsa_directions!r}")
        self.spsa_epsilon, self.spsa_directions = float(spsa_epsilon), int(spsa_directions)
        self.generator = generator
        self.weights = nn.Parameter(th.rand(n_layers, n_qubits, 2) * math.pi)
        if output_scaling == "none":
            self.output_weights = None
        else:
            self.output_weights = nn.Parameter(th.ones(n_outputs if output_scaling == "per_output" else 1))

    def set_estimator(
        self,
        shots: int | None = None,
        noise: NoiseModel | None = None,
        zne_scales: tuple[float, ...] | None = None,
        backend_estimator=None,
    ) -> None:
        """Change how values are estimated (e.g. to evaluate a trained model realistically): exact (no arguments),
        ``shots`` on this simulator, a ``noise`` model (with ``zne_scales`` for zero-noise extrapolation), or a
        ``backend_estimator`` (:class:`~sb3_bcqq.hardware.backends.BackendEstimator`: a Qiskit backend)."""
        if shots is not None and (isinstance(shots, bool) or not float(shots).is_integer() or int(shots) < 1):
            raise ValueError(f"shots must be None (exact) or a positive integer, got {shots!r}")
        if noise is not None and not isinstance(noise, NoiseModel):
            raise TypeError(
                f"noise must be a NoiseModel, e.g. NoiseModel(depolarizing_1q=0.01, depolarizing_2q=0.02), got {noise!r}"
            )
        if zne_scales is not None:
            if noise is None:
                raise ValueError("zne_scales extrapolates noisy values to zero noise: give a noise= model as well")
            scales = [float(c) for c in zne_scales]
            if len(scales) < 2 or len(set(scales)) != len(scales) or min(scales) < 1:
                raise ValueError(
                    "zne_scales must be two or more noise amplifications, each given once and >= 1 (1: the noise as it "
                    f"is), got {list(zne_scales)}"
                )
        if noise is not None:
            check_qubit_budget(self.circuit.n_qubits, density_matrix=True)
        if backend_estimator is not None:
            if not callable(backend_estimator):
                raise TypeError(
                    "backend_estimator must be called as estimator(vqc, angles, weights) -> values, e.g. "
                    f"sb3_bcqq.hardware.BackendEstimator(backend), got {backend_estimator!r}"
                )
            check = getattr(backend_estimator, "check_circuit", None)
            if check is not None:
                check(self)
        self.shots = None if shots is None else int(shots)
        self.noise = noise
        self.zne_scales = None if zne_scales is None else tuple(float(c) for c in zne_scales)
        self.noisy_kernel = None if noise is None else DensityMatrixKernel(self.circuit, noise, kernel=self.kernel)
        self.backend_estimator = backend_estimator

    def extra_repr(self) -> str:
        return (
            f"n_qubits={self.n_qubits}, n_layers={self.n_layers}, n_outputs={self.n_outputs}, encoding={self.encoding!r}, "
            f"gradient_method={self.gradient_method!r}, shots={self.shots}"
        )

    # ------------------------------------------------------------------ evaluation
    def estimate(self, angles: th.Tensor, weights: th.Tensor) -> th.Tensor:
        """Raw ``<O_a>`` (no output weights, no gradient) for flattened ``weights`` ``(..., n_weights)``: exact, or
        from ``shots`` samples."""
        if self.backend_estimator is not None:
            sets = weights.reshape(-1, weights.shape[-1])
            out = th.stack([self.backend_estimator(self, angles, w) for w in sets])
            return out.reshape(*weights.shape[:-1], *out.shape[1:])
        if self.noisy_kernel is not None:
            return self._noisy_estimate(angles, weights)
        prepared = self._cached_preparation(weights)
        if self.shots is None:
            with th.no_grad():
                if prepared is None:
                    return self.kernel.expectations(angles, weights)
                return self.kernel.probabilities(angles, weights, prepared) @ self.kernel.signs(weights)
        probs = self.kernel.probabilities(angles, weights, prepared)
        return sample_expectations(probs, self.kernel.signs(weights), self.shots, self.generator)

    def _noisy_estimate(self, angles: th.Tensor, weights: th.Tensor) -> th.Tensor:
        """Noisy ``<O>`` from density matrices, optionally sampled and zero-noise extrapolated (no gradient)."""
        assert self.noisy_kernel is not None and self.noise is not None
        sets = weights.reshape(-1, weights.shape[-1])
        signs = self.kernel.signs(weights)
        scales = self.zne_scales or (1.0,)
        rows = []
        with th.no_grad():
            for w in sets:
                values = []
                for c in scales:
                    probs = self.noisy_kernel.probabilities(angles, w, self.noise.scaled(c))
                    if self.shots is None:
                        values.append(probs @ signs)
                    else:
                        values.append(sample_expectations(probs, signs, self.shots, self.generator))
                rows.append(values[0] if self.zne_scales is None else richardson_extrapolate(scales, th.stack(values)))
        out = th.stack(rows)
        return out.reshape(*weights.shape[:-1], *out.shape[1:])

    def _cached_preparation(self, weights: th.Tensor) -> Any:
        """The kernel's weight-dependent part (:meth:`~sb3_bcqq.quantum.kernel.CircuitKernel.prepare`: the dense
        unitaries, or the stages' weight-side matrices) for the module's own current weights, rebuilt only when the
        weights change (an optimizer step, a target update, ``load_state_dict``, any change): evaluation, acting and a
        frozen target pay for the state evolution only. ``None`` for other weights (perturbed or shifted sets)."""
        own = self.weights
        if th._C._are_functorch_transforms_active() or weights.dim() != 1 or weights.data_ptr() != own.data_ptr():
            return None
        cached = self.__dict__.get("_unitary_cache")
        if (
            cached is None
            or cached[0].dtype != weights.dtype
            or cached[0].device != weights.device
            or not th.equal(cached[0], weights)
        ):  # compared by value: a change through .data does not bump the version counter
            with th.no_grad():
                cached = (weights.detach().clone(), self.kernel.prepare(weights.detach()))
            self.__dict__["_unitary_cache"] = cached
        return cached[1]

    def expectations(self, angles: th.Tensor) -> th.Tensor:
        """``<O_a>`` ``(B, n_outputs)`` with the gradient of ``gradient_method`` (no output weights)."""
        needs_grad = th.is_grad_enabled() and (self.weights.requires_grad or angles.requires_grad)
        if needs_grad and self.exact_backprop:
            return self.kernel.expectations(angles, self.weights, single_set=True)  # no reshape node in the graph
        weights = self.weights.reshape(-1)
        if not needs_grad:
            return self.estimate(angles, weights)
        if self.gradient_method == "backprop":
            if self.noisy_kernel is not None and self.shots is None and self.zne_scales is None:
                return self.noisy_kernel.expectations(angles, weights)  # plain autograd through the noisy channel
            if self.shots is not None or self.zne_scales is not None or self.backend_estimator is not None:
                raise ValueError(
                    "Backpropagation needs exact expectations; with shots, zne_scales or a backend_estimator use "
                    "gradient_method='parameter-shift' or 'spsa'"
                )
            return self.kernel.expectations(angles, weights)
        if angles.requires_grad:
            raise ValueError(
                f"gradient_method={self.gradient_method!r} differentiates the circuit weights only; detach the input "
                "angles or use gradient_method='backprop'"
            )
        return _EstimatedExpectation.apply(angles, weights, self)

    def forward(self, angles: th.Tensor) -> th.Tensor:
        values = self.expectations(angles)
        return values if self.output_weights is None else values * self.output_weights

    def forward_batched(self, angles: th.Tensor, weights: th.Tensor, output_weights: th.Tensor | None = None) -> th.Tensor:
        """Evaluate ``P`` parameter sets ``(P, n_weights)`` on the same inputs in one call: ``(P, B, n_outputs)``
        (no gradient; used for SPSA on a loss)."""
        values = self.estimate(angles, weights)
        scale = self.output_weights if output_weights is None else output_weights
        return values if scale is None else values * (scale if scale.dim() < 2 else scale[:, None, :])

    @property
    def exact_estimates(self) -> bool:
        """Values are exact expectations on this simulator (no shots, noise or backend): what :func:`joint_estimate`
        needs."""
        return self.shots is None and self.noise is None and self.backend_estimator is None

    @property
    def exact_backprop(self) -> bool:
        """Exact expectations differentiated by backprop (the default estimator): what :func:`joint_forward` needs."""
        return self.gradient_method == "backprop" and self.exact_estimates


def joint_forward(vqcs: list[VQC], angles: th.Tensor) -> list[th.Tensor]:
    """``vqc(angles)`` of several VQCs of one circuit in a single kernel call, differentiable in each one's weights
    (the kernel's cost is per call, not per parameter set: three networks cost about 1.5x one). Every VQC must be
    :attr:`~VQC.exact_backprop` with the same circuit; raises ``ValueError`` otherwise."""
    _check_joint(vqcs)
    raw = vqcs[0].kernel.expectations(angles, th.stack([vqc.weights.reshape(-1) for vqc in vqcs]))
    return _scaled(vqcs, raw)


def joint_forward_with_next(
    vqcs: list[VQC], angles: th.Tensor, next_angles: th.Tensor, n_differentiable: int
) -> tuple[list[th.Tensor], list[th.Tensor]]:
    """A training step's values in two kernel calls: ``vqc(angles)`` of the first ``n_differentiable`` VQCs,
    differentiable in their weights, and ``vqc(next_angles)`` of all, without gradient. The calls share the
    weight-only work of the first VQCs where the kernel's path allows (the statevector path). Same requirements as
    :func:`joint_forward`."""
    _check_joint(vqcs)
    if not 0 < n_differentiable < len(vqcs):
        raise ValueError(f"n_differentiable must be between 1 and {len(vqcs) - 1}, got {n_differentiable}")
    weights = th.stack([vqc.weights.reshape(-1) for vqc in vqcs[:n_differentiable]])
    extra = th.stack([vqc.weights.detach().reshape(-1) for vqc in vqcs[n_differentiable:]])
    raw, raw_next = vqcs[0].kernel.expectations_with_next(angles, weights, next_angles, extra)
    values = _scaled(vqcs[:n_differentiable], raw)
    with th.no_grad():
        return values, _scaled(vqcs, raw_next)


def joint_estimate(vqcs: list[VQC], angles: th.Tensor) -> list[th.Tensor]:
    """``vqc(angles)`` of several VQCs of one circuit in a single kernel call without a gradient in the circuit weights
    (loss-level SPSA estimates it from perturbed circuits): each one's :meth:`VQC.estimate` of its own weights, the
    same values, times its output weights, differentiable in those. Every VQC must have :attr:`~VQC.exact_estimates`
    and the same circuit; raises ``ValueError`` otherwise."""
    _check_joint(vqcs, exact_backprop=False)
    kernel = vqcs[0].kernel
    with th.no_grad():
        weights = th.stack([vqc.weights.detach().reshape(-1) for vqc in vqcs])
        raw = kernel.probabilities(angles, weights) @ kernel.signs(weights)  # the readout of estimate's own-weights path
    return _scaled(vqcs, raw)


def _check_joint(vqcs: list[VQC], exact_backprop: bool = True) -> None:
    first = vqcs[0]
    for vqc in vqcs:
        if not _same_circuit(first, vqc):
            raise ValueError("a joint evaluation needs VQCs of one circuit")
        if exact_backprop and not vqc.exact_backprop:
            raise ValueError("joint_forward needs VQCs with exact backprop gradients (no shots, noise or backend)")
        if not exact_backprop and not vqc.exact_estimates:
            raise ValueError("joint_estimate needs VQCs with exact estimates (no shots, noise or backend)")


def _same_circuit(a: VQC, b: VQC) -> bool:
    """``a.circuit == b.circuit``, remembered on ``a`` for the circuit objects found equal (circuits are frozen: a
    training step's check then costs no gate-by-gate comparison)."""
    if a.circuit is b.circuit:
        return True
    known = a.__dict__.setdefault("_equal_circuits", [])
    if any(x is a.circuit and y is b.circuit for x, y in known):
        return True
    if a.circuit != b.circuit:
        return False
    known.append((a.circuit, b.circuit))
    return True


def _scaled(vqcs: list[VQC], raw: th.Tensor) -> list[th.Tensor]:
    """Each VQC's expectations ``raw[i]`` times its output weights."""
    return [
        values if vqc.output_weights is None else values * vqc.output_weights
        for vqc, values in zip(vqcs, raw.unbind(0), strict=True)
    ]


class _EstimatedExpectation(th.autograd.Function):
    """Forward: the circuit's estimate; backward: parameter-shift or SPSA on the weights."""

    @staticmethod
    def forward(ctx, angles, weights, vqc):
        ctx.vqc = vqc
        ctx.save_for_backward(angles, weights)
        return vqc.estimate(angles, weights)

    @staticmethod
    def backward(ctx, grad_out):
        check_first_order(f"The {ctx.vqc.gradient_method} estimate of the circuit's gradient is a first derivative")
        angles, weights = ctx.saved_tensors
        vqc = ctx.vqc
        if vqc.gradient_method == "parameter-shift":
            jac = parameter_shift_jacobian(lambda w: vqc.estimate(angles, w), weights)  # (n_weights, B, n_obs)
            grad_w = th.einsum("gbo,bo->g", jac, grad_out)
        else:
            # SPSA on the linearised loss sum(grad_out * <O>): its gradient is exactly the vector-Jacobian product
            grad_w = spsa_gradient(
                lambda w: (vqc.estimate(angles, w) * grad_out).sum(dim=(-1, -2)),
                weights,
                epsilon=vqc.spsa_epsilon,
                n_directions=vqc.spsa_directions,
                generator=vqc.generator,
            )
        return None, grad_w, None


def set_estimates(model: Any, **estimator: Any) -> list[VQC]:
    """Set how every VQC of a model, policy or module (a BCQQ model's Q-network, target and generator) estimates its
    values, e.g. ``set_estimates(model, shots=1024)``, ``set_estimates(model, noise=NoiseModel(...), zne_scales=(1, 2,
    3))`` (:class:`sb3_bcqq.quantum.NoiseModel`) or ``set_estimates(model, backend_estimator=BackendEstimator(...))``;
    no arguments: exact again. Returns the VQCs. See :meth:`VQC.set_estimator`. The setting is not saved with a
    model (a loaded one estimates as its ``vqc_kwargs`` say; ``save`` warns of it): set it again after loading."""
    module = getattr(model, "policy", model)
    vqcs = [m for m in module.modules() if isinstance(m, VQC)]
    if not vqcs:
        raise ValueError("The model has no VQC: estimates apply to quantum networks only")
    for vqc in vqcs:
        vqc.set_estimator(**estimator)
    return vqcs
