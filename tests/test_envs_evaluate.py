"""Batched evaluation: MJX and MuJoCo-C paths agree, done-masks, policy state, scores."""

import os
import tempfile

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dstacks_jax.envs import Policy, evaluate, make, make_evaluate, normalized_score
from dstacks_jax.envs.evaluate import choose_backend

jax.config.update("jax_compilation_cache_dir",
                  os.path.join(tempfile.gettempdir(), "dstacks_jax_envs_jit_cache"))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


def _goal_seeker() -> Policy:
    """Scripted PD controller towards the goal, with a step counter as policy state and
    a small key-dependent dither so the per-step keys matter."""

    def init(obs, goal, key):
        return jnp.zeros((), jnp.int32)

    def act(count, obs, goal, key, previous_reward):
        pd = 2.0 * (goal - obs[:2]) - 0.5 * obs[2:]
        dither = 0.05 * jax.random.uniform(key, (2,), minval=-1.0, maxval=1.0)
        return jnp.clip(pd + dither, -1.0, 1.0), count + 1

    return Policy(init, act)


@pytest.mark.slow
def test_mjx_and_cpu_paths_agree_on_a_scripted_policy():
    env = make("maze2d-umaze", multi_goal=True)
    key = jax.random.PRNGKey(7)
    kw = dict(max_steps=60, return_trajectories=True)
    cpu = evaluate(_goal_seeker(), env, 4, key, backend="cpu", **kw)
    mjx = evaluate(_goal_seeker(), env, 4, key, backend="mjx", **kw)
    assert (cpu.backend, mjx.backend) == ("cpu", "mjx")
    tc, tm = cpu.trajectories, mjx.trajectories
    np.testing.assert_array_equal(np.asarray(tc.goals), np.asarray(tm.goals))
    np.testing.assert_allclose(np.asarray(tc.observations), np.asarray(tm.observations), atol=1e-3)
    np.testing.assert_allclose(cpu.returns, mjx.returns, atol=1.0)
    np.testing.assert_array_equal(cpu.lengths, mjx.lengths)
    assert cpu.returns.max() > 0  # the controller reaches some goals: a non-trivial check


def test_done_masks_stop_accumulation():
    env = make("hopper", physics="cpu")
    # Constant torques make the hopper fall within a few dozen steps.
    policy = Policy(init=lambda o, g, k: jnp.zeros(()),
                    act=lambda s, o, g, k, r: (jnp.array([1.0, -1.0, 1.0]), s))
    res = evaluate(policy, env, 3, jax.random.PRNGKey(0), max_steps=200, backend="cpu",
                   return_trajectories=True)
    traj = res.trajectories
    assert (res.lengths < 200).all() and (res.lengths > 0).all()
    dones = np.asarray(traj.dones)
    rewards = np.asarray(traj.rewards)
    for i, length in enumerate(res.lengths):
        assert not dones[i, : length - 1].any() and dones[i, length - 1:].all()
        assert (rewards[i, length:] == 0).all() and (rewards[i, :length] != 0).all()
    np.testing.assert_allclose(res.returns, rewards.sum(1), rtol=1e-5)
    scores = normalized_score("hopper", res.returns)
    np.testing.assert_allclose(res.scores, scores)
    assert res.score_mean == pytest.approx(scores.mean())
    assert res.score_stderr == pytest.approx(scores.std(ddof=1) / np.sqrt(3))


def test_the_rollout_stops_once_every_episode_has_ended():
    env = make("hopper", physics="cpu")
    policy = Policy(init=lambda o, g, k: jnp.zeros(()),
                    act=lambda s, o, g, k, r: (jnp.array([1.0, -1.0, 1.0]), s))
    reported = []
    fn = make_evaluate(policy, env, 3, max_steps=400, backend="cpu", return_trajectories=True,
                       progress=lambda done, total: reported.append(done))
    res = fn(jax.random.PRNGKey(0))
    jax.effects_barrier()
    longest = int(res.lengths.max())
    assert longest < 100  # the constant torques topple every episode early
    # Steps are reported every 8 of 400 while any episode runs, then the total once at the stop.
    assert sorted(reported) == list(range(8, longest + 1, 8)) + [400]
    traj = res.trajectories
    assert traj.observations.shape[:2] == (3, 400)
    obs = np.asarray(traj.observations)
    for i, length in enumerate(res.lengths):
        # After the stop the trajectories hold each episode's last observation, zero actions.
        np.testing.assert_array_equal(obs[i, longest:],
                                      np.broadcast_to(obs[i, -1], obs[i, longest:].shape))
        assert (np.asarray(traj.actions)[i, longest:] == 0).all()
        assert np.asarray(traj.dones)[i, length - 1:].all()
    # The stop changes no return or length: a longer limit gives the same episodes, and so does
    # the full-length loop (stop_when_done=False, for timings of a fixed number of steps).
    longer = make_evaluate(policy, env, 3, max_steps=800, backend="cpu")(jax.random.PRNGKey(0))
    np.testing.assert_array_equal(longer.lengths, res.lengths)
    np.testing.assert_array_equal(longer.returns, res.returns)
    reported.clear()
    full = make_evaluate(policy, env, 3, max_steps=400, backend="cpu", stop_when_done=False,
                         progress=lambda done, total: reported.append(done))(jax.random.PRNGKey(0))
    jax.effects_barrier()
    assert sorted(reported) == list(range(8, 401, 8))
    np.testing.assert_array_equal(full.lengths, res.lengths)
    np.testing.assert_array_equal(full.returns, res.returns)


def test_policy_state_and_keys_are_threaded_per_episode():
    env = make("maze2d-umaze", physics="cpu")

    def init(obs, goal, key):
        return jnp.zeros((), jnp.float32)

    def act(count, obs, goal, key, previous_reward):
        # Reward depends on the counter only through the action: stop at step 5.
        action = jnp.where(count < 5, jnp.array([1.0, 0.0]), jnp.zeros(2))
        return action + 0.0 * jax.random.normal(key, (2,)), count + 1.0

    fn = make_evaluate(Policy(init, act), env, 3, max_steps=8, backend="cpu",
                       return_trajectories=True)
    res = fn(jax.random.PRNGKey(0))
    acts = np.asarray(res.trajectories.actions)
    np.testing.assert_array_equal(acts[:, :5, 0], 1.0)
    np.testing.assert_array_equal(acts[:, 5:], 0.0)
    # Different keys give different starts; the same key reproduces them.
    again = fn(jax.random.PRNGKey(0))
    other = fn(jax.random.PRNGKey(1))
    np.testing.assert_array_equal(res.trajectories.observations, again.trajectories.observations)
    assert not np.allclose(res.trajectories.observations, other.trajectories.observations)


@pytest.mark.parametrize("backend", ["cpu", pytest.param("mjx", marks=pytest.mark.slow)])
def test_precompiled_evaluation_equals_the_jitted_one(backend):
    env = make("maze2d-umaze")
    fn = make_evaluate(_goal_seeker(), env, 2, max_steps=6, backend=backend)
    key = jax.random.PRNGKey(3)
    before = fn(key)
    assert fn.precompile(key) > 0.0
    after = fn(key)
    np.testing.assert_array_equal(after.returns, before.returns)
    np.testing.assert_array_equal(after.lengths, before.lengths)
    assert after.backend == before.backend == backend


def test_backend_choice_and_bad_arguments():
    assert choose_backend("auto") == ("cpu" if jax.default_backend() == "cpu" else "mjx")
    assert choose_backend("mjx") == "mjx"
    # On an accelerator, MuJoCo C for small batches (measured faster on the H200 machine).
    for name, small, large in (("hopper", 15, 1024), ("walker2d", 256, 257),
                               ("maze2d-umaze", 16, 256)):
        assert choose_backend("auto", name, small, platform="gpu") == "cpu"
        assert choose_backend("auto", name, large, platform="gpu") == "mjx"
        assert choose_backend("auto", name, large, platform="cpu") == "cpu"
        assert choose_backend("mjx", name, small, platform="gpu") == "mjx"  # asked for: kept
    assert choose_backend("auto", platform="gpu") == "mjx"  # batch unknown
    policy = _goal_seeker()
    env = make("maze2d-umaze", physics="cpu")
    with pytest.raises(ValueError, match="backend"):
        evaluate(policy, env, 2, jax.random.PRNGKey(0), backend="tpu")
    with pytest.raises(ValueError, match="num_episodes"):
        evaluate(policy, env, 0, jax.random.PRNGKey(0))
    res = evaluate(policy, env, 2, jax.random.PRNGKey(0), max_steps=3)
    assert res.trajectories is None and res.lengths.tolist() == [3, 3]


def test_wrapped_env_switches_physics_and_keeps_its_variants():
    from dstacks_jax.envs.physics import CPhysics, MjxPhysics

    env = make("maze2d-umaze", pomdp="last2_velocity", action_transform="reflect_x")
    assert isinstance(env.unwrapped.physics, MjxPhysics)
    cpu_env = env.with_physics("cpu")
    assert isinstance(cpu_env.unwrapped.physics, CPhysics)
    assert (cpu_env.occluded, cpu_env.env.transform) == ((2, 3), "reflect_x")
    push_up = Policy(init=lambda o, g, k: jnp.zeros(()),
                     act=lambda s, o, g, k, r: (jnp.array([0.0, 1.0]), s))
    res = evaluate(push_up, env, 2, jax.random.PRNGKey(0), max_steps=20, backend="cpu",
                   return_trajectories=True)
    obs = np.asarray(res.trajectories.observations)
    assert obs.shape == (2, 20, 2)  # velocities hidden
    # reflect_x turns +y force into -y motion.
    assert (obs[:, -1, 1] < obs[:, 0, 1]).all()
