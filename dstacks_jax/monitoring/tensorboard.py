"""TensorBoard scalar logs: written with tensorboardX, read back without TensorFlow.

Each `SummaryWriter` opens a NEW event file (a resumed run adds a file beside the earlier ones
instead of rewriting one). Given `start_step`, the file starts with a SessionLog START at that
step: TensorBoard then hides every event with step >= start_step from the directory's earlier
files. A resumed run passes the first step it will log again, so steps an interrupted run logged
but never checkpointed (and therefore redoes) are not shown twice. `read_scalars` applies the
same rule, so it returns what TensorBoard shows.

    with SummaryWriter("workdir/tensorboard") as tb:
        tb.scalars({"train/action/loss": 0.3}, step=100)
    read_scalars("workdir/tensorboard")   # {"train/action/loss": [(100, 0.3)]}
"""

from __future__ import annotations

import itertools
import os
import struct
from typing import Iterator, Mapping

from tensorboardX import SummaryWriter as _TBXWriter
from tensorboardX.proto import event_pb2
from tensorboardX.record_writer import masked_crc32c

FILE_PREFIX = "events.out.tfevents."
_writer_ids = itertools.count()  # with the pid, makes every writer's file name unique


class EventFileError(ValueError):
    """An event file is truncated, fails a CRC check or holds no Event (names the file)."""


class SummaryWriter:
    """Scalar summaries of one run, appended to a new event file in `logdir`.

    start_step: if given, TensorBoard (and `read_scalars`) discards events with
        step >= start_step from the directory's earlier files.
    Values are stored as float32 (TensorBoard's simple_value); tags must be non-empty strings.
    """

    def __init__(self, logdir: str, *, start_step: int | None = None):
        os.makedirs(logdir, exist_ok=True)
        self.logdir = logdir
        # tensorboardX names files by second and host only: the suffix keeps two writers of
        # the same second (a crash and its resume) from truncating each other's file.
        suffix = f".{os.getpid()}.{next(_writer_ids)}"
        self._writer = _TBXWriter(logdir, purge_step=start_step, filename_suffix=suffix,
                                  flush_secs=30)
        self._writer.file_writer.flush()  # the file exists (with its version record) from now
        (self.path,) = [p for p in event_files(logdir) if p.endswith(suffix)]

    def scalar(self, tag: str, value: float, step: int) -> None:
        """Logs one scalar."""
        self.scalars({tag: value}, step)

    def scalars(self, values: Mapping[str, float], step: int) -> None:
        """Logs every (tag, value) of `values` at `step`."""
        if self._writer is None:
            raise ValueError(f"SummaryWriter of {self.path} is closed")
        for tag in values:
            if not isinstance(tag, str) or not tag:
                raise ValueError(f"scalar tags must be non-empty strings, got {tag!r}")
        for tag, value in values.items():
            self._writer.add_scalar(tag, float(value), int(step))

    def flush(self) -> None:
        if self._writer is not None:
            self._writer.flush()

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None

    def __enter__(self) -> "SummaryWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# ---------------------------------------------------------------------------------------------
# Reader (for tests, tools and notebooks; TensorBoard itself needs none of it)

def event_files(logdir: str) -> list[str]:
    """The event files of `logdir` in the order TensorBoard reads them (sorted names)."""
    if not os.path.isdir(logdir):
        return []
    return [os.path.join(logdir, name) for name in sorted(os.listdir(logdir))
            if name.startswith(FILE_PREFIX)]


def read_records(path: str) -> Iterator[bytes]:
    """The payload of every TFRecord of `path` (uint64 length, masked CRC-32C of the length,
    data, masked CRC-32C of the data), both checksums checked; raises EventFileError."""
    with open(path, "rb") as f:
        buf = f.read()
    pos = 0
    while pos < len(buf):
        if pos + 12 > len(buf):
            raise EventFileError(f"{path}: truncated record header at byte {pos}")
        header = buf[pos:pos + 8]
        (length,) = struct.unpack("<Q", header)
        if masked_crc32c(header) != struct.unpack("<I", buf[pos + 8:pos + 12])[0]:
            raise EventFileError(f"{path}: bad length CRC in the record at byte {pos}")
        start, end = pos + 12, pos + 12 + length
        if end + 4 > len(buf):
            raise EventFileError(f"{path}: truncated record at byte {pos} (length {length}, "
                                 f"{len(buf) - start} bytes left)")
        data = buf[start:end]
        if masked_crc32c(data) != struct.unpack("<I", buf[end:end + 4])[0]:
            raise EventFileError(f"{path}: bad data CRC in the record at byte {pos}")
        yield data
        pos = end + 4


def read_events(path: str) -> list[dict]:
    """Every event of one file as {"wall_time", "step", "file_version" (or None), "scalars":
    {tag: simple_value}, "session_start": bool}."""
    events = []
    for index, data in enumerate(read_records(path)):
        event = event_pb2.Event()
        try:
            event.ParseFromString(data)
        except Exception as e:  # protobuf's DecodeError
            raise EventFileError(f"{path}: record {index} is not a valid Event ({e})") from e
        events.append({
            "wall_time": event.wall_time, "step": event.step,
            "file_version": event.file_version or None,
            "scalars": {v.tag: v.simple_value for v in event.summary.value
                        if v.HasField("simple_value")},
            "session_start": (event.HasField("session_log")
                              and event.session_log.status == event_pb2.SessionLog.START),
        })
    return events


def read_scalars(logdir: str) -> dict[str, list[tuple[int, float]]]:
    """{tag: [(step, value), ...]} of every event file in `logdir`, in file order, after the
    purge a SessionLog START implies (events of earlier files with step >= its step dropped)."""
    scalars: dict[str, list[tuple[int, float]]] = {}
    for path in event_files(logdir):
        for event in read_events(path):
            if event["session_start"]:
                start = event["step"]
                scalars = {tag: [(s, v) for s, v in points if s < start]
                           for tag, points in scalars.items()}
            for tag, value in event["scalars"].items():
                scalars.setdefault(tag, []).append((event["step"], value))
    return {tag: points for tag, points in scalars.items() if points}
