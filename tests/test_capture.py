"""A captured scene from files (camera file, image, cloud) and `ppf-meam estimate` on it."""

from __future__ import annotations

import json
from dataclasses import replace

import cv2
import numpy as np
import pytest

from ppf_meam import InvalidInputError
from ppf_meam.capture import load_capture, read_camera_file, read_cloud, read_image
from ppf_meam.cli import main
from ppf_meam.estimator import EstimatorConfig, PoseEstimator
from ppf_meam.evaluate import RANK_COLOURS_BGR
from ppf_meam.evaluation import score_poses
from ppf_meam.meam import build_meam_model
from ppf_meam.parts import builtin_part
from ppf_meam.simulation.dataset import simulate_dataset


@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    """One simulated bin of L brackets, its files as a plant would hand them over, and a model file."""
    part = builtin_part("l_bracket")
    root = tmp_path_factory.mktemp("capture")
    ds = simulate_dataset(part, root / "bins", part_name="l_bracket", scenes=1, parts_per_scene=8, lights=("A",), seed=5, num_threads=2, progress=False)
    model = build_meam_model(part, num_threads=2, progress=False)
    model.save(root / "part.ppfm")
    folder = ds[0].path
    return ds, model, {"image": folder / "image_A.png", "cloud": folder / "cloud.npy", "camera": folder / "camera.json", "model": root / "part.ppfm"}


def test_a_capture_loads_as_the_scene_the_dataset_gives(capture):
    ds, _, files = capture
    scene, expected = load_capture(files["image"], files["cloud"], files["camera"]), ds[0].scene("A")
    for name in ("image", "cloud", "K", "dist", "T_cam_sensor"):
        np.testing.assert_array_equal(getattr(scene, name), getattr(expected, name), err_msg=name)
    assert scene.units == "mm" and scene.roi is not None
    np.testing.assert_array_equal(scene.roi.half_extents, expected.roi.half_extents)


def test_cli_estimate_writes_right_poses_and_their_overlay(capture, tmp_path, capsys):
    ds, model, files = capture
    out, overlay = tmp_path / "poses.json", tmp_path / "overlay.png"
    args = ["estimate", "--part", "l_bracket", "--model", str(files["model"]), "--image", str(files["image"]), "--cloud", str(files["cloud"]),
            "--camera", str(files["camera"]), "--edges", "canny", "--top", "3", "--threads", "2", "--out", str(out), "--overlay", str(overlay)]
    assert main(args) == 0
    printed = capsys.readouterr().out
    assert printed.startswith("1: score ") and "mm in the sensor frame" in printed
    written = json.loads(out.read_text())
    assert written["part"] == "l_bracket" and written["units"] == "mm" and 1 <= len(written["poses"]) <= 3
    assert [p["rank"] for p in written["poses"]] == list(range(1, len(written["poses"]) + 1))
    rec = ds[0]
    poses = np.array([p["T_sensor_model"] for p in written["poses"]])
    s = score_poses(poses, rec.T_sensor_model, ds.part_mesh().sample(1000, seed=0), model.diameter, visibility=rec.visib_sensor)
    assert s.matched[0] >= 0 and s.true_positives >= 2, s
    # The camera poses are the sensor poses moved by the calibration.
    np.testing.assert_allclose(np.array([p["T_cam_model"] for p in written["poses"]]), rec.T_cam_sensor @ poses, atol=1e-6)
    # The same as the API gives for the same scene and settings.
    config = EstimatorConfig()
    config = replace(config, match=replace(config.match, max_results=3))
    api = PoseEstimator(model, surface=ds.part_mesh(), config=config, num_threads=2).estimate(rec.scene("A"))
    np.testing.assert_allclose(poses, api.poses_sensor, atol=1e-9)
    drawn = cv2.imread(str(overlay))
    assert drawn.shape[:2] == rec.images["A"].shape[:2] and np.all(drawn == RANK_COLOURS_BGR[0], axis=2).sum() > 50


def test_bad_capture_files_are_refused_with_the_file_and_entry(capture, tmp_path):
    _, _, files = capture
    cam = json.loads(files["camera"].read_text())

    def camera_file(content) -> str:
        p = tmp_path / "camera.json"
        p.write_text(content if isinstance(content, str) else json.dumps(content))
        return str(p)

    cases = [
        ("{not json", "not valid JSON"),
        ([1, 2], "a JSON list"),
        ({"T_cam_sensor": cam["T_cam_sensor"]}, 'needs a "camera" object with "K"'),
        ({**cam, "camera": {**cam["camera"], "K": [[1, 0], [0, 1]]}}, '"camera.K" must be 3 x 3'),
        ({**cam, "camera": {**cam["camera"], "K": np.array(cam["camera"]["K"]).T.tolist()}}, r'camera file .*: `"camera.K"` must be calibrated intrinsics .* \(transposed\?\)'),
        ({**cam, "camera": {**cam["camera"], "dist": [0.1, "x", 0, 0, 0]}}, '"camera.dist" must be 5'),
        ({**cam, "T_cam_sensor": [[1, 0, 0, 0]] * 4}, "rigid transform: its last row"),
        ({**cam, "T_cam_sensor": [[-1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]}, "reflection"),
        ({**cam, "T_cam_sensor": [[1, 0.05, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]}, "off orthonormal"),
        ({**cam, "units": 1000}, r'camera file .*: `"units" \(the cloud\'s length unit\)` must be a length unit'),
        ({**cam, "units": "millimetres"}, r"must be a length unit, one of \[.*\] \(any case\), got 'millimetres'"),
        ({**cam, "camera": {**cam["camera"], "width": 640}}, r"image .* is 1280 x 1024 px, the camera file .* says 640 x 1024"),
        ({**cam, "camera": {**cam["camera"], "height": 1024.5}}, '"camera.height" must both be positive whole numbers'),
        ({**cam, "roi": {"half_extents": [1, 2, 3]}}, '"roi" needs'),
        ({**cam, "roi": {**cam["roi"], "half_extents": [10, -5, 3]}}, "roi: `half_extents`"),
        # An integer of hundreds of digits (no float holds it).
        ({**cam, "camera": {**cam["camera"], "K": [[10**400, 0, 640], [0, 1000, 512], [0, 0, 1]]}}, '"camera.K" must be 3 x 3 finite numbers'),
        ({**cam, "camera": {**cam["camera"], "width": 10**400}}, '"camera.width" and "camera.height" must both be positive whole numbers'),
    ]
    for content, message in cases:
        with pytest.raises(InvalidInputError, match=message):
            load_capture(files["image"], files["cloud"], camera_file(content))
    # Named once, with the entry.
    with pytest.raises(InvalidInputError) as refused:
        load_capture(files["image"], files["cloud"], camera_file({**cam, "roi": {**cam["roi"], "half_extents": [1, 2]}}))
    assert str(refused.value).count("camera file") == 1 and '"roi.half_extents"' in str(refused.value)
    # The size as other writers put it (a float, a string) or left null.
    for width, height in ((1280.0, "1024"), (None, None)):
        load_capture(files["image"], files["cloud"], camera_file({**cam, "camera": {**cam["camera"], "width": width, "height": height}}))
    # A unit written as people write it is the model's.
    assert load_capture(files["image"], files["cloud"], camera_file({**cam, "units": " MM"})).units == "mm"
    with pytest.raises(InvalidInputError, match="cannot be read"):
        read_camera_file(tmp_path / "absent.json")
    # A calibration written with 4 decimals is taken, its rotation made exact.
    c, s_ = 0.998, 0.0599
    rounded = read_camera_file(camera_file({**cam, "T_cam_sensor": [[c, 0, s_, -59.9], [0, 1, 0, 0], [-s_, 0, c, 3.59], [0, 0, 0, 1]]}))
    R = rounded.T_cam_sensor[:3, :3]
    assert np.allclose(R.T @ R, np.eye(3), atol=1e-12) and np.allclose(R, [[c, 0, s_], [0, 1, 0], [-s_, 0, c]], atol=1e-3)
    assert rounded.T_cam_sensor[0, 3] == -59.9
    (tmp_path / "noise.png").write_bytes(b"\x89PNG but not really")
    with pytest.raises(InvalidInputError, match="not an image OpenCV can read"):
        read_image(tmp_path / "noise.png")
    with pytest.raises(InvalidInputError, match=r"absent.png: cannot be read \(No such file"):
        read_image(tmp_path / "absent.png")
    # A JPEG cut short decodes with its missing rows grey: refused; a whole one (a camera's
    # trailer after it too) reads.
    ok, jpeg = cv2.imencode(".jpg", (np.random.default_rng(0).random((64, 80)) * 255).astype(np.uint8))
    (tmp_path / "whole.jpg").write_bytes(jpeg.tobytes() + b"\0" * 16)
    assert read_image(tmp_path / "whole.jpg").shape == (64, 80)
    (tmp_path / "cut.jpg").write_bytes(jpeg.tobytes()[: len(jpeg) * 3 // 4])
    assert cv2.imread(str(tmp_path / "cut.jpg")) is not None  # what OpenCV alone would take
    with pytest.raises(InvalidInputError, match=r"cut.jpg: a JPEG cut short"):
        read_image(tmp_path / "cut.jpg")
    np.savez(tmp_path / "cloud.npz", cloud=np.zeros((4, 4, 3), np.float32))
    with pytest.raises(InvalidInputError, match="npz archive"):
        read_cloud(tmp_path / "cloud.npz")
    (tmp_path / "cloud.npy").write_text("x, y, z\n")
    with pytest.raises(InvalidInputError, match="not a NumPy .npy file"):
        read_cloud(tmp_path / "cloud.npy")
    (tmp_path / "cloud.ply").write_text("ply\nformat ascii 1.0\nelement vertex 0\nend_header\n")
    with pytest.raises(InvalidInputError, match=r"a PLY file; give the organized \(H, W, 3\) cloud as a .npy"):
        read_cloud(tmp_path / "cloud.ply")
    np.save(tmp_path / "cut.npy", np.zeros((8, 8, 3), np.float32))
    (tmp_path / "cut.npy").write_bytes((tmp_path / "cut.npy").read_bytes()[:-40])
    with pytest.raises(InvalidInputError, match="cut.npy"):
        read_cloud(tmp_path / "cut.npy")
    # A damaged header declaring 2 TB of floats.
    header = np.lib.format.header_data_from_array_1_0(np.zeros((8, 8, 3), np.float32))
    with open(tmp_path / "huge.npy", "wb") as f:
        np.lib.format.write_array_header_1_0(f, {**header, "shape": (999999, 99999, 3)})
        f.write(bytes(64))
    with pytest.raises(InvalidInputError, match=r"huge.npy: (its header declares an array too large to load|not a NumPy .npy array)"):
        read_cloud(tmp_path / "huge.npy")
    cv2.imwrite(str(tmp_path / "deep.png"), np.full((8, 8), 4000, np.uint16))
    with pytest.raises(InvalidInputError, match=r"deep.png: uint16 pixels; give an 8-bit image"):
        read_image(tmp_path / "deep.png")
    np.save(tmp_path / "flat.npy", np.zeros((100, 3), np.float32))
    with pytest.raises(InvalidInputError, match="organized"):
        load_capture(files["image"], tmp_path / "flat.npy", files["camera"])


def test_a_camera_file_without_extrinsics_means_a_registered_cloud(capture, tmp_path):
    _, _, files = capture
    (tmp_path / "camera.json").write_text(json.dumps({"camera": {"K": [[500, 0, 32], [0, 500, 24], [0, 0, 1]]}}))
    img = np.full((48, 64), 128, np.uint8)
    cloud = np.full((48, 64, 3), np.nan, np.float32)
    cloud[10:20, 10:20] = [0.0, 0.0, 500.0]
    cv2.imwrite(str(tmp_path / "image.png"), img)
    np.save(tmp_path / "cloud.npy", cloud)
    scene = load_capture(tmp_path / "image.png", tmp_path / "cloud.npy", tmp_path / "camera.json")
    assert scene.registered and scene.units == "mm" and scene.roi is None


def test_cli_estimate_reports_bad_input_in_one_line(capture, tmp_path, capsys):
    _, _, files = capture
    base = ["estimate", "--part", "l_bracket", "--image", str(files["image"]), "--cloud", str(files["cloud"]), "--camera", str(files["camera"]), "--threads", "2"]
    (tmp_path / "damaged.ppfm").write_bytes(files["model"].read_bytes()[:100])
    for extra, message in ((["--model", str(tmp_path / "damaged.ppfm")], "damaged.ppfm"), (["--model", str(files["model"]), "--cloud", str(tmp_path / "x.npy")], "x.npy"),
                           (["--model", str(tmp_path / "absent.ppfm")], "absent.ppfm"),
                           (["--model", str(files["model"]), "--out", str(tmp_path / "no-such-folder" / "poses.json")], "no-such-folder")):
        assert main(base + extra) == 2
        err = capsys.readouterr().err
        assert err.startswith("ppf-meam estimate: ") and message in err and "Traceback" not in err
    # Outputs onto the inputs (the camera file was replaced by the poses) or onto each other;
    # a pipe as an input (the read blocked for ever).
    import os

    camera_bytes = files["camera"].read_bytes()
    os.mkfifo(tmp_path / "pipe")
    for extra, message in ((["--out", str(files["camera"])], "`--out`: " + str(files["camera"]) + " is the `--camera` file"),
                           (["--overlay", str(files["model"])], "is the `--model` file"),
                           (["--out", str(tmp_path / "same"), "--overlay", str(tmp_path / "same")], "`--overlay`: " + str(tmp_path / "same") + " is the `--out` file"),
                           (["--image", str(tmp_path / "pipe")], "is not a regular file (a pipe or device, whose read may block)")):
        assert main(base + ["--model", str(files["model"]), *extra]) == 2
        err = capsys.readouterr().err
        assert err.startswith("ppf-meam estimate: ") and message in err and "Traceback" not in err, err
    assert files["camera"].read_bytes() == camera_bytes and not (tmp_path / "same").exists()
    for read in (read_image, read_cloud, read_camera_file):
        with pytest.raises(InvalidInputError, match="not a regular file"):
            read(tmp_path / "pipe")
    with pytest.raises(SystemExit):
        main(base + ["--top", "0"])
    assert "--top" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["estimate", "--part", str(tmp_path / "absent.stl"), "--units", "mm", *base[3:]])
    err = capsys.readouterr().err
    assert "--part" in err and "absent.stl" in err and "Traceback" not in err


def test_cli_commands_refuse_bad_input_in_one_line_before_their_work(capture, tmp_path, capsys, monkeypatch):
    import ppf_meam.meam

    _, _, files = capture

    def no_build(*args, **kwargs):
        raise AssertionError("the model was built before the bad argument was refused")

    monkeypatch.setattr(ppf_meam.meam, "build_meam_model", no_build)
    (tmp_path / "a_file").write_text("x")
    ds_root = str(files["image"].parents[2])
    for args, message in (
        (["build", "--part", "l_bracket", "--out", str(tmp_path / "no-such-folder" / "part.ppfm")], "`--out`: "),
        (["build", "--part", "l_bracket", "--out", str(tmp_path)], "must be a file in an existing folder"),
        (["evaluate", str(tmp_path), "--out", str(tmp_path / "e")], "DATASET " + str(tmp_path)),
        (["simulate", "--part", "l_bracket", "--out", str(tmp_path / "a_file" / "sim")], "`--out`: cannot make the folder"),
        (["evaluate", ds_root, "--model", str(tmp_path / "absent.ppfm"), "--out", str(tmp_path / "e")], "`--model`: no model file"),
        (["evaluate", ds_root, "--model", str(files["model"]), "--out", str(tmp_path / "a_file" / "e")], "`--out`: cannot make the folder"),
        (["check-calibration", "--image", str(files["image"]), "--cloud", str(files["cloud"]), "--camera", str(tmp_path / "absent.json")], "absent.json"),
    ):
        assert main(args) == 2, args
        err = capsys.readouterr().err
        assert err.startswith(f"ppf-meam {args[0]}: ") and message in err and "Traceback" not in err, err
    for args, flag in ((["build", "--part", "l_bracket", "--out", "x.ppfm", "--threads", "-1"], "--threads"),
                       (["evaluate", ds_root, "--out", "e", "--scenes", "0"], "--scenes"),
                       (["build", "--part", "l_bracket", "--out", "x.ppfm", "--views", "-2"], "--views"),
                       (["check-calibration", "--image", "a", "--cloud", "b", "--camera", "c", "--search", "100"], "--search"),
                       (["simulate", "--part", "l_bracket", "--out", "s", "--seed", "-1"], "--seed: must be at least 0"),
                       (["estimate", "--part", "l_bracket", "--image", "a", "--cloud", "b", "--camera", "c", "--top", str(10**11)], "--top: must be at least 1 and at most")):
        with pytest.raises(SystemExit):
            main(args)
        assert flag in capsys.readouterr().err


def test_cli_estimate_says_why_it_found_nothing_and_warns_without_a_roi(capture, tmp_path, capsys):
    _, _, files = capture
    cam = json.loads(files["camera"].read_text())
    far = json.loads(json.dumps(cam))
    far["roi"]["T_sensor_roi"][2][3] = -5000.0  # behind the sensor: holds no point
    (tmp_path / "far.json").write_text(json.dumps(far))
    base = ["estimate", "--part", "l_bracket", "--model", str(files["model"]), "--image", str(files["image"]), "--cloud", str(files["cloud"]),
            "--edges", "canny", "--threads", "2", "--out", str(tmp_path / "poses.json")]
    assert main(base + ["--camera", str(tmp_path / "far.json")]) == 0
    assert "no pose found: no cloud point lies in the region of interest" in capsys.readouterr().out
    assert json.loads((tmp_path / "poses.json").read_text())["empty_reason"].startswith("no cloud point lies in the region")
    # Without a roi: a warning naming the way out (the run itself goes on).
    del cam["roi"]
    (tmp_path / "no_roi.json").write_text(json.dumps(cam))
    assert main(base + ["--camera", str(tmp_path / "no_roi.json"), "--surface", "off", "--top", "1"]) == 0
    err = capsys.readouterr().err
    assert "has no roi" in err and "--background-planes 2" in err
    assert main(base + ["--camera", str(tmp_path / "no_roi.json"), "--surface", "off", "--top", "1", "--background-planes", "2"]) == 0
    assert "has no roi" not in capsys.readouterr().err


def test_a_model_of_another_part_is_refused_by_the_estimator(capture):
    _, model, _ = capture
    with pytest.raises(InvalidInputError, match="does not fit the `surface` mesh"):
        PoseEstimator(model, surface=builtin_part("pipe_tee"))


def test_an_image_saved_with_an_alpha_channel_is_read_as_its_colour(capture, tmp_path):
    _, _, files = capture
    gray = cv2.imread(str(files["image"]), cv2.IMREAD_UNCHANGED)
    bgra = cv2.cvtColor(cv2.cvtColor(gray, cv2.COLOR_GRAY2BGR), cv2.COLOR_BGR2BGRA)
    cv2.imwrite(str(tmp_path / "rgba.png"), bgra)
    image = read_image(tmp_path / "rgba.png")
    assert image.shape == (*gray.shape, 3)
    scene = load_capture(tmp_path / "rgba.png", files["cloud"], files["camera"])
    np.testing.assert_array_equal(scene.gray(), gray)
