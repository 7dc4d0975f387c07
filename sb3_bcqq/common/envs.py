"""Environments made from a gymnasium id and keyword arguments, as rl-zoo's ``env_kwargs`` make them
(``gymnasium.make(env_id, **env_kwargs)``: the env's own arguments, e.g. CartPole's ``sutton_barto_reward`` or
LunarLander's ``gravity``, and ``make``'s, e.g. ``max_episode_steps``), and the arguments an env was made with."""

from __future__ import annotations

import inspect
import json
import re
from collections.abc import Mapping
from typing import Any

import gymnasium as gym


def check_env_kwargs(env_kwargs: Any, name: str = "env_kwargs") -> dict[str, Any]:
    """``env_kwargs`` as a new dict (``{}`` for ``None``); ``ValueError`` unless it is a mapping of argument names
    whose values JSON can record (datasets and runs record them as JSON)."""
    if env_kwargs is None:
        return {}
    if not isinstance(env_kwargs, Mapping) or not all(isinstance(k, str) and k.isidentifier() for k in env_kwargs):
        raise ValueError(
            f"{name} must be a mapping of the env's argument names to values, e.g. {{'sutton_barto_reward': True}}, "
            f"got {env_kwargs!r}"
        )
    for key, value in env_kwargs.items():
        try:
            json.dumps(value)
        except (TypeError, ValueError):
            raise ValueError(
                f"{name}: {key}={value!r} is not a number, string, boolean, None or a list or mapping of them; datasets "
                "and models record the env's arguments as JSON. Register an env id that makes the env with it "
                "(gymnasium.register in a module, then 'module:Id')"
            ) from None
    return dict(env_kwargs)


def env_kwargs_for(env: Any, env_kwargs: Any, name: str = "env") -> dict[str, Any]:
    """The checked ``env_kwargs`` (:func:`check_env_kwargs`) for ``env``; ``ValueError`` where they come with an env
    already made, which has arguments of its own (``name``: what the caller calls it)."""
    kwargs = check_env_kwargs(env_kwargs)
    if kwargs and env is not None and not isinstance(env, str):
        raise ValueError(f"env_kwargs make an env from its id; {name} is an env already made: pass its id instead")
    return kwargs


def _arguments(env_id: str) -> list[str]:
    """The keyword arguments the env of ``env_id`` takes (its entry point's), for an error message."""
    try:
        entry_point = gym.spec(env_id.rpartition(":")[2]).entry_point  # a module:Id's module is imported by now
        creator: Any = gym.envs.registration.load_env_creator(entry_point) if isinstance(entry_point, str) else entry_point
        target = creator.__init__ if inspect.isclass(creator) else creator
        parameters = inspect.signature(target).parameters.values()
    except Exception:  # an entry point that cannot be read: the message goes without the list
        return []
    return [p.name for p in parameters if p.name != "self" and p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)]


def make_env(env_id: str, env_kwargs: Mapping[str, Any] | None = None, **options: Any) -> gym.Env:
    """``gymnasium.make(env_id, **env_kwargs, **options)``; an argument the env does not take is named, with the
    ones it takes.

    :param env_id: a registered gymnasium id (``module:Id`` imports ``module`` first)
    :param env_kwargs: the env's keyword arguments (:func:`check_env_kwargs`)
    :param options: ``gymnasium.make``'s own (``max_episode_steps``, ``render_mode``, ...), which the caller sets:
        they win over the same keys in ``env_kwargs``
    """
    kwargs = check_env_kwargs(env_kwargs)
    try:
        return gym.make(env_id, **{**kwargs, **options})
    except TypeError as err:
        if "unexpected keyword argument" not in str(err):
            raise
        found = re.search(r"unexpected keyword argument '(\w+)'", str(err))
        unknown = repr(found.group(1)) if found else "one of them"
        taken = _arguments(env_id)
        listed = f"it takes {', '.join(taken)}" if taken else "see its constructor for the ones it takes"
        raise ValueError(f"env_kwargs {kwargs}: {env_id} takes no argument {unknown}; {listed}") from None


def made_with(env: Any) -> dict[str, Any]:
    """The keyword arguments an env (or a spec, e.g. a Minari dataset's ``env_spec``) was made with beyond those
    registered for its id: what :func:`make_env` needs to make it again (``{}`` where there is no spec or registered
    id; ``max_episode_steps`` where it differs from the registered limit)."""
    spec = getattr(env, "spec", env)
    env_id = getattr(spec, "id", None)
    if env_id is None:
        return {}
    try:
        registered = gym.spec(env_id)
    except gym.error.Error:
        return {}
    own = dict(getattr(spec, "kwargs", None) or {})
    out = {k: v for k, v in own.items() if k not in registered.kwargs or registered.kwargs[k] != v}
    out.pop("render_mode", None)  # how it is shown, not what it does
    steps = getattr(spec, "max_episode_steps", registered.max_episode_steps)
    if steps != registered.max_episode_steps:
        out["max_episode_steps"] = steps
    return out
