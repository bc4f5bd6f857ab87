"""End to end through a real pseudo-terminal and pyserial against the CH110 emulator."""
from __future__ import annotations

import array
import fcntl
import json
import os
import re
import signal
import subprocess
import sys
import termios
import threading
import time

import numpy as np
import pytest

from conftest import record_from_emulator, synthetic_recording
from firmware_io.decoder import StreamDecoder, decode_capture
from firmware_io.protocol import IMUSOL_FRAME_LEN, encode_imusol_frames
from firmware_io.device_config import DeviceConfigurator, DeviceNotAnswering
from firmware_io.emulator import Ch110Emulator, FaultSpec, FaultSpecError
from firmware_io.link import SerialLink, SerialReader, check_baud
from firmware_io.recording import to_samples, write_recording


class Running:
    """An emulator on a thread, stopped and joined on exit."""

    def __init__(self, emulator: Ch110Emulator) -> None:
        self.emulator = emulator
        self.stop = threading.Event()
        self.thread = threading.Thread(target=emulator.run, args=(self.stop,), daemon=True)

    def __enter__(self) -> Ch110Emulator:
        self.thread.start()
        assert self.emulator.ready.wait(5)
        return self.emulator

    def __exit__(self, *exc) -> None:
        self.stop.set()
        self.thread.join(10)
        assert not self.thread.is_alive()


def read_all(link: SerialLink, emulator: Ch110Emulator, decoder: StreamDecoder, timeout_s: float = 20.0) -> np.ndarray:
    parts = []
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        chunk = link.read()
        if chunk:
            parts.append(decoder.feed(chunk, time.monotonic()))
        elif emulator.finished.is_set():
            break
    parts.append(decoder.flush())
    return np.concatenate(parts)


def test_clean_stream_delivers_every_sample(tmp_path):
    recording = synthetic_recording(seconds=3)
    link_path = str(tmp_path / "ch110")
    with Running(Ch110Emulator(recording, link_path, speed=None)) as emulator:
        with SerialLink(link_path) as link:
            samples = read_all(link, emulator, StreamDecoder(rate_hz=200))
    expected, _ = decode_capture(encode_imusol_frames(to_samples(recording), np.rint(recording.t_s * 1000)))
    assert len(samples) == len(expected)
    np.testing.assert_allclose(samples["t_s"], recording.t_s, atol=1e-9)
    for field in ("acc_mps2", "gyro_radps", "mag_uT", "quat_wxyz"):
        np.testing.assert_array_equal(samples[field], expected[field])
    assert not os.path.lexists(link_path)  # the emulator cleans up its symlink


def test_faults_are_detected_and_nothing_good_is_lost(tmp_path):
    recording = synthetic_recording(seconds=4)
    link_path = str(tmp_path / "ch110")
    faults = FaultSpec.parse("garbage=0.05,crc=0.03,drop=0.03,stall=1.5:0.5,disconnect=2.5:0.3,seed=4")
    decoder = StreamDecoder(rate_hz=200)
    with Running(Ch110Emulator(recording, link_path, speed=5.0, faults=faults)) as emulator:
        with SerialLink(link_path, backoff_initial_s=0.02) as link:
            samples = read_all(link, emulator, decoder)
            reconnects = link.reconnects
    stats = emulator.stats
    assert stats.disconnects == 1 and reconnects >= 1
    assert decoder.stats.crc_errors >= 1 and decoder.stats.bytes_skipped >= stats.garbage_bytes
    # Every sample is either decoded or counted as dropped against the rate, up to the last
    # decoded (the faults hit the last frames too: those, no later sample can count).
    first, last = (int(round(t * 200)) for t in samples["t_s"][[0, -1]])
    assert len(samples) + decoder.stats.dropped_samples == last - first + 1
    assert last >= len(recording) - 10
    # Whatever arrived is correct, and the stall is a gap in device time.
    index = np.rint(samples["t_s"] * 200).astype(int)
    np.testing.assert_allclose(samples["acc_mps2"], recording.acc_mps2[index], rtol=1e-6)
    assert np.diff(samples["t_s"]).max() >= 0.3
    assert not ((samples["t_s"] >= 1.5) & (samples["t_s"] < 2.0)).any()


@pytest.mark.slow
def test_configuration_commands_on_both_firmware_generations(tmp_path):
    for firmware in ("log", "at"):
        recording = synthetic_recording(seconds=30)
        link_path = str(tmp_path / f"ch110-{firmware}")
        with Running(Ch110Emulator(recording, link_path, speed=1.0, firmware=firmware)) as emulator:
            with SerialLink(link_path) as link:
                configurator = DeviceConfigurator(link, settle_s=0.05)
                assert configurator.detect_generation() == firmware
                assert "CH110" in configurator.version()
                configurator.configure(rate_hz=100)
                decoder = StreamDecoder()
                parts = []
                deadline = time.monotonic() + 1.0
                while time.monotonic() < deadline:
                    parts.append(decoder.feed(link.read(), time.monotonic()))
                samples = np.concatenate(parts)
        assert len(samples) > 20
        steps_ms = np.rint(np.diff(samples["t_s"]) * 1000)
        assert np.median(steps_ms) == 10  # 100 Hz after the change
        expected = {"log": "LOG HI91 ONTIME 0.01", "at": "AT+ODR=100"}[firmware]
        assert expected in emulator.stats.commands


def test_a_device_saved_disabled_streams_from_the_first_sample_once_enabled(tmp_path):
    recording = synthetic_recording(seconds=10)
    link_path = str(tmp_path / "ch110")
    with Running(Ch110Emulator(recording, link_path, speed=1.0, start_disabled=True)) as emulator:
        with SerialLink(link_path) as link:
            time.sleep(0.3)
            assert link.read() == b""  # silent until enabled
            first = DeviceConfigurator(link, settle_s=0.05).configure(rate_hz=200)
            decoder = StreamDecoder()
            parts = [decoder.feed(first, time.monotonic())]
            while sum(map(len, parts)) < 100:
                parts.append(decoder.feed(link.read(), time.monotonic()))
    samples = np.concatenate(parts)
    # The bytes read with the last reply carry the stream's start: nothing is lost.
    assert samples["t_s"][0] == pytest.approx(recording.t_s[0], abs=1e-3)
    assert np.allclose(np.diff(samples["t_s"]), 0.005, atol=1e-4)
    assert emulator.stats.frames_sent >= 100


def test_a_silent_device_gets_a_clear_error(tmp_path):
    master, slave = os.openpty()
    try:
        with SerialLink(os.ttyname(slave)) as link:
            configurator = DeviceConfigurator(link, reply_timeout_s=0.1, settle_s=0.0)
            with pytest.raises(DeviceNotAnswering, match="answered neither LOG nor AT"):
                configurator.configure(rate_hz=200)
            configurator = DeviceConfigurator(link, generation="log", reply_timeout_s=0.1)
            with pytest.raises(DeviceNotAnswering, match="'LOG DISABLE'"):
                configurator.configure(rate_hz=200)
    finally:
        os.close(master)
        os.close(slave)


def test_link_waits_for_a_missing_device_without_raising(tmp_path):
    link = SerialLink(str(tmp_path / "nothing"), backoff_initial_s=0.01, backoff_max_s=0.02)
    start = time.monotonic()
    assert link.read() == b"" and link.read() == b""
    assert not link.connected
    assert time.monotonic() - start < 1.0


def test_baud_warning():
    assert "115200" in check_baud(200, 115200)
    assert check_baud(200, 921600) is None


def test_fault_spec_errors_name_the_problem():
    with pytest.raises(FaultSpecError, match="unknown fault 'glitch'"):
        FaultSpec.parse("glitch=1")
    with pytest.raises(FaultSpecError, match="probability"):
        FaultSpec.parse("drop=2")
    with pytest.raises(FaultSpecError, match="AT:DURATION"):
        FaultSpec.parse("stall=5")
    spec = FaultSpec.parse("stall=5:1,stall=2:1,seed=3")
    assert spec.stalls == ((2.0, 1.0), (5.0, 1.0)) and spec.seed == 3


def run_cli(*args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "firmware_io.cli", *args], capture_output=True, text=True, timeout=timeout)


@pytest.mark.e2e
def test_cli_emulate_record_and_decode(tmp_path):
    # 15 s of stream at 4x: it outlasts however long the recorder takes to start.
    seq = write_recording(tmp_path / "seq", synthetic_recording(seconds=60))
    link_path = str(tmp_path / "ch110")
    capture = tmp_path / "capture.bin"
    record_from_emulator(seq, tmp_path / "ch110", capture, 1.0, "--speed", "4", "--faults", "crc=0.05,seed=2")
    summary = run_cli("decode", str(capture), "--format", "summary", "--rate", "200")
    result = json.loads(summary.stdout)
    assert result["frames"] > 200 and result["crc_errors"] >= 1  # 800 sent in the second recorded
    assert {"frames", "crc_errors", "bytes_skipped"} <= result.keys()
    csv_out = run_cli("decode", str(capture), "--format", "csv").stdout.splitlines()
    assert csv_out[0].startswith("t_s,host_t_s,acc_x_mps2") and len(csv_out) == result["frames"] + 1
    jsonl = run_cli("decode", str(capture), "--format", "jsonl").stdout.splitlines()
    assert json.loads(jsonl[0])["host_t_s"] is None
    again = run_cli("record", "--port", link_path, "--out", str(capture), "--duration", "0.1")
    assert again.returncode == 2 and "refusing to overwrite" in again.stderr
    assert capture.stat().st_size > 0


class StarvedClock:
    """Time that moves only when read, ``tick_s`` a reading, as for an emulator that always
    runs at once; it jumps ``starved_s`` once at ``at_s``, as when the host starves it."""

    def __init__(self, tick_s: float = 0.001, starved_s: float = 0.0, at_s: float = 0.5) -> None:
        self.now_s, self.tick_s, self.starved_s, self.at_s = 0.0, tick_s, starved_s, at_s

    def __call__(self) -> float:
        self.now_s += self.tick_s
        if self.starved_s and self.now_s >= self.at_s:
            self.now_s, self.starved_s = self.now_s + self.starved_s, 0.0
        return self.now_s


@pytest.mark.parametrize("starved_s", [0.0, 0.2])
def test_the_emulator_says_whether_bytes_it_lost_were_late_already(tmp_path, starved_s):
    """Into a pty nobody reads, an emulator on time loses frames as they fall due; starved
    for 0.2 s, it then loses frames due 0.2 s before, and says so, so that the faults
    benchmark can tell the host's overrun from the reader's."""
    clock = StarvedClock(starved_s=starved_s, at_s=0.25)
    recording = synthetic_recording(seconds=10)
    with Running(Ch110Emulator(recording, str(tmp_path / "unread"), speed=20.0, clock=clock)) as emulator:
        deadline = time.monotonic() + 60
        while emulator.stats.frames_sent < len(recording) and time.monotonic() < deadline:
            time.sleep(0.01)  # then stopped: nobody would drain the pty
    assert emulator.stats.frames_sent == len(recording) and emulator.stats.overrun_bytes > 0
    # On time, a frame is at most a clock reading late (20 ms of device time at 20x).
    assert starved_s <= emulator.stats.overrun_late_s_max <= starved_s + 2 * clock.tick_s


def test_every_byte_the_pty_could_not_take_is_counted_as_lost_by_the_decoder(tmp_path):
    """A reader that stops reading for a second: the pty fills and the emulator, like a UART,
    loses what it cannot write. The decoder, seeing only what arrived, counts the same bytes
    lost (its gaps in device time, less the heads of torn frames that arrived)."""
    recording = synthetic_recording(seconds=6)
    link_path = str(tmp_path / "ch110")
    decoder = StreamDecoder(rate_hz=200)
    with Running(Ch110Emulator(recording, link_path, speed=3.0)) as emulator:
        with SerialLink(link_path) as link:
            parts = [decoder.feed(link.read(), time.monotonic())]
            while emulator.stats.frames_sent < 300:
                parts.append(decoder.feed(link.read(), time.monotonic()))
            time.sleep(1.0)  # 600 frames fall due meanwhile; the pty holds a few dozen
            parts.append(read_all(link, emulator, decoder))
    assert emulator.stats.overrun_bytes > 100 * IMUSOL_FRAME_LEN
    assert decoder.stats.lost_bytes == emulator.stats.overrun_bytes
    samples = np.concatenate(parts)
    first = int(round(samples["t_s"][0] * 200))  # frames before the reader opened the port are no loss
    assert len(samples) + decoder.stats.dropped_samples == len(recording) - first


@pytest.mark.e2e
def test_the_emulate_cli_reports_how_late_the_bytes_it_lost_were(tmp_path):
    """A real emulator process stopped (SIGSTOP) for at least 0.3 s says it lost frames due
    at least that long before."""
    seq = write_recording(tmp_path / "seq", synthetic_recording(seconds=60))  # 3 s of stream at 20x
    link_path = str(tmp_path / "ch110")
    process = subprocess.Popen([sys.executable, "-m", "firmware_io.cli", "emulate", "--recording", str(seq),
                                "--link", link_path, "--speed", "20"], stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60
        while not os.path.lexists(link_path) and time.monotonic() < deadline:
            time.sleep(0.01)
        # Stopped once it streams: the pty, opened without reading it, holds its first bytes.
        port = os.open(link_path, os.O_RDONLY | os.O_NOCTTY | os.O_NONBLOCK)
        while not _bytes_waiting(port) and time.monotonic() < deadline:
            time.sleep(0.01)
        process.send_signal(signal.SIGSTOP)
        time.sleep(0.3)
        process.send_signal(signal.SIGCONT)
        summary = process.communicate(timeout=60)[1]
        os.close(port)
    finally:
        process.kill()
        process.wait()
    late_ms = float(re.search(r"overrun bytes \(their frames due up to ([0-9.]+) ms before\)", summary).group(1))
    assert late_ms >= 250, summary


@pytest.mark.e2e
def test_cli_emulate_rejects_bad_input(tmp_path):
    result = run_cli("emulate", "--recording", str(tmp_path / "missing"), "--link", str(tmp_path / "x"))
    assert result.returncode == 2 and "rawdata.npy is missing" in result.stderr


def test_a_repeated_recording_streams_back_to_back_with_the_clock_running_on(tmp_path):
    recording = synthetic_recording(seconds=2)
    link_path = str(tmp_path / "ch110")
    with Running(Ch110Emulator(recording, link_path, speed=None, repeat=3)) as emulator:
        with SerialLink(link_path) as link:
            samples = read_all(link, emulator, StreamDecoder(rate_hz=200))
    n = len(recording)
    assert len(samples) == 3 * n
    np.testing.assert_allclose(np.diff(samples["t_s"]), 1 / 200, atol=1e-6)  # no jump back at the seams
    np.testing.assert_array_equal(samples["gyro_radps"][n : 2 * n], samples["gyro_radps"][:n])


@pytest.mark.slow
def test_a_muted_device_stays_silent_until_enabled(tmp_path):
    recording = synthetic_recording(seconds=3)
    link_path = str(tmp_path / "ch110")
    with Running(Ch110Emulator(recording, link_path, speed=1.0, faults=FaultSpec.parse("mute=1"))) as emulator:
        with SerialLink(link_path) as link:
            decoder = StreamDecoder(rate_hz=200)
            deadline = time.monotonic() + 2.0
            before = []
            while time.monotonic() < deadline:
                before.append(decoder.feed(link.read(), time.monotonic()))
            DeviceConfigurator(link).set_streaming(True)
            after = read_all(link, emulator, decoder)
    before = np.concatenate(before)
    assert emulator.stats.mutes == 1
    assert before["t_s"][-1] - before["t_s"][0] < 1.05  # nothing after the mute at 1 s
    assert len(after) > 100 and after["t_s"][0] > 1.9  # the clock ran on while the output was off


def take_until_quiet(reader: SerialReader, emulator: Ch110Emulator, quiet_s: float) -> list[bytes]:
    """Every hand-over of a started ``reader`` until ``quiet_s`` after the emulator finished
    (the last bytes wait the reader's hold); then the reader is stopped."""
    chunks, quiet_since = [], None
    while quiet_since is None or time.monotonic() - quiet_since < quiet_s:
        chunk, _ = reader.get(timeout_s=0.2)
        if chunk:
            chunks.append(chunk)
            reader.frames_seen()
        elif emulator.finished.is_set() and quiet_since is None:
            quiet_since = time.monotonic()
    reader.link.stop.set()
    reader.join()
    return chunks


@pytest.mark.slow
def test_the_reader_hands_bytes_over_when_the_consumer_wants_them(tmp_path):
    """Real time through a pty: with four frames wanted, the reader hands over once per four
    frames, not once per frame, and loses nothing."""
    recording = synthetic_recording(seconds=2)
    link_path = str(tmp_path / "ch110")
    wanted = 4 * IMUSOL_FRAME_LEN
    with Running(Ch110Emulator(recording, link_path, speed=1.0)) as emulator:
        with SerialLink(link_path) as link:
            reader = SerialReader(link, hold_s=0.1, bytes_per_s=IMUSOL_FRAME_LEN * 200.0)
            reader.wanted_bytes = wanted
            reader.start()
            chunks = take_until_quiet(reader, emulator, 0.5)
    samples, _ = decode_capture(b"".join(chunks))
    # Every frame from the first after the port opened to the last: the emulator streams from
    # its start, and how long the port takes to open depends on the machine's load.
    assert len(samples) >= len(recording.t_s) // 2
    np.testing.assert_allclose(samples["t_s"], recording.t_s[-len(samples):], atol=1e-9)
    frames = len(samples)
    handed = [len(chunk) for chunk in chunks]
    assert len(handed) <= frames / 3  # a hand-over per frame would be `frames`
    assert sum(size >= wanted for size in handed) >= len(handed) - 2  # the first bytes and the last may be fewer


@pytest.mark.slow
def test_a_reader_waiting_for_a_whole_window_loses_nothing(tmp_path):
    """Real time through a pty: with a window's frames wanted and half a second of hold, the
    reader hands over a few times a second, and still reads often enough that the tty's 4 KB
    buffer never overflows (its naps are capped by it, not by the hold). Faster streams,
    where a pty holds only tens of milliseconds, are test_serial_reader's, in simulated time."""
    recording = synthetic_recording(seconds=3)
    link_path = str(tmp_path / "ch110")
    with Running(Ch110Emulator(recording, link_path, speed=1.0)) as emulator:
        with SerialLink(link_path) as link:
            reader = SerialReader(link, hold_s=0.5, bytes_per_s=IMUSOL_FRAME_LEN * 200.0)
            reader.wanted_bytes = 200 * IMUSOL_FRAME_LEN
            reader.start()
            chunks = take_until_quiet(reader, emulator, 1.0)
    samples, stats = decode_capture(b"".join(chunks), rate_hz=200)
    assert stats.dropped_samples == 0 and len(samples) >= len(recording.t_s) // 2  # all since the port opened
    np.testing.assert_allclose(samples["t_s"], recording.t_s[-len(samples):], atol=1e-9)
    assert len(chunks) <= 3 * 2 + 2  # every half second, not per read


def test_a_woken_reader_hands_the_consumer_nothing_at_once():
    master, slave = os.openpty()
    try:
        with SerialLink(os.ttyname(slave)) as link:
            reader = SerialReader(link)
            reader.start()
            threading.Timer(0.2, reader.wake).start()
            started = time.monotonic()
            assert reader.get(timeout_s=30.0)[0] == b""
            assert time.monotonic() - started < 10.0  # woken, not timed out
            link.stop.set()
            reader.join()
    finally:
        os.close(master)
        os.close(slave)


def _bytes_waiting(fd: int) -> int:
    count = array.array("i", [0])
    fcntl.ioctl(fd, termios.FIONREAD, count)
    return count[0]


def test_the_reader_hands_over_what_it_holds_when_it_stops(tmp_path):
    """Bytes held for a hand-over that never came due still reach the consumer at stop."""
    master, slave = os.openpty()
    try:
        with SerialLink(os.ttyname(slave)) as link:
            link.open()  # opening flushes the port's input: open before the bytes are written
            reader = SerialReader(link, hold_s=30.0)
            reader.wanted_bytes = 1 << 20  # never due
            reader.start()
            sent = encode_imusol_frames(to_samples(synthetic_recording(seconds=0.05)), np.arange(10))
            os.write(master, sent)
            time.sleep(0.1)  # the pty hands them to the port's input on a kernel worker
            deadline = time.monotonic() + 5.0
            while _bytes_waiting(slave) and time.monotonic() < deadline:  # until the reader read them
                time.sleep(0.01)
            assert _bytes_waiting(slave) == 0
            assert reader.get(timeout_s=0.01)[0] == b""
            link.stop.set()
            reader.join()
            received = bytearray()
            while chunk := reader.get(timeout_s=0.1)[0]:
                received += chunk
    finally:
        os.close(master)
        os.close(slave)
    assert bytes(received) == sent
