"""Edge-map quality: precision, recall and F at a pixel tolerance, and the Canny baselines.

A predicted edge pixel is correct when a ground-truth edge pixel lies within ``tol`` pixels
(Euclidean), and a ground-truth pixel is found when a predicted pixel lies within ``tol``; this is
the simple distance-transform match, not the one-to-one assignment of the BSDS benchmark, so a
thick prediction is not punished by precision: thin it first (:func:`thin`). Counts are summed
over images before P, R and F are formed (micro average).

Network output is binarised at ``E_THRE = 30 / 255`` (DLED's e_thre) and thinned with the
Zhang-Suen algorithm (:func:`thin`); the runtime package uses Hilditch thinning in Rust, which
differs from Zhang-Suen in a few pixels at junctions and 2-pixel-wide diagonals.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

__all__ = ["E_THRE", "EdgeCounts", "binarize", "canny_auto", "canny_fixed", "edge_counts", "thin"]

#: DLED's binarisation threshold of the network output (probability).
E_THRE = 30.0 / 255.0


@dataclass
class EdgeCounts:
    """Summed match counts; ``precision``, ``recall``, ``f`` from them (0 when undefined)."""

    pred_matched: int = 0
    pred_total: int = 0
    gt_matched: int = 0
    gt_total: int = 0

    def __iadd__(self, other: EdgeCounts) -> EdgeCounts:
        self.pred_matched += other.pred_matched
        self.pred_total += other.pred_total
        self.gt_matched += other.gt_matched
        self.gt_total += other.gt_total
        return self

    @property
    def precision(self) -> float:
        return self.pred_matched / self.pred_total if self.pred_total else 0.0

    @property
    def recall(self) -> float:
        return self.gt_matched / self.gt_total if self.gt_total else 0.0

    @property
    def f(self) -> float:
        p, r = self.precision, self.recall
        return 2 * p * r / (p + r) if p + r > 0 else 0.0

    def as_dict(self) -> dict[str, float]:
        return {"precision": self.precision, "recall": self.recall, "f": self.f}


def _distance_to(mask: np.ndarray) -> np.ndarray:
    """Euclidean distance of every pixel to the nearest True pixel of ``mask`` (inf if none)."""
    if not mask.any():
        return np.full(mask.shape, np.inf, dtype=np.float32)
    return cv2.distanceTransform((~mask).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)


def edge_counts(pred: np.ndarray, gt: np.ndarray, tolerances: tuple[float, ...] = (1.0, 2.0, 3.0)) -> dict[float, EdgeCounts]:
    """Match counts of boolean edge maps ``pred`` and ``gt`` (same shape) per tolerance (px)."""
    if pred.shape != gt.shape:
        raise ValueError(f"`pred` {pred.shape} and `gt` {gt.shape} differ in shape")
    pred, gt = pred.astype(bool), gt.astype(bool)
    d_gt, d_pred = _distance_to(gt)[pred], _distance_to(pred)[gt]
    return {
        t: EdgeCounts(int((d_gt <= t).sum()), int(pred.sum()), int((d_pred <= t).sum()), int(gt.sum()))
        for t in tolerances
    }


def binarize(prob: np.ndarray, threshold: float = E_THRE) -> np.ndarray:
    """``prob >= threshold`` as bool."""
    return prob >= threshold


def _zhang_suen_tables() -> tuple[np.ndarray, np.ndarray]:
    """Deletion tables of the two Zhang-Suen sub-iterations, indexed by the 8-neighbour code
    (bit k set when neighbour P(k+2) is set; P2 = north, then clockwise)."""
    codes = np.arange(256)
    p = [(codes >> k) & 1 for k in range(8)]  # p[0] = P2 ... p[7] = P9
    b = sum(p)
    a = sum((p[k] == 0) & (p[(k + 1) % 8] == 1) for k in range(8))
    p2, p4, p6, p8 = p[0], p[2], p[4], p[6]
    base = (b >= 2) & (b <= 6) & (a == 1)
    first = base & (p2 * p4 * p6 == 0) & (p4 * p6 * p8 == 0)
    second = base & (p2 * p4 * p8 == 0) & (p2 * p6 * p8 == 0)
    return first, second


_ZS_TABLES = _zhang_suen_tables()


def thin(mask: np.ndarray, max_iter: int = 50) -> np.ndarray:
    """Zhang-Suen thinning (Comm. ACM 1984) of a boolean image to 1-pixel-wide 8-connected lines.

    At most ``max_iter`` passes (each removes one pixel layer from every side), so blobs wider
    than ``2 * max_iter`` pixels stay partly filled: they are not edges, and precision says so."""
    out = np.zeros(mask.shape, bool)
    rows, cols = np.nonzero(mask.any(axis=1))[0], np.nonzero(mask.any(axis=0))[0]
    if rows.size == 0:
        return out
    r0, r1, c0, c1 = rows[0], rows[-1] + 1, cols[0], cols[-1] + 1
    img = np.pad(mask[r0:r1, c0:c1].astype(np.uint8), 1)
    for _ in range(max_iter):
        changed = False
        for table in _ZS_TABLES:
            n = [img[:-2, 1:-1], img[:-2, 2:], img[1:-1, 2:], img[2:, 2:], img[2:, 1:-1], img[2:, :-2], img[1:-1, :-2], img[:-2, :-2]]
            code = n[0].copy()
            for k in range(1, 8):
                code |= n[k] << k
            kill = table[code] & (img[1:-1, 1:-1] == 1)
            if kill.any():
                img[1:-1, 1:-1][kill] = 0
                changed = True
        if not changed:
            break
    out[r0:r1, c0:c1] = img[1:-1, 1:-1].astype(bool)
    return out


def canny_fixed(gray: np.ndarray, low: float = 50.0, high: float = 100.0) -> np.ndarray:
    """The runtime's fixed-threshold Canny (``CannyEdges`` defaults) as a boolean map."""
    return cv2.Canny(gray, low, high) > 0


def canny_auto(gray: np.ndarray, sigma: float = 0.33, blur: float = 0.0) -> np.ndarray:
    """Canny with automatic thresholds: stretch the image's 0.5-99.5 % percentiles to [0, 255],
    optionally Gaussian-blur it (standard deviation ``blur`` px), then thresholds
    ``(1 -/+ sigma) * median`` of that image (the common median rule)."""
    lo, hi = np.percentile(gray, (0.5, 99.5))
    g = np.clip((gray.astype(np.float32) - lo) * (255.0 / max(hi - lo, 1.0)), 0, 255).astype(np.uint8)
    if blur > 0:
        g = cv2.GaussianBlur(g, (0, 0), blur)
    v = float(np.median(g))
    return cv2.Canny(g, max(0.0, (1 - sigma) * v), min(255.0, (1 + sigma) * v)) > 0
