"""The simulator's two paths against the independent dense reference, and the paper circuit's values kept exactly."""

import numpy as np
import pytest
import reference as ref
import torch as th

from sb3_bcqq.quantum import VQC, CircuitKernel, build_circuit
from sb3_bcqq.quantum.circuit import Circuit, Gate
from sb3_bcqq.quantum.kernel import FUSED_MAX_QUBITS, choose_path

PATHS = ["fused", "statevector"]


def _check_against_reference(circuit, path, seed=0, batch=4, sets=None, tol=1e-6):
    """Values and gradients (weights and input angles) against the dense reference; ``sets=P`` evaluates ``P``
    parameter sets in one kernel call (weights ``(P, n_weights)``)."""
    kernel = CircuitKernel(circuit, path)
    assert kernel.path_name == path
    rng = np.random.default_rng(seed)
    w = rng.uniform(0, 2 * np.pi, (sets or 1, circuit.n_weights))
    a = rng.normal(size=(batch, circuit.n_features)) * 2
    wt, at = th.tensor(w if sets else w[0], requires_grad=True), th.tensor(a, requires_grad=True)
    out = kernel.expectations(at, wt)
    expected = np.stack([ref.batch_expectations(circuit, wp, a) for wp in w])
    np.testing.assert_allclose(out.detach().numpy(), expected if sets else expected[0], atol=tol)
    upstream = rng.normal(size=expected.shape)
    (out * th.tensor(upstream if sets else upstream[0])).sum().backward()
    jac = [[ref.jacobians(circuit, wp, a[b]) for b in range(batch)] for wp in w]
    grad_w = np.stack([sum(upstream[p, b] @ jac[p][b][0] for b in range(batch)) for p in range(len(w))])
    grad_a = sum(np.stack([upstream[p, b] @ jac[p][b][1] for b in range(batch)]) for p in range(len(w)))
    np.testing.assert_allclose(wt.grad.numpy(), grad_w if sets else grad_w[0], atol=tol)
    np.testing.assert_allclose(at.grad.numpy(), grad_a, atol=tol)


@pytest.mark.parametrize("path", PATHS)
@pytest.mark.parametrize("encoding", ["cyclic", "standard", "none"])
@pytest.mark.parametrize("size", [(4, 5, 2), (3, 2, 3), (2, 3, 1), (6, 2, 3), (1, 2, 1)])
def test_values_and_gradients_match_the_dense_reference(path, encoding, size):
    n, layers, outputs = size
    _check_against_reference(build_circuit(n, layers, outputs, encoding), path)
    _check_against_reference(build_circuit(n, layers, outputs, encoding), path, seed=2, sets=3)
    if n > 2:
        _check_against_reference(build_circuit(n, layers, outputs, encoding, entanglement="ring"), path, seed=1)


@pytest.mark.slow
@pytest.mark.parametrize("n", list(range(1, 13)))
def test_both_paths_match_the_reference_from_1_to_12_qubits(n):
    """Every size the statevector path serves, and the fused one up to where its dense unitaries stay small; two
    parameter sets in one call; more inputs than qubits from 5 qubits on (the cyclic rule spreads them)."""
    inputs = n + 3 if n >= 5 else n
    circuit = build_circuit(n, 2 if n > 8 else 3, min(n, 3), "cyclic", "ring" if n > 2 else "chain", n_inputs=inputs)
    for path in PATHS if n <= 8 else ["statevector"]:
        _check_against_reference(circuit, path, seed=n, batch=2, sets=2)


@pytest.mark.parametrize("path", PATHS)
def test_general_gate_lists_match_the_reference(path):
    # uneven per-qubit sequences, several fixed gates, encodings not on every qubit, a shared weight
    gates = (
        Gate("h", (1,)),
        Gate("rx", (0,), feature=1),
        Gate("rx", (2,), feature=0),
        Gate("ry", (0,), weight=0),
        Gate("rz", (0,), weight=1),
        Gate("rx", (0,), weight=2),
        Gate("ry", (2,), weight=3),
        Gate("cx", (0, 2)),
        Gate("swap", (1, 2)),
        Gate("rz", (1,), weight=3),
        Gate("cz", (2, 0)),
        Gate("rx", (1,), feature=2),
        Gate("ry", (1,), weight=4),
        Gate("x", (0,)),
        Gate("z", (2,)),
    )
    circuit = Circuit(n_qubits=3, gates=gates, observables=((0,), (1, 2), (0, 1, 2)), n_weights=5, n_features=3)
    _check_against_reference(circuit, path)
    _check_against_reference(circuit, path, seed=1, sets=2)


def _random_circuit(rng: np.random.Generator, n: int) -> Circuit:
    """A gate list drawn at random: runs of ``Rx`` encodings on distinct qubits, trainable rotations (some sharing a
    weight), one- and two-qubit fixed gates, in any order, ending with a trainable rotation."""
    gates: list[Gate] = []
    n_weights = 0
    for _ in range(int(rng.integers(3, 13))):
        kind = rng.random()
        if kind < 0.25:
            qubits = rng.permutation(n)[: int(rng.integers(1, n + 1))]
            gates += [Gate("rx", (int(q),), feature=int(rng.integers(n))) for q in qubits]
        elif kind < 0.7:
            shared = n_weights > 0 and rng.random() < 0.2
            weight = int(rng.integers(n_weights)) if shared else n_weights
            gates.append(Gate(str(rng.choice(["rx", "ry", "rz"])), (int(rng.integers(n)),), weight=weight))
            n_weights += 0 if shared else 1
        elif kind < 0.85 or n < 2:
            gates.append(Gate(str(rng.choice(["h", "x", "z"])), (int(rng.integers(n)),)))
        else:
            pair = tuple(int(q) for q in rng.permutation(n)[:2])
            gates.append(Gate(str(rng.choice(["cz", "cx", "swap"])), pair))
    gates.append(Gate("ry", (int(rng.integers(n)),), weight=n_weights))
    features = sorted({g.feature for g in gates if g.feature is not None})
    remap = {f: i for i, f in enumerate(features)}  # every input angle is read
    gates = [Gate(g.name, g.wires, weight=g.weight, feature=remap[g.feature]) if g.feature is not None else g for g in gates]
    observables = ((0,),) if n == 1 else ((0,), tuple(range(n)))
    return Circuit(
        n_qubits=n, gates=tuple(gates), observables=observables, n_weights=n_weights + 1, n_features=len(features) or 1
    )


@pytest.mark.parametrize("path", PATHS)
def test_random_gate_lists_match_the_reference(path):
    """Twenty gate lists drawn at random on 1-4 qubits (the fused path: those it compiles), values and gradients."""
    rng = np.random.default_rng(7)
    checked = 0
    while checked < 20:
        circuit = _random_circuit(rng, int(rng.integers(1, 5)))
        if path == "fused" and choose_path(circuit) != "fused":
            continue
        _check_against_reference(circuit, path, seed=checked, batch=3, sets=2 if checked % 2 else None)
        checked += 1


def test_gate_lists_only_the_statevector_path_takes():
    """Encodings by Ry and Rz, two on one qubit in a row, an encoding after a fixed gate, a circuit that ends with an
    encoding: the fused path cannot compile them, so the choice goes to the statevector path."""
    gates = (
        Gate("rx", (0,), feature=0),
        Gate("h", (1,)),
        Gate("ry", (1,), feature=1),
        Gate("rz", (1,), feature=0),
        Gate("ry", (0,), weight=0),
        Gate("cx", (0, 1)),
        Gate("rz", (0,), weight=1),
        Gate("swap", (0, 1)),
        Gate("ry", (1,), feature=1),
    )
    circuit = Circuit(n_qubits=2, gates=gates, observables=((0,), (0, 1)), n_weights=2, n_features=2)
    assert choose_path(circuit) == "statevector"
    _check_against_reference(circuit, "statevector")
    _check_against_reference(circuit, "statevector", seed=3, sets=2)
    with pytest.raises(ValueError, match="fused path cannot compile this circuit"):
        CircuitKernel(circuit, "fused")


def _grouped_circuit(last_pairs: tuple[Gate, ...], observables: tuple[tuple[int, ...], ...], n: int = 8) -> Circuit:
    """``n`` qubits (groups of 4 on the statevector path): an encoding layer with a CZ chain, then a last layer of
    trainable rotations followed by ``last_pairs``."""
    gates = [Gate("rx", (k,), feature=k) for k in range(n)] + [Gate("ry", (k,), weight=k) for k in range(n)]
    gates += [Gate("cz", (k, k + 1)) for k in range(n - 1)]
    gates += [Gate("ry", (k,), weight=n + k) for k in range(n)] + [Gate("rz", (k,), weight=2 * n + k) for k in range(n)]
    return Circuit(n, tuple(gates) + last_pairs, observables, n_weights=3 * n, n_features=n)


def test_the_last_layer_is_left_out_only_where_it_cannot_change_the_readout():
    """A last-layer factor on qubits the readout does not see is skipped; a CX that carries qubit 5 onto the measured
    qubit 1 makes qubits 4-7 part of the readout again, and nothing is skipped. Both agree with the reference."""
    unseen = _grouped_circuit((Gate("cz", (3, 4)),), ((0, 1), (2,)))
    carried = _grouped_circuit((Gate("cx", (5, 1)),), ((1,),))
    assert CircuitKernel(unseen, "statevector").path._program["readout_skip"] == (1,)
    assert CircuitKernel(carried, "statevector").path._program["readout_skip"] == ()
    for circuit in (unseen, carried):
        _check_against_reference(circuit, "statevector", seed=4)
        _check_against_reference(circuit, "statevector", seed=5, sets=2)
    # 12 qubits, three groups: after swap(0, 4) then swap(4, 8), Z0 reads what qubit 4 held before them
    moved = CircuitKernel(_grouped_circuit((Gate("swap", (0, 4)), Gate("swap", (4, 8))), ((0,),), n=12), "statevector")
    assert moved.path._program["readout_skip"] == (0, 2)
    gen = th.Generator().manual_seed(0)
    angles, weights = th.rand(3, 12, generator=gen, dtype=th.float64), th.rand(36, generator=gen, dtype=th.float64)
    full = th.view_as_real(moved.statevector(angles, weights)).square().sum(-1) @ th.tensor(moved.plan.observable_signs)
    th.testing.assert_close(moved.expectations(angles, weights.requires_grad_()), full, rtol=0, atol=1e-12)


def _beyond_paper_circuit(n: int) -> Circuit:
    """Two layered blocks unlike the paper's: three rotations per qubit, different rotations on different qubits,
    weights out of order, one used twice and one unused, a variational block before the first encoding."""
    gates = []
    order = list(np.random.default_rng(n).permutation(3 * n))
    order[order.index(3 * n - 1)] = order[0]  # the last weight unused, the first used twice
    names = [("rx", "ry", "rz"), ("ry", "rz", "ry"), ("rz", "rx", "rz"), ("ry", "ry", "rx")]
    for block in range(2):
        if block:
            gates += [Gate("rx", (k,), feature=(k + block) % n) for k in range(n)]
        slot = iter(order)
        for k in range(n):
            for name in names[k % len(names)]:
                gates.append(Gate(name, (k,), weight=3 * n * block + int(next(slot))))
        gates += [Gate("cz", (k, k + 1)) for k in range(n - 1)]
    return Circuit(n_qubits=n, gates=tuple(gates), observables=((0,), (1, 2)), n_weights=6 * n, n_features=n)


@pytest.mark.parametrize("path", PATHS)
@pytest.mark.parametrize("n", [3, 4])
def test_circuits_beyond_the_papers_match_the_reference(path, n):
    """Three rotations per qubit, different rotations on different qubits, permuted, shared and unused weights, a
    variational block before the first encoding (the fused path's layered form, odd and even qubit counts)."""
    circuit = _beyond_paper_circuit(n)
    if path == "fused":
        assert CircuitKernel(circuit, "fused").path._layered
    _check_against_reference(circuit, path)
    _check_against_reference(circuit, path, seed=1, sets=2)


# the paper circuit (4 qubits, 5 layers, cyclic) at fixed weights and inputs, as computed by the fused path: values
# and gradients in float64 (float32's rounding depends on the CPU's vector instructions: it is checked against these)
VAL64 = [
    [0.05460361289889098, 0.35430359868063577],
    [0.12811587044917597, 0.13157216052522053],
    [0.2536573493911443, 0.23326502296633894],
    [0.32758647634575555, 0.3897532618327271],
    [0.39637425159665973, 0.08627420246744594],
    [-0.021463645192960658, 0.034816241115360164],
]
GW64 = [
    -0.33469815420444415,
    -0.0805055371391915,
    -0.010586243332963263,
    0.3681915629215526,
    -0.14476166711553873,
    -0.7044001062501923,
    0.4595394129483377,
    0.10830793253931958,
    -0.22064259157343485,
    1.1472880393330642,
    -0.40450290107885345,
    0.5934048350842409,
    -0.48899338105183165,
    -1.0395096802373884,
    0.9584247699066257,
    -0.27984630486542894,
    -1.0231723519222675,
    0.5944748848771853,
    0.47362102685273666,
    0.36007501910229706,
    0.0453214399556382,
    -1.0307022057693604,
    -0.4948286613140089,
    -0.11180968821507417,
    -0.1461056081545743,
    0.6023407237420152,
    0.11884821220880117,
    0.8183829322376819,
    -0.173669933759937,
    -0.01607047802135475,
    0.17263260040026132,
    -0.13127752322848274,
    -0.5027459635439939,
    0.0,
    -0.2803488038931315,
    -0.0,
    0.2721644486929307,
    0.0,
    0.6719354132551404,
    0.0,
]
GX64 = [
    [0.2203669621880732, -0.4061407175881041, -0.10552932684739086, 0.08726461224131754],
    [0.2041604376924113, -0.03769053165180859, 0.11485110973965448, -0.08625620232609008],
    [-0.5632624658946395, -0.2821122026249115, -0.12460720820115777, 0.405224864721798],
    [0.23077207525473833, 0.347068030852163, -0.10465537035832947, 0.20950747821901508],
    [0.16209810367724303, -0.20215845068699864, 0.09183952671422577, -0.19637023742168713],
    [-0.6071647144379914, -0.7870708687830629, -0.38763504313434083, 0.30967613531810945],
]


def _golden_inputs(dtype):
    w = th.linspace(-3.0, 3.0, 40, dtype=th.float64)
    x = th.stack([th.linspace(-2.0, 2.0, 6, dtype=th.float64) * (j + 1) / 4 for j in range(4)], dim=1)
    return w.to(dtype).requires_grad_(), x.to(dtype).requires_grad_()


def test_the_paper_circuit_is_computed_exactly_as_it_was():
    kernel = CircuitKernel(build_circuit(4, 5, 2, "cyclic"))
    assert kernel.path_name == "fused"
    w, x = _golden_inputs(th.float64)
    out = kernel.expectations(x, w)
    (out * th.tensor([[1.0, -0.5]], dtype=th.float64)).sum().backward()
    np.testing.assert_allclose(out.detach().numpy(), VAL64, rtol=0, atol=1e-15)
    np.testing.assert_allclose(w.grad.numpy(), GW64, rtol=0, atol=1e-15)
    np.testing.assert_allclose(x.grad.numpy(), GX64, rtol=0, atol=1e-15)
    w, x = _golden_inputs(th.float32)
    out = kernel.expectations(x, w)
    (out * th.tensor([[1.0, -0.5]])).sum().backward()
    assert out.dtype == w.grad.dtype == x.grad.dtype == th.float32
    # float32 to its precision (see above): within 4e-6 of the float64 values
    np.testing.assert_allclose(out.detach().numpy(), VAL64, rtol=0, atol=4e-6)
    np.testing.assert_allclose(w.grad.numpy(), GW64, rtol=0, atol=4e-6)
    np.testing.assert_allclose(x.grad.numpy(), GX64, rtol=0, atol=4e-6)
    statevector = CircuitKernel(build_circuit(4, 5, 2, "cyclic"), "statevector")
    w, x = _golden_inputs(th.float64)
    np.testing.assert_allclose(statevector.expectations(x, w).detach().numpy(), VAL64, rtol=0, atol=1e-13)


def test_the_path_is_chosen_by_the_number_of_qubits():
    for n in (1, 4, FUSED_MAX_QUBITS, FUSED_MAX_QUBITS + 1, 12):
        expected = "fused" if n <= FUSED_MAX_QUBITS else "statevector"
        circuit = build_circuit(n, 2, 1)
        assert choose_path(circuit) == expected == CircuitKernel(circuit).path_name
        assert VQC(n_qubits=n, n_layers=2, n_outputs=1).kernel.path_name == expected
    assert VQC(n_qubits=8, n_layers=2, path="fused").kernel.path_name == "fused"
    with pytest.raises(ValueError, match="path must be one of"):
        CircuitKernel(build_circuit(2, 1, 1), "dense")


@pytest.mark.parametrize("path", PATHS)
def test_several_parameter_sets_equal_single_sets(path):
    for circuit in (_beyond_paper_circuit(3), _beyond_paper_circuit(4), build_circuit(4, 5, 2), build_circuit(7, 2, 2)):
        kernel = CircuitKernel(circuit, path)
        sets = th.rand(5, circuit.n_weights, dtype=th.float64) * 6
        x = th.rand(4, circuit.n_features, dtype=th.float64)
        batched = kernel.expectations(x, sets)
        for p in range(5):
            th.testing.assert_close(batched[p], kernel.expectations(x, sets[p]), rtol=0, atol=1e-12)
        many = th.rand(2, 3, circuit.n_weights, dtype=th.float64)  # two leading dimensions
        assert kernel.expectations(x, many).shape == (2, 3, 4, len(circuit.observables))


@pytest.mark.parametrize("path", PATHS)
def test_a_training_steps_two_evaluations_equal_separate_calls(path):
    """``expectations_with_next``: the sets on ``s`` with their gradients, and those sets plus the extra ones on
    ``s'`` without gradient, equal to separate calls (the statevector path shares the first sets' weight side)."""
    circuit = build_circuit(8, 3, 4, "cyclic") if path == "statevector" else build_circuit(4, 3, 2, "cyclic")
    kernel = CircuitKernel(circuit, path)
    gen = th.Generator().manual_seed(5)
    sets = (th.rand(2, circuit.n_weights, dtype=th.float64, generator=gen) * 6).requires_grad_()
    extra = th.rand(1, circuit.n_weights, dtype=th.float64, generator=gen) * 6
    x, x_next = (th.rand(n, circuit.n_features, dtype=th.float64, generator=gen) for n in (5, 3))
    upstream = th.rand(2, 5, len(circuit.observables), dtype=th.float64, generator=gen)
    values, next_values = kernel.expectations_with_next(x, sets, x_next, extra)
    (grad,) = th.autograd.grad((values * upstream).sum(), sets)
    separate = kernel.expectations(x, sets)
    (expected_grad,) = th.autograd.grad((separate * upstream).sum(), sets)
    th.testing.assert_close(values, separate, rtol=0, atol=1e-12)
    th.testing.assert_close(grad, expected_grad, rtol=0, atol=1e-12)
    th.testing.assert_close(next_values, kernel.expectations(x_next, th.cat([sets, extra])).detach(), rtol=0, atol=1e-12)
    assert next_values.shape == (3, 3, len(circuit.observables)) and not next_values.requires_grad


@pytest.mark.parametrize(
    "circuit", [build_circuit(8, 3, 4, "cyclic"), build_circuit(9, 2, 3, "cyclic", "ring"), build_circuit(1, 1, 1, "cyclic")]
)
def test_no_gradient_results_are_not_changed_by_later_calls(circuit):
    """The statevector path reuses the memory of a no-gradient call's factors, and its states alternate between two
    buffers of the call: a state, probabilities or values it returned stay as they were after later calls on other
    inputs and weights, and equal those of a call with gradient (three qubit groups included, and one stage and one
    group, where the first stage's state is a view of its factors)."""
    kernel = CircuitKernel(circuit, "statevector")
    gen = th.Generator().manual_seed(3)
    w, x = th.rand(circuit.n_weights, dtype=th.float64, generator=gen) * 6, th.rand(4, circuit.n_features, dtype=th.float64)
    psi, probs = kernel.statevector(x, w), kernel.probabilities(x, w)
    with th.no_grad():
        values = kernel.expectations(x, w)
    kept = [t.clone() for t in (psi, probs, values)]
    for _ in range(2):
        kernel.statevector(th.rand(4, circuit.n_features, dtype=th.float64), th.rand(circuit.n_weights, dtype=th.float64))
        kernel.probabilities(th.rand(4, circuit.n_features, dtype=th.float64), th.rand(circuit.n_weights, dtype=th.float64))
    for now, before in zip((psi, probs, values), kept, strict=True):
        assert th.equal(now, before)
    th.testing.assert_close(values, kernel.expectations(x, w.clone().requires_grad_()).detach(), rtol=0, atol=1e-12)


@pytest.mark.parametrize("path, n_qubits", [("statevector", 9), ("fused", 4)])
def test_the_backward_leaves_what_the_graph_keeps_as_it_was(path, n_qubits):
    """Neither path's backward writes into or drops what the forward kept (the statevector path writes its gradients
    into buffers of its own): a second backward through a retained graph (with 9 qubits three qubit groups, one
    between the others) adds exactly the first one's gradients again, as torch.autograd.functional.jacobian needs."""
    circuit = build_circuit(n_qubits, 2, 3, "cyclic", "ring")
    kernel = CircuitKernel(circuit, path)
    gen = th.Generator().manual_seed(4)
    w = (th.rand(circuit.n_weights, dtype=th.float64, generator=gen) * 6).requires_grad_()
    x = th.rand(5, circuit.n_features, dtype=th.float64, generator=gen).requires_grad_()
    upstream = th.rand(5, len(circuit.observables), dtype=th.float64, generator=gen)
    loss = (kernel.expectations(x, w) * upstream).sum()
    loss.backward(retain_graph=True)
    first = (w.grad.clone(), x.grad.clone())
    loss.backward()
    assert th.equal(w.grad, 2 * first[0]) and th.equal(x.grad, 2 * first[1])
    with pytest.raises(RuntimeError, match="backward through the graph a second time"):
        loss.backward()  # not retained: freed as torch frees its own
    _check_against_reference(circuit, path, seed=4, batch=3)


@pytest.mark.parametrize("path", PATHS)
@pytest.mark.filterwarnings("ignore:`torch.jit.script` is deprecated:DeprecationWarning")  # inside torch.func.hessian
def test_higher_derivatives_are_refused_and_torch_func_gives_them(path):
    """The hand-written backward gives first derivatives; asked for a graph of them (create_graph=True) it says so,
    instead of a result without the second-order terms. torch.func's Hessian equals central differences of the
    first derivatives, also from a kernel first called under nested transforms."""
    circuit = build_circuit(4, 2, 2, "cyclic", "chain")
    kernel = CircuitKernel(circuit, path)
    gen = th.Generator().manual_seed(1)
    w = th.rand(circuit.n_weights, dtype=th.float64, generator=gen) * 6
    x = th.rand(2, circuit.n_features, dtype=th.float64, generator=gen)
    wt = w.clone().requires_grad_()
    with pytest.raises(RuntimeError, match=r"first derivatives only \(create_graph=True asks for more\); .*torch\.func"):
        th.autograd.grad(kernel.expectations(x, wt).sum(), wt, create_graph=True)

    def first(weights):
        weights = weights.clone().requires_grad_()
        return th.autograd.grad(kernel.expectations(x, weights).sum(), weights)[0]

    hessian = th.func.hessian(lambda weights: kernel.expectations(x, weights).sum())(w)
    h = 1e-5
    eye = th.eye(circuit.n_weights, dtype=th.float64)
    finite = th.stack([(first(w + h * e) - first(w - h * e)) / (2 * h) for e in eye])
    th.testing.assert_close(hessian, finite, rtol=0, atol=1e-7)
    th.testing.assert_close(hessian, hessian.T, rtol=0, atol=1e-12)
    # a kernel first used under nested transforms makes its constants as plain tensors: later transforms, and plain
    # calls, still work (constants cached at a transform's level failed every later nested call)
    fresh = CircuitKernel(circuit, path)
    total = lambda weights: fresh.expectations(x, weights).sum()  # noqa: E731
    for again in (th.func.jacrev(th.func.jacrev(total)), th.func.hessian(total), th.func.jacrev(th.func.jacrev(total))):
        th.testing.assert_close(again(w), hessian, rtol=0, atol=1e-12)
    th.testing.assert_close(fresh.expectations(x, w), kernel.expectations(x, w), rtol=0, atol=0)


@pytest.mark.parametrize("path", PATHS)
def test_single_set_weights_keep_their_shape(path):
    """One parameter set in any shape (a VQC's ``(L, n, 2)``): the same values and gradient as the flat weights, the
    gradient in the given shape; a wrong size is refused."""
    kernel = CircuitKernel(build_circuit(4, 3, 2, "cyclic"), path)
    w = th.rand(3, 4, 2, dtype=th.float64, requires_grad=True)
    flat = w.detach().reshape(-1).clone().requires_grad_()
    x = th.rand(6, 4, dtype=th.float64)
    upstream = th.rand(6, 2, dtype=th.float64)
    out = kernel.expectations(x, w, single_set=True)
    (out * upstream).sum().backward()
    (kernel.expectations(x, flat) * upstream).sum().backward()
    assert out.shape == (6, 2) and w.grad.shape == (3, 4, 2)
    th.testing.assert_close(w.grad.reshape(-1), flat.grad, rtol=0, atol=1e-13)
    with pytest.raises(ValueError, match="one parameter set of 24 weights"):
        kernel.expectations(x, th.rand(2, 24, dtype=th.float64), single_set=True)
    with pytest.raises(ValueError, match="input angles of shape"):
        kernel.expectations(th.rand(2, 3), th.rand(24))


@pytest.mark.parametrize("path", PATHS)
def test_idle_weights_get_exactly_zero_gradient(path):
    circuit = build_circuit(4, 5, 2, "cyclic")
    idle = circuit.idle_weights()
    assert idle == (33, 35, 37, 39)  # the last layer's Rz angles: weights[4, k, 1]
    rng = np.random.default_rng(3)
    w, a = rng.uniform(0, 2 * np.pi, 40), rng.normal(size=(5, 4))
    jac = np.stack([ref.jacobians(circuit, w, a[b])[0] for b in range(5)])  # (B, n_obs, n_weights), dense reference
    assert np.abs(jac[..., list(idle)]).max() < 1e-12 and np.abs(np.delete(jac, idle, axis=-1)).max(axis=(0, 1)).min() > 0
    wt = th.tensor(w, dtype=th.float32, requires_grad=True)
    CircuitKernel(circuit, path).expectations(th.tensor(a, dtype=th.float32), wt).sum().backward()
    assert (wt.grad[list(idle)] == 0).all() and (np.delete(wt.grad.numpy(), idle) != 0).all()
    gates = (
        Gate("rz", (0,), weight=0),
        Gate("h", (0,)),
        Gate("rz", (1,), weight=1),
        Gate("rx", (1,), weight=1),
        Gate("rz", (0,), weight=2),
        Gate("cz", (0, 1)),
    )  # not idle: an rz followed on its qubit by a non-diagonal gate, or a weight a live gate reads as well
    assert Circuit(n_qubits=2, gates=gates, observables=((0, 1),), n_weights=3, n_features=0).idle_weights() == (2,)


@pytest.mark.parametrize("path", PATHS)
def test_dtypes_follow_the_inputs(path):
    vqc = VQC(path=path)
    x = th.randn(6, 4)
    assert vqc(x).dtype == th.float32
    assert vqc.kernel.statevector(x, vqc.weights.reshape(-1).detach()).dtype == th.complex64
    double = VQC(path=path).double()
    assert double(x.double()).dtype == th.float64


@pytest.mark.parametrize("n_qubits", [4, 8])
def test_cached_weight_preparation_follows_every_weight_change(n_qubits):
    th.manual_seed(0)
    vqc = VQC(n_qubits=n_qubits, n_layers=3).double()
    x = th.rand(6, n_qubits, dtype=th.float64)

    def uncached():
        return vqc.kernel.expectations(x, vqc.weights.detach().reshape(-1)) * vqc.output_weights.detach()

    with th.no_grad():
        first = vqc(x)
        th.testing.assert_close(first, uncached())
        vqc.weights.data.add_(0.3)  # through .data: no version bump, still seen
        th.testing.assert_close(vqc(x), uncached())
        assert not th.allclose(vqc(x), first)
    other = VQC(n_qubits=n_qubits, n_layers=3).double()
    vqc.load_state_dict(other.state_dict())
    with th.no_grad():
        th.testing.assert_close(vqc(x), other(x))


@pytest.mark.parametrize("path", PATHS)
def test_torch_func_transforms_agree_with_autograd(path):
    """Under ``torch.func`` (per-sample Jacobians, as the effective dimension uses) the kernel composes from plain ops;
    its Jacobians equal the ones autograd gives through the kernel's own backward."""
    circuit = build_circuit(7, 2, 3, "cyclic", "ring")
    kernel = CircuitKernel(circuit, path)
    w = th.rand(circuit.n_weights, dtype=th.float64) * 6
    x = th.rand(3, circuit.n_features, dtype=th.float64)
    jac = th.func.vmap(th.func.jacrev(lambda xi, wi: kernel.expectations(xi[None], wi)[0], argnums=1), (0, None))(x, w)
    for b in range(3):
        rows = []
        for o in range(3):
            wt = w.clone().requires_grad_()
            kernel.expectations(x[b : b + 1], wt)[0, o].backward()
            rows.append(wt.grad)
        th.testing.assert_close(jac[b], th.stack(rows), rtol=0, atol=1e-10)
