"""sb3-bcqq: offline discrete BCQ with variational quantum circuits (BCQQ) for Stable-Baselines3."""

from sb3_bcqq.bcqq import BCQQ
from sb3_bcqq.data import CartPoleExpert, collect_transitions, load_npz, save_npz
from sb3_bcqq.policies import BCQQPolicy, MlpPolicy, VQCPolicy
from sb3_bcqq.quantum import VQC

__version__ = "0.1.0"

__all__ = [
    "BCQQ",
    "VQC",
    "BCQQPolicy",
    "CartPoleExpert",
    "MlpPolicy",
    "VQCPolicy",
    "collect_transitions",
    "load_npz",
    "save_npz",
]
