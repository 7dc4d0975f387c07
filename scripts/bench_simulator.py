"""Forward + backward time of the paper's circuit family (n qubits, 5 layers, cyclic re-uploading, Z0Z1 / Z2Z3 readout)
at batch 32 and 1024, one thread: our kernel (the path it chooses, and both paths where they are both sensible), an MLP
4-256-256-2 for scale, and the peers that are installed (``pip install -e .[benchmarks]``): PennyLane default.qubit
(backprop, broadcasting) and lightning.qubit (adjoint), and qiskit-machine-learning's ``EstimatorQNN`` +
``TorchConnector`` (4 qubits, batch 32).

    python scripts/bench_simulator.py [--qubits 4 6 8 10 12] [--repeats 200] [--no-qiskit] [--no-lightning]
    python scripts/bench_simulator.py --qubits 14 16 18 20 --batches 32 --no-qiskit   # up to the qubit budget

Beyond ``--max-default-qubits`` (16) default.qubit is left out (minutes and tens of GB per call), and the last
column compares with lightning.qubit. From 18 qubits ours is timed on fewer calls (3 trials of one call).

Every figure comes from one run: compare the ratios. Ours and PennyLane default.qubit (the goal's ratio) are timed in
alternating rounds (5 at the small sizes, 3 or 1 at the large), so that both see the same load on a shared machine:
the table gives the median time of each and the median of the rounds' ratios. The other figures are medians of
trials (5 for ours, 3 for the peers), each trial the mean over its repeats. Every peer runs the same circuit on the
same weights and inputs as ours; the largest difference of its values from ours is printed. ``--profile`` adds, per
size, the torch ops of one call of ours and the share of their time in matrix products (what limits it: dispatch, or
arithmetic).
"""

from __future__ import annotations

import argparse
import platform
import statistics
import time

import numpy as np
import torch as th
from _common import script_parser

from sb3_bcqq.quantum import VQC
from sb3_bcqq.quantum.budget import max_qubits


def timeit(fn, repeats: int, trials: int = 5, warmup: int | None = None) -> float:
    """Median over ``trials`` of the mean time of ``repeats`` calls, in ms."""
    for _ in range(max(2, repeats // 10) if warmup is None else warmup):
        fn()
    means = []
    for _ in range(trials):
        start = time.perf_counter()
        for _ in range(repeats):
            fn()
        means.append((time.perf_counter() - start) / repeats * 1e3)
    return statistics.median(means)


def interleaved(ours_fn, ours_repeats: int, peer_fn, peer_repeats: int, rounds: int) -> tuple[float, float, float]:
    """``(ours, peer, ratio)``: the medians of both times (ms) and of the per-round ratio peer / ours, over ``rounds``
    rounds that each time ``ours_repeats`` calls of ours, then ``peer_repeats`` calls of the peer, so that both see the
    same load on a shared machine. Each side's timing in a round follows warm-up calls of its own (a tenth of its
    repeats, at least one), so that neither is timed on the caches and allocator state the other left behind."""
    ours_times, peer_times = [], []
    for _ in range(rounds):
        ours_times.append(timeit(ours_fn, ours_repeats, trials=1, warmup=max(1, ours_repeats // 10)))
        peer_times.append(timeit(peer_fn, peer_repeats, trials=1, warmup=max(1, peer_repeats // 10)))
    ratios = [b / a for a, b in zip(ours_times, peer_times, strict=True)]
    return statistics.median(ours_times), statistics.median(peer_times), statistics.median(ratios)


def ours(vqc: VQC, x: th.Tensor):
    def step():
        vqc.zero_grad()
        vqc(x).sum().backward()

    return step


def pennylane_peer(vqc: VQC, x: th.Tensor, device_name: str, diff_method: str):
    """``(step, values)`` of the same circuit in PennyLane (float64), or ``None`` if it is not installed."""
    try:
        import pennylane as qml
    except ImportError:
        return None
    n = vqc.n_qubits
    dev = qml.device(device_name, wires=n)
    observables = vqc.circuit.observables

    @qml.qnode(dev, interface="torch", diff_method=diff_method)
    def circuit(x, w):
        for layer in range(vqc.n_layers):
            for k in range(n):
                qml.RX(x[..., (k - layer) % n], wires=k)
            for k in range(n):
                qml.RY(w[layer, k, 0], wires=k)
                qml.RZ(w[layer, k, 1], wires=k)
            for k in range(n - 1):
                qml.CZ(wires=[k, k + 1])
        return [qml.expval(qml.prod(*[qml.PauliZ(k) for k in obs])) for obs in observables]

    w = vqc.weights.detach().double().clone().requires_grad_()
    x = x.double()

    def step():
        w.grad = None
        th.stack(circuit(x, w), dim=-1).sum().backward()

    with th.no_grad():
        values = th.stack(circuit(x, w), dim=-1)
    return step, values


def qiskit_peer(vqc: VQC, x: th.Tensor):
    """``(step, values)`` of the circuit as qiskit-machine-learning's ``EstimatorQNN`` behind its ``TorchConnector``."""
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


def profile_call(step) -> str:
    """Torch ops of one call, and the share of their time in matrix products."""
    from torch.profiler import profile

    step()
    with profile() as prof:
        for _ in range(5):
            step()
    events = [e for e in prof.key_averages() if e.key.startswith("aten::")]
    total = sum(e.self_cpu_time_total for e in events)
    products = sum(e.self_cpu_time_total for e in events if e.key in ("aten::bmm", "aten::mm", "aten::addmm", "aten::matmul"))
    calls = sum(e.count for e in events) / 5
    return f"{calls:.0f} aten ops per call, {products / max(total, 1):.0%} of their time in matrix products"


def _arguments() -> argparse.Namespace:
    parser = script_parser(__doc__)
    parser.add_argument("--qubits", type=int, nargs="+", default=[4, 6, 8, 10, 12], help="circuit sizes")
    parser.add_argument("--batches", type=int, nargs="+", default=[32, 1024], help="inputs per call")
    parser.add_argument("--repeats", type=int, default=200, help="calls per trial of our kernel at 4 qubits (fewer above)")
    parser.add_argument("--no-qiskit", action="store_true", help="skip qiskit-machine-learning (about 1 min)")
    parser.add_argument("--no-lightning", action="store_true", help="skip PennyLane lightning.qubit (slow at batch 1024)")
    parser.add_argument("--max-default-qubits", type=int, default=16, help="leave default.qubit out above this size")
    parser.add_argument("--profile", action="store_true", help="the torch ops of one call of ours per size")
    args = parser.parse_args()
    limit = max_qubits()
    if not all(1 <= n <= limit for n in args.qubits):
        parser.error(f"--qubits must lie in 1..{limit} (the simulator's budget), got {args.qubits}")
    for name in ("batches", "repeats", "max_default_qubits"):
        if min(np.atleast_1d(getattr(args, name))) < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    return args


def main() -> None:
    args = _arguments()
    th.set_num_threads(1)
    print(f"{platform.processor() or platform.machine()}, torch {th.__version__}, 1 thread; forward + backward in ms")
    header = (
        f"{'qubits':>6s} {'batch':>6s} {'path':>12s} {'sb3-bcqq':>10s} {'other path':>11s} {'MLP':>8s} "
        f"{'PL default':>11s} {'PL lightning':>13s} {'qiskit-ml':>10s} {'vs default.qubit':>17s} {'vs lightning':>13s}"
    )
    print(header)
    agreement = []
    mlp = th.nn.Sequential(th.nn.Linear(4, 256), th.nn.ReLU(), th.nn.Linear(256, 256), th.nn.ReLU(), th.nn.Linear(256, 2))
    for n in args.qubits:
        th.manual_seed(0)
        readout = [(0, 1), (2, 3)] if n >= 4 else None  # CartPole's Z0Z1, Z2Z3 where there are four qubits
        vqc = VQC(n_qubits=n, n_layers=5, n_outputs=2, observables=readout)
        path = vqc.kernel.path_name
        other_path = "statevector" if path == "fused" else ("fused" if n <= 8 else None)
        other = None if other_path is None else VQC(n_qubits=n, n_layers=5, n_outputs=2, path=other_path, observables=readout)
        if other is not None:
            other.load_state_dict(vqc.state_dict())
        scale = max(1, 4 ** max(0, n - 6) // 4)
        repeats = max(3, args.repeats // scale)
        for batch in args.batches:
            x = th.randn(batch, n)
            our_repeats = max(3, repeats // (8 if batch > 32 else 1))
            t_other = None if other is None else timeit(ours(other, x), our_repeats)
            t_mlp = timeit(ours(mlp, th.randn(batch, 4)), 200) if n == args.qubits[0] else None
            with th.no_grad():
                reference = vqc.double().expectations(x.double())
                vqc.float()
            peers, ratio_value = [], None
            for name, method in (("default.qubit", "backprop"), ("lightning.qubit", "adjoint")):
                if name == "lightning.qubit" and (args.no_lightning or (batch > 32 and n > 8)):
                    peers.append(None)
                    continue
                if name == "default.qubit" and n > args.max_default_qubits:
                    peers.append(None)
                    continue
                peer = pennylane_peer(vqc, x, name, method)
                cost = 2 ** max(0, n - 6) * (batch / 32)
                reps = 3 if name == "default.qubit" and cost <= 4 else 1
                if peer is not None and name == "default.qubit":  # the goal's ratio: in alternating rounds
                    rounds = 5 if cost <= 4 else 3 if cost <= 16 else 1
                    t_ours, t_peer, ratio_value = interleaved(ours(vqc, x), our_repeats, peer[0], reps, rounds)
                    peers.append(t_peer)
                else:
                    peers.append(None if peer is None else timeit(peer[0], reps, trials=3 if cost <= 16 else 1, warmup=1))
                if peer is not None:
                    agreement.append(
                        (f"PennyLane {name}, {n} qubits, batch {batch}", float((peer[1] - reference).abs().max()))
                    )
            if ratio_value is None:  # no default.qubit to alternate with
                if n >= 18:  # seconds per call
                    t_ours = timeit(ours(vqc, x), 1, trials=3, warmup=1)
                else:
                    t_ours = timeit(ours(vqc, x), our_repeats)
            peer = None if args.no_qiskit or batch != 32 or n != 4 else qiskit_peer(vqc, x)
            peers.append(None if peer is None else timeit(peer[0], 1, trials=1, warmup=1))
            if peer is not None:
                agreement.append(
                    (f"qiskit-machine-learning, {n} qubits, batch {batch}", float((peer[1] - reference).abs().max()))
                )

            def fmt(t):
                return "-" if t is None else f"{t:.3f}" if t < 10 else f"{t:,.1f}"

            ratio = "-" if ratio_value is None else f"{ratio_value:.1f}x"
            vs_lightning = "-" if peers[1] is None else f"{peers[1] / t_ours:.1f}x"
            print(
                f"{n:6d} {batch:6d} {path:>12s} {fmt(t_ours):>10s} {fmt(t_other):>11s} {fmt(t_mlp):>8s} {fmt(peers[0]):>11s} "
                f"{fmt(peers[1]):>13s} {fmt(peers[2]):>10s} {ratio:>17s} {vs_lightning:>13s}",
                flush=True,
            )
            if args.profile and batch == 32:
                print(f"       {profile_call(ours(vqc, x))}")
    for name, diff in agreement:
        print(f"max |values - ours| (float64): {name}: {diff:.1e}")


if __name__ == "__main__":
    main()
