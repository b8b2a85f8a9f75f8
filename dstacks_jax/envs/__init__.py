"""MJX / MuJoCo-C environments, their variants, D4RL scores and batched evaluation.

    env = make("hopper", pomdp="last2_velocity")
    env = make("maze2d-umaze", multi_goal=True, reward="dense", action_transform="rotate30")
    result = evaluate(policy, env, num_episodes=1024, key=key)
"""

from __future__ import annotations

from typing import Any, Callable

from dstacks_jax.envs.evaluate import (EvalResult, ParamPolicy, Policy, Trajectories, evaluate,
                                       make_evaluate, make_sweep_evaluate)
from dstacks_jax.envs.locomotion import Locomotion
from dstacks_jax.envs.maze2d import Maze2D
from dstacks_jax.envs.physics import PHYSICS_NAMES
from dstacks_jax.envs.scores import REFERENCE_RETURNS, normalized_score
from dstacks_jax.envs.wrappers import (
    ACTION_TRANSFORMS,
    POMDP_PRESETS,
    ActionTransform,
    ObservationOcclusion,
)

# name -> (constructor, options it accepts beyond the common ones)
_REGISTRY: dict[str, tuple[Callable[..., Any], tuple[str, ...]]] = {
    "hopper": (lambda **kw: Locomotion("hopper", **kw), ()),
    "walker2d": (lambda **kw: Locomotion("walker2d", **kw), ()),
    "halfcheetah": (lambda **kw: Locomotion("halfcheetah", **kw), ()),
    "maze2d-umaze": (lambda **kw: Maze2D("umaze", **kw), ("reward", "multi_goal")),
    "maze2d-medium": (lambda **kw: Maze2D("medium", **kw), ("reward", "multi_goal")),
    "maze2d-large": (lambda **kw: Maze2D("large", **kw), ("reward", "multi_goal")),
}
ENV_NAMES = tuple(_REGISTRY)
_COMMON_OPTIONS = ("physics", "pomdp", "action_transform")


def make(name: str, **options):
    """Builds an env by name; see ENV_NAMES.

    Options:
      physics: "mjx" (default) | "cpu" (MuJoCo C through jax.pure_callback).
      pomdp: None | one of POMDP_PRESETS | a sequence of observation indices to hide.
      action_transform: None | "reflect_x" | "rotate30" (2-D actions only).
      reward: "sparse" (default) | "dense" (Maze2D only).
      multi_goal: bool, goal drawn at reset (Maze2D only).
    Raises ValueError for an unknown name or option, listing the known ones.
    """
    if name not in _REGISTRY:
        raise ValueError(f"unknown env name {name!r}; known: {list(ENV_NAMES)}")
    build, own = _REGISTRY[name]
    allowed = _COMMON_OPTIONS + own
    unknown = sorted(set(options) - set(allowed))
    if unknown:
        raise ValueError(f"unknown option(s) {unknown} for env {name!r}; known: {list(allowed)}")
    pomdp = options.pop("pomdp", None)
    action_transform = options.pop("action_transform", None)
    env = build(**options)
    if action_transform is not None:
        env = ActionTransform(env, action_transform)
    if pomdp is not None:
        env = ObservationOcclusion(env, pomdp)
    return env


__all__ = [
    "ACTION_TRANSFORMS", "ENV_NAMES", "POMDP_PRESETS", "PHYSICS_NAMES", "REFERENCE_RETURNS",
    "ActionTransform", "EvalResult", "Locomotion", "Maze2D", "ObservationOcclusion",
    "ParamPolicy", "Policy", "Trajectories", "evaluate", "make", "make_evaluate",
    "make_sweep_evaluate", "normalized_score",
]
