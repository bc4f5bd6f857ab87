"""The rotation module: conventions, shapes and the few closed forms it keeps."""
import numpy as np
import pytest

from firmware_io.rotations import (
    integrate_gyro,
    interpolate_angle,
    quat_about_z,
    quat_from_euler,
    quat_multiply,
    quat_rotate,
    quat_to_euler,
    quat_to_matrix,
    slerp,
    tilt_rad,
    wrap_angle,
)


@pytest.fixture
def rng():
    return np.random.default_rng(7)


def test_euler_angles_are_aerospace_zyx_and_round_trip(rng):
    roll, pitch, yaw = rng.uniform(-1.4, 1.4, (3, 100))
    q = quat_from_euler(roll, pitch, yaw)
    np.testing.assert_allclose(quat_to_euler(q), np.column_stack([roll, pitch, yaw]), atol=1e-12)
    # yaw alone turns the x axis towards y: a z-up, counter-clockwise convention
    np.testing.assert_allclose(quat_rotate(quat_from_euler(0.0, 0.0, np.pi / 2), [1.0, 0.0, 0.0]), [0.0, 1.0, 0.0], atol=1e-12)


def test_products_compose_as_matrices_and_broadcast(rng):
    p = quat_from_euler(*rng.uniform(-1, 1, (3, 4, 5)))
    q = quat_from_euler(*rng.uniform(-1, 1, (3, 4, 5)))
    v = rng.standard_normal((4, 5, 3))
    pq = quat_multiply(p, q)
    assert pq.shape == (4, 5, 4)
    np.testing.assert_allclose(quat_rotate(pq, v), quat_rotate(p, quat_rotate(q, v)), atol=1e-12)
    np.testing.assert_allclose(quat_to_matrix(pq) @ v[..., None], quat_rotate(pq, v)[..., None], atol=1e-12)
    assert quat_rotate(p[0, 0], v).shape == (4, 5, 3) and quat_rotate(p, v[0, 0]).shape == (4, 5, 3)


def test_tilt_error_ignores_yaw_and_measures_a_tilt(rng):
    q = quat_from_euler(*rng.uniform(-0.5, 0.5, (3, 50)))
    assert np.abs(tilt_rad(quat_multiply(quat_about_z(rng.uniform(-3, 3, 50)), q), q)).max() < 1e-9
    tilted = quat_multiply(quat_from_euler(np.deg2rad(3.0), 0.0, 0.0), q)
    np.testing.assert_allclose(np.rad2deg(tilt_rad(tilted, q)), 3.0, atol=1e-9)


def test_angles_wrap_and_interpolate_the_short_way(rng):
    raw = rng.uniform(-20, 20, 1000)
    a = wrap_angle(raw)
    assert a.min() >= -np.pi and a.max() < np.pi
    # one Python float (the 50 Hz odometry's) wraps as the array does, and stays a float
    for angle in [*raw[:50].tolist(), np.pi, -np.pi, 3 * np.pi, 0.0]:
        assert type(wrap_angle(angle)) is float
        assert wrap_angle(angle) == pytest.approx(float(wrap_angle(np.array([angle]))[0]), abs=1e-12)
    assert wrap_angle(np.pi) == pytest.approx(-np.pi)
    mid = interpolate_angle(np.array([0.0, 1.0]), np.array([np.pi - 0.1, -np.pi + 0.1]), np.array([0.5]))
    assert abs(abs(mid[0]) - np.pi) < 1e-9


def test_slerp_moves_at_constant_rate_and_holds_at_the_ends():
    q = quat_about_z(np.array([0.0, 1.0]))
    out = slerp(np.array([0.0, 2.0]), q, np.array([-1.0, 0.5, 1.0, 3.0]))
    np.testing.assert_allclose(quat_to_euler(out)[:, 2], [0.0, 0.25, 0.5, 1.0], atol=1e-12)


def test_gyro_integration_of_a_constant_rate_matches_the_closed_form():
    rate = np.array([0.0, 0.0, 0.3])
    q = integrate_gyro(np.array([1.0, 0, 0, 0]), np.tile(rate, (1000, 1)), np.full(1000, 0.005))
    np.testing.assert_allclose(quat_to_euler(q[-1])[2], 0.3 * 5.0, atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-12)


def test_planar_rotation_turns_counter_clockwise_and_back():
    from firmware_io.rotations import rotate_planar, rotate_planar_one

    np.testing.assert_allclose(rotate_planar([1.0, 0.0], np.pi / 2), [0.0, 1.0], atol=1e-12)
    v = np.random.default_rng(0).standard_normal((50, 2))
    yaw = np.linspace(-3, 3, 50)
    turned = rotate_planar(v, yaw)
    assert turned.shape == (50, 2)
    np.testing.assert_allclose(rotate_planar(turned, -yaw), v, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(turned, axis=1), np.linalg.norm(v, axis=1))
    # one vector in Python floats, as the 50 Hz odometry turns it
    one = [rotate_planar_one(x, y, a) for (x, y), a in zip(v.tolist(), yaw.tolist())]
    np.testing.assert_allclose(one, turned, atol=1e-12)


def test_the_one_quaternion_forms_agree_with_the_array_forms():
    from edge.tracking.trajectory import body_yaw_rad, body_yaw_rad_one
    from firmware_io.rotations import quat_multiply, quat_multiply_one, quat_rotate, quat_rotate_one, quat_yaw, quat_yaw_one

    rng = np.random.default_rng(5)
    q, p, v = rng.normal(size=(200, 4)) * 3, rng.normal(size=(200, 4)), rng.normal(size=(200, 3))
    unit = q / np.linalg.norm(q, axis=1, keepdims=True)
    np.testing.assert_allclose([quat_yaw_one(*row) for row in unit.tolist()], quat_yaw(unit), atol=1e-12)
    np.testing.assert_allclose([quat_multiply_one(a, b) for a, b in zip(q.tolist(), p.tolist())], quat_multiply(q, p), atol=1e-12)
    np.testing.assert_allclose([quat_rotate_one(a, b) for a, b in zip(q.tolist(), v.tolist())], quat_rotate(q, v), atol=1e-12)
    mount = p[0]
    np.testing.assert_allclose([body_yaw_rad_one(row, tuple(mount)) for row in unit.tolist()], body_yaw_rad(unit, mount), atol=1e-12)
    np.testing.assert_allclose([body_yaw_rad_one(row, None) for row in unit.tolist()], body_yaw_rad(unit, np.array([1.0, 0, 0, 0])),
                               atol=1e-12)
