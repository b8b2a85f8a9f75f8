"""The dataset of an experiment, as its evaluation env presents it, split into device windows.

Loads the episodes (a file, or the registry, which may generate them), adapts them to the env
(POMDP occlusion, compositional action transforms), fits the normalisers on the training split
and builds the windowed datasets the training loop samples from.
"""

from __future__ import annotations

import json
import os
from typing import Callable

import numpy as np

from dstacks_jax.configs import ConfigError, DataConfig, ExperimentConfig, StackConfig
from dstacks_jax.data.episodes import Episodes, arrays_sha256, split_by_episode
from dstacks_jax.data.hdf5 import load_episodes
from dstacks_jax.data.normalizers import fit_data_normalizers
from dstacks_jax.data.windows import WindowedDataset, make_windowed_dataset
from dstacks_jax.experiment.environment import find_wrapper, make_experiment_env


def load_experiment_episodes(data: DataConfig,
                             progress: Callable[[int, int], None] | None = None) -> Episodes:
    """The dataset of an experiment: an explicit file/folder, else the registry (may generate)."""
    if data.path:
        path = os.path.expanduser(data.path)
        if not os.path.exists(path):
            raise FileNotFoundError(f"data.path={data.path!r} does not exist")
        return load_episodes(path)
    if not data.name:
        raise ConfigError("set data.path (a D4RL .hdf5 file or Minari folder) or data.name")
    from dstacks_jax.datagen import load_dataset
    return load_dataset(data.name, data_dir=data.data_dir or None,
                        num_steps=data.num_steps or None, generate=data.generate,
                        progress=progress)


DATA_RECORD_FILE = "data.json"


def data_record(episodes: Episodes) -> dict:
    """What identifies the dataset a run trained on: its file (name, sha256, bytes), its size
    and the sha256 of its arrays (`arrays_sha256`).

    Two generations of a locomotion dataset on different machines can differ (docs/datasets.md),
    so a run records the bytes it read, not only the dataset's name."""
    record = {"source": os.path.basename(os.path.normpath(episodes.source)),
              "steps": int(episodes.num_steps), "episodes": int(episodes.num_episodes),
              "arrays_sha256": arrays_sha256(episodes)}
    if os.path.isfile(episodes.source):
        from dstacks_jax.datagen.policy_files import file_sha256

        record.update(sha256=file_sha256(episodes.source),
                      bytes=os.path.getsize(episodes.source))
    return record


def write_data_record(workdir: str, record: dict) -> None:
    """Writes `record` (data_record) to <workdir>/data.json; a work dir that already holds one
    must have trained on the same data: resuming or evaluating on another file would mix two
    datasets (and, for methods that fit their normalisers at load time, score with the wrong
    ones)."""
    path = os.path.join(workdir, DATA_RECORD_FILE)
    if os.path.exists(path):
        with open(path) as f:
            previous = json.load(f)
        # The same arrays in a rewritten file (other metadata) are the same data; a record from
        # before arrays were hashed can only be matched by the file's bytes.
        both_hashed = previous.get("arrays_sha256") and record.get("arrays_sha256")
        keys = ("arrays_sha256" if both_hashed else "sha256", "steps", "episodes")
        if {k: previous.get(k) for k in keys} != {k: record.get(k) for k in keys}:
            raise ConfigError(
                f"{workdir} was trained on other data ({previous}); this run loaded {record}. "
                f"Use the same dataset file, another --workdir, or --overwrite")
    os.makedirs(workdir, exist_ok=True)
    with open(path, "w") as f:
        json.dump(record, f, indent=2, sort_keys=True)


def prepare_datasets(experiment: ExperimentConfig, stack_config: StackConfig, episodes: Episodes
                     ) -> tuple[WindowedDataset, WindowedDataset | None]:
    """Splits by episode, fits the normalisers on the training split, builds device windows."""
    data = experiment.data
    train_episodes, val_episodes = split_by_episode(episodes, data.val_fraction, data.split_seed)
    goal_dims = stack_config.goal_obs_dims or None
    normalizers = fit_data_normalizers(
        train_episodes, data.normalizer, reward_scale=data.reward_scale,
        returns_scale=data.returns_scale, goal_obs_dims=goal_dims)
    window = stack_config.window_length

    def windows(eps):
        return make_windowed_dataset(eps, window, normalizers=normalizers, gamma=data.gamma,
                                     goal_obs_dims=goal_dims if eps.goals is not None else None)

    return windows(train_episodes), (windows(val_episodes) if val_episodes is not None else None)


def occlude_for_env(episodes: Episodes, experiment: ExperimentConfig) -> Episodes:
    """POMDP experiments: drop from the dataset the observation dims the env hides (env.pomdp).

    A dataset that already has the occluded size is taken as occluded; any other size is an error.
    """
    if not experiment.env.pomdp:
        return episodes
    env = find_wrapper(make_experiment_env(experiment), "kept")
    kept = list(env.kept)
    if episodes.obs_dim == len(kept):
        return episodes
    full = len(kept) + len(env.occluded)
    if episodes.obs_dim != full:
        raise ConfigError(f"env.pomdp={experiment.env.pomdp!r}: the dataset has {episodes.obs_dim} "
                          f"observation dims, expected {full} (full) or {len(kept)} (occluded)")
    return Episodes.from_flat(
        episodes.observations[:, kept], episodes.actions, episodes.rewards, episodes.terminals,
        episodes.timeouts, goals=episodes.goals,
        metadata={**episodes.metadata, "occluded_dims": list(env.occluded)}, source="occluded")


def transform_actions_for_env(episodes: Episodes, experiment: ExperimentConfig) -> Episodes:
    """Compositional variants: the env applies force = M a, so the dataset's recorded forces f
    become the actions a = M^-1 f the policy must output in the transformed env."""
    if not experiment.env.action_transform:
        return episodes
    wrapper = find_wrapper(make_experiment_env(experiment), "transform_action")
    matrix = np.asarray(wrapper.matrix, np.float64)
    if episodes.act_dim != matrix.shape[0]:
        raise ConfigError(f"env.action_transform needs {matrix.shape[0]}-D actions, the dataset "
                          f"has {episodes.act_dim}")
    actions = np.linalg.solve(matrix, episodes.actions.T.astype(np.float64)).T
    return Episodes.from_flat(
        episodes.observations, actions.astype(np.float32), episodes.rewards, episodes.terminals,
        episodes.timeouts, goals=episodes.goals,
        metadata={**episodes.metadata, "action_transform": experiment.env.action_transform},
        source="transformed")


def adapt_dataset_to_env(episodes: Episodes, experiment: ExperimentConfig) -> Episodes:
    """The dataset as the evaluation env presents it: occluded observations, mapped actions."""
    return transform_actions_for_env(occlude_for_env(episodes, experiment), experiment)
