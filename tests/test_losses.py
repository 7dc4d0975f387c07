"""The BCQ loss module: the batch constraint, the target, both losses and their hand-derived output gradients."""

import pytest
import torch as th

from sb3_bcqq.bcqq.losses import (
    allowed_actions,
    bcq_target,
    constrained_argmax,
    generator_loss,
    generator_loss_grad,
    q_loss,
    q_loss_grad,
)


def test_target_on_a_hand_built_batch():
    q_online = th.tensor([[1.0, 5.0], [2.0, 0.0], [0.0, 3.0]])
    q_target = th.tensor([[10.0, 20.0], [30.0, 40.0], [50.0, 60.0]])
    logits = th.log(th.tensor([[0.9, 0.1], [0.5, 0.5], [0.2, 0.8]]))
    rewards = th.tensor([1.0, 1.0, 1.0])
    terminated = th.tensor([0.0, 1.0, 0.0])  # row 1 terminal; a truncation is terminated = 0
    y, mask = bcq_target(q_online, logits, q_target, rewards, terminated, 0.9, 0.3)
    # row 0: action 1 has ratio 0.1/0.9 < 0.3 -> only action 0 -> Q_target 10; row 2: both allowed, argmax online 1
    assert mask.tolist() == [[True, False], [True, True], [False, True]]
    th.testing.assert_close(y, th.tensor([1.0 + 0.9 * 10.0, 1.0, 1.0 + 0.9 * 60.0]))


def test_threshold_zero_is_double_dqn_and_one_keeps_the_generators_argmax():
    q_online = th.tensor([[1.0, 5.0], [2.0, 0.0], [0.0, 3.0]])
    q_target = th.tensor([[10.0, 20.0], [30.0, 40.0], [50.0, 60.0]])
    logits = th.log(th.tensor([[0.9, 0.1], [0.5, 0.5], [0.2, 0.8]]))
    y0, mask0 = bcq_target(q_online, logits, q_target, th.ones(3), th.zeros(3), 0.9, 0.0)
    assert mask0.all()
    th.testing.assert_close(y0, th.tensor([1.0 + 0.9 * 20.0, 1.0 + 0.9 * 30.0, 1.0 + 0.9 * 60.0]))
    _, mask1 = bcq_target(q_online, logits, q_target, th.ones(3), th.zeros(3), 0.9, 1.0)
    assert mask1.tolist() == [[True, False], [True, True], [False, True]]  # a tie keeps both
    assert allowed_actions(th.log(th.tensor([[0.6, 0.4]])), 1.0).tolist() == [[True, False]]
    # the mask is exactly the ratio rule of the paper: G(a|s) / max G > tau
    probs = th.softmax(th.randn(50, 4, generator=th.Generator().manual_seed(0)), dim=1)
    ratio = probs / probs.max(dim=1, keepdim=True).values
    assert th.equal(allowed_actions(th.log(probs), 0.3), ratio > 0.3)
    assert constrained_argmax(th.tensor([[9.0, 1.0, 5.0]]), th.tensor([[False, True, True]])).item() == 2


@pytest.mark.parametrize("kind", ["mse", "huber"])
@pytest.mark.parametrize("l2", [0.0, 0.01])
def test_output_gradients_equal_autograd(kind, l2):
    gen = th.Generator().manual_seed(1)
    q = (3 * th.randn(16, 3, generator=gen, dtype=th.float64)).requires_grad_()
    logits = th.randn(16, 3, generator=gen, dtype=th.float64).requires_grad_()
    actions = th.randint(0, 3, (16,), generator=gen)
    target = th.randn(16, generator=gen, dtype=th.float64)
    onehot = th.nn.functional.one_hot(actions, 3).double()
    q_taken = q.gather(1, actions[:, None])[:, 0]
    (grad_q,) = th.autograd.grad(q_loss(q_taken, target, kind), q)
    (grad_g,) = th.autograd.grad(generator_loss(logits, actions, l2), logits)
    th.testing.assert_close(q_loss_grad(q_taken.detach(), target, onehot, kind), grad_q, rtol=0, atol=1e-14)
    th.testing.assert_close(generator_loss_grad(logits.detach(), onehot, l2), grad_g, rtol=0, atol=1e-14)


def test_losses_score_perturbed_networks_along_leading_dimensions():
    gen = th.Generator().manual_seed(2)
    q = th.randn(5, 8, generator=gen)  # 5 perturbed networks' Q(s, a) on one batch of 8
    target = th.randn(8, generator=gen)
    assert q_loss(q, target).shape == (5,)
    th.testing.assert_close(q_loss(q, target)[3], ((q[3] - target) ** 2).mean())
    logits, actions = th.randn(5, 8, 2, generator=gen), th.randint(0, 2, (8,), generator=gen)
    th.testing.assert_close(generator_loss(logits, actions)[1], generator_loss(logits[1], actions))
