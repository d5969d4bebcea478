"""Models, edge detectors and estimators pickle (multiprocessing, a process pool) and come back
the same: the same model bytes, the same edges, the same poses."""

import multiprocessing
import pickle
from concurrent.futures import ProcessPoolExecutor

import numpy as np
import pytest

import ppf_meam as pm
from ppf_meam.dled import DLED, default_model_path
from ppf_meam.estimator import EstimatorConfig, PoseEstimator, Scene, SurfaceRefinement
from ppf_meam.meam import MEAMParams, build_meam_model
from ppf_meam.parts import builtin_part


@pytest.fixture(scope="module")
def bin_of_brackets():
    """``(estimator, scene)``: a bin of 6 L brackets under light C, DLED edges, a 12-view model."""
    from ppf_meam.simulation.scene import bin_roi, simulate_scene

    part = builtin_part("l_bracket")
    sim = simulate_scene(part, 6, rng=np.random.default_rng(11), lights=("C",), num_threads=2)
    model = build_meam_model(part, params=MEAMParams(n_views=12), num_threads=2, progress=False)
    config = EstimatorConfig(surface=SurfaceRefinement(explore_places=1))
    estimator = PoseEstimator(model, edges=DLED(num_threads=1), surface=part, config=config, num_threads=2)
    T_cam_sensor = sim.rig.camera.T_cam_world @ np.linalg.inv(sim.rig.sensor.T_cam_world)
    scene = Scene(sim.images["C"], sim.cloud, sim.rig.camera.K, sim.rig.camera.dist, T_cam_sensor, roi=bin_roi(sim.pile.bin, sim.rig.sensor.T_cam_world))
    return estimator, scene


def _poses(estimate) -> tuple:
    return np.asarray(estimate.poses_sensor), [d.score for d in estimate.match.detections]


def _estimate_in_a_child(estimator, scene) -> tuple:
    return _poses(estimator.estimate(scene))


def test_a_model_pickles_as_its_file_bytes(bin_of_brackets, tmp_path):
    model = bin_of_brackets[0].model
    again = pickle.loads(pickle.dumps(model))
    assert again.to_bytes() == model.to_bytes()
    model.save(tmp_path / "m.ppfm")
    assert (tmp_path / "m.ppfm").read_bytes() == model.to_bytes()
    assert pm.PPFModel.from_bytes((tmp_path / "m.ppfm").read_bytes()).n_views == model.n_views == 12
    damaged = bytearray(model.to_bytes())
    damaged[len(damaged) // 2] ^= 0xFF
    with pytest.raises(pm.ModelFileError, match="model bytes"):
        pm.PPFModel.from_bytes(bytes(damaged))
    with pytest.raises(pm.ModelFileError):
        pm.PPFModel.from_bytes(b"PPFMEAM")
    with pytest.raises(pm.InvalidInputError, match="`data`"):
        pm.PPFModel.from_bytes("m.ppfm")  # type: ignore[arg-type]


def test_a_pickled_dled_opens_its_network_again_with_its_settings(bin_of_brackets):
    estimator, scene = bin_of_brackets
    dled = estimator.edges
    again = pickle.loads(pickle.dumps(dled))
    assert (again.path, again.threshold, again.thin, again.num_threads) == (dled.path, dled.threshold, dled.thin, dled.num_threads)
    assert np.array_equal(again(scene.gray()), dled(scene.gray()))
    custom = DLED(dled.path, threshold=0.2, thin=False, num_threads=1)
    assert (pickle.loads(pickle.dumps(custom)).threshold, pickle.loads(pickle.dumps(custom)).thin) == (0.2, False)


def test_a_pickled_custom_dled_carries_its_network(bin_of_brackets, tmp_path):
    # A network of one's own travels as its bytes: the receiver needs no copy of the file,
    # and a file changed after the DLED was made changes neither it nor its pickle.
    estimator, scene = bin_of_brackets
    own = tmp_path / "own.onnx"
    own.write_bytes(default_model_path().read_bytes())
    custom = DLED(own, threshold=0.2)
    data = pickle.dumps(custom)
    own.write_bytes(b"not a network any more")
    again = pickle.loads(data)
    assert (again.path, again.threshold, again.thin) == (own, 0.2, True)
    assert np.array_equal(again(scene.gray()), custom(scene.gray()))
    assert np.array_equal(pickle.loads(pickle.dumps(again))(scene.gray()), custom(scene.gray()))
    with pytest.raises(pm.ModelFileError, match="not a loadable ONNX model"):
        DLED(own)


def test_a_pickled_estimator_gives_the_same_poses_here_and_in_another_process(bin_of_brackets):
    estimator, scene = bin_of_brackets
    poses, scores = _poses(estimator.estimate(scene))
    assert len(scores) == 5
    again = pickle.loads(pickle.dumps(estimator))
    assert again.config == estimator.config and again.num_threads == estimator.num_threads
    same_poses, same_scores = _poses(again.estimate(scene))
    assert np.array_equal(same_poses, poses) and same_scores == scores
    # A fresh interpreter (spawn, as on Windows and macOS) gets it the same way.
    with ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn")) as pool:
        child_poses, child_scores = pool.submit(_estimate_in_a_child, estimator, scene).result(timeout=300)
    assert np.array_equal(child_poses, poses) and child_scores == scores
