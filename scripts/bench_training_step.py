"""Gradient steps per second of BCQQ, with and without its fast paths, and of d3rlpy's DiscreteBCQ.

    python scripts/bench_training_step.py [--steps 3000] [--d3rlpy-python /path/to/venv/bin/python]

One thread, batch 32, a CartPole-v1 random buffer of 10,000 transitions (MlpPolicy 256x256, VQCPolicy with each
gradient method), and a VQCPolicy on LunarLander's shape (8 features, 4 actions: 8 qubits, the statevector path) on a
random buffer of that shape. d3rlpy pins an old gymnasium, so it lives in a virtual environment of its own: pass its
Python and the same run measures it (``scripts/_d3rlpy_step.py``). Every figure comes from one run: compare the ratios.
"""

from __future__ import annotations

import argparse
import platform
import subprocess
import time
from pathlib import Path

import numpy as np
import torch as th

from sb3_bcqq import BCQQ, collect_transitions, from_arrays


def steps_per_second(buffer, steps: int, policy: str, policy_kwargs: dict, lr: float, fast_paths: bool = True) -> float:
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
    start = time.perf_counter()
    model.learn(steps, log_interval=0, reset_num_timesteps=False)
    return steps / (time.perf_counter() - start)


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
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--d3rlpy-python", type=Path, default=None, help="the Python of a venv with d3rlpy installed")
    args = parser.parse_args()
    th.set_num_threads(1)
    buffer = collect_transitions("CartPole-v1", 10_000, seed=0)
    lunar = lunar_lander_shaped()
    n = args.steps
    rows = [
        ("MlpPolicy 256x256 (Adam)", steps_per_second(buffer, n, "MlpPolicy", {}, 1e-3)),
        ("  the same, fast_paths=False", steps_per_second(buffer, n, "MlpPolicy", {}, 1e-3, fast_paths=False)),
        ("VQCPolicy backprop (Adam), CartPole 4/2", steps_per_second(buffer, n, "VQCPolicy", {}, 1e-2)),
        ("  the same, fast_paths=False", steps_per_second(buffer, n, "VQCPolicy", {}, 1e-2, fast_paths=False)),
        (
            "VQCPolicy parameter-shift",
            steps_per_second(
                buffer, max(n // 10, 100), "VQCPolicy", dict(vqc_kwargs=dict(gradient_method="parameter-shift")), 1e-2
            ),
        ),
        (
            "VQCPolicy SPSA K=32 (AMSGrad)",
            steps_per_second(
                buffer,
                max(n // 3, 100),
                "VQCPolicy",
                dict(vqc_kwargs=dict(gradient_method="spsa"), optimizer_kwargs=dict(amsgrad=True)),
                1e-2,
            ),
        ),
        ("VQCPolicy backprop (Adam), LunarLander's 8/4", steps_per_second(lunar, max(n // 5, 200), "VQCPolicy", {}, 1e-3)),
    ]
    if args.d3rlpy_python is not None:
        script = Path(__file__).parent / "_d3rlpy_step.py"
        out = subprocess.run([str(args.d3rlpy_python), str(script), str(n)], capture_output=True, text=True, check=True)
        rows.append(("d3rlpy DiscreteBCQ 256x256", float(out.stdout.strip().splitlines()[-1])))
    mlp, vqc = rows[0][1], rows[2][1]
    print(f"{platform.processor() or platform.machine()}, torch {th.__version__}, 1 thread, batch 32")
    print("| agent | steps/s | ms/step | cost vs MlpPolicy | cost vs VQCPolicy 4/2 |\n|---|---|---|---|---|")
    for name, rate in rows:
        print(f"| {name.strip()} | {rate:.0f} | {1000 / rate:.2f} | {mlp / rate:.2f}x | {vqc / rate:.2f}x |")


if __name__ == "__main__":
    main()
