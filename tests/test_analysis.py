"""Fisher information and effective dimension against hand-derived and finite-difference values."""

import math

import numpy as np
import pytest
import reference
import torch as th
from torch import nn

from sb3_bcqq import BCQQ
from sb3_bcqq.analysis import (
    effective_dimension,
    fisher_information,
    fisher_spectrum,
    output_probabilities,
    parameter_names,
    sample_parameters,
)
from sb3_bcqq.bcqq.networks import MlpNetwork, VQCNetwork
from sb3_bcqq.quantum import VQC


class Logistic(nn.Module):
    """logits = (theta x, 0): p_1 = sigmoid(theta x), Fisher = mean_x x^2 p (1 - p)."""

    def __init__(self):
        super().__init__()
        self.theta = nn.Parameter(th.zeros(1, dtype=th.float64))

    def forward(self, x):
        return th.cat([self.theta * x, th.zeros_like(x)], dim=1)


def test_fisher_of_a_logistic_model_is_the_hand_derived_value():
    x = th.linspace(-2, 3, 7, dtype=th.float64)[:, None]
    thetas = th.tensor([[0.0], [0.7], [-1.3]], dtype=th.float64)
    fisher = fisher_information(Logistic(), x, thetas)
    for f, theta in zip(fisher, thetas[:, 0], strict=True):
        p = th.sigmoid(theta * x[:, 0])
        th.testing.assert_close(f[0, 0], (x[:, 0] ** 2 * p * (1 - p)).mean())


def test_fisher_of_a_tiny_vqc_equals_finite_differences_of_the_dense_reference():
    vqc = VQC(n_qubits=2, n_layers=2, n_outputs=2, encoding="cyclic").double()
    x = np.random.default_rng(0).uniform(-2, 2, size=(5, 2))
    params = sample_parameters(vqc, 2, th.Generator().manual_seed(1))
    assert parameter_names(vqc) == ["weights", "output_weights"]
    fisher = fisher_information(vqc, x, params).numpy()

    def probs(theta):
        values = reference.batch_expectations(vqc.circuit, theta[:8], x) * theta[8:]
        e = np.exp(values - values.max(1, keepdims=True))
        return e / e.sum(1, keepdims=True)

    h = 1e-6
    for m, theta in enumerate(params.numpy()):
        grads = np.stack([(probs(theta + h * e) - probs(theta - h * e)) / (2 * h) for e in np.eye(theta.size)], -1)
        p = probs(theta)
        expected = np.einsum("nai,naj->ij", grads / np.sqrt(p)[..., None], grads / np.sqrt(p)[..., None]) / len(x)
        np.testing.assert_allclose(fisher[m], expected, atol=1e-7)
        assert np.allclose(fisher[m], fisher[m].T)
        assert np.linalg.eigvalsh(fisher[m]).min() > -1e-10


def test_effective_dimension_lies_in_zero_d_and_rises_with_n():
    th.manual_seed(0)
    for model in (MlpNetwork(4, 2, [4, 4]).double(), VQCNetwork(4, 2, "arctan").double()):
        d = sum(p.numel() for p in model.parameters())
        params = sample_parameters(model, 6, th.Generator().manual_seed(0))
        fisher = fisher_information(model, th.randn(40, 4, dtype=th.float64), params)
        sizes = [
            5_000,
            10_000,
            100_000,
            1_000_000,
        ]  # the range of Abbas et al.; at small n kappa ~ 1 and 1/log kappa dominates
        d_eff = effective_dimension(fisher, sizes)
        assert ((d_eff >= 0) & (d_eff <= d)).all() and (np.diff(d_eff) > 0).all(), d_eff
        spectrum = fisher_spectrum(fisher)
        assert spectrum.shape == (6, d) and (spectrum >= 0).all()
        np.testing.assert_allclose(spectrum.sum(axis=1).mean(), d)  # tr(F_hat) averages to d


def test_effective_dimension_of_a_full_rank_identity_fisher_approaches_d():
    # F_hat = I for every theta: d_eff = d log(1 + kappa) / log kappa -> d
    fisher = th.eye(3, dtype=th.float64).expand(4, 3, 3)
    n = 10**6
    kappa = n / (2 * math.pi * math.log(n))
    np.testing.assert_allclose(effective_dimension(fisher, n), [3 * math.log1p(kappa) / math.log(kappa)])


def test_bad_inputs_are_named():
    with pytest.raises(ValueError, match="output_map='parity'"):
        output_probabilities(th.zeros(3, 2), "parity")
    np.testing.assert_allclose(output_probabilities(th.tensor([[0.5]]), "parity").numpy(), [[0.75, 0.25]])
    with pytest.raises(ValueError, match=r"shape \(M, 1\)"):
        fisher_information(Logistic(), th.zeros(2, 1), th.zeros(2, 3))
    with pytest.raises(ValueError, match="kappa"):
        effective_dimension(th.eye(2).expand(2, 2, 2), 10)
    with pytest.raises(ValueError, match="n must be > 1"):
        effective_dimension(th.eye(2).expand(2, 2, 2), 1)
    sets = th.zeros(2, 1, dtype=th.float64)
    for kwargs, message in [
        (dict(temperature=0), "temperature must be a number > 0 .*, got 0"),
        (dict(temperature=float("nan")), "temperature must be a number > 0 .*, got nan"),
        (dict(chunk_size=0), "chunk_size must be None or an integer >= 1 .*, got 0"),
        (dict(output_map="sigmoid"), "output_map must be one of"),
    ]:
        with pytest.raises(ValueError, match=message):
            fisher_information(Logistic(), th.zeros(2, 1), sets, **kwargs)
    with pytest.raises(ValueError, match=r"inputs must be \(N, n_features\) .*, got \(3,\)"):
        fisher_information(Logistic(), th.zeros(3), sets)
    vqc = VQC(n_qubits=2, n_layers=1, n_outputs=2).double()
    with pytest.raises(ValueError, match=r"The model cannot take inputs of shape \(5, 3\) \(one row per observation\): "):
        fisher_information(vqc, th.zeros(5, 3), sample_parameters(vqc, 2))
    fisher = th.eye(2, dtype=th.float64)
    for call in (lambda f: effective_dimension(f, 100), fisher_spectrum):
        with pytest.raises(ValueError, match=r"fishers must be \(M, d, d\) .*, got \(2, 2\); for one matrix F use F\[None\]"):
            call(fisher)
        call(fisher[None])
    with pytest.raises(ValueError, match=r"gamma must lie in \(0, 1\] \(Abbas et al.\), got 2"):
        effective_dimension(fisher[None], 100, gamma=2)
    model = BCQQ("VQCPolicy", "CartPole-v1")  # the algorithm, not one of its networks
    for call in (lambda: sample_parameters(model, 2), lambda: fisher_information(model, th.zeros(2, 4), th.zeros(2, 42))):
        with pytest.raises(TypeError, match=r"one network .* e.g. model.q_net or model.q_net.vqc .* got BCQQ"):
            call()


def test_effective_dimension_equals_qiskit_machine_learning_on_the_same_circuit():
    """qiskit-machine-learning's EffectiveDimension of an EstimatorQNN maps an expectation o to ((1 + o)/2, (1 - o)/2):
    our output_map="parity" on a single-output VQC without output weights is the same model."""
    from qiskit.primitives import StatevectorEstimator
    from qiskit_machine_learning.neural_networks import EffectiveDimension, EstimatorQNN

    from sb3_bcqq.hardware import to_qiskit

    vqc = VQC(n_qubits=3, n_layers=2, n_outputs=1, encoding="cyclic", output_scaling="none").double()
    exported = to_qiskit(vqc, bind_weights=False, include_output_weights=False)
    qnn = EstimatorQNN(
        circuit=exported.circuit,
        estimator=StatevectorEstimator(),
        observables=exported.observables,
        input_params=list(exported.inputs),
        weight_params=list(exported.weights),
        default_precision=0.0,
    )
    rng = np.random.default_rng(0)
    weights, inputs = rng.uniform(0, 2 * np.pi, size=(4, 12)), rng.normal(size=(6, 3))
    sizes = [5_000, 100_000]
    theirs = EffectiveDimension(qnn, weight_samples=weights, input_samples=inputs).get_effective_dimension(sizes)
    fisher = fisher_information(vqc, inputs, th.as_tensor(weights), output_map="parity")
    np.testing.assert_allclose(effective_dimension(fisher, sizes), theirs, rtol=1e-6)
