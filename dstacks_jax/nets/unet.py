"""Temporal U-Net: the 1-D convolutional noise-prediction network of the diffusion models.

Layout follows the Decision Stacks / Decision Diffuser release settings (docs/hyperparameters.md), with
one deliberate change: every resolution level keeps its skip connection (the release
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
import flax.struct

from dstacks_jax.nets.conv import CONV_IMPLS, GEMM_CONVS, Conv1d, MatmulConvTranspose
from dstacks_jax.nets.embeddings import mish, sinusoidal_embedding
from dstacks_jax.nets.group_norm import GroupNorm


def conv1d(features: int, kernel_size: int, impl: str, dtype: Any, **kwargs) -> Conv1d:
    """flax nn.Conv over [B, H, C] (nets/conv.py: Conv1d); impl "matmul" / "shift" computes it as
    GEMMs (nets/conv.py says why)."""
    if impl not in CONV_IMPLS:
        raise ValueError(f"conv_impl: expected one of {CONV_IMPLS}, got {impl!r}")
    conv = GEMM_CONVS.get(impl, jax.lax.conv_general_dilated)
    return Conv1d(features, kernel_size, dtype=dtype, param_dtype=jnp.float32,
                  conv_general_dilated=conv, **kwargs)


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
        h = GroupNorm(num_groups=self.num_groups, dtype=jnp.float32,
                      param_dtype=jnp.float32)(h.astype(jnp.float32))
        return mish(h).astype(self.dtype)


class ResidualBlock(nn.Module):
    """Two ConvBlocks with the block's step-embedding projection added after the first; 1x1 conv
    shortcut when the channel count changes.

    x: [B, H, C_in], projection: [B, features] -> [B, H, features].
    """

    features: int
    kernel_size: int = 5
    num_groups: int = 8
    dtype: Any = jnp.float32
    conv_impl: str = "xla"

    @nn.compact
    def __call__(self, x: jax.Array, projection: jax.Array) -> jax.Array:
        block = lambda: ConvBlock(self.features, self.kernel_size, self.num_groups, self.dtype,
                                  self.conv_impl)
        h = block()(x)
        h = block()(h + projection.astype(h.dtype)[:, None, :])
        if x.shape[-1] != self.features:
            x = conv1d(self.features, 1, self.conv_impl, self.dtype, name="Conv_0")(x)
        return h + x


class StepTables(flax.struct.PyTreeNode):
    """Every residual block's step-embedding projection, Dense(mish(concat[time, cond])), in two
    parts that add up to it: the level part (bias included) and the condition part.

    time: {block name: [N, F]}, row n for level n (on the direct path: example n's whole
        projection).
    cond: {block name: [B, F]}, or None for an unconditional model (and on the direct path).
    """

    time: dict[str, jax.Array]
    cond: dict[str, jax.Array] | None


class BlockProjection(nn.Module):
    """One block's Dense(E -> features) on mish(concat[time, cond]), whole or split into its two
    parts: mish(concat[a, c]) @ W = mish(a) @ W[:len(a)] + mish(c) @ W[len(a):]. Same parameters
    as one nn.Dense (kernel [E, features], bias).

    time_act: [N, Dt], cond_act: [B, Dc] | None (already through mish). split: ([N, F] bias
    included, [B, F] | None); not split (N = B, rows aligned): (the whole projection [B, F], None).
    """

    features: int
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, time_act: jax.Array, cond_act: jax.Array | None, split: bool = True):
        width = time_act.shape[-1] + (0 if cond_act is None else cond_act.shape[-1])
        kernel = self.param("kernel", nn.initializers.lecun_normal(), (width, self.features),
                            jnp.float32).astype(self.dtype)
        bias = self.param("bias", nn.initializers.zeros_init(), (self.features,),
                          jnp.float32).astype(self.dtype)
        if cond_act is None or not split:
            # One GEMM over the concatenation (the per-step path: training, untabulated sampling).
            act = time_act if cond_act is None else jnp.concatenate([time_act, cond_act], -1)
            return act.astype(self.dtype) @ kernel + bias[None, :], None
        at = time_act.shape[-1]
        time = time_act.astype(self.dtype) @ kernel[:at] + bias[None, :]
        return time, cond_act.astype(self.dtype) @ kernel[at:]


class StepEmbedding(nn.Module):
    """Level and condition embeddings of the U-Net and every residual block's projection of them.

    blocks: ((block name, features), ...). cond_dim = 0: unconditional.
    t: [N] levels, cond: [B, cond_dim] | None, use_cond: [B] bool | None (None = all True)
    -> StepTables (time rows follow t, cond rows follow cond). split=False (N = B, one level per
    example): each block's whole projection in `time`, `cond` None.
    """

    dim: int
    cond_dim: int
    blocks: tuple[tuple[str, int], ...]
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, t: jax.Array, cond: jax.Array | None, use_cond: jax.Array | None,
                 split: bool = True):
        dense = lambda n, name: nn.Dense(n, dtype=self.dtype, param_dtype=jnp.float32, name=name)
        temb = sinusoidal_embedding(t, self.dim).astype(self.dtype)
        temb = dense(self.dim, "time_dense_1")(mish(dense(4 * self.dim, "time_dense_0")(temb)))
        cond_act = None
        if self.cond_dim > 0:
            c = mish(dense(self.dim, "cond_dense_0")(cond.astype(self.dtype)))
            c = dense(self.dim, "cond_dense_2")(mish(dense(4 * self.dim, "cond_dense_1")(c)))
            if use_cond is not None:
                # A False entry is the null condition: a zero embedding (classifier-free guidance).
                c = c * use_cond.astype(c.dtype)[:, None]
            cond_act = mish(c)
        time_act, time, conds = mish(temb), {}, {}
        for name, features in self.blocks:
            time[name], conds[name] = BlockProjection(features, self.dtype, name=name)(
                time_act, cond_act, split)
        return StepTables(time=time, cond=conds if self.cond_dim > 0 and split else None)


class TemporalUnet(nn.Module):
    """1-D U-Net over a trajectory window, predicting (e.g.) diffusion noise.

    out_dim: output channels (usually the transition dim).
    dim: base channels; level i has dim * dim_mults[i] channels.
    cond_dim: size of the condition vector (e.g. 1 for a scaled return); 0 = unconditional model.
    dtype: compute dtype of convs and dense layers; parameters, GroupNorm and the output are float32.
    conv_impl: "xla" (lax convolutions: cuDNN / Eigen), "matmul" (im2col GEMMs) or "shift" (one
        GEMM over all taps, then a shifted sum; nets/conv.py); same parameters, same function up
        to float rounding.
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

    def _check_x_t(self, x, t) -> None:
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

    def _check_inputs(self, x, t, cond, use_cond) -> None:
        self._check_x_t(x, t)
        batch = x.shape[0]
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

    def _check_tables(self, x, t, cond, use_cond, tables: StepTables) -> None:
        if cond is not None or use_cond is not None:
            raise ValueError("TemporalUnet: with tables, cond and use_cond must be None (the "
                             "tables already hold the condition)")
        self._check_x_t(x, t)
        if (tables.cond is None) != (self.cond_dim == 0):
            raise ValueError(f"TemporalUnet: tables of a {'un' if tables.cond is None else ''}"
                             f"conditional model given to one with cond_dim={self.cond_dim}")
        if tables.cond is not None:
            rows = next(iter(tables.cond.values())).shape[0]
            if rows != x.shape[0]:
                raise ValueError(f"TemporalUnet: tables hold a condition of batch {rows}, x has "
                                 f"batch {x.shape[0]}")

    def _channels(self) -> list[int]:
        return [self.dim * m for m in self.dim_mults]

    def _blocks(self) -> tuple[tuple[str, int], ...]:
        """(name, output channels) of every residual block, in __call__'s order."""
        channels, n = self._channels(), len(self.dim_mults)
        blocks = [(f"down_{i}_res_{j}", ch) for i, ch in enumerate(channels) for j in (0, 1)]
        blocks += [(f"mid_res_{j}", channels[-1]) for j in (0, 1)]
        blocks += [(f"up_{i}_res_{j}", channels[max(i - 1, 0)])
                   for i in reversed(range(n)) for j in (0, 1)]
        return tuple(blocks)

    @nn.nowrap
    def step_embedding(self, name: str | None = None) -> StepEmbedding:
        """The submodule holding the level / condition MLPs and the blocks' projections (a child
        when called inside __call__, a stand-alone module outside)."""
        return StepEmbedding(self.dim, self.cond_dim, self._blocks(), self.dtype, name=name)

    def _upsample(self, features: int, name: str) -> nn.Module:
        if self.conv_impl in GEMM_CONVS:
            return MatmulConvTranspose(features, dtype=self.dtype, name=name)
        return nn.ConvTranspose(features, (4,), strides=(2,), padding=((2, 2),), dtype=self.dtype,
                                param_dtype=jnp.float32, name=name)

    @nn.compact
    def __call__(self, x: jax.Array, t: jax.Array, cond: jax.Array | None = None,
                 use_cond: jax.Array | None = None, tables: StepTables | None = None) -> jax.Array:
        """x: [B, H, C_in], t: [B] step, cond: [B, cond_dim] | None, use_cond: [B] bool | None
        (None = all True) -> [B, H, out_dim] float32.

        tables: the output of `step_tables` (levels 0..N-1 and a condition of batch B), computed
        once for a whole sampling loop; then t indexes its rows and cond / use_cond stay None.
        """
        self._check_config()
        t = jnp.asarray(t)
        cond = None if cond is None else jnp.asarray(cond)
        use_cond = None if use_cond is None else jnp.asarray(use_cond)
        if tables is None:
            self._check_inputs(x, t, cond, use_cond)
            tables = self.step_embedding(name="step_embedding")(t, cond, use_cond, split=False)
            rows = None
        else:
            self._check_tables(x, t, cond, use_cond, tables)
            rows = t

        def res(h: jax.Array, features: int, name: str) -> jax.Array:
            block = ResidualBlock(features, self.kernel_size, self.num_groups, self.dtype,
                                  self.conv_impl, name=name)
            return block(h, _projection(tables, name, rows))

        channels = self._channels()
        n = len(channels)

        h = x.astype(self.dtype)
        skips = []
        for i, ch in enumerate(channels):
            h = res(h, ch, f"down_{i}_res_0")
            h = res(h, ch, f"down_{i}_res_1")
            skips.append(h)
            if i < n - 1:
                h = conv1d(ch, 3, self.conv_impl, self.dtype, strides=(2,), padding=((1, 1),),
                           name=f"down_{i}_downsample")(h)

        h = res(h, channels[-1], "mid_res_0")
        h = res(h, channels[-1], "mid_res_1")

        for i in reversed(range(n)):
            out_ch = channels[max(i - 1, 0)]
            h = jnp.concatenate([h, skips.pop()], axis=-1)
            h = res(h, out_ch, f"up_{i}_res_0")
            h = res(h, out_ch, f"up_{i}_res_1")
            if i > 0:
                # Padding k - 1 - p = 2 per side is PyTorch's ConvTranspose1d(k=4, s=2, p=1): length 2L.
                h = self._upsample(out_ch, f"up_{i}_upsample")(h)

        h = ConvBlock(self.dim, self.kernel_size, self.num_groups, self.dtype, self.conv_impl,
                      name="final_block")(h)
        final_conv = Conv1d(self.out_dim, 1, dtype=jnp.float32, param_dtype=jnp.float32,
                            name="final_conv")
        return final_conv(h.astype(jnp.float32))


def _projection(tables: StepTables, name: str, rows: jax.Array | None) -> jax.Array:
    """Block `name`'s projection for the batch: [B, F]. rows: [B] table rows (the examples' levels)
    or None when `time` already holds one row per example (the direct path)."""
    time = tables.time[name] if rows is None else jnp.take(tables.time[name], rows, axis=0)
    return time if tables.cond is None else time + tables.cond[name]


def step_tables(net: TemporalUnet, params, num_levels: int, cond: jax.Array | None = None,
                use_cond: jax.Array | None = None) -> StepTables:
    """Each block's projection of levels 0..num_levels-1 (time part) and of `cond` (condition
    part), for `net.apply(params, x, t, tables=...)` at any t < num_levels.

    A sampler calls this once, before its loop, so the level and condition MLPs and the blocks'
    projections (about 20 small GEMMs) leave every denoising step.
    cond: [B, cond_dim] | None, use_cond: [B] bool | None (None = all True).
    """
    if cond is not None:
        cond = jnp.asarray(cond)
        if net.cond_dim == 0 or cond.ndim != 2 or cond.shape[1] != net.cond_dim:
            raise ValueError(f"step_tables: cond must have shape [B, cond_dim={net.cond_dim}], "
                             f"got {cond.shape}")
    elif net.cond_dim > 0:
        raise ValueError(f"step_tables: cond of shape [B, {net.cond_dim}] is required "
                         f"(cond_dim={net.cond_dim})")
    levels = jnp.arange(num_levels, dtype=jnp.int32)
    variables = {"params": params["params"]["step_embedding"]}
    return net.step_embedding().apply(variables, levels, cond, use_cond)


def count_params(params) -> int:
    """Total number of scalar parameters in a param tree; works on abstract trees from jax.eval_shape."""
    return int(sum(math.prod(p.shape) for p in jax.tree_util.tree_leaves(params)))


def unet_param_count(params) -> int:
    """Parameter count of a TemporalUnet param tree (same as count_params)."""
    return count_params(params)
