"""`check_calibration` and `fit_calibration` on simulated bins: does the check read the true
calibration as fitting, and a camera moved by a few millimetres or turned by a fraction of a
degree as off, in the right direction? Does the fit put it back? And how long do they take?

For each part and scene, the scene's true `T_cam_sensor` and the same moved by each offset
(the camera's frame shifted 3 mm along x, -3 mm along x, 3 mm along y, turned 0.3 deg about y,
all of 4, -3, 2 mm and 0.15 deg, which lands the cloud 12 px off, beyond the check's 8 px
search; turned 5 deg, 155 px off; moved 10 mm along its axis; rolled 1 deg about it; turned 2
and rolled 3 deg); prints per offset the best shifts found (dx, dy px; "beyond:" a better one
beyond the search, with the turn or scaling of the image about its principal point that goes
with it), how many read as fitting, and where the moved cloud's points land on average (the
mean move, px, from projecting them both ways: what a perfect check would report as a shift,
with the opposite sign; and the mean distance they move); then the fit's table: per offset how many
fits read as fitting, and how far the fitted calibration lands the cloud's points from where the
true one lands them (px, mean over points, worst scene); then the median times.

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

from ppf_meam._validate import finite_rows
from ppf_meam.calibration import _landing_moves, check_calibration, fit_calibration
from ppf_meam.estimator import CannyEdges

#: name: (shift mm, turn about the camera's y axis deg, roll about its optical axis deg)
OFFSETS = {
    "x +3 mm": ((3.0, 0.0, 0.0), 0.0, 0.0),
    "x -3 mm": ((-3.0, 0.0, 0.0), 0.0, 0.0),
    "y +3 mm": ((0.0, 3.0, 0.0), 0.0, 0.0),
    "turn 0.3 deg": ((0.0, 0.0, 0.0), 0.3, 0.0),
    "all, 12 px": ((4.0, -3.0, 2.0), 0.15, 0.0),
    "turn 5 deg": ((0.0, 0.0, 0.0), 5.0, 0.0),
    "z +10 mm": ((0.0, 0.0, 10.0), 0.0, 0.0),
    "roll 1 deg": ((0.0, 0.0, 0.0), 0.0, 1.0),
    "turn 2, roll 3 deg": ((0.0, 0.0, 0.0), 2.0, 3.0),
}


def moved(T: np.ndarray, shift_mm, turn_deg: float, roll_deg: float = 0.0) -> np.ndarray:
    """``T_cam_sensor`` with the camera's frame shifted by ``shift_mm``, turned about its y axis
    and rolled about its z axis."""
    a, r = np.radians(turn_deg), np.radians(roll_deg)
    R = np.eye(4)
    R[:3, :3] = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]) @ np.array([[np.cos(r), -np.sin(r), 0], [np.sin(r), np.cos(r), 0], [0, 0, 1]])
    out = R @ T
    out[:3, 3] += shift_mm
    return out


def pixel_moves(scene, other) -> np.ndarray:
    """(N, 2): how far (du, dv px) each of the cloud's points lands in ``other`` from where it
    lands in ``scene``."""
    return _landing_moves(scene, scene.cloud[finite_rows(scene.cloud)], scene.T_cam_sensor, other.T_cam_sensor)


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
    fit_rows = []
    for part in [p.strip() for p in args.parts.split(",") if p.strip()]:
        ds = cached_bins(part, args.cache, args.bins, 12, args.threads)
        cells: dict[str, list] = {"true": [], **{name: [] for name in OFFSETS}}
        fits: dict[str, list] = {"true": [], **{name: [] for name in OFFSETS}}
        lands: dict[str, list] = {name: [] for name in OFFSETS}
        lands_far: dict[str, list] = {name: [] for name in OFFSETS}
        times, fit_times = [], []
        for i in range(min(args.scenes, len(ds))):
            scene = ds[i].scene(args.light)
            t = time.perf_counter()
            cells["true"].append(check_calibration(scene, detector))
            times.append((time.perf_counter() - t) * 1e3)
            for name, (shift, turn, roll) in {"true": ((0.0, 0.0, 0.0), 0.0, 0.0), **OFFSETS}.items():
                other = replace(scene, T_cam_sensor=moved(scene.T_cam_sensor, shift, turn, roll))
                if name != "true":
                    cells[name].append(check_calibration(other, detector))
                    lands[name].append(pixel_moves(scene, other).mean(axis=0))
                    lands_far[name].append(np.linalg.norm(pixel_moves(scene, other), axis=1).mean())
                t = time.perf_counter()
                fit = fit_calibration(other, detector)
                fit_times.append((time.perf_counter() - t) * 1e3)
                apart = float(np.linalg.norm(pixel_moves(scene, replace(scene, T_cam_sensor=fit.T_cam_sensor)), axis=1).mean())
                fits[name].append((fit.fits, apart))

        def cell(checks) -> str:
            def shift(c) -> str:
                text = f"({c.best_shift_px[0]:+d}, {c.best_shift_px[1]:+d})"
                if c.better_beyond_px is None:
                    return text
                turned = (f" {c.better_roll_deg:+.2f} deg" if c.better_roll_deg else "") + (f" x{c.better_scale:.4f}" if c.better_scale != 1 else "")
                return f"{text} beyond: ({c.better_beyond_px[0]:+d}, {c.better_beyond_px[1]:+d}){turned}"

            shifts = " ".join(shift(c) for c in checks)
            return f"{shifts}, {sum(c.consistent for c in checks)}/{len(checks)} fit"

        moves = {name: np.mean(v, axis=0) for name, v in lands.items()}
        print(f"| {part} | {cell(cells['true'])} | " + " | ".join(f"{cell(cells[n])} ({moves[n][0]:+.1f}, {moves[n][1]:+.1f}), {np.mean(lands_far[n]):.1f} px" for n in OFFSETS)
              + f" | {np.median(times):.0f} |", flush=True)
        fit_rows.append(f"| {part} | " + " | ".join(f"{sum(ok for ok, _ in v)}/{len(v)}, {max(a for _, a in v):.2f} px" for v in fits.values()) + f" | {np.median(fit_times):.0f} |")
    print("\nfit_calibration (search 16 px): fits read as fitting, and how far the fitted calibration lands the cloud from the true one (mean px, worst scene)")
    print("| part | true calibration | " + " | ".join(OFFSETS) + " | ms |")
    print("|---|---|" + "---|" * len(OFFSETS) + "---|")
    print("\n".join(fit_rows))


if __name__ == "__main__":
    main()
