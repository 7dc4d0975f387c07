"""What counts as a seed: the one check behind every seed argument's error message."""

from __future__ import annotations

from typing import Any

import numpy as np


def is_seed(value: Any, below: int | None = None) -> bool:
    """Whether ``value`` is a non-negative integer (Python or numpy; not a bool), and smaller than ``below`` if given
    (SB3 seeds numpy's legacy generator, which takes seeds below ``2**32``)."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 0:
        return False
    return below is None or bool(value < below)
