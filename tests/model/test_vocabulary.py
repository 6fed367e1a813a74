import numpy as np
import pytest
import torch

from model.vocabulary import (
    TrajectoryVocabulary,
    anchor_distances,
    nearest_anchors,
    normalize_poses,
    synthesize_kinematic_trajectories,
)


def test_default_vocabulary_is_256_kinematic_anchors():
    vocabulary = TrajectoryVocabulary.kinematic()
    assert vocabulary.anchors.shape == (256, 8, 3)
    assert vocabulary.source.startswith("kinematic")
    # Forward-driving anchors: x grows along the trajectory for most of them.
    assert (np.diff(vocabulary.anchors[:, :, 0], axis=1) >= -1e-3).mean() > 0.95


def test_fit_produces_requested_anchors_and_is_seeded():
    data = synthesize_kinematic_trajectories(num=600, seed=3)
    first = TrajectoryVocabulary.fit(data, num_anchors=16, seed=0)
    second = TrajectoryVocabulary.fit(data, num_anchors=16, seed=0)
    assert first.anchors.shape == (16, 8, 3)
    np.testing.assert_allclose(first.anchors, second.anchors)
    with pytest.raises(ValueError, match="at least 16"):
        TrajectoryVocabulary.fit(data[:10], num_anchors=16)
    with pytest.raises(ValueError, match="shape"):
        TrajectoryVocabulary.fit(data[:, :4], num_anchors=4)


def test_save_load_round_trip(tmp_path):
    vocabulary = TrajectoryVocabulary(synthesize_kinematic_trajectories(num=8, seed=1), source="test")
    vocabulary.save(tmp_path / "v.json")
    loaded = TrajectoryVocabulary.load(tmp_path / "v.json")
    assert loaded.source == "test"
    np.testing.assert_allclose(loaded.anchors, vocabulary.anchors, atol=1e-5)


def test_nearest_anchors_match_brute_force():
    rng = np.random.default_rng(0)
    unique = np.unique(synthesize_kinematic_trajectories(num=80, seed=2).reshape(80, -1), axis=0)
    anchors = torch.from_numpy(unique.reshape(-1, 8, 3))  # no tied anchors
    queries = torch.from_numpy(synthesize_kinematic_trajectories(num=20, seed=5)) + torch.from_numpy(
        rng.normal(0, 0.5, (20, 8, 3)).astype(np.float32)
    )
    got = nearest_anchors(queries, anchors, k=5)
    for row in range(queries.shape[0]):
        brute = [float(((queries[row] - anchors[i]) ** 2).sum().sqrt()) for i in range(anchors.shape[0])]
        expected = np.argsort(brute, kind="stable")[:5]
        assert got[row].tolist() == expected.tolist()
    distances = anchor_distances(queries, anchors)
    assert torch.all(distances.gather(1, got).diff(dim=1) >= 0)


def test_normalisation_maps_reference_range_to_unit_interval():
    low = torch.tensor([-1.57, -19.68, -1.67])
    high = torch.tensor([65.17, 22.32, 1.86])
    assert torch.allclose(normalize_poses(low), torch.full((3,), -1.0), atol=1e-5)
    assert torch.allclose(normalize_poses(high), torch.full((3,), 1.0), atol=1e-5)
