import math

import numpy as np
import pytest

from model.types import EGO_STATUS_DIM, EgoStatus, InvalidInputError, validate_trajectory


def test_ego_status_vector_layout():
    status = EgoStatus(velocity=(5.0, 0.1), acceleration=(0.5, -0.2), driving_command="right")
    vector = status.to_vector()
    assert vector.shape == (EGO_STATUS_DIM,)
    np.testing.assert_allclose(vector, [0, 0, 1, 0, 5.0, 0.1, 0.5, -0.2], rtol=1e-6)


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"velocity": (math.nan, 0.0)}, "velocity"),
        ({"velocity": (1.0,)}, "velocity"),
        ({"acceleration": (1e6, 0.0)}, "acceleration"),
        ({"driving_command": "backwards"}, "driving_command"),
    ],
)
def test_ego_status_rejects_bad_fields(kwargs, field):
    base = {"velocity": (1.0, 0.0), "acceleration": (0.0, 0.0), "driving_command": "straight"}
    with pytest.raises(InvalidInputError) as info:
        EgoStatus(**{**base, **kwargs})
    assert info.value.field == field


def test_validate_trajectory():
    poses = np.stack([np.linspace(1, 8, 8), np.zeros(8), np.zeros(8)], axis=1)
    assert validate_trajectory(poses.tolist()).shape == (8, 3)
    for bad in (poses[:7], np.full((8, 3), np.inf), poses * 1000):
        with pytest.raises(InvalidInputError) as info:
            validate_trajectory(bad, field="trajectory")
        assert info.value.field == "trajectory"
