"""Rendering by ray casting: geometry (depth, normals, instance ids), shaded 8-bit images under
two lights, and a structured-light 3D sensor's organized cloud.

All in millimetres. Light power is given as the paper's luminance knob values (left, right);
conditions A 6/24, B 6/0, C 0/1 reproduce the paper's, D 0/0.25 is darker still. Exposure,
gain and noise stay fixed across conditions, as on a real cell where nobody re-tunes.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from .. import _core
from .._validate import InvalidInputError
from .camera import Camera

__all__ = [
    "Geometry",
    "Material",
    "MATERIALS",
    "LightRig",
    "LIGHT_CONDITIONS",
    "ImagingParams",
    "SensorParams",
    "render_geometry",
    "render_image",
    "LightTerms",
    "light_terms",
    "render_sensor_cloud",
]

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


def render_geometry(scene, camera: Camera, *, num_threads: int = 0) -> Geometry:
    """Cast every pixel ray of ``camera`` into ``scene`` (a ``ppf_meam._core.RayScene``)."""
    o, d = camera.rays_world()
    dist, normal, inst, _ = scene.cast(o, d, 1e9, num_threads)
    h, w = camera.height, camera.width
    hit = inst >= 0
    pts = o + d * np.where(hit, dist, np.nan)[:, None]
    zc = (d @ camera.T_world_cam[:3, 2]) * np.where(hit, dist, np.nan)
    return Geometry(
        depth=zc.reshape(h, w).astype(np.float32),
        points=pts.reshape(h, w, 3).astype(np.float32),
        normals=np.where(hit[:, None], normal, np.nan).reshape(h, w, 3).astype(np.float32),
        instance=inst.reshape(h, w).astype(np.int32),
        view_dirs=d.reshape(h, w, 3),
    )


def _shadowed(scene, points: np.ndarray, normals: np.ndarray, light: np.ndarray, num_threads: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(unit direction to light, distance, occluded) for surface points; a surface facing
    away from the light is in its own shadow and casts no ray."""
    to = light[None, :] - points
    r = np.linalg.norm(to, axis=1)
    u = to / r[:, None]
    occ = np.einsum("ij,ij->i", normals, u) <= 0
    lit = np.flatnonzero(~occ)
    start = points[lit] + normals[lit] * 0.02  # off the surface so it does not shadow itself
    occ[lit] = scene.occluded(start.astype(np.float32), u[lit].astype(np.float32), (r[lit] - 0.05).astype(np.float32), num_threads)
    return u, r, occ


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
    hit = geometry.instance.reshape(-1) >= 0
    terms = [np.zeros(h * w), np.zeros(h * w)]
    ambient = np.zeros(h * w)
    if hit.any():
        p = geometry.points.reshape(-1, 3)[hit].astype(np.float64)
        n = geometry.normals.reshape(-1, 3)[hit].astype(np.float64)
        v = -geometry.view_dirs.reshape(-1, 3)[hit]
        inst = geometry.instance.reshape(-1)[hit]
        albedo = np.full(len(p), default_material.albedo)
        spec = np.full(len(p), default_material.specular)
        shin = np.full(len(p), default_material.shininess)
        for i, m in materials.items():
            sel = inst == i
            albedo[sel], spec[sel], shin[sel] = m.albedo, m.specular, m.shininess
        ambient[hit] = albedo * rig.ambient
        for k, pos in enumerate((rig.left, rig.right)):
            u, r, occ = _shadowed(scene, p, n, np.asarray(pos, dtype=np.float64), num_threads)
            e = np.clip(np.sum(n * u, axis=1), 0, None) * (rig.reference_distance / r) ** 2 / rig.full_scale_knob
            e[occ] = 0.0
            half = u + v
            half /= np.linalg.norm(half, axis=1, keepdims=True)
            terms[k][hit] = albedo * e + spec * e * np.clip(np.sum(n * half, axis=1), 0, None) ** shin
    return LightTerms(terms[0].reshape(h, w), terms[1].reshape(h, w), ambient.reshape(h, w))


def render_image(terms: LightTerms, knobs: tuple[float, float], *, rng: np.random.Generator, imaging: ImagingParams | None = None) -> np.ndarray:
    """8-bit gray image with the lights set to ``knobs`` (left, right): radiance -> electrons
    with Poisson shot noise and Gaussian read noise -> gain -> 8-bit quantisation."""
    imaging = imaging or ImagingParams()
    if len(knobs) != 2 or min(knobs) < 0:
        raise InvalidInputError(f"`knobs` must be two non-negative luminance values (left, right), got {knobs!r}")
    radiance = terms.ambient + knobs[0] * terms.left + knobs[1] * terms.right
    electrons = rng.poisson(np.clip(radiance, 0, None) * imaging.electrons_per_unit).astype(np.float64)
    electrons += rng.normal(0.0, imaging.read_noise_electrons, electrons.shape)
    return np.clip(np.round(electrons * imaging.gain), 0, 255).astype(np.uint8)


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
    valid = g.instance.reshape(-1) >= 0
    pts = g.points.reshape(-1, 3).astype(np.float64)
    nrm = g.normals.reshape(-1, 3).astype(np.float64)
    T = sensor_camera.T_world_cam
    right = T[:3, 3] + T[:3, 0] * params.baseline
    projector = T[:3, 3] + T[:3, 0] * params.baseline / 2
    cos_max = np.cos(np.deg2rad(params.max_incidence_deg))
    view = g.view_dirs.reshape(-1, 3)
    steep = np.sum(nrm * -view, axis=1) < cos_max
    valid &= ~np.nan_to_num(steep, nan=True)
    idx = np.flatnonzero(valid)
    for eye in (right, projector):
        u, _, occ = _shadowed(scene, pts[idx], nrm[idx], eye, num_threads)
        bad = occ | (np.sum(nrm[idx] * u, axis=1) < cos_max)
        valid[idx[bad]] = False
        idx = np.flatnonzero(valid)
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
