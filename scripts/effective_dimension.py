"""The paper's effective-dimension figure: Fisher spectra and effective dimension of VQCs with no, standard and cyclic
re-uploading (42 parameters each) and of a 4-4-4-2 MLP (50 parameters), on CartPole-v1 states.

    python scripts/effective_dimension.py --out results/effective_dimension [--states 500 --sets 100]

The states come from a random-policy buffer (seed 0); each model's outputs pass through a softmax (the generator's
action distribution), its Fisher information is averaged over the states at each of ``--sets`` random parameter sets
(circuit angles uniform in [0, 2 pi), VQC output weights 1, MLP weights uniform in [-1, 1]) and the effective
dimension of Abbas et al. follows for data sizes 5e3 ... 1e6. The VQCs see the observations through the arctan angle
scaling. Writes ``effective_dimension.csv``, ``table.md`` and, with matplotlib (``pip install -e .[plots]``),
``effective_dimension.png`` (eigenvalue histograms with normalised counts, and d_eff / d against n).
"""

from __future__ import annotations

import csv
import time
from pathlib import Path

import numpy as np
import torch as th
from _common import pyplot, script_parser

from sb3_bcqq import collect_transitions
from sb3_bcqq.analysis import effective_dimension, fisher_information, fisher_spectrum, sample_parameters
from sb3_bcqq.bcqq.networks import MlpNetwork, VQCNetwork
from sb3_bcqq.data import buffer_arrays

SIZES = [5_000, 10_000, 20_000, 50_000, 100_000, 200_000, 500_000, 1_000_000]


def models() -> dict[str, th.nn.Module]:
    out = {f"VQC {enc}": VQCNetwork(4, 2, "arctan", dict(encoding=enc)) for enc in ("none", "standard", "cyclic")}
    out["MLP 4-4-4-2"] = MlpNetwork(4, 2, [4, 4])
    return {k: m.double() for k, m in out.items()}


def main() -> None:
    parser = script_parser(__doc__)
    parser.add_argument("--out", type=Path, default=Path("results/effective_dimension"), help="output folder")
    parser.add_argument("--states", type=int, default=500, help="CartPole states the Fisher information averages over")
    parser.add_argument("--sets", type=int, default=100, help="random parameter sets per model")
    parser.add_argument("--seed", type=int, default=0, help="seed of the states and the parameter sets")
    args = parser.parse_args()
    for name in ("states", "sets"):
        if getattr(args, name) < 1:
            parser.error(f"--{name} must be >= 1, got {getattr(args, name)}")
    th.set_num_threads(1)
    args.out.mkdir(parents=True, exist_ok=True)
    states = buffer_arrays(collect_transitions("CartPole-v1", args.states, seed=args.seed))["obs"]
    results, spectra = {}, {}
    for name, model in models().items():
        start = time.perf_counter()
        params = sample_parameters(model, args.sets, th.Generator().manual_seed(args.seed))
        fisher = fisher_information(model, states, params)
        d = params.shape[1]
        results[name] = (d, effective_dimension(fisher, SIZES))
        spectra[name] = fisher_spectrum(fisher).reshape(-1)
        print(
            f"{name:12s} d = {d:3d}  d_eff/d at n=1e6: {results[name][1][-1] / d:.3f}  ({time.perf_counter() - start:.1f} s)",
            flush=True,
        )
    with open(args.out / "effective_dimension.csv", "w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(["model", "parameters", *[f"n={n}" for n in SIZES]])
        for name, (d, d_eff) in results.items():
            writer.writerow([name, d, *[f"{v / d:.4f}" for v in d_eff]])
    lines = ["| model | parameters | d_eff/d at n = 1e4 | 1e5 | 1e6 | eigenvalues < 1e-3 |", "|---|---|---|---|---|---|"]
    for name, (d, d_eff) in results.items():
        small = float((spectra[name] < 1e-3).mean())
        idx = [SIZES.index(n) for n in (10_000, 100_000, 1_000_000)]
        lines.append(f"| {name} | {d} | " + " | ".join(f"{d_eff[i] / d:.3f}" for i in idx) + f" | {small:.0%} |")
    text = "\n".join(lines) + "\n"
    (args.out / "table.md").write_text(text)
    print(text)
    plt = pyplot()
    if plt is None:
        return
    fig, axes = plt.subplots(1, len(results) + 1, figsize=(4 * (len(results) + 1), 3.4))
    for ax, (name, values) in zip(axes, spectra.items(), strict=False):
        weights = np.full(values.shape, 1.0 / values.size)
        ax.hist(values, bins=25, weights=weights, color="tab:blue")
        ax.set_title(name)
        ax.set_xlabel("eigenvalue of normalised Fisher")
    axes[0].set_ylabel("normalised count")
    for name, (d, d_eff) in results.items():
        axes[-1].plot(SIZES, d_eff / d, marker="o", label=name)
    axes[-1].set_xscale("log")
    axes[-1].set_xlabel("number of data n")
    axes[-1].set_ylabel("normalised effective dimension")
    axes[-1].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(args.out / "effective_dimension.png", dpi=120)
    print(f"wrote {args.out / 'effective_dimension.png'}")


if __name__ == "__main__":
    main()
