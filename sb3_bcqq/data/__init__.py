"""Datasets: collection with behaviour policies, SB3 replay buffers, ``.npz`` files, experts."""

from sb3_bcqq.data.buffers import buffer_arrays, load_npz, n_transitions, save_npz, validate_buffer
from sb3_bcqq.data.collect import collect_transitions
from sb3_bcqq.data.experts import CartPoleExpert, noisy_expert_transitions

__all__ = [
    "CartPoleExpert",
    "buffer_arrays",
    "collect_transitions",
    "load_npz",
    "n_transitions",
    "noisy_expert_transitions",
    "save_npz",
    "validate_buffer",
]
