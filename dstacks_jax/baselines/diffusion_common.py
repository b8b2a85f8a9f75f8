"""What the two diffusion baselines (Decision Diffuser, Diffuser) share.

Both are built from the stack's parts: each of their networks (a trajectory diffusion model, an
inverse-dynamics MLP, a value function) is a `Module` whose loss reads a `Window`, and each is
updated by the stack's own `train.make_module_update` (Adam on the flat parameter vector, EMA,
non-finite updates dropped). This file adds what a method around them needs: the windowed data
of a `MethodData` under the method's own normaliser, init / train_steps over named modules,
the start / goal inpainting of a plan (Maze2D: the current observation at position 0, the
target at the last position), and the budget=cpu overrides of both (`cpu_budget_overrides`).
"""

from __future__ import annotations

import dataclasses
from typing import Callable, Mapping, Sequence

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from dstacks_jax import paper_recipes
from dstacks_jax.baselines.method import MethodData, check_goal_kind
from dstacks_jax.configs import ConfigError, OptimizerConfig
from dstacks_jax.data.normalizers import NORMALIZERS, DataNormalizers, fit_data_normalizers
from dstacks_jax.data.windows import WindowedDataset, make_windowed_dataset, sample_batch
from dstacks_jax.modules.base import Module, Window
from dstacks_jax.train import ModuleState, make_module_update, make_optimizer


@flax.struct.dataclass
class ModulesState:
    """step: int32 updates done; modules: {name: train.ModuleState} (params, EMA, Adam)."""

    step: jax.Array
    modules: dict


def with_normalizers(method: str, data: MethodData, kind: str, clip_denoised: bool
                     ) -> MethodData:
    """`data` with observation / action normalisers of `kind` refitted on data.train (the
    scales and goal dims kept); kind "" keeps the data's own. A method's recipe names the
    normaliser its paper used, whatever the pipeline fitted for other methods. clip_denoised
    (plans clipped to [-1, 1]) needs a normaliser onto [-1, 1]: a Gaussian one is a
    ConfigError."""
    n = data.normalizers
    if kind:
        if kind not in NORMALIZERS:
            raise ConfigError(f"{method}: normalizer={kind!r} is not one of "
                              f"{sorted(NORMALIZERS)} (or '' for the data's own)")
        n = fit_data_normalizers(data.train, kind, reward_scale=n.reward_scale,
                                 returns_scale=n.returns_scale, goal_obs_dims=n.goal_obs_dims)
    if clip_denoised and "gaussian" in (n.observations.kind, n.actions.kind):
        raise ConfigError(f"{method}: diffusion.clip_denoised clips plans to [-1, 1], which "
                          f"needs a normaliser onto [-1, 1] ('cdf' or 'minmax'), got "
                          f"{n.observations.kind!r} / {n.actions.kind!r}")
    return data._replace(normalizers=n)


def cpu_budget_overrides(values: dict, env_name: str, optimizers: Sequence[str]) -> dict:
    """budget=cpu of a diffusion baseline (recipes.py): on the method's recipe `values`, the
    stack's CPU U-Net, number of levels and plan horizon of `env_name` (paper_recipes.cpu_cell),
    and its short-run optimiser for each field named in `optimizers`; the rest of the recipe
    (objective, conditioning, sampler, other networks) stays the method's."""
    overrides = dict(
        horizon=paper_recipes.cpu_cell(env_name).horizon,
        unet=dataclasses.replace(values["unet"], **paper_recipes.CPU_UNET),
        diffusion=dataclasses.replace(values["diffusion"],
                                      num_steps=paper_recipes.CPU_DIFFUSION_STEPS))
    for name in optimizers:
        overrides[name] = dataclasses.replace(values[name], **paper_recipes.CPU_OPTIMIZER)
    return overrides


def maze_settings(method: str, env_name: str, table: Mapping[str, dict]) -> dict:
    """The entry of `table` (Maze2D layout name -> that maze's settings, e.g. its plan length)
    for env_name ("maze2d-umaze", "maze2d-medium-dense", ...); ConfigError when it has none."""
    for name in sorted(table, key=len, reverse=True):
        if env_name.startswith(name):
            return dict(table[name])
    raise ConfigError(f"{method}: horizon=0 takes the plan length from the Maze2D layout, but "
                      f"{env_name!r} is none of {sorted(table)}; set horizon")


def windowed_data(data: MethodData, horizon: int, *, gamma: float | None = None,
                  termination_penalty: float = 0.0) -> WindowedDataset:
    """`data.train` as windows of `horizon` steps in model units (the data's normalisers;
    returns-to-go discounted by `gamma` (default data.gamma) and divided by data.returns_scale).

    termination_penalty: added to the raw reward of every step that ends its episode in a
    terminal state (Diffuser / DD: -100, so falls are worth less than time-outs) before the
    returns-to-go are computed.
    """
    n = data.normalizers
    episodes = data.train
    if termination_penalty:
        rewards = episodes.rewards + np.float32(termination_penalty) * episodes.terminals
        episodes = dataclasses.replace(episodes, rewards=rewards.astype(np.float32))
    return make_windowed_dataset(
        episodes, horizon, normalizers=n, gamma=data.gamma if gamma is None else gamma,
        returns_scale=data.returns_scale if n.returns_scale is None else None,
        reward_scale=data.reward_scale if n.reward_scale is None else None)


def batch_window(dataset: WindowedDataset, key: jax.Array, batch_size: int) -> Window:
    """A uniformly drawn batch of windows; `goal` is the scaled return-to-go at the window
    start, [B, 1] (what a return-conditioned model is conditioned on)."""
    batch = sample_batch(dataset, key, batch_size)
    return Window(observations=batch.observations, actions=batch.actions,
                  rewards=batch.rewards, valid=batch.valid, goal=batch.returns[:, None])


def check_positive(config: object, *names: str) -> None:
    """ConfigError naming the first of `names` whose value on `config` is not a positive int."""
    for name in names:
        value = getattr(config, name)
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ConfigError(f"{type(config).__name__}.{name} must be an int >= 1, got {value!r}")


def check_choice(config: object, field: str, value: object, choices) -> None:
    """ConfigError naming `field` of `config` when value is not one of choices."""
    if value not in choices:
        raise ConfigError(f"{type(config).__name__}.{field}={value!r} is not one of "
                          f"{sorted(choices)}")


def make_modules_training(modules: Mapping[str, Module],
                          optimizers: Mapping[str, OptimizerConfig], dataset: WindowedDataset,
                          batch_size: int, steps_per_call: int
                          ) -> tuple[Callable, Callable]:
    """(init(key) -> ModulesState, train_steps(state, key) -> (state, metrics)).

    Every step draws one batch of windows and updates each module on it with its own optimiser.
    train_steps runs `steps_per_call` steps; metrics {"<module>/<metric>": scalar} are their
    means. It is one jitted lax.scan, except on the CPU backend, where XLA runs backward
    convolutions about 10x slower inside a loop (train.make_train_step): there each step is its
    own jitted call, with the same keys and results. The dataset is a jit argument, not a
    constant baked into the program.
    """
    names = tuple(modules)
    updates = {n: make_module_update(modules[n], optimizers[n]) for n in names}

    def init(key: jax.Array) -> ModulesState:
        keys = dict(zip(names, jax.random.split(key, len(names))))
        states = {}
        for n in names:
            params = modules[n].init(keys[n])
            states[n] = ModuleState(
                params=params, ema_params=jax.tree_util.tree_map(jnp.copy, params),
                opt_state=make_optimizer(optimizers[n]).init(ravel_pytree(params)[0]),
                first_nonfinite_step=jnp.full((), -1, jnp.int32))
        return ModulesState(step=jnp.zeros((), jnp.int32), modules=states)

    def one_step(state: ModulesState, dataset: WindowedDataset, key: jax.Array):
        step_key = jax.random.fold_in(key, state.step)
        batch_key, module_key = jax.random.split(step_key)
        window = batch_window(dataset, batch_key, batch_size)
        new, metrics = {}, {}
        for n, k in zip(names, jax.random.split(module_key, len(names))):
            new[n], m = updates[n](state.modules[n], window, k, state.step)
            metrics.update({f"{n}/{name}": value for name, value in m.items()})
        return ModulesState(step=state.step + 1, modules=new), metrics

    def scanned(state, dataset, key):
        state, metrics = jax.lax.scan(lambda s, _: one_step(s, dataset, key), state, None,
                                      length=steps_per_call)
        return state, jax.tree_util.tree_map(jnp.mean, metrics)

    if jax.default_backend() != "cpu":
        jitted = jax.jit(scanned)
        return jax.jit(init), lambda state, key: jitted(state, dataset, key)

    single = jax.jit(one_step)

    def looped(state, key):
        history = []
        for _ in range(steps_per_call):
            state, metrics = single(state, dataset, key)
            history.append(metrics)
        return state, jax.tree_util.tree_map(lambda *m: jnp.mean(jnp.stack(m)), *history)

    return jax.jit(init), looped


def inpainted_goal_dims(method: str, data: MethodData, zero_rest: bool
                        ) -> tuple[tuple[int, ...] | None, tuple[int, ...]]:
    """(dims fixed at the plan's last position, the part of them pinned to 0 env units).

    "return" goals: (None, ()), nothing at the end is fixed. "position" goals: the goal dims
    (normalizers.goal_obs_dims) plus, when zero_rest, every other observation dim (Maze2D: the
    velocities, so the plan arrives at rest, as Diffuser's target [x, y, 0, 0]).
    """
    check_goal_kind(data.goal_kind)
    if data.goal_kind == "return":
        return None, ()
    dims = data.normalizers.goal_obs_dims
    if not dims:
        raise ConfigError(f"{method}: goal_kind 'position' needs normalizers.goal_obs_dims (the "
                          f"observation dims of the target)")
    rest = tuple(d for d in range(data.train.obs_dim) if zero_rest and d not in set(dims))
    return tuple(dims) + rest, rest


def plan_fixed_mask(horizon: int, obs_dim: int, goal_dims: Sequence[int] | None) -> np.ndarray:
    """[H, obs_dim] bool (static): every dim at position 0 (the current observation), and with
    goal_dims (goal dims + pinned dims) those dims at position H - 1."""
    fixed = np.zeros((horizon, obs_dim), bool)
    fixed[0] = True
    if goal_dims is not None:
        fixed[horizon - 1, np.asarray(goal_dims, np.int64)] = True
    return fixed


def goal_observation(normalizers: DataNormalizers, goal: jax.Array,
                     rest_dims: Sequence[int]) -> jax.Array:
    """The observation a plan must end in, normalised: [obs_dim] with the env goal (env units,
    [goal_dim], first goal_dim entries used) at the goal dims and 0 (env units) at rest_dims;
    other entries are 0 (not inpainted)."""
    dims = np.asarray(normalizers.goal_obs_dims, np.int64)
    obs_dim = int(jax.tree_util.tree_leaves(normalizers.observations)[0].shape[-1])
    raw = jnp.zeros((obs_dim,), jnp.float32).at[dims].set(
        jnp.asarray(goal, jnp.float32)[:dims.size])
    normalised = normalizers.observations.normalize(raw)
    keep = np.isin(np.arange(obs_dim), np.concatenate([dims, np.asarray(rest_dims, np.int64)]))
    return jnp.where(keep, normalised, 0.0)


def env_action(normalizers: DataNormalizers, action: jax.Array) -> jax.Array:
    """A model-units action [act_dim] -> env units; clipped to [-1, 1] first for normalisers
    onto [-1, 1] (cdf, minmax: the data's range), not for a Gaussian one."""
    if normalizers.actions.kind != "gaussian":
        action = jnp.clip(action, -1.0, 1.0)
    return normalizers.actions.unnormalize(action)
