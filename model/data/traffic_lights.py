"""Traffic lights: stop lines with phases on the 10 Hz timeline (NAVSIM's red-light pseudo-objects).

A ``TrafficLights`` holds, per signal: the stop-line polygon across the lanes it controls (crossing
it while red fails NAVSIM v2's traffic-light compliance), the pole position beside the road (drawn by
the camera, lamp in the current colour), and the state at every step of the timeline of
``model.data.agents`` (0 green, 1 yellow, 2 red). Everything is in one frame, like ``AgentTracks``.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from model.data.geometry import poses_to_local, to_local

GREEN, YELLOW, RED = 0, 1, 2
LAMP_COLORS = np.array([[40, 230, 90], [250, 200, 30], [250, 40, 40]], dtype=np.uint8)
POLE_SIZE = (0.45, 0.45, 4.2)  # length, width, height of the drawn signal column (m)


@dataclass(frozen=True)
class TrafficLights:
    """``stop_lines`` (L, 4, 2) polygons, ``poles`` (L, 3) x, y, heading, ``states`` (L, T) int8."""

    ids: tuple[str, ...]
    stop_lines: np.ndarray
    poles: np.ndarray
    states: np.ndarray

    def __len__(self) -> int:
        return len(self.ids)

    @property
    def red(self) -> np.ndarray:
        """(L, T) booleans: the signal is red."""
        return self.states == RED

    def transformed(self, pose: np.ndarray) -> TrafficLights:
        """These lights in the frame of ``pose`` (x, y, heading)."""
        return replace(
            self,
            stop_lines=to_local(self.stop_lines.reshape(-1, 2), pose).reshape(self.stop_lines.shape),
            poles=poses_to_local(self.poles, pose),
        )

    def window(self, start: int, steps: int) -> TrafficLights:
        """States from timeline step ``start`` for ``steps`` steps (the last state is held past the end)."""
        index = np.clip(np.arange(start, start + steps), 0, self.states.shape[1] - 1)
        return replace(self, states=self.states[:, index])
