"""Load real NAVSIM / OpenScene v1.1 data into ``DrivingSample`` (OpenScene's on-disk layout).

On disk::

    <root>/navsim_logs/<split>/<log_name>.pkl       a list of per-frame dicts (2 Hz)
    <root>/sensor_blobs/<split>/<log_name>/CAM_F0/<token>.jpg

Per frame we read ``token``, ``timestamp`` (microseconds), ``ego2global_translation``,
``ego2global_rotation`` (quaternion w, x, y, z; heading = its yaw), ``ego_dynamic_state``
[vx, vy, ax, ay], ``driving_command`` (one-hot left, straight, right, unknown), ``cams["CAM_F0"]
["data_path"]`` (relative to ``sensor_blobs/<split>``) and ``anns`` (``gt_boxes`` [x, y, z, l, w, h,
yaw] in the ego frame, ``gt_names``, ``gt_velocity_3d``, ``track_tokens``).

A sample is built at every frame with 3 frames of history and 8 of future (NAVSIM's scene:
4 history + future frames); the 9th future frame (4.5 s) is used when the log has it. The expert
trajectory is the logged future ego poses in the current ego frame; agents are the annotated boxes
matched across frames by track token, interpolated onto the 10 Hz timeline between keyframes
(``valid`` marks where a track is observed). There is no map, so these samples cannot be PDM-scored
here (NAVSIM's metric cache needs nuPlan maps); the nuScenes-style open-loop metric works on them.
"""

from __future__ import annotations

import pickle
from pathlib import Path

import cv2
import numpy as np

from model.data.agents import TIMELINE_START_S, TIMELINE_STEPS, AgentTracks
from model.data.geometry import poses_to_local, rotation, wrap_angle
from model.data.sample import POSE_TIMES_S, DrivingSample
from model.types import DRIVING_COMMANDS, EgoStatus

NUM_HISTORY = 3  # frames before the current one
NUM_FUTURE = 8  # poses of the expert trajectory
STATIC_NAMES = {"barrier", "traffic_cone", "czone_sign", "generic_object"}
CAMERA = "CAM_F0"


def quaternion_yaw(quaternion) -> float:
    """Yaw of a (w, x, y, z) quaternion."""
    w, x, y, z = (float(v) for v in quaternion)
    return float(np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z)))


def _global_pose(frame: dict) -> np.ndarray:
    translation = frame["ego2global_translation"]
    return np.array([translation[0], translation[1], quaternion_yaw(frame["ego2global_rotation"])])


def _command(one_hot) -> str:
    values = np.asarray(one_hot, dtype=np.float64).reshape(-1)
    if values.shape != (len(DRIVING_COMMANDS),) or values.max() <= 0:
        return "unknown"
    return DRIVING_COMMANDS[int(np.argmax(values))]


class ImageFileCamera:
    """``FrameSource`` over logged JPEGs; logged frames only (real images cannot be re-rendered)."""

    def __init__(self, paths_by_time: dict[float, Path]) -> None:
        self.paths_by_time = {round(t, 3): p for t, p in paths_by_time.items()}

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
                raise ValueError(f"cannot read image {path}")
            if bgr.shape[0] == 1080:
                bgr = bgr[28:-28]  # crop to 1024 rows, as the authors' worlddrive_features.py
            images.append(cv2.resize(bgr, (width, height), interpolation=cv2.INTER_AREA)[..., ::-1])
        return np.stack(images)


def _agents(frames: list[dict], times: np.ndarray, origin: np.ndarray) -> AgentTracks:
    """Annotated boxes matched by track token, in the frame of ``origin``, on the 10 Hz timeline."""
    tracks: dict[str, dict] = {}
    for frame, t in zip(frames, times, strict=True):
        anns = frame.get("anns") or {}
        boxes = np.asarray(anns.get("gt_boxes", np.zeros((0, 7))), dtype=np.float64).reshape(-1, 7)
        if len(boxes) == 0:
            continue
        velocity = np.asarray(anns.get("gt_velocity_3d", np.zeros((len(boxes), 3))), dtype=np.float64)
        names = list(anns.get("gt_names", ["vehicle"] * len(boxes)))
        tokens = list(anns.get("track_tokens", [f"{frame['token']}_{i}" for i in range(len(boxes))]))
        frame_pose = _global_pose(frame)
        rot = rotation(frame_pose[2])
        centres = boxes[:, :2] @ rot.T + frame_pose[:2]  # ego frame of this frame -> global
        vel = velocity[:, :2] @ rot.T
        for i, token in enumerate(tokens):
            track = tracks.setdefault(
                token, {"t": [], "pose": [], "vel": [], "size": boxes[i, [3, 4, 5]], "name": names[i]}
            )
            track["t"].append(t)
            track["pose"].append([centres[i, 0], centres[i, 1], boxes[i, 6] + frame_pose[2]])
            track["vel"].append(vel[i])
    timeline = TIMELINE_START_S + 0.1 * np.arange(TIMELINE_STEPS)
    ids, kinds, poses, vels, sizes, valid = [], [], [], [], [], []
    inverse = rotation(-origin[2])
    for token, track in tracks.items():
        t = np.asarray(track["t"])
        pose = poses_to_local(np.asarray(track["pose"]), origin)
        pose[:, 2] = np.unwrap(pose[:, 2])
        vel = np.asarray(track["vel"]) @ inverse.T
        interp = [np.interp(timeline, t, pose[:, k]) for k in range(3)]
        ids.append(token)
        kinds.append("static" if track["name"] in STATIC_NAMES else "vehicle")
        poses.append(np.stack([interp[0], interp[1], wrap_angle(interp[2])], -1))
        vels.append(np.stack([np.interp(timeline, t, vel[:, k]) for k in range(2)], -1))
        sizes.append(track["size"])
        valid.append((timeline >= t.min() - 1e-6) & (timeline <= t.max() + 1e-6))
    if not ids:
        return AgentTracks.empty()
    return AgentTracks(
        ids=tuple(ids),
        kinds=tuple(kinds),
        poses=np.stack(poses),
        velocities=np.stack(vels),
        sizes=np.stack(sizes),
        colors=np.full((len(ids), 3), 160, dtype=np.uint8),
        valid=np.stack(valid),
    )


def load_navsim_log(root: str | Path, split: str, log_name: str) -> list[DrivingSample]:
    """All samples of one log (see the module docstring)."""
    root = Path(root)
    log_path = root / "navsim_logs" / split / f"{log_name}.pkl"
    with open(log_path, "rb") as handle:
        frames: list[dict] = pickle.load(handle)
    frames = sorted(frames, key=lambda f: f["timestamp"])
    blobs = root / "sensor_blobs" / split
    samples = []
    for index in range(NUM_HISTORY, len(frames) - NUM_FUTURE):
        window = frames[index - NUM_HISTORY : min(len(frames), index + NUM_FUTURE + 2)]
        current = frames[index]
        origin = _global_pose(current)
        times = np.array([(f["timestamp"] - current["timestamp"]) / 1e6 for f in window])
        poses = poses_to_local(np.stack([_global_pose(f) for f in window]), origin)
        poses[:, 2] = np.unwrap(poses[:, 2])
        timeline = TIMELINE_START_S + 0.1 * np.arange(TIMELINE_STEPS)
        ego_poses = np.stack([np.interp(timeline, times, poses[:, k]) for k in range(3)], -1)
        future = np.stack([np.interp(t, times, poses[:, k]) for t in POSE_TIMES_S for k in range(3)]).reshape(
            -1, 3
        )
        state = np.asarray(current["ego_dynamic_state"], dtype=np.float64)
        status = EgoStatus(
            velocity=(state[0], state[1]),
            acceleration=(state[2], state[3]),
            driving_command=_command(current.get("driving_command")),
        )
        paths = {}
        for frame, t in zip(window, times, strict=True):
            cam = (frame.get("cams") or {}).get(CAMERA)
            if cam is not None:
                paths[float(np.round(t * 2) / 2)] = blobs / cam["data_path"]
        samples.append(
            DrivingSample(
                token=current["token"],
                split=split,
                index=index,
                seed=-1,
                kind="navsim",
                road_map=None,
                agents=_agents(window, times, origin),
                ego_poses=ego_poses,
                ego_status=status,
                expert_trajectory=future,
                camera=ImageFileCamera(paths),
            )
        )
    return samples


def load_navsim_split(root: str | Path, split: str) -> list[DrivingSample]:
    """Samples of every log under ``<root>/navsim_logs/<split>``."""
    logs = sorted((Path(root) / "navsim_logs" / split).glob("*.pkl"))
    return [sample for log in logs for sample in load_navsim_log(root, split, log.stem)]
