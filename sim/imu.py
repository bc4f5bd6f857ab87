"""A CH110-class MEMS IMU: what its accelerometer, gyroscope and magnetometer report.

The sensor samples the body's motion at the internal rate, averages down to the output
rate (its digital low-pass and decimation), and adds the errors a MEMS part of this
class has. Parameters are of datasheet class for consumer/industrial MEMS units like the
CH110's; units are in the names. Errors split into those fixed for a given robot (the
unit's scale factors and misalignment, how it is mounted, the robot's own magnetic
signature) and those drawn at every power-up (turn-on biases), plus noise and slow bias
wander during a run.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from firmware_io.rotations import quat_conjugate, quat_from_euler, quat_multiply, quat_rotate
from sim.body import BodyKinematics
from sim.noise import gauss_markov


@dataclass(frozen=True)
class ImuSpec:
    rate_hz: float = 200.0
    acc_noise_density_ug_rthz: float = 100.0
    acc_turn_on_bias_mg: float = 5.0  # 1-sigma per axis, per power-up
    acc_bias_instability_mg: float = 0.1  # Gauss-Markov sigma
    acc_bias_correlation_s: float = 300.0
    acc_scale_error_pct: float = 0.3  # 1-sigma per axis
    acc_misalignment_deg: float = 0.05
    gyro_noise_density_dps_rthz: float = 0.008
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

    def as_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class RobotConstants:
    """Everything fixed for one robot and its IMU unit, drawn once per dataset."""

    mount_quat_bs: np.ndarray  # sensor -> body
    acc_error_matrix: np.ndarray  # scale and misalignment: measured = M true
    gyro_error_matrix: np.ndarray
    hard_iron_uT: np.ndarray
    soft_iron: np.ndarray
    motor_direction: np.ndarray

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


def measure(
    body: BodyKinematics,
    field_w_uT,
    spec: ImuSpec,
    robot: RobotConstants,
    accel_mps2: np.ndarray,
    rng: np.random.Generator,
) -> ImuReadings:
    """Sensor output at ``spec.rate_hz`` for body kinematics at its internal rate.

    ``field_w_uT(x, y)`` gives the building's field at plan positions; ``accel_mps2`` is
    the drive's forward acceleration at the internal rate (it sets the motor currents).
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

    dt = 1.0 / spec.rate_hz
    g = 9.80665
    acc_bias = rng.normal(0, spec.acc_turn_on_bias_mg * 1e-3 * g, 3) + gauss_markov(
        rng, n_out, dt, spec.acc_bias_instability_mg * 1e-3 * g, spec.acc_bias_correlation_s
    )
    acc_noise = rng.standard_normal((n_out, 3)) * spec.acc_noise_density_ug_rthz * 1e-6 * g * np.sqrt(spec.rate_hz / 2)
    acc = acc_true @ robot.acc_error_matrix.T + acc_bias + acc_noise

    dps = np.pi / 180
    gyro_bias = rng.normal(0, spec.gyro_turn_on_bias_dps * dps, 3) + gauss_markov(
        rng, n_out, dt, spec.gyro_bias_instability_dph * dps / 3600, spec.gyro_bias_correlation_s
    )
    gyro_noise = rng.standard_normal((n_out, 3)) * spec.gyro_noise_density_dps_rthz * dps * np.sqrt(spec.rate_hz / 2)
    gyro = gyro_true @ robot.gyro_error_matrix.T + gyro_bias + gyro_noise

    motor = np.outer(accel_mps2[index], robot.motor_direction) * spec.mag_motor_uT_per_mps2
    mag = mag_true @ robot.soft_iron.T + robot.hard_iron_uT + motor + rng.standard_normal((n_out, 3)) * spec.mag_noise_uT
    return ImuReadings(acc, gyro, mag, quat_ws, index)
