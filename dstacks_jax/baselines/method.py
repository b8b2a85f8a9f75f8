"""The protocol every offline-RL baseline implements, and the registry of methods.

A method module (bc_method.py, dt.py, iql.py, cql.py, ...) defines a frozen config dataclass and
`make_method(cfg, data) -> OfflineMethod`, and registers a `MethodSpec`:

    register(MethodSpec(name="iql", config_type=IQLConfig, make_method=make_iql))

The runner (`dstacks_jax.baselines.runner`) then, for any registered method: builds `MethodData`
with the stack's data pipeline (same dataset loading, env adaptation, normalisers), calls
`init(key)` once, calls the jitted `train_steps(state, key)` repeatedly (each call runs
`cfg.steps_per_call` optimiser steps in one `lax.scan`, sampling batches on the device from
arrays the method closed over at make time), checkpoints the train-state pytree with orbax, and
evaluates `policy(state)` with the batched `envs.evaluate`.

Units: `MethodData.train` / `validation` are raw (env units, already occluded / action-mapped for
the evaluation env); `normalizers` are fitted on the training split, so a method may use them or
not (its recipe says which). A `Policy` takes and returns env units.
"""

from __future__ import annotations

import types
from typing import Any, Callable, Mapping, NamedTuple, Sequence

import jax

from dstacks_jax.configs import ConfigError
from dstacks_jax.data.episodes import Episodes
from dstacks_jax.data.normalizers import DataNormalizers
from dstacks_jax.envs.evaluate import Policy

GOAL_KINDS = ("return", "position")


class MethodData(NamedTuple):
    """What the shared data pipeline gives every method.

    train: the training split (raw units; POMDP-occluded / action-mapped as the eval env needs).
    validation: the held-out episodes (data.val_fraction > 0), else None.
    normalizers: fitted on `train` (data.normalizer kind; goal_obs_dims set for "position" goals).
    env_name: the dataset name, e.g. "hopper-medium", "maze2d-umaze" (scoring, target returns).
    goal_kind: "return" (locomotion: return-to-go) or "position" (Maze2D: a target (x, y) in the
      observation dims `normalizers.goal_obs_dims`).
    gamma: discount of returns-to-go; returns_scale / reward_scale: the data config's divisors.
    episode_length: the evaluation env's horizon (DT's timestep table must cover it).
    """

    train: Episodes
    validation: Episodes | None
    normalizers: DataNormalizers
    env_name: str
    goal_kind: str
    gamma: float
    returns_scale: float
    reward_scale: float
    episode_length: int = 1000


class OfflineMethod(NamedTuple):
    """What a method module's make_method(cfg, data) returns.

    init(key) -> train state (any pytree of arrays).
    train_steps(state, key) -> (state, metrics): jitted; cfg.steps_per_call optimiser steps in
      one lax.scan; metrics: a flat dict of scalar arrays (e.g. {"loss": ..., "q_loss": ...}).
      Deterministic given (state, key): the runner derives the key from the step, so a resumed
      run repeats an uninterrupted one exactly.
    policy(state) -> envs.evaluate.Policy acting in env units.
    derived: settings the method derived from its data (e.g. the target return it conditions
      on); eval.json records them.
    """

    init: Callable[[jax.Array], Any]
    train_steps: Callable[[Any, jax.Array], tuple[Any, dict]]
    policy: Callable[[Any], Policy]
    derived: Mapping[str, Any] = types.MappingProxyType({})


class MethodSpec(NamedTuple):
    """One registered method.

    name: the registry key (the experiment's `method`).
    config_type: a frozen dataclass whose every field has a default (the experiment's
      `method_config` section sets them), with an int field `steps_per_call`: optimiser steps per
      train_steps call; the runner counts steps with it, and train.steps / log_every /
      checkpoint_every must be multiples of it.
    make_method(cfg, data) -> OfflineMethod; validates cfg, raising ConfigError naming the field.
    evaluation_fields: config fields that only evaluation reads (e.g. a target return): a
      checkpoint trained with other values may be resumed or evaluated with these.
    """

    name: str
    config_type: type
    make_method: Callable[[Any, MethodData], OfflineMethod]
    evaluation_fields: tuple[str, ...] = ()


METHODS: dict[str, MethodSpec] = {}


def register(spec: MethodSpec) -> MethodSpec:
    """Adds `spec` to METHODS; registering another spec under a taken name is an error (the same
    spec again, e.g. a re-imported module, is a no-op)."""
    existing = METHODS.get(spec.name)
    if existing is not None and existing.config_type.__qualname__ != spec.config_type.__qualname__:
        raise ValueError(f"method {spec.name!r} is already registered "
                         f"(config {existing.config_type.__qualname__})")
    METHODS[spec.name] = spec
    return spec


def get_method(name: str) -> MethodSpec:
    """The registered spec of `name`, loading the built-in methods first; ConfigError otherwise."""
    from dstacks_jax.baselines import load_builtin_methods

    load_builtin_methods()
    if name not in METHODS:
        raise ConfigError(f"method {name!r} is not registered; registered methods: "
                          f"{sorted(METHODS)}")
    return METHODS[name]


def check_goal_kind(goal_kind: str) -> str:
    if goal_kind not in GOAL_KINDS:
        raise ConfigError(f"goal_kind={goal_kind!r} is not one of {list(GOAL_KINDS)}")
    return goal_kind


def check_goal_source(goal_source: str, data: MethodData) -> str:
    """A goal source other than "none" needs positional goals: ConfigError on return-conditioned
    (locomotion) data."""
    if goal_source != "none" and data.goal_kind == "return":
        raise ConfigError(f"method_config.goal_source={goal_source!r} needs a positional goal "
                          f"(Maze2D); {data.env_name} is return-conditioned: use 'none'")
    return goal_source


def check_fields(cfg: Any, *, sizes: Sequence[str] = (), at_least_one: Sequence[str] = (),
                 positive: Sequence[str] = (), unit_interval: Sequence[str] = (),
                 non_negative: Sequence[str] = ()) -> None:
    """The range checks of a method config: ConfigError naming the first field (as
    method_config.<field>) out of its range. sizes: non-empty tuples of ints >= 1 (hidden
    sizes); at_least_one: >= 1; positive: > 0; unit_interval: in [0, 1]; non_negative: >= 0."""
    for name in sizes:
        value = getattr(cfg, name)
        if not value or any(int(h) < 1 for h in value):
            raise ConfigError(f"method_config.{name} must be positive, got {value}")
    checks = ((at_least_one, lambda v: v >= 1, ">= 1"), (positive, lambda v: v > 0, "> 0"),
              (unit_interval, lambda v: 0.0 <= v <= 1.0, "in [0, 1]"),
              (non_negative, lambda v: v >= 0, ">= 0"))
    for names, ok, text in checks:
        for name in names:
            if not ok(getattr(cfg, name)):
                raise ConfigError(f"method_config.{name} must be {text}, got "
                                  f"{getattr(cfg, name)}")
