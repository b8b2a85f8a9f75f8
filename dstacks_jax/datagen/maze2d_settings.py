"""Typed, frozen settings of the Maze2D dataset generator, built from an experiment's ConfigDict."""

from __future__ import annotations

import dataclasses
from typing import Any, Mapping

from dstacks_jax.datagen.validation import (PHYSICS_CHOICES, check_choice, check_int,
                                            generator_fields)

MAZE2D_ENV_NAMES = ("maze2d-umaze", "maze2d-medium", "maze2d-large")
# D4RL's dataset sizes (steps).
MAZE2D_DEFAULT_STEPS = {"maze2d-umaze": 1_000_000, "maze2d-medium": 2_000_000,
                        "maze2d-large": 4_000_000}
REWARD_CHOICES = ("sparse", "dense")


@dataclasses.dataclass(frozen=True)
class Maze2DGenConfig:
    """Scripted Maze2D data generation (D4RL's waypoint-controller recipe).

    Attributes:
      env_name: one of MAZE2D_ENV_NAMES.
      num_steps: total steps in the dataset (all parallel envs together).
      seed: root PRNG seed; same config -> identical arrays.
      num_envs: parallel, independent continuous streams (vmapped). Env i's stream depends only
        on (seed, i), not on num_envs or chunk_steps.
      chunk_steps: steps per env per compiled `lax.scan` call; progress is reported per chunk.
      physics: "cpu" (MuJoCo C through a host callback: float64, same bits on every machine, and
        10x faster than MJX on a small CPU) or "mjx" (for accelerators).
      action_noise: std of the Gaussian added to the controller's action before clipping
        (D4RL's `--noisy`: 0.5).
      p_gain, d_gain: action = p_gain * (waypoint - xy) + d_gain * velocity (D4RL: 10, -1).
      solve_thresh: a waypoint / the target is reached within this distance (D4RL: 0.1).
      waypoint_noise: intermediate waypoints are cell - U(0, 1)^2 * waypoint_noise (D4RL: 0.2).
      goal_noise: a goal is a uniform open cell + U(-goal_noise, goal_noise)^2 (D4RL: 0.1).
      reward_type: "sparse" (||xy - G|| <= 0.5, D4RL's v1 files) or "dense" (exp(-dist)).
      reward_of_next_obs: False (D4RL's files: reward[t] scores observations[t]) or True
        (reward[t] scores the state after the action, as the env's step returns it).
      max_segment_steps: a segment (one goal) is cut with a timeout after this many steps;
        0 means the env's evaluation episode length (300 / 600 / 800).
    """

    env_name: str = "maze2d-umaze"
    num_steps: int = 1_000_000
    seed: int = 0
    num_envs: int = 64
    chunk_steps: int = 1000
    physics: str = "cpu"
    action_noise: float = 0.5
    p_gain: float = 10.0
    d_gain: float = -1.0
    solve_thresh: float = 0.1
    waypoint_noise: float = 0.2
    goal_noise: float = 0.1
    reward_type: str = "sparse"
    reward_of_next_obs: bool = False
    max_segment_steps: int = 0

    def __post_init__(self):
        check_choice("env_name", self.env_name, MAZE2D_ENV_NAMES)
        check_choice("physics", self.physics, PHYSICS_CHOICES)
        check_choice("reward_type", self.reward_type, REWARD_CHOICES)
        for name in ("num_steps", "num_envs", "chunk_steps"):
            check_int(name, getattr(self, name), minimum=1)
        check_int("seed", self.seed, minimum=0)
        check_int("max_segment_steps", self.max_segment_steps, minimum=0)
        for name in ("action_noise", "waypoint_noise", "goal_noise"):
            if not getattr(self, name) >= 0.0:
                raise ValueError(f"{name}: expected a value >= 0, got {getattr(self, name)}")
        if not self.solve_thresh > 0.0:
            raise ValueError(f"solve_thresh: expected a value > 0, got {self.solve_thresh}")

    @property
    def maze(self) -> str:
        """'umaze' | 'medium' | 'large'."""
        return self.env_name.split("-", 1)[1]

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_mapping(cls, cfg: Any) -> "Maze2DGenConfig":
        """A ConfigDict or dict -> config. Keys 'output' and 'generator' are ignored; any other
        unknown key raises ValueError naming it."""
        return cls(**generator_fields(cls, cfg, "Maze2D"))


def as_maze2d_config(config: Maze2DGenConfig | Mapping | Any) -> Maze2DGenConfig:
    """Accepts a Maze2DGenConfig, a ConfigDict or a plain mapping."""
    if isinstance(config, Maze2DGenConfig):
        return config
    return Maze2DGenConfig.from_mapping(config)


def maze2d_config_dict(env_name: str, num_steps: int | None = None, **overrides: Any):
    """An experiment ConfigDict with every Maze2DGenConfig field (defaults; D4RL's size unless
    num_steps), plus generator='maze2d' and output='' (empty: the registry's path in the data
    directory, `$DSTACKS_DATA/<name>[-<N>steps][-seed<S>].hdf5`)."""
    import ml_collections  # only experiment files need it

    check_choice("env_name", env_name, MAZE2D_ENV_NAMES)
    values = Maze2DGenConfig(env_name=env_name).to_dict()
    values["num_steps"] = MAZE2D_DEFAULT_STEPS[env_name] if num_steps is None else num_steps
    values.update(overrides)
    Maze2DGenConfig(**values)  # validate early
    return ml_collections.ConfigDict({"generator": "maze2d", "output": "", **values})
