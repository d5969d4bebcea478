"""Engine behaviour on synthetic data made from the built-in part: tangent signs, threads,
multi-instance, empty results, the typed stub."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import ppf_meam as pm
from ppf_meam.evaluation import pose_error
from ppf_meam.mesh import crease_edges
from ppf_meam.parts import l_bracket
from ppf_meam.synthetic import make_oriented_scene, random_pose


@pytest.fixture(scope="module")
def bracket_edges():
    mesh = l_bracket()
    d = float(np.linalg.norm(mesh.extents))
    p, t = crease_edges(mesh, min_angle_deg=30.0, spacing=0.01 * d)
    return p, t, d


def test_flipped_tangents_vote_for_the_same_pose(bracket_edges):
    p, t, d = bracket_edges
    model = pm.PPFModel.build(p, t, kind="boundary", units="mm", diameter=d)
    rng = np.random.default_rng(3)
    T = random_pose(rng, np.array([10.0, -20.0, 300.0]))
    scene_p = (p @ T[:3, :3].T + T[:3, 3]).astype(np.float32)
    scene_t = (t @ T[:3, :3].T).astype(np.float32)
    flip = np.where(rng.random(len(scene_t)) < 0.5, -1.0, 1.0).astype(np.float32)[:, None]
    cfg = pm.MatchConfig(refine=False, max_results=1)
    a = model.match(scene_p, scene_t, cfg)
    b = model.match(scene_p, scene_t * flip, cfg)
    c = model.match(scene_p, -scene_t, cfg)
    for r in (a, b, c):
        rot, trans = pose_error(r[0].pose, T)
        assert rot < 3.0 and trans < 0.02 * d
    # Same votes, same pose: the sign of a tangent line carries no information.
    assert a[0].votes == b[0].votes == c[0].votes
    np.testing.assert_allclose(a[0].pose, b[0].pose, atol=1e-9)
    np.testing.assert_allclose(a[0].pose, c[0].pose, atol=1e-9)
    # Voting both frame signs for every match (the sign-blind rule) finds the same pose; its
    # extra votes come from other model pairs whose mirrored frame happens to agree.
    both = model.match(scene_p, scene_t * flip, pm.MatchConfig(refine=False, max_results=1, sign_tolerance_deg=90.0))
    assert both[0].votes >= b[0].votes
    rot, trans = pose_error(both[0].pose, T)
    assert rot < 3.0 and trans < 0.02 * d


def test_several_instances_are_found_and_threads_do_not_change_them(bracket_edges):
    p, t, d = bracket_edges
    model = pm.PPFModel.build(p, t, kind="boundary", units="mm", diameter=d)
    scene = make_oriented_scene(p, t, diameter=d, rng=np.random.default_rng(7), n_instances=3, occlusion=0.5, occluders=3, clutter_segments=40)
    r1 = model.match(scene.points, scene.directions, num_threads=1)
    r2 = model.match(scene.points, scene.directions, num_threads=2)
    np.testing.assert_array_equal(r1.poses, r2.poses)
    assert r1 == r2  # the same detections (their poses compared by value), whatever the timings
    for T in scene.poses:
        errs = [pose_error(det.pose, T) for det in r1]
        assert any(e[0] < 3.0 and e[1] < 0.02 * d for e in errs), errs
    assert set(r1.timings_ms) >= {"voting", "verification", "clustering", "refinement", "total"}


def test_records_holding_arrays_compare_by_value_and_are_unhashable():
    # `==` raised numpy's "truth value of an array is ambiguous" on every such record.
    d = pm.Detection(np.eye(4), 0.5, 10, 12, 0, 0.9, 0.1, 3)
    assert d == pm.Detection(np.eye(4), 0.5, 10, 12, 0, 0.9, 0.1, 3)  # NaN turn margins alike
    moved = np.eye(4)
    moved[0, 3] = 1.0
    assert d != pm.Detection(moved, 0.5, 10, 12, 0, 0.9, 0.1, 3) and d != pm.Detection(np.eye(4), 0.6, 10, 12, 0, 0.9, 0.1, 3)
    assert pm.MatchResult((d,), 5, 1, 100, {"total": 1.0}) == pm.MatchResult((d,), 5, 1, 100, {"total": 2.0})
    assert pm.MatchResult((d,), 5, 1, 100, {}) != pm.MatchResult((), 5, 1, 100, {})
    assert pm.ICPResult(np.eye(4), 1.0, 0.1, 4, True) == pm.ICPResult(np.eye(4), 1.0, 0.1, 4, True) != pm.ICPResult(moved, 1.0, 0.1, 4, True)
    with pytest.raises(TypeError, match="unhashable type: 'Detection'"):
        hash(d)
    # Every public record with an array field compares so (a new one that forgets it fails here).
    import dataclasses
    import importlib
    import pkgutil
    import typing

    checked = []
    for info in pkgutil.walk_packages(pm.__path__, "ppf_meam."):
        module = importlib.import_module(info.name)
        for name in getattr(module, "__all__", ()):
            cls = getattr(module, name)
            if isinstance(cls, type) and dataclasses.is_dataclass(cls) and cls.__module__ == info.name:
                hints = typing.get_type_hints(cls)
                if any("ndarray" in str(hints[f.name]) for f in dataclasses.fields(cls)):
                    checked.append(name)
                    assert "equal_by_value" in cls.__eq__.__qualname__ and cls.__hash__ is None, name
    assert {"RegionOfInterest", "Scene", "Estimate", "Detection", "ICPResult", "Camera", "SimulatedScene", "CalibrationFit"} <= set(checked), checked


def test_model_build_is_independent_of_threads(bracket_edges):
    p, t, d = bracket_edges
    a = pm.PPFModel.build(p, t, kind="boundary", units="mm", num_threads=1)
    b = pm.PPFModel.build(p, t, kind="boundary", units="mm", num_threads=2)
    assert a.diameter == b.diameter and a.n_entries == b.n_entries
    np.testing.assert_array_equal(a.points, b.points)


def test_nothing_found_is_an_empty_result(bracket_edges):
    p, t, d = bracket_edges
    model = pm.PPFModel.build(p, t, kind="boundary", units="mm", diameter=d)
    rng = np.random.default_rng(0)
    # A scene of unrelated, scattered points far apart: no pair lies within D.
    far = rng.uniform(-1, 1, (50, 3)).astype(np.float32) * 100 * d
    dirs = rng.normal(size=(50, 3)).astype(np.float32)
    res = model.match(far, dirs)
    assert len(res) == 0 and res.poses.shape == (0, 4, 4)


def test_views_keep_pairs_apart(bracket_edges):
    p, t, d = bracket_edges
    keep = pm.voxel_downsample(p, 0.04 * d)
    p, t = p[keep], t[keep]
    up_down = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, -1.0]])
    one = pm.PPFModel.build(p, t, kind="boundary", units="mm", diameter=d, sampling_fraction=0.0)
    half = (np.arange(len(p)) % 2).astype(np.int64)
    two = pm.PPFModel.build(p, t, kind="boundary", units="mm", diameter=d, views=half, view_directions=up_down, sampling_fraction=0.0)
    assert two.n_views == 2 and one.n_views == 1 and two.n_points == one.n_points == len(p)
    np.testing.assert_array_equal(two.view_points(1), np.flatnonzero(half == 1))
    for bad in (2, -1):
        with pytest.raises(pm.InvalidInputError, match="view"):
            two.view_points(bad)
    # Pairs only inside a view: about half the entries of one view over all points.
    assert 0.35 * one.n_entries < two.n_entries < 0.65 * one.n_entries
    # The seen view is the one on the sensor's side: the part 300 mm in front of the sensor
    # (looking along +z) shows the sensor its -z side, and turned over its +z side.
    T = np.eye(4)
    T[2, 3] = 300.0
    assert two.seen_view(T) == 1
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    assert two.seen_view(T) == 0


def test_a_place_several_views_show_is_one_point_with_its_pairs_stored_once(bracket_edges, tmp_path):
    p, t, d = bracket_edges
    dirs = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
    solo = pm.PPFModel.build(p, t, kind="boundary", units="mm", diameter=d)
    # Two views that show every point (jittered within a fraction of the voxel) and a third
    # that shows a half: the points, and all pairs, are those of one view.
    rng = np.random.default_rng(0)
    jitter = rng.uniform(-1e-4, 1e-4, p.shape) * d
    q = np.concatenate([p, p + jitter, p[: len(p) // 2]]).astype(np.float32)
    views = np.repeat([0, 1, 2], [len(p), len(p), len(p) // 2])
    multi = pm.PPFModel.build(q, np.concatenate([t, t, t[: len(p) // 2]]), kind="boundary", units="mm", diameter=d, views=views, view_directions=dirs)
    assert abs(multi.n_points - solo.n_points) <= 0.02 * solo.n_points
    same = pm.PPFModel.build(multi.points, multi.directions, kind="boundary", units="mm", diameter=d, sampling_fraction=0.0)
    assert multi.n_entries == same.n_entries
    assert len(multi.view_points(0)) == multi.n_points and len(multi.view_points(2)) < 0.6 * multi.n_points
    # The model file keeps the views.
    multi.save(tmp_path / "multi.ppfm")
    back = pm.PPFModel.load(tmp_path / "multi.ppfm")
    assert back.n_views == 3 and back.n_entries == multi.n_entries
    np.testing.assert_array_equal(back.view_directions, multi.view_directions)
    for v in range(3):
        np.testing.assert_array_equal(back.view_points(v), multi.view_points(v))


def test_voxel_downsample_and_knn_normals():
    rng = np.random.default_rng(1)
    pts = rng.uniform(0, 10, (2000, 3)).astype(np.float32)
    pts[:, 2] = 5.0
    idx = pm.voxel_downsample(pts, 1.0)
    assert 50 < len(idx) <= 100 and len(set(idx.tolist())) == len(idx)
    n = pm.estimate_normals(pts, k=10, viewpoint=(0.0, 0.0, 100.0))
    assert np.all(n[:, 2] > 0.999)


def test_tangents_of_a_noisy_circle_are_perpendicular_to_the_radius():
    a = np.linspace(0, 2 * np.pi, 400, endpoint=False)
    pts = np.stack([50 * np.cos(a), 50 * np.sin(a), np.zeros_like(a)], axis=1).astype(np.float32)
    pts += np.random.default_rng(2).normal(0, 0.05, pts.shape).astype(np.float32)
    idx, tan = pm.estimate_tangents(pts, inlier_distance=0.3, k=8)
    assert len(idx) > 380
    radial = pts[idx] / np.linalg.norm(pts[idx], axis=1, keepdims=True)
    assert np.median(np.abs(np.sum(radial * tan, axis=1))) < 0.05


def test_native_stub_matches_the_module():
    r = subprocess.run([sys.executable, "-m", "mypy.stubtest", "ppf_meam._core"], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr


def test_package_sources_type_check(tmp_path):
    # The package ships py.typed: its own annotations must hold (settings: pyproject's [tool.mypy]).
    root = Path(__file__).resolve().parents[1]
    r = subprocess.run([sys.executable, "-m", "mypy", "--cache-dir", str(tmp_path)], capture_output=True, text=True, cwd=root)
    assert r.returncode == 0, r.stdout + r.stderr


def test_demo_cli_runs_and_finds_everything():
    r = subprocess.run([sys.executable, "-m", "ppf_meam.cli", "engine-demo", "--scenes", "1", "--instances", "2", "--json"], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "found 4 of 4 instances" in r.stdout
