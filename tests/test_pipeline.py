"""The tracking pipeline's streaming behaviour: features, gaps, resets, stream checks, records, power."""
from __future__ import annotations

import stat
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest

from edge.inference.bundle import load_bundle
from edge.tracking.features import FeatureSpec, FeatureStream, raw_features, sample_features
from edge.tracking.pipeline import StreamMismatch, Tracker, TrackerFeed
from edge.service.power import Ina3221, Rapl, Unavailable, open_power, parse_tegrastats
from edge.inference.runtime import VelocityModel
from edge.tracking.trajectory import course_from_motion, integrate_velocity
from firmware_io.recording import list_sequences, read_recording, wire_samples


@pytest.fixture(scope="module")
def model(tiny_bundle):
    return VelocityModel(load_bundle(tiny_bundle))


@pytest.fixture(scope="module")
def samples(tiny_dataset):
    return wire_samples(read_recording(list_sequences(tiny_dataset, "test-seen")[0]))


def test_streamed_features_equal_the_whole_sequence_at_once(samples):
    spec = FeatureSpec(magnetometer=True)
    whole, _ = sample_features(samples, spec)
    stream = FeatureStream(spec)
    cuts = np.sort(np.random.default_rng(0).choice(len(samples), 40, replace=False))
    parts = [stream.push(block) for block in np.split(samples, cuts)]
    np.testing.assert_array_equal(np.concatenate(parts), whole)


def test_magnetometer_derivative_uses_the_real_timestamps():
    t = np.array([0.0, 0.005, 0.015, 0.020])
    mag = np.array([[0.0, 0, 0], [1.0, 0, 0], [3.0, 0, 0], [3.0, 0, 0]])
    quat = np.tile([1.0, 0, 0, 0], (4, 1))
    features, _ = raw_features(t, np.zeros((4, 3)), np.zeros((4, 3)), mag, quat, FeatureSpec(magnetometer=True))
    np.testing.assert_allclose(features[:, 6], [0.0, 200.0, 200.0, 0.0])


def test_feature_variants_name_their_channels_and_compute_them():
    t = np.array([0.0, 0.005])
    acc, gyro = np.array([[1.0, 0, 9.8], [1.0, 0, 9.8]]), np.array([[0.0, 0, 0.3], [0.0, 0, 0.3]])
    mag = np.array([[20.0, 0, -40], [22.0, 0, -40]])
    quat = np.tile([np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)], (2, 1))
    raw = FeatureSpec(magnetometer_input="raw")
    assert raw.channels[-3:] == ("mag_x_uT", "mag_y_uT", "mag_z_uT")
    np.testing.assert_allclose(raw_features(t, acc, gyro, mag, quat, raw)[0][:, 6:], mag)  # body frame, not rotated
    sensor = FeatureSpec(frame="sensor", magnetometer=True)
    assert sensor.num_channels == 13 and sensor.channels[-4:] == ("quat_w", "quat_x", "quat_y", "quat_z")
    np.testing.assert_allclose(raw_features(t, acc, gyro, mag, quat, sensor)[0], np.hstack([acc, gyro, mag, quat]))
    assert FeatureSpec.from_dict(sensor.to_dict()) == sensor
    # A runtime that computed the derivative would not accept a raw-field bundle: the channels differ.
    with pytest.raises(ValueError, match="channels"):
        FeatureSpec.from_dict(raw.to_dict() | {"magnetometer_input": "derivative"})
    with pytest.raises(ValueError, match="frame 'body'"):
        FeatureSpec(frame="body")


def test_features_rotate_into_the_navigation_frame():
    yaw = np.pi / 2
    quat = np.array([[np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)]])
    features, _ = raw_features(np.array([0.0]), np.array([[1.0, 0, 9.8]]), np.array([[0.0, 0, 0.3]]), np.zeros((1, 3)), quat, FeatureSpec(magnetometer=False))
    np.testing.assert_allclose(features[0], [0, 1, 9.8, 0, 0, 0.3], atol=1e-12)


def run(model, blocks):
    model.reset()
    tracker = Tracker(model)
    results = []
    for block in blocks:
        results += tracker.push(block)
    return tracker, results


def test_a_short_gap_is_filled_and_flagged(model, samples):
    gap = np.concatenate([samples[:1000], samples[1004:3000]])  # 4 samples (20 ms) missing
    tracker, results = run(model, [gap])
    assert tracker.stats.gaps_filled == 1 and tracker.stats.samples_filled == 4
    assert tracker.stats.state_resets == 0
    assert [r.flags for r in results if r.flags] == [("gap_filled",)]
    assert len(results) == 3000 // 200  # the filled samples complete the windows as if nothing was lost


def test_a_long_gap_resets_the_state_and_is_flagged(model, samples):
    clean_tracker, clean = run(model, [samples[:4000]])
    gapped = np.concatenate([samples[:1100], samples[1500:4000]])  # 2 s gap
    tracker, results = run(model, [gapped[:1000], gapped[1000:]])
    assert tracker.stats.state_resets == 1 and tracker.stats.partial_dropped == 100
    flagged = [r for r in results if "state_reset" in r.flags]
    assert len(flagged) == 1
    # after the reset the stream is tracked as a fresh start from sample 1500
    model.reset()
    fresh = Tracker(model).push(samples[1500:4000])
    np.testing.assert_allclose(flagged[0].vel_mps, fresh[0].vel_mps, atol=1e-6)
    # and before it, exactly as without the gap
    np.testing.assert_array_equal(results[0].vel_mps, clean[0].vel_mps)


def test_time_going_backwards_resets_and_duplicates_are_dropped(model, samples):
    block = np.concatenate([samples[:600], samples[599:601], samples[100:900]])
    tracker, _ = run(model, [block])
    assert tracker.stats.duplicates_dropped == 1
    assert tracker.stats.resets_by_reason == {"time went backwards": 1}


def test_the_stream_is_checked_against_the_bundle(model, samples):
    slow = samples[::2]  # 100 Hz
    with pytest.raises(StreamMismatch, match="100 Hz but the bundle expects 200 Hz"):
        run(model, [slow[:300]])
    six_axis = samples[:300].copy()
    six_axis["mag_uT"] = np.nan
    with pytest.raises(StreamMismatch, match="magnetometer"):
        run(model, [six_axis])


def test_the_tracker_says_how_many_samples_the_next_window_waits_for(model, samples):
    tracker = Tracker(model)
    assert tracker.samples_to_window() == 100  # the stream check comes first
    tracker.push(samples[:100])
    assert tracker.samples_to_window() == 200 - 100
    results = tracker.push(samples[100:350])
    assert len(results) == 1 and tracker.samples_to_window() == 200 - 150
    # Pushing in batches gives the windows that pushing sample by sample gives.
    model.reset()  # the model holds the recurrent state; each tracker starts it afresh
    a = Tracker(model).push(samples[:1000])
    model.reset()
    single = Tracker(model)
    b = [r for i in range(1000) for r in single.push(samples[i : i + 1])]
    assert [r.seq for r in a] == [r.seq for r in b]
    np.testing.assert_allclose(np.concatenate([r.pos_m for r in a]), np.concatenate([r.pos_m for r in b]), atol=1e-6)


def test_integration_and_heading():
    t = np.array([0.0, 0.5, 1.0, 1.5])
    vel = np.array([[1.0, 0.0], [1.0, 0.0], [0.0, 0.0], [0.0, 2.0]])
    pos = integrate_velocity(t, vel, np.array([10.0, 0.0]), t_prev_s=-0.5)
    np.testing.assert_allclose(pos, [[10.5, 0], [11.0, 0], [11.0, 0], [11.0, 1.0]])
    np.testing.assert_allclose(course_from_motion(vel, previous_rad=3.0), [0, 0, 0, np.pi / 2])
    np.testing.assert_allclose(course_from_motion(np.zeros((2, 2)), previous_rad=3.0), [3.0, 3.0])


def fake_hwmon(root, rails):
    device = root / "bus/i2c/devices/1-0040"
    hwmon = device / "hwmon/hwmon3"
    hwmon.mkdir(parents=True)
    (device / "name").write_text("ina3221\n")
    for n, (label, mv, ma) in enumerate(rails, start=1):
        (hwmon / f"in{n}_label").write_text(label + "\n")
        (hwmon / f"in{n}_input").write_text(f"{mv}\n")
        (hwmon / f"curr{n}_input").write_text(f"{ma}\n")


def test_ina3221_from_a_fake_sysfs(tmp_path):
    fake_hwmon(tmp_path, [("VDD_IN", 5000, 1400), ("VDD_CPU_GPU_CV", 5000, 300), ("VDD_SOC", 5000, 200)])
    reading = Ina3221(str(tmp_path)).read()
    assert reading["total_mw"] == pytest.approx(7000.0)
    assert reading["rails_mw"]["VDD_SOC"] == pytest.approx(1000.0)
    assert open_power("auto", str(tmp_path)).read()["source"] == "ina3221"


def test_ina3221_jetpack4_iio_layout(tmp_path):
    device = tmp_path / "bus/i2c/devices/7-0040"
    iio = device / "iio:device0"
    iio.mkdir(parents=True)
    (device / "name").write_text("ina3221")
    (iio / "rail_name_0").write_text("POM_5V_IN")
    (iio / "in_power0_input").write_text("4200")
    assert Ina3221(str(tmp_path)).read()["total_mw"] == pytest.approx(4200.0)


def test_tegrastats_lines():
    jp5 = "RAM 2431/7620MB (lfb 1x4MB) CPU [12%@1510,5%@1510] GR3D_FREQ 34% VDD_IN 5021mW/4980mW VDD_CPU_GPU_CV 812mW/790mW VDD_SOC 1400mW/1380mW"
    reading = parse_tegrastats(jp5)
    assert reading["total_mw"] == 5021 and reading["rails_mw"]["VDD_SOC"] == 1400
    assert reading["ram_used_mb"] == 2431 and reading["gpu_percent"] == 34
    jp7 = "RAM 3000/7620MB CPU [1%@729] VDD_IN 4500mW/4400mW/5000mW VDD_SOC 1000mW/990mW/1100mW"
    assert parse_tegrastats(jp7)["total_mw"] == 4500
    assert parse_tegrastats("RAM 1/2MB CPU [1%@1]") is None


def test_tegrastats_process(tmp_path):
    script = tmp_path / "tegrastats"
    script.write_text("#!/bin/sh\nwhile true; do echo 'RAM 1/2MB VDD_IN 3000mW/3000mW VDD_SOC 900mW/900mW'; sleep 0.05; done\n")
    script.chmod(script.stat().st_mode | stat.S_IEXEC)
    reader = open_power("tegrastats", str(tmp_path / "nosys"), str(script))
    try:
        deadline = time.monotonic() + 5
        while reader.read() is None and time.monotonic() < deadline:
            time.sleep(0.05)
        assert reader.read()["total_mw"] == 3000
    finally:
        reader.close()


def test_rapl_wraps(tmp_path):
    rapl = tmp_path / "class/powercap/intel-rapl:0"
    rapl.mkdir(parents=True)
    (rapl / "max_energy_range_uj").write_text("1000000\n")
    (rapl / "energy_uj").write_text("999000\n")
    reader = Rapl(str(tmp_path))
    time.sleep(0.1)
    (rapl / "energy_uj").write_text("1000\n")  # wrapped: 2000 uJ used
    reading = reader.read()
    assert reading["source"] == "rapl" and 0 < reading["total_mw"] < 2000 / 0.1 / 1000 * 1.01


def test_power_is_unavailable_here(tmp_path):
    reader = open_power("auto", str(tmp_path), "no-such-tegrastats")
    assert isinstance(reader, Unavailable) and reader.read() == {"source": "unavailable"}


class ScriptedModel:
    """Velocities the test chooses, window by window."""

    def __init__(self, spec: FeatureSpec, velocities: list[np.ndarray]) -> None:
        self.features = spec
        self._velocities = iter(velocities)

    def step(self, window: np.ndarray) -> np.ndarray:
        return next(self._velocities)

    def reset(self) -> None:
        pass


def test_heading_is_the_bodys_yaw_while_turning_in_place_and_backing_up():
    from edge.service.config import ImuMountConfig
    from firmware_io.rotations import quat_about_z
    from firmware_io.schema import empty_samples

    spec = FeatureSpec(magnetometer=False)
    n = 4 * spec.window
    samples = empty_samples(n)
    samples["t_s"] = np.arange(n) / spec.rate_hz
    samples["acc_mps2"], samples["gyro_radps"] = [0.0, 0.0, 9.8], [0.0, 0.0, 0.5]
    wrap = (0.3 + 0.5 * samples["t_s"] + np.pi) % (2 * np.pi) - np.pi  # turning at 0.5 rad/s
    samples["quat_wxyz"] = quat_about_z(wrap)
    forward = np.tile([[0.5, 0.0]], (spec.window, 1)).astype(np.float32)
    still = np.zeros((spec.window, 2), dtype=np.float32)
    # forwards along x, then turning in place, then backing up along x
    scripted = ScriptedModel(spec, [forward, still, still, -forward])
    windows = Tracker(scripted).push(samples)
    assert len(windows) == 4
    np.testing.assert_allclose(np.concatenate([w.heading_rad for w in windows]), wrap, atol=1e-5)
    # the course holds through the turn and flips when backing up; the heading does neither
    np.testing.assert_allclose(windows[1].course_rad, 0.0)
    np.testing.assert_allclose(np.abs(windows[3].course_rad), np.pi, rtol=1e-6)
    np.testing.assert_allclose(windows[0].gyro_body_radps[:, 2], 0.5, rtol=1e-6)

    # an IMU mounted turned by 90 deg about z: the body points 90 deg less than the sensor
    mounted = Tracker(ScriptedModel(spec, [forward] * 4), mount_quat_bs=ImuMountConfig(yaw_deg=90.0).quat_bs).push(samples)
    np.testing.assert_allclose(np.concatenate([w.heading_rad for w in mounted]),
                               (wrap - np.pi / 2 + np.pi) % (2 * np.pi) - np.pi, atol=1e-5)
    np.testing.assert_allclose(mounted[0].gyro_body_radps[:, 2], 0.5, rtol=1e-6)


def test_stepping_in_the_background_gives_the_same_windows_in_order(model, samples):
    gappy = np.concatenate([samples[:1500], samples[1700:4000]])  # a 1 s gap resets the state midway
    model.reset()
    expected = Tracker(model).push(gappy)
    model.reset()
    worker = ThreadPoolExecutor(1)
    background = Tracker(model, worker=worker)
    got = []
    for start in range(0, len(gappy), 37):
        got += background.push(gappy[start : start + 37])
        got += background.poll()
    got += background.close()
    worker.shutdown()
    assert [w.seq for w in got] == [w.seq for w in expected] and any("state_reset" in w.flags for w in got)
    for a, b in zip(got, expected):
        assert a.flags == b.flags
        np.testing.assert_allclose(a.pos_m, b.pos_m, atol=1e-6)


def test_a_feed_pushes_once_its_samples_can_complete_a_window(model, samples):
    """The daemon hands the Tracker what it decodes through a feed: four samples at a time in,
    one push per window out, the same windows, and counters made current on demand."""
    gapped = np.concatenate([samples[:1000], samples[1004:3000]])  # a short gap, filled
    model.reset()
    expected = Tracker(model).push(gapped)
    model.reset()
    tracker = Tracker(model)
    pushes = []
    push = tracker.push
    tracker.push = lambda block: pushes.append(len(block)) or push(block)
    feed = TrackerFeed(tracker)
    got = []
    for start in range(0, 1012, 4):
        got += feed.add(gapped[start : start + 4])
    assert len(pushes) <= 1012 // 200 + 1  # not one per block of four
    assert tracker.stats.gaps_filled == 0 and feed.samples_to_window() < tracker.samples_to_window()
    got += feed.push_held()  # what a status does before it reads the counters
    assert tracker.stats.gaps_filled == 1 and feed.samples_to_window() == tracker.samples_to_window()
    for start in range(1012, len(gapped), 4):
        got += feed.add(gapped[start : start + 4])
    got += feed.push_held()
    assert [w.seq for w in got] == [w.seq for w in expected]
    for a, b in zip(got, expected):
        assert a.flags == b.flags
        np.testing.assert_allclose(a.pos_m, b.pos_m, atol=1e-6)



def test_direction_heading_keeps_the_models_speed_along_the_bodys_heading():
    """``pipeline.direction = "heading"``: a velocity 35 deg off the heading goes out along
    the heading at the same speed, one against it backwards; "model" leaves it as it is."""
    from firmware_io.rotations import quat_about_z
    from firmware_io.schema import empty_samples

    spec = FeatureSpec(magnetometer=False)
    n = 2 * spec.window
    samples = empty_samples(n)
    samples["t_s"] = np.arange(n) / spec.rate_hz
    samples["acc_mps2"], samples["gyro_radps"] = [0.0, 0.0, 9.8], [0.0, 0.0, 0.0]
    samples["quat_wxyz"] = quat_about_z(np.full(n, 0.4))  # heading 0.4 rad
    off = 0.4 + np.radians(35.0)
    ahead = np.tile([[np.cos(off), np.sin(off)]], (spec.window, 1)).astype(np.float32)
    scripted = [ahead, -2.0 * ahead]
    with pytest.raises(ValueError, match="direction 'course'"):
        Tracker(ScriptedModel(spec, scripted), direction="course")
    plain = Tracker(ScriptedModel(spec, scripted)).push(samples)
    np.testing.assert_allclose(plain[0].vel_mps, ahead)
    held = Tracker(ScriptedModel(spec, scripted), direction="heading").push(samples)
    heading = np.array([np.cos(0.4), np.sin(0.4)])
    np.testing.assert_allclose(held[0].vel_mps, np.tile(heading, (spec.window, 1)), atol=1e-6)
    np.testing.assert_allclose(held[1].vel_mps, np.tile(-2.0 * heading, (spec.window, 1)), atol=1e-6)
    np.testing.assert_allclose(held[1].pos_m[-1], -heading, atol=0.01)  # 1 m forwards, then 2 m back, along the heading


def test_the_direction_is_a_config_key_with_its_choices(tmp_path):
    from edge.service.config import ConfigError, load_config

    (tmp_path / "edge.toml").write_text('[pipeline]\ndirection = "heading"\n')
    assert load_config(tmp_path / "edge.toml").pipeline.direction == "heading"
    (tmp_path / "edge.toml").write_text('[pipeline]\ndirection = "fused"\n')
    assert load_config(tmp_path / "edge.toml").pipeline.direction == "fused"
    (tmp_path / "edge.toml").write_text('[pipeline]\ndirection = "course"\n')
    with pytest.raises(ConfigError, match="pipeline.direction must be one of model, heading, fused"):
        load_config(tmp_path / "edge.toml")


@pytest.mark.parametrize("magnetometer", [True, False])
def test_valid_samples_checks_each_field_it_needs(magnetometer):
    from edge.tracking.pipeline import valid_samples
    from firmware_io.schema import empty_samples

    rng = np.random.default_rng(8)
    samples = empty_samples(400)
    for name in ("acc_mps2", "gyro_radps", "mag_uT", "quat_wxyz", "euler_rad", "lin_acc_mps2"):
        samples[name] = rng.normal(size=samples[name].shape)
    samples["t_s"] = np.arange(400) / 200.0
    broken = {}
    for k, name in enumerate(("t_s", "acc_mps2", "gyro_radps", "mag_uT", "quat_wxyz", "euler_rad", "pressure_pa")):
        rows = np.arange(k, 400, 7)  # each field broken in its own rows, one value of it
        if samples[name].ndim > 1:
            samples[name][rows, rows % samples[name].shape[1]] = [np.nan, np.inf, -np.inf][k % 3]
        else:
            samples[name][rows] = np.nan
        broken[name] = rows
    needed = ["t_s", "acc_mps2", "gyro_radps", "quat_wxyz"] + (["mag_uT"] if magnetometer else [])
    expected = np.ones(400, dtype=bool)
    for name in needed:
        expected[broken[name]] = False
    np.testing.assert_array_equal(valid_samples(samples, magnetometer), expected)
    np.testing.assert_array_equal(valid_samples(samples[1::3], magnetometer), expected[1::3])  # a strided view too
