"""Built-in parts made by the project's own code, so demos and tests need no data files.

Every part is a watertight, consistently wound (outward normals) triangle mesh in
millimetres, centred on the centre of its axis-aligned bounding box, and built
deterministically (the same vertices and faces on every call) from numpy and
trimesh alone: no boolean engine is needed. Flat faces are split into coplanar
triangles only (their edges have a dihedral angle of 0), and curved surfaces are
faceted finely enough (cylinders of :func:`pipe_tee` with ``segments >= 32``, i.e.
<= 11.25 deg between neighbouring facets; hole walls of :func:`drilled_block` with
``segments >= 16``) that only the part's real crease edges (the edges that
:func:`ppf_meam.mesh.crease_edges` samples) exceed a 30 deg dihedral angle.

Every length is in [``MIN_LENGTH``, ``MAX_LENGTH``] = [0.01, 1e5] mm and every feature (an
arm's width, a ridge, a wall, a hole) at least 1/``MAX_SIZE_RATIO`` = 1/1000 of the part's
largest size; sizes outside them, or that make no watertight mesh, raise InvalidInputError
naming them.

:data:`BUILTIN_PARTS` maps a name to a constructor with default sizes;
:func:`builtin_part` builds one by name.
"""

from __future__ import annotations

import functools
import math
import numbers
from collections.abc import Callable, Sequence
from typing import ParamSpec

import numpy as np
import trimesh

from ._validate import InvalidInputError, real_value

__all__ = [
    "MAX_LENGTH",
    "MAX_SIZE_RATIO",
    "MIN_LENGTH",
    "BUILTIN_SYMMETRIES",
    "BUILTIN_PARTS",
    "builtin_part",
    "drilled_block",
    "l_bracket",
    "pipe_tee",
    "ridged_plate",
]

#: Thinnest wall (mm) :func:`drilled_block` accepts between a hole and a face or another hole.
_MIN_WALL = 0.5

#: The sizes a part's lengths may take, in mm: from 10 um (thinner, trimesh's tolerances merge a
#: wall's two sides: a pipe tee's wall of 1e-9 mm gave an open mesh) to 100 m.
MIN_LENGTH, MAX_LENGTH = 0.01, 1e5
#: The most a part's largest size may be of its smallest feature (an arm's width, a ridge, a
#: wall, a hole): a feature under a thousandth of the part is below a bin sensor's resolution,
#: and far beyond it the mesh's arithmetic loses it (a block 1e15 mm long with holes of 4 mm
#: came out open, with a negative volume).
MAX_SIZE_RATIO = 1000.0


# --------------------------------------------------------------------------- validation


def _length(func: str, name: str, value: object) -> float:
    """``value`` as a float length in [MIN_LENGTH, MAX_LENGTH] mm, or InvalidInputError naming ``name``."""
    length = real_value(value) if isinstance(value, numbers.Real) and not isinstance(value, bool) else math.nan
    if not MIN_LENGTH <= length <= MAX_LENGTH:
        raise InvalidInputError(f"{func}: `{name}` must be a length in [{MIN_LENGTH:g}, {MAX_LENGTH:g}] mm, got {value!r}")
    return length


def _in_proportion(func: str, sizes: dict[str, float]) -> None:
    """Refuse a part whose smallest feature (of ``sizes``, name -> mm) is under
    1 / MAX_SIZE_RATIO of its largest size, or under MIN_LENGTH, naming both."""
    largest, smallest = max(sizes, key=sizes.__getitem__), min(sizes, key=sizes.__getitem__)
    low = max(MIN_LENGTH, sizes[largest] / MAX_SIZE_RATIO)
    # A relative tolerance: a difference of sizes given at the minimum (10 - 9.99) rounds below it.
    if sizes[smallest] < low * (1 - 1e-9):
        raise InvalidInputError(f"{func}: {smallest} ({sizes[smallest]:.6g} mm) must be at least {low:.6g} mm, 1/{MAX_SIZE_RATIO:g} of {largest} "
                                f"({sizes[largest]:.6g} mm) and {MIN_LENGTH:g} mm at the least: a feature that small vanishes from the part")


def _segments(func: str, value: object, minimum: int) -> int:
    """Circle resolution: a multiple of 4 in ``[minimum, 256]``."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or not (minimum <= int(value) <= 256) or int(value) % 4:
        raise InvalidInputError(f"{func}: `segments` must be an integer multiple of 4 in [{minimum}, 256], got {value!r}")
    return int(value)


_Sizes = ParamSpec("_Sizes")


def _watertight(factory: Callable[_Sizes, trimesh.Trimesh]) -> Callable[_Sizes, trimesh.Trimesh]:
    """``factory``, its mesh checked to be a closed, outward, consistently wound solid: sizes
    that pass the checks and still make none are refused with their values, not returned
    as a mesh every later step would misread (or failed in an internal assertion)."""

    @functools.wraps(factory)
    def checked(*args: _Sizes.args, **kwargs: _Sizes.kwargs) -> trimesh.Trimesh:
        try:
            mesh = factory(*args, **kwargs)
        except AssertionError as e:  # the face triangulation's own checks
            why = str(e)
        else:
            if mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0 and np.isfinite(mesh.vertices).all():
                return mesh
            why = "its surface is not closed and outward"
        given = ", ".join(f"{k}={v!r}" for k, v in kwargs.items()) or "its defaults"
        raise InvalidInputError(f"{factory.__name__}: the sizes {given} make no watertight mesh ({why}); make its smallest features larger")

    return checked


def _centred(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    mesh.apply_translation(-mesh.bounds.mean(axis=0))
    return mesh


# --------------------------------------------------------------------------- meshing helpers


def _box_lattice_solid(xs: np.ndarray, ys: np.ndarray, zs: np.ndarray, occupied: np.ndarray) -> trimesh.Trimesh:
    """Closed surface of a union of cells of a rectilinear lattice.

    ``occupied[i, j, k]`` marks the cell ``[xs[i], xs[i+1]] x [ys[j], ys[j+1]] x [zs[k], zs[k+1]]``.
    One outward quad (two triangles) is emitted for every lattice face between an occupied
    and an empty cell, on lattice vertices only, so there are no T-junctions, internal or
    duplicated faces. The result is manifold unless two occupied cells touch only along an
    edge or at a corner (callers avoid that).
    """
    nx, ny, nz = occupied.shape
    vid = np.arange((nx + 1) * (ny + 1) * (nz + 1)).reshape(nx + 1, ny + 1, nz + 1)
    pad = np.pad(occupied, 1, constant_values=False)
    quads = []
    # For each axis: the four corners of the face at lattice index (i, j, k) normal to it,
    # ordered so that the right-hand normal points along +axis.
    corners = {
        0: lambda i, j, k: (vid[i, j, k], vid[i, j + 1, k], vid[i, j + 1, k + 1], vid[i, j, k + 1]),
        1: lambda i, j, k: (vid[i, j, k], vid[i, j, k + 1], vid[i + 1, j, k + 1], vid[i + 1, j, k]),
        2: lambda i, j, k: (vid[i, j, k], vid[i + 1, j, k], vid[i + 1, j + 1, k], vid[i, j + 1, k]),
    }
    for axis in range(3):
        lo = [slice(1, -1)] * 3
        hi = [slice(1, -1)] * 3
        lo[axis] = slice(0, -1)  # cell before the face
        hi[axis] = slice(1, None)  # cell after the face
        before, after = pad[tuple(lo)], pad[tuple(hi)]
        for sign, mask in ((1, before & ~after), (-1, after & ~before)):
            for i, j, k in zip(*np.nonzero(mask)):
                q = corners[axis](i, j, k)
                quads.append(q if sign > 0 else q[::-1])
    quad_ids = np.array(quads, dtype=np.int64)
    faces = np.concatenate([quad_ids[:, [0, 1, 2]], quad_ids[:, [0, 2, 3]]])
    vertices = np.stack(np.meshgrid(xs, ys, zs, indexing="ij"), axis=-1).reshape(-1, 3)
    mesh = trimesh.Trimesh(vertices=vertices, faces=faces, process=False)
    mesh.remove_unreferenced_vertices()
    return mesh


def _signed_areas(pts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    a, b, c = pts[faces[:, 0]], pts[faces[:, 1]], pts[faces[:, 2]]
    return 0.5 * ((b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0]))


def _rect_partition_with_holes(
    us: np.ndarray,
    vs: np.ndarray,
    holes: Sequence[tuple[int, int, int, int, np.ndarray, np.ndarray]],
    max_dv: float | None = None,
) -> tuple[np.ndarray, np.ndarray, list[np.ndarray]]:
    """Conforming 2-D triangulation of the rectangle ``[us[0], us[-1]] x [vs[0], vs[-1]]`` minus holes.

    The rectangle is cut by the lines ``u = us[i]`` and ``v = vs[j]`` into cells. Each hole
    ``(i0, i1, j0, j1, centre, loop)`` owns the block of cells ``us[i0]..us[i1] x vs[j0]..vs[j1]``
    and is bounded by ``loop``: an (m, 2) counter-clockwise convex polygon around ``centre``,
    strictly inside that block. Each loop point gets an *anchor* on the block's border: its
    radial projection from ``centre``, or an existing border vertex closer than a third of
    the spacing of those projections (no slivers). With ``max_dv``, intermediate loops are
    placed evenly on the segments from the loop points to their anchors, as many as needed for no step to
    span more than ``max_dv`` in v (this matters when the plane is later bent onto a
    cylinder about the u axis, where v measures the bend). The outermost loop is stitched
    to the border vertex by vertex, and every free cell is split into two triangles, or
    fanned from its centre when neighbours put extra vertices on its sides. Every edge is
    shared by exactly two triangles except those on the outer border and on the loops.

    Returns the points (N, 2), counter-clockwise triangles (F, 3) and each loop's point ids.
    """
    pts: list[tuple[float, float]] = []
    on_u: dict[float, list[int]] = {}  # ids of the points on the line u = key
    on_v: dict[float, list[int]] = {}

    def add(u: float, v: float, uline: bool = False, vline: bool = False) -> int:
        pts.append((u, v))
        k = len(pts) - 1
        if uline:
            on_u.setdefault(u, []).append(k)
        if vline:
            on_v.setdefault(v, []).append(k)
        return k

    nu, nv = len(us) - 1, len(vs) - 1
    owner: np.ndarray = -np.ones((nu, nv), dtype=np.int64)
    for h, (i0, i1, j0, j1, _c, _l) in enumerate(holes):
        if not (0 <= i0 < i1 <= nu and 0 <= j0 < j1 <= nv) or (owner[i0:i1, j0:j1] >= 0).any():
            raise AssertionError("hole cells must be disjoint blocks of the grid")
        owner[i0:i1, j0:j1] = h
    for i in range(nu + 1):
        for j in range(nv + 1):
            add(float(us[i]), float(vs[j]), True, True)

    def border(u0: float, u1: float, v0: float, v1: float) -> np.ndarray:
        """Ids of the vertices on a rectangle's sides, counter-clockwise."""
        arr = np.asarray(pts)
        ids: list[int] = []
        for v in (v0, v1):
            ids += [k for k in on_v.get(v, []) if u0 <= arr[k, 0] <= u1]
        for u in (u0, u1):
            ids += [k for k in on_u.get(u, []) if v0 <= arr[k, 1] <= v1]
        ids_a = np.unique(np.array(ids, dtype=np.int64))
        d = arr[ids_a] - [(u0 + u1) / 2.0, (v0 + v1) / 2.0]
        return ids_a[np.argsort(np.arctan2(d[:, 1], d[:, 0]), kind="stable")]

    def anchors(centre: np.ndarray, loop: np.ndarray, box: tuple[float, float, float, float]) -> np.ndarray:
        """One border vertex per loop point: its radial projection, or a vertex already near it.

        "Near" is a third of the distance to the neighbouring projections, so the anchors
        keep the loop's order around the border and no sliver is made.
        """
        u0, u1, v0, v1 = box
        hits = []
        for p in loop:
            d = (p - centre) / np.hypot(*(p - centre))
            cand = []
            if d[0] > 1e-12:
                cand.append(((u1 - centre[0]) / d[0], 0, u1))
            if d[0] < -1e-12:
                cand.append(((u0 - centre[0]) / d[0], 0, u0))
            if d[1] > 1e-12:
                cand.append(((v1 - centre[1]) / d[1], 1, v1))
            if d[1] < -1e-12:
                cand.append(((v0 - centre[1]) / d[1], 1, v0))
            t, axis, value = min(cand, key=lambda c: c[0])
            q = centre + t * d
            lo, hi = (v0, v1) if axis == 0 else (u0, u1)
            s = float(np.clip(q[1 - axis], lo, hi))  # position along the side
            hits.append((axis, value, s, (value, s) if axis == 0 else (s, value)))
        xy = np.array([h[3] for h in hits])
        spacing = np.minimum(np.linalg.norm(xy - np.roll(xy, 1, axis=0), axis=1), np.linalg.norm(xy - np.roll(xy, -1, axis=0), axis=1))
        out = []
        for (axis, value, s, _xy), gap in zip(hits, spacing / 3.0):
            lo, hi = (v0, v1) if axis == 0 else (u0, u1)
            arr = np.asarray(pts)
            line = [k for k in (on_u if axis == 0 else on_v).get(value, []) if lo <= arr[k, 1 - axis] <= hi]
            dist = [abs(arr[k, 1 - axis] - s) for k in line]
            if dist and min(dist) < gap:
                out.append(line[int(np.argmin(dist))])
            else:
                out.append(add(value, s, True, False) if axis == 0 else add(s, value, False, True))
        return np.array(out, dtype=np.int64)

    def strip(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Triangles between two closed loops with corresponding points, ``b`` outside ``a``."""
        arr = np.asarray(pts)
        a1, b1 = np.roll(a, -1), np.roll(b, -1)
        one = np.stack([np.column_stack([a, b, b1]), np.column_stack([a, b1, a1])], axis=1)
        two = np.stack([np.column_stack([a, b, a1]), np.column_stack([a1, b, b1])], axis=1)
        ok = np.asarray((_signed_areas(arr, one.reshape(-1, 3)).reshape(-1, 2) > 0).all(axis=1))
        return np.where(ok[:, None, None], one, two).reshape(-1, 3)

    loop_ids = [np.array([add(float(u), float(v)) for u, v in loop], dtype=np.int64) for *_ij, _c, loop in holes]
    boxes = [(float(us[i0]), float(us[i1]), float(vs[j0]), float(vs[j1])) for i0, i1, j0, j1, _c, _l in holes]
    anchor_ids = []
    for (*_ij, centre, loop), box in zip(holes, boxes):
        anchor_ids.append(anchors(np.asarray(centre, dtype=np.float64), np.asarray(loop, dtype=np.float64), box))

    faces: list[np.ndarray] = []
    for box, lid, anc in zip(boxes, loop_ids, anchor_ids):
        arr = np.asarray(pts)
        inner = lid
        rings = 0 if max_dv is None else max(0, math.ceil(float(np.abs(arr[anc, 1] - arr[lid, 1]).max()) / max_dv) - 1)
        for s in np.arange(1, rings + 1) / (rings + 1):
            blend = (1.0 - s) * arr[lid] + s * arr[anc]
            ring = np.array([add(float(u), float(v)) for u, v in blend], dtype=np.int64)
            faces.append(strip(inner, ring))
            inner = ring
        # stitch the outermost loop to the border: ring point i fans over the border
        # vertices from its anchor to the next one, then hands over to ring point i + 1
        ring_b = border(*box)
        where = {int(k): n for n, k in enumerate(ring_b)}
        pos = np.array([where[int(k)] for k in anc])
        steps = np.mod(np.roll(pos, -1) - pos, len(ring_b))
        if steps.sum() != len(ring_b):
            raise AssertionError("loop anchors do not go once around their cell border")
        tris = []
        for i, (p0, st) in enumerate(zip(pos, steps)):
            walk = ring_b[np.mod(p0 + np.arange(st + 1), len(ring_b))]
            tris += [(inner[i], walk[t], walk[t + 1]) for t in range(st)]
            tris.append((inner[i], walk[-1], inner[(i + 1) % len(inner)]))
        faces.append(np.array(tris, dtype=np.int64))
    for i in range(nu):
        for j in range(nv):
            if owner[i, j] >= 0:
                continue
            u0, u1, v0, v1 = float(us[i]), float(us[i + 1]), float(vs[j]), float(vs[j + 1])
            ring = border(u0, u1, v0, v1)
            if len(ring) == 4:  # just the corners: two triangles
                faces.append(np.array([[ring[0], ring[1], ring[2]], [ring[0], ring[2], ring[3]]], dtype=np.int64))
                continue
            k = add((u0 + u1) / 2.0, (v0 + v1) / 2.0)
            faces.append(np.column_stack([np.full(len(ring), k), ring, np.roll(ring, -1)]))
    pts_arr = np.asarray(pts, dtype=np.float64)
    tri = np.concatenate(faces)
    if not (_signed_areas(pts_arr, tri) > 0).all():
        raise AssertionError("rectangle partition produced a degenerate or flipped triangle")
    return pts_arr, tri, loop_ids


def _breakpoints(values: Sequence[float], tol: float = 1e-6) -> np.ndarray:
    """Sorted distinct values, those within ``tol`` (mm) of a smaller kept one dropped (no slivers)."""
    out: list[float] = []
    for v in sorted(values):
        if not out or v - out[-1] > tol:
            out.append(v)
    return np.array(out, dtype=np.float64)


def _orient(faces: np.ndarray, vertices: np.ndarray, direction: np.ndarray) -> np.ndarray:
    """``faces`` reversed if the normal of the first one points against ``direction``."""
    a, b, c = vertices[faces[0]]
    return faces if np.dot(np.cross(b - a, c - a), direction) > 0 else faces[:, ::-1]


# --------------------------------------------------------------------------- parts


@_watertight
def l_bracket(*, long_arm: float = 80.0, short_arm: float = 50.0, width: float = 20.0, thickness: float = 12.0) -> trimesh.Trimesh:
    """An L-shaped bracket prism (millimetres), unequal arms so it has no rotational symmetry.

    The L lies in the xy plane with its outer corner at the origin, the long arm along +x and
    the short arm along +y, extruded by ``thickness`` along +z; the mesh is centred on its
    bounding box. Watertight.

    Parameters
    ----------
    long_arm, short_arm : float, optional
        Outer lengths of the arms along x and y, in mm; both longer than ``width``.
    width : float, optional
        Width of each arm, in mm.
    thickness : float, optional
        Extrusion depth along z, in mm.

    Returns
    -------
    trimesh.Trimesh
        20 triangles; volume ``(long_arm + short_arm - width) * width * thickness`` mm^3.

    Raises
    ------
    InvalidInputError
        (a ValueError) If a size is not a length in [0.01, 1e5] mm, a feature (the arms' width,
        the thickness, an arm beyond the other's width) is under 1/1000 of the largest size
        (``MAX_SIZE_RATIO``), or an arm is not longer than ``width``.
    """
    f = "l_bracket"
    a, b = _length(f, "long_arm", long_arm), _length(f, "short_arm", short_arm)
    w, t = _length(f, "width", width), _length(f, "thickness", thickness)
    for name, arm in (("long_arm", a), ("short_arm", b)):
        if arm <= w:
            raise InvalidInputError(f"{f}: `{name}` must be longer than `width` = {w:g} mm, got {arm:g}")
    _in_proportion(f, {"`long_arm`": a, "`short_arm`": b, "`width`": w, "`thickness`": t, "`long_arm` - `width`": a - w, "`short_arm` - `width`": b - w})
    outline = np.array([[0, 0], [a, 0], [a, w], [w, w], [w, b], [0, b]], dtype=np.float64)
    # Two rectangles of the L, two triangles each (counter-clockwise).
    faces = np.array([[0, 1, 2], [0, 2, 3], [0, 3, 4], [0, 4, 5]])
    return _centred(trimesh.creation.extrude_triangulation(outline, faces, t))


def _ridge_rectangles(length: float, width: float, ridge_width: float) -> list[tuple[float, float, float, float]]:
    """The ridged plate's ridge footprints ``(x0, x1, y0, y1)`` in plate-centred mm."""
    L, W, w = length, width, ridge_width
    return [
        (-0.40 * L, 0.40 * L, 0.25 * W - w / 2, 0.25 * W + w / 2),  # long ridge along x, +y side
        (-0.40 * L, 0.10 * L, -0.05 * W - w / 2, -0.05 * W + w / 2),  # short ridge along x, near the middle
        (0.30 * L - w / 2, 0.30 * L + w / 2, -0.40 * W, 0.10 * W),  # ridge along y, +x side
    ]


@_watertight
def ridged_plate(
    *,
    length: float = 60.0,
    width: float = 40.0,
    thickness: float = 4.0,
    ridge_width: float = 3.0,
    ridge_height: float = 3.0,
) -> trimesh.Trimesh:
    """A flat plate with three straight ridges on its top face (like Object 1 of PPF-MEAM).

    A ``length`` x ``width`` x ``thickness`` plate (x, y, z) carries three rectangular ridges,
    ``ridge_width`` wide and ``ridge_height`` high, in plate-centred coordinates (L = length,
    W = width, w = ridge_width):

    * a long ridge along x, ``x in [-0.4 L, 0.4 L]``, centred on ``y = 0.25 W``;
    * a short ridge along x, ``x in [-0.4 L, 0.1 L]``, centred on ``y = -0.05 W``;
    * a ridge along y, ``y in [-0.4 W, 0.1 W]``, centred on ``x = 0.3 L``.

    No two ridges touch, and the pattern has no rotational (nor mirror) symmetry, so the
    ridges fix the rotation about the plate normal. The part is one closed surface built on
    the lattice of the ridge outlines (no internal or duplicated faces; flat faces are split
    into coplanar triangles only). It is centred on its bounding box: the plate's bottom is
    at ``z = -(thickness + ridge_height) / 2`` and the ridge tops at
    ``+(thickness + ridge_height) / 2``.

    Parameters
    ----------
    length : float, optional
        Plate size along x, in mm.
    width : float, optional
        Plate size along y, in mm.
    thickness : float, optional
        Plate thickness along z (without the ridges), in mm.
    ridge_width : float, optional
        Width of every ridge, in mm; at most ``0.25 * min(length, width)``.
    ridge_height : float, optional
        Height of the ridges above the plate's top face, in mm.

    Returns
    -------
    trimesh.Trimesh
        Watertight mesh (a few hundred triangles) of volume
        ``L * W * thickness + w * ridge_height * (1.3 L + 0.5 W)`` mm^3 (plate plus ridges).

    Raises
    ------
    InvalidInputError
        (a ValueError) If a size is not a length in [0.01, 1e5] mm or under 1/1000 of the
        largest (``MAX_SIZE_RATIO``), or ``ridge_width`` is too wide for the plate.
    """
    f = "ridged_plate"
    L, W, t = _length(f, "length", length), _length(f, "width", width), _length(f, "thickness", thickness)
    w, h = _length(f, "ridge_width", ridge_width), _length(f, "ridge_height", ridge_height)
    if w > 0.25 * min(L, W):
        raise InvalidInputError(
            f"{f}: `ridge_width` must be at most 0.25 * min(length, width) = {0.25 * min(L, W):g} mm "
            f"so that the ridges stay apart, got {ridge_width!r}"
        )
    _in_proportion(f, {"`length`": L, "`width`": W, "`thickness`": t, "`ridge_width`": w, "`ridge_height`": h})
    ridges = _ridge_rectangles(L, W, w)
    xs = np.unique(np.array([-L / 2, L / 2] + [x for r in ridges for x in r[:2]]))
    ys = np.unique(np.array([-W / 2, W / 2] + [y for r in ridges for y in r[2:]]))
    zs = np.array([0.0, t, t + h])
    occ: np.ndarray = np.zeros((len(xs) - 1, len(ys) - 1, 2), dtype=bool)
    occ[:, :, 0] = True
    cx, cy = (xs[:-1] + xs[1:]) / 2, (ys[:-1] + ys[1:]) / 2
    for x0, x1, y0, y1 in ridges:
        occ[np.ix_((cx > x0) & (cx < x1), (cy > y0) & (cy < y1), [1])] = True
    return _centred(_box_lattice_solid(xs, ys, zs, occ))


def _tee_surface(R: float, r: float, length: float, top: float, n: int) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
    """Outward surface of the solid union of two cylinders, without its three end discs.

    Main cylinder: axis x, radius ``R``, ``x in [-length/2, length/2]``, ``n`` facets. Branch:
    axis z, radius ``r < R``, from the main cylinder up to ``z = top``. The main surface is
    meshed in the parameter plane ``(u, v) = (x, R * phi)`` (point ``(u, R sin phi, R cos phi)``)
    with the branch's footprint as a hole; the branch wall joins it on the exact
    intersection curve ``(r cos t, r sin t, sqrt(R^2 - r^2 sin^2 t))``, sampled at the ``n``
    angles ``t = 2 pi i / n`` of the branch's facets and, in between, where the rays from the
    footprint's centre to the hole cell's border vertices cross it (so that no triangle of
    the bent plane spans more than about one facet row).

    Returns vertices, faces and the rings ``"x-"``, ``"x+"`` (end circles, sorted by phi
    from -pi to pi, first and last vertex coincide) and ``"top"`` (branch end, ``n`` points).
    """
    k = r / R

    def footprint(t: np.ndarray) -> np.ndarray:
        return np.column_stack([r * np.cos(t), R * np.arcsin(k * np.sin(t))])

    a = r + min(0.3 * r, (length / 2 - r) / 2)
    us = np.array([-length / 2, -a, a, length / 2])
    vs = np.linspace(-np.pi * R, np.pi * R, n + 1)
    need = R * math.asin(k) + 0.3 * r
    j0 = int(np.searchsorted(vs, -need, side="right")) - 1
    j1 = int(np.searchsorted(vs, need, side="left"))
    # footprint parameters t whose ray angle matches the cell's side vertices (rows, corners)
    side = np.array([(s * a, v) for s in (-1.0, 1.0) for v in vs[j0 : j1 + 1]])
    fine = np.linspace(0.0, 2.0 * np.pi, 64 * n + 1)
    ray = footprint(fine)
    ray_angle = np.unwrap(np.arctan2(ray[:, 1], ray[:, 0]))
    extra = np.interp(np.mod(np.arctan2(side[:, 1], side[:, 0]), 2.0 * np.pi), ray_angle, fine)
    facet = 2.0 * np.pi * np.arange(n) / n
    near = np.abs(np.angle(np.exp(1j * (extra[:, None] - facet[None, :])))).min(axis=1) < 0.02 * (2.0 * np.pi / n)
    theta = np.unique(np.concatenate([facet, extra[~near]]))
    is_facet = np.isin(theta, facet)
    loop_uv = footprint(theta)
    seam = np.column_stack([r * np.cos(theta), r * np.sin(theta), np.sqrt(R * R - (r * np.sin(theta)) ** 2)])
    uv, faces, (loop_ids,) = _rect_partition_with_holes(us, vs, [(1, 2, j0, j1, np.zeros(2), loop_uv)], max_dv=vs[1] - vs[0])
    phi = uv[:, 1] / R
    phi[uv[:, 1] == vs[-1]] = -np.pi  # the seam phi = +-pi: identical vertices on both sides
    verts = np.column_stack([uv[:, 0], R * np.sin(phi), R * np.cos(phi)])
    verts[loop_ids] = seam
    rings = {}
    for key, u in (("x-", us[0]), ("x+", us[-1])):
        ids = np.flatnonzero(uv[:, 0] == u)
        rings[key] = ids[np.argsort(uv[ids, 1], kind="stable")]
    # branch wall: facet i spans the seam points from facet angle i to facet angle i + 1,
    # fanned to its top edge
    top_ids = np.arange(len(verts), len(verts) + n)
    verts = np.concatenate([verts, np.column_stack([r * np.cos(facet), r * np.sin(facet), np.full(n, top)])])
    starts = np.flatnonzero(is_facet)
    wall = []
    for i, s0 in enumerate(starts):
        s1 = starts[i + 1] if i + 1 < n else len(theta)
        b = loop_ids[np.mod(np.arange(s0, s1 + 1), len(theta))]
        t0, t1 = top_ids[i], top_ids[(i + 1) % n]
        wall += [(b[q], b[q + 1], t0) for q in range(len(b) - 1)]
        wall.append((b[-1], t1, t0))
    wall_a = np.array(wall, dtype=np.int64)
    f0 = verts[wall_a[0]]
    wall_a = _orient(wall_a, verts, np.array([f0[:, 0].sum(), f0[:, 1].sum(), 0.0]))
    rings["top"] = top_ids
    return verts, np.concatenate([faces, wall_a]), rings


@_watertight
def pipe_tee(
    *,
    main_diameter: float = 24.0,
    main_length: float = 70.0,
    branch_diameter: float = 16.0,
    branch_length: float = 32.0,
    wall_thickness: float | None = 3.0,
    segments: int = 48,
) -> trimesh.Trimesh:
    """A reducing pipe tee: a straight pipe along x with a smaller branch along +z.

    The main pipe (outer diameter ``main_diameter``, length ``main_length``) runs along x,
    centred on the origin before centring; the branch (outer diameter ``branch_diameter``)
    leaves it along +z and ends ``branch_length`` above the main pipe's axis. Both surfaces
    meet on their exact intersection curve (no boolean engine involved). With
    ``wall_thickness`` the fitting is hollow: bores of diameters ``main_diameter - 2 *
    wall_thickness`` and ``branch_diameter - 2 * wall_thickness`` run through it, joined the
    same way, and the three pipe ends are flat rings; with ``None`` it is solid (flat discs).
    Circles are polygons with ``segments`` sides. The mesh is centred on its bounding box,
    so the main axis ends up at ``z = -(branch_length - main_diameter / 2) / 2``.

    Parameters
    ----------
    main_diameter : float, optional
        Outer diameter of the main pipe, in mm.
    main_length : float, optional
        Length of the main pipe, in mm; at least ``1.25 * branch_diameter``.
    branch_diameter : float, optional
        Outer diameter of the branch, in mm; at most ``0.9 * main_diameter`` (a reducing
        tee: equal diameters would make the two surfaces meet in a singular curve).
    branch_length : float, optional
        Distance from the main pipe's axis to the branch end, in mm; greater than
        ``main_diameter / 2``.
    wall_thickness : float or None, optional
        Pipe wall thickness in mm (less than ``branch_diameter / 2``), or ``None`` for a
        solid part.
    segments : int, optional
        Sides of every circle (facets of every cylinder): a multiple of 4 in [32, 256].

    Returns
    -------
    trimesh.Trimesh
        Watertight mesh (2324 triangles hollow, 1266 solid with the defaults).

    Raises
    ------
    InvalidInputError
        (a ValueError) If a size is not a length in [0.01, 1e5] mm, a feature (the wall, the
        branch's bore, the branch above the main pipe) is under 1/1000 of the largest size
        (``MAX_SIZE_RATIO``), or the sizes are inconsistent as above.
    """
    f = "pipe_tee"
    D, Lm = _length(f, "main_diameter", main_diameter), _length(f, "main_length", main_length)
    d, H = _length(f, "branch_diameter", branch_diameter), _length(f, "branch_length", branch_length)
    n = _segments(f, segments, 32)
    if d > 0.9 * D:
        raise InvalidInputError(f"{f}: `branch_diameter` must be at most 0.9 * main_diameter = {0.9 * D:g} mm, got {branch_diameter!r}")
    if Lm < 1.25 * d:
        raise InvalidInputError(f"{f}: `main_length` must be at least 1.25 * branch_diameter = {1.25 * d:g} mm, got {main_length!r}")
    if H <= D / 2:
        raise InvalidInputError(f"{f}: `branch_length` must exceed main_diameter / 2 = {D / 2:g} mm, got {branch_length!r}")
    wt = None if wall_thickness is None else _length(f, "wall_thickness", wall_thickness)
    if wt is not None and wt >= d / 2:
        raise InvalidInputError(f"{f}: `wall_thickness` must be less than branch_diameter / 2 = {d / 2:g} mm, got {wall_thickness!r}")
    sizes = {"`main_diameter`": D, "`main_length`": Lm, "`branch_diameter`": d, "`branch_length`": H, "the branch above the main pipe (`branch_length` - `main_diameter` / 2)": H - D / 2}
    if wt is not None:
        sizes |= {"`wall_thickness`": wt, "the branch's bore (`branch_diameter` - 2 `wall_thickness`)": d - 2 * wt}
    _in_proportion(f, sizes)
    R, r = D / 2, d / 2
    verts, faces, rings = _tee_surface(R, r, Lm, H, n)
    pieces_v, pieces_f = [verts], [faces]
    if wt is None:
        for key, centre, normal in (
            ("x-", [-Lm / 2, 0, 0], [-1.0, 0, 0]),
            ("x+", [Lm / 2, 0, 0], [1.0, 0, 0]),
            ("top", [0, 0, H], [0, 0, 1.0]),
        ):
            ring = rings[key]
            if key == "top":
                ring = np.append(ring, ring[0])
            c = sum(len(v) for v in pieces_v)  # id of the disc's centre vertex, appended next
            pieces_v.append(np.array([centre], dtype=np.float64))
            fan = np.column_stack([np.full(len(ring) - 1, c), ring[:-1], ring[1:]])
            pieces_f.append(_orient(fan, np.concatenate(pieces_v), np.array(normal)))
    else:
        iv, if_, irings = _tee_surface(R - wt, r - wt, Lm, H, n)
        off = len(verts)
        pieces_v.append(iv)
        pieces_f.append(if_[:, ::-1] + off)  # the bore's surface faces the axis
        allv = np.concatenate(pieces_v)
        for key, normal in (("x-", [-1.0, 0, 0]), ("x+", [1.0, 0, 0]), ("top", [0, 0, 1.0])):
            o: np.ndarray = rings[key]
            b: np.ndarray = irings[key] + off
            if key == "top":
                o, b = np.append(o, o[0]), np.append(b, b[0])
            if len(o) != len(b):
                raise AssertionError("end rings of the outer and inner surfaces differ")
            strip = np.concatenate([np.column_stack([o[:-1], o[1:], b[1:]]), np.column_stack([o[:-1], b[1:], b[:-1]])])
            pieces_f.append(_orient(strip, allv, np.array(normal)))
    mesh = trimesh.Trimesh(vertices=np.concatenate(pieces_v), faces=np.concatenate(pieces_f), process=True)
    mesh.remove_unreferenced_vertices()
    return _centred(mesh)


_DEFAULT_HOLES: tuple[tuple[float, float, float], ...] = ((-13.0, 2.0, 10.0), (6.0, -6.0, 6.0), (17.0, 6.0, 4.0))


@_watertight
def drilled_block(
    *,
    length: float = 50.0,
    width: float = 30.0,
    height: float = 20.0,
    holes: Sequence[tuple[float, float, float]] = _DEFAULT_HOLES,
    segments: int = 48,
) -> trimesh.Trimesh:
    """A rectangular block with round through holes along z.

    The block is ``length`` x ``width`` x ``height`` (x, y, z). Each hole ``(x, y, diameter)``
    goes straight through along z, at ``(x, y)`` in block-centred mm. The default holes,
    diameters 10, 6 and 4 mm at (-13, 2), (6, -6) and (17, 6), are placed so that the
    block has no rotational symmetry. Holes are polygons with ``segments`` sides. Built by
    extruding a conforming triangulation of the top face (no boolean engine); centred on
    its bounding box (which is the block's).

    Parameters
    ----------
    length, width, height : float, optional
        Block size along x, y and z, in mm.
    holes : sequence of (float, float, float), optional
        ``(x, y, diameter)`` of each through hole, in mm. Every hole must keep at least
        0.5 mm of material to the block's sides, and any two holes must be at least
        ``r1 + r2 + 0.5`` mm apart along x or along y (r: radii). May be empty.
    segments : int, optional
        Sides of every hole polygon: a multiple of 4 in [16, 256].

    Returns
    -------
    trimesh.Trimesh
        Watertight mesh (about 1300 triangles with the defaults) of volume close to
        ``(length * width - sum(pi * r**2)) * height`` mm^3 (exactly, with each hole's
        area that of its polygon, ``segments / 2 * r**2 * sin(2 pi / segments)``).

    Raises
    ------
    InvalidInputError
        (a ValueError) If a size or hole diameter is not a length in [0.01, 1e5] mm or is
        under 1/1000 of the largest (``MAX_SIZE_RATIO``), a hole is malformed, outside the
        block, too close to a side, or too close to another hole, or ``segments`` is invalid.
    """
    f = "drilled_block"
    L, W, H = _length(f, "length", length), _length(f, "width", width), _length(f, "height", height)
    n = _segments(f, segments, 16)
    try:
        hole_list = [tuple(h) for h in holes]
    except TypeError:
        raise InvalidInputError(f"{f}: `holes` must be a sequence of (x, y, diameter) triples, got {holes!r}") from None
    parsed = []
    for idx, hole in enumerate(hole_list):
        if len(hole) != 3 or not all(isinstance(c, numbers.Real) and not isinstance(c, bool) and math.isfinite(real_value(c)) for c in hole):
            raise InvalidInputError(f"{f}: `holes[{idx}]` must be an (x, y, diameter) triple of finite numbers, got {hole!r}")
        x, y, dia = (float(c) for c in hole)
        if dia <= 0:
            raise InvalidInputError(f"{f}: `holes[{idx}]` diameter must be positive, got {dia!r}")
        parsed.append((x, y, dia / 2))
    _in_proportion(f, {"`length`": L, "`width`": W, "`height`": H} | {f"`holes[{idx}]`'s diameter": 2 * r for idx, (_x, _y, r) in enumerate(parsed)})
    edge = []
    for idx, (x, y, r) in enumerate(parsed):
        e = min(L / 2 - abs(x), W / 2 - abs(y)) - r
        if e < _MIN_WALL:
            raise InvalidInputError(
                f"{f}: `holes[{idx}]` (x={x:g}, y={y:g}, diameter={2 * r:g}) leaves {e:g} mm to the block's side; "
                f"needs at least {_MIN_WALL:g} mm inside the {L:g} x {W:g} mm face"
            )
        edge.append(e)
    sep = np.full((len(parsed), len(parsed)), np.inf)
    for a_, (xa, ya, ra) in enumerate(parsed):
        for b_, (xb, yb, rb) in enumerate(parsed[:a_]):
            s = max(abs(xa - xb), abs(ya - yb)) - ra - rb
            if s < _MIN_WALL:
                raise InvalidInputError(
                    f"{f}: `holes[{b_}]` and `holes[{a_}]` are too close: they must be at least "
                    f"r1 + r2 + {_MIN_WALL:g} = {ra + rb + _MIN_WALL:g} mm apart along x or along y"
                )
            sep[a_, b_] = sep[b_, a_] = s
    # Square cell around each hole; cells stay apart from each other and from the sides.
    cells = []
    for idx, (x, y, r) in enumerate(parsed):
        m = min(0.35 * r, edge[idx] / 2, float(sep[idx].min()) / 3)
        cells.append((x - r - m, x + r + m, y - r - m, y + r + m))
    us = _breakpoints([-L / 2, L / 2] + [c for cell in cells for c in cell[:2]])
    vs = _breakpoints([-W / 2, W / 2] + [c for cell in cells for c in cell[2:]])
    theta = 2.0 * np.pi * np.arange(n) / n
    spec = []
    for (x, y, r), (u0, u1, v0, v1) in zip(parsed, cells):
        loop = np.column_stack([x + r * np.cos(theta), y + r * np.sin(theta)])
        at_u = [int(np.argmin(np.abs(us - c))) for c in (u0, u1)]
        at_v = [int(np.argmin(np.abs(vs - c))) for c in (v0, v1)]
        spec.append((at_u[0], at_u[1], at_v[0], at_v[1], np.array([x, y]), loop))
    pts, tri, _loops = _rect_partition_with_holes(us, vs, spec)
    used = np.unique(tri)
    remap: np.ndarray = np.full(len(pts), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    mesh = trimesh.creation.extrude_triangulation(pts[used], remap[tri], H)
    return _centred(mesh)


#: Built-in parts by name, each a constructor with its default sizes (all in mm).
BUILTIN_PARTS: dict[str, Callable[[], trimesh.Trimesh]] = {
    "ridged_plate": ridged_plate,
    "l_bracket": l_bracket,
    "pipe_tee": pipe_tee,
    "drilled_block": drilled_block,
}

#: Discrete symmetries of the built-in parts at their default sizes, as BOP's
#: ``symmetries_discrete`` (flattened 4x4 model -> model transforms, identity left out). The
#: pipe tee is the same after a half turn about its branch (z) axis; the others have none.
BUILTIN_SYMMETRIES: dict[str, list[list[float]]] = {
    "ridged_plate": [],
    "l_bracket": [],
    "pipe_tee": [[-1.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0]],
    "drilled_block": [],
}


def builtin_part(name: str) -> trimesh.Trimesh:
    """Build a built-in part with its default sizes.

    Parameters
    ----------
    name : str
        One of the keys of :data:`BUILTIN_PARTS`: ``"ridged_plate"``, ``"l_bracket"``,
        ``"pipe_tee"``, ``"drilled_block"``.

    Returns
    -------
    trimesh.Trimesh
        A new mesh (mm, centred on its bounding box, watertight) on every call.

    Raises
    ------
    InvalidInputError
        If ``name`` is not a built-in part's name (a ValueError).
    """
    if not isinstance(name, str) or name not in BUILTIN_PARTS:
        raise InvalidInputError(f"`name`: unknown built-in part {name!r}; valid names: {', '.join(sorted(BUILTIN_PARTS))}")
    return BUILTIN_PARTS[name]()
