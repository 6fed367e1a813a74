"""Procedural road networks: multi-lane straight and curved roads and four-way intersections.

A ``RoadMap`` holds what the scorer and the renderer need, as plain arrays: lane centrelines and
polygons, drivable-area polygons (roadblocks, intersection boxes and their corner fillets),
intersection polygons, lane markings, and the ego's route (centreline polyline and on-route lane
ids). Roads are built in a map frame and then moved into the ego frame at t = 0 with
``RoadMap.transformed``; shapely geometries are built lazily in that frame.

Traffic drives on the right. A road is a reference polyline with ``n_forward`` lanes on its right
(driving along it) and ``n_backward`` lanes on its left (driving against it).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from functools import cached_property

import numpy as np
import shapely
from scipy.spatial import cKDTree
from shapely.geometry import LineString, Polygon

from model.data.geometry import (
    cubic_bezier,
    curve_from_curvature,
    offset_polyline,
    resample_polyline,
    to_local,
)

LANE_SPACING_M = 0.5  # resampling step of centrelines
CONNECTOR_PULL = 0.6  # Bezier control points this far towards the tangents' crossing (0.55: ~circular)


@dataclass(frozen=True)
class Lane:
    """A lane (or lane connector): centreline (P, 2) in driving direction, width, on-route flag."""

    lane_id: str
    centerline: np.ndarray
    width: float
    on_route: bool = False

    def outline(self) -> np.ndarray:
        """(2P, 2) polygon: right boundary forward, then left boundary backward."""
        right = offset_polyline(self.centerline, -self.width / 2)
        left = offset_polyline(self.centerline, self.width / 2)
        return np.concatenate([right, left[::-1]])


@dataclass(frozen=True)
class Marking:
    """A painted line: polyline (P, 2), ``"white"`` or ``"yellow"``, dashed or solid."""

    points: np.ndarray
    color: str
    dashed: bool


@dataclass(frozen=True)
class RoadMap:
    """Lanes, drivable area, intersections, markings and the ego route, all in one frame."""

    lanes: tuple[Lane, ...]
    drivable_polygons: tuple[np.ndarray, ...]
    intersection_polygons: tuple[np.ndarray, ...]
    markings: tuple[Marking, ...]
    route: np.ndarray  # (P, 2) route centreline, driving direction
    kind: str = "straight"
    extra: dict = field(default_factory=dict)

    def transformed(self, pose: np.ndarray) -> RoadMap:
        """This map expressed in the frame of ``pose`` (x, y, heading)."""

        def move(points: np.ndarray) -> np.ndarray:
            return to_local(points, pose)

        return replace(
            self,
            lanes=tuple(replace(lane, centerline=move(lane.centerline)) for lane in self.lanes),
            drivable_polygons=tuple(move(p) for p in self.drivable_polygons),
            intersection_polygons=tuple(move(p) for p in self.intersection_polygons),
            markings=tuple(replace(m, points=move(m.points)) for m in self.markings),
            route=move(self.route),
        )

    def __getstate__(self) -> dict:
        """Pickle without the cached shapely geometries (half the size; rebuilt on demand)."""
        return {k: v for k, v in self.__dict__.items() if k not in _CACHED_GEOMETRIES}

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)

    # ---- shapely geometries (prepared, for vectorised point-in-polygon tests)
    @cached_property
    def drivable_area(self):
        area = shapely.union_all([Polygon(p).buffer(0) for p in self.drivable_polygons])
        shapely.prepare(area)
        return area

    @cached_property
    def lane_polygons(self) -> list:
        polygons = [Polygon(lane.outline()).buffer(0) for lane in self.lanes]
        for polygon in polygons:
            shapely.prepare(polygon)
        return polygons

    @cached_property
    def route_area(self):
        on_route = [p for p, lane in zip(self.lane_polygons, self.lanes, strict=True) if lane.on_route]
        area = shapely.union_all(on_route)
        shapely.prepare(area)
        return area

    @cached_property
    def intersection_area(self):
        if not self.intersection_polygons:
            return None
        area = shapely.union_all([Polygon(p).buffer(0) for p in self.intersection_polygons])
        shapely.prepare(area)
        return area

    @cached_property
    def route_direction_area(self):
        """Lanes of the route's roadblocks: every lane of a road direction (or connector) the route uses.

        Lane ids name their road and direction (``main_f0``, ``cross_b1``, ``conn_left``); the
        groups are the ids without their trailing lane number. Centres outside this area (and outside
        intersections) are on oncoming lanes for NAVSIM v2's driving-direction compliance.
        """
        groups = {lane.lane_id.rstrip("0123456789") for lane in self.lanes if lane.on_route}
        polygons = [
            p
            for p, lane in zip(self.lane_polygons, self.lanes, strict=True)
            if lane.lane_id.rstrip("0123456789") in groups
        ]
        area = shapely.union_all(polygons)
        shapely.prepare(area)
        return area

    @cached_property
    def route_line(self) -> LineString:
        return LineString(self.route)

    @cached_property
    def _route_tree(self) -> cKDTree:
        return cKDTree(self.route)

    def route_progress(self, points: np.ndarray) -> np.ndarray:
        """Arc length along the route of each (K, 2) point's nearest route point (shapely's
        ``line_locate_point``), found among the two segments next to the nearest vertex."""
        points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        route = self.route
        cumulative = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(route, axis=0).T))])
        _, nearest = self._route_tree.query(points)
        best_s, best_d = np.zeros(len(points)), np.full(len(points), np.inf)
        for offset in (-1, 0):
            start = np.clip(nearest + offset, 0, len(route) - 2)
            a, b = route[start], route[start + 1]
            seg = b - a
            length2 = np.maximum((seg**2).sum(-1), 1e-12)
            u = np.clip(((points - a) * seg).sum(-1) / length2, 0.0, 1.0)
            foot = a + u[:, None] * seg
            d = ((points - foot) ** 2).sum(-1)
            better = d < best_d
            best_d = np.where(better, d, best_d)
            best_s = np.where(better, cumulative[start] + u * np.sqrt(length2), best_s)
        return best_s

    def route_distance(self, points: np.ndarray) -> np.ndarray:
        """Distance (m) of each (K, 2) point to the route centreline polyline."""
        points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        route = self.route
        _, nearest = self._route_tree.query(points)
        best = np.full(len(points), np.inf)
        for offset in (-1, 0):
            start = np.clip(nearest + offset, 0, len(route) - 2)
            a, seg = route[start], route[start + 1] - route[start]
            u = np.clip(((points - a) * seg).sum(-1) / np.maximum((seg**2).sum(-1), 1e-12), 0.0, 1.0)
            best = np.minimum(best, np.hypot(*(points - a - u[:, None] * seg).T))
        return best


_CACHED_GEOMETRIES = (
    "drivable_area",
    "lane_polygons",
    "route_area",
    "route_direction_area",
    "intersection_area",
    "route_line",
    "_route_tree",
)

# ---------------------------------------------------------------------------------------------
# Roads


@dataclass(frozen=True)
class Road:
    """A reference polyline with lanes on both sides (see module docstring)."""

    name: str
    reference: np.ndarray
    n_forward: int
    n_backward: int
    lane_width: float

    def forward_lane(self, index: int) -> np.ndarray:
        """Centreline of forward lane ``index`` (0 = next to the centre line)."""
        return offset_polyline(self.reference, -(index + 0.5) * self.lane_width)

    def backward_lane(self, index: int) -> np.ndarray:
        """Centreline of backward lane ``index``, in its own driving direction."""
        return offset_polyline(self.reference, (index + 0.5) * self.lane_width)[::-1].copy()

    def lanes(self) -> list[Lane]:
        lanes = [
            Lane(f"{self.name}_f{i}", self.forward_lane(i), self.lane_width) for i in range(self.n_forward)
        ]
        lanes += [
            Lane(f"{self.name}_b{j}", self.backward_lane(j), self.lane_width) for j in range(self.n_backward)
        ]
        return lanes

    def polygon(self) -> np.ndarray:
        right = offset_polyline(self.reference, -self.n_forward * self.lane_width)
        left = offset_polyline(self.reference, self.n_backward * self.lane_width)
        return np.concatenate([right, left[::-1]])

    def markings(self) -> list[Marking]:
        w = self.lane_width
        marks = [
            Marking(offset_polyline(self.reference, -self.n_forward * w), "white", False),
            Marking(offset_polyline(self.reference, self.n_backward * w), "white", False),
        ]
        if self.n_backward > 0:
            marks.append(Marking(offset_polyline(self.reference, -0.15), "yellow", False))
            marks.append(Marking(offset_polyline(self.reference, 0.15), "yellow", False))
        marks += [
            Marking(offset_polyline(self.reference, -i * w), "white", True) for i in range(1, self.n_forward)
        ]
        marks += [
            Marking(offset_polyline(self.reference, j * w), "white", True) for j in range(1, self.n_backward)
        ]
        return marks


def _straight(start: tuple[float, float], heading: float, length: float) -> np.ndarray:
    s = np.arange(0.0, length + 1e-9, LANE_SPACING_M)
    return np.stack([start[0] + s * np.cos(heading), start[1] + s * np.sin(heading)], -1)


def _concat(*parts: np.ndarray) -> np.ndarray:
    return resample_polyline(np.concatenate(parts), LANE_SPACING_M)


@dataclass(frozen=True)
class BuiltRoads:
    """A road map in the map frame plus the drivable paths agents may follow, keyed by lane id."""

    road_map: RoadMap
    paths: dict[str, np.ndarray]
    ego_lane: str


def build_straight_or_curve(
    rng: np.random.Generator, kind: str, n_forward: int, n_backward: int, lane_width: float
) -> BuiltRoads:
    """A single road: straight, or straight-clothoid-arc-clothoid-straight (``kind="curve"``).

    The map frame puts the curve (if any) starting at x = 0 on the reference line.
    """
    step = LANE_SPACING_M
    if kind == "curve":
        radius = rng.uniform(40.0, 200.0)
        direction = rng.choice([-1.0, 1.0])
        angle = rng.uniform(np.pi / 6, np.pi / 2)
        ramp = 20.0
        hold = max(0.0, angle * radius - ramp)
        kappa = direction / radius
        profile = np.concatenate(
            [
                np.zeros(int(150 / step)),
                np.linspace(0.0, kappa, int(ramp / step)),
                np.full(int(hold / step), kappa),
                np.linspace(kappa, 0.0, int(ramp / step)),
                np.zeros(int(200 / step)),
            ]
        )
        reference = curve_from_curvature(np.array([-150.0, 0.0, 0.0]), profile, step)
    else:
        reference = _straight((-150.0, 0.0), 0.0, 400.0)
    road = Road("main", reference, n_forward, n_backward, lane_width)
    lanes = road.lanes()
    ego_index = int(rng.integers(n_forward))
    ego_lane = f"main_f{ego_index}"
    lanes = [replace(lane, on_route=lane.lane_id == ego_lane) for lane in lanes]
    route = road.forward_lane(ego_index)
    road_map = RoadMap(
        lanes=tuple(lanes),
        drivable_polygons=(road.polygon(),),
        intersection_polygons=(),
        markings=tuple(road.markings()),
        route=route,
        kind=kind,
    )
    return BuiltRoads(road_map, {lane.lane_id: lane.centerline for lane in lanes}, ego_lane)


def _fillet(corner: np.ndarray, sx: float, sy: float, radius: float) -> np.ndarray:
    """Concave corner fillet of the drivable area between two perpendicular road edges."""
    center = corner + radius * np.array([sx, sy])
    phi = np.linspace(0.0, np.pi / 2, 12)
    arc = center + radius * np.stack([-sx * np.cos(phi), -sy * np.sin(phi)], -1)
    return np.concatenate([corner[None], arc])


def build_intersection(
    rng: np.random.Generator, turn: str, n_forward: int, n_backward: int, lane_width: float
) -> BuiltRoads:
    """A four-way intersection centred at the origin; the ego approaches along +x and turns.

    ``turn`` is ``"left"``, ``"right"`` or ``"straight"``. The main road runs along x, the cross
    road along y with ``n_cross`` lanes each way. Corners get fillets so turning paths stay on
    the drivable area; the turning connector is a cubic Bezier whose control points lie on the
    entry and exit tangents (``CONNECTOR_PULL`` of the way to their crossing): a near-circular turn
    whose curvature is lower at its ends than in its middle.
    """
    w = lane_width
    n_cross = int(rng.integers(1, 3))
    main = Road("main", _straight((-200.0, 0.0), 0.0, 400.0), n_forward, n_backward, w)
    cross = Road("cross", _straight((0.0, -200.0), np.pi / 2, 400.0), n_cross, n_cross, w)
    half_x = n_cross * w  # box half-size along x (cross road half width)
    y_low, y_high = -n_forward * w, n_backward * w
    box = np.array([[-half_x, y_low], [half_x, y_low], [half_x, y_high], [-half_x, y_high]])
    radius = 8.0
    fillets = [
        _fillet(np.array([-half_x, y_low]), -1.0, -1.0, radius),
        _fillet(np.array([half_x, y_low]), 1.0, -1.0, radius),
        _fillet(np.array([half_x, y_high]), 1.0, 1.0, radius),
        _fillet(np.array([-half_x, y_high]), -1.0, 1.0, radius),
    ]
    lanes = main.lanes() + cross.lanes()
    if turn == "left":
        ego_index = 0
        exit_x = (0 + 0.5) * w  # cross forward lane 0 (heading +y)
        entry = np.array([-half_x - 4.0, -(ego_index + 0.5) * w])
        exit_point = np.array([exit_x, y_high + 4.0])
        corner = np.array([exit_x, entry[1]])
        exit_lane = "cross_f0"
        tail = _straight((exit_x, exit_point[1]), np.pi / 2, 200.0)
    elif turn == "right":
        ego_index = n_forward - 1
        exit_x = -(n_cross - 0.5) * w  # cross backward lane n_cross-1 (heading -y), rightmost
        entry = np.array([-half_x - 6.0, -(ego_index + 0.5) * w])
        exit_point = np.array([exit_x, y_low - 6.0])
        corner = np.array([exit_x, entry[1]])
        exit_lane = f"cross_b{n_cross - 1}"
        tail = _straight((exit_x, exit_point[1]), -np.pi / 2, 200.0)
    else:
        ego_index = int(rng.integers(n_forward))
        exit_lane = None
    ego_lane = f"main_f{ego_index}"
    approach = main.forward_lane(ego_index)
    if exit_lane is None:
        route = approach
        route_lanes = {ego_lane}
        connectors: list[Lane] = []
    else:
        approach = approach[approach[:, 0] <= entry[0] + 1e-6]
        pull = CONNECTOR_PULL
        connector = cubic_bezier(
            entry, entry + pull * (corner - entry), exit_point + pull * (corner - exit_point), exit_point, 60
        )
        connector = resample_polyline(connector, LANE_SPACING_M)
        connectors = [Lane(f"conn_{turn}", connector, w)]
        route = _concat(approach, connector[1:], tail[1:])
        route_lanes = {ego_lane, connectors[0].lane_id, exit_lane}
    lanes = [replace(lane, on_route=lane.lane_id in route_lanes) for lane in lanes + connectors]

    # Markings: roads' markings, cut out of the box and fillet zone.
    keep_out = shapely.union_all([Polygon(box).buffer(radius)])
    markings = []
    for marking in main.markings() + cross.markings():
        inside = shapely.contains_xy(keep_out, marking.points[:, 0], marking.points[:, 1])
        pieces = np.split(marking.points, np.flatnonzero(np.diff(inside.astype(int))) + 1)
        flags = np.split(inside, np.flatnonzero(np.diff(inside.astype(int))) + 1)
        kept = [p for p, f in zip(pieces, flags, strict=True) if not f[0] and len(p) > 1]
        markings += [replace(marking, points=p) for p in kept]
    road_map = RoadMap(
        lanes=tuple(lanes),
        drivable_polygons=(main.polygon(), cross.polygon(), box, *fillets),
        intersection_polygons=(box,),
        markings=tuple(markings),
        route=route,
        kind=f"intersection_{turn}",
        extra={"box": box, "n_cross": n_cross},
    )
    paths = {lane.lane_id: lane.centerline for lane in lanes if not lane.lane_id.startswith("conn")}
    return BuiltRoads(road_map, paths, ego_lane)
