"""Request bodies of the load test, built once from procedural-benchmark scenes (real frame sizes).

``/plan`` bodies carry a scene's four history frames (JPEG) and its ego status; ``/simulate`` bodies
carry the same frames and the scene's expert trajectory. Bodies are encoded before the run so the
generator spends its time sending, not encoding.
"""

from __future__ import annotations

import json
from dataclasses import dataclass

import cv2
import numpy as np

from tools.loadtest.loadgen import multipart_body, multipart_plan_body

DEFAULT_SPLIT = "test"


@dataclass(frozen=True)
class EncodedRequest:
    """One ready-to-send POST body."""

    body: bytes
    content_type: str
    scene: str


@dataclass(frozen=True)
class Workload:
    """The bodies the generator cycles through, per endpoint."""

    plan: tuple[EncodedRequest, ...]
    simulate: tuple[EncodedRequest, ...]

    def plan_request(self, number: int) -> EncodedRequest:
        return self.plan[number % len(self.plan)]

    def simulate_request(self, number: int) -> EncodedRequest:
        return self.simulate[number % len(self.simulate)]


def encode_jpeg(image: np.ndarray, quality: int = 90) -> bytes:
    """JPEG bytes of an RGB uint8 image."""
    ok, encoded = cv2.imencode(
        ".jpg", np.ascontiguousarray(image[..., ::-1]), [cv2.IMWRITE_JPEG_QUALITY, quality]
    )
    if not ok:
        raise ValueError("JPEG encoding failed")
    return encoded.tobytes()


def multipart_simulate_body(
    frames: list[bytes], trajectory: np.ndarray, steps: int | None, seed: int | None
) -> tuple[bytes, str]:
    """A multipart/form-data ``/simulate`` body and its Content-Type."""
    fields = {"trajectory": json.dumps(np.round(np.asarray(trajectory, dtype=float), 4).tolist())}
    if steps is not None:
        fields["steps"] = str(steps)
    if seed is not None:
        fields["seed"] = str(seed)
    return multipart_body(frames, fields)


def ego_status_json(sample) -> dict[str, object]:
    """The ``ego_status`` field of a benchmark sample, as the API takes it."""
    status = sample.ego_status
    return {
        "velocity": [round(float(v), 4) for v in status.velocity],
        "acceleration": [round(float(a), 4) for a in status.acceleration],
        "driving_command": status.driving_command,
    }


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
