"""Traffic: agent tracks at 10 Hz and the IDM lane-following simulation that produces them.

Vehicles follow a path (a lane centreline, or the ego route) with the Intelligent Driver Model
(Treiber et al. 2000) and a jerk limit; a vehicle may instead brake to a stop from a given time,
stand still, or replay a fixed arc-length profile ("scripted", used for PDM-Closed references).
All vehicles of one path are simulated together, front to back, so each reacts to the one ahead.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from model.data.geometry import Path

DT_S = 0.1
TIMELINE_START_S = -1.5
TIMELINE_END_S = 5.0
TIMELINE_STEPS = int(round((TIMELINE_END_S - TIMELINE_START_S) / DT_S)) + 1  # 66
T0_INDEX = int(round(-TIMELINE_START_S / DT_S))  # index of t = 0


def time_index(t_s: float) -> int:
    """Index of time ``t_s`` (seconds, relative to the current frame) on the 10 Hz timeline."""
    return int(round((t_s - TIMELINE_START_S) / DT_S))


@dataclass(frozen=True)
class AgentTracks:
    """Other road users on the 10 Hz timeline (t = -1.5 .. 5.0 s), one frame for all arrays.

    ``poses`` (A, T, 3) are box centres and headings, ``velocities`` (A, T, 2) in that frame,
    ``sizes`` (A, 3) length, width, height, ``kinds`` "vehicle" or "static", ``colors`` (A, 3) RGB.
    ``valid`` (A, T) marks steps where a track exists (None: always; procedural agents always do).
    """

    ids: tuple[str, ...]
    kinds: tuple[str, ...]
    poses: np.ndarray
    velocities: np.ndarray
    sizes: np.ndarray
    colors: np.ndarray
    valid: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.ids)

    def subset(self, keep: np.ndarray) -> AgentTracks:
        keep = np.asarray(keep, dtype=bool)
        return AgentTracks(
            ids=tuple(i for i, k in zip(self.ids, keep, strict=True) if k),
            kinds=tuple(i for i, k in zip(self.kinds, keep, strict=True) if k),
            poses=self.poses[keep],
            velocities=self.velocities[keep],
            sizes=self.sizes[keep],
            colors=self.colors[keep],
            valid=None if self.valid is None else self.valid[keep],
        )

    @staticmethod
    def empty(steps: int = TIMELINE_STEPS) -> AgentTracks:
        return AgentTracks(
            (), (), np.zeros((0, steps, 3)), np.zeros((0, steps, 2)), np.zeros((0, 3)), np.zeros((0, 3))
        )


@dataclass
class IDMParams:
    """IDM parameters (SI units)."""

    max_accel: float = 1.5
    comfort_decel: float = 2.0
    time_headway: float = 1.5
    min_gap: float = 2.5
    exponent: float = 4.0
    max_decel: float = 4.0  # hard limit on braking
    max_jerk: float = 4.0  # limit on the change of acceleration, m/s^3
    max_lateral_accel: float = 2.0  # curve speed limit v <= sqrt(a_lat / |kappa|)


@dataclass
class Vehicle:
    """A member of a path simulation. Arc lengths are at the vehicle's reference point.

    ``front`` / ``rear``: distance from the reference point to the front / rear bumper.
    ``behaviour``: "idm", "brake" (IDM until ``brake_time_s``, then ``brake_decel`` to a stop),
    "stopped" or "scripted" (``scripted_s`` gives s for every step).
    """

    name: str
    s0: float
    v0: float
    desired_speed: float
    front: float
    rear: float
    behaviour: str = "idm"
    brake_time_s: float = 0.0
    brake_decel: float = 3.0
    scripted_s: np.ndarray | None = None
    params: IDMParams = field(default_factory=IDMParams)
    a0: float = 0.0


@dataclass
class PathRun:
    """Simulated arc length, speed and acceleration, (steps,) each, of one vehicle."""

    s: np.ndarray
    v: np.ndarray
    a: np.ndarray


CURVE_LOOKAHEAD_M = 35.0


def simulate_path(
    path: Path, vehicles: list[Vehicle], steps: int, start_time_s: float = TIMELINE_START_S
) -> dict[str, PathRun]:
    """Simulate all ``vehicles`` on ``path`` for ``steps`` steps of ``DT_S`` (the first is the start).

    At each step every vehicle's acceleration comes from the current state of the vehicle directly
    ahead of it (by initial order; IDM does not overtake). Plain-float arithmetic: paths hold a
    handful of vehicles, where numpy's per-call overhead would dominate.
    """
    count = len(vehicles)
    order = sorted(range(count), key=lambda i: -vehicles[i].s0)
    leader = [-1] * count
    for rank in range(1, count):
        leader[order[rank]] = order[rank - 1]
    path_s = path.s
    kappa_ahead = path.max_curvature_ahead(CURVE_LOOKAHEAD_M)
    s = [v.s0 for v in vehicles]
    v = [v.v0 for v in vehicles]
    a = [v.a0 for v in vehicles]
    out_s, out_v, out_a = np.zeros((count, steps)), np.zeros((count, steps)), np.zeros((count, steps))
    for k in range(steps):
        t = start_time_s + k * DT_S
        for i, vehicle in enumerate(vehicles):
            if vehicle.behaviour == "scripted":
                assert vehicle.scripted_s is not None  # a scripted vehicle carries its positions
                new_s = float(vehicle.scripted_s[k])
                if k > 0:
                    v[i] = (new_s - s[i]) / DT_S
                s[i] = new_s
        out_s[:, k], out_v[:, k] = s, v
        kappa = np.interp(s, path_s, kappa_ahead)
        for i, vehicle in enumerate(vehicles):
            if vehicle.behaviour in ("scripted", "stopped"):
                a[i] = 0.0
                continue
            p = vehicle.params
            if vehicle.behaviour == "brake" and t >= vehicle.brake_time_s:
                target = -vehicle.brake_decel if v[i] > 0 else 0.0
            else:
                desired = vehicle.desired_speed
                if kappa[i] > 1e-4:
                    desired = min(desired, math.sqrt(p.max_lateral_accel / kappa[i]))
                desired = max(desired, 0.1)
                target = p.max_accel * (1.0 - (max(v[i], 0.0) / desired) ** p.exponent)
                j = leader[i]
                if j >= 0:
                    gap = s[j] - vehicles[j].rear - (s[i] + vehicle.front)
                    dv = v[i] - v[j]
                    s_star = p.min_gap + max(
                        0.0,
                        v[i] * p.time_headway + v[i] * dv / (2.0 * math.sqrt(p.max_accel * p.comfort_decel)),
                    )
                    target -= p.max_accel * (s_star / max(gap, 0.1)) ** 2
            target = min(max(target, -p.max_decel), p.max_accel)
            step = p.max_jerk * DT_S
            a[i] = min(max(target, a[i] - step), a[i] + step)
            if v[i] <= 0.0 and a[i] < 0.0:
                a[i] = 0.0
        out_a[:, k] = a
        for i, vehicle in enumerate(vehicles):
            if vehicle.behaviour in ("scripted", "stopped"):
                continue
            new_v = max(0.0, v[i] + a[i] * DT_S)
            s[i] += 0.5 * (v[i] + new_v) * DT_S
            v[i] = new_v
    return {vehicle.name: PathRun(out_s[i], out_v[i], out_a[i]) for i, vehicle in enumerate(vehicles)}
