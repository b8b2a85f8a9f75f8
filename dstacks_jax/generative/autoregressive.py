"""Network-agnostic autoregressive training loss and fixed-buffer sampler.

Convention: `predict_fn(buffer: [B, L, D], key) -> predictions: [B, L, D]`, where predictions[:, i]
depends only on buffer[:, :i] (the caller handles any shift-right / start token). Training is
teacher forcing (predict every position from the true prefix at once); sampling fills a
fixed-size buffer one position per scan step, so there are no dynamic shapes and a traced start
does not recompile. Nothing here is jitted itself: call it inside the caller's `jax.jit`.
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp

PredictFn = Callable[[jax.Array, jax.Array], jax.Array]


def teacher_forcing_loss(
    predictions: jax.Array, targets: jax.Array, weights: jax.Array
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """Weighted MSE normalised by the weight sum.

    predictions, targets: [B, L, D]; weights: [B, L] (per position, shared over D) or [B, L, D].
    loss = sum(w (pred - target)^2) / max(sum(w), 1e-8), w broadcast to [B, L, D].
    """
    if predictions.ndim != 3 or predictions.shape != targets.shape:
        raise ValueError(
            f"predictions and targets must both have shape [B, L, D], got {predictions.shape} "
            f"and {targets.shape}"
        )
    weights = jnp.asarray(weights, predictions.dtype)
    if weights.shape == predictions.shape[:2]:
        weights = weights[:, :, None]
    elif weights.shape != predictions.shape:
        raise ValueError(
            f"weights must have shape {predictions.shape[:2]} or {predictions.shape}, got {weights.shape}"
        )
    w = jnp.broadcast_to(weights, predictions.shape)
    sq = jnp.square(predictions - targets)
    weight_sum = jnp.sum(w)
    loss = jnp.sum(w * sq) / jnp.maximum(weight_sum, 1e-8)
    return loss, {"loss": loss, "mse": jnp.mean(sq), "weight_sum": weight_sum}


def autoregressive_sample(
    predict_fn: PredictFn,
    buffer: jax.Array,
    start: int | jax.Array,
    key: jax.Array,
    *,
    num_steps: int,
    noise_scale: float | jax.Array = 0.0,
) -> jax.Array:
    """Fills buffer[:, start : start + num_steps] one position at a time -> buffer: [B, L, D].

    Step s (one lax.scan of num_steps steps) runs predict_fn on the whole buffer and writes
    position i = start + s with predictions[:, i] + noise_scale * N(0, 1); writes with i outside
    [0, L) are skipped, so positions < start (and a start near the end) are safe. start may be
    traced; num_steps is static. noise_scale: scalar or [B]. Cost: num_steps full forwards.
    """
    if buffer.ndim != 3:
        raise ValueError(f"buffer must have shape [B, L, D], got {buffer.shape}")
    if isinstance(num_steps, bool) or not isinstance(num_steps, int) or num_steps < 0:
        raise ValueError(f"num_steps must be a static int >= 0, got {num_steps!r}")
    batch, length, dim = buffer.shape
    start = jnp.asarray(start, jnp.int32)
    if start.ndim != 0:
        raise ValueError(f"start must be a scalar, got shape {start.shape}")
    scale = jnp.asarray(noise_scale, buffer.dtype)
    if scale.ndim == 1 and scale.shape == (batch,):
        scale = scale[:, None]
    elif scale.ndim != 0:
        raise ValueError(f"noise_scale must be a scalar or have shape [{batch}], got {scale.shape}")
    pred_key, noise_key = jax.random.split(key)

    def step(buf, s):
        i = start + s
        valid = (i >= 0) & (i < length)
        j = jnp.clip(i, 0, length - 1)
        preds = predict_fn(buf, jax.random.fold_in(pred_key, s))
        new = jax.lax.dynamic_index_in_dim(preds, j, axis=1, keepdims=False)  # [B, D]
        noise = jax.random.normal(jax.random.fold_in(noise_key, s), (batch, dim), buf.dtype)
        old = jax.lax.dynamic_index_in_dim(buf, j, axis=1, keepdims=False)
        row = jnp.where(valid, new.astype(buf.dtype) + scale * noise, old)
        buf = jax.lax.dynamic_update_index_in_dim(buf, row, j, axis=1)
        return buf, None

    buffer, _ = jax.lax.scan(step, buffer, jnp.arange(num_steps, dtype=jnp.int32))
    return buffer
