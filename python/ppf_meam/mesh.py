"""Mesh loading and crease-edge sampling for boundary/edge point-pair features.

CAD meshes (e.g. the IPD and T-LESS models) are typically exported with one
vertex per face corner so that every face can carry its own normal: faces
that share an edge in space do not share vertex *indices*, and trimesh finds
no adjacency across sharp edges (and reports the mesh as not watertight).
:func:`crease_edges` therefore merges vertices by position on a private copy
of the mesh before it looks at edges, so that a flat face split into several
triangles has adjacent coplanar triangles (dihedral angle ~0, no crease) and
only genuinely sharp edges, open-mesh boundaries and non-manifold edges are
returned.
"""

from __future__ import annotations

import json
import logging
import math
import os
from pathlib import Path
from typing import Any, Union

import numpy as np
import trimesh

from ._validate import LENGTH_UNITS, InvalidInputError, as_path, flag, in_range, is_number, length_unit, whole

__all__ = ["MESH_UNITS", "bop_symmetries", "crease_edge_segments", "crease_edges", "even_surface_samples", "describe_symmetries", "find_symmetries", "checked_mesh", "load_mesh", "open_border_length", "part_symmetries"]

logger = logging.getLogger(__name__)

PathLike = Union[str, "os.PathLike[str]"]

#: Length units accepted by :func:`load_mesh`, as millimetres per unit.
MESH_UNITS = LENGTH_UNITS


def even_surface_samples(mesh: trimesh.Trimesh, count: int, *, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """``trimesh.sample.sample_surface_even`` (points, face index), without its warning when a
    mesh of thin faces yields fewer than ``count``: every caller here takes what it gets, and
    a CAD part would otherwise print it once per simulated scene."""
    checked_mesh(mesh, "mesh")
    whole(count, "count", 1, 10**7)
    whole(seed, "seed", 0, 2**31 - 1)
    quiet = logging.getLogger("trimesh")
    level = quiet.level
    quiet.setLevel(logging.ERROR)
    try:
        return trimesh.sample.sample_surface_even(mesh, count, seed=seed)
    finally:
        quiet.setLevel(level)


def _bop_entry(path: PathLike) -> dict | None:
    """A mesh file's entry in the BOP ``models_info.json`` beside it (``obj_000008.ply``:
    entry ``"8"``), None where there is none. A damaged models_info.json is refused."""
    p = Path(path)
    info = p.parent / "models_info.json"
    stem = p.stem
    if not (stem.startswith("obj_") and stem[4:].isdigit() and info.is_file()):
        return None
    try:
        entry = json.loads(info.read_text()).get(str(int(stem[4:])))
    except (ValueError, AttributeError) as e:
        raise InvalidInputError(f"{info} is not a BOP models_info.json: {e}") from None
    return entry if isinstance(entry, dict) else None


def bop_symmetries(path: PathLike) -> dict:
    """The BOP symmetries of a mesh file in a BOP models folder (``obj_000008.ply`` beside
    ``models_info.json``): its entry's ``symmetries_discrete`` and ``symmetries_continuous``
    (model frame, mm), or an empty dict where there is no such entry. A damaged
    models_info.json is refused."""
    return _entry_symmetries(_bop_entry(path) or {})


def _entry_symmetries(entry: dict) -> dict:
    """A models_info.json entry's non-empty symmetry lists."""
    return {k: entry[k] for k in ("symmetries_discrete", "symmetries_continuous") if entry.get(k)}


def part_symmetries(path: PathLike, mesh: trimesh.Trimesh) -> dict:
    """The symmetries a mesh file's part is evaluated with, BOP style, and where they come
    from (``symmetries_source``): its BOP ``models_info.json`` entry's (``"models_info.json"``,
    see :func:`bop_symmetries`) where it has one, else those :func:`find_symmetries` finds on
    ``mesh`` (``"found"``)."""
    entry = _bop_entry(path)
    if entry is not None:
        return {**_entry_symmetries(entry), "symmetries_source": "models_info.json"}
    return {**find_symmetries(mesh), "symmetries_source": "found"}


def describe_symmetries(symmetries: dict) -> str:
    """``symmetries`` (BOP style) in a few words, e.g. ``"1 discrete, 0 continuous (found)"``."""
    source = symmetries.get("symmetries_source")
    return f"{len(symmetries.get('symmetries_discrete', []))} discrete, {len(symmetries.get('symmetries_continuous', []))} continuous" + (f" ({source})" if source else "")


def _check_binary_stl(p: Path) -> None:
    """Refuse a binary STL cut short or padded: its size must be 84 + 50 bytes per triangle
    its header counts (trimesh would read it as ASCII and fail on the bytes). An ASCII STL
    starts with ``solid`` (after a byte-order mark or spaces; its name may be any text)."""
    if p.suffix.lower() != ".stl":
        return
    size = p.stat().st_size
    with open(p, "rb") as f:
        head = f.read(1024)
    if size < 84:
        return  # trimesh's error
    count = int(np.frombuffer(head[80:84], "<u4")[0])
    expected = 84 + 50 * count
    if size == expected or head.removeprefix(b"\xef\xbb\xbf").lstrip().lower().startswith(b"solid") and b"\0" not in head:
        return
    what = "cut short (in a copy?)" if size < expected else f"{size - expected} bytes longer than that"
    raise InvalidInputError(f"path: {str(p)!r} is a damaged binary STL: its header counts {count} triangles "
                            f"({expected} bytes), the file holds {size} bytes: {what}")


def load_mesh(path: PathLike, *, units: str = "mm") -> trimesh.Trimesh:
    """Load a triangle mesh and scale it to millimetres.

    Parameters
    ----------
    path : str or os.PathLike
        Mesh file in any format trimesh reads (PLY, STL, OBJ, ...).  Scenes
        with several geometries are concatenated into one mesh.
    units : {"mm", "cm", "m", "um", "in"}, optional
        Length unit of the coordinates *stored in the file*; the returned
        mesh is always in millimetres (e.g. ``units="m"`` for the Stanford
        bunny multiplies by 1000, ``"mm"`` for IPD / T-LESS leaves it as is).

    Returns
    -------
    trimesh.Trimesh
        The mesh, processed by trimesh's default loader (exactly duplicated
        vertices with equal normals merged, NaN vertices removed), in mm.

    Raises
    ------
    FileNotFoundError
        If ``path`` does not exist.
    InvalidInputError (a ValueError)
        If ``path`` is a directory, cannot be read as a mesh, is not a
        triangle mesh (e.g. a point cloud) or has no faces, or if ``units``
        is unknown.
    """
    units = length_unit(units)
    p = as_path(path, "path")
    if not p.exists():
        raise FileNotFoundError(f"path: mesh file not found: {str(p)!r}")
    if not p.is_file():
        raise InvalidInputError(f"path: not a regular file: {str(p)!r}")
    _check_binary_stl(p)
    try:
        mesh = trimesh.load(str(p), force="mesh")
    except ImportError as exc:  # trimesh reads some formats (3MF, ...) with packages of its extras
        # trimesh re-raises the import's error from its own module stubs: the name is in the text.
        name = exc.name or (str(exc).split("'")[1] if str(exc).count("'") >= 2 else str(exc))
        raise InvalidInputError(f"path: reading {str(p)!r} needs the Python package {name!r}, which trimesh uses for it and"
                                f" ppf-meam does not install (pip install {name}), or export the mesh as STL or PLY") from exc
    except Exception as exc:  # trimesh raises many different exception types
        raise InvalidInputError(f"path: cannot load {str(p)!r} as a mesh: {exc}") from exc
    if not isinstance(mesh, trimesh.Trimesh):
        raise InvalidInputError(
            f"path: {str(p)!r} is not a triangle mesh (trimesh returned {type(mesh).__name__})"
        )
    if len(mesh.faces) == 0 or len(mesh.vertices) == 0:
        kind = "an empty or unreadable mesh"
        try:
            raw = trimesh.load(str(p))
            if isinstance(raw, trimesh.PointCloud):
                kind = f"a point cloud ({len(raw.vertices)} points, no faces)"
        except Exception as exc:  # noqa: BLE001 - diagnostics only
            logger.debug("%s: re-load for diagnostics failed: %s", p, exc)
        raise InvalidInputError(f"path: {str(p)!r} is {kind}; need a mesh with triangle faces")
    scale = MESH_UNITS[units]
    if scale != 1.0:
        mesh.apply_scale(scale)
    logger.debug("%s: %d vertices, %d faces (x%g to mm)", p, len(mesh.vertices), len(mesh.faces), scale)
    return mesh


def checked_mesh(mesh: Any, name: str) -> trimesh.Trimesh:
    """``mesh`` when it is a triangle mesh ray casting and sampling can take: InvalidInputError
    naming ``name`` for anything else, no faces, faces that index no vertex, non-finite
    vertices or no extent."""
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise InvalidInputError(f"`{name}` must be a non-empty trimesh.Trimesh, got {type(mesh).__name__}{' without faces' if isinstance(mesh, trimesh.Trimesh) else ''}")
    if mesh.faces.min() < 0 or mesh.faces.max() >= len(mesh.vertices) or not np.isfinite(mesh.vertices).all():
        raise InvalidInputError(f"`{name}` has faces that index no vertex (of {len(mesh.vertices)}) or non-finite vertices")
    if not (0 < np.linalg.norm(mesh.extents) < np.inf):
        raise InvalidInputError(f"`{name}` has no finite extent (its vertices span {mesh.extents.tolist()})")
    return mesh


def _merged_copy(mesh: trimesh.Trimesh, merge_digits: int | None = None) -> trimesh.Trimesh:
    """Copy of ``mesh`` with its vertices merged by position only (not by normal or uv), so
    that the faces of a CAD export split at its creases join up."""
    m = trimesh.Trimesh(
        vertices=np.asarray(mesh.vertices, dtype=np.float64).copy(),
        faces=np.asarray(mesh.faces, dtype=np.int64).copy(),
        process=False,
    )
    m.merge_vertices(merge_tex=True, merge_norm=True, digits_vertex=merge_digits)
    return m


def open_border_length(mesh: trimesh.Trimesh) -> float:
    """Total length of the edges that border one face only, once the vertices are merged by
    position: 0 for a closed part (a CAD export's split faces are joined first). An open sheet
    exported with both sides' faces reads as closed: each edge borders two faces."""
    m = _merged_copy(checked_mesh(mesh, "mesh"))
    unique, counts = np.unique(np.asarray(m.edges_sorted, dtype=np.int64), axis=0, return_counts=True)
    border = unique[counts == 1]
    return float(np.linalg.norm(m.vertices[border[:, 0]] - m.vertices[border[:, 1]], axis=1).sum())


def _clean_copy(mesh: trimesh.Trimesh, merge_digits: int | None) -> trimesh.Trimesh:
    """Position-merged, degenerate-free, consistently wound copy of ``mesh``."""
    n_v = len(mesh.vertices)
    m = _merged_copy(mesh, merge_digits)
    n_f = len(m.faces)
    m.update_faces(m.nondegenerate_faces())
    m.update_faces(m.unique_faces())
    m.remove_unreferenced_vertices()
    logger.debug(
        "crease_edges: merged %d -> %d vertices, dropped %d degenerate/duplicate faces",
        n_v, len(m.vertices), n_f - len(m.faces),
    )
    if len(m.faces) == 0:
        raise InvalidInputError("mesh has no non-degenerate faces")
    if not m.is_winding_consistent:
        logger.info("crease_edges: mesh winding is inconsistent; fixing it on a copy")
        trimesh.repair.fix_winding(m)
    return m


def crease_edge_segments(
    mesh: trimesh.Trimesh,
    *,
    min_angle_deg: float = 30.0,
    include_boundary: bool = True,
    merge_digits: int | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Find the sharp (crease), boundary and non-manifold edges of a mesh.

    Parameters
    ----------
    mesh : trimesh.Trimesh
        Triangle mesh; it is not modified.
    min_angle_deg : float, optional
        An edge shared by two faces is a crease if the angle between their
        face normals exceeds this (0 = coplanar; convex and concave edges
        alike).  Must lie in ``[0, 180)``.
    include_boundary : bool, optional
        Also return edges used by exactly one face (open-mesh boundaries).
    merge_digits : int, optional
        Vertices are merged when their coordinates agree after rounding to
        this many decimals (trimesh's ``digits_vertex``); default: trimesh's
        merge tolerance (1e-8).

    Returns
    -------
    vertices : numpy.ndarray
        ``(V, 3)`` float64 vertices of the position-merged mesh.
    edges : numpy.ndarray
        ``(E, 2)`` int64 vertex-index pairs (``edges[:, 0] < edges[:, 1]``,
        rows sorted), the selected edges.  Edges used by three or more faces
        (non-manifold) are always included.

    Raises
    ------
    ValueError
        If ``mesh`` is not a non-empty ``trimesh.Trimesh`` or
        ``min_angle_deg`` is out of range.
    """
    checked_mesh(mesh, "mesh")  # a face index out of range was an IndexError, a negative one wrapped round
    if not (is_number(min_angle_deg) and math.isfinite(min_angle_deg) and 0.0 <= min_angle_deg < 180.0):
        raise InvalidInputError(f"`min_angle_deg` must be in [0, 180), got {min_angle_deg!r}")
    flag(include_boundary, "include_boundary")
    if merge_digits is not None:
        whole(merge_digits, "merge_digits", 0, 15)
    try:
        m = _clean_copy(mesh, merge_digits)
    except ValueError as exc:
        raise InvalidInputError(f"mesh: {exc}") from None

    edges_sorted = np.asarray(m.edges_sorted, dtype=np.int64)  # (3F, 2)
    edges_face = np.asarray(m.edges_face, dtype=np.int64)  # (3F,)
    uniq, inverse, counts = np.unique(edges_sorted, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    selected = np.zeros(len(uniq), dtype=bool)
    if include_boundary:
        selected |= counts == 1
    selected |= counts >= 3
    # manifold edges: angle between the two face normals
    two = np.flatnonzero(counts == 2)
    order = np.argsort(inverse, kind="stable")
    starts = np.concatenate(([0], np.cumsum(counts)[:-1]))
    f0 = edges_face[order[starts[two]]]
    f1 = edges_face[order[starts[two] + 1]]
    normals = np.asarray(m.face_normals, dtype=np.float64)
    cosang = np.clip(np.einsum("ij,ij->i", normals[f0], normals[f1]), -1.0, 1.0)
    angle = np.degrees(np.arccos(cosang))
    selected[two[angle > min_angle_deg]] = True
    n_boundary = int((counts == 1).sum())
    n_nonmanifold = int((counts >= 3).sum())
    logger.debug(
        "crease_edges: %d edges: %d creases > %.1f deg, %d boundary%s, %d non-manifold",
        len(uniq), int((angle > min_angle_deg).sum()), min_angle_deg, n_boundary,
        "" if include_boundary else " (ignored)", n_nonmanifold,
    )
    if n_nonmanifold:
        logger.info("crease_edges: %d non-manifold edges (>= 3 faces) kept as creases", n_nonmanifold)
    return np.asarray(m.vertices, dtype=np.float64), uniq[selected]


def _chains(edges: np.ndarray, vertices: np.ndarray, max_turn_deg: float) -> list[np.ndarray]:
    """Split an edge set into vertex chains (polylines), deterministically.

    Chains end at vertices whose edge-degree is not 2 and at degree-2
    vertices where the polyline turns by more than ``max_turn_deg``.
    Closed loops without such a vertex are returned with their first vertex
    repeated at the end.
    """
    if len(edges) == 0:
        return []
    n_v = int(edges.max()) + 1
    # adjacency lists in sorted order -> deterministic traversal
    both = np.concatenate([edges, edges[:, ::-1]])
    eid = np.concatenate([np.arange(len(edges)), np.arange(len(edges))])
    order = np.lexsort((both[:, 1], both[:, 0]))
    both, eid = both[order], eid[order]
    degree = np.bincount(both[:, 0], minlength=n_v)
    ptr = np.concatenate(([0], np.cumsum(degree)))
    nbr = both[:, 1]
    nbr_e = eid

    is_break = degree != 2
    deg2 = np.flatnonzero(degree == 2)
    if len(deg2) and max_turn_deg < 180.0:
        a = nbr[ptr[deg2]]
        b = nbr[ptr[deg2] + 1]
        d_in = vertices[deg2] - vertices[a]
        d_out = vertices[b] - vertices[deg2]
        ln = np.linalg.norm(d_in, axis=1) * np.linalg.norm(d_out, axis=1)
        cos_turn = np.einsum("ij,ij->i", d_in, d_out) / np.where(ln > 0, ln, 1.0)
        is_break[deg2[cos_turn < math.cos(math.radians(max_turn_deg))]] = True

    used = np.zeros(len(edges), dtype=bool)
    chains: list[np.ndarray] = []

    def walk(start: int, first_edge: int, first_nbr: int) -> np.ndarray:
        path = [start, first_nbr]
        used[first_edge] = True
        cur = first_nbr
        while not is_break[cur] and cur != start:
            nxt = -1
            for k in range(ptr[cur], ptr[cur + 1]):
                if not used[nbr_e[k]]:
                    nxt = k
                    break
            if nxt < 0:
                break
            used[nbr_e[nxt]] = True
            cur = int(nbr[nxt])
            path.append(cur)
        return np.asarray(path, dtype=np.int64)

    # open chains: start from break vertices in index order
    for v in np.flatnonzero(is_break & (degree > 0)).tolist():
        for k in range(ptr[v], ptr[v + 1]):
            if not used[nbr_e[k]]:
                chains.append(walk(v, int(nbr_e[k]), int(nbr[k])))
    # remaining closed loops (all vertices degree 2, no sharp turn)
    for v in range(n_v):
        if degree[v] == 0:
            continue
        for k in range(ptr[v], ptr[v + 1]):
            if not used[nbr_e[k]]:
                chains.append(walk(v, int(nbr_e[k]), int(nbr[k])))
    return chains


def crease_edges(
    mesh: trimesh.Trimesh,
    *,
    min_angle_deg: float = 30.0,
    spacing: float,
    include_boundary: bool = True,
    max_turn_deg: float = 30.0,
    merge_digits: int | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Sample points and unit tangents along the sharp edges of a mesh.

    The selected edges (see :func:`crease_edge_segments`: creases whose
    face-normal angle exceeds ``min_angle_deg``, open-mesh boundary edges and
    non-manifold edges) are joined into polylines ("chains") that end at
    junctions, free ends and corners (turns sharper than ``max_turn_deg``).
    Each chain of length ``L`` gets ``n = max(1, ceil(L / spacing))`` samples
    at arc lengths ``(i + 0.5) * L / n``: uniformly spaced, at most
    ``spacing`` apart, half a step away from the chain ends (so chains that
    meet at a corner never produce duplicate points), and at least one
    sample (the midpoint) per chain however short.  Sampling along chains
    rather than per mesh edge keeps the density uniform on finely tessellated
    curved edges (hole rims, gear teeth), where single edges are much shorter
    than ``spacing``.

    Parameters
    ----------
    mesh : trimesh.Trimesh
        Triangle mesh (not modified).  Vertices are merged by position on a
        copy first, so CAD meshes with per-face vertices work.
    min_angle_deg : float, optional
        Minimum angle between the normals of two adjacent faces for their
        shared edge to be a crease, in ``[0, 180)``.
    spacing : float
        Sampling step along the edges, in mesh units (> 0), e.g.
        ``0.02 * diameter``.
    include_boundary : bool, optional
        Include edges used by only one face (holes / open borders).
    max_turn_deg : float, optional
        A chain is split where consecutive edges turn by more than this
        (``180`` never splits at turns).
    merge_digits : int, optional
        Decimal digits for merging vertices by position (default: trimesh's
        1e-8 tolerance).

    Returns
    -------
    points : numpy.ndarray
        ``(N, 3)`` float32 sample points on the edges.
    tangents : numpy.ndarray
        ``(N, 3)`` float32 unit direction of the mesh edge each sample lies
        on.  The sign is consistent along a chain but otherwise arbitrary:
        treat ``t`` and ``-t`` as equivalent.

    Notes
    -----
    The output is deterministic: chains are traversed from their
    lowest-index end vertex (in the position-merged mesh) in increasing
    vertex order, then closed loops from their lowest-index vertex; samples
    follow in chain order.  Exact duplicate points (possible only with
    degenerate geometry) are removed, keeping the first.

    Raises
    ------
    ValueError
        If ``mesh`` is not a non-empty ``trimesh.Trimesh``, ``spacing`` is not
        a positive finite number, or ``min_angle_deg`` / ``max_turn_deg`` is
        out of range.
    """
    if not (is_number(spacing) and math.isfinite(spacing) and spacing > 0.0):  # "0.1" and True were taken
        raise InvalidInputError(f"`spacing` must be a positive finite number, got {spacing!r}")
    spacing_f = float(spacing)
    if not (is_number(max_turn_deg) and math.isfinite(max_turn_deg) and 0.0 <= max_turn_deg <= 180.0):
        raise InvalidInputError(f"`max_turn_deg` must be in [0, 180], got {max_turn_deg!r}")
    extent = float(np.linalg.norm(checked_mesh(mesh, "mesh").extents))
    if spacing_f < extent * 1e-5:  # 24 million points at 1e-5 of a box, 218 TiB asked for at 1e-12
        raise InvalidInputError(f"`spacing` {spacing!r} is below 1e-5 of the part's size ({extent:g}): too many samples")
    vertices, edges = crease_edge_segments(
        mesh, min_angle_deg=min_angle_deg, include_boundary=include_boundary,
        merge_digits=merge_digits,
    )
    chains = _chains(edges, vertices, max_turn_deg)
    pts: list[np.ndarray] = []
    tans: list[np.ndarray] = []
    for chain in chains:
        p = vertices[chain]
        seg = p[1:] - p[:-1]
        seg_len = np.linalg.norm(seg, axis=1)
        keep = seg_len > 0
        if not keep.any():
            continue
        p0, seg, seg_len = p[:-1][keep], seg[keep], seg_len[keep]
        cum = np.concatenate(([0.0], np.cumsum(seg_len)))
        total = cum[-1]
        n = max(1, math.ceil(total / spacing_f - 1e-9))
        s = (np.arange(n, dtype=np.float64) + 0.5) * (total / n)
        k = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(seg_len) - 1)
        frac = (s - cum[k]) / seg_len[k]
        pts.append(p0[k] + frac[:, None] * seg[k])
        tans.append(seg[k] / seg_len[k][:, None])
    if not pts:
        logger.info("crease_edges: no edges sharper than %.1f deg found", min_angle_deg)
        return np.zeros((0, 3), dtype=np.float32), np.zeros((0, 3), dtype=np.float32)
    points = np.concatenate(pts).astype(np.float32)
    tangents = np.concatenate(tans)
    tangents = (tangents / np.linalg.norm(tangents, axis=1, keepdims=True)).astype(np.float32)
    _, first = np.unique(points, axis=0, return_index=True)
    if len(first) < len(points):
        logger.debug("crease_edges: removed %d exact duplicate samples", len(points) - len(first))
        first.sort()
        points, tangents = points[first], tangents[first]
    logger.debug(
        "crease_edges: %d edges in %d chains -> %d samples (spacing %g)",
        len(edges), len(chains), len(points), spacing_f,
    )
    return points, tangents


def find_symmetries(
    mesh: trimesh.Trimesh, *, tolerance: float = 0.015, share: float = 0.95, max_order: int = 36, samples: int = 3000, seed: int = 0
) -> dict:
    """The rotational symmetries of a part's surface, BOP style (model frame, mm): the turns
    that land at least ``share`` of the surface within ``tolerance`` of D (the diagonal of the
    part's box, as the MEAM model's) of the surface.

    Where a part comes without its symmetries (a plant's own CAD file, T-LESS's re-exported
    meshes), its evaluation still has to know them: a cylinder's pose about its axis, or a
    box's half turns, are no mistakes. ``share`` below 1 lets a detail on less than 5 % of the
    surface (a pin, a latch, a label's relief) leave a symmetry standing, as BOP's T-LESS
    symmetries do; ``share=1`` takes every sample. The defaults give IPD's BOP annotations for
    all ten of its parts in ``../shared/data`` (a 17-tooth sprocket's 16 turns, a capsule's
    axis and its half turn end for end, 3 parts' one half turn, none for 5) and the built-in parts' (the pipe tee's
    half turn; the ridged plate's 3 mm ridges, on 5 % of its surface at 0.025 D, break its
    turns).

    A symmetry maps the surface onto itself, so it keeps its area centroid and its second
    moments: its axis passes through the centroid along one of their principal axes, or
    lies in a plane where two moments are equal. The axes tried are those, the part's tightest
    box's, its largest faces' normals and, in a plane of equal moments, every 7.5 degrees.
    Each is tried with turns of 360 / n degrees, n from ``max_order`` down, the first that
    holds kept; one that also takes turns of 137.5 and 222.5 degrees is a continuous symmetry.
    The discrete turns found are closed into their group (products of symmetries are
    symmetries), those about a continuous axis left out.

    Returns ``{"symmetries_discrete": [16 numbers per 4x4, identity left out],
    "symmetries_continuous": [{"axis": [3], "offset": [3]}]}``, each key only when it has any:
    an empty dict for a part with no symmetry.
    """
    checked_mesh(mesh, "mesh")  # faces, vertices and an extent: all points in one place took minutes
    if not (mesh.area > 0):
        raise InvalidInputError("`mesh` has no area (its faces are all degenerate): no surface to turn")
    whole(seed, "seed", 0, 2**31 - 1)
    for name, value, lo, hi in (("tolerance", tolerance, 1e-4, 0.2), ("share", share, 0.5, 1.0)):
        in_range(value, name, lo, hi)
    whole(max_order, "max_order", 2, 360)
    whole(samples, "samples", 100, 100000)
    from scipy.spatial import cKDTree
    from scipy.spatial.transform import Rotation

    from .evaluation import pose_error

    # Dense samples stand for the surface (a turned sample lands within about half their
    # spacing of one when the turn is a symmetry); fewer are turned.
    dense = np.asarray(mesh.sample(20 * samples, seed=seed), dtype=np.float64)
    probe = np.asarray(mesh.sample(samples, seed=seed + 1), dtype=np.float64)
    centre = dense.mean(axis=0)
    limit = tolerance * float(np.linalg.norm(mesh.extents))
    tree = cKDTree(dense)

    def turn(axis: np.ndarray, angle: float) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3] = Rotation.from_rotvec(axis * angle).as_matrix()
        T[:3, 3] = centre - T[:3, :3] @ centre
        return T

    def is_symmetry(T: np.ndarray) -> bool:
        d = tree.query(probe @ T[:3, :3].T + T[:3, 3], distance_upper_bound=limit)[0]
        return bool(np.mean(d <= limit) >= share)

    def refined(T: np.ndarray) -> np.ndarray:
        """The turn moved onto the true symmetry: point-to-point ICP of the turned samples
        onto the surface (the best rigid fit of the pairs within 3 tolerances)."""
        for _ in range(20):
            d, i = tree.query(probe @ T[:3, :3].T + T[:3, 3], distance_upper_bound=3 * limit)
            ok = np.isfinite(d)
            if ok.sum() < 10:
                return T
            new = trimesh.registration.procrustes(probe[ok], dense[i[ok]], reflection=False, scale=False, return_cost=False)
            done = np.abs(new - T).max() < 1e-6 * max(1.0, limit)
            T = new
            if done:
                break
        return T

    moments, vectors = np.linalg.eigh(np.cov((dense - centre).T))
    axes = list(vectors.T)
    try:
        axes += list(np.asarray(trimesh.bounds.oriented_bounds(mesh)[0])[:3, :3])
    except Exception:  # noqa: BLE001 - a degenerate hull: the moments' axes still stand
        pass
    keys, inverse = np.unique(np.round(mesh.face_normals, 3), axis=0, return_inverse=True)
    by_area = np.bincount(inverse.ravel(), weights=mesh.area_faces)
    axes += list(keys[np.argsort(-by_area)[:8]])
    for i in range(3):
        for j in range(i + 1, 3):
            if abs(moments[i] - moments[j]) <= 0.02 * max(float(moments.max()), 1e-12):
                a, b = vectors[:, i], vectors[:, j]
                axes += [np.cos(t) * a + np.sin(t) * b for t in np.radians(np.arange(0.0, 180.0, 7.5))]
    unique: list[np.ndarray] = []
    for a in axes:
        norm = float(np.linalg.norm(a))
        if norm > 1e-9 and all(abs(np.dot(a, u)) / norm < 0.99995 for u in unique):
            unique.append(np.asarray(a, dtype=np.float64) / norm)

    def same(A: np.ndarray, B: np.ndarray) -> bool:
        # Within 3 degrees: products of refined turns carry their small errors along.
        turned, shifted = pose_error(A, B)
        return turned < 3.0 and shifted < 2 * limit

    def closure(turns: list[np.ndarray]) -> list[np.ndarray]:
        group, frontier = [np.eye(4)], list(turns)
        while frontier and len(group) <= 4 * max_order:
            T = frontier.pop()
            if not any(same(T, G) for G in group):
                group.append(T)
                frontier += [T @ g for g in turns]
        return group

    continuous: list[np.ndarray] = []
    generators: list[np.ndarray] = []
    group = [np.eye(4)]
    for a in unique:
        # An axis the symmetries found so far already turn about (its tightest-box or
        # face-normal twin, or one their products make: a hexagon's six flips from one).
        if any(abs(a @ _turn_axis(C)) > 0.998 for C in continuous):
            continue
        if is_symmetry(turn(a, np.radians(137.5))) and is_symmetry(turn(a, np.radians(222.5))):
            continuous.append(turn(a, np.radians(137.5)))
            continue
        if any(abs(a @ _turn_axis(G)) > 0.998 for G in group[1:]):
            continue
        # The smallest turn of a cyclic group holds even about an axis a little off (the
        # centroid and the moments move with a part's asymmetric details), its larger ones
        # do not: the turn is refined onto the true axis, and then every turn of the group
        # must hold (a part round up to its details takes a small turn without being symmetric).
        for n in [n for n in range(max_order, 1, -1) if is_symmetry(turn(a, 2 * np.pi / n))]:
            T = refined(turn(a, 2 * np.pi / n))
            if abs(pose_error(T, np.eye(4))[0] - 360.0 / n) > 1.0 or abs(_turn_axis(T) @ a) < 0.998:
                continue  # ICP slid to another turn
            if all(is_symmetry(np.linalg.matrix_power(T, k)) for k in range(1, n // 2 + 1)):
                generators.append(T)
                group = closure(generators)
                break
    # A turn about a continuous axis keeps that axis: the continuous symmetry holds it; and
    # half turns across it are one symmetry, up to a turn about it.
    axes_continuous = [_turn_axis(c) for c in continuous]
    discrete = [G for G in group[1:] if not any(np.allclose(G[:3, :3] @ c, c, atol=0.02) for c in axes_continuous) and is_symmetry(G)]
    if continuous:
        discrete = discrete[:1] if discrete and all(abs(_turn_axis(G) @ c) < 0.02 for G in discrete for c in axes_continuous) else discrete
    out: dict = {}
    if discrete:
        out["symmetries_discrete"] = [np.round(G, 9).reshape(16).tolist() for G in discrete]
    if continuous:
        # The axis's point nearest the centroid: (I - R) x = t, x on the axis.
        out["symmetries_continuous"] = [
            {"axis": np.round(_turn_axis(C), 9).tolist(), "offset": np.round(_axis_point(C, centre), 9).tolist()} for C in continuous
        ]
    return out


def _turn_axis(T: np.ndarray) -> np.ndarray:
    """The unit axis of a 4x4 turn (its rotation's)."""
    from scipy.spatial.transform import Rotation

    v = Rotation.from_matrix(T[:3, :3]).as_rotvec()
    return v / max(float(np.linalg.norm(v)), 1e-12)


def _axis_point(T: np.ndarray, near: np.ndarray) -> np.ndarray:
    """The point of a turn's axis nearest ``near`` (the turn's fixed line: (I - R) x = t)."""
    a = _turn_axis(T)
    x = np.linalg.lstsq(np.eye(3) - T[:3, :3], T[:3, 3], rcond=None)[0]
    return x + a * float(a @ (near - x))
