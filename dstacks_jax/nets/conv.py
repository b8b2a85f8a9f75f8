"""1-D convolutions as matrix multiplies, a drop-in for the U-Net's convolutions.

`conv_impl` chooses how a convolution runs:

- "xla": `lax.conv_general_dilated` (cuDNN on GPU, Eigen on CPU);
- "matmul" (im2col): K shifted copies of the input side by side, then one GEMM
  ([B*L, K*C] x [K*C, F]);
- "shift": one GEMM of the unpadded input with all K taps' weights side by side
  ([B*L, C] x [C, K*F]), then a shifted sum of the K output slices. The input is never copied K
  times, so XLA can fuse the input's producer (GroupNorm, Mish, the step projection) into the GEMM
  and the shifted sum into the output's consumer. Strided convolutions stay im2col;
- "auto": on GPU "matmul" in float32 and "shift" with 16-bit compute, "xla" elsewhere.

Why: on GPU a convolution written as a GEMM runs on the tensor cores at the matmul rate, where
XLA's cuDNN convolutions at these small shapes were several times slower; on CPU the lax
convolution is the faster one. Measurements: docs/performance.md.

Parameters are those of `flax.linen.Conv` / `ConvTranspose` (same names, shapes, initialisers),
so checkpoints move between `conv_impl="xla"`, `"matmul"` and `"shift"` unchanged. Their
biases are added by nets/bias.py (a two-stage bias gradient).
"""

from __future__ import annotations

from typing import Any, Callable, Sequence

import jax
import jax.numpy as jnp
import flax.linen as nn

from dstacks_jax.nets.bias import add_bias

CONV_IMPLS = ("xla", "matmul", "shift")


def resolve_conv_impl(name: str, platform: str | None = None, dtype: Any = jnp.float32) -> str:
    """"auto" -> on GPU "shift" for a 16-bit compute `dtype` and "matmul" otherwise, "xla" on
    other platforms (module docstring); `platform` defaults to JAX's default backend ("cpu",
    "gpu", "tpu")."""
    if name == "auto":
        platform = jax.default_backend() if platform is None else platform
        if platform not in ("gpu", "cuda", "rocm"):
            return "xla"
        return "shift" if jnp.dtype(dtype).itemsize == 2 else "matmul"
    if name not in CONV_IMPLS:
        raise ValueError(f"conv_impl: expected 'auto' or one of {CONV_IMPLS}, got {name!r}")
    return name


def _explicit_padding(padding: Any, kernel_size: int, stride: int, length: int) -> tuple[int, int]:
    if isinstance(padding, str):
        if padding == "VALID":
            return 0, 0
        if padding == "SAME":
            out = -(-length // stride)
            total = max((out - 1) * stride + kernel_size - length, 0)
            return total // 2, total - total // 2
        raise ValueError(f"matmul conv: padding {padding!r} not supported (SAME, VALID, pairs)")
    (low, high), = padding
    return int(low), int(high)


def _check_1d(lhs, rhs, lhs_dilation, rhs_dilation, feature_group_count) -> None:
    if lhs.ndim != 3 or rhs.ndim != 3:
        raise ValueError(f"matmul conv is 1-D only: lhs {lhs.shape}, rhs {rhs.shape}")
    dilated = any(d != 1 for d in (lhs_dilation or ())) or any(d != 1 for d in (rhs_dilation or ()))
    if dilated or feature_group_count != 1:
        raise ValueError("matmul conv: dilation and feature groups are not supported")


def matmul_conv_general_dilated(lhs: jax.Array, rhs: jax.Array, window_strides: Sequence[int],
                                padding: Any, lhs_dilation=None, rhs_dilation=None,
                                dimension_numbers=None, feature_group_count: int = 1,
                                precision=None, preferred_element_type=None) -> jax.Array:
    """`lax.conv_general_dilated` for what flax's 1-D `nn.Conv` passes: lhs [B, L, C] (NWC),
    rhs [K, C, F] (WIO), no dilation, no feature groups -> [B, L_out, F]."""
    _check_1d(lhs, rhs, lhs_dilation, rhs_dilation, feature_group_count)
    (stride,) = window_strides
    kernel_size, channels, features = rhs.shape
    low, high = _explicit_padding(padding, kernel_size, stride, lhs.shape[1])
    padded = jnp.pad(lhs, ((0, 0), (low, high), (0, 0)))
    out_length = (padded.shape[1] - kernel_size) // stride + 1
    if kernel_size == 1 and stride == 1:
        patches = padded
    else:
        span = stride * (out_length - 1) + 1
        # [B, L_out, K * C]: tap k of output position i is padded[i * stride + k].
        patches = jnp.concatenate(
            [padded[:, k:k + span:stride] for k in range(kernel_size)], axis=-1)
    return jnp.dot(patches, rhs.reshape(kernel_size * channels, features), precision=precision,
                   preferred_element_type=preferred_element_type)


def shift_conv_general_dilated(lhs: jax.Array, rhs: jax.Array, window_strides: Sequence[int],
                               padding: Any, lhs_dilation=None, rhs_dilation=None,
                               dimension_numbers=None, feature_group_count: int = 1,
                               precision=None, preferred_element_type=None) -> jax.Array:
    """Same contract as matmul_conv_general_dilated. Stride 1: y = x @ [W_0 .. W_{K-1}]
    ([B, L, K, F]), zero-padded along L, then out[i] = sum_k y_pad[i + k, k] (module docstring);
    other strides fall back to im2col."""
    _check_1d(lhs, rhs, lhs_dilation, rhs_dilation, feature_group_count)
    (stride,) = window_strides
    kernel_size, channels, features = rhs.shape
    if stride != 1 or kernel_size == 1:
        return matmul_conv_general_dilated(lhs, rhs, window_strides, padding,
                                           precision=precision,
                                           preferred_element_type=preferred_element_type)
    batch, length, _ = lhs.shape
    low, high = _explicit_padding(padding, kernel_size, stride, length)
    taps = jnp.transpose(rhs, (1, 0, 2)).reshape(channels, kernel_size * features)
    y = jnp.dot(lhs, taps, precision=precision, preferred_element_type=preferred_element_type)
    y = jnp.pad(y.reshape(batch, length, kernel_size, features), ((0, 0), (low, high), (0, 0),
                                                                   (0, 0)))
    out_length = length + low + high - kernel_size + 1
    out = y[:, 0:out_length, 0]
    for k in range(1, kernel_size):
        out = out + y[:, k:k + out_length, k]
    return out


# The conv_impl names computed as GEMMs, each with its `conv_general_dilated` for nn.Conv (their
# transposed convolutions are MatmulConvTranspose).
GEMM_CONVS = {"matmul": matmul_conv_general_dilated, "shift": shift_conv_general_dilated}


class Conv1d(nn.Module):
    """Flax `nn.Conv(features, (kernel_size,), strides, padding)` over [B, L, C] with the bias
    added by nets/bias.py (its gradient sums over L first: the plain sum over B x L rows was one
    of the slow reductions of the train step), and `conv_general_dilated` one of this module's
    GEMM forms or lax's. Same parameters ("kernel" [K, C, F], LeCun normal; "bias" [F], zeros),
    the same PRNG streams, inputs and parameters cast to `dtype` as flax does."""

    features: int
    kernel_size: int
    strides: tuple[int] = (1,)
    padding: Any = "SAME"
    conv_general_dilated: Callable = jax.lax.conv_general_dilated
    dtype: Any = jnp.float32
    param_dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        """x: [B, L, C] -> [B, L_out, features]."""
        if x.ndim != 3:
            raise ValueError(f"Conv1d: expected [B, L, C], got shape {x.shape}")
        kernel = self.param("kernel", nn.initializers.lecun_normal(),
                            (self.kernel_size, x.shape[-1], self.features), self.param_dtype)
        bias = self.param("bias", nn.initializers.zeros_init(), (self.features,), self.param_dtype)
        x, kernel, bias = nn.dtypes.promote_dtype(x, kernel, bias, dtype=self.dtype)
        padding = self.padding if isinstance(self.padding, str) else [tuple(p) for p in self.padding]
        numbers = jax.lax.conv_dimension_numbers(x.shape, kernel.shape, ("NWC", "WIO", "NWC"))
        y = self.conv_general_dilated(x, kernel, tuple(self.strides), padding, lhs_dilation=(1,),
                                      rhs_dilation=(1,), dimension_numbers=numbers,
                                      feature_group_count=1)
        return add_bias(y, bias)


class MatmulConvTranspose(nn.Module):
    """Flax `nn.ConvTranspose(features, (4,), strides=(2,), padding=((2, 2),))` (length L -> 2L)
    as two GEMMs, one per output parity (polyphase), with the same parameters.

    For that configuration y[2i] = x[i-1] w[0] + x[i] w[2] and y[2i+1] = x[i] w[1] + x[i+1] w[3]
    (x out of range = 0): the zero-interleaved input of the textbook form is never built.
    """

    features: int
    dtype: Any = jnp.float32
    param_dtype: Any = jnp.float32
    kernel_init: Any = nn.initializers.lecun_normal()
    bias_init: Any = nn.initializers.zeros_init()

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        """x: [B, L, C] -> [B, 2L, features]."""
        batch, length, channels = x.shape
        kernel = self.param("kernel", self.kernel_init, (4, channels, self.features),
                            self.param_dtype)
        bias = self.param("bias", self.bias_init, (self.features,), self.param_dtype)
        x, kernel, bias = nn.dtypes.promote_dtype(x, kernel, bias, dtype=self.dtype)
        padded = jnp.pad(x, ((0, 0), (1, 1), (0, 0)))  # padded[j] = x[j - 1]
        even = jnp.concatenate([padded[:, :length], padded[:, 1:length + 1]], axis=-1)
        odd = jnp.concatenate([padded[:, 1:length + 1], padded[:, 2:]], axis=-1)
        even_w = jnp.concatenate([kernel[0], kernel[2]], axis=0)  # [2C, F]
        odd_w = jnp.concatenate([kernel[1], kernel[3]], axis=0)
        y = jnp.stack([even @ even_w, odd @ odd_w], axis=2)  # [B, L, 2, F]
        return add_bias(y.reshape(batch, 2 * length, self.features), bias)
