"""Automatic pose correctness: MSSD with symmetries, one match per instance, success rate, recall."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from ppf_meam.evaluation import mssd, score_poses, symmetry_transforms


def pose(rotvec, t):
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    T[:3, 3] = t
    return T


BOX = np.array([[x, y, z] for x in (-20, 20) for y in (-10, 10) for z in (-5, 5)], dtype=float)


def test_mssd_is_the_largest_point_distance_and_honours_symmetry():
    truth = pose([0, 0, 0], [0, 0, 500])
    shifted = pose([0, 0, 0], [3, 0, 500])
    assert abs(mssd(shifted, truth, BOX) - 3.0) < 1e-9
    flipped = truth @ pose([0, 0, np.pi], [0, 0, 0])
    assert mssd(flipped, truth, BOX) > 40
    sym = symmetry_transforms({"symmetries_discrete": [pose([0, 0, np.pi], [0, 0, 0]).ravel().tolist()]})
    assert mssd(flipped, truth, BOX, sym) < 1e-9


def test_each_instance_counts_once_and_rates_follow():
    truths = np.stack([pose([0, 0, 0], [0, 0, 500]), pose([0, 0.3, 0], [100, 0, 500]), pose([0.2, 0, 0], [0, 100, 500])])
    near0 = truths[0] @ pose([0, 0, 0.01], [0.5, 0, 0])
    outputs = np.stack([near0, near0, truths[1], pose([0, 0, 0], [300, 300, 500])])
    s = score_poses(outputs, truths, BOX, diameter=45.8, visibility=np.array([0.9, 0.6, 0.2]))
    assert s.matched == (0, -1, 1, -1)
    assert s.true_positives == 2 and s.outputs == 4 and s.success_rate == 0.5
    # Instance 2 is 20 % visible: not counted for recall.
    assert s.visible_instances == 2 and s.recall == 1.0
    assert score_poses(np.zeros((0, 4, 4)), truths, BOX, 45.8).success_rate == 0.0
