"""MEMS IMUs: what their accelerometer, gyroscope and magnetometer report.

The sensor samples the body's motion at the internal rate, averages down to the output
rate (its digital low-pass and decimation), and adds the errors a MEMS part of its
class has. Two classes (``IMU_PROFILES``): the CH110's, calibrated industrial MEMS in a
damped enclosure, and a consumer 6-axis part hard-mounted on the robot's board, with
uncalibrated biases, warm-up drift and the drive's vibration. Units are in the names.
Errors split into those fixed for a given robot (the unit's scale factors, misalignment
and temperature coefficients, how it is mounted, the robot's own magnetic signature) and
those drawn at every power-up (turn-on biases), plus noise and slow bias wander.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from firmware_io.device_class import ACC_NOISE_DENSITY_UG_RTHZ, GYRO_NOISE_DENSITY_DPS_RTHZ
from firmware_io.rotations import quat_conjugate, quat_from_euler, quat_multiply, quat_rotate
from firmware_io.schema import STANDARD_GRAVITY_MPS2
from sim.body import BodyKinematics
from sim.noise import gauss_markov


@dataclass(frozen=True)
class ImuSpec:
    rate_hz: float = 200.0
    acc_noise_density_ug_rthz: float = ACC_NOISE_DENSITY_UG_RTHZ
    acc_turn_on_bias_mg: float = 5.0  # 1-sigma per axis, per power-up
    acc_bias_instability_mg: float = 0.1  # Gauss-Markov sigma
    acc_bias_correlation_s: float = 300.0
    acc_scale_error_pct: float = 0.3  # 1-sigma per axis
    acc_misalignment_deg: float = 0.05
    gyro_noise_density_dps_rthz: float = GYRO_NOISE_DENSITY_DPS_RTHZ
    gyro_turn_on_bias_dps: float = 0.02
    gyro_bias_instability_dph: float = 10.0
    gyro_bias_correlation_s: float = 100.0
    gyro_scale_error_pct: float = 0.2
    gyro_misalignment_deg: float = 0.05  # residual after factory calibration
    mag_noise_uT: float = 0.3  # rms per sample
    mag_hard_iron_uT: float = 8.0  # the robot's own field, 1-sigma per axis
    mag_soft_iron: float = 0.03  # 1-sigma of the off-identity terms
    mag_motor_uT_per_mps2: float = 0.8  # motor currents follow the drive's acceleration
    mount_tilt_deg: float = 1.0  # 1-sigma roll and pitch of the mounting
    lever_arm_m: tuple[float, float, float] = (0.0, 0.15, 0.12)  # left of centre, up
    # A board hard-mounted on the chassis: warm-up drift and the drive's own vibration.
    # All zero for the CH110 class, whose enclosure is damped and whose biases are
    # temperature-compensated at the factory.
    warmup_delta_c: float = 0.0  # the die warms by this much after power-up ...
    warmup_tau_s: float = 600.0  # ... with this time constant
    gyro_temp_coeff_dps_per_c: float = 0.0  # 1-sigma per axis, per unit
    acc_temp_coeff_mg_per_c: float = 0.0
    motor_hz_per_mps: float = 0.0  # motor shaft rate per m/s of speed (gearing over wheel circumference)
    motor_vibration_mps2_per_mps: float = 0.0  # rms of the motor tone, per m/s
    motor_vibration_dps_per_mps: float = 0.0  # its angular part, rms per m/s
    floor_joint_spacing_m: float = 0.0  # tile joints: a knock each time a wheel crosses one
    floor_joint_knock_mps2_per_mps: float = 0.0  # knock peak, per m/s
    floor_joint_ring_hz: float = 35.0  # the chassis rings at this frequency after a knock ...
    floor_joint_ring_s: float = 0.03  # ... and decays with this time constant

    def as_dict(self) -> dict:
        return asdict(self)


IMU_PROFILES = {
    # The CH110's class: calibrated industrial MEMS in a damped enclosure (HiPNUC CH110 datasheet).
    "ch110": ImuSpec(),
    # A consumer 6-axis MEMS part on the robot's own board, calibrated only for gross offsets:
    # InvenSense ICM-20602 / Bosch BMI160 / ST LSM6DSO class (noise densities 4-10 mdps/rtHz and
    # 100-300 ug/rtHz, zero-rate offsets of degrees per second before calibration, factory-trimmed
    # zero-g offsets of +-20-40 mg, +-1-3 % sensitivity, +-2 % cross-axis (0.4 deg at 1 sigma), 0.02-0.05 dps/C and
    # 0.1-1 mg/C temperature drift), hard-mounted near the drive motors. The accelerometer's
    # bias sets a floor under any tilt estimate from gravity (15 mg is 0.9 deg).
    "consumer": ImuSpec(
        acc_noise_density_ug_rthz=300.0,
        acc_turn_on_bias_mg=15.0,
        acc_bias_instability_mg=0.3,
        acc_scale_error_pct=2.0,
        acc_misalignment_deg=0.4,
        gyro_noise_density_dps_rthz=0.01,
        gyro_turn_on_bias_dps=1.0,
        gyro_bias_instability_dph=25.0,
        gyro_bias_correlation_s=300.0,
        gyro_scale_error_pct=1.0,
        gyro_misalignment_deg=0.4,
        mount_tilt_deg=3.0,
        warmup_delta_c=15.0,
        warmup_tau_s=600.0,
        gyro_temp_coeff_dps_per_c=0.03,
        acc_temp_coeff_mg_per_c=0.3,
        motor_hz_per_mps=60.0,
        motor_vibration_mps2_per_mps=3.0,
        motor_vibration_dps_per_mps=1.0,
        floor_joint_spacing_m=0.6,
        floor_joint_knock_mps2_per_mps=8.0,
    ),
}


@dataclass(frozen=True)
class RobotConstants:
    """Everything fixed for one robot and its IMU unit, drawn once per dataset."""

    mount_quat_bs: np.ndarray  # sensor -> body
    acc_error_matrix: np.ndarray  # scale and misalignment: measured = M true
    gyro_error_matrix: np.ndarray
    hard_iron_uT: np.ndarray
    soft_iron: np.ndarray
    motor_direction: np.ndarray
    gyro_temp_coeff_radps_per_c: np.ndarray
    acc_temp_coeff_mps2_per_c: np.ndarray

    @classmethod
    def draw(cls, spec: ImuSpec, rng: np.random.Generator) -> "RobotConstants":
        tilt = np.deg2rad(spec.mount_tilt_deg) * rng.standard_normal(2)

        def error_matrix(scale_pct: float, misalign_deg: float) -> np.ndarray:
            m = np.eye(3) + np.diag(rng.normal(0, scale_pct / 100, 3))
            off = rng.normal(0, np.deg2rad(misalign_deg), (3, 3))
            return m + off - np.diag(np.diag(off))

        soft = rng.normal(0, spec.mag_soft_iron, (3, 3))
        direction = rng.standard_normal(3)
        return cls(
            mount_quat_bs=quat_from_euler(tilt[0], tilt[1], 0.0),
            acc_error_matrix=error_matrix(spec.acc_scale_error_pct, spec.acc_misalignment_deg),
            gyro_error_matrix=error_matrix(spec.gyro_scale_error_pct, spec.gyro_misalignment_deg),
            hard_iron_uT=rng.normal(0, spec.mag_hard_iron_uT, 3),
            soft_iron=np.eye(3) + 0.5 * (soft + soft.T),
            motor_direction=direction / np.linalg.norm(direction),
            # drawn last, and only for a profile that drifts, so the other profiles' draws stay put
            gyro_temp_coeff_radps_per_c=rng.normal(0, np.deg2rad(spec.gyro_temp_coeff_dps_per_c), 3)
            if spec.gyro_temp_coeff_dps_per_c else np.zeros(3),
            acc_temp_coeff_mps2_per_c=rng.normal(0, spec.acc_temp_coeff_mg_per_c * 1e-3 * STANDARD_GRAVITY_MPS2, 3)
            if spec.acc_temp_coeff_mg_per_c else np.zeros(3),
        )

    def as_dict(self) -> dict:
        return {k: np.asarray(v).tolist() for k, v in self.__dict__.items()}


@dataclass(frozen=True)
class ImuReadings:
    """At the output rate, sensor frame."""

    acc_mps2: np.ndarray
    gyro_radps: np.ndarray
    mag_uT: np.ndarray
    quat_ws: np.ndarray  # true sensor orientation in the building frame, at each sample
    index: np.ndarray  # internal-rate index of each output sample (its last sub-sample)
    acc_bias_mps2: np.ndarray  # the true biases at each sample, warm-up drift included
    gyro_bias_radps: np.ndarray


def drive_vibration(speed_mps: np.ndarray, rate_hz: float, spec: ImuSpec, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Specific force (m/s^2) and angular rate (rad/s) a hard-mounted sensor feels from the
    drive, in the sensor frame at the internal rate: the motor tone, whose frequency and
    amplitude follow speed, and a ringing knock each time a wheel crosses a floor joint."""
    dt = 1.0 / rate_hz
    n = len(speed_mps)
    phase = 2 * np.pi * np.cumsum(spec.motor_hz_per_mps * speed_mps) * dt + rng.uniform(0, 2 * np.pi, 3)[:, None]
    axes = rng.uniform(0.5, 1.0, (2, 3))  # how the tone couples into each axis, for this mounting
    tone = np.sin(phase).T * np.sqrt(2) * speed_mps[:, None]
    force = tone * axes[0] * spec.motor_vibration_mps2_per_mps
    rate = np.roll(tone, 1, axis=1) * axes[1] * np.deg2rad(spec.motor_vibration_dps_per_mps)
    if spec.floor_joint_spacing_m > 0:
        joints = np.floor(np.cumsum(speed_mps) * dt / spec.floor_joint_spacing_m)
        knocks = np.diff(joints, prepend=joints[0]) * speed_mps * spec.floor_joint_knock_mps2_per_mps
        t = np.arange(int(5 * spec.floor_joint_ring_s * rate_hz)) * dt
        ring = np.exp(-t / spec.floor_joint_ring_s) * np.sin(2 * np.pi * spec.floor_joint_ring_hz * t)
        vertical = np.convolve(knocks * rng.uniform(0.7, 1.3, n), ring)[:n]
        force = force + np.outer(vertical, [0.2, 0.3, 1.0])
    return force, rate


def measure(
    body: BodyKinematics,
    field_w_uT,
    spec: ImuSpec,
    robot: RobotConstants,
    accel_mps2: np.ndarray,
    rng: np.random.Generator,
    speed_mps: np.ndarray | None = None,
) -> ImuReadings:
    """Sensor output at ``spec.rate_hz`` for body kinematics at its internal rate.

    ``field_w_uT(x, y)`` gives the building's field at plan positions; ``accel_mps2`` is
    the drive's forward acceleration at the internal rate (it sets the motor currents),
    ``speed_mps`` its speed (it sets the drive's vibration, where the profile has any).
    """
    factor = int(round(body.rate_hz / spec.rate_hz))
    n_out = len(body.pos_w_m) // factor
    used = n_out * factor
    lever = np.asarray(spec.lever_arm_m)
    omega, alpha = body.omega_b_radps[:used], body.alpha_b_radps2[:used]
    force_b = body.specific_force_b_mps2[:used] + np.cross(alpha, lever) + np.cross(omega, np.cross(omega, lever))
    to_sensor = quat_conjugate(robot.mount_quat_bs)
    force_s = quat_rotate(to_sensor, force_b)
    omega_s = quat_rotate(to_sensor, omega)
    acc_true = force_s.reshape(n_out, factor, 3).mean(axis=1)
    gyro_true = omega_s.reshape(n_out, factor, 3).mean(axis=1)

    index = np.arange(n_out) * factor + factor - 1
    quat_ws = quat_multiply(body.quat_wb[index], robot.mount_quat_bs)
    sensor_pos = body.pos_w_m[index] + quat_rotate(body.quat_wb[index], lever)
    field_w = field_w_uT(sensor_pos[:, 0], sensor_pos[:, 1])
    mag_true = quat_rotate(quat_conjugate(quat_ws), field_w)

    if spec.motor_vibration_mps2_per_mps or spec.motor_vibration_dps_per_mps or spec.floor_joint_knock_mps2_per_mps:
        shake_force, shake_rate = drive_vibration(speed_mps[:used], body.rate_hz, spec, rng)
        acc_true += shake_force.reshape(n_out, factor, 3).mean(axis=1)
        gyro_true += shake_rate.reshape(n_out, factor, 3).mean(axis=1)

    dt = 1.0 / spec.rate_hz
    g = 9.80665
    acc_bias = rng.normal(0, spec.acc_turn_on_bias_mg * 1e-3 * g, 3) + gauss_markov(
        rng, n_out, dt, spec.acc_bias_instability_mg * 1e-3 * g, spec.acc_bias_correlation_s
    )
    acc_noise = rng.standard_normal((n_out, 3)) * spec.acc_noise_density_ug_rthz * 1e-6 * g * np.sqrt(spec.rate_hz / 2)

    dps = np.pi / 180
    gyro_bias = rng.normal(0, spec.gyro_turn_on_bias_dps * dps, 3) + gauss_markov(
        rng, n_out, dt, spec.gyro_bias_instability_dph * dps / 3600, spec.gyro_bias_correlation_s
    )
    gyro_noise = rng.standard_normal((n_out, 3)) * spec.gyro_noise_density_dps_rthz * dps * np.sqrt(spec.rate_hz / 2)
    warming_c = spec.warmup_delta_c * (1.0 - np.exp(-np.arange(n_out) * dt / spec.warmup_tau_s))
    acc_bias = acc_bias + np.outer(warming_c, robot.acc_temp_coeff_mps2_per_c)
    gyro_bias = gyro_bias + np.outer(warming_c, robot.gyro_temp_coeff_radps_per_c)
    acc = acc_true @ robot.acc_error_matrix.T + acc_bias + acc_noise
    gyro = gyro_true @ robot.gyro_error_matrix.T + gyro_bias + gyro_noise

    motor = np.outer(accel_mps2[index], robot.motor_direction) * spec.mag_motor_uT_per_mps2
    mag = mag_true @ robot.soft_iron.T + robot.hard_iron_uT + motor + rng.standard_normal((n_out, 3)) * spec.mag_noise_uT
    return ImuReadings(acc, gyro, mag, quat_ws, index, acc_bias, gyro_bias)


def measured_vertical(readings: ImuReadings, robot: RobotConstants, gravity_mps2: float) -> np.ndarray:
    """Unit vectors (N, 3), sensor frame: where a standing unit's accelerometer puts "up",
    its bias, scale and misalignment included. Gravity does not leak into horizontal
    acceleration when the navigation frame's vertical is this one, and no estimator that
    levels on gravity can tell it from the true vertical."""
    up = quat_rotate(quat_conjugate(readings.quat_ws), np.array([0.0, 0.0, gravity_mps2]))
    measured = up @ robot.acc_error_matrix.T + readings.acc_bias_mps2
    return measured / np.linalg.norm(measured, axis=1, keepdims=True)
