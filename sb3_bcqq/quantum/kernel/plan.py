"""The compiled plan of a circuit: what both simulation paths share, and the choice between them.

A :class:`KernelPlan` is made once per circuit from its gate list. It holds the circuit's *segments* (maximal runs of
data-encoding gates and of the other gates: the steps at which the noise model acts), the readout's eigenvalues and
the weights the readout cannot depend on, and the *path* that simulates it:

* ``"fused"`` (:mod:`~sb3_bcqq.quantum.kernel.fused`): every variational segment is one dense ``2**n x 2**n`` unitary
  for the whole batch, every encoding segment one diagonal; the fewest torch calls, ``O(4**n)`` work per segment.
  Right for a few qubits, where the cost of a call is its dispatch, not its arithmetic.
* ``"statevector"`` (:mod:`~sb3_bcqq.quantum.kernel.statevector`): the gates are applied to the state vector, the
  single-qubit gates of a stage fused into a few Kronecker factors and the two-qubit gates into one signed
  permutation; ``O(batch x 2**n x 2**g)`` work per factor of ``g`` qubits. Right from about seven qubits on.

:func:`choose_path` picks one by the number of qubits (:data:`FUSED_MAX_QUBITS`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from sb3_bcqq.quantum.circuit import Circuit, Gate

PATHS = ("fused", "statevector")
FUSED_MAX_QUBITS = 6
"""Circuits of at most this many qubits take the fused path: measured with ``scripts/bench_simulator.py``, it is the
faster one up to 6 qubits (dense unitaries of at most 64 x 64 entries), the statevector path from 7 on."""


@dataclass(frozen=True)
class Segment:
    """A maximal run of data-encoding gates (``kind="encoding"``) or of other gates (``kind="variational"``).

    :param kind: ``"encoding"`` or ``"variational"``
    :param gates: the gates, in the order they act
    :param wires: the qubits the segment touches (sorted)
    :param pairs: the qubit pairs its two-qubit gates join (sorted, each once)
    """

    kind: str
    gates: tuple[Gate, ...]
    wires: tuple[int, ...]
    pairs: tuple[tuple[int, ...], ...]


def z_signs(n_qubits: int) -> np.ndarray:
    """``(2**n, n)`` matrix of Z eigenvalues: entry ``[b, k]`` is ``+1`` if bit ``k`` of ``b`` is 0, else ``-1``
    (qubit 0 is the most significant bit)."""
    b = np.arange(2**n_qubits)[:, None]
    bits = (b >> (n_qubits - 1 - np.arange(n_qubits))[None, :]) & 1
    return 1.0 - 2.0 * bits


def segments_of(circuit: Circuit) -> tuple[Segment, ...]:
    """The circuit's gate list cut into its encoding and variational segments."""
    runs: list[tuple[str, list[Gate]]] = []
    for gate in circuit.gates:
        kind = "encoding" if gate.feature is not None else "variational"
        if not runs or runs[-1][0] != kind:
            runs.append((kind, []))
        runs[-1][1].append(gate)
    return tuple(
        Segment(
            kind=kind,
            gates=tuple(gates),
            wires=tuple(sorted({w for g in gates for w in g.wires})),
            pairs=tuple(sorted({tuple(g.wires) for g in gates if len(g.wires) == 2})),
        )
        for kind, gates in runs
    )


def fused_supports(circuit: Circuit) -> bool:
    """Whether the fused path can compile the circuit: every encoding segment is ``Rx`` gates on distinct qubits (it
    is then diagonal in the Hadamard basis), and the circuit does not end with one."""
    segments = segments_of(circuit)
    for seg in segments:
        if seg.kind == "encoding":
            wires = [g.wires[0] for g in seg.gates]
            if any(g.name != "rx" for g in seg.gates) or len(set(wires)) != len(wires):
                return False
    return not segments or segments[-1].kind != "encoding"


def choose_path(circuit: Circuit) -> str:
    """The simulation path for a circuit: ``"fused"`` up to :data:`FUSED_MAX_QUBITS` qubits when it can compile the
    circuit (:func:`fused_supports`), else ``"statevector"``, which takes any gate list."""
    return "fused" if circuit.n_qubits <= FUSED_MAX_QUBITS and fused_supports(circuit) else "statevector"


@dataclass(frozen=True)
class KernelPlan:
    """A circuit compiled for simulation (the public part both paths and the noise kernel read).

    :param circuit: the gate list
    :param path: ``"fused"`` or ``"statevector"`` (:func:`choose_path` unless given)
    """

    circuit: Circuit
    path: str = ""
    segments: tuple[Segment, ...] = field(init=False)
    observable_signs: np.ndarray = field(init=False, repr=False)  # (2**n, n_obs): each observable's eigenvalues
    idle_weights: tuple[int, ...] = field(init=False)

    def __post_init__(self) -> None:
        path = self.path or choose_path(self.circuit)
        if path not in PATHS:
            raise ValueError(f"path must be one of {PATHS}, got {self.path!r}")
        if path == "fused" and not fused_supports(self.circuit):
            raise ValueError(
                "The fused path cannot compile this circuit: its encodings must be Rx gates on distinct qubits and it "
                "must not end with one; use path='statevector' (or None to let choose_path decide)"
            )
        object.__setattr__(self, "path", path)
        object.__setattr__(self, "segments", segments_of(self.circuit))
        z = z_signs(self.circuit.n_qubits)
        signs = np.stack([np.prod(z[:, list(o)], axis=1) for o in self.circuit.observables], axis=1)
        object.__setattr__(self, "observable_signs", signs)
        object.__setattr__(self, "idle_weights", self.circuit.idle_weights())

    @property
    def n_qubits(self) -> int:
        return self.circuit.n_qubits

    @property
    def dim(self) -> int:
        """The state vector's size ``2**n``."""
        return 2**self.circuit.n_qubits
