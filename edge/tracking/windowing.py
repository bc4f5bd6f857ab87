"""Windows of L consecutive samples: how the stream is cut for the model.

At test time and in the daemon the windows do not overlap (stride L) and the recurrent
state runs across all of them; training cuts the same way within each chunk.
"""
from __future__ import annotations

import numpy as np


def window_starts(n: int, window: int, stride: int | None = None, offset: int = 0) -> np.ndarray:
    """First index of every complete window in a sequence of ``n`` samples."""
    stride = stride or window
    if n - offset < window:
        return np.zeros(0, dtype=np.int64)
    return np.arange(offset, n - window + 1, stride, dtype=np.int64)


class WindowAssembler:
    """Collects streamed samples into complete windows of ``window`` samples."""

    def __init__(self, window: int) -> None:
        self.window = window
        self._parts: list[np.ndarray] = []
        self._fill = 0

    @property
    def pending(self) -> int:
        """Samples waiting for their window to complete."""
        return self._fill

    def push(self, samples: np.ndarray):
        """Yield each complete window (a block of ``window`` samples) these samples finish."""
        start = 0
        while start < len(samples):
            take = min(self.window - self._fill, len(samples) - start)
            self._parts.append(samples[start : start + take])
            self._fill += take
            start += take
            if self._fill == self.window:
                block = np.concatenate(self._parts)
                self._parts, self._fill = [], 0
                yield block

    def drop(self) -> int:
        """Discard the partial window; returns how many samples it held."""
        dropped, self._parts, self._fill = self._fill, [], 0
        return dropped
