"""A faster ``optimizer.step()`` for ``torch.optim.Adam(fused=True)``, the update BCQQ's policies use.

At batch 32 the networks' arithmetic is so small that the Python side of ``Adam.step`` (collecting the parameters
with gradients, grouping them by device and dtype, the profiler and hook machinery) costs more than the fused update
itself (figures in ``docs/benchmarks.md``). :class:`FusedAdamStep` collects the state
once and then calls the same fused kernel that ``Adam.step`` calls (``torch._fused_adam_``), so the update is
identical. Whenever its shortcut does not apply (another optimizer, hooks, a parameter without gradient or state,
AdamW, a tensor learning rate, a step wrapped on the instance, a torch without the kernel) it calls
``optimizer.step()`` instead; a state replaced by ``load_state_dict`` is collected again.
"""

from __future__ import annotations

from typing import Any

import torch as th
from torch.optim import optimizer as _optimizer_module

_KERNEL = getattr(th, "_fused_adam_", None)


class FusedAdamStep:
    """``step()`` equals ``optimizer.step()`` for the optimizer given, faster for a plain fused Adam.

    :param optimizer: the optimizer to step (any; only ``torch.optim.Adam`` with ``fused=True`` takes the shortcut)
    """

    def __init__(self, optimizer: th.optim.Optimizer):
        self.optimizer = optimizer
        self._plan: Any = None  # (state, param_groups, n_groups, [(group, params, n, ..., max_sqs, steps, one)])

    def _eligible(self) -> bool:
        opt = self.optimizer
        if _KERNEL is None or type(opt) is not th.optim.Adam or "step" in vars(opt):
            return False  # another optimizer, or a step wrapped on the instance (e.g. by an LR scheduler)
        if opt._optimizer_step_pre_hooks or opt._optimizer_step_post_hooks:
            return False
        if _optimizer_module._global_optimizer_pre_hooks or _optimizer_module._global_optimizer_post_hooks:
            return False
        return True

    def _build(self) -> tuple | None:
        opt = self.optimizer
        groups = []
        for group in opt.param_groups:
            if (
                not group.get("fused")
                or group.get("capturable")
                or group.get("differentiable")
                or group.get("decoupled_weight_decay")
                or isinstance(group["lr"], th.Tensor)
            ):
                return None
            params = list(group["params"])
            states: list[Any] = [opt.state.get(p) for p in params]
            if not params or any(not s or "exp_avg" not in s for s in states):
                return None  # no state yet: the first step makes it
            dtypes = {(p.device, p.dtype) for p in params}
            if len(dtypes) > 1 or any(p.is_complex() or p.is_sparse for p in params):
                return None
            max_sqs = [s["max_exp_avg_sq"] for s in states] if group["amsgrad"] else []
            steps = [s["step"] for s in states]
            if any(st.device != th.device("cpu") for st in steps):
                return None
            exp_avgs, exp_avg_sqs = [s["exp_avg"] for s in states], [s["exp_avg_sq"] for s in states]
            # the steps' increment as a tensor, as torch's own CPU Adam does: a plain 1 is wrapped anew for each step
            one = th.ones((), dtype=steps[0].dtype)
            groups.append((group, group["params"], len(params), params, exp_avgs, exp_avg_sqs, max_sqs, steps, one))
        return (opt.state, opt.param_groups, len(opt.param_groups), groups)

    def _current_plan(self) -> tuple | None:
        opt, plan = self.optimizer, self._plan
        valid = (
            plan is not None
            and plan[0] is opt.state
            and plan[1] is opt.param_groups
            and plan[2] == len(opt.param_groups)
            and all(entry[1] is entry[0]["params"] and entry[2] == len(entry[1]) for entry in plan[3])
        )
        if not valid:
            self._plan = plan = self._build()
        return plan

    def step(self) -> None:
        """One update, the same as ``optimizer.step()``."""
        plan = self._current_plan() if self._eligible() else None
        if plan is None:
            self.optimizer.step()
            return
        grads_per_group = []
        for _, _, _, params, *_ in plan[3]:
            grads = [p.grad for p in params]
            if any(g is None or g.is_sparse for g in grads):
                self.optimizer.step()  # Adam skips parameters without gradient: its own step handles that
                return
            grads_per_group.append(grads)
        for (group, _, _, params, exp_avgs, exp_avg_sqs, max_sqs, steps, one), grads in zip(
            plan[3], grads_per_group, strict=True
        ):
            beta1, beta2 = group["betas"]
            th._foreach_add_(steps, one, alpha=1.0)
            _KERNEL(  # type: ignore[misc]  # checked in _eligible
                params,
                grads,
                exp_avgs,
                exp_avg_sqs,
                max_sqs,
                steps,
                amsgrad=group["amsgrad"],
                lr=group["lr"],
                beta1=float(beta1),
                beta2=float(beta2),
                weight_decay=group["weight_decay"],
                eps=group["eps"],
                maximize=group["maximize"],
                grad_scale=None,
                found_inf=None,
            )
