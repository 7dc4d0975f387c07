"""Gradient steps per second of BCQQ (MlpPolicy 256x256 and VQCPolicy), and of d3rlpy's DiscreteBCQ if installed.

    python scripts/bench_training_step.py [--steps 3000]

One thread (torch.set_num_threads(1)), batch 32, CartPole-v1 random buffer of 10,000 transitions; every figure from
the same run, so compare the ratios. Reported with the machine in README.md.
"""

from __future__ import annotations

import argparse
import platform
import time

import numpy as np
import torch as th

from sb3_bcqq import BCQQ, collect_transitions
from sb3_bcqq.data import buffer_arrays


def time_bcqq(buffer, steps: int, policy: str, policy_kwargs: dict, lr: float, plain: bool = False) -> float:
    """Gradient steps per second; ``plain``: ``fast_paths=False`` (no hand-written MLP backward, no joint kernel call
    for the VQCs, ``optimizer.step()`` instead of the fused Adam step): autograd through one network at a time."""
    model = BCQQ(
        policy,
        None,
        replay_buffer=buffer,
        learning_rate=lr,
        batch_size=32,
        seed=0,
        device="cpu",
        policy_kwargs=policy_kwargs,
        fast_paths=not plain,
    )
    model.learn(200, log_interval=0)
    start = time.perf_counter()
    model.learn(steps, log_interval=0, reset_num_timesteps=False)
    return steps / (time.perf_counter() - start)


def time_d3rlpy(buffer, steps: int) -> float | None:
    try:
        import d3rlpy
    except ImportError:
        return None
    data = buffer_arrays(buffer)
    terminals = data["terminated"].astype(np.float32)
    timeouts = data["truncated"].astype(np.float32)
    timeouts[-1] = 1.0
    dataset = d3rlpy.dataset.MDPDataset(data["obs"], data["action"], data["reward"], terminals, timeouts=timeouts)
    encoder = d3rlpy.models.VectorEncoderFactory(hidden_units=[256, 256])
    algo = d3rlpy.algos.DiscreteBCQConfig(batch_size=32, learning_rate=1e-3, encoder_factory=encoder).create(device="cpu:0")
    algo.build_with_dataset(dataset)
    start = time.perf_counter()
    algo.fit(
        dataset,
        n_steps=steps,
        n_steps_per_epoch=steps,
        show_progress=False,
        save_interval=10**9,
        logger_adapter=d3rlpy.logging.NoopAdapterFactory(),  # no d3rlpy_logs/ folder
    )
    return steps / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=3000)
    args = parser.parse_args()
    th.set_num_threads(1)
    buffer = collect_transitions("CartPole-v1", 10_000, seed=0)
    rows = [
        ("BCQQ MlpPolicy 256x256 (Adam)", time_bcqq(buffer, args.steps, "MlpPolicy", {}, 1e-3)),
        ("  the same, fast_paths=False", time_bcqq(buffer, args.steps, "MlpPolicy", {}, 1e-3, plain=True)),
        ("BCQQ VQCPolicy backprop (Adam)", time_bcqq(buffer, args.steps, "VQCPolicy", {}, 1e-2)),
        (
            "  the same, fast_paths=False",
            time_bcqq(buffer, args.steps, "VQCPolicy", {}, 1e-2, plain=True),
        ),
        (
            "BCQQ VQCPolicy parameter-shift",
            time_bcqq(
                buffer, max(args.steps // 10, 100), "VQCPolicy", dict(vqc_kwargs=dict(gradient_method="parameter-shift")), 1e-2
            ),
        ),
        (
            "BCQQ VQCPolicy SPSA K=32 (AMSGrad)",
            time_bcqq(
                buffer,
                max(args.steps // 3, 100),
                "VQCPolicy",
                dict(vqc_kwargs=dict(gradient_method="spsa"), optimizer_kwargs=dict(amsgrad=True)),
                1e-2,
            ),
        ),
    ]
    d3 = time_d3rlpy(buffer, args.steps)
    if d3 is not None:
        rows.append(("d3rlpy DiscreteBCQ 256x256", d3))
    mlp = rows[0][1]
    print(f"machine: {platform.processor() or platform.machine()}, torch {th.__version__}, 1 thread, batch 32")
    print(f"{'agent':40s} {'steps/s':>9s} {'ms/step':>8s} {'cost vs MLP':>12s}")
    for name, rate in rows:
        print(f"{name:40s} {rate:9.0f} {1000 / rate:8.2f} {mlp / rate:11.2f}x")


if __name__ == "__main__":
    main()
