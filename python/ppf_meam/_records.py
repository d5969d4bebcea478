"""What the package's records (frozen dataclasses of scenes, results, cameras) share."""

from __future__ import annotations

import sys
from dataclasses import fields
from typing import Any, TypeVar

import numpy as np

__all__ = ["equal_by_value", "finite_or_null"]

_Record = TypeVar("_Record", bound=type)


def _same(a: Any, b: Any) -> bool:
    """Whether two field values hold the same data: arrays of one shape and the same numbers
    (NaN, a cloud's "no data", equal to NaN), meshes of the same vertices and faces, and
    dicts, tuples and lists of such, item by item."""
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        if not (isinstance(a, np.ndarray) and isinstance(b, np.ndarray)) or a.shape != b.shape:
            return False
        return bool(np.array_equal(a, b, equal_nan=np.issubdtype(a.dtype, np.inexact) and np.issubdtype(b.dtype, np.inexact)))
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, (tuple, list)) and isinstance(b, (tuple, list)):
        return type(a) is type(b) and len(a) == len(b) and all(map(_same, a, b))
    if isinstance(a, (float, np.floating)) and isinstance(b, (float, np.floating)) and np.isnan(a) and np.isnan(b):
        return True
    meshes = sys.modules.get("trimesh")  # a mesh exists only once trimesh is imported (not at `import ppf_meam`)
    if meshes is not None and isinstance(a, meshes.Trimesh) and isinstance(b, meshes.Trimesh):
        return _same(a.vertices, b.vertices) and _same(a.faces, b.faces)
    return bool(a == b)


def equal_by_value(cls: _Record) -> _Record:
    """Class decorator, over ``@dataclass``, for a record holding numpy arrays: ``==`` compares
    its fields by value (arrays with ``np.array_equal``; the dataclass's own ``==`` compares
    them with numpy's ``==`` and raises "the truth value of an array is ambiguous").

    Such a record is unhashable, as its arrays are: they can be changed in place, and a hash
    taken before would no longer agree with ``==``."""
    names = tuple(f.name for f in fields(cls) if f.compare)

    def __eq__(self: Any, other: Any) -> bool:
        if other.__class__ is not self.__class__:
            return NotImplemented
        return all(_same(getattr(self, n), getattr(other, n)) for n in names)

    setattr(cls, "__eq__", __eq__)
    setattr(cls, "__hash__", None)
    return cls


def finite_or_null(x: Any) -> Any:
    """``x`` (JSON-like) with every number that is not finite as None: strict JSON has no NaN."""
    if isinstance(x, float):
        return x if np.isfinite(x) else None
    if isinstance(x, dict):
        return {k: finite_or_null(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [finite_or_null(v) for v in x]
    return x
