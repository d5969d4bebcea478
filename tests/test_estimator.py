"""PPF-MEAM front end: MEAM models from CAD renders, boundary points, the estimator."""

from __future__ import annotations

import re
from dataclasses import replace

import cv2
import numpy as np
import pytest

from ppf_meam import InvalidInputError
from ppf_meam.estimator import CannyEdges, EstimatorConfig, PoseEstimator, RegionOfInterest, Scene, SurfaceRefinement, _camera_view, _principal_turns, _sensor_sight_lines, _SightLines, boundary_points
from ppf_meam.evaluation import pose_error
from ppf_meam.meam import MEAMParams, build_meam_model, view_directions
from ppf_meam.parts import builtin_part
from ppf_meam.simulation.camera import Camera, look_at
from ppf_meam.simulation.pile import ray_scene
from ppf_meam.simulation.render import MATERIALS, LightRig, light_terms, render_geometry, render_image


@pytest.fixture(scope="module")
def bracket_model():
    part = builtin_part("l_bracket")
    return part, build_meam_model(part, num_threads=2)


@pytest.fixture(scope="module")
def plate_model():
    part = builtin_part("ridged_plate")
    return part, build_meam_model(part, num_threads=2, progress=False)


# A ridged plate's ridges face +z: seen from its ridged side and from its plain side.
RIDGED_SIDE, PLAIN_SIDE = (0.2, 0.1, 1.0), (0.3, 0.2, -1.0)


def scene_alone(part, direction) -> tuple:
    """``(Scene, truth)``: ``part`` alone, seen from ``direction`` (any length)."""
    img, cloud, K, truth = render_alone(part, np.asarray(direction, dtype=np.float64) / np.linalg.norm(direction))
    return Scene(img, cloud, K), truth


def looking_at(part, eye, direction):
    """T_world_cam of a camera at ``eye`` looking at ``part``'s centre from ``direction``."""
    return look_at(eye, part.bounds.mean(axis=0), up=np.array([0, 0, 1.0]) if abs(direction[2]) < 0.9 else np.array([0, 1.0, 0]))


def cloud_in_frame(geometry, T_world_cam, width, height):
    """A render's hits as an organized float32 cloud in that camera's frame."""
    T_cam_world = np.linalg.inv(T_world_cam)
    return (geometry.points.reshape(-1, 3) @ T_cam_world[:3, :3].T + T_cam_world[:3, 3]).reshape(height, width, 3).astype(np.float32)


def render_alone(part, direction, *, distance=500.0, K=None):
    K = K if K is not None else np.array([[1200.0, 0, 319.5], [0, 1200.0, 239.5], [0, 0, 1]])
    T_world_cam = looking_at(part, part.bounds.mean(axis=0) + direction * distance, direction)
    cam = Camera(K, np.zeros(5), 640, 480, T_world_cam)
    rs = ray_scene(part.vertices, part.faces, np.zeros(len(part.faces)))
    g = render_geometry(rs, cam)
    # Lights beside the camera, whichever side of the part it looks from.
    eye, x_axis = T_world_cam[:3, 3], T_world_cam[:3, 0]
    rig = LightRig(left=tuple(eye - 300 * x_axis), right=tuple(eye + 300 * x_axis), reference_distance=distance)
    img = render_image(light_terms(rs, g, {0: MATERIALS["resin"]}, rig=rig), (6, 24), rng=np.random.default_rng(0))
    return img, cloud_in_frame(g, T_world_cam, 640, 480), K, np.linalg.inv(T_world_cam)


def test_meam_has_one_appearance_model_per_view(bracket_model):
    _, model = bracket_model
    assert model.kind == "boundary" and model.n_views == MEAMParams().n_views
    assert all(len(model.view_points(v)) > 0 for v in range(model.n_views))
    np.testing.assert_allclose(model.view_directions, view_directions(model.n_views), atol=1e-6)
    # A place several views show is one model point: fewer points than the views hold together.
    assert sum(len(model.view_points(v)) for v in range(model.n_views)) > 2 * model.n_points
    d = view_directions(50)
    assert np.allclose(np.linalg.norm(d, axis=1), 1) and abs(d.mean(axis=0)).max() < 0.05


@pytest.mark.parametrize("view", range(0, 26, 3))
def test_a_scene_rendered_from_a_model_view_returns_that_pose(bracket_model, view):
    part, model = bracket_model
    img, cloud, K, truth = render_alone(part, view_directions(MEAMParams().n_views)[view])
    est = PoseEstimator(model, edges=CannyEdges(), num_threads=2).estimate(Scene(img, cloud, K))
    assert len(est) >= 1
    rot, trans = pose_error(est.poses_sensor[0], truth)
    assert rot < 2.0 and trans < 0.02 * model.diameter, (rot, trans)
    assert {"edges", "boundary", "tangents", "match.total"} <= set(est.timings_ms)



def test_a_registered_cloud_gives_its_edges_pixel_for_pixel_and_alone_finds_the_part(bracket_model):
    # A cloud on the image grid: its edge marks are the edge map's pixels, unwidened. With
    # a black image (no image edge at all) they alone still give the bracket's pose.
    from ppf_meam.estimator import CloudEdges, _cloud_edge_map

    part, model = bracket_model
    img, cloud, K, truth = render_alone(part, view_directions(MEAMParams().n_views)[3])
    scene = Scene(np.zeros_like(img), cloud, K)
    pe = PoseEstimator(model, edges=CannyEdges(), num_threads=2, config=EstimatorConfig(cloud_edges=CloudEdges()))
    normals = pe._cloud_normals(scene)
    depth = np.where(np.isfinite(normals).all(axis=-1), cloud[..., 2], np.nan).astype(np.float32)
    from ppf_meam.pointcloud import organized_edges

    marks = organized_edges(cloud, normals, depth, jump=0.02 * model.diameter, crease_angle_deg=45.0, silhouettes=False)
    view = _camera_view(scene, None)
    assert view.band_px == 0 and marks.sum() > 100
    assert np.array_equal(_cloud_edge_map(scene, view, normals, CloudEdges(), model.diameter, 2), marks)
    est = pe.estimate(scene)
    assert len(est) >= 1 and np.array_equal(est.edges, marks)
    rot, trans = pose_error(est.poses_sensor[0], truth)
    assert rot < 3.0 and trans < 0.03 * model.diameter, (rot, trans)

def test_offset_camera_boundary_agrees_with_registered_case(bracket_model):
    from scipy.spatial import cKDTree

    # The camera's image with two clouds of the part: one rendered from the camera itself
    # (registered to its grid) and one from a sensor 60 mm beside it, with other intrinsics
    # and resolution, handed over with T_cam_sensor. Both must put their boundary points on
    # the same image edges, within a pixel.
    part, _ = bracket_model
    direction = view_directions(26)[0]
    img, cloud_cam, K, T_cam_world = render_alone(part, direction)
    T_world_cam = np.linalg.inv(T_cam_world)
    T_world_sensor = looking_at(part, T_world_cam[:3, 3] + 60.0 * T_world_cam[:3, 0], direction)
    K_sensor = np.array([[1000.0, 0, 299.5], [0, 1000.0, 224.5], [0, 0, 1]])
    g = render_geometry(ray_scene(part.vertices, part.faces, np.zeros(len(part.faces))), Camera(K_sensor, np.zeros(5), 600, 450, T_world_sensor))
    cloud_sensor = cloud_in_frame(g, T_world_sensor, 600, 450)
    T_cam_sensor = T_cam_world @ T_world_sensor
    registered = Scene(img, cloud_cam, K)
    offset = Scene(img, cloud_sensor, K, T_cam_sensor=T_cam_sensor)
    edges = CannyEdges()(registered.gray())
    reg = boundary_points(registered, edges)
    assert len(reg) > 200

    def in_camera(points):
        return points @ T_cam_sensor[:3, :3].T + T_cam_sensor[:3, 3]

    def pixels(points):
        uv = points @ K.T
        return uv[:, :2] / uv[:, 2:]

    # Points that land on an edge pixel itself (band_px=0) lie on the registered case's
    # boundary pixels, within a pixel ...
    on = in_camera(boundary_points(offset, edges, band_px=0))
    assert len(on) > 100
    d_on, _ = cKDTree(pixels(reg)).query(pixels(on))
    assert np.mean(d_on <= 1.0) > 0.95, np.mean(d_on <= 1.0)
    # ... and none lies behind what the camera sees at its pixel: the occlusion test drops
    # what the sensor sees and the camera does not (here the L bracket hides 3 % of the
    # points on edge pixels from the camera: without the test they stay).
    px = np.round(pixels(on)).astype(int)
    seen = cloud_cam[np.clip(px[:, 1], 0, 479), np.clip(px[:, 0], 0, 639), 2]
    assert np.mean(on[:, 2] > np.nan_to_num(seen, nan=np.inf) + 0.01 * on[:, 2]) < 0.01
    # With the default band (the sensor's pixel is 1.2 of the camera's) the offset case covers
    # the registered boundary, within a pixel of each of its points but a few.
    band = in_camera(boundary_points(offset, edges))
    d_reg, _ = cKDTree(pixels(band)).query(pixels(reg))
    assert np.mean(d_reg <= 1.0) > 0.9, np.mean(d_reg <= 1.0)


def test_the_registered_fast_path_picks_what_projection_picks(bracket_model):
    from scipy.spatial import cKDTree

    # The same registered cloud made to go through projection and the z-buffer (a distortion
    # too small to move a pixel) picks (almost) the points the fast path does.
    part, _ = bracket_model
    img, cloud, K, _ = render_alone(part, view_directions(26)[3])
    scene = Scene(img, cloud, K)
    edges = CannyEdges()(scene.gray())
    reg = boundary_points(scene, edges)
    proj = boundary_points(Scene(img, cloud, K, dist=np.array([1e-12, 0, 0, 0, 0])), edges, band_px=0)
    assert len(reg) > 100
    d, _ = cKDTree(reg).query(proj)
    assert np.mean(d < 1e-3) > 0.95 and abs(len(proj) - len(reg)) < 0.1 * len(reg)


def test_bad_scenes_are_refused(bracket_model):
    part, model = bracket_model
    img, cloud, K, _ = render_alone(part, view_directions(26)[0])
    with pytest.raises(InvalidInputError, match="all NaN"):
        Scene(img, np.full_like(cloud, np.nan), K)
    with pytest.raises(InvalidInputError, match="differ in size"):
        Scene(img, cloud[::2, ::2], K)
    with pytest.raises(InvalidInputError, match="`K`"):
        Scene(img, cloud, np.zeros((3, 3)))
    with pytest.raises(InvalidInputError, match="image"):
        Scene(img.astype(np.int32), cloud, K)
    with pytest.raises(InvalidInputError, match="NaN"):
        Scene(np.full(img.shape, np.nan), cloud, K)
    with pytest.raises(InvalidInputError, match="model is in"):
        PoseEstimator(model).estimate(Scene(img, cloud / 1000, K, units="m"))


def test_two_poses_that_fill_one_space_are_one_instance(bracket_model):
    from ppf_meam.estimator import SurfaceRefinement
    from ppf_meam.model import Detection

    part, model = bracket_model
    est = PoseEstimator(model, surface=part)
    d = model.diameter
    pts = est.surface[0]
    # The part's longest axis: a copy slid 0.2 D along it keeps most of its surface where
    # the first one's is (centres apart by more than same_place), one slid a whole D does not.
    c = pts.mean(axis=0)
    axis = np.linalg.eigh(np.cov((pts - c).T))[1][:, -1]

    def at(shift: float, score: float) -> Detection:
        T = np.eye(4)
        T[:3, 3] = [0.0, 0.0, 500.0] + shift * d * axis
        return Detection(T, score, 10, 10, 0, 0.0, 0.0, 0)

    sr = SurfaceRefinement()
    kept = est._one_per_place([at(0.0, 0.9), at(0.2, 0.8), at(1.0, 0.7)], sr, 5)
    assert [k.score for k in kept] == [0.9, 0.7]
    # Without the shape rule the slid copy stays: only the centre distance applies.
    loose = est._one_per_place([at(0.0, 0.9), at(0.2, 0.8), at(1.0, 0.7)], SurfaceRefinement(same_shape=0.0), 5)
    assert [k.score for k in loose] == [0.9, 0.8, 0.7]
    assert len(est._one_per_place([at(0.0, 0.9), at(1.0, 0.7)], sr, 1)) == 1


def test_half_turns_that_are_symmetries_are_not_tried_and_the_margin_to_the_others_is_reported(bracket_model):
    # The pipe tee is the same after a half turn about its branch axis: that turn is left out;
    # the drilled block only looks alike turned (its holes differ): all three are kept.
    for name, n in (("pipe_tee", 2), ("drilled_block", 3)):
        part = builtin_part(name)
        assert len(PoseEstimator(build_meam_model(part, num_threads=2, progress=False), surface=part)._flips) == n, name
    part, model = bracket_model
    img, cloud, K, truth = render_alone(part, view_directions(MEAMParams().n_views)[3])
    est = PoseEstimator(model, edges=CannyEdges(), surface=part, num_threads=2).estimate(Scene(img, cloud, K))
    rot, trans = pose_error(est.poses_sensor[0], truth)
    assert rot < 2.0 and trans < 0.02 * model.diameter
    # An L bracket turned over does not explain its own edges: a clear margin.
    assert est.match.detections[0].turn_margin > 0.15


def test_second_stage_gives_the_same_poses_whatever_the_thread_count(bracket_model):
    part, model = bracket_model
    img, cloud, K, _ = render_alone(part, view_directions(MEAMParams().n_views)[5])
    one, two = (PoseEstimator(model, edges=CannyEdges(), surface=part, num_threads=n).estimate(Scene(img, cloud, K)) for n in (1, 2))
    assert len(one) > 0
    np.testing.assert_array_equal(one.poses_sensor, two.poses_sensor)
    assert [d.score for d in one.match.detections] == [d.score for d in two.match.detections]


def test_a_sparse_share_for_the_coarse_surface_icp_still_finds_the_part(bracket_model):
    part, model = bracket_model
    img, cloud, K, truth = render_alone(part, view_directions(MEAMParams().n_views)[5])
    whole, sparse = (
        PoseEstimator(model, edges=CannyEdges(), surface=part, num_threads=2, config=EstimatorConfig(surface=SurfaceRefinement(coarse_icp_points=n))).estimate(Scene(img, cloud, K))
        for n in (None, 40)
    )
    for est in (whole, sparse):
        rot, trans = pose_error(est.poses_sensor[0], truth)
        assert rot < 2.0 and trans < 0.02 * model.diameter, (rot, trans)
    assert [d.icp_iterations for d in whole.match.detections] != [d.icp_iterations for d in sparse.match.detections]


def test_the_image_term_of_the_joint_icp_finds_the_part_and_is_used(bracket_model):
    part, model = bracket_model
    img, cloud, K, truth = render_alone(part, view_directions(MEAMParams().n_views)[5])
    with_image, without = (
        PoseEstimator(model, edges=CannyEdges(), surface=part, num_threads=2, config=EstimatorConfig(surface=SurfaceRefinement(image_weight=w))).estimate(Scene(img, cloud, K))
        for w in (1.0, 0.0)
    )
    for est in (with_image, without):
        rot, trans = pose_error(est.poses_sensor[0], truth)
        assert rot < 2.0 and trans < 0.02 * model.diameter, (rot, trans)
    assert not np.array_equal(with_image.poses_sensor[0], without.poses_sensor[0]), "the image term changed nothing"


def test_bad_image_term_arguments_are_refused(bracket_model):
    from ppf_meam import _core

    part, model = bracket_model
    samples = _core.SurfaceSamples(np.zeros((20, 3), np.float32) + np.arange(20, dtype=np.float32)[:, None], np.tile(np.float32([0, 0, 1]), (20, 1)))
    targets = _core.RefineTargets(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.float32), np.zeros((0, 3), np.float32), np.zeros((0, 3), np.float32))
    start = np.eye(4)[None].copy()
    start[0, 2, 3] = 400.0
    K = np.array([[800.0, 0, 320], [0, 800.0, 240], [0, 0, 1]])
    edges, dist = np.zeros((480, 640), bool), np.ones((480, 640), np.float32)
    kw = dict(coarse=False, rounds=1, coarse_distance=5.0, fine_distance=1.0, boundary_distance=2.0, max_shift=10.0, max_turn_deg=20.0, max_icp_points=100,
              coarse_icp_points=None, translation_tolerance=1e-3, rotation_tolerance_deg=1e-3, num_threads=1)
    ok = model._m.refine_poses(samples, targets, start, image=(K, np.zeros(5), np.eye(4), edges, dist, 0.05, 1.0), **kw)
    assert ok[0].shape == (1, 4, 4)
    for image, name in (((K, np.zeros(5), np.eye(4), edges, dist, 0.05, -1.0), "image_weight"), ((K, np.zeros(5), np.eye(4), edges, dist, 0.0, 1.0), "image_reach"),
                        ((K, np.zeros(5), np.eye(3), edges, dist, 0.05, 1.0), "cam_from_sensor"), ((K, np.zeros(5), np.eye(4), edges, dist[:10], 0.05, 1.0), "edge_distance")):
        with pytest.raises(InvalidInputError, match=name):
            model._m.refine_poses(samples, targets, start, image=image, **kw)


def test_a_coarse_icp_that_stops_when_its_fit_stops_improving_still_finds_the_part(bracket_model):
    part, model = bracket_model
    img, cloud, K, truth = render_alone(part, view_directions(MEAMParams().n_views)[5])
    patient, endless = (
        PoseEstimator(model, edges=CannyEdges(), surface=part, num_threads=2, config=EstimatorConfig(surface=SurfaceRefinement(coarse_icp_patience=n))).estimate(Scene(img, cloud, K))
        for n in (3, 0)
    )
    rot, trans = pose_error(patient.poses_sensor[0], truth)
    assert rot < 2.0 and trans < 0.02 * model.diameter, (rot, trans)
    # Its candidates take fewer ICP steps in all.
    steps = [sum(d.icp_iterations for d in e.candidates) for e in (patient, endless)]
    assert steps[0] < steps[1], steps


def test_second_stage_targets_refuse_mismatched_directions():
    from ppf_meam import _core

    pts = np.zeros((12, 3), np.float32)
    with pytest.raises(InvalidInputError, match="surface_normals"):
        _core.RefineTargets(pts, np.tile(np.float32([0, 0, 1]), (11, 1)), pts, np.tile(np.float32([1, 0, 0]), (12, 1)))


def test_image_scores_refuse_maps_in_fortran_order_and_bad_settings_are_named(bracket_model):
    part, model = bracket_model
    pose = np.eye(4)
    pose[2, 3] = 400.0
    K = np.array([[800.0, 0, 320], [0, 800.0, 240], [0, 0, 1]])
    edges = np.zeros((480, 640), bool)
    dist = np.ones((480, 640), np.float32)
    ok = model._m.edge_scores(pose[None], K, np.zeros(5), edges, dist, 2.0, 1)
    assert ok.shape == (1,) and 0.0 <= ok[0] <= 1.0
    with pytest.raises(InvalidInputError, match="C-contiguous"):
        model._m.edge_scores(pose[None], K, np.zeros(5), np.asfortranarray(edges), dist, 2.0, 1)
    for name, v in (("edge_tolerance_px", 1e9), ("max_turn_deg", -1.0), ("flip_margin", float("nan")), ("normal_window", 0)):
        with pytest.raises(InvalidInputError, match=name):
            SurfaceRefinement(**{name: v})


def test_nudges_are_small_turns_both_ways_about_the_principal_axes(bracket_model):
    from scipy.spatial.transform import Rotation

    from ppf_meam.estimator import EstimatorConfig

    part, model = bracket_model
    est = PoseEstimator(model, surface=part, config=EstimatorConfig(surface=SurfaceRefinement(nudge_deg=6.0)))
    assert len(est._nudges) == 6
    angles = sorted(np.degrees(Rotation.from_matrix(F[:3, :3]).magnitude()) for F in est._nudges)
    np.testing.assert_allclose(angles, 6.0, atol=1e-9)
    # Each turn and its opposite undo each other; the centroid stays put.
    for F, G in zip(est._nudges[:3], est._nudges[3:]):
        np.testing.assert_allclose(F @ G, np.eye(4), atol=1e-9)
    assert PoseEstimator(model, surface=part, config=EstimatorConfig(surface=SurfaceRefinement(nudge_deg=0.0)))._nudges == []
    with pytest.raises(InvalidInputError, match="nudge_deg"):
        SurfaceRefinement(nudge_deg=90.0)


def test_surface_voting_adds_the_part_seen_alone_to_the_second_stage(bracket_model):
    part, model = bracket_model
    img, cloud, K, truth = render_alone(part, view_directions(MEAMParams().n_views)[7])
    est = PoseEstimator(model, edges=CannyEdges(), surface=part, num_threads=2)
    sr = est.config.surface
    assert est._surface_model is not None and est._surface_model.kind == "surface"
    hypotheses = est._surface_hypotheses(*est._scene_surface(Scene(img, cloud, K), sr), sr)
    assert 0 < len(hypotheses) <= sr.surface_candidates
    assert all(h.view == model.seen_view(h.pose) for h in hypotheses)
    # S2S voting on the cloud alone finds the part (before any refinement).
    best = min(hypotheses, key=lambda h: pose_error(h.pose, truth)[0])
    rot, trans = pose_error(best.pose, truth)
    assert rot < 8.0 and trans < 0.05 * model.diameter, (rot, trans)
    from ppf_meam.estimator import EstimatorConfig

    # Without hypotheses on the whole scene the S2S model stays for the focused votes.
    focused_only = PoseEstimator(model, surface=part, config=EstimatorConfig(surface=SurfaceRefinement(surface_candidates=0)))
    assert focused_only._surface_model is not None
    assert focused_only._surface_hypotheses(*est._scene_surface(Scene(img, cloud, K), sr), focused_only.config.surface) == ()
    off = PoseEstimator(model, surface=part, config=EstimatorConfig(surface=SurfaceRefinement(surface_candidates=0, focus_factor=0)))
    assert off._surface_model is None and off._surface_hypotheses(np.zeros((5, 3), np.float32), np.zeros((5, 3), np.float32), off.config.surface) == ()


def _recorded_second_stage(pe: PoseEstimator, scene: Scene) -> tuple:
    """``(candidates, stage, settings)``: what ``pe.estimate(scene)`` handed its second stage
    (the first call, with the voted candidates; focused voting may add a second)."""
    second_stage, calls = pe._refine_on_surface, []

    def recording(detections, stage, sr, **options):
        calls.append((detections, stage, sr))
        return second_stage(detections, stage, sr, **options)

    pe._refine_on_surface = recording
    try:
        pe.estimate(scene)
    finally:
        pe._refine_on_surface = second_stage
    return calls[0]


def _second_stage_from(pe: PoseEstimator, scene: Scene, start: np.ndarray) -> np.ndarray:
    """The pose the second stage makes of one candidate at ``start`` (model -> sensor), with
    everything else as ``pe.estimate(scene)`` gave it."""
    detections, stage, sr = _recorded_second_stage(pe, scene)
    return pe._refine_on_surface((replace(detections[0], pose=start),), stage, sr)[0].pose


def test_a_plate_turned_over_is_turned_back_onto_its_surface(plate_model):
    # Seen from its ridged side, a ridged plate whose candidate lies turned over (about an
    # in-plane axis): the second stage's half turns bring it back to the truth.
    part, model = plate_model
    scene, truth = scene_alone(part, RIDGED_SIDE)
    pe = PoseEstimator(model, edges=CannyEdges(), surface=part, num_threads=2)
    over = next(F for F in pe._flips if F[2, 2] < -0.9)  # about an in-plane axis
    rot, trans = pose_error(_second_stage_from(pe, scene, truth @ over), truth)
    assert rot < 3.0 and trans < 0.03 * model.diameter, (rot, trans)


def test_a_plate_claiming_ridges_the_image_lacks_is_a_coin_toss(plate_model):
    # A ridged plate seen from its plain side, posed turned over (ridges up): the edge points
    # that tell that pose from its half turns, its ridge lines, fall where the image has no
    # edges; the truth's fall on edges. Kept from the half turns, the pose scores at most half
    # what it would uncapped.
    part, model = plate_model
    scene, truth = scene_alone(part, PLAIN_SIDE)
    pe = PoseEstimator(model, edges=CannyEdges(), surface=part, num_threads=2)
    sr = pe.config.surface
    detections, stage, _ = _recorded_second_stage(pe, scene)
    overs = [F for F in pe._flips if F[2, 2] < -0.9]  # about in-plane axes
    assert len(overs) == 2
    behind = truth.copy()
    behind[:3, 3] -= 3 * truth[:3, 3]  # behind the sensor: nothing to judge
    shares = pe._telling_edges_seen(np.array([truth, *(truth @ F for F in overs), behind]), scene, stage.edge_distance, stage.sight, sr.edge_tolerance_px)
    assert shares[0] >= sr.clear_telling_edges and np.all(shares[1:3] < sr.telling_edges_floor) and np.isnan(shares[3]), shares
    only = dict(clear_margin=0.0, clear_evidence=0.0, free_space_weight=0.0)
    for F in overs:
        start = (replace(detections[0], pose=truth @ F),)
        capped, uncapped = (
            pe._refine_on_surface(start, stage, SurfaceRefinement(**only, **telling), with_turns=False)[0]
            for telling in ({}, {"clear_telling_edges": 0.0, "telling_turn_gap": 0.0})
        )
        assert pose_error(capped.pose, truth)[0] > 170.0  # still turned over
        assert capped.score <= 0.5 * uncapped.score + 1e-9, (capped.score, uncapped.score)


def test_a_turn_whose_telling_edges_the_image_shows_replaces_the_pose(plate_model):
    # A ridged plate seen from its ridged side, posed turned about its normal (its ridge lines
    # beside the image's): with the image edge score's margin out of reach (flip_margin 0.5),
    # the half turn whose telling edges the image shows replaces it all the same.
    part, model = plate_model
    scene, truth = scene_alone(part, RIDGED_SIDE)
    for gap, right in ((0.3, True), (0.0, False)):
        pe = PoseEstimator(model, edges=CannyEdges(), surface=part, num_threads=2, config=EstimatorConfig(surface=SurfaceRefinement(flip_margin=0.5, telling_turn_gap=gap)))
        about_normal = next(F for F in pe._flips if F[2, 2] > 0.9)
        rot, trans = pose_error(_second_stage_from(pe, scene, truth @ about_normal), truth)
        if right:
            assert rot < 3.0 and trans < 0.03 * model.diameter, (rot, trans)
        else:
            assert rot > 170.0, rot


@pytest.fixture(scope="module")
def dark_block_pile():
    """A bin of 6 drilled blocks under light C with DLED's edges, what its estimate handed the
    second stage, and the truth (model -> sensor) whose holes the image's contrast shows best:
    ``(estimator, scene, candidates, stage, settings, truths, best)``."""
    from ppf_meam.dled import DLED

    part, sim, model, _, scene = _pile_of("drilled_block", seed=2, light="C")
    pe = PoseEstimator(model, edges=DLED(num_threads=2), surface=part, num_threads=2)
    detections, stage, sr = _recorded_second_stage(pe, scene)
    truths = np.array(sim.T_sensor_model)
    least = np.min(pe._contrast_margins(truths, stage), axis=1)
    return pe, scene, detections, stage, sr, truths, int(np.nanargmax(least))


def test_the_images_contrast_tells_a_blocks_side_in_the_dark(dark_block_pile):
    # Under light C the image's contrast across the telling edges (hole rims) of the block
    # that shows its holes best beats each of its half turns' by clear_telling_contrast; the
    # same pose 0.05 D aside, its rims off the image's, falls short of it; a pose behind the
    # sensor is not judged.
    pe, scene, _, stage, sr, truths, best = dark_block_pile
    truth = truths[best]
    assert len(pe._flips) == 3
    assert np.all(pe._contrast_margins(truth[None], stage)[0] >= sr.clear_telling_contrast), pe._contrast_margins(truth[None], stage)
    aside = truth.copy()
    aside[:3, 3] += 0.05 * pe.model.diameter * np.array([1.0, 0.0, 0.0])
    assert np.all(pe._contrast_margins(aside[None], stage)[0] < sr.clear_telling_contrast), pe._contrast_margins(aside[None], stage)
    behind = truth.copy()
    behind[:3, 3] -= 3 * truth[:3, 3]
    assert np.all(np.isnan(pe._contrast_margins(behind[None], stage)))


def test_the_images_contrast_makes_a_pose_sure_of_its_side_in_the_dark(dark_block_pile):
    # That block through the second stage: its contrast margins make it sure of its side
    # (turn confidence 1), which its edge score's margin alone does not; nor does the
    # contrast where the image counts as bright (contrast_below 0).
    pe, scene, detections, stage, _, truths, best = dark_block_pile
    start = (replace(detections[0], pose=truths[best]),)
    conf = {
        name: pe._refine_on_surface(start, stage, SurfaceRefinement(**settings), with_turns=False)[0].turn_confidence
        for name, settings in (("contrast", {}), ("off", {"clear_telling_contrast": 0.0}), ("bright", {"contrast_below": 0.0}))
    }
    assert conf["contrast"] == 1.0 and conf["off"] < 0.95 and conf["bright"] == conf["off"], conf


def test_a_turn_the_images_contrast_favours_replaces_the_pose(dark_block_pile):
    # That block posed turned over, each way: with the image edge score's margin out of reach
    # (flip_margin 0.5) and the telling edges' turns off, the half turn whose telling edges
    # have the contrast replaces the pose; without the contrast's turns, or with the image
    # taken as bright enough for the edge map alone (contrast_below 0), it stays turned.
    pe, scene, detections, stage, _, truths, best = dark_block_pile
    truth = truths[best]
    assert stage.brightness < SurfaceRefinement().contrast_below
    for F in pe._flips:
        for gap, below, right in ((5.0, 0.3, True), (0.0, 0.3, False), (5.0, 0.0, False)):
            sr = SurfaceRefinement(flip_margin=0.5, telling_turn_gap=0.0, contrast_turn_gap=gap, contrast_below=below)
            out = pe._refine_on_surface((replace(detections[0], pose=truth @ F),), stage, sr)[0]
            rot, trans = pose_error(out.pose, truth)
            if right:  # the side right; the dark image's edges pull a few degrees
                assert rot < 10.0 and trans < 0.05 * pe.model.diameter, (rot, trans)
            else:
                assert rot > 170.0, rot


def test_the_free_space_a_half_turn_would_claim_makes_a_pose_sure_of_its_side():
    # A bin of pipe tees under light A: each true pose's half turns (the branch turned to the
    # other side) claim space in front of what the sensor saw, the truth none; turned, the
    # margins change sign. Through the second stage a tee whose image edges leave its side a
    # coin toss is sure of it with the free space (clear_free_space) and not without.
    part, sim, model, pe, scene = _pile_of("pipe_tee", seed=3)
    detections, stage, sr = _recorded_second_stage(pe, scene)
    truths = np.array(sim.T_sensor_model)
    margins = pe._free_space_margins(truths, pe._free_space_violations(truths, stage.sight, sr), stage.sight, sr)
    turned = np.array([T @ pe._flips[0] for T in truths])
    turned_margins = pe._free_space_margins(turned, pe._free_space_violations(turned, stage.sight, sr), stage.sight, sr)
    assert np.all(margins >= -0.01) and np.sum(margins >= sr.clear_free_space) >= 3, margins
    assert np.all(turned_margins <= 0.01) and np.sum(turned_margins <= -sr.clear_free_space) >= 3, turned_margins
    conf = np.array([[pe._refine_on_surface((replace(detections[0], pose=T),), stage, SurfaceRefinement(clear_free_space=c), with_turns=False)[0].turn_confidence
                      for c in (SurfaceRefinement().clear_free_space, 0.0)] for T in truths])
    assert np.all(conf[:, 0] >= conf[:, 1]) and np.any((conf[:, 0] == 1.0) & (conf[:, 1] < 0.6)), conf
    off = SurfaceRefinement(free_space_weight=0.0)
    assert np.all(np.isnan(pe._free_space_margins(truths, np.zeros(len(truths)), stage.sight, off)))
    assert np.all(np.isnan(pe._free_space_margins(truths, np.zeros(len(truths)), None, sr)))


def _slid_in_plane(pose: np.ndarray, shift_mm: float, turn_deg: float) -> np.ndarray:
    """``pose`` (model -> camera) turned about its line of sight through the part's origin
    and shifted across it, as a pose that slid to fit the wrong edges would be."""
    from scipy.spatial.transform import Rotation

    c = pose[:3, 3]
    R = Rotation.from_rotvec(c / np.linalg.norm(c) * np.radians(turn_deg)).as_matrix()
    across = np.cross(c, [0.0, 1.0, 0.0])
    step = np.eye(4)
    step[:3, :3] = R
    step[:3, 3] = c - R @ c + shift_mm * across / np.linalg.norm(across)
    return step @ pose


def test_a_pose_slid_across_its_line_of_sight_is_aligned_back_in_the_image(bracket_model):

    part, model = bracket_model
    img, cloud, K, truth = render_alone(part, view_directions(MEAMParams().n_views)[4])
    scene = Scene(img, cloud, K)
    pe = PoseEstimator(model, edges=CannyEdges(), surface=part, num_threads=2)
    edges = pe.edges(scene.gray())
    edge_distance = cv2.distanceTransform(np.where(edges, 0, 255).astype(np.uint8), cv2.DIST_L2, 3)
    slid = _slid_in_plane(truth, 0.06 * model.diameter, 4.0)
    back = pe._aligned_in_image(np.array([slid, truth]), scene, edges, edge_distance, 0.12)
    rot, trans = pose_error(slid, truth)
    assert rot > 3.5 and trans > 0.05 * model.diameter
    for P in back:
        rot, trans = pose_error(P, truth)
        assert rot < 1.0 and trans < 0.01 * model.diameter, (rot, trans)
    # Beyond the reach nothing pulls: the pose stays where it was.
    far = pe._aligned_in_image(slid[None], scene, edges, edge_distance, 0.001)
    np.testing.assert_allclose(far[0], slid, atol=1e-9)


def test_a_plate_turned_over_and_slid_is_found_again(plate_model):
    # A ridged plate seen from its ridged side, its candidate turned over (about an in-plane
    # axis) and slid across the line of sight, as a pose fitted to the wrong side slides:
    # unaligned in the image, the half turn that is the truth lands beside the plate, and ICP
    # turns it right but leaves it there.
    part, model = plate_model
    scene, truth = scene_alone(part, RIDGED_SIDE)
    for align in (0.12, 0.0):
        pe = PoseEstimator(model, edges=CannyEdges(), surface=part, num_threads=2, config=EstimatorConfig(surface=SurfaceRefinement(flip_align=align)))
        over = next(F for F in pe._flips if F[2, 2] < -0.9)
        start = _slid_in_plane(truth @ over, 0.1 * model.diameter, 3.0)
        rot, trans = pose_error(_second_stage_from(pe, scene, start), truth)
        if align:
            assert rot < 3.0 and trans < 0.03 * model.diameter, (rot, trans)
        else:
            assert trans > 0.08 * model.diameter, trans  # what the alignment is for


def test_a_pipes_bore_is_left_out_of_the_surface_voting_model():
    from ppf_meam.estimator import _surface_samples
    from ppf_meam.meam import seen_share

    # The tee's main pipe runs along x, 10 mm below its box centre, outer radius 12 mm and
    # bore radius 9 mm; the branch (outer 8 mm, bore 5 mm) leaves it along +z.
    part = builtin_part("pipe_tee")
    model = build_meam_model(part, num_threads=2, progress=False)
    pts, nrm = _surface_samples(part, model.diameter)
    share = seen_share(part, pts, nrm, model.view_directions, diameter=model.diameter, num_threads=2)
    off_main = np.hypot(pts[:, 1], pts[:, 2] + 10)
    bore = (off_main < 9.5) & (np.abs(pts[:, 0]) < 30)
    outside = (off_main > 11.5) & (pts[:, 2] < -10)  # the main pipe's underside
    assert bore.sum() > 500 and outside.sum() > 500
    assert np.mean(share[bore] < 0.5) > 0.8, np.mean(share[bore] < 0.5)
    assert np.mean(share[outside] >= 0.9) > 0.95, np.mean(share[outside] >= 0.9)
    # The estimator's S2S model holds the seen surface only; share 0 keeps all of it.
    seen = PoseEstimator(model, surface=part, num_threads=2)
    everything = PoseEstimator(model, surface=part, num_threads=2, config=EstimatorConfig(surface=SurfaceRefinement(surface_seen_share=0.0)))
    assert seen._surface_model.n_points < 0.8 * everything._surface_model.n_points


def test_a_pose_whose_half_turn_explains_the_image_as_well_scores_lower(plate_model):

    # A ridged plate seen from its plain side: turned about its normal it looks the same.
    part, model = plate_model
    scene, truth = scene_alone(part, PLAIN_SIDE)
    # Unpolished: the outputs' polish moves the poses after they are scored.
    pe = PoseEstimator(model, edges=CannyEdges(), surface=part, num_threads=2, config=EstimatorConfig(surface=SurfaceRefinement(polish_weight=0.0)))
    est = pe.estimate(scene)
    sr = pe.config.surface
    sight = pe._sight_lines(scene, scene, _camera_view(scene, pe.config.band_px))
    top = est.match.detections[0]
    assert top.turn_margin < sr.clear_margin, top.turn_margin  # the view does not decide
    # The score: the final score, discounted towards half as far as the half turn explains
    # the image as well.
    edge_distance = cv2.distanceTransform(np.where(est.edges, 0, 255).astype(np.uint8), cv2.DIST_L2, 3)
    for d in est.match.detections:
        edge = pe._image_edge_scores(d.pose[None], scene, est.edges, edge_distance, sr.edge_tolerance_px)[0]
        final = (1 - sr.surface_weight) * edge + sr.surface_weight * d.icp_fitness
        confidence = 0.5 + 0.5 * np.clip(d.turn_margin / sr.clear_margin, 0, 1)
        evidence = pe._turn_evidence_seen(d.pose[None], sight)[0]
        confidence = min(confidence, 0.5 + 0.5 * np.clip(evidence / sr.clear_evidence, 0, 1))
        free_space = max(0.0, 1 - sr.free_space_weight * pe._free_space_violations(d.pose[None], sight, sr)[0])
        assert d.score == pytest.approx(final * confidence * free_space, abs=1e-6)


def test_the_sensor_grid_is_found_in_an_organized_cloud(bracket_model):
    part, _ = bracket_model
    K = np.array([[1100.0, 0, 300.5], [0, 1150.0, 250.0], [0, 0, 1]])
    _, cloud, _, _ = render_alone(part, view_directions(MEAMParams().n_views)[4], K=K)
    grid = _sensor_sight_lines(cloud)
    assert grid is not None
    np.testing.assert_allclose(grid.K, K, atol=1e-3)
    assert np.isfinite(grid.nearest).sum() >= np.isfinite(cloud[..., 2]).sum()
    # Points moved off their cells (a resampled cloud) or too few to fit: no grid.
    shuffled = cloud.reshape(-1, 3)[np.random.default_rng(0).permutation(cloud.shape[0] * cloud.shape[1])].reshape(cloud.shape)
    assert _sensor_sight_lines(shuffled) is None
    few = np.full_like(cloud, np.nan)
    few[:4, :4] = cloud[:4, :4]
    assert _sensor_sight_lines(few) is None


@pytest.mark.parametrize("lines", ["sensor grid", "camera"])
def test_a_pose_the_sensor_sees_through_is_marked_by_the_free_space_check(bracket_model, lines):
    part, model = bracket_model
    img, cloud, K, truth = render_alone(part, view_directions(MEAMParams().n_views)[4])
    scene = Scene(img, cloud, K)
    pe = PoseEstimator(model, edges=CannyEdges(), surface=part, num_threads=2)
    sr = pe.config.surface
    sight = _sensor_sight_lines(cloud) if lines == "sensor grid" else _SightLines(np.eye(4), K, np.zeros(5), _camera_view(scene, pe.config.band_px).nearest)
    # Along the line of sight through the part's centre: nearer the sensor, the pose claims a
    # surface in front of what the sensor sees; farther, the real part hides it.
    centre = truth[:3, :3] @ part.bounds.mean(axis=0) + truth[:3, 3]
    ray = centre / np.linalg.norm(centre)
    nearer, farther = truth.copy(), truth.copy()
    nearer[:3, 3] -= 0.3 * model.diameter * ray
    farther[:3, 3] += 0.3 * model.diameter * ray
    v = pe._free_space_violations(np.array([truth, nearer, farther]), sight, sr)
    assert v[0] < 0.05 and v[1] > 0.8 and v[2] < 0.05, v
    off = replace(sr, free_space_weight=0.0)
    assert not pe._free_space_violations(np.array([nearer]), sight, off).any()


def test_free_space_is_judged_on_the_whole_cloud(bracket_model):
    part, model = bracket_model
    # A wide view, so the part fits in it beside itself.
    img, cloud, K, truth = render_alone(part, view_directions(MEAMParams().n_views)[4], K=np.array([[600.0, 0, 319.5], [0, 600.0, 239.5], [0, 0, 1]]))
    # A wall behind the part, and a region of interest around the part alone.
    centre = truth[:3, :3] @ part.bounds.mean(axis=0) + truth[:3, 3]
    rows, cols = np.nonzero(~np.isfinite(cloud[..., 2]))
    z = centre[2] + model.diameter
    cloud[rows, cols] = np.column_stack([(cols - K[0, 2]) * z / K[0, 0], (rows - K[1, 2]) * z / K[1, 1], np.full(len(rows), z)])
    box = np.eye(4)
    box[:3, 3] = centre
    # Half a millimetre between camera and sensor: not registered, so the camera's view
    # projects the points, in whatever order the cloud holds them.
    T_cam_sensor = np.eye(4)
    T_cam_sensor[0, 3] = 0.5
    scene = Scene(img, cloud, K, T_cam_sensor=T_cam_sensor, roi=RegionOfInterest(box, np.full(3, 0.6 * model.diameter)))
    pe = PoseEstimator(model, edges=CannyEdges(), surface=part, num_threads=2)
    sr = pe.config.surface
    # The part moved sideways, off itself, in front of the wall: the wall lies outside the
    # region of interest but the sensor saw it, so the pose claims seen free space. (Seen
    # nowhere would leave it unjudged.)
    beside = truth.copy()
    beside[0, 3] += 1.2 * model.diameter
    used = replace(scene, cloud=np.where(scene.roi.contains(cloud)[..., None], cloud, np.nan).astype(np.float32))
    for given_cloud in (cloud, cloud.reshape(-1, 3)[::-1].reshape(cloud.shape)):  # with and without its grid
        given = replace(scene, cloud=np.ascontiguousarray(given_cloud))
        sight = pe._sight_lines(given, used, _camera_view(used, pe.config.band_px))
        assert pe._free_space_violations(beside[None], sight, sr)[0] > 0.8
        assert pe._free_space_violations(truth[None], sight, sr)[0] < 0.05


def test_half_turns_keep_the_part_in_its_own_box():
    from ppf_meam.estimator import _principal_turns

    # A ridged plate moved off the origin: every half turn maps its box onto itself, centre
    # kept (the ridges' centroid lies beside the plate's centre, the box's does not).
    part = builtin_part("ridged_plate")
    offset = np.array([10.0, -5.0, 3.0])
    pts = np.asarray(part.sample(4000, seed=1)) + offset
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    for F in _principal_turns(pts, np.pi):
        np.testing.assert_allclose(F[:3, :3] @ offset + F[:3, 3], offset, atol=0.3)
        turned = pts @ F[:3, :3].T + F[:3, 3]
        np.testing.assert_allclose(turned.min(axis=0), lo, atol=0.5)
        np.testing.assert_allclose(turned.max(axis=0), hi, atol=0.5)


def _pile_of(name: str, *, seed: int, light: str = "A", also: tuple[str, ...] = ()) -> tuple:
    """``(part, simulated scene, model, estimator, Scene)`` for a bin of 6 of a built-in part
    under ``light`` (the simulated scene has the ``also`` lights' images too)."""
    from ppf_meam.simulation.scene import bin_roi, simulate_scene

    part = builtin_part(name)
    sim = simulate_scene(part, 6, rng=np.random.default_rng(seed), lights=(light, *also), num_threads=2)
    model = build_meam_model(part, num_threads=2, progress=False)
    pe = PoseEstimator(model, surface=part, num_threads=2)
    T_cam_sensor = sim.rig.camera.T_cam_world @ np.linalg.inv(sim.rig.sensor.T_cam_world)
    scene = Scene(sim.images[light], sim.cloud, sim.rig.camera.K, sim.rig.camera.dist, T_cam_sensor, roi=bin_roi(sim.pile.bin, sim.rig.sensor.T_cam_world))
    return part, sim, model, pe, scene


def test_the_outputs_are_polished_on_the_image_without_changing_their_ranks():
    # The K outputs get one more joint ICP with the image's edge rows (SurfaceRefinement's
    # polish): their scores, order and the candidates weighed stay; their poses move, within
    # polish_max_turn_deg, and the right ones stay right.
    from ppf_meam.evaluation import mssd, symmetry_transforms
    from ppf_meam.parts import BUILTIN_SYMMETRIES

    part, sim, model, polished_pe, scene = _pile_of("drilled_block", seed=3)
    unpolished_pe = PoseEstimator(model, surface=part, num_threads=2, config=EstimatorConfig(surface=SurfaceRefinement(polish_weight=0.0)))
    polished, unpolished = polished_pe.estimate(scene), unpolished_pe.estimate(scene)
    assert SurfaceRefinement().polish_weight > 0 and "surface.polish" in polished.timings_ms and "surface.polish" not in unpolished.timings_ms
    assert len(polished) == len(unpolished) == 5
    assert [d.score for d in polished.match.detections] == [d.score for d in unpolished.match.detections]
    assert all(np.array_equal(a.pose, b.pose) for a, b in zip(polished.candidates, unpolished.candidates))
    turns = [pose_error(a, b)[0] for a, b in zip(polished.poses_sensor, unpolished.poses_sensor)]
    assert max(turns) <= SurfaceRefinement().polish_max_turn_deg + 1e-6 and sum(t > 0.1 for t in turns) >= 3, turns
    points = np.asarray(part.sample(1000, seed=0))
    symmetries = symmetry_transforms({"symmetries_discrete": BUILTIN_SYMMETRIES["drilled_block"]})
    right = [min(mssd(p, t, points, symmetries) for t in sim.T_sensor_model) < 0.1 * model.diameter for p in unpolished.poses_sensor]
    still = [min(mssd(p, t, points, symmetries) for t in sim.T_sensor_model) < 0.1 * model.diameter for p in polished.poses_sensor]
    assert sum(right) >= 4 and still == right


def test_the_clouds_edges_find_blocks_a_dark_image_hides():
    # Light D: fixed Canny finds no edge at all, so the image gives no boundary point and
    # the estimate is empty. The cloud's own depth steps and creases, added to the image's
    # (CloudEdges), give them back, and most of the poses found are right.
    from ppf_meam.estimator import CloudEdges
    from ppf_meam.evaluation import mssd, symmetry_transforms
    from ppf_meam.parts import BUILTIN_SYMMETRIES

    part, sim, model, pe, scene = _pile_of("drilled_block", seed=1, light="D")
    assert not CannyEdges()(scene.gray()).any()
    assert len(pe.estimate(scene)) == 0
    on = PoseEstimator(model, surface=part, num_threads=2, config=EstimatorConfig(cloud_edges=CloudEdges()))
    est = on.estimate(scene)
    assert est.edges.any() and len(est.boundary) > 100 and "cloud_edges" in est.timings_ms
    points = np.asarray(part.sample(1000, seed=0))
    symmetries = symmetry_transforms({"symmetries_discrete": BUILTIN_SYMMETRIES["drilled_block"]})
    right = sum(min(mssd(p, t, points, symmetries) for t in sim.T_sensor_model) < 0.1 * model.diameter for p in est.poses_sensor)
    assert len(est) == 5 and right >= 3, right


def test_the_clouds_edges_are_added_to_a_dark_image_only():
    # CloudEdges' default adds them only where the image is dark over the parts (median gray
    # where the cloud's points land below 0.3 of full scale). Under light A the estimate is
    # the image's own, pose for pose; under B (a fifth of A's light) and with dark_below=None
    # they are added to Canny's edges.
    from ppf_meam.estimator import CloudEdges, _median_gray

    part, sim, model, _, scene = _pile_of("drilled_block", seed=2, also=("B",))
    plain = PoseEstimator(model, edges=CannyEdges(), num_threads=2)
    auto = PoseEstimator(model, edges=CannyEdges(), num_threads=2, config=EstimatorConfig(cloud_edges=CloudEdges()))
    always = PoseEstimator(model, edges=CannyEdges(), num_threads=2, config=EstimatorConfig(cloud_edges=CloudEdges(dark_below=None)))
    a, p = auto.estimate(scene), plain.estimate(scene)
    assert not a.cloud_edges_added and a.brightness > 0.3 and p.brightness is None and not p.cloud_edges_added
    assert len(a) == len(p) >= 3 and np.array_equal(a.edges, p.edges) and np.array_equal(a.poses_sensor, p.poses_sensor)
    w = always.estimate(scene)
    assert w.cloud_edges_added and w.brightness is None and w.edges.sum() > p.edges.sum() and (w.edges >= p.edges).all()
    dark = replace(scene, image=sim.images["B"])
    b = auto.estimate(dark)
    canny_b = CannyEdges()(dark.gray())
    assert b.cloud_edges_added and b.brightness < 0.3 and b.edges.sum() > canny_b.sum() and (b.edges >= canny_b).all()
    # The brightness is the plain median of the gray levels there, as a fraction of 255.
    flat = np.random.default_rng(0).integers(0, scene.gray().size, 1001)
    assert _median_gray(scene.gray(), flat) == np.median(scene.gray().reshape(-1)[flat]) / 255.0
    assert _median_gray(scene.gray(), flat[:0]) == 0.0


def test_the_clouds_edges_land_on_the_image_where_the_parts_outline_is():
    # Under good light, most of the cloud's edges (projected through the calibration, with
    # the cloud's pixel spacing closed) lie within 3 px of the image's Canny edges (0.70
    # here; the rest are creases between faces the light shades alike): they are the
    # blocks' outlines, creases and hole rims, not the shadows' or the region of interest's
    # borders. Through a calibration 5 mm off, 0.30.
    from ppf_meam.estimator import CloudEdges, _cloud_edge_map

    part, sim, model, pe, scene = _pile_of("drilled_block", seed=1)
    inside = scene.roi.contains(scene.cloud)
    cut = replace(scene, cloud=np.where(inside[..., None], scene.cloud, np.float32(np.nan)).astype(np.float32))
    normals = pe._cloud_normals(cut)
    near_image = cv2.distanceTransform(np.where(CannyEdges()(scene.gray()), 0, 255).astype(np.uint8), cv2.DIST_L2, 3) <= 3
    cloud_map = _cloud_edge_map(cut, _camera_view(cut, None), normals, CloudEdges(), model.diameter, 2)
    assert cloud_map.sum() > 2000
    assert near_image[cloud_map].mean() > 0.6, near_image[cloud_map].mean()
    off = cut.T_cam_sensor.copy()
    off[0, 3] += 5.0
    moved = replace(cut, T_cam_sensor=off)
    shifted = _cloud_edge_map(moved, _camera_view(moved, None), normals, CloudEdges(), model.diameter, 2)
    assert near_image[shifted].mean() < 0.45, near_image[shifted].mean()


def test_voting_around_a_place_finds_the_part_there():
    # A pile of tees, each seen whole: around a pose that is wrong but in the right place
    # (turned 40 degrees about its pipe's axis and shifted 0.15 D), S2S voting on that
    # neighbourhood alone, through the second stage, gives the part back for most of them
    # (4 of the 6 here); far from every part it finds nothing.
    from ppf_meam.evaluation import mssd, symmetry_transforms
    from ppf_meam.parts import BUILTIN_SYMMETRIES
    from scipy.spatial.transform import Rotation

    part, sim, model, pe, scene = _pile_of("pipe_tee", seed=4)
    d = model.diameter
    candidates, stage, sr = _recorded_second_stage(pe, scene)
    spts, snrm = stage.surface
    points = np.asarray(part.sample(1000, seed=0))
    symmetries = symmetry_transforms({"symmetries_discrete": BUILTIN_SYMMETRIES["pipe_tee"]})
    turn = np.eye(4)
    turn[:3, :3] = Rotation.from_rotvec([np.radians(40), 0, 0]).as_matrix()  # the main pipe runs along x
    seen = np.flatnonzero(sim.visib_sensor > 0.9)
    assert len(seen) == 6
    found_again = 0
    for j in seen:
        truth = sim.T_sensor_model[j]
        wrong = truth @ turn
        wrong[:3, 3] += 0.15 * d * np.array([0.6, 0.8, 0.0])
        assert mssd(wrong, truth, points, symmetries) > 0.2 * d
        found = pe._focused_hypotheses(spts, snrm, (replace(candidates[0], pose=wrong),), sr)
        assert 0 < len(found) <= sr.focus_candidates
        assert all(h.view == model.seen_view(h.pose) for h in found)
        best = pe._refine_on_surface(found, stage, sr, with_turns=False)[0]
        found_again += mssd(best.pose, truth, points, symmetries) < 0.1 * d
    assert found_again >= 3, found_again
    away = np.eye(4)
    away[:3, 3] = spts.mean(axis=0) + [0.0, 0.0, -5 * d]
    assert pe._focused_hypotheses(spts, snrm, (replace(candidates[0], pose=away),), sr) == ()


def _estimate_with_first_pass_moved(pe: PoseEstimator, scene: Scene, move) -> tuple:
    """``pe.estimate(scene)`` with every pose of the second stage's first pass moved by
    ``move`` (pose -> pose) and scored low (a first pass that lost the part), and the options
    each call of the second stage was given."""
    second_stage, calls = pe._refine_on_surface, []

    def first_pass_lost(detections, stage, sr, **options):
        calls.append(options)
        ranked = second_stage(detections, stage, sr, **options)
        if len(calls) > 1:
            return ranked
        return [replace(r, pose=move(r.pose), score=0.06) for r in ranked]

    pe._refine_on_surface = first_pass_lost
    return pe.estimate(scene), calls


def _shifted(shift: float):
    """A move of ``shift`` along the sensor's x."""

    def move(pose: np.ndarray) -> np.ndarray:
        moved = pose.copy()
        moved[:3, 3] += [shift, 0.0, 0.0]
        return moved

    return move


def _found_at_the_top_though_the_first_pass_lost_it(bracket_model, shift_d: float, **settings) -> list:
    """An L bracket alone, every first-pass pose moved ``shift_d`` D (see
    ``_estimate_with_first_pass_moved``), under ``SurfaceRefinement(**settings)``: asserts the
    top pose is right and scores above 0.3; returns the second stage's calls' options."""
    part, model = bracket_model
    img, cloud, K, truth = render_alone(part, view_directions(MEAMParams().n_views)[7])
    pe = PoseEstimator(model, surface=part, num_threads=2, config=EstimatorConfig(surface=SurfaceRefinement(**settings)))
    d = model.diameter
    e, calls = _estimate_with_first_pass_moved(pe, Scene(img, cloud, K), _shifted(shift_d * d))
    rot, trans = pose_error(e.poses_sensor[0], truth)
    assert rot < 3.0 and trans < 0.03 * d, (rot, trans)
    assert e.match.detections[0].score > 0.3
    return calls


def test_poses_found_by_focused_voting_join_the_ranking(bracket_model):
    # The first pass finds the part's place but not its pose (every pose slid 0.2 D, scored
    # low): the vote around that place finds the pose, and it tops the ranking. Without the
    # exploration, which would find the part too, and the spins (a call of their own).
    calls = _found_at_the_top_though_the_first_pass_lost_it(bracket_model, 0.2, explore_places=0, spin_factor=0)
    # The focused poses are refined without half turns and nudges.
    assert calls == [{}, {"with_turns": False}]


def test_focused_voting_can_be_turned_off(bracket_model):
    part, model = bracket_model
    img, cloud, K, _ = render_alone(part, view_directions(MEAMParams().n_views)[7])
    on = PoseEstimator(model, surface=part, num_threads=2).estimate(Scene(img, cloud, K))
    off = PoseEstimator(model, surface=part, num_threads=2, config=EstimatorConfig(surface=SurfaceRefinement(focus_factor=0))).estimate(Scene(img, cloud, K))
    assert "surface.focus_voting" in on.timings_ms and "surface.focus_voting" not in off.timings_ms
    assert len(on) >= 1 and len(off) >= 1
    # ... and so can the exploration.
    assert "surface.explore" in on.timings_ms and "surface.explore" in off.timings_ms
    unexplored = PoseEstimator(model, surface=part, num_threads=2, config=EstimatorConfig(surface=SurfaceRefinement(explore_places=0))).estimate(Scene(img, cloud, K))
    assert "surface.explore" not in unexplored.timings_ms and len(unexplored) >= 1


@pytest.mark.parametrize(("direction", "decided"), [((0.15, 0.1, 1.0), True), ((1.0, 0.15, 0.1), False)])
def test_a_block_whose_holes_are_out_of_sight_is_a_coin_toss(direction, decided):
    # A drilled block seen from above shows its holes' mouths: the samples that tell it from
    # its half turns face the sensor. Seen from the side it is a plain box: they do not, and
    # its score is capped as a coin toss's, whatever its turn margin.
    part = builtin_part("drilled_block")
    model = build_meam_model(part, num_threads=2, progress=False)
    img, cloud, K, truth = render_alone(part, np.array(direction) / np.linalg.norm(direction))
    scene = Scene(img, cloud, K)
    pe = PoseEstimator(model, edges=CannyEdges(), surface=part, num_threads=2)
    sr = pe.config.surface
    assert len(pe._flip_evidence) == len(pe._flips) == 3
    sight = pe._sight_lines(scene, scene, _camera_view(scene, pe.config.band_px))
    seen = pe._turn_evidence_seen(truth[None], sight)[0]
    assert (seen >= 2 * sr.clear_evidence) if decided else (seen < 0.2 * sr.clear_evidence), seen
    # Without lines of sight nothing is judged.
    assert np.isnan(pe._turn_evidence_seen(truth[None], None)[0])
    est = pe.estimate(scene)
    top = est.match.detections[0]
    rot, trans = pose_error(top.pose, truth)
    # Every output carries the confidence its score was discounted by.
    assert all(sr.blind_toss_confidence - 1e-9 <= d.turn_confidence <= 1.0 for d in est.match.detections)
    sure = PoseEstimator(model, edges=CannyEdges(), surface=part, num_threads=2, config=EstimatorConfig(surface=SurfaceRefinement(min_turn_confidence=1.0))).estimate(scene)
    assert all(d.turn_confidence == 1.0 for d in sure.match.detections) and len(sure.candidates) == len(est.candidates)
    if decided:
        assert rot < 3.0 and trans < 0.03 * model.diameter, (rot, trans)
        assert top.score > 0.6, top.score
        # The view decides the side: the pose is sure of it, and stays among the sure ones.
        assert top.turn_confidence == 1.0
        np.testing.assert_allclose(sure.match.detections[0].pose, top.pose, atol=1e-9)
    else:
        # The view cannot decide the side: nothing is sure of it, and none is output.
        assert top.turn_confidence <= sr.blind_toss_confidence + 1e-9 and len(sure) == 0
        # The right pose or its twin, and less than without the cap. The image cannot judge
        # its side either (no hole rim in view: no telling edges), so it is a blind coin toss,
        # at most blind_toss_confidence of a fully confident one's score.
        edge_distance = cv2.distanceTransform(np.where(est.edges, 0, 255).astype(np.uint8), cv2.DIST_L2, 3)
        assert np.isnan(pe._telling_edges_seen(top.pose[None], scene, edge_distance, sight, sr.edge_tolerance_px)[0])
        assert sr.blind_toss_confidence < 0.5
        assert top.score <= sr.blind_toss_confidence + 1e-6, top.score
        off = PoseEstimator(model, edges=CannyEdges(), surface=part, num_threads=2, config=EstimatorConfig(surface=SurfaceRefinement(clear_evidence=0.0)))
        assert off.estimate(scene).match.detections[0].score > top.score
        # ... and with the blind floor at a plain coin toss's 0.5 it scores as one: 5/3 higher.
        plain = PoseEstimator(model, edges=CannyEdges(), surface=part, num_threads=2, config=EstimatorConfig(surface=SurfaceRefinement(blind_toss_confidence=0.5)))
        plain_top = plain.estimate(scene).match.detections[0]
        np.testing.assert_allclose(plain_top.pose, top.pose, atol=1e-9)
        assert plain_top.score == pytest.approx(top.score * 0.5 / sr.blind_toss_confidence, rel=1e-6)
    # Samples given as (points, normals) judge alike whatever the normals' length.
    pts, nrm = part.sample(4000, return_index=True, seed=0)
    pts, nrm = pts.astype(np.float32), part.face_normals[nrm].astype(np.float32)
    shares = [PoseEstimator(model, surface=(pts, k * nrm), num_threads=2)._turn_evidence_seen(truth[None], sight)[0] for k in (1.0, 0.1, 10.0)]
    assert np.isfinite(shares[0]) and shares[0] == shares[1] == shares[2], shares


def test_unexplained_surface_is_explored_where_no_place_lies():
    # A pile of ridged plates: with no place found, the exploration's seeds spread over the
    # pile, densest first, each explore_radius from the others; with every part's true pose
    # a place, nothing is left to explore.
    part, sim, model, pe, scene = _pile_of("ridged_plate", seed=3)
    d = model.diameter
    explore, boundary = pe._explored_hypotheses, []
    pe._explored_hypotheses = lambda seeds, pts, tan, surface: boundary.append((pts, tan, surface)) or explore(seeds, pts, tan, surface)
    candidates, stage, sr = _recorded_second_stage(pe, scene)
    assert len(boundary) == 1  # the estimate called the exploration, once
    spts = stage.surface[0]
    seeds = pe._unexplained_places(spts, (), sr)
    assert 1 < len(seeds) <= sr.explore_places
    gaps = np.linalg.norm(seeds[:, None] - seeds[None], axis=2)[np.triu_indices(len(seeds), 1)]
    assert gaps.min() >= sr.explore_radius * d
    everywhere = tuple(replace(candidates[0], pose=T) for T in sim.T_sensor_model)
    assert len(pe._unexplained_places(spts, everywhere, sr)) == 0
    # Around a plate seen whole, the vote there finds it.
    from ppf_meam.evaluation import mssd, symmetry_transforms
    from ppf_meam.parts import BUILTIN_SYMMETRIES

    points = np.asarray(part.sample(1000, seed=0))
    symmetries = symmetry_transforms({"symmetries_discrete": BUILTIN_SYMMETRIES["ridged_plate"]})
    j = int(np.argmax(sim.visib_sensor))
    others = tuple(replace(candidates[0], pose=T) for k, T in enumerate(sim.T_sensor_model) if k != j)
    seeds = pe._unexplained_places(spts, others, sr)
    assert len(seeds) >= 1
    centre = sim.T_sensor_model[j][:3, :3] @ model.centre + sim.T_sensor_model[j][:3, 3]
    assert np.linalg.norm(seeds[0] - centre) < 0.5 * d
    found = explore(seeds[:1], *boundary[0])
    # The B2B-TL vote's poses, then the S2S vote's on the surface there. The first find the
    # plate; the surface alone finds where it lies and its plane (its side is the image's to
    # tell, and here the image does not: the S2S pose is the plate's half turn, a coin toss).
    s2s = pe._s2s_around(*boundary[0][2], seeds[:1], sr.explore_radius, sr.explore_surface_candidates, sr)
    b2b = found[: len(found) - len(s2s)]
    assert 0 < len(s2s) <= sr.explore_surface_candidates and 0 < len(b2b) <= sr.focus_candidates
    np.testing.assert_array_equal([h.pose for h in found[len(b2b):]], [h.pose for h in s2s])
    best = pe._refine_on_surface(b2b, stage, sr)[0]
    assert mssd(best.pose, sim.T_sensor_model[j], points, symmetries) < 0.1 * d
    best = pe._refine_on_surface(s2s, stage, sr)[0]
    assert np.linalg.norm(pe._part_centre(best.pose) - centre) < 0.05 * d
    assert abs(best.pose[:3, 2] @ sim.T_sensor_model[j][:3, 2]) > np.cos(np.radians(5))
    # Far from every part there is nothing to vote on.
    assert explore(spts.mean(axis=0, keepdims=True) + [[0.0, 0.0, -5 * d]], *boundary[0]) == ()


def test_a_part_no_vote_placed_is_found_by_the_exploration(bracket_model):
    # The first pass places every pose 2 D away from the part (scored low), and focused
    # voting is off: the part's surface is left unexplained, the vote there finds its pose,
    # and it tops the ranking. (The spins, a call of their own, off.)
    calls = _found_at_the_top_though_the_first_pass_lost_it(bracket_model, 2.0, focus_factor=0, spin_factor=0)
    assert calls == [{}, {}]  # the explored poses are refined with their half turns


def test_a_pose_the_second_stage_left_turned_off_is_found_by_its_spins(bracket_model):
    # The first pass ends every pose turned 10 degrees about an axis of the part's box (as ICP
    # leaves a flat part a few degrees off in its plane), scored low; focused voting and the
    # exploration are off. The spins of the best places, the turn that explains the image
    # best refined, find the pose; without them the turned poses stay.
    part, model = bracket_model
    img, cloud, K, truth = render_alone(part, view_directions(MEAMParams().n_views)[7])
    d = model.diameter
    found = {}
    for spin_factor in (0, 2):
        sr = SurfaceRefinement(focus_factor=0, explore_places=0, spin_factor=spin_factor)
        pe = PoseEstimator(model, surface=part, num_threads=2, config=EstimatorConfig(surface=sr))
        turn = _principal_turns(pe.surface[0], np.radians(10.0))[1]
        e, calls = _estimate_with_first_pass_moved(pe, Scene(img, cloud, K), lambda T: T @ turn)
        errors = [pose_error(P, truth) for P in e.poses_sensor]
        found[spin_factor] = any(rot < 3.0 and trans < 0.03 * d for rot, trans in errors)
        assert ("surface.spin" in e.timings_ms) == (spin_factor > 0)
        assert calls == ([{}, {"with_turns": False}] if spin_factor else [{}])
    assert found == {0: False, 2: True}
    assert len(PoseEstimator(model, surface=part, config=EstimatorConfig(surface=SurfaceRefinement(spin_steps=3)))._spins) == 18
    for bad in ({"spin_factor": -1}, {"spin_steps": 0}, {"spin_deg": 90.0}, {"spin_tries": 0}):
        with pytest.raises(InvalidInputError, match=next(iter(bad))):
            SurfaceRefinement(**bad)


def test_the_spins_are_made_only_when_on_and_from_one_box(bracket_model, monkeypatch):
    # spin_factor=0 makes no spins (the estimator as fast to make as before them), and the
    # spins' turns are those of _principal_turns per angle, bit for bit, the part's box found
    # once for all of them (about 20 ms a box: 40 of them at spin_steps=20).
    import trimesh

    part, model = bracket_model
    make = lambda **kw: PoseEstimator(model, surface=part, config=EstimatorConfig(surface=SurfaceRefinement(**kw)))
    assert make(spin_factor=0)._spins == [] and make(spin_deg=0.0)._spins == []
    pe = make(spin_steps=3)
    spin = np.radians(4.0)
    expected = [F for k in range(1, 4) for s in (1, -1) for F in _principal_turns(pe.surface[0], s * k * spin)]
    assert len(pe._spins) == 18 and all(np.array_equal(a, b) for a, b in zip(pe._spins, expected))
    boxes = []
    found = trimesh.bounds.oriented_bounds
    monkeypatch.setattr(trimesh.bounds, "oriented_bounds", lambda *a, **kw: boxes.append(1) or found(*a, **kw))
    make(spin_factor=0)
    without = len(boxes)
    boxes.clear()
    make(spin_steps=20)
    assert len(boxes) == without + 1


def test_time_without_edges_counts_every_stage_once():
    from ppf_meam.estimator import time_without_edges_ms

    t = {"edges": 5.0, "background": 1.0, "match.total": 10.0, "match.voting": 7.0, "match.verification": 2.0, "surface.refine": 4.0, "surface.explore": 3.0}
    # A stage added later (surface.explore once was missed by a benchmark's list) counts too.
    assert time_without_edges_ms(t) == 18.0
    assert time_without_edges_ms({}) == 0.0


def test_the_exploration_gives_the_same_poses_whatever_the_thread_count():
    # A pile where the exploration has patches to vote on.
    part, sim, model, pe, scene = _pile_of("ridged_plate", seed=10)
    explore, seeds = pe._unexplained_places, []
    pe._unexplained_places = lambda *a: seeds.append(explore(*a)) or seeds[-1]
    two = pe.estimate(scene)
    assert len(seeds) == 1 and len(seeds[0]) >= 1
    one = PoseEstimator(model, surface=part, num_threads=1).estimate(scene)
    np.testing.assert_array_equal(one.poses_sensor, two.poses_sensor)
    assert [d.score for d in one.match.detections] == [d.score for d in two.match.detections]
    # Every pose weighed is on the result, best first, the outputs among them, whatever
    # the thread count too.
    scores = [c.score for c in two.candidates]
    assert len(two.candidates) > len(two) and scores == sorted(scores, reverse=True)
    # (The outputs as they were ranked: the polish moves them after, by a few degrees at most.)
    turn = SurfaceRefinement().polish_max_turn_deg
    assert all(any(c.score == d.score and c.view == d.view and pose_error(c.pose, d.pose)[0] <= turn + 1e-6 for c in two.candidates) for d in two.match.detections)
    assert scores == [c.score for c in one.candidates]
    # Without a second stage the candidates are the vote's detections.
    plain = PoseEstimator(model, num_threads=2).estimate(scene)
    assert len(plain) > 0 and plain.candidates == plain.match.detections


def test_a_cloud_with_zeros_for_no_data_gives_the_poses_of_one_with_nan():
    # Some sensors write (0, 0, 0) where they have no depth; kept as points at the sensor's
    # centre they would change the poses (without a region of interest to cut them away).
    part, sim, model, pe, scene = _pile_of("l_bracket", seed=11)
    with_nan = replace(scene, roi=None)
    zeros = scene.cloud.copy()
    missing = ~np.isfinite(zeros).all(axis=-1)
    assert 0.05 < missing.mean() < 0.5
    zeros[missing] = 0.0
    with_zeros = replace(with_nan, cloud=zeros)
    assert np.isnan(with_zeros.cloud[missing]).all() and (zeros[missing] == 0).all()  # the caller's array is left as it was
    a, b = pe.estimate(with_nan), pe.estimate(with_zeros)
    assert len(a) == 5 and np.array_equal(a.poses_sensor, b.poses_sensor)
    assert [d.score for d in a.match.detections] == [d.score for d in b.match.detections]


def _small_scene(**kw) -> Scene:
    """A 48 x 64 registered scene of a flat patch 500 mm away (no data at its top rows)."""
    v, u = np.mgrid[0:48, 0:64].astype(np.float32)
    z = np.full((48, 64), 500.0, np.float32)
    cloud = np.stack([(u - 32) / 400 * z, (v - 24) / 400 * z, z], -1)
    cloud[:4] = np.nan
    K = np.array([[400.0, 0, 32], [0, 400.0, 24], [0, 0, 1]])
    return Scene(**{"image": np.full((48, 64), 90, np.uint8), "cloud": cloud, "K": K, **kw})


def test_scenes_regions_and_estimates_compare_by_value():
    # Each `==` raised numpy's "truth value of an array is ambiguous".
    roi = RegionOfInterest(np.eye(4), [100.0, 100.0, 600.0])
    assert roi == RegionOfInterest(np.eye(4), [100, 100, 600]) and roi != RegionOfInterest(np.eye(4), [100.0, 100.0, 601.0])
    assert roi != "box" and roi != RegionOfInterest(np.diag([-1.0, -1.0, 1.0, 1.0]), [100.0, 100.0, 600.0])
    with pytest.raises(TypeError, match="unhashable"):
        {roi}
    scene = _small_scene(roi=roi)
    assert scene == _small_scene(roi=RegionOfInterest(np.eye(4), [100.0, 100.0, 600.0]))  # its NaN points alike
    assert scene != _small_scene() and scene != _small_scene(roi=roi, image=np.full((48, 64), 91, np.uint8))
    moved = scene.cloud.copy()
    moved[10, 10, 2] += 1.0
    assert scene != _small_scene(roi=roi, cloud=moved)
    from ppf_meam.estimator import Estimate
    from ppf_meam.model import Detection, MatchResult

    def estimate(timings, score=0.8):
        poses = np.eye(4)[None]
        match = MatchResult((Detection(poses[0], score, 10, 10, 0, 0.0, 0.0, 0),), 3, 1, 50, dict(timings))
        return Estimate(poses, poses, match, dict(timings), np.zeros((48, 64), bool), np.zeros((0, 3), np.float32))

    # Two runs of one scene differ only in how long they took: equal.
    assert estimate({"total": 10.0}) == estimate({"total": 12.5}) and estimate({}) != estimate({}, score=0.7)


def test_a_region_of_interest_too_large_for_its_arithmetic_is_refused():
    # Half extents of 1e300 became infinite in float32: every point inside, as no region at all.
    for half in ([1e300, 1.0, 1.0], [100.0, 100.0, 1e12], [1.0, 0.0, 1.0]):
        with pytest.raises(InvalidInputError, match="`half_extents` must be 3 positive lengths of at most 1e\\+09"):
            RegionOfInterest(np.eye(4), half)
    with pytest.raises(InvalidInputError, match="`half_extents` holds NaN or inf"):
        RegionOfInterest(np.eye(4), [1.0, np.inf, 1.0])
    for centre in ([0.0, 0.0, 1e300], [7e8, 7e8, 7e8]):  # the second 1.2e9 away, each coordinate under 1e9
        far = np.eye(4)
        far[:3, 3] = centre
        with pytest.raises(InvalidInputError, match="`T_sensor_roi` places the box's centre"):
            RegionOfInterest(far, [1.0, 1.0, 1.0])
    # A box a kilometre deep in micrometres (as large as any unit's bin) still sorts points.
    wide = RegionOfInterest(np.eye(4), [1e9, 1e9, 1e9])
    assert wide.contains(np.array([[0.0, 0.0, 9e8], [0.0, 0.0, 2e9]])).tolist() == [True, False]
    assert RegionOfInterest(np.eye(4), [195.0, 145.0, 1e6]).contains(np.array([[0.0, 0.0, 5e5], [200.0, 0.0, 0.0]])).tolist() == [True, False]


def test_an_estimate_with_numbers_that_are_not_finite_gives_strict_json():
    import json

    from ppf_meam.estimator import Estimate
    from ppf_meam.model import Detection, MatchResult

    poses = np.eye(4)[None]
    match = MatchResult((Detection(poses[0], float("nan"), 10, 10, 0, 0.0, 0.0, 0, turn_margin=float("inf")),), 3, 1, 50, {})
    hand_built = Estimate(poses, poses, match, {"total": float("nan"), "edges": 2.0}, np.zeros((4, 4), bool), np.zeros((0, 3), np.float32), brightness=float("nan"))
    out = json.loads(json.dumps(hand_built.to_json(), allow_nan=False))  # NaN in the dict: "Out of range float values are not JSON compliant"
    assert out["poses"][0]["score"] is None and out["poses"][0]["turn_margin"] is None and out["poses"][0]["turn_confidence"] is None
    assert out["timings_ms"] == {"total": None, "edges": 2.0} and out["brightness"] is None and out["poses"][0]["T_sensor_model"] == np.eye(4).tolist()


def test_an_empty_estimate_names_the_setting_too_small_for_the_points(bracket_model):
    from ppf_meam.model import MatchConfig

    part, model = bracket_model
    scene, _ = scene_alone(part, view_directions(26)[3])
    # Each was allowed and gave a generic reason (or blamed the cloud's units).
    for config, says in [
        (EstimatorConfig(match=MatchConfig.for_estimator(verify_distance=1e-3)),
         r"passed its verification \(\d+ boundary points voted; MatchConfig verify_distance = 0.001 D = 0.0951 mm is under half the boundary points' spacing, [\d.]+ mm: raise it\)"),
        (EstimatorConfig(surface=SurfaceRefinement(coarse_distance=1e-3)),
         r"too far apart for surface normals: [\d.]+ mm, and a normal takes its neighbours within SurfaceRefinement coarse_distance = 0.001 D = 0.0951 mm \(raise it"),
        (EstimatorConfig(surface=SurfaceRefinement(fine_distance=1e-4, surface_weight=1.0), match=MatchConfig.for_estimator(min_score=0.3)),
         r"left after the second stage's refinement and checks \(\d+ weighed, the best scoring [\d.]+ against min_score 0.3; SurfaceRefinement fine_distance = 0.0001 D"),
    ]:
        result = PoseEstimator(model, surface=part, config=config, num_threads=2).estimate(scene)
        assert len(result) == 0 and result.empty_reason is not None
        assert re.search(says, result.empty_reason), result.empty_reason
    # A setting that is not the cause is not named.
    result = PoseEstimator(model, surface=part, config=EstimatorConfig(surface=SurfaceRefinement(min_turn_confidence=1.0), match=MatchConfig.for_estimator(min_score=0.99)), num_threads=2).estimate(scene)
    assert len(result) == 0 and "fine_distance" not in result.empty_reason, result.empty_reason
    # Nor a default, for the smallest built-in part (the drilled block, D 61.6 mm, whose 0.015 D
    # is under the simulated sensor's spacing but above half of it): it was told to raise it.
    from ppf_meam.estimator import _cloud_spacing, _under_spacing
    from ppf_meam.parts import builtin_part
    from ppf_meam.simulation.scene import simulate_scene

    block = builtin_part("drilled_block")
    small = float(np.linalg.norm(block.extents))
    spacing = _cloud_spacing(simulate_scene(block, 2, rng=np.random.default_rng(1), lights=("A",)).cloud)
    assert SurfaceRefinement().fine_distance * small < spacing
    assert _under_spacing("SurfaceRefinement fine_distance", SurfaceRefinement().fine_distance, small, spacing, "cloud's points", "mm") == ""


def test_a_config_assigned_later_estimates_as_one_given_at_construction(bracket_model):
    # The nudges, the spins and the S2S model are made from the config's surface settings:
    # assigned anew, they were left as made from the old ones (the spins of a config that
    # turned them off still ran). The S2S model is built again only where its settings change.
    part, model = bracket_model
    scene = scene_alone(part, [0.2, -0.3, 1.0])[0]
    changed = EstimatorConfig(surface=SurfaceRefinement(spin_factor=0, nudge_deg=0.0, surface_d_angle_deg=6.0))
    made = PoseEstimator(model, surface=part, config=changed)
    later = PoseEstimator(model, surface=part)
    s2s = later._surface_model
    later.config = EstimatorConfig(surface=SurfaceRefinement(polish_weight=0.0))
    assert later._surface_model is s2s and later._spins and later._nudges
    later.config = changed
    assert later._spins == [] and later._nudges == [] and later._surface_model is not s2s
    a, b = made.estimate(scene), later.estimate(scene)
    assert len(a) > 0 and [c.score for c in a.candidates] == [c.score for c in b.candidates]
    assert all(np.array_equal(x.pose, y.pose) for x, y in zip(a.candidates, b.candidates))
    assert "surface.spin" not in b.timings_ms
    with pytest.raises(InvalidInputError, match="`config` must be an EstimatorConfig, got dict"):
        later.config = {}
