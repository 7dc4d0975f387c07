"""Activation and optimizer classes by name, for settings written as text: experiment specs, ``--conf-file`` and
``--hyperparams`` (``activation_fn: Tanh``, ``optimizer_class: RMSprop``, with or without a module: ``nn.Tanh``)."""

from __future__ import annotations

from typing import Any

import torch as th

ACTIVATIONS: dict[str, type[th.nn.Module]] = {
    "ReLU": th.nn.ReLU,
    "Tanh": th.nn.Tanh,
    "ELU": th.nn.ELU,
    "LeakyReLU": th.nn.LeakyReLU,
    "GELU": th.nn.GELU,
}
OPTIMIZERS: dict[str, type[th.optim.Optimizer]] = {
    "Adam": th.optim.Adam,
    "AdamW": th.optim.AdamW,
    "SGD": th.optim.SGD,
    "RMSprop": th.optim.RMSprop,
}
_KNOWN: dict[str, dict[str, type]] = {"activation_fn": ACTIVATIONS, "optimizer_class": OPTIMIZERS}


def _named(table: dict[str, type], name: str) -> Any:
    return table.get(name.split(".")[-1])  # with or without its module: Tanh, nn.Tanh, torch.nn.Tanh


def class_named(name: str) -> Any:
    """An activation or optimizer class by its name, with or without its module (``Tanh``, ``nn.Tanh``), or ``None``."""
    return _named(ACTIVATIONS, name) or _named(OPTIMIZERS, name)


def with_classes(policy_kwargs: dict[str, Any]) -> dict[str, Any]:
    """``policy_kwargs`` with an ``activation_fn`` or ``optimizer_class`` given by name replaced by its class; raise
    ``ValueError`` for a name of neither table, naming the known ones."""
    out = dict(policy_kwargs)
    for key, known in _KNOWN.items():
        value = out.get(key)
        if isinstance(value, str):
            cls = _named(known, value)
            if cls is None:
                raise ValueError(f"{key} {value!r} is not a class known by name here; use one of {', '.join(known)}")
            out[key] = cls
    return out
