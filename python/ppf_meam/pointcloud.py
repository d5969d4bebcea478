"""Point-set preparation and ICP: voxel sampling, normals, tangent lines, registration.

Shapes: points are (N, 3) float32, organized clouds (H, W, 3) float32 with NaN for no data.
Lengths are in the caller's unit (millimetres by convention). Heavy work runs in the Rust core
with the GIL released; ``num_threads=None`` uses every core, and results never depend on it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from . import _core
from ._records import equal_by_value
from ._validate import (
    InvalidInputError,
    as_cloud,
    as_directions,
    as_matrix,
    as_points,
    as_pose,
    as_threads,
    finite_rows,
    flag,
    fraction,
    in_range,
    is_number,
    positive,
    whole,
)

__all__ = [
    "voxel_downsample",
    "estimate_normals_organized",
    "estimate_normals",
    "estimate_tangents",
    "sample_edge_points",
    "organized_to_points",
    "organized_edges",
    "dominant_planes",
    "icp",
    "ICPResult",
]


#: The most neighbours a tangent fit takes: every pair of them proposes a line that every
#: neighbour is tested against (k^3 work a point: 64 takes seconds on 10,000 points, 1000 hours).
MAX_TANGENT_K = 64
#: The farthest from the origin a point may lie for ICP (the points' unit): the core's float32
#: distances keep no sub-unit detail beyond, and their squares overflow near 1e19.
MAX_ICP_COORDINATE = 1e9


def _voxel_size(points: np.ndarray, voxel_size: float) -> float:
    """``voxel_size``, positive and large enough that the points' voxel indices (64-bit) do not
    overflow (they would saturate, and distant points share a voxel)."""
    size = positive(voxel_size, "voxel_size")
    reach = float(np.fmax.reduce(np.abs(points), axis=None, initial=0.0))  # NaN skipped without a mask (per estimate: 0.4 ms on 300k points)
    if not np.isfinite(reach):  # an inf point: skipped too, as the core skips it
        reach = float(np.abs(points[finite_rows(points)]).max(initial=0.0))
    if reach / size >= 2.0**62:
        raise InvalidInputError(f"`voxel_size` {voxel_size!r} is too small for points reaching {reach:g} from the origin: their voxel indices would overflow")
    return size


def voxel_downsample(points: np.ndarray, voxel_size: float, *, num_threads: int | None = None) -> np.ndarray:
    """Indices of one representative point per voxel of edge ``voxel_size``.

    The representative is the input point nearest its voxel's centroid, so attached normals or
    tangents stay valid. Non-finite points are skipped. Returns int64 indices in voxel order.
    """
    pts = as_points(points, "points", allow_nan=True)
    return _core.voxel_downsample(pts, _voxel_size(pts, voxel_size), as_threads(num_threads))


def estimate_normals_organized(
    cloud: np.ndarray,
    *,
    max_distance: float,
    window: int = 2,
    viewpoint: tuple[float, float, float] = (0.0, 0.0, 0.0),
    num_threads: int | None = None,
) -> np.ndarray:
    """Normals of an organized (H, W, 3) cloud from its grid neighbours.

    PCA over the ``(2 * window + 1)**2`` grid neighbourhood, using only neighbours within
    ``max_distance`` (length unit) of the centre so normals do not bend over depth jumps.
    Normals face ``viewpoint`` (the sensor origin, for a cloud in the sensor frame).
    Returns (H, W, 3) float32 unit normals, NaN where there is no data or no plane.
    """
    c = as_cloud(cloud, "cloud")
    # (2 w + 1)^2 neighbours a point: beyond 32 (4225) a normal is no longer local.
    whole(window, "window", 1, 32)
    vp = as_matrix(viewpoint, "viewpoint", (3,))
    return _core.normals_organized(c, int(window), positive(max_distance, "max_distance"), (float(vp[0]), float(vp[1]), float(vp[2])), as_threads(num_threads))


def estimate_normals(
    points: np.ndarray,
    *,
    k: int = 12,
    viewpoint: tuple[float, float, float] | None = None,
    num_threads: int | None = None,
) -> np.ndarray:
    """Normals of unorganized points by PCA over the ``k`` nearest neighbours.

    With ``viewpoint`` they face it; without, they face away from the centroid (right for a
    closed object). Returns (N, 3) float32; NaN where the neighbourhood has no plane.
    """
    pts = as_points(points, "points")
    whole(k, "k", 3, 10_000)
    vp = None
    if viewpoint is not None:
        x, y, z = as_matrix(viewpoint, "viewpoint", (3,))
        vp = (float(x), float(y), float(z))
    return _core.normals_knn(pts, int(k), vp, as_threads(num_threads))


def estimate_tangents(
    points: np.ndarray,
    *,
    inlier_distance: float,
    k: int = 10,
    min_inlier_fraction: float = 0.6,
    num_threads: int | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Tangent lines of boundary points by a robust line fit over the ``k`` nearest neighbours.

    Every pair of neighbours proposes a line through the point's neighbourhood; the line with
    the most neighbours within ``inlier_distance`` wins and is refined by PCA. Points with fewer
    than ``min_inlier_fraction * k`` supporting neighbours are dropped (corners, blobs).
    ``k`` is at most ``MAX_TANGENT_K``.

    Returns
    -------
    indices : (M,) int64
        Kept points.
    tangents : (M, 3) float32
        Unit directions; a tangent line has no sign, and nothing downstream depends on it.
    """
    pts = as_points(points, "points")
    whole(k, "k", 3, MAX_TANGENT_K)
    return _core.tangents(
        pts, int(k), positive(inlier_distance, "inlier_distance"), fraction(min_inlier_fraction, "min_inlier_fraction", allow_zero=True), as_threads(num_threads)
    )


def sample_edge_points(
    points: np.ndarray, voxel_size: float, *, k: int = 8, inlier_fraction: float = 0.5, num_threads: int | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Edge points as B2B-TL wants them: one per voxel of ``voxel_size``, each with its tangent
    line (neighbours ``k``, line inlier distance ``inlier_fraction * voxel_size``).

    Returns ``(points, tangents)`` of the kept points; both empty when fewer than ``k`` points
    survive the voxel grid."""
    pts = as_points(points, "points", allow_empty=True)
    whole(k, "k", 3, MAX_TANGENT_K)
    inlier_fraction = positive(inlier_fraction, "inlier_fraction")
    if len(pts):
        pts = pts[voxel_downsample(pts, voxel_size, num_threads=num_threads)]
    if len(pts) < k:
        return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.float32)
    idx, tan = estimate_tangents(pts, inlier_distance=inlier_fraction * voxel_size, k=k, num_threads=num_threads)
    return pts[idx], tan


def organized_to_points(cloud: np.ndarray, normals: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray | None]:
    """Valid points (and their normals) of an organized cloud as (N, 3) arrays.

    A cell is kept when its point is finite and, if ``normals`` are given, its normal too.
    """
    c = as_cloud(cloud, "cloud")
    ok = finite_rows(c)
    if normals is not None:
        n = as_cloud(normals, "normals")
        if n.shape != c.shape:
            raise InvalidInputError(f"`normals` must have the cloud's shape {c.shape}, got {n.shape}")
        ok &= finite_rows(n)
        return c[ok], n[ok]
    return c[ok], None


def organized_edges(points: np.ndarray, normals: np.ndarray, depth: np.ndarray, *, jump: float, crease_angle_deg: float, silhouettes: bool = True, num_threads: int | None = None) -> np.ndarray:
    """Edge pixels of an organized (H, W) grid of ``points`` with ``normals`` and ``depth``
    (distance from the viewer; NaN where nothing was seen), between 8-connected neighbours:

    - a depth step above ``jump`` (length unit) that also leaves the surface by half of it
      (on a face seen at a grazing angle neighbouring pixels differ much in depth, but along
      the face), marked on the nearer pixel;
    - a crease, where the normals turn by more than ``crease_angle_deg``, marked on the first
      pixel of each pair in scan order;
    - with ``silhouettes``, a seen pixel beside one with no data. A render's empty pixels are
      the part's outline; a sensor's are shadows and cut-outs, whose far side is no edge.

    Computed in the Rust core, in float32 (as the MEAM renders and the sensor give them).
    ``normals`` are unit vectors, or NaN where there is none (such a pixel marks no edge).
    Returns an (H, W) bool mask, never True where ``depth`` is NaN."""
    arrays = {}
    for name, a, ndim in (("points", points, 3), ("normals", normals, 3), ("depth", depth, 2)):
        if not isinstance(a, np.ndarray) or not np.issubdtype(a.dtype, np.floating) or a.ndim != ndim or (ndim == 3 and a.shape[2] != 3):
            want = "an organized (H, W, 3) float array" if ndim == 3 else "an (H, W) float array"
            raise InvalidInputError(f"`{name}` must be {want}, got {type(a).__name__}{' of shape ' + str(a.shape) + ' ' + str(a.dtype) if isinstance(a, np.ndarray) else ''}")
        arrays[name] = np.ascontiguousarray(a, dtype=np.float32)
    if points.shape[0] == 0 or points.shape[1] == 0:
        raise InvalidInputError(f"`points` is empty: shape {points.shape}")
    if normals.shape != points.shape or depth.shape != points.shape[:2]:
        raise InvalidInputError(f"`normals` must have the shape of `points` {points.shape} and `depth` its grid {points.shape[:2]}, got {normals.shape} and {depth.shape}")
    if not is_number(crease_angle_deg) or not 0 < crease_angle_deg <= 180:
        raise InvalidInputError(f"`crease_angle_deg` must be in (0, 180], got {crease_angle_deg!r}")
    crease_cos = float(np.cos(np.deg2rad(crease_angle_deg)))
    jump = positive(jump, "jump")
    with np.errstate(invalid="ignore"):
        length = np.linalg.norm(arrays["normals"], axis=2)
    off_unit = np.isfinite(length) & (np.abs(length - 1) > 1e-3)
    if off_unit.any():  # a zero normal turned every pixel into a crease
        raise InvalidInputError(f"`normals` must be unit vectors (or NaN for none): {int(off_unit.sum())} are not (e.g. of length {float(length[off_unit][0]):.3g})")
    return _grid_edges(arrays["points"], arrays["normals"], arrays["depth"], jump, crease_cos, flag(silhouettes, "silhouettes"), as_threads(num_threads))


def _grid_edges(points: np.ndarray, normals: np.ndarray, depth: np.ndarray, jump: float, crease_cos: float, silhouettes: bool, num_threads: int) -> np.ndarray:
    """:func:`organized_edges` without its checks, for the package's own grids: float32
    points and normals (unit or NaN, as the renderer and :func:`estimate_normals_organized`
    give them) and depth, per estimate (the normals' check took 6 ms a 640 x 512 cloud)."""
    return _core.organized_edges(points, normals, depth, jump, crease_cos, silhouettes, num_threads)


@equal_by_value
@dataclass(frozen=True)
class ICPResult:
    """Outcome of :func:`icp`.

    Attributes
    ----------
    pose : (4, 4) float64
        Refined source -> target transform.
    fitness : float
        Source points with a correspondence within ``max_correspondence_distance`` / all
        source points, in [0, 1].
    inlier_rmse : float
        RMS distance of those correspondences (length unit).
    iterations : int
    converged : bool
        True when the last update fell below the tolerances before the iteration cap.
    """

    pose: np.ndarray = field(repr=False)
    fitness: float
    inlier_rmse: float
    iterations: int
    converged: bool


def dominant_planes(
    points: np.ndarray, *, distance: float, min_fraction: float = 0.1, max_planes: int = 2, iterations: int = 200, sample: int = 8000, seed: int = 0
) -> np.ndarray:
    """Boolean mask of the points on the largest planes (a bin's floor, the ground beside it).

    RANSAC: planes are taken largest first while one holds at least ``min_fraction`` of all
    points within ``distance``; at most ``max_planes``. Each plane is refit by least squares
    on its inliers. Deterministic for a ``seed`` (it draws from its own generator); at most
    100,000 ``iterations``.
    """
    pts = as_points(points, "points", allow_empty=True).astype(np.float64)
    dist = positive(distance, "distance")
    frac = fraction(min_fraction, "min_fraction")
    whole(max_planes, "max_planes", 0, 100)
    whole(iterations, "iterations", 1, 100_000)
    whole(sample, "sample", 3, 10**9)
    whole(seed, "seed", 0, 2**63 - 1)
    on_plane = np.zeros(len(pts), dtype=bool)
    rng = np.random.default_rng(seed)
    for _ in range(max_planes):
        rest = np.flatnonzero(~on_plane)
        if len(rest) < max(3, frac * len(pts)):
            break
        sub = pts[rest[rng.choice(len(rest), size=min(sample, len(rest)), replace=False)]]
        tri = sub[rng.integers(0, len(sub), size=(iterations, 3))]
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        norm = np.linalg.norm(n, axis=1)
        good = norm > 1e-12
        if not good.any():
            break
        n, p0 = n[good] / norm[good, None], tri[good, 0]
        # In blocks of planes: the (sample, planes) distances at once took gigabytes.
        offsets = np.sum(p0 * n, axis=1)
        support = np.concatenate([(np.abs(sub @ n[i:i + 256].T - offsets[i:i + 256]) < dist).sum(axis=0) for i in range(0, len(n), 256)])
        best = int(np.argmax(support))
        normal, origin = n[best], p0[best]
        inl = np.abs((pts[rest] - origin) @ normal) < dist
        # Least-squares refit on the inliers: centroid and smallest principal axis.
        q = pts[rest[inl]]
        origin = q.mean(axis=0)
        normal = np.linalg.eigh(np.cov((q - origin).T))[1][:, 0]
        inl = np.abs((pts[rest] - origin) @ normal) < dist
        if inl.sum() < frac * len(pts):
            break
        on_plane[rest[inl]] = True
    return on_plane


def icp(
    source: np.ndarray,
    source_directions: np.ndarray,
    target: np.ndarray,
    target_directions: np.ndarray,
    *,
    init: np.ndarray | None = None,
    max_correspondence_distance: float,
    kind: Literal["surface", "boundary"] = "surface",
    method: Literal["point_to_point", "point_to_plane"] = "point_to_plane",
    max_iterations: int = 30,
    mad_factor: float = 3.0,
    max_direction_angle_deg: float = 60.0,
    translation_tolerance: float = 1e-6,
    rotation_tolerance_deg: float = float(np.degrees(1e-6)),
    num_threads: int | None = None,
) -> ICPResult:
    """Refine a rigid transform of ``source`` onto ``target`` by iterative closest point.

    Correspondences are kd-tree nearest neighbours within ``max_correspondence_distance``,
    with directions agreeing within ``max_direction_angle_deg`` (normals for ``kind="surface"``,
    unsigned tangents for ``"boundary"``; 180 turns the check off), then residuals above
    median + ``mad_factor`` * 1.4826 * MAD are rejected (0 turns it off). Point-to-plane needs
    surface normals on the target. It stops after ``max_iterations`` or when an update moves
    less than ``translation_tolerance`` (the points' unit) and turns less than
    ``rotation_tolerance_deg``.
    """
    src = as_points(source, "source")
    src_d = as_directions(source_directions, "source_directions", src.shape[0])
    tgt = as_points(target, "target")
    for name, a in (("source", src), ("target", tgt)):
        reach = float(np.abs(a).max())
        if reach > MAX_ICP_COORDINATE:
            raise InvalidInputError(f"`{name}` has points {reach:g} from the origin, beyond the {MAX_ICP_COORDINATE:g} ICP works to (float32): move the points near the origin first")
    tgt_d = as_directions(target_directions, "target_directions", tgt.shape[0])
    init_m = np.eye(4) if init is None else as_pose(init, "init")
    whole(max_iterations, "max_iterations", 1, 100_000)
    if kind not in ("surface", "boundary") or method not in ("point_to_point", "point_to_plane"):
        raise InvalidInputError(f"`kind` must be \"surface\" or \"boundary\" and `method` \"point_to_point\" or \"point_to_plane\", got {kind!r}, {method!r}")
    if not (is_number(mad_factor) and np.isfinite(mad_factor) and mad_factor >= 0):
        raise InvalidInputError(f"`mad_factor` must be >= 0, got {mad_factor!r}")
    in_range(max_direction_angle_deg, "max_direction_angle_deg", 0, 180)
    for name, v in (("translation_tolerance", translation_tolerance), ("rotation_tolerance_deg", rotation_tolerance_deg)):
        if isinstance(v, bool) or not isinstance(v, (int, float, np.floating)) or not (np.isfinite(v) and v >= 0):
            raise InvalidInputError(f"`{name}` must be a length or angle >= 0, got {v!r}")
    pose, fit, rmse, iters, conv = _core.icp(
        src, src_d, tgt, tgt_d, init_m, kind, method, int(max_iterations),
        positive(max_correspondence_distance, "max_correspondence_distance"), float(mad_factor),
        float(max_direction_angle_deg), float(translation_tolerance), float(rotation_tolerance_deg), as_threads(num_threads),
    )
    return ICPResult(pose=pose, fitness=float(fit), inlier_rmse=float(rmse), iterations=int(iters), converged=bool(conv))
