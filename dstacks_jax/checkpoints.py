"""Orbax checkpoints that rebuild their stack without the experiment file.

A checkpoint step holds three items:
  state        the TrainState pytree (params, EMA, optimizer states, step, RNG) of every module,
  normalizers  the fitted normaliser arrays,
  meta         JSON: the StackConfig and TrainConfig, the normaliser kinds, the library version.
Restoring reads `meta` first, rebuilds the stack, and restores the arrays into its exact structure.
Modules trained in different runs can be combined (`load_stack_from_modules`): the paper trains
2 + 3 + 3 modules and evaluates all 18 stacks.

Integrity. The stored arrays are compressed chunks without checksums of their own: a flipped
block inside one mostly decodes to other numbers, silently. So `meta` also records a CRC-32 of
every array (`checksums`) and of itself (`meta_checksum`); loading verifies both and names the
array or item that differs. Every failure to read a checkpoint is a `CheckpointError` naming the
item directory and, where known, the array. Checkpoints written before the checksums existed load
unverified.
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import zlib
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp
from etils import epath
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
    """A checkpoint is missing, unreadable, corrupt, or does not fit what it is loaded into."""


CHECKSUMS = "checksums"
META_CHECKSUM = "meta_checksum"
# Longest part of a storage library's error message kept in ours (they embed whole JSON specs).
_MAX_CAUSE = 300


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
    host_state = jax.device_get(state)
    arrays, normalizer_meta = _normalizer_items(stack.normalizers)
    meta = {"format_version": FORMAT_VERSION, "library_version": dstacks_jax.__version__,
            "step": step, "stack": to_dict(stack.config), "train": to_dict(train_config),
            "normalizers": normalizer_meta, "modules": sorted(stack.modules),
            **(extra_meta or {}),
            CHECKSUMS: {"state": array_checksums(host_state),
                        "normalizers": array_checksums(arrays)}}
    meta[META_CHECKSUM] = _meta_checksum(meta)
    manager = _manager(directory)
    manager.save(step, args=ocp.args.Composite(
        state=ocp.args.StandardSave(host_state),
        normalizers=ocp.args.StandardSave(arrays),
        meta=ocp.args.JsonSave(meta)), force=True)
    manager.wait_until_finished()
    manager.close()
    return step


def latest_step(directory: str) -> int | None:
    if not os.path.isdir(directory):
        return None
    manager = _manager(directory)
    try:
        return manager.latest_step()
    finally:
        manager.close()


def delete_steps_after(directory: str, step: int) -> list[int]:
    """Removes the checkpoints of `directory` after `step` (a run resumed from `step` redoes
    them); returns the removed steps."""
    manager = _manager(directory, max_to_keep=None)
    removed = [s for s in manager.all_steps() if s > step]
    for s in removed:
        manager.delete(s)
    manager.close()
    return removed


def read_meta(directory: str, step: int | None = None) -> tuple[int, dict]:
    """(step, meta) of the checkpoint at `step` (default: latest), its meta checksum verified."""
    step = _resolve_step(directory, step)
    meta = _restore_item(directory, step, "meta", ocp.args.JsonRestore())
    source = _item_path(directory, step, "meta")
    if not isinstance(meta, dict):
        raise CheckpointError(f"{source}: checkpoint is corrupt: meta is a "
                              f"{type(meta).__name__}, not a JSON object")
    stored = meta.get(META_CHECKSUM)
    if stored is not None and stored != _meta_checksum(meta):
        raise CheckpointError(f"{source}: checkpoint is corrupt: meta does not match its "
                              f"checksum ({META_CHECKSUM})")
    found = meta.get("format_version")
    if found not in (FORMAT_VERSION, PER_LEAF_MOMENTS_FORMAT):
        why = OLD_FORMATS.get(found, "") if isinstance(found, int) else ""
        raise CheckpointError(f"{directory}: checkpoint format {found!r} (written by dstacks_jax "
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
    """(stack, train state, train config, meta) of the checkpoint at `step` (default: latest).

    Raises CheckpointError naming the item (and array) for a missing, corrupt or mismatched
    checkpoint; the arrays are verified against the checksums in `meta` when it has them.
    """
    step, meta = read_meta(directory, step)
    meta_path = _item_path(directory, step, "meta")
    checksums = meta.get(CHECKSUMS)
    if checksums is not None and not (isinstance(checksums, dict) and all(
            isinstance(checksums.get(k), dict) for k in ("state", "normalizers"))):
        raise CheckpointError(f"{meta_path}: field '{CHECKSUMS}': expected "
                              "{'state': {...}, 'normalizers': {...}}")
    with _meta_errors(meta_path, "stack / train"):
        stack_config = from_dict(StackConfig, meta["stack"], "stack")
        train_config = from_dict(TrainConfig, meta["train"], "train")
    arrays = _restore_item(directory, step, "normalizers", ocp.args.StandardRestore())
    if checksums is not None:
        _verify(arrays, checksums["normalizers"], _item_path(directory, step, "normalizers"))
    with _meta_errors(meta_path, "normalizers"):
        normalizers = _normalizers_from(arrays, meta["normalizers"])
        stack = DecisionStack(stack_config, normalizers)
        abstract = jax.eval_shape(lambda k: init_train_state(stack, train_config, k),
                                  jax.random.PRNGKey(0))
    per_leaf = meta.get("format_version") == PER_LEAF_MOMENTS_FORMAT
    stored = _with_per_leaf_moments(abstract, train_config) if per_leaf else abstract
    _check_structure(directory, step, stored)
    state = _restore_item(directory, step, "state", ocp.args.StandardRestore(stored))
    if checksums is not None:
        _verify(state, checksums["state"], _item_path(directory, step, "state"))
    if per_leaf:
        state = _flatten_moments(state, abstract)
    return stack, state, train_config, meta


# ------------------------------------------------------------------------------------- integrity
def _leaf_name(path: tuple) -> str:
    """'modules.action.params.params.Dense_0.bias': a pytree path as orbax names the array."""
    parts = []
    for key in path:
        for attr in ("name", "key", "idx"):
            if hasattr(key, attr):
                parts.append(str(getattr(key, attr)))
                break
        else:
            parts.append(str(key))
    return ".".join(parts)


def _leaf_bytes(x: Any) -> np.ndarray:
    if jax.dtypes.issubdtype(getattr(x, "dtype", np.float32), jax.dtypes.prng_key):
        x = jax.random.key_data(x)
    return np.ascontiguousarray(np.asarray(x))


def array_checksums(tree: Any) -> dict[str, int]:
    """{array name: CRC-32 of its dtype, shape and bytes} of every leaf of `tree`."""
    out = {}
    for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
        arr = _leaf_bytes(leaf)
        crc = zlib.crc32(f"{arr.dtype.str}{arr.shape}".encode())
        out[_leaf_name(path)] = zlib.crc32(arr.data.cast("B") if arr.size else b"", crc)
    return out


def _verify(tree: Any, expected: dict, source: str) -> None:
    """Raises CheckpointError naming the first array of `tree` whose checksum differs."""
    found = array_checksums(tree)
    for name in sorted(set(found) | set(expected)):
        if found.get(name) != expected.get(name):
            problem = ("is not in the checkpoint's checksums" if name not in expected else
                       "is missing" if name not in found else "does not match its checksum")
            raise CheckpointError(f"{source}: checkpoint is corrupt: array '{name}' {problem}")


def _meta_checksum(meta: dict) -> int:
    """CRC-32 of `meta` without its own checksum, as canonical JSON (as stored and read back)."""
    rest = {k: v for k, v in meta.items() if k != META_CHECKSUM}
    return zlib.crc32(json.dumps(rest, sort_keys=True).encode())


def _item_path(directory: str, step: int, item: str) -> str:
    return os.path.join(directory, str(step), item)


def _short(error: BaseException) -> str:
    """A storage error's message without the JSON spec tensorstore appends, shortened."""
    text = str(error).split(" [tensorstore_spec=")[0].strip() or type(error).__name__
    return text if len(text) <= _MAX_CAUSE else text[:_MAX_CAUSE] + "..."


def _named_array(error: BaseException) -> str:
    """" (array 'NAME')" when a storage error says which array it was reading, else ""."""
    found = re.search(r'Error reading "([^"/]+)/', str(error))
    return f" (array '{found.group(1)}')" if found else ""


def _restore_item(directory: str, step: int, item: str, args: Any) -> Any:
    """One item of a checkpoint step; any failure to read it is a CheckpointError naming it."""
    manager = _manager(directory)
    try:
        return manager.restore(step, args=ocp.args.Composite(**{item: args}))[item]
    except CheckpointError:
        raise
    except Exception as e:  # the storage stack raises many types (ValueError, OSError, ...)
        raise CheckpointError(f"{_item_path(directory, step, item)}: checkpoint is corrupt or "
                              f"incomplete{_named_array(e)}: {_short(e)}") from None
    finally:
        manager.close()


class _meta_errors:
    """Turns a bad value in meta (a wrong type, a missing key, an invalid config) into a
    CheckpointError naming the meta file and the field."""

    def __init__(self, source: str, field: str):
        self.source, self.field = source, field

    def __enter__(self):
        return self

    def __exit__(self, kind, error, traceback):
        if error is None or isinstance(error, CheckpointError):
            return False
        # Everything in the block is derived from meta's values, so any exception there
        # (ConfigError, KeyError, TypeError, or a shape error while tracing the stack's init)
        # means meta describes no stack that can be built.
        if isinstance(error, Exception):
            raise CheckpointError(f"{self.source}: field '{self.field}': checkpoint meta is "
                                  f"invalid ({type(error).__name__}: {_short(error)})") from None
        return False


def _check_structure(directory: str, step: int, stored: Any) -> None:
    """Raises CheckpointError when the arrays the checkpoint holds (names, shapes, dtypes) are
    not those of the stack its config describes; read from the item's own metadata, so a
    mismatch is told apart from a corrupt array."""
    source = _item_path(directory, step, "state")
    handler = ocp.StandardCheckpointHandler()
    try:
        tree = handler.metadata(epath.Path(os.path.abspath(source)))  # orbax wants absolute
        tree = getattr(tree, "tree", tree)
        found = {_leaf_name(p): (tuple(m.shape), np.dtype(m.dtype))
                 for p, m in jax.tree_util.tree_flatten_with_path(tree)[0]}
    except Exception as e:  # as in _restore_item: any failure to read means a damaged item
        raise CheckpointError(f"{source}: checkpoint is corrupt or incomplete{_named_array(e)}: "
                              f"cannot read its array metadata: {_short(e)}") from None
    finally:
        handler.close()
    want = {}
    for path, leaf in jax.tree_util.tree_flatten_with_path(stored)[0]:
        dtype = leaf.dtype
        if jax.dtypes.issubdtype(dtype, jax.dtypes.prng_key):
            leaf = jax.eval_shape(jax.random.key_data, leaf)
        want[_leaf_name(path)] = (tuple(leaf.shape), np.dtype(leaf.dtype))
    for name in sorted(set(found) | set(want)):
        if found.get(name) != want.get(name):
            detail = ("is not in the checkpoint" if name not in found else
                      "is in the checkpoint but not in the stack" if name not in want else
                      f"has shape/dtype {found[name]}, the stack needs {want[name]}")
            raise CheckpointError(f"{source}: stored arrays do not match the stack its config "
                                  f"describes: array '{name}' {detail}")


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

    The observation module, its horizon, goal handling and the stack's ordering come from the
    'observation' checkpoint (a 'reward' checkpoint must have the same ordering); the reward /
    action modules and the context window from the 'action' checkpoint.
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
                  use_reward="reward" in directories, ordering=obs_cfg.ordering)
    if obs_cfg.ordering == "rsa" and obs_cfg.context_future != base.context_future:
        # An "rsa" observation module reads the rewards planned over context_future steps.
        raise CheckpointError(
            f"{directories['observation']}: stack.context_future={obs_cfg.context_future} differs "
            f"from {base.context_future} in {directories['action']} (ordering 'rsa')")
    if "reward" in directories:
        reward_cfg = loaded["reward"][0].config
        # The ordering decides what the observation and reward modules read (their inputs).
        if reward_cfg.ordering != obs_cfg.ordering:
            raise CheckpointError(
                f"{directories['reward']}: stack.ordering={reward_cfg.ordering!r} differs from "
                f"{obs_cfg.ordering!r} in {directories['observation']}")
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
