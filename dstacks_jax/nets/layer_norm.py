"""LayerNorm over the last axis with a hand-written backward pass, a drop-in for flax's.

Why: XLA fuses the LayerNorm backward into one kernel that also reduces the scale and bias
gradients over all B x L rows; a reduction that keeps only 64-128 columns runs on a handful of
thread blocks on a GPU. Here the backward reduces over the sequence axis first (B x C partial
sums, enough blocks to fill the device) and then over the batch; the optimisation barrier
between the two keeps XLA from merging them back into one reduction. Measurements:
docs/performance.md.

Same parameters as `flax.linen.LayerNorm` (names "scale" and "bias", shapes [C], ones / zeros,
epsilon 1e-6), so checkpoints are unchanged. Statistics and the affine map run in float32; the
output is cast to `dtype`. The variance is the two-pass mean((x - mean)^2).
"""

from __future__ import annotations

from functools import partial
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from dstacks_jax.nets.bias import broadcast_to_rank, sum_to_trailing


def _normalize(x: jax.Array, epsilon: float) -> tuple[jax.Array, jax.Array]:
    centred = x - jnp.mean(x, axis=-1, keepdims=True)
    rstd = jax.lax.rsqrt(jnp.mean(jnp.square(centred), axis=-1, keepdims=True) + epsilon)
    return centred * rstd, rstd


def normalized_input_grad(grad_normalized: jax.Array, normalized: jax.Array, rstd: jax.Array,
                          axes: tuple[int, ...]) -> jax.Array:
    """The gradient for x of normalized = (x - mean(x)) * rstd, statistics over `axes`."""
    mean = lambda v: jnp.mean(v, axis=axes, keepdims=True)
    return rstd * (grad_normalized - mean(grad_normalized)
                   - normalized * mean(grad_normalized * normalized))


def scale_and_bias(module: nn.Module, features: int) -> tuple[jax.Array, jax.Array]:
    """A norm's flax parameters ("scale" ones, "bias" zeros, [features]) in float32."""
    scale = module.param("scale", nn.initializers.ones, (features,), module.param_dtype)
    bias = module.param("bias", nn.initializers.zeros, (features,), module.param_dtype)
    return scale.astype(jnp.float32), bias.astype(jnp.float32)


@partial(jax.custom_vjp, nondiff_argnums=(3,))
def layer_norm(x: jax.Array, scale: jax.Array, bias: jax.Array, epsilon: float) -> jax.Array:
    """(x - mean) / sqrt(var + epsilon) * scale + bias over the last axis; all float32."""
    return _layer_norm_fwd(x, scale, bias, epsilon)[0]


def _layer_norm_fwd(x, scale, bias, epsilon):
    normalized, rstd = _normalize(x, epsilon)
    return (normalized * broadcast_to_rank(scale, x.ndim) + broadcast_to_rank(bias, x.ndim),
            (normalized, rstd, scale))


def _layer_norm_bwd(epsilon, residuals, grad_out):
    normalized, rstd, scale = residuals
    grad_normalized = grad_out * broadcast_to_rank(scale, grad_out.ndim)
    grad_x = normalized_input_grad(grad_normalized, normalized, rstd, (-1,))
    return grad_x, sum_to_trailing(grad_out * normalized, 1), sum_to_trailing(grad_out, 1)


layer_norm.defvjp(_layer_norm_fwd, _layer_norm_bwd)


class LayerNorm(nn.Module):
    """`flax.linen.LayerNorm()` with the backward pass above; x: [..., C] -> [..., C] in `dtype`."""

    epsilon: float = 1e-6
    dtype: Any = jnp.float32
    param_dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        scale, bias = scale_and_bias(self, x.shape[-1])
        return layer_norm(x.astype(jnp.float32), scale, bias, self.epsilon).astype(self.dtype)
