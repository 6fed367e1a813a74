"""The worker's VAE decode runtime (``WORLDDRIVE_SIMULATION_DECODE_RUNTIME``): chosen at start-up with
``model.export.decode.choose_decoder``, logged, and the videos within one uint8 level of PyTorch's (the
bound ``choose_decoder`` checks: 1e-4 on [-1, 1] frames)."""

from __future__ import annotations

import logging
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import torch

from model.export import decode
from tools.bench.faults import WorkerPool
from tools.testkit import sample_input
from worker.jobs import JobSpec, JobStatus
from worker.loop import SimulationWorker, WorkerOptions
from worker.queue import open_queue
from worker.runner import ModelRunner
from worker.video import decode_mp4
from worlddrive.settings import Settings

STEPS = 2


@pytest.fixture(autouse=True, scope="module")
def one_torch_thread() -> Iterator[None]:
    """One intra-op thread, as the worker runs (WORLDDRIVE_SIMULATION_WORKER_THREADS): on a shared
    2-core machine two spinning threads make every decode several times slower."""
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


@pytest.fixture(scope="module")
def export_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("decode-export")


@pytest.fixture(scope="module")
def model():
    from model.worlddrive import WorldDrive

    return WorldDrive.from_preset("cpu", seed=0)


def runner_on(model, setting: str, export_dir: Path) -> ModelRunner:
    """A runner of the module's model (one at a time: the choice is the model's decode_runtime)."""
    runner = ModelRunner(model)
    runner.choose_decode_runtime(setting, None if setting == "torch" else export_dir)
    return runner


@pytest.fixture(scope="module")
def torch_videos(model, export_dir: Path) -> np.ndarray:
    return videos(runner_on(model, "torch", export_dir))


def job(seed: int) -> tuple[JobSpec, object]:
    return JobSpec("cpu", 64, 128, STEPS, seed, fps=2.0), sample_input(64, 128, seed)


def videos(runner: ModelRunner, seeds: tuple[int, ...] = (1, 2)) -> np.ndarray:
    specs, inputs = zip(*(job(seed) for seed in seeds), strict=True)
    return runner(list(specs), list(inputs), lambda *_: None)


def test_auto_picks_the_fastest_decoder_that_passed_and_logs_it(model, export_dir, torch_videos, caplog):
    with caplog.at_level(logging.INFO, logger="worker.runner"):
        runner = runner_on(model, "auto", export_dir)
    choice = runner.decode_choice
    assert choice is not None and set(choice.candidates) == {"torch", "openvino", "onnxruntime"}
    passed = {n: c for n, c in choice.candidates.items() if c["status"] in ("chosen", "ok")}
    assert choice.name == min(passed, key=lambda n: passed[n]["median_ms"]), choice.summary()
    assert (runner.model.decode_runtime is None) == (choice.name == "torch")  # PyTorch where faster
    for name, report in choice.candidates.items():
        if name != "torch" and report["status"] != "missing":
            assert report["status"] in ("chosen", "ok") and report["max_abs_diff"] <= decode.DECODE_TOLERANCE
    assert any(r.getMessage().startswith(f"VAE decode on {choice.name}; ") for r in caplog.records)
    batch = videos(runner)
    assert batch.shape == (2, 9, 64, 128, 3) and batch.dtype == np.uint8
    assert np.abs(batch.astype(int) - torch_videos.astype(int)).max() <= 1


@pytest.mark.parametrize("name", ["onnxruntime", "openvino"])
def test_a_named_decoder_decodes_within_one_level_of_pytorch(model, export_dir, torch_videos, name):
    pytest.importorskip(name)
    runner = runner_on(model, name, export_dir)
    assert runner.decode_choice is not None and runner.decode_choice.name == name  # used, faster or not
    assert runner.model.decode_runtime is not None
    assert np.abs(videos(runner).astype(int) - torch_videos.astype(int)).max() <= 1


def test_a_decoder_that_is_not_installed_leaves_pytorch(model, export_dir, monkeypatch):
    monkeypatch.setitem(sys.modules, "openvino", None)  # what `import openvino` sees when not installed
    runner = runner_on(model, "openvino", export_dir)
    assert runner.decode_choice is not None and runner.decode_choice.name == "torch"
    assert runner.decode_choice.candidates["openvino"]["status"] == "missing"
    assert runner.model.decode_runtime is None  # simulate decodes with model.vae.decode


@pytest.mark.slow
def test_a_worker_process_with_auto_stores_a_9_frame_video_like_pytorchs(export_dir, tmp_path):
    """``worlddrive worker --decode-runtime auto``: the choice is logged at start-up, the job's MP4
    decodes to 9 frames, and it matches the MP4 of the same job decoded by PyTorch (the model the
    worker loads: the shipped checkpoint when there is one, else the seeded random init)."""
    url = f"sqlite:///{tmp_path / 'jobs.db'}"
    queue = open_queue(url, tmp_path)
    pool = WorkerPool(url, tmp_path, "unused:", 30.0, tmp_path)
    try:
        job_id = queue.submit(*job(3))[0].id
        name = pool.spawn(("--decode-runtime", "auto", "--export-dir", str(export_dir)))
        pool.wait_ready(name, timeout_s=300)
        log = pool.logs[name].read_text()
        assert "VAE decode on " in log and "WORLDDRIVE_SIMULATION_DECODE_RUNTIME=auto" in log, log[-3000:]
        done = _wait(queue, job_id)
        assert done.status is JobStatus.SUCCEEDED, done
        frames, fps, codec = decode_mp4(queue.read_video(job_id))
        assert frames.shape == (9, 64, 128, 3) and codec == "h264" and fps == pytest.approx(2.0)
    finally:
        pool.stop_all()
    # The same job decoded by PyTorch, through the same worker loop and video encoder.
    reference_queue = open_queue(f"sqlite:///{tmp_path / 'reference.db'}", tmp_path / "reference")
    reference_id = reference_queue.submit(*job(3))[0].id
    reference_runner = ModelRunner.load(Settings(_env_file=None).resolved_checkpoint(), "cpu", 0)
    SimulationWorker(reference_queue, reference_runner, "torch", WorkerOptions(max_batch=1)).run_once()
    reference, _, _ = decode_mp4(reference_queue.read_video(reference_id))
    difference = np.abs(frames.astype(int) - reference.astype(int))
    assert difference.mean() < 1.0, f"mean {difference.mean():.3f}, max {difference.max()}"
    queue.close()
    reference_queue.close()


def _wait(queue, job_id: str, timeout_s: float = 180.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        current = queue.get(job_id)
        if current.status.terminal:
            return current
        time.sleep(0.1)
    raise AssertionError(f"job {job_id} not done after {timeout_s} s: {queue.get(job_id)}")
