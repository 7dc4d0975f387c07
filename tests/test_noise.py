"""Density-matrix noise against an independent gate-by-gate numpy reference; readout; zero-noise extrapolation."""

import itertools
import re

import numpy as np
import pytest
import reference
import torch as th

from sb3_bcqq.quantum import VQC, CircuitKernel, build_circuit
from sb3_bcqq.quantum.noise import DensityMatrixKernel, NoiseModel, richardson_extrapolate, zne_expectations

PAULIS = [np.eye(2), np.array([[0, 1], [1, 0]]), np.array([[0, -1j], [1j, 0]]), np.diag([1.0, -1.0])]


def twirl(rho, wires, lam, n):
    """(1 - lam) rho + lam * mean over Paulis P on the wires of P rho P: the depolarizing channel by its Kraus form."""
    total = np.zeros_like(rho)
    for paulis in itertools.product(PAULIS, repeat=len(wires)):
        op = np.eye(1)
        for k in range(n):
            op = np.kron(op, paulis[wires.index(k)] if k in wires else np.eye(2))
        total += op @ rho @ op.conj().T
    return (1 - lam) * rho + lam * total / 4 ** len(wires)


def reference_noisy(circuit, weights, angles, noise):
    """Gate by gate with full matrices; noise after each run of encoding / non-encoding gates (the block model)."""
    n = circuit.n_qubits
    segments = []
    for gate in circuit.gates:
        kind = gate.feature is not None
        if not segments or segments[-1][0] != kind:
            segments.append((kind, []))
        segments[-1][1].append(gate)
    p01, p10 = noise.readout_pair
    confusion = np.array([[1 - p01, p10], [p01, 1 - p10]])
    full_confusion = reference.kron_all([confusion] * n)
    out = []
    for a in angles:
        psi = np.zeros(2**n, dtype=complex)
        psi[0] = 1
        rho = np.outer(psi, psi.conj())
        for _, gates in segments:
            for g in gates:
                m = reference.gate_matrix(g, n, weights, a)
                rho = m @ rho @ m.conj().T
            for w in sorted({w for g in gates for w in g.wires}):
                rho = twirl(rho, [w], noise.depolarizing_1q, n)
            for pair in sorted({tuple(g.wires) for g in gates if len(g.wires) == 2}):
                rho = twirl(rho, list(pair), noise.depolarizing_2q, n)
        probs = full_confusion @ np.real(np.diag(rho))
        signs = [
            np.array([np.prod([1 - 2 * ((b >> (n - 1 - k)) & 1) for k in o]) for b in range(2**n)])
            for o in circuit.observables
        ]
        out.append([probs @ s for s in signs])
    return np.array(out)


@pytest.mark.parametrize("path", ["fused", "statevector"])
@pytest.mark.parametrize("encoding", ["cyclic", "none"])
def test_density_matrix_noise_equals_the_gate_by_gate_reference(encoding, path):
    circuit = build_circuit(3, 2, 2, encoding, "ring", None)
    rng = np.random.default_rng(0)
    weights, angles = rng.uniform(0, 2 * np.pi, circuit.n_weights), rng.uniform(-np.pi, np.pi, (4, 3))
    noise = NoiseModel(depolarizing_1q=0.02, depolarizing_2q=0.05, readout=(0.03, 0.07))
    kernel = DensityMatrixKernel(circuit, noise, kernel=CircuitKernel(circuit, path))
    ours = kernel.expectations(th.as_tensor(angles), th.as_tensor(weights)).numpy()
    np.testing.assert_allclose(ours, reference_noisy(circuit, weights, angles, noise), atol=1e-10)
    exact = kernel.kernel.expectations(th.as_tensor(angles), th.as_tensor(weights)).numpy()
    quiet = kernel.expectations(th.as_tensor(angles), th.as_tensor(weights), NoiseModel()).numpy()
    np.testing.assert_allclose(quiet, exact, atol=1e-12)  # no noise: the statevector result
    assert np.abs(ours).max() < np.abs(exact).max()


def test_symmetric_readout_error_shrinks_a_z_string_by_1_minus_2p_per_qubit():
    circuit = build_circuit(4, 2, 2, "cyclic", "chain", None)
    kernel = DensityMatrixKernel(circuit, NoiseModel(readout=0.1))
    angles, weights = th.rand(5, 4, dtype=th.float64), th.rand(circuit.n_weights, dtype=th.float64) * 6
    th.testing.assert_close(kernel.expectations(angles, weights), 0.8**2 * kernel.kernel.expectations(angles, weights))


def test_noise_settings_of_the_wrong_kind_are_named():
    for value in ("0.1", None, float("nan"), -0.1, 1.5, True):  # named, not a failed comparison
        with pytest.raises(ValueError, match=rf"depolarizing_2q must be a number in \[0, 1\], got {re.escape(repr(value))}"):
            NoiseModel(depolarizing_2q=value)
    for value in ((0.1,), (0.1, 0.2, 0.3), "0.1", (0.1, 2), True):  # named, not an unpacking error
        with pytest.raises(ValueError, match=r"readout must be a flip probability in \[0, 1\] or a pair of them \(p01, p10\)"):
            NoiseModel(readout=value)
    pair = NoiseModel(readout=[0.03, 0.07])
    assert pair.readout == (0.03, 0.07) and pair.readout_pair == (0.03, 0.07)
    assert hash(pair) == hash(NoiseModel(readout=(0.03, 0.07)))
    assert NoiseModel(readout=np.float32(0.25)).readout_pair == (0.25, 0.25)


def test_richardson_is_exact_for_polynomials_and_zne_beats_the_raw_noisy_value():
    assert richardson_extrapolate([1, 2, 3], np.array([1 + 2 * c + 3 * c**2 for c in (1, 2, 3)])) == pytest.approx(1.0)
    for scales in ([1, 1], [1, 1, 3], [3]):
        with pytest.raises(ValueError, match=rf"two or more scale factors, each given once, got \[{scales[0]}\.0"):
            richardson_extrapolate(scales, np.zeros(len(scales)))
    circuit = build_circuit(4, 5, 2, "cyclic", "chain", None)
    kernel = DensityMatrixKernel(circuit, NoiseModel(depolarizing_1q=0.01, depolarizing_2q=0.03))
    rng = np.random.default_rng(2)
    angles = th.as_tensor(rng.uniform(-np.pi, np.pi, (20, 4)))
    weights = th.as_tensor(rng.uniform(0, np.pi, circuit.n_weights))
    exact = kernel.kernel.expectations(angles, weights)
    noisy_error = (kernel.expectations(angles, weights) - exact).abs().mean()
    zne_error = (zne_expectations(kernel, angles, weights) - exact).abs().mean()
    assert zne_error < 0.2 * noisy_error, (zne_error, noisy_error)


def test_noisy_vqc_trains_by_backprop_and_samples_shots():
    th.manual_seed(0)
    noise = NoiseModel(depolarizing_1q=0.01, depolarizing_2q=0.02, readout=0.02)
    vqc = VQC(noise=noise).double()
    x = th.rand(8, 4, dtype=th.float64)
    out = vqc(x)
    kernel = DensityMatrixKernel(vqc.circuit, noise)
    th.testing.assert_close(out, kernel.expectations(x, vqc.weights.reshape(-1)) * vqc.output_weights)
    out.sum().backward()
    assert vqc.weights.grad is not None and vqc.weights.grad.abs().sum() > 0
    shots = VQC(noise=noise, shots=4000, gradient_method="parameter-shift").double()
    shots.load_state_dict(vqc.state_dict())
    with th.no_grad():
        sampled = shots(x)
    assert ((sampled - out.detach()).abs() < 4 * (1 / 4000) ** 0.5 + 1e-9).all()
    with pytest.raises(ValueError, match="depolarizing_1q"):
        NoiseModel(depolarizing_1q=1.5)


def test_the_noise_kernel_on_a_circuit_of_the_statevector_path():
    """Seven qubits (the statevector path), four segments, more inputs than qubits, against the reference."""
    circuit = build_circuit(7, 2, 3, "cyclic", "chain", n_inputs=9)
    assert CircuitKernel(circuit).path_name == "statevector"
    rng = np.random.default_rng(4)
    weights, angles = rng.uniform(0, 2 * np.pi, circuit.n_weights), rng.uniform(-np.pi, np.pi, (2, 9))
    noise = NoiseModel(depolarizing_1q=0.01, depolarizing_2q=0.03, readout=0.02)
    ours = DensityMatrixKernel(circuit, noise).expectations(th.as_tensor(angles), th.as_tensor(weights)).numpy()
    np.testing.assert_allclose(ours, reference_noisy(circuit, weights, angles, noise), atol=1e-10)
