"""The paper's baselines on the stack's datasets: BC, Decision Transformer, IQL, CQL (and
Decision Diffuser / Diffuser where their modules are installed), one method per run.

    dstacks run --config experiments/baselines.py:iql,hopper-medium
    dstacks run --config experiments/baselines.py:dt,walker2d-medium-replay,pomdp=true
    dstacks run --config experiments/baselines.py:cql,maze2d-umaze,budget=0.1
    dstacks run --config experiments/baselines.py:dd,maze2d-medium,budget=cpu --config.seed=1
    dstacks run --config experiments/baselines.py:bc,maze2d-umaze,budget=smoke

Argument: '<method>,<dataset>[,pomdp=false|true|<preset>][,budget=1.0|<fraction>|cpu|gpu|smoke]'.
  method: bc | dt | iql | cql | dd | diffuser (a method whose module is absent is reported as
    not registered).
  dataset: hopper / walker2d / halfcheetah x medium / medium-replay / medium-expert, or
    maze2d-umaze / maze2d-medium / maze2d-large.
  pomdp: as experiments/locomotion.py (true: the last two velocity dims hidden; the training
    data is occluded the same way).
  budget:
    a number: a fraction of the method paper's optimiser steps (networks unchanged; for Maze2D
      the generated dataset shrinks too, as the stack's budget runs).
    cpu: the table budget. A table compares every method at the same training budget (steps
      and model-size class), so a baseline at budget=cpu trains as the stack's budget=cpu cell
      of the same dataset (experiments/maze2d.py, experiments/locomotion.py; the numbers are
      read from dstacks_jax/paper_recipes.py, not repeated): the cell's optimiser steps
      (Maze2D umaze 1,500, medium / large 1,000; locomotion 3,000) on the same data (Maze2D:
      the same generated file of 100k / 200k / 400k steps; locomotion: the whole dataset) and
      the same evaluation (15 episodes per seed). Dd and diffuser take the stack's CPU U-Net
      (dim 32 x (1, 2, 4), kernel 5), K = 20 levels, its plan horizon of the dataset (Maze2D
      128 / 192 / 256, locomotion 32) and its short-run optimiser (Adam 1e-3, EMA 0.99 every
      step from step 200: their papers' 2e-4 with EMA from step 2,000 would not leave the
      initialisation in 1,000 - 3,000 steps); their other choices stay their papers'. Bc, dt,
      iql and cql keep their papers' networks, which are smaller than the stack's CPU model
      (the same size class), for the same number of steps; DT's warmup keeps its paper share
      of the run (10%). Details: dstacks_jax/baselines/recipes.py. Measured training speed
      on hopper-medium at budget=cpu on the 2-core CPU, sharing it with one other job
      (results/reproduction/runs/locomotion-mdp/hopper-medium/*/seed_*/metrics.jsonl): BC
      about 400-800 steps/s, IQL 70-80, CQL about 3 (its logsumexp evaluates both critics on
      10 sampled actions x 3 sources per state), DT about 1.7 (64 windows of 60 tokens, width
      128: about 14 GFLOP a step, more than its parameter count suggests), so a 3-seed CQL
      cell takes about an hour and a DT cell about 1.5 hours there.
    gpu: the larger table budget, as cpu with the stack's budget=gpu cell: the same networks
      and data, paper_recipes.GPU_STEPS_FACTOR (4) times the optimiser steps.
    smoke: tiny networks and a few hundred to a few thousand steps (recipes.SMOKE) on a
      100k-step Maze2D dataset: a pipeline check, not for scores.

Hyper-parameters: dstacks_jax/baselines/recipes.py (each method's paper, with the choices made
for our datasets). Data, env, evaluation seeds and episode count are the stack's
(dstacks_jax/paper_recipes.py), so a baseline and the stack are scored alike; observations are
normalised by mean / std for DT, IQL and CQL (DT's recipe), by the stack's CDF normaliser for
BC (its actions are regressed in the normalised [-1, 1] box).
"""

import dataclasses

import ml_collections

from dstacks_jax import paper_recipes
from dstacks_jax.baselines import get_method, recipes
from dstacks_jax.configs import DataConfig, EnvConfig, to_dict

LOCOMOTION_DATASETS = tuple(f"{e}-{d}" for e in paper_recipes.LOCOMOTION_ENVS
                            for d in paper_recipes.LOCOMOTION_DATASETS)
MAZE2D_DATASETS = tuple(f"maze2d-{m}" for m in paper_recipes.MAZES)


def get_config(arg: str = "bc,maze2d-umaze") -> ml_collections.ConfigDict:
    args = paper_recipes.parse_arg(arg, ("method", "dataset"),
                                   {"pomdp": "false", "budget": "1.0"})
    method, dataset = args["method"], args["dataset"]
    budget = recipes.check_budget(args["budget"].lower())
    spec = get_method(method)  # ConfigError "method 'dd' is not registered" when absent
    if dataset in MAZE2D_DATASETS:
        data, env_name, pomdp = _maze_data(dataset, budget), dataset, ""
    elif dataset in LOCOMOTION_DATASETS:
        env_name, _ = paper_recipes.split_dataset_name(dataset)
        data = _data(dataset, returns_scale=paper_recipes.RETURNS_SCALE[env_name],
                     reward_scale=paper_recipes.LOCOMOTION_REWARD_SCALE)
        pomdp = paper_recipes.pomdp_preset(paper_recipes.parse_pomdp(args["pomdp"]))
    else:
        raise ValueError(f"dataset: expected one of {list(LOCOMOTION_DATASETS + MAZE2D_DATASETS)}"
                         f", got {dataset!r}")
    steps = recipes.train_steps(method, budget, env_name)
    data.normalizer = "cdf" if method == "bc" else "gaussian"
    values = recipes.method_config(method, env_name, budget)
    if "decay_steps" in {f.name for f in dataclasses.fields(spec.config_type)}:
        values["decay_steps"] = steps  # IQL's actor learning-rate cosine runs over the whole run
    per_call = values["steps_per_call"]

    config = ml_collections.ConfigDict()
    config.seed = 0
    config.method = method
    # asdict, not to_dict: tuples stay tuples, so --config.method_config.hidden_sizes='(64, 64)'
    # can override them.
    config.method_config = ml_collections.ConfigDict(
        dataclasses.asdict(spec.config_type(**values)))
    config.data = data
    config.train = ml_collections.ConfigDict(dict(
        steps=steps, log_every=_multiple(min(paper_recipes.LOG_EVERY, steps / 20), per_call),
        checkpoint_every=_multiple(min(paper_recipes.CHECKPOINT_EVERY, steps), per_call)))
    config.env = ml_collections.ConfigDict(to_dict(EnvConfig(name=env_name, pomdp=pomdp)))
    config.eval = paper_recipes.paper_eval(0.0)
    return config


def _maze_data(dataset: str, budget: str) -> ml_collections.ConfigDict:
    maze = dataset.split("-", 1)[1]
    if budget == "smoke":
        num_steps = recipes.SMOKE_MAZE2D_DATASET_STEPS
    elif budget in paper_recipes.TABLE_BUDGETS:  # the stack's cell's file (experiments/maze2d.py)
        num_steps = paper_recipes.table_cell(dataset, budget).dataset_steps
    else:
        fraction = paper_recipes.check_budget(float(budget))
        full = paper_recipes.MAZE2D_DATASET_STEPS[maze]
        num_steps = 0 if fraction == 1.0 else max(paper_recipes.MIN_MAZE2D_STEPS,
                                                  int(round(full * fraction)))
    return _data(dataset, returns_scale=1.0, reward_scale=1.0, num_steps=num_steps)


def _data(name: str, **fields) -> ml_collections.ConfigDict:
    """The data section: the stack's (DataConfig defaults: gamma 0.99, no validation split)."""
    return ml_collections.ConfigDict(to_dict(DataConfig(name=name, **fields)))


def _multiple(value: float, unit: int) -> int:
    return max(unit, int(round(value / unit)) * unit)
