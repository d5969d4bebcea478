"""One simulated bin-picking scene: a pile, a 3D sensor's cloud and a 2D camera's images under
several light conditions, with ground truth."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import trimesh

from .._records import equal_by_value
from .._validate import InvalidInputError, as_threads
from ..mesh import even_surface_samples
from .camera import Camera, look_at
from .pile import BIN_INSTANCE, Bin, Pile, drop_parts, ray_scene
from .render import LIGHT_CONDITIONS, MATERIALS, Material, SensorParams, geometric_edges, light_terms, render_geometry, render_image, render_sensor_cloud

__all__ = ["Rig", "SimulatedScene", "check_bin_in_view", "default_rig", "light_names", "simulate_scene", "visible_fractions"]


@dataclass(frozen=True)
class Rig:
    """The cell: a 3D sensor and a 2D camera above the bin (world mm, z up)."""

    sensor: Camera
    camera: Camera
    sensor_params: SensorParams = SensorParams()

    @property
    def T_cam_sensor(self) -> np.ndarray:
        """Maps sensor coordinates to camera coordinates."""
        return self.camera.T_cam_world @ self.sensor.T_world_cam


def default_rig(*, height: float = 1000.0, camera_offset: float = 60.0) -> Rig:
    """Sensor 640 x 512 looking straight down from ``height`` mm; a 1280 x 1024 camera with
    mild lens distortion mounted ``camera_offset`` mm beside it, aimed at the bin centre."""
    s_K = np.array([[780.0, 0.0, 319.5], [0.0, 780.0, 255.5], [0.0, 0.0, 1.0]])
    sensor = Camera(s_K, np.zeros(5), 640, 512, look_at(np.array([0.0, 0.0, height]), np.zeros(3), up=np.array([0.0, 1.0, 0.0])))
    c_K = np.array([[1700.0, 0.0, 641.3], [0.0, 1700.0, 509.2], [0.0, 0.0, 1.0]])
    dist = np.array([-0.08, 0.05, 0.0005, -0.0003, 0.0])
    camera = Camera(c_K, dist, 1280, 1024, look_at(np.array([camera_offset, 0.0, height]), np.zeros(3), up=np.array([0.0, 1.0, 0.0])))
    return Rig(sensor, camera)


@equal_by_value
@dataclass(frozen=True)
class SimulatedScene:
    """Everything one scene produces. Poses map model -> sensor and model -> camera."""

    images: dict[str, np.ndarray] = field(repr=False)
    cloud: np.ndarray = field(repr=False)
    mask_camera: np.ndarray = field(repr=False)
    mask_sensor: np.ndarray = field(repr=False)
    T_sensor_model: np.ndarray = field(repr=False)
    T_cam_model: np.ndarray = field(repr=False)
    visib_camera: np.ndarray = field(repr=False)
    visib_sensor: np.ndarray = field(repr=False)
    rig: Rig = field(repr=False)
    pile: Pile = field(repr=False)
    # The camera image's geometric edges (render.geometric_edges), (H, W) bool.
    edges_camera: np.ndarray | None = field(default=None, repr=False)


def check_bin_in_view(bin: Bin, rig: Rig) -> None:
    """Refuses a bin whose inside, from its floor up to its rim, the rig's sensor or camera
    does not see whole (parts there would lie outside the images), naming the largest bin of
    its proportions that both see. (Parts piled above the rim, which ``drop_parts`` allows,
    may reach out of view beside the walls.)"""
    # Points along the inside's edges at the floor and at the rim: a lens's barrel distortion
    # draws the corners in more than the middle of an edge.
    t = np.linspace(-1.0, 1.0, 41)
    edge = np.concatenate([np.column_stack([t, np.full_like(t, s)]) for s in (-1.0, 1.0)] + [np.column_stack([np.full_like(t, s), t]) for s in (-1.0, 1.0)])

    def seen(scale: float) -> bool:
        half = scale * np.array([bin.inner_width, bin.inner_depth]) / 2
        rim = np.concatenate([np.column_stack([edge * half, np.full(len(edge), z)]) for z in (0.0, bin.wall_height)])
        for cam in (rig.sensor, rig.camera):
            uv, z = cam.project(rim)
            if not (np.all(z > 0) and np.all(uv >= 0) and np.all(uv[:, 0] <= cam.width - 1) and np.all(uv[:, 1] <= cam.height - 1)):
                return False
        return True

    if seen(1.0):
        return
    lo, hi = 0.0, 1.0
    for _ in range(30):
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if seen(mid) else (lo, mid)
    raise InvalidInputError(
        f"`bin`: its inside ({bin.inner_width:g} x {bin.inner_depth:g} mm, walls {bin.wall_height:g} mm) does not fit in the "
        f"sensor's and the camera's views up to its rim; at these proportions at most {math.floor(lo * bin.inner_width)} x {math.floor(lo * bin.inner_depth)} mm fits"
    )


def bin_roi(bin: Bin, T_sensor_world: np.ndarray, *, margin: float = 3.0, headroom: float = 50.0):
    """The bin's inside as a sensor-frame :class:`~ppf_meam.estimator.RegionOfInterest`: ``margin``
    mm inside the walls and above the floor, up to ``headroom`` mm above the rim."""
    from ..estimator import RegionOfInterest

    lo = np.array([-bin.inner_width / 2 + margin, -bin.inner_depth / 2 + margin, margin])
    hi = np.array([bin.inner_width / 2 - margin, bin.inner_depth / 2 - margin, bin.wall_height + headroom])
    T_world_roi = np.eye(4)
    T_world_roi[:3, 3] = (lo + hi) / 2
    return RegionOfInterest(T_sensor_world @ T_world_roi, (hi - lo) / 2)


def visible_fractions(scene, pile: Pile, camera: Camera, *, samples: int = 600, num_threads: int = 0) -> np.ndarray:
    """Per instance: of its surface samples that the camera would see with the part alone,
    the share not hidden by anything else (BOP's visible fraction, by ray casting)."""
    eye = camera.T_world_cam[:3, 3]
    out = np.zeros(pile.n_parts)
    pts0, face = even_surface_samples(pile.part, samples, seed=0)
    for i in range(pile.n_parts):
        T = pile.poses[i]
        p = pts0 @ T[:3, :3].T + T[:3, 3]
        n = pile.part.face_normals[face] @ T[:3, :3].T
        to_eye = eye - p
        dist = np.linalg.norm(to_eye, axis=1)
        u = to_eye / dist[:, None]
        facing = np.sum(n * u, axis=1) > 0.05
        m = pile.part_mesh(i)
        alone = ray_scene(m.vertices, m.faces, np.zeros(len(m.faces)), num_threads)
        start = (p + n * 0.02).astype(np.float32)
        seen_alone = facing & ~alone.occluded(start, u.astype(np.float32), (dist - 1).astype(np.float32), num_threads)
        seen = seen_alone & ~scene.occluded(start, u.astype(np.float32), (dist - 1).astype(np.float32), num_threads)
        out[i] = seen.sum() / max(seen_alone.sum(), 1)
    return out


def light_names(lights: object) -> tuple[str, ...]:
    """``lights`` as a tuple of light condition names, each once, or InvalidInputError."""
    if isinstance(lights, str) or not isinstance(lights, (tuple, list)) or not lights or any(not isinstance(x, str) or x not in LIGHT_CONDITIONS for x in lights):
        raise InvalidInputError(f"`lights` must be a tuple naming conditions among {sorted(LIGHT_CONDITIONS)}, got {lights!r:.100}")
    if len(set(lights)) != len(lights):
        raise InvalidInputError(f"`lights` names a condition more than once: {list(lights)}")
    return tuple(lights)


def simulate_scene(
    part: trimesh.Trimesh,
    n_parts: int,
    *,
    rng: np.random.Generator,
    lights: tuple[str, ...] = ("A", "B", "C", "D"),
    material: str = "resin",
    rig: Rig | None = None,
    bin: Bin | None = None,
    num_threads: int | None = None,
) -> SimulatedScene:
    """Drop ``n_parts`` parts into the bin and render the sensor cloud and one camera image
    per light condition (names from ``LIGHT_CONDITIONS``). ``num_threads``: None for all
    cores, as in the rest of the API (0, the simulator's older spelling, too)."""
    num_threads = as_threads(num_threads, zero_is_all=True)
    light_names(lights)
    if not isinstance(material, str) or material not in MATERIALS:
        raise InvalidInputError(f"`material` must be one of {sorted(MATERIALS)}, got {material!r:.100}")
    if rig is not None and not isinstance(rig, Rig):
        raise InvalidInputError(f"`rig` must be a Rig (default_rig()) or None, got {type(rig).__name__}")
    rig = rig or default_rig()
    pile = drop_parts(part, n_parts, rng=rng, bin=bin, num_threads=num_threads)
    verts, tris, inst = pile.world_triangles()
    world = ray_scene(verts, tris, inst, num_threads)
    cloud, sensor_geom = render_sensor_cloud(world, rig.sensor, rng=rng, params=rig.sensor_params, num_threads=num_threads)
    cam_geom = render_geometry(world, rig.camera, num_threads=num_threads)
    mats: dict[int, Material] = {i: MATERIALS[material] for i in range(pile.n_parts)}
    mats[BIN_INSTANCE] = MATERIALS["bin"]
    terms = light_terms(world, cam_geom, mats, num_threads=num_threads)
    images = {c: render_image(terms, LIGHT_CONDITIONS[c], rng=rng, num_threads=num_threads) for c in lights}

    def mask(g):
        m = g.instance.copy()
        m[m == BIN_INSTANCE] = -1
        return m

    T_sensor_world = rig.sensor.T_cam_world
    T_cam_world = rig.camera.T_cam_world
    return SimulatedScene(
        images=images,
        cloud=cloud,
        mask_camera=mask(cam_geom),
        mask_sensor=mask(sensor_geom),
        T_sensor_model=np.einsum("ij,njk->nik", T_sensor_world, pile.poses),
        T_cam_model=np.einsum("ij,njk->nik", T_cam_world, pile.poses),
        visib_camera=visible_fractions(world, pile, rig.camera, num_threads=num_threads),
        visib_sensor=visible_fractions(world, pile, rig.sensor, num_threads=num_threads),
        rig=rig,
        pile=pile,
        edges_camera=geometric_edges(cam_geom),
    )
