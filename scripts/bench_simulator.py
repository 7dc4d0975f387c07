"""Forward+backward time of the paper's circuit (4 qubits, 5 layers, cyclic re-uploading, Z0Z1/Z2Z3 readout) at
batch 32 and 1024, one thread: our kernel, an MLP 4-256-256-2 for scale, and the peers that are installed
(``pip install -e .[benchmarks]``): PennyLane default.qubit (backprop, broadcasting) and lightning.qubit (adjoint),
and qiskit-machine-learning's ``EstimatorQNN`` + ``TorchConnector`` (batch 32 only: about 20 s per call).

    python scripts/bench_simulator.py [--repeats 1000] [--no-qiskit]

All figures come from one run; compare the ratios. Each figure is the median of 5 trials (3 for PennyLane, 1 for
Qiskit), each trial the mean over its repeats. Every peer runs the same circuit on the same weights and inputs as
ours; the largest difference of its values from ours is printed.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch as th

from sb3_bcqq.quantum import VQC


def timeit(fn, repeats: int, trials: int = 5, warmup: int | None = None) -> float:
    """Median over ``trials`` of the mean time of ``repeats`` calls, in ms (the median damps a shared machine's
    bursts; each trial is a mean, so it is not the best case)."""
    for _ in range(max(3, repeats // 10) if warmup is None else warmup):
        fn()
    means = []
    for _ in range(trials):
        start = time.perf_counter()
        for _ in range(repeats):
            fn()
        means.append((time.perf_counter() - start) / repeats * 1e3)
    return statistics.median(means)


def pennylane_peer(vqc: VQC, x: th.Tensor, device_name: str, diff_method: str):
    """``(step, values)`` of the paper's circuit in PennyLane (float64, PennyLane's precision), or ``None``."""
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

    w = vqc.weights.detach().double().clone().requires_grad_()
    x = x.double()

    def step():
        w.grad = None
        th.stack(circuit(x, w), dim=-1).sum().backward()

    with th.no_grad():
        values = th.stack(circuit(x, w), dim=-1)
    return step, values


def qiskit_peer(vqc: VQC, x: th.Tensor):
    """``(step, values)`` of the same circuit as qiskit-machine-learning's ``EstimatorQNN`` (exported from our gate
    list) behind its ``TorchConnector``, or ``None`` if it is not installed."""
    try:
        from qiskit_machine_learning.connectors import TorchConnector
        from qiskit_machine_learning.neural_networks import EstimatorQNN

        from sb3_bcqq.hardware import to_qiskit
    except ImportError:
        return None
    exported = to_qiskit(vqc, bind_weights=False, include_output_weights=False)
    qnn = EstimatorQNN(
        circuit=exported.circuit,
        observables=exported.observables,
        input_params=list(exported.inputs),
        weight_params=list(exported.weights),
    )
    model = TorchConnector(qnn, initial_weights=vqc.weights.detach().double().reshape(-1).numpy())
    x = x.double()

    def step():
        model.zero_grad()
        model(x).sum().backward()

    with th.no_grad():
        values = model(x)
    return step, values


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=1000, help="calls per trial of our kernel and the MLP")
    parser.add_argument("--no-qiskit", action="store_true", help="skip qiskit-machine-learning (about 1 min)")
    args = parser.parse_args()
    th.set_num_threads(1)
    th.manual_seed(0)
    vqc = VQC()  # the paper's 42 parameters; the peers compute <O> without the 2 output weights
    mlp = th.nn.Sequential(th.nn.Linear(4, 256), th.nn.ReLU(), th.nn.Linear(256, 256), th.nn.ReLU(), th.nn.Linear(256, 2))
    print(f"torch {th.__version__}, 1 thread; forward + backward in ms")
    print(
        f"{'batch':>6s} {'sb3-bcqq VQC':>13s} {'MLP 256x256':>12s} {'PL default.qubit':>17s} {'PL lightning':>13s} "
        f"{'qiskit-ml EstimatorQNN':>23s} {'speed-up vs default.qubit':>26s}"
    )
    agreement = []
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
        with th.no_grad():
            reference = vqc.double().expectations(x.double())
            vqc.float()
        peers = []
        for name, method in (("default.qubit", "backprop"), ("lightning.qubit", "adjoint")):
            peer = pennylane_peer(vqc, x, name, method)
            repeats = max(3, args.repeats // (50 if batch == 32 else 500))
            if name == "lightning.qubit":
                repeats = 3  # about 0.16 s and 5 s per call
            peers.append(None if peer is None else timeit(peer[0], repeats, trials=3))
            if peer is not None:
                agreement.append((f"PennyLane {name}, batch {batch}", float((peer[1] - reference).abs().max())))
        peer = None if args.no_qiskit or batch != 32 else qiskit_peer(vqc, x)
        peers.append(None if peer is None else timeit(peer[0], 1, trials=1, warmup=1))
        if peer is not None:
            agreement.append(
                (f"qiskit-machine-learning EstimatorQNN, batch {batch}", float((peer[1] - reference).abs().max()))
            )
        fmt = lambda t: "n/a" if t is None else f"{t:.3f}"  # noqa: E731
        ratio = "n/a (pennylane not installed)" if peers[0] is None else f"{peers[0] / t_ours:.0f}x"
        print(
            f"{batch:6d} {t_ours:13.3f} {t_mlp:12.3f} {fmt(peers[0]):>17s} {fmt(peers[1]):>13s} {fmt(peers[2]):>23s} "
            f"{ratio:>26s}"
        )
    for name, diff in agreement:
        print(f"max |values - ours| (float64): {name}: {diff:.1e}")


if __name__ == "__main__":
    main()
