"""BCQQ training with each gradient method: loss-level SPSA and parameter-shift against their definitions, fresh and
seeded SPSA directions, the authors'-code options."""

import numpy as np
import pytest
import reference
import torch as th
from gymnasium import spaces
from stable_baselines3.common.logger import configure

from sb3_bcqq import BCQQ, collect_transitions
from sb3_bcqq.data.buffers import arrays_to_buffer

OBS2 = spaces.Box(-10.0, 10.0, (2,), np.float32)


def tiny_buffer(n=6, seed=0):
    rng = np.random.default_rng(seed)
    data = dict(
        obs=rng.normal(size=(n, 2)).astype(np.float32),
        action=rng.integers(0, 2, size=n),
        reward=rng.normal(size=n).astype(np.float32),
        next_obs=rng.normal(size=(n, 2)).astype(np.float32),
        terminated=rng.random(n) < 0.3,
        truncated=np.zeros(n, dtype=bool),
    )
    return arrays_to_buffer(data, OBS2, spaces.Discrete(2)), data


def tiny_model(method, **kwargs):
    buffer, data = tiny_buffer()
    vqc = dict(n_layers=2, gradient_method=method, spsa_directions=4, spsa_epsilon=0.2)
    model = BCQQ(
        "VQCPolicy",
        None,
        replay_buffer=buffer,
        batch_size=6,
        gamma=0.9,
        threshold=0.3,
        seed=3,
        policy_kwargs=dict(angle_scaling="identity", vqc_kwargs=vqc, optimizer_class=th.optim.SGD),
        **kwargs,
    )
    model._setup_data()
    model.set_logger(configure(None, []))
    order = th.arange(6)
    model._sample = lambda batch_size: tuple(
        model._data[k][order] for k in ("obs", "action", "reward", "next_obs", "terminated")
    )
    return model, data


def reference_values(net, obs):
    """Dense-reference Q values / logits of a VQC network: output_weights * <O>."""
    w = net.vqc.weights.detach().double().reshape(-1).numpy()
    values = reference.batch_expectations(net.vqc.circuit, w, obs.astype(np.float64))
    return values * net.vqc.output_weights.detach().double().numpy()


def q_residual_target(model, data):
    """The TD target y of the tiny batch, from the dense reference."""
    policy = model.policy
    nxt = data["next_obs"]
    q_next, g_next = reference_values(policy.q_net, nxt), reference_values(policy.generator, nxt)
    q_targ = reference_values(policy.q_net_target, nxt)
    probs = np.exp(g_next - g_next.max(1, keepdims=True))
    a_next = np.where(probs / probs.max(1, keepdims=True) > 0.3, q_next, -np.inf).argmax(1)
    return data["reward"] + 0.9 * (1 - data["terminated"]) * q_targ[np.arange(len(nxt)), a_next]


def reference_losses(model, data, q_weights, g_weights):
    """Q and generator loss of the tiny batch with the dense reference, for given circuit weights."""
    policy = model.policy
    obs, act = data["obs"], data["action"]
    circ = policy.q_net.vqc.circuit
    ow_q = policy.q_net.vqc.output_weights.detach().double().numpy()
    ow_g = policy.generator.vqc.output_weights.detach().double().numpy()
    y = q_residual_target(model, data)
    q = reference.batch_expectations(circ, q_weights, obs.astype(np.float64)) * ow_q
    logits = reference.batch_expectations(policy.generator.vqc.circuit, g_weights, obs.astype(np.float64)) * ow_g
    log_p = logits - np.log(np.exp(logits).sum(1, keepdims=True))
    return np.mean((q[np.arange(6), act] - y) ** 2), -np.mean(log_p[np.arange(6), act])


def test_spsa_step_matches_its_definition():
    model, data = tiny_model("spsa")
    recorded = []
    draw = model._spsa_directions
    model._spsa_directions = lambda net: recorded.append(draw(net)) or recorded[-1]
    wq = model.policy.q_net.vqc.weights.detach().double().reshape(-1).numpy().copy()
    wg = model.policy.generator.vqc.weights.detach().double().reshape(-1).numpy().copy()
    model.train(1, 6)
    dq, dg = (d.double().numpy() for d in recorded)
    assert dq.shape == (4, wq.size) and set(np.unique(dq)) == {-1.0, 1.0}
    eps = 0.2
    grad_q = np.mean(
        [
            (reference_losses(model, data, wq + eps * d, wg)[0] - reference_losses(model, data, wq - eps * d, wg)[0])
            / (2 * eps)
            * d
            for d in dq
        ],
        axis=0,
    )
    grad_g = np.mean(
        [
            (reference_losses(model, data, wq, wg + eps * d)[1] - reference_losses(model, data, wq, wg - eps * d)[1])
            / (2 * eps)
            * d
            for d in dg
        ],
        axis=0,
    )
    np.testing.assert_allclose(model.policy.q_net.vqc.weights.grad.reshape(-1).numpy(), grad_q, atol=2e-5)
    np.testing.assert_allclose(model.policy.generator.vqc.weights.grad.reshape(-1).numpy(), grad_g, atol=2e-5)
    # the output weights get their exact gradient: d/dw_c mean((w_a <O_a> - y)^2) over the rows with a = c
    q_ow = model.policy.q_net.vqc.output_weights
    e = reference.batch_expectations(model.policy.q_net.vqc.circuit, wq, data["obs"].astype(np.float64))
    ow = q_ow.detach().double().numpy()
    rows = np.arange(6)
    residual = (e * ow)[rows, data["action"]] - q_residual_target(model, data)
    exact = [np.mean(np.where(data["action"] == c, 2 * residual * e[rows, c], 0.0)) for c in range(2)]
    np.testing.assert_allclose(q_ow.grad.numpy(), exact, atol=2e-5)


def test_parameter_shift_step_is_the_exact_loss_gradient():
    model, data = tiny_model("parameter-shift")
    wq = model.policy.q_net.vqc.weights.detach().double().reshape(-1).numpy().copy()
    wg = model.policy.generator.vqc.weights.detach().double().reshape(-1).numpy().copy()
    model.train(1, 6)
    h = 1e-5
    eye = np.eye(wq.size)
    fd_q = [
        (reference_losses(model, data, wq + h * e, wg)[0] - reference_losses(model, data, wq - h * e, wg)[0]) / (2 * h)
        for e in eye
    ]
    fd_g = [
        (reference_losses(model, data, wq, wg + h * e)[1] - reference_losses(model, data, wq, wg - h * e)[1]) / (2 * h)
        for e in eye
    ]
    np.testing.assert_allclose(model.policy.q_net.vqc.weights.grad.reshape(-1).numpy(), fd_q, atol=5e-5)
    np.testing.assert_allclose(model.policy.generator.vqc.weights.grad.reshape(-1).numpy(), fd_g, atol=5e-5)


def directions_of(model, steps):
    recorded = []
    draw = model._spsa_directions
    model._spsa_directions = lambda net: recorded.append(draw(net).clone()) or recorded[-1]
    model.train(steps, 6)
    return recorded


def test_spsa_directions_fresh_every_step_and_repeated_by_the_seed():
    first = directions_of(tiny_model("spsa")[0], 2)
    again = directions_of(tiny_model("spsa")[0], 2)
    assert len(first) == 4  # Q-network and generator, two steps
    assert not th.equal(first[0], first[2]) and not th.equal(first[1], first[3])
    assert all(th.equal(a, b) for a, b in zip(first, again, strict=False))
    frozen = directions_of(tiny_model("spsa", spsa_fixed_directions=True)[0], 3)
    assert th.equal(frozen[0], frozen[2]) and th.equal(frozen[0], frozen[4]) and th.equal(frozen[1], frozen[5])


@pytest.mark.parametrize("method", ["backprop", "parameter-shift", "spsa"])
def test_each_gradient_method_lowers_the_loss_on_a_fixed_batch(method):
    model, data = tiny_model(method, learning_rate=0.05)
    model.gamma = 0.0  # a fixed regression target: the loss must fall
    model.policy.optimizer = th.optim.Adam(model.policy.parameters(), lr=0.05)
    before = sum(
        reference_losses(
            model,
            data,
            *(n.vqc.weights.detach().double().reshape(-1).numpy() for n in (model.policy.q_net, model.policy.generator)),
        )
    )
    model.learn(150, log_interval=0)
    after = model.logger.name_to_value["train/q_loss"] + model.logger.name_to_value["train/generator_loss"]
    assert after < 0.8 * before, (before, after)


def test_target_action_from_current_state_option():
    model, _ = tiny_model("backprop", target_action_state="current")
    obs, _actions, rewards, next_obs, terminated = model._sample(6)
    q, g = model.policy.q_net(obs), model.policy.generator(obs)
    q_next, g_next = model.policy.q_net(next_obs), model.policy.generator(next_obs)
    q_t = model.policy.q_net_target(next_obs).detach()
    y, _ = model._td_target(q, g, q_next, g_next, q_t, rewards, terminated)
    probs = th.softmax(g, dim=1)
    allowed = probs / probs.max(1, keepdim=True).values > 0.3
    a_from_s = q.masked_fill(~allowed, -th.inf).argmax(1)
    th.testing.assert_close(y, rewards + 0.9 * (1 - terminated) * q_t.gather(1, a_from_s[:, None])[:, 0])
    model.target_action_state = "next"
    y_next, _ = model._td_target(q, g, q_next, g_next, q_t, rewards, terminated)
    assert not th.allclose(y, y_next)
    with pytest.raises(ValueError, match="target_action_state"):
        tiny_model("backprop", target_action_state="previous")


def test_spsa_mixed_policy_and_amsgrad_train():
    buffer = collect_transitions("CartPole-v1", 40, seed=1)
    model = BCQQ(
        "VQCPolicy",
        None,
        replay_buffer=buffer,
        learning_rate=0.01,
        seed=0,
        policy_kwargs=dict(
            generator_network="mlp", net_arch=[8], vqc_kwargs=dict(gradient_method="spsa"), optimizer_kwargs=dict(amsgrad=True)
        ),
    )
    w0 = model.policy.q_net.vqc.weights.detach().clone()
    model.learn(5, log_interval=0)
    assert model.policy.optimizer.defaults["amsgrad"]
    assert not th.equal(w0, model.policy.q_net.vqc.weights)
