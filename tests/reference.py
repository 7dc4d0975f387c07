"""Independent dense-matrix reference simulator: every gate as a full 2**n x 2**n numpy matrix built with np.kron.

It shares nothing with the torch kernel but the gate list it reads.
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


def kron_all(mats):
    out = np.array([[1.0 + 0j]])
    for m in mats:
        out = np.kron(out, m)
    return out


def on_wire(mat, wire, n):
    return kron_all([mat if k == wire else I2 for k in range(n)])


def rotation(name, angle):
    return np.cos(angle / 2) * I2 - 1j * np.sin(angle / 2) * PAULI[name]


def gate_matrix(gate, n, weights, angles):
    if gate.name in PAULI:
        angle = weights[gate.weight] if gate.weight is not None else angles[gate.feature]
        return on_wire(rotation(gate.name, angle), gate.wires[0], n)
    if gate.name in ("h", "x", "z"):
        return on_wire({"h": H, "x": X, "z": Z}[gate.name], gate.wires[0], n)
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


def expectations(circuit, weights, angles):
    """Exact <O> for one input: (n_obs,)"""
    n = circuit.n_qubits
    state = np.zeros(2**n, dtype=complex)
    state[0] = 1.0
    for gate in circuit.gates:
        state = gate_matrix(gate, n, weights, angles) @ state
    values = []
    for obs in circuit.observables:
        op = kron_all([Z if k in obs else I2 for k in range(n)])
        values.append(np.real(np.conj(state) @ op @ state))
    return np.array(values)


def batch_expectations(circuit, weights, angles):
    return np.stack([expectations(circuit, weights, a) for a in angles])


def jacobians(circuit, weights, angles):
    """d<O>/dweights (n_obs, n_weights) and d<O>/dangles (n_obs, n_features) for one input, by the exact
    parameter-shift rule applied per gate occurrence (every angle enters exactly as exp(-i t P / 2))."""
    n_obs = len(circuit.observables)
    jw = np.zeros((n_obs, circuit.n_weights))
    ja = np.zeros((n_obs, circuit.n_features))
    n = circuit.n_qubits
    mats = [gate_matrix(g, n, weights, angles) for g in circuit.gates]
    ops = [kron_all([Z if k in o else I2 for k in range(n)]) for o in circuit.observables]
    for idx, gate in enumerate(circuit.gates):
        if gate.name not in PAULI:
            continue
        vals = []
        for shift in (np.pi / 2, -np.pi / 2):
            # shift only this occurrence of the gate
            state = np.zeros(2**n, dtype=complex)
            state[0] = 1
            for j, m in enumerate(mats):
                if j == idx:
                    m = on_wire(rotation(gate.name, shift), gate.wires[0], n) @ m
                state = m @ state
            vals.append([np.real(np.conj(state) @ op @ state) for op in ops])
        d = (np.array(vals[0]) - np.array(vals[1])) / 2
        if gate.weight is not None:
            jw[:, gate.weight] += d
        else:
            ja[:, gate.feature] += d
    return jw, ja
