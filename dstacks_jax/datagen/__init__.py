"""Offline datasets made here: Maze2D by D4RL's scripted controller (batched), and a registry that
finds dataset files or generates small Maze2D ones on demand.

    from dstacks_jax.datagen import load_dataset, run_datagen
    episodes = load_dataset("maze2d-umaze", num_steps=20_000)   # generated on first use
    path = run_datagen(get_config())    # what `dstacks datagen --config <file>` calls

Locomotion datasets (generator="locomotion", datagen/locomotion.py) are rollouts of behaviour
policies stored in results/behaviour/<env>/ (trained on a GPU by datagen/behaviour.py).
"""

from __future__ import annotations

import os
from typing import Any, Callable

from dstacks_jax.datagen.maze2d_settings import (
    MAZE2D_DEFAULT_STEPS,
    MAZE2D_ENV_NAMES,
    Maze2DGenConfig,
    as_maze2d_config,
    maze2d_config_dict,
)
from dstacks_jax.datagen.registry import (
    DATA_DIR_ENV,
    KNOWN_DATASETS,
    LOCOMOTION_DATASETS,
    MAZE2D_DATASETS,
    DatasetNotFoundError,
    dataset_filename,
    default_data_dir,
    find_dataset,
    load_dataset,
    write_maze2d_atomic,
)

GENERATORS = ("maze2d", "locomotion")


def output_path(config: Any) -> str:
    """config.output, or (when empty) the registry's path for its env_name / num_steps / seed."""
    out = config.get("output", "") if hasattr(config, "get") else ""
    if out:
        return os.path.expanduser(out)
    return os.path.join(default_data_dir(), dataset_filename(
        config["env_name"], config["num_steps"], config.get("seed", 0)))


def run_datagen(config: Any, progress: Callable[[int, int], None] | None = None) -> str:
    """Runs the generator an experiment ConfigDict names (config.generator) and writes its
    dataset; returns the written path. progress(steps_done, total_steps) after each chunk."""
    generator = config.get("generator", "maze2d")
    if generator not in GENERATORS:
        raise ValueError(f"generator: expected one of {list(GENERATORS)}, got {generator!r}")
    if generator == "locomotion":  # behaviour-policy rollouts (datagen/locomotion.py)
        from dstacks_jax.datagen.locomotion import locomotion_output_path, write_locomotion

        path = locomotion_output_path(config)
        write_locomotion(config, path, progress=progress)
        return path
    cfg = as_maze2d_config(config)
    path = output_path(config)
    write_maze2d_atomic(cfg, path, progress=progress)
    return path


def __getattr__(name: str):
    # The generator imports JAX and the MuJoCo envs: load it only when asked for.
    if name in ("generate_maze2d", "write_maze2d", "make_maze2d_rollout", "maze_tables"):
        from dstacks_jax.datagen import maze2d

        return getattr(maze2d, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = [
    "DATA_DIR_ENV", "GENERATORS", "KNOWN_DATASETS", "LOCOMOTION_DATASETS", "MAZE2D_DATASETS",
    "MAZE2D_DEFAULT_STEPS", "MAZE2D_ENV_NAMES", "DatasetNotFoundError", "Maze2DGenConfig",
    "as_maze2d_config", "dataset_filename", "default_data_dir", "find_dataset",
    "generate_maze2d", "load_dataset", "make_maze2d_rollout", "maze2d_config_dict", "maze_tables",
    "output_path", "run_datagen", "write_maze2d",
]
