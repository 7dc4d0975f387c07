"""VQC expectation values on Qiskit backends (Aer with a device noise model, IBM fake devices, real IBM devices), with
optional zero-noise extrapolation by unitary folding + Richardson.

Why our own folding and not mitiq: mitiq's ``execute_with_zne`` takes one circuit and one executor call per scale
factor, through OpenQASM 2 conversions; a policy evaluation needs thousands of circuits, so we fold once per
parametrised circuit, transpile once per scale factor and send all circuits of a batch in one ``backend.run``.
Folding is global: ``U -> U (U^dagger U)^k`` for the odd scale factor ``c = 2 k + 1``; each folded circuit is
transpiled at optimisation level 0 (so that ``U^dagger U`` is not cancelled) on the physical qubits the level-1
transpilation chose for ``U``.

A user with an IBM Quantum account passes a real backend the same way::

    from qiskit_ibm_runtime import QiskitRuntimeService
    backend = QiskitRuntimeService().backend("ibm_algiers")
    estimator = BackendEstimator(backend, shots=1024)

(not tested here: the tests and scripts use Aer and the fake devices).
"""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np
import torch as th

from sb3_bcqq.common.imports import require
from sb3_bcqq.common.seeds import is_count
from sb3_bcqq.hardware.qiskit_export import to_qiskit
from sb3_bcqq.quantum.noise import richardson_extrapolate

FAKE_DEVICES = ("FakeMumbaiV2", "FakeKolkataV2", "FakeAlgiers")
_RUNTIME_EXTRA = "pip install 'sb3-bcqq[hardware]' (or: pip install qiskit-ibm-runtime qiskit-aer)"


def fake_device(name: str) -> Any:
    """An IBM fake backend of ``qiskit_ibm_runtime.fake_provider`` by name (the devices of the paper: ``FakeMumbaiV2``,
    ``FakeKolkataV2``, ``FakeAlgiers``)."""
    provider = require("qiskit_ibm_runtime.fake_provider", _RUNTIME_EXTRA)
    devices = [n for n in dir(provider) if n.startswith("Fake") and "Provider" not in n]
    if name not in devices:
        import difflib

        lowered = {n.lower(): n for n in devices}
        close = [lowered[n] for n in difflib.get_close_matches(str(name).lower(), lowered, n=3, cutoff=0.8)]
        hint = f" (did you mean {' or '.join(close)}?)" if close else ""
        raise ValueError(
            f"Unknown fake device {name!r}{hint}; give one of the {len(devices)} devices of "
            f"qiskit_ibm_runtime.fake_provider (the paper's: {', '.join(FAKE_DEVICES)})"
        )
    return getattr(provider, name)()


class DeviceSimulator:
    """A (fake) device's noise on Aer, run on the qubits a circuit uses only.

    Circuits are transpiled for the full device (``transpile_target``: its coupling map, basis gates and noise-aware
    layout); ``run`` then moves each circuit onto its active physical qubits and simulates it with the device's noise
    model restricted to them (every gate, relaxation and readout error of those qubits is kept; errors of idle qubits
    cannot act on the result). Same physics as ``AerSimulator.from_backend(device)``, without shipping the 27-qubit
    noise model with every call (which costs far more than simulating the few active qubits).

    :param device: a backend with a ``target`` (an IBM fake device or a real one)
    :param seed: Aer's sampling seed
    """

    def __init__(self, device: Any, seed: int | None = None):
        aer = require("qiskit_aer", _RUNTIME_EXTRA)
        self.transpile_target = device
        self.noise_model = aer.noise.NoiseModel.from_backend(device)
        # the errors NoiseModel.from_backend is made of, per gate and qubits (the same public helpers it calls)
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", category=DeprecationWarning, module="qiskit_aer.noise")
            self._gate_errors = aer.noise.device.basic_device_gate_errors(target=device.target)
        self._readout_errors = aer.noise.device.basic_device_readout_errors(target=device.target)
        self._simulators: dict = {}
        self.seed = seed
        self._aer = aer

    def _simulator(self, qubits: tuple[int, ...]):
        if qubits not in self._simulators:
            index = {q: i for i, q in enumerate(qubits)}
            noise = self._aer.noise.NoiseModel(basis_gates=self.noise_model.basis_gates)
            for gate_qubits, error in self._readout_errors:
                if all(q in index for q in gate_qubits):
                    noise.add_readout_error(error, [index[q] for q in gate_qubits])
            for name, gate_qubits, error in self._gate_errors:
                if all(q in index for q in gate_qubits):
                    noise.add_quantum_error(error, name, [index[q] for q in gate_qubits])
            self._simulators[qubits] = self._aer.AerSimulator(noise_model=noise, seed_simulator=self.seed)
        return self._simulators[qubits]

    @staticmethod
    def _compact(circuit) -> tuple[Any, tuple[int, ...]]:
        from qiskit import QuantumCircuit

        active = sorted(
            {circuit.find_bit(q).index for inst in circuit.data for q in inst.qubits if inst.operation.name != "barrier"}
        )
        index = {q: i for i, q in enumerate(active)}
        out = QuantumCircuit(len(active), circuit.num_clbits)
        for inst in circuit.data:
            qubits = [index[circuit.find_bit(q).index] for q in inst.qubits if circuit.find_bit(q).index in index]
            if inst.operation.name == "barrier" and not qubits:
                continue
            out.append(inst.operation, qubits, [circuit.find_bit(c).index for c in inst.clbits])
        return out, tuple(active)

    def run(self, circuits: list, shots: int = 1024):
        """Counts of transpiled circuits (one Aer call per distinct set of active qubits, usually one)."""
        compact = [self._compact(c) for c in circuits]
        groups: dict = {}
        for i, (_, qubits) in enumerate(compact):
            groups.setdefault(qubits, []).append(i)
        counts: list = [None] * len(circuits)
        for qubits, members in groups.items():
            result = self._simulator(qubits).run([compact[i][0] for i in members], shots=shots).result()
            for i, c in zip(members, result.get_counts() if len(members) > 1 else [result.get_counts()], strict=True):
                counts[i] = c
        return _Counts(counts)


class _Counts:
    """The part of a Qiskit job/result that :class:`BackendEstimator` reads."""

    def __init__(self, counts: list):
        self._counts = counts

    def result(self):
        return self

    def get_counts(self):
        return self._counts


def noisy_simulator(device: str | Any, seed: int | None = None) -> DeviceSimulator:
    """Aer with the noise model, coupling map and basis gates of a (fake) device (see :class:`DeviceSimulator`)."""
    return DeviceSimulator(fake_device(device) if isinstance(device, str) else device, seed=seed)


class BackendEstimator:
    """Estimates a VQC's ``<O_a>`` for a batch of inputs on a Qiskit backend from measured counts.

    :param backend: any backend with ``run(circuits, shots=...)`` (``AerSimulator``, a fake device, an IBM backend)
    :param shots: measurements per circuit
    :param zne_scales: odd folding factors for zero-noise extrapolation (e.g. ``(1, 3, 5)``), ``None`` for none
    :param optimization_level: transpiler level of the unfolded circuit
    :param seed: transpiler seed (layout), for reproducibility
    """

    def __init__(
        self,
        backend: Any,
        shots: int = 1024,
        zne_scales: tuple[int, ...] | None = None,
        optimization_level: int = 1,
        seed: int | None = 0,
    ):
        if not callable(getattr(backend, "run", None)):
            raise TypeError(
                f"backend must be a Qiskit backend with run(), e.g. noisy_simulator('FakeMumbaiV2') or "
                f"QiskitRuntimeService().backend(name), got {backend!r}"
            )
        if not is_count(shots):
            raise ValueError(f"shots must be a positive integer, got {shots!r}")
        if zne_scales is not None and any(int(c) != c or c < 1 or int(c) % 2 == 0 for c in zne_scales):
            raise ValueError(f"Unitary folding needs odd integer scale factors (1, 3, 5, ...), got {zne_scales}")
        if zne_scales is not None and (len(zne_scales) < 2 or len(set(zne_scales)) != len(zne_scales)):
            raise ValueError(
                f"zne_scales extrapolates from two or more scale factors, each given once, e.g. (1, 3), got {zne_scales}"
            )
        if optimization_level not in (0, 1, 2, 3) or isinstance(optimization_level, bool):
            raise ValueError(
                f"optimization_level must be one of Qiskit's transpiler levels 0, 1, 2, 3, got {optimization_level!r}"
            )
        self.backend, self.shots, self.optimization_level, self.seed = backend, int(shots), optimization_level, seed
        self.zne_scales = None if zne_scales is None else tuple(int(c) for c in zne_scales)
        self._templates: dict = {}

    def check_circuit(self, vqc) -> None:
        """Raise ``ValueError`` if the backend has fewer qubits than the VQC's circuit (called when the estimator is
        set, rather than failing at the first transpilation)."""
        target = getattr(self.backend, "transpile_target", self.backend)
        width, needed = getattr(target, "num_qubits", None), vqc.circuit.n_qubits
        if isinstance(width, int) and needed > width:
            raise ValueError(
                f"The VQC has {needed} qubits and the backend {getattr(target, 'name', target)!r} {width}: use a device "
                f"with at least {needed} qubits (each of the fake devices {', '.join(FAKE_DEVICES)} has 27) or fewer qubits"
            )

    def _fold(self, qc, scale: int):
        folded = qc.copy()
        for _ in range((scale - 1) // 2):
            folded.compose(qc.inverse(), inplace=True)
            folded.compose(qc, inplace=True)
        return folded

    def templates(self, vqc, weights: np.ndarray) -> list:
        """Transpiled circuits (inputs still parameters), one per scale factor, cached per weights."""
        key = (id(vqc), weights.tobytes())
        if key not in self._templates:
            qiskit = require("qiskit", _RUNTIME_EXTRA)
            exported = to_qiskit(vqc, bind_weights=False, include_output_weights=False)
            qc = exported.circuit.assign_parameters(dict(zip(exported.weights, weights, strict=True)))
            measured = qc.copy()
            measured.measure_all()
            target = getattr(self.backend, "transpile_target", self.backend)
            base = qiskit.transpile(measured, target, optimization_level=self.optimization_level, seed_transpiler=self.seed)
            layout = base.layout.initial_index_layout(filter_ancillas=True) if base.layout is not None else None
            out = []
            for scale in self.zne_scales or (1,):
                if scale == 1:
                    out.append(base)
                    continue
                folded = self._fold(qc, scale)
                folded.measure_all()
                out.append(
                    qiskit.transpile(folded, target, optimization_level=0, initial_layout=layout, seed_transpiler=self.seed)
                )
            if len(self._templates) > 64:
                self._templates.clear()
            self._templates[key] = (exported.inputs, out)
        return self._templates[key]

    def expectations(self, vqc, angles: np.ndarray, weights: np.ndarray) -> np.ndarray:
        """``(B, n_outputs)`` estimates of ``<O_a>`` (no output weights) for input angles ``(B, n_features)``."""
        angles = np.atleast_2d(np.asarray(angles, dtype=np.float64))
        inputs, templates = self.templates(vqc, np.asarray(weights, dtype=np.float64).reshape(-1))
        circuits = [t.assign_parameters(dict(zip(inputs, row, strict=True))) for t in templates for row in angles]
        counts = self.backend.run(circuits, shots=self.shots).result().get_counts()
        counts = [counts] if isinstance(counts, dict) else counts
        n = vqc.circuit.n_qubits
        values = np.array([[_parity(c, wires, n) for wires in vqc.circuit.observables] for c in counts])
        values = values.reshape(len(templates), len(angles), -1)
        if self.zne_scales is None:
            return values[0]
        return np.clip(richardson_extrapolate(self.zne_scales, values), -1.0, 1.0)

    def __call__(self, vqc, angles: th.Tensor, weights: th.Tensor) -> th.Tensor:
        """The hook :meth:`~sb3_bcqq.quantum.vqc.VQC.set_estimator` installs: tensors in, tensor out."""
        values = self.expectations(vqc, angles.detach().double().cpu().numpy(), weights.detach().double().cpu().numpy())
        return th.as_tensor(values, dtype=angles.dtype, device=angles.device)


def _parity(counts: dict, wires: tuple[int, ...], n_qubits: int) -> float:
    """``<Z...Z>`` on ``wires`` from Qiskit counts (bitstrings little-endian: qubit k is character ``-1 - k``)."""
    total, value = 0, 0.0
    for bits, c in counts.items():
        bits = bits.replace(" ", "")[-n_qubits:]
        parity = sum(bits[-1 - k] == "1" for k in wires) % 2
        value += c * (1 - 2 * parity)
        total += c
    return value / total
