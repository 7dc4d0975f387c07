"""The fused path: a circuit's segments as dense unitaries and diagonals (few qubits).

The circuit is compiled into two kinds of steps acting on a ``(batch, 2**n)`` complex state:

* an *encoding block* (data-dependent ``Rx`` gates on distinct qubits) is diagonal in the Hadamard basis:
  ``prod_k Rx(x_k) = H^n diag(exp(-i/2 sum_k x_k z_k)) H^n``, one elementwise product with phases computed for all
  blocks in one matmul;
* a *variational block* (trainable rotations and fixed gates, independent of the data) is one ``2**n x 2**n``
  unitary for the whole batch, built from per-qubit ``2 x 2`` products and a Kronecker product; the Hadamards of the
  neighbouring encoding blocks are folded into it: those before it into each qubit's first rotation (``R_0 H``, no
  extra product), those after it, with the trailing fixed gates, into one constant that multiplies the unitary.

The backward pass is written by hand (adjoint method): the gradient of each block unitary is reduced over the batch
in one contraction, and each rotation angle's gradient is its inner product with the derivative of the block
unitary, built in the forward pass alongside the unitary (``dR(t)/dt = R(t + pi) / 2``, one Kronecker slot per
angle), so that the whole backward is a fixed handful of batched ops.

Circuits in the *layered form* (every variational block one run of rotations, then fixed gates: the paper's
``Ry Rz`` + CZ chain) take a shorter path with the same results, since at batch 32 the cost is the number of torch
calls, not arithmetic. The qubits are taken in pairs (one by one for an odd count): a pair's Kronecker factor and
its derivatives in the pair's angles are linear in ``cos`` and ``sin`` of the signed half-angle sums
``(t_0 +- t_1 +- ...) / 2``, so one ``addmm`` + ``cos`` gives every block's features and one product per output gives
``U^T`` (each pair's entries spread over the full matrix, then one elementwise product) and the pairs' derivative
factors. The backward needs no derivative of ``U``: each angle's gradient is a bilinear form of the gradient of ``U``
with two saved factors. The backward runs on the conjugated state gradient, which needs no conjugation anywhere.
Weights the readout cannot depend on (an ``Rz`` followed only by diagonal gates,
:meth:`~sb3_bcqq.quantum.circuit.Circuit.idle_weights`) get an exact zero gradient.

Trainable weights may carry leading batch dimensions (``(P, n_weights)``): the kernel then evaluates ``P`` parameter
sets on the same inputs in one call, forward and backward (parameter-shift and SPSA evaluate their shifted sets this
way; BCQQ its Q-network, generator and target network). The cost of a call is mostly per op, not per set.
"""

from __future__ import annotations

import functools
import itertools
import math
from typing import Any

import numpy as np
import torch as th

from sb3_bcqq.quantum.circuit import ROTATIONS
from sb3_bcqq.quantum.kernel.autograd import check_first_order, outside_transforms
from sb3_bcqq.quantum.kernel.plan import KernelPlan, z_signs

# -i P for P = X, Y, Z: R_P(t) = cos(t/2) I + sin(t/2) (-i P)
_MINUS_I_PAULI = {
    "rx": np.array([[0, -1j], [-1j, 0]]),
    "ry": np.array([[0, -1], [1, 0]], dtype=complex),
    "rz": np.array([[-1j, 0], [0, 1j]]),
}


def _local_fixed(name: str) -> np.ndarray:
    if name == "h":
        return np.array([[1, 1], [1, -1]]) / math.sqrt(2)
    if name == "x":
        return np.array([[0, 1], [1, 0]], dtype=float)
    if name == "z":
        return np.diag([1.0, -1.0])
    if name == "cz":
        return np.diag([1.0, 1.0, 1.0, -1.0])
    if name == "cx":
        return np.array([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 0, 1], [0, 0, 1, 0]], dtype=float)
    if name == "swap":
        return np.array([[1, 0, 0, 0], [0, 0, 1, 0], [0, 1, 0, 0], [0, 0, 0, 1]], dtype=float)
    raise ValueError(f"Unknown fixed gate {name!r}")


def _embed(local: np.ndarray, wires: tuple[int, ...], n_qubits: int) -> np.ndarray:
    """Full ``2**n x 2**n`` matrix of a gate acting on ``wires`` (qubit 0 most significant)."""
    k = len(wires)
    dim = 2**n_qubits
    state = np.eye(dim, dtype=local.dtype).reshape([2] * n_qubits + [dim])
    out = np.tensordot(local.reshape([2] * (2 * k)), state, axes=(list(range(k, 2 * k)), list(wires)))
    out = np.moveaxis(out, list(range(k)), list(wires))
    return out.reshape(dim, dim)


class _FixedItem:
    """A run of fixed gates inside a variational block: one constant matrix."""

    def __init__(self, matrix: np.ndarray):
        self.matrix = matrix


class _RotationItem:
    """A run of trainable rotations: per qubit a sequence of depth ``r`` (shorter ones padded with identities)."""

    def __init__(self, weight_index: np.ndarray, q: np.ndarray, pad: np.ndarray):
        self.weight_index = weight_index  # (n_blocks, n, r) flattened weight index of each rotation
        self.q = q  # (n, r, 2, 2): -i P of each rotation
        self.pad = pad  # (n, r) True where the sequence is padded
        self.has_pad = bool(pad.any())
        self.right: np.ndarray | None = None  # (n_blocks, 2, 2): multiplies each qubit's first rotation from the right


class _BlockGroup:
    """Variational blocks of identical structure, built together."""

    def __init__(self, blocks: list[int], items: list):
        self.blocks = blocks  # indices of the dense steps this group builds
        self.items = items  # _RotationItem | _FixedItem, in the order they act


def _segments(circuit: Any) -> list[tuple[str, list]]:
    """The gate list as runs of one kind: ``"E"`` encoding blocks (gates that read a feature), ``"V"`` variational
    blocks (the rest)."""
    segments: list[tuple[str, list]] = []
    for gate in circuit.gates:
        kind = "E" if gate.feature is not None else "V"
        if not segments or segments[-1][0] != kind:
            segments.append((kind, []))
        segments[-1][1].append(gate)
    if segments[-1][0] == "E":
        raise ValueError("The circuit ends with an encoding block; add a gate after it (its readout is Z-diagonal)")
    return segments


def _steps(segments: list[tuple[str, list]], n_features: int, z: np.ndarray) -> tuple[np.ndarray, list, list[list]]:
    """The encoding phases ``(n_features, n_encodings 2**n)`` (per encoding block, each feature's ``Z`` signs summed
    over the qubits it is uploaded to), the steps (``("diag", encoding)`` and ``("dense", block)`` in circuit order)
    and the gates of each variational block."""
    dim = z.shape[0]
    enc_phase = np.zeros((n_features, 0))
    steps: list[tuple[str, int]] = []
    blocks: list[list] = []
    for kind, gates in segments:
        if kind == "V":
            steps.append(("dense", len(blocks)))
            blocks.append(gates)
            continue
        wires = [g.wires[0] for g in gates]
        if any(g.name != "rx" for g in gates) or len(set(wires)) != len(wires):
            raise ValueError(
                "An encoding block must be Rx gates on distinct qubits; separate repeated uploads with a trainable "
                f"or fixed gate (got {[(g.name, g.wires) for g in gates]})"
            )
        block_phase = np.zeros((n_features, dim))
        for g in gates:
            block_phase[g.feature] += z[:, g.wires[0]]
        steps.append(("diag", enc_phase.shape[1] // dim))
        enc_phase = np.concatenate([enc_phase, block_phase], axis=1)
    return enc_phase, steps, blocks


def _basis_changes(steps: list[tuple[str, int]], n_blocks: int, n_qubits: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per variational block the Hadamard basis change of the encoding before it (``pre``) and after it (``post``),
    the identity where there is none, ``(n_blocks, 2**n, 2**n)`` each; and the start state: ``|0...0>``, or its
    Hadamard transform when the circuit begins with an encoding block."""
    dim = 2**n_qubits
    h_all = np.array([[1.0]])
    for _ in range(n_qubits):
        h_all = np.kron(h_all, _local_fixed("h"))
    pre = np.stack([np.eye(dim)] * n_blocks)
    post = np.stack([np.eye(dim)] * n_blocks)
    for i, (kind, v) in enumerate(steps):
        if kind != "dense":
            continue
        if i > 0 and steps[i - 1][0] == "diag":
            pre[v] = h_all
        if i + 1 < len(steps) and steps[i + 1][0] == "diag":
            post[v] = h_all
    start = np.zeros(dim)
    if steps[0][0] == "diag":
        start[:] = 1.0 / math.sqrt(dim)
    else:
        start[0] = 1.0
    return pre, post, start


def _same_structure(blocks: list[list]) -> list[list[int]]:
    """The variational blocks grouped by structure (gate names and wires), in order of first appearance."""
    by_signature: dict = {}
    for v, gates in enumerate(blocks):
        by_signature.setdefault(tuple((g.name, g.wires) for g in gates), []).append(v)
    return list(by_signature.values())


def _block_group(members: list[int], blocks: list[list], n_qubits: int) -> _BlockGroup:
    """The items of blocks of one structure: runs of rotations (per qubit, their positions in the block) and runs of
    fixed gates (one matrix each)."""
    gates = blocks[members[0]]
    items: list = []  # ("rot", [per-qubit list of gate positions]) | ("fixed", matrix)
    for pos, g in enumerate(gates):
        if g.name in ROTATIONS:
            if not items or items[-1][0] != "rot":
                items.append(("rot", [[] for _ in range(n_qubits)]))
            items[-1][1][g.wires[0]].append(pos)
        else:
            full = _embed(_local_fixed(g.name), g.wires, n_qubits)
            if items and items[-1][0] == "fixed":
                items[-1] = ("fixed", full @ items[-1][1])
            else:
                items.append(("fixed", full))
    compiled: list[Any] = []
    for kind, payload in items:
        if kind == "fixed":
            compiled.append(_FixedItem(payload))
        else:
            compiled.append(_rotation_item(payload, members, blocks, n_qubits))
    return _BlockGroup(members, compiled)


def _rotation_item(positions: list[list[int]], members: list[int], blocks: list[list], n_qubits: int) -> _RotationItem:
    """A run of rotations from each qubit's gate positions in the blocks ``members`` (of one structure)."""
    depth = max(len(seq) for seq in positions)
    weight_index = np.zeros((len(members), n_qubits, depth), dtype=np.int64)
    pad = np.ones((n_qubits, depth), dtype=bool)
    q = np.zeros((n_qubits, depth, 2, 2), dtype=complex)
    for k, seq in enumerate(positions):
        for j, pos in enumerate(seq):
            pad[k, j] = False
            q[k, j] = _MINUS_I_PAULI[blocks[members[0]][pos].name]
            for b, v in enumerate(members):
                weight_index[b, k, j] = blocks[v][pos].weight
    return _RotationItem(weight_index, q, pad)


def _fold_constants(groups: list[_BlockGroup], pre: np.ndarray, post: np.ndarray) -> None:
    """Fold the fixed parts around each block into its items and ``post`` (in place), so that the dense steps are
    ``post @ U``: a trailing fixed item (the entangler) into ``post``, and the block's leading Hadamards (the basis
    change of the encoding before it) into its first item: the first rotation of every qubit (``R_0 -> R_0 H``) or
    the leading fixed matrix."""
    dim = pre.shape[-1]
    for group in groups:
        if len(group.items) > 1 and isinstance(group.items[-1], _FixedItem):
            fixed = group.items.pop().matrix
            for v in group.blocks:
                post[v] = post[v] @ fixed
    for group in groups:
        first = group.items[0]
        folded = [not np.allclose(pre[v], np.eye(dim)) for v in group.blocks]
        if isinstance(first, _FixedItem):
            first.matrix = np.stack([first.matrix @ pre[v] for v in group.blocks])  # per block (nb, D, D)
        elif any(folded):
            first.right = np.stack([_local_fixed("h") if f else np.eye(2) for f in folded])  # per block (nb, 2, 2)


class FusedPath:
    """The fused simulation path of a :class:`~sb3_bcqq.quantum.kernel.plan.KernelPlan` (see the module docstring).

    It holds no parameters and no state: its constants follow the dtype and device of the tensors it is called with
    (float32 -> complex64, float64 -> complex128). :meth:`expectations` gives exact expectation values with a
    hand-written backward; :meth:`probabilities` the outcome distribution (for shot sampling).

    :param plan: the compiled plan
    """

    name = "fused"

    def __init__(self, plan: KernelPlan):
        circuit = plan.circuit
        self.plan = plan
        self.circuit = circuit
        self.idle_weights = circuit.idle_weights()  # their gradient is set to exactly 0
        n = circuit.n_qubits
        self.n_qubits = n
        self.dim = dim = 2**n
        self.n_weights = circuit.n_weights
        self.n_features = circuit.n_features
        z = z_signs(n)
        self.segments = _segments(circuit)  # (kind, gates) runs: "E" encoding blocks, "V" variational blocks
        enc_phase, self.steps, blocks = _steps(self.segments, circuit.n_features, z)
        self.n_encodings = enc_phase.shape[1] // dim
        self.n_blocks = len(blocks)
        pre, post, self._start = _basis_changes(self.steps, self.n_blocks, n)
        self.groups = [_block_group(members, blocks, n) for members in _same_structure(blocks)]
        _fold_constants(self.groups, pre, post)
        self._post = post
        self._layered = self._is_layered()
        self._enc_half = 0.5 * enc_phase
        self._obs = np.stack([np.prod(z[:, list(o)], axis=1) for o in circuit.observables], axis=1)
        self._runtimes: dict = {}

    def _is_layered(self) -> bool:
        """Whether the circuit has the layered form (the paper's circuit): every variational block one run of
        rotations of one structure, no padding, depth at most 3; its unitaries and all their angle derivatives then
        come from one product chain."""
        group = self.groups[0]
        return (
            len(self.groups) == 1
            and group.blocks == list(range(self.n_blocks))
            and len(group.items) == 1
            and isinstance(group.items[0], _RotationItem)
            and not group.items[0].has_pad
            and group.items[0].q.shape[1] <= 3
        )

    def _layered_plan(self) -> list[tuple[int, int]]:
        """The steps as ``(encoding or -1, dense step)`` pairs: every encoding is followed by a dense step."""
        plan, pending = [], -1
        for kind, i in self.steps:
            if kind == "diag":
                pending = i
            else:
                plan.append((pending, i))
                pending = -1
        return plan

    @staticmethod
    def _group_size(n_qubits: int) -> int:
        """Qubits per group of the layered form: pairs when they divide the register, else single qubits."""
        return 2 if n_qubits % 2 == 0 else 1

    def _layered_chain(self, item: _RotationItem) -> dict:
        """The layered form's constants: per group of ``g`` consecutive qubits (:meth:`_group_size`), the linear maps
        from trigonometric features of its ``m = g r`` angles to its Kronecker factor ``V = F_0 (x) ... (x) F_{g-1}``
        (``F_k = R_{r-1} ... R_0``, a folded Hadamard on the right) and to its derivatives.

        A product of one ``cos`` or ``sin`` of every half angle is a sum of ``cos`` and ``sin`` of signed half-angle
        sums, so ``V`` and its derivatives are linear in the ``2**m`` features ``cos(t A + offset)``: ``A`` holds the
        half-sums ``(t_0 +- t_1 +- ...) / 2`` twice, ``offset`` is 0 (``cos``) or ``-pi/2`` (``sin``). The maps are
        fitted exactly (least squares on random angles, residual checked) once per distinct group, and laid out as
        real matrices (interleaved re, im) whose outputs are ready to multiply:

        * ``feat_map`` ``(n_weights, G, nb, 2**m)``, ``feat_offset``: the weights to every group's feature arguments
          (the weights' order and sharing folded in);
        * ``value`` ``(G, [nb,] 2**m, 2 d D)``: ``V^T`` (``d = 2**g``) spread over the columns of ``U^T``, entry
          ``[r, c]`` = ``V^T[r, c_i]`` (``c_i``: the group's bits of ``c``), whose Kronecker product over the groups'
          rows with the columns shared, ``U^T[(r_0, r_1, ...), c] = prod_i value_i[r_i, c]``, is one elementwise
          product along rows of ``D`` (a Kronecker product of the ``d x d`` factors multiplies along rows of ``d``,
          far more, shorter loops); with few qubits ``value_wide`` ``(G, [nb,] 2**m, 2 D**2)``: each group's
          entries spread over all of ``U^T`` (its product over the groups, elementwise, is ``U^T``);
        * ``slots`` ``(G, [nb,] 2**m, n_slots 2 d**2)``: for every derivative slot (an angle, in the weights' order)
          the group's factor of ``dU/dt`` (a Kronecker product): ``dV/dt`` on the angle's group, ``V`` on the
          others, in the outer layout ``(r_0, c_0, r_1, c_1, ...)``."""
        n, depth = item.q.shape[:2]
        size = self._group_size(n)
        m, groups, gdim = size * depth, n // size, 2**size
        signs = np.array([(1, *s) for s in itertools.product((1.0, -1.0), repeat=m - 1)]).reshape(-1, m).T
        angle_map = np.concatenate([0.5 * signs, 0.5 * signs], axis=1)  # (m, 2**m)
        n_feat = angle_map.shape[1]
        offset = np.concatenate([np.zeros(n_feat // 2), np.full(n_feat // 2, -math.pi / 2)])
        rights = item.right if item.right is not None else np.eye(2)[None]
        samples = np.random.default_rng(0).uniform(-2 * math.pi, 2 * math.pi, (4 * n_feat, m))
        features = np.cos(samples @ angle_map + offset)
        eye = np.eye(2)

        def factor(k: int, t: np.ndarray, deriv: int, right: np.ndarray) -> np.ndarray:
            out = right
            for j in range(depth):
                c, s = math.cos(t[j] / 2), math.sin(t[j] / 2)
                out = (0.5 * (-s * eye + c * item.q[k, j]) if j == deriv else c * eye + s * item.q[k, j]) @ out
            return out

        def outer(mats: list) -> np.ndarray:
            return functools.reduce(np.multiply.outer, [a.reshape(-1) for a in mats]).reshape(-1)

        fits: dict = {}

        def fit(i: int, right: np.ndarray) -> np.ndarray:
            """``(2**m, 2 + m, d**2)`` complex: ``V^T`` (matrix layout), ``V`` and ``dV/dt_a`` (outer layout)."""
            qubits = range(i * size, (i + 1) * size)
            key = (right.tobytes(), item.q[i * size : (i + 1) * size].tobytes())
            if key not in fits:
                rows = []
                for t in samples.reshape(-1, size, depth):
                    fs = [factor(k, t[kl], -1, right) for kl, k in enumerate(qubits)]
                    out = [functools.reduce(np.kron, fs).T.reshape(-1), outer(fs)]
                    for kl, k in enumerate(qubits):
                        for j in range(depth):
                            out.append(outer([factor(k, t[kl], j, right) if x == kl else f for x, f in enumerate(fs)]))
                    rows.append(np.concatenate(out))
                target = np.array(rows)
                solved = np.linalg.lstsq(features.astype(complex), target, rcond=None)[0]
                if np.abs(features @ solved - target).max() > 1e-10:
                    raise RuntimeError("The layered form's chain fit is not exact; please report this as a bug")
                fits[key] = solved.reshape(n_feat, 2 + m, gdim * gdim)
            return fits[key]

        chain = np.stack([np.stack([fit(i, right) for right in rights]) for i in range(groups)])  # (G, nb', F, 2+m, d*d)
        if np.allclose(chain, chain[:, :1]):
            chain = chain[:, 0]  # the same on every block: (G, F, 2 + m, d*d)
        # the derivative slots' operands: the derivative (output 2 + a) on the slot's group, else V (output 1)
        which = np.ones((groups, groups * m), dtype=np.int64)
        for i in range(groups):
            which[i, i * m : (i + 1) * m] = 2 + np.arange(m)
        slots = np.stack([chain[i][..., which[i], :] for i in range(groups)])  # (G, [nb,] F, n_slots, d*d)
        # U^T[c, r] = prod_i V_i^T[c_i, r_i] (c_i, r_i: group i's bits of the column and row indices)
        dim = 2**n
        bits = (np.arange(dim)[:, None] >> (n - 1 - np.arange(n))[None, :]) & 1  # (D, n), qubit 0 most significant
        gbits = bits.reshape(dim, groups, size) @ (2 ** np.arange(size)[::-1])  # (D, G): group i's part of an index
        wide = np.stack(
            [chain[i][..., 0, (gbits[:, None, i] * gdim + gbits[None, :, i]).reshape(-1)] for i in range(groups)]
        )  # (G, [nb,] F, D * D): entry (c, r) of U^T
        spread = np.stack(
            [chain[i][..., 0, (np.arange(gdim)[:, None] * gdim + gbits[None, :, i]).reshape(-1)] for i in range(groups)]
        )  # (G, [nb,] F, d * D): V_i^T[r, c_i] at [r, c] (c_i: group i's bits of the column c)
        # the weights to the feature arguments of each (group, block): angle a of group i in block b is weight
        # weight_index[b, i g + a // r, a % r]
        nb = item.weight_index.shape[0]
        feat_map = np.zeros((self.n_weights, groups, nb, n_feat))
        for b in range(nb):
            for i in range(groups):
                for a, wi in enumerate(item.weight_index[b, i * size : (i + 1) * size].reshape(-1)):
                    feat_map[wi, i, b] += angle_map[a]
        interleave = lambda c: np.stack([c.real, c.imag], axis=-1).reshape(*c.shape[:-1], -1)  # noqa: E731
        return dict(
            feat_map=feat_map.reshape(self.n_weights, -1),
            feat_offset=np.tile(offset, groups * nb),
            value=interleave(spread),
            value_wide=interleave(wide) if groups > 1 and dim * dim * groups * n_feat <= 2**16 else None,
            slots=interleave(slots).reshape(*slots.shape[:-2], -1),
            groups=(groups, gdim, n_feat),
        )

    # ------------------------------------------------------------------ constants per dtype and device
    def _runtime(self, dtype: th.dtype, device: th.device) -> dict:
        """All constants as tensors of ``dtype`` (and its complex counterpart) on ``device``, made once.

        Constants are kept in float64 and cast on first use: a float32 copy cast to float64 later would carry float32
        rounding (``1/sqrt(8)`` for three qubits)."""
        key = (dtype, device)
        rt = self._runtimes.get(key)
        if rt is not None:
            return rt
        if dtype.is_complex:  # the same constants, found by a state's dtype
            return self._runtime(th.float64 if dtype == th.complex128 else th.float32, device)
        if th._C._are_functorch_transforms_active():  # made as plain tensors, to be cached
            with outside_transforms():
                return self._runtime(dtype, device)
        cdtype = th.complex128 if dtype == th.float64 else th.complex64
        # contiguous copies: a transposed constant makes every product with it slower
        real = lambda a: th.as_tensor(np.array(a, dtype=np.float64), dtype=dtype, device=device).contiguous()  # noqa: E731
        cplx = lambda a: th.as_tensor(np.array(a, dtype=np.complex128), dtype=cdtype, device=device).contiguous()  # noqa: E731
        index = lambda a: th.as_tensor(np.asarray(a, dtype=np.int64), device=device)  # noqa: E731
        groups = [
            (index(group.blocks), [self._item_constants(item, real, cplx, index, device) for item in group.items])
            for group in self.groups
        ]
        layered = self._layered_constants(real, cplx, index) if self._layered else None
        rt = dict(
            cdtype=cdtype,
            enc=real(self._enc_half),
            signs=real(self._obs),
            signs_real=real(np.repeat(self._obs, 2, 0)),  # (2 D, n_obs): the readout on the interleaved real view
            idle=real(np.isin(np.arange(self.n_weights), self.idle_weights, invert=True)) if self.idle_weights else None,
            start=cplx(self._start),
            post=cplx(self._post),
            post_h=cplx(np.conj(np.swapaxes(self._post, -1, -2))),
            groups=groups,
            single=len(self.groups) == 1 and self.groups[0].blocks == list(range(self.n_blocks)),
            layered=layered,
        )
        self._runtimes[key] = self._runtimes[(cdtype, device)] = rt
        return rt

    def _item_constants(self, item: Any, real: Any, cplx: Any, index: Any, device: th.device) -> tuple:
        """A block item's constants: ``("fixed", matrix)``, or for a run of rotations ``("rot", weight index, flat
        weight index, basis, derivative basis, padding mask, slot mask)``."""
        if isinstance(item, _FixedItem):
            return ("fixed", cplx(item.matrix))
        # R = c I + s (-iP) written as [c, s] @ basis, the 2 x 2 entries interleaved (re, im); with a folded Hadamard the
        # first rotation of each qubit is R H = c H + s (-iP) H, per block
        terms = np.stack([np.broadcast_to(np.eye(2), item.q.shape), item.q], axis=-3).astype(complex)
        if item.right is not None:
            terms = np.repeat(terms[None], len(item.right), axis=0)  # (nb, n, r, 2, 2, 2)
            terms[:, :, 0] = terms[:, :, 0] @ item.right[:, None, None]
        flat = terms.reshape(*terms.shape[:-2], 4)
        basis = np.zeros((*flat.shape[:-1], 8))
        basis[..., 0::2], basis[..., 1::2] = flat.real, flat.imag
        # [c, s] @ rot90 = [-s, c]: R(t + pi) = 2 dR/dt, so that [c, s] @ (0.5 rot90 @ basis) is dR/dt
        basis_shift = np.array([[0.0, 1.0], [-1.0, 0.0]]) @ basis
        basis_shift[..., item.pad, :, :] = 0.0  # the derivative of a padded identity is 0
        r = item.q.shape[1]
        # slot k * r + j holds the Kronecker product with factor k replaced by its derivative in angle j
        slot_qubit = np.repeat(np.arange(self.n_qubits), r)
        slot_mask = slot_qubit[:, None] == np.arange(self.n_qubits)[None, :]
        return (
            "rot",
            index(item.weight_index),
            index(item.weight_index.reshape(-1)),
            real(basis),
            real(0.5 * basis_shift),
            th.as_tensor(item.pad, device=device) if item.has_pad else None,
            th.as_tensor(slot_mask[:, :, None, None], device=device),
        )

    def _layered_constants(self, real: Any, cplx: Any, index: Any) -> dict:
        """The layered form's constants (:meth:`_layered_chain`) as tensors, with the gather into the derivatives'
        outer layout, the encodings' phase maps and the readout's gradient signs."""
        item = self.groups[0].items[0]
        n, dim = self.n_qubits, self.dim
        consts = self._layered_chain(item)
        # the derivatives' factors are in the outer layout, indexed (r_0, c_0, r_1, c_1, ...): one gather brings a
        # block's gradient, a matrix, into that layout
        bits = np.arange(dim * dim).reshape([2] * (2 * n))
        to_outer = bits.transpose([v for k in range(n) for v in (k, n + k)]).reshape(-1)
        # the gradient is used transposed, (group 0's index, the rest's) -> (the rest's, group 0's)
        gdim = consts["groups"][1]
        to_outer = to_outer.reshape(gdim * gdim, -1).T.reshape(-1)
        return dict(
            groups=consts["groups"],  # number of groups, group dimension, features per group
            n_slots=item.weight_index[0].size,
            to_outer=index(to_outer),
            identity=np.array_equal(item.weight_index.reshape(-1), np.arange(self.n_weights)),  # a view, no gather
            flat_index=index(item.weight_index.reshape(-1)),
            feat_map=real(consts["feat_map"]),
            feat_offset=real(consts["feat_offset"]),
            value=real(consts["value"]),
            value_wide=None if consts["value_wide"] is None else real(consts["value_wide"]),
            slots=real(consts["slots"]),
            post_t=cplx(np.swapaxes(self._post, -1, -2)),
            # (basis state, re | im) columns per encoding: exp(-i h) = cos(h) + i cos(h + pi/2)
            enc_single=real(np.repeat(self._enc_half, 2, -1)),
            offset_single=real(np.tile([0.0, math.pi / 2], self.n_encodings * dim)),
            # (n_obs, D): the conjugated state gradient is 2 (grad @ signs^T) conj(psi)
            signs_grad=real(2.0 * self._obs.T),
            plan=self._layered_plan(),
        )

    # ------------------------------------------------------------------ forward
    @staticmethod
    def _rotations(cs: th.Tensor, basis: th.Tensor) -> th.Tensor:
        """``(..., n, r, 2, 2)`` complex rotations from ``cs = [cos(t/2), sin(t/2)]`` of shape ``(..., n, r, 2)``."""
        flat = (cs.unsqueeze(-1) * basis).sum(dim=-2)  # (..., n, r, 8)
        return th.view_as_complex(flat.view(*flat.shape[:-1], 2, 2, 2))

    def _build_group(self, rt: dict, gi: int, weights: th.Tensor, save: bool = False):
        """Unitaries ``(..., n_blocks, D, D)`` of group ``gi`` for flattened weights ``(..., n_weights)``; with ``save``
        also, per item, the derivative unitaries ``(n_blocks, n r, D, D)`` and the running products (backward)."""
        _, items = rt["groups"][gi]
        lead = (*weights.shape[:-1], len(self.groups[gi].blocks))
        dim = self.dim
        unitary = None
        cache: list = []
        for item in items:
            if item[0] == "fixed":
                unitary = item[1].expand(*lead, dim, dim) if unitary is None else item[1] @ unitary
                cache.append(None)
                continue
            _, widx, _, basis, basis_shift, pad, slot_mask = item
            half = 0.5 * weights[..., widx]  # (..., nb, n, r)
            cs = th.stack([th.cos(half), th.sin(half)], dim=-1)
            if pad is not None:
                cs = cs.masked_fill(pad[..., None], 0.0).masked_fill(th.stack([pad, th.zeros_like(pad)], -1), 1.0)
            rot = self._rotations(cs, basis)  # (..., nb, n, r, 2, 2)
            depth = rot.shape[-3]
            prefix = [rot[..., 0, :, :]]  # prefix[j] = R_j ... R_0
            for j in range(1, depth):
                prefix.append(rot[..., j, :, :] @ prefix[-1])
            factors = prefix[-1]  # (..., nb, n, 2, 2)
            kron = self._kron_pieces(factors.unbind(-3))
            if save:
                # du/dt_j = (R_{r-1} ... R_{j+1}) R'_j (R_{j-1} ... R_0)
                shifted = self._rotations(cs, basis_shift)
                d_us, left = [], None
                for j in range(depth - 1, -1, -1):
                    d_u = shifted[..., j, :, :] if j == 0 else shifted[..., j, :, :] @ prefix[j - 1]
                    d_us.append(d_u if left is None else left @ d_u)
                    left = rot[..., j, :, :] if left is None else left @ rot[..., j, :, :]
                d_u = th.stack(d_us[::-1], dim=-3).flatten(-4, -3)  # (nb, n r, 2, 2), slot k r + j
                slots = th.where(slot_mask, d_u[..., :, None, :, :], factors[..., None, :, :, :])  # (nb, n r, n, 2, 2)
            before = unitary
            unitary = kron if unitary is None else kron @ unitary
            if save:
                cache.append((self._kron_pieces(slots.unbind(-3)), before, unitary))
        return unitary, cache

    @staticmethod
    def _kron_pieces(pieces) -> th.Tensor:
        """Kronecker product ``(..., D, D)`` of a sequence of matrices ``(..., d, d)`` (piece 0 most significant)."""
        first, *rest = pieces
        out = first
        for p in rest:  # plain views, not indexing: at these sizes the Python-side indexing costs more than the product
            a, b = out.shape[-1], p.shape[-1]
            lead = out.shape[:-2]
            out = (out.reshape(*lead, a, 1, a, 1) * p.reshape(*lead, 1, b, 1, b)).view(*lead, a * b, a * b)
        return out

    @staticmethod
    def _outer_pieces(pieces) -> th.Tensor:
        """Flat outer product ``(..., k**G)`` of a sequence of ``G`` vectors ``(..., k)`` (piece 0 slowest)."""
        first, *rest = pieces
        out = first
        for p in rest:
            out = (out.unsqueeze(-1) * p.unsqueeze(-2)).flatten(-2)
        return out

    @staticmethod
    def _apply_chain(feats: th.Tensor, matrix: th.Tensor, nb: int) -> th.Tensor:
        """The chain outputs ``(G, nb S, k)`` (block-major) of the features ``(G, nb S, F)`` for a chain matrix shared
        by the blocks ``(G, F, k)`` or per block ``(G, nb, F, k)``."""
        if matrix.dim() == 3:
            return th.bmm(feats, matrix)
        groups, rows, n_feat = feats.shape
        return (feats.view(groups, nb, rows // nb, n_feat) @ matrix).view(groups, rows, -1)

    def _build_layered(self, lay: dict, weights: th.Tensor, save: bool = False, lead: tuple | None = None):
        """The layered form's dense steps for weights ``(..., n_weights)``, block-major, transposed and contiguous
        (the state is a row vector: ``psi @ mt[v]``): ``(n_blocks, ..., D, D)``; with ``save`` also the slot
        operands of the derivatives (:meth:`_layered_chain`), ``(G, n_blocks S, n r, d**2)``. Up to 4 sets build
        ``U^T`` from the spread-out group entries (one elementwise product) where available, more sets as a Kronecker
        product of the groups' factors (far less arithmetic for many sets). Written for few
        torch calls: at batch 32 each costs more than its arithmetic. ``lead``: the set dimensions if not
        ``weights.shape[:-1]`` (``()`` for one set given as ``(1, n_weights)``)."""
        if lead is None:
            lead = weights.shape[:-1]
        sets = math.prod(lead)
        nb = self.n_blocks
        groups, gdim, n_feat = lay["groups"]
        dim = self.dim
        w2 = weights if weights.dim() == 2 else weights.reshape(sets, -1)
        feats = th.cos(th.addmm(lay["feat_offset"], w2, lay["feat_map"]))
        if sets == 1:
            feats = feats.view(groups, nb, n_feat)
        else:  # (S, G, nb, F) -> (G, nb S, F)
            feats = feats.view(sets, groups, nb, n_feat).permute(1, 2, 0, 3).reshape(groups, nb * sets, n_feat)
        if sets <= 4 and lay["value_wide"] is not None:
            pieces = self._apply_chain(feats, lay["value_wide"], nb)
            first, *rest = th.view_as_complex(pieces.view(groups, nb * sets, dim * dim, 2)).unbind(0)
            for p in rest:
                first = first * p  # U^T, entry by entry
        else:
            pieces = th.view_as_complex(self._apply_chain(feats, lay["value"], nb).view(groups, nb * sets, gdim, dim, 2))
            first = pieces[0]
            if groups > 1:  # U^T: the product over the groups' row bits, the columns shared
                shape = [nb * sets] + [1] * groups + [dim]
                for i, p in enumerate(pieces.unbind(0)):
                    shape[1 + i] = gdim
                    first = p.view(shape) if i == 0 else first * p.view(shape)
                    shape[1 + i] = 1
        mt = th.bmm(first.view(nb, sets * dim, dim), lay["post_t"])
        if lead:
            mt = mt.view(nb, *lead, dim, dim)
        if not save:
            return mt
        slots = self._apply_chain(feats, lay["slots"], nb).view(groups, nb * sets, lay["n_slots"], gdim * gdim, 2)
        return mt, th.view_as_complex(slots)

    def _layered_statevector(
        self, rt: dict, angles: th.Tensor, weights: th.Tensor, save: bool, mt: th.Tensor | None, lead: tuple
    ):
        """Final state of the layered form for weights ``(*lead, n_weights)`` (or ``(1, n_weights)`` with
        ``lead = ()``); with ``save`` also what :meth:`_layered_backward` needs. ``mt``: the block-major dense steps if
        already made."""
        lay = rt["layered"]
        if save:
            mt, slots = self._build_layered(lay, weights, save=True, lead=lead)
        elif mt is None:
            mt = self._build_layered(lay, weights, lead=lead)
        dense = mt.unbind(0)
        batch, dim = angles.shape[0], self.dim
        diags: tuple[th.Tensor, ...] = ()
        if self.n_encodings:
            ph = th.cos(th.addmm(lay["offset_single"], angles, lay["enc_single"]))
            diags = th.view_as_complex(ph.view(batch, self.n_encodings, dim, 2)).unbind(1)
        start = rt["start"]
        psi = None
        ins = []
        for e, v in lay["plan"]:
            if e >= 0:
                psi = diags[e] * (start if psi is None else psi)
            elif psi is None:
                psi = start.expand(batch, dim)
            ins.append(psi)
            psi = psi @ dense[v]
        if not save:
            return psi, None
        return psi, (mt, slots, diags, ins)

    def _layered_backward(self, rt: dict, grad_out: th.Tensor, psi: th.Tensor, saved, weights: th.Tensor, need_angles: bool):
        """The layered form's backward pass with the conjugated state gradient ``h = conj(g)``: its recursion needs no
        conjugate (``h <- (h @ U) * diag``), and ``conj(dL/dU) = sum_b h_b^T in_b`` is one batched product.

        Each angle's gradient ``Re <conj(dL/dK), dK/dt>`` is a bilinear form: with ``K`` split into group 0 and the
        rest, ``dK/dt = a (x) b`` (the saved slot operands, :meth:`_layered_chain`), it is ``Re a^T G b`` for
        ``G = conj(dL/dK)`` in the outer layout, so the derivatives of ``K`` are never formed."""
        lay = rt["layered"]
        mt, slots, diags, ins = saved
        lead = psi.shape[:-2]
        batch, dim = psi.shape[-2:]
        nb, sets = self.n_blocks, lead.numel()
        h = th.conj_physical(psi) * (grad_out @ lay["signs_grad"])
        dense = th.transpose_copy(mt, -1, -2).unbind(0)
        plan = lay["plan"]
        hys: list[Any] = [None] * nb
        gph = [None] * self.n_encodings
        for pos in range(len(plan) - 1, -1, -1):
            e, v = plan[pos]
            hys[v] = h
            if pos == 0 and not need_angles:
                break
            h = h @ dense[v]
            if e >= 0:
                if need_angles:
                    gph[e] = (h * ins[pos]).imag  # dL/dphase = Im(conj(g) * out)
                h = h * diags[e]
        if lead:
            ins_all = th.stack([x.expand_as(psi) for x in ins]).view(nb * sets, batch, dim)
            hys_all = th.stack(hys).view(nb * sets, batch, dim)
        else:
            ins_all, hys_all = th.stack(ins), th.stack(hys)
        g_conj = th.bmm(hys_all.mT, ins_all)  # conj(dL/dU), summed over the batch
        if sets == 1:
            g_conj = th.bmm(lay["post_t"], g_conj)  # conj(dL/dK)
        else:
            g_conj = lay["post_t"].unsqueeze(1) @ g_conj.view(nb, sets, dim, dim)
        g_outer = g_conj.view(nb * sets, dim * dim).index_select(-1, lay["to_outer"])
        first, *rest = slots.unbind(0)  # (nb S, n_slots, d**2) per group
        if rest:
            other = self._outer_pieces(rest)
            g_outer = th.bmm(other, g_outer.view(nb * sets, -1, first.shape[-1]))  # (nb S, n_slots, d**2)
        else:
            g_outer = g_outer.unsqueeze(-2)
        grad = (first * g_outer).real.sum(-1)
        grad = grad.view(-1) if sets == 1 else grad.view(nb, sets, -1).transpose(0, 1).reshape(*lead, -1)
        if not lay["identity"]:
            grad = weights.new_zeros(*lead, self.n_weights).index_add_(-1, lay["flat_index"], grad)
        return self._angle_gradient(rt, gph, psi) if need_angles else None, grad

    def unitaries(self, weights: th.Tensor, save: bool = False):
        """Dense steps ``(..., n_blocks, D, D)`` (block unitaries with the neighbouring Hadamards folded in) for
        flattened weights ``(..., n_weights)``; with ``save`` also the per-group caches of the backward pass."""
        rt = self._runtime(weights.dtype, weights.device)
        if rt["layered"] is not None and not save:  # views of contiguous transposes
            return self._build_layered(rt["layered"], weights).movedim(0, -3).mT
        caches = []
        built: list[Any] = [None] * self.n_blocks
        for gi, group in enumerate(self.groups):
            block_u, cache = self._build_group(rt, gi, weights, save=save)
            caches.append((cache, block_u))
            if not rt["single"]:
                for j, v in enumerate(group.blocks):
                    built[v] = block_u[..., j, :, :]
        stacked = block_u if rt["single"] else th.stack(built, dim=-3)
        mats = rt["post"] @ stacked
        return (mats, caches) if save else mats

    def phases(self, angles: th.Tensor) -> th.Tensor:
        """Encoding diagonals ``(B, n_encodings, D)`` for input angles ``(B, n_features)``."""
        half = angles @ self._runtime(angles.dtype, angles.device)["enc"]
        half = half.view(angles.shape[0], self.n_encodings, self.dim)
        return th.complex(th.cos(half), -th.sin(half))

    def statevector(
        self,
        angles: th.Tensor,
        weights: th.Tensor,
        save: bool = False,
        mats: th.Tensor | None = None,
        single_set: bool = False,
    ):
        """Final state ``(..., B, D)`` for input angles ``(B, n_features)`` and weights ``(..., n_weights)`` (with
        ``single_set``: one set in any shape, as in :meth:`expectations`); with ``save`` also the intermediates the
        backward pass needs; ``mats`` are ``unitaries(weights)`` if already made."""
        if angles.dim() != 2 or angles.shape[1] != self.n_features:
            raise ValueError(f"Expected input angles of shape (batch, {self.n_features}), got {tuple(angles.shape)}")
        rt = self._runtime(weights.dtype, weights.device)
        if single_set:
            if weights.numel() != self.n_weights:
                raise ValueError(f"Expected one parameter set of {self.n_weights} weights, got shape {tuple(weights.shape)}")
            weights = weights.reshape((1, self.n_weights) if rt["layered"] is not None else (self.n_weights,))
        elif weights.shape[-1] != self.n_weights:
            raise ValueError(f"Expected weights of shape (..., {self.n_weights}), got {tuple(weights.shape)}")
        if rt["layered"] is not None:
            mt = None if mats is None else mats.mT.movedim(-3, 0)
            return self._layered_statevector(rt, angles, weights, save, mt, () if single_set else weights.shape[:-1])
        if save:
            mats, caches = self.unitaries(weights, save=True)
        elif mats is None:
            mats = self.unitaries(weights)
        diags = self.phases(angles).unbind(1) if self.n_encodings else ()
        psi = rt["start"].expand(*weights.shape[:-1], angles.shape[0], self.dim)
        mats_t = mats.mT.unbind(-3)
        ins, outs = [], {}
        for kind, i in self.steps:
            if kind == "diag":
                psi = diags[i] * psi
                outs[i] = psi
            else:
                ins.append(psi)
                psi = psi @ mats_t[i]
        if not save:
            return psi, None
        return psi, (mats, diags, ins, outs, caches)

    def probabilities(self, angles: th.Tensor, weights: th.Tensor, mats: th.Tensor | None = None) -> th.Tensor:
        """Exact outcome probabilities ``(..., B, D)`` (no gradient); ``mats``: ``unitaries(weights)`` if made."""
        with th.no_grad():
            psi, _ = self.statevector(angles, weights, mats=mats)
            return th.view_as_real(psi).square().sum(-1)

    def readout(self, psi: th.Tensor) -> th.Tensor:
        """Expectation values ``(..., B, n_obs)`` of the observables in the state ``psi`` ``(..., B, D)``:
        ``sum_b |psi_b|^2 sign_b``, on the interleaved real view."""
        signs = self._runtime(psi.dtype, psi.device)["signs_real"]
        return th.view_as_real(psi).flatten(-2).square() @ signs

    def signs(self, like: th.Tensor) -> th.Tensor:
        """``(D, n_obs)`` eigenvalues of the observables on the basis states."""
        return self._runtime(like.dtype, like.device)["signs"]

    def expectations(self, angles: th.Tensor, weights: th.Tensor, single_set: bool = False) -> th.Tensor:
        """Exact expectation values ``(..., B, n_obs)``, differentiable (hand-written backward), also for weights with
        leading dimensions ``(P, n_weights)``: ``P`` parameter sets in one call (the Q-network, generator and target
        of a BCQQ step). Under ``torch.func`` transforms (``vmap``, ``jacrev``, ...) plain autograd ops are used
        instead, so that per-sample and per-parameter-set derivatives (the Fisher information) compose.

        :param angles: input angles ``(B, n_features)``
        :param weights: ``(..., n_weights)``, or with ``single_set`` one parameter set in any shape (e.g. a VQC's
            ``(n_layers, n_qubits, 2)``: no reshape node in the autograd graph; the gradient keeps the shape)
        :param single_set: see ``weights``
        :return: ``(..., B, n_obs)``, or ``(B, n_obs)`` with ``single_set``"""
        if th._C._are_functorch_transforms_active():
            psi, _ = self.statevector(angles, weights, single_set=single_set)
            return th.view_as_real(psi).square().sum(-1) @ self.signs(weights)
        if th.is_grad_enabled() and (angles.requires_grad or weights.requires_grad):
            return _ExactExpectation.apply(angles, weights, self, single_set)
        with th.no_grad():
            psi, _ = self.statevector(angles, weights, single_set=single_set)
            return self.readout(psi)

    # ------------------------------------------------------------------ backward
    def _group_backward(self, rt: dict, gi: int, cache: list, unitary: th.Tensor, grad_u: th.Tensor, grad_w: th.Tensor):
        """Accumulate into ``grad_w`` the weight gradient of group ``gi`` given its unitaries' gradient ``grad_u``
        ``(nb, D, D)``: ``dL/dt = Re <grad_u, dU/dt>``. For a rotation item ``K_i`` inside a block ``U = S_i K_i P_i``
        (``P_i`` the items before it, ``S_i = U (K_i P_i)^H`` those after) the gradient of ``K_i`` is
        ``S_i^H grad_u P_i^H``; in the paper's circuit a block is one item and this is ``grad_u`` itself."""
        _, items = rt["groups"][gi]
        last = len(items) - 1
        for ii, item in enumerate(items):
            if item[0] == "fixed":
                continue
            d_kron, before, after = cache[ii]
            g = grad_u
            if ii < last:
                g = (after @ unitary.conj().mT) @ g
            if before is not None:
                g = g @ before.conj().mT
            grad_theta = (th.view_as_real(g)[..., :, None, :, :, :] * th.view_as_real(d_kron)).sum(dim=(-1, -2, -3))
            grad_w.index_add_(-1, item[2], grad_theta.flatten(-2))  # (..., nb, n r) -> the weights' positions

    def backward_pass(self, grad_out: th.Tensor, psi: th.Tensor, saved, weights: th.Tensor, need_angles: bool):
        """Gradients ``(angles, weights)`` from the output gradient ``(..., B, n_obs)`` and the forward's
        intermediates; leading dimensions are parameter sets (the angles' gradient is summed over them). ``weights``
        (the forward's, in any shape) gives the dtype and device; the weights' gradient is ``(..., n_weights)``."""
        rt = self._runtime(weights.dtype, weights.device)
        if rt["layered"] is not None:
            grad_angles, grad_w = self._layered_backward(rt, grad_out, psi, saved, weights, need_angles)
        else:
            grad_angles, grad_w = self._general_backward(rt, grad_out, psi, saved, weights, need_angles)
        if rt["idle"] is not None:
            grad_w.mul_(rt["idle"])  # exactly 0 (a mask of zeros), not round-off (Circuit.idle_weights)
        return grad_angles, grad_w

    def _angle_gradient(self, rt: dict, phase_grads: list, psi: th.Tensor) -> th.Tensor:
        """The input angles' gradient ``(B, n_features)`` from each encoding's phase gradient ``(..., B, D)`` (the
        phase of encoding ``e`` is ``angles @ enc``), summed over leading parameter-set dimensions."""
        if not self.n_encodings:
            return th.zeros(psi.shape[-2], self.n_features, dtype=psi.real.dtype, device=psi.device)
        phase_grad = th.cat(phase_grads, dim=-1)
        if phase_grad.dim() > 2:
            phase_grad = phase_grad.sum(dim=tuple(range(phase_grad.dim() - 2)))
        return phase_grad @ rt["enc"].T

    def _general_backward(self, rt: dict, grad_out: th.Tensor, psi: th.Tensor, saved, weights: th.Tensor, need_angles: bool):
        mats, diags, ins, outs, group_caches = saved
        g = (2.0 * (grad_out @ rt["signs"].T)) * psi
        gys: list[Any] = [None] * self.n_blocks
        gph = [None] * self.n_encodings
        mats_c = mats.conj_physical().unbind(-3)
        diags_c = [d.conj() for d in diags]
        for pos in range(len(self.steps) - 1, -1, -1):
            kind, i = self.steps[pos]
            if kind == "diag":
                if need_angles:
                    gph[i] = (g.conj() * outs[i]).imag  # dL/dphase
                g = g * diags_c[i]
            else:
                gys[i] = g
                if pos > 0:
                    g = g @ mats_c[i]
        grad_angles = self._angle_gradient(rt, gph, psi) if need_angles else None
        g_mats = th.stack(gys, dim=-3).mT @ th.stack(ins, dim=-3).conj()  # (..., n_blocks, D, D), summed over the batch
        g_blocks = rt["post_h"] @ g_mats
        grad_w = weights.new_zeros(*psi.shape[:-2], self.n_weights)
        for gi in range(len(self.groups)):
            g_group = g_blocks if rt["single"] else g_blocks[..., rt["groups"][gi][0], :, :]
            item_caches, unitary = group_caches[gi]
            self._group_backward(rt, gi, item_caches, unitary, g_group, grad_w)
        return grad_angles, grad_w

    # ------------------------------------------------------------------ the public plan API (noise, caching)
    def prepare(self, weights: th.Tensor) -> th.Tensor:
        """The weight-dependent part of a no-gradient evaluation, to reuse while the weights stay (the dense steps)."""
        with th.no_grad():
            return self.unitaries(weights)

    def initial_state(self, dtype: th.dtype, device: th.device) -> th.Tensor:
        """The state ``(D,)`` the steps start from, in the path's working basis (``|+...+>`` when the circuit starts with
        an encoding: its Hadamards are folded into the steps)."""
        return self._runtime(dtype, device)["start"]

    def segment_operators(self, angles: th.Tensor, weights: th.Tensor) -> list:
        """One operator per segment of the plan, in order (:class:`DiagonalOp` for an encoding, :class:`DenseOp` for a
        variational segment), acting in the path's working basis, which equals the computational basis after the last
        segment. Depolarizing noise between them is exact: it commutes with the folded single-qubit basis changes."""
        mats = self.unitaries(weights)
        diags = self.phases(angles).unbind(1) if self.n_encodings else ()
        return [DiagonalOp(diags[i]) if kind == "diag" else DenseOp(mats[..., i, :, :]) for kind, i in self.steps]


class DiagonalOp:
    """A diagonal operator per input: ``psi -> d * psi``, ``rho -> d rho d^H``.

    :param diagonal: ``(B, D)`` complex
    """

    def __init__(self, diagonal: th.Tensor):
        self.diagonal = diagonal

    def on_density(self, rho: th.Tensor) -> th.Tensor:
        d = self.diagonal
        return d[:, :, None] * rho * d.conj()[:, None, :]


class DenseOp:
    """One dense unitary for every input: ``rho -> U rho U^H``.

    :param matrix: ``(D, D)`` complex
    """

    def __init__(self, matrix: th.Tensor):
        self.matrix = matrix

    def on_density(self, rho: th.Tensor) -> th.Tensor:
        return self.matrix @ rho @ self.matrix.conj().mT


class _ExactExpectation(th.autograd.Function):
    @staticmethod
    def forward(ctx, angles, weights, kernel, single_set):
        psi, saved = kernel.statevector(angles, weights, save=True, single_set=single_set)
        ctx.kernel, ctx.saved, ctx.single_set = kernel, saved, single_set
        ctx.save_for_backward(psi, weights)
        return kernel.readout(psi)

    @staticmethod
    def backward(ctx, grad_out):
        check_first_order()
        # ctx.saved stays for a retained graph's next backward; it goes with the graph
        psi, weights = ctx.saved_tensors
        grad_angles, grad_w = ctx.kernel.backward_pass(grad_out, psi, ctx.saved, weights, need_angles=ctx.needs_input_grad[0])
        return grad_angles, grad_w.view(weights.shape) if ctx.single_set else grad_w, None, None
