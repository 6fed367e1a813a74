"""Write procedural samples in the real on-disk formats: OpenScene logs + nuPlan GeoPackage + JPEGs.

``export_openscene(samples, root)`` writes each sample as one 14-keyframe OpenScene log (t = -1.5 ..
5.0 s at 2 Hz, the current frame fourth: exactly one NAVSIM scene), the CAM_F0 JPEGs the procedural
renderer draws at each keyframe, and one nuPlan-schema ``map.gpkg`` holding every sample's roads (each
sample at its own place in a UTM-like map frame, rotated, so the readers' transforms are exercised).
The layout is the one ``model.data.openscene`` reads (see its docstring).

What a 2 Hz log can carry is less than a procedural sample: agents and the ego exist at keyframes
only and the readers interpolate between them. ``logged_view(sample)`` is the procedural sample
with exactly that loss (its tracks re-interpolated from the same keyframes by the reader's own
function), which is what the format parity test compares against.

How the procedural map becomes nuPlan layers: every lane group (``main_f*``, ``cross_b*``...) is a
roadblock (``lane_groups_polygons``, the union of its lanes), each of its lanes a ``lanes_polygons``
row (the lane outline; ``lane_index`` from the id); turn connectors (``conn_*``) are
``lane_connectors`` in a ``lane_group_connectors`` roadblock connector; the drivable polygons are
``generic_drivable_areas``, the intersection boxes ``intersections``. Baseline paths are the lane
centrelines, except along the route, where the route polyline is cut into its lanes' pieces, so the
reader's joined centreline is the procedural route point for point. ``roadblock_ids`` lists the
roadblocks of the on-route lanes.
"""

from __future__ import annotations

import json
import pickle
from dataclasses import replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import shapely
from shapely.geometry import LineString, Polygon

from model.data.agents import time_index
from model.data.geometry import poses_to_global, to_global
from model.data.nuscenes import scene_splits
from model.data.openscene import KeyframeBoxes, interpolate_poses, tracks_from_keyframes
from model.data.sample import DrivingSample
from model.evaluation.pdm import poses_to_states
from model.types import DRIVING_COMMANDS

KEYFRAME_TIMES_S = tuple(-1.5 + 0.5 * i for i in range(14))
CURRENT_KEYFRAME = 3
DEFAULT_LOCATION = "us-nv-las-vegas-strip"
MAP_VERSION = "9.15.1915"
MAP_ORIGIN = (664_000.0, 3_997_000.0)
SAMPLE_SPACING_M = 3000.0
MAP_HEADING = 0.7  # the map frame's rotation from the procedural ego frame
SPEED_LIMIT_MPS = 13.4
IMAGE_SIZE = (1080, 1920)


def _quaternion(yaw: float) -> list[float]:
    return [float(np.cos(yaw / 2)), 0.0, 0.0, float(np.sin(yaw / 2))]


def _lane_index(lane_id: str) -> int:
    digits = lane_id[len(lane_id.rstrip("0123456789")) :]
    return int(digits) if digits else 0


def _route_pieces(sample: DrivingSample) -> dict[str, np.ndarray]:
    """The route polyline cut at the turn connector's ends (straight routes: one piece)."""
    road_map = sample.road_map
    assert road_map is not None
    route = road_map.route
    on_route = [lane for lane in road_map.lanes if lane.on_route]
    connector = next((lane for lane in on_route if lane.lane_id.startswith("conn")), None)
    if connector is None:
        return {on_route[0].lane_id: route}
    i1 = int(np.argmin(np.hypot(*(route - connector.centerline[0]).T)))
    i2 = int(np.argmin(np.hypot(*(route - connector.centerline[-1]).T)))
    approach, exit_lane = (
        [
            lane.lane_id
            for lane in on_route
            if not lane.lane_id.startswith("conn") and lane.lane_id.startswith(p)
        ]
        for p in ("main", "cross")
    )
    return {approach[0]: route[: i1 + 1], connector.lane_id: route[i1 : i2 + 1], exit_lane[0]: route[i2:]}


def logged_view(sample: DrivingSample) -> DrivingSample:
    """``sample`` as a 2 Hz log holds it: ego poses and agents re-interpolated from the keyframes."""
    times = np.asarray(KEYFRAME_TIMES_S)
    keys = [time_index(t) for t in KEYFRAME_TIMES_S]
    ego = interpolate_poses(times, sample.ego_poses[keys])
    agents = sample.agents
    frames = [
        KeyframeBoxes(
            float(t),
            list(agents.ids),
            agents.poses[:, k].copy(),
            agents.velocities[:, k].copy(),
            agents.sizes.copy(),
            ["generic_object" if kind == "static" else "vehicle" for kind in agents.kinds],
        )
        for t, k in zip(times, keys, strict=True)
    ]
    return replace(sample, ego_poses=ego, agents=tracks_from_keyframes(frames))


class _MapWriter:
    """Accumulates nuPlan layers (rows of fid, geometry, columns) and writes one GeoPackage."""

    def __init__(self) -> None:
        self.layers: dict[str, list[tuple[int, object, dict]]] = {
            name: []
            for name in (
                "lanes_polygons",
                "lane_connectors",
                "gen_lane_connectors_scaled_width_polygons",
                "baseline_paths",
                "lane_groups_polygons",
                "lane_group_connectors",
                "intersections",
                "generic_drivable_areas",
                "carpark_areas",
                "crosswalks",
                "walkways",
                "stop_polygons",
                "boundaries",
            )
        }
        self.next_fid = 1

    def add(self, layer: str, geometry, **columns) -> int:
        fid = self.next_fid
        self.next_fid += 1
        self.layers[layer].append((fid, geometry, columns))
        return fid

    def write(self, path: Path) -> None:
        import pyogrio.raw

        path.parent.mkdir(parents=True, exist_ok=True)
        if path.exists():
            path.unlink()
        types: dict[str, tuple[str, dict[str, Any]]] = {
            "lanes_polygons": (
                "Polygon",
                {
                    "lane_group_fid": 0,
                    "lane_index": 0,
                    "speed_limit_mps": 0.0,
                    "left_boundary_fid": 0,
                    "right_boundary_fid": 0,
                },
            ),
            "lane_connectors": (
                "LineString",
                {
                    "entry_lane_fid": 0,
                    "exit_lane_fid": 0,
                    "lane_group_connector_fid": 0,
                    "speed_limit_mps": 0.0,
                    "traffic_light_stop_line_fids": "",
                },
            ),
            "gen_lane_connectors_scaled_width_polygons": ("Polygon", {"lane_connector_fid": 0}),
            "baseline_paths": ("LineString", {"lane_fid": 0, "lane_connector_fid": 0}),
            "lane_groups_polygons": ("Polygon", {}),
            "lane_group_connectors": (
                "Polygon",
                {"from_lane_group_fid": 0, "to_lane_group_fid": 0, "intersection_fid": 0},
            ),
            "intersections": ("Polygon", {}),
            "generic_drivable_areas": ("Polygon", {}),
            "carpark_areas": ("Polygon", {}),
            "crosswalks": ("Polygon", {}),
            "walkways": ("Polygon", {}),
            "stop_polygons": ("Polygon", {"stop_polygon_type_fid": 0}),
            "boundaries": ("LineString", {}),
        }
        for layer, rows in self.layers.items():
            geometry_type, schema = types[layer]
            fields = ["fid", *schema] if schema else ["fid"]
            data = [np.array([r[0] for r in rows], dtype=np.int64)]
            for name, default in schema.items():
                values = [r[2].get(name, default) for r in rows]
                dtype = object if isinstance(default, str) else type(default)
                data.append(np.array(values, dtype=dtype))
            wkb = np.array([shapely.to_wkb(r[1]) for r in rows], dtype=object)
            pyogrio.raw.write(
                str(path),
                wkb,
                data,
                fields,
                layer=layer,
                driver="GPKG",
                geometry_type=geometry_type,
                crs="EPSG:32611",
                append=path.exists(),
            )


def _write_map_rows(writer: _MapWriter, sample: DrivingSample, frame: np.ndarray) -> list[str]:
    """One sample's roads in the map frame ``frame`` (x, y, heading of its ego frame); the route's
    roadblock fids, in route order."""
    road_map = sample.road_map
    assert road_map is not None

    def world(points: np.ndarray) -> np.ndarray:
        return to_global(np.asarray(points, dtype=np.float64), frame)

    pieces = _route_pieces(sample)
    groups: dict[str, list] = {}
    for lane in road_map.lanes:
        groups.setdefault(lane.lane_id.rstrip("0123456789"), []).append(lane)
    group_fid: dict[str, int] = {}
    lane_fid: dict[str, int] = {}
    for group, lanes in groups.items():
        outline = shapely.union_all([Polygon(world(lane.outline())).buffer(0) for lane in lanes])
        if group.startswith("conn"):
            group_fid[group] = writer.add("lane_group_connectors", outline)
            continue
        group_fid[group] = writer.add("lane_groups_polygons", outline)
        for lane in lanes:
            lane_fid[lane.lane_id] = writer.add(
                "lanes_polygons",
                Polygon(world(lane.outline())),
                lane_group_fid=group_fid[group],
                lane_index=_lane_index(lane.lane_id),
                speed_limit_mps=SPEED_LIMIT_MPS,
            )
            writer.add(
                "baseline_paths",
                LineString(world(pieces.get(lane.lane_id, lane.centerline))),
                lane_fid=lane_fid[lane.lane_id],
            )
    route_lanes = list(pieces)
    for lane in road_map.lanes:
        if not lane.lane_id.startswith("conn"):
            continue
        index = route_lanes.index(lane.lane_id) if lane.lane_id in route_lanes else -1
        before = route_lanes[index - 1] if index > 0 else None
        after = route_lanes[index + 1] if 0 <= index < len(route_lanes) - 1 else None
        baseline = world(pieces.get(lane.lane_id, lane.centerline))
        # NuPlanLaneConnector: incoming lane in exit_lane_fid, outgoing lane in entry_lane_fid
        fid = writer.add(
            "lane_connectors",
            LineString(baseline),
            exit_lane_fid=lane_fid.get(before, 0) if before else 0,
            entry_lane_fid=lane_fid.get(after, 0) if after else 0,
            lane_group_connector_fid=group_fid[lane.lane_id.rstrip("0123456789")],
            speed_limit_mps=SPEED_LIMIT_MPS,
        )
        writer.add(
            "gen_lane_connectors_scaled_width_polygons",
            Polygon(world(lane.outline())),
            lane_connector_fid=fid,
        )
        writer.add("baseline_paths", LineString(baseline), lane_connector_fid=fid)
    for polygon in road_map.drivable_polygons:
        writer.add("generic_drivable_areas", Polygon(world(polygon)).buffer(0))
    for polygon in road_map.intersection_polygons:
        writer.add("intersections", Polygon(world(polygon)).buffer(0))
    roadblocks: list[str] = []
    for lane_id in route_lanes:
        roadblock = str(group_fid[lane_id.rstrip("0123456789")])
        if roadblock not in roadblocks:
            roadblocks.append(roadblock)
    return roadblocks


def _frame_dict(
    sample: DrivingSample,
    frame: np.ndarray,
    k: int,
    log_name: str,
    location: str,
    roadblocks: list[str],
    states: np.ndarray,
) -> dict:
    t = KEYFRAME_TIMES_S[k]
    step = time_index(t)
    ego_local = sample.ego_poses[step]
    ego_world = poses_to_global(ego_local[None], frame)[0]
    agents = sample.agents
    visible = np.ones(len(agents), dtype=bool) if agents.valid is None else agents.valid[:, step]
    heading = ego_local[2]
    c, s = np.cos(-heading), np.sin(-heading)
    boxes, velocities = [], []
    for a in np.flatnonzero(visible):
        rel = agents.poses[a, step, :2] - ego_local[:2]
        local = np.array([c * rel[0] - s * rel[1], s * rel[0] + c * rel[1]])
        vel = agents.velocities[a, step]
        boxes.append(
            [
                local[0],
                local[1],
                0.0,
                *agents.sizes[a, :2],
                agents.sizes[a, 2],
                agents.poses[a, step, 2] - heading,
            ]
        )
        velocities.append([c * vel[0] - s * vel[1], s * vel[0] + c * vel[1], 0.0])
    token = f"{log_name}_{k:02d}"
    command = np.zeros(len(DRIVING_COMMANDS))
    command[DRIVING_COMMANDS.index(sample.ego_status.driving_command)] = 1.0
    if k == CURRENT_KEYFRAME:
        dynamic = [*sample.ego_status.velocity, *sample.ego_status.acceleration]
    else:
        dynamic = [float(v) for v in states[step, 3:7]]
    return {
        "token": token,
        "frame_idx": k,
        "timestamp": 1_620_000_000_000_000 + int(round(t * 1e6)),
        "log_name": log_name,
        "log_token": f"{log_name}_log",
        "scene_name": log_name,
        "scene_token": f"{log_name}_scene",
        "map_location": location,
        "roadblock_ids": roadblocks,
        "vehicle_name": "procedural",
        "can_bus": np.zeros(18),
        "lidar_path": f"{log_name}/MergedPointCloud/{token}.pcd",
        "ego2global_translation": np.array([ego_world[0], ego_world[1], 0.0]),
        "ego2global_rotation": np.array(_quaternion(float(ego_world[2]))),
        "ego_dynamic_state": np.array(dynamic, dtype=np.float64),
        "traffic_lights": [],
        "driving_command": command,
        "cams": {"CAM_F0": {"data_path": f"{log_name}/CAM_F0/{token}.jpg"}},
        "anns": {
            "gt_boxes": np.asarray(boxes, dtype=np.float64).reshape(-1, 7),
            "gt_names": np.array(
                [
                    "generic_object" if agents.kinds[a] == "static" else "vehicle"
                    for a in np.flatnonzero(visible)
                ]
            ),
            "gt_velocity_3d": np.asarray(velocities, dtype=np.float64).reshape(-1, 3),
            "instance_tokens": [agents.ids[a] for a in np.flatnonzero(visible)],
            "track_tokens": [agents.ids[a] for a in np.flatnonzero(visible)],
        },
    }


def export_openscene(
    samples: list[DrivingSample],
    root: str | Path,
    split: str = "test",
    location: str = DEFAULT_LOCATION,
    image_size: tuple[int, int] = IMAGE_SIZE,
    jpeg_quality: int = 90,
) -> list[str]:
    """Write ``samples`` under ``root`` (navsim_logs/<split>, sensor_blobs/<split>, maps/); returns the
    scene tokens (each log's current frame), in order."""
    root = Path(root)
    writer = _MapWriter()
    tokens = []
    for number, sample in enumerate(samples):
        if sample.road_map is None:
            raise ValueError(f"sample {sample.token} has no map to export")
        frame = np.array([MAP_ORIGIN[0] + SAMPLE_SPACING_M * number, MAP_ORIGIN[1], MAP_HEADING])
        roadblocks = _write_map_rows(writer, sample, frame)
        log_name = f"2026.12.16.00.00.00_procedural_{sample.token}"
        states = poses_to_states(sample.ego_poses)
        frames = [
            _frame_dict(sample, frame, k, log_name, location, roadblocks, states)
            for k in range(len(KEYFRAME_TIMES_S))
        ]
        log_dir = root / "navsim_logs" / split
        log_dir.mkdir(parents=True, exist_ok=True)
        with open(log_dir / f"{log_name}.pkl", "wb") as handle:
            pickle.dump(frames, handle)
        images = sample.camera.frames(KEYFRAME_TIMES_S, None, *image_size)
        for frame_dict, image in zip(frames, images, strict=True):
            path = root / "sensor_blobs" / split / frame_dict["cams"]["CAM_F0"]["data_path"]
            path.parent.mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(path), image[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality])
        tokens.append(frames[CURRENT_KEYFRAME]["token"])
    writer.write(root / "maps" / location / MAP_VERSION / "map.gpkg")
    return tokens


# ---------------------------------------------------------------------------------------------
# nuScenes v1.0 tables


NUSCENES_IMAGE_SIZE = (900, 1600)


def _nuscenes_scene_names(count: int) -> list[str]:
    """The devkit's mini_train then mini_val scene names (so the mini splits select them), then
    ``procedural-<n>`` (split ``all`` only)."""
    splits = scene_splits()
    names = list(splits["mini_train"]) + list(splits["mini_val"])
    return [names[i] if i < len(names) else f"procedural-{i:04d}" for i in range(count)]


def export_nuscenes(
    samples: list[DrivingSample],
    root: str | Path,
    version: str = "v1.0-mini",
    image_size: tuple[int, int] = NUSCENES_IMAGE_SIZE,
    jpeg_quality: int = 90,
) -> list[str]:
    """Write ``samples`` as nuScenes tables under ``root/version`` and CAM_FRONT JPEGs under
    ``root/samples/CAM_FRONT``: one scene of 14 key frames (t = -1.5 .. 5.0 s) per sample, the
    agents as annotations (translation, size [w, l, h], rotation), the ego pose of each key frame
    on its LIDAR_TOP and CAM_FRONT sample_data. Returns the current key frame's sample token of each
    scene (scene names: ``_nuscenes_scene_names``)."""
    root = Path(root)
    tables: dict[str, list[dict]] = {
        name: []
        for name in (
            "scene",
            "sample",
            "sample_data",
            "ego_pose",
            "calibrated_sensor",
            "sensor",
            "sample_annotation",
            "instance",
            "category",
            "log",
            "map",
            "attribute",
            "visibility",
        )
    }
    tables["sensor"] = [
        {"token": "sensor_lidar", "channel": "LIDAR_TOP", "modality": "lidar"},
        {"token": "sensor_cam_front", "channel": "CAM_FRONT", "modality": "camera"},
    ]
    tables["calibrated_sensor"] = [
        {
            "token": "calib_lidar",
            "sensor_token": "sensor_lidar",
            "translation": [0.94, 0.0, 1.84],
            "rotation": [0.7071, 0.0, 0.0, -0.7071],
            "camera_intrinsic": [],
        },
        {
            "token": "calib_cam_front",
            "sensor_token": "sensor_cam_front",
            "translation": [1.70, 0.0, 1.51],
            "rotation": [0.5, -0.5, 0.5, -0.5],
            "camera_intrinsic": [[1266.4, 0.0, 816.3], [0.0, 1266.4, 491.5], [0.0, 0.0, 1.0]],
        },
    ]
    tables["category"] = [
        {"token": "cat_car", "name": "vehicle.car", "description": ""},
        {"token": "cat_barrier", "name": "movable_object.barrier", "description": ""},
    ]
    tables["visibility"] = [{"token": "4", "level": "v80-100", "description": ""}]
    names = _nuscenes_scene_names(len(samples))
    tokens = []
    for number, (sample, name) in enumerate(zip(samples, names, strict=True)):
        frame = np.array([MAP_ORIGIN[0] + SAMPLE_SPACING_M * number, MAP_ORIGIN[1], MAP_HEADING])
        prefix = f"s{number:04d}"
        log_token, scene_token = f"{prefix}_log", f"{prefix}_scene"
        tables["log"].append(
            {
                "token": log_token,
                "logfile": name,
                "vehicle": "procedural",
                "date_captured": "2026-12-16",
                "location": "singapore-onenorth",
            }
        )
        tables["map"].append(
            {
                "token": f"{prefix}_map",
                "log_tokens": [log_token],
                "category": "semantic_prior",
                "filename": f"maps/{prefix}.png",
            }
        )
        sample_tokens = [f"{prefix}_k{k:02d}" for k in range(len(KEYFRAME_TIMES_S))]
        images = sample.camera.frames(KEYFRAME_TIMES_S, None, *image_size)
        agents = sample.agents
        annotation_tokens: dict[str, list[str]] = {}
        for k, (t, token) in enumerate(zip(KEYFRAME_TIMES_S, sample_tokens, strict=True)):
            step = time_index(t)
            timestamp = 1_600_000_000_000_000 + int(round(t * 1e6))
            tables["sample"].append(
                {
                    "token": token,
                    "timestamp": timestamp,
                    "scene_token": scene_token,
                    "prev": sample_tokens[k - 1] if k else "",
                    "next": sample_tokens[k + 1] if k + 1 < len(sample_tokens) else "",
                }
            )
            ego = poses_to_global(sample.ego_poses[step][None], frame)[0]
            pose_token = f"{token}_ego"
            tables["ego_pose"].append(
                {
                    "token": pose_token,
                    "timestamp": timestamp,
                    "rotation": _quaternion(float(ego[2])),
                    "translation": [float(ego[0]), float(ego[1]), 0.0],
                }
            )
            filename = f"samples/CAM_FRONT/{name}__CAM_FRONT__{timestamp}.jpg"
            path = root / filename
            path.parent.mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(path), images[k][..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality])
            for channel, calib, fmt, file in (
                ("lidar", "calib_lidar", "pcd", f"samples/LIDAR_TOP/{name}__LIDAR_TOP__{timestamp}.pcd.bin"),
                ("cam", "calib_cam_front", "jpg", filename),
            ):
                tables["sample_data"].append(
                    {
                        "token": f"{token}_{channel}",
                        "sample_token": token,
                        "ego_pose_token": pose_token,
                        "calibrated_sensor_token": calib,
                        "timestamp": timestamp,
                        "fileformat": fmt,
                        "is_key_frame": True,
                        "height": image_size[0] if channel == "cam" else 0,
                        "width": image_size[1] if channel == "cam" else 0,
                        "filename": file,
                        "prev": "",
                        "next": "",
                    }
                )
            visible = np.ones(len(agents), dtype=bool) if agents.valid is None else agents.valid[:, step]
            for a in np.flatnonzero(visible):
                world = poses_to_global(agents.poses[a, step][None], frame)[0]
                ann = f"{token}_a{a:03d}"
                annotation_tokens.setdefault(agents.ids[a], []).append(ann)
                length, width, height = (float(v) for v in agents.sizes[a])
                tables["sample_annotation"].append(
                    {
                        "token": ann,
                        "sample_token": token,
                        "instance_token": f"{prefix}_{agents.ids[a]}",
                        "visibility_token": "4",
                        "attribute_tokens": [],
                        "translation": [float(world[0]), float(world[1]), height / 2],
                        "size": [width, length, height],
                        "rotation": _quaternion(float(world[2])),
                        "prev": "",
                        "next": "",
                        "num_lidar_pts": 10,
                        "num_radar_pts": 0,
                    }
                )
        by_token = {row["token"]: row for row in tables["sample_annotation"]}
        for agent_id, chain in annotation_tokens.items():
            for i, ann in enumerate(chain):
                by_token[ann]["prev"] = chain[i - 1] if i else ""
                by_token[ann]["next"] = chain[i + 1] if i + 1 < len(chain) else ""
            kind = agents.kinds[agents.ids.index(agent_id)]
            tables["instance"].append(
                {
                    "token": f"{prefix}_{agent_id}",
                    "category_token": "cat_barrier" if kind == "static" else "cat_car",
                    "nbr_annotations": len(chain),
                    "first_annotation_token": chain[0],
                    "last_annotation_token": chain[-1],
                }
            )
        tables["scene"].append(
            {
                "token": scene_token,
                "log_token": log_token,
                "nbr_samples": len(sample_tokens),
                "first_sample_token": sample_tokens[0],
                "last_sample_token": sample_tokens[-1],
                "name": name,
                "description": sample.kind,
            }
        )
        tokens.append(sample_tokens[CURRENT_KEYFRAME])
    out = root / version
    out.mkdir(parents=True, exist_ok=True)
    for name, rows in tables.items():
        (out / f"{name}.json").write_text(json.dumps(rows))
    return tokens
