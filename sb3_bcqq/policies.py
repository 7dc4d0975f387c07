"""BCQQ policies: a Q-network, its target and a behaviour-cloning generator, each an MLP or a VQC."""

from __future__ import annotations

import math
from typing import Any

import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.preprocessing import preprocess_obs
from stable_baselines3.common.torch_layers import create_mlp
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule
from torch import nn
from torch.nn import functional as F

from sb3_bcqq.data.buffers import check_spaces
from sb3_bcqq.quantum.scaling import AngleScaling, make_scaling
from sb3_bcqq.quantum.vqc import VQC

NETWORK_KINDS = ("mlp", "vqc")

# The activations an MLP can be differentiated through by hand: the function, and d act(z)/dz applied to an upstream
# gradient as a function of the output h = act(z) (the very kernels autograd uses, so the values are the same)
_ANALYTIC_ACTIVATIONS = {
    nn.ReLU: (th.relu_, lambda g, h: th.ops.aten.threshold_backward(g, h, 0)),
    nn.Tanh: (th.tanh_, th.ops.aten.tanh_backward),
}


class MlpNetwork(nn.Module):
    """Observation -> one value per action, a plain MLP.

    :param n_features: flattened observation size
    :param n_actions: number of actions
    :param net_arch: hidden layer sizes
    :param activation_fn: activation between layers
    """

    def __init__(self, n_features: int, n_actions: int, net_arch: list[int], activation_fn: type[nn.Module] = nn.ReLU):
        super().__init__()
        self.net = nn.Sequential(*create_mlp(n_features, n_actions, list(net_arch), activation_fn))

    def forward(self, obs: th.Tensor) -> th.Tensor:
        return self.net(obs)

    @property
    def has_analytic_backward(self) -> bool:
        """Whether :meth:`backward_from` can differentiate this MLP by hand: linear layers with bias and ReLU or Tanh
        activations (BCQQ trains other MLPs through autograd)."""
        modules = list(self.net)
        linears, activations = modules[0::2], modules[1::2]
        return (
            len(modules) % 2 == 1
            and all(type(m) is nn.Linear and m.bias is not None for m in linears)
            and all(type(m) in _ANALYTIC_ACTIVATIONS for m in activations)
        )

    def forward_cached(self, obs: th.Tensor) -> tuple[th.Tensor, list[th.Tensor]]:
        """``forward`` without autograd (call it under ``th.no_grad()``), also returning the input of every linear
        layer for :meth:`backward_from`. Needs :attr:`has_analytic_backward`."""
        inputs, h = [], obs
        for module in self.net:
            if isinstance(module, nn.Linear):
                inputs.append(h)
                h = F.linear(h, module.weight, module.bias)
            else:
                h = _ANALYTIC_ACTIVATIONS[type(module)][0](h)  # in place, on the fresh linear output
        return h, inputs

    def backward_from(self, inputs: list[th.Tensor], grad_out: th.Tensor) -> None:
        """Set ``.grad`` of every parameter to the gradient of a loss whose gradient with respect to the output is
        ``grad_out`` ``(B, n_actions)``, by the chain rule through the layers (call it under ``th.no_grad()``). The
        values are autograd's, without its per-op overhead (most of an MLP training step at batch 32). ``inputs``
        come from :meth:`forward_cached`; only their first ``B`` rows are used, so the forward may have had more."""
        rows = grad_out.shape[0]
        modules = list(self.net)
        g = grad_out
        for i in range(len(modules) - 1, -1, -2):  # linear layers at even positions, activations between them
            weight, bias, x = modules[i].weight, modules[i].bias, inputs[i // 2][:rows]
            if weight.grad is None or bias.grad is None:
                weight.grad, bias.grad = g.t() @ x, g.sum(dim=0)
            else:  # into the last step's gradient tensors: no fresh allocation
                th.mm(g.t(), x, out=weight.grad)
                th.sum(g, dim=0, out=bias.grad)
            if i > 0:
                g = _ANALYTIC_ACTIVATIONS[type(modules[i - 1])][1](g @ weight, x)


class VQCNetwork(nn.Module):
    """Observation -> angle scaling -> VQC -> one value per action.

    :param n_features: flattened observation size (= number of qubits)
    :param n_actions: number of actions (= number of observables)
    :param angle_scaling: name or instance (see :func:`~sb3_bcqq.quantum.scaling.make_scaling`)
    :param vqc_kwargs: arguments of :class:`~sb3_bcqq.quantum.vqc.VQC` (``n_layers``, ``encoding``, ``observables``,
        ``output_scaling``, ``shots``, ``gradient_method``, ...)
    """

    def __init__(
        self, n_features: int, n_actions: int, angle_scaling: str | AngleScaling = "arctan", vqc_kwargs: dict | None = None
    ):
        super().__init__()
        kwargs = dict(vqc_kwargs or {})
        kwargs.setdefault("n_qubits", n_features)
        if kwargs["n_qubits"] != n_features:
            raise ValueError(
                f"The VQC uploads one feature per qubit: n_qubits must equal the observation size {n_features}, "
                f"got {kwargs['n_qubits']}"
            )
        self.scaling = make_scaling(angle_scaling, n_features)
        self.vqc = VQC(n_outputs=n_actions, **kwargs)

    def forward(self, obs: th.Tensor) -> th.Tensor:
        return self.vqc(self.scaling(obs))

    def joins(self, other: VQCNetwork) -> bool:
        """Whether ``other`` can be evaluated with this network in one kernel call (:func:`~sb3_bcqq.quantum.vqc.
        joint_forward`): the same circuit and the same angle scaling (type, settings and fitted values), exact backprop
        gradients in both."""
        a, b = self.scaling, other.scaling
        settings = lambda m: {k: v for k, v in vars(m).items() if not k.startswith("_") and k != "training"}  # noqa: E731
        return (
            self.vqc.exact_backprop
            and other.vqc.exact_backprop
            and self.vqc.circuit == other.vqc.circuit
            and type(a) is type(b)
            and settings(a) == settings(b)
            and all(th.equal(x, y) for x, y in zip(a.buffers(), b.buffers(), strict=True))
        )


def make_network(
    kind: str,
    n_features: int,
    n_actions: int,
    net_arch: list[int],
    activation_fn: type[nn.Module],
    angle_scaling: str | AngleScaling,
    vqc_kwargs: dict | None,
) -> nn.Module:
    """The one factory for the Q-network and the generator."""
    if kind == "mlp":
        return MlpNetwork(n_features, n_actions, net_arch, activation_fn)
    if kind == "vqc":
        return VQCNetwork(n_features, n_actions, angle_scaling, vqc_kwargs)
    raise ValueError(f"Unknown network kind {kind!r}; use one of {NETWORK_KINDS}")


def allowed_actions(logits: th.Tensor, threshold: float) -> th.Tensor:
    """Boolean mask of the batch-constrained actions ``A~(s) = {a : G(a|s) / max_b G(b|s) > threshold}``, computed in
    log space (``logit_a - max_b logit_b > log threshold``). The generator's most likely action is always allowed, so
    ``A~(s)`` is never empty and ``threshold=1`` keeps exactly that action."""
    if threshold <= 0.0:
        return th.ones_like(logits, dtype=th.bool)
    gap = logits - logits.max(dim=1, keepdim=True).values
    if threshold >= 1.0:
        return gap == 0.0
    return gap > math.log(threshold)  # the argmax (gap 0) is above log(threshold) < 0


def constrained_argmax(q_values: th.Tensor, mask: th.Tensor) -> th.Tensor:
    """``argmax`` of ``q_values`` over the allowed actions."""
    return th.where(mask, q_values, -th.inf).argmax(dim=1)


class BCQQPolicy(BasePolicy):
    """Policy of discrete BCQ: Q-network ``Q_theta``, target ``Q_theta'`` and generator ``G_omega``, each an MLP or a
    VQC. ``predict`` returns the batch-constrained greedy action ``argmax_{a in A~(s)} Q_theta(s, a)``.

    :param observation_space: observation space (``Box``)
    :param action_space: action space (``Discrete``)
    :param lr_schedule: learning rate schedule
    :param q_network: ``"mlp"`` or ``"vqc"``
    :param generator_network: ``"mlp"`` or ``"vqc"``
    :param net_arch: hidden layers of the MLP networks (``[256, 256]``: 4-256-256-2 = 67,586 parameters on CartPole)
    :param activation_fn: activation of the MLP networks
    :param angle_scaling: observation -> angle scaling of the VQC networks (``"arctan"``, ``"cartpole"``, ``"minmax"``
        fitted on the buffer, ``"identity"``)
    :param vqc_kwargs: arguments of the VQCs (``n_layers``, ``encoding``, ``entanglement``, ``observables``,
        ``output_scaling``, ``shots``, ``gradient_method``, ``spsa_epsilon``, ``spsa_directions``)
    :param output_lr_scale: the VQC output weights learn at ``output_lr_scale`` times the learning rate
    :param threshold: the BCQ threshold tau used by ``predict`` (set by the algorithm)
    :param normalize_images: unused (kept for SB3's signature)
    :param optimizer_class: optimizer (``th.optim.Adam``); ``optimizer_kwargs=dict(amsgrad=True)`` gives AMSGrad
    :param optimizer_kwargs: optimizer arguments (Adam and AdamW get ``fused=True`` unless ``fused`` or ``foreach``
        is given)
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        lr_schedule: Schedule,
        q_network: str = "mlp",
        generator_network: str | None = None,
        net_arch: list[int] | None = None,
        activation_fn: type[nn.Module] = nn.ReLU,
        angle_scaling: str | AngleScaling = "arctan",
        vqc_kwargs: dict[str, Any] | None = None,
        output_lr_scale: float = 1.0,
        threshold: float = 0.3,
        normalize_images: bool = True,
        optimizer_class: type[th.optim.Optimizer] = th.optim.Adam,
        optimizer_kwargs: dict[str, Any] | None = None,
    ):
        check_spaces(observation_space, action_space)
        optimizer_kwargs = dict(optimizer_kwargs or {})
        if optimizer_class in (th.optim.Adam, th.optim.AdamW) and not {"fused", "foreach"} & set(optimizer_kwargs):
            optimizer_kwargs["fused"] = True  # same update, one kernel for all parameters (2x faster on CPU here)
        super().__init__(
            observation_space,
            action_space,
            optimizer_class=optimizer_class,
            optimizer_kwargs=optimizer_kwargs,
            normalize_images=normalize_images,
        )
        generator_network = q_network if generator_network is None else generator_network
        for kind in (q_network, generator_network):
            if kind not in NETWORK_KINDS:
                raise ValueError(f"Unknown network kind {kind!r}; use one of {NETWORK_KINDS}")
        self.q_network, self.generator_network = q_network, generator_network
        self.net_arch = [256, 256] if net_arch is None else list(net_arch)
        self.activation_fn = activation_fn
        self.angle_scaling = angle_scaling
        self.vqc_kwargs = dict(vqc_kwargs or {})
        self.output_lr_scale = float(output_lr_scale)
        self.threshold = float(threshold)
        self.n_features = int(math.prod(observation_space.shape))
        self.n_actions = int(action_space.n)
        self._build(lr_schedule)

    def _make(self, kind: str) -> nn.Module:
        return make_network(
            kind, self.n_features, self.n_actions, self.net_arch, self.activation_fn, self.angle_scaling, self.vqc_kwargs
        )

    def _build(self, lr_schedule: Schedule) -> None:
        self.q_net = self._make(self.q_network)
        self.q_net_target = self._make(self.q_network)
        self.q_net_target.load_state_dict(self.q_net.state_dict())
        self.q_net_target.requires_grad_(False)
        self.q_net_target.train(False)
        self.generator = self._make(self.generator_network)
        output_params, other_params = [], []
        for module in (self.q_net, self.generator):
            for name, param in module.named_parameters():
                (output_params if name.endswith("output_weights") else other_params).append(param)
        groups = [dict(params=other_params, lr_scale=1.0)]
        if output_params:
            groups.append(dict(params=output_params, lr_scale=self.output_lr_scale))
        self.optimizer = self.optimizer_class(groups, lr=lr_schedule(1), **self.optimizer_kwargs)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(
            dict(
                q_network=self.q_network,
                generator_network=self.generator_network,
                net_arch=self.net_arch,
                activation_fn=self.activation_fn,
                angle_scaling=self.angle_scaling,
                vqc_kwargs=self.vqc_kwargs,
                output_lr_scale=self.output_lr_scale,
                threshold=self.threshold,
                optimizer_class=self.optimizer_class,
                optimizer_kwargs=self.optimizer_kwargs,
                lr_schedule=self._dummy_schedule,
            )
        )
        return data

    # ------------------------------------------------------------------ networks
    def features(self, obs: PyTorchObs) -> th.Tensor:
        """Observations as a flat float tensor ``(B, n_features)``."""
        return preprocess_obs(obs, self.observation_space, normalize_images=self.normalize_images).reshape(-1, self.n_features)

    def scalings(self) -> list[AngleScaling]:
        """The angle scalings of the VQC networks (to fit on the buffer)."""
        return [m.scaling for m in (self.q_net, self.q_net_target, self.generator) if isinstance(m, VQCNetwork)]

    def fit_scalings(self, observations) -> None:
        """Fit data-dependent angle scalings on the buffer's observations (once: a fitted scaling is kept)."""
        for scaling in self.scalings():
            if not scaling.is_fitted:
                scaling.fit(observations)

    def forward(self, obs: PyTorchObs, deterministic: bool = True) -> th.Tensor:
        return self._predict(obs, deterministic=deterministic)

    def _predict(self, obs: PyTorchObs, deterministic: bool = True) -> th.Tensor:
        features = self.features(obs)
        with th.no_grad():
            mask = allowed_actions(self.generator(features), self.threshold)
            return constrained_argmax(self.q_net(features), mask)

    def set_training_mode(self, mode: bool) -> None:
        self.q_net.train(mode)
        self.generator.train(mode)
        self.training = mode


MlpPolicy = BCQQPolicy


class VQCPolicy(BCQQPolicy):
    """:class:`BCQQPolicy` whose Q-network and generator are both VQCs (the paper's "42x2" on CartPole).
    Mixed policies: ``policy_kwargs=dict(generator_network="mlp")``."""

    def __init__(self, *args, q_network: str = "vqc", **kwargs):
        super().__init__(*args, q_network=q_network, **kwargs)
