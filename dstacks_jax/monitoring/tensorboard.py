"""TensorBoard scalar event files, written and read without TensorFlow or tensorboardX.

An event file is a sequence of TFRecords, each framing one serialized `tensorflow.Event` protobuf:

    uint64 length (little endian) | uint32 masked_crc32c(length bytes) | data | uint32 masked_crc32c(data)

with masked_crc(x) = rotate_right(crc32c(x), 15) + 0xA282EAD8 (mod 2^32). The Event messages are
encoded here by hand from the protobuf wire format (varint keys `field << 3 | wire_type`):

    Event:         wall_time = 1 (double), step = 2 (int64), file_version = 3 (string),
                   summary = 5 (Summary), session_log = 7 (SessionLog)
    Summary:       value = 1 (repeated Summary.Value)
    Summary.Value: tag = 1 (string), simple_value = 2 (float)
    SessionLog:    status = 1 (enum; START = 1)

The first record of a file holds file_version "brain.Event:2". A writer given `start_step`
writes a SessionLog START at that step next: TensorBoard then drops every event with a step
>= start_step read from earlier files of the same directory. That is what a resumed run needs
when an earlier run crashed after logging steps it had not checkpointed (they are redone);
`read_scalars` applies the same rule, so it returns what TensorBoard shows.
"""

from __future__ import annotations

import os
import socket
import struct
import time
from typing import Iterator, Mapping

import numpy as np

FILE_PREFIX = "events.out.tfevents."
FILE_VERSION = "brain.Event:2"
_CRC_MASK_DELTA = 0xA282EAD8
_U32 = 0xFFFFFFFF
_U64 = (1 << 64) - 1
# protobuf wire types
_VARINT, _FIXED64, _LEN, _FIXED32 = 0, 1, 2, 5
_SESSION_START = 1


class EventFileError(ValueError):
    """An event file is truncated or fails a CRC check (the message names the file)."""


# ---------------------------------------------------------------------------------------------
# CRC32C (Castagnoli), reflected polynomial 0x82F63B78, init and final xor 0xFFFFFFFF.

def _crc32c_table() -> tuple[int, ...]:
    crc = np.arange(256, dtype=np.uint32)
    for _ in range(8):  # one table entry = the CRC of one byte, shifted bit by bit
        crc = np.where(crc & 1, (crc >> 1) ^ np.uint32(0x82F63B78), crc >> 1).astype(np.uint32)
    return tuple(int(c) for c in crc)


_CRC_TABLE = _crc32c_table()


def crc32c(data: bytes) -> int:
    """CRC-32C of `data` (crc32c(b"123456789") == 0xE3069283)."""
    crc = _U32
    table = _CRC_TABLE
    for byte in data:
        crc = table[(crc ^ byte) & 0xFF] ^ (crc >> 8)
    return crc ^ _U32


def masked_crc32c(data: bytes) -> int:
    """The TFRecord checksum: CRC-32C rotated right by 15 bits plus a constant."""
    crc = crc32c(data)
    return ((((crc >> 15) | (crc << 17)) & _U32) + _CRC_MASK_DELTA) & _U32


def encode_record(data: bytes) -> bytes:
    """One TFRecord framing `data`."""
    length = struct.pack("<Q", len(data))
    return (length + struct.pack("<I", masked_crc32c(length)) + data
            + struct.pack("<I", masked_crc32c(data)))


# ---------------------------------------------------------------------------------------------
# Protobuf wire format: the few field kinds an Event of scalars needs.

def _varint(value: int) -> bytes:
    value &= _U64  # negative int64 values are sent as their 64-bit two's complement
    out = bytearray()
    while True:
        low = value & 0x7F
        value >>= 7
        if value:
            out.append(low | 0x80)
        else:
            out.append(low)
            return bytes(out)


def _key(field: int, wire_type: int) -> bytes:
    return _varint(field << 3 | wire_type)


def _len_field(field: int, payload: bytes) -> bytes:
    return _key(field, _LEN) + _varint(len(payload)) + payload


def encode_event(wall_time: float, step: int, *, file_version: str | None = None,
                 scalars: Mapping[str, float] | None = None,
                 session_start: bool = False) -> bytes:
    """A serialized Event with one of: file_version, a Summary of simple_value scalars, or a
    SessionLog START."""
    out = _key(1, _FIXED64) + struct.pack("<d", float(wall_time))
    if step:  # proto3 leaves default (zero) values out
        out += _key(2, _VARINT) + _varint(int(step))
    if file_version is not None:
        out += _len_field(3, file_version.encode())
    if scalars is not None:
        values = b"".join(
            _len_field(1, _len_field(1, tag.encode()) + _key(2, _FIXED32)
                       + struct.pack("<f", float(value)))
            for tag, value in scalars.items())
        out += _len_field(5, values)
    if session_start:
        out += _len_field(7, _key(1, _VARINT) + _varint(_SESSION_START))
    return out


def _read_varint(buf: bytes, pos: int) -> tuple[int, int]:
    value, shift = 0, 0
    while True:
        if pos >= len(buf):
            raise ValueError("varint runs past the end of the message")
        byte = buf[pos]
        pos += 1
        value |= (byte & 0x7F) << shift
        if not byte & 0x80:
            return value, pos
        shift += 7


def _fields(buf: bytes) -> Iterator[tuple[int, int, object]]:
    """(field number, wire type, value) of a message: ints for varints, bytes otherwise."""
    pos = 0
    while pos < len(buf):
        key, pos = _read_varint(buf, pos)
        field, wire_type = key >> 3, key & 7
        if wire_type == _VARINT:
            value, pos = _read_varint(buf, pos)
        elif wire_type == _FIXED64:
            value, pos = buf[pos:pos + 8], pos + 8
        elif wire_type == _FIXED32:
            value, pos = buf[pos:pos + 4], pos + 4
        elif wire_type == _LEN:
            size, pos = _read_varint(buf, pos)
            value, pos = buf[pos:pos + size], pos + size
        else:
            raise ValueError(f"unsupported protobuf wire type {wire_type} (field {field})")
        if pos > len(buf):
            raise ValueError(f"field {field} runs past the end of the message")
        yield field, wire_type, value


def decode_event(data: bytes) -> dict:
    """{'wall_time', 'step', 'file_version' | None, 'scalars': {tag: value}, 'session_start'}
    of a serialized Event (fields other than these are skipped)."""
    event = {"wall_time": 0.0, "step": 0, "file_version": None, "scalars": {},
             "session_start": False}
    for field, wire_type, value in _fields(data):
        if field == 1 and wire_type == _FIXED64:
            event["wall_time"] = struct.unpack("<d", value)[0]
        elif field == 2 and wire_type == _VARINT:
            event["step"] = value - (1 << 64) if value >> 63 else value
        elif field == 3 and wire_type == _LEN:
            event["file_version"] = value.decode()
        elif field == 5 and wire_type == _LEN:
            event["scalars"].update(_decode_summary(value))
        elif field == 7 and wire_type == _LEN:
            event["session_start"] = any(f == 1 and v == _SESSION_START
                                         for f, _, v in _fields(value))
    return event


def _decode_summary(data: bytes) -> dict[str, float]:
    scalars = {}
    for field, _, value in _fields(data):
        if field != 1:
            continue
        tag, simple = None, None
        for vfield, vtype, vvalue in _fields(value):
            if vfield == 1 and vtype == _LEN:
                tag = vvalue.decode()
            elif vfield == 2 and vtype == _FIXED32:
                simple = struct.unpack("<f", vvalue)[0]
        if tag is not None and simple is not None:  # images, histograms, ...: not scalars
            scalars[tag] = simple
    return scalars


# ---------------------------------------------------------------------------------------------
# Writer

class SummaryWriter:
    """Appends scalar summaries to a NEW event file in `logdir` (one file per writer, so a
    resumed run adds a file instead of rewriting one).

    start_step: if given, a SessionLog START at this step follows the version record, so
        TensorBoard (and `read_scalars`) discards events with step >= start_step from earlier
        files: pass the first step this run will log after resuming.

        with SummaryWriter(logdir) as writer:
            writer.scalars({"train/loss": 0.5, "val/loss": 0.7}, step=100)
    """

    def __init__(self, logdir: str, *, start_step: int | None = None):
        os.makedirs(logdir, exist_ok=True)
        self.logdir = logdir
        self.path, self._file = _open_new_event_file(logdir)
        self._file.write(encode_record(encode_event(time.time(), 0, file_version=FILE_VERSION)))
        if start_step is not None:
            self._file.write(encode_record(encode_event(time.time(), start_step,
                                                        session_start=True)))
        self._file.flush()

    def scalar(self, tag: str, value: float, step: int) -> None:
        """Logs one scalar (stored as float32, TensorBoard's simple_value)."""
        self.scalars({tag: value}, step)

    def scalars(self, values: Mapping[str, float], step: int) -> None:
        """Logs every (tag, value) of `values` at `step` in one event."""
        if self._file is None:
            raise ValueError(f"SummaryWriter of {self.path} is closed")
        if not values:
            return
        for tag in values:
            if not isinstance(tag, str) or not tag:
                raise ValueError(f"scalar tags must be non-empty strings, got {tag!r}")
        self._file.write(encode_record(encode_event(time.time(), int(step),
                                                    scalars={t: float(v) for t, v in
                                                             values.items()})))

    def flush(self) -> None:
        if self._file is not None:
            self._file.flush()

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None

    def __enter__(self) -> "SummaryWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _open_new_event_file(logdir: str):
    """events.out.tfevents.<time>.<host>.<pid>.<n>, with n the first index not taken."""
    stem = f"{FILE_PREFIX}{int(time.time()):010d}.{socket.gethostname()}.{os.getpid()}"
    n = 0
    while True:
        path = os.path.join(logdir, f"{stem}.{n}")
        try:
            return path, open(path, "xb")  # exclusive: never append to another writer's file
        except FileExistsError:
            n += 1


# ---------------------------------------------------------------------------------------------
# Reader

def event_files(logdir: str) -> list[str]:
    """The event files of `logdir` in the order TensorBoard reads them (sorted names)."""
    if not os.path.isdir(logdir):
        return []
    return [os.path.join(logdir, name) for name in sorted(os.listdir(logdir))
            if name.startswith(FILE_PREFIX)]


def read_records(path: str) -> Iterator[bytes]:
    """The data of every TFRecord of `path`, checking both CRCs; raises EventFileError."""
    with open(path, "rb") as f:
        buf = f.read()
    pos = 0
    while pos < len(buf):
        if pos + 12 > len(buf):
            raise EventFileError(f"{path}: truncated record header at byte {pos}")
        header = buf[pos:pos + 8]
        (length,) = struct.unpack("<Q", header)
        (length_crc,) = struct.unpack("<I", buf[pos + 8:pos + 12])
        if masked_crc32c(header) != length_crc:
            raise EventFileError(f"{path}: bad length CRC in the record at byte {pos}")
        start, end = pos + 12, pos + 12 + length
        if end + 4 > len(buf):
            raise EventFileError(f"{path}: truncated record at byte {pos} (length {length}, "
                                 f"{len(buf) - start} bytes left)")
        data = buf[start:end]
        (data_crc,) = struct.unpack("<I", buf[end:end + 4])
        if masked_crc32c(data) != data_crc:
            raise EventFileError(f"{path}: bad data CRC in the record at byte {pos}")
        yield data
        pos = end + 4


def read_events(path: str) -> list[dict]:
    """Every event of one file, decoded (see `decode_event`)."""
    events = []
    for index, data in enumerate(read_records(path)):
        try:
            events.append(decode_event(data))
        except ValueError as e:
            raise EventFileError(f"{path}: record {index} is not a valid Event ({e})") from e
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
