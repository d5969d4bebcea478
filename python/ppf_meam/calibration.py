"""Does a capture's calibration fit? The cloud's depth steps, projected into the image with the
scene's ``K``, ``dist`` and ``T_cam_sensor``, should land on the image's edges.

Boundary points are the cloud's points under the image's edges: a calibration a few pixels off
(a camera knocked on its mount, a stale ``T_cam_sensor``, the wrong ``K``) takes the floor
beside a part's outline instead of the part, and the poses get worse with no error anywhere.
:func:`check_calibration` measures how far the cloud's depth steps (the outlines of parts over
the floor and over each other, which the image shows whatever the light, if it shows anything)
land from the image's edge pixels, and which shift of them in the image would fit best.
:func:`fit_calibration` goes on from there: it fits ``T_cam_sensor`` itself, so that the steps
land on the edges, and says how far the fit moves the camera.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from ._records import equal_by_value
from ._validate import InvalidInputError, finite_rows, in_range, whole
from .estimator import CannyEdges, EdgeDetector, Scene, _pixels, edge_map

__all__ = ["MAX_SEARCH_PX", "CalibrationCheck", "CalibrationFit", "check_calibration", "fit_calibration"]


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
    near_share : float
        The share of them within 2 px of an image edge pixel after the best shift (a right
        calibration: 0.55-0.95 on the simulated bins). Under 0.3 the check cannot tell (the
        image shows too few of the steps) and does not read as fitting.
    better_beyond_px : (int, int) or None
        A shift the search did not try (beyond it, to about half the image's size each way), with
        the image turned by :attr:`better_roll_deg` or scaled by :attr:`better_scale`, that
        fits the points better than the best shift (by 0.1 px of capped mean distance, on a
        sample of 500 of them) and lies more than 2 px from it or needs the turn or scaling;
        None when there is none. A calibration off by more than the search can fit other
        edges inside it (a camera turned 0.55 deg, 17 px, read as fitting at (1, 0) with an 8
        px search; one rolled 1 deg about its axis or moved 10 mm along it, at (0, 0) with a
        median of 2-3 px): this is what tells. Found by a look at every shift to
        ``max(2 search_px + 8, 48)`` px and by a coarse one (a quarter of the resolution) to
        half the image, and with turns of up to 4 deg or scalings of up to 3 % (shifts to 64
        px around), whose best places are searched around at full resolution (to 4.75 deg,
        3.75 %; the best one's scaling and turn then polished, to 3 % and 0.25 deg more). Only a place where at least 0.3 of the points land within 2 px of an edge
        counts (an image that shows few of the steps is not read as off by a place on a few
        scattered edges).
    better_roll_deg : float
        The turn of the steps' points about the image's principal point (degrees, clockwise
        as the image is shown, u to the right and v down) that goes with
        :attr:`better_beyond_px`: the correction, as the shift is (a camera rolled on its mount:
        for a ``T_cam_sensor`` that turns the camera frame's points by +1 deg about its z axis,
        it reads about -1); 0 when there is none.
    better_scale : float
        The scaling of the steps' points about the principal point that goes with
        :attr:`better_beyond_px` (the coarse look tries 0.97-1.03, searched around to
        0.9625-1.0375, without a turn, and the best place's polished by up to 3 % more; 1 when
        there is none): a camera moved along its axis
        (by 10 mm at a metre: about 0.99 or 1.01) or a focal length off.
    """

    median_px: float
    best_shift_px: tuple[int, int]
    best_median_px: float
    step_points: int
    near_share: float
    better_beyond_px: tuple[int, int] | None = None
    better_roll_deg: float = 0.0
    better_scale: float = 1.0

    @property
    def off_px(self) -> float:
        """How far (pixels) the best shift moves the cloud's steps."""
        return float(np.hypot(*self.best_shift_px))

    @property
    def consistent(self) -> bool:
        """The calibration as given fits within a pixel or two: the best shift is at most 2 px
        and gains at most half a pixel of median distance, no shift beyond the search fits
        better (:attr:`better_beyond_px`), and enough of the steps land near an edge to tell
        (:attr:`near_share` at least 0.3)."""
        return (self.off_px <= 2 and self.median_px - self.best_median_px <= 0.5 and self.better_beyond_px is None
                and self.near_share >= _EVIDENCE)

    def summary(self) -> str:
        dx, dy = self.best_shift_px
        head = f"the cloud's depth steps ({self.step_points} points) land a median {self.median_px:.1f} px from the image's edges"
        if self.better_beyond_px is not None:
            bx, by = self.better_beyond_px
            turns = [f"a turn of {self.better_roll_deg:+.2f} deg about the principal point"] * bool(self.better_roll_deg)
            turns += [f"a scaling by {self.better_scale:.4f} about the principal point"] * (self.better_scale != 1)
            moves = " and ".join([f"a shift of ({bx:+d}, {by:+d}) px"] * ((bx, by) != (0, 0) or not turns) + turns)
            return (f"{head}: the calibration looks off, by more than the search: the steps fit better after {moves} "
                    f"than at the search's best, ({dx:+d}, {dy:+d}) px (check T_cam_sensor, K and dist; fit_calibration or --fit starts from there)")
        if self.near_share < _EVIDENCE and self.off_px <= 2 and self.median_px - self.best_median_px <= 0.5:
            return (f"{head}: only {100 * self.near_share:.0f} % of them within 2 px of an edge, too few to tell whether the calibration fits "
                    f"(the image shows few of the steps: another light, or DLED's edges)")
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


@dataclass(frozen=True)
class _ImageEdges:
    """The image's edge map and, per pixel, the distance (px) to the nearest edge pixel."""

    edges: np.ndarray  # (H, W) bool
    distance: np.ndarray  # (H, W) float32

    def nearest(self) -> np.ndarray:
        """(H, W) int64: per pixel, the flat index of the nearest edge pixel."""
        _, labels = cv2.distanceTransformWithLabels((~self.edges).astype(np.uint8), cv2.DIST_L2, 5, labelType=cv2.DIST_LABEL_PIXEL)
        # The labels number the edge pixels from 1 in row-major order.
        return np.flatnonzero(self.edges.reshape(-1))[labels.astype(np.int64) - 1]


@dataclass(frozen=True)
class _Steps:
    """The cloud's depth-step points that land in the image, and where."""

    points: np.ndarray  # (N, 3) float64, sensor frame
    u: np.ndarray  # (N,) int64: the pixel each lands on with the scene's calibration
    v: np.ndarray


#: The largest search the check and the fit take (pixels each way).
MAX_SEARCH_PX = 64
#: An edge map marking more of the image than this is no evidence (Canny and DLED mark 1-3 % of a
#: bin's image): every step would land near an edge.
MAX_EDGE_SHARE = 0.3


def _validated(scene: Scene, search_px: int, jump_fraction: float) -> None:
    if not isinstance(scene, Scene):
        raise InvalidInputError(f"`scene` must be a ppf_meam.Scene, got {type(scene).__name__}")
    whole(search_px, "search_px", 1, MAX_SEARCH_PX)
    in_range(jump_fraction, "jump_fraction", 1e-4, 0.5)
    if scene.registered:
        raise InvalidInputError("`scene`: the cloud is registered to the image (identity T_cam_sensor, no distortion): there is no calibration to check")


def _image_edges(scene: Scene, edges: EdgeDetector | None) -> _ImageEdges:
    image_edges = edge_map(edges or CannyEdges(), scene.gray())
    if not image_edges.any():
        raise InvalidInputError("`edges` found no edge in the image: nothing to check the cloud against (for a dark image, DLED edges)")
    share = float(np.count_nonzero(image_edges)) / image_edges.size
    if share > MAX_EDGE_SHARE:  # every step lands near an edge: any calibration would seem to fit
        raise InvalidInputError(f"`edges` marks {share:.0%} of the image as edges: no evidence to check the cloud against (a real edge map marks a few per cent)")
    return _ImageEdges(image_edges, cv2.distanceTransform((~image_edges).astype(np.uint8), cv2.DIST_L2, 5))


def _step_points(scene: Scene, jump_fraction: float) -> np.ndarray:
    """(N, 3) float64, sensor frame: the cloud's points on depth steps."""
    cloud = scene.cloud
    depth = np.where(finite_rows(cloud), cloud[..., 2], np.nan)
    steps = _depth_steps(depth, jump_fraction * float(np.nanmedian(depth)), max_gap=_MAX_GAP)
    if steps.sum() < 50:
        raise InvalidInputError(f"`scene`: the cloud has only {int(steps.sum())} points on depth steps of more than `jump_fraction` "
                                f"({jump_fraction:g}) of its median depth (50 needed): nothing to check the image against")
    return cloud[steps].astype(np.float64)


def _landing(scene: Scene, points: np.ndarray, T_cam_sensor: np.ndarray) -> _Steps:
    """The ``points`` that land in the image with ``T_cam_sensor`` (and the scene's K, dist)."""
    pc = points @ T_cam_sensor[:3, :3].T + T_cam_sensor[:3, 3]
    front = pc[:, 2] > 0
    flat, inside = _pixels(pc[front], scene.K, scene.dist, scene.image.shape[:2])
    v, u = np.divmod(flat[inside], scene.image.shape[1])
    if len(u) < 50:
        raise InvalidInputError(f"`scene`: only {len(u)} of the cloud's depth-step points land in the image (50 needed): is T_cam_sensor the sensor -> camera transform, "
                                f"and the cloud in the camera file's units ({scene.units})?")
    return _Steps(points[front][inside], u, v)


def _principal_point(scene: Scene) -> tuple[float, float]:
    return float(scene.K[0, 2]), float(scene.K[1, 2])


def _reach(search_px: int) -> int:
    """How far (px) the check looks beyond its search at full resolution: a camera knocked by
    a degree lands its cloud some 30 px off (the coarse look goes farther)."""
    return max(2 * search_px + 8, 48)


#: The least share of the steps' points within 2 px of an edge that tells anything: at a right
#: calibration 0.55-0.95 on the simulated bins; a place found on a few edges scattered over an
#: image that shows few (10 %) is not one.
_EVIDENCE = 0.3
#: The coarse look's cells (pixels per side).
_COARSE = 4
#: Turns of the image about its principal point (a camera rolled on its mount) the coarse look
#: tries besides none (degrees), and scalings about it (a camera moved along its axis, 1 % per
#: 10 mm at a metre, or a focal length off), each with shifts to ``_ROLL_REACH`` cells around
#: two places; their best are searched around at full resolution by the steps below, to 0.75
#: deg and 0.0075 beyond.
_ROLLS_DEG = (-4.0, -3.0, -2.0, -1.0, 1.0, 2.0, 3.0, 4.0)
_SCALES = (0.97, 0.98, 0.99, 1.01, 1.02, 1.03)
_ROLL_REACH = 16
_ROLL_STEPS = np.arange(-0.75, 0.76, 0.125)
_SCALE_STEPS = np.arange(-0.0075, 0.0076, 0.0025)


def _coarse_reach(size: int) -> int:
    """How far (px) the coarse look shifts the steps along an axis of ``size`` pixels: about
    half of it (whole cells)."""
    return (-(-size // _COARSE) // 2) * _COARSE


def _rolled(u: np.ndarray, v: np.ndarray, centre: tuple[float, float], roll_deg: float, scale: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Pixels ``u``, ``v`` turned by ``roll_deg`` about ``centre`` and scaled about it by
    ``scale`` (what rolling the camera about its axis, or moving it along it, does to the
    image, distortion and depth aside), rounded."""
    if roll_deg == 0 and scale == 1:
        return u, v
    c, s = scale * np.cos(np.radians(roll_deg)), scale * np.sin(np.radians(roll_deg))
    x, y = u - centre[0], v - centre[1]
    return np.round(centre[0] + c * x - s * y).astype(np.int64), np.round(centre[1] + s * x + c * y).astype(np.int64)


class _CoarseLook:
    """The image's edges at a quarter of the resolution: the capped distance (cells) to the
    nearest edge cell, padded with the cap by half the image and the turned looks' reach (so
    every window :meth:`means` takes lies inside), so that the steps' count per cell
    correlated with it (``cv2.matchTemplate``) gives the mean distance at every shift at
    once."""

    cap = 4.0  # cells: beyond that every distance weighs the same

    def __init__(self, edges: np.ndarray) -> None:
        f = _COARSE
        h, w = edges.shape
        self.rows, self.cols = -(-h // f), -(-w // f)
        grid = np.zeros((self.rows * f, self.cols * f), bool)
        grid[:h, :w] = edges
        cells = np.asarray(grid.reshape(self.rows, f, self.cols, f).any(axis=(1, 3)))
        distance = np.minimum(cv2.distanceTransform((~cells).astype(np.uint8), cv2.DIST_L2, 5), np.float32(self.cap))
        self.ry, self.rx = _coarse_reach(h) // f, _coarse_reach(w) // f
        self.margin_y, self.margin_x = self.ry + _ROLL_REACH, self.rx + _ROLL_REACH
        self.padded = cv2.copyMakeBorder(distance, self.margin_y, self.margin_y, self.margin_x, self.margin_x, cv2.BORDER_CONSTANT, value=self.cap)

    def means(self, u: np.ndarray, v: np.ndarray, around: tuple[int, int] = (0, 0), reach: tuple[int, int] | None = None) -> np.ndarray:
        """(2 reach_y + 1, 2 reach_x + 1): the mean capped distance (cells) of the pixels
        ``u``, ``v`` shifted by ``around`` (dx, dy cells, at most half the image) and each
        shift to ``reach`` (reach_x, reach_y cells: half the image, the default, or at most
        ``_ROLL_REACH``)."""
        f = _COARSE
        inside = (u >= 0) & (v >= 0) & (u < self.cols * f) & (v < self.rows * f)
        counts = np.bincount((v[inside] // f) * self.cols + u[inside] // f, minlength=self.rows * self.cols).astype(np.float32).reshape(self.rows, self.cols)
        rx, ry = reach or (self.rx, self.ry)
        y0, x0 = self.margin_y + around[1] - ry, self.margin_x + around[0] - rx
        window = self.padded[y0:y0 + self.rows + 2 * ry, x0:x0 + self.cols + 2 * rx]
        # A point that left the image counts as the cap, as in the fine look.
        return (cv2.matchTemplate(window, counts, cv2.TM_CCORR) + self.cap * float((~inside).sum())) / len(u)


def _coarse_places(means: np.ndarray, around: tuple[int, int], reach: tuple[int, int], count: int) -> list[tuple[float, int, int]]:
    """The ``count`` best (mean, dx, dy px) of :meth:`_CoarseLook.means` (with its ``around``
    and ``reach``), each at least 3 cells from the others."""
    means = means.copy()
    picked = []
    for _ in range(count):
        y, x = np.unravel_index(int(np.argmin(means)), means.shape)
        picked.append((float(means[y, x]), (int(x) - reach[0] + around[0]) * _COARSE, (int(y) - reach[1] + around[1]) * _COARSE))
        means[max(0, y - 3):y + 4, max(0, x - 3):x + 4] = np.inf
    return picked


def _coarse_candidates(steps: _Steps, edges: np.ndarray, centre: tuple[float, float]) -> list[tuple[int, int, float, float]]:
    """Where (dx, dy px, roll deg, scale) the coarse look finds the steps nearest the image's
    edges: its 3 best shifts to half the image without a turn, and its 2 best with a roll of
    ``_ROLLS_DEG`` or a scale of ``_SCALES`` (shifts to ``_ROLL_REACH`` cells around no shift
    and, where it lies farther, around the best unturned one)."""
    look = _CoarseLook(edges)
    flat = _coarse_places(look.means(steps.u, steps.v), (0, 0), (look.rx, look.ry), 3)
    best_cell = (flat[0][1] // _COARSE, flat[0][2] // _COARSE)
    # Around the best unrolled place too where it lies outside half the rolled look's reach.
    arounds = [(0, 0)] + ([best_cell] if max(abs(best_cell[0]), abs(best_cell[1])) > _ROLL_REACH // 2 else [])
    turned: list[tuple[float, int, int, float, float]] = []
    for roll, scale in [(r, 1.0) for r in _ROLLS_DEG] + [(0.0, s) for s in _SCALES]:
        u, v = _rolled(steps.u, steps.v, centre, roll, scale)
        for around in arounds:
            m, dx, dy = _coarse_places(look.means(u, v, around, (_ROLL_REACH, _ROLL_REACH)), around, (_ROLL_REACH, _ROLL_REACH), 1)[0]
            turned.append((m, dx, dy, roll, scale))
    turned.sort()
    return [(dx, dy, 0.0, 1.0) for _, dx, dy in flat] + [(dx, dy, roll, scale) for _, dx, dy, roll, scale in turned[:2]]


def _check(steps: _Steps, image: _ImageEdges, search_px: int, centre: tuple[float, float]) -> CalibrationCheck:
    distance = image.distance
    h, w = distance.shape
    # Capped there: a point with no edge near (a step the image does not show) weighs the same
    # at any shift, and one shifted out of the image counts as that far off.
    cap = np.float32(search_px)

    def distances_at(dx: int, dy: int, u: np.ndarray = steps.u, v: np.ndarray = steps.v) -> np.ndarray:
        uu, vv = u + dx, v + dy
        inside = (uu >= 0) & (uu < w) & (vv >= 0) & (vv < h)
        d = np.full(len(u), cap, np.float32)
        d[inside] = np.minimum(distance[vv[inside], uu[inside]], cap)
        return d

    shifts = [(dx, dy) for dy in range(-search_px, search_px + 1) for dx in range(-search_px, search_px + 1)]
    # The best shift by the capped mean (the median moves in the distance transform's steps of
    # 0.4-1 px); of equal ones the smallest (so a fitting calibration reads 0, 0).
    shift_means = [float(distances_at(dx, dy).mean()) for dx, dy in shifts]
    best = shifts[min(range(len(shifts)), key=lambda i: (round(shift_means[i], 4), np.hypot(*shifts[i])))]
    # Beyond the search, on a sample of the points, a row of shifts at a time over the capped
    # distances padded by the reach (9409 shifts at the default 8 px).
    k = max(1, len(steps.u) // 500)
    us, vs = steps.u[::k], steps.v[::k]
    reach = _reach(search_px)
    padded = np.full((h + 2 * reach, w + 2 * reach), cap, np.float32)
    padded[reach:reach + h, reach:reach + w] = np.minimum(distance, cap)
    offsets = np.arange(-reach, reach + 1)
    columns = us[None, :] + offsets[:, None] + reach
    means = np.stack([padded[(vs + dy + reach)[None, :], columns].mean(axis=1) for dy in offsets])  # (dy, dx)
    dyy, dxx = np.meshgrid(offsets, offsets, indexing="ij")
    i = np.unravel_index(int(np.argmin(np.round(means, 4) + 1e-9 * np.hypot(dxx, dyy))), means.shape)
    beyond, roll, scale, beyond_mean = (int(dxx[i]), int(dyy[i])), 0.0, 1.0, float(means[i])
    # Farther still (to half the image) and with the image turned: the coarse look's best
    # places, each searched around at full resolution on the same sample.
    around_x, around_y = (a.reshape(-1, 1) for a in np.meshgrid(np.arange(-_COARSE, _COARSE + 1), np.arange(-_COARSE, _COARSE + 1)))

    def search_around(cx: int, cy: int, turns: list[tuple[float, float]]) -> None:
        """Every shift within _COARSE px of (cx, cy) with each (roll, scale) of ``turns``;
        keeps the best in ``beyond``, ``roll``, ``scale``, ``beyond_mean``."""
        nonlocal beyond, roll, scale, beyond_mean
        for rr, ss in turns:
            ur, vr = _rolled(us, vs, centre, rr, ss)
            uu, vv = ur[None, :] + cx + around_x, vr[None, :] + cy + around_y  # (shifts, points)
            inside = (uu >= 0) & (uu < w) & (vv >= 0) & (vv < h)
            place_means = np.where(inside, np.minimum(distance[np.clip(vv, 0, h - 1), np.clip(uu, 0, w - 1)], cap), cap).mean(axis=1)
            j = int(np.argmin(place_means))
            if place_means[j] < beyond_mean - 1e-4:
                beyond, roll, scale, beyond_mean = (cx + int(around_x[j, 0]), cy + int(around_y[j, 0])), rr, ss, float(place_means[j])

    for cx, cy, r, sc in _coarse_candidates(steps, image.edges, centre):
        if r:
            search_around(cx, cy, [(float(r + d), sc) for d in _ROLL_STEPS])
        elif sc != 1:
            search_around(cx, cy, [(0.0, float(sc + d)) for d in _SCALE_STEPS])
        elif max(abs(cx), abs(cy)) > reach - _COARSE:  # nearer, the look above has been there
            search_around(cx, cy, [(0.0, 1.0)])
    # Polished together (the coarse look tries a roll and a scaling one at a time, a camera
    # can be both rolled and moved along its axis): the scaling at the best place's roll, then
    # the roll at that scaling.
    search_around(*beyond, [(roll, float(scale + d)) for d in np.arange(-0.03, 0.0301, 0.0025)])
    search_around(*beyond, [(float(roll + d), scale) for d in np.arange(-0.25, 0.26, 0.125)])
    # Far from the search's best: somewhere more than 2 px from where the best puts the points.
    ur, vr = _rolled(us, vs, centre, roll, scale)
    far = float(np.max(np.hypot(ur + beyond[0] - us - best[0], vr + beyond[1] - vs - best[1]))) > 2
    # Better by a tenth of a pixel at least (a right fit's capped mean is 1.1-1.3 px, one on
    # other edges' 1.5-2 or more): not a near tie of a repeating pattern; and on edges enough.
    better = (far and beyond_mean < means[best[1] + reach, best[0] + reach] - 0.1
              and float(np.mean(distances_at(beyond[0], beyond[1], ur, vr) <= 2)) >= _EVIDENCE)
    at_best = distances_at(*best)
    return CalibrationCheck(float(np.median(distances_at(0, 0))), best, float(np.median(at_best)), int(len(steps.u)), float(np.mean(at_best <= 2)),
                            beyond if better else None, roll if better else 0.0, scale if better else 1.0)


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
    they land and for every integer shift within ``search_px`` pixels, and on a sample of them
    for every shift to ``max(2 search_px + 8, 48)`` px and, at a quarter of the resolution, to
    half the image and with the image turned by up to 4 deg or scaled by up to 3 % about its
    principal point (:attr:`CalibrationCheck.better_beyond_px`,
    :attr:`CalibrationCheck.better_roll_deg`, :attr:`CalibrationCheck.better_scale`).
    Needs an image that shows edges (under very dark light use ``DLED()`` as ``edges``).
    Raises InvalidInputError for a registered cloud (identity ``T_cam_sensor``, the same grid:
    there is nothing to check) or when too few steps land in the image."""
    _validated(scene, search_px, jump_fraction)
    image = _image_edges(scene, edges)
    return _check(_landing(scene, _step_points(scene, jump_fraction), scene.T_cam_sensor), image, search_px, _principal_point(scene))


@equal_by_value
@dataclass(frozen=True)
class CalibrationFit:
    """What :func:`fit_calibration` found.

    Attributes
    ----------
    T_cam_sensor : (4, 4) ndarray
        The fitted sensor -> camera transform (the scene's units).
    before, after : CalibrationCheck
        :func:`check_calibration` with the scene's ``T_cam_sensor`` and with the fitted one (at
        the fit's ``search_px``).
    moved_px : float
        How far (pixels, mean) the fit moves the steps' points in the image.
    camera_moved : float
        How far the fit moves the camera's centre relative to the sensor (the scene's units).
    camera_turned_deg : float
        How far it turns the camera (degrees).
    pairs : int
        Step points paired with an image edge pixel in the last round of the fit (for a
        calibration kept as given: those within 2 px of an edge at the check's best shift).
    at_search_limit : bool
        The shift the fit started from (:attr:`before`'s best, or its
        :attr:`~CalibrationCheck.better_beyond_px`) lies within 8 px of half the image on an
        axis, its turn (:attr:`~CalibrationCheck.better_roll_deg`) at 4.5 deg or more (the
        look tries 4, searched around and polished to 5) or its scaling
        (:attr:`~CalibrationCheck.better_scale`) 3.5 % or more from 1: the camera may be off
        by more, and the fit catch on other edges.
    fits : bool
        The fit started inside what the check looks at (not :attr:`at_search_limit`), the fitted
        calibration reads as fitting (:attr:`CalibrationCheck.consistent`), its steps land
        a median of at most 1.5 px from the image's edges (or 0.75 of the spacing of the
        cloud's points in the image, where that is more; a right fit lands them 1.0 px away on
        the simulated bins, whose cloud points land 2 px apart) and at least 0.7 of them within
        2 px (:attr:`CalibrationCheck.near_share`; right fits 0.81-0.95 there, fits caught on
        other edges 0.47-0.62). True also for a calibration that reads as fitting as given:
        it is kept (:attr:`moved_px` 0).

    The split of a correction into moving and turning the camera is weakly determined (at a
    metre, 3 mm across moves the image about as 0.17 deg does); where the steps' points land,
    which is what boundary points need, is not, where they spread over the image (in a small
    image, a quarter of the bin, a fit has moved the camera 23 mm and landed the cloud's other
    points 6 px off).
    """

    T_cam_sensor: np.ndarray = field(repr=False)
    before: CalibrationCheck
    after: CalibrationCheck
    moved_px: float
    camera_moved: float
    camera_turned_deg: float
    pairs: int
    fits: bool
    at_search_limit: bool = field(repr=False)

    def summary(self, units: str = "mm") -> str:
        if self.fits and self.moved_px == 0 and self.after == self.before:
            return f"{self.before.summary()}: kept as given, nothing to fit"
        head = (f"the fit moves the cloud's depth steps {self.moved_px:.1f} px in the image (the camera {self.camera_moved:.2f} {units} "
                f"and {self.camera_turned_deg:.2f} deg against T_cam_sensor as given): median {self.before.median_px:.1f} -> {self.after.median_px:.1f} px")
        if self.fits and self.before.better_scale != 1:
            return (f"{head}; the fitted calibration fits, but the steps were scaled in the image ({self.before.better_scale:.4f}): "
                    f"if the camera did not move along its axis, K's focal length is off, which a fit of T_cam_sensor cannot put right "
                    f"(the steps land, the rest of the cloud may not: check K)")
        if self.fits:
            return f"{head}; the fitted calibration fits"
        if self.at_search_limit:
            return (f"{head}; not a fit: the check's best place lies at the limit of what it looks at (half the image, a turn of 4.5 deg "
                    f"or a scaling of 3.5 % about the principal point): the camera may be off by more")
        return f"{head}; the fitted calibration does not fit either"


def _landing_moves(scene: Scene, points: np.ndarray, T_from: np.ndarray, T_to: np.ndarray) -> np.ndarray:
    """(N, 2): how far (du, dv px) each of ``points`` (sensor frame) lands in the image with
    ``T_to`` from where it lands with ``T_from`` (unrounded projections)."""
    pts = points.astype(np.float64).reshape(-1, 1, 3)

    def land(T: np.ndarray) -> np.ndarray:
        return cv2.projectPoints(pts, cv2.Rodrigues(T[:3, :3])[0], T[:3, 3], scene.K, scene.dist)[0].reshape(-1, 2)

    return land(T_to) - land(T_from)


def _camera_centre(T: np.ndarray) -> np.ndarray:
    return -T[:3, :3].T @ T[:3, 3]


#: The least share of the steps' points within 2 px of an edge that a fit must leave: right
#: fits leave 0.81-0.95 on the simulated bins (light A and D), fits caught on other edges
#: 0.47-0.62.
_FIT_SHARE = 0.7


def _fit_from(points: np.ndarray, rvec: np.ndarray, tvec: np.ndarray, image: _ImageEdges, nearest: np.ndarray, K: np.ndarray, dist: np.ndarray,
              search_px: int, rounds: int) -> tuple[np.ndarray, np.ndarray, int, float]:
    """Rounds of pairing the step ``points`` that land in the image with their nearest edge
    pixel (farther than a bound shrinking from ``search_px`` to 2 px: left out) and
    ``solvePnP`` on the pairs, from the pose (``rvec``, ``tvec``): the pose, the last round's
    pairs, and how many of the points land within 2 px of an edge at the pose."""
    h, w = image.distance.shape

    def near(bound: float) -> tuple[np.ndarray, np.ndarray]:
        """The points within ``bound`` px of an edge at the pose, and their pixels."""
        front = points @ cv2.Rodrigues(rvec)[0][2] + tvec[2, 0] > 0
        uv, _ = cv2.projectPoints(points.reshape(-1, 1, 3), rvec, tvec, K, dist)
        pix = np.round(uv.reshape(-1, 2)).astype(np.int64)
        inside = front & (pix[:, 0] >= 0) & (pix[:, 0] < w) & (pix[:, 1] >= 0) & (pix[:, 1] < h)
        keep = np.zeros(len(points), bool)
        keep[inside] = image.distance[pix[inside, 1], pix[inside, 0]] <= bound
        return keep, pix

    pairs = 0
    for i in range(rounds):
        keep, pix = near(max(2.0, search_px / 2.0 ** (i / 2)))
        pairs = int(keep.sum())
        if pairs < 50:
            break
        target = np.divmod(nearest[pix[keep, 1], pix[keep, 0]], w)
        image_points = np.stack([target[1], target[0]], axis=1).astype(np.float64)
        ok, r_new, t_new = cv2.solvePnP(points[keep], image_points, K, dist, rvec.copy(), tvec.copy(), useExtrinsicGuess=True, flags=cv2.SOLVEPNP_ITERATIVE)
        if not ok:
            break
        step = float(np.linalg.norm(r_new - rvec)) * K[0, 0] + float(np.linalg.norm(t_new - tvec)) * K[0, 0] / float(np.median(points[:, 2]))
        rvec, tvec = r_new, t_new
        if step < 0.01 and search_px / 2.0 ** (i / 2) <= 2.0:  # the pose moves the image by under 0.01 px
            break
    return rvec, tvec, pairs, int(near(2.0)[0].sum())


def fit_calibration(
    scene: Scene,
    edges: EdgeDetector | None = None,
    *,
    search_px: int = 16,
    jump_fraction: float = 0.01,
    rounds: int = 30,
) -> CalibrationFit:
    """Fit ``scene``'s ``T_cam_sensor`` so that the cloud's depth steps land on the image's
    edges (``K`` and ``dist`` are taken as given), for a camera that moved on its mount.

    A calibration that the check reads as fitting is kept as given. Otherwise the fit starts
    where :func:`check_calibration`'s best shift (or its better shift and turn beyond the
    search) puts the steps (the camera turned by that many pixels, rolled, and moved along its
    axis for a scaling), and from the calibration as given; from each, rounds of pairing each step point that lands in the image
    with the nearest image edge pixel (pairs farther than a bound that shrinks from
    ``search_px`` to 2 px left out: steps the image does not show) and OpenCV's ``solvePnP``
    (Levenberg-Marquardt from the current pose) on the pairs, for up to ``rounds`` rounds or
    until the pose stops moving; the one that leaves more of the steps on edges is kept.
    Arguments and errors as :func:`check_calibration`'s; the result's
    :attr:`CalibrationFit.after` is the check of the fitted calibration. A scaling of the
    steps in the image may be a focal length off in ``K`` rather than a camera moved along its
    axis: the fit moves the camera and lands the steps, not the rest of the cloud (a focal
    length 2 % short: the steps within a pixel, the cloud 2-3 px off); the summary says so."""
    _validated(scene, search_px, jump_fraction)
    whole(rounds, "rounds", 1, 1000)
    image = _image_edges(scene, edges)
    step_points = _step_points(scene, jump_fraction)
    steps = _landing(scene, step_points, scene.T_cam_sensor)
    before = _check(steps, image, search_px, _principal_point(scene))
    K, dist = scene.K, scene.dist
    h, w = image.distance.shape
    T_given = scene.T_cam_sensor
    if before.consistent:
        # Nothing to fit: a fit lands the points within about a pixel of a right calibration
        # (0.8-1.2 px on the simulated bins), no closer than the check's own 2 px.
        return CalibrationFit(T_given.copy(), before, before, 0.0, 0.0, 0.0, int(round(before.near_share * before.step_points)), True, False)
    # The check's place as a small move of the camera: turning it by (-dy / fy, dx / fx, 0)
    # rad moves a point's image by about (dx, dy) px; a turn of the image about its principal
    # point is a roll about its axis (the check turns the image first, then shifts it); a
    # scaling by s, a move along the axis by (1 - 1 / s) of the steps' median depth, where it
    # moves the points more than the shift does (with a far shift it is the turn's
    # perspective: a camera turned 6 deg reads a scaling of 0.9925).
    dx, dy = before.better_beyond_px or before.best_shift_px
    shift, _ = cv2.Rodrigues(np.array([-dy / K[1, 1], dx / K[0, 0], 0.0]))
    roll, _ = cv2.Rodrigues(np.array([0.0, 0.0, np.radians(before.better_roll_deg)]))
    turn = shift @ roll
    depth = float(np.median(steps.points @ T_given[2, :3] + T_given[2, 3]))
    start_t = (turn @ T_given[:3, 3]).reshape(3, 1)
    corner = float(np.hypot(max(K[0, 2], w - K[0, 2]), max(K[1, 2], h - K[1, 2])))
    if abs(before.better_scale - 1) * corner > np.hypot(dx, dy):
        start_t[2, 0] += depth * (1 / before.better_scale - 1)
    starts = [(cv2.Rodrigues(turn @ T_given[:3, :3])[0], start_t)]
    if (dx, dy) != (0, 0) or before.better_roll_deg or before.better_scale != 1:
        # And from the calibration as given: a fit from a best shift that means nothing (a
        # camera moved in a way the check does not try) can settle on other edges.
        starts.append((cv2.Rodrigues(T_given[:3, :3])[0], T_given[:3, 3].reshape(3, 1).copy()))
    # All the steps' points, not only those that land in the image as given: for a camera
    # turned far, those that come into the image as the fit goes on pin it on their side too.
    nearest = image.nearest()
    fitted = [_fit_from(step_points, rvec, tvec, image, nearest, K, dist, search_px, rounds) for rvec, tvec in starts]
    rvec, tvec, pairs, _ = max(fitted, key=lambda f: f[3])  # the most of the steps within 2 px of an edge
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(rvec)[0]
    T[:3, 3] = tvec.reshape(3)
    after = _check(_landing(scene, step_points, T), image, search_px, _principal_point(scene))
    moved_px = float(np.linalg.norm(_landing_moves(scene, steps.points, T_given, T), axis=1).mean())
    turned = np.degrees(np.linalg.norm(cv2.Rodrigues(T[:3, :3] @ T_given[:3, :3].T)[0]))
    spacing_px = max(scene.image.shape[0] / scene.cloud.shape[0], scene.image.shape[1] / scene.cloud.shape[1])
    # The coarse look saw two cells short of half the image, turns to 4 deg and scalings to
    # 3 % (searched around and polished a little farther, where a place is not trusted).
    at_limit = (abs(dx) >= _coarse_reach(w) - 2 * _COARSE or abs(dy) >= _coarse_reach(h) - 2 * _COARSE
                or abs(before.better_roll_deg) >= max(_ROLLS_DEG) + 0.5 or round(abs(before.better_scale - 1), 6) >= 0.035)
    fits = (not at_limit and after.consistent and after.median_px <= max(1.5, 0.75 * spacing_px)
            and after.near_share >= _FIT_SHARE)
    return CalibrationFit(T, before, after, moved_px, float(np.linalg.norm(_camera_centre(T) - _camera_centre(T_given))), float(turned), pairs, fits, at_limit)
