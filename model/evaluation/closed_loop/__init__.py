"""Closed-loop driving on the procedural benchmark: a planner drives, its mistakes compound.

One module per job:

* ``policy``: ``Observation`` (tick, timestamp, the latest frame, the four latest frames, the ego
  status, optional privileged ``WorldView``) and the ``DrivingPolicy`` protocol
  (``name``, ``reset(spec)``, ``plan(observation) -> (8, 3)``, ``close()``);
* ``routes``: ``EpisodeSpec`` and ``make_route`` (procedural routes with a goal, a turn, traffic
  and signals);
* ``vehicle``: the kinematic bicycle model with actuator limits (10 Hz);
* ``tracker``: pure pursuit + speed PI following the selected 8-pose plan;
* ``world``: reactive IDM traffic and traffic lights stepping with the ego;
* ``camera``: the front camera re-rendered at the ego's true pose;
* ``metrics``: per-episode metrics, the nuPlan-CLS-style driving score, ``aggregate``;
* ``episode``: ``run_episode(spec, policy, realtime_hz=None, record=False)``,
  ``closed_loop_routes(split, count, seed, duration_s)``, ``EpisodeResult``;
* ``planners``: in-process policies (WorldDrive alone / with the rewarder, constant velocity,
  PDM-Closed, the route expert), ``make_policy``;
* ``parallel``: episodes in worker processes; ``video``: an MP4 of an episode (camera + BEV).

Interface as in the contract, with two additions: ``closed_loop_routes`` also takes ``start``,
``camera_size`` and ``reference`` (run the route expert to get the progress normaliser), and a
policy may declare ``needs_camera = False`` (no rendering) and ``privileged = True`` (gets
``Observation.privileged``).
"""

from __future__ import annotations

from importlib import import_module
from typing import TYPE_CHECKING, Any

_EXPORTS = {
    "DrivingPolicy": "policy",
    "Observation": "policy",
    "WorldView": "policy",
    "EpisodeSpec": "routes",
    "make_route": "routes",
    "EpisodeResult": "episode",
    "closed_loop_routes": "episode",
    "run_episode": "episode",
    "aggregate": "metrics",
    "driving_score": "metrics",
}

if TYPE_CHECKING:
    from model.evaluation.closed_loop.episode import EpisodeResult, closed_loop_routes, run_episode
    from model.evaluation.closed_loop.metrics import aggregate, driving_score
    from model.evaluation.closed_loop.policy import DrivingPolicy, Observation, WorldView
    from model.evaluation.closed_loop.routes import EpisodeSpec, make_route


def __getattr__(name: str) -> Any:
    """The package's names, imported on first use (``worlddrive --help`` stays cheap)."""
    if name not in _EXPORTS:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(import_module(f"{__name__}.{_EXPORTS[name]}"), name)


__all__ = [
    "DrivingPolicy",
    "EpisodeResult",
    "EpisodeSpec",
    "Observation",
    "WorldView",
    "aggregate",
    "closed_loop_routes",
    "driving_score",
    "make_route",
    "run_episode",
]
