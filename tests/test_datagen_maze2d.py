"""Maze2D scripted datasets (D4RL's controller, batched) and the dataset registry."""

import os

import h5py
import numpy as np
import pytest

from dstacks_jax.data.episodes import Episodes
from dstacks_jax.data.hdf5 import read_d4rl_hdf5, write_d4rl_hdf5
from dstacks_jax.datagen import (
    DatasetNotFoundError,
    Maze2DGenConfig,
    dataset_filename,
    default_data_dir,
    generate_maze2d,
    load_dataset,
    maze_tables,
    run_datagen,
)
from dstacks_jax.datagen import maze2d as maze2d_gen
from dstacks_jax.envs.maze2d import MAZE_LAYOUTS, WALL_OFFSET, parse_layout

RADIUS = 0.1
PENETRATION = 0.06  # soft contacts: a fast ball sinks a few cm into a wall (test_envs_maze2d)
# 16 streams x 1,600 steps: each crosses the U maze ~20 times (one compiled C-engine rollout).
BASE = Maze2DGenConfig(env_name="maze2d-umaze", num_steps=25_600, num_envs=16, chunk_steps=800,
                       seed=3)
EXPERIMENTS = os.path.join(os.path.dirname(__file__), "..", "experiments", "datagen")


@pytest.fixture(scope="module")
def generated():
    calls = []
    episodes = generate_maze2d(BASE, progress=lambda done, total: calls.append((done, total)))
    return episodes, calls


def test_planning_tables_are_shortest_paths():
    tables = maze_tables("umaze")
    cells = [tuple(c) for c in np.asarray(tables.cells, int)]
    dist, nxt = np.asarray(tables.distance), np.asarray(tables.next_cell)
    goal, far = cells.index((1, 1)), cells.index((3, 1))
    assert dist[far, goal] == 6  # (3,1) -> (3,2) -> (3,3) -> (2,3) -> (1,3) -> (1,2) -> (1,1)
    np.testing.assert_array_equal(dist, dist.T)
    path, c = [far], far
    while c != goal:
        c = nxt[c, goal]
        path.append(c)
    assert [cells[i] for i in path] == [(3, 1), (3, 2), (3, 3), (2, 3), (1, 3), (1, 2), (1, 1)]
    for maze in MAZE_LAYOUTS:  # every next cell is a grid neighbour one step closer
        t = maze_tables(maze)
        d, n, xy = np.asarray(t.distance), np.asarray(t.next_cell), np.asarray(t.cells)
        off = ~np.eye(len(d), dtype=bool)
        steps = np.abs(xy[n] - xy[:, None, :]).sum(-1)
        closer = d[n, np.arange(len(d))[None, :]] == d - 1
        assert (steps[off] == 1).all() and closer[off].all()


def test_shapes_dtypes_flags_and_progress(generated):
    ep, calls = generated
    n = BASE.num_steps
    assert ep.observations.shape == (n, 4) and ep.observations.dtype == np.float32
    assert ep.actions.shape == (n, 2) and ep.actions.dtype == np.float32
    assert ep.goals.shape == (n, 2) and ep.rewards.shape == (n,)
    # Velocities are clipped to 5 before each step (D4RL), so one step's push (force 100 * 1,
    # mass 4.19) can leave them at most ~0.34 above it.
    assert np.abs(ep.actions).max() <= 1.0 and np.abs(ep.observations[:, 2:]).max() <= 5.4
    assert not ep.terminals.any()  # maze2d never terminates (D4RL)
    assert calls == [(12_800, n), (n, n)]
    # Each of the 16 streams ends with a timeout, so streams never merge into one episode.
    assert ep.timeouts[1599::1600].all()
    # One goal per segment, drawn as an open cell centre + U(-0.1, 0.1).
    _, cells, _ = parse_layout(MAZE_LAYOUTS["umaze"])
    for i in range(ep.num_episodes):
        g = ep.episode(i)["goals"]
        assert (g == g[0]).all()
        assert np.abs(cells - g[0]).max(axis=1).min() <= BASE.goal_noise + 1e-6
    # Sparse reward of observations[t] w.r.t. the fixed goal 'G' (1, 1), as in D4RL's files.
    dist = np.linalg.norm(ep.observations[:, :2] - np.array([1.0, 1.0]), axis=1)
    np.testing.assert_array_equal(ep.rewards, (dist <= 0.5).astype(np.float32))
    meta = ep.metadata
    assert meta["generator_config"] == BASE.to_dict() and meta["seed"] == 3
    assert {"jax", "mujoco", "numpy"} <= set(meta["library_versions"])


def test_controller_reaches_most_goals(generated):
    ep, _ = generated
    meta = ep.metadata
    # Measured: all ~340 segments of this run end at their goal (fraction 1.0), none times out
    # (300 steps); D4RL's controller behaves the same on umaze.
    assert meta["num_goals_reached"] >= 250
    assert meta["goals_reached_fraction"] >= 0.95
    # A segment flagged "reached" really ends within solve_thresh of its goal cell's centre.
    ends = ep.episode_starts + ep.episode_lengths - 1
    cut = np.zeros(ep.num_steps, bool)
    cut[1599::1600] = True
    reached = ends[~cut[ends]]
    segments = meta["num_goals_reached"] + meta["num_segments_timed_out"]
    assert segments - BASE.num_envs <= len(reached) <= segments  # a cut may end a segment too
    err = np.linalg.norm(ep.observations[reached, :2] - np.round(ep.goals[reached]), axis=1)
    assert (err < BASE.solve_thresh).mean() >= 0.95


def test_observations_stay_inside_the_maze(generated):
    ep, _ = generated
    walls, _, _ = parse_layout(MAZE_LAYOUTS["umaze"])
    xy = ep.observations[:, :2].astype(np.float64)
    centres = np.argwhere(walls) + WALL_OFFSET  # wall boxes: half size 0.5
    gap = np.abs(xy[:, None, :] - centres[None]) - 0.5
    dist_to_wall = np.linalg.norm(np.maximum(gap, 0.0), axis=-1).min(axis=1)
    inside_any = (gap < 0).all(-1).any(axis=1)
    assert not inside_any.any()
    assert dist_to_wall.min() >= RADIUS - PENETRATION
    # Hence each position lies in the free part of an open cell (cells are 1 x 1, shifted -0.2).
    cell = np.floor(xy + 0.7).astype(int)
    assert not walls[cell[:, 0], cell[:, 1]].any()
    # The ball visits every open cell.
    assert len({tuple(c) for c in cell}) == 7


def test_same_seed_same_arrays_any_chunking_and_identical_files(generated, tmp_path):
    ep, _ = generated
    again = generate_maze2d(Maze2DGenConfig(**{**BASE.to_dict(), "chunk_steps": 400}))
    for field in ("observations", "actions", "rewards", "timeouts", "goals"):
        np.testing.assert_array_equal(getattr(again, field), getattr(ep, field), err_msg=field)
    other = generate_maze2d(Maze2DGenConfig(**{**BASE.to_dict(), "seed": 4}))
    assert not np.array_equal(other.observations, ep.observations)
    # Same config -> byte-identical file (no timestamps in it).
    same = generate_maze2d(BASE)
    write_d4rl_hdf5(tmp_path / "a.hdf5", ep)
    write_d4rl_hdf5(tmp_path / "b.hdf5", same)
    assert (tmp_path / "a.hdf5").read_bytes() == (tmp_path / "b.hdf5").read_bytes()
    back = read_d4rl_hdf5(tmp_path / "a.hdf5")
    np.testing.assert_array_equal(back.goals, ep.goals)
    assert back.metadata["generator_config"] == BASE.to_dict()
    with h5py.File(tmp_path / "a.hdf5") as f:
        assert {"observations", "actions", "rewards", "terminals", "timeouts", "infos"} <= set(f)
        assert f["infos/goal"].shape == (BASE.num_steps, 2)


def test_registry_generates_then_finds_small_dataset(generated, tmp_path, monkeypatch):
    ep, _ = generated
    # 16 streams of 100 steps; stream 0 is the start of the fixture's stream 0 (same seed).
    made = load_dataset("maze2d-umaze", data_dir=str(tmp_path), num_steps=1_600, seed=3,
                        num_envs=16, chunk_steps=100)
    path = tmp_path / "maze2d-umaze-1600steps-seed3.hdf5"
    assert path.is_file() and made.num_steps == 1_600
    assert [p.name for p in tmp_path.iterdir()] == [path.name]  # no partial file left
    np.testing.assert_array_equal(made.observations[:100], ep.observations[:100])

    def no_generation(*args, **kwargs):
        raise AssertionError("an existing file must be loaded, not regenerated")

    monkeypatch.setattr(maze2d_gen, "generate_maze2d", no_generation)
    found = load_dataset("maze2d-umaze", data_dir=str(tmp_path), num_steps=1_600, seed=3)
    np.testing.assert_array_equal(found.actions, made.actions)


def _tiny_episodes(obs_dim: int = 4, goals: bool = True) -> Episodes:
    rng = np.random.default_rng(0)
    n = 10
    return Episodes.from_flat(rng.normal(size=(n, obs_dim)), rng.normal(size=(n, 2)),
                              np.zeros(n), np.zeros(n, bool), np.arange(n) % 5 == 4,
                              goals=rng.normal(size=(n, 2)) if goals else None)


def test_registry_finds_existing_files_and_env_default(tmp_path, monkeypatch):
    write_d4rl_hdf5(tmp_path / "maze2d-medium.hdf5", _tiny_episodes())
    got = load_dataset("maze2d-medium", data_dir=str(tmp_path), generate=False)
    assert got.num_steps == 10 and got.num_episodes == 2
    # D4RL's own file names are found too (a real download dropped into the data dir).
    write_d4rl_hdf5(tmp_path / "hopper-medium-v2.hdf5", _tiny_episodes(obs_dim=11, goals=False))
    monkeypatch.setenv("DSTACKS_DATA", str(tmp_path))
    assert default_data_dir() == str(tmp_path)
    assert load_dataset("hopper-medium").obs_dim == 11
    monkeypatch.delenv("DSTACKS_DATA")
    assert default_data_dir() == os.path.expanduser(os.path.join("~", ".dstacks", "data"))
    assert dataset_filename("maze2d-umaze") == "maze2d-umaze.hdf5"
    assert dataset_filename("maze2d-umaze", 1_000_000) == "maze2d-umaze.hdf5"
    assert dataset_filename("maze2d-large", 80_000) == "maze2d-large-80000steps.hdf5"


def test_registry_errors(tmp_path):
    with pytest.raises(ValueError, match="known:.*maze2d-umaze.*hopper-medium-replay"):
        load_dataset("maze2d-tiny", data_dir=str(tmp_path))
    how = r"not generated by dstacks yet.*data\.path.*walker2d-medium-expert-v2\.hdf5"
    with pytest.raises(DatasetNotFoundError, match=how):
        load_dataset("walker2d-medium-expert", data_dir=str(tmp_path))
    with pytest.raises(DatasetNotFoundError, match="generate=True"):
        load_dataset("maze2d-large", data_dir=str(tmp_path), generate=False)
    with pytest.raises(ValueError, match="num_steps"):
        load_dataset("maze2d-umaze", data_dir=str(tmp_path), num_steps=0)
    with pytest.raises(ValueError, match="generator_options.*bogus"):
        load_dataset("maze2d-umaze", data_dir=str(tmp_path), num_steps=10, bogus=1)
    assert list(tmp_path.iterdir()) == []


def test_config_validation():
    for bad, field in [({"physics": "gpu"}, "physics"), ({"num_envs": 0}, "num_envs"),
                       ({"env_name": "hopper"}, "env_name"), ({"num_steps": 1.5}, "num_steps"),
                       ({"action_noise": -1.0}, "action_noise")]:
        with pytest.raises(ValueError, match=field):
            Maze2DGenConfig(**bad)
    with pytest.raises(ValueError, match="unknown.*typo"):
        Maze2DGenConfig.from_mapping({"env_name": "maze2d-umaze", "typo": 1})


def _experiment(name):
    from dstacks_jax.experiment.spec import load_experiment_module

    return load_experiment_module(os.path.join(EXPERIMENTS, name + ".py"))


def test_experiment_configs_and_run_datagen(tmp_path):
    sizes = {"maze2d_umaze": 1_000_000, "maze2d_medium": 2_000_000, "maze2d_large": 4_000_000}
    for name, steps in sizes.items():
        module = _experiment(name)
        full, small = module.get_config(), module.get_config("small")
        assert full.env_name == name.replace("_", "-") and full.num_steps == steps
        assert small.num_steps == module.SMALL_STEPS < steps and full.output == ""
        assert Maze2DGenConfig.from_mapping(full).num_steps == steps
        with pytest.raises(ValueError, match="size"):
            module.get_config("huge")
    config = _experiment("maze2d_umaze").get_config("small")
    config.num_steps, config.num_envs, config.chunk_steps = 1_600, 16, 100
    config.seed, config.output = 3, str(tmp_path / "out.hdf5")
    assert run_datagen(config) == config.output
    written = read_d4rl_hdf5(config.output)
    assert written.num_steps == 1_600 and written.metadata["env_name"] == "maze2d-umaze"


@pytest.mark.slow
def test_mjx_physics_matches_the_c_engine():
    # One short MJX rollout (its compile is the slow part on this CPU): 4 streams x 60 steps,
    # same seed and hence the same action noise as MuJoCo C. With geom margin 0 both engines
    # agree closely (positions within ~1e-2 over 300 random steps; MJX's sphere-box collision
    # ignores the margin); the feedback controller keeps them together.
    small = {**BASE.to_dict(), "num_steps": 240, "num_envs": 4, "chunk_steps": 60}
    cpu = generate_maze2d(Maze2DGenConfig(**small))
    mjx = generate_maze2d(Maze2DGenConfig(**{**small, "physics": "mjx"}))
    assert mjx.metadata["physics"] == "mjx"
    np.testing.assert_allclose(mjx.observations[:, :2], cpu.observations[:, :2], atol=0.05)
    np.testing.assert_array_equal(mjx.goals[:60], cpu.goals[:60])
