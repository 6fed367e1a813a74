"""The page's pictures: candidates on the camera frame and a BEV plot with their rewards (PNG bytes)."""

from __future__ import annotations

import io

import numpy as np

from model.data.sample import DrivingSample
from model.evaluation.pictures import EXPERT_COLOR, bev_image, camera_image, score_color, to_png
from service.render import render_candidates

BEV_EXTENT_M = (-15.0, 65.0, -40.0, 40.0)  # x_min, x_max, y_min, y_max of the benchmark's BEV picture


def reward_colours(rewards: np.ndarray) -> np.ndarray:
    """Rewards rescaled to [0, 1] within the set (the best is green, the worst red) for colouring."""
    rewards = np.asarray(rewards, dtype=np.float64)
    with np.errstate(over="ignore", invalid="ignore"):
        span = float(rewards.max() - rewards.min()) if len(rewards) else 0.0
    if not np.isfinite(span):  # rewards near the float limits: colour by rank instead
        return np.argsort(np.argsort(rewards)) / max(len(rewards) - 1, 1)
    return np.ones_like(rewards) if span < 1e-9 else (rewards - rewards.min()) / span


def camera_png(
    candidates: np.ndarray,
    rewards: np.ndarray,
    selected: int,
    scene: DrivingSample | None,
    frame: np.ndarray | None,
) -> bytes:
    """The current frame with the candidates: the benchmark camera model for a scene, a pinhole otherwise."""
    if scene is not None:
        image = camera_image(scene, candidates, reward_colours(rewards), 256, 512, show_expert=False)
        return to_png(image)
    if frame is None:
        raise ValueError("need a scene or a frame")
    return render_candidates(frame, candidates, selected)


def bev_png(candidates: np.ndarray, rewards: np.ndarray, selected: int, scene: DrivingSample | None) -> bytes:
    """Top view (x forward, up; y left, leftwards) of the candidates coloured by reward, with a legend.

    For a benchmark scene the road, the other agents and the expert (blue) are drawn underneath.
    """
    # Imported here: matplotlib is the slowest import of the app, and only this picture needs it.
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    figure = Figure(figsize=(5.0, 6.0), dpi=100)
    axis = figure.add_subplot()
    colours = reward_colours(rewards)
    points = np.concatenate([candidates[..., :2].reshape(-1, 2), np.zeros((1, 2))])
    x_low, x_high = min(-8.0, points[:, 0].min() - 5), max(25.0, points[:, 0].max() + 8)
    span = max(x_high - x_low, 2 * (np.abs(points[:, 1]).max() + 6))  # a square view
    x_high, half_width = x_low + span, span / 2
    if scene is not None:
        x_min, x_max, y_min, y_max = BEV_EXTENT_M
        background = bev_image(scene, None, None, size=640, extent_m=BEV_EXTENT_M, show_expert=True)
        axis.imshow(background, extent=(y_max, y_min, x_min, x_max), interpolation="bilinear")
        x_low, x_high = max(x_low, x_min), min(x_high, x_max)
        half_width = min(half_width, y_max, (x_high - x_low) / 2)
        axis.plot([], [], color=np.array(EXPERT_COLOR) / 255, linewidth=2, label="expert")
    else:
        axis.set_facecolor("#5a5a5a")
        axis.grid(True, color="#808080", linewidth=0.5)
    order = [i for i in np.argsort(colours) if i != selected] + [selected]
    for index in order:
        path = np.concatenate([np.zeros((1, 3)), candidates[index]])
        colour = np.array(score_color(colours[index])) / 255
        chosen = index == selected
        axis.plot(
            path[:, 1],
            path[:, 0],
            "-o",
            color=colour,
            linewidth=3.2 if chosen else 1.6,
            markersize=3.5 if chosen else 2,
            markeredgecolor="white" if chosen else colour,
            label=f"#{index}  reward {rewards[index]:.3f}" + ("  (selected)" if chosen else ""),
            zorder=3 if chosen else 2,
        )
        axis.annotate(
            f"#{index}",
            (path[-1, 1], path[-1, 0]),
            color="white",
            fontsize=8,
            ha="center",
            va="bottom",
            zorder=4,
        )
    axis.plot([0], [0], "s", color="white", markersize=7, zorder=5)
    axis.set_xlim(half_width, -half_width)  # y to the left
    axis.set_ylim(x_low, x_high)
    axis.set_aspect("equal", adjustable="box")
    axis.set_xlabel("y (m, left +)")
    axis.set_ylabel("x (m, forward)")
    axis.set_title("candidates (bird's-eye view), coloured by reward", fontsize=10)
    axis.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.13), ncol=2, frameon=False)
    figure.tight_layout()
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png")
    return buffer.getvalue()
