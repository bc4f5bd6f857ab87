"""A serial link to a CH110 that survives the device going away and coming back.

Reads block in the kernel (select with a timeout), never spin. When the port vanishes
(USB unplugged, emulator restarted) the link closes it, waits with exponential backoff,
and reopens the same path, which may be a symlink re-pointed at a new device.
"""
from __future__ import annotations

import logging
import os
import threading
import time

import serial

from firmware_io.protocol import IMUSOL_FRAME_LEN

log = logging.getLogger(__name__)

DEFAULT_BAUD = 921600
BITS_PER_BYTE = 10  # 8N1: start bit, 8 data bits, stop bit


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
        backoff_initial_s: float = 0.1,
        backoff_max_s: float = 2.0,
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
        if self._port is None and not self._try_reopen():
            return b""
        try:
            first = self._port.read(1)
            if not first:
                return b""
            waiting = self._port.in_waiting
            return first + (self._port.read(min(waiting, max_bytes - 1)) if waiting else b"")
        except (serial.SerialException, OSError) as exc:
            self._lost(exc)
            return b""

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


def wait_for_path(path: str, timeout_s: float) -> bool:
    """Poll (at 20 Hz) until a device path exists; used before the first open."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if os.path.exists(path):
            return True
        time.sleep(0.05)
    return os.path.exists(path)
