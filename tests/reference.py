"""Independent reference simulator: every gate applied to the full state vector as a dense local matrix (numpy).

It shares nothing with the torch kernel but the gate list it reads. Small circuits use full ``2**n x 2**n`` gate
matrices built with ``np.kron``; from 7 qubits on each gate's local matrix is applied with ``np.tensordot`` on the
state viewed as a ``(2,) * n`` tensor (the same arithmetic, without forming the full matrix).
"""

from __future__ import annotations

import numpy as np

I2 = np.eye(2)
X = np.array([[0, 1], [1, 0]], dtype=complex)
Y = np.array([[0, -1j], [1j, 0]])
Z = np.array([[1, 0], [0, -1]], dtype=complex)
H = np.array([[1, 1], [1, -1]]) / np.sqrt(2)
P0 = np.diag([1.0, 0.0])
P1 = np.diag([0.0, 1.0])
PAULI = {"rx": X, "ry": Y, "rz": Z}
LOCAL_2Q = {
    "cz": np.diag([1.0, 1.0, 1.0, -1.0]).astype(complex),
    "cx": np.array([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 0, 1], [0, 0, 1, 0]], dtype=complex),
    "swap": np.array([[1, 0, 0, 0], [0, 0, 1, 0], [0, 1, 0, 0], [0, 0, 0, 1]], dtype=complex),
}
DENSE_MAX_QUBITS = 6


def kron_all(mats):
    out = np.array([[1.0 + 0j]])
    for m in mats:
        out = np.kron(out, m)
    return out


def on_wire(mat, wire, n):
    return kron_all([mat if k == wire else I2 for k in range(n)])


def rotation(name, angle):
    return np.cos(angle / 2) * I2 - 1j * np.sin(angle / 2) * PAULI[name]


def local_matrix(gate, weights, angles):
    """The gate's own matrix on its wires (2 x 2 or 4 x 4, control first)."""
    if gate.name in PAULI:
        angle = weights[gate.weight] if gate.weight is not None else angles[gate.feature]
        return rotation(gate.name, angle)
    if gate.name in ("h", "x", "z"):
        return {"h": H, "x": X, "z": Z}[gate.name]
    return LOCAL_2Q[gate.name]


def gate_matrix(gate, n, weights, angles):
    """The full ``2**n x 2**n`` matrix of a gate (qubit 0 most significant)."""
    if gate.name in PAULI or gate.name in ("h", "x", "z"):
        return on_wire(local_matrix(gate, weights, angles), gate.wires[0], n)
    a, b = gate.wires
    if gate.name == "cz":
        return np.eye(2**n) - 2 * kron_all([P1 if k in (a, b) else I2 for k in range(n)])
    if gate.name == "cx":
        return kron_all([P0 if k == a else I2 for k in range(n)]) + kron_all(
            [P1 if k == a else X if k == b else I2 for k in range(n)]
        )
    if gate.name == "swap":
        return (
            sum(
                kron_all([p if k == a else q if k == b else I2 for k in range(n)])
                for p, q in [(I2, I2), (X, X), (Y, Y), (Z, Z)]
            )
            / 2
        )
    raise ValueError(gate.name)


def apply_gate(state, gate, n, weights, angles, local=None, full=None):
    """``gate @ state`` for a state vector ``(2**n,)``; ``local`` replaces the gate's own local matrix, ``full`` is its
    full matrix if already made."""
    if full is not None:
        return full @ state
    m = local_matrix(gate, weights, angles) if local is None else local
    if n <= DENSE_MAX_QUBITS:
        return (gate_matrix(gate, n, weights, angles) if local is None else on_wire(m, gate.wires[0], n)) @ state
    return _embed_apply(m, gate.wires, n, state)


def _embed_apply(local, wires, n, state):
    k = len(wires)
    t = state.reshape([2] * n)
    out = np.tensordot(local.reshape([2] * (2 * k)), t, axes=(list(range(k, 2 * k)), list(wires)))
    return np.moveaxis(out, list(range(k)), list(wires)).reshape(-1)


def _final_state(circuit, weights, angles, shifted=None, fulls=None):
    """The final state; ``shifted = (index, extra)`` multiplies gate ``index`` by ``R(extra)`` (parameter shift);
    ``fulls``: the gates' full matrices (small circuits)."""
    n = circuit.n_qubits
    state = np.zeros(2**n, dtype=complex)
    state[0] = 1.0
    for idx, gate in enumerate(circuit.gates):
        local, full = None, None if fulls is None else fulls[idx]
        if shifted is not None and shifted[0] == idx:
            local, full = rotation(gate.name, shifted[1]) @ local_matrix(gate, weights, angles), None
        state = apply_gate(state, gate, n, weights, angles, local, full)
    return state


def _readout(circuit, state):
    n = circuit.n_qubits
    probs = np.abs(state) ** 2
    bits = (np.arange(2**n)[:, None] >> (n - 1 - np.arange(n))[None, :]) & 1
    return np.array([probs @ np.prod(1 - 2 * bits[:, list(obs)], axis=1) for obs in circuit.observables])


def expectations(circuit, weights, angles):
    """Exact <O> for one input: (n_obs,)"""
    return _readout(circuit, _final_state(circuit, weights, angles))


def batch_expectations(circuit, weights, angles):
    return np.stack([expectations(circuit, weights, a) for a in angles])


def jacobians(circuit, weights, angles):
    """d<O>/dweights (n_obs, n_weights) and d<O>/dangles (n_obs, n_features) for one input, by the exact
    parameter-shift rule applied per gate occurrence (every angle enters exactly as exp(-i t P / 2))."""
    n_obs = len(circuit.observables)
    jw = np.zeros((n_obs, circuit.n_weights))
    ja = np.zeros((n_obs, circuit.n_features))
    n = circuit.n_qubits
    fulls = [gate_matrix(g, n, weights, angles) for g in circuit.gates] if n <= DENSE_MAX_QUBITS else None
    for idx, gate in enumerate(circuit.gates):
        if gate.name not in PAULI:
            continue
        plus = _readout(circuit, _final_state(circuit, weights, angles, (idx, np.pi / 2), fulls))
        minus = _readout(circuit, _final_state(circuit, weights, angles, (idx, -np.pi / 2), fulls))
        d = (plus - minus) / 2
        if gate.weight is not None:
            jw[:, gate.weight] += d
        else:
            ja[:, gate.feature] += d
    return jw, ja
