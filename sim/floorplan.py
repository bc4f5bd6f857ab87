"""Floor plans: free space, walls, and the roadmap a robot drives on.

A floor plan is built from axis-aligned pieces in the building frame (x right, y up on
the plan, metres): corridors (a centreline and a width), rooms (joined to a corridor by a
door), and open halls with a grid of pillars. From the pieces come a raster of free
space at 5 cm, the wall cells (free space's boundary, where the structure is), and a
roadmap graph whose edges all keep the robot's footprint clear of walls and pillars.
"""
from __future__ import annotations

import heapq
import math
from dataclasses import dataclass, field

import numpy as np

RASTER_M = 0.05


@dataclass(frozen=True)
class Rect:
    x0: float
    y0: float
    x1: float
    y1: float

    @property
    def centre(self) -> tuple[float, float]:
        return (0.5 * (self.x0 + self.x1), 0.5 * (self.y0 + self.y1))

    def contains(self, x: float, y: float, margin: float = 0.0) -> bool:
        return self.x0 + margin <= x <= self.x1 - margin and self.y0 + margin <= y <= self.y1 - margin


@dataclass
class FloorPlan:
    """Free space, obstacles and the roadmap of one floor."""

    name: str
    width_m: float
    height_m: float
    free: list[Rect] = field(default_factory=list)
    pillars: list[Rect] = field(default_factory=list)
    doors: list[Rect] = field(default_factory=list)
    nodes: list[tuple[float, float]] = field(default_factory=list)
    edges: dict[int, set[int]] = field(default_factory=dict)
    kinds: list[str] = field(default_factory=list)  # per node: corridor, room, door, hall

    def __post_init__(self) -> None:
        self._occupancy: np.ndarray | None = None

    # -- construction -------------------------------------------------------------------
    def add_node(self, x: float, y: float, kind: str) -> int:
        for i, (nx, ny) in enumerate(self.nodes):
            if abs(nx - x) < 1e-6 and abs(ny - y) < 1e-6:
                return i
        self.nodes.append((x, y))
        self.kinds.append(kind)
        self.edges[len(self.nodes) - 1] = set()
        return len(self.nodes) - 1

    def connect(self, a: int, b: int) -> None:
        if a != b:
            self.edges[a].add(b)
            self.edges[b].add(a)

    # -- geometry -----------------------------------------------------------------------
    @property
    def occupancy(self) -> np.ndarray:
        """Boolean raster, True where free, indexed [iy, ix] at ``RASTER_M``."""
        if self._occupancy is None:
            nx = int(math.ceil(self.width_m / RASTER_M))
            ny = int(math.ceil(self.height_m / RASTER_M))
            grid = np.zeros((ny, nx), dtype=bool)
            xs = (np.arange(nx) + 0.5) * RASTER_M
            ys = (np.arange(ny) + 0.5) * RASTER_M
            for rect in self.free + self.doors:
                grid[np.ix_((ys >= rect.y0) & (ys <= rect.y1), (xs >= rect.x0) & (xs <= rect.x1))] = True
            for rect in self.pillars:
                grid[np.ix_((ys >= rect.y0) & (ys <= rect.y1), (xs >= rect.x0) & (xs <= rect.x1))] = False
            self._occupancy = grid
        return self._occupancy

    def is_free(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        grid = self.occupancy
        ix = np.floor(np.asarray(x) / RASTER_M).astype(np.int64)
        iy = np.floor(np.asarray(y) / RASTER_M).astype(np.int64)
        inside = (ix >= 0) & (iy >= 0) & (ix < grid.shape[1]) & (iy < grid.shape[0])
        out = np.zeros(ix.shape, dtype=bool)
        out[inside] = grid[iy[inside], ix[inside]]
        return out

    def footprint_free(self, x: np.ndarray, y: np.ndarray, radius_m: float) -> np.ndarray:
        """True where a disc of ``radius_m`` around each point lies in free space."""
        x = np.asarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        ok = self.is_free(x, y)
        for r in (0.5 * radius_m, radius_m):
            for a in np.linspace(0, 2 * np.pi, 16, endpoint=False):
                ok &= self.is_free(x + r * np.cos(a), y + r * np.sin(a))
        return ok

    def wall_cells(self) -> np.ndarray:
        """Centres (K, 2) of occupied cells touching free space: walls and pillar faces."""
        grid = self.occupancy
        solid = ~grid
        edge = np.zeros_like(solid)
        edge[1:, :] |= grid[:-1, :]
        edge[:-1, :] |= grid[1:, :]
        edge[:, 1:] |= grid[:, :-1]
        edge[:, :-1] |= grid[:, 1:]
        iy, ix = np.nonzero(solid & edge)
        return np.column_stack([(ix + 0.5) * RASTER_M, (iy + 0.5) * RASTER_M])

    # -- roadmap ------------------------------------------------------------------------
    def prune(self, clearance_m: float) -> None:
        """Drop edges whose footprint would touch structure; keep the largest component."""
        for a in list(self.edges):
            for b in list(self.edges[a]):
                if b > a and not self.edge_clear(a, b, clearance_m):
                    self.edges[a].discard(b)
                    self.edges[b].discard(a)
        component = self._largest_component()
        for node in list(self.edges):
            if node not in component:
                for other in self.edges.pop(node):
                    self.edges.get(other, set()).discard(node)

    def edge_clear(self, a: int, b: int, clearance_m: float) -> bool:
        (xa, ya), (xb, yb) = self.nodes[a], self.nodes[b]
        steps = max(2, int(math.hypot(xb - xa, yb - ya) / 0.05) + 1)
        s = np.linspace(0.0, 1.0, steps)
        return bool(self.footprint_free(xa + s * (xb - xa), ya + s * (yb - ya), clearance_m).all())

    def _largest_component(self) -> set[int]:
        seen: set[int] = set()
        best: set[int] = set()
        for start in self.edges:
            if start in seen:
                continue
            stack, comp = [start], {start}
            while stack:
                for nxt in self.edges[stack.pop()]:
                    if nxt not in comp:
                        comp.add(nxt)
                        stack.append(nxt)
            seen |= comp
            if len(comp) > len(best):
                best = comp
        return best

    @property
    def usable_nodes(self) -> list[int]:
        return sorted(self.edges)

    def shortest_path(self, a: int, b: int) -> list[int]:
        """Dijkstra over the roadmap; the node sequence from a to b."""
        dist = {a: 0.0}
        prev: dict[int, int] = {}
        queue = [(0.0, a)]
        while queue:
            d, node = heapq.heappop(queue)
            if node == b:
                break
            if d > dist[node]:
                continue
            x0, y0 = self.nodes[node]
            for nxt in self.edges[node]:
                x1, y1 = self.nodes[nxt]
                nd = d + math.hypot(x1 - x0, y1 - y0)
                if nd < dist.get(nxt, math.inf):
                    dist[nxt] = nd
                    prev[nxt] = node
                    heapq.heappush(queue, (nd, nxt))
        if b not in dist:
            raise ValueError(f"{self.name}: no path from node {a} to node {b}")
        path = [b]
        while path[-1] != a:
            path.append(prev[path[-1]])
        return path[::-1]


class PlanBuilder:
    """Composes a floor plan from corridors, rooms and halls, wiring up the roadmap."""

    def __init__(self, name: str, width_m: float, height_m: float) -> None:
        self.plan = FloorPlan(name=name, width_m=width_m, height_m=height_m)
        self._corridors: list[tuple[tuple[float, float], tuple[float, float], float]] = []
        self._extra_corridor_points: dict[int, list[tuple[float, float]]] = {}

    def corridor(self, x0: float, y0: float, x1: float, y1: float, width: float) -> int:
        if x0 != x1 and y0 != y1:
            raise ValueError("corridors are axis-aligned")
        half = width / 2
        self.plan.free.append(Rect(min(x0, x1) - half, min(y0, y1) - half, max(x0, x1) + half, max(y0, y1) + half))
        self._corridors.append(((x0, y0), (x1, y1), width))
        self._extra_corridor_points[len(self._corridors) - 1] = []
        return len(self._corridors) - 1

    def room(self, rect: Rect, corridor: int, door_at: float, door_width: float = 1.0) -> None:
        """A room beside ``corridor``; the door sits at coordinate ``door_at`` along it."""
        (cx0, cy0), (cx1, cy1), width = self._corridors[corridor]
        self.plan.free.append(rect)
        horizontal = cy0 == cy1
        hw = door_width / 2
        if horizontal:
            corridor_edge = cy0 + width / 2 if rect.y0 >= cy0 else cy0 - width / 2
            wall = rect.y0 if rect.y0 >= cy0 else rect.y1
            door = Rect(door_at - hw, min(corridor_edge, wall), door_at + hw, max(corridor_edge, wall))
            outside = (door_at, cy0)
            inward = 1.0 if rect.y0 >= cy0 else -1.0
            inside = (door_at, wall + inward * 0.8)
        else:
            corridor_edge = cx0 + width / 2 if rect.x0 >= cx0 else cx0 - width / 2
            wall = rect.x0 if rect.x0 >= cx0 else rect.x1
            door = Rect(min(corridor_edge, wall), door_at - hw, max(corridor_edge, wall), door_at + hw)
            outside = (cx0, door_at)
            inward = 1.0 if rect.x0 >= cx0 else -1.0
            inside = (wall + inward * 0.8, door_at)
        self.plan.doors.append(door)
        self._extra_corridor_points[corridor].append(outside)
        plan = self.plan
        a = plan.add_node(*outside, "corridor")
        b = plan.add_node(*inside, "door")
        plan.connect(a, b)
        for node in self._lattice(rect, spacing=2.0, margin=0.75, kind="room"):
            if math.hypot(plan.nodes[node][0] - inside[0], plan.nodes[node][1] - inside[1]) < 2.6:
                plan.connect(b, node)

    def hall(self, rect: Rect, pillar_spacing: float, pillar_size: float = 0.6) -> None:
        """An open hall with a pillar grid; joins any corridor it overlaps."""
        self.plan.free.append(rect)
        px = np.arange(rect.x0 + pillar_spacing, rect.x1 - pillar_spacing / 2, pillar_spacing)
        py = np.arange(rect.y0 + pillar_spacing, rect.y1 - pillar_spacing / 2, pillar_spacing)
        h = pillar_size / 2
        for x in px:
            for y in py:
                self.plan.pillars.append(Rect(x - h, y - h, x + h, y + h))
        self._lattice(rect, spacing=pillar_spacing / 2, margin=1.0, kind="hall", diagonals=True, offset=0.0)

    def _lattice(self, rect: Rect, spacing: float, margin: float, kind: str, diagonals: bool = False, offset: float | None = None) -> list[int]:
        plan = self.plan
        xs = self._axis(rect.x0 + margin, rect.x1 - margin, spacing)
        ys = self._axis(rect.y0 + margin, rect.y1 - margin, spacing)
        ids = {}
        for i, x in enumerate(xs):
            for j, y in enumerate(ys):
                if not any(p.contains(x, y, -0.6) for p in plan.pillars):
                    ids[i, j] = plan.add_node(float(x), float(y), kind)
        for (i, j), node in ids.items():
            for di, dj in ((1, 0), (0, 1)) + (((1, 1), (1, -1)) if diagonals else ()):
                if (i + di, j + dj) in ids:
                    plan.connect(node, ids[i + di, j + dj])
        return list(ids.values())

    @staticmethod
    def _axis(lo: float, hi: float, spacing: float) -> np.ndarray:
        if hi <= lo:
            return np.array([(lo + hi) / 2])
        count = max(1, int(round((hi - lo) / spacing)) + 1)
        return np.linspace(lo, hi, count)

    def build(self, clearance_m: float) -> FloorPlan:
        """Wire corridor centrelines (split at junctions, doors and halls) and prune."""
        plan = self.plan
        hall_nodes = [i for i, k in enumerate(plan.kinds) if k == "hall"]
        for index, ((x0, y0), (x1, y1), _) in enumerate(self._corridors):
            horizontal = y0 == y1
            length = abs(x1 - x0) + abs(y1 - y0)
            stops = {0.0, length}
            stops |= set(np.linspace(0.0, length, max(2, int(length / 3.0) + 1)).tolist())
            for (ox0, oy0), (ox1, oy1), _ in self._corridors:
                # junctions with perpendicular corridors
                if horizontal and ox0 == ox1 and min(oy0, oy1) <= y0 <= max(oy0, oy1) and min(x0, x1) <= ox0 <= max(x0, x1):
                    stops.add(abs(ox0 - x0))
                if not horizontal and oy0 == oy1 and min(ox0, ox1) <= x0 <= max(ox0, ox1) and min(y0, y1) <= oy0 <= max(y0, y1):
                    stops.add(abs(oy0 - y0))
            for px, py in self._extra_corridor_points[index]:
                stops.add(abs(px - x0) if horizontal else abs(py - y0))
            ordered = sorted(stops)
            sign = 1.0 if (x1 - x0 if horizontal else y1 - y0) >= 0 else -1.0
            ids = [
                plan.add_node(x0 + sign * s if horizontal else x0, y0 if horizontal else y0 + sign * s, "corridor")
                for s in ordered
            ]
            for a, b in zip(ids, ids[1:]):
                plan.connect(a, b)
            # corridor nodes near a hall lattice join it
            for node in ids:
                nx, ny = plan.nodes[node]
                for h in hall_nodes:
                    hx, hy = plan.nodes[h]
                    if math.hypot(hx - nx, hy - ny) < 3.5:
                        plan.connect(node, h)
        plan.prune(clearance_m)
        return plan
