"""The statevector path: gates applied to the state vector, ``O(batch x 2**n)`` work per gate (more qubits).

The gate list is compiled into *stages*. A stage is, per qubit, a run of single-qubit gates with at most one
data-encoding rotation, followed by two-qubit gates; a single-qubit gate joins the current stage unless a two-qubit
gate of the stage already acts on its qubit (or it is a second encoding on that qubit), so that the paper's layer
``Rx(x) Ry Rz`` + CZ chain is one stage. Per stage:

* each qubit's gates multiply into one ``2 x 2`` matrix ``M = A F C`` (``F`` the encoding rotation, ``A`` and ``C`` the
  trainable and fixed gates after and before it). With ``F = cos(x/2) I + sin(x/2) (-iP)``,
  ``M = cos(x/2) E0 + sin(x/2) E1`` with the weight-only ``E0 = A C``, ``E1 = A (-iP) C``, which are linear in
  trigonometric features of the weights (one ``addmm`` + ``cos`` and a fitted map for all stages and qubits);
* the qubits are cut into consecutive groups of at most 4, and each group's matrices into one Kronecker factor
  ``K = sum_t (prod_k cos or sin of x_k / 2) (E_t0 (x) E_t1 (x) ...)``: the weight-only Kronecker products ``T_t`` are
  built once per call (outer products, for 4 qubits that of two pairs; then one permutation into the factor layout),
  and the input-dependent products of ``cos`` and ``sin`` are linear in trigonometric features of the inputs (one
  ``addmm`` + ``cos`` and a fitted map), so that every factor of every stage and input is one batched matrix product
  ``products @ T`` (on the real view of ``T``: the products are real); the factors then act on the state viewed as a
  tensor, one batched matrix product each;
* the two-qubit gates (``cz``, ``cx``, ``swap``: each maps a basis state to a signed basis state) combine into one
  signed permutation of the amplitudes: a sign vector (the CZ chain) and, if any gate moves amplitudes, a gather.

The first stage acts on ``|0...0>``: the state after it is the outer product of its factors' first columns. For the
readout, the last stage's factors on qubits the observables cannot see (after its two-qubit gates, folded into them)
and its signs are left out: neither changes an expectation.

With gradient, a call is one autograd node with a hand-written backward (:class:`_Circuit`): the forward keeps the
weight side's partial products, the inputs' products of ``cos`` and ``sin``, the factors and the state before every
factor; the backward runs on conjugated gradients throughout (readout, evolution, factors, weight side), so that no
product needs a conjugate, and keeps its large temporaries in buffers the path reuses; its state gradients alternate
between two buffers of the call. The weights the readout cannot depend on get an exact zero gradient. Parameter sets
``(P, n_weights)`` run together like the batch, forward and backward. Without gradient and under ``torch.func``
transforms the same computation runs as plain differentiable ops, which compose; without gradient the factors do not
outlive the call, so their memory (the call's largest temporary) is reused from call to call, one buffer per thread,
and the states alternate between two buffers of the call.
"""

from __future__ import annotations

import itertools
import math
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import cast

import numpy as np
import torch as th

from sb3_bcqq.quantum.circuit import Gate
from sb3_bcqq.quantum.kernel.autograd import check_first_order, outside_transforms
from sb3_bcqq.quantum.kernel.plan import KernelPlan

# -i P for the rotations R_P(t) = cos(t/2) I + sin(t/2) (-i P)
MINUS_I_PAULI = {
    "rx": np.array([[0, -1j], [-1j, 0]]),
    "ry": np.array([[0, -1], [1, 0]], dtype=complex),
    "rz": np.array([[-1j, 0], [0, 1j]]),
}
FIXED_1Q = {
    "h": np.array([[1, 1], [1, -1]], dtype=complex) / math.sqrt(2),
    "x": np.array([[0, 1], [1, 0]], dtype=complex),
    "z": np.array([[1, 0], [0, -1]], dtype=complex),
}


@dataclass
class Stage:
    """Single-qubit gates per qubit (in order, at most one encoding each), then two-qubit gates."""

    singles: list[list[Gate]]
    pairs: list[Gate]


def compile_stages(gates: tuple[Gate, ...] | list[Gate], n_qubits: int) -> list[Stage]:
    """The gate list cut into stages (module docstring)."""
    stages = [Stage([[] for _ in range(n_qubits)], [])]
    for gate in gates:
        current = stages[-1]
        if len(gate.wires) == 1:
            k = gate.wires[0]
            blocked = any(k in g.wires for g in current.pairs)
            second_encoding = gate.feature is not None and any(g.feature is not None for g in current.singles[k])
            if blocked or second_encoding:
                current = Stage([[] for _ in range(n_qubits)], [])
                stages.append(current)
            current.singles[k].append(gate)
        else:
            current.pairs.append(gate)
    return stages


def signed_permutation(pairs: list[Gate], n_qubits: int) -> tuple[np.ndarray | None, np.ndarray | None]:
    """``(perm, sign)`` with ``out = sign * in[perm]`` for a sequence of two-qubit gates (each maps a basis state to a
    signed basis state); ``None`` where the permutation or the sign is trivial."""
    dim = 2**n_qubits
    index = np.arange(dim)  # index[i]: where the amplitude now at position i came from
    sign = np.ones(dim)
    bit = lambda k: 1 << (n_qubits - 1 - k)  # noqa: E731  (qubit 0 is the most significant bit)
    for gate in pairs:
        a, b = gate.wires
        positions = np.arange(dim)
        if gate.name == "cz":
            both = ((positions & bit(a)) > 0) & ((positions & bit(b)) > 0)
            sign = np.where(both, -sign, sign)
            continue
        if gate.name == "cx":
            source = np.where(positions & bit(a), positions ^ bit(b), positions)
        elif gate.name == "swap":
            differ = ((positions & bit(a)) > 0) != ((positions & bit(b)) > 0)
            source = np.where(differ, positions ^ bit(a) ^ bit(b), positions)
        else:
            raise ValueError(f"Unknown two-qubit gate {gate.name!r}")
        index, sign = index[source], sign[source]
    perm = None if np.array_equal(index, np.arange(dim)) else index
    return perm, (None if np.all(sign == 1.0) else sign)


def qubit_groups(n_qubits: int, max_size: int = 4) -> list[int]:
    """Sizes of the consecutive qubit groups whose single-qubit gates become one Kronecker factor: as equal as possible,
    at most ``max_size`` qubits each (factors of at most 16 x 16)."""
    count = max(1, math.ceil(n_qubits / max_size))
    size, extra = divmod(n_qubits, count)
    return [size + (1 if i < extra else 0) for i in range(count)]


class _Outer(th.autograd.Function):
    """The outer product ``(N, a) x (N, b) -> (N, a b)`` of complex vectors, with a backward of two batched
    matrix-vector products (autograd's would reduce a broadcast product, several times slower here)."""

    @staticmethod
    def forward(ctx, a, b):
        ctx.save_for_backward(a, b)
        return (a.unsqueeze(-1) * b.unsqueeze(-2)).flatten(-2)

    @staticmethod
    def backward(ctx, grad):
        a, b = ctx.saved_tensors
        g = grad.view(a.shape[0], a.shape[1], b.shape[1])
        grad_a = _matvec(g, b.conj()) if ctx.needs_input_grad[0] else None
        grad_b = th.bmm(a.conj().unsqueeze(-2), g).squeeze(-2) if ctx.needs_input_grad[1] else None
        return grad_a, grad_b


def _matvec(m: th.Tensor, v: th.Tensor) -> th.Tensor:
    """Batched ``m @ v``, ``(N, p, q) x (N, q) -> (N, p)``, as the row-vector product ``v^T m^T``: BLAS runs the
    batched row-vector form as fast as the column form on small matrices and several times faster on larger ones
    (``docs/benchmarks.md``)."""
    return th.bmm(v.unsqueeze(1), m.mT).squeeze(1)


def _outer(a: th.Tensor, b: th.Tensor) -> th.Tensor:
    if not th.is_grad_enabled() or th._C._are_functorch_transforms_active():  # torch.func: plain ops compose
        return (a.unsqueeze(-1) * b.unsqueeze(-2)).flatten(-2)
    return _Outer.apply(a, b)


class _PermuteRows(th.autograd.Function):
    """``x[:, perm]`` of ``x`` ``(N, K)`` for a permutation ``perm`` of ``K``, as one gather of the flat tensor by
    ``flat[r * K + k] = r * K + perm[k]`` (a gather along the last dimension is several times slower), with the
    backward the gather by the inverse permutation's flat index (autograd's would scatter-add into zeros)."""

    @staticmethod
    def forward(ctx, x, flat, flat_inverse):
        ctx.flat_inverse = flat_inverse
        return x.reshape(-1).index_select(0, flat).view(x.shape)

    @staticmethod
    def backward(ctx, grad):
        return grad.reshape(-1).index_select(0, ctx.flat_inverse).view(grad.shape), None, None


_FLAT_CACHE_ENTRIES = 1 << 22  # flat indices kept per row count up to this many entries (int32: 16 MiB)


def _flat_indices(rows: int, perm: th.Tensor, inverse: th.Tensor, flat_cache: dict) -> tuple[th.Tensor, th.Tensor]:
    """The flat gather indices of ``x[:, perm]`` and ``x[:, inverse]`` for ``x`` ``(rows, len(perm))``, kept in
    ``flat_cache`` per row count (up to a bounded number of entries)."""
    flat = flat_cache.get(rows)
    if flat is None:
        k = len(perm)
        offsets = th.arange(rows, device=perm.device, dtype=th.int32).unsqueeze(1) * k
        flat = ((offsets + perm).reshape(-1), (offsets + inverse).reshape(-1))
        if sum(len(f) for v in flat_cache.values() for f in v) + 2 * rows * k <= _FLAT_CACHE_ENTRIES:
            flat_cache[rows] = flat
    return flat


def _permute_rows(x: th.Tensor, perm: th.Tensor, inverse: th.Tensor, flat_cache: dict) -> th.Tensor:
    """``x[:, perm]`` (see :class:`_PermuteRows`); ``flat_cache`` keeps the flat indices per row count."""
    if th._C._are_functorch_transforms_active() or x.numel() >= 2**31:  # torch.func: plain ops compose
        return x.index_select(-1, perm)
    flat = _flat_indices(x.shape[0], perm, inverse, flat_cache)
    if not th.is_grad_enabled():
        return x.reshape(-1).index_select(0, flat[0]).view(x.shape)
    return _PermuteRows.apply(x, *flat)


def apply_factors(psi: th.Tensor, factors: list[th.Tensor], skip: tuple[int, ...] = ()) -> th.Tensor:
    """``(F_0 (x) F_1 (x) ...) psi`` for states ``(N, D)`` and factors ``(N, d_j, d_j)`` (factor 0 on the most
    significant qubits), one batched product per factor; the factors ``skip`` are left out (the identity)."""
    return _apply_factors(psi, factors, skip)[0]


def _apply_factors(
    psi: th.Tensor, factors: list[th.Tensor], skip: tuple[int, ...] = (), spare: th.Tensor | None = None
) -> tuple[th.Tensor, th.Tensor | None]:
    """:func:`apply_factors`; with ``spare`` (``(N, D)``, contiguous, like ``psi``) every product writes into the
    other of the two buffers instead of fresh memory. Returns the result and the other buffer (``None`` without)."""
    sizes, dim, last = [f.shape[-1] for f in factors], psi.shape[1], len(factors) - 1
    for j, f in enumerate(factors):
        if j in skip:
            continue
        pre = math.prod(sizes[:j])
        out = _apply_group(psi, f, j, j == last and j > 0, pre, dim // (pre * sizes[j]), out=spare)
        psi, spare = out, (psi if spare is not None else None)
    return psi, spare


def _kron(a: th.Tensor, b: th.Tensor) -> th.Tensor:
    """Kronecker product of stacks of square matrices ``(..., p, p)`` and ``(..., q, q)``."""
    p, q = a.shape[-1], b.shape[-1]
    lead = a.shape[:-2]
    return (a.reshape(*lead, p, 1, p, 1) * b.reshape(*lead, 1, q, 1, q)).reshape(*lead, p * q, p * q)


class StageOp:
    """One stage as an operator for the density-matrix kernel: ``rho -> U rho U^H`` with ``U`` the signed permutation
    after the Kronecker factors.

    :param factors: ``(B, d_j, d_j)`` Kronecker factors
    :param perm: ``(D,)`` gather index or ``None``
    :param sign: ``(D,)`` signs or ``None``
    """

    def __init__(self, factors: list[th.Tensor], perm: th.Tensor | None, sign: th.Tensor | None):
        self.factors, self.perm, self.sign = factors, perm, sign

    def on_density(self, rho: th.Tensor) -> th.Tensor:
        batch, dim, _ = rho.shape
        factors = [f.expand(batch, -1, -1) for f in self.factors]
        out = apply_factors(rho.reshape(batch, dim * dim), factors + [f.conj() for f in factors]).view(batch, dim, dim)
        if self.perm is not None:
            out = out[:, self.perm][:, :, self.perm]
        if self.sign is not None:
            out = out * (self.sign[:, None] * self.sign[None, :])
        return out


class StatevectorPath:
    """The statevector simulation path of a :class:`~sb3_bcqq.quantum.kernel.plan.KernelPlan` (see the module
    docstring). No state of its own; constants follow the dtype and device of the call (float32 -> complex64).

    :param plan: the compiled plan
    """

    name = "statevector"

    def __init__(self, plan: KernelPlan):
        self.plan = plan
        self.circuit = circuit = plan.circuit
        self.n_qubits, self.dim = plan.n_qubits, plan.dim
        self.n_weights, self.n_features = circuit.n_weights, circuit.n_features
        self.idle_weights = plan.idle_weights
        self.groups = qubit_groups(self.n_qubits)
        self._fits: dict = {}  # fitted weight maps, shared by the positions of one gate pattern
        self._program = self._compile(compile_stages(circuit.gates, self.n_qubits))
        self._segment_programs: list | None = None  # per plan segment, for the density-matrix kernel (made on demand)
        self._runtimes: dict = {}
        self._workspaces: dict = {}  # per thread and dtype: the reused output of a no-gradient call's factor products

    # ------------------------------------------------------------------ compilation (numpy, once)
    @staticmethod
    def _pattern_matrices(pattern: tuple, angles: np.ndarray) -> np.ndarray:
        """``E0 = A C`` and ``E1 = A (-iP) C`` ``(2, 2, 2)`` of one (stage, qubit) pattern at the given rotation angles.
        ``pattern = (after, before, axis)``: gate names (``"rx"`` ... for a trainable rotation, ``"h"`` ... fixed) of
        the gates after and before the encoding, and the encoding's rotation name (or ``None``)."""
        after, before, axis = pattern
        angle = iter(angles)

        def run(names: tuple) -> np.ndarray:
            out = np.eye(2, dtype=complex)
            for name in names:
                if name in MINUS_I_PAULI:
                    t = next(angle)
                    out = (math.cos(t / 2) * np.eye(2) + math.sin(t / 2) * MINUS_I_PAULI[name]) @ out
                else:
                    out = FIXED_1Q[name] @ out
            return out

        c_part = run(before)
        a_part = run(after)
        e1 = a_part @ MINUS_I_PAULI[axis] @ c_part if axis is not None else np.zeros((2, 2))
        return np.stack([a_part @ c_part, e1])

    def _fit(self, pattern: tuple, n_rot: int) -> np.ndarray:
        """The real map ``(2**m, 16)`` from the trigonometric features of a pattern's ``m`` rotation angles to its
        ``E0, E1`` entries (interleaved re, im): a product of one ``cos`` or ``sin`` of every half angle is a sum of
        ``cos`` of signed half-angle sums, so the entries are linear in the ``2**m`` features ``cos(t . a + offset)``
        (``a`` the half-sum signs, ``offset`` 0 or ``-pi/2``). Fitted by least squares on random angles, residual
        checked."""
        if pattern in self._fits:
            return self._fits[pattern]
        signs, offsets = _feature_signs(n_rot)
        samples = np.random.default_rng(0).uniform(-2 * math.pi, 2 * math.pi, (4 * len(offsets) + 8, n_rot))
        feats = np.cos(samples @ signs + offsets) if n_rot else np.ones((len(samples), 1))
        target = np.stack([self._pattern_matrices(pattern, t).reshape(-1) for t in samples])
        target = np.stack([target.real, target.imag], axis=-1).reshape(len(samples), -1)
        solved = np.linalg.lstsq(feats, target, rcond=None)[0]
        if np.abs(feats @ solved - target).max() > 1e-10:
            raise RuntimeError("The statevector path's weight map fit is not exact; please report this as a bug")
        self._fits[pattern] = solved
        return solved

    def _compile(self, stages: list[Stage]) -> dict:
        """The numeric program of a list of stages: the maps from weights to every (stage, qubit) matrix pair
        ``E0, E1``, from input angles to every (stage, group) factor's trigonometric features, and each stage's signed
        permutation."""
        s_count = len(stages)
        positions, feature_index, has_feature = self._single_qubit_runs(stages)
        classes = [self._weight_class(pattern, n_rot, members) for (pattern, n_rot), members in positions.items()]
        order = np.concatenate([c["where"] for c in classes])
        perms, signs_ = zip(*[signed_permutation(stage.pairs, self.n_qubits) for stage in stages], strict=True)
        return dict(
            n_stages=s_count,
            classes=classes,
            inverse=np.argsort(order),  # from the classes' order back to (stage, qubit) order
            single_class=len(classes) == 1 and np.array_equal(order, np.arange(s_count * self.n_qubits)),
            size_classes=self._size_classes(feature_index, has_feature),
            perms=list(perms),
            signs=list(signs_),
            readout_skip=self._readout_skip(perms[-1]) if s_count > 1 else (),
        )

    def _single_qubit_runs(self, stages: list[Stage]) -> tuple[dict[tuple, list], np.ndarray, np.ndarray]:
        """Each (stage, qubit)'s run of one-qubit gates, by its pattern (the rotations' names after and before its
        encoding, the encoding's axis) and number of trainable rotations: ``{(pattern, n_rot): [(stage, qubit, weight
        indices)]}``; and the feature each (stage, qubit) encodes, ``(S, n)``, where ``has_feature``."""
        n, s_count = self.n_qubits, len(stages)
        positions: dict[tuple, list] = {}
        feature_index = np.zeros((s_count, n), dtype=np.int64)
        has_feature = np.zeros((s_count, n), dtype=bool)
        for s, stage in enumerate(stages):
            for k, gates in enumerate(stage.singles):
                split = next((i for i, g in enumerate(gates) if g.feature is not None), None)
                after = gates if split is None else gates[split + 1 :]
                before = () if split is None else gates[:split]
                if split is not None:
                    feature_index[s, k], has_feature[s, k] = int(cast(int, gates[split].feature)), True
                axis = None if split is None else gates[split].name
                rotations = [g.weight for g in (*before, *after) if g.weight is not None]
                pattern = (tuple(g.name for g in after), tuple(g.name for g in before), axis)
                positions.setdefault((pattern, len(rotations)), []).append((s, k, rotations))
        return positions, feature_index, has_feature

    def _weight_class(self, pattern: tuple, n_rot: int, members: list) -> dict:
        """The (stage, qubit) runs of one pattern: where they are, the fitted map from their features to ``E0, E1``,
        and the map from the weights to their feature arguments ``(n_weights, members * n_feat)``."""
        signs, offsets = _feature_signs(n_rot)
        n_feat = len(offsets) if n_rot else 1
        feat_map = np.zeros((self.n_weights, len(members), n_feat))
        for i, (_, _, rotations) in enumerate(members):
            for j, w in enumerate(rotations):
                feat_map[w, i] += signs[j]
        return dict(
            where=np.array([s * self.n_qubits + k for s, k, _ in members]),
            n_feat=n_feat,
            n_rot=n_rot,
            feat_map=feat_map.reshape(self.n_weights, -1),
            feat_offset=np.tile(offsets if n_rot else np.zeros(1), len(members)),
            fit=self._fit(pattern, n_rot),
        )

    def _size_classes(self, feature_index: np.ndarray, has_feature: np.ndarray) -> list[dict]:
        """The qubit groups by size (at most two sizes), each with the map from the input angles to the feature
        arguments of each (stage, group) of that size ``(n_features, S |J| n_feat)`` and from those features to the
        products of ``cos`` and ``sin``."""
        s_count = feature_index.shape[0]
        starts = np.cumsum([0, *self.groups[:-1]])
        sizes: dict[int, list[int]] = {}
        for j, size in enumerate(self.groups):
            sizes.setdefault(size, []).append(j)
        size_classes = []
        for size, members in sizes.items():
            signs, offsets = _feature_signs(size)
            n_feat = 2**size
            enc_map = np.zeros((self.n_features, s_count, len(members), n_feat))
            for s in range(s_count):
                for i, j in enumerate(members):
                    for q in range(size):
                        k = starts[j] + q
                        if has_feature[s, k]:
                            enc_map[feature_index[s, k], s, i] += signs[q]
            size_classes.append(
                dict(
                    size=size,
                    groups=members,
                    qubits=np.array([starts[j] + q for j in members for q in range(size)]),
                    enc_map=enc_map.reshape(self.n_features, -1),
                    enc_offset=np.tile(offsets, s_count * len(members)),
                    to_products=_monomial_map(size),  # (n_feat, 2**size): features -> products of cos / sin
                )
            )
        return size_classes

    @staticmethod
    def _main_entries(program: dict, size_class: dict) -> tuple[int, int]:
        """``(lo, hi)``: the entries of a size class's stack (stage-major) whose full factor the readout needs: not
        the first stage's (only their first columns), nor the last stage's skipped groups at the end of the class."""
        count, s_count = len(size_class["groups"]), program["n_stages"]
        trailing = 0
        for j in reversed(size_class["groups"]):
            if j not in program["readout_skip"]:
                break
            trailing += 1
        return count, max(count, s_count * count - trailing)

    def _readout_skip(self, last_perm: np.ndarray | None) -> tuple[int, ...]:
        """The qubit groups whose factor in the last stage cannot change the readout: the observables are diagonal, so
        after the last stage's signed permutation (folded into them) they depend on some qubits only, and a unitary
        on the others leaves every expectation as it is (its backward light cone misses the readout)."""
        signs = self.plan.observable_signs
        folded = signs if last_perm is None else signs[np.argsort(last_perm)]  # readout of in[perm] as one of in
        index, n = np.arange(self.dim), self.n_qubits
        needed = [bool(np.any(folded != folded[index ^ (1 << (n - 1 - k))])) for k in range(n)]
        starts = np.cumsum([0, *self.groups])
        return tuple(j for j in range(len(self.groups)) if not any(needed[starts[j] : starts[j + 1]]))

    def _runtime(self, program: dict, dtype: th.dtype, device: th.device) -> dict:
        """The program's constants as tensors of ``dtype`` (and its complex counterpart) on ``device``, made once."""
        key = (id(program), dtype, device)
        rt = self._runtimes.get(key)
        if rt is not None:
            return rt
        if th._C._are_functorch_transforms_active():  # made as plain tensors, to be cached
            with outside_transforms():
                return self._runtime(program, dtype, device)
        cdtype = th.complex128 if dtype == th.float64 else th.complex64

        def real(a: np.ndarray) -> th.Tensor:
            return th.as_tensor(np.asarray(a, dtype=np.float64), dtype=dtype, device=device).contiguous()

        active = np.isin(np.arange(self.n_weights), self.idle_weights, invert=True)
        rt = dict(
            cdtype=cdtype,
            classes=[self._weight_class_constants(c, real) for c in program["classes"]],
            inverse=th.as_tensor(program["inverse"], device=device),
            order=th.as_tensor(np.argsort(program["inverse"]), device=device),
            size_classes=[self._size_class_constants(program, c, real, device) for c in program["size_classes"]],
            geometry=_geometry([2**g for g in self.groups]),
            perms=[None if p is None else th.as_tensor(p, device=device) for p in program["perms"]],
            inverse_perms=[None if p is None else th.as_tensor(np.argsort(p), device=device) for p in program["perms"]],
            factor_index=_factor_index(program, len(self.groups)),
            readout_skip=program["readout_skip"],
            signs=[None if s is None else real(s).to(cdtype) for s in program["signs"]],
            signs_real=real(np.repeat(self.plan.observable_signs, 2, 0)),  # (2 D, n_obs): readout on the real view
            signs_obs=real(self.plan.observable_signs),
            signs_back=real(2 * self.plan.observable_signs.T),  # (n_obs, D): the readout's backward
            active=th.as_tensor(active, device=device) if self.idle_weights else None,
            active_real=real(active),
        )
        self._runtimes[key] = rt
        return rt

    @staticmethod
    def _weight_class_constants(c: dict, real: Callable[[np.ndarray], th.Tensor]) -> dict:
        """A weight class's fitted map from its angles to the real view of its gates' entries, and its backward."""
        return dict(
            n_feat=c["n_feat"],
            n_rot=c["n_rot"],
            members=len(c["where"]),
            feat_map=real(c["feat_map"]),
            feat_map_t=real(c["feat_map"].T),
            feat_offset=real(c["feat_offset"]),
            fit=real(c["fit"]),
            # d cos(a) = -sin(a), and the conjugation of the gradients: the imaginary parts change sign
            fit_back=real(-c["fit"].T * np.tile([1.0, -1.0], 8)[:, None]),
        )

    def _size_class_constants(
        self, program: dict, c: dict, real: Callable[[np.ndarray], th.Tensor], device: th.device
    ) -> dict:
        """A group size class's encoding map, its products' layout and its selection of qubits."""
        layout = _choice_layout(c["size"])
        return dict(
            size=c["size"],
            groups=c["groups"],
            # None: the class holds every qubit in order (one group size), no selection needed
            qubits=None if np.array_equal(c["qubits"], np.arange(self.n_qubits)) else th.as_tensor(c["qubits"], device=device),
            enc_map=real(c["enc_map"]),
            enc_offset=real(c["enc_offset"]),
            to_products=real(c["to_products"]),
            layout=th.as_tensor(layout, device=device, dtype=th.int32),
            layout_inverse=th.as_tensor(np.argsort(layout), device=device, dtype=th.int32),
            layout_flat={},  # per row count: the flat gather indices of the layout and of its inverse
            main=self._main_entries(program, c),
        )

    # ------------------------------------------------------------------ forward
    def _weight_side(self, program: dict, rt: dict, weights: th.Tensor) -> list[th.Tensor]:
        """The weight-only part of every factor, per group size class: ``(S |J|, 2**g, P d d)`` complex, the
        Kronecker products ``T_t`` of the groups' ``E0, E1``, one row per choice ``t``, on the real view (``P``
        sets side by side in the last dimension). ``E0, E1`` of every (stage, qubit) come from one ``addmm`` + ``cos``
        and a fitted map per gate pattern."""
        return self._weight_side_forward(program, rt, weights)[0]

    def _weight_side_forward(self, program: dict, rt: dict, weights: th.Tensor) -> tuple[list[th.Tensor], dict]:
        """:meth:`_weight_side`, and what :meth:`_weight_side_backward` needs: the angle arguments of every gate
        pattern's features, and per size class the groups' ``E0, E1`` entries and their partial outer products."""
        p = weights.shape[0]
        s_count, n = program["n_stages"], self.n_qubits
        parts: list[th.Tensor] = []
        arguments: list[th.Tensor | None] = []
        for c in rt["classes"]:
            if c["n_rot"]:
                argument = th.addmm(c["feat_offset"], weights, c["feat_map"])
                arguments.append(argument)
                parts.append((th.cos(argument).view(-1, c["n_feat"]) @ c["fit"]).view(p, -1, 16))
            else:
                arguments.append(None)
                parts.append(c["fit"].view(1, 1, 16).expand(p, len(c["feat_offset"]), 16))
        side = parts[0] if len(parts) == 1 else th.cat(parts, dim=1)
        if not program["single_class"]:
            side = side.index_select(1, rt["inverse"])
        e = th.view_as_complex(side.reshape(p, s_count, n, 2, 2, 2, 2))  # (P, S, n, choice, row, col)
        tables, kept = [], []
        for c in rt["size_classes"]:
            size, count = c["size"], len(c["groups"])
            grouped = e if c["qubits"] is None else e.index_select(2, c["qubits"])
            grouped = grouped.reshape(p * s_count * count, size, 8)  # (choice, row, col) flat
            # the outer product of the qubits' (choice, row, col) entries: for 4 qubits as that of the pairs (0, 1)
            # and (2, 3), made in one product; else qubit by qubit
            if size == 4:
                halves = grouped.view(-1, 2, 2, 8)
                pairs = (halves[:, :, 0].unsqueeze(-1) * halves[:, :, 1].unsqueeze(-2)).view(-1, 2, 64)
                table, partials = _outer(pairs[:, 0], pairs[:, 1]), [pairs]
            else:
                table, partials = grouped[:, 0], []
                for q in range(1, size):
                    partials.append(table)
                    table = _outer(table, grouped[:, q])
            kept.append((grouped, partials))
            # (c_0 i_0 j_0 c_1 i_1 j_1 ...) -> (c_0 c_1 ..., i_0 i_1 ..., j_0 j_1 ...): choices, rows, columns, by one
            # gather (a many-axis permute copies slowly)
            dd = 4**size
            table = _permute_rows(table, c["layout"], c["layout_inverse"], c["layout_flat"])
            table = th.view_as_real(table).view(p, s_count * count, 2**size, 2 * dd)
            # on the real view (the inputs' products of cos and sin are real: half the arithmetic of a complex product)
            tables.append(table.permute(1, 2, 0, 3).reshape(s_count * count, 2**size, p * 2 * dd))
        return tables, dict(arguments=arguments, kept=kept)

    def _weight_side_backward(
        self, program: dict, rt: dict, saved: dict, conj_grads: list[th.Tensor], p: int, space: th.Tensor
    ) -> th.Tensor:
        """The gradient ``(P, n_weights)`` of the weights from the *conjugated* gradients of the weight side's tables
        (in their real view): the outer products' backward as batched matrix-vector products (for 4 qubits through
        the two pairs, else from the last qubit of a group to the first; on conjugated gradients no product needs a
        conjugate), then the fitted maps and ``cos`` by hand (the conjugation folded into the map). The idle weights
        get an exact zero. ``space``: a complex buffer of at least the tables' size for the gradients in the outer
        products' order."""
        s_count, n = program["n_stages"], self.n_qubits
        grad_e = None  # conjugated gradients of every (stage, qubit)'s E0, E1 entries
        for c, grad, kept in zip(rt["size_classes"], conj_grads, saved["kept"], strict=True):
            per_qubit = _entry_grads(c, grad, kept, p, s_count, space, rt["cdtype"])
            if c["qubits"] is None:
                grad_e = per_qubit
            else:
                if grad_e is None:
                    grad_e = th.empty(p, s_count, n, 8, dtype=rt["cdtype"], device=grad.device)
                grad_e.index_copy_(2, c["qubits"], per_qubit)
        assert grad_e is not None
        grad_side = th.view_as_real(grad_e).reshape(p, s_count * n, 16)
        if not program["single_class"]:
            grad_side = grad_side.index_select(1, rt["order"])
        grad_w, offset = None, 0
        for c, argument in zip(rt["classes"], saved["arguments"], strict=True):
            part, offset = grad_side[:, offset : offset + c["members"]], offset + c["members"]
            if argument is None:
                continue
            grad_feats = (part.reshape(-1, 16) @ c["fit_back"]).view(p, -1).mul_(th.sin(argument))
            grad_w = grad_feats @ c["feat_map_t"] if grad_w is None else grad_w.addmm_(grad_feats, c["feat_map_t"])
        if grad_w is None:
            grad_w = th.zeros(p, self.n_weights, dtype=grad_side.dtype, device=grad_side.device)
        if rt["active"] is not None:
            grad_w.mul_(rt["active_real"])
        return grad_w

    def _factors(self, rt: dict, angles: th.Tensor, tables: list[th.Tensor], reuse: bool = False) -> list[th.Tensor]:
        """The Kronecker factors of every stage and group, per group size class ``(S |J|, B P, d, d)`` (rows ordered
        input-major), from the weight side's tables and the input angles: one ``addmm`` + ``cos``, the products of
        ``cos`` and ``sin`` from one small product with the fitted map, and one batched product per size class.
        ``reuse`` (a no-gradient call whose factors do not outlive it): the products are written into this thread's
        workspace (:meth:`_workspace`) instead of fresh memory."""
        batch, out, offset = angles.shape[0], [], 0
        shapes = [(table.shape[0], batch, table.shape[-1]) for table in tables]
        space = self._workspace("factors", sum(math.prod(s) for s in shapes), tables[0]) if reuse else None
        for c, table, shape in zip(rt["size_classes"], tables, shapes, strict=True):
            entries, d = table.shape[0], 2 ** c["size"]
            _, products = _input_products(c, angles, entries)
            if space is None:
                raw = th.bmm(products, table)
            else:
                raw = th.bmm(products, table, out=space[offset : offset + math.prod(shape)].view(shape))
                offset += math.prod(shape)
            out.append(th.view_as_complex(raw.view(entries, -1, d * d, 2)).view(entries, -1, d, d))
        return out

    def _readout_factors(
        self, rt: dict, angles: th.Tensor, tables: list[th.Tensor], keep: list
    ) -> tuple[list[th.Tensor], list[th.Tensor]]:
        """:meth:`_factors` for the readout: per size class the full factors of its main entries
        (:meth:`_main_entries`) ``(hi - lo, B P, d, d)`` and only the first columns of the first stage's
        ``(lo, B P, d)``; ``keep`` gets the ``cos`` arguments and the products."""
        batch, mains, columns = angles.shape[0], [], []
        for c, table in zip(rt["size_classes"], tables, strict=True):
            entries, d = table.shape[0], 2 ** c["size"]
            lo, hi = c["main"]
            arguments, products = _input_products(c, angles, entries)
            keep.append((arguments, products))
            rows = batch * (table.shape[-1] // (2 * d * d))  # B P
            raw = th.bmm(products[lo:hi], table[lo:hi])
            mains.append(th.view_as_complex(raw.view(hi - lo, rows, d, d, 2)))
            raw = th.bmm(products[:lo], _first_columns(table[:lo], d))
            columns.append(th.view_as_complex(raw.view(lo, rows, d, 2)))
        return mains, columns

    def _workspace(self, name: str, numel: int, like: th.Tensor) -> th.Tensor:
        """This thread's reusable buffer ``name`` of at least ``numel`` entries of ``like``'s dtype and device (grown
        when too small), for a temporary that does not outlive the computation it serves (a no-gradient call's
        factors, the backward's gradients of the factors and tables). Such temporaries are megabytes from 8 qubits
        on; allocated afresh each time, glibc may serve them from pages it faults in anew."""
        key = (name, threading.get_ident(), like.dtype, like.device)
        space = self._workspaces.get(key)
        if space is None or space.numel() < numel:
            if len(self._workspaces) >= 64:  # threads come and go: keep a bounded number of buffers
                self._workspaces.clear()
            space = self._workspaces[key] = th.empty(numel, dtype=like.dtype, device=like.device)
        return space

    @staticmethod
    def _per_stage(rt: dict, factors: list[th.Tensor]) -> list[list[th.Tensor]]:
        """The factors as a list per stage, in group order."""
        pieces = [f.unbind(0) for f in factors]
        return [[pieces[c][i] for c, i in stage] for stage in rt["factor_index"]]

    def _evolve(self, rt: dict, factors: list[th.Tensor], readout: bool = False, in_place: bool = False) -> th.Tensor:
        """The final states ``(B P, D)`` (input-major rows) of the stages' factors, starting from ``|0...0>``; with
        ``readout`` as the readout sees them (:func:`_evolve_keeping`); ``in_place``: see :func:`_evolve_plain`."""
        skip = rt["readout_skip"] if readout else None
        return _evolve_plain(self._per_stage(rt, factors), rt["perms"], rt["signs"], skip, in_place)

    def _sets(self, weights: th.Tensor, single_set: bool) -> tuple[th.Tensor, tuple]:
        if single_set:
            if weights.numel() != self.n_weights:
                raise ValueError(f"Expected one parameter set of {self.n_weights} weights, got shape {tuple(weights.shape)}")
            return weights.reshape(1, self.n_weights), ()
        if weights.shape[-1] != self.n_weights:
            raise ValueError(f"Expected weights of shape (..., {self.n_weights}), got {tuple(weights.shape)}")
        return weights.reshape(-1, self.n_weights), tuple(weights.shape[:-1])

    def _check_angles(self, angles: th.Tensor) -> None:
        if angles.dim() != 2 or angles.shape[1] != self.n_features:
            raise ValueError(f"Expected input angles of shape (batch, {self.n_features}), got {tuple(angles.shape)}")

    def _tables(self, rt: dict, sets: th.Tensor) -> list[th.Tensor]:
        """The weight side of the sets ``(P, n_weights)``, the idle weights cut from the graph (an exact zero
        gradient)."""
        if rt["active"] is not None and sets.requires_grad:
            sets = th.where(rt["active"], sets, sets.detach())
        return self._weight_side(self._program, rt, sets)

    def statevector(self, angles: th.Tensor, weights: th.Tensor, single_set: bool = False, prepared=None) -> th.Tensor:
        """Final state ``(..., B, D)`` for input angles ``(B, n_features)`` and weights ``(..., n_weights)`` (with
        ``single_set``: one set in any shape, the result ``(B, D)``); ``prepared``: :meth:`prepare` of the weights."""
        return self._states(angles, weights, single_set, prepared, readout=False)

    def _states(self, angles: th.Tensor, weights: th.Tensor, single_set: bool, prepared, readout: bool) -> th.Tensor:
        """:meth:`statevector`; with ``readout`` the states as the readout sees them (:func:`_evolve_keeping`)."""
        self._check_angles(angles)
        sets, lead = self._sets(weights, single_set)
        rt = self._runtime(self._program, weights.dtype, weights.device)
        tables = prepared if prepared is not None else self._tables(rt, sets)
        # without gradient (and outside torch.func) the factors live only inside this call: their memory is reused
        reuse = not th.is_grad_enabled() and not th._C._are_functorch_transforms_active()
        psi = self._evolve(rt, self._factors(rt, angles, tables, reuse=reuse), readout, in_place=reuse)
        batch, p = angles.shape[0], sets.shape[0]
        if p > 1:
            psi = psi.view(batch, p, self.dim).transpose(0, 1)
        return psi.reshape(*lead, batch, self.dim)

    def expectations_with_next(
        self, angles: th.Tensor, weights: th.Tensor, next_angles: th.Tensor, extra_weights: th.Tensor
    ) -> tuple[th.Tensor, th.Tensor]:
        """The expectations ``(P, B, n_obs)`` of the sets ``weights`` ``(P, n_weights)`` on ``angles``, differentiable,
        and without gradient those ``(P + E, B', n_obs)`` of the same sets followed by ``extra_weights``
        ``(E, n_weights)`` on ``next_angles``: two evaluations that share the weight side of ``weights`` (a
        training step's values on ``s`` and ``s'``)."""
        self._check_angles(angles)
        self._check_angles(next_angles)
        sets, _ = self._sets(weights, False)
        extra, _ = self._sets(extra_weights, False)
        rt = self._runtime(self._program, weights.dtype, weights.device)
        if _hand_written(angles, sets):
            shared: dict = {}  # the forward leaves its tables here
            values = self._circuit(angles, sets, False, shared)
            tables = shared["tables"]
        else:
            tables = self._tables(rt, sets)
            values = self.readout(self._states(angles, sets, False, tables, readout=True))
        with th.no_grad():
            joined = [
                th.cat([t.detach(), u], dim=-1)  # the sets side by side in the last dimension
                for t, u in zip(tables, self._weight_side(self._program, rt, extra), strict=True)
            ]
            next_values = self.readout(self._states(next_angles, th.cat([sets.detach(), extra]), False, joined, True))
        return values, next_values

    def readout(self, psi: th.Tensor) -> th.Tensor:
        """Expectation values ``(..., B, n_obs)`` of the observables in the states ``psi`` ``(..., B, D)``."""
        rt = self._runtime(self._program, psi.real.dtype, psi.device)
        return th.view_as_real(psi).flatten(-2).square() @ rt["signs_real"]

    def expectations(self, angles: th.Tensor, weights: th.Tensor, single_set: bool = False) -> th.Tensor:
        """Exact expectation values ``(..., B, n_obs)`` (``(B, n_obs)`` with ``single_set``), differentiable."""
        if not _hand_written(angles, weights):
            return self.readout(self._states(angles, weights, single_set, None, readout=True))
        return self._circuit(angles, weights, single_set)

    def _circuit(self, angles: th.Tensor, weights: th.Tensor, single_set: bool, shared: dict | None = None) -> th.Tensor:
        """:meth:`expectations` through :class:`_Circuit` (the weights in their own shape: no view nodes around it)."""
        self._check_angles(angles)
        _, lead = self._sets(weights, single_set)
        rt = self._runtime(self._program, weights.dtype, weights.device)
        return cast(th.Tensor, _Circuit.apply(self, rt, angles, weights, (*lead, angles.shape[0]), shared))

    def prepare(self, weights: th.Tensor) -> list[th.Tensor]:
        """The weight side of a no-gradient evaluation (``E0, E1`` of every stage), to reuse while the weights stay."""
        sets, _ = self._sets(weights, False)
        with th.no_grad():
            return self._weight_side(self._program, self._runtime(self._program, weights.dtype, weights.device), sets)

    def probabilities(self, angles: th.Tensor, weights: th.Tensor, prepared=None) -> th.Tensor:
        """Exact outcome probabilities ``(..., B, D)`` (no gradient)."""
        with th.no_grad():
            psi = self.statevector(angles, weights, prepared=prepared)
            return th.view_as_real(psi).square().sum(-1)

    def signs(self, like: th.Tensor) -> th.Tensor:
        """``(D, n_obs)`` eigenvalues of the observables on the basis states."""
        return self._runtime(self._program, like.real.dtype, like.device)["signs_obs"]

    # ------------------------------------------------------------------ the public plan API (noise)
    def initial_state(self, dtype: th.dtype, device: th.device) -> th.Tensor:
        """``|0...0>`` ``(D,)``: this path works in the computational basis throughout."""
        cdtype = th.complex128 if dtype in (th.float64, th.complex128) else th.complex64
        state = th.zeros(self.dim, dtype=cdtype, device=device)
        state[0] = 1.0
        return state

    def segment_operators(self, angles: th.Tensor, weights: th.Tensor) -> list[list[StageOp]]:
        """Per segment of the plan, its stages as :class:`StageOp` operators (one parameter set ``(n_weights,)``)."""
        if self._segment_programs is None:
            self._segment_programs = [self._compile(compile_stages(seg.gates, self.n_qubits)) for seg in self.plan.segments]
        self._check_angles(angles)
        sets, _ = self._sets(weights, False)
        out = []
        for program in self._segment_programs:
            rt = self._runtime(program, weights.dtype, weights.device)
            per_stage = self._per_stage(rt, self._factors(rt, angles, self._weight_side(program, rt, sets)))
            out.append([StageOp(per_stage[s], rt["perms"][s], rt["signs"][s]) for s in range(program["n_stages"])])
        return out


def _factor_index(program: dict, n_groups: int) -> list[list[tuple[int, int]]]:
    """Per stage and group: the size class holding its factor and the factor's index in that class's stack."""
    index: list[list[tuple[int, int]]] = [[(0, 0)] * n_groups for _ in range(program["n_stages"])]
    for c, size_class in enumerate(program["size_classes"]):
        count = len(size_class["groups"])
        for s in range(program["n_stages"]):
            for i, j in enumerate(size_class["groups"]):
                index[s][j] = (c, s * count + i)
    return index


def _apply_group(
    x: th.Tensor, f: th.Tensor, j: int, last: bool, pre: int, post: int, out: th.Tensor | None = None
) -> th.Tensor:
    """``x`` ``(N, D)`` with the factor ``f`` ``(N, d, d)`` applied to group ``j`` (``pre`` amplitudes before it,
    ``post`` after it in the index order); written into ``out`` (``(N, D)``, contiguous, not ``x``) when given."""
    n, d = f.shape[0], f.shape[-1]
    if j == 0:
        return th.bmm(f, x.reshape(n, d, post), out=None if out is None else out.view(n, d, post)).view(n, -1)
    if last:
        return th.bmm(x.reshape(n, pre, d), f.mT, out=None if out is None else out.view(n, pre, d)).view(n, -1)
    y = th.matmul(f.unsqueeze(1), x.reshape(n, pre, d, post), out=None if out is None else out.view(n, pre, d, post))
    return y.view(n, -1)


def _apply_group_backward(
    h: th.Tensor,
    x: th.Tensor,
    f: th.Tensor,
    j: int,
    last: bool,
    pre: int,
    post: int,
    grad_f: th.Tensor,
    out: th.Tensor | None = None,
    scratch: th.Tensor | None = None,
) -> th.Tensor:
    """The backward of :func:`_apply_group` on the conjugated output gradient ``h = conj(g)``: writes the conjugated
    factor gradient ``conj(g x^H)`` into ``grad_f`` and returns the conjugated input gradient ``conj(f^H g) = f^T h``
    (into ``out``, ``(N, D)`` and not ``h``, when given); no conjugate is formed. A group between others sums its
    factor gradient over the amplitudes before it from ``N pre d d`` products, kept in ``scratch`` when given."""
    n, d = f.shape[0], f.shape[-1]
    if j == 0:
        h3, x3 = h.view(n, d, post), x.view(n, d, post)
        th.bmm(h3, x3.mT, out=grad_f)
        return th.bmm(f.mT, h3, out=None if out is None else out.view(n, d, post)).view(n, -1)
    if last:
        h3, x3 = h.view(n, pre, d), x.view(n, pre, d)
        th.bmm(h3.mT, x3, out=grad_f)
        return th.bmm(h3, f, out=None if out is None else out.view(n, pre, d)).view(n, -1)
    h4, x4 = h.view(n, pre, d, post), x.view(n, pre, d, post)
    products = th.matmul(h4, x4.mT, out=None if scratch is None else scratch[: n * pre * d * d].view(n, pre, d, d))
    th.sum(products, dim=1, out=grad_f)
    y = th.matmul(f.mT.unsqueeze(1), h4, out=None if out is None else out.view(n, pre, d, post))
    return y.view(n, -1)


def _first_stage_state(columns: list[th.Tensor]) -> th.Tensor:
    """The product state ``c_0 (x) c_1 (x) ...`` ``(N, D)`` of the columns ``(N, d_j)``."""
    psi = columns[0]
    for c in columns[1:]:
        psi = (psi.unsqueeze(-1) * c.unsqueeze(-2)).reshape(psi.shape[0], -1)
    return psi


def _evolve_plain(
    per_stage: list[list[th.Tensor]],
    perms: list,
    signs: list,
    readout_skip: tuple[int, ...] | None = None,
    in_place: bool = False,
) -> th.Tensor:
    """The evolution of :func:`_evolve_keeping` in plain differentiable ops (without gradient and under
    ``torch.func`` transforms); ``readout_skip`` (``None``: the true state) as there. With ``in_place`` (no gradient,
    no transform) the states alternate between two buffers of this call instead of taking fresh memory at every
    product, gather and sign: the same ops, the same values. From about 17 qubits a batch's state is larger than the
    blocks that glibc keeps for reuse, and every fresh one is faulted in page by page."""
    psi = _first_stage_state([f[..., 0] for f in per_stage[0]])
    if len(per_stage[0]) == 1:  # a view of the factors, which may be reused after the call: the state gets its own
        psi = psi.clone()
    spare = th.empty_like(psi) if in_place else None
    final = len(per_stage) - 1
    for s, factors in enumerate(per_stage):
        if s > 0:
            psi, spare = _apply_factors(psi, factors, readout_skip if s == final and readout_skip else (), spare)
        if perms[s] is not None:
            if spare is None:
                psi = psi.index_select(-1, perms[s])
            else:
                psi, spare = th.index_select(psi, -1, perms[s], out=spare), psi
        if signs[s] is not None and not (s == final > 0 and readout_skip is not None):
            psi = psi * signs[s] if spare is None else psi.mul_(signs[s])
    return psi


def _geometry(dims: list[int]) -> tuple[list[int], list[int], list[int]]:
    """The group dimensions and, per group, the amplitudes before and after it in the index order."""
    dim = math.prod(dims)
    pres = [math.prod(dims[:j]) for j in range(len(dims))]
    return dims, pres, [dim // (pres[j] * dims[j]) for j in range(len(dims))]


def _input_products(size_class: dict, angles: th.Tensor, entries: int) -> tuple[th.Tensor, th.Tensor]:
    """The ``cos`` arguments of the inputs' trigonometric features ``(B, entries d)`` and the products of ``cos`` and
    ``sin`` of the half angles ``(entries, B, d)`` of a size class (one ``addmm`` + ``cos``, one small product)."""
    batch, d = angles.shape[0], 2 ** size_class["size"]
    arguments = th.addmm(size_class["enc_offset"], angles, size_class["enc_map"])
    products = (th.cos(arguments).view(batch * entries, d) @ size_class["to_products"]).view(batch, entries, d)
    return arguments, products.transpose(0, 1)


def _first_columns(table: th.Tensor, d: int) -> th.Tensor:
    """The entries of a table ``(E, d, P 2 d d)`` (real view) that make the factors' first columns: ``(E, d, P 2 d)``."""
    entries, choices = table.shape[:2]
    return table.view(entries, choices, -1, d, d, 2).select(-2, 0).reshape(entries, choices, -1)


def _evolve_keeping(rt: dict, mains: list[th.Tensor], columns: list[th.Tensor]) -> tuple[th.Tensor, list[list]]:
    """The final states ``(N, D)`` *as the readout sees them* (the factors of ``rt["readout_skip"]`` in the last stage
    and its signs left out: neither changes an expectation) from the main factors and the first stage's columns
    (:meth:`StatevectorPath._readout_factors`), and the state before every (stage, group) factor (for
    :func:`_evolve_backward`; ``None`` for a factor left out)."""
    index, skip = rt["factor_index"], rt["readout_skip"]
    offsets = [c["main"][0] for c in rt["size_classes"]]
    pieces = [f.unbind(0) for f in mains]  # every factor as a view, in one call per size class
    sizes, pres, posts = rt["geometry"]
    last, final = len(sizes) - 1, len(index) - 1
    psi = _first_stage_state([columns[c][i] for c, i in index[0]])
    inputs: list[list] = []
    for s, stage in enumerate(index):
        if s > 0:
            kept: list = []
            for j, (c, i) in enumerate(stage):
                if s == final and j in skip:
                    kept.append(None)
                    continue
                kept.append(psi)
                psi = _apply_group(psi, pieces[c][i - offsets[c]], j, j == last and j > 0, pres[j], posts[j])
            inputs.append(kept)
        if rt["perms"][s] is not None:
            psi = psi.index_select(-1, rt["perms"][s])
        if rt["signs"][s] is not None and s < final:  # in place on a state this stage made (the first's may be a view)
            psi = psi.mul_(rt["signs"][s]) if s > 0 or rt["perms"][s] is not None else psi * rt["signs"][s]
    return psi, inputs


def _evolve_backward(
    rt: dict, inputs: list[list], mains: list[th.Tensor], columns: list[th.Tensor], h: th.Tensor, spaces: list
) -> tuple[list[th.Tensor], list[th.Tensor]]:
    """The backward of :func:`_evolve_keeping` on the conjugated gradient ``h = conj(g)`` of the final states (``h``
    is overwritten): the *conjugated* gradients of the main factors (written into ``spaces``, one buffer per size
    class) and of the first stage's columns. The stages are walked back with the inverse permutations; ``f^T h`` is
    the conjugated gradient of a factor's input and ``h x^T`` that of the factor, so no product needs a conjugate."""
    index = rt["factor_index"]
    offsets = [c["main"][0] for c in rt["size_classes"]]
    grads = [space[: f.numel()].view(f.shape) for f, space in zip(mains, spaces, strict=True)]
    pieces, grad_pieces = [f.unbind(0) for f in mains], [g.unbind(0) for g in grads]
    sizes, pres, posts = rt["geometry"]
    n, last = columns[0].shape[1], len(sizes) - 1
    spare = th.empty_like(h)  # h and spare alternate (as in _evolve_plain): no fresh state at every product
    middle = [n * pres[j] * sizes[j] ** 2 for j in range(1, len(sizes) - 1)]
    scratch = h.new_empty(max(middle)) if middle else None
    for s in range(len(index) - 1, -1, -1):
        if rt["signs"][s] is not None and s < len(index) - 1:
            h = h.mul_(rt["signs"][s])
        if rt["inverse_perms"][s] is not None:
            h, spare = th.index_select(h, -1, rt["inverse_perms"][s], out=spare), h
        if s == 0:
            break
        for j in range(len(sizes) - 1, -1, -1):
            c, i = index[s][j]
            if inputs[s - 1][j] is None:  # left out of the forward: it cannot change the readout
                if i - offsets[c] < len(grad_pieces[c]):  # (computed only when not at the end of its class)
                    grad_pieces[c][i - offsets[c]].zero_()
                continue
            k = i - offsets[c]
            h, spare = (
                _apply_group_backward(
                    h,
                    inputs[s - 1][j],
                    pieces[c][k],
                    j,
                    j == last and j > 0,
                    pres[j],
                    posts[j],
                    grad_pieces[c][k],
                    spare,
                    scratch,
                ),
                h,
            )
    column_grads = [th.empty_like(cl) for cl in columns]
    firsts = [columns[c][i] for c, i in index[0]]
    for j, (c, i) in enumerate(index[0]):
        hj = h.view(n, pres[j], sizes[j] * posts[j])
        if pres[j] > 1:  # contract with the columns before and after group j
            hj = th.bmm(_first_stage_state(firsts[:j]).unsqueeze(1), hj)
        hj = hj.view(n, sizes[j], posts[j])
        if posts[j] > 1:
            hj = _matvec(hj, _first_stage_state(firsts[j + 1 :]))
        column_grads[c][i].copy_(hj.view(n, sizes[j]))
    return grads, column_grads


def _entry_grads(c: dict, grad: th.Tensor, kept: tuple, p: int, s_count: int, space: th.Tensor, cdtype: th.dtype) -> th.Tensor:
    """The conjugated gradients ``(P, S, |J| g, 8)`` of the ``E0, E1`` entries of one group size class's qubits, from
    its table's conjugated gradient ``grad`` (real view): the outer products' backward as batched matrix-vector
    products (for 4 qubits through the two pairs, else from the last qubit of a group to the first), on the forward's
    group entries and partial products ``kept``; ``space`` holds the gradient in the outer products' order."""
    grouped, partials = kept
    size, count = c["size"], len(c["groups"])
    rows, dd = p * s_count * count, 4**size
    g = grad.view(s_count * count, 2**size, p, 2 * dd)
    if p > 1:
        g = g.permute(2, 0, 1, 3).contiguous()
    g = th.view_as_complex(g.view(rows, 2**size * dd, 2))  # the layout's order
    flat = _flat_indices(rows, c["layout"], c["layout_inverse"], c["layout_flat"])[1]
    h = th.index_select(g.reshape(-1), 0, flat, out=space[: g.numel()])
    # table = a (x) b: the conjugated gradients are a^T h of b and h b of a (no conjugate needed)
    if size == 4:  # a, b: the pairs (0, 1), (2, 3); then each pair's members
        hv, pairs = h.view(rows, 64, 64), partials[0]
        # (products into strided views of one buffer, out=, run slower than fresh results stacked)
        pair_grads = th.stack((_matvec(hv, pairs[:, 1]), th.bmm(pairs[:, 0].unsqueeze(1), hv).squeeze(1)), 1)
        pair_grads = pair_grads.view(2 * rows, 8, 8)
        members = grouped.view(2 * rows, 2, 8)
        per_member = th.stack((_matvec(pair_grads, members[:, 1]), th.bmm(members[:, 0].unsqueeze(1), pair_grads).squeeze(1)))
        return per_member.transpose(0, 1).reshape(p, s_count, count * size, 8)
    # a: the qubits before q, b: qubit q, from the last qubit to the first
    per_qubit = th.empty(size, rows, 8, dtype=cdtype, device=g.device)
    for q in range(size - 1, 0, -1):
        hv = h.view(rows, -1, 8)
        per_qubit[q] = th.bmm(partials[q - 1].unsqueeze(1), hv).squeeze(1)
        h = _matvec(hv, grouped[:, q])
    per_qubit[0] = h.view(rows, 8)
    return per_qubit.transpose(0, 1).reshape(p, s_count, count * size, 8)


def _hand_written(angles: th.Tensor, weights: th.Tensor) -> bool:
    """Whether a call goes through :class:`_Circuit`: a gradient is wanted, outside ``torch.func`` transforms."""
    return (
        th.is_grad_enabled()
        and (weights.requires_grad or angles.requires_grad)
        and not th._C._are_functorch_transforms_active()
    )


class _Circuit(th.autograd.Function):
    """The statevector path's expectations ``(B P, n_obs)`` (input-major rows) from input angles and parameter sets,
    as one autograd node with a hand-written backward. The forward runs the path's plain ops and keeps what the
    backward needs (the weight side's partial products, the inputs' products of ``cos`` and ``sin``, the factors,
    the state before every factor); the backward runs on conjugated gradients throughout (readout, evolution,
    factors, weight side), so that no conjugate is formed, and gives the angles' gradient only when asked.
    ``shared``: a dict (or ``None``) that gets the weight side's tables, for a no-gradient evaluation to reuse."""

    @staticmethod
    def forward(ctx, path, rt, angles, weights, shape, shared):
        sets = weights.reshape(-1, path.n_weights)
        tables, saved = path._weight_side_forward(path._program, rt, sets)
        if shared is not None:
            shared["tables"] = tables
        kept: list = []
        mains, columns = path._readout_factors(rt, angles, tables, kept)
        psi, inputs = _evolve_keeping(rt, mains, columns)
        ctx.path, ctx.rt, ctx.p, ctx.weights_shape = path, rt, sets.shape[0], weights.shape
        ctx.table_sizes = [t.numel() // 2 for t in tables]  # complex entries
        # saved as the node's tensors (freed after the backward unless the graph is retained), flat in an order that
        # the plan's shapes determine: the weight side's arguments, per size class the groups' entries and partial
        # products, per size class the inputs' arguments and products, the tables (when the angles need a gradient),
        # the factors, the final state, the state before every factor
        leaves = list(saved["arguments"])
        for grouped, partials in saved["kept"]:
            leaves += [grouped, *partials]
        for pair in kept:
            leaves += pair
        leaves += tables if ctx.needs_input_grad[2] else [None] * len(tables)
        leaves += [*mains, *columns, psi]
        for stage in inputs:
            leaves += stage
        ctx.save_for_backward(*leaves)
        values = th.view_as_real(psi).flatten(-2).square() @ rt["signs_real"]  # (B P, n_obs), input-major
        if ctx.p > 1:
            values = values.view(angles.shape[0], ctx.p, -1).transpose(0, 1).contiguous()
        return values.view(*shape, -1)

    @staticmethod
    def backward(ctx, grad):
        check_first_order()
        path, rt, p = ctx.path, ctx.rt, ctx.p
        saved, kept, tables, mains, columns, psi, inputs = _unpack(ctx.saved_tensors, rt)
        n_obs = grad.shape[-1]
        if p > 1:  # (P, B, n_obs) -> (B P, n_obs), input-major like the states
            grad = grad.reshape(p, -1, n_obs).transpose(0, 1)
        grad = grad.reshape(-1, n_obs)
        # d/d psi of sum_k g_k <psi|O_k|psi> is 2 psi (g O): its conjugate is conj(psi) (2 g O)
        h = th.conj_physical(psi).mul_(grad @ rt["signs_back"])
        # the backward's large temporaries (the factors' and the tables' gradients, the latter in two orders) live in
        # one of the path's per-thread buffers: none of them is returned
        sizes, table_sizes = [f.numel() for f in mains], ctx.table_sizes
        space = path._workspace("backward", sum(sizes) + 2 * sum(table_sizes), psi).split_with_sizes(
            [*sizes, *table_sizes, sum(table_sizes)]
        )
        main_grads, column_grads = _evolve_backward(rt, inputs, mains, columns, h, space[: len(sizes)])
        grad_angles = grad_sets = None
        batch = psi.shape[0] // p
        if ctx.needs_input_grad[3]:
            table_grads = _table_grads(rt, kept, main_grads, column_grads, space[len(sizes) : -1], batch, p)
            grad_sets = path._weight_side_backward(path._program, rt, saved, table_grads, p, space[-1])
            grad_sets = grad_sets.view(ctx.weights_shape)
        if ctx.needs_input_grad[2]:
            grad_angles = _angle_grads(rt, kept, main_grads, column_grads, tables, batch)
        return None, None, grad_angles, grad_sets, None, None


def _unpack(leaves_saved: tuple, rt: dict) -> tuple:
    """:meth:`_Circuit.forward`'s saved tensors back in their groups: the weight side's ``saved`` (arguments, per size
    class the groups' entries and partial products), per size class the inputs' arguments and products, the tables,
    the factors (main and first columns), the final state, the state before every factor."""
    leaves = iter(leaves_saved)
    take = lambda k: [next(leaves) for _ in range(k)]  # noqa: E731
    size_classes = rt["size_classes"]
    saved = dict(
        arguments=take(len(rt["classes"])),
        kept=[(next(leaves), take(1 if c["size"] == 4 else c["size"] - 1)) for c in size_classes],
    )
    kept = [tuple(take(2)) for _ in size_classes]
    tables, mains, columns = take(len(size_classes)), take(len(size_classes)), take(len(size_classes))
    psi = next(leaves)
    inputs = [take(len(stage)) for stage in rt["factor_index"][1:]]
    return saved, kept, tables, mains, columns, psi, inputs


def _table_grads(
    rt: dict, kept: list, main_grads: list, column_grads: list, outs: list, batch: int, p: int
) -> list[th.Tensor]:
    """Factor = products @ table on the real view: the conjugated gradient of every size class's table from those of
    its factors (the first stage's only in its first columns; the entries the readout skips get zero), into ``outs``."""
    table_grads = []
    for c, (_, products), gm, gc, out in zip(rt["size_classes"], kept, main_grads, column_grads, outs, strict=True):
        (lo, hi), d = c["main"], products.shape[-1]
        width = 2 * d * d * p  # the table's last dimension
        out = th.view_as_real(out).view(products.shape[0], d, width)
        if hi > lo:
            th.bmm(products[lo:hi].mT, th.view_as_real(gm).view(hi - lo, batch, width), out=out[lo:hi])
        out[:lo].zero_()
        out[hi:].zero_()
        cols = th.bmm(products[:lo].mT, th.view_as_real(gc).view(lo, batch, width // d))
        out[:lo].view(lo, d, p, d, d, 2).select(-2, 0).copy_(cols.view(lo, d, p, d, 2))
        table_grads.append(out)
    return table_grads


def _angle_grads(rt: dict, kept: list, main_grads: list, column_grads: list, tables: list, batch: int) -> th.Tensor:
    """The input angles' gradient, through every size class's products of ``cos`` and ``sin`` and its encoding map."""
    grad_angles = None
    for c, (arguments, products), gm, gc, table in zip(
        rt["size_classes"], kept, main_grads, column_grads, tables, strict=True
    ):
        (lo, hi), d = c["main"], products.shape[-1]
        grad_products = th.zeros_like(products)
        if hi > lo:
            g_real = th.view_as_real(gm.conj_physical()).view(hi - lo, batch, table.shape[-1])
            th.bmm(g_real, table[lo:hi].mT, out=grad_products[lo:hi])
        g_real = th.view_as_real(gc.conj_physical()).view(lo, batch, table.shape[-1] // d)
        th.bmm(g_real, _first_columns(table[:lo], d).mT, out=grad_products[:lo])
        grad_products = grad_products.transpose(0, 1).reshape(-1, d)
        grad_feats = (grad_products @ c["to_products"].mT).view(arguments.shape).mul_(th.sin(arguments))
        term = grad_feats @ c["enc_map"].mT
        grad_angles = term.neg_() if grad_angles is None else grad_angles.sub_(term)
    assert grad_angles is not None
    return grad_angles


def _choice_layout(size: int) -> np.ndarray:
    """The gather index from the outer product's order ``(c_0 i_0 j_0 c_1 i_1 j_1 ...)`` to ``(c_0 c_1 ..., i_0 i_1 ...,
    j_0 j_1 ...)`` (choices, rows, columns of the Kronecker factors)."""
    order = [3 * q + axis for axis in range(3) for q in range(size)]
    return np.arange(8**size).reshape([2] * (3 * size)).transpose(order).reshape(-1)


def _monomial_map(size: int) -> np.ndarray:
    """``(2**size, 2**size)``: the trigonometric features of ``size`` angles (:func:`_feature_signs`) -> the products
    ``prod_k (cos or sin of t_k / 2)``, in the order of the Kronecker choices (choice bit 1 = ``sin``, qubit 0 most
    significant); exact (fitted by least squares on random angles, residual checked). Used from the right:
    ``products = features @ map``."""
    signs, offsets = _feature_signs(size)
    samples = np.random.default_rng(1).uniform(-2 * math.pi, 2 * math.pi, (4 * 2**size + 8, size))
    feats = np.cos(samples @ signs + offsets)
    choice = (np.arange(2**size)[:, None] >> (size - 1 - np.arange(size))[None, :]) & 1  # (2**size, size)
    trig = np.stack([np.cos(samples / 2), np.sin(samples / 2)], axis=-1)  # (N, size, 2)
    products = np.prod(np.take_along_axis(trig[:, None, :, :], choice[None, :, :, None], axis=-1)[..., 0], axis=-1)
    solved = np.linalg.lstsq(feats, products, rcond=None)[0]
    if np.abs(feats @ solved - products).max() > 1e-10:
        raise RuntimeError("The statevector path's input feature map fit is not exact; please report this as a bug")
    return solved


def _feature_signs(n_rot: int) -> tuple[np.ndarray, np.ndarray]:
    """The signed half-sums ``(n_rot, 2**n_rot)`` and offsets of the trigonometric features of ``n_rot`` angles:
    ``cos(t . a_j)`` and ``cos(t . a_j - pi/2) = sin(t . a_j)`` for every sign pattern ``a_j`` with ``+1/2`` first."""
    if n_rot == 0:
        return np.zeros((0, 1)), np.zeros(1)
    patterns = np.array([(1.0, *s) for s in itertools.product((1.0, -1.0), repeat=n_rot - 1)]).T  # (n_rot, 2**(m-1))
    half = 0.5 * patterns
    signs = np.concatenate([half, half], axis=1)
    offsets = np.concatenate([np.zeros(half.shape[1]), np.full(half.shape[1], -math.pi / 2)])
    return signs, offsets
