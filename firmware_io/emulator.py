"""A CH110 on a pseudo-terminal: streams a recording as 0x91 frames and answers commands.

The emulator owns the master side of a pty and points a symlink at the slave device, so
a reader opens it with pyserial exactly as it would open ``/dev/ttyUSB0``. Frames go out
at the configured rate in emulated device time, paced by the wall clock times a speed
factor, or as fast as the reader drains the pty. It answers both firmware command sets
and can inject faults: garbage bytes, corrupted CRCs, dropped frames, stalls, and
disconnects (the pty vanishes and a new one appears behind the same symlink).
"""
from __future__ import annotations

import array
import fcntl
import logging
import os
import select
import termios
import threading
import time
import tty
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from firmware_io.protocol import HI83_FRAME_LEN, IMUSOL_FRAME_LEN, encode_hi83_frames, encode_imusol_frames
from firmware_io.recording import Recording, to_samples

log = logging.getLogger(__name__)

BLOCK_FRAMES = 32
READER_SETTLE_S = 0.1
DRAINED_QUIET_S = 0.15
# The packets it can send (AT+SETPTL=<key>): encoder and frame length.
PACKETS = {"91": (encode_imusol_frames, IMUSOL_FRAME_LEN), "83": (encode_hi83_frames, HI83_FRAME_LEN)}


class FaultSpecError(ValueError):
    pass


@dataclass(frozen=True)
class FaultSpec:
    """Faults to inject. Text form: comma-separated ``key=value``::

        garbage=0.01,crc=0.005,drop=0.01,stall=20:1.5,disconnect=40:2,mute=60,seed=7

    ``garbage``, ``crc`` and ``drop`` are per-frame probabilities; ``stall=AT:DUR`` stops
    output for DUR seconds of device time starting AT seconds into the stream (the frames
    are lost, device time runs on); ``disconnect=AT:DUR`` removes the device for DUR
    seconds; ``mute=AT`` switches the output off at AT, as a power cycle with a saved
    disabled configuration does, until a host enables it again. ``stall``, ``disconnect``
    and ``mute`` may repeat.
    """

    garbage: float = 0.0
    crc: float = 0.0
    drop: float = 0.0
    stalls: tuple[tuple[float, float], ...] = ()
    disconnects: tuple[tuple[float, float], ...] = ()
    mutes: tuple[float, ...] = ()
    seed: int = 0

    @classmethod
    def parse(cls, text: str | None) -> "FaultSpec":
        if not text:
            return cls()
        values: dict = {"stalls": [], "disconnects": [], "mutes": []}
        for item in text.split(","):
            key, sep, value = item.strip().partition("=")
            if not sep:
                raise FaultSpecError(f"fault {item!r}: expected key=value")
            try:
                if key in ("garbage", "crc", "drop"):
                    p = float(value)
                    if not 0.0 <= p <= 1.0:
                        raise ValueError
                    values[key] = p
                elif key in ("stall", "disconnect"):
                    at, colon, dur = value.partition(":")
                    window = (float(at), float(dur))
                    if not colon or window[0] < 0 or window[1] <= 0:
                        raise ValueError
                    values[key + "s"].append(window)
                elif key == "mute":
                    at = float(value)
                    if not at >= 0:
                        raise ValueError
                    values["mutes"].append(at)
                elif key == "seed":
                    values["seed"] = int(value)
                else:
                    raise FaultSpecError(f"unknown fault {key!r}; known: garbage, crc, drop, stall, disconnect, mute, seed")
            except ValueError as exc:
                if isinstance(exc, FaultSpecError):
                    raise
                expected = "a probability in [0, 1]" if key in ("garbage", "crc", "drop") else "AT:DURATION seconds"
                if key == "seed":
                    expected = "an integer"
                elif key == "mute":
                    expected = "AT seconds"
                raise FaultSpecError(f"fault {key}={value!r}: expected {expected}") from None
        values["stalls"] = tuple(sorted(values["stalls"]))
        values["disconnects"] = tuple(sorted(values["disconnects"]))
        values["mutes"] = tuple(sorted(values["mutes"]))
        return cls(**values)


@dataclass
class EmulatorStats:
    frames_sent: int = 0
    frames_dropped: int = 0
    frames_corrupted: int = 0
    frames_stalled: int = 0
    mutes: int = 0
    garbage_bytes: int = 0
    overrun_bytes: int = 0
    # How late (wall s) the emulator itself was with the frames the pty could not take: a
    # starved emulator catches up in a burst that no UART could deliver, so an overrun
    # that follows is the host's, not the reader's.
    overrun_late_s_max: float = 0.0
    disconnects: int = 0
    commands: list[str] = field(default_factory=list)


class _Pty:
    """One pseudo-terminal pair with the symlink pointed at its slave."""

    def __init__(self, link_path: str) -> None:
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)  # no echo, no CR/LF translation: a byte pipe like a UART
        # Taken before the link exists, so before any reader can have configured the port.
        self.attrs_as_created = termios.tcgetattr(self.slave)
        os.set_blocking(self.master, False)
        self.device = os.ttyname(self.slave)
        tmp = f"{link_path}.{os.getpid()}.tmp"
        if os.path.lexists(tmp):
            os.unlink(tmp)
        os.symlink(self.device, tmp)
        os.replace(tmp, link_path)

    def close(self) -> None:
        for fd in (self.master, self.slave):
            try:
                os.close(fd)
            except OSError:
                pass


class Ch110Emulator:
    def __init__(
        self,
        recording: Recording,
        link_path: str,
        rate_hz: float | None = None,
        speed: float | None = 1.0,
        faults: FaultSpec = FaultSpec(),
        firmware: str = "log",
        time_offset_ms: int | None = None,
        start_disabled: bool = False,
        repeat: int = 1,
        clock: Callable[[], float] = time.monotonic,
        packet: str = "91",
    ) -> None:
        """``clock`` (monotonic seconds) paces the stream: a test's own clock can show what a
        starved emulator does without starving one."""
        if firmware not in ("log", "at"):
            raise ValueError(f"firmware {firmware!r}: expected log or at")
        if packet not in PACKETS or (packet != "91" and firmware != "at"):
            raise ValueError(f"packet {packet!r}: expected 91, or 83 with the AT firmware (the only one that sets packets)")
        if speed is not None and speed <= 0:
            raise ValueError(f"speed {speed}: must be positive")
        if repeat < 1:
            raise ValueError(f"repeat {repeat}: must be at least 1")
        if os.path.lexists(link_path) and not os.path.islink(link_path):
            raise FileExistsError(f"{link_path} exists and is not a symlink; refusing to replace it")
        self.link_path = link_path
        self.clock = clock
        self.rate_hz = float(rate_hz or recording.rate_hz)
        self._pending_rate_hz: float | None = None
        self.speed = speed
        self.faults = faults
        self.firmware = firmware
        self.packet = packet  # what it sends: AT+SETPTL changes it
        # By default the device clock reads the recording's own times.
        self.time_offset_ms = int(round(recording.t_s[0] * 1000)) if time_offset_ms is None else int(time_offset_ms)
        self.stats = EmulatorStats()
        self._late_s = 0.0  # how late the frames being written are, in wall s
        self._overrunning = False
        # A device whose output was saved disabled starts sending, from the recording's
        # beginning, when a host enables it.
        self.streaming = not start_disabled
        self.ready = threading.Event()
        self.finished = threading.Event()
        self._samples = to_samples(recording)
        self._rec_t_s = recording.t_s - recording.t_s[0]
        # Streamed ``repeat`` times back to back, the device clock running on (long soaks).
        self._pass_s = float(self._rec_t_s[-1]) + 1.0 / recording.rate_hz
        self.repeat = repeat
        self._rng = np.random.default_rng(faults.seed)
        self._command_buffer = b""
        self._pty: _Pty | None = None

    @property
    def duration_s(self) -> float:
        return float(self._rec_t_s[-1]) + (self.repeat - 1) * self._pass_s

    def run(self, stop: threading.Event | None = None) -> EmulatorStats:
        """Stream until the recording ends or ``stop`` is set; removes the symlink after."""
        stop = stop or threading.Event()
        self._pty = _Pty(self.link_path)
        log.info("CH110 emulator on %s -> %s at %g Hz", self.link_path, self._pty.device, self.rate_hz)
        self.ready.set()
        try:
            self._stream(stop)
            self._wait_drained(stop, timeout_s=2.0)
        finally:
            self._pty.close()
            if os.path.islink(self.link_path):
                os.unlink(self.link_path)
            self.finished.set()
        return self.stats

    def _stream(self, stop: threading.Event) -> None:
        device_t_s = 0.0  # emulated time of the next frame
        wall_origin = self.clock()
        device_origin = 0.0
        outgoing = b""
        disconnects = list(self.faults.disconnects)
        mutes = list(self.faults.mutes)
        while not stop.is_set() and not self.streaming and self.stats.frames_sent == 0:
            self._serve_commands(0.02)
            wall_origin = self.clock()
        self._wait_for_reader(stop)
        while not stop.is_set() and (device_t_s <= self.duration_s or outgoing):
            if disconnects and device_t_s >= disconnects[0][0]:
                at, duration = disconnects.pop(0)
                self._disconnect(duration, stop)
                device_t_s = at + duration
                wall_origin, device_origin, outgoing = self.clock(), device_t_s, b""
                continue
            if mutes and device_t_s >= mutes[0]:
                mutes.pop(0)
                self.streaming = False
                self.stats.mutes += 1
                log.info("emulator: output switched off at %.2f s until a host enables it", device_t_s)
            if self.speed is None:
                due_t_s = device_t_s + BLOCK_FRAMES / self.rate_hz if not outgoing else device_t_s
            else:
                due_t_s = device_origin + (self.clock() - wall_origin) * self.speed
            if not outgoing and self.streaming and device_t_s <= due_t_s:
                count = max(1, min(BLOCK_FRAMES, int((due_t_s - device_t_s) * self.rate_hz) + 1))
                self._late_s = (due_t_s - device_t_s) / self.speed if self.speed else 0.0
                outgoing, device_t_s = self._frames(device_t_s, count)
            elif not self.streaming and device_t_s <= due_t_s:
                device_t_s = due_t_s  # time runs on while the stream is off
            outgoing = self._write(outgoing)
            self._serve_commands(self._wait_s(device_t_s, due_t_s, bool(outgoing)), bool(outgoing))
            if self._pending_rate_hz and self.firmware == "log":
                self.rate_hz, self._pending_rate_hz = self._pending_rate_hz, None

    def _wait_for_reader(self, stop: threading.Event) -> None:
        """At max speed the reader sets the pace, so wait for one: opening the port (pyserial,
        like any serial reader, sets its baud and timings) flushes what was sent before."""
        if self.speed is not None:
            return
        while not stop.is_set() and termios.tcgetattr(self._pty.slave) == self._pty.attrs_as_created:
            self._serve_commands(0.01)
        # pyserial flushes the input right after configuring; let its open() finish first.
        stop.wait(READER_SETTLE_S)

    def _wait_s(self, next_t_s: float, due_t_s: float, blocked: bool) -> float:
        if self.speed is None:
            return 0.05 if blocked else 0.0
        return min(0.02, max(0.0, (next_t_s - due_t_s) / self.speed))

    def _wait_drained(self, stop: threading.Event, timeout_s: float) -> None:
        """Let the reader take the last frames before the device goes away."""
        deadline = time.monotonic() + timeout_s
        queued = array.array("i", [0])
        empty_since = None
        while not stop.is_set() and time.monotonic() < deadline:
            fcntl.ioctl(self._pty.slave, termios.TIOCINQ, queued)
            now = time.monotonic()
            # TIOCINQ counts only the line discipline's buffer; the kernel refills it from the
            # pty's own buffer as the reader takes bytes, so empty must last to mean drained.
            if queued[0] != 0:
                empty_since = None
            elif empty_since is None:
                empty_since = now
            elif now - empty_since >= DRAINED_QUIET_S:
                return
            time.sleep(0.01)

    def _frames(self, start_t_s: float, count: int) -> tuple[bytes, float]:
        """Encode ``count`` frames from ``start_t_s`` with faults applied; returns bytes and next time."""
        t_s = np.round(start_t_s + np.arange(count) / self.rate_hz, 6)  # whole microseconds: no float edge at window ends
        t_s = t_s[t_s <= self.duration_s + 0.5 / self.rate_hz]
        next_t_s = start_t_s + count / self.rate_hz
        if t_s.size == 0:
            return b"", next_t_s
        keep = ~self._in_windows(t_s, self.faults.stalls)
        self.stats.frames_stalled += int((~keep).sum())
        drop = self._rng.random(t_s.size) < self.faults.drop
        self.stats.frames_dropped += int((drop & keep).sum())
        keep &= ~drop
        t_s = t_s[keep]
        if t_s.size == 0:
            return b"", next_t_s
        index = np.clip(np.searchsorted(self._rec_t_s, np.mod(t_s, self._pass_s) - 0.5 / self.rate_hz), 0, len(self._rec_t_s) - 1)
        time_ms = self.time_offset_ms + np.rint(t_s * 1000.0).astype(np.int64)
        encode, frame_len = PACKETS[self.packet]
        frames = bytearray(encode(self._samples[index], time_ms))
        out = bytearray()
        for k in range(t_s.size):
            frame = frames[k * frame_len : (k + 1) * frame_len]
            if self._rng.random() < self.faults.garbage:
                junk = self._rng.integers(0, 256, int(self._rng.integers(1, 40)), dtype=np.uint8).tobytes()
                self.stats.garbage_bytes += len(junk)
                out += junk
            if self._rng.random() < self.faults.crc:
                frame[int(self._rng.integers(6, frame_len))] ^= 0xFF
                self.stats.frames_corrupted += 1
            out += frame
        self.stats.frames_sent += int(t_s.size)
        return bytes(out), next_t_s

    @staticmethod
    def _in_windows(t_s: np.ndarray, windows) -> np.ndarray:
        inside = np.zeros(t_s.size, dtype=bool)
        for at, duration in windows:
            inside |= (t_s >= at) & (t_s < at + duration)
        return inside

    def _write(self, data: bytes) -> bytes:
        """Write what the pty takes. In real-time mode a full pty loses bytes, as a UART
        whose reader is gone does; at max speed the rest waits for the reader."""
        if not data:
            return b""
        try:
            written = os.write(self._pty.master, data)
        except BlockingIOError:
            written = 0
        except OSError as exc:
            log.debug("pty write failed: %s", exc)
            written = 0
        rest = data[written:]
        if rest and self.speed is not None:
            if not self._overrunning:  # once per episode: nobody reads, or the reader fell behind
                log.warning("emulator: the pty is full, bytes are lost; the first were due %.1f ms before", self._late_s * 1000)
            self._overrunning = True
            self.stats.overrun_bytes += len(rest)
            self.stats.overrun_late_s_max = max(self.stats.overrun_late_s_max, self._late_s)
            return b""
        self._overrunning = False
        return rest

    def _disconnect(self, duration_s: float, stop: threading.Event) -> None:
        log.info("emulator: disconnecting %s for %.2f s", self.link_path, duration_s)
        self.stats.disconnects += 1
        self._pty.close()
        if os.path.islink(self.link_path):
            os.unlink(self.link_path)
        stop.wait(duration_s / (self.speed or 1.0))
        self._pty = _Pty(self.link_path)
        log.info("emulator: %s back -> %s", self.link_path, self._pty.device)
        self._wait_for_reader(stop)

    def _serve_commands(self, timeout_s: float, want_write: bool = False) -> None:
        """Answer command lines that arrive within ``timeout_s`` (sooner if the pty drains)."""
        master = self._pty.master
        try:
            readable, _, _ = select.select([master], [master] if want_write else [], [], timeout_s)
        except (OSError, ValueError):
            return
        if not readable:
            return
        try:
            self._command_buffer += os.read(self._pty.master, 4096)
        except (BlockingIOError, OSError):
            return
        *lines, self._command_buffer = self._command_buffer.replace(b"\r", b"\n").split(b"\n")
        for line in lines:
            text = line.decode("ascii", errors="replace").strip()
            if text:
                reply = self._answer(text)
                self.stats.commands.append(text)
                if reply is not None:
                    self._write_reply(reply)

    def _write_reply(self, text: str) -> None:
        data = text.encode("ascii") + b"\r\n"
        deadline = time.monotonic() + 0.5
        while data and time.monotonic() < deadline:
            try:
                data = data[os.write(self._pty.master, data) :]
            except BlockingIOError:
                time.sleep(0.001)
            except OSError:
                return

    def _answer(self, text: str) -> str | None:
        """Reply to one command line, or None: a device stays silent on another generation's commands."""
        upper = text.upper()
        if self.firmware == "at":
            if not upper.startswith("AT+"):
                return None
            key, _, value = upper[3:].partition("=")
            if key == "EOUT" and value in ("0", "1"):
                self.streaming = value == "1"
            elif key == "ODR" and value.isdigit() and 1 <= int(value) <= 400:
                self._pending_rate_hz = float(value)
            elif key == "RST":
                if self._pending_rate_hz:
                    self.rate_hz, self._pending_rate_hz = self._pending_rate_hz, None
            elif key == "INFO":
                return "CH110 emulator (AT firmware)\r\nOK"
            elif key == "SETPTL" and value in PACKETS:
                self.packet = value
            elif key in ("BAUD", "MODE") and value.isdigit():
                pass
            else:
                return "ERR"
            return "OK"
        words = upper.split()
        if words[:1] == ["LOG"] and len(words) >= 2:
            if words[1] in ("DISABLE", "ENABLE") and len(words) == 2:
                self.streaming = words[1] == "ENABLE"
                return "OK"
            if words[1] == "VERSION":
                return "CH110 emulator firmware 1.5.5\r\nOK"
            if words[1:3] == ["HI91", "ONTIME"] and len(words) == 4:
                try:
                    period_s = float(words[3])
                except ValueError:
                    return "ERR"
                if 1.0 / 400.0 <= period_s <= 1.0:
                    self._pending_rate_hz = 1.0 / period_s
                    return "OK"
            return "ERR"
        if words[:1] == ["SERIALCONFIG"] and len(words) == 2 and words[1].isdigit():
            return "OK"
        if words in (["SAVECONFIG"], ["REBOOT"]):
            return "OK"
        if upper.startswith("AT+"):
            return None
        return "ERR"
