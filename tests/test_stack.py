"""The DecisionStack: every module combination trains and acts; the planner is jit/vmap-pure."""

import dataclasses
import itertools

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dstacks_jax.configs import ConfigError
from dstacks_jax.modules import REGISTRY
from dstacks_jax.stack import DecisionStack
from dstacks_jax.testing import tiny_dataset, tiny_module, tiny_stack_config, tiny_train_config
from dstacks_jax.train import init_train_state, make_fused_step

# Four combinations put every module kind in every role at least once; they run in the quick
# pass, the other fourteen in the slow pass (each compiles a whole stack: 20-80 s on 2 cores).
QUICK_COMBINATIONS = {("diffusion", "mlp", "mlp"), ("transformer", "transformer", "transformer"),
                      ("transformer", "diffusion", "mlp"), ("transformer", "mlp", "diffusion")}
COMBINATIONS = [c if c in QUICK_COMBINATIONS else pytest.param(*c, marks=pytest.mark.slow)
                for c in itertools.product(REGISTRY["observation"], REGISTRY["reward"],
                                           REGISTRY["action"])]


def _build(cfg):
    dataset = tiny_dataset(cfg)
    return DecisionStack(cfg, dataset.normalizers), dataset


def _rollout(stack, params, num_steps, key, goal=(0.5,), batch=None):
    """Runs act on a fake trajectory; returns the actions [T, (batch,) act_dim] and final state."""
    obs0 = jnp.linspace(-0.2, 0.2, stack.config.obs_dim)
    goal = jnp.asarray(goal, jnp.float32)
    init, act = stack.init_state, stack.act
    if batch:
        obs0 = jnp.broadcast_to(obs0, (batch,) + obs0.shape)
        goal = jnp.broadcast_to(goal, (batch,) + goal.shape)
        init = jax.vmap(init, in_axes=(None, 0, 0, 0))
        act = jax.vmap(act, in_axes=(None, 0, 0, 0, 0, 0))
    keys = lambda k: jax.random.split(k, batch) if batch else k
    state = init(params, obs0, goal, keys(key))

    def step(state, i):
        obs = obs0 + 0.05 * i
        action, state = act(params, state, obs, goal, keys(jax.random.fold_in(key, i)),
                            jnp.full(obs.shape[:-1], 0.1 * i))
        return state, action

    return jax.lax.scan(step, state, jnp.arange(num_steps))[::-1]


@pytest.mark.parametrize("observation,reward,action", COMBINATIONS)
def test_every_combination_trains_and_acts(observation, reward, action, key):
    cfg = tiny_stack_config(observation, reward, action)
    stack, dataset = _build(cfg)
    train_cfg = tiny_train_config()

    @jax.jit
    def train_then_act(state, key):
        state, metrics = make_fused_step(stack, train_cfg)(state, dataset)
        params = {r: m.params for r, m in state.modules.items()}
        actions, _ = _rollout(stack, params, 5, key)
        return state, metrics, actions

    state = init_train_state(stack, train_cfg, key)
    before = state.modules["observation"].params
    before = jax.tree_util.tree_map(np.asarray, before)
    state, metrics, actions = train_then_act(state, key)
    assert int(state.step) == 1
    for role in ("observation", "reward", "action"):
        assert np.isfinite(float(metrics[role]["loss"])), role
    changed = jax.tree_util.tree_map(lambda a, b: not np.allclose(a, b), before,
                                     state.modules["observation"].params)
    assert any(jax.tree_util.tree_leaves(changed)), "the train step did not update the params"
    assert actions.shape == (5, cfg.act_dim)
    assert np.all(np.isfinite(np.asarray(actions)))


def test_act_under_jit_vmap_compiles_once(key):
    cfg = tiny_stack_config("diffusion", "mlp", "mlp")
    stack, _ = _build(cfg)
    params = stack.init_params(key)
    traced_act = chex.assert_max_traces(
        lambda *args: jax.vmap(stack.act, in_axes=(None, 0, 0, 0, 0, 0))(*args), n=1)
    act = jax.jit(traced_act)
    batch = 4
    obs = jnp.zeros((batch, cfg.obs_dim))
    goal = jnp.full((batch, 1), 0.5)
    state = jax.vmap(stack.init_state, in_axes=(None, 0, 0, 0))(
        params, obs, goal, jax.random.split(key, batch))
    for i in range(4):
        action, state = act(params, state, obs + 0.1 * i, goal * (1 + i),
                            jax.random.split(jax.random.fold_in(key, i), batch),
                            jnp.full((batch,), 0.3))
    assert action.shape == (batch, cfg.act_dim)
    np.testing.assert_array_equal(np.asarray(state.t), 4)


def test_vmapped_planner_equals_per_environment_calls(key):
    cfg = tiny_stack_config("transformer", "transformer", "transformer")
    stack, _ = _build(cfg)
    params = stack.init_params(key)
    batched, _ = jax.jit(lambda k: _rollout(stack, params, 6, k, batch=3))(key)
    keys = jax.random.split(key, 3)
    # The same trajectory for environment 1, run on its own with its own keys.
    obs0 = jnp.linspace(-0.2, 0.2, cfg.obs_dim)
    state = stack.init_state(params, obs0, jnp.asarray([0.5]), keys[1])
    act = jax.jit(stack.act)
    for i in range(6):
        step_keys = jax.random.split(jax.random.fold_in(key, i), 3)
        action, state = act(params, state, obs0 + 0.05 * i, jnp.asarray([0.5]), step_keys[1],
                            0.1 * i)
        np.testing.assert_allclose(np.asarray(batched[i, 1]), np.asarray(action), atol=1e-5)


def test_history_buffers_hold_the_real_past(key):
    cfg = tiny_stack_config("transformer", "mlp", "mlp")
    stack, _ = _build(cfg)
    params = stack.init_params(key)
    actions, state = jax.jit(lambda k: _rollout(stack, params, 6, k))(key)
    h = cfg.context_history
    norm = stack.normalizers
    obs0 = jnp.linspace(-0.2, 0.2, cfg.obs_dim)
    # After 6 steps (t = 0..5) the window starts at t = 5 - h and the current step sits at h.
    expected_obs = norm.observations.normalize(
        jnp.stack([obs0 + 0.05 * t for t in range(5 - h, 6)]))
    np.testing.assert_allclose(np.asarray(state.observations[:h + 1]), np.asarray(expected_obs),
                               atol=1e-6)
    expected_rewards = np.asarray([0.1 * (t + 1) for t in range(5 - h, 5)]) / norm.reward_scale
    np.testing.assert_allclose(np.asarray(state.rewards[:h]), expected_rewards, atol=1e-6)
    expected_actions = norm.actions.normalize(actions[5 - h:])
    np.testing.assert_allclose(np.asarray(state.actions[:h + 1]), np.asarray(expected_actions),
                               atol=1e-5)


def test_open_loop_executes_the_planned_sequence(key):
    cfg = tiny_stack_config("diffusion", "transformer", "transformer", replan_every=3,
                            context_future=3)
    stack, _ = _build(cfg)
    params = stack.init_params(key)
    actions, state = jax.jit(lambda k: _rollout(stack, params, 5, k))(key)
    # Steps 0-2 come from the plan made at step 0; step 3 starts a new plan.
    assert int(state.plan_age) == 2
    planned = state.planned_actions
    np.testing.assert_allclose(np.asarray(stack.normalizers.actions.unnormalize(planned[:2])),
                               np.asarray(actions[3:5]), atol=1e-5)


def test_stack_without_reward_module(key):
    cfg = tiny_stack_config("diffusion", "transformer", "transformer", use_reward=False)
    stack, _ = _build(cfg)
    params = stack.init_params(key)
    assert set(params) == {"observation", "action"}
    actions, _ = jax.jit(lambda k: _rollout(stack, params, 3, k))(key)
    assert np.all(np.isfinite(np.asarray(actions)))


def test_warm_start_planner_runs(key):
    cfg = tiny_stack_config("diffusion", "mlp", "mlp")
    cfg = dataclasses.replace(cfg, observation=tiny_module("diffusion", warm_start_steps=2))
    stack, _ = _build(cfg)
    params = stack.init_params(key)
    actions, state = jax.jit(lambda k: _rollout(stack, params, 4, k))(key)
    assert np.all(np.isfinite(np.asarray(actions)))
    # The stored plan starts with the real current observation (inpainted exactly).
    current = stack.normalizers.observations.normalize(
        jnp.linspace(-0.2, 0.2, cfg.obs_dim) + 0.05 * 3)
    q = min(3, cfg.obs_history)
    np.testing.assert_allclose(np.asarray(state.plan[q]), np.asarray(current), atol=1e-6)


def test_goal_inpainting_fixes_the_plan_end(key):
    cfg = tiny_stack_config("diffusion", "mlp", "mlp", goal_dim=2, goal_kind="hindsight",
                            goal_obs_dims=(0, 1), goal_inpaint=True, progressive_goal_rate=0.5,
                            goal_rest_dims=(2,))
    stack, _ = _build(cfg)
    params = stack.init_params(key)
    goal = jnp.asarray([0.3, -0.1])
    state = stack.init_state(params, jnp.zeros(3), goal, key)
    for t in range(4):
        _, state = jax.jit(stack.act)(params, state, jnp.zeros(3), goal, key)
    # At t = 3 the last 1 + floor(3 * 0.5) = 2 plan positions hold the goal in dims (0, 1).
    model_goal = stack.normalizers.observations.select_dims((0, 1)).normalize(goal)
    np.testing.assert_array_equal(np.asarray(state.plan[-2:, :2]),
                                  np.broadcast_to(np.asarray(model_goal), (2, 2)))
    assert not np.allclose(np.asarray(state.plan[-3, :2]), np.asarray(model_goal))
    # goal_rest_dims: dim 2 is pinned to 0 in env units at the same positions.
    rest = stack.normalizers.observations.normalize(jnp.zeros(3))[2]
    np.testing.assert_array_equal(np.asarray(state.plan[-2:, 2]), np.full(2, np.asarray(rest)))


def test_bad_inputs_have_clear_errors(key):
    cfg = tiny_stack_config("transformer", "mlp", "mlp")
    stack, _ = _build(cfg)
    params = stack.init_params(key)
    state = stack.init_state(params, jnp.zeros(3), jnp.ones(1), key)
    with pytest.raises(ValueError, match=r"observation has shape \(4,\).*expects \(3,\)"):
        stack.act(params, state, jnp.zeros(4), jnp.ones(1), key)
    with pytest.raises(ValueError, match="goal has shape"):
        stack.act(params, state, jnp.zeros(3), jnp.ones(2), key)
    with pytest.raises(ConfigError, match="action.kind='lstm' is not one of"):
        DecisionStack(dataclasses.replace(cfg, action=tiny_module("lstm")), stack.normalizers)
    with pytest.raises(ConfigError, match="obs_horizon=4 is too short"):
        DecisionStack(dataclasses.replace(cfg, obs_horizon=4), stack.normalizers)


def test_goal_hold_inpaints_the_whole_plan_near_the_goal(key):
    cfg = tiny_stack_config("diffusion", "mlp", "mlp", goal_dim=2, goal_kind="hindsight",
                            goal_obs_dims=(0, 1), goal_inpaint=True, goal_hold_radius=0.5,
                            goal_rest_dims=(2,))
    stack, _ = _build(cfg)
    params = stack.init_params(key)
    goal = jnp.asarray([0.3, -0.1])
    model_goal = np.asarray(stack.normalizers.observations.select_dims((0, 1)).normalize(goal))
    act = jax.jit(stack.act)
    for observation, held in (([0.5, 0.1, 0.0], True), ([0.9, 0.1, 0.0], False)):
        observation = jnp.asarray(observation)  # 0.28 / 0.63 from the goal in env units
        state = stack.init_state(params, observation, goal, key)
        _, state = act(params, state, observation, goal, key)
        pinned = np.all(np.asarray(state.plan[:, :2]) == model_goal, axis=-1)
        if held:  # every position after the current one is the goal
            assert pinned[1:].all() and not pinned[0]
        else:  # only the plan end (progressive rate 0: one position)
            assert pinned[-1] and not pinned[1:-1].any()


def test_goal_hold_radius_is_checked(key):
    with pytest.raises(ConfigError, match="goal_hold_radius"):
        _build(tiny_stack_config("diffusion", "mlp", "mlp", goal_dim=2, goal_kind="hindsight",
                                 goal_obs_dims=(0, 1), goal_inpaint=False, goal_hold_radius=0.5))


def test_action_transformer_transition_tokens(key):
    from dstacks_jax.modules.action import _transformer_inputs

    base = tiny_stack_config("diffusion", "mlp", "transformer")
    module = dataclasses.replace(base.action, transformer=dataclasses.replace(
        base.action.transformer, transition_tokens=True))
    cfg = dataclasses.replace(base, action=module)
    observations = jax.random.normal(key, (2, 6, 3))
    rewards, goal = jnp.ones((2, 6)), jnp.full((2, 1), 0.5)
    tokens = _transformer_inputs(cfg, observations, rewards, goal)
    # [o_j, r_j, o_{j+1} - o_j, G], the last transition 0.
    np.testing.assert_allclose(np.asarray(tokens[:, :-1, 4:7]),
                               np.asarray(observations[:, 1:] - observations[:, :-1]), atol=1e-6)
    np.testing.assert_array_equal(np.asarray(tokens[:, -1, 4:7]), 0.0)
    stack, dataset = _build(cfg)
    params = stack.init_params(key)
    state = stack.init_state(params, jnp.zeros(3), jnp.ones(1), key)
    action, _ = jax.jit(stack.act)(params, state, jnp.zeros(3), jnp.ones(1), key)
    assert action.shape == (2,) and bool(jnp.all(jnp.isfinite(action)))


def test_observation_loss_discount_reweights_plan_positions(key):
    from dstacks_jax.data.windows import sample_batch
    from dstacks_jax.train import window_from_batch

    def observation_loss(discount):
        module = tiny_module("diffusion", loss_discount=discount)
        stack, dataset = _build(dataclasses.replace(tiny_stack_config(), observation=module))
        params = stack.init_params(jax.random.PRNGKey(0))
        window = window_from_batch(sample_batch(dataset, jax.random.PRNGKey(1), 8),
                                   stack.config.goal_kind)
        loss, metrics = stack.modules["observation"].loss(params["observation"], window, key)
        return float(loss), float(metrics["weight_sum"])

    plain, plain_weight = observation_loss(1.0)
    discounted, discounted_weight = observation_loss(0.5)
    # Same noise and windows: only the weights change (sum of 0.5**i over 8 positions < 8).
    assert discounted_weight < plain_weight / 3
    assert discounted != pytest.approx(plain, rel=1e-4)
    for bad in (0.0, 1.5):
        with pytest.raises(ConfigError, match="loss_discount"):
            _build(dataclasses.replace(tiny_stack_config(),
                                       observation=tiny_module("diffusion", loss_discount=bad)))


def test_evaluation_takes_planner_settings_from_the_config_and_keeps_the_rest():
    from dstacks_jax.experiment.evaluation import planner_settings, with_planner_settings

    stack, _ = _build(tiny_stack_config())
    fields = {"progressive_goal_rate": 0.5, "goal_hold_radius": 0.0,
              "observation": {"kind": "diffusion",
                              "diffusion": {"temperature": 0.1, "warm_start_steps": 2},
                              "unet": {"dim": 99}}}
    planned, changed, ignored = with_planner_settings(stack, fields)
    assert planned.config.progressive_goal_rate == 0.5
    assert planned.config.observation.diffusion.temperature == 0.1
    assert planned.config.observation.diffusion.warm_start_steps == 2
    assert planned.config.observation.unet == stack.config.observation.unet  # a trained shape
    assert planned.normalizers is stack.normalizers
    assert len(changed) == 3 and any("progressive_goal_rate" in c for c in changed)
    assert ignored == [f"stack.observation.unet.dim={stack.config.observation.unet.dim!r} "
                       f"(the config says 99)"]
    assert stack.config.progressive_goal_rate != 0.5  # the checkpoint's stack is not changed
    same, changed, ignored = with_planner_settings(stack, {"goal_hold_radius": 0.0})
    assert same is stack and changed == [] and ignored == []
    # eval.json records the settings the rollout used, not the checkpoint's.
    recorded = planner_settings(planned)
    assert recorded["progressive_goal_rate"] == 0.5
    assert recorded["observation"]["diffusion"]["temperature"] == 0.1
    assert planner_settings(stack)["progressive_goal_rate"] == stack.config.progressive_goal_rate
