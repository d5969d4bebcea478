"""Input validation shared by the public API: clear, typed errors that name the argument."""

from __future__ import annotations

import os
import stat
from pathlib import Path
from collections.abc import Callable, Iterable
from typing import Any

import numpy as np

from ._core import InvalidInputError

__all__ = ["InvalidInputError", "LENGTH_UNITS", "length_unit", "as_intrinsics", "as_points", "as_matrix", "as_pose", "as_rigid", "as_cloud", "positive", "fraction", "as_threads", "whole", "flag", "as_path", "as_input_file", "special_file", "as_generator", "finite_rows", "in_range", "is_number", "real_value", "check_levels", "check_gray"]


#: The length units a model, mesh, scene or camera file may be in, and their size in mm.
LENGTH_UNITS: dict[str, float] = {"mm": 1.0, "cm": 10.0, "m": 1000.0, "um": 1e-3, "in": 25.4}


def length_unit(value: Any, name: str = "units") -> str:
    """``value`` as one of :data:`LENGTH_UNITS`' names, read in any case and spacing ("MM" is
    "mm", so that a model and a scene written apart agree), or InvalidInputError naming ``name``."""
    unit = value.strip().lower() if isinstance(value, str) else None
    if unit not in LENGTH_UNITS:
        raise InvalidInputError(f"`{name}` must be a length unit, one of {sorted(LENGTH_UNITS)} (any case), got {value!r}")
    return unit


def finite_rows(a: np.ndarray) -> np.ndarray:
    """Mask of the (..., 3) vectors with three finite components: a point or direction that
    is there. Component by component, several times faster than ``isfinite(a).all(-1)``."""
    return np.isfinite(a[..., 0]) & np.isfinite(a[..., 1]) & np.isfinite(a[..., 2])


def _describe(a: Any) -> str:
    if isinstance(a, np.ndarray):
        return f"array of shape {a.shape} and dtype {a.dtype}"
    return f"{type(a).__name__}"


def as_points(a: Any, name: str, *, allow_empty: bool = False, allow_nan: bool = False) -> np.ndarray:
    """An (N, 3) float32 C-contiguous array, or InvalidInputError naming `name`."""
    if not isinstance(a, np.ndarray):
        try:
            a = np.asarray(a)
        except Exception as e:  # noqa: BLE001 - anything numpy cannot read is bad input
            raise InvalidInputError(f"`{name}` must be an (N, 3) array of floats, got {_describe(a)}") from e
    if a.ndim != 2 or a.shape[1] != 3:
        raise InvalidInputError(f"`{name}` must be an (N, 3) array of floats, got {_describe(a)}")
    if not (np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer)):
        raise InvalidInputError(f"`{name}` must hold floats, got dtype {a.dtype}")
    if a.shape[0] == 0 and not allow_empty:
        raise InvalidInputError(f"`{name}` is empty: needs at least one point")
    out = np.ascontiguousarray(a, dtype=np.float32)
    if not allow_nan and out.size and not np.isfinite(out).all():
        bad = int((~finite_rows(out)).sum())
        raise InvalidInputError(f"`{name}` holds {bad} non-finite rows (NaN or inf); drop invalid points first")
    return out


def as_directions(a: Any, name: str, n: int) -> np.ndarray:
    """Unit-length-able (N, 3) directions matching `n` points."""
    d = as_points(a, name, allow_empty=n == 0)
    if d.shape[0] != n:
        raise InvalidInputError(f"`{name}` needs one direction per point: expected {n} rows, got {d.shape[0]}")
    lengths = np.linalg.norm(d, axis=1)
    if n and (lengths < 1e-6).any():
        raise InvalidInputError(f"`{name}` holds {int((lengths < 1e-6).sum())} zero-length directions (first at row {int(np.argmax(lengths < 1e-6))})")
    return d


def as_cloud(a: Any, name: str) -> np.ndarray:
    """An organized (H, W, 3) float32 cloud; NaN marks missing data."""
    if not isinstance(a, np.ndarray) or a.ndim != 3 or a.shape[2] != 3:
        raise InvalidInputError(f"`{name}` must be an organized (H, W, 3) array, got {_describe(a)}")
    if not np.issubdtype(a.dtype, np.floating):
        raise InvalidInputError(f"`{name}` must hold floats (NaN = no data), got dtype {a.dtype}")
    if a.shape[0] == 0 or a.shape[1] == 0:
        raise InvalidInputError(f"`{name}` is empty: shape {a.shape}")
    return np.ascontiguousarray(a, dtype=np.float32)


def check_levels(img: np.ndarray, name: str) -> None:
    """An image's levels: uint8, or float in [0, 1] (a float image of 0-255 levels would read as
    all white: no edges, no poses), finite; else InvalidInputError naming `name`."""
    if img.dtype == np.uint8:
        return
    if not np.issubdtype(img.dtype, np.floating):
        raise InvalidInputError(f"`{name}` must be uint8 or float in [0, 1], got dtype {img.dtype}")
    if not np.isfinite(img).all():
        raise InvalidInputError(f"`{name}` holds NaN or infinite values")
    if float(img.min()) < 0 or float(img.max()) > 1 + 1e-6:
        raise InvalidInputError(f"`{name}` is float, so its levels must lie in [0, 1] (got {float(img.min()):g} to {float(img.max()):g}); pass uint8 for 0-255")


def check_gray(gray: Any, name: str = "gray") -> None:
    """A non-empty (H, W) gray image of uint8 or float levels in [0, 1] (what an edge detector
    takes), or InvalidInputError naming `name`."""
    if not isinstance(gray, np.ndarray) or gray.ndim != 2 or gray.size == 0:
        raise InvalidInputError(f"`{name}` must be a non-empty (H, W) gray image, got {getattr(gray, 'shape', type(gray))}")
    check_levels(gray, name)


def as_matrix(a: Any, name: str, shape: tuple[int, ...]) -> np.ndarray:
    """A C-contiguous float64 array of ``shape`` (any array of as many numbers is reshaped),
    finite and real, or InvalidInputError naming `name`."""
    what = " x ".join(map(str, shape))
    try:
        raw = np.asarray(a)
        if raw.dtype == object or not (np.issubdtype(raw.dtype, np.number) or raw.dtype == bool) or np.iscomplexobj(raw):
            raise TypeError
        m = np.array(raw, dtype=np.float64)
    except (TypeError, ValueError):
        raise InvalidInputError(f"`{name}` must be {what} real numbers, got {_describe(a)}") from None
    if m.size != int(np.prod(shape)):
        raise InvalidInputError(f"`{name}` must be {what} numbers, got {_describe(m)}")
    if not np.isfinite(m).all():
        raise InvalidInputError(f"`{name}` holds NaN or inf")
    return np.ascontiguousarray(m.reshape(shape))


def as_pose(a: Any, name: str) -> np.ndarray:
    """A 4x4 float64 matrix (finite), or its 16 numbers row by row (a flat list or array, as a
    file holds them)."""
    if getattr(a, "shape", (4, 4)) not in ((4, 4), (16,)):
        raise InvalidInputError(f"`{name}` must be a 4x4 matrix, got {_describe(a)}")
    return as_matrix(a, name, (4, 4))


#: How far a rigid transform's rotation may be from orthonormal (largest entry of R^T R - I):
#: a calibration written with 4 decimals is about 1e-4 off; a shear or a scale is far more.
RIGID_TOLERANCE = 1e-3


def as_intrinsics(a: Any, name: str = "K") -> np.ndarray:
    """A camera matrix [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0 (9 numbers in any
    shape, row by row), float64: a transposed K (cx, cy in the last row) or an uncalibrated one
    (zeros) would project every point wrong with no error."""
    K = as_matrix(a, name, (3, 3))
    if not (K[0, 0] > 0 and K[1, 1] > 0 and K[1, 0] == 0 and K[2, 0] == 0 and K[2, 1] == 0 and K[2, 2] == 1):
        transposed = K[0, 2] == 0 and K[1, 2] == 0 and (K[2, 0] or K[2, 1])
        raise InvalidInputError(f"`{name}` must be calibrated intrinsics [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0, got {K.tolist()}"
                                + (" (transposed?)" if transposed else ""))
    return K


def as_rigid(a: Any, name: str) -> np.ndarray:
    """A 4x4 float64 rigid transform (rotation, translation, last row 0 0 0 1), its rotation
    replaced by the nearest exact one: calibration files carry rounded entries."""
    m = as_pose(a, name).copy()
    R = m[:3, :3]
    off = float(np.abs(R.T @ R - np.eye(3)).max())
    det = float(np.linalg.det(R))
    why = (f"its last row is {m[3].tolist()}, not [0, 0, 0, 1]" if not np.allclose(m[3], [0, 0, 0, 1], atol=1e-9)
           else f"its rotation is a reflection (determinant {det:.3f})" if det <= 0
           else f"its rotation is {off:.1e} off orthonormal (R^T R - I; at most {RIGID_TOLERANCE:.0e} accepted)" if off > RIGID_TOLERANCE
           else "")
    if why:
        raise InvalidInputError(f"`{name}` must be a 4x4 rigid transform: {why}")
    if off > 1e-12:  # an exact rotation stays bit for bit as given
        U, _, Vt = np.linalg.svd(R)
        m[:3, :3] = U @ Vt
    return m


def is_number(v: Any) -> bool:
    """A real number (an int or float, numpy's too), not a bool or a string that reads as one."""
    return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, (bool, np.bool_))


def as_path(path: Any, name: str) -> Path:
    """A file path (str or os.PathLike), or InvalidInputError naming `name`."""
    if not isinstance(path, (str, os.PathLike)):
        raise InvalidInputError(f"`{name}` must be a file path (str or os.PathLike), got {type(path).__name__}")
    return Path(path)


def special_file(path: Path) -> bool:
    """Whether a pipe, device or socket (or a link to one) is at ``path``: neither a regular
    file nor a folder. False where nothing can be found there (missing, unreadable, a name too
    long): the reader's or writer's own error says which."""
    try:
        mode = os.stat(path).st_mode
    except OSError:
        return False
    return not (stat.S_ISREG(mode) or stat.S_ISDIR(mode))


def as_input_file(path: Any, name: str) -> Path:
    """``as_path``, refusing a pipe, device or socket there (reading one blocks for ever, or
    reads /dev/zero until memory runs out); a missing file is left to the reader's own error."""
    p = as_path(path, name)
    if special_file(p):
        raise InvalidInputError(f"`{name}`: {p} is not a regular file (a pipe or device, whose read may block): write it to a file and give that")
    return p


def as_generator(rng: Any, name: str = "rng") -> np.random.Generator:
    """``rng`` when it is a numpy Generator, or InvalidInputError naming ``name``."""
    if not isinstance(rng, np.random.Generator):
        raise InvalidInputError(f"`{name}` must be a numpy Generator (np.random.default_rng(seed)), got {type(rng).__name__}")
    return rng


def positive(v: Any, name: str) -> float:
    if not is_number(v):
        raise InvalidInputError(f"`{name}` must be a positive number, got {v!r}")
    f = float(v)
    if not (np.isfinite(f) and f > 0):
        raise InvalidInputError(f"`{name}` must be a positive number, got {v!r}")
    return f


def real_value(v: Any) -> float:
    """``float(v)`` of a real number, an int beyond any float as an infinity of its sign
    (``float`` raises OverflowError there), so that a range check refuses it like any other."""
    try:
        return float(v)
    except OverflowError:
        return float("inf") if v > 0 else float("-inf")


def in_range(v: Any, name: str, lowest: float, highest: float, *, owner: str = "") -> float:
    """A real number in [lowest, highest] (not a bool, not NaN), or InvalidInputError naming
    `name` (after `owner`, the class it is a field of, when given)."""
    if not is_number(v) or not lowest <= real_value(v) <= highest:
        where = f"{owner} `{name}`" if owner else f"`{name}`"
        raise InvalidInputError(f"{where} must be a number in [{lowest}, {highest}], got {v!r}")
    return float(v)


def fraction(v: Any, name: str, *, allow_zero: bool = False) -> float:
    if not is_number(v):
        raise InvalidInputError(f"`{name}` must be a number in {'[0' if allow_zero else '(0'}, 1], got {v!r}")
    f = float(v)
    lo_ok = f >= 0 if allow_zero else f > 0
    if not (np.isfinite(f) and lo_ok and f <= 1):
        raise InvalidInputError(f"`{name}` must be in {'[0' if allow_zero else '(0'}, 1], got {v!r}")
    return f


#: The most worker threads a call may ask for: the core starts a pool for each count at its
#: first call and keeps it, and thousands of threads take seconds to start (more than a
#: machine's cores only slows the work).
MAX_THREADS = 256


def as_threads(v: Any, *, zero_is_all: bool = False) -> int:
    """`None` = all cores (0 for the core); otherwise an int from 1 to MAX_THREADS (or 0, all
    cores too, where ``zero_is_all``: the simulator's convention)."""
    if v is None or (zero_is_all and isinstance(v, (int, np.integer)) and not isinstance(v, bool) and v == 0):
        return 0
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or not 1 <= v <= MAX_THREADS:
        raise InvalidInputError(f"`num_threads` must be None (all cores){' or 0' if zero_is_all else ''} or an int from 1 to {MAX_THREADS}, got {v!r}")
    return int(v)


def whole(v: Any, name: str, lowest: int, highest: int = 2**31 - 1) -> int:
    """An int in [lowest, highest] (not a bool), or InvalidInputError naming `name`."""
    if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, np.integer)) or not lowest <= v <= highest:
        raise InvalidInputError(f"`{name}` must be an int from {lowest} to {highest}, got {v!r}")
    return int(v)


def check_fields(obj: Any, check: Callable[..., Any], names: Iterable[str], *args: Any, **kw: Any) -> None:
    """``check(value, name, *args, **kw)`` on each of the fields ``names`` of the frozen
    dataclass ``obj``, keeping what it gives back: a plain int, float or bool for numpy's
    scalars (a float32 setting carried float32 arithmetic into the estimate)."""
    for name in names:
        object.__setattr__(obj, name, check(getattr(obj, name), name, *args, **kw))


def flag(v: Any, name: str) -> bool:
    """A bool (numpy's too), or InvalidInputError naming `name`."""
    if not isinstance(v, (bool, np.bool_)):
        raise InvalidInputError(f"`{name}` must be True or False, got {v!r}")
    return bool(v)
