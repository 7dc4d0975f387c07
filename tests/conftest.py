import sys
from pathlib import Path

import pytest
import torch as th

sys.path.insert(0, str(Path(__file__).parent))

from sb3_bcqq import collect_transitions


@pytest.fixture(autouse=True)
def _one_thread():
    th.set_num_threads(1)


@pytest.fixture(scope="session")
def cartpole_buffer():
    return collect_transitions("CartPole-v1", 300, seed=0)
