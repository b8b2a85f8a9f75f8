"""Network-agnostic DDPM / DDIM machinery: training loss, samplers, inpainting, warm start.

Conventions
- A denoiser is a function `denoise_fn(x_t: [B, H, C], k: [B] int32, cond: [B, D] | None,
  use_cond: [B] bool) -> [B, H, C]`, a closure over parameters built by the caller. Its output is
  the noise epsilon (predict_epsilon=True) or x_0. The samplers also take a `StagedDenoiser`,
  whose work that depends on the level and the condition alone runs once, before the loop.
- Level k runs 0..K-1, k = K-1 the noisiest.
- Nothing here is jitted itself: call it inside the caller's `jax.jit` (with parameters passed as
  jit arguments, so new parameters do not recompile). Shapes, step counts, `use_guidance`,
  `clip_denoised`, `predict_epsilon` and the sampler name are static; guidance weight,
  temperature, conditions and inpainting values are traced. Every sampler is one `lax.scan`.
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple, Optional

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from dstacks_jax.generative.schedules import DiffusionSchedule

DenoiseFn = Callable[[jax.Array, jax.Array, Optional[jax.Array], jax.Array], jax.Array]


class StagedDenoiser(NamedTuple):
    """A denoiser in two stages, so a sampler can take what does not depend on x_t out of its loop.

    prepare(num_levels: int (static), cond: [B, D] | None, use_cond: [B] bool) -> tables (a pytree
    valid for levels 0..num_levels-1); apply(x_t: [B, H, C], k: [B] int32, tables) -> [B, H, C],
    equal (up to float rounding) to the one-stage denoiser's output for the same cond / use_cond.
    """

    prepare: Callable[[int, Optional[jax.Array], jax.Array], Any]
    apply: Callable[[jax.Array, jax.Array, Any], jax.Array]


# --------------------------------------------------------------------------------------------
# Inpainting
# --------------------------------------------------------------------------------------------


@flax.struct.dataclass
class Inpaint:
    """Entries fixed during training and sampling.

    mask: [B, H, C] bool (or same-rank broadcastable to x), True = fixed to `values`.
    values: [B, H, C] (or same-rank broadcastable), the fixed values (ignored where mask is False).
    """

    mask: jax.Array
    values: jax.Array


def apply_inpaint(x: jax.Array, inpaint: Inpaint) -> jax.Array:
    """x: [B, H, C] -> where(mask, values, x), broadcast explicitly to x.shape."""
    if jnp.ndim(inpaint.mask) != x.ndim or jnp.ndim(inpaint.values) != x.ndim:
        raise ValueError(
            f"inpaint.mask / inpaint.values must have rank {x.ndim} like x {x.shape}, got "
            f"mask {jnp.shape(inpaint.mask)} and values {jnp.shape(inpaint.values)}"
        )
    mask = jnp.broadcast_to(inpaint.mask, x.shape)
    values = jnp.broadcast_to(inpaint.values, x.shape).astype(x.dtype)
    return jnp.where(mask, values, x)


def inpaint_none(shape: tuple[int, ...], dtype=jnp.float32) -> Inpaint:
    """Nothing fixed, for x of the given shape."""
    return Inpaint(mask=jnp.zeros(shape, dtype=bool), values=jnp.zeros(shape, dtype=dtype))


def inpaint_positions(
    values: jax.Array, positions_mask: jax.Array, dims_mask: jax.Array | None = None
) -> Inpaint:
    """Fixes values at the chosen positions and channels.

    values: [B, H, C]; positions_mask: [B, H] bool (or [H]); dims_mask: [C] bool (None = all).
    Entry (b, h, c) is fixed iff positions_mask[b, h] and dims_mask[c].
    """
    if values.ndim != 3:
        raise ValueError(f"values must have shape [B, H, C], got {values.shape}")
    b, h, c = values.shape
    positions_mask = jnp.asarray(positions_mask, dtype=bool)
    if positions_mask.shape == (h,):
        positions_mask = jnp.broadcast_to(positions_mask[None, :], (b, h))
    if positions_mask.shape != (b, h):
        raise ValueError(f"positions_mask must have shape {(b, h)} or {(h,)}, got {positions_mask.shape}")
    if dims_mask is None:
        dims_mask = jnp.ones((c,), dtype=bool)
    dims_mask = jnp.asarray(dims_mask, dtype=bool)
    if dims_mask.shape != (c,):
        raise ValueError(f"dims_mask must have shape {(c,)}, got {dims_mask.shape}")
    mask = positions_mask[:, :, None] & dims_mask[None, None, :]
    return Inpaint(mask=mask, values=values)


def inpaint_first(
    first: jax.Array, shape: tuple[int, int, int], dims_mask: jax.Array | None = None
) -> Inpaint:
    """Fixes position 0 (e.g. the current observation). first: [B, C'] with C' = C or C' = sum(dims_mask).

    With dims_mask given and first of width sum(dims_mask), the values are scattered into those
    channels (dims_mask must then be concrete, e.g. NumPy).
    """
    b, h, c = shape
    if dims_mask is None:
        dims_mask = np.ones((c,), dtype=bool)
    if first.shape[-1] != c:
        idx = np.flatnonzero(np.asarray(dims_mask))
        if first.shape != (b, idx.size):
            raise ValueError(f"first must have shape {(b, c)} or {(b, idx.size)}, got {first.shape}")
        first = jnp.zeros((b, c), first.dtype).at[:, idx].set(first)
    values = jnp.zeros(shape, first.dtype).at[:, 0, :].set(first)
    positions = jnp.zeros((b, h), bool).at[:, 0].set(True)
    return inpaint_positions(values, positions, dims_mask)


def merge_inpaints(first: Inpaint, second: Inpaint) -> Inpaint:
    """Union of two inpaintings; where both fix an entry, `second` wins."""
    mask = jnp.logical_or(first.mask, second.mask)
    values = jnp.where(second.mask, second.values, first.values)
    return Inpaint(mask=mask, values=values)


# --------------------------------------------------------------------------------------------
# Forward process and loss
# --------------------------------------------------------------------------------------------


def _per_example(table: jax.Array, k: jax.Array, x: jax.Array) -> jax.Array:
    """table: [K], k: [B] -> table[k] shaped [B, 1, ..., 1] to scale x: [B, ...]."""
    return table[k].reshape((x.shape[0],) + (1,) * (x.ndim - 1))


def _scale(value: float | jax.Array, x: jax.Array, name: str) -> jax.Array:
    """A scalar or per-example [B] value, shaped to multiply x: [B, ...]."""
    value = jnp.asarray(value, dtype=x.dtype)
    if value.ndim == 0:
        return value
    if value.shape != (x.shape[0],):
        raise ValueError(f"{name} must be a scalar or have shape [{x.shape[0]}], got {value.shape}")
    return value.reshape((x.shape[0],) + (1,) * (x.ndim - 1))


def q_sample(schedule: DiffusionSchedule, x0: jax.Array, k: jax.Array, noise: jax.Array) -> jax.Array:
    """x_k = sqrt(abar_k) x0 + sqrt(1 - abar_k) noise. x0, noise: [B, H, C]; k: [B] int."""
    if k.shape != (x0.shape[0],):
        raise ValueError(f"k must have shape [{x0.shape[0]}], got {k.shape}")
    return (
        _per_example(schedule.sqrt_alphas_cumprod, k, x0) * x0
        + _per_example(schedule.sqrt_one_minus_alphas_cumprod, k, x0) * noise
    )


def _check_x(x: jax.Array, name: str) -> None:
    if x.ndim != 3:
        raise ValueError(f"{name} must have shape [B, H, C], got {x.shape}")


def _check_cond(cond: jax.Array | None, batch: int) -> None:
    if cond is not None and (cond.ndim != 2 or cond.shape[0] != batch):
        raise ValueError(f"cond must have shape [{batch}, D] or be None, got {cond.shape}")


def diffusion_loss(
    denoise_fn: DenoiseFn,
    schedule: DiffusionSchedule,
    x0: jax.Array,
    cond: jax.Array | None,
    key: jax.Array,
    *,
    inpaint: Inpaint | None = None,
    loss_weights: jax.Array | float = 1.0,
    cond_dropout: float | jax.Array = 0.0,
    predict_epsilon: bool = True,
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """Weighted denoising L2 loss over the non-inpainted entries.

    x0: [B, H, C]; cond: [B, D] | None; loss_weights: scalar or same-rank broadcastable to x0.
    k ~ U{0..K-1}; x_k = q_sample(x0, k, noise) with the inpainted entries set to their values (the
    network sees them clean, as at sampling time); use_cond ~ Bernoulli(1 - cond_dropout) (all
    False when cond is None). loss = sum(w (pred - target)^2) / max(sum(w), 1e-8) with
    w = loss_weights * ~mask; target = noise or x0.
    """
    _check_x(x0, "x0")
    batch = x0.shape[0]
    _check_cond(cond, batch)
    if inpaint is None:
        inpaint = inpaint_none(x0.shape, x0.dtype)
    k_key, noise_key, drop_key = jax.random.split(key, 3)
    k = jax.random.randint(k_key, (batch,), 0, schedule.num_steps, dtype=jnp.int32)
    noise = jax.random.normal(noise_key, x0.shape, x0.dtype)
    x_k = apply_inpaint(q_sample(schedule, x0, k, noise), inpaint)
    if cond is None:
        use_cond = jnp.zeros((batch,), dtype=bool)
    else:
        use_cond = jax.random.bernoulli(drop_key, 1.0 - jnp.asarray(cond_dropout), (batch,))
    pred = denoise_fn(x_k, k, cond, use_cond)
    if pred.shape != x0.shape:
        raise ValueError(f"denoise_fn output must have shape {x0.shape}, got {pred.shape}")
    target = noise if predict_epsilon else x0
    weights = jnp.asarray(loss_weights, x0.dtype)
    if weights.ndim not in (0, x0.ndim):
        raise ValueError(f"loss_weights must be a scalar or have rank {x0.ndim}, got {weights.shape}")
    free = ~jnp.broadcast_to(inpaint.mask, x0.shape)
    w = jnp.broadcast_to(weights, x0.shape) * free.astype(x0.dtype)
    sq = jnp.square(pred - target)
    weight_sum = jnp.sum(w)
    loss = jnp.sum(w * sq) / jnp.maximum(weight_sum, 1e-8)
    free_count = jnp.maximum(jnp.sum(free.astype(x0.dtype)), 1.0)
    metrics = {
        "loss": loss,
        "mse": jnp.sum(sq * free.astype(x0.dtype)) / free_count,
        "weight_sum": weight_sum,
        "cond_fraction": jnp.mean(use_cond.astype(jnp.float32)),
    }
    return loss, metrics


# --------------------------------------------------------------------------------------------
# Reverse-process pieces
# --------------------------------------------------------------------------------------------


GuidedFn = Callable[[jax.Array, jax.Array], jax.Array]


def _bind_denoiser(denoise_fn: DenoiseFn | StagedDenoiser, g: "_Guide", batch: int,
                   levels: np.ndarray) -> GuidedFn:
    """The denoiser output at a scalar level k (one of the static `levels`) for x: [B, H, C],
    with classifier-free guidance if g.use_guidance; a StagedDenoiser's prepare runs here, once,
    outside the sampler's loop, for levels 0..max(levels).

    Guidance is one batched forward over concat([x, x]) with use_cond = [True]*B + [False]*B, then
    out_u + w (out_c - out_u) (the same combination for eps or x0 outputs).
    """
    copies = 2 if g.use_guidance else 1
    if g.use_guidance:
        cond = jnp.concatenate([g.cond, g.cond], axis=0)
        use_cond = jnp.concatenate([jnp.ones((batch,), bool), jnp.zeros((batch,), bool)])
    else:
        cond, use_cond = g.cond, jnp.full((batch,), g.cond is not None, dtype=bool)
    if isinstance(denoise_fn, StagedDenoiser):
        tables = denoise_fn.prepare(int(np.max(levels)) + 1, cond, use_cond)
        forward = lambda x, k_vec: denoise_fn.apply(x, k_vec, tables)
    else:
        forward = lambda x, k_vec: denoise_fn(x, k_vec, cond, use_cond)

    def guided(x: jax.Array, k: jax.Array) -> jax.Array:
        k_vec = jnp.full((copies * batch,), k, dtype=jnp.int32)
        if not g.use_guidance:
            return forward(x, k_vec)
        out = forward(jnp.concatenate([x, x], axis=0), k_vec)
        out_c, out_u = out[:batch], out[batch:]
        return out_u + _scale(g.guidance_weight, out_u, "guidance_weight") * (out_c - out_u)

    return guided


def _predict_x0(
    schedule: DiffusionSchedule, x: jax.Array, k: jax.Array, out: jax.Array, predict_epsilon: bool
) -> jax.Array:
    """x0 estimate from a denoiser output at scalar level k."""
    if not predict_epsilon:
        return out
    return schedule.sqrt_recip_alphas_cumprod[k] * x - schedule.sqrt_recipm1_alphas_cumprod[k] * out


class _Guide(flax.struct.PyTreeNode):
    """What every reverse step needs besides x and k (a pytree: traced parts are leaves)."""

    cond: Optional[jax.Array]
    inpaint: Inpaint
    guidance_weight: jax.Array
    temperature: jax.Array
    use_guidance: bool = flax.struct.field(pytree_node=False)
    clip_denoised: bool = flax.struct.field(pytree_node=False)
    predict_epsilon: bool = flax.struct.field(pytree_node=False)


def _denoised(guided: GuidedFn, schedule: DiffusionSchedule, x, k, g: _Guide):
    """(x0 estimate, raw denoiser output) at scalar level k, x0 clipped if asked."""
    out = guided(x, k)
    x0 = _predict_x0(schedule, x, k, out, g.predict_epsilon)
    if g.clip_denoised:
        x0 = jnp.clip(x0, -1.0, 1.0)
    return x0, out


def _ddpm_loop(denoise_fn, schedule, x, levels: np.ndarray, key, g: _Guide) -> jax.Array:
    """Ancestral DDPM steps over the descending static integer levels [N] (ending at 0), one
    scan."""
    guided = _bind_denoiser(denoise_fn, g, x.shape[0], levels)
    step = lambda x, k: (_ddpm_step(guided, schedule, x, k, key, g), None)
    x, _ = jax.lax.scan(step, x, jnp.asarray(levels))
    return x


def _ddpm_step(guided: GuidedFn, schedule: DiffusionSchedule, x, k, key, g: _Guide) -> jax.Array:
    """One ancestral step from scalar level k to k - 1 (inpainted)."""
    x0, _ = _denoised(guided, schedule, x, k, g)
    mean = schedule.posterior_mean_coef1[k] * x0 + schedule.posterior_mean_coef2[k] * x
    # No noise at the last step (k = 0): its posterior variance is zero.
    std = jnp.where(k > 0, jnp.exp(0.5 * schedule.posterior_log_variance_clipped[k]), 0.0)
    noise = jax.random.normal(jax.random.fold_in(key, k), x.shape, x.dtype)
    x = mean + std * _scale(g.temperature, x, "temperature") * noise
    return apply_inpaint(x, g.inpaint)


def _ddim_loop(denoise_fn, schedule, x, levels: np.ndarray, prev_levels: np.ndarray, key,
               g: _Guide, eta) -> jax.Array:
    """DDIM steps from the static levels[i] to prev_levels[i] (-1 = clean data), one scan."""
    guided = _bind_denoiser(denoise_fn, g, x.shape[0], levels)

    def step(x, ks):
        k, k_prev = ks
        x0, out = _denoised(guided, schedule, x, k, g)
        abar = schedule.alphas_cumprod[k]
        abar_prev = jnp.where(k_prev >= 0, schedule.alphas_cumprod[jnp.maximum(k_prev, 0)], 1.0)
        if g.predict_epsilon and not g.clip_denoised:
            eps = out
        else:  # Keep eps consistent with the (clipped) x0 actually used.
            eps = (x - jnp.sqrt(abar) * x0) / jnp.sqrt(1.0 - abar)
        sigma = eta * jnp.sqrt((1.0 - abar_prev) / (1.0 - abar) * (1.0 - abar / abar_prev))
        direction = jnp.sqrt(jnp.maximum(1.0 - abar_prev - sigma**2, 0.0)) * eps
        noise = jax.random.normal(jax.random.fold_in(key, k), x.shape, x.dtype)
        noise = sigma * _scale(g.temperature, x, "temperature") * noise
        x = jnp.sqrt(abar_prev) * x0 + direction + noise
        return apply_inpaint(x, g.inpaint), None

    x, _ = jax.lax.scan(step, x, (jnp.asarray(levels), jnp.asarray(prev_levels)))
    return x


def ddim_levels(num_steps: int, num_sample_steps: int) -> np.ndarray:
    """Evenly spaced levels of 0..num_steps-1, descending, always including num_steps-1 and 0
    (only num_steps-1 when num_sample_steps == 1). Static: [num_sample_steps] int32."""
    if not 1 <= num_sample_steps <= num_steps:
        raise ValueError(f"num_sample_steps must lie in [1, {num_steps}], got {num_sample_steps}")
    if num_sample_steps == 1:
        return np.array([num_steps - 1], dtype=np.int32)
    # floor(x + 0.5), not np.round: banker's rounding could merge two neighbours.
    grid = np.floor(np.linspace(0.0, num_steps - 1, num_sample_steps) + 0.5).astype(np.int32)
    return grid[::-1].copy()


def _make_guide(shape, cond, inpaint, guidance_weight, use_guidance, temperature,
                clip_denoised, predict_epsilon) -> _Guide:
    if len(shape) != 3:
        raise ValueError(f"shape must be (B, H, C), got {shape}")
    _check_cond(cond, shape[0])
    if use_guidance and cond is None:
        raise ValueError("use_guidance=True needs cond of shape [B, D], got cond=None")
    if inpaint is None:
        inpaint = inpaint_none(tuple(shape))
    return _Guide(
        cond=cond,
        inpaint=inpaint,
        guidance_weight=jnp.asarray(guidance_weight, jnp.float32),
        temperature=jnp.asarray(temperature, jnp.float32),
        use_guidance=bool(use_guidance),
        clip_denoised=bool(clip_denoised),
        predict_epsilon=bool(predict_epsilon),
    )


# --------------------------------------------------------------------------------------------
# Samplers
# --------------------------------------------------------------------------------------------


def ddpm_sample(
    denoise_fn: DenoiseFn | StagedDenoiser,
    schedule: DiffusionSchedule,
    key: jax.Array,
    *,
    shape: tuple[int, int, int],
    cond: jax.Array | None = None,
    inpaint: Inpaint | None = None,
    guidance_weight: float | jax.Array = 1.0,
    use_guidance: bool = False,
    temperature: float | jax.Array = 1.0,
    clip_denoised: bool = True,
    predict_epsilon: bool = True,
) -> jax.Array:
    """Ancestral DDPM sampling over all K levels -> x0: [B, H, C].

    Initial noise and every step's noise are scaled by temperature (scalar or [B]); the sample is
    inpainted initially and after every step, so fixed entries equal their values exactly.
    guidance_weight: scalar or [B]; used only when use_guidance (static).
    """
    g = _make_guide(shape, cond, inpaint, guidance_weight, use_guidance, temperature,
                    clip_denoised, predict_epsilon)
    init_key, loop_key = jax.random.split(key)
    x = jax.random.normal(init_key, tuple(shape), jnp.float32)
    x = apply_inpaint(x * _scale(g.temperature, x, "temperature"), g.inpaint)
    levels = np.arange(schedule.num_steps - 1, -1, -1, dtype=np.int32)
    return _ddpm_loop(denoise_fn, schedule, x, levels, loop_key, g)


def ddim_sample(
    denoise_fn: DenoiseFn | StagedDenoiser,
    schedule: DiffusionSchedule,
    key: jax.Array,
    *,
    shape: tuple[int, int, int],
    cond: jax.Array | None = None,
    inpaint: Inpaint | None = None,
    guidance_weight: float | jax.Array = 1.0,
    use_guidance: bool = False,
    temperature: float | jax.Array = 1.0,
    clip_denoised: bool = True,
    predict_epsilon: bool = True,
    num_sample_steps: int | None = None,
    eta: float | jax.Array = 0.0,
) -> jax.Array:
    """DDIM sampling over `ddim_levels(K, num_sample_steps)` (None = all K) -> x0: [B, H, C].

    eta = 0 is deterministic given the initial noise; eta = 1 matches DDPM's variance. The last
    step goes to clean data (abar = 1), so it adds no noise.
    """
    g = _make_guide(shape, cond, inpaint, guidance_weight, use_guidance, temperature,
                    clip_denoised, predict_epsilon)
    steps = schedule.num_steps if num_sample_steps is None else num_sample_steps
    levels = ddim_levels(schedule.num_steps, steps)
    init_key, loop_key = jax.random.split(key)
    x = jax.random.normal(init_key, tuple(shape), jnp.float32)
    x = apply_inpaint(x * _scale(g.temperature, x, "temperature"), g.inpaint)
    return _ddim_from(denoise_fn, schedule, x, levels, loop_key, g, eta)


def _ddim_from(denoise_fn, schedule, x, levels: np.ndarray, key, g: _Guide, eta) -> jax.Array:
    prev = np.concatenate([levels[1:], [-1]]).astype(np.int32)
    return _ddim_loop(denoise_fn, schedule, x, levels, prev, key, g, jnp.asarray(eta, jnp.float32))


def shift_plan(plan: jax.Array, shift: int | jax.Array) -> jax.Array:
    """plan: [B, H, C] moved left by shift >= 0 positions; the last row repeats at the end."""
    horizon = plan.shape[1]
    idx = jnp.clip(jnp.arange(horizon) + jnp.asarray(shift, jnp.int32), 0, horizon - 1)
    return jnp.take(plan, idx, axis=1)


SAMPLERS = ("ddpm", "ddim")


def warm_start_sample(
    denoise_fn: DenoiseFn | StagedDenoiser,
    schedule: DiffusionSchedule,
    key: jax.Array,
    *,
    previous_plan: jax.Array,
    shift: int | jax.Array,
    start_step: int,
    cond: jax.Array | None = None,
    inpaint: Inpaint | None = None,
    guidance_weight: float | jax.Array = 1.0,
    use_guidance: bool = False,
    temperature: float | jax.Array = 1.0,
    clip_denoised: bool = True,
    predict_epsilon: bool = True,
    sampler: str = "ddpm",
    num_sample_steps: int | None = None,
    eta: float | jax.Array = 0.0,
) -> jax.Array:
    """Diffuser-style warm start from a previous plan -> x0: [B, H, C].

    previous_plan: [B, H, C] is shifted left by `shift` (static or traced), re-noised with
    q_sample to level start_step - 1 (its noise scaled by temperature, like a full sampler's
    initial noise), inpainted, then denoised from that level down to 0: start_step DDPM steps
    (levels start_step-1..0), or for sampler="ddim" num_sample_steps (default start_step) evenly
    spaced DDIM levels of 0..start_step-1. start_step (static) lies in [1, K]; with start_step = K
    this is the full sampler, up to the sqrt(abar_{K-1}) trace of the old plan.
    """
    _check_x(previous_plan, "previous_plan")
    if sampler not in SAMPLERS:
        raise ValueError(f"sampler must be one of {SAMPLERS}, got {sampler!r}")
    num_levels = schedule.num_steps
    if not isinstance(start_step, (int, np.integer)) or not 1 <= start_step <= num_levels:
        raise ValueError(f"start_step must be a static int in [1, {num_levels}], got {start_step}")
    shape = previous_plan.shape
    g = _make_guide(shape, cond, inpaint, guidance_weight, use_guidance, temperature,
                    clip_denoised, predict_epsilon)
    init_key, loop_key = jax.random.split(key)
    noise = jax.random.normal(init_key, shape, jnp.float32)
    noise = noise * _scale(g.temperature, noise, "temperature")
    plan = shift_plan(previous_plan.astype(jnp.float32), shift)
    k_start = jnp.full((shape[0],), start_step - 1, dtype=jnp.int32)
    x = apply_inpaint(q_sample(schedule, plan, k_start, noise), g.inpaint)
    if sampler == "ddpm":
        levels = np.arange(start_step - 1, -1, -1, dtype=np.int32)
        return _ddpm_loop(denoise_fn, schedule, x, levels, loop_key, g)
    steps = start_step if num_sample_steps is None else num_sample_steps
    return _ddim_from(denoise_fn, schedule, x, ddim_levels(start_step, steps), loop_key, g, eta)


# --------------------------------------------------------------------------------------------
# Value guidance (Diffuser)
# --------------------------------------------------------------------------------------------

ValueFn = Callable[[jax.Array, jax.Array], jax.Array]


def value_guided_ddpm_sample(
    denoise_fn: DenoiseFn | StagedDenoiser,
    schedule: DiffusionSchedule,
    key: jax.Array,
    *,
    shape: tuple[int, int, int],
    value_fn: ValueFn,
    guide_scale: float | jax.Array,
    num_guide_steps: int = 2,
    stop_grad_below: int = 0,
    scale_grad_by_variance: bool = True,
    cond: jax.Array | None = None,
    inpaint: Inpaint | None = None,
    temperature: float | jax.Array = 1.0,
    clip_denoised: bool = True,
    predict_epsilon: bool = True,
) -> tuple[jax.Array, jax.Array]:
    """Ancestral DDPM sampling steered up the gradient of a value function (Janner et al. 2022)
    -> (x0: [B, H, C], value_fn(x0, 0): [B]).

    value_fn(x: [B, H, C], k: [B] int32) -> [B] estimates the return of the clean trajectory
    behind the noisy x at level k. Before each denoising step at level k, `num_guide_steps`
    (static) times: x <- inpaint(x + guide_scale * s_k * grad_x sum(value_fn(x, k))), with
    s_k = the posterior variance at k when scale_grad_by_variance (static), else 1, and no move
    at levels k < stop_grad_below (static). guide_scale (traced, scalar or [B]) = 0 gives
    exactly `ddpm_sample` with the same key. No classifier-free guidance here.
    """
    if not isinstance(num_guide_steps, (int, np.integer)) or num_guide_steps < 0:
        raise ValueError(f"num_guide_steps must be a static int >= 0, got {num_guide_steps}")
    g = _make_guide(shape, cond, inpaint, 1.0, False, temperature, clip_denoised,
                    predict_epsilon)
    init_key, loop_key = jax.random.split(key)
    x = jax.random.normal(init_key, tuple(shape), jnp.float32)
    x = apply_inpaint(x * _scale(g.temperature, x, "temperature"), g.inpaint)
    levels = np.arange(schedule.num_steps - 1, -1, -1, dtype=np.int32)
    guided = _bind_denoiser(denoise_fn, g, x.shape[0], levels)
    batch = x.shape[0]
    value_grad = jax.grad(lambda x, k_vec: jnp.sum(value_fn(x, k_vec)))

    def step(x, k):
        k_vec = jnp.full((batch,), k, dtype=jnp.int32)
        factor = 1.0
        if scale_grad_by_variance:
            factor = jnp.exp(schedule.posterior_log_variance_clipped[k])
        factor = jnp.where(k < stop_grad_below, 0.0, factor)
        for _ in range(int(num_guide_steps)):
            move = _scale(guide_scale, x, "guide_scale") * factor * value_grad(x, k_vec)
            x = apply_inpaint(x + move, g.inpaint)
        return _ddpm_step(guided, schedule, x, k, loop_key, g), None

    x, _ = jax.lax.scan(step, x, jnp.asarray(levels))
    return x, value_fn(x, jnp.zeros((batch,), jnp.int32))
