"""The architecture grid: hopper-medium POMDP with every observation x reward x action module
kind, 2 x 3 x 3 = 18 stacks (the paper's Table 5).

    dstacks run --config experiments/arch_grid.py:diffusion,transformer,diffusion   # best, 58.2
    dstacks run --config experiments/arch_grid.py:transformer,mlp,mlp,budget=0.01

Argument: '<observation>,<reward>,<action>[,budget=paper|cpu|gpu|<number>]', observation in
{diffusion, transformer}, reward and action in {diffusion, transformer, mlp}; no argument = the
paper's best (diffusion, transformer, diffusion). budget: paper (the default, = 1.0) or a number
scales train.steps (2e6 at 1.0) and the log / checkpoint / EMA-start steps; cpu is the
locomotion table's CPU cell (experiments/locomotion.py, budget=cpu) with these module kinds:
every diffusion module a U-Net 32 x (1, 2, 4) with K = 20, every transformer of width 64 (2 + 2
layers), MLPs the paper's 2 x 512, a plan of 32 steps over 8 past + 8 planned, 3,000 steps of
Adam 1e-3; gpu the same trained paper_recipes.GPU_STEPS_FACTOR (4) times as many steps. The
grid's cells at a table budget (3 seeds each, `--seeds 0,1,2`) form the table
results/reproduction/arch-grid.md (arch-grid-gpu.md).

    dstacks run --config experiments/arch_grid.py:transformer,mlp,diffusion,budget=cpu --seeds 0,1,2

Each module has the paper's sizes for its role and kind (dstacks_jax/paper_recipes.py): observation
diffusion U-Net 128 x (1, 4, 8) K = 200 guidance 2.2 temperature 0.5, observation GPT 512 x 4
layers x 16 heads; reward / action diffusion U-Net 32, reward transformer 64 x 1 head x 3+3,
action transformer 128 x 4 heads x 3+3; MLPs 2 x 512. POMDP: the last two velocity dims hidden
(hopper 11 -> 9). The paper trains 2 + 3 + 3 modules and combines them; so does the grid's
table: three runs of this file hold every kind of every role, and `dstacks evaluate
--observation_checkpoint A --reward_checkpoint B --action_checkpoint C` assembles any other
combination from them (`python tools/reproduction_tables.py --missing WORK --table arch-grid`
prints both steps).

Data: hopper-medium (see experiments/locomotion.py; --config.data.path=FILE for a D4RL file).
"""

import ml_collections

from dstacks_jax import paper_recipes


OBSERVATION_KINDS = ("diffusion", "transformer")
REWARD_KINDS = ACTION_KINDS = ("diffusion", "transformer", "mlp")


def combinations() -> list[str]:
    """The 18 arguments of the grid, e.g. 'diffusion,transformer,mlp'."""
    return [f"{o},{r},{a}" for o in OBSERVATION_KINDS for r in REWARD_KINDS for a in ACTION_KINDS]


def get_config(arg: str = "diffusion,transformer,diffusion") -> ml_collections.ConfigDict:
    args = paper_recipes.parse_arg(arg, ("observation", "reward", "action"), {"budget": "paper"})
    observation = paper_recipes.check_choice("observation", args["observation"], OBSERVATION_KINDS)
    reward = paper_recipes.check_choice("reward", args["reward"], REWARD_KINDS)
    action = paper_recipes.check_choice("action", args["action"], ACTION_KINDS)
    kinds = dict(observation=observation, reward=reward, action=action)
    if args["budget"] in paper_recipes.TABLE_BUDGETS:
        config = paper_recipes.locomotion_config("hopper", "medium", pomdp=True, **kinds)
        cell = paper_recipes.table_cell("hopper", args["budget"])
        paper_recipes.apply_locomotion_cpu_model(config, steps=cell.train_steps,
                                                 checkpoint_every=cell.checkpoint_every)
        return config
    return paper_recipes.locomotion_config("hopper", "medium", pomdp=True,
                                           budget=paper_recipes.paper_budget(args["budget"]),
                                           **kinds)
