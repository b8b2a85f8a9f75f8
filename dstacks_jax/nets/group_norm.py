"""GroupNorm with a hand-written backward pass, a drop-in for `flax.linen.GroupNorm` in the U-Net.

Why: XLA fuses the backward pass with the scale / bias gradients, reductions over all B x H rows
that keep only 128-1,024 columns and run on few thread blocks on a GPU. Here those gradients sum
over H first and then over the batch (nets/bias.py: sum_to_trailing), as in nets/layer_norm.py.
Measurements: docs/performance.md.

Same parameters as flax's ("scale" ones, "bias" zeros, shapes [C]), epsilon 1e-6, statistics over
every axis but the batch within each of `num_groups` channel groups, flax's fast variance
(E[x^2] - E[x]^2, clipped at 0) so the forward pass matches flax's. All float32 inside; the
output is cast to `dtype`.
"""

from __future__ import annotations

from functools import partial
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from dstacks_jax.nets.bias import broadcast_to_rank, sum_to_trailing
from dstacks_jax.nets.layer_norm import normalized_input_grad, scale_and_bias


def _grouped(x: jax.Array, num_groups: int) -> tuple[jax.Array, tuple[int, ...]]:
    """[B, ..., C] -> [B, ..., G, C/G] and the axes of one group's statistics."""
    grouped = x.reshape(x.shape[:-1] + (num_groups, x.shape[-1] // num_groups))
    return grouped, tuple(range(1, x.ndim - 1)) + (x.ndim,)


@partial(jax.custom_vjp, nondiff_argnums=(3, 4))
def group_norm(x: jax.Array, scale: jax.Array, bias: jax.Array, num_groups: int,
               epsilon: float) -> jax.Array:
    """Group-normalised x * scale + bias; x: [B, ..., C], all float32."""
    return _group_norm_fwd(x, scale, bias, num_groups, epsilon)[0]


def _group_norm_fwd(x, scale, bias, num_groups, epsilon):
    grouped, axes = _grouped(x, num_groups)
    mean = jnp.mean(grouped, axis=axes, keepdims=True)
    variance = jnp.maximum(jnp.mean(jnp.square(grouped), axis=axes, keepdims=True)
                           - jnp.square(mean), 0.0)
    rstd = jax.lax.rsqrt(variance + epsilon)
    normalized = ((grouped - mean) * rstd).reshape(x.shape)
    out = normalized * broadcast_to_rank(scale, x.ndim) + broadcast_to_rank(bias, x.ndim)
    return out, (normalized, rstd, scale)


def _group_norm_bwd(num_groups, epsilon, residuals, grad_out):
    normalized, rstd, scale = residuals
    grad_normalized, axes = _grouped(grad_out * broadcast_to_rank(scale, grad_out.ndim), num_groups)
    normalized_grouped, _ = _grouped(normalized, num_groups)
    grad_x = normalized_input_grad(grad_normalized, normalized_grouped, rstd, axes)
    return (grad_x.reshape(grad_out.shape), sum_to_trailing(grad_out * normalized, 1),
            sum_to_trailing(grad_out, 1))


group_norm.defvjp(_group_norm_fwd, _group_norm_bwd)


class GroupNorm(nn.Module):
    """`flax.linen.GroupNorm(num_groups)` with the backward pass above.
    x: [B, ..., C] (C divisible by num_groups) -> the same shape in `dtype`."""

    num_groups: int = 32
    epsilon: float = 1e-6
    dtype: Any = jnp.float32
    param_dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        features = x.shape[-1]
        if x.ndim < 2 or features % self.num_groups != 0:
            raise ValueError(f"GroupNorm: {features} channels (shape {x.shape}) do not split into "
                             f"{self.num_groups} groups over a batch axis")
        scale, bias = scale_and_bias(self, features)
        return group_norm(x.astype(jnp.float32), scale, bias, self.num_groups,
                          self.epsilon).astype(self.dtype)
