"""Small helpers shared by the rest of the package: space checks, the seed, count and number checks, envs made with
their keyword arguments, the fused Adam step, optional imports and the one "model or callable -> action function"
adapter."""

from sb3_bcqq.common.actions import action_function
from sb3_bcqq.common.imports import require
from sb3_bcqq.common.optim import FusedAdamStep
from sb3_bcqq.common.seeds import is_count, is_number, is_seed
from sb3_bcqq.common.spaces import check_spaces

__all__ = ["FusedAdamStep", "action_function", "check_spaces", "is_count", "is_number", "is_seed", "require"]
