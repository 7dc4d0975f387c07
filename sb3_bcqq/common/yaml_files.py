"""YAML settings files (``train --conf-file``, experiment specs) read with YAML 1.2's numbers.

PyYAML follows YAML 1.1, where a float needs a dot: ``learning_rate: 1e-3`` would be the string ``'1e-3'`` and reach
the algorithm as text (rl-zoo's files write ``!!float 1e-3`` for this). Here ``1e-3``, ``3E+2`` and ``-2e5`` are
floats, as in YAML 1.2 and JSON; everything else reads as PyYAML's ``safe_load`` reads it.
"""

from __future__ import annotations

import functools
import re
from typing import Any

from sb3_bcqq.common.imports import require

_INSTALL = "pip install pyyaml (or: pip install 'sb3-bcqq[experiments]')"
# a number with an exponent and no dot, which YAML 1.1's float pattern leaves out
_EXPONENT_FLOAT = re.compile(r"^[-+]?[0-9][0-9_]*[eE][-+]?[0-9]+$")


@functools.cache
def _loader() -> type:
    require("yaml", _INSTALL)  # the error that names the extra
    import yaml

    class Loader(yaml.SafeLoader):
        """``yaml.SafeLoader`` with exponent floats; its resolvers are its own copy (SafeLoader is left as it is)."""

    Loader.add_implicit_resolver("tag:yaml.org,2002:float", _EXPONENT_FLOAT, list("-+0123456789"))
    return Loader


def load_yaml(text: str) -> Any:
    """The document in ``text``, as ``yaml.safe_load`` reads it but with exponent floats (``1e-3``); raises
    ``yaml.YAMLError`` for text that is not YAML."""
    yaml = require("yaml", _INSTALL)
    return yaml.load(text, Loader=_loader())  # a SafeLoader subclass: safe_load with one more resolver
