"""Dataset registry: `load_dataset(name)` finds a dataset file in the data directory, or generates
a Maze2D dataset on demand.

    episodes = load_dataset("maze2d-umaze")                    # $DSTACKS_DATA/maze2d-umaze.hdf5
    episodes = load_dataset("maze2d-umaze", num_steps=20_000)  # .../maze2d-umaze-20000steps.hdf5

The data directory is `data_dir`, else `$DSTACKS_DATA`, else `~/.dstacks/data`. Looked up, in
order: our file name (`<name>.hdf5`, with `-<N>steps` / `-seed<S>` for non-default sizes or
seeds), then D4RL's download names (`<name>-sparse-v1.hdf5`, `<name>-v1.hdf5`, `<name>-v2.hdf5`)
and a Minari folder `<name>/` (default size and seed only).
"""

from __future__ import annotations

import dataclasses
import os
from typing import Callable

from dstacks_jax.data.episodes import Episodes
from dstacks_jax.data.hdf5 import load_episodes, write_d4rl_hdf5_atomic
from dstacks_jax.datagen.maze2d_settings import (MAZE2D_DEFAULT_STEPS, MAZE2D_ENV_NAMES,
                                                 Maze2DGenConfig)

DATA_DIR_ENV = "DSTACKS_DATA"
DEFAULT_DATA_DIR = os.path.join("~", ".dstacks", "data")
LOCOMOTION_ENVS = ("hopper", "walker2d", "halfcheetah")
LOCOMOTION_KINDS = ("random", "medium", "medium-replay", "medium-expert", "expert")
MAZE2D_DATASETS = MAZE2D_ENV_NAMES
LOCOMOTION_DATASETS = tuple(f"{e}-{k}" for e in LOCOMOTION_ENVS for k in LOCOMOTION_KINDS)
KNOWN_DATASETS = MAZE2D_DATASETS + LOCOMOTION_DATASETS


class DatasetNotFoundError(FileNotFoundError):
    """A known dataset has no file in the data directory and cannot (or may not) be generated."""


def default_data_dir() -> str:
    """`$DSTACKS_DATA` if set and non-empty, else ~/.dstacks/data (user-expanded)."""
    return os.path.expanduser(os.environ.get(DATA_DIR_ENV) or DEFAULT_DATA_DIR)


def _check_name(name: str) -> None:
    if name not in KNOWN_DATASETS:
        raise ValueError(f"name: unknown dataset {name!r}; known: {list(KNOWN_DATASETS)}")


def dataset_filename(name: str, num_steps: int | None = None, seed: int = 0) -> str:
    """Our file name of a dataset: '<name>.hdf5' at the default size and seed 0."""
    _check_name(name)
    stem = name
    if num_steps is not None and num_steps != MAZE2D_DEFAULT_STEPS.get(name):
        stem += f"-{int(num_steps)}steps"
    if seed != 0:
        stem += f"-seed{int(seed)}"
    return stem + ".hdf5"


def _candidates(name: str, directory: str, num_steps: int | None, seed: int) -> list[str]:
    ours = os.path.join(directory, dataset_filename(name, num_steps, seed))
    default = num_steps in (None, MAZE2D_DEFAULT_STEPS.get(name)) and seed == 0
    if not default:
        return [ours]
    d4rl = [f"{name}-sparse-v1.hdf5", f"{name}-v1.hdf5", f"{name}-v2.hdf5"]
    return [ours] + [os.path.join(directory, f) for f in d4rl] + [os.path.join(directory, name)]


def find_dataset(name: str, data_dir: str | None = None, num_steps: int | None = None,
                 seed: int = 0) -> str | None:
    """Path of an existing file (or Minari folder) of dataset `name`, or None."""
    _check_name(name)
    directory = default_data_dir() if data_dir is None else os.path.expanduser(data_dir)
    for path in _candidates(name, directory, num_steps, seed):
        if os.path.isfile(path) or os.path.isdir(path):
            return path
    return None


def _how_to_generate(name: str) -> str:
    if name in MAZE2D_DATASETS:
        config = os.path.join("experiments", "datagen", name.replace("-", "_") + ".py")
        return f"generate it with `dstacks datagen --config {config}`"
    # Locomotion datasets are rollouts of the committed behaviour policies (datagen/locomotion.py).
    env, kind = name.split("-", 1)
    return (f"generate it with `dstacks datagen --config experiments/datagen/{env}.py:{kind}` "
            f"(rollouts of the behaviour policies in results/behaviour/{env}/), or point "
            f"--config.data.path at a D4RL file such as {name}-v2.hdf5 (or a Minari folder)")


def load_dataset(name: str, data_dir: str | None = None, num_steps: int | None = None,
                 generate: bool = True, seed: int = 0,
                 progress: Callable[[int, int], None] | None = None,
                 **generator_options) -> Episodes:
    """Loads dataset `name` (see KNOWN_DATASETS), generating a Maze2D one when missing.

    num_steps: None = D4RL's size (umaze 1M, medium 2M, large 4M). A generated dataset is written
    to `<data_dir>/<dataset_filename(...)>` (atomically: a crash leaves no partial file) and
    returned. generator_options: further Maze2DGenConfig fields (e.g. num_envs, physics), used
    only when generating. Raises ValueError for an unknown name, DatasetNotFoundError for a
    missing locomotion dataset or when generate=False.
    """
    _check_name(name)
    if num_steps is not None and (isinstance(num_steps, bool) or not isinstance(num_steps, int)
                                  or num_steps < 1):
        raise ValueError(f"num_steps: expected None or an integer >= 1, got {num_steps!r}")
    directory = default_data_dir() if data_dir is None else os.path.expanduser(data_dir)
    found = find_dataset(name, directory, num_steps, seed)
    if found is not None:
        return load_episodes(found)
    target = os.path.join(directory, dataset_filename(name, num_steps, seed))
    if name not in MAZE2D_DATASETS:
        raise DatasetNotFoundError(
            f"dataset {name!r}: no file at {target} (nor D4RL's names for it); locomotion "
            f"datasets are not generated by dstacks yet at load time: "
            f"{_how_to_generate(name)}, or put a D4RL file there")
    if not generate:
        raise DatasetNotFoundError(
            f"dataset {name!r}: no file at {target}; pass generate=True or "
            f"{_how_to_generate(name)}")
    allowed = {f.name for f in dataclasses.fields(Maze2DGenConfig)} - {"env_name", "num_steps",
                                                                        "seed"}
    unknown = sorted(set(generator_options) - allowed)
    if unknown:
        raise ValueError(f"generator_options: unknown field(s) {unknown}; known: {sorted(allowed)}")
    cfg = Maze2DGenConfig(env_name=name, seed=seed,
                          num_steps=MAZE2D_DEFAULT_STEPS[name] if num_steps is None else num_steps,
                          **generator_options)
    from dstacks_jax.datagen.maze2d import generate_maze2d  # imports JAX + MuJoCo envs

    write_maze2d_atomic(cfg, target, progress=progress)
    return load_episodes(target)  # what a later call returns, metadata decoded the same way


def write_maze2d_atomic(cfg: Maze2DGenConfig, path: str,
                        progress: Callable[[int, int], None] | None = None) -> Episodes:
    """Generates and writes `path` via a temporary file, so a crash leaves no partial file that
    a later lookup would find."""
    from dstacks_jax.datagen.maze2d import generate_maze2d  # imports JAX + MuJoCo envs

    episodes = generate_maze2d(cfg, progress=progress)
    write_d4rl_hdf5_atomic(path, episodes)
    return episodes
