"""S2S on real data: the Stanford bunny model found in each of its 8 real range scans."""

from __future__ import annotations

import numpy as np
import pytest

import ppf_meam as pm
from ppf_meam import datasets
from ppf_meam.evaluation import pose_error

from .conftest import data_dir


@pytest.fixture(scope="module")
def bunny():
    root = data_dir("stanford_bunny_scans")
    pts, normals = datasets.load_mesh_vertices(root / "reconstruction" / "bun_zipper.ply", drop_unreferenced=True)
    model = pm.PPFModel.build(pts, normals, kind="surface", units="m")
    reg = datasets.load_bunny_registration(root / "data" / "bun.conf")
    return root, model, reg


def scan_points(root, name):
    cloud = datasets.load_range_scan(root / "data" / name)
    normals = pm.estimate_normals_organized(cloud, max_distance=0.005, window=2, viewpoint=tuple(datasets.bunny_sensor_origin()))
    return pm.organized_to_points(cloud, normals)


@pytest.mark.parametrize("name", datasets.BUNNY_SCANS)
def test_top_pose_within_5_deg_and_5_percent_of_d(bunny, name):
    root, model, reg = bunny
    pts, normals = scan_points(root, name)
    res = model.match(pts, normals)
    assert len(res) >= 1
    truth = np.linalg.inv(reg[name])  # model -> scan
    rot, trans = pose_error(res[0].pose, truth)
    assert rot < 5.0, f"{name}: rotation error {rot:.2f} deg"
    assert trans < 0.05 * model.diameter, f"{name}: translation error {trans * 1000:.1f} mm"
    assert 0.0 < res[0].score <= 1.0
    # The pose is a proper rigid transform.
    R = res[0].pose[:3, :3]
    assert np.allclose(R.T @ R, np.eye(3), atol=1e-9) and np.isclose(np.linalg.det(R), 1.0)


def test_same_poses_with_one_and_two_threads(bunny):
    root, model, _ = bunny
    pts, normals = scan_points(root, "bun045.ply")
    a = model.match(pts, normals, num_threads=1)
    b = model.match(pts, normals, num_threads=2)
    assert len(a) == len(b) > 0
    np.testing.assert_array_equal(a.poses, b.poses)
    assert [d.score for d in a] == [d.score for d in b]
    assert [d.votes for d in a] == [d.votes for d in b]


def test_icp_converges_from_10_deg_and_5_percent_of_d_on_a_real_scan(bunny):
    root, model, reg = bunny
    pts, normals = scan_points(root, "bun000.ply")
    truth = np.linalg.inv(reg["bun000.ply"])
    from scipy.spatial.transform import Rotation

    offset = np.eye(4)
    offset[:3, :3] = Rotation.from_rotvec(np.deg2rad(10) * np.array([1.0, 1.0, 0.0]) / np.sqrt(2)).as_matrix()
    offset[:3, 3] = 0.05 * model.diameter * np.array([0.0, 0.6, 0.8])
    init = offset @ truth
    r = pm.icp(model.points, model.directions, pts, normals, init=init, max_correspondence_distance=0.15 * model.diameter, max_iterations=60)
    rot, trans = pose_error(r.pose, truth)
    before = pose_error(init, truth)
    assert before[0] > 9.9
    assert rot < 1.0 and trans < 0.005 * model.diameter, (rot, trans)
    assert r.converged and r.fitness > 0.3
