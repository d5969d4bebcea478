"""Automatic pose correctness: MSSD with symmetries, one match per instance, success rate, recall."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

import pytest

from ppf_meam import InvalidInputError
from ppf_meam.evaluation import match_greedy, matched_pose_errors, mssd, mssd_matrix, pose_error, score_poses, symmetry_transforms, vsd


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


def test_right_poses_say_how_far_they_are_from_their_instance():
    truths = np.stack([pose([0, 0, 0], [0, 0, 500]), pose([0, 0.3, 0], [100, 0, 500])])
    turned = truths[0] @ pose([0, 0, np.radians(4)], [0, 0, 0])
    turned[:3, 3] += [1.5, 0, 0]
    # The second output is the second instance's half turn about z: right only with that symmetry.
    outputs = np.stack([turned, truths[1] @ pose([0, 0, np.pi], [0, 0, 0]), pose([0, 0, 0], [300, 300, 500])])
    d = 45.8
    for syms, right in ((None, (0, -1, -1)), (symmetry_transforms({"symmetries_discrete": [pose([0, 0, np.pi], [0, 0, 0]).ravel().tolist()]}), (0, 1, -1))):
        errors = mssd_matrix(outputs, truths, BOX, syms)
        matched = score_poses(outputs, truths, BOX, d, symmetries=syms, errors=errors).matched
        assert matched == right
        got = matched_pose_errors(outputs, truths, matched, errors, d, syms)
        assert [g is None for g in got] == [m < 0 for m in matched]
        shape, rot, trans = got[0]
        assert shape == pytest.approx(mssd(turned, truths[0], BOX, syms) / d) and rot == pytest.approx(4.0) and trans == pytest.approx(1.5 / d)
        if syms is not None:
            assert got[1] == pytest.approx((0.0, 0.0, 0.0), abs=1e-6)


def test_vsd_judges_only_what_the_sensor_sees():
    nan = np.nan
    truth = np.full((10, 10), nan)
    truth[2:8, 2:8] = 100.0
    scene = np.full((10, 10), 200.0)  # the floor behind the part
    scene[2:8, 2:8] = 100.0
    assert vsd(truth, truth, scene, tau=5.0, delta=3.0) == 0.0
    # Same outline, depths within tau: right; beyond tau: wrong everywhere.
    assert vsd(truth + 4.0, truth, scene, tau=5.0, delta=5.0) == 0.0
    assert vsd(truth + 6.0, truth, scene, tau=5.0, delta=7.0) == 1.0
    # Shifted by two columns: 2 x 6 pixels only one covers, of 6 x 8 in the union.
    moved = np.full((10, 10), nan)
    moved[2:8, 4:10] = 100.0
    assert vsd(moved, truth, scene, tau=5.0, delta=3.0) == pytest.approx(1 - 24 / 48)
    # Where something nearer hides the part, neither pose is judged there.
    occluded = scene.copy()
    occluded[2:8, 2:5] = 50.0
    assert vsd(truth + 4.0, truth, occluded, tau=5.0, delta=5.0) == 0.0
    # Visible: the truth in columns 5-7, the shifted pose in 5-9; they agree in 5-7.
    assert vsd(moved, truth, occluded, tau=5.0, delta=3.0) == pytest.approx(1 - 18 / 30)
    with pytest.raises(InvalidInputError, match="shape"):
        vsd(truth, truth[:5], scene, tau=5.0, delta=3.0)


def test_greedy_matching_takes_each_truth_once_in_rank_order():
    # Estimate 1 would rather take truth 0, but estimate 0 (ranked first) has it.
    err = {(0, 0): 0.2, (0, 1): 0.5, (1, 0): 0.1, (1, 1): 0.3, (2, 1): 0.9}
    assert match_greedy(3, 2, lambda k, i: err.get((k, i)), 0.8) == (0, 1, -1)


def test_sensor_depth_draws_the_part_where_it_projects_and_refuses_a_bad_pose():
    import trimesh

    from ppf_meam.evaluate import SensorDepth

    box = trimesh.creation.box(extents=(20.0, 20.0, 20.0))
    K = np.array([[500.0, 0, 64], [0, 500.0, 48], [0, 0, 1]])
    render = SensorDepth(box, K, 128, 96, 1)
    pose = np.eye(4)
    pose[2, 3] = 300.0
    depth = render(pose)
    assert depth.shape == (96, 128) and np.nanmin(depth) == pytest.approx(290.0, abs=0.01)
    assert np.isfinite(depth[48, 64]) and not np.isfinite(depth[0, 0])
    with pytest.raises(InvalidInputError, match="pose"):
        render(np.eye(3))


def test_bad_poses_and_sizes_are_refused_by_name():
    truth = pose([0, 0, 0], [0, 0, 500])
    for bad, named in [(np.full((4, 4), np.nan), "estimate"), (np.eye(3), "estimate"), (2 * np.eye(4), "estimate")]:
        with pytest.raises(InvalidInputError, match=named):
            pose_error(bad, truth)
    with pytest.raises(InvalidInputError, match="axis"):
        symmetry_transforms({"symmetries_continuous": [{"axis": [0, 0, 0]}]})
    for kw, named in [({"diameter": 0.0}, "diameter"), ({"diameter": float("nan")}, "diameter"), ({"diameter": 45.8, "visibility": np.ones(1)}, "visibility")]:
        with pytest.raises(InvalidInputError, match=named):
            score_poses(truth[None], np.stack([truth, truth]), BOX, **kw)
    with pytest.raises(InvalidInputError, match="diameter"):
        matched_pose_errors(truth[None], truth[None], (0,), np.zeros((1, 1)), 0.0)


def test_scoring_refuses_what_would_score_wrongly():
    truth = pose([0, 0, 0], [0, 0, 500])
    # A scaled pose, a NaN pose, a non-rigid symmetry or none at all gave a number before.
    for call, named in [
        (lambda: mssd(np.diag([2.0, 2, 2, 1]), truth, BOX), "estimate"),
        (lambda: mssd(truth, truth, BOX, [np.diag([1.0, 1, 2, 1])]), r"`symmetries`: transform 0 is not rigid"),
        (lambda: mssd(truth, truth, np.zeros((0, 3))), "`points` is empty"),
        (lambda: mssd(truth, truth, BOX[:, :2]), "points"),
        (lambda: mssd_matrix(truth, truth[None], BOX), r"`estimates` must be an \(N, 4, 4\)"),
        (lambda: mssd_matrix(np.stack([truth, np.full((4, 4), np.nan)]), truth[None], BOX), "`estimates` holds NaN"),
        (lambda: score_poses(truth[None], truth[None], BOX, 45.8, threshold=-1), "threshold"),
        (lambda: score_poses(truth[None], truth[None], BOX, 45.8, threshold=float("nan")), "threshold"),
        (lambda: score_poses(truth[None], truth[None], BOX, 45.8, min_visibility=float("nan")), "min_visibility"),
        (lambda: score_poses(np.stack([truth, truth]), truth[None], BOX, 45.8, errors=np.zeros((1, 1))), r"`errors` must be the \(2, 1\) matrix"),
        (lambda: score_poses(truth[None], truth[None], BOX, 45.8, visibility=[float("nan")]), "visibility"),
        (lambda: vsd(np.ones((2, 2)), np.ones((2, 2)), np.ones((2, 2)), tau=0, delta=1), "`tau` must be a positive number"),
        (lambda: vsd(np.ones((2, 2)), np.ones((2, 2)), np.ones((2, 2)), tau="1", delta=1), "tau"),
        (lambda: symmetry_transforms({"symmetries_continuous": [{"axis": [0, 0, 1]}]}, continuous_steps=1), "continuous_steps"),
        (lambda: symmetry_transforms({"symmetries_continuous": [{"axis": [0, 0, 1]}]}, continuous_steps=10**6), "continuous_steps"),
        (lambda: symmetry_transforms(None), "`info` must be a BOP models_info entry"),
        (lambda: symmetry_transforms({"symmetries_discrete": [[1, 2, 3]]}), "16 numbers"),
        (lambda: symmetry_transforms({"symmetries_discrete": [[1.0] * 8, [1.0] * 8]}), "16 numbers"),  # reshaped into one transform before
        (lambda: symmetry_transforms({"symmetries_discrete": [[np.nan] * 16]}), "symmetries_discrete"),
        (lambda: symmetry_transforms({"symmetries_continuous": [{"axis": [0, 0, 1], "offset": [1]}]}), "offset"),
        (lambda: symmetry_transforms({"symmetries_discrete": "abc"}), "must be lists"),
    ]:
        with pytest.raises(InvalidInputError, match=named):
            call()
    assert mssd_matrix(np.zeros((0, 4, 4)), truth[None], BOX).shape == (0, 1)
    assert len(symmetry_transforms({"symmetries_continuous": [{"axis": [0, 0, 1]}]}, continuous_steps=4)) == 4
