"""Hardware realism: Qiskit export (optional extra ``hardware``)."""

from sb3_bcqq.hardware.qiskit_export import (
    QiskitVQC,
    circuit_to_qiskit,
    observables_to_qiskit,
    statevector_expectations,
    to_qiskit,
)

__all__ = ["QiskitVQC", "circuit_to_qiskit", "observables_to_qiskit", "statevector_expectations", "to_qiskit"]
