"""DLED at run time: the shipped network, padding, threshold, thinning, and bad input."""

from __future__ import annotations

import numpy as np
import pytest

from ppf_meam import InvalidInputError, ModelFileError
from ppf_meam import dled as dled_module
from ppf_meam.dled import DLED, default_model_path, thin_edges
from ppf_meam.estimator import CannyEdges
from ppf_meam.parts import builtin_part
from ppf_meam.simulation.scene import simulate_scene


@pytest.fixture(scope="module")
def pile_images():
    sc = simulate_scene(builtin_part("ridged_plate"), 6, rng=np.random.default_rng(11), lights=("A", "C"), num_threads=2)
    return sc.images


@pytest.fixture(scope="module")
def dled():
    return DLED(num_threads=2)


def test_the_default_model_ships_with_the_package(dled):
    assert default_model_path().is_file()
    assert default_model_path().stat().st_size < 2_000_000
    assert dled.stride >= 1 and "compact" in dled.variant
    assert "DLED(" in repr(dled)


def test_edges_are_thin_and_follow_the_well_lit_canny(dled, pile_images):
    a = pile_images["A"]
    e = dled(a)
    assert e.shape == a.shape and e.dtype == bool
    assert 0.002 < e.mean() < 0.2
    # Thinned: no 2x2 block of edge pixels survives along simple strokes (allow crossings).
    blocks = e[:-1, :-1] & e[1:, :-1] & e[:-1, 1:] & e[1:, 1:]
    assert blocks.sum() < 0.01 * e.sum()
    # Most DLED edge pixels lie within 2 px of a Canny edge of the well-lit image.
    import cv2

    canny = CannyEdges()(a)
    near = cv2.dilate(canny.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    assert near[e].mean() > 0.6


def test_dark_light_keeps_edges_where_fixed_canny_loses_them(dled, pile_images):
    import cv2

    gt = cv2.dilate(CannyEdges()(pile_images["A"]).astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    canny_c = CannyEdges()(pile_images["C"])
    dled_c = dled(pile_images["C"])
    # Recall of the well-lit edges under light C: the network keeps far more of them.
    thin_gt = CannyEdges()(pile_images["A"])
    near_d = cv2.dilate(dled_c.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    near_c = cv2.dilate(canny_c.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    assert near_d[thin_gt].mean() > near_c[thin_gt].mean() + 0.2
    assert dled_c.any() and gt[dled_c].mean() > 0.5


def test_odd_sizes_and_float_input_are_padded_and_cropped(dled, pile_images):
    a = pile_images["A"][:301, :517]
    p = dled.probability(a)
    assert p.shape == a.shape and p.dtype == np.float32 and 0 <= p.min() and p.max() <= 1
    assert np.allclose(dled.probability(a.astype(np.float32) / 255), p, atol=1e-5)
    unthinned = DLED(thin=False, num_threads=1)(a)
    assert np.array_equal(thin_edges(unthinned), dled(a))


def test_the_shipped_models_blocks_give_the_edges_of_its_probability(dled, pile_images):
    # The shipped model leaves its last depth-to-space and sigmoid to the Rust core, which
    # thresholds the blocks' logits: the same map as thresholding the probability.
    assert dled.output_block == 4
    for light, a in pile_images.items():
        a = a[:299, :509]  # cropped off the cells' grid
        p = dled.probability(a)
        near = np.abs(p - dled.threshold) < 1e-6  # where rounding may decide either way
        unthinned = DLED(thin=False, num_threads=1)(a)
        assert unthinned.shape == a.shape and near.sum() < 5, light
        assert np.array_equal(unthinned[~near], (p > dled.threshold)[~near]), light
        assert np.array_equal(dled(a), thin_edges(unthinned)), light


def test_blocks_of_the_wrong_shape_are_refused():
    from ppf_meam import _core

    z = np.zeros((16, 4, 5), np.float32)
    assert _core.edges_from_blocks(z + 1, 4, 0.0, 16, 20, False, 2).all()
    with pytest.raises(InvalidInputError, match="blocks"):
        _core.edges_from_blocks(z[:9], 4, 0.0, 16, 20, True, 2)
    with pytest.raises(InvalidInputError, match="does not fit"):
        _core.edges_from_blocks(z, 4, 0.0, 17, 20, True, 2)


def test_thread_count_does_not_change_the_edges(pile_images):
    a = pile_images["C"]
    assert np.array_equal(DLED(num_threads=1)(a), DLED(num_threads=2)(a))


def test_bad_model_files_and_images_are_refused(tmp_path, dled, monkeypatch):
    with pytest.raises(ModelFileError, match="model_path"):
        DLED(tmp_path / "missing.onnx")
    with pytest.raises(ModelFileError, match="model_path"):
        DLED(5)
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(default_model_path().read_bytes()[:500])
    with pytest.raises(ModelFileError, match="not a loadable ONNX"):
        DLED(bad)
    # One flipped bit in a weight keeps the file's form (it loads and runs, with other edges):
    # refused by the sha256 the export wrote into it.
    flipped = bytearray(default_model_path().read_bytes())
    assert b"content_sha256" in flipped
    flipped[len(flipped) // 2] ^= 0x04
    bad.write_bytes(bytes(flipped))
    with pytest.raises(ModelFileError, match=r"bad\.onnx is damaged: its bytes do not match the sha256"):
        DLED(bad)
    # A damaged byte in the digest's value: not text, refused as damage (not a UnicodeDecodeError).
    shipped = default_model_path().read_bytes()
    at = shipped.index(b"content_sha256") + len(b"content_sha256") + 4
    bad.write_bytes(shipped[:at] + b"\xff" + shipped[at + 1:])
    with pytest.raises(ModelFileError, match=r"bad\.onnx is damaged"):
        DLED(bad)
    # A damaged key name: a custom export then opens unchecked (as one from before the digest),
    # but the shipped network, known to carry its digest, is refused.
    renamed = tmp_path / "renamed.onnx"
    renamed.write_bytes(shipped.replace(b"content_sha256", b"content_sha257"))
    assert DLED(renamed).stride == 8
    monkeypatch.setattr(dled_module, "default_model_path", lambda: renamed)
    with pytest.raises(ModelFileError, match="renamed.onnx is damaged: it has lost its content_sha256 entry"):
        DLED()
    with pytest.raises(InvalidInputError, match="threshold"):
        DLED(threshold=1.5)
    with pytest.raises(InvalidInputError, match="gray"):
        dled(np.zeros((10, 10, 3), np.uint8))
    with pytest.raises(InvalidInputError, match="dtype"):
        dled(np.zeros((10, 10), np.int32))
    with pytest.raises(InvalidInputError, match="gray"):
        dled(np.zeros((0, 10), np.uint8))
    with pytest.raises(InvalidInputError, match="NaN"):
        dled(np.full((16, 16), np.nan, np.float32))


def test_an_onnx_file_that_is_not_an_edge_network_is_refused_when_opened(tmp_path):
    onnx = pytest.importorskip("onnx", reason="onnx (a test dependency, with training/) is not installed")
    from onnx import TensorProto, helper

    def identity(path, channels: int, dtype: int, metadata: dict[str, str]) -> str:
        x = helper.make_tensor_value_info("x", dtype, ["n", channels, "h", "w"])
        y = helper.make_tensor_value_info("y", dtype, ["n", channels, "h", "w"])
        model = helper.make_model(helper.make_graph([helper.make_node("Identity", ["x"], ["y"])], "g", [x], [y]),
                                  opset_imports=[helper.make_opsetid("", 18)])
        model.ir_version = 8
        for key, value in metadata.items():
            model.metadata_props.add(key=key, value=value)
        onnx.save(model, str(path))
        return str(path)

    for name, channels, dtype, metadata, message in (
        ("rgb.onnx", 3, TensorProto.FLOAT, {"stride": "8"}, r"one \(N, 1, H, W\) float image"),
        ("bytes.onnx", 1, TensorProto.UINT8, {"stride": "8"}, r"one \(N, 1, H, W\) float image"),
        ("foreign.onnx", 1, TensorProto.FLOAT, {}, "not an edge network from `ppf-meam-train export`"),
    ):
        with pytest.raises(ModelFileError, match=message):
            DLED(identity(tmp_path / name, channels, dtype, metadata))
    # With the export's metadata the same graph opens (and runs: its "probability" is the image).
    assert DLED(identity(tmp_path / "ok.onnx", 1, TensorProto.FLOAT, {"stride": "8"}), thin=False)(np.full((16, 16), 200, np.uint8)).all()
