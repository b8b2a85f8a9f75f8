"""Several processes (hosts), one program: placing host data on a global mesh.

Multi-host JAX runs the same program in every process after `jax.distributed.initialize(...)`;
`jax.devices()` then lists every process's devices, but each process can only write to its own
(`jax.local_devices()`). A jitted step over a global mesh needs global arrays as inputs: every
process builds the same host values (same seed, same dataset file) and `replicate` turns them
into arrays replicated over the mesh. With one process it is a plain `device_put`.

    jax.distributed.initialize(coordinator_address="host0:1234", num_processes=2, process_id=i)
    mesh = train.data_mesh()                      # every process's devices
    state, dataset = distributed.replicate((state, dataset), mesh)
    step = train.make_train_step(stack, train_cfg, mesh)
    state, metrics = step(state, dataset)         # the batch is split over all hosts' devices
"""

from __future__ import annotations

from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec


def replicate(tree: Any, mesh: Mesh) -> Any:
    """Every leaf of `tree` (host or device values, identical in every process) as a global
    jax.Array replicated over `mesh`."""
    sharding = NamedSharding(mesh, PartitionSpec())
    if jax.process_count() == 1:
        return jax.device_put(tree, sharding)
    return jax.tree_util.tree_map(
        lambda x: jax.make_array_from_process_local_data(sharding, np.asarray(x)), tree)


def local_value(tree: Any) -> Any:
    """Host numpy copies of replicated global arrays (this process's first shard of each)."""
    def fetch(x):
        if isinstance(x, jax.Array) and not x.is_fully_addressable:
            return np.asarray(x.addressable_data(0))
        return np.asarray(x)
    return jax.tree_util.tree_map(fetch, tree)


def is_main_process() -> bool:
    """True in the process that writes files (process 0; the only one without multi-host)."""
    return jax.process_index() == 0


__all__ = ["is_main_process", "local_value", "replicate"]
