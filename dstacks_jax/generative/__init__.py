"""Generative machinery independent of any network: diffusion (DDPM / DDIM / warm start,
inpainting, classifier-free guidance) and autoregressive sampling."""

from dstacks_jax.generative.autoregressive import autoregressive_sample, teacher_forcing_loss
from dstacks_jax.generative.diffusion import (
    SAMPLERS,
    Inpaint,
    apply_inpaint,
    ddim_levels,
    ddim_sample,
    ddpm_sample,
    diffusion_loss,
    inpaint_first,
    inpaint_none,
    inpaint_positions,
    merge_inpaints,
    q_sample,
    shift_plan,
    warm_start_sample,
)
from dstacks_jax.generative.schedules import (
    SCHEDULES,
    DiffusionSchedule,
    cosine_schedule,
    linear_schedule,
    make_schedule,
    schedule_from_betas,
)

__all__ = [
    "SAMPLERS",
    "SCHEDULES",
    "DiffusionSchedule",
    "Inpaint",
    "apply_inpaint",
    "autoregressive_sample",
    "cosine_schedule",
    "ddim_levels",
    "ddim_sample",
    "ddpm_sample",
    "diffusion_loss",
    "inpaint_first",
    "inpaint_none",
    "inpaint_positions",
    "linear_schedule",
    "make_schedule",
    "merge_inpaints",
    "q_sample",
    "schedule_from_betas",
    "shift_plan",
    "teacher_forcing_loss",
    "warm_start_sample",
]
