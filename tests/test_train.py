"""The fused train step, its equivalence to per-module steps, EMA, NaN handling, checkpoints, resume."""

import dataclasses
import json
import os

import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import pytest

from dstacks_jax import checkpoints
from dstacks_jax.loop import fit
from dstacks_jax.stack import DecisionStack
from dstacks_jax.testing import tiny_dataset, tiny_stack_config, tiny_train_config
from dstacks_jax.train import (TrainingError, check_finite, init_on_host, init_train_state,
                               make_separate_steps, make_train_step)

# Small and fast to compile: transformer observations, MLP reward and action.
FAST = ("transformer", "mlp", "mlp")


def _setup(combo=FAST, **train_overrides):
    cfg = tiny_stack_config(*combo)
    dataset = tiny_dataset(cfg)
    return DecisionStack(cfg, dataset.normalizers), dataset, tiny_train_config(**train_overrides)


def _assert_trees_equal(a, b, atol=0.0):
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b), strict=True):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), atol=atol, rtol=0)


def test_init_on_the_host_gives_the_same_state_uncommitted_and_trainable(key):
    """The accelerator path of init_train_state (compile and run on the host CPU, then move):
    the same values as the plain init, leaves left uncommitted as a jitted init leaves them, a
    typed key kept typed, and the state trains."""
    stack, dataset, cfg = _setup()
    plain = init_train_state(stack, cfg, key)
    init = jax.jit(lambda k: init_train_state(stack, cfg, k))
    moved = init_on_host(init, key, jax.devices("cpu")[0])
    _assert_trees_equal(moved, plain)
    assert not any(leaf.committed for leaf in jax.tree_util.tree_leaves(moved))
    state, metrics = make_train_step(stack, cfg)(moved, dataset)
    assert int(state.step) == 1 and np.isfinite(float(metrics["observation"]["loss"]))
    typed = init_on_host(jax.jit(lambda k: jax.random.split(k)), jax.random.key(0),
                         jax.devices("cpu")[0])
    assert jnp.issubdtype(typed.dtype, jax.dtypes.prng_key) and not typed.committed


def test_init_train_state_on_an_accelerator_takes_the_host_path_except_under_a_trace(
        key, monkeypatch):
    """With a GPU as the default device (faked), init_train_state initialises on the host; its
    abstract form (jax.eval_shape, as checkpoint restoring uses) must still trace."""
    import types

    from dstacks_jax import train

    stack, _, cfg = _setup()
    calls = []
    monkeypatch.setattr(train, "_default_device", lambda: types.SimpleNamespace(platform="gpu"))
    monkeypatch.setattr(train, "init_on_host",
                        lambda *args: calls.append(args) or init_on_host(*args))
    state = init_train_state(stack, cfg, key)
    assert len(calls) == 1 and int(state.step) == 0
    shapes = jax.eval_shape(lambda k: init_train_state(stack, cfg, k), key)
    assert len(calls) == 1
    assert jax.tree_util.tree_structure(shapes) == jax.tree_util.tree_structure(state)



def test_fused_step_equals_separate_module_steps(key):
    stack, dataset, cfg = _setup(("diffusion", "transformer", "mlp"), adam_eps=1e-3)
    state = init_train_state(stack, cfg, key)
    # Copies: the fused step donates its input.
    separate = {r: jax.tree_util.tree_map(jnp.copy, m) for r, m in state.modules.items()}
    fused_step = make_train_step(stack, cfg)
    steps = make_separate_steps(stack, cfg)
    for i in range(3):
        for role, step in steps.items():
            separate[role], _ = step(separate[role], state.rng, jnp.int32(i), dataset)
        state, _ = fused_step(state, dataset)
    # A different batch or key would move the weights by ~lr = 1e-3; 1e-6 leaves room only for
    # float reassociation between the two programs.
    for role in steps:
        _assert_trees_equal(state.modules[role].params, separate[role].params, atol=1e-6)
        _assert_trees_equal(state.modules[role].opt_state, separate[role].opt_state, atol=1e-6)


def test_flat_adam_equals_optax_adam_on_the_parameter_tree(key):
    """The module update runs Adam on the flat parameter vector: three steps of it must move
    every leaf as optax's Adam (and global-norm clipping) applied leaf by leaf does."""
    import optax

    from dstacks_jax.configs import OptimizerConfig
    from dstacks_jax.data.windows import sample_batch
    from dstacks_jax.train import (ModuleState, make_module_update, make_optimizer,
                                   window_from_batch)

    stack, dataset, cfg = _setup(FAST)
    module = stack.modules["action"]
    opt_cfg = OptimizerConfig(learning_rate=1e-2, grad_clip=0.5, ema_start=0)
    params = stack.init_params(key)["action"]
    window = window_from_batch(sample_batch(dataset, key, 8),
                               stack.config.goal_kind).truncate(stack.config.window_length)
    flat_state = ModuleState(params=params, ema_params=params,
                             opt_state=make_optimizer(opt_cfg).init(
                                 jax.flatten_util.ravel_pytree(params)[0]),
                             first_nonfinite_step=jnp.int32(-1))
    tree_opt = optax.chain(optax.clip_by_global_norm(0.5), optax.adam(1e-2, eps=opt_cfg.adam_eps))
    tree_params, tree_opt_state = params, tree_opt.init(params)
    update = jax.jit(make_module_update(module, opt_cfg))
    for i in range(3):
        step_key = jax.random.fold_in(key, i)
        flat_state, _ = update(flat_state, window, step_key, jnp.int32(i))
        grads = jax.grad(lambda p: module.loss(p, window, step_key)[0])(tree_params)
        updates, tree_opt_state = tree_opt.update(grads, tree_opt_state, tree_params)
        tree_params = optax.apply_updates(tree_params, updates)
    moved = max(float(jnp.max(jnp.abs(a - b))) for a, b in zip(
        jax.tree_util.tree_leaves(tree_params), jax.tree_util.tree_leaves(params)))
    assert moved > 1e-3  # three steps at lr 1e-2 move the weights: the comparison means something
    _assert_trees_equal(flat_state.params, tree_params, atol=1e-6)


def test_losses_fall_on_a_tiny_problem(key):
    stack, dataset, cfg = _setup(FAST, steps=60, steps_per_call=30, batch_size=16, log_every=30,
                                 checkpoint_every=30)
    state = init_train_state(stack, cfg, key)
    step = make_train_step(stack, cfg)
    state, first = step(state, dataset)
    state, last = step(state, dataset)
    for role in ("observation", "reward", "action"):
        assert float(last[role]["loss"]) < float(first[role]["loss"]), role


def test_ema_follows_params_before_start_and_lags_after(key):
    stack, dataset, cfg = _setup(FAST)
    cfg = dataclasses.replace(cfg, observation=dataclasses.replace(
        cfg.observation, ema_start=2, ema_every=1, ema_decay=0.5))
    state = init_train_state(stack, cfg, key)
    step = make_train_step(stack, cfg)
    state, _ = step(state, dataset)  # step 1 < ema_start: EMA = params
    _assert_trees_equal(state.modules["observation"].ema_params,
                        state.modules["observation"].params)
    previous_ema = jax.tree_util.tree_map(np.asarray, state.modules["observation"].ema_params)
    state, _ = step(state, dataset)  # step 2: EMA = 0.5 EMA + 0.5 params
    expected = jax.tree_util.tree_map(lambda e, p: 0.5 * e + 0.5 * np.asarray(p), previous_ema,
                                      state.modules["observation"].params)
    _assert_trees_equal(state.modules["observation"].ema_params, expected, atol=1e-6)


def test_nan_in_a_batch_stops_training_naming_module_and_step(key):
    stack, dataset, cfg = _setup(FAST)
    poisoned = dataset.replace(rewards=dataset.rewards.at[:].set(jnp.nan))
    state = init_train_state(stack, cfg, key)
    before = jax.tree_util.tree_map(np.asarray, state.modules)
    step = make_train_step(stack, cfg)
    state, _ = step(state, poisoned)
    # The bad update was skipped whole (parameters, EMA, optimizer moments and count), the
    # others went through.
    _assert_trees_equal(state.modules["reward"].replace(first_nonfinite_step=-1),
                        before["reward"])
    assert not np.allclose(np.asarray(jax.tree_util.tree_leaves(state.modules["action"].params)[0]),
                           jax.tree_util.tree_leaves(before["action"].params)[0])
    with pytest.raises(TrainingError, match=r"module 'reward' .* at step 0"):
        check_finite(state)
    # The first bad step is kept; a later clean step updates the module again.
    state, _ = step(state, poisoned)
    assert int(state.modules["reward"].first_nonfinite_step) == 0
    state, _ = step(state, dataset)
    assert int(state.modules["reward"].first_nonfinite_step) == 0
    assert not np.allclose(np.asarray(jax.tree_util.tree_leaves(state.modules["reward"].params)[0]),
                           jax.tree_util.tree_leaves(before["reward"].params)[0])


def test_checkpoint_round_trip_is_exact(tmp_path, key):
    stack, dataset, cfg = _setup(("diffusion", "transformer", "transformer"))
    state = init_train_state(stack, cfg, key)
    # A state unlike its init in every float leaf (weights, EMA, Adam moments) and in its step,
    # as a trained one is: built on the host, since compiling the fused step of this stack would
    # only slow the test, and the round trip must hold for any values.
    rng = np.random.default_rng(0)
    state = jax.tree_util.tree_map(
        lambda x: (x + rng.standard_normal(x.shape).astype(x.dtype)
                   if jnp.issubdtype(x.dtype, jnp.floating) else x), state)
    state = dataclasses.replace(state, step=jnp.int32(1))
    checkpoints.save_checkpoint(str(tmp_path), state, stack, cfg)
    restored_stack, restored, restored_cfg, meta = checkpoints.load_checkpoint(str(tmp_path))
    assert restored_stack.config == stack.config
    assert restored_cfg == cfg
    assert meta["step"] == 1
    _assert_trees_equal(restored, state)
    for name in ("observations", "actions"):
        _assert_trees_equal(getattr(restored_stack.normalizers, name),
                            getattr(stack.normalizers, name))
    assert restored_stack.normalizers.reward_scale == stack.normalizers.reward_scale


def test_checkpoint_loads_from_a_relative_path(tmp_path, key, monkeypatch):
    # `python -m dstacks_jax.baselines.compare workdirs/quickstart` passes a relative path on.
    stack, _, cfg = _setup(("diffusion", "transformer", "transformer"))
    state = init_train_state(stack, cfg, key)
    checkpoints.save_checkpoint(str(tmp_path / "run"), state, stack, cfg)
    monkeypatch.chdir(tmp_path)
    _, restored, _, _ = checkpoints.load_checkpoint("run")
    _assert_trees_equal(restored, state)


@pytest.mark.parametrize("old_format, reason", [(1, "step_embedding")])
def test_checkpoint_of_an_older_format_is_refused(tmp_path, key, monkeypatch, old_format, reason):
    stack, dataset, cfg = _setup(FAST)
    monkeypatch.setattr(checkpoints, "FORMAT_VERSION", old_format)
    checkpoints.save_checkpoint(str(tmp_path), init_train_state(stack, cfg, key), stack, cfg)
    monkeypatch.undo()
    with pytest.raises(checkpoints.CheckpointError,
                       match=f"format {old_format} .* supported format 3: .*{reason}"):
        checkpoints.load_checkpoint(str(tmp_path))


def test_format_2_checkpoint_is_converted_to_flat_moments(tmp_path, key, monkeypatch):
    """Format 2 stored Adam's moments per parameter leaf: loading ravels them into format 3's
    flat vectors, so training resumes exactly where it stopped."""
    stack, dataset, cfg = _setup(FAST)
    step = make_train_step(stack, cfg)
    state, _ = step(init_train_state(stack, cfg, key), dataset)
    state, _ = step(state, dataset)
    per_leaf_modules = {}
    for role, module in state.modules.items():
        _, unravel = jax.flatten_util.ravel_pytree(module.params)
        per_leaf_modules[role] = module.replace(opt_state=jax.tree_util.tree_map(
            lambda leaf: unravel(leaf) if leaf.ndim == 1 else leaf, module.opt_state))
    assert len(jax.tree_util.tree_leaves(per_leaf_modules["action"].opt_state)) > 3
    monkeypatch.setattr(checkpoints, "FORMAT_VERSION", 2)
    checkpoints.save_checkpoint(str(tmp_path), state.replace(modules=per_leaf_modules), stack, cfg)
    monkeypatch.undo()
    _, restored, _, meta = checkpoints.load_checkpoint(str(tmp_path))
    assert meta["format_version"] == 2
    _assert_trees_equal(restored, state)
    resumed, _ = step(restored, dataset)
    continued, _ = step(jax.tree_util.tree_map(jnp.copy, state), dataset)
    _assert_trees_equal(resumed, continued)


def test_resume_equals_an_uninterrupted_run(tmp_path, key):
    stack, dataset, cfg = _setup(FAST, steps=4, log_every=2, checkpoint_every=2)
    straight = fit(stack, cfg, dataset, key, str(tmp_path / "straight"))
    interrupted = str(tmp_path / "interrupted")
    fit(stack, dataclasses.replace(cfg, steps=2), dataset, key, interrupted)
    resumed = fit(stack, cfg, dataset, jax.random.PRNGKey(123), interrupted)  # key unused on resume
    assert int(resumed.step) == 4
    _assert_trees_equal(resumed, straight)
    with open(os.path.join(interrupted, "metrics.jsonl")) as f:
        steps = [json.loads(line)["step"] for line in f]
    assert steps == [2, 4]


def test_resume_refuses_a_different_stack(tmp_path, key):
    stack, dataset, cfg = _setup(FAST, steps=2)
    fit(stack, cfg, dataset, key, str(tmp_path))
    other_cfg = dataclasses.replace(stack.config, context_future=3, obs_horizon=9)
    other = DecisionStack(other_cfg, stack.normalizers)
    with pytest.raises(TrainingError, match="different stack configuration"):
        fit(other, cfg, tiny_dataset(other_cfg), key, str(tmp_path))


@pytest.mark.slow
def test_stack_from_three_module_checkpoints(tmp_path, key):
    """Modules trained in different runs combine into one stack that acts."""
    dirs = {}
    for role, combo in (("observation", ("diffusion", "mlp", "mlp")),
                        ("reward", ("transformer", "transformer", "mlp")),
                        ("action", ("transformer", "mlp", "transformer"))):
        stack, dataset, cfg = _setup(combo, steps=2)
        state = fit(stack, cfg, dataset, jax.random.fold_in(key, len(dirs)), str(tmp_path / role))
        dirs[role] = os.path.join(str(tmp_path / role), "checkpoints")
        if role == "reward":
            reward_params = state.modules["reward"].ema_params
    stack, params = checkpoints.load_stack_from_modules(dirs)
    assert (stack.config.observation.kind, stack.config.reward.kind,
            stack.config.action.kind) == ("diffusion", "transformer", "transformer")
    _assert_trees_equal(params["reward"], reward_params)
    state = stack.init_state(params, jnp.zeros(3), jnp.ones(1), key)
    action, _ = jax.jit(stack.act)(params, state, jnp.zeros(3), jnp.ones(1), key)
    assert np.all(np.isfinite(np.asarray(action)))


def test_combining_modules_from_different_data_fails(tmp_path, key):
    dirs = {}
    for i, role in enumerate(("observation", "action")):
        cfg = tiny_stack_config(*FAST, obs_dim=3 + i)
        dataset = tiny_dataset(cfg)
        stack = DecisionStack(cfg, dataset.normalizers)
        fit(stack, tiny_train_config(steps=2), dataset, key, str(tmp_path / role))
        dirs[role] = os.path.join(str(tmp_path / role), "checkpoints")
    with pytest.raises(checkpoints.CheckpointError, match="obs_dim=3 differs from 4"):
        checkpoints.load_stack_from_modules(dirs)


def test_missing_checkpoint_has_a_clear_error(tmp_path):
    with pytest.raises(checkpoints.CheckpointError, match="does not exist"):
        checkpoints.load_checkpoint(str(tmp_path / "nowhere"))
    os.makedirs(tmp_path / "empty")
    with pytest.raises(checkpoints.CheckpointError, match="no checkpoint found"):
        checkpoints.load_checkpoint(str(tmp_path / "empty"))


def test_learning_rate_schedules_and_their_checks():
    from dstacks_jax.configs import ConfigError, OptimizerConfig, validate_train
    from dstacks_jax.train import learning_rate_schedule, make_optimizer

    assert learning_rate_schedule(OptimizerConfig(learning_rate=1e-3)) == 1e-3
    warm = learning_rate_schedule(OptimizerConfig(learning_rate=1e-3, warmup_steps=10))
    assert [float(warm(i)) for i in (0, 5, 10, 1000)] == pytest.approx([0, 5e-4, 1e-3, 1e-3])
    cosine = learning_rate_schedule(OptimizerConfig(learning_rate=1e-3, warmup_steps=10,
                                                    cosine_decay_steps=100,
                                                    final_lr_fraction=0.1))
    assert [float(cosine(i)) for i in (10, 60, 110, 500)] == pytest.approx(
        [1e-3, 5.5e-4, 1e-4, 1e-4], rel=1e-5)
    # The optimizer follows the schedule: the first update of a warmup is zero.
    params = {"w": jnp.ones(3)}
    opt = make_optimizer(OptimizerConfig(learning_rate=1e-3, warmup_steps=10))
    updates, _ = opt.update({"w": jnp.ones(3)}, opt.init(params), params)
    assert float(jnp.abs(updates["w"]).max()) == 0.0
    for bad in (dict(warmup_steps=-1), dict(cosine_decay_steps=-5), dict(final_lr_fraction=2.0)):
        with pytest.raises(ConfigError, match=next(iter(bad))):
            validate_train(tiny_train_config(observation=OptimizerConfig(**bad)))
