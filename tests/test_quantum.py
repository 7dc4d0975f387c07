import math

import numpy as np
import pytest
import reference as ref
import torch as th

from sb3_bcqq.quantum import VQC, CircuitKernel, build_circuit, make_scaling, parameter_shift_jacobian, spsa_gradient
from sb3_bcqq.quantum.circuit import Circuit, Gate, default_observables, parse_observables
from sb3_bcqq.quantum.estimators import sample_expectations

SIZES = [(4, 5, 2), (3, 2, 3), (2, 3, 1), (6, 2, 3), (1, 2, 1)]


def _check_against_reference(circuit, seed=0, batch=4, sets=None):
    """Values and gradients (weights and input angles) against the dense reference; ``sets=P`` evaluates ``P``
    parameter sets in one kernel call (weights ``(P, n_weights)``)."""
    kernel = CircuitKernel(circuit)
    rng = np.random.default_rng(seed)
    w = rng.uniform(0, 2 * np.pi, (sets or 1, circuit.n_weights))
    a = rng.normal(size=(batch, circuit.n_features)) * 2
    wt, at = th.tensor(w if sets else w[0], requires_grad=True), th.tensor(a, requires_grad=True)
    out = kernel.expectations(at, wt)
    expected = np.stack([ref.batch_expectations(circuit, wp, a) for wp in w])
    np.testing.assert_allclose(out.detach().numpy(), expected if sets else expected[0], atol=1e-6)
    upstream = rng.normal(size=expected.shape)
    (out * th.tensor(upstream if sets else upstream[0])).sum().backward()
    jac = [[ref.jacobians(circuit, wp, a[b]) for b in range(batch)] for wp in w]
    grad_w = np.stack([sum(upstream[p, b] @ jac[p][b][0] for b in range(batch)) for p in range(len(w))])
    grad_a = sum(np.stack([upstream[p, b] @ jac[p][b][1] for b in range(batch)]) for p in range(len(w)))
    np.testing.assert_allclose(wt.grad.numpy(), grad_w if sets else grad_w[0], atol=1e-6)
    np.testing.assert_allclose(at.grad.numpy(), grad_a, atol=1e-6)


@pytest.mark.parametrize("encoding", ["cyclic", "standard", "none"])
@pytest.mark.parametrize("size", SIZES)
def test_values_and_gradients_match_dense_reference(encoding, size):
    n, layers, outputs = size
    _check_against_reference(build_circuit(n, layers, outputs, encoding))
    _check_against_reference(build_circuit(n, layers, outputs, encoding), seed=2, sets=3)
    if n > 2:
        _check_against_reference(build_circuit(n, layers, outputs, encoding, entanglement="ring"), seed=1)


def test_general_gate_lists_match_reference():
    # uneven per-qubit sequences (identity padding), several fixed gates, encodings not on every qubit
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
        Gate("rz", (1,), weight=3),  # a weight shared by two gates
        Gate("cz", (2, 0)),
        Gate("rx", (1,), feature=2),
        Gate("ry", (1,), weight=4),
        Gate("x", (0,)),
        Gate("z", (2,)),
    )
    circuit = Circuit(n_qubits=3, gates=gates, observables=((0,), (1, 2), (0, 1, 2)), n_weights=5, n_features=3)
    _check_against_reference(circuit)
    _check_against_reference(circuit, seed=1, sets=2)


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


@pytest.mark.parametrize("n", [3, 4])  # qubits one by one, and in pairs (64 features per pair)
def test_layered_fast_path_matches_reference_beyond_the_paper_circuit(n):
    """The layered form (one run of rotations per block) has its own build and backward: check it where it departs
    from the paper's circuit (:func:`_beyond_paper_circuit`), with an odd and an even number of qubits."""
    circuit = _beyond_paper_circuit(n)
    assert CircuitKernel(circuit)._layered and CircuitKernel(build_circuit(4, 5, 2, "cyclic"))._layered
    _check_against_reference(circuit)
    _check_against_reference(circuit, seed=1, sets=2)


def test_layered_multi_set_build_matches_single_sets():
    """Several parameter sets without gradient (parameter-shift, SPSA) are built as Kronecker products of the groups'
    factors, one set from the spread-out entries: the same values."""
    no_encoding = Circuit(  # one block, no Hadamard folded in
        n_qubits=2,
        gates=(
            Gate("ry", (0,), weight=0),
            Gate("rx", (0,), weight=1),
            Gate("rz", (1,), weight=2),
            Gate("rx", (1,), weight=3),
            Gate("cz", (0, 1)),
        ),
        observables=((0,), (0, 1)),
        n_weights=4,
        n_features=0,
    )
    for c in (_beyond_paper_circuit(3), _beyond_paper_circuit(4), build_circuit(4, 5, 2, "cyclic"), no_encoding):
        kernel = CircuitKernel(c)
        assert kernel._layered
        sets = th.rand(5, c.n_weights, dtype=th.float64) * 6
        x = th.rand(4, c.n_features, dtype=th.float64)
        batched = kernel.expectations(x, sets)
        for p in range(5):
            th.testing.assert_close(batched[p], kernel.expectations(x, sets[p]), rtol=0, atol=1e-12)
    # a fixed gate between rotations leaves the layered form: the general path (tested above) runs
    split = (Gate("ry", (0,), weight=0), Gate("x", (0,)), Gate("ry", (0,), weight=0))
    assert not CircuitKernel(Circuit(n_qubits=1, gates=split, observables=((0,),), n_weights=1, n_features=0))._layered


def test_single_set_weights_keep_their_shape():
    """``expectations(..., single_set=True)`` takes one parameter set in any shape (a VQC's ``(L, n, 2)``): the same
    values and gradient as the flat weights, the gradient in the given shape; a wrong size is refused."""
    kernel = CircuitKernel(build_circuit(4, 3, 2, "cyclic"))
    w = th.rand(3, 4, 2, dtype=th.float64, requires_grad=True)
    flat = w.detach().reshape(-1).clone().requires_grad_()
    x = th.rand(6, 4, dtype=th.float64)
    upstream = th.rand(6, 2, dtype=th.float64)
    out = kernel.expectations(x, w, single_set=True)
    (out * upstream).sum().backward()
    (kernel.expectations(x, flat) * upstream).sum().backward()
    assert out.shape == (6, 2) and w.grad.shape == (3, 4, 2)
    th.testing.assert_close(w.grad.reshape(-1), flat.grad, rtol=0, atol=1e-14)
    with pytest.raises(ValueError, match="one parameter set of 24 weights"):
        kernel.expectations(x, th.rand(2, 24, dtype=th.float64), single_set=True)


def test_idle_weights_get_exactly_zero_gradient():
    circuit = build_circuit(4, 5, 2, "cyclic")
    idle = circuit.idle_weights()
    assert idle == (33, 35, 37, 39)  # the last layer's Rz angles: weights[4, k, 1]
    rng = np.random.default_rng(3)
    w, a = rng.uniform(0, 2 * np.pi, 40), rng.normal(size=(5, 4))
    jac = np.stack([ref.jacobians(circuit, w, a[b])[0] for b in range(5)])  # (B, n_obs, n_weights), dense reference
    assert np.abs(jac[..., list(idle)]).max() < 1e-12 and np.abs(np.delete(jac, idle, axis=-1)).max(axis=(0, 1)).min() > 0
    wt = th.tensor(w, dtype=th.float32, requires_grad=True)
    CircuitKernel(circuit).expectations(th.tensor(a, dtype=th.float32), wt).sum().backward()
    assert (wt.grad[list(idle)] == 0).all() and (np.delete(wt.grad.numpy(), idle) != 0).all()
    # not idle: an rz followed on its qubit by a non-diagonal gate, or a weight that a live gate reads as well
    gates = (
        Gate("rz", (0,), weight=0),
        Gate("h", (0,)),
        Gate("rz", (1,), weight=1),
        Gate("rx", (1,), weight=1),
        Gate("rz", (0,), weight=2),
        Gate("cz", (0, 1)),
    )
    assert Circuit(n_qubits=2, gates=gates, observables=((0, 1),), n_weights=3, n_features=0).idle_weights() == (2,)


def test_paper_configuration_has_42_parameters_and_the_paper_readout():
    vqc = VQC()
    assert sum(p.numel() for p in vqc.parameters()) == 42
    assert vqc.weights.shape == (5, 4, 2) and vqc.output_weights.shape == (2,)
    assert sum(p.numel() for p in VQC(output_scaling="shared").parameters()) == 41
    assert vqc.circuit.observables == ((0, 1), (2, 3))
    assert default_observables(6, 3) == ((0, 1), (2, 3), (4, 5))
    assert default_observables(4, 3) == ((0, 1), (2,), (3,))
    assert parse_observables(["ZZII", "IIZZ"], 4) == ((0, 1), (2, 3))
    with pytest.raises(ValueError, match="n_outputs <= n_qubits"):
        default_observables(2, 3)
    with pytest.raises(ValueError, match="characters"):
        parse_observables(["ZXII"], 4)


def test_cyclic_feature_to_qubit_map():
    maps = build_circuit(4, 5, 2, "cyclic").feature_map()
    assert maps == [{k: (k - layer) % 4 for k in range(4)} for layer in range(5)]
    assert maps[1] == {0: 3, 1: 0, 2: 1, 3: 2}
    assert build_circuit(4, 5, 2, "standard").feature_map() == [{k: k for k in range(4)}] * 5
    assert build_circuit(4, 5, 2, "none").feature_map() == [{k: k for k in range(4)}]
    gates = build_circuit(4, 2, 2, "cyclic").gates
    assert [g.name for g in gates[:12]] == ["rx"] * 4 + ["ry"] * 4 + ["rz"] * 4
    assert [g.wires for g in gates[12:15]] == [(0, 1), (1, 2), (2, 3)]
    assert gates[4].weight == 0 and gates[8].weight == 1 and gates[5].weight == 2  # weights[l, k, j] -> (l*n+k)*2+j


def test_backprop_equals_parameter_shift_equals_finite_differences():
    th.manual_seed(0)
    vqc = VQC(n_qubits=3, n_layers=3, n_outputs=2).double()
    x = th.randn(5, 3, dtype=th.float64)
    grads = {}
    for method in ("backprop", "parameter-shift"):
        vqc.gradient_method = method
        vqc.zero_grad()
        vqc(x).square().sum().backward()
        grads[method] = vqc.weights.grad.clone()
    w0 = vqc.weights.detach().reshape(-1).clone()
    fd = th.zeros_like(w0)
    h = 1e-5
    for i in range(w0.numel()):
        wp, wm = w0.clone(), w0.clone()
        wp[i] += h
        wm[i] -= h
        f = lambda w: ((vqc.kernel.expectations(x, w) * vqc.output_weights.detach()) ** 2).sum()  # noqa: E731
        fd[i] = (f(wp) - f(wm)) / (2 * h)
    th.testing.assert_close(grads["backprop"].reshape(-1), grads["parameter-shift"].reshape(-1), atol=1e-10, rtol=0)
    th.testing.assert_close(grads["backprop"].reshape(-1), fd, atol=1e-6, rtol=0)


def test_parameter_shift_jacobian_definition_on_one_qubit():
    # <Z> after Ry(t)|0> = cos t, derivative -sin t
    circuit = Circuit(n_qubits=1, gates=(Gate("ry", (0,), weight=0),), observables=((0,),), n_weights=1, n_features=1)
    kernel = CircuitKernel(circuit)
    x = th.zeros(1, 1, dtype=th.float64)
    w = th.tensor([0.7], dtype=th.float64)
    jac = parameter_shift_jacobian(lambda ws: kernel.expectations(x, ws), w)
    assert jac.shape == (1, 1, 1)
    assert jac.item() == pytest.approx(-math.sin(0.7), abs=1e-12)


def test_spsa_mean_points_along_true_gradient():
    th.manual_seed(0)
    kernel = CircuitKernel(build_circuit())
    x = th.randn(8, 4, dtype=th.float64)
    w = (th.rand(40, dtype=th.float64) * math.pi).requires_grad_()
    loss = lambda ws: kernel.expectations(x, ws).square().sum(dim=(-1, -2))  # noqa: E731
    true = th.autograd.grad(loss(w), w)[0]
    gen = th.Generator().manual_seed(1)
    estimate = spsa_gradient(loss, w.detach(), epsilon=0.01, n_directions=2000, generator=gen)
    cosine = th.nn.functional.cosine_similarity(estimate, true, dim=0)
    assert cosine > 0.9
    few = spsa_gradient(loss, w.detach(), epsilon=0.01, n_directions=4, generator=gen)
    assert th.nn.functional.cosine_similarity(few, true, dim=0) < cosine
    # explicit directions: the definition
    d = th.ones(1, 40, dtype=th.float64)
    manual = (loss((w + 0.1 * d).detach()) - loss((w - 0.1 * d).detach())) / 0.2 * d[0]
    th.testing.assert_close(spsa_gradient(loss, w.detach(), epsilon=0.1, directions=d), manual)


def test_spsa_backward_uses_fresh_directions_and_is_seeded():
    x = th.randn(4, 4)
    grads = []
    for seed in (0, 0):
        th.manual_seed(3)
        vqc = VQC(gradient_method="spsa", spsa_directions=2, generator=th.Generator().manual_seed(seed))
        run = []
        for _ in range(2):
            vqc.zero_grad()
            vqc(x).sum().backward()
            run.append(vqc.weights.grad.clone())
        grads.append(run)
    assert not th.equal(grads[0][0], grads[0][1])  # fresh directions at every step
    assert th.equal(grads[0][0], grads[1][0]) and th.equal(grads[0][1], grads[1][1])  # one seed repeats them


def test_shot_estimates_are_unbiased_with_variance_one_over_n():
    th.manual_seed(0)
    kernel = CircuitKernel(build_circuit())
    x = th.randn(3, 4, dtype=th.float64)
    w = th.rand(40, dtype=th.float64) * math.pi
    exact = kernel.expectations(x, w)
    probs = kernel.probabilities(x, w)
    gen = th.Generator().manual_seed(0)
    variances = {}
    for shots in (64, 1024):
        draws = th.stack([sample_expectations(probs, kernel.signs(w), shots, gen) for _ in range(400)])
        sigma = th.sqrt((1 - exact**2) / shots)
        assert ((draws.mean(0) - exact).abs() <= 4 * sigma / math.sqrt(400) + 1e-12).all()
        assert ((draws - exact).abs() <= 4 * sigma + 1e-12).float().mean() > 0.99
        variances[shots] = draws.var(0)
        th.testing.assert_close(variances[shots], (1 - exact**2) / shots, rtol=0.3, atol=1e-4)
    ratio = (variances[64] / variances[1024]).mean()
    assert 12 < ratio < 20  # 1024 / 64 = 16


def test_shots_with_backprop_raises_and_parameter_shift_trains():
    vqc = VQC(shots=100)
    with pytest.raises(ValueError, match="parameter-shift"):
        vqc(th.randn(2, 4)).sum().backward()
    vqc.gradient_method = "parameter-shift"
    vqc(th.randn(2, 4)).sum().backward()
    assert vqc.weights.grad.abs().sum() > 0


def test_dtypes_batched_weights_and_defaults():
    th.manual_seed(0)
    vqc = VQC()
    assert (vqc.weights >= 0).all() and (vqc.weights < math.pi).all()
    assert th.equal(vqc.output_weights, th.ones(2))
    x = th.randn(6, 4)
    assert vqc(x).dtype == th.float32
    psi, _ = vqc.kernel.statevector(x, vqc.weights.reshape(-1).detach())
    assert psi.dtype == th.complex64
    double = VQC().double()
    assert double(x.double()).dtype == th.float64
    stack = th.rand(20, 40)  # 100 block unitaries in one call: built in the matrix layout (one set: by a gather)
    batched = vqc.kernel.expectations(x, stack)
    for p in range(20):
        th.testing.assert_close(batched[p], vqc.kernel.expectations(x, stack[p]))
    with pytest.raises(ValueError, match="encoding"):
        VQC(encoding="diagonal")
    with pytest.raises(ValueError, match="input angles of shape"):
        vqc(th.randn(2, 3))


def test_scalings_clip_instead_of_wrapping():
    cart = make_scaling("cartpole", 4)
    obs = th.tensor([[0.0, 0.0, 0.0, 0.0], [4.8, 1.0, 0.4189, -1.0], [100.0, 0.0, -5.0, 0.0]])
    angles = cart(obs)
    th.testing.assert_close(angles[0], th.tensor([math.pi, 0.0, math.pi, 0.0]))
    th.testing.assert_close(angles[1], th.tensor([2 * math.pi, math.atan(1.0), 2 * math.pi, -math.atan(1.0)]))
    th.testing.assert_close(angles[2, [0, 2]], th.tensor([2 * math.pi, 0.0]))
    minmax = make_scaling("minmax", 2)
    with pytest.raises(RuntimeError, match="fitted"):
        minmax(th.zeros(1, 2))
    minmax.fit(np.array([[0.0, -1.0], [2.0, 1.0]]))
    th.testing.assert_close(minmax(th.tensor([[1.0, 0.0], [5.0, -9.0]])), th.tensor([[0.0, 0.0], [math.pi, -math.pi]]))
    with pytest.raises(ValueError, match="Unknown angle scaling"):
        make_scaling("tanh", 4)


def test_cached_unitaries_follow_every_weight_change():
    th.manual_seed(0)
    vqc = VQC().double()
    x = th.rand(6, 4, dtype=th.float64)

    def uncached():
        return vqc.kernel.expectations(x, vqc.weights.detach().reshape(-1)) * vqc.output_weights.detach()

    with th.no_grad():
        first = vqc(x)
        th.testing.assert_close(first, uncached())
        vqc.weights.data.add_(0.3)  # through .data: no version bump, still seen
        th.testing.assert_close(vqc(x), uncached())
        assert not th.allclose(vqc(x), first)
    other = VQC().double()
    vqc.load_state_dict(other.state_dict())
    with th.no_grad():
        th.testing.assert_close(vqc(x), other(x))
