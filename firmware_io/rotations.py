"""Rotation math for the whole project: quaternions, Euler angles, slerp, yaw and its wrap.

Convention: unit quaternions ``q = (w, x, y, z)`` stored in the last axis, Hamilton
product, active rotation. A quaternion ``q_ab`` rotates vectors from frame b into
frame a: ``v_a = q_ab v_b q_ab*``. The onboard CH110 quaternion is ``q_nav_sensor``.
Euler angles are the aerospace ZYX sequence: yaw about z, then pitch about y, then roll
about x. Angles are wrapped to [-pi, pi).

The arithmetic is ``scipy.spatial.transform.Rotation`` and ``Slerp``, imported where a
function needs it, except for what the daemon runs: rotating vectors, normalising,
Euler angles both ways, yaw and the product are closed forms in numpy, because importing scipy.spatial costs a
board's daemon tens of MB of resident memory. The sign
flip of a conjugate and the per-sample gyro recurrence are numpy or plain Python too,
where a Rotation object per step would cost more than the step.
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from scipy.spatial.transform import Rotation


def _transform():
    from scipy.spatial import transform

    return transform


def _rotation(q: np.ndarray) -> Rotation:
    # flat stacks: Rotation takes N-d arrays only from scipy 1.17, which needs Python 3.11
    return _transform().Rotation.from_quat(np.asarray(q, dtype=np.float64).reshape(-1, 4), scalar_first=True)


def _quat(rotation: Rotation, lead: tuple[int, ...]) -> np.ndarray:
    return rotation.as_quat(scalar_first=True).reshape(lead + (4,))


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``np.cross`` of (..., 3) vectors, written out: np.cross's axis handling costs more than
    the arithmetic for the few samples the daemon rotates at a time (34 against 19 us for 4)."""
    a1, a2, a3 = a[..., 0], a[..., 1], a[..., 2]
    b1, b2, b3 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack(np.broadcast_arrays(a2 * b3 - a3 * b2, a3 * b1 - a1 * b3, a1 * b2 - a2 * b1), axis=-1)


def quat_multiply(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Hamilton product ``p q`` of (..., 4) quaternions that broadcast together, normalised
    as scipy's Rotation composes them."""
    p, q = np.broadcast_arrays(quat_normalize(p), quat_normalize(q))
    pw, pu = p[..., :1], p[..., 1:]
    qw, qu = q[..., :1], q[..., 1:]
    return np.concatenate([pw * qw - np.sum(pu * qu, axis=-1, keepdims=True), pw * qu + qw * pu + _cross(pu, qu)], axis=-1)


def quat_conjugate(q: np.ndarray) -> np.ndarray:
    return np.asarray(q, dtype=np.float64) * np.array([1.0, -1.0, -1.0, -1.0])


def quat_normalize(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, dtype=np.float64)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def quat_rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate vectors ``v`` (..., 3) by quaternions ``q`` (..., 4), normalised first as
    scipy's Rotation does: q v q* = v + w t + u x t with u = (x, y, z), t = 2 u x v."""
    q, v = quat_normalize(q), np.asarray(v, dtype=np.float64)
    w, u = q[..., :1], q[..., 1:]
    t = 2.0 * _cross(u, v)
    return v + w * t + _cross(u, t)


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) of unit quaternions."""
    q = np.asarray(q, dtype=np.float64)
    return _rotation(q).as_matrix().reshape(q.shape[:-1] + (3, 3))


def quat_from_euler(roll_rad, pitch_rad, yaw_rad) -> np.ndarray:
    """Quaternions from ZYX Euler angles (arrays broadcast together): ``q_z(yaw) q_y(pitch) q_x(roll)``."""
    yaw, pitch, roll = np.broadcast_arrays(*(np.asarray(a, dtype=np.float64) / 2.0 for a in (yaw_rad, pitch_rad, roll_rad)))
    cy, sy, cp, sp, cr, sr = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch), np.cos(roll), np.sin(roll)
    return np.stack([cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
                     cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy], axis=-1)


def quat_to_euler(q: np.ndarray) -> np.ndarray:
    """Roll, pitch, yaw (rad, ZYX) of (..., 4) unit quaternions, stacked in the last axis."""
    q = np.asarray(q, dtype=np.float64)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    # closed form rather than Rotation.as_euler, which warns at +-90 deg of pitch
    roll = np.arctan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2.0 * (w * y - z * x), -1.0, 1.0))
    return np.stack([roll, pitch, quat_yaw(q)], axis=-1)


def quat_about_z(angle_rad) -> np.ndarray:
    angle = np.asarray(angle_rad, dtype=np.float64)
    return _quat(_transform().Rotation.from_rotvec(angle.reshape(-1, 1) * np.array([0.0, 0.0, 1.0])), angle.shape)


def quat_yaw(q: np.ndarray) -> np.ndarray:
    """Yaw (rad, ZYX) of (..., 4) unit quaternions, ``quat_to_euler``'s third angle."""
    q = np.asarray(q, dtype=np.float64)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def angle_between_rad(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle between (..., 3) vectors, accurate near 0 and pi (atan2, not acos)."""
    return np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), np.sum(np.asarray(a) * np.asarray(b), axis=-1))


def vertical_in_sensor(q: np.ndarray) -> np.ndarray:
    """The navigation frame's up axis in the sensor frame, for (..., 4) quaternions q_nav_sensor."""
    return quat_rotate(quat_conjugate(q), np.array([0.0, 0.0, 1.0]))


def tilt_rad(q_estimate: np.ndarray, q_truth: np.ndarray) -> np.ndarray:
    """Angle between the vertical axes the two orientations put in the sensor frame: the
    tilt error, blind to any difference of yaw."""
    return angle_between_rad(vertical_in_sensor(q_estimate), vertical_in_sensor(q_truth))


def rotate_planar(v: np.ndarray, angle_rad) -> np.ndarray:
    """Planar vectors (..., 2) turned counter-clockwise by ``angle_rad`` (broadcast): a body
    frame's vector into the navigation frame by the body's yaw, or back by minus it."""
    v = np.asarray(v, dtype=np.float64)
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.stack([c * v[..., 0] - s * v[..., 1], s * v[..., 0] + c * v[..., 1]], axis=-1)


def quat_yaw_one(w: float, x: float, y: float, z: float) -> float:
    """``quat_yaw`` of one quaternion in Python floats (see ``rotate_planar_one``)."""
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def quat_multiply_one(p: Sequence[float], q: Sequence[float]) -> tuple[float, float, float, float]:
    """``quat_multiply`` of two quaternions (w, x, y, z) in Python floats, normalised first as it is."""
    pn, qn = math.sqrt(sum(c * c for c in p)), math.sqrt(sum(c * c for c in q))
    pw, px, py, pz = (c / pn for c in p)
    qw, qx, qy, qz = (c / qn for c in q)
    return (pw * qw - px * qx - py * qy - pz * qz, pw * qx + qw * px + py * qz - pz * qy,
            pw * qy + qw * py + pz * qx - px * qz, pw * qz + qw * pz + px * qy - py * qx)


def quat_rotate_one(q: Sequence[float], v: Sequence[float]) -> tuple[float, float, float]:
    """``quat_rotate`` of one vector by one quaternion (w, x, y, z) in Python floats."""
    n = math.sqrt(sum(c * c for c in q))
    w, x, y, z = (c / n for c in q)
    v1, v2, v3 = v
    t1, t2, t3 = 2.0 * (y * v3 - z * v2), 2.0 * (z * v1 - x * v3), 2.0 * (x * v2 - y * v1)
    return v1 + w * t1 + y * t3 - z * t2, v2 + w * t2 + z * t1 - x * t3, v3 + w * t3 + x * t2 - y * t1


def rotate_planar_one(x: float, y: float, angle_rad: float) -> tuple[float, float]:
    """``rotate_planar`` of one vector in Python floats: the 50 Hz odometry turns a few a
    batch, where numpy's per-call cost would be most of the work."""
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return c * x - s * y, s * x + c * y


def wrap_angle(angle_rad) -> np.ndarray | float:
    """Wrap to [-pi, pi); a Python float stays one (Python's % takes the divisor's sign, as numpy's)."""
    if isinstance(angle_rad, float):
        return (angle_rad + math.pi) % (2 * math.pi) - math.pi
    return (np.asarray(angle_rad) + np.pi) % (2 * np.pi) - np.pi


def interpolate_angle(t_src: np.ndarray, angle_rad: np.ndarray, t_dst: np.ndarray) -> np.ndarray:
    """Linear interpolation of an angle the short way round, wrapped."""
    return wrap_angle(np.interp(t_dst, t_src, np.unwrap(angle_rad)))


def slerp(t_src: np.ndarray, quat: np.ndarray, t_dst: np.ndarray) -> np.ndarray:
    """Spherical-linear interpolation of (N, 4) quaternions at ``t_dst``, held at the ends."""
    t_src = np.asarray(t_src, dtype=np.float64)
    t_dst = np.asarray(t_dst, dtype=np.float64)
    return _quat(_transform().Slerp(t_src, _rotation(quat))(np.clip(t_dst, t_src[0], t_src[-1])), t_dst.shape)


def integrate_gyro(q0: np.ndarray, gyro_radps: np.ndarray, dt_s: np.ndarray) -> np.ndarray:
    """Attitude from body rates: q_{k+1} = q_k * exp(w_k dt_k / 2); returns (N+1, 4)."""
    steps = _transform().Rotation.from_rotvec(np.asarray(gyro_radps, dtype=np.float64) * np.asarray(dt_s)[:, None]).as_quat(scalar_first=True)
    out = np.empty((len(steps) + 1, 4))
    w, x, y, z = (float(c) for c in quat_normalize(q0))
    out[0] = w, x, y, z
    for k, (sw, sx, sy, sz) in enumerate(steps.tolist()):
        w, x, y, z = (w * sw - x * sx - y * sy - z * sz, w * sx + x * sw + y * sz - z * sy,
                      w * sy - x * sz + y * sw + z * sx, w * sz + x * sy - y * sx + z * sw)
        norm = math.sqrt(w * w + x * x + y * y + z * z)
        w, x, y, z = w / norm, x / norm, y / norm, z / norm
        out[k + 1] = w, x, y, z
    return out
