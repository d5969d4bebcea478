"""Does a capture's calibration fit? The cloud's depth steps, projected into the image with the
scene's ``K``, ``dist`` and ``T_cam_sensor``, should land on the image's edges.

Boundary points are the cloud's points under the image's edges: a calibration a few pixels off
(a camera knocked on its mount, a stale ``T_cam_sensor``, the wrong ``K``) takes the floor
beside a part's outline instead of the part, and the poses get worse with no error anywhere.
:func:`check_calibration` measures how far the cloud's depth steps (the outlines of parts over
the floor and over each other, which the image shows whatever the light, if it shows anything)
land from the image's edge pixels, and which shift of them in the image would fit best.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ._validate import InvalidInputError, finite_rows, in_range, whole
from .estimator import CannyEdges, EdgeDetector, Scene, _camera_view, edge_map

__all__ = ["CalibrationCheck", "check_calibration"]


@dataclass(frozen=True)
class CalibrationCheck:
    """What :func:`check_calibration` found.

    Attributes
    ----------
    median_px : float
        Median distance (image pixels) from where the cloud's depth-step points land to the
        nearest image edge pixel, with the calibration as given.
    best_shift_px : (int, int)
        The shift (dx, dy) of those points in the image, within ``search_px``, that brings them
        closest to the image's edges (median distance).
    best_median_px : float
        That median after the best shift.
    step_points : int
        Cloud points on depth steps that land in the image (what the figures are measured on).
    """

    median_px: float
    best_shift_px: tuple[int, int]
    best_median_px: float
    step_points: int

    @property
    def off_px(self) -> float:
        """How far (pixels) the best shift moves the cloud's steps."""
        return float(np.hypot(*self.best_shift_px))

    @property
    def consistent(self) -> bool:
        """The calibration as given fits within a pixel or two: the best shift is at most 2 px
        and gains at most half a pixel of median distance."""
        return self.off_px <= 2 and self.median_px - self.best_median_px <= 0.5

    def summary(self) -> str:
        dx, dy = self.best_shift_px
        head = f"the cloud's depth steps ({self.step_points} points) land a median {self.median_px:.1f} px from the image's edges"
        if self.consistent:
            return f"{head}; the calibration fits (best shift ({dx:+d}, {dy:+d}) px, {self.best_median_px:.1f} px)"
        return (f"{head}, {self.best_median_px:.1f} px after a shift of ({dx:+d}, {dy:+d}) px: the calibration looks off "
                f"by about {self.off_px:.0f} px in the image (check T_cam_sensor, K and dist, and that the image and the cloud are of one moment)")


#: Cloud pixels of no data a step may span: a structured-light sensor sees no depth in the
#: shadow beside a part's outline (its projector and cameras sit apart), so most of the
#: outlines across the baseline are steps over a gap, not between neighbours.
_MAX_GAP = 40


def _depth_steps(depth: np.ndarray, jump: float, *, max_gap: int) -> np.ndarray:
    """(H, W) bool: grid points whose next point with data along their row or column (up to
    ``max_gap`` points of no data between) lies more than ``jump`` farther; the nearer point
    is the outline."""
    marks = np.zeros(depth.shape, bool)
    for z, out in ((depth, marks), (depth.T, marks.T)):
        rows, cols = np.nonzero(np.isfinite(z))  # row-major: each row's points with data, left to right
        same_row = rows[1:] == rows[:-1]
        gap = cols[1:] - cols[:-1] - 1
        pair = same_row & (gap <= max_gap)
        a = (rows[:-1][pair], cols[:-1][pair])
        b = (rows[1:][pair], cols[1:][pair])
        za, zb = z[a], z[b]
        a_nearer, b_nearer = zb - za > jump, za - zb > jump
        out[a[0][a_nearer], a[1][a_nearer]] = True
        out[b[0][b_nearer], b[1][b_nearer]] = True
    return marks


def check_calibration(
    scene: Scene,
    edges: EdgeDetector | None = None,
    *,
    search_px: int = 8,
    jump_fraction: float = 0.01,
) -> CalibrationCheck:
    """Measure how well ``scene``'s calibration lays the cloud onto the image.

    The cloud's depth steps of more than ``jump_fraction`` of the median depth (1 %: 10 mm at
    a metre; a part's outline over the floor or another part, marked on the nearer side, also
    across the sensor's shadow beside it) are
    projected into the image as :class:`~ppf_meam.estimator.Scene` relates them (the region of
    interest is not applied: the bin's walls and rim help). Their distance to the nearest edge
    pixel of ``edges(gray)`` (default: :class:`~ppf_meam.estimator.CannyEdges`) is measured as
    they land and for every integer shift within ``search_px`` pixels. Needs an image that
    shows edges (under very dark light use ``DLED()`` as ``edges``).
    Raises InvalidInputError for a registered cloud (identity ``T_cam_sensor``, the same grid:
    there is nothing to check) or when too few steps land in the image."""
    if not isinstance(scene, Scene):
        raise InvalidInputError(f"`scene` must be a ppf_meam.Scene, got {type(scene).__name__}")
    whole(search_px, "search_px", 1, 64)
    in_range(jump_fraction, "jump_fraction", 1e-4, 0.5)
    if scene.registered:
        raise InvalidInputError("`scene`: the cloud is registered to the image (identity T_cam_sensor, no distortion): there is no calibration to check")
    gray = scene.gray()
    image_edges = edge_map(edges or CannyEdges(), gray)
    if not image_edges.any():
        raise InvalidInputError("`edges` found no edge in the image: nothing to check the cloud against (for a dark image, DLED edges)")
    cloud = scene.cloud
    depth = np.where(finite_rows(cloud), cloud[..., 2], np.nan)
    steps = _depth_steps(depth, jump_fraction * float(np.nanmedian(depth)), max_gap=_MAX_GAP)
    view = _camera_view(scene, 0)
    on_step = steps.reshape(-1)[view.cells]
    h, w = gray.shape
    v, u = np.divmod(view.flat[on_step], w)
    if len(u) < 50:
        raise InvalidInputError(f"`scene`: only {len(u)} of the cloud's depth-step points land in the image (50 needed): is T_cam_sensor the sensor -> camera transform?")
    # Distance (px) from every pixel to the nearest edge pixel, and the steps shifted over it.
    distance = cv2.distanceTransform((~image_edges).astype(np.uint8), cv2.DIST_L2, 5)
    # Capped there: a point with no edge near (a step the image does not show) weighs the same
    # at any shift, and one shifted out of the image counts as that far off.
    cap = np.float32(search_px)

    def distances_at(dx: int, dy: int) -> np.ndarray:
        uu, vv = u + dx, v + dy
        inside = (uu >= 0) & (uu < w) & (vv >= 0) & (vv < h)
        d = np.full(len(u), cap, np.float32)
        d[inside] = np.minimum(distance[vv[inside], uu[inside]], cap)
        return d

    shifts = [(dx, dy) for dy in range(-search_px, search_px + 1) for dx in range(-search_px, search_px + 1)]
    # The best shift by the capped mean (the median moves in the distance transform's steps of
    # 0.4-1 px); of equal ones the smallest (so a fitting calibration reads 0, 0).
    means = [float(distances_at(dx, dy).mean()) for dx, dy in shifts]
    best = min(range(len(shifts)), key=lambda i: (round(means[i], 4), np.hypot(*shifts[i])))
    as_given = float(np.median(distances_at(0, 0)))
    return CalibrationCheck(as_given, shifts[best], float(np.median(distances_at(*shifts[best]))), int(len(u)))
