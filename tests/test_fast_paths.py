"""The training step's fast paths give the plain paths' results: the MLP policy's hand-written backward (against
autograd), the VQC policy's one-call evaluation of its three circuits (against one call per network) and the
optimizer step (:class:`FusedAdamStep` against ``Adam.step``, bit for bit)."""

import copy

import numpy as np
import pytest
import torch as th
from torch import nn

from sb3_bcqq import BCQQ
from sb3_bcqq.optim import FusedAdamStep
from sb3_bcqq.policies import MlpNetwork


@pytest.mark.parametrize("activation", [nn.ReLU, nn.Tanh])
@pytest.mark.parametrize("net_arch", [[], [7], [9, 5]])
def test_backward_from_equals_autograd(activation, net_arch):
    th.manual_seed(0)
    net = MlpNetwork(3, 4, net_arch, activation).double()
    assert net.has_analytic_backward
    x = th.randn(10, 3, dtype=th.float64)
    grad_out = th.randn(6, 4, dtype=th.float64)  # the backward uses the first 6 of the 10 forward rows
    out, inputs = net.forward_cached(x)
    th.testing.assert_close(out, net(x), rtol=0, atol=1e-12)
    net.backward_from(inputs, grad_out)
    analytic = [p.grad.clone() for p in net.parameters()]
    expected = th.autograd.grad((net(x[:6]) * grad_out).sum(), list(net.parameters()))
    for got, want in zip(analytic, expected, strict=True):
        th.testing.assert_close(got, want, rtol=1e-10, atol=1e-12)


def test_unsupported_activation_falls_back_to_autograd(cartpole_buffer):
    assert not MlpNetwork(4, 2, [8], nn.ELU).has_analytic_backward
    model = BCQQ(
        "MlpPolicy", None, replay_buffer=cartpole_buffer, seed=0, policy_kwargs=dict(net_arch=[8], activation_fn=nn.ELU)
    )
    assert not model._uses_analytic_backward()
    before = [p.clone() for p in model.policy.q_net.parameters()]
    model.learn(5, log_interval=0)
    assert all(not th.equal(a, b) for a, b in zip(before, model.policy.q_net.parameters(), strict=True))


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(),
        dict(loss="huber", generator_l2=0.01, threshold=0.0),
        dict(target_action_state="current", threshold=1.0, tau=1.0, target_update_interval=3),
        dict(policy_kwargs=dict(net_arch=[16], activation_fn=nn.Tanh)),
    ],
)
def test_analytic_and_autograd_training_runs_agree(cartpole_buffer, kwargs):
    kwargs = dict(dict(policy_kwargs=dict(net_arch=[32, 32])), **kwargs)
    models = []
    for analytic in (True, False):
        model = BCQQ("MlpPolicy", None, replay_buffer=cartpole_buffer, learning_rate=1e-3, seed=1, **copy.deepcopy(kwargs))
        model._analytic_mlp_backward = analytic
        assert model._uses_analytic_backward() is analytic
        model.learn(40, log_interval=0)
        models.append(model)
    fast, slow = (m.policy.state_dict() for m in models)
    for name in fast:
        th.testing.assert_close(fast[name], slow[name], rtol=1e-4, atol=1e-5, msg=name)
    for key in ("train/q_loss", "train/generator_loss", "train/q_mean", "train/allowed_actions"):
        assert np.isclose(models[0].logger.name_to_value[key], models[1].logger.name_to_value[key], rtol=1e-4), key


@pytest.mark.parametrize("angle_scaling", ["arctan", "minmax"])
def test_joint_vqc_step_equals_one_call_per_network(cartpole_buffer, angle_scaling):
    policy_kwargs = dict(vqc_kwargs=dict(n_layers=3), angle_scaling=angle_scaling)
    kwargs = dict(learning_rate=0.01, seed=2, tau=0.1, policy_kwargs=policy_kwargs)
    models = []
    for joint in (True, False):
        model = BCQQ("VQCPolicy", None, replay_buffer=cartpole_buffer, **copy.deepcopy(kwargs))
        model._setup_data()
        assert model._uses_joint_vqc()
        if not joint:
            model._uses_joint_vqc = lambda: False
        model.learn(30, log_interval=0)
        models.append(model)
    fast, slow = (m.policy.state_dict() for m in models)
    assert not th.equal(
        fast["q_net.vqc.weights"], BCQQ("VQCPolicy", None, replay_buffer=cartpole_buffer, **kwargs).q_net.vqc.weights
    )
    for name in fast:
        th.testing.assert_close(fast[name], slow[name], rtol=1e-4, atol=1e-5, msg=name)


@pytest.mark.parametrize(
    "policy_kwargs",
    [
        dict(generator_network="mlp"),
        dict(vqc_kwargs=dict(gradient_method="parameter-shift")),
        dict(vqc_kwargs=dict(gradient_method="spsa")),
    ],
)
def test_joint_vqc_step_only_where_it_applies(cartpole_buffer, policy_kwargs):
    model = BCQQ("VQCPolicy", None, replay_buffer=cartpole_buffer, seed=0, policy_kwargs=policy_kwargs)
    model._setup_data()
    assert not model._uses_joint_vqc()
    model.policy.q_net.vqc.set_estimator(shots=100)
    assert not model._uses_joint_vqc()


def test_joint_vqc_step_needs_identical_scalings(cartpole_buffer):
    model = BCQQ("VQCPolicy", None, replay_buffer=cartpole_buffer, seed=0, policy_kwargs=dict(angle_scaling="minmax"))
    model._setup_data()
    assert model._uses_joint_vqc()
    model.policy.generator.scaling.data_max += 1.0
    assert not model._uses_joint_vqc()


def test_step_path_is_chosen_per_learn_call_and_follows_estimator_changes(cartpole_buffer):
    model = BCQQ("VQCPolicy", None, replay_buffer=cartpole_buffer, seed=0)
    model._setup_data()
    assert model._step_kind() == "joint"
    model.policy.q_net_target.vqc.set_estimator(shots=100)  # what a callback calling set_estimates does
    assert model._step_kind() == "autograd"
    model.policy.q_net_target.vqc.set_estimator()
    assert model._step_kind() == "joint"
    mlp = BCQQ("MlpPolicy", None, replay_buffer=cartpole_buffer, seed=0, policy_kwargs=dict(net_arch=[8]))
    mlp.learn(2, log_interval=0)
    assert mlp._step_kind() == "analytic"
    mlp._analytic_mlp_backward = False
    mlp.learn(2, log_interval=0)
    assert mlp._step_kind() == "autograd"


def _adam_runs(make_optimizer, steps=25, between=None):
    """Parameters after ``steps`` updates with ``optimizer.step()`` and with :class:`FusedAdamStep` from one start."""
    results = []
    for fast in (False, True):
        th.manual_seed(0)
        net = nn.Sequential(nn.Linear(3, 8), nn.ReLU(), nn.Linear(8, 2))
        opt = make_optimizer(net)
        stepper = FusedAdamStep(opt)
        gen = th.Generator().manual_seed(1)
        for i in range(steps):
            x = th.randn(16, 3, generator=gen)
            opt.zero_grad(set_to_none=i % 2 == 0)  # fresh and reused gradient tensors
            net(x).square().mean().backward()
            stepper.step() if fast else opt.step()
            if between is not None:
                between(i, opt)
        results.append((net, opt, stepper))
    return results


@pytest.mark.parametrize(
    "make_optimizer",
    [
        lambda net: th.optim.Adam(net.parameters(), lr=1e-2, fused=True),
        lambda net: th.optim.Adam(net.parameters(), lr=1e-2, fused=True, amsgrad=True, weight_decay=0.01, eps=1e-6),
        lambda net: th.optim.Adam(
            [dict(params=net[0].parameters()), dict(params=net[2].parameters(), lr=0.1, betas=(0.8, 0.99))],
            lr=1e-2,
            fused=True,
        ),
    ],
)
def test_fused_adam_step_equals_adam_step(make_optimizer):
    def schedule(i, opt):  # SB3 sets the learning rate in the param groups before every train() call
        for group in opt.param_groups:
            group["lr"] *= 0.97

    (slow, slow_opt, _), (fast, fast_opt, stepper) = _adam_runs(make_optimizer, between=schedule)
    assert stepper._plan is not None  # the shortcut ran
    for a, b in zip(slow.parameters(), fast.parameters(), strict=True):
        assert th.equal(a, b)
    for a, b in zip(slow_opt.state.values(), fast_opt.state.values(), strict=True):
        assert all(th.equal(a[key], b[key]) for key in a)


def test_fused_adam_step_falls_back_and_follows_state_changes():
    calls = []

    def with_hook(net):
        opt = th.optim.Adam(net.parameters(), lr=1e-2, fused=True)
        opt.register_step_post_hook(lambda *args: calls.append(1))
        return opt

    (slow, _, _), (fast, _, stepper) = _adam_runs(with_hook, steps=5)
    assert len(calls) == 10 and stepper._plan is None  # hooks run: the shortcut stays out of the way
    (slow, _, _), (fast, _, stepper) = _adam_runs(lambda net: th.optim.SGD(net.parameters(), lr=0.1), steps=5)
    assert stepper._plan is None and all(th.equal(a, b) for a, b in zip(slow.parameters(), fast.parameters(), strict=True))
    saved = {}

    def reload(i, opt):  # a state loaded in the middle of training is used, not the collected one
        if i == 9:
            saved["state"] = copy.deepcopy(opt.state_dict())
        if i == 14:
            opt.load_state_dict(saved["state"])

    (slow, _, _), (fast, _, _) = _adam_runs(lambda net: th.optim.Adam(net.parameters(), lr=1e-2, fused=True), between=reload)
    assert all(th.equal(a, b) for a, b in zip(slow.parameters(), fast.parameters(), strict=True))
