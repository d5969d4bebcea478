"""check_calibration: the cloud's depth steps against the image's edges tell a calibration that
fits from one a few pixels off, and which way it is off; fit_calibration fits T_cam_sensor so
that they land where the true calibration lands them."""

import json
from dataclasses import replace

import cv2
import numpy as np
import pytest

from ppf_meam import InvalidInputError
from ppf_meam.calibration import _landing_moves, check_calibration, fit_calibration
from ppf_meam.capture import load_capture
from ppf_meam._validate import finite_rows
from ppf_meam.cli import main
from ppf_meam.estimator import CannyEdges, Scene
from ppf_meam.parts import builtin_part


@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    """The files of one simulated bin of 8 drilled blocks (lights A and D) and its Scene under A."""
    from ppf_meam.simulation.dataset import simulate_dataset

    root = tmp_path_factory.mktemp("bin")
    simulate_dataset(builtin_part("drilled_block"), root, part_name="drilled_block", scenes=1, parts_per_scene=8, lights=("A", "D"), seed=4, num_threads=2, progress=False)
    files = {name: root / "scenes" / "000000" / name for name in ("image_A.png", "image_D.png", "cloud.npy", "camera.json")}
    return files, load_capture(files["image_A.png"], files["cloud.npy"], files["camera.json"])


def _moved(scene: Scene, shift_mm, turn_deg: float = 0.0, roll_deg: float = 0.0) -> Scene:
    """The camera's frame shifted by ``shift_mm``, turned about its y axis and rolled about its
    optical axis."""
    a, r = np.radians(turn_deg), np.radians(roll_deg)
    T = np.eye(4)
    T[:3, :3] = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]) @ np.array([[np.cos(r), -np.sin(r), 0], [np.sin(r), np.cos(r), 0], [0, 0, 1]])
    T = T @ scene.T_cam_sensor
    T[:3, 3] += shift_mm
    return replace(scene, T_cam_sensor=T)


def _landing_apart_px(scene: Scene, T_cam_sensor: np.ndarray) -> float:
    """Mean distance (px) between where ``T_cam_sensor`` and the scene's own land its cloud."""
    moves = _landing_moves(scene, scene.cloud[finite_rows(scene.cloud)], scene.T_cam_sensor, T_cam_sensor)
    return float(np.linalg.norm(moves, axis=1).mean())


def test_a_calibration_that_fits_reads_as_one(capture):
    check = check_calibration(capture[1])
    assert check.consistent and check.best_shift_px == (0, 0), check
    assert check.median_px <= 1.5 and check.step_points > 1000
    assert "the calibration fits" in check.summary() and check.near_share > 0.7
    # Nothing to fit: kept as given.
    fit = fit_calibration(capture[1])
    assert fit.fits and fit.moved_px == 0 and np.array_equal(fit.T_cam_sensor, capture[1].T_cam_sensor)


def test_an_image_that_shows_few_of_the_steps_cannot_tell(capture):
    # Canny's edges only in a band along the image's border: none of the steps lands near one
    # at the true calibration, and a place found on a few scattered edges is not called better.
    scene = capture[1]

    def rim_edges(gray):
        edges = CannyEdges()(gray)
        edges[120:-120, 120:-120] = False
        return edges

    check = check_calibration(scene, rim_edges)
    assert not check.consistent and check.better_beyond_px is None and check.near_share < 0.3, check
    assert "too few to tell" in check.summary()
    assert not fit_calibration(scene, rim_edges).fits


@pytest.mark.parametrize("shift_mm, axis, sign", [((3.0, 0.0, 0.0), 0, -1), ((-3.0, 0.0, 0.0), 0, 1), ((0.0, 3.0, 0.0), 1, -1)])
def test_a_camera_3_mm_off_is_found_and_its_direction_told(capture, shift_mm, axis, sign):
    # 3 mm at about a metre, fx = 1700 px: the cloud lands about 5 px off in the image; the best
    # shift brings it back, the other axis stays.
    check = check_calibration(_moved(capture[1], shift_mm))
    assert not check.consistent, check
    assert 3 <= sign * check.best_shift_px[axis] <= 7 and abs(check.best_shift_px[1 - axis]) <= 1, check
    assert check.best_median_px < check.median_px and "looks off" in check.summary()


@pytest.mark.parametrize("shift_mm, turn_deg", [((3.0, 0.0, 0.0), 0.0), ((0.0, 0.0, 0.0), 0.3), ((4.0, -3.0, 2.0), 0.15)])
def test_a_camera_that_moved_is_fitted_back(capture, shift_mm, turn_deg):
    # 5, 9 and 12 px off in the image (the last beyond the check's 8 px search, inside the
    # fit's 16); the fit lands the cloud within a pixel of the true calibration (its points
    # land 2 px apart; 0.74-0.86 px here), though the split into moving and turning is loosely
    # determined.
    scene = capture[1]
    off = _moved(scene, shift_mm, turn_deg)
    assert _landing_apart_px(scene, off.T_cam_sensor) > 4
    fit = fit_calibration(off)
    assert fit.fits and fit.after.consistent and fit.after.median_px <= 1.0, fit
    assert fit.before.median_px > fit.after.median_px and fit.moved_px > 4
    assert _landing_apart_px(scene, fit.T_cam_sensor) < 1.2
    assert "the fitted calibration fits" in fit.summary()


def test_a_camera_off_by_more_than_the_search_is_told_and_fitted_back(capture):
    # Turned 0.55 deg: 17 px off. Within the 8 px search the steps fit other edges best at
    # (1, 0), with a median of 1.4 px; the look beyond the search finds the right shift,
    # so the check reads it as off and the fit starts there.
    scene = capture[1]
    off = _moved(scene, (0.0, 0.0, 0.0), 0.55)
    check = check_calibration(off)
    assert not check.consistent and check.better_beyond_px is not None, check
    assert abs(check.better_beyond_px[0] + 17) <= 1 and abs(check.better_beyond_px[1]) <= 1, check
    assert "by more than the search" in check.summary()
    fit = fit_calibration(off, search_px=8)
    assert fit.fits and _landing_apart_px(scene, fit.T_cam_sensor) < 1.2, fit


@pytest.mark.parametrize("turn_deg, shift_px", [(2.0, -62), (6.0, -186)])
def test_a_camera_turned_far_is_told_and_fitted_back(capture, turn_deg, shift_px):
    # 62 and 186 px off, far beyond the 8 px search (and the 48 px of the look at full
    # resolution): the coarse look over half the image names the shift within 2 px (the shift
    # is not the same over the whole image), and the fit starts there.
    scene = capture[1]
    off = _moved(scene, (0.0, 0.0, 0.0), turn_deg)
    check = check_calibration(off)
    assert not check.consistent and check.better_beyond_px is not None, check
    # (A turn is not quite a shift in the image: a touch of roll and scaling may go with it.)
    assert abs(check.better_beyond_px[0] - shift_px) <= 2 and abs(check.better_beyond_px[1]) <= 1, check
    assert abs(check.better_roll_deg) <= 0.25 and abs(check.better_scale - 1) <= 0.01, check
    fit = fit_calibration(off)
    assert fit.fits and _landing_apart_px(scene, fit.T_cam_sensor) < 1.2, fit


def test_a_camera_rolled_about_its_axis_is_told_and_fitted_back(capture):
    # Rolled 1 deg: the image turns about its centre (its corners 14 px), no shift fits, and the
    # steps' median is 2 px at (0, 0): without the rolled look it read as fitting. Turned 2 deg
    # and rolled 3 as well: both found together.
    scene = capture[1]
    off = _moved(scene, (0.0, 0.0, 0.0), 0.0, 1.0)
    check = check_calibration(off)
    assert not check.consistent and check.better_beyond_px is not None and abs(check.better_roll_deg + 1.0) <= 0.25, check
    assert "turn of -1" in check.summary()
    fit = fit_calibration(off)
    assert fit.fits and _landing_apart_px(scene, fit.T_cam_sensor) < 1.2, fit
    both = fit_calibration(_moved(scene, (0.0, 0.0, 0.0), 2.0, 3.0))
    assert abs(both.before.better_roll_deg + 3.0) <= 0.5 and both.fits, both
    assert _landing_apart_px(scene, both.T_cam_sensor) < 1.2


@pytest.mark.parametrize("dz_mm", [10.0, -10.0])
def test_a_camera_moved_along_its_axis_is_told_and_fitted_back(capture, dz_mm):
    # 10 mm at a metre scales the image about its centre by about 1 % (its corners 8 px; no
    # shift fits, the steps' median 2-3 px at (0, 0)): read as a scaling, fitted back.
    scene = capture[1]
    off = _moved(scene, (0.0, 0.0, dz_mm))
    check = check_calibration(off)
    assert not check.consistent and check.better_beyond_px is not None and 0.005 <= abs(check.better_scale - 1) <= 0.02, check
    assert "a scaling by" in check.summary()
    fit = fit_calibration(off)
    assert fit.fits and _landing_apart_px(scene, fit.T_cam_sensor) < 1.2, fit
    assert "focal length" in fit.summary()


def test_a_focal_length_off_reads_as_a_scaling_and_the_fit_says_it_cannot_tell(capture):
    # K's focal length 2 % short scales the image as a camera moved along its axis does: the
    # fit of T_cam_sensor lands the steps, and says that K may be what is off.
    scene = capture[1]
    K = scene.K.copy()
    K[0, 0] *= 0.98
    K[1, 1] *= 0.98
    short = replace(scene, K=K)
    check = check_calibration(short)
    assert not check.consistent and abs(check.better_scale - 1 / 0.98) <= 0.01, check
    assert "K's focal length is off" in fit_calibration(short).summary()


def test_a_camera_beyond_the_checks_reach_is_off_and_not_fitted(capture):
    # Rolled 8 deg, beyond the 4 deg (and the 4.5 searched around) the check turns the image:
    # it reads as off all the same, and the fit, caught on other edges or at the limit, is not
    # called one.
    scene = capture[1]
    off = _moved(scene, (0.0, 0.0, 0.0), 0.0, 8.0)
    assert not check_calibration(off).consistent
    fit = fit_calibration(off, search_px=8)
    assert not fit.fits, fit
    assert _landing_apart_px(scene, fit.T_cam_sensor) > 5
    with pytest.raises(InvalidInputError, match="rounds"):
        fit_calibration(scene, rounds=0)


def test_what_cannot_be_checked_is_refused(capture):
    files, scene = capture
    with pytest.raises(InvalidInputError, match="registered"):
        check_calibration(replace(scene, image=np.zeros(scene.cloud.shape[:2], np.uint8), K=np.array([[500.0, 0, 320], [0, 500, 256], [0, 0, 1]]), dist=np.zeros(5), T_cam_sensor=np.eye(4)))
    with pytest.raises(InvalidInputError, match="no edge"):
        check_calibration(replace(scene, image=np.full_like(scene.image, 90)))
    with pytest.raises(InvalidInputError, match="search_px"):
        check_calibration(scene, search_px=0)
    with pytest.raises(InvalidInputError, match="`edges`"):
        check_calibration(scene, lambda gray: np.ones((3, 3), bool))
    # An edge map that marks everything, or is no edge map, read as "fits" for any calibration.
    with pytest.raises(InvalidInputError, match=r"`edges` marks 100% of the image"):
        check_calibration(_moved(scene, (30.0, 0.0, 0.0)), lambda gray: np.ones(gray.shape, bool))
    for not_edges in (np.full, np.nan), (np.full, 0.5), (np.full, 7):
        with pytest.raises(InvalidInputError, match="is not an edge map"):
            fit_calibration(scene, lambda gray, f=not_edges: f[0](gray.shape, f[1]))
    assert check_calibration(scene, lambda gray: cv2.Canny(gray, 50, 100)).consistent  # 0 / 255, as OpenCV gives
    with pytest.raises(InvalidInputError, match="land in the image"):
        check_calibration(_moved(scene, (5000.0, 0.0, 0.0)))
    # A flat cloud: no steps to check with, said as such (for the fit too).
    flat = scene.cloud.copy()
    flat[..., 2] = np.float32(1000.0)
    with pytest.raises(InvalidInputError, match="depth steps of more than `jump_fraction`"):
        fit_calibration(replace(scene, cloud=flat))


def test_the_command_says_so_in_its_exit_status(capture, tmp_path, capsys):
    files, scene = capture
    args = ["check-calibration", "--image", str(files["image_A.png"]), "--cloud", str(files["cloud.npy"]), "--camera", str(files["camera.json"])]
    assert main(args) == 0 and "fits" in capsys.readouterr().out
    camera = json.loads(files["camera.json"].read_text())
    camera["T_cam_sensor"][0][3] += 3.0
    off = tmp_path / "off.json"
    off.write_text(json.dumps(camera))
    assert main(args[:-1] + [str(off)]) == 1 and "looks off" in capsys.readouterr().out
    # Light D: fixed Canny finds nothing to compare with (exit 2); DLED does.
    dark = ["--image", str(files["image_D.png"])] + args[3:]
    assert main(["check-calibration"] + dark) == 2 and "no edge" in capsys.readouterr().err
    assert main(["check-calibration"] + dark + ["--edges", "dled"]) == 0


def test_the_command_writes_the_fitted_camera_file(capture, tmp_path, capsys):
    files, scene = capture
    camera = json.loads(files["camera.json"].read_text())
    camera["T_cam_sensor"][0][3] += 3.0
    off = tmp_path / "off.json"
    off.write_text(json.dumps(camera))
    args = ["check-calibration", "--image", str(files["image_A.png"]), "--cloud", str(files["cloud.npy"]), "--camera", str(off)]
    fitted = tmp_path / "fitted.json"
    assert main(args + ["--fit", str(fitted)]) == 0
    assert "the fitted calibration fits" in capsys.readouterr().out
    written = json.loads(fitted.read_text())
    assert {k: v for k, v in written.items() if k != "T_cam_sensor"} == {k: v for k, v in camera.items() if k != "T_cam_sensor"}
    assert _landing_apart_px(scene, np.array(written["T_cam_sensor"])) < 1.2
    assert main(args[:-1] + [str(fitted)]) == 0 and "the calibration fits" in capsys.readouterr().out
    # A fit that is not one writes nothing (a camera rolled 8 deg, beyond the check's turns).
    camera["T_cam_sensor"] = _moved(scene, (0.0, 0.0, 0.0), 0.0, 8.0).T_cam_sensor.tolist()
    off.write_text(json.dumps(camera))
    never = tmp_path / "never.json"
    assert main(args + ["--fit", str(never), "--search", "8"]) == 1 and not never.exists()
    assert main(args + ["--fit", str(tmp_path / "no" / "such" / "dir.json")]) == 2 and "`--fit`" in capsys.readouterr().err
    assert main(args + ["--fit", str(tmp_path)]) == 2 and "`--fit`" in capsys.readouterr().err
