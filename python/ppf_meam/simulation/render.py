"""Rendering by ray casting: geometry (depth, normals, instance ids), shaded 8-bit images under
two lights, and a structured-light 3D sensor's organized cloud.

All in millimetres. Light power is given as the paper's luminance knob values (left, right);
conditions A 6/24, B 6/0, C 0/1 reproduce the paper's, D 0/0.25 is darker still. Exposure,
gain and noise stay fixed across conditions, as on a real cell where nobody re-tunes.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import cv2
import numpy as np

from .. import _core
from .._records import equal_by_value
from .._validate import InvalidInputError, is_number
from .camera import Camera

__all__ = [
    "geometric_edges",
    "Geometry",
    "Material",
    "MATERIALS",
    "LightRig",
    "LIGHT_CONDITIONS",
    "OWN_SURFACE_MM",
    "ImagingParams",
    "SensorParams",
    "render_geometry",
    "render_image",
    "LightTerms",
    "light_terms",
    "render_sensor_cloud",
]

#: Shadow rays (to a light, the sensor's second camera, its projector) ignore this much (mm)
#: before the surface point: that is the point's own surface, not an occluder.
OWN_SURFACE_MM = 0.05

#: Left/right luminance knob values per light condition.
LIGHT_CONDITIONS: dict[str, tuple[float, float]] = {"A": (6.0, 24.0), "B": (6.0, 0.0), "C": (0.0, 1.0), "D": (0.0, 0.25)}


@dataclass(frozen=True)
class Material:
    """Lambertian albedo plus a Blinn-Phong specular lobe."""

    albedo: float
    specular: float
    shininess: float


MATERIALS: dict[str, Material] = {
    "resin": Material(0.65, 0.04, 8.0),
    "painted_metal": Material(0.45, 0.20, 30.0),
    "bare_metal": Material(0.30, 0.65, 80.0),
    "bin": Material(0.35, 0.05, 10.0),
}


@dataclass(frozen=True)
class LightRig:
    """Two point lights left and right above the bin (world mm) and an ambient term."""

    left: tuple[float, float, float] = (-600.0, 0.0, 900.0)
    right: tuple[float, float, float] = (600.0, 0.0, 900.0)
    #: Knob value giving irradiance 1 at ``reference_distance`` on a surface facing the light.
    full_scale_knob: float = 30.0
    reference_distance: float = 1000.0
    ambient: float = 0.02


@dataclass(frozen=True)
class ImagingParams:
    """Fixed exposure and noise of the 2D camera (electrons, DN)."""

    #: Electrons collected for radiance 1.
    electrons_per_unit: float = 6000.0
    #: DN per electron (radiance 0.4, a lit resin face, gives about 200 DN).
    gain: float = 500.0 / 6000.0
    read_noise_electrons: float = 8.0


@equal_by_value
@dataclass(frozen=True)
class Geometry:
    """Per-pixel first hits of a camera's rays.

    ``depth`` is z in the camera frame (NaN = no hit); ``points`` and ``normals`` are in the
    world frame; ``instance`` is the hit triangle's instance id (-1 = none)."""

    depth: np.ndarray = field(repr=False)
    points: np.ndarray = field(repr=False)
    normals: np.ndarray = field(repr=False)
    instance: np.ndarray = field(repr=False)
    view_dirs: np.ndarray = field(repr=False)


def geometric_edges(geom: Geometry, *, crease_deg: float = 30.0, depth_jump: float = 1.0) -> np.ndarray:
    """The geometry's edges in its image, (H, W) bool: where a pixel and its right or lower
    neighbour see different instances (or one of them nothing), or surfaces that do not join
    (each hit more than ``depth_jump``, scene units, off the other's tangent plane: an outline
    over the same part; a surface seen at a grazing angle does join), the nearer pixel of the
    two (an outline lies on what is in front); and where they see one surface bending by more
    than ``crease_deg``, the left or upper pixel (a crease). The simulator's own edges: a
    ground truth no lighting makes or hides."""
    if not isinstance(geom, Geometry):
        raise InvalidInputError(f"`geom` must be a Geometry (render_geometry's), got {type(geom).__name__}")
    if not (is_number(crease_deg) and 0 < crease_deg < 180):
        raise InvalidInputError(f"`crease_deg` must lie in (0, 180) degrees, got {crease_deg!r}")
    if not (is_number(depth_jump) and depth_jump > 0 and np.isfinite(depth_jump)):
        raise InvalidInputError(f"`depth_jump` must be a positive distance, got {depth_jump!r}")
    depth = np.where(np.isfinite(geom.depth), geom.depth, np.inf)
    inst, points, normals = geom.instance, geom.points, geom.normals
    edges = np.zeros(depth.shape, dtype=bool)
    cos_crease = np.cos(np.radians(crease_deg))
    for first, second in (((slice(None), slice(None, -1)), (slice(None), slice(1, None))), ((slice(None, -1), slice(None)), (slice(1, None), slice(None)))):
        da, db = depth[first], depth[second]
        both = np.isfinite(da) & np.isfinite(db)
        with np.errstate(invalid="ignore"):
            step = points[second] - points[first]
            apart = (np.abs(np.sum(normals[first] * step, axis=-1)) > depth_jump) & (np.abs(np.sum(normals[second] * step, axis=-1)) > depth_jump)
            bend = np.sum(normals[first] * normals[second], axis=-1) < cos_crease
        jump = (inst[first] != inst[second]) | (both & apart)
        a_nearer = da <= db
        edges[first] |= jump & a_nearer & np.isfinite(da)
        edges[second] |= jump & ~a_nearer & np.isfinite(db)
        edges[first] |= both & ~jump & bend
    return edges


def render_geometry(scene, camera: Camera, *, num_threads: int = 0) -> Geometry:
    """Cast every pixel ray of ``camera`` into ``scene`` (a ``ppf_meam._core.RayScene``)."""
    o, d = camera.rays_world()
    # All pixel rays start at the camera centre: the z-buffer path gives the ray cast's answers.
    dist, normal, inst, _ = scene.cast_from(o[0], d, 1e9, num_threads)
    h, w = camera.height, camera.width
    dist[inst < 0] = np.nan  # misses come back at infinity; NaN marks "no surface" below
    return Geometry(
        depth=(dist.reshape(h, w) * camera.pixel_directions()[..., 2]).astype(np.float32),
        points=(o[0] + d * dist[:, None]).reshape(h, w, 3),
        normals=normal.reshape(h, w, 3),
        instance=inst.reshape(h, w),
        view_dirs=d.reshape(h, w, 3),
    )


@equal_by_value
@dataclass(frozen=True)
class LightTerms:
    """Radiance each light adds per knob unit at every pixel (shadows included), and the
    ambient radiance: images for any knob setting are linear combinations of these, so the
    shadow rays are cast once per scene, not once per light condition."""

    left: np.ndarray = field(repr=False)
    right: np.ndarray = field(repr=False)
    ambient: np.ndarray = field(repr=False)


def light_terms(
    scene,
    geometry: Geometry,
    materials: dict[int, Material],
    *,
    rig: LightRig | None = None,
    default_material: Material = MATERIALS["bin"],
    num_threads: int = 0,
) -> LightTerms:
    """Per-pixel radiance of each light at one knob unit: albedo * cos * inverse-square
    irradiance plus a Blinn-Phong highlight, zero in cast shadow; ``materials`` maps instance
    id -> material (others get ``default_material``)."""
    rig = rig or LightRig()
    h, w = geometry.depth.shape
    instance = geometry.instance.reshape(-1)
    # Material index per pixel through a lookup over instance ids (-1 = no hit, row 0).
    ids = np.flatnonzero(np.bincount(instance + 1)[1:])
    table = np.array([dataclasses.astuple(default_material)] + [dataclasses.astuple(materials.get(int(i), default_material)) for i in ids], dtype=np.float32)
    lookup = np.zeros(int(instance.max(initial=-1)) + 2, dtype=np.uint32)
    lookup[ids + 1] = np.arange(1, len(ids) + 1, dtype=np.uint32)
    material = lookup[instance + 1]
    ambient = np.where(instance >= 0, table[material, 0] * np.float32(rig.ambient), np.float32(0.0))
    points, normals, view_dirs = (np.ascontiguousarray(a.reshape(-1, 3), dtype=np.float32) for a in (geometry.points, geometry.normals, geometry.view_dirs))
    terms = [
        scene.point_light_radiance(
            pos, rig.reference_distance, 1.0 / rig.full_scale_knob, points, normals, view_dirs, material, table, OWN_SURFACE_MM, num_threads
        )
        for pos in (rig.left, rig.right)
    ]
    return LightTerms(terms[0].reshape(h, w), terms[1].reshape(h, w), ambient.reshape(h, w))


def render_image(
    terms: LightTerms, knobs: tuple[float, float], *, rng: np.random.Generator, imaging: ImagingParams | None = None, num_threads: int = 0
) -> np.ndarray:
    """8-bit gray image with the lights set to ``knobs`` (left, right): radiance -> electrons
    with Poisson shot noise and Gaussian read noise -> gain -> 8-bit quantisation (in the Rust
    core, one random stream per row of a seed drawn from ``rng``)."""
    imaging = imaging or ImagingParams()
    if len(knobs) != 2 or min(knobs) < 0:
        raise InvalidInputError(f"`knobs` must be two non-negative luminance values (left, right), got {knobs!r}")
    radiance = terms.ambient + np.float32(knobs[0]) * terms.left + np.float32(knobs[1]) * terms.right
    seed = int(rng.integers(0, 2**63))
    return _core.expose(
        np.ascontiguousarray(radiance, dtype=np.float32), imaging.electrons_per_unit, imaging.read_noise_electrons, imaging.gain, seed, num_threads
    )


@dataclass(frozen=True)
class SensorParams:
    """A structured-light stereo sensor (Ensenso N35 class).

    The cloud is in the left camera's frame; the right camera sits ``baseline`` mm along +x
    and the projector half-way. A point is missing (NaN) where the right camera or the
    projector cannot see it, or where the surface is steeper than ``max_incidence_deg`` to
    the view. Like a stereo matcher's correlation window, depth is averaged over a Gaussian
    window of ``smoothing_mm`` (lateral resolution: features of a few mm vanish) across the
    neighbours within ``surface_step_mm`` of the centre's tangent plane (from its direct
    neighbours on the same surface; part outlines, with larger
    steps, stay sharp); a hole pixel gets a value when at least ``min_window_support`` of its
    window has data (holes smaller than the window close, larger shadows stay); then noise of
    ``noise_mm_at_1m * (z / 1 m)^2``.
    """

    baseline: float = 100.0
    max_incidence_deg: float = 75.0
    smoothing_mm: float = 5.0
    min_window_support: float = 0.6
    surface_step_mm: float = 15.0
    noise_mm_at_1m: float = 0.15


def render_sensor_cloud(scene, sensor_camera: Camera, *, rng: np.random.Generator, params: SensorParams | None = None, num_threads: int = 0) -> tuple[np.ndarray, Geometry]:
    """Organized (H, W, 3) float32 cloud in the sensor frame (NaN = no data), and the geometry."""
    params = params or SensorParams()
    g = render_geometry(scene, sensor_camera, num_threads=num_threads)
    h, w = g.depth.shape
    pts = g.points.reshape(-1, 3)
    nrm = g.normals.reshape(-1, 3)
    T = sensor_camera.T_world_cam
    right = T[:3, 3] + T[:3, 0] * params.baseline
    projector = T[:3, 3] + T[:3, 0] * params.baseline / 2
    cos_max = np.cos(np.deg2rad(params.max_incidence_deg))
    # Seen by the left camera at a usable angle (NaN normals = no surface compare False).
    valid = np.einsum("ij,ij->i", nrm, -g.view_dirs.reshape(-1, 3)) >= cos_max
    for eye in (right, projector):
        # Seen by the right camera and lit by the projector: at a usable angle, not occluded.
        idx = np.flatnonzero(valid)
        to_eye = eye.astype(np.float32) - pts[idx]
        cos = np.einsum("ij,ij->i", nrm[idx], to_eye) / np.linalg.norm(to_eye, axis=1)
        valid[idx[cos < cos_max]] = False
        idx = idx[cos >= cos_max]
        valid[idx[scene.occluded_from(eye, np.ascontiguousarray(pts[idx]), OWN_SURFACE_MM, num_threads)]] = False
    depth = np.where(valid, g.depth.reshape(-1), np.nan).reshape(h, w)
    # Lateral resolution: depth averaged over a Gaussian window, but only over neighbours on
    # the same surface (within ``surface_step_mm`` of the centre's tangent plane): small
    # features blur away, part outlines keep their depth.
    fx = sensor_camera.K[0, 0]
    z_typ = float(np.nanmedian(depth)) if np.isfinite(depth).any() else 1000.0
    sigma_px = params.smoothing_mm * fx / z_typ
    if sigma_px > 0.3:
        depth = _core.window_average_depth(
            np.ascontiguousarray(depth, dtype=np.float32), float(sigma_px), params.surface_step_mm, params.min_window_support, num_threads
        ).astype(np.float64)
    depth = depth + rng.normal(0.0, 1.0, depth.shape) * params.noise_mm_at_1m * (np.nan_to_num(depth) / 1000.0) ** 2
    dirs_cam = sensor_camera.pixel_directions()
    cloud = dirs_cam * (depth / dirs_cam[..., 2])[..., None]
    return cloud.astype(np.float32), g
