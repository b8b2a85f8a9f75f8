"""Evaluation sharded over several devices (simulated CPU devices in a subprocess) equals one
device; padding of a non-divisible episode count; argument errors."""

import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dstacks_jax.envs import Policy, make, make_evaluate
from dstacks_jax.envs.evaluate import padded_episodes, resolve_devices, sharded_backend
from dstacks_jax.testing import run_python_script

SCRIPT = textwrap.dedent("""
    import os
    os.environ["XLA_FLAGS"] = ("--xla_force_host_platform_device_count=4 "
                               "--xla_backend_optimization_level=0")
    import jax, jax.numpy as jnp, numpy as np
    jax.config.update("jax_numpy_rank_promotion", "raise")
    from dstacks_jax.envs import Policy, make, make_evaluate
    from dstacks_jax.envs.evaluate import rollout_program
    assert jax.device_count() == 4, jax.devices()

    def init(obs, goal, key):
        return jnp.zeros((), jnp.int32)

    def act(count, obs, goal, key, previous_reward):
        # PD towards the goal plus a key-dependent dither: per-episode, per-step keys matter.
        pd = 2.0 * (goal - obs[:2]) - 0.5 * obs[2:]
        dither = 0.05 * jax.random.uniform(key, (2,), minval=-1.0, maxval=1.0)
        return jnp.clip(pd + dither, -1.0, 1.0), count + 1

    policy = Policy(init, act)
    env = make("maze2d-umaze", multi_goal=True)
    key = jax.random.PRNGKey(3)
    kw = dict(max_steps=30, return_trajectories=True)

    def check_equal(one, many, n):
        assert many.backend == "mjx", many.backend  # "auto" with 4 devices picks mjx
        assert many.returns.shape == many.lengths.shape == (n,)
        np.testing.assert_allclose(many.returns, one.returns, atol=1e-5)
        np.testing.assert_array_equal(many.lengths, one.lengths)
        for a, b in zip(one.trajectories, many.trajectories, strict=True):
            assert a.shape == b.shape, (a.shape, b.shape)
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-5)
        assert many.score_mean == one.score_mean or np.isnan(one.score_mean)

    # 8 episodes on 4 devices == 8 episodes on one device.
    one = make_evaluate(policy, env, 8, backend="mjx", **kw)(key)
    many = make_evaluate(policy, env, 8, devices="all", **kw)(key)
    check_equal(one, many, 8)
    assert one.returns.max() > 0 and len(set(one.returns.tolist())) > 1  # non-trivial episodes
    obs = many.trajectories.observations
    assert len(obs.sharding.device_set) == 4, obs.sharding
    assert sorted(s.data.shape[0] for s in obs.addressable_shards) == [2, 2, 2, 2]
    # The jitted rollout's inputs (the episode keys) span the 4 devices, 2 episodes each.
    program = rollout_program(policy, env, 8, max_steps=30, devices="all")
    reset_keys, init_keys, step_keys = program.prepare(key)
    assert (program.padded, program.num_devices, program.backend) == (8, 4, "mjx")
    assert step_keys.shape[:2] == (8, 30)
    for k in (reset_keys, init_keys, step_keys):
        assert len(k.sharding.device_set) == 4
        assert {s.data.shape[0] for s in k.addressable_shards} == {2}

    # 6 episodes on 4 devices: padded to 8, the 2 extra dropped; equals 6 on one device, also
    # when compiled ahead of time.
    one6 = make_evaluate(policy, env, 6, backend="mjx", **kw)(key)
    sharded6 = make_evaluate(policy, env, 6, devices=jax.devices(), **kw)
    assert sharded6.precompile(key) > 0.0
    many6 = sharded6(key)
    check_equal(one6, many6, 6)

    # Host-callback physics is not sharded: a clear error.
    try:
        make_evaluate(policy, env, 8, devices="all", backend="cpu")
    except ValueError as err:
        assert "backend='cpu'" in str(err), err
    else:
        raise AssertionError("backend='cpu' with 4 devices did not raise")
    print("SHARDED EVAL OK")
""")


@pytest.mark.slow
def test_sharded_evaluation_equals_one_device():
    run_python_script(SCRIPT, "SHARDED EVAL OK")


def _push_right() -> Policy:
    return Policy(init=lambda o, g, k: jnp.zeros(()),
                  act=lambda s, o, g, k, r: (jnp.array([1.0, 0.0])
                                             + 0.1 * jax.random.normal(k, (2,)), s))


def test_one_explicit_device_is_the_single_device_path():
    env = make("maze2d-umaze", physics="cpu")
    key = jax.random.PRNGKey(0)
    kw = dict(max_steps=5, backend="cpu", return_trajectories=True)
    base = make_evaluate(_push_right(), env, 3, **kw)(key)
    device = jax.devices()[-1]
    for devices in ("all", [device]):
        fn = make_evaluate(_push_right(), env, 3, devices=devices, **kw)
        assert fn.precompile(key) > 0.0  # ahead of time on the chosen device, same results
        res = fn(key)
        assert res.backend == "cpu"  # one device: the cpu backend stays allowed
        np.testing.assert_array_equal(res.returns, base.returns)
        np.testing.assert_array_equal(np.asarray(res.trajectories.observations),
                                      np.asarray(base.trajectories.observations))
    assert res.trajectories.observations.devices() == {device}


def test_device_arguments_and_padding_rules():
    assert resolve_devices(None) is None
    assert resolve_devices("all") == jax.devices()
    with pytest.raises(ValueError, match="devices"):
        resolve_devices("gpus")
    with pytest.raises(ValueError, match="devices"):
        resolve_devices([])
    with pytest.raises(ValueError, match="jax.Device"):
        resolve_devices(["cpu:0"])
    with pytest.raises(ValueError, match="distinct"):
        resolve_devices([jax.devices()[0]] * 2)
    assert sharded_backend("auto", 4) == sharded_backend("mjx", 4) == "mjx"
    with pytest.raises(ValueError, match="backend='cpu'"):
        sharded_backend("cpu", 2)
    with pytest.raises(ValueError, match="backend"):
        sharded_backend("tpu", 2)
    assert [padded_episodes(n, 4) for n in (1, 4, 6, 8, 9)] == [4, 4, 8, 8, 12]
    assert padded_episodes(15, 8) == 16 and padded_episodes(15, 1) == 15
