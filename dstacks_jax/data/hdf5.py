"""D4RL and Minari HDF5 readers / writers, all producing or consuming `Episodes`.

D4RL (one file): top-level datasets observations [N, obs], actions [N, act], rewards [N],
terminals [N], timeouts [N] (absent in old files: read as all False), optional infos/goal [N, g]
(Maze2D target), infos/qpos, infos/qvel (accepted, length-checked, not loaded). Metadata are file
attributes; values that are not str / int / float / bool are JSON-encoded strings, and the
attribute `_json_attrs` lists which ones, so they decode back exactly.

Minari (a directory): `metadata.json` + `data/main_data.hdf5` with one group `episode_{i}` per
episode holding observations [T+1, obs] (the last row is the final next observation; dropped when
read), actions [T, act], rewards, terminations, truncations [T] and an `infos` group. Goal envs
store observations as a group (observation / achieved_goal / desired_goal): `observation` becomes
observations and `desired_goal` goals. Our writer has no final next observation, so it repeats the
last one in row T.
"""

from __future__ import annotations

import json
import os
from typing import Any, Mapping

import h5py
import numpy as np

from dstacks_jax.data.episodes import DatasetError, Episodes, _check_finite

_D4RL_REQUIRED = ("observations", "actions", "rewards", "terminals")
_JSON_ATTRS = "_json_attrs"
MINARI_DATA_FILE = os.path.join("data", "main_data.hdf5")


def _fail(source: Any, field: str, problem: str) -> DatasetError:
    return DatasetError(f"{source}: field '{field}': {problem}")


def _merged_metadata(episodes: Episodes, metadata: Mapping | None) -> dict:
    merged = dict(episodes.metadata)
    merged.update(metadata or {})
    return merged


def _write_attrs(obj: h5py.HLObject, metadata: Mapping) -> None:
    encoded = []
    for key, value in metadata.items():
        if isinstance(value, (str, bool, int, float)) and not isinstance(value, np.generic):
            obj.attrs[str(key)] = value
        else:
            obj.attrs[str(key)] = json.dumps(value)
            encoded.append(str(key))
    obj.attrs[_JSON_ATTRS] = json.dumps(encoded)


def _read_attrs(obj: h5py.HLObject) -> dict:
    encoded = set(json.loads(obj.attrs[_JSON_ATTRS])) if _JSON_ATTRS in obj.attrs else set()
    out = {}
    for key, value in obj.attrs.items():
        if key == _JSON_ATTRS:
            continue
        if isinstance(value, bytes):
            value = value.decode()
        if key in encoded:
            value = json.loads(value)
        elif isinstance(value, np.generic):
            value = value.item()
        elif isinstance(value, np.ndarray):
            value = value.tolist()
        out[key] = value
    return out


def _dataset(group: h5py.Group, key: str, source: Any, field: str | None = None) -> np.ndarray:
    """group[key] as an array; errors name `field` (default: key)."""
    field = key if field is None else field
    if key not in group:
        raise _fail(source, field, "missing")
    node = group[key]
    if not isinstance(node, h5py.Dataset):
        raise _fail(source, field, f"expected an array, found a {type(node).__name__}")
    return node[()]


# ------------------------------------------------------------------------------------------ D4RL
def write_d4rl_hdf5(path: str | os.PathLike, episodes: Episodes,
                    metadata: Mapping | None = None) -> None:
    """Writes `episodes` in the D4RL layout. Metadata = episodes.metadata updated by `metadata`.

    D4RL marks episode ends only by flags, so an episode other than the last that ends with
    neither flag set is written with timeouts=True on its last step (it was truncated), keeping
    the episode boundaries on read.
    """
    timeouts = episodes.timeouts.copy()
    last = episodes.episode_starts[:-1] + episodes.episode_lengths[:-1] - 1
    unfinished = last[~(episodes.terminals[last] | timeouts[last])]
    timeouts[unfinished] = True
    with h5py.File(path, "w") as f:
        f.create_dataset("observations", data=episodes.observations)
        f.create_dataset("actions", data=episodes.actions)
        f.create_dataset("rewards", data=episodes.rewards)
        f.create_dataset("terminals", data=episodes.terminals)
        f.create_dataset("timeouts", data=timeouts)
        if episodes.goals is not None:
            f.create_dataset("infos/goal", data=episodes.goals)
        _write_attrs(f, _merged_metadata(episodes, metadata))


def write_d4rl_hdf5_atomic(path: str | os.PathLike, episodes: Episodes) -> None:
    """write_d4rl_hdf5 through a temporary file renamed into place, so a crash never leaves a
    partial file for a later lookup to find."""
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    partial = f"{path}.partial-{os.getpid()}"
    try:
        write_d4rl_hdf5(partial, episodes)
        os.replace(partial, path)
    finally:
        if os.path.exists(partial):
            os.remove(partial)


def _open(path: str | os.PathLike) -> h5py.File:
    if not os.path.exists(path):
        raise DatasetError(f"{path}: no such file")
    try:
        return h5py.File(path, "r")
    except OSError as e:
        raise DatasetError(f"{path}: not a readable HDF5 file ({e})") from e


def read_d4rl_hdf5(path: str | os.PathLike) -> Episodes:
    """Reads a D4RL-layout file (real D4RL files included) into `Episodes`."""
    source = os.fspath(path)
    with _open(path) as f:
        if len(f.keys()) == 0:
            raise DatasetError(f"{source}: empty file (no datasets; expected "
                               f"{', '.join(_D4RL_REQUIRED)}, timeouts)")
        arrays = {key: _dataset(f, key, source) for key in _D4RL_REQUIRED}
        n = len(arrays["rewards"])
        # Old D4RL files have no timeouts: every episode end is then a terminal.
        timeouts = _dataset(f, "timeouts", source) if "timeouts" in f else np.zeros(n, bool)
        goals = _dataset(f, "infos/goal", source) if "infos/goal" in f else None
        for extra in ("infos/qpos", "infos/qvel"):
            if extra in f and len(f[extra]) != len(arrays["observations"]):
                raise _fail(source, extra, f"has {len(f[extra])} steps but 'observations' has "
                                           f"{len(arrays['observations'])}")
        metadata = _read_attrs(f)
    return Episodes.from_flat(arrays["observations"], arrays["actions"], arrays["rewards"],
                              arrays["terminals"], timeouts, goals=goals, metadata=metadata,
                              source=source)


# ---------------------------------------------------------------------------------------- Minari
def write_minari(directory: str | os.PathLike, episodes: Episodes,
                 metadata: Mapping | None = None) -> None:
    """Writes `episodes` as a Minari dataset folder: metadata.json + data/main_data.hdf5."""
    meta = _merged_metadata(episodes, metadata)
    meta.setdefault("dataset_id", "dstacks/unnamed-v0")
    meta.update(total_episodes=episodes.num_episodes, total_steps=episodes.num_steps,
                data_format="hdf5")
    os.makedirs(os.path.join(directory, "data"), exist_ok=True)
    with open(os.path.join(directory, "metadata.json"), "w") as fh:
        json.dump(meta, fh, indent=2, sort_keys=True)
    with h5py.File(os.path.join(directory, MINARI_DATA_FILE), "w") as f:
        for i in range(episodes.num_episodes):
            _write_minari_episode(f.create_group(f"episode_{i}"), episodes.episode(i), i)
        f.attrs["total_episodes"] = episodes.num_episodes
        f.attrs["total_steps"] = episodes.num_steps


def _with_final_row(x: np.ndarray) -> np.ndarray:
    """[T, d] -> [T+1, d]: Minari stores T+1 observations; we repeat the last one."""
    return np.concatenate([x, x[-1:]], axis=0)


def _write_minari_episode(group: h5py.Group, ep: Mapping[str, np.ndarray], i: int) -> None:
    if "goals" in ep:
        obs = group.create_group("observations")
        obs.create_dataset("observation", data=_with_final_row(ep["observations"]))
        obs.create_dataset("desired_goal", data=_with_final_row(ep["goals"]))
    else:
        group.create_dataset("observations", data=_with_final_row(ep["observations"]))
    group.create_dataset("actions", data=ep["actions"])
    group.create_dataset("rewards", data=ep["rewards"])
    group.create_dataset("terminations", data=ep["terminals"])
    group.create_dataset("truncations", data=ep["timeouts"])
    group.create_group("infos")
    group.attrs["id"] = i
    group.attrs["total_steps"] = len(ep["rewards"])


def _minari_metadata(directory: str) -> dict | None:
    for candidate in ("metadata.json", os.path.join("data", "metadata.json")):
        p = os.path.join(directory, candidate)
        if os.path.isfile(p):
            try:
                with open(p) as fh:
                    return json.load(fh)
            except (json.JSONDecodeError, UnicodeDecodeError) as e:
                raise DatasetError(f"{p}: not valid JSON ({e})") from e
    return None


def _per_step(rows: np.ndarray, steps: int, source: str, field: str) -> np.ndarray:
    """Observation-like [T+1, ...] (or [T, ...]) -> [T, ...]."""
    if rows.ndim == 1:
        rows = rows[:, None]
    if len(rows) == steps + 1:
        return rows[:steps]
    if len(rows) == steps:
        return rows
    raise _fail(source, field, f"has {len(rows)} rows, expected {steps + 1} (T+1) for T={steps} "
                               "actions")


def _read_minari_episode(group: h5py.Group, name: str, source: str) -> dict[str, np.ndarray]:
    """One `episode_{i}` group -> per-step arrays; errors name the file and `episode_i/field`."""
    actions = _dataset(group, "actions", source, f"{name}/actions")
    steps = len(actions)
    if steps == 0:
        raise _fail(source, f"{name}/actions", "episode has no steps")
    ep: dict[str, np.ndarray] = {"actions": actions.reshape(steps, -1)}
    for ours, theirs in (("rewards", "rewards"), ("terminals", "terminations"),
                         ("timeouts", "truncations")):
        arr = np.asarray(_dataset(group, theirs, source, f"{name}/{theirs}")).reshape(-1)
        if len(arr) != steps:
            raise _fail(source, f"{name}/{theirs}", f"has {len(arr)} steps but actions has {steps}")
        ep[ours] = arr
    if "observations" not in group:
        raise _fail(source, f"{name}/observations", "missing")
    node = group["observations"]
    if isinstance(node, h5py.Group):
        field = f"{name}/observations/observation"
        ep["observations"] = _per_step(_dataset(node, "observation", source, field), steps,
                                       source, field)
        if "desired_goal" in node:
            field = f"{name}/observations/desired_goal"
            ep["goals"] = _per_step(_dataset(node, "desired_goal", source, field), steps, source,
                                    field)
    else:
        ep["observations"] = _per_step(node[()], steps, source, f"{name}/observations")
    for key in ("observations", "actions", "rewards", "goals"):
        if key in ep:
            arr = np.asarray(ep[key], np.float32)
            _check_finite(arr, source, f"{name}/{key}")
    return ep


def read_minari(directory: str | os.PathLike) -> Episodes:
    """Reads a Minari dataset folder (metadata.json + data/main_data.hdf5) into `Episodes`."""
    directory = os.fspath(directory)
    data_path = os.path.join(directory, MINARI_DATA_FILE)
    if not os.path.isfile(data_path):
        raise DatasetError(f"{data_path}: no such file (expected a Minari folder with "
                           f"{MINARI_DATA_FILE})")
    metadata = _minari_metadata(directory)
    with _open(data_path) as f:
        names = [k for k in f.keys() if k.startswith("episode_")]
        if not names:
            raise DatasetError(f"{data_path}: empty file (no 'episode_*' groups)")
        try:
            names.sort(key=lambda k: int(k[len("episode_"):]))
        except ValueError as e:
            raise DatasetError(f"{data_path}: bad episode group name ({e})") from e
        eps = [_read_minari_episode(f[name], name, data_path) for name in names]
        if metadata is None:  # Minari <= 0.4 kept metadata in the file's attributes
            metadata = _read_attrs(f)
    return Episodes.from_episodes(eps, metadata=metadata, source=data_path)


# -------------------------------------------------------------------------------------- dispatch
def load_episodes(path: str | os.PathLike) -> Episodes:
    """A `.hdf5` / `.h5` file -> D4RL reader; a folder with metadata.json or data/main_data.hdf5 ->
    Minari reader."""
    p = os.fspath(path)
    if os.path.isdir(p):
        if (os.path.isfile(os.path.join(p, "metadata.json"))
                or os.path.isfile(os.path.join(p, MINARI_DATA_FILE))):
            return read_minari(p)
        raise DatasetError(f"{p}: a folder without metadata.json or {MINARI_DATA_FILE}; "
                           "not a Minari dataset")
    if p.endswith((".hdf5", ".h5")):
        return read_d4rl_hdf5(p)
    if not os.path.exists(p):
        raise DatasetError(f"{p}: no such file or folder")
    raise DatasetError(f"{p}: unknown dataset format (expected a .hdf5/.h5 D4RL file or a "
                       "Minari folder)")


def check_dims(episodes: Episodes, obs_dim: int, act_dim: int,
               source: str = "<memory>", goal_dim: int | None = None) -> None:
    """Raises DatasetError when the dataset's sizes differ from the environment's."""
    checks = [("observations", episodes.obs_dim, obs_dim), ("actions", episodes.act_dim, act_dim)]
    if goal_dim is not None:
        checks.append(("goals", episodes.goal_dim, goal_dim))
    for field, got, want in checks:
        if got != want:
            raise _fail(source, field, f"dimension {got} does not match the environment's {want}")
