"""Torch statevector simulation of variational quantum circuits with data re-uploading."""

from sb3_bcqq.quantum.circuit import Circuit, Gate, build_circuit, default_observables, parse_observables
from sb3_bcqq.quantum.estimators import parameter_shift_jacobian, sample_expectations, spsa_gradient
from sb3_bcqq.quantum.kernel import CircuitKernel
from sb3_bcqq.quantum.scaling import (
    AngleScaling,
    ArctanScaling,
    CartPoleScaling,
    IdentityScaling,
    MinMaxScaling,
    make_scaling,
)
from sb3_bcqq.quantum.vqc import VQC

__all__ = [
    "VQC",
    "AngleScaling",
    "ArctanScaling",
    "CartPoleScaling",
    "Circuit",
    "CircuitKernel",
    "Gate",
    "IdentityScaling",
    "MinMaxScaling",
    "build_circuit",
    "default_observables",
    "make_scaling",
    "parameter_shift_jacobian",
    "parse_observables",
    "sample_expectations",
    "spsa_gradient",
]
