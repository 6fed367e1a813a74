"""``worlddrive eval planner-heads``: the head-by-head truth swaps on hand-made and real inputs."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from model.evaluation.planner_heads import HeadInputs, diagnose_heads, format_diagnosis
from model.planner import SIM_KEYS
from worlddrive.cli import main

SHIPPED = Path(__file__).resolve().parents[2] / "checkpoints" / "worlddrive-cpu"
EP = SIM_KEYS.index("ep")


def _pdms(sims: np.ndarray) -> np.ndarray:
    """NAVSIM v1 PDMS of (..., 5) sub-scores in SIM_KEYS order."""
    parts = {key: sims[..., i] for i, key in enumerate(SIM_KEYS)}
    return parts["nc"] * parts["dac"] * (5 * parts["ep"] + 5 * parts["ttc"] + 2 * parts["comfort"]) / 12


def test_truth_for_the_wrong_head_fixes_the_pick_and_truth_for_the_others_does_not():
    # 2 samples, 3 anchors: every sub-score is 1 except EP, which only anchor 0 gets right
    true_sims = np.ones((2, 3, 5), dtype=np.float32)
    true_sims[:, 1:, EP] = 0.2
    # the heads are right about everything but EP, where they prefer anchor 1
    sim_logits = torch.full((2, 3, 5), 6.0)
    sim_logits[:, :, EP] = torch.tensor([-2.0, 3.0, -2.0])
    inputs = HeadInputs(torch.zeros(2, 3), sim_logits, true_sims, _pdms(true_sims))
    report = diagnose_heads(inputs)
    rows = report["rows"]
    wrong, right = float(_pdms(true_sims[0, 1])), 1.0
    assert report["samples"] == 2
    assert rows["planner"] == pytest.approx(wrong)
    assert rows["truth for ep"] == pytest.approx(right)
    assert rows["truth for all five"] == pytest.approx(right)
    assert rows["best anchor"] == pytest.approx(right)
    for key in ("nc", "dac", "ttc", "comfort"):
        assert rows[f"truth for {key}"] == pytest.approx(wrong)
    heads = report["heads"]
    assert heads["ep"]["pick_true"] == pytest.approx(0.2) and heads["ep"]["best_anchor_true"] == 1.0
    assert heads["ep"]["auc_above_half"] == pytest.approx(0.25)  # below anchor 1, tied with anchor 2
    assert heads["nc"]["auc_above_half"] is None  # every true NC is 1: no negatives
    assert "truth for ep" in format_diagnosis(report, "t")


def test_eval_planner_heads_json_on_the_shipped_checkpoint(tmp_path, capsys):
    torch.set_num_threads(2)
    out_file = tmp_path / "heads.json"
    args = ["eval", "planner-heads", "--checkpoint", str(SHIPPED), "--samples", "3", "--json"]
    assert main([*args, "--json-out", str(out_file)]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report == json.loads(out_file.read_text())
    assert (report["samples"], report["split"]) == (3, "test")
    rows = report["rows"]
    assert set(report["heads"]) == set(SIM_KEYS)
    for name, value in rows.items():
        assert 0.0 <= value <= rows["best anchor"] + 1e-9, name
