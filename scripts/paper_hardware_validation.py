"""The paper's hardware validation: validation return of an expert-trained quantum agent against the number of
shots, on noisy simulators of IBM devices, with and without zero-noise extrapolation.

    python scripts/paper_hardware_validation.py --out results/hardware [--model agent.zip]
    python scripts/paper_hardware_validation.py --devices FakeMumbaiV2 --shots 32 128 1024 --episodes 5

Needs the hardware extra (``pip install -e .[hardware]``: qiskit, qiskit-aer, qiskit-ibm-runtime). Without
``--model`` it first trains the agent of the noisy-expert experiment (VQC cyclic DRU, 100 noisy-expert transitions,
exact gradients with Adam 0.001, CartPole angle scaling, 10,000 steps, seed 0) and saves it in ``--out``.

For each device (``AerSimulator.from_backend`` of ``FakeMumbaiV2``, ``FakeKolkataV2``, ``FakeAlgiers``: their noise
model, coupling map and basis gates; circuits transpiled for the device) and each shot count, every Q-value and
generator value of the policy is estimated from measured counts, and the agent plays ``--episodes`` seeded episodes
(seeds 1000...). With ``--zne`` each value is also extrapolated to zero noise from folding factors 1 and 3
(Richardson). Reference rows: exact values, and shots on our noiseless simulator. Output: ``hardware.csv``,
``hardware.md`` and, with matplotlib, ``hardware.png``. Rows already in the CSV are skipped (resume).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch as th
from _common import append_rows, pyplot, read_rows, script_parser

from sb3_bcqq import BCQQ, evaluate_seeded, set_estimates
from sb3_bcqq.common.spaces import env_spaces, spaces_match
from sb3_bcqq.quantum import VQC

PAPER = "paper (Fig. 7): noisy simulator peaks at 128 shots; hardware about 90 without mitigation, 495 with ZNE at 1024 shots"


def train_agent(path: Path) -> BCQQ:
    from sb3_bcqq.data import noisy_expert_transitions

    buffer = noisy_expert_transitions(100, epsilon=0.1, seed=0)
    model = BCQQ(
        "VQCPolicy",
        None,
        replay_buffer=buffer,
        learning_rate=0.001,
        seed=0,
        device="cpu",
        policy_kwargs=dict(angle_scaling="cartpole"),
    )
    model.learn(10_000, log_interval=0, progress_bar=False)
    model.save(path)
    return model


def parse_args() -> argparse.Namespace:
    """The command line, checked before anything runs."""
    parser = script_parser(__doc__)
    parser.add_argument("--out", type=Path, default=Path("results/hardware"), help="output folder")
    parser.add_argument("--model", type=Path, default=None, help="a trained VQCPolicy model (default: train one)")
    parser.add_argument(
        "--devices", nargs="+", default=["FakeMumbaiV2", "FakeKolkataV2", "FakeAlgiers"], help="fake IBM devices"
    )
    parser.add_argument("--shots", type=int, nargs="+", default=[32, 64, 128, 256, 512, 1024], help="shot counts")
    parser.add_argument("--episodes", type=int, default=10, help="seeded episodes per device and shot count")
    parser.add_argument("--zne", action=argparse.BooleanOptionalAction, default=True, help="zero-noise extrapolation too")
    parser.add_argument("--seed", type=int, default=0, help="seed of the simulators and the transpiler")
    args = parser.parse_args()
    if args.model is not None and not args.model.exists():  # a misspelt path would be trained and written over
        parser.error(f"no model at {args.model}; leave out --model to train the expert agent")
    if min(args.shots) < 1 or args.episodes < 1:
        parser.error(f"--shots and --episodes must be >= 1, got {args.shots} and {args.episodes}")
    from sb3_bcqq.hardware import fake_device

    for name in args.devices:  # before the first run, not after it
        try:
            fake_device(name)
        except ValueError as err:
            parser.error(str(err))
    return args


def main() -> None:
    args = parse_args()
    th.set_num_threads(1)
    args.out.mkdir(parents=True, exist_ok=True)
    from sb3_bcqq.hardware.backends import BackendEstimator, noisy_simulator

    model_path = args.model or args.out / "expert_vqc_n100_s0.zip"
    model = BCQQ.load(model_path, device="cpu") if model_path.exists() else train_agent(model_path)
    if not any(isinstance(m, VQC) for m in model.policy.modules()):
        raise SystemExit(f"{model_path} has no VQC (an MlpPolicy?): the validation estimates quantum networks")
    if not spaces_match(model.observation_space, model.action_space, *env_spaces("CartPole-v1")):
        raise SystemExit(f"{model_path} is a model of other spaces than CartPole-v1's, the env this validation plays")
    csv_path = args.out / "hardware.csv"
    done = {(r["estimator"], r["device"], int(r["shots"]), r["zne"]) for r in read_rows(csv_path)}

    def run(estimator: str, device: str, n_shots: int, zne: bool, **kwargs) -> None:
        if (estimator, device, n_shots, str(zne)) in done:
            return
        set_estimates(model, **kwargs)
        start = time.perf_counter()
        returns = evaluate_seeded(model, "CartPole-v1", args.episodes, seed=1000)
        row = dict(
            estimator=estimator,
            device=device,
            shots=n_shots,
            zne=zne,
            mean=float(returns.mean()),
            std=float(returns.std()),
            returns=" ".join(f"{r:g}" for r in returns),
            wall_s=round(time.perf_counter() - start, 1),
        )
        append_rows(csv_path, [row])
        print(
            f"{estimator:10s} {device:14s} shots {n_shots:5d} zne {zne!s:5s}: mean {returns.mean():6.1f} ({row['wall_s']} s)",
            flush=True,
        )

    run("exact", "-", 0, False)
    for shots in args.shots:
        run("shots", "ideal", shots, False, shots=shots)
    for device in args.devices:
        for shots in args.shots:
            simulator = noisy_simulator(device, seed=args.seed)
            run("device", device, shots, False, backend_estimator=BackendEstimator(simulator, shots=shots, seed=args.seed))
            if args.zne:
                run(
                    "device",
                    device,
                    shots,
                    True,
                    backend_estimator=BackendEstimator(simulator, shots=shots, zne_scales=(1, 3), seed=args.seed),
                )
    set_estimates(model)
    rows = read_rows(csv_path)
    shots_seen = sorted({int(r["shots"]) for r in rows if int(r["shots"]) > 0})
    lines = ["| estimator | " + " | ".join(f"{s} shots" for s in shots_seen) + " |", "|---|" + "---|" * len(shots_seen)]
    exact = [r for r in rows if r["estimator"] == "exact"]
    if exact:
        lines.append(f"| exact (no shots): {float(exact[0]['mean']):.1f} |" + " |" * len(shots_seen))
    keys = sorted({(r["estimator"], r["device"], r["zne"]) for r in rows if r["estimator"] != "exact"})
    for est, dev, zne in keys:
        cells = []
        for s in shots_seen:
            match = [r for r in rows if (r["estimator"], r["device"], r["zne"], int(r["shots"])) == (est, dev, zne, s)]
            cells.append(f"{float(match[0]['mean']):.1f}" if match else "")
        label = "our simulator, ideal" if est == "shots" else f"{dev}{' + ZNE (1, 3)' if zne == 'True' else ''}"
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    text = "\n".join(lines) + f"\n\n{PAPER}\n"
    (args.out / "hardware.md").write_text(text)
    print(text)
    plt = pyplot()
    if plt is None:
        return
    fig, ax = plt.subplots(figsize=(7, 4))
    for est, dev, zne in keys:
        pts = sorted(
            (int(r["shots"]), float(r["mean"])) for r in rows if (r["estimator"], r["device"], r["zne"]) == (est, dev, zne)
        )
        label = "ideal simulator" if est == "shots" else f"{dev}{' + ZNE' if zne == 'True' else ''}"
        ax.plot(*zip(*pts, strict=True), marker="o", ls="--" if zne == "True" else "-", label=label)
    ax.set_xscale("log", base=2)
    ax.set_xlabel("shots per circuit")
    ax.set_ylabel(f"mean return ({args.episodes} episodes)")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(args.out / "hardware.png", dpi=120)
    print(f"wrote {args.out / 'hardware.png'}")


if __name__ == "__main__":
    main()
