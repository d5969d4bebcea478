"""`ppf-meam evaluate`: the estimator on simulated bins, scored, tabled and drawn."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from ppf_meam import InvalidInputError
from ppf_meam.cli import main
from ppf_meam.estimator import CannyEdges, PoseEstimator, RegionOfInterest, Scene
from ppf_meam.evaluate import RANK_COLOURS_BGR, draw_overlay, evaluate_dataset, write_report
from ppf_meam.evaluation import score_poses
from ppf_meam.meam import build_meam_model
from ppf_meam.parts import builtin_part
from ppf_meam.simulation.dataset import SimDataset, simulate_dataset


@pytest.fixture(scope="module")
def bin_dataset(tmp_path_factory):
    part = builtin_part("l_bracket")
    root = tmp_path_factory.mktemp("bins")
    ds = simulate_dataset(part, root, part_name="l_bracket", scenes=2, parts_per_scene=8, lights=("A", "D"), seed=3, num_threads=2, progress=False)
    return ds, build_meam_model(part, num_threads=2)


def test_top_poses_in_a_simulated_bin_are_mostly_right(bin_dataset):
    ds, model = bin_dataset
    rec = ds[0]
    assert rec.roi is not None
    scene = Scene(rec.images["A"], rec.cloud, rec.camera_K, rec.camera_dist, rec.T_cam_sensor, roi=rec.roi)
    est = PoseEstimator(model, surface=ds.part_mesh(), num_threads=2).estimate(scene)
    assert 1 <= len(est) <= 5
    pts = ds.part_mesh().sample(1000, seed=0)
    s = score_poses(est.poses_sensor, rec.T_sensor_model, pts, model.diameter, visibility=rec.visib_sensor)
    # The best pose must be a true positive and most of the five must be.
    assert s.matched[0] >= 0 and s.true_positives >= 3, s
    scores = [d.score for d in est.match.detections]
    assert scores == sorted(scores, reverse=True) and all(0 <= x <= 1 for x in scores)
    assert np.allclose(est.poses_camera[0], rec.T_cam_sensor @ est.poses_sensor[0])
    assert {"surface.normals", "surface.voting", "surface.refine"} <= set(est.timings_ms)


def test_roi_outside_the_cloud_gives_an_empty_result(bin_dataset):
    ds, model = bin_dataset
    rec = ds[0]
    far = np.eye(4)
    far[2, 3] = -5000.0  # behind the sensor
    scene = Scene(rec.images["A"], rec.cloud, rec.camera_K, rec.camera_dist, rec.T_cam_sensor, roi=RegionOfInterest(far, [10.0, 10.0, 10.0]))
    est = PoseEstimator(model, num_threads=2).estimate(scene)
    assert len(est) == 0 and est.poses_sensor.shape == (0, 4, 4)
    with pytest.raises(InvalidInputError, match="half_extents"):
        RegionOfInterest(np.eye(4), [1.0, -1.0, 1.0])
    with pytest.raises(InvalidInputError, match="roi"):
        Scene(rec.images["A"], rec.cloud, rec.camera_K, rec.camera_dist, rec.T_cam_sensor, roi=(0, 0))


def test_evaluation_report_tables_and_pictures(bin_dataset, tmp_path):
    ds, model = bin_dataset
    rep = evaluate_dataset(ds, model, detectors={"canny": CannyEdges()}, top_k=3, overlay_dir=tmp_path / "ov", num_threads=2, progress=False)
    assert {(r.light, r.scene) for r in rep.results} == {("A", 0), ("A", 1), ("D", 0), ("D", 1)}
    cells = {c.light: c for c in rep.cells()}
    a = cells["A"]
    assert a.outputs <= 2 * 3 and a.true_positives == sum(r.true_positives for r in rep.results if r.light == "A")
    assert a.success_rate > 0.5, rep.to_markdown()
    # A pose right under MSSD is right under "MSSD or VSD"; each pose has at most one instance.
    for r in rep.results:
        assert r.vsd_true_positives >= r.true_positives and len(r.vsd_matched) == r.outputs
        assert len({m for m in r.vsd_matched if m >= 0}) == r.vsd_true_positives
    assert "with VSD" in rep.to_markdown()
    # Each right pose carries how far it is from its instance; the cell's medians are theirs.
    for r in rep.results:
        assert len(r.pose_errors) == r.outputs and [e is not None for e in r.pose_errors] == [m >= 0 for m in r.matched]
    right = np.array([e for r in rep.results if r.light == "A" for e in r.pose_errors if e is not None])
    assert np.all(right[:, 0] < 0.1) and np.all(right[:, 1] < 30) and np.all(right[:, 2] < 0.1)
    assert a.median_right_mssd == pytest.approx(np.median(right[:, 0])) and a.median_right_rotation_deg == pytest.approx(np.median(right[:, 1]))
    assert f"right poses {a.median_right_rotation_deg:.1f} deg" in rep.to_markdown()
    # Under the darkest light the fixed Canny thresholds see (almost) nothing: fewer right poses.
    assert cells["D"].true_positives < a.true_positives
    paths = write_report([rep], tmp_path / "out")
    data = json.loads(paths["json"].read_text())
    assert data[0]["part"] == "l_bracket" and len(data[0]["scenes"]) == 4
    md = paths["markdown"].read_text()
    assert "| canny |" in md and "light A" in md and "light D" in md
    assert cv2.imread(str(paths["plot"])) is not None
    ov = cv2.imread(str(tmp_path / "ov" / "canny_A_000000.png"))
    assert ov.shape == (*ds[0].images["A"].shape, 3)
    # The best pose is drawn in red: pure red pixels exist only where a contour was drawn.
    red = np.all(ov == RANK_COLOURS_BGR[0], axis=2)
    assert red.sum() > 100


def test_a_cell_with_no_pose_output_has_no_success_rate(bin_dataset):
    from dataclasses import replace

    ds, model = bin_dataset
    rep = evaluate_dataset(ds, model, detectors={"canny": CannyEdges()}, lights=["A"], scenes=range(1), top_k=3, num_threads=2, progress=False)
    none = replace(rep, results=tuple(replace(r, light="dark", true_positives=0, outputs=0, vsd_true_positives=0, matched=(), vsd_matched=(),
                                              scores=(), turn_margins=(), turn_confidences=(), pose_errors=()) for r in rep.results))
    both = replace(rep, results=rep.results + none.results)
    cells = {c["light"]: c for c in both.to_json()["cells"]}
    assert cells["dark"]["success_rate"] is None and cells["dark"]["vsd_success_rate"] is None and cells["A"]["success_rate"] > 0
    dark_cell = both.to_markdown().splitlines()[-1].split("|")[-2]
    assert dark_cell.strip().startswith("no pose output (0/0)") and "%," not in dark_cell.split("recall")[0]


def test_overlay_draws_each_rank_in_its_colour(bin_dataset):
    ds, _ = bin_dataset
    rec = ds[0]
    img = np.zeros_like(rec.images["A"])
    out = draw_overlay(img, ds.part_mesh(), rec.T_cam_model[:5], rec.camera_K, rec.camera_dist)
    for colour in RANK_COLOURS_BGR[: min(5, len(rec.T_cam_model))]:
        assert np.all(out == colour, axis=2).sum() > 50, colour


def test_cli_evaluate_writes_results(bin_dataset, tmp_path, capsys):
    ds, model = bin_dataset
    model_file = tmp_path / "m.ppfm"
    model.save(model_file)
    assert main(["evaluate", str(ds.root), "--model", str(model_file), "--lights", "A", "--scenes", "1", "--top", "2", "--out", str(tmp_path / "r"), "--threads", "2"]) == 0
    out = capsys.readouterr().out
    assert "light A" in out and (tmp_path / "r" / "results.md").is_file()
    assert "symmetries: 0 discrete, 0 continuous (built-in)" in out
    with pytest.raises(SystemExit):
        main(["evaluate", str(ds.root), "--edges", "sobel", "--out", str(tmp_path / "r2")])
    # Second-stage settings reach the estimator: without focused voting its stages take no time.
    common = ["--model", str(model_file), "--lights", "A", "--scenes", "1", "--top", "2", "--threads", "2"]
    assert main(["evaluate", str(ds.root), *common, "--surface", "focus_factor=0,coarse_icp_points=250", "--out", str(tmp_path / "r3")]) == 0
    timings = [json.loads((tmp_path / d / "results.json").read_text())[0]["scenes"][0]["timings_ms"] for d in ("r", "r3")]
    assert "surface.focus_voting" in timings[0] and "surface.focus_voting" not in timings[1]
    # "--surface off": the first stage alone, no second stage's timings at all.
    assert main(["evaluate", str(ds.root), *common, "--surface", "off", "--out", str(tmp_path / "r5")]) == 0
    first_only = json.loads((tmp_path / "r5" / "results.json").read_text())[0]["scenes"][0]["timings_ms"]
    assert "match.voting" in first_only and not any(k.startswith("surface.") for k in first_only)
    capsys.readouterr()
    for flag, setting, named in (("--surface", "focus_factor=many", "focus_factor"), ("--match", "refine=maybe", "refine")):
        with pytest.raises(SystemExit):
            main(["evaluate", str(ds.root), *common, flag, setting, "--out", str(tmp_path / "r4")])
        err = capsys.readouterr().err
        assert flag in err and named in err and "Traceback" not in err


def test_missing_light_is_a_clear_error(bin_dataset):
    ds, model = bin_dataset
    with pytest.raises(InvalidInputError, match="no image for"):
        evaluate_dataset(ds, model, detectors={"canny": CannyEdges()}, lights=["B"], progress=False)
    with pytest.raises(InvalidInputError, match="detectors"):
        evaluate_dataset(ds, model, detectors={}, progress=False)
    with pytest.raises(InvalidInputError, match="top_k"):
        evaluate_dataset(ds, model, detectors={"canny": CannyEdges()}, top_k=0, progress=False)
    other = build_meam_model(builtin_part("pipe_tee"), num_threads=2, progress=False)
    with pytest.raises(InvalidInputError, match="does not fit the dataset's part"):
        evaluate_dataset(ds, other, detectors={"canny": CannyEdges()}, progress=False)
    assert isinstance(SimDataset(ds.root), SimDataset)


def test_bin_demo_writes_its_table_and_overlays(tmp_path):
    from ppf_meam.demo import run_bin_demo

    lines: list[str] = []
    rep = run_bin_demo(str(tmp_path), scenes=1, parts_per_scene=4, lights=("A",), num_threads=2, report=lines.append)
    assert {r.detector for r in rep.results} == {"DLED PPF-MEAM", "PPF-MEAM (Canny)"}
    assert (tmp_path / "results.md").is_file() and len(list((tmp_path / "overlays").glob("*.png"))) == 2
    assert any("light A" in x for x in lines)
    # The brightness is measured all the same: the second stage weighs it (contrast_below).
    assert not any(r.cloud_edges_added for r in rep.results) and all(r.brightness is not None and r.brightness >= 0.3 for r in rep.results)


def test_bin_demo_can_add_the_clouds_edges(tmp_path):
    # Under light D fixed Canny finds no edge; with the cloud's edges its row still has poses.
    from ppf_meam.demo import run_bin_demo

    rep = run_bin_demo(str(tmp_path), part="drilled_block", scenes=1, parts_per_scene=4, lights=("D",), num_threads=2, cloud_edges=True, report=lambda _: None)
    canny = [r for r in rep.results if r.detector == "PPF-MEAM (Canny) + cloud edges"]
    assert {r.detector for r in rep.results} == {"DLED PPF-MEAM + cloud edges", "PPF-MEAM (Canny) + cloud edges"}
    assert len(canny) == 1 and canny[0].outputs > 0
    # Each scene's record says they were added, and how dark the image was that decided it.
    assert all(r.cloud_edges_added and 0 < r.brightness < 0.3 for r in rep.results)
    saved = json.loads((tmp_path / "results.json").read_text())[0]["scenes"]
    assert [(x["cloud_edges_added"], x["brightness"]) for x in saved] == [(r.cloud_edges_added, r.brightness) for r in rep.results]
