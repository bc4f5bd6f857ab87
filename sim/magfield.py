"""The indoor magnetic field: the Earth's field plus the building's ferromagnetic structure.

Steel in a building (rebar in walls and floor slabs, pillars, door frames, machinery)
is magnetised partly by the Earth's field and partly by remanence. Far from a piece of
steel its field is that of a magnetic dipole, B = (mu0 / 4 pi) (3 (m.u) u - m) / r^3,
so the distortion is strong near walls, pillars and doors and smooth over tens of
centimetres to metres. Fields are in uT, moments in A m^2, positions in m, all in the
building frame (x, y on the plan, z up from the floor).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

MU0_OVER_4PI_UT = 0.1  # 1e-7 T m / A, expressed in uT for moments in A m^2 and r in m


@dataclass(frozen=True)
class EarthField:
    """The geomagnetic field where the buildings stand (defaults: Hong Kong, IGRF-class values)."""

    total_uT: float = 45.0
    inclination_deg: float = 32.0  # positive: field points down, northern hemisphere
    declination_deg: float = -3.0  # magnetic north east of true north

    def in_building_frame(self, x_azimuth_deg: float) -> np.ndarray:
        """The field in a frame whose x axis points ``x_azimuth_deg`` clockwise from true north."""
        h = self.total_uT * math.cos(math.radians(self.inclination_deg))
        down = self.total_uT * math.sin(math.radians(self.inclination_deg))
        east = h * math.sin(math.radians(self.declination_deg))
        north = h * math.cos(math.radians(self.declination_deg))
        # ENU -> building: rotate about z so that x points at the given azimuth.
        theta = math.radians(90.0 - x_azimuth_deg)  # azimuth (clockwise from N) -> angle from E
        c, s = math.cos(theta), math.sin(theta)
        return np.array([c * east + s * north, -s * east + c * north, -down])


@dataclass(frozen=True)
class Dipoles:
    pos_m: np.ndarray  # (M, 3)
    moment_Am2: np.ndarray  # (M, 3)

    def field_uT(self, points_m: np.ndarray, chunk: int = 4096) -> np.ndarray:
        """Field of all dipoles at (N, 3) points (float32 arithmetic, float64 result)."""
        out = np.zeros((len(points_m), 3))
        if len(self.pos_m) == 0:
            return out
        src = self.pos_m.astype(np.float32)
        m = self.moment_Am2.astype(np.float32)
        for start in range(0, len(points_m), chunk):
            p = points_m[start : start + chunk].astype(np.float32)
            rx = p[:, 0:1] - src[None, :, 0]  # (n, K)
            ry = p[:, 1:2] - src[None, :, 1]
            rz = p[:, 2:3] - src[None, :, 2]
            r2 = np.maximum(rx * rx + ry * ry + rz * rz, np.float32(0.05**2))
            inv_r = 1.0 / np.sqrt(r2)
            inv_r3 = inv_r * inv_r * inv_r
            mu = (rx * m[:, 0] + ry * m[:, 1] + rz * m[:, 2]) * (inv_r * inv_r)  # (m.r) / r^2
            k = np.float32(MU0_OVER_4PI_UT) * inv_r3
            out[start : start + chunk, 0] = (k * (3.0 * mu * rx - m[:, 0])).sum(axis=1)
            out[start : start + chunk, 1] = (k * (3.0 * mu * ry - m[:, 1])).sum(axis=1)
            out[start : start + chunk, 2] = (k * (3.0 * mu * rz - m[:, 2])).sum(axis=1)
        return out


class FieldMap:
    """The total field on a horizontal grid at the sensor's height, bilinearly interpolated.

    The grid (10 cm) resolves the field at the robot: its sensor stays at least ~0.3 m
    from any wall, where the field changes over ~0.3 m and more.
    """

    def __init__(
        self,
        earth_uT: np.ndarray,
        dipoles: Dipoles,
        width_m: float,
        height_m: float,
        sensor_height_m: float,
        resolution_m: float = 0.1,
        near_cutoff_m: float = 4.0,
        strong_moment_Am2: float = 60.0,
        where: np.ndarray | None = None,
    ) -> None:
        self.resolution_m = resolution_m
        self.xs = np.arange(0.0, width_m + resolution_m, resolution_m)
        self.ys = np.arange(0.0, height_m + resolution_m, resolution_m)
        gx, gy = np.meshgrid(self.xs, self.ys)  # (ny, nx)
        needed = np.ones(gx.size, dtype=bool) if where is None else where(gx.ravel(), gy.ravel())
        points = np.column_stack([gx.ravel(), gy.ravel(), np.full(gx.size, sensor_height_m)])[needed]
        strength = np.linalg.norm(dipoles.moment_Am2, axis=1)
        strong = strength >= strong_moment_Am2
        field = np.tile(earth_uT, (len(points), 1))
        field += Dipoles(dipoles.pos_m[strong], dipoles.moment_Am2[strong]).field_uT(points)
        weak = Dipoles(dipoles.pos_m[~strong], dipoles.moment_Am2[~strong])
        tile = 4.0
        for tx in np.arange(0.0, width_m + resolution_m, tile):
            for ty in np.arange(0.0, height_m + resolution_m, tile):
                inside = (points[:, 0] >= tx) & (points[:, 0] < tx + tile) & (points[:, 1] >= ty) & (points[:, 1] < ty + tile)
                if not inside.any():
                    continue
                cx, cy = tx + tile / 2, ty + tile / 2
                near = (np.abs(weak.pos_m[:, 0] - cx) < tile / 2 + near_cutoff_m) & (
                    np.abs(weak.pos_m[:, 1] - cy) < tile / 2 + near_cutoff_m
                )
                field[inside] += Dipoles(weak.pos_m[near], weak.moment_Am2[near]).field_uT(points[inside])
        grid = np.tile(earth_uT, (gx.size, 1))
        grid[needed] = field
        self.grid_uT = grid.reshape(len(self.ys), len(self.xs), 3)

    def __call__(self, x_m: np.ndarray, y_m: np.ndarray) -> np.ndarray:
        """Field (N, 3) uT at plan positions, building frame. Only valid where the grid was
        computed (``where``); elsewhere it is the Earth's field alone."""
        fx = np.clip(np.asarray(x_m) / self.resolution_m, 0, len(self.xs) - 1.000001)
        fy = np.clip(np.asarray(y_m) / self.resolution_m, 0, len(self.ys) - 1.000001)
        ix, iy = np.floor(fx).astype(int), np.floor(fy).astype(int)
        wx, wy = (fx - ix)[:, None], (fy - iy)[:, None]
        g = self.grid_uT
        return (
            g[iy, ix] * (1 - wx) * (1 - wy)
            + g[iy, ix + 1] * wx * (1 - wy)
            + g[iy + 1, ix] * (1 - wx) * wy
            + g[iy + 1, ix + 1] * wx * wy
        )
