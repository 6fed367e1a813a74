"""Request bodies of the load generator, encoded before a run so that it spends its time sending.

A ``/plan`` body is a multipart form of four JPEG history frames (oldest first), ``ego_status`` and
``k``; a ``/simulate`` body carries the same frames and a trajectory (plus ``steps`` and ``seed``).
Two sources of frames:

- ``benchmark_workload``: scenes of the procedural benchmark (``worlddrive loadtest``, Locust), with
  their ego status and expert trajectory;
- ``synthetic_workload``: one synthetic road scene and a fixed ego status (``worlddrive bench
  plan``), the same bytes on every run and machine.
"""

from __future__ import annotations

import io
import json
import uuid
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from model.types import NUM_HISTORY_FRAMES

DEFAULT_SPLIT = "test"
SYNTHETIC_EGO_STATUS: dict[str, Any] = {
    "velocity": [8.0, 0.0],
    "acceleration": [0.0, 0.0],
    "driving_command": "straight",
}


@dataclass(frozen=True)
class EncodedRequest:
    """One ready-to-send POST body and the scene it came from."""

    body: bytes
    content_type: str
    scene: str


@dataclass(frozen=True)
class Workload:
    """The bodies the generator cycles through, per endpoint (``simulate`` may be empty)."""

    plan: tuple[EncodedRequest, ...]
    simulate: tuple[EncodedRequest, ...] = ()

    def plan_request(self, number: int) -> EncodedRequest:
        return self.plan[number % len(self.plan)]

    def simulate_request(self, number: int) -> EncodedRequest:
        return self.simulate[number % len(self.simulate)]


def encode_jpeg(image: np.ndarray, quality: int = 90) -> bytes:
    """JPEG bytes of an RGB uint8 image."""
    import cv2

    ok, encoded = cv2.imencode(
        ".jpg", np.ascontiguousarray(image[..., ::-1]), [cv2.IMWRITE_JPEG_QUALITY, quality]
    )
    if not ok:
        raise ValueError("JPEG encoding failed")
    return encoded.tobytes()


def multipart_body(frames: Sequence[bytes], fields: Mapping[str, str]) -> tuple[bytes, str]:
    """A multipart/form-data body of JPEG ``frames`` parts then plain ``fields``, and its Content-Type."""
    boundary = uuid.uuid4().hex
    out = io.BytesIO()
    for index, frame in enumerate(frames):
        out.write(
            f'--{boundary}\r\nContent-Disposition: form-data; name="frames"; filename="f{index}.jpg"\r\n'
            "Content-Type: image/jpeg\r\n\r\n".encode()
        )
        out.write(frame)
        out.write(b"\r\n")
    for name, value in fields.items():
        out.write(
            f'--{boundary}\r\nContent-Disposition: form-data; name="{name}"\r\n\r\n{value}\r\n'.encode()
        )
    out.write(f"--{boundary}--\r\n".encode())
    return out.getvalue(), f"multipart/form-data; boundary={boundary}"


def multipart_plan_body(frames: Sequence[bytes], ego_status: Mapping[str, Any], k: int) -> tuple[bytes, str]:
    """A ``/plan`` body and its Content-Type."""
    return multipart_body(frames, {"ego_status": json.dumps(ego_status), "k": str(k)})


def multipart_simulate_body(
    frames: Sequence[bytes], trajectory: np.ndarray, steps: int | None, seed: int | None
) -> tuple[bytes, str]:
    """A ``/simulate`` body and its Content-Type (``steps``/``seed`` left out when None)."""
    fields = {"trajectory": json.dumps(np.round(np.asarray(trajectory, dtype=float), 4).tolist())}
    if steps is not None:
        fields["steps"] = str(steps)
    if seed is not None:
        fields["seed"] = str(seed)
    return multipart_body(frames, fields)


def ego_status_json(sample: Any) -> dict[str, Any]:
    """The ``ego_status`` field of a benchmark sample (``model.data`` DrivingSample), as the API takes it."""
    status = sample.ego_status
    return {
        "velocity": [round(float(v), 4) for v in status.velocity],
        "acceleration": [round(float(a), 4) for a in status.acceleration],
        "driving_command": status.driving_command,
    }


def example_frames(height: int = 256, width: int = 512, seed: int = 0) -> list[bytes]:
    """Four JPEG frames (quality 95) of a synthetic road scene (sky, ground, lane marks), oldest first."""
    import cv2

    frames = []
    for index in range(NUM_HISTORY_FRAMES):
        rng = np.random.default_rng(seed + index)
        image = np.zeros((height, width, 3), dtype=np.uint8)
        image[: height // 2] = (135, 180, 235)
        image[height // 2 :] = (90, 90, 90)
        for offset in (-0.35, 0.35):
            x0 = int(width * (0.5 + offset * 0.1))
            x1 = int(width * (0.5 + offset))
            cv2.line(image, (x0, height // 2), (x1, height - 1), (240, 240, 240), max(2, width // 150))
        noise = rng.integers(0, 12, image.shape, dtype=np.uint8)
        frames.append(encode_jpeg(image + noise, quality=95))
    return frames


def synthetic_workload(
    k: int = 5, frame_height: int = 256, frame_width: int = 512, seed: int = 0
) -> Workload:
    """One ``/plan`` body: ``example_frames`` and ``SYNTHETIC_EGO_STATUS``; no ``/simulate`` bodies."""
    frames = example_frames(frame_height, frame_width, seed)
    body, content_type = multipart_plan_body(frames, SYNTHETIC_EGO_STATUS, k)
    return Workload(plan=(EncodedRequest(body, content_type, "synthetic"),))


def benchmark_workload(
    scenes: int = 4,
    k: int = 5,
    simulate_steps: int | None = None,
    frame_height: int = 256,
    frame_width: int = 512,
    split: str = DEFAULT_SPLIT,
    seed: int = 0,
) -> Workload:
    """Bodies from the first ``scenes`` samples of the procedural benchmark's ``split``."""
    from model.data.generate import make_sample

    if scenes < 1:
        raise ValueError("need at least one scene")
    plan, simulate = [], []
    for index in range(scenes):
        sample = make_sample(split, index)
        frames = [encode_jpeg(frame) for frame in sample.history_frames(frame_height, frame_width)]
        body, content_type = multipart_plan_body(frames, ego_status_json(sample), k)
        plan.append(EncodedRequest(body, content_type, sample.token))
        body, content_type = multipart_simulate_body(
            frames, sample.expert_trajectory, simulate_steps, seed + index
        )
        simulate.append(EncodedRequest(body, content_type, sample.token))
    return Workload(tuple(plan), tuple(simulate))
