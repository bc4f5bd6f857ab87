"""Pose records on disk: a JSON-lines pose log and a TUM trajectory, both append-only.

A new daemon run appends to what earlier runs wrote; a file is never truncated. The TUM
file holds ``timestamp tx ty tz qx qy qz qw`` per line (the format ``evo`` reads), with
z = 0 and the orientation a rotation about z by the heading.
"""
from __future__ import annotations

import json
import math
import os
import time
from pathlib import Path

import numpy as np


def tum_lines(t_s: np.ndarray, pos_m: np.ndarray, heading_rad: np.ndarray) -> str:
    half = np.asarray(heading_rad) / 2.0
    return "".join(
        f"{t:.6f} {x:.6f} {y:.6f} 0.000000 0.000000 0.000000 {math.sin(h):.9f} {math.cos(h):.9f}\n"
        for t, (x, y), h in zip(t_s, pos_m, half)
    )


class AppendOnlyFile:
    """A file opened for appending, text or bytes, flushed on demand and on close."""

    def __init__(self, path: Path, binary: bool = False) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "ab" if binary else "a", buffering=1 << 16)

    def write(self, data: str | bytes) -> None:
        self._file.write(data)

    def write_json(self, record: dict) -> None:
        self._file.write(json.dumps(record, separators=(",", ":")) + "\n")

    def flush(self) -> None:
        self._file.flush()
        os.fsync(self._file.fileno())

    def close(self) -> None:
        if not self._file.closed:
            self.flush()
            self._file.close()


def capture_path(log_dir: Path, started_utc: float) -> Path:
    """Where one daemon run keeps its raw serial bytes: a file per run, so each imports as
    one recording with its own device clock."""
    return Path(log_dir) / f"capture-{time.strftime('%Y%m%dT%H%M%SZ', time.gmtime(started_utc))}.bin"
