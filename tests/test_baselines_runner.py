"""Every baseline method trains and evaluates through the runner on tiny data; resume is exact;
a changed configuration in a work directory fails clearly."""

import dataclasses
import json
import os

import jax
import numpy as np
import pytest

from dstacks_jax.baselines.runner import (CHECKPOINT_DIR, prepare_baseline,
                                          restore_method_checkpoint, run_baseline)
from dstacks_jax.configs import ConfigError
from dstacks_jax.data.hdf5 import write_d4rl_hdf5
from dstacks_jax.experiment.spec import load_experiment_config
from dstacks_jax.monitoring import read_scalars
from dstacks_jax.testing import synthetic_episodes

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BASELINES = os.path.join(ROOT, "experiments", "baselines.py")

# Tiny networks of each method (the smoke budget is still too large for a test).
TINY = {
    "bc": dict(hidden_sizes=(8,), batch_size=8),
    "dt": dict(hidden=8, num_layers=1, context_length=3, batch_size=4, warmup_steps=2),
    "iql": dict(hidden_sizes=(8,), batch_size=8),
    "cql": dict(hidden_sizes=(8,), batch_size=8, num_sampled_actions=2),
}


def _dataset(tmp_path, obs_dim: int, act_dim: int, goal_dim: int = 0) -> str:
    path = tmp_path / f"data_{obs_dim}.hdf5"
    if not path.exists():
        write_d4rl_hdf5(path, synthetic_episodes(num_episodes=5, length=12, obs_dim=obs_dim,
                                                 act_dim=act_dim, goal_dim=goal_dim))
    return str(path)


def _config(method: str, dataset: str, path: str, steps: int = 4, **overrides):
    config = load_experiment_config(f"{BASELINES}:{method},{dataset},budget=smoke")
    config.data.path = path
    config.train.steps, config.train.log_every, config.train.checkpoint_every = steps, 2, 2
    config.method_config.steps_per_call = 2
    for name, value in {**TINY[method], **overrides}.items():
        setattr(config.method_config, name, value)
    config.eval.num_episodes, config.eval.max_steps, config.eval.backend = 2, 4, "cpu"
    return config


# One compiled train step and one compiled rollout each; DT and CQL compile the longest.
@pytest.mark.parametrize("method", ["bc", "iql", pytest.param("dt", marks=pytest.mark.slow),
                                    pytest.param("cql", marks=pytest.mark.slow)])
def test_method_trains_and_evaluates_on_maze2d(tmp_path, method):
    workdir = tmp_path / "work"
    out = run_baseline(_config(method, "maze2d-umaze", _dataset(tmp_path, 4, 2, 2)), str(workdir))
    assert out["step"] == 4
    report = json.loads((workdir / "eval.json").read_text())
    assert report["method"] == method and report["lengths"] == [4, 4]
    assert np.all(np.isfinite(report["scores"]))
    records = [json.loads(line) for line in (workdir / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in records] == [2, 4]
    assert any(k.startswith("train/") and k.endswith("/loss") for k in records[0])
    for name in ("config.json", "learning_curves.png", "scores.png", "rollouts.png"):
        assert (workdir / name).exists(), name
    scalars = read_scalars(str(workdir / "tensorboard"))
    assert [s for s, _ in scalars[next(k for k in records[0] if k.endswith("/loss"))]] == [2, 4]
    assert scalars["eval/score_mean"] == [(4, pytest.approx(report["score_mean"], rel=1e-6))]


@pytest.mark.slow
def test_pomdp_locomotion_run_occludes_the_data(tmp_path):
    config = _config("dt", "hopper-medium", _dataset(tmp_path, 11, 3))
    config.env.pomdp = "last2_velocity"
    run = prepare_baseline(config, str(tmp_path / "work"))
    assert run.data.train.obs_dim == 9 and run.data.goal_kind == "return"
    out = run_baseline(config, str(tmp_path / "work"))
    assert out["eval"]["lengths"] == [4, 4] and out["eval"]["env"] == "hopper"


@pytest.mark.slow
def test_resume_continues_exactly_and_a_changed_config_fails(tmp_path):
    path = _dataset(tmp_path, 4, 2, 2)
    whole, split = tmp_path / "whole", tmp_path / "split"
    run_baseline(_config("iql", "maze2d-umaze", path, steps=6), str(whole), evaluate=False)
    run_baseline(_config("iql", "maze2d-umaze", path, steps=2), str(split), evaluate=False)
    run_baseline(_config("iql", "maze2d-umaze", path, steps=6), str(split), evaluate=False)
    run = prepare_baseline(_config("iql", "maze2d-umaze", path, steps=6), str(whole))
    key = jax.random.split(jax.random.PRNGKey(0))[0]
    states = [restore_method_checkpoint(str(d / CHECKPOINT_DIR), run.method, key, run.resolved)
              for d in (whole, split)]
    assert states[0][0] == states[1][0] == 6
    leaves = [jax.tree_util.tree_leaves(state) for _, state in states]
    for a, b in zip(*leaves):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    lines = (split / "metrics.jsonl").read_text().splitlines()
    steps = [json.loads(line)["step"] for line in lines]
    assert steps == [2, 4, 6]
    with pytest.raises(ConfigError, match="different configuration.*method_config"):
        run_baseline(_config("iql", "maze2d-umaze", path, steps=8, expectile=0.8), str(split),
                     evaluate=False)


def _dstacks(*args, cwd=ROOT):
    import subprocess
    import sys

    env = {**os.environ, "XLA_FLAGS": "--xla_backend_optimization_level=0"}
    return subprocess.run([sys.executable, "-m", "dstacks_jax.cli", *args], capture_output=True,
                          text=True, env=env, timeout=900, cwd=cwd)


def _cli_flags(path: str, workdir) -> list[str]:
    """A tiny BC run on the synthetic Maze2D file: 4 steps, 2 episodes of 3 steps."""
    return [f"--config={BASELINES}:bc,maze2d-umaze,budget=smoke", f"--workdir={workdir}",
            f"--config.data.path={path}", "--config.train.steps=4", "--config.train.log_every=2",
            "--config.train.checkpoint_every=2", "--config.method_config.steps_per_call=2",
            "--config.method_config.hidden_sizes=(8,)", "--config.eval.num_episodes=2",
            "--config.eval.max_steps=3", "--noprogress"]


@pytest.mark.slow  # four CLI processes
def test_cli_runs_a_baseline_and_reports_unregistered_methods(tmp_path):
    path = _dataset(tmp_path, 4, 2, 2)
    workdir = tmp_path / "work"
    flags = _cli_flags(path, workdir)
    result = _dstacks("run", *flags)
    assert result.returncode == 0, result.stderr[-3000:]
    assert "step 4: policy/loss=" in result.stdout and "bc on maze2d-umaze" in result.stdout
    assert json.loads((workdir / "eval.json").read_text())["lengths"] == [3, 3]
    again = _dstacks("evaluate", *flags)  # the checkpoint, evaluated again: the same returns
    assert again.returncode == 0, again.stderr[-3000:]
    assert "normalised score" in again.stdout
    changed = _dstacks("train", *flags, "--config.method_config.learning_rate=0.1")
    assert changed.returncode == 2 and "different configuration" in changed.stderr
    missing = _dstacks("run", f"--config={BASELINES}:nosuch,hopper-medium", f"--workdir={workdir}")
    assert missing.returncode == 2, missing.stderr[-2000:]
    assert "method 'nosuch' is not registered" in missing.stderr


def test_every_baseline_argument_parses_with_its_paper_recipe():
    from dstacks_jax.baselines.runner import parse_baseline

    datasets = [f"{e}-{d}" for e in ("hopper", "walker2d", "halfcheetah")
                for d in ("medium", "medium-replay", "medium-expert")]
    mazes = [f"maze2d-{m}" for m in ("umaze", "medium", "large")]
    for method in ("bc", "dt", "iql", "cql"):
        for arg in ([f"{method},{d}" for d in datasets + mazes]
                    + [f"{method},{d},pomdp=true" for d in datasets]
                    + [f"{method},hopper-medium,budget=0.01", f"{method},maze2d-large,budget=smoke",
                       f"{method},maze2d-large,budget=cpu", f"{method},hopper-medium,budget=cpu"]):
            experiment, spec, cfg = parse_baseline(load_experiment_config(f"{BASELINES}:{arg}"))
            assert experiment.method == spec.name == method
            assert experiment.train.steps % cfg.steps_per_call == 0
    # Each paper's numbers reach the config (recipes.py).
    iql = parse_baseline(load_experiment_config(f"{BASELINES}:iql,hopper-medium"))[2]
    assert (iql.expectile, iql.temperature, iql.hidden_sizes) == (0.7, 3.0, (256, 256))
    assert iql.decay_steps == 1_000_000
    iql_maze = parse_baseline(load_experiment_config(f"{BASELINES}:iql,maze2d-umaze"))[2]
    assert (iql_maze.expectile, iql_maze.goal_source) == (0.9, "hindsight")
    cql = parse_baseline(load_experiment_config(f"{BASELINES}:cql,walker2d-medium"))[2]
    assert (cql.min_q_weight, cql.num_sampled_actions, cql.hidden_sizes) == (5.0, 10,
                                                                            (256, 256, 256))
    dt = parse_baseline(load_experiment_config(f"{BASELINES}:dt,halfcheetah-medium,pomdp=true"))
    assert dt[0].env.pomdp == "last2_velocity" and dt[2].context_length == 20
    assert dt[0].train.steps == 100_000 and dt[0].data.normalizer == "gaussian"
    with pytest.raises(ValueError, match="dataset"):
        load_experiment_config(f"{BASELINES}:bc,hopper-expert")


STACK_EXPERIMENTS = {"maze2d-medium": ("maze2d.py", "medium"),
                     "hopper-medium": ("locomotion.py", "hopper-medium")}
ALL_METHODS = ("bc", "dt", "iql", "cql", "dd", "diffuser")


def _optimizer_fields(cfg) -> list[str]:
    return [f.name for f in dataclasses.fields(cfg) if f.name.endswith("_optimizer")]


@pytest.mark.parametrize("budget", ["cpu", "gpu"])
@pytest.mark.parametrize("dataset", sorted(STACK_EXPERIMENTS))
def test_table_budget_is_the_stack_cells_training_budget(dataset, budget):
    """budget=cpu (gpu) trains every method as long as the stack's budget=cpu (gpu) cell of the
    dataset, on
    the same data (the same generated Maze2D file), with the same evaluation; dd and diffuser
    also take its U-Net, levels, plan horizon and short-run optimiser; the cheap methods keep
    their papers' networks."""
    from dstacks_jax.baselines.runner import parse_baseline

    name, arg = STACK_EXPERIMENTS[dataset]
    stack = load_experiment_config(f"{os.path.join(ROOT, 'experiments', name)}:{arg},"
                                   f"budget={budget}")
    stack_obs, stack_opt = stack.stack.observation, stack.train.observation
    if dataset == "maze2d-medium":  # the stack cell's numbers (experiments/maze2d.py)
        assert (stack.train.steps, stack.data.num_steps, stack.stack.obs_horizon) == (
            {"cpu": 1000, "gpu": 4000}[budget], 200_000, 192)
    stack_data = {k: v for k, v in stack.data.to_dict().items() if k != "normalizer"}
    for method in ALL_METHODS:
        config = load_experiment_config(f"{BASELINES}:{method},{dataset},budget={budget}")
        experiment, _, cfg = parse_baseline(config)
        assert experiment.train.steps == stack.train.steps, method
        data = {k: v for k, v in config.data.to_dict().items() if k != "normalizer"}
        assert data == stack_data, method
        assert experiment.eval.num_episodes == stack.eval.num_episodes == 15
        assert experiment.env.name == stack.env.name
        paper = parse_baseline(load_experiment_config(f"{BASELINES}:{method},{dataset}"))[2]
        if method in ("dd", "diffuser"):
            assert cfg.horizon == stack.stack.obs_horizon, method
            assert (cfg.unet.dim, tuple(cfg.unet.dim_mults), cfg.unet.kernel_size) == (
                stack_obs.unet.dim, tuple(stack_obs.unet.dim_mults), stack_obs.unet.kernel_size)
            assert cfg.diffusion.num_steps == stack_obs.diffusion.num_steps == 20
            # The method's own objective stays: DD predicts the noise, Diffuser x0.
            assert cfg.diffusion.predict_epsilon == paper.diffusion.predict_epsilon
            for field in _optimizer_fields(cfg):
                opt = getattr(cfg, field)
                assert (opt.learning_rate, opt.ema_decay, opt.ema_every, opt.ema_start) == (
                    stack_opt.learning_rate, stack_opt.ema_decay, stack_opt.ema_every,
                    stack_opt.ema_start), (method, field)
        else:
            network = ("hidden", "num_layers", "context_length") if method == "dt" else (
                "hidden_sizes",)
            assert [getattr(cfg, f) for f in network] == [getattr(paper, f) for f in network]
    dt = parse_baseline(load_experiment_config(f"{BASELINES}:dt,{dataset},budget={budget}"))[2]
    assert dt.warmup_steps == stack.train.steps // 10  # the paper's 10k of 1e5 steps


def test_smoke_budget_keeps_the_pipeline_check_and_bad_budgets_fail():
    from dstacks_jax.baselines import recipes
    from dstacks_jax.baselines.runner import parse_baseline

    for method in ALL_METHODS:
        config = load_experiment_config(f"{BASELINES}:{method},maze2d-medium,budget=smoke")
        experiment, _, cfg = parse_baseline(config)
        assert experiment.train.steps == recipes.SMOKE_TRAIN_STEPS[method] <= 2_000
        assert experiment.data.num_steps == recipes.SMOKE_MAZE2D_DATASET_STEPS == 100_000
        if method in ("dd", "diffuser"):
            assert cfg.horizon == 16 and cfg.unet.dim <= 32
        elif method == "dt":
            assert (cfg.hidden, cfg.num_layers) == (32, 1)
        else:
            assert tuple(cfg.hidden_sizes) == (64, 64)
    for budget in ("tpu", "0", "-1", "paper"):
        with pytest.raises(ValueError, match=r"budget: expected smoke / cpu / gpu or a number > 0"):
            load_experiment_config(f"{BASELINES}:bc,maze2d-umaze,budget={budget}")
