"""nuScenes v1.0 without the devkit: the JSON tables and CAM_FRONT JPEGs as ``DrivingSample``s.

On disk (the nuScenes release as unpacked)::

    <root>/v1.0-trainval/*.json   (or v1.0-mini/, v1.0-test/): scene, sample, sample_data, ego_pose,
                                  calibrated_sensor, sensor, sample_annotation, instance, category,
                                  log, map
    <root>/samples/CAM_FRONT/<name>.jpg

Splits are the devkit's scene lists (``nuscenes/utils/splits.py``: train 700, val 150, test 150,
mini_train 8, mini_val 2 scenes), shipped as ``nuscenes_splits.json``; ``all`` is every scene in the
tables. The version directory is ``v1.0-mini`` for the mini splits, else ``v1.0-trainval``
(``v1.0-test`` for test), or the only ``v1.0-*`` there is.

A sample is every key frame with 3 key frames before it and at least 6 after it in its scene (the
open-loop protocol's 3 s of ground truth). The ego pose of a key frame is the ``ego_pose`` of its
LIDAR_TOP ``sample_data`` (x forward, y left); the timeline, agents and expert trajectory are built
as for OpenScene (``model.data.openscene``: keyframes linearly interpolated to 10 Hz): agents are
the ``sample_annotation`` boxes with at least one LiDAR or radar point (mmdet3d's
``valid_flag``, SparseDrive's ground truth) matched by ``instance_token``, their velocity the devkit's
``box_velocity`` (centre difference of the neighbouring annotations), ``movable_object.*`` and
``static_object.*`` static. The expert's 7th and 8th poses (3.5, 4 s) are extrapolated at constant
velocity when the scene ends before them. The ego status comes from the poses (backward
differences: the ego velocity of the last 0.5 s and its change), the driving command from the ground
truth at 3 s as in VAD / SparseDrive (lateral offset > 2 m: left, < -2 m: right, else straight).
Front-camera frames (1600 x 900): the rows cropped about the centre to the asked aspect ratio
(900 -> 800 rows for 1:2), then a bilinear resize, RGB (our choice; the authors released no nuScenes
code). nuScenes has raster maps only: ``road_map`` is None and these samples are not PDM-scored;
``model.evaluation.open_loop`` scores them with L2 and collision rate.
"""

from __future__ import annotations

import json
import logging
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from model.data.geometry import poses_to_local, quaternion_yaw, rotation
from model.data.openscene import (
    DataLayoutError,
    KeyframeBoxes,
    LoggedCamera,
    interpolate_poses,
    jpeg_complete,
    tracks_from_keyframes,
)
from model.data.sample import POSE_TIMES_S, DrivingSample
from model.types import EgoStatus

LOG = logging.getLogger(__name__)
TABLES = (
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
)
NUM_HISTORY = 3
MIN_FUTURE = 6  # 3 s at 2 Hz
NUM_WINDOW_FUTURE = 10  # the timeline reaches 5 s
COMMAND_LATERAL_M = 2.0
SPLITS_FILE = Path(__file__).with_name("nuscenes_splits.json")


def scene_splits() -> dict[str, list[str]]:
    data = json.loads(SPLITS_FILE.read_text())
    return {k: v for k, v in data.items() if isinstance(v, list)}


class NuScenesCamera(LoggedCamera):
    """CAM_FRONT JPEGs: centre rows cropped to the asked aspect, bilinear resize, RGB."""

    def crop(self, bgr: np.ndarray, height: int, width: int) -> np.ndarray:
        rows = int(round(bgr.shape[1] * height / width))
        if rows < bgr.shape[0]:
            top = (bgr.shape[0] - rows) // 2
            bgr = bgr[top : top + rows]
        return bgr


def _version_dir(root: Path, split: str) -> Path:
    versions = sorted(p for p in root.glob("v1.0-*") if (p / "scene.json").is_file())
    preferred = (
        "v1.0-mini" if split.startswith("mini") else "v1.0-test" if split == "test" else "v1.0-trainval"
    )
    for path in versions:
        if path.name == preferred:
            return path
    if len(versions) == 1:
        return versions[0]
    raise DataLayoutError(
        f"{root}: expected {root}/{preferred}/scene.json (and the other tables: {', '.join(TABLES)}) and "
        f"{root}/samples/CAM_FRONT/*.jpg; found versions {[p.name for p in versions] or 'none'}"
    )


@dataclass
class NuScenesDataset:
    """Key frames of one split (indexed at construction; samples built on access)."""

    root: Path
    split: str
    check_images: bool = True
    refs: list[tuple[str, int]] = field(default_factory=list)  # (scene token, key-frame index)
    skipped: Counter = field(default_factory=Counter)

    def __post_init__(self) -> None:
        self.root = Path(self.root)
        if not self.root.is_dir():
            raise DataLayoutError(
                f"{self.root}: missing (expected <root>/v1.0-trainval/*.json, <root>/samples/)"
            )
        self.version_dir = _version_dir(self.root, self.split)
        self.tables: dict[str, dict[str, dict]] = {}
        for name in TABLES:
            path = self.version_dir / f"{name}.json"
            try:
                rows = json.loads(path.read_text())
            except FileNotFoundError as error:
                raise DataLayoutError(
                    f"{path} missing (a nuScenes version directory has {', '.join(TABLES)})"
                ) from error
            except (json.JSONDecodeError, UnicodeDecodeError) as error:
                raise DataLayoutError(f"{path}: not a JSON table ({error})") from error
            self.tables[name] = {row["token"]: row for row in rows}
        self._index_sensors()
        names = self._split_scene_names()
        scenes = [s for s in self.tables["scene"].values() if names is None or s["name"] in names]
        for scene in sorted(scenes, key=lambda s: s["name"]):
            chain = self.scene_samples(scene["token"])
            for index in range(NUM_HISTORY, len(chain) - MIN_FUTURE):
                if self.check_images and not self._images_ok(chain, index):
                    self.skipped["missing or truncated CAM_FRONT JPEG"] += 1
                    continue
                self.refs.append((scene["token"], index))
        for reason, count in self.skipped.items():
            LOG.warning("%s %s: skipped %d (%s)", self.root, self.split, count, reason)

    def _split_scene_names(self) -> set[str] | None:
        if self.split == "all":
            return None
        splits = scene_splits()
        if self.split not in splits:
            raise DataLayoutError(f"nuScenes split {self.split!r}: one of {', '.join(splits)} or all")
        return set(splits[self.split])

    def _index_sensors(self) -> None:
        channel_of = {
            token: self.tables["sensor"][row["sensor_token"]]["channel"]
            for token, row in self.tables["calibrated_sensor"].items()
        }
        self.key_data: dict[str, dict[str, dict]] = {}
        for row in self.tables["sample_data"].values():
            if row.get("is_key_frame", True):
                channel = channel_of.get(row["calibrated_sensor_token"], "")
                self.key_data.setdefault(row["sample_token"], {})[channel] = row
        self.annotations: dict[str, list[dict]] = {}
        for row in self.tables["sample_annotation"].values():
            self.annotations.setdefault(row["sample_token"], []).append(row)

    def scene_samples(self, scene_token: str) -> list[dict]:
        scene = self.tables["scene"][scene_token]
        chain, token = [], scene["first_sample_token"]
        while token:
            sample = self.tables["sample"].get(token)
            if sample is None:
                break
            chain.append(sample)
            token = sample.get("next") or ""
        return chain

    def _camera_path(self, sample: dict) -> Path | None:
        row = self.key_data.get(sample["token"], {}).get("CAM_FRONT")
        return None if row is None else self.root / row["filename"]

    def _images_ok(self, chain: list[dict], index: int) -> bool:
        for sample in chain[index - NUM_HISTORY : index + MIN_FUTURE + 1]:
            path = self._camera_path(sample)
            if path is None or not jpeg_complete(path):
                return False
        return True

    def __len__(self) -> int:
        return len(self.refs)

    def _ego_pose(self, sample: dict) -> np.ndarray:
        channels = self.key_data.get(sample["token"], {})
        row = channels.get("LIDAR_TOP") or channels.get("CAM_FRONT")
        if row is None:
            raise ValueError(f"sample {sample['token']} has no LIDAR_TOP or CAM_FRONT key frame")
        pose = self.tables["ego_pose"][row["ego_pose_token"]]
        return np.array([pose["translation"][0], pose["translation"][1], quaternion_yaw(pose["rotation"])])

    def _velocity(self, annotation: dict) -> np.ndarray:
        """The devkit's ``box_velocity``: centre difference of the neighbouring annotations (m/s)."""
        prev = self.tables["sample_annotation"].get(annotation.get("prev") or "")
        nxt = self.tables["sample_annotation"].get(annotation.get("next") or "")
        first, last = prev or annotation, nxt or annotation
        if first is last:
            return np.zeros(2)
        dt = (
            self.tables["sample"][last["sample_token"]]["timestamp"]
            - self.tables["sample"][first["sample_token"]]["timestamp"]
        ) / 1e6
        if dt <= 0 or dt > 1.5:  # the devkit's max_time_diff
            return np.zeros(2)
        return (np.asarray(last["translation"][:2]) - np.asarray(first["translation"][:2])) / dt

    def _boxes(self, sample: dict, time: float, origin: np.ndarray) -> KeyframeBoxes:
        # mmdet3d's valid_flag, as SparseDrive's ground truth: at least one LiDAR or radar point
        rows = [
            r
            for r in self.annotations.get(sample["token"], [])
            if int(r.get("num_lidar_pts", 1)) + int(r.get("num_radar_pts", 0)) > 0
        ]
        world = np.array([[*r["translation"][:2], quaternion_yaw(r["rotation"])] for r in rows]).reshape(
            -1, 3
        )
        velocity = np.array([self._velocity(r) for r in rows]).reshape(-1, 2)
        names = []
        for r in rows:
            category = self.tables["category"][self.tables["instance"][r["instance_token"]]["category_token"]]
            static = category["name"].startswith(("movable_object", "static_object"))
            names.append("generic_object" if static else "vehicle")
        sizes = np.array([[r["size"][1], r["size"][0], r["size"][2]] for r in rows]).reshape(-1, 3)  # l, w, h
        return KeyframeBoxes(
            time,
            [r["instance_token"] for r in rows],
            poses_to_local(world, origin),
            velocity @ rotation(-origin[2]).T,
            sizes,
            names,
        )

    def __getitem__(self, index: int) -> DrivingSample:
        scene_token, current_index = self.refs[index]
        chain = self.scene_samples(scene_token)
        window = chain[current_index - NUM_HISTORY : current_index + NUM_WINDOW_FUTURE + 1]
        current = chain[current_index]
        origin = self._ego_pose(current)
        times = np.array([(s["timestamp"] - current["timestamp"]) / 1e6 for s in window])
        poses = poses_to_local(np.stack([self._ego_pose(s) for s in window]), origin)
        poses[:, 2] = np.unwrap(poses[:, 2])
        ego_poses = interpolate_poses(times, poses)
        expert = _plan(times, poses)
        k = NUM_HISTORY
        dt_prev = max(times[k] - times[k - 1], 1e-3)
        # the poses are in the current ego frame: velocities and their change in that frame's axes
        velocity = (poses[k, :2] - poses[k - 1, :2]) / dt_prev
        previous = (poses[k - 1, :2] - poses[k - 2, :2]) / max(times[k - 1] - times[k - 2], 1e-3)
        acceleration = (velocity - previous) / dt_prev
        lateral = float(np.interp(3.0, times, poses[:, 1]))
        command = (
            "left" if lateral > COMMAND_LATERAL_M else "right" if lateral < -COMMAND_LATERAL_M else "straight"
        )
        status = EgoStatus(
            velocity=(float(velocity[0]), float(velocity[1])),
            acceleration=(float(acceleration[0]), float(acceleration[1])),
            driving_command=command,
        )
        agents = tracks_from_keyframes(
            [self._boxes(s, float(t), origin) for s, t in zip(window, times, strict=True)]
        )
        paths: dict[float, Path] = {}
        for sample, t in zip(window, times, strict=True):
            path = self._camera_path(sample)
            if path is not None:
                paths[float(np.round(t * 2) / 2)] = path
        scene = self.tables["scene"][scene_token]
        return DrivingSample(
            token=str(current["token"]),
            split=self.split,
            index=index,
            seed=-1,
            kind=f"nuscenes:{scene['name']}",
            road_map=None,
            agents=agents,
            ego_poses=ego_poses,
            ego_status=status,
            expert_trajectory=expert,
            camera=NuScenesCamera(paths),
        )

    def expert_trajectory(self, index: int) -> np.ndarray:
        return self[index].expert_trajectory


def _plan(times: np.ndarray, poses: np.ndarray) -> np.ndarray:
    """(8, 3) poses at 0.5 .. 4 s; past the last key frame at its last velocity."""
    out = []
    last_t = times[-1]
    for t in POSE_TIMES_S:
        if t <= last_t + 1e-6:
            out.append([np.interp(t, times, poses[:, k]) for k in range(3)])
        else:
            step = (poses[-1] - poses[-2]) / max(times[-1] - times[-2], 1e-3)
            out.append(list(poses[-1] + step * (t - last_t)))
    return np.asarray(out, dtype=np.float64)
