"""data.json: a run records the dataset file it trained on, and refuses to resume, evaluate or
compare on another one."""

import hashlib
import json

import pytest

from dstacks_jax.baselines.runner import prepare_baseline
from dstacks_jax.configs import ConfigError
from dstacks_jax.data.hdf5 import load_episodes, write_d4rl_hdf5, write_minari
from dstacks_jax.experiment.datasets import DATA_RECORD_FILE, data_record, write_data_record
from dstacks_jax.testing import synthetic_episodes

from test_baselines_runner import _config


def _file(tmp_path, name: str, seed: int) -> str:
    path = tmp_path / name
    write_d4rl_hdf5(path, synthetic_episodes(num_episodes=4, length=10, obs_dim=4, act_dim=2,
                                             goal_dim=2, seed=seed))
    return str(path)


def test_record_holds_the_file_hash_and_size(tmp_path):
    path = _file(tmp_path, "a.hdf5", 0)
    record = data_record(load_episodes(path))
    with open(path, "rb") as f:
        assert record["sha256"] == hashlib.sha256(f.read()).hexdigest()
    assert record["source"] == "a.hdf5" and record["steps"] == 40 and record["episodes"] == 4


def test_a_work_dir_refuses_another_file(tmp_path):
    workdir = str(tmp_path / "run")
    write_data_record(workdir, data_record(load_episodes(_file(tmp_path, "a.hdf5", 0))))
    # the same file again
    write_data_record(workdir, data_record(load_episodes(str(tmp_path / "a.hdf5"))))
    with pytest.raises(ConfigError, match="trained on other data"):
        write_data_record(workdir, data_record(load_episodes(_file(tmp_path, "b.hdf5", 1))))
    # The record of the first file survives the refusal.
    with open(tmp_path / "run" / DATA_RECORD_FILE) as f:
        assert json.load(f)["source"] == "a.hdf5"


def test_a_minari_folder_is_recorded_by_its_data_file(tmp_path):
    folder = tmp_path / "minari"
    write_minari(folder, synthetic_episodes(num_episodes=3, length=5, obs_dim=4, act_dim=2))
    record = data_record(load_episodes(str(folder)))
    assert record["source"].endswith(".hdf5") and len(record["sha256"]) == 64
    assert record["episodes"] == 3


def test_episodes_from_memory_are_recorded_without_a_hash():
    record = data_record(synthetic_episodes(num_episodes=2, length=5))
    assert record["source"] == "synthetic" and "sha256" not in record


def test_a_baseline_run_records_its_data_and_refuses_a_swapped_file(tmp_path):
    workdir = str(tmp_path / "work")
    prepare_baseline(_config("bc", "maze2d-umaze", _file(tmp_path, "a.hdf5", 0)), workdir)
    with open(tmp_path / "work" / DATA_RECORD_FILE) as f:
        assert json.load(f)["source"] == "a.hdf5"
    with pytest.raises(ConfigError, match="trained on other data"):
        prepare_baseline(_config("bc", "maze2d-umaze", _file(tmp_path, "b.hdf5", 1)), workdir)


def test_the_same_arrays_in_a_rewritten_file_are_the_same_data(tmp_path):
    episodes = synthetic_episodes(num_episodes=4, length=10, obs_dim=4, act_dim=2, seed=0)
    write_d4rl_hdf5(tmp_path / "a.hdf5", episodes, metadata={"generator_note": "first"})
    write_d4rl_hdf5(tmp_path / "b.hdf5", episodes, metadata={"generator_note": "second"})
    first, second = (data_record(load_episodes(str(tmp_path / n))) for n in ("a.hdf5", "b.hdf5"))
    assert first["sha256"] != second["sha256"]  # the files' bytes differ by their metadata
    assert first["arrays_sha256"] == second["arrays_sha256"]
    other = data_record(load_episodes(_file(tmp_path, "c.hdf5", 1)))
    assert other["arrays_sha256"] != first["arrays_sha256"]
    workdir = str(tmp_path / "run")
    write_data_record(workdir, first)
    write_data_record(workdir, second)  # resuming on the rewritten file is allowed
    with pytest.raises(ConfigError, match="trained on other data"):
        write_data_record(workdir, other)
    # A record from before arrays were hashed is matched by the file's bytes only.
    legacy = {k: v for k, v in first.items() if k != "arrays_sha256"}
    write_data_record(str(tmp_path / "old"), legacy)
    with pytest.raises(ConfigError, match="trained on other data"):
        write_data_record(str(tmp_path / "old"), second)
