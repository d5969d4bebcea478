"""Command line: ``ppf-meam demo``."""

from __future__ import annotations

import argparse
import json
import logging
import sys
from dataclasses import asdict

from ._version import __version__


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="ppf-meam", description="6D pose estimation of parts in bins (DLED PPF-MEAM).")
    parser.add_argument("--version", action="version", version=__version__)
    parser.add_argument("-v", "--verbose", action="store_true", help="log progress to stderr")
    sub = parser.add_subparsers(dest="command", required=True)
    demo = sub.add_parser(
        "demo",
        help="build a model of a built-in part and find it in synthetic scenes",
        description="Builds boundary (B2B-TL) and surface (S2S) models of the built-in L bracket (mm), "
        "matches scenes of several instances with 50%% occlusion, noise and clutter, and prints "
        "pose errors (true pose known) and timings. Needs no data files.",
    )
    demo.add_argument("--scenes", type=int, default=3, help="scenes per model kind (default 3)")
    demo.add_argument("--instances", type=int, default=3, help="instances per scene (default 3)")
    demo.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    demo.add_argument("--threads", type=int, default=None, help="worker threads (default: all cores)")
    demo.add_argument("--json", action="store_true", help="print the rows as JSON at the end")
    sim = sub.add_parser(
        "simulate",
        help="render synthetic bins of a part: 3D sensor cloud, 2D images under light conditions, ground truth",
        description="Drops parts into a bin and renders, per scene, the structured-light sensor's organized "
        "cloud (mm, sensor frame) and 8-bit camera images under the light conditions (knobs left/right: "
        "A 6/24, B 6/0, C 0/1, D 0/0.25), with ground-truth poses, visible fractions and instance masks, "
        "into a BOP-like folder (see README).",
    )
    sim.add_argument("--part", required=True, help="built-in part name or a mesh file (STL/PLY/OBJ; give --units)")
    sim.add_argument("--units", default=None, help="length unit of a mesh file: mm, cm, m, um or in")
    sim.add_argument("--scenes", type=int, default=10, help="number of scenes (default 10)")
    sim.add_argument("--parts", type=int, default=12, help="parts per scene (default 12)")
    sim.add_argument("--lights", default="A,B,C,D", help="light conditions, comma-separated (default A,B,C,D)")
    sim.add_argument("--material", default="resin", help="resin, painted_metal or bare_metal (default resin)")
    sim.add_argument("--out", required=True, help="output folder")
    sim.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    sim.add_argument("--threads", type=int, default=None, help="worker threads (default: all cores)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING)
    if args.command == "demo":
        from .demo import run_demo

        rows = run_demo(scenes=args.scenes, instances=args.instances, seed=args.seed, num_threads=args.threads, report=print)
        if args.json:
            print(json.dumps([asdict(r) for r in rows], indent=1))
        found = sum(r.found for r in rows)
        total = sum(r.instances for r in rows)
        print(f"found {found} of {total} instances")
        return 0
    if args.command == "simulate":
        from .mesh import load_mesh
        from .parts import BUILTIN_PARTS, builtin_part
        from .simulation.dataset import simulate_dataset

        if args.part in BUILTIN_PARTS:
            part = builtin_part(args.part)
        else:
            if args.units is None:
                parser.error(f"--part {args.part!r} is not a built-in part ({', '.join(sorted(BUILTIN_PARTS))}); for a mesh file give its --units")
            part = load_mesh(args.part, units=args.units)
        ds = simulate_dataset(
            part, args.out, part_name=args.part, scenes=args.scenes, parts_per_scene=args.parts,
            lights=tuple(x.strip() for x in args.lights.split(",") if x.strip()), seed=args.seed,
            material=args.material, num_threads=args.threads or 0,
        )
        print(f"wrote {len(ds)} scenes to {ds.root}")
        return 0
    return 2


if __name__ == "__main__":
    sys.exit(main())
