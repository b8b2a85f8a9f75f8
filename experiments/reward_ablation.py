"""Reward-modelling ablation: the action module with vs without the reward plan as input
(stack.use_reward), the paper's appendix table (transformer action model, MDP and POMDP,
hopper / walker2d / halfcheetah medium) and Table 6 (hopper-medium POMDP, every action kind).

    dstacks run --config experiments/reward_ablation.py:hopper-medium,use_reward=false
    dstacks run --config experiments/reward_ablation.py:hopper-medium,use_reward=true
    dstacks run --config experiments/reward_ablation.py:walker2d-medium,use_reward=false,pomdp=true
    dstacks run --config experiments/reward_ablation.py:hopper-medium,pomdp=true,action=mlp

Argument: '<env>-<dataset>[,use_reward=false][,pomdp=false][,observation=diffusion]
[,action=transformer][,budget=1.0]'. Defaults: hopper-medium, without reward, MDP, diffusion
observation and transformer action modules (the appendix table's setting). use_reward=true is the
same stack as experiments/locomotion.py. budget scales train.steps (2e6 at 1.0) and the log /
checkpoint / EMA-start steps. Everything else as in experiments/locomotion.py.
"""

import ml_collections

from dstacks_jax import paper_recipes


def get_config(arg: str = "hopper-medium") -> ml_collections.ConfigDict:
    args = paper_recipes.parse_arg(arg, ("dataset",), {
        "use_reward": False, "pomdp": False, "observation": "diffusion", "action": "transformer",
        "budget": 1.0})
    env, dataset = paper_recipes.split_dataset_name(args["dataset"])
    observation = paper_recipes.check_choice("observation", args["observation"],
                                             ("diffusion", "transformer"))
    action = paper_recipes.check_choice("action", args["action"],
                                        ("diffusion", "transformer", "mlp"))
    return paper_recipes.locomotion_config(env, dataset, pomdp=args["pomdp"], budget=args["budget"],
                                           observation=observation, action=action,
                                           use_reward=args["use_reward"])
