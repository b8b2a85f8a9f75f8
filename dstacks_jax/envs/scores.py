"""D4RL normalised scores: 100 * (return - random) / (expert - random)."""

from __future__ import annotations

import re

import jax.numpy as jnp
import numpy as np

# (random, expert) reference returns of D4RL (docs/hyperparameters.md; D4RL's infos.py
# REF_MIN_SCORE / REF_MAX_SCORE, the maze entries its v1 tasks). A dense-reward maze collects
# exp(-distance) every step, so its returns live on another scale and it has its own pair:
# "maze2d-<maze>-dense", the name a Maze2D env with reward="dense" carries.
REFERENCE_RETURNS: dict[str, tuple[float, float]] = {
    "hopper": (-20.272305, 3234.3),
    "halfcheetah": (-280.178953, 12135.0),
    "walker2d": (1.629008, 4592.3),
    "maze2d-umaze": (23.85, 161.86),
    "maze2d-medium": (13.13, 277.39),
    "maze2d-large": (6.7, 273.99),
    "maze2d-umaze-dense": (68.537689, 193.66285642381482),
    "maze2d-medium-dense": (44.264742, 297.4552547777125),
    "maze2d-large-dense": (30.569041, 303.4857382709002),
}
_DATASET_SUFFIXES = ("random", "medium-replay", "medium-expert", "medium", "expert", "full-replay")


def canonical_env_name(env_name: str) -> str:
    """'hopper-medium-v2' -> 'hopper', 'maze2d-umaze-v1' -> 'maze2d-umaze', 'Hopper-v5' -> 'hopper',
    'maze2d-umaze-dense-v1' -> 'maze2d-umaze-dense'.

    Raises ValueError naming the known envs when nothing matches.
    """
    name = env_name.lower().replace("_", "")
    name = re.sub(r"-v\d+$", "", name)
    # Longest suffix first, so "medium-replay" is stripped before "medium".
    for suffix in sorted(_DATASET_SUFFIXES, key=len, reverse=True):
        if name.endswith("-" + suffix) and not name.startswith("maze2d"):
            name = name[: -len(suffix) - 1]
            break
    if name not in REFERENCE_RETURNS:
        raise ValueError(f"env_name {env_name!r} has no D4RL reference returns; "
                         f"known: {sorted(REFERENCE_RETURNS)}")
    return name


def normalized_score(env_name: str, returns):
    """returns: scalar or array of undiscounted episode returns -> same shape, 0-100 scale.

    Works on numpy and JAX inputs (returns the matching array type; Python float for floats).
    """
    low, high = REFERENCE_RETURNS[canonical_env_name(env_name)]
    if isinstance(returns, (int, float)):
        return 100.0 * (float(returns) - low) / (high - low)
    xp = np if isinstance(returns, (np.ndarray, list, tuple)) else jnp
    return 100.0 * (xp.asarray(returns) - low) / (high - low)
