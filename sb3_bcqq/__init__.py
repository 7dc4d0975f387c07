"""sb3-bcqq: offline discrete BCQ with variational quantum circuits (BCQQ) for Stable-Baselines3."""

from sb3_bcqq.bcqq import BCQQ, BCQQPolicy, MlpPolicy, VQCPolicy
from sb3_bcqq.data import (
    CartPoleExpert,
    collect_transitions,
    from_arrays,
    from_d3rlpy,
    from_minari,
    load_file,
    load_npz,
    noisy_expert_transitions,
    save_npz,
    to_minari,
)
from sb3_bcqq.evaluation import SeededEvalCallback, evaluate_seeded, run_until_failure
from sb3_bcqq.quantum import VQC, set_estimates

__version__ = "0.2.0"

__all__ = [
    "BCQQ",
    "VQC",
    "BCQQPolicy",
    "CartPoleExpert",
    "MlpPolicy",
    "SeededEvalCallback",
    "VQCPolicy",
    "collect_transitions",
    "evaluate_seeded",
    "from_arrays",
    "from_d3rlpy",
    "from_minari",
    "load_file",
    "load_npz",
    "noisy_expert_transitions",
    "run_until_failure",
    "save_npz",
    "set_estimates",
    "to_minari",
]
