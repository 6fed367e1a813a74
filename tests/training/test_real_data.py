"""``--data navsim:ROOT`` end to end on exported fixtures: ``train all`` for a few steps, then
``eval plan`` and ``eval baselines`` on the checkpoint it wrote; the bad ``--data`` values."""

from __future__ import annotations

import json

import numpy as np
import pytest

from model.data.export_formats import export_openscene
from model.data.generate import make_sample
from model.vocabulary import TrajectoryVocabulary
from worlddrive.cli import main

pytestmark = pytest.mark.slow  # training runs


@pytest.fixture(scope="module")
def navsim_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("navsim")
    export_openscene([make_sample("test", i) for i in range(6)], root, split="trainval", image_size=(72, 128))
    export_openscene([make_sample("val", i) for i in range(3)], root / "testroot", split="test")
    return root


def test_train_all_and_eval_plan_on_exported_navsim(navsim_root, tmp_path, capsys):
    anchors = tmp_path / "anchors"
    anchors.mkdir()
    # Six scenes are too few to fit 256 anchors: the procedural vocabulary is used, whose k-means
    # takes minutes; seed its cache with the kinematic vocabulary (as tests/training/conftest.py).
    np.save(
        anchors / "anchors_train4096_k256.npy", TrajectoryVocabulary.kinematic().anchors.astype(np.float64)
    )
    data = f"navsim:{navsim_root}"
    out = tmp_path / "final"
    code = main(
        [
            "train",
            "all",
            "--data",
            data,
            "--split",
            "trainval",
            "--out",
            str(out),
            "--run-root",
            str(tmp_path / "runs"),
            "--cache-dir",
            str(tmp_path / "cache"),
            "--anchors-cache-dir",
            str(anchors),
            "--vae-steps",
            "1",
            "--world-model-steps",
            "2",
            "--planner-steps",
            "2",
            "--rewarder-steps",
            "2",
            *("--vae-batch-size", "2", "--world-model-batch-size", "2"),
            *("--planner-batch-size", "2", "--rewarder-batch-size", "2"),
            *("--workers", "1", "--no-progress", "--crop", "16x32"),
        ]
    )
    assert code == 0
    caches = sorted(p.name for p in (tmp_path / "cache").iterdir())
    assert caches and all(name.startswith("navsim-") and "-trainval-6-" in name for name in caches)
    capsys.readouterr()
    code = main(
        ["eval", "plan", "--data", data, "--split", "trainval", "--checkpoint", str(out), "--threads", "1"]
        + ["--anchors-cache-dir", str(anchors), "--vocabulary-samples", "4096", "--json"]
    )
    assert code == 0
    report = json.loads(capsys.readouterr().out)
    assert report["data"] == data and report["samples"] == 6
    rows = {row["planner"]: row for row in report["rows"]}
    assert rows["expert"]["pdms"] > 0.8  # the logged plan through the real-format path
    assert 0.0 <= rows["worlddrive: planner"]["pdms"] <= 1.0


def test_eval_baselines_on_exported_navsim(navsim_root, tmp_path, capsys):
    anchors = tmp_path / "anchors"
    anchors.mkdir()
    np.save(
        anchors / "anchors_train4096_k256.npy", TrajectoryVocabulary.kinematic().anchors.astype(np.float64)
    )
    code = main(
        ["eval", "baselines", "--data", f"navsim:{navsim_root / 'testroot'}", "--split", "test"]
        + ["--cache-dir", str(anchors), "--metric", "epdms", "--json"]
    )
    assert code == 0
    report = json.loads(capsys.readouterr().out)
    assert report["samples"] == 3
    assert report["planners"]["expert"]["metrics"]["epdms"] > 0.8


@pytest.mark.parametrize(
    ("data", "message"),
    [("navsim", "navsim:ROOT"), ("kitti:/x", "procedural, navsim:ROOT or nuscenes:ROOT")],
)
def test_bad_data_argument(data, message, capsys):
    with pytest.raises(SystemExit):
        main(["eval", "plan", "--data", data])
    assert message in capsys.readouterr().err


def test_missing_root_and_split(tmp_path, capsys):
    assert main(["eval", "plan", "--data", f"navsim:{tmp_path}", "--no-baselines"]) == 2
    assert "navsim_logs/<split>/<log>.pkl" in capsys.readouterr().err
    (tmp_path / "navsim_logs" / "test").mkdir(parents=True)
    assert main(["eval", "plan", "--data", f"navsim:{tmp_path}", "--no-baselines"]) == 2
    assert "scene_filters/navtest.yaml missing" in capsys.readouterr().err
    assert main(["eval", "plan", "--data", "procedural", "--split", "navtest", "--no-baselines"]) == 2
    assert "the procedural benchmark has train, val, test, hard" in capsys.readouterr().err
