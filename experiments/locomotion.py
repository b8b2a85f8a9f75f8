"""D4RL locomotion, MDP and POMDP: hopper / walker2d / halfcheetah x medium / medium-replay /
medium-expert (the paper's Tables 2 and 3, and the occlusion sensitivity table).

    dstacks run --config experiments/locomotion.py:hopper-medium                  # MDP
    dstacks run --config experiments/locomotion.py:hopper-medium,pomdp=true       # POMDP
    dstacks run --config experiments/locomotion.py:walker2d-medium-replay,budget=0.01
    dstacks run --config experiments/locomotion.py:hopper-medium-expert,pomdp=first2_velocity

Argument: '<env>-<dataset>[,pomdp=false|true|<preset>][,budget=1.0]'.
  pomdp: true hides the last two velocity dims (hopper 11 -> 9 observation dims, walker2d and
    halfcheetah 17 -> 15), as the main POMDP table; a preset name (last2_velocity,
    first2_velocity, middle2_velocity, first2_position) picks another occlusion. The evaluation env
    hides the dims (env.pomdp) and the training data is occluded the same way.
  budget: scales train.steps (2e6 at 1.0) and the log / checkpoint / EMA-start steps; 0.01 is a
    20k-step run.

Stack: diffusion observation module (U-Net 128 x (1, 4, 8), K = 200, guidance 1.8 / 2.2,
temperature 0.1 / 0.5 for MDP / POMDP, horizon 100), transformer reward and action modules over
50 past + 20 planned steps; target return per dataset (dstacks_jax/paper_recipes.py).

Data: data.name='<env>-<dataset>' is looked up in the data directory ($DSTACKS_DATA or
~/.dstacks/data, D4RL's file names accepted); locomotion datasets are not generated on demand
(the error says how to get one). With a D4RL file: --config.data.path=/data/hopper-medium-v2.hdf5.
"""

import ml_collections

from dstacks_jax import paper_recipes


def get_config(arg: str = "hopper-medium") -> ml_collections.ConfigDict:
    args = paper_recipes.parse_arg(arg, ("dataset",), {"pomdp": "false", "budget": 1.0})
    env, dataset = paper_recipes.split_dataset_name(args["dataset"])
    pomdp = {"true": True, "1": True, "false": False, "0": False, "": False}.get(
        args["pomdp"].lower(), args["pomdp"])
    return paper_recipes.locomotion_config(env, dataset, pomdp=pomdp, budget=args["budget"])
