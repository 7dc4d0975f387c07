"""The fast paths give the plain paths' results: the MLP policy's hand-written backward (against autograd), the VQC
policy's one-call evaluation of its three circuits, with exact gradients and with SPSA (against one call per network)
and the optimizer step (:class:`FusedAdamStep` against ``Adam.step``, bit for bit); ``fast_paths=False`` turns all of
them off."""

import copy

import numpy as np
import pytest
import torch as th
from conftest import capture_logs
from torch import nn

from sb3_bcqq import BCQQ
from sb3_bcqq.bcqq.networks import MlpNetwork
from sb3_bcqq.bcqq.steps import AutogradStep, ManualMlpStep, SpsaStep, make_gradient_step
from sb3_bcqq.common.optim import FusedAdamStep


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


def test_the_strategy_is_chosen_by_the_policy_and_the_switch(cartpole_buffer):
    def step(policy="MlpPolicy", fast_paths=True, **kwargs):
        model = BCQQ(policy, None, replay_buffer=cartpole_buffer, seed=0, fast_paths=fast_paths, policy_kwargs=kwargs)
        return make_gradient_step(model.policy, fast_paths=fast_paths)

    assert isinstance(step(net_arch=[8]), ManualMlpStep)
    assert isinstance(step(net_arch=[8], fast_paths=False), AutogradStep)
    assert isinstance(step(net_arch=[8], activation_fn=nn.ELU), AutogradStep)  # no hand-written backward for ELU
    assert not MlpNetwork(4, 2, [8], nn.ELU).has_analytic_backward
    joint = step("VQCPolicy")
    assert isinstance(joint, AutogradStep) and joint.joint
    assert not step("VQCPolicy", fast_paths=False).joint
    assert isinstance(step("VQCPolicy", vqc_kwargs=dict(gradient_method="spsa")), SpsaStep)
    assert isinstance(step("VQCPolicy", generator_network="mlp", vqc_kwargs=dict(gradient_method="spsa")), SpsaStep)


def test_an_mlp_without_the_hand_written_backward_trains(cartpole_buffer):
    model = BCQQ(
        "MlpPolicy", None, replay_buffer=cartpole_buffer, seed=0, policy_kwargs=dict(net_arch=[8], activation_fn=nn.ELU)
    )
    before = [p.clone() for p in model.policy.q_net.parameters()]
    model.learn(5, log_interval=0)
    assert all(not th.equal(a, b) for a, b in zip(before, model.policy.q_net.parameters(), strict=True))


def _fast_and_plain(policy, buffer, kwargs, steps):
    models, logs = [], []
    for fast in (True, False):
        model = BCQQ(policy, None, replay_buffer=buffer, fast_paths=fast, **copy.deepcopy(kwargs))
        logs.append(capture_logs(model))
        model.learn(steps, log_interval=0)
        models.append(model)
    return models, logs


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(),
        dict(loss="huber", generator_l2=0.01, threshold=0.0),
        dict(target_action_state="current", threshold=1.0, tau=1.0, target_update_interval=3),
        dict(policy_kwargs=dict(net_arch=[16], activation_fn=nn.Tanh)),
    ],
)
def test_mlp_training_with_and_without_the_fast_paths_agrees(cartpole_buffer, kwargs):
    kwargs = dict(dict(learning_rate=1e-3, seed=1, policy_kwargs=dict(net_arch=[32, 32])), **kwargs)
    (fast, plain), (fast_logs, plain_logs) = _fast_and_plain("MlpPolicy", cartpole_buffer, kwargs, 40)
    a, b = fast.policy.state_dict(), plain.policy.state_dict()
    for name in a:
        th.testing.assert_close(a[name], b[name], rtol=1e-4, atol=1e-5, msg=name)
    for key in ("train/q_loss", "train/generator_loss", "train/q_mean", "train/allowed_actions"):
        assert np.isclose(fast_logs.last(key), plain_logs.last(key), rtol=1e-4), key


@pytest.mark.parametrize("angle_scaling", ["fitted", "minmax", "arctan"])
def test_vqc_training_with_one_kernel_call_equals_one_call_per_network(cartpole_buffer, angle_scaling):
    policy_kwargs = dict(vqc_kwargs=dict(n_layers=3), angle_scaling=angle_scaling)
    kwargs = dict(learning_rate=0.01, seed=2, tau=0.1, policy_kwargs=policy_kwargs)
    (fast, plain), _ = _fast_and_plain("VQCPolicy", cartpole_buffer, kwargs, 30)
    a, b = fast.policy.state_dict(), plain.policy.state_dict()
    start = BCQQ("VQCPolicy", None, replay_buffer=cartpole_buffer, **kwargs).policy.state_dict()
    assert not th.equal(a["q_net.vqc.weights"], start["q_net.vqc.weights"])
    for name in a:
        th.testing.assert_close(a[name], b[name], rtol=1e-4, atol=1e-5, msg=name)


def _count_kernel_calls(model, method):
    """Wrap ``method`` of the model's circuit kernels (each once) to count its calls."""
    calls = []
    nets = (model.q_net, model.generator, model.q_net_target)
    kernels = {id(net.vqc.kernel): net.vqc.kernel for net in nets if hasattr(net, "vqc")}

    def counting(inner):
        def counted(*args, **kwargs):
            calls.append(1)
            return inner(*args, **kwargs)

        return counted

    for kernel in kernels.values():
        setattr(kernel, method, counting(getattr(kernel, method)))
    return calls


@pytest.mark.parametrize("angle_scaling", ["fitted", "minmax"])
def test_spsa_training_with_one_unperturbed_kernel_call_equals_one_call_per_network(cartpole_buffer, angle_scaling):
    vqc_kwargs = dict(n_layers=3, gradient_method="spsa", spsa_directions=4)
    kwargs = dict(learning_rate=0.01, seed=3, tau=0.1, policy_kwargs=dict(vqc_kwargs=vqc_kwargs, angle_scaling=angle_scaling))
    models, counts = [], []
    for fast in (True, False):
        model = BCQQ("VQCPolicy", None, replay_buffer=cartpole_buffer, fast_paths=fast, **copy.deepcopy(kwargs))
        model.learn(1, log_interval=0)  # fits the scalings
        counts.append(_count_kernel_calls(model, "probabilities"))
        model.learn(20, log_interval=0, reset_num_timesteps=False)
        models.append(model)
    assert (len(counts[0]), len(counts[1])) == (20, 60)  # Q, G and the target unperturbed: one call, or one each
    a, b = (m.policy.state_dict() for m in models)
    assert not th.equal(a["q_net.vqc.weights"], a["q_net_target.vqc.weights"])
    for name in a:
        th.testing.assert_close(a[name], b[name], rtol=1e-5, atol=1e-6, msg=name)
    assert th.equal(models[0].spsa_generator.get_state(), models[1].spsa_generator.get_state())


def test_spsa_with_an_mlp_generator_calls_each_network_alone(cartpole_buffer):
    model = BCQQ(
        "VQCPolicy",
        None,
        replay_buffer=cartpole_buffer,
        seed=0,
        policy_kwargs=dict(generator_network="mlp", net_arch=[8], vqc_kwargs=dict(n_layers=2, gradient_method="spsa")),
    )
    model.learn(1, log_interval=0)
    calls = _count_kernel_calls(model, "probabilities")
    model.learn(5, log_interval=0, reset_num_timesteps=False)
    assert len(calls) == 10  # the Q-network's unperturbed values and the target's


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
