"""B2B-TL on the 10 IPD CAD parts: model build time, match time and correctness.

For each part: crease edges (dihedral > 30 deg, spacing 0.01 D), a boundary model sampled at
0.02 D, then scenes of 2 instances under random poses with 50 % occlusion (3 occluders, or
one half-space cut with ``--occluders 1``), 0.002 D noise and 30 clutter segments. An
instance counts as found when one of the top-5 poses is within 3 deg / 0.02 D of it, with the
symmetries the dataset declares. Prints a table; ``--json`` for machines.

    python benchmarks/bench_boundary_ipd.py [--scenes 5] [--threads 2] [--occluders 3] [--json]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

import ppf_meam as pm
from ppf_meam.evaluation import symmetric_pose_error, symmetry_transforms
from ppf_meam.mesh import crease_edges, load_mesh
from ppf_meam.synthetic import make_oriented_scene

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "ipd_models"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", type=int, default=5)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--occluders", type=int, default=3)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    if not DATA.is_dir():
        print(f"IPD models not found at {DATA}", file=sys.stderr)
        return 2
    info = json.loads((DATA / "models" / "models_info.json").read_text())
    rows = []
    for oid in sorted(info, key=int):
        d = float(info[oid]["diameter"])
        mesh = load_mesh(DATA / "models" / f"obj_{int(oid):06d}.ply", units="mm")
        p, t = crease_edges(mesh, min_angle_deg=30.0, spacing=0.01 * d)
        t0 = time.perf_counter()
        model = pm.PPFModel.build(p, t, kind="boundary", units="mm", diameter=d, sampling_fraction=0.02, num_threads=args.threads)
        build_ms = (time.perf_counter() - t0) * 1e3
        sym = symmetry_transforms(info[oid])
        rng = np.random.default_rng(int(oid))
        found = total = 0
        times = []
        for _ in range(args.scenes):
            sc = make_oriented_scene(p, t, diameter=d, rng=rng, n_instances=2, occlusion=0.5, occluders=args.occluders, noise=0.002, clutter_segments=30)
            res = model.match(sc.points, sc.directions, num_threads=args.threads)
            times.append(res.timings_ms["total"])
            for truth in sc.poses:
                total += 1
                found += any(r < 3.0 and tr < 0.02 * d for r, tr in (symmetric_pose_error(x.pose, truth, sym) for x in res))
        rows.append(dict(obj=int(oid), model_points=model.n_points, entries=model.n_entries, build_ms=build_ms, match_ms_median=float(np.median(times)), found=found, instances=total))
    if args.json:
        print(json.dumps(rows, indent=1))
        return 0
    print(f"{'obj':>4} {'points':>7} {'entries':>9} {'build ms':>9} {'match ms (median)':>18} {'found':>8}")
    for r in rows:
        print(f"{r['obj']:>4} {r['model_points']:>7} {r['entries']:>9} {r['build_ms']:>9.0f} {r['match_ms_median']:>18.0f} {r['found']:>4}/{r['instances']}")
    print(f"all: {sum(r['found'] for r in rows)}/{sum(r['instances'] for r in rows)} instances found; threads={args.threads}, occluders={args.occluders}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
