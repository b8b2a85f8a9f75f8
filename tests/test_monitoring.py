"""Monitoring: TensorBoard event files (CRC32C, framing, protobuf, resume purge), progress bars,
learning-curve plots, the evaluation progress callback, and fit's TensorBoard output."""

from __future__ import annotations

import io
import json
import os
import struct

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dstacks_jax.monitoring import (EventFileError, Progress, SummaryWriter, crc32c,
                                    masked_crc32c, plot_learning_curves, read_events,
                                    read_scalars)
from dstacks_jax.monitoring.tensorboard import encode_event, encode_record, event_files


# ---------------------------------------------------------------------------------------------
# CRC32C and framing

def test_crc32c_known_check_values():
    assert crc32c(b"123456789") == 0xE3069283  # the standard check value
    assert crc32c(b"") == 0
    # RFC 3720 (iSCSI) B.4 test vectors
    assert crc32c(bytes(32)) == 0x8A9136AA
    assert crc32c(b"\xff" * 32) == 0x62A8AB43
    assert crc32c(bytes(range(32))) == 0x46DD794E


def test_crc32c_matches_google_crc32c_on_random_bytes():
    google_crc32c = pytest.importorskip("google_crc32c")
    rng = np.random.default_rng(0)
    for size in (1, 7, 100, 1000):
        data = rng.integers(0, 256, size, dtype=np.uint8).tobytes()
        assert crc32c(data) == google_crc32c.value(data)


def test_record_framing_and_mask():
    data = b"hello"
    record = encode_record(data)
    assert len(record) == 8 + 4 + len(data) + 4
    assert struct.unpack("<Q", record[:8])[0] == len(data)
    crc = crc32c(data)
    rotated = ((crc >> 15) | (crc << 17)) & 0xFFFFFFFF
    assert struct.unpack("<I", record[-4:])[0] == (rotated + 0xA282EAD8) & 0xFFFFFFFF
    assert struct.unpack("<I", record[8:12])[0] == masked_crc32c(record[:8])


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
    name = os.path.basename(path)
    assert name.startswith("events.out.tfevents.") and name.endswith(f".{os.getpid()}.0")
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


def test_each_writer_makes_a_new_file_and_start_step_purges_orphans(tmp_path):
    logdir = str(tmp_path)
    with SummaryWriter(logdir) as first:  # a run that logged 10 and 20, checkpointed only 10
        first.scalar("loss", 1.0, 10)
        first.scalar("loss", 2.0, 20)
    with SummaryWriter(logdir, start_step=11) as resumed:
        resumed.scalar("loss", 3.0, 20)
        resumed.scalar("loss", 4.0, 30)
    assert len(event_files(logdir)) == 2
    assert read_scalars(logdir) == {"loss": [(10, 1.0), (20, 3.0), (30, 4.0)]}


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


def test_events_parse_with_an_independent_protobuf_implementation(tmp_path):
    """tensorboardX (not a dependency) ships the Event proto: parse our records with it."""
    event_pb2 = pytest.importorskip("tensorboardX.proto.event_pb2")
    with SummaryWriter(str(tmp_path), start_step=7) as writer:
        writer.scalars({"a/loss": 0.125, "b": -3.0}, 9)
    (path,) = event_files(str(tmp_path))
    from dstacks_jax.monitoring.tensorboard import read_records

    events = []
    for data in read_records(path):
        event = event_pb2.Event()
        event.ParseFromString(data)
        events.append(event)
    assert events[0].file_version == "brain.Event:2"
    assert events[1].step == 7 and events[1].session_log.status == event_pb2.SessionLog.START
    assert events[2].step == 9
    assert {v.tag: v.simple_value for v in events[2].summary.value} == {"a/loss": 0.125,
                                                                        "b": -3.0}
    # ... and the other way round: our decoder reads what protobuf itself serialises.
    from dstacks_jax.monitoring.tensorboard import decode_event

    theirs = event_pb2.Event(wall_time=12.5, step=-4)
    theirs.summary.value.add(tag="x", simple_value=2.5)
    assert decode_event(theirs.SerializeToString()) == {
        "wall_time": 12.5, "step": -4, "file_version": None, "scalars": {"x": 2.5},
        "session_start": False}
    assert encode_event(12.5, -4, scalars={"x": 2.5}) == theirs.SerializeToString()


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
    assert text.count("\r") == 11 and text.count("\n") == 1 and text.endswith("\n")
    last = text.rstrip("\n").split("\r")[-1]
    assert "train" in last and "100%" in last and "100/100" in last and "loss=0.1235" in last
    assert "#" * 24 in last


def test_progress_rate_limits_tty_redraws():
    stream = _Tty()
    bar = Progress(1000, "x", stream=stream, min_interval_s=60.0)
    for n in range(1, 1000):
        bar.update(n)
    assert stream.getvalue().count("\r") == 1  # the first draw only
    bar.update(1000)  # completion always draws
    assert stream.getvalue().count("\r") == 2


def test_progress_prints_plain_lines_every_tenth_when_not_a_tty():
    stream = io.StringIO()
    bar = Progress(1000, "evaluate", stream=stream, min_interval_s=0.0)
    for n in range(1, 1001):
        bar.update(n)
    bar.close()
    lines = stream.getvalue().splitlines()
    assert "\r" not in stream.getvalue()
    assert len(lines) == 10
    assert lines[0].startswith("evaluate  10% 100/1,000") and "1,000/1,000" in lines[-1]
    assert "|" not in lines[0]  # no bar drawing in log files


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
    assert stream.getvalue().splitlines()[-1].startswith("datagen  50% 300/600")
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
