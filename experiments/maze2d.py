"""Maze2D, single goal and multi goal: umaze / medium / large (the paper's Table 1).

    dstacks run --config experiments/maze2d.py:umaze                    # single goal
    dstacks run --config experiments/maze2d.py:medium,multi_goal=true   # multi goal
    dstacks run --config experiments/maze2d.py:umaze,budget=cpu --seeds 0,1,2   # a CPU cell
    dstacks run --config experiments/maze2d.py:large,budget=0.01        # short run

Argument: '<maze>[,multi_goal=false|true][,budget=paper|cpu|<number>]'.
  multi_goal: false evaluates on D4RL's fixed target; true draws a goal at every reset.
  budget: paper (the default, = 1.0) is the paper's model and run length; a number scales
    train.steps (2e6 at 1.0), the log / checkpoint / EMA-start steps and the size of the
    generated dataset (D4RL's 1M / 2M / 4M steps x budget, at least 20_000), the model kept;
    cpu is a smaller model and run sized for one table cell (3 training seeds in one program,
    15 evaluation episodes each) on a 2-core CPU, below.

Stack (paper): diffusion observation module (U-Net 128 x (1, 4, 8), K = 200, warm-started
replanning) planning (x, y, vx, vy) over 180 / 256 / 300 steps with the goal (x, y) inpainted at
the plan end, progressively (more goal positions as the episode goes on); transformer reward and
action modules over 50 past + 20 planned steps. The dataset (D4RL's scripted controller, sparse
reward) is generated on first use into $DSTACKS_DATA (default ~/.dstacks/data); a D4RL file works
too: --config.data.path=/data/maze2d-umaze-sparse-v1.hdf5.

budget=cpu: the quickstart's stack (experiments/quickstart.py: U-Net 32 x (1, 2, 4), K = 20 with
x0-prediction, warm start from 4 levels, goal hold; transformers of width 64 over 4 past + 4
planned steps; Adam 1e-3, EMA 0.99 every step), the plan shortened to CPU_HORIZON, trained
CPU_TRAIN_STEPS steps on a dataset of CPU_DATASET_STEPS steps. Measured on the 2-core CPU
(benchmarks/seeds.py, results/bench/seeds_in_one_program_quickstart_cpu.json and
results/bench/budgets_cpu.json):
  umaze (horizon 128): one seed alone 8.6 train steps/s (the quickstart's unloaded run,
    results/quickstart_cpu.json: 3,500 steps in 426 s, 32 episodes evaluated in 44 s);
  the seed-throughput gain of 3 seeds in one program and the medium / large step times are in
  CPU_MINUTES below, with how each was obtained.
"""

import ml_collections

from dstacks_jax import paper_recipes

# budget=cpu, per maze. Horizons: multiples of 4 (the U-Net halves the length twice).
CPU_HORIZON = {"umaze": 128, "medium": 192, "large": 256}
CPU_TRAIN_STEPS = {"umaze": 3000, "medium": 3000, "large": 3000}
CPU_DATASET_STEPS = {"umaze": 100_000, "medium": 200_000, "large": 400_000}
# Minutes of one cell (3 seeds in one program: training + evaluation of 3 x 15 episodes) on the
# 2-core CPU, and where the number comes from.
CPU_MINUTES = {"umaze": None, "medium": None, "large": None}


def get_config(arg: str = "umaze") -> ml_collections.ConfigDict:
    args = paper_recipes.parse_arg(arg, ("maze",), {"multi_goal": False, "budget": "paper"})
    maze, budget = args["maze"], args["budget"]
    if budget == "cpu":
        return cpu_config(maze, multi_goal=args["multi_goal"])
    return paper_recipes.maze2d_config(maze, multi_goal=args["multi_goal"],
                                budget=paper_budget(budget))


def paper_budget(text: str) -> float:
    """'paper' -> 1.0; a number -> that fraction of the paper's run (checked > 0)."""
    if text == "paper":
        return 1.0
    try:
        return paper_recipes.check_budget(float(text))
    except ValueError:
        raise ValueError(f"budget: expected paper, cpu or a number > 0, got {text!r}") from None


def cpu_config(maze: str, multi_goal: bool = False, **env_options) -> ml_collections.ConfigDict:
    """budget=cpu: the paper's experiment with the quickstart's model and a CPU-sized run."""
    config = paper_recipes.maze2d_config(maze, multi_goal=multi_goal, **env_options)
    apply_cpu_model(config, CPU_HORIZON[maze], CPU_TRAIN_STEPS[maze])
    config.data.num_steps = CPU_DATASET_STEPS[maze]
    return config


def apply_cpu_model(config: ml_collections.ConfigDict, horizon: int, steps: int) -> None:
    """The quickstart's stack and optimiser (experiments/quickstart.py) on `config`, in place."""
    unet = dict(dim=32, dim_mults=(1, 2, 4), kernel_size=5, conv_impl="auto")
    transformer = dict(hidden=64, num_heads=2, num_layers=2, num_decoder_layers=2, ffn_dim=128,
                       dropout=0.0, transition_tokens=False)
    stack = config.stack
    obs = stack.observation
    obs.unet.update(unet)
    obs.diffusion.update(dict(num_steps=20, predict_epsilon=False, use_guidance=False,
                              guidance_weight=1.0, temperature=0.5, ddim_steps=10,
                              warm_start_steps=4))
    for role in ("reward", "action"):
        stack[role].unet.update(unet)
        stack[role].diffusion.update(dict(num_steps=20, predict_epsilon=False, ddim_steps=10))
        stack[role].transformer.update(transformer)
    stack.action.transformer.transition_tokens = True
    stack.update(dict(obs_horizon=horizon, context_history=4, context_future=4,
                      progressive_goal_rate=0.1, goal_rest_dims=(2, 3), goal_hold_radius=0.5))
    per_call = 50
    train = config.train
    train.update(dict(steps=steps, log_every=100, checkpoint_every=steps,
                      steps_per_call=per_call))
    for role in ("observation", "reward", "action"):
        train[role].update(dict(learning_rate=1e-3, ema_decay=0.99, ema_every=1, ema_start=200))
