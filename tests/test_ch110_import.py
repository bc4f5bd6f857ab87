"""A CH110 user's own recordings become datasets: a raw capture from the emulator, and the
CSV that neurit-ch110 decodes from it, import to the samples the device sent."""
import os
import subprocess
import sys

import numpy as np
import pytest

from conftest import record_from_emulator
from firmware_io.recording import write_recording
from sim.generate import SequenceSpec, robot_constants, simulate
from dataset_import.importers import ImportFormatError, import_recording


def ch110(*args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "firmware_io.cli", *args], capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def captured(tmp_path_factory):
    """A simulated run streamed by the emulator on a pseudo-terminal and recorded from it,
    with its ground truth as a TUM file."""
    root = tmp_path_factory.mktemp("ch110")
    recording = simulate(SequenceSpec("B", 20.0, 5), robot_constants(0))
    sequence = write_recording(root / "seq", recording)
    capture = root / "capture.bin"
    record_from_emulator(sequence, root / "ch110", capture, 4.0, "--max-speed", stop_emulator=False)
    gt = recording.groundtruth
    tum = root / "groundtruth.tum"
    np.savetxt(tum, np.column_stack([gt.t_s, gt.pos_m, gt.quat_wxyz[:, 1:], gt.quat_wxyz[:, :1]]), fmt="%.9f")
    return recording, capture, tum, root


@pytest.mark.e2e
def test_a_capture_imports_to_the_samples_the_device_sent(captured):
    recording, capture, tum, _ = captured
    out = import_recording("ch110", capture, groundtruth=tum)
    assert len(out) == len(recording) and out.info["orientation"] == "recorded"
    # the device clock survives, to the millisecond the 0x91 frame carries
    np.testing.assert_allclose(out.t_s, recording.t_s, atol=1e-6)
    for name in ("gyro_radps", "acc_mps2", "mag_uT", "quat_wxyz"):
        np.testing.assert_allclose(getattr(out, name), getattr(recording, name), atol=1e-5, err_msg=name)
    # the heading alignment turns the ground truth by the start's body-to-sensor yaw, millidegrees here
    np.testing.assert_allclose(out.groundtruth.pos_m, recording.groundtruth.pos_m - recording.groundtruth.pos_m[0], atol=5e-3)
    assert out.info["groundtruth_heading"]["method"] == "orientation"


@pytest.mark.e2e
def test_its_decoded_csv_imports_to_the_same_recording(captured):
    _, capture, tum, root = captured
    decoded = ch110("decode", str(capture), "--format", "csv")
    assert decoded.returncode == 0, decoded.stderr
    table = root / "decoded.csv"
    table.write_text(decoded.stdout)
    from_capture = import_recording("ch110", capture, groundtruth=tum)
    from_table = import_recording("generic", table, groundtruth=tum)
    for name in ("t_s", "gyro_radps", "acc_mps2", "mag_uT", "quat_wxyz"):
        np.testing.assert_allclose(getattr(from_table, name), getattr(from_capture, name), atol=1e-6, err_msg=name)
    np.testing.assert_allclose(from_table.groundtruth.pos_m, from_capture.groundtruth.pos_m, atol=1e-9)


def test_a_file_that_is_no_capture_is_refused(tmp_path):
    junk = tmp_path / "junk.bin"
    junk.write_bytes(os.urandom(4096))
    with pytest.raises(ImportFormatError, match="not a CH110 capture"):
        import_recording("ch110", junk)


@pytest.mark.e2e
def test_ground_truth_on_another_clock_is_aligned_to_within_a_sample(captured):
    recording, capture, tum, root = captured
    gt = recording.groundtruth
    late = root / "late.tum"  # a reference system whose clock reads 3.2 s behind the device's
    np.savetxt(late, np.column_stack([gt.t_s - 3.2, gt.pos_m, gt.quat_wxyz[:, 1:], gt.quat_wxyz[:, :1]]), fmt="%.9f")
    out = import_recording("ch110", capture, groundtruth=late)
    clock = out.info["groundtruth_clock"]
    assert clock["applied_s"] == pytest.approx(3.2, abs=1 / 200) and clock["correlation"] > 0.9
    on_time = import_recording("ch110", capture, groundtruth=tum)
    assert on_time.info["groundtruth_clock"]["applied_s"] == 0.0
    # a sample of clock error at the robot's speed is millimetres (and may crop the last sample)
    n = min(len(out), len(on_time))
    assert n >= len(on_time) - 1
    np.testing.assert_allclose(out.groundtruth.pos_m[:n], on_time.groundtruth.pos_m[:n], atol=0.01)
    given = import_recording("ch110", capture, groundtruth=late, gt_clock_offset_s=3.2)
    assert given.info["groundtruth_clock"] == {"method": "given", "offset_s": 3.2, "applied_s": 3.2}
