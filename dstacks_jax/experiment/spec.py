"""Experiment files to typed configs: the boundary between ConfigDicts and the library.

An experiment file's `get_config()` returns a ConfigDict with
    seed, data (DataConfig fields), stack (StackConfig fields except obs_dim / act_dim / goal_dim,
    which come from the dataset), train (TrainConfig fields), env (EnvConfig), eval (EvalConfig).
`parse_experiment` turns it into typed frozen dataclasses, failing on unknown keys or wrong types;
`build_stack_config` completes the stack section with the sizes of the dataset.
"""

from __future__ import annotations

import importlib.util
import os
import types
from typing import Any

from dstacks_jax.configs import (ConfigError, ExperimentConfig, StackConfig,
                                 check_target_return, from_dict, validate_stack)
from dstacks_jax.data.episodes import Episodes

_DERIVED_STACK_FIELDS = ("obs_dim", "act_dim", "goal_dim")


def load_experiment_module(path: str) -> types.ModuleType:
    """The experiment file at `path` as a module (its get_config(arg) builds the ConfigDict)."""
    name = "experiment_" + os.path.splitext(os.path.basename(path))[0].replace("-", "_")
    spec = importlib.util.spec_from_file_location(name, path)
    if spec is None or spec.loader is None:
        raise FileNotFoundError(f"experiment file {path!r} cannot be loaded")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def load_experiment_config(spec: str) -> Any:
    """The ConfigDict of "file.py" or "file.py:argument", as `--config` reads it."""
    path, _, argument = spec.partition(":")
    module = load_experiment_module(path)
    return module.get_config(argument) if argument else module.get_config()


def parse_experiment(config: Any) -> tuple[ExperimentConfig, dict]:
    """(typed experiment config, stack fields) of an experiment ConfigDict or mapping."""
    values = config.to_dict() if hasattr(config, "to_dict") else dict(config)
    stack_fields = dict(values.pop("stack", {}))
    derived = sorted(set(stack_fields) & set(_DERIVED_STACK_FIELDS))
    if derived:
        raise ConfigError(f"stack.{derived[0]} is taken from the dataset; remove it from the config")
    experiment = from_dict(ExperimentConfig, values)
    ecfg = experiment.eval
    check_target_return("eval", ecfg.target_return, ecfg.target_return_from_data,
                        ecfg.target_return_quantile)
    # Check the stack keys now (with placeholder sizes) so a typo fails before any data work.
    from_dict(StackConfig, {**stack_fields, "obs_dim": 1, "act_dim": 1, "goal_dim": 1}, "stack")
    return experiment, stack_fields


def build_stack_config(stack_fields: dict, episodes: Episodes) -> StackConfig:
    """StackConfig with the sizes of `episodes` (goal size: 1 for returns, else the goal dims)."""
    goal_kind = stack_fields.get("goal_kind", "return")
    goal_dims = tuple(stack_fields.get("goal_obs_dims", ()))
    goal_dim = 1 if goal_kind == "return" else len(goal_dims)
    if goal_kind == "dataset" and episodes.goals is None:
        raise ConfigError("stack.goal_kind='dataset' but the dataset has no goals (infos/goal)")
    fields = {**stack_fields, "obs_dim": episodes.obs_dim, "act_dim": episodes.act_dim,
              "goal_dim": goal_dim}
    return validate_stack(from_dict(StackConfig, fields, "stack"))
