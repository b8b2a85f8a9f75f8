"""D4RL and Minari readers / writers: round trips, hand-built files, corrupt files."""

import json
import os

import h5py
import numpy as np
import pytest

from dstacks_jax.data import (
    DatasetError, Episodes, check_dims, load_episodes, read_d4rl_hdf5, read_minari,
    write_d4rl_hdf5, write_minari)


def _episodes(goals=False, unfinished_tail=True, seed=0):
    rng = np.random.default_rng(seed)
    n = 40
    term = np.zeros(n, bool)
    term[[6, 20]] = True
    to = np.zeros(n, bool)
    to[29] = True
    if not unfinished_tail:
        to[-1] = True
    return Episodes.from_flat(rng.normal(size=(n, 5)), rng.uniform(-1, 1, (n, 2)),
                              rng.normal(size=n), term, to,
                              goals=rng.normal(size=(n, 2)) if goals else None,
                              metadata={"env": "hopper", "dims": {"obs": 5}, "n": 3})


def _assert_same(a, b):
    for k in ("observations", "actions", "rewards", "terminals", "timeouts", "episode_starts",
              "episode_lengths"):
        np.testing.assert_array_equal(getattr(a, k), getattr(b, k), err_msg=k)
        assert getattr(a, k).dtype == getattr(b, k).dtype, k
    if a.goals is None:
        assert b.goals is None
    else:
        np.testing.assert_array_equal(a.goals, b.goals)


@pytest.mark.parametrize("goals", [False, True])
def test_d4rl_round_trip_exact(tmp_path, goals):
    ep = _episodes(goals=goals)
    path = tmp_path / "data.hdf5"
    write_d4rl_hdf5(path, ep, metadata={"seed": 7})
    back = read_d4rl_hdf5(path)
    _assert_same(ep, back)
    assert back.metadata == {"env": "hopper", "dims": {"obs": 5}, "n": 3, "seed": 7}
    _assert_same(ep, load_episodes(str(path)))
    with h5py.File(path) as f:
        assert ("infos/goal" in f) == goals and f["rewards"].shape == (40,)


@pytest.mark.parametrize("goals", [False, True])
def test_minari_round_trip_exact(tmp_path, goals):
    ep = _episodes(goals=goals)
    write_minari(tmp_path / "ds", ep, metadata={"dataset_id": "hopper/test-v0"})
    back = read_minari(tmp_path / "ds")
    _assert_same(ep, back)
    assert back.metadata["dataset_id"] == "hopper/test-v0" and back.metadata["env"] == "hopper"
    assert back.metadata["total_steps"] == 40
    with h5py.File(tmp_path / "ds" / "data" / "main_data.hdf5") as f:
        node = f["episode_0/observations"]
        obs = node["observation"] if goals else node
        assert obs.shape == (7 + 1, 5)                      # T + 1 rows
    _assert_same(ep, load_episodes(tmp_path / "ds"))


def test_hand_built_d4rl_splits_at_terminals_and_timeouts(tmp_path):
    n = 12
    term = np.zeros(n, bool)
    term[2] = True
    to = np.zeros(n, bool)
    to[[6, 7]] = True
    path = tmp_path / "hand.hdf5"
    with h5py.File(path, "w") as f:
        f["observations"] = np.arange(n * 3, dtype=np.float32).reshape(n, 3)
        f["actions"] = np.zeros((n, 1), np.float32)
        f["rewards"] = np.ones(n, np.float32)
        f["terminals"] = term
        f["timeouts"] = to
        f["infos/goal"] = np.ones((n, 2))
        f["infos/qpos"] = np.zeros((n, 2))
    ep = read_d4rl_hdf5(path)
    np.testing.assert_array_equal(ep.episode_starts, [0, 3, 7, 8])
    np.testing.assert_array_equal(ep.episode_lengths, [3, 4, 1, 4])
    assert ep.goal_dim == 2


def test_old_d4rl_file_without_timeouts(tmp_path):
    path = tmp_path / "old.h5"
    with h5py.File(path, "w") as f:
        f["observations"] = np.zeros((5, 2), np.float32)
        f["actions"] = np.zeros((5, 1), np.float32)
        f["rewards"] = np.zeros((5, 1), np.float32)     # [N, 1] as in some old files
        f["terminals"] = np.array([0, 1, 0, 0, 0], np.float32)
    ep = load_episodes(path)
    assert not ep.timeouts.any()
    np.testing.assert_array_equal(ep.episode_lengths, [2, 3])


def test_hand_built_minari_goal_env_folder(tmp_path):
    root = tmp_path / "maze"
    os.makedirs(root / "data")
    (root / "metadata.json").write_text(json.dumps({"dataset_id": "D4RL/maze/umaze-v1"}))
    with h5py.File(root / "data" / "main_data.hdf5", "w") as f:
        for i, steps in enumerate([3, 2]):
            g = f.create_group(f"episode_{i}")
            o = g.create_group("observations")
            o["observation"] = np.full((steps + 1, 4), float(i), np.float64)
            o["achieved_goal"] = np.zeros((steps + 1, 2))
            o["desired_goal"] = np.full((steps + 1, 2), 10.0 + i)
            g["actions"] = np.ones((steps, 2))
            g["rewards"] = np.arange(steps, dtype=np.float64)
            g["terminations"] = np.eye(steps, dtype=bool)[-1]
            g["truncations"] = np.zeros(steps, bool)
            g.create_group("infos")
    ep = load_episodes(root)
    np.testing.assert_array_equal(ep.episode_lengths, [3, 2])
    np.testing.assert_array_equal(ep.observations[:3], 0.0)
    np.testing.assert_array_equal(ep.observations[3:], 1.0)
    np.testing.assert_array_equal(ep.goals[:, 0], [10, 10, 10, 11, 11])
    np.testing.assert_array_equal(ep.terminals, [0, 0, 1, 0, 1])
    assert ep.metadata["dataset_id"] == "D4RL/maze/umaze-v1"


def _d4rl_file(tmp_path, name="bad.hdf5", **overrides):
    ep = _episodes()
    arrays = {"observations": ep.observations, "actions": ep.actions, "rewards": ep.rewards,
              "terminals": ep.terminals, "timeouts": ep.timeouts}
    arrays.update(overrides)
    path = tmp_path / name
    with h5py.File(path, "w") as f:
        for k, v in arrays.items():
            if v is not None:
                f[k] = v
    return path


@pytest.mark.parametrize("field,override", [
    ("actions", {"actions": None}),
    ("rewards", {"rewards": np.zeros(39, np.float32)}),
    ("observations", {"observations": np.full((40, 5), np.nan, np.float32)}),
    ("actions", {"actions": np.full((40, 2), np.inf, np.float32)}),
    ("timeouts", {"timeouts": np.zeros(41, bool)}),
])
def test_corrupt_d4rl_names_file_and_field(tmp_path, field, override):
    path = _d4rl_file(tmp_path, **override)
    with pytest.raises(DatasetError) as info:
        read_d4rl_hdf5(path)
    assert "bad.hdf5" in str(info.value) and f"'{field}'" in str(info.value)


def test_empty_and_non_hdf5_files(tmp_path):
    empty = tmp_path / "empty.hdf5"
    h5py.File(empty, "w").close()
    with pytest.raises(DatasetError, match=r"empty\.hdf5.*empty file.*observations"):
        read_d4rl_hdf5(empty)
    junk = tmp_path / "junk.hdf5"
    junk.write_text("not hdf5")
    with pytest.raises(DatasetError, match=r"junk\.hdf5"):
        load_episodes(junk)
    with pytest.raises(DatasetError, match=r"missing\.hdf5"):
        load_episodes(tmp_path / "missing.hdf5")
    with pytest.raises(DatasetError, match="not a Minari"):
        load_episodes(tmp_path)


@pytest.mark.parametrize("case", ["missing_rewards", "obs_rows", "nan_rewards", "no_episodes"])
def test_corrupt_minari_names_file_and_field(tmp_path, case):
    write_minari(tmp_path / "ds", _episodes(), metadata={})
    path = tmp_path / "ds" / "data" / "main_data.hdf5"
    with h5py.File(path, "a") as f:
        if case == "missing_rewards":
            del f["episode_1/rewards"]
            field = "episode_1/rewards"
        elif case == "obs_rows":
            del f["episode_2/observations"]
            f["episode_2/observations"] = np.zeros((3, 5))
            field = "episode_2/observations"
        elif case == "nan_rewards":
            f["episode_0/rewards"][3] = np.nan
            field = "episode_0/rewards"
        else:
            for k in list(f.keys()):
                del f[k]
            field = "episode_"
    with pytest.raises(DatasetError) as info:
        read_minari(tmp_path / "ds")
    assert "main_data.hdf5" in str(info.value) and field in str(info.value)


def test_check_dims(tmp_path):
    ep = _episodes(goals=True)
    check_dims(ep, 5, 2, source="x.hdf5", goal_dim=2)
    with pytest.raises(DatasetError, match=r"x\.hdf5.*'observations'.*5.*11"):
        check_dims(ep, 11, 2, source="x.hdf5")
    with pytest.raises(DatasetError, match=r"'actions'"):
        check_dims(ep, 5, 3)


def test_d4rl_writer_keeps_boundary_of_unfinished_inner_episode(tmp_path):
    a = _episodes()                                          # last episode has no flag
    both = Episodes.concatenate([a, _episodes(seed=1)])
    write_d4rl_hdf5(tmp_path / "c.hdf5", both)
    back = read_d4rl_hdf5(tmp_path / "c.hdf5")
    np.testing.assert_array_equal(back.episode_lengths, both.episode_lengths)
    assert back.timeouts[39] and not both.timeouts[39]
