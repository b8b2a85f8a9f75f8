"""Pure Flax (linen) networks: temporal U-Net, transformers, MLP and shared embeddings."""

from dstacks_jax.nets.embeddings import mish, sinusoidal_embedding
from dstacks_jax.nets.mlp import ACTIVATIONS, MLP, get_activation
from dstacks_jax.nets.transformer import CausalTransformer, EncoderDecoderTransformer
from dstacks_jax.nets.unet import StepTables, TemporalUnet, count_params, step_tables, unet_param_count

__all__ = [
    "ACTIVATIONS",
    "CausalTransformer",
    "EncoderDecoderTransformer",
    "MLP",
    "StepTables",
    "TemporalUnet",
    "count_params",
    "get_activation",
    "mish",
    "sinusoidal_embedding",
    "step_tables",
    "unet_param_count",
]
