"""``worlddrive eval planner-heads``: where the planner's top-1 loses PDMS, head by head.

The planner picks the anchor with the best log-sum score S (``model.planner.planner_scores``) from
its imitation head and five simulation heads (NC, DAC, EP, TTC, comfort). Here the PDM scorer also
scores every anchor of the vocabulary, so each pick can be compared with the picks S would make if
some heads were replaced by the true sub-scores (the imitation head stays predicted). All picks are
raw anchors (no offset), whose true PDMS the scorer gives exactly. Rows:

- ``planner``: the planner's own pick by S;
- ``truth for <head>``: S with that one head replaced by the true sub-score;
- ``truth for all five``: S on the true sub-scores (how far perfect heads would take S);
- ``imitation alone``: argmax of the imitation head;
- ``best anchor``: the anchor with the best true PDMS (the vocabulary's ceiling).

Beside them, per head: the mean absolute error of sigmoid(logit) against the true sub-score, the
ROC AUC of separating true sub-scores above 0.5 from the rest, and the pick's mean true sub-score
next to the best anchor's.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from sklearn.metrics import roc_auc_score

from model.data.sample import DrivingSample
from model.evaluation.anchors import anchor_targets
from model.evaluation.plan import model_inputs
from model.planner import planner_scores
from model.types import SIM_KEYS
from model.worlddrive import WorldDrive

TRUE_LOGIT_CLAMP = 1e-4  # true sub-scores of 0 / 1 become logits of about -/+ 9.2


@dataclass
class HeadInputs:
    """The planner's logits and the true per-anchor sub-scores of the same samples."""

    imitation_logits: torch.Tensor  # (B, N)
    sim_logits: torch.Tensor  # (B, N, 5) in SIM_KEYS order
    true_sims: np.ndarray  # (B, N, 5) in SIM_KEYS order
    true_pdms: np.ndarray  # (B, N)


def score_every_anchor(samples: list[DrivingSample], anchors: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(B, N, 5) true sub-scores in SIM_KEYS order and (B, N) PDMS of every anchor in every sample."""
    sims, pdms = zip(*(anchor_targets(sample, anchors) for sample in samples), strict=True)
    return np.stack(sims), np.stack(pdms)


@torch.inference_mode()
def planner_logits(
    model: WorldDrive, samples: list[DrivingSample], batch: int = 32
) -> tuple[torch.Tensor, torch.Tensor]:
    """The planner's (B, N) imitation and (B, N, 5) simulation logits over all anchors."""
    model.eval()
    imitation, sims = [], []
    for start in range(0, len(samples), batch):
        frames, ego = model_inputs(model, samples[start : start + batch])
        output = model.run_planner(model.encode_history(frames), ego.to(model.device))
        imitation.append(output.imitation_logits.float().cpu())
        sims.append(output.sim_logits.float().cpu())
    return torch.cat(imitation), torch.cat(sims)


def collect_head_inputs(model: WorldDrive, samples: list[DrivingSample]) -> HeadInputs:
    """Run the planner and the PDM scorer on ``samples`` (the model's own vocabulary)."""
    imitation, sims = planner_logits(model, samples)
    true_sims, true_pdms = score_every_anchor(samples, model.anchors.detach().cpu().numpy())
    return HeadInputs(imitation, sims, true_sims, true_pdms)


def _picks(inputs: HeadInputs, sim_logits: torch.Tensor) -> np.ndarray:
    """(B,) index of the anchor with the best S under ``sim_logits`` (imitation as predicted)."""
    score, _ = planner_scores(inputs.imitation_logits, sim_logits)
    return score.argmax(dim=1).numpy()


def _auc(positive: np.ndarray, predicted: np.ndarray) -> float | None:
    if positive.all() or not positive.any():
        return None
    return float(roc_auc_score(positive, predicted))


def diagnose_heads(inputs: HeadInputs) -> dict[str, Any]:
    """The rows and per-head statistics described in the module docstring (PDMS as 0..1 means)."""
    rows_index = np.arange(inputs.true_pdms.shape[0])

    def pdms_of(picks: np.ndarray) -> float:
        return float(inputs.true_pdms[rows_index, picks].mean())

    true = torch.from_numpy(inputs.true_sims)
    true_logits = torch.logit(true.clamp(TRUE_LOGIT_CLAMP, 1 - TRUE_LOGIT_CLAMP))
    picks = _picks(inputs, inputs.sim_logits)
    best = inputs.true_pdms.argmax(axis=1)
    rows = {"planner": pdms_of(picks)}
    for index, key in enumerate(SIM_KEYS):
        mixed = inputs.sim_logits.clone()
        mixed[..., index] = true_logits[..., index]
        rows[f"truth for {key}"] = pdms_of(_picks(inputs, mixed))
    rows["truth for all five"] = pdms_of(_picks(inputs, true_logits))
    rows["imitation alone"] = pdms_of(inputs.imitation_logits.argmax(dim=1).numpy())
    rows["best anchor"] = pdms_of(best)

    predicted = torch.sigmoid(inputs.sim_logits).numpy()
    heads = {}
    for index, key in enumerate(SIM_KEYS):
        target, guess = inputs.true_sims[..., index], predicted[..., index]
        heads[key] = {
            "mae": float(np.abs(target - guess).mean()),
            "auc_above_half": _auc((target > 0.5).ravel(), guess.ravel()),
            "pick_true": float(target[rows_index, picks].mean()),
            "best_anchor_true": float(target[rows_index, best].mean()),
        }
    return {"samples": int(len(rows_index)), "rows": rows, "heads": heads}


def format_diagnosis(report: dict[str, Any], title: str) -> str:
    """A text table of :func:`diagnose_heads`'s report (in %)."""
    lines = [title, f"{'top-1 anchor chosen by':32s} {'PDMS':>6s}", "-" * 39]
    lines += [f"{name:32s} {100 * value:6.2f}" for name, value in report["rows"].items()]
    lines += ["", f"{'head':8s} {'MAE':>6s} {'AUC>0.5':>8s} {'pick':>6s} {'best':>6s}", "-" * 38]
    for key, head in report["heads"].items():
        auc = "-" if head["auc_above_half"] is None else f"{head['auc_above_half']:.3f}"
        lines.append(
            f"{key:8s} {head['mae']:6.3f} {auc:>8s} {100 * head['pick_true']:6.1f} "
            f"{100 * head['best_anchor_true']:6.1f}"
        )
    lines.append("(pick / best: the mean true sub-score of the planner's pick / of the best anchor, in %)")
    return "\n".join(lines)
