"""PPF-MEAM end to end: edges in the 2D image -> boundary points of the 3D cloud -> tangent
lines -> B2B-TL matching against a MEAM model -> ranked poses (model -> sensor and camera)."""

from __future__ import annotations

import functools
import logging
import re
import threading
import time
import typing
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field, fields, replace
from typing import Any, Protocol

import cv2
import numpy as np
import trimesh
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation
from threadpoolctl import ThreadpoolController

from . import _core
from ._records import equal_by_value, finite_or_null
from ._validate import InvalidInputError, as_directions, as_intrinsics, as_matrix, as_points, as_rigid, as_threads, check_fields, check_gray, check_levels, finite_rows, flag, fraction, in_range, is_number, length_unit, positive, whole
from .meam import seen_share
from .mesh import checked_mesh, even_surface_samples
from .model import MAX_RESULTS, MAX_SUPPRESSED_ALPHA_BINS, MatchConfig, MatchResult, PPFModel
from .pointcloud import MAX_TANGENT_K, dominant_planes, estimate_normals_organized, _grid_edges, sample_edge_points, voxel_downsample

__all__ = ["MAX_REGION_EXTENT", "RegionOfInterest", "Scene", "EdgeDetector", "CannyEdges", "CloudEdges", "boundary_points", "EstimatorConfig", "Estimate", "PoseEstimator", "check_model_fits"]

logger = logging.getLogger(__name__)

#: The largest half extent, and distance of its centre from the sensor, a region of interest
#: may have, in any of the scene's units: a kilometre in micrometres (the smallest). A box of
#: 1e300 held every point (float32's arithmetic makes it infinite) and searched as no region.
MAX_REGION_EXTENT = 1e9


@equal_by_value
@dataclass(frozen=True)
class RegionOfInterest:
    """A box in the sensor frame, e.g. the inside of the bin: only points in it are searched.

    ``T_sensor_roi`` (4x4) places the box's centre and axes in the sensor frame;
    ``half_extents`` (3,) are its half sizes along those axes, in the scene's units, each in
    (0, ``MAX_REGION_EXTENT`` = 1e9] (the centre within 1e9 of the sensor too). Set it a
    few millimetres inside the bin's walls and above its floor so that they drop out."""

    T_sensor_roi: np.ndarray = field(repr=False)
    half_extents: np.ndarray

    def __post_init__(self) -> None:
        T = as_rigid(self.T_sensor_roi, "T_sensor_roi")
        h = as_matrix(self.half_extents, "half_extents", (3,))
        if not ((h > 0) & (h <= MAX_REGION_EXTENT)).all():
            raise InvalidInputError(f"`half_extents` must be 3 positive lengths of at most {MAX_REGION_EXTENT:.0e} (scene units), got {self.half_extents!r}")
        if np.abs(T[:3, 3]).max() > MAX_REGION_EXTENT or np.linalg.norm(T[:3, 3]) > MAX_REGION_EXTENT:  # the first spares the norm an overflow
            raise InvalidInputError(f"`T_sensor_roi` places the box's centre at {T[:3, 3].tolist()}: more than {MAX_REGION_EXTENT:.0e} (scene units) from the sensor")
        object.__setattr__(self, "T_sensor_roi", T)
        object.__setattr__(self, "half_extents", h)

    @classmethod
    def from_json(cls, d: dict) -> RegionOfInterest:
        if not isinstance(d, dict) or not {"T_sensor_roi", "half_extents"} <= set(d):
            raise InvalidInputError(f"a region of interest needs \"T_sensor_roi\" (4 x 4) and \"half_extents\" (3), got {d!r:.200}")
        return cls(d["T_sensor_roi"], d["half_extents"])

    def to_json(self) -> dict:
        return {"T_sensor_roi": self.T_sensor_roi.tolist(), "half_extents": self.half_extents.tolist()}

    def contains(self, points: np.ndarray) -> np.ndarray:
        """Boolean mask of the (..., 3) points inside the box (NaN points are outside)."""
        if getattr(points, "shape", (0,))[-1:] != (3,) or not (np.issubdtype(points.dtype, np.floating) or np.issubdtype(points.dtype, np.integer)):
            raise InvalidInputError(f"`points` must be (..., 3) real numbers, got {getattr(points, 'shape', type(points))} {getattr(points, 'dtype', '')}")
        T = np.linalg.inv(self.T_sensor_roi)
        # Column by column in float32: a 1280 x 1024 cloud in a few ms (NaN compares False).
        p = np.asarray(points, dtype=np.float32)
        R, t, h = T[:3, :3].astype(np.float32), T[:3, 3].astype(np.float32), self.half_extents.astype(np.float32)
        inside = np.ones(p.shape[:-1], dtype=bool)
        with np.errstate(invalid="ignore"):
            for k in range(3):
                local = p[..., 0] * R[k, 0] + p[..., 1] * R[k, 1] + p[..., 2] * R[k, 2] + t[k]
                inside &= np.abs(local) <= h[k]
        return inside


@equal_by_value
@dataclass(frozen=True)
class Scene:
    """One capture: a 2D image, an organized 3D cloud and the calibration between them.

    Attributes
    ----------
    image : (H, W) uint8 or float in [0, 1], or (H, W, 3) uint8 BGR
    cloud : (H', W', 3) float32, sensor frame, NaN = no data, in ``units``; a point at
        exactly (0, 0, 0), as some sensors write for no data, is no data too
    K : (3, 3) camera intrinsics; dist : (5,) OpenCV distortion (k1, k2, p1, p2, k3)
    T_cam_sensor : (4, 4) maps sensor coordinates to camera coordinates (identity when the
        cloud is registered to the image)
    units : length unit of the cloud, e.g. "mm"
    roi : optional :class:`RegionOfInterest` (the bin's inside); points outside are ignored
    """

    image: np.ndarray = field(repr=False)
    cloud: np.ndarray = field(repr=False)
    K: np.ndarray = field(repr=False)
    dist: np.ndarray = field(default_factory=lambda: np.zeros(5), repr=False)
    T_cam_sensor: np.ndarray = field(default_factory=lambda: np.eye(4), repr=False)
    units: str = "mm"
    roi: RegionOfInterest | None = None

    def __post_init__(self) -> None:
        img = self.image
        if not isinstance(img, np.ndarray) or img.ndim not in (2, 3) or (img.ndim == 3 and img.shape[2] != 3):
            raise InvalidInputError(f"`image` must be (H, W) gray or (H, W, 3) colour, got {getattr(img, 'shape', type(img))}")
        if img.shape[0] == 0 or img.shape[1] == 0:
            raise InvalidInputError(f"`image` is empty: shape {img.shape}")
        check_levels(img, "image")
        c = self.cloud
        if not isinstance(c, np.ndarray) or c.ndim != 3 or c.shape[2] != 3 or not np.issubdtype(c.dtype, np.floating):
            got = f"shape {c.shape}, dtype {c.dtype}" if isinstance(c, np.ndarray) else type(c).__name__
            raise InvalidInputError(f"`cloud` must be an organized (H, W, 3) float array, got {got}")
        c = np.ascontiguousarray(c, dtype=np.float32)  # the core's type; float64, float16 and byte-swapped floats too
        # Sensors that write (0, 0, 0) for no data: no surface lies at the sensor's own centre.
        # Kept as points, they would pull normals, boundary points and votes to the origin.
        at_origin = ~c.any(axis=-1)
        if at_origin.any():
            c = c.copy() if np.may_share_memory(c, self.cloud) else c
            c[at_origin] = np.nan
        if not finite_rows(c).any():
            raise InvalidInputError("`cloud` has no valid point (all NaN or (0, 0, 0))")
        K = as_intrinsics(self.K)
        # K in this image's pixels: a lens as wide as a fisheye has a focal length of a third of
        # the image's width, and the principal point lies in the image (a placeholder eye(3),
        # or the K of the full frame for a crop or a scaled copy, would land every point wrong).
        h, w = img.shape[:2]
        # (A focal length of 100 image widths sees a field of 0.6 degrees: no bin camera.)
        if not 0.1 * max(h, w) <= min(K[0, 0], K[1, 1]) <= max(K[0, 0], K[1, 1]) <= 100 * max(h, w) or not (0 <= K[0, 2] <= w and 0 <= K[1, 2] <= h):
            raise InvalidInputError(f"`K` (fx {K[0, 0]:g}, fy {K[1, 1]:g}, principal point ({K[0, 2]:g}, {K[1, 2]:g})) is not in the pixels of this "
                                    f"{w} x {h} image: focal lengths under a tenth of its size or over 100 times it, or a principal point outside it "
                                    f"(a placeholder K, or the K of another image size?)")
        T = as_rigid(self.T_cam_sensor, "T_cam_sensor")
        object.__setattr__(self, "T_cam_sensor", T)
        object.__setattr__(self, "dist", as_matrix(self.dist, "dist", (5,)))
        object.__setattr__(self, "units", length_unit(self.units))
        if self.roi is not None and not isinstance(self.roi, RegionOfInterest):
            raise InvalidInputError(f"`roi` must be a RegionOfInterest or None, got {type(self.roi).__name__}")
        if self.registered and c.shape[:2] != img.shape[:2]:
            raise InvalidInputError(f"`cloud` {c.shape[:2]} and `image` {img.shape[:2]} differ in size but no calibration (T_cam_sensor) relates them")
        # The camera sees only what lies in front of it: a cloud mostly behind it has its z axis
        # flipped, or T_cam_sensor inverted (every point: about a millisecond a frame).
        z = c.reshape(-1, 3) @ T[2, :3].astype(np.float32) + np.float32(T[2, 3])
        z = z[~np.isnan(z)]
        behind = float(np.mean(z <= 0)) if len(z) else 0.0
        if behind > 0.5:
            moved = not np.allclose(T, np.eye(4))
            raise InvalidInputError(f"`cloud`: {behind:.0%} of its points lie behind the camera (z <= 0 in the "
                                    f"camera frame{', after T_cam_sensor' if moved else ''}): is the cloud's z axis flipped, or T_cam_sensor inverted?")
        object.__setattr__(self, "cloud", c)
        object.__setattr__(self, "K", K)

    @property
    def registered(self) -> bool:
        """The cloud lies on the image grid (same pixels, identity extrinsic, no distortion)."""
        return bool(np.allclose(self.T_cam_sensor, np.eye(4)) and not np.any(self.dist))

    def gray(self) -> np.ndarray:
        img = _eight_bit(self.image)
        return cv2.cvtColor(img, cv2.COLOR_BGR2GRAY) if img.ndim == 3 else img


def _alpha_bins(d_angle_deg: float) -> int:
    """The alpha bins a model of ``d_angle_deg`` has, as the core counts them (in float32:
    round(2 pi / d_angle), d_angle in radians)."""
    f = np.float32
    return int(np.floor(f(2 * np.pi) / (f(d_angle_deg) * (f(np.pi) / f(180.0))) + f(0.5)))


def _eight_bit(img: np.ndarray) -> np.ndarray:
    """uint8 as it is; float levels in [0, 1] rounded to 0-255."""
    return img if img.dtype == np.uint8 else np.clip(np.round(img * 255), 0, 255).astype(np.uint8)


class EdgeDetector(Protocol):
    """Anything that turns a gray uint8 image into a boolean edge map of the same size."""

    def __call__(self, gray: np.ndarray) -> np.ndarray: ...


@dataclass(frozen=True)
class CannyEdges:
    """OpenCV Canny with fixed thresholds (PPF-MEAM's 2D edge front end; no re-tuning per light).

    ``low`` / ``high`` are hysteresis thresholds on the 3x3 Sobel gradient magnitude of the
    8-bit image (L1 norm), as ``cv2.Canny`` takes them."""

    low: float = 50.0
    high: float = 100.0

    def __post_init__(self) -> None:
        # The 3x3 Sobel's L1 magnitude on 8-bit levels peaks at 6 x 255 = 1530 (a corner): above
        # that, no edge. (OpenCV swaps a low above the high, as here.)
        for name in ("low", "high"):
            object.__setattr__(self, name, in_range(getattr(self, name), name, 0, 1530, owner="CannyEdges"))

    def __call__(self, gray: np.ndarray) -> np.ndarray:
        check_gray(gray)
        # Float levels in [0, 1] become the 8-bit ones Canny's thresholds are in.
        return cv2.Canny(_eight_bit(gray), self.low, self.high) > 0


def _as_detector(detector: Any) -> EdgeDetector:
    if not callable(detector):
        raise InvalidInputError(f"`edges` must be an edge detector (called with a gray image, e.g. CannyEdges() or DLED()), got {detector!r:.80}")
    return detector


def edge_map(detector: EdgeDetector, gray: np.ndarray) -> np.ndarray:
    """``detector``'s boolean edge map of ``gray``, checked to be the image's size and a map of
    edges: bool, or numbers that are all 0 and 1 or 0 and 255 (as ``cv2.Canny`` gives). Other
    values (a probability map, NaN) would all read as edges."""
    raw = np.asarray(_as_detector(detector)(gray))
    if raw.shape != gray.shape:
        raise InvalidInputError(f"`edges`: the edge detector {detector!r:.60} gave a map of shape {raw.shape} for an image of {gray.shape}")
    if raw.dtype != bool:
        on = raw.max(initial=0) if np.issubdtype(raw.dtype, np.number) and not np.iscomplexobj(raw) else None
        if on is None or not (on in (1, 255) or on == 0) or not ((raw == 0) | (raw == on)).all():
            raise InvalidInputError(f"`edges`: the edge detector {detector!r:.60} gave a map of {raw.dtype} that is not an edge map"
                                    " (bool, or only 0 and 1, or 0 and 255; threshold a probability map first)")
    return raw.astype(bool, copy=False)


def boundary_points(scene: Scene, edges: np.ndarray, *, band_px: int | None = None, depth_tolerance: float | None = None) -> np.ndarray:
    """3D points (sensor frame) of the cloud that lie on edge pixels and are seen by the camera.

    Registered clouds: the points at edge pixels. Otherwise every valid point is projected into
    the image (with distortion) and kept when it lands within ``band_px`` of an edge pixel
    (default: the image pixels per cloud pixel, at least 1). Either way a point is kept only
    when it is the foreground there: no point nearer the camera by more than ``depth_tolerance``
    (cloud units; default 1 % of its depth) lands within ``band_px`` of it. So an edge pixel on
    a part's outline takes the part's points, not the floor's just beside it.
    """
    if band_px is not None:
        whole(band_px, "band_px", 0, 64)
    return _points_on_edges(_camera_view(scene, band_px), scene, edges, depth_tolerance)


@dataclass(frozen=True)
class _CameraView:
    """The cloud as the camera sees it: its valid points that land in the image (sensor
    frame, float64), the cell of the cloud's grid each comes from and the pixel it lands on
    (flat indices), its depth from the camera, and per pixel the depth of the nearest point
    landing within ``band_px`` of it (inf where none does). Built once per scene: the
    boundary points, the cloud's edges and the free-space check share it."""

    points: np.ndarray
    cells: np.ndarray
    flat: np.ndarray
    depth: np.ndarray
    nearest: np.ndarray
    band_px: int


def _camera_view(scene: Scene, band_px: int | None) -> _CameraView:
    """``band_px`` None: the image pixels per cloud pixel (0 for a registered cloud), how far
    apart the cloud's points land in the image."""
    cloud = scene.cloud  # float32 (the Scene's)
    h, w = scene.image.shape[:2]
    cells = np.flatnonzero(finite_rows(cloud).reshape(-1))
    pts = cloud.reshape(-1, 3)[cells].astype(np.float64)
    if scene.registered:
        flat, depth = cells, pts[:, 2]
        band_px = 0 if band_px is None else band_px
    else:
        T = scene.T_cam_sensor
        pc = pts @ T[:3, :3].T + T[:3, 3]
        front = pc[:, 2] > 0
        pts, pc, cells = pts[front], pc[front], cells[front]
        flat, inside = _pixels(pc, scene.K, scene.dist, (h, w))
        pts, cells, flat, depth = pts[inside], cells[inside], flat[inside], pc[inside, 2]
        if band_px is None:
            band_px = max(1, int(np.ceil(max(h / cloud.shape[0], w / cloud.shape[1]))))
    zbuf = np.full(h * w, np.inf)
    np.minimum.at(zbuf, flat, depth)
    nearest = _nearest_within(zbuf.reshape(h, w), band_px)
    return _CameraView(pts, cells, flat, depth, nearest, band_px)


def _cloud_edge_map(scene: Scene, view: _CameraView, normals: np.ndarray, ce: CloudEdges, diameter: float, num_threads: int | None) -> np.ndarray:
    """The cloud's own edges (see :class:`CloudEdges`) as an edge map of the image's size,
    placed where ``view`` lands their points."""
    cloud = scene.cloud.astype(np.float32, copy=False)
    # The sensor's depth along its axis, as the MEAM renders take theirs; none without a normal.
    depth = np.where(finite_rows(normals), cloud[..., 2], np.float32(np.nan))
    crease_cos = float(np.cos(np.deg2rad(ce.crease_angle_deg)))
    mask = _grid_edges(cloud, normals.astype(np.float32, copy=False), depth, ce.jump_fraction * diameter, crease_cos, False, as_threads(num_threads))
    h, w = scene.image.shape[:2]
    out = np.zeros(h * w, np.uint8)
    out[view.flat[mask.reshape(-1)[view.cells]]] = 1
    # The cloud's points land about band_px apart: widening each closes the gaps of a line.
    return cv2.dilate(out.reshape(h, w), np.ones((view.band_px + 1,) * 2, np.uint8)).astype(bool)


def _median_gray(gray: np.ndarray, flat: np.ndarray) -> float:
    """The median of the uint8 image ``gray`` at the flat pixel indices ``flat``, as a
    fraction of full scale (0 when there are none)."""
    if len(flat) == 0:
        return 0.0
    counts = np.cumsum(np.bincount(gray.reshape(-1)[flat], minlength=256))
    return float(np.searchsorted(counts, (len(flat) + 1) // 2)) / 255.0


def _cloud_spacing(cloud: np.ndarray) -> float:
    """How far apart an organized cloud's points lie: the median distance between neighbours
    along its rows, both valid (NaN when no two are)."""
    step = np.linalg.norm(cloud[:, 1:] - cloud[:, :-1], axis=-1)
    step = step[np.isfinite(step)]
    return float(np.median(step)) if len(step) else float("nan")


def _points_spacing(points: np.ndarray) -> float:
    """The median distance from each of ``points`` to its nearest other one (NaN under two)."""
    if len(points) < 2:
        return float("nan")
    return float(np.median(cKDTree(points).query(points, k=2)[0][:, 1]))


def _under_spacing(setting: str, value: float, diameter: float, spacing: float, points: str, units: str) -> str:
    """Where the length ``value`` * D of ``setting`` (its class and field) is shorter than half
    the ``spacing`` the ``points`` lie apart, a clause of an empty result's reason that names it
    (a setting that small misses most neighbours: the nearest sample of a line or a grid of
    that spacing lies up to half of it, or 0.71 of it, away; the defaults are above half the
    simulated sensor's spacing, not all above the whole of it); else ''."""
    if not value * diameter < 0.5 * spacing:
        return ""
    return f"; {setting} = {value:g} D = {value * diameter:.3g} {units} is under half the {points}' spacing, {spacing:.3g} {units}: raise it"


def _projected(pc: np.ndarray, K: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """Image coordinates (u, v) of the points ``pc`` (pinhole frame, in front of it)."""
    if dist.any():
        uv, _ = cv2.projectPoints(pc.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, dist)
        return uv.reshape(-1, 2)
    return (pc / pc[:, 2:]) @ K[:2].T  # a plain pinhole: no need for OpenCV's distortion model


def _pixels(pc: np.ndarray, K: np.ndarray, dist: np.ndarray, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """The pixel (flat index into an image of ``shape``) each of the points ``pc`` (pinhole
    frame, in front of it) lands on, rounded, and whether it lands inside the image."""
    return _pixels_at(_projected(pc, K, dist), shape)


def _pixels_at(uv: np.ndarray, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_pixels` of image coordinates ``uv`` already projected."""
    uv = np.round(uv).astype(np.int64)
    h, w = shape
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
    return uv[:, 1] * w + uv[:, 0], inside


def _nearest_within(depth: np.ndarray, band_px: int) -> np.ndarray:
    """Per pixel the least of ``depth`` within ``band_px`` (float32; inf stays inf, also at
    the border, where OpenCV would pad with its largest float)."""
    kernel = np.ones((2 * band_px + 1,) * 2, np.uint8)
    return cv2.erode(depth.astype(np.float32), kernel, borderType=cv2.BORDER_CONSTANT, borderValue=np.inf)


@dataclass(frozen=True)
class _SightLines:
    """What one pinhole looks through: per pixel, the depth of the nearest cloud point it
    sees there (within ``band_px``; inf where none), and the projection of sensor-frame
    points into it (``T``: sensor -> pinhole; ``K``, ``dist``: the OpenCV model)."""

    T: np.ndarray
    K: np.ndarray
    dist: np.ndarray
    nearest: np.ndarray

    def seen_behind(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """For sensor-frame ``points``: the depth of each from the pinhole and the depth seen
        at its pixel (NaN where it lies behind the pinhole, outside the image or on a pixel
        that sees nothing)."""
        pc = points @ self.T[:3, :3].T + self.T[:3, 3]
        seen = np.full(len(pc), np.nan)
        front = np.flatnonzero(pc[:, 2] > 0)
        if len(front) == 0:
            return pc[:, 2], seen
        flat, inside = _pixels(pc[front], self.K, self.dist, self.nearest.shape)
        depth = self.nearest.reshape(-1)[flat[inside]].astype(np.float64)
        seen[front[inside]] = np.where(np.isfinite(depth), depth, np.nan)
        return pc[:, 2], seen


def _sensor_sight_lines(cloud: np.ndarray, *, max_rms_px: float = 0.25) -> _SightLines | None:
    """The organized cloud's own pinhole (column = fx X / Z + cx, row = fy Y / Z + cy, fitted
    to its valid points) and its depth, min-filtered over one cell: every cell a line of sight
    the sensor measured. None when the points do not sit on such a grid within ``max_rms_px``
    (a cloud resampled or given in another frame)."""
    finite = finite_rows(cloud)
    # Every 4th row and column is plenty for four numbers.
    rows, cols = np.nonzero(finite[::4, ::4] & (np.nan_to_num(cloud[::4, ::4, 2]) > 0))
    if len(rows) < 100:
        return None
    rows, cols = 4 * rows, 4 * cols
    p = cloud[rows, cols].astype(np.float64)
    K = np.eye(3)
    for axis, pixel in ((0, cols), (1, rows)):
        A = np.column_stack([p[:, axis] / p[:, 2], np.ones(len(p))])
        (f, c), *_ = np.linalg.lstsq(A, pixel.astype(np.float64), rcond=None)
        if not f > 0 or np.sqrt(np.mean((A @ (f, c) - pixel) ** 2)) > max_rms_px:
            return None
        K[axis, axis], K[axis, 2] = f, c
    depth = np.where(finite, cloud[..., 2], np.inf).astype(np.float32)
    return _SightLines(np.eye(4), K, np.zeros(5), _nearest_within(depth, 1))


def _points_on_edges(view: _CameraView, scene: Scene, edges: np.ndarray, depth_tolerance: float | None) -> np.ndarray:
    """:func:`boundary_points` on a scene's camera view."""
    if edges.shape != scene.image.shape[:2] or edges.dtype != bool:
        raise InvalidInputError(f"`edges` must be a boolean map of the image's size {scene.image.shape[:2]}, got {edges.shape} {edges.dtype}")
    tol = 0.01 * view.depth if depth_tolerance is None else float(depth_tolerance)
    seen = view.depth <= view.nearest.reshape(-1)[view.flat] + tol
    band = cv2.dilate(edges.astype(np.uint8), np.ones((2 * view.band_px + 1,) * 2, np.uint8)).reshape(-1) > 0
    return view.points[seen & band[view.flat]].astype(np.float32)


@dataclass(frozen=True)
class SurfaceRefinement:
    """Second stage: refine the voted poses on the surface and the outline, rescore them in
    the image, and keep one per place.

    Edge points pin a pose down only across their lines; the surface fixes the rest (a slide
    along a straight edge, a tilt about it), and the outline pins what the surface leaves free
    (a flat part's pose in its plane). Each of the best ``candidate_factor * K`` voted poses,
    and each surface hypothesis (below), is first brought onto the cloud by point-to-point
    ICP of the part's surface samples that face the sensor (within ``coarse_distance``, a
    fraction of D), then goes through ``rounds`` of one ICP of both: those samples point to
    plane onto the cloud (within ``fine_distance``) and the seen view's edge points point to
    line onto the scene's boundary points, each step fitting both at once. (Surface and edge
    ICP taken in turn undo each other's steps on a plate; on 80 simulated bins per part under
    light A, Canny, the joint ICP took the ridged plate from 44 to 61 %. A second round, with
    the facing samples and the seen view chosen again, gained nothing.) The image's edges
    may join that ICP too (``image_weight``; 0, the default, leaves them out): each edge point of the seen view is pulled,
    in the camera's image, onto the edge pixel nearest where it projects (point to line,
    within ``image_reach`` of D; the same chamfer pull as the half turns' alignment below),
    each pull weighing ``image_weight`` against a surface row's 1 (less the farther it has to
    go), its error measured in millimetres at the point's depth. The sensor's depth is blurred
    and the boundary points take their depth from it, so the surface and boundary ICP alone,
    started at an instance's true pose, turns it a few degrees off and out of line with the
    image (on the README's 20 bins, light A, Canny, drilled blocks at least half visible:
    median 4.3 degrees, 127 of 222 more than 4, their image score from 0.91 to 0.79;
    with the image's rows median 2.4 degrees, 38 more than 4, the score kept at 0.91;
    ``python benchmarks/diag_refine_drift.py``), where the right pose then loses to its half
    turn or to a wrong pose that the image likes. But the image's rows also let wrong poses
    slide onto edges that are not theirs, and the image's score, which ranks the poses, then
    tells them less well from right ones, so it is an option per part, not the default. (On
    60 other bins per part, light A, Canny, ridged plate / L bracket / pipe tee / drilled
    block: 79.3 / 99.0 / 92.7 / 97.0 % without the image's rows, 77.7 / 100.0 / 94.3 /
    97.7 % at weight 1; on the README's bins the drilled block gains in 8 of 12 cells, up to 9
    points, and the pipe tee with DLED under light A loses 8: see docs/measured.md, The image's edges in the joint ICP.) An ICP stops as soon
    as it moves the pose more than ``max_shift`` (fraction of D) or ``max_turn_deg`` from
    where it started, and that step is not taken.

    Then the pose is scored in the image: the share of the seen view's edge points that
    project within ``edge_tolerance_px`` of an edge pixel (the camera resolves thin features,
    such as ridges, that the sensor's depth blurs). Its half turns about the axes of the
    part's tightest box (a plate turned over or end for end, alike in outline and surface) are
    scored too; the best of them, unless it trails by more than ``flip_margin``, is refined and replaces
    the pose when it then scores ``flip_margin`` better. Before they are scored for that choice,
    the half turns are aligned in the image (chamfer matching of the seen view's edge points
    onto edge pixels within ``flip_align`` of D, by a turn about the line of sight and a shift
    across it; 0 = off): a pose fitted to the wrong side of a plate slides a few millimetres
    to fit it, and its half turn lands beside the instance, where the right turn scores below
    a wrong one. (60 simulated bins per part under light A, Canny: ridged plate 66.0 -> 69.3 %,
    the others within 1 point.) The pose's turn margin is measured against its half turns
    unaligned, as before. Last, turns by ``nudge_deg`` either
    way about the same axes reach a pose ICP did not settle into (a flat part a few
    degrees off in its plane): the one that explains the image best, when it beats the pose
    there, is refined and replaces the pose when its final score is higher (0 = off; on the
    20 simulated bins per part under light A this took the ridged plate from 46 to 48 % and the
    pipe tee from 55 to 59 %, the best pose per scene from 45 to 55 % and 75 to 80 %).
    A pose a nudge replaced faces its half turns again (``turn_recheck``; False = off): a
    pose turned over, nudged, can outscore the one its half turn would have become, and
    stayed turned over (on 40 tuning bins of the drilled block, DLED, light B, a block half
    turned about its long axis, whose half turn refines to 0.60 against its 0.25).

    Surface ICP uses at most ``max_icp_points`` of the facing samples (an even share), and
    the point-to-point ICP from far off at most ``coarse_icp_points`` of those (None: all of
    them): a speed knob that costs the flat part some accuracy. (At 250, on 2 cores, `estimate` took 0.70-0.86
    of the time, alternated per scene with the default; on 60 simulated bins per part under
    light A, Canny, the ridged plate lost 1.0 point on the tuning bins, ``--seed 5000``, and
    2.7 on fresh ones, ``--seed 7000``, the pipe tee 2.0 and 0, the L bracket gained 0.7
    and the drilled block held. The sparse ICP settles sooner, 12 steps against 20 on the
    plate, where the whole share creeps on towards the step cap.) Every
    ICP here stops after 30 point-to-point or 10 joint steps, or once a step (a motion of the
    sensor frame) shifts less than ``icp_tolerance * D`` and turns less than ``icp_tolerance``
    radians; its shift includes the turn's swing about the sensor, a metre away, so most
    ICPs run to the step count. (On 60 simulated bins per part under light A, Canny, fewer
    steps cost points: 15 point-to-point steps 1.7 on the ridged plate and 1.3 on the drilled
    block, 6 joint ones 3.4 on the plate, 500 ICP points 0.7-4.0 on every part; more steps, or
    1e-3, gained nothing, and 1e-3 saved at most 6 % of the time.) ``coarse_icp_patience``
    (0 = off, the default) also stops the point-to-point ICP once its fit has not improved
    for that many steps (its energy, matched squared distances plus the distance limit
    squared per unmatched sample, fell by less than 0.1 % of its best), a speed knob: at 3
    the pipe tee's ICPs take 21 steps on average against 36, and `estimate` 0.84-0.95 of the
    time. (On 60 simulated bins per part under light A, Canny, ridged plate / L bracket /
    pipe tee / drilled block: 78.3 / 98.7 / 91.3 / 97.0 -> 78.3 / 99.0 / 91.3 / 96.7 %; on 60
    fresh ones, ``--seed 7000``, ridged plate 74.3 -> 74.7 %, pipe tee 95.7 -> 95.3 %, drilled
    block 94.7 -> 95.0 %; but on the README's 20 bins the pipe tee lost 2-5 points in most
    cells, Canny A 95 -> 92 %, while the drilled block gained up to 4: see docs/history.md,
    Speed settings measured in earlier releases.)

    Surface hypotheses: besides the voted B2B-TL poses, the best ``surface_candidates``
    poses that surface point pair features (S2S, Drost et al.) vote for on the cloud join the
    second stage. Boundary pairs of a box's parallel straight edges, or of a pipe's
    view-dependent outline, often vote for a part's twin or its neighbour; its faces fix the
    pose otherwise (20 simulated bins under light A, Canny, with ``clear_margin``: drilled
    block 62 -> 86 %, pipe tee 59 -> 71 %). ``surface_match`` holds their voting settings;
    the S2S model is built with the estimator (again where a new config
    changes these; points ``surface_sampling_fraction`` of D
    apart, ``surface_d_angle_deg``), and the scene's surface is sampled as finely for voting.
    0 = off. The S2S model holds only the surface that the model's views show in at least
    ``surface_seen_share`` of those that face it (rendered from the mesh; 0 = all of it): a
    pipe's bore faces the sensor behind its wall, and its pairs vote for wrong poses (60
    simulated bins per part under light A, Canny: pipe tee 76.7 -> 80.7 %, the others
    within 0.4 points but the ridged plate, 69.3 -> 74.0 %, which at shares 0.3 and 0.7 gained
    nothing).

    Final score: ``(1 - surface_weight) * image edge score + surface_weight * surface
    fitness`` (fitness: share of the facing samples with a scene point within
    ``fine_distance``), in [0, 1], times a confidence in the pose's turn: 1 where it explains
    the image by at least ``clear_margin`` better than its best half turn (its
    :attr:`~ppf_meam.model.Detection.turn_margin`), falling linearly to 0.5 where the half
    turn explains it as well (a coin toss: the part may as well lie turned over); 0 = no
    discount. So the top K prefer parts whose side the view decides. The confidence is also
    at most ``0.5 + 0.5 * min(1, e / clear_evidence)``, where ``e`` is the least share, over
    the half turns, of the surface samples that tell the pose from that turn (those the turn
    moves off the surface: a block's hole walls and the face around their mouths, a plate's
    ridges) which face the sensor (cosine at least 0.2) and are not hidden behind the cloud
    (by 0.03 D): a block seen from the side shows none of them and is a coin toss, whatever
    its margin says (a wrong pose's half turn, unaligned, can miss the truth and leave it a
    margin); 0 = no such cap. (See the exploration below for what the two measured.) It is
    at most ``0.5 + 0.5 * min(1, (t - telling_edges_floor) / (clear_telling_edges -
    telling_edges_floor))`` too, where ``t`` is the least share, over the half turns, of the
    seen view's edge points that tell the pose from that turn (those the turn lands 2.5 % of
    D from every model edge point: a plate's ridge lines, a block's hole rims), not hidden
    behind the cloud, that project within ``edge_tolerance_px`` of an image edge: the evidence
    cap says whether the telling features face the sensor, this one whether the image shows
    them (a plate lying ridges down, posed ridges up, claims ridges the image lacks; the
    sensor's depth does not resolve them). Where fewer than 10 such points are seen for every
    half turn, it is not judged; 0 = no such cap. And where a pose's telling share is at least
    ``telling_turn_gap`` below that of the half turn that explains the image best (aligned in
    it), the turn is refined and replaces it when its telling share stays that far above and
    its final score (before the confidence) is at most ``flip_margin`` lower (0 = off). (On 60
    simulated bins per part under light A, Canny, ridged plate / L bracket / pipe tee /
    drilled block: 73.7 / 99.0 / 91.7 / 96.0 -> 78.3 / 98.7 / 91.7 / 96.3 %; the cap alone:
    plate 78.3, tee 91.7, block 95.7 %; at 0.4 / 0.7 instead of 0.2 / 0.6, 77.3 / 98.7 / 91.0
    / 95.0 %; at 0.1 / 0.5, 76.7 / - / 92.0 / 95.7 %. On 60 fresh bins, ``--seed 7000``: plate
    68.3 -> 74.0 %, tee 95.3 -> 95.7 %; under light B on the 60: plate 66.3 -> 69.7 %, tee
    89.0 -> 88.7 % (a tee's half turns move most of its edge points: its telling share is near
    its plain share of edge points on edges, lower in poorer light). At the right outputs of
    10 README bins of the plate, ``t`` had a median of 0.93 and a 10 % quantile of 0.73; at
    the wrong outputs that claim ridges, 0.13-0.46. A coin toss's confidence at 0.3 instead of
    0.5 with it: plate 76.3, block 95.3 %. The share taken relative to that of the view's
    other edge points, which would discount poorer edges in the dark: plate 77.0 % under light
    A and 68.3 % under B against 78.3 and 69.7, tee 91.3 and 89.3 % against 91.7 and 88.7; not
    kept. Nor judging only views where a turn moves at most half the edge points (the tee's move
    two thirds): tee 91.7 and 89.0 %, plate 78.0 and 69.0 %.) Where the evidence calls a
    pose a coin toss and the image shows nothing that tells its side either (its telling share
    not judged, or at most ``telling_edges_floor``: a block seen from the side, no hole rim in
    view), it is a blind coin toss, and the evidence cap falls to ``blind_toss_confidence``
    (0.3; 0.5 = off) at ``e`` = 0 instead of 0.5 (only while the telling share is measured:
    ``clear_telling_edges`` or ``telling_turn_gap`` above 0). The ranking then takes a
    half-seen block whose side the view decides before a whole one seen from the side. (At
    the outputs without it, such poses (evidence below ``clear_evidence``) were right 2 of 8
    times on the README's 20 bins of the block under Canny, light A, 6 of 21 under DLED,
    light B, and 6 of 12 on 60 tuning bins, light A; the other three parts' outputs had none.
    60 tuning bins, light A, Canny: drilled block 96.3 -> 97.0 %, under light B 87.0 -> 90.0
    %, on 60 fresh ones (``--seed 7000``) 93.0 -> 94.7 %; the other parts within one pose.
    First tried with only the unjudged telling share as blind: the same 97.0 %; on the
    README bins Canny B 78 and DLED A-D 94 / 85 / 87 / 63 % against 79 and 93 / 86 / 85 / 66
    %.)

    Contrast in the dark: where the image is dark over the parts (median gray where the
    cloud's points land below ``contrast_below`` of full scale, as :class:`CloudEdges`
    weighs it; 1 = every image, 0 = never), the edge map misses faint telling edges (a
    block's hole rims under DLED or Canny, light B) that the image still shows along their
    whole length. A pose's contrast is the mean, over its telling edge points (those the
    telling share counts, at least 5 in the image), of the gray image's gradient (Sobel after
    a 1 px Gaussian) across the point's projected tangent, in units of the image's median
    gradient magnitude (its noise: most pixels are flat); its contrast margin against a half
    turn is its contrast less the turn's. Where every half turn's margin is judged, the least
    of them, ``c``, makes the pose as sure as a clear turn margin would: the margin's and the
    telling share's terms of the confidence are at least ``0.5 + 0.5 * min(1, c /
    clear_telling_contrast)``, and from ``c`` = ``clear_telling_contrast`` on the pose is no
    blind coin toss (0 = off). And a half turn whose contrast beats the pose's by
    ``contrast_turn_gap`` is refined and replaces the pose when its final score is at most
    ``flip_margin`` lower (0 = off). (Candidates of the README's 20 bins of the block, DLED,
    light B: a margin of 3 or more against every half turn at 65 % of the right ones and 2.7
    % of those a half turn off the truth; at the right outputs under light C, 2.7-11.7. With
    both at 5, DLED B / C: drilled block 88 / 86 -> 92 / 88 %, ridged plate 68 / 72 -> 70 /
    73 %, pipe tee 96 / 96 -> 96 / 95 %, the nudges' recheck below with them. Both at 3:
    block 90 / 90 %, on 40 tuning bins (``--seed 5000``) 95.5 / 94.0 % against 95.5 / 93.5 %
    at 5. In every light, on 60 tuning bins per part, light A, Canny, the contrast alone took
    the ridged plate from 80.7 to 79.7 %; with the recheck and the half turns tried on the
    focused and spun poses too (not kept: plate 79.7 % by itself), plate 77.3, L bracket 99.3,
    pipe tee 93.3 -> 95.0, drilled block 97.3 -> 97.0 %: hence only in the dark. On the
    README's bins every scene under light A lies above 0.3 (median gray 103-238 of 255) and
    every one under B, C and D below (9-53). In the dark it costs 1.08-1.24 of the estimate's
    time, alternated per scene, light B, DLED: README, Measured.) And times
    ``max(0, 1 - free_space_weight * v)``, where ``v`` is the share of the pose's
    sensor-facing surface samples behind which the sensor saw a cloud point more than
    ``free_space_tolerance`` (fraction of D) farther away: it looks through where the pose
    claims a part (0 = off). The whole cloud counts, the bin floor and what the region of
    interest leaves out too, along the sensor's own lines of sight: an organized cloud holds
    its sensor's pinhole, fitted per scene; a cloud that does not (resampled, or in another
    frame) is judged along the camera's. Right poses leave ``v`` at 0.04-0.07, wrong ones at
    0.17-0.29 (candidate dumps of simulated bins, light A). On 60 simulated bins per part
    (light A, Canny) judging the whole cloud along the sensor's lines of sight, not the
    region of interest along the camera's, took the pipe tee from 70.7 to 76.3 %.
    The same check tells a pose from its half turns where a turn would claim space the
    sensor sees through (a pipe tee's branch turned to the other side, in front of the bin
    floor): the least, over the half turns (unrefined), of the turn's ``v`` less the pose's,
    ``m``, raises the margin's confidence term to 0.5 + 0.5 min(1, m / ``clear_free_space``)
    (0 = off; only with ``free_space_weight`` on). (Right poses of the pipe tee that the
    image's edges left unsure, edge margins 0.05-0.085: their half turns' ``v`` 0.14-0.40,
    their own 0.00-0.02. At 0.1, on 60 tuning bins per part, light A, Canny: pipe tee 93.7
    -> 94.3 % (``--seed 5000``), 94.3 -> 95.3 % (``--seed 7000``), the other three parts'
    unchanged; raising the telling edges' term too cost the ridged plate a pose, 80.7 -> 80.3 %.)

    Focused voting: the best ``focus_factor * K`` places the second stage found (one pose
    per place, as below) each get an S2S vote of their own, on the scene's surface within
    ``focus_radius`` (fraction of D) of the pose's part centre, with ``focus_ref_fraction`` of
    its points as reference points; its best ``focus_candidates`` poses go through the same
    second stage, less the half turns and nudges (their turn margins are measured all the
    same), and join the ranking (0 = off). A vote on the whole scene spends its few clusters on
    the instances that show most; around one place, a part that is seen whole but got a wrong
    pose (a pipe turned about its axis) is found again. (60 simulated bins per part under light
    A, Canny: pipe tee 80.7 -> 91.3 %, drilled block 93.7 -> 94.0 %, ridged plate 74.0 -> 74.7 %,
    L bracket 97.3 -> 98.0 %, for 230-300 ms more per scene on 2 cores; with the half turns and
    nudges tried on the focused poses too, 91.0 / 94.3 / 72.0 / 98.0 % at 60-175 ms more;
    without the point-to-point surface ICP on them, 91.0 / 93.7 / 74.3 / 97.7 % and about 100
    ms less, but on the README's 20 bins the pipe tee fell from 94 to 90 % (Canny) and 96 to
    94 % (DLED) under light A: not kept.) The S2S model is built when either
    ``surface_candidates`` or ``focus_factor`` is above 0.

    Exploration: where the vote on the whole scene and the focused votes found no part, one
    may lie all the same (a plate lying ridges up, seen whole, that no vote's clusters
    reached). The scene's surface samples that lie on none of the best ``2 K`` places' parts
    (within 0.03 D) are the unexplained ones; up to ``explore_places`` of them, densest first
    (most unexplained samples within 0.25 D, and at least a fifth of a disc that size full of
    samples: less is what the bin floor's removal leaves) and each ``explore_radius``
    (fraction of D) from the others, each get a B2B-TL vote of their own on the boundary
    points within ``explore_radius``, and its best ``focus_candidates`` poses go through the
    second stage, half turns and nudges included, and join the ranking (0 = off; it runs
    only when the vote on the whole scene found some pose). The scene's surface within
    ``explore_radius`` of each place gets an S2S vote of its own too (as the focused votes
    do), whose best ``explore_surface_candidates`` poses join them (0 = off): a part whose
    boundary points are too few or too far off for a vote (a plate seen steeply: few of them
    lie on its outline) may still show enough surface. (60 simulated bins per part
    under light A, Canny, ridged plate / L bracket / pipe tee / drilled block: 78.3 / 98.7 /
    91.3 / 97.0 -> 79.3 / 99.0 / 92.7 / 97.0 %; 5 poses a place: ridged plate 79.0 %, pipe
    tee 92.7 %; 8 places with 3: 79.3 and 92.7 %.) Of the
    ridged plates lying ridges up and half visible on 60 simulated bins, 28 % had no pose
    near them before. (Exploration and the evidence cap above, on 60 simulated bins per part
    under light A, Canny, ridged plate / L bracket / pipe tee / drilled block: 74.7 / 98.0 /
    91.3 / 94.0 -> 73.7 / 99.0 / 91.7 / 96.0 %; the stage takes 85-250 ms a scene on 2
    cores, most of it the votes, and the whole estimate took 1.15-1.35 times as long in one
    slow window; on 60 fresh bins, ``--seed 7000``, ridged plate 69.7 -> 68.3 %,
    pipe tee 94.0 -> 95.3 %. Seeds with a sixth as many samples: 75.3 / 99.0 / 92.3 / 96.3 %
    at 150-300 ms more, and 68.0 / 95.0 % on the fresh bins. Exploration alone: 76.0 / 98.0 /
    92.3 / 94.3 %; the evidence cap alone: drilled block 95.0 %, ridged plate 71.3 %: the
    coin tosses it discounts make room for wrong poses unless exploration finds right ones.
    At 0.01, 0.02 and 0.04 it did no better on the README's bins.)

    Spins: after the exploration, the best ``spin_factor`` K places (one pose per place; 0 =
    off, as is ``spin_deg`` 0) are turned by ``spin_deg``, twice it, ... up to ``spin_steps``
    times it, either way about the axes of the part's tightest box (the half turns' and
    nudges'); per place the ``spin_tries`` turns that explain the image best, unrefined, go
    through the second stage, less the half turns and nudges, and join the ranking: the
    refinement can leave a pose 8-15 degrees off (a flat part in its plane), beyond the
    nudges' reach, and from a start a few degrees off it reaches the truth, which scores
    higher. (60 simulated bins per part
    under light A, Canny, ridged plate / L bracket / pipe tee / drilled block: 80.0 / 98.7 /
    93.0 / 96.7 -> 80.7 / 99.3 / 93.3 / 97.3 %; on 60 fresh bins, ``--seed 7000``, 76.0 /
    99.3 / 95.0 / 94.7 -> 76.3 / 99.3 / 95.0 / 95.3 %; on the README's 20 bins the ridged
    plate 75 -> 79 %, with DLED under B the pipe tee 94 -> 96 %; 1.04-1.14 times the time of
    an estimate without them. 5 steps of 3 degrees, 4 K places, two turns a place, or the
    places aligned in the image instead of turned did no better.)

    Of poses whose part centres lie within ``same_place`` (fraction of D), or whose surfaces
    lie within a mean distance of ``same_shape`` (fraction of D, the distance ADD-S measures)
    of each other, only the best is kept: two parts cannot fill one place.

    ``min_turn_confidence`` (0 = off, the default): only poses whose
    :attr:`~ppf_meam.model.Detection.turn_confidence` reaches it are output, the best K of
    them (fewer, or none, where the scene has fewer): at 1, only parts whose side the view
    decides, for a robot that must not pick a part upside down. Poses below it are still in
    :attr:`Estimate.candidates`; the search is the same. (On the README's 20 bins per part,
    DLED, lights A / B / C: drilled block 93 / 86 / 85 % of 100 poses -> 99 / 98 / 98 % of
    69 / 62 / 50; but pipe tee 99 / 95 / 94 -> 99 / 94 / 94 %, and 93 -> 86 % under D: a
    choice per part; see docs/measured.md, Only poses whose side the view decides.)

    Last, the K outputs, ranked and one per place, are polished (``polish_weight``;
    0 turns it off): one more joint ICP from each, with the image's edge rows at that weight,
    turned at most ``polish_max_turn_deg`` from where it starts; their scores and ranks, and
    :attr:`Estimate.candidates`, stay as they were. No pose can slide into another's place or
    rank here, so the image's pull only straightens what the blurred depth turned: on the
    README's 20 bins per part (light A, DLED), the right poses' median rotation error fell
    from 4.10 to 2.66 degrees (drilled block), 2.00 to 1.70 (ridged plate), 2.42 to 2.24
    (pipe tee), 2.11 to 1.85 (L bracket), the same poses right, for 13-50 ms a scene on a loaded machine (1-3 % of the estimate) (weight 3 with
    10 degrees: the pipe tee lost 2 right poses of 99).
    """

    # 4, not 3: on 60 + 80 simulated bins per part (light A, Canny) the ridged plate gained
    # 1.3 and 2.0 points, the pipe tee 1.4 and 1.3, the others lost at most 0.3, for 5-10 %
    # more time per scene.
    candidate_factor: int = 4
    sampling_fraction: float = 0.015
    coarse_distance: float = 0.05
    fine_distance: float = 0.015
    surface_weight: float = 0.5
    normal_window: int = 2
    max_shift: float = 0.15
    max_turn_deg: float = 20.0
    same_place: float = 0.15
    same_shape: float = 0.1
    edge_tolerance_px: float = 2.0
    flip_margin: float = 0.05
    flip_align: float = 0.12
    nudge_deg: float = 6.0
    spin_factor: int = 2
    spin_deg: float = 4.0
    spin_steps: int = 3
    spin_tries: int = 1
    rounds: int = 1
    image_weight: float = 0.0
    image_reach: float = 0.05
    polish_weight: float = 1.0
    polish_max_turn_deg: float = 6.0
    max_icp_points: int = 1000
    coarse_icp_points: int | None = None
    coarse_icp_patience: int = 0
    icp_tolerance: float = 1e-4
    clear_margin: float = 0.1
    clear_evidence: float = 0.005
    clear_telling_edges: float = 0.6
    telling_edges_floor: float = 0.2
    blind_toss_confidence: float = 0.3
    telling_turn_gap: float = 0.3
    clear_telling_contrast: float = 5.0
    contrast_turn_gap: float = 5.0
    contrast_below: float = 0.3
    turn_recheck: bool = True
    free_space_tolerance: float = 0.1
    free_space_weight: float = 2.0
    clear_free_space: float = 0.1
    surface_candidates: int = 10
    surface_sampling_fraction: float = 0.04
    surface_d_angle_deg: float = 3.6
    surface_seen_share: float = 0.5
    focus_factor: int = 2
    focus_radius: float = 0.5
    focus_ref_fraction: float = 0.5
    focus_candidates: int = 3
    explore_places: int = 5
    explore_radius: float = 0.6
    explore_surface_candidates: int = 3
    min_turn_confidence: float = 0.0
    # S2S voting for hypotheses only: a rough pose is enough, the second stage refines it.
    surface_match: MatchConfig = MatchConfig(
        ref_fraction=0.1, referred_fraction=0.2, max_entries_per_key=100, verify_distance=0.03, verify_points=250, max_clusters=32, instance_score_fraction=0.0, refine=False
    )

    def __post_init__(self) -> None:
        for name in ("icp_tolerance", "same_place", "same_shape"):
            v = getattr(self, name)
            if not is_number(v) or not (0 <= v < 1):
                raise InvalidInputError(f"SurfaceRefinement `{name}` must be a fraction in [0, 1), got {v!r}")
            object.__setattr__(self, name, float(v))  # numpy's float32 too, kept as a plain float
        # Bounds far above any useful setting, so that a typo is refused rather than run for hours.
        counts = {
            "candidate_factor": (1, 100), "rounds": (1, 100), "max_icp_points": (1, 100_000), "surface_candidates": (0, 1000),
            "focus_factor": (0, 100), "focus_candidates": (1, 100), "explore_places": (0, 100), "explore_surface_candidates": (0, 100),
            "coarse_icp_patience": (0, 1000), "spin_factor": (0, 100), "spin_steps": (1, 20), "spin_tries": (1, 100),
        }
        for name, (lowest, highest) in counts.items():
            check_fields(self, whole, (name,), lowest, highest)
        if self.coarse_icp_points is not None:  # None: all the ICP's points
            check_fields(self, whole, ("coarse_icp_points",), 10, 100_000)
        if not isinstance(self.surface_match, MatchConfig):
            raise InvalidInputError(f"SurfaceRefinement `surface_match` must be a MatchConfig, got {type(self.surface_match).__name__}")
        # name: (lowest, highest) allowed, both inclusive.
        ranges = {
            "sampling_fraction": (1e-4, 1.0), "coarse_distance": (1e-4, 1.0), "fine_distance": (1e-4, 1.0),
            "surface_weight": (0.0, 1.0), "max_shift": (0.0, 10.0), "max_turn_deg": (0.0, 180.0),
            "edge_tolerance_px": (0.0, 50.0), "flip_margin": (0.0, 1.0), "flip_align": (0.0, 1.0), "nudge_deg": (0.0, 45.0), "spin_deg": (0.0, 45.0), "clear_margin": (0.0, 1.0), "clear_evidence": (0.0, 1.0), "clear_telling_edges": (0.0, 1.0), "telling_edges_floor": (0.0, 1.0), "blind_toss_confidence": (0.0, 0.5), "telling_turn_gap": (0.0, 1.0), "clear_telling_contrast": (0.0, 1000.0), "contrast_turn_gap": (0.0, 1000.0), "contrast_below": (0.0, 1.0),
            "free_space_tolerance": (1e-3, 1.0), "free_space_weight": (0.0, 10.0), "clear_free_space": (0.0, 1.0),
            "surface_sampling_fraction": (0.01, 0.5), "surface_d_angle_deg": (0.5, 45.0), "surface_seen_share": (0.0, 1.0),
            "focus_radius": (0.05, 2.0), "explore_radius": (0.05, 2.0), "focus_ref_fraction": (1e-3, 1.0),
            "min_turn_confidence": (0.0, 1.0), "image_weight": (0.0, 100.0), "image_reach": (1e-3, 1.0),
            "polish_weight": (0.0, 100.0), "polish_max_turn_deg": (0.0, 180.0),
        }
        for name, (lo, hi) in ranges.items():
            check_fields(self, in_range, (name,), lo, hi, owner="SurfaceRefinement")
        if self.surface_match.suppress_duplicate_votes and _alpha_bins(self.surface_d_angle_deg) > MAX_SUPPRESSED_ALPHA_BINS:
            # The core's duplicate-vote suppression keeps a bit per alpha bin: found only at the first estimate before.
            raise InvalidInputError(f"SurfaceRefinement `surface_d_angle_deg` must be at least {360 / (MAX_SUPPRESSED_ALPHA_BINS + 0.5):.3f} while `surface_match` suppresses"
                                    f" duplicate votes (at most {MAX_SUPPRESSED_ALPHA_BINS} alpha bins), got {self.surface_d_angle_deg!r}")
        if 0 < self.clear_telling_edges <= self.telling_edges_floor:
            raise InvalidInputError(
                f"SurfaceRefinement `clear_telling_edges` must be 0 (off) or above `telling_edges_floor` ({self.telling_edges_floor!r}), got {self.clear_telling_edges!r}"
            )
        check_fields(self, whole, ("normal_window",), 1, 32)
        object.__setattr__(self, "turn_recheck", flag(self.turn_recheck, "SurfaceRefinement turn_recheck"))


@dataclass(frozen=True)
class CloudEdges:
    """The sensor cloud's own edges, added to a dark image's edge map: where the cloud's depth
    steps by more than ``jump_fraction`` of D between grid neighbours (the nearer side) or its
    normals turn by more than ``crease_angle_deg`` (see :func:`~ppf_meam.pointcloud.organized_edges`;
    the edges of its shadows and of the region of interest are not edges). They are seen
    whatever the light: where a dark image loses a part's outline, its creases or its hole
    rims, the cloud still shows those the sensor resolves, and they become boundary points
    and image edges like the detector's. Not the paper's method (its boundary points come
    from the image alone), so off by default.

    ``dark_below``: they are added only when the image's median gray level where the cloud's
    points land (the parts, inside the region of interest; ``Estimate.brightness``) is below
    this fraction of full scale; None adds them to every image. Under good light the
    detector already sees most of the edges the cloud shows, and adding the cloud's costs
    points (the ridged plate, whose telling ridges the sensor does not resolve); in the dark
    they are what is left (docs/measured.md, The cloud's own edges). The default 0.3 (77 of 255) lies between the
    simulator's light A (103-238 on the paper table's bins) and its B (9-53), which has a
    fifth of A's light.
    """

    jump_fraction: float = 0.02
    crease_angle_deg: float = 45.0
    dark_below: float | None = 0.3

    def __post_init__(self) -> None:
        for name, (lo, hi) in {"jump_fraction": (1e-4, 1.0), "crease_angle_deg": (1.0, 180.0)}.items():
            check_fields(self, in_range, (name,), lo, hi, owner="CloudEdges")
        v = self.dark_below
        if v is not None and (not is_number(v) or not (0.0 < v <= 1.0)):
            raise InvalidInputError(f"CloudEdges `dark_below` must be None (always add them) or a number in (0, 1], got {v!r}")
        object.__setattr__(self, "dark_below", None if v is None else float(v))


@dataclass(frozen=True)
class EstimatorConfig:
    """Scene-side settings of :class:`PoseEstimator` (lengths as fractions of D).

    Attributes
    ----------
    match : MatchConfig
        The paper's P_ref / P_referred and the rest of the B2B-TL vote's options; the default
        is :meth:`MatchConfig.for_estimator() <ppf_meam.model.MatchConfig.for_estimator>`
        (P_ref = P_referred = 0.2, verification at 0.03 D), not a bare ``MatchConfig()``
        (the engine's, P_referred 1): start from it to change one field.
    sampling_fraction : float
        Voxel size of the scene's boundary points.
    tangent_k, tangent_inlier_fraction
        Tangent fit: neighbours, and inlier distance as a fraction of the voxel size.
    band_px : int or None
        Image pixels around an edge pixel that count as on it (None: see :func:`boundary_points`).
    foreground_tolerance : float
        A boundary point is kept only when nothing within ``band_px`` is nearer the camera by
        more than this (fraction of D): outline pixels take the part, not the floor behind it.
    background_planes : int
        Planes holding at least ``plane_min_fraction`` of the cloud (the bin floor, the ground)
        are removed before anything else, up to this many; 0 (default) keeps every point. For
        scenes without a region of interest; with one, the ROI already leaves the bin out and a
        big face of a part could pass for a plane.
    plane_distance_fraction, plane_min_fraction
        Plane inlier distance (fraction of D) and the smallest share of the cloud a removed
        plane holds.
    surface : SurfaceRefinement or None
        Surface ICP and scoring, used when the estimator has the part's surface; None = off.
    cloud_edges : CloudEdges or None
        The cloud's own edges added to the image's (None, the default: the image's alone, as
        the paper).
    """

    # Not a bare MatchConfig(): P_ref = P_referred = 0.2, verification at 0.03 D (why: there).
    match: MatchConfig = MatchConfig.for_estimator()
    sampling_fraction: float = 0.02
    tangent_k: int = 8
    tangent_inlier_fraction: float = 0.5
    band_px: int | None = None
    foreground_tolerance: float = 0.03
    background_planes: int = 0
    plane_distance_fraction: float = 0.03
    plane_min_fraction: float = 0.1
    surface: SurfaceRefinement | None = SurfaceRefinement()
    cloud_edges: CloudEdges | None = None

    def __post_init__(self) -> None:
        if self.cloud_edges is not None and not isinstance(self.cloud_edges, CloudEdges):
            raise InvalidInputError(f"EstimatorConfig `cloud_edges` must be a CloudEdges or None, got {type(self.cloud_edges).__name__}")
        if not isinstance(self.match, MatchConfig):
            raise InvalidInputError(f"EstimatorConfig `match` must be a MatchConfig, got {type(self.match).__name__}")
        if self.surface is not None and not isinstance(self.surface, SurfaceRefinement):
            raise InvalidInputError(f"EstimatorConfig `surface` must be a SurfaceRefinement or None, got {type(self.surface).__name__}")
        check_fields(self, fraction, ("tangent_inlier_fraction", "foreground_tolerance", "plane_distance_fraction", "plane_min_fraction"))
        check_fields(self, in_range, ("sampling_fraction",), 1e-4, 1.0, owner="EstimatorConfig")  # finer voxels than the float's steps
        check_fields(self, whole, ("tangent_k",), 3, MAX_TANGENT_K)
        check_fields(self, whole, ("background_planes",), 0, 100)
        if self.band_px is not None:
            check_fields(self, whole, ("band_px",), 0, 64)

    def with_settings(self, surface: str = "", match: str = "", cloud_edges: str = "") -> EstimatorConfig:
        """This config with :class:`SurfaceRefinement` fields set from ``surface`` and the
        B2B-TL voting's :class:`~ppf_meam.model.MatchConfig` fields from ``match``, each
        written ``"field=value,..."`` (as ``ppf-meam evaluate --surface / --match`` take
        them), e.g. ``with_settings(surface="coarse_icp_points=250,focus_factor=1")``;
        ``surface="off"``: no second stage (the first stage's verified poses, ranked), ``"on"``:
        :class:`SurfaceRefinement` as it is, its defaults when off.
        ``cloud_edges``: ``"on"`` (:class:`CloudEdges` as they are, their defaults when off),
        ``"off"``, or their fields (``"jump_fraction=0.03"``, which also turns them on).
        Raises InvalidInputError naming the field for an unknown field or a bad value."""
        config = self
        if cloud_edges:
            word = cloud_edges.strip().lower() if isinstance(cloud_edges, str) else None
            current = config.cloud_edges or CloudEdges()
            chosen = None if word == "off" else current if word == "on" else _with_fields(current, cloud_edges, "cloud_edges")
            config = replace(config, cloud_edges=chosen)
        if surface:
            word = surface.strip().lower() if isinstance(surface, str) else None
            if word in ("on", "off"):
                config = replace(config, surface=None if word == "off" else config.surface or SurfaceRefinement())
            elif config.surface is None:
                raise InvalidInputError("`surface` settings given, but this config has no SurfaceRefinement (surface=None)")
            else:
                config = replace(config, surface=_with_fields(config.surface, surface, "surface"))
        if match:
            config = replace(config, match=_with_fields(config.match, match, "match"))
        return config


#: A number as settings are written: digits, a point, an exponent, a sign (and inf / nan, which
#: the fields' own checks refuse by name).
_NUMBER = re.compile(r"[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?|[+-]?(inf|nan)", re.IGNORECASE)


def _with_fields(defaults, settings: str, what: str):
    """``defaults`` (a frozen dataclass) with fields set from ``"a=1,b=0.5"`` (each value read
    as its field's declared type; empty items are skipped); ``what`` names the settings in
    errors."""
    if not isinstance(settings, str):
        raise InvalidInputError(f"`{what}` settings must be a string 'field=value,...', got {type(settings).__name__}")
    hints = typing.get_type_hints(type(defaults))
    names = {f.name for f in fields(defaults)}
    kw: dict[str, object] = {}
    for item in filter(str.strip, settings.split(",")):
        key, _, value = (x.strip() for x in item.partition("="))
        if key not in names:
            raise InvalidInputError(f"`{what}` settings: {type(defaults).__name__} has no field {key!r:.80}")
        if key in kw:  # the last would win in silence
            raise InvalidInputError(f"`{what}` settings: {key} is set twice")
        kinds = typing.get_args(hints[key]) or (hints[key],)  # int | None -> (int, NoneType)
        kind = next((k for k in kinds if k is not type(None)), None)
        if kind not in (bool, int, float, str):
            raise InvalidInputError(f"`{what}` settings: {key} cannot be set from text (a {getattr(kind, '__name__', kind)})")
        wanted = kind.__name__ + (" or none" if type(None) in kinds else "")
        try:
            if type(None) in kinds and value.lower() == "none":
                kw[key] = None
            elif kind is bool:
                kw[key] = {"1": True, "true": True, "yes": True, "0": False, "false": False, "no": False}[value.lower()]
            elif kind in (int, float) and not (value.isascii() and _NUMBER.fullmatch(value)):
                raise ValueError  # int() reads "1_0" and other scripts' digits; a setting is written in ASCII digits
            else:
                kw[key] = kind(value)
        except (ValueError, KeyError):
            raise InvalidInputError(f"`{what}` settings: {key} wants {wanted}, got {value!r:.80}") from None
    try:
        return replace(defaults, **kw)
    except InvalidInputError as e:
        raise InvalidInputError(f"`{what}` settings: {e}") from None


@equal_by_value
@dataclass(frozen=True)
class Estimate:
    """Ranked poses of one scene and how they came about.

    ``candidates``: every pose the estimator weighed, best first, before one pose per place
    and the top K (the second stage's whole ranking, refined and rescored; without a second
    stage, the vote's detections): where an instance that is not among the outputs went.
    The outputs are among them as they were ranked, before the outputs' polish
    (``SurfaceRefinement.polish_weight``) moved them. ``edges``: the edge map it worked on, the detector's with the cloud's own edges when
    :class:`CloudEdges` added them (``cloud_edges_added``). ``brightness``: the median gray
    level where the cloud's points land, as a fraction of full scale, which
    ``CloudEdges.dark_below`` and ``SurfaceRefinement.contrast_below`` are weighed against
    (None when neither measured it: no CloudEdges threshold, no second stage). ``empty_reason``:
    why there is no pose (no cloud point in the region of interest, too few boundary points,
    no surface for normals, nothing verified in the vote, nothing left after the second
    stage), naming the setting where one is shorter than half the spacing of the points it works
    on (``sampling_fraction``, ``coarse_distance``, ``verify_distance``, ``fine_distance``, in
    D and the scene's units); None when there are poses.

    Two estimates are equal (``==``) when they hold the same poses, match, edges, points and
    findings, whatever their ``timings_ms``: the same scene estimated twice gives equal ones."""

    poses_sensor: np.ndarray = field(repr=False)
    poses_camera: np.ndarray = field(repr=False)
    match: MatchResult
    timings_ms: dict[str, float] = field(compare=False)  # how long it took, not what it found
    edges: np.ndarray = field(repr=False)
    boundary: np.ndarray = field(repr=False)
    candidates: tuple = field(default=(), repr=False)
    cloud_edges_added: bool = False
    brightness: float | None = None
    empty_reason: str | None = None

    def __len__(self) -> int:
        return len(self.poses_sensor)

    @property
    def time_without_edges_ms(self) -> float:
        """The estimate's time once the edges are known: see :func:`time_without_edges_ms`."""
        return time_without_edges_ms(self.timings_ms)

    def to_json(self) -> dict:
        """The poses, best first, and the figures a cell's log wants, as plain JSON types:
        per pose its rank, score, turn confidence and margin (NaN: null), view, votes and the
        4x4 poses model -> sensor and model -> camera; the timings, brightness, whether the
        cloud's edges were added, and why there is no pose where it stopped early. Strict JSON:
        a number that is not finite (a turn margin without the second stage) is None (null)."""
        poses = [
            {
                "rank": i + 1, "score": float(d.score), "turn_confidence": float(d.turn_confidence), "turn_margin": float(d.turn_margin),
                "view": int(d.view), "votes": int(d.votes), "T_sensor_model": T_s.tolist(), "T_cam_model": T_c.tolist(),
            }
            for i, (d, T_s, T_c) in enumerate(zip(self.match.detections, self.poses_sensor, self.poses_camera))
        ]
        return finite_or_null({
            "poses": poses, "timings_ms": {k: round(float(v), 3) for k, v in self.timings_ms.items()},
            "brightness": None if self.brightness is None else float(self.brightness), "cloud_edges_added": bool(self.cloud_edges_added),
            "empty_reason": self.empty_reason,
        })


def _check_cloud_size(scene: Scene, diameter: float) -> None:
    """Refuse a cloud whose points span under a hundredth of the part's diameter or over 10000
    times it: a cloud in another unit than its ``units`` says (metres read as millimetres: a
    bin of 0.4 "mm", 0.004 D) would give no pose and no error. A cloud cropped to one slender
    part seen end on spans a tenth of D; the span is read between the 1st and 99th percentile
    of about 5000 of the points, so that a few stray points do not decide it."""
    h, w = scene.cloud.shape[:2]
    step = max(1, int(np.sqrt(h * w / 5000)))
    sample = scene.cloud[::step, ::step].reshape(-1, 3)
    points = sample[finite_rows(sample)]
    if len(points) < 100:  # a sparse cloud: all its points
        points = scene.cloud.reshape(-1, 3)[finite_rows(scene.cloud.reshape(-1, 3))]
    if len(points) < 100:  # too few to say what they span (and to find a part on)
        return
    low, high = np.percentile(points, [1, 99], axis=0)
    span = float(np.max(high - low))
    if not 0.01 * diameter <= span <= 1e4 * diameter:
        raise InvalidInputError(f"`scene`: the cloud's points span {span:.4g} {scene.units}, the part's diameter is {diameter:.4g} {scene.units}: "
                                f"is the cloud in {scene.units}, as its `units` say?")


def time_without_edges_ms(timings_ms: dict[str, float]) -> float:
    """The sum of an estimate's ``timings_ms`` (or their medians) but edge detection: every
    stage, the match counted once by ``match.total`` (its ``match.*`` parts are inside it)."""
    return float(sum(v for k, v in timings_ms.items() if k != "edges" and (k == "match.total" or not k.startswith("match."))))


def check_model_fits(model: PPFModel, extents: np.ndarray, what: str) -> None:
    """Refuse a model whose points do not span the part's box (``extents``, its sizes along
    the model axes): a model of another part, or of this part in another frame or unit, would
    give all-wrong poses that look like a detection failure."""
    span = model.points.max(axis=0) - model.points.min(axis=0)
    extents = np.asarray(extents, dtype=np.float64)
    if np.any(np.abs(span - extents) > 0.1 * extents.max()):
        raise InvalidInputError(
            f"`model` does not fit {what}: its points span {np.round(span, 1).tolist()} {model.units}, "
            f"the part {np.round(extents, 1).tolist()} (built from another part, or in another frame?)"
        )


def _surface_samples(surface, diameter: float) -> tuple[np.ndarray, np.ndarray]:
    if isinstance(surface, trimesh.Trimesh):
        checked_mesh(surface, "surface")
        # Even spacing of about 1.5 % of D over the whole surface.
        n = int(np.clip(surface.area / (0.015 * diameter) ** 2, 500, 20000))
        pts, face = even_surface_samples(surface, n, seed=0)
        return pts.astype(np.float32), surface.face_normals[face].astype(np.float32)
    try:
        pts, nrm = surface
    except (TypeError, ValueError):
        raise InvalidInputError(f"`surface` must be a trimesh.Trimesh or (points, normals), got {type(surface).__name__}") from None
    pts = as_points(pts, "surface points")
    nrm = as_directions(nrm, "surface normals", len(pts))
    # Unit length: which samples face the sensor is judged by cosine.
    return pts, (nrm / np.linalg.norm(nrm, axis=1, keepdims=True)).astype(np.float32)


def _each_turned(poses: np.ndarray, turns: list[np.ndarray]) -> np.ndarray:
    """Every pose (model -> sensor) turned by each of ``turns`` (model frame), pose by pose:
    (len(poses) * len(turns), 4, 4)."""
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
    return (poses[:, None] @ np.asarray(turns, dtype=np.float64).reshape(-1, 4, 4)[None]).reshape(-1, 4, 4)


def _principal_turns(points: np.ndarray, angle_rad: float) -> list[np.ndarray]:
    """Turns by ``angle_rad`` about the axes of the part's tightest box through its centre
    (model frame). Half turns about them are the poses that look most like the true one (a
    plate turned over or end for end, in the same place: the box maps onto itself); small
    ones reach a pose ICP did not settle into. The box, not the points' centroid and
    principal axes: a plate's off-centre ridges pull the centroid aside, and a half turn about
    it would land the plate beside itself, scoring low where its true twin fits as well."""
    return _box_turns(points, [angle_rad])


def _box_turns(points: np.ndarray, angles_rad: list[float]) -> list[np.ndarray]:
    """:func:`_principal_turns` for each of ``angles_rad`` in turn, the box found once (it
    takes about 20 ms on a part's surface samples)."""
    to_box, _ = trimesh.bounds.oriented_bounds(np.asarray(points, dtype=np.float64))
    c = -to_box[:3, :3].T @ to_box[:3, 3]
    out = []
    for angle_rad in angles_rad:
        for a in to_box[:3, :3]:
            R = Rotation.from_rotvec(a * angle_rad).as_matrix()
            F = np.eye(4)
            F[:3, :3] = R
            F[:3, 3] = c - R @ c
            out.append(F)
    return out


def _normalised_gradient(gray: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Sobel gradient (x, y) of ``gray`` smoothed by a 1 px Gaussian, divided by its median
    magnitude (at least 0.01, in the Sobel's units, for a flat, noiseless image)."""
    smooth = cv2.GaussianBlur(gray.astype(np.float32), (0, 0), 1.0)
    gx, gy = cv2.Sobel(smooth, cv2.CV_32F, 1, 0, ksize=3), cv2.Sobel(smooth, cv2.CV_32F, 0, 1, ksize=3)
    noise = max(float(np.median(cv2.magnitude(gx, gy))), 0.01)
    return gx / noise, gy / noise


def _even_share(items: np.ndarray, most: int) -> np.ndarray:
    """At most about ``most`` of ``items``, evenly spread (every k-th)."""
    return items[:: max(1, -(-len(items) // most))]


def _turn_confidence(value: float, clear: float, floor: float = 0.5) -> float:
    """1 for a pose whose side the view decides (``value``, its turn margin or the share of
    its telling surface seen, at least ``clear``), down to ``floor`` for a coin toss at 0; 1
    where the measure is off (``clear`` 0) or cannot be judged (NaN)."""
    if clear == 0 or np.isnan(value):
        return 1.0
    return floor + (1 - floor) * float(np.clip(value / clear, 0.0, 1.0))


# Chamfer steps of a half turn's alignment in the image (8-16 from 0.08 D off).
_ALIGN_STEPS = 16


@dataclass(frozen=True, eq=False)
class _SecondStage:
    """What the second stage works on in one scene, prepared once for all its calls."""

    scene: Scene
    # The cloud's points with normals, and the refine targets built of them and of the
    # scene's boundary points with their tangents.
    surface: tuple[np.ndarray, np.ndarray] = field(repr=False)
    targets: _core.RefineTargets = field(repr=False)
    sight: _SightLines | None = field(repr=False)
    edges: np.ndarray = field(repr=False)
    # Distance (px) of every image pixel to the nearest edge pixel.
    edge_distance: np.ndarray = field(repr=False)
    # The median gray level where the cloud's points land (fraction of full scale).
    brightness: float

    @functools.cached_property
    def gradient(self) -> tuple[np.ndarray, np.ndarray]:
        """The gray image's gradient (x, y), in units of its median magnitude (its noise,
        where most pixels are flat): made when first asked for (only dark images are)."""
        return _normalised_gradient(self.scene.gray())


_pools_lock = threading.Lock()
_pools_users = 0
_opencv_before = 0
_blas_limit: Any = None
_blas_controller: Any = None


def _blas_libraries() -> Any:
    """threadpoolctl's handle on the BLAS libraries loaded in the process (numpy's), found once."""
    global _blas_controller
    if _blas_controller is None:
        _blas_controller = ThreadpoolController().select(user_api="blas")
    return _blas_controller


@contextmanager
def _library_pools(count: int) -> Iterator[None]:
    """While an estimate runs, OpenCV's own pool (Canny, dilations, the distance transform)
    keeps to its thread count (0: as it is) and numpy's BLAS runs on one thread: OpenBLAS's
    threads spin for a while after each call, and on 2 cores they took one from the vote
    that follows (the B2B-TL vote ran 1.4x faster with BLAS on one thread; the estimate 3-5 %,
    ``benchmarks/bench_estimate.py --against-blas-threads 2``). Both settings are the process's: the
    caller's come back when the last of the estimates running at once ends (each saving and
    restoring them in turn left a concurrent one's count behind). Results do not depend on
    either count."""
    global _pools_users, _opencv_before, _blas_limit
    with _pools_lock:
        if _pools_users == 0:
            _opencv_before = cv2.getNumThreads()
            _blas_limit = _blas_libraries().limit(limits=1)
        cv2.setNumThreads(count or _opencv_before)
        _pools_users += 1  # after the calls: one that raised leaves nothing to undo
    try:
        yield
    finally:
        with _pools_lock:
            _pools_users -= 1
            if _pools_users == 0:
                cv2.setNumThreads(_opencv_before)
                _blas_limit.restore_original_limits()
                _blas_limit = None


def _as_config(config: Any) -> EstimatorConfig:
    if not isinstance(config, EstimatorConfig):
        raise InvalidInputError(f"`config` must be an EstimatorConfig, got {type(config).__name__}")
    return config


class PoseEstimator:
    """PPF-MEAM: ``PoseEstimator(model, edges=CannyEdges(), surface=mesh).estimate(scene)``.

    ``surface``: the part's mesh (a trimesh.Trimesh in the model's frame and units) or
    ``(points, normals)`` samples of it; with it, poses are refined and scored on the surface
    too (:class:`SurfaceRefinement`)."""

    def __init__(
        self, model: PPFModel, *, edges: EdgeDetector | None = None, config: EstimatorConfig | None = None, surface=None, num_threads: int | None = None
    ) -> None:
        if not isinstance(model, PPFModel) or model.kind != "boundary":
            raise InvalidInputError("`model` must be a boundary PPFModel (e.g. from ppf_meam.meam.build_meam_model)")
        if edges is not None:
            _as_detector(edges)
        as_threads(num_threads)
        self.model = model
        self.edges = CannyEdges() if edges is None else edges
        self._config = _as_config(EstimatorConfig() if config is None else config)
        self.num_threads = num_threads
        # A pickle (multiprocessing, a process pool) remakes the estimator from these: the
        # same surface argument gives the same samples, bit for bit.
        self._surface_argument = surface
        self.surface: tuple[np.ndarray, np.ndarray] | None = None if surface is None else _surface_samples(surface, model.diameter)
        if self.surface is not None:
            check_model_fits(model, self.surface[0].max(axis=0) - self.surface[0].min(axis=0), "the `surface` mesh")
        self._samples = None if self.surface is None else _core.SurfaceSamples(*self.surface)
        self._centre = model.centre
        if self.surface is not None:
            # About 500 of the surface samples stand for the part's shape (one pose per
            # place), with the farthest any of them lies from their centroid.
            probe = self.surface[0][:: max(1, len(self.surface[0]) // 500)]
            wide = probe.astype(np.float64)
            self._shape_probe = (probe, float(np.max(np.linalg.norm(wide - wide.mean(axis=0), axis=1))))
        # Half turns that are symmetries of the part tell nothing apart: left out. A symmetry
        # lands every surface sample (1.5 % of D apart) within 2.5 % of D of another; the
        # near-symmetries that matter move a small feature off the surface (a plate's ridges
        # turned about its normal: 6 % of the samples, by 4 % of D; a block's holes: 13 %).
        points = model.points.astype(np.float32)
        shape = self.surface[0] if self.surface is not None else points
        tree = cKDTree(shape)
        half_turns = _principal_turns(shape, np.pi)
        moved_off = [tree.query(shape @ F[:3, :3].T + F[:3, 3])[0] > 0.025 * model.diameter for F in half_turns]
        kept = [(F, off) for F, off in zip(half_turns, moved_off) if np.mean(off) > 0.01]
        self._flips = [F for F, _ in kept]
        # Per kept half turn, the surface samples that tell a pose from it: those the turn
        # moves off the surface (a block's hole walls and the face around its holes' mouths).
        # (Their indices; at most about 1000 per turn, evenly spread, stand for them.)
        self._flip_evidence = [_even_share(np.flatnonzero(off), 1000) for _, off in kept] if self.surface is not None else []
        # Per kept half turn and MEAM view, the view's edge points that tell a pose from that
        # turn: those the turn lands more than 2.5 % of D from every model edge point (a
        # plate's ridge lines, a block's hole rims).
        self._edge_points = model.points.astype(np.float64)
        self._edge_tangents = model._m.directions.astype(np.float64)
        views = [np.asarray(model.view_points(v)) for v in range(model.n_views)]
        self._telling_edges = []
        for F in self._flips:
            far = cKDTree(self._edge_points @ F[:3, :3].T + F[:3, 3]).query(self._edge_points)[0] > 0.025 * model.diameter
            self._telling_edges.append([ids[far[ids]] for ids in views])
        self._shape = shape
        self._surface_model: PPFModel | None = None
        self._surface_model_key: tuple | None = None
        self._prepare(self.config.surface)

    @property
    def config(self) -> EstimatorConfig:
        """The estimator's settings. Assigning new ones makes again what the estimator made
        from the old (the nudges, the spins, the S2S model, where their settings changed)."""
        return self._config

    @config.setter
    def config(self, config: EstimatorConfig) -> None:
        self._config = _as_config(config)
        self._prepare(config.surface)

    def _prepare(self, sr: SurfaceRefinement | None) -> None:
        """The turns tried and the S2S model that ``sr`` asks for."""
        nudge = np.radians(sr.nudge_deg) if sr is not None else 0.0
        self._nudges = _box_turns(self._shape, [nudge, -nudge]) if nudge > 0 else []
        # The spins, only where they are on (``spin_factor`` and ``spin_deg`` above 0): none is the stage off.
        self._spins = []
        if sr is not None and sr.spin_factor > 0 and sr.spin_deg > 0:
            self._spins = _box_turns(self._shape, [s * k * np.radians(sr.spin_deg) for k in range(1, sr.spin_steps + 1) for s in (1, -1)])
        # The S2S model serves the hypotheses on the whole scene and the focused votes: built
        # again only where a setting it is built from changed (it takes seconds).
        wanted = sr if self.surface is not None and sr is not None and (sr.surface_candidates > 0 or sr.focus_factor > 0) else None
        key = None if wanted is None else (wanted.surface_seen_share, wanted.surface_sampling_fraction, wanted.surface_d_angle_deg)
        if key != self._surface_model_key:
            self._surface_model, self._surface_model_key = (None if wanted is None else self._s2s_model(wanted)), key

    def _s2s_model(self, sr: SurfaceRefinement) -> PPFModel:
        assert self.surface is not None, "the S2S model is made from the part's surface (the caller checks)"
        model, surface = self.model, self._surface_argument
        # Pairs on surface the sensor cannot see (a pipe's bore behind its wall) only vote
        # for wrong poses: the S2S model holds the samples most views that face them show.
        voters = self.surface
        if isinstance(surface, trimesh.Trimesh) and model.n_views > 1 and sr.surface_seen_share > 0:
            share = seen_share(surface, *self.surface, model.view_directions, diameter=model.diameter, num_threads=as_threads(self.num_threads))
            keep = share >= sr.surface_seen_share
            if keep.sum() >= 10:
                voters = (self.surface[0][keep], self.surface[1][keep])
        return PPFModel.build(
            *voters, kind="surface", units=model.units, diameter=model.diameter,
            sampling_fraction=sr.surface_sampling_fraction, d_angle_deg=sr.surface_d_angle_deg, num_threads=self.num_threads,
        )

    def __reduce__(self):
        kwargs = {"edges": self.edges, "config": self.config, "surface": self._surface_argument, "num_threads": self.num_threads}
        return (functools.partial(PoseEstimator, **kwargs), (self.model,))

    def _without_background(self, scene: Scene) -> Scene:
        """The scene with the points of its largest planes (bin floor, ground) set to NaN."""
        cfg = self.config
        flat = scene.cloud.reshape(-1, 3)
        valid = np.flatnonzero(finite_rows(flat))
        on = dominant_planes(flat[valid], distance=cfg.plane_distance_fraction * self.model.diameter, min_fraction=cfg.plane_min_fraction, max_planes=cfg.background_planes)
        if not on.any() or on.all():
            return scene
        cloud = scene.cloud.copy()
        cloud.reshape(-1, 3)[valid[on]] = np.nan
        return replace(scene, cloud=cloud)

    def _image_edge_scores(self, poses: np.ndarray, scene: Scene, edges: np.ndarray, edge_distance: np.ndarray, tolerance_px: float) -> np.ndarray:
        """How well the part at each of ``poses`` (model -> sensor) explains the image's
        edges, in [0, 1]: the mean of

        - the share of the seen view's edge points (the appearance model whose viewpoint is
          nearest the camera's) that project within ``tolerance_px`` of an edge pixel, and
        - the share of edge pixels inside the part's projected outline (its convex hull, less
          a border band) that lie within ``tolerance_px`` of a projected model edge point.

        The second term is what tells a plate lying ridges up from one turned over: both
        explain the outline, but only one explains the ridges seen on its face. In the image,
        not in 3D: the camera resolves thin features that the sensor's depth blurs."""
        if len(poses) == 0:
            return np.zeros(0)
        cam = np.einsum("ij,njk->nik", scene.T_cam_sensor, np.asarray(poses, dtype=np.float64))
        return self.model._m.edge_scores(
            np.ascontiguousarray(cam), scene.K, scene.dist, np.ascontiguousarray(edges), np.ascontiguousarray(edge_distance, dtype=np.float32), float(tolerance_px), as_threads(self.num_threads)
        )

    def _aligned_in_image(self, poses: np.ndarray, scene: Scene, edges: np.ndarray, edge_distance: np.ndarray, reach: float) -> np.ndarray:
        """``poses`` (model -> sensor) each moved in the image plane until its seen view's
        edge points lie on the image's edges (a turn about its line of sight and a shift
        across it; edge pixels more than ``reach`` D away do not pull)."""
        if len(poses) == 0:
            return np.zeros((0, 4, 4))
        cam = np.einsum("ij,njk->nik", scene.T_cam_sensor, np.asarray(poses, dtype=np.float64))
        moved = self.model._m.align_in_image(
            np.ascontiguousarray(cam), scene.K, scene.dist, np.ascontiguousarray(edges), np.ascontiguousarray(edge_distance, dtype=np.float32),
            float(reach), _ALIGN_STEPS, as_threads(self.num_threads),
        )
        return np.einsum("ij,njk->nik", np.linalg.inv(scene.T_cam_sensor), moved)

    def _free_space_violations(self, poses: np.ndarray, sight: _SightLines | None, sr: SurfaceRefinement) -> np.ndarray:
        """Per pose (model -> sensor): the share of its sensor-facing surface samples behind
        which ``sight`` sees a cloud point farther than ``free_space_tolerance * D`` (pixels
        that see none do not count). 0 where none can be judged, and when the check is off
        (``free_space_weight`` 0; ``sight`` may then be None)."""
        out = np.zeros(len(poses))
        if len(poses) == 0 or sr.free_space_weight == 0 or sight is None or self.surface is None:
            return out
        mpts, mnrm = self.surface
        # About 500 samples stand for the surface.
        step = max(1, len(mpts) // 500)
        mpts, mnrm = mpts[::step].astype(np.float64), mnrm[::step].astype(np.float64)
        tol = sr.free_space_tolerance * self.model.diameter
        # All poses' sensor-facing samples projected at once.
        poses = np.asarray(poses, dtype=np.float64)
        turned = poses[:, :3, :3].transpose(0, 2, 1)
        placed = np.matmul(mpts, turned) + poses[:, None, :3, 3]
        facing = np.sum(np.matmul(mnrm, turned) * placed, axis=2) < 0
        owner = np.nonzero(facing)[0]
        depth, seen = sight.seen_behind(placed[facing])
        judged = np.isfinite(seen)
        n = np.bincount(owner[judged], minlength=len(poses))
        through = np.bincount(owner[judged], weights=seen[judged] > depth[judged] + tol, minlength=len(poses))
        return np.divide(through, n, out=out, where=n > 0)

    def _free_space_margins(self, poses: np.ndarray, violations: np.ndarray, sight: _SightLines | None, sr: SurfaceRefinement) -> np.ndarray:
        """Per pose (model -> sensor), whose free-space violations are ``violations``: the least,
        over its half turns (unrefined), of the turn's violations less the pose's. NaN where
        it is not judged (no half turns, no lines of sight, the check or ``clear_free_space`` off)."""
        out = np.full(len(poses), np.nan)
        if len(poses) == 0 or not self._flips or sight is None or sr.free_space_weight == 0 or sr.clear_free_space == 0:
            return out
        turns = _each_turned(poses, self._flips)
        return self._free_space_violations(turns, sight, sr).reshape(len(poses), len(self._flips)).min(axis=1) - violations

    def _turn_evidence_seen(self, poses: np.ndarray, sight: _SightLines | None) -> np.ndarray:
        """Per pose (model -> sensor): the least, over its half turns, share of the samples
        that tell it from that turn which face the sensor (cosine at least 0.2) unhidden (no
        cloud point more than 0.03 D in front of them; a sample on a pixel where the sensor
        measured nothing counts as unseen). NaN where it cannot be judged (no half turns or
        no lines of sight).

        The depth a sample is compared with is the nearest within one sensor cell, as the
        free-space check takes it: on a face slanted steeply from the line of sight (for the
        drilled block, D = 62 mm, from about 50 degrees at 1 m), a cell or so across is a
        step of more than 0.03 D in depth, so such a face counts as hidden and only faces
        turned well towards the sensor decide a side. Taking the
        farthest depth within the cell instead (the face seen whenever it is) raised the
        evidence of decidable blocks from 0.002-0.04 to 0.05-0.09, but on 60 tuning bins
        per part (light A, Canny) ridged plate / L bracket / pipe tee / drilled block went
        79.3 / 99.0 / 92.7 / 97.0 -> 79.0 / 99.7 / 92.3 / 96.3 % (for the evidence alone:
        plate 78.3, block 97.3 %; on the README's 20 bins the block lost 2-3 points): wrong
        half turns of slanted blocks then pass as sure. Not kept; the caps' thresholds were
        chosen with this test."""
        out = np.full(len(poses), np.nan)
        if len(poses) == 0 or not self._flip_evidence or sight is None or self.surface is None:
            return out
        mpts, mnrm = self.surface
        tol = 0.03 * self.model.diameter
        poses = np.asarray(poses, dtype=np.float64)
        shares = []
        turned = poses[:, :3, :3].transpose(0, 2, 1)
        for ev in self._flip_evidence:
            p, n = mpts[ev].astype(np.float64), mnrm[ev].astype(np.float64)
            placed = np.matmul(p, turned) + poses[:, None, :3, 3]
            normals = np.matmul(n, turned)
            facing = np.sum(normals * placed, axis=2) < -0.2 * np.linalg.norm(placed, axis=2)
            depth, seen = sight.seen_behind(placed.reshape(-1, 3))
            unhidden = (np.nan_to_num(seen, nan=-np.inf) > depth - tol).reshape(facing.shape)
            shares.append(np.mean(facing & unhidden, axis=1))
        return np.min(shares, axis=0)

    def _seen_views(self, poses: np.ndarray) -> np.ndarray:
        """The seen view of each of ``poses`` (model -> sensor; see :meth:`PPFModel.seen_view`)."""
        return np.array([self.model._m.seen_view(np.ascontiguousarray(P, dtype=np.float64)) for P in poses], dtype=np.int64)

    def _telling_points(self, poses: np.ndarray, flips: np.ndarray, views: np.ndarray, sight: _SightLines | None, scene: Scene) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """For each pose ``i`` (model -> sensor), half turn ``flips[i]`` and its seen view
        ``views[i]``: the view's edge points that tell it from that turn
        (``_telling_edges``), placed, not hidden behind the cloud (by 0.03 D; everything
        counts without ``sight``) and in front of the camera: their owner ``i``, model point
        ids and camera-frame positions."""
        poses = np.asarray(poses, dtype=np.float64)
        id_parts, owner_parts = [], []
        for i, (f, v) in enumerate(zip(flips, views)):
            ids = self._telling_edges[int(f)][int(v)]
            id_parts.append(ids)
            owner_parts.append(np.full(len(ids), i))
        ids, owner = np.concatenate(id_parts), np.concatenate(owner_parts)
        placed = np.einsum("nij,nj->ni", poses[owner, :3, :3], self._edge_points[ids]) + poses[owner, :3, 3]
        keep = np.ones(len(placed), dtype=bool)
        if sight is not None:
            depth, seen = sight.seen_behind(placed)
            keep = ~(np.nan_to_num(seen, nan=np.inf) < depth - 0.03 * self.model.diameter)
        cam = placed @ scene.T_cam_sensor[:3, :3].T + scene.T_cam_sensor[:3, 3]
        keep &= cam[:, 2] > 0
        return owner[keep], ids[keep], cam[keep]

    def _telling_edges_seen(self, poses: np.ndarray, scene: Scene, edge_distance: np.ndarray, sight: _SightLines | None, tolerance_px: float) -> np.ndarray:
        """Per pose (model -> sensor): the least, over its half turns, share of its telling
        edge points (``_telling_points``) that project within ``tolerance_px`` of an image
        edge (``edge_distance``: each pixel's distance to one). NaN where no half turn has 10
        such points in front of the camera (nothing to judge)."""
        n, nf = len(poses), len(self._flips)
        out = np.full(n, np.nan)
        if n == 0 or nf == 0:
            return out
        # Every (pose, turn) group's telling points, placed at once.
        poses = np.asarray(poses, dtype=np.float64)
        owner, _, cam = self._telling_points(np.repeat(poses, nf, axis=0), np.tile(np.arange(nf), n), np.repeat(self._seen_views(poses), nf), sight, scene)
        near = np.zeros(len(cam))
        if len(cam):
            flat, inside = _pixels(cam, scene.K, scene.dist, edge_distance.shape)
            near = inside & (edge_distance.reshape(-1)[np.where(inside, flat, 0)] <= tolerance_px)
        counts = np.bincount(owner, minlength=n * nf)
        shares = np.where(counts >= 10, np.bincount(owner, weights=near, minlength=n * nf) / np.maximum(counts, 1), np.inf).reshape(n, nf)
        least = shares.min(axis=1)
        return np.where(np.isfinite(least), least, np.nan)

    def _telling_contrast(self, poses: np.ndarray, flips: np.ndarray, views: np.ndarray, stage: _SecondStage) -> np.ndarray:
        """Per pose ``i`` (model -> sensor), half turn ``flips[i]`` and seen view ``views[i]``: the mean contrast
        across its telling edge points (``_telling_points``) in the image, the gradient
        (``stage.gradient``, in units of the image's noise) across each point's projected
        tangent; NaN where fewer than 5 such points land in the image. Unlike the edge map
        it needs no threshold: a dark image's hole rims, too faint for the detector, still
        stand out along a whole rim."""
        n = len(poses)
        out = np.full(n, np.nan)
        if n == 0 or not self._flips:
            return out
        scene = stage.scene
        owner, ids, cam = self._telling_points(poses, flips, views, stage.sight, scene)
        if len(cam) == 0:
            return out
        poses = np.asarray(poses, dtype=np.float64)
        R = np.einsum("ij,njk->nik", scene.T_cam_sensor[:3, :3], poses[owner, :3, :3])
        ahead = cam + 0.01 * self.model.diameter * np.einsum("nij,nj->ni", R, self._edge_tangents[ids])
        gx, gy = stage.gradient
        uv = _projected(cam, scene.K, scene.dist)
        at, inside = _pixels_at(uv, gx.shape)
        # The projected tangent's direction, from a point a hundredth of D ahead.
        step = _projected(ahead, scene.K, scene.dist) - uv
        length = np.hypot(step[:, 0], step[:, 1])
        judged = inside & (length > 0)
        owner, at, step, length = owner[judged], at[judged], step[judged], length[judged]
        across = np.abs(gx.reshape(-1)[at] * step[:, 1] - gy.reshape(-1)[at] * step[:, 0]) / length
        counts = np.bincount(owner, minlength=n)
        sums = np.bincount(owner, weights=across, minlength=n)
        return np.where(counts >= 5, sums / np.maximum(counts, 1), np.nan)

    def _contrast_margins(self, poses: np.ndarray, stage: _SecondStage) -> np.ndarray:
        """Per pose (model -> sensor), per half turn: how much more contrast its telling
        edges find in the image than the turn's own (``_telling_contrast``), (n, turns);
        NaN where either is not judged."""
        n, nf = len(poses), len(self._flips)
        if n == 0 or nf == 0:
            return np.full((n, nf), np.nan)
        poses = np.asarray(poses, dtype=np.float64)
        own = np.repeat(poses, nf, axis=0)
        turned = _each_turned(poses, self._flips)
        which = np.tile(np.arange(nf), n)
        views = np.concatenate([np.repeat(self._seen_views(poses), nf), self._seen_views(turned)])
        c = self._telling_contrast(np.concatenate([own, turned]), np.concatenate([which, which]), views, stage)
        return (c[: n * nf] - c[n * nf :]).reshape(n, nf)

    def _sight_lines(self, given: Scene, used: Scene, view: _CameraView) -> _SightLines:
        """Free space as the sensor measured it, on the whole cloud as given (the bin floor,
        and whatever a region of interest leaves out, are seen space too): along the
        sensor's own lines of sight when the cloud keeps its grid, else the camera's
        (``view``: the camera's view of ``used``, the scene the estimate works on)."""
        grid = _sensor_sight_lines(given.cloud)
        if grid is not None:
            return grid
        if used is not given:
            view = _camera_view(given, self.config.band_px)
        return _SightLines(given.T_cam_sensor, given.K, given.dist, view.nearest)

    def _cloud_normals(self, scene: Scene, sr: SurfaceRefinement | None = None) -> np.ndarray:
        """The organized cloud's normals, as the second stage takes them (``sr``'s settings,
        else the config's, else their defaults)."""
        sr = sr or self.config.surface or SurfaceRefinement()
        return estimate_normals_organized(scene.cloud, max_distance=sr.coarse_distance * self.model.diameter, window=sr.normal_window, num_threads=self.num_threads)

    def _scene_surface(self, scene: Scene, sr: SurfaceRefinement, normals: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The cloud's points with normals (``normals``, when found already), ``sampling_fraction``
        of D apart."""
        d = self.model.diameter
        if normals is None:
            normals = self._cloud_normals(scene, sr)
        ok = finite_rows(scene.cloud) & finite_rows(normals)
        spts, snrm = scene.cloud[ok], normals[ok]
        if not len(spts):  # a cloud too sparse for any normal
            return spts.reshape(0, 3), snrm.reshape(0, 3)
        keep = voxel_downsample(spts, sr.sampling_fraction * d, num_threads=self.num_threads)
        return spts[keep], snrm[keep]

    def _surface_hypotheses(self, spts: np.ndarray, snrm: np.ndarray, sr: SurfaceRefinement) -> tuple:
        """The poses S2S voting on the scene's surface finds (see :class:`SurfaceRefinement`),
        each with the MEAM view the sensor sees at that pose."""
        if self._surface_model is None or sr.surface_candidates == 0 or len(spts) < 2:
            return ()
        return self._s2s_poses(spts, snrm, replace(sr.surface_match, max_results=sr.surface_candidates), sr)

    def _s2s_poses(self, spts: np.ndarray, snrm: np.ndarray, cfg: MatchConfig, sr: SurfaceRefinement) -> tuple:
        """The poses the S2S model votes for on the scene points ``spts`` (normals ``snrm``),
        sampled ``surface_sampling_fraction`` of D apart, each with its seen MEAM view."""
        assert self._surface_model is not None, "S2S voting needs the S2S model (the callers check)"
        coarse = voxel_downsample(spts, sr.surface_sampling_fraction * self.model.diameter, num_threads=self.num_threads)
        found = self._surface_model.match(spts[coarse], snrm[coarse], cfg, num_threads=self.num_threads).detections
        return tuple(replace(h, view=self.model.seen_view(h.pose)) for h in found)

    def _part_centre(self, pose: np.ndarray) -> np.ndarray:
        """Where ``pose`` (model -> sensor) puts the part's centre."""
        return pose[:3, :3] @ self._centre + pose[:3, 3]

    def _focused_hypotheses(self, spts: np.ndarray, snrm: np.ndarray, places: tuple, sr: SurfaceRefinement) -> tuple:
        """The poses S2S voting finds on the scene's surface around each of ``places``
        (detections) alone, each with the MEAM view the sensor sees at that pose."""
        centres = np.array([self._part_centre(det.pose) for det in places]).reshape(-1, 3)
        return self._s2s_around(spts, snrm, centres, sr.focus_radius, sr.focus_candidates, sr)

    def _s2s_around(self, spts: np.ndarray, snrm: np.ndarray, centres: np.ndarray, radius: float, count: int, sr: SurfaceRefinement) -> tuple:
        """The best ``count`` poses an S2S vote of its own finds on the scene's surface within
        ``radius`` (fraction of D) of each of ``centres``, with ``focus_ref_fraction`` of
        those points as reference points, each with the MEAM view the sensor sees at that pose."""
        if self._surface_model is None or count == 0:
            return ()
        cfg = replace(sr.surface_match, max_results=count, ref_fraction=sr.focus_ref_fraction)
        found: list = []
        for c in centres:
            near = np.sum((spts - c) ** 2, axis=1) < (radius * self.model.diameter) ** 2
            if np.count_nonzero(near) >= 2:
                found.extend(self._s2s_poses(spts[near], snrm[near], cfg, sr))
        return tuple(found)

    def _unexplained_places(self, spts: np.ndarray, places: tuple, sr: SurfaceRefinement) -> np.ndarray:
        """Up to ``explore_places`` points of the scene's surface ``spts`` that lie on no
        part at ``places`` (detections) and have the most such points within 0.25 D (at
        least a floor): where a part may lie that the votes missed, densest first, each
        ``explore_radius`` of D from the others."""
        d = self.model.diameter
        if len(spts) == 0:
            return np.zeros((0, 3))
        free = np.ones(len(spts), bool)
        workers = as_threads(self.num_threads) or -1  # the queries are per point: the same whatever the split
        if places and self.surface is not None:
            probe = self.surface[0][:: max(1, len(self.surface[0]) // 2000)].astype(np.float64)
            posed = np.concatenate([probe @ det.pose[:3, :3].T + det.pose[:3, 3] for det in places])
            free = cKDTree(posed).query(spts, distance_upper_bound=0.03 * d, workers=workers)[0] > 0.03 * d
        left = spts[free].astype(np.float64)
        if len(left) < 10:
            return np.zeros((0, 3))
        tree = cKDTree(left)
        density = tree.query_ball_point(left, 0.25 * d, return_length=True, workers=workers).astype(np.float64)
        seeds: list[np.ndarray] = []
        # A fifth of a disc of 0.25 D full of samples: a plate seen whole fills more than half
        # of one, what the bin floor's removal leaves a fifteenth.
        least = 0.2 * np.pi * (0.25 / sr.sampling_fraction) ** 2
        while len(seeds) < sr.explore_places:
            k = int(np.argmax(density))
            if density[k] < least:
                break
            seeds.append(left[k])
            density[tree.query_ball_point(left[k], sr.explore_radius * d)] = -1
        return np.array(seeds).reshape(-1, 3)

    def _explored_hypotheses(self, seeds: np.ndarray, pts: np.ndarray, tan: np.ndarray, surface: tuple[np.ndarray, np.ndarray]) -> tuple:
        """B2B-TL votes on the scene's boundary points around each of ``seeds`` alone, and
        S2S votes on its ``surface`` (points, normals) there."""
        sr = self.config.surface
        assert sr is not None, "exploration is a step of the second stage"
        cfg = replace(self.config.match, max_results=sr.focus_candidates, instance_score_fraction=0.0, refine=False)
        found: list = []
        for c in seeds:
            near = np.sum((pts - c) ** 2, axis=1) < (sr.explore_radius * self.model.diameter) ** 2
            if np.count_nonzero(near) >= 2:
                found.extend(self.model.match(pts[near], tan[near], cfg, num_threads=self.num_threads).detections)
        return tuple(found) + self._s2s_around(*surface, seeds, sr.explore_radius, sr.explore_surface_candidates, sr)

    def _second_stage(self, surface: tuple[np.ndarray, np.ndarray], scene: Scene, sight: _SightLines | None, edges: np.ndarray, boundary: np.ndarray, tangents: np.ndarray, brightness: float) -> _SecondStage:
        """The second stage's inputs for ``scene``: its cloud ``surface`` (points, normals),
        ``boundary`` points with their ``tangents``, lines of ``sight``, edge map and
        ``brightness`` (where the cloud's points land)."""
        edge_distance = cv2.distanceTransform(np.where(edges, 0, 255).astype(np.uint8), cv2.DIST_L2, 3)
        return _SecondStage(scene, surface, _core.RefineTargets(*surface, boundary, tangents), sight, edges, edge_distance, brightness)

    def _refine_poses(self, starts: list[np.ndarray], stage: _SecondStage, sr: SurfaceRefinement, *, coarse: bool, image_weight: float, max_turn_deg: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Every pose of ``starts`` through surface ICP (point to point, when ``coarse``) and
        ``rounds`` of joint surface and boundary ICP (with the image's edge rows at
        ``image_weight``, when above 0), none turned more than ``max_turn_deg``, in parallel in
        Rust: poses, fitness, rmse, ICP steps."""
        if not starts:
            return np.zeros((0, 4, 4)), np.zeros(0), np.zeros(0), np.zeros(0, np.int64)
        assert self._samples is not None, "the second stage runs only with a surface"
        d, scene = self.model.diameter, stage.scene
        image_term = (
            (scene.K, scene.dist, np.ascontiguousarray(scene.T_cam_sensor, dtype=np.float64), np.ascontiguousarray(stage.edges), np.ascontiguousarray(stage.edge_distance, dtype=np.float32), float(sr.image_reach), float(image_weight))
            if image_weight > 0 else None
        )
        return self.model._m.refine_poses(
            self._samples, stage.targets, np.ascontiguousarray(starts, dtype=np.float64), coarse=coarse, rounds=sr.rounds,
            coarse_distance=sr.coarse_distance * d, fine_distance=sr.fine_distance * d, boundary_distance=self.config.match.verify_distance * d,
            max_shift=sr.max_shift * d, max_turn_deg=max_turn_deg, max_icp_points=sr.max_icp_points,
            coarse_icp_points=sr.coarse_icp_points, coarse_icp_patience=sr.coarse_icp_patience,
            translation_tolerance=sr.icp_tolerance * d, rotation_tolerance_deg=float(np.degrees(sr.icp_tolerance)), num_threads=as_threads(self.num_threads),
            image=image_term,
        )

    def _polished(self, outputs: tuple, stage: _SecondStage, sr: SurfaceRefinement) -> tuple:
        """The outputs, ranked, each polished by one more joint ICP with the image's edge rows
        (``polish_weight``), turned at most ``polish_max_turn_deg``; scores and ranks stay."""
        if sr.polish_weight <= 0 or not outputs:
            return outputs
        poses, fitness, rmse, iters = self._refine_poses([det.pose for det in outputs], stage, sr, coarse=False, image_weight=sr.polish_weight, max_turn_deg=sr.polish_max_turn_deg)
        return tuple(
            replace(det, pose=poses[i], icp_fitness=float(fitness[i]), icp_rmse=float(rmse[i]), icp_iterations=det.icp_iterations + int(iters[i]))
            for i, det in enumerate(outputs)
        )

    def _refine_on_surface(self, detections: tuple, stage: _SecondStage, sr: SurfaceRefinement, *, with_turns: bool = True) -> list:
        """``detections`` through the second stage, best first, all of them (``min_score`` and
        one pose per place come after; see :class:`SurfaceRefinement`); their half turns and
        nudges are tried only ``with_turns`` (turn margins are measured either way)."""
        if not detections:
            return []
        scene, sight, edges, edge_distance = stage.scene, stage.sight, stage.edges, stage.edge_distance

        def polish(starts: list[np.ndarray], coarse: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
            return self._refine_poses(starts, stage, sr, coarse=coarse, image_weight=sr.image_weight, max_turn_deg=sr.max_turn_deg)

        def scored(poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            """Image edge scores of ``poses`` and, per pose, of its half turns."""
            n, nf = len(poses), len(self._flips)
            sc = self._image_edge_scores(np.concatenate([poses, _each_turned(poses, self._flips)]), scene, edges, edge_distance, sr.edge_tolerance_px)
            return sc[:n], sc[n:].reshape(n, nf)

        def final_score(edge_score, surface_fitness):
            return (1 - sr.surface_weight) * edge_score + sr.surface_weight * surface_fitness


        telling_measured = sr.clear_telling_edges > 0 or sr.telling_turn_gap > 0
        # The image's contrast along the telling edges stands in for the edge map only where
        # the light is too poor for the detector to show them.
        in_the_dark = stage.brightness < sr.contrast_below

        def telling_of(poses: np.ndarray) -> np.ndarray:
            """Their telling edges' share the image shows (NaN when neither its cap nor its
            turns are on: nothing uses it)."""
            if not telling_measured:
                return np.full(len(poses), np.nan)
            return self._telling_edges_seen(poses, scene, edge_distance, sight, sr.edge_tolerance_px)

        poses, fitness, rmse, iters = polish([det.pose for det in detections], True)
        # Each pose's contrast margins (dark images only), measured once while it stands:
        # the contrast's turn and the confidence both ask for them.
        contrast_rows = np.full((len(poses), len(self._flips)), np.nan)
        contrast_known = np.zeros(len(poses), dtype=bool)

        def contrast_of(among: list[int]) -> np.ndarray:
            """``_contrast_margins`` of the poses ``among``, (len(among), turns)."""
            todo = [i for i in among if not contrast_known[i]]
            if todo:
                contrast_rows[todo] = self._contrast_margins(poses[todo], stage)
                contrast_known[todo] = True
            return contrast_rows[among]

        # Edges are scored again at the refined pose, in the image: two hypotheses for one
        # instance (a plate and its 180-degree flip, alike in outline and surface) differ in
        # the thin features only the camera resolves.
        edge, raw = scored(poses)
        telling = telling_of(poses)

        def try_turns(turned: np.ndarray, turn_scores: np.ndarray, worth_trying, better) -> set[int]:
            """Per pose ``i``, its turned pose (``turned[i]``, one per turn) that explains the
            image best (``turn_scores``, before refining) is refined when ``worth_trying(i,
            that score)``, and replaces the pose when ``better(i, refined edge score, refined
            fitness, refined telling share)``; returns the replaced ``i``. Only one turn per
            pose is refined: refining is the costly part."""
            tried = [i for i in range(len(poses)) if worth_trying(i, turn_scores[i].max())]
            if not tried:
                return set()
            t_poses, t_fit, t_rmse, t_iters = polish([turned[i, int(np.argmax(turn_scores[i]))] for i in tried], False)
            t_edge, t_raw = scored(t_poses)
            t_telling = telling_of(t_poses)
            replaced = set()
            for j, i in enumerate(tried):
                if better(i, t_edge[j], t_fit[j], t_telling[j]):
                    poses[i], edge[i], raw[i], fitness[i], rmse[i], telling[i] = t_poses[j], t_edge[j], t_raw[j], t_fit[j], t_rmse[j], t_telling[j]
                    iters[i] += t_iters[j]
                    contrast_known[i] = False
                    replaced.add(i)
            return replaced

        def turned(turns: list[np.ndarray], align: bool, among: list[int]) -> tuple[np.ndarray, np.ndarray]:
            """The poses ``among`` turned by each of ``turns`` (aligned in the image, when
            ``align``), (n, turns, 4, 4), and their image edge scores, (n, turns); the other
            poses' turns score -inf."""
            out = np.repeat(poses[:, None], len(turns), axis=1)
            scores = np.full((len(poses), len(turns)), -np.inf)
            if among:
                some = _each_turned(poses[among], turns)
                if align:
                    some = self._aligned_in_image(some, scene, edges, edge_distance, sr.flip_align)
                out[among] = some.reshape(len(among), len(turns), 4, 4)
                scores[among] = self._image_edge_scores(some, scene, edges, edge_distance, sr.edge_tolerance_px).reshape(len(among), len(turns))
            return out, scores

        def half_turns(among: list[int]) -> None:
            """The poses ``among`` against their half turns (see :class:`SurfaceRefinement`)."""
            # A half turn replaces the pose only when it explains the image clearly better.
            flipped, flip_scores = turned(self._flips, sr.flip_align > 0, among)
            replaced = try_turns(flipped, flip_scores, lambda i, best: best > edge[i] - sr.flip_margin, lambda i, e, f, t: e > edge[i] + sr.flip_margin)
            if sr.telling_turn_gap > 0:
                # ... or when the image shows that turn's telling edges and not the pose's, and
                # it fits about as well. (The turn tried is still the one that explains the
                # image best: a plate posed ridges down has its outline for telling edges,
                # which the image shows whichever side is up.)
                gap = sr.telling_turn_gap
                kept = [i for i in among if i not in replaced]
                best_turn = np.full(len(poses), -np.inf)
                if kept:
                    chosen = np.argmax(flip_scores[kept], axis=1)
                    best_turn[kept] = np.nan_to_num(telling_of(flipped[kept, chosen]), nan=-np.inf)
                own = np.nan_to_num(telling, nan=np.inf)
                replaced |= try_turns(
                    flipped, flip_scores, lambda i, best: best_turn[i] >= own[i] + gap,
                    lambda i, e, f, t: t >= own[i] + gap and final_score(e, f) >= final_score(edge[i], fitness[i]) - sr.flip_margin,
                )
            if sr.contrast_turn_gap > 0 and in_the_dark:
                # ... or when the image's contrast along a turn's telling edges beats the
                # pose's by the gap, and it fits about as well: that turn is tried.
                kept = [i for i in among if i not in replaced]
                ahead = np.full(flip_scores.shape, -np.inf)
                if kept:
                    ahead[kept] = np.nan_to_num(-contrast_of(kept), nan=-np.inf)
                try_turns(
                    flipped, ahead, lambda i, best: best >= sr.contrast_turn_gap,
                    lambda i, e, f, t: final_score(e, f) >= final_score(edge[i], fitness[i]) - sr.flip_margin,
                )

        everyone = list(range(len(poses)))
        if self._flips and with_turns:
            half_turns(everyone)
        if self._nudges and with_turns:
            # A pose ICP left a few degrees off: the nudge replaces it when its final score is
            # higher; a pose so nudged faces its half turns again (nudged, a pose turned over
            # can outscore the truth's side left as it was).
            nudged = try_turns(*turned(self._nudges, False, everyone), lambda i, best: best > edge[i], lambda i, e, f, t: final_score(e, f) > final_score(edge[i], fitness[i]))
            if self._flips and sr.turn_recheck:
                half_turns(sorted(nudged))
        violations = self._free_space_violations(poses, sight, sr)
        free_space = np.clip(1 - sr.free_space_weight * violations, 0.0, 1.0)
        space = self._free_space_margins(poses, violations, sight, sr)
        seen_evidence = self._turn_evidence_seen(poses, sight) if sr.clear_evidence > 0 else np.full(len(poses), np.nan)
        # The image's contrast along the telling edges, against each half turn's: judged only
        # where every turn's is (a turn nothing tells from the pose leaves it a coin toss).
        contrast = contrast_of(everyone).min(axis=1, initial=np.inf) if sr.clear_telling_contrast > 0 and in_the_dark and self._flips else np.full(len(poses), np.nan)
        refined = []
        for i, det in enumerate(detections):
            margin = edge[i] - raw[i].max() if raw.shape[1] else float("nan")
            # Where the image shows nothing that tells the side either (no telling edge in
            # view, or its share at most the floor), a pose the surface evidence calls a coin
            # toss is a blind one: its floor is lower.
            blind = telling_measured and not telling[i] > sr.telling_edges_floor
            # ... unless its contrast tells the side clearly.
            blind = blind and not contrast[i] >= sr.clear_telling_contrast
            evidence_floor = sr.blind_toss_confidence if blind else 0.5
            # The image decides a side by its edges (the margin) or by its contrast along the telling ones.
            decided = _turn_confidence(margin, sr.clear_margin)
            shown = _turn_confidence(telling[i] - sr.telling_edges_floor, sr.clear_telling_edges - sr.telling_edges_floor) if sr.clear_telling_edges > 0 else 1.0
            if np.isfinite(contrast[i]):
                by_contrast = _turn_confidence(contrast[i], sr.clear_telling_contrast)
                decided, shown = max(decided, by_contrast), max(shown, by_contrast)
            if np.isfinite(space[i]):  # ... or by the free space its half turns would claim
                decided = max(decided, _turn_confidence(space[i], sr.clear_free_space))
            conf = min(decided, _turn_confidence(seen_evidence[i], sr.clear_evidence, evidence_floor), shown)
            score = final_score(edge[i], fitness[i]) * conf * free_space[i]
            refined.append(
                replace(det, pose=poses[i], score=float(score), icp_fitness=float(fitness[i]), icp_rmse=float(rmse[i]),
                        icp_iterations=int(iters[i]), turn_margin=float(margin), turn_confidence=float(conf))
            )
        refined.sort(key=lambda x: -x.score)
        return refined

    def _spun(self, places: tuple, stage: _SecondStage, sr: SurfaceRefinement) -> tuple:
        """Per place, its ``spin_tries`` turns (of the spins) that explain the image best, unrefined."""
        if not places:
            return ()
        n = len(self._spins)
        out = _each_turned(np.array([det.pose for det in places]), self._spins)
        s = self._image_edge_scores(out, stage.scene, stage.edges, stage.edge_distance, sr.edge_tolerance_px).reshape(len(places), n)
        picked = []
        for i, det in enumerate(places):
            for j in np.argsort(-s[i], kind="stable")[: sr.spin_tries]:
                picked.append(replace(det, pose=out[i * n + j]))
        return tuple(picked)

    def _one_per_place(self, ranked: list, sr: SurfaceRefinement, k_out: int, *, least_confidence: float = 0.0) -> tuple:
        """The best ``k_out`` of ``ranked`` (best first) scoring at least ``min_score`` and
        sure of their side by ``least_confidence``, no two of them in one place (see
        :class:`SurfaceRefinement`)."""
        d = self.model.diameter
        probe, reach = self._shape_probe
        kept: list = []
        places: list[np.ndarray] = []
        shapes: list = []
        for det in ranked:
            if det.score < self.config.match.min_score or det.turn_confidence < least_confidence:
                continue
            c = self._part_centre(det.pose)
            # One instance per place: parts cannot interpenetrate.
            if any(np.linalg.norm(c - q) < sr.same_place * d for q in places):
                continue
            # ... nor fill one space: a pose whose surface lies on a kept one's (a part and its
            # half-turned twin) is that instance again. The mean distance is at least the
            # distance between the probes' centroids less ``reach``: farther shapes are
            # not queried.
            here = probe @ det.pose[:3, :3].T + det.pose[:3, 3]
            mid = here.mean(axis=0)
            if any(np.linalg.norm(mid - m) < reach + (sr.same_shape + 1e-3) * d and float(np.mean(t.query(here)[0])) < sr.same_shape * d for m, t in shapes):
                continue
            kept.append(det)
            places.append(c)
            shapes.append((mid, cKDTree(here)))
            if len(kept) == k_out:
                break
        return tuple(kept)

    def estimate(self, scene: Scene) -> Estimate:
        """The top K poses in ``scene`` (``config.match.max_results``), best first. An empty
        result where nothing is found: the region of interest holds no point, the edges give
        too few boundary points, or (with the part's surface) the cloud's points lie too far
        apart for any normal."""
        with _library_pools(as_threads(self.num_threads)):
            return self._estimate(scene)

    def _estimate(self, scene: Scene) -> Estimate:
        if not isinstance(scene, Scene):
            raise InvalidInputError(f"`scene` must be a ppf_meam.Scene, got {type(scene).__name__}")
        if scene.units != self.model.units:
            raise InvalidInputError(f"`scene` is in {scene.units!r} but the model is in {self.model.units!r}: convert one of them")
        t = {}
        t0 = time.perf_counter()
        gray = scene.gray()
        edges = edge_map(self.edges, gray)
        t["edges"] = (time.perf_counter() - t0) * 1e3
        t0 = time.perf_counter()
        d = self.model.diameter
        cfg = self.config
        given = scene

        brightness: float | None = None
        added = False

        def nothing(points: np.ndarray, reason: str) -> Estimate:
            empty = np.zeros((0, 4, 4))
            return Estimate(empty, empty, MatchResult((), 0, 0, 0, {}), t, edges, points, cloud_edges_added=added, brightness=brightness, empty_reason=reason)

        _check_cloud_size(scene, d)
        if scene.roi is not None:
            inside = scene.roi.contains(scene.cloud)
            if not inside.any():
                return nothing(np.zeros((0, 3), np.float32), f"no cloud point lies in the region of interest (is it in the cloud's units, {scene.units}, and sensor frame?)")
            # A new cloud (the caller's stays as it was), in one pass.
            scene = replace(scene, cloud=np.where(inside[..., None], scene.cloud.astype(np.float32, copy=False), np.float32(np.nan)))
        if cfg.background_planes > 0:
            scene = self._without_background(scene)
        t["background"] = (time.perf_counter() - t0) * 1e3
        t0 = time.perf_counter()
        view = _camera_view(scene, cfg.band_px)
        t["boundary"] = (time.perf_counter() - t0) * 1e3
        normals = None
        if cfg.cloud_edges is not None:
            t0 = time.perf_counter()
            dark_below = cfg.cloud_edges.dark_below
            dark = True
            if dark_below is not None:
                brightness = _median_gray(gray, view.flat)
                dark = brightness < dark_below
            if dark:
                normals = self._cloud_normals(scene)
                edges = edges | _cloud_edge_map(scene, view, normals, cfg.cloud_edges, d, self.num_threads)
                added = True
            t["cloud_edges"] = (time.perf_counter() - t0) * 1e3
        t0 = time.perf_counter()
        pts = _points_on_edges(view, scene, edges, cfg.foreground_tolerance * d)
        t["boundary"] += (time.perf_counter() - t0) * 1e3
        if len(pts) < cfg.tangent_k:
            # Which it is, by the light where the cloud's points land (an all-white image was told "too dark").
            if len(view.flat) == 0:
                return nothing(pts, "no cloud point lands in the image: the calibration (T_cam_sensor) or K is off")
            level = _median_gray(gray, view.flat)
            why = ("too dark for the edge detector" if level < 0.3 else "over-exposed: saturated where the parts lie" if level > 0.95
                   else "the calibration off, or edges the detector does not find")
            return nothing(pts, f"{len(pts)} boundary points (cloud points under the image's edges; {cfg.tangent_k} needed): "
                                f"the image shows few edges where the cloud has points (median gray {level * 255:.0f} there: {why})")
        t0 = time.perf_counter()
        found = pts
        pts, tan = sample_edge_points(pts, cfg.sampling_fraction * d, k=cfg.tangent_k, inlier_fraction=cfg.tangent_inlier_fraction, num_threads=self.num_threads)
        t["tangents"] = (time.perf_counter() - t0) * 1e3
        if len(pts) < 2:
            return nothing(pts, f"{len(pts)} boundary point(s) left after sampling them {cfg.sampling_fraction:g} D apart and fitting their tangents "
                                f"(tangent_k {cfg.tangent_k}, lines within {cfg.tangent_inlier_fraction:g} of the sampling): too few to pair"
                                + _under_spacing("EstimatorConfig sampling_fraction", cfg.sampling_fraction, d, _points_spacing(found), "boundary points", scene.units))
        surface = cfg.surface if self.surface is not None else None
        k_out = cfg.match.max_results
        # With surface refinement the match hands on more candidates and lets the rescoring choose.
        mcfg = cfg.match if surface is None else replace(cfg.match, max_results=min(k_out * surface.candidate_factor, MAX_RESULTS), instance_score_fraction=0.0)
        res = self.model.match(pts, tan, mcfg, num_threads=self.num_threads)
        for k, v in res.timings_ms.items():
            t[f"match.{k}"] = v
        voted_none = len(res) == 0
        if surface is not None and len(res):
            t0 = time.perf_counter()
            scene_surface = self._scene_surface(scene, surface, normals)
            t["surface.normals"] = (time.perf_counter() - t0) * 1e3
            if len(scene_surface[0]) < 3:
                # No surface to judge a pose on (the cloud's points too far apart for normals):
                # no pose the second stage could stand behind.
                cd = surface.coarse_distance
                return nothing(pts, f"the cloud's points lie too far apart for surface normals: {_cloud_spacing(scene.cloud):.3g} {scene.units}, and a normal takes "
                                    f"its neighbours within SurfaceRefinement coarse_distance = {cd:g} D = {cd * d:.3g} {scene.units} (raise it, or is the cloud in the model's units?)")
            t0 = time.perf_counter()
            res = replace(res, detections=res.detections + self._surface_hypotheses(*scene_surface, surface))
            t["surface.voting"] = (time.perf_counter() - t0) * 1e3
            t0 = time.perf_counter()
            # Lines of sight for the free-space check, the turn evidence and the telling edges'
            # occlusion (their share and their contrast), only when one of them is on.
            wants_sight = (surface.free_space_weight, surface.clear_evidence, surface.clear_telling_edges, surface.telling_turn_gap, surface.clear_telling_contrast, surface.contrast_turn_gap)
            sight = self._sight_lines(given, scene, view) if any(w > 0 for w in wants_sight) else None
            if brightness is None:
                brightness = _median_gray(gray, view.flat)
            stage = self._second_stage(scene_surface, scene, sight, edges, pts, tan, brightness)
            ranked = self._refine_on_surface(res.detections, stage, surface)
            t["surface.refine"] = (time.perf_counter() - t0) * 1e3
            if surface.focus_factor > 0 and self._surface_model is not None:
                t0 = time.perf_counter()
                focused = self._focused_hypotheses(*scene_surface, self._one_per_place(ranked, surface, surface.focus_factor * k_out), surface)
                t["surface.focus_voting"] = (time.perf_counter() - t0) * 1e3
                t0 = time.perf_counter()
                # Stable sorts: equal scores keep the first stage's order.
                ranked = sorted(ranked + self._refine_on_surface(focused, stage, surface, with_turns=False), key=lambda x: -x.score)
                t["surface.focus_refine"] = (time.perf_counter() - t0) * 1e3
            if surface.explore_places > 0:
                t0 = time.perf_counter()
                seeds = self._unexplained_places(scene_surface[0], self._one_per_place(ranked, surface, 2 * k_out), surface)
                explored = self._explored_hypotheses(seeds, pts, tan, scene_surface)
                ranked = sorted(ranked + self._refine_on_surface(explored, stage, surface), key=lambda x: -x.score)
                t["surface.explore"] = (time.perf_counter() - t0) * 1e3
            if self._spins:
                t0 = time.perf_counter()
                spun = self._spun(self._one_per_place(ranked, surface, surface.spin_factor * k_out), stage, surface)
                ranked = sorted(ranked + self._refine_on_surface(spun, stage, surface, with_turns=False), key=lambda x: -x.score)
                t["surface.spin"] = (time.perf_counter() - t0) * 1e3
            candidates = tuple(ranked)
            # Only the outputs ask for a sure side: the places searched again above are all
            # those the ranking holds, whatever their side.
            outputs = self._one_per_place(ranked, surface, k_out, least_confidence=surface.min_turn_confidence)
            t0 = time.perf_counter()
            res = replace(res, detections=self._polished(outputs, stage, surface))
            if surface.polish_weight > 0:
                t["surface.polish"] = (time.perf_counter() - t0) * 1e3
        else:
            candidates = res.detections
        poses = res.poses
        reason = None
        if len(poses) == 0 and voted_none:  # said, as every other way to nothing is, with the setting that may have made it
            reason = (f"no pose of the B2B-TL vote passed its verification ({len(pts)} boundary points voted"
                      + _under_spacing("MatchConfig verify_distance", cfg.match.verify_distance, d, _points_spacing(pts), "boundary points", scene.units) + ")")
        elif len(poses) == 0 and surface is not None:
            best = max((c.score for c in candidates), default=float("nan"))
            sure = sum(c.turn_confidence >= surface.min_turn_confidence for c in candidates)
            reason = (f"no pose was left after the second stage's refinement and checks ({len(candidates)} weighed, the best scoring {best:.3f} against "
                      f"min_score {cfg.match.min_score:g}" + (f"; {sure} sure of their side by min_turn_confidence {surface.min_turn_confidence:g}" if surface.min_turn_confidence > 0 else "")
                      + _under_spacing("SurfaceRefinement fine_distance", surface.fine_distance, d, _cloud_spacing(scene.cloud), "cloud's points", scene.units) + ")")
        return Estimate(poses, np.einsum("ij,njk->nik", scene.T_cam_sensor, poses), res, t, edges, pts, candidates, added, brightness, empty_reason=reason)
