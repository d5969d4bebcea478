"""Building a surface (S2S) model from a dense sampling of a CAD part, the diameter found from
the points (`PPFModel.build(..., diameter=None)`): the time of the whole build and the
diameter, per part (the IPD parts and the T-LESS part in ../shared/data).

    python benchmarks/bench_surface_model_build.py [--points 300000] [--threads 2] [--parts 4]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import trimesh

from ppf_meam.mesh import load_mesh
from ppf_meam.model import PPFModel

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--points", type=int, default=300_000, help="surface samples per part")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--parts", type=int, default=4, help="how many of the parts (IPD first, T-LESS last)")
    args = ap.parse_args()
    files = sorted((DATA / "ipd_models" / "models").glob("obj_*.ply")) + [DATA / "tless_models" / "obj_04.stl"]
    files = [f for f in files if f.is_file()]
    if not files:
        print(f"skipped: no CAD models under {DATA} (../shared/data is not on this machine)")
        return 0
    chosen = files[: max(args.parts - 1, 0)] + files[-1:]
    print(f"surface model build, {args.points} samples per part, diameter from the points, {args.threads} threads")
    print("| part | build s | D mm |")
    print("|---|---|---|")
    for f in chosen:
        mesh = load_mesh(f)
        points, faces = trimesh.sample.sample_surface(mesh, args.points, seed=1)
        t0 = time.perf_counter()
        model = PPFModel.build(points.astype(np.float32), mesh.face_normals[faces].astype(np.float32), kind="surface", units="mm", sampling_fraction=0.05, num_threads=args.threads)
        print(f"| {f.relative_to(DATA)} | {time.perf_counter() - t0:.2f} | {model.diameter:.3f} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
