"""The robot's body on its suspension: attitude, angular rate and specific force.

On top of the planar motion the body pitches and rolls on its tracks (a damped
second-order response to forward and lateral acceleration), follows the slope of the
floor, and vibrates: broadband from the floor and the track links, rising with speed
and with skid-steer scrubbing when it turns, plus a tone at the track-link frequency.
Everything is computed at the internal rate (1 kHz), where the IMU samples before its
own low-pass and decimation.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from firmware_io.rotations import quat_conjugate, quat_from_euler, quat_rotate
from sim.noise import band_noise


@dataclass(frozen=True)
class BodySpec:
    """Suspension and vibration of a small tracked robot (SI units, angles in rad)."""

    pitch_per_accel_rad: float = np.deg2rad(0.35)  # nose up per m/s^2 of forward acceleration
    roll_per_lateral_rad: float = np.deg2rad(0.5)  # outward lean per m/s^2 of lateral acceleration
    suspension_hz: float = 4.0
    suspension_damping: float = 0.5
    vibration_band_hz: tuple[float, float] = (12.0, 120.0)
    vibration_mps2: tuple[float, float, float] = (0.02, 0.30, 0.10)  # rms: at rest, per m/s, per rad/s turning
    vibration_axes: tuple[float, float, float] = (0.5, 0.4, 1.0)  # forward, left, up
    track_pitch_m: float = 0.03
    track_tone_mps2_per_mps: float = 0.15
    angular_vibration_rad: tuple[float, float] = (np.deg2rad(0.0002), np.deg2rad(0.002))  # rms: at rest, per m/s
    yaw_jitter_rad_per_mps: float = np.deg2rad(0.005)
    lidar_height_m: float = 0.0


@dataclass(frozen=True)
class BodyKinematics:
    """At the internal rate, building frame W (x, y on the plan, z up) and body frame B
    (x forward, y left, z up)."""

    rate_hz: float
    pos_w_m: np.ndarray  # (N, 3) centre of the robot (where the LiDAR sits)
    quat_wb: np.ndarray  # (N, 4) body orientation
    omega_b_radps: np.ndarray  # (N, 3)
    alpha_b_radps2: np.ndarray  # (N, 3)
    specific_force_b_mps2: np.ndarray  # (N, 3) at the centre, gravity included


def _second_order(u: np.ndarray, rate_hz: float, natural_hz: float, damping: float) -> np.ndarray:
    """Causal response of a unit-gain damped oscillator to ``u``, by FFT convolution."""
    wn = 2 * np.pi * natural_hz
    wd = wn * np.sqrt(1 - damping**2)
    t = np.arange(int(5.0 / (damping * natural_hz) * rate_hz)) / rate_hz
    h = wn**2 / wd * np.exp(-damping * wn * t) * np.sin(wd * t) / rate_hz
    n = len(u) + len(h)
    size = 1 << int(np.ceil(np.log2(n)))
    return np.fft.irfft(np.fft.rfft(u, size) * np.fft.rfft(h, size), size)[: len(u)]


def body_kinematics(motion: dict[str, np.ndarray], rate_hz: float, gravity_mps2: float, floor_gradient, spec: BodySpec, rng: np.random.Generator) -> BodyKinematics:
    """Attitude and body-frame kinematics from planar motion at ``rate_hz``."""
    dt = 1.0 / rate_hz
    v, w, yaw = motion["speed_mps"], motion["yaw_rate_radps"], motion["yaw_rad"]
    accel, x, y = motion["accel_mps2"], motion["x_m"], motion["y_m"]
    n = len(v)
    lateral = v * w

    gx, gy = floor_gradient(x, y)
    pitch = -np.arctan(gx * np.cos(yaw) + gy * np.sin(yaw))
    roll = np.arctan(-gx * np.sin(yaw) + gy * np.cos(yaw))
    pitch += _second_order(-spec.pitch_per_accel_rad * accel, rate_hz, spec.suspension_hz, spec.suspension_damping)
    roll += _second_order(spec.roll_per_lateral_rad * lateral, rate_hz, spec.suspension_hz, spec.suspension_damping)
    shake = spec.angular_vibration_rad[0] + spec.angular_vibration_rad[1] * v
    angular = band_noise(rng, n, rate_hz, spec.vibration_band_hz, 3) * shake[:, None]
    roll, pitch = roll + angular[:, 0], pitch + angular[:, 1]
    jitter = angular[:, 2] / np.maximum(shake, 1e-12) * spec.yaw_jitter_rad_per_mps * v
    heading = yaw + jitter

    roll_rate, pitch_rate = np.gradient(roll, dt), np.gradient(pitch, dt)
    yaw_rate = w + np.gradient(jitter, dt)
    sp, cp = np.sin(pitch), np.cos(pitch)
    sr, cr = np.sin(roll), np.cos(roll)
    omega = np.column_stack(
        [
            roll_rate - yaw_rate * sp,
            pitch_rate * cr + yaw_rate * cp * sr,
            -pitch_rate * sr + yaw_rate * cp * cr,
        ]
    )
    alpha = np.gradient(omega, dt, axis=0)
    quat = quat_from_euler(roll, pitch, heading)

    acc_w = np.column_stack(
        [accel * np.cos(yaw) - lateral * np.sin(yaw), accel * np.sin(yaw) + lateral * np.cos(yaw), np.zeros(n)]
    )
    acc_w[:, 2] += gravity_mps2
    force_b = quat_rotate(quat_conjugate(quat), acc_w)
    level = spec.vibration_mps2[0] + spec.vibration_mps2[1] * v + spec.vibration_mps2[2] * np.abs(w)
    force_b += band_noise(rng, n, rate_hz, spec.vibration_band_hz, 3) * np.array(spec.vibration_axes) * level[:, None]
    phase = 2 * np.pi * np.cumsum(v / spec.track_pitch_m) * dt + rng.uniform(0, 2 * np.pi)
    force_b[:, 2] += spec.track_tone_mps2_per_mps * v * np.sin(phase)

    pos = np.column_stack([x, y, np.full(n, spec.lidar_height_m)])
    return BodyKinematics(rate_hz, pos, quat, omega, alpha, force_b)
