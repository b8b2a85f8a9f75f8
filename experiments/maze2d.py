"""Maze2D, single goal and multi goal: umaze / medium / large (the paper's Table 1).

    dstacks run --config experiments/maze2d.py:umaze                    # single goal
    dstacks run --config experiments/maze2d.py:medium,multi_goal=true   # multi goal
    dstacks run --config experiments/maze2d.py:large,budget=0.01        # short run

Argument: '<maze>[,multi_goal=false|true][,budget=1.0]'.
  multi_goal: false evaluates on D4RL's fixed target; true draws a goal at every reset.
  budget: scales train.steps (2e6 at 1.0), the log / checkpoint / EMA-start steps and the size of
    the generated dataset (D4RL's 1M / 2M / 4M steps x budget, at least 20_000).

Stack: diffusion observation module (U-Net 128 x (1, 4, 8), K = 200, warm-started replanning)
planning (x, y, vx, vy) over 180 / 256 / 300 steps with the goal (x, y) inpainted at the plan end,
progressively (more goal positions as the episode goes on); transformer reward and action modules
over 50 past + 20 planned steps. The dataset (D4RL's scripted controller, sparse reward) is
generated on first use into $DSTACKS_DATA (default ~/.dstacks/data); a D4RL file works too:
--config.data.path=/data/maze2d-umaze-sparse-v1.hdf5.
"""

import ml_collections

from dstacks_jax import paper_recipes


def get_config(arg: str = "umaze") -> ml_collections.ConfigDict:
    args = paper_recipes.parse_arg(arg, ("maze",), {"multi_goal": False, "budget": 1.0})
    return paper_recipes.maze2d_config(args["maze"], multi_goal=args["multi_goal"],
                                       budget=args["budget"])
