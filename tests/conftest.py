"""Test-wide settings: strict numerics, and fast XLA compilation on the CPU.

Most test time is XLA compiling small programs, not running them; optimisation level 0 halves
compile time on the CPU. It must be set before JAX creates its backend.
"""

import os

os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") +
                           " --xla_backend_optimization_level=0").strip()

import jax  # noqa: E402
import pytest  # noqa: E402

# Silent rank broadcasting is a bug in this code base.
jax.config.update("jax_numpy_rank_promotion", "raise")


@pytest.fixture
def key():
    return jax.random.PRNGKey(0)
