"""Behavioural tests of dstacks_jax.nets: shapes, masking/causality, null condition, dropout, dtypes,
jit / vmap, and the parameter count of the paper-size U-Net."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import chex
import pytest

from dstacks_jax.nets import (
    ACTIVATIONS,
    MLP,
    CausalTransformer,
    EncoderDecoderTransformer,
    TemporalUnet,
    count_params,
    mish,
    sinusoidal_embedding,
    step_tables,
    unet_param_count,
)


def _normal(seed: int, shape) -> jax.Array:
    return jax.random.normal(jax.random.PRNGKey(seed), shape)


# ---------------------------------------------------------------- embeddings


def test_mish_matches_formula():
    x = jnp.linspace(-5.0, 5.0, 11)
    expected = np.asarray(x) * np.tanh(np.log1p(np.exp(np.asarray(x))))
    np.testing.assert_allclose(mish(x), expected, rtol=1e-5, atol=1e-6)
    assert float(mish(jnp.zeros(()))) == 0.0


def test_sinusoidal_embedding_values_and_errors():
    t = jnp.array([0, 1, 7])
    emb = sinusoidal_embedding(t, 16)
    assert emb.shape == (3, 16) and emb.dtype == jnp.float32
    np.testing.assert_allclose(emb[0, :8], 0.0, atol=1e-7)  # sin(0)
    np.testing.assert_allclose(emb[0, 8:], 1.0, atol=1e-7)  # cos(0)
    # Frequency 0 is 1: the first sine feature of step 7 is sin(7).
    np.testing.assert_allclose(emb[2, 0], math.sin(7.0), rtol=1e-5)
    # Float steps work and distinct steps give distinct embeddings.
    assert not np.allclose(sinusoidal_embedding(jnp.array([0.5]), 16), emb[:1])
    with pytest.raises(ValueError, match="dim"):
        sinusoidal_embedding(t, 7)
    with pytest.raises(ValueError, match="shape"):
        sinusoidal_embedding(jnp.zeros((2, 2)), 8)


# ---------------------------------------------------------------- U-Net


def _unet_setup(cond_dim=2, horizon=8, dim=16, mults=(1, 2), c_in=3, batch=2, dtype=jnp.float32):
    model = TemporalUnet(out_dim=c_in, dim=dim, dim_mults=mults, cond_dim=cond_dim, dtype=dtype)
    x = _normal(1, (batch, horizon, c_in))
    t = jnp.arange(batch) * 7
    cond = _normal(2, (batch, cond_dim)) if cond_dim else None
    params = jax.jit(model.clone(dtype=jnp.float32).init)(jax.random.PRNGKey(0), x, t, cond)
    return model, params, x, t, cond


@pytest.fixture(scope="module")
def unet_cond():
    """(model, params, apply, x, t, cond); apply is jitted (eager U-Net calls are slow on CPU)."""
    model, params, x, t, cond = _unet_setup(cond_dim=2)
    return model, params, jax.jit(model.apply), x, t, cond


def test_unet_output_shapes(unet_cond):
    model, params, apply, x, t, cond = unet_cond
    out = apply(params, x, t, cond)
    assert out.shape == x.shape and out.dtype == jnp.float32
    assert np.all(np.isfinite(out))
    # Unconditional, three levels, a different out_dim.
    m = TemporalUnet(out_dim=5, dim=16, dim_mults=(1, 2, 4))
    x16 = _normal(3, (2, 16, 4))
    out = jax.eval_shape(lambda x: m.init_with_output(jax.random.PRNGKey(0), x, jnp.zeros((2,)))[0], x16)
    assert out.shape == (2, 16, 5) and out.dtype == jnp.float32


@pytest.mark.parametrize("horizon", [100, 180, 256, 300])
def test_unet_paper_horizons_keep_length(horizon):
    # Locomotion (100) and Maze2D (180/256/300) horizons with mults (1, 4, 8); shapes only.
    m = TemporalUnet(out_dim=4, dim=8, dim_mults=(1, 4, 8), cond_dim=1)
    x = jax.ShapeDtypeStruct((1, horizon, 4), jnp.float32)
    t = jax.ShapeDtypeStruct((1,), jnp.int32)
    c = jax.ShapeDtypeStruct((1, 1), jnp.float32)
    out = jax.eval_shape(lambda x, t, c: m.init_with_output(jax.random.PRNGKey(0), x, t, c)[0], x, t, c)
    assert out.shape == (1, horizon, 4)


def test_unet_rejects_non_divisible_horizon():
    m = TemporalUnet(out_dim=3, dim=16, dim_mults=(1, 2, 4))
    with pytest.raises(ValueError, match=r"H=10.*divisible.*4"):
        m.init(jax.random.PRNGKey(0), jnp.zeros((1, 10, 3)), jnp.zeros((1,)))


def test_unet_rejects_bad_cond_arguments(unet_cond):
    model, params, apply, x, t, cond = unet_cond
    with pytest.raises(ValueError, match="cond"):
        apply(params, x, t, None)
    with pytest.raises(ValueError, match="cond"):
        apply(params, x, t, cond[:, :1])
    with pytest.raises(ValueError, match="t must"):
        apply(params, x, t[:1], cond)
    with pytest.raises(ValueError, match="num_groups"):
        TemporalUnet(out_dim=3, dim=12).init(jax.random.PRNGKey(0), x, t)


def test_unet_null_condition(unet_cond):
    model, params, apply, x, t, cond = unet_cond
    other = cond + 3.0
    off = jnp.zeros((2,), bool)
    on = jnp.ones((2,), bool)
    np.testing.assert_array_equal(apply(params, x, t, cond, off),
                                  apply(params, x, t, other, off))
    out_on = apply(params, x, t, cond, on)
    assert np.max(np.abs(out_on - apply(params, x, t, other, on))) > 1e-4
    # None means all True; the null condition differs from a real one.
    np.testing.assert_allclose(apply(params, x, t, cond), out_on, atol=1e-6)
    assert np.max(np.abs(out_on - apply(params, x, t, cond, off))) > 1e-4
    # The mask is per example: row 0 conditioned, row 1 null.
    mixed = apply(params, x, t, cond, jnp.array([True, False]))
    np.testing.assert_allclose(mixed[0], out_on[0], atol=1e-6)
    np.testing.assert_allclose(mixed[1], apply(params, x, t, cond, off)[1], atol=1e-6)


def test_unet_depends_on_time_step(unet_cond):
    model, params, apply, x, t, cond = unet_cond
    assert np.max(np.abs(apply(params, x, t, cond) - apply(params, x, t + 5, cond))) > 1e-4


def test_unet_step_tables_match_the_direct_call(unet_cond):
    # Tables of levels 0..9 and a mixed condition, then rows looked up by t: same output as
    # computing the embeddings inside the call, for any t (here t = 0 and 7, and 9).
    model, params, apply, x, t, cond = unet_cond
    use_cond = jnp.array([True, False])
    tables = step_tables(model, params, 10, cond, use_cond)
    assert tables.time["mid_res_0"].shape == (10, 32) and tables.cond["mid_res_0"].shape == (2, 32)
    for steps in (t, jnp.array([9, 9])):
        np.testing.assert_allclose(apply(params, x, steps, tables=tables),
                                   apply(params, x, steps, cond, use_cond), atol=1e-5)
    # Tables of another condition give another output (the condition part is used).
    other = step_tables(model, params, 10, cond + 1.0, use_cond)
    assert np.max(np.abs(apply(params, x, t, tables=other) - apply(params, x, t, tables=tables))) > 1e-4


def test_unet_step_tables_reject_bad_arguments(unet_cond):
    model, params, apply, x, t, cond = unet_cond
    tables = step_tables(model, params, 10, cond)
    with pytest.raises(ValueError, match="cond and use_cond must be None"):
        apply(params, x, t, cond, tables=tables)
    with pytest.raises(ValueError, match="batch 2, x has batch 1"):
        apply(params, x[:1], t[:1], tables=tables)
    with pytest.raises(ValueError, match="cond of shape"):
        step_tables(model, params, 10)
    with pytest.raises(ValueError, match="cond_dim=2"):
        step_tables(model, params, 10, cond[:, :1])


def test_unet_keeps_full_resolution_skip(unet_cond):
    # The last up level sees concat(upsampled, full-resolution skip): 2 * dim input channels.
    _, params, *_ = unet_cond
    p = params["params"]
    assert p["up_0_res_0"]["ConvBlock_0"]["Conv_0"]["kernel"].shape == (5, 2 * 16, 16)
    assert p["up_1_res_0"]["ConvBlock_0"]["Conv_0"]["kernel"].shape == (5, 2 * 32, 16)
    emb = p["step_embedding"]
    assert emb["time_dense_0"]["kernel"].shape == (16, 64)
    assert emb["cond_dense_1"]["kernel"].shape == (16, 64)
    # Residual blocks project concat(time, cond) = 2 * dim.
    assert emb["down_0_res_0"]["kernel"].shape == (32, 16)


def _expected_unet_params(c_in, dim, mults, cond_dim, k=5):
    """Hand count of this file's U-Net layout (skip at every level)."""
    emb = 2 * dim if cond_dim else dim

    def conv(i, o, kk):
        return i * o * kk + o

    def res(i, o):
        return (conv(i, o, k) + 2 * o + conv(o, o, k) + 2 * o + emb * o + o
                + (conv(i, o, 1) if i != o else 0))

    ch = [dim * m for m in mults]
    total = conv(dim, 4 * dim, 1) + conv(4 * dim, dim, 1)
    if cond_dim:
        total += conv(cond_dim, dim, 1) + conv(dim, 4 * dim, 1) + conv(4 * dim, dim, 1)
    prev = c_in
    for i, c in enumerate(ch):
        total += res(prev, c) + res(c, c) + (conv(c, c, 3) if i < len(ch) - 1 else 0)
        prev = c
    total += 2 * res(ch[-1], ch[-1])
    for i in reversed(range(len(ch))):
        o = ch[max(i - 1, 0)]
        total += res(prev + ch[i], o) + res(o, o) + (conv(o, o, 4) if i > 0 else 0)
        prev = o
    total += conv(prev, dim, k) + 2 * dim + conv(dim, c_in, 1)
    return total


def test_unet_hopper_parameter_count():
    m = TemporalUnet(out_dim=11, dim=128, dim_mults=(1, 4, 8), cond_dim=1)
    shapes = jax.eval_shape(lambda: m.init(jax.random.PRNGKey(0), jnp.zeros((1, 100, 11)),
                                           jnp.zeros((1,)), jnp.zeros((1, 1))))
    n = unet_param_count(shapes)
    print(f"hopper TemporalUnet(dim=128, mults=(1,4,8), cond_dim=1): {n:,} parameters")
    assert n == count_params(shapes) == _expected_unet_params(11, 128, (1, 4, 8), 1)
    # The release (no full-resolution skip) has ~59.7M; ours adds one 128-channel up stage (~0.5M).
    assert 59.7e6 < n < 61e6


# ---------------------------------------------------------------- transformers


def _jit_apply(model):
    return jax.jit(model.apply, static_argnames=("deterministic",))


@pytest.fixture(scope="module")
def gpt():
    model = CausalTransformer(out_dim=3, hidden=32, num_layers=2, num_heads=4, ffn_dim=64, max_len=8,
                              dropout=0.1, cond_dim=2)
    tokens = _normal(4, (2, 6, 5))
    cond = _normal(5, (2, 2))
    params = jax.jit(model.init)(jax.random.PRNGKey(0), tokens, cond)
    return model, params, _jit_apply(model), tokens, cond


@pytest.fixture(scope="module")
def encdec():
    model = EncoderDecoderTransformer(out_dim=3, hidden=32, num_heads=4, num_encoder_layers=1,
                                      num_decoder_layers=2, ffn_dim=64, max_len=8, dropout=0.1)
    enc = _normal(6, (2, 7, 4))
    dec = _normal(7, (2, 6, 3))
    params = jax.jit(model.init)(jax.random.PRNGKey(0), enc, dec)
    return model, params, _jit_apply(model), enc, dec


def _changed_positions(a, b, tol=1e-5):
    """Boolean [L]: positions whose output changed in any batch row / channel."""
    return np.max(np.abs(np.asarray(a) - np.asarray(b)), axis=(0, 2)) > tol


def test_causal_transformer_causality(gpt):
    model, params, apply, tokens, cond = gpt
    assert apply(params, tokens, cond).shape == (2, 6, 3)
    base = apply(params, tokens, cond)
    for j in range(tokens.shape[1]):
        moved = apply(params, tokens.at[:, j].add(1.0), cond)
        changed = _changed_positions(base, moved)
        np.testing.assert_array_equal(changed, np.arange(tokens.shape[1]) >= j)
    # The condition token is visible to every position.
    assert _changed_positions(base, apply(params, tokens, cond + 1.0)).all()


def test_causal_transformer_without_condition_and_length_check(gpt):
    _, _, _, tokens, cond = gpt
    model = CausalTransformer(out_dim=2, hidden=16, num_layers=1, num_heads=2, ffn_dim=32, max_len=6)
    params = jax.jit(model.init)(jax.random.PRNGKey(0), tokens)
    apply = _jit_apply(model)
    base = apply(params, tokens)
    changed = _changed_positions(base, apply(params, tokens.at[:, 3].add(1.0)))
    np.testing.assert_array_equal(changed, np.arange(6) >= 3)
    with pytest.raises(ValueError, match="max_len"):
        model.apply(params, jnp.zeros((1, 7, 5)))
    with pytest.raises(ValueError, match="cond"):
        model.apply(params, tokens, cond)
    with pytest.raises(ValueError, match="num_heads"):
        CausalTransformer(out_dim=2, hidden=10, num_heads=4).init(jax.random.PRNGKey(0), tokens)


def test_encoder_decoder_causality(encdec):
    model, params, apply, enc, dec = encdec
    base = apply(params, enc, dec)
    assert base.shape == (2, 6, 3) and base.dtype == jnp.float32
    for j in range(dec.shape[1]):
        changed = _changed_positions(base, apply(params, enc, dec.at[:, j].add(1.0)))
        np.testing.assert_array_equal(changed, np.arange(dec.shape[1]) >= j)
    # Any encoder token (even the last) reaches every decoder position.
    for j in (0, enc.shape[1] - 1):
        assert _changed_positions(base, apply(params, enc.at[:, j].add(1.0), dec)).all()
    with pytest.raises(ValueError, match="encoder_tokens"):
        apply(params, jnp.zeros((2, 9, 4)), dec)


@pytest.mark.parametrize("which", ["gpt", "encdec"])
def test_dropout_only_when_not_deterministic(which, gpt, encdec):
    if which == "gpt":
        model, params, apply, a, b = gpt
    else:
        model, params, apply, a, b = encdec
    det = apply(params, a, b, deterministic=True)
    det2 = apply(params, a, b, deterministic=True, rngs={"dropout": jax.random.PRNGKey(9)})
    np.testing.assert_array_equal(det, det2)
    k1, k2 = jax.random.PRNGKey(1), jax.random.PRNGKey(2)
    s1 = apply(params, a, b, deterministic=False, rngs={"dropout": k1})
    s1b = apply(params, a, b, deterministic=False, rngs={"dropout": k1})
    s2 = apply(params, a, b, deterministic=False, rngs={"dropout": k2})
    np.testing.assert_array_equal(s1, s1b)
    assert np.max(np.abs(s1 - det)) > 1e-4 and np.max(np.abs(s1 - s2)) > 1e-4


# ---------------------------------------------------------------- MLP


def test_mlp_shapes_parity_and_registry():
    x = _normal(8, (3, 4, 5))
    model = MLP(hidden_sizes=(8, 6), out_dim=2)
    params = model.init(jax.random.PRNGKey(0), x)
    out = model.apply(params, x)
    assert out.shape == (3, 4, 2) and out.dtype == jnp.float32
    p = params["params"]
    h = np.asarray(x).reshape(12, 5)
    for name in ("Dense_0", "Dense_1", "Dense_2"):
        h = h @ np.asarray(p[name]["kernel"]) + np.asarray(p[name]["bias"])[None, :]
        h = np.maximum(h, 0.0) if name != "Dense_2" else h
    np.testing.assert_allclose(out, h.reshape(3, 4, 2), atol=1e-5)
    outs = {}
    for name in ACTIVATIONS:
        m = MLP(hidden_sizes=(8,), out_dim=2, activation=name)
        outs[name] = np.asarray(m.apply(m.init(jax.random.PRNGKey(0), x), x))
    # Same weights (same init key), so different activations give different outputs.
    assert len({o.tobytes() for o in outs.values()}) == len(ACTIVATIONS)
    with pytest.raises(ValueError, match=r"swish.*relu"):
        MLP(activation="swish").init(jax.random.PRNGKey(0), x)


# ---------------------------------------------------------------- dtype, jit, vmap


def _rel_err(a, b):
    return float(jnp.max(jnp.abs(a - b)) / (jnp.max(jnp.abs(b)) + 1e-6))


def test_bfloat16_compute_close_to_float32(unet_cond, gpt, encdec):
    model, params, apply, x, t, cond = unet_cond
    m16 = model.clone(dtype=jnp.bfloat16)
    out16 = jax.jit(m16.apply)(params, x, t, cond)
    assert out16.dtype == jnp.float32
    assert _rel_err(out16, apply(params, x, t, cond)) < 0.1
    for model, params, apply, a, b in (gpt, encdec):
        out16 = _jit_apply(model.clone(dtype=jnp.bfloat16))(params, a, b)
        assert out16.dtype == jnp.float32
        assert _rel_err(out16, apply(params, a, b)) < 0.1
    xm = _normal(9, (4, 5))
    mlp = MLP(hidden_sizes=(16, 16), out_dim=3)
    pm = mlp.init(jax.random.PRNGKey(0), xm)
    out16 = mlp.clone(dtype=jnp.bfloat16).apply(pm, xm)
    assert out16.dtype == jnp.float32 and _rel_err(out16, mlp.apply(pm, xm)) < 0.1
    # Parameters are float32 whatever the compute dtype.
    p16 = jax.eval_shape(m16.init, jax.random.PRNGKey(0), x, t, cond)
    assert all(p.dtype == jnp.float32 for p in jax.tree_util.tree_leaves(p16))


def test_jit_and_vmap_over_leading_axis(unet_cond, encdec):
    model, params, apply, x, t, cond = unet_cond
    # `apply` is jax.jit(model.apply): it must agree with the eager call (on a 1-level U-Net, whose
    # eager op-by-op run is cheaper than the 2-level one's).
    m1 = model.clone(dim_mults=(1,))
    p1 = jax.jit(m1.init)(jax.random.PRNGKey(3), x, t, cond)
    np.testing.assert_allclose(jax.jit(m1.apply)(p1, x, t, cond), m1.apply(p1, x, t, cond), atol=1e-5)
    xs = jnp.stack([x, x + 1.0, -x])
    vapply = jax.jit(jax.vmap(model.apply, in_axes=(None, 0, None, None)))
    batched = vapply(params, xs, t, cond)
    assert batched.shape == (3,) + x.shape
    for k in range(3):
        np.testing.assert_allclose(batched[k], apply(params, xs[k], t, cond), atol=1e-5)

    model, params, apply, enc, dec = encdec
    fn = jax.jit(jax.vmap(model.apply, in_axes=(None, 0, 0)))
    encs, decs = jnp.stack([enc, enc * 2.0]), jnp.stack([dec, dec - 1.0])
    out = fn(params, encs, decs)
    assert out.shape == (2,) + dec.shape[:2] + (3,)
    for k in range(2):
        np.testing.assert_allclose(out[k], apply(params, encs[k], decs[k]), atol=1e-5)


# ---------------------------------------------------------------- convolutions as GEMMs


@pytest.mark.parametrize("kernel_size,strides,padding", [(5, 1, "SAME"), (1, 1, "SAME"),
                                                         (3, 2, ((1, 1),)), (4, 1, "VALID")])
@pytest.mark.parametrize("impl", ["matmul", "shift"])
def test_matmul_conv_equals_lax_conv(kernel_size, strides, padding, impl):
    import flax.linen as nn
    from dstacks_jax.nets.conv import GEMM_CONVS

    custom = GEMM_CONVS[impl]
    x = _normal(3, (2, 12, 5))
    reference = nn.Conv(7, (kernel_size,), strides=(strides,), padding=padding)
    gemm = nn.Conv(7, (kernel_size,), strides=(strides,), padding=padding,
                   conv_general_dilated=custom)
    params = reference.init(jax.random.PRNGKey(0), x)
    expected, actual = reference.apply(params, x), gemm.apply(params, x)
    assert actual.shape == expected.shape
    np.testing.assert_allclose(np.asarray(actual), np.asarray(expected), atol=1e-5)


def test_matmul_conv_transpose_equals_flax():
    import flax.linen as nn
    from dstacks_jax.nets.conv import MatmulConvTranspose

    x = _normal(4, (2, 6, 5))
    reference = nn.ConvTranspose(7, (4,), strides=(2,), padding=((2, 2),))
    params = reference.init(jax.random.PRNGKey(0), x)
    gemm_params = MatmulConvTranspose(7).init(jax.random.PRNGKey(0), x)
    # Same parameter shapes and initial values: checkpoints are interchangeable.
    chex_equal = jax.tree_util.tree_map(lambda a, b: bool(jnp.all(a == b)), params, gemm_params)
    assert all(jax.tree_util.tree_leaves(chex_equal))
    expected = reference.apply(params, x)
    actual = MatmulConvTranspose(7).apply(params, x)
    assert actual.shape == expected.shape == (2, 12, 7)
    np.testing.assert_allclose(np.asarray(actual), np.asarray(expected), atol=1e-5)


@pytest.mark.parametrize("impl", [pytest.param("matmul", marks=pytest.mark.slow), "shift"])
def test_unet_conv_impls_share_parameters_and_function(impl):
    model, params, x, t, cond = _unet_setup(cond_dim=2, horizon=16, mults=(1, 2, 4))
    gemm = model.clone(conv_impl=impl)
    gemm_params = jax.jit(gemm.init)(jax.random.PRNGKey(0), x, t, cond)
    same = jax.tree_util.tree_map(lambda a, b: a.shape == b.shape and bool(jnp.all(a == b)),
                                  params, gemm_params)
    assert all(jax.tree_util.tree_leaves(same))
    np.testing.assert_allclose(np.asarray(jax.jit(gemm.apply)(params, x, t, cond)),
                               np.asarray(jax.jit(model.apply)(params, x, t, cond)), atol=2e-5)
    loss = lambda m: jax.jit(jax.grad(lambda p: jnp.sum(m.apply(p, x, t, cond) ** 2)))(params)
    for g, h in zip(jax.tree_util.tree_leaves(loss(gemm)), jax.tree_util.tree_leaves(loss(model))):
        np.testing.assert_allclose(np.asarray(g), np.asarray(h), rtol=1e-3, atol=1e-4)
    with pytest.raises(ValueError, match="conv_impl"):
        jax.jit(model.clone(conv_impl="fft").init)(jax.random.PRNGKey(0), x, t, cond)


def test_auto_conv_impl_is_the_gemm_form_on_gpu_only():
    from dstacks_jax.nets.conv import resolve_conv_impl

    # Measured on an H200: GEMM convolutions 4.1x faster at batch 15; on XLA:CPU slower.
    assert resolve_conv_impl("auto", platform="gpu") == "matmul"
    assert resolve_conv_impl("auto", platform="gpu", dtype=jnp.float32) == "matmul"
    assert resolve_conv_impl("auto", platform="gpu", dtype=jnp.bfloat16) == "shift"
    assert resolve_conv_impl("auto", platform="cpu", dtype=jnp.bfloat16) == "xla"
    assert resolve_conv_impl("auto", platform="cpu") == "xla"
    assert resolve_conv_impl("auto", platform="tpu") == "xla"
    assert resolve_conv_impl("auto") == resolve_conv_impl("auto", jax.default_backend())
    assert resolve_conv_impl("xla", platform="gpu") == "xla"  # an explicit choice is kept
    with pytest.raises(ValueError, match="conv_impl"):
        resolve_conv_impl("fft")


@pytest.mark.parametrize("shape", [(3, 7, 16), (5, 16), (2, 3, 4, 8)])
def test_layer_norm_equals_flax_with_its_gradients(shape):
    """Our LayerNorm (hand-written backward, two-stage scale / bias reductions) must give flax's
    outputs and gradients for x, scale and bias, from the same parameters."""
    import flax.linen as nn

    from dstacks_jax.nets.layer_norm import LayerNorm

    kx, kp, kg = jax.random.split(jax.random.PRNGKey(3), 3)
    x = 3.0 + 2.0 * jax.random.normal(kx, shape)
    ours, theirs = LayerNorm(), nn.LayerNorm()
    params = theirs.init(kp, x)
    assert jax.tree_util.tree_structure(ours.init(kp, x)) == jax.tree_util.tree_structure(params)
    # Non-trivial scale and bias, so their gradients and their effect are both tested.
    params = jax.tree_util.tree_map(
        lambda p: p + 0.5 * jax.random.normal(kg, p.shape), params)
    weights = jax.random.normal(kg, shape)

    def loss(model, params, x):
        return jnp.sum(weights * jnp.sin(model.apply(params, x)))

    np.testing.assert_allclose(ours.apply(params, x), theirs.apply(params, x), atol=1e-5)
    ours_grads = jax.grad(lambda p, x: loss(ours, p, x), argnums=(0, 1))(params, x)
    theirs_grads = jax.grad(lambda p, x: loss(theirs, p, x), argnums=(0, 1))(params, x)
    for a, b in zip(jax.tree_util.tree_leaves(ours_grads), jax.tree_util.tree_leaves(theirs_grads)):
        assert float(jnp.max(jnp.abs(b))) > 1e-2  # a gradient that means something
        np.testing.assert_allclose(a, b, atol=2e-5, rtol=1e-4)


@pytest.mark.parametrize("x_shape,bias_shape", [((4, 7, 3, 2, 5), (3, 2, 5)), ((2, 3, 7, 6), (6,)),
                                                  ((4, 7, 6), (6,)), ((5, 6), (6,))])
def test_add_bias_gradients_equal_autodiff_of_a_plain_add(x_shape, bias_shape):
    """add_bias's two-stage bias gradient (nets/bias.py) must be the plain broadcast add's, under
    jit and vmap, and come back in the bias's dtype."""
    from dstacks_jax.nets.bias import add_bias

    kx, kb, kw = jax.random.split(jax.random.PRNGKey(5), 3)
    x, bias = jax.random.normal(kx, x_shape), jax.random.normal(kb, bias_shape)
    weights = jax.random.normal(kw, x_shape)
    plain = lambda x, b: x + b.reshape((1,) * (x.ndim - b.ndim) + b.shape)

    def loss(add, x, b):
        return jnp.sum(weights * jnp.sin(add(x, b)))

    np.testing.assert_array_equal(add_bias(x, bias), plain(x, bias))
    ours = jax.jit(jax.grad(lambda x, b: loss(add_bias, x, b), argnums=(0, 1)))(x, bias)
    theirs = jax.grad(lambda x, b: loss(plain, x, b), argnums=(0, 1))(x, bias)
    for a, b in zip(ours, theirs):
        assert float(jnp.max(jnp.abs(b))) > 1e-1
        np.testing.assert_allclose(a, b, atol=1e-5, rtol=1e-5)
    # vmapped over a leading axis of x with a per-example bias, as a vmapped module sees it.
    xs, biases = jnp.stack([x, 2.0 * x]), jnp.stack([bias, -bias])
    per_example = lambda add: jax.vmap(jax.grad(lambda x, b: jnp.sum(jnp.sin(add(x, b))), 1))
    np.testing.assert_allclose(per_example(add_bias)(xs, biases), per_example(plain)(xs, biases),
                               atol=1e-5, rtol=1e-5)
    grad_bf16 = jax.grad(lambda b: jnp.sum(add_bias(x.astype(jnp.bfloat16), b)
                                           .astype(jnp.float32)))(bias.astype(jnp.bfloat16))
    assert grad_bf16.dtype == jnp.bfloat16


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.bfloat16])
def test_dense_equals_flax_dense_in_init_outputs_and_gradients(dtype):
    """nets/bias.py's Dense must have flax Dense's parameters and initial values and give its
    outputs; its gradients equal flax's in float32 and, in bfloat16, lie at least as close to
    the float32 gradients (the bias gradient sums in float32)."""
    import flax.linen as nn

    from dstacks_jax.nets.bias import Dense

    x = jax.random.normal(jax.random.PRNGKey(0), (3, 7, 8))
    ours, theirs = Dense(5, dtype=dtype), nn.Dense(5, dtype=dtype, param_dtype=jnp.float32)
    params = theirs.init(jax.random.PRNGKey(2), x)
    chex.assert_trees_all_equal(ours.init(jax.random.PRNGKey(2), x), params)
    np.testing.assert_array_equal(np.asarray(ours.apply(params, x), np.float32),
                                  np.asarray(theirs.apply(params, x), np.float32))
    assert ours.apply(params, x).dtype == dtype
    grads = lambda model: jax.grad(
        lambda p: jnp.sum(jnp.square(model.apply(p, x).astype(jnp.float32))))(params)["params"]
    exact = grads(nn.Dense(5))
    ours_error = jax.tree_util.tree_map(lambda g, e: float(jnp.max(jnp.abs(g - e))), grads(ours), exact)
    theirs_error = jax.tree_util.tree_map(lambda g, e: float(jnp.max(jnp.abs(g - e))), grads(theirs), exact)
    if dtype == jnp.float32:
        assert max(jax.tree_util.tree_leaves(ours_error)) < 1e-4, ours_error
    else:
        assert ours_error["bias"] <= theirs_error["bias"] + 1e-6, (ours_error, theirs_error)
        assert ours_error["kernel"] <= theirs_error["kernel"] + 1e-6, (ours_error, theirs_error)


def test_transformer_parameters_unchanged_by_our_dense(monkeypatch):
    """The transformers' dense layers (nets/bias.py) keep flax Dense's parameter tree and initial
    values, so checkpoints written before the change load and mean the same."""
    import flax.linen as nn

    from dstacks_jax.nets import transformer

    model = transformer.EncoderDecoderTransformer(out_dim=3, hidden=16, num_heads=2,
                                                  num_encoder_layers=1, num_decoder_layers=1,
                                                  ffn_dim=32, max_len=8)
    enc, dec = jnp.ones((2, 4, 5)), jnp.ones((2, 6, 3))
    ours = model.init(jax.random.PRNGKey(0), enc, dec)
    monkeypatch.setattr(transformer, "Dense", nn.Dense)
    chex.assert_trees_all_equal(model.init(jax.random.PRNGKey(0), enc, dec), ours)


@pytest.mark.parametrize("shape", [(3, 10, 16), (2, 16), (2, 3, 4, 16)])
def test_group_norm_equals_flax_with_its_gradients(shape):
    """Our GroupNorm (hand-written backward, two-stage scale / bias reductions) must give flax's
    outputs and gradients for x, scale and bias, from the same parameters."""
    import flax.linen as nn

    from dstacks_jax.nets.group_norm import GroupNorm

    kx, kp, kg = jax.random.split(jax.random.PRNGKey(3), 3)
    x = 3.0 + 2.0 * jax.random.normal(kx, shape)
    ours, theirs = GroupNorm(num_groups=4), nn.GroupNorm(num_groups=4)
    params = theirs.init(kp, x)
    chex.assert_trees_all_equal(ours.init(kp, x), params)
    params = jax.tree_util.tree_map(lambda p: p + 0.5 * jax.random.normal(kg, p.shape), params)
    weights = jax.random.normal(kg, shape)
    loss = lambda model: lambda p, x: jnp.sum(weights * jnp.sin(model.apply(p, x)))
    np.testing.assert_allclose(ours.apply(params, x), theirs.apply(params, x), atol=1e-5)
    ours_grads = jax.jit(jax.grad(loss(ours), argnums=(0, 1)))(params, x)
    theirs_grads = jax.grad(loss(theirs), argnums=(0, 1))(params, x)
    for a, b in zip(jax.tree_util.tree_leaves(ours_grads), jax.tree_util.tree_leaves(theirs_grads)):
        assert float(jnp.max(jnp.abs(b))) > 1e-2
        np.testing.assert_allclose(a, b, atol=2e-5, rtol=1e-4)
    with pytest.raises(ValueError, match="groups"):
        GroupNorm(num_groups=5).init(kp, x)


@pytest.mark.parametrize("conv_impl", ["xla", pytest.param("matmul", marks=pytest.mark.slow),
                                       pytest.param("shift", marks=pytest.mark.slow)])
def test_unet_equals_the_flax_conv_and_group_norm_version(conv_impl, monkeypatch):
    """The U-Net's own Conv1d and GroupNorm (nets/conv.py, nets/group_norm.py) keep the
    parameters and initial values it had with flax's nn.Conv / nn.GroupNorm (checkpoints carry
    over) and give the same outputs and gradients."""
    import flax.linen as nn

    from dstacks_jax.nets import unet

    model = TemporalUnet(out_dim=3, dim=8, dim_mults=(1, 2), cond_dim=2, conv_impl=conv_impl)
    x, t, cond = _normal(1, (2, 8, 3)), jnp.array([3, 11]), _normal(2, (2, 2))
    weights = _normal(3, x.shape)
    loss = lambda p: jnp.sum(weights * jnp.sin(model.apply(p, x, t, cond)))
    ours = model.init(jax.random.PRNGKey(0), x, t, cond)
    ours_out, ours_grads = jax.jit(lambda p: (model.apply(p, x, t, cond), jax.grad(loss)(p)))(ours)

    def flax_conv(features, kernel_size, strides=(1,), padding="SAME",
                  conv_general_dilated=jax.lax.conv_general_dilated, **kwargs):
        return nn.Conv(features, (kernel_size,), strides=strides, padding=padding,
                       conv_general_dilated=conv_general_dilated, **kwargs)

    monkeypatch.setattr(unet, "Conv1d", flax_conv)
    monkeypatch.setattr(unet, "GroupNorm", nn.GroupNorm)
    theirs = model.init(jax.random.PRNGKey(0), x, t, cond)
    chex.assert_trees_all_equal(ours, theirs)
    theirs_out, theirs_grads = jax.jit(
        lambda p: (model.apply(p, x, t, cond), jax.grad(loss)(p)))(theirs)
    np.testing.assert_allclose(ours_out, theirs_out, atol=2e-5)
    chex.assert_trees_all_close(ours_grads, theirs_grads, atol=1e-4, rtol=1e-4)


def test_layer_norm_output_dtype_and_jit():
    from dstacks_jax.nets.layer_norm import LayerNorm

    x = jax.random.normal(jax.random.PRNGKey(0), (2, 5, 8), jnp.bfloat16)
    model = LayerNorm(dtype=jnp.bfloat16)
    params = model.init(jax.random.PRNGKey(1), x)
    y = jax.jit(model.apply)(params, x)
    assert y.dtype == jnp.bfloat16 and y.shape == x.shape
    grads = jax.grad(lambda p: jnp.sum(model.apply(p, x).astype(jnp.float32)))(params)
    assert all(g.dtype == jnp.float32 for g in jax.tree_util.tree_leaves(grads))


class _FlaxAttention:
    """The transformers' attention as it was before nets/attention.py: flax's module, called the
    way transformer.Attention called it (a factory, so flax is imported inside tests only)."""

    @staticmethod
    def make(hidden, num_heads, dropout, dtype):
        import flax.linen as nn

        class FlaxAttention(nn.Module):
            @nn.compact
            def __call__(self, x, context, mask, deterministic):
                kv = x if context is None else context
                return nn.MultiHeadDotProductAttention(
                    num_heads=num_heads, qkv_features=hidden, out_features=hidden,
                    dropout_rate=dropout, dtype=dtype, param_dtype=jnp.float32,
                )(x, kv, kv, mask=mask, deterministic=deterministic)

        return FlaxAttention()


@pytest.mark.parametrize("cross", [False, True])
def test_fused_attention_equals_flax_in_init_outputs_dropout_and_gradients(cross):
    """One-GEMM q/k/v attention must have flax's parameter tree and initial values (same PRNG
    streams), and give flax's outputs and gradients, dropout on the weights included."""
    import flax.linen as nn

    from dstacks_jax.nets.transformer import Attention

    hidden, heads, dropout = 16, 4, 0.3
    x, memory = _normal(0, (3, 6, hidden)), _normal(1, (3, 4, hidden))
    context = memory if cross else None
    mask = None if cross else nn.make_causal_mask(jnp.ones((3, 6), jnp.int32))
    ours = Attention(hidden, heads, dropout)
    theirs = _FlaxAttention.make(hidden, heads, dropout, jnp.float32)
    init_args = (x, context, mask, True)
    params = theirs.init(jax.random.PRNGKey(2), *init_args)
    ours_params = ours.init(jax.random.PRNGKey(2), *init_args)
    flat = lambda p: jax.tree_util.tree_leaves_with_path(p["params"])
    assert [path for path, _ in flat(ours_params)] == [path for path, _ in flat(params)]
    for (_, a), (_, b) in zip(flat(ours_params), flat(params)):
        np.testing.assert_array_equal(a, b)
    # Non-zero biases, so that their use and their gradients are both checked.
    params = jax.tree_util.tree_map(lambda p: p + 0.1 * _normal(5, p.shape), params)
    rngs = {"dropout": jax.random.PRNGKey(7)}

    def loss(model, p, x, context):
        y = model.apply(p, x, context, mask, False, rngs=rngs)
        return jnp.sum(jnp.sin(y)), y

    for model in (ours, theirs):
        (value, y), grads = jax.value_and_grad(
            loss, argnums=(1, 2, 3) if cross else (1, 2), has_aux=True)(model, params, x, context)
        if model is ours:
            expected = (y, grads)
        else:
            np.testing.assert_allclose(expected[0], y, rtol=1e-5, atol=1e-5)
            for a, b in zip(jax.tree_util.tree_leaves(expected[1]), jax.tree_util.tree_leaves(grads)):
                np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)
    # Dropout really acts (the comparison above is not between two deterministic runs).
    deterministic = ours.apply(params, x, context, mask, True)
    assert not np.allclose(deterministic, expected[0], atol=1e-3)


def test_fused_attention_bfloat16_matches_flax():
    from dstacks_jax.nets.transformer import Attention

    x = _normal(0, (2, 5, 8))
    ours = Attention(8, 2, 0.0, jnp.bfloat16)
    theirs = _FlaxAttention.make(8, 2, 0.0, jnp.bfloat16)
    params = theirs.init(jax.random.PRNGKey(1), x, None, None, True)
    y_ours = jax.jit(ours.apply, static_argnums=(4,))(params, x, None, None, True)
    y_theirs = theirs.apply(params, x, None, None, True)
    assert y_ours.dtype == y_theirs.dtype == jnp.bfloat16
    np.testing.assert_allclose(np.float32(y_ours), np.float32(y_theirs), rtol=2e-2, atol=2e-2)
