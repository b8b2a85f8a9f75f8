"""dstacks_jax: Decision Stacks in pure functional JAX/Flax."""

__version__ = "0.1.0"
