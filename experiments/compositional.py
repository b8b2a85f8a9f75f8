"""Compositional variants: maze2d-umaze with the action (force) space unscaled / reflected across
the x axis / rotated 30 degrees, x a dense or sparse reward (the paper's Table 7).

    dstacks run --config experiments/compositional.py:unscaled,sparse
    dstacks run --config experiments/compositional.py:reflect_x,sparse
    dstacks run --config experiments/compositional.py:rotate30,sparse,budget=0.01
    dstacks run --config experiments/compositional.py:rotate30,dense     # needs the dense dataset:

    dstacks datagen --config experiments/datagen/maze2d_umaze.py --config.reward_type=dense \
        --config.output=${DSTACKS_DATA:-~/.dstacks/data}/maze2d-umaze-dense.hdf5

Argument: '<action>,<reward>[,budget=1.0]', action in {unscaled, reflect_x, rotate30}, reward in
{sparse, dense}. budget scales train.steps (2e6 at 1.0) and the log / checkpoint / EMA-start steps
(and, for the sparse dataset generated on first use, its size).

Everything else is experiments/maze2d.py:umaze (single goal); the evaluation env applies the
action transform and reward (env.action_transform, env.reward). Sparse variants train on the
registry's maze2d-umaze dataset; dense variants read data.path = <data dir>/maze2d-umaze-dense.hdf5
(the command above writes it; a missing file fails with its path). The paper shares one
observation model across the six variants and each reward model across the three action spaces:
train those once and combine modules with dstacks_jax.checkpoints.load_stack_from_modules.
"""

import importlib.util
import os
import pathlib

import ml_collections

from dstacks_jax import paper_recipes

ACTIONS = {"unscaled": "", "reflect_x": "reflect_x", "rotate30": "rotate30"}
REWARDS = ("sparse", "dense")
DENSE_DATASET_FILE = "maze2d-umaze-dense.hdf5"


def combinations() -> list[str]:
    """The 6 arguments of the table, e.g. 'reflect_x,dense'."""
    return [f"{a},{r}" for r in REWARDS for a in ACTIONS]


def get_config(arg: str = "unscaled,sparse") -> ml_collections.ConfigDict:
    args = paper_recipes.parse_arg(arg, ("action", "reward"), {"budget": 1.0})
    action = paper_recipes.check_choice("action", args["action"], tuple(ACTIONS))
    reward = paper_recipes.check_choice("reward", args["reward"], REWARDS)
    config = paper_recipes.maze2d_config("umaze", multi_goal=False, budget=args["budget"],
                                         reward=reward, action_transform=ACTIONS[action])
    if reward == "dense":
        from dstacks_jax.datagen.registry import default_data_dir

        config.data.path = os.path.join(default_data_dir(), DENSE_DATASET_FILE)
    return config
