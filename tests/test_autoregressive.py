"""Autoregressive sampler and teacher-forcing loss on known causal predictors."""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dstacks_jax.generative import autoregressive_sample, teacher_forcing_loss

B, L, D = 3, 9, 2


def make_causal_linear(key):
    """predictions[:, i] = tanh(W @ sum(buffer[:, :i]) / (i + 1) + b): depends on the prefix only."""
    w = 0.8 * jax.random.normal(key, (D, D))
    b = jnp.array([0.3, -0.1])

    def predict_fn(buffer, key):
        del key
        prefix_sum = jnp.cumsum(buffer, axis=1) - buffer  # exclusive: positions < i
        count = jnp.arange(1, buffer.shape[1] + 1, dtype=buffer.dtype)[None, :, None]
        return jnp.tanh(jnp.einsum("bld,ed->ble", prefix_sum / count, w) + b[None, None, :])

    def reference(buffer, start, num_steps):
        """The slow Python loop: one full forward per written position."""
        buf = np.array(buffer)
        for s in range(num_steps):
            i = start + s
            if 0 <= i < buf.shape[1]:
                buf[:, i] = np.asarray(predict_fn(jnp.asarray(buf), None))[:, i]
        return buf

    return predict_fn, reference


@pytest.mark.parametrize("start,num_steps", [(0, L), (2, 4), (5, 4), (7, 6), (9, 2), (-2, 4)])
def test_matches_python_loop_reference(key, start, num_steps):
    predict_fn, reference = make_causal_linear(key)
    buffer = jax.random.normal(jax.random.fold_in(key, 1), (B, L, D))
    out = autoregressive_sample(predict_fn, buffer, start, key, num_steps=num_steps)
    assert out.shape == (B, L, D)
    np.testing.assert_allclose(out, reference(buffer, start, num_steps), rtol=1e-5, atol=1e-6)
    lo = max(start, 0)
    # Positions < start (and beyond the written window) are untouched, bit for bit.
    assert jnp.array_equal(out[:, :lo], buffer[:, :lo])
    hi = min(max(start + num_steps, 0), L)
    assert jnp.array_equal(out[:, hi:], buffer[:, hi:])


def test_teacher_forcing_reproduces_sampled_positions(key):
    predict_fn, _ = make_causal_linear(key)
    buffer = jax.random.normal(jax.random.fold_in(key, 1), (B, L, D))
    start, num_steps = 3, 5
    out = autoregressive_sample(predict_fn, buffer, start, key, num_steps=num_steps)
    again = predict_fn(out, key)  # one teacher-forced pass over the sampled buffer
    np.testing.assert_allclose(again[:, start:start + num_steps], out[:, start:start + num_steps],
                               rtol=1e-5, atol=1e-6)
    weights = jnp.zeros((B, L)).at[:, start:start + num_steps].set(1.0)
    loss, metrics = teacher_forcing_loss(again, out, weights)
    assert float(loss) < 1e-10 and float(metrics["weight_sum"]) == B * num_steps * D


def test_noise_scale_adds_gaussian_noise(key):
    predict_fn, _ = make_causal_linear(key)
    buffer = jnp.zeros((512, L, D))
    start, scale = 2, 0.3
    out = autoregressive_sample(predict_fn, buffer, start, key, num_steps=L, noise_scale=scale)
    residual = np.asarray(out - predict_fn(out, key))[:, start:]
    assert abs(residual.std() / scale - 1.0) < 0.05 and abs(residual.mean()) < 0.01
    assert jnp.array_equal(out[:, :start], buffer[:, :start])
    # Per-example noise scale [B]: a zero scale gives the deterministic rollout.
    scales = jnp.zeros((512,)).at[0].set(1.0)
    out2 = autoregressive_sample(predict_fn, buffer, start, key, num_steps=L, noise_scale=scales)
    clean = autoregressive_sample(predict_fn, buffer, start, key, num_steps=L)
    assert jnp.array_equal(out2[1:], clean[1:]) and not jnp.array_equal(out2[0], clean[0])


def test_predict_fn_gets_fresh_keys(key):
    """A stochastic predict_fn receives a different key at every step."""
    def predict_fn(buffer, key):
        return jnp.broadcast_to(jax.random.normal(key, (1, 1, D)), buffer.shape)

    out = autoregressive_sample(predict_fn, jnp.zeros((1, L, D)), 0, key, num_steps=L)
    assert len(np.unique(np.asarray(out[0, :, 0]))) == L
    # Steps past the end are skipped, not clamped onto the last position.
    short = autoregressive_sample(predict_fn, jnp.zeros((1, L, D)), L - 2, key, num_steps=2)
    long = autoregressive_sample(predict_fn, jnp.zeros((1, L, D)), L - 2, key, num_steps=6)
    assert jnp.array_equal(short, long) and not jnp.array_equal(long[:, -1], long[:, -2])


def test_traced_start_does_not_recompile(key):
    predict_fn, reference = make_causal_linear(key)
    buffer = jax.random.normal(jax.random.fold_in(key, 1), (B, L, D))

    @jax.jit
    @chex.assert_max_traces(n=1)
    def sample(buffer, start, key, scale):
        return autoregressive_sample(predict_fn, buffer, start, key, num_steps=4, noise_scale=scale)

    for start in (0, 3, 6, 8, 20):
        out = sample(buffer, jnp.int32(start), key, 0.0)
        np.testing.assert_allclose(out, reference(buffer, start, 4), rtol=1e-5, atol=1e-6)
    sample(buffer, jnp.int32(1), key, 0.5)  # a traced noise scale does not retrace either
    # vmap over a batch of starts (e.g. environments at different times).
    starts = jnp.array([0, 4, 8])
    outs = jax.vmap(lambda s: autoregressive_sample(predict_fn, buffer, s, key, num_steps=4))(starts)
    for s, o in zip([0, 4, 8], outs):
        np.testing.assert_allclose(o, reference(buffer, s, 4), rtol=1e-5, atol=1e-6)


def test_teacher_forcing_loss_weights():
    pred = jnp.zeros((2, 3, 2))
    target = jnp.ones((2, 3, 2)).at[:, 2].set(3.0)
    w = jnp.ones((2, 3)).at[:, 2].set(0.0)
    loss, _ = teacher_forcing_loss(pred, target, w)
    assert float(loss) == pytest.approx(1.0)
    loss, _ = teacher_forcing_loss(pred, target, jnp.ones((2, 3, 2)))
    assert float(loss) == pytest.approx((4 * 1.0 + 2 * 9.0) / 6)
    loss, _ = teacher_forcing_loss(pred, target, jnp.zeros((2, 3)))
    assert float(loss) == 0.0
    with pytest.raises(ValueError, match="weights"):
        teacher_forcing_loss(pred, target, jnp.ones((2,)))


def test_bad_inputs_raise(key):
    predict_fn, _ = make_causal_linear(key)
    with pytest.raises(ValueError, match="buffer"):
        autoregressive_sample(predict_fn, jnp.zeros((L, D)), 0, key, num_steps=2)
    with pytest.raises(ValueError, match="num_steps"):
        autoregressive_sample(predict_fn, jnp.zeros((B, L, D)), 0, key, num_steps=-1)
