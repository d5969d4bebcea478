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
        return 0 if found == total else 1
    return 2


if __name__ == "__main__":
    sys.exit(main())
