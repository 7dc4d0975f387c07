"""The circuit as data: the re-uploading rules, the readout rule, and the qubit budget."""

import time

import numpy as np
import pytest
import torch as th
from gymnasium import spaces

from sb3_bcqq import BCQQ, from_arrays
from sb3_bcqq.quantum import VQC, build_circuit
from sb3_bcqq.quantum.budget import MAX_AMPLITUDES, check_qubit_budget, max_qubits
from sb3_bcqq.quantum.circuit import default_observables, parse_observables


def test_the_papers_cyclic_map_and_gate_order():
    maps = build_circuit(4, 5, 2, "cyclic").feature_map()
    assert maps == [{k: (k - layer) % 4 for k in range(4)} for layer in range(5)]
    assert maps[1] == {0: 3, 1: 0, 2: 1, 3: 2}
    assert build_circuit(4, 5, 2, "standard").feature_map() == [{k: k for k in range(4)}] * 5
    assert build_circuit(4, 5, 2, "none").feature_map() == [{k: k for k in range(4)}]
    gates = build_circuit(4, 2, 2, "cyclic").gates
    assert [g.name for g in gates[:12]] == ["rx"] * 4 + ["ry"] * 4 + ["rz"] * 4
    assert [g.wires for g in gates[12:15]] == [(0, 1), (1, 2), (2, 3)]
    assert gates[4].weight == 0 and gates[8].weight == 1 and gates[5].weight == 2  # weights[l, k, j] -> (l*n+k)*2+j


def test_more_features_than_qubits_are_uploaded_in_consecutive_chunks():
    maps = build_circuit(4, 3, 2, "cyclic", n_inputs=8).feature_map()
    assert [sorted(m.values()) for m in maps] == [[0, 1, 2, 3], [4, 5, 6, 7], [0, 1, 2, 3]]
    assert maps[1] == {0: 4, 1: 5, 2: 6, 3: 7}
    maps = build_circuit(2, 3, 3, "cyclic", n_inputs=6).feature_map()  # Acrobot's 6 features on 2 qubits
    assert [m[0] for m in maps] == [0, 2, 4] and {f for m in maps for f in m.values()} == set(range(6))
    maps = build_circuit(4, 5, 2, "cyclic", n_inputs=5).feature_map()  # one more input than qubits: roll by one
    assert maps[1] == {0: 4, 1: 0, 2: 1, 3: 2}
    maps = build_circuit(3, 2, 5, "cyclic", n_inputs=2).feature_map()  # fewer inputs: each on several qubits
    assert maps == [{0: 0, 1: 1, 2: 0}, {0: 1, 1: 0, 2: 1}]
    with pytest.raises(ValueError, match=r"never uploads inputs \[4, 5, 6, 7\].*n_layers >= 2.*input_map='linear'"):
        build_circuit(4, 1, 2, "cyclic", n_inputs=8)
    with pytest.raises(ValueError, match="'standard' encoding"):
        build_circuit(4, 5, 2, "standard", n_inputs=8)


def test_the_readout_rule_gives_distinct_observables_for_any_action_count():
    assert default_observables(4, 2) == ((0, 1), (2, 3))  # the paper
    assert default_observables(6, 3) == ((0, 1), (2, 3), (4, 5))
    assert default_observables(4, 3) == ((0, 1), (2,), (3,))
    assert default_observables(8, 4) == ((0, 1), (2, 3), (4, 5), (6, 7))
    assert default_observables(2, 3) == ((0,), (1,), (0, 1))  # MountainCar: 2 features, 3 actions
    assert default_observables(3, 5) == ((0,), (1,), (2,), (0, 1), (0, 2))
    for n in range(1, 6):
        for a in range(1, 2**n):
            obs = default_observables(n, a)
            assert len(obs) == a == len({frozenset(o) for o in obs})
    with pytest.raises(ValueError, match=r"2 qubits have only 3 distinct Z-string observables.*at least 3 qubits"):
        default_observables(2, 4)
    assert parse_observables(["ZZII", "IIZZ"], 4) == ((0, 1), (2, 3))
    with pytest.raises(ValueError, match="characters"):
        parse_observables(["ZXII"], 4)
    with pytest.raises(ValueError, match="not distinct"):
        build_circuit(2, 1, 2, observables=["ZI", "ZI"])
    assert parse_observables([0, (1, 2), np.int64(3), [0, 3]], 4) == ((0,), (1, 2), (3,), (0, 3))  # a wire is its Z
    for bad in ([(0.5,), (2,)], [True, 2]):  # 0.5 is no wire (int() would make it wire 0)
        with pytest.raises(ValueError, match=r"must be a Z-string, a tuple of wire numbers or one wire number"):
            parse_observables(bad, 4)
    with pytest.raises(ValueError, match=r"observables must be a list with one Z-string .* per output, got 'ZZII'"):
        parse_observables("ZZII", 4)  # a lone string, not a list of observables


def test_circuit_sizes_must_be_integers():
    for kwargs in (dict(n_qubits=2.5), dict(n_layers="5"), dict(n_layers=2.0), dict(n_outputs=True), dict(n_inputs=2.5)):
        ((name, value),) = kwargs.items()
        with pytest.raises(ValueError, match=f"{name} must be an integer, got {value!r}"):
            VQC(**kwargs)  # 2.5 qubits were a TypeError, '5' layers a comparison error
    assert VQC(n_qubits=np.int64(3), n_layers=np.int32(2), n_outputs=2).circuit.n_qubits == 3


def test_distinct_observables_give_distinct_outputs():
    th.manual_seed(0)
    vqc = VQC(n_qubits=3, n_layers=3, n_outputs=7).double()  # all seven Z-strings of 3 qubits
    values = vqc(th.rand(20, 3, dtype=th.float64) * 3)
    for a in range(7):
        for b in range(a + 1, 7):
            assert not th.allclose(values[:, a], values[:, b])


def test_the_qubit_budget_refuses_quickly_and_says_what_to_do():
    check_qubit_budget(20)
    check_qubit_budget(10, density_matrix=True)
    assert MAX_AMPLITUDES == 2**20 and (max_qubits(), max_qubits(density_matrix=True)) == (20, 10)
    with pytest.raises(ValueError, match=r"A VQC on 21 qubits needs 32 MiB for the state vector") as err:
        check_qubit_budget(21)
    for hint in ("n_qubits=8", "input_map='linear'", "FlattenObservation", "MlpPolicy", "limit of 20 qubits"):
        assert hint in str(err.value)
    with pytest.raises(ValueError, match=r"11 qubits needs 64 MiB for the density matrix"):
        VQC(n_qubits=11, n_layers=1, n_outputs=1, noise=__import__("sb3_bcqq.quantum.noise").quantum.noise.NoiseModel())
    start = time.perf_counter()
    with pytest.raises(ValueError, match="A VQC on 5000 qubits"):
        VQC(n_qubits=5000)
    assert time.perf_counter() - start < 1.0


def test_image_observations_get_the_budget_message_within_a_second():
    image = spaces.Box(0, 255, (84, 84, 3), np.uint8)
    rng = np.random.default_rng(0)
    obs = rng.integers(0, 255, (4, 84, 84, 3)).astype(np.float32)
    buffer = from_arrays(obs, [0, 1, 0, 1], np.zeros(4), next_obs=obs, n_actions=2, observation_space=image)
    start = time.perf_counter()
    with pytest.raises(ValueError, match=r"A VQC on 21168 qubits \(one per observation feature: 21168 features\)"):
        BCQQ("VQCPolicy", None, replay_buffer=buffer)
    assert time.perf_counter() - start < 1.0
    BCQQ("MlpPolicy", None, replay_buffer=buffer, policy_kwargs=dict(net_arch=[8]))  # the suggested alternative works
