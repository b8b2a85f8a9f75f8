"""A baseline's seeds in one program (`dstacks_jax.baselines.seeds`): the same parameters, logs
and scores as separate runs within float tolerance, per-seed work directories, resume in lock
step, clear errors for a group that cannot run."""

import json
import os

import jax
import numpy as np
import pytest

from dstacks_jax.baselines.runner import (CHECKPOINT_DIR, prepare_baseline,
                                          restore_method_checkpoint, run_baseline)
from dstacks_jax.baselines.seeds import run_baseline_seeds
from dstacks_jax.checkpoints import CheckpointError
from dstacks_jax.configs import ConfigError

from test_baselines_runner import _cli_flags, _config, _dataset, _dstacks

# Vmapping over seeds batches the GEMMs differently; a few Adam steps stay within this.
ATOL = 1e-5


def _state(config, workdir):
    run = prepare_baseline(config, str(workdir))
    key = jax.random.split(jax.random.PRNGKey(config.seed))[0]
    return restore_method_checkpoint(str(workdir / CHECKPOINT_DIR), run.method, key,
                                     run.resolved)


def _records(workdir):
    return [json.loads(line) for line in (workdir / "metrics.jsonl").read_text().splitlines()]


@pytest.mark.parametrize("method", ["bc", pytest.param("iql", marks=pytest.mark.slow)])
def test_two_seeds_in_one_program_equal_two_separate_runs(tmp_path, method):
    path = _dataset(tmp_path, 4, 2, 2)
    config = _config(method, "maze2d-umaze", path)
    out = run_baseline_seeds(config, str(tmp_path / "group"), [0, 3])
    assert out["step"] == 4 and len(out["evals"]) == 2
    for index, seed in enumerate((0, 3)):
        alone_dir = tmp_path / f"alone{seed}"
        config.seed = seed
        alone = run_baseline(config, str(alone_dir))["eval"]
        group_dir = tmp_path / "group" / f"seed_{seed}"
        # The checkpoint of the group's seed equals the checkpoint of the run alone.
        (step, grouped), (_, separate) = _state(config, group_dir), _state(config, alone_dir)
        assert step == 4
        for a, b in zip(jax.tree_util.tree_leaves(grouped), jax.tree_util.tree_leaves(separate),
                        strict=True):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=ATOL, rtol=0)
        # The same logged losses and the same evaluation episodes.
        ours, theirs = _records(group_dir), _records(alone_dir)
        assert [r["step"] for r in ours] == [r["step"] for r in theirs] == [2, 4]
        for key in (k for k in theirs[0] if k.startswith("train/")):
            np.testing.assert_allclose([r[key] for r in ours], [r[key] for r in theirs],
                                       rtol=1e-4, atol=1e-6)
        report = json.loads((group_dir / "eval.json").read_text())
        assert report == out["evals"][index] and report["seeds_in_rollout"] == 2
        assert report["lengths"] == alone["lengths"]
        np.testing.assert_allclose(report["returns"], alone["returns"], rtol=1e-4, atol=1e-4)
        assert json.loads((group_dir / "config.json").read_text())["seed"] == seed
        for name in ("data.json", "learning_curves.png", "scores.png", "rollouts.png"):
            assert (group_dir / name).exists(), name
    # The seeds really differ (their own init and batch keys).
    states = []
    for seed in (0, 3):
        config.seed = seed
        states.append(_state(config, tmp_path / "group" / f"seed_{seed}")[1])
    first, second = states
    assert not np.allclose(jax.tree_util.tree_leaves(first)[0],
                           jax.tree_util.tree_leaves(second)[0])


def test_a_group_resumes_in_lock_step_and_rejects_seeds_at_different_steps(tmp_path):
    path = _dataset(tmp_path, 4, 2, 2)
    group = tmp_path / "group"
    run_baseline_seeds(_config("bc", "maze2d-umaze", path, steps=2), str(group), [0, 1],
                       evaluate=False)
    run_baseline_seeds(_config("bc", "maze2d-umaze", path, steps=4), str(group), [0, 1],
                       evaluate=False)
    whole = tmp_path / "whole"
    run_baseline_seeds(_config("bc", "maze2d-umaze", path, steps=4), str(whole), [0, 1],
                       evaluate=False)
    config = _config("bc", "maze2d-umaze", path, steps=4)
    for seed in (0, 1):
        config.seed = seed
        resumed, straight = (_state(config, d / f"seed_{seed}") for d in (group, whole))
        assert resumed[0] == straight[0] == 4
        for a, b in zip(jax.tree_util.tree_leaves(resumed[1]),
                        jax.tree_util.tree_leaves(straight[1])):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
        assert [r["step"] for r in _records(group / f"seed_{seed}")] == [2, 4]
    # A third seed without a checkpoint cannot join a group at step 4.
    with pytest.raises(ConfigError, match="different steps"):
        run_baseline_seeds(_config("bc", "maze2d-umaze", path, steps=6), str(group), [0, 1, 2],
                           evaluate=False)
    # Evaluating a group needs every seed's checkpoint.
    with pytest.raises(CheckpointError, match="no checkpoint"):
        run_baseline_seeds(_config("bc", "maze2d-umaze", path), str(tmp_path / "empty"), [0],
                           train=False)


@pytest.mark.slow  # two CLI processes
def test_cli_runs_and_evaluates_a_baseline_seed_group(tmp_path):
    path = _dataset(tmp_path, 4, 2, 2)
    workdir = tmp_path / "work"
    flags = _cli_flags(path, workdir) + ["--config.eval.backend=cpu", "--seeds=0,1"]
    result = _dstacks("run", *flags)
    assert result.returncode == 0, result.stderr[-3000:]
    assert "seed 1 step 4: policy/loss=" in result.stdout
    assert "trained seeds [0, 1] to step 4 in one program" in result.stdout
    first = [json.loads((workdir / f"seed_{s}" / "eval.json").read_text()) for s in (0, 1)]
    again = _dstacks("evaluate", *flags)
    assert again.returncode == 0, again.stderr[-3000:]
    assert again.stdout.count("normalised score") == 2
    for seed, report in zip((0, 1), first):
        evaluated = json.loads((workdir / f"seed_{seed}" / "eval.json").read_text())
        assert evaluated["returns"] == report["returns"]
    bad = _dstacks("run", *flags[:-1], "--seeds=0,0")
    assert bad.returncode == 2 and "lists a seed twice" in bad.stderr
    assert not os.path.exists(workdir / "seed_2")


@pytest.mark.slow  # two U-Net methods, a compiled vmapped step and a swept rollout each
@pytest.mark.parametrize("name", ["dd", "diffuser"])
def test_diffusion_methods_train_and_evaluate_as_a_seed_group(name):
    """The vmapped step and the swept rollout of the diffusion baselines (the costliest to
    evaluate, so the ones a seed group helps most) give each seed what it gets alone."""
    from dstacks_jax import envs
    from dstacks_jax.baselines import decision_diffuser as dd
    from dstacks_jax.baselines import diffuser as df
    from dstacks_jax.baselines.seeds import swept_policy
    from dstacks_jax.envs.evaluate import make_sweep_evaluate
    from dstacks_jax.train import stack_seed_states

    from test_baselines_diffusion import TINY_DD, TINY_DIFFUSER, _locomotion_data

    build = {"dd": lambda: dd.make_decision_diffuser(TINY_DD, _locomotion_data()),
             "diffuser": lambda: df.make_diffuser(TINY_DIFFUSER, _locomotion_data())}[name]
    method = build()
    keys = [jax.random.PRNGKey(s) for s in (0, 1)]
    alone = [method.init(k) for k in keys]
    stacked = stack_seed_states(alone)
    train_keys = jax.numpy.stack([jax.random.fold_in(k, 7) for k in keys])
    stacked, _ = jax.jit(jax.vmap(method.train_steps))(stacked, train_keys)
    alone = [method.train_steps(s, k)[0] for s, k in zip(alone, train_keys)]
    for index, state in enumerate(alone):
        for a, b in zip(jax.tree_util.tree_leaves(state),
                        jax.tree_util.tree_leaves(jax.tree.map(lambda x: x[index], stacked)),
                        strict=True):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=ATOL, rtol=0)
    env, key = envs.make("hopper"), jax.random.PRNGKey(3)
    swept = make_sweep_evaluate(swept_policy(method), env, 2, 0, max_steps=3, backend="cpu")
    results = swept(key, stacked)
    for state, result in zip(alone, results, strict=True):
        single = envs.evaluate(method.policy(state), env, 2, key, max_steps=3, backend="cpu")
        np.testing.assert_allclose(result.returns, single.returns, rtol=1e-4, atol=1e-4)
    assert not np.allclose(results[0].returns, results[1].returns)
