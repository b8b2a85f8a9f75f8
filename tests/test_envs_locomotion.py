"""Locomotion envs against gymnasium's MuJoCo v5 CPU envs: same state, same actions."""

import os
import tempfile
import warnings

import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dstacks_jax.envs import make
from dstacks_jax.envs.locomotion import SPECS

jax.config.update("jax_compilation_cache_dir",
                  os.path.join(tempfile.gettempdir(), "dstacks_jax_envs_jit_cache"))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)

GYM_IDS = {"hopper": "Hopper-v5", "walker2d": "Walker2d-v5", "halfcheetah": "HalfCheetah-v5"}
STEPS = 120


@pytest.fixture(autouse=True)
def _in_tmp_dir(tmp_path, monkeypatch):
    # gymnasium's half_cheetah.xml makes MuJoCo write MUJOCO_LOG.TXT into the cwd.
    monkeypatch.chdir(tmp_path)


def _gym_env(name):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # settotalmass deprecation notes from MuJoCo
        return gym.make(GYM_IDS[name]).unwrapped  # unwrapped: keep stepping past termination


def _run_both(name, physics, seed=1):
    """Same initial state and action sequence in gymnasium and in our env."""
    genv = _gym_env(name)
    genv.reset(seed=seed)
    env = make(name, physics=physics)
    state = jax.jit(env.reset_to)(genv.data.qpos.astype(np.float32),
                                  genv.data.qvel.astype(np.float32))
    step = jax.jit(env.step)
    actions = np.random.default_rng(seed).uniform(-0.5, 0.5, (STEPS, env.action_size))
    gym_out, our_out = [], []
    for a in actions.astype(np.float32):
        obs, reward, terminated, _, _ = genv.step(a)
        state = step(state, jnp.asarray(a))
        gym_out.append((obs, reward, terminated))
        our_out.append((np.asarray(state.obs), float(state.reward), bool(state.done)))
    return [np.array(x) for x in zip(*gym_out)], [np.array(x) for x in zip(*our_out)]


def _check(name, physics, obs_atol, reward_atol):
    (g_obs, g_rew, g_term), (o_obs, o_rew, o_term) = _run_both(name, physics)
    np.testing.assert_allclose(o_obs, g_obs, atol=obs_atol)
    np.testing.assert_allclose(o_rew, g_rew, atol=reward_atol)
    np.testing.assert_array_equal(o_term, g_term)
    return g_term


@pytest.mark.parametrize("name", ["hopper", "walker2d", "halfcheetah"])
def test_cpu_physics_matches_gymnasium_exactly(name):
    # Same C engine in float64; only the float32 hand-over of the initial state, obs and
    # reward differs (seen: 2.6e-5 on a walker2d velocity of 5 after a contact).
    _check(name, "cpu", obs_atol=1e-4, reward_atol=1e-4)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["hopper", "walker2d", "halfcheetah"])
def test_mjx_physics_tracks_gymnasium(name):
    # MJX runs in float32 and the dynamics are chaotic: with seed 1 the gaps over 120
    # steps were 7e-5 (hopper), 1.1e-3 (walker2d), 3.3e-4 (halfcheetah); other seeds can
    # drift further after a fall (walker2d seed 0: 0.46 after step 64).
    terminated = _check(name, "mjx", obs_atol=5e-3, reward_atol=1e-2)
    if name == "hopper":
        assert terminated.any(), "the action sequence should make the hopper fall"


def test_model_loading_matches_gymnasium_and_writes_no_log(tmp_path):
    from dstacks_jax.envs.locomotion import gymnasium_xml_path, load_model

    for name, spec in SPECS.items():
        ours = make(name, physics="cpu").mj_model
        assert not (tmp_path / "MUJOCO_LOG.TXT").exists(), name
        ref = _gym_env(name).model
        for field in ("body_mass", "body_inertia", "dof_invweight0", "body_subtreemass"):
            np.testing.assert_allclose(getattr(ours, field), getattr(ref, field), rtol=1e-12)
    assert load_model(gymnasium_xml_path("half_cheetah.xml")).body_mass.sum() == pytest.approx(14.0)


def test_termination_and_healthy_reward():
    env = make("hopper", physics="cpu")
    qpos0 = np.asarray(env.mj_model.qpos0, np.float32)
    low = qpos0.copy()
    low[1] = 0.5  # torso below healthy_z = 0.7
    s = env.step(env.reset_to(low, np.zeros(6, np.float32)), jnp.zeros(3))
    assert float(s.done) == 1.0 and float(s.metrics["reward_survive"]) == 0.0
    s = env.step(env.reset_to(qpos0, np.zeros(6, np.float32)), jnp.zeros(3))
    assert float(s.done) == 0.0 and float(s.metrics["reward_survive"]) == 1.0
    cheetah = make("halfcheetah", physics="cpu")
    tipped = np.asarray(cheetah.mj_model.qpos0, np.float32)
    tipped[2] = 3.0  # upside down: halfcheetah never terminates
    s = cheetah.step(cheetah.reset_to(tipped, np.zeros(9, np.float32)), jnp.zeros(6))
    assert float(s.done) == 0.0


@pytest.mark.parametrize("name", ["hopper", "halfcheetah"])
def test_reset_noise_matches_v5(name):
    env = make(name, physics="cpu")
    states = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(0), 256))
    qpos = np.asarray(states.pipeline_state.qpos)
    qvel = np.asarray(states.pipeline_state.qvel)
    scale = SPECS[name].reset_noise_scale
    dq = qpos - np.asarray(env.mj_model.qpos0)
    assert np.abs(dq).max() <= scale + 1e-6 and np.abs(dq).max() > 0.8 * scale
    if name == "hopper":  # uniform velocity noise
        assert np.abs(qvel).max() <= scale + 1e-6
    else:  # Gaussian velocity noise with std = scale
        assert qvel.std() == pytest.approx(scale, rel=0.1)
    np.testing.assert_allclose(np.asarray(states.obs[:, : qpos.shape[1] - 1]), qpos[:, 1:])


def test_brax_training_wrappers_accept_our_env():
    # brax's trainers wrap envs with Vmap + Episode + AutoReset wrappers: check the
    # state pytree survives them, including the auto-reset after episode_length steps.
    from brax.envs.wrappers.training import wrap

    env = wrap(make("hopper", physics="cpu"), episode_length=3)
    state = jax.jit(env.reset)(jax.random.split(jax.random.PRNGKey(0), 2))
    first_obs = np.asarray(state.obs)
    step = jax.jit(env.step)
    for t in range(3):
        state = step(state, jnp.zeros((2, 3)))
        assert state.obs.shape == (2, 11)
    np.testing.assert_array_equal(np.asarray(state.done), [1.0, 1.0])  # truncated at 3
    np.testing.assert_array_equal(np.asarray(state.obs), first_obs)  # auto-reset
    assert env.observation_size == 11 and env.action_size == 3


def test_step_keeps_metrics_that_wrappers_added():
    from dstacks_jax.envs import make

    env = make("hopper", physics="cpu")
    state = env.reset(jax.random.PRNGKey(0))
    state = state.replace(metrics={**state.metrics, "reward": jnp.zeros(())})
    stepped = env.step(state, jnp.zeros(env.action_size))
    assert "reward" in stepped.metrics and "x_velocity" in stepped.metrics
