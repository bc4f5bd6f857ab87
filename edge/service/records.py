"""The daemon's records on disk, built so that writing them can never stop the tracking.

Streams in ``records.log_dir``, each a series of files named by when they were begun,
``<stream>-<YYYYmmddTHHMMSSmmm>Z<suffix>`` (so names sort in time order):

- ``poses``, ``.jsonl``: one JSON line per window, the pose that was published.
- ``track``, ``.bin``: every sample's pose, fixed 20-byte little-endian records of
  ``TRACK_DTYPE`` (device time in s, x and y in m, heading in rad); ``neurit-edge tum``
  writes them as a TUM trajectory for ``evo``. An hour at 200 Hz is 14.4 MB.
- ``telemetry``, ``.jsonl``: per window timing and power, and start/stop events.
- ``capture``, ``.bin`` (``records.capture``): the raw serial bytes; each run begins a new
  file, so each imports as one recording with its own device clock.

A run appends to the newest file of a stream unless it is due for rotation. A file is
rotated when it would pass ``max_mb`` or is older than ``max_age_h``; only the newest
``keep`` files of each stream are kept, so the records never hold more than
``streams x keep x max_mb``. Below ``min_free_mb`` of free space nothing is written.

A write that fails (disk full, file-size limit, read-only or vanished directory) drops
what was buffered since the last flush, cuts the file back to its last whole record,
counts the loss and tries again at the next flush (in a new file after a file-size
limit): nothing here raises to the daemon.
On open, a torn end left by a power cut (bytes after the last whole line or record)
moves to ``<file>.torn`` so that every record of every file parses and nothing is lost.
"""
from __future__ import annotations

import calendar
import errno
import json
import logging
import math
import os
import re
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from edge.transport.publish import pose_message
from edge.transport.sink import Sink

if TYPE_CHECKING:
    from edge.tracking.pipeline import WindowResult
    from edge.transport.publish import Status

log = logging.getLogger(__name__)

TRACK_DTYPE = np.dtype([("t_s", "<f8"), ("x_m", "<f4"), ("y_m", "<f4"), ("heading_rad", "<f4")])
LINES = "lines"
RAW = "raw"
_STAMP = "%Y%m%dT%H%M%S"
_FLUSH_AT_BYTES = 1 << 20


@dataclass(frozen=True)
class RetentionPolicy:
    """How large and how old a file may grow, and how many files of a stream are kept."""

    max_bytes: int
    keep: int
    max_age_s: float
    min_free_bytes: int


@dataclass
class StreamStats:
    bytes_written: int = 0
    records_dropped: int = 0
    bytes_dropped: int = 0
    write_errors: int = 0
    rotations: int = 0
    files_removed: int = 0
    torn_bytes_saved: int = 0
    last_error: str | None = None


def tum_lines(t_s: np.ndarray, pos_m: np.ndarray, heading_rad: np.ndarray) -> str:
    """``timestamp tx ty tz qx qy qz qw`` per sample (what ``evo`` reads), z = 0 and the
    orientation a rotation about z by the heading."""
    half = np.asarray(heading_rad) / 2.0
    return "".join(
        f"{t:.6f} {x:.6f} {y:.6f} 0.000000 0.000000 0.000000 {math.sin(h):.9f} {math.cos(h):.9f}\n"
        for t, (x, y), h in zip(t_s, pos_m, half)
    )


def stream_files(log_dir: Path, stream: str, suffix: str) -> list[Path]:
    """A stream's files, oldest first."""
    pattern = re.compile(rf"{re.escape(stream)}-\d{{8}}T\d{{9}}Z{re.escape(suffix)}")
    return sorted(p for p in Path(log_dir).glob(f"{stream}-*{suffix}") if pattern.fullmatch(p.name))


def _begun_s(path: Path) -> float:
    stamp = path.name.rsplit("-", 1)[1][:18]
    return calendar.timegm(time.strptime(stamp[:15], _STAMP)) + int(stamp[15:18]) / 1000.0


def read_track(log_dir: Path) -> np.ndarray:
    """Every sample pose in ``log_dir``'s track files, in time order (``TRACK_DTYPE``)."""
    parts = [np.fromfile(p, dtype=TRACK_DTYPE, count=p.stat().st_size // TRACK_DTYPE.itemsize) for p in stream_files(log_dir, "track", ".bin")]
    return np.concatenate(parts) if parts else np.zeros(0, TRACK_DTYPE)


def read_json_lines(log_dir: Path, stream: str) -> list[dict]:
    """Every record of a JSON-lines stream (``poses``, ``telemetry``), in time order."""
    return [json.loads(line) for path in stream_files(log_dir, stream, ".jsonl") for line in path.read_bytes().splitlines()]


class RecordStream:
    """One stream's files: buffered appends, rotation, retention, and loss accounting.

    ``unit`` says what a whole record is: ``LINES`` (ends with a newline), an integer
    record size in bytes, or ``RAW`` (bytes with no structure, never repaired).
    """

    def __init__(self, log_dir: Path, stream: str, suffix: str, policy: RetentionPolicy, unit: str | int = LINES,
                 new_file_at_start: bool = False) -> None:
        self.log_dir = Path(log_dir)
        self.stream, self.suffix, self.policy, self.unit = stream, suffix, policy, unit
        self.stats = StreamStats()
        self.path: Path | None = None
        self._fd: int | None = None
        self._size = 0
        self._begun_s = 0.0
        self._buffer = bytearray()
        self._failing = False
        self._file_full = False
        try:
            self._open(adopt=not new_file_at_start)
        except OSError as exc:
            self._fail(exc, 0, 0)

    def append(self, data: bytes) -> None:
        self._buffer += data
        if len(self._buffer) >= _FLUSH_AT_BYTES:
            self.flush(sync=False)

    def flush(self, sync: bool = True) -> None:
        """Write what is buffered; on failure drop it, counted, and try again next time."""
        data, self._buffer = bytes(self._buffer), bytearray()
        if not data:
            return
        try:
            self._ensure_writable(len(data))
        except OSError as exc:
            self._fail(exc, len(data), self._records_in(data))
            return
        start = self._size
        try:
            view = memoryview(data)
            while view:
                view = view[os.write(self._fd, view):]
            if sync:
                os.fsync(self._fd)
        except OSError as exc:
            self._cut_back(start)
            # A file-size limit: this file cannot grow, the next one can.
            self._file_full = exc.errno == errno.EFBIG
            self._fail(exc, len(data), self._records_in(data))
            return
        self._size += len(data)
        self.stats.bytes_written += len(data)
        if self._failing:
            log.warning("records: writing %s again (%d records were dropped)", self.path, self.stats.records_dropped)
            self._failing = False

    def close(self) -> None:
        self.flush()
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None

    def _records_in(self, data: bytes) -> int:
        if self.unit == LINES:
            return data.count(b"\n")
        return len(data) // self.unit if isinstance(self.unit, int) else len(data)

    def _ensure_writable(self, incoming: int) -> None:
        if self._fd is None or os.fstat(self._fd).st_nlink == 0:
            self._open(adopt=True)
        free = os.statvfs(self.log_dir)
        if free.f_bavail * free.f_frsize < self.policy.min_free_bytes:
            raise OSError(28, f"free space below records.min_free_mb ({self.policy.min_free_bytes >> 20} MB)")
        too_big = self._size > 0 and self._size + incoming > self.policy.max_bytes
        if too_big or self._file_full or time.time() - self._begun_s > self.policy.max_age_s:
            self._file_full = False
            self._rotate()

    def _open(self, adopt: bool) -> None:
        self.log_dir.mkdir(parents=True, exist_ok=True)
        files = stream_files(self.log_dir, self.stream, self.suffix)
        if adopt and files:
            path = files[-1]
            self._repair(path)
            size = path.stat().st_size
            if size < self.policy.max_bytes and time.time() - _begun_s(path) <= self.policy.max_age_s:
                self._use(path, _begun_s(path))
                return
        self._begin(files)

    def _begin(self, existing: list[Path]) -> None:
        begun = time.time()
        if existing:
            begun = max(begun, _begun_s(existing[-1]) + 0.001)
        while True:
            path = self.log_dir / f"{self.stream}-{time.strftime(_STAMP, time.gmtime(begun))}{int(begun * 1000) % 1000:03d}Z{self.suffix}"
            if not path.exists():
                break
            begun += 0.001
        self._use(path, begun)
        self._remove_old()

    def _use(self, path: Path, begun_s: float) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None
        self._fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        self.path, self._begun_s, self._size = path, begun_s, os.fstat(self._fd).st_size

    def _rotate(self) -> None:
        self.stats.rotations += 1
        self._begin(stream_files(self.log_dir, self.stream, self.suffix))

    def _remove_old(self) -> None:
        files = stream_files(self.log_dir, self.stream, self.suffix)
        for old in files[: max(0, len(files) - self.policy.keep)]:
            try:
                old.unlink()
                self.stats.files_removed += 1
            except OSError as exc:
                log.warning("records: cannot remove %s: %s", old, exc.strerror)

    def _repair(self, path: Path) -> None:
        """Move a torn end to ``<file>.torn``, so that the file holds only whole records."""
        if self.unit == RAW:
            return
        size = path.stat().st_size
        if self.unit == LINES:
            with open(path, "rb") as f:
                tail_start = max(0, size - (1 << 16))
                f.seek(tail_start)
                tail = f.read()
            if not tail or tail.endswith(b"\n"):
                return
            newline = tail.rfind(b"\n")
            whole = tail_start + newline + 1 if newline >= 0 else tail_start
        else:
            whole = size - size % self.unit
            if whole == size:
                return
        with open(path, "rb") as f:
            f.seek(whole)
            torn = f.read()
        with open(path.with_name(path.name + ".torn"), "ab") as f:
            f.write(torn)
            f.flush()
            os.fsync(f.fileno())
        os.truncate(path, whole)
        self.stats.torn_bytes_saved += len(torn)
        log.warning("records: %s ended in a torn record (%d bytes, kept in %s.torn)", path, len(torn), path.name)

    def _cut_back(self, size: int) -> None:
        try:
            os.ftruncate(self._fd, size)
        except OSError as exc:
            log.debug("records: cannot cut %s back: %s", self.path, exc.strerror)
            self._fd, fd = None, self._fd
            os.close(fd)

    def _fail(self, exc: OSError, nbytes: int, records: int) -> None:
        self.stats.write_errors += 1
        self.stats.bytes_dropped += nbytes
        self.stats.records_dropped += records
        self.stats.last_error = f"{exc.strerror or exc} (errno {exc.errno})"
        if not self._failing:
            log.warning("records: cannot write %s: %s; dropping records until it works again, tracking goes on",
                        self.path or self.log_dir, self.stats.last_error)
            self._failing = True


class Records(Sink):
    """The daemon's streams: poses, track, telemetry and, when asked, the raw serial bytes.

    As a sink it records each window (the pose as Zenoh publishes it, under ``robot_id``
    and ``source``, and every sample's pose) and flushes at each status: a power cut loses
    the records since the last status, one interval on average."""

    STREAMS = 4

    def __init__(self, log_dir: Path, policy: RetentionPolicy, capture: bool = False, robot_id: str = "",
                 source: str | None = None) -> None:
        self.robot_id, self.source = robot_id, source
        self.poses = RecordStream(log_dir, "poses", ".jsonl", policy)
        self.track = RecordStream(log_dir, "track", ".bin", policy, unit=TRACK_DTYPE.itemsize)
        self.telemetry = RecordStream(log_dir, "telemetry", ".jsonl", policy)
        self.capture = RecordStream(log_dir, "capture", ".bin", policy, unit=RAW, new_file_at_start=True) if capture else None
        self._reported_drops = 0

    def _streams(self) -> list[RecordStream]:
        return [self.poses, self.track, self.telemetry] + ([self.capture] if self.capture is not None else [])

    def raw(self, chunk: bytes) -> None:
        if self.capture is not None:
            self.capture.append(chunk)

    def window(self, result: WindowResult, stamp_ns: int = 0) -> None:
        self.poses.append(_json_line(pose_message(self.robot_id, result, self.source)))
        rows = np.empty(len(result.t_s), TRACK_DTYPE)
        rows["t_s"], rows["x_m"], rows["y_m"], rows["heading_rad"] = (result.t_s, result.pos_m[:, 0], result.pos_m[:, 1],
                                                                      result.heading_rad)
        self.track.append(rows.tobytes())

    def note(self, line: dict) -> None:
        """A telemetry line: a window's timing and power, or an event (start, stop)."""
        self.telemetry.append(_json_line(line))

    def status(self, status: Status, stamp_ns: int = 0) -> None:
        self.flush()

    def flush(self) -> None:
        for stream in self._streams():
            stream.flush()
        dropped = sum(s.stats.records_dropped for s in self._streams())
        if dropped > self._reported_drops:
            errors = {s.stream: s.stats.last_error for s in self._streams() if s.stats.last_error}
            log.warning("records: %d records dropped in the last interval (%s)", dropped - self._reported_drops,
                        "; ".join(f"{k}: {v}" for k, v in errors.items()))
            self._reported_drops = dropped

    def close(self) -> None:
        for stream in self._streams():
            stream.close()

    def stats(self) -> dict:
        """The records' part of the daemon's status."""
        streams = self._streams()
        return {
            "dir": str(streams[0].log_dir),
            "bytes_written": sum(s.stats.bytes_written for s in streams),
            "records_dropped": sum(s.stats.records_dropped for s in streams),
            "write_errors": sum(s.stats.write_errors for s in streams),
            "rotations": sum(s.stats.rotations for s in streams),
            "last_error": next((s.stats.last_error for s in streams if s._failing), None),
            "streams": {s.stream: asdict(s.stats) for s in streams},
        }


def _json_line(record: dict) -> bytes:
    """Strict JSON (no NaN or Infinity, which strict readers refuse): a non-finite number
    becomes null."""
    try:
        text = json.dumps(record, separators=(",", ":"), allow_nan=False)
    except ValueError:
        text = json.dumps(_finite_or_null(record), separators=(",", ":"), allow_nan=False)
    return (text + "\n").encode()


def _finite_or_null(value):
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _finite_or_null(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite_or_null(v) for v in value]
    return value
