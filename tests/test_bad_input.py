"""Bad input gets a clear, typed error naming the argument; damaged model files are refused."""

from __future__ import annotations

import os
import struct
from pathlib import Path

import numpy as np
import pytest
import trimesh

import ppf_meam as pm
from ppf_meam import InvalidInputError, ModelFileError
from ppf_meam.mesh import crease_edges
from ppf_meam.parts import l_bracket


@pytest.fixture(scope="module")
def model_and_points():
    mesh = l_bracket()
    p, t = crease_edges(mesh, min_angle_deg=30.0, spacing=2.0)
    return pm.PPFModel.build(p, t, kind="boundary", units="mm"), p, t


@pytest.fixture(scope="module")
def model_file(tmp_path_factory, model_and_points):
    path = tmp_path_factory.mktemp("models") / "bracket.ppfm"
    model_and_points[0].save(path)
    return path


def test_invalid_input_error_is_a_value_error():
    assert issubclass(InvalidInputError, ValueError) and issubclass(ModelFileError, ValueError)


@pytest.mark.parametrize(
    "points, directions, argument",
    [
        (np.zeros((0, 3), np.float32), np.zeros((0, 3), np.float32), "points"),
        (np.full((10, 3), np.nan, np.float32), np.ones((10, 3), np.float32), "points"),
        (np.zeros((10, 2), np.float32), np.ones((10, 3), np.float32), "points"),
        (np.zeros((10, 3, 1), np.float32), np.ones((10, 3), np.float32), "points"),
        (np.array([["a", "b", "c"]]), np.ones((1, 3), np.float32), "points"),
        (np.ones((10, 3), np.float32), np.ones((9, 3), np.float32), "directions"),
        (np.ones((10, 3), np.float32), np.zeros((10, 3), np.float32), "directions"),
        ("not an array", np.ones((1, 3), np.float32), "points"),
    ],
)
def test_bad_scenes_and_models_name_the_argument(model_and_points, points, directions, argument):
    model = model_and_points[0]
    with pytest.raises(InvalidInputError, match=f"`{argument}`"):
        model.match(points, directions)
    with pytest.raises(InvalidInputError, match=f"`{argument}`"):
        pm.PPFModel.build(points, directions, kind="boundary", units="mm")


def test_bad_build_parameters(model_and_points):
    _, p, t = model_and_points
    for kwargs, arg in [
        (dict(kind="edges"), "kind"),
        (dict(units=""), "units"),
        (dict(tau_d=0.0), "tau_d"),
        (dict(tau_d=-1.0), "tau_d"),
        (dict(d_angle_deg=0.01), "d_angle"),
        (dict(diameter=-5.0), "diameter"),
        (dict(sampling_fraction=2.0), "sampling_fraction"),
        (dict(views=np.zeros(3, np.int64), view_directions=np.eye(3)), "views"),
        (dict(views=np.zeros(len(p), np.int64)), "view_directions"),
        (dict(views=np.arange(len(p)) % 2, view_directions=np.eye(3)[:1]), "view_directions"),
        (dict(views=np.zeros(len(p), np.int64), view_directions=np.zeros((1, 3))), "view_directions"),
        (dict(num_threads=0), "num_threads"),
    ]:
        full = dict(kind="boundary", units="mm") | kwargs
        with pytest.raises(InvalidInputError, match=arg):
            pm.PPFModel.build(p, t, **full)


def test_all_points_identical_is_refused():
    p = np.ones((20, 3), np.float32)
    with pytest.raises(InvalidInputError, match="extent"):
        pm.PPFModel.build(p, np.tile([1.0, 0, 0], (20, 1)), kind="boundary", units="mm")


def test_bad_match_config():
    for kwargs in [dict(ref_fraction=0.0), dict(ref_fraction=1.5), dict(max_results=0), dict(verify_distance=-1.0), dict(cluster_rotation_deg=200.0), dict(max_entries_per_key=-1),
                   dict(cluster_rotation_deg=True), dict(max_direction_angle_deg=float("nan")), dict(sign_tolerance_deg="5"),
                   # Beyond what the core takes: refused here, not at the first match.
                   dict(cluster_translation=50.0), dict(icp_distance=50.0), dict(max_results=10**5)]:
        with pytest.raises(InvalidInputError, match=next(iter(kwargs))):
            pm.MatchConfig(**kwargs)


def test_the_estimators_vote_has_its_own_preset_to_change_a_field_of():
    from ppf_meam.estimator import EstimatorConfig

    assert pm.MatchConfig.for_estimator() == EstimatorConfig().match
    changed = pm.MatchConfig.for_estimator(ref_fraction=0.1)
    # One field changed, the estimator's others kept (a bare MatchConfig() votes with P_referred 1).
    assert (changed.ref_fraction, changed.referred_fraction, changed.verify_distance) == (0.1, 0.2, 0.03)
    assert pm.MatchConfig().referred_fraction == 1.0
    with pytest.raises(InvalidInputError, match="no field 'reffraction'"):
        pm.MatchConfig.for_estimator(reffraction=0.1)
    with pytest.raises(InvalidInputError, match="ref_fraction"):
        pm.MatchConfig.for_estimator(ref_fraction=2.0)


def test_bad_surface_refinement():
    from ppf_meam.estimator import SurfaceRefinement

    for kwargs in [dict(max_icp_points=0), dict(coarse_icp_points=5), dict(coarse_icp_points=2.5), dict(candidate_factor=0), dict(rounds=1.5), dict(surface_candidates=-1), dict(clear_margin=2.0),
                   dict(surface_sampling_fraction=0.0), dict(surface_d_angle_deg=90.0), dict(surface_match="fast"),
                   dict(free_space_tolerance=0.0), dict(free_space_weight=-1.0),
                   dict(focus_factor=-1), dict(focus_factor=1.5), dict(focus_radius=0.0), dict(focus_ref_fraction=0.0), dict(focus_candidates=0),
                   dict(clear_evidence=1.5), dict(clear_evidence=-0.1), dict(explore_places=-1), dict(explore_places=2.0), dict(explore_radius=0.0), dict(explore_surface_candidates=-1), dict(explore_surface_candidates=1.5),
                   dict(clear_telling_edges=1.5), dict(clear_telling_edges=0.1), dict(telling_edges_floor=-0.1), dict(telling_turn_gap=float("nan")),
                   dict(blind_toss_confidence=0.6), dict(blind_toss_confidence=float("nan")), dict(min_turn_confidence=1.5), dict(min_turn_confidence=float("nan")),
                   dict(coarse_icp_patience=-1), dict(coarse_icp_patience=1.5), dict(image_weight=-1.0), dict(image_weight=float("nan")), dict(image_reach=0.0),
                   dict(polish_weight=-0.5), dict(polish_weight=float("inf")), dict(polish_max_turn_deg=-1.0),
                   dict(rounds=10**4), dict(candidate_factor=10**4), dict(focus_candidates=10**4), dict(explore_places=10**4),
                   dict(clear_telling_contrast=-1.0), dict(clear_telling_contrast=float("nan")), dict(contrast_turn_gap=-0.5), dict(contrast_turn_gap=1e4),
                   dict(turn_recheck="yes"), dict(turn_recheck=1), dict(contrast_below=1.5), dict(contrast_below=-0.1),
                   dict(clear_free_space=-0.1), dict(clear_free_space=1.5), dict(clear_free_space=float("nan"))]:
        with pytest.raises(InvalidInputError, match=next(iter(kwargs))):
            SurfaceRefinement(**kwargs)
    # numpy's scalars are numbers like any other (kept as plain floats, as JSON writes them).
    assert type(SurfaceRefinement(icp_tolerance=np.float32(0.01), same_place=np.float32(0.1)).icp_tolerance) is float


def test_numpy_scalars_are_numbers_in_every_setting():
    from ppf_meam.dled import DLED
    from ppf_meam.estimator import CloudEdges
    from ppf_meam.meam import MEAMParams

    assert type(CloudEdges(dark_below=np.float32(0.3)).dark_below) is float
    assert DLED(threshold=np.float32(0.1)).threshold == pytest.approx(0.1)
    assert MEAMParams(crease_angle_deg=np.int64(30)).crease_angle_deg == 30
    # Every range-checked field keeps a plain int, float or bool: a float32 fraction of D
    # carried float32 arithmetic into the estimate, and numpy's types into a config's repr.
    from ppf_meam.estimator import EstimatorConfig, SurfaceRefinement

    made = [
        (pm.MatchConfig(ref_fraction=np.float32(0.2), max_results=np.int64(3), icp_distance=np.float32(0.05), refine=np.bool_(True)), ("ref_fraction", "max_results", "icp_distance", "refine")),
        (SurfaceRefinement(coarse_distance=np.float32(0.1), rounds=np.int32(2), coarse_icp_points=np.int64(300), normal_window=np.int64(3)), ("coarse_distance", "rounds", "coarse_icp_points", "normal_window")),
        (CloudEdges(jump_fraction=np.float32(0.02)), ("jump_fraction",)),
        (EstimatorConfig(sampling_fraction=np.float32(0.02), tangent_k=np.int64(8), foreground_tolerance=np.float32(0.1), band_px=np.int16(4)), ("sampling_fraction", "tangent_k", "foreground_tolerance", "band_px")),
        (MEAMParams(n_views=np.int64(10), sampling_fraction=np.float32(0.02), depth_jump_fraction=np.float32(0.02)), ("n_views", "sampling_fraction", "depth_jump_fraction")),
    ]
    for config, names in made:
        for name in names:
            assert type(getattr(config, name)) in (int, float, bool), (type(config).__name__, name, type(getattr(config, name)))
    assert pm.MatchConfig(ref_fraction=np.float32(0.2)).ref_fraction == float(np.float32(0.2))
    for bad in (lambda: DLED(threshold=True), lambda: MEAMParams(crease_angle_deg=True)):
        with pytest.raises(InvalidInputError):
            bad()


def test_bad_cloud_edges():
    from ppf_meam.estimator import CloudEdges, EstimatorConfig
    from ppf_meam.pointcloud import organized_edges

    for kwargs in [dict(jump_fraction=0.0), dict(jump_fraction=float("nan")), dict(jump_fraction=True), dict(crease_angle_deg=0.5), dict(crease_angle_deg=200.0), dict(dark_below=0.0), dict(dark_below=1.5), dict(dark_below=True), dict(dark_below="0.3")]:
        with pytest.raises(InvalidInputError, match=next(iter(kwargs))):
            CloudEdges(**kwargs)
    with pytest.raises(InvalidInputError, match="cloud_edges"):
        EstimatorConfig(cloud_edges="on")
    with pytest.raises(InvalidInputError, match="no field 'jump'"):
        EstimatorConfig().with_settings(cloud_edges="jump=0.1")
    # Text settings: on (as they are, or the defaults), off, or fields (which turn them on).
    assert EstimatorConfig().cloud_edges is None and EstimatorConfig().with_settings(cloud_edges="on").cloud_edges == CloudEdges()
    tuned = EstimatorConfig().with_settings(cloud_edges="jump_fraction=0.03")
    assert tuned.cloud_edges == CloudEdges(jump_fraction=0.03) and tuned.with_settings(cloud_edges=" ON ").cloud_edges == tuned.cloud_edges
    assert tuned.with_settings(cloud_edges="off").cloud_edges is None
    assert EstimatorConfig().with_settings(cloud_edges="dark_below=none").cloud_edges == CloudEdges(dark_below=None)
    grid = np.zeros((4, 5, 3), np.float32)
    depth = np.ones((4, 5), np.float32)
    for args, kw, what in [
        ((grid, grid, depth[:3]), {}, "depth"),
        ((grid[:, :, :2], grid, depth), {}, "points"),
        ((grid, grid.astype(np.int32), depth), {}, "normals"),
        ((grid, grid, depth), dict(jump=-1.0), "jump"),
        ((grid, grid, depth), dict(crease_angle_deg=0.0), "crease_angle_deg"),
        ((grid[:0], grid[:0], depth[:0]), {}, "empty"),
    ]:
        with pytest.raises(InvalidInputError, match=what):
            organized_edges(*args, **{"jump": 1.0, "crease_angle_deg": 30.0, **kw})

def test_settings_from_text_are_parsed_or_refused_by_name():
    from ppf_meam.estimator import EstimatorConfig, SurfaceRefinement

    c = EstimatorConfig().with_settings(surface="coarse_icp_points=250, focus_factor=1,flip_align=0.1", match="ref_fraction=0.1,refine=false")
    assert (c.surface.coarse_icp_points, c.surface.focus_factor, c.surface.flip_align) == (250, 1, 0.1)
    assert c.match.ref_fraction == 0.1 and c.match.refine is False
    assert EstimatorConfig().with_settings(surface="coarse_icp_points=none").surface.coarse_icp_points is None
    assert EstimatorConfig().with_settings() == EstimatorConfig()
    # Each value is read as its field's declared type, whatever the config holds now; empty items are skipped.
    c = c.with_settings(surface="coarse_icp_points=none,", match="sign_tolerance_deg=2.5")
    assert c.surface.coarse_icp_points is None and c.match.sign_tolerance_deg == 2.5
    with pytest.raises(InvalidInputError, match="cannot be set from text"):
        EstimatorConfig().with_settings(surface="surface_match=x")
    with pytest.raises(InvalidInputError, match="string"):
        EstimatorConfig().with_settings(surface={"focus_factor": 1})
    for surface, named in [("no_such_field=1", "no_such_field"), ("focus_factor=two", "focus_factor"), ("focus_factor=-1", "focus_factor"),
                           ("coarse_icp_points=4", "coarse_icp_points"), ("coarse_icp_points=lots", "int or none")]:
        with pytest.raises(InvalidInputError, match=named):
            EstimatorConfig().with_settings(surface=surface)
    with pytest.raises(InvalidInputError, match="refine"):
        EstimatorConfig().with_settings(match="refine=maybe")
    with pytest.raises(InvalidInputError, match="SurfaceRefinement"):
        EstimatorConfig(surface=None).with_settings(surface="focus_factor=1")
    # "off": no second stage; "on": the config's own settings back, or the defaults.
    assert EstimatorConfig().with_settings(surface=" OFF ").surface is None
    assert EstimatorConfig(surface=None).with_settings(surface="on").surface == SurfaceRefinement()
    assert c.with_settings(surface="on").surface == c.surface


def test_bad_point_set_calls():
    with pytest.raises(InvalidInputError, match="cloud"):
        pm.estimate_normals_organized(np.zeros((10, 3), np.float32), max_distance=1.0)
    with pytest.raises(InvalidInputError, match="cloud"):
        pm.estimate_normals_organized(np.zeros((4, 4, 3), np.int32), max_distance=1.0)
    # An all-NaN organized cloud is valid input with no normals, not a crash.
    n = pm.estimate_normals_organized(np.full((4, 5, 3), np.nan, np.float32), max_distance=1.0)
    assert n.shape == (4, 5, 3) and np.isnan(n).all()
    pts, _ = pm.organized_to_points(np.full((4, 5, 3), np.nan, np.float32))
    assert pts.shape == (0, 3)
    with pytest.raises(InvalidInputError, match="voxel_size"):
        pm.voxel_downsample(np.ones((3, 3), np.float32), 0.0)
    with pytest.raises(InvalidInputError, match="k"):
        pm.estimate_tangents(np.ones((3, 3), np.float32), inlier_distance=1.0, k=1)
    with pytest.raises(InvalidInputError, match="init"):
        pm.icp(np.ones((3, 3)), np.ones((3, 3)), np.ones((3, 3)), np.ones((3, 3)), init=np.eye(3), max_correspondence_distance=1.0)
    bad_rot = np.eye(4)
    bad_rot[0, 0] = 2.0
    with pytest.raises(InvalidInputError, match="init"):
        pm.icp(np.ones((3, 3)), np.ones((3, 3)), np.ones((3, 3)), np.ones((3, 3)), init=bad_rot, max_correspondence_distance=1.0)
    with pytest.raises(InvalidInputError, match="method"):
        pm.icp(np.ones((3, 3)), np.ones((3, 3)), np.ones((3, 3)), np.ones((3, 3)), kind="boundary", method="point_to_plane", max_correspondence_distance=1.0)


def test_round_trip_keeps_the_model(model_and_points, model_file):
    model, p, t = model_and_points
    loaded = pm.PPFModel.load(model_file)
    assert repr(loaded) == repr(model)
    np.testing.assert_array_equal(loaded.points, model.points)
    assert loaded.units == "mm" and loaded.library_version == pm.__version__
    a = model.match(p, t)
    b = loaded.match(p, t)
    np.testing.assert_array_equal(a.poses, b.poses)


def test_save_is_atomic_and_leaves_no_temporary_files(model_and_points, tmp_path):
    model = model_and_points[0]
    target = tmp_path / "m.ppfm"
    target.write_bytes(b"old contents")
    model.save(target)
    assert [x.name for x in tmp_path.iterdir()] == ["m.ppfm"]
    pm.PPFModel.load(target)
    with pytest.raises(OSError):
        model.save(tmp_path / "missing-dir" / "m.ppfm")
    # The operating system's refusal comes as its own OSError subclass, naming the path.
    with pytest.raises(IsADirectoryError, match=str(tmp_path)):
        model.save(tmp_path)
    assert [x.name for x in tmp_path.iterdir()] == ["m.ppfm"]
    # A device or pipe is not replaced by a regular file (as root, /dev/null would be).
    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    with pytest.raises(InvalidInputError, match=r"`path`: .*pipe is not a regular file"):
        model.save(fifo)
    link = tmp_path / "null"
    link.symlink_to("/dev/null")
    with pytest.raises(InvalidInputError, match="is not a regular file"):
        model.save(link)
    assert fifo.is_fifo() and link.is_symlink() and Path("/dev/null").is_char_device()


def test_truncated_files_are_refused_at_every_tenth(model_file, tmp_path):
    data = model_file.read_bytes()
    for k in range(10):
        cut = tmp_path / f"cut{k}.ppfm"
        cut.write_bytes(data[: len(data) * k // 10])
        with pytest.raises(ModelFileError, match="truncated|not a ppf-meam model"):
            pm.PPFModel.load(cut)


def test_flipped_bytes_are_refused(model_file, tmp_path):
    data = bytearray(model_file.read_bytes())
    rng = np.random.default_rng(0)
    for pos in list(rng.integers(24, len(data), 20)) + [24, len(data) - 1]:
        bad = bytearray(data)
        bad[pos] ^= 0xFF
        f = tmp_path / "flipped.ppfm"
        f.write_bytes(bytes(bad))
        with pytest.raises(ModelFileError, match="corrupted"):
            pm.PPFModel.load(f)


def test_wrong_magic_newer_version_and_missing_file(model_file, tmp_path):
    data = model_file.read_bytes()
    f = tmp_path / "foreign.ppfm"
    f.write_bytes(b"PLY\n" + data[4:])
    with pytest.raises(ModelFileError, match="not a ppf-meam model"):
        pm.PPFModel.load(f)
    newer = data[:8] + struct.pack("<I", 99) + data[12:]
    f.write_bytes(newer)
    with pytest.raises(ModelFileError, match="newer ppf-meam"):
        pm.PPFModel.load(f)
    older = data[:8] + struct.pack("<I", 1) + data[12:]
    f.write_bytes(older)
    with pytest.raises(ModelFileError, match="model format 1.*rebuild the model"):
        pm.PPFModel.load(f)
    f.write_bytes(data + b"\0\0")
    with pytest.raises(ModelFileError, match="trailing"):
        pm.PPFModel.load(f)
    with pytest.raises(FileNotFoundError, match="path"):
        pm.PPFModel.load(tmp_path / "nothing-here.ppfm")


def test_seen_share_names_the_bad_argument():
    from ppf_meam.meam import seen_share

    mesh = l_bracket()
    pts = np.asarray(mesh.vertices[:20], dtype=np.float32)
    nrm = np.asarray(mesh.vertex_normals[:20], dtype=np.float32)
    views = np.eye(3)
    with pytest.raises(InvalidInputError, match="`mesh`"):
        seen_share("not a mesh", pts, nrm, views, diameter=50.0)
    with pytest.raises(InvalidInputError, match="`points`"):
        seen_share(mesh, pts[:, :2], nrm, views, diameter=50.0)
    with pytest.raises(InvalidInputError, match="`points`"):
        seen_share(mesh, np.full((3, 3), np.nan), nrm[:3], views, diameter=50.0)
    with pytest.raises(InvalidInputError, match="`normals`"):
        seen_share(mesh, pts, nrm[:5], views, diameter=50.0)
    with pytest.raises(InvalidInputError, match="`directions`"):
        seen_share(mesh, pts, nrm, np.zeros((0, 3)), diameter=50.0)
    with pytest.raises(InvalidInputError, match="`directions`"):
        seen_share(mesh, pts, nrm, np.zeros((2, 3)), diameter=50.0)
    with pytest.raises(InvalidInputError, match="`diameter`"):
        seen_share(mesh, pts, nrm, views, diameter=0.0)


# A small registered scene (a raised patch on a plane) and a 4-view L-bracket model: enough to
# reach every step of `estimate` quickly.
_H, _W = 64, 80
_K = np.array([[400.0, 0, 40], [0, 400.0, 32], [0, 0, 1]])


def _patch_scene(**kw):
    from ppf_meam.estimator import Scene

    image = np.zeros((_H, _W), np.uint8)
    image[20:44, 25:55] = 200
    v, u = np.mgrid[0:_H, 0:_W].astype(np.float32)
    z = np.full((_H, _W), 500.0, np.float32)
    z[20:44, 25:55] = 480.0
    cloud = np.stack([(u - 40) / 400 * z, (v - 32) / 400 * z, z], -1).astype(np.float32)
    return Scene(**{"image": image, "cloud": cloud, "K": _K, **kw})


@pytest.fixture(scope="module")
def small_estimator():
    from ppf_meam.estimator import PoseEstimator
    from ppf_meam.meam import MEAMParams, build_meam_model

    mesh = l_bracket()
    model = build_meam_model(mesh, params=MEAMParams(n_views=4), num_threads=1, progress=False)
    return model, mesh, PoseEstimator(model, surface=mesh, num_threads=1)


def test_scenes_take_any_float_cloud_and_refuse_what_would_give_a_silent_empty_result(small_estimator):
    _, _, est = small_estimator
    scene = _patch_scene()
    base = est.estimate(scene)
    assert len(base) > 0
    # float64 (or byte-swapped) clouds are the same scene to the core.
    for dtype in (np.float64, ">f4"):
        other = est.estimate(_patch_scene(cloud=scene.cloud.astype(dtype)))
        assert np.array_equal(other.poses_sensor, base.poses_sensor)
    for kw, named in [({"K": [[400, 0, np.nan], [0, 400, 32], [0, 0, 1]]}, "`K`"), ({"K": "abc"}, "`K`"),
                      ({"K": _K * (1 + 1j)}, "`K`"), ({"dist": [np.nan, 0, 0, 0, 0]}, "`dist`"),
                      ({"dist": [0.1, 0.0]}, "`dist`"), ({"image": np.zeros((0, 0), np.uint8)}, "empty"),
                      ({"units": None}, "`units`"), ({"units": ""}, "`units`"), ({"units": "metres"}, "`units` must be a length unit"),
                      # 0-255 levels in a float image would read as all white
                      ({"image": np.full((_H, _W), 200.0, np.float32)}, r"\[0, 1\]")]:
        with pytest.raises(InvalidInputError, match=named):
            _patch_scene(**kw)


def test_a_cloud_too_sparse_for_normals_finds_nothing_rather_than_failing(small_estimator):
    _, _, est = small_estimator
    # fx = fy = 100: the cloud's points lie 5 mm apart, no normal within the ICP distance.
    sparse = _patch_scene(K=np.array([[100.0, 0, 40], [0, 100.0, 32], [0, 0, 1]]))
    sparse = _patch_scene(cloud=sparse.cloud * np.array([4, 4, 1], np.float32))
    result = est.estimate(sparse)
    assert len(result) == 0 and result.poses_sensor.shape == (0, 4, 4)
    assert "too far apart for surface normals" in result.empty_reason and result.to_json()["empty_reason"] == result.empty_reason
    # One that voted has no reason to give.
    assert est.estimate(_patch_scene()).empty_reason is None
    # Nothing verified: said too (an empty result had no reason).
    from ppf_meam.estimator import EstimatorConfig, PoseEstimator

    model, mesh, _ = small_estimator
    strict = EstimatorConfig(surface=None, match=pm.MatchConfig(instance_score_fraction=1.0, verify_distance=1e-6))
    result = PoseEstimator(model, surface=mesh, num_threads=1, config=strict).estimate(_patch_scene())
    assert len(result) == 0 and "no pose of the B2B-TL vote passed its verification" in result.empty_reason


def test_an_image_without_edges_says_whether_it_is_dark_or_saturated(small_estimator):
    _, _, est = small_estimator
    for level, says in ((0, "median gray 0 there: too dark"), (255, "median gray 255 there: over-exposed")):  # white was told "too dark"
        result = est.estimate(_patch_scene(image=np.full((_H, _W), level, np.uint8)))
        assert len(result) == 0 and says in result.empty_reason, result.empty_reason
    # No point lands in the image at all: the calibration, not the light (it read "median gray 0: too dark").
    aside = np.eye(4)
    aside[0, 3] = 5000.0
    result = est.estimate(_patch_scene(T_cam_sensor=aside, dist=np.zeros(5)))
    assert len(result) == 0 and "no cloud point lands in the image" in result.empty_reason, result.empty_reason


def test_a_region_of_interest_that_holds_no_point_says_so(small_estimator):
    from ppf_meam.estimator import RegionOfInterest

    _, _, est = small_estimator
    T = np.eye(4)
    T[2, 3] = 0.49  # metres: the box lies by the sensor, no cloud point in it
    result = est.estimate(_patch_scene(roi=RegionOfInterest(T, np.full(3, 0.2))))
    assert len(result) == 0 and "no cloud point lies in the region of interest" in result.empty_reason


def test_a_cloud_in_another_unit_than_it_says_is_refused(small_estimator):
    _, _, est = small_estimator
    scene = _patch_scene()
    for factor in (1e-3, 1e5):  # metres read as mm; a span of 10^7 mm
        with pytest.raises(InvalidInputError, match=r"the cloud's points span .* is the cloud in mm"):
            est.estimate(_patch_scene(cloud=scene.cloud * np.float32(factor)))
    # A few stray points far off do not decide it.
    stray = scene.cloud.copy()
    stray[::16, ::16] = (0.0, 0.0, 1e9)
    assert est.estimate(_patch_scene(cloud=stray)).empty_reason is None


def test_k_must_be_upper_triangular_with_its_last_row_0_0_1():
    K = np.array(_K, dtype=float)
    with pytest.raises(InvalidInputError, match=r"\(transposed\?\)"):
        _patch_scene(K=K.T)
    skewed = K.copy()
    skewed[1, 0] = 3.0
    with pytest.raises(InvalidInputError, match=r"\[0, fy, cy\]"):
        _patch_scene(K=skewed)
    # Nine numbers in any shape are K row by row, as a flat list from a file is.
    np.testing.assert_array_equal(_patch_scene(K=K.ravel()).K, K)
    # A unit in any case is the model's.
    assert _patch_scene(units=" MM").units == "mm"
    # K in this image's pixels: a placeholder, or a principal point outside the image.
    for bad in (np.eye(3), np.array([[400.0, 0, 400], [0, 400, 32], [0, 0, 1]]), np.array([[1e300, 0, 40], [0, 1e300, 32], [0, 0, 1]])):
        with pytest.raises(InvalidInputError, match="is not in the pixels of this 80 x 64 image"):
            _patch_scene(K=bad)


def test_a_cloud_behind_the_camera_is_refused():
    scene = _patch_scene()
    with pytest.raises(InvalidInputError, match=r"`cloud`: 100% of its points lie behind the camera \(z <= 0 in the camera frame\)"):
        _patch_scene(cloud=scene.cloud * np.float32([1, 1, -1]))
    flip = np.diag([1.0, -1.0, -1.0, 1.0])  # a half turn about x: the sensor looks away
    with pytest.raises(InvalidInputError, match="after T_cam_sensor"):
        _patch_scene(T_cam_sensor=flip)
    # The same turn applied to the cloud too: in front again (T given as a flat list of 16, or array).
    cloud = scene.cloud * np.float32([1, -1, -1])
    for flat in (flip.ravel().tolist(), flip.ravel()):
        np.testing.assert_array_equal(_patch_scene(cloud=cloud, T_cam_sensor=flat).T_cam_sensor, flip)
    with pytest.raises(InvalidInputError, match="`T_cam_sensor` must be a 4x4 matrix"):
        _patch_scene(cloud=cloud, T_cam_sensor=flip.reshape(2, 8))
    # Some points behind it (a sensor's stray returns, 40 %) do not decide it; most do.
    stray = scene.cloud.copy()
    flip = np.random.default_rng(0).random(stray.shape[:2]) < 0.4
    stray[flip] *= np.float32([1, 1, -1])
    _patch_scene(cloud=stray)
    stray[~flip & (np.random.default_rng(1).random(stray.shape[:2]) < 0.3)] *= np.float32([1, 1, -1])  # 40 + 60 x 30 = 58 %
    with pytest.raises(InvalidInputError, match=r"`cloud`: 5\d% of its points lie behind the camera"):
        _patch_scene(cloud=stray)


def test_a_mesh_in_the_wrong_unit_is_refused_before_the_build():
    from ppf_meam.meam import build_meam_model

    metres = l_bracket().copy()
    metres.apply_scale(1e-3)  # a CAD file in metres read as mm: an 0.1 mm part
    with pytest.raises(InvalidInputError, match=r"no part for a bin is that small; is the mesh in another unit"):
        build_meam_model(metres, progress=False)
    huge = l_bracket().copy()
    huge.apply_scale(1e3)
    with pytest.raises(InvalidInputError, match="that large"):
        build_meam_model(huge, progress=False)
    # The unit's name in any case (a model and a scene written apart agree); an unknown one refused.
    with pytest.raises(InvalidInputError, match="that small"):
        build_meam_model(metres, units=" MM", progress=False)
    with pytest.raises(InvalidInputError, match="`units` must be a length unit"):
        build_meam_model(metres, units="millimetre", progress=False)
    # Labelled in metres, the 0.1 m part is a part.
    with pytest.raises(InvalidInputError, match="`diameter`"):
        build_meam_model(metres, units="m", diameter=1.0, progress=False)


def test_an_open_mesh_is_measured_and_warned_of(caplog):
    from ppf_meam.meam import MEAMParams, build_meam_model
    from ppf_meam.mesh import open_border_length

    closed = l_bracket()
    assert open_border_length(closed) == 0.0
    # Split at its creases (each face its own vertices, as a CAD export writes them): still closed.
    assert open_border_length(trimesh.Trimesh(closed.triangles.reshape(-1, 3), np.arange(3 * len(closed.faces)).reshape(-1, 3), process=False)) == 0.0
    triangle = trimesh.Trimesh([[0, 0, 0], [3, 0, 0], [0, 4, 0]], [[0, 1, 2]], process=False)
    assert open_border_length(triangle) == pytest.approx(12.0)
    with pytest.raises(InvalidInputError, match="`mesh` must be a non-empty trimesh.Trimesh"):
        open_border_length("part.stl")
    # A face of the export missing: its rim is the border, and the build says so (and goes on).
    holed = trimesh.Trimesh(closed.vertices, closed.faces[np.argsort(-closed.area_faces)[2:]], process=False)
    assert open_border_length(holed) > 0.1 * np.linalg.norm(closed.extents)
    with caplog.at_level("WARNING", logger="ppf_meam.meam"):
        build_meam_model(holed, params=MEAMParams(n_views=4), num_threads=1, progress=False)
    assert "`mesh` is open" in caplog.text and "missing faces" in caplog.text
    caplog.clear()
    with caplog.at_level("WARNING", logger="ppf_meam.meam"):
        build_meam_model(closed, params=MEAMParams(n_views=4), num_threads=1, progress=False)
    assert "open" not in caplog.text


def test_a_mesh_wound_both_ways_gives_its_crease_edges():
    # A CAD export with half its triangles facing inwards: cleaning rewinds it (trimesh's
    # fix_winding, which needs networkx, a dependency of ours for that).
    mesh = l_bracket()
    flipped = mesh.faces.copy()
    flipped[::2] = flipped[::2, ::-1]
    p, t = crease_edges(trimesh.Trimesh(mesh.vertices, flipped, process=False), min_angle_deg=30.0, spacing=2.0)
    p0, _ = crease_edges(mesh, min_angle_deg=30.0, spacing=2.0)
    assert len(p) == len(p0) and np.allclose(np.sort(p, axis=0), np.sort(p0, axis=0), atol=1e-4)


def test_a_binary_stl_cut_short_is_refused_by_its_triangle_count(tmp_path):
    from ppf_meam.mesh import load_mesh

    whole_file = tmp_path / "part.stl"
    l_bracket().export(whole_file)
    assert len(load_mesh(whole_file).faces) == len(l_bracket().faces)
    cut = tmp_path / "cut.stl"
    cut.write_bytes(whole_file.read_bytes()[:-120])  # the last two triangles and some
    with pytest.raises(InvalidInputError, match=r"damaged binary STL: its header counts \d+ triangles"):
        load_mesh(cut)


def test_estimator_settings_are_checked_where_they_are_given(small_estimator):
    from ppf_meam.estimator import EstimatorConfig, PoseEstimator

    model, mesh, _ = small_estimator
    for kw, named in [({"band_px": -1}, "band_px"), ({"band_px": 2.5}, "band_px"), ({"band_px": 10**6}, "band_px"),
                      ({"foreground_tolerance": float("nan")}, "foreground_tolerance"), ({"background_planes": 2.5}, "background_planes"),
                      ({"sampling_fraction": "0.02"}, "sampling_fraction"), ({"match": "x"}, "match"), ({"surface": "x"}, "surface")]:
        with pytest.raises(InvalidInputError, match=named):
            EstimatorConfig(**kw)
    for kw, named in [({"edges": "canny"}, "edges"), ({"config": "x"}, "config"), ({"num_threads": 10**5}, "num_threads")]:
        with pytest.raises(InvalidInputError, match=named):
            PoseEstimator(model, **kw)
    wrong_size = PoseEstimator(model, edges=lambda gray: np.zeros((3, 3), bool), num_threads=1)
    with pytest.raises(InvalidInputError, match="edge detector"):
        wrong_size.estimate(_patch_scene())
    for kw, named in [({"ref_fraction": "0.5"}, "ref_fraction"), ({"cluster_translation": "0.1"}, "cluster_translation"),
                      ({"spread_keys": "no"}, "spread_keys"), ({"refine": None}, "refine"), ({"max_results": 2**64}, "max_results")]:
        with pytest.raises(InvalidInputError, match=named):
            pm.MatchConfig(**kw)


def test_thread_counts_and_windows_are_bounded():
    from ppf_meam.dled import DLED
    from ppf_meam.pointcloud import estimate_normals_organized

    pts = np.random.default_rng(0).random((100, 3)).astype(np.float32)
    for n in (10**5, 10**9, 0, -1, 2.5, True):
        with pytest.raises(InvalidInputError, match="num_threads"):
            pm.voxel_downsample(pts, 0.1, num_threads=n)
    with pytest.raises(InvalidInputError, match="num_threads"):
        DLED(num_threads=10**5)
    cloud = _patch_scene().cloud
    with pytest.raises(InvalidInputError, match="window"):
        estimate_normals_organized(cloud, max_distance=5.0, window=10**6)


def test_model_building_and_files_refuse_bad_arguments_by_name(tmp_path):
    from ppf_meam.meam import MEAMParams, build_meam_model
    from ppf_meam.parts import builtin_part

    mesh = l_bracket()
    for kw, named in [({"diameter": 0}, "diameter"), ({"diameter": 1.0}, "does not fit the mesh"), ({"diameter": 1e6}, "does not fit the mesh"),
                      ({"num_threads": -1}, "num_threads"), ({"params": "x"}, "params")]:
        with pytest.raises(InvalidInputError, match=named):
            build_meam_model(mesh, progress=False, **kw)
    for kw, named in [({"n_views": 2.5}, "n_views"), ({"n_views": "4"}, "n_views"), ({"image_size": 10**6}, "image_size")]:
        with pytest.raises(InvalidInputError, match=named):
            MEAMParams(**kw)
    # A diameter far below the points' spread leaves no pair to key: a model that could never match.
    pts = np.random.default_rng(1).random((50, 3)).astype(np.float32) * 60
    dirs = np.tile(np.float32([0, 0, 1]), (50, 1))
    with pytest.raises(InvalidInputError, match="no point pairs"):
        pm.PPFModel.build(pts, dirs, kind="surface", units="mm", diameter=1.0)
    with pytest.raises(InvalidInputError, match="path"):
        pm.PPFModel.load(None)
    model = pm.PPFModel.build(pts, dirs, kind="surface", units="mm")
    with pytest.raises(FileNotFoundError, match="no folder"):
        model.save(tmp_path / "absent" / "m.ppfm")
    with pytest.raises(InvalidInputError, match="unknown built-in part"):
        builtin_part("nope")


def test_capture_readers_and_regions_refuse_what_they_cannot_read(tmp_path):
    from ppf_meam.capture import read_camera_file, read_cloud
    from ppf_meam.estimator import RegionOfInterest, SurfaceRefinement

    (tmp_path / "empty.npy").write_bytes(b"")
    with pytest.raises(InvalidInputError, match="empty"):
        read_cloud(tmp_path / "empty.npy")
    for reader, what in ((read_cloud, "cloud"), (read_camera_file, "camera")):
        with pytest.raises(InvalidInputError, match=what):
            reader(None)
    (tmp_path / "deep.json").write_text("[" * 100_000 + "]" * 100_000)
    with pytest.raises(InvalidInputError, match="not valid JSON"):
        read_camera_file(tmp_path / "deep.json")
    with pytest.raises(InvalidInputError, match="T_sensor_roi"):
        RegionOfInterest.from_json({})
    for kw, named in [({"half_extents": "abc"}, "half_extents"), ({"half_extents": np.ones(3) * (1 + 1j)}, "half_extents"), ({"T_sensor_roi": "abc"}, "T_sensor_roi")]:
        with pytest.raises(InvalidInputError, match=named):
            RegionOfInterest(**{"T_sensor_roi": np.eye(4), "half_extents": [1.0, 2.0, 3.0], **kw})
    for kw in ({"max_icp_points": 2**64}, {"candidate_factor": 2**62}, {"coarse_icp_points": 10**9}):
        with pytest.raises(InvalidInputError, match=next(iter(kw))):
            SurfaceRefinement(**kw)


def test_point_set_helpers_check_their_counts_and_factors():
    from ppf_meam.pointcloud import dominant_planes, estimate_normals, icp, sample_edge_points

    pts = np.random.default_rng(2).random((60, 3)).astype(np.float32)
    dirs = np.tile(np.float32([0, 0, 1]), (60, 1))
    for kw, named in [({"max_iterations": 2**64}, "max_iterations"), ({"mad_factor": None}, "mad_factor"), ({"mad_factor": "3"}, "mad_factor"),
                      ({"max_direction_angle_deg": "10"}, "max_direction_angle_deg"), ({"kind": None}, "kind")]:
        with pytest.raises(InvalidInputError, match=named):
            icp(pts, dirs, pts, dirs, max_correspondence_distance=0.1, **kw)
    for kw, named in [({"max_planes": 2.5}, "max_planes"), ({"iterations": -1}, "iterations"), ({"sample": 0}, "sample"), ({"seed": "x"}, "seed")]:
        with pytest.raises(InvalidInputError, match=named):
            dominant_planes(pts, distance=0.01, **kw)
    for kw, named in [({"k": "8"}, "`k`"), ({"inlier_fraction": "0.5"}, "inlier_fraction")]:
        with pytest.raises(InvalidInputError, match=named):
            sample_edge_points(pts, 0.05, **kw)
    with pytest.raises(InvalidInputError, match="`k`"):
        estimate_normals(pts, k=2**64)


def test_point_set_helpers_refuse_what_would_hang_or_answer_wrongly():
    from ppf_meam.pointcloud import MAX_TANGENT_K, dominant_planes, icp, organized_edges

    pts = np.random.default_rng(0).uniform(0, 100, (2000, 3)).astype(np.float32)
    # A voxel so small that the indices saturate: every point was one voxel.
    with pytest.raises(InvalidInputError, match=r"`voxel_size` 1e-30 is too small for points reaching 99.99"):
        pm.voxel_downsample(pts, 1e-30)
    with pytest.raises(InvalidInputError, match="voxel_size"):
        pm.voxel_downsample(np.array([[1e20, 0, 0], [-1e20, 0, 0]], np.float32), 1.0)
    assert len(pm.voxel_downsample(pts, 1e-12)) == 2000
    assert pm.voxel_downsample(np.array([[np.inf, 0, 0], [1, 1, 1], [np.nan, 0, 0]], np.float32), 0.5).tolist() == [1]  # skipped, as before
    # k^3 work a point: k = 1000 ran for a quarter of an hour.
    with pytest.raises(InvalidInputError, match=f"`k` must be an int from 3 to {MAX_TANGENT_K}"):
        pm.estimate_tangents(pts, inlier_distance=1.0, k=MAX_TANGENT_K + 1)
    with pytest.raises(InvalidInputError, match="iterations"):
        dominant_planes(pts, distance=0.01, iterations=10**6)
    # In blocks of planes, the same planes as at once (the floor of a box of points).
    floor = np.concatenate([np.c_[pts[:, :2], np.zeros(2000, np.float32)], pts[:500]])
    assert dominant_planes(floor, distance=0.5, iterations=700, max_planes=1).sum() == 2000 + int((pts[:500, 2] < 0.5).sum())
    dirs = np.tile(np.float32([0, 0, 1]), (2000, 1))
    with pytest.raises(InvalidInputError, match=r"`target` has points 9.99917e\+29 from the origin, beyond the 1e\+09"):
        icp(pts, dirs, pts * np.float32(1e28), dirs, max_correspondence_distance=1.0)
    grid = np.zeros((4, 5, 3), np.float32)
    normals = np.tile(np.float32([0, 0, 1]), (4, 5, 1))
    depth = np.ones((4, 5), np.float32)
    with pytest.raises(InvalidInputError, match="`normals` must be unit vectors"):
        organized_edges(grid, grid, depth, jump=1.0, crease_angle_deg=30.0)  # zeros: every pixel was a crease
    with pytest.raises(InvalidInputError, match="silhouettes"):
        organized_edges(grid, normals, depth, jump=1.0, crease_angle_deg=30.0, silhouettes="no")
    assert not organized_edges(grid, normals, depth, jump=1.0, crease_angle_deg=30.0).any()


def test_a_mesh_whose_faces_index_no_vertex_is_refused():
    import trimesh

    from ppf_meam.meam import build_meam_model

    broken = trimesh.Trimesh(vertices=np.eye(3), faces=[[0, 1, 5]], process=False, validate=False)
    with pytest.raises(InvalidInputError, match="`mesh` has faces that index no vertex"):
        build_meam_model(broken, progress=False)
    with pytest.raises(InvalidInputError, match="`merged` must be True or False"):
        build_meam_model(l_bracket(), merged="no", progress=False)
    # Settings that leave the tangent fit nothing: named, not blamed on the mesh.
    from ppf_meam.meam import MEAMParams

    with pytest.raises(InvalidInputError, match=r"`params`: the views show \d+ edge points, but the tangent fit kept none: .* tangent_inlier_fraction 0.001"):
        build_meam_model(l_bracket(), params=MEAMParams(n_views=2, tangent_k=64, tangent_inlier_fraction=0.001), num_threads=1, progress=False)


def test_a_surface_mesh_that_cannot_be_sampled_is_refused(model_and_points):
    from ppf_meam.estimator import PoseEstimator

    model = model_and_points[0]
    mesh = l_bracket()
    nan = trimesh.Trimesh(mesh.vertices.copy(), mesh.faces, process=False)
    nan.vertices[0] = np.nan
    off = trimesh.Trimesh(mesh.vertices, mesh.faces.copy(), process=False, validate=False)
    off.faces[0, 0] = len(mesh.vertices)
    for bad in (nan, off):
        with pytest.raises(InvalidInputError, match="`surface` has faces that index no vertex .* or non-finite vertices"):
            PoseEstimator(model, surface=bad, num_threads=1)
    with pytest.raises(InvalidInputError, match="`surface` must be a non-empty trimesh.Trimesh"):
        PoseEstimator(model, surface=trimesh.Trimesh(), num_threads=1)


def test_mesh_paths_and_detector_settings_are_checked(tmp_path):
    import importlib.util

    from ppf_meam.dled import DLED
    from ppf_meam.estimator import CannyEdges
    from ppf_meam.mesh import load_mesh

    for bad in (None, 3, b"x.stl"):
        with pytest.raises(InvalidInputError, match="`path` must be a file path"):
            load_mesh(bad)
    # An OBJ with a comment in a Windows code page: trimesh guesses its encoding with
    # charset_normalizer (a dependency of ours for that).
    obj = tmp_path / "part.obj"
    obj.write_bytes(b"# Bauteil \xfc\nv 0 0 0\nv 9 0 0\nv 0 9 0\nv 0 0 9\nf 1 3 2\nf 1 2 4\nf 1 4 3\nf 2 3 4\n")
    assert len(load_mesh(obj).faces) == 4
    # A format whose reader needs a package trimesh's extras bring (3MF: lxml) names it.
    if importlib.util.find_spec("lxml") is None:
        (tmp_path / "part.3mf").write_bytes(b"PK\x03\x04")
        with pytest.raises(InvalidInputError, match="needs the Python package 'lxml'"):
            load_mesh(tmp_path / "part.3mf")
    for kw, named in (({"low": float("nan")}, "`low`"), ({"high": "100"}, "`high`"), ({"low": -1.0}, "`low`"), ({"high": 1600}, "`high`")):
        with pytest.raises(InvalidInputError, match=f"CannyEdges {named} must be a number in"):
            CannyEdges(**kw)
    with pytest.raises(InvalidInputError, match="`thin` must be True or False"):
        DLED(thin="no")


def test_sampling_finer_than_a_ten_thousandth_of_d_is_refused_by_name():
    from ppf_meam.estimator import EstimatorConfig
    from ppf_meam.meam import MEAMParams

    for make in (EstimatorConfig, MEAMParams):
        with pytest.raises(InvalidInputError, match=rf"{make.__name__} `sampling_fraction` must be a number in \[0.0001, 1.0\], got 1e-300"):
            make(sampling_fraction=1e-300)
        assert make(sampling_fraction=1e-4).sampling_fraction == 1e-4


def test_viewpoints_views_and_region_queries_refuse_what_is_not_numbers(model_and_points):
    from ppf_meam.estimator import RegionOfInterest
    from ppf_meam.pointcloud import estimate_normals, estimate_normals_organized

    roi = RegionOfInterest(np.eye(4), [1.0, 1.0, 1.0])
    for bad in (np.array([[0, 0, "a"]], dtype=object), np.ones((2, 3)) * (1 + 1j)):
        with pytest.raises(InvalidInputError, match="points"):
            roi.contains(bad)
    cloud = np.random.default_rng(3).random((8, 8, 3)).astype(np.float32)
    for vp in ("abc", (0, 0)):
        with pytest.raises(InvalidInputError, match="viewpoint"):
            estimate_normals_organized(cloud, max_distance=1.0, viewpoint=vp)
    with pytest.raises(InvalidInputError, match="viewpoint"):
        estimate_normals(cloud.reshape(-1, 3), viewpoint="x")
    model = model_and_points[0]
    for bad in ("x", None, np.eye(3)):
        with pytest.raises(InvalidInputError, match="T_viewer_model"):
            model.seen_view(bad)


def test_a_panic_in_the_core_comes_back_as_an_internal_error_not_a_panic_exception():
    from ppf_meam import _core

    # PanicException, pyo3's, is a BaseException: a cell's `except Exception` would miss it.
    for worker in (True, False):
        with pytest.raises(pm.InternalError, match="a bug in ppf-meam.*deliberate panic"):
            _core._panic_for_tests(worker)
    assert issubclass(pm.InternalError, RuntimeError)
    # The pool the panic went through still works.
    points = np.random.default_rng(0).normal(size=(200, 3)).astype(np.float32)
    assert len(pm.voxel_downsample(points, 0.5, num_threads=2)) > 0


def test_opencv_keeps_to_the_estimators_thread_count_and_the_callers_comes_back(small_estimator):
    import cv2
    from threadpoolctl import threadpool_info, threadpool_limits

    from ppf_meam.estimator import CannyEdges, PoseEstimator

    model, mesh, _ = small_estimator
    seen = []

    def blas_threads() -> list[int]:
        return [lib["num_threads"] for lib in threadpool_info() if lib["user_api"] == "blas"]

    def recording_canny(gray):
        seen.append((cv2.getNumThreads(), blas_threads()))
        return CannyEdges()(gray)

    before = cv2.getNumThreads()
    try:
        cv2.setNumThreads(3)
        with threadpool_limits(limits=2, user_api="blas"):
            blas = blas_threads()  # empty where numpy's BLAS is not one threadpoolctl sizes
            PoseEstimator(model, edges=recording_canny, surface=mesh, num_threads=1).estimate(_patch_scene())
            assert seen == [(1, [1] * len(blas))] and cv2.getNumThreads() == 3 and blas_threads() == blas
            PoseEstimator(model, edges=recording_canny, surface=mesh).estimate(_patch_scene())  # None: left as it is
            assert seen[1] == (3, [1] * len(blas)) and cv2.getNumThreads() == 3 and blas_threads() == blas
    finally:
        cv2.setNumThreads(before)


def test_edge_detectors_refuse_float_images_of_0_255_levels_as_the_scene_does():
    from ppf_meam.dled import DLED
    from ppf_meam.estimator import CannyEdges

    rng = np.random.default_rng(0)
    image = np.zeros((64, 80), np.uint8)
    image[20:44, 25:55] = 200
    for detector in (CannyEdges(), DLED(num_threads=1)):
        # float levels in [0, 1] are the same image as its uint8 (Canny's thresholds on 8 bits)
        assert np.array_equal(detector(image / 255.0), detector(image)) and detector(image).any()
        for bad, named in ((image.astype(np.float32), r"\[0, 1\]"), (np.full((8, 8), np.nan), "NaN"), (image.astype(np.int16), "dtype"),
                           (rng.random((4, 4, 3)), "gray")):
            with pytest.raises(InvalidInputError, match=named):
                detector(bad)


def test_the_simulator_takes_none_for_all_cores_and_refuses_other_counts():
    from ppf_meam.simulation.scene import simulate_scene

    part = l_bracket()
    a = simulate_scene(part, 2, rng=np.random.default_rng(1), lights=("A",), num_threads=None)
    b = simulate_scene(part, 2, rng=np.random.default_rng(1), lights=("A",), num_threads=1)
    assert np.array_equal(a.images["A"], b.images["A"]) and np.array_equal(a.cloud, b.cloud, equal_nan=True)
    for bad in (-1, 2.0, "2", 10**5):
        with pytest.raises(InvalidInputError, match="num_threads"):
            simulate_scene(part, 2, rng=np.random.default_rng(1), lights=("A",), num_threads=bad)


def test_saves_of_one_path_from_several_threads_leave_a_whole_file(model_and_points, tmp_path):
    # A factory program may save from two threads (the GIL is released while the core writes):
    # each save has its own temporary file, so the file left is one whole model, never a mix.
    from concurrent.futures import ThreadPoolExecutor

    from ppf_meam._atomic import write_bytes_atomic

    model = model_and_points[0]
    target, text = tmp_path / "m.ppfm", tmp_path / "t.json"
    blobs = [bytes([i]) * 200_000 for i in range(4)]
    with ThreadPoolExecutor(4) as pool:
        list(pool.map(lambda i: model.save(target), range(24)))
        list(pool.map(lambda i: write_bytes_atomic(text, blobs[i % 4]), range(24)))
    assert pm.PPFModel.load(target).to_bytes() == model.to_bytes()
    assert text.read_bytes() in blobs
    assert sorted(x.name for x in tmp_path.iterdir()) == ["m.ppfm", "t.json"]


def _range_scan(vertices: str, cells: str, *, n_vertices: int = 2, n_cells: int = 4) -> bytes:
    return (f"ply\nformat ascii 1.0\nobj_info num_cols 2\nobj_info num_rows 2\nelement vertex {n_vertices}\n"
            f"property float x\nproperty float y\nproperty float z\nelement range_grid {n_cells}\n"
            f"property list uchar int vertex_indices\nend_header\n{vertices}\n{cells}\n").encode()


def test_damaged_range_scans_meshes_and_registrations_are_refused(tmp_path):
    from ppf_meam import datasets

    scan = tmp_path / "scan.ply"
    scan.write_bytes(_range_scan("0 0 1\n1 0 1", "1 0\n0\n1 1\n0"))
    grid = datasets.load_range_scan(scan)
    assert np.isnan(grid[0, 1]).all() and grid[1, 0].tolist() == [1, 0, 1]
    for body, match in [
        (_range_scan("0 0 1\n1 0 1", "1 0\n-2 1\n1 1\n0"), "a list length of -2"),       # read backwards before
        (_range_scan("0 0 1\n1 0 1", "1 0\n1 -3\n1 1\n0"), "a vertex index of -3"),      # an empty cell before
        (_range_scan("0 0 1\nnan 0 1", "1 0\n0\n1 1\n0"), "vertex 1 is not finite"),
        (_range_scan("0 0 1\n1 0 1\n2 0 1", "1 0\n0\n1 1\n0"), "values after the last element"),  # a vertex count too low
        (_range_scan("0 0 1\n1 0 1", "1 0\n0\n1 1\n0", n_cells=10**15).replace(b"num_cols 2", b"num_cols 1000000000000000").replace(b"num_rows 2", b"num_rows 1"),
         "file ends inside element 'range_grid'"),                                         # 7 PiB allocated before
    ]:
        scan.write_bytes(body)
        with pytest.raises(ValueError, match=match):
            datasets.load_range_scan(scan)
    mesh = tmp_path / "m.ply"
    mesh.write_text("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
                    "element face 1\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n1 0 0\n0 1 0\n3 0 1 -5\n")
    with pytest.raises(InvalidInputError, match="has faces that index no vertex"):
        datasets.load_mesh_vertices(mesh)
    conf = tmp_path / "bun.conf"
    conf.write_text("bmesh a.ply nan 0 0 0 0 0 1\n")
    with pytest.raises(ValueError, match="translation must be finite"):
        datasets.load_bunny_registration(conf)
    conf.write_text("bmesh a.ply 0.1 0 0 0 0 0 1\n")
    assert datasets.load_bunny_registration(conf, units="MM")["a.ply"][0, 3] == pytest.approx(100.0)  # any case, as elsewhere
    with pytest.raises(InvalidInputError, match="`path` must be a file path"):
        datasets.load_range_scan(None)


def test_synthetic_scenes_refuse_settings_that_made_nonsense():
    from ppf_meam.synthetic import make_oriented_scene

    pts = np.random.default_rng(0).random((200, 3)).astype(np.float32)
    dirs = np.tile(np.float32([0, 0, 1]), (200, 1))
    rng = np.random.default_rng(1)
    for kw, named in [({"occlusion": -0.5}, "occlusion"), ({"occlusion": float("nan")}, "occlusion"), ({"occlusion": 1.5}, "occlusion"),
                      ({"spacing": 0}, "spacing"), ({"spacing": 1e-9}, "spacing"), ({"noise": float("nan")}, "noise"), ({"kind": "edges"}, "kind"),
                      ({"occluders": -3}, "occluders"), ({"occluders": 201}, "occluders"), ({"n_instances": 0}, "n_instances"),
                      ({"diameter": 0}, "diameter"), ({"rng": 0}, "rng")]:
        with pytest.raises(InvalidInputError, match=named):
            make_oriented_scene(pts, dirs, **{"diameter": 1.0, "rng": rng, **kw})
    assert make_oriented_scene(pts, dirs, diameter=1.0, rng=rng, n_instances=2).poses.shape == (2, 4, 4)


def test_a_model_file_whose_units_do_not_read_is_refused_at_load(model_and_points):
    import zlib

    good = model_and_points[0].to_bytes()
    assert model_and_points[0].units == "mm"
    at = 24 + good[24:].index(b"mm")  # after the header: the library version, then the units

    def with_units(units: bytes) -> bytes:
        data = bytearray(good)
        data[at:at + 2] = units
        data[20:24] = struct.pack("<I", zlib.crc32(bytes(data[24:])))  # whole by its checksum: as another program might write it
        return bytes(data)

    with pytest.raises(ModelFileError, match=r"units 'qq' are not a length unit"):
        pm.PPFModel.from_bytes(with_units(b"qq"))
    assert pm.PPFModel.from_bytes(with_units(b"MM")).units == "mm"  # as earlier versions wrote units given so


@pytest.mark.skipif(not Path("/proc/self/task").is_dir(), reason="counts threads through /proc (Linux)")
def test_pools_of_many_thread_counts_are_not_all_kept():
    # A program that tries thread counts (a benchmark sweep) kept a pool for each: 1 to 80
    # left 3,242 threads, and the machine runs out of thread ids.
    import time

    pts = np.random.default_rng(0).random((500, 3)).astype(np.float32)
    before = len(list(Path("/proc/self/task").iterdir()))
    for n in range(1, 17):
        pm.voxel_downsample(pts, 0.1, num_threads=n)
    deadline = time.monotonic() + 5
    while len(list(Path("/proc/self/task").iterdir())) > before + 13 + 14 + 15 + 16 and time.monotonic() < deadline:
        time.sleep(0.05)  # a dropped pool's threads end on their own
    assert len(list(Path("/proc/self/task").iterdir())) <= before + 13 + 14 + 15 + 16
    with pytest.raises(InvalidInputError, match="num_threads"):
        pm._core.voxel_downsample(pts, 0.1, 2**31)


def test_overlapping_estimates_give_opencv_and_blas_their_thread_counts_back():
    # Estimates from several threads at once: each saved and restored OpenCV's (process-wide)
    # count, so one restored the count another had set, and the program's OpenCV work stayed
    # on one thread after. numpy's BLAS pool is kept the same way.
    import cv2
    from threadpoolctl import threadpool_info, threadpool_limits

    from ppf_meam.estimator import _library_pools

    def blas_threads() -> list[int]:
        return [lib["num_threads"] for lib in threadpool_info() if lib["user_api"] == "blas"]

    caller = cv2.getNumThreads()
    cv2.setNumThreads(3)
    try:
        with threadpool_limits(limits=2, user_api="blas"):
            blas = blas_threads()
            first, second = _library_pools(1), _library_pools(1)
            first.__enter__()
            second.__enter__()
            assert cv2.getNumThreads() == 1 and blas_threads() == [1] * len(blas)
            first.__exit__(None, None, None)
            assert blas_threads() == [1] * len(blas)  # the second still runs
            second.__exit__(None, None, None)
            assert cv2.getNumThreads() == 3 and blas_threads() == blas
    finally:
        cv2.setNumThreads(caller)


def test_settings_that_ran_for_days_or_failed_late_are_refused_at_once():
    from ppf_meam.estimator import EstimatorConfig, SurfaceRefinement

    with pytest.raises(InvalidInputError, match="`icp_max_iterations` must be an int from 1 to 1000"):
        pm.MatchConfig(icp_max_iterations=2_000_000_000)  # 10^5 took 26 s an estimate
    # Found by the core only at the first estimate, naming a field the caller never set.
    with pytest.raises(InvalidInputError, match="`surface_d_angle_deg` must be at least 2.802 while `surface_match` suppresses"):
        SurfaceRefinement(surface_d_angle_deg=2.0)
    SurfaceRefinement(surface_d_angle_deg=2.81)
    config = EstimatorConfig()
    for text, match in (("rounds=3,rounds=5", "rounds is set twice"), ("rounds=1_0", "rounds wants int, got '1_0'"),
                        ("rounds=\u0663", "rounds wants int"), ("rounds=" + "9" * 5000, r"rounds wants int, got '9{79}$")):
        with pytest.raises(InvalidInputError, match=match):
            config.with_settings(surface=text)
    assert config.with_settings(surface="rounds=3,coarse_distance=2e-2").surface.coarse_distance == 0.02


def test_reports_and_overlays_refuse_what_they_cannot_draw_or_write(tmp_path):
    from ppf_meam.evaluate import EvaluationReport, SceneResult, draw_overlay, summary_plot, write_report
    from ppf_meam.parts import l_bracket

    mesh, image = l_bracket(), np.zeros((120, 160), np.uint8)
    K = np.array([[200.0, 0, 80], [0, 200, 60], [0, 0, 1]])
    pose = np.eye(4)
    pose[2, 3] = 500.0
    assert draw_overlay(image, mesh, pose[None], K, np.zeros(5)).any()
    # A float image in [0, 1], as a Scene takes it (a float TIFF), draws as its 8-bit levels.
    assert np.array_equal(draw_overlay(image / 255.0, mesh, pose[None], K, np.zeros(5)), draw_overlay(image, mesh, pose[None], K, np.zeros(5)))
    for kw, named in [({"poses_camera": np.eye(3)[None]}, "poses_camera"), ({"K": np.eye(2)}, "`K`"), ({"thickness": 10**6}, "thickness"),
                      ({"thickness": 2.5}, "thickness"), ({"dist": [1.0, 2.0]}, "dist"), ({"image": np.zeros((5, 5), np.int16)}, "image")]:
        with pytest.raises(InvalidInputError, match=named):
            draw_overlay(**{"image": image, "mesh": mesh, "poses_camera": pose[None], "K": K, "dist": np.zeros(5), **kw})
    # A vertex just in front of the camera: its projection wrapped in int32 and drew across the image.
    near = pose.copy()
    near[2, 3] = -float(mesh.vertices[:, 2].min()) + 1e-7
    assert not draw_overlay(image, mesh, near[None], K, np.zeros(5)).any()
    report = EvaluationReport("l_bracket", 100.0, 5, (SceneResult(0, "A", "canny", 1, 1, 1, 1, float("nan"), {}, (0,), (0.9,)),))
    for kw, named in [({"width": 0}, "width"), ({"bar_height": -400}, "bar_height"), ({"width": 2500.5}, "width")]:
        with pytest.raises(InvalidInputError, match=named):
            summary_plot([report], **kw)
    (tmp_path / "a_file").write_text("x")
    for reports, out, named in [([report], tmp_path / "a_file", "`out`: .*must be a folder"), ([], tmp_path / "r", "`reports`"),
                                (report, tmp_path / "r", "`reports`"), (["x"], tmp_path / "r", "`reports`"), ([report], None, "`out`")]:
        with pytest.raises(InvalidInputError, match=named):
            write_report(reports, out)
    paths = write_report([report], tmp_path / "r")
    import json

    assert json.loads(paths["json"].read_text())[0]["scenes"][0]["time_ms"] is None  # strict JSON: NaN as null


def test_demos_refuse_counts_that_ran_nothing():
    from ppf_meam.demo import run_bin_demo, run_engine_demo

    for kw, named in [({"scenes": 0}, "scenes"), ({"scenes": -1}, "scenes"), ({"scenes": 1.5}, "scenes"), ({"instances": 0}, "`instances`"), ({"report": None}, "report")]:
        with pytest.raises(InvalidInputError, match=named):
            run_engine_demo(**kw)
    with pytest.raises(InvalidInputError, match="`out` must be a file path"):
        run_bin_demo(None)


@pytest.mark.skipif(not Path("/proc/self").is_dir(), reason="needs /proc, a folder no one may write in")
def test_an_output_folder_the_run_cannot_write_in_is_refused_before_the_run(capsys):
    from ppf_meam.cli import main

    for args in (["build", "--part", "l_bracket", "--out", "/proc/part.ppfm"], ["simulate", "--part", "l_bracket", "--out", "/proc/self"]):
        assert main(args) == 2
        err = capsys.readouterr().err
        assert "`--out`: cannot write in /proc" in err and "Traceback" not in err, err


def test_build_refuses_to_write_its_model_over_its_mesh(tmp_path, capsys):
    from ppf_meam.cli import main
    from ppf_meam.parts import l_bracket

    mesh = tmp_path / "part.stl"
    l_bracket().export(mesh)
    before = mesh.read_bytes()
    (tmp_path / "link.stl").symlink_to(mesh)
    for out in (mesh, tmp_path / "link.stl"):
        assert main(["build", "--part", str(mesh), "--units", "mm", "--out", str(out)]) == 2
        assert "is the `--part` file" in capsys.readouterr().err
    assert mesh.read_bytes() == before


def test_an_input_path_the_system_cannot_take_is_refused_by_name():
    from ppf_meam.capture import read_camera_file, read_cloud, read_image

    for read in (read_camera_file, read_cloud, read_image):
        with pytest.raises(InvalidInputError):  # a name too long for the system: was a raw OSError for two of them
            read("x" * 300 + ".json")


def test_model_and_mesh_helpers_refuse_what_crashed_hung_or_was_ignored():
    import trimesh

    from ppf_meam.meam import build_meam_model, view_directions
    from ppf_meam.mesh import even_surface_samples, find_symmetries

    # 20,000 points as they are: 4 * 10^8 pairs, the process died (out of memory) building them.
    pts = np.random.default_rng(0).random((20000, 3)).astype(np.float32) * 100
    with pytest.raises(InvalidInputError, match=r"`points`: .*make 399980000 point pairs, more than the 250000000"):
        pm.PPFModel.build(pts, np.tile(np.float32([0, 0, 1]), (20000, 1)), kind="surface", units="mm", sampling_fraction=0)
    with pytest.raises(InvalidInputError, match="no finite extent"):
        find_symmetries(trimesh.Trimesh([[1.0, 1, 1]] * 3, [[0, 1, 2]], process=False))  # minutes before
    box = trimesh.creation.box((10, 20, 30))
    for call, named in [
        (lambda: view_directions(2.5), "`n`"), (lambda: view_directions(-1), "`n`"),
        (lambda: crease_edges(box, spacing="0.1"), "`spacing`"), (lambda: crease_edges(box, spacing=True), "`spacing`"),
        (lambda: crease_edges(box, spacing=1e-12), "below 1e-5 of the part's size"),
        (lambda: crease_edges(box, spacing=1.0, include_boundary="no"), "include_boundary"),
        (lambda: crease_edges(box, spacing=1.0, merge_digits=1000), "merge_digits"),
        (lambda: crease_edges(trimesh.Trimesh([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 7]], process=False), spacing=1.0), "index no vertex"),
        (lambda: even_surface_samples(box, -5, seed=0), "`count`"), (lambda: even_surface_samples(box, 10, seed=-1), "`seed`"),
        (lambda: build_meam_model(box, params={}, progress=False), "`params` must be a MEAMParams"),
        (lambda: build_meam_model(box, progress="no"), "`progress`"),
        (lambda: pm.PPFModel.build(pts[:50], np.tile(np.float32([0, 0, 1]), (50, 1)), kind="surface", units="mm").match(pts[:50], np.tile(np.float32([0, 0, 1]), (50, 1)), config={}),
         "`config` must be a MatchConfig"),
    ]:
        with pytest.raises(InvalidInputError, match=named):
            call()


def test_an_int_beyond_any_float_is_refused_as_out_of_range():
    # float() of it raised a bare OverflowError from the shared range check.
    from ppf_meam.estimator import SurfaceRefinement

    for big in (10**400, -(10**400)):
        with pytest.raises(InvalidInputError, match="SurfaceRefinement `max_shift` must be a number in"):
            SurfaceRefinement(max_shift=big)
