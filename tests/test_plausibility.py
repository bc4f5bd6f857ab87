"""Every plausibility check fires on a crafted file, names the column, yields to --allow, and
stays quiet on good data."""
import subprocess
import sys

import numpy as np
import pytest

from sim.generate import SequenceSpec, robot_constants, simulate
from dataset_import.importers import import_recording
from dataset_import.plausibility import ImplausibleData, rotation_consistency


@pytest.fixture(scope="module")
def simulated():
    return simulate(SequenceSpec("B", 60.0, 11), robot_constants(0))


def write_imu(src, t_s, gyro, acc, time_column="t_s", gyro_unit="radps", acc_unit="mps2"):
    src.mkdir(parents=True, exist_ok=True)
    names = [time_column] + [f"gyro_{a}_{gyro_unit}" for a in "xyz"] + [f"acc_{a}_{acc_unit}" for a in "xyz"]
    np.savetxt(src / "imu.csv", np.column_stack([t_s, gyro, acc]), delimiter=",", header=",".join(names), comments="", fmt="%.10g")
    return src


def test_good_data_imports_quietly(tmp_path, simulated):
    src = write_imu(tmp_path / "good", simulated.t_s, simulated.gyro_radps, simulated.acc_mps2)
    assert len(import_recording("generic", src, source_rate_hz=200.0)) > 0
    correlation, _ = rotation_consistency(simulated.t_s, simulated.gyro_radps, simulated.acc_mps2)
    assert correlation > 0.15


def test_deg_per_s_under_a_radps_column_is_refused_and_the_flag_overrides(tmp_path, simulated):
    src = write_imu(tmp_path / "dps", simulated.t_s, np.rad2deg(simulated.gyro_radps), simulated.acc_mps2)
    with pytest.raises(ImplausibleData, match=r"imu.csv: gyro_x_radps: .*deg/s \(gyro_x_dps\)\?.*--allow gyro-units"):
        import_recording("generic", src)
    # the user says the values are right: the other checks still run and pass
    assert len(import_recording("generic", src, allow={"gyro-units"})) > 0


def test_rad_per_s_under_a_dps_column_is_refused(tmp_path, simulated):
    src = write_imu(tmp_path / "radps", simulated.t_s, simulated.gyro_radps, simulated.acc_mps2, gyro_unit="dps")
    with pytest.raises(ImplausibleData, match=r"gyro_x_dps: the fastest rate .* are these rad/s"):
        import_recording("generic", src)


def test_g_under_an_mps2_column_is_refused_with_the_hint(tmp_path, simulated):
    src = write_imu(tmp_path / "g", simulated.t_s, simulated.gyro_radps, simulated.acc_mps2 / 9.80665)
    with pytest.raises(ImplausibleData, match=r"acc_x_mps2: .*median magnitude is 1.* acc_x_g"):
        import_recording("generic", src)


def test_a_mirrored_axis_is_refused(tmp_path, simulated):
    mirror = np.array([1.0, -1.0, 1.0])
    src = write_imu(tmp_path / "left", simulated.t_s, simulated.gyro_radps * mirror, simulated.acc_mps2 * mirror)
    with pytest.raises(ImplausibleData, match=r"left-handed frame.*--allow handedness"):
        import_recording("generic", src)


def test_a_time_column_in_the_wrong_unit_or_rate_is_refused(tmp_path, simulated):
    src = write_imu(tmp_path / "ms", simulated.t_s * 1000, simulated.gyro_radps, simulated.acc_mps2)
    with pytest.raises(ImplausibleData, match=r"t_s: samples 5 s apart .*t_ms"):
        import_recording("generic", src)
    good = write_imu(tmp_path / "rate", simulated.t_s, simulated.gyro_radps, simulated.acc_mps2)
    with pytest.raises(ImplausibleData, match=r"gives 200 Hz, the declared source rate is 100 Hz"):
        import_recording("generic", good, source_rate_hz=100.0)


@pytest.mark.e2e
def test_the_cli_names_the_check_and_exits_2(tmp_path, simulated):
    src = write_imu(tmp_path / "dps", simulated.t_s, np.rad2deg(simulated.gyro_radps), simulated.acc_mps2)
    cmd = [sys.executable, "-m", "dataset_import.importers", "--format", "generic", str(src), "--out", str(tmp_path / "out")]
    refused = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert refused.returncode == 2 and "--allow gyro-units" in refused.stderr and not (tmp_path / "out").exists()
    allowed = subprocess.run(cmd + ["--allow", "gyro-units"], capture_output=True, text=True, timeout=120)
    assert allowed.returncode == 0, allowed.stderr


def test_a_course_that_swings_about_the_heading_passes_when_its_mirror_fits_far_worse():
    """A slithering car's course swings about its heading (MoRPINet j: 20 deg left, 47 for the
    mirror image); a frame read as its mirror, or off the IMU's clock, fits neither way well."""
    from dataset_import.plausibility import check_heading_residual

    deg = np.deg2rad
    check_heading_residual(deg(12.0), "ned")
    check_heading_residual(deg(22.0), "ned", mirrored_residual_rad=deg(47.0))
    with pytest.raises(ImplausibleData, match="course does not follow"):
        check_heading_residual(deg(22.0), "ned", mirrored_residual_rad=deg(30.0))  # the mirror fits nearly as well
    with pytest.raises(ImplausibleData, match="course does not follow"):
        check_heading_residual(deg(45.0), "ned", mirrored_residual_rad=deg(120.0))  # too far either way
    with pytest.raises(ImplausibleData, match="course does not follow"):
        check_heading_residual(deg(22.0), "ned")  # no mirror fit to compare with
