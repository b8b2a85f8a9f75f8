"""The paper's experiment files (experiments/*.py): every config builds, parses and validates at
the paper's sizes, carries the paper's hyper-parameters, and trains one step at tiny sizes.

What runs where (compile time dominates on the CPU):
- Parse checks, for EVERY argument of every file (18 locomotion and the ordering ablation,
  6 Maze2D, the 18 arch-grid combinations, 6 compositional, ablation variants): get_config(arg)
  builds, parse_experiment accepts it, and build_stack_config validates the full-size stack
  against a synthetic dataset of the env's sizes (hopper 11 / 3, walker2d and halfcheetah 17 / 6,
  POMDP 2 dims fewer, Maze2D 4 / 2 with goals).
- One training step, for a representative subset (ONE_STEP_CASES: at least one config per file;
  together they cover every module kind in every role, MDP and POMDP, return and goal
  conditioning, use_reward on and off, both orderings): the config is shrunk in the test (U-Net
  width, denoising steps, transformer / MLP sizes, horizon and context, batch), the synthetic
  dataset goes through the experiment path (POMDP occlusion, normalisers, windows), and one fused
  train step must give finite losses and move every module's parameters. Steps are compiled once
  per distinct shrunk (StackConfig, TrainConfig) and shared (module-scoped cache): the
  compositional case shrinks to the Maze2D stack (its env variant only matters at evaluation), so
  it reuses that step (asserted). Six compilations in all; every other argument is parse-checked
  only.
"""

from __future__ import annotations

import copy
import pathlib
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dstacks_jax.baselines.runner import parse_baseline
from dstacks_jax.experiment.datasets import occlude_for_env, prepare_datasets
from dstacks_jax.experiment.spec import build_stack_config, load_experiment_module, parse_experiment
from dstacks_jax.stack import DecisionStack
from dstacks_jax.testing import synthetic_episodes
from dstacks_jax.train import init_train_state, make_train_step

EXPERIMENTS = pathlib.Path(__file__).resolve().parents[1] / "experiments"
ENV_SIZES = {"hopper": (11, 3), "walker2d": (17, 6), "halfcheetah": (17, 6),
             "maze2d-umaze": (4, 2), "maze2d-medium": (4, 2), "maze2d-large": (4, 2)}
ROLES = ("observation", "reward", "action")


def load(name: str):
    return load_experiment_module(str(EXPERIMENTS / f"{name}.py"))


LOCOMOTION = [f"{e}-{d}" for e in ("hopper", "walker2d", "halfcheetah")
              for d in ("medium", "medium-replay", "medium-expert")]
ALL_CASES = (
    [("locomotion", name) for name in LOCOMOTION]
    + [("locomotion", f"{name},pomdp=true") for name in LOCOMOTION]
    + [("locomotion", f"hopper-medium-expert,pomdp={p}")
       for p in ("first2_velocity", "middle2_velocity", "first2_position")]
    + [("maze2d", f"{m},multi_goal={g}") for m in ("umaze", "medium", "large")
       for g in ("false", "true")]
    + [("arch_grid", c) for c in load("arch_grid").combinations()]
    + [("arch_grid", f"{c},budget=cpu") for c in load("arch_grid").combinations()]
    + [("reward_ablation", f"{d},use_reward={u},pomdp={p}")
       for d in ("hopper-medium", "walker2d-medium", "halfcheetah-medium")
       for u in ("true", "false") for p in ("false", "true")]
    + [("reward_ablation", f"hopper-medium,pomdp=true,observation={o},action={a}")
       for o in ("diffusion", "transformer") for a in ("diffusion", "mlp")]
    + [("compositional", c) for c in load("compositional").combinations()]
    + [("maze2d", f"{m},budget=cpu") for m in ("umaze", "medium", "large")]
    + [("maze2d", "medium,multi_goal=true,budget=cpu")]
    + [("locomotion", f"{name},budget=cpu") for name in LOCOMOTION]
    + [("locomotion", "hopper-medium,pomdp=true,budget=cpu")]
    + [("locomotion", f"halfcheetah-medium-replay,ordering={o}{b}")
       for o in ("sra", "rsa") for b in ("", ",budget=cpu")]
    + [("quickstart", None)]
)
ONE_STEP_CASES = [
    # (file, argument): what it adds to the coverage
    ("locomotion", "halfcheetah-medium-expert,pomdp=true"),  # return goal, POMDP 17 -> 15 dims
    ("maze2d", "umaze,multi_goal=true"),                     # (x, y) goals, inpainting
    ("compositional", "reflect_x,dense"),                    # shrinks to the maze2d stack: shared
    ("arch_grid", "diffusion,diffusion,transformer"),        # diffusion reward
    ("arch_grid", "diffusion,mlp,diffusion"),                # MLP reward, diffusion action
    ("reward_ablation",                                      # GPT obs, MLP action, no rewards
     "hopper-medium,use_reward=false,pomdp=true,observation=transformer,action=mlp"),
    ("locomotion", "halfcheetah-medium-replay,ordering=rsa"),  # rewards planned first
]
# Cases whose shrunk stack equals an earlier case's: they reuse its compiled step.
SHARED_STEP = {("compositional", "reflect_x,dense"): ("maze2d", "umaze,multi_goal=true")}


def get_config(name: str, arg: str | None):
    module = load(name)
    return module.get_config() if arg is None else module.get_config(arg)


def episodes_for(experiment, seed: int = 0, num_episodes: int = 6, length: int = 20):
    """Synthetic episodes with the (full, un-occluded) sizes of the experiment's env."""
    env = experiment.env.name or experiment.data.name.split("-")[0]
    obs_dim, act_dim = ENV_SIZES[env]
    goal_dim = 2 if env.startswith("maze2d") else 0
    return synthetic_episodes(num_episodes, length, obs_dim, act_dim, goal_dim, seed)


@pytest.mark.parametrize("name,arg", ALL_CASES, ids=lambda v: str(v))
def test_config_parses_and_validates_at_paper_sizes(name, arg):
    experiment, stack_fields = parse_experiment(get_config(name, arg))
    episodes = occlude_for_env(episodes_for(experiment), experiment)
    stack_config = build_stack_config(stack_fields, episodes)  # validate_stack at full sizes
    if experiment.env.pomdp:
        full_dim = ENV_SIZES[experiment.env.name][0]
        assert stack_config.obs_dim == full_dim - 2
    assert stack_config.act_dim == ENV_SIZES[experiment.env.name or "maze2d-umaze"][1]


def test_arch_grid_has_18_distinct_stacks():
    kinds = set()
    for arg in load("arch_grid").combinations():
        _, stack = parse_experiment(get_config("arch_grid", arg))
        kinds.add(tuple(stack[role]["kind"] for role in ROLES))
    assert len(kinds) == 18


def test_arch_grid_cpu_budget_is_the_locomotion_cpu_cell_with_its_module_kinds():
    # The paper's kinds at budget=cpu are the POMDP table's hopper-medium stack, exactly.
    assert get_config("arch_grid", "diffusion,transformer,transformer,budget=cpu").to_dict() == \
        get_config("locomotion", "hopper-medium,pomdp=true,budget=cpu").to_dict()
    config = get_config("arch_grid", "transformer,mlp,diffusion,budget=cpu")
    assert [config.stack[role].kind for role in ROLES] == ["transformer", "mlp", "diffusion"]
    assert config.stack.observation.transformer.hidden == 64
    assert config.stack.action.unet.dim == 32 and config.stack.action.diffusion.num_steps == 20
    assert config.train.steps == 3000 and config.stack.obs_horizon == 32
    assert get_config("arch_grid", "transformer,mlp,diffusion").train.steps == 2_000_000


def test_locomotion_paper_values():
    experiment, stack = parse_experiment(get_config("locomotion", "walker2d-medium-replay"))
    assert (experiment.data.name, experiment.env.name, experiment.env.pomdp) == (
        "walker2d-medium-replay", "walker2d", "")
    assert experiment.data.returns_scale == 550.0
    assert experiment.eval.target_return_from_data and experiment.eval.target_return == 0.0
    assert experiment.eval.target_return_quantile == 0.9
    paper, _ = parse_experiment(get_config("locomotion", "walker2d-medium-replay,target=paper"))
    assert not paper.eval.target_return_from_data and paper.eval.target_return == 0.65
    assert experiment.train.steps == 2_000_000 and experiment.train.batch_size == 32
    assert experiment.train.observation.ema_decay == 0.995
    assert experiment.train.observation.ema_every == 10
    assert stack["obs_horizon"] == 100
    assert (stack["context_history"], stack["context_future"]) == (50, 20)
    obs = stack["observation"]
    assert obs["unet"]["dim"] == 128 and tuple(obs["unet"]["dim_mults"]) == (1, 4, 8)
    assert obs["diffusion"]["num_steps"] == 200
    assert (obs["diffusion"]["guidance_weight"], obs["diffusion"]["temperature"]) == (1.8, 0.1)
    pomdp, stack = parse_experiment(get_config("locomotion", "halfcheetah-medium,pomdp=true"))
    assert pomdp.env.pomdp == "last2_velocity" and pomdp.data.returns_scale == 1200.0
    assert (stack["observation"]["diffusion"]["guidance_weight"],
            stack["observation"]["diffusion"]["temperature"]) == (2.2, 0.5)


def test_maze2d_horizons_and_goals():
    for maze, horizon in (("umaze", 180), ("medium", 256), ("large", 300)):
        experiment, stack = parse_experiment(get_config("maze2d", f"{maze},multi_goal=true"))
        assert stack["obs_horizon"] == horizon and experiment.env.multi_goal
        assert stack["goal_kind"] == "hindsight" and stack["goal_inpaint"]
        assert tuple(stack["goal_obs_dims"]) == (0, 1)
    single, _ = parse_experiment(get_config("maze2d", "umaze"))
    assert not single.env.multi_goal and single.data.num_steps == 0  # D4RL's size


@pytest.mark.parametrize("budget", ["", ",budget=cpu"])
def test_ordering_switch_changes_only_the_stack_ordering(budget):
    base = "halfcheetah-medium-replay" + budget
    default = get_config("locomotion", base)
    sra = get_config("locomotion", base + ",ordering=sra")
    rsa = get_config("locomotion", base + ",ordering=rsa")
    assert default.to_dict() == sra.to_dict() and sra.stack.ordering == "sra"
    assert rsa.stack.ordering == "rsa"
    rsa.stack.ordering = "sra"
    assert rsa.to_dict() == sra.to_dict()
    experiment, _ = parse_experiment(get_config("locomotion", base + ",ordering=rsa"))
    assert experiment.eval.target_return_from_data  # the data's target, as the S, R, A run
    experiment, _ = parse_experiment(get_config("locomotion", base + ",ordering=rsa,target=paper"))
    assert experiment.eval.target_return == 0.4  # the paper's target of the dataset


def test_ablation_and_compositional_switches():
    without, stack = parse_experiment(get_config("reward_ablation", "hopper-medium"))
    assert stack["use_reward"] is False and stack["action"]["kind"] == "transformer"
    _, stack = parse_experiment(get_config("reward_ablation", "hopper-medium,use_reward=true"))
    assert stack["use_reward"] is True
    dense, _ = parse_experiment(get_config("compositional", "rotate30,dense"))
    assert (dense.env.action_transform, dense.env.reward) == ("rotate30", "dense")
    assert dense.data.path.endswith("maze2d-umaze-dense.hdf5")
    sparse, _ = parse_experiment(get_config("compositional", "unscaled,sparse"))
    assert (sparse.env.action_transform, sparse.env.reward, sparse.data.path) == ("", "sparse", "")


@pytest.mark.parametrize("budget", [1.0, 0.05, 0.01, 1e-4, 1e-6])
def test_budget_scales_training_and_stays_valid(budget):
    experiment, _ = parse_experiment(get_config("locomotion", f"hopper-medium,budget={budget}"))
    train = experiment.train
    expected = max(1, round(2_000_000 * budget))
    assert abs(train.steps - expected) <= train.steps_per_call / 2
    for value in (train.steps, train.log_every, train.checkpoint_every):
        assert value % train.steps_per_call == 0 and value >= train.steps_per_call
    assert train.checkpoint_every <= train.steps
    maze, _ = parse_experiment(get_config("maze2d", f"medium,budget={budget}"))
    assert maze.train.steps == train.steps
    assert maze.data.num_steps == (0 if budget == 1.0 else max(20_000, round(2e6 * budget)))


def test_named_budgets():
    """budget=paper is the default (1.0); budget=cpu keeps the experiment (data, env, goal and
    return conditioning, guidance) at the CPU model size and run length of the file."""
    maze2d, locomotion = load("maze2d"), load("locomotion")
    for name, arg in [("maze2d", "medium"), ("locomotion", "hopper-medium,pomdp=true")]:
        default, _ = parse_experiment(get_config(name, arg))
        paper, _ = parse_experiment(get_config(name, f"{arg},budget=paper"))
        assert default == paper and default.train.steps == 2_000_000
    for maze in ("umaze", "medium", "large"):
        cpu, fields = parse_experiment(get_config("maze2d", f"{maze},budget=cpu"))
        paper, paper_fields = parse_experiment(get_config("maze2d", maze))
        assert cpu.train.steps == maze2d.CPU_TRAIN_STEPS[maze]
        assert cpu.data.num_steps == maze2d.CPU_DATASET_STEPS[maze]
        assert fields["obs_horizon"] == maze2d.CPU_HORIZON[maze]
        assert fields["observation"]["unet"]["dim"] == 32
        assert (cpu.env, cpu.eval, cpu.data.name) == (paper.env, paper.eval, paper.data.name)
        assert fields["goal_kind"] == paper_fields["goal_kind"] == "hindsight"
    cpu, fields = parse_experiment(get_config("locomotion",
                                              "walker2d-medium,pomdp=true,budget=cpu"))
    paper, paper_fields = parse_experiment(get_config("locomotion", "walker2d-medium,pomdp=true"))
    assert cpu.train.steps == locomotion.CPU_TRAIN_STEPS and cpu.eval == paper.eval
    assert fields["obs_horizon"] == locomotion.CPU_HORIZON
    assert fields["observation"]["diffusion"]["guidance_weight"] == 2.2 == \
        paper_fields["observation"]["diffusion"]["guidance_weight"]
    assert cpu.env.pomdp == "last2_velocity"


@pytest.mark.parametrize("name,arg", [
    ("maze2d", "umaze"), ("maze2d", "medium"), ("maze2d", "large,multi_goal=true"),
    ("locomotion", "walker2d-medium,pomdp=true"), ("locomotion", "hopper-medium,ordering=rsa"),
    ("arch_grid", "transformer,mlp,diffusion")])
def test_gpu_budget_is_the_cpu_budget_trained_longer(name, arg):
    """budget=gpu changes only the run length: GPU_STEPS_FACTOR x the cpu cell's optimiser steps,
    with a checkpoint at every cpu-cell length so that a cut run resumes."""
    from dstacks_jax import paper_recipes

    cpu = get_config(name, f"{arg},budget=cpu").to_dict()
    gpu = get_config(name, f"{arg},budget=gpu").to_dict()
    assert gpu["train"]["steps"] == paper_recipes.GPU_STEPS_FACTOR * cpu["train"]["steps"] == \
        4 * cpu["train"]["steps"]
    assert gpu["train"]["checkpoint_every"] == cpu["train"]["steps"] == \
        cpu["train"]["checkpoint_every"]
    for config in (cpu, gpu):
        del config["train"]["steps"], config["train"]["checkpoint_every"]
    assert gpu == cpu
    parse_experiment(get_config(name, f"{arg},budget=gpu"))  # a valid experiment


@pytest.mark.parametrize("name,arg,needle", [
    ("locomotion", "hopper-easy", "dataset"),
    ("locomotion", "hopper-medium,budget=0", "budget"),
    ("locomotion", "hopper-medium,budget=abc", "budget"),
    ("maze2d", "umaze,budget=tpu", "budget"),
    ("locomotion", "hopper-medium,pomdp=last3", "pomdp"),
    ("locomotion", "hopper-medium,stepz=3", "stepz"),
    ("locomotion", "halfcheetah-medium-replay,ordering=ars", "ordering"),
    ("maze2d", "tiny", "maze"),
    ("maze2d", "umaze,multi_goal=maybe", "multi_goal"),
    ("arch_grid", "diffusion,transformer,gan", "action"),
    ("arch_grid", "mlp,transformer,mlp", "observation"),
    ("arch_grid", "diffusion,transformer,mlp,mlp", "positional"),
    ("arch_grid", "diffusion,transformer,mlp,budget=tpu", "budget"),
    ("compositional", "rotate45,dense", "action"),
    ("compositional", "reflect_x,shaped", "reward"),
])
def test_bad_arguments_name_the_offending_value(name, arg, needle):
    with pytest.raises(ValueError, match=needle):
        get_config(name, arg)


def test_argument_values_take_their_defaults_types():
    from dstacks_jax.paper_recipes import cast_like, parse_arg

    args = parse_arg("a,flag=1,rate=0.5,count=3", ("name",),
                     {"flag": False, "rate": 1.0, "count": 2, "label": "x"})
    assert args == {"name": "a", "flag": True, "rate": 0.5, "count": 3, "label": "x"}
    assert isinstance(args["count"], int) and cast_like("k", "text", (1, 2)) == "text"
    for text, like, needle in (("1.5", 4, "k: expected an integer"),
                               ("yes", True, "k: expected true or false"),
                               ("fast", 0.1, "k: expected a number")):
        with pytest.raises(ValueError, match=needle):
            cast_like("k", text, like)


def shrink(config):
    """The same experiment at tiny sizes (the files keep the paper's sizes)."""
    config = copy.deepcopy(config)
    for role in ROLES:
        module = config.stack[role]
        module.unet.dim, module.unet.dim_mults, module.unet.kernel_size = 8, (1,), 3
        module.diffusion.num_steps, module.diffusion.ddim_steps = 4, 2
        module.diffusion.warm_start_steps = min(module.diffusion.warm_start_steps, 2)
        module.transformer.update(dict(hidden=16, num_heads=2, num_layers=1,
                                       num_decoder_layers=1, ffn_dim=32))
        module.mlp.hidden_sizes = (16,)
    config.stack.update(dict(obs_horizon=8, context_history=3, context_future=2))
    config.train.update(dict(steps=1, steps_per_call=1, batch_size=4, log_every=1,
                             checkpoint_every=1))
    return config


@pytest.fixture(scope="module")
def compiled_steps() -> dict:
    """(shrunk StackConfig, TrainConfig) -> (stack, jitted train step, host initial state)."""
    return {}


@pytest.mark.slow
@pytest.mark.parametrize("name,arg", ONE_STEP_CASES, ids=lambda v: str(v))
def test_one_training_step_at_tiny_sizes(name, arg, key, compiled_steps):
    experiment, stack_fields = parse_experiment(shrink(get_config(name, arg)))
    episodes = occlude_for_env(episodes_for(experiment), experiment)
    stack_config = build_stack_config(stack_fields, episodes)
    if (name, arg) in SHARED_STEP:  # the sharing is real: the shrunk stacks are equal
        other = shrink(get_config(*SHARED_STEP[name, arg]))
        other_experiment, other_fields = parse_experiment(other)
        assert build_stack_config(other_fields, episodes) == stack_config
        assert other_experiment.train == experiment.train
    train_data, _ = prepare_datasets(experiment, stack_config, episodes)
    cache_key = (stack_config, experiment.train)
    if cache_key not in compiled_steps:
        stack = DecisionStack(stack_config, train_data.normalizers)
        # Host copy of the initial state: initialising compiles too, and the step donates it.
        initial = jax.tree_util.tree_map(np.asarray, init_train_state(stack, experiment.train, key))
        compiled_steps[cache_key] = (stack, make_train_step(stack, experiment.train), initial)
    stack, step, initial = compiled_steps[cache_key]
    state = jax.tree_util.tree_map(jnp.asarray, initial)
    roles = set(state.modules)  # no reward module when stack.use_reward is off
    assert roles == (set(ROLES) if stack_config.use_reward else {"observation", "action"})
    before = jax.tree_util.tree_map(np.asarray, {r: state.modules[r].params for r in roles})
    state, metrics = step(state, train_data)
    for role in roles:
        assert np.isfinite(float(metrics[role]["loss"])), role
        moved = [not np.array_equal(a, np.asarray(b)) for a, b in zip(
            jax.tree_util.tree_leaves(before[role]),
            jax.tree_util.tree_leaves(state.modules[role].params), strict=True)]
        assert any(moved), f"{role} parameters did not change"


def readme_commands() -> list[tuple[str, str | None]]:
    """(file, argument) of every literal `--config experiments/<file>.py[:arg]` in the README
    (shell loops with $variables are covered by ALL_CASES)."""
    text = (EXPERIMENTS / "README.md").read_text()
    found = re.findall(r"--config experiments/(\w+)\.py(?::([^\s`]+))?", text)
    return [(name, arg or None) for name, arg in found if "$" not in (arg or "")]


def test_readme_lists_every_file_and_its_commands_parse():
    commands = readme_commands()
    files = {name for name, _ in commands}
    assert {"locomotion", "maze2d", "arch_grid", "reward_ablation", "compositional",
            "baselines"} <= files
    assert len(commands) >= 40
    for name, arg in commands:
        if name == "baselines":  # a baseline method, not a stack: its own parser
            parse_baseline(get_config(name, arg))
        else:
            parse_experiment(get_config(name, arg))
