"""Writes killed part-way (SIGKILL at random moments) leave nothing a later run takes as complete.

A subprocess writes a dataset (the atomic D4RL writer every generator uses) or a series of
checkpoints and is killed after a random delay; the reader then finds either no file / no
checkpoint, or a complete one with exactly the written contents (checksums verified).
"""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from dstacks_jax.checkpoints import latest_step, load_checkpoint
from dstacks_jax.data.hdf5 import read_d4rl_hdf5
from fuzz_support import record, write_report

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ROWS = 100_000  # ~4 MB: a write long enough to be interrupted part-way
# Kills per test; DSTACKS_KILL_CASES gives a longer run (outcomes go to DSTACKS_FUZZ_REPORT).
KILLS = int(os.environ.get("DSTACKS_KILL_CASES", "0") or 0)

DATASET_WRITER = r"""
import sys
import numpy as np
from dstacks_jax.data.episodes import Episodes
from dstacks_jax.data.hdf5 import write_d4rl_hdf5_atomic

rows = int(sys.argv[2])
observations, actions, rewards, timeouts = (np.load(sys.argv[3])[k] for k in
                                            ("o", "a", "r", "t"))
episodes = Episodes.from_flat(observations, actions, rewards, np.zeros(rows, bool), timeouts)
print("ready", flush=True)
write_d4rl_hdf5_atomic(sys.argv[1], episodes)
print("done", flush=True)
"""

CHECKPOINT_WRITER = r"""
import sys
import jax
import numpy as np
from dstacks_jax.checkpoints import save_checkpoint
from dstacks_jax.data.normalizers import fit_data_normalizers
from dstacks_jax.stack import DecisionStack
from dstacks_jax.testing import synthetic_episodes, tiny_stack_config, tiny_train_config
from dstacks_jax.train import init_train_state

stack = DecisionStack(tiny_stack_config("transformer", "mlp", "mlp"),
                      fit_data_normalizers(synthetic_episodes(), "gaussian"))
train_cfg = tiny_train_config()
abstract = jax.eval_shape(lambda k: init_train_state(stack, train_cfg, k), jax.random.PRNGKey(0))
print("ready", flush=True)
for step in range(1, 1000):
    # Every float array holds the step number: a restored step tells what it must contain.
    state = jax.tree_util.tree_map(lambda s: np.full(s.shape, step, s.dtype), abstract)
    save_checkpoint(sys.argv[1], state, stack, train_cfg)
    print("saved", step, flush=True)
"""


def _spawn(script: str, *args: str) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": ROOT}
    proc = subprocess.Popen([sys.executable, "-c", script, *args], stdout=subprocess.PIPE,
                            stderr=subprocess.DEVNULL, text=True, env=env, cwd=ROOT)
    assert proc.stdout.readline().strip() == "ready"
    return proc


def _kill_after(proc: subprocess.Popen, delay: float) -> str:
    time.sleep(delay)
    proc.send_signal(signal.SIGKILL)
    out, _ = proc.communicate(timeout=60)
    return out


@pytest.fixture(scope="module")
def flat_arrays(tmp_path_factory):
    rng = np.random.default_rng(0)
    timeouts = np.zeros(ROWS, bool)
    timeouts[999::1000] = True
    arrays = {"o": rng.normal(size=(ROWS, 8)).astype(np.float32),
              "a": rng.uniform(-1, 1, (ROWS, 2)).astype(np.float32),
              "r": rng.normal(size=ROWS).astype(np.float32), "t": timeouts}
    path = tmp_path_factory.mktemp("arrays") / "arrays.npz"
    np.savez(path, **arrays)
    return str(path), arrays


def test_killed_dataset_write_leaves_no_partial_file(tmp_path, flat_arrays):
    npz, arrays = flat_arrays
    rng = random.Random(0)
    # Time one full write first (from "ready", after the imports), so the kills land before,
    # during and after it.
    target = str(tmp_path / "timed.hdf5")
    proc = _spawn(DATASET_WRITER, target, str(ROWS), npz)
    start = time.perf_counter()
    assert proc.stdout.readline().strip() == "done"
    full = time.perf_counter() - start  # the write alone, not the interpreter's shutdown
    proc.communicate(timeout=300)
    outcomes = {"absent": 0, "complete": 0}
    kills = KILLS or 4
    for case in range(kills):
        target = str(tmp_path / f"case{case}.hdf5")
        proc = _spawn(DATASET_WRITER, target, str(ROWS), npz)
        _kill_after(proc, rng.uniform(0.0, 1.2 * full))
        others = [p for p in os.listdir(tmp_path) if p.startswith(f"case{case}.hdf5")]
        if not os.path.exists(target):
            outcomes["absent"] += 1
            assert all(".partial-" in p for p in others), others
            continue
        episodes = read_d4rl_hdf5(target)  # complete: it reads, and holds what was written
        np.testing.assert_array_equal(episodes.observations, arrays["o"])
        np.testing.assert_array_equal(episodes.timeouts, arrays["t"])
        outcomes["complete"] += 1
    assert sum(outcomes.values()) == kills
    if KILLS:  # a longer run must have hit writes in progress, not only finished ones
        assert outcomes["absent"] > 0 and outcomes["complete"] > 0, outcomes
    for outcome, n in outcomes.items():
        for _ in range(n):
            record("kill-dataset-write", f"delay in [0, {1.2 * full:.2f}] s", outcome)
    write_report()


@pytest.mark.slow
def test_killed_checkpoint_series_leaves_a_complete_latest_step(tmp_path):
    rng = random.Random(1)
    seen_absent = seen_complete = 0
    kills = KILLS or 2
    for case in range(kills):
        directory = str(tmp_path / f"ckpt{case}")
        proc = _spawn(CHECKPOINT_WRITER, directory)
        out = _kill_after(proc, rng.uniform(0.0, 3.0))
        saved = [int(line.split()[1]) for line in out.splitlines() if line.startswith("saved")]
        step = latest_step(directory)
        if step is None:
            seen_absent += 1
            continue
        # The latest finished step loads, its checksums verified, with its own contents.
        assert not saved or step >= max(saved)
        _, state, _, meta = load_checkpoint(directory)
        assert meta["step"] == step
        np.testing.assert_array_equal(
            np.asarray(state.modules["action"].params["params"]["Dense_0"]["bias"]), step)
        seen_complete += 1
        record("kill-checkpoint-series", "delay in [0, 3] s", f"latest step {step} complete")
    for _ in range(seen_absent):
        record("kill-checkpoint-series", "delay in [0, 3] s", "no checkpoint yet")
    assert seen_absent + seen_complete == kills
    write_report()


def test_next_write_removes_partial_files_of_killed_writers(tmp_path):
    from dstacks_jax.data.hdf5 import remove_stale_partials

    target = tmp_path / "data.hdf5"
    finished = subprocess.Popen([sys.executable, "-c", "pass"])
    finished.wait()  # its PID names a writer that no longer exists
    stale = tmp_path / f"data.hdf5.partial-{finished.pid}"
    live = tmp_path / f"data.hdf5.partial-{os.getppid()}"
    unrelated = tmp_path / "other.hdf5.partial-1"
    for path in (stale, live, unrelated):
        path.write_bytes(b"partial")
    assert remove_stale_partials(str(target)) == [str(stale)]
    assert live.exists() and unrelated.exists() and not stale.exists()
