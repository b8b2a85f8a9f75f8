"""maze2d-umaze dataset: D4RL's scripted waypoint controller, 1_000_000 steps (D4RL's size).

    dstacks datagen --config experiments/datagen/maze2d_umaze.py          # full size
    dstacks datagen --config experiments/datagen/maze2d_umaze.py:small    # 20_000 steps, quick
    dstacks datagen --config experiments/datagen/maze2d_umaze.py --config.num_steps=50000

Output: config.output, or when empty $DSTACKS_DATA/maze2d-umaze.hdf5 (small:
maze2d-umaze-20000steps.hdf5), where `load_dataset("maze2d-umaze", num_steps=...)` finds it.
physics="cpu" (MuJoCo C, ~30-50k steps/s on a 2-core CPU) is the default; "mjx" for GPUs.
"""

import ml_collections

from dstacks_jax.datagen.maze2d_settings import maze2d_config_dict

SMALL_STEPS = 20_000


def get_config(size: str = "") -> ml_collections.ConfigDict:
    """size: "" (D4RL's 1_000_000 steps) or "small" (20_000 steps)."""
    if size not in ("", "small"):
        raise ValueError(f"size: expected '' or 'small', got {size!r}")
    config = maze2d_config_dict("maze2d-umaze", num_steps=1_000_000)
    if size == "small":
        config.num_steps = SMALL_STEPS
    return config
