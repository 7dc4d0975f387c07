"""Optional dependencies: import them where they are used, with an error that names the extra to install."""

from __future__ import annotations

import importlib
import threading
from collections.abc import Callable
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


def require_in_background(module: str, extra: str) -> Callable[[], ModuleType]:
    """Start importing ``module`` in a daemon thread and return a function that waits for it and returns it.

    For a large import that can overlap a wait of the calling thread (e.g. Ray Tune's while ``ray.init`` waits for
    Ray's daemons to start). Where the thread's import fails, for any reason, the returned function imports the module
    again in the calling thread with :func:`require`, so the error (or the module) is the one a plain import gives.

    :param module: the module to import
    :param extra: the install command to suggest where it is missing
    """
    imported: list[ModuleType] = []

    def run() -> None:
        try:
            imported.append(importlib.import_module(module))
        except BaseException:  # imported again, with its error, in the caller's thread
            pass

    thread = threading.Thread(target=run, name=f"import {module}", daemon=True)
    thread.start()

    def result() -> ModuleType:
        thread.join()
        return imported[0] if imported else require(module, extra)

    return result
