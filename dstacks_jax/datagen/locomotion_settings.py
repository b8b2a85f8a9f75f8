"""Typed, frozen settings of the locomotion dataset generator (behaviour-policy rollouts)."""

from __future__ import annotations

import dataclasses
import os
from typing import Any, Mapping

from dstacks_jax.datagen.validation import (PHYSICS_CHOICES, check_choice, check_int,
                                            generator_fields)

LOCOMOTION_ENV_NAMES = ("hopper", "walker2d", "halfcheetah")
LOCOMOTION_KINDS = ("random", "medium", "medium-replay", "medium-expert", "expert")
# D4RL's sizes (steps); medium-replay is as large as what the learner collected until it
# reached medium (recorded in behaviour.json), so it has no fixed default.
LOCOMOTION_DEFAULT_STEPS = {"random": 1_000_000, "medium": 1_000_000, "expert": 1_000_000,
                            "medium-expert": 2_000_000}


def repo_root() -> str:
    """The checkout holding this package (results/ lives there)."""
    return os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def default_policy_dir(env_name: str) -> str:
    """results/behaviour/<env>/ of this checkout, where the GPU-trained policies are committed."""
    return os.path.join(repo_root(), "results", "behaviour", env_name)


@dataclasses.dataclass(frozen=True)
class LocomotionGenConfig:
    """D4RL-style locomotion dataset by rollouts of stored behaviour policies.

    Attributes:
      env_name: one of LOCOMOTION_ENV_NAMES.
      kind: one of LOCOMOTION_KINDS.
      num_steps: total steps; 0 means D4RL's size (1M; 2M for medium-expert; for medium-replay
        the env steps the learner collected until medium, from behaviour.json). For
        medium-replay a positive value scales every snapshot's share proportionally.
      seed: root PRNG seed; same config and policy files -> identical arrays.
      num_envs: parallel continuous streams (vmapped); stream i depends only on (seed, kind, i).
      chunk_steps: steps per env per compiled `lax.scan` call (progress is reported per chunk).
      physics: "cpu" (MuJoCo C in float64, the policy on the CPU device: the same numbers on
        one machine with the same library versions; another CPU may differ, docs/datasets.md)
        or "mjx" (accelerators).
      policy_dir: directory with behaviour.json and the .msgpack files; "" = results/behaviour/
        <env_name>/ of this checkout.
      deterministic: False (D4RL: actions sampled from the SAC policy's tanh-Gaussian) or True
        (the mode, tanh(mean)). Ignored for random (uniform actions in [-1, 1]).
      max_episode_steps: time limit; an episode reaching it ends with timeouts=True (D4RL: 1000).
    """

    env_name: str = "hopper"
    kind: str = "medium"
    num_steps: int = 0
    seed: int = 0
    num_envs: int = 64
    chunk_steps: int = 1000
    physics: str = "cpu"
    policy_dir: str = ""
    deterministic: bool = False
    max_episode_steps: int = 1000

    def __post_init__(self):
        check_choice("env_name", self.env_name, LOCOMOTION_ENV_NAMES)
        check_choice("kind", self.kind, LOCOMOTION_KINDS)
        check_choice("physics", self.physics, PHYSICS_CHOICES)
        check_int("num_steps", self.num_steps, minimum=0)
        check_int("seed", self.seed, minimum=0)
        for name in ("num_envs", "chunk_steps", "max_episode_steps"):
            check_int(name, getattr(self, name), minimum=1)
        if not isinstance(self.deterministic, bool):
            raise ValueError(f"deterministic: expected a bool, got {self.deterministic!r}")
        if self.kind == "medium-expert" and self.num_steps % 2:
            raise ValueError(f"num_steps: medium-expert needs an even number (half medium, half "
                             f"expert), got {self.num_steps}")

    @property
    def dataset_name(self) -> str:
        """Registry name, e.g. 'hopper-medium-replay'."""
        return f"{self.env_name}-{self.kind}"

    @property
    def resolved_policy_dir(self) -> str:
        return os.path.expanduser(self.policy_dir) if self.policy_dir else default_policy_dir(
            self.env_name)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_mapping(cls, cfg: Any) -> "LocomotionGenConfig":
        """A ConfigDict or dict -> config; 'output' / 'generator' ignored, other unknown keys
        raise ValueError naming them."""
        return cls(**generator_fields(cls, cfg, "locomotion"))


def as_locomotion_config(config: LocomotionGenConfig | Mapping | Any) -> LocomotionGenConfig:
    if isinstance(config, LocomotionGenConfig):
        return config
    return LocomotionGenConfig.from_mapping(config)


def locomotion_config_dict(env_name: str, kind: str, **overrides: Any):
    """An experiment ConfigDict with every LocomotionGenConfig field, generator='locomotion' and
    output='' (empty: `$DSTACKS_DATA/<env>-<kind>[-<N>steps][-seed<S>].hdf5`)."""
    import ml_collections  # only experiment files need it

    values = LocomotionGenConfig(env_name=env_name, kind=kind).to_dict()
    values.update(overrides)
    LocomotionGenConfig(**values)  # validate early
    return ml_collections.ConfigDict({"generator": "locomotion", "output": "", **values})


__all__ = [
    "LOCOMOTION_DEFAULT_STEPS", "LOCOMOTION_ENV_NAMES", "LOCOMOTION_KINDS", "LocomotionGenConfig",
    "as_locomotion_config", "default_policy_dir", "locomotion_config_dict", "repo_root",
]
