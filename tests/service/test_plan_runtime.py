"""``WORLDDRIVE_PLAN_RUNTIME`` in the service: the start-up choice, what ``/info`` and the log say, and the
fallbacks. A runtime that is not installed, whose export directory cannot be written, or whose graphs
fail the parity check never serves: ``/plan`` answers with torch's plans. A corrupt export is rebuilt,
not served. A runtime that passes serves torch's plans within the parity bounds, over real HTTP.

One export directory is shared by the module (exports of the cpu preset take seconds); tests that
break an export work on a copy of it.
"""

from __future__ import annotations

import json
import logging
import shutil
import sys
import threading
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
from fastapi.testclient import TestClient
from service_testkit import EGO, frame_files, make_client, settings_for_tests

from model.export import manifest, parity, runtimes
from service.app import create_app
from tests.live_server import live_server

pytest.importorskip("onnxruntime")

K = 5
# The JSON answer rounds poses to 1e-4 m and rewards to 1e-5: the parity bounds plus that rounding.
POSE_BOUND = parity.TRAJECTORY_TOLERANCE_M + 1e-4
REWARD_BOUND = parity.REWARD_TOLERANCE + 1e-5
SERVICE_LOG = "service.plan.service"


@pytest.fixture(scope="module")
def export_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("plan-export")


def post_plan(client: TestClient | httpx.Client, seed: int = 0) -> dict:
    files = [("frames", (name, blob, kind)) for _, (name, blob, kind) in frame_files()]
    ego = dict(EGO, velocity=[6.0 + seed, 0.0])
    response = client.post("/plan", files=files, data={"ego_status": json.dumps(ego), "k": str(K)})
    assert response.status_code == 200, response.text
    return response.json()


@pytest.fixture(scope="module")
def torch_answers(model) -> list[dict]:
    """What eager fp32 PyTorch answers (the reference of every test here), for two requests."""
    with make_client(model, plan_runtime="torch") as client:
        info = client.get("/info").json()["model"]["plan_runtime"]
        assert info["runtime"] == "torch" and info["export_root"] is None
        return [post_plan(client, seed) for seed in range(2)]


def assert_same_plans(answer: dict, reference: dict) -> None:
    """The parity rule on two JSON answers: the same candidates in the same order, rewards and the
    selection the same, within the bounds."""
    poses = np.array([c["poses"] for c in answer["candidates"]])
    expected = np.array([c["poses"] for c in reference["candidates"]])
    assert poses.shape == expected.shape == (K, 8, 3)
    assert np.abs(poses - expected).max() <= POSE_BOUND
    rewards = np.array([c["reward"] for c in answer["candidates"]])
    assert np.abs(rewards - [c["reward"] for c in reference["candidates"]]).max() <= REWARD_BOUND
    assert answer["selected"] == reference["selected"]


def plan_runtime_info(client: TestClient | httpx.Client) -> dict:
    return client.get("/info").json()["model"]["plan_runtime"]


def candidates(info: dict) -> dict[str, dict]:
    return {c["name"]: c for c in info["candidates"]}


def test_auto_serves_the_fastest_runtime_that_passed_and_says_why(model, export_dir, torch_answers, caplog):
    with (
        caplog.at_level(logging.INFO, logger=SERVICE_LOG),
        make_client(model, plan_runtime="auto", export_dir=export_dir) as client,
    ):
        assert client.get("/readyz").status_code == 200
        info = plan_runtime_info(client)
        by_name = candidates(info)
        assert info["setting"] == "auto" and info["export_root"] == str(export_dir)
        assert {"torch", "torchscript", "onnxruntime", "openvino"} <= set(by_name)
        assert by_name[info["runtime"]]["status"] == "chosen" and by_name[info["runtime"]]["reason"]
        assert all(c["status"] in ("chosen", "ok", "missing") for c in by_name.values()), by_name
        timed = {name: c["median_ms"] for name, c in by_name.items() if c["median_ms"] is not None}
        assert {"torch", "torchscript"} <= set(timed)  # every candidate that passed was timed
        if info["runtime"] != "mixed":
            assert timed[info["runtime"]] == min(timed.values())
        for name in runtimes.EXPORTED:
            if by_name[name]["status"] != "missing":
                assert by_name[name]["parity"]["passed"] and by_name[name]["parity"]["scenes"] == 4
        # The batcher learnt the chosen runtime's batch times (the calibration ran after the choice).
        assert set(client.get("/info").json()["batching"]["batch_exec_ms"]) == {"1", "2"}
        for seed, reference in enumerate(torch_answers):
            assert_same_plans(post_plan(client, seed), reference)
    summary = next(r.getMessage() for r in caplog.records if r.getMessage().startswith("plan runtime "))
    assert summary.startswith(f"plan runtime {info['runtime']}; ")
    for name, report in by_name.items():
        assert f"{name}: {report['status']}" in summary  # every candidate's outcome, medians included
    ready = [r.getMessage() for r in caplog.records if r.getMessage().startswith("plan ready in")]
    assert ready and f" on {info['runtime']}:" in ready[-1]


def test_a_forced_runtime_serves_the_plans_of_torch_over_real_http(model, export_dir, torch_answers):
    settings = settings_for_tests(plan_runtime="onnxruntime", export_dir=export_dir)
    with live_server(create_app(settings, model=model)) as base, httpx.Client(base_url=base) as client:
        info = plan_runtime_info(client)
        by_name = candidates(info)
        assert info["runtime"] == "onnxruntime" and info["describe"]["precision"] == "fp32"
        assert info["describe"]["providers"] == ["CPUExecutionProvider"]
        assert by_name["onnxruntime"]["parity"]["passed"]
        assert by_name["torch"]["status"] == "ok" and by_name["torch"]["median_ms"] is None  # the fallback
        for seed, reference in enumerate(torch_answers):
            answer = post_plan(client, seed)
            assert answer["timing_ms"]["encoders"] > 0
            assert_same_plans(answer, reference)


def test_a_runtime_that_is_not_installed_falls_back_to_torch(
    model, export_dir, torch_answers, monkeypatch, caplog
):
    monkeypatch.setitem(sys.modules, "openvino", None)  # what `import openvino` sees when not installed
    with (
        caplog.at_level(logging.INFO, logger=SERVICE_LOG),
        make_client(model, plan_runtime="openvino", export_dir=export_dir) as client,
    ):
        info = plan_runtime_info(client)
        assert info["runtime"] == "torch" and candidates(info)["torch"]["reason"].startswith("the fallback")
        report = candidates(info)["openvino"]
        assert report["status"] == "missing" and "not installed" in report["reason"]
        assert client.get("/readyz").status_code == 200
        assert_same_plans(post_plan(client), torch_answers[0])
    warning = next(
        r for r in caplog.records if "WORLDDRIVE_PLAN_RUNTIME=openvino is not serving" in r.getMessage()
    )
    assert warning.levelno == logging.WARNING and "missing" in warning.getMessage()


def test_an_export_directory_that_cannot_be_written_falls_back_to_torch(model, tmp_path, torch_answers):
    blocker = tmp_path / "a-file"
    blocker.write_text("not a directory")
    with make_client(model, plan_runtime="onnxruntime", export_dir=blocker / "export") as client:
        info = plan_runtime_info(client)
        report = candidates(info)["onnxruntime"]
        assert info["runtime"] == "torch"
        assert report["status"] == "failed_load" and "Error" in report["reason"], report
        assert_same_plans(post_plan(client), torch_answers[0])


def copy_export(model, export_dir: Path, tmp_path: Path) -> tuple[Path, dict]:
    """A private copy of the module's onnxruntime export (the tests below break it), and its key."""
    source = runtimes.ensure_export(model, "onnxruntime", export_dir).directory
    shutil.copytree(source, tmp_path / "onnxruntime")
    key = manifest.export_key(model, "onnxruntime", runtimes._version("onnxruntime"))
    assert manifest.check_export(tmp_path / "onnxruntime", key).valid
    return tmp_path / "onnxruntime", key


def test_a_corrupt_export_is_rebuilt_not_served(model, export_dir, tmp_path, torch_answers):
    directory, key = copy_export(model, export_dir, tmp_path)
    graph = directory / "planner.onnx"
    data = bytearray(graph.read_bytes())
    data[len(data) // 2 : len(data) // 2 + 64] = bytes(64)  # 64 bytes of its weights zeroed
    graph.write_bytes(bytes(data))
    assert "corrupt" in manifest.check_export(directory, key).reason
    with make_client(model, plan_runtime="onnxruntime", export_dir=tmp_path) as client:
        info = plan_runtime_info(client)
        assert info["runtime"] == "onnxruntime" and info["describe"]["export_rebuilt"] is True
        assert manifest.check_export(directory, key).valid  # the rebuilt export, digests recorded anew
        assert_same_plans(post_plan(client), torch_answers[0])


def test_a_perturbed_graph_behind_a_rewritten_manifest_fails_parity_and_never_serves(
    model, export_dir, tmp_path, torch_answers, caplog
):
    import onnx
    from onnx import numpy_helper

    directory, key = copy_export(model, export_dir, tmp_path)
    path = directory / "rewarder.onnx"
    graph = onnx.load(str(path))
    noise = np.random.default_rng(0)
    for initializer in graph.graph.initializer:
        weights = numpy_helper.to_array(initializer)
        if weights.dtype == np.float32 and weights.ndim == 2:  # the rewarder's matrices, 5 % noise
            perturbed = weights * (1 + 0.05 * noise.standard_normal(weights.shape, dtype=np.float32))
            initializer.CopyFrom(numpy_helper.from_array(perturbed, initializer.name))
    onnx.save(graph, str(path))
    manifest.write_manifest(directory, key)  # digests of the perturbed file: only parity can tell
    assert manifest.check_export(directory, key).valid
    with (
        caplog.at_level(logging.INFO, logger=SERVICE_LOG),
        make_client(model, plan_runtime="onnxruntime", export_dir=tmp_path) as client,
    ):
        info = plan_runtime_info(client)
        report = candidates(info)["onnxruntime"]
        assert info["runtime"] == "torch" and model.plan_runtime.name == "torch"
        assert report["status"] == "failed_parity" and "parity failed" in report["reason"]
        assert (
            report["parity"]["disagreements"]
            and report["parity"]["max_reward_diff"] > parity.REWARD_TOLERANCE
        )
        assert_same_plans(post_plan(client), torch_answers[0])
    summary = next(r.getMessage() for r in caplog.records if r.getMessage().startswith("plan runtime "))
    assert "onnxruntime: failed_parity (parity failed" in summary


def test_not_ready_until_the_runtime_is_chosen_and_warmed_up(model, monkeypatch):
    """The plan component is not ready while the choice runs ("choosing the plan runtime"), and only
    after it and the warm-up. (uvicorn answers no request before the lifespan's start-up has finished,
    so this reads the component's readiness, which /readyz reports, while the start-up runs.)"""
    release = threading.Event()
    real_choose = runtimes.choose_runtime

    def held_choice(*args, **kwargs):
        assert release.wait(timeout=60)
        return real_choose(*args, **kwargs)

    monkeypatch.setattr(runtimes, "choose_runtime", held_choice)
    client = TestClient(create_app(settings_for_tests(plan_runtime="torch"), model=model))
    plans = client.app.state.plan_service
    starting = threading.Thread(target=client.__enter__, daemon=True)  # the lifespan's start-up
    starting.start()
    reasons = [plans.readiness()[1]]
    try:
        deadline = time.monotonic() + 60
        while plans.readiness()[1] != "choosing the plan runtime":
            assert time.monotonic() < deadline and starting.is_alive(), reasons
            time.sleep(0.01)
        if reasons[-1] != "choosing the plan runtime":
            reasons.append("choosing the plan runtime")
        time.sleep(0.2)
        assert plans.readiness() == (False, "choosing the plan runtime")  # held there until released
        release.set()
        while not (status := plans.readiness())[0]:
            assert time.monotonic() < deadline, reasons
            if status[1] != reasons[-1]:
                reasons.append(status[1])
            time.sleep(0.005)
        assert plans.runtime_choice is not None and plans.warmed_up  # ready only after both
        choosing = reasons.index("choosing the plan runtime")
        assert set(reasons[:choosing]) <= {"model not loaded"}, reasons
        assert set(reasons[choosing + 1 :]) <= {"warming up", "batcher not running"}, reasons
        starting.join(timeout=60)
        assert client.get("/readyz").status_code == 200
    finally:
        release.set()
        starting.join(timeout=60)
        client.__exit__(None, None, None)


def test_torchscript_named_with_plan_torchscript_off_is_a_settings_error():
    with pytest.raises(ValueError, match="contradicts WORLDDRIVE_PLAN_TORCHSCRIPT=false"):
        settings_for_tests(plan_runtime="torchscript", plan_torchscript=False)
    assert settings_for_tests(plan_runtime="auto", plan_torchscript=False).plan_runtime == "auto"
