"""Pre-LayerNorm transformers: a causal GPT (observation model option) and an encoder-decoder
(reward / action models of Decision Stacks).

Conventions shared by both: learned positional embeddings, GELU feed-forward, dropout on the
embeddings, attention weights and residual branches, active only when deterministic=False (the
caller then passes rngs={'dropout': key} to apply). LayerNorms are nets/layer_norm.py's (flax's
parameters and function, a faster backward pass on GPU); attention is nets/attention.py's (flax's
parameters, q / k / v projected in one GEMM); dense layers are nets/bias.py's (flax's parameters,
bias gradients reduced over the sequence first). The residual stream is kept in float32; `dtype`
is the compute dtype of the dense and attention layers; the output head runs in float32.
"""

from typing import Any

import jax
import jax.numpy as jnp
import flax.linen as nn

from dstacks_jax.nets.attention import FusedMultiHeadAttention
from dstacks_jax.nets.bias import Dense
from dstacks_jax.nets.layer_norm import LayerNorm


def _check_heads(name: str, hidden: int, num_heads: int) -> None:
    if num_heads <= 0 or hidden % num_heads != 0:
        raise ValueError(f"{name}: hidden={hidden} must be divisible by num_heads={num_heads}")


def _check_tokens(name: str, arg: str, tokens: jax.Array, max_len: int) -> None:
    if tokens.ndim != 3:
        raise ValueError(f"{name}: {arg} must have shape [B, L, d], got shape {tokens.shape}")
    if tokens.shape[1] > max_len:
        raise ValueError(f"{name}: {arg} length L={tokens.shape[1]} exceeds max_len={max_len}")


class FeedForward(nn.Module):
    """Dense(ffn_dim) -> GELU -> Dropout -> Dense(hidden). x: [B, L, hidden] -> [B, L, hidden]."""

    hidden: int
    ffn_dim: int
    dropout: float = 0.0
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array, deterministic: bool) -> jax.Array:
        h = Dense(self.ffn_dim, dtype=self.dtype, param_dtype=jnp.float32)(x)
        h = nn.Dropout(self.dropout)(nn.gelu(h), deterministic=deterministic)
        return Dense(self.hidden, dtype=self.dtype, param_dtype=jnp.float32)(h)


class Attention(nn.Module):
    """Multi-head attention wrapper: q from x, k/v from `context` (x itself when None).

    x: [B, Lq, hidden], context: [B, Lk, hidden] | None, mask: [B, 1, Lq, Lk] bool | None
    -> [B, Lq, hidden].
    """

    hidden: int
    num_heads: int
    dropout: float = 0.0
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array, context: jax.Array | None, mask: jax.Array | None,
                 deterministic: bool) -> jax.Array:
        # Named as flax's attention was, so the parameter tree and PRNG streams are unchanged.
        return FusedMultiHeadAttention(
            num_heads=self.num_heads, qkv_features=self.hidden, out_features=self.hidden,
            dropout_rate=self.dropout, dtype=self.dtype, name="MultiHeadDotProductAttention_0",
        )(x, context, mask, deterministic)


class TransformerBlock(nn.Module):
    """Pre-LN block: self-attention (masked), optional cross-attention to `memory`, feed-forward.

    x: [B, L, hidden] float32 residual stream, self_mask: [B, 1, L, L] | None,
    memory: [B, L_mem, hidden] | None -> [B, L, hidden] float32.
    """

    hidden: int
    num_heads: int
    ffn_dim: int
    dropout: float = 0.0
    cross_attention: bool = False
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array, self_mask: jax.Array | None, memory: jax.Array | None,
                 deterministic: bool) -> jax.Array:
        drop = lambda h: nn.Dropout(self.dropout)(h, deterministic=deterministic).astype(jnp.float32)
        norm = lambda h: LayerNorm(dtype=self.dtype, param_dtype=jnp.float32)(h)
        attn = lambda: Attention(self.hidden, self.num_heads, self.dropout, self.dtype)

        h = norm(x)
        x = x + drop(attn()(h, None, self_mask, deterministic))
        if self.cross_attention:
            if memory is None:
                raise ValueError("TransformerBlock: cross_attention=True needs a memory input")
            x = x + drop(attn()(norm(x), memory.astype(self.dtype), None, deterministic))
        ff = FeedForward(self.hidden, self.ffn_dim, self.dropout, self.dtype)
        return x + drop(ff(norm(x), deterministic))


class _TokenEmbed(nn.Module):
    """Dense(d_in -> hidden) + learned positional embedding, then dropout.

    tokens: [B, L, d_in] -> [B, L, hidden] float32.
    """

    hidden: int
    max_len: int
    dropout: float = 0.0
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, tokens: jax.Array, deterministic: bool) -> jax.Array:
        h = Dense(self.hidden, dtype=self.dtype, param_dtype=jnp.float32)(tokens.astype(self.dtype))
        pos = self.param("pos_embedding", nn.initializers.normal(0.02), (self.max_len, self.hidden))
        h = h.astype(jnp.float32) + pos[None, : tokens.shape[1], :]
        return nn.Dropout(self.dropout)(h, deterministic=deterministic)


def _head(out_dim: int, x: jax.Array) -> jax.Array:
    """Final LayerNorm + Dense(out_dim), both float32 (call inside a compact method)."""
    x = LayerNorm(dtype=jnp.float32, param_dtype=jnp.float32)(x)
    return Dense(out_dim, dtype=jnp.float32, param_dtype=jnp.float32)(x)


class CausalTransformer(nn.Module):
    """GPT: output at position i depends only on tokens[:, :i+1] (and the condition, if any).

    When cond_dim > 0 the condition is embedded into one extra token prepended to the sequence; every
    position attends to it, and its own output is dropped.
    """

    out_dim: int
    hidden: int = 512
    num_layers: int = 4
    num_heads: int = 16
    ffn_dim: int = 2048
    max_len: int = 128
    dropout: float = 0.0
    cond_dim: int = 0
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, tokens: jax.Array, cond: jax.Array | None = None,
                 deterministic: bool = True) -> jax.Array:
        """tokens: [B, L, d_in], cond: [B, cond_dim] | None -> [B, L, out_dim] float32."""
        name = "CausalTransformer"
        _check_heads(name, self.hidden, self.num_heads)
        _check_tokens(name, "tokens", tokens, self.max_len)
        batch, length = tokens.shape[0], tokens.shape[1]
        h = _TokenEmbed(self.hidden, self.max_len, self.dropout, self.dtype)(tokens, deterministic)
        if self.cond_dim > 0:
            if cond is None or cond.shape != (batch, self.cond_dim):
                got = None if cond is None else cond.shape
                raise ValueError(f"{name}: cond must have shape [B, cond_dim]=({batch}, "
                                 f"{self.cond_dim}), got {got}")
            c = Dense(self.hidden, dtype=self.dtype, param_dtype=jnp.float32)(cond.astype(self.dtype))
            h = jnp.concatenate([c.astype(jnp.float32)[:, None, :], h], axis=1)
        elif cond is not None:
            raise ValueError(f"{name}: cond given but cond_dim=0")
        # Causal over [cond?, tokens]: the condition token sits at index 0, so it is visible to all.
        mask = nn.make_causal_mask(jnp.ones(h.shape[:2], dtype=jnp.int32))
        for _ in range(self.num_layers):
            h = TransformerBlock(self.hidden, self.num_heads, self.ffn_dim, self.dropout,
                                 cross_attention=False, dtype=self.dtype)(h, mask, None, deterministic)
        out = _head(self.out_dim, h)
        return out[:, out.shape[1] - length:, :]


class EncoderDecoderTransformer(nn.Module):
    """Encoder (bidirectional) + decoder (causal self-attention, cross-attention to all encoder
    outputs). Decoder output i depends only on decoder_tokens[:, :i+1] and every encoder token; the
    caller shifts the decoder input right ([start, y_0..y_{L-2}] to predict y_0..y_{L-1}).
    """

    out_dim: int
    hidden: int = 128
    num_heads: int = 4
    num_encoder_layers: int = 3
    num_decoder_layers: int = 3
    ffn_dim: int = 1024
    max_len: int = 128
    dropout: float = 0.1
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, encoder_tokens: jax.Array, decoder_tokens: jax.Array,
                 deterministic: bool = True) -> jax.Array:
        """encoder_tokens: [B, L_enc, d_enc], decoder_tokens: [B, L_dec, d_dec]
        -> [B, L_dec, out_dim] float32."""
        name = "EncoderDecoderTransformer"
        _check_heads(name, self.hidden, self.num_heads)
        _check_tokens(name, "encoder_tokens", encoder_tokens, self.max_len)
        _check_tokens(name, "decoder_tokens", decoder_tokens, self.max_len)
        if encoder_tokens.shape[0] != decoder_tokens.shape[0]:
            raise ValueError(f"{name}: batch sizes differ: encoder_tokens {encoder_tokens.shape[0]} "
                             f"vs decoder_tokens {decoder_tokens.shape[0]}")
        block = lambda cross: TransformerBlock(self.hidden, self.num_heads, self.ffn_dim,
                                               self.dropout, cross_attention=cross, dtype=self.dtype)

        memory = _TokenEmbed(self.hidden, self.max_len, self.dropout, self.dtype,
                             name="encoder_embed")(encoder_tokens, deterministic)
        for _ in range(self.num_encoder_layers):
            memory = block(False)(memory, None, None, deterministic)
        memory = LayerNorm(dtype=jnp.float32, param_dtype=jnp.float32, name="encoder_norm")(memory)

        h = _TokenEmbed(self.hidden, self.max_len, self.dropout, self.dtype,
                        name="decoder_embed")(decoder_tokens, deterministic)
        mask = nn.make_causal_mask(jnp.ones(decoder_tokens.shape[:2], dtype=jnp.int32))
        for _ in range(self.num_decoder_layers):
            h = block(True)(h, mask, memory, deterministic)
        return _head(self.out_dim, h)
