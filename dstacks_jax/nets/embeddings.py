"""Small building blocks shared by the networks: the Mish activation and sinusoidal step embeddings."""

import math
import numbers

import jax
import jax.numpy as jnp


def mish(x: jax.Array) -> jax.Array:
    """Mish activation, x * tanh(softplus(x)), elementwise; keeps the input dtype.

    x: [...] -> [...]
    """
    return x * jnp.tanh(jax.nn.softplus(x))


def sinusoidal_embedding(t: jax.Array, dim: int) -> jax.Array:
    """Transformer-style sinusoidal embedding of a batch of (diffusion) steps.

    The first half of the features are sines, the second half cosines, with geometrically spaced
    frequencies from 1 down to 1/10000.

    t: [B] int or float step -> [B, dim] float32.
    """
    if not isinstance(dim, numbers.Integral) or dim < 2 or dim % 2 != 0:
        raise ValueError(f"sinusoidal_embedding: dim must be an even int >= 2, got {dim!r}")
    t = jnp.asarray(t)
    if t.ndim != 1:
        raise ValueError(f"sinusoidal_embedding: t must have shape [B], got shape {t.shape}")
    half = dim // 2
    # Spacing over (half - 1) intervals so the last frequency is exactly 1/10000; guard half == 1.
    scale = math.log(10000.0) / max(half - 1, 1)
    freqs = jnp.exp(-scale * jnp.arange(half, dtype=jnp.float32))
    angles = t.astype(jnp.float32)[:, None] * freqs[None, :]
    return jnp.concatenate([jnp.sin(angles), jnp.cos(angles)], axis=-1)
