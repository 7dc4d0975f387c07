"""d3rlpy's DiscreteBCQ steps per second on a random CartPole-v1 buffer of 10,000 transitions (batch 32, 256x256, one
thread); run with the Python of a venv that has d3rlpy (it pins an old gymnasium). Prints the rate on the last line.
With ``--serve`` it prints ``ready`` once warm, then times a block of N steps for every N read from stdin and prints
``rate R`` for each (``scripts/bench_training_step.py`` interleaves these blocks with its own).

    /path/to/d3rlpy-venv/bin/python scripts/_d3rlpy_step.py [STEPS | --serve]
"""

import sys
import time

import d3rlpy
import gymnasium as gym
import numpy as np
import torch

torch.set_num_threads(1)
serve = sys.argv[1:] == ["--serve"]
steps = int(sys.argv[1]) if len(sys.argv) > 1 and not serve else 3000
env = gym.make("CartPole-v1")
rng = np.random.default_rng(0)
obs_list, actions, rewards, terminals, timeouts = [], [], [], [], []
obs, _ = env.reset(seed=0)
for i in range(10_000):
    action = int(rng.integers(2))
    nxt, reward, terminated, truncated, _ = env.step(action)
    obs_list.append(obs)
    actions.append(action)
    rewards.append(reward)
    terminals.append(float(terminated))
    timeouts.append(float(truncated or (i == 9_999 and not terminated)))
    obs = nxt
    if terminated or truncated:
        obs, _ = env.reset()
dataset = d3rlpy.dataset.MDPDataset(
    np.array(obs_list, np.float32),
    np.array(actions),
    np.array(rewards, np.float32),
    np.array(terminals, np.float32),
    timeouts=np.array(timeouts, np.float32),
)
encoder = d3rlpy.models.VectorEncoderFactory(hidden_units=[256, 256])
algo = d3rlpy.algos.DiscreteBCQConfig(batch_size=32, learning_rate=1e-3, encoder_factory=encoder).create(device="cpu:0")
algo.build_with_dataset(dataset)
kwargs = dict(show_progress=False, save_interval=10**9, logger_adapter=d3rlpy.logging.NoopAdapterFactory())
algo.fit(dataset, n_steps=200, n_steps_per_epoch=200, **kwargs)


def rate(n: int) -> float:
    start = time.perf_counter()
    algo.fit(dataset, n_steps=n, n_steps_per_epoch=n, **kwargs)
    return n / (time.perf_counter() - start)


if serve:
    print("ready", flush=True)
    for line in sys.stdin:
        print(f"rate {rate(int(line))}", flush=True)  # d3rlpy logs to stdout too: the reader looks for this prefix
else:
    print(rate(steps))
