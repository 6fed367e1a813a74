"""Test scenes of the procedural benchmark offered by the page (generated on demand, then cached)."""

from __future__ import annotations

import re
from functools import lru_cache

from model.data.sample import DrivingSample

SCENE_SPLIT = "test"
SCENE_COUNT = 8  # the first scenes of the test split; a fixed list bounds what clients can make us generate
FRAME_HEIGHT, FRAME_WIDTH = 256, 512  # what the page shows and uploads (the model resizes)
_SCENE_ID = re.compile(r"^(?P<split>[a-z]+)-(?P<index>\d{7})$")


def scene_ids() -> list[str]:
    """Ids (sample tokens) of the offered scenes, in order."""
    return [f"{SCENE_SPLIT}-{index:07d}" for index in range(SCENE_COUNT)]


def scene_index(scene_id: str) -> int | None:
    """The test-split index of an offered scene id, or None if it is not one."""
    match = _SCENE_ID.match(scene_id)
    if match is None or match["split"] != SCENE_SPLIT:
        return None
    index = int(match["index"])
    return index if index < SCENE_COUNT else None


@lru_cache(maxsize=SCENE_COUNT)
def load_scene(index: int) -> DrivingSample:
    """Sample ``index`` of the test split (generated on first use, then cached)."""
    # Imported here: the scene generator (roads, agents, rendering) is slow to import, and a service
    # whose page nobody opens never needs it.
    from model.data.generate import make_sample

    return make_sample(SCENE_SPLIT, index)
