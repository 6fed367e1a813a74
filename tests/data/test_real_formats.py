"""The real-format path (OpenScene logs + nuPlan GeoPackage + JPEGs) against the procedural one.

Procedural test scenes are exported with ``model.data.export_formats`` and read back with
``model.data.openscene`` / ``model.data.nuplan_map``; the same plans must get the same PDM and EPDMS
sub-scores through both paths (the procedural side as a 2 Hz log holds it, ``logged_view``, with the
same PDM-Closed reference on its centreline). Then every error case of the readers.
"""

from __future__ import annotations

import pickle
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from model.data.export_formats import SPEED_LIMIT_MPS, export_openscene, logged_view
from model.data.generate import make_sample
from model.data.nuplan_map import MapFormatError, NuPlanMap
from model.data.openscene import DataLayoutError, OpenSceneDataset, pdm_closed_reference
from model.evaluation.pdm import EPDMS_CONFIG, EPDMS_METRIC_NAMES, METRIC_NAMES, PDMScorer

ANCHORS = np.load(Path(__file__).resolve().parents[2] / "model" / "assets" / "kinematic_anchors_256.npy")
COUNT = 8  # curves, left/right/straight intersections among test-0000000..7


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    root = tmp_path_factory.mktemp("navsim")
    samples = [make_sample("test", i) for i in range(COUNT)]
    tokens = export_openscene(samples, root, split="test", image_size=(54, 96))
    return root, samples, tokens


def _procedural(sample):
    view = logged_view(sample)
    _, progress = pdm_closed_reference(view.road_map, view.agents, view.ego_status, SPEED_LIMIT_MPS)
    return replace(view, reference_progress=progress)


def test_layout_and_scenes(exported):
    root, samples, tokens = exported
    assert (root / "maps" / "us-nv-las-vegas-strip" / "9.15.1915" / "map.gpkg").is_file()
    dataset = OpenSceneDataset(root, "test")
    assert [ref.token for ref in dataset.refs] == sorted(tokens)  # one scene per 14-frame log
    assert not dataset.skipped
    sample = dataset[0]
    assert sample.road_map is not None and sample.road_map.kind == "nuplan"
    assert sample.history_frames(32, 64).shape == (4, 32, 64, 3)
    assert sample.future_frames(32, 64).shape == (9, 32, 64, 3)


def test_pdm_parity_with_the_procedural_path(exported):
    """Every PDMS and EPDMS sub-score within 1e-6 on the expert and all 256 kinematic anchors.

    One known difference is not asserted: v1 DDC (weight 0 in PDMS). NAVSIM (and the reader) count
    every lane of the route's roadblocks as on-route; the procedural map marks only the ego's own
    lanes, so a plan in a same-direction neighbour lane is "oncoming" there only. EPDMS's DDC uses
    the roadblocks in both and must match.
    """
    root, samples, _ = exported
    dataset = OpenSceneDataset(root, "test")
    by_token = {s.token: s for s in samples}
    v1, v2 = PDMScorer(), PDMScorer(EPDMS_CONFIG)
    worst = 0.0
    kinds = set()
    for index in range(len(dataset)):
        real = dataset[index]
        procedural = _procedural(by_token[dataset.refs[index].log_name.rsplit("_", 1)[-1]])
        kinds.add(procedural.kind)
        assert real.reference_progress == pytest.approx(procedural.reference_progress, abs=1e-6)
        np.testing.assert_allclose(real.expert_trajectory, procedural.expert_trajectory, atol=1e-6)
        np.testing.assert_allclose(real.road_map.route, procedural.road_map.route, atol=1e-6)
        plans = np.concatenate([real.expert_trajectory[None], ANCHORS])
        a, b = v1.score(plans, real.scorer_context()), v1.score(plans, procedural.scorer_context())
        for name in METRIC_NAMES:
            if name != "ddc":
                difference = float(np.abs(getattr(a, name) - getattr(b, name)).max())
                assert difference < 1e-6, (procedural.kind, name, difference)
                worst = max(worst, difference)
        a = v2.score(plans, real.scorer_context(), previous_trajectories=real.previous_expert_trajectory())
        b = v2.score(
            plans, procedural.scorer_context(), previous_trajectories=procedural.previous_expert_trajectory()
        )
        assert a.extended is not None and b.extended is not None
        for name in EPDMS_METRIC_NAMES:
            difference = float(np.abs(getattr(a.extended, name) - getattr(b.extended, name)).max())
            assert difference < 1e-6, (procedural.kind, name, difference)
            worst = max(worst, difference)
    assert {"curve", "intersection_left", "intersection_right"} <= kinds
    assert worst < 1e-6


def test_map_reader(exported):
    root, _, _ = exported
    nuplan = NuPlanMap(root / "maps" / "us-nv-las-vegas-strip" / "9.15.1915" / "map.gpkg")
    lanes = [lane for lane in nuplan.lanes.values() if not lane.connector]
    connectors = [lane for lane in nuplan.lanes.values() if lane.connector]
    assert lanes and connectors
    # adjacency from lane_index inside a lane group, successors through connectors
    assert any(lane.left or lane.right for lane in lanes)
    assert all(c.successors and c.predecessors for c in connectors)
    assert all(nuplan.lanes[c.predecessors[0]].successors for c in connectors)
    assert nuplan.area_polygons["generic_drivable_areas"] and nuplan.area_polygons["intersections"]
    dataset = OpenSceneDataset(root, "test")
    frames = dataset._read_log(dataset.refs[0].log_name)
    current = frames[3]
    origin = np.array([*current["ego2global_translation"][:2], 0.0])
    from model.data.geometry import quaternion_yaw

    origin[2] = quaternion_yaw(current["ego2global_rotation"])
    nuplan.crop(origin, set(current["roadblock_ids"]))  # build the trees once
    started = time.perf_counter()
    for _ in range(10):
        road_map = nuplan.crop(origin, set(current["roadblock_ids"]))
    assert (time.perf_counter() - started) / 10 < 0.05  # a 300 m crop takes milliseconds
    assert any(lane.on_route for lane in road_map.lanes)
    assert road_map.drivable_area.contains(__import__("shapely").Point(0.0, 0.0))


def test_red_lane_connectors_are_traffic_lights(exported, tmp_path):
    """``traffic_lights`` (lane connector id, is_red) become stop boxes at the connectors' entries: a
    turning expert that enters its red connector fails TLC, standing still passes."""
    root = _copy(exported[0], tmp_path / "lights")
    nuplan = NuPlanMap(root / "maps" / "us-nv-las-vegas-strip" / "9.15.1915" / "map.gpkg")
    connectors = [lane.fid for lane in nuplan.lanes.values() if lane.connector]
    for log in (root / "navsim_logs" / "test").glob("*.pkl"):
        with open(log, "rb") as handle:
            frames = pickle.load(handle)
        for frame in frames:
            frame["traffic_lights"] = [(int(c), True) for c in connectors]
        with open(log, "wb") as handle:
            pickle.dump(frames, handle)
    scorer = PDMScorer(replace(EPDMS_CONFIG, human_penalty_filter=False))
    dataset = OpenSceneDataset(root, "test")
    failed = 0
    for index in range(len(dataset)):
        sample = dataset[index]
        if sample.road_map is not None and sample.road_map.kind == "nuplan" and sample.traffic_lights is None:
            assert not any(lane.lane_id.startswith("rbc") for lane in sample.road_map.lanes)
            continue
        assert sample.traffic_lights is not None and len(sample.traffic_lights) == 1  # its own connector only
        assert sample.traffic_lights.red.all()
        result = scorer.score(np.stack([sample.expert_trajectory, np.zeros((8, 3))]), sample.scorer_context())
        assert result.extended is not None and result.extended.tlc[1] == 1.0
        failed += int(result.extended.tlc[0] == 0.0)
    assert failed >= 1


# ---- error cases


def test_missing_root_names_the_layout(tmp_path):
    with pytest.raises(DataLayoutError, match="navsim_logs/<split>/<log>.pkl"):
        OpenSceneDataset(tmp_path / "nowhere", "test")


def test_missing_split_names_the_directory(exported):
    root, _, _ = exported
    with pytest.raises(DataLayoutError, match=r"navsim_logs/trainval.*present: \['test'\]"):
        OpenSceneDataset(root, "trainval")


def test_navtest_needs_its_scene_filter(exported):
    root, _, _ = exported
    with pytest.raises(DataLayoutError, match="scene_filters/navtest.yaml missing"):
        OpenSceneDataset(root, "navtest")


def test_scene_filter_selects_logs_and_tokens(exported, tmp_path):
    root, _, tokens = exported
    filters = root / "scene_filters"
    filters.mkdir(exist_ok=True)
    (filters / "navtest.yaml").write_text(
        "_target_: navsim.common.dataclasses.SceneFilter\nnum_history_frames: 4\nnum_future_frames: 10\n"
        "frame_interval: 1\nhas_route: true\nmax_scenes: null\nlog_names:\n"
        + "".join(f"  - '{t.rsplit('_', 1)[0]}'\n" for t in tokens[:3])
        + "tokens:\n"
        + "".join(f"  - '{t}'\n" for t in tokens[1:3])
    )
    try:
        dataset = OpenSceneDataset(root, "navtest")  # navtest -> navsim_logs/test
        assert sorted(ref.token for ref in dataset.refs) == sorted(tokens[1:3])
    finally:
        (filters / "navtest.yaml").unlink()


def _copy(root: Path, target: Path) -> Path:
    import shutil

    shutil.copytree(root, target)
    return target


def test_corrupt_pickle_and_jpeg_are_skipped_with_a_count(exported, tmp_path):
    root = _copy(exported[0], tmp_path / "copy")
    logs = sorted((root / "navsim_logs" / "test").glob("*.pkl"))
    logs[0].write_bytes(b"not a pickle")
    with open(logs[1], "rb") as handle:
        frames = pickle.load(handle)
    jpeg = root / "sensor_blobs" / "test" / frames[5]["cams"]["CAM_F0"]["data_path"]
    jpeg.write_bytes(jpeg.read_bytes()[:200])  # truncated
    dataset = OpenSceneDataset(root, "test")
    assert len(dataset) == COUNT - 2
    assert dataset.skipped == {"corrupt log pickle": 1, "missing or truncated CAM_F0 JPEG": 1}


def test_undecodable_jpeg_is_skipped_when_loading(exported, tmp_path, capsys):
    """Markers intact, data garbage: indexing keeps the scene, loading for evaluation skips it."""
    from model.data.sources import load_samples

    root = _copy(exported[0], tmp_path / "copy")
    logs = sorted((root / "navsim_logs" / "test").glob("*.pkl"))
    with open(logs[0], "rb") as handle:
        frames = pickle.load(handle)
    jpeg = root / "sensor_blobs" / "test" / frames[2]["cams"]["CAM_F0"]["data_path"]  # a history frame
    jpeg.write_bytes(b"\xff\xd8" + b"\x00" * 500 + b"\xff\xd9")
    samples = load_samples(f"navsim:{root}", "test", None)
    assert len(samples) == COUNT - 1
    assert "skipped 1 (undecodable history JPEG)" in capsys.readouterr().err


def test_log_without_map(exported, tmp_path):
    root = _copy(exported[0], tmp_path / "copy")
    import shutil

    shutil.rmtree(root / "maps")
    dataset = OpenSceneDataset(root, "test")
    with pytest.raises(MapFormatError, match=r"maps/us-nv-las-vegas-strip/<version>/map.gpkg"):
        dataset[0]


def test_wrong_map_files(exported, tmp_path):
    with pytest.raises(MapFormatError, match="map file missing"):
        NuPlanMap(tmp_path / "map.gpkg")
    bogus = tmp_path / "bogus.gpkg"
    bogus.write_text("hello")
    with pytest.raises(MapFormatError, match="not a GeoPackage"):
        NuPlanMap(bogus)
    import pyogrio.raw
    import shapely

    partial = tmp_path / "partial.gpkg"
    pyogrio.raw.write(
        str(partial),
        np.array([shapely.to_wkb(shapely.box(0, 0, 1, 1))], dtype=object),
        [np.array([1])],
        ["fid"],
        layer="lanes_polygons",
        driver="GPKG",
        geometry_type="Polygon",
        crs="EPSG:32611",
    )
    with pytest.raises(MapFormatError, match=r"not a nuPlan map, layers \['lane_connectors'"):
        NuPlanMap(partial)


def test_quaternion_yaw():
    from model.data.geometry import quaternion_yaw

    for yaw in (0.0, 0.7, -2.5, 3.1):
        assert quaternion_yaw([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)]) == pytest.approx(yaw)
