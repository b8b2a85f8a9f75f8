"""walker2d datasets (D4RL-style): rollouts of the policies in results/behaviour/walker2d/.

    dstacks datagen --config experiments/datagen/walker2d.py:medium  # 1M steps
    dstacks datagen --config experiments/datagen/walker2d.py:medium-replay  # steps until medium
    dstacks datagen --config experiments/datagen/walker2d.py:medium-expert  # 2M steps
    dstacks datagen --config experiments/datagen/walker2d.py:expert  # 1M steps
    dstacks datagen --config experiments/datagen/walker2d.py:random  # needs no policy
    dstacks datagen --config experiments/datagen/walker2d.py:medium --config.num_steps=20000

Output: config.output, or when empty $DSTACKS_DATA/walker2d-<kind>.hdf5 (with -<N>steps when
num_steps is set), where `load_dataset("walker2d-<kind>")` finds it. physics="cpu" (MuJoCo
C, repeatable on one machine; docs/datasets.md) is the default. The policies come from
`python -m dstacks_jax.datagen.behaviour --env walker2d --out results/behaviour/walker2d`
(the committed ones: 2-core CPU, 30 min, 1.43M env steps).
"""

import ml_collections

from dstacks_jax.datagen.locomotion_settings import LOCOMOTION_KINDS, locomotion_config_dict


def get_config(kind: str = "medium") -> ml_collections.ConfigDict:
    """kind: one of random, medium, medium-replay, medium-expert, expert."""
    if kind not in LOCOMOTION_KINDS:
        raise ValueError(f"kind: expected one of {list(LOCOMOTION_KINDS)}, got {kind!r}")
    return locomotion_config_dict("walker2d", kind)
