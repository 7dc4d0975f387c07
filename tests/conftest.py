import sys
from pathlib import Path

import pytest
import torch as th
from stable_baselines3.common.logger import KVWriter, Logger

sys.path.insert(0, str(Path(__file__).parent))

from sb3_bcqq import collect_transitions


@pytest.fixture(autouse=True)
def _one_thread():
    th.set_num_threads(1)


@pytest.fixture(scope="session")
def cartpole_buffer():
    return collect_transitions("CartPole-v1", 300, seed=0)


class Capture(KVWriter):
    """Keeps every dump of an SB3 logger: ``dumps`` is a list of ``(step, {key: value})``."""

    def __init__(self):
        self.dumps = []

    def write(self, key_values, key_excluded, step=0):
        self.dumps.append((step, dict(key_values)))

    def close(self):
        pass

    def last(self, key):
        """The value of ``key`` in the last dump that has it."""
        for _, values in reversed(self.dumps):
            if key in values:
                return values[key]
        raise KeyError(key)


def capture_logs(model) -> Capture:
    """Route a model's logger to a :class:`Capture` (SB3's ``set_logger``)."""
    capture = Capture()
    model.set_logger(Logger(folder=None, output_formats=[capture]))
    return capture
