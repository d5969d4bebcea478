"""Hilditch thinning (8-connectivity) of binary edge maps in the native core."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage

from ppf_meam import InvalidInputError
from ppf_meam import _core

EIGHT = np.ones((3, 3), dtype=bool)


def components(img: np.ndarray) -> int:
    return int(ndimage.label(img, structure=EIGHT)[1])


def neighbour_counts(img: np.ndarray) -> np.ndarray:
    """Number of 8-neighbours of every pixel (0 outside the foreground)."""
    n = ndimage.convolve(img.astype(np.int32), EIGHT.astype(np.int32), mode="constant") - img
    return np.where(img, n, 0)


def has_full_2x2(img: np.ndarray) -> bool:
    return bool(np.any(img[:-1, :-1] & img[1:, :-1] & img[:-1, 1:] & img[1:, 1:]))


def test_returns_bool_of_the_same_shape_and_keeps_a_diagonal_line():
    img = np.zeros((40, 50), np.uint8)
    k = np.arange(3, 37)
    img[k, k + 5] = 255
    img[k, 45 - k] = 1  # an anti-diagonal crossing it
    out = _core.thin_edges(img)
    assert out.dtype == np.bool_ and out.shape == img.shape
    np.testing.assert_array_equal(out, img > 0)


def test_two_pixel_wide_lines_become_one_pixel_wide_and_stay_connected():
    horizontal = np.zeros((12, 40), bool)
    horizontal[5:7, 4:36] = True
    out = _core.thin_edges(horizontal)
    assert components(out) == 1 and not has_full_2x2(out)
    cols = np.flatnonzero(out.any(axis=0))
    assert cols.min() <= 5 and cols.max() >= 34
    assert np.all(out[:, cols.min() : cols.max() + 1].sum(axis=0) == 1)

    diagonal = np.zeros((40, 40), bool)
    k = np.arange(3, 35)
    diagonal[k, k] = diagonal[k, k + 1] = True
    out = _core.thin_edges(diagonal)
    assert components(out) == 1 and not has_full_2x2(out)
    assert out.sum() < 0.6 * diagonal.sum()
    n = neighbour_counts(out)[out]
    assert n.max() <= 2 and np.count_nonzero(n == 1) == 2  # a simple path
    ys, xs = np.nonzero(out)
    assert (ys + xs).min() <= 3 + 3 + 2 and (ys + xs).max() >= 34 + 35 - 2


def test_a_branching_shape_keeps_one_component_and_its_branch_point():
    y_shape = np.zeros((60, 60), np.uint8)
    rr, cc = np.mgrid[0:60, 0:60]
    for (y0, x0), (y1, x1) in [((30, 30), (5, 8)), ((30, 30), (5, 52)), ((30, 30), (56, 30))]:
        # A 3-pixel-wide stroke from (y0, x0) to (y1, x1).
        d = np.array([y1 - y0, x1 - x0], float)
        length = np.linalg.norm(d)
        d /= length
        t = (rr - y0) * d[0] + (cc - x0) * d[1]
        dist = np.abs((rr - y0) * d[1] - (cc - x0) * d[0])
        y_shape[(t >= 0) & (t <= length) & (dist <= 1.0)] = 1
    assert components(y_shape) == 1
    out = _core.thin_edges(y_shape)
    assert components(out) == 1
    assert not np.any(out & (y_shape == 0))
    branch = np.argwhere(neighbour_counts(out) >= 3)
    assert len(branch) > 0
    assert np.min(np.abs(branch - [30, 30]).max(axis=1)) <= 3
    ends = np.argwhere(neighbour_counts(out) == 1)
    assert len(ends) == 3


def test_thinning_is_idempotent_and_a_subset_on_a_realistic_edge_map():
    rng = np.random.default_rng(7)
    img = ndimage.gaussian_filter(rng.normal(size=(200, 240)), 4.0)
    edges = ndimage.binary_dilation(np.abs(ndimage.laplace(img)) < 0.002, EIGHT)
    out = _core.thin_edges(edges)
    assert not np.any(out & ~edges)
    assert components(out) == components(edges)
    np.testing.assert_array_equal(_core.thin_edges(out), out)


def test_bool_uint8_and_non_contiguous_inputs_give_the_same_result():
    rng = np.random.default_rng(3)
    blobs = ndimage.binary_opening(rng.random((80, 90)) < 0.55, EIGHT)
    as_bool = _core.thin_edges(blobs)
    np.testing.assert_array_equal(_core.thin_edges(blobs.astype(np.uint8) * 200), as_bool)
    fortran = np.asfortranarray(blobs)
    np.testing.assert_array_equal(_core.thin_edges(fortran), as_bool)
    padded = np.zeros((80, 180), np.uint8)
    padded[:, ::2] = blobs
    np.testing.assert_array_equal(_core.thin_edges(padded[:, ::2]), as_bool)
    # A bool view of bytes other than 0 and 1 (numpy allows it): non-zero is foreground.
    odd_bytes = (blobs.astype(np.uint8) * 7).view(np.bool_)
    np.testing.assert_array_equal(_core.thin_edges(odd_bytes), as_bool)


@pytest.mark.parametrize(
    "image",
    [
        np.ones((10, 10), np.float64),
        np.ones((10, 10), np.int32),
        np.ones((4, 5, 3), np.uint8),
        np.ones(10, bool),
        np.zeros((0, 5), np.uint8),
        np.zeros((5, 0), bool),
        [[0, 1], [1, 0]],
    ],
)
def test_bad_images_raise_invalid_input_error_naming_the_argument(image):
    with pytest.raises(InvalidInputError, match="`image`"):
        _core.thin_edges(image)
