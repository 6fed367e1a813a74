"""Helpers of the service tests: frames, form fields, settings independent of the environment."""

from __future__ import annotations

import io
import json
import tempfile

import numpy as np
from fastapi.testclient import TestClient
from PIL import Image

from service.app import create_app
from worlddrive.settings import Settings

EGO = {"velocity": [8.0, 0.0], "acceleration": [0.3, 0.0], "driving_command": "straight"}
# A budget no loaded CI machine misses, so functional tests never see load shedding.
GENEROUS_BUDGET_MS = 60_000.0


def image_bytes(seed: int, size: tuple[int, int] = (90, 160), fmt: str = "JPEG") -> bytes:
    """A random RGB image of ``size`` (H, W), encoded as ``fmt``."""
    pixels = np.random.default_rng(seed).integers(0, 256, (*size, 3), dtype=np.uint8)
    buffer = io.BytesIO()
    Image.fromarray(pixels).save(buffer, fmt)
    return buffer.getvalue()


def frame_files(blobs: list[bytes] | None = None) -> list[tuple[str, tuple[str, bytes, str]]]:
    blobs = blobs if blobs is not None else [image_bytes(i) for i in range(4)]
    return [("frames", (f"frame{i}.jpg", blob, "image/jpeg")) for i, blob in enumerate(blobs)]


def form(ego: dict | str | None = None, k: int | str | None = None) -> dict[str, str]:
    data = {"ego_status": ego if isinstance(ego, str) else json.dumps(ego or EGO)}
    if k is not None:
        data["k"] = str(k)
    return data


def settings_for_tests(**overrides: object) -> Settings:
    """Settings for tests, independent of the developer's WORLDDRIVE_* environment."""
    values: dict[str, object] = {
        "checkpoint": None,
        "max_batch_size": 2,
        "latency_budget_ms": GENEROUS_BUDGET_MS,
        "max_queue_size": 64,
        "api_keys": (),
        "max_body_bytes": 2 * 1024 * 1024,
        "max_image_pixels": 1000 * 1000,
        "warmup": True,
        # fp32 eager: exact comparisons hold on every CPU (test_operations covers bf16 and TorchScript,
        # test_plan_runtime the other runtimes and auto, the default, whose choice takes seconds).
        "autocast_bf16": False,
        "plan_runtime": "torch",
        "simulation_decode_runtime": "torch",
        "drain_timeout_s": 5.0,
        # The /simulate component: a throwaway SQLite queue, no worker process.
        "data_dir": tempfile.mkdtemp(prefix="worlddrive-service-test-"),
        "simulation_worker": "off",
    }
    values.update(overrides)
    return Settings(_env_file=None, **values)


def make_client(model, **overrides: object) -> TestClient:
    """An app around ``model`` with other settings; use as a context manager to run its lifespan."""
    return TestClient(create_app(settings_for_tests(**overrides), model=model))
