"""The networks of a BCQQ policy: observation -> one value per action, an MLP or a VQC."""

from __future__ import annotations

import inspect
import itertools
import warnings
from collections.abc import Callable, Mapping
from typing import Any, NamedTuple, cast

import torch as th
from stable_baselines3.common.torch_layers import create_mlp
from torch import nn
from torch.nn import functional as F

from sb3_bcqq.quantum.budget import check_qubit_budget
from sb3_bcqq.quantum.circuit import max_outputs_qubits
from sb3_bcqq.quantum.estimators import SPSAPerturbation
from sb3_bcqq.quantum.scaling import AngleScaling, make_scaling
from sb3_bcqq.quantum.vqc import VQC
from sb3_bcqq.quantum.vqc import joint_estimate as vqc_joint_estimate
from sb3_bcqq.quantum.vqc import joint_forward as vqc_joint_forward
from sb3_bcqq.quantum.vqc import joint_forward_with_next as vqc_joint_forward_with_next

NETWORK_KINDS = ("mlp", "vqc")
WARN_DEFAULT_QUBITS = 12  # a default of one qubit per feature beyond this many warns (the simulator's cost is 2**n)
INPUT_MAPS = (None, "linear")

# The activations an MLP can be differentiated through by hand: the function, and d act(z)/dz applied to an upstream
# gradient as a function of the output h = act(z) (the very kernels autograd uses, so the values are the same)
_Activation = Callable[[th.Tensor], th.Tensor]
_Derivative = Callable[[th.Tensor, th.Tensor], th.Tensor]
_ANALYTIC_ACTIVATIONS: dict[type[nn.Module], tuple[_Activation, _Derivative]] = {
    nn.ReLU: (th.relu_, lambda g, h: th.ops.aten.threshold_backward(g, h, 0)),
    nn.Tanh: (th.tanh_, th.ops.aten.tanh_backward),
}


class _Layer(NamedTuple):
    """One linear layer of an MLP, the activation after it (in place; ``None`` after the output layer) and that
    activation's derivative (:data:`_ANALYTIC_ACTIVATIONS`)."""

    linear: nn.Linear
    activation: _Activation | None
    derivative: _Derivative | None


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
        activations (other MLPs train through autograd)."""
        modules = list(self.net)
        linears, activations = modules[0::2], modules[1::2]
        return (
            len(modules) % 2 == 1
            and all(type(m) is nn.Linear and m.bias is not None for m in linears)
            and all(type(m) in _ANALYTIC_ACTIVATIONS for m in activations)
        )

    def _layers(self) -> list[_Layer]:
        """The layers of :attr:`net` for :meth:`forward_cached` and :meth:`backward_from`, listed once per ``net``
        (again if ``net`` is replaced or changes length). Needs :attr:`has_analytic_backward`."""
        cached, net = self.__dict__.get("_layer_list"), cast(nn.Sequential, self._modules["net"])
        if cached is None or cached[0] is not net or cached[1] != len(net):
            modules = list(net)
            layers = [
                _Layer(
                    cast(nn.Linear, modules[i]),
                    *(_ANALYTIC_ACTIVATIONS[type(modules[i + 1])] if i + 1 < len(modules) else (None, None)),
                )
                for i in range(0, len(modules), 2)
            ]
            cached = (net, len(net), layers)
            self.__dict__["_layer_list"] = cached  # a plain attribute: not a submodule, not in the state dict
        return cached[2]

    def forward_cached(self, obs: th.Tensor) -> tuple[th.Tensor, list[th.Tensor]]:
        """``forward`` without autograd (call it under ``th.no_grad()``), also returning the input of every linear
        layer for :meth:`backward_from`. Needs :attr:`has_analytic_backward`."""
        inputs, h = [], obs
        for layer in self._layers():
            inputs.append(h)
            h = F.linear(h, layer.linear.weight, layer.linear.bias)
            if layer.activation is not None:
                h = layer.activation(h)  # in place, on the fresh linear output
        return h, inputs

    def backward_from(self, inputs: list[th.Tensor], grad_out: th.Tensor) -> None:
        """Set ``.grad`` of every parameter to the gradient of a loss whose gradient with respect to the output is
        ``grad_out`` ``(B, n_actions)``, by the chain rule through the layers (call it under ``th.no_grad()``). The
        values are autograd's, without its per-op overhead (most of an MLP training step at batch 32). ``inputs``
        come from :meth:`forward_cached`; only their first ``B`` rows are used, so the forward may have had more."""
        rows = grad_out.shape[0]
        layers = self._layers()
        g = grad_out
        for i in range(len(layers) - 1, -1, -1):
            linear = layers[i].linear
            weight, bias, x = linear.weight, linear.bias, inputs[i].narrow(0, 0, rows)
            if weight.grad is None or bias.grad is None:
                weight.grad, bias.grad = g.t() @ x, g.sum(dim=0)
            else:  # into the last step's gradient tensors: no fresh allocation
                th.mm(g.t(), x, out=weight.grad)
                th.sum(g, dim=0, out=bias.grad)
            derivative = layers[i - 1].derivative if i > 0 else None
            if derivative is not None:
                g = derivative(g @ weight, x)


class LinearInputMap(nn.Module):
    """A trainable linear map from ``n_features`` scaled features to ``n_inputs`` circuit input angles (no bias).

    Initialised to average the features that the cyclic rule would give each input (feature ``f`` to input
    ``f mod n_inputs``), so that every angle starts inside the scaled features' range.

    :param n_features: number of scaled features
    :param n_inputs: number of circuit inputs
    """

    def __init__(self, n_features: int, n_inputs: int):
        super().__init__()
        weight = th.zeros(n_inputs, n_features)
        for f in range(n_features):
            weight[f % n_inputs, f] = 1.0
        for k in range(min(n_inputs, n_features), n_inputs):
            weight[k, k % n_features] = 1.0  # more inputs than features: repeat
        self.weight = nn.Parameter(weight / weight.sum(dim=1, keepdim=True))

    def forward(self, angles: th.Tensor) -> th.Tensor:
        return angles @ self.weight.T


_SET_BY_NETWORK = {"n_inputs": "the features, or n_qubits with an input map", "n_outputs": "one per action"}


def check_vqc_options(vqc_kwargs: Any) -> None:
    """Refuse ``vqc_kwargs`` that are not a mapping of :class:`~sb3_bcqq.quantum.vqc.VQC`'s arguments, or that set
    what the network sets itself, naming the key (their values are checked when the VQC is built)."""
    if vqc_kwargs is None:
        return
    if not isinstance(vqc_kwargs, Mapping):
        raise ValueError(f"vqc_kwargs must be a dict of VQC arguments, got {vqc_kwargs!r}")
    for key, reason in _SET_BY_NETWORK.items():
        if key in vqc_kwargs:
            raise ValueError(f"vqc_kwargs {key!r} is set by the network ({reason}); do not pass it")
    names = vqc_option_names()
    unknown = sorted(map(str, set(vqc_kwargs) - names))
    if unknown:
        raise ValueError(
            f"vqc_kwargs {', '.join(map(repr, unknown))}: not an argument of the VQC (its arguments: "
            f"{', '.join(sorted(names))})"
        )


def vqc_option_names() -> set[str]:
    """The :class:`~sb3_bcqq.quantum.vqc.VQC` arguments ``vqc_kwargs`` may set (those the network sets aside)."""
    return set(inspect.signature(VQC.__init__).parameters) - {"self", *_SET_BY_NETWORK}


def default_n_qubits(n_features: int, n_actions: int) -> int:
    """One qubit per feature, and enough qubits for ``n_actions`` distinct Z-string readouts
    (:func:`~sb3_bcqq.quantum.circuit.default_observables`)."""
    return max(n_features, max_outputs_qubits(n_actions))


class VQCNetwork(nn.Module):
    """Observation -> angle scaling -> (optional input map) -> VQC -> one value per action.

    :param n_features: flattened observation size
    :param n_actions: number of actions (= number of observables)
    :param angle_scaling: name or instance (see :func:`~sb3_bcqq.quantum.scaling.make_scaling`)
    :param vqc_kwargs: arguments of :class:`~sb3_bcqq.quantum.vqc.VQC` (``n_qubits``, ``n_layers``, ``encoding``,
        ``observables``, ``output_scaling``, ``shots``, ``gradient_method``, ...); ``n_qubits`` defaults to
        :func:`default_n_qubits`
    :param input_map: ``None`` (the scaled features are the circuit's inputs; with more features than qubits the
        cyclic encoding spreads them over the layers) or ``"linear"`` (a trainable :class:`LinearInputMap` to
        ``n_qubits`` inputs; exact gradients only)
    """

    def __init__(
        self,
        n_features: int,
        n_actions: int,
        angle_scaling: str | AngleScaling = "fitted",
        vqc_kwargs: dict[str, Any] | None = None,
        input_map: str | None = None,
    ):
        super().__init__()
        check_vqc_options(vqc_kwargs)
        kwargs = dict(vqc_kwargs or {})
        given = kwargs.pop("n_qubits", None)
        n_qubits = default_n_qubits(n_features, n_actions) if given is None else given  # a given 0 is refused below
        check_qubit_budget(n_qubits, density_matrix=kwargs.get("noise") is not None, n_features=n_features)
        if given is None and n_qubits > WARN_DEFAULT_QUBITS:
            warnings.warn(
                f"VQCPolicy gives each of the {n_features} observation features a qubit by default: {n_qubits} qubits, "
                "whose state vectors make every training step slow (the cost doubles with each qubit). Choose fewer, "
                "e.g. policy_kwargs=dict(vqc_kwargs=dict(n_qubits=8)) (cyclic re-uploading still uploads every "
                "feature), or input_map='linear'",
                UserWarning,
                stacklevel=2,
            )
        if input_map not in INPUT_MAPS:
            raise ValueError(f"input_map must be one of {INPUT_MAPS}, got {input_map!r}")
        if input_map is not None and kwargs.get("gradient_method", "backprop") != "backprop":
            raise ValueError(
                "input_map='linear' is trained through the circuit's input gradient: use gradient_method='backprop'"
            )
        self.scaling = make_scaling(angle_scaling, n_features)
        if any(True for _ in self.scaling.parameters()) and kwargs.get("gradient_method", "backprop") != "backprop":
            raise ValueError(
                f"The angle scaling {type(self.scaling).__name__} has trainable parameters, which are trained through the "
                "circuit's input gradient: use gradient_method='backprop'"
            )
        self.input_map = None if input_map is None else LinearInputMap(n_features, n_qubits)
        n_inputs = n_features if input_map is None else n_qubits
        self.vqc = VQC(n_qubits=n_qubits, n_outputs=n_actions, n_inputs=n_inputs, **kwargs)

    def angles(self, obs: th.Tensor) -> th.Tensor:
        """The input angles the circuit uploads for flat observations ``(B, n_features)``: ``(B, n_features)``, or
        ``(B, n_qubits)`` after a linear input map."""
        angles = self.scaling(obs)
        return angles if self.input_map is None else self.input_map(angles)

    def forward(self, obs: th.Tensor) -> th.Tensor:
        return self.vqc(self.angles(obs))

    def joins(self, other: VQCNetwork) -> bool:
        """Whether ``other`` has the structure to be evaluated with this network in one kernel call
        (:func:`joint_forward`, :func:`joint_estimate`): the same circuit and the same angles (scaling type, settings
        and fitted values, no trainable scaling parameters; no input map). The estimators, which may change between
        calls, are checked by the caller."""
        a, b = self.scaling, other.scaling

        def settings(m: nn.Module) -> dict:
            return {k: v for k, v in vars(m).items() if not k.startswith("_") and k != "training"}

        return (
            self.input_map is None
            and other.input_map is None
            and self.vqc.circuit == other.vqc.circuit
            and type(a) is type(b)
            and settings(a) == settings(b)
            and not any(True for _ in itertools.chain(a.parameters(), b.parameters()))  # trained apart: they drift
            and all(th.equal(x, y) for x, y in zip(a.buffers(), b.buffers(), strict=True))
        )

    @property
    def uses_spsa(self) -> bool:
        """The circuit's weights are trained by loss-level SPSA (``gradient_method="spsa"``)."""
        return self.vqc.gradient_method == "spsa"

    def spsa_values(
        self, obs: th.Tensor, next_obs: th.Tensor, perturbation: SPSAPerturbation
    ) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
        """Loss-level SPSA evaluation on one mini-batch: ``net(s)`` (differentiable in the output weights only),
        ``net(s')`` (no gradient) and the values on ``s`` of the ``2 K`` perturbed circuits (:meth:`SPSAPerturbation.
        points`) ``(2K, B, A)``, their output weights at the current value. All circuits in two batched calls."""
        vqc = self.vqc
        with th.no_grad():
            angles = self.angles(th.cat([obs, next_obs], dim=0))
            raw = vqc.estimate(angles, vqc.weights.detach().reshape(-1))
            perturbed = self.spsa_perturbed(angles[: obs.shape[0]], perturbation)
        values = raw if vqc.output_weights is None else raw * vqc.output_weights
        n = obs.shape[0]
        return values[:n], values[n:].detach(), perturbed

    def spsa_perturbed(self, angles: th.Tensor, perturbation: SPSAPerturbation) -> th.Tensor:
        """The values ``(2K, B, A)`` of the ``2 K`` perturbed circuits (:meth:`SPSAPerturbation.points` of the current
        weights) on input ``angles`` (:meth:`angles`), their output weights at the current value, in one batched call
        (no gradient)."""
        vqc = self.vqc
        with th.no_grad():
            return vqc.forward_batched(angles, perturbation.points(vqc.weights.detach().reshape(-1)))

    def spsa_perturbation(self, generator: th.Generator | None = None) -> SPSAPerturbation:
        """Fresh Rademacher directions for one SPSA estimate of the circuit weights (the VQC's ``spsa_directions`` and
        ``spsa_epsilon``), drawn from ``generator``."""
        vqc = self.vqc
        return SPSAPerturbation.draw(vqc.weights.detach().reshape(-1), vqc.spsa_epsilon, vqc.spsa_directions, generator)

    def set_spsa_gradient(self, perturbation: SPSAPerturbation, losses: th.Tensor) -> None:
        """Set the circuit weights' gradient to the SPSA estimate from the ``2 K`` perturbed losses."""
        weights = self.vqc.weights
        weights.grad = perturbation.gradient(losses).reshape(weights.shape).to(weights.dtype)


def joint_forward(networks: list[VQCNetwork], obs: th.Tensor) -> list[th.Tensor]:
    """``net(obs)`` of several VQC networks that :meth:`VQCNetwork.joins` in one kernel call (the first network's
    angles, every network's weights), each differentiable in its own weights."""
    return vqc_joint_forward([net.vqc for net in networks], networks[0].angles(obs))


def joint_estimate(networks: list[VQCNetwork], angles: th.Tensor) -> list[th.Tensor]:
    """The values of several VQC networks that :meth:`VQCNetwork.joins` on input ``angles`` (the first network's
    :meth:`VQCNetwork.angles`, which they share) in one kernel call without a gradient in the circuit weights, each
    differentiable in its output weights (:func:`sb3_bcqq.quantum.vqc.joint_estimate`)."""
    return vqc_joint_estimate([net.vqc for net in networks], angles)


def joint_forward_with_next(
    networks: list[VQCNetwork], obs: th.Tensor, next_obs: th.Tensor, n_differentiable: int
) -> tuple[list[th.Tensor], list[th.Tensor]]:
    """``net(obs)`` of the first ``n_differentiable`` networks (differentiable) and ``net(next_obs)`` of all (no
    gradient), from two kernel calls that share the first networks' weight-only work
    (:func:`sb3_bcqq.quantum.vqc.joint_forward_with_next`)."""
    angles = networks[0].angles
    return vqc_joint_forward_with_next([net.vqc for net in networks], angles(obs), angles(next_obs), n_differentiable)


def make_network(
    kind: str,
    n_features: int,
    n_actions: int,
    net_arch: list[int],
    activation_fn: type[nn.Module],
    angle_scaling: str | AngleScaling,
    vqc_kwargs: dict[str, Any] | None,
    input_map: str | None = None,
) -> nn.Module:
    """The one factory for the Q-network and the generator."""
    if kind == "mlp":
        return MlpNetwork(n_features, n_actions, net_arch, activation_fn)
    if kind == "vqc":
        return VQCNetwork(n_features, n_actions, angle_scaling, vqc_kwargs, input_map)
    raise ValueError(f"Unknown network kind {kind!r}; use one of {NETWORK_KINDS}")
