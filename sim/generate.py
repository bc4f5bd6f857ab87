"""Sequences and datasets: a robot with a CH110 driving through the buildings.

Frames of one sequence:

- building frame W: x, y on the floor plan, z up (metres);
- sensor frame S: the IMU's axes (mounted with a small tilt on the left of the robot);
- body frame B: the robot's, x forward, y left, z up;
- navigation frame N: the frame of ``groundtruth.npy`` and of the onboard quaternion.
  Gravity-aligned, origin at the robot's start position, its yaw origin chosen so that
  the onboard orientation and the truth agree at the first sample (for 6-axis fusion,
  the sensor's heading at power-up; for 9-axis, the local magnetic north). Like a
  LiDAR-inertial system's output, the ground truth starts at the start pose.

The sequence's ``info.json`` records the building, the start pose in W, the seed and
all parameters, so the same seed always writes the same bytes.
"""
from __future__ import annotations

import json
import logging
import zlib
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from firmware_io.recording import SPLITS, GroundTruth, Recording, write_recording
from firmware_io.rotations import quat_about_z, quat_multiply, quat_rotate, quat_yaw
from sim.body import BodySpec, body_kinematics
from sim.buildings import get_building
from sim.fusion import mahony
from sim.attitude import estimate_orientation
from sim.imu import IMU_PROFILES, ImuReadings, ImuSpec, RobotConstants, measure
from sim.motion import RobotSpec, RouteDriver
from sim.noise import band_noise

log = logging.getLogger(__name__)

SIM_VERSION = 1
FUSIONS = ("6axis", "9axis", "none")
INTERNAL_RATE_HZ = 1000.0


@dataclass(frozen=True)
class GroundTruthErrors:
    """A LiDAR-inertial system's error: smooth (below ``bandwidth_hz``), centimetre-level."""

    position_m: float = 0.01
    orientation_deg: float = 0.1
    bandwidth_hz: float = 0.2


@dataclass(frozen=True)
class Preset:
    """Sequence lengths (s) and, per split, the buildings driven and how many sequences."""

    duration_s: tuple[float, float]
    splits: dict[str, tuple[tuple[str, int], ...]]


PRESETS = {
    "tiny": Preset(
        duration_s=(40.0, 40.0),
        splits={"train": (("A", 3),), "val": (("A", 1),), "test-seen": (("A", 1),), "test-unseen": (("B", 1), ("C", 1))},
    ),
    "bench": Preset(
        duration_s=(300.0, 300.0),
        splits={"train": (("A", 12),), "val": (("A", 2),), "test-seen": (("A", 2),), "test-unseen": (("B", 2), ("C", 1))},
    ),
    # bench's train and val sequences (the seeds depend on split and index, not on the
    # preset), with test splits large enough to tell systems apart (benchmarks.statistics).
    "bench-eval": Preset(
        duration_s=(300.0, 300.0),
        splits={"train": (("A", 12),), "val": (("A", 2),), "test-seen": (("A", 20),), "test-unseen": (("B", 15), ("C", 15))},
    ),
    "paper": Preset(
        duration_s=(360.0, 600.0),
        splits={"train": (("A", 66),), "val": (("A", 13),), "test-seen": (("A", 13),), "test-unseen": (("B", 9), ("C", 9))},
    ),
}


@dataclass(frozen=True)
class SequenceSpec:
    building: str
    duration_s: float
    seed: int
    fusion: str = "6axis"  # the unit's onboard filter: "6axis", "9axis", or "none" (no onboard orientation)
    magnetometer: bool = True


def _seed(*parts) -> int:
    return zlib.crc32(json.dumps(parts).encode())


def simulate(spec: SequenceSpec, robot: RobotConstants, imu: ImuSpec = ImuSpec(), robot_spec: RobotSpec = RobotSpec(),
             body_spec: BodySpec = BodySpec(), gt_errors: GroundTruthErrors = GroundTruthErrors()) -> Recording:
    """One sequence, in the reference layout's terms."""
    return simulate_with_sensor(spec, robot, imu, robot_spec, body_spec, gt_errors)[0]


def simulate_with_sensor(spec: SequenceSpec, robot: RobotConstants, imu: ImuSpec = ImuSpec(), robot_spec: RobotSpec = RobotSpec(),
                         body_spec: BodySpec = BodySpec(), gt_errors: GroundTruthErrors = GroundTruthErrors()) -> tuple[Recording, ImuReadings]:
    """One sequence, and what its sensor truly did (true orientation and biases), for
    checks that need more than the recording holds.

    A unit with no onboard orientation (``fusion="none"``) gets the orientation an import
    would compute for it (``sim.attitude``)."""
    if spec.fusion not in FUSIONS:
        raise ValueError(f"fusion {spec.fusion!r}: expected one of {', '.join(FUSIONS)}")
    rng = np.random.default_rng(spec.seed)
    building = get_building(spec.building)
    motion = RouteDriver(building.plan, robot_spec, rng, rate_hz=imu.rate_hz).drive(spec.duration_s)
    factor = int(INTERNAL_RATE_HZ / imu.rate_hz)
    fine = motion.upsample(factor)
    body = body_kinematics(fine, INTERNAL_RATE_HZ, building.gravity_mps2, building.floor_gradient, body_spec, rng)
    readings = measure(body, building.field, imu, robot, fine["accel_mps2"], rng, fine["speed_mps"])

    power_on_s = round(float(rng.uniform(5.0, 600.0)), 3)  # the device clock counts from power-up, in ms
    n = len(readings.index)
    t = power_on_s + (np.arange(n) + 1) / imu.rate_hz
    if spec.fusion == "none":
        quat_ns, _ = estimate_orientation(t, readings.gyro_radps, readings.acc_mps2)
    else:
        quat_ns = mahony(t, readings.gyro_radps, readings.acc_mps2, readings.mag_uT if spec.fusion == "9axis" else None,
                         gravity_mps2=building.gravity_mps2)

    # Navigation frame: rotate W so that the truth's sensor yaw matches the onboard yaw at t0.
    yaw_offset = float(quat_yaw(readings.quat_ws[0]) - quat_yaw(quat_ns[0]))
    to_nav = quat_about_z(-yaw_offset)
    start = body.pos_w_m[readings.index[0]]
    pos_n = quat_rotate(to_nav, body.pos_w_m[readings.index] - start)
    quat_nb = quat_multiply(np.broadcast_to(to_nav, (n, 4)), body.quat_wb[readings.index])

    band = (0.0, gt_errors.bandwidth_hz)
    pos_n = pos_n + band_noise(rng, n, imu.rate_hz, band) * gt_errors.position_m
    tilt = band_noise(rng, n, imu.rate_hz, band) * np.deg2rad(gt_errors.orientation_deg)
    small = np.column_stack([np.ones(n), 0.5 * tilt])
    quat_nb = quat_multiply(quat_nb, small / np.linalg.norm(small, axis=1, keepdims=True))

    mag = readings.mag_uT if spec.magnetometer else np.full((n, 3), np.nan)
    speed = fine["speed_mps"][readings.index]
    info = {
        "source": "neurit-sim",
        "sim_version": SIM_VERSION,
        "rate_hz": imu.rate_hz,
        "building": spec.building,
        "seed": spec.seed,
        "duration_s": spec.duration_s,
        "fusion": spec.fusion,
        "orientation": "computed: sim.attitude (no onboard orientation)" if spec.fusion == "none" else f"onboard: mahony {spec.fusion}",
        "magnetometer": spec.magnetometer,
        "start_pose_w": {"x_m": float(start[0]), "y_m": float(start[1]), "nav_yaw_offset_rad": yaw_offset},
        "distance_m": float(np.sum(np.hypot(np.diff(body.pos_w_m[readings.index, 0]), np.diff(body.pos_w_m[readings.index, 1])))),
        "max_speed_mps": float(speed.max()),
        "gravity_mps2": building.gravity_mps2,
        "imu": imu.as_dict(),
        "robot": asdict(robot_spec),
        "body": {k: (list(v) if isinstance(v, tuple) else float(v)) for k, v in asdict(body_spec).items()},
        "groundtruth_errors": asdict(gt_errors),
        "robot_constants": robot.as_dict(),
    }
    recording = Recording(
        t_s=t,
        gyro_radps=readings.gyro_radps,
        acc_mps2=readings.acc_mps2,
        mag_uT=mag,
        quat_wxyz=quat_ns,
        groundtruth=GroundTruth(t_s=t, pos_m=pos_n, quat_wxyz=quat_nb),
        info=info,
    )
    return recording, readings


def robot_constants(seed: int, imu: ImuSpec = ImuSpec()) -> RobotConstants:
    """The dataset's one robot: the same unit and mounting in every sequence."""
    return RobotConstants.draw(imu, np.random.default_rng(_seed("robot", seed)))


def dataset_plan(preset: str, seed: int, fusion: str = "6axis", magnetometer: bool = True) -> list[tuple[str, str, SequenceSpec]]:
    """(split, sequence name, spec) for every sequence of a preset."""
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; known: {', '.join(PRESETS)}")
    p = PRESETS[preset]
    plan = []
    for split in SPLITS:
        index = 0
        for building, count in p.splits[split]:
            for _ in range(count):
                seq_seed = _seed("sequence", seed, split, index)
                lo, hi = p.duration_s
                duration = lo if lo == hi else float(np.round(np.random.default_rng(seq_seed).uniform(lo, hi)))
                plan.append((split, f"{building}-{index:03d}", SequenceSpec(building, duration, seq_seed, fusion, magnetometer)))
                index += 1
    return plan


def _write_one(job: tuple[str, str, SequenceSpec, int, str, bool, str]) -> str:
    split, name, spec, dataset_seed, out, overwrite, profile = job
    imu = IMU_PROFILES[profile]
    recording = simulate(spec, robot_constants(dataset_seed, imu), imu)
    recording.info.update({"split": split, "dataset_seed": dataset_seed, "imu_profile": profile})
    write_recording(Path(out) / split / name, recording, overwrite=overwrite)
    return f"{split}/{name}"


def generate_dataset(preset: str, out: Path | str, seed: int, jobs: int = 2, overwrite: bool = False,
                     imu: str = "ch110", fusion: str = "6axis", magnetometer: bool = True) -> list[str]:
    """Write every sequence of a preset under ``out``; deterministic in ``seed``.

    ``imu`` names an ``IMU_PROFILES`` entry; ``fusion="none"`` simulates a unit without
    onboard orientation, ``magnetometer=False`` one without a magnetometer."""
    out = Path(out)
    if imu not in IMU_PROFILES:
        raise ValueError(f"unknown IMU profile {imu!r}; known: {', '.join(IMU_PROFILES)}")
    if fusion == "9axis" and not magnetometer:
        raise ValueError("9-axis fusion needs the magnetometer")
    plan = dataset_plan(preset, seed, fusion, magnetometer)
    if not overwrite:
        existing = [f"{s}/{n}" for s, n, _ in plan if (out / s / n).exists()]
        if existing:
            raise FileExistsError(f"{out} already holds {existing[0]} (and {len(existing) - 1} more); pass --overwrite to replace")
    out.mkdir(parents=True, exist_ok=True)
    meta = {"preset": preset, "seed": seed, "sim_version": SIM_VERSION, "sequences": [f"{s}/{n}" for s, n, _ in plan],
            "robot_constants": robot_constants(seed, IMU_PROFILES[imu]).as_dict(), "imu_profile": imu,
            "imu": IMU_PROFILES[imu].as_dict(), "fusion": fusion, "magnetometer": magnetometer}
    (out / "dataset.json").write_text(json.dumps(meta, indent=2, sort_keys=True) + "\n")
    work = [(s, n, spec, seed, str(out), overwrite, imu) for s, n, spec in plan]
    # Longest first, so the pool's last job is a short one.
    work.sort(key=lambda job: -job[2].duration_s)
    done = []
    if jobs <= 1:
        for job in work:
            done.append(_write_one(job))
            log.info("wrote %s", done[-1])
    else:
        with ProcessPoolExecutor(max_workers=jobs) as pool:
            for name in pool.map(_write_one, work):
                done.append(name)
                log.info("wrote %s", name)
    return sorted(done)
