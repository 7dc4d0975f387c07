"""The simulator's memory budget: circuits too large to simulate are refused before anything is allocated."""

from __future__ import annotations

MAX_AMPLITUDES = 2**20
"""The most complex amplitudes one input's state may have: ``2**n`` for a state vector of ``n`` qubits (at most 20
qubits), ``4**n`` for a density matrix (at most 10 qubits). One input's state then takes up to 16 MiB in complex128; a
training step keeps a few such states per row of its mini-batch."""


def _bytes(amplitudes_log2: int) -> str:
    size = 16 * 2**amplitudes_log2 if amplitudes_log2 < 200 else None  # complex128
    if size is None:
        return f"2^{amplitudes_log2 + 4} bytes"
    for unit, scale in (("TiB", 2**40), ("GiB", 2**30), ("MiB", 2**20), ("KiB", 2**10)):
        if size >= scale:
            return f"{size / scale:,.0f} {unit}"
    return f"{size} bytes"


def max_qubits(density_matrix: bool = False) -> int:
    """The most qubits within :data:`MAX_AMPLITUDES`: 20 for a state vector, 10 for a density matrix."""
    return (MAX_AMPLITUDES.bit_length() - 1) // (2 if density_matrix else 1)


def check_qubit_budget(n_qubits: int, density_matrix: bool = False, n_features: int | None = None) -> None:
    """Raise ``ValueError`` if one input's state vector (or density matrix) of ``n_qubits`` qubits would exceed
    :data:`MAX_AMPLITUDES` complex amplitudes. The message names the qubit count, the memory one input would need and
    what to do instead.

    :param n_qubits: number of qubits
    :param density_matrix: the state is a density matrix (``4**n`` amplitudes: noise simulation)
    :param n_features: the observation size the qubits came from, if any (named in the message)
    """
    log2 = n_qubits * (2 if density_matrix else 1)
    if 2 ** min(log2, 64) <= MAX_AMPLITUDES:
        return
    limit = max_qubits(density_matrix)
    kind = "density matrix (noise simulation)" if density_matrix else "state vector"
    source = f" (one per observation feature: {n_features} features)" if n_features is not None else ""
    raise ValueError(
        f"A VQC on {n_qubits} qubits{source} needs {_bytes(log2)} for the {kind} of each input, over the simulator's "
        f"limit of {limit} qubits ({_bytes(MAX_AMPLITUDES.bit_length() - 1)} per input, "
        "sb3_bcqq.quantum.budget.MAX_AMPLITUDES). Instead: use fewer qubits, e.g. "
        "policy_kwargs=dict(vqc_kwargs=dict(n_qubits=8)) (cyclic re-uploading spreads the features over the layers) or "
        "input_map='linear'; select or downsample features (a gymnasium ObservationWrapper; "
        "gymnasium.wrappers.FlattenObservation for nested spaces); or use MlpPolicy"
    )
