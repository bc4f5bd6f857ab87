import binascii
import math
import struct

import numpy as np
import pytest

from firmware_io.decoder import StreamDecoder, decode_capture
from firmware_io.protocol import (
    CRC_TABLE8,
    crc16,
    crc16_rows,
    encode_frame,
    encode_imusol_frames,
)
from firmware_io.rotations import quat_to_euler
from firmware_io.schema import STANDARD_GRAVITY_MPS2, empty_samples

VECTOR_91 = bytes.fromhex(
    "5AA54C0014BB9108152309A2C44708151C00CCE861BE9A35563E65EA723F31D07CBD75DDC5BB6BD724BC"
    "8988FC4001006A41AB2A70C296D45041ED034341 41F4F4C2CCCAF8BE736A19BEF0001C3D8D375C3F".replace(" ", "")
)
VECTOR_LEGACY = bytes.fromhex("5AA51500A98BA0EAFFD00345FFB0000000000000D087006F27F5FF")
DEG = math.pi / 180


def test_crc_of_published_vectors():
    assert len(VECTOR_91) == 82
    assert crc16(VECTOR_91[:4] + VECTOR_91[6:]) == 0xBB14
    assert crc16(VECTOR_LEGACY[:4] + VECTOR_LEGACY[6:]) == 0x8BA9


def test_0x91_vector_decodes_to_published_values():
    samples, stats = decode_capture(VECTOR_91)
    assert stats.frames == 1 and stats.crc_errors == 0 and stats.bytes_skipped == 0
    s = samples[0]
    assert s["t_s"] == pytest.approx(1840.392)
    assert s["temperature_c"] == 35
    assert s["pressure_pa"] == pytest.approx(100676.07, abs=0.01)
    np.testing.assert_allclose(s["acc_mps2"] / STANDARD_GRAVITY_MPS2, [-0.22061, 0.20919, 0.94889], atol=1e-5)
    np.testing.assert_allclose(s["gyro_radps"] / DEG, [-0.061722, -0.0060384, -0.0100611], rtol=1e-4)
    np.testing.assert_allclose(s["mag_uT"], [7.8917, 14.6250, -60.0417], atol=1e-4)
    np.testing.assert_allclose(s["euler_rad"] / DEG, [13.0519, 12.1885, -122.4771], atol=1e-4)
    np.testing.assert_allclose(s["quat_wxyz"], [-0.48592, -0.14982, 0.038087, 0.86022], atol=1e-5)


def test_legacy_vector_decodes_to_published_values():
    samples, stats = decode_capture(VECTOR_LEGACY)
    assert stats.frames == 1
    s = samples[0]
    mg = s["acc_mps2"] / STANDARD_GRAVITY_MPS2 * 1000
    np.testing.assert_allclose(mg, [-22, 976, -187], atol=1e-3)
    np.testing.assert_array_equal(s["gyro_radps"], [0, 0, 0])
    np.testing.assert_allclose(s["euler_rad"] / DEG, [100.95, 1.35, -1.1], atol=1e-4)  # roll, pitch, yaw
    assert np.isnan(s["t_s"])  # a file has no receive time and legacy frames carry none
    assert np.isnan(s["quat_wxyz"]).all() and np.isnan(s["mag_uT"]).all()


def test_legacy_frames_take_the_host_time():
    decoder = StreamDecoder()
    samples = decoder.feed(VECTOR_LEGACY, host_t_s=12.5)
    assert samples["t_s"][0] == 12.5 and samples["host_t_s"][0] == 12.5


def test_every_legacy_packet_kind_in_one_frame():
    payload = (
        bytes([0x90, 7])
        + bytes([0xA0]) + struct.pack("<3h", 0, 0, 1000)
        + bytes([0xA5]) + struct.pack("<3h", 100, -200, 300)
        + bytes([0xB1]) + struct.pack("<3h", 10, 20, -30)
        + bytes([0xC0]) + struct.pack("<3h", 123, -456, 789)
        + bytes([0xD9]) + struct.pack("<3f", 1.5, 2.5, -90.0)
        + bytes([0xD1]) + struct.pack("<4f", 1.0, 0.0, 0.0, 0.0)
        + bytes([0xF0]) + struct.pack("<f", 101325.0)
        + bytes([0xEE])  # unknown tag: the walk stops, what came before stands
    )
    samples, stats = decode_capture(encode_frame(payload))
    s = samples[0]
    assert s["user_id"] == 7
    np.testing.assert_allclose(s["lin_acc_mps2"], np.array([100, -200, 300]) * 1e-3 * STANDARD_GRAVITY_MPS2, rtol=1e-6)
    np.testing.assert_allclose(s["gyro_radps"], np.array([1.0, 2.0, -3.0]) * DEG, rtol=1e-6)
    np.testing.assert_allclose(s["mag_uT"], [12.3, -45.6, 78.9], rtol=1e-6)
    np.testing.assert_allclose(s["euler_rad"], np.array([2.5, 1.5, -90.0]) * DEG, rtol=1e-6)
    np.testing.assert_array_equal(s["quat_wxyz"], [1, 0, 0, 0])
    assert s["pressure_pa"] == 101325.0
    assert stats.unknown_tags == 1


def test_truncated_packet_is_counted_not_raised():
    payload = bytes([0xA0]) + b"\x01\x02"  # acc packet needs six bytes
    samples, stats = decode_capture(encode_frame(payload))
    assert stats.frames == 1 and stats.truncated_packets == 1
    assert len(samples) == 0 and stats.frames_rejected == 1


VECTOR_HI81 = bytes.fromhex(
    "5aa56800700481000201150943c83e02000083003c0036018ffbe80431047c02b2f9bffe607900102418071c"
    "0a1beb749a0e8a0e2e1820203b10190465f1996a5d453161ce1706d100000c07011c000000b9fc0100000200"
    "0000c6ff0801e7ff7f1241004e61ce1704cf00000000"
)


@pytest.mark.parametrize("name,frame,tag", [
    ("an 0x83 packet", encode_frame(bytes([0x83]) + bytes(range(60))), 0x83),
    ("an 0x92 packet", encode_frame(bytes([0x92]) + bytes(range(40))), 0x92),
    ("a short 0x91 payload", encode_frame(VECTOR_91[6:50]), 0x91),
    ("a short HI81 payload", encode_frame(VECTOR_HI81[6:80]), 0x81),
])
def test_frames_of_other_packets_give_no_sample_in_either_decoder(name, frame, tag):
    good = VECTOR_91
    data = good + frame + good
    for samples, stats in (decode_capture(data), stream(data)):
        assert stats.frames == 3, name
        assert len(samples) == 2 and stats.frames_rejected == 1 and stats.rejected_tags == {tag: 1}, name
        np.testing.assert_array_equal(samples["t_s"], [samples["t_s"][0]] * 2)


def test_hiPNUCs_hi81_vector_decodes_to_its_imu_fields_in_both_decoders():
    """HI81 (fixed point) as HiPNUC's decoder lays it out: rates x 0.001 rad/s, specific force
    x 0.0048828 m/s^2, field x 0.030517 uT, quaternion x 1e-4; time from the GPS time of week."""
    for samples, stats in (decode_capture(VECTOR_HI81), stream(VECTOR_HI81)):
        assert len(samples) == 1 and stats.frames_rejected == 0 and stats.rejected_tags == {}
        sample = samples[0]
        np.testing.assert_allclose(sample["gyro_radps"], [0.131, 0.060, 0.310], rtol=1e-6)
        np.testing.assert_allclose(sample["acc_mps2"], np.array([-1137, 1256, 1073]) * 0.0048828, rtol=1e-6)
        np.testing.assert_allclose(sample["mag_uT"], np.array([636, -1614, -321]) * 0.030517, rtol=1e-6)
        np.testing.assert_allclose(sample["quat_wxyz"], [0.8224, 0.4155, 0.1049, -0.3739], rtol=1e-6)
        assert np.linalg.norm(sample["acc_mps2"]) == pytest.approx(9.79, abs=0.01)  # gravity, at rest
        assert sample["temperature_c"] == 36 and sample["pressure_pa"] == pytest.approx(131072.0)
        assert sample["t_s"] == pytest.approx(37668.931)
        np.testing.assert_allclose(sample["euler_rad"], quat_to_euler(sample["quat_wxyz"].astype(np.float64)), atol=1e-6)


def stream(data: bytes):
    decoder = StreamDecoder()
    samples = np.concatenate([decoder.feed(data[i : i + 7]) for i in range(0, len(data), 7)] + [decoder.flush()])
    return samples, decoder.stats


def test_hi81_vector_is_a_valid_frame():
    assert len(VECTOR_HI81) == 110 and VECTOR_HI81[2:4] == b"\x68\x00"
    assert crc16(VECTOR_HI81[:4] + VECTOR_HI81[6:]) == 0x0470


def test_crc16_rows_matches_binascii_for_odd_and_even_lengths():
    rng = np.random.default_rng(1)
    for width in (1, 2, 7, 80, 81):
        rows = rng.integers(0, 256, (50, width), dtype=np.uint8)
        expected = [binascii.crc_hqx(r.tobytes(), 0) for r in rows]
        np.testing.assert_array_equal(crc16_rows(rows), expected)
    assert CRC_TABLE8[1] == 0x1021


def test_encode_decode_round_trip():
    rng = np.random.default_rng(2)
    n = 500
    samples = empty_samples(n)
    samples["acc_mps2"] = rng.normal(0, 5, (n, 3))
    samples["gyro_radps"] = rng.normal(0, 1, (n, 3))
    samples["mag_uT"] = rng.normal(0, 40, (n, 3))
    q = rng.normal(size=(n, 4))
    samples["quat_wxyz"] = q / np.linalg.norm(q, axis=1, keepdims=True)
    samples["pressure_pa"] = 101000.0
    samples["temperature_c"] = 31.0
    time_ms = 1000 + 5 * np.arange(n)
    data = encode_imusol_frames(samples, time_ms)
    assert len(data) == 82 * n
    decoded, stats = decode_capture(data, rate_hz=200)
    assert stats.frames == n and stats.crc_errors == 0 and stats.dropped_samples == 0
    np.testing.assert_allclose(decoded["t_s"], time_ms / 1000.0)
    for field in ("acc_mps2", "gyro_radps", "mag_uT", "quat_wxyz"):
        np.testing.assert_allclose(decoded[field], samples[field], rtol=2e-6, atol=1e-6)
    np.testing.assert_allclose(decoded["euler_rad"], quat_to_euler(samples["quat_wxyz"]), atol=1e-5)
    assert (decoded["temperature_c"] == 31).all()


def test_encode_frame_refuses_impossible_payloads():
    with pytest.raises(ValueError, match="payload length"):
        encode_frame(b"")
    with pytest.raises(ValueError, match="payload length"):
        encode_frame(bytes(507))


def test_hi83_frames_follow_the_vendors_bitmap_layout_and_give_no_sample():
    """What the emulator sends as HI83: the tag, status, INS status, a bitmap, then each field
    the bitmap names in bit order (HiPNUC's hipnuc_dec.c), read here with struct. The decoder
    counts such frames as rejected HI83, never as samples."""
    from firmware_io.protocol import HI83_FRAME_LEN, encode_hi83_frames

    samples = empty_samples(3)
    samples["acc_mps2"] = [[0.0, 0.0, STANDARD_GRAVITY_MPS2]] * 3
    samples["gyro_radps"] = [[0.0, 0.0, np.pi]] * 3
    samples["mag_uT"] = [[20.0, -5.0, 40.0]] * 3
    samples["quat_wxyz"] = [1.0, 0.0, 0.0, 0.0]
    data = encode_hi83_frames(samples, np.array([1000, 1005, 1010]))
    assert len(data) == 3 * HI83_FRAME_LEN
    payload = data[6:HI83_FRAME_LEN]
    tag, _status, _ins, bitmap = struct.unpack_from("<BHBI", payload, 0)
    assert tag == 0x83 and bitmap == 0b111111  # acc, gyro, mag, rpy, quat, system time
    fields = struct.unpack_from("<3f3f3f3f4fQ", payload, 8)
    assert fields[0:3] == pytest.approx((0.0, 0.0, 1.0))  # g
    assert fields[3:6] == pytest.approx((0.0, 0.0, 180.0))  # deg/s
    assert fields[6:9] == pytest.approx((20.0, -5.0, 40.0))  # uT
    assert fields[12:16] == pytest.approx((1.0, 0.0, 0.0, 0.0)) and fields[16] == 1_000_000  # us
    decoded, stats = decode_capture(data)
    assert len(decoded) == 0 and stats.frames == 3 and stats.rejected_tags == {0x83: 3} and stats.crc_errors == 0
