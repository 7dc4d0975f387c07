"""Qiskit export equals our simulator; a missing extra is named."""

import re
import sys

import numpy as np
import pytest
import torch as th

from sb3_bcqq.common.imports import require, require_in_background
from sb3_bcqq.hardware import statevector_expectations, to_qiskit
from sb3_bcqq.quantum import VQC


@pytest.mark.parametrize(
    ("n_qubits", "n_outputs", "encoding", "entanglement"),
    [(4, 2, "cyclic", "chain"), (4, 2, "standard", "ring"), (4, 2, "none", "chain"), (3, 3, "cyclic", "ring")],
)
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
    with pytest.raises(ValueError, match=f"Expected {vqc.weights.numel()} weights, got 7"):  # a zip() error
        free.bind(angles, np.zeros(7))


def test_the_papers_readout_in_qiskit_labels():
    exported = to_qiskit(VQC())
    assert [op.paulis[0].to_label() for op in exported.observables] == ["IIZZ", "ZZII"]  # Z0Z1, Z2Z3 little-endian
    with pytest.raises(TypeError, match=r"to_qiskit exports one VQC: pass a VQC or a VQC network, .* got Linear"):
        to_qiskit(th.nn.Linear(4, 2))


def test_missing_extra_names_what_to_install(monkeypatch):
    with pytest.raises(ImportError, match=r"pip install 'sb3-bcqq\[hardware\]'"):
        require("not_installed_backend", "pip install 'sb3-bcqq[hardware]'")
    monkeypatch.setitem(sys.modules, "qiskit", None)  # as if qiskit were not installed
    with pytest.raises(ImportError, match=r"qiskit is not installed.*sb3-bcqq\[hardware\]"):
        to_qiskit(VQC())


def test_a_background_import_gives_the_module_or_the_plain_import_error(tmp_path, monkeypatch):
    import json as json_module

    assert require_in_background("json", "pip install json")() is json_module
    with pytest.raises(ImportError, match=r"not_installed_backend is not installed.*sb3-bcqq\[hardware\]"):
        require_in_background("not_installed_backend", "pip install 'sb3-bcqq[hardware]'")()
    # a module whose import fails in the thread is imported again in the caller's thread, with that error
    (tmp_path / "failing_once.py").write_text(
        "import threading\n"
        "if threading.current_thread() is not threading.main_thread():\n"
        "    raise RuntimeError('not in this thread')\n"
        "VALUE = 7\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    assert require_in_background("failing_once", "-")().VALUE == 7
    (tmp_path / "failing_always.py").write_text("raise RuntimeError('broken module')\n")
    with pytest.raises(RuntimeError, match="broken module"):
        require_in_background("failing_always", "-")()


def test_backend_estimator_on_aer_matches_exact_within_shot_noise_and_zne_helps_under_noise():
    from qiskit_aer import AerSimulator
    from qiskit_aer.noise import NoiseModel as AerNoise
    from qiskit_aer.noise import depolarizing_error

    from sb3_bcqq.hardware.backends import BackendEstimator

    th.manual_seed(3)
    vqc = VQC(n_layers=2).double()
    angles = np.random.default_rng(0).uniform(-np.pi, np.pi, size=(6, 4))
    weights = vqc.weights.detach().numpy()
    exact = vqc.kernel.expectations(th.as_tensor(angles), vqc.weights.detach().reshape(-1)).numpy()
    ideal = BackendEstimator(AerSimulator(seed_simulator=1), shots=20_000)
    np.testing.assert_allclose(ideal.expectations(vqc, angles, weights), exact, atol=4 / np.sqrt(20_000))
    noise = AerNoise()
    noise.add_all_qubit_quantum_error(depolarizing_error(0.01, 1), ["rx", "ry", "rz", "sx", "x", "u", "h"])
    noise.add_all_qubit_quantum_error(depolarizing_error(0.04, 2), ["cz", "cx"])
    noisy_sim = AerSimulator(noise_model=noise, seed_simulator=2)
    raw = BackendEstimator(noisy_sim, shots=50_000).expectations(vqc, angles, weights)
    zne = BackendEstimator(noisy_sim, shots=50_000, zne_scales=(1, 3)).expectations(vqc, angles, weights)
    assert np.abs(zne - exact).mean() < 0.6 * np.abs(raw - exact).mean(), (
        np.abs(zne - exact).mean(),
        np.abs(raw - exact).mean(),
    )
    with pytest.raises(ValueError, match="odd integer"):
        BackendEstimator(noisy_sim, zne_scales=(1, 2))
    with pytest.raises(TypeError, match=r"backend must be a Qiskit backend with run\(\), .* got 'ibm_brisbane'"):
        BackendEstimator("ibm_brisbane")  # a name, not the backend


def test_fake_device_without_the_runtime_extra_is_named(monkeypatch):
    from sb3_bcqq.hardware.backends import fake_device

    monkeypatch.setitem(sys.modules, "qiskit_ibm_runtime", None)
    monkeypatch.setitem(sys.modules, "qiskit_ibm_runtime.fake_provider", None)
    with pytest.raises(ImportError, match=r"qiskit_ibm_runtime.fake_provider is not installed.*sb3-bcqq\[hardware\]"):
        fake_device("FakeMumbaiV2")


def test_any_fake_device_of_the_provider_is_taken_and_a_misspelt_one_is_named():
    from sb3_bcqq.hardware.backends import fake_device

    assert fake_device("FakeManilaV2").num_qubits == 5  # not one of the paper's devices
    for name, hint in (("fakemumbaiv2", " (did you mean FakeMumbaiV2?)"), ("FakeKolkata", " (did you mean FakeKolkataV2?)")):
        with pytest.raises(ValueError, match=re.escape(f"Unknown fake device {name!r}{hint}; give one of the")):
            fake_device(name)
    with pytest.raises(ValueError, match=r"'FakeProviderForBackendV2'; give one of the \d+ devices of qiskit_ibm_runtime"):
        fake_device("FakeProviderForBackendV2")  # a provider, not a device


def test_fake_device_noise_and_policy_estimates(cartpole_buffer):
    from sb3_bcqq import BCQQ
    from sb3_bcqq.hardware.backends import BackendEstimator, noisy_simulator
    from sb3_bcqq.quantum import set_estimates
    from sb3_bcqq.quantum.noise import NoiseModel

    model = BCQQ("VQCPolicy", None, replay_buffer=cartpole_buffer, seed=0)
    obs = th.as_tensor(np.random.default_rng(0).normal(size=(3, 4)), dtype=th.float32)
    exact = model.policy.q_net(obs).detach()
    set_estimates(model, backend_estimator=BackendEstimator(noisy_simulator("FakeMumbaiV2", seed=0), shots=4000))
    with th.no_grad():
        on_device = model.policy.q_net(obs)
    assert 0 < (on_device - exact).abs().max() < 0.5  # device noise and shot noise, same circuit
    set_estimates(model, noise=NoiseModel(depolarizing_1q=0.01, depolarizing_2q=0.02))
    with th.no_grad():
        simulated = model.policy.q_net(obs)
    assert 0 < (simulated - exact).abs().max() < 0.5
    set_estimates(model)
    with th.no_grad():
        th.testing.assert_close(model.policy.q_net(obs), exact)
    with pytest.raises(ValueError, match="no VQC"):
        set_estimates(BCQQ("MlpPolicy", None, replay_buffer=cartpole_buffer), shots=10)


def test_backend_estimator_settings_and_fit_are_checked_when_set(cartpole_buffer):
    from sb3_bcqq import BCQQ
    from sb3_bcqq.hardware.backends import BackendEstimator, noisy_simulator
    from sb3_bcqq.quantum import set_estimates

    manila = noisy_simulator("FakeManilaV2", seed=0)  # 5 qubits
    for kwargs, message in [
        (dict(shots=2.5), "shots must be a positive integer, got 2.5"),
        (dict(zne_scales=(3,)), r"two or more scale factors, each given once, e\.g\. \(1, 3\), got \(3,\)"),
        (dict(zne_scales=(1, 1, 3)), r"each given once, e\.g\. \(1, 3\), got \(1, 1, 3\)"),
        (dict(optimization_level=5), "optimization_level must be one of Qiskit's transpiler levels 0, 1, 2, 3, got 5"),
    ]:
        with pytest.raises(ValueError, match=message):
            BackendEstimator(manila, **kwargs)
    wide = BCQQ("VQCPolicy", None, replay_buffer=cartpole_buffer, seed=0, policy_kwargs=dict(vqc_kwargs=dict(n_qubits=7)))
    with pytest.raises(
        ValueError, match=r"The VQC has 7 qubits and the backend 'fake_manila' 5: use a device with at least 7"
    ):
        set_estimates(wide, backend_estimator=BackendEstimator(manila))
    assert all(vqc.backend_estimator is None for vqc in wide.policy.modules() if isinstance(vqc, VQC))  # left as it was
    with pytest.raises(TypeError, match=r"backend_estimator must be called as estimator\(vqc, angles, weights\)"):
        set_estimates(wide, backend_estimator=manila)  # the backend, not its estimator
    model = BCQQ("VQCPolicy", None, replay_buffer=cartpole_buffer, seed=0)
    set_estimates(model, backend_estimator=BackendEstimator(manila, shots=64))
    # training by backprop would differentiate the exact simulation while the targets come from the device
    with pytest.raises(
        ValueError, match="with shots, zne_scales or a backend_estimator use gradient_method='parameter-shift'"
    ):
        model.learn(1)


def test_device_simulator_on_active_qubits_equals_the_full_device_noise():
    from qiskit_aer import AerSimulator

    from sb3_bcqq.hardware.backends import BackendEstimator, fake_device, noisy_simulator

    vqc = VQC(n_layers=2)
    angles = np.random.default_rng(0).uniform(-np.pi, np.pi, size=(4, 4))
    weights = vqc.weights.detach().numpy()
    compact = BackendEstimator(noisy_simulator("FakeMumbaiV2", seed=5), shots=4000).expectations(vqc, angles, weights)
    full_sim = AerSimulator.from_backend(fake_device("FakeMumbaiV2"), seed_simulator=5)
    full = BackendEstimator(full_sim, shots=4000).expectations(vqc, angles, weights)
    np.testing.assert_allclose(compact, full, atol=4 * 2 / np.sqrt(4000))
