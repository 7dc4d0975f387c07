"""Gradient steps per second of BCQQ, with and without its fast paths, and of d3rlpy's DiscreteBCQ.

    python scripts/bench_training_step.py [--steps 3000] [--d3rlpy-python /path/to/venv/bin/python]

One thread, batch 32, a CartPole-v1 random buffer of 10,000 transitions (MlpPolicy 256x256, VQCPolicy with each gradient
method), and a VQCPolicy on LunarLander's shape (8 features, 4 actions: 8 qubits, the statevector path) on a random
buffer of that shape. The steps whose ratios are goals (MlpPolicy, VQCPolicy 4/2, SPSA, VQCPolicy 8/4) and the SPSA step
without its fast paths run in ``--rounds`` rounds of alternating blocks, so that every ratio comes from blocks that saw
the same load on a shared machine: the table gives their medians, the lines below it the ratios of every round. d3rlpy
pins an old gymnasium, so it lives in a virtual environment of its own: pass its Python and the same run measures it
(``scripts/_d3rlpy_step.py``) in blocks that alternate with blocks of an MlpPolicy step of its own, with the ratio of
every pair printed (its table column compares it with the other MlpPolicy median). Every figure comes from one run:
compare the ratios.
"""

from __future__ import annotations

import platform
import subprocess
import time
from pathlib import Path

import numpy as np
import torch as th
from _common import script_parser

from sb3_bcqq import BCQQ, collect_transitions, from_arrays


def make_model(buffer, policy: str, policy_kwargs: dict, lr: float, fast_paths: bool = True) -> BCQQ:
    model = BCQQ(
        policy,
        None,
        replay_buffer=buffer,
        learning_rate=lr,
        batch_size=32,
        seed=0,
        device="cpu",
        policy_kwargs=policy_kwargs,
        fast_paths=fast_paths,
    )
    model.learn(200, log_interval=0)
    return model


def rate(model: BCQQ, steps: int) -> float:
    start = time.perf_counter()
    model.learn(steps, log_interval=0, reset_num_timesteps=False)
    return steps / (time.perf_counter() - start)


def steps_per_second(buffer, steps: int, policy: str, policy_kwargs: dict, lr: float, fast_paths: bool = True) -> float:
    return rate(make_model(buffer, policy, policy_kwargs, lr, fast_paths), steps)


def interleaved_with_d3rlpy(python: Path, buffer, steps: int, rounds: int) -> tuple[list[float], list[float]]:
    """Steps per second of the MlpPolicy step and of d3rlpy's DiscreteBCQ in ``rounds`` alternating blocks."""
    script = Path(__file__).parent / "_d3rlpy_step.py"
    peer = subprocess.Popen([str(python), str(script), "--serve"], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    assert peer.stdin is not None and peer.stdout is not None

    def answer(prefix: str) -> str:  # the next line of the peer that starts with prefix (d3rlpy logs to stdout too)
        for line in peer.stdout:
            if line.startswith(prefix):
                return line[len(prefix) :].strip()
        raise RuntimeError(f"{script} ended without printing {prefix!r} (exit status {peer.wait()})")

    try:
        answer("ready")
        model = make_model(buffer, "MlpPolicy", {}, 1e-3)
        ours, theirs = [], []
        for _ in range(rounds):
            ours.append(rate(model, steps))
            peer.stdin.write(f"{steps}\n")
            peer.stdin.flush()
            theirs.append(float(answer("rate ")))
        return ours, theirs
    finally:
        peer.stdin.close()
        peer.wait()


def alternating(models: dict[str, tuple[BCQQ, int]], rounds: int) -> dict[str, list[float]]:
    """Steps per second of every model (with its block length in steps) in ``rounds`` rounds of one block each, so
    that the ratios between them come from blocks that saw the same load."""
    rates: dict[str, list[float]] = {name: [] for name in models}
    for _ in range(rounds):
        for name, (model, steps) in models.items():
            rates[name].append(rate(model, steps))
    return rates


def lunar_lander_shaped(n: int = 10_000):
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(n, 8)).astype(np.float32)
    return from_arrays(
        obs,
        rng.integers(0, 4, n),
        rng.normal(size=n),
        next_obs=np.roll(obs, -1, 0),
        terminated=rng.random(n) < 0.01,
        n_actions=4,
    )


def main() -> None:
    parser = script_parser(__doc__)
    parser.add_argument("--steps", type=int, default=3000, help="gradient steps per timed block")
    parser.add_argument("--d3rlpy-python", type=Path, default=None, help="the Python of a venv with d3rlpy installed")
    parser.add_argument("--rounds", type=int, default=5, help="rounds of alternating blocks (and of the d3rlpy pairing)")
    args = parser.parse_args()
    th.set_num_threads(1)
    buffer = collect_transitions("CartPole-v1", 10_000, seed=0)
    lunar = lunar_lander_shaped()
    n = args.steps
    paired = None
    if args.d3rlpy_python is not None:
        paired = interleaved_with_d3rlpy(args.d3rlpy_python, buffer, max(n // 3, 200), args.rounds)
    spsa = dict(vqc_kwargs=dict(gradient_method="spsa"), optimizer_kwargs=dict(amsgrad=True))
    # the steps whose ratios are goals, in alternating blocks
    blocks = alternating(
        {
            "mlp": (make_model(buffer, "MlpPolicy", {}, 1e-3), max(n // 3, 200)),
            "vqc": (make_model(buffer, "VQCPolicy", {}, 1e-2), max(n // 3, 200)),
            "spsa": (make_model(buffer, "VQCPolicy", spsa, 1e-2), max(n // 10, 100)),
            "spsa_plain": (make_model(buffer, "VQCPolicy", spsa, 1e-2, fast_paths=False), max(n // 10, 100)),
            "lunar": (make_model(lunar, "VQCPolicy", {}, 1e-3), max(n // 15, 100)),
        },
        args.rounds,
    )
    median = {name: float(np.median(values)) for name, values in blocks.items()}
    rows = [
        ("MlpPolicy 256x256 (Adam)", median["mlp"]),
        ("  the same, fast_paths=False", steps_per_second(buffer, n, "MlpPolicy", {}, 1e-3, fast_paths=False)),
        ("VQCPolicy backprop (Adam), CartPole 4/2", median["vqc"]),
        ("  the same, fast_paths=False", steps_per_second(buffer, n, "VQCPolicy", {}, 1e-2, fast_paths=False)),
        (
            "VQCPolicy parameter-shift",
            steps_per_second(
                buffer, max(n // 10, 100), "VQCPolicy", dict(vqc_kwargs=dict(gradient_method="parameter-shift")), 1e-2
            ),
        ),
        ("VQCPolicy SPSA K=32 (AMSGrad)", median["spsa"]),
        ("  the same, fast_paths=False", median["spsa_plain"]),
        ("VQCPolicy backprop (Adam), LunarLander's 8/4", median["lunar"]),
    ]
    if paired is not None:
        rows.append(("d3rlpy DiscreteBCQ 256x256", float(np.median(paired[1]))))
    mlp, vqc = rows[0][1], rows[2][1]
    print(f"{platform.processor() or platform.machine()}, torch {th.__version__}, 1 thread, batch 32")
    print("| agent | steps/s | ms/step | cost vs MlpPolicy | cost vs VQCPolicy 4/2 |\n|---|---|---|---|---|")
    for name, value in rows:
        print(f"| {name.strip()} | {value:.0f} | {1000 / value:.2f} | {mlp / value:.2f}x | {vqc / value:.2f}x |")
    print(f"\nStep cost ratios in each of {args.rounds} rounds of alternating blocks:")
    for label, slow, fast in (
        ("VQCPolicy 4/2 / MlpPolicy", "vqc", "mlp"),
        ("SPSA / MlpPolicy", "spsa", "mlp"),
        ("VQCPolicy 8/4 / 4/2", "lunar", "vqc"),
        ("SPSA / the same with fast_paths=False", "spsa", "spsa_plain"),
    ):
        ratios = ", ".join(f"{a / b:.2f}x" for a, b in zip(blocks[fast], blocks[slow], strict=True))
        print(f"  {label}: {ratios} (median {float(np.median(np.divide(blocks[fast], blocks[slow]))):.2f}x)")
    if paired is not None:
        ratios = ", ".join(f"{a / b:.2f}x" for a, b in zip(*paired, strict=True))
        median_ratio = float(np.median(np.divide(*paired)))
        label = "MlpPolicy / d3rlpy steps per second (blocks alternating with d3rlpy's)"
        print(f"  {label}: {ratios} (median {median_ratio:.2f}x)")


if __name__ == "__main__":
    main()
