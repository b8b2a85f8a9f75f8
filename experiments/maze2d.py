"""Maze2D, single goal and multi goal: umaze / medium / large (the paper's Table 1).

    dstacks run --config experiments/maze2d.py:umaze                    # single goal
    dstacks run --config experiments/maze2d.py:medium,multi_goal=true   # multi goal
    dstacks run --config experiments/maze2d.py:umaze,budget=cpu --seeds 0,1,2   # a CPU cell
    dstacks run --config experiments/maze2d.py:large,budget=0.01        # short run

Argument: '<maze>[,multi_goal=false|true][,budget=paper|cpu|gpu|<number>]'.
  multi_goal: false evaluates on D4RL's fixed target; true draws a goal at every reset.
  budget: paper (the default, = 1.0) is the paper's model and run length; a number scales
    train.steps (2e6 at 1.0), the log / checkpoint / EMA-start steps and the size of the
    generated dataset (D4RL's 1M / 2M / 4M steps x budget, at least 20_000), the model kept;
    cpu is a smaller model and run sized for one table cell (3 training seeds in one program,
    15 evaluation episodes each) on a 2-core CPU, below; gpu is the cpu budget trained
    paper_recipes.GPU_STEPS_FACTOR (4) times as many steps on the same dataset, for GPU tables.

Stack (paper): diffusion observation module (U-Net 128 x (1, 4, 8), K = 200, warm-started
replanning) planning (x, y, vx, vy) over 180 / 256 / 300 steps with the goal (x, y) inpainted at
the plan end, progressively (more goal positions as the episode goes on); transformer reward and
action modules over 50 past + 20 planned steps. The dataset (D4RL's scripted controller, sparse
reward) is generated on first use into $DSTACKS_DATA (default ~/.dstacks/data); a D4RL file works
too: --config.data.path=/data/maze2d-umaze-sparse-v1.hdf5.

budget=cpu: the quickstart's model with the paper's Maze2D modules (experiments/quickstart.py:
U-Net 32 x (1, 2, 4), K = 20 with x0-prediction, warm start from 4 levels, goal hold;
transformer reward and action modules of width 64 over 4 past + 4 planned steps, progressive
rate 0.1; Adam 1e-3, EMA 0.99 every step; the quickstart itself now plans with an MLP action
module and rate 0.5: --config.stack.action.kind=mlp --config.stack.progressive_goal_rate=0.5),
the plan shortened to CPU_HORIZON, trained
CPU_TRAIN_STEPS steps on a generated dataset of CPU_DATASET_STEPS steps, 15 evaluation
episodes per seed. One cell = 3 seeds (--seeds 0,1,2). The numbers are paper_recipes' CPU_*
constants; the baselines' budget=cpu (experiments/baselines.py) reads the same ones, so a baseline
of a CPU table trains as many steps on the same generated file. On the 2-core CPU:
  measured: the umaze stack alone trains at 8.2 steps/s (the quickstart with a transformer action
    module on the idle machine, results/quickstart_transformer_action_cpu.json: 3,500 steps in
    426 s; 32 episodes in 44 s; the same machine trained the MLP-action quickstart at 4-5 steps/s
    on a slower day, results/quickstart_cpu.json);
  extrapolated by FLOPs from that run (python -m benchmarks.budget_costs,
    results/bench/budgets_cpu.json; no gain assumed from training the seeds in one program):
               horizon  train steps  steps/s (one seed)  train + evaluate one cell
      umaze        128        1,500                 8.2   9.1 + 1.0 = about 10 minutes
      medium       192        1,000                 5.6   8.9 + 3.0 = about 12 minutes
      large        256        1,000                 4.3  11.7 + 5.2 = about 17 minutes
  Small programs run below their FLOP rate on a CPU, so medium and large may take longer than
  their FLOP share. 1,500 steps is less than the quickstart's 3,500 (which scored 105.7 +- 12.9
  over 3 seeds): a CPU cell measures the method at a small budget, not the paper's numbers.
"""

import ml_collections

from dstacks_jax import paper_recipes

# budget=cpu, per maze (the numbers live in paper_recipes, which the baselines' cpu budget reads
# too, so a baseline of a CPU table trains as long on the same generated file).
CPU_HORIZON = paper_recipes.MAZE2D_CPU_HORIZON
CPU_TRAIN_STEPS = paper_recipes.MAZE2D_CPU_TRAIN_STEPS
CPU_DATASET_STEPS = paper_recipes.MAZE2D_CPU_DATASET_STEPS
# Estimated minutes of one cell (3 seeds: training + evaluation of 3 x 15 episodes) on the 2-core
# CPU (the docstring says how they were obtained).
CPU_MINUTES = {"umaze": 10, "medium": 12, "large": 17}


def get_config(arg: str = "umaze") -> ml_collections.ConfigDict:
    args = paper_recipes.parse_arg(arg, ("maze",), {"multi_goal": False, "budget": "paper"})
    maze, budget = args["maze"], args["budget"]
    if budget in paper_recipes.TABLE_BUDGETS:
        return cpu_config(maze, multi_goal=args["multi_goal"], budget=budget)
    return paper_recipes.maze2d_config(maze, multi_goal=args["multi_goal"],
                                       budget=paper_recipes.paper_budget(budget))


def cpu_config(maze: str, multi_goal: bool = False, budget: str = "cpu",
               **env_options) -> ml_collections.ConfigDict:
    """budget=cpu: the paper's experiment with the quickstart's model and a CPU-sized run;
    budget=gpu: the same model and dataset trained longer (paper_recipes.table_cell)."""
    config = paper_recipes.maze2d_config(maze, multi_goal=multi_goal, **env_options)
    cell = paper_recipes.table_cell(f"maze2d-{maze}", budget)
    apply_cpu_model(config, cell.horizon, cell.train_steps, cell.checkpoint_every)
    config.data.num_steps = cell.dataset_steps
    return config


def apply_cpu_model(config: ml_collections.ConfigDict, horizon: int, steps: int,
                    checkpoint_every: int = 0) -> None:
    """The quickstart's U-Net, transformers and optimiser (experiments/quickstart.py) on
    `config`, in place, with transformer reward and action modules (the paper's)."""
    unet = paper_recipes.CPU_UNET
    levels = paper_recipes.CPU_DIFFUSION_STEPS
    transformer = dict(hidden=64, num_heads=2, num_layers=2, num_decoder_layers=2, ffn_dim=128,
                       dropout=0.0, transition_tokens=False)
    stack = config.stack
    obs = stack.observation
    obs.unet.update(unet)
    obs.diffusion.update(dict(num_steps=levels, predict_epsilon=False, use_guidance=False,
                              guidance_weight=1.0, temperature=0.5, ddim_steps=10,
                              warm_start_steps=4))
    for role in ("reward", "action"):
        stack[role].unet.update(unet)
        stack[role].diffusion.update(dict(num_steps=levels, predict_epsilon=False, ddim_steps=10))
        stack[role].transformer.update(transformer)
    stack.action.transformer.transition_tokens = True
    stack.update(dict(obs_horizon=horizon, context_history=4, context_future=4,
                      progressive_goal_rate=0.1, goal_rest_dims=(2, 3), goal_hold_radius=0.5))
    paper_recipes.apply_cpu_train(config.train, steps, checkpoint_every)
