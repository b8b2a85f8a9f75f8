"""Decision Diffuser (Ajay et al. 2023): observation-only plan diffusion plus inverse dynamics.

A temporal U-Net diffuses a plan of observations o_0..o_{H-1} (epsilon prediction, cosine
schedule, x0 clipped to [-1, 1], the current observation inpainted at position 0, in training
and sampling). An MLP a_t = f(o_t, o_{t+1}) trained on the same windows turns the plan into an
action. Closed loop: every env step draws a fresh plan from the real observation and acts with
f(o_t, planned o_1).

Goals, by `MethodData.goal_kind`:
  "return"   (locomotion) the U-Net is conditioned on the scaled return-to-go of the window
             start, with classifier-free guidance: condition dropout in training, and at test
             eps = eps_u + w (eps_c - eps_u) for a constant target return; the noise is scaled
             by a low temperature.
  "position" (Maze2D) no condition: the target (x, y), at rest when `goal_zero_rest`, is
             inpainted at the plan's last position, as Diffuser does for Maze2D.

Everything reuses the stack's parts: `modules.sequence_diffusion` (U-Net, schedule, loss,
samplers), the stack's inverse-dynamics MLP (`modules.action.make_action_mlp` without a goal),
its optimiser / EMA update and its windowed data; `diffusion_common` holds what DD shares with
Diffuser. Every hyper-parameter is a field of `DecisionDiffuserConfig`, its default the paper's
(or its release's) value with the source beside it; `MAZE2D`, `SMOKE` and `cpu_budget` are the
overrides of the runner's recipes (registered with `recipes.register_recipe` under the method
name "dd").
"""

from __future__ import annotations

import dataclasses
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp

from dstacks_jax import paper_recipes
from dstacks_jax.baselines.diffusion_common import (ModulesState, check_choice, check_positive,
                                                    cpu_budget_overrides, env_action,
                                                    goal_observation,
                                                    inpainted_goal_dims, maze_settings,
                                                    make_modules_training, plan_fixed_mask,
                                                    windowed_data, with_normalizers)
from dstacks_jax.baselines.method import MethodData, MethodSpec, OfflineMethod, register
from dstacks_jax.baselines.recipes import register_recipe
from dstacks_jax.configs import (ConfigError, DiffusionConfig, MLPConfig, ModuleConfig,
                                 OptimizerConfig, StackConfig, UnetConfig,
                                 check_target_return)
from dstacks_jax.data.windows import start_return
from dstacks_jax.envs.evaluate import Policy
from dstacks_jax.modules.action import make_action_mlp
from dstacks_jax.modules.base import Context, Module, Window
from dstacks_jax.modules.sequence_diffusion import SequenceDiffusion, make_sequence_diffusion
from dstacks_jax.nets.mlp import ACTIVATIONS

# The DD paper's Adam at 2e-4 and EMA (decay 0.995, every 10 steps, from step 2,000: the release's
# trainer, inherited from Diffuser's).
_DD_OPTIMIZER = OptimizerConfig(learning_rate=2e-4, ema_decay=0.995, ema_every=10,
                                ema_start=2000)


@dataclasses.dataclass(frozen=True)
class DecisionDiffuserConfig:
    """Decision Diffuser hyper-parameters; defaults = the DD paper's locomotion setting (App. C)
    and its release (config/locomotion.py) where the paper is silent.

    horizon: plan length H (DD: 100 for locomotion); 0 = the Maze2D layout's (`MAZE2D_SIZES`).
    unet: DD's temporal U-Net, dim 128, dim_mults (1, 4, 8), kernel 5 (release).
    diffusion: K = 200 levels, cosine schedule, epsilon prediction, x0 clipped (paper / release);
      condition dropout 0.25 and guidance weight w = 1.2 (release `condition_dropout`,
      `condition_guidance_w`; paper App. C); temperature 0.5: every step's noise and the initial
      noise are scaled by 0.5 (release sampler, "low-temperature sampling"). `sampler` ddpm /
      ddim, `ddim_steps` and `step_tables` as for the stack.
    inverse_dynamics: f(o_t, o_{t+1}) -> a_t, 2 hidden layers of 256, ReLU (release
      `hidden_dim` 256; the paper's appendix says 512).
    diffusion_optimizer / inverse_optimizer: Adam lr 2e-4, EMA 0.995 every 10 steps from 2,000
      (paper / release trainer); the release optimises both losses in one Adam step on their
      mean, Adam being invariant to that factor of 1/2.
    batch_size: 64 = the release's batch 32 x gradient_accumulate_every 2 (the same gradient).
    steps_per_call: optimiser steps per train_steps call (runner bookkeeping, not a paper value).
    target_return: the constant return a "return" plan is conditioned on, in the data's scaled
      units (discounted return-to-go / returns_scale); the release's `test_ret` is 0.9, used
      with target_return_from_data=False.
    target_return_from_data / target_return_quantile: True (ours, the default): the
      target_return_quantile of the returns the training episodes start with
      (`data.start_return`, on the penalised rewards DD trains on), the stack's rule and value
      (paper_recipes.TARGET_START_QUANTILE). The release's 0.9 was chosen for D4RL's files; our
      generated datasets are weaker and 0.9 lies above every return they hold (hopper-medium:
      the best start return is 0.46), so a plan conditioned on it asks for returns the model
      never saw.
    termination_penalty: added to the reward of a terminal step before the returns-to-go the
      model is conditioned on are computed (release `termination_penalty` -100).
    goal_zero_rest: "position" goals: the non-goal observation dims (Maze2D velocities) are
      inpainted to 0 at the last position, as Diffuser's Maze2D target [x, y, 0, 0].
    normalizer: "cdf" (release CDFNormalizer: per-dimension empirical CDF onto [-1, 1], which
      x0 clipping assumes), refitted on the training split; "" = the data's own.
    compute_dtype: "float32" | "bfloat16" for the U-Net's convolutions and dense layers.
    The paper trains for 1e6 steps (release `n_train_steps`); the runner's step count sets it.
    """

    horizon: int = 100
    unet: UnetConfig = UnetConfig(dim=128, dim_mults=(1, 4, 8), kernel_size=5)
    diffusion: DiffusionConfig = DiffusionConfig(
        num_steps=200, schedule="cosine", predict_epsilon=True, clip_denoised=True,
        cond_dropout=0.25, use_guidance=True, guidance_weight=1.2, temperature=0.5)
    inverse_dynamics: MLPConfig = MLPConfig(hidden_sizes=(256, 256), activation="relu")
    diffusion_optimizer: OptimizerConfig = _DD_OPTIMIZER
    inverse_optimizer: OptimizerConfig = _DD_OPTIMIZER
    batch_size: int = 64
    steps_per_call: int = 100
    target_return: float = 0.0
    target_return_from_data: bool = True
    target_return_quantile: float = paper_recipes.TARGET_START_QUANTILE
    termination_penalty: float = -100.0
    goal_zero_rest: bool = True
    normalizer: str = "cdf"
    compute_dtype: str = "float32"


# Maze2D plan lengths (DD's paper has no Maze2D; the Decision Stacks paper compares DD there):
# the DS paper's appendix, umaze 180, medium 256, large 300. Used where horizon = 0.
MAZE2D_SIZES = {"maze2d-umaze": dict(horizon=180), "maze2d-medium": dict(horizon=256),
                "maze2d-large": dict(horizon=300)}

# Overrides of the defaults, by the runner's recipe names (`recipes.register_recipe`).
MAZE2D = dict(horizon=0)
# budget=smoke, a pipeline check of a few CPU minutes: short plans, 20 levels, a small U-Net,
# EMA from step 100.
SMOKE = dict(horizon=16, unet=UnetConfig(dim=32, dim_mults=(1, 2, 4), kernel_size=5),
           diffusion=dataclasses.replace(DecisionDiffuserConfig.diffusion, num_steps=20),
           inverse_dynamics=MLPConfig(hidden_sizes=(128, 128)),
           diffusion_optimizer=dataclasses.replace(_DD_OPTIMIZER, ema_start=100),
           inverse_optimizer=dataclasses.replace(_DD_OPTIMIZER, ema_start=100),
           batch_size=32, steps_per_call=10)
TRAIN_STEPS = 1_000_000  # release n_train_steps
SMOKE_TRAIN_STEPS = 200


def cpu_budget(values: dict, env_name: str, steps: int) -> dict:
    """The table budgets (recipes.py): the stack's CPU U-Net, K = 20, plan horizon and short-run
    optimiser for both networks; DD's epsilon prediction, guidance, low-temperature sampling,
    inverse dynamics and batch stay."""
    del steps  # the short-run optimiser holds at every table budget
    return cpu_budget_overrides(values, env_name, ("diffusion_optimizer", "inverse_optimizer"))


def validate_dd_config(cfg: DecisionDiffuserConfig) -> DecisionDiffuserConfig:
    """Raises ConfigError naming the offending field."""
    check_positive(cfg, "batch_size", "steps_per_call")
    if isinstance(cfg.horizon, bool) or not isinstance(cfg.horizon, int) or cfg.horizon == 1 \
            or cfg.horizon < 0:
        raise ConfigError(f"DecisionDiffuserConfig.horizon must be an int >= 2 (the action "
                          f"needs the planned next observation) or 0 (by Maze2D layout), got "
                          f"{cfg.horizon!r}")
    check_target_return("DecisionDiffuserConfig", cfg.target_return,
                        cfg.target_return_from_data, cfg.target_return_quantile)
    d = cfg.diffusion
    check_choice(cfg, "diffusion.sampler", d.sampler, ("ddpm", "ddim"))
    check_choice(cfg, "inverse_dynamics.activation", cfg.inverse_dynamics.activation, ACTIVATIONS)
    check_choice(cfg, "compute_dtype", cfg.compute_dtype, ("float32", "bfloat16"))
    if not 0.0 <= d.cond_dropout < 1.0:
        raise ConfigError(f"DecisionDiffuserConfig.diffusion.cond_dropout must be in [0, 1), "
                          f"got {d.cond_dropout}")
    if d.warm_start_steps:
        raise ConfigError("DecisionDiffuserConfig.diffusion.warm_start_steps must be 0: DD draws "
                          "every plan from noise")
    return cfg


def inverse_dynamics_module(cfg: DecisionDiffuserConfig, obs_dim: int, act_dim: int) -> Module:
    """The stack's MLP action module with no goal input: a_j = f(o_j, o_{j+1}) over the window's
    H - 1 consecutive pairs (weights: both steps real)."""
    stack = StackConfig(obs_dim=obs_dim, act_dim=act_dim, goal_dim=0,
                        action=ModuleConfig(kind="mlp", mlp=cfg.inverse_dynamics,
                                            compute_dtype=cfg.compute_dtype),
                        obs_horizon=cfg.horizon, context_history=0,
                        context_future=cfg.horizon - 1, replan_every=1)
    module = make_action_mlp(stack)

    def loss(params, window: Window, key):
        return module.loss(params, window.replace(goal=window.goal[:, :0]), key)

    return module._replace(loss=loss)


class DecisionDiffuserParts(NamedTuple):
    """The pieces of a built Decision Diffuser (make_method returns init, train_steps, policy).

    modules: {"diffusion", "inverse_dynamics"}: the two `Module`s trained side by side.
    model: the observation diffusion (`modules.sequence_diffusion.SequenceDiffusion`).
    plan(state, observation [obs_dim] env units, goal [goal_size] env units, key,
      target_return=None, guidance_weight=None) -> the plan [H, obs_dim] in model units (EMA
      parameters); target_return and guidance_weight (traced; None = the config's) set a
      "return" plan's condition and guidance.
    action(state, plan [H, obs_dim]) -> [act_dim] env units: f(plan[0], plan[1]) (EMA).
    derived: {"target_return": the condition of a "return" plan, "target_return_from_data",
      and its "target_return_quantile" when from the data} ({} for "position" plans).
    """

    init: Callable
    train_steps: Callable
    policy: Callable
    modules: dict
    model: SequenceDiffusion
    plan: Callable
    action: Callable
    derived: dict


def build_decision_diffuser(cfg: DecisionDiffuserConfig, data: MethodData
                            ) -> DecisionDiffuserParts:
    """DD on `data` (see the module docstring)."""
    validate_dd_config(cfg)
    if cfg.horizon == 0:
        cfg = dataclasses.replace(cfg, **maze_settings("dd", data.env_name, MAZE2D_SIZES))
    data = with_normalizers("dd", data, cfg.normalizer, cfg.diffusion.clip_denoised)
    obs_dim, act_dim, horizon = data.train.obs_dim, data.train.act_dim, cfg.horizon
    normalizers = data.normalizers
    goal_dims, rest_dims = inpainted_goal_dims("dd", data, cfg.goal_zero_rest)
    returns = goal_dims is None
    if returns and cfg.target_return_from_data:
        cfg = dataclasses.replace(cfg, target_return=start_return(
            data.train, data.gamma, data.returns_scale, cfg.target_return_quantile,
            cfg.termination_penalty))
    # A "position" goal is inpainted: no condition to guide with.
    dcfg = (cfg.diffusion if returns else
            dataclasses.replace(cfg.diffusion, use_guidance=False, cond_dropout=0.0))
    module_cfg = ModuleConfig(kind="diffusion", unet=cfg.unet, diffusion=dcfg,
                              compute_dtype=cfg.compute_dtype)
    model = make_sequence_diffusion(module_cfg, obs_dim, horizon, 1 if returns else 0)
    fixed = jnp.asarray(plan_fixed_mask(horizon, obs_dim, goal_dims))

    def diffusion_loss(params, window: Window, key):
        mask = jnp.broadcast_to(fixed[None], window.observations.shape)
        weights = jnp.broadcast_to(window.valid[:, :, None], mask.shape)
        return model.loss(params, window.observations, window.goal if returns else None, mask,
                          weights, key)

    modules = {"diffusion": Module("observation", "diffusion", model.init, diffusion_loss,
                                   None, horizon),
               "inverse_dynamics": inverse_dynamics_module(cfg, obs_dim, act_dim)}
    optimizers = {"diffusion": cfg.diffusion_optimizer,
                  "inverse_dynamics": cfg.inverse_optimizer}
    init, train_steps = make_modules_training(
        modules, optimizers,
        windowed_data(data, horizon, termination_penalty=cfg.termination_penalty),
        cfg.batch_size, cfg.steps_per_call)

    def plan(state: ModulesState, observation: jax.Array, goal: jax.Array, key: jax.Array,
             target_return: float | jax.Array | None = None,
             guidance_weight: float | jax.Array | None = None) -> jax.Array:
        values = jnp.zeros((horizon, obs_dim), jnp.float32)
        values = values.at[0].set(normalizers.observations.normalize(
            jnp.asarray(observation, jnp.float32)))
        target = cfg.target_return if target_return is None else target_return
        cond = jnp.full((1, 1), target, jnp.float32) if returns else None
        if not returns:
            values = values.at[horizon - 1].set(goal_observation(normalizers, goal, rest_dims))
        params = state.modules["diffusion"].ema_params
        return model.sample(params, values[None], fixed[None], cond, key,
                            guidance_weight=guidance_weight)[0]

    inverse = modules["inverse_dynamics"]

    def action(state: ModulesState, x: jax.Array) -> jax.Array:
        # Row 0 of the plan is the real observation (inpainted), row 1 the planned next one.
        context = Context(observations=x[None, :2], rewards=jnp.zeros((1, 2)),
                          actions=jnp.zeros((1, 2, act_dim)), goal=jnp.zeros((1, 0)),
                          position=jnp.zeros((), jnp.int32))
        a = inverse.sample(state.modules["inverse_dynamics"].ema_params, context, None)[0, 0]
        return env_action(normalizers, a)

    def policy(state: ModulesState) -> Policy:
        def init_fn(observation, goal, key):
            del observation, goal, key
            return jnp.zeros((), jnp.int32)

        def act(step, observation, goal, key, previous_reward):
            del previous_reward
            return action(state, plan(state, observation, goal, key)), step + 1

        return Policy(init=init_fn, act=act)

    derived = (dict(target_return=float(cfg.target_return),
                    target_return_from_data=cfg.target_return_from_data) if returns else {})
    if returns and cfg.target_return_from_data:
        derived["target_return_quantile"] = cfg.target_return_quantile
    return DecisionDiffuserParts(init, train_steps, policy, modules, model, plan, action, derived)


def make_decision_diffuser(cfg: DecisionDiffuserConfig, data: MethodData) -> OfflineMethod:
    """The registry's make_method: init / train_steps / policy of `build_decision_diffuser`."""
    parts = build_decision_diffuser(cfg, data)
    return OfflineMethod(init=parts.init, train_steps=parts.train_steps, policy=parts.policy,
                         derived=parts.derived)


register(MethodSpec(name="dd", config_type=DecisionDiffuserConfig,
                    make_method=make_decision_diffuser,
                    evaluation_fields=("target_return", "target_return_from_data",
                                       "target_return_quantile")))
register_recipe("dd", {f.name: getattr(DecisionDiffuserConfig, f.name)
                       for f in dataclasses.fields(DecisionDiffuserConfig)},
                maze2d=MAZE2D, smoke=SMOKE, cpu=cpu_budget, train_steps=TRAIN_STEPS,
                smoke_train_steps=SMOKE_TRAIN_STEPS)
