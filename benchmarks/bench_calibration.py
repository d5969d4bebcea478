"""`check_calibration` on simulated bins: does it read the true calibration as fitting, and a
camera moved by a few millimetres or turned by a fraction of a degree as off, in the right
direction? And how long does it take?

For each part and scene, the scene's true `T_cam_sensor` and the same moved by each offset
(the camera's frame shifted 3 mm along x, -3 mm along x, 3 mm along y, turned 0.3 deg about y);
prints per offset the best shifts found (dx, dy px), how many read as fitting, and where the
moved cloud's points land on average (px, from projecting them both ways: what a perfect check
would report, with the opposite sign), then the check's median time.

    python benchmarks/bench_calibration.py [--parts ridged_plate,l_bracket,pipe_tee,drilled_block]
        [--scenes 3] [--light A] [--edges canny|dled] [--cache /tmp/ppf-meam-bins] [--bins 20]

The bins are the paper table's (bench_paper_table.py), simulated into --cache if missing.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace

import numpy as np
from bench_paper_table import PAPER_PARTS, cached_bins

from ppf_meam.calibration import check_calibration
from ppf_meam.estimator import CannyEdges, _camera_view

OFFSETS = {"x +3 mm": ((3.0, 0.0, 0.0), 0.0), "x -3 mm": ((-3.0, 0.0, 0.0), 0.0), "y +3 mm": ((0.0, 3.0, 0.0), 0.0), "turn 0.3 deg": ((0.0, 0.0, 0.0), 0.3)}


def moved(T: np.ndarray, shift_mm, turn_deg: float) -> np.ndarray:
    """``T_cam_sensor`` with the camera's frame shifted by ``shift_mm`` and turned about its y axis."""
    a = np.radians(turn_deg)
    R = np.eye(4)
    R[:3, :3] = [[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]
    out = R @ T
    out[:3, 3] += shift_mm
    return out


def pixel_move(scene, other) -> tuple[float, float]:
    """Mean (du, dv) the cloud's points land apart in ``other`` from ``scene`` (px)."""
    a, b = _camera_view(scene, 0), _camera_view(other, 0)
    _, ia, ib = np.intersect1d(a.cells, b.cells, return_indices=True)
    w = scene.image.shape[1]
    return float(np.mean(b.flat[ib] % w - a.flat[ia] % w)), float(np.mean(b.flat[ib] // w - a.flat[ia] // w))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--parts", default=",".join(PAPER_PARTS))
    ap.add_argument("--scenes", type=int, default=3, help="scenes per part")
    ap.add_argument("--light", default="A")
    ap.add_argument("--edges", choices=("canny", "dled"), default="canny")
    ap.add_argument("--cache", default="/tmp/ppf-meam-bins")
    ap.add_argument("--bins", type=int, default=20, help="scenes per cached dataset (its folder name)")
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    if args.scenes < 1:
        raise SystemExit("--scenes must be positive")
    if args.edges == "dled":
        from ppf_meam.dled import DLED

        detector = DLED(num_threads=args.threads)
    else:
        detector = CannyEdges()
    print(f"check_calibration, {args.edges} edges, light {args.light}: best shift (dx, dy) px per scene; 'fits' = read as fitting")
    print("| part | true calibration | " + " | ".join(f"{name} (lands at)" for name in OFFSETS) + " | ms |")
    print("|---|---|" + "---|" * len(OFFSETS) + "---|")
    for part in [p.strip() for p in args.parts.split(",") if p.strip()]:
        ds = cached_bins(part, args.cache, args.bins, 12, args.threads)
        cells: dict[str, list] = {"true": [], **{name: [] for name in OFFSETS}}
        lands: dict[str, list] = {name: [] for name in OFFSETS}
        times = []
        for i in range(min(args.scenes, len(ds))):
            scene = ds[i].scene(args.light)
            t = time.perf_counter()
            cells["true"].append(check_calibration(scene, detector))
            times.append((time.perf_counter() - t) * 1e3)
            for name, (shift, turn) in OFFSETS.items():
                other = replace(scene, T_cam_sensor=moved(scene.T_cam_sensor, shift, turn))
                cells[name].append(check_calibration(other, detector))
                lands[name].append(pixel_move(scene, other))

        def cell(checks) -> str:
            shifts = " ".join(f"({c.best_shift_px[0]:+d}, {c.best_shift_px[1]:+d})" for c in checks)
            return f"{shifts}, {sum(c.consistent for c in checks)}/{len(checks)} fit"

        moves = {name: np.mean(v, axis=0) for name, v in lands.items()}
        print(f"| {part} | {cell(cells['true'])} | " + " | ".join(f"{cell(cells[n])} ({moves[n][0]:+.1f}, {moves[n][1]:+.1f})" for n in OFFSETS)
              + f" | {np.median(times):.0f} |", flush=True)


if __name__ == "__main__":
    main()
