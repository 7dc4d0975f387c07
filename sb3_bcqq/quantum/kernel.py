"""Gate list -> fused torch statevector kernel.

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
calls, not arithmetic. Per qubit the product of a block's rotations and all its angle derivatives are linear in the
outer product of the vectors ``[cos, sin, -sin, cos](t / 2)`` of its angles: one real matrix product gives them all.
The Kronecker factors are multiplied as flat outer products (two products for four qubits) and reordered by one
gather; the dense steps are kept transposed and contiguous for the row-vector state; the backward runs on the
conjugated state gradient, which needs no conjugation anywhere. Weights the readout cannot depend on (an ``Rz``
followed only by diagonal gates, :meth:`~sb3_bcqq.quantum.circuit.Circuit.idle_weights`) get an exact zero gradient.

Trainable weights may carry leading batch dimensions (``(P, n_weights)``): the kernel then evaluates ``P`` parameter
sets on the same inputs in one call, forward and backward (parameter-shift and SPSA evaluate their shifted sets this
way; BCQQ its Q-network, generator and target network). The cost of a call is mostly per op, not per set.
"""

from __future__ import annotations

import math

import numpy as np
import torch as th

from sb3_bcqq.quantum.circuit import ROTATIONS, Circuit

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


def _z_signs(n_qubits: int) -> np.ndarray:
    """``(2**n, n)`` matrix of Z eigenvalues: entry ``[b, k]`` is ``+1`` if bit ``k`` of ``b`` is 0, else ``-1``."""
    b = np.arange(2**n_qubits)[:, None]
    bits = (b >> (n_qubits - 1 - np.arange(n_qubits))[None, :]) & 1
    return 1.0 - 2.0 * bits


def _real_gather(order: np.ndarray) -> np.ndarray:
    """Indices into an interleaved (re, im) real view that reorder its complex entries as ``order`` (flattened)."""
    order = order.reshape(-1)
    return np.stack([2 * order, 2 * order + 1], axis=1).reshape(-1)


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


class CircuitKernel:
    """Compiled statevector simulator of a :class:`~sb3_bcqq.quantum.circuit.Circuit`.

    The kernel holds no parameters and no state: its constants follow the dtype and device of the tensors it is
    called with (float32 -> complex64, float64 -> complex128).
    :meth:`expectations` gives exact expectation values with a hand-written backward; :meth:`probabilities` the outcome
    distribution (for shot sampling).

    :param circuit: the gate list to compile
    """

    def __init__(self, circuit: Circuit):  # noqa: C901  (one compilation pass, kept in one place)
        self.circuit = circuit
        self.idle_weights = circuit.idle_weights()  # their gradient is set to exactly 0
        n = circuit.n_qubits
        self.n_qubits = n
        self.dim = dim = 2**n
        self.n_weights = circuit.n_weights
        self.n_features = circuit.n_features
        z = _z_signs(n)
        hadamard = _embed(_local_fixed("h"), (0,), 1)
        h_all = np.array([[1.0]])
        for _ in range(n):
            h_all = np.kron(h_all, hadamard)

        # split the gate list into encoding blocks and variational blocks
        segments: list[tuple[str, list]] = []
        for gate in circuit.gates:
            kind = "E" if gate.feature is not None else "V"
            if not segments or segments[-1][0] != kind:
                segments.append((kind, []))
            segments[-1][1].append(gate)
        self.segments = segments  # (kind, gates) runs: "E" encoding blocks, "V" variational blocks, as the steps
        if segments[-1][0] == "E":
            raise ValueError("The circuit ends with an encoding block; add a gate after it (its readout is Z-diagonal)")

        enc_phase = np.zeros((circuit.n_features, 0))
        steps: list[tuple[str, int]] = []
        blocks: list[list] = []
        for kind, gates in segments:
            if kind == "E":
                wires = [g.wires[0] for g in gates]
                if any(g.name != "rx" for g in gates) or len(set(wires)) != len(wires):
                    raise ValueError(
                        "An encoding block must be Rx gates on distinct qubits; separate repeated uploads with a trainable "
                        f"or fixed gate (got {[(g.name, g.wires) for g in gates]})"
                    )
                block_phase = np.zeros((circuit.n_features, dim))
                for g in gates:
                    block_phase[g.feature] += z[:, g.wires[0]]
                steps.append(("diag", enc_phase.shape[1] // dim))
                enc_phase = np.concatenate([enc_phase, block_phase], axis=1)
            else:
                steps.append(("dense", len(blocks)))
                blocks.append(gates)
        self.n_encodings = enc_phase.shape[1] // dim
        self.n_blocks = len(blocks)
        self.steps = steps

        pre = np.stack([np.eye(dim)] * len(blocks))
        post = np.stack([np.eye(dim)] * len(blocks))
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

        # group the variational blocks by structure; a group is built for all its blocks at once
        self.groups: list[_BlockGroup] = []
        by_signature: dict = {}
        for v, gates in enumerate(blocks):
            signature = tuple((g.name, g.wires) for g in gates)
            by_signature.setdefault(signature, []).append(v)
        for members in by_signature.values():
            items: list = []  # ("rot", [per-qubit list of gate positions]) | ("fixed", matrix)
            for pos, g in enumerate(blocks[members[0]]):
                if g.name in ROTATIONS:
                    if not items or items[-1][0] != "rot":
                        items.append(("rot", [[] for _ in range(n)]))
                    items[-1][1][g.wires[0]].append(pos)
                else:
                    full = _embed(_local_fixed(g.name), g.wires, n)
                    if items and items[-1][0] == "fixed":
                        items[-1] = ("fixed", full @ items[-1][1])
                    else:
                        items.append(("fixed", full))
            compiled = []
            for kind, payload in items:
                if kind == "fixed":
                    compiled.append(_FixedItem(payload))
                    continue
                depth = max(len(seq) for seq in payload)
                weight_index = np.zeros((len(members), n, depth), dtype=np.int64)
                pad = np.ones((n, depth), dtype=bool)
                q = np.zeros((n, depth, 2, 2), dtype=complex)
                for k, seq in enumerate(payload):
                    for j, pos in enumerate(seq):
                        pad[k, j] = False
                        q[k, j] = _MINUS_I_PAULI[blocks[members[0]][pos].name]
                        for b, v in enumerate(members):
                            weight_index[b, k, j] = blocks[v][pos].weight
                compiled.append(_RotationItem(weight_index, q, pad))
            self.groups.append(_BlockGroup(members, compiled))

        # fold a trailing fixed item (the entangler) into the constant that follows the block
        for group in self.groups:
            if len(group.items) > 1 and isinstance(group.items[-1], _FixedItem):
                fixed = group.items.pop().matrix
                for v in group.blocks:
                    post[v] = post[v] @ fixed
        # fold each block's leading Hadamards (the basis change of the encoding before it) into its first item: the
        # first rotation of every qubit (R_0 -> R_0 H) or the leading fixed matrix; the dense steps are then post @ U
        hadamard_1q = _local_fixed("h")
        for group in self.groups:
            first = group.items[0]
            folded = [not np.allclose(pre[v], np.eye(dim)) for v in group.blocks]
            if isinstance(first, _FixedItem):
                first.matrix = np.stack([first.matrix @ pre[v] for v in group.blocks])  # per block (nb, D, D)
            elif any(folded):
                first.right = np.stack([hadamard_1q if f else np.eye(2) for f in folded])  # per block (nb, 2, 2)
        self._post, self._start = post, start
        # the layered form (the paper's circuit): every variational block one run of rotations of one structure, no
        # padding, depth at most 3: its unitaries and all their angle derivatives come from one product chain
        group = self.groups[0]
        self._layered = (
            len(self.groups) == 1
            and group.blocks == list(range(self.n_blocks))
            and len(group.items) == 1
            and isinstance(group.items[0], _RotationItem)
            and not group.items[0].has_pad
            and group.items[0].q.shape[1] <= 3
        )
        self._enc_half = 0.5 * enc_phase
        self._obs = np.stack([np.prod(z[:, list(o)], axis=1) for o in circuit.observables], axis=1)
        self._runtimes: dict = {}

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
    def _layered_chain(item: _RotationItem) -> np.ndarray:
        """Real matrix ``(..., n, 4**r, 8 (2 + r))`` taking, per qubit, the outer product of the vectors
        ``[c_j, s_j, -s_j, c_j]`` (``c_j, s_j = cos, sin(t_j / 2)``) of its ``r`` rotations (rotation 0 slowest) to
        the product ``F = R_{r-1} ... R_0`` (with a folded Hadamard on the right), its conjugate and the conjugates
        of its derivatives in each ``t_j``, as interleaved 2 x 2 complex entries (the backward pass works with
        conjugated gradients). ``R_j = c_j I + s_j Q_j`` with ``Q_j = -i P_j``, ``dR_j/dt_j = (-s_j I + c_j Q_j) / 2``."""
        n, depth = item.q.shape[:2]
        right = item.right if item.right is not None else np.eye(2)[None]
        chain = np.zeros((len(right), n, 4**depth, 2 + depth, 2, 2), dtype=complex)
        for e in np.ndindex(*([4] * depth)):
            row = int(np.ravel_multi_index(e, [4] * depth))
            derivs = [j for j in range(depth) if e[j] >= 2]
            if len(derivs) > 1:
                continue  # products of two derivative entries are never used
            for k in range(n):
                term = np.eye(2, dtype=complex)
                for j in range(depth):
                    factor = np.eye(2) if e[j] in (0, 2) else item.q[k, j]
                    term = (0.5 if e[j] >= 2 else 1.0) * factor @ term
                if derivs:
                    chain[:, k, row, 2 + derivs[0]] = np.conj(term @ right)
                else:
                    chain[:, k, row, 0] = term @ right
                    chain[:, k, row, 1] = np.conj(term @ right)
        flat = chain.reshape(*chain.shape[:3], -1)
        real = np.zeros((*flat.shape, 2))
        real[..., 0], real[..., 1] = flat.real, flat.imag
        real = real.reshape(*flat.shape[:-1], -1)  # (nb, n, 4**r, 8 (2 + r))
        return real[0] if item.right is None else real

    # ------------------------------------------------------------------ constants per dtype and device
    def _runtime(self, dtype: th.dtype, device: th.device) -> dict:
        """All constants as tensors of ``dtype`` (and its complex counterpart) on ``device``, made once.

        Constants are kept in float64 and cast on first use: a float32 copy cast to float64 later would carry float32
        rounding (``1/sqrt(8)`` for three qubits)."""
        key = (dtype, device)
        rt = self._runtimes.get(key)
        if rt is not None:
            return rt
        cdtype = th.complex128 if dtype == th.float64 else th.complex64
        real = lambda a: th.as_tensor(np.array(a, dtype=np.float64), dtype=dtype, device=device)  # noqa: E731
        cplx = lambda a: th.as_tensor(np.asarray(a, dtype=np.complex128), dtype=cdtype, device=device)  # noqa: E731
        index = lambda a: th.as_tensor(np.asarray(a, dtype=np.int64), device=device)  # noqa: E731
        rot90 = np.array([[0.0, 1.0], [-1.0, 0.0]])  # [c, s] @ rot90 = [-s, c]: R(t + pi) = 2 dR/dt, so that
        # [c, s] @ (0.5 rot90 @ basis) is dR/dt
        groups = []
        for group in self.groups:
            items = []
            for item in group.items:
                if isinstance(item, _FixedItem):
                    items.append(("fixed", cplx(item.matrix)))
                    continue
                # R = c I + s (-iP) written as [c, s] @ basis, the 2 x 2 entries interleaved (re, im); with a folded
                # Hadamard the first rotation of each qubit is R H = c H + s (-iP) H, per block
                terms = np.stack([np.broadcast_to(np.eye(2), item.q.shape), item.q], axis=-3).astype(complex)
                if item.right is not None:
                    terms = np.repeat(terms[None], len(item.right), axis=0)  # (nb, n, r, 2, 2, 2)
                    terms[:, :, 0] = terms[:, :, 0] @ item.right[:, None, None]
                flat = terms.reshape(*terms.shape[:-2], 4)
                basis = np.zeros((*flat.shape[:-1], 8))
                basis[..., 0::2], basis[..., 1::2] = flat.real, flat.imag
                basis_shift = rot90 @ basis
                basis_shift[..., item.pad, :, :] = 0.0  # the derivative of a padded identity is 0
                r = item.q.shape[1]
                # slot k * r + j holds the Kronecker product with factor k replaced by its derivative in angle j
                slot_qubit = np.repeat(np.arange(self.n_qubits), r)
                slot_mask = slot_qubit[:, None] == np.arange(self.n_qubits)[None, :]
                items.append(
                    (
                        "rot",
                        index(item.weight_index),
                        index(item.weight_index.reshape(-1)),
                        real(basis),
                        real(0.5 * basis_shift),
                        th.as_tensor(item.pad, device=device) if item.has_pad else None,
                        th.as_tensor(slot_mask[:, :, None, None], device=device),
                    )
                )
            groups.append((index(group.blocks), items))
        layered = None
        if self._layered:
            item = self.groups[0].items[0]
            chain = self._layered_chain(item)
            depth = item.q.shape[1]
            # factor slot 0: the unitary (chain output 0 on every qubit); slot 1 + k r + j: the conjugate of its
            # derivative in angle j of qubit k (output 2 + j on qubit k, the conjugate value 1 on the others)
            outputs = np.ones((1 + self.n_qubits * depth, self.n_qubits), dtype=np.int64)
            outputs[0] = 0
            for k in range(self.n_qubits):
                outputs[1 + k * depth : 1 + (k + 1) * depth, k] = 2 + np.arange(depth)
            slot_index = np.arange(self.n_qubits)[None, :] * (2 + depth) + outputs
            n, dim = self.n_qubits, self.dim
            # Kronecker factors are multiplied as flat outer products (4x cheaper than in the matrix layout), indexed
            # (r_0, c_0, r_1, c_1, ...); gathers on the interleaved real view turn that layout into the transposed
            # matrix layout (c_0 ... c_{n-1}, r_0 ... r_{n-1}) and bring a gradient, a matrix, into it
            bits = np.arange(dim * dim).reshape([2] * (2 * n))
            to_matrix = bits.transpose([2 * k for k in range(n)] + [2 * k + 1 for k in range(n)]).reshape(-1)
            to_outer = bits.transpose([v for k in range(n) for v in (k, n + k)]).reshape(-1)
            shared = chain.reshape(-1, *chain.shape[-2:])
            if np.allclose(shared, shared[:1]):  # the same rotations (and fold) on every qubit of every block
                chain = shared[0]
            layered = dict(
                shape=item.weight_index.shape,  # (n_blocks, n, r)
                to_matrix_t=index(_real_gather(to_matrix.reshape(dim, dim).T)),
                to_outer=index(_real_gather(to_outer)),
                identity=np.array_equal(item.weight_index.reshape(-1), np.arange(self.n_weights)),  # a view, no gather
                flat_index=index(item.weight_index.reshape(-1)),
                offset=real([0.0, -math.pi / 2, math.pi / 2, 0.0]),  # cos(t/2 + offset) = [c, s, -s, c]
                chain=real(chain),
                chain_value=real(np.ascontiguousarray(chain[..., :8])),
                slot_index=index(slot_index.reshape(-1)),
                n_slots=len(slot_index),
                post_t=cplx(np.swapaxes(self._post, -1, -2)),
                # (basis state, re | im) columns per encoding: exp(-i h) = cos(h) + i cos(h + pi/2)
                enc_single=real(np.repeat(self._enc_half, 2, -1)),
                offset_single=real(np.tile([0.0, math.pi / 2], self.n_encodings * dim)),
                # (n_obs, 2 D): the conjugated output gradient 2 (grad @ signs^T) conj(psi) on the real view
                signs_grad=real(np.stack([2.0 * self._obs.T, -2.0 * self._obs.T], axis=-1).reshape(len(self._obs.T), -1)),
                plan=self._layered_plan(),
            )
        rt = dict(
            cdtype=cdtype,
            enc=real(self._enc_half),
            signs=real(self._obs),
            signs_real=real(np.repeat(self._obs, 2, 0)),  # (2 D, n_obs): the readout on the interleaved real view
            idle=index(self.idle_weights) if self.idle_weights else None,
            start=cplx(self._start),
            post=cplx(self._post),
            post_h=cplx(np.conj(np.swapaxes(self._post, -1, -2))),
            groups=groups,
            single=len(self.groups) == 1 and self.groups[0].blocks == list(range(self.n_blocks)),
            layered=layered,
        )
        self._runtimes[key] = rt
        return rt

    # ------------------------------------------------------------------ forward
    @staticmethod
    def _rotations(cs: th.Tensor, basis: th.Tensor) -> th.Tensor:
        """``(..., n, r, 2, 2)`` complex rotations from ``cs = [cos(t/2), sin(t/2)]`` of shape ``(..., n, r, 2)``."""
        flat = (cs.unsqueeze(-1) * basis).sum(dim=-2)  # (..., n, r, 8)
        return th.view_as_complex(flat.view(*flat.shape[:-1], 2, 2, 2))

    @staticmethod
    def _kron(factors: th.Tensor) -> th.Tensor:
        """Kronecker product ``(..., 2**n, 2**n)`` of ``(..., n, 2, 2)`` factors (qubit 0 most significant)."""
        lead = factors.shape[:-3]
        first, *rest = factors.unbind(-3)
        out = first
        for f in rest:  # plain views, not indexing: at these sizes the Python-side indexing costs more than the product
            rows, cols = out.shape[-2], out.shape[-1]
            out = (out.reshape(*lead, rows, 1, cols, 1) * f.reshape(*lead, 1, 2, 1, 2)).view(*lead, 2 * rows, 2 * cols)
        return out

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
            kron = self._kron(factors)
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
                cache.append((self._kron(slots), before, unitary))
        return unitary, cache

    @staticmethod
    def _outer_tree(vectors: th.Tensor) -> th.Tensor:
        """Outer product ``(..., 4**n)`` of ``(..., n, 4)`` vectors (vector 0 slowest), taken in pairs: two broadcast
        products for four qubits; an odd one out joins at the end."""
        odd = []
        while vectors.shape[-2] > 1:
            if vectors.shape[-2] % 2:
                odd.append(vectors[..., -1, :])
                vectors = vectors[..., :-1, :]
            vectors = (vectors[..., 0::2, :, None] * vectors[..., 1::2, None, :]).flatten(-2)
        out = vectors[..., 0, :]
        for last in reversed(odd):  # the odd ones out, in qubit order
            out = (out[..., :, None] * last[..., None, :]).flatten(-2)
        return out

    @staticmethod
    def _kron_tree(factors: th.Tensor) -> th.Tensor:
        """Kronecker product ``(..., 2**n, 2**n)`` of ``(..., n, 2, 2)`` matrices (qubit 0 most significant), taken in
        pairs; an odd one out joins at the end."""
        odd = []
        while factors.shape[-3] > 1:
            if factors.shape[-3] % 2:
                odd.append(factors[..., -1, :, :])
                factors = factors[..., :-1, :, :]
            m, d = factors.shape[-3], factors.shape[-1]
            pairs = factors[..., 0::2, :, None, :, None] * factors[..., 1::2, None, :, None, :]
            factors = pairs.reshape(*factors.shape[:-3], m // 2, d * d, d * d)
        out = factors[..., 0, :, :]
        for last in reversed(odd):
            size = out.shape[-1] * last.shape[-1]
            out = (out[..., :, None, :, None] * last[..., None, :, None, :]).reshape(*out.shape[:-2], size, size)
        return out

    @staticmethod
    def _chain_products(lay: dict, angles: th.Tensor, matrix: th.Tensor) -> th.Tensor:
        """Per qubit the real chain outputs ``(..., n, 8 k)`` (:meth:`_layered_chain`) for the angles ``(..., n, r, 1)``
        of its rotations: the outer product of their ``[c, s, -s, c]`` vectors times ``matrix`` (2-d when shared,
        else broadcast against ``(..., n, 4**r, 8 k)``)."""
        vec = th.cos(th.add(lay["offset"], angles, alpha=0.5))  # (..., n, r, 4): [c, s, -s, c]
        outer = vec[..., 0, :]
        for j in range(1, vec.shape[-2]):
            outer = (outer[..., :, None] * vec[..., j, None, :]).flatten(-2)  # (..., n, 4**r)
        return outer @ matrix if matrix.dim() == 2 else (outer.unsqueeze(-2) @ matrix).squeeze(-2)

    def _build_layered(self, lay: dict, weights: th.Tensor, save: bool):
        """The layered form's dense steps, transposed and contiguous, ``(..., n_blocks, D, D)`` (the state is a row
        vector: ``psi @ mt``); with ``save`` also the conjugated derivatives of the block unitaries in every angle,
        ``(..., n_blocks, n r, D * D)`` in the order of the weights, flattened in the outer-product layout."""
        lead = weights.shape[:-1]
        w = weights if lay["identity"] else weights[..., lay["flat_index"]]
        chain = self._chain_products(lay, w.view(*lead, *lay["shape"], 1), lay["chain"] if save else lay["chain_value"])
        chain = th.view_as_complex(chain.view(*chain.shape[:-1], -1, 4, 2))  # (..., nb, n, 2 + r, 4): flat 2 x 2 factors
        dim = self.dim
        if save:
            shape = chain.shape
            factors = chain.flatten(-3, -2).index_select(-2, lay["slot_index"]).view(*shape[:-3], lay["n_slots"], shape[-3], 4)
            flat = self._outer_tree(factors)  # (..., nb, 1 + n r, D * D)
            value = flat[..., 0, :]
        else:
            value = self._outer_tree(chain[..., 0, :])
        blocks_t = th.view_as_real(value).flatten(-2).index_select(-1, lay["to_matrix_t"])
        blocks_t = th.view_as_complex(blocks_t.view(*value.shape[:-1], dim, dim, 2))
        mt = th.bmm(blocks_t, lay["post_t"]) if blocks_t.dim() == 3 else blocks_t @ lay["post_t"]
        return (mt, flat[..., 1:, :]) if save else mt

    def _build_layered_sets(self, lay: dict, weights: th.Tensor) -> th.Tensor:
        """The dense steps of several parameter sets ``(..., n_weights)`` without derivatives (parameter-shift, SPSA),
        block-major: ``(n_blocks, ..., D, D)``, transposed and contiguous. Laid out by block, each block's fixed
        matrix multiplies all sets in one large product, and the Kronecker factors are multiplied in the matrix
        layout (at many sets the gather's cost per element outgrows the broadcast product's)."""
        lead = weights.shape[:-1]
        nb, n, r = lay["shape"]
        sets = lead.numel()
        w = weights if lay["identity"] else weights[..., lay["flat_index"]]
        w = w.reshape(sets, nb, n, r, 1).transpose(0, 1).contiguous()  # (nb, S, n, r, 1)
        matrix = lay["chain_value"]
        if matrix.dim() == 4:  # per block (nb, n, 4**r, 8): broadcast over the sets
            matrix = matrix.unsqueeze(1)
        chain = self._chain_products(lay, w, matrix)  # (nb, S, n, 8)
        factors = th.view_as_complex(chain.view(nb, sets, n, 2, 2, 2)).mT  # F_k^T: kron of the F_k^T is K^T
        blocks_t = self._kron_tree(factors)  # (nb, S, D, D)
        dim = self.dim
        mt = th.bmm(blocks_t.reshape(nb, sets * dim, dim), lay["post_t"])
        return mt.view(nb, *lead, dim, dim)

    def _layered_statevector(self, rt: dict, angles: th.Tensor, weights: th.Tensor, save: bool, mt: th.Tensor | None):
        """Final state of the layered form; with ``save`` also what :meth:`_layered_backward` needs."""
        lay = rt["layered"]
        if save:
            mt, d_blocks = self._build_layered(lay, weights, save=True)
            dense = mt.unbind(-3)
        elif mt is not None:
            dense = mt.unbind(-3)
        elif weights.dim() > 1:
            dense = self._build_layered_sets(lay, weights).unbind(0)
        else:
            dense = self._build_layered(lay, weights, save=False).unbind(-3)
        batch, dim = angles.shape[0], self.dim
        diags = ()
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
        return psi, (mt, d_blocks, diags, ins)

    def _layered_backward(self, rt: dict, grad_out: th.Tensor, psi: th.Tensor, saved, weights: th.Tensor, need_angles: bool):
        """The layered form's backward pass with the conjugated state gradient ``h = conj(g)``: its recursion needs no
        conjugate (``h <- (h @ U) * diag``), and ``conj(dL/dU) = sum_b h_b^T in_b`` is one batched product."""
        lay = rt["layered"]
        mt, d_blocks, diags, ins = saved
        lead = psi.shape[:-2]
        batch, dim = psi.shape[-2:]
        h = th.view_as_complex(th.view_as_real(psi) * (grad_out @ lay["signs_grad"]).view(*lead, batch, dim, 2))
        dense = mt.mT.contiguous().unbind(-3)
        plan = lay["plan"]
        hys = [None] * self.n_blocks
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
        ins_all = th.stack([x.expand_as(psi) for x in ins] if lead else ins, dim=-3).view(-1, batch, dim)
        hys_all = th.stack(hys, dim=-3).view(-1, batch, dim)
        g_conj = th.bmm(hys_all.mT, ins_all).view(*lead, self.n_blocks, dim, dim)  # conj(dL/dU), summed over the batch
        g_conj = th.bmm(lay["post_t"], g_conj) if g_conj.dim() == 3 else lay["post_t"] @ g_conj  # conj(dL/dK)
        g_outer = th.view_as_real(g_conj).reshape(-1, 2 * dim * dim).index_select(-1, lay["to_outer"])
        # dL/dt = Re sum(conj(g) dK/dt): the real inner product of conj(g) and the saved conj(dK/dt)
        grad = th.bmm(th.view_as_real(d_blocks).reshape(g_outer.shape[0], d_blocks.shape[-2], -1), g_outer.unsqueeze(-1))
        grad = grad.view(*weights.shape[:-1], -1)
        if not lay["identity"]:
            grad = th.zeros_like(weights).index_add_(-1, lay["flat_index"], grad)
        return self._angle_gradient(rt, gph, psi) if need_angles else None, grad

    def unitaries(self, weights: th.Tensor, save: bool = False):
        """Dense steps ``(..., n_blocks, D, D)`` (block unitaries with the neighbouring Hadamards folded in) for
        flattened weights ``(..., n_weights)``; with ``save`` also the per-group caches of the backward pass."""
        rt = self._runtime(weights.dtype, weights.device)
        if rt["layered"] is not None and not save:  # views of contiguous transposes
            if weights.dim() > 1:
                return self._build_layered_sets(rt["layered"], weights).movedim(0, -3).mT
            return self._build_layered(rt["layered"], weights, save=False).mT
        caches = []
        built = [None] * self.n_blocks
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

    def statevector(self, angles: th.Tensor, weights: th.Tensor, save: bool = False, mats: th.Tensor | None = None):
        """Final state ``(..., B, D)`` for input angles ``(B, n_features)`` and weights ``(..., n_weights)``; with
        ``save`` also the intermediates the backward pass needs; ``mats`` are ``unitaries(weights)`` if already made."""
        if angles.dim() != 2 or angles.shape[1] != self.n_features:
            raise ValueError(f"Expected input angles of shape (batch, {self.n_features}), got {tuple(angles.shape)}")
        if weights.shape[-1] != self.n_weights:
            raise ValueError(f"Expected weights of shape (..., {self.n_weights}), got {tuple(weights.shape)}")
        rt = self._runtime(weights.dtype, weights.device)
        if rt["layered"] is not None:
            return self._layered_statevector(rt, angles, weights, save, None if mats is None else mats.mT)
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
        signs = self._runtime(psi.real.dtype, psi.device)["signs_real"]
        return th.view_as_real(psi).flatten(-2).square() @ signs

    def signs(self, like: th.Tensor) -> th.Tensor:
        """``(D, n_obs)`` eigenvalues of the observables on the basis states."""
        return self._runtime(like.dtype, like.device)["signs"]

    def expectations(self, angles: th.Tensor, weights: th.Tensor) -> th.Tensor:
        """Exact expectation values ``(..., B, n_obs)``, differentiable (hand-written backward), also for weights with
        leading dimensions ``(P, n_weights)``: ``P`` parameter sets in one call (the Q-network, generator and target
        of a BCQQ step). Under ``torch.func`` transforms (``vmap``, ``jacrev``, ...) plain autograd ops are used
        instead, so that per-sample and per-parameter-set derivatives (the Fisher information) compose."""
        if th._C._are_functorch_transforms_active():
            psi, _ = self.statevector(angles, weights)
            return th.view_as_real(psi).square().sum(-1) @ self.signs(weights)
        if th.is_grad_enabled() and (angles.requires_grad or weights.requires_grad):
            return _ExactExpectation.apply(angles, weights, self)
        with th.no_grad():
            psi, _ = self.statevector(angles, weights)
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
        intermediates; leading dimensions are parameter sets (the angles' gradient is summed over them)."""
        rt = self._runtime(weights.dtype, weights.device)
        if rt["layered"] is not None:
            grad_angles, grad_w = self._layered_backward(rt, grad_out, psi, saved, weights, need_angles)
        else:
            grad_angles, grad_w = self._general_backward(rt, grad_out, psi, saved, weights, need_angles)
        if rt["idle"] is not None:
            grad_w = grad_w.index_fill(-1, rt["idle"], 0.0)  # exactly 0, not round-off (Circuit.idle_weights)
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
        gys = [None] * self.n_blocks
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
        grad_w = th.zeros_like(weights)
        for gi in range(len(self.groups)):
            g_group = g_blocks if rt["single"] else g_blocks[..., rt["groups"][gi][0], :, :]
            item_caches, unitary = group_caches[gi]
            self._group_backward(rt, gi, item_caches, unitary, g_group, grad_w)
        return grad_angles, grad_w


class _ExactExpectation(th.autograd.Function):
    @staticmethod
    def forward(ctx, angles, weights, kernel):
        psi, saved = kernel.statevector(angles, weights, save=True)
        ctx.kernel = kernel
        ctx.saved = saved
        ctx.save_for_backward(psi, weights)
        return kernel.readout(psi)

    @staticmethod
    def backward(ctx, grad_out):
        psi, weights = ctx.saved_tensors
        grad_angles, grad_w = ctx.kernel.backward_pass(
            grad_out.contiguous(), psi, ctx.saved, weights, need_angles=ctx.needs_input_grad[0]
        )
        ctx.saved = None
        return grad_angles, grad_w, None
