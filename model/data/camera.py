"""Front-camera renderer (OpenCV): a pinhole camera on the ego, drawn from any ego pose, any size.

The ground is drawn by inverse perspective: every pixel below the horizon is a ray that meets the
ground plane at a known point, which is looked up (``cv2.remap``) in a bird's-eye raster of the
scene (grass, asphalt, lane markings, a world-fixed noise texture that shows motion). Above the
horizon is a sky gradient; the ground fades into haze with distance. Vehicles and static objects
are shaded 3D boxes (windows on vehicles, a shadow underneath), clipped at the near plane and
painted far to near. Frames up to 256 px wide are rendered at 2x and area-downsampled, so thin
markings survive.

The raster covers x in [-40, 170] m and |y| <= 85 m of the sample's frame (the ego at t = 0);
beyond it the ground is grass. Camera frame: x right, y down, z forward; mounted
``mount_forward_m`` ahead of the rear axle at height ``mount_height_m``, level, principal point at
``horizon_fraction`` of the image height.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

from model.data.agents import AgentTracks, time_index
from model.data.geometry import box_corners, to_local
from model.data.roads import RoadMap
from model.data.traffic_lights import LAMP_COLORS, POLE_SIZE, TrafficLights
from model.types import InvalidInputError

BEV_RESOLUTION_M = 0.2
BEV_X_RANGE_M = (-40.0, 170.0)
BEV_Y_RANGE_M = (-85.0, 85.0)
NOISE_TILE_PX = 384  # world-fixed asphalt/grass texture, tiled every 384 * BEV_RESOLUTION_M metres
MAX_GROUND_DISTANCE_M = 250.0

GRASS = np.array([76, 112, 58], dtype=np.uint8)
ASPHALT = np.array([92, 92, 96], dtype=np.uint8)
WHITE = (235, 235, 235)
YELLOW = (230, 190, 40)
HAZE = np.array([186, 198, 210], dtype=np.float32)
SKY_TOP = np.array([92, 140, 210], dtype=np.float32)
SKY_HORIZON = np.array([196, 214, 232], dtype=np.float32)


@dataclass(frozen=True)
class CameraModel:
    """Pinhole intrinsics and mounting for an image of ``height`` x ``width`` pixels."""

    height: int
    width: int
    horizontal_fov_deg: float = 90.0
    mount_forward_m: float = 1.5
    mount_height_m: float = 1.6
    horizon_fraction: float = 0.42

    @property
    def focal(self) -> float:
        return self.width / 2.0 / np.tan(np.radians(self.horizontal_fov_deg) / 2.0)

    @property
    def center(self) -> tuple[float, float]:
        return self.width / 2.0, self.horizon_fraction * self.height

    def ego_to_camera(self, points: np.ndarray) -> np.ndarray:
        """(..., 3) ego-frame points (x fwd, y left, z up) -> camera frame (x right, y down, z fwd)."""
        points = np.asarray(points, dtype=np.float64)
        return np.stack(
            [-points[..., 1], self.mount_height_m - points[..., 2], points[..., 0] - self.mount_forward_m], -1
        )

    def project_camera(self, points_cam: np.ndarray) -> np.ndarray:
        """(..., 3) camera-frame points -> (..., 2) pixel coordinates (u right, v down)."""
        cx, cy = self.center
        z = points_cam[..., 2]
        return np.stack(
            [cx + self.focal * points_cam[..., 0] / z, cy + self.focal * points_cam[..., 1] / z], -1
        )

    def project(self, points_ego: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixels (..., 2) and depths (...,) of ego-frame points; depth <= 0 means behind the camera."""
        cam = self.ego_to_camera(points_ego)
        with np.errstate(divide="ignore", invalid="ignore"):
            return self.project_camera(cam), cam[..., 2]

    def scaled(self, factor: int) -> CameraModel:
        return CameraModel(
            self.height * factor,
            self.width * factor,
            self.horizontal_fov_deg,
            self.mount_forward_m,
            self.mount_height_m,
            self.horizon_fraction,
        )


# ---------------------------------------------------------------------------------------------
# Bird's-eye raster of the static scene


def _to_pixels(points: np.ndarray) -> np.ndarray:
    col = (points[..., 0] - BEV_X_RANGE_M[0]) / BEV_RESOLUTION_M
    row = (BEV_Y_RANGE_M[1] - points[..., 1]) / BEV_RESOLUTION_M
    return np.stack([col, row], -1)


@lru_cache(maxsize=1)
def _noise_tile() -> np.ndarray:
    """A tileable (wrap-around) noise texture, float32, roughly in [-12, 12]."""
    rng = np.random.default_rng(1234)
    coarse = rng.normal(0.0, 1.0, (NOISE_TILE_PX // 8, NOISE_TILE_PX // 8)).astype(np.float32)
    coarse = np.tile(coarse, (3, 3))
    big = cv2.resize(coarse, (3 * NOISE_TILE_PX, 3 * NOISE_TILE_PX), interpolation=cv2.INTER_CUBIC)
    fine = rng.normal(0.0, 1.0, (NOISE_TILE_PX, NOISE_TILE_PX)).astype(np.float32)
    tile = big[NOISE_TILE_PX : 2 * NOISE_TILE_PX, NOISE_TILE_PX : 2 * NOISE_TILE_PX] * 6.0 + fine * 3.5
    return np.clip(tile, -12, 12)


@lru_cache(maxsize=1)
def _grass(rows: int, cols: int) -> np.ndarray:
    """An all-grass raster to copy (numpy's broadcast fill of RGB is slow)."""
    return np.ascontiguousarray(np.broadcast_to(GRASS, (rows, cols, 3)))


@lru_cache(maxsize=1)
def _raster_noise(rows: int, cols: int) -> tuple[np.ndarray, np.ndarray]:
    """The world-fixed texture over the raster, split into its positive and negative parts (uint8 x3)."""
    tile = _noise_tile()
    reps = (rows // NOISE_TILE_PX + 1, cols // NOISE_TILE_PX + 1)
    noise = np.tile(tile, reps)[:rows, :cols]
    brighter = np.repeat(np.clip(noise, 0, None).round().astype(np.uint8)[..., None], 3, axis=-1)
    darker = np.repeat(np.clip(-noise, 0, None).round().astype(np.uint8)[..., None], 3, axis=-1)
    return brighter, darker


def _dash(points: np.ndarray, on_m: float = 3.0, off_m: float = 6.0) -> list[np.ndarray]:
    steps = np.hypot(*np.diff(points, axis=0).T)
    s = np.concatenate([[0.0], np.cumsum(steps)])
    on = (s % (on_m + off_m)) < on_m
    pieces = np.split(np.arange(len(points)), np.flatnonzero(np.diff(on.astype(int))) + 1)
    return [points[idx] for idx in pieces if on[idx[0]] and len(idx) > 1]


def render_bev_raster(road_map: RoadMap) -> np.ndarray:
    """(rows, cols, 3) uint8 RGB bird's-eye raster of the road map (grass, asphalt, markings)."""
    rows = int((BEV_Y_RANGE_M[1] - BEV_Y_RANGE_M[0]) / BEV_RESOLUTION_M)
    cols = int((BEV_X_RANGE_M[1] - BEV_X_RANGE_M[0]) / BEV_RESOLUTION_M)
    shift = 3
    scale = float(1 << shift)
    image = _grass(rows, cols).copy()
    polygons = [np.round(_to_pixels(p) * scale).astype(np.int32) for p in road_map.drivable_polygons]
    cv2.fillPoly(image, polygons, ASPHALT.tolist(), lineType=cv2.LINE_8, shift=shift)
    thickness = max(1, int(round(0.18 / BEV_RESOLUTION_M)))
    for marking in road_map.markings:
        color = YELLOW if marking.color == "yellow" else WHITE
        pieces = _dash(marking.points) if marking.dashed else [marking.points]
        lines = [np.round(_to_pixels(p) * scale).astype(np.int32) for p in pieces]
        cv2.polylines(image, lines, False, color, thickness, lineType=cv2.LINE_AA, shift=shift)
    brighter, darker = _raster_noise(rows, cols)
    cv2.add(image, brighter, dst=image)  # saturating uint8 arithmetic
    cv2.subtract(image, darker, dst=image)
    return image


_RASTERS: OrderedDict[int, tuple[RoadMap, np.ndarray]] = OrderedDict()
_RASTER_LOCK = threading.Lock()
_RASTER_CACHE_SIZE = 4


def cached_bev_raster(road_map: RoadMap) -> np.ndarray:
    """``render_bev_raster`` with a small LRU cache (a raster is ~8 MB; samples do not keep one)."""
    key = id(road_map)
    with _RASTER_LOCK:
        hit = _RASTERS.get(key)
        if hit is not None and hit[0] is road_map:
            _RASTERS.move_to_end(key)
            return hit[1]
    raster = render_bev_raster(road_map)
    with _RASTER_LOCK:
        _RASTERS[key] = (road_map, raster)
        while len(_RASTERS) > _RASTER_CACHE_SIZE:
            _RASTERS.popitem(last=False)
    return raster


# ---------------------------------------------------------------------------------------------
# Per-resolution constants


@lru_cache(maxsize=16)
def _ground_rays(camera: CameraModel) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Ego-frame ground point (x, y) of every pixel in raster pixels, fog weights, the sky/haze image."""
    cx, cy = camera.center
    v, u = np.mgrid[0 : camera.height, 0 : camera.width].astype(np.float64) + 0.5
    below = v > cy + 1e-3
    with np.errstate(divide="ignore"):
        distance = np.where(below, camera.mount_height_m * camera.focal / np.maximum(v - cy, 1e-3), np.inf)
    ground = below & (distance < MAX_GROUND_DISTANCE_M)
    distance = np.minimum(distance, MAX_GROUND_DISTANCE_M)
    x = camera.mount_forward_m + distance
    y = -(u - cx) / camera.focal * distance
    fog = (1.0 - np.exp(-distance / 140.0)).astype(np.float32)
    fog[~ground] = 1.0
    frac = np.clip(v / max(cy, 1.0), 0.0, 1.0)[..., None].astype(np.float32)
    sky = SKY_TOP * (1 - frac) + SKY_HORIZON * frac
    sky[ground] = HAZE
    x_px = (x / BEV_RESOLUTION_M).astype(np.float32)
    y_px = (y / BEV_RESOLUTION_M).astype(np.float32)
    return x_px, y_px, fog[..., None], sky.astype(np.float32)


# ---------------------------------------------------------------------------------------------
# Boxes

# Box faces as corner indices (bottom 0-3: FL, RL, RR, FR; top 4-7). Vertical faces are ordered
# [bottom a, bottom b, top b, top a] so that bands (windows, stripes) can be cut from them.
_FACE_INDEX = np.array(
    [
        (0, 3, 7, 4),  # front
        (1, 2, 6, 5),  # rear
        (1, 0, 4, 5),  # left
        (2, 3, 7, 6),  # right
        (4, 5, 6, 7),  # top
    ]
)
_FACE_SHADE = np.array([0.78, 0.82, 0.66, 0.6, 1.0])
_NEAR_M = 0.15
_GLASS = (34, 40, 52)
_STRIPE = (245, 245, 245)
_SHADOW = (40, 40, 42)
_POLE = np.array([52.0, 54.0, 58.0])


def _clip_near(poly: np.ndarray, near: float) -> np.ndarray:
    """Sutherland-Hodgman clip of a camera-frame polygon (K, 3) against z >= near."""
    out = []
    count = len(poly)
    for i in range(count):
        a, b = poly[i], poly[(i + 1) % count]
        a_in, b_in = a[2] >= near, b[2] >= near
        if a_in:
            out.append(a)
        if a_in != b_in:
            t = (near - a[2]) / (b[2] - a[2])
            out.append(a + t * (b - a))
    return np.array(out) if out else np.zeros((0, 3))


def _fill(image: np.ndarray, camera: CameraModel, poly_cam: np.ndarray, color) -> None:
    if poly_cam[:, 2].min() < _NEAR_M:
        poly_cam = _clip_near(poly_cam, _NEAR_M)
        if len(poly_cam) < 3:
            return
    pixels = camera.project_camera(poly_cam)
    limit = 8.0 * (camera.width + camera.height)
    pixels = np.clip(pixels, -limit, limit)
    cv2.fillPoly(image, [np.round(pixels * 16).astype(np.int32)], color, lineType=cv2.LINE_AA, shift=4)


def _bands(quads: np.ndarray, low: float, high: float, inset: float = 0.08) -> np.ndarray:
    """(..., 4, 3) horizontal bands of vertical faces [ba, bb, tb, ta] between relative heights."""
    q0, q1, q2, q3 = quads[..., 0, :], quads[..., 1, :], quads[..., 2, :], quads[..., 3, :]
    ba, bb = q0 + inset * (q1 - q0), q1 + inset * (q0 - q1)
    ta, tb = q3 + inset * (q2 - q3), q2 + inset * (q3 - q2)
    return np.stack(
        [ba + low * (ta - ba), bb + low * (tb - bb), bb + high * (tb - bb), ba + high * (ta - ba)], -2
    )


def _draw_boxes(
    image: np.ndarray, camera: CameraModel, pose: np.ndarray, agents: AgentTracks, step: int
) -> None:
    """Shaded 3D boxes of all agents at timeline ``step``, seen from ego ``pose``, far to near."""
    if len(agents) == 0:
        return
    centers = to_local(agents.poses[:, step, :2], pose)
    distance = np.hypot(centers[:, 0], centers[:, 1])
    visible = np.flatnonzero((centers[:, 0] > -12.0) & (distance < 160.0))
    if len(visible) == 0:
        return
    centers, headings = centers[visible], agents.poses[visible, step, 2] - pose[2]
    sizes, colors_rgb = agents.sizes[visible], agents.colors[visible].astype(np.float64)
    base = box_corners(centers, headings, sizes[:, 0], sizes[:, 1])  # (A, 4, 2)
    ground = np.zeros(base.shape[:-1] + (1,))
    top = np.broadcast_to(sizes[:, 2, None, None], ground.shape)
    cam = camera.ego_to_camera(
        np.concatenate([np.concatenate([base, ground], -1), np.concatenate([base, top], -1)], 1)
    )
    quads = cam[:, _FACE_INDEX]  # (A, 5, 4, 3)
    face_centers = quads.mean(-2)
    normals = np.cross(quads[..., 1, :] - quads[..., 0, :], quads[..., 2, :] - quads[..., 0, :])
    outward = np.sign(np.einsum("afd,afd->af", normals, face_centers - cam.mean(1, keepdims=True)))
    facing = np.einsum("afd,afd->af", normals * outward[..., None], face_centers) < 0
    facing &= quads[..., 2].max(-1) > _NEAR_M
    shadows = camera.ego_to_camera(
        np.concatenate(
            [box_corners(centers, headings, sizes[:, 0] + 0.6, sizes[:, 1] + 0.5), ground + 0.01], -1
        )
    )
    glass = _bands(quads[:, :4], 0.55, 0.9)
    stripe = _bands(quads[:, :4], 0.35, 0.65)
    agent_idx, face_idx = np.nonzero(facing)
    depth = face_centers[agent_idx, face_idx, 2]
    order = np.argsort(-depth)
    agent_idx, face_idx = agent_idx[order], face_idx[order]
    is_vehicle = np.array([agents.kinds[i] == "vehicle" for i in visible])
    is_light = np.array([agents.kinds[i] == "light" for i in visible])
    lamp = _bands(quads[:, :4], 0.72, 0.95, inset=0.15)
    # Everything to paint, far to near: shadows first (they lie on the ground), then each face
    # followed by its window (vehicles) or reflective stripe (static objects).
    polygons = [shadows[a] for a in np.argsort(-distance[visible])]
    colors = [_SHADOW] * len(polygons)
    for a, f in zip(agent_idx, face_idx, strict=True):
        polygons.append(quads[a, f])
        if is_light[a]:  # a signal column: dark body, its lamp lit in the current colour
            colors.append(tuple((_POLE * _FACE_SHADE[f]).tolist()))
            if f < 4:
                polygons.append(lamp[a, f])
                colors.append(tuple(colors_rgb[a].tolist()))
            continue
        colors.append(tuple((colors_rgb[a] * _FACE_SHADE[f]).tolist()))
        if f < 4:
            polygons.append(glass[a, f] if is_vehicle[a] else stripe[a, f])
            colors.append(_GLASS if is_vehicle[a] else _STRIPE)
    if not polygons:
        return
    stacked = np.stack(polygons)  # (P, 4, 3), camera frame
    needs_clip = stacked[..., 2].min(-1) < _NEAR_M
    with np.errstate(divide="ignore", invalid="ignore"):
        pixels = camera.project_camera(stacked)
    limit = 8.0 * (camera.width + camera.height)
    fixed = np.round(np.clip(pixels, -limit, limit) * 16).astype(np.int32)
    for k, color in enumerate(colors):
        if needs_clip[k]:
            _fill(image, camera, stacked[k], color)
        else:
            cv2.fillPoly(image, [fixed[k]], color, lineType=cv2.LINE_AA, shift=4)


# ---------------------------------------------------------------------------------------------
# Frames


def _with_signals(agents: AgentTracks, lights: TrafficLights, step: int) -> AgentTracks:
    """A one-step AgentTracks of the agents at ``step`` plus the signal columns, lamps in their state."""
    count = len(lights)
    state = lights.states[:, int(np.clip(step, 0, lights.states.shape[1] - 1))]
    poles = AgentTracks(
        ids=tuple(f"signal_{i}" for i in lights.ids),
        kinds=("light",) * count,
        poses=lights.poles[:, None, :],
        velocities=np.zeros((count, 1, 2)),
        sizes=np.tile(np.array(POLE_SIZE, dtype=np.float64), (count, 1)),
        colors=LAMP_COLORS[state],
    )
    if len(agents) == 0:
        return poles
    return AgentTracks(
        ids=agents.ids + poles.ids,
        kinds=agents.kinds + poles.kinds,
        poses=np.concatenate([agents.poses[:, step : step + 1], poles.poses]),
        velocities=np.concatenate([agents.velocities[:, step : step + 1], poles.velocities]),
        sizes=np.concatenate([agents.sizes, poles.sizes]),
        colors=np.concatenate([agents.colors, poles.colors]),
    )


def render_view(
    road_map: RoadMap,
    agents: AgentTracks,
    pose: np.ndarray,
    time_s: float,
    height: int,
    width: int,
    lights: TrafficLights | None = None,
) -> np.ndarray:
    """(H, W, 3) uint8 RGB front-camera view from ego pose ``pose`` at ``time_s`` on the timeline
    (with the signal columns of ``lights``, if any)."""
    if not (8 <= height <= 4096 and 8 <= width <= 4096):
        raise InvalidInputError("size", f"image size {height}x{width} must be within 8..4096 pixels per side")
    factor = 2 if width <= 256 else 1  # supersample small frames
    camera = CameraModel(height, width).scaled(factor)
    gx, gy, fog, sky = _ground_rays(camera)  # gx, gy in raster pixels
    c, s = np.float32(np.cos(pose[2])), np.float32(np.sin(pose[2]))
    map_x = (c * gx - s * gy) + np.float32((pose[0] - BEV_X_RANGE_M[0]) / BEV_RESOLUTION_M)
    map_y = np.float32((BEV_Y_RANGE_M[1] - pose[1]) / BEV_RESOLUTION_M) - (s * gx + c * gy)
    raster = cached_bev_raster(road_map)
    ground = cv2.remap(
        raster, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=GRASS.tolist()
    )
    image: np.ndarray = ground.astype(np.float32)
    image -= sky
    image *= 1.0 - fog
    image += sky
    image = np.clip(image, 0, 255).astype(np.uint8)
    step = int(np.clip(time_index(time_s), 0, agents.poses.shape[1] - 1)) if len(agents) else 0
    if lights is not None and len(lights):
        _draw_boxes(image, camera, pose, _with_signals(agents, lights, time_index(time_s)), 0)
    else:
        _draw_boxes(image, camera, pose, agents, step)
    if factor > 1:
        image = cv2.resize(image, (width, height), interpolation=cv2.INTER_AREA)
    return image


class SceneCamera:
    """The ``FrameSource`` of a procedural sample: renders its scene from any pose and time."""

    def __init__(
        self,
        road_map: RoadMap,
        agents: AgentTracks,
        ego_poses: np.ndarray,
        lights: TrafficLights | None = None,
    ) -> None:
        self.road_map = road_map
        self.agents = agents
        self.ego_poses = ego_poses
        self.lights = lights

    def frames(self, times_s, poses, height: int, width: int) -> np.ndarray:
        if poses is None:
            poses = self.ego_poses[[time_index(t) for t in times_s]]
        poses = np.asarray(poses, dtype=np.float64)
        if poses.shape != (len(times_s), 3):
            raise ValueError(f"expected {len(times_s)} poses of [x, y, heading], got {list(poses.shape)}")
        return np.stack(
            [
                render_view(self.road_map, self.agents, pose, t, height, width, self.lights)
                for t, pose in zip(times_s, poses, strict=True)
            ]
        )
