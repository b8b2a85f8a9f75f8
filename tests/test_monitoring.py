"""Monitoring: TensorBoard event files (round trip, one file per writer, resume purge, corrupt
files), progress bars, learning-curve plots, the evaluation progress callback, and fit's
TensorBoard output."""

from __future__ import annotations

import io
import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dstacks_jax.monitoring import (EventFileError, Progress, SummaryWriter, event_files,
                                    plot_learning_curves, read_events, read_scalars)


# ---------------------------------------------------------------------------------------------
# Writer / reader

def test_round_trip_of_many_scalars_and_file_naming(tmp_path):
    logdir = str(tmp_path / "tb")
    rng = np.random.default_rng(1)
    expected = {}
    with SummaryWriter(logdir) as writer:
        for step in range(0, 600, 3):
            values = {f"train/{role}/loss": float(rng.normal()) for role in ("obs", "act")}
            values["lr"] = 10.0 ** -step
            writer.scalars(values, step)
            for tag, value in values.items():
                expected.setdefault(tag, []).append((step, value))
        writer.scalar("big_step", 1.25, 2 ** 40)
    (path,) = event_files(logdir)
    assert path == writer.path
    assert os.path.basename(path).startswith("events.out.tfevents.")
    got = read_scalars(logdir)
    assert set(got) == set(expected) | {"big_step"}
    assert got["big_step"] == [(2 ** 40, 1.25)]
    for tag, points in expected.items():
        assert [s for s, _ in got[tag]] == [s for s, _ in points]
        # simple_value is a float32
        np.testing.assert_array_equal([v for _, v in got[tag]],
                                      np.float32([v for _, v in points]))
    events = read_events(path)
    assert events[0]["file_version"] == "brain.Event:2"
    assert all(e["wall_time"] > 1e9 for e in events)
    with pytest.raises(ValueError, match="closed"):
        writer.scalar("late", 1.0, 1)
    with SummaryWriter(logdir) as other, pytest.raises(ValueError, match="non-empty"):
        other.scalars({"": 1.0}, 1)


def test_each_writer_makes_a_new_file_and_start_step_purges_orphans(tmp_path):
    logdir = str(tmp_path)
    with SummaryWriter(logdir) as first:  # a run that logged 10 and 20, checkpointed only 10
        first.scalar("loss", 1.0, 10)
        first.scalar("loss", 2.0, 20)
    with SummaryWriter(logdir, start_step=11) as resumed:  # same second, same host
        resumed.scalar("loss", 3.0, 20)
        resumed.scalar("loss", 4.0, 30)
    assert len(event_files(logdir)) == 2
    assert read_scalars(logdir) == {"loss": [(10, 1.0), (20, 3.0), (30, 4.0)]}
    starts = [e for e in read_events(resumed.path) if e["session_start"]]
    assert [e["step"] for e in starts] == [11]


def test_corrupt_or_truncated_files_name_the_file(tmp_path):
    with SummaryWriter(str(tmp_path)) as writer:
        writer.scalar("loss", 0.5, 1)
        writer.scalar("loss", 0.25, 2)
    (path,) = event_files(str(tmp_path))
    good = open(path, "rb").read()
    with open(path, "wb") as f:  # flip one bit of the last record's float
        f.write(good[:-6] + bytes([good[-6] ^ 1]) + good[-5:])
    with pytest.raises(EventFileError, match=f"{os.path.basename(path)}.*bad data CRC"):
        read_scalars(str(tmp_path))
    with open(path, "wb") as f:  # corrupt the length field of the first record
        f.write(bytes([good[0] ^ 4]) + good[1:])
    with pytest.raises(EventFileError, match="bad length CRC"):
        read_scalars(str(tmp_path))
    with open(path, "wb") as f:
        f.write(good[:-3])
    with pytest.raises(EventFileError, match=f"{os.path.basename(path)}.*truncated record"):
        read_scalars(str(tmp_path))


def test_tensorboard_reads_our_file(tmp_path):
    event_accumulator = pytest.importorskip("tensorboard.backend.event_processing."
                                            "event_accumulator")
    with SummaryWriter(str(tmp_path)) as writer:
        writer.scalar("train/loss", 0.5, 3)
        writer.scalar("train/loss", 0.25, 6)
    acc = event_accumulator.EventAccumulator(str(tmp_path))
    acc.Reload()
    assert [(e.step, e.value) for e in acc.Scalars("train/loss")] == [(3, 0.5), (6, 0.25)]


# ---------------------------------------------------------------------------------------------
# Progress bars

class _Tty(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_progress_redraws_in_place_on_a_tty():
    stream = _Tty()
    bar = Progress(100, "train", stream=stream, min_interval_s=0.0)
    for n in range(10, 101, 10):
        bar.update(n, loss=0.123456)
    bar.close()
    text = stream.getvalue()
    assert text.count("\r") >= 10 and text.count("\n") == 1 and text.endswith("\n")
    last = text.rstrip("\n").split("\r")[-1]
    assert "train" in last and "100%" in last and "100/100" in last and "loss=0.1235" in last


def test_progress_rate_limits_tty_redraws_and_close_shows_the_end():
    stream = _Tty()
    bar = Progress(1000, "x", stream=stream, min_interval_s=60.0)
    for n in range(1, 1000):
        bar.update(n)
    assert stream.getvalue().count("\r") <= 2  # the first draws only
    bar.update(1000)
    bar.close()
    assert "1000/1000" in stream.getvalue().split("\r")[-1]


def test_progress_prints_plain_lines_when_not_a_tty():
    stream = io.StringIO()
    bar = Progress(1000, "evaluate", stream=stream, log_interval_s=0.0)
    for n in range(100, 1001, 100):
        bar.update(n)
    bar.close()
    text = stream.getvalue()
    assert "\r" not in text
    lines = text.splitlines()
    assert all(line.startswith("evaluate:") for line in lines)
    assert any("100/1000" in line for line in lines) and "1000/1000" in lines[-1]
    quiet = io.StringIO()  # the default: a line at most every 30 s, and the last one
    bar = Progress(1000, "evaluate", stream=quiet)
    for n in range(1, 1001):
        bar.update(n)
    bar.close()
    assert len(quiet.getvalue().splitlines()) <= 3 and "1000/1000" in quiet.getvalue()


def test_progress_disabled_unupdated_callback_form_and_backwards_updates():
    stream = io.StringIO()
    bar = Progress(10, stream=stream, enabled=False)
    bar.update(5)
    bar.close()
    assert stream.getvalue() == ""
    with Progress(0, "datagen", stream=stream):  # nothing to do: prints nothing
        pass
    assert stream.getvalue() == ""
    bar = Progress(0, "datagen", stream=stream)
    bar(300, 600)  # run_datagen's (done, total) form sets the total
    bar(200, 600)  # an out-of-order callback does not move the count back
    bar.close()
    assert bar.n == 300 and bar.total == 600
    assert "300/600" in stream.getvalue().splitlines()[-1]
    bar.update(600)  # after close: ignored
    assert bar.n == 300
    resumed = io.StringIO()
    with Progress(10, "train", stream=resumed, initial=4) as bar:
        bar.update(6)
    assert "6/10" in resumed.getvalue().splitlines()[-1]
    with pytest.raises(ValueError, match="total"):
        Progress(-1)


# ---------------------------------------------------------------------------------------------
# Learning curves

def test_learning_curves_one_axis_per_module_with_the_logged_data(tmp_path):
    path = tmp_path / "metrics.jsonl"
    records = [{"step": s, "steps_per_second": 3.0,
                "train/observation/loss": 1.0 / s, "train/observation/grad_norm": 5.0,
                "train/reward/loss": 2.0 / s, "train/action/loss": -0.5 * s,
                "val/observation": 1.5 / s, "val/reward": 2.5 / s, "val/action": -0.4 * s}
               for s in (10, 20, 30)]
    path.write_text("".join(json.dumps(r) + "\n" for r in records))
    fig = plot_learning_curves(str(path))
    axes = fig.get_axes()
    assert [ax.get_title() for ax in axes] == ["observation module", "reward module",
                                               "action module"]
    obs_lines = {line.get_label(): line for line in axes[0].get_lines()}
    assert set(obs_lines) == {"train", "val"}
    np.testing.assert_array_equal(obs_lines["train"].get_xdata(), [10, 20, 30])
    np.testing.assert_allclose(obs_lines["train"].get_ydata(), [0.1, 0.05, 1 / 30])
    np.testing.assert_allclose(obs_lines["val"].get_ydata(), [0.15, 0.075, 0.05])
    assert axes[0].get_yscale() == "log" and axes[2].get_yscale() == "linear"  # negative loss
    fig.savefig(tmp_path / "curves.png")
    with pytest.raises(ValueError, match="no train/<role>/loss"):
        (tmp_path / "empty.jsonl").write_text('{"step": 1}\n')
        plot_learning_curves(str(tmp_path / "empty.jsonl"))


# ---------------------------------------------------------------------------------------------
# Evaluation progress callback

def test_evaluate_progress_callback_leaves_results_unchanged():
    from dstacks_jax.envs import Policy, make, make_evaluate

    def init(obs, goal, key):
        return jnp.zeros((), jnp.int32)

    def act(count, obs, goal, key, previous_reward):
        pd = 2.0 * (goal - obs[:2]) - 0.5 * obs[2:]
        return jnp.clip(pd + 0.1 * jax.random.normal(key, (2,)), -1.0, 1.0), count + 1

    env = make("maze2d-umaze", multi_goal=True)
    kw = dict(max_steps=20, backend="cpu", return_trajectories=True)
    calls = []
    plain = make_evaluate(Policy(init, act), env, 3, **kw)(jax.random.PRNGKey(3))
    reported = make_evaluate(Policy(init, act), env, 3, progress=lambda d, t: calls.append((d, t)),
                             **kw)(jax.random.PRNGKey(3))
    jax.effects_barrier()
    np.testing.assert_array_equal(plain.returns, reported.returns)
    np.testing.assert_array_equal(plain.lengths, reported.lengths)
    np.testing.assert_array_equal(plain.trajectories.observations,
                                  reported.trajectories.observations)
    assert sorted(calls) == [(d, 20) for d in range(1, 21)]  # every = max(1, 20 // 50) = 1


# ---------------------------------------------------------------------------------------------
# fit writes TensorBoard scalars and resumes without duplicating steps

def test_fit_writes_tensorboard_and_resume_adds_a_file_without_duplicates(tmp_path):
    from dstacks_jax.loop import fit
    from dstacks_jax.stack import DecisionStack
    from dstacks_jax.testing import tiny_dataset, tiny_stack_config, tiny_train_config

    cfg = tiny_stack_config("transformer", "mlp", "mlp")
    dataset = tiny_dataset(cfg)
    stack = DecisionStack(cfg, dataset.normalizers)
    workdir = str(tmp_path)
    logdir = os.path.join(workdir, "tensorboard")
    fit(stack, tiny_train_config(steps=4), dataset, jax.random.PRNGKey(0), workdir)
    # A crash after logging step 6 but before checkpointing it leaves an orphan at step 6.
    with SummaryWriter(logdir) as orphan:
        orphan.scalar("train/action/loss", 123.0, 6)
    fit(stack, tiny_train_config(steps=6), dataset, jax.random.PRNGKey(0), workdir)
    assert len(event_files(logdir)) == 3
    records = [json.loads(line) for line in open(os.path.join(workdir, "metrics.jsonl"))]
    assert [r["step"] for r in records] == [2, 4, 6]
    scalars = read_scalars(logdir)
    assert set(scalars) == set(records[0]) - {"step"}
    for tag, points in scalars.items():
        assert [s for s, _ in points] == [2, 4, 6], tag
        np.testing.assert_allclose([v for _, v in points], [r[tag] for r in records],
                                   rtol=1e-6, err_msg=tag)
