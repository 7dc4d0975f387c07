"""BCQQ: discrete batch-constrained Q-learning (BCQ) on a fixed dataset, with MLP or VQC function approximators."""

from __future__ import annotations

import math
import time
from collections import deque
from typing import Any, ClassVar, TypeVar

import gymnasium as gym
import numpy as np
import torch as th
import torch.nn.functional as F
from gymnasium import spaces
from stable_baselines3.common import utils
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_bcqq.data.buffers import arrays_to_tensors, check_spaces, validate_buffer
from sb3_bcqq.optim import FusedAdamStep
from sb3_bcqq.policies import BCQQPolicy, MlpNetwork, MlpPolicy, VQCNetwork, VQCPolicy, allowed_actions, constrained_argmax
from sb3_bcqq.quantum.estimators import spsa_directions
from sb3_bcqq.quantum.vqc import joint_forward

SelfBCQQ = TypeVar("SelfBCQQ", bound="BCQQ")

LOSSES = ("mse", "huber")
TARGET_ACTION_STATES = ("next", "current")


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
    ``a' = argmax_{a in A~(s')} Q_theta(s', a)``; returns ``(y, mask of A~(s'))``. A time-limit truncation is not
    a terminal: pass ``terminated = 0`` for it."""
    mask = allowed_actions(next_logits, threshold)
    next_actions = constrained_argmax(next_q_online, mask)
    next_q = next_q_target.gather(1, next_actions[:, None])[:, 0]
    return th.addcmul(rewards, 1.0 - terminated, next_q, value=gamma), mask


class _OfflineEnv(gym.Env):
    """Stands in for an environment when BCQQ has none: it carries the spaces, and refuses to be run."""

    def __init__(self, observation_space: spaces.Space, action_space: spaces.Space):
        self.observation_space = observation_space
        self.action_space = action_space

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        raise RuntimeError("BCQQ trains offline and has no environment; pass env= (or eval_env= to a callback) to run one")

    def step(self, action):
        raise RuntimeError("BCQQ trains offline and has no environment; pass env= (or eval_env= to a callback) to run one")


class BCQQ(OffPolicyAlgorithm):
    """Batch-Constrained (quantum) Q-learning: discrete BCQ trained on a fixed replay buffer, never touching an env.

    BCQQ paper: https://arxiv.org/abs/2305.00905 (Periyasamy et al., cyclic data re-uploading VQCs);
    discrete BCQ: https://arxiv.org/abs/1910.01708 (Fujimoto et al. 2019).

    Each gradient step samples a mini-batch ``(s, a, r, s')`` and minimises
    ``(r + gamma (1 - terminated) Q_theta'(s', a') - Q_theta(s, a))^2`` with the Double-DQN action
    ``a' = argmax_{a in A~(s')} Q_theta(s', a)`` over the batch-constrained actions
    ``A~(s) = {a : G(a|s) / max_b G(b|s) > threshold}``, plus the generator's cross-entropy ``-log G(a|s)``.
    ``total_timesteps`` of :meth:`learn` counts gradient steps.

    :param policy: ``"MlpPolicy"``, ``"VQCPolicy"`` or a :class:`~sb3_bcqq.policies.BCQQPolicy` subclass
    :param env: an environment (used for its spaces and by evaluation callbacks only) or ``None`` when
        ``replay_buffer`` is given
    :param replay_buffer: the dataset, an SB3 ``ReplayBuffer`` (see :mod:`sb3_bcqq.data`); never altered
    :param learning_rate: learning rate, constant or a schedule of the remaining progress
    :param batch_size: mini-batch size (sampled with replacement: buffers smaller than a batch are fine)
    :param gamma: discount factor
    :param threshold: BCQ threshold tau in [0, 1]; 0 gives plain Double-DQN, 1 keeps only the generator's argmax
    :param tau: target update coefficient (1 = hard copy)
    :param target_update_interval: update the target every this many gradient steps
    :param loss: Q loss, ``"mse"`` (the paper) or ``"huber"``
    :param generator_l2: weight of the L2 penalty ``mean(logits^2)`` on the generator's logits (Fujimoto: 0.01)
    :param target_action_state: ``"next"`` (BCQ: ``a'`` is chosen at ``s'``) or ``"current"`` (off by default: the
        paper's authors' code chooses ``a'`` with Q and G at ``s`` and scores it with the target at ``s'``)
    :param spsa_fixed_directions: off by default; ``True`` draws the SPSA directions once and reuses them at every
        step, as the paper's authors' code did by accident (for the reproduction study only)
    :param flush_denormal: flush subnormal floats to zero during :meth:`learn` (restored to torch's default, off,
        afterwards). Adam's moment estimates of parameters whose gradient is exactly zero (dead ReLU units) decay into
        subnormal numbers within about 700 steps, which made each step 1.5x slower on CPU here.
    :param tensorboard_log: the log location for tensorboard (if None, no logging)
    :param policy_kwargs: additional arguments to be passed to the policy on creation
    :param verbose: verbosity level: 0 no output, 1 info messages, 2 debug messages
    :param seed: seed for the pseudo random generators (network initialisation and mini-batch sampling)
    :param device: device (cpu, cuda, ...) on which the code should be run
    :param _init_setup_model: whether or not to build the network at the creation of the instance
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"MlpPolicy": MlpPolicy, "VQCPolicy": VQCPolicy}
    policy: BCQQPolicy
    # MLP policies (ReLU/Tanh) get their gradients by hand, the same values as autograd; False trains them by autograd
    _analytic_mlp_backward: bool = True

    def __init__(
        self,
        policy: str | type[BCQQPolicy],
        env: GymEnv | str | None,
        replay_buffer: ReplayBuffer | None = None,
        learning_rate: float | Schedule = 3e-4,
        batch_size: int = 32,
        gamma: float = 0.99,
        threshold: float = 0.3,
        tau: float = 0.005,
        target_update_interval: int = 1,
        loss: str = "mse",
        generator_l2: float = 0.0,
        flush_denormal: bool = True,
        target_action_state: str = "next",
        spsa_fixed_directions: bool = False,
        tensorboard_log: str | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        _init_setup_model: bool = True,
    ):
        if not 0.0 <= threshold <= 1.0:
            raise ValueError(f"threshold must lie in [0, 1], got {threshold}")
        if int(batch_size) < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        if not 0.0 < tau <= 1.0:
            raise ValueError(f"tau must lie in (0, 1], got {tau}")
        if int(target_update_interval) < 1:
            raise ValueError(f"target_update_interval must be >= 1, got {target_update_interval}")
        if loss not in LOSSES:
            raise ValueError(f"loss must be one of {LOSSES}, got {loss!r}")
        if target_action_state not in TARGET_ACTION_STATES:
            raise ValueError(f"target_action_state must be one of {TARGET_ACTION_STATES}, got {target_action_state!r}")
        if isinstance(env, str):
            env = gym.make(env)
        if env is not None:
            check_spaces(env.observation_space, env.action_space)
            if replay_buffer is not None and (
                replay_buffer.observation_space.shape != env.observation_space.shape
                or not isinstance(replay_buffer.action_space, spaces.Discrete)
                or replay_buffer.action_space.n != env.action_space.n
            ):
                raise ValueError(
                    f"The replay buffer's spaces ({replay_buffer.observation_space}, {replay_buffer.action_space}) do not "
                    f"match the env's ({env.observation_space}, {env.action_space}); collect the data in this env"
                )
        super().__init__(
            policy,
            env,
            learning_rate,
            buffer_size=0,
            learning_starts=0,
            batch_size=int(batch_size),
            tau=tau,
            gamma=gamma,
            train_freq=1,
            gradient_steps=1,
            policy_kwargs=policy_kwargs,
            tensorboard_log=tensorboard_log,
            verbose=verbose,
            device=device,
            seed=seed,
            sde_support=False,
            supported_action_spaces=(spaces.Discrete,),
            support_multi_env=True,
        )
        self.threshold = float(threshold)
        self.target_update_interval = int(target_update_interval)
        self.loss = loss
        self.generator_l2 = float(generator_l2)
        self.flush_denormal = bool(flush_denormal)
        self.target_action_state = target_action_state
        self.spsa_fixed_directions = bool(spsa_fixed_directions)
        self._spsa_generator: th.Generator | None = None
        self._frozen_directions: dict[int, th.Tensor] = {}
        self._last_batch: tuple[th.Tensor, ...] | None = None  # the last step's values, for the logs
        self._step_kind_cache: str | None = None
        self._data: dict[str, th.Tensor] | None = None
        self._rng: np.random.Generator | None = None
        if env is None and replay_buffer is not None:
            check_spaces(replay_buffer.observation_space, replay_buffer.action_space)
            self.observation_space = replay_buffer.observation_space
            self.action_space = replay_buffer.action_space
            self.n_envs = 1
        elif env is None and _init_setup_model:
            raise ValueError("BCQQ needs env= or replay_buffer= to know the observation and action spaces")
        if _init_setup_model:
            self._setup_model()
        self.replay_buffer = replay_buffer

    def _setup_model(self) -> None:
        self._setup_lr_schedule()
        self.set_random_seed(self.seed)
        self.policy = self.policy_class(self.observation_space, self.action_space, self.lr_schedule, **self.policy_kwargs)
        self.policy = self.policy.to(self.device)
        self.policy.threshold = self.threshold
        self._create_aliases()
        if self.env is None:
            self.env = DummyVecEnv([lambda: _OfflineEnv(self.observation_space, self.action_space)])
            self.n_envs = 1
        if self._rng is None:
            self._rng = np.random.default_rng(self.seed)
        if self._spsa_generator is None:
            seed = self.seed if self.seed is not None else int(np.random.SeedSequence().generate_state(1)[0])
            self._spsa_generator = th.Generator(device=self.device).manual_seed(int(seed) + 1)
        self._convert_train_freq()

    def _create_aliases(self) -> None:
        self.q_net = self.policy.q_net
        self.q_net_target = self.policy.q_net_target
        self.generator = self.policy.generator
        self._target_pairs = (list(self.q_net_target.parameters()), list(self.q_net.parameters()))

    # ------------------------------------------------------------------ data
    def _setup_data(self) -> None:
        """Validate the buffer and keep its transitions as tensors for sampling; the buffer is left untouched."""
        data = validate_buffer(self.replay_buffer, self.observation_space, self.action_space)
        self._data = arrays_to_tensors(data, self.device)
        self.policy.fit_scalings(data["obs"])
        self._step_kind_cache = None  # chosen again at the first step of this learn call

    def _sample(self, batch_size: int) -> tuple[th.Tensor, ...]:
        """A mini-batch ``(obs, action, reward, next_obs, terminated)`` drawn uniformly with replacement."""
        d = self._data
        index = th.from_numpy(self._rng.integers(0, d["action"].shape[0], size=batch_size)).to(self.device)
        batch, shape = d["packed"][index], self.observation_space.shape
        f = math.prod(shape)
        obs, next_obs = batch[:, :f], batch[:, f : 2 * f]
        if len(shape) > 1:
            obs, next_obs = obs.unflatten(1, shape), next_obs.unflatten(1, shape)
        return obs, d["action"][index], batch[:, 2 * f], next_obs, batch[:, 2 * f + 1]

    # ------------------------------------------------------------------ training
    def _setup_learn(
        self,
        total_timesteps: int,
        callback: MaybeCallback = None,
        reset_num_timesteps: bool = True,
        tb_log_name: str = "run",
        progress_bar: bool = False,
    ):
        """``BaseAlgorithm._setup_learn`` without resetting an env (there is none to run)."""
        self.start_time = time.time_ns()
        if self.ep_info_buffer is None or reset_num_timesteps:
            self.ep_info_buffer = deque(maxlen=self._stats_window_size)
            self.ep_success_buffer = deque(maxlen=self._stats_window_size)
        if reset_num_timesteps:
            self.num_timesteps = 0
            self._episode_num = 0
        else:
            total_timesteps += self.num_timesteps
        self._total_timesteps = total_timesteps
        self._num_timesteps_at_start = self.num_timesteps
        if not self._custom_logger:
            self._logger = utils.configure_logger(self.verbose, self.tensorboard_log, tb_log_name, reset_num_timesteps)
        callback = self._init_callback(callback, progress_bar)
        return total_timesteps, callback

    def _update_learning_rate(self, optimizers: list[th.optim.Optimizer] | th.optim.Optimizer) -> None:
        """Like SB3's, but keeps each parameter group's ``lr_scale`` (the VQC output weights' own rate)."""
        lr = self.lr_schedule(self._current_progress_remaining)
        self.logger.record("train/learning_rate", lr)
        for optimizer in optimizers if isinstance(optimizers, list) else [optimizers]:
            for group in optimizer.param_groups:
                group["lr"] = lr * group.get("lr_scale", 1.0)

    @staticmethod
    def _with_next(net: th.nn.Module, obs: th.Tensor, next_obs: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """``net(s)`` with gradient and ``net(s')`` without. A VQC takes both in one batched call (its cost is per
        call, and the rows of ``s'`` add nothing to its backward); an MLP's cost is per row, so ``s'`` goes alone."""
        if isinstance(net, VQCNetwork):
            both = net(th.cat([obs, next_obs], dim=0))
            return both[: obs.shape[0]], both[obs.shape[0] :].detach()
        with th.no_grad():
            next_values = net(next_obs)
        return net(obs), next_values

    @staticmethod
    def _uses_spsa(net: th.nn.Module) -> bool:
        return isinstance(net, VQCNetwork) and net.vqc.gradient_method == "spsa"

    def _spsa_directions(self, net: VQCNetwork) -> th.Tensor:
        """Rademacher directions ``(K, n_weights)`` for one SPSA step of ``net``: fresh at every step from the
        model's seeded generator (or drawn once and reused with ``spsa_fixed_directions``, the authors' code)."""
        vqc = net.vqc
        if self.spsa_fixed_directions and id(net) in self._frozen_directions:
            return self._frozen_directions[id(net)]
        directions = spsa_directions(vqc.spsa_directions, vqc.weights.numel(), vqc.weights, self._spsa_generator)
        if self.spsa_fixed_directions:
            self._frozen_directions[id(net)] = directions
        return directions

    def _spsa_forward(
        self, net: VQCNetwork, obs: th.Tensor, next_obs: th.Tensor
    ) -> tuple[th.Tensor, th.Tensor, th.Tensor, th.Tensor]:
        """Loss-level SPSA evaluation of a VQC network on one mini-batch.

        Returns ``net(s)`` (differentiable in the output weights only), ``net(s')`` (no gradient), the values on ``s``
        of the ``2K`` perturbed circuits ``w + eps d_k`` then ``w - eps d_k`` ``(2K, B, A)`` (output weights held at
        their current value) and the directions ``(K, n_weights)``."""
        vqc = net.vqc
        weights = vqc.weights.detach().reshape(-1)
        directions = self._spsa_directions(net)
        eps = vqc.spsa_epsilon
        perturbed_weights = th.cat([weights + eps * directions, weights - eps * directions], dim=0)
        with th.no_grad():
            angles = net.scaling(th.cat([obs, next_obs], dim=0))
            raw = vqc.estimate(angles, weights)
            perturbed = vqc.forward_batched(angles[: obs.shape[0]], perturbed_weights)
        values = raw if vqc.output_weights is None else raw * vqc.output_weights
        n = obs.shape[0]
        return values[:n], values[n:].detach(), perturbed, directions

    @staticmethod
    def _set_spsa_grad(net: VQCNetwork, losses: th.Tensor, directions: th.Tensor) -> None:
        """SPSA gradient ``mean_k (L(w + eps d_k) - L(w - eps d_k)) / (2 eps) d_k`` into ``weights.grad``."""
        k = directions.shape[0]
        slopes = (losses[:k] - losses[k:]) / (2.0 * net.vqc.spsa_epsilon)
        grad = (slopes[:, None] * directions).mean(dim=0)
        net.vqc.weights.grad = grad.reshape(net.vqc.weights.shape).to(net.vqc.weights.dtype)

    def _td_target(
        self,
        q_values: th.Tensor,
        logits: th.Tensor,
        next_q_online: th.Tensor,
        next_logits: th.Tensor,
        next_q_target: th.Tensor,
        rewards: th.Tensor,
        terminated: th.Tensor,
    ) -> tuple[th.Tensor, th.Tensor]:
        """The fixed TD target of one step and the mask ``A~`` it used (no gradient). With
        ``target_action_state="current"`` (the authors' code) ``a'`` is chosen by Q and G at ``s`` instead of ``s'``."""
        with th.no_grad():
            if self.target_action_state == "current":
                next_q_online, next_logits = q_values.detach(), logits.detach()
            return bcq_target(next_q_online, next_logits, next_q_target, rewards, terminated, self.gamma, self.threshold)

    def _q_loss(self, q_taken: th.Tensor, target: th.Tensor) -> th.Tensor:
        """Q loss over the last dimension (the batch), so that it also scores ``(2K, B)`` perturbed values."""
        if self.loss == "mse":
            return (q_taken - target).square().mean(dim=-1)
        return F.smooth_l1_loss(q_taken, target.expand_as(q_taken), reduction="none").mean(dim=-1)

    def _generator_loss(self, logits: th.Tensor, actions: th.Tensor) -> th.Tensor:
        """Cross-entropy ``-log G(a|s)`` (plus the optional logit L2) over the batch, for ``(..., B, A)`` logits."""
        log_probs = th.log_softmax(logits, dim=-1)
        loss = -log_probs.gather(-1, actions.expand(*logits.shape[:-1])[..., None])[..., 0].mean(dim=-1)
        if self.generator_l2 > 0:
            loss = loss + self.generator_l2 * logits.square().mean(dim=(-1, -2))
        return loss

    def _q_loss_grad(self, q_taken: th.Tensor, target: th.Tensor, onehot: th.Tensor) -> th.Tensor:
        """Gradient of :meth:`_q_loss` with respect to the Q-values ``(B, A)`` (non-zero at the taken actions, given
        as ``onehot``)."""
        diff = q_taken - target
        scale = diff * (2.0 / diff.shape[0]) if self.loss == "mse" else diff.clamp(-1.0, 1.0) / diff.shape[0]
        return onehot * scale[:, None]

    def _generator_loss_grad(self, logits: th.Tensor, onehot: th.Tensor) -> th.Tensor:
        """Gradient of :meth:`_generator_loss` with respect to ``logits`` ``(B, A)``: ``(softmax - onehot) / B``
        plus the logit L2's ``2 l2 logits / (B A)``."""
        grad = (th.softmax(logits, dim=-1) - onehot).div_(logits.shape[0])
        if self.generator_l2 > 0:
            grad = grad + (2.0 * self.generator_l2 / logits.numel()) * logits
        return grad

    def _uses_analytic_backward(self) -> bool:
        policy = self.policy
        return self._analytic_mlp_backward and all(
            isinstance(net, MlpNetwork) and net.has_analytic_backward for net in (policy.q_net, policy.generator)
        )

    def _train_step_analytic(self, batch_size: int) -> tuple[th.Tensor, th.Tensor, th.Tensor, th.Tensor, th.Tensor]:
        """One gradient step of an MLP policy with the gradients set by hand (:meth:`MlpNetwork.backward_from`): the
        same update as the autograd path of :meth:`train`, in about 0.75x its time at batch 32. ``Q(s)`` and
        ``Q(s')`` (and ``G(s)``, ``G(s')``) are one forward of ``2B`` rows; the backward uses the first ``B``."""
        policy = self.policy
        obs, actions, rewards, next_obs, terminated = self._sample(batch_size)
        with th.no_grad():
            both = policy.features(th.cat([obs, next_obs], dim=0))
            n = actions.shape[0]
            q_both, q_inputs = policy.q_net.forward_cached(both)
            g_both, g_inputs = policy.generator.forward_cached(both)
            q_values, logits = q_both[:n], g_both[:n]
            next_q_target = policy.q_net_target.forward_cached(both[n:])[0]
            target, mask = self._td_target(q_values, logits, q_both[n:], g_both[n:], next_q_target, rewards, terminated)
            q_taken = q_values.gather(1, actions[:, None])[:, 0]
            onehot = F.one_hot(actions, q_values.shape[1]).to(q_values.dtype)
            policy.q_net.backward_from(q_inputs, self._q_loss_grad(q_taken, target, onehot))
            policy.generator.backward_from(g_inputs, self._generator_loss_grad(logits, onehot))
        self._optimizer_step()
        return q_taken, target, logits, actions, mask

    def _optimizer_step(self) -> None:
        """``policy.optimizer.step()``, through :class:`~sb3_bcqq.optim.FusedAdamStep` (the same update, without most
        of ``Adam.step``'s Python overhead)."""
        stepper = self.__dict__.get("_fused_step")
        if stepper is None or stepper.optimizer is not self.policy.optimizer:
            stepper = self._fused_step = FusedAdamStep(self.policy.optimizer)
        stepper.step()

    def _step_kind(self) -> str:
        """``"analytic"``, ``"joint"`` or ``"autograd"``: the path of :meth:`train`. The structural checks (network
        types, circuits, fitted scalings: 15-80 us) run once per :meth:`learn` call; the VQCs' estimator settings, which
        a callback may change (``set_estimates``), at every step."""
        if self._step_kind_cache is None:
            self._step_kind_cache = (
                "analytic" if self._uses_analytic_backward() else "joint" if self._uses_joint_vqc() else "autograd"
            )
        policy = self.policy
        nets = (policy.q_net, policy.generator, policy.q_net_target)
        if self._step_kind_cache == "joint" and not all(net.vqc.exact_backprop for net in nets):
            return "autograd"
        return self._step_kind_cache

    def _uses_joint_vqc(self) -> bool:
        """Whether the Q-network, generator and target network are VQCs that one kernel call can evaluate together
        (:meth:`VQCNetwork.joins`): the default VQC policy."""
        q, g, target = self.policy.q_net, self.policy.generator, self.policy.q_net_target
        return all(isinstance(n, VQCNetwork) for n in (q, g, target)) and q.joins(g) and q.joins(target)

    def _joint_vqc_values(self, obs: th.Tensor, next_obs: th.Tensor) -> tuple[th.Tensor, ...]:
        """``Q(s)``, ``Q(s')``, ``G(s)``, ``G(s')`` and ``Q_target(s')`` from one kernel call on the ``2B`` rows."""
        policy, n = self.policy, obs.shape[0]
        both = th.cat([obs, next_obs], dim=0)
        nets = (policy.q_net, policy.generator, policy.q_net_target)
        q_all, g_all, target_all = joint_forward([net.vqc for net in nets], policy.q_net.scaling(both))
        return q_all[:n], q_all[n:].detach(), g_all[:n], g_all[n:].detach(), target_all[n:].detach()

    def _train_step_autograd(
        self, batch_size: int, joint: bool = False
    ) -> tuple[th.Tensor, th.Tensor, th.Tensor, th.Tensor, th.Tensor]:
        """One gradient step by autograd (VQC and other networks), with loss-level SPSA for ``"spsa"`` VQCs; ``joint``
        evaluates the three VQCs in one kernel call (:meth:`_uses_joint_vqc`)."""
        policy = self.policy
        q_spsa, g_spsa = self._uses_spsa(policy.q_net), self._uses_spsa(policy.generator)
        obs, actions, rewards, next_obs, terminated = self._sample(batch_size)
        obs, next_obs = policy.features(obs), policy.features(next_obs)
        if joint:
            q_values, next_q_online, logits, next_logits, next_q_target = self._joint_vqc_values(obs, next_obs)
        else:
            if q_spsa:
                q_values, next_q_online, q_perturbed, q_dirs = self._spsa_forward(policy.q_net, obs, next_obs)
            else:
                q_values, next_q_online = self._with_next(policy.q_net, obs, next_obs)
            if g_spsa:
                logits, next_logits, g_perturbed, g_dirs = self._spsa_forward(policy.generator, obs, next_obs)
            else:
                logits, next_logits = self._with_next(policy.generator, obs, next_obs)
            with th.no_grad():
                next_q_target = policy.q_net_target(next_obs)
        target, mask = self._td_target(q_values, logits, next_q_online, next_logits, next_q_target, rewards, terminated)
        q_taken = q_values.gather(1, actions[:, None])[:, 0]
        q_loss = self._q_loss(q_taken, target)
        generator_loss = self._generator_loss(logits, actions)
        policy.optimizer.zero_grad(set_to_none=True)
        (q_loss + generator_loss).backward()
        if q_spsa:
            index = actions[None, :, None].expand(q_perturbed.shape[0], -1, 1)
            self._set_spsa_grad(policy.q_net, self._q_loss(q_perturbed.gather(2, index)[..., 0], target), q_dirs)
        if g_spsa:
            self._set_spsa_grad(policy.generator, self._generator_loss(g_perturbed, actions), g_dirs)
        self._optimizer_step()
        return q_taken.detach(), target, logits.detach(), actions, mask

    def train(self, gradient_steps: int, batch_size: int = 32) -> None:
        """Gradient steps on mini-batches of the buffer.

        Backprop and parameter-shift networks get the exact gradient of ``q_loss + generator_loss`` by autograd; MLP
        policies (ReLU or Tanh) get the same gradient computed by hand, which is faster (``_analytic_mlp_backward``).
        An ``"spsa"`` VQC gets a loss-level SPSA estimate instead: its circuit angles (Ry/Rz weights, never the output
        weights) are perturbed along ``K`` fresh Rademacher directions, ``w +- eps d_k``, and its own loss term (the TD
        loss for the Q-network, the cross-entropy for the generator) is evaluated on the same mini-batch for all
        ``2K`` perturbations in one batched call. The TD target ``y`` is computed once per step from the unperturbed
        online networks and the target network, and held fixed across the perturbations. The output weights get their
        exact gradient (cheap: the loss is quadratic in them). The two losses share no parameters, so scoring each
        network by its own term is SPSA on the sum with the other term's zero-mean noise left out.

        The ``train/*`` values of the last step are recorded when the logs are dumped (see :meth:`_record_train_stats`).
        """
        if not self.policy.training:
            self.policy.set_training_mode(True)
        self._update_learning_rate(self.policy.optimizer)
        kind = self._step_kind()
        for _ in range(gradient_steps):
            self._last_batch = (
                self._train_step_analytic(batch_size)
                if kind == "analytic"
                else self._train_step_autograd(batch_size, joint=kind == "joint")
            )
        self._n_updates += gradient_steps
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")

    def _record_train_stats(self) -> None:
        """Record the last gradient step's ``train/q_loss``, ``train/generator_loss``, ``train/q_mean`` and
        ``train/allowed_actions`` (mean size of ``A~(s')`` on the batch). Called when the logs are dumped and at the
        end of :meth:`learn`, not at every step: computing and reading four values costs about 5% of an MLP step."""
        if self._last_batch is None:
            return
        q_taken, target, logits, actions, mask = self._last_batch
        with th.no_grad():
            self.logger.record("train/q_loss", self._q_loss(q_taken, target).item())
            self.logger.record("train/generator_loss", self._generator_loss(logits, actions).item())
        self.logger.record("train/q_mean", q_taken.mean().item())
        self.logger.record("train/allowed_actions", mask.sum(dim=1, dtype=th.float32).mean().item())
        self._last_batch = None

    def dump_logs(self) -> None:
        self._record_train_stats()
        super().dump_logs()

    def _on_step(self) -> None:
        """Target update after each gradient step: polyak with ``tau`` (a hard copy for ``tau=1``). Buffers (fitted
        angle scalings) are not copied: they are fitted identically on both networks and never change in training."""
        if self.num_timesteps % self.target_update_interval == 0:
            with th.no_grad():
                target, online = self._target_pairs
                if self.tau >= 1.0:
                    th._foreach_copy_(target, online)
                else:
                    th._foreach_lerp_(target, online, self.tau)

    def learn(
        self: SelfBCQQ,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 1000,
        tb_log_name: str = "BCQQ",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfBCQQ:
        """Run ``total_timesteps`` gradient steps on the replay buffer (one callback ``on_step`` per step).

        :param total_timesteps: number of gradient steps
        :param callback: callback(s) called after every gradient step
        :param log_interval: dump the logs every this many gradient steps (0: never)
        :param tb_log_name: name of the run for tensorboard
        :param reset_num_timesteps: whether to reset the step counter (``False`` continues a previous run)
        :param progress_bar: display a progress bar (tqdm and rich)
        """
        self._setup_data()
        if self.flush_denormal:
            th.set_flush_denormal(True)
        try:
            return self._learn(total_timesteps, callback, log_interval, tb_log_name, reset_num_timesteps, progress_bar)
        finally:
            if self.flush_denormal:
                th.set_flush_denormal(False)

    def _learn(self, total_timesteps, callback, log_interval, tb_log_name, reset_num_timesteps, progress_bar):
        total_timesteps, callback = self._setup_learn(
            total_timesteps, callback, reset_num_timesteps, tb_log_name, progress_bar
        )
        callback.on_training_start(locals(), globals())
        while self.num_timesteps < total_timesteps:
            self.train(gradient_steps=1, batch_size=self.batch_size)
            self.num_timesteps += 1
            self._update_current_progress_remaining(self.num_timesteps, total_timesteps)
            self._on_step()
            callback.update_locals(locals())
            if not callback.on_step():
                break
            if log_interval and self.num_timesteps % log_interval == 0:
                self.dump_logs()
        self._record_train_stats()
        callback.on_training_end()
        return self

    # ------------------------------------------------------------------ save / load
    def _excluded_save_params(self) -> list[str]:
        return [
            *super()._excluded_save_params(),
            "q_net",
            "q_net_target",
            "generator",
            "_data",
            "_target_pairs",
            "_spsa_generator",
            "_frozen_directions",
            "_last_batch",
            "_step_kind_cache",
            "_fused_step",
        ]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        return ["policy", "policy.optimizer"], []
