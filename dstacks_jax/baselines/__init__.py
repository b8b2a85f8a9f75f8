"""Baselines for the stack: behaviour cloning (goal-conditioned MLP) and a random policy, and
the stack-vs-baselines comparison (`compare_baselines`, in `dstacks_jax.baselines.compare`)."""

from dstacks_jax.baselines.bc import (
    GOAL_SOURCES,
    BCConfig,
    BCData,
    BCResult,
    bc_policy,
    init_bc,
    make_bc_data,
    make_bc_update,
    random_policy,
    train_bc,
    validate_bc_config,
)

__all__ = [
    "GOAL_SOURCES", "BCConfig", "BCData", "BCResult", "bc_policy", "init_bc", "make_bc_data",
    "make_bc_update", "random_policy", "train_bc", "validate_bc_config",
]
