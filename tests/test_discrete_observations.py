"""Discrete observations (``Discrete``, ``MultiDiscrete``): stored as state indices, seen by the networks one-hot, as SB3
does; training on them equals training on their one-hot encoding (gymnasium's ``FlattenObservation``)."""

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from gymnasium.wrappers import FlattenObservation
from stable_baselines3.common.buffers import ReplayBuffer

from sb3_bcqq import BCQQ, collect_transitions, evaluate_seeded, from_arrays
from sb3_bcqq.data import buffer_arrays, load_npz, save_npz


def lake() -> gym.Env:
    return gym.make("FrozenLake-v1", is_slippery=False)


class Grid(gym.Env):
    """A MultiDiscrete ``(column of 3, clock of 4)`` world: action 1 moves one column right (cyclic); reward 1 for
    the action that matches the column's parity; 10 steps."""

    observation_space = spaces.MultiDiscrete([3, 4])
    action_space = spaces.Discrete(2)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t, self.state = 0, np.array([int(self.np_random.integers(3)), 0])
        return self.state.copy(), {}

    def step(self, action):
        self.t += 1
        self.state = np.array([(self.state[0] + int(action)) % 3, self.t % 4])
        return self.state.copy(), float(action == self.state[0] % 2), self.t >= 10, False, {}


def trained_parameters(buffer, policy, policy_kwargs, steps):
    model = BCQQ(policy, None, replay_buffer=buffer, seed=0, learning_rate=3e-3, policy_kwargs=policy_kwargs)
    model.learn(steps)
    return model, {k: v.clone() for k, v in model.policy.state_dict().items()}


@pytest.mark.parametrize(
    "make_env, policy, policy_kwargs",
    [
        (lake, "MlpPolicy", dict(net_arch=[16])),
        (lake, "VQCPolicy", dict(vqc_kwargs=dict(n_qubits=4))),
        (Grid, "VQCPolicy", dict(vqc_kwargs=dict(n_qubits=4))),
    ],
)
def test_training_on_discrete_observations_equals_training_on_their_one_hot_encoding(make_env, policy, policy_kwargs):
    native = collect_transitions(make_env(), 300, seed=0)
    flat = collect_transitions(FlattenObservation(make_env()), 300, seed=0)  # the same transitions, one-hot
    space = make_env().observation_space
    indices = buffer_arrays(native)["obs"]
    assert indices.shape == (300, len(np.atleast_1d(space.sample())))  # stored as state indices
    assert np.array_equal(np.stack([spaces.flatten(space, s.astype(np.int64)) for s in indices]), buffer_arrays(flat)["obs"])
    model, ours = trained_parameters(native, policy, policy_kwargs, 30)
    reference, theirs = trained_parameters(flat, policy, policy_kwargs, 30)
    assert model.policy.n_features == reference.policy.n_features == spaces.flatdim(space)
    assert ours.keys() == theirs.keys() and all(th.equal(ours[k], theirs[k]) for k in ours)
    states = np.unique(indices, axis=0)[:, 0] if isinstance(space, spaces.Discrete) else np.unique(indices, axis=0)
    one_hot = np.stack([spaces.flatten(space, np.asarray(s, dtype=np.int64)) for s in states])
    assert np.array_equal(model.predict(states, deterministic=True)[0], reference.predict(one_hot, deterministic=True)[0])


def test_a_frozen_lake_is_solved_from_random_data_and_saved_as_it_was(tmp_path):
    buffer = collect_transitions(lake(), 2000, seed=0)
    model = BCQQ(
        "MlpPolicy", lake(), replay_buffer=buffer, seed=0, learning_rate=3e-3, gamma=0.9, policy_kwargs=dict(net_arch=[32, 32])
    )
    model.learn(2000)
    assert evaluate_seeded(model, lake(), n_episodes=2).tolist() == [1.0, 1.0]  # the goal, in the fewest steps
    features = model.policy.features(th.tensor([[5.0], [14.0]]))
    assert th.equal(features, th.eye(16)[[5, 14]])
    assert model.predict(14, deterministic=True)[0] == 2  # right, into the goal
    actions = model.predict(np.arange(16), deterministic=True)[0]
    model.save(tmp_path / "lake.zip")
    loaded = BCQQ.load(tmp_path / "lake.zip")
    assert loaded.observation_space == spaces.Discrete(16)
    assert np.array_equal(loaded.predict(np.arange(16), deterministic=True)[0], actions)
    for data in (buffer, collect_transitions(Grid(), 40, seed=1)):  # a .npz keeps the space and every value
        back = load_npz(save_npz(data, tmp_path / "data"))
        assert back.observation_space == data.observation_space
        assert all(np.array_equal(v, buffer_arrays(back)[k]) for k, v in buffer_arrays(data).items())


def test_discrete_observations_are_checked():
    obs, action, reward = [0, 1, 15], [0, 1, 0], [0.0, 0.0, 1.0]
    lake_space = spaces.Discrete(16)
    for bad, message in (([0, 1, 16], r"obs\[2\] = \[16.0\] is no state of .* Discrete\(16\)"), ([0, 1.5, 2], r"obs\[1\]")):
        with pytest.raises(ValueError, match=message):
            from_arrays(bad, action, reward, next_obs=[1, 2, 3], n_actions=4, observation_space=lake_space)
    with pytest.raises(ValueError, match=r"next_obs\[0\] = \[-1.0\]"):
        from_arrays(obs, action, reward, next_obs=[-1, 2, 3], n_actions=4, observation_space=lake_space)
    with pytest.raises(ValueError, match=r"stores observations of shape \(2,\), the observations have \(3,\)"):
        from_arrays(
            np.zeros((3, 3)), action, reward, next_obs=np.zeros((3, 3)), n_actions=4, observation_space=Grid.observation_space
        )
    with pytest.raises(ValueError, match=r"counted from 0, got Discrete\(16, start=1\).*FlattenObservation"):
        from_arrays(obs, action, reward, next_obs=obs, n_actions=4, observation_space=spaces.Discrete(16, start=1))
    with pytest.raises(ValueError, match="one-dimensional MultiDiscrete"):
        from_arrays(
            np.zeros((3, 4)),
            action,
            reward,
            next_obs=np.zeros((3, 4)),
            n_actions=4,
            observation_space=spaces.MultiDiscrete([[2, 2], [2, 2]]),
        )
    data = from_arrays(obs, action, reward, next_obs=[1, 2, 3], n_actions=4, observation_space=lake_space)
    with pytest.raises(ValueError, match=r"\(Discrete\(16\), Discrete\(4\)\) do not match the env's \(Discrete\(64\)"):
        BCQQ("MlpPolicy", gym.make("FrozenLake-v1", map_name="8x8"), replay_buffer=data)
    written = ReplayBuffer(4, lake_space, spaces.Discrete(4), handle_timeout_termination=True)
    written.add(np.array([3]), np.array([20]), np.array([1]), np.array([0.0]), np.array([False]), [{}])
    with pytest.raises(
        ValueError, match=r"holds \[20.0\] in 'next_obs' at transition 0, which is no state of .*Discrete\(16\)"
    ):
        BCQQ("MlpPolicy", None, replay_buffer=written).learn(1)
    assert written.next_observations[0, 0, 0] == 20  # reported, never altered


def test_binary_observations_are_seen_as_bits_and_kept_in_npz(tmp_path):
    bits = np.array([[0, 1, 1], [1, 0, 0], [1, 1, 0], [0, 0, 1]])
    for space in (spaces.MultiBinary(3), spaces.MultiBinary([3])):
        data = from_arrays(bits, [0, 1, 0, 1], [0.0, 1.0, 0.0, 1.0], next_obs=bits[::-1], n_actions=2, observation_space=space)
        model = BCQQ("VQCPolicy", None, replay_buffer=data, seed=0)
        assert model.policy.n_features == 3 and th.equal(model.policy.features(th.as_tensor(bits)), th.as_tensor(bits).float())
        model.learn(5)
        back = load_npz(save_npz(data, tmp_path / "bits"))
        assert back.observation_space == space and np.array_equal(back.observations, data.observations)
    with pytest.raises(ValueError, match=r"obs\[0\] = \[0.0, 2.0, 1.0\] is no state of the observation space MultiBinary"):
        from_arrays([[0, 2, 1]], [0], [0.0], next_obs=[[0, 1, 1]], n_actions=2, observation_space=spaces.MultiBinary(3))
