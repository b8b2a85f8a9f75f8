"""Training: one jitted step updates the three parameter trees, each with its own optimizer and EMA.

The step samples its own batch from the device-resident `WindowedDataset` (no Python data loader),
computes every module's teacher-forced loss, and applies per-module optax updates. Several steps
can be fused into one call (`steps_per_call`, a `lax.scan`) so the host syncs rarely.

Devices. With `parallelism="data"` the batch is sharded over all devices along its leading axis
and the parameters are replicated: one program, gradients averaged by XLA. With
`parallelism="modules"` each module's state lives on its own device (round robin) and the three
per-module steps are dispatched back to back, running concurrently. Both give the same numbers as
the single-device fused step (tests check this).

A non-finite loss or gradient leaves that module's state untouched and records the first step at
which it happened; `fit` stops with a message naming the module and the step.

Several training seeds in one program (`init_seed_states`, `make_train_step(..., over_seeds=True)`):
every leaf of the TrainState gains a leading seed axis [S, ...] and the fused step is vmapped
over it, the dataset shared. Seed s keeps its own init key, batch-sampling key and module keys,
so its numbers are those of a run of that seed alone, within float tolerance (tests check this);
the S small programs become one larger one, which keeps a CPU's cores busier than one seed's step.
This runs on one device with parallelism="data".

Adam runs on one flat vector per module (the gradient leaves concatenated; the moments stored
flat): its update, the finiteness check and the global norm are then a few large kernels instead
of several per parameter leaf (a U-Net has ~150 leaves; on an H100 the per-leaf form cost about
1,400 small kernels per fused step). Parameters and EMA copies stay trees.
"""

from __future__ import annotations

from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct
from jax.flatten_util import ravel_pytree
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from dstacks_jax.configs import ConfigError, OptimizerConfig, TrainConfig, validate_train
from dstacks_jax.data.windows import Batch, WindowedDataset, sample_batch
from dstacks_jax.modules import Module, Window
from dstacks_jax.stack import DecisionStack


class TrainingError(RuntimeError):
    """Training cannot continue (a module diverged, devices do not fit the batch...)."""


class NonFiniteError(TrainingError):
    """A module's loss, gradient or parameters became NaN or infinite."""


@struct.dataclass
class ModuleState:
    params: Any
    ema_params: Any
    opt_state: Any  # the optimizer's state over the flat parameter vector (`ravel_pytree` order)
    first_nonfinite_step: jax.Array  # int32, -1 while every update so far was finite


@struct.dataclass
class TrainState:
    step: jax.Array  # int32, number of updates done
    rng: jax.Array  # root key of the data and module randomness
    modules: dict  # role -> ModuleState


def learning_rate_schedule(cfg: OptimizerConfig) -> float | optax.Schedule:
    """The constant rate, or warmup (linear from 0) then an optional cosine decay."""
    if cfg.warmup_steps == 0 and cfg.cosine_decay_steps == 0:
        return cfg.learning_rate
    if cfg.cosine_decay_steps == 0:
        return optax.linear_schedule(0.0, cfg.learning_rate, cfg.warmup_steps)
    return optax.warmup_cosine_decay_schedule(
        0.0, cfg.learning_rate, cfg.warmup_steps, cfg.warmup_steps + cfg.cosine_decay_steps,
        end_value=cfg.learning_rate * cfg.final_lr_fraction)


def make_optimizer(cfg: OptimizerConfig) -> optax.GradientTransformation:
    """Adam (after optional global-norm clipping); the train step applies it to the flat vector
    of a module's parameters."""
    adam = optax.adam(learning_rate_schedule(cfg), eps=cfg.adam_eps)
    return optax.chain(optax.clip_by_global_norm(cfg.grad_clip), adam) if cfg.grad_clip > 0 else adam


def init_train_state(stack: DecisionStack, cfg: TrainConfig, key: jax.Array) -> TrainState:
    """Fresh parameters, EMA copies and optimizer states of every module, on the default device.

    Jitted (eager flax initialisation dispatches op by op and is slow). When the default device
    is an accelerator it is compiled for and run on the host CPU, then copied over: the
    paper-size init is thousands of small random-number fusions, which the CPU backend compiles
    several times faster than the GPU backend (docs/performance.md). Either way the values are
    the same threefry streams.
    """
    init = jax.jit(lambda k: _init_train_state(stack, cfg, k))
    host = _host_cpu()
    # Under a trace (eval_shape of the state, as checkpoint restoring does) nothing runs anyway.
    if host is None or _default_device().platform == "cpu" or isinstance(key, jax.core.Tracer):
        return init(key)
    return init_on_host(init, key, host)


def init_seed_states(stack: DecisionStack, cfg: TrainConfig, keys: jax.Array) -> TrainState:
    """The states of S seeds stacked along a leading axis: keys [S] (one init key per seed, as
    `init_train_state` takes) -> TrainState with leaves [S, ...]; slice s equals
    init_train_state(stack, cfg, keys[s])."""
    if keys.ndim != 1 + (0 if jnp.issubdtype(keys.dtype, jax.dtypes.prng_key) else 1):
        raise ValueError(f"keys must be a [S] batch of keys, got shape {keys.shape}")
    init = jax.jit(jax.vmap(lambda k: _init_train_state(stack, cfg, k)))
    host = _host_cpu()
    if host is None or _default_device().platform == "cpu":
        return init(keys)
    return init_on_host(init, keys, host)


def seed_state(states: TrainState, index: int) -> TrainState:
    """Seed `index`'s TrainState out of a seed-stacked one (leaves [S, ...] -> [...]); any
    seed-stacked pytree works (a baseline's train state too)."""
    return jax.tree_util.tree_map(lambda x: x[index], states)


def stack_seed_states(states: list[TrainState]) -> TrainState:
    """Per-seed TrainStates (same structure) -> one with a leading seed axis; any pytrees of
    one structure work (a baseline's train states too)."""
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *states)


def init_on_host(init: Callable[[jax.Array], Any], key: jax.Array, host: jax.Device) -> Any:
    """init(key) run on `host`, its leaves then moved to the default device, uncommitted (as
    they are when init runs there: a later jit may place them anywhere)."""
    state = init(jax.device_put(key, host))
    return jax.tree_util.tree_map(_to_default_device, state)


def _to_default_device(x: jax.Array) -> jax.Array:
    if jnp.issubdtype(x.dtype, jax.dtypes.prng_key):  # typed keys travel as their key data
        return jax.random.wrap_key_data(_to_default_device(jax.random.key_data(x)),
                                        impl=jax.random.key_impl(x))
    return jnp.asarray(np.asarray(x))


def _host_cpu() -> jax.Device | None:
    """The host's CPU device, or None when JAX runs without its CPU backend (JAX_PLATFORMS)."""
    try:
        return jax.devices("cpu")[0]
    except RuntimeError:
        return None


def _default_device() -> jax.Device:
    """Where uncommitted arrays go: jax.default_device's setting, else the first device."""
    default = jax.config.jax_default_device
    if isinstance(default, str):
        return jax.devices(default)[0]
    return default if default is not None else jax.devices()[0]


def _init_train_state(stack: DecisionStack, cfg: TrainConfig, key: jax.Array) -> TrainState:
    param_key, rng = jax.random.split(key)
    params = stack.init_params(param_key)
    modules = {}
    for role, p in params.items():
        optimizer = make_optimizer(getattr(cfg, role))
        # A copy, not an alias: the train step donates its input buffers.
        ema = jax.tree_util.tree_map(jnp.copy, p)
        modules[role] = ModuleState(params=p, ema_params=ema,
                                    opt_state=optimizer.init(ravel_pytree(p)[0]),
                                    first_nonfinite_step=jnp.full((), -1, jnp.int32))
    return TrainState(step=jnp.zeros((), jnp.int32), rng=rng, modules=modules)


def window_from_batch(batch: Batch, goal_kind: str) -> Window:
    """The model-side view of a data batch; `goal_kind` picks what G is."""
    goal = {"return": lambda: batch.returns[:, None],
            "dataset": lambda: batch.goals,
            "hindsight": lambda: batch.hindsight_goals}[goal_kind]()
    return Window(observations=batch.observations, actions=batch.actions, rewards=batch.rewards,
                  valid=batch.valid, goal=goal)


def step_keys(rng: jax.Array, step: jax.Array, roles) -> tuple[jax.Array, dict]:
    """(batch key, {role: loss key}) of one step: fused and separate steps draw the same numbers."""
    step_key = jax.random.fold_in(rng, step)
    batch_key, module_key = jax.random.split(step_key)
    keys = jax.random.split(module_key, len(roles))
    return batch_key, dict(zip(roles, keys))


def make_module_update(module: Module, cfg: OptimizerConfig) -> Callable:
    """update(module_state, window, key, step) -> (module_state, metrics) for one module."""
    optimizer = make_optimizer(cfg)

    def update(state: ModuleState, window: Window, key: jax.Array, step: jax.Array):
        (loss, metrics), grads = jax.value_and_grad(module.loss, has_aux=True)(
            state.params, window, key)
        flat_grads, unravel = ravel_pytree(grads)
        # Materialised once, then read by both the finiteness check and Adam. Without the
        # barrier XLA fuses the concatenation of the gradient leaves into the check's reduction
        # too, concatenating the U-Net's gradients twice and reducing them from dozens of
        # separate buffers (docs/performance.md).
        flat_grads = jax.lax.optimization_barrier(flat_grads)
        finite = jnp.isfinite(loss) & jnp.isfinite(jnp.vdot(flat_grads, flat_grads))
        flat_updates, opt_state = optimizer.update(flat_grads, state.opt_state)
        params = optax.apply_updates(state.params, unravel(flat_updates))
        updated = state.replace(params=params, opt_state=opt_state,
                                ema_params=_ema(state.ema_params, params, step + 1, cfg))
        # A non-finite update is dropped (and the first step it happened at kept for the
        # report) by a select, not lax.cond: XLA's GPU conditional reads its predicate back to
        # the host, a synchronisation in every step of every module.
        kept = jax.tree_util.tree_map(lambda new, old: jnp.where(finite, new, old), updated, state)
        first_bad = jnp.where(finite | (state.first_nonfinite_step >= 0),
                              state.first_nonfinite_step, step)
        return kept.replace(first_nonfinite_step=first_bad), {"loss": loss, **metrics}

    return update


def _ema(ema, params, step, cfg: OptimizerConfig):
    """EMA every `ema_every` steps after `ema_start`; before that the EMA tracks the params."""
    before_start = step < cfg.ema_start
    update_now = step % cfg.ema_every == 0
    decay = jnp.where(before_start, 0.0, jnp.where(update_now, cfg.ema_decay, 1.0))
    return jax.tree_util.tree_map(lambda e, p: decay * e + (1.0 - decay) * p, ema, params)


def make_fused_step(stack: DecisionStack, cfg: TrainConfig, mesh: Mesh | None = None) -> Callable:
    """The pure, unjitted `one_step(state, dataset) -> (state, metrics)`: batch + all modules."""
    validate_train(cfg)
    roles = tuple(stack.modules)
    updates = {r: make_module_update(stack.modules[r], getattr(cfg, r)) for r in roles}
    goal_kind = stack.config.goal_kind
    length = stack.config.window_length
    if mesh is not None and cfg.batch_size % mesh.size:
        raise TrainingError(
            f"train.batch_size={cfg.batch_size} must be divisible by the {mesh.size} devices")

    def one_step(state: TrainState, dataset: WindowedDataset):
        batch_key, keys = step_keys(state.rng, state.step, roles)
        batch = sample_batch(dataset, batch_key, cfg.batch_size)
        window = window_from_batch(batch, goal_kind).truncate(length)
        if mesh is not None and mesh.size > 1:
            window = jax.lax.with_sharding_constraint(
                window, NamedSharding(mesh, PartitionSpec("data")))
        modules, metrics = {}, {}
        for role in roles:
            modules[role], metrics[role] = updates[role](state.modules[role], window, keys[role],
                                                        state.step)
        return state.replace(step=state.step + 1, modules=modules), metrics

    return one_step


def make_train_step(stack: DecisionStack, cfg: TrainConfig, mesh: Mesh | None = None, *,
                    over_seeds: bool = False) -> Callable:
    """`train_step(state, dataset) -> (state, metrics)` running `steps_per_call` fused steps.

    One jitted program per call (a `lax.scan` over `steps_per_call` steps off the CPU); metrics
    are the last step's. With a mesh of several devices the batch is sharded along axis 'data'
    (data parallelism). over_seeds: `state` is seed-stacked (`init_seed_states`; leaves
    [S, ...]) and the step is vmapped over the seeds, metrics [S]; one device only.
    """
    if over_seeds and (cfg.parallelism != "data" or (mesh is not None and mesh.size > 1)):
        raise ConfigError(
            f"training several seeds in one program runs on one device with "
            f"train.parallelism='data' (got parallelism={cfg.parallelism!r}"
            f"{f', {mesh.size} devices' if mesh is not None else ''}); train the seeds in "
            f"separate runs, or make one device visible")
    one_step = make_fused_step(stack, cfg, mesh)
    if over_seeds:
        one_step = jax.vmap(one_step, in_axes=(0, None))

    def scanned_steps(state: TrainState, dataset: WindowedDataset):
        state, metrics = jax.lax.scan(lambda s, _: one_step(s, dataset), state, None,
                                      length=cfg.steps_per_call)
        return state, jax.tree_util.tree_map(lambda m: m[-1], metrics)

    if cfg.steps_per_call == 1:
        return jax.jit(one_step, donate_argnums=(0,))
    if jax.default_backend() != "cpu":
        return jax.jit(scanned_steps, donate_argnums=(0,))
    # XLA:CPU runs backward convolutions ~10x slower inside a while loop than at top level
    # (measured: 5 U-Net SGD steps 0.52 s as a Python loop, 5.8 s as a fori_loop), so on the CPU
    # the fused steps are dispatched one call each.
    single = jax.jit(one_step, donate_argnums=(0,))

    def looped_steps(state: TrainState, dataset: WindowedDataset):
        for _ in range(cfg.steps_per_call):
            state, metrics = single(state, dataset)
        return state, metrics

    return looped_steps


def make_separate_steps(stack: DecisionStack, cfg: TrainConfig) -> dict:
    """{role: jitted step(module_state, rng, step, dataset) -> (module_state, metrics)}.

    Each draws the same batch and key as the fused step, so training the modules one after
    another (or each on its own device, or in different runs) reproduces the fused step.
    """
    roles = tuple(stack.modules)
    goal_kind, length = stack.config.goal_kind, stack.config.window_length
    steps = {}
    for role in roles:
        update = make_module_update(stack.modules[role], getattr(cfg, role))

        def step(module_state, rng, step_index, dataset, role=role, update=update):
            batch_key, keys = step_keys(rng, step_index, roles)
            batch = sample_batch(dataset, batch_key, cfg.batch_size)
            window = window_from_batch(batch, goal_kind).truncate(length)
            return update(module_state, window, keys[role], step_index)

        steps[role] = jax.jit(step)
    return steps


def make_module_parallel_step(stack: DecisionStack, cfg: TrainConfig,
                              devices: list | None = None) -> tuple[Callable, Callable]:
    """(place(state, dataset), step(state, datasets)) with each module on its own device.

    `place` puts module i's state and a copy of the dataset on device i % len(devices); `step`
    dispatches the per-module steps without waiting, so they run concurrently.
    """
    devices = list(devices or jax.devices())
    roles = tuple(stack.modules)
    separate = make_separate_steps(stack, cfg)
    assignment = {role: devices[i % len(devices)] for i, role in enumerate(roles)}

    def place(state: TrainState, dataset: WindowedDataset):
        modules = {r: jax.device_put(state.modules[r], assignment[r]) for r in roles}
        datasets = {r: jax.device_put(dataset, assignment[r]) for r in roles}
        return state.replace(modules=modules), datasets

    def step(state: TrainState, datasets: dict):
        modules, metrics = {}, {}
        for _ in range(cfg.steps_per_call):
            for role in roles:
                device = assignment[role]
                rng, index = jax.device_put((state.rng, state.step), device)
                modules[role], metrics[role] = separate[role](state.modules[role], rng, index,
                                                              datasets[role])
            state = state.replace(step=state.step + 1, modules=dict(modules))
        return state, metrics

    return place, step


def data_mesh(devices: list | None = None) -> Mesh:
    """A 1-D mesh named 'data' over the given (default: all) devices."""
    return Mesh(np.asarray(devices or jax.devices()), ("data",))


def check_finite_seeds(states: TrainState, seeds) -> None:
    """check_finite of a seed-stacked state's update records; the error names the seed
    (`seeds[s]`)."""
    for role, module_state in states.modules.items():
        bad = np.asarray(module_state.first_nonfinite_step)
        for index in np.flatnonzero(bad >= 0)[:1]:
            raise NonFiniteError(
                f"seed {seeds[index]}: module '{role}' produced a non-finite loss or gradient at "
                f"step {int(bad[index])}; its update was skipped and training stopped before "
                f"saving. Check the dataset for NaN/inf values or lower the learning rate.")


def check_finite(state: TrainState, metrics: dict | None = None) -> None:
    """Raises NonFiniteError naming the module, the step of its first non-finite update and
    its latest loss (from `metrics`, {role: {"loss": ...}}), or a module whose parameters or
    EMA copies hold a non-finite value (an update that overflowed)."""
    for role, module_state in state.modules.items():
        bad = int(module_state.first_nonfinite_step)
        loss = None if metrics is None or role not in metrics else float(metrics[role]["loss"])
        latest = "" if loss is None else f" (latest loss, after {int(state.step)} steps: {loss})"
        if bad >= 0:
            raise NonFiniteError(
                f"module '{role}' produced a non-finite loss or gradient at step {bad}{latest}; "
                f"its update was skipped and training stopped before saving. Check the dataset "
                f"for NaN/inf values or lower the learning rate.")
        for name, tree in (("parameters", module_state.params),
                           ("EMA parameters", module_state.ema_params)):
            # One host sync per tree: the per-leaf reductions are dispatched, then combined.
            finite = jax.tree_util.tree_reduce(
                jnp.logical_and, jax.tree_util.tree_map(lambda x: jnp.isfinite(x).all(), tree),
                jnp.bool_(True))
            if not bool(finite):
                raise NonFiniteError(
                    f"module '{role}' has non-finite {name} after {int(state.step)} steps{latest}; "
                    f"training stopped before saving. Lower the learning rate.")
