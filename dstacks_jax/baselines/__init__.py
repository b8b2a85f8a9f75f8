"""Offline-RL baselines of the paper on one protocol (`method.py`), trained and evaluated by one
runner (`runner.py`) on the stack's data pipeline: behaviour cloning, Decision Transformer, IQL,
CQL (and any other method module that registers itself), plus a random policy and the
stack-vs-BC comparison at equal wall time (`compare.py`).

    from dstacks_jax.baselines import METHODS, get_method
    spec = get_method("iql")          # MethodSpec(name, config_type, make_method)
"""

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
from dstacks_jax.baselines.method import (METHODS, MethodData, MethodSpec, OfflineMethod,
                                          get_method, register)


def load_builtin_methods() -> None:
    """Imports the method modules of this package so that they register themselves (idempotent).

    Decision Diffuser and Diffuser are optional: where their modules are absent, `get_method`
    reports them as not registered.
    """
    from dstacks_jax.baselines import bc_method, cql, dt, iql  # noqa: F401 (they register)

    for optional in ("decision_diffuser", "diffuser"):
        try:
            if optional == "decision_diffuser":
                import dstacks_jax.baselines.decision_diffuser  # noqa: F401
            else:
                import dstacks_jax.baselines.diffuser  # noqa: F401
        except ModuleNotFoundError as e:
            if e.name != f"dstacks_jax.baselines.{optional}":
                raise


__all__ = [
    "GOAL_SOURCES", "BCConfig", "BCData", "BCResult", "bc_policy", "init_bc", "make_bc_data",
    "make_bc_update", "random_policy", "train_bc", "validate_bc_config", "METHODS", "MethodData",
    "MethodSpec", "OfflineMethod", "get_method", "register", "load_builtin_methods",
]
