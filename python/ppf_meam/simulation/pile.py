"""Bins and piles: parts dropped one at a time into a bin until they touch it or earlier parts.

World frame: millimetres, z up, the bin floor's top face at z = 0, the bin centred on the z
axis. Parts fall straight down from random orientations and positions and stop at first
contact; contact is found by ray casting between dense surface samples of the falling part
and of the bin and the parts already there (both directions), so no part interpenetrates
another by more than the sample spacing. There is no toppling: a part rests where it first
touches, which is how parts lie in a pile that has settled.
"""

from __future__ import annotations

import logging
import weakref
from dataclasses import dataclass, field

import numpy as np
import trimesh
from scipy.spatial.transform import Rotation

from .. import _core
from .._records import equal_by_value
from .._validate import InvalidInputError, as_generator, is_number
from ..mesh import even_surface_samples

__all__ = ["Bin", "Pile", "PileError", "bin_sized", "drop_parts", "ray_scene", "BIN_INSTANCE"]

logger = logging.getLogger(__name__)

#: Instance id given to the bin's triangles in renders (parts are 0 .. n-1).
BIN_INSTANCE = 65535


class PileError(RuntimeError):
    """The parts cannot be placed (the bin is too small or full)."""


@dataclass(frozen=True)
class Bin:
    """An open box on a table: inner size (mm), wall height above the floor, wall and floor
    thickness."""

    inner_width: float = 400.0
    inner_depth: float = 300.0
    wall_height: float = 150.0
    wall_thickness: float = 10.0
    floor_thickness: float = 10.0

    def __post_init__(self) -> None:
        for name in ("inner_width", "inner_depth", "wall_height", "wall_thickness", "floor_thickness"):
            v = getattr(self, name)
            if not (is_number(v) and np.isfinite(v) and v > 0):
                raise InvalidInputError(f"`{name}` of the bin must be a positive length in mm, got {v!r}")

    def mesh(self) -> trimesh.Trimesh:
        w, d, h, t, f = self.inner_width, self.inner_depth, self.wall_height, self.wall_thickness, self.floor_thickness
        boxes = [
            ((w + 2 * t, d + 2 * t, f), (0.0, 0.0, -f / 2)),
            ((t, d + 2 * t, h), (-(w + t) / 2, 0.0, h / 2)),
            ((t, d + 2 * t, h), ((w + t) / 2, 0.0, h / 2)),
            ((w, t, h), (0.0, -(d + t) / 2, h / 2)),
            ((w, t, h), (0.0, (d + t) / 2, h / 2)),
            # The table the bin stands on, so the camera sees a surface around the bin.
            ((4 * w, 4 * d, 10.0), (0.0, 0.0, -f - 5.0)),
        ]
        parts = []
        for ext, c in boxes:
            b = trimesh.creation.box(extents=ext)
            b.apply_translation(c)
            parts.append(b)
        walls = trimesh.util.concatenate(parts)
        assert isinstance(walls, trimesh.Trimesh)  # concatenating meshes gives a mesh
        return walls


def bin_sized(text: str) -> Bin:
    """The default bin with its inside ``"WxD"`` mm (e.g. ``"560x420"``); ValueError, saying
    what was expected, for anything else."""
    try:
        w, d = (float(x) for x in str(text).lower().split("x"))
    except ValueError:
        raise ValueError(f"expected the bin's inside as WIDTHxDEPTH in mm (e.g. 560x420), got {text!r}") from None
    try:
        return Bin(inner_width=w, inner_depth=d)
    except InvalidInputError as e:
        raise ValueError(f"{e} (from {text!r})") from None


@equal_by_value
@dataclass(frozen=True)
class Pile:
    """A bin with parts in it: ``poses[i]`` is T_world_model of instance i."""

    bin: Bin
    part: trimesh.Trimesh = field(repr=False)
    poses: np.ndarray = field(repr=False)

    @property
    def n_parts(self) -> int:
        return int(len(self.poses))

    def part_mesh(self, i: int) -> trimesh.Trimesh:
        m = self.part.copy()
        m.apply_transform(self.poses[i])
        return m

    def world_triangles(self, *, with_bin: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(vertices, triangles, instance per triangle) of all parts (and the bin)."""
        verts, tris, inst = [], [], []
        base = 0
        meshes = [(self.part_mesh(i), i) for i in range(self.n_parts)]
        if with_bin:
            meshes.append((self.bin.mesh(), BIN_INSTANCE))
        for m, i in meshes:
            verts.append(np.asarray(m.vertices, dtype=np.float32))
            tris.append(np.asarray(m.faces, dtype=np.uint32) + base)
            inst.append(np.full(len(m.faces), i, dtype=np.uint32))
            base += len(m.vertices)
        return np.concatenate(verts), np.concatenate(tris), np.concatenate(inst)


def ray_scene(vertices: np.ndarray, triangles: np.ndarray, instances: np.ndarray, num_threads: int = 0) -> _core.RayScene:
    """A ray-casting scene from triangles (float32 vertices, uint32 indices, uint32 ids)."""
    return _core.RayScene(
        np.ascontiguousarray(vertices, dtype=np.float32), np.ascontiguousarray(triangles, dtype=np.uint32),
        np.ascontiguousarray(instances, dtype=np.uint32), num_threads,
    )


#: Open meshes already warned about (see :func:`drop_parts`).
_warned_open: weakref.WeakSet = weakref.WeakSet()


def _samples(mesh: trimesh.Trimesh, n: int, seed: int) -> np.ndarray:
    pts, _ = even_surface_samples(mesh, n, seed=seed)
    return np.concatenate([pts, mesh.vertices]).astype(np.float64)


def drop_parts(
    part: trimesh.Trimesh,
    n_parts: int,
    *,
    rng: np.random.Generator,
    bin: Bin | None = None,
    samples: int = 1500,
    max_attempts: int = 30,
    overflow: float = 0.5,
    num_threads: int = 0,
) -> Pile:
    """Drop ``n_parts`` copies of ``part`` (mm, any orientation) into ``bin`` one at a time.

    Each part gets a uniformly random orientation and a random position whose footprint fits
    between the walls, falls from above the pile, and stops at first contact. A part that
    would rest higher than ``overflow`` * wall height above the wall top is tried again
    elsewhere; after ``max_attempts`` failures :class:`PileError` says how many parts fit.
    """
    if not isinstance(part, trimesh.Trimesh) or len(part.faces) == 0:
        raise InvalidInputError("`part` must be a non-empty trimesh.Trimesh")
    if isinstance(n_parts, bool) or not isinstance(n_parts, (int, np.integer)) or n_parts < 1:
        raise InvalidInputError(f"`n_parts` must be a positive int, got {n_parts!r}")
    if not part.is_watertight and part not in _warned_open:
        # Once per mesh: a dataset piles the same mesh scene after scene.
        _warned_open.add(part)
        logger.warning("the part mesh is not watertight: contacts and visible fractions may be off where it has holes")
    as_generator(rng)
    if bin is not None and not isinstance(bin, Bin):
        raise InvalidInputError(f"`bin` must be a Bin or None, got {type(bin).__name__}")
    bin = bin or Bin()
    bin_mesh = bin.mesh()
    part_samples = _samples(part, samples, seed=int(rng.integers(2**31)))
    pile_samples = [bin_mesh.vertices[bin_mesh.vertices[:, 2] >= -1e-6]]
    poses: list[np.ndarray] = []
    centre = part.bounds.mean(axis=0)
    ceiling = bin.wall_height * (1.0 + overflow)
    down = np.array([0.0, 0.0, -1.0])
    for k in range(n_parts):
        verts, tris, inst = Pile(bin, part, np.array(poses).reshape(-1, 4, 4)).world_triangles()
        world = ray_scene(verts, tris, inst, num_threads)
        below = np.concatenate(pile_samples)  # the pile does not change between attempts
        placed = False
        for _ in range(max_attempts):
            R = Rotation.random(random_state=rng).as_matrix()
            local = (part_samples - centre) @ R.T
            lo, hi = local.min(axis=0), local.max(axis=0)
            free_x = bin.inner_width - (hi[0] - lo[0])
            free_y = bin.inner_depth - (hi[1] - lo[1])
            if free_x <= 0 or free_y <= 0:
                raise PileError(f"the part ({hi - lo} mm in this orientation) does not fit between the bin walls")
            x = rng.uniform(-free_x / 2, free_x / 2) - (lo[0] + hi[0]) / 2
            y = rng.uniform(-free_y / 2, free_y / 2) - (lo[1] + hi[1]) / 2
            top = max(float(below[:, 2].max()), bin.wall_height)
            z = top - lo[2] + 10.0
            start = local + np.array([x, y, z])
            T = np.eye(4)
            T[:3, :3] = R
            T[:3, 3] = np.array([x, y, z]) - R @ centre
            # Gap below the falling part ...
            d_down, _, hit_down, _ = world.cast(start.astype(np.float32), np.broadcast_to(down, start.shape).astype(np.float32), 1e9, num_threads)
            gap = float(d_down[hit_down >= 0].min()) if (hit_down >= 0).any() else np.inf
            # ... and above the pile, against the falling part alone.
            pm = part.copy()
            pm.apply_transform(T)
            alone = ray_scene(pm.vertices, pm.faces, np.zeros(len(pm.faces)), num_threads)
            d_up, _, hit_up, _ = alone.cast(below.astype(np.float32), np.broadcast_to(-down, below.shape).astype(np.float32), 1e9, num_threads)
            if (hit_up >= 0).any():
                gap = min(gap, float(d_up[hit_up >= 0].min()))
            if not np.isfinite(gap):
                continue
            rest_z = z - gap + 0.05  # a hair of clearance at the contact
            if rest_z + hi[2] > ceiling:
                continue
            T[2, 3] += rest_z - z
            poses.append(T)
            pile_samples.append((part_samples - centre) @ R.T + np.array([x, y, rest_z]))
            placed = True
            break
        if not placed:
            raise PileError(f"placed {k} of {n_parts} parts: no room for more below {ceiling:.0f} mm after {max_attempts} attempts")
        logger.debug("part %d rests at z = %.1f mm", k, T[2, 3])
    return Pile(bin, part, np.stack(poses))
