"""Decision Diffuser and Diffuser baselines: training, evaluation, and their key mechanisms
(classifier-free guidance, inverse dynamics, start / goal inpainting, value guidance)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dstacks_jax import envs
from dstacks_jax.baselines import decision_diffuser as dd
from dstacks_jax.baselines import recipes
from dstacks_jax.baselines import diffuser as df
from dstacks_jax.baselines.diffusion_common import make_modules_training, windowed_data
from dstacks_jax.baselines.method import MethodData, get_method
from dstacks_jax.configs import ConfigError, MLPConfig, OptimizerConfig, UnetConfig
from dstacks_jax.data.episodes import Episodes
from dstacks_jax.data.normalizers import fit_data_normalizers
from dstacks_jax.generative import diffusion as gd
from dstacks_jax.generative.schedules import cosine_schedule
from dstacks_jax.modules.base import Context
from dstacks_jax.testing import synthetic_episodes

TINY_UNET = UnetConfig(dim=16, dim_mults=(1, 2), kernel_size=3, conv_impl="xla")
TINY_OPT = OptimizerConfig(learning_rate=1e-3, ema_decay=0.9, ema_every=1, ema_start=1)
TINY_DD = dd.DecisionDiffuserConfig(
    horizon=8, unet=TINY_UNET,
    diffusion=dataclasses.replace(dd.DecisionDiffuserConfig().diffusion, num_steps=4),
    inverse_dynamics=MLPConfig(hidden_sizes=(16, 16)), diffusion_optimizer=TINY_OPT,
    inverse_optimizer=TINY_OPT, batch_size=4, steps_per_call=2, normalizer="")
TINY_DIFFUSER = df.DiffuserConfig(
    horizon=8, unet=TINY_UNET,
    diffusion=dataclasses.replace(df.DiffuserConfig().diffusion, num_steps=4),
    value=MLPConfig(hidden_sizes=(16,), activation="mish"), value_time_dim=8,
    diffusion_optimizer=TINY_OPT, value_optimizer=TINY_OPT, num_samples=3, stop_grad_below=1,
    batch_size=4, steps_per_call=2, normalizer="")


def _locomotion_data(obs_dim=11, act_dim=3) -> MethodData:
    """Hopper-shaped synthetic episodes (obs 11, act 3), return goals."""
    episodes = synthetic_episodes(num_episodes=4, length=12, obs_dim=obs_dim, act_dim=act_dim)
    normalizers = fit_data_normalizers(episodes, "cdf", num_quantiles=16)
    return MethodData(episodes, None, normalizers, "hopper-medium", "return", 0.99, 10.0, 1.0)


def _maze_data() -> MethodData:
    """Maze2D-shaped synthetic episodes (obs (x, y, vx, vy), act 2), position goals."""
    episodes = synthetic_episodes(num_episodes=4, length=12, obs_dim=4, act_dim=2, goal_dim=2)
    normalizers = fit_data_normalizers(episodes, "cdf", num_quantiles=16, goal_obs_dims=(0, 1))
    return MethodData(episodes, None, normalizers, "maze2d-umaze", "position", 0.99, 1.0, 1.0)


@pytest.fixture(scope="module")
def dd_hopper():
    """A tiny DD on hopper-shaped data and its initial state (built once: U-Net init is most
    of a test's time)."""
    parts = dd.build_decision_diffuser(TINY_DD, _locomotion_data())
    return parts, parts.init(jax.random.PRNGKey(0))


@pytest.fixture(scope="module")
def diffuser_maze():
    parts = df.build_diffuser(dataclasses.replace(TINY_DIFFUSER, control="waypoint"),
                              _maze_data())
    return parts, parts.init(jax.random.PRNGKey(0))


def _train_and_evaluate(parts, env_name, key, state=None):
    state = parts.init(key) if state is None else state
    state, metrics = parts.train_steps(state, jax.random.fold_in(key, 1))
    assert int(state.step) == 2
    assert metrics and all(np.isfinite(float(v)) for v in metrics.values()), metrics
    out = envs.evaluate(parts.policy(state), envs.make(env_name), 2, key, max_steps=3,
                        backend="cpu", return_trajectories=True)
    assert out.returns.shape == (2,) and np.all(out.lengths == 3)
    actions = np.asarray(out.trajectories.actions)
    assert np.all(np.isfinite(actions)) and np.all(np.abs(actions) <= 1.0 + 1e-6)
    return state, metrics


@pytest.mark.slow
def test_decision_diffuser_trains_and_evaluates_on_hopper(key, dd_hopper):
    parts, state = dd_hopper
    _, metrics = _train_and_evaluate(parts, "hopper", key, state)
    assert {"diffusion/loss", "inverse_dynamics/loss"} <= set(metrics)


@pytest.mark.slow
def test_diffuser_trains_and_evaluates_value_guided_on_hopper(key):
    parts = df.build_diffuser(TINY_DIFFUSER, _locomotion_data())
    _, metrics = _train_and_evaluate(parts, "hopper", key)
    assert {"diffusion/loss", "value/loss"} <= set(metrics)


@pytest.mark.slow
def test_decision_diffuser_trains_and_evaluates_on_maze2d(key):
    _train_and_evaluate(dd.build_decision_diffuser(TINY_DD, _maze_data()), "maze2d-umaze", key)


@pytest.mark.slow
def test_diffuser_follows_its_plan_on_maze2d(key, diffuser_maze):
    parts, state = diffuser_maze
    _train_and_evaluate(parts, "maze2d-umaze", key, state)


def test_registry_recipes_and_config_errors():
    assert get_method("dd").config_type is dd.DecisionDiffuserConfig
    assert get_method("diffuser").config_type is df.DiffuserConfig
    data, maze = _locomotion_data(), _maze_data()
    for method, spec in (("dd", dd.DecisionDiffuserConfig), ("diffuser", df.DiffuserConfig)):
        for env_name in ("hopper", "maze2d-umaze"):
            for budget in ("1.0", "smoke", "cpu"):
                cfg = spec(**recipes.method_config(method, env_name, budget))
                (dd.validate_dd_config if method == "dd" else df.validate_diffuser_config)(cfg)
                steps = recipes.train_steps(method, budget, env_name)
                assert steps % cfg.steps_per_call == 0
    # horizon 0: the maze's own plan length (and, for Diffuser, its number of levels).
    maze_dd = dd.build_decision_diffuser(
        dd.DecisionDiffuserConfig(**recipes.method_config("dd", "maze2d-umaze")), maze)
    assert maze_dd.model.padded == 180
    maze_df = df.build_diffuser(
        df.DiffuserConfig(**recipes.method_config("diffuser", "maze2d-medium")),
        maze._replace(env_name="maze2d-medium"))
    assert maze_df.model.padded == 256 and maze_df.model.schedule.num_steps == 256
    with pytest.raises(ConfigError, match="horizon=0"):
        dd.make_decision_diffuser(dataclasses.replace(TINY_DD, horizon=0), data)
    with pytest.raises(ConfigError, match="horizon"):
        dd.make_decision_diffuser(dataclasses.replace(TINY_DD, horizon=1), data)
    with pytest.raises(ConfigError, match="clip_denoised"):  # x0 clipping needs [-1, 1] data
        dd.make_decision_diffuser(dataclasses.replace(TINY_DD, normalizer="gaussian"), data)
    with pytest.raises(ConfigError, match="control"):
        df.make_diffuser(dataclasses.replace(TINY_DIFFUSER, control="pd"), data)
    with pytest.raises(ConfigError, match="waypoint"):  # locomotion has no position layout
        df.make_diffuser(dataclasses.replace(TINY_DIFFUSER, control="waypoint"), data)
    with pytest.raises(ConfigError, match="horizon=6"):
        df.make_diffuser(dataclasses.replace(TINY_DIFFUSER, horizon=6,
                                             unet=UnetConfig(dim=16, dim_mults=(1, 2, 4))), data)


def test_decision_diffuser_guidance_weight(key, dd_hopper):
    """w = 0: the plan ignores the return (the unconditional model); w = 1: the conditional
    sampler's plan; at DD's w = 1.2 the target return changes the plan."""
    parts, state = dd_hopper
    data = _locomotion_data()
    obs = jnp.asarray(data.train.observations[3])
    plan = jax.jit(parts.plan)
    plans = {w: [np.asarray(plan(state, obs, jnp.zeros(0), key, r, w)) for r in (0.1, 0.9)]
             for w in (0.0, 1.0, 1.2)}
    conditional = dd.build_decision_diffuser(  # one denoiser pass, with the condition on
        dataclasses.replace(TINY_DD, diffusion=dataclasses.replace(TINY_DD.diffusion,
                                                                   use_guidance=False)), data)
    cond_plan = jax.jit(conditional.plan)
    np.testing.assert_allclose(plans[0.0][0], plans[0.0][1], atol=1e-6)
    for i, r in enumerate((0.1, 0.9)):
        np.testing.assert_allclose(plans[1.0][i],
                                   np.asarray(cond_plan(state, obs, jnp.zeros(0), key, r)),
                                   atol=1e-4)
    assert np.max(np.abs(plans[1.2][0] - plans[1.2][1])) > 1e-3
    # The unconditional plan by hand: the null condition in every denoiser call.
    staged = parts.model.denoiser(state.modules["diffusion"].ema_params)
    null = gd.StagedDenoiser(prepare=lambda n, c, u: staged.prepare(n, c, jnp.zeros_like(u)),
                             apply=staged.apply)
    shape = (1, TINY_DD.horizon, data.train.obs_dim)
    values = jnp.zeros(shape).at[0, 0].set(data.normalizers.observations.normalize(obs))
    fixed = jnp.zeros(shape, bool).at[0, 0].set(True)
    by_hand = jax.jit(lambda: gd.ddpm_sample(
        null, parts.model.schedule, key, shape=shape, cond=jnp.full((1, 1), 0.9),
        inpaint=gd.Inpaint(fixed, values), temperature=0.5))()
    # Up to float rounding (the guided pass runs both halves in one batch of 2): far closer
    # than the unconditional plan is to the conditional one.
    np.testing.assert_allclose(plans[0.0][1], np.asarray(by_hand[0]), atol=1e-3)
    assert np.max(np.abs(plans[0.0][1] - plans[1.0][1])) > 2e-2
    # The current observation is inpainted exactly.
    np.testing.assert_array_equal(plans[1.2][0][0], np.asarray(values[0, 0]))


def _linear_dynamics_episodes(n=1200, length=40, seed=0):
    """o' = o + a B (B fixed, trajectories drawn from `seed`): a is linear in (o, o')."""
    b = np.random.default_rng(123).normal(size=(2, 3))
    rng = np.random.default_rng(seed)
    actions = rng.uniform(-1, 1, (n, 2)).astype(np.float32)
    obs = np.zeros((n, 3), np.float32)
    for start in range(0, n, length):
        obs[start] = rng.normal(size=3)
        for t in range(start + 1, start + length):
            obs[t] = obs[t - 1] + actions[t - 1] @ b
    timeouts = np.zeros(n, bool)
    timeouts[length - 1::length] = True
    return Episodes.from_flat(obs, actions, np.zeros(n), np.zeros(n, bool), timeouts)


def test_inverse_dynamics_recovers_a_linear_action(key):
    episodes = _linear_dynamics_episodes()
    normalizers = fit_data_normalizers(episodes, "gaussian")
    data = MethodData(episodes, None, normalizers, "toy", "return", 0.99, 1.0, 1.0)
    cfg = dataclasses.replace(TINY_DD, horizon=4, inverse_dynamics=MLPConfig((64, 64)))
    module = dd.inverse_dynamics_module(cfg, 3, 2)
    opt = OptimizerConfig(learning_rate=3e-3, ema_decay=0.0, ema_start=0)
    init, train_steps = make_modules_training({"inv": module}, {"inv": opt},
                                              windowed_data(data, 4), 64, 400)
    state, metrics = train_steps(init(key), key)
    test = _linear_dynamics_episodes(n=200, seed=1)  # the same B, fresh trajectories
    o = normalizers.observations.normalize(jnp.asarray(test.observations))
    pairs = jnp.stack([o[:-1], o[1:]], axis=1)  # [N - 1, 2, obs_dim]
    keep = ~np.asarray(test.timeouts[:-1])  # pairs inside an episode
    context = Context(observations=pairs, rewards=jnp.zeros(pairs.shape[:2]),
                      actions=jnp.zeros(pairs.shape[:2] + (2,)),
                      goal=jnp.zeros((pairs.shape[0], 0)), position=jnp.zeros((), jnp.int32))
    pred = normalizers.actions.unnormalize(module.sample(state.modules["inv"].params, context,
                                                         None)[:, 0])
    target = test.actions[:-1]
    error = np.mean((np.asarray(pred)[keep] - target[keep]) ** 2)
    assert error < 0.05 * np.var(target), (error, np.var(target), metrics)


def test_diffuser_inpaints_start_and_goal_exactly(key, diffuser_maze):
    parts, state = diffuser_maze
    obs, goal = jnp.asarray([0.3, -0.2, 0.5, 0.1]), jnp.asarray([1.5, 2.0])
    x, values = jax.jit(parts.plan)(state, obs, goal, key)
    n = _maze_data().normalizers.observations
    assert x.shape == (3, 8, 6) and values.shape == (3,)
    np.testing.assert_array_equal(np.asarray(x[:, 0, :4]),
                                  np.broadcast_to(np.asarray(n.normalize(obs)), (3, 4)))
    end = np.asarray(n.normalize(jnp.asarray([1.5, 2.0, 0.0, 0.0])))  # the goal, at rest
    np.testing.assert_array_equal(np.asarray(x[:, -1, :4]), np.broadcast_to(end, (3, 4)))
    assert np.all(np.abs(np.asarray(x[:, 1:-1])) > 0)  # the rest is sampled, not fixed


def _toy_denoiser(x, k, cond, use_cond):
    """An x0-predicting denoiser that shrinks its input: the data are near 0."""
    del k, cond, use_cond
    return 0.5 * x


def test_value_guidance_moves_up_the_value_and_zero_scale_is_unguided(key):
    schedule = cosine_schedule(10)
    shape = (64, 6, 3)
    direction = jnp.asarray([1.0, -1.0, 0.5])[None, None, :]
    value_fn = lambda x, k: jnp.sum(x * direction, axis=(1, 2))  # noqa: E731
    fixed = jnp.zeros(shape, bool).at[:, 0].set(True)
    inpaint = gd.Inpaint(fixed, jnp.broadcast_to(jnp.asarray([[[0.2, 0.1, -0.3]]]), shape))
    common = dict(shape=shape, inpaint=inpaint, clip_denoised=False, predict_epsilon=False)

    def guided(scale, **kw):
        return gd.value_guided_ddpm_sample(_toy_denoiser, schedule, key, value_fn=value_fn,
                                           guide_scale=scale, **common, **kw)

    plain = gd.ddpm_sample(_toy_denoiser, schedule, key, **common)
    zero, zero_values = guided(0.0)
    np.testing.assert_array_equal(np.asarray(zero), np.asarray(plain))
    np.testing.assert_allclose(np.asarray(zero_values), np.asarray(value_fn(plain, None)),
                               rtol=1e-6)
    moved, moved_values = guided(1.0, num_guide_steps=2, stop_grad_below=1)
    assert float(jnp.mean(moved_values)) > float(jnp.mean(zero_values)) + 0.5
    # Every sample moves along the value's gradient; the inpainted row stays fixed exactly.
    assert np.all(np.asarray(moved_values) > np.asarray(zero_values))
    np.testing.assert_array_equal(np.asarray(moved[:, 0]), np.asarray(inpaint.values[:, 0]))
    # No guidance at all when every level is below stop_grad_below.
    frozen, _ = guided(1.0, stop_grad_below=10)
    np.testing.assert_array_equal(np.asarray(frozen), np.asarray(plain))
