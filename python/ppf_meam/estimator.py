"""PPF-MEAM end to end: edges in the 2D image -> boundary points of the 3D cloud -> tangent
lines -> B2B-TL matching against a MEAM model -> ranked poses (model -> sensor and camera)."""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from typing import Protocol

import cv2
import numpy as np

from ._validate import InvalidInputError
from .model import MatchConfig, MatchResult, PPFModel
from .pointcloud import estimate_tangents, voxel_downsample

__all__ = ["Scene", "EdgeDetector", "CannyEdges", "boundary_points", "EstimatorConfig", "Estimate", "PoseEstimator"]

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class Scene:
    """One capture: a 2D image, an organized 3D cloud and the calibration between them.

    Attributes
    ----------
    image : (H, W) uint8 or float in [0, 1], or (H, W, 3) uint8 BGR
    cloud : (H', W', 3) float32, sensor frame, NaN = no data, in ``units``
    K : (3, 3) camera intrinsics; dist : (5,) OpenCV distortion (k1, k2, p1, p2, k3)
    T_cam_sensor : (4, 4) maps sensor coordinates to camera coordinates (identity when the
        cloud is registered to the image)
    units : length unit of the cloud, e.g. "mm"
    """

    image: np.ndarray = field(repr=False)
    cloud: np.ndarray = field(repr=False)
    K: np.ndarray = field(repr=False)
    dist: np.ndarray = field(default_factory=lambda: np.zeros(5), repr=False)
    T_cam_sensor: np.ndarray = field(default_factory=lambda: np.eye(4), repr=False)
    units: str = "mm"

    def __post_init__(self) -> None:
        img = self.image
        if not isinstance(img, np.ndarray) or img.ndim not in (2, 3) or (img.ndim == 3 and img.shape[2] != 3):
            raise InvalidInputError(f"`image` must be (H, W) gray or (H, W, 3) colour, got {getattr(img, 'shape', type(img))}")
        if img.dtype != np.uint8 and not np.issubdtype(img.dtype, np.floating):
            raise InvalidInputError(f"`image` must be uint8 or float in [0, 1], got dtype {img.dtype}")
        c = self.cloud
        if not isinstance(c, np.ndarray) or c.ndim != 3 or c.shape[2] != 3 or not np.issubdtype(c.dtype, np.floating):
            raise InvalidInputError(f"`cloud` must be an organized (H, W, 3) float array, got {getattr(c, 'shape', type(c))}")
        if not np.isfinite(c).all(axis=2).any():
            raise InvalidInputError("`cloud` has no valid point (all NaN)")
        K = np.asarray(self.K, dtype=np.float64)
        if K.shape != (3, 3) or not (K[0, 0] > 0 and K[1, 1] > 0 and K[2, 2] == 1):
            raise InvalidInputError(f"`K` must be calibrated intrinsics (fx, fy > 0, K[2, 2] = 1), got {K.tolist()}")
        T = np.asarray(self.T_cam_sensor, dtype=np.float64)
        if T.shape != (4, 4) or not np.allclose(T[:3, :3].T @ T[:3, :3], np.eye(3), atol=1e-6):
            raise InvalidInputError("`T_cam_sensor` must be a 4x4 rigid transform")
        d = np.asarray(self.dist, dtype=np.float64).ravel()
        if d.shape != (5,):
            raise InvalidInputError(f"`dist` must hold 5 coefficients, got {d.shape}")
        if self.registered and c.shape[:2] != img.shape[:2]:
            raise InvalidInputError(f"`cloud` {c.shape[:2]} and `image` {img.shape[:2]} differ in size but no calibration (T_cam_sensor) relates them")
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "T_cam_sensor", T)
        object.__setattr__(self, "dist", d)

    @property
    def registered(self) -> bool:
        """The cloud lies on the image grid (same pixels, identity extrinsic, no distortion)."""
        return bool(np.allclose(self.T_cam_sensor, np.eye(4)) and not np.any(self.dist))

    def gray(self) -> np.ndarray:
        img = self.image
        if np.issubdtype(img.dtype, np.floating):
            img = np.clip(np.round(img * 255), 0, 255).astype(np.uint8)
        return cv2.cvtColor(img, cv2.COLOR_BGR2GRAY) if img.ndim == 3 else img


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

    def __call__(self, gray: np.ndarray) -> np.ndarray:
        return cv2.Canny(gray, self.low, self.high) > 0


def boundary_points(scene: Scene, edges: np.ndarray, *, band_px: int | None = None, depth_tolerance: float = 0.01) -> np.ndarray:
    """3D points (sensor frame) of the cloud that lie on edge pixels and are seen by the camera.

    Registered clouds: the points at edge pixels. Otherwise every valid point is projected into
    the image (with distortion); points hidden behind nearer ones at the same pixel (z-buffer,
    ``depth_tolerance`` relative) are dropped; the rest are kept when they land within
    ``band_px`` of an edge pixel (default: the image pixels per cloud pixel, at least 1).
    """
    if edges.shape != scene.image.shape[:2] or edges.dtype != bool:
        raise InvalidInputError(f"`edges` must be a boolean map of the image's size {scene.image.shape[:2]}, got {edges.shape} {edges.dtype}")
    cloud = scene.cloud.astype(np.float32)
    valid = np.isfinite(cloud).all(axis=2)
    if scene.registered:
        return cloud[valid & edges]
    pts = cloud[valid].astype(np.float64)
    T = scene.T_cam_sensor
    pc = pts @ T[:3, :3].T + T[:3, 3]
    front = pc[:, 2] > 0
    pts, pc = pts[front], pc[front]
    uv, _ = cv2.projectPoints(pc.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), scene.K, scene.dist)
    uv = np.round(uv.reshape(-1, 2)).astype(np.int64)
    h, w = edges.shape
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
    pts, pc, uv = pts[inside], pc[inside], uv[inside]
    if band_px is None:
        ratio = max(h / cloud.shape[0], w / cloud.shape[1])
        band_px = max(1, int(np.ceil(ratio)))
    flat = uv[:, 1] * w + uv[:, 0]
    zbuf = np.full(h * w, np.inf)
    np.minimum.at(zbuf, flat, pc[:, 2])
    # A point is seen when nothing nearer projects to its pixel's neighbourhood.
    zmin = cv2.erode(zbuf.reshape(h, w).astype(np.float32), np.ones((2 * band_px + 1,) * 2, np.uint8)).reshape(-1)
    seen = pc[:, 2] <= zmin[flat] * (1 + depth_tolerance)
    band = cv2.dilate(edges.astype(np.uint8), np.ones((2 * band_px + 1,) * 2, np.uint8)).reshape(-1) > 0
    return pts[seen & band[flat]].astype(np.float32)


@dataclass(frozen=True)
class EstimatorConfig:
    """Scene-side settings of :class:`PoseEstimator` (lengths as fractions of D).

    ``match`` carries the paper's P_ref / P_referred and the rest of the matching options."""

    match: MatchConfig = MatchConfig(ref_fraction=0.2, referred_fraction=0.2)
    sampling_fraction: float = 0.02
    tangent_k: int = 8
    tangent_inlier_fraction: float = 0.5
    band_px: int | None = None


@dataclass(frozen=True)
class Estimate:
    """Ranked poses of one scene and how they came about."""

    poses_sensor: np.ndarray = field(repr=False)
    poses_camera: np.ndarray = field(repr=False)
    match: MatchResult
    timings_ms: dict[str, float]
    edges: np.ndarray = field(repr=False)
    boundary: np.ndarray = field(repr=False)

    def __len__(self) -> int:
        return len(self.poses_sensor)


class PoseEstimator:
    """PPF-MEAM: ``PoseEstimator(model, edges=CannyEdges()).estimate(scene)``."""

    def __init__(self, model: PPFModel, *, edges: EdgeDetector | None = None, config: EstimatorConfig | None = None, num_threads: int | None = None) -> None:
        if not isinstance(model, PPFModel) or model.kind != "boundary":
            raise InvalidInputError("`model` must be a boundary PPFModel (e.g. from ppf_meam.meam.build_meam_model)")
        self.model = model
        self.edges = edges or CannyEdges()
        self.config = config or EstimatorConfig()
        self.num_threads = num_threads

    def estimate(self, scene: Scene) -> Estimate:
        if not isinstance(scene, Scene):
            raise InvalidInputError(f"`scene` must be a ppf_meam.Scene, got {type(scene).__name__}")
        if scene.units != self.model.units:
            raise InvalidInputError(f"`scene` is in {scene.units!r} but the model is in {self.model.units!r}: convert one of them")
        t = {}
        t0 = time.perf_counter()
        edges = np.asarray(self.edges(scene.gray()), dtype=bool)
        t["edges"] = (time.perf_counter() - t0) * 1e3
        t0 = time.perf_counter()
        d = self.model.diameter
        cfg = self.config
        pts = boundary_points(scene, edges, band_px=cfg.band_px)

        def nothing(points: np.ndarray) -> Estimate:
            empty = np.zeros((0, 4, 4))
            return Estimate(empty, empty, MatchResult((), 0, 0, 0, {}), t, edges, points)

        t["boundary"] = (time.perf_counter() - t0) * 1e3
        if len(pts) < cfg.tangent_k:
            return nothing(pts)
        t0 = time.perf_counter()
        voxel = cfg.sampling_fraction * d
        pts = pts[voxel_downsample(pts, voxel, num_threads=self.num_threads)]
        if len(pts) < cfg.tangent_k:
            return nothing(pts)
        idx, tan = estimate_tangents(pts, inlier_distance=cfg.tangent_inlier_fraction * voxel, k=cfg.tangent_k, num_threads=self.num_threads)
        t["tangents"] = (time.perf_counter() - t0) * 1e3
        if len(idx) < 2:
            return nothing(pts)
        res = self.model.match(pts[idx], tan, cfg.match, num_threads=self.num_threads)
        for k, v in res.timings_ms.items():
            t[f"match.{k}"] = v
        poses = res.poses
        return Estimate(poses, np.einsum("ij,njk->nik", scene.T_cam_sensor, poses), res, t, edges, pts[idx])
