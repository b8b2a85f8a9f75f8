"""Bias addition with a backward pass that reduces over the sequence axis first, and the dense
layer built on it (a drop-in for `flax.linen.Dense`).

Why: the bias gradient of a [B, L, F] activation is a sum over all B x L rows down to F columns.
XLA emits that as one reduction kernel which, with F of 64-192, runs on a few thread blocks and
is slow on a GPU. Here the sum runs over L first ([B, F] partial sums, enough blocks to fill the
device) and then over B, with an optimisation barrier between the two so that XLA does not merge
them back into one reduction. LayerNorm (nets/layer_norm.py), GroupNorm (nets/group_norm.py) and
the convolutions (nets/conv.py) use the same two-stage sum. Measurements: docs/performance.md.
"""

from __future__ import annotations

from functools import partial
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp


def sum_to_trailing(x: jax.Array, trailing_ndim: int) -> jax.Array:
    """Sums x [..., L, *F] (F: its last `trailing_ndim` axes) down to [*F] in float32: over L
    first, then over the other leading axes. With one leading axis or none, one plain sum."""
    x = x.astype(jnp.float32)
    features = x.shape[x.ndim - trailing_ndim:]
    leading = x.ndim - trailing_ndim
    if leading < 2:
        return jnp.sum(x, axis=tuple(range(leading)))
    partial_sums = jnp.sum(x, axis=leading - 1)  # [..., *F]
    partial_sums = jax.lax.optimization_barrier(partial_sums)
    return jnp.sum(partial_sums.reshape((-1,) + features), axis=0)


def broadcast_to_rank(vector: jax.Array, ndim: int) -> jax.Array:
    """[*F] -> [1, ..., 1, *F] (explicit: the tests forbid implicit rank promotion)."""
    return vector.reshape((1,) * (ndim - vector.ndim) + vector.shape)


def add_bias(x: jax.Array, bias: jax.Array) -> jax.Array:
    """x [..., *F] + bias [*F], broadcast over x's leading axes, in x's dtype."""
    return _add_bias(bias.ndim, jnp.dtype(bias.dtype), x, bias)


@partial(jax.custom_vjp, nondiff_argnums=(0, 1))
def _add_bias(bias_ndim: int, bias_dtype: Any, x: jax.Array, bias: jax.Array) -> jax.Array:
    return x + broadcast_to_rank(bias, x.ndim).astype(x.dtype)


def _add_bias_fwd(bias_ndim, bias_dtype, x, bias):
    return _add_bias(bias_ndim, bias_dtype, x, bias), None


def _add_bias_bwd(bias_ndim, bias_dtype, _, grad_out):
    return grad_out, sum_to_trailing(grad_out, bias_ndim).astype(bias_dtype)


_add_bias.defvjp(_add_bias_fwd, _add_bias_bwd)


class Dense(nn.Module):
    """`flax.linen.Dense(features, dtype, param_dtype)` with the bias gradient above: the same
    parameters ("kernel" [d_in, features], LeCun normal; "bias" [features], zeros), the same
    PRNG streams, and inputs, kernel and bias cast to `dtype` as flax does.
    x: [..., d_in] -> [..., features]."""

    features: int
    dtype: Any = jnp.float32
    param_dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        kernel = self.param("kernel", nn.initializers.lecun_normal(),
                            (x.shape[-1], self.features), self.param_dtype)
        bias = self.param("bias", nn.initializers.zeros_init(), (self.features,),
                          self.param_dtype)
        y = jax.lax.dot_general(x.astype(self.dtype), kernel.astype(self.dtype),
                                (((x.ndim - 1,), (0,)), ((), ())))
        return add_bias(y, bias.astype(self.dtype))
