"""Loaders for the Stanford bunny range scans and reference meshes.

The Stanford 3D Scanning Repository "bunny" archive consists of organized
range images captured by a Cyberware 3030MS laser-stripe triangulation
scanner (ASCII PLY, metres), a registration file ``bun.conf`` that brings
every scan into the frame of the reconstructed model ``bun_zipper.ply``, and
the reconstruction itself.

Range-grid layout
-----------------
Each scan header declares ``obj_info num_cols 512`` / ``obj_info num_rows 400``
and an ``element range_grid`` with ``num_rows * num_cols`` entries.  Entry ``k``
of ``range_grid`` is the list of vertex indices measured in grid cell
``(row, col) = divmod(k, num_cols)``, i.e. the grid is stored **row-major**
(column index varies fastest).  :func:`load_range_scan` returns it in exactly
that order, ``grid[row, col]``.  Measured on the bunny scans (scan frame):

* ``col`` is the linear-stage axis: ``x = 0.5 mm * col - 127.5 mm`` exactly,
  plus ``+0.25 mm`` on odd rows (the header's ``is_interlaced 1``).  Column
  neighbours are 0.5 mm apart in x (median 3-D distance 0.56 mm).
* ``row`` runs along the laser stripe: ``y`` *increases* with the row index by
  about 0.7 mm per row (median 3-D distance 0.82 mm between row neighbours,
  including the 0.25 mm interlace shift), so row 0 is the *bottom* of the
  scan, not the top as in image convention.
* ``z`` is depth; the scanner sits at large positive ``z`` and looks along
  ``-z`` (see :data:`BUNNY_VIEW_DIRECTION` and :func:`bunny_sensor_origin`).

With this layout ``cross(grid[r, c+1] - grid[r, c], grid[r+1, c] - grid[r, c])``
(x-step cross y-step) points towards the sensor (+z) on the visible surface.

Registration
------------
``bun.conf`` lines read ``bmesh <file> tx ty tz q0 q1 q2 q3``.  With
``R = quaternion(x=q0, y=q1, z=q2, w=q3)`` the scan-to-model map is
``p_model = R^T p_scan + t``; :func:`load_bunny_registration` returns it as a
4x4 homogeneous matrix ``T_model_scan``.  This convention gives a median
nearest-neighbour distance from the registered scan points to the
``bun_zipper.ply`` vertices of 0.52-0.58 mm (95th percentile < 0.95 mm) for
all eight scans.  Of the seven alternatives (``R`` instead of ``R^T``, ``t``
added before rotating, ``-t``), each gives 3.8-320 mm on at least one of
bun045, bun315, chin and top2 (bun000 is the identity and bun180's rotation
is its own inverse, so those two cannot tell the conventions apart).
"""

from __future__ import annotations

import logging
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, Union

import numpy as np

from ._validate import as_path

__all__ = [
    "BUNNY_SCANS",
    "BUNNY_SENSOR_ORIGIN",
    "BUNNY_VIEW_DIRECTION",
    "PlyElement",
    "PlyHeader",
    "bunny_sensor_origin",
    "load_bunny_registration",
    "load_mesh_vertices",
    "load_range_scan",
    "read_ply_header",
]

logger = logging.getLogger(__name__)

PathLike = Union[str, "os.PathLike[str]"]
Units = Literal["m", "mm"]

#: The eight bunny range scans present in ``stanford_bunny_scans/data``
#: (``ear_back.ply`` and ``top3.ply`` of the original archive are missing,
#: although ``bun.conf`` still lists them).
BUNNY_SCANS: tuple[str, ...] = (
    "bun000.ply",
    "bun045.ply",
    "bun090.ply",
    "bun180.ply",
    "bun270.ply",
    "bun315.ply",
    "chin.ply",
    "top2.ply",
)

#: Unit vector, in every scan's *own* frame, pointing from the scanned
#: surface towards the scanner (the scanner looks along ``-z``).  The object
#: was moved between scans, not the scanner, so this is the same for all
#: scans.  Orienting normals so that ``dot(n, BUNNY_VIEW_DIRECTION) > 0`` is
#: right for all but ~0.1-0.4 % (grazing) cells per scan; orienting them
#: towards :func:`bunny_sensor_origin` is right for all of them.
BUNNY_VIEW_DIRECTION: np.ndarray = np.array([0.0, 0.0, 1.0], dtype=np.float64)
BUNNY_VIEW_DIRECTION.setflags(write=False)

#: Approximate apex (metres, scan frame) of the fan of laser rays, the same
#: for all eight scans.  Every grid row lies on a straight line in the ``y-z``
#: plane (rms 6-60 um); these lines fan out from about ``(y, z) = (0.17, 1.3)``
#: (row 0 tilted ~7 deg upwards, row ~220 horizontal, row 399 ~5 deg
#: downwards), but do not meet in one point exactly (apex fits range over
#: ``z = 1.23..1.53`` m, ``y = 0.167..0.181`` m per scan).  The scanner is
#: orthographic in ``x`` (the object moves on a linear stage), so the ``x``
#: component is meaningless and set to 0; :func:`bunny_sensor_origin` returns
#: per-point origins with the point's own ``x``.
BUNNY_SENSOR_ORIGIN: np.ndarray = np.array([0.0, 0.17, 1.3], dtype=np.float64)
BUNNY_SENSOR_ORIGIN.setflags(write=False)

_UNIT_SCALE: dict[str, float] = {"m": 1.0, "mm": 1000.0}

_PLY_SCALAR_TYPES: frozenset[str] = frozenset(
    {
        "char", "uchar", "short", "ushort", "int", "uint", "float", "double",
        "int8", "uint8", "int16", "uint16", "int32", "uint32", "float32", "float64",
    }
)


def _unit_scale(units: str) -> float:
    try:
        return _UNIT_SCALE[units.strip().lower() if isinstance(units, str) else units]  # any case, as the rest of the package reads units
    except (KeyError, TypeError):
        raise ValueError(
            f"units must be one of {sorted(_UNIT_SCALE)}, got {units!r}"
        ) from None


def _existing_file(path: PathLike, argname: str) -> Path:
    p = as_path(path, argname)
    if not p.exists():
        raise FileNotFoundError(f"{argname}: file not found: {str(p)!r}")
    if not p.is_file():
        raise ValueError(f"{argname}: not a regular file: {str(p)!r}")
    return p


@dataclass
class PlyElement:
    """One ``element`` declaration of a PLY header.

    Attributes
    ----------
    name : str
        Element name, e.g. ``"vertex"`` or ``"range_grid"``.
    count : int
        Number of items declared.
    properties : list of tuple
        ``(name, is_list)`` per property, in file order.
    """

    name: str
    count: int
    properties: list[tuple[str, bool]] = field(default_factory=list)

    @property
    def has_list(self) -> bool:
        """Whether any property is a list property."""
        return any(is_list for _, is_list in self.properties)

    def property_index(self, name: str) -> int:
        """Position of property ``name`` in this element (``ValueError`` if absent)."""
        for i, (pname, _) in enumerate(self.properties):
            if pname == name:
                return i
        raise ValueError(
            f"PLY element {self.name!r} has no property {name!r} "
            f"(properties: {[p for p, _ in self.properties]})"
        )


@dataclass
class PlyHeader:
    """Parsed PLY header.

    Attributes
    ----------
    format : str
        ``"ascii"``, ``"binary_little_endian"`` or ``"binary_big_endian"``.
    elements : list of PlyElement
        Element declarations in file order.
    obj_info : dict of str to str
        ``obj_info <key> <value>`` lines (the value is the rest of the line).
    comments : list of str
        ``comment`` lines.
    body_offset : int
        Byte offset of the first byte after the ``end_header`` line.
    """

    format: str
    elements: list[PlyElement]
    obj_info: dict[str, str]
    comments: list[str]
    body_offset: int

    def element(self, name: str) -> PlyElement:
        """Return element ``name`` (``ValueError`` if the header lacks it)."""
        for el in self.elements:
            if el.name == name:
                return el
        raise ValueError(
            f"PLY header has no element {name!r} "
            f"(elements: {[e.name for e in self.elements]})"
        )

    def obj_info_int(self, key: str) -> int:
        """Integer value of ``obj_info <key>`` (``ValueError`` if absent or not an int)."""
        if key not in self.obj_info:
            raise ValueError(f"PLY header has no 'obj_info {key}' line")
        try:
            return int(self.obj_info[key].split()[0])
        except (ValueError, IndexError):
            raise ValueError(
                f"PLY header 'obj_info {key}' is not an integer: {self.obj_info[key]!r}"
            ) from None


def _parse_ply_header(raw: bytes, source: str) -> PlyHeader:
    if not raw.startswith(b"ply"):
        raise ValueError(f"{source}: not a PLY file (missing 'ply' magic)")
    m = re.search(rb"^end_header[ \t]*\r?\n", raw, flags=re.MULTILINE)
    if m is None:
        # tolerate a file that ends right after end_header without a newline
        m = re.search(rb"^end_header[ \t]*\r?\n?\Z", raw, flags=re.MULTILINE)
    if m is None:
        raise ValueError(f"{source}: PLY header has no 'end_header' line")
    header_text = raw[: m.start()].decode("ascii", errors="replace")
    fmt: str | None = None
    elements: list[PlyElement] = []
    obj_info: dict[str, str] = {}
    comments: list[str] = []
    for lineno, line in enumerate(header_text.splitlines()[1:], start=2):
        line = line.strip()
        if not line:
            continue
        parts = line.split()
        key = parts[0]
        if key == "format":
            if len(parts) < 2:
                raise ValueError(f"{source}:{lineno}: malformed 'format' line: {line!r}")
            fmt = parts[1]
        elif key == "comment":
            comments.append(line[len("comment"):].strip())
        elif key == "obj_info":
            if len(parts) >= 2:
                obj_info[parts[1]] = " ".join(parts[2:])
        elif key == "element":
            if len(parts) != 3:
                raise ValueError(f"{source}:{lineno}: malformed 'element' line: {line!r}")
            try:
                count = int(parts[2])
            except ValueError:
                raise ValueError(
                    f"{source}:{lineno}: element count is not an integer: {line!r}"
                ) from None
            if count < 0:
                raise ValueError(f"{source}:{lineno}: negative element count: {line!r}")
            elements.append(PlyElement(parts[1], count))
        elif key == "property":
            if not elements:
                raise ValueError(f"{source}:{lineno}: 'property' before any 'element'")
            if len(parts) == 3 and parts[1] in _PLY_SCALAR_TYPES:
                elements[-1].properties.append((parts[2], False))
            elif (
                len(parts) == 5
                and parts[1] == "list"
                and parts[2] in _PLY_SCALAR_TYPES
                and parts[3] in _PLY_SCALAR_TYPES
            ):
                elements[-1].properties.append((parts[4], True))
            else:
                raise ValueError(f"{source}:{lineno}: malformed 'property' line: {line!r}")
        else:
            logger.debug("%s:%d: ignoring unknown PLY header line %r", source, lineno, line)
    if fmt is None:
        raise ValueError(f"{source}: PLY header has no 'format' line")
    return PlyHeader(fmt, elements, obj_info, comments, m.end())


def read_ply_header(path: PathLike) -> PlyHeader:
    """Parse the header of a PLY file.

    Parameters
    ----------
    path : str or os.PathLike
        PLY file.

    Returns
    -------
    PlyHeader
        Format, element declarations, ``obj_info`` entries and comments.

    Raises
    ------
    FileNotFoundError
        If ``path`` does not exist.
    ValueError
        If ``path`` is not a PLY file or its header is malformed.
    """
    p = _existing_file(path, "path")
    with open(p, "rb") as fh:
        chunk = fh.read(1 << 16)
        while b"end_header" not in chunk:
            more = fh.read(1 << 16)
            if not more:
                break
            chunk += more
    return _parse_ply_header(chunk, f"path: {str(p)!r}")


def _list_length(token: bytes) -> int:
    n = int(token)
    if n < 0:
        raise ValueError(f"a list length of {n}")
    return n


def _vertex_index(token: bytes) -> int:
    i = int(token)
    if not 0 <= i < 2**62:
        raise ValueError(f"a vertex index of {i}")
    return i


def _walk_element(
    tokens: list[bytes], pos: int, el: PlyElement, pick: int | None = None
) -> tuple[int, np.ndarray | None, int]:
    """Walk ``el.count`` ASCII items of an element that has list properties.

    Parameters
    ----------
    tokens : list of bytes
        Whitespace-separated body tokens.
    pos : int
        Index of the element's first token.
    el : PlyElement
        Element declaration.
    pick : int, optional
        Index of a list property whose first entry is collected per item
        (``-1`` for an empty list).

    Returns
    -------
    end : int
        Index of the first token after the element.
    first : numpy.ndarray or None
        ``(el.count,)`` int64 first entries of list property ``pick``.
    n_multi : int
        Number of items whose ``pick`` list has more than one entry.

    Raises
    ------
    IndexError
        If the tokens end inside the element.
    ValueError
        If a list length or picked entry is not an integer.
    """
    if el.count > len(tokens) - pos:  # each item takes a token at least: said before allocating for a huge count
        raise IndexError("tokens end inside the element")
    first = np.full(el.count, -1, dtype=np.int64)
    n_multi = 0
    if pick is not None and len(el.properties) == 1:
        # fast path: a single list property, e.g. range_grid's vertex_indices
        out: list[int] = [-1] * el.count
        for k in range(el.count):
            n = _list_length(tokens[pos])
            if n:
                out[k] = _vertex_index(tokens[pos + 1])
                if n > 1:
                    n_multi += 1
            pos += 1 + n
        if pos > len(tokens):
            raise IndexError("tokens end inside the element")
        first[:] = out
        return pos, first, n_multi
    pick_j = -1 if pick is None else pick
    for k in range(el.count):
        for j, (_, is_list) in enumerate(el.properties):
            if is_list:
                n = _list_length(tokens[pos])
                if n and j == pick_j:
                    first[k] = _vertex_index(tokens[pos + 1])
                    if n > 1:
                        n_multi += 1
                pos += 1 + n
            else:
                pos += 1
    if pos > len(tokens):
        raise IndexError("tokens end inside the element")
    return pos, (first if pick is not None else None), n_multi


def load_range_scan(path: PathLike, *, units: Units = "m") -> np.ndarray:
    """Load an organized Stanford/Cyberware range scan (ASCII PLY with a ``range_grid``).

    Parameters
    ----------
    path : str or os.PathLike
        ASCII PLY file whose header has ``obj_info num_cols`` / ``obj_info
        num_rows``, an ``element vertex`` with (at least) scalar ``x y z``
        properties and an ``element range_grid`` of ``num_rows * num_cols``
        vertex-index lists.
    units : {"m", "mm"}, optional
        Units of the returned coordinates; the bunny files are in metres.

    Returns
    -------
    numpy.ndarray
        ``(num_rows, num_cols, 3)`` float32 array; ``grid[row, col]`` is the
        point measured in range-grid cell ``row * num_cols + col`` and NaN
        where the cell is empty.  For the bunny scans the column index runs
        along +x (0.5 mm per column) and the row index along +y (about 0.7
        mm per row), see the module docstring.  If a cell lists several
        vertices, the first one is used.

    Raises
    ------
    FileNotFoundError
        If ``path`` does not exist.
    ValueError
        If ``path`` is not an ASCII PLY range scan, lacks ``num_rows`` /
        ``num_cols`` / ``x y z`` / ``range_grid``, its counts do not match
        the data, a cell references a missing vertex, or ``units`` is unknown.
    """
    scale = _unit_scale(units)
    p = _existing_file(path, "path")
    source = str(p)
    raw = p.read_bytes()
    header = _parse_ply_header(raw, f"path: {source!r}")
    if header.format != "ascii":
        raise ValueError(
            f"path: {source!r} is PLY format {header.format!r}; only ASCII range scans are supported"
        )
    try:
        num_rows = header.obj_info_int("num_rows")
        num_cols = header.obj_info_int("num_cols")
        if num_rows <= 0 or num_cols <= 0:
            raise ValueError(
                f"path: {source!r} has invalid grid size num_rows={num_rows}, num_cols={num_cols}"
            )
        vertex_el = header.element("vertex")
        grid_el = header.element("range_grid")
        if grid_el.count != num_rows * num_cols:
            raise ValueError(
                f"path: {source!r}: range_grid has {grid_el.count} cells, expected "
                f"num_rows*num_cols = {num_rows}*{num_cols} = {num_rows * num_cols}"
            )
        if vertex_el.has_list:
            raise ValueError(f"path: {source!r}: list properties in 'vertex' are not supported")
        ix, iy, iz = (vertex_el.property_index(c) for c in ("x", "y", "z"))
        grid_props = grid_el.properties
        if not any(is_list for _, is_list in grid_props):
            raise ValueError(f"path: {source!r}: range_grid has no list property")
        list_prop = next(i for i, (_, is_list) in enumerate(grid_props) if is_list)
    except ValueError as exc:
        msg = str(exc)
        if msg.startswith("path:"):
            raise
        raise ValueError(f"path: {source!r}: {msg}") from None

    tokens = raw[header.body_offset:].split()
    pos = 0
    vertices: np.ndarray | None = None
    cell_vertex: np.ndarray | None = None
    n_multi = 0
    for el in header.elements:
        if el is vertex_el:
            nprop = len(el.properties)
            n_tok = el.count * nprop
            if pos + n_tok > len(tokens):
                raise ValueError(
                    f"path: {source!r}: file ends inside the vertex element "
                    f"({el.count} vertices declared)"
                )
            try:
                vals = np.array(tokens[pos:pos + n_tok], dtype=np.float64)
            except ValueError as exc:
                raise ValueError(f"path: {source!r}: non-numeric vertex data ({exc})") from None
            vals = vals.reshape(el.count, nprop)
            vertices = vals[:, [ix, iy, iz]]
            finite = np.isfinite(vertices * scale).all(axis=1)
            if not finite.all():
                raise ValueError(f"path: {source!r}: vertex {int(np.flatnonzero(~finite)[0])} is not finite (an empty cell has no vertex)")
            pos += n_tok
        elif el is grid_el or el.has_list:
            try:
                pos, first, n = _walk_element(tokens, pos, el, list_prop if el is grid_el else None)
            except IndexError:
                raise ValueError(
                    f"path: {source!r}: file ends inside element {el.name!r} "
                    f"({el.count} items declared)"
                ) from None
            except ValueError as exc:
                raise ValueError(
                    f"path: {source!r}: malformed list data in element {el.name!r} ({exc})"
                ) from None
            if el is grid_el:
                cell_vertex, n_multi = first, n
        else:
            pos += el.count * len(el.properties)
        if pos > len(tokens):
            raise ValueError(f"path: {source!r}: file ends inside element {el.name!r}")
    assert vertices is not None and cell_vertex is not None
    if pos < len(tokens):  # the header's counts do not describe the body: its cells would be read wrongly
        raise ValueError(f"path: {source!r}: {len(tokens) - pos} values after the last element (the header's counts do not match the data)")
    valid = cell_vertex >= 0
    if valid.any() and int(cell_vertex[valid].max()) >= len(vertices):
        raise ValueError(
            f"path: {source!r}: range_grid references vertex {int(cell_vertex[valid].max())} "
            f"but only {len(vertices)} vertices are declared"
        )
    if n_multi:
        logger.debug("%s: %d grid cells list more than one vertex; first one used", source, n_multi)
    grid = np.full((num_rows * num_cols, 3), np.nan, dtype=np.float32)
    grid[valid] = (vertices[cell_vertex[valid]] * scale).astype(np.float32)
    logger.debug(
        "%s: %d x %d grid, %d vertices, %d valid cells",
        source, num_rows, num_cols, len(vertices), int(valid.sum()),
    )
    return grid.reshape(num_rows, num_cols, 3)


def _quat_xyzw_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrix of the (x, y, z, w) quaternion ``q`` (normalized here)."""
    norm = float(np.linalg.norm(q))
    if not np.isfinite(norm) or norm < 1e-12:
        raise ValueError(f"degenerate quaternion {q.tolist()}")
    x, y, z, w = q / norm
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ],
        dtype=np.float64,
    )


def load_bunny_registration(conf_path: PathLike, *, units: Units = "m") -> dict[str, np.ndarray]:
    """Read the ground-truth scan registration from a Stanford ``.conf`` file.

    Parameters
    ----------
    conf_path : str or os.PathLike
        ``bun.conf``; lines ``bmesh <file> tx ty tz q0 q1 q2 q3`` are used,
        ``camera`` (the viewer's camera, unrelated to the scanner) and other
        lines are ignored.
    units : {"m", "mm"}, optional
        Units of the translation (must match the units the scans are loaded in).

    Returns
    -------
    dict of str to numpy.ndarray
        Scan file name (e.g. ``"bun000.ply"``) -> 4x4 float64 ``T_model_scan``
        with ``p_model = T[:3, :3] @ p_scan + T[:3, 3]``, where
        ``T[:3, :3] = R^T``, ``R = quaternion(x=q0, y=q1, z=q2, w=q3)`` and
        ``T[:3, 3] = (tx, ty, tz)``.  Every ``bmesh`` line is included, also
        those whose scan file is missing (``top3.ply``, ``ear_back.ply``).

    Raises
    ------
    FileNotFoundError
        If ``conf_path`` does not exist.
    ValueError
        If a ``bmesh`` line is malformed, the file has no ``bmesh`` line, or
        ``units`` is unknown.
    """
    scale = _unit_scale(units)
    p = _existing_file(conf_path, "conf_path")
    out: dict[str, np.ndarray] = {}
    with open(p, encoding="ascii", errors="replace") as fh:
        for lineno, line in enumerate(fh, start=1):
            parts = line.split()
            if not parts or parts[0] != "bmesh":
                if parts and parts[0] not in ("camera", "#"):
                    logger.debug("%s:%d: ignoring line %r", p, lineno, line.strip())
                continue
            if len(parts) != 9:
                raise ValueError(
                    f"conf_path: {str(p)!r} line {lineno}: expected "
                    f"'bmesh <file> tx ty tz q0 q1 q2 q3', got {line.strip()!r}"
                )
            try:
                vals = np.array([float(v) for v in parts[2:]], dtype=np.float64)
                rot = _quat_xyzw_to_matrix(vals[3:7])
            except ValueError as exc:
                raise ValueError(
                    f"conf_path: {str(p)!r} line {lineno}: bad numbers in {line.strip()!r} ({exc})"
                ) from None
            if not np.isfinite(vals[:3] * scale).all():
                raise ValueError(f"conf_path: {str(p)!r} line {lineno}: the translation must be finite numbers, got {line.strip()!r}")
            t_model_scan = np.eye(4, dtype=np.float64)
            t_model_scan[:3, :3] = rot.T
            t_model_scan[:3, 3] = vals[:3] * scale
            if parts[1] in out:
                logger.warning("%s:%d: duplicate bmesh entry for %s; last one kept", p, lineno, parts[1])
            out[parts[1]] = t_model_scan
    if not out:
        raise ValueError(f"conf_path: {str(p)!r} contains no 'bmesh' lines")
    return out


def bunny_sensor_origin(points: np.ndarray | None = None, *, units: Units = "m") -> np.ndarray:
    """Scanner position in a bunny scan's own frame (identical for all scans).

    The Cyberware 3030MS is a laser-stripe scanner: the object moves on a
    linear stage along ``x`` (orthographic in ``x``, 0.5 mm per grid column)
    while a fan of laser rays in the ``y-z`` plane, with apex near
    ``(y, z) = (0.17, 1.3) m`` (see :data:`BUNNY_SENSOR_ORIGIN`), measures
    depth; the scanner looks along ``-z``.  The object was moved between
    scans, the scanner was not, so the origin is the same in every scan's own
    frame.  On all eight scans, normals computed from grid neighbours as
    ``cross(grid[r, c+1] - grid[r, c], grid[r+1, c] - grid[r, c])`` satisfy
    ``dot(n, origin - p) > 0`` for every valid cell, whereas the constant
    direction ``+z`` (:data:`BUNNY_VIEW_DIRECTION`) misclassifies 10-116
    grazing cells per scan (out of 30k-40k).

    Parameters
    ----------
    points : numpy.ndarray, optional
        ``(..., 3)`` scan-frame points.  If given, one origin per point is
        returned, ``(x_point, 0.17, 1.3)`` in metres, i.e. the apex of the
        laser fan the point was measured with (orthographic in ``x``).
    units : {"m", "mm"}, optional
        Units of ``points`` and of the result.

    Returns
    -------
    numpy.ndarray
        float64 ``(3,)`` origin (with ``x = 0``) if ``points`` is None, else
        an array shaped like ``points``.

    Raises
    ------
    ValueError
        If ``points`` does not have a last dimension of 3 or ``units`` is unknown.
    """
    scale = _unit_scale(units)
    origin = BUNNY_SENSOR_ORIGIN * scale
    if points is None:
        return origin.copy()
    pts = np.asarray(points)
    if pts.ndim == 0 or pts.shape[-1] != 3:
        raise ValueError(f"points must have shape (..., 3), got {pts.shape}")
    out = np.broadcast_to(origin, pts.shape).astype(np.float64, copy=True)
    out[..., 0] = pts[..., 0]
    return out


def load_mesh_vertices(
    path: PathLike, *, units: Units = "m", drop_unreferenced: bool = False
) -> tuple[np.ndarray, np.ndarray]:
    """Load the vertices and vertex normals of a mesh (e.g. ``bun_zipper.ply``).

    Parameters
    ----------
    path : str or os.PathLike
        Mesh file readable by trimesh.  The mesh is loaded without
        processing, so vertex ``i`` is the file's vertex ``i``.
    units : {"m", "mm"}, optional
        Scale applied to the file coordinates: ``"m"`` keeps them, ``"mm"``
        multiplies by 1000 (the bunny files are in metres).
    drop_unreferenced : bool, optional
        If True, drop vertices used by no face (they have no normal).
        ``bun_zipper.ply`` has 1113 such vertices among its 35947.  Default
        False keeps the file's vertex indexing.

    Returns
    -------
    points : numpy.ndarray
        ``(N, 3)`` float32 vertex positions.
    normals : numpy.ndarray
        ``(N, 3)`` float32 unit vertex normals (area-weighted face normals as
        computed by trimesh, outward for a consistently wound mesh such as
        ``bun_zipper.ply``); vertices used by no face get a zero normal
        unless ``drop_unreferenced`` is set.

    Raises
    ------
    FileNotFoundError
        If ``path`` does not exist.
    ValueError
        If the file cannot be read as a triangle mesh, has no vertices or
        faces, or ``units`` is unknown.
    """
    import trimesh

    scale = _unit_scale(units)
    p = _existing_file(path, "path")
    try:
        mesh = trimesh.load(str(p), force="mesh", process=False)
    except Exception as exc:  # trimesh raises many exception types
        raise ValueError(f"path: cannot load {str(p)!r} as a mesh: {exc}") from exc
    if not isinstance(mesh, trimesh.Trimesh):
        raise ValueError(f"path: {str(p)!r} is not a triangle mesh (got {type(mesh).__name__})")
    if len(mesh.vertices) == 0 or len(mesh.faces) == 0:
        raise ValueError(
            f"path: {str(p)!r} has {len(mesh.vertices)} vertices and {len(mesh.faces)} faces; "
            "need a non-empty triangle mesh"
        )
    from .mesh import checked_mesh

    checked_mesh(mesh, f"path {str(p)!r}")  # a face index out of range wrapped round in numpy
    points = (np.asarray(mesh.vertices, dtype=np.float64) * scale).astype(np.float32)
    normals = np.asarray(mesh.vertex_normals, dtype=np.float64)
    referenced = np.zeros(len(points), dtype=bool)
    referenced[np.asarray(mesh.faces).ravel()] = True
    n_unref = int((~referenced).sum())
    if n_unref:
        logger.info(
            "%s: %d of %d vertices are used by no face%s",
            p, n_unref, len(points), " (dropped)" if drop_unreferenced else " (zero normals)",
        )
        if drop_unreferenced:
            points, normals = points[referenced], normals[referenced]
    norm = np.linalg.norm(normals, axis=1, keepdims=True)
    normals = np.where(norm > 0, normals / np.where(norm > 0, norm, 1.0), 0.0).astype(np.float32)
    logger.debug("%s: %d vertices, %d faces", p, len(points), len(mesh.faces))
    return points, normals
