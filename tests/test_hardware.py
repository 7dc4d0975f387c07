"""Qiskit export equals our simulator; a missing extra is named."""

import sys

import numpy as np
import pytest
import torch as th

from sb3_bcqq.hardware import statevector_expectations, to_qiskit
from sb3_bcqq.hardware.qiskit_export import require
from sb3_bcqq.quantum import VQC


@pytest.mark.parametrize(("n_qubits", "n_outputs", "encoding", "entanglement"),
                         [(4, 2, "cyclic", "chain"), (4, 2, "standard", "ring"), (4, 2, "none", "chain"), (3, 3, "cyclic", "ring")])
def test_qiskit_statevector_equals_our_simulator(n_qubits, n_outputs, encoding, entanglement):
    th.manual_seed(0)
    vqc = VQC(n_qubits=n_qubits, n_layers=3, n_outputs=n_outputs, encoding=encoding, entanglement=entanglement).double()
    with th.no_grad():
        vqc.output_weights.copy_(th.linspace(0.5, 2.0, n_outputs))
    angles = np.random.default_rng(1).uniform(-np.pi, np.pi, size=(5, n_qubits))
    ours = vqc(th.as_tensor(angles)).detach().numpy()
    exported = to_qiskit(vqc)
    np.testing.assert_allclose(statevector_expectations(exported, angles), ours, atol=1e-6)
    assert exported.circuit.num_parameters == n_qubits  # trained angles bound, inputs free
    free = to_qiskit(vqc, bind_weights=False, include_output_weights=False)
    assert len(free.weights) == vqc.weights.numel()
    raw = vqc.kernel.expectations(th.as_tensor(angles), vqc.weights.detach().reshape(-1)).numpy()
    np.testing.assert_allclose(statevector_expectations(free, angles, vqc.weights.detach().numpy()), raw, atol=1e-6)
    with pytest.raises(ValueError, match="pass weights="):
        free.bind(angles)


def test_the_papers_readout_in_qiskit_labels():
    exported = to_qiskit(VQC())
    assert [op.paulis[0].to_label() for op in exported.observables] == ["IIZZ", "ZZII"]  # Z0Z1, Z2Z3 little-endian


def test_missing_extra_names_what_to_install(monkeypatch):
    with pytest.raises(ImportError, match=r"pip install 'sb3-bcqq\[hardware\]'"):
        require("not_installed_backend")
    monkeypatch.setitem(sys.modules, "qiskit", None)  # as if qiskit were not installed
    with pytest.raises(ImportError, match=r"qiskit is not installed.*sb3-bcqq\[hardware\]"):
        to_qiskit(VQC())
