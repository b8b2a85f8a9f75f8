"""Behaviour policies on disk, and a pure-JAX rebuild of them that needs no brax training code.

A policy file (`<name>.msgpack`) is `flax.serialization.msgpack_serialize` of a plain dict of
numpy arrays (no pickle):

    {"layers": {"0": {"kernel": [in, out], "bias": [out]}, "1": ..., ...},
     "obs_mean": [obs_dim], "obs_std": [obs_dim]}

and a snapshot sequence file (`replay_snapshots.msgpack`) maps "0000", "0001", ... to such dicts.
`behaviour.json` beside them holds the training config, env steps and measured scores.

The network is brax's SAC policy (`make_sac_networks` with a `tanh_normal` head): observations
normalised as (obs - mean) / std by the trainer's running statistics (no clipping), an MLP with
ReLU between layers and none after the last, whose output [2 * act_dim] splits into loc and a
pre-softplus scale: std = softplus(scale) + MIN_STD, action = tanh(loc + std * N(0, 1)), or
tanh(loc) for the deterministic (mode) action. `from_brax_params` converts brax's parameter
layout ({"params": {"hidden_i": {"kernel", "bias"}}}) into ours.
"""

from __future__ import annotations

import hashlib
import json
import os
from typing import Any, Mapping

import flax.serialization
import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

MIN_STD = 1e-3  # brax NormalTanhDistribution's min_std
POLICY_FILES = {"expert": "expert.msgpack", "medium": "medium.msgpack"}
REPLAY_FILE = "replay_snapshots.msgpack"
INFO_FILE = "behaviour.json"


@flax.struct.dataclass
class PolicyParams:
    """Weights and observation normaliser of one behaviour policy (a pytree of arrays).

    kernels: tuple of [in_i, out_i]; biases: tuple of [out_i]; the last layer outputs
    2 * act_dim. obs_mean, obs_std: [obs_dim].
    """

    kernels: tuple[jax.Array, ...]
    biases: tuple[jax.Array, ...]
    obs_mean: jax.Array
    obs_std: jax.Array

    @property
    def obs_dim(self) -> int:
        return int(self.kernels[0].shape[0])

    @property
    def act_dim(self) -> int:
        return int(self.kernels[-1].shape[1]) // 2

    @property
    def hidden_sizes(self) -> tuple[int, ...]:
        return tuple(int(k.shape[1]) for k in self.kernels[:-1])


def policy_distribution(params: PolicyParams, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
    """obs: [obs_dim] -> (loc [act_dim], std [act_dim]) of the pre-tanh Gaussian."""
    x = (obs - params.obs_mean) / params.obs_std
    last = len(params.kernels) - 1
    for i, (kernel, bias) in enumerate(zip(params.kernels, params.biases)):
        x = jnp.dot(x, kernel, precision=jax.lax.Precision.HIGHEST) + bias
        if i < last:
            x = jax.nn.relu(x)
    loc, pre_scale = jnp.split(x, 2, axis=-1)
    return loc, jax.nn.softplus(pre_scale) + MIN_STD


def policy_action(params: PolicyParams, obs: jax.Array, key: jax.Array,
                  deterministic: bool = False) -> jax.Array:
    """obs: [obs_dim] -> action [act_dim] in (-1, 1). deterministic (static): tanh(loc), the
    mode; else a sample tanh(loc + std * eps), eps ~ N(0, I) drawn from `key`."""
    loc, std = policy_distribution(params, obs)
    if deterministic:
        return jnp.tanh(loc)
    return jnp.tanh(loc + std * jax.random.normal(key, loc.shape))


# ------------------------------------------------------------------------------ conversions
def from_brax_params(normalizer: Any, policy_params: Mapping) -> PolicyParams:
    """brax's (normalizer_params, policy_params) -> PolicyParams (numpy float32 leaves).

    normalizer: brax RunningStatisticsState (or any object / mapping with `mean`, `std`);
    policy_params: {"params": {"hidden_0": {"kernel", "bias"}, ...}}.
    """
    layers = policy_params["params"] if "params" in policy_params else policy_params
    names = sorted(layers, key=lambda n: int(n.rsplit("_", 1)[-1]))
    mean = normalizer["mean"] if isinstance(normalizer, Mapping) else normalizer.mean
    std = normalizer["std"] if isinstance(normalizer, Mapping) else normalizer.std
    f32 = lambda a: np.asarray(a, np.float32)  # noqa: E731
    return PolicyParams(kernels=tuple(f32(layers[n]["kernel"]) for n in names),
                        biases=tuple(f32(layers[n]["bias"]) for n in names),
                        obs_mean=f32(mean), obs_std=f32(std))


def to_state_dict(params: PolicyParams) -> dict:
    """PolicyParams -> the plain dict stored in a policy file (numpy arrays)."""
    return {"layers": {str(i): {"kernel": np.asarray(k, np.float32),
                                "bias": np.asarray(b, np.float32)}
                       for i, (k, b) in enumerate(zip(params.kernels, params.biases))},
            "obs_mean": np.asarray(params.obs_mean, np.float32),
            "obs_std": np.asarray(params.obs_std, np.float32)}


def from_state_dict(state: Mapping, source: str = "<memory>") -> PolicyParams:
    """Inverse of to_state_dict; raises ValueError naming `source` and the bad field."""
    for field in ("layers", "obs_mean", "obs_std"):
        if field not in state:
            raise ValueError(f"{source}: policy field {field!r} missing; found {sorted(state)}")
    layers = state["layers"]
    order = sorted(layers, key=int)
    kernels = tuple(np.asarray(layers[i]["kernel"], np.float32) for i in order)
    biases = tuple(np.asarray(layers[i]["bias"], np.float32) for i in order)
    params = PolicyParams(kernels, biases, np.asarray(state["obs_mean"], np.float32),
                          np.asarray(state["obs_std"], np.float32))
    for i, (k, b) in enumerate(zip(kernels, biases)):
        if k.ndim != 2 or b.shape != (k.shape[1],):
            raise ValueError(f"{source}: layer {i}: kernel {k.shape} / bias {b.shape} mismatch")
        if i and k.shape[0] != kernels[i - 1].shape[1]:
            raise ValueError(f"{source}: layer {i}: input {k.shape[0]} != previous output "
                             f"{kernels[i - 1].shape[1]}")
    if params.obs_mean.shape != (params.obs_dim,) or params.obs_std.shape != (params.obs_dim,):
        raise ValueError(f"{source}: obs_mean / obs_std shapes {params.obs_mean.shape} / "
                         f"{params.obs_std.shape}, expected ({params.obs_dim},)")
    return params


# ------------------------------------------------------------------------------------ files
def save_policy(path: str, params: PolicyParams) -> None:
    with open(path, "wb") as fh:
        fh.write(flax.serialization.msgpack_serialize(to_state_dict(params)))


def load_policy(path: str) -> PolicyParams:
    if not os.path.isfile(path):
        raise FileNotFoundError(f"behaviour policy file {path} not found")
    with open(path, "rb") as fh:
        state = flax.serialization.msgpack_restore(fh.read())
    return from_state_dict(state, path)


def save_snapshots(path: str, snapshots: list[PolicyParams]) -> None:
    state = {f"{i:04d}": to_state_dict(p) for i, p in enumerate(snapshots)}
    with open(path, "wb") as fh:
        fh.write(flax.serialization.msgpack_serialize(state))


def load_snapshots(path: str) -> list[PolicyParams]:
    if not os.path.isfile(path):
        raise FileNotFoundError(f"policy snapshot file {path} not found")
    with open(path, "rb") as fh:
        state = flax.serialization.msgpack_restore(fh.read())
    return [from_state_dict(state[k], f"{path}[{k}]") for k in sorted(state)]


def load_info(policy_dir: str) -> dict:
    path = os.path.join(policy_dir, INFO_FILE)
    if not os.path.isfile(path):
        raise FileNotFoundError(
            f"{path} not found: no behaviour policies in {policy_dir}; train them with "
            f"`python -m dstacks_jax.datagen.behaviour --env <env> --out {policy_dir}` (GPU)")
    with open(path) as fh:
        return json.load(fh)


def file_sha256(path: str) -> str:
    """The sha256 of a file's bytes, read in 4 MiB blocks (dataset files run to hundreds of MB)."""
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 22), b""):
            digest.update(block)
    return digest.hexdigest()


def stack_params(snapshots: list[PolicyParams]) -> PolicyParams:
    """[S] snapshots of equal shapes -> one PolicyParams with leaves [S, ...]."""
    return jax.tree.map(lambda *xs: np.stack(xs), *snapshots)


__all__ = [
    "INFO_FILE", "MIN_STD", "POLICY_FILES", "REPLAY_FILE", "PolicyParams", "file_sha256",
    "from_brax_params", "from_state_dict", "load_info", "load_policy", "load_snapshots",
    "policy_action", "policy_distribution", "save_policy", "save_snapshots", "stack_params",
    "to_state_dict",
]
