"""BCQQ training with each gradient method: loss-level SPSA and parameter-shift against their definitions (with the
dense reference), fresh and seeded SPSA directions, the paper's authors'-code options."""

import itertools

import numpy as np
import pytest
import reference
import torch as th
from conftest import capture_logs
from gymnasium import spaces
from stable_baselines3.common.callbacks import BaseCallback

from sb3_bcqq import BCQQ, from_arrays
from sb3_bcqq.data import PackedTransitions, RowSampler, TransitionBatch, buffer_arrays
from sb3_bcqq.quantum.estimators import spsa_directions

OBS2 = spaces.Box(-10.0, 10.0, (2,), np.float32)


def tiny_data(n=6, seed=0):
    rng = np.random.default_rng(seed)
    return dict(
        obs=rng.normal(size=(n, 2)).astype(np.float32),
        action=rng.integers(0, 2, size=n),
        reward=rng.normal(size=n).astype(np.float32),
        next_obs=rng.normal(size=(n, 2)).astype(np.float32),
        terminated=rng.random(n) < 0.3,
        truncated=np.zeros(n, dtype=bool),
    )


def tiny_model(method, **kwargs):
    data = tiny_data()
    buffer = from_arrays(**data, n_actions=2, observation_space=OBS2)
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
    packed = PackedTransitions(buffer_arrays(buffer))
    batch = TransitionBatch(packed.observations, packed.actions, packed.packed[:, 4], packed.packed[:, 2:4], packed.terminated)
    return model, data, batch


def reference_values(net, obs):
    """Dense-reference Q values / logits of a VQC network: output_weights * <O>."""
    w = net.vqc.weights.detach().double().reshape(-1).numpy()
    values = reference.batch_expectations(net.vqc.circuit, w, obs.astype(np.float64))
    return values * net.vqc.output_weights.detach().double().numpy()


def reference_target(model, data):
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
    obs, act = data["obs"].astype(np.float64), data["action"]
    ow_q = policy.q_net.vqc.output_weights.detach().double().numpy()
    ow_g = policy.generator.vqc.output_weights.detach().double().numpy()
    y = reference_target(model, data)
    q = reference.batch_expectations(policy.q_net.vqc.circuit, q_weights, obs) * ow_q
    logits = reference.batch_expectations(policy.generator.vqc.circuit, g_weights, obs) * ow_g
    log_p = logits - np.log(np.exp(logits).sum(1, keepdims=True))
    return np.mean((q[np.arange(6), act] - y) ** 2), -np.mean(log_p[np.arange(6), act])


def circuit_weights(model):
    return [n.vqc.weights.detach().double().reshape(-1).numpy().copy() for n in (model.policy.q_net, model.policy.generator)]


def test_the_batch_is_the_data_in_order():
    _model, data, batch = tiny_model("backprop")
    np.testing.assert_array_equal(batch.observations.numpy(), data["obs"])
    np.testing.assert_array_equal(batch.next_observations.numpy(), data["next_obs"])
    np.testing.assert_array_equal(batch.actions.numpy(), data["action"])
    np.testing.assert_array_equal(batch.rewards.numpy(), data["reward"])
    np.testing.assert_array_equal(batch.terminated.numpy(), data["terminated"].astype(np.float32))


@pytest.mark.parametrize("batch_size, chunk", [(32, 4), (1, 64), (7, 3)])
def test_the_row_sampler_draws_what_batch_by_batch_draws_give(batch_size, chunk):
    """Batches in chunks equal one draw per batch, and sync() (inside a chunk, at its end, twice) leaves the generator
    exactly where one draw per batch leaves it."""
    sampled, single = np.random.default_rng(11), np.random.default_rng(11)
    sampler = RowSampler(sampled, 1000, batch_size, chunk=chunk)
    assert sampler.chunk == chunk
    for handed_out in (chunk + 1, chunk, 0, 2):
        for _ in range(handed_out):
            np.testing.assert_array_equal(sampler.next().numpy(), single.integers(0, 1000, size=batch_size))
        sampler.sync()
        assert sampled.bit_generator.state == single.bit_generator.state


def test_a_sampled_batch_is_the_rows_the_sampler_draws_from_the_same_generator():
    packed = PackedTransitions(buffer_arrays(collect_transitions_small()))
    batch = packed.sample(16, np.random.default_rng(4))
    index = RowSampler(np.random.default_rng(4), len(packed), 16).next()
    rows = packed.rows(index)
    for name, value in batch._asdict().items():
        assert th.equal(value, getattr(rows, name)), name
    assert th.equal(rows.observations, packed.observations.index_select(0, index))
    assert th.equal(rows.actions, packed.actions.index_select(0, index))


def test_a_save_inside_learn_continues_exactly(tmp_path):
    """A model saved by a callback in the middle of learn (inside a chunk of mini-batch indices) and loaded continues
    the uninterrupted run exactly."""
    data = collect_transitions_small()

    class SaveAt(BaseCallback):
        def _on_step(self) -> bool:
            if self.num_timesteps == 7:
                self.model.save(tmp_path / "at7.zip")
            return True

    straight = BCQQ("MlpPolicy", None, replay_buffer=data, seed=5, learning_rate=1e-2)
    straight.learn(20, callback=SaveAt())
    resumed = BCQQ.load(tmp_path / "at7.zip", replay_buffer=data)
    resumed.learn(13, reset_num_timesteps=False)
    for name, value in straight.policy.state_dict().items():
        assert th.equal(value, resumed.policy.state_dict()[name]), name


def collect_transitions_small():
    from sb3_bcqq import collect_transitions

    return collect_transitions("CartPole-v1", 300, seed=2)


def test_spsa_step_matches_its_definition():
    model, data, batch = tiny_model("spsa")
    wq, wg = circuit_weights(model)
    state = model.spsa_generator.get_state()
    model.train_on_batch(batch)
    # the directions the step drew: the Q-network's first, then the generator's, from the model's generator
    replay = th.Generator().set_state(state)
    like = model.policy.q_net.vqc.weights
    dq = spsa_directions(4, wq.size, like, replay).double().numpy()
    dg = spsa_directions(4, wg.size, like, replay).double().numpy()
    eps = 0.2

    def estimate(index, weights, directions):
        grads = []
        for d in directions:
            plus = [w.copy() for w in weights]
            minus = [w.copy() for w in weights]
            plus[index] += eps * d
            minus[index] -= eps * d
            slope = (reference_losses(model, data, *plus)[index] - reference_losses(model, data, *minus)[index]) / (2 * eps)
            grads.append(slope * d)
        return np.mean(grads, axis=0)

    grad_q, grad_g = estimate(0, [wq, wg], dq), estimate(1, [wq, wg], dg)
    np.testing.assert_allclose(model.policy.q_net.vqc.weights.grad.reshape(-1).numpy(), grad_q, atol=2e-5)
    np.testing.assert_allclose(model.policy.generator.vqc.weights.grad.reshape(-1).numpy(), grad_g, atol=2e-5)
    # the output weights get their exact gradient: d/dw_c mean((w_a <O_a> - y)^2) over the rows with a = c
    q_ow = model.policy.q_net.vqc.output_weights
    e = reference.batch_expectations(model.policy.q_net.vqc.circuit, wq, data["obs"].astype(np.float64))
    rows = np.arange(6)
    residual = (e * q_ow.detach().double().numpy())[rows, data["action"]] - reference_target(model, data)
    exact = [np.mean(np.where(data["action"] == c, 2 * residual * e[rows, c], 0.0)) for c in range(2)]
    np.testing.assert_allclose(q_ow.grad.numpy(), exact, atol=2e-5)


def test_parameter_shift_step_is_the_exact_loss_gradient():
    model, data, batch = tiny_model("parameter-shift")
    wq, wg = circuit_weights(model)
    model.train_on_batch(batch)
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


def test_spsa_directions_are_fresh_every_step_and_repeated_by_the_seed():
    def states(**kwargs):
        model, _, batch = tiny_model("spsa", **kwargs)
        out = [model.spsa_generator.get_state().clone()]
        for _ in range(3):
            model.train_on_batch(batch)
            out.append(model.spsa_generator.get_state().clone())
        return out

    fresh = states()
    assert all(not th.equal(a, b) for a, b in itertools.pairwise(fresh))  # new directions at every step
    assert all(th.equal(a, b) for a, b in zip(fresh, states(), strict=True))  # the seed repeats them
    frozen = states(spsa_fixed_directions=True)
    assert not th.equal(frozen[0], frozen[1]) and all(th.equal(frozen[1], s) for s in frozen[2:])  # drawn once


@pytest.mark.parametrize("method", ["backprop", "parameter-shift", "spsa"])
def test_each_gradient_method_lowers_the_loss_on_a_fixed_batch(method):
    model, data, _ = tiny_model(method, learning_rate=0.05)
    model.gamma = 0.0  # a fixed regression target: the loss must fall
    model.policy.optimizer = th.optim.Adam(model.policy.parameters(), lr=0.05)
    before = sum(reference_losses(model, data, *circuit_weights(model)))
    logs = capture_logs(model)
    model.learn(150, log_interval=0)
    after = logs.last("train/q_loss") + logs.last("train/generator_loss")
    assert after < 0.8 * before, (before, after)


def test_target_action_from_the_current_state_option():
    results = {}
    for state in ("next", "current"):
        model, _, batch = tiny_model("backprop", target_action_state=state)
        policy = model.policy
        with th.no_grad():
            q, g = policy.q_net(batch.observations), policy.generator(batch.observations)
            q_next, g_next = policy.q_net(batch.next_observations), policy.generator(batch.next_observations)
            q_t = policy.q_net_target(batch.next_observations)
        chooser_q, chooser_g = (q, g) if state == "current" else (q_next, g_next)
        probs = th.softmax(chooser_g, dim=1)
        allowed = probs / probs.max(1, keepdim=True).values > 0.3
        chosen = chooser_q.masked_fill(~allowed, -th.inf).argmax(1)
        expected = batch.rewards + 0.9 * (1 - batch.terminated) * q_t.gather(1, chosen[:, None])[:, 0]
        results[state] = model.train_on_batch(batch).target
        th.testing.assert_close(results[state], expected)
    assert not th.allclose(results["next"], results["current"])


def test_spsa_with_an_mlp_generator_and_amsgrad_trains():
    data = tiny_data(40, seed=1)
    model = BCQQ(
        "VQCPolicy",
        None,
        replay_buffer=from_arrays(**data, n_actions=2, observation_space=OBS2),
        learning_rate=0.01,
        seed=0,
        policy_kwargs=dict(
            generator_network="mlp", net_arch=[8], vqc_kwargs=dict(gradient_method="spsa"), optimizer_kwargs=dict(amsgrad=True)
        ),
    )
    before = {name: p.detach().clone() for name, p in model.policy.named_parameters()}
    model.learn(5, log_interval=0)
    state = model.policy.optimizer.state[model.policy.q_net.vqc.weights]
    assert "max_exp_avg_sq" in state and state["max_exp_avg_sq"].abs().sum() > 0  # AMSGrad's running maximum is used
    assert all(not th.equal(p, before[name]) for name, p in model.policy.named_parameters())
