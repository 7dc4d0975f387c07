"""Bring your own data: arrays, .npz files, Minari and d3rlpy datasets as SB3 replay buffers, and back to Minari."""

import pathlib
import re
import warnings
from types import SimpleNamespace

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces

from sb3_bcqq import BCQQ, collect_transitions, from_arrays, from_d3rlpy, from_minari, load_npz, save_npz, to_minari
from sb3_bcqq.data import buffer_arrays, n_transitions, sample_subset
from sb3_bcqq.data.buffers import episode_bounds

DATA = pathlib.Path(__file__).parent / "data"


@pytest.fixture
def minari_store(tmp_path, monkeypatch):
    """A private local Minari store (MINARI_DATASETS_PATH)."""
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    return tmp_path / "minari"


def test_arrays_in_sb3_column_layout_and_flat():
    rng = np.random.default_rng(0)
    n = 30
    obs, next_obs = rng.normal(size=(n, 3)), rng.normal(size=(n, 3))
    action, reward = rng.integers(0, 4, n), rng.normal(size=n)
    terminated = rng.random(n) < 0.1
    flat = from_arrays(obs, action, reward, next_obs=next_obs, terminated=terminated, n_actions=4)
    column = from_arrays(obs, action[:, None], reward[:, None], next_obs=next_obs, terminated=terminated[:, None], n_actions=4)
    a, b = buffer_arrays(flat), buffer_arrays(column)
    assert all(np.array_equal(a[k], b[k]) for k in a)
    assert flat.action_space == spaces.Discrete(4) and n_transitions(flat) == n
    np.testing.assert_array_equal(a["action"], action)
    np.testing.assert_allclose(a["obs"], obs.astype(np.float32))
    model = BCQQ("MlpPolicy", None, replay_buffer=column, policy_kwargs=dict(net_arch=[8]))
    model.learn(3)
    assert model.action_space.n == 4


def _vec_env_buffers(n_envs: int = 3, size: int = 25, steps: int = 47):
    """SB3 buffers filled as DQN fills them from a ``VecEnv`` (the terminal observation as the next one), a regular and
    a memory-optimised one, ``size`` rows of ``n_envs`` transitions each, with the log of each env's transitions."""
    from stable_baselines3.common.buffers import ReplayBuffer
    from stable_baselines3.common.vec_env import DummyVecEnv

    env = DummyVecEnv([lambda: gym.make("CartPole-v1", max_episode_steps=15)] * n_envs)
    env.seed(0)
    env.action_space.seed(0)
    kept = ReplayBuffer(size * n_envs, env.observation_space, env.action_space, n_envs=n_envs)
    compact = ReplayBuffer(
        size * n_envs, env.observation_space, env.action_space, n_envs=n_envs, optimize_memory_usage=True,
        handle_timeout_termination=False,
    )  # fmt: skip
    log: list[list[tuple]] = [[] for _ in range(n_envs)]
    obs = env.reset()
    for _ in range(steps):
        actions = np.array([env.action_space.sample() for _ in range(n_envs)])
        new_obs, rewards, dones, infos = env.step(actions)
        next_obs = new_obs.copy()
        for i in np.flatnonzero(dones):
            next_obs[i] = infos[i]["terminal_observation"]
        for buffer in (kept, compact):
            buffer.add(obs, next_obs, actions, rewards, dones, infos)
        for i in range(n_envs):
            truncated = bool(infos[i].get("TimeLimit.truncated", False))
            log[i].append((obs[i], actions[i], rewards[i], next_obs[i], bool(dones[i]) and not truncated, truncated))
        obs = new_obs
    return kept, compact, log


def test_a_buffer_filled_from_a_vec_env_reads_env_by_env_oldest_first(minari_store):
    kept, compact, log = _vec_env_buffers()
    assert kept.full and kept.pos == 22  # 47 steps in 25 rows: wrapped
    expected = [row for rows in log for row in rows[-25:]]  # each env's last 25 transitions, in order
    data = buffer_arrays(kept)
    assert n_transitions(kept) == len(data["action"]) == 75
    for column, key in enumerate(("obs", "action", "reward", "next_obs", "terminated", "truncated")):
        np.testing.assert_array_equal(data[key], np.array([row[column] for row in expected], dtype=data[key].dtype))
    assert data["truncated"].any() and data["terminated"].any()
    # every episode a run of one env's rows: the env boundaries and each episode's end
    ends = sum(int(row[4] or row[5]) for row in expected) + sum(not (rows[-1][4] or rows[-1][5]) for rows in log)
    assert len(episode_bounds(data)) == ends
    # memory-optimised: the row at pos is left out (its observation is the row before's next one), time limits read
    # as terminal, and an episode's last next observation is the next episode's first
    out = buffer_arrays(compact)
    expected = [row for rows in log for row in rows[-24:]]
    assert n_transitions(compact) == len(out["action"]) == 72
    for column, key in enumerate(("obs", "action", "reward")):
        np.testing.assert_array_equal(out[key], np.array([row[column] for row in expected], dtype=out[key].dtype))
    done = np.array([row[4] or row[5] for row in expected])
    np.testing.assert_array_equal(out["terminated"], done)
    assert not out["truncated"].any()
    following = np.array([row[3] for row in expected], dtype=np.float32)
    np.testing.assert_array_equal(out["next_obs"][~done], following[~done])
    starts = [k + 1 for k in np.flatnonzero(done) if k % 24 != 23]  # a done row followed by a row of its own env
    np.testing.assert_array_equal(out["next_obs"][np.array(starts) - 1], out["obs"][starts])
    model = BCQQ("MlpPolicy", None, replay_buffer=compact, policy_kwargs=dict(net_arch=[8]))
    model.learn(3)
    exported = to_minari(kept, "cartpole/vec-v0", env="CartPole-v1")  # its episodes, as they were played
    assert exported.total_episodes == len(episode_bounds(data)) and exported.total_steps == 75
    with pytest.warns(UserWarning, match="memory-optimised SB3 buffer keeps no episode's last observation"):
        to_minari(compact, "cartpole/compact-v0", env="CartPole-v1")
    from stable_baselines3.common.buffers import DictReplayBuffer

    nested = DictReplayBuffer(4, spaces.Dict(a=spaces.Box(-1, 1, (2,))), spaces.Discrete(2))
    with pytest.raises(ValueError, match=r"DictReplayBuffer of dict observations .*FlattenObservation"):
        buffer_arrays(nested)


def test_next_observations_from_the_episode_order():
    data = buffer_arrays(collect_transitions(gym.make("CartPole-v1", max_episode_steps=8), 30, seed=1))
    assert data["truncated"].any() and data["terminated"].any() is not None
    with pytest.warns(UserWarning, match=r"rows have no known next observation .truncated, or the last row. and are left out"):
        derived = from_arrays(
            data["obs"],
            data["action"],
            data["reward"],
            terminated=data["terminated"],
            truncated=data["truncated"],
            n_actions=2,
        )
    out = buffer_arrays(derived)
    keep = data["terminated"] | ~(data["truncated"] | (np.arange(30) == 29))
    np.testing.assert_array_equal(out["obs"], data["obs"][keep])
    chained = ~out["terminated"]
    np.testing.assert_array_equal(out["next_obs"][chained], data["next_obs"][keep][chained])  # the true next states


def test_arrays_are_refused_with_the_reason():
    obs, action, reward = np.zeros((5, 2)), np.array([0, 1, 2, 1, 0]), np.zeros(5)
    with pytest.raises(ValueError, match=r"number of actions is unknown: pass n_actions="):
        from_arrays(obs, action, reward, next_obs=obs)
    with pytest.raises(ValueError, match=r"actions must lie in 0..1 for 2 actions, got 0..2"):
        from_arrays(obs, action, reward, next_obs=obs, n_actions=2)
    for n in (3.5, 0, "3"):  # 3.5 was taken as 3
        with pytest.raises(ValueError, match=f"n_actions must be an integer >= 1, got {n!r}"):
            from_arrays(obs, action, reward, next_obs=obs, n_actions=n)
    with pytest.raises(ValueError, match=r"reward has 4 rows, obs has 5"):
        from_arrays(obs, action, reward[:4], next_obs=obs, n_actions=3)
    with pytest.raises(ValueError, match=r"action must have shape \(N,\) or \(N, 1\)"):
        from_arrays(obs, np.zeros((5, 2)), reward, next_obs=obs, n_actions=3)
    with pytest.raises(ValueError, match="integer action indices"):
        from_arrays(obs, action + 0.5, reward, next_obs=obs, n_actions=3)
    with pytest.raises(ValueError, match="terminated="):
        from_arrays(obs, action, reward, n_actions=3)
    with pytest.raises(ValueError, match="disagree"):
        from_arrays(obs, action, reward, next_obs=obs, n_actions=3, action_space=spaces.Discrete(4))
    with pytest.raises(ValueError, match="discrete action space"):
        from_arrays(obs, action, reward, next_obs=obs, action_space=spaces.Box(-1, 1, (2,)))
    with pytest.raises(ValueError, match=r"terminated must hold booleans or 0 / 1, got 0.3 in row 2"):
        from_arrays(obs, action, reward, next_obs=obs, terminated=[0, 1, 0.3, 0, 1], n_actions=3)
    with pytest.raises(ValueError, match=r"truncated must hold booleans or 0 / 1, got nan in row 0"):
        from_arrays(obs, action, reward, next_obs=obs, truncated=np.full(5, np.nan), n_actions=3)
    for next_obs in (obs[:4], obs[:, :1], obs.reshape(5, 1, 2)):  # (5, 1, 2) is not reshaped into (5, 2) in silence
        shape = re.escape(str(next_obs.shape))
        with pytest.raises(ValueError, match=r"next_obs must have the shape of obs \(5, 2\) .*got " + shape):
            from_arrays(obs, action, reward, next_obs=next_obs, n_actions=3)
    flags = buffer_arrays(from_arrays(obs, action, reward, next_obs=obs, terminated=[0.0, 1.0, 1, 0, True], n_actions=3))
    np.testing.assert_array_equal(flags["terminated"], [False, True, True, False, True])


def test_npz_round_trip_and_the_action_count_rule(tmp_path):
    (tmp_path / "notes.npz").write_text("not arrays")
    with pytest.raises(ValueError, match=r"notes.npz is not an .npz file \(a zip archive of arrays"):
        load_npz(tmp_path / "notes.npz")
    buffer = collect_transitions("Acrobot-v1", 50, seed=0)
    path = save_npz(buffer, tmp_path / "acrobot")
    assert path.name == "acrobot.npz"
    loaded = load_npz(path)
    original, back = buffer_arrays(buffer), buffer_arrays(loaded)
    assert all(np.array_equal(original[k], back[k]) for k in original)
    assert loaded.env_id == "Acrobot-v1" and loaded.action_space.n == 3
    with np.load(path) as f:
        assert set(f.files) >= {"obs", "action", "reward", "next_obs", "terminated", "truncated", "n_actions", "env_id"}
    # a file without n_actions: data that never used action 2 must not become a 2-action model
    data = {k: v for k, v in original.items()}
    data["action"] = np.minimum(data["action"], 1)
    np.savez(tmp_path / "bare.npz", **data)
    with pytest.raises(ValueError, match=r"does not record the number of actions: pass n_actions="):
        load_npz(tmp_path / "bare.npz")
    assert load_npz(tmp_path / "bare.npz", n_actions=3).action_space.n == 3
    np.savez(tmp_path / "bad.npz", obs=np.zeros((2, 4)))
    with pytest.raises(ValueError, match="missing arrays"):
        load_npz(tmp_path / "bad.npz")


def test_a_minari_dataset_made_by_its_data_collector_trains(minari_store):
    import minari

    env = minari.DataCollector(gym.make("CartPole-v1"))
    env.reset(seed=0)
    for _ in range(4):
        done = False
        while not done:
            _, _, terminated, truncated, _ = env.step(env.action_space.sample())
            done = terminated or truncated
        env.reset()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        dataset = env.create_dataset("cartpole/collector-v0", algorithm_name="random")
    steps = dataset.total_steps
    for source in (dataset, "cartpole/collector-v0"):  # the object, and the id in the local store
        buffer = from_minari(source)
        assert n_transitions(buffer) == steps and buffer.env_id == "CartPole-v1"
    data = buffer_arrays(buffer)
    assert data["terminated"].sum() == 4  # every episode ends in a terminal state
    model = BCQQ("VQCPolicy", None, replay_buffer=buffer, seed=0)
    model.learn(10)
    assert model.env_id == "CartPole-v1"


def test_to_minari_and_back_is_the_same_data(minari_store):
    buffer = collect_transitions("CartPole-v1", 120, seed=0)
    dataset = to_minari(buffer, "cartpole/random-v0", env="CartPole-v1", algorithm_name="random")
    assert dataset.total_steps == 120 and dataset.spec.env_spec.id == "CartPole-v1"
    assert (minari_store / "cartpole" / "random-v0").is_dir()
    back = from_minari("cartpole/random-v0")
    a, b = buffer_arrays(buffer), buffer_arrays(back)
    assert all(np.array_equal(a[k], b[k]) for k in a)
    BCQQ("MlpPolicy", None, replay_buffer=back, policy_kwargs=dict(net_arch=[8])).learn(5)
    assert n_transitions(from_minari(minari_store / "cartpole" / "random-v0")) == 120  # a dataset folder works too
    with pytest.raises(ValueError, match=r"The buffer's spaces .* are not those of the env Acrobot-v1 .*; record the env"):
        to_minari(buffer, "cartpole/acrobot-v0", env=gym.make("Acrobot-v1"))  # it was written, recording Acrobot
    with pytest.raises(ValueError, match=r"A Minari dataset id is NAMESPACE/NAME-vVERSION, .* got 'cartpole/random'"):
        to_minari(buffer, "cartpole/random", env="CartPole-v1")  # Minari's own TypeError
    assert sorted(p.name for p in (minari_store / "cartpole").iterdir()) == ["namespace_metadata.json", "random-v0"]


def test_discrete_observations_to_minari_and_back_are_the_same_data(minari_store):
    buffer = collect_transitions("FrozenLake-v1", 60, seed=0)
    dataset = to_minari(buffer, "lake/random-v0", env="FrozenLake-v1")
    assert dataset.observation_space == gym.spaces.Discrete(16)
    assert np.array_equal(next(dataset.iterate_episodes()).observations[:3], buffer.observations[:3, 0, 0])
    back = from_minari("lake/random-v0")
    assert back.observation_space == buffer.observation_space
    a, b = buffer_arrays(buffer), buffer_arrays(back)
    assert all(np.array_equal(a[k], b[k]) for k in a)


def _expected_d3rlpy_transitions():
    """The transitions of the fixture (written by d3rlpy 2.8.1 from these arrays): d3rlpy's own rule, one row per step
    except the last step of an episode that ended without termination."""
    with np.load(DATA / "d3rlpy_cartpole_source.npz") as f:
        src = {k: f[k] for k in f.files}
    ends = np.flatnonzero((src["terminals"] + src["timeouts"]) > 0)
    rows, start = [], 0
    for end in ends:
        for t in range(start, end + 1):
            if t == end and not src["terminals"][t]:
                continue
            nxt = src["observations"][t + 1] if t < end else src["observations"][t]
            cut = t == end - 1 and not src["terminals"][end]  # the episode's last kept row, bootstrapped
            rows.append((src["observations"][t], src["actions"][t], src["rewards"][t], nxt, bool(src["terminals"][t]), cut))
        start = end + 1
    return src, rows


def test_a_d3rlpy_dump_file_trains_without_d3rlpy():
    _src, rows = _expected_d3rlpy_transitions()
    with pytest.warns(UserWarning, match="end without termination"):
        buffer = from_d3rlpy(DATA / "d3rlpy_cartpole.h5", n_actions=2)
    data = buffer_arrays(buffer)
    assert len(rows) == n_transitions(buffer) == 39  # d3rlpy's transition_count for this dataset
    np.testing.assert_array_equal(data["obs"], np.array([r[0] for r in rows]))
    np.testing.assert_array_equal(data["action"], np.array([r[1] for r in rows]))
    np.testing.assert_array_equal(data["terminated"], np.array([r[4] for r in rows]))
    np.testing.assert_array_equal(data["truncated"], np.array([r[5] for r in rows]))
    assert data["truncated"].sum() >= 1  # the fixture has an episode cut by a time limit
    assert len(episode_bounds(data)) == int(data["terminated"].sum() + data["truncated"].sum())  # its episodes, kept
    live = ~data["terminated"]
    np.testing.assert_array_equal(data["next_obs"][live], np.array([r[3] for r in rows])[live])
    with pytest.raises(ValueError, match="number of actions is unknown"):
        from_d3rlpy(DATA / "d3rlpy_cartpole.h5")  # the file does not record it
    with pytest.raises(ValueError, match=r"d3rlpy_cartpole_source.npz is not a d3rlpy dataset file \(an HDF5 file"):
        from_d3rlpy(DATA / "d3rlpy_cartpole_source.npz", n_actions=2)  # h5py's "file signature not found"
    with pytest.raises(FileNotFoundError, match=r"No d3rlpy dataset file at .*missing\.h5"):
        from_d3rlpy(DATA / "missing.h5", n_actions=2)
    BCQQ("MlpPolicy", None, replay_buffer=buffer, policy_kwargs=dict(net_arch=[8])).learn(5)


def test_a_d3rlpy_dataset_object_is_read_through_its_episodes():
    """d3rlpy's ``MDPDataset`` API (``episodes`` with ``observations``, ``actions``, ``rewards``, ``terminated``;
    ``dataset_info.action_size``), rebuilt from the fixture's source arrays, as d3rlpy's EpisodeGenerator cuts them."""
    src, _rows = _expected_d3rlpy_transitions()
    ends = np.flatnonzero((src["terminals"] + src["timeouts"]) > 0)
    episodes, start = [], 0
    for end in ends:
        cut = slice(start, end + 1)
        episodes.append(
            SimpleNamespace(
                observations=src["observations"][cut],
                actions=src["actions"][cut].reshape(-1, 1),
                rewards=src["rewards"][cut].reshape(-1, 1),
                terminated=bool(src["terminals"][end]),
            )
        )
        start = end + 1
    dataset = SimpleNamespace(episodes=episodes, dataset_info=SimpleNamespace(action_size=2))
    with pytest.warns(UserWarning):
        from_object = buffer_arrays(from_d3rlpy(dataset))
    with pytest.warns(UserWarning):
        from_file = buffer_arrays(from_d3rlpy(DATA / "d3rlpy_cartpole.h5", n_actions=2))
    assert all(np.array_equal(from_object[k], from_file[k]) for k in from_file)
    with pytest.raises(ValueError, match="action_size=2, got n_actions=3"):
        from_d3rlpy(dataset, n_actions=3)
    with pytest.raises(TypeError, match="Expected a d3rlpy dataset"):
        from_d3rlpy(42)


def _numbered_episodes(lengths):
    """Episodes whose every observation is its row number, so that a row of a subset names the row it came from."""
    rows = sum(lengths)
    obs = np.arange(rows, dtype=np.float32).reshape(-1, 1)
    ends = np.cumsum(lengths) - 1
    terminated = np.zeros(rows, dtype=bool)
    terminated[ends] = True
    next_obs = obs + 1
    return from_arrays(obs, np.arange(rows) % 2, np.ones(rows), next_obs=next_obs, terminated=terminated, n_actions=2), ends


def test_a_seed_draws_a_subset_of_episodes_or_transitions():
    buffer, ends = _numbered_episodes([5, 3, 7, 4, 6])
    starts = np.concatenate([[0], ends[:-1] + 1])
    whole = buffer_arrays(buffer)
    for seed in range(4):
        rows = buffer_arrays(sample_subset(buffer, 12, seed, unit="episodes"))["obs"][:, 0].astype(int)
        assert len(rows) == 12
        # episodes one after another from their first row; all of each but the last one taken, which is cut
        pieces = np.split(rows, np.flatnonzero(np.diff(rows) != 1) + 1)
        assert all(piece[0] in starts for piece in pieces)
        assert all(piece[-1] in ends for piece in pieces[:-1])
        drawn = buffer_arrays(sample_subset(buffer, 12, seed, unit="transitions"))
        picked = drawn["obs"][:, 0].astype(int)
        assert len(set(picked)) == 12 and np.all(np.diff(picked) > 0)  # distinct rows, in their stored order
        for key in ("action", "reward", "next_obs", "terminated", "truncated"):  # each row whole, as stored
            np.testing.assert_array_equal(drawn[key], whole[key][picked])
    first = buffer_arrays(sample_subset(buffer, 12, 0))["obs"]
    np.testing.assert_array_equal(buffer_arrays(sample_subset(buffer, 12, 0))["obs"], first)  # the seed fixes it
    assert not np.array_equal(buffer_arrays(sample_subset(buffer, 12, 1))["obs"], first)
    with pytest.raises(ValueError, match=r"n must be an integer in 1..24 \(fewer than the 25 transitions of the buffer"):
        sample_subset(buffer, 25, 0)
    with pytest.raises(ValueError, match=r"unit must be one of \('episodes', 'transitions'\), got 'rows'"):
        sample_subset(buffer, 5, 0, unit="rows")
    with pytest.raises(ValueError, match="The buffer holds one episode, so every seed would draw the same rows by epis"):
        sample_subset(_numbered_episodes([9])[0], 5, 0)
