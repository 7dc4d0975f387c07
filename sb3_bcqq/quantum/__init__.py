"""Torch statevector simulation of variational quantum circuits with data re-uploading."""

from sb3_bcqq.quantum.budget import MAX_AMPLITUDES, check_qubit_budget
from sb3_bcqq.quantum.circuit import Circuit, Gate, build_circuit, default_observables, parse_observables
from sb3_bcqq.quantum.estimators import parameter_shift_jacobian, sample_expectations, spsa_gradient
from sb3_bcqq.quantum.kernel import CircuitKernel
from sb3_bcqq.quantum.noise import NoiseModel
from sb3_bcqq.quantum.scaling import (
    AngleScaling,
    ArctanScaling,
    CartPoleScaling,
    FittedScaling,
    IdentityScaling,
    MinMaxScaling,
    make_scaling,
)
from sb3_bcqq.quantum.vqc import VQC, set_estimates

__all__ = [
    "MAX_AMPLITUDES",
    "VQC",
    "AngleScaling",
    "ArctanScaling",
    "CartPoleScaling",
    "Circuit",
    "CircuitKernel",
    "FittedScaling",
    "Gate",
    "IdentityScaling",
    "MinMaxScaling",
    "NoiseModel",
    "build_circuit",
    "check_qubit_budget",
    "default_observables",
    "make_scaling",
    "parameter_shift_jacobian",
    "parse_observables",
    "sample_expectations",
    "set_estimates",
    "spsa_gradient",
]
