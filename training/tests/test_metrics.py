import cv2
import numpy as np
import pytest

from ppf_meam_train.metrics import EdgeCounts, canny_auto, canny_fixed, edge_counts, thin


def test_edge_counts_tolerance():
    gt = np.zeros((50, 50), bool)
    gt[25, 5:45] = True
    pred = np.roll(gt, 2, axis=0)  # two pixels off
    c = edge_counts(pred, gt, (1.0, 2.0))
    assert c[1.0].f == 0.0 and c[2.0].f == 1.0
    same = edge_counts(gt, gt, (0.0,))[0.0]
    assert (same.precision, same.recall, same.f) == (1.0, 1.0, 1.0)
    # A spurious blob far away halves precision, recall unchanged.
    extra = gt.copy()
    extra[5, 5:45] = True
    c = edge_counts(extra, gt, (2.0,))[2.0]
    assert c.precision == pytest.approx(0.5) and c.recall == 1.0
    empty = edge_counts(np.zeros_like(gt), gt, (2.0,))[2.0]
    assert empty.f == 0.0 and empty.recall == 0.0


def test_counts_sum_over_images():
    a = EdgeCounts(1, 2, 3, 4)
    a += EdgeCounts(1, 2, 1, 4)
    assert (a.precision, a.recall) == (0.5, 0.5)


@pytest.mark.parametrize("angle", [0, 30, 45, 90, 135])
def test_thin_makes_thick_lines_one_pixel_wide(angle):
    img = np.zeros((80, 80), np.uint8)
    c, r = 40, 30
    dx, dy = r * np.cos(np.radians(angle)), r * np.sin(np.radians(angle))
    cv2.line(img, (int(c - dx), int(c - dy)), (int(c + dx), int(c + dy)), 1, 5)
    t = thin(img > 0)
    assert t.sum() < (img > 0).sum() / 3
    assert (t & ~(img > 0)).sum() == 0  # only removes pixels
    # One 8-connected piece that still reaches most of the line's length.
    n, _ = cv2.connectedComponents(t.astype(np.uint8), connectivity=8)
    assert n == 2
    assert t.sum() > 0.8 * 2 * max(abs(dx), abs(dy))  # pixels of an 8-connected line of that extent
    # No 2x2 block of kept pixels: one pixel wide.
    blocks = t[:-1, :-1] & t[1:, :-1] & t[:-1, 1:] & t[1:, 1:]
    assert not blocks.any()


def test_canny_baselines():
    img = np.full((60, 60), 5, np.uint8)
    img[20:40, 20:40] = 15  # dark, low contrast: fixed thresholds miss it, the auto rule finds it
    assert not canny_fixed(img).any()
    e = canny_auto(img)
    assert e.dtype == bool and e[18:42, 18:42].any() and not e[:10, :10].any()
