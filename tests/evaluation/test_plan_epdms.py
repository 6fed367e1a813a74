"""``worlddrive eval plan --metric epdms``: the shipped checkpoint's EPDMS rows beside the baselines."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import torch

from model.evaluation.epdms import EPDMS_COLUMNS
from model.vocabulary import TrajectoryVocabulary
from worlddrive.cli import main

SHIPPED = Path(__file__).resolve().parents[2] / "checkpoints" / "worlddrive-cpu"
EPDMS_KEYS = {key for key, _ in EPDMS_COLUMNS}


def _anchors_cache(root: Path) -> Path:
    """Seeds the 4096-sample k-means cache with the kinematic vocabulary (the fit takes minutes)."""
    root.mkdir(parents=True, exist_ok=True)
    np.save(root / "anchors_train4096_k256.npy", TrajectoryVocabulary.kinematic().anchors.astype(np.float64))
    return root


def test_eval_plan_epdms_json_reports_the_model_beside_the_baselines(tmp_path, capsys):
    torch.set_num_threads(2)
    common = ["--checkpoint", str(SHIPPED), "--anchors-cache-dir", str(_anchors_cache(tmp_path)), "--json"]
    assert main(["eval", "plan", "--metric", "epdms", "--samples", "3", *common]) == 0
    out = json.loads(capsys.readouterr().out)
    assert (out["split"], out["metric"], out["traffic"], out["stages"]) == ("test", "epdms", "log", 1)
    rows = {row["planner"]: row for row in out["rows"]}
    assert list(rows)[:2] == ["worlddrive: planner", "worlddrive: rewarder top-5"]
    assert out["served_row"] == "worlddrive: rewarder top-5"
    assert {"expert", "constant_velocity", "vocabulary_oracle"} <= set(rows)
    for row in rows.values():
        assert set(row) >= EPDMS_KEYS and all(0.0 <= row[key] <= 1.0 for key in EPDMS_KEYS - {"ec"})
        # EC is not evaluated (NaN) only for the oracle: no scene to plan in at the previous frame
        assert 0.0 <= row["ec"] <= 1.0 or (row["planner"] == "vocabulary_oracle" and math.isnan(row["ec"]))
    assert rows["expert"]["epdms"] > 0.9
    for name in ("worlddrive: planner", "worlddrive: rewarder top-5"):
        model = rows[name]
        multiplier = model["nc"] * model["dac"] * model["ddc"] * model["tlc"]
        assert model["epdms"] <= multiplier + 1e-9  # the multiplicative terms bound EPDMS
    paired = out["paired_vs_planner"]["worlddrive"]["rewarder top-5"]
    difference = rows["worlddrive: rewarder top-5"]["epdms"] - rows["worlddrive: planner"]["epdms"]
    assert paired["samples"] == 3 and abs(paired["mean"] - difference) < 1e-9

    # the hard split defaults to reactive traffic and two stages, as `eval baselines` does
    assert (
        main(
            [
                "eval",
                "plan",
                "--metric",
                "epdms",
                "--split",
                "hard",
                "--samples",
                "1",
                "--no-baselines",
                *common,
            ]
        )
        == 0
    )
    out = json.loads(capsys.readouterr().out)
    assert (out["split"], out["traffic"], out["stages"]) == ("hard", "reactive", 2)
    for row in out["rows"]:
        assert EPDMS_KEYS | {"stage1_epdms", "stage2_epdms"} <= set(row)
        # NAVSIM's two-stage score: the mean of the current and the previous frame's groups
        groups = (row["current_group_epdms"] + row["previous_group_epdms"]) / 2
        assert abs(row["epdms"] - groups) < 1e-9

    # pdms cannot be scored with reactive traffic; the default split has no follow-ups
    assert main(["eval", "plan", "--traffic", "reactive", "--samples", "1", *common]) == 2
    assert main(["eval", "plan", "--metric", "epdms", "--stages", "2", "--samples", "1", *common]) == 2
