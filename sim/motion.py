"""A skid-steer robot (AgileX Tracer-Mini class) driving random routes through a floor plan.

The robot is a unicycle in the plane: forward speed v and yaw rate w, each with
acceleration and jerk limits (its motor controllers), commanded by a pure-pursuit path
follower at the control rate. Routes go node to node over the roadmap by shortest path;
at sharp corners it stops and turns in place, at gentle ones it follows a curve; it
cruises at a speed drawn per leg, slows for curvature, stops and waits, and sometimes
spins in place at a goal. Between control ticks the accelerations are constant, so the
motion is known exactly at any finer rate.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from firmware_io.rotations import wrap_angle
from sim.floorplan import FloorPlan


@dataclass(frozen=True)
class RobotSpec:
    """Limits and habits of the robot (SI units)."""

    max_speed_mps: float = 1.5
    # cruise speed bands (slow, medium, fast) and how often each is chosen
    cruise_bands_mps: tuple[tuple[float, float], ...] = ((0.25, 0.6), (0.6, 1.1), (1.1, 1.4))
    cruise_band_weights: tuple[float, ...] = (0.2, 0.4, 0.4)
    cruise_change_s: float = 8.0  # mean time between speed changes within a leg
    max_accel_mps2: float = 1.0
    max_decel_mps2: float = 1.5
    max_jerk_mps3: float = 5.0
    max_yaw_rate_radps: float = 2.0
    turn_in_place_radps: tuple[float, float] = (0.6, 1.6)
    max_yaw_accel_radps2: float = 4.0
    max_yaw_jerk_radps3: float = 40.0
    max_lateral_accel_mps2: float = 0.8
    lookahead_m: float = 0.7
    sharp_turn_rad: float = math.radians(60.0)
    pause_probability: float = 0.3
    pause_s: tuple[float, float] = (1.0, 4.0)
    spin_probability: float = 0.2


@dataclass(frozen=True)
class PlanarMotion:
    """The centre of the robot at the control rate: values at the start of each tick, and
    the constant accelerations that hold until the next tick."""

    rate_hz: float
    x_m: np.ndarray
    y_m: np.ndarray
    yaw_rad: np.ndarray
    speed_mps: np.ndarray
    yaw_rate_radps: np.ndarray
    accel_mps2: np.ndarray
    yaw_accel_radps2: np.ndarray

    def upsample(self, factor: int) -> dict[str, np.ndarray]:
        """The exact motion at ``factor`` times the control rate."""
        dt = 1.0 / self.rate_hz
        tau = np.tile(np.arange(factor) / factor * dt, len(self.x_m))
        rep = lambda a: np.repeat(a, factor)  # noqa: E731
        v = rep(self.speed_mps) + rep(self.accel_mps2) * tau
        w = rep(self.yaw_rate_radps) + rep(self.yaw_accel_radps2) * tau
        yaw = rep(self.yaw_rad) + rep(self.yaw_rate_radps) * tau + 0.5 * rep(self.yaw_accel_radps2) * tau**2
        x, y = _integrate_positions(self.x_m[0], self.y_m[0], v, yaw, dt / factor)
        return {
            "speed_mps": v,
            "yaw_rate_radps": w,
            "yaw_rad": yaw,
            "accel_mps2": rep(self.accel_mps2),
            "yaw_accel_radps2": rep(self.yaw_accel_radps2),
            "x_m": x,
            "y_m": y,
        }


def _integrate_positions(x0: float, y0: float, v: np.ndarray, yaw: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    vx, vy = v * np.cos(yaw), v * np.sin(yaw)
    x = x0 + np.concatenate([[0.0], np.cumsum(0.5 * (vx[1:] + vx[:-1]) * dt)])
    y = y0 + np.concatenate([[0.0], np.cumsum(0.5 * (vy[1:] + vy[:-1]) * dt)])
    return x, y


class _Robot:
    """Integrates the unicycle with rate- and jerk-limited accelerations."""

    def __init__(self, spec: RobotSpec, x: float, y: float, yaw: float, dt: float) -> None:
        self.spec, self.dt = spec, dt
        self.x, self.y, self.yaw = x, y, yaw
        self.v = self.w = self.a = self.alpha = 0.0
        self.log: list[tuple[float, ...]] = []

    def step(self, v_cmd: float, w_cmd: float) -> None:
        s, dt = self.spec, self.dt
        a_des = min(max(3.0 * (v_cmd - self.v), -s.max_decel_mps2), s.max_accel_mps2)
        self.a += min(max(a_des - self.a, -s.max_jerk_mps3 * dt), s.max_jerk_mps3 * dt)
        if self.v + self.a * dt < 0.0:
            self.a = -self.v / dt
        if self.v + self.a * dt > s.max_speed_mps - 1e-3:
            self.a = (s.max_speed_mps - 1e-3 - self.v) / dt
        al_des = min(max(8.0 * (w_cmd - self.w), -s.max_yaw_accel_radps2), s.max_yaw_accel_radps2)
        self.alpha += min(max(al_des - self.alpha, -s.max_yaw_jerk_radps3 * dt), s.max_yaw_jerk_radps3 * dt)
        w_next = self.w + self.alpha * dt
        if abs(w_next) > s.max_yaw_rate_radps:
            self.alpha = (math.copysign(s.max_yaw_rate_radps, w_next) - self.w) / dt
        self.log.append((self.x, self.y, self.yaw, self.v, self.w, self.a, self.alpha))
        # exact over the tick: constant accelerations; position by the midpoint of the arc
        yaw_mid = self.yaw + 0.5 * self.w * dt + 0.125 * self.alpha * dt * dt
        v_mid = self.v + 0.5 * self.a * dt
        self.x += v_mid * math.cos(yaw_mid) * dt
        self.y += v_mid * math.sin(yaw_mid) * dt
        self.yaw += self.w * dt + 0.5 * self.alpha * dt * dt
        self.v += self.a * dt
        self.w += self.alpha * dt

    @property
    def ticks(self) -> int:
        return len(self.log)


def _split_at_sharp_turns(points: list[tuple[float, float]], sharp: float) -> list[list[tuple[float, float]]]:
    pieces, current = [], [points[0]]
    for i in range(1, len(points)):
        current.append(points[i])
        if i < len(points) - 1:
            h0 = math.atan2(points[i][1] - points[i - 1][1], points[i][0] - points[i - 1][0])
            h1 = math.atan2(points[i + 1][1] - points[i][1], points[i + 1][0] - points[i][0])
            if abs(wrap_angle(h1 - h0)) > sharp:
                pieces.append(current)
                current = [points[i]]
    pieces.append(current)
    return [p for p in pieces if len(p) >= 2]


class RouteDriver:
    """Generates the motion for one sequence."""

    def __init__(self, plan: FloorPlan, spec: RobotSpec, rng: np.random.Generator, rate_hz: float = 200.0) -> None:
        self.plan, self.spec, self.rng = plan, spec, rng
        self.dt = 1.0 / rate_hz
        self.rate_hz = rate_hz

    def drive(self, duration_s: float, still_start_s: float = 3.0, still_end_s: float = 2.0) -> PlanarMotion:
        plan, rng = self.plan, self.rng
        nodes = plan.usable_nodes
        node = int(rng.choice(nodes))
        first = int(rng.choice(sorted(plan.edges[node])))
        (x0, y0), (x1, y1) = plan.nodes[node], plan.nodes[first]
        robot = _Robot(self.spec, x0, y0, math.atan2(y1 - y0, x1 - x0), self.dt)
        total = int(round(duration_s * self.rate_hz))
        moving_until = total - int(still_end_s * self.rate_hz)
        self._hold(robot, int(still_start_s * self.rate_hz), moving_until)
        while robot.ticks < moving_until:
            goal = self._pick_goal(node)
            path = plan.shortest_path(node, goal)
            points = [plan.nodes[i] for i in path]
            points[0] = (robot.x, robot.y)
            cruise = self._cruise()
            for piece in _split_at_sharp_turns(points, self.spec.sharp_turn_rad):
                if robot.ticks >= moving_until:
                    break
                heading = math.atan2(piece[1][1] - piece[0][1], piece[1][0] - piece[0][0])
                self._turn_to(robot, heading, moving_until)
                self._follow(robot, piece, cruise, moving_until)
            node = goal
            if rng.random() < self.spec.spin_probability:
                self._turn_to(robot, robot.yaw + float(rng.choice([-1, 1]) * rng.uniform(math.pi / 2, 2 * math.pi)), moving_until)
            if rng.random() < self.spec.pause_probability:
                self._hold(robot, int(rng.uniform(*self.spec.pause_s) * self.rate_hz), moving_until)
        while robot.ticks < total:
            robot.step(0.0, 0.0)
        log = np.array(robot.log[:total])
        return PlanarMotion(self.rate_hz, *(log[:, i].copy() for i in range(7)))

    def _cruise(self) -> float:
        band = self.rng.choice(len(self.spec.cruise_bands_mps), p=self.spec.cruise_band_weights)
        return float(self.rng.uniform(*self.spec.cruise_bands_mps[band]))

    def _pick_goal(self, node: int) -> int:
        x, y = self.plan.nodes[node]
        nodes = self.plan.usable_nodes
        for _ in range(50):
            goal = int(self.rng.choice(nodes))
            gx, gy = self.plan.nodes[goal]
            if math.hypot(gx - x, gy - y) > 6.0:
                return goal
        return goal

    def _hold(self, robot: _Robot, ticks: int, limit: int) -> None:
        for _ in range(min(ticks, max(0, limit - robot.ticks))):
            robot.step(0.0, 0.0)

    def _turn_to(self, robot: _Robot, heading: float, limit: int) -> None:
        """Stop, then rotate in place to ``heading`` (which may be several turns away)."""
        while robot.v > 1e-3 and robot.ticks < limit:
            robot.step(0.0, 0.0)
        rate = float(self.rng.uniform(*self.spec.turn_in_place_radps))
        remaining = heading - robot.yaw
        if abs(remaining) < math.radians(1.0):
            return
        target = robot.yaw + remaining
        while robot.ticks < limit:
            err = target - robot.yaw
            if abs(err) < math.radians(1.0) and abs(robot.w) < 0.05:
                break
            robot.step(0.0, max(-rate, min(rate, 2.5 * err)))

    def _follow(self, robot: _Robot, piece: list[tuple[float, float]], cruise: float, limit: int) -> None:
        s = self.spec
        seg = 0
        while robot.ticks < limit:
            seg, (px, py), remaining = self._project(piece, seg, robot.x, robot.y)
            if remaining < 0.05 and robot.v < 0.05:
                break
            if self.rng.random() < self.dt / s.cruise_change_s:
                cruise = self._cruise()
            look = min(s.lookahead_m, remaining) if remaining > 0.02 else 0.02
            tx, ty, vertex_turn, vertex_dist = self._lookahead(piece, seg, px, py, look)
            alpha = float(wrap_angle(math.atan2(ty - robot.y, tx - robot.x) - robot.yaw))
            dist = max(math.hypot(tx - robot.x, ty - robot.y), 0.05)
            kappa = 2.0 * math.sin(alpha) / dist
            v_cmd = min(cruise, math.sqrt(2.0 * 0.8 * max(remaining - 0.03, 0.0)))
            if vertex_turn > 1e-3:
                v_vertex = math.sqrt(s.max_lateral_accel_mps2 * s.lookahead_m / (2.0 * math.sin(vertex_turn / 2)))
                v_cmd = min(v_cmd, math.sqrt(v_vertex**2 + 2.0 * 0.8 * vertex_dist))
            if abs(kappa) > 1e-6:
                v_cmd = min(v_cmd, math.sqrt(s.max_lateral_accel_mps2 / abs(kappa)))
            if abs(alpha) > math.radians(45):
                v_cmd = min(v_cmd, 0.2)
            w_cmd = max(robot.v, 0.15) * kappa
            robot.step(v_cmd, w_cmd)

    @staticmethod
    def _project(piece, seg: int, x: float, y: float) -> tuple[int, tuple[float, float], float]:
        """Closest point on the piece at or after segment ``seg``; distance left to its end."""
        best = None
        for i in range(seg, min(seg + 2, len(piece) - 1)):
            (ax, ay), (bx, by) = piece[i], piece[i + 1]
            dx, dy = bx - ax, by - ay
            length2 = dx * dx + dy * dy
            t = 0.0 if length2 == 0 else max(0.0, min(1.0, ((x - ax) * dx + (y - ay) * dy) / length2))
            cx, cy = ax + t * dx, ay + t * dy
            d = math.hypot(x - cx, y - cy)
            if best is None or d < best[0] - 1e-9:
                best = (d, i, (cx, cy))
        _, seg, (cx, cy) = best
        remaining = math.hypot(piece[seg + 1][0] - cx, piece[seg + 1][1] - cy)
        for i in range(seg + 1, len(piece) - 1):
            remaining += math.hypot(piece[i + 1][0] - piece[i][0], piece[i + 1][1] - piece[i][1])
        return seg, (cx, cy), remaining

    @staticmethod
    def _lookahead(piece, seg: int, px: float, py: float, distance: float):
        """Point ``distance`` ahead along the piece, and the next vertex's turn and distance."""
        x, y, left = px, py, distance
        vertex_turn, vertex_dist, travelled = 0.0, math.inf, 0.0
        target = None
        for i in range(seg, len(piece) - 1):
            bx, by = piece[i + 1]
            step = math.hypot(bx - x, by - y)
            if target is None and step >= left:
                f = left / step if step > 0 else 0.0
                target = (x + f * (bx - x), y + f * (by - y))
            travelled += step
            if i + 2 < len(piece) and vertex_dist == math.inf:
                h0 = math.atan2(by - piece[i][1], bx - piece[i][0])
                h1 = math.atan2(piece[i + 2][1] - by, piece[i + 2][0] - bx)
                vertex_turn, vertex_dist = abs(wrap_angle(h1 - h0)), travelled
            if target is None:
                left -= step
            x, y = bx, by
            if target is not None and vertex_dist != math.inf:
                break
        if target is None:
            target = piece[-1]
        return target[0], target[1], vertex_turn, vertex_dist
