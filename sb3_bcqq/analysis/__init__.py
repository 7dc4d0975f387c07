"""Model analysis: Fisher information spectrum and effective dimension (Abbas et al. 2021)."""

from sb3_bcqq.analysis.fisher import (
    effective_dimension,
    fisher_information,
    fisher_spectrum,
    normalised_fisher,
    output_probabilities,
    parameter_names,
    sample_parameters,
)

__all__ = [
    "effective_dimension",
    "fisher_information",
    "fisher_spectrum",
    "normalised_fisher",
    "output_probabilities",
    "parameter_names",
    "sample_parameters",
]
