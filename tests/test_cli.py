"""`dstacks` end to end on the quickstart with tiny overrides; user errors exit with code 2."""

import json
import os
import re
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dstacks_jax.configs import ConfigError, EnvConfig, ExperimentConfig
from dstacks_jax.experiment.datasets import occlude_for_env
from dstacks_jax.monitoring import read_scalars
from dstacks_jax.testing import synthetic_episodes

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
QUICKSTART = os.path.join(ROOT, "experiments", "quickstart.py")
TINY = [
    "--config.data.num_steps=3000", "--config.train.steps=4", "--config.train.batch_size=4",
    "--config.train.log_every=2", "--config.train.checkpoint_every=2",
    "--config.train.steps_per_call=2", "--config.stack.obs_horizon=24",
    "--config.stack.context_history=3", "--config.stack.context_future=3",
    "--config.stack.observation.unet.dim=8", "--config.stack.observation.unet.dim_mults=(1,2)",
    "--config.stack.observation.diffusion.num_steps=3",
    "--config.stack.observation.diffusion.ddim_steps=2",
    "--config.stack.reward.transformer.hidden=16", "--config.stack.action.transformer.hidden=16",
    "--config.eval.num_episodes=3", "--config.eval.max_steps=6",
]


def _dstacks(*args, data_dir):
    env = {**os.environ, "DSTACKS_DATA": str(data_dir)}
    env["XLA_FLAGS"] = "--xla_backend_optimization_level=0"
    return subprocess.run([sys.executable, "-m", "dstacks_jax.cli", *args], capture_output=True,
                          text=True, env=env, timeout=900, cwd=ROOT)


def _logged_steps(workdir) -> list[int]:
    lines = (workdir / "metrics.jsonl").read_text().splitlines()
    return [json.loads(line)["step"] for line in lines]


def _assert_tensorboard_has_train_losses(workdir, steps: list[int]) -> None:
    records = [json.loads(line) for line in (workdir / "metrics.jsonl").read_text().splitlines()]
    scalars = read_scalars(str(workdir / "tensorboard"))
    for role in ("observation", "reward", "action"):
        tag = f"train/{role}/loss"
        assert [s for s, _ in scalars[tag]] == steps, tag
        np.testing.assert_allclose([v for _, v in scalars[tag]], [r[tag] for r in records],
                                   rtol=1e-6)


@pytest.mark.slow
def test_run_writes_every_output_and_resumes(tmp_path):
    workdir = tmp_path / "work"
    result = _dstacks("run", f"--config={QUICKSTART}", f"--workdir={workdir}", *TINY,
                      data_dir=tmp_path / "data")
    assert result.returncode == 0, result.stderr[-3000:]
    for name in ("config.json", "metrics.jsonl", "eval.json", "scores.png", "rollouts.png"):
        assert (workdir / name).exists(), name
    report = json.loads((workdir / "eval.json").read_text())
    scores = np.asarray(report["scores"])
    assert scores.shape == (3,) and np.all(np.isfinite(scores))
    assert report["lengths"] == [6, 6, 6] and report["step"] == 4
    steps = _logged_steps(workdir)
    assert steps == [2, 4]
    _assert_tensorboard_has_train_losses(workdir, [2, 4])
    assert (workdir / "learning_curves.png").exists()
    assert read_scalars(str(workdir / "tensorboard"))["eval/score_mean"] == [
        (4, pytest.approx(report["score_mean"], rel=1e-6))]
    # progress on by default (plain lines: not a TTY)
    assert re.search(r"train: 100%.* 4/4", result.stderr) and "\r" not in result.stderr
    # A second run with more steps resumes from step 4 instead of starting over.
    again = _dstacks("train", f"--config={QUICKSTART}", f"--workdir={workdir}", *TINY,
                     "--config.train.steps=6", "--noprogress", data_dir=tmp_path / "data")
    assert again.returncode == 0, again.stderr[-3000:]
    steps = _logged_steps(workdir)
    assert steps == [2, 4, 6]
    _assert_tensorboard_has_train_losses(workdir, [2, 4, 6])  # a new file, no step twice
    assert "train:" not in again.stderr and "step 6:" in again.stdout
    # A stack assembled from module checkpoints (here all three from the same run) evaluates.
    checkpoints = workdir / "checkpoints"
    combined = _dstacks("evaluate", f"--config={QUICKSTART}", f"--workdir={tmp_path / 'mix'}",
                        *TINY, *(f"--{role}_checkpoint={checkpoints}"
                                 for role in ("observation", "reward", "action")),
                        data_dir=tmp_path / "data")
    assert combined.returncode == 0, combined.stderr[-3000:]
    mixed = json.loads((tmp_path / "mix" / "eval.json").read_text())
    assert len(mixed["scores"]) == 3
    # The assembled stack's record: its modules' checkpoints and its resolved config.
    assert mixed["module_checkpoints"] == {role: "../work/checkpoints"
                                           for role in ("observation", "reward", "action")}
    trained = json.loads((workdir / "config.json").read_text())
    assert json.loads((tmp_path / "mix" / "config.json").read_text())["stack"] == trained["stack"]
    # Evaluation takes planner settings from the config and says so; a trained shape it cannot
    # change stays the checkpoint's, and it says that too.
    tried = _dstacks("evaluate", f"--config={QUICKSTART}", f"--workdir={workdir}", *TINY,
                     "--config.stack.goal_hold_radius=0.0",
                     "--config.stack.observation.unet.dim=16", "--noprogress",
                     data_dir=tmp_path / "data")
    assert tried.returncode == 0, tried.stderr[-3000:]
    assert "planner setting from the config: stack.goal_hold_radius: 0.5 -> 0.0" in tried.stderr
    assert "the checkpoint's stack.observation.unet.dim=8 (the config says 16)" in tried.stderr
    evaluated = json.loads((workdir / "eval.json").read_text())
    assert evaluated["planner"]["goal_hold_radius"] == 0.0  # what the rollout used


def test_config_typo_and_missing_dataset_exit_with_code_2(tmp_path):
    typo = _dstacks("train", f"--config={QUICKSTART}", "--config.train.stepz=1",
                    data_dir=tmp_path)
    assert typo.returncode == 2
    assert 'Did you mean "steps"' in typo.stderr
    missing = _dstacks("train", f"--config={QUICKSTART}", "--config.data.path=/no/such.hdf5",
                       f"--workdir={tmp_path / 'w'}", data_dir=tmp_path)
    assert missing.returncode == 2
    assert "data.path='/no/such.hdf5' does not exist" in missing.stderr


def test_pomdp_experiments_occlude_the_dataset_like_the_env():
    episodes = synthetic_episodes(obs_dim=11, act_dim=3)
    experiment = ExperimentConfig(env=EnvConfig(name="hopper", pomdp="last2_velocity"))
    occluded = occlude_for_env(episodes, experiment)
    # Hopper: 5 positions then 6 velocities; the last two velocity dims (9, 10) are hidden.
    np.testing.assert_array_equal(occluded.observations, episodes.observations[:, :9])
    assert occluded.metadata["occluded_dims"] == [9, 10]
    assert occlude_for_env(occluded, experiment) is occluded
    with pytest.raises(ConfigError, match="has 7 observation dims"):
        occlude_for_env(synthetic_episodes(obs_dim=7, act_dim=3), experiment)


def test_compositional_experiments_map_dataset_forces_to_transformed_actions():
    from dstacks_jax.envs import make
    from dstacks_jax.experiment.datasets import transform_actions_for_env

    episodes = synthetic_episodes(obs_dim=4, act_dim=2, goal_dim=2)
    experiment = ExperimentConfig(env=EnvConfig(name="maze2d-umaze", action_transform="rotate30"))
    mapped = transform_actions_for_env(episodes, experiment)
    env = make("maze2d-umaze", action_transform="rotate30")
    # Executing the mapped actions in the rotated env applies the dataset's original forces.
    forces = np.asarray(jax.vmap(env.transform_action)(jnp.asarray(mapped.actions)))
    np.testing.assert_allclose(forces, episodes.actions, atol=1e-5)
    assert not np.allclose(mapped.actions, episodes.actions)
