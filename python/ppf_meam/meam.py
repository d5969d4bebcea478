"""Multiple edge appearance models (MEAM) of a CAD part: one edge model per viewpoint.

For each viewpoint on a sphere around the part, the part is rendered (ray casting) and the
edges that view shows are extracted: silhouette pixels, depth discontinuities and creases
where the surface normal turns by more than ``crease_angle_deg`` between neighbouring pixels.
Their 3D points (model frame) are voxel-sampled, tangent lines are fitted, and the points of
each view become one appearance model: B2B-TL pairs are only formed between points that share
a view. All views are sampled on one voxel grid, and the views' points in one voxel are one
model point: a place several views show has one accumulator row, and a pair several views show
is stored once (the model is no bigger than a merged one, and votes faster).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import cv2
import numpy as np
import trimesh

from ._validate import LENGTH_UNITS, InvalidInputError, as_directions, as_points, as_threads, check_fields, flag, fraction, in_range, is_number, length_unit, positive, whole
from .mesh import checked_mesh, open_border_length
from .model import PPFModel
from .pointcloud import MAX_TANGENT_K, organized_edges, sample_edge_points
from .simulation.camera import Camera, look_at
from .simulation.pile import ray_scene
from .simulation.render import render_geometry

__all__ = ["MEAMParams", "view_directions", "view_edge_points", "build_meam_model"]

logger = logging.getLogger(__name__)

#: An open mesh's border, as a multiple of D, above which the build warns: the T-LESS and IPD
#: CAD meshes have 0-0.014 D (a few tiny gaps), a mesh missing a face about 1 D or more.
OPEN_BORDER_WARNING = 0.1


@dataclass(frozen=True)
class MEAMParams:
    """How MEAM models are built.

    Attributes
    ----------
    n_views : int
        Viewpoints, spread evenly over the sphere (Fibonacci lattice).
    image_size : int
        Square render size in pixels; the part fills about 80 % of it.
    crease_angle_deg : float
        Normal turn between neighbouring pixels that makes a crease edge.
    depth_jump_fraction : float
        Depth step between neighbouring pixels, as a fraction of D, that makes a depth edge
        (when the step also leaves the surface by half of it: a face seen at a grazing angle
        is not an edge).
    sampling_fraction : float
        Voxel size of each view's edge points, fraction of D.
    tangent_k, tangent_inlier_fraction
        Tangent fit: neighbours, and inlier distance as a fraction of the voxel size.
    """

    n_views: int = 26
    image_size: int = 200
    crease_angle_deg: float = 30.0
    depth_jump_fraction: float = 0.02
    sampling_fraction: float = 0.02
    tangent_k: int = 8
    tangent_inlier_fraction: float = 0.5

    def __post_init__(self) -> None:
        check_fields(self, whole, ("n_views",), 1, 10_000)
        check_fields(self, whole, ("image_size",), 16, 4096)
        check_fields(self, whole, ("tangent_k",), 3, MAX_TANGENT_K)
        if not (is_number(self.crease_angle_deg) and 0 < self.crease_angle_deg < 180):
            raise InvalidInputError(f"`crease_angle_deg` must be an angle in (0, 180) degrees, got {self.crease_angle_deg!r}")
        check_fields(self, fraction, ("depth_jump_fraction", "tangent_inlier_fraction"))
        check_fields(self, in_range, ("sampling_fraction",), 1e-4, 1.0, owner="MEAMParams")  # finer voxels than the float's steps


def view_directions(n: int) -> np.ndarray:
    """(n, 3) unit vectors from the part towards the cameras, evenly over the sphere."""
    n = whole(n, "n", 1, 100_000)  # 2.5 gave 3 rows, not spread evenly
    i = np.arange(n) + 0.5
    z = 1 - 2 * i / n
    r = np.sqrt(1 - z * z)
    phi = np.pi * (1 + 5**0.5) * i
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def view_edge_points(mesh: trimesh.Trimesh, direction: np.ndarray, params: MEAMParams, *, diameter: float, scene=None, num_threads: int = 0) -> np.ndarray:
    """Model-frame 3D points of the edges the part shows from ``direction`` (unit, from the
    part's bounding-box centre towards the camera). ``scene``: the mesh's ray-casting scene,
    when the caller already has one."""
    if scene is None:
        scene = ray_scene(mesh.vertices, mesh.faces, np.zeros(len(mesh.faces)), num_threads)
    g = render_geometry(scene, _view_camera(mesh, direction, params, diameter), num_threads=num_threads)
    edge = organized_edges(g.points, g.normals, g.depth, jump=params.depth_jump_fraction * diameter, crease_angle_deg=params.crease_angle_deg)
    return g.points[edge].astype(np.float64)


def _view_camera(mesh: trimesh.Trimesh, direction: np.ndarray, params: MEAMParams, diameter: float) -> Camera:
    """The camera of a view: 4 D from the part's bounding-box centre along ``direction``,
    the part filling about 80 % of its ``image_size`` square image."""
    centre = mesh.bounds.mean(axis=0)
    dist = 4.0 * diameter
    f = 0.8 * params.image_size / 2 * dist / (diameter / 2)
    c = (params.image_size - 1) / 2
    K = np.array([[f, 0, c], [0, f, c], [0, 0, 1.0]])
    up = np.array([0.0, 0.0, 1.0]) if abs(direction[2]) < 0.9 else np.array([0.0, 1.0, 0.0])
    return Camera(K, np.zeros(5), params.image_size, params.image_size, look_at(centre + direction * dist, centre, up=up))


def seen_share(
    mesh: trimesh.Trimesh, points: np.ndarray, normals: np.ndarray, directions: np.ndarray, *, diameter: float, params: MEAMParams | None = None, num_threads: int = 0
) -> np.ndarray:
    """(samples,) float: of the views (``directions``: unit, from the part's bounding-box
    centre towards the camera, as a model's views) that a surface sample (``points``,
    ``normals``; model frame) faces, the share that show it: no more than 1 % of D of the part
    lies in front of it in the view's rendered depth. About 1 on the outside of a part; low on
    a pipe's bore, which faces the camera behind its wall. 0 where no view faces the sample."""
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise InvalidInputError("`mesh` must be a non-empty trimesh.Trimesh")
    points = as_points(points, "points").astype(np.float64)
    normals = as_directions(normals, "normals", len(points)).astype(np.float64)
    directions = as_points(directions, "directions")
    directions = as_directions(directions, "directions", len(directions)).astype(np.float64)
    if not (is_number(diameter) and np.isfinite(diameter) and diameter > 0):  # numpy's int64 too
        raise InvalidInputError(f"`diameter` must be a positive length, got {diameter!r}")
    params = MEAMParams() if params is None else params  # {} or 0 ran with the defaults
    if not isinstance(params, MEAMParams):
        raise InvalidInputError(f"`params` must be a MEAMParams, got {type(params).__name__}")
    scene = ray_scene(mesh.vertices, mesh.faces, np.zeros(len(mesh.faces)), num_threads)
    faced = np.zeros(len(points))
    shown = np.zeros(len(points))
    for direction in directions:
        cam = _view_camera(mesh, direction, params, diameter)
        depth = render_geometry(scene, cam, num_threads=num_threads).depth
        # Against the farthest depth of the pixel's 3 x 3 neighbourhood: on a grazing face a
        # pixel's footprint spans more depth than 1 % of D (and where no ray hits, nothing is
        # in front).
        farthest = cv2.dilate(np.nan_to_num(depth, nan=np.inf), np.ones((3, 3), np.uint8), borderType=cv2.BORDER_REPLICATE)
        uv, z = cam.project(points)
        col = np.clip(np.round(uv[:, 0]).astype(np.int64), 0, cam.width - 1)
        row = np.clip(np.round(uv[:, 1]).astype(np.int64), 0, cam.height - 1)
        faces = np.sum(normals * (cam.T_world_cam[:3, 3] - points), axis=1) > 0
        faced += faces
        shown += faces & (z <= farthest[row, col] + 0.01 * diameter)
    return np.divide(shown, faced, out=np.zeros(len(points)), where=faced > 0)


def build_meam_model(
    mesh: trimesh.Trimesh,
    *,
    units: str = "mm",
    diameter: float | None = None,
    params: MEAMParams | None = None,
    tau_d: float = 0.07,
    d_angle_deg: float = 7.2,
    num_threads: int | None = None,
    progress: bool | None = None,
    merged: bool = False,
) -> PPFModel:
    """A boundary (B2B-TL) model with one appearance model per viewpoint (see module doc).

    ``merged=True`` builds the baseline MEAM is measured against instead: every view's edge
    points pooled, resampled and paired as one appearance model."""
    from tqdm import tqdm

    params = MEAMParams() if params is None else params  # {} or 0 ran with the defaults
    if not isinstance(params, MEAMParams):
        raise InvalidInputError(f"`params` must be a MEAMParams, got {type(params).__name__}")
    if progress is not None:
        flag(progress, "progress")  # "no" turned the bar on
    checked_mesh(mesh, "mesh")
    merged = flag(merged, "merged")
    diagonal = float(np.linalg.norm(mesh.extents))
    # In millimetres, a part a bin-picking sensor resolves spans a few mm to a few metres: a
    # mesh read in the wrong unit (metres as mm: a part of 0.08 mm) would build a model that
    # finds nothing.
    units = length_unit(units)
    size_mm = diagonal * LENGTH_UNITS[units]
    if not 1.0 <= size_mm <= 1e4:
        raise InvalidInputError(f"`mesh` spans {diagonal:.4g} {units}" + (f" ({size_mm:.4g} mm)" if units != "mm" else "")
                                + f" across: no part for a bin is that {'small' if size_mm < 1 else 'large'}; is the mesh in another unit (load_mesh's `units`, --units)?")
    d = positive(diameter, "diameter") if diameter is not None else diagonal
    # D lies between the box's diagonal over sqrt(3) and the diagonal; a factor of 4 off is a
    # unit mix-up (renders and edge sampling scale with D, and would show nothing).
    if not diagonal / 4 <= d <= 4 * diagonal:
        raise InvalidInputError(f"`diameter` {d:g} does not fit the mesh, whose bounding box diagonal is {diagonal:g} {units} (a unit mix-up?)")
    # A closed part has no border; an export with missing faces shows the holes' rims as
    # edges in every view that sees them, and the renders see through them.
    border = open_border_length(mesh)
    if border > OPEN_BORDER_WARNING * d:
        logger.warning("`mesh` is open: %.4g %s of its edges border one face only (%.1f x its size D); the model takes the holes' rims"
                       " for the part's edges. Is the CAD export missing faces?", border, units, border / d)
    threads = as_threads(num_threads)
    voxel = params.sampling_fraction * d

    def sample(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return sample_edge_points(p, voxel, k=params.tangent_k, inlier_fraction=params.tangent_inlier_fraction, num_threads=num_threads)

    pts, tans, views = [], [], []
    dirs = view_directions(params.n_views)
    scene = ray_scene(mesh.vertices, mesh.faces, np.zeros(len(mesh.faces)), threads)
    rendered = 0
    for v in tqdm(range(params.n_views), desc="edge appearance models", unit="view", disable=None if progress is None else not progress):
        raw = view_edge_points(mesh, dirs[v], params, diameter=d, scene=scene, num_threads=threads)
        rendered += len(raw)
        p, t = sample(raw)
        if len(p) == 0:
            continue
        pts.append(p)
        tans.append(t)
        views.append(np.full(len(p), v, dtype=np.int64))
    if not pts and rendered == 0:
        raise InvalidInputError("`mesh` shows no edges from any viewpoint (is it degenerate?)")
    if not pts:
        raise InvalidInputError(f"`params`: the views show {rendered} edge points, but the tangent fit kept none: sampling_fraction {params.sampling_fraction:g} "
                                f"(voxels of {voxel:.3g} {units}), tangent_k {params.tangent_k} or tangent_inlier_fraction {params.tangent_inlier_fraction:g} "
                                f"leave too few neighbours on a line (defaults: 0.02, 8, 0.5)")
    if merged:
        p, t = sample(np.concatenate(pts))
        return PPFModel.build(
            p, t, kind="boundary", units=units, diameter=d, tau_d=tau_d, d_angle_deg=d_angle_deg, sampling_fraction=0.0, num_threads=num_threads
        )
    # Each view was sampled on the same voxel grid: the build keeps one point per voxel, shared
    # by every view that shows it, and pairs only points that share a view.
    return PPFModel.build(
        np.concatenate(pts), np.concatenate(tans), kind="boundary", units=units, views=np.concatenate(views), view_directions=dirs,
        diameter=d, tau_d=tau_d, d_angle_deg=d_angle_deg, sampling_fraction=params.sampling_fraction, num_threads=num_threads,
    )
