"""Observation -> angle scalings: the fitted default never wraps, the paper's and the authors' options."""

import math

import numpy as np
import pytest
import torch as th

from sb3_bcqq import BCQQ, collect_transitions, noisy_expert_transitions
from sb3_bcqq.quantum import make_scaling
from sb3_bcqq.quantum.scaling import AngleScaling, FittedScaling


def test_the_fitted_scaling_never_maps_two_values_to_one_rotation():
    data = collect_transitions("MountainCar-v0", 300, seed=0)
    obs = data.observations[:300, 0]
    scaling = make_scaling("fitted", 2)
    scaling.fit(obs)
    low, high = obs.min(0), obs.max(0)
    np.testing.assert_allclose(scaling.range_low.numpy(), low, rtol=1e-6)
    np.testing.assert_allclose(scaling.range_high.numpy(), high, rtol=1e-6)
    edges = scaling(th.as_tensor(np.stack([low, high]), dtype=th.float64)).numpy()
    np.testing.assert_allclose(edges, [[-np.pi / 2] * 2, [np.pi / 2] * 2], atol=1e-6)  # the data range over [-pi/2, pi/2]
    span = high - low
    grid = th.as_tensor(np.linspace(low - 20 * span, high + 20 * span, 100_001), dtype=th.float64)  # far beyond the data
    angles = scaling(grid)
    assert th.all(angles.diff(dim=0) > 0)  # strictly increasing: distinct values, distinct angles
    assert th.all(angles.abs() < math.pi)  # inside (-pi, pi): no two of them the same rotation
    assert th.all(angles[0] < -0.95 * math.pi) and th.all(angles[-1] > 0.95 * math.pi)  # nothing clipped


def test_the_fitted_scaling_settings():
    constant = FittedScaling(1)
    constant.fit(np.full((5, 1), 3.0))
    assert (constant.range_low.item(), constant.range_high.item()) == (2.0, 4.0)  # a half-width of 1
    with pytest.raises(RuntimeError, match="never fitted"):
        FittedScaling(2)(th.zeros(1, 2))
    with pytest.raises(ValueError, match=r"angle must lie in \(0, pi\)"):
        FittedScaling(2, angle=math.pi)
    wide = FittedScaling(1, angle=0.8 * math.pi)
    wide.fit(np.array([[0.0], [2.0]]))
    th.testing.assert_close(wide(th.tensor([[2.0]])), th.tensor([[0.8 * math.pi]]))


def test_the_four_minmax_corners_of_mountaincar_give_four_q_value_pairs():
    data = collect_transitions("MountainCar-v0", 300, seed=0)
    model = BCQQ("VQCPolicy", None, replay_buffer=data, seed=0)  # the default scaling
    model.learn(1)
    obs = data.observations[:300, 0]
    corners = np.array([[x, v] for x in (obs[:, 0].min(), obs[:, 0].max()) for v in (obs[:, 1].min(), obs[:, 1].max())])
    with th.no_grad():
        q = model.policy.q_net(th.as_tensor(corners, dtype=th.float32)).numpy()
    gaps = [np.abs(q[i] - q[j]).max() for i in range(4) for j in range(i + 1, 4)]
    assert min(gaps) > 1e-3  # the paper's [-pi, pi] min-max scaling makes these corners one circuit


def test_the_paper_and_authors_scalings_are_kept():
    cart = make_scaling("cartpole", 4)
    obs = th.tensor([[0.0, 0.0, 0.0, 0.0], [4.8, 1.0, 0.4189, -1.0], [100.0, 0.0, -5.0, 0.0]])
    angles = cart(obs)
    th.testing.assert_close(angles[0], th.tensor([math.pi, 0.0, math.pi, 0.0]))
    th.testing.assert_close(angles[1], th.tensor([2 * math.pi, math.atan(1.0), 2 * math.pi, -math.atan(1.0)]))
    th.testing.assert_close(angles[2, [0, 2]], th.tensor([2 * math.pi, 0.0]))
    with pytest.raises(ValueError, match="CartPole's 4 observation features"):
        make_scaling("cartpole", 6)
    minmax = make_scaling("minmax", 2)
    with pytest.raises(RuntimeError, match="fitted"):
        minmax(th.zeros(1, 2))
    minmax.fit(np.array([[0.0, -1.0], [2.0, 1.0]]))
    th.testing.assert_close(minmax(th.tensor([[1.0, 0.0], [5.0, -9.0]])), th.tensor([[0.0, 0.0], [math.pi, -math.pi]]))
    with pytest.raises(ValueError, match="Unknown angle scaling"):
        make_scaling("tanh", 4)


def test_the_fitted_scaling_is_saved_with_the_model(tmp_path):
    data = collect_transitions("Acrobot-v1", 100, seed=0)
    model = BCQQ("VQCPolicy", None, replay_buffer=data, seed=0)
    model.learn(2)
    model.save(tmp_path / "m.zip")
    loaded = BCQQ.load(tmp_path / "m.zip")
    for name in ("range_low", "range_high", "scale", "offset"):
        assert th.equal(getattr(loaded.policy.q_net.scaling, name), getattr(model.policy.q_net.scaling, name))
    obs = data.observations[:10, 0]
    np.testing.assert_array_equal(loaded.policy.angles(obs), model.policy.angles(obs))


class _TrainableScaling(AngleScaling):
    """A scaling with a trainable weight per feature, as in quantum RL's trainable input scaling."""

    def __init__(self, n_features: int):
        super().__init__(n_features)
        self.weight = th.nn.Parameter(th.ones(n_features))

    def forward(self, obs: th.Tensor) -> th.Tensor:
        return th.atan(obs * self.weight)


def test_a_scaling_instance_gives_every_network_its_own_copy(tmp_path):
    """Each network trains its own copy: one module shared by the Q-network, its target and the generator would be
    frozen everywhere with the target, and a trainable scaling would never move."""
    buffer = noisy_expert_transitions(50, epsilon=0.1, seed=0)
    given = _TrainableScaling(4)
    weights = {}
    for fast_paths in (True, False):
        model = BCQQ(
            "VQCPolicy", None, replay_buffer=buffer, seed=0, fast_paths=fast_paths, policy_kwargs=dict(angle_scaling=given)
        )
        policy = model.policy
        model.learn(60)
        nets = dict(q=policy.q_net, target=policy.q_net_target, generator=policy.generator)
        assert len({id(net.scaling) for net in nets.values()} | {id(given)}) == 4
        assert policy._joint_structure is not True  # the two networks' angles drift apart: no joint kernel call
        weights[fast_paths] = {name: net.scaling.weight.detach().clone() for name, net in nets.items()}
        q, target, generator = weights[fast_paths].values()
        assert policy.q_net.scaling.weight.requires_grad and not policy.q_net_target.scaling.weight.requires_grad
        assert not th.equal(q, th.ones(4)) and not th.equal(generator, th.ones(4)) and not th.equal(q, generator)
        assert th.all((target - 1).abs() < (q - 1).abs())  # the polyak average lags behind the trained weights
    th.testing.assert_close(weights[True], weights[False], rtol=0, atol=0)  # the fast paths change nothing
    assert th.equal(given.weight, th.ones(4))  # the user's instance is left as it was
    model.save(tmp_path / "m.zip")
    loaded = BCQQ.load(tmp_path / "m.zip", replay_buffer=buffer).policy
    assert th.equal(loaded.q_net.scaling.weight, weights[False]["q"]) and loaded.q_net.scaling is not loaded.generator.scaling
    for method in ("parameter-shift", "spsa"):  # they would leave the scaling's weights untrained
        with pytest.raises(
            ValueError,
            match=r"The angle scaling _TrainableScaling has trainable parameters, .* use gradient_method='backprop'",
        ):
            BCQQ(
                "VQCPolicy",
                None,
                replay_buffer=buffer,
                policy_kwargs=dict(angle_scaling=given, vqc_kwargs=dict(gradient_method=method)),
            )
    with pytest.raises(ValueError, match="The angle scaling FittedScaling was made for 3 features; the observations have 4"):
        BCQQ("VQCPolicy", None, replay_buffer=buffer, policy_kwargs=dict(angle_scaling=FittedScaling(3)))  # a reshape error
