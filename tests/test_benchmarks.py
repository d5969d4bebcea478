"""The benchmark scripts still run: each on the smallest input it takes (one tiny simulated bin,
one repeat). Their figures are not checked here; what breaks is a script left behind by a
change of the code it calls (diag_pose_failures.py once was, for a session)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from .conftest import REPO

BENCH = REPO / "benchmarks"


def run_bench(script: str, *args: str) -> str:
    out = subprocess.run([sys.executable, str(BENCH / script), *args], capture_output=True, text=True, timeout=600, cwd=REPO)
    assert out.returncode == 0, f"{script} failed:\n{out.stdout[-2000:]}\n{out.stderr[-4000:]}"
    return out.stdout


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("bins")


def test_paper_table_and_pose_diagnosis_run_on_one_bin(cache):
    out = run_bench(
        "bench_paper_table.py", "--scenes", "1", "--parts-per-scene", "4", "--lights", "A", "--parts", "l_bracket", "--seed", "7",
        "--surface", "nudge_deg=4.0", "--match", "max_entries_per_key=500", "--cache", str(cache), "--out", str(cache / "report"),
    )
    assert "| canny |" in out and "MEAM success" in out
    assert (cache / "l_bracket_1x4_seed7_A" / "dataset.json").is_file()
    out = run_bench("diag_pose_failures.py", str(cache / "l_bracket_1x4_seed7_A"), "--scenes", "1")
    assert "right candidates" in out
    # Every wrong pose's line carries its image score against the truth's.
    wrong = [line for line in out.splitlines() if line.strip().startswith("wrong:")]
    assert all("image edge score" in line for line in wrong)
    out = run_bench("diag_refine_drift.py", str(cache / "l_bracket_1x4_seed7_A"), "--scenes", "1", "--targets", "own", "--surface", "image_weight=1")
    assert "instances (canny, light A, targets own" in out and "image score median" in out


def test_paper_table_takes_a_mesh_file_for_a_part(cache, tmp_path):
    # A part given as a mesh file (mm), named by its stem; an unknown name is refused.
    from ppf_meam.parts import builtin_part

    mesh_file = tmp_path / "my_bracket.ply"
    builtin_part("l_bracket").export(mesh_file)
    out = run_bench(
        "bench_paper_table.py", "--scenes", "1", "--parts-per-scene", "3", "--lights", "A", "--parts", str(mesh_file), "--seed", "7",
        "--no-merged", "--cache", str(cache), "--out", str(cache / "mesh_report"),
    )
    assert "**my_bracket**" in out and (cache / "my_bracket_1x3_seed7_A" / "dataset.json").is_file()
    bad = subprocess.run([sys.executable, str(BENCH / "bench_paper_table.py"), "--parts", "no_such_part", "--cache", str(cache)], capture_output=True, text=True, timeout=120, cwd=REPO)
    assert bad.returncode != 0 and "no_such_part" in bad.stderr and "Traceback" not in bad.stderr
    # A part too big for the bin's pile is told so, with what to change.
    big = tmp_path / "big_bracket.ply"
    builtin_part("l_bracket").apply_scale(5.0).export(big)
    bad = subprocess.run(
        [sys.executable, str(BENCH / "bench_paper_table.py"), "--parts", str(big), "--scenes", "1", "--parts-per-scene", "12", "--lights", "A", "--seed", "7", "--cache", str(cache)],
        capture_output=True, text=True, timeout=300, cwd=REPO,
    )
    assert bad.returncode != 0 and "fewer --parts-per-scene" in bad.stderr and "Traceback" not in bad.stderr, bad.stderr[-2000:]


@pytest.mark.parametrize(("flag", "setting", "named"), [("--surface", "no_such_field=1", "no_such_field"), ("--match", "no_such_field=1", "no_such_field"), ("--surface", "focus_factor=-1", "focus_factor"), ("--surface", "coarse_icp_points=lots", "coarse_icp_points"), ("--surface", "coarse_icp_points=4", "coarse_icp_points")])
def test_paper_table_refuses_an_unknown_or_bad_setting(cache, flag, setting, named):
    out = subprocess.run(
        [sys.executable, str(BENCH / "bench_paper_table.py"), flag, setting, "--cache", str(cache)], capture_output=True, text=True, timeout=120, cwd=REPO
    )
    assert out.returncode != 0 and named in out.stderr and flag in out.stderr and "Traceback" not in out.stderr


def test_estimate_timing_runs_on_one_bin(cache):
    out = run_bench(
        "bench_estimate.py", "--parts", "l_bracket", "--scenes", "1", "--repeats", "1", "--bins", "1", "--cache", str(cache), "--surface", "focus_factor=0",
        "--against-surface", "focus_factor=2,coarse_icp_points=250",
    )
    header = next(line for line in out.splitlines() if line.startswith("| part |")).split("|")
    row = next(line for line in out.splitlines() if line.startswith("| l_bracket |")).split("|")
    # Focused voting off: its stages take no time.
    assert float(row[header.index(" surface.focus_voting ")]) == 0 and float(row[header.index(" surface.refine ")]) > 0
    assert float(row[header.index(" cpu ms ")]) > 0
    # The second setting (focused voting on) timed beside it, per scene (times not judged here).
    last = out.strip().splitlines()[-1].split("|")
    assert last[1].strip() == "l_bracket" and all(float(v) > 0 for v in last[2:5])


def test_same_poses_whatever_the_thread_count_and_a_setting_that_changes_them(cache, tmp_path):
    common = ("--parts", "l_bracket", "--scenes", "1", "--bins", "1", "--cache", str(cache))
    run_bench("bench_same_poses.py", "dump", str(tmp_path / "one.npz"), *common, "--threads", "1")
    run_bench("bench_same_poses.py", "dump", str(tmp_path / "two.npz"), *common, "--threads", "2")
    out = run_bench("bench_same_poses.py", "compare", str(tmp_path / "one.npz"), str(tmp_path / "two.npz"))
    assert "| l_bracket | 1 | 1 | 1 |" in out
    run_bench("bench_same_poses.py", "dump", str(tmp_path / "nofocus.npz"), *common, "--surface", "focus_factor=0")
    other = subprocess.run(
        [sys.executable, str(BENCH / "bench_same_poses.py"), "compare", str(tmp_path / "two.npz"), str(tmp_path / "nofocus.npz")],
        capture_output=True, text=True, timeout=120, cwd=REPO,
    )
    assert other.returncode == 1 and "| l_bracket | 1 | 0 |" in other.stdout and "first change at rank" in other.stdout
    assert "--surface focus_factor=0" in other.stdout
    # Dumps of other bins are refused, not compared.
    run_bench("bench_same_poses.py", "dump", str(tmp_path / "lightB.npz"), *common, "--light", "B")
    refused = subprocess.run(
        [sys.executable, str(BENCH / "bench_same_poses.py"), "compare", str(tmp_path / "two.npz"), str(tmp_path / "lightB.npz")],
        capture_output=True, text=True, timeout=120, cwd=REPO,
    )
    assert refused.returncode != 0 and "light" in refused.stderr and "Traceback" not in refused.stderr


def test_two_builds_are_timed_against_each_other(cache):
    # The package under test (where it is imported from: installed, or the checkout's python/
    # with its built core) against itself: a ratio near 1 is not checked (the machine's speed
    # drifts), only that both sides ran every scene and the table holds a ratio.
    import ppf_meam

    here = str(Path(ppf_meam.__file__).resolve().parent.parent)
    out = run_bench("bench_two_builds.py", here, here, "--parts", "l_bracket", "--scenes", "1", "--rounds", "1", "--bins", "1", "--cache", str(cache))
    row = next(line for line in out.splitlines() if line.startswith("| l_bracket |")).split("|")
    assert float(row[2]) > 0 and float(row[3]) > 0 and float(row[4]) > 0
    assert "over 1 scenes" in out
    bad = subprocess.run([sys.executable, str(BENCH / "bench_two_builds.py"), str(cache), here], capture_output=True, text=True, timeout=120, cwd=REPO)
    assert bad.returncode != 0 and "holds no ppf_meam package" in bad.stderr


def test_calibration_check_benchmark_runs_on_one_bin(cache):
    out = run_bench("bench_calibration.py", "--parts", "l_bracket", "--scenes", "1", "--bins", "1", "--cache", str(cache))
    assert "| l_bracket |" in out and "x +3 mm" in out and "fit_calibration" in out


def test_pose_accuracy_compares_a_setting_with_the_default(cache):
    out = run_bench("bench_pose_accuracy.py", "--parts", "l_bracket", "--scenes", "1", "--edges", "canny", "--cache", str(cache), "--surface", "polish_weight=0")
    default = next(line for line in out.splitlines() if " canny default: " in line)
    other = next(line for line in out.splitlines() if " canny polish_weight=0: " in line)
    # Polished by default, not with the setting.
    assert "polish 0 ms" in other and "polish 0 ms" not in default and " of 5 right" in default, out


def test_whole_dled_estimate_timing_counts_the_network(cache):
    out = run_bench(
        "bench_estimate.py", "--parts", "l_bracket", "--scenes", "1", "--repeats", "1", "--bins", "1", "--cache", str(cache), "--surface", "focus_factor=0",
        "--edges", "dled", "--whole",
    )
    assert "whole estimate (dled edges included)" in out
    header = next(line for line in out.splitlines() if line.startswith("| part |")).split("|")
    row = next(line for line in out.splitlines() if line.startswith("| l_bracket |")).split("|")
    edges, total = float(row[header.index(" edges ")]), float(row[header.index(" total ms ")])
    assert 0 < edges < total


@pytest.mark.parametrize(("script", "args"), [("bench_simulator.py", ("--parts", "4", "--repeats", "1")), ("bench_surface_model_build.py", ("--points", "2000", "--parts", "2"))])
def test_small_benchmarks_run(script, args):
    assert run_bench(script, *args).strip()


def test_the_dled_benchmark_times_a_model_against_another():
    from ppf_meam.dled import default_model_path

    out = run_bench("bench_dled.py", "--repeats", "1", "--against", str(default_model_path()))
    assert "DLED total" in out and "network + binarise" in out and "edges the same: True" in out


def test_photo_benchmark_writes_captured_sets_and_scores_a_range(tmp_path):
    pytest.importorskip("ppf_meam_train", reason="bench_dled_bsds.py needs the training package (pip install ./training)")
    import cv2
    import numpy as np

    (tmp_path / "images").mkdir()
    rng = np.random.default_rng(0)
    for k in range(3):
        img = np.zeros((96, 128, 3), np.uint8)
        cv2.rectangle(img, (10 + 5 * k, 20), (90, 70), (200, 180, 160), -1)
        cv2.imwrite(str(tmp_path / "images" / f"{k:03d}.jpg"), img + rng.integers(0, 20, img.shape, dtype=np.uint8))
    out = run_bench("bench_dled_bsds.py", "--data", str(tmp_path), "--start", "1", "--limit", "5", "--write-sets", str(tmp_path / "sets"))
    assert "2 captured image sets (photos 1-2)" in out
    from ppf_meam_train.data import load_image_sets

    sets = load_image_sets(tmp_path / "sets")
    assert [s.name.split("/")[-1] for s in sets] == ["001", "002"] and sorted(sets[0].shots) == ["bright", "dark_B", "dark_C", "dark_D"]
    assert sets[0].shots["dark_C"].mean() < sets[0].shots["bright"].mean() / 4
    # A photo's darkened shots do not depend on the range it is taken in (its seeds are its own).
    run_bench("bench_dled_bsds.py", "--data", str(tmp_path), "--limit", "3", "--write-sets", str(tmp_path / "all"))
    again = {s.name.split("/")[-1]: s for s in load_image_sets(tmp_path / "all")}
    assert all(np.array_equal(again["001"].shots[k], sets[0].shots[k]) for k in sets[0].shots)
    table = run_bench("bench_dled_bsds.py", "--data", str(tmp_path), "--start", "2", "--limit", "1")
    assert "1 BSDS500 photographs (from 2)" in table and "| dled | C |" in table
    with pytest.raises(AssertionError, match="from --start 7"):
        run_bench("bench_dled_bsds.py", "--data", str(tmp_path), "--start", "7")


@pytest.mark.parametrize("part", ["ridged_plate", "drilled_block"])
def test_turn_bound_counts_the_parts_whose_side_the_view_decides(cache, part):
    out = run_bench("bench_turn_bound.py", "--part", part, "--scenes", "1", "--cache", str(cache))
    (counts,) = [line for line in out.splitlines() if line.startswith(f"{part},")]
    (n,) = json.loads(counts.split("per scene:")[1])  # one scene of 12 parts
    rate = float(out.split("poses per scene:")[1].split("%")[0])
    assert 0 <= n <= 12 and rate == pytest.approx(100 * (min(n, 5) + 0.5 * max(0, 5 - n)) / 5, abs=0.05)


def test_turn_bound_tells_which_face_decides():
    import numpy as np

    sys.path.insert(0, str(BENCH))
    try:
        from bench_turn_bound import best_rate, decidable_parts
    finally:
        sys.path.remove(str(BENCH))
    # Three parts 1 m in front of the camera (on its +z): model +z towards it, away, side on.
    poses = np.repeat(np.eye(4)[None], 3, axis=0)
    poses[:, 2, 3] = 1000.0
    poses[0, :3, :3] = np.diag([1.0, -1.0, -1.0])  # model +z along camera -z: towards the camera
    poses[2, :3, :3] = np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])  # model +z along camera -y
    seen = np.ones(3)
    assert decidable_parts(poses, seen, 0.5, 0.3, one_sided=True) == 1
    assert decidable_parts(poses, seen, 0.5, 0.3, one_sided=False) == 2
    assert decidable_parts(poses, np.array([0.4, 1.0, 1.0]), 0.5, 0.3, one_sided=False) == 1
    assert best_rate([5, 0]) == pytest.approx((1.0 + 0.5) / 2)
