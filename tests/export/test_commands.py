"""``worlddrive export``, ``bench parity`` and ``bench model --runtime`` on the shipped checkpoint."""

from __future__ import annotations

import json

import pytest

from tests.export.conftest import SHIPPED
from worlddrive.cli import main


def test_export_writes_then_leaves_a_valid_export_alone(export_root, capsys):
    pytest.importorskip("onnxruntime")
    argv = ["export", "--checkpoint", str(SHIPPED), "--runtime", "onnxruntime", "--out", str(export_root)]
    assert main([*argv, "--json"]) == 0
    first = json.loads(capsys.readouterr().out)["runtimes"]["onnxruntime"]
    assert first["status"] in ("exported", "up to date") and "passed" in first["parity"]
    assert main([*argv, "--json", "--no-check"]) == 0
    assert json.loads(capsys.readouterr().out)["runtimes"]["onnxruntime"]["status"] == "up to date"


def test_bench_parity_lists_each_runtime(export_root, capsys):
    pytest.importorskip("onnxruntime")
    argv = ["bench", "parity", "--checkpoint", str(SHIPPED), "--scenes", "2", "--batch", "2"]
    argv += ["--runtime", "onnxruntime", "--export-dir", str(export_root), "--threads", "1", "--json"]
    assert main(argv) == 0
    report = json.loads(capsys.readouterr().out)["runtimes"]["onnxruntime"]
    assert report["passed"] and report["scenes"] == 2 and report["disagreements"] == []


def test_bench_model_runtime_all_in_one_table(export_root, capsys):
    argv = [
        "bench",
        "model",
        "--checkpoint",
        str(SHIPPED),
        "--runtime",
        "all",
        "--runs",
        "2",
        "--warmup",
        "1",
    ]
    argv += ["--threads", "1", "--export-dir", str(export_root), "--json"]
    assert main(argv) == 0
    report = json.loads(capsys.readouterr().out)
    assert set(report["runtimes"]) == {"torch", "torchscript", "onnxruntime", "openvino"}
    assert set(report["cpu"]["flags"]) == {"amx", "avx512_bf16", "avx512", "avx2"} and report["threads"] == 1
    for name, result in report["runtimes"].items():
        if result["status"] == "missing":
            continue
        assert result["stages"]["total"]["median_ms"] > 0, name
        assert report["roofline"]["stages"][name]["total"]["achieved_gflops"] > 0
    work = report["roofline"]["work"]
    assert work["total"]["flops"] == sum(work[s]["flops"] for s in ("encoders", "planner", "rewarder"))
    assert report["roofline"]["furthest_from_peak"]["torch"]["why"]
