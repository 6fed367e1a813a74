import json

from worlddrive.cli import main


def test_bench_model_json(capsys):
    assert (
        main(["bench", "model", "--json", "--runs", "3", "--warmup", "1", "--batch", "2", "--threads", "1"])
        == 0
    )
    report = json.loads(capsys.readouterr().out)
    assert report["preset"] == "cpu" and report["batch"] == 2 and report["runs"] == 3
    for stage in ("encoders", "planner", "rewarder", "total"):
        row = report["stages"][stage]
        assert 0 < row["median_ms"] <= row["p99_ms"] + 1e-9
    assert report["stages"]["total"]["median_ms"] >= report["stages"]["encoders"]["median_ms"]


def test_bench_model_as_the_service_runs_it(capsys):
    argv = [
        "bench",
        "model",
        "--json",
        "--runs",
        "2",
        "--warmup",
        "1",
        "--threads",
        "1",
        "--bf16",
        "--torchscript",
    ]
    assert main(argv) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["bf16"] == {"vae": True, "networks": True} and report["torchscript"] is True
    assert report["stages"]["total"]["median_ms"] > 0


def test_bench_model_table(capsys):
    assert main(["bench", "model", "--runs", "2", "--warmup", "0", "--threads", "1"]) == 0
    out = capsys.readouterr().out
    assert "median ms" in out and "rewarder" in out


def test_bench_model_refuses_missing_cuda(capsys):
    import torch

    if torch.cuda.is_available():
        return
    assert main(["bench", "model", "--device", "cuda", "--runs", "1"]) == 2
    assert "CUDA is not available" in capsys.readouterr().err


def test_a_bad_checkpoint_directory_is_named_without_a_traceback(capsys, tmp_path):
    assert main(["bench", "model", "--checkpoint", str(tmp_path / "nowhere"), "--runs", "1"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("worlddrive: ") and "nowhere" in err and "Traceback" not in err
