"""Decoders for CH110 byte streams: incremental (live serial) and bulk (captured files).

Both follow the same scanning rule, so they agree frame for frame: at each position find
the next ``5A A5``; a header with an impossible length, or a frame whose CRC fails, is
stepped over by one byte; a good frame is consumed whole. Nothing here raises on input
bytes; every kind of trouble is counted in ``DecoderStats``.

Time: a 0x91 frame carries the device system time (u32 ms since power-up), unwrapped
across its 49.7-day wrap into ``t_s``. Legacy frames carry no time and take the host
receive time. With a configured rate, gaps in device time count as dropped samples, except
a step forward of more than a minute and longer than the host clock says could have passed
since the bytes before it arrived (plus a second): the device's clock jumped, nothing was
lost (``time_jumps``). The minute covers frames that waited in the kernel's buffer, so
that the host saw little time pass between them and the first frames after a loss; and
device time may run faster than the host's (an emulator at 8x), so host time is scaled by
how fast device time has run so far, never by less than 1.
Each gap also counts the bytes lost with it (``lost_bytes``): its missing frames' bytes
less the bytes skipped just before the frame after it (the head of a frame whose tail was
lost arrives, fails its CRC and is skipped). A device, a pty or a reader that drops the
rest of a write loses exactly that many.

A CRC-valid frame gives a sample only when its packets are ones this decoder knows and
carry the accelerometer and gyroscope (0x91, HI81's IMU fields, the legacy packets);
other frames (HI83 or HI92, a truncated 0x91) are skipped and counted in
``frames_rejected``, and by their first tag in ``rejected_tags``.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np

from firmware_io.protocol import (
    HEADER_LEN,
    IMUSOL_DTYPE,
    IMUSOL_FRAME_LEN,
    MAX_PAYLOAD_LEN,
    SYNC,
    TAG_IMUSOL,
    PayloadCounts,
    crc16_words,
    decode_imusol_frames,
    decode_payloads,
    frame_crc,
    imusol_samples,
    imusol_times_ms,
    is_plain_imusol,
)
from firmware_io.schema import SAMPLE_DTYPE, empty_samples

_WRAP_MS = 1 << 32
JUMP_SLACK_S = 1.0  # of device time beyond the host's, before a step counts as a clock jump
JUMP_MIN_S = 60.0  # of device time: a shorter step is always loss
_SYNC_LE = int.from_bytes(SYNC, "little")
MIN_RUN_FRAMES = 16
_NO_RUN = np.zeros((0, IMUSOL_FRAME_LEN), dtype=np.uint8)


@dataclass
class DecoderStats:
    """Counters of a decoder's life. ``bytes_skipped`` counts bytes that belonged to no
    good frame (garbage, rejected headers, and an incomplete frame discarded at flush);
    ``resyncs`` counts good frames found after skipped bytes."""

    frames: int = 0
    bytes_in: int = 0
    bytes_skipped: int = 0
    resyncs: int = 0
    crc_errors: int = 0
    bad_lengths: int = 0
    unknown_tags: int = 0
    truncated_packets: int = 0
    frames_rejected: int = 0
    dropped_samples: int = 0
    lost_bytes: int = 0
    time_wraps: int = 0
    time_resets: int = 0
    time_jumps: int = 0
    rejected_tags: dict[int, int] = field(default_factory=dict)  # a rejected frame's first tag -> frames

    def as_dict(self) -> dict[str, int | dict[int, int]]:
        return asdict(self)


class DeviceClock:
    """Unwraps u32 millisecond device time and counts samples missing against a rate."""

    def __init__(self, rate_hz: float | None = None) -> None:
        self.rate_hz = rate_hz
        self._last_raw_ms: int | None = None
        self._last_ms = 0
        self._last_host_s = math.nan
        self._first_host_s = math.nan
        self._device_elapsed_ms = 0  # since the first frame, clock jumps left out

    def assign(self, samples: np.ndarray, time_ms: np.ndarray, host_t_s: float, stats: DecoderStats,
               frame_bytes: np.ndarray | None = None, skipped_before: np.ndarray | None = None) -> None:
        """Fill ``t_s`` and ``host_t_s``; ``time_ms`` is -1 for frames without device time.
        ``frame_bytes`` and ``skipped_before`` (per sample: its frame's length and the bytes
        skipped since the frame before) let a gap count its lost bytes."""
        samples["host_t_s"] = host_t_s
        if not len(time_ms):
            return
        # The live daemon decodes a few frames at a time, 50 times a second: the usual case
        # (every frame timed, time going forward) skips the masks and the repairs.
        timed = time_ms >= 0
        every_timed = bool(timed.all())
        if not every_timed:
            samples["t_s"][~timed] = host_t_s
            if not timed.any():
                return
        raw = time_ms if every_timed else time_ms[timed]
        if self._last_raw_ms is None:
            self._last_raw_ms = self._last_ms = int(raw[0])
        steps = np.empty_like(raw)
        steps[0] = raw[0] - self._last_raw_ms
        np.subtract(raw[1:], raw[:-1], out=steps[1:])
        if steps.min() < 0:
            wraps = steps < -(_WRAP_MS // 2)
            steps[wraps] += _WRAP_MS
            stats.time_wraps += int(wraps.sum())
            stats.time_resets += int((steps < 0).sum())
        unwrapped_ms = np.cumsum(steps)
        unwrapped_ms += self._last_ms
        forward_ms = int(unwrapped_ms[-1]) - self._last_ms
        self._last_raw_ms, self._last_ms = int(raw[-1]), int(unwrapped_ms[-1])
        if every_timed:
            samples["t_s"] = unwrapped_ms / 1000.0
        else:
            samples["t_s"][timed] = unwrapped_ms / 1000.0
        host_elapsed_s = self._note_host(host_t_s)
        if self.rate_hz and steps.max() * self.rate_hz >= 1500.0:  # a step of 1.5 periods or more
            missing = np.rint(steps * self.rate_hz / 1000.0).astype(np.int64) - 1
            allowed_ms = (host_elapsed_s + JUMP_SLACK_S) * 1000.0 * self.device_speed(host_t_s)
            jumps = (steps > allowed_ms) & (steps > JUMP_MIN_S * 1000.0)  # False where host time is unknown (NaN)
            if jumps.any():
                stats.time_jumps += int(jumps.sum())
                forward_ms -= int(steps[jumps].sum())
                missing[jumps] = 0
            gaps = missing > 0
            stats.dropped_samples += int(missing[gaps].sum())
            if frame_bytes is not None and skipped_before is not None and gaps.any():
                if not every_timed:
                    frame_bytes, skipped_before = frame_bytes[timed], skipped_before[timed]
                lost = missing[gaps] * frame_bytes[gaps] - skipped_before[gaps]
                stats.lost_bytes += int(lost[lost > 0].sum())
        self._device_elapsed_ms += forward_ms

    def assign_steady(self, time_ms: list[int], host_t_s: float) -> list[float] | None:
        """``t_s`` of frames that are all timed and step forward by less than 1.5 periods
        (nothing wrapped, reset, lost or jumped): what ``assign`` would give them, in Python
        floats for a live batch of a few. None, and nothing changed, for any other batch:
        ``assign`` then takes it."""
        last_raw, last_ms = (time_ms[0], time_ms[0]) if self._last_raw_ms is None else (self._last_raw_ms, self._last_ms)
        previous, longest = last_raw, 0
        for raw in time_ms:
            if raw < previous:
                return None
            longest, previous = max(longest, raw - previous), raw
        if self.rate_hz and longest * self.rate_hz >= 1500.0:
            return None
        forward_ms = time_ms[-1] - last_raw
        self._last_raw_ms, self._last_ms = time_ms[-1], last_ms + forward_ms
        self._note_host(host_t_s)
        self._device_elapsed_ms += forward_ms
        return [(last_ms - last_raw + raw) / 1000.0 for raw in time_ms]

    def _note_host(self, host_t_s: float) -> float:
        """The host time of a batch; returns how much passed since the one before (NaN at first)."""
        host_elapsed_s, self._last_host_s = host_t_s - self._last_host_s, host_t_s
        if math.isnan(self._first_host_s):
            self._first_host_s = host_t_s
        return host_elapsed_s

    def device_speed(self, host_t_s: float) -> float:
        """Device seconds per host second since the first frame (at least 1; over at least
        a host second, so that frames queued before the first read do not inflate it)."""
        host_s = max(host_t_s - self._first_host_s, 1.0)
        return max(self._device_elapsed_ms / 1000.0 / host_s, 1.0)


class StreamDecoder:
    """Incremental decoder: feed byte chunks of any size, get samples back."""

    def __init__(self, rate_hz: float | None = None) -> None:
        self.stats = DecoderStats()
        self.clock = DeviceClock(rate_hz)
        self._buffer = bytearray()
        self._counts = PayloadCounts()
        self._skipped_run = 0  # bytes skipped since the last good frame

    def feed(self, chunk: bytes, host_t_s: float = float("nan")) -> np.ndarray:
        """Decode what ``chunk`` completes; an unfinished frame waits for the next chunk."""
        self.stats.bytes_in += len(chunk)
        self._buffer += chunk
        return self._drain(host_t_s, final=False)

    def flush(self, host_t_s: float = float("nan")) -> np.ndarray:
        """End of stream: an incomplete frame is given up and the bytes after it scanned."""
        return self._drain(host_t_s, final=True)

    def _drain(self, host_t_s: float, final: bool) -> np.ndarray:
        buf = self._buffer
        run = imusol_run(buf)
        run_skipped = self._skipped_run if len(run) else 0
        if run_skipped:
            self.stats.resyncs += 1
            self._skipped_run = 0
        payloads: list[bytes] = []
        payload_skipped: list[int] = []
        pos = len(run) * IMUSOL_FRAME_LEN
        while True:
            start = buf.find(SYNC, pos)
            if start < 0:
                keep = 1 if (not final and len(buf) > pos and buf.endswith(SYNC[:1])) else 0
                self._skip(len(buf) - keep - pos)
                pos = len(buf) - keep
                break
            self._skip(start - pos)
            pos = start
            if len(buf) - pos < HEADER_LEN:
                if final:
                    self._skip(len(buf) - pos)
                    pos = len(buf)
                break
            length = buf[pos + 2] | (buf[pos + 3] << 8)
            if length == 0 or length > MAX_PAYLOAD_LEN:
                self.stats.bad_lengths += 1
                self._skip(1)
                pos += 1
                continue
            end = pos + HEADER_LEN + length
            if end > len(buf):
                if final:
                    self._skip(1)
                    pos += 1
                    continue
                break
            crc = buf[pos + 4] | (buf[pos + 5] << 8)
            payload = bytes(buf[pos + HEADER_LEN : end])
            if frame_crc(bytes(buf[pos : pos + 4]), payload) != crc:
                self.stats.crc_errors += 1
                self._skip(1)
                pos += 1
                continue
            payloads.append(payload)
            payload_skipped.append(self._skipped_run)
            if self._skipped_run:
                self.stats.resyncs += 1
                self._skipped_run = 0
            pos = end
        del buf[:pos]
        return self._samples(run, run_skipped, payloads, payload_skipped, host_t_s)

    def _skip(self, n: int) -> None:
        if n > 0:
            self.stats.bytes_skipped += n
            self._skipped_run += n

    def _samples(self, run: np.ndarray, run_skipped: int, payloads: list[bytes], payload_skipped: list[int],
                 host_t_s: float) -> np.ndarray:
        """The samples of a run of 0x91 frames (``imusol_run``) and of the payloads after it,
        with the bytes skipped before the run and before each payload."""
        self.stats.frames += len(run) + len(payloads)
        if not len(run) and 0 < len(payloads) < MIN_RUN_FRAMES and all(is_plain_imusol(p) for p in payloads):
            t_s = self.clock.assign_steady(imusol_times_ms(payloads), host_t_s)
            if t_s is not None:
                return imusol_samples(payloads, t_s, host_t_s)
        blocks = []  # (samples, device time in ms, frame bytes, bytes skipped before), in stream order
        if len(run):
            samples = empty_samples(len(run))
            skipped = np.zeros(len(run), dtype=np.int64)
            skipped[0] = run_skipped
            blocks.append((samples, decode_imusol_frames(run, samples, slice(None)),
                           np.broadcast_to(np.int64(IMUSOL_FRAME_LEN), (len(run),)), skipped))  # a view: no allocation per batch
        if payloads:
            samples, time_ms, usable = decode_payloads(payloads, self._counts)
            self.stats.unknown_tags = self._counts.unknown_tags
            self.stats.truncated_packets = self._counts.truncated_packets
            self.stats.frames_rejected = self._counts.frames_rejected
            self.stats.rejected_tags = dict(self._counts.rejected_tags)
            frame_bytes = np.array([HEADER_LEN + len(p) for p in payloads], dtype=np.int64)
            skipped = np.array(payload_skipped, dtype=np.int64)
            block = (samples, time_ms, frame_bytes, skipped)
            blocks.append(block if usable.all() else tuple(part[usable] for part in block))
        if not blocks:
            return np.zeros(0, dtype=SAMPLE_DTYPE)
        samples, time_ms, frame_bytes, skipped = blocks[0] if len(blocks) == 1 else (np.concatenate(parts) for parts in zip(*blocks))
        self.clock.assign(samples, time_ms, host_t_s, self.stats, frame_bytes, skipped)
        return samples


def imusol_run(buf: bytes | bytearray) -> np.ndarray:
    """The frames at the start of ``buf`` that are back to back, CRC-valid and exactly one
    0x91 packet each, as (k, IMUSOL_FRAME_LEN) uint8 rows: what the live stream's bytes
    almost always are. The scan takes these same frames one by one (about 1 us each in
    Python); checked together they cost half that, after ~10 us of numpy calls, so fewer
    than ``MIN_RUN_FRAMES`` (the 50 Hz odometry's four) are left to the scan."""
    n = len(buf) // IMUSOL_FRAME_LEN
    if n < MIN_RUN_FRAMES or not buf.startswith(SYNC):
        return _NO_RUN
    data = bytes(buf[: n * IMUSOL_FRAME_LEN])
    rows = np.frombuffer(data, dtype=np.uint8).reshape(n, IMUSOL_FRAME_LEN)
    header = rows[:, :HEADER_LEN].view("<u2")  # sync, payload length, CRC
    good = (header[:, 0] == _SYNC_LE) & (header[:, 1] == IMUSOL_DTYPE.itemsize) & (rows[:, HEADER_LEN] == TAG_IMUSOL)
    frame = memoryview(data)
    crc = np.fromiter((frame_crc(frame[i : i + 4], frame[i + HEADER_LEN : i + IMUSOL_FRAME_LEN])
                       for i in range(0, len(data), IMUSOL_FRAME_LEN)), dtype=np.uint16, count=n)
    good &= crc == header[:, 2]
    return rows if good.all() else rows[: int(np.argmin(good))]


def decode_capture(data: bytes, rate_hz: float | None = None) -> tuple[np.ndarray, DecoderStats]:
    """Decode a whole capture at once, vectorised with numpy.

    Gives the same frames and counters as feeding ``data`` to a ``StreamDecoder`` and
    flushing it (``host_t_s`` is NaN: a file has no receive times).
    """
    stats = DecoderStats(bytes_in=len(data))
    raw = np.frombuffer(data, dtype=np.uint8)
    n = raw.size
    if n < HEADER_LEN:
        stats.bytes_skipped = n
        return np.zeros(0, dtype=SAMPLE_DTYPE), stats

    cand = _sync_positions(raw)
    cand = cand[cand + HEADER_LEN <= n]
    length = raw[cand + 2].astype(np.int64) | (raw[cand + 3].astype(np.int64) << 8)
    bad_length = (length == 0) | (length > MAX_PAYLOAD_LEN)
    complete = ~bad_length & (cand + HEADER_LEN + length <= n)
    crc_ok = np.zeros(cand.size, dtype=bool)
    for frame_len in np.flatnonzero(np.bincount(length[complete], minlength=1)):  # the lengths seen, few
        group = np.flatnonzero(complete & (length == frame_len))
        crc_ok[group] = _crc_matches(raw, cand[group], int(frame_len))

    good = np.flatnonzero(crc_ok)
    accepted = good[_non_overlapping(cand[good], cand[good] + HEADER_LEN + length[good])]
    starts, lengths = cand[accepted], length[accepted]
    ends = starts + HEADER_LEN + lengths

    examined = ~_covered(cand, starts, ends)
    stats.frames = int(accepted.size)
    stats.bad_lengths = int((bad_length & examined).sum())
    stats.crc_errors = int((complete & ~crc_ok & examined).sum())
    stats.bytes_skipped = int(n - (ends - starts).sum())
    stats.resyncs = int((starts > np.concatenate([[0], ends[:-1]])).sum())

    skipped_before = starts - np.concatenate([[0], ends[:-1]])
    samples, time_ms, usable = _decode_accepted(raw, starts, lengths, stats)
    DeviceClock(rate_hz).assign(samples, time_ms, float("nan"), stats, (HEADER_LEN + lengths)[usable], skipped_before[usable])
    return samples, stats


# Bulk work goes in blocks of frames that stay in the core's cache from one numpy pass to the
# next (a few hundred kB each): over whole captures every pass would stream from memory.
BLOCK_FRAMES = 8192
SCAN_BYTES = 1 << 20


def _sync_positions(raw: np.ndarray) -> np.ndarray:
    """Every position of the sync pattern: its first byte everywhere, its second at those few
    places only, a megabyte at a time."""
    parts = []
    for begin in range(0, raw.size - 1, SCAN_BYTES):
        segment = raw[begin : begin + SCAN_BYTES + 1]
        first = np.flatnonzero(segment[:-1] == SYNC[0])
        parts.append(begin + first[segment[first + 1] == SYNC[1]])
    return np.concatenate(parts) if parts else np.zeros(0, dtype=np.int64)


def _crc_matches(raw: np.ndarray, starts: np.ndarray, payload_len: int) -> np.ndarray:
    """CRC check of the frames at ``starts``, in blocks that stay in cache while transposed."""
    windows = np.lib.stride_tricks.sliding_window_view(raw, HEADER_LEN + payload_len)
    even = HEADER_LEN + payload_len - payload_len % 2
    ok = np.empty(starts.size, dtype=bool)
    for first in range(0, starts.size, BLOCK_FRAMES):
        rows = windows[starts[first : first + BLOCK_FRAMES]]
        words = rows[:, :even].view("<u2").T.copy()  # header 0-1, 2-3, the CRC at 4-5, then the payload
        crc = crc16_words(words, rows[:, -1] if payload_len % 2 else None, skip=2)
        ok[first : first + BLOCK_FRAMES] = crc == words[2]
    return ok


def _non_overlapping(starts: np.ndarray, ends: np.ndarray) -> np.ndarray:
    """Mask of frames a left-to-right scan keeps: a frame inside a kept one is skipped.

    A frame that starts at or after every earlier frame's end is kept whatever came before;
    only the others, rare (a sync pattern inside a payload that also passes the CRC, or whole
    frames nested in a longer one), are walked in Python, each against the end of the last
    frame kept before it.
    """
    keep = np.ones(starts.size, dtype=bool)
    overlapped = np.zeros(starts.size, dtype=bool)
    overlapped[1:] = starts[1:] < np.maximum.accumulate(ends)[:-1]
    last_end = -1
    for i in np.flatnonzero(overlapped):
        if not overlapped[i - 1]:  # frame i - 1 starts after everything before it: kept
            last_end = ends[i - 1]
        if starts[i] < last_end:
            keep[i] = False
        else:
            last_end = ends[i]
    return keep


def _covered(positions: np.ndarray, starts: np.ndarray, ends: np.ndarray) -> np.ndarray:
    """True where a position lies strictly inside an accepted frame (after its start)."""
    if starts.size == 0:
        return np.zeros(positions.size, dtype=bool)
    j = np.searchsorted(starts, positions, side="right") - 1
    inside = (j >= 0) & (positions < ends[np.maximum(j, 0)])
    return inside & (positions != starts[np.maximum(j, 0)])


def _decode_accepted(raw: np.ndarray, starts: np.ndarray, lengths: np.ndarray, stats: DecoderStats):
    samples = empty_samples(starts.size)
    time_ms = np.full(starts.size, -1, dtype=np.int64)
    imusol = (lengths == IMUSOL_DTYPE.itemsize) & (raw[starts + HEADER_LEN] == TAG_IMUSOL)
    if imusol.any():
        windows = np.lib.stride_tricks.sliding_window_view(raw, IMUSOL_FRAME_LEN)
        if imusol.all():  # a capture of 0x91 frames: block by block, each in place
            for first in range(0, starts.size, BLOCK_FRAMES):
                block = slice(first, first + BLOCK_FRAMES)
                time_ms[block] = decode_imusol_frames(windows[starts[block]], samples[block], slice(None))
        else:
            fast = np.flatnonzero(imusol)
            time_ms[fast] = decode_imusol_frames(windows[starts[fast]], samples, fast)
    slow = np.flatnonzero(~imusol)
    usable = np.ones(starts.size, dtype=bool)
    if slow.size:
        counts = PayloadCounts()
        payloads = [raw[s + HEADER_LEN : s + HEADER_LEN + l].tobytes() for s, l in zip(starts[slow], lengths[slow])]
        samples[slow], time_ms[slow], usable[slow] = decode_payloads(payloads, counts)
        stats.unknown_tags += counts.unknown_tags
        stats.truncated_packets += counts.truncated_packets
        stats.frames_rejected += counts.frames_rejected
        stats.rejected_tags = dict(counts.rejected_tags)
    return samples[usable], time_ms[usable], usable
