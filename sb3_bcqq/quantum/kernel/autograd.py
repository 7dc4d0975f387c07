"""What the hand-written backward passes share: they give first derivatives only."""

from __future__ import annotations

import torch as th

EXACT_FIRST_ORDER = "The circuit's backward is hand-written and gives first derivatives only"
HIGHER_DERIVATIVES = (
    "for higher derivatives (a Hessian, a gradient penalty) use torch.func (e.g. torch.func.hessian, or jacrev of "
    "jacrev) on the exact circuit, which then runs as plain differentiable ops"
)


def check_first_order(what: str = EXACT_FIRST_ORDER) -> None:
    """Raise ``RuntimeError`` in a backward pass asked to build its own graph (``create_graph=True``: autograd runs a
    backward with grad mode on only then), whose result would miss the second-order terms."""
    if th.is_grad_enabled():
        raise RuntimeError(f"{what} (create_graph=True asks for more); {HIGHER_DERIVATIVES}")
