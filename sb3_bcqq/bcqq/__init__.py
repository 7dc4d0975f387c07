"""The BCQQ algorithm: discrete batch-constrained Q-learning with MLP or VQC networks."""

from sb3_bcqq.bcqq.bcqq import BCQQ
from sb3_bcqq.bcqq.policies import BCQQPolicy, MlpPolicy, VQCPolicy

__all__ = ["BCQQ", "BCQQPolicy", "MlpPolicy", "VQCPolicy"]
