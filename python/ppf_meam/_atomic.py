"""Atomic file writes: a temporary file beside the target, then a rename, so readers see the
old file or the new one, never half of one. The training package writes through these too."""

from __future__ import annotations

import os
import threading
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path

from ._validate import InvalidInputError, special_file


def replaceable(path: Path, name: str) -> Path:
    """``path``, or InvalidInputError naming ``name`` where a device (/dev/null), a pipe or a
    link to one is there: the rename would put a regular file in its place. (A folder there
    makes the rename fail: IsADirectoryError.)"""
    if special_file(path):
        raise InvalidInputError(f"`{name}`: {path} is not a regular file (a device or pipe: the write would replace it); give a file's path")
    return path


@contextmanager
def atomic_target(path: str | os.PathLike[str], *, name: str = "path", leftovers: Sequence[str] = ()) -> Iterator[Path]:
    """A temporary path beside ``path`` for the block to write; renamed onto ``path`` when the
    block ends without an error, removed when it raises. The temporary name holds the process
    and the thread, so two threads saving the same file do not write into one temporary file.
    ``leftovers``: suffixes of side files a writer may leave beside the temporary file (an ONNX
    export's ``.data``), removed too."""
    path = replaceable(Path(path), name)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}-{threading.get_ident()}")
    try:
        yield tmp
        tmp.replace(path)
    finally:
        for left in (tmp, *(tmp.with_name(tmp.name + s) for s in leftovers)):
            if left.exists():
                left.unlink()


def write_bytes_atomic(path: str | os.PathLike[str], data: bytes, *, name: str = "path") -> Path:
    """Write ``data`` to ``path`` atomically; returns the path."""
    with atomic_target(path, name=name) as tmp:
        tmp.write_bytes(data)
    return Path(path)
