"""The VQC module and its estimators: parameter counts, parameter-shift and SPSA against their definitions, shots."""

import math

import pytest
import torch as th

from sb3_bcqq.quantum import VQC, CircuitKernel, build_circuit, parameter_shift_jacobian, spsa_gradient
from sb3_bcqq.quantum.circuit import Circuit, Gate
from sb3_bcqq.quantum.estimators import SPSAPerturbation, sample_expectations
from sb3_bcqq.quantum.noise import NoiseModel


def test_the_paper_configuration_has_42_parameters_and_the_paper_readout():
    vqc = VQC()
    assert sum(p.numel() for p in vqc.parameters()) == 42
    assert vqc.weights.shape == (5, 4, 2) and vqc.output_weights.shape == (2,)
    assert sum(p.numel() for p in VQC(output_scaling="shared").parameters()) == 41
    assert vqc.circuit.observables == ((0, 1), (2, 3))
    th.manual_seed(0)
    fresh = VQC()
    assert (fresh.weights >= 0).all() and (fresh.weights < math.pi).all() and th.equal(fresh.output_weights, th.ones(2))
    with pytest.raises(ValueError, match="encoding"):
        VQC(encoding="diagonal")
    with pytest.raises(ValueError, match="gradient_method"):
        VQC(gradient_method="adjoint")


def test_estimator_settings_are_refused_when_they_cannot_mean_what_they_say():
    vqc, noise = VQC(gradient_method="spsa"), NoiseModel(depolarizing_1q=0.01)
    cases = [
        (dict(shots=2.5), ValueError, r"shots must be None \(exact\) or a positive integer, got 2.5"),
        (dict(shots=True), ValueError, "positive integer, got True"),
        (dict(noise=0.01), TypeError, r"noise must be a NoiseModel, e.g. NoiseModel\(depolarizing_1q=0.01"),
        (
            dict(noise=noise, zne_scales=(0, 1)),
            ValueError,
            r"each given once and >= 1 \(1: the noise as it is\), got \[0, 1\]",
        ),
        (
            dict(noise=noise, zne_scales=(1, 1)),
            ValueError,
            r"two or more noise amplifications, each given once .* got \[1, 1\]",
        ),
        (dict(noise=noise, zne_scales=(1, 1, 3)), ValueError, r"each given once .* got \[1, 1, 3\]"),
        (dict(zne_scales=(1, 3)), ValueError, "give a noise= model as well"),
    ]
    for settings, error, message in cases:
        with pytest.raises(error, match=message):
            vqc.set_estimator(**settings)
    vqc.set_estimator(shots=th.tensor(64).item(), noise=noise, zne_scales=(3, 1))
    assert vqc.shots == 64 and vqc.zne_scales == (3.0, 1.0)
    for epsilon in (0, "0.1", True):  # text and bools are no numbers
        with pytest.raises(
            ValueError, match=f"spsa_epsilon must be a number > 0 \\(the perturbation size\\), got {epsilon!r}"
        ):
            VQC(gradient_method="spsa", spsa_epsilon=epsilon)
    with pytest.raises(ValueError, match="spsa_directions must be a positive integer, got 0"):
        VQC(gradient_method="spsa", spsa_directions=0)


@pytest.mark.parametrize("n_qubits", [3, 7])
def test_backprop_equals_parameter_shift_equals_finite_differences(n_qubits):
    th.manual_seed(0)
    vqc = VQC(n_qubits=n_qubits, n_layers=3, n_outputs=2).double()
    x = th.randn(5, n_qubits, dtype=th.float64)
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
    with pytest.raises(RuntimeError, match="The parameter-shift estimate of the circuit's gradient is a first derivative"):
        th.autograd.grad(vqc(th.randn(2, 4)).sum(), vqc.weights, create_graph=True)


def test_the_spsa_perturbation_is_the_one_formula():
    w = th.tensor([0.3, -1.2, 2.0], dtype=th.float64)
    d = th.tensor([[1.0, -1.0, 1.0], [-1.0, -1.0, 1.0]], dtype=th.float64)
    perturbation = SPSAPerturbation(d, 0.1)
    points = perturbation.points(w)
    th.testing.assert_close(points, th.stack([w + 0.1 * d[0], w + 0.1 * d[1], w - 0.1 * d[0], w - 0.1 * d[1]]))
    values = th.tensor([1.0, 2.0, 0.5, 3.0], dtype=th.float64)
    expected = ((1.0 - 0.5) / 0.2 * d[0] + (2.0 - 3.0) / 0.2 * d[1]) / 2
    th.testing.assert_close(perturbation.gradient(values), expected)
    with pytest.raises(ValueError, match="epsilon must be > 0"):
        SPSAPerturbation(d, 0.0)
    with pytest.raises(ValueError, match="at least one direction"):
        SPSAPerturbation.draw(w, 0.1, 0)


def test_joint_forward_equals_separate_calls_and_refuses_other_circuits():
    from sb3_bcqq.quantum.vqc import joint_forward

    th.manual_seed(0)
    a, b = VQC(n_qubits=4, n_layers=2), VQC(n_qubits=4, n_layers=2)  # equal circuits, distinct objects
    x = th.randn(6, 4)
    for _ in range(2):  # the second call finds the circuits known to be equal
        joint = joint_forward([a, b], x)
        assert th.allclose(joint[0], a(x), atol=1e-6) and th.allclose(joint[1], b(x), atol=1e-6)
    other = VQC(n_qubits=4, n_layers=3)
    with pytest.raises(ValueError, match="one circuit"):
        joint_forward([a, other], x)
    a.circuit = other.circuit  # a circuit swapped in later is compared again
    with pytest.raises(ValueError, match="one circuit"):
        joint_forward([a, b], x)


def test_joint_estimate_equals_each_estimate_with_output_weight_gradients_only():
    from sb3_bcqq.quantum.vqc import joint_estimate

    th.manual_seed(0)
    a, b = VQC(n_qubits=4, n_layers=2, gradient_method="spsa"), VQC(n_qubits=4, n_layers=2, gradient_method="spsa")
    x = th.randn(6, 4)
    joint = joint_estimate([a, b], x)
    for vqc, values in zip((a, b), joint, strict=True):
        expected = vqc.estimate(x, vqc.weights.detach().reshape(-1)) * vqc.output_weights
        th.testing.assert_close(values, expected, rtol=0, atol=1e-6)
    joint[0].sum().backward()
    assert a.weights.grad is None and a.output_weights.grad is not None and b.output_weights.grad is None
    b.set_estimator(shots=10)
    with pytest.raises(ValueError, match="exact estimates"):
        joint_estimate([a, b], x)
    with pytest.raises(ValueError, match="one circuit"):
        joint_estimate([a, VQC(n_qubits=4, n_layers=3)], x)


def test_saving_a_model_whose_estimates_were_set_says_they_are_not_kept(tmp_path):
    import warnings

    from sb3_bcqq import BCQQ, noisy_expert_transitions, set_estimates

    buffer = noisy_expert_transitions(20, epsilon=0.1, seed=0)
    model = BCQQ("VQCPolicy", None, replay_buffer=buffer, seed=0, policy_kwargs=dict(vqc_kwargs=dict(n_layers=2)))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # estimates as built: nothing to say
        model.save(tmp_path / "exact.zip")
    set_estimates(model, shots=64, noise=NoiseModel(depolarizing_1q=0.01), zne_scales=(1, 3))
    message = r"The VQCs estimate with shots=64, noise=NoiseModel\(.*zne_scales=\(1.0, 3.0\) \(set_estimates\), which"
    with pytest.warns(UserWarning, match=message):
        model.save(tmp_path / "noisy.zip")
    loaded = BCQQ.load(tmp_path / "noisy.zip").policy.q_net.vqc
    assert (loaded.shots, loaded.noise, loaded.zne_scales) == (None, None, None)  # what the warning said
    built = dict(n_layers=2, shots=64, gradient_method="spsa")  # shots as built are kept; set back to exact, not
    model = BCQQ("VQCPolicy", None, replay_buffer=buffer, seed=0, policy_kwargs=dict(vqc_kwargs=built))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        model.save(tmp_path / "shots.zip")
    assert BCQQ.load(tmp_path / "shots.zip").policy.generator.vqc.shots == 64
    set_estimates(model)
    with pytest.warns(UserWarning, match=r"The VQCs estimate with shots=None \(set_estimates\)"):
        model.save(tmp_path / "shots.zip")
