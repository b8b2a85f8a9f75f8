"""Orbax checkpoints that rebuild their stack without the experiment file.

A checkpoint step holds three items:
  state        the TrainState pytree (params, EMA, optimizer states, step, RNG) of every module,
  normalizers  the fitted normaliser arrays,
  meta         JSON: the StackConfig and TrainConfig, the normaliser kinds, the library version.
Restoring reads `meta` first, rebuilds the stack, and restores the arrays into its exact structure.
Modules trained in different runs can be combined (`load_stack_from_modules`): the paper trains
2 + 3 + 3 modules and evaluates all 18 stacks.
"""

from __future__ import annotations

import dataclasses
import os
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp
from jax.flatten_util import ravel_pytree

import dstacks_jax
from dstacks_jax.configs import StackConfig, TrainConfig, from_dict, to_dict
from dstacks_jax.data.normalizers import (DataNormalizers, data_normalizers_from_dict,
                                          data_normalizers_to_dict)
from dstacks_jax.stack import DecisionStack
from dstacks_jax.train import TrainState, init_train_state, make_optimizer

FORMAT_VERSION = 3
# Why each older format cannot be read: retrain, or load with the library version that wrote it.
OLD_FORMATS = {1: "format 1 kept each U-Net residual block's step projection in the block; "
                  "format 2 (2026-12-13) keeps all of them under the U-Net's step_embedding"}
# An older format that is read and converted on load: format 2 kept Adam's moments per parameter
# leaf, format 3 keeps them as one flat vector per module (ravel_pytree order).
PER_LEAF_MOMENTS_FORMAT = 2
ITEMS = ("state", "normalizers", "meta")


class CheckpointError(ValueError):
    """A checkpoint is missing, unreadable, or does not fit what it is loaded into."""


def _manager(directory: str, max_to_keep: int | None = 3) -> ocp.CheckpointManager:
    options = ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=True)
    return ocp.CheckpointManager(os.path.abspath(directory), options=options, item_names=ITEMS)


def _normalizer_items(normalizers: DataNormalizers) -> tuple[dict, dict]:
    """(arrays pytree, JSON description) of the dataset normalisers."""
    described = data_normalizers_to_dict(normalizers)
    arrays = {name: described[name].pop("arrays") for name in ("observations", "actions")}
    return arrays, described


def save_checkpoint(directory: str, state: TrainState, stack: DecisionStack,
                    train_config: TrainConfig, extra_meta: dict | None = None) -> int:
    """Writes `state` at its step into `directory` (an orbax CheckpointManager root)."""
    step = int(state.step)
    arrays, normalizer_meta = _normalizer_items(stack.normalizers)
    meta = {"format_version": FORMAT_VERSION, "library_version": dstacks_jax.__version__,
            "step": step, "stack": to_dict(stack.config), "train": to_dict(train_config),
            "normalizers": normalizer_meta, "modules": sorted(stack.modules),
            **(extra_meta or {})}
    manager = _manager(directory)
    manager.save(step, args=ocp.args.Composite(
        state=ocp.args.StandardSave(jax.device_get(state)),
        normalizers=ocp.args.StandardSave(arrays),
        meta=ocp.args.JsonSave(meta)), force=True)
    manager.wait_until_finished()
    manager.close()
    return step


def latest_step(directory: str) -> int | None:
    if not os.path.isdir(directory):
        return None
    manager = _manager(directory)
    step = manager.latest_step()
    manager.close()
    return step


def read_meta(directory: str, step: int | None = None) -> tuple[int, dict]:
    step = _resolve_step(directory, step)
    manager = _manager(directory)
    meta = manager.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"]
    manager.close()
    found = meta.get("format_version")
    if found not in (FORMAT_VERSION, PER_LEAF_MOMENTS_FORMAT):
        why = OLD_FORMATS.get(found, "")
        raise CheckpointError(f"{directory}: checkpoint format {found} (written by dstacks_jax "
                              f"{meta.get('library_version')}) is not the supported format "
                              f"{FORMAT_VERSION}" + (f": {why}" if why else ""))
    return step, meta


def _resolve_step(directory: str, step: int | None) -> int:
    if not os.path.isdir(directory):
        raise CheckpointError(f"checkpoint directory {directory!r} does not exist")
    found = latest_step(directory) if step is None else step
    if found is None:
        raise CheckpointError(f"no checkpoint found in {directory!r}")
    return found


def load_checkpoint(directory: str, step: int | None = None
                    ) -> tuple[DecisionStack, TrainState, TrainConfig, dict]:
    """(stack, train state, train config, meta) of the checkpoint at `step` (default: latest)."""
    step, meta = read_meta(directory, step)
    stack_config = from_dict(StackConfig, meta["stack"])
    train_config = from_dict(TrainConfig, meta["train"])
    manager = _manager(directory)
    arrays = manager.restore(step, args=ocp.args.Composite(
        normalizers=ocp.args.StandardRestore()))["normalizers"]
    normalizers = _normalizers_from(arrays, meta["normalizers"])
    stack = DecisionStack(stack_config, normalizers)
    abstract = jax.eval_shape(lambda k: init_train_state(stack, train_config, k),
                              jax.random.PRNGKey(0))
    per_leaf = meta["format_version"] == PER_LEAF_MOMENTS_FORMAT
    stored = _with_per_leaf_moments(abstract, train_config) if per_leaf else abstract
    try:
        state = manager.restore(step, args=ocp.args.Composite(
            state=ocp.args.StandardRestore(stored)))["state"]
    except (ValueError, KeyError) as e:
        raise CheckpointError(f"{directory} step {step}: stored arrays do not match the stack "
                              f"its config describes: {e}") from e
    finally:
        manager.close()
    if per_leaf:
        state = _flatten_moments(state, abstract)
    return stack, state, train_config, meta


def _with_per_leaf_moments(abstract: TrainState, train_config: TrainConfig) -> TrainState:
    """`abstract` with each module's optimizer state as format 2 stored it: over the tree."""
    modules = {role: m.replace(opt_state=jax.eval_shape(
        make_optimizer(getattr(train_config, role)).init, m.params))
        for role, m in abstract.modules.items()}
    return abstract.replace(modules=modules)


def _flatten_moments(state: TrainState, abstract: TrainState) -> TrainState:
    """Format 2 -> 3: every per-leaf moment tree raveled into the flat vector that the flat
    optimizer state (`abstract`) has in its place; counters are kept."""
    modules = {}
    for role, module in state.modules.items():
        flat = abstract.modules[role].opt_state
        # The flat state's structure is a prefix of the per-leaf one: a 1-D leaf there stands
        # for a whole moment tree here.
        opt_state = jax.tree_util.tree_map(
            lambda slot, stored: ravel_pytree(stored)[0] if len(slot.shape) == 1 else stored,
            flat, module.opt_state)
        modules[role] = module.replace(opt_state=opt_state)
    return state.replace(modules=modules)


def _normalizers_from(arrays: dict, meta: dict) -> DataNormalizers:
    described = {k: (dict(v) if isinstance(v, dict) else v) for k, v in meta.items()}
    for name in ("observations", "actions"):
        described[name]["arrays"] = {k: np.asarray(v) for k, v in arrays[name].items()}
    return data_normalizers_from_dict(described)


# Fields that every module of a combined stack must agree on (the data and the windows).
_SHARED_FIELDS = ("obs_dim", "act_dim", "goal_dim", "goal_kind", "goal_obs_dims")


def load_stack_from_modules(directories: dict[str, str], use_ema: bool = True
                            ) -> tuple[DecisionStack, dict]:
    """Combines modules from separate checkpoints: {role: checkpoint dir} -> (stack, params).

    The observation module, its horizon and goal handling come from the 'observation'
    checkpoint; the reward / action modules and the context window from the 'action' checkpoint.
    The checkpoints must share the data (dims, goals, normalisers); a mismatch names the field.
    """
    missing = {"observation", "action"} - set(directories)
    if missing:
        raise CheckpointError(f"need checkpoints for {sorted(missing)}; got {sorted(directories)}")
    loaded = {role: load_checkpoint(d) for role, d in directories.items()}
    base = loaded["action"][0].config
    for role, (stack, *_rest) in loaded.items():
        for field in _SHARED_FIELDS:
            if getattr(stack.config, field) != getattr(base, field):
                raise CheckpointError(
                    f"{directories[role]}: stack.{field}={getattr(stack.config, field)!r} differs "
                    f"from {getattr(base, field)!r} in {directories['action']}")
        _check_same_normalizers(stack.normalizers, loaded["action"][0].normalizers,
                                directories[role])
    obs_cfg = loaded["observation"][0].config
    fields = dict(observation=obs_cfg.observation, obs_horizon=obs_cfg.obs_horizon,
                  obs_history=obs_cfg.obs_history, goal_inpaint=obs_cfg.goal_inpaint,
                  progressive_goal_rate=obs_cfg.progressive_goal_rate,
                  goal_hold_radius=obs_cfg.goal_hold_radius, goal_rest_dims=obs_cfg.goal_rest_dims,
                  use_reward="reward" in directories)
    if "reward" in directories:
        reward_cfg = loaded["reward"][0].config
        if reward_cfg.context_length != base.context_length and reward_cfg.reward.kind != "mlp":
            raise CheckpointError(
                f"{directories['reward']}: context length {reward_cfg.context_length} differs from "
                f"{base.context_length} in {directories['action']}")
        fields["reward"] = reward_cfg.reward
    config = dataclasses.replace(base, **fields)
    stack = DecisionStack(config, loaded["action"][0].normalizers)
    params = {}
    for role in stack.modules:
        module_state = loaded[role][1].modules[role]
        params[role] = module_state.ema_params if use_ema else module_state.params
    return stack, params


def _check_same_normalizers(a: DataNormalizers, b: DataNormalizers, source: str) -> None:
    da, db = data_normalizers_to_dict(a), data_normalizers_to_dict(b)
    for name in ("observations", "actions"):
        same = da[name]["kind"] == db[name]["kind"] and all(
            np.allclose(da[name]["arrays"][k], db[name]["arrays"][k]) for k in da[name]["arrays"])
        if not same:
            raise CheckpointError(f"{source}: the {name} normaliser differs: the modules were "
                                  f"trained on different data")
    for name in ("reward_scale", "returns_scale", "goal_obs_dims"):
        if da[name] != db[name]:
            raise CheckpointError(f"{source}: normalizers.{name} {da[name]} != {db[name]}")


def stack_params(state: TrainState, use_ema: bool = True) -> dict[str, Any]:
    """{role: params} of a train state, EMA by default (what the release evaluates)."""
    return {role: (m.ema_params if use_ema else m.params) for role, m in state.modules.items()}
