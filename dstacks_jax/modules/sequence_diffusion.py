"""A conditional diffusion model over a [L, C] sequence with some entries fixed (inpainted).

All three diffusion modules are this model with different channels and different fixed entries:
observations (history / goal fixed), [o, r] (observations fixed), [o, r, a] (o, r fixed).
The sequence is zero-padded to the U-Net's length multiple; padded entries are fixed and carry no
loss, so any horizon works (Maze2D's 180 and 300, context windows of 71 steps).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from dstacks_jax.configs import ModuleConfig
from dstacks_jax.generative import diffusion as gd
from dstacks_jax.generative.schedules import make_schedule
from dstacks_jax.modules.base import dtype_from_name, pad_length
from dstacks_jax.nets import TemporalUnet, step_tables
from dstacks_jax.nets.conv import resolve_conv_impl


class SequenceDiffusion(NamedTuple):
    init: callable
    loss: callable
    sample: callable


def make_sequence_diffusion(cfg: ModuleConfig, channels: int, length: int,
                            goal_dim: int) -> SequenceDiffusion:
    """Builds init / loss / sample for a diffusion model over [B, length, channels]."""
    dcfg = cfg.diffusion
    dtype = dtype_from_name(cfg.compute_dtype)
    net = TemporalUnet(out_dim=channels, dim=cfg.unet.dim, dim_mults=tuple(cfg.unet.dim_mults),
                       kernel_size=cfg.unet.kernel_size, cond_dim=goal_dim,
                       conv_impl=resolve_conv_impl(cfg.unet.conv_impl, dtype=dtype), dtype=dtype)
    padded = pad_length(length, 2 ** (len(cfg.unet.dim_mults) - 1))
    schedule = make_schedule(dcfg.schedule, dcfg.num_steps)

    def pad(x: jax.Array, value) -> jax.Array:
        widths = [(0, 0), (0, padded - length)] + [(0, 0)] * (x.ndim - 2)
        return jnp.pad(x, widths, constant_values=value)

    def denoiser(params):
        def denoise_fn(x, k, cond, use_cond):
            return net.apply(params, x, k, cond, use_cond).astype(x.dtype)
        return denoise_fn

    def staged_denoiser(params) -> gd.StagedDenoiser:
        """The sampling denoiser: level and condition embeddings tabulated once per plan."""
        prepare = lambda num_levels, cond, use_cond: step_tables(net, params, num_levels, cond,
                                                                  use_cond)
        apply = lambda x, k, tables: net.apply(params, x, k, tables=tables).astype(x.dtype)
        return gd.StagedDenoiser(prepare=prepare, apply=apply)

    def init(key: jax.Array):
        x = jnp.zeros((1, padded, channels), jnp.float32)
        return net.init(key, x, jnp.zeros((1,), jnp.int32), jnp.zeros((1, goal_dim), jnp.float32),
                        jnp.ones((1,), bool))

    def loss(params, x0, goal, fixed, weights, key):
        """x0, fixed, weights: [B, length, channels]; goal: [B, goal_dim]."""
        x0 = pad(x0, 0.0)
        inpaint = gd.Inpaint(mask=pad(fixed, True), values=x0)
        return gd.diffusion_loss(denoiser(params), schedule, x0, goal, key, inpaint=inpaint,
                                 loss_weights=pad(weights, 0.0), cond_dropout=dcfg.cond_dropout,
                                 predict_epsilon=dcfg.predict_epsilon)

    def sample(params, values, fixed, goal, key, previous=None, shift=None,
               guidance_weight=None, temperature=None):
        """Draws [B, length, channels]; entries where `fixed` equal `values` exactly.

        guidance_weight, temperature: scalars (traced or not) or [B]; None takes the config's
        value. Passing them as jit arguments sweeps them without recompiling.
        """
        values = pad(values, 0.0)
        inpaint = gd.Inpaint(mask=pad(fixed, True), values=values)
        if guidance_weight is None:
            guidance_weight = dcfg.guidance_weight
        if temperature is None:
            temperature = dcfg.temperature
        common = dict(cond=goal, inpaint=inpaint, guidance_weight=guidance_weight,
                      use_guidance=dcfg.use_guidance, temperature=temperature,
                      clip_denoised=dcfg.clip_denoised, predict_epsilon=dcfg.predict_epsilon)
        denoise_fn = staged_denoiser(params) if dcfg.step_tables else denoiser(params)
        if previous is not None and dcfg.warm_start_steps > 0:
            x = gd.warm_start_sample(denoise_fn, schedule, key, previous_plan=pad(previous, 0.0),
                                     shift=shift, start_step=dcfg.warm_start_steps,
                                     sampler=dcfg.sampler, **common)
        elif dcfg.sampler == "ddim":
            x = gd.ddim_sample(denoise_fn, schedule, key, shape=values.shape,
                               num_sample_steps=dcfg.ddim_steps, **common)
        else:
            x = gd.ddpm_sample(denoise_fn, schedule, key, shape=values.shape, **common)
        return x[:, :length]

    return SequenceDiffusion(init=init, loss=loss, sample=sample)
