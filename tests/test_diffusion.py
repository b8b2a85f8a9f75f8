"""Diffusion schedules, loss, samplers (DDPM / DDIM / warm start), inpainting and guidance."""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from dstacks_jax.generative import (
    SCHEDULES,
    Inpaint,
    StagedDenoiser,
    apply_inpaint,
    cosine_schedule,
    ddim_levels,
    ddim_sample,
    ddpm_sample,
    diffusion_loss,
    inpaint_first,
    inpaint_none,
    inpaint_positions,
    linear_schedule,
    make_schedule,
    merge_inpaints,
    q_sample,
    shift_plan,
    warm_start_sample,
)

MU_C, MU_U, SIGMA = 0.3, -0.2, 0.25  # analytic toy: x0 ~ N(mu, SIGMA^2), mu by use_cond


def gaussian_denoiser(schedule, mu_c=MU_C, mu_u=MU_U, sigma=SIGMA):
    """The exact eps predictor E[eps | x_k] for elementwise Gaussian data (cond picks the mean)."""

    def denoise_fn(x, k, cond, use_cond):
        a = schedule.alphas_cumprod[k][:, None, None]
        mu = jnp.where(use_cond, mu_c, mu_u)[:, None, None]
        if cond is not None:  # Makes the output depend on cond, so a wrong batch pairing shows.
            mu = mu + 0.1 * use_cond[:, None, None] * cond[:, :1, None]
        return jnp.sqrt(1.0 - a) * (x - jnp.sqrt(a) * mu) / (a * sigma**2 + 1.0 - a)

    return denoise_fn


def random_inpaint(key, shape):
    """An arbitrary random mask over positions and dims, values partly outside [-1, 1]."""
    k1, k2 = jax.random.split(key)
    mask = jax.random.bernoulli(k1, 0.4, shape)
    values = jax.random.uniform(k2, shape, minval=-3.0, maxval=3.0)
    return Inpaint(mask=mask, values=values)


# ------------------------------------------------------------------------------------ schedules


@pytest.mark.parametrize("name", sorted(SCHEDULES))
def test_schedule_sanity(name):
    s = make_schedule(name, 100)
    assert s.num_steps == 100
    ac = np.asarray(s.alphas_cumprod, np.float64)
    assert np.all(np.diff(ac) < 0.0), "alphas_cumprod must strictly decrease"
    assert np.all(np.asarray(s.betas) > 0.0) and np.all(np.asarray(s.betas) <= 0.999)
    for field in ("betas", "alphas_cumprod", "posterior_variance", "posterior_mean_coef1"):
        assert getattr(s, field).shape == (100,) and getattr(s, field).dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(s.alphas_cumprod_prev)[1:], ac[:-1], rtol=1e-6)
    assert float(s.alphas_cumprod_prev[0]) == 1.0 and float(s.posterior_variance[0]) == 0.0
    # A noise-free x_k = sqrt(abar_k) x0 has posterior mean sqrt(abar_{k-1}) x0.
    np.testing.assert_allclose(
        s.posterior_mean_coef1 + s.posterior_mean_coef2 * s.sqrt_alphas_cumprod,
        np.sqrt(s.alphas_cumprod_prev), rtol=1e-5, atol=1e-6)
    assert np.all(np.isfinite(np.asarray(s.posterior_log_variance_clipped)))


def test_cosine_endpoints():
    s = cosine_schedule(200)
    # alpha_bar(1/K) / alpha_bar(0) for s = 0.008: a tiny first beta.
    f = lambda t: np.cos((t + 0.008) / 1.008 * np.pi / 2) ** 2  # noqa: E731
    np.testing.assert_allclose(float(s.alphas_cumprod[0]), f(1 / 200) / f(0.0), rtol=1e-6)
    assert float(s.betas[0]) < 1e-3
    assert float(s.betas[-1]) == pytest.approx(0.999)  # the last beta (would be 1) is clipped
    assert float(s.alphas_cumprod[-1]) < 1e-6
    lin = linear_schedule(10)
    np.testing.assert_allclose(np.asarray(lin.betas)[[0, -1]], [1e-4, 2e-2], rtol=1e-6)


def test_schedule_errors():
    with pytest.raises(ValueError, match="cosine"):
        make_schedule("quadratic", 10)
    with pytest.raises(ValueError, match="num_steps"):
        cosine_schedule(0)


# ------------------------------------------------------------------------------ forward / loss


def test_q_sample_and_inpaint_helpers(key):
    s = cosine_schedule(20)
    x0 = jax.random.normal(key, (3, 5, 2))
    noise = jax.random.normal(jax.random.fold_in(key, 1), x0.shape)
    k = jnp.array([0, 7, 19], jnp.int32)
    xk = q_sample(s, x0, k, noise)
    a = np.asarray(s.alphas_cumprod)[np.asarray(k)][:, None, None]
    np.testing.assert_allclose(xk, np.sqrt(a) * x0 + np.sqrt(1 - a) * noise, rtol=1e-5, atol=1e-6)

    pos = jnp.zeros((3, 5), bool).at[:, -1].set(True)
    inp = inpaint_positions(x0, pos, jnp.array([True, False]))
    out = apply_inpaint(noise, inp)
    assert jnp.array_equal(out[:, -1, 0], x0[:, -1, 0])
    assert jnp.array_equal(out[:, :-1], noise[:, :-1]) and jnp.array_equal(out[:, :, 1], noise[:, :, 1])
    first = inpaint_first(jnp.ones((3, 1)), (3, 5, 2), np.array([False, True]))
    out = apply_inpaint(noise, merge_inpaints(inp, first))
    assert jnp.all(out[:, 0, 1] == 1.0) and jnp.array_equal(out[:, -1, 0], x0[:, -1, 0])
    assert not jnp.any(inpaint_none((3, 5, 2)).mask)


def test_diffusion_loss_masks_and_dropout(key):
    s = cosine_schedule(20)
    x0 = jnp.full((4, 6, 3), 0.5)
    inp = random_inpaint(key, x0.shape)
    cond = jnp.ones((4, 2))

    def perfect_x0(x, k, c, use_cond):  # an x0 predictor that is right except where fixed
        return jnp.where(inp.mask, 100.0, 0.5) * jnp.ones_like(x)

    @jax.jit
    def run(c, dropout, weights):
        seen = []

        def fn(x, k, c_, use_cond):
            seen.append((x, use_cond))
            return perfect_x0(x, k, c_, use_cond)

        loss, m = diffusion_loss(fn, s, x0, c, key, inpaint=inp, loss_weights=weights,
                                 cond_dropout=dropout, predict_epsilon=False)
        return loss, m, seen[0]

    loss, m, (x_seen, use_cond) = run(cond, 0.0, 1.0)
    assert float(loss) == 0.0, "inpainted entries must not enter the loss"
    # The network sees the inpainted entries at their given values.
    assert jnp.array_equal(jnp.where(inp.mask, x_seen, 0.0), jnp.where(inp.mask, inp.values, 0.0))
    assert bool(jnp.all(use_cond)) and float(m["cond_fraction"]) == 1.0
    assert float(m["weight_sum"]) == float(jnp.sum(~inp.mask))
    _, m, (_, use_cond) = run(cond, 1.0, 1.0)
    assert not bool(jnp.any(use_cond)) and float(m["cond_fraction"]) == 0.0
    _, m, _ = run(None, 0.0, 1.0)
    assert float(m["cond_fraction"]) == 0.0

    # Zero weight hides an error; a weighted error is normalised by the weight sum.
    weights = jnp.zeros(x0.shape).at[:, 2, :].set(2.0)
    none = inpaint_none(x0.shape)

    @jax.jit
    def weighted(offset_row3, offset_all):
        fn = lambda x, k, c, u: x0 + offset_all + jnp.zeros_like(x).at[:, 3].set(offset_row3)  # noqa: E731
        return diffusion_loss(fn, s, x0, None, key, inpaint=none, loss_weights=weights,
                              predict_epsilon=False)[0]

    assert float(weighted(9.0, 0.0)) == 0.0
    assert float(weighted(0.0, 1.0)) == pytest.approx(1.0)


# ------------------------------------------------------------------------------------ samplers


def _samplers(schedule):
    """name -> sample(denoise_fn, key, **kw) for every sampler under test."""
    k = schedule.num_steps

    def warm(fn, key, *, shape, **kw):
        plan = jax.random.uniform(jax.random.fold_in(key, 99), shape, minval=-1.0, maxval=1.0)
        return warm_start_sample(fn, schedule, key, previous_plan=plan, shift=2,
                                 start_step=k // 2, **kw)

    def warm_ddim(fn, key, *, shape, **kw):
        plan = jnp.zeros(shape)
        return warm_start_sample(fn, schedule, key, previous_plan=plan, shift=1,
                                 start_step=k // 2, sampler="ddim", num_sample_steps=4, eta=0.5,
                                 **kw)

    return {
        "ddpm": lambda fn, key, **kw: ddpm_sample(fn, schedule, key, **kw),
        "ddim": lambda fn, key, **kw: ddim_sample(fn, schedule, key, num_sample_steps=7,
                                                  eta=0.3, **kw),
        "warm_ddpm": warm,
        "warm_ddim": warm_ddim,
    }


@pytest.mark.parametrize("sampler", ["ddpm", "ddim", "warm_ddpm", "warm_ddim"])
def test_inpainted_entries_exact(sampler, key):
    s = cosine_schedule(16)
    shape = (3, 8, 4)
    inp = random_inpaint(key, shape)
    cond = jax.random.normal(key, (3, 2))
    run = _samplers(s)[sampler]
    fn = gaussian_denoiser(s)
    out = jax.jit(lambda k, inp, c: run(fn, k, shape=shape, cond=c, inpaint=inp,
                                        use_guidance=True, guidance_weight=1.8,
                                        temperature=0.5))(key, inp, cond)
    assert out.shape == shape
    assert jnp.array_equal(out[inp.mask], inp.values[inp.mask])  # exact, values outside [-1, 1]
    free = out[~inp.mask]
    assert bool(jnp.all(jnp.isfinite(free))) and float(jnp.std(free)) > 0.0


def staged_gaussian_denoiser(schedule, runs: list):
    """gaussian_denoiser as a StagedDenoiser: prepare tabulates abar for levels < num_levels and
    the per-example mean; `runs` records (num_levels, how often prepare ran on the device)."""

    def prepare(num_levels, cond, use_cond):
        mu = jnp.where(use_cond, MU_C, MU_U)
        if cond is not None:
            mu = mu + 0.1 * use_cond * cond[:, 0]
        jax.debug.callback(lambda: runs.append(num_levels))
        return {"abar": schedule.alphas_cumprod[:num_levels], "mu": mu}

    def apply(x, k, tables):
        a = tables["abar"][k][:, None, None]
        mu = tables["mu"][:, None, None]
        return jnp.sqrt(1.0 - a) * (x - jnp.sqrt(a) * mu) / (a * SIGMA**2 + 1.0 - a)

    return StagedDenoiser(prepare=prepare, apply=apply)


@pytest.mark.parametrize("sampler,levels", [("ddpm", 16), ("ddim", 16), ("warm_ddpm", 8),
                                            ("warm_ddim", 8)])
def test_staged_denoiser_prepares_once_and_matches(sampler, levels, key):
    # Same samples as the one-stage denoiser, with prepare run once per sample (not per step)
    # for exactly the levels the sampler visits.
    s = cosine_schedule(16)
    shape = (3, 6, 2)
    cond = jax.random.normal(key, (3, 1))
    run, runs = _samplers(s)[sampler], []
    kw = dict(shape=shape, cond=cond, inpaint=random_inpaint(key, shape), use_guidance=True,
              guidance_weight=1.8, temperature=0.5)
    staged = jax.jit(lambda k: run(staged_gaussian_denoiser(s, runs), k, **kw))(key)
    plain = jax.jit(lambda k: run(gaussian_denoiser(s), k, **kw))(key)
    np.testing.assert_allclose(staged, plain, atol=1e-5)
    jax.effects_barrier()
    assert runs == [levels]


@pytest.mark.parametrize("sampler", ["ddpm", "ddim", "warm_ddpm"])
def test_guidance_weight_one_equals_conditional(sampler, key):
    s = cosine_schedule(16)
    shape = (4, 6, 2)
    cond = jax.random.normal(key, (4, 3))
    run = _samplers(s)[sampler]
    fn = gaussian_denoiser(s)
    sample = jax.jit(lambda k, w: run(fn, k, shape=shape, cond=cond, use_guidance=True,
                                      guidance_weight=w))
    guided = sample(key, 1.0)
    plain = jax.jit(lambda k: run(fn, k, shape=shape, cond=cond))(key)
    np.testing.assert_allclose(guided, plain, atol=1e-5)
    assert not np.allclose(sample(key, 3.0), plain, atol=1e-2)  # the weight matters


def test_guidance_combines_conditional_and_unconditional(key):
    """One batched forward of 2B with use_cond = [True]*B + [False]*B; eps_u + w (eps_c - eps_u)."""
    s = cosine_schedule(16)
    shape, w = (3, 5, 2), 2.5
    cond = jax.random.normal(key, (3, 1))
    inner = gaussian_denoiser(s)
    calls, flags = [], []

    def recording(x, k, c, use_cond):
        calls.append((x.shape, c.shape))
        jax.debug.callback(lambda u: flags.append(np.asarray(u)), use_cond)
        return inner(x, k, c, use_cond)

    def manual(x, k, c, use_cond):
        eps_c = inner(x, k, c, jnp.ones_like(use_cond))
        eps_u = inner(x, k, c, jnp.zeros_like(use_cond))
        return eps_u + w * (eps_c - eps_u)

    for sampler in ("ddpm", "ddim"):
        run = _samplers(s)[sampler]
        guided = jax.jit(lambda k: run(recording, k, shape=shape, cond=cond, use_guidance=True,
                                       guidance_weight=w))(key)
        ref = jax.jit(lambda k: run(manual, k, shape=shape, cond=cond))(key)
        np.testing.assert_allclose(guided, ref, atol=1e-4)
    assert calls[0] == ((6, 5, 2), (6, 1))  # one batched forward per step
    assert len(flags) == 16 + 7  # K DDPM steps + 7 DDIM steps
    assert all(np.array_equal(f, [True] * 3 + [False] * 3) for f in flags)
    # Per-example weights: [B].
    ws = jnp.array([1.0, 2.5, 2.5])
    per = jax.jit(lambda k: ddpm_sample(inner, s, k, shape=shape, cond=cond, use_guidance=True,
                                        guidance_weight=ws))(key)
    ref = jax.jit(lambda k: ddpm_sample(manual, s, k, shape=shape, cond=cond))(key)
    np.testing.assert_allclose(per[1:], ref[1:], atol=1e-4)
    assert not np.allclose(per[0], ref[0], atol=1e-3)


@pytest.mark.parametrize("sampler", ["ddpm", "ddim", "warm_ddpm"])
def test_temperature_zero_is_deterministic(sampler):
    s = cosine_schedule(16)
    run = _samplers(s)[sampler]
    fn = gaussian_denoiser(s)
    shape = (2, 4, 3)
    sample = jax.jit(lambda k, t: run(fn, k, shape=shape, cond=None, temperature=t))
    a = sample(jax.random.PRNGKey(1), 0.0)
    if sampler != "warm_ddpm":  # (the warm start's plan is drawn from the key in this helper)
        b = sample(jax.random.PRNGKey(2), 0.0)
        assert jnp.array_equal(a, b)
        np.testing.assert_allclose(a, MU_U, atol=1e-4)  # noise-free: the data mode
    assert not jnp.array_equal(sample(jax.random.PRNGKey(1), 1.0), sample(jax.random.PRNGKey(2), 1.0))
    # Per-example temperature [B]: example 0 noise-free, example 1 not.
    t = jnp.array([0.0, 1.0])
    c = sample(jax.random.PRNGKey(3), t)
    d = sample(jax.random.PRNGKey(4), t)
    if sampler != "warm_ddpm":
        assert jnp.array_equal(c[0], d[0])
    assert not jnp.array_equal(c[1], d[1])


def _exact_std(schedule, sigma, levels, temperature=1.0, ddim=False):
    """Std of the sampler's output for Gaussian data with the exact denoiser, by the linear
    recursion on d = x_k - sqrt(abar_k) mu (float64)."""
    a = np.asarray(schedule.alphas_cumprod, np.float64)
    var = temperature**2
    for i, k in enumerate(levels):
        v = a[k] * sigma**2 + 1.0 - a[k]
        if ddim:
            a_prev = a[levels[i + 1]] if i + 1 < len(levels) else 1.0
            gain = (np.sqrt(a[k] * a_prev) * sigma**2 + np.sqrt((1 - a[k]) * (1 - a_prev))) / v
            var = gain**2 * var
        else:
            c1 = float(schedule.posterior_mean_coef1[k])
            c2 = float(schedule.posterior_mean_coef2[k])
            gain = c1 * np.sqrt(a[k]) * sigma**2 / v + c2
            noise = float(schedule.posterior_variance[k]) if k > 0 else 0.0
            var = gain**2 * var + noise * temperature**2
    return float(np.sqrt(var))


def test_exact_denoiser_matches_linear_gaussian_theory(key):
    """With the exact eps of Gaussian data, the output's mean and std match the closed form."""
    s = cosine_schedule(50)
    fn = gaussian_denoiser(s)
    shape = (20000, 1, 1)
    cases = [
        ("ddpm", lambda: ddpm_sample(fn, s, key, shape=shape), list(range(49, -1, -1)), 1.0),
        ("ddpm_t", lambda: ddpm_sample(fn, s, key, shape=shape, temperature=0.5),
         list(range(49, -1, -1)), 0.5),
        ("ddim", lambda: ddim_sample(fn, s, key, shape=shape, num_sample_steps=10),
         list(ddim_levels(50, 10)), 1.0),
    ]
    for name, run, levels, temp in cases:
        out = np.asarray(jax.jit(run)())
        expected = _exact_std(s, SIGMA, levels, temp, ddim=name == "ddim")
        assert abs(out.mean() - MU_U) < 0.01, name
        assert abs(out.std() / expected - 1.0) < 0.04, (name, out.std(), expected)


def test_ddim_levels():
    assert list(ddim_levels(10, 10)) == list(range(9, -1, -1))
    lv = ddim_levels(200, 13)
    assert lv[0] == 199 and lv[-1] == 0 and len(set(lv)) == 13 and np.all(np.diff(lv) < 0)
    assert list(ddim_levels(7, 1)) == [6]
    with pytest.raises(ValueError, match="num_sample_steps"):
        ddim_levels(10, 11)


# ------------------------------------------------------------------------------------ warm start


def test_warm_start_full_depth_is_full_sampler(key):
    s = cosine_schedule(30)
    fn = gaussian_denoiser(s)
    shape = (4, 6, 2)
    inp = random_inpaint(key, shape)
    full = jax.jit(lambda k: ddpm_sample(fn, s, k, shape=shape, inpaint=inp))(key)
    warm_fn = jax.jit(lambda k, plan: warm_start_sample(fn, s, k, previous_plan=plan, shift=1,
                                                        start_step=30, inpaint=inp))
    for plan_value in (-1.0, 1.0):
        warm = warm_fn(key, jnp.full(shape, plan_value))
        # Only sqrt(abar_{K-1}) ~ 1e-3 of the old plan survives the re-noising.
        np.testing.assert_allclose(warm, full, atol=5e-3)


@pytest.mark.parametrize("sampler", ["ddpm", "ddim"])
def test_warm_start_shift_moves_plan(sampler, key):
    """With a denoiser that inverts noise-free q_sample and temperature 0, the warm start returns
    the shifted plan; a mismatch between the re-noising level and the first denoising level
    would scale it by sqrt(abar_k / abar_{k'})."""
    s = cosine_schedule(20)
    shape = (2, 7, 3)
    plan = jax.random.uniform(key, shape, minval=-1.0, maxval=1.0)

    def inverse_x0(x, k, cond, use_cond):  # x0 prediction
        return x * s.sqrt_recip_alphas_cumprod[k][:, None, None]

    @jax.jit
    def run(plan, shift):
        return warm_start_sample(inverse_x0, s, key, previous_plan=plan, shift=shift,
                                 start_step=12, temperature=0.0, predict_epsilon=False,
                                 sampler=sampler, num_sample_steps=5)

    for shift in (0, 1, 3):
        expected = np.asarray(plan)[:, np.minimum(np.arange(7) + shift, 6)]
        np.testing.assert_allclose(run(plan, shift), expected, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(shift_plan(plan, 2)[:, -3:], np.repeat(plan[:, -1:], 3, axis=1))


def test_warm_start_errors(key):
    s = cosine_schedule(10)
    fn = gaussian_denoiser(s)
    plan = jnp.zeros((1, 4, 2))
    with pytest.raises(ValueError, match="start_step"):
        warm_start_sample(fn, s, key, previous_plan=plan, shift=1, start_step=11)
    with pytest.raises(ValueError, match="sampler"):
        warm_start_sample(fn, s, key, previous_plan=plan, shift=1, start_step=5, sampler="euler")
    with pytest.raises(ValueError, match="cond"):
        ddpm_sample(fn, s, key, shape=(1, 4, 2), use_guidance=True)
    with pytest.raises(ValueError, match="shape"):
        ddpm_sample(fn, s, key, shape=(4, 2))


# ------------------------------------------------------------------------------- jit and vmap


def test_vmap_over_environments_matches_loop(key):
    """A caller vmaps a B=1 sampler over environments (per-env condition, inpaint, key)."""
    s = cosine_schedule(12)
    fn = gaussian_denoiser(s)
    n_env, shape = 5, (1, 6, 2)
    keys = jax.random.split(key, n_env)
    first = jax.random.uniform(key, (n_env, 1, 2), minval=-1.0, maxval=1.0)
    conds = jax.random.normal(jax.random.fold_in(key, 1), (n_env, 1, 3))
    traces = []

    def plan_one(k, obs, c, w):
        traces.append(1)
        inp = inpaint_first(obs, shape)
        x = ddpm_sample(fn, s, k, shape=shape, cond=c, inpaint=inp, use_guidance=True,
                        guidance_weight=w, temperature=0.5)
        y = ddim_sample(fn, s, k, shape=shape, cond=c, inpaint=inp, num_sample_steps=4)
        z = warm_start_sample(fn, s, k, previous_plan=x, shift=1, start_step=5, cond=c,
                              inpaint=inp)
        return x, y, z

    batched = jax.jit(jax.vmap(plan_one, in_axes=(0, 0, 0, None)))
    outs = batched(keys, first, conds, 1.8)
    batched(keys, first, conds, 2.2)  # a traced guidance weight does not recompile
    assert len(traces) == 1
    single = jax.jit(plan_one)
    for e in range(n_env):
        ref = single(keys[e], first[e], conds[e], 1.8)
        for o, r in zip(outs, ref):
            np.testing.assert_allclose(o[e], r, atol=1e-5)
            assert jnp.array_equal(o[e][:, 0], first[e])


# ------------------------------------------------------------------------------- trained toy


K_TOY = 200


class ToyDenoiser(nn.Module):
    """A tiny MLP eps predictor for x: [B, 1, 2] with a scalar condition."""

    @nn.compact
    def __call__(self, x, k, cond, use_cond):
        b = x.shape[0]
        freqs = jnp.exp(jnp.linspace(0.0, np.log(100.0), 8))
        t = k.astype(jnp.float32)[:, None] / K_TOY * freqs[None, :]
        u = use_cond.astype(jnp.float32)[:, None]
        c = jnp.zeros((b, 1)) if cond is None else cond * u
        h = jnp.concatenate([x.reshape(b, -1), jnp.sin(t), jnp.cos(t), c, u], axis=-1)
        for _ in range(3):
            h = nn.silu(nn.Dense(128)(h))
        return nn.Dense(x.shape[1] * x.shape[2])(h).reshape(x.shape)


def toy_data(key, batch):
    """dim 0: mixture of N(+-0.5, 0.15^2); dim 1: N(0.3 c, 0.25^2), c = +-1 is the condition."""
    k1, k2, k3, k4 = jax.random.split(key, 4)
    c = jnp.where(jax.random.bernoulli(k1, 0.5, (batch, 1)), 1.0, -1.0)
    mode = jnp.where(jax.random.bernoulli(k2, 0.5, (batch,)), 0.5, -0.5)
    d0 = mode + 0.15 * jax.random.normal(k3, (batch,))
    d1 = 0.3 * c[:, 0] + 0.25 * jax.random.normal(k4, (batch,))
    return jnp.stack([d0, d1], axis=-1)[:, None, :], c


@pytest.fixture(scope="module")
def trained_toy():
    schedule = cosine_schedule(K_TOY)
    model = ToyDenoiser()
    params = model.init(jax.random.PRNGKey(0), jnp.zeros((1, 1, 2)), jnp.zeros((1,), jnp.int32),
                        jnp.zeros((1, 1)), jnp.ones((1,), bool))
    steps = 4000
    opt = optax.adam(optax.cosine_decay_schedule(3e-3, steps, 0.05))

    @jax.jit
    def train(params, key):
        def step(carry, i):
            p, state = carry
            data_key, loss_key = jax.random.split(jax.random.fold_in(key, i))
            x0, c = toy_data(data_key, 256)

            def loss_fn(p):
                fn = lambda x, k, cc, u: model.apply(p, x, k, cc, u)  # noqa: E731
                return diffusion_loss(fn, schedule, x0, c, loss_key, cond_dropout=0.25)

            (loss, _), grads = jax.value_and_grad(loss_fn, has_aux=True)(p)
            updates, state = opt.update(grads, state, p)
            return (optax.apply_updates(p, updates), state), loss

        (params, _), losses = jax.lax.scan(step, (params, opt.init(params)), jnp.arange(steps))
        return params, losses

    params, losses = train(params, jax.random.PRNGKey(1))
    return schedule, model, params, np.asarray(losses)


def test_trained_toy_reproduces_distribution(trained_toy):
    """DDPM (guided, w = 1, and unconditional) and DDIM (50 of 200 steps) on a trained MLP
    reproduce the toy's moments: mean within 0.08, std within 15% (even with the exact score,
    K = 200 DDPM is about 3% narrow on the 0.25-std dimension and coarse DDIM more), and keep
    dim 0 bimodal."""
    schedule, model, params, losses = trained_toy
    assert losses[-200:].mean() < 0.8 * losses[:50].mean()
    n = 2000

    @jax.jit
    def sample(params, key, c):
        fn = lambda x, k, cc, u: model.apply(params, x, k, cc, u)  # noqa: E731
        cond = jnp.full((n, 1), c)
        return (
            ddpm_sample(fn, schedule, key, shape=(n, 1, 2), cond=cond, use_guidance=True,
                        guidance_weight=1.0),
            ddim_sample(fn, schedule, key, shape=(n, 1, 2), cond=cond, num_sample_steps=50),
            ddpm_sample(fn, schedule, key, shape=(n, 1, 2), cond=None),
        )

    for c in (1.0, -1.0):
        outs = sample(params, jax.random.PRNGKey(2), c)
        targets = [(0.3 * c, 0.25)] * 2 + [(0.0, float(np.sqrt(0.3**2 + 0.25**2)))]
        for out, (mean1, std1) in zip(outs, targets):
            x = np.asarray(out[:, 0])
            for dim, (m, sd) in enumerate([(0.0, float(np.sqrt(0.25 + 0.15**2))), (mean1, std1)]):
                assert abs(x[:, dim].mean() - m) < 0.08, (c, dim, x[:, dim].mean(), m)
                assert abs(x[:, dim].std() / sd - 1.0) < 0.15, (c, dim, x[:, dim].std(), sd)
            # True mass between the modes (|x| < 0.2) is 2.3%.
            assert np.mean(np.abs(x[:, 0]) < 0.2) < 0.08
