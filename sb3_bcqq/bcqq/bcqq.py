"""BCQQ: discrete batch-constrained Q-learning (BCQ) on a fixed dataset, with MLP or VQC function approximators."""

from __future__ import annotations

import io
import itertools
import pathlib
import time
import warnings
from collections import deque
from typing import Any, ClassVar, TypeVar, cast

import gymnasium as gym
import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common import utils
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback, StopTrainingOnMaxEpisodes
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv

from sb3_bcqq.bcqq.losses import Q_LOSSES, bcq_target, generator_loss, q_loss
from sb3_bcqq.bcqq.policies import BCQQPolicy, BCQValues, MlpPolicy, VQCPolicy
from sb3_bcqq.bcqq.steps import GradientStep, StepResult, make_gradient_step
from sb3_bcqq.common.envs import env_kwargs_for, made_with, make_env
from sb3_bcqq.common.models import LEGACY_POLICY_MODULES, algorithm_of, policy_module, saved_data
from sb3_bcqq.common.optim import FusedAdamStep
from sb3_bcqq.common.seeds import is_count, is_number, is_seed
from sb3_bcqq.common.spaces import check_spaces
from sb3_bcqq.data.buffers import (
    PackedTransitions,
    RowSampler,
    TransitionBatch,
    check_matching_spaces,
    check_replay_buffer,
    env_id_of,
    env_kwargs_of,
    validate_buffer,
)

SelfBCQQ = TypeVar("SelfBCQQ", bound="BCQQ")

TARGET_ACTION_STATES = ("next", "current")
_EXTRA = "pip install 'sb3-bcqq[extra]' (or: pip install tqdm rich tensorboard)"


class _OfflineEnv(gym.Env):
    """Stands in for an environment when BCQQ has none: it carries the spaces, and refuses to be run."""

    def __init__(self, observation_space: spaces.Space, action_space: spaces.Space):
        self.observation_space = observation_space
        self.action_space = action_space

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        raise RuntimeError("BCQQ trains offline and has no environment; pass env= (or eval_env= to a callback) to run one")

    def step(self, action):
        raise RuntimeError("BCQQ trains offline and has no environment; pass env= (or eval_env= to a callback) to run one")


def _env_id(env: Any) -> str | None:
    """The gymnasium id of an env or the first env of a vec env, if it has one."""
    if isinstance(env, VecEnv):
        specs = env.get_attr("spec")
        spec = specs[0] if specs else None
    else:
        spec = getattr(env, "spec", None)
    return getattr(spec, "id", None)


def _env_kwargs(env: Any, replay_buffer: ReplayBuffer | None) -> dict[str, Any]:
    """The keyword arguments an env (the first of a vec env) was made with, else those the buffer records."""
    if isinstance(env, VecEnv):
        specs = env.get_attr("spec")
        env = specs[0] if specs else None
    return made_with(env) if env is not None else env_kwargs_of(replay_buffer)


def _pickled_class_name(serialized: str) -> str | None:
    """The name of the class a cloudpickled class reference (SB3's ``:serialized:`` field) points to, read from the
    pickle's opcodes without importing it (its module may no longer exist)."""
    import base64
    import pickletools

    try:
        strings = [arg for op, arg, _ in pickletools.genops(base64.b64decode(serialized)) if isinstance(arg, str)]
    except Exception:
        return None
    for module, name in itertools.pairwise(strings):
        if module.startswith("sb3_bcqq") and name.isidentifier():
            return name
    return None


def _callbacks_in(callback: Any) -> list[Any]:
    """A callback and every callback it holds (``CallbackList``, ``EventCallback`` children such as an
    ``EvalCallback``'s ``callback_on_new_best`` and ``callback_after_eval``), or the callbacks of a list."""
    if isinstance(callback, (list, tuple)):
        return [inner for item in callback for inner in _callbacks_in(item)]
    if not isinstance(callback, BaseCallback):
        return []
    held = [*getattr(callback, "callbacks", []), getattr(callback, "callback", None)]
    held += [getattr(callback, "callback_on_new_best", None)]
    return [callback, *(inner for item in held if item is not None for inner in _callbacks_in(item))]


def _check_callbacks(callback: MaybeCallback) -> None:
    """Raise ``ValueError`` for a callback that counts episodes of the training env: BCQQ runs none."""
    for item in _callbacks_in(callback):
        if isinstance(item, StopTrainingOnMaxEpisodes):
            raise ValueError(
                "StopTrainingOnMaxEpisodes counts the episodes of the training env, and BCQQ trains offline and plays "
                "none; give the gradient steps as total_timesteps, or stop on evaluations (EvalCallback with "
                "StopTrainingOnRewardThreshold or StopTrainingOnNoModelImprovement)"
            )


class BCQQ(OffPolicyAlgorithm):
    """Batch-Constrained (quantum) Q-learning: discrete BCQ trained on a fixed replay buffer, never touching an env.

    BCQQ paper: https://arxiv.org/abs/2305.00905 (Periyasamy et al., cyclic data re-uploading VQCs);
    discrete BCQ: https://arxiv.org/abs/1910.01708 (Fujimoto et al. 2019).

    Each gradient step samples a mini-batch ``(s, a, r, s')`` and minimises
    ``(r + gamma (1 - terminated) Q_theta'(s', a') - Q_theta(s, a))^2`` with the Double-DQN action
    ``a' = argmax_{a in A~(s')} Q_theta(s', a)`` over the batch-constrained actions
    ``A~(s) = {a : G(a|s) / max_b G(b|s) > threshold}``, plus the generator's cross-entropy ``-log G(a|s)``.
    ``total_timesteps`` of :meth:`learn` counts gradient steps.

    :param policy: ``"MlpPolicy"``, ``"VQCPolicy"`` or a :class:`~sb3_bcqq.bcqq.policies.BCQQPolicy` subclass
    :param env: an environment (used for its spaces and by evaluation callbacks only) or ``None`` when
        ``replay_buffer`` is given
    :param replay_buffer: the dataset, an SB3 ``ReplayBuffer`` (the adapters of :mod:`sb3_bcqq.data` make one from
        arrays, ``.npz`` files, Minari and d3rlpy datasets); never altered
    :param learning_rate: learning rate (> 0), constant or a schedule of the remaining progress
    :param batch_size: mini-batch size (sampled with replacement: buffers smaller than a batch are fine)
    :param gamma: discount factor in [0, 1]
    :param threshold: BCQ threshold tau in [0, 1]; 0 gives plain Double-DQN, 1 keeps only the generator's argmax
    :param tau: target update coefficient (1 = hard copy)
    :param target_update_interval: update the target every this many gradient steps
    :param loss: Q loss, ``"mse"`` (the paper) or ``"huber"``
    :param generator_l2: weight of the L2 penalty ``mean(logits^2)`` on the generator's logits (Fujimoto: 0.01)
    :param target_action_state: ``"next"`` (BCQ: ``a'`` is chosen at ``s'``) or ``"current"`` (the paper's authors'
        code chooses ``a'`` with Q and G at ``s`` and scores it with the target at ``s'``)
    :param spsa_fixed_directions: ``True`` draws the SPSA directions once and reuses them at every step, as the paper's
        authors' code did by accident (for the reproduction study only)
    :param fast_paths: use the faster equivalents of the plain training step: the hand-written MLP backward, one
        kernel call for the three VQCs of a VQC policy, and the fused Adam step without ``Adam.step``'s bookkeeping.
        ``False`` trains every policy through autograd and ``optimizer.step()`` (the same updates, to round-off)
    :param flush_denormal: flush subnormal floats to zero during :meth:`learn` (restored to torch's default, off,
        afterwards): Adam's moment estimates of parameters whose gradient is exactly zero (dead ReLU units) decay into
        subnormal numbers, which are slow on most CPUs
    :param env_id: the gymnasium id of the environment the data comes from, recorded with the model (default: the id
        of ``env``, else the ``env_id`` that :mod:`sb3_bcqq.data` attaches to the buffers it makes)
    :param env_kwargs: the keyword arguments of that environment (rl-zoo's ``env_kwargs``, e.g.
        ``{"sutton_barto_reward": True}``), recorded with the model as ``model.env_kwargs`` and used where ``env`` is
        an id (default: those ``env`` was made with, else those the buffer records; ``{}``: the registered ones)
    :param tensorboard_log: the log location for tensorboard (if None, no logging)
    :param policy_kwargs: additional arguments to be passed to the policy on creation
    :param verbose: verbosity level: 0 no output, 1 info messages, 2 debug messages
    :param seed: seed for the pseudo random generators (network initialisation, mini-batch sampling, SPSA directions)
    :param device: device (cpu, cuda, ...) on which the code should be run
    :param _init_setup_model: whether or not to build the network at the creation of the instance
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"MlpPolicy": MlpPolicy, "VQCPolicy": VQCPolicy}
    policy: BCQQPolicy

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
        target_action_state: str = "next",
        spsa_fixed_directions: bool = False,
        fast_paths: bool = True,
        flush_denormal: bool = True,
        env_id: str | None = None,
        env_kwargs: dict[str, Any] | None = None,
        tensorboard_log: str | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        _init_setup_model: bool = True,
    ):
        self._check_settings(
            learning_rate, batch_size, gamma, threshold, tau, target_update_interval, loss, target_action_state, seed
        )
        check_replay_buffer(replay_buffer)
        if policy_kwargs and "threshold" in policy_kwargs:  # the policy's threshold is set from the algorithm's
            raise ValueError(
                f"threshold is an argument of BCQQ: BCQQ(..., threshold={policy_kwargs['threshold']!r}), not "
                "policy_kwargs (the policy takes it from there)"
            )
        given_kwargs = None if env_kwargs is None else env_kwargs_for(env, env_kwargs)
        if isinstance(env, str):
            env = make_env(env, given_kwargs)
        if env is not None:
            check_spaces(env.observation_space, env.action_space)
            if replay_buffer is not None:
                check_matching_spaces(replay_buffer, env.observation_space, env.action_space, owner="env")
        self.env_id = env_id or _env_id(env) or env_id_of(replay_buffer)
        self.env_kwargs = given_kwargs if given_kwargs is not None else _env_kwargs(env, replay_buffer)
        super().__init__(
            policy,
            env,  # type: ignore[arg-type]  # None: offline, the spaces come from the buffer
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
            seed=None if seed is None else int(seed),  # a numpy integer as Python's random.seed takes it
            sde_support=False,
            supported_action_spaces=(spaces.Discrete,),
            support_multi_env=True,
        )
        self.threshold = float(threshold)
        self.target_update_interval = int(target_update_interval)
        self.loss = loss
        self.generator_l2 = float(generator_l2)
        self.target_action_state = target_action_state
        self.spsa_fixed_directions = bool(spsa_fixed_directions)
        self.fast_paths = bool(fast_paths)
        self.flush_denormal = bool(flush_denormal)
        self._spsa_generator: th.Generator | None = None
        self._spsa_generator_state: np.ndarray | None = None  # written by save, read back by _setup_model
        self._torch_rng_state: np.ndarray | None = None  # written by save where VQCs sample shots, restored by load
        self._frozen_directions: dict = {}
        self._last_step: StepResult | None = None  # the last step's values, for the logs
        self._fused_step: FusedAdamStep | None = None
        self._gradient_step: GradientStep | None = None
        self._dataset: PackedTransitions | None = None
        self._sampler: RowSampler | None = None  # mini-batch rows from _rng, drawn in chunks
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
        if _init_setup_model and replay_buffer is not None and replay_buffer.size() > 0:
            self.policy.prepare(validate_buffer(replay_buffer, self.observation_space, self.action_space)["obs"])

    def _get_policy_from_name(self, policy_name: str) -> type[BasePolicy]:
        """SB3's lookup of a policy alias, with the known names in the error."""
        if policy_name not in self.policy_aliases:
            raise ValueError(
                f"Policy {policy_name!r} unknown: BCQQ's policies are {', '.join(map(repr, self.policy_aliases))} "
                "(or a BCQQPolicy subclass); for image observations, reduce them to features first"
            )
        return self.policy_aliases[policy_name]

    @classmethod
    def arguments(cls) -> dict[str, Any]:
        """The constructor's arguments and their defaults (``inspect.Parameter.empty`` where there is none): what the
        command line, experiment specs and the policy's option check read settings against."""
        import inspect

        return {k: p.default for k, p in inspect.signature(cls.__init__).parameters.items() if k != "self"}

    @classmethod
    def check_arguments(cls, **kwargs: Any) -> None:
        """Refuse keyword arguments of ``BCQQ(...)`` outside their range, naming them, without building anything
        (what the constructor checks first; arguments left out take their defaults). E.g. an experiment spec's agents
        are checked so before any trial starts."""
        import inspect

        values = {**cls.arguments(), **kwargs}
        cls._check_settings(**{k: values[k] for k in inspect.signature(cls._check_settings).parameters})

    @staticmethod
    def _check_settings(
        learning_rate: Any,
        batch_size: int,
        gamma: float,
        threshold: float,
        tau: float,
        target_update_interval: int,
        loss: str,
        target_action_state: str,
        seed: int | None = None,
    ) -> None:
        """Refuse settings of the wrong type or outside their range, naming the setting."""
        rate = learning_rate(1.0) if callable(learning_rate) else learning_rate
        if not is_number(rate) or not rate > 0:
            raise ValueError(f"learning_rate must be > 0 (or a schedule whose value is > 0), got {learning_rate!r}")
        for name, value, low_open in (("gamma", gamma, False), ("threshold", threshold, False), ("tau", tau, True)):
            if not is_number(value) or not (0.0 < value <= 1.0 if low_open else 0.0 <= value <= 1.0):
                raise ValueError(f"{name} must lie in {'(0' if low_open else '[0'}, 1], got {value!r}")
        for name, value in (("batch_size", batch_size), ("target_update_interval", target_update_interval)):
            if not is_count(value):
                raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
        if loss not in Q_LOSSES:
            raise ValueError(f"loss must be one of {Q_LOSSES}, got {loss!r}")
        if target_action_state not in TARGET_ACTION_STATES:
            raise ValueError(f"target_action_state must be one of {TARGET_ACTION_STATES}, got {target_action_state!r}")
        if seed is not None and not is_seed(seed, below=2**32):
            raise ValueError(f"seed must be an integer in [0, 2**32) or None, got {seed!r}")

    def _setup_model(self) -> None:
        self._setup_lr_schedule()
        self.set_random_seed(self.seed)
        if issubclass(self.policy_class, BCQQPolicy):
            self.policy_class.check_option_names(self.policy_kwargs)
        policy = self.policy_class(self.observation_space, self.action_space, self.lr_schedule, **self.policy_kwargs)
        self.policy = cast(BCQQPolicy, policy.to(self.device))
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
            if self._spsa_generator_state is not None:  # a loaded model continues the saved stream
                self._spsa_generator.set_state(th.as_tensor(self._spsa_generator_state, dtype=th.uint8))
        self._convert_train_freq()

    @property
    def spsa_generator(self) -> th.Generator | None:
        """The random generator of the SPSA directions (seeded by ``seed``; its state is saved with the model)."""
        return self._spsa_generator

    def _create_aliases(self) -> None:
        self.q_net = self.policy.q_net
        self.q_net_target = self.policy.q_net_target
        self.generator = self.policy.generator
        self._target_pairs: tuple[list[th.Tensor], list[th.Tensor]] = (
            list(self.q_net_target.parameters()),
            list(self.q_net.parameters()),
        )

    # ------------------------------------------------------------------ data
    def _setup_data(self) -> None:
        """Validate the buffer, keep its transitions as packed tensors for sampling (the buffer is left untouched), let
        the policy fit its angle scalings, and choose the gradient strategy of this :meth:`learn` call."""
        data = validate_buffer(self.replay_buffer, self.observation_space, self.action_space)
        self._sync_sampling()
        self._dataset = PackedTransitions(data, self.device)
        self.policy.prepare(data["obs"])
        self._gradient_step = make_gradient_step(
            self.policy,
            fast_paths=self.fast_paths,
            loss=self.loss,
            generator_l2=self.generator_l2,
            spsa_generator=self._spsa_generator,
            frozen_directions=self._frozen_directions,
            fixed_directions=self.spsa_fixed_directions,
        )
        self._fused_step = FusedAdamStep(self.policy.optimizer) if self.fast_paths else None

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
        if progress_bar:
            for module in ("tqdm", "rich"):
                try:
                    __import__(module)
                except ImportError as err:
                    raise ImportError(f"progress_bar=True needs tqdm and rich: {_EXTRA}") from err
        if self.tensorboard_log is not None:
            try:
                __import__("tensorboard")
            except ImportError as err:
                raise ImportError(f"tensorboard_log needs the tensorboard package: {_EXTRA}") from err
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

    def _td_target(self, values: BCQValues, rewards: th.Tensor, terminated: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """The fixed TD target of one step and the allowed actions it used. With ``target_action_state="current"``
        (the authors' code) ``a'`` is chosen by Q and G at ``s`` instead of ``s'``."""
        if self.target_action_state == "current":
            online, logits = values.q_values.detach(), values.logits.detach()
        else:
            online, logits = values.next_q_values, values.next_logits
        return bcq_target(online, logits, values.next_q_target, rewards, terminated, self.gamma, self.threshold)

    def train(self, gradient_steps: int, batch_size: int = 32) -> None:
        """Gradient steps on mini-batches drawn from the buffer (:meth:`train_on_batch`). The ``train/*`` values of the
        last step are recorded when the logs are dumped (:meth:`_record_train_stats`)."""
        if self._dataset is None:
            self._setup_data()
        assert self._dataset is not None
        if not self.policy.training:
            self.policy.set_training_mode(True)
        self._update_learning_rate(self.policy.optimizer)
        if self._sampler is None or self._sampler.batch_size != batch_size:
            self._sync_sampling()
            assert self._rng is not None
            self._sampler = RowSampler(self._rng, len(self._dataset), batch_size)
        for _ in range(gradient_steps):
            self._last_step = self.train_on_batch(self._dataset.rows(self._sampler.next()))
        self._n_updates += gradient_steps
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")

    def train_on_batch(self, batch: TransitionBatch) -> StepResult:
        """One gradient step on a given mini-batch, in the shape of SB3's ``DQN.train``: the networks' values, the
        target under ``no_grad``, the losses' gradient (by the strategy that
        :func:`~sb3_bcqq.bcqq.steps.make_gradient_step` chose for this :meth:`learn` call), an optimizer step. No
        target update and no logging (:meth:`learn` does those). Returns what the step computed.

        :param batch: the transitions (:class:`~sb3_bcqq.data.buffers.TransitionBatch`, e.g. from
            :meth:`~sb3_bcqq.data.buffers.PackedTransitions.sample`)
        """
        if self._gradient_step is None:
            self._setup_data()
        assert self._gradient_step is not None
        step = self._gradient_step
        values = step.evaluate(batch.observations, batch.next_observations)
        with th.no_grad():
            target, allowed = self._td_target(values, batch.rewards, batch.terminated)
        step.backward(values, batch.actions, target)
        if self._fused_step is not None:
            self._fused_step.step()
        else:
            self.policy.optimizer.step()
        return StepResult(values.q_values.detach(), values.logits.detach(), batch.actions, target, allowed)

    def _record_train_stats(self) -> None:
        """Record the last gradient step's ``train/q_loss``, ``train/generator_loss``, ``train/q_mean`` and
        ``train/allowed_actions`` (mean size of ``A~(s')`` on the batch). Called when the logs are dumped, not at every
        step: computing and reading four values costs a noticeable part of a small network's step."""
        if self._last_step is None:
            return
        q_values, logits, actions, target, allowed = self._last_step
        with th.no_grad():
            q_taken = q_values.gather(1, actions[:, None])[:, 0]
            self.logger.record("train/q_loss", q_loss(q_taken, target, self.loss).item())
            self.logger.record("train/generator_loss", generator_loss(logits, actions, self.generator_l2).item())
        self.logger.record("train/q_mean", q_taken.mean().item())
        self.logger.record("train/allowed_actions", allowed.sum(dim=1, dtype=th.float32).mean().item())
        self._last_step = None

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
        :param log_interval: dump the logs every this many gradient steps (0: only at the end); the last step of
            every call is always dumped
        :param tb_log_name: name of the run for tensorboard
        :param reset_num_timesteps: whether to reset the step counter (``False`` continues a previous run)
        :param progress_bar: display a progress bar (tqdm and rich)
        """
        if not is_number(total_timesteps) or not float(total_timesteps).is_integer() or total_timesteps < 0:
            raise ValueError(f"total_timesteps must be a whole number of gradient steps >= 0, got {total_timesteps!r}")
        total_timesteps = int(total_timesteps)  # 1e4 as SB3 takes it
        if not (is_seed(log_interval) or log_interval is None):
            raise ValueError(f"log_interval must be an integer >= 0 (0: log at the end only), got {log_interval!r}")
        _check_callbacks(callback)
        self._setup_data()
        if self.flush_denormal:
            th.set_flush_denormal(True)
        try:
            return self._learn(total_timesteps, callback, log_interval, tb_log_name, reset_num_timesteps, progress_bar)
        finally:
            self._sync_sampling()
            if self.flush_denormal:
                th.set_flush_denormal(False)

    def _sync_sampling(self) -> None:
        """Leave ``_rng`` exactly where drawing every mini-batch so far on its own would have left it (the sampler
        draws them in chunks): before saving, pickling, and at the end of :meth:`learn`."""
        if self._sampler is not None:
            self._sampler.sync()
            self._sampler = None

    def __getstate__(self) -> dict[str, Any]:
        self._sync_sampling()
        return self.__dict__.copy()

    def _learn(
        self: SelfBCQQ,
        total_timesteps: int,
        callback: MaybeCallback,
        log_interval: int,
        tb_log_name: str,
        reset_num_timesteps: bool,
        progress_bar: bool,
    ) -> SelfBCQQ:
        total_timesteps, callback = self._setup_learn(
            total_timesteps, callback, reset_num_timesteps, tb_log_name, progress_bar
        )
        assert isinstance(callback, BaseCallback)
        callback.on_training_start(locals(), globals())
        dumped_at = -1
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
                dumped_at = self.num_timesteps
        if dumped_at != self.num_timesteps and self.num_timesteps > self._num_timesteps_at_start:
            self.dump_logs()  # the last step of every call reaches stdout and tensorboard
        callback.on_training_end()
        return self

    def set_env(self, env: GymEnv | str, force_reset: bool = True) -> None:
        """SB3's ``set_env`` (the env of evaluation callbacks; training never steps it); an env id is made first, as
        ``BCQQ(policy, env)`` does (with the model's ``env_kwargs`` where it is the model's ``env_id``)."""
        if isinstance(env, str):
            env = make_env(env, self.env_kwargs if env == self.env_id else None)
        super().set_env(env, force_reset=force_reset)

    # ------------------------------------------------------------------ save / load
    def _excluded_save_params(self) -> list[str]:
        return [
            *super()._excluded_save_params(),
            "q_net",
            "q_net_target",
            "generator",
            "_dataset",
            "_sampler",
            "_target_pairs",
            "_spsa_generator",
            "_last_step",
            "_gradient_step",
            "_fused_step",
        ]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        return ["policy", "policy.optimizer"], []

    def save(
        self,
        path: str | pathlib.Path | io.BufferedIOBase,
        exclude: Any = None,
        include: Any = None,
    ) -> None:
        """Save the model (SB3's ``.zip``), with the SPSA generator's state and, where VQCs sample shots, the state of
        torch's random stream they draw from (:meth:`load` restores it), so that a loaded model continues the same
        random streams. The dataset is not saved (``save_replay_buffer`` does that)."""
        self._sync_sampling()
        unsaved = self.policy.unsaved_estimates()
        if unsaved:
            warnings.warn(unsaved[0].upper() + unsaved[1:], stacklevel=2)
        if self._spsa_generator is not None:
            self._spsa_generator_state = self._spsa_generator.get_state().numpy()
        self._torch_rng_state = th.random.get_rng_state().numpy() if self.policy.samples_shots else None
        super().save(path, exclude=exclude, include=include)

    @staticmethod
    def _legacy_objects(path: Any, module: str, custom: dict[str, Any]) -> dict[str, Any]:
        """The policy class of a zip saved by sb3-bcqq 0.1 (policies in ``sb3_bcqq.policies``), and that version's
        default angle scaling (``"arctan"``) for its VQC policies, so that the rebuilt networks are the saved ones."""
        import importlib
        import json

        from stable_baselines3.common.save_util import json_to_data

        raw = saved_data(path)
        name = _pickled_class_name(raw["policy_class"].get(":serialized:", "")) or "BCQQPolicy"
        policy_class = getattr(importlib.import_module(LEGACY_POLICY_MODULES[module]), name)
        data = json_to_data(json.dumps(raw), custom_objects={"policy_class": policy_class, **custom})
        out: dict[str, Any] = {"policy_class": policy_class}
        policy_kwargs = dict(data.get("policy_kwargs") or {})
        if issubclass(policy_class, VQCPolicy) and "angle_scaling" not in policy_kwargs and "policy_kwargs" not in custom:
            out["policy_kwargs"] = {**policy_kwargs, "angle_scaling": "arctan"}
        return out

    @classmethod
    def load(
        cls: type[SelfBCQQ],
        path: str | pathlib.Path | io.BufferedIOBase,
        env: GymEnv | str | None = None,
        device: th.device | str = "auto",
        custom_objects: dict[str, Any] | None = None,
        print_system_info: bool = False,
        force_reset: bool = True,
        replay_buffer: ReplayBuffer | None = None,
        **kwargs: Any,
    ) -> SelfBCQQ:
        """Load a BCQQ model ``.zip`` (SB3's ``load``); ``replay_buffer`` hands the data back (checked against the
        model's spaces), so that ``learn(..., reset_num_timesteps=False)`` continues the training exactly.

        A zip saved by another algorithm is refused with its name; one saved by sb3-bcqq 0.1 (policies in
        ``sb3_bcqq.policies``) is read with the current classes."""
        found = algorithm_of(path)
        if found != "bcqq":
            raise ValueError(f"{path} holds a {found.upper()} model, not a BCQQ one; load it with that algorithm's load()")
        custom = dict(custom_objects or {})
        module = policy_module(saved_data(path))
        if module in LEGACY_POLICY_MODULES and "policy_class" not in custom:
            custom.update(cls._legacy_objects(path, module, custom))
        if replay_buffer is not None:
            check_replay_buffer(replay_buffer)
        if isinstance(env, str):  # an id, as BCQQ(policy, "CartPole-v1") takes one, with the model's env_kwargs
            saved = saved_data(path)
            env = make_env(env, saved.get("env_kwargs") if env == saved.get("env_id") else None)
        model = super().load(
            path,
            env=env,
            device=device,
            custom_objects=custom or None,
            print_system_info=print_system_info,
            force_reset=force_reset,
            **kwargs,
        )
        if model._torch_rng_state is not None:  # where the saved run's shots left torch's stream (SB3 reseeds it)
            th.random.set_rng_state(th.as_tensor(model._torch_rng_state, dtype=th.uint8))
        if replay_buffer is not None:
            check_matching_spaces(replay_buffer, model.observation_space, model.action_space)
            model.replay_buffer = replay_buffer
        return model
