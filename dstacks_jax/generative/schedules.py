"""Diffusion noise schedules as data.

A schedule is defined once by its betas; every derived quantity a sampler or a loss needs is
precomputed here (in float64 NumPy, then stored as float32) and carried as a pytree, so no sampler
ever recomputes it. Index k runs 0..K-1, k = K-1 being the noisiest level:
    q(x_k | x_0) = N(sqrt(alphas_cumprod[k]) x_0, (1 - alphas_cumprod[k]) I).
"""

from __future__ import annotations

import math
from typing import Callable

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np


@flax.struct.dataclass
class DiffusionSchedule:
    """Precomputed DDPM quantities, each a float32 array of shape [K]."""

    betas: jax.Array
    alphas: jax.Array
    alphas_cumprod: jax.Array
    alphas_cumprod_prev: jax.Array
    sqrt_alphas_cumprod: jax.Array
    sqrt_one_minus_alphas_cumprod: jax.Array
    sqrt_recip_alphas_cumprod: jax.Array
    sqrt_recipm1_alphas_cumprod: jax.Array
    posterior_variance: jax.Array
    posterior_log_variance_clipped: jax.Array
    posterior_mean_coef1: jax.Array
    posterior_mean_coef2: jax.Array

    @property
    def num_steps(self) -> int:
        """K, the number of diffusion levels (static: read from the array shape)."""
        return self.betas.shape[-1]


def _check_num_steps(num_steps: int) -> None:
    if isinstance(num_steps, bool) or not isinstance(num_steps, (int, np.integer)):
        raise ValueError(f"num_steps must be a Python int, got {type(num_steps).__name__}")
    if num_steps < 1:
        raise ValueError(f"num_steps must be >= 1, got {num_steps}")


def schedule_from_betas(betas: np.ndarray) -> DiffusionSchedule:
    """Derives every schedule quantity from betas: [K] (values in (0, 1])."""
    betas = np.asarray(betas, dtype=np.float64)
    if betas.ndim != 1 or betas.shape[0] < 1:
        raise ValueError(f"betas must have shape [K] with K >= 1, got shape {betas.shape}")
    if not np.all((betas > 0.0) & (betas <= 1.0)):
        raise ValueError(f"betas must lie in (0, 1], got min {betas.min()} max {betas.max()}")
    alphas = 1.0 - betas
    alphas_cumprod = np.cumprod(alphas)
    alphas_cumprod_prev = np.concatenate([[1.0], alphas_cumprod[:-1]])
    # Posterior q(x_{k-1} | x_k, x_0); its variance is 0 at k = 0, so the log is clipped to the
    # k = 1 value there (the sampler adds no noise at k = 0 anyway).
    posterior_variance = betas * (1.0 - alphas_cumprod_prev) / (1.0 - alphas_cumprod)
    floor = posterior_variance[1] if betas.shape[0] > 1 else betas[0]
    log_var = np.log(np.concatenate([[floor], posterior_variance[1:]]))
    coef1 = betas * np.sqrt(alphas_cumprod_prev) / (1.0 - alphas_cumprod)
    coef2 = (1.0 - alphas_cumprod_prev) * np.sqrt(alphas) / (1.0 - alphas_cumprod)
    f32 = lambda a: jnp.asarray(a, dtype=jnp.float32)  # noqa: E731
    return DiffusionSchedule(
        betas=f32(betas),
        alphas=f32(alphas),
        alphas_cumprod=f32(alphas_cumprod),
        alphas_cumprod_prev=f32(alphas_cumprod_prev),
        sqrt_alphas_cumprod=f32(np.sqrt(alphas_cumprod)),
        sqrt_one_minus_alphas_cumprod=f32(np.sqrt(1.0 - alphas_cumprod)),
        sqrt_recip_alphas_cumprod=f32(np.sqrt(1.0 / alphas_cumprod)),
        sqrt_recipm1_alphas_cumprod=f32(np.sqrt(1.0 / alphas_cumprod - 1.0)),
        posterior_variance=f32(posterior_variance),
        posterior_log_variance_clipped=f32(log_var),
        posterior_mean_coef1=f32(coef1),
        posterior_mean_coef2=f32(coef2),
    )


def cosine_schedule(num_steps: int, s: float = 0.008, max_beta: float = 0.999) -> DiffusionSchedule:
    """Cosine schedule (Nichol & Dhariwal 2021): alpha_bar(t) = cos^2(((t/K + s) / (1 + s)) pi/2).

    betas_k = 1 - alpha_bar(k+1) / alpha_bar(k), clipped at max_beta. num_steps, s and max_beta
    are static (Python numbers).
    """
    _check_num_steps(num_steps)
    if not s > 0.0:
        raise ValueError(f"s must be > 0, got {s}")
    if not 0.0 < max_beta <= 1.0:
        raise ValueError(f"max_beta must lie in (0, 1], got {max_beta}")
    t = np.arange(num_steps + 1, dtype=np.float64) / num_steps
    alpha_bar = np.cos((t + s) / (1.0 + s) * math.pi / 2.0) ** 2
    betas = 1.0 - alpha_bar[1:] / alpha_bar[:-1]
    return schedule_from_betas(np.clip(betas, 1e-12, max_beta))


def linear_schedule(
    num_steps: int, beta_start: float = 1e-4, beta_end: float = 2e-2
) -> DiffusionSchedule:
    """Linear betas from beta_start to beta_end (Ho et al. 2020)."""
    _check_num_steps(num_steps)
    if not 0.0 < beta_start <= 1.0 or not 0.0 < beta_end <= 1.0:
        raise ValueError(
            f"beta_start and beta_end must lie in (0, 1], got {beta_start} and {beta_end}"
        )
    return schedule_from_betas(np.linspace(beta_start, beta_end, num_steps, dtype=np.float64))


SCHEDULES: dict[str, Callable[[int], DiffusionSchedule]] = {
    "cosine": cosine_schedule,
    "linear": linear_schedule,
}


def make_schedule(name: str, num_steps: int) -> DiffusionSchedule:
    """Builds a registered schedule by name with its default parameters."""
    if name not in SCHEDULES:
        raise ValueError(f"unknown schedule name {name!r}; known names: {sorted(SCHEDULES)}")
    return SCHEDULES[name](num_steps)
