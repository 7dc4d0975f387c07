"""Datasets: SB3 replay buffers from arrays, ``.npz`` files, Minari and d3rlpy datasets; collection with behaviour
policies; the CartPole expert; subsets drawn by a seed; validation and the packed tensors training samples from."""

from sb3_bcqq.data.adapters import (
    from_arrays,
    from_d3rlpy,
    from_minari,
    load_file,
    load_npz,
    npz_env_id,
    save_npz,
    to_minari,
)
from sb3_bcqq.data.buffers import (
    PackedTransitions,
    RowSampler,
    TransitionBatch,
    buffer_arrays,
    check_matching_spaces,
    check_replay_buffer,
    n_transitions,
    validate_buffer,
)
from sb3_bcqq.data.collect import collect_transitions
from sb3_bcqq.data.experts import CartPoleExpert, noisy_expert_transitions
from sb3_bcqq.data.subsets import sample_subset

__all__ = [
    "CartPoleExpert",
    "PackedTransitions",
    "RowSampler",
    "TransitionBatch",
    "buffer_arrays",
    "check_matching_spaces",
    "check_replay_buffer",
    "collect_transitions",
    "from_arrays",
    "from_d3rlpy",
    "from_minari",
    "load_file",
    "load_npz",
    "n_transitions",
    "noisy_expert_transitions",
    "npz_env_id",
    "sample_subset",
    "save_npz",
    "to_minari",
    "validate_buffer",
]
