"""Several training seeds in one jitted program: the same numbers as separate runs, per-seed work
directories, resume per seed group, rejected combinations."""

import copy
import dataclasses
import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dstacks_jax import checkpoints
from dstacks_jax.configs import ConfigError
from dstacks_jax.loop import fit, fit_seeds
from dstacks_jax.stack import DecisionStack
from dstacks_jax.testing import tiny_dataset, tiny_stack_config, tiny_train_config
from dstacks_jax.train import (TrainingError, check_finite_seeds, init_seed_states,
                               init_train_state, make_train_step, seed_state)

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
FAST = ("transformer", "mlp", "mlp")
# Vmapping over seeds batches the GEMMs differently; four Adam steps keep the runs within this
# absolute tolerance (float32 parameters of order 0.1-1).
ATOL = 1e-5


def _setup(**train_overrides):
    cfg = tiny_stack_config(*FAST)
    dataset = tiny_dataset(cfg)
    # adam_eps raised as in the fused-vs-separate test: zero-gradient parameters would otherwise
    # turn float noise into +-lr updates.
    train = tiny_train_config(adam_eps=1e-3, **train_overrides)
    return DecisionStack(cfg, dataset.normalizers), dataset, train


def _assert_close(a, b, atol=ATOL):
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b), strict=True):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), atol=atol, rtol=0)


def _keys(seeds):
    return jnp.stack([jax.random.PRNGKey(s) for s in seeds])


def test_seed_stacked_init_equals_per_seed_init():
    stack, _, cfg = _setup()
    states = init_seed_states(stack, cfg, _keys([0, 5]))
    for index, seed in enumerate([0, 5]):
        _assert_close(seed_state(states, index), init_train_state(stack, cfg,
                                                                  jax.random.PRNGKey(seed)), 0.0)


@pytest.mark.slow
def test_two_seeds_in_one_program_equal_two_separate_runs_and_resume_per_group(tmp_path):
    """One program for seeds 0 and 1 = the two runs alone (params, checkpoints, logged losses);
    a group interrupted between its seeds' saves resumes from the last step all of them hold."""
    stack, dataset, cfg = _setup(steps=4, log_every=2, checkpoint_every=2)
    dirs = [str(tmp_path / "group" / f"seed_{s}") for s in (0, 1)]
    group = fit_seeds(stack, cfg, dataset, _keys([0, 1]), dirs, seeds=[0, 1])
    assert group.step.shape == (2,) and int(group.step[0]) == 4
    alone = {}
    for index, seed in enumerate((0, 1)):
        alone[seed] = fit(stack, cfg, dataset, jax.random.PRNGKey(seed),
                          str(tmp_path / f"alone{seed}"))
        _assert_close(seed_state(group, index), alone[seed])
        # Each seed's directory holds its own checkpoint and metrics, as a separate run's does.
        _, restored, _, meta = checkpoints.load_checkpoint(os.path.join(dirs[index],
                                                                        "checkpoints"))
        assert meta["step"] == 4
        _assert_close(restored, alone[seed])
        records = [json.loads(line) for line in open(os.path.join(dirs[index], "metrics.jsonl"))]
        separate = [json.loads(line) for line in
                    open(tmp_path / f"alone{seed}" / "metrics.jsonl")]
        assert [r["step"] for r in records] == [2, 4]
        np.testing.assert_allclose([r["train/action/loss"] for r in records],
                                   [r["train/action/loss"] for r in separate], rtol=1e-4)
        assert os.path.isdir(os.path.join(dirs[index], "tensorboard"))
    # The two seeds really differ (their own init and batch keys).
    assert not np.allclose(np.asarray(jax.tree_util.tree_leaves(seed_state(group, 0).modules)[0]),
                           np.asarray(jax.tree_util.tree_leaves(seed_state(group, 1).modules)[0]))

    # Resume: the group trained to step 2, then seed 0 alone got one checkpoint further (as
    # when the process stops between the seeds' saves at step 4).
    resumed_dirs = [str(tmp_path / "resumed" / f"seed_{s}") for s in (0, 1)]
    fit_seeds(stack, dataclasses.replace(cfg, steps=2), dataset, _keys([0, 1]), resumed_dirs)
    fit(stack, cfg, dataset, jax.random.PRNGKey(0), resumed_dirs[0])
    resumed = fit_seeds(stack, cfg, dataset, _keys([7, 8]), resumed_dirs)  # keys unused on resume
    _assert_close(resumed, group)
    steps = [json.loads(line)["step"]
             for line in open(os.path.join(resumed_dirs[0], "metrics.jsonl"))]
    assert steps == [2, 4]


def test_seed_group_refuses_mixed_or_unsupported_groups(tmp_path, key):
    stack, dataset, cfg = _setup(steps=2, log_every=2, checkpoint_every=2)
    checkpoints.save_checkpoint(str(tmp_path / "a" / "checkpoints"),
                                init_train_state(stack, cfg, key), stack, cfg)
    with pytest.raises(TrainingError, match="holds no checkpoint while other seeds"):
        fit_seeds(stack, cfg, dataset, _keys([0, 1]), [str(tmp_path / "a"), str(tmp_path / "b")])
    with pytest.raises(ConfigError, match="parallelism='data'"):
        fit_seeds(stack, dataclasses.replace(cfg, parallelism="modules"), dataset,
                  _keys([0, 1]), [str(tmp_path / "c"), str(tmp_path / "d")])
    with pytest.raises(ConfigError, match="parallelism='data'"):
        make_train_step(stack, dataclasses.replace(cfg, parallelism="modules"), over_seeds=True)
    with pytest.raises(ValueError, match="one distinct work directory per key"):
        fit_seeds(stack, cfg, dataset, _keys([0, 1]), [str(tmp_path / "e")] * 2)


def test_a_group_stopped_during_its_first_save_starts_again(tmp_path):
    """Seed 0 saved the group's first checkpoint (step 2 of 4), seed 1 had not when the process
    stopped: the group restarts from step 0 and trains as a fresh group does. A seed whose
    checkpoint is not the group's first is refused, not deleted."""
    stack, dataset, cfg = _setup(steps=4, log_every=2, checkpoint_every=2)
    fresh_dirs = [str(tmp_path / "fresh" / f"seed_{s}") for s in (0, 1)]
    fresh = fit_seeds(stack, cfg, dataset, _keys([0, 1]), fresh_dirs)
    dirs = [str(tmp_path / "cut" / f"seed_{s}") for s in (0, 1)]
    fit(stack, dataclasses.replace(cfg, steps=2), dataset, jax.random.PRNGKey(0), dirs[0])
    with pytest.warns(UserWarning, match="1 of 2 seeds stopped before their first checkpoint"):
        restarted = fit_seeds(stack, cfg, dataset, _keys([0, 1]), dirs)
    _assert_close(restarted, fresh)
    for directory in dirs:
        assert checkpoints.latest_step(os.path.join(directory, "checkpoints")) == 4
        steps = [json.loads(line)["step"]
                 for line in open(os.path.join(directory, "metrics.jsonl"))]
        assert steps == [2, 4]
    # A seed at a later step than the first save trained in another run: kept, and refused.
    later = [str(tmp_path / "later" / f"seed_{s}") for s in (0, 1)]
    fit(stack, cfg, dataset, jax.random.PRNGKey(0), later[0])  # at step 4
    with pytest.raises(TrainingError, match="holds no checkpoint while other seeds"):
        fit_seeds(stack, dataclasses.replace(cfg, steps=6), dataset, _keys([0, 1]), later)
    assert checkpoints.latest_step(os.path.join(later[0], "checkpoints")) == 4


def test_a_diverging_seed_is_named(tmp_path):
    stack, dataset, cfg = _setup()
    poisoned = dataset.replace(rewards=dataset.rewards.at[:].set(jnp.nan))
    states, _ = make_train_step(stack, cfg, over_seeds=True)(
        init_seed_states(stack, cfg, _keys([3, 4])), poisoned)
    with pytest.raises(TrainingError, match=r"seed 3: module 'reward' .* at step 0"):
        check_finite_seeds(states, [3, 4])


def test_seeds_evaluate_in_one_rollout_like_separate_evaluations():
    """Three seeds' (here linear, noisy) policies in one rollout (`make_sweep_evaluate` over
    their stacked parameters, as the seed groups evaluate): each seed's returns, scores and
    trajectories equal its own evaluation on the same evaluation key."""
    from dstacks_jax.envs import ParamPolicy, make, make_evaluate, make_sweep_evaluate

    def act(w, state, obs, goal, key, previous_reward):
        noise = 0.1 * jax.random.normal(key, (2,))
        return jnp.tanh(w @ jnp.concatenate([obs, goal]) + noise), state + previous_reward

    policy = ParamPolicy(init=lambda w, obs, goal, key: jnp.zeros(()), act=act)
    weights = jax.random.normal(jax.random.PRNGKey(1), (3, 2, 6))
    env = make("maze2d-umaze", reward="dense")
    key = jax.random.PRNGKey(1000)
    together = make_sweep_evaluate(policy, env, 4, 0, max_steps=30, backend="cpu",
                                   return_trajectories=True)(key, weights)
    assert len(together) == 3
    alone_fn = make_evaluate(policy, env, 4, max_steps=30, backend="cpu",
                             return_trajectories=True)
    for s in range(3):
        alone = alone_fn(key, weights[s])
        np.testing.assert_allclose(together[s].returns, alone.returns, rtol=1e-5)
        np.testing.assert_allclose(together[s].scores, alone.scores, rtol=1e-5, atol=1e-4)
        np.testing.assert_array_equal(together[s].lengths, alone.lengths)
        np.testing.assert_allclose(np.asarray(together[s].trajectories.observations),
                                   np.asarray(alone.trajectories.observations), atol=1e-5)
    assert not np.allclose(together[0].returns, together[1].returns)



def _tiny_quickstart(data_dir):
    """The quickstart at test_cli's tiny sizes, its dataset (3,000 steps) generated in data_dir."""
    from dstacks_jax.experiment.spec import load_experiment_config

    config = load_experiment_config(os.path.join(ROOT, "experiments", "quickstart.py"))
    config.data.num_steps, config.data.data_dir = 3000, str(data_dir)
    config.train.update(dict(steps=4, batch_size=4, log_every=2, checkpoint_every=2,
                             steps_per_call=2))
    config.stack.update(dict(obs_horizon=24, context_history=3, context_future=3))
    config.stack.observation.unet.update(dict(dim=8, dim_mults=(1, 2)))
    config.stack.observation.diffusion.update(dict(num_steps=3, ddim_steps=2))
    config.stack.reward.transformer.hidden = 16
    config.stack.action.transformer.hidden = 16
    config.eval.update(dict(num_episodes=3, max_steps=6))
    # As in the other equivalence tests: with eps 1e-8, parameters whose gradient is zero in
    # exact arithmetic turn float noise (which vmapping changes) into +-lr Adam updates.
    for role in ("observation", "reward", "action"):
        config.train[role].adam_eps = 1e-3
    return config


@pytest.mark.slow
def test_a_seed_group_trains_and_evaluates_like_separate_runs(tmp_path):
    """dstacks run --seeds 0,1 (library level): per-seed work dirs whose parameters and
    evaluation scores equal runs of seed 0 and seed 1 alone (params within ATOL, returns within
    1e-4 relative: the rollout vmaps each seed's policy over its episodes as the single run
    does, with one more batch axis)."""
    from dstacks_jax.checkpoints import stack_params
    from dstacks_jax.experiment.evaluation import evaluate_stack
    from dstacks_jax.experiment.seeds import evaluate_stack_seeds, train_experiment_seeds
    from dstacks_jax.experiment.spec import parse_experiment
    from dstacks_jax.experiment.training import train_experiment

    config = _tiny_quickstart(tmp_path / "data")
    experiment, _ = parse_experiment(config)
    stack, group, dirs = train_experiment_seeds(config, str(tmp_path / "group"), [0, 1])
    assert dirs == [str(tmp_path / "group" / "seed_0"), str(tmp_path / "group" / "seed_1")]
    reports = evaluate_stack_seeds(stack, stack_params(group), experiment, [0, 1], dirs, 4)
    for index, seed in enumerate((0, 1)):
        saved = json.loads(open(os.path.join(dirs[index], "config.json")).read())
        assert saved["seed"] == seed
        alone_config = copy.deepcopy(config)
        alone_config.seed = seed
        alone_dir = str(tmp_path / f"alone{seed}")
        alone_stack, alone = train_experiment(alone_config, alone_dir)
        _assert_close(seed_state(group, index), alone)
        alone_report = evaluate_stack(alone_stack, stack_params(alone),
                                      parse_experiment(alone_config)[0], alone_dir, 4)
        written = json.loads(open(os.path.join(dirs[index], "eval.json")).read())
        assert written["seed"] == seed and written["num_episodes"] == 3
        assert written["versions"]["jax"] == jax.__version__
        np.testing.assert_allclose(written["returns"], alone_report["returns"], rtol=1e-4,
                                   atol=1e-4)
        np.testing.assert_allclose(written["scores"], alone_report["scores"], rtol=1e-4,
                                   atol=1e-3)
        assert reports[index]["score_mean"] == pytest.approx(written["score_mean"])
        for name in ("metrics.jsonl", "learning_curves.png", "scores.png", "rollouts.png"):
            assert os.path.exists(os.path.join(dirs[index], name)), name
        # Each seed and the run alone record the same data file.
        group_data = json.loads(open(os.path.join(dirs[index], "data.json")).read())
        assert group_data == json.loads(open(os.path.join(alone_dir, "data.json")).read())
        assert len(group_data["sha256"]) == 64


def test_seeds_flag_errors_exit_with_code_2(tmp_path):
    import subprocess
    import sys

    def dstacks(*args):
        return subprocess.run([sys.executable, "-m", "dstacks_jax.cli", *args,
                               f"--config={os.path.join(ROOT, 'experiments', 'quickstart.py')}",
                               f"--workdir={tmp_path}"], capture_output=True, text=True,
                              cwd=ROOT, timeout=300)

    bad = dstacks("train", "--seeds=0,x")
    assert bad.returncode == 2 and "--seeds: expected comma-separated integers" in bad.stderr
    twice = dstacks("train", "--seeds=1,1")
    assert twice.returncode == 2 and "lists a seed twice" in twice.stderr
    mixed = dstacks("evaluate", "--seeds=0,1", f"--action_checkpoint={tmp_path}")
    assert mixed.returncode == 2 and "cannot be combined" in mixed.stderr
