"""A training run's log: ``metrics.jsonl`` and TensorBoard event files.

The event files are TFRecord-framed ``tensorflow.Event`` protobufs, encoded here by hand (a
CRC-32C, varints and three message types), so that writing them needs neither TensorFlow nor
the ``tensorboard`` package and its protobuf and gRPC dependencies. ``tests/test_training.py``
decodes them with protobuf's own parser and checks the CRCs against published values.
"""

from __future__ import annotations

import json
import os
import pathlib
import socket
import struct
import time

__all__ = ["crc32c", "masked_crc32c", "encode_event", "EventWriter", "MetricsLog"]


def _crc32c_table() -> list[int]:
    poly = 0x82F63B78  # Castagnoli, reflected
    table = []
    for n in range(256):
        c = n
        for _ in range(8):
            c = (c >> 1) ^ poly if c & 1 else c >> 1
        table.append(c)
    return table


_CRC32C_TABLE = _crc32c_table()


def crc32c(data: bytes) -> int:
    """CRC-32C (Castagnoli) of ``data``, as TFRecord uses it."""
    crc = 0xFFFFFFFF
    table = _CRC32C_TABLE
    for byte in data:
        crc = table[(crc ^ byte) & 0xFF] ^ (crc >> 8)
    return crc ^ 0xFFFFFFFF


def masked_crc32c(data: bytes) -> int:
    """TFRecord's masked CRC: ``rotate_right(crc, 15) + 0xa282ead8`` (mod 2^32)."""
    crc = crc32c(data)
    return (((crc >> 15) | (crc << 17)) + 0xA282EAD8) & 0xFFFFFFFF


def _tfrecord(data: bytes) -> bytes:
    length = struct.pack("<Q", len(data))
    return length + struct.pack("<I", masked_crc32c(length)) + data + struct.pack("<I", masked_crc32c(data))


def _varint(n: int) -> bytes:
    if n < 0:
        n += 1 << 64  # int64 two's complement, as protobuf encodes negative int64
    out = bytearray()
    while True:
        low, n = n & 0x7F, n >> 7
        out.append(low | 0x80 if n else low)
        if not n:
            return bytes(out)


def _length_delimited(field: int, payload: bytes) -> bytes:
    return _varint(field << 3 | 2) + _varint(len(payload)) + payload


def encode_event(wall_time: float, step: int, *, file_version: str | None = None,
                 scalars: dict[str, float] | None = None, session_start: bool = False) -> bytes:
    """A serialized ``tensorflow.Event``.

    Fields used (``event.proto`` / ``summary.proto``): ``wall_time`` 1 (double), ``step`` 2
    (int64), then one of ``file_version`` 3 (string), ``summary`` 5 (``Summary``: repeated
    ``value`` 1, each ``Value`` with ``tag`` 1 and ``simple_value`` 2 (float)) or ``session_log``
    7 (``SessionLog`` with ``status`` 1 = START, which tells TensorBoard to drop the events
    after ``step`` left by an interrupted run).
    """
    msg = _varint(1 << 3 | 1) + struct.pack("<d", float(wall_time)) + _varint(2 << 3 | 0) + _varint(int(step))
    if file_version is not None:
        msg += _length_delimited(3, file_version.encode("utf-8"))
    if scalars:
        values = b"".join(
            _length_delimited(1, _length_delimited(1, tag.encode("utf-8")) + _varint(2 << 3 | 5)
                              + struct.pack("<f", float(value)))
            for tag, value in scalars.items())
        msg += _length_delimited(5, values)
    if session_start:
        msg += _length_delimited(7, _varint(1 << 3 | 0) + _varint(1))
    return msg


class EventWriter:
    """Appends scalar events to ``logdir/events.out.tfevents.<time>.<host>.<pid>`` (flushed per write)."""

    def __init__(self, logdir):
        logdir = pathlib.Path(logdir)
        logdir.mkdir(parents=True, exist_ok=True)
        now = time.time()
        self.path = logdir / f"events.out.tfevents.{int(now)}.{socket.gethostname()}.{os.getpid()}"
        self._file = open(self.path, "ab")
        self._write(encode_event(now, 0, file_version="brain.Event:2"))

    def _write(self, event: bytes) -> None:
        self._file.write(_tfrecord(event))
        self._file.flush()

    def scalars(self, step: int, values: dict[str, float]) -> None:
        finite = {k: float(v) for k, v in values.items() if isinstance(v, (int, float)) and not isinstance(v, bool)}
        if finite:
            self._write(encode_event(time.time(), step, scalars=finite))

    def session_start(self, step: int) -> None:
        """Mark a restart at ``step`` (TensorBoard discards older events with a larger step)."""
        self._write(encode_event(time.time(), step, session_start=True))

    def close(self) -> None:
        self._file.close()


class MetricsLog:
    """``metrics.jsonl`` and TensorBoard scalars; a no-op unless ``enabled`` (process 0)."""

    def __init__(self, workdir, enabled: bool = True):
        self.enabled = enabled
        self.path = pathlib.Path(workdir) / "metrics.jsonl"
        self.tb = EventWriter(pathlib.Path(workdir) / "tensorboard") if enabled else None

    def truncate_after(self, step: int) -> None:
        """Drop records with ``"step" > step`` (left by a run that died after its last checkpoint)."""
        if not self.enabled or not self.path.is_file():
            return
        keep = [line for line in self.path.read_text().splitlines()
                if line.strip() and json.loads(line).get("step", 0) <= step]
        self.path.write_text("".join(line + "\n" for line in keep))
        self.tb.session_start(step)

    def write(self, record: dict) -> None:
        if not self.enabled:
            return
        with open(self.path, "a") as f:
            f.write(json.dumps(record) + "\n")
        if "event" not in record:
            self.tb.scalars(int(record["step"]), {k: v for k, v in record.items() if "/" in k or k.endswith("_per_s")})

    def close(self) -> None:
        if self.tb is not None:
            self.tb.close()
