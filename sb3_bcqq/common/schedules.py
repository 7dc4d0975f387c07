"""rl-zoo's schedules written as text, for settings read from files and the command line (experiment specs,
``--conf-file``, ``--hyperparams``): ``learning_rate: lin_7.3e-4`` is a rate falling linearly from 7.3e-4 to 0 over the
run, as rl-zoo reads it."""

from __future__ import annotations

import math
from typing import Any

try:
    from stable_baselines3.common.utils import LinearSchedule
except ImportError:  # stable-baselines3 before 2.7: the same schedule as a function
    from stable_baselines3.common.utils import get_linear_fn as LinearSchedule  # type: ignore[assignment]

SCHEDULED = ("learning_rate",)  # the BCQQ arguments that take a schedule


def is_schedule_text(value: Any) -> bool:
    """``value`` is written as rl-zoo writes a schedule (``lin_...``)."""
    return isinstance(value, str) and value.startswith("lin_")


def schedule_from_text(value: Any, key: str = "learning_rate") -> Any:
    """``lin_X``: SB3's ``LinearSchedule`` from ``X`` to 0 over the run (rl-zoo's ``linear_schedule``); any other value
    as it is. ``ValueError`` where ``X`` is not a number > 0."""
    if not is_schedule_text(value):
        return value
    try:
        start = float(value.removeprefix("lin_"))
    except ValueError:
        start = math.nan
    if not 0 < start < math.inf:
        raise ValueError(f"{key} {value!r}: a linear schedule is written lin_X, X its initial value (> 0), e.g. lin_1e-3")
    return LinearSchedule(start, 0.0, 1.0)


def with_schedules(settings: dict[str, Any]) -> dict[str, Any]:
    """``settings`` (BCQQ arguments) with every schedule written as text replaced by the schedule."""
    return {k: schedule_from_text(v, k) if k in SCHEDULED else v for k, v in settings.items()}
