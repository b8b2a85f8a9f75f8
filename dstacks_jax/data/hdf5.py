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

Integrity. Our writers store every array with a Fletcher-32 checksum per chunk and the file's
own structure in the HDF5 1.10 format, whose metadata blocks carry checksums too: a flipped bit
anywhere in a file we wrote is then a read error, not a silently different number. The readers
accept any D4RL / Minari file (checksummed or not) and turn every failure, including the HDF5
library's own errors on a damaged file, into a `DatasetError` naming the file and the field.
Before reading an array they check its declared type and size, so a file that claims, say,
10^12 rows is refused instead of exhausting memory.
"""

from __future__ import annotations

import contextlib
import json
import os
from typing import Any, Iterator, Mapping

import h5py
import numpy as np

from dstacks_jax.data.episodes import DatasetError, Episodes, _check_finite

_D4RL_REQUIRED = ("observations", "actions", "rewards", "terminals")
_JSON_ATTRS = "_json_attrs"
MINARI_DATA_FILE = os.path.join("data", "main_data.hdf5")
# HDF5 1.10 objects and superblock: their metadata carry checksums (readable by HDF5 >= 1.10).
_LIBVER = ("v110", "latest")
# What the HDF5 library (through h5py) and the JSON decoder raise on a damaged file.
_READ_ERRORS = (OSError, RuntimeError, KeyError, ValueError, TypeError, IndexError,
                OverflowError, AttributeError, MemoryError)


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


def _read_attrs(obj: h5py.HLObject, source: str = "<memory>") -> dict:
    with _reading(source, f"attrs/{_JSON_ATTRS}"):
        encoded = json.loads(obj.attrs[_JSON_ATTRS]) if _JSON_ATTRS in obj.attrs else []
        if not (isinstance(encoded, list) and all(isinstance(k, str) for k in encoded)):
            raise _fail(source, f"attrs/{_JSON_ATTRS}", "expected a JSON list of names")
    with _reading(source, "attrs"):
        keys = list(obj.attrs.keys())
    out = {}
    for key in keys:
        if key == _JSON_ATTRS:
            continue
        with _reading(source, f"attrs/{key}"):
            value = obj.attrs[key]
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


@contextlib.contextmanager
def _reading(source: Any, field: str) -> Iterator[None]:
    """Turns the HDF5 library's (or the JSON decoder's) error on a damaged file into a
    DatasetError naming the file and `field`."""
    try:
        yield
    except DatasetError:
        raise
    except _READ_ERRORS as e:
        problem = ("too large to read into memory" if isinstance(e, MemoryError) else
                   f"cannot be read, the file is damaged ({type(e).__name__}: {e})")
        raise _fail(source, field, problem) from None


def _memory_bytes() -> int:
    """This machine's physical memory (a bound on what a dataset may declare)."""
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return 1 << 40


def _node(group: h5py.Group, key: str, source: Any, field: str | None = None) -> h5py.Dataset:
    """group[key] as a dataset of numbers with at least one axis; errors name `field`."""
    field = key if field is None else field
    with _reading(source, field):
        if key not in group:
            raise _fail(source, field, "missing")
        node = group[key]
        if not isinstance(node, h5py.Dataset):
            raise _fail(source, field, f"expected an array, found a {type(node).__name__}")
        if node.dtype.kind not in "biuf":
            raise _fail(source, field, f"expected numbers, found dtype {node.dtype}")
        if node.shape is None or len(node.shape) == 0:
            raise _fail(source, field, f"expected an array with one row per step, found "
                                       f"shape {node.shape}")
        if node.size > 0 and node.id.get_storage_size() == 0:
            raise _fail(source, field, f"declares shape {node.shape} but stores no data")
    return node


def _declared_bytes(node: h5py.Dataset) -> int:
    return int(np.prod(node.shape, dtype=object)) * node.dtype.itemsize


def _check_memory(nodes: Mapping[str, h5py.Dataset], source: Any) -> None:
    """Refuses arrays whose declared sizes add up to more than this machine's memory."""
    total = sum(_declared_bytes(n) for n in nodes.values())
    memory = _memory_bytes()
    if total > memory:
        field = max(nodes, key=lambda k: _declared_bytes(nodes[k]))
        raise _fail(source, field, f"declares shape {nodes[field].shape}: the arrays take "
                                   f"{total / 2**30:.1f} GiB, more than this machine's "
                                   f"{memory / 2**30:.1f} GiB of memory")


def _read(node: h5py.Dataset, source: Any, field: str) -> np.ndarray:
    with _reading(source, field):
        return node[()]


def _dataset(group: h5py.Group, key: str, source: Any, field: str | None = None,
             budget: list[int] | None = None) -> np.ndarray:
    """group[key] as an array; errors name `field` (default: key).

    budget: [bytes left] shared by the arrays of one file; each read takes its declared size
    from it, so that many arrays together cannot exceed the machine's memory either.
    """
    field = key if field is None else field
    node = _node(group, key, source, field)
    if budget is not None:
        budget[0] -= _declared_bytes(node)
        if budget[0] < 0:
            raise _fail(source, field, f"declares shape {node.shape}: with the arrays before it "
                                       f"the file takes more than this machine's "
                                       f"{_memory_bytes() / 2**30:.1f} GiB of memory")
    else:
        _check_memory({field: node}, source)
    return _read(node, source, field)


def _create(group: h5py.Group, name: str, data: np.ndarray) -> None:
    """A chunked dataset with a Fletcher-32 checksum per chunk."""
    group.create_dataset(name, data=data, chunks=True, fletcher32=True)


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
    with h5py.File(path, "w", libver=_LIBVER) as f:
        _create(f, "observations", episodes.observations)
        _create(f, "actions", episodes.actions)
        _create(f, "rewards", episodes.rewards)
        _create(f, "terminals", episodes.terminals)
        _create(f, "timeouts", timeouts)
        if episodes.goals is not None:
            _create(f, "infos/goal", episodes.goals)
        _write_attrs(f, _merged_metadata(episodes, metadata))


def write_d4rl_hdf5_atomic(path: str | os.PathLike, episodes: Episodes,
                           metadata: Mapping | None = None) -> None:
    """write_d4rl_hdf5 to a temporary file in the same folder, flushed to disk, then renamed
    into place: a crash or kill at any point leaves either no file at `path` or the complete
    one, never a partial file that a later lookup would take as the dataset."""
    path = os.fspath(path)
    directory = os.path.dirname(os.path.abspath(path))
    os.makedirs(directory, exist_ok=True)
    remove_stale_partials(path)
    partial = f"{path}.partial-{os.getpid()}"
    try:
        write_d4rl_hdf5(partial, episodes, metadata)
        _fsync_file(partial)
        os.replace(partial, path)
        _fsync_file(directory)  # the rename itself survives a power loss
    finally:
        if os.path.exists(partial):
            os.remove(partial)


def remove_stale_partials(path: str) -> list[str]:
    """Deletes `path.partial-<pid>` files left by writers that were killed (their process no
    longer exists); a live writer's file is kept. Returns the files deleted."""
    directory, prefix = os.path.dirname(os.path.abspath(path)), os.path.basename(path) + ".partial-"
    removed = []
    for name in os.listdir(directory):
        pid_text = name[len(prefix):] if name.startswith(prefix) else ""
        if not pid_text.isdigit() or _process_alive(int(pid_text)):
            continue
        try:
            os.remove(os.path.join(directory, name))
            removed.append(os.path.join(directory, name))
        except FileNotFoundError:  # another writer cleaned it up first
            pass
    return removed


def _process_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's live process
        return True
    return True


def _fsync_file(path: str) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _open(path: str | os.PathLike) -> h5py.File:
    if not os.path.exists(path):
        raise DatasetError(f"{path}: no such file")
    if not os.path.isfile(path):
        raise DatasetError(f"{path}: not a file")
    try:
        return h5py.File(path, "r")
    except _READ_ERRORS as e:
        raise DatasetError(f"{path}: not a readable HDF5 file ({type(e).__name__}: {e})") from None


@contextlib.contextmanager
def _opened(path: str | os.PathLike) -> Iterator[h5py.File]:
    """_open as a context; closing a damaged file can fail too, and names the file."""
    f = _open(path)
    try:
        yield f
    finally:
        with _reading(os.fspath(path), "<file>"):
            f.close()


def read_d4rl_hdf5(path: str | os.PathLike) -> Episodes:
    """Reads a D4RL-layout file (real D4RL files included) into `Episodes`."""
    source = os.fspath(path)
    with _opened(path) as f:
        with _reading(source, "<root group>"):
            empty = len(f.keys()) == 0
            has = {key: key in f for key in ("timeouts", "infos/goal", "infos/qpos", "infos/qvel")}
        if empty:
            raise DatasetError(f"{source}: empty file (no datasets; expected "
                               f"{', '.join(_D4RL_REQUIRED)}, timeouts)")
        # Shapes and sizes are checked from the declarations before any array is read.
        nodes = {key: _node(f, key, source) for key in _D4RL_REQUIRED}
        for key in ("timeouts", "infos/goal"):
            if has[key]:
                nodes[key] = _node(f, key, source)
        n = nodes["observations"].shape[0]
        for extra in ("infos/qpos", "infos/qvel"):
            if has[extra]:
                steps = _node(f, extra, source).shape[0]
                if steps != n:
                    raise _fail(source, extra, f"has {steps} steps but 'observations' has {n}")
        for key, node in nodes.items():
            if node.shape[0] != n:
                raise _fail(source, key, f"has {node.shape[0]} steps but 'observations' has {n}")
        _check_memory(nodes, source)
        arrays = {key: _read(node, source, key) for key, node in nodes.items()}
        metadata = _read_attrs(f, source)
    # Old D4RL files have no timeouts: every episode end is then a terminal.
    timeouts = arrays["timeouts"] if "timeouts" in arrays else np.zeros(n, bool)
    return Episodes.from_flat(arrays["observations"], arrays["actions"], arrays["rewards"],
                              arrays["terminals"], timeouts, goals=arrays.get("infos/goal"),
                              metadata=metadata, source=source)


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
    with h5py.File(os.path.join(directory, MINARI_DATA_FILE), "w", libver=_LIBVER) as f:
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
        _create(obs, "observation", _with_final_row(ep["observations"]))
        _create(obs, "desired_goal", _with_final_row(ep["goals"]))
    else:
        _create(group, "observations", _with_final_row(ep["observations"]))
    _create(group, "actions", ep["actions"])
    _create(group, "rewards", ep["rewards"])
    _create(group, "terminations", ep["terminals"])
    _create(group, "truncations", ep["timeouts"])
    group.create_group("infos")
    group.attrs["id"] = i
    group.attrs["total_steps"] = len(ep["rewards"])


def _minari_metadata(directory: str) -> tuple[str, dict] | None:
    """(path, contents) of the folder's metadata.json, if it has one."""
    for candidate in ("metadata.json", os.path.join("data", "metadata.json")):
        p = os.path.join(directory, candidate)
        if os.path.isfile(p):
            try:
                with open(p, encoding="utf-8") as fh:
                    meta = json.load(fh)
            except (ValueError, RecursionError) as e:  # JSONDecodeError, UnicodeDecodeError
                raise DatasetError(f"{p}: not valid JSON ({type(e).__name__}: {e})") from None
            except OSError as e:
                raise DatasetError(f"{p}: cannot be read ({e})") from None
            if not isinstance(meta, dict):
                raise DatasetError(f"{p}: expected a JSON object, found a {type(meta).__name__}")
            return p, meta
    return None


def _check_minari_totals(meta_path: str, meta: dict, episodes: int, steps: int,
                         data_path: str) -> None:
    """metadata.json's total_episodes / total_steps, when present, must be what the data hold."""
    for field, actual, what in (("total_episodes", episodes, "episodes"),
                                ("total_steps", steps, "steps")):
        if field not in meta:
            continue
        claimed = meta[field]
        if isinstance(claimed, bool) or not isinstance(claimed, int):
            raise _fail(meta_path, field, f"expected an integer, found {claimed!r}")
        if claimed != actual:
            raise _fail(meta_path, field, f"says {claimed} but {data_path} holds {actual} {what}")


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


def _read_minari_episode(group: h5py.Group, name: str, source: str,
                         budget: list[int]) -> dict[str, np.ndarray]:
    """One `episode_{i}` group -> per-step arrays; errors name the file and `episode_i/field`."""
    actions = _dataset(group, "actions", source, f"{name}/actions", budget)
    steps = len(actions)
    if steps == 0:
        raise _fail(source, f"{name}/actions", "episode has no steps")
    ep: dict[str, np.ndarray] = {"actions": actions.reshape(steps, -1)}
    for ours, theirs in (("rewards", "rewards"), ("terminals", "terminations"),
                         ("timeouts", "truncations")):
        arr = np.asarray(_dataset(group, theirs, source, f"{name}/{theirs}", budget)).reshape(-1)
        if len(arr) != steps:
            raise _fail(source, f"{name}/{theirs}", f"has {len(arr)} steps but actions has {steps}")
        ep[ours] = arr
    with _reading(source, f"{name}/observations"):
        if "observations" not in group:
            raise _fail(source, f"{name}/observations", "missing")
        is_group = isinstance(group["observations"], h5py.Group)
        has_goal = is_group and "desired_goal" in group["observations"]
    if is_group:
        node = group["observations"]
        field = f"{name}/observations/observation"
        ep["observations"] = _per_step(_dataset(node, "observation", source, field, budget),
                                       steps, source, field)
        if has_goal:
            field = f"{name}/observations/desired_goal"
            ep["goals"] = _per_step(_dataset(node, "desired_goal", source, field, budget), steps,
                                    source, field)
    else:
        field = f"{name}/observations"
        ep["observations"] = _per_step(_dataset(group, "observations", source, field, budget),
                                       steps, source, field)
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
    found = _minari_metadata(directory)
    with _opened(data_path) as f:
        with _reading(data_path, "<root group>"):
            names = [k for k in f.keys() if k.startswith("episode_")]
        if not names:
            raise DatasetError(f"{data_path}: empty file (no 'episode_*' groups)")
        try:
            names.sort(key=lambda k: int(k[len("episode_"):]))
        except ValueError as e:
            raise DatasetError(f"{data_path}: bad episode group name ({e})") from None
        budget = [_memory_bytes()]
        eps = []
        for name in names:
            with _reading(data_path, name):
                group = f[name]
            if not isinstance(group, h5py.Group):
                raise _fail(data_path, name, f"expected an episode group, found a "
                                             f"{type(group).__name__}")
            eps.append(_read_minari_episode(group, name, data_path, budget))
        # Minari <= 0.4 kept metadata in the file's attributes
        metadata = found[1] if found is not None else _read_attrs(f, data_path)
    if found is not None:
        _check_minari_totals(found[0], found[1], len(eps),
                             sum(len(ep["rewards"]) for ep in eps), data_path)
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
