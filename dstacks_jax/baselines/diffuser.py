"""Diffuser (Janner et al. 2022): diffusion over joint state-action trajectories.

A temporal U-Net denoises a window of [o_t, a_t] rows (x0 prediction, cosine schedule, the first
action's loss weighted up) with the current observation inpainted at position 0.

Goals, by `MethodData.goal_kind`:
  "return"   (locomotion) value-guided sampling: a value function V(x_k, k) over the noisy
             trajectory and the level, trained on the same (noised) windows to predict the
             scaled discounted return-to-go of the window start, steers every denoising step
             (x <- x + scale * Var_k * grad V, a few times per level, none at the last levels);
             of `num_samples` plans the one of highest value is taken, and the agent acts with
             its first action, replanning every step.
  "position" (Maze2D) no value: the target (x, y), at rest when `goal_zero_rest`, is inpainted
             at the last position as well. Control "waypoint" (Diffuser's Maze2D): plan once
             (again every `replan_every` steps when > 0) and track the planned observations with
             a = (p_{t+1} - p_t) + (v_{t+1} - v_t); "action": replan every step and act with the
             first planned action.

Built from the stack's parts (`modules.sequence_diffusion`, the value-guided DDPM sampler of
`generative.diffusion`, `nets.mlp.MLP`, the stack's optimiser / EMA update and windowed data);
`diffusion_common` holds what it shares with the Decision Diffuser. Every hyper-parameter is a
field of `DiffuserConfig`, its default the paper's (or its release's) value with the source
beside it; `MAZE2D`, `SMOKE`, `cpu_budget` (registered as the runner's recipes of "diffuser")
and `LOCOMOTION` are the named overrides.
"""

from __future__ import annotations

import dataclasses
from typing import Callable, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from dstacks_jax.baselines.diffusion_common import (ModulesState, check_choice, check_positive,
                                                    cpu_budget_overrides, env_action,
                                                    goal_observation,
                                                    inpainted_goal_dims, maze_settings,
                                                    make_modules_training, plan_fixed_mask,
                                                    windowed_data, with_normalizers)
from dstacks_jax.baselines.method import MethodData, MethodSpec, OfflineMethod, register
from dstacks_jax.baselines.recipes import register_recipe
from dstacks_jax.configs import (ConfigError, DiffusionConfig, MLPConfig, ModuleConfig,
                                 OptimizerConfig, UnetConfig)
from dstacks_jax.envs.evaluate import Policy
from dstacks_jax.generative import diffusion as gd
from dstacks_jax.modules.base import Module, Window, weighted_mse
from dstacks_jax.modules.sequence_diffusion import SequenceDiffusion, make_sequence_diffusion
from dstacks_jax.nets.embeddings import mish, sinusoidal_embedding
from dstacks_jax.nets.mlp import ACTIVATIONS, MLP

CONTROLS = ("action", "waypoint")

# Diffuser's Adam at 2e-4 and EMA (decay 0.995, every 10 steps, from step 2,000: its trainer).
_DIFFUSER_OPTIMIZER = OptimizerConfig(learning_rate=2e-4, ema_decay=0.995, ema_every=10,
                                      ema_start=2000)


@dataclasses.dataclass(frozen=True)
class DiffuserConfig:
    """Diffuser hyper-parameters; defaults = its release's hopper / walker2d locomotion setting
    (config/locomotion.py), the paper's App. C where it gives them.

    horizon: 32 (locomotion); 0 = the Maze2D layout's, with its number of levels
      (`MAZE2D_SIZES`: 128 / 256 / 384 steps and 64 / 256 / 256 levels for umaze / medium /
      large, release config/maze2d.py).
    unet: dim 32, dim_mults (1, 2, 4, 8), kernel 5 (release TemporalUnet; Maze2D (1, 4, 8)).
    diffusion: 20 levels (Maze2D 64 / 256 / 256), cosine schedule, x0 prediction
      (`predict_epsilon` False), x0 not clipped for locomotion (clipped for Maze2D), no
      condition, temperature 1.
    action_weight: loss weight of the first action (release `action_weight` 10; Maze2D 1).
    value: the value function's MLP over [flattened x_k, embedding of k] (the release uses a
      U-Net encoder then an MLP; an MLP over the whole window is what this reimplementation
      uses); value_time_dim: width of the level embedding.
    value_optimizer: Adam 2e-4 (release `values` config), EMA as the diffusion's.
    value_discount: the value target is the return-to-go of the window start discounted by
      0.997 (the release plans with values trained at `discount` 0.997), divided by the data's
      returns_scale; termination_penalty: -100 added to a terminal step's reward first
      (release `termination_penalty`). The release's value model reads trajectories under a
      min-max normaliser while its diffusion uses a Gaussian one; here both share the data's
      normalisers, so the value's gradient lives in the space being denoised.
    guide_scale: 0.1 (release `scale` for hopper / walker2d; the paper's range is 1e-4 .. 0.1).
    num_guide_steps: 2 gradient steps per level (release `n_guide_steps`).
    stop_grad_below: no guidance at levels k < 2 (release `t_stopgrad`).
    scale_grad_by_variance: the gradient times the posterior variance of the level (release
      `scale_grad_by_std`).
    num_samples: 64 plans per decision, the highest-valued one taken (release plan batch_size).
    control: "action" | "waypoint" (module docstring); replan_every: "waypoint" only; 0 = plan
      once per episode (Diffuser's Maze2D).
    goal_zero_rest: "position" goals: the non-goal observation dims (Maze2D velocities) are
      inpainted to 0 at the last position (Diffuser's target [x, y, 0, 0]).
    batch_size: 64 = the release's 32 x gradient_accumulate_every 2 (the same gradient).
    normalizer: "gaussian" for locomotion (release GaussianNormalizer; Maze2D "minmax", its
      LimitsNormalizer), refitted on the training split; "" = the data's own.
    The release trains the diffusion 1e6 steps (Maze2D 2e6) and the value 2e5 steps.
    """

    horizon: int = 32
    unet: UnetConfig = UnetConfig(dim=32, dim_mults=(1, 2, 4, 8), kernel_size=5)
    diffusion: DiffusionConfig = DiffusionConfig(
        num_steps=20, schedule="cosine", predict_epsilon=False, clip_denoised=False,
        cond_dropout=0.0, use_guidance=False, temperature=1.0)
    action_weight: float = 10.0
    value: MLPConfig = MLPConfig(hidden_sizes=(256, 256), activation="mish")
    value_time_dim: int = 32
    value_discount: float = 0.997
    termination_penalty: float = -100.0
    diffusion_optimizer: OptimizerConfig = _DIFFUSER_OPTIMIZER
    value_optimizer: OptimizerConfig = _DIFFUSER_OPTIMIZER
    guide_scale: float = 0.1
    num_guide_steps: int = 2
    stop_grad_below: int = 2
    scale_grad_by_variance: bool = True
    num_samples: int = 64
    control: str = "action"
    replan_every: int = 0
    goal_zero_rest: bool = True
    batch_size: int = 64
    steps_per_call: int = 100
    normalizer: str = "gaussian"
    compute_dtype: str = "float32"


# Maze2D layouts where horizon = 0 (release config/maze2d.py): plan length and levels.
MAZE2D_SIZES = {"maze2d-umaze": dict(horizon=128, num_steps=64),
                "maze2d-medium": dict(horizon=256, num_steps=256),
                "maze2d-large": dict(horizon=384, num_steps=256)}

# Overrides of the defaults, by the runner's recipe names (`recipes.register_recipe`).
# Maze2D (release config/maze2d.py): U-Net dim_mults (1, 4, 8), x0 clipped, action weight 1,
# the min-max normaliser, one plan followed by the waypoint controller (scripts/plan_maze2d.py).
MAZE2D = dict(horizon=0, unet=UnetConfig(dim=32, dim_mults=(1, 4, 8), kernel_size=5),
              diffusion=dataclasses.replace(DiffuserConfig.diffusion, clip_denoised=True),
              action_weight=1.0, normalizer="minmax", control="waypoint", replan_every=0,
              num_samples=1)
# Locomotion datasets with their own release overrides (the runner's recipes have one
# locomotion setting; these are for an experiment that sets them).
LOCOMOTION = {
    # hopper-medium-expert: guide scale 1e-4, no guidance below level 4.
    "hopper-medium-expert": dict(guide_scale=1e-4, stop_grad_below=4),
    # halfcheetah: horizon 4, dim_mults (1, 4, 8), guide scale 1e-3, no guidance below level 4
    # (the release's U-Net there also has attention, which this U-Net has not).
    "halfcheetah": dict(horizon=4, unet=UnetConfig(dim=32, dim_mults=(1, 4, 8)),
                        guide_scale=1e-3, stop_grad_below=4),
}
# budget=smoke, a pipeline check of a few CPU minutes: 16-step plans, 10 levels, 8 plans per
# decision.
SMOKE = dict(horizon=16, unet=UnetConfig(dim=16, dim_mults=(1, 2, 4), kernel_size=5),
           diffusion=dataclasses.replace(DiffuserConfig.diffusion, num_steps=10),
           value=MLPConfig(hidden_sizes=(128, 128), activation="mish"), num_samples=8,
           stop_grad_below=1,
           diffusion_optimizer=dataclasses.replace(_DIFFUSER_OPTIMIZER, ema_start=100),
           value_optimizer=dataclasses.replace(_DIFFUSER_OPTIMIZER, ema_start=100),
           batch_size=32, steps_per_call=10)
TRAIN_STEPS = 1_000_000  # release n_train_steps of the diffusion (Maze2D 2e6; the value 2e5)
SMOKE_TRAIN_STEPS = 200


def cpu_budget(values: dict, env_name: str, steps: int) -> dict:
    """The table budgets (recipes.py): the stack's CPU U-Net, K = 20 (also on Maze2D, where the
    release has 64 / 256), plan horizon and short-run optimiser for the diffusion and the value;
    x0 prediction, inpainting, value guidance (scale, steps, 64 plans per decision) and, on
    Maze2D, the plan followed by the waypoint controller stay Diffuser's."""
    del steps  # the short-run optimiser holds at every table budget
    return cpu_budget_overrides(values, env_name, ("diffusion_optimizer", "value_optimizer"))


def validate_diffuser_config(cfg: DiffuserConfig) -> DiffuserConfig:
    """Raises ConfigError naming the offending field."""
    check_positive(cfg, "batch_size", "steps_per_call", "num_samples", "value_time_dim")
    name = "DiffuserConfig"
    if isinstance(cfg.horizon, bool) or not isinstance(cfg.horizon, int) or cfg.horizon == 1 \
            or cfg.horizon < 0:
        raise ConfigError(f"{name}.horizon must be an int >= 2 or 0 (by Maze2D layout), got "
                          f"{cfg.horizon!r}")
    if cfg.value_time_dim % 2:
        raise ConfigError(f"{name}.value_time_dim must be even, got {cfg.value_time_dim}")
    check_choice(cfg, "control", cfg.control, CONTROLS)
    for field in ("num_guide_steps", "stop_grad_below", "replan_every"):
        value = getattr(cfg, field)
        if isinstance(value, bool) or not isinstance(value, int) or value < 0:
            raise ConfigError(f"{name}.{field} must be an int >= 0, got {value!r}")
    if not cfg.guide_scale >= 0.0:
        raise ConfigError(f"{name}.guide_scale must be >= 0, got {cfg.guide_scale}")
    if not 0.0 <= cfg.value_discount <= 1.0:
        raise ConfigError(f"{name}.value_discount must be in [0, 1], got {cfg.value_discount}")
    if not cfg.action_weight > 0.0:
        raise ConfigError(f"{name}.action_weight must be > 0, got {cfg.action_weight}")
    if cfg.diffusion.use_guidance or cfg.diffusion.warm_start_steps:
        raise ConfigError(f"{name}.diffusion: use_guidance must be False and warm_start_steps "
                          f"0 (Diffuser is unconditional and samples from noise)")
    if cfg.diffusion.sampler != "ddpm":
        raise ConfigError(f"{name}.diffusion.sampler must be 'ddpm' (value guidance steps every "
                          f"ancestral level), got {cfg.diffusion.sampler!r}")
    check_choice(cfg, "value.activation", cfg.value.activation, ACTIVATIONS)
    check_choice(cfg, "compute_dtype", cfg.compute_dtype, ("float32", "bfloat16"))
    return cfg


class ValueNet(nn.Module):
    """V(x_k, k): the return of the trajectory behind a noisy window.

    x: [B, H, C], k: [B] int levels -> [B] float32. The level is embedded sinusoidally, then
    Dense(4 time_dim) -> Mish -> Dense(time_dim), and concatenated with the flattened window.
    """

    hidden_sizes: tuple[int, ...]
    activation: str = "mish"
    time_dim: int = 32

    @nn.compact
    def __call__(self, x: jax.Array, k: jax.Array) -> jax.Array:
        if x.ndim != 3 or k.shape != (x.shape[0],):
            raise ValueError(f"ValueNet: x must be [B, H, C] and k [B], got {x.shape} and "
                             f"{k.shape}")
        t = sinusoidal_embedding(k, self.time_dim)
        t = nn.Dense(self.time_dim)(mish(nn.Dense(4 * self.time_dim)(t)))
        h = jnp.concatenate([jnp.reshape(x, (x.shape[0], -1)), t], axis=-1)
        out = MLP(hidden_sizes=tuple(self.hidden_sizes), out_dim=1,
                  activation=self.activation)(h)
        return out[:, 0]


class DiffuserParts(NamedTuple):
    """The pieces of a built Diffuser (make_method returns init, train_steps, policy).

    modules: {"diffusion"} (+ {"value"} for "return" goals), trained side by side.
    model: the trajectory diffusion over [o, a] rows; value_net: the ValueNet (or None).
    plan(state, observation [obs_dim] env units, goal [goal_size] env units, key,
      guide_scale=None) -> (plans [num_samples, H, obs_dim + act_dim] model units, values
      [num_samples]; zeros without a value function), the highest-valued plan first (EMA
      parameters); guide_scale (traced; None = the config's) for sweeps.
    """

    init: Callable
    train_steps: Callable
    policy: Callable
    modules: dict
    model: SequenceDiffusion
    value_net: ValueNet | None
    plan: Callable


def _value_module(cfg: DiffuserConfig, net: ValueNet, model: SequenceDiffusion,
                  fixed: jax.Array, obs_dim: int, act_dim: int) -> Module:
    """Regression of the scaled return-to-go (window.goal[:, 0]) from the window noised to a
    uniform level k, its fixed entries kept clean (as the sampler sees them)."""
    horizon, channels = cfg.horizon, obs_dim + act_dim

    def init(key):
        return net.init(key, jnp.zeros((1, horizon, channels)), jnp.zeros((1,), jnp.int32))

    def loss(params, window: Window, key):
        x0 = jnp.concatenate([window.observations, window.actions], axis=-1)
        k_key, noise_key = jax.random.split(key)
        k = jax.random.randint(k_key, (x0.shape[0],), 0, model.schedule.num_steps)
        x_k = gd.q_sample(model.schedule, x0, k, jax.random.normal(noise_key, x0.shape))
        x_k = gd.apply_inpaint(x_k, gd.Inpaint(mask=jnp.broadcast_to(fixed[None], x0.shape),
                                               values=x0))
        pred = net.apply(params, x_k, k)
        value = weighted_mse(pred, window.goal[:, 0], jnp.ones_like(pred))
        return value, {"mse": value}

    return Module("value", "mlp", init, loss, None, horizon)


def build_diffuser(cfg: DiffuserConfig, data: MethodData) -> DiffuserParts:
    """Diffuser on `data` (see the module docstring)."""
    validate_diffuser_config(cfg)
    if cfg.horizon == 0:
        size = maze_settings("diffuser", data.env_name, MAZE2D_SIZES)
        cfg = dataclasses.replace(cfg, horizon=size["horizon"], diffusion=dataclasses.replace(
            cfg.diffusion, num_steps=size["num_steps"]))
    data = with_normalizers("diffuser", data, cfg.normalizer, cfg.diffusion.clip_denoised)
    obs_dim, act_dim, horizon = data.train.obs_dim, data.train.act_dim, cfg.horizon
    channels = obs_dim + act_dim
    normalizers = data.normalizers
    goal_dims, rest_dims = inpainted_goal_dims("diffuser", data, cfg.goal_zero_rest)
    guided = goal_dims is None
    if cfg.control == "waypoint":
        _check_waypoint_layout(guided, obs_dim, act_dim, normalizers.goal_obs_dims)
    divisor = 2 ** (len(cfg.unet.dim_mults) - 1)
    if horizon % divisor:
        raise ConfigError(f"DiffuserConfig.horizon={horizon} must be divisible by "
                          f"2**(len(unet.dim_mults) - 1) = {divisor}")
    module_cfg = ModuleConfig(kind="diffusion", unet=cfg.unet, diffusion=cfg.diffusion,
                              compute_dtype=cfg.compute_dtype)
    model = make_sequence_diffusion(module_cfg, channels, horizon, 0)
    obs_fixed = plan_fixed_mask(horizon, obs_dim, goal_dims)
    fixed = jnp.asarray(np.concatenate([obs_fixed, np.zeros((horizon, act_dim), bool)], -1))
    weights = np.ones((horizon, channels), np.float32)
    weights[0, obs_dim:] = cfg.action_weight
    weights = jnp.asarray(weights)

    def diffusion_loss(params, window: Window, key):
        x0 = jnp.concatenate([window.observations, window.actions], axis=-1)
        w = window.valid[:, :, None].astype(jnp.float32) * weights[None]
        return model.loss(params, x0, None, jnp.broadcast_to(fixed[None], x0.shape), w, key)

    modules = {"diffusion": Module("trajectory", "diffusion", model.init, diffusion_loss, None,
                                   horizon)}
    optimizers = {"diffusion": cfg.diffusion_optimizer}
    value_net = None
    if guided:
        value_net = ValueNet(tuple(cfg.value.hidden_sizes), cfg.value.activation,
                             cfg.value_time_dim)
        modules["value"] = _value_module(cfg, value_net, model, fixed, obs_dim, act_dim)
        optimizers["value"] = cfg.value_optimizer
    dataset = windowed_data(data, horizon, gamma=cfg.value_discount,
                            termination_penalty=cfg.termination_penalty)
    init, train_steps = make_modules_training(modules, optimizers, dataset, cfg.batch_size,
                                              cfg.steps_per_call)
    samples = cfg.num_samples

    def plan(state: ModulesState, observation: jax.Array, goal: jax.Array, key: jax.Array,
             guide_scale: float | jax.Array | None = None):
        values = jnp.zeros((horizon, channels), jnp.float32)
        values = values.at[0, :obs_dim].set(normalizers.observations.normalize(
            jnp.asarray(observation, jnp.float32)))
        if not guided:
            values = values.at[horizon - 1, :obs_dim].set(
                goal_observation(normalizers, goal, rest_dims))
        shape = (samples, horizon, channels)
        inpaint = gd.Inpaint(mask=jnp.broadcast_to(fixed[None], shape),
                             values=jnp.broadcast_to(values[None], shape))
        denoiser = model.denoiser(state.modules["diffusion"].ema_params)
        d = cfg.diffusion
        common = dict(shape=shape, inpaint=inpaint, temperature=d.temperature,
                      clip_denoised=d.clip_denoised, predict_epsilon=d.predict_epsilon)
        if not guided:
            x = gd.ddpm_sample(denoiser, model.schedule, key, **common)
            return x, jnp.zeros((samples,), jnp.float32)
        value_params = state.modules["value"].ema_params
        value_fn = lambda x, k: value_net.apply(value_params, x, k)  # noqa: E731
        x, v = gd.value_guided_ddpm_sample(
            denoiser, model.schedule, key, value_fn=value_fn,
            guide_scale=cfg.guide_scale if guide_scale is None else guide_scale,
            num_guide_steps=cfg.num_guide_steps,
            stop_grad_below=cfg.stop_grad_below,
            scale_grad_by_variance=cfg.scale_grad_by_variance, **common)
        order = jnp.argsort(-v)
        return x[order], v[order]

    def first_action(state, observation, goal, key):
        x, _ = plan(state, observation, goal, key)
        return env_action(normalizers, x[0, 0, obs_dim:])

    def policy(state: ModulesState) -> Policy:
        if cfg.control == "action":
            return _replanning_policy(state, first_action)
        return _waypoint_policy(state, plan, normalizers, horizon, obs_dim, cfg.replan_every)

    return DiffuserParts(init, train_steps, policy, modules, model, value_net, plan)


def _check_waypoint_layout(guided: bool, obs_dim: int, act_dim: int, goal_dims) -> None:
    """Waypoint control needs Maze2D's layout: observation = [position, velocity], an action
    per position dim, the goal in the position dims."""
    if guided or not goal_dims or obs_dim != 2 * act_dim or len(goal_dims) != act_dim:
        raise ConfigError(
            "DiffuserConfig.control='waypoint' needs a 'position' goal over act_dim observation "
            f"dims and obs_dim = 2 act_dim (position, velocity); got obs_dim={obs_dim}, "
            f"act_dim={act_dim}, goal_obs_dims={goal_dims}")


def _replanning_policy(state: ModulesState, first_action: Callable) -> Policy:
    """A fresh plan every step; the action is its first one."""

    def init(observation, goal, key):
        del observation, goal, key
        return jnp.zeros((), jnp.int32)

    def act(step, observation, goal, key, previous_reward):
        del previous_reward
        return first_action(state, observation, goal, key), step + 1

    return Policy(init=init, act=act)


class WaypointState(NamedTuple):
    """plan: [H, obs_dim] planned observations (env units); age: steps since it was drawn;
    step: steps taken."""

    plan: jax.Array
    age: jax.Array
    step: jax.Array


def _waypoint_policy(state: ModulesState, plan: Callable, normalizers, horizon: int,
                     obs_dim: int, replan_every: int) -> Policy:
    """Diffuser's Maze2D controller: a = (p_next - p) + (v_next - v), clipped to [-1, 1], with
    next = the plan's observation one step after the current one (past the plan's end: its
    last, at rest). Under vmap the replanning branch runs every step (a select), its result kept
    only when due."""
    pos = np.asarray(normalizers.goal_obs_dims, np.int64)
    vel = np.setdiff1d(np.arange(obs_dim), pos)

    def draw(observation, goal, key):
        x, _ = plan(state, observation, goal, key)
        return normalizers.observations.unnormalize(x[0, :, :obs_dim])

    def init(observation, goal, key):
        del observation, goal, key
        return WaypointState(jnp.zeros((horizon, obs_dim), jnp.float32),
                             jnp.zeros((), jnp.int32), jnp.zeros((), jnp.int32))

    def act(ps: WaypointState, observation, goal, key, previous_reward):
        del previous_reward
        obs = jnp.asarray(observation, jnp.float32)
        due = ps.step == 0
        if replan_every > 0:
            due = due | (ps.age >= replan_every)
        path = jax.lax.cond(due, lambda: draw(obs, goal, key), lambda: ps.plan)
        age = jnp.where(due, 0, ps.age)
        nxt = path[jnp.minimum(age + 1, horizon - 1)]
        nxt = jnp.where(age + 1 > horizon - 1, nxt.at[vel].set(0.0), nxt)
        action = (nxt[pos] - obs[pos]) + (nxt[vel] - obs[vel])
        return jnp.clip(action, -1.0, 1.0), WaypointState(path, age + 1, ps.step + 1)

    return Policy(init=init, act=act)


def make_diffuser(cfg: DiffuserConfig, data: MethodData) -> OfflineMethod:
    """The registry's make_method: init / train_steps / policy of `build_diffuser`."""
    parts = build_diffuser(cfg, data)
    return OfflineMethod(init=parts.init, train_steps=parts.train_steps, policy=parts.policy)


register(MethodSpec(name="diffuser", config_type=DiffuserConfig, make_method=make_diffuser))
register_recipe("diffuser", {f.name: getattr(DiffuserConfig, f.name)
                             for f in dataclasses.fields(DiffuserConfig)},
                maze2d=MAZE2D, smoke=SMOKE, cpu=cpu_budget, train_steps=TRAIN_STEPS,
                smoke_train_steps=SMOKE_TRAIN_STEPS)
