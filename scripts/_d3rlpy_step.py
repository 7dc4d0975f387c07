"""d3rlpy's DiscreteBCQ steps per second on a random CartPole-v1 buffer of 10,000 transitions (batch 32, 256x256, one
thread); run with the Python of a venv that has d3rlpy (it pins an old gymnasium). Prints the rate on the last line.

    /path/to/d3rlpy-venv/bin/python scripts/_d3rlpy_step.py [STEPS]
"""

import sys
import time

import d3rlpy
import gymnasium as gym
import numpy as np
import torch

torch.set_num_threads(1)
steps = int(sys.argv[1]) if len(sys.argv) > 1 else 3000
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
start = time.perf_counter()
algo.fit(dataset, n_steps=steps, n_steps_per_epoch=steps, **kwargs)
print(steps / (time.perf_counter() - start))
