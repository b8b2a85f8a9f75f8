"""Behaviour cloning on the method protocol: `bc.py`'s goal-conditioned MLP, registered as "bc".

The goal source "auto" picks what the stack's comparison picks: no goal for return-conditioned
(locomotion) data; for Maze2D the dataset's goals when it has them, else hindsight goals.
"""

from __future__ import annotations

import flax.struct
import jax

from dstacks_jax.baselines import recipes
from dstacks_jax.baselines.bc import (GOAL_SOURCES, BCConfig, bc_policy, init_bc, make_bc_data,
                                      make_bc_update, validate_bc_config)
from dstacks_jax.baselines.method import (MethodData, MethodSpec, OfflineMethod,
                                          check_goal_source, register)
from dstacks_jax.configs import ConfigError


@recipes.recipe_config(recipes.BC)
class BCMethodConfig:
    """BCConfig's fields plus the goal source ("auto" | "dataset" | "hindsight" | "none")."""

    hidden_sizes: tuple[int, ...]
    activation: str
    learning_rate: float
    batch_size: int
    steps_per_call: int
    goal_source: str
    hindsight_horizon: int

    def bc_config(self) -> BCConfig:
        return BCConfig(hidden_sizes=tuple(self.hidden_sizes), activation=self.activation,
                        learning_rate=self.learning_rate, batch_size=self.batch_size,
                        steps_per_call=self.steps_per_call,
                        hindsight_horizon=self.hindsight_horizon)


@flax.struct.dataclass
class BCState:
    params: dict
    opt_state: tuple


def resolve_goal_source(goal_source: str, data: MethodData) -> str:
    if goal_source == "auto":
        if data.goal_kind == "return":
            return "none"
        return "dataset" if data.train.goals is not None else "hindsight"
    if goal_source not in GOAL_SOURCES:
        raise ConfigError(f"method_config.goal_source={goal_source!r} is not one of "
                          f"{['auto', *GOAL_SOURCES]}")
    return check_goal_source(goal_source, data)


def make_bc_method(cfg: BCMethodConfig, data: MethodData) -> OfflineMethod:
    bc_cfg = cfg.bc_config()
    try:
        validate_bc_config(bc_cfg)
    except ValueError as e:
        raise ConfigError(str(e).replace("BCConfig.", "method_config.")) from None
    goal_source = resolve_goal_source(cfg.goal_source, data)
    table = make_bc_data(data.train, data.normalizers, goal_source)
    optimizer, update = make_bc_update(bc_cfg, table)

    def init(key: jax.Array) -> BCState:
        params = init_bc(bc_cfg, table, key)
        return BCState(params=params, opt_state=optimizer.init(params))

    def train_steps(state: BCState, key: jax.Array):
        # `update` is jitted with the table as an argument (not a constant baked into the program).
        params, opt_state, loss = update(state.params, state.opt_state, table, key)
        return BCState(params=params, opt_state=opt_state), {"policy/loss": loss}

    def policy(state: BCState):
        return bc_policy(state.params, bc_cfg, data.normalizers, goal_source)

    return OfflineMethod(init=init, train_steps=train_steps, policy=policy)


SPEC = register(MethodSpec(name="bc", config_type=BCMethodConfig, make_method=make_bc_method))
