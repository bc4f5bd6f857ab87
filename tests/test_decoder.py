import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from firmware_io.decoder import StreamDecoder, decode_capture, imusol_run
from firmware_io.protocol import encode_frame, encode_imusol_frames, frame_crc
from firmware_io.schema import empty_samples

FIELDS = ("t_s", "acc_mps2", "gyro_radps", "mag_uT", "quat_wxyz")


def frames(n: int, start_ms: int = 0, step_ms: int = 5, seed: int = 0) -> bytes:
    rng = np.random.default_rng(seed)
    samples = empty_samples(n)
    samples["acc_mps2"] = rng.normal(0, 3, (n, 3))
    samples["gyro_radps"] = rng.normal(0, 1, (n, 3))
    samples["mag_uT"] = rng.normal(0, 30, (n, 3))
    samples["quat_wxyz"] = [1, 0, 0, 0]
    return encode_imusol_frames(samples, start_ms + step_ms * np.arange(n))


def stream_decode(data: bytes, cuts: list[int], rate_hz: float | None = None) -> tuple[np.ndarray, object]:
    decoder = StreamDecoder(rate_hz)
    parts, last = [], 0
    for cut in sorted(set(c for c in cuts if 0 < c < len(data))) + [len(data)]:
        parts.append(decoder.feed(data[last:cut]))
        last = cut
    parts.append(decoder.flush())
    return np.concatenate(parts), decoder.stats


def assert_same_samples(a: np.ndarray, b: np.ndarray) -> None:
    assert len(a) == len(b)
    for field in FIELDS:
        np.testing.assert_array_equal(a[field], b[field])


COMPARED = ("frames", "bytes_skipped", "crc_errors", "bad_lengths", "resyncs", "unknown_tags", "truncated_packets", "frames_rejected",
            "rejected_tags")


def assert_same_stats(a, b) -> None:
    for name in COMPARED:
        assert getattr(a, name) == getattr(b, name), name


@settings(max_examples=300, suppress_health_check=[HealthCheck.too_slow])
@given(st.binary(max_size=3000), st.lists(st.integers(0, 3000), max_size=20))
def test_random_bytes_never_raise_and_both_decoders_agree(data, cuts):
    bulk, bulk_stats = decode_capture(data)
    streamed, stream_stats = stream_decode(data, cuts)
    assert_same_samples(bulk, streamed)
    assert_same_stats(bulk_stats, stream_stats)
    assert bulk_stats.bytes_skipped + 82 * bulk_stats.frames <= len(data)


garbage_without_sync = st.binary(max_size=60).map(lambda b: b.replace(b"\x5a", b"\x00"))


@settings(max_examples=200, suppress_health_check=[HealthCheck.too_slow])
@given(
    st.lists(garbage_without_sync, min_size=1, max_size=30),
    st.lists(st.integers(0, 5000), max_size=40),
    st.integers(0, 2**31),
)
def test_frames_buried_in_garbage_are_all_recovered(garbage, cuts, seed):
    n = len(garbage)
    clean = frames(n, seed=seed % 1000)
    data = b"".join(g + clean[82 * i : 82 * (i + 1)] for i, g in enumerate(garbage))
    expected, _ = decode_capture(clean)
    streamed, stats = stream_decode(data, cuts)
    assert_same_samples(streamed, expected)
    assert stats.bytes_skipped == sum(len(g) for g in garbage)
    assert stats.crc_errors == 0
    bulk, bulk_stats = decode_capture(data)
    assert_same_samples(bulk, expected)
    assert_same_stats(bulk_stats, stats)


@settings(max_examples=150)
@given(st.integers(0, 40 * 82 - 1), st.integers(1, 255), st.lists(st.integers(0, 4000), max_size=10))
def test_a_corrupted_byte_costs_exactly_its_frame(position, flip, cuts):
    clean = frames(40, seed=3)
    damaged = bytearray(clean)
    damaged[position] ^= flip
    streamed, stats = stream_decode(bytes(damaged), cuts)
    expected, _ = decode_capture(clean)
    keep = np.ones(40, dtype=bool)
    keep[position // 82] = False
    assert_same_samples(streamed, expected[keep])
    assert stats.frames == 39


def test_bad_length_and_crc_are_counted_separately():
    good = frames(3)
    bad_len = b"\x5a\xa5\xff\x7f\x00\x00"  # 32767 bytes claimed: impossible
    bad_crc = bytearray(frames(1, start_ms=99))
    bad_crc[10] ^= 0x55
    samples, stats = decode_capture(good[:82] + bad_len + bytes(bad_crc) + good[82:])
    assert stats.frames == 3
    assert stats.bad_lengths == 1 and stats.crc_errors == 1
    assert stats.bytes_skipped == len(bad_len) + 82
    assert stats.resyncs == 1


def test_time_unwraps_across_the_u32_wrap_and_counts_drops():
    start = 2**32 - 12  # wraps after a few samples
    data = frames(10, start_ms=start)
    bulk, bulk_stats = decode_capture(data)
    np.testing.assert_array_equal(np.diff(np.rint(bulk["t_s"] * 1000).astype(np.int64)), [5] * 9)
    assert bulk_stats.time_wraps == 1
    # drop frames 4 and 5
    data = data[: 4 * 82] + data[6 * 82 :]
    decoder = StreamDecoder(rate_hz=200)
    samples = np.concatenate([decoder.feed(data[i : i + 100]) for i in range(0, len(data), 100)])
    t_ms = np.rint(samples["t_s"] * 1000).astype(np.int64)
    np.testing.assert_array_equal(np.diff(t_ms), [5, 5, 5, 15, 5, 5, 5])
    assert t_ms[-1] == start + 45
    assert decoder.stats.time_wraps == 1
    assert decoder.stats.dropped_samples == 2


@settings(max_examples=200, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.tuples(st.integers(1, 12), st.integers(0, 12 * 82)), min_size=1, max_size=25),
       st.lists(st.integers(0, 30000), max_size=20))
def test_bytes_lost_from_the_ends_of_writes_are_counted_exactly(writes, cuts):
    """A device (or a pty) that drops the rest of a write when its buffer is full: frames go
    out in writes of whole frames, each losing a tail of any length. Both decoders count
    every lost byte as lost, no more, whatever the reads' boundaries. The first and the last
    frame arrive: a loss has to have frames on both sides to show as a gap in device time."""
    n = sum(count for count, _ in writes) + 2
    clean = frames(n, start_ms=1000)
    kept, lost, frames_lost, pos = [clean[:82]], 0, 0, 82
    for count, tail in writes:
        write = clean[pos : pos + 82 * count]
        tail = min(tail, len(write))
        kept.append(write[: len(write) - tail])
        lost, frames_lost = lost + tail, frames_lost - (-tail // 82)
        pos += len(write)
    data = b"".join(kept) + clean[pos:]
    _, bulk_stats = decode_capture(data, rate_hz=200)
    _, stream_stats = stream_decode(data, cuts, rate_hz=200)
    assert bulk_stats.lost_bytes == stream_stats.lost_bytes == lost
    assert bulk_stats.dropped_samples == stream_stats.dropped_samples == frames_lost


def test_stray_bytes_between_whole_frames_are_not_loss():
    """Stray bytes without a gap in device time lose nothing; next to a gap they are taken for
    the head of a torn frame, so the count is short by at most their number."""
    data = frames(5, start_ms=1000) + b"\x01\x02\x03" + frames(5, start_ms=1025)
    _, stats = decode_capture(data, rate_hz=200)
    assert stats.bytes_skipped == 3 and stats.dropped_samples == 0 and stats.lost_bytes == 0
    data = frames(5, start_ms=1000) + b"\x07" * 90 + frames(3, start_ms=1040)
    _, stats = decode_capture(data, rate_hz=200)
    assert stats.dropped_samples == 3 and stats.lost_bytes == 3 * 82 - 90


def test_a_forward_clock_jump_is_not_counted_as_lost_samples():
    """An hour forward in device time between two reads a tenth of a second apart is the
    clock jumping (720,000 samples could not have been sent); a gap the host time allows
    is loss."""
    decoder = StreamDecoder(rate_hz=200)
    decoder.feed(frames(20, start_ms=1000), host_t_s=10.0)
    decoder.feed(frames(20, start_ms=1000 + 3_600_000), host_t_s=10.1)
    assert decoder.stats.time_jumps == 1 and decoder.stats.dropped_samples == 0
    decoder.feed(frames(20, start_ms=1000 + 3_600_000 + 100 + 500), host_t_s=10.7)  # 0.5 s of frames missing
    assert decoder.stats.time_jumps == 1 and decoder.stats.dropped_samples == 100
    _, offline = decode_capture(frames(3, start_ms=0) + frames(3, start_ms=3_600_000), rate_hz=200)
    assert offline.time_jumps == 0 and offline.dropped_samples > 0  # no host time: every gap is loss


def test_device_reset_is_reported():
    data = frames(3, start_ms=100_000) + frames(3, start_ms=0)
    samples, stats = decode_capture(data, rate_hz=200)
    assert stats.time_resets == 1 and stats.time_wraps == 0


def test_multi_packet_frame_with_0x91_and_user_id():
    one = frames(1, start_ms=1234)
    payload = one[6:] + bytes([0x90, 42])
    samples, stats = decode_capture(encode_frame(payload))
    assert stats.frames == 1
    assert samples[0]["user_id"] == 42
    assert samples[0]["t_s"] == 1.234


def test_the_run_of_0x91_frames_ends_at_the_first_frame_the_scan_would_treat_otherwise():
    clean = frames(20, seed=5)
    assert len(imusol_run(clean)) == 20 and len(imusol_run(clean + clean[:50])) == 20
    assert len(imusol_run(clean[: 15 * 82])) == 0  # too few to be worth the numpy calls
    assert imusol_run(clean[1:]).shape == (0, 82)  # not at a frame's start: the scan's business
    damaged = bytearray(clean)
    damaged[17 * 82 + 30] ^= 0x40
    assert len(imusol_run(bytes(damaged))) == 17
    other_tag = bytearray(clean)
    other_tag[16 * 82 + 6] = 0x92  # a frame of the same length holding another packet
    other_tag[16 * 82 + 4 : 16 * 82 + 6] = frame_crc(bytes(other_tag[16 * 82 : 16 * 82 + 4]),
                                                     bytes(other_tag[16 * 82 + 6 : 17 * 82])).to_bytes(2, "little")
    assert len(imusol_run(bytes(other_tag))) == 16
    np.testing.assert_array_equal(imusol_run(clean)[3], np.frombuffer(clean[3 * 82 : 4 * 82], dtype=np.uint8))


@settings(max_examples=150)
@given(st.lists(st.sampled_from(["good"] * 6 + ["other", "crc", "garbage"]), min_size=1, max_size=60),
       st.lists(st.integers(0, 3000), max_size=12))
def test_streams_of_mostly_0x91_frames_decode_as_the_bulk_decoder_does(kinds, cuts):
    """Runs of good frames broken by a same-length frame of another packet, a bad CRC or
    stray bytes, cut anywhere: the live decoder's run and scan agree with the bulk one."""
    clean = frames(len(kinds), seed=len(kinds))
    parts = []
    for i, kind in enumerate(kinds):
        frame = bytearray(clean[82 * i : 82 * (i + 1)])
        if kind == "other":
            frame[6] = 0x92
            frame[4:6] = frame_crc(bytes(frame[:4]), bytes(frame[6:])).to_bytes(2, "little")
        elif kind == "crc":
            frame[40] ^= 0x11
        elif kind == "garbage":
            frame = b"\x01\x02\x03" + frame
        parts.append(bytes(frame))
    data = b"".join(parts)
    bulk, bulk_stats = decode_capture(data)
    streamed, stream_stats = stream_decode(data, cuts)
    assert_same_samples(bulk, streamed)
    assert_same_stats(bulk_stats, stream_stats)
    assert stream_stats.frames == sum(k != "crc" for k in kinds)


def nested(inner: bytes, junk: bytes = b"\x00") -> bytes:
    """A CRC-valid frame whose payload is ``junk`` and then ``inner``, whole frames included."""
    return encode_frame(junk + inner)


def test_frames_nested_in_a_valid_frame_are_part_of_it_for_both_decoders():
    """The issue's case: a valid outer frame holding a junk byte and two whole 0x91 frames. The
    scan takes the outer frame (its payload is no known packet) and skips what is inside."""
    data = nested(frames(1, start_ms=1000) + frames(1, start_ms=1010))
    assert len(data) == 171
    bulk, bulk_stats = decode_capture(data)
    streamed, stream_stats = stream_decode(data, [])
    assert len(bulk) == len(streamed) == 0
    assert bulk_stats.frames == stream_stats.frames == 1 and bulk_stats.bytes_skipped == stream_stats.bytes_skipped == 0
    assert_same_stats(bulk_stats, stream_stats)
    three = decode_capture(nested(frames(3, start_ms=1000)) + frames(2, start_ms=2000))
    assert len(three[0]) == 2 and three[1].frames == 3 and three[1].bytes_skipped == 0


pieces = st.one_of(
    st.integers(1, 4).map(lambda n: frames(n, start_ms=5000)),
    st.tuples(st.integers(1, 4), st.binary(max_size=3)).map(lambda a: nested(frames(a[0], start_ms=7000), a[1])),
    st.tuples(st.integers(1, 2), st.integers(1, 2)).map(lambda a: nested(nested(frames(a[0], start_ms=9000)) * a[1])),
    st.binary(max_size=20),
    st.integers(1, 81).map(lambda k: frames(1, start_ms=100)[:k]),  # a frame cut short
)


@settings(max_examples=300, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(pieces, min_size=1, max_size=12), st.lists(st.integers(0, 3000), max_size=20))
def test_nested_and_torn_frames_decode_alike_in_bulk_and_in_a_stream(parts, cuts):
    data = b"".join(parts)
    bulk, bulk_stats = decode_capture(data)
    streamed, stream_stats = stream_decode(data, cuts)
    assert_same_samples(bulk, streamed)
    assert_same_stats(bulk_stats, stream_stats)
    for stats in (bulk_stats, stream_stats):
        assert all(value >= 0 for value in stats.as_dict().values() if isinstance(value, int)), stats
        assert stats.bytes_skipped <= len(data)


def test_a_frame_whose_last_byte_is_the_sync_byte_is_consumed_whole():
    # The stream decoder kept a trailing 0x5A for the next read even when it closed a frame:
    # one byte skipped and a resync counted at the next frame, that the bulk decoder never saw.
    frame = encode_frame(bytes([0x91]) + bytes(74) + b"\x5a")
    decoder = StreamDecoder()
    streamed = np.concatenate([decoder.feed(frame), decoder.feed(frame), decoder.flush()])
    bulk, bulk_stats = decode_capture(frame + frame)
    assert len(streamed) == len(bulk) == 2
    assert decoder.stats.bytes_skipped == bulk_stats.bytes_skipped == 0
    assert decoder.stats.resyncs == bulk_stats.resyncs == 0


ALL_FIELDS = [name for name in empty_samples(0).dtype.names]


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(payloads=st.lists(st.binary(min_size=75, max_size=75), min_size=1, max_size=40),
       steps=st.lists(st.sampled_from([5, 5, 5, 0, 4, 6, 7, 10, 12, -5, -(1 << 31), 61_000, (1 << 32) - 5]), min_size=40, max_size=40),
       start=st.integers(0, (1 << 32) - 1), rate_hz=st.sampled_from([None, 200.0]), cuts=st.lists(st.integers(0, 40 * 82), max_size=20))
def test_live_batches_of_plain_0x91_frames_decode_as_in_bulk(payloads, steps, start, rate_hz, cuts):
    # Any packet contents (NaNs, denormals, infinities), and device times that step evenly,
    # late, back, over the wrap or far ahead, fed a few frames at a time (the Python path) or
    # more: every field and counter as the bulk decoder's.
    times = np.cumsum([start] + steps[: len(payloads) - 1]) % (1 << 32)
    data = b"".join(encode_frame(bytes([0x91]) + p[:7] + int(t).to_bytes(4, "little") + p[11:]) for p, t in zip(payloads, times))
    bulk, bulk_stats = decode_capture(data, rate_hz)
    decoder = StreamDecoder(rate_hz)
    parts, last = [], 0
    for cut in sorted(set(c for c in cuts if 0 < c < len(data))) + [len(data)]:
        parts.append(decoder.feed(data[last:cut], 0.001 * cut))
        last = cut
    streamed = np.concatenate(parts + [decoder.flush()])
    assert len(streamed) == len(bulk) == len(payloads)
    for name in ALL_FIELDS:
        if name != "host_t_s":
            np.testing.assert_array_equal(streamed[name], bulk[name], err_msg=name)
    compared = {k: v for k, v in decoder.stats.as_dict().items() if k not in ("dropped_samples", "lost_bytes", "time_jumps")}
    assert compared == {k: v for k, v in bulk_stats.as_dict().items() if k in compared}
    assert streamed.flags.writeable
