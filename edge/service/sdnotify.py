"""systemd notification (``Type=notify``): READY=1 once, WATCHDOG=1 from the processing loop.

Without ``$NOTIFY_SOCKET`` (not under systemd) every call does nothing. Sends never block:
a notification that finds the socket's queue full is dropped, because the tracking loop
must not wait on its supervisor.
"""
from __future__ import annotations

import os
import socket
import time


class Notifier:
    def __init__(self) -> None:
        address = os.environ.get("NOTIFY_SOCKET")
        self._socket = None
        if address:
            self._address = "\0" + address[1:] if address.startswith("@") else address
            self._socket = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
            self._socket.setblocking(False)
        usec = int(os.environ.get("WATCHDOG_USEC", "0") or 0)
        self.watchdog_interval_s = usec / 1e6 / 2 if usec else None
        self._last_ping = 0.0

    def _send(self, message: str) -> None:
        if self._socket is not None:
            try:
                self._socket.sendto(message.encode(), self._address)
            except OSError:
                pass

    def ready(self, status: str = "") -> None:
        self._send("READY=1" + (f"\nSTATUS={status}" if status else ""))

    def stopping(self) -> None:
        self._send("STOPPING=1")

    def watchdog(self) -> None:
        """Ping at most every half watchdog interval; call it after real progress."""
        if self.watchdog_interval_s is None:
            return
        now = time.monotonic()
        if now - self._last_ping >= self.watchdog_interval_s / 2:
            self._send("WATCHDOG=1")
            self._last_ping = now

    def status(self, text: str) -> None:
        self._send(f"STATUS={text}")

    def close(self) -> None:
        if self._socket is not None:
            self._socket.close()
