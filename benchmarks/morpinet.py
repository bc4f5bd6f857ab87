"""MoRPINet (github.com/ansfl/MoRPINet) as the real-data benchmarks read it: where its files
are, which runs calibrate a unit, and how its trajectories and units split.

An RC car carrying five consumer 6-axis IMUs with RTK ground truth. Units 1-4 are used;
unit 5 is held out for an independent check (``dataset_import.importers`` refuses it). The short runs
b-g belong to no split: each unit's vertical gyro bias is calibrated on them, as a robot
builder would calibrate an IMU on a short drive with a reference before the real runs.
"""
from __future__ import annotations

import argparse
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from dataset_import.groundtruth import to_enu, vertical_gyro_bias
from dataset_import.importers import read_morpinet
from sim.attitude import AttitudeConfig, estimate_orientation

UNITS = ("1", "2", "3", "4")
CALIBRATION_RUNS = "bcdefg"
TRAJECTORIES = "hijklmnor"
# The horizontal bias is learnt on a 40-s run only with a large integral gain (benchmarks/tilt_gains.py).
HORIZONTAL_CALIBRATION = AttitudeConfig(k_i=0.3)
# split -> (trajectories, units). test-seen: known routes, an IMU never trained on;
# test-unseen: the long route r, never seen in training and never tuned on.
SPLITS = {"train": ("hijklmn", "123"), "val": ("o", "123"), "test-seen": ("hijklmno", "4"), "test-unseen": ("r", "1234")}


def syncdata(path: Path) -> Path:
    """``path``'s dataset/syncdata (or ``path`` itself when it is one)."""
    for candidate in (path / "dataset" / "syncdata", path):
        if (candidate / "imu").is_dir() and (candidate / "rtk").is_dir():
            return candidate
    raise SystemExit(f"{path}: no dataset/syncdata/imu and rtk under it: not a MoRPINet checkout")


def imu_file(data: Path, trajectory: str, unit: str) -> Path:
    return data / "imu" / f"IMU_{trajectory}_{unit}.npy"


def calibrate(data: Path, unit: str) -> dict:
    """The unit's gyro bias from the calibration runs (rad/s in sensor axes, for the importer):
    the vertical one against the RTK course, per run and their median along the mean vertical
    (``bias_radps``); and with it the horizontal one (``bias_3axis_radps``), the median over
    the runs of where ``sim.attitude`` with a large integral gain ends, started from the
    vertical bias (the horizontal axes are what gravity observes)."""
    rates, ups, raws = [], [], []
    for run in CALIBRATION_RUNS:
        raw = read_morpinet(imu_file(data, run, unit))
        rates.append(vertical_gyro_bias(raw.t_s, raw.gyro_radps, raw.acc_mps2, raw.gt_t_s, to_enu(raw.gt_pos_m, "ned")).rate_radps)
        ups.append(np.mean(raw.acc_mps2, axis=0) / np.linalg.norm(np.mean(raw.acc_mps2, axis=0)))
        raws.append(raw)
    up = np.mean(ups, axis=0)
    up /= np.linalg.norm(up)
    vertical = np.median(rates) * up
    ends = [estimate_orientation(raw.t_s, raw.gyro_radps, raw.acc_mps2, HORIZONTAL_CALIBRATION, gyro_bias_radps=vertical)[1][-1]
            for raw in raws]
    horizontal = np.median(ends, axis=0)
    horizontal -= np.dot(horizontal, up) * up
    return {"runs_dps": dict(zip(CALIBRATION_RUNS, np.rad2deg(rates).round(4).tolist())),
            "vertical_dps": float(np.rad2deg(np.median(rates))), "bias_radps": vertical.tolist(),
            "horizontal_dps": np.rad2deg(horizontal).round(4).tolist(), "bias_3axis_radps": (vertical + horizontal).tolist()}


def over_calibrated_sequences(score: Callable[[Path, str, str, dict], dict], data: Path, jobs: int,
                              trajectories: str = TRAJECTORIES, units: tuple[str, ...] = UNITS) -> list[dict]:
    """``score(data, trajectory, unit, calibration)`` for every trajectory of every unit, each
    given its unit's ``calibrate``, ``jobs`` processes at a time; in that order."""
    calibrations = {unit: calibrate(data, unit) for unit in units}
    runs = [(data, trajectory, unit, calibrations[unit]) for trajectory in trajectories for unit in units]
    with ProcessPoolExecutor(jobs) as pool:
        return list(pool.map(score, *zip(*runs)))


def study_data(module: str, doc: str, argv: list[str] | None) -> tuple[Path, int]:
    """The command line of a study over every calibrated sequence (``--morpinet PATH [--jobs N]``):
    the syncdata directory and the number of processes."""
    parser = argparse.ArgumentParser(prog=f"python -m {module}", description=doc.split("\n\n")[0])
    parser.add_argument("--morpinet", type=Path, required=True, help="a MoRPINet checkout (or its dataset/syncdata)")
    parser.add_argument("--jobs", type=int, default=2)
    args = parser.parse_args(argv)
    return syncdata(args.morpinet), args.jobs
