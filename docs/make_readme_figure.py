"""Make docs/simulated_pile.png: one simulated pile under light conditions A, B, C, D and the 3D
sensor's depth map, side by side (run from the repository root after installing)."""

from __future__ import annotations

import sys
from pathlib import Path

import cv2
import numpy as np

from ppf_meam.parts import builtin_part
from ppf_meam.simulation import simulate_scene


def main(part_name: str = "ridged_plate", out: str = "docs/simulated_pile.png") -> None:
    sc = simulate_scene(builtin_part(part_name), 12, rng=np.random.default_rng(1))
    tiles = []
    for c in "ABCD":
        img = cv2.resize(sc.images[c], (448, 358), interpolation=cv2.INTER_AREA)
        # Shown as captured: no brightening, the darker conditions really are this dark.
        tiles.append((cv2.cvtColor(img, cv2.COLOR_GRAY2BGR), f"light {c}  mean {sc.images[c].mean():.0f}"))
    z = sc.cloud[..., 2]
    lo, hi = np.nanpercentile(z, 1), np.nanpercentile(z, 99)
    depth = np.clip((z - lo) / (hi - lo), 0, 1)
    vis = cv2.applyColorMap((255 * (1 - np.nan_to_num(depth, nan=1.0))).astype(np.uint8), cv2.COLORMAP_VIRIDIS)
    vis[~np.isfinite(z)] = 0
    tiles.append((cv2.resize(vis, (448, 358), interpolation=cv2.INTER_NEAREST), "3D sensor depth (black: no data)"))
    edges = np.hstack([cv2.Canny(sc.images[c], 50, 100) for c in "AC"])
    tiles.append((cv2.cvtColor(cv2.resize(edges, (448, 358), interpolation=cv2.INTER_AREA), cv2.COLOR_GRAY2BGR), "Canny 50/100 of A | of C"))
    for img, label in tiles:
        cv2.putText(img, label, (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 1, cv2.LINE_AA)
    row1 = np.hstack([tiles[0][0], tiles[1][0], tiles[2][0]])
    row2 = np.hstack([tiles[3][0], tiles[4][0], tiles[5][0]])
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(out, np.vstack([row1, row2]))


if __name__ == "__main__":
    main(*sys.argv[1:])
