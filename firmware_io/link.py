"""A serial link to a CH110 that survives the device going away and coming back, and a
reader that keeps it drained on its own thread.

Reads block in the kernel (select with a timeout), never spin. When the port vanishes
(USB unplugged, emulator restarted) the link closes it, polls the path (backoff capped at
0.1 s, so a returning device loses at most that much of what it sends), and reopens the
same path, which may be a symlink re-pointed at a new device.
"""
from __future__ import annotations

import logging
import math
import os
import queue
import select
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import serial

from firmware_io.protocol import IMUSOL_FRAME_LEN

log = logging.getLogger(__name__)

DEFAULT_BAUD = 921600
BITS_PER_BYTE = 10  # 8N1: start bit, 8 data bits, stop bit
# What Linux's tty layer (N_TTY) holds unread, and the most one read returns. The driver's
# flip buffer behind it holds more (a pty 12-20 KB in all here, depending on the writes; the
# kernel lets a USB serial adapter's or a UART's hold up to 64 KB), but the reader never naps
# for more than half of N_TTY's (0.12 s at 200 Hz of IMUSOL frames): the rest is its margin
# for being held up.
TTY_BUFFER_BYTES = 4096
RATE_SPAN_S = 0.02  # the shortest span over which the reader measures the stream's rate
RATE_MEMORY_S = 10.0  # how long a faster rate seen keeps shortening the naps


def max_frame_rate_hz(baud: int, frame_bytes: int = IMUSOL_FRAME_LEN) -> float:
    return baud / (frame_bytes * BITS_PER_BYTE)


def check_baud(rate_hz: float, baud: int, frame_bytes: int = IMUSOL_FRAME_LEN) -> str | None:
    """A warning when ``rate_hz`` frames of ``frame_bytes`` do not fit the baud, else None."""
    capacity = max_frame_rate_hz(baud, frame_bytes)
    if rate_hz > capacity:
        return (
            f"{baud} baud carries at most {capacity:.0f} frames/s of {frame_bytes} bytes, "
            f"below the configured {rate_hz:g} Hz: frames will be lost; use 460800 or 921600 baud"
        )
    return None


class SerialLink:
    """Owns one serial port by path; ``read()`` returns what arrived, or b"" on timeout."""

    def __init__(
        self,
        path: str,
        baud: int = DEFAULT_BAUD,
        read_timeout_s: float = 0.05,
        backoff_initial_s: float = 0.02,
        backoff_max_s: float = 0.1,
        stop: threading.Event | None = None,
    ) -> None:
        self.path = path
        self.baud = baud
        self.read_timeout_s = read_timeout_s
        self.backoff_initial_s = backoff_initial_s
        self.backoff_max_s = backoff_max_s
        self.stop = stop or threading.Event()
        self.reconnects = 0
        self.disconnects = 0
        self._port: serial.Serial | None = None
        self._backoff_s = backoff_initial_s
        self._ever_opened = False

    @property
    def connected(self) -> bool:
        return self._port is not None

    def open(self) -> None:
        """Open now or raise ``serial.SerialException`` naming the path."""
        port = serial.Serial()
        port.port = self.path
        port.baudrate = self.baud
        port.timeout = self.read_timeout_s
        port.write_timeout = 1.0
        port.open()
        self._port = port
        if self._ever_opened:
            self.reconnects += 1
            log.info("serial %s reopened (reconnect %d)", self.path, self.reconnects)
        self._ever_opened = True
        self._backoff_s = self.backoff_initial_s

    def read(self, max_bytes: int = 4096) -> bytes:
        """What has arrived, waiting up to ``read_timeout_s`` for the first byte.

        One select and one read on the port's descriptor (pyserial opened it non-blocking):
        pyserial's own read takes two of each and an ioctl for the same bytes, and the reader
        wakes for this 50 times a second with the 50 Hz odometry."""
        if self._port is None and not self._try_reopen():
            return b""
        try:
            ready, _, _ = select.select([self._port.fd], [], [], self.read_timeout_s)
            if not ready:
                return b""
            data = os.read(self._port.fd, max_bytes)
        except (BlockingIOError, InterruptedError):
            return b""
        except (serial.SerialException, OSError, ValueError) as exc:  # ValueError: the port closed under us
            self._lost(exc)
            return b""
        if not data:  # readable yet empty: Linux's sign of a device that went away
            self._lost(OSError("the device reports data but returned none (disconnected?)"))
        return data

    def write(self, data: bytes) -> None:
        if self._port is None and not self._try_reopen():
            raise serial.SerialException(f"serial port {self.path} is not connected")
        try:
            self._port.write(data)
            self._port.flush()
        except (serial.SerialException, OSError) as exc:
            self._lost(exc)
            raise serial.SerialException(f"write to {self.path} failed: {exc}") from exc

    def discard_input(self) -> None:
        if self._port is not None:
            self._port.reset_input_buffer()

    def close(self) -> None:
        if self._port is not None:
            try:
                self._port.close()
            finally:
                self._port = None

    def __enter__(self) -> "SerialLink":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _lost(self, exc: Exception) -> None:
        self.disconnects += 1
        log.warning("serial %s lost (%s); reconnecting", self.path, exc)
        self.close()

    def _try_reopen(self) -> bool:
        try:
            self.open()
            return True
        except (serial.SerialException, OSError) as exc:
            log.debug("serial %s not available (%s); retry in %.2f s", self.path, exc, self._backoff_s)
            self.stop.wait(self._backoff_s)
            self._backoff_s = min(self._backoff_s * 2.0, self.backoff_max_s)
            return False


class StreamRate:
    """The rate at which a stream's bytes arrive, as the naps between reads should assume it.

    Bytes are counted over spans of at least ``RATE_SPAN_S`` (one read's bytes measure a
    frame's burst, not the stream), and a read is at most N_TTY's 4 KB whatever waits behind
    it, so the bytes of the reads that drain a backlog count in the same span. The fastest
    rate seen decays over ``RATE_MEMORY_S``: a stream that pauses (a stall, an emulator at
    20x losing its core for a moment) must not make the naps nominal again just as it
    resumes. Rates under 1.5 x ``nominal_bps`` count as nominal (frames make a short span
    look a little fast now and then). ``nap_bps`` is None until a span has been measured.
    """

    def __init__(self, nominal_bps: float, now_s: float) -> None:
        self.nominal_bps = nominal_bps
        self.peak_bps: float | None = None
        self._bytes = 0
        self._since_s = now_s

    def add(self, nbytes: int, now_s: float, more_waiting: bool = False) -> None:
        """A read's bytes; ``more_waiting`` when it came back full, so that the span goes on
        until the backlog is drained."""
        self._bytes += nbytes
        span_s = now_s - self._since_s
        if span_s < RATE_SPAN_S or more_waiting:
            return
        seen_bps = self._bytes / span_s
        decayed_bps = 0.0 if self.peak_bps is None else self.peak_bps * math.exp(-span_s / RATE_MEMORY_S)
        self.peak_bps = max(seen_bps, decayed_bps)
        self._bytes, self._since_s = 0, now_s

    @property
    def nap_bps(self) -> float | None:
        if self.peak_bps is None:
            return None
        return self.peak_bps if self.peak_bps > 1.5 * self.nominal_bps else self.nominal_bps


@dataclass
class ReaderStats:
    overrun_bytes: int = 0  # read but dropped: the consumer fell this far behind
    queued_bytes: int = 0
    stalls: int = 0  # times the stream went quiet while connected
    restarts: int = 0  # restart attempts on a stalled device
    restart_failures: int = 0
    stalled: bool = False


class StreamBoundary(bytes):
    """The type of ``STREAM_RESTARTED``: empty bytes, known by identity."""


# Handed over by ``SerialReader`` between the last bytes before a reconnect and the first
# after: what follows may come from another device at the same path.
STREAM_RESTARTED = StreamBoundary()


class SerialReader:
    """Reads a ``SerialLink`` on its own thread into a bounded queue, so that a model step
    never leaves the kernel's small buffer to overflow.

    Bytes are handed over once there are ``wanted_bytes`` of them (the consumer sets it to
    what completes the next sample it has a use for) or the oldest has waited ``hold_s``:
    a CH110 sends a frame every 5 ms, and a hand-over per frame woke the consumer 200 times
    a second for nothing. Each hand-over carries the time its last bytes arrived. Knowing
    the stream's ``bytes_per_s``, the reader also naps until shortly (``early_s``) before
    the wanted bytes are due instead of waking for every frame on the way (a read and a
    wake-up cost a fraction of a millisecond of CPU each), but never so long that the tty's buffer fills,
    also when the stream comes faster than ``bytes_per_s`` (an emulator at 4x or 20x; see
    ``StreamRate``). A read that comes back full means more waits: the next read follows at
    once.

    The consumer calls ``frames_seen()`` whenever frames decode. Connected but without
    frames for ``stall_s``, the stream counts as stalled: the reader warns and calls
    ``restart(link)`` (every ``stall_s`` until frames come), which re-enables the device
    and returns the bytes that came with its reply. After the port is reopened the reader
    hands over ``STREAM_RESTARTED`` ahead of the new bytes, then calls ``reopened(link)`` (the
    daemon configures the device again, as at start) and hands over the bytes of its reply.
    Only this thread touches the link.

    Time is ``clock()`` (monotonic seconds) and naps are ``link.stop.wait``: a link that
    models a port in simulated time drives every decision above without real time passing.
    """

    def __init__(self, link: SerialLink, max_queued_bytes: int = 8 << 20, stall_s: float = 1.0,
                 restart: Callable[[SerialLink], bytes] | None = None, hold_s: float = 0.1,
                 bytes_per_s: float | None = None, early_s: float = 0.001,
                 clock: Callable[[], float] = time.monotonic, reopened: Callable[[SerialLink], bytes] | None = None) -> None:
        self.link = link
        self.clock = clock
        self.max_queued_bytes = max_queued_bytes
        self.hold_s = hold_s
        self.bytes_per_s = bytes_per_s
        self.early_s = early_s
        self.wanted_bytes = 1
        self.stall_s = stall_s
        self.restart = restart
        self.reopened = reopened
        self._reconnects = link.reconnects
        self.stats = ReaderStats()
        self._chunks: queue.SimpleQueue[tuple[bytes, float]] = queue.SimpleQueue()
        self._lock = threading.Lock()
        self._frames_at = clock()
        self._connected_at: float | None = None
        self._restart_at = 0.0
        self._thread = threading.Thread(target=self.run, name="serial-reader", daemon=True)

    def start(self, first: bytes = b"") -> None:
        """Read on the reader's own thread, ``first`` handed over ahead of what it reads."""
        if first:
            self._put(first)
        self._thread.start()

    def join(self, timeout_s: float = 2.0) -> None:
        self._thread.join(timeout_s)

    def get(self, timeout_s: float = 0.05) -> tuple[bytes, float]:
        """What arrived and when (monotonic s), or (b"", now) after ``timeout_s``."""
        try:
            chunk, arrived_s = self._chunks.get(timeout=timeout_s)
        except queue.Empty:
            return b"", self.clock()
        with self._lock:
            self.stats.queued_bytes -= len(chunk)
        return chunk, arrived_s

    def wake(self) -> None:
        """Make the consumer's waiting ``get`` return now, with no bytes: something other than
        the port has work for it (a model step finished, a query came)."""
        self._chunks.put((b"", self.clock()))

    def frames_seen(self) -> None:
        self._frames_at = self.clock()
        if self.stats.stalled:
            self.stats.stalled = False
            log.warning("serial %s: frames again", self.link.path)

    def _put(self, chunk: bytes, arrived_s: float | None = None) -> None:
        with self._lock:
            if self.stats.queued_bytes + len(chunk) > self.max_queued_bytes:
                self.stats.overrun_bytes += len(chunk)
                return
            self.stats.queued_bytes += len(chunk)
        self._chunks.put((chunk, self.clock() if arrived_s is None else arrived_s))

    def run(self) -> None:
        """Read until the link's ``stop`` is set, on the calling thread (``start`` gives it one)."""
        held, held_since_s = bytearray(), 0.0
        rate = StreamRate(self.bytes_per_s, self.clock()) if self.bytes_per_s else None
        backlog = False
        while not self.link.stop.is_set():
            if rate and rate.nap_bps and not backlog and self.link.connected and not self.stats.stalled:
                nap_s = (self.wanted_bytes - len(held)) / rate.nap_bps - self.early_s
                if held:
                    nap_s = min(nap_s, held_since_s + self.hold_s - self.clock())
                if nap_s > 0:
                    self.link.stop.wait(min(nap_s, TTY_BUFFER_BYTES / 2 / rate.nap_bps))
            chunk = self.link.read(TTY_BUFFER_BYTES)
            now = self.clock()
            if self.link.reconnects != self._reconnects:  # what was held came before: it went when the port dropped
                self._reconnects = self.link.reconnects
                if held:
                    self._put(bytes(held), now)
                    held.clear()
                self._chunks.put((STREAM_RESTARTED, now))
                chunk += self._on_reopen()
            backlog = len(chunk) >= TTY_BUFFER_BYTES - 1  # N_TTY keeps a byte of its 4 KB free
            if rate:
                rate.add(len(chunk), now, more_waiting=backlog)
            if chunk:
                if not held:
                    held_since_s = now
                held += chunk
            quiet_s = now - max(self._frames_at, self._connected_at or now)
            stalling = self.link.connected and quiet_s > self.stall_s and now - self._restart_at >= self.stall_s
            # What is held goes first when the port drops or a restart brings its own bytes.
            if held and (len(held) >= self.wanted_bytes or now - held_since_s >= self.hold_s or not self.link.connected or stalling):
                self._put(bytes(held), now)
                held.clear()
            if not self.link.connected:
                self._connected_at = None
                continue
            if self._connected_at is None:
                self._connected_at = now
            if stalling:
                self._on_stall(quiet_s)
        if held:  # stopping: nothing read is left behind
            self._put(bytes(held), self.clock())

    def _on_reopen(self) -> bytes:
        if self.reopened is None:
            return b""
        try:
            return self.reopened(self.link)
        except (RuntimeError, OSError) as exc:  # no answer, or the port went again: stream as it is
            log.warning("serial %s reopened, but configuring it failed: %s", self.link.path, exc)
            return b""

    def _on_stall(self, quiet_s: float) -> None:
        if not self.stats.stalled:
            self.stats.stalled = True
            self.stats.stalls += 1
            log.warning("serial %s: connected but no frames for %.1f s%s", self.link.path, quiet_s,
                        "; re-enabling the device's output" if self.restart else "")
        self._restart_at = self.clock()
        if self.restart is None:
            return
        self.stats.restarts += 1
        try:
            first = self.restart(self.link)
        except (RuntimeError, OSError) as exc:  # no answer, or the port went: try again later
            self.stats.restart_failures += 1
            log.warning("serial %s: restarting the stream failed: %s", self.link.path, exc)
            return
        if first:
            self._put(first)
        self._restart_at = self.clock()

