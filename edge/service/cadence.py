"""When the daemon's loop decodes the bytes it holds and when it sends a status.

Both are decisions about time alone, so they take the time as an argument: the daemon
passes its monotonic clock, a test any times it likes.
"""
from __future__ import annotations

import math

from firmware_io.protocol import IMUSOL_FRAME_LEN


class DecodeBatch:
    """Bytes read but not yet decoded. A CH110 at 200 Hz arrives a frame per read, and each
    decode and push costs about 0.1 ms of numpy overhead: frame by frame that was 20 ms a
    window. So the bytes are decoded once they can complete the next sample wanted (a
    window's last, a pose's), or ``batch_s`` after the last decode."""

    def __init__(self, batch_s: float, now_s: float) -> None:
        self.batch_s = batch_s
        self.pending = bytearray()
        self.arrived_s = 0.0  # when the newest pending bytes arrived
        self._since_s = now_s  # the last decode

    def add(self, chunk: bytes, arrived_s: float) -> None:
        self.pending += chunk
        self.arrived_s = arrived_s

    def wait_s(self, now_s: float) -> float:
        """How long the loop may sleep before these bytes are due (inf with none pending)."""
        return self._since_s + self.batch_s - now_s if self.pending else math.inf

    def due(self, now_s: float, samples_wanted: int) -> bool:
        return bool(self.pending) and (len(self.pending) >= samples_wanted * IMUSOL_FRAME_LEN
                                       or now_s - self._since_s >= self.batch_s)

    def take(self, now_s: float) -> bytes:
        data = bytes(self.pending)
        self.pending.clear()
        self._since_s = now_s
        return data

    def bytes_wanted(self, samples_wanted: int) -> int:
        """What the serial reader should hand over next: the rest of the wanted samples."""
        return max(1, samples_wanted * IMUSOL_FRAME_LEN - len(self.pending))


class StatusCadence:
    """One status per ``interval_s`` on average. A status rides with a window published
    within half an interval of its time (one wake for both), else goes out alone at the end
    of that half; so no two are more than two intervals apart while the loop runs. A loop
    held up past its next status starts the cadence afresh instead of sending a burst."""

    def __init__(self, interval_s: float, now_s: float) -> None:
        self.interval_s = interval_s
        self.slack_s = interval_s / 2
        self.next_s = now_s

    def wait_s(self, now_s: float) -> float:
        """How long the loop may sleep before a status is due without a window."""
        return self.next_s + self.slack_s - now_s

    def due(self, now_s: float, with_window: bool) -> bool:
        return now_s >= self.next_s + self.slack_s or (with_window and now_s >= self.next_s - self.slack_s)

    def sent(self, now_s: float) -> None:
        self.next_s += self.interval_s
        if self.next_s < now_s:
            self.next_s = now_s + self.interval_s
