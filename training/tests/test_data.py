import json
import re

import cv2
import numpy as np
import pytest
from _synth import synthetic_shots, write_captured

from ppf_meam_train.data import GT_CANNY_HIGH, GT_CANNY_LOW, CropDataset, ground_truth, load_image_sets


def _fake_sim(root, n_scenes=2, seed=0, lights=("A", "C")):
    rng = np.random.default_rng(seed)
    (root / "scenes").mkdir(parents=True)
    for i in range(n_scenes):
        d = root / "scenes" / f"{i:06d}"
        d.mkdir()
        shots = synthetic_shots(rng, darks=len(lights) - 1)
        for light, img in zip(lights, shots.values()):
            cv2.imwrite(str(d / f"image_{light}.png"), img)
    # A half-written scene (the simulator's temporary folder) must be skipped.
    (root / "scenes" / ".000009.tmp-1").mkdir()
    (root / "dataset.json").write_text(json.dumps({"format": "ppf-meam-sim/1", "part": "fake", "scenes": n_scenes}))
    return root


def test_ground_truth_is_fixed_canny():
    assert (GT_CANNY_LOW, GT_CANNY_HIGH) == (50, 100)
    img = synthetic_shots(np.random.default_rng(0))["bright"]
    assert np.array_equal(ground_truth(img), cv2.Canny(img, 50, 100))


def test_reads_captured_layout(tmp_path):
    root = write_captured(tmp_path / "cap", 3, darks=2)
    (root / "set00" / "notes.txt").write_text("ignored")
    cv2.imwrite(str(root / "set00" / "mask.png"), np.zeros((64, 96), np.uint8))  # not a shot
    # Colour and 16-bit shots are converted to 8-bit gray.
    img = cv2.imread(str(root / "set01" / "dark_0.png"), cv2.IMREAD_GRAYSCALE)
    (root / "set01" / "dark_0.png").unlink()
    cv2.imwrite(str(root / "set01" / "dark_0.png"), cv2.cvtColor(img, cv2.COLOR_GRAY2BGR))
    cv2.imwrite(str(root / "set01" / "dark_16.tif"), img.astype(np.uint16) * 257)
    sets = load_image_sets(root)
    assert [s.name for s in sets] == ["cap/set00", "cap/set01", "cap/set02"]
    assert sets[0].lights == ["bright", "dark_0", "dark_1"]
    assert sets[1].lights == ["bright", "dark_0", "dark_1", "dark_16"]
    for s in sets:
        assert s.bright == "bright"
        assert np.array_equal(s.edges, cv2.Canny(s.shots["bright"], 50, 100))
        assert all(v.dtype == np.uint8 and v.shape == (64, 96) for v in s.shots.values())
    assert np.array_equal(sets[1].shots["dark_16"], img) and np.array_equal(sets[1].shots["dark_0"], img)


def test_reads_simulated_layout_and_parent_folder(tmp_path):
    a = _fake_sim(tmp_path / "sims" / "a", 2, seed=1)
    _fake_sim(tmp_path / "sims" / "b", 1, seed=2, lights=("A", "B", "C"))
    sets = load_image_sets(a)
    assert len(sets) == 2 and all(s.bright == "A" and s.lights == ["A", "C"] for s in sets)
    assert np.array_equal(sets[0].edges, cv2.Canny(sets[0].shots["A"], 50, 100))
    both = load_image_sets(tmp_path / "sims")
    assert [s.name for s in both] == ["a/000000", "a/000001", "b/000000"]
    # Light selection keeps the truth from A even when A itself is not used as input.
    only_c = load_image_sets(tmp_path / "sims", lights=("C",))
    assert all(s.lights == ["C"] for s in only_c)
    assert np.array_equal(only_c[0].edges, sets[0].edges) and np.array_equal(only_c[0].reference, sets[0].shots["A"])
    # Darkened copies of the well-lit image still work when A itself is not an input.
    ds = CropDataset(only_c, crop=32, synthetic=1)
    assert [ds.items[i][1] for i in range(len(ds))][:2] == ["C", None] and ds[1][0].shape == (1, 32, 32)


def test_rejects_folders_without_sets(tmp_path):
    with pytest.raises(ValueError, match="no image sets"):
        load_image_sets(tmp_path)
    with pytest.raises(ValueError, match="does not exist"):
        load_image_sets(tmp_path / "missing")
    bad = tmp_path / "bad"
    (bad / "s").mkdir(parents=True)
    cv2.imwrite(str(bad / "s" / "bright.png"), np.zeros((8, 8), np.uint8))
    cv2.imwrite(str(bad / "s" / "dark_1.png"), np.zeros((8, 9), np.uint8))
    with pytest.raises(ValueError, match="differ in size"):
        load_image_sets(bad)


def test_reads_real_simulator_output(tmp_path):
    pytest.importorskip("ppf_meam.simulation.dataset", reason="the runtime package ppf-meam is not installed")
    from ppf_meam.parts import builtin_part
    from ppf_meam.simulation.dataset import simulate_dataset

    simulate_dataset(builtin_part("l_bracket"), tmp_path / "sim", part_name="l_bracket", scenes=1, parts_per_scene=3, lights=("A", "C"), seed=0, progress=False)
    (s,) = load_image_sets(tmp_path / "sim")
    assert s.lights == ["A", "C"] and s.shots["A"].shape == (1024, 1280)
    assert s.shots["C"].mean() < s.shots["A"].mean()
    assert 0.001 < (s.edges > 0).mean() < 0.2
    # The simulator's geometric edges as the ground truth: the scene's own map, lines along
    # the parts' outlines that Canny of light A mostly finds too (it adds shadows and shading).
    (g,) = load_image_sets(tmp_path / "sim", ground_truth="geometric")
    stored = cv2.imread(str(tmp_path / "sim" / "scenes" / "000000" / "edges_camera.png"), cv2.IMREAD_UNCHANGED)
    np.testing.assert_array_equal(g.edges, np.where(stored > 0, 255, 0))
    assert set(np.unique(g.edges)) == {0, 255} and 0.001 < (g.edges > 0).mean() < 0.05
    near_canny = cv2.dilate(s.edges, np.ones((5, 5), np.uint8)) > 0
    assert np.mean(near_canny[g.edges > 0]) > 0.7
    np.testing.assert_array_equal(g.shots["C"], s.shots["C"])
    with pytest.raises(ValueError, match="ground_truth"):
        load_image_sets(tmp_path / "sim", ground_truth="sobel")
    # A dataset simulated before the edge maps were written says what to do.
    (tmp_path / "sim" / "scenes" / "000000" / "edges_camera.png").unlink()
    with pytest.raises(ValueError, match="simulate it again"):
        load_image_sets(tmp_path / "sim", ground_truth="geometric")


def test_geometric_ground_truth_refuses_captured_sets(tmp_path):
    write_captured(tmp_path / "cap", 1)
    assert len(load_image_sets(tmp_path / "cap")) == 1
    with pytest.raises(ValueError, match="captured sets have no geometry"):
        load_image_sets(tmp_path / "cap", ground_truth="geometric")


def test_shot_names_ignore_case_and_every_set_needs_its_bright_shot(tmp_path):
    root = write_captured(tmp_path / "cap", 2, darks=1)
    (root / "set00" / "bright.png").rename(root / "set00" / "Bright.PNG")
    (root / "set00" / "dark_0.png").rename(root / "set00" / "Dark_Q.png")
    assert [s.lights for s in load_image_sets(root)] == [["Dark_Q", "bright"], ["bright", "dark_0"]]
    for dup, light in (("BRIGHT.jpg", "'bright': ['BRIGHT.jpg', 'Bright.PNG']"), ("dark_q.tif", "'Dark_Q': ['Dark_Q.png', 'dark_q.tif']")):
        cv2.imwrite(str(root / "set00" / dup), np.zeros((64, 96), np.uint8))
        with pytest.raises(ValueError, match=re.escape(f"set00: two files for light {light}")):
            load_image_sets(root)
        (root / "set00" / dup).unlink()
    (root / "set01" / "bright.png").unlink()  # dark shots only: no ground truth, refused by name
    with pytest.raises(ValueError, match=r"set01: no bright.png .*dark_0.png"):
        load_image_sets(root)


def test_a_set_folder_given_as_the_data_folder_is_refused(tmp_path):
    root = write_captured(tmp_path / "cap", 1)
    with pytest.raises(ValueError, match=r"set00 looks like an image set itself .*pass the folder above it"):
        load_image_sets(root / "set00")


def test_unknown_light_names_are_refused_with_the_lights_there(tmp_path):
    cap = write_captured(tmp_path / "cap", 1, darks=2)
    sim = _fake_sim(tmp_path / "sim", 1)
    assert [s.lights for s in load_image_sets([cap, sim], lights=("dark_1", "C"))] == [["dark_1"], ["C"]]
    with pytest.raises(ValueError, match=r"--lights: no shots of dark_l in .*; its lights: A, C, bright, dark_0, dark_1"):
        load_image_sets([cap, sim], lights=("dark_1", "dark_l"))
    # Validation data scores those of the training data's lights it has.
    assert [s.lights for s in load_image_sets([cap], lights=("dark_1", "C"), require_lights=False)] == [["dark_1"]]


def test_a_set_without_ground_truth_edges_is_refused(tmp_path):
    root = write_captured(tmp_path / "cap", 1, darks=1)
    bright = cv2.imread(str(root / "set00" / "bright.png"), cv2.IMREAD_GRAYSCALE)
    cv2.imwrite(str(root / "set00" / "bright.png"), bright.astype(np.uint16) * 16)  # 12-bit data in a 16-bit file
    with pytest.raises(ValueError, match=r"cap/set00: its ground truth has no edge pixels.*12-bit data"):
        load_image_sets(root)
    cv2.imwrite(str(root / "set00" / "bright.png"), np.zeros_like(bright))
    with pytest.raises(ValueError, match=r"no edge pixels: the well-lit shot 'bright' has values 0-0$"):
        load_image_sets(root)


@pytest.mark.parametrize("suffix", [".png", ".jpg"])
def test_truncated_images_are_refused(tmp_path, suffix):
    root = write_captured(tmp_path / "cap", 1, darks=1)
    png, shot = root / "set00" / "dark_0.png", root / "set00" / f"dark_0{suffix}"
    img = cv2.imread(str(png))
    png.unlink()
    cv2.imwrite(str(shot), img)
    data = shot.read_bytes()
    for trailer in (b"\0" * 7, b"\n", b"SEFH" + bytes(range(256)) * 4 + b"SEFT"):  # padding, a newline, a camera's appended data
        shot.write_bytes(data + trailer)
        assert load_image_sets(root)[0].lights == ["bright", "dark_0"]
    shot.write_bytes(data[: len(data) * 3 // 4])
    with pytest.raises(ValueError, match=r"dark_0\.... is truncated or damaged: its image data has no end marker"):
        load_image_sets(root)
    # Judged by its signature, not its name: a whole image under the other format's suffix reads.
    shot.unlink()
    other = shot.with_suffix(".png" if suffix == ".jpg" else ".jpg")
    other.write_bytes(data)
    assert load_image_sets(root)[0].lights == ["bright", "dark_0"]
    other.write_bytes(data[: len(data) * 3 // 4])
    with pytest.raises(ValueError, match="is truncated or damaged"):
        load_image_sets(root)
