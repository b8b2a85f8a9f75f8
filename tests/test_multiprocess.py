"""Two processes of two CPU devices each (jax.distributed + gloo) train as one 4-device program,
with the same result as one device: the multi-host path of the data-parallel train step."""

import os
import socket
import subprocess
import sys
import textwrap

import numpy as np
import pytest

WORKER = textwrap.dedent("""
    import os, sys
    os.environ["XLA_FLAGS"] = ("--xla_force_host_platform_device_count=2 "
                               "--xla_backend_optimization_level=0")
    import jax, jax.numpy as jnp, numpy as np
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    port, process_id, out = sys.argv[1], int(sys.argv[2]), sys.argv[3]
    jax.distributed.initialize(f"localhost:{port}", num_processes=2, process_id=process_id)
    from dstacks_jax import distributed
    from dstacks_jax.stack import DecisionStack
    from dstacks_jax.testing import tiny_dataset, tiny_stack_config, tiny_train_config
    from dstacks_jax.train import data_mesh, init_train_state, make_train_step
    assert jax.device_count() == 4 and jax.local_device_count() == 2, jax.devices()
    cfg = tiny_stack_config("diffusion", "transformer", "mlp")
    dataset = tiny_dataset(cfg)                  # the same values in both processes (seeded)
    stack = DecisionStack(cfg, dataset.normalizers)
    train_cfg = tiny_train_config(batch_size=8, adam_eps=1e-3)
    base = jax.device_get(init_train_state(stack, train_cfg, jax.random.PRNGKey(0)))

    mesh = data_mesh()
    state, data = distributed.replicate((base, dataset), mesh)
    step = make_train_step(stack, train_cfg, mesh)
    for _ in range(2):
        state, metrics = step(state, data)
    spread = distributed.local_value(state)

    single_step = make_train_step(stack, train_cfg)   # this process's first device only
    single = jax.device_put(base, jax.local_devices()[0])
    local_data = jax.device_put(dataset, jax.local_devices()[0])
    for _ in range(2):
        single, _ = single_step(single, local_data)
    leaves = jax.tree_util.tree_leaves(spread)
    ref = jax.tree_util.tree_leaves(jax.device_get(single))
    np.savez(out, main=np.asarray(distributed.is_main_process()),
             **{f"spread_{i}": np.asarray(x) for i, x in enumerate(leaves)},
             **{f"single_{i}": np.asarray(x) for i, x in enumerate(ref)})
    print("WORKER OK", flush=True)
""")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_two_processes_train_like_one_device(tmp_path):
    script = tmp_path / "worker.py"
    script.write_text(WORKER)
    port = _free_port()
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    procs = [subprocess.Popen([sys.executable, str(script), str(port), str(i),
                               str(tmp_path / f"out{i}.npz")], env=env,
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
             for i in range(2)]
    outputs = []
    for proc in procs:
        try:
            outputs.append(proc.communicate(timeout=420)[0])
        except subprocess.TimeoutExpired:
            for p in procs:
                p.kill()
            pytest.fail("multi-process training timed out")
    for proc, text in zip(procs, outputs):
        assert proc.returncode == 0 and "WORKER OK" in text, text[-3000:]
    results = [np.load(tmp_path / f"out{i}.npz") for i in range(2)]
    assert [bool(r["main"]) for r in results] == [True, False]
    num_leaves = sum(name.startswith("spread_") for name in results[0].files)
    assert num_leaves > 0
    for i in range(num_leaves):
        for r in results:
            np.testing.assert_allclose(r[f"spread_{i}"], r[f"single_{i}"], atol=1e-6)
        # Both processes hold the same (replicated) trained parameters.
        np.testing.assert_array_equal(results[0][f"spread_{i}"], results[1][f"spread_{i}"])
