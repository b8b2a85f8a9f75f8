"""A trained Decision Stack as a planner to embed in other JAX code, live or exported.

    planner = load_planner("workdirs/hopper")          # a work dir (or its checkpoints/ dir)
    state = planner.init(planner.params, observation, goal, key)
    action, state = planner.act(planner.params, state, observation, goal, key, previous_reward)

`init` and `act` are pure functions of arrays: jit them, vmap them over environments (share
`params`), put them inside your own `lax.scan`. Everything a checkpoint brings is in `params`
(module weights and the dataset's normalisers), so one compiled planner serves every checkpoint
of the same shapes; `controls` (`PlanControls`: guidance weight and temperature of each diffusion
module, default `planner.controls`, the config's values) are traced too, so sweeping them does not
compile again. `goal` is [goal_dim]: the target return in scaled units ([1], e.g. 0.85 for hopper)
for a return-conditioned stack, the goal in environment coordinates for a goal-reaching one
(Maze2D's target (x, y)). Observations and actions are in environment units.

`export_planner` writes `init` and `act`, batched over a fixed number of environments, as
serialized `jax.export` artifacts that run with JAX alone (no dstacks_jax, no experiment file):

    <dir>/init.jaxexport  init(params, observation [B, obs_dim], goal [B, goal_dim],
                               key uint32[B, 2], controls) -> state
    <dir>/act.jaxexport   act(params, state, observation [B, obs_dim], goal [B, goal_dim],
                              key uint32[B, 2], previous_reward [B], controls) -> (action, state)
    <dir>/params.npz      this checkpoint's params, one array per leaf (planner.json's order)
    <dir>/planner.json    shapes, dtypes and names of every input, the controls' defaults

where params, state and controls are flat lists of arrays (orders in planner.json). The params are
inputs of the artifact, not constants baked into it: another checkpoint of the same shapes runs
through the same artifact with its own params.npz, and the artifact stays small.
"""

from __future__ import annotations

import json
import os
from typing import Any, Callable, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from dstacks_jax.checkpoints import CheckpointError, load_checkpoint, stack_params
from dstacks_jax.configs import StackConfig, to_dict
from dstacks_jax.stack import DecisionStack, PlanControls, PlannerState

EXPORT_FORMAT = 1
INIT_FILE, ACT_FILE, PARAMS_FILE, META_FILE = ("init.jaxexport", "act.jaxexport", "params.npz",
                                               "planner.json")


class Planner(NamedTuple):
    """A stack's planner as pure functions (module docstring).

    params: {"modules": {role: module params}, "normalizers": DataNormalizers}, a pytree.
    init(params, observation [obs_dim], goal [goal_dim], key, controls=None) -> PlannerState.
    act(params, state, observation, goal, key, previous_reward [] = 0, controls=None)
      -> (action [act_dim], PlannerState).
    controls: the config's PlanControls (None in init / act means the same).
    target_return: the work dir's target return (scaled units: the one its evaluation used, else
      its config's eval.target_return) if it has one, else None.
    """

    params: dict
    init: Callable[..., PlannerState]
    act: Callable[..., tuple[jax.Array, PlannerState]]
    controls: PlanControls
    config: StackConfig
    stack: DecisionStack
    target_return: float | None = None


def make_planner(stack: DecisionStack, params: dict,
                 target_return: float | None = None) -> Planner:
    """The Planner of `stack` with module params `params` ({role: params})."""

    def init(planner_params: dict, observation: jax.Array, goal: jax.Array, key: jax.Array,
             controls: PlanControls | None = None) -> PlannerState:
        view = stack.with_normalizers(planner_params["normalizers"])
        return view.init_state(planner_params["modules"], observation, goal, key, controls)

    def act(planner_params: dict, state: PlannerState, observation: jax.Array, goal: jax.Array,
            key: jax.Array, previous_reward: jax.Array | float = 0.0,
            controls: PlanControls | None = None) -> tuple[jax.Array, PlannerState]:
        view = stack.with_normalizers(planner_params["normalizers"])
        return view.act(planner_params["modules"], state, observation, goal, key,
                        previous_reward, controls)

    bundle = {"modules": params, "normalizers": stack.normalizers}
    return Planner(params=bundle, init=init, act=act, controls=stack.controls(),
                   config=stack.config, stack=stack, target_return=target_return)


def load_planner(workdir: str, *, step: int | None = None, use_ema: bool = True) -> Planner:
    """The Planner of the checkpoint in `workdir` (a work dir holding checkpoints/, or a
    checkpoint directory itself) at `step` (default: the latest); EMA weights by default."""
    workdir = os.path.expanduser(workdir)
    directory = os.path.join(workdir, "checkpoints")
    if not os.path.isdir(directory):
        directory = workdir
    if not os.path.isdir(directory):
        raise CheckpointError(f"{workdir!r} is neither a work dir nor a checkpoint directory")
    stack, state, _, _ = load_checkpoint(directory, step)
    return make_planner(stack, stack_params(state, use_ema), _target_return(workdir))


def _target_return(workdir: str) -> float | None:
    """The target return the work dir was evaluated at (eval.json), else eval.target_return of
    its config (config.json), else None. A config whose eval.target_return_from_data is set has
    no target of its own (it is resolved from the data when the run evaluates), so without an
    eval.json there is none."""
    evaluation = os.path.join(workdir, "eval.json")
    if os.path.isfile(evaluation):
        with open(evaluation) as f:
            value = json.load(f).get("target_return")
        if value is not None:
            return float(value)
    path = os.path.join(workdir, "config.json")
    if not os.path.isfile(path):
        return None
    with open(path) as f:
        eval_config = json.load(f).get("eval", {})
    value = eval_config.get("target_return")
    if value is None or eval_config.get("target_return_from_data", False):
        return None
    return float(value)


# ---------------------------------------------------------------------------------------------
# Export


def _names(tree: Any) -> list[str]:
    return [jax.tree_util.keystr(path) for path, _ in jax.tree_util.tree_leaves_with_path(tree)]


def _specs(tree: Any) -> list[dict]:
    """[{name, shape, dtype}] of the leaves of `tree`, in flattening order."""
    return [{"name": name, "shape": list(np.shape(leaf)), "dtype": str(np.asarray(leaf).dtype)}
            for name, leaf in zip(_names(tree), jax.tree.leaves(tree))]


def _as_arrays(tree: Any) -> Any:
    """Every leaf as a NumPy array (Python floats such as reward scales as float32)."""
    return jax.tree.map(lambda x: np.asarray(x, np.float32) if isinstance(x, float)
                        else np.asarray(x), tree)


def export_planner(planner: Planner, out_dir: str, *, batch_size: int = 1,
                   platforms: Sequence[str] | None = None) -> dict:
    """Writes the planner, batched over `batch_size` environments, to `out_dir` (module
    docstring); returns the planner.json content. platforms: jax.export's (default: the
    current backend), e.g. ("cpu", "cuda") for one artifact that runs on both."""
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    cfg = planner.config
    params = _as_arrays(planner.params)
    params_leaves, params_def = jax.tree.flatten(params)
    controls_leaves, controls_def = jax.tree.flatten(planner.controls)
    b = batch_size
    example_obs = jnp.zeros((b, cfg.obs_dim), jnp.float32)
    example_goal = jnp.zeros((b, cfg.goal_dim), jnp.float32)
    example_keys = jax.random.split(jax.random.PRNGKey(0), b)
    state_shapes = jax.eval_shape(
        jax.vmap(planner.init, in_axes=(None, 0, 0, 0, None)), params, example_obs,
        example_goal, example_keys, planner.controls)
    state_def = jax.tree.structure(state_shapes)

    def init_flat(p_leaves, observation, goal, key, c_leaves):
        p, c = params_def.unflatten(p_leaves), controls_def.unflatten(c_leaves)
        state = jax.vmap(planner.init, in_axes=(None, 0, 0, 0, None))(p, observation, goal,
                                                                       key, c)
        return jax.tree.leaves(state)

    def act_flat(p_leaves, s_leaves, observation, goal, key, previous_reward, c_leaves):
        p, c = params_def.unflatten(p_leaves), controls_def.unflatten(c_leaves)
        state = state_def.unflatten(s_leaves)
        action, state = jax.vmap(planner.act, in_axes=(None, 0, 0, 0, 0, 0, None))(
            p, state, observation, goal, key, previous_reward, c)
        return action, jax.tree.leaves(state)

    spec = lambda x: jax.ShapeDtypeStruct(np.shape(x), jnp.asarray(x).dtype)
    p_specs = [spec(x) for x in params_leaves]
    c_specs = [spec(x) for x in controls_leaves]
    s_specs = [jax.ShapeDtypeStruct(x.shape, x.dtype) for x in jax.tree.leaves(state_shapes)]
    io = (spec(example_obs), spec(example_goal), spec(example_keys))
    reward = jax.ShapeDtypeStruct((b,), jnp.float32)
    kw = {} if platforms is None else {"platforms": tuple(platforms)}
    exported_init = jax.export.export(jax.jit(init_flat), **kw)(p_specs, *io, c_specs)
    exported_act = jax.export.export(jax.jit(act_flat), **kw)(p_specs, s_specs, *io, reward,
                                                              c_specs)
    os.makedirs(out_dir, exist_ok=True)
    for name, exported in ((INIT_FILE, exported_init), (ACT_FILE, exported_act)):
        with open(os.path.join(out_dir, name), "wb") as f:
            f.write(exported.serialize())
    np.savez(os.path.join(out_dir, PARAMS_FILE),
             **{f"p{i:05d}": np.asarray(x) for i, x in enumerate(params_leaves)})
    meta = {
        "format": EXPORT_FORMAT, "batch_size": b, "platforms": list(exported_act.platforms),
        "obs_dim": cfg.obs_dim, "act_dim": cfg.act_dim, "goal_dim": cfg.goal_dim,
        "goal_kind": cfg.goal_kind, "target_return": planner.target_return,
        "key": {"shape": [b, 2], "dtype": "uint32",
                "note": "raw jax.random.PRNGKey data, one key per environment"},
        "params": [{**s, "npz_key": f"p{i:05d}"} for i, s in enumerate(_specs(params))],
        "state": [{"name": n, "shape": list(x.shape), "dtype": str(x.dtype)}
                  for n, x in zip(_names(state_shapes), jax.tree.leaves(state_shapes))],
        "controls": [{**s, "default": float(np.asarray(x))}
                     for s, x in zip(_specs(planner.controls), controls_leaves)],
        "stack": to_dict(cfg),
    }
    with open(os.path.join(out_dir, META_FILE), "w") as f:
        json.dump(meta, f, indent=2)
    return meta


def load_exported_params(out_dir: str) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """(params, default controls) of an exported planner as the flat lists its functions take
    (NumPy only; the same few lines work without this package: see docs/planner.md)."""
    with open(os.path.join(out_dir, META_FILE)) as f:
        meta = json.load(f)
    with np.load(os.path.join(out_dir, PARAMS_FILE), allow_pickle=False) as npz:
        params = [npz[p["npz_key"]] for p in meta["params"]]
    controls = [np.asarray(c["default"], c["dtype"]) for c in meta["controls"]]
    return params, controls


__all__ = ["Planner", "export_planner", "load_exported_params", "load_planner", "make_planner"]
