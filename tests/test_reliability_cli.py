"""`dstacks` under faults, end to end: a diverging run, a corrupt checkpoint, a repeated run.

The runs train the quickstart experiment at tiny size on a small synthetic dataset of Maze2D's
sizes (4 observation dims: x, y, vx, vy; 2 action dims) given as --config.data.path, so no
dataset is generated.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import jax
import numpy as np
import pytest

from dstacks_jax.checkpoints import latest_step, load_checkpoint
from dstacks_jax.data.hdf5 import write_d4rl_hdf5
from dstacks_jax.testing import synthetic_episodes

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
QUICKSTART = os.path.join(ROOT, "experiments", "quickstart.py")
TINY = [
    "--config.train.steps=4", "--config.train.batch_size=4", "--config.train.log_every=1",
    "--config.train.checkpoint_every=1", "--config.train.steps_per_call=1",
    "--config.stack.obs_horizon=16", "--config.stack.context_history=2",
    "--config.stack.context_future=2", "--config.stack.observation.unet.dim=8",
    "--config.stack.observation.unet.dim_mults=(1,2)",
    "--config.stack.observation.diffusion.num_steps=3",
    "--config.stack.observation.diffusion.ddim_steps=2",
    "--config.stack.reward.transformer.hidden=16", "--config.stack.action.kind=mlp",
    "--config.stack.action.mlp.hidden_sizes=(16,16)", "--config.eval.num_episodes=3",
    "--config.eval.max_steps=6", "--noprogress",
]
# Wall-clock fields of eval.json: the only ones two identical runs may differ in.
WALL_TIME_FIELDS = ("wall_time_s",)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> str:
    path = tmp_path_factory.mktemp("data") / "maze_shaped.hdf5"
    write_d4rl_hdf5(path, synthetic_episodes(num_episodes=8, length=40, obs_dim=4, act_dim=2))
    return str(path)


def _dstacks(*args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "XLA_FLAGS": "--xla_backend_optimization_level=0"}
    return subprocess.run([sys.executable, "-m", "dstacks_jax.cli", *args], capture_output=True,
                          text=True, env=env, timeout=900, cwd=ROOT)


def _error_is_last(stderr: str) -> str:
    """The error message, checked to be the last thing on stderr (no traceback after it)."""
    assert "dstacks: error:" in stderr, stderr[-3000:]
    tail = stderr[stderr.index("dstacks: error:"):]
    assert "Traceback" not in tail and "Event loop is closed" not in tail, tail[-3000:]
    assert tail.strip().count("\n") == 0, tail[-3000:]  # one line: the message
    return tail


@pytest.mark.slow
def test_diverging_run_exits_3_keeps_earlier_checkpoints_and_corrupt_one_is_named(
        tmp_path, dataset):
    workdir = tmp_path / "diverge"
    # Warm-up from 0 to a learning rate of 1e30: step 1 changes nothing, step 2 moves every
    # parameter by ~5e29, and the losses of step 3 overflow.
    blowup = [f"--config.train.{role}.{k}" for role in ("observation", "reward", "action")
              for k in ("learning_rate=1e30", "warmup_steps=2")]
    result = _dstacks("train", f"--config={QUICKSTART}", f"--workdir={workdir}",
                      f"--config.data.path={dataset}", *TINY, *blowup)
    assert result.returncode == 3, result.stderr[-3000:]
    message = _error_is_last(result.stderr)
    assert "module '" in message and "non-finite" in message and "at step 2" in message, message
    assert "latest loss, after 3 steps:" in message, message
    checkpoints = str(workdir / "checkpoints")
    # The checkpoints written before the failure are kept; the failing step wrote none.
    assert latest_step(checkpoints) == 2
    assert not (workdir / "checkpoints" / "3").exists()
    _, state, _, _ = load_checkpoint(checkpoints)
    assert all(np.isfinite(np.asarray(x)).all() for x in jax.tree_util.tree_leaves(
        state.modules["observation"].params))

    # One flipped block in the state's largest array file: `evaluate` names the corruption.
    state_dir = workdir / "checkpoints" / "2" / "state"
    files = [p for p in state_dir.rglob("*") if p.is_file() and p.name != "_METADATA"]
    largest = max(files, key=lambda p: p.stat().st_size)
    data = bytearray(largest.read_bytes())
    middle = len(data) // 2
    data[middle:middle + 512] = bytes(b ^ 0xFF for b in data[middle:middle + 512])
    largest.write_bytes(bytes(data))
    result = _dstacks("evaluate", f"--config={QUICKSTART}", f"--workdir={workdir}",
                      f"--config.data.path={dataset}", *TINY)
    assert result.returncode == 2, result.stderr[-3000:]
    message = _error_is_last(result.stderr)
    assert "checkpoint is corrupt" in message and str(state_dir) in message, message
    assert "do not match the stack" not in message, message


def _state_leaves(workdir) -> list[np.ndarray]:
    _, state, _, _ = load_checkpoint(str(workdir / "checkpoints"))
    leaves = jax.tree_util.tree_leaves(state)
    return [np.asarray(jax.random.key_data(x) if jax.dtypes.issubdtype(x.dtype,
                                                                       jax.dtypes.prng_key)
                       else x) for x in leaves]


@pytest.mark.slow
def test_same_command_twice_gives_bitwise_equal_parameters_and_eval(tmp_path, dataset):
    reports = []
    for name in ("first", "second"):
        workdir = tmp_path / name
        result = _dstacks("run", f"--config={QUICKSTART}", f"--workdir={workdir}",
                          f"--config.data.path={dataset}", *TINY)
        assert result.returncode == 0, result.stderr[-3000:]
        reports.append(json.loads((workdir / "eval.json").read_text()))
    first, second = (_state_leaves(tmp_path / n) for n in ("first", "second"))
    assert len(first) == len(second)
    for a, b in zip(first, second):
        assert a.dtype == b.dtype and a.shape == b.shape
        assert a.tobytes() == b.tobytes()  # bitwise, NaN payloads and signed zeros included
    for report in reports:
        for field in WALL_TIME_FIELDS:
            report.pop(field)
    assert reports[0] == reports[1]
    metrics = [[{k: v for k, v in json.loads(line).items()
                 if k not in ("steps_per_second", "elapsed_s")}
                for line in (tmp_path / n / "metrics.jsonl").read_text().splitlines()]
               for n in ("first", "second")]
    assert metrics[0] == metrics[1]
