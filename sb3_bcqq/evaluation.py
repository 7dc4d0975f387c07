"""Seeded evaluation of a policy: the paper's "10 validation environments", once (:func:`evaluate_seeded`) or during
training (:class:`SeededEvalCallback`)."""

from __future__ import annotations

import pathlib
from typing import Any, cast

import gymnasium as gym
import numpy as np
from stable_baselines3.common.callbacks import EvalCallback
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv

from sb3_bcqq.common.actions import action_function, check_action
from sb3_bcqq.common.envs import env_kwargs_for, make_env
from sb3_bcqq.common.seeds import is_count, is_seed
from sb3_bcqq.common.spaces import check_actions_from_zero, check_one_env, spaces_match


def _check_fits(model: Any, env: gym.Env | VecEnv, name: str) -> None:
    """Raise ``ValueError`` unless a model that states its spaces (a BCQQ or SB3 model, a policy) has the env's
    observations and actions; a plain callable is taken as it is."""
    observation_space, action_space = getattr(model, "observation_space", None), getattr(model, "action_space", None)
    if observation_space is None or action_space is None:
        return
    if isinstance(env.action_space, gym.spaces.Discrete):
        check_actions_from_zero(env.action_space)
    if not spaces_match(observation_space, action_space, env.observation_space, env.action_space):
        raise ValueError(
            f"The model's spaces ({observation_space}, {action_space}) do not match the env {name}'s "
            f"({env.observation_space}, {env.action_space}); evaluate it in the env its data came from"
        )


def _evaluation_kwargs(model: Any, env: Any, env_kwargs: dict[str, Any] | None, name: str = "env") -> dict[str, Any]:
    """The keyword arguments an evaluation makes ``env`` with: ``env_kwargs`` where given, else, for the id of the
    env a model's data came from (``model.env_id``), the model's own (``model.env_kwargs``), else none."""
    if env_kwargs is None and isinstance(env, str) and env == getattr(model, "env_id", None):
        return dict(getattr(model, "env_kwargs", None) or {})
    return env_kwargs_for(env, env_kwargs, name)


def _check_seed(seed: Any) -> int:
    """The seed as gymnasium's ``reset`` takes it (a Python int, also for a numpy integer); ``ValueError`` unless it
    is a non-negative integer."""
    if not is_seed(seed):
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    return int(seed)


def evaluate_seeded(
    model: Any,
    env: str | gym.Env = "CartPole-v1",
    n_episodes: int = 10,
    seed: int = 0,
    max_episode_steps: int | None = None,
    env_kwargs: dict[str, Any] | None = None,
) -> np.ndarray:
    """Returns of ``n_episodes`` episodes, episode ``i`` reset with seed ``seed + i``.

    For an environment id the episodes run side by side, one environment each, and a model's ``predict`` gets the
    observations of all running episodes in one call (the result is the same as running them one after another; a
    10-episode CartPole evaluation then costs about one episode's worth of network calls). A given env instance runs
    the episodes one after another.

    :param model: a BCQQ model or policy, anything with SB3's ``predict(obs, deterministic=True)`` or a callable
        ``obs -> action`` (called on one observation at a time): see :func:`~sb3_bcqq.common.actions.action_function`
    :param env: environment or id
    :param n_episodes: number of episodes
    :param seed: seed of the first episode
    :param max_episode_steps: time limit of every episode: an id is made with it, a given env is truncated after that
        many steps as well as by its own limit (``None``: the registered limit, or the env's own)
    :param env_kwargs: the keyword arguments an id is made with (:func:`~sb3_bcqq.common.envs.make_env`); ``None``:
        for the id of the env a BCQQ model's data came from, the arguments that env was made with
        (``model.env_kwargs``), else none; ``{}``: the registered env
    """
    check_one_env(env, "env", "for a VecEnv use SB3's evaluate_policy, or pass the env id")
    kwargs = _evaluation_kwargs(model, env, env_kwargs)
    if not is_count(n_episodes):
        raise ValueError(f"n_episodes must be an integer >= 1, got {n_episodes!r}")
    seed = _check_seed(seed)
    if max_episode_steps is not None and (
        isinstance(max_episode_steps, bool) or int(max_episode_steps) != max_episode_steps or max_episode_steps < 1
    ):
        raise ValueError(f"max_episode_steps must be a positive integer or None, got {max_episode_steps!r}")
    act = action_function(model, batched=True)
    if isinstance(env, str):
        limit: dict[str, Any] = dict(max_episode_steps=int(max_episode_steps)) if max_episode_steps is not None else {}
        envs = [make_env(env, kwargs, **limit) for _ in range(n_episodes)]
        try:
            _check_fits(model, envs[0], env)
            return _run_side_by_side(envs, act, seed)
        finally:
            for e in envs:
                e.close()
    _check_fits(model, env, str(env))
    if max_episode_steps is not None:  # a wrapper of the given env for these episodes only
        env = gym.wrappers.TimeLimit(env, max_episode_steps=int(max_episode_steps))
    return np.array([_run_side_by_side([env], act, seed + i)[0] for i in range(n_episodes)])


def _run_side_by_side(envs: list[gym.Env], act, seed: int) -> np.ndarray:
    """One episode in each env (env ``i`` reset with ``seed + i``), actions for all running episodes in one call."""
    obs = [e.reset(seed=seed + i)[0] for i, e in enumerate(envs)]
    returns = np.zeros(len(envs))
    running = list(range(len(envs)))
    space = envs[0].action_space
    while running:
        actions = act(np.stack([obs[i] for i in running]))
        still = []
        for i, action in zip(running, actions, strict=True):
            obs[i], reward, terminated, truncated, _ = envs[i].step(check_action(int(action), space))
            returns[i] += float(reward)
            if not (terminated or truncated):
                still.append(i)
        running = still
    return returns


def run_until_failure(
    model: Any,
    env: str | gym.Env = "CartPole-v1",
    seed: int = 0,
    max_return: float = 100_000.0,
    max_steps: int | None = 1_000_000,
    env_kwargs: dict[str, Any] | None = None,
) -> tuple[float, int, bool]:
    """The paper's globality test: one episode with the time limit lifted, until the episode terminates (the pole
    falls), the return reaches ``max_return`` or ``max_steps`` steps are taken. Returns ``(return, steps,
    terminated)``.

    :param model: a BCQQ model or policy, anything with ``predict``, or a callable ``obs -> action``
    :param env: environment id (made without its time limit) or an environment (used as it is: lift its limit
        yourself, e.g. ``gym.make(id, max_episode_steps=None).unwrapped``)
    :param seed: reset seed
    :param max_return: cap of the return
    :param max_steps: cap of the episode's length, for envs whose return need not grow (a reward of 0 or less per
        step); ``None``: none (an episode that never terminates then never ends)
    :param env_kwargs: the keyword arguments an id is made with, as in :func:`evaluate_seeded` (``None``: a BCQQ
        model's own for its data's env id)
    """
    check_one_env(env, "env", "pass the env id, or one env without its time limit")
    kwargs = _evaluation_kwargs(model, env, env_kwargs)
    seed = _check_seed(seed)
    if max_steps is not None and not is_count(max_steps):
        raise ValueError(f"max_steps must be an integer >= 1 (or None), got {max_steps!r}")
    own = isinstance(env, str)
    # an id is made without its TimeLimit: a 500-step truncation would end the test early
    environment: gym.Env = make_env(env, kwargs).unwrapped if isinstance(env, str) else env
    act = action_function(model)
    total, steps, terminated = 0.0, 0, False
    try:
        _check_fits(model, environment, str(env))
        obs, _ = environment.reset(seed=seed)
        while total < max_return and (max_steps is None or steps < max_steps):
            obs, reward, terminated, truncated, _ = environment.step(check_action(act(obs), environment.action_space))
            total += float(reward)
            steps += 1
            if terminated or truncated:
                break
    finally:
        if own:
            environment.close()
    return total, steps, bool(terminated)


class _ConsecutiveSeeds(gym.Wrapper):
    """Resets with consecutive seeds: a reset given a seed starts there, each later one without a seed takes the
    next (``seed + 1``, ``seed + 2``, ...), as :func:`evaluate_seeded` resets episode ``i`` with ``seed + i``."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self._next_seed: int | None = None

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> Any:
        if seed is not None:
            self._next_seed = seed
        if self._next_seed is not None:
            seed, self._next_seed = self._next_seed, self._next_seed + 1
        return self.env.reset(seed=seed, options=options)


def _seeded_vec_env(env: gym.Env) -> DummyVecEnv:
    """``env`` monitored, resetting with consecutive seeds, in a one-env ``DummyVecEnv`` (what EvalCallback steps)."""
    return DummyVecEnv([lambda: Monitor(_ConsecutiveSeeds(env))])


class SeededEvalCallback(EvalCallback):
    """SB3's :class:`~stable_baselines3.common.callbacks.EvalCallback` with seeded episodes: every evaluation resets
    its env with the seeds ``seed, seed + 1, ...`` (episode ``i`` with ``seed + i``, the episodes of
    :func:`evaluate_seeded`). Evaluations are then reproducible, compare the same start states all through training
    (so ``callback_on_new_best``, e.g. ``StopTrainingOnRewardThreshold``, stops a seeded run at the same step every
    time), and a run continued from a checkpoint (:meth:`continue_from`) evaluates as the uninterrupted run would.

    :param eval_env: the evaluation env or its id (one env: it is monitored and wrapped in a ``DummyVecEnv``)
    :param seed: reset seed of every evaluation's first episode
    :param env_kwargs: the keyword arguments an id is made with (:func:`~sb3_bcqq.common.envs.make_env`); ``None``:
        for the id of the env the model's data came from, the model's own (``model.env_kwargs``, known once training
        starts), else none; ``{}``: the registered env
    :param kwargs: :class:`~stable_baselines3.common.callbacks.EvalCallback`'s other arguments (``n_eval_episodes``,
        ``eval_freq``, ``log_path``, ``best_model_save_path``, ``callback_on_new_best``, ``deterministic``, ...)
    """

    def __init__(
        self, eval_env: str | gym.Env, seed: int = 0, env_kwargs: dict[str, Any] | None = None, **kwargs: Any
    ) -> None:
        check_one_env(eval_env, "eval_env", "for a VecEnv use SB3's EvalCallback")
        seed = _check_seed(seed)
        self._model_env_id = eval_env if isinstance(eval_env, str) and env_kwargs is None else None
        env_kwargs = env_kwargs_for(eval_env, env_kwargs, "eval_env")
        env = make_env(eval_env, env_kwargs) if isinstance(eval_env, str) else eval_env
        super().__init__(_seeded_vec_env(env), **kwargs)
        if not is_count(self.n_eval_episodes):  # EvalCallback's default or the one given
            raise ValueError(f"n_eval_episodes must be an integer >= 1, got {self.n_eval_episodes!r}")
        self.reset_seed = seed
        self._env_name = getattr(env.spec, "id", None) or str(env)

    def _init_callback(self) -> None:
        own = _evaluation_kwargs(self.model, self._model_env_id, None) if self._model_env_id is not None else {}
        if own:  # the id of the model's data's env, given without arguments: made with the model's
            env = make_env(cast(str, self._model_env_id), own)
            self.eval_env.close()
            self.eval_env = _seeded_vec_env(env)
        _check_fits(self.model, self.eval_env, self._env_name)  # before training, not at the first evaluation
        super()._init_callback()

    def _on_step(self) -> bool:
        if self.eval_freq > 0 and self.n_calls % self.eval_freq == 0:
            self.eval_env.seed(self.reset_seed)  # the evaluation's first reset takes it, the others follow it
        return super()._on_step()

    def continue_from(self, num_timesteps: int) -> None:
        """Take up a run at ``num_timesteps`` steps (a checkpoint's model): evaluate on the same steps as the run
        from its start, and keep the run's earlier evaluations from ``log_path`` (those after ``num_timesteps``
        are evaluated again), with the best mean return among them for ``best_model_save_path``."""
        self.n_calls = int(num_timesteps)  # one call per gradient step: the schedule of a run from step 0
        path = None if self.log_path is None else pathlib.Path(f"{self.log_path}.npz")  # EvalCallback's np.savez
        if path is None or not path.exists():
            return
        with np.load(path) as saved:
            keep = saved["timesteps"] <= num_timesteps
            self.evaluations_timesteps = [int(t) for t in saved["timesteps"][keep]]
            self.evaluations_results = [list(r) for r in saved["results"][keep]]
            self.evaluations_length = [list(n) for n in saved["ep_lengths"][keep]]
            if "successes" in saved.files:
                self.evaluations_successes = [list(s) for s in saved["successes"][keep]]
        if self.evaluations_results:
            self.best_mean_reward = max(float(np.mean(r)) for r in self.evaluations_results)
            self.last_mean_reward = float(np.mean(self.evaluations_results[-1]))
