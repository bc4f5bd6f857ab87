"""The pre-built CDR layouts write exactly what rosbags' serialiser writes for the same message."""
from __future__ import annotations

import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from edge.tracking.highrate import OdometryState
from edge.tracking.uncertainty import CovarianceModel
from edge.transport.cdr_layout import CdrLayout, LayoutError
from edge.transport.ros2 import (IMU, ODOMETRY, TF_MESSAGE, ImuEncoder, PoseEncoder, imu_message, odometry_message, serialize,
                                 tf_message)
from firmware_io.schema import SAMPLE_DTYPE

COVARIANCE = CovarianceModel(1e-4, 2e-3, 3e-4, 4e-5, 5e-5, 6e-6, 7e-4, 0.011, 0.022, 0.0033)
# no subnormals: an onnxruntime session earlier in the process may have set flush-to-zero
finite = st.floats(-1e4, 1e4, allow_subnormal=False)
stamps = st.integers(0, (2**31 - 1) * 10**9 + 999_999_999)  # CDR's Time: int32 seconds
frames = st.text(st.characters(min_codepoint=0x21, max_codepoint=0x7E), min_size=1, max_size=13)


@settings(max_examples=300, deadline=None)
@given(x=finite, y=finite, yaw=st.floats(-10, 10, allow_subnormal=False), forward=finite, lateral=finite, gyro=st.tuples(finite, finite, finite),
       extent=st.tuples(*(st.floats(0, top, allow_subnormal=False) for top in (1e5, 1e5, 1e3))), stamp=stamps, odom=frames, base=frames)
def test_odometry_and_tf_match_the_serialiser(x, y, yaw, forward, lateral, gyro, extent, stamp, odom, base):
    # frame names of every length: the numbers after them move with the string's padding
    state = OdometryState(x, y, yaw, (forward, lateral), gyro, extent)
    encoder = PoseEncoder(odom, base, COVARIANCE)
    assert encoder.odometry(state, stamp) == serialize(odometry_message(state, stamp, odom, base, COVARIANCE), ODOMETRY)
    assert encoder.tf(state, stamp) == serialize(tf_message(state, stamp, odom, base), TF_MESSAGE)


@pytest.mark.parametrize("magnetometer", [True, False])
def test_imu_batches_match_the_serialiser_with_and_without_orientation(magnetometer):
    rng = np.random.default_rng(3)
    samples = np.zeros(64, dtype=SAMPLE_DTYPE)
    samples["quat_wxyz"] = rng.normal(size=(64, 4))
    samples["gyro_radps"] = rng.normal(size=(64, 3))
    samples["acc_mps2"] = rng.normal(scale=9.8, size=(64, 3))
    samples["quat_wxyz"][::5] = np.nan  # a stream without orientation
    samples["quat_wxyz"][3, 2] = np.inf
    stamps_ns = rng.integers(0, 2**31 * 10**9, size=64)
    encoded = ImuEncoder("imu_link", magnetometer, 100.0).encode(samples, stamps_ns)
    expected = [serialize(imu_message(s, int(t), "imu_link", magnetometer, 100.0), IMU) for s, t in zip(samples, stamps_ns)]
    assert encoded == expected
    assert encoded[0] != expected[1]


def test_a_number_may_sit_at_several_offsets():
    layout = CdrLayout(lambda a, b: struct.pack("<4xdId", a, b, a), "dI")
    assert layout.pack((2.5, 7)) == struct.pack("<4xdId", 2.5, 7, 2.5)


def test_a_layout_that_depends_on_the_values_is_refused():
    calls = []

    def shifting(a: float) -> bytes:  # the second build puts the number elsewhere
        calls.append(a)
        return bytes(len(calls) % 2) + struct.pack("<d", a)

    with pytest.raises(LayoutError, match="moved"):
        CdrLayout(shifting, "d")
    with pytest.raises(LayoutError, match="not in the message"):
        CdrLayout(lambda a, b: struct.pack("<d", a), "dd")
    with pytest.raises(LayoutError, match="kinds"):
        CdrLayout(lambda a: b"", "q")
