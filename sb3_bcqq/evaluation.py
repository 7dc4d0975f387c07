"""Seeded evaluation of a policy: the paper's "10 validation environments"."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np


def evaluate_seeded(
    model: Any,
    env: str | gym.Env = "CartPole-v1",
    n_episodes: int = 10,
    seed: int = 0,
    max_episode_steps: int | None = None,
) -> np.ndarray:
    """Returns of ``n_episodes`` episodes, episode ``i`` reset with seed ``seed + i``.

    For an environment id the episodes run side by side, one environment each, and a model's ``predict`` gets the
    observations of all running episodes in one call (the result is the same as running them one after another; a
    10-episode CartPole evaluation then costs about one episode's worth of network calls). A given env instance runs
    the episodes one after another.

    :param model: anything with SB3's ``predict(obs, deterministic=True)`` (a BCQQ model, a policy) or a callable
        ``obs -> action`` (called on one observation at a time)
    :param env: environment or id (an id is made with ``max_episode_steps`` if given)
    :param n_episodes: number of episodes
    :param seed: seed of the first episode
    :param max_episode_steps: time limit for an env made from an id (``None``: the registered one)
    """
    if n_episodes < 1:
        raise ValueError(f"n_episodes must be >= 1, got {n_episodes}")
    if hasattr(model, "predict"):

        def act(obs: np.ndarray) -> np.ndarray:
            return np.asarray(model.predict(obs, deterministic=True)[0]).reshape(-1)
    else:

        def act(obs: np.ndarray) -> np.ndarray:
            return np.array([int(np.asarray(model(o)).reshape(-1)[0]) for o in obs])

    if isinstance(env, str):
        kwargs = dict(max_episode_steps=max_episode_steps) if max_episode_steps else {}
        envs = [gym.make(env, **kwargs) for _ in range(n_episodes)]
        try:
            return _run_side_by_side(envs, act, seed)
        finally:
            for e in envs:
                e.close()
    return np.array([_run_side_by_side([env], act, seed + i)[0] for i in range(n_episodes)])


def _run_side_by_side(envs: list[gym.Env], act, seed: int) -> np.ndarray:
    """One episode in each env (env ``i`` reset with ``seed + i``), actions for all running episodes in one call."""
    obs = [e.reset(seed=seed + i)[0] for i, e in enumerate(envs)]
    returns = np.zeros(len(envs))
    running = list(range(len(envs)))
    while running:
        actions = act(np.stack([obs[i] for i in running]))
        still = []
        for i, action in zip(running, actions, strict=True):
            obs[i], reward, terminated, truncated, _ = envs[i].step(int(action))
            returns[i] += float(reward)
            if not (terminated or truncated):
                still.append(i)
        running = still
    return returns


def greedy_action_fn(model: Any):
    """A fast ``obs -> action`` for one observation: a BCQQ model's (or policy's) constrained greedy action computed
    on the policy directly (no SB3 ``predict`` bookkeeping), or ``model.predict``/``model`` otherwise."""
    policy = getattr(model, "policy", model)
    if hasattr(policy, "_predict") and hasattr(policy, "features"):
        import torch as th

        device = next(policy.parameters()).device
        policy.set_training_mode(False)

        def act(obs: np.ndarray) -> int:
            with th.no_grad():
                return int(policy._predict(th.as_tensor(obs, dtype=th.float32, device=device)[None])[0])

        return act
    if hasattr(model, "predict"):
        return lambda obs: int(np.asarray(model.predict(obs, deterministic=True)[0]).reshape(-1)[0])
    return lambda obs: int(np.asarray(model(obs)).reshape(-1)[0])


def run_until_failure(model: Any, env: str | gym.Env = "CartPole-v1", seed: int = 0, max_return: float = 100_000.0):
    """The paper's globality test: one episode with the time limit lifted, until the episode terminates (the pole
    falls) or the return reaches ``max_return``. Returns ``(return, steps, terminated)``.

    :param model: a BCQQ model or policy, anything with ``predict``, or a callable ``obs -> action``
    :param env: environment id (made without its time limit) or an environment (used as it is: lift its limit
        yourself, e.g. ``gym.make(id, max_episode_steps=None).unwrapped``)
    :param seed: reset seed
    :param max_return: cap of the return
    """
    own = isinstance(env, str)
    if own:
        env = gym.make(env).unwrapped  # no TimeLimit: a 500-step truncation would end the test early
    act = greedy_action_fn(model)
    total, steps, terminated = 0.0, 0, False
    try:
        obs, _ = env.reset(seed=seed)
        while total < max_return:
            obs, reward, terminated, truncated, _ = env.step(act(obs))
            total += float(reward)
            steps += 1
            if terminated or truncated:
                break
    finally:
        if own:
            env.close()
    return total, steps, bool(terminated)


def set_estimates(model: Any, **estimator) -> list:
    """Set how every VQC of a BCQQ model's policy (Q-network, target, generator) estimates its values, e.g.
    ``set_estimates(model, shots=1024)``, ``set_estimates(model, noise=NoiseModel(...), zne_scales=(1, 2, 3))`` or
    ``set_estimates(model, backend_estimator=BackendEstimator(...))``; no arguments: exact again. Returns the VQCs.
    See :meth:`~sb3_bcqq.quantum.vqc.VQC.set_estimator`."""
    from sb3_bcqq.quantum.vqc import VQC

    policy = getattr(model, "policy", model)
    vqcs = [m for m in policy.modules() if isinstance(m, VQC)]
    if not vqcs:
        raise ValueError("The model has no VQC: estimates apply to quantum networks only")
    for vqc in vqcs:
        vqc.set_estimator(**estimator)
    return vqcs
