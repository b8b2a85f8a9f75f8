"""Training over several devices (simulated CPU devices in a subprocess) equals one device."""

import textwrap

import pytest

from dstacks_jax.testing import run_python_script

SCRIPT = textwrap.dedent("""
    import os
    os.environ["XLA_FLAGS"] = ("--xla_force_host_platform_device_count=4 "
                               "--xla_backend_optimization_level=0")
    import jax, jax.numpy as jnp, numpy as np
    from dstacks_jax.stack import DecisionStack
    from dstacks_jax.testing import tiny_dataset, tiny_stack_config, tiny_train_config
    from dstacks_jax.train import (data_mesh, init_train_state, make_module_parallel_step,
                                   make_train_step)
    assert jax.device_count() == 4, jax.devices()
    cfg = tiny_stack_config("diffusion", "transformer", "mlp")
    dataset = tiny_dataset(cfg)
    stack = DecisionStack(cfg, dataset.normalizers)
    train_cfg = tiny_train_config(batch_size=8, adam_eps=1e-3)
    key = jax.random.PRNGKey(0)
    copy = lambda s: jax.tree_util.tree_map(jnp.copy, s)

    def run(step, state, data, n=2):
        for _ in range(n):
            state, _ = step(state, data)
        return jax.device_get(state)

    base = init_train_state(stack, train_cfg, key)
    one = run(make_train_step(stack, train_cfg), copy(base), dataset)
    sharded = run(make_train_step(stack, train_cfg, data_mesh()), copy(base), dataset)
    place, module_step = make_module_parallel_step(stack, train_cfg)
    placed, datasets = place(copy(base), dataset)
    devices = {r: next(iter(jax.tree_util.tree_leaves(m)[0].devices()))
               for r, m in placed.modules.items()}
    assert len(set(devices.values())) == 3, devices
    spread = run(module_step, placed, datasets)
    for name, other in (("data-parallel", sharded), ("module-parallel", spread)):
        for a, b in zip(jax.tree_util.tree_leaves(one), jax.tree_util.tree_leaves(other),
                        strict=True):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-6, err_msg=name)
    print("MULTIDEVICE OK")
""")


@pytest.mark.slow
def test_data_and_module_parallel_training_equal_one_device():
    run_python_script(SCRIPT, "MULTIDEVICE OK")
