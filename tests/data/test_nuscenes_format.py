"""The nuScenes v1.0 reader against exported procedural scenes, open-loop metrics through both paths,
the reader's error cases, and ``worlddrive eval open-loop --data nuscenes:ROOT``."""

from __future__ import annotations

import json

import numpy as np
import pytest

from model.data.export_formats import _nuscenes_scene_names, export_nuscenes, logged_view
from model.data.generate import make_sample
from model.data.nuscenes import NuScenesDataset
from model.data.openscene import DataLayoutError
from model.evaluation.open_loop import baseline_functions, evaluate_open_loop, ground_truth
from model.vocabulary import TrajectoryVocabulary

COUNT = 10  # the 8 mini_train and 2 mini_val scene names


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    root = tmp_path_factory.mktemp("nuscenes")
    samples = [make_sample("test", i) for i in range(COUNT)]
    export_nuscenes(samples, root, image_size=(90, 160))
    return root, dict(zip(_nuscenes_scene_names(COUNT), samples, strict=True))


def _current_frames(dataset: NuScenesDataset) -> list[int]:
    """Indices of the samples at each exported scene's current key frame (the fourth)."""
    return [i for i, (_, k) in enumerate(dataset.refs) if k == 3]


def test_splits_and_layout(exported):
    root, _ = exported
    assert len(NuScenesDataset(root, "mini_train")) == 8 * 5  # key frames 3..7 of 14 (6 s ahead)
    assert len(NuScenesDataset(root, "mini_val")) == 2 * 5
    sample = NuScenesDataset(root, "mini_val")[0]
    assert sample.road_map is None
    assert sample.history_frames(32, 64).shape == (4, 32, 64, 3)


def test_reader_matches_the_procedural_scene(exported):
    root, by_name = exported
    dataset = NuScenesDataset(root, "all")
    procedural, real = [], []
    for index in _current_frames(dataset):
        sample = dataset[index]
        original = by_name[sample.kind.split(":", 1)[1]]
        view = logged_view(original)
        gt_real, boxes_real = ground_truth(sample)
        gt_view, boxes_view = ground_truth(view)
        np.testing.assert_allclose(gt_real, gt_view, atol=1e-6)
        for a, b in zip(boxes_real, boxes_view, strict=True):
            order_a = np.lexsort((np.round(a[:, 1], 3), np.round(a[:, 0], 3)))
            order_b = np.lexsort((np.round(b[:, 1], 3), np.round(b[:, 0], 3)))
            np.testing.assert_allclose(a[order_a], b[order_b], atol=1e-6)
        np.testing.assert_allclose(sample.ego_status.velocity, original.ego_status.velocity, atol=0.2)
        real.append(sample)
        procedural.append(view)
    # plans that depend on the scene's geometry only (constant velocity reads the ego status, which
    # nuScenes has no field for: the reader derives it from the poses)
    anchors = TrajectoryVocabulary.kinematic().anchors.astype(np.float64)
    planners = {"expert": baseline_functions()["expert"]}
    for k in (0, 100, 200, 255):
        planners[f"anchor {k}"] = lambda inputs, samples, k=k: np.repeat(anchors[k][None], len(inputs), 0)
    a, b = evaluate_open_loop(planners, real), evaluate_open_loop(planners, procedural)
    for name in planners:
        for metric in ("l2", "collision_rate"):
            for horizon, value in a[name][metric].items():
                assert value == pytest.approx(b[name][metric][horizon], abs=1e-6), (name, metric, horizon)
    assert a["expert"]["l2"]["avg"] == pytest.approx(0.0, abs=1e-9)


def test_errors(exported, tmp_path):
    root, _ = exported
    with pytest.raises(DataLayoutError, match="v1.0-trainval/scene.json"):
        NuScenesDataset(tmp_path, "val")
    with pytest.raises(DataLayoutError, match="one of train, val, test, mini_train, mini_val"):
        NuScenesDataset(root, "nightly")
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(root, copy)
    jpeg = sorted((copy / "samples" / "CAM_FRONT").glob("*.jpg"))[0]  # scene-0061's first key frame
    jpeg.write_bytes(jpeg.read_bytes()[:100])
    dataset = NuScenesDataset(copy, "mini_train")
    assert len(dataset) == 8 * 5 - 1 and dataset.skipped == {"missing or truncated CAM_FRONT JPEG": 1}
    (copy / "v1.0-mini" / "sample.json").write_text("[{broken")
    with pytest.raises(DataLayoutError, match="sample.json: not a JSON table"):
        NuScenesDataset(copy, "mini_train")


def test_eval_open_loop_cli(exported, capsys):
    from worlddrive.cli import main

    root, _ = exported
    assert main(["eval", "open-loop", "--data", f"nuscenes:{root}", "--split", "mini_val", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["samples"] == 10
    planners = report["planners"]
    assert planners["expert"]["l2"]["avg"] == pytest.approx(0.0, abs=1e-9)
    assert set(planners["worlddrive: planner"]["l2"]) == {"1s", "2s", "3s", "avg"}
    # nuScenes has no vector map: PDM scoring refuses with a message
    assert main(["eval", "plan", "--data", f"nuscenes:{root}", "--split", "mini_val", "--no-baselines"]) == 2
    assert "have no map" in capsys.readouterr().err

    # ... and so does training, which needs the per-anchor PDM targets
    assert main(["train", "planner", "--data", f"nuscenes:{root}", "--out", "x", "--run-dir", "y"]) == 2
    assert "needs the PDM targets of every anchor" in capsys.readouterr().err
