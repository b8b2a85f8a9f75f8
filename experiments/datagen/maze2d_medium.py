"""maze2d-medium dataset: D4RL's scripted waypoint controller, 2_000_000 steps (D4RL's size).

    dstacks datagen --config experiments/datagen/maze2d_medium.py          # full size
    dstacks datagen --config experiments/datagen/maze2d_medium.py:small    # 40_000 steps, quick
    dstacks datagen --config experiments/datagen/maze2d_medium.py --config.num_steps=50000

Output: config.output, or when empty $DSTACKS_DATA/maze2d-medium.hdf5 (small:
maze2d-medium-40000steps.hdf5), where `load_dataset("maze2d-medium", num_steps=...)` finds it.
physics="cpu" (MuJoCo C, ~30-50k steps/s on a 2-core CPU) is the default; "mjx" for GPUs.
"""

import ml_collections

from dstacks_jax.datagen.maze2d_settings import maze2d_config_dict

SMALL_STEPS = 40_000


def get_config(size: str = "") -> ml_collections.ConfigDict:
    """size: "" (D4RL's 2_000_000 steps) or "small" (40_000 steps)."""
    if size not in ("", "small"):
        raise ValueError(f"size: expected '' or 'small', got {size!r}")
    config = maze2d_config_dict("maze2d-medium", num_steps=2_000_000)
    if size == "small":
        config.num_steps = SMALL_STEPS
    return config
