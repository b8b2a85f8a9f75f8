"""Compatibility shim: brax 0.14.2's trainers on jax >= 0.10.

brax 0.14.2's SAC / PPO trainers (and `brax.training.pmap.bcast_local_devices`) call
`jax.device_put_replicated` and `jax.device_put_sharded`, which jax 0.10 removed from its public
namespace: without this shim both trainers crash on jax 0.10 and 0.11.
`install_jax_device_put_shims()` installs our own implementations of the two names on the `jax`
module, and only where they are missing, so a jax that still has them is left untouched.

Both functions return an array whose leading axis has one entry per device, laid out one entry
per device, which is what `jax.pmap` takes as input (brax then `pmap`s over it).
"""

from __future__ import annotations

from typing import Any, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

_AXIS = "devices"


def _leading_axis_sharding(devices: Sequence[Any]):
    """Splits axis 0 of an array over `devices`, one slice each.

    One device: the device itself, not a one-device mesh. jax's new pmap lays its outputs out
    on a mesh named after its own axis ("i" in brax); a jitted program that mixes those with
    arrays on a differently named mesh fails ("mesh should be the same across the entire
    program"), while plain single-device arrays mix with anything.
    """
    devices = list(devices)
    if len(devices) == 1:
        return devices[0]
    return NamedSharding(Mesh(np.asarray(devices), (_AXIS,)), PartitionSpec(_AXIS))


def device_put_replicated(x: Any, devices: Sequence[Any]) -> Any:
    """Pytree x -> the same pytree with every leaf stacked len(devices) times along a new axis 0
    and entry i placed on devices[i]. leaf: [...] -> [len(devices), ...]."""
    devices = list(devices)
    if not devices:
        raise ValueError("devices: expected at least one device, got an empty sequence")
    sharding = _leading_axis_sharding(devices)

    def put(leaf):
        leaf = jnp.asarray(leaf)
        stacked = jnp.broadcast_to(leaf[None], (len(devices),) + leaf.shape)
        return jax.device_put(stacked, sharding)

    return jax.tree.map(put, x)


def device_put_sharded(shards: Sequence[Any], devices: Sequence[Any]) -> Any:
    """Sequence of len(devices) pytrees of equal structure -> one pytree whose leaves stack the
    shards along a new axis 0, shard i placed on devices[i]."""
    shards, devices = list(shards), list(devices)
    if len(shards) != len(devices):
        raise ValueError(f"shards: expected one per device ({len(devices)}), got {len(shards)}")
    if not devices:
        raise ValueError("devices: expected at least one device, got an empty sequence")
    sharding = _leading_axis_sharding(devices)
    stacked = jax.tree.map(lambda *leaves: jnp.stack([jnp.asarray(v) for v in leaves]), *shards)
    return jax.tree.map(lambda leaf: jax.device_put(leaf, sharding), stacked)


def install_jax_device_put_shims() -> list[str]:
    """Installs device_put_replicated / device_put_sharded on `jax` where missing.

    Returns the names it installed ([] when jax still has both). Idempotent.
    """
    installed = []
    for name, fn in (("device_put_replicated", device_put_replicated),
                     ("device_put_sharded", device_put_sharded)):
        # jax >= 0.10 raises AttributeError (a deprecation message) for the removed names.
        if not hasattr(jax, name):
            setattr(jax, name, fn)
            installed.append(name)
    return installed


__all__ = ["device_put_replicated", "device_put_sharded", "install_jax_device_put_shims"]
