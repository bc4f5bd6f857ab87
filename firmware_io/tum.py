"""TUM trajectory files: ``timestamp tx ty tz qx qy qz qw`` per line, the format evo reads.

The daemon writes its poses in it, and reference systems (LiDAR SLAM, motion capture)
export their ground truth in it.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np


class TumFormatError(ValueError):
    """A file is not a TUM trajectory; the message names the file and the line."""


def read_tum(path: Path | str) -> np.ndarray:
    """(N, 8) array of a TUM trajectory file; ``#`` starts a comment."""
    try:
        table = np.loadtxt(path, ndmin=2, comments="#")
    except ValueError as exc:
        raise TumFormatError(f"{path}: not a TUM trajectory ({exc})") from None
    if table.shape[1] != 8:
        raise TumFormatError(f"{path}: {table.shape[1]} columns per line; TUM has 8 (timestamp tx ty tz qx qy qz qw)")
    return table
