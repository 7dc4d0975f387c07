"""Empirical Fisher information and effective dimension of a model whose outputs define a categorical distribution
over actions (Abbas et al. 2021, "The power of quantum neural networks", https://arxiv.org/abs/2011.00027).

For parameters ``theta`` and inputs ``x``, with probabilities ``p_a(x; theta)``:

* ``F(theta) = 1/N sum_x sum_a grad p_a grad p_a^T / p_a`` (the Fisher information of the joint ``(x, a)`` model with
  ``x`` drawn from the data), one ``(d, d)`` matrix per parameter set;
* ``F_hat(theta) = d F(theta) / tr(E_theta[F])``;
* ``d_eff(n) = 2 [logsumexp_theta 0.5 logdet(I + kappa F_hat(theta)) - log M] / log kappa`` with
  ``kappa = gamma n / (2 pi log n)``, ``gamma = 1``: between 0 and ``d``; ``d_eff / d`` is the normalised effective
  dimension.

Outputs become probabilities by a softmax (``output_map="softmax"``: the generator's own distribution, and for a
Q-network the Boltzmann policy ``softmax(Q / temperature)``) or, for one expectation value ``o`` in [-1, 1], by
``((1 + o) / 2, (1 - o) / 2)`` (``"parity"``, qiskit-machine-learning's convention for an ``EstimatorQNN``).
Per-sample Jacobians come from ``torch.func`` (``jacrev`` inside ``vmap`` over inputs and parameter sets).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np
import torch as th
from torch import nn
from torch.func import functional_call, jacrev, vmap

from sb3_bcqq.common.seeds import is_count, is_number
from sb3_bcqq.quantum.vqc import VQC

OUTPUT_MAPS = ("softmax", "parity")


def output_probabilities(outputs: th.Tensor, output_map: str = "softmax", temperature: float = 1.0) -> th.Tensor:
    """Categorical probabilities ``(..., A)`` from a model's outputs ``(..., n_outputs)``."""
    _check_temperature(temperature)
    if output_map == "softmax":
        return th.softmax(outputs / temperature, dim=-1)
    if output_map == "parity":
        if outputs.shape[-1] != 1:
            raise ValueError(
                f"output_map='parity' maps one expectation value to two probabilities; the model has {outputs.shape[-1]} "
                "outputs: use output_map='softmax'"
            )
        return th.cat([(1 + outputs) / 2, (1 - outputs) / 2], dim=-1)
    raise ValueError(f"output_map must be one of {OUTPUT_MAPS}, got {output_map!r}")


def _check_temperature(temperature: Any) -> None:
    if not is_number(temperature) or not 0 < temperature < math.inf:
        raise ValueError(f"temperature must be a number > 0 (the softmax's), got {temperature!r}")


def _check_fishers(fishers: Any) -> None:
    """Raise unless ``fishers`` is an ``(M, d, d)`` tensor, as :func:`fisher_information` gives."""
    if not isinstance(fishers, th.Tensor) or fishers.dim() != 3 or fishers.shape[1] != fishers.shape[2] or not len(fishers):
        shape = tuple(fishers.shape) if isinstance(fishers, th.Tensor) else type(fishers).__name__
        raise ValueError(
            f"fishers must be (M, d, d) Fisher matrices, one per parameter set (fisher_information's result), got {shape}; "
            "for one matrix F use F[None]"
        )


def _network(model: Any) -> nn.Module:
    """``model`` itself where it is a torch module; anything else is refused with what to pass instead."""
    if not isinstance(model, nn.Module):
        raise TypeError(
            f"The Fisher information is taken over one network (a torch module), e.g. model.q_net or model.q_net.vqc "
            f"of a BCQQ model, or a VQC; got {type(model).__name__}"
        )
    return model


def parameter_names(model: nn.Module) -> list[str]:
    """The trainable parameters the Fisher information is taken over, in the order of the flat vector."""
    return [name for name, p in _network(model).named_parameters() if p.requires_grad]


def sample_parameters(model: nn.Module, n_sets: int, generator: th.Generator | None = None) -> th.Tensor:
    """``(n_sets, d)`` random parameter sets: circuit angles (a VQC's ``weights``) uniform in ``[0, 2 pi)``, a VQC's
    output weights at their initial value 1, every other parameter uniform in ``[-1, 1]`` (Abbas et al.)."""
    if n_sets < 1:
        raise ValueError(f"n_sets must be >= 1, got {n_sets}")
    model = _network(model)
    columns = []
    params = dict(model.named_parameters())
    vqcs = [m for m in model.modules() if isinstance(m, VQC)]
    angles = {id(m.weights) for m in vqcs}
    output_weights = {id(m.output_weights) for m in vqcs if m.output_weights is not None}
    for name in parameter_names(model):
        p = params[name]
        shape = (n_sets, p.numel())
        if id(p) in output_weights:
            columns.append(th.ones(shape, dtype=p.dtype))
        elif id(p) in angles:
            columns.append(th.rand(shape, generator=generator, dtype=p.dtype) * (2 * math.pi))
        else:
            columns.append(th.rand(shape, generator=generator, dtype=p.dtype) * 2 - 1)
    return th.cat(columns, dim=1).to(next(model.parameters()).device)


def _probability_fn(model: nn.Module, output_map: str, temperature: float) -> Callable[[th.Tensor, th.Tensor], th.Tensor]:
    params = dict(model.named_parameters())
    names = parameter_names(model)
    shapes = [params[n].shape for n in names]
    sizes = [params[n].numel() for n in names]
    fixed = {n: p.detach() for n, p in params.items() if n not in names}
    fixed.update({n: b for n, b in model.named_buffers()})

    def probabilities(theta: th.Tensor, x: th.Tensor) -> th.Tensor:
        chunks = th.split(theta, sizes)
        values = {n: c.reshape(s) for n, c, s in zip(names, chunks, shapes, strict=True)}
        outputs = functional_call(model, {**fixed, **values}, (x[None],))[0]
        return output_probabilities(outputs, output_map, temperature)

    return probabilities


def fisher_information(
    model: nn.Module,
    inputs: th.Tensor | np.ndarray,
    parameter_sets: th.Tensor,
    output_map: str = "softmax",
    temperature: float = 1.0,
    chunk_size: int | None = 10,
) -> th.Tensor:
    """Empirical Fisher information ``(M, d, d)`` at each of ``M`` parameter sets, averaged over the inputs.

    :param model: module mapping ``(B, n_features)`` inputs to ``(B, n_outputs)`` outputs
    :param inputs: ``(N, n_features)`` inputs (the model's observations: a VQC network scales them itself)
    :param parameter_sets: ``(M, d)`` flat parameter vectors in the order of :func:`parameter_names`
    :param output_map: ``"softmax"`` or ``"parity"`` (see the module docstring)
    :param temperature: softmax temperature
    :param chunk_size: parameter sets per vectorised chunk (bounds the memory)
    """
    model = _network(model)
    _check_temperature(temperature)
    if output_map not in OUTPUT_MAPS:
        raise ValueError(f"output_map must be one of {OUTPUT_MAPS}, got {output_map!r}")
    if chunk_size is not None and not is_count(chunk_size):
        raise ValueError(f"chunk_size must be None or an integer >= 1 (parameter sets per chunk), got {chunk_size!r}")
    x = th.as_tensor(inputs, dtype=parameter_sets.dtype, device=parameter_sets.device)
    if x.dim() != 2 or not len(x):
        raise ValueError(f"inputs must be (N, n_features) with N >= 1 (one row per observation), got {tuple(x.shape)}")
    d = sum(p.numel() for n, p in model.named_parameters() if n in set(parameter_names(model)))
    if parameter_sets.dim() != 2 or parameter_sets.shape[1] != d:
        raise ValueError(
            f"parameter_sets must have shape (M, {d}) (the model's trainable parameters), got {tuple(parameter_sets.shape)}"
        )
    probabilities = _probability_fn(model, output_map, temperature)
    try:  # one input at one parameter set first: a mismatch is named here rather than inside vmap
        with th.no_grad():
            probabilities(parameter_sets[0], x[0])
    except (RuntimeError, ValueError) as err:
        raise ValueError(f"The model cannot take inputs of shape {tuple(x.shape)} (one row per observation): {err}") from err

    def per_sample(theta: th.Tensor, xi: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        return jacrev(probabilities)(theta, xi), probabilities(theta, xi)

    jac, probs = vmap(vmap(per_sample, in_dims=(None, 0)), in_dims=(0, None), chunk_size=chunk_size)(parameter_sets, x)
    # jac (M, N, A, d), probs (M, N, A): F = mean_x sum_a J_a J_a^T / p_a
    scaled = jac / probs.clamp_min(th.finfo(probs.dtype).tiny).sqrt()[..., None]
    fisher = th.einsum("mnai,mnaj->mij", scaled, scaled) / x.shape[0]
    return 0.5 * (fisher + fisher.mT)


def normalised_fisher(fishers: th.Tensor) -> th.Tensor:
    """``F_hat = d F / tr(E_theta[F])`` for ``(M, d, d)`` Fisher matrices."""
    _check_fishers(fishers)
    trace = th.diagonal(fishers.mean(dim=0)).sum()
    if trace <= 0:
        raise ValueError("The Fisher information is zero at every parameter set: the outputs do not depend on them")
    return fishers * (fishers.shape[-1] / trace)


def effective_dimension(fishers: th.Tensor, n: float | list | np.ndarray, gamma: float = 1.0) -> np.ndarray:
    """Effective dimension ``d_eff(n)`` (Abbas et al.) for each data size ``n``, from ``(M, d, d)`` Fisher matrices
    (normalised here; pass the raw ones). Divide by ``d`` for the normalised effective dimension."""
    _check_fishers(fishers)
    if not is_number(gamma) or not 0 < gamma <= 1:
        raise ValueError(f"gamma must lie in (0, 1] (Abbas et al.), got {gamma!r}")
    sizes = np.atleast_1d(np.asarray(n, dtype=np.float64))
    if (sizes <= 1).any():
        raise ValueError(f"The data size n must be > 1 (kappa = gamma n / (2 pi log n)), got {sizes.min()}")
    eig = th.linalg.eigvalsh(normalised_fisher(fishers.double())).clamp_min(0.0)  # (M, d)
    m = eig.shape[0]
    out = []
    for size in sizes:
        kappa = gamma * size / (2 * math.pi * math.log(size))
        if kappa <= 1.0:
            raise ValueError(f"kappa = gamma n / (2 pi log n) = {kappa:.3f} <= 1 for n = {size:g}: use a larger n")
        half_logdet = 0.5 * th.log1p(kappa * eig).sum(dim=1)
        out.append(2.0 * (th.logsumexp(half_logdet, dim=0).item() - math.log(m)) / math.log(kappa))
    return np.array(out)


def fisher_spectrum(fishers: th.Tensor) -> np.ndarray:
    """Eigenvalues ``(M, d)`` of the normalised Fisher matrices (the paper's histograms)."""
    _check_fishers(fishers)
    return th.linalg.eigvalsh(normalised_fisher(fishers.double())).clamp_min(0.0).cpu().numpy()
