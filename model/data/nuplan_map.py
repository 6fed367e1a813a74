"""nuPlan maps without the devkit: a GeoPackage (``maps/<location>/<version>/map.gpkg``) read with
pyogrio + shapely into the PDM scorer's ``RoadMap``.

Layer and column names follow the public nuplan-devkit (motional/nuplan-devkit):

* ``nuplan/common/maps/nuplan_map/nuplan_map.py``, ``NuPlanMap.__init__`` (``_vector_layer_mapping``):
  lanes ``lanes_polygons``, roadblocks ``lane_groups_polygons``, intersections ``intersections``, stop
  lines ``stop_polygons``, crosswalks ``crosswalks``, lane connectors ``lane_connectors``, roadblock
  connectors ``lane_group_connectors``, baseline paths ``baseline_paths``, walkways ``walkways``,
  car parks ``carpark_areas``; lane-connector polygons ``gen_lane_connectors_scaled_width_polygons``
  (``_LANE_CONNECTOR_POLYGON_LAYER``);
* ``lane.py`` ``NuPlanLane``: ``lane_group_fid`` (its roadblock), ``lane_index`` (adjacency: index - 1
  is the left neighbour, + 1 the right, ``adjacent_edges``), ``speed_limit_mps``; the baseline path is
  the ``baseline_paths`` row whose ``lane_fid`` is the lane; successors are the lane connectors whose
  ``entry_lane_fid`` is the lane (``outgoing_edges``);
* ``lane_connector.py`` ``NuPlanLaneConnector``: ``exit_lane_fid`` / ``entry_lane_fid`` (NB: the devkit
  reads the *incoming* lane from ``exit_lane_fid`` and the *outgoing* lane from ``entry_lane_fid``),
  ``lane_group_connector_fid``, ``traffic_light_stop_line_fids``, its baseline path by
  ``lane_connector_fid``, its polygon from the ``gen_...`` layer by ``lane_connector_fid``;
* ``roadblock_connector.py``: ``from_lane_group_fid``, ``to_lane_group_fid``, ``intersection_fid``;
* ``nuplan/database/maps_db/gpkg_mapsdb.py``, ``GPKGMapsDB.load_vector_layer``: rows are read with
  ``fid_as_index=True`` and the GeoPackage feature id is mirrored into ``fid`` (we read it with
  ``return_fids=True``).

Our own code; only the schema comes from the devkit. Which layers make what (NAVSIM's
``pdm_scorer.py`` ``_calculate_ego_area`` and ``metric_cache_processor.py`` ``_load_route_dicts``):

* drivable area: roadblocks, intersections, ``generic_drivable_areas`` and car parks (NAVSIM's
  ``ROADBLOCK, INTERSECTION, DRIVABLE_AREA, CARPARK_AREA``; lane connectors lie in intersections);
* lanes (multiple-lanes check): lane and lane-connector polygons;
* on-route lanes (oncoming traffic, DDC): every lane and lane connector of the route's roadblocks
  (``roadblock_ids`` of the log); lane ids are ``rb<roadblock>_lane<fid>`` and
  ``rbc<connector>_lc<fid>`` so ``RoadMap.route_direction_area`` groups them by roadblock;
* the route centreline: the baseline paths of the lane sequence through the route's roadblocks from
  the ego's lane (as PDM-Closed's centreline), ``route_lane_sequence``.

``NuPlanMap.crop`` answers a square crop around a pose through shapely STRtrees (milliseconds).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from functools import cached_property
from pathlib import Path
from typing import Any, cast

import numpy as np
import shapely
from shapely.geometry import Polygon

from model.data.geometry import to_local
from model.data.roads import Lane, RoadMap

# Layers read (schema of nuplan-devkit, see the module docstring). Required ones must exist.
REQUIRED_LAYERS = (
    "lanes_polygons",
    "lane_connectors",
    "baseline_paths",
    "lane_groups_polygons",
    "lane_group_connectors",
)
OPTIONAL_LAYERS = (
    "gen_lane_connectors_scaled_width_polygons",
    "intersections",
    "generic_drivable_areas",
    "carpark_areas",
    "crosswalks",
    "walkways",
    "stop_polygons",
)
DEFAULT_SPEED_LIMIT_MPS = 15.0
DEFAULT_CROP_RADIUS_M = 150.0  # a 300 m square around the ego
CONNECTOR_WIDTH_M = 3.5  # when a lane connector has no polygon row


class MapFormatError(ValueError):
    """A map file that is missing or not a nuPlan GeoPackage of the expected schema."""


class MissingMapError(MapFormatError):
    """A log's ``map_location`` has no ``maps/<location>/<version>/map.gpkg``."""


class NoRouteError(ValueError):
    """No lane of the route's roadblocks near the ego: this scene cannot be scored on this map."""


@dataclass(frozen=True)
class MapLane:
    """A lane or lane connector of a nuPlan map, in map (UTM) coordinates."""

    fid: str
    connector: bool
    roadblock: str  # lane_group_fid or lane_group_connector_fid
    polygon: Any  # shapely Polygon
    baseline: np.ndarray  # (P, 2)
    speed_limit: float
    successors: tuple[str, ...] = ()
    predecessors: tuple[str, ...] = ()
    left: str | None = None  # adjacency (lanes only)
    right: str | None = None
    stop_lines: tuple[str, ...] = ()  # traffic_light_stop_line_fids (connectors)

    @property
    def lane_id(self) -> str:
        return f"rbc{self.roadblock}_lc{self.fid}" if self.connector else f"rb{self.roadblock}_lane{self.fid}"

    @property
    def mean_width(self) -> float:
        """The polygon's area over the baseline's length: the width of the scorer's corridors built
        on this lane (the red-light connector area); its outline stays the map's own polygon."""
        length = float(shapely.LineString(self.baseline).length) if len(self.baseline) > 1 else 0.0
        return float(self.polygon.area) / length if length > 1e-6 else 0.0


@dataclass(frozen=True)
class NuPlanRoadMap(RoadMap):
    """A ``RoadMap`` whose lane polygons are the map's own (not a centreline and a width)."""

    lane_outlines: tuple[np.ndarray, ...] = ()

    @cached_property
    def lane_polygons(self) -> list:
        polygons = [Polygon(p).buffer(0) for p in self.lane_outlines]
        for polygon in polygons:
            shapely.prepare(polygon)
        return polygons

    def transformed(self, pose: np.ndarray) -> NuPlanRoadMap:
        moved = RoadMap.transformed(self, pose)
        outlines = tuple(to_local(p, pose) for p in self.lane_outlines)
        return replace(cast(NuPlanRoadMap, moved), lane_outlines=outlines)


def _read_layer(path: Path, layer: str, available: set[str]) -> tuple[np.ndarray, np.ndarray, dict]:
    """(fids as str, shapely geometries, columns) of one layer; empty when an optional one is absent."""
    import pyogrio.raw

    if layer not in available:
        return np.array([], dtype=object), np.array([], dtype=object), {}
    meta, fids, wkb, columns = pyogrio.raw.read(str(path), layer=layer, return_fids=True)
    geometries = shapely.from_wkb(wkb) if wkb is not None else np.array([None] * len(fids))
    data = {name: values for name, values in zip(meta["fields"], columns, strict=True)}
    return np.array([str(int(f)) for f in fids], dtype=object), geometries, data


def _fid(value) -> str | None:
    """A feature id as text; None for null, NaN, "" and 0 (GeoPackage feature ids start at 1)."""
    if value is None:
        return None
    try:
        if isinstance(value, float) and np.isnan(value):
            return None
        number = int(value)
        return str(number) if number > 0 else None
    except (TypeError, ValueError):
        text = str(value).strip()
        return text or None


def _fid_list(value) -> tuple[str, ...]:
    """``traffic_light_stop_line_fids``: a list, a comma-separated string, or empty."""
    if value is None:
        return ()
    if isinstance(value, list | tuple | np.ndarray):
        return tuple(f for f in (_fid(v) for v in value) if f)
    text = str(value).strip("[]() ")
    return tuple(part.strip().strip("'\"") for part in text.split(",") if part.strip().strip("'\""))


def _speed(value) -> float:
    try:
        speed = float(value)
    except (TypeError, ValueError):
        return DEFAULT_SPEED_LIMIT_MPS
    return speed if np.isfinite(speed) and speed > 0 else DEFAULT_SPEED_LIMIT_MPS


def _polygons(geometry) -> list:
    if geometry is None or geometry.is_empty:
        return []
    if geometry.geom_type == "Polygon":
        return [geometry]
    return [g for g in getattr(geometry, "geoms", []) if g.geom_type == "Polygon"]


class NuPlanMap:
    """One ``map.gpkg``: lanes, connectors, roadblocks and drivable areas, with spatial indexes."""

    def __init__(self, path: str | Path) -> None:
        import pyogrio

        self.path = Path(path)
        if not self.path.is_file():
            raise MapFormatError(
                f"{self.path}: map file missing (expected maps/<location>/<version>/map.gpkg)"
            )
        try:
            available = {str(row[0]) for row in pyogrio.list_layers(str(self.path))}
        except Exception as error:  # noqa: BLE001 - GDAL raises its own DataSourceError
            raise MapFormatError(f"{self.path}: not a GeoPackage ({error})") from error
        missing = [name for name in REQUIRED_LAYERS if name not in available]
        if missing:
            raise MapFormatError(
                f"{self.path}: not a nuPlan map, layers {missing} missing (a nuPlan map.gpkg has "
                f"{', '.join(REQUIRED_LAYERS + OPTIONAL_LAYERS)})"
            )
        layers = {name: _read_layer(self.path, name, available) for name in REQUIRED_LAYERS + OPTIONAL_LAYERS}
        self.lanes: dict[str, MapLane] = {}
        self._build_lanes(layers)
        self.stop_lines = dict(zip(layers["stop_polygons"][0], layers["stop_polygons"][1], strict=True))
        self.roadblocks: dict[str, list] = {}
        for name in ("lane_groups_polygons", "lane_group_connectors"):
            for fid, geometry in zip(*layers[name][:2], strict=True):
                self.roadblocks[str(fid)] = _polygons(geometry)
        self.area_polygons: dict[str, list[Any]] = {
            name: [p for g in layers[name][1] for p in _polygons(g)]
            for name in ("intersections", "generic_drivable_areas", "carpark_areas", "crosswalks", "walkways")
        }
        self.area_polygons["roadblocks"] = [
            p
            for fid, geometry in zip(*layers["lane_groups_polygons"][:2], strict=True)
            for p in _polygons(geometry)
        ]

    def _build_lanes(self, layers: dict) -> None:
        baselines: dict[tuple[bool, str], np.ndarray] = {}
        _, lines, data = layers["baseline_paths"]
        lane_col = data.get("lane_fid", [None] * len(lines))
        conn_col = data.get("lane_connector_fid", [None] * len(lines))
        for line, lane_fid, conn_fid in zip(lines, lane_col, conn_col, strict=True):
            if line is None:
                continue
            points = np.asarray(line.coords, dtype=np.float64)[:, :2]
            if _fid(conn_fid):
                baselines[(True, _fid(conn_fid) or "")] = points
            elif _fid(lane_fid):
                baselines[(False, _fid(lane_fid) or "")] = points
        fids, polygons, data = layers["lanes_polygons"]
        index_of = {}
        group_col = data.get("lane_group_fid", [None] * len(fids))
        index_col = data.get("lane_index", [None] * len(fids))
        speed_col = data.get("speed_limit_mps", [None] * len(fids))
        for fid, polygon, group, index, speed in zip(
            fids, polygons, group_col, index_col, speed_col, strict=True
        ):
            baseline = baselines.get((False, fid))
            if baseline is None or polygon is None:
                continue
            index_of[fid] = (_fid(group) or "", _fid(index))
            self.lanes[f"l{fid}"] = MapLane(fid, False, _fid(group) or "", polygon, baseline, _speed(speed))
        # adjacency by lane_index inside a lane group (NuPlanLane.adjacent_edges)
        by_group: dict[tuple[str, str | None], str] = {v: k for k, v in index_of.items()}
        for fid, (group, index) in index_of.items():
            if index is None:
                continue
            left = by_group.get((group, str(int(index) - 1)))
            right = by_group.get((group, str(int(index) + 1)))
            self.lanes[f"l{fid}"] = replace(self.lanes[f"l{fid}"], left=left, right=right)
        conn_polygons = {}
        gfids, gpolys, gdata = layers["gen_lane_connectors_scaled_width_polygons"]
        for polygon, conn in zip(gpolys, gdata.get("lane_connector_fid", [None] * len(gfids)), strict=True):
            if _fid(conn) and polygon is not None:
                conn_polygons[_fid(conn)] = polygon
        fids, _, data = layers["lane_connectors"]
        n = len(fids)
        columns = {
            key: data.get(key, [None] * n)
            for key in (
                "entry_lane_fid",
                "exit_lane_fid",
                "lane_group_connector_fid",
                "speed_limit_mps",
                "traffic_light_stop_line_fids",
            )
        }
        successors: dict[str, list[str]] = {}
        predecessors: dict[str, list[str]] = {}
        for row, fid in enumerate(fids):
            baseline = baselines.get((True, fid))
            if baseline is None:
                continue
            polygon = conn_polygons.get(fid) or shapely.LineString(baseline).buffer(
                CONNECTOR_WIDTH_M / 2, cap_style="flat"
            )
            # As NuPlanLaneConnector: incoming lane = exit_lane_fid, outgoing lane = entry_lane_fid.
            incoming, outgoing = _fid(columns["exit_lane_fid"][row]), _fid(columns["entry_lane_fid"][row])
            key = f"c{fid}"
            self.lanes[key] = MapLane(
                fid,
                True,
                _fid(columns["lane_group_connector_fid"][row]) or "",
                polygon,
                baseline,
                _speed(columns["speed_limit_mps"][row]),
                successors=(f"l{outgoing}",) if outgoing else (),
                predecessors=(f"l{incoming}",) if incoming else (),
                stop_lines=_fid_list(columns["traffic_light_stop_line_fids"][row]),
            )
            if incoming:
                successors.setdefault(f"l{incoming}", []).append(key)
            if outgoing:
                predecessors.setdefault(f"l{outgoing}", []).append(key)
        for key, lane in list(self.lanes.items()):
            if not lane.connector:
                self.lanes[key] = replace(
                    lane,
                    successors=tuple(successors.get(key, ())),
                    predecessors=tuple(predecessors.get(key, ())),
                )

    # ---- spatial indexes
    @cached_property
    def _lane_keys(self) -> list[str]:
        return list(self.lanes)

    @cached_property
    def _lane_tree(self) -> shapely.STRtree:
        return shapely.STRtree([self.lanes[k].polygon for k in self._lane_keys])

    @cached_property
    def _area_index(self) -> tuple[list[str], list, shapely.STRtree]:
        names, geometries = [], []
        for name, polygons in self.area_polygons.items():
            names += [name] * len(polygons)
            geometries += polygons
        return names, geometries, shapely.STRtree(geometries)

    def lanes_near(self, x: float, y: float, radius: float) -> list[str]:
        box = shapely.box(x - radius, y - radius, x + radius, y + radius)
        return [self._lane_keys[i] for i in self._lane_tree.query(box)]

    def route_lane_sequence(
        self, origin: np.ndarray, route_roadblocks: set[str], ahead_m: float = 300.0, behind_m: float = 100.0
    ) -> list[str]:
        """Lane keys of the route centreline: the on-route lane nearest the ego (rear axle, heading
        within 90 degrees), its predecessors back ``behind_m`` and successors ahead ``ahead_m``, each
        step preferring lanes of the route's roadblocks (PDM-Closed's centreline through the route)."""
        candidates = [
            k
            for k in self.lanes_near(origin[0], origin[1], 10.0)
            if self.lanes[k].roadblock in route_roadblocks
        ]
        if not candidates:
            return []
        point = shapely.Point(origin[0], origin[1])

        def cost(key: str) -> float:
            baseline = self.lanes[key].baseline
            distances = np.hypot(*(baseline - origin[:2]).T)
            i = int(np.argmin(distances))
            j = min(i + 1, len(baseline) - 1)
            i0 = j - 1 if j > 0 else 0
            heading = np.arctan2(*(baseline[j] - baseline[i0])[::-1])
            misaligned = abs(np.angle(np.exp(1j * (heading - origin[2])))) > np.pi / 2
            inside = self.lanes[key].polygon.contains(point)
            return float(distances[i]) + (0.0 if inside else 5.0) + (100.0 if misaligned else 0.0)

        start = min(candidates, key=cost)

        def pick(options: tuple[str, ...]) -> str | None:
            options = tuple(o for o in options if o in self.lanes)
            if not options:
                return None
            on_route = [o for o in options if self.lanes[o].roadblock in route_roadblocks]
            pool = on_route or list(options)
            # the next lane of the route: prefer those whose own successors stay on the route
            return max(pool, key=lambda o: self._route_depth(o, route_roadblocks, 3))

        sequence = [start]
        length = 0.0
        while length < ahead_m and len(sequence) < 200:
            nxt = pick(self.lanes[sequence[-1]].successors)
            if nxt is None or nxt in sequence:
                break
            sequence.append(nxt)
            length += _length(self.lanes[nxt].baseline)
        length = 0.0
        while length < behind_m and len(sequence) < 400:
            previous = pick(self.lanes[sequence[0]].predecessors)
            if previous is None or previous in sequence:
                break
            sequence.insert(0, previous)
            length += _length(self.lanes[previous].baseline)
        return sequence

    def _route_depth(self, key: str, route_roadblocks: set[str], depth: int) -> int:
        if depth == 0 or self.lanes[key].roadblock not in route_roadblocks:
            return 0
        return 1 + max(
            (
                self._route_depth(s, route_roadblocks, depth - 1)
                for s in self.lanes[key].successors
                if s in self.lanes
            ),
            default=0,
        )

    def centreline(self, sequence: list[str]) -> np.ndarray:
        """The baseline paths of ``sequence`` joined (a repeated junction point kept once)."""
        parts: list[np.ndarray] = []
        for key in sequence:
            baseline = self.lanes[key].baseline
            if parts and np.allclose(parts[-1][-1], baseline[0], atol=1e-9):
                baseline = baseline[1:]
            parts.append(baseline)
        return np.concatenate(parts) if parts else np.zeros((0, 2))

    def crop(
        self,
        origin: np.ndarray,
        route_roadblocks: set[str],
        radius: float = DEFAULT_CROP_RADIUS_M,
    ) -> NuPlanRoadMap:
        """The scorer's ``RoadMap`` of a square of half-size ``radius`` around ``origin`` (x, y, heading,
        map frame), in the frame of ``origin``; raises ``MapFormatError`` when no route lane is there."""
        origin = np.asarray(origin, dtype=np.float64)
        sequence = self.route_lane_sequence(origin, route_roadblocks)
        if not sequence:
            raise NoRouteError(
                f"{self.path}: no lane of the route's roadblocks within 10 m of the ego at "
                f"({origin[0]:.1f}, {origin[1]:.1f}): wrong map for this log?"
            )
        keys = list(dict.fromkeys(self.lanes_near(origin[0], origin[1], radius) + sequence))
        lanes, outlines = [], []
        for key in keys:
            lane = self.lanes[key]
            lanes.append(
                Lane(
                    lane.lane_id,
                    to_local(lane.baseline, origin),
                    lane.mean_width,
                    on_route=lane.roadblock in route_roadblocks,
                )
            )
            outlines.append(to_local(np.asarray(lane.polygon.exterior.coords)[:-1, :2], origin))
        names, geometries, tree = self._area_index
        box = shapely.box(origin[0] - radius, origin[1] - radius, origin[0] + radius, origin[1] + radius)
        drivable, intersections = [], []
        for i in tree.query(box):
            ring = to_local(np.asarray(geometries[i].exterior.coords)[:-1, :2], origin)
            if names[i] in ("roadblocks", "generic_drivable_areas", "carpark_areas", "intersections"):
                drivable.append(ring)
            if names[i] == "intersections":
                intersections.append(ring)
        route = to_local(self.centreline(sequence), origin)
        return NuPlanRoadMap(
            lanes=tuple(lanes),
            drivable_polygons=tuple(drivable),
            intersection_polygons=tuple(intersections),
            markings=(),
            route=route,
            kind="nuplan",
            extra={
                "route_lanes": [self.lanes[k].lane_id for k in sequence],
                "speed_limit": float(np.median([self.lanes[k].speed_limit for k in sequence])),
                "map": str(self.path),
            },
            lane_outlines=tuple(outlines),
        )


def _length(points: np.ndarray) -> float:
    return float(np.hypot(*np.diff(points, axis=0).T).sum()) if len(points) > 1 else 0.0


@dataclass
class MapLibrary:
    """``<root>/maps/<location>/<version>/map.gpkg`` files, opened once each (the newest version)."""

    root: Path
    _open: dict[str, NuPlanMap] = field(default_factory=dict)

    def path(self, location: str) -> Path:
        base = Path(self.root) / "maps" / location
        if not base.is_dir():
            raise MissingMapError(
                f"no map for location {location!r}: {base} missing (expected "
                f"<root>/maps/{location}/<version>/map.gpkg, e.g. the nuPlan maps' us-nv-las-vegas-strip/"
                "9.15.1915/map.gpkg)"
            )
        versions = sorted(p for p in base.iterdir() if (p / "map.gpkg").is_file())
        if not versions:
            raise MissingMapError(f"{base}: no <version>/map.gpkg inside")
        return versions[-1] / "map.gpkg"

    def get(self, location: str) -> NuPlanMap:
        if location not in self._open:
            self._open[location] = NuPlanMap(self.path(location))
        return self._open[location]
