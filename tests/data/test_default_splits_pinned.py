"""The default splits are pinned: frames, arrays and v1 PDMS of a few samples, recorded before the
NAVSIM v2 / hard-split work, must never drift (a model is trained on caches of these samples)."""

import hashlib

import numpy as np
import pytest

from model.data.generate import make_sample
from model.evaluation.pdm import PDMScorer

# split, index, sha256[:16] of frames, sha256[:16] of arrays, reference progress, command,
# v1 PDMS of [expert, 8 fixed arc plans]
PINNED = [
    (
        "train",
        0,
        "d5f3522e612bfd37",
        "0b3661b44d081bcc",
        18.313844201,
        "left",
        [1.0, 0.0, 0.683753234, 0.47239024, 0.43922676, 0.0, 0.0, 0.0, 0.0],
    ),
    (
        "train",
        7,
        "19d2354083d19083",
        "8cd670d772f821bc",
        27.690359499,
        "left",
        [1.0, 0.0, 0.0, 0.453097528, 0.431289083, 0.0, 0.0, 0.0, 0.0],
    ),
    (
        "val",
        3,
        "44bbfd50c1dcb979",
        "dd05b8436a203f1f",
        13.392773726,
        "straight",
        [1.0, 0.0, 1.0, 0.492865433, 0.447516291, 0.0, 0.0, 0.162094245, 0.0],
    ),
    (
        "test",
        0,
        "b88a433cae82c4a8",
        "212e03cc80125dc4",
        25.822970289,
        "straight",
        [1.0, 0.0, 0.67773341, 0.456186242, 0.432666454, 0.0, 0.0, 0.0, 0.0],
    ),
    (
        "test",
        16,
        "3455baf6f152ee0d",
        "ecc7a61519f56976",
        20.584989584,
        "left",
        [1.0, 0.833333333, 0.899515656, 0.466242248, 0.436737701, 0.0, 0.0, 0.0, 0.0],
    ),
]


def _arc_plans(count: int = 8) -> np.ndarray:
    rng = np.random.default_rng(0)
    arc = rng.uniform(0.0, 15.0, (count, 1)) * 0.5 * np.arange(1, 9)
    kappa = rng.choice([-1.0, 1.0], (count, 1)) * rng.uniform(1e-4, 0.05, (count, 1))
    heading = kappa * arc
    return np.stack([np.sin(heading) / kappa, (1.0 - np.cos(heading)) / kappa, heading], -1)


@pytest.mark.parametrize(("split", "index", "frames", "arrays", "reference", "command", "pdms"), PINNED)
def test_default_sample_is_unchanged(split, index, frames, arrays, reference, command, pdms):
    sample = make_sample(split, index)
    plans = _arc_plans()
    frame_digest = hashlib.sha256()
    frame_digest.update(sample.history_frames(64, 128).tobytes())
    frame_digest.update(sample.future_frames(64, 128).tobytes())
    frame_digest.update(sample.future_frames(32, 64, plans[0]).tobytes())
    array_digest = hashlib.sha256()
    for array in (
        sample.ego_poses,
        sample.agents.poses,
        sample.expert_trajectory,
        sample.reference_trajectory,
    ):
        array_digest.update(np.ascontiguousarray(array, dtype=np.float64).round(9).tobytes())
    result = PDMScorer().score(
        np.concatenate([sample.expert_trajectory[None], plans]), sample.scorer_context()
    )
    assert frame_digest.hexdigest()[:16] == frames
    assert array_digest.hexdigest()[:16] == arrays
    assert sample.reference_progress == pytest.approx(reference, abs=1e-8)
    assert sample.driving_command == command
    np.testing.assert_allclose(result.pdms, pdms, atol=1e-8)
