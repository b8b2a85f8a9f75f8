"""Multi-head dot-product attention with the query / key / value projections as one GEMM,
a drop-in for flax's `nn.MultiHeadDotProductAttention`.

Why: flax projects q, k and v with three separate dense layers, so every attention layer runs
three projection GEMMs forward and six backward, each with its own bias-gradient reduction.
Here self-attention multiplies by the three kernels side by side ([B*L, d] x [d, 3d]) and
cross-attention by the key and value kernels side by side: the backward pass has one
input-gradient GEMM and one weight-gradient GEMM per projection group. The bias gradients reduce
over the sequence first (nets/bias.py). Measurements: docs/performance.md.

Parameters, initialisation (same names, shapes, initialisers and PRNG streams) and the dropout
mask (one [Lq, Lk] mask shared over batch and heads, from the same 'dropout' stream) are flax's,
so checkpoints and seeded runs carry over; tests/test_nets.py checks them against flax's module.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import flax.linen as nn

from dstacks_jax.nets.bias import add_bias

_KERNEL_INIT = nn.initializers.lecun_normal()  # flax's default for attention projections


class _DenseGeneralParams(nn.Module):
    """The kernel and bias of a flax `DenseGeneral`, initialised as flax does: the initialiser
    sees the kernel as [prod(kernel_shape[:in_dims]), prod(kernel_shape[in_dims:])], and the
    bias (zeros) has the kernel's output dimensions."""

    kernel_shape: tuple[int, ...]
    in_dims: int

    @nn.compact
    def __call__(self) -> tuple[jax.Array, jax.Array]:
        fan_in = int(np.prod(self.kernel_shape[:self.in_dims]))
        fan_out = int(np.prod(self.kernel_shape[self.in_dims:]))
        kernel = self.param("kernel", lambda key, shape: _KERNEL_INIT(
            key, (fan_in, fan_out), jnp.float32).reshape(shape), self.kernel_shape)
        bias = self.param("bias", nn.initializers.zeros_init(), self.kernel_shape[self.in_dims:])
        return kernel, bias


def _project(x: jax.Array, kernels: list[jax.Array], biases: list[jax.Array],
             dtype: Any) -> list[jax.Array]:
    """x: [B, L, d] -> one [B, L, H, D] per kernel, all from one GEMM."""
    kernel = jnp.stack(kernels, axis=1).astype(dtype)  # [d, P, H, D]
    bias = jnp.stack(biases, axis=0).astype(dtype)  # [P, H, D]
    projected = add_bias(jnp.einsum("bld,dphe->blphe", x.astype(dtype), kernel), bias)
    return [projected[:, :, i] for i in range(len(kernels))]


def attention_weights(query: jax.Array, key: jax.Array, mask: jax.Array | None,
                      dropout_rate: float, dropout_key: jax.Array | None) -> jax.Array:
    """Softmax(q k^T / sqrt(D)) as flax computes it, with flax's broadcast dropout.

    query: [B, Lq, H, D], key: [B, Lk, H, D], mask: [B, 1, Lq, Lk] bool | None
    -> [B, H, Lq, Lk] in query's dtype. dropout_key None: no dropout.
    """
    dtype = query.dtype
    query = query / jnp.sqrt(query.shape[-1]).astype(dtype)
    weights = jnp.einsum("bqhd,bkhd->bhqk", query, key)
    if mask is not None:
        weights = jnp.where(mask, weights, jnp.finfo(dtype).min)
    weights = jax.nn.softmax(weights).astype(dtype)
    if dropout_key is not None and dropout_rate > 0.0:
        keep_prob = 1.0 - dropout_rate
        keep = jax.random.bernoulli(dropout_key, keep_prob, (1, 1) + weights.shape[-2:])
        weights = weights * (keep.astype(dtype) / jnp.asarray(keep_prob, dtype))
    return weights


class FusedMultiHeadAttention(nn.Module):
    """q from x, k / v from `context` (x itself when None), flax's parameter tree
    ({query, key, value, out} x {kernel, bias}).

    x: [B, Lq, d], context: [B, Lk, d] | None, mask: [B, 1, Lq, Lk] bool | None
    -> [B, Lq, out_features] in `dtype`. Dropout on the attention weights draws from the
    'dropout' stream when deterministic=False.
    """

    num_heads: int
    qkv_features: int
    out_features: int
    dropout_rate: float = 0.0
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array, context: jax.Array | None, mask: jax.Array | None,
                 deterministic: bool) -> jax.Array:
        head_dim = self.qkv_features // self.num_heads
        heads = lambda name, d_in: _DenseGeneralParams((d_in, self.num_heads, head_dim), 1,
                                                       name=name)()
        kv_input = x if context is None else context
        (wq, bq), (wk, bk), (wv, bv) = (heads("query", x.shape[-1]),
                                        heads("key", kv_input.shape[-1]),
                                        heads("value", kv_input.shape[-1]))
        if context is None:
            query, key, value = _project(x, [wq, wk, wv], [bq, bk, bv], self.dtype)
        else:
            (query,) = _project(x, [wq], [bq], self.dtype)
            key, value = _project(context, [wk, wv], [bk, bv], self.dtype)
        dropout_key = None
        if self.dropout_rate > 0.0 and not deterministic:
            dropout_key = self.make_rng("dropout")
        weights = attention_weights(query, key, mask, self.dropout_rate, dropout_key)
        attended = jnp.einsum("bhqk,bkhd->bqhd", weights, value)
        w_out, b_out = _DenseGeneralParams((self.num_heads, head_dim, self.out_features), 2,
                                           name="out")()
        return add_bias(jnp.einsum("bqhd,hdo->bqo", attended, w_out.astype(self.dtype)),
                        b_out.astype(self.dtype))
