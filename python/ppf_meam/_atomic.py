"""Atomic file writes: a temporary file beside the target, then a rename, so readers see the
old file or the new one, never half of one."""

from __future__ import annotations

import os
from pathlib import Path

from ._validate import InvalidInputError


def replaceable(path: Path, name: str) -> Path:
    """``path``, or InvalidInputError naming ``name`` where a device (/dev/null), a pipe or a
    link to one is there: the rename would put a regular file in its place. (A folder there
    makes the rename fail: IsADirectoryError.)"""
    if path.exists() and not path.is_file() and not path.is_dir():
        raise InvalidInputError(f"`{name}`: {path} is not a regular file (a device or pipe: the write would replace it); give a file's path")
    return path


def write_bytes_atomic(path: str | os.PathLike[str], data: bytes, *, name: str = "path") -> Path:
    """Write ``data`` to ``path`` atomically; returns the path."""
    path = replaceable(Path(path), name)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        tmp.write_bytes(data)
        tmp.replace(path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path
