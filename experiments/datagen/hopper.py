"""hopper datasets (D4RL-style): rollouts of the policies in results/behaviour/hopper/.

    dstacks datagen --config experiments/datagen/hopper.py:medium  # 1M steps
    dstacks datagen --config experiments/datagen/hopper.py:medium-replay  # steps until medium
    dstacks datagen --config experiments/datagen/hopper.py:medium-expert  # 2M steps
    dstacks datagen --config experiments/datagen/hopper.py:expert  # 1M steps
    dstacks datagen --config experiments/datagen/hopper.py:random  # needs no policy
    dstacks datagen --config experiments/datagen/hopper.py:medium --config.num_steps=20000

Output: config.output, or when empty $DSTACKS_DATA/hopper-<kind>.hdf5 (with -<N>steps when
num_steps is set), where `load_dataset("hopper-<kind>")` finds it. physics="cpu" (MuJoCo
C, repeatable on one machine; docs/datasets.md) is the default. The policies come from
`python -m dstacks_jax.datagen.behaviour --env hopper --out results/behaviour/hopper`
(the committed ones: one H200 GPU, 400 s, 0.87M env steps).
"""

import ml_collections

from dstacks_jax.datagen.locomotion_settings import LOCOMOTION_KINDS, locomotion_config_dict


def get_config(kind: str = "medium") -> ml_collections.ConfigDict:
    """kind: one of random, medium, medium-replay, medium-expert, expert."""
    if kind not in LOCOMOTION_KINDS:
        raise ValueError(f"kind: expected one of {list(LOCOMOTION_KINDS)}, got {kind!r}")
    return locomotion_config_dict("hopper", kind)
