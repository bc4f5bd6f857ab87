"""The three buildings: floor plans and their magnetic structure.

Building A holds the training, validation and test-seen sequences; Buildings B and C
are only ever driven in test-unseen sequences. They differ in size, layout, orientation
to north and the amount and kind of steel in them. A building is the same whatever the
dataset seed: its structure is seeded by its name.
"""
from __future__ import annotations

import functools
import zlib
from dataclasses import dataclass

import numpy as np

from sim.floorplan import FloorPlan, PlanBuilder, Rect
from sim.magfield import Dipoles, EarthField, FieldMap

ROBOT_RADIUS_M = 0.29  # half-diagonal of the 40 x 40 cm Tracer-Mini: what a turn in place sweeps
ROADMAP_CLEARANCE_M = ROBOT_RADIUS_M + 0.1
SENSOR_HEIGHT_M = 0.2


@dataclass(frozen=True)
class SteelSpec:
    """How much steel a building has, as dipole sources (moments in A m^2)."""

    wall_spacing_m: float
    wall_moment_Am2: float
    floor_spacing_m: float
    floor_moment_Am2: float
    pillar_moment_Am2: float
    door_moment_Am2: float
    machinery: int  # strong sources (lifts, plant rooms)
    machinery_moment_Am2: float


@dataclass(frozen=True)
class Building:
    name: str
    plan: FloorPlan
    field: FieldMap
    gravity_mps2: float
    x_azimuth_deg: float
    floor_waves: tuple[np.ndarray, np.ndarray, np.ndarray]  # wave vectors (1/m), slopes, phases

    def floor_gradient(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Slope of the floor (dh/dx, dh/dy) at plan positions: no floor is quite level."""
        k, slope, phase = self.floor_waves
        waves = np.cos(np.outer(x, k[:, 0]) + np.outer(y, k[:, 1]) + phase) * slope
        direction = k / np.linalg.norm(k, axis=1, keepdims=True)
        return waves @ direction[:, 0], waves @ direction[:, 1]


def _plan_a() -> FloorPlan:
    b = PlanBuilder("A", 56.0, 36.0)
    bottom = b.corridor(4, 6, 52, 6, 2.2)
    top = b.corridor(4, 30, 52, 30, 2.2)
    left = b.corridor(4, 6, 4, 30, 2.2)
    right = b.corridor(52, 6, 52, 30, 2.2)
    b.corridor(28, 6, 28, 12.5, 2.0)
    b.corridor(28, 23.5, 28, 30, 2.0)
    b.hall(Rect(14, 12, 42, 24), pillar_spacing=6.0)
    for x in (5, 13, 21, 29, 37, 44.5):
        b.room(Rect(x, 0.5, x + 7.3, 4.7), bottom, door_at=x + 3.6)
        b.room(Rect(x, 31.3, x + 7.3, 35.5), top, door_at=x + 3.6)
    b.room(Rect(5.3, 8.0, 12.6, 16.0), left, door_at=12.0)
    b.room(Rect(5.3, 18.0, 12.6, 28.0), left, door_at=23.0)
    b.room(Rect(43.4, 8.0, 50.7, 16.0), right, door_at=12.0)
    b.room(Rect(43.4, 18.0, 50.7, 28.0), right, door_at=23.0)
    b.room(Rect(15.0, 7.3, 26.5, 11.6), bottom, door_at=20.0)
    b.room(Rect(29.5, 7.3, 41.0, 11.6), bottom, door_at=35.0)
    b.room(Rect(15.0, 24.4, 26.5, 28.7), top, door_at=20.0)
    b.room(Rect(29.5, 24.4, 41.0, 28.7), top, door_at=35.0)
    return b.build(ROADMAP_CLEARANCE_M)


def _plan_b() -> FloorPlan:
    b = PlanBuilder("B", 80.0, 50.0)
    main = b.corridor(4, 8, 76, 8, 2.0)
    wing = b.corridor(8, 8, 8, 46, 2.0)
    inner = b.corridor(8, 30, 50, 30, 1.8)
    b.corridor(50, 8, 50, 30, 1.8)
    b.hall(Rect(10.5, 8.8, 24.0, 22.0), pillar_spacing=4.5)
    for x in range(26, 71, 7):
        b.room(Rect(x, 1.0, x + 6.0, 6.8), main, door_at=x + 3.0)
        if x < 44 or x > 52:
            b.room(Rect(x, 9.2, x + 6.0, 16.0), main, door_at=x + 3.0)
    for y in (32, 39):
        b.room(Rect(1.0, y, 6.8, y + 6.0), wing, door_at=y + 3.0)
        b.room(Rect(9.2, y, 16.0, y + 6.0), wing, door_at=y + 3.0)
    for x in range(18, 45, 7):
        b.room(Rect(x, 31.1, x + 6.0, 37.0), inner, door_at=x + 3.0)
    return b.build(ROADMAP_CLEARANCE_M)


def _plan_c() -> FloorPlan:
    b = PlanBuilder("C", 50.0, 50.0)
    south = b.corridor(8, 10, 42, 10, 3.0)
    north = b.corridor(8, 38, 42, 38, 3.0)
    west = b.corridor(10, 10, 10, 38, 3.0)
    b.corridor(40, 10, 40, 38, 3.0)
    b.corridor(25, 10, 25, 13.5, 3.0)
    b.corridor(25, 34.5, 25, 38, 3.0)
    b.corridor(10, 24, 13.5, 24, 3.0)
    b.corridor(36.5, 24, 40, 24, 3.0)
    b.corridor(40, 24, 49, 24, 2.0)
    b.hall(Rect(13.0, 13.0, 37.0, 35.0), pillar_spacing=6.0)
    for x in range(9, 36, 7):
        b.room(Rect(x, 1.0, x + 6.0, 8.3), south, door_at=x + 3.0)
        b.room(Rect(x, 39.7, x + 6.0, 48.0), north, door_at=x + 3.0)
    for y in (12, 26):
        b.room(Rect(1.0, y, 8.3, y + 6.0), west, door_at=y + 3.0)
    return b.build(ROADMAP_CLEARANCE_M)


_SPECS = {
    "A": dict(
        plan=_plan_a, gravity=9.7876, azimuth=23.0,
        steel=SteelSpec(1.2, 8.0, 1.5, 2.5, 25.0, 6.0, 2, 300.0),
    ),
    "B": dict(
        plan=_plan_b, gravity=9.7877, azimuth=-61.0,
        steel=SteelSpec(1.0, 10.0, 1.2, 3.5, 35.0, 8.0, 4, 500.0),
    ),
    "C": dict(
        plan=_plan_c, gravity=9.7875, azimuth=131.0,
        steel=SteelSpec(1.6, 6.0, 2.0, 2.0, 45.0, 5.0, 1, 800.0),
    ),
}
BUILDINGS = tuple(_SPECS)


def _moments(rng: np.random.Generator, n: int, scale: float, earth_dir: np.ndarray) -> np.ndarray:
    """Induced (along the Earth's field) plus remanent (random) magnetisation."""
    induced = earth_dir[None, :] * rng.uniform(0.3, 1.0, (n, 1))
    remanent = rng.normal(0.0, 0.7, (n, 3))
    return scale * (induced + remanent)


def _steel(plan: FloorPlan, steel: SteelSpec, earth_uT: np.ndarray, rng: np.random.Generator) -> Dipoles:
    earth_dir = earth_uT / np.linalg.norm(earth_uT)
    positions, moments = [], []

    walls = plan.wall_cells()
    keep = rng.random(len(walls)) < (0.05 / steel.wall_spacing_m)  # one source per spacing of wall
    wall_xy = walls[keep]
    positions.append(np.column_stack([wall_xy, rng.uniform(-0.1, 1.5, len(wall_xy))]))
    moments.append(_moments(rng, len(wall_xy), steel.wall_moment_Am2, earth_dir))

    fx = np.arange(steel.floor_spacing_m / 2, plan.width_m, steel.floor_spacing_m)
    fy = np.arange(steel.floor_spacing_m / 2, plan.height_m, steel.floor_spacing_m)
    gx, gy = np.meshgrid(fx, fy)
    jitter = rng.uniform(-0.3, 0.3, (gx.size, 2)) * steel.floor_spacing_m
    floor_xy = np.column_stack([gx.ravel(), gy.ravel()]) + jitter
    positions.append(np.column_stack([floor_xy, np.full(len(floor_xy), -0.25)]))
    moments.append(_moments(rng, len(floor_xy), steel.floor_moment_Am2, earth_dir))

    for pillar in plan.pillars:
        cx, cy = pillar.centre
        for z in (0.0, 1.0, 2.0, 3.0):
            positions.append(np.array([[cx, cy, z]]))
            moments.append(_moments(rng, 1, steel.pillar_moment_Am2, earth_dir))

    for door in plan.doors:
        cx, cy = door.centre
        wide_x = (door.x1 - door.x0) > (door.y1 - door.y0)
        jambs = ((door.x0, cy), (door.x1, cy)) if wide_x else ((cx, door.y0), (cx, door.y1))
        for jx, jy in jambs:
            positions.append(np.array([[jx, jy, 1.0]]))
            moments.append(_moments(rng, 1, steel.door_moment_Am2, earth_dir))

    if steel.machinery:
        pick = rng.choice(len(walls), steel.machinery, replace=False)
        positions.append(np.column_stack([walls[pick], rng.uniform(0.0, 2.0, steel.machinery)]))
        moments.append(_moments(rng, steel.machinery, steel.machinery_moment_Am2, earth_dir))
    return Dipoles(np.concatenate(positions), np.concatenate(moments))


@functools.lru_cache(maxsize=None)
def get_building(name: str) -> Building:
    if name not in _SPECS:
        raise ValueError(f"unknown building {name!r}; known: {', '.join(BUILDINGS)}")
    spec = _SPECS[name]
    rng = np.random.default_rng(zlib.crc32(f"building-{name}".encode()))
    plan = spec["plan"]()
    earth = EarthField().in_building_frame(spec["azimuth"])
    dipoles = _steel(plan, spec["steel"], earth, rng)
    # The sensor never leaves free space (it rides inside the robot's footprint).
    field = FieldMap(
        earth, dipoles, plan.width_m, plan.height_m, SENSOR_HEIGHT_M,
        where=lambda x, y: plan.footprint_free(x, y, 0.15),
    )
    waves = 6
    k = rng.normal(0.0, 2 * np.pi / 15.0, (waves, 2))  # floor undulation over ~15 m
    slope = np.full(waves, np.tan(np.deg2rad(0.1)))
    phase = rng.uniform(0, 2 * np.pi, waves)
    return Building(name, plan, field, spec["gravity"], spec["azimuth"], (k, slope, phase))
