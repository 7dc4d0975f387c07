"""Gradient strategies of the BCQ step: how the gradient of ``q_loss + generator_loss`` reaches the parameters.

Every strategy has the same two calls, used by :meth:`~sb3_bcqq.bcqq.bcqq.BCQQ.train` around the target::

    values = step.evaluate(batch.observations, batch.next_observations)   # Q(s), G(s), Q(s'), G(s'), Q'(s')
    target, allowed = bcq_target(...)                                      # under no_grad
    step.backward(values, batch.actions, target)                           # sets every parameter's .grad

:func:`make_gradient_step` chooses one per :meth:`learn` call:

* :class:`AutogradStep`: exact gradients by autograd (MLPs, VQCs with backprop or parameter-shift); with the fast
  paths on, the policy runs its three VQCs in one kernel call;
* :class:`ManualMlpStep` (fast path): MLP policies with the gradient written by hand, the same values as autograd;
* :class:`SpsaStep`: loss-level SPSA for VQC networks with ``gradient_method="spsa"`` (autograd for the rest); with
  the fast paths on, the policy takes the unperturbed values of its three VQCs from one kernel call.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import NamedTuple, cast

import torch as th

from sb3_bcqq.bcqq.losses import generator_loss, generator_loss_grad, q_loss, q_loss_grad
from sb3_bcqq.bcqq.networks import MlpNetwork, VQCNetwork
from sb3_bcqq.bcqq.policies import BCQQPolicy, BCQValues


class StepResult(NamedTuple):
    """What one gradient step computed (no gradient attached)."""

    q_values: th.Tensor  # Q(s) (B, A)
    logits: th.Tensor  # the generator's logits at s (B, A)
    actions: th.Tensor  # the taken actions (B,)
    target: th.Tensor  # the TD target (B,)
    allowed: th.Tensor  # the batch-constrained actions of the target's state (B, A), boolean


class GradientStep(ABC):
    """Base class: evaluates the networks on a mini-batch and sets the gradient of the BCQ losses.

    :param policy: the policy whose parameters are trained
    :param loss: the Q loss, ``"mse"`` or ``"huber"``
    :param generator_l2: weight of the generator's logit penalty
    """

    name = "base"

    def __init__(self, policy: BCQQPolicy, loss: str = "mse", generator_l2: float = 0.0):
        self.policy, self.loss, self.generator_l2 = policy, loss, float(generator_l2)

    @abstractmethod
    def evaluate(self, obs: th.Tensor, next_obs: th.Tensor) -> BCQValues:
        """The networks' values on the mini-batch."""

    @abstractmethod
    def backward(self, values: BCQValues, actions: th.Tensor, target: th.Tensor) -> None:
        """Set the gradient of every trained parameter, for the taken ``actions`` and the fixed TD ``target``."""

    def _losses(self, values: BCQValues, actions: th.Tensor, target: th.Tensor) -> th.Tensor:
        q_taken = values.q_values.gather(1, actions[:, None])[:, 0]
        return q_loss(q_taken, target, self.loss) + generator_loss(values.logits, actions, self.generator_l2)


class AutogradStep(GradientStep):
    """Exact gradients by autograd.

    :param joint: let the policy run its three VQCs in one kernel call where it can (a fast path)
    """

    name = "autograd"

    def __init__(self, policy: BCQQPolicy, loss: str = "mse", generator_l2: float = 0.0, joint: bool = True):
        super().__init__(policy, loss, generator_l2)
        self.joint = joint

    def evaluate(self, obs: th.Tensor, next_obs: th.Tensor) -> BCQValues:
        return self.policy.evaluate(obs, next_obs, joint=self.joint)

    def backward(self, values: BCQValues, actions: th.Tensor, target: th.Tensor) -> None:
        self.policy.optimizer.zero_grad(set_to_none=True)
        self._losses(values, actions, target).backward()


class ManualMlpStep(GradientStep):
    """MLP policies (ReLU or Tanh) with the gradient computed by hand (:meth:`MlpNetwork.backward_from`): the same
    values as autograd without its per-op overhead. ``Q(s)``, ``Q(s')``, ``G(s)`` and ``G(s')`` come from one forward
    of ``2B`` rows per network; the backward uses the first ``B``."""

    name = "manual-mlp"

    def __init__(self, policy: BCQQPolicy, loss: str = "mse", generator_l2: float = 0.0):
        super().__init__(policy, loss, generator_l2)
        self._inputs: tuple[list[th.Tensor], list[th.Tensor]] | None = None
        self._nets = cast(tuple[MlpNetwork, MlpNetwork, MlpNetwork], (policy.q_net, policy.generator, policy.q_net_target))

    @staticmethod
    def applies(policy: BCQQPolicy) -> bool:
        """Both networks are MLPs that :meth:`MlpNetwork.backward_from` can differentiate."""
        nets = (policy.q_net, policy.generator, policy.q_net_target)
        return all(isinstance(net, MlpNetwork) and net.has_analytic_backward for net in nets)

    def evaluate(self, obs: th.Tensor, next_obs: th.Tensor) -> BCQValues:
        q_net, generator, target = self._nets
        with th.no_grad():
            both = self.policy.features(th.cat([obs, next_obs], dim=0))
            n = obs.shape[0]
            q_both, q_inputs = q_net.forward_cached(both)
            g_both, g_inputs = generator.forward_cached(both)
            next_q_target = target.forward_cached(both.narrow(0, n, n))[0]
        self._inputs = (q_inputs, g_inputs)
        (q_values, next_q), (logits, next_logits) = q_both.split(n), g_both.split(n)
        return BCQValues(q_values, logits, next_q, next_logits, next_q_target)

    def backward(self, values: BCQValues, actions: th.Tensor, target: th.Tensor) -> None:
        assert self._inputs is not None, "evaluate() comes first"
        q_inputs, g_inputs = self._inputs
        with th.no_grad():
            index = actions.unsqueeze(1)
            q_taken = values.q_values.gather(1, index).squeeze(1)
            onehot = th.zeros_like(values.q_values).scatter_(1, index, 1.0)
            q_net, generator, _ = self._nets
            q_net.backward_from(q_inputs, q_loss_grad(q_taken, target, onehot, self.loss))
            generator.backward_from(g_inputs, generator_loss_grad(values.logits, onehot, self.generator_l2))
        self._inputs = None


class SpsaStep(GradientStep):
    """Loss-level SPSA for the VQC networks with ``gradient_method="spsa"``, as in the paper.

    Their circuit angles (never their output weights) are perturbed along ``K`` fresh Rademacher directions drawn from
    ``generator``, ``w +- eps d_k``, and each network's own loss term (the TD loss for the Q-network, the cross-entropy
    for the generator) is evaluated on the same mini-batch for all ``2K`` perturbations in one batched call. The TD
    target is computed once per step from the unperturbed networks and held fixed. The output weights and every other
    network get their exact gradient by autograd. The two losses share no parameters, so scoring each network by its
    own term is SPSA on the sum with the other term's zero-mean noise left out.

    :param generator: random generator of the directions (the model's, saved with it)
    :param frozen: with ``fixed_directions``, the directions drawn once per network and reused at every step
    :param fixed_directions: reuse one set of directions per network (the paper's authors' code did, by accident)
    :param joint: let the policy take the unperturbed values of its three VQCs from one kernel call where it can (a
        fast path; :meth:`~sb3_bcqq.bcqq.policies.BCQQPolicy.spsa_evaluate`)
    """

    name = "spsa"

    def __init__(
        self,
        policy: BCQQPolicy,
        loss: str = "mse",
        generator_l2: float = 0.0,
        generator: th.Generator | None = None,
        frozen: dict | None = None,
        fixed_directions: bool = False,
        joint: bool = True,
    ):
        super().__init__(policy, loss, generator_l2)
        self.generator = generator
        self.frozen = {} if frozen is None else frozen
        self.fixed_directions = fixed_directions
        self.joint = joint
        self._pending: dict = {}

    @staticmethod
    def applies(policy: BCQQPolicy) -> bool:
        """The Q-network or the generator is an SPSA VQC."""
        return any(isinstance(net, VQCNetwork) and net.uses_spsa for net in (policy.q_net, policy.generator))

    def _perturbation(self, key: str, net: VQCNetwork):
        if self.fixed_directions and key in self.frozen:
            return self.frozen[key]
        perturbation = net.spsa_perturbation(self.generator)
        if self.fixed_directions:
            self.frozen[key] = perturbation
        return perturbation

    def evaluate(self, obs: th.Tensor, next_obs: th.Tensor) -> BCQValues:
        policy = self.policy
        nets = {"q_net": policy.q_net, "generator": policy.generator}
        perturbations = {
            key: self._perturbation(key, net) for key, net in nets.items() if isinstance(net, VQCNetwork) and net.uses_spsa
        }
        values, perturbed = policy.spsa_evaluate(obs, next_obs, perturbations, joint=self.joint)
        self._pending = {key: (nets[key], perturbations[key], perturbed[key]) for key in perturbations}
        return values

    def backward(self, values: BCQValues, actions: th.Tensor, target: th.Tensor) -> None:
        self.policy.optimizer.zero_grad(set_to_none=True)
        self._losses(values, actions, target).backward()
        if "q_net" in self._pending:
            net, perturbation, perturbed = self._pending["q_net"]
            index = actions[None, :, None].expand(perturbed.shape[0], -1, 1)
            net.set_spsa_gradient(perturbation, q_loss(perturbed.gather(2, index)[..., 0], target, self.loss))
        if "generator" in self._pending:
            net, perturbation, perturbed = self._pending["generator"]
            net.set_spsa_gradient(perturbation, generator_loss(perturbed, actions, self.generator_l2))
        self._pending = {}


def make_gradient_step(
    policy: BCQQPolicy,
    fast_paths: bool = True,
    loss: str = "mse",
    generator_l2: float = 0.0,
    spsa_generator: th.Generator | None = None,
    frozen_directions: dict | None = None,
    fixed_directions: bool = False,
) -> GradientStep:
    """The gradient strategy for ``policy``: SPSA if a network asks for it, else with ``fast_paths`` the hand-written
    MLP backward where it applies, else autograd (with ``fast_paths``: the joint VQC calls)."""
    if SpsaStep.applies(policy):
        return SpsaStep(policy, loss, generator_l2, spsa_generator, frozen_directions, fixed_directions, joint=fast_paths)
    if fast_paths and ManualMlpStep.applies(policy):
        return ManualMlpStep(policy, loss, generator_l2)
    return AutogradStep(policy, loss, generator_l2, joint=fast_paths)
