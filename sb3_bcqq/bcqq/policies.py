"""BCQQ policies: a Q-network, its target and a behaviour-cloning generator, each an MLP or a VQC."""

from __future__ import annotations

import difflib
import inspect
import warnings
from typing import TYPE_CHECKING, Any, NamedTuple, cast

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.preprocessing import preprocess_obs
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule
from torch import nn

from sb3_bcqq.bcqq.losses import allowed_actions, constrained_argmax
from sb3_bcqq.bcqq.networks import (
    NETWORK_KINDS,
    VQCNetwork,
    check_vqc_options,
    joint_estimate,
    joint_forward,
    joint_forward_with_next,
    make_network,
    vqc_option_names,
)
from sb3_bcqq.common.seeds import is_count, is_number
from sb3_bcqq.common.spaces import check_spaces, n_features

if TYPE_CHECKING:
    from sb3_bcqq.quantum.estimators import SPSAPerturbation


_GIVEN_BY_SB3 = {"self", "observation_space", "action_space", "lr_schedule"}  # not for policy_kwargs


class BCQValues(NamedTuple):
    """The network values of one training step on a mini-batch ``(s, s')``."""

    q_values: th.Tensor  # Q(s) (B, A), differentiable
    logits: th.Tensor  # the generator's logits at s (B, A), differentiable
    next_q_values: th.Tensor  # Q(s') (B, A), no gradient
    next_logits: th.Tensor  # the generator's logits at s' (B, A), no gradient
    next_q_target: th.Tensor  # the target network's Q(s') (B, A), no gradient


def _check_mlp_options(net_arch: Any, activation_fn: Any) -> None:
    """Refuse MLP options that torch would fail on later with a message about tensors, naming the option."""
    layers = net_arch if isinstance(net_arch, (list, tuple)) else None
    if net_arch is not None and (layers is None or not all(is_count(n) for n in layers)):
        raise ValueError(
            f"net_arch must be a list of hidden-layer sizes (integers >= 1; [] for none), e.g. [256, 256], got {net_arch!r}"
        )
    if not (isinstance(activation_fn, type) and issubclass(activation_fn, nn.Module)):
        raise ValueError(
            f"activation_fn must be a torch.nn module class, e.g. torch.nn.ReLU or torch.nn.Tanh (not a function or a "
            f"name), got {activation_fn!r}"
        )


class BCQQPolicy(BasePolicy):
    """Policy of discrete BCQ: Q-network ``Q_theta``, target ``Q_theta'`` and generator ``G_omega``, each an MLP or a
    VQC. ``predict`` returns the batch-constrained greedy action ``argmax_{a in A~(s)} Q_theta(s, a)``. With
    ``deterministic=False`` it explores as DQN does, but within the batch constraint: with probability
    ``exploration_rate`` (default 0, i.e. the greedy action) an action drawn uniformly from ``A~(s)``.

    :param observation_space: observation space (``Box``; or ``Discrete``, ``MultiDiscrete``, ``MultiBinary``, seen
        one-hot / as bits, as SB3 does)
    :param action_space: action space (``Discrete``)
    :param lr_schedule: learning rate schedule
    :param q_network: ``"mlp"`` or ``"vqc"``
    :param generator_network: ``"mlp"`` or ``"vqc"`` (default: as ``q_network``)
    :param net_arch: hidden layers of the MLP networks (``[256, 256]``: 4-256-256-2 = 67,586 parameters on CartPole)
    :param activation_fn: activation of the MLP networks
    :param angle_scaling: observation -> angle scaling of the VQC networks: ``"fitted"`` (default: each feature's
        range in the buffer spread over ``[-pi/2, pi/2]``, values beyond drawn toward ``+-pi``, never wrapping),
        ``"arctan"``, ``"cartpole"`` (the paper's authors'), ``"minmax"`` (the paper's algorithm box, ``[-pi, pi]``),
        ``"identity"``, or an :class:`~sb3_bcqq.quantum.scaling.AngleScaling` instance, of which every network gets
        its own copy (trainable parameters in it are trained with their network, by ``gradient_method="backprop"``)
    :param vqc_kwargs: arguments of the VQCs (``n_qubits``, ``n_layers``, ``encoding``, ``entanglement``,
        ``observables``, ``output_scaling``, ``shots``, ``gradient_method``, ``spsa_epsilon``, ``spsa_directions``)
    :param input_map: ``None`` or ``"linear"``: a trainable map from the scaled features to the circuit's inputs
        (:class:`~sb3_bcqq.bcqq.networks.VQCNetwork`)
    :param output_lr_scale: the VQC output weights learn at ``output_lr_scale`` times the learning rate
    :param threshold: the BCQ threshold tau used by ``predict`` (set by the algorithm)
    :param exploration_rate: probability of a uniformly random allowed action in ``predict(deterministic=False)``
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
        angle_scaling: Any = "fitted",
        vqc_kwargs: dict[str, Any] | None = None,
        input_map: str | None = None,
        output_lr_scale: float = 1.0,
        threshold: float = 0.3,
        exploration_rate: float = 0.0,
        normalize_images: bool = True,
        optimizer_class: type[th.optim.Optimizer] = th.optim.Adam,
        optimizer_kwargs: dict[str, Any] | None = None,
    ):
        check_spaces(observation_space, action_space)
        self._check_settings(
            q_network,
            generator_network,
            net_arch,
            activation_fn,
            exploration_rate,
            output_lr_scale,
            vqc_kwargs,
            optimizer_class,
            optimizer_kwargs,
        )
        optimizer_kwargs = dict(optimizer_kwargs or {})
        if optimizer_class in (th.optim.Adam, th.optim.AdamW) and not {"fused", "foreach"} & set(optimizer_kwargs):
            optimizer_kwargs["fused"] = True  # the same update, one kernel for all parameters
        super().__init__(
            observation_space,
            action_space,
            optimizer_class=optimizer_class,
            optimizer_kwargs=optimizer_kwargs,
            normalize_images=normalize_images,
        )
        unused = self._unused(q_network, generator_network, net_arch, activation_fn, angle_scaling, vqc_kwargs, input_map)
        if unused:
            warnings.warn(unused, stacklevel=2)
        generator_network = q_network if generator_network is None else generator_network
        self.q_network, self.generator_network = q_network, generator_network
        self.net_arch = [256, 256] if net_arch is None else list(net_arch)
        self.activation_fn = activation_fn
        self.angle_scaling = angle_scaling
        self.vqc_kwargs = dict(vqc_kwargs or {})
        self.input_map = input_map
        self.output_lr_scale = float(output_lr_scale)
        self.threshold = float(threshold)
        self.exploration_rate = float(exploration_rate)
        assert isinstance(action_space, spaces.Discrete)
        self.n_features = n_features(observation_space)
        self.n_actions = int(action_space.n)
        self._joint_structure: bool | None = None
        self._build(lr_schedule)

    def _make(self, kind: str) -> nn.Module:
        return make_network(
            kind,
            self.n_features,
            self.n_actions,
            self.net_arch,
            self.activation_fn,
            self.angle_scaling,
            self.vqc_kwargs,
            self.input_map,
        )

    @staticmethod
    def option_names() -> set[str]:
        """The names a model's ``policy_kwargs`` may set (the constructor's arguments that SB3 does not pass)."""
        return set(inspect.signature(BCQQPolicy.__init__).parameters) - _GIVEN_BY_SB3

    @classmethod
    def check_options(cls, **options: Any) -> None:
        """Refuse ``policy_kwargs`` that this policy does not take, or whose values the constructor refuses first,
        naming them, without building anything (options left out take their defaults). E.g. an experiment spec's
        agents are checked so before any trial starts."""
        parameters = inspect.signature(BCQQPolicy.__init__).parameters
        cls.check_option_names(options)
        values = {**{k: p.default for k, p in parameters.items()}, **cls._default_options(), **options}
        cls._check_settings(**{k: values[k] for k in inspect.signature(cls._check_settings).parameters})

    @classmethod
    def check_option_names(cls, options: dict[str, Any]) -> None:
        """Refuse, in one message, ``policy_kwargs`` keys this policy does not take: an argument of the VQC points to
        ``vqc_kwargs``, one of BCQQ to ``BCQQ(...)``, a near miss to the option it resembles. A subclass whose own
        constructor takes further keyword arguments (``**kwargs`` of its own) is not checked."""
        names = cls.option_names()
        for klass in cls.__mro__[: cls.__mro__.index(BCQQPolicy)]:
            parameters = inspect.signature(klass.__init__).parameters.values()  # type: ignore[misc]
            if any(p.kind is p.VAR_KEYWORD for p in parameters) and not klass.__module__.startswith("sb3_bcqq."):
                return
            names |= {p.name for p in parameters if p.kind is not p.VAR_KEYWORD} - _GIVEN_BY_SB3
        unknown = sorted(map(str, set(options) - names))
        if not unknown:
            return
        from sb3_bcqq.bcqq.bcqq import BCQQ  # the algorithm imports this module

        algorithm, vqc_names = set(BCQQ.arguments()) - {"policy_kwargs"}, vqc_option_names()
        hints = []
        for key in unknown:
            if key in vqc_names:
                hints.append(f"{key} is an argument of the VQC: policy_kwargs=dict(vqc_kwargs=dict({key}=...))")
            elif key in algorithm:
                hints.append(f"{key} is an argument of BCQQ: BCQQ(..., {key}=...)")
            elif close := difflib.get_close_matches(key, sorted(names), n=1):
                hints.append(f"did you mean {close[0]!r}?")
            elif close := difflib.get_close_matches(key, sorted(vqc_names), n=1):
                hints.append(f"did you mean policy_kwargs=dict(vqc_kwargs=dict({close[0]}=...))?")
        raise ValueError(
            f"policy_kwargs {', '.join(map(repr, unknown))}: not an option of the policy {cls.__name__}"
            + (f"; {'; '.join(hints)}" if hints else "")
            + f" (its options: {', '.join(sorted(names))})"
        )

    @classmethod
    def unused_options(cls, **options: Any) -> str | None:
        """What in ``policy_kwargs`` shapes networks this policy does not have (``vqc_kwargs`` for MLPs, ``net_arch``
        for VQCs, ...), said in a sentence, or ``None``; the policy warns of it, an experiment spec refuses it."""
        parameters = inspect.signature(BCQQPolicy.__init__).parameters
        values = {**{k: p.default for k, p in parameters.items()}, **cls._default_options(), **options}
        return cls._unused(**{k: values[k] for k in inspect.signature(cls._unused).parameters})

    @staticmethod
    def _unused(
        q_network: str,
        generator_network: str | None,
        net_arch: Any,
        activation_fn: Any,
        angle_scaling: Any,
        vqc_kwargs: Any,
        input_map: Any,
    ) -> str | None:
        generator_network = q_network if generator_network is None else generator_network
        kinds = {q_network, generator_network}
        unused = [
            name
            for name, given, kind in (
                ("net_arch", net_arch is not None, "mlp"),
                ("activation_fn", activation_fn is not nn.ReLU, "mlp"),
                ("angle_scaling", not (isinstance(angle_scaling, str) and angle_scaling == "fitted"), "vqc"),
                ("vqc_kwargs", bool(vqc_kwargs), "vqc"),
                ("input_map", input_map is not None, "vqc"),
            )
            if given and kind not in kinds
        ]
        if not unused:
            return None
        return (
            f"{', '.join(unused)} shape{'s' if len(unused) == 1 else ''} networks this policy does not have (Q-network "
            f"{q_network!r}, generator {generator_network!r}) and {'is' if len(unused) == 1 else 'are'} ignored; "
            "mixed policies take q_network= / generator_network="
        )

    @classmethod
    def _default_options(cls) -> dict[str, Any]:
        """The options a subclass sets before :class:`BCQQPolicy` gets them (its networks)."""
        return {}

    @staticmethod
    def _check_settings(
        q_network: str,
        generator_network: str | None,
        net_arch: Any,
        activation_fn: Any,
        exploration_rate: Any,
        output_lr_scale: Any,
        vqc_kwargs: Any = None,
        optimizer_class: Any = th.optim.Adam,
        optimizer_kwargs: Any = None,
    ) -> None:
        """Refuse options of the wrong kind or outside their range, naming the option."""
        if not (isinstance(optimizer_class, type) and issubclass(optimizer_class, th.optim.Optimizer)):
            raise TypeError(
                "optimizer_class must be a torch.optim.Optimizer class, e.g. torch.optim.Adam (not a name or an "
                f"instance), got {optimizer_class!r}"
            )
        if optimizer_kwargs is not None and not isinstance(optimizer_kwargs, dict):
            raise TypeError(f"optimizer_kwargs must be a mapping, e.g. dict(amsgrad=True), got {optimizer_kwargs!r}")
        accepted = inspect.signature(optimizer_class.__init__).parameters
        if not any(p.kind is p.VAR_KEYWORD for p in accepted.values()):
            unknown = sorted(set(optimizer_kwargs or {}) - set(accepted))
            if unknown:
                options = sorted(set(accepted) - {"self", "params"})
                raise TypeError(
                    f"optimizer_kwargs {', '.join(map(repr, unknown))}: not an argument of {optimizer_class.__name__} "
                    f"(its arguments: {', '.join(options)})"
                )
        for kind in (q_network, q_network if generator_network is None else generator_network):
            if kind not in NETWORK_KINDS:
                raise ValueError(f"Unknown network kind {kind!r}; use one of {NETWORK_KINDS}")
        _check_mlp_options(net_arch, activation_fn)
        if not is_number(exploration_rate) or not 0 <= exploration_rate <= 1:
            raise ValueError(f"exploration_rate must lie in [0, 1], got {exploration_rate!r}")
        if not is_number(output_lr_scale) or output_lr_scale < 0:
            raise ValueError(
                f"output_lr_scale must be a number >= 0 (0 freezes the VQC output weights), got {output_lr_scale!r}"
            )
        check_vqc_options(vqc_kwargs)

    def _build(self, lr_schedule: Schedule) -> None:
        self.q_net = self._make(self.q_network)
        self.q_net_target = self._make(self.q_network)
        self.q_net_target.load_state_dict(self.q_net.state_dict())
        self.q_net_target.requires_grad_(False)
        self.q_net_target.train(False)
        self.generator = self._make(self.generator_network)
        output_params: list[nn.Parameter] = []
        other_params: list[nn.Parameter] = []
        for module in (self.q_net, self.generator):
            for name, param in module.named_parameters():
                (output_params if name.endswith("output_weights") else other_params).append(param)
        groups = [dict(params=other_params, lr_scale=1.0)]
        if output_params:
            groups.append(dict(params=output_params, lr_scale=self.output_lr_scale))
        self.optimizer = self.optimizer_class(groups, lr=lr_schedule(1), **self.optimizer_kwargs)  # type: ignore[call-arg]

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
                input_map=self.input_map,
                output_lr_scale=self.output_lr_scale,
                threshold=self.threshold,
                exploration_rate=self.exploration_rate,
                optimizer_class=self.optimizer_class,
                optimizer_kwargs=self.optimizer_kwargs,
                lr_schedule=self._dummy_schedule,
            )
        )
        return data

    # ------------------------------------------------------------------ data
    def features(self, obs: PyTorchObs) -> th.Tensor:
        """Observations as a flat float tensor ``(B, n_features)``."""
        features = preprocess_obs(obs, self.observation_space, normalize_images=self.normalize_images)
        return cast(th.Tensor, features).reshape(-1, self.n_features)

    def prepare(self, observations: np.ndarray | th.Tensor) -> None:
        """Get ready to train on a dataset: fit the data-dependent angle scalings on its observations (once: a fitted
        scaling is kept, and saved with the model) and choose how :meth:`evaluate` runs its networks."""
        if not isinstance(self.observation_space, spaces.Box):  # fitted on the features the networks see (one-hot)
            observations = self.features(th.as_tensor(np.asarray(observations), device=self.device))
        for net in (self.q_net, self.q_net_target, self.generator):
            if isinstance(net, VQCNetwork) and not net.scaling.is_fitted:
                net.scaling.fit(observations)
        self._joint_structure = None

    def unsaved_estimates(self) -> str | None:
        """What :func:`~sb3_bcqq.quantum.set_estimates` set on this policy's VQCs beyond their ``vqc_kwargs`` (shots,
        a noise model, zero-noise extrapolation, a backend), said in a sentence, or ``None``: a saved model keeps its
        ``vqc_kwargs``, and a loaded one estimates as they say."""
        shots, scales = self.vqc_kwargs.get("shots"), self.vqc_kwargs.get("zne_scales")
        built = (
            None if shots is None else int(shots),
            self.vqc_kwargs.get("noise"),
            None if scales is None else tuple(float(c) for c in scales),
            None,
        )
        for network in self.modules():
            if isinstance(network, VQCNetwork):
                vqc = network.vqc
                live = (vqc.shots, vqc.noise, vqc.zne_scales, vqc.backend_estimator)
                if live != built:
                    names = ("shots", "noise", "zne_scales", "backend_estimator")
                    setting = ", ".join(f"{k}={v!r}" for k, v, b in zip(names, live, built, strict=True) if v != b)
                    return (
                        f"the VQCs estimate with {setting} (set_estimates), which the saved model does not keep: a "
                        "loaded one estimates as its vqc_kwargs say; call set_estimates again after loading it"
                    )
        return None

    @property
    def samples_shots(self) -> bool:
        """Some VQC estimates from shots (drawn from torch's random stream)."""
        return any(isinstance(net, VQCNetwork) and net.vqc.shots is not None for net in self.modules())

    def angles(self, obs: np.ndarray | th.Tensor, network: str = "q_net") -> np.ndarray:
        """The rotation angles ``(B, n_features)`` (radians) that a VQC network uploads for a batch of observations
        (``(B, n_qubits)`` after a linear input map).

        :param obs: observations ``(B, *obs_shape)`` (or one observation)
        :param network: ``"q_net"`` or ``"generator"``
        """
        net = getattr(self, network, None)
        if network not in ("q_net", "generator") or not isinstance(net, VQCNetwork):
            raise ValueError(f"network must name a VQC network of this policy ('q_net' or 'generator'), got {network!r}")
        x = th.as_tensor(np.asarray(obs), dtype=th.float32, device=self.device)
        shape = tuple(self.observation_space.shape or ())
        with th.no_grad():
            return net.angles(self.features(x.reshape(-1, *shape))).cpu().numpy()

    # ------------------------------------------------------------------ training values
    def _joins(self, spsa: bool = False) -> bool:
        """One kernel call can evaluate the Q-network, generator and target (:meth:`VQCNetwork.joins`), all with exact
        backprop gradients, or with ``spsa`` for a loss-level SPSA step (the Q-network and the generator trained by
        SPSA, all three with exact estimates, the fused path); the structure is checked once per :meth:`prepare`, the
        estimators (which a callback may change) at every call."""
        q, g, target = self.q_net, self.generator, self.q_net_target
        if not (isinstance(q, VQCNetwork) and isinstance(g, VQCNetwork) and isinstance(target, VQCNetwork)):
            return False
        if self._joint_structure is None:
            self._joint_structure = q.joins(g) and q.joins(target)
        vqcs = (q.vqc, g.vqc, target.vqc)
        if not spsa:
            return bool(self._joint_structure and all(vqc.exact_backprop for vqc in vqcs))
        return bool(
            self._joint_structure
            and q.uses_spsa
            and g.uses_spsa
            and all(vqc.exact_estimates for vqc in vqcs)
            and q.vqc.kernel.path_name == "fused"  # its cost is per call; on the statevector path it is arithmetic
        )

    @property
    def joint_evaluation(self) -> bool:
        """Whether :meth:`evaluate` runs the Q-network, generator and target in one kernel call now (VQCs of one circuit
        with the same angles and exact gradients)."""
        return self._joins()

    @staticmethod
    def _with_next(net: nn.Module, obs: th.Tensor, next_obs: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """``net(s)`` with gradient and ``net(s')`` without. A VQC takes both in one batched call (its cost is per
        call, and the rows of ``s'`` add nothing to its backward); an MLP's cost is per row, so ``s'`` goes alone."""
        if isinstance(net, VQCNetwork):
            both = net(th.cat([obs, next_obs], dim=0))
            return both[: obs.shape[0]], both[obs.shape[0] :].detach()
        with th.no_grad():
            next_values = net(next_obs)
        return net(obs), next_values

    def evaluate(self, obs: th.Tensor, next_obs: th.Tensor, joint: bool = True) -> BCQValues:
        """Q(s), G(s) (differentiable), Q(s'), G(s') and the target's Q(s') of a mini-batch. When the three networks
        are VQCs of one circuit with exact gradients and ``joint`` is on, they run as parameter sets of one kernel call:
        on the fused path one call on the ``2B`` rows (its cost is per call, not per set), on the statevector path
        (whose cost is arithmetic) one call with gradient on ``s`` and one without on ``s'``, sharing the weight-only
        work of the Q-network and the generator.

        :param obs: observations ``(B, *obs_shape)``
        :param next_obs: next observations ``(B, *obs_shape)``
        :param joint: allow the joint kernel call (``False``: one call per network)
        """
        obs, next_obs = self.features(obs), self.features(next_obs)
        if joint and self._joins():
            nets = [cast(VQCNetwork, net) for net in (self.q_net, self.generator, self.q_net_target)]
            if nets[0].vqc.kernel.path_name == "fused":  # its cost is per call: all 2B rows and three sets at once
                n = obs.shape[0]
                q_all, g_all, t_all = joint_forward(nets, th.cat([obs, next_obs]))
                return BCQValues(q_all[:n], g_all[:n], q_all[n:].detach(), g_all[n:].detach(), t_all[n:].detach())
            # the statevector path's cost is arithmetic: the backward only over s, the rows of s' without gradient
            (q_values, logits), (next_q, next_logits, next_q_target) = joint_forward_with_next(nets, obs, next_obs, 2)
            return BCQValues(q_values, logits, next_q, next_logits, next_q_target)
        q_values, next_q_values = self._with_next(self.q_net, obs, next_obs)
        logits, next_logits = self._with_next(self.generator, obs, next_obs)
        with th.no_grad():
            next_q_target = self.q_net_target(next_obs)
        return BCQValues(q_values, logits, next_q_values, next_logits, next_q_target)

    def spsa_evaluate(
        self, obs: th.Tensor, next_obs: th.Tensor, perturbations: dict[str, SPSAPerturbation], joint: bool = True
    ) -> tuple[BCQValues, dict[str, th.Tensor]]:
        """The values of a loss-level SPSA step: Q(s), G(s), Q(s'), G(s') and the target's Q(s') (an SPSA network's
        differentiable in its output weights only), and the values on ``s`` ``(2K, B, A)`` of the perturbed circuits of
        each network in ``perturbations`` (keys ``"q_net"``, ``"generator"``; :meth:`VQCNetwork.spsa_perturbed`).
        With ``joint`` on and the three networks VQCs of one circuit and the same angles, both trained by SPSA with
        exact estimates, the unperturbed values come from one kernel call on the ``2B`` rows (the same values as one
        call per network).

        :param obs: observations ``(B, *obs_shape)``
        :param next_obs: next observations ``(B, *obs_shape)``
        :param perturbations: the perturbation of each SPSA network
        :param joint: allow the joint kernel call (``False``: one call per network)
        """
        obs, next_obs = self.features(obs), self.features(next_obs)
        n = obs.shape[0]
        nets = {"q_net": self.q_net, "generator": self.generator}
        if joint and self._joins(spsa=True):
            spsa_nets = [cast(VQCNetwork, net) for net in (self.q_net, self.generator, self.q_net_target)]
            with th.no_grad():
                angles = spsa_nets[0].angles(th.cat([obs, next_obs], dim=0))
            q_all, g_all, t_all = joint_estimate(spsa_nets, angles)
            perturbed = {
                key: cast(VQCNetwork, nets[key]).spsa_perturbed(angles[:n], perturbation)
                for key, perturbation in perturbations.items()
            }
            return BCQValues(q_all[:n], g_all[:n], q_all[n:].detach(), g_all[n:].detach(), t_all[n:].detach()), perturbed
        values, perturbed = {}, {}
        for key, net in nets.items():
            if key in perturbations:
                this, other, perturbed[key] = cast(VQCNetwork, net).spsa_values(obs, next_obs, perturbations[key])
                values[key] = (this, other)
            else:
                values[key] = self._with_next(net, obs, next_obs)
        with th.no_grad():
            next_q_target = self.q_net_target(next_obs)
        (q_values, next_q), (logits, next_logits) = values["q_net"], values["generator"]
        return BCQValues(q_values, logits, next_q, next_logits, next_q_target), perturbed

    # ------------------------------------------------------------------ acting
    def constrained_actions(self, obs: th.Tensor, deterministic: bool = True) -> th.Tensor:
        """The batch-constrained greedy actions ``(B,)`` for observations ``(B, *obs_shape)``; with
        ``deterministic=False`` each replaced, with probability :attr:`exploration_rate`, by an action drawn
        uniformly from its ``A~(s)`` (torch's random generator)."""
        features = self.features(obs)
        with th.no_grad():
            mask = allowed_actions(self.generator(features), self.threshold)
            greedy = constrained_argmax(self.q_net(features), mask)
            if deterministic or self.exploration_rate == 0.0:
                return greedy
            explore = th.rand(greedy.shape[0], device=greedy.device) < self.exploration_rate
            return th.where(explore, th.multinomial(mask.to(features.dtype), 1)[:, 0], greedy)

    def forward(self, obs: PyTorchObs, deterministic: bool = True) -> th.Tensor:
        return self._predict(obs, deterministic=deterministic)

    def _predict(self, obs: PyTorchObs, deterministic: bool = True) -> th.Tensor:
        return self.constrained_actions(obs, deterministic)  # type: ignore[arg-type]

    def set_training_mode(self, mode: bool) -> None:
        self.q_net.train(mode)
        self.generator.train(mode)
        self.training = mode


MlpPolicy = BCQQPolicy


class VQCPolicy(BCQQPolicy):
    """:class:`BCQQPolicy` whose Q-network and generator are both VQCs (the paper's "42x2" on CartPole).
    Mixed policies: ``policy_kwargs=dict(generator_network="mlp")``."""

    def __init__(self, observation_space: spaces.Space, action_space: spaces.Space, lr_schedule: Schedule, **kwargs: Any):
        super().__init__(observation_space, action_space, lr_schedule, **{**self._default_options(), **kwargs})

    @classmethod
    def _default_options(cls) -> dict[str, Any]:
        return dict(q_network="vqc")
