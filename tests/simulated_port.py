"""A serial port in simulated time, for the reader's logic about rates and naps.

Frames arrive on a schedule of their own; the kernel holds at most ``capacity_bytes`` and
loses whole frames beyond it (a pty here holds 12-20 KB, depending on the writes); a read
returns at most what N_TTY hands over at once (4 KB less the byte it keeps free), waits
for the first byte up to the link's read timeout, and costs ``read_cost_s``; a nap on the
link's ``stop`` only moves the clock. ``held_up`` intervals are times the reader's thread
cannot run (a busy interpreter): a read due inside one happens at its end. Nothing here
depends on how fast the machine is.
"""
from __future__ import annotations

from collections.abc import Callable

import numpy as np

from firmware_io.link import TTY_BUFFER_BYTES
from firmware_io.protocol import IMUSOL_FRAME_LEN, encode_imusol_frames
from firmware_io.recording import to_samples
from conftest import synthetic_recording


class SimulatedClock:
    def __init__(self) -> None:
        self.now_s = 0.0

    def __call__(self) -> float:
        return self.now_s


class SimulatedStop:
    """The link's stop event: ``wait`` moves the clock instead of sleeping."""

    def __init__(self, clock: SimulatedClock) -> None:
        self.clock = clock
        self._set = False

    def is_set(self) -> bool:
        return self._set

    def set(self) -> None:
        self._set = True

    def wait(self, timeout_s: float) -> bool:
        if not self._set:
            self.clock.now_s += max(0.0, timeout_s)
        return self._set


class SimulatedPort:
    """What ``SerialReader`` needs of a ``SerialLink``: ``read``, ``stop``, ``connected``, ``path``, ``reconnects``.

    Frame ``k`` (``frames[k]``, bytes) arrives at ``arrivals_s[k]``. Once the last has
    arrived and been read, and ``quiet_s`` passed, the port sets ``stop``. ``on_data`` is
    called with each read that returns bytes: the consumer's ``frames_seen``, as if it
    decoded them at once."""

    path = "simulated"
    connected = True
    reconnects = 0

    def __init__(self, frames: list[bytes], arrivals_s: np.ndarray, capacity_bytes: int = 12_000,
                 read_timeout_s: float = 0.05, read_cost_s: float = 20e-6,
                 held_up: list[tuple[float, float]] = (), quiet_s: float = 0.5) -> None:
        self.clock = SimulatedClock()
        self.stop = SimulatedStop(self.clock)
        self.frames = frames
        self.arrivals_s = np.asarray(arrivals_s, dtype=float)
        self.capacity_bytes = capacity_bytes
        self.read_timeout_s = read_timeout_s
        self.read_cost_s = read_cost_s
        self.held_up = sorted(held_up)
        self.quiet_s = quiet_s
        self.on_data: Callable[[], None] = lambda: None
        self.accepted: list[int] = []  # frames the kernel took, in order
        self.lost: list[int] = []  # frames that found it full
        self.read_times_s: list[float] = []
        self._waiting = bytearray()
        self._next = 0

    def read(self, max_bytes: int = TTY_BUFFER_BYTES) -> bytes:
        for start, end in self.held_up:
            if start <= self.clock.now_s < end:
                self.clock.now_s = end
        self._arrive()
        if not self._waiting:
            due = self.arrivals_s[self._next] if self._next < len(self.frames) else np.inf
            self.clock.now_s = min(due, self.clock.now_s + self.read_timeout_s)
            self._arrive()
        self.read_times_s.append(self.clock.now_s)
        if not self._waiting:
            if self._next == len(self.frames) and self.clock.now_s >= self.arrivals_s[-1] + self.quiet_s:
                self.stop.set()
            return b""
        count = min(max_bytes, TTY_BUFFER_BYTES - 1, len(self._waiting))
        data = bytes(self._waiting[:count])
        del self._waiting[:count]
        self.clock.now_s += self.read_cost_s
        self.on_data()
        return data

    def _arrive(self) -> None:
        while self._next < len(self.frames) and self.arrivals_s[self._next] <= self.clock.now_s:
            frame = self.frames[self._next]
            if len(self._waiting) + len(frame) > self.capacity_bytes:
                self.lost.append(self._next)
            else:
                self._waiting += frame
                self.accepted.append(self._next)
            self._next += 1

    def accepted_bytes(self) -> bytes:
        return b"".join(self.frames[k] for k in self.accepted)


def ch110_stream(seconds: float, speed: float = 1.0, rate_hz: float = 200.0,
                 pauses: list[tuple[float, float]] = ()) -> tuple[list[bytes], np.ndarray, np.ndarray]:
    """A CH110's 0x91 frames of a synthetic recording streamed at ``speed`` times real time,
    none sent over ``pauses`` (device time (start, duration)), as the emulator's stalls:
    (frames, their wall arrival times, their device times)."""
    recording = synthetic_recording(seconds=seconds, rate_hz=rate_hz)
    sent = np.ones(len(recording.t_s), dtype=bool)
    for start, duration in pauses:
        sent &= ~((recording.t_s >= start) & (recording.t_s < start + duration))
    data = encode_imusol_frames(to_samples(recording)[sent], np.rint(recording.t_s[sent] * 1000).astype(np.int64))
    frames = [data[k : k + IMUSOL_FRAME_LEN] for k in range(0, len(data), IMUSOL_FRAME_LEN)]
    return frames, recording.t_s[sent] / speed, recording.t_s[sent]
