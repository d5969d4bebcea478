"""Time to simulate one bin scene: a 1280 x 1024 camera image per light condition plus the
3D sensor's 640 x 512 organized cloud, with 10-20 parts, on the given thread count.

Stages: piling (drop by ray casting), sensor cloud, camera geometry, light terms (shadow
rays, once per scene), images (per condition: noise and quantisation), visible fractions.

    python benchmarks/bench_simulator.py [--parts 15] [--repeats 3] [--threads 2] [--part l_bracket]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from ppf_meam.parts import BUILTIN_PARTS, builtin_part
from ppf_meam.simulation.pile import BIN_INSTANCE, drop_parts, ray_scene
from ppf_meam.simulation.render import LIGHT_CONDITIONS, MATERIALS, light_terms, render_geometry, render_image, render_sensor_cloud
from ppf_meam.simulation.scene import default_rig, visible_fractions


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--parts", type=int, default=15)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--part", default="l_bracket", choices=sorted(BUILTIN_PARTS))
    args = ap.parse_args()
    part = builtin_part(args.part)
    rig = default_rig()
    rig.camera.pixel_directions()  # ray directions are computed once per camera
    rig.sensor.pixel_directions()
    rows = []
    for r in range(args.repeats):
        rng = np.random.default_rng(r)
        t = {}
        t0 = time.perf_counter()
        pile = drop_parts(part, args.parts, rng=rng, num_threads=args.threads)
        t["pile"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        world = ray_scene(*pile.world_triangles(), args.threads)
        cloud, _ = render_sensor_cloud(world, rig.sensor, rng=rng, num_threads=args.threads)
        t["sensor cloud"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        g = render_geometry(world, rig.camera, num_threads=args.threads)
        t["camera geometry"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        mats = {i: MATERIALS["resin"] for i in range(pile.n_parts)} | {BIN_INSTANCE: MATERIALS["bin"]}
        terms = light_terms(world, g, mats, num_threads=args.threads)
        t["light terms"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        for c in "ABCD":
            render_image(terms, LIGHT_CONDITIONS[c], rng=rng, num_threads=args.threads)
        t["4 images"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        visible_fractions(world, pile, rig.camera, num_threads=args.threads)
        visible_fractions(world, pile, rig.sensor, num_threads=args.threads)
        t["visible fractions"] = time.perf_counter() - t0
        rows.append(t)
    print(f"{args.parts} x {args.part}, threads={args.threads}, median of {args.repeats} scenes [ms]")
    for k in rows[0]:
        print(f"  {k:18s} {1e3 * np.median([r[k] for r in rows]):8.0f}")
    render = [r["sensor cloud"] + r["camera geometry"] + r["light terms"] + r["4 images"] for r in rows]
    total = [sum(r.values()) for r in rows]
    print(f"  {'render (image+cloud)':18s} {1e3 * np.median(render):8.0f}   <- target < 1000 ms")
    print(f"  {'whole scene':18s} {1e3 * np.median(total):8.0f}")


if __name__ == "__main__":
    main()
