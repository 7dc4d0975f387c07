"""Optional dependencies: import them where they are used, with an error that names the extra to install."""

from __future__ import annotations

import importlib
from types import ModuleType


def require(module: str, extra: str) -> ModuleType:
    """Import ``module`` or raise an ``ImportError`` naming what to install.

    :param module: the module to import (e.g. ``"qiskit"``)
    :param extra: the install command to suggest, e.g. ``"pip install 'sb3-bcqq[hardware]'"``
    """
    try:
        return importlib.import_module(module)
    except ImportError as err:
        raise ImportError(f"{module} is not installed; it comes with the optional extra: {extra}") from err
