"""Temporal U-Net: the 1-D convolutional noise-prediction network of the diffusion models.

Layout follows the Decision Stacks / Decision Diffuser release settings (REFERENCE.md, "The authors'
release"), with one deliberate change: every resolution level keeps its skip connection (the release
drops the full-resolution one), so this is a textbook U-Net.

Resolution bookkeeping for len(dim_mults) = n levels and horizon H:
  down level i (i = 0..n-1): 2 residual blocks at H / 2**i, skip saved, then a stride-2 conv (not at i = n-1)
  mid: 2 residual blocks at H / 2**(n-1)
  up level i (i = n-1..0): concat skip i, 2 residual blocks, then a stride-2 transposed conv (not at i = 0)
The up blocks at level i > 0 output the channels of level i - 1, so the transposed conv hands level
i - 1 a tensor whose width matches that level's skip (the same channel flow as the release).
"""

import math
from typing import Any

import jax
import jax.numpy as jnp
import flax.linen as nn

from dstacks_jax.nets.conv import CONV_IMPLS, MatmulConvTranspose, matmul_conv_general_dilated
from dstacks_jax.nets.embeddings import mish, sinusoidal_embedding


def conv1d(features: int, kernel_size: int, impl: str, dtype: Any, **kwargs) -> nn.Conv:
    """nn.Conv over [B, H, C]; impl "matmul" computes it as one GEMM (nets/conv.py says why)."""
    if impl not in CONV_IMPLS:
        raise ValueError(f"conv_impl: expected one of {CONV_IMPLS}, got {impl!r}")
    custom = matmul_conv_general_dilated if impl == "matmul" else None
    return nn.Conv(features, (kernel_size,), dtype=dtype, param_dtype=jnp.float32,
                   conv_general_dilated=custom, **kwargs)


class ConvBlock(nn.Module):
    """Conv1d('SAME') -> GroupNorm -> Mish. GroupNorm and Mish run in float32 for bf16 stability.

    x: [B, H, C_in] -> [B, H, features] in `dtype`.
    """

    features: int
    kernel_size: int = 5
    num_groups: int = 8
    dtype: Any = jnp.float32
    conv_impl: str = "xla"

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        h = conv1d(self.features, self.kernel_size, self.conv_impl, self.dtype,
                   padding="SAME", name="Conv_0")(x)
        h = nn.GroupNorm(num_groups=self.num_groups, dtype=jnp.float32,
                         param_dtype=jnp.float32)(h.astype(jnp.float32))
        return mish(h).astype(self.dtype)


class ResidualBlock(nn.Module):
    """Two ConvBlocks with the step embedding (Mish -> Dense) added after the first; 1x1 conv shortcut
    when the channel count changes.

    x: [B, H, C_in], emb: [B, E] -> [B, H, features].
    """

    features: int
    kernel_size: int = 5
    num_groups: int = 8
    dtype: Any = jnp.float32
    conv_impl: str = "xla"

    @nn.compact
    def __call__(self, x: jax.Array, emb: jax.Array) -> jax.Array:
        block = lambda: ConvBlock(self.features, self.kernel_size, self.num_groups, self.dtype,
                                  self.conv_impl)
        h = block()(x)
        e = nn.Dense(self.features, dtype=self.dtype, param_dtype=jnp.float32)(mish(emb))
        h = block()(h + e[:, None, :])
        if x.shape[-1] != self.features:
            x = conv1d(self.features, 1, self.conv_impl, self.dtype, name="Conv_0")(x)
        return h + x


class TemporalUnet(nn.Module):
    """1-D U-Net over a trajectory window, predicting (e.g.) diffusion noise.

    out_dim: output channels (usually the transition dim).
    dim: base channels; level i has dim * dim_mults[i] channels.
    cond_dim: size of the condition vector (e.g. 1 for a scaled return); 0 = unconditional model.
    dtype: compute dtype of convs and dense layers; parameters, GroupNorm and the output are float32.
    conv_impl: "xla" (lax convolutions: cuDNN / Eigen) or "matmul" (im2col GEMMs, nets/conv.py);
        same parameters, same function up to float rounding.
    """

    out_dim: int
    dim: int = 128
    dim_mults: tuple[int, ...] = (1, 4, 8)
    kernel_size: int = 5
    cond_dim: int = 0
    num_groups: int = 8
    dtype: Any = jnp.float32
    conv_impl: str = "xla"

    def _check_config(self) -> None:
        if len(self.dim_mults) == 0:
            raise ValueError("TemporalUnet: dim_mults must be non-empty, got ()")
        for m in self.dim_mults:
            channels = self.dim * m
            if channels <= 0 or channels % self.num_groups != 0:
                raise ValueError(
                    f"TemporalUnet: every level's channels (dim * dim_mults[i]) must be a positive "
                    f"multiple of num_groups={self.num_groups}; got dim={self.dim}, "
                    f"dim_mults={self.dim_mults}")
        if self.cond_dim < 0:
            raise ValueError(f"TemporalUnet: cond_dim must be >= 0, got {self.cond_dim}")

    def _check_inputs(self, x, t, cond, use_cond) -> None:
        if x.ndim != 3:
            raise ValueError(f"TemporalUnet: x must have shape [B, H, C_in], got shape {x.shape}")
        batch, horizon = x.shape[0], x.shape[1]
        divisor = 2 ** (len(self.dim_mults) - 1)
        if horizon % divisor != 0:
            raise ValueError(
                f"TemporalUnet: horizon H={horizon} must be divisible by 2**(len(dim_mults)-1)="
                f"{divisor} (dim_mults={self.dim_mults}) so the output length equals H")
        if t.shape != (batch,):
            raise ValueError(f"TemporalUnet: t must have shape [B]=({batch},), got shape {t.shape}")
        if self.cond_dim == 0:
            if cond is not None or use_cond is not None:
                raise ValueError("TemporalUnet: cond/use_cond given but cond_dim=0 (unconditional model)")
            return
        if cond is None:
            raise ValueError(
                f"TemporalUnet: cond of shape [B, {self.cond_dim}] is required when cond_dim="
                f"{self.cond_dim}; pass use_cond=False entries for the null condition")
        if cond.shape != (batch, self.cond_dim):
            raise ValueError(
                f"TemporalUnet: cond must have shape [B, cond_dim]=({batch}, {self.cond_dim}), "
                f"got shape {cond.shape}")
        if use_cond is not None and use_cond.shape != (batch,):
            raise ValueError(
                f"TemporalUnet: use_cond must have shape [B]=({batch},), got shape {use_cond.shape}")

    def _embedding(self, t, cond, use_cond) -> jax.Array:
        """Step (+ condition) embedding fed to every residual block: [B, dim] or [B, 2 * dim]."""
        dense = lambda n, name: nn.Dense(n, dtype=self.dtype, param_dtype=jnp.float32, name=name)
        temb = sinusoidal_embedding(t, self.dim).astype(self.dtype)
        temb = dense(self.dim, "time_dense_1")(mish(dense(4 * self.dim, "time_dense_0")(temb)))
        if self.cond_dim == 0:
            return temb
        c = mish(dense(self.dim, "cond_dense_0")(cond.astype(self.dtype)))
        c = dense(self.dim, "cond_dense_2")(mish(dense(4 * self.dim, "cond_dense_1")(c)))
        if use_cond is not None:
            # A False entry is the null condition: a zero embedding (classifier-free guidance).
            c = c * use_cond.astype(c.dtype)[:, None]
        return jnp.concatenate([temb, c], axis=-1)

    def _upsample(self, features: int, name: str) -> nn.Module:
        if self.conv_impl == "matmul":
            return MatmulConvTranspose(features, dtype=self.dtype, name=name)
        return nn.ConvTranspose(features, (4,), strides=(2,), padding=((2, 2),), dtype=self.dtype,
                                param_dtype=jnp.float32, name=name)

    @nn.compact
    def __call__(self, x: jax.Array, t: jax.Array, cond: jax.Array | None = None,
                 use_cond: jax.Array | None = None) -> jax.Array:
        """x: [B, H, C_in], t: [B] step, cond: [B, cond_dim] | None, use_cond: [B] bool | None
        (None = all True) -> [B, H, out_dim] float32."""
        self._check_config()
        t = jnp.asarray(t)
        cond = None if cond is None else jnp.asarray(cond)
        use_cond = None if use_cond is None else jnp.asarray(use_cond)
        self._check_inputs(x, t, cond, use_cond)
        emb = self._embedding(t, cond, use_cond)
        res = lambda n, name: ResidualBlock(n, self.kernel_size, self.num_groups, self.dtype,
                                            self.conv_impl, name=name)
        channels = [self.dim * m for m in self.dim_mults]
        n = len(channels)

        h = x.astype(self.dtype)
        skips = []
        for i, ch in enumerate(channels):
            h = res(ch, f"down_{i}_res_0")(h, emb)
            h = res(ch, f"down_{i}_res_1")(h, emb)
            skips.append(h)
            if i < n - 1:
                h = conv1d(ch, 3, self.conv_impl, self.dtype, strides=(2,), padding=((1, 1),),
                           name=f"down_{i}_downsample")(h)

        h = res(channels[-1], "mid_res_0")(h, emb)
        h = res(channels[-1], "mid_res_1")(h, emb)

        for i in reversed(range(n)):
            out_ch = channels[max(i - 1, 0)]
            h = jnp.concatenate([h, skips.pop()], axis=-1)
            h = res(out_ch, f"up_{i}_res_0")(h, emb)
            h = res(out_ch, f"up_{i}_res_1")(h, emb)
            if i > 0:
                # Padding k - 1 - p = 2 per side is PyTorch's ConvTranspose1d(k=4, s=2, p=1): length 2L.
                h = self._upsample(out_ch, f"up_{i}_upsample")(h)

        h = ConvBlock(self.dim, self.kernel_size, self.num_groups, self.dtype, self.conv_impl,
                      name="final_block")(h)
        final_conv = nn.Conv(self.out_dim, (1,), dtype=jnp.float32, param_dtype=jnp.float32,
                             name="final_conv")
        return final_conv(h.astype(jnp.float32))


def count_params(params) -> int:
    """Total number of scalar parameters in a param tree; works on abstract trees from jax.eval_shape."""
    return int(sum(math.prod(p.shape) for p in jax.tree_util.tree_leaves(params)))


def unet_param_count(params) -> int:
    """Parameter count of a TemporalUnet param tree (same as count_params)."""
    return count_params(params)
