"""NAVSIM / OpenScene scenes with nuPlan maps: PDM-scorable ``DrivingSample``s from real logs.

On disk (OpenScene v1.1 as NAVSIM installs it, plus the nuPlan maps)::

    <root>/navsim_logs/<data_split>/<log_name>.pkl     list of per-frame dicts at 2 Hz
    <root>/sensor_blobs/<data_split>/<log_name>/CAM_F0/<token>.jpg
    <root>/maps/<location>/<version>/map.gpkg          nuPlan maps (``map_location`` of each frame)
    <root>/scene_filters/<split>.yaml                  optional: NAVSIM's SceneFilter YAMLs

``--split navtrain`` / ``navtest`` / ``navmini`` read ``navsim_logs/trainval`` / ``test`` / ``mini``
filtered by ``scene_filters/<split>.yaml`` (NAVSIM's ``navsim/planning/script/config/common/
train_test_split/scene_filter/<split>.yaml``: ``log_names`` and ``tokens``, copied as they are); any
other split name reads ``navsim_logs/<split>`` with every scene. A split may also be a path to such a
YAML (its ``data_split`` key, when present, or ``--split``'s directory otherwise names the logs).

Scenes are cut as NAVSIM's ``navsim/common/dataloader.py`` ``filter_scenes``: windows of
``num_history_frames + num_future_frames`` (4 + 10) frames every ``frame_interval`` (1) frames, the
current frame at index 3; with ``has_route`` windows whose current frame has no ``roadblock_ids`` are
dropped; then the filter's log names and tokens.

A sample at the current frame has the 10 Hz timeline of ``model.data.agents`` (-1.5 .. 5.0 s, the
scene's 14 keyframes linearly interpolated): ego poses from ``ego2global_*``, agents from ``anns``
(box centres and yaw, ``gt_velocity_3d``, matched by ``track_tokens``; ``barrier``, ``traffic_cone``,
``czone_sign`` and ``generic_object`` are static), ego status from ``ego_dynamic_state`` and the
one-hot ``driving_command``. Its map is ``NuPlanMap.crop`` around the ego (route: ``roadblock_ids``),
its traffic lights the lane connectors listed red in each keyframe's ``traffic_lights`` ((lane
connector id, is_red) pairs; a red connector's stop box is its first metre, held until the next
keyframe), and its EP normaliser the masked progress of a PDM-Closed reference on the map's centreline
(``pdm_closed_reference``). Camera frames: CAM_F0 JPEGs, rows [28:-28] cropped from 1080 (1024 x 1920
left), resized bilinearly (``cv2.INTER_LINEAR``) to the size asked, RGB: the authors'
``worlddrive_features.py`` preprocessing.

Bad inputs: a missing ``navsim_logs/<split>`` or map raises ``DataLayoutError`` naming the expected
path; an unreadable pickle skips its log and a missing or truncated JPEG skips its scene, both
counted in ``OpenSceneDataset.skipped``.
"""

from __future__ import annotations

import logging
import pickle
from collections import Counter, OrderedDict
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from model.data.agents import T0_INDEX, TIMELINE_START_S, TIMELINE_STEPS, AgentTracks, IDMParams
from model.data.geometry import Path as RoutePath
from model.data.geometry import (
    poses_to_global,
    poses_to_local,
    quaternion_yaw,
    rotation,
    to_local,
    wrap_angle,
)
from model.data.nuplan_map import MapFormatError, MapLibrary, NuPlanMap
from model.data.roads import RoadMap
from model.data.sample import FUTURE_TIMES_S, HISTORY_TIMES_S, POSE_TIMES_S, DrivingSample
from model.data.scene_builder import reference_proposals
from model.data.traffic_lights import GREEN, RED, TrafficLights
from model.evaluation.pdm import PDMScorer, ScorerContext
from model.types import DRIVING_COMMANDS, EgoStatus

LOG = logging.getLogger(__name__)
CAMERA = "CAM_F0"
STATIC_NAMES = {"barrier", "traffic_cone", "czone_sign", "generic_object"}  # OpenScene's static box classes
KEYFRAME_S = 0.5
SPLIT_DIRECTORIES = {"navtrain": "trainval", "navtest": "test", "navmini": "mini"}
# PDM-Closed-style reference (model.data.scene_builder.reference_proposals) on real maps
REFERENCE_IDM = IDMParams(max_accel=1.5, max_decel=3.2, max_jerk=3.0, max_lateral_accel=2.5)
LEADER_LATERAL_M = 1.75
STOP_BOX_M = 1.0
STOP_BOX_HALF_WIDTH_M = 1.75


class DataLayoutError(FileNotFoundError):
    """A data root, split or file that is not where the on-disk layout puts it."""


@dataclass(frozen=True)
class SceneFilter:
    """NAVSIM's ``SceneFilter`` fields that select scenes (``navsim/common/dataclasses.py``)."""

    num_history_frames: int = 4
    num_future_frames: int = 10
    frame_interval: int = 1
    has_route: bool = True
    max_scenes: int | None = None
    log_names: tuple[str, ...] | None = None
    tokens: frozenset[str] | None = None
    data_split: str | None = None

    @property
    def num_frames(self) -> int:
        return self.num_history_frames + self.num_future_frames


def load_scene_filter(path: str | Path) -> SceneFilter:
    """A NAVSIM scene-filter YAML (``log_names``, ``tokens``, frame counts) as a ``SceneFilter``."""
    import yaml

    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except (OSError, yaml.YAMLError) as error:
        raise DataLayoutError(f"{path}: cannot read the scene filter ({error})") from error
    if not isinstance(data, dict):
        raise DataLayoutError(f"{path}: a scene filter is a mapping with log_names and tokens")
    logs, tokens = data.get("log_names"), data.get("tokens")
    return SceneFilter(
        num_history_frames=int(data.get("num_history_frames", 4)),
        num_future_frames=int(data.get("num_future_frames", 10)),
        frame_interval=int(data.get("frame_interval", 1) or 1),
        has_route=bool(data.get("has_route", True)),
        max_scenes=data.get("max_scenes"),
        log_names=tuple(str(x) for x in logs) if logs is not None else None,
        tokens=frozenset(str(x) for x in tokens) if tokens is not None else None,
        data_split=data.get("data_split"),
    )


def resolve_split(root: Path, split: str) -> tuple[str, SceneFilter]:
    """(directory under navsim_logs/ and sensor_blobs/, scene filter) of ``--split``."""
    candidate = Path(split)
    if candidate.suffix in (".yaml", ".yml"):
        scene_filter = load_scene_filter(candidate)
        directory = scene_filter.data_split or SPLIT_DIRECTORIES.get(candidate.stem, candidate.stem)
        return directory, scene_filter
    yaml_path = root / "scene_filters" / f"{split}.yaml"
    if yaml_path.is_file():
        scene_filter = load_scene_filter(yaml_path)
        return scene_filter.data_split or SPLIT_DIRECTORIES.get(split, split), scene_filter
    if split in SPLIT_DIRECTORIES:
        raise DataLayoutError(
            f"{yaml_path} missing: the {split} split is a NAVSIM scene filter; copy navsim's "
            f"navsim/planning/script/config/common/train_test_split/scene_filter/{split}.yaml there"
        )
    return split, SceneFilter()


@dataclass(frozen=True)
class SceneRef:
    """One scene: its log and the index of its first frame there."""

    log_name: str
    start: int
    token: str


@dataclass
class OpenSceneDataset:
    """The scenes of one split (indexed at construction; samples built on access, logs LRU-cached)."""

    root: Path
    split: str
    map_radius_m: float = 150.0
    check_images: bool = True
    progress: bool = True
    refs: list[SceneRef] = field(default_factory=list)
    skipped: Counter = field(default_factory=Counter)

    def __post_init__(self) -> None:
        self.root = Path(self.root)
        if not (self.root / "navsim_logs").is_dir():
            raise DataLayoutError(
                f"{self.root}: not a NAVSIM data root (expected {self.root}/navsim_logs/<split>/<log>.pkl, "
                f"{self.root}/sensor_blobs/<split>/<log>/CAM_F0/<token>.jpg and "
                f"{self.root}/maps/<location>/<version>/map.gpkg)"
            )
        self.directory, self.scene_filter = resolve_split(self.root, self.split)
        self.logs_dir = self.root / "navsim_logs" / self.directory
        self.blobs_dir = self.root / "sensor_blobs" / self.directory
        if not self.logs_dir.is_dir():
            present = sorted(p.name for p in (self.root / "navsim_logs").iterdir() if p.is_dir())
            raise DataLayoutError(
                f"{self.logs_dir} missing (split {self.split!r} reads navsim_logs/{self.directory}/*.pkl; "
                f"present: {present or 'none'})"
            )
        self.maps = MapLibrary(self.root)
        self._logs: OrderedDict[str, list[dict]] = OrderedDict()
        self._index()

    # ---- indexing (NAVSIM filter_scenes)
    def _index(self) -> None:
        sf = self.scene_filter
        logs = sorted(self.logs_dir.glob("*.pkl"))
        if sf.log_names is not None:
            wanted = set(sf.log_names)
            logs = [p for p in logs if p.stem in wanted]
        from tqdm import tqdm

        for path in tqdm(logs, desc=f"index {self.split}", disable=not self.progress or len(logs) < 20):
            frames = self._read_log(path.stem)
            if frames is None:
                continue
            for start in range(0, len(frames), sf.frame_interval):
                window = frames[start : start + sf.num_frames]
                if len(window) < sf.num_frames:
                    continue
                current = window[sf.num_history_frames - 1]
                if sf.has_route and len(current.get("roadblock_ids") or []) == 0:
                    continue
                if sf.tokens is not None and current["token"] not in sf.tokens:
                    continue
                if self.check_images and not self._images_ok(window):
                    self.skipped["missing or truncated CAM_F0 JPEG"] += 1
                    continue
                self.refs.append(SceneRef(path.stem, start, current["token"]))
                if sf.max_scenes is not None and len(self.refs) >= sf.max_scenes:
                    return
        for reason, count in self.skipped.items():
            LOG.warning("%s %s: skipped %d (%s)", self.root, self.split, count, reason)

    def _read_log(self, log_name: str) -> list[dict] | None:
        if log_name in self._logs:
            self._logs.move_to_end(log_name)
            return self._logs[log_name]
        path = self.logs_dir / f"{log_name}.pkl"
        try:
            with open(path, "rb") as handle:
                frames = pickle.load(handle)
            if not isinstance(frames, list) or not all(isinstance(f, dict) for f in frames):
                raise TypeError("not a list of frame dicts")
            frames = sorted(frames, key=lambda f: f["timestamp"])
        except (
            OSError,
            EOFError,
            pickle.UnpicklingError,
            TypeError,
            KeyError,
            ValueError,
            AttributeError,
        ) as e:
            LOG.warning("%s: unreadable log, skipped (%s)", path, e)
            self.skipped["corrupt log pickle"] += 1
            return None
        self._logs[log_name] = frames
        while len(self._logs) > 4:
            self._logs.popitem(last=False)
        return frames

    def _image_path(self, frame: dict) -> Path | None:
        cam = (frame.get("cams") or {}).get(CAMERA)
        return None if cam is None else self.blobs_dir / cam["data_path"]

    def _images_ok(self, window: list[dict]) -> bool:
        for frame in window:
            path = self._image_path(frame)
            if path is None or not jpeg_complete(path):
                return False
        return True

    def __len__(self) -> int:
        return len(self.refs)

    def expert_trajectory(self, index: int) -> np.ndarray:
        """(8, 3) logged plan of scene ``index`` without building the sample (no map, no images):
        what the anchor vocabulary's k-means needs."""
        ref = self.refs[index]
        frames = self._read_log(ref.log_name)
        if frames is None:
            raise DataLayoutError(f"{self.logs_dir / ref.log_name}.pkl became unreadable")
        window = frames[ref.start : ref.start + self.scene_filter.num_frames]
        return logged_plan(window, self.scene_filter.num_history_frames - 1)

    def __getitem__(self, index: int) -> DrivingSample:
        ref = self.refs[index]
        frames = self._read_log(ref.log_name)
        if frames is None:
            raise DataLayoutError(f"{self.logs_dir / ref.log_name}.pkl became unreadable")
        window = frames[ref.start : ref.start + self.scene_filter.num_frames]
        return build_sample(
            window,
            self.scene_filter.num_history_frames - 1,
            self.blobs_dir,
            self.maps,
            split=self.split,
            index=index,
            map_radius_m=self.map_radius_m,
        )


def jpeg_complete(path: Path) -> bool:
    """The file exists and starts with a JPEG SOI marker and ends with EOI (a cheap truncation check)."""
    try:
        with open(path, "rb") as handle:
            head = handle.read(2)
            handle.seek(-2, 2)
            tail = handle.read(2)
    except OSError:
        return False
    return head == b"\xff\xd8" and tail == b"\xff\xd9"


class CorruptImageError(ValueError):
    """A JPEG that cannot be decoded."""


def history_decodes(sample: DrivingSample) -> bool:
    """Whether the sample's history frames decode (at 1/8 scale, libjpeg's fast path): a JPEG whose
    markers are intact but whose data is not."""
    paths = getattr(sample.camera, "paths_by_time", None)
    if paths is None:
        return True
    for t in HISTORY_TIMES_S:
        path = paths.get(round(float(t), 3))
        if path is None or cv2.imread(str(path), cv2.IMREAD_REDUCED_COLOR_8) is None:
            return False
    return True


class LoggedCamera:
    """``FrameSource`` over a scene's logged front-camera JPEGs (logged poses only): each image is
    cropped (``crop``), resized bilinearly to the asked size and returned as RGB."""

    def __init__(self, paths_by_time: dict[float, Path]) -> None:
        self.paths_by_time = {round(t, 3): p for t, p in paths_by_time.items()}

    def crop(self, bgr: np.ndarray, height: int, width: int) -> np.ndarray:
        """CAM_F0 as the authors preprocess it: 1080 rows cropped to 1024 (``worlddrive_features.py``)."""
        return bgr[28:-28] if bgr.shape[0] == 1080 else bgr

    def frames(self, times_s, poses, height: int, width: int) -> np.ndarray:
        if poses is not None:
            raise ValueError("real camera frames exist only along the logged trajectory")
        images = []
        for t in times_s:
            path = self.paths_by_time.get(round(float(t), 3))
            if path is None:
                raise ValueError(f"no logged front-camera frame at t = {t:+.1f} s")
            bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
            if bgr is None:
                raise CorruptImageError(f"cannot decode {path}")
            bgr = self.crop(bgr, height, width)
            images.append(cv2.resize(bgr, (width, height), interpolation=cv2.INTER_LINEAR)[..., ::-1])
        return np.stack(images)


# ---------------------------------------------------------------------------------------------
# keyframes -> the 10 Hz timeline


def timeline() -> np.ndarray:
    return TIMELINE_START_S + 0.1 * np.arange(TIMELINE_STEPS)


def interpolate_poses(times: np.ndarray, poses: np.ndarray) -> np.ndarray:
    """(K, 3) keyframe poses at ``times`` -> (T, 3) on the timeline (heading unwrapped, then wrapped)."""
    poses = np.array(poses, dtype=np.float64)
    poses[:, 2] = np.unwrap(poses[:, 2])
    grid = timeline()
    out = np.stack([np.interp(grid, times, poses[:, k]) for k in range(3)], -1)
    return out


@dataclass
class KeyframeBoxes:
    """One keyframe's boxes in the current ego frame: centre poses (K, 3), velocities (K, 2)."""

    time: float
    tokens: list[str]
    poses: np.ndarray
    velocities: np.ndarray
    sizes: np.ndarray
    names: list[str]


def tracks_from_keyframes(keyframes: list[KeyframeBoxes]) -> AgentTracks:
    """Boxes matched by track token across keyframes, linearly interpolated onto the timeline;
    ``valid`` marks the steps between a track's first and last keyframe."""
    tracks: dict[str, dict] = {}
    for frame in keyframes:
        for i, token in enumerate(frame.tokens):
            track = tracks.setdefault(token, {"t": [], "pose": [], "vel": [], "size": frame.sizes[i]})
            track.setdefault("name", frame.names[i])
            track["t"].append(frame.time)
            track["pose"].append(frame.poses[i])
            track["vel"].append(frame.velocities[i])
    if not tracks:
        return AgentTracks.empty()
    grid = timeline()
    ids, kinds, poses, vels, sizes, valid = [], [], [], [], [], []
    for token, track in tracks.items():
        t = np.asarray(track["t"])
        pose = interpolate_poses(t, np.asarray(track["pose"]))
        pose[:, 2] = wrap_angle(pose[:, 2])
        vel = np.asarray(track["vel"])
        ids.append(token)
        kinds.append("static" if track["name"] in STATIC_NAMES else "vehicle")
        poses.append(pose)
        vels.append(np.stack([np.interp(grid, t, vel[:, k]) for k in range(2)], -1))
        sizes.append(np.asarray(track["size"], dtype=np.float64))
        valid.append((grid >= t.min() - 1e-6) & (grid <= t.max() + 1e-6))
    return AgentTracks(
        ids=tuple(ids),
        kinds=tuple(kinds),
        poses=np.stack(poses),
        velocities=np.stack(vels),
        sizes=np.stack(sizes),
        colors=np.full((len(ids), 3), 160, dtype=np.uint8),
        valid=np.stack(valid),
    )


def _global_pose(frame: dict) -> np.ndarray:
    translation = frame["ego2global_translation"]
    return np.array(
        [float(translation[0]), float(translation[1]), quaternion_yaw(frame["ego2global_rotation"])]
    )


def _command(one_hot) -> str:
    values = np.asarray(one_hot if one_hot is not None else [], dtype=np.float64).reshape(-1)
    if values.shape != (len(DRIVING_COMMANDS),) or values.max() <= 0:
        return "unknown"
    return DRIVING_COMMANDS[int(np.argmax(values))]


def _keyframe_boxes(frame: dict, time: float, origin: np.ndarray) -> KeyframeBoxes:
    anns = frame.get("anns") or {}
    boxes = np.asarray(anns.get("gt_boxes", np.zeros((0, 7))), dtype=np.float64).reshape(-1, 7)
    n = len(boxes)
    velocity = np.asarray(anns.get("gt_velocity_3d", np.zeros((n, 3))), dtype=np.float64).reshape(n, -1)
    names = [str(x) for x in anns.get("gt_names", ["vehicle"] * n)]
    tokens = [str(x) for x in anns.get("track_tokens", [f"{frame['token']}_{i}" for i in range(n)])]
    frame_pose = _global_pose(frame)
    world = poses_to_global(boxes[:, [0, 1, 6]], frame_pose)  # this frame's ego frame -> map frame
    local = poses_to_local(world, origin)
    vel = velocity[:, :2] @ rotation(frame_pose[2] - origin[2]).T
    return KeyframeBoxes(time, tokens, local, vel, boxes[:, [3, 4, 5]], names)


def _traffic_lights(
    window: list[dict], times: np.ndarray, nuplan: NuPlanMap, origin: np.ndarray, radius: float = 150.0
) -> TrafficLights | None:
    """Lane connectors named in the keyframes' ``traffic_lights``: a stop box over each connector's
    first ``STOP_BOX_M`` (its entry, where NAVSIM's red-light pseudo-object starts), red while listed
    red, each keyframe's state held until the next one."""
    states: dict[str, np.ndarray] = {}
    grid = timeline()
    for frame, t in zip(window, times, strict=True):
        for entry in frame.get("traffic_lights") or []:
            connector, is_red = str(entry[0]), bool(entry[1])
            lane = nuplan.lanes.get(f"c{connector}")
            if lane is None or np.hypot(*(lane.baseline[0] - origin[:2])) > radius:
                continue
            row = states.setdefault(connector, np.full(len(grid), GREEN, dtype=np.int8))
            row[grid >= t - 1e-6] = RED if is_red else GREEN
    if not states:
        return None
    ids, boxes, poles = [], [], []
    for connector in states:
        baseline = to_local(nuplan.lanes[f"c{connector}"].baseline, origin)
        start, direction = baseline[0], baseline[min(1, len(baseline) - 1)] - baseline[0]
        heading = float(np.arctan2(direction[1], direction[0]))
        half_width = STOP_BOX_HALF_WIDTH_M
        forward = np.array([np.cos(heading), np.sin(heading)])
        left = np.array([-forward[1], forward[0]])
        box = np.stack(
            [
                start - half_width * left,
                start + STOP_BOX_M * forward - half_width * left,
                start + STOP_BOX_M * forward + half_width * left,
                start + half_width * left,
            ]
        )
        ids.append(f"connector_{connector}")
        boxes.append(box)
        poles.append([*(start - (half_width + 1.0) * left), heading])
    return TrafficLights(tuple(ids), np.stack(boxes), np.asarray(poles), np.stack(list(states.values())))


def pdm_closed_reference(
    road_map: RoadMap,
    agents: AgentTracks,
    ego_status: EgoStatus,
    speed_limit: float,
    scorer: PDMScorer | None = None,
) -> tuple[np.ndarray, float]:
    """PDM-Closed-style reference on the map's centreline: (8, 3) plan in the ego frame, and its masked
    progress (the EP normaliser).

    IDM along ``road_map.route`` from the ego's projection (``model.data.scene_builder.
    reference_proposals``: one proposal per speed fraction of ``speed_limit``), behind the vehicles
    whose t = 0 centre is within ``LEADER_LATERAL_M`` of the centreline ahead (their logged arc
    lengths); the proposals, moved from the centreline pose into the ego frame, are PDM-scored
    jointly and the best (PDMS, then progress) is kept.
    """
    scorer = scorer or PDMScorer()
    route = RoutePath(road_map.route)
    s0 = float(route.project(np.zeros((1, 2)))[0][0])
    velocity = np.asarray(ego_status.velocity, dtype=np.float64)
    acceleration = np.asarray(ego_status.acceleration, dtype=np.float64)
    leaders = []
    for a in range(len(agents)):
        if agents.kinds[a] != "vehicle" or (agents.valid is not None and not agents.valid[a, T0_INDEX]):
            continue
        track = agents.poses[a, T0_INDEX:, :2]
        s, lateral = route.project(track[:1])
        if s[0] <= s0 or abs(lateral[0]) > LEADER_LATERAL_M or s[0] - s0 > 150.0:
            continue
        arc, _ = route.project(track)
        leaders.append((arc, float(agents.sizes[a, 0]) / 2))
    proposals = reference_proposals(
        route, s0, float(np.hypot(*velocity)), float(acceleration[0]), speed_limit, leaders, REFERENCE_IDM
    )
    proposals = poses_to_global(proposals, route.poses(s0))
    context = ScorerContext(road_map, agents, velocity, acceleration)
    scores = scorer.score(proposals, context, joint=True)
    best = int(np.lexsort((scores.progress, scores.pdms))[-1])
    return proposals[best], float(scores.masked_progress[best])


def _ego_keyframes(window: list[dict], current_index: int) -> tuple[np.ndarray, np.ndarray]:
    """Keyframe times (s from the current frame) and ego poses in the current ego frame."""
    current = window[current_index]
    origin = _global_pose(current)
    times = np.array([(f["timestamp"] - current["timestamp"]) / 1e6 for f in window], dtype=np.float64)
    return times, poses_to_local(np.stack([_global_pose(f) for f in window]), origin)


def logged_plan(window: list[dict], current_index: int) -> np.ndarray:
    """(8, 3) logged ego poses at t = 0.5 .. 4 s in the current ego frame (the expert trajectory)."""
    times, poses = _ego_keyframes(window, current_index)
    poses[:, 2] = np.unwrap(poses[:, 2])
    return np.array([[np.interp(t, times, poses[:, k]) for k in range(3)] for t in POSE_TIMES_S])


def build_sample(
    window: list[dict],
    current_index: int,
    blobs_dir: Path,
    maps: MapLibrary,
    split: str = "",
    index: int = 0,
    map_radius_m: float = 150.0,
) -> DrivingSample:
    """The ``DrivingSample`` of one scene (its keyframes ``window``, current at ``current_index``)."""
    current = window[current_index]
    origin = _global_pose(current)
    times, poses = _ego_keyframes(window, current_index)
    ego_poses = interpolate_poses(times, poses)
    expert = logged_plan(window, current_index)
    state = np.asarray(current["ego_dynamic_state"], dtype=np.float64)
    status = EgoStatus(
        velocity=(float(state[0]), float(state[1])),
        acceleration=(float(state[2]), float(state[3])),
        driving_command=_command(current.get("driving_command")),
    )
    agents = tracks_from_keyframes(
        [_keyframe_boxes(f, t, origin) for f, t in zip(window, times, strict=True)]
    )
    location = current.get("map_location")
    if not location:
        raise MapFormatError(f"log {current.get('log_name')}: frame {current['token']} has no map_location")
    nuplan = maps.get(str(location))
    road_map = nuplan.crop(origin, {str(r) for r in current.get("roadblock_ids") or []}, map_radius_m)
    lights = _traffic_lights(window, times, nuplan, origin, map_radius_m)
    reference, progress = pdm_closed_reference(road_map, agents, status, road_map.extra["speed_limit"])
    paths = {}
    for frame, t in zip(window, times, strict=True):
        cam = (frame.get("cams") or {}).get(CAMERA)
        if cam is not None:
            paths[float(np.round(t / KEYFRAME_S) * KEYFRAME_S)] = blobs_dir / cam["data_path"]
    return DrivingSample(
        token=str(current["token"]),
        split=split,
        index=index,
        seed=-1,
        kind="navsim",
        road_map=road_map,
        agents=agents,
        ego_poses=ego_poses,
        ego_status=status,
        expert_trajectory=expert,
        camera=LoggedCamera(paths),
        reference_trajectory=reference,
        reference_progress=progress,
        traffic_lights=lights,
    )


def needed_frame_times() -> tuple[float, ...]:
    """Times (s) of the CAM_F0 frames a sample uses: history and the world model's futures."""
    return HISTORY_TIMES_S + FUTURE_TIMES_S
