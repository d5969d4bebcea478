"""The best edge F any detector can reach under each light when scored against Canny of the
well-lit image (the paper's ground-truth rule, used for DLED's figures).

Per built-in part, one bin (12 parts, seed 3000 + part index) is
rendered once; the ground truth is ``Canny(image_A, 50, 100)``. The "ceiling" detector sees the
scene under light B, C or D without any noise, rescaled to light A's mean brightness, and runs
the same Canny: what it misses are edges that exist only under A's lighting (the left light's
shadows and shading). F at 2 px with the model card's matching
(``ppf_meam_train.metrics.edge_counts``), counts summed over the parts for the mean.

    pip install ./training .
    python benchmarks/bench_edge_ceiling.py [--parts 12] [--threads 2]
"""

from __future__ import annotations

import argparse

import cv2
import numpy as np

from ppf_meam.parts import BUILTIN_PARTS, builtin_part
from ppf_meam_train.metrics import EdgeCounts, edge_counts
from ppf_meam.simulation.pile import BIN_INSTANCE, drop_parts, ray_scene
from ppf_meam.simulation.render import LIGHT_CONDITIONS, MATERIALS, ImagingParams, light_terms, render_geometry, render_image
from ppf_meam.simulation.scene import default_rig


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--parts", type=int, default=12)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    rig, imaging = default_rig(), ImagingParams()
    lights = [c for c in LIGHT_CONDITIONS if c != "A"]
    totals = {c: EdgeCounts() for c in lights}
    for k, name in enumerate(BUILTIN_PARTS):
        rng = np.random.default_rng(3000 + k)
        pile = drop_parts(builtin_part(name), args.parts, rng=rng, num_threads=args.threads)
        world = ray_scene(*pile.world_triangles(), args.threads)
        geometry = render_geometry(world, rig.camera, num_threads=args.threads)
        materials = {i: MATERIALS["resin"] for i in range(pile.n_parts)} | {BIN_INSTANCE: MATERIALS["bin"]}
        terms = light_terms(world, geometry, materials, num_threads=args.threads)
        truth = cv2.Canny(render_image(terms, LIGHT_CONDITIONS["A"], rng=rng, num_threads=args.threads), 50, 100) > 0

        def radiance(c: str) -> np.ndarray:
            left, right = LIGHT_CONDITIONS[c]
            return terms.ambient + left * terms.left + right * terms.right

        dn_per_radiance = imaging.electrons_per_unit * imaging.gain
        scores = []
        for c in lights:
            r = radiance(c) * (radiance("A").mean() / radiance(c).mean())
            clean = np.clip(np.round(r * dn_per_radiance), 0, 255).astype(np.uint8)
            counts = edge_counts(cv2.Canny(clean, 50, 100) > 0, truth, (2.0,))[2.0]
            totals[c] += counts
            scores.append(counts.f)
        print(f"{name:14s} " + "  ".join(f"{c} {s:.3f}" for c, s in zip(lights, scores)), flush=True)
    print(f"{'all':14s} " + "  ".join(f"{c} {totals[c].f:.3f}" for c in lights))
    print("(light A scores 1 by construction: its Canny is the ground truth)")


if __name__ == "__main__":
    main()
