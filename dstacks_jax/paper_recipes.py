"""Shared builders of the paper's experiment configurations (Decision Stacks, Zhao & Grover 2023).

Every paper experiment file in experiments/ (locomotion.py, maze2d.py, arch_grid.py,
reward_ablation.py, compositional.py) is a thin `get_config(arg)` over the functions here, so the
hyper-parameters live in one place. Sources: the authors' release settings, which produced the
paper's tables, and the paper's appendix
"Hyperparameters and training details". Where neither states a value, the choice is ours and marked "(ours)" below.

The `budget` knob (a float > 0, default 1.0 = the paper's length) shortens a run: it scales
train.steps (2e6 at budget 1), the log / checkpoint intervals, the EMA start and, for Maze2D, the
size of a generated dataset (never below MIN_MAZE2D_STEPS). Model sizes, horizons and sampler
settings are never scaled, so a budget run trains the paper's model for less time. It is passed
inside the config argument because the strict experiment parser rejects extra top-level keys:

    dstacks run --config experiments/locomotion.py:hopper-medium,budget=0.01

The named budgets: `budget=paper` (= 1.0); `budget=cpu`, a smaller model and run sized for
one table cell on a 2-core CPU; and `budget=gpu`, the cpu budget's models and data trained for
GPU_STEPS_FACTOR times its optimiser steps, the larger budget the tables are rerun at on a GPU.
The table budgets' numbers (per Maze2D layout and for locomotion: plan horizon, train steps,
dataset size; the CPU U-Net, number of diffusion levels and short-run optimiser) are the CPU_*
constants below (`table_cell`), read by experiments/maze2d.py, experiments/locomotion.py and
experiments/arch_grid.py (the stack) and by experiments/baselines.py (the baselines' table
budgets), so every method of a table trains the same number of steps on the same data at the
same model-size class.
"""

from __future__ import annotations

from typing import Any, Mapping, NamedTuple

import ml_collections

from dstacks_jax.configs import ORDERINGS

# ---------------------------------------------------------------------------------------------
# The paper's numbers (sources per value: docs/hyperparameters.md).

LOCOMOTION_ENVS = ("hopper", "walker2d", "halfcheetah")
LOCOMOTION_DATASETS = ("medium", "medium-replay", "medium-expert")
MAZES = ("umaze", "medium", "large")

# Goal G = discounted return-to-go divided by a per-env scale.
RETURNS_SCALE = {"hopper": 400.0, "walker2d": 550.0, "halfcheetah": 1200.0}
# Per-step rewards fed to the reward / action modules are divided by "about 7-15" per dataset in
# the release; one value inside that range for all (ours: the per-dataset values are not stated).
LOCOMOTION_REWARD_SCALE = 10.0
# Test-time target return, in the scaled units above.
TARGET_RETURN = {
    ("hopper", "medium"): 0.85, ("hopper", "medium-replay"): 0.85,
    ("hopper", "medium-expert"): 0.85,
    ("walker2d", "medium"): 0.75, ("walker2d", "medium-replay"): 0.65,
    ("walker2d", "medium-expert"): 0.9,
    ("halfcheetah", "medium"): 0.5, ("halfcheetah", "medium-replay"): 0.4,
    ("halfcheetah", "medium-expert"): 0.8,
}
# Where a run's target return comes from. "paper": TARGET_RETURN, chosen by the paper for
# D4RL's files. "data" (ours, the default): the TARGET_START_QUANTILE of the scaled returns-to-go
# the training data's episodes start with (data.start_return), resolved when the run evaluates
# and recorded in eval.json. Our generated datasets are weaker than D4RL's: on hopper-medium the
# best start return is 0.46 and every return-to-go lies below 0.79, so the paper's 0.85 asks the
# planner for returns it never saw (docs/hyperparameters.md has the measurements). Decision
# Diffuser's baseline takes the same rule; Decision Transformer's recipe asks for the best
# episode return of its data.
TARGET_RETURN_CHOICES = ("data", "paper")
# The quantile, chosen on evaluation seed 2000 (the tables report seed 1000) with two budget=cpu
# hopper-medium checkpoints of the stack: docs/hyperparameters.md.
TARGET_START_QUANTILE = 0.9
# Classifier-free guidance weight and sampling temperature of the observation diffusion model.
GUIDANCE_WEIGHT = {"mdp": 1.8, "pomdp": 2.2}
TEMPERATURE = {"mdp": 0.1, "pomdp": 0.5}
# The main POMDP tables hide the last two velocity dims (hopper 11 -> 9, others 17 -> 15).
DEFAULT_POMDP = "last2_velocity"
MAZE2D_HORIZON = {"umaze": 180, "medium": 256, "large": 300}
MAZE2D_DATASET_STEPS = {"umaze": 1_000_000, "medium": 2_000_000, "large": 4_000_000}
MIN_MAZE2D_STEPS = 20_000  # a budget run still needs episodes longer than the plan
LOCOMOTION_HORIZON = 100
CONTEXT_HISTORY, CONTEXT_FUTURE = 50, 20
DIFFUSION_STEPS = 200  # K
MAZE2D_WARM_START_STEPS = 40  # re-noise the previous plan to 40 of the 200 levels (ours)
PROGRESSIVE_GOAL_RATE = 0.05  # goal-inpainted plan positions added per env step (ours)

PAPER_TRAIN_STEPS = 2_000_000
STEPS_PER_CALL = 100  # train steps fused into one jitted call (throughput, not a paper value)
LOG_EVERY = 1_000
CHECKPOINT_EVERY = 100_000
EMA_START = 2_000  # Decision Diffuser's EMA start
BATCH_SIZE = 32
# The observation diffusion model follows Decision Diffuser (lr 2e-4); the other modules use
# the paper appendix's 3e-4. Adam, no gradient clipping, EMA 0.995 every 10 steps.
LEARNING_RATE = {"observation": 2e-4, "reward": 3e-4, "action": 3e-4}
EVAL_EPISODES = 15

# ---------------------------------------------------------------------------------------------
# budget=cpu: one table cell (3 training seeds x 15 evaluation episodes) on a 2-core CPU (ours;
# the step times and minutes behind these sizes: the docstrings of experiments/maze2d.py and
# experiments/locomotion.py).

# Per Maze2D layout. Horizons: multiples of 4 (the CPU U-Net halves the length twice).
MAZE2D_CPU_HORIZON = {"umaze": 128, "medium": 192, "large": 256}
MAZE2D_CPU_TRAIN_STEPS = {"umaze": 1500, "medium": 1000, "large": 1000}
MAZE2D_CPU_DATASET_STEPS = {"umaze": 100_000, "medium": 200_000, "large": 400_000}
# Locomotion (every env and dataset; the datasets are used whole).
LOCOMOTION_CPU_HORIZON = 32
LOCOMOTION_CPU_CONTEXT = (8, 8)  # (context_history, context_future)
LOCOMOTION_CPU_TRAIN_STEPS = 3000
# The CPU model: the quickstart's U-Net (experiments/quickstart.py) and K = 20 levels.
CPU_UNET = dict(dim=32, dim_mults=(1, 2, 4), kernel_size=5, conv_impl="auto")
CPU_DIFFUSION_STEPS = 20
# The short-run optimiser: Adam 1e-3 with EMA 0.99 every step from step 200. A run of 1,000 to
# 3,000 steps at the paper's 2e-4 with EMA from step 2,000 would evaluate parameters that barely
# left their initialisation.
CPU_OPTIMIZER = dict(learning_rate=1e-3, ema_decay=0.99, ema_every=1, ema_start=200)
CPU_STEPS_PER_CALL = 50
CPU_LOG_EVERY = 100


class CpuCell(NamedTuple):
    """budget=cpu of one evaluation env: the plan horizon, optimiser steps and the size of the
    generated dataset (0: the dataset as it is, locomotion)."""

    horizon: int
    train_steps: int
    dataset_steps: int
    checkpoint_every: int = 0  # 0: one checkpoint, at the end


def cpu_cell(env_name: str) -> CpuCell:
    """The cpu budget of `env_name`: a Maze2D layout ('maze2d-medium') or a locomotion env or
    dataset ('hopper', 'hopper-medium-replay')."""
    if env_name.startswith("maze2d-"):
        maze = check_choice("maze", env_name[len("maze2d-"):], MAZES)
        return CpuCell(MAZE2D_CPU_HORIZON[maze], MAZE2D_CPU_TRAIN_STEPS[maze],
                       MAZE2D_CPU_DATASET_STEPS[maze])
    check_choice("env", env_name.split("-", 1)[0], LOCOMOTION_ENVS)
    return CpuCell(LOCOMOTION_CPU_HORIZON, LOCOMOTION_CPU_TRAIN_STEPS, 0)


# budget=gpu: the cpu budget's models, plan horizons and datasets with this many times its
# optimiser steps (locomotion 12,000; Maze2D 6,000 / 4,000 / 4,000). Only the run length grows,
# so a table at both budgets shows what more training alone changes; the budget=cpu stack's
# observation loss is still falling at its last step (its metrics.jsonl). (ours)
GPU_STEPS_FACTOR = 4
TABLE_BUDGETS = ("cpu", "gpu")


def table_cell(env_name: str, budget: str = "cpu") -> CpuCell:
    """The cell of `env_name` (as `cpu_cell`) at the table budget 'cpu' or 'gpu'."""
    cell = cpu_cell(env_name)
    if check_choice("budget", budget, TABLE_BUDGETS) == "gpu":
        # A checkpoint at every cpu-cell length: a run cut short resumes from the last one.
        cell = cell._replace(train_steps=cell.train_steps * GPU_STEPS_FACTOR,
                             checkpoint_every=cell.train_steps)
    return cell


def apply_cpu_train(train: ml_collections.ConfigDict, steps: int,
                    checkpoint_every: int = 0) -> None:
    """A table budget's run on a stack `train` section, in place: `steps` steps of
    CPU_OPTIMIZER for every module, a checkpoint every `checkpoint_every` steps (0: one, at the
    end)."""
    train.update(dict(steps=steps, log_every=CPU_LOG_EVERY,
                      checkpoint_every=checkpoint_every or steps,
                      steps_per_call=CPU_STEPS_PER_CALL))
    for role in ("observation", "reward", "action"):
        train[role].update(CPU_OPTIMIZER)


# CPU-sized transformers of every role (locomotion budget=cpu).
LOCOMOTION_CPU_TRANSFORMER = dict(hidden=64, num_heads=2, num_layers=2, num_decoder_layers=2,
                                  ffn_dim=256)
# Replanning from the previous plan re-noised to 4 of the 20 levels: evaluation (1000-step
# episodes, a plan every step) is 5x cheaper in the observation module.
LOCOMOTION_CPU_WARM_START_STEPS = 4


def apply_locomotion_cpu_model(config: ml_collections.ConfigDict,
                               horizon: int = LOCOMOTION_CPU_HORIZON,
                               context: tuple[int, int] = LOCOMOTION_CPU_CONTEXT,
                               steps: int = LOCOMOTION_CPU_TRAIN_STEPS,
                               checkpoint_every: int = 0) -> None:
    """budget=cpu on a paper locomotion `config` (`locomotion_config`), in place: CPU-sized
    modules of every kind and role and the short run (`apply_cpu_train`); the sampler's
    conditioning (guidance weight, temperature) stays the paper's. MLP modules keep the paper's
    2 x 512."""
    stack = config.stack
    for role in ("observation", "reward", "action"):
        stack[role].unet.update(CPU_UNET)
        stack[role].diffusion.update(dict(num_steps=CPU_DIFFUSION_STEPS, ddim_steps=10))
        stack[role].transformer.update(LOCOMOTION_CPU_TRANSFORMER)
    stack.observation.diffusion.warm_start_steps = LOCOMOTION_CPU_WARM_START_STEPS
    stack.update(dict(obs_horizon=horizon, context_history=context[0],
                      context_future=context[1]))
    apply_cpu_train(config.train, steps, checkpoint_every)


# ---------------------------------------------------------------------------------------------
# The config argument: "positional,...,key=value,..."


def cast_like(key: str, text: str, like: Any) -> Any:
    """`text` as the type of `like`, the value it replaces: bool (true / false / 1 / 0), int,
    float; any other type keeps the text. key names the entry in the error of a bad value."""
    if isinstance(like, bool):  # before int: a bool is an int
        lowered = text.lower()
        if lowered not in ("true", "false", "1", "0"):
            raise ValueError(f"{key}: expected true or false, got {text!r}")
        return lowered in ("true", "1")
    for kind, expected in ((int, "an integer"), (float, "a number")):
        if isinstance(like, kind):
            try:
                return kind(text)
            except ValueError:
                raise ValueError(f"{key}: expected {expected}, got {text!r}") from None
    return text


def parse_arg(arg: str, positional: tuple[str, ...], defaults: Mapping[str, Any]) -> dict:
    """Parses a get_config argument such as "hopper-medium,pomdp=true,budget=0.01".

    Items without '=' fill `positional` in order; `key=value` items set any key of `defaults`,
    converted to the type of its default (`cast_like`: bool true/false/1/0, int, float, str).
    Every key of `defaults` not given keeps its default; a positional name without a default is
    required.
    """
    values = dict(defaults)
    items = [item.strip() for item in arg.split(",") if item.strip()] if arg else []
    given_positional = [item for item in items if "=" not in item]
    if len(given_positional) > len(positional):
        raise ValueError(f"config argument {arg!r}: expected at most {len(positional)} positional "
                         f"values {list(positional)}, got {given_positional}")
    for name, text in zip(positional, given_positional):
        values[name] = cast_like(name, text, defaults.get(name, ""))
    for item in items:
        if "=" not in item:
            continue
        key, text = (part.strip() for part in item.split("=", 1))
        if key not in defaults:
            raise ValueError(f"config argument {arg!r}: unknown key {key!r}; known keys: "
                             f"{sorted(defaults)}")
        values[key] = cast_like(key, text, defaults[key])
    missing = [name for name in positional if name not in values]
    if missing:
        raise ValueError(f"config argument {arg!r}: missing {missing} (expected "
                         f"'{','.join(positional)}[,key=value...]')")
    return values


def check_budget(budget: float) -> float:
    if not budget > 0.0:
        raise ValueError(f"budget: expected a number > 0 (1.0 = the paper's run), got {budget}")
    return float(budget)


def paper_budget(text: str) -> float:
    """A stack experiment's budget other than the table budgets ('cpu', 'gpu'): 'paper' -> 1.0;
    a number -> that fraction of the paper's run (checked > 0)."""
    if text == "paper":
        return 1.0
    try:
        return check_budget(float(text))
    except ValueError:
        raise ValueError(f"budget: expected paper, {', '.join(TABLE_BUDGETS)} or a number > 0, "
                         f"got {text!r}") from None


def parse_pomdp(text: str) -> bool | str:
    """The pomdp= argument: true / 1 -> True, false / 0 / '' -> False, else a preset name (checked
    by `pomdp_preset`)."""
    return {"true": True, "1": True, "false": False, "0": False, "": False}.get(text.lower(), text)


def _multiple(value: float, unit: int) -> int:
    """The multiple of `unit` nearest to `value`, at least `unit`."""
    return max(unit, int(round(value / unit)) * unit)


def check_choice(name: str, value: str, choices: tuple[str, ...]) -> str:
    if value not in choices:
        raise ValueError(f"{name}: expected one of {list(choices)}, got {value!r}")
    return value


# ---------------------------------------------------------------------------------------------
# Sections


def unet(dim: int) -> dict:
    """Temporal U-Net: the release's dim_mults (1, 4, 8) and kernel 5 (dim 128 obs, 32 others)."""
    return dict(dim=dim, dim_mults=(1, 4, 8), kernel_size=5, conv_impl="auto")


def diffusion(*, use_guidance: bool, guidance_weight: float = 1.0, temperature: float = 1.0,
              warm_start_steps: int = 0) -> dict:
    """K = 200 cosine-schedule DDPM, epsilon prediction, x0 clipped, condition dropout 0.25."""
    return dict(num_steps=DIFFUSION_STEPS, schedule="cosine", predict_epsilon=True,
                clip_denoised=True, cond_dropout=0.25, use_guidance=use_guidance,
                guidance_weight=guidance_weight, temperature=temperature, sampler="ddpm",
                ddim_steps=20, warm_start_steps=warm_start_steps, step_tables=True,
                loss_discount=1.0)


# Transformer sizes per role (docs/hyperparameters.md): the observation GPT, the reward and action
# encoder-decoders. num_decoder_layers is unused by the GPT.
TRANSFORMER = {
    "observation": dict(hidden=512, num_heads=16, num_layers=4, num_decoder_layers=3,
                        ffn_dim=2048, dropout=0.1),
    "reward": dict(hidden=64, num_heads=1, num_layers=3, num_decoder_layers=3, ffn_dim=128,
                   dropout=0.1),
    "action": dict(hidden=128, num_heads=4, num_layers=3, num_decoder_layers=3, ffn_dim=1024,
                   dropout=0.1),
}
UNET_DIM = {"observation": 128, "reward": 32, "action": 32}
MLP = dict(hidden_sizes=(512, 512), activation="relu")  # the paper's 2 x 512 ReLU


def paper_module(role: str, kind: str, *, pomdp: bool = False, maze: bool = False) -> dict:
    """One module section (all sub-configs filled with the paper's sizes for `role`).

    Observation diffusion: guidance 1.8 / temperature 0.1 (MDP), 2.2 / 0.5 (POMDP); Maze2D
    conditions through the goal embedding plus inpainting, without guidance, at temperature 0.5
    and with warm-started replanning (ours: the paper gives no Maze2D sampler values). Reward and
    action diffusion models are conditioned by inpainting, no guidance, temperature 0.5 (ours).
    """
    check_choice("role", role, ("observation", "reward", "action"))
    if role == "observation" and maze:
        diff = diffusion(use_guidance=False, temperature=0.5,
                         warm_start_steps=MAZE2D_WARM_START_STEPS)
    elif role == "observation":
        setting = "pomdp" if pomdp else "mdp"
        diff = diffusion(use_guidance=True, guidance_weight=GUIDANCE_WEIGHT[setting],
                         temperature=TEMPERATURE[setting])
    else:
        diff = diffusion(use_guidance=False, temperature=0.5)
    return dict(kind=kind, unet=unet(UNET_DIM[role]), diffusion=diff,
                transformer=dict(TRANSFORMER[role]), mlp=dict(MLP), compute_dtype="float32")


def paper_stack(observation: str = "diffusion", reward: str = "transformer",
                action: str = "transformer", *, pomdp: bool = False, maze: str = "",
                use_reward: bool = True, ordering: str = "sra") -> ml_collections.ConfigDict:
    """The `stack` section. Locomotion: return-conditioned, plan of 100 observations with the
    current one inpainted (obs_history 0, as the release), context 50 past + 20 planned steps.
    Maze2D (`maze` set): goal = target (x, y) relabelled from the window end (hindsight),
    inpainted at the plan end with progressive conditioning, horizon 180 / 256 / 300.
    ordering: "sra" (the paper's) or "rsa" (its ordering ablation: rewards planned first)."""
    check_choice("ordering", ordering, ORDERINGS)
    fields = dict(
        observation=paper_module("observation", observation, pomdp=pomdp, maze=bool(maze)),
        reward=paper_module("reward", reward), action=paper_module("action", action),
        use_reward=use_reward, obs_horizon=LOCOMOTION_HORIZON, obs_history=0,
        context_history=CONTEXT_HISTORY, context_future=CONTEXT_FUTURE, replan_every=1,
        goal_kind="return", goal_obs_dims=(), goal_inpaint=False, progressive_goal_rate=0.0,
        ordering=ordering)
    if maze:
        check_choice("maze", maze, MAZES)
        fields.update(obs_horizon=MAZE2D_HORIZON[maze], goal_kind="hindsight",
                      goal_obs_dims=(0, 1), goal_inpaint=observation == "diffusion",
                      progressive_goal_rate=PROGRESSIVE_GOAL_RATE if observation == "diffusion"
                      else 0.0)
    return ml_collections.ConfigDict(fields)


def paper_train(budget: float = 1.0) -> ml_collections.ConfigDict:
    """The `train` section: Adam, batch 32, 2e6 steps x budget, EMA 0.995 every 10 steps."""
    budget = check_budget(budget)
    raw = max(1, int(round(PAPER_TRAIN_STEPS * budget)))
    per_call = min(STEPS_PER_CALL, raw)
    steps = _multiple(raw, per_call)

    def optimizer(role: str) -> dict:
        return dict(learning_rate=LEARNING_RATE[role], adam_eps=1e-8, grad_clip=0.0,
                    ema_decay=0.995, ema_every=10, ema_start=int(round(EMA_START * budget)),
                    warmup_steps=0, cosine_decay_steps=0, final_lr_fraction=0.1)

    return ml_collections.ConfigDict(dict(
        steps=steps, batch_size=BATCH_SIZE, observation=optimizer("observation"),
        reward=optimizer("reward"), action=optimizer("action"),
        log_every=_multiple(min(LOG_EVERY, steps / 20), per_call),
        checkpoint_every=_multiple(min(CHECKPOINT_EVERY * budget, steps), per_call),
        steps_per_call=per_call, parallelism="data"))


def paper_eval(target_return: float = 0.0, from_data: bool = False
               ) -> ml_collections.ConfigDict:
    """15 episodes at the env's episode length, EMA parameters, seeds apart from training's;
    from_data: the target return is the TARGET_START_QUANTILE of the data's start returns
    (TARGET_RETURN_CHOICES)."""
    return ml_collections.ConfigDict(dict(
        num_episodes=EVAL_EPISODES, target_return=target_return,
        target_return_from_data=from_data, target_return_quantile=TARGET_START_QUANTILE,
        max_steps=0, backend="auto", use_ema=True, seed=1000, save_trajectories=8))


def _data(name: str, *, returns_scale: float, reward_scale: float, num_steps: int = 0
          ) -> ml_collections.ConfigDict:
    return ml_collections.ConfigDict(dict(
        name=name, path="", data_dir="", num_steps=num_steps, generate=True, normalizer="cdf",
        gamma=0.99, returns_scale=returns_scale, reward_scale=reward_scale, val_fraction=0.0,
        split_seed=0))


def _env(name: str, *, pomdp: str = "", multi_goal: bool = False, reward: str = "",
         action_transform: str = "") -> ml_collections.ConfigDict:
    return ml_collections.ConfigDict(dict(name=name, pomdp=pomdp, multi_goal=multi_goal,
                                          reward=reward, action_transform=action_transform))


def _experiment(data, stack, train, env, eval_) -> ml_collections.ConfigDict:
    config = ml_collections.ConfigDict()
    config.seed = 0
    config.data, config.stack, config.train = data, stack, train
    config.env, config.eval = env, eval_
    return config


def pomdp_preset(pomdp: bool | str) -> str:
    """False / '' -> '' (MDP); True -> the main tables' 'last2_velocity'; a preset name as is."""
    if pomdp is True:
        return DEFAULT_POMDP
    if pomdp is False or pomdp == "":
        return ""
    from dstacks_jax.envs import POMDP_PRESETS

    return check_choice("pomdp", pomdp, POMDP_PRESETS)


def locomotion_config(env: str, dataset: str, pomdp: bool | str = False, budget: float = 1.0, *,
                      observation: str = "diffusion", reward: str = "transformer",
                      action: str = "transformer", use_reward: bool = True,
                      ordering: str = "sra", target: str = "data") -> ml_collections.ConfigDict:
    """D4RL locomotion (hopper / walker2d / halfcheetah x medium / medium-replay / medium-expert),
    MDP or POMDP (`pomdp`: True for the main tables' occlusion, or a POMDP_PRESETS name).

    data.name is '<env>-<dataset>'; the registry reports how to get a missing file, and
    --config.data.path=FILE.hdf5 takes a D4RL file. A POMDP run sets env.pomdp; the experiment
    path drops the same dims from a full-size dataset. ordering: as `paper_stack`. target: the
    test-time target return, "data" (the default) or "paper" (TARGET_RETURN_CHOICES).
    """
    check_choice("env", env, LOCOMOTION_ENVS)
    check_choice("dataset", dataset, LOCOMOTION_DATASETS)
    check_choice("target", target, TARGET_RETURN_CHOICES)
    occlusion = pomdp_preset(pomdp)
    return _experiment(
        data=_data(f"{env}-{dataset}", returns_scale=RETURNS_SCALE[env],
                   reward_scale=LOCOMOTION_REWARD_SCALE),
        stack=paper_stack(observation, reward, action, pomdp=bool(occlusion),
                          use_reward=use_reward, ordering=ordering),
        train=paper_train(budget), env=_env(env, pomdp=occlusion),
        eval_=(paper_eval(from_data=True) if target == "data"
               else paper_eval(TARGET_RETURN[(env, dataset)])))


def split_dataset_name(name: str) -> tuple[str, str]:
    """'walker2d-medium-replay' -> ('walker2d', 'medium-replay'), with checks."""
    env, _, dataset = name.partition("-")
    if env not in LOCOMOTION_ENVS or dataset not in LOCOMOTION_DATASETS:
        known = [f"{e}-{d}" for e in LOCOMOTION_ENVS for d in LOCOMOTION_DATASETS]
        raise ValueError(f"dataset: expected one of {known}, got {name!r}")
    return env, dataset


def maze2d_config(maze: str, multi_goal: bool = False, budget: float = 1.0, *,
                  reward: str = "", action_transform: str = "") -> ml_collections.ConfigDict:
    """Maze2D (umaze / medium / large), single goal (the fixed D4RL target) or multi goal (a goal
    drawn at reset). The dataset (D4RL's scripted controller, sparse reward) is generated on first
    use at D4RL's size x budget (at least MIN_MAZE2D_STEPS). `reward` / `action_transform` pick an
    evaluation-env variant (the compositional experiments)."""
    check_choice("maze", maze, MAZES)
    budget = check_budget(budget)
    name = f"maze2d-{maze}"
    num_steps = 0 if budget == 1.0 else max(MIN_MAZE2D_STEPS,
                                           int(round(MAZE2D_DATASET_STEPS[maze] * budget)))
    return _experiment(
        data=_data(name, returns_scale=1.0, reward_scale=1.0, num_steps=num_steps),
        stack=paper_stack("diffusion", "transformer", "transformer", maze=maze),
        train=paper_train(budget),
        env=_env(name, multi_goal=multi_goal, reward=reward, action_transform=action_transform),
        eval_=paper_eval(0.0))
