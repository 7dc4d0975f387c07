"""YAML settings files (``train --conf-file``, experiment specs, rl-zoo's saved ``config.yml`` and ``args.yml``) read
with YAML 1.2's numbers.

PyYAML follows YAML 1.1, where a float needs a dot: ``learning_rate: 1e-3`` would be the string ``'1e-3'`` and reach
the algorithm as text (rl-zoo's files write ``!!float 1e-3`` for this). Here ``1e-3``, ``3E+2`` and ``-2e5`` are
floats, as in YAML 1.2 and JSON. The two Python tags of the files rl-zoo saves with a run (``yaml.dump`` of an
``OrderedDict`` of its settings, tuples in them) read as a plain dict and a tuple, without running anything;
everything else reads as PyYAML's ``safe_load`` reads it.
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

    def ordered_dict(loader: Any, node: Any) -> dict:  # OrderedDict(pairs): a sequence of one argument, the pairs
        arguments = loader.construct_sequence(node, deep=True)
        if len(arguments) != 1 or not all(isinstance(p, list) and len(p) == 2 for p in arguments[0]):
            raise yaml.constructor.ConstructorError(None, None, "an OrderedDict of other arguments", node.start_mark)
        return {key: value for key, value in arguments[0]}

    Loader.add_constructor("tag:yaml.org,2002:python/object/apply:collections.OrderedDict", ordered_dict)
    Loader.add_constructor(
        "tag:yaml.org,2002:python/tuple", lambda loader, node: tuple(loader.construct_sequence(node, deep=True))
    )
    return Loader


def load_yaml(text: str) -> Any:
    """The document in ``text``, as ``yaml.safe_load`` reads it but with exponent floats (``1e-3``); raises
    ``yaml.YAMLError`` for text that is not YAML."""
    yaml = require("yaml", _INSTALL)
    return yaml.load(text, Loader=_loader())  # a SafeLoader subclass: safe_load with one more resolver
