"""Typed, frozen configuration dataclasses and their validation.

Experiment files return `ml_collections.ConfigDict`s; the command line turns them into these
dataclasses at the boundary (`from_config_dict`), so that library code never reads a ConfigDict.
Every dataclass round-trips through plain JSON (`to_dict` / `from_dict`), which is how a checkpoint
rebuilds its model without the experiment file.
"""

from __future__ import annotations

import dataclasses
import json
import types
import typing
from typing import Any, Mapping

OBSERVATION_KINDS = ("diffusion", "transformer")
REWARD_KINDS = ("diffusion", "transformer", "mlp")
ACTION_KINDS = ("diffusion", "transformer", "mlp")
GOAL_KINDS = ("return", "dataset", "hindsight")
CONV_IMPLS = ("auto", "xla", "matmul", "shift")
# Order in which the stack models observations (S) and rewards (R); actions (A) always come last.
ORDERINGS = ("sra", "rsa")


class ConfigError(ValueError):
    """A configuration value is unknown, of the wrong type or inconsistent."""


@dataclasses.dataclass(frozen=True)
class UnetConfig:
    dim: int = 128
    dim_mults: tuple[int, ...] = (1, 4, 8)
    kernel_size: int = 5
    # "xla": lax convolutions (cuDNN / Eigen); "matmul": im2col GEMMs; "shift": one GEMM over all
    # taps then a shifted sum (nets/conv.py); "auto": the measured-faster one per platform and
    # compute dtype (on GPU matmul in float32, shift in bf16; xla elsewhere). Same parameters.
    conv_impl: str = "auto"


@dataclasses.dataclass(frozen=True)
class DiffusionConfig:
    """Noise schedule, training objective and sampler of one diffusion module.

    guidance_weight and temperature are the defaults of the planner's traced `PlanControls`
    (stack.py): passed as arguments of the compiled planner, other values reuse the program and
    sweep in one batch. The step counts and the flags are static.
    """

    num_steps: int = 200
    schedule: str = "cosine"
    predict_epsilon: bool = True
    clip_denoised: bool = True
    cond_dropout: float = 0.25
    use_guidance: bool = True
    guidance_weight: float = 1.8
    temperature: float = 0.1
    sampler: str = "ddpm"  # ddpm | ddim
    ddim_steps: int = 20
    warm_start_steps: int = 0  # > 0: replan from the previous plan re-noised to this many steps
    # Sampling computes the U-Net's level and condition embeddings (and every block's projection
    # of them) once per plan, before the denoising loop; False: inside every step, as in
    # training. Same samples up to float rounding.
    step_tables: bool = True
    # Observation plans only: position i of the plan weighs loss_discount**i in the loss (1 = all
    # equal). The action module reads only the first few planned steps, so those must be the
    # most consistent with the real current observation.
    loss_discount: float = 1.0


@dataclasses.dataclass(frozen=True)
class TransformerConfig:
    hidden: int = 128
    num_heads: int = 4
    num_layers: int = 3  # GPT layers, or encoder layers of the encoder-decoder
    num_decoder_layers: int = 3
    ffn_dim: int = 1024
    dropout: float = 0.1
    # Action module only: each encoder token also carries o_{j+1} - o_j, the transition its action
    # must explain (inverse dynamics in one token instead of across two by attention).
    transition_tokens: bool = False


@dataclasses.dataclass(frozen=True)
class MLPConfig:
    hidden_sizes: tuple[int, ...] = (512, 512)
    activation: str = "relu"


@dataclasses.dataclass(frozen=True)
class ModuleConfig:
    """One of the three modules; `kind` picks which sub-config is used."""

    kind: str = "diffusion"
    unet: UnetConfig = UnetConfig()
    diffusion: DiffusionConfig = DiffusionConfig()
    transformer: TransformerConfig = TransformerConfig()
    mlp: MLPConfig = MLPConfig()
    compute_dtype: str = "float32"  # float32 | bfloat16


@dataclasses.dataclass(frozen=True)
class StackConfig:
    """Everything needed to rebuild a DecisionStack: sizes, the three modules, the planning windows.

    Window layout seen by the reward and action modules (length context_history + 1 + context_future):
    positions before the current one hold real past steps, the current position holds the real
    observation, later positions hold the observation module's plan (under ordering "rsa" the
    reward module plans first and sees only the real positions).
    """

    obs_dim: int
    act_dim: int
    goal_dim: int
    observation: ModuleConfig = ModuleConfig(kind="diffusion")
    reward: ModuleConfig = ModuleConfig(kind="transformer")
    action: ModuleConfig = ModuleConfig(kind="transformer")
    use_reward: bool = True
    obs_horizon: int = 100
    obs_history: int = 0  # real past observations inpainted into the observation plan
    context_history: int = 50
    context_future: int = 20
    replan_every: int = 1  # 1 = closed loop; > 1 executes that many planned actions per plan
    goal_kind: str = "return"  # return | dataset | hindsight
    goal_obs_dims: tuple[int, ...] = ()  # observation dims the goal vector lives in (Maze2D: (0, 1))
    goal_inpaint: bool = False  # inpaint the goal into the last plan positions (Maze2D)
    progressive_goal_rate: float = 0.0  # extra goal-inpainted positions per env step (0 = off)
    goal_hold_radius: float = 0.0  # within it (env units) the whole plan is the goal (0 = off)
    goal_rest_dims: tuple[int, ...] = ()  # dims pinned to 0 (env units) where the goal is inpainted
    # "sra" (the paper's): observations, then rewards along the plan, then actions. "rsa" (the
    # paper's ordering ablation): rewards from the real history and goal first, then
    # observations conditioned on them, then actions (unchanged). A config without the field
    # (e.g. an older checkpoint's) reads as "sra".
    ordering: str = "sra"

    @property
    def context_length(self) -> int:
        return self.context_history + 1 + self.context_future

    @property
    def window_length(self) -> int:
        """Length of the training windows the data layer must provide."""
        return max(self.obs_horizon, self.context_length)


@dataclasses.dataclass(frozen=True)
class OptimizerConfig:
    learning_rate: float = 2e-4
    adam_eps: float = 1e-8
    grad_clip: float = 0.0  # 0 = no clipping (the release does not clip)
    ema_decay: float = 0.995
    ema_every: int = 10
    ema_start: int = 1000
    # Learning-rate schedule (the release uses a constant rate: both 0). warmup_steps: linear
    # ramp from 0; cosine_decay_steps: then a cosine decay to final_lr_fraction x the rate over
    # that many steps (constant afterwards).
    warmup_steps: int = 0
    cosine_decay_steps: int = 0
    final_lr_fraction: float = 0.1


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    steps: int = 1000
    batch_size: int = 32
    observation: OptimizerConfig = OptimizerConfig()
    reward: OptimizerConfig = OptimizerConfig()
    action: OptimizerConfig = OptimizerConfig()
    log_every: int = 100
    checkpoint_every: int = 1000
    steps_per_call: int = 1  # train steps fused into one jitted call (lax.scan) between host syncs
    parallelism: str = "data"  # data (batch sharded over devices) | modules (one module per device)


@dataclasses.dataclass(frozen=True)
class DataConfig:
    """Where the offline data comes from and how it is turned into model units."""

    name: str = ""  # registry name, e.g. maze2d-umaze or hopper-medium
    path: str = ""  # a D4RL .hdf5 file or a Minari folder; overrides `name`
    data_dir: str = ""  # registry directory ('' = $DSTACKS_DATA or ~/.dstacks/data)
    num_steps: int = 0  # size of a generated dataset (0 = the registry's default)
    generate: bool = True  # generate a missing Maze2D dataset
    normalizer: str = "cdf"  # cdf | gaussian | minmax
    gamma: float = 0.99
    returns_scale: float = 1.0
    reward_scale: float = 1.0
    val_fraction: float = 0.0  # episodes held out for validation losses
    split_seed: int = 0


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    """The evaluation environment (`dstacks_jax.envs.make` name and options)."""

    name: str = ""  # '' = the dataset's env (data.name without its dataset suffix)
    pomdp: str = ""  # '' | last2_velocity | first2_velocity | middle2_velocity | first2_position
    multi_goal: bool = False  # Maze2D: goal drawn at reset
    reward: str = ""  # Maze2D: '' (sparse) | sparse | dense
    action_transform: str = ""  # '' | reflect_x | rotate30


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    num_episodes: int = 15
    target_return: float = 0.0  # scaled units; used by return-conditioned stacks
    # True: target_return is replaced by the target_return_quantile of the returns the dataset's
    # episodes start with (data.start_return; 1.0 = the best), resolved when the run evaluates
    # and written to eval.json
    target_return_from_data: bool = False
    target_return_quantile: float = 1.0
    max_steps: int = 0  # 0 = the env's episode length
    backend: str = "auto"  # auto | mjx | cpu (MuJoCo C physics, jitted planner)
    use_ema: bool = True
    seed: int = 1000  # evaluation episodes use seeds derived from this, not the training seed
    save_trajectories: int = 8  # episodes whose trajectories are plotted / saved


@dataclasses.dataclass(frozen=True)
class ExperimentConfig:
    """Everything an experiment file sets; the stack's sizes come from the dataset."""

    seed: int = 0
    data: DataConfig = DataConfig()
    train: TrainConfig = TrainConfig()
    env: EnvConfig = EnvConfig()
    eval: EvalConfig = EvalConfig()


# ---------------------------------------------------------------------------------------------
# Validation


def validate_stack(cfg: StackConfig) -> StackConfig:
    """Raises ConfigError with the offending field for an inconsistent stack configuration."""
    _check_choice("observation.kind", cfg.observation.kind, OBSERVATION_KINDS)
    _check_choice("reward.kind", cfg.reward.kind, REWARD_KINDS)
    _check_choice("action.kind", cfg.action.kind, ACTION_KINDS)
    _check_choice("goal_kind", cfg.goal_kind, GOAL_KINDS)
    _check_choice("ordering", cfg.ordering, ORDERINGS)
    if cfg.ordering == "rsa" and not cfg.use_reward:
        raise ConfigError("ordering='rsa' conditions the observation module on the reward "
                          "module's plan: it needs use_reward=True")
    if cfg.ordering == "rsa" and cfg.reward.kind == "mlp":
        raise ConfigError(
            "ordering='rsa' needs a reward module that predicts future rewards from the real "
            "history: reward.kind='mlp' reads only each step's own (not yet planned) "
            "observation; use 'transformer' or 'diffusion'")
    for role in ("observation", "reward", "action"):
        _check_choice(f"{role}.unet.conv_impl", getattr(cfg, role).unet.conv_impl, CONV_IMPLS)
    for name in ("obs_dim", "act_dim", "goal_dim", "obs_horizon", "replan_every"):
        if getattr(cfg, name) < 1:
            raise ConfigError(f"stack.{name} must be >= 1, got {getattr(cfg, name)}")
    for name in ("obs_history", "context_history", "context_future"):
        if getattr(cfg, name) < 0:
            raise ConfigError(f"stack.{name} must be >= 0, got {getattr(cfg, name)}")
    needed = max(cfg.context_history, cfg.obs_history) + cfg.context_future + 1
    if cfg.obs_horizon < needed:
        raise ConfigError(
            f"stack.obs_horizon={cfg.obs_horizon} is too short: the observation plan must cover "
            f"max(context_history, obs_history) + context_future + 1 = {needed} steps")
    if cfg.replan_every > cfg.context_future + 1:
        raise ConfigError(
            f"stack.replan_every={cfg.replan_every} needs context_future >= {cfg.replan_every - 1} "
            f"planned steps, got context_future={cfg.context_future}")
    if cfg.action.kind == "mlp" and cfg.context_future < cfg.replan_every:
        raise ConfigError(
            f"an mlp action module needs the next planned observation of each action: "
            f"context_future={cfg.context_future} must be >= replan_every={cfg.replan_every}")
    if cfg.goal_kind == "return" and cfg.goal_dim != 1:
        raise ConfigError(f"goal_kind='return' needs goal_dim=1, got {cfg.goal_dim}")
    if cfg.goal_kind != "return" and len(cfg.goal_obs_dims) != cfg.goal_dim:
        raise ConfigError(
            f"goal_obs_dims={cfg.goal_obs_dims} must list goal_dim={cfg.goal_dim} observation dims")
    if any(not 0 <= d < cfg.obs_dim for d in cfg.goal_obs_dims):
        raise ConfigError(f"goal_obs_dims={cfg.goal_obs_dims} out of range for obs_dim={cfg.obs_dim}")
    if cfg.goal_inpaint and cfg.goal_kind == "return":
        raise ConfigError("goal_inpaint needs a positional goal (goal_kind 'dataset' or 'hindsight')")
    if cfg.goal_hold_radius < 0 or (cfg.goal_hold_radius > 0 and not cfg.goal_inpaint):
        raise ConfigError(f"goal_hold_radius={cfg.goal_hold_radius} must be >= 0 and needs "
                          f"goal_inpaint=True")
    if cfg.goal_rest_dims and not cfg.goal_inpaint:
        raise ConfigError("goal_rest_dims needs goal_inpaint=True")
    if any(not 0 <= d < cfg.obs_dim for d in cfg.goal_rest_dims):
        raise ConfigError(f"goal_rest_dims={cfg.goal_rest_dims} out of range for obs_dim={cfg.obs_dim}")
    if cfg.goal_inpaint and cfg.observation.kind != "diffusion":
        raise ConfigError("goal_inpaint needs a diffusion observation module")
    for name in ("observation", "reward", "action"):
        module = getattr(cfg, name)
        _check_choice(f"{name}.compute_dtype", module.compute_dtype, ("float32", "bfloat16"))
        _check_choice(f"{name}.diffusion.sampler", module.diffusion.sampler, ("ddpm", "ddim"))
        if not 0.0 < module.diffusion.loss_discount <= 1.0:
            raise ConfigError(f"{name}.diffusion.loss_discount={module.diffusion.loss_discount} "
                              f"must be in (0, 1]")
        if module.diffusion.warm_start_steps > module.diffusion.num_steps:
            raise ConfigError(
                f"{name}.diffusion.warm_start_steps={module.diffusion.warm_start_steps} exceeds "
                f"num_steps={module.diffusion.num_steps}")
    return cfg


def validate_train(cfg: TrainConfig) -> TrainConfig:
    _check_choice("train.parallelism", cfg.parallelism, ("data", "modules"))
    for name in ("steps", "batch_size", "log_every", "checkpoint_every", "steps_per_call"):
        if getattr(cfg, name) < 1:
            raise ConfigError(f"train.{name} must be >= 1, got {getattr(cfg, name)}")
    for name in ("steps", "log_every", "checkpoint_every"):
        if getattr(cfg, name) % cfg.steps_per_call:
            raise ConfigError(f"train.{name}={getattr(cfg, name)} must be a multiple of "
                              f"train.steps_per_call={cfg.steps_per_call}")
    for name in ("observation", "reward", "action"):
        opt = getattr(cfg, name)
        if opt.learning_rate <= 0:
            raise ConfigError(f"train.{name}.learning_rate must be > 0, got {opt.learning_rate}")
        if not 0.0 <= opt.ema_decay < 1.0:
            raise ConfigError(f"train.{name}.ema_decay must be in [0, 1), got {opt.ema_decay}")
        for field in ("warmup_steps", "cosine_decay_steps"):
            if getattr(opt, field) < 0:
                raise ConfigError(f"train.{name}.{field} must be >= 0, got {getattr(opt, field)}")
        if not 0.0 <= opt.final_lr_fraction <= 1.0:
            raise ConfigError(f"train.{name}.final_lr_fraction must be in [0, 1], got "
                              f"{opt.final_lr_fraction}")
    return cfg


def check_target_return(name: str, target_return: float, from_data: bool,
                        quantile: float) -> None:
    """ConfigError for an inconsistent target-return setting of `name` (e.g. "eval", a
    method's config): a constant target beside the data rule, which would be ignored, or a
    quantile outside [0, 1]."""
    if from_data and target_return != 0.0:
        raise ConfigError(
            f"{name}.target_return={target_return} with {name}.target_return_from_data=True: "
            f"the target would be taken from the data and this value ignored; set "
            f"{name}.target_return_from_data=False to use it")
    if not 0.0 <= quantile <= 1.0:
        raise ConfigError(f"{name}.target_return_quantile must lie in [0, 1] (1 = the best start "
                          f"return of the data), got {quantile}")


def _check_choice(field: str, value: str, choices: tuple[str, ...]) -> None:
    if value not in choices:
        raise ConfigError(f"{field}={value!r} is not one of {list(choices)}")


# ---------------------------------------------------------------------------------------------
# Conversion from plain mappings (ConfigDict.to_dict(), JSON) with strict key and type checks.


def from_dict(cls: type, values: Mapping[str, Any], path: str = "") -> Any:
    """Builds dataclass `cls` from a nested mapping; unknown keys or wrong types raise ConfigError."""
    if hasattr(values, "to_dict"):
        values = values.to_dict()
    if not isinstance(values, Mapping):
        raise ConfigError(f"{path or cls.__name__} must be a mapping, got {type(values).__name__}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - set(fields))
    if unknown:
        raise ConfigError(
            f"unknown key(s) {[_join(path, k) for k in unknown]}; known keys: {sorted(fields)}")
    kwargs = {}
    for name, value in values.items():
        kwargs[name] = _convert(hints[name], value, _join(path, name))
    try:
        return cls(**kwargs)
    except TypeError as e:  # a required field is missing
        raise ConfigError(f"{path or cls.__name__}: {e}") from None


def _convert(hint: Any, value: Any, path: str) -> Any:
    if dataclasses.is_dataclass(hint):
        return from_dict(hint, value, path)
    origin = typing.get_origin(hint)
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{path} must be a sequence, got {value!r}")
        (item_type, _) = typing.get_args(hint)
        return tuple(_convert(item_type, v, f"{path}[{i}]") for i, v in enumerate(value))
    if origin in (typing.Union, types.UnionType):
        return value
    if hint is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if hint in (int, float, str, bool) and not _is_exact(value, hint):
        raise ConfigError(f"{path} must be {hint.__name__}, got {type(value).__name__} {value!r}")
    return value


def _is_exact(value: Any, hint: type) -> bool:
    if hint is int:
        return isinstance(value, int) and not isinstance(value, bool)
    return isinstance(value, hint)


def _join(path: str, key: str) -> str:
    return f"{path}.{key}" if path else key


def to_dict(cfg: Any) -> dict:
    """Dataclass -> nested dict of JSON types (tuples become lists)."""
    return json.loads(json.dumps(dataclasses.asdict(cfg)))
