"""The BCQ loss as pure functions: the batch constraint, the batch-constrained Double-DQN target, the Q loss and the
generator's cross-entropy, and their gradients with respect to the networks' outputs (for the hand-written MLP
backward). Nothing here holds state."""

from __future__ import annotations

import math

import torch as th
import torch.nn.functional as F

Q_LOSSES = ("mse", "huber")


def allowed_actions(logits: th.Tensor, threshold: float) -> th.Tensor:
    """Boolean mask of the batch-constrained actions ``A~(s) = {a : G(a|s) / max_b G(b|s) > threshold}``, computed in
    log space (``logit_a - max_b logit_b > log threshold``). The generator's most likely action is always allowed, so
    ``A~(s)`` is never empty and ``threshold=1`` keeps exactly that action (ties keep all tied actions)."""
    if threshold <= 0.0:
        return th.ones_like(logits, dtype=th.bool)
    gap = logits - logits.amax(dim=-1, keepdim=True)
    if threshold >= 1.0:
        return gap == 0.0
    return gap > math.log(threshold)  # the argmax (gap 0) is above log(threshold) < 0


def constrained_argmax(q_values: th.Tensor, mask: th.Tensor, keepdim: bool = False) -> th.Tensor:
    """``argmax`` of ``q_values`` over the allowed actions (last dimension, kept with ``keepdim``)."""
    return th.where(mask, q_values, -th.inf).argmax(dim=-1, keepdim=keepdim)


def bcq_target(
    next_q_online: th.Tensor,
    next_logits: th.Tensor,
    next_q_target: th.Tensor,
    rewards: th.Tensor,
    terminated: th.Tensor,
    gamma: float,
    threshold: float,
) -> tuple[th.Tensor, th.Tensor]:
    """The batch-constrained Double-DQN target ``y = r + gamma (1 - terminated) Q_theta'(s', a')`` with
    ``a' = argmax_{a in A~(s')} Q_theta(s', a)``; returns ``(y, mask of A~(s'))``. A time-limit truncation is not a
    terminal: pass ``terminated = 0`` for it. Call it under ``torch.no_grad()``."""
    mask = allowed_actions(next_logits, threshold)
    next_q = next_q_target.gather(1, constrained_argmax(next_q_online, mask, keepdim=True)).squeeze(1)
    return th.addcmul(rewards, 1.0 - terminated, next_q, value=gamma), mask


def q_loss(q_taken: th.Tensor, target: th.Tensor, kind: str = "mse") -> th.Tensor:
    """Q loss averaged over the last dimension (the batch), so that it also scores ``(P, B)`` values of ``P``
    perturbed networks at once: ``mean (q - y)^2`` (``"mse"``, the paper) or the Huber loss (``"huber"``)."""
    if kind == "mse":
        return (q_taken - target).square().mean(dim=-1)
    return F.smooth_l1_loss(q_taken, target.expand_as(q_taken), reduction="none").mean(dim=-1)


def q_loss_grad(q_taken: th.Tensor, target: th.Tensor, onehot: th.Tensor, kind: str = "mse") -> th.Tensor:
    """Gradient of :func:`q_loss` with respect to the Q-values ``(B, A)``; ``onehot`` marks the taken actions."""
    diff = q_taken - target
    scale = diff * (2.0 / diff.shape[0]) if kind == "mse" else diff.clamp(-1.0, 1.0) / diff.shape[0]
    return onehot * scale.unsqueeze(1)


def generator_loss(logits: th.Tensor, actions: th.Tensor, l2: float = 0.0) -> th.Tensor:
    """Cross-entropy ``-log G(a|s)`` averaged over the batch (plus ``l2 * mean(logits^2)``, Fujimoto's logit penalty),
    for logits ``(..., B, A)``: leading dimensions are perturbed networks."""
    log_probs = th.log_softmax(logits, dim=-1)
    loss = -log_probs.gather(-1, actions.expand(*logits.shape[:-1])[..., None])[..., 0].mean(dim=-1)
    if l2 > 0:
        loss = loss + l2 * logits.square().mean(dim=(-1, -2))
    return loss


def generator_loss_grad(logits: th.Tensor, onehot: th.Tensor, l2: float = 0.0) -> th.Tensor:
    """Gradient of :func:`generator_loss` with respect to ``logits`` ``(B, A)``: ``(softmax - onehot) / B`` plus the
    logit penalty's ``2 l2 logits / (B A)``."""
    grad = (th.softmax(logits, dim=-1) - onehot).div_(logits.shape[0])
    if l2 > 0:
        grad = grad + (2.0 * l2 / logits.numel()) * logits
    return grad
