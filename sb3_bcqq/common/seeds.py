"""What counts as a seed, a count and a number: the checks behind the arguments' error messages."""

from __future__ import annotations

from typing import Any

import numpy as np


def is_seed(value: Any, below: int | None = None) -> bool:
    """Whether ``value`` is a non-negative integer (Python or numpy; not a bool), and smaller than ``below`` if given
    (SB3 seeds numpy's legacy generator, which takes seeds below ``2**32``)."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 0:
        return False
    return below is None or bool(value < below)


def is_count(value: Any) -> bool:
    """Whether ``value`` is an integer >= 1 (Python or numpy; not a bool): a number of steps, actions, episodes, ..."""
    return is_seed(value) and bool(value >= 1)


def is_number(value: Any) -> bool:
    """Whether ``value`` is a real number (Python or numpy; not a bool, not NaN), so that comparing it means what it
    says (a string or ``None`` fails to compare, ``True`` compares as 1)."""
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool) and value == value
