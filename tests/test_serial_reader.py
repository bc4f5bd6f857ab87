"""The serial reader's naps, rate estimate and hand-overs, in simulated time: a port whose
frames arrive on a schedule and whose kernel buffer holds what a pty here holds, so each
case shows what the reader's logic does whatever else the machine is doing."""
from __future__ import annotations

import numpy as np
import pytest

from firmware_io.decoder import decode_capture
from firmware_io.link import TTY_BUFFER_BYTES, SerialReader, StreamRate
from firmware_io.protocol import IMUSOL_FRAME_LEN
from simulated_port import SimulatedPort, ch110_stream

NOMINAL_BPS = IMUSOL_FRAME_LEN * 200.0


def read_through(port: SimulatedPort, wanted_frames: int, hold_s: float = 0.1) -> list[tuple[bytes, float]]:
    """A reader run over the whole of ``port``'s stream; its hand-overs with their times."""
    reader = SerialReader(port, hold_s=hold_s, bytes_per_s=NOMINAL_BPS, clock=port.clock)
    reader.wanted_bytes = wanted_frames * IMUSOL_FRAME_LEN
    port.on_data = reader.frames_seen
    reader.run()
    handed = []
    while (chunk := reader.get(timeout_s=0.0))[0]:
        handed.append(chunk)
    return handed


def test_the_stream_rate_counts_spans_not_reads_and_remembers_a_fast_stream_through_a_pause():
    nominal = 16400.0
    rate = StreamRate(nominal, now_s=0.0)
    assert rate.nap_bps is None  # no naps before the rate is known
    rate.add(82, 0.005)  # one frame's burst: too short a span to measure
    assert rate.nap_bps is None
    rate.add(246, 0.02)
    assert rate.nap_bps == nominal  # 16.4 kB/s seen: nominal
    rate.add(4095, 0.021)  # 20 ms at 20x: a full read, the rest 1 ms later (one read takes 4 KB at most)
    rate.add(2465, 0.022)
    rate.add(0, 0.04)
    assert rate.nap_bps == pytest.approx(6560 / 0.02)
    fast = rate.nap_bps
    rate.add(0, 0.14)  # the stream pauses for 100 ms
    assert rate.nap_bps == pytest.approx(fast * np.exp(-0.1 / 10.0))
    rate.add(0, 30.0)  # and stays slow long enough to be forgotten
    assert rate.nap_bps == nominal
    rate.add(4095, 30.36, more_waiting=True)  # a nap of 0.36 s at the nominal rate: a full read,
    rate.add(1809, 30.361)  # and the rest; both in one span, else 11.4 and then 30 kB/s
    assert rate.peak_bps == pytest.approx(5904 / 0.361)


def test_at_the_nominal_rate_the_reader_naps_until_the_wanted_frames_are_due():
    """Four frames wanted: a read and a hand-over per four frames, not per frame, each
    hand-over the wanted size, and no nap long enough to let the tty's buffer fill."""
    frames, arrivals_s, _ = ch110_stream(seconds=10)
    port = SimulatedPort(frames, arrivals_s)
    handed = read_through(port, wanted_frames=4)
    assert port.lost == [] and b"".join(chunk for chunk, _ in handed) == port.accepted_bytes()
    assert len(port.accepted) == len(frames)
    assert len(port.read_times_s) < len(frames) / 2  # a read per frame would be len(frames)
    assert sum(len(chunk) >= 4 * IMUSOL_FRAME_LEN for chunk, _ in handed) >= len(handed) - 2  # the last may be fewer
    assert len(handed) <= len(frames) / 3
    longest_s = np.diff(port.read_times_s).max()
    assert longest_s <= TTY_BUFFER_BYTES / 2 / NOMINAL_BPS + port.read_timeout_s


@pytest.mark.parametrize("speed", [1.0, 4.0, 20.0])
def test_a_reader_waiting_for_a_whole_window_hands_over_at_its_hold_and_loses_nothing(speed):
    """A window's frames wanted and half a second of hold: a hand-over per half second at
    most, while the naps stay short enough for a stream faster than its nominal rate."""
    frames, arrivals_s, _ = ch110_stream(seconds=30)
    port = SimulatedPort(frames, arrivals_s / speed)
    handed = read_through(port, wanted_frames=200, hold_s=0.5)
    assert port.lost == [] and len(port.accepted) == len(frames)
    assert b"".join(chunk for chunk, _ in handed) == port.accepted_bytes()
    stream_s = arrivals_s[-1] / speed
    assert len(handed) <= stream_s / min(0.5, 1.0 / speed) + 2
    gaps_s = np.diff([at for _, at in handed])
    assert gaps_s.min() >= min(0.5, 200 * IMUSOL_FRAME_LEN / (NOMINAL_BPS * speed)) - 0.01


def test_a_reader_keeps_up_with_a_stream_twenty_times_its_nominal_rate_that_pauses():
    """At 20x the nominal rate (the faults benchmark's soak speed) a pty holds 37-60 ms of
    the stream, so naps sized by the nominal rate (up to 125 ms) lose bytes. The reader
    must learn the rate before it naps, drain a backlog of full 4 KB reads without napping
    between them, and keep the fast rate through the stream's pauses (two stalls of 100 ms
    here), when a read sees no bytes at all."""
    frames, arrivals_s, device_t_s = ch110_stream(seconds=30, speed=20.0, pauses=[(10.0, 2.0), (20.0, 2.0)])
    port = SimulatedPort(frames, arrivals_s)
    handed = read_through(port, wanted_frames=200)
    assert port.lost == [] and len(port.accepted) == len(frames)
    samples, _ = decode_capture(b"".join(chunk for chunk, _ in handed), rate_hz=200)
    np.testing.assert_allclose(samples["t_s"], device_t_s, atol=1e-9)


def test_a_reader_held_up_catches_up_at_once():
    """At 20x the reader's thread is held up for 30 ms in every 40, 25 times (as a busy
    interpreter can keep it from running): about 10 KB wait each time, under the 12 KB a pty
    holds here at the least, and a read takes 4 KB at most. Napping between those reads, as
    between any others, the reader drains each backlog at 4 KB a nap while 2 KB arrive,
    falls behind and loses frames; reading again at once after a full read, it loses nothing."""
    frames, arrivals_s, _ = ch110_stream(seconds=30, speed=20.0)
    held_up = [(0.3 + 0.04 * k, 0.33 + 0.04 * k) for k in range(25)]
    port = SimulatedPort(frames, arrivals_s, held_up=held_up)
    handed = read_through(port, wanted_frames=200)
    assert port.lost == [] and len(port.accepted) == len(frames)
    assert b"".join(chunk for chunk, _ in handed) == port.accepted_bytes()
    assert max(len(chunk) for chunk, _ in handed) > TTY_BUFFER_BYTES  # backlogs were drained into one hand-over


def test_a_reader_that_sees_no_frames_for_stall_s_restarts_the_device_until_they_come():
    """Connected but silent for 2.5 s: one stall, a restart each ``stall_s`` of it."""
    frames, arrivals_s, _ = ch110_stream(seconds=6, pauses=[(2.0, 2.5)])
    port = SimulatedPort(frames, arrivals_s)
    restarts_at: list[float] = []
    reader = SerialReader(port, stall_s=1.0, hold_s=0.1, bytes_per_s=NOMINAL_BPS, clock=port.clock,
                          restart=lambda link: restarts_at.append(port.clock()) or b"")
    reader.wanted_bytes = 4 * IMUSOL_FRAME_LEN
    port.on_data = reader.frames_seen
    reader.run()
    assert reader.stats.stalls == 1 and not reader.stats.stalled
    assert len(restarts_at) == 2 and reader.stats.restarts == 2
    # the last frame before the pause came at 2 s; the stall is seen at the next read, within a read timeout
    assert all(0 <= at - due < 2 * port.read_timeout_s for at, due in zip(restarts_at, [3.0, 4.0]))
