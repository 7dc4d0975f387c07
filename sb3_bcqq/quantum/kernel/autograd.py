"""What both paths share about autograd and ``torch.func``: the hand-written backwards give first derivatives only,
and constants made under a transform are made outside it."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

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


@contextlib.contextmanager
def outside_transforms() -> Iterator[None]:
    """Run the block as plain torch, also inside ``torch.func`` transforms (``vmap``, ``grad``, ``jacrev``): constants
    made there and cached stay plain tensors (made under a transform they would be wrapped at its level, and a later
    call, under another transform, would fail on them)."""
    if not th._C._are_functorch_transforms_active():
        yield
        return
    from torch._functorch.pyfunctorch import temporarily_clear_interpreter_stack

    with temporarily_clear_interpreter_stack():
        yield
