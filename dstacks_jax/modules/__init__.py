"""The three modules, each chosen by name through an explicit registry."""

from __future__ import annotations

from dstacks_jax.configs import ConfigError, StackConfig
from dstacks_jax.modules.action import (make_action_diffusion, make_action_mlp,
                                        make_action_transformer)
from dstacks_jax.modules.base import Context, Module, Window
from dstacks_jax.modules.observation import (make_observation_diffusion,
                                             make_observation_transformer)
from dstacks_jax.modules.reward import (make_reward_diffusion, make_reward_mlp,
                                        make_reward_transformer)

REGISTRY = {
    "observation": {
        "diffusion": make_observation_diffusion,
        "transformer": make_observation_transformer,
    },
    "reward": {
        "diffusion": make_reward_diffusion,
        "transformer": make_reward_transformer,
        "mlp": make_reward_mlp,
    },
    "action": {
        "diffusion": make_action_diffusion,
        "transformer": make_action_transformer,
        "mlp": make_action_mlp,
    },
}

MODULE_NAMES = tuple(REGISTRY)


def make_module(role: str, cfg: StackConfig) -> Module:
    """Builds the `role` module (observation | reward | action) of the stack `cfg`."""
    if role not in REGISTRY:
        raise ConfigError(f"unknown module role {role!r}; known: {list(REGISTRY)}")
    kind = getattr(cfg, role).kind
    if kind not in REGISTRY[role]:
        raise ConfigError(f"unknown {role} module {kind!r}; known: {sorted(REGISTRY[role])}")
    return REGISTRY[role][kind](cfg)


__all__ = ["Context", "Module", "Window", "REGISTRY", "MODULE_NAMES", "make_module"]
