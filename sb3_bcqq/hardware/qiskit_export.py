"""Qiskit export of a VQC, built from its gate list (optional extra ``hardware``: ``pip install -e .[hardware]``).

Wire ``k`` of the gate list becomes Qiskit qubit ``k``. Qiskit writes basis states and Pauli labels little-endian
(qubit 0 rightmost) while the gate list and our simulator count qubit 0 as the most significant bit; the circuit is
the same, only the labels read differently: our ``Z0 Z1`` on 4 qubits is Qiskit's ``"IIZZ"``. Expectation values do
not depend on the labelling, so exported circuits give our simulator's values (checked to 1e-6 in the tests).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from sb3_bcqq.common.imports import require
from sb3_bcqq.quantum.circuit import Circuit
from sb3_bcqq.quantum.vqc import VQC

_EXTRA = "pip install 'sb3-bcqq[hardware]' (or: pip install qiskit qiskit-aer)"


@dataclass
class QiskitVQC:
    """A VQC as Qiskit objects.

    :param circuit: the parametrised ``QuantumCircuit`` (no measurements)
    :param inputs: the ``ParameterVector`` of the input angles (one per feature)
    :param weights: the ``ParameterVector`` of the trainable angles (empty when they were bound)
    :param observables: one ``SparsePauliOp`` per output (times its output weight when those were included)
    """

    circuit: Any
    inputs: Any
    weights: Any
    observables: list

    def bind(self, angles: np.ndarray, weights: np.ndarray | None = None) -> list:
        """One circuit per row of ``angles`` ``(B, n_features)`` with every parameter bound."""
        angles = np.atleast_2d(np.asarray(angles, dtype=np.float64))
        if angles.shape[1] != len(self.inputs):
            raise ValueError(f"Expected input angles of shape (batch, {len(self.inputs)}), got {angles.shape}")
        if len(self.weights) and weights is None:
            raise ValueError("This export keeps the weights as parameters: pass weights= to bind them")
        fixed = {}
        if len(self.weights):
            values = np.asarray(weights, dtype=np.float64).reshape(-1)
            if values.shape[0] != len(self.weights):
                raise ValueError(f"Expected {len(self.weights)} weights, got {values.shape[0]}")
            fixed = dict(zip(self.weights, values, strict=True))
        return [self.circuit.assign_parameters({**fixed, **dict(zip(self.inputs, row, strict=True))}) for row in angles]


def circuit_to_qiskit(circuit: Circuit, weights: np.ndarray | None = None):
    """``(QuantumCircuit, inputs, weights)`` from a gate list; ``weights`` given are bound, else they stay parameters."""
    qiskit = require("qiskit", _EXTRA)
    inputs = qiskit.circuit.ParameterVector("x", circuit.n_features)
    trainable = qiskit.circuit.ParameterVector("w", 0 if weights is not None else circuit.n_weights)
    values = None if weights is None else np.asarray(weights, dtype=np.float64).reshape(-1)
    if values is not None and values.shape[0] != circuit.n_weights:
        raise ValueError(f"Expected {circuit.n_weights} weights, got {values.shape[0]}")
    qc = qiskit.QuantumCircuit(circuit.n_qubits)
    for gate in circuit.gates:
        if gate.name in ("rx", "ry", "rz"):
            if gate.feature is not None:
                angle = inputs[gate.feature]
            else:
                angle = trainable[gate.weight] if values is None else float(values[gate.weight])
            getattr(qc, gate.name)(angle, gate.wires[0])
        else:
            getattr(qc, gate.name)(*gate.wires)
    return qc, inputs, trainable


def observables_to_qiskit(circuit: Circuit, coefficients: np.ndarray | None = None) -> list:
    """One ``SparsePauliOp`` per observable (a Z-string on its wires), scaled by ``coefficients`` if given."""
    quantum_info = require("qiskit.quantum_info", _EXTRA)
    coefficients = np.ones(len(circuit.observables)) if coefficients is None else np.asarray(coefficients, dtype=float)
    return [
        quantum_info.SparsePauliOp.from_sparse_list([("Z" * len(wires), list(wires), float(c))], num_qubits=circuit.n_qubits)
        for wires, c in zip(circuit.observables, coefficients, strict=True)
    ]


def to_qiskit(vqc, bind_weights: bool = True, include_output_weights: bool = True) -> QiskitVQC:
    """Export a :class:`~sb3_bcqq.quantum.vqc.VQC` (or a VQC network of a policy).

    :param vqc: the module
    :param bind_weights: bind the trained angles (``True``) or keep them as parameters ``w[j]``
    :param include_output_weights: scale each observable by its output weight, so that its expectation is the
        module's output
    """
    vqc = getattr(vqc, "vqc", vqc)
    if not isinstance(vqc, VQC):
        raise TypeError(
            f"to_qiskit exports one VQC: pass a VQC or a VQC network, e.g. model.q_net or model.generator of a "
            f"VQCPolicy model, got {type(vqc).__name__}"
        )
    weights = vqc.weights.detach().double().reshape(-1).cpu().numpy()
    qc, inputs, trainable = circuit_to_qiskit(vqc.circuit, weights if bind_weights else None)
    coefficients = None
    if include_output_weights and vqc.output_weights is not None:
        coefficients = np.broadcast_to(vqc.output_weights.detach().double().cpu().numpy(), (vqc.n_outputs,))
    return QiskitVQC(qc, inputs, trainable, observables_to_qiskit(vqc.circuit, coefficients))


def statevector_expectations(exported: QiskitVQC, angles: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """Exact ``(B, n_outputs)`` expectations from Qiskit's ``Statevector`` (a reference, not fast)."""
    quantum_info = require("qiskit.quantum_info", _EXTRA)
    rows = []
    for bound in exported.bind(angles, weights):
        state = quantum_info.Statevector(bound)
        rows.append([float(np.real(state.expectation_value(op))) for op in exported.observables])
    return np.array(rows)
