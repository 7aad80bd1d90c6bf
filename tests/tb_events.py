"""Reading TensorBoard event files back, for the tests of `--tensorboard`.

An event file is a sequence of TFRecords (length: u64 little-endian, masked CRC-32C of the length,
the data, masked CRC-32C of the data), each an `Event` protobuf. Parsed here with the writer
library's own protobuf classes; every CRC is checked, and only a last record cut short (a file
the learner is still writing) is tolerated, when `partial` is true.
"""

from __future__ import annotations

import math
import struct
from pathlib import Path

import numpy as np
from tensorboardX.proto.event_pb2 import Event, SessionLog
from tensorboardX.record_writer import masked_crc32c


def event_files(logdir: Path) -> list[Path]:
    """The event files in `logdir`, oldest first (their names start with the creation time)."""
    return sorted(Path(logdir).glob("events.out.tfevents.*"))


def read_events(path: Path, partial: bool = False) -> list[Event]:
    data = Path(path).read_bytes()
    events, i = [], 0
    while i < len(data):
        if len(data) - i < 12:
            assert partial, f"{path}: {len(data) - i} stray bytes at the end"
            break
        header = data[i : i + 8]
        (n,) = struct.unpack("<Q", header)
        (crc,) = struct.unpack("<I", data[i + 8 : i + 12])
        assert crc == masked_crc32c(header), f"{path}: bad length CRC at byte {i}"
        if len(data) - i < 12 + n + 4:
            assert partial, f"{path}: record at byte {i} cut short"
            break
        body = data[i + 12 : i + 12 + n]
        (crc,) = struct.unpack("<I", data[i + 12 + n : i + 16 + n])
        assert crc == masked_crc32c(body), f"{path}: bad data CRC at byte {i}"
        event = Event()
        event.ParseFromString(body)
        events.append(event)
        i += 16 + n
    return events


def scalar_events(path: Path, partial: bool = False) -> list[tuple[int, dict[str, float]]]:
    """(step, {tag: value}) of each event that carries scalars, in file order."""
    out = []
    for event in read_events(path, partial):
        if event.HasField("summary"):
            values = {v.tag: v.simple_value for v in event.summary.value}
            assert len(values) == len(event.summary.value), "a tag twice in one event"
            out.append((event.step, values))
    return out


def session_starts(path: Path) -> list[int]:
    """Steps of the file's "session start" events."""
    return [
        e.step
        for e in read_events(path)
        if e.HasField("session_log") and e.session_log.status == SessionLog.START
    ]


def as_float32(value: float) -> float:
    """A number as TensorBoard stores a scalar (32-bit float)."""
    return float(np.float32(value))


def same_value(a: float, b: float) -> bool:
    return a == b or (math.isnan(a) and math.isnan(b))
