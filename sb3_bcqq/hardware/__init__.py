"""Hardware realism (optional extra ``hardware``): Qiskit export of the gate list, value estimates from any Qiskit
backend, IBM fake-device noise on Aer, zero-noise extrapolation by unitary folding."""

from sb3_bcqq.hardware.backends import FAKE_DEVICES, BackendEstimator, DeviceSimulator, fake_device, noisy_simulator
from sb3_bcqq.hardware.qiskit_export import (
    QiskitVQC,
    circuit_to_qiskit,
    observables_to_qiskit,
    statevector_expectations,
    to_qiskit,
)

__all__ = [
    "FAKE_DEVICES",
    "BackendEstimator",
    "DeviceSimulator",
    "QiskitVQC",
    "circuit_to_qiskit",
    "fake_device",
    "noisy_simulator",
    "observables_to_qiskit",
    "statevector_expectations",
    "to_qiskit",
]
