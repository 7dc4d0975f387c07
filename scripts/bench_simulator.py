"""Forward+backward time of the paper's circuit (4 qubits, 5 layers, cyclic re-uploading, Z0Z1/Z2Z3 readout) at
batch 32 and 1024, one thread: our kernel, an MLP 4-256-256-2 for scale, and PennyLane (default.qubit with
backprop and broadcasting; lightning.qubit with adjoint) when installed (``pip install -e .[benchmarks]``).

    python scripts/bench_simulator.py [--repeats 200]

All figures come from one run; compare the ratios.
"""

from __future__ import annotations

import argparse
import math
import time

import torch as th

from sb3_bcqq.quantum import VQC


def timeit(fn, repeats: int) -> float:
    for _ in range(max(3, repeats // 10)):
        fn()
    start = time.perf_counter()
    for _ in range(repeats):
        fn()
    return (time.perf_counter() - start) / repeats * 1e3


def pennylane_step(batch: int, device_name: str, diff_method: str):
    try:
        import pennylane as qml
    except ImportError:
        return None
    dev = qml.device(device_name, wires=4)

    @qml.qnode(dev, interface="torch", diff_method=diff_method)
    def circuit(x, w):
        for layer in range(5):
            for k in range(4):
                qml.RX(x[..., (k - layer) % 4], wires=k)
            for k in range(4):
                qml.RY(w[layer, k, 0], wires=k)
                qml.RZ(w[layer, k, 1], wires=k)
            for k in range(3):
                qml.CZ(wires=[k, k + 1])
        return [qml.expval(qml.PauliZ(0) @ qml.PauliZ(1)), qml.expval(qml.PauliZ(2) @ qml.PauliZ(3))]

    w = (th.rand(5, 4, 2, dtype=th.float64) * math.pi).requires_grad_()
    x = th.randn(batch, 4, dtype=th.float64)

    def step():
        out = th.stack(circuit(x, w), dim=-1)
        out.sum().backward()

    return step


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=200)
    args = parser.parse_args()
    th.set_num_threads(1)
    th.manual_seed(0)
    vqc = VQC()
    mlp = th.nn.Sequential(th.nn.Linear(4, 256), th.nn.ReLU(), th.nn.Linear(256, 256), th.nn.ReLU(), th.nn.Linear(256, 2))
    print(f"torch {th.__version__}, 1 thread; forward + backward in ms")
    print(
        f"{'batch':>6s} {'sb3-bcqq VQC':>13s} {'MLP 256x256':>12s} {'PL default.qubit':>17s} {'PL lightning':>13s} "
        f"{'speed-up vs default.qubit':>26s}"
    )
    for batch in (32, 1024):
        x = th.randn(batch, 4)

        def ours(x=x):
            vqc.zero_grad()
            vqc(x).sum().backward()

        def classical(x=x):
            mlp.zero_grad()
            mlp(x).sum().backward()

        t_ours = timeit(ours, args.repeats)
        t_mlp = timeit(classical, args.repeats)
        peers = []
        for name, method in (("default.qubit", "backprop"), ("lightning.qubit", "adjoint")):
            step = pennylane_step(batch, name, method)
            peers.append(None if step is None else timeit(step, max(3, args.repeats // (20 if batch == 32 else 100))))
        fmt = lambda t: "n/a" if t is None else f"{t:.3f}"  # noqa: E731
        ratio = "n/a (pennylane not installed)" if peers[0] is None else f"{peers[0] / t_ours:.0f}x"
        print(f"{batch:6d} {t_ours:13.3f} {t_mlp:12.3f} {fmt(peers[0]):>17s} {fmt(peers[1]):>13s} {ratio:>26s}")


if __name__ == "__main__":
    main()
