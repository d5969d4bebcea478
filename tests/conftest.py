"""Shared fixtures. Tests use the installed package and real data from ../shared/data."""

from __future__ import annotations

from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
DATA = REPO.parent / "shared" / "data"


def data_dir(name: str) -> Path:
    """Path of a ../shared/data folder, or skip the test with the reason."""
    p = DATA / name
    if not p.is_dir():
        pytest.skip(f"real data folder {p} is absent (it lives beside the repository in ../shared/data)")
    return p
