"""D4RL locomotion, MDP and POMDP: hopper / walker2d / halfcheetah x medium / medium-replay /
medium-expert (the paper's Tables 2 and 3, the occlusion sensitivity table and the modelling-order
ablation).

    dstacks run --config experiments/locomotion.py:hopper-medium                  # MDP
    dstacks run --config experiments/locomotion.py:hopper-medium,pomdp=true       # POMDP
    dstacks run --config experiments/locomotion.py:hopper-medium,budget=cpu --seeds 0,1,2
    dstacks run --config experiments/locomotion.py:walker2d-medium-replay,budget=0.01
    dstacks run --config experiments/locomotion.py:hopper-medium-expert,pomdp=first2_velocity
    dstacks run --config experiments/locomotion.py:halfcheetah-medium-replay,ordering=rsa

Argument: '<env>-<dataset>[,pomdp=false|true|<preset>][,budget=paper|cpu|gpu|<number>]
[,ordering=sra|rsa][,target=data|paper]'.
  pomdp: true hides the last two velocity dims (hopper 11 -> 9 observation dims, walker2d and
    halfcheetah 17 -> 15), as the main POMDP table; a preset name (last2_velocity,
    first2_velocity, middle2_velocity, first2_position) picks another occlusion. The evaluation env
    hides the dims (env.pomdp) and the training data is occluded the same way.
  budget: paper (the default, = 1.0) is the paper's model and run length; a number scales
    train.steps (2e6 at 1.0) and the log / checkpoint / EMA-start steps, the model kept (0.01 is
    a 20k-step run); cpu is a smaller model and run sized for one table cell (3 training seeds in
    one program, 15 evaluation episodes each) on a 2-core CPU, below; gpu is the cpu budget
    trained paper_recipes.GPU_STEPS_FACTOR (4) times as many steps, 12,000, for GPU tables.
  ordering: sra (the default, the paper's) models observations, then rewards, then actions; rsa
    (the appendix's ordering ablation, on halfcheetah-medium-replay) plans the rewards first
    from the real history and the target return, then the observations conditioned on them
    (stack.ordering). It combines with pomdp and budget.
  target: data (the default) conditions on the best return an episode of the training data
    starts with, resolved when the run evaluates (eval.json records it); paper on the paper's
    constant per dataset, chosen for D4RL's files, which lies above every return our generated
    datasets hold (hopper-medium: 0.85 against a best start return of 0.46). Both in
    dstacks_jax/paper_recipes.py (TARGET_RETURN_CHOICES).

Stack (paper): diffusion observation module (U-Net 128 x (1, 4, 8), K = 200, guidance 1.8 / 2.2,
temperature 0.1 / 0.5 for MDP / POMDP, horizon 100), transformer reward and action modules over
50 past + 20 planned steps; the target return from the data (above).

budget=cpu: the same conditioning (classifier-free guidance and temperature of the paper, the
target return as above) at a CPU size: U-Net 32 x (1, 2, 4), K = 20 (epsilon prediction, as the
paper) replanning from the previous plan re-noised to 4 levels, plan of CPU_HORIZON steps,
transformers of width 64 (2 + 2 layers, FFN 256) over CPU_CONTEXT past + planned steps, Adam 1e-3
with EMA 0.99 every step from step 200, CPU_TRAIN_STEPS steps, 15 evaluation episodes of 1,000
steps per seed. One cell = 3 seeds (--seeds 0,1,2). The numbers are paper_recipes' CPU_*
constants, which the baselines' budget=cpu (experiments/baselines.py) reads too. Measured on the
2-core CPU (the hopper-medium cell, its metrics.jsonl and eval.json in
results/reproduction/runs/locomotion-mdp; one or two other jobs ran beside it): the 3 seeds in one
program trained at 1.2 - 2.9 steps/s, 51 min for the 3,000 steps, and their 3 x 15 episodes of
1,000 steps took 18 min in one rollout: about 70 minutes a cell. (An earlier estimate
extrapolated by FLOPs from the quickstart, 19 steps/s, was far too optimistic: small programs run
well below a CPU's FLOP rate.) walker2d and halfcheetah use the same model on 17-dim
observations: about the same.

Data: data.name='<env>-<dataset>' is looked up in the data directory ($DSTACKS_DATA or
~/.dstacks/data, D4RL's file names accepted); locomotion datasets are not generated on demand
(the error says how to get one). With a D4RL file: --config.data.path=/data/hopper-medium-v2.hdf5.
"""

import ml_collections

from dstacks_jax import paper_recipes

# budget=cpu (the numbers live in paper_recipes, which the baselines' cpu budget reads too).
CPU_HORIZON = paper_recipes.LOCOMOTION_CPU_HORIZON
CPU_CONTEXT = paper_recipes.LOCOMOTION_CPU_CONTEXT  # (context_history, context_future)
CPU_TRAIN_STEPS = paper_recipes.LOCOMOTION_CPU_TRAIN_STEPS
# Measured minutes of one cell (3 seeds: training + evaluation of 3 x 15 episodes of 1000 steps)
# on the 2-core CPU beside other jobs (the docstring says how).
CPU_MINUTES = 70


def get_config(arg: str = "hopper-medium") -> ml_collections.ConfigDict:
    args = paper_recipes.parse_arg(arg, ("dataset",),
                                   {"pomdp": "false", "budget": "paper", "ordering": "sra",
                                    "target": "data"})
    env, dataset = paper_recipes.split_dataset_name(args["dataset"])
    pomdp = paper_recipes.parse_pomdp(args["pomdp"])
    options = dict(ordering=args["ordering"], target=args["target"])
    if args["budget"] in paper_recipes.TABLE_BUDGETS:
        return cpu_config(env, dataset, pomdp=pomdp, budget=args["budget"], **options)
    return paper_recipes.locomotion_config(env, dataset, pomdp=pomdp,
                                           budget=paper_recipes.paper_budget(args["budget"]),
                                           **options)


def cpu_config(env: str, dataset: str, pomdp: bool | str = False, budget: str = "cpu",
               **stack_options) -> ml_collections.ConfigDict:
    """budget=cpu: the paper's experiment with a CPU-sized model and run; budget=gpu: the same
    model trained longer (paper_recipes.table_cell)."""
    config = paper_recipes.locomotion_config(env, dataset, pomdp=pomdp, **stack_options)
    cell = paper_recipes.table_cell(env, budget)
    paper_recipes.apply_locomotion_cpu_model(config, CPU_HORIZON, CPU_CONTEXT, cell.train_steps,
                                             cell.checkpoint_every)
    return config
