"""The spaces BCQQ supports: ``Box`` observations and ``Discrete`` actions."""

from __future__ import annotations

from gymnasium import spaces


def check_spaces(observation_space: spaces.Space, action_space: spaces.Space) -> None:
    """Raise ``ValueError`` unless the spaces are a ``Box`` of observations and ``Discrete`` actions."""
    if not isinstance(action_space, spaces.Discrete):
        raise ValueError(
            f"BCQQ needs a discrete action space (gymnasium.spaces.Discrete), got {action_space}. "
            "Discrete BCQ chooses among a finite set of actions; for continuous control use a continuous offline algorithm."
        )
    if not isinstance(observation_space, spaces.Box):
        raise ValueError(
            f"BCQQ needs a Box observation space, got {observation_space}; flatten or encode the observations first "
            "(e.g. gymnasium.wrappers.FlattenObservation: one-hot for Discrete). On the command line, register the "
            "wrapped env in a module of yours, gymnasium.register(id='MyEnv-v0', entry_point=..., "
            "additional_wrappers=(FlattenObservation.wrapper_spec(),)), and pass --env my_module:MyEnv-v0"
        )
