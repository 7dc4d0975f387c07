"""The ansatz as data: one gate list that the torch kernel, the test reference and exporters are built from.

Conventions
-----------
* Qubit ``0`` is the most significant bit of a basis-state index (``|q0 q1 ... q_{n-1}>``), as in PennyLane.
  Qiskit orders qubits the other way round; an exporter reverses the order.
* A rotation ``R_P(theta) = exp(-i theta P / 2)`` for ``P`` in ``X, Y, Z``.
* A gate either reads a trainable angle (``weight``: an index into the flattened ``weights`` tensor), an input
  angle (``feature``: an index into the angle vector given to the circuit), or nothing (a fixed gate).
* An observable is a Pauli-Z string, stored as the tuple of the wires it acts on (``(0, 1)`` is ``Z0 Z1``).
"""

from __future__ import annotations

import itertools
import math
import numbers
from dataclasses import dataclass, field
from typing import Any

ROTATIONS = ("rx", "ry", "rz")
FIXED_GATES = ("cz", "cx", "swap", "h", "x", "z")
DIAGONAL_GATES = ("rz", "z", "cz")  # diagonal in the computational basis: they commute with a Z-string readout
ENCODINGS = ("cyclic", "standard", "none")
ENTANGLEMENTS = ("chain", "ring")


@dataclass(frozen=True)
class Gate:
    """One gate of a circuit.

    :param name: one of ``rx``, ``ry``, ``rz`` (rotations) or ``cz``, ``cx``, ``swap``, ``h``, ``x``, ``z`` (fixed)
    :param wires: the qubits it acts on (control first for ``cx``)
    :param weight: index into the flattened trainable weights, for a trainable rotation
    :param feature: index into the input angle vector, for a data-encoding rotation
    :param layer: the layer the gate belongs to (informational)
    """

    name: str
    wires: tuple[int, ...]
    weight: int | None = None
    feature: int | None = None
    layer: int = 0

    def __post_init__(self) -> None:
        if self.name in ROTATIONS:
            if len(self.wires) != 1:
                raise ValueError(f"Rotation {self.name} acts on one wire, got wires={self.wires}")
            if (self.weight is None) == (self.feature is None):
                raise ValueError(f"Rotation {self.name} on wire {self.wires[0]} needs exactly one of weight= or feature=")
        elif self.name in FIXED_GATES:
            n_wires = 1 if self.name in ("h", "x", "z") else 2
            if len(self.wires) != n_wires or len(set(self.wires)) != n_wires:
                raise ValueError(f"Gate {self.name} acts on {n_wires} distinct wire(s), got wires={self.wires}")
            if self.weight is not None or self.feature is not None:
                raise ValueError(f"Fixed gate {self.name} takes no angle")
        else:
            raise ValueError(f"Unknown gate {self.name!r}; use one of {ROTATIONS + FIXED_GATES}")


@dataclass(frozen=True)
class Circuit:
    """A circuit as data.

    :param n_qubits: number of qubits
    :param gates: the gates in the order they act
    :param observables: Pauli-Z strings read out, as tuples of wires
    :param n_weights: size of the flattened trainable weight vector
    :param n_features: size of the input angle vector
    """

    n_qubits: int
    gates: tuple[Gate, ...]
    observables: tuple[tuple[int, ...], ...]
    n_weights: int
    n_features: int
    description: dict = field(default_factory=dict, compare=False)

    def __post_init__(self) -> None:
        for gate in self.gates:
            if any(not 0 <= w < self.n_qubits for w in gate.wires):
                raise ValueError(f"{gate} acts on a wire outside 0..{self.n_qubits - 1}")
            if gate.weight is not None and not 0 <= gate.weight < self.n_weights:
                raise ValueError(f"{gate} reads weight {gate.weight}, outside 0..{self.n_weights - 1}")
            if gate.feature is not None and not 0 <= gate.feature < self.n_features:
                raise ValueError(f"{gate} reads feature {gate.feature}, outside 0..{self.n_features - 1}")
        for obs in self.observables:
            if len(obs) == 0 or len(set(obs)) != len(obs) or any(not 0 <= w < self.n_qubits for w in obs):
                raise ValueError(f"Observable {obs} must name distinct wires in 0..{self.n_qubits - 1}")

    def idle_weights(self) -> tuple[int, ...]:
        """The weights the expectation values cannot depend on: those read only by ``rz`` gates that are followed, on
        their qubit, by diagonal gates only (``rz``, ``z``, ``cz``), which commute with the Z-string readout (in the
        paper's circuit: the last layer's Rz angles, 4 of 40). Their exact gradient is 0; a computed one would be
        round-off, which Adam's normalised step turns into moves of up to the learning rate."""
        idle: dict[int, bool] = {}
        for i, gate in enumerate(self.gates):
            if gate.weight is None:
                continue
            k = gate.wires[0]
            commutes = gate.name == "rz" and all(
                later.name in DIAGONAL_GATES for later in self.gates[i + 1 :] if k in later.wires
            )
            idle[gate.weight] = idle.get(gate.weight, True) and commutes
        return tuple(sorted(w for w, flag in idle.items() if flag))

    def feature_map(self) -> list[dict[int, int]]:
        """For each encoding block, the map ``qubit -> feature`` it uploads (the re-uploading pattern)."""
        blocks: list[dict[int, int]] = []
        previous_was_feature = False
        for gate in self.gates:
            if gate.feature is not None:
                if not previous_was_feature:
                    blocks.append({})
                blocks[-1][gate.wires[0]] = gate.feature
            previous_was_feature = gate.feature is not None
        return blocks


def default_observables(n_qubits: int, n_outputs: int) -> tuple[tuple[int, ...], ...]:
    """The readout rule: ``n_outputs`` distinct Z-strings on ``n_qubits`` qubits.

    * ``n_outputs <= n_qubits``: the qubits are cut into ``n_outputs`` consecutive groups and output ``a`` reads the
      product of Z over group ``a``; groups are as equal as possible, the first ``n_qubits % n_outputs`` one qubit
      larger. 4 qubits, 2 outputs: ``Z0Z1, Z2Z3`` (the paper); 6 qubits, 3 outputs: ``Z0Z1, Z2Z3, Z4Z5``;
      4 qubits, 3 outputs: ``Z0Z1, Z2, Z3``.
    * ``n_outputs > n_qubits``: every single ``Z_k``, then the pairs ``Z_j Z_k``, then the triples, ... in
      lexicographic order, until there are ``n_outputs``. 2 qubits, 3 outputs: ``Z0, Z1, Z0Z1``; 3 qubits, 5 outputs:
      ``Z0, Z1, Z2, Z0Z1, Z0Z2``. At most ``2**n_qubits - 1`` outputs (the non-trivial Z-strings).
    """
    if n_outputs < 1:
        raise ValueError(f"The readout needs at least one output, got n_outputs={n_outputs}")
    if n_outputs > 2**n_qubits - 1:
        raise ValueError(
            f"{n_qubits} qubits have only {2**n_qubits - 1} distinct Z-string observables, fewer than n_outputs={n_outputs}; "
            f"use at least {max_outputs_qubits(n_outputs)} qubits (n_qubits=) or pass observables= explicitly"
        )
    if n_outputs <= n_qubits:
        size, extra = divmod(n_qubits, n_outputs)
        groups, start = [], 0
        for a in range(n_outputs):
            width = size + (1 if a < extra else 0)
            groups.append(tuple(range(start, start + width)))
            start += width
        return tuple(groups)
    strings: list[tuple[int, ...]] = []
    for order in range(1, n_qubits + 1):
        for wires in itertools.combinations(range(n_qubits), order):
            strings.append(wires)
            if len(strings) == n_outputs:
                return tuple(strings)
    raise AssertionError("unreachable: the count was checked above")


def max_outputs_qubits(n_outputs: int) -> int:
    """The fewest qubits whose distinct Z-strings can read ``n_outputs`` outputs (``2**n - 1 >= n_outputs``)."""
    return max(1, math.ceil(math.log2(n_outputs + 1)))


def _is_wire(value: Any) -> bool:
    return isinstance(value, numbers.Integral) and not isinstance(value, bool)


def parse_observables(observables: list | tuple, n_qubits: int) -> tuple[tuple[int, ...], ...]:
    """Turn Z-strings (``"ZZII"``, character ``k`` is qubit ``k``), wire tuples or single wires (``3`` for ``Z3``)
    into wire tuples."""
    if isinstance(observables, str) or not isinstance(observables, (list, tuple)):
        raise ValueError(
            f"observables must be a list with one Z-string (e.g. 'ZZII') or wire tuple (e.g. (0, 1)) per output, got "
            f"{observables!r}"
        )
    parsed = []
    for obs in observables:
        if isinstance(obs, str):
            text = obs.upper()
            if len(text) != n_qubits or set(text) - {"Z", "I"}:
                raise ValueError(
                    f"Observable {obs!r} must be a string of {n_qubits} characters from 'Z' and 'I' (character k is qubit k)"
                )
            parsed.append(tuple(k for k, c in enumerate(text) if c == "Z"))
            continue
        wires = [obs] if _is_wire(obs) else obs
        if not isinstance(wires, (list, tuple)) or not all(_is_wire(w) for w in wires):
            raise ValueError(f"Observable {obs!r} must be a Z-string, a tuple of wire numbers or one wire number")
        parsed.append(tuple(int(w) for w in wires))
    return tuple(parsed)


def layer_feature_map(encoding: str, n_qubits: int, layer: int, n_inputs: int | None = None) -> list[int] | None:
    """Input index uploaded to each qubit in ``layer``, or ``None`` for a layer without encoding.

    With ``F = n_inputs`` inputs (default: one per qubit) and ``n`` qubits:

    * ``"cyclic"``: qubit ``k`` reads input ``(k - l s) mod F`` in layer ``l``, with the shift ``s = max(1, F - n)``.
      For ``F = n`` (the paper) this rolls the input by one position per layer; for ``F < n`` too (each input on
      several qubits); for ``F > n`` layer ``l`` uploads the consecutive inputs ``l n, ..., l n + n - 1`` (mod ``F``),
      so that every input is uploaded once ``n_layers >= ceil(F / n)``.
    * ``"standard"``: qubit ``k`` reads input ``k mod F`` in every layer (every input uploaded needs ``F <= n``).
    * ``"none"``: layer 0 as standard, no encoding afterwards.
    """
    if encoding not in ENCODINGS:
        raise ValueError(f"encoding must be one of {ENCODINGS}, got {encoding!r}")
    n_inputs = n_qubits if n_inputs is None else n_inputs
    if encoding == "none" and layer > 0:
        return None
    if encoding == "cyclic":
        shift = max(1, n_inputs - n_qubits)
        return [(k - layer * shift) % n_inputs for k in range(n_qubits)]
    return [k % n_inputs for k in range(n_qubits)]


def _checked_sizes(n_qubits: Any, n_layers: Any, n_outputs: Any, n_inputs: Any, entanglement: str) -> int:
    """Refuse sizes that are not integers or below 1 and an unknown entanglement; returns the number of inputs."""
    sizes = dict(n_qubits=n_qubits, n_layers=n_layers, n_outputs=n_outputs, n_inputs=n_inputs)
    for name, value in sizes.items():
        if value is not None and (isinstance(value, bool) or not isinstance(value, numbers.Integral)):
            raise ValueError(f"{name} must be an integer, got {value!r}")
    if n_qubits < 1 or n_layers < 1:
        raise ValueError(f"n_qubits and n_layers must be >= 1, got {n_qubits} and {n_layers}")
    if entanglement not in ENTANGLEMENTS:
        raise ValueError(f"entanglement must be one of {ENTANGLEMENTS}, got {entanglement!r}")
    n_inputs = n_qubits if n_inputs is None else int(n_inputs)
    if n_inputs < 1:
        raise ValueError(f"n_inputs must be >= 1, got {n_inputs}")
    return n_inputs


def _layer_gates(layer: int, n_qubits: int, fmap: list[int] | None, entanglement: str) -> list[Gate]:
    """One layer of the ansatz: the encoding ``Rx`` of the inputs ``fmap`` (none without encoding), ``Ry`` and ``Rz``
    on every qubit, then the CZ chain (or ring)."""
    gates = [] if fmap is None else [Gate("rx", (k,), feature=fmap[k], layer=layer) for k in range(n_qubits)]
    gates += [Gate("ry", (k,), weight=(layer * n_qubits + k) * 2, layer=layer) for k in range(n_qubits)]
    gates += [Gate("rz", (k,), weight=(layer * n_qubits + k) * 2 + 1, layer=layer) for k in range(n_qubits)]
    pairs = [(k, k + 1) for k in range(n_qubits - 1)]
    if entanglement == "ring" and n_qubits > 2:
        pairs.append((n_qubits - 1, 0))
    return gates + [Gate("cz", pair, layer=layer) for pair in pairs]


def _checked_observables(observables: list | tuple | None, n_qubits: int, n_outputs: int) -> tuple[tuple[int, ...], ...]:
    """The readout: :func:`default_observables`, or the given ones, one per output and distinct."""
    obs = default_observables(n_qubits, n_outputs) if observables is None else parse_observables(observables, n_qubits)
    if len(obs) != n_outputs:
        raise ValueError(f"Got {len(obs)} observables for n_outputs={n_outputs}; give one observable per output")
    if len({frozenset(o) for o in obs}) != len(obs):
        raise ValueError(f"The observables {obs} are not distinct: two outputs would always be equal")
    return obs


def build_circuit(
    n_qubits: int = 4,
    n_layers: int = 5,
    n_outputs: int = 2,
    encoding: str = "cyclic",
    entanglement: str = "chain",
    observables: list | tuple | None = None,
    n_inputs: int | None = None,
) -> Circuit:
    """The paper's ansatz. Per layer ``l``: ``Rx(angle[f])`` on every qubit (the input map of
    :func:`layer_feature_map`), ``Ry(weights[l, k, 0])`` and ``Rz(weights[l, k, 1])`` on every qubit ``k``, then CZ on
    ``(0, 1), ..., (n-2, n-1)`` (plus ``(n-1, 0)`` for ``entanglement="ring"``). The flattened weight index of
    ``weights[l, k, j]`` is ``(l * n_qubits + k) * 2 + j``. ``n_inputs`` input angles (default ``n_qubits``); every
    input must be uploaded at least once. The readout is :func:`default_observables` unless ``observables`` is given.
    """
    n_inputs = _checked_sizes(n_qubits, n_layers, n_outputs, n_inputs, entanglement)
    gates: list[Gate] = []
    uploaded: set[int] = set()
    for layer in range(n_layers):
        fmap = layer_feature_map(encoding, n_qubits, layer, n_inputs)
        if fmap is not None:
            uploaded.update(fmap)
        gates += _layer_gates(layer, n_qubits, fmap, entanglement)
    if len(uploaded) < n_inputs:
        missing = sorted(set(range(n_inputs)) - uploaded)
        needed = math.ceil(n_inputs / n_qubits)
        raise ValueError(
            f"With {n_inputs} inputs on {n_qubits} qubits the {encoding!r} encoding over {n_layers} layer(s) never uploads "
            f"inputs {missing[:8]}{'...' if len(missing) > 8 else ''}; use encoding='cyclic' with n_layers >= {needed}, "
            "more qubits (n_qubits=), or a classical input map (input_map='linear')"
        )
    obs = _checked_observables(observables, n_qubits, n_outputs)
    return Circuit(
        n_qubits=n_qubits,
        gates=tuple(gates),
        observables=obs,
        n_weights=n_layers * n_qubits * 2,
        n_features=n_inputs,
        description=dict(n_layers=n_layers, encoding=encoding, entanglement=entanglement),
    )
