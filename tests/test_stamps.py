"""Wall-clock stamps of device-timed samples that arrive in batches."""
from __future__ import annotations

import numpy as np

from edge.transport.stamps import SampleStamps


def test_batched_samples_get_distinct_stamps_from_the_least_delayed_arrival():
    rng = np.random.default_rng(0)
    stamps = SampleStamps(window_s=10.0)
    device_t = np.arange(2000) * 0.005  # 200 Hz device clock
    true_host = 500.0 + device_t  # the host clock: the device started 500 s after the host's monotonic zero
    out = []
    for start in range(0, 2000, 8):  # reads of 8 frames, each delivered 1-20 ms after its last sample
        batch = slice(start, start + 8)
        arrival = np.full(8, true_host[batch][-1] + rng.uniform(0.001, 0.02))
        stamps.observe(device_t[batch], arrival)
        out.append(stamps.stamp_ns(device_t[batch]))
    stamped = np.concatenate(out)
    assert np.all(np.diff(stamped) > 0)  # distinct, in order, though eight share an arrival time
    late = (stamped[1000:] - stamps.wall_minus_monotonic_ns) * 1e-9  # back on the host's monotonic clock
    assert np.all(np.abs(late - true_host[1000:]) < 0.003)  # within the least delay seen, not the mean


def test_a_device_restart_restarts_the_estimate():
    stamps = SampleStamps()
    stamps.observe(np.array([100.0, 100.005]), np.array([600.01, 600.01]))
    before = stamps.offset_ns
    stamps.observe(np.array([0.0, 0.005]), np.array([601.01, 601.01]))  # the device clock restarted at 0
    assert abs(stamps.offset_ns - before) > 99e9
    assert abs((stamps.stamp_ns(0.005) - stamps.wall_minus_monotonic_ns) * 1e-9 - 601.0) < 0.02
