"""HiPNUC CH110 binary protocol: frames, CRC, packets, and the 0x91 encoder.

Frame (little-endian): ``5A A5 | len u16 | crc u16 | payload[len]``. The CRC is
CRC-16/XMODEM over the first four header bytes followed by the payload. A payload holds
one or more packets, each opening with a one-byte tag (see ``ch110-protocol.md``).

Everything here works on numpy arrays of frames at once where it can, because captured
files hold millions of frames; the per-frame paths share the same packet tables.
"""
from __future__ import annotations

import binascii
import math
import struct
from dataclasses import dataclass, field

import numpy as np

from firmware_io.rotations import quat_to_euler
from firmware_io.schema import SAMPLE_DTYPE, STANDARD_GRAVITY_MPS2, empty_samples

SYNC = b"\x5a\xa5"
HEADER_LEN = 6
MAX_PAYLOAD_LEN = 506  # the vendor decoder's 512-byte buffer less the header

TAG_IMUSOL = 0x91
IMUSOL_DTYPE = np.dtype(
    [
        ("tag", "u1"),
        ("status", "<u2"),
        ("temperature_c", "i1"),
        ("pressure_pa", "<f4"),
        ("time_ms", "<u4"),
        ("acc_g", "<f4", (3,)),
        ("gyro_dps", "<f4", (3,)),
        ("mag_uT", "<f4", (3,)),
        ("rpy_deg", "<f4", (3,)),
        ("quat_wxyz", "<f4", (4,)),
    ]
)
assert IMUSOL_DTYPE.itemsize == 76
IMUSOL_FRAME_LEN = HEADER_LEN + IMUSOL_DTYPE.itemsize  # 82 bytes on the wire
# A whole 0x91 frame as a record: the packet's fields behind the header, so that rows of
# frames read as packets in place, without a copy of their payloads.
IMUSOL_FRAME_DTYPE = np.dtype({"names": list(IMUSOL_DTYPE.names),
                               "formats": [IMUSOL_DTYPE.fields[name][0] for name in IMUSOL_DTYPE.names],
                               "offsets": [HEADER_LEN + IMUSOL_DTYPE.fields[name][1] for name in IMUSOL_DTYPE.names],
                               "itemsize": IMUSOL_FRAME_LEN})

_DEG = math.pi / 180.0
# The scales of 0x91's g and degrees, in the precision the samples are computed in.
STANDARD_GRAVITY_MPS2_F32, DEG_F32 = np.float32(STANDARD_GRAVITY_MPS2), np.float32(_DEG)

# HI81, the INS packet of HiPNUC's newer firmware, fixed point (HiPNUC's decoder, hipnuc_dec.h):
# a CH110 set to it (AT+SETPTL) sends it in place of 0x91. Only the IMU fields are read.
TAG_HI81 = 0x81
HI81_DTYPE = np.dtype(
    [
        ("tag", "u1"),
        ("status", "<u2"),
        ("ins_status", "u1"),
        ("gps_week", "<u2"),
        ("gps_tow_ms", "<u4"),  # GPS time of week; 0 without a fix
        ("reserved", "<u2"),
        ("gyro", "<i2", (3,)),  # x 0.001 rad/s
        ("acc", "<i2", (3,)),  # x 0.0048828 m/s^2
        ("mag", "<i2", (3,)),  # x 0.030517 uT
        ("pressure", "<i2"),  # Pa - 100000
        ("odometer", "<i2"),
        ("temperature_c", "i1"),
        ("utc", "u1", (5,)),
        ("utc_ms", "<u2"),
        ("rpy", "<i2", (2,)),
        ("yaw", "<u2"),
        ("quat", "<i2", (4,)),  # x 0.0001, w x y z
        ("rest", "u1", (48,)),  # position, GNSS quality, velocity, ENU acceleration
    ]
)
assert HI81_DTYPE.itemsize == 104
_HI81_SCALE = {"gyro": 0.001, "acc": 0.0048828, "mag": 0.030517, "quat": 1e-4}
PACKET_NAMES = {0x81: "HI81", 0x83: "HI83", 0x92: "HI92", 0x91: "HI91"}


def packet_name(tag: int) -> str:
    """HiPNUC's name of a packet tag (``HI83``), else the tag (``0x7f``)."""
    return PACKET_NAMES.get(tag, f"0x{tag:02x}")


def unread_packets(tags, port: str = "PORT") -> str:
    """What to tell the user of a device sending packets that give no sample: their names,
    and the one command that sets it to 0x91."""
    names = ", ".join(f"{packet_name(t)} (tag 0x{t:02x})" for t in sorted(tags))
    return (f"the device sends {names} frames, which carry no sample this decoder reads: set it to 0x91 with "
            f"`neurit-ch110 configure --port {port} --packets 91` (AT+SETPTL=91)")


# HI83, the bitmap packet of HiPNUC's 2024 firmware (hipnuc_dec.c): tag, status u16, INS status
# u8, a u32 bitmap of the fields that follow, in bit order. The decoder reads none of it (the
# units of its IMU fields differ between HiPNUC's SDK versions: g and deg/s in one, SI in
# another), so a device sending it is told how to set 0x91; the emulator sends it, to show that.
TAG_HI83 = 0x83
HI83_IMU_BITMAP = 0b111111  # acc (g), gyro (deg/s), mag (uT), rpy (deg), quat (wxyz), system time (us, u64)
HI83_DTYPE = np.dtype(
    [
        ("tag", "u1"),
        ("status", "<u2"),
        ("ins_status", "u1"),
        ("bitmap", "<u4"),
        ("acc_g", "<f4", (3,)),
        ("gyro_dps", "<f4", (3,)),
        ("mag_uT", "<f4", (3,)),
        ("rpy_deg", "<f4", (3,)),
        ("quat_wxyz", "<f4", (4,)),
        ("system_time_us", "<u8"),
    ]
)
assert HI83_DTYPE.itemsize == 80
HI83_FRAME_LEN = HEADER_LEN + HI83_DTYPE.itemsize

# Legacy packets: tag -> (bytes after the tag, struct format, sample field, scale to SI).
# 0xD0 and 0xD9 carry pitch, roll, yaw; the schema stores roll, pitch, yaw.
_LEGACY_PACKETS: dict[int, tuple[int, str, str, tuple[float, ...]]] = {
    0x90: (1, "<B", "user_id", (1.0,)),
    0xA0: (6, "<3h", "acc_mps2", (0.001 * STANDARD_GRAVITY_MPS2,) * 3),
    0xA1: (6, "<3h", "acc_mps2", (0.001 * STANDARD_GRAVITY_MPS2,) * 3),
    0xA5: (6, "<3h", "lin_acc_mps2", (0.001 * STANDARD_GRAVITY_MPS2,) * 3),
    0xB0: (6, "<3h", "gyro_radps", (0.1 * _DEG,) * 3),
    0xB1: (6, "<3h", "gyro_radps", (0.1 * _DEG,) * 3),
    0xC0: (6, "<3h", "mag_uT", (0.1,) * 3),
    0xD0: (6, "<3h", "euler_rad", (0.01 * _DEG, 0.01 * _DEG, 0.1 * _DEG)),
    0xD9: (12, "<3f", "euler_rad", (_DEG,) * 3),
    0xD1: (16, "<4f", "quat_wxyz", (1.0,) * 4),
    0xF0: (4, "<f", "pressure_pa", (1.0,)),
}
_PITCH_ROLL_YAW_TAGS = (0xD0, 0xD9)


def _crc_tables() -> tuple[np.ndarray, np.ndarray]:
    table8 = np.zeros(256, dtype=np.uint16)
    for byte in range(256):
        crc = byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) if crc & 0x8000 else (crc << 1)
        table8[byte] = crc & 0xFFFF
    # Two bytes at a time: the 16-bit register is replaced wholesale, so the next value
    # depends only on (crc ^ word), word being the two bytes read big-endian.
    word = np.arange(65536, dtype=np.uint32)
    crc = table8[word >> 8].astype(np.uint32)
    crc = ((crc << 8) & 0xFFFF) ^ table8[(crc >> 8) ^ (word & 0xFF)]
    return table8, crc.astype(np.uint16)


CRC_TABLE8, CRC_TABLE16 = _crc_tables()
# The same two-byte step for words read little-endian (numpy's native view of the bytes),
# with the register kept byte-swapped: swapped_next = table[swapped ^ word_le].
_CRC_TABLE16_SWAPPED = CRC_TABLE16[np.arange(65536, dtype=np.uint16).byteswap()].byteswap()


def crc16(data: bytes) -> int:
    """CRC-16/XMODEM (poly 0x1021, init 0, no reflection, no final XOR)."""
    return binascii.crc_hqx(data, 0)


def crc16_words(words_le: np.ndarray, tail: np.ndarray | None = None, skip: int | None = None) -> np.ndarray:
    """CRC-16/XMODEM of rows given as (M, N) little-endian uint16 words, one column per
    row (so each step reads contiguous memory), plus an optional odd last byte per row;
    ``skip``: a word left out (a frame's own CRC, between its header and its payload)."""
    swapped = np.zeros(words_le.shape[1], dtype=np.uint16)
    step = np.empty_like(swapped)
    for k, word in enumerate(words_le):
        if k == skip:
            continue
        np.bitwise_xor(swapped, word, out=step)
        np.take(_CRC_TABLE16_SWAPPED, step, out=swapped)
    crc = swapped.byteswap()
    if tail is not None:
        crc = ((crc << 8) & 0xFFFF).astype(np.uint16) ^ CRC_TABLE8[(crc >> 8) ^ tail]
    return crc


def crc16_rows(data: np.ndarray) -> np.ndarray:
    """CRC-16/XMODEM of every row of a (N, M) uint8 array, vectorised across rows."""
    even = data.shape[1] - data.shape[1] % 2
    words = np.ascontiguousarray(data[:, :even]).view("<u2").T.copy()
    return crc16_words(words, data[:, -1] if data.shape[1] % 2 else None)


def frame_crc(header4: bytes, payload: bytes) -> int:
    return binascii.crc_hqx(payload, binascii.crc_hqx(header4, 0))


def encode_frame(payload: bytes) -> bytes:
    """Wrap a payload (one or more packets) into a frame."""
    if not 0 < len(payload) <= MAX_PAYLOAD_LEN:
        raise ValueError(f"payload length {len(payload)} outside 1..{MAX_PAYLOAD_LEN}")
    header4 = SYNC + struct.pack("<H", len(payload))
    return header4 + struct.pack("<H", frame_crc(header4, payload)) + payload


@dataclass
class PayloadCounts:
    """What the packet parser had to step over inside CRC-valid payloads: tags it does
    not know, packets cut short, and whole frames that gave no sample (``frames_rejected``:
    another HiPNUC packet such as 0x83 or 0x92, or no accelerometer and gyroscope), by the
    frame's first tag."""

    unknown_tags: int = 0
    truncated_packets: int = 0
    frames_rejected: int = 0
    rejected_tags: dict[int, int] = field(default_factory=dict)  # first tag of each rejected frame -> frames


def decode_payloads(payloads: list[bytes], counts: PayloadCounts) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Decode CRC-checked payloads into samples (``t_s`` left NaN).

    Returns the samples, per sample the 0x91 system time in ms (-1 where the frame carries
    none), and which payloads gave a sample: one opening with a tag this decoder does not
    know, or without both accelerometer and gyroscope, gives none. Payloads that are
    exactly one 0x91 packet take a vectorised path.
    """
    samples = empty_samples(len(payloads))
    time_ms = np.full(len(payloads), -1, dtype=np.int64)
    usable = np.ones(len(payloads), dtype=bool)
    imusol_only = np.fromiter(
        (len(p) == IMUSOL_DTYPE.itemsize and p[0] == TAG_IMUSOL for p in payloads),
        dtype=bool,
        count=len(payloads),
    )
    if imusol_only.all():  # the usual stream: plain slices rather than index arrays
        time_ms[:] = _fill_from_imusol(samples, slice(None), np.frombuffer(b"".join(payloads), dtype=IMUSOL_DTYPE))
        return samples, time_ms, usable
    idx = np.flatnonzero(imusol_only)
    if idx.size:
        packets = np.frombuffer(b"".join(payloads[i] for i in idx), dtype=IMUSOL_DTYPE)
        time_ms[idx] = _fill_from_imusol(samples, idx, packets)
    for i in np.flatnonzero(~imusol_only):
        time_ms[i] = _decode_mixed_payload(payloads[i], samples[i], counts)
        usable[i] = bool(np.isfinite(samples[i]["acc_mps2"]).all() and np.isfinite(samples[i]["gyro_radps"]).all())
        if not usable[i] and payloads[i]:
            counts.rejected_tags[payloads[i][0]] = counts.rejected_tags.get(payloads[i][0], 0) + 1
    counts.frames_rejected += int((~usable).sum())
    return samples, time_ms, usable


def is_plain_imusol(payload: bytes) -> bool:
    """A payload that is exactly one 0x91 packet: what the live stream's frames are."""
    return len(payload) == IMUSOL_DTYPE.itemsize and payload[0] == TAG_IMUSOL


_IMUSOL_TIME = struct.Struct("<8xI")
# From a 0x91 packet, what is converted: temperature (i1), time, acc and gyro, roll pitch yaw.
_IMUSOL_CONVERTED = struct.Struct("<3xb4xI6f12x3f")
_SAMPLE_HEAD = struct.Struct("<dd6f")  # t_s, host_t_s, acc, gyro
_IMUSOL_SCALES = (float(STANDARD_GRAVITY_MPS2_F32),) * 3 + (float(DEG_F32),) * 6  # acc; gyro, roll pitch yaw
_SAMPLE_EULER = struct.Struct("<3f")
_NINE_F32 = struct.Struct("<9f")
_SAMPLE_TEMPERATURE = struct.Struct("<f")
_ABSENT_BYTES = empty_samples(1).tobytes()
_ABSENT_LIN_ACC = _ABSENT_BYTES[SAMPLE_DTYPE.fields["lin_acc_mps2"][1]:SAMPLE_DTYPE.fields["pressure_pa"][1]]
_ABSENT_USER_ID = _ABSENT_BYTES[SAMPLE_DTYPE.fields["user_id"][1]:]
_PACKET = {name: slice(IMUSOL_DTYPE.fields[name][1], IMUSOL_DTYPE.fields[name][1] + IMUSOL_DTYPE.fields[name][0].itemsize)
           for name in ("status", "pressure_pa", "mag_uT", "quat_wxyz")}
assert [SAMPLE_DTYPE.fields[name][1] for name in ("acc_mps2", "mag_uT", "quat_wxyz", "euler_rad", "lin_acc_mps2", "pressure_pa",
                                                   "temperature_c", "status", "user_id")] == [16, 40, 52, 68, 80, 92, 96, 100, 102]


def imusol_times_ms(payloads: list[bytes]) -> list[int]:
    """The system times (ms) of plain 0x91 payloads (``is_plain_imusol``)."""
    return [_IMUSOL_TIME.unpack_from(p)[0] for p in payloads]


def imusol_samples(payloads: list[bytes], t_s: list[float], host_t_s: float) -> np.ndarray:
    """Plain 0x91 payloads as samples, as ``decode_payloads`` and the device clock give them,
    for the few frames a live batch holds: in Python, one numpy call for the batch (each of
    the vectorised path's dozen costs more than a frame here, several times more on a core
    that slept). The fields copied unconverted are copied as bytes; the scaled ones are
    multiplied exactly as float32 (a product of two float32 is exact in a double, and
    packing rounds it as float32 multiplication does)."""
    records = []
    for p, t in zip(payloads, t_s):
        temperature, _, *measured = _IMUSOL_CONVERTED.unpack_from(p)
        scaled = _scaled(measured)
        records += (_SAMPLE_HEAD.pack(t, host_t_s, *scaled[:6]), p[_PACKET["mag_uT"]], p[_PACKET["quat_wxyz"]],
                    _SAMPLE_EULER.pack(*scaled[6:]), _ABSENT_LIN_ACC, p[_PACKET["pressure_pa"]], _SAMPLE_TEMPERATURE.pack(temperature),
                    p[_PACKET["status"]], _ABSENT_USER_ID)
    return np.frombuffer(bytearray(b"".join(records)), dtype=SAMPLE_DTYPE)


def _scaled(measured: list[float]) -> list[float]:
    """A packet's g and degrees in SI (acc, gyro, roll pitch yaw), as float32 multiplication
    rounds them: infinite past float32's range, which packing refuses."""
    scaled = [v * scale for v, scale in zip(measured, _IMUSOL_SCALES)]
    try:
        _NINE_F32.pack(*scaled)
    except OverflowError:
        return [float(np.float32(v) * np.float32(scale)) for v, scale in zip(measured, _IMUSOL_SCALES)]
    return scaled


def decode_imusol_frames(frames: np.ndarray, samples: np.ndarray, where) -> np.ndarray:
    """Vectorised decode of (N, 82) uint8 rows that each hold one whole 0x91 frame into
    ``samples[where]``; returns the system times in ms."""
    packets = np.ascontiguousarray(frames).view(IMUSOL_FRAME_DTYPE).reshape(-1)
    return _fill_from_imusol(samples, where, packets)


_SCALED = (("acc_mps2", "acc_g", STANDARD_GRAVITY_MPS2_F32), ("gyro_radps", "gyro_dps", DEG_F32), ("euler_rad", "rpy_deg", DEG_F32))


def _fill_from_imusol(samples: np.ndarray, idx: np.ndarray, packets: np.ndarray) -> np.ndarray:
    for field, packet_field in (("status", "status"), ("temperature_c", "temperature_c"), ("pressure_pa", "pressure_pa"),
                                ("mag_uT", "mag_uT"), ("quat_wxyz", "quat_wxyz")):
        samples[field][idx] = packets[packet_field]
    for field, packet_field, scale in _SCALED:
        if isinstance(idx, slice):  # straight into the samples: no temporary of a million rows
            np.multiply(packets[packet_field], scale, out=samples[field][idx])
        else:
            samples[field][idx] = packets[packet_field] * scale
    return packets["time_ms"].astype(np.int64)


def _decode_mixed_payload(payload: bytes, sample: np.void, counts: PayloadCounts) -> int:
    """Walk the packets of one payload into ``sample``; returns the 0x91 time or -1.

    The walk stops at a tag it does not know: the bytes after it belong to a packet of
    unknown length, and reading them as tags would invent values (HI81's interior holds
    bytes that look like 0xA0 and 0xB0 packets)."""
    time_ms = -1
    pos = 0
    while pos < len(payload):
        tag = payload[pos]
        if tag == TAG_IMUSOL:
            if pos + IMUSOL_DTYPE.itemsize > len(payload):
                counts.truncated_packets += 1
                break
            packet = np.frombuffer(payload, IMUSOL_DTYPE, count=1, offset=pos)
            one = empty_samples(1)
            time_ms = int(_fill_from_imusol(one, np.arange(1), packet)[0])
            for name in SAMPLE_DTYPE.names:
                if name not in ("t_s", "host_t_s", "lin_acc_mps2", "user_id"):
                    sample[name] = one[0][name]
            pos += IMUSOL_DTYPE.itemsize
            continue
        if tag == TAG_HI81:
            if pos + HI81_DTYPE.itemsize > len(payload):
                counts.truncated_packets += 1
                break
            time_ms = _fill_from_hi81(np.frombuffer(payload, HI81_DTYPE, count=1, offset=pos)[0], sample)
            pos += HI81_DTYPE.itemsize
            continue
        spec = _LEGACY_PACKETS.get(tag)
        if spec is None:
            counts.unknown_tags += 1
            break
        size, fmt, field, scale = spec
        if pos + 1 + size > len(payload):
            counts.truncated_packets += 1
            break
        raw = struct.unpack_from(fmt, payload, pos + 1)
        values = [r * s for r, s in zip(raw, scale)]
        if tag in _PITCH_ROLL_YAW_TAGS:
            values = [values[1], values[0], values[2]]
        sample[field] = values[0] if len(values) == 1 else values
        pos += 1 + size
    return time_ms


def _fill_from_hi81(packet: np.void, sample: np.void) -> int:
    """An HI81 packet's IMU fields into ``sample`` (the Euler angles from its quaternion, as
    0x91's convention has them); returns its GPS time of week in ms, or -1 without a fix."""
    sample["status"] = packet["status"]
    sample["temperature_c"] = packet["temperature_c"]
    sample["pressure_pa"] = float(packet["pressure"]) + 100_000.0
    sample["gyro_radps"] = packet["gyro"] * _HI81_SCALE["gyro"]
    sample["acc_mps2"] = packet["acc"] * _HI81_SCALE["acc"]
    sample["mag_uT"] = packet["mag"] * _HI81_SCALE["mag"]
    quat = packet["quat"] * _HI81_SCALE["quat"]
    sample["quat_wxyz"] = quat
    sample["euler_rad"] = quat_to_euler(quat.astype(np.float64))
    tow = int(packet["gps_tow_ms"])
    return tow if tow else -1


def _euler_rad(samples: np.ndarray) -> np.ndarray:
    """Roll, pitch and yaw from ``euler_rad`` where finite, else from the quaternion (ZYX)."""
    return np.where(np.isfinite(samples["euler_rad"]), samples["euler_rad"], quat_to_euler(samples["quat_wxyz"]))


def encode_hi83_frames(samples: np.ndarray, time_ms: np.ndarray) -> bytes:
    """Samples as consecutive HI83 frames with the IMU fields (``HI83_IMU_BITMAP``), as a
    device set to AT+SETPTL=83 sends them."""
    n = len(samples)
    packets = np.zeros(n, dtype=HI83_DTYPE)
    packets["tag"] = TAG_HI83
    packets["status"] = samples["status"]
    packets["bitmap"] = HI83_IMU_BITMAP
    packets["acc_g"] = samples["acc_mps2"] / STANDARD_GRAVITY_MPS2
    packets["gyro_dps"] = samples["gyro_radps"] / _DEG
    packets["mag_uT"] = samples["mag_uT"]
    packets["rpy_deg"] = _euler_rad(samples) / _DEG
    packets["quat_wxyz"] = samples["quat_wxyz"]
    packets["system_time_us"] = np.asarray(time_ms, dtype=np.int64) * 1000
    return b"".join(encode_frame(packet.tobytes()) for packet in packets)


def encode_imusol_frames(
    samples: np.ndarray,
    time_ms: np.ndarray,
    temperature_c: float = 25.0,
) -> bytes:
    """Encode samples as consecutive 0x91 frames (82 bytes each), vectorised.

    ``time_ms`` is the device system time for each sample (wrapped to u32 here).
    Roll, pitch and yaw are taken from ``euler_rad`` where finite, else derived from the
    quaternion (aerospace ZYX convention).
    """
    n = len(samples)
    packets = np.zeros(n, dtype=IMUSOL_DTYPE)
    packets["tag"] = TAG_IMUSOL
    packets["status"] = samples["status"]
    packets["temperature_c"] = np.where(
        np.isfinite(samples["temperature_c"]), samples["temperature_c"], temperature_c
    ).astype(np.int8)
    packets["pressure_pa"] = np.nan_to_num(samples["pressure_pa"], nan=0.0)
    packets["time_ms"] = (np.asarray(time_ms, dtype=np.int64) % (1 << 32)).astype(np.uint32)
    packets["acc_g"] = samples["acc_mps2"] / STANDARD_GRAVITY_MPS2
    packets["gyro_dps"] = samples["gyro_radps"] / _DEG
    packets["mag_uT"] = samples["mag_uT"]
    packets["rpy_deg"] = _euler_rad(samples) / _DEG
    packets["quat_wxyz"] = samples["quat_wxyz"]

    frames = np.zeros((n, IMUSOL_FRAME_LEN), dtype=np.uint8)
    frames[:, 0:2] = np.frombuffer(SYNC, dtype=np.uint8)
    frames[:, 2:4] = np.frombuffer(struct.pack("<H", IMUSOL_DTYPE.itemsize), dtype=np.uint8)
    frames[:, HEADER_LEN:] = packets.view(np.uint8).reshape(n, IMUSOL_DTYPE.itemsize)
    crc = crc16_rows(np.concatenate([frames[:, 0:4], frames[:, HEADER_LEN:]], axis=1))
    frames[:, 4] = crc & 0xFF
    frames[:, 5] = crc >> 8
    return frames.tobytes()
