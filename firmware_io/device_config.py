"""Configure a CH110 over its ASCII command set, for both firmware generations.

Old firmware speaks ``AT+...`` commands; firmware 1.5.5 and newer speaks ``LOG ...`` and
``SERIALCONFIG``. Like the vendor tools, every change is made with the binary stream
switched off (retried, since the reply is buried in frames), the reply checked for "OK"
after dropping non-printable bytes, and the stream switched back on.
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass

from firmware_io.link import SerialLink

log = logging.getLogger(__name__)

GENERATIONS = ("at", "log")


class DeviceNotAnswering(RuntimeError):
    """The device gave no "OK" to a command; the message names the command and port."""


@dataclass(frozen=True)
class CommandSet:
    stream_off: str
    stream_on: str
    version: str
    rate: str  # formatted with hz= and period_s=
    baud: str  # formatted with baud=
    packets: str | None  # formatted with packets=
    apply: tuple[str, ...]  # what makes rate changes take effect and persist


COMMANDS = {
    "at": CommandSet(
        stream_off="AT+EOUT=0",
        stream_on="AT+EOUT=1",
        version="AT+INFO",
        rate="AT+ODR={hz:d}",
        baud="AT+BAUD={baud:d}",
        packets="AT+SETPTL={packets}",
        apply=("AT+RST",),
    ),
    "log": CommandSet(
        stream_off="LOG DISABLE",
        stream_on="LOG ENABLE",
        version="LOG VERSION",
        rate="LOG HI91 ONTIME {period_s:g}",
        baud="SERIALCONFIG {baud:d}",
        packets=None,
        apply=("SAVECONFIG",),
    ),
}


def printable(data: bytes) -> str:
    return bytes(b for b in data if 32 <= b < 127 or b in (10, 13)).decode("ascii")


class DeviceConfigurator:
    def __init__(
        self,
        link: SerialLink,
        generation: str = "auto",
        reply_timeout_s: float = 0.5,
        retries: int = 3,
        settle_s: float = 0.2,
    ) -> None:
        if generation not in ("auto", *GENERATIONS):
            raise ValueError(f"firmware generation {generation!r}: expected auto, at or log")
        self.link = link
        self.generation = generation
        self.reply_timeout_s = reply_timeout_s
        self.retries = retries
        self.settle_s = settle_s
        self.last_raw = b""  # every byte read while waiting for the last reply

    def command(self, text: str, retries: int | None = None) -> str:
        """Send one command line and return the reply text; raises if no "OK" comes."""
        for attempt in range(1, (retries or self.retries) + 1):
            self.link.write(text.encode("ascii") + b"\r\n")
            reply = self._read_reply()
            if "OK" in reply:
                log.debug("%s -> %r", text, reply.strip())
                return reply
            log.debug("%s: no OK on attempt %d (%r)", text, attempt, reply.strip())
        raise DeviceNotAnswering(f"device on {self.link.path} did not answer {text!r} with OK after {retries or self.retries} tries")

    def detect_generation(self) -> str:
        """Which command set the device speaks: stop the stream in each and see which answers."""
        if self.generation != "auto":
            return self.generation
        for generation in ("log", "at"):
            try:
                self.command(COMMANDS[generation].stream_off, retries=2)
            except DeviceNotAnswering:
                continue
            self.generation = generation
            log.info("device on %s speaks the %s command set", self.link.path, generation)
            return generation
        raise DeviceNotAnswering(
            f"device on {self.link.path} answered neither LOG nor AT commands: check the port, baud and power"
        )

    def configure(self, rate_hz: int | None = None, baud: int | None = None, packets: str | None = None) -> bytes:
        """Apply the requested settings with the stream off, then switch it back on.

        Returns the bytes that came with the reply to the final stream-on: the first frames
        of the stream, which a reader feeds its decoder before reading on.
        """
        commands = COMMANDS[self.detect_generation()]
        self.command(commands.stream_off)
        time.sleep(self.settle_s)
        self.link.discard_input()
        if rate_hz is not None:
            self.command(commands.rate.format(hz=int(rate_hz), period_s=1.0 / rate_hz))
        if packets is not None:
            if commands.packets is None:
                raise ValueError(f"the {self.generation} command set cannot choose packets; it always sends 0x91")
            self.command(commands.packets.format(packets=packets))
        if rate_hz is not None:
            for line in commands.apply:
                self.command(line)
        if baud is not None and baud != self.link.baud:
            self.command(commands.baud.format(baud=int(baud)))
            for line in commands.apply:
                self.command(line)
            self.link.close()
            self.link.baud = int(baud)
        self.command(commands.stream_on)
        return self.last_raw

    def version(self) -> str:
        commands = COMMANDS[self.detect_generation()]
        self.command(commands.stream_off)
        time.sleep(self.settle_s)
        self.link.discard_input()
        reply = self.command(commands.version)
        self.command(commands.stream_on)
        return reply.replace("OK", "").strip()

    def set_streaming(self, on: bool) -> None:
        commands = COMMANDS[self.detect_generation()]
        self.command(commands.stream_on if on else commands.stream_off)

    def _read_reply(self) -> str:
        deadline = time.monotonic() + self.reply_timeout_s
        received = b""
        while time.monotonic() < deadline:
            received += self.link.read()
            text = printable(received)
            if "OK" in text or "ERR" in text:
                # Take what follows on the same line too.
                time.sleep(0.01)
                received += self.link.read()
                break
        self.last_raw = received
        return printable(received)
