"""Tiny synthetic image sets for the tests: rectangles and lines, a bright shot and darker ones."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from ppf_meam_train.augment import DarkenConfig, darken
from ppf_meam_train.data import ImageSet


def synthetic_shots(rng: np.random.Generator, h: int = 64, w: int = 96, darks: int = 2) -> dict[str, np.ndarray]:
    img = np.full((h, w), int(rng.integers(30, 80)), np.uint8)
    for _ in range(3):
        x0, y0 = int(rng.integers(0, w - 16)), int(rng.integers(0, h - 16))
        x1, y1 = x0 + int(rng.integers(8, 40)), y0 + int(rng.integers(8, 30))
        cv2.rectangle(img, (x0, y0), (x1, y1), int(rng.integers(120, 230)), -1)
    for _ in range(2):
        p, q = rng.integers(0, (w, h), size=2), rng.integers(0, (w, h), size=2)
        cv2.line(img, (int(p[0]), int(p[1])), (int(q[0]), int(q[1])), int(rng.integers(150, 255)), 2)
    shots = {"bright": img}
    for k in range(darks):
        shots[f"dark_{k}"] = darken(img, rng, DarkenConfig(exposure=(0.1, 0.3), gradient=0.3))
    return shots


def synthetic_sets(n: int, seed: int = 0, **kw) -> list[ImageSet]:
    rng = np.random.default_rng(seed)
    return [ImageSet.from_shots(f"synth/{i:03d}", "bright", synthetic_shots(rng, **kw)) for i in range(n)]


def write_captured(root: Path, n: int, seed: int = 0, **kw) -> Path:
    """``root/<set>/bright.png`` + ``dark_*.png`` of ``n`` synthetic sets."""
    rng = np.random.default_rng(seed)
    for i in range(n):
        d = root / f"set{i:02d}"
        d.mkdir(parents=True)
        for name, img in synthetic_shots(rng, **kw).items():
            assert cv2.imwrite(str(d / f"{name}.png"), img)
    return root
