"""Plain MLP (reward MLP [o_t, G] -> r_t, inverse dynamics [o_t, o_{t+1}, G] -> a_t)."""

from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import flax.linen as nn

from dstacks_jax.nets.embeddings import mish

# Activation registry: look-up by name goes through this dict only.
ACTIVATIONS: dict[str, Callable[[jax.Array], jax.Array]] = {
    "relu": nn.relu,
    "mish": mish,
    "gelu": nn.gelu,
    "silu": nn.silu,
    "tanh": jnp.tanh,
}


def get_activation(name: str) -> Callable[[jax.Array], jax.Array]:
    """Activation function by registry name; unknown names raise ValueError listing the known ones."""
    if name not in ACTIVATIONS:
        raise ValueError(f"unknown activation {name!r}; known: {sorted(ACTIVATIONS)}")
    return ACTIVATIONS[name]


class MLP(nn.Module):
    """Dense -> activation for each hidden size, then Dense(out_dim) in float32.

    x: [..., d] -> [..., out_dim] float32.
    """

    hidden_sizes: Sequence[int] = (256, 256)
    out_dim: int = 1
    activation: str = "relu"
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        act = get_activation(self.activation)
        if any(int(n) <= 0 for n in self.hidden_sizes) or self.out_dim <= 0:
            raise ValueError(f"MLP: hidden_sizes and out_dim must be positive, got hidden_sizes="
                             f"{tuple(self.hidden_sizes)}, out_dim={self.out_dim}")
        h = x.astype(self.dtype)
        for n in self.hidden_sizes:
            h = act(nn.Dense(int(n), dtype=self.dtype, param_dtype=jnp.float32)(h))
        return nn.Dense(self.out_dim, dtype=jnp.float32, param_dtype=jnp.float32)(h.astype(jnp.float32))
