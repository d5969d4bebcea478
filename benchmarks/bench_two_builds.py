"""Two builds of ppf-meam timed against each other on the same scenes: `estimate` without edge
detection (as bench_estimate.py), alternated scene by scene, the order swapped each round, so
both see the same drift of a shared machine's speed.

    python benchmarks/bench_two_builds.py OLD_DIR NEW_DIR [--parts ridged_plate,l_bracket,pipe_tee,drilled_block]
        [--scenes 5] [--rounds 4] [--light A] [--cache /tmp/ppf-meam-bins] [--bins 20] [--threads 2]

OLD_DIR and NEW_DIR each hold a `ppf_meam` package with its compiled core (e.g. a checkout's
python/ folder after `maturin develop` or a copy of `_core.abi3.so` into it); each runs in a
process of its own. Prints, per part, the median over scenes of each build's fastest run and
of new / old per scene, and the same ratio for the B2B-TL vote and the second stage's
refinement. Whether the two builds give the same poses is bench_same_poses.py's question.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import time
from collections import defaultdict
from pathlib import Path

#: Stages whose ratio is printed beside the total (summed where several).
STAGES = {"match.voting": ("match.voting",), "surface refine": ("surface.refine", "surface.focus_refine")}


def worker(parts: list[str], scenes: int, light: str, cache: str, bins: int, threads: int) -> None:
    """Loads the scenes, then estimates the one whose number each stdin line gives and prints
    its part and times (ms): the total without edge detection, then each of STAGES."""
    from bench_estimate import FixedEdges
    from bench_paper_table import cached_bins

    from ppf_meam.estimator import CannyEdges, PoseEstimator, time_without_edges_ms
    from ppf_meam.meam import build_meam_model

    canny, work = CannyEdges(), []
    for name in parts:
        ds = cached_bins(name, cache, bins, 12, threads)
        mesh = ds.part_mesh()
        est = PoseEstimator(build_meam_model(mesh, num_threads=threads, progress=False), surface=mesh, num_threads=threads)
        for i in range(min(scenes, len(ds))):
            scene = ds[i].scene(light)
            work.append((name, est, scene, FixedEdges(canny(scene.gray()))))
    print("ready", len(work), flush=True)
    for line in sys.stdin:
        name, est, scene, edges = work[int(line)]
        est.edges = edges
        t = est.estimate(scene).timings_ms
        print(name, time_without_edges_ms(t), *(sum(t.get(k, 0.0) for k in keys) for keys in STAGES.values()), flush=True)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("old", type=Path, help="folder holding the old build's ppf_meam package")
    ap.add_argument("new", type=Path, help="folder holding the new build's ppf_meam package")
    ap.add_argument("--parts", default="ridged_plate,l_bracket,pipe_tee,drilled_block")
    ap.add_argument("--scenes", type=int, default=5, help="scenes per part")
    ap.add_argument("--rounds", type=int, default=4, help="runs per scene and build; the fastest counts")
    ap.add_argument("--light", default="A")
    ap.add_argument("--cache", default="/tmp/ppf-meam-bins")
    ap.add_argument("--bins", type=int, default=20, help="scenes per cached dataset (its folder name)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        worker(args.parts.split(","), args.scenes, args.light, args.cache, args.bins, args.threads)
        return 0
    if args.scenes < 1 or args.rounds < 1:
        raise SystemExit("--scenes and --rounds must be positive")
    for tag, folder in (("old", args.old), ("new", args.new)):
        if not (folder / "ppf_meam" / "__init__.py").is_file():
            raise SystemExit(f"{tag}: {folder} holds no ppf_meam package (give the folder above it, e.g. a checkout's python/)")
    common = ["--parts", args.parts, "--scenes", str(args.scenes), "--light", args.light, "--cache", args.cache, "--bins", str(args.bins), "--threads", str(args.threads)]
    # Each build in its own process, its package ahead of any installed one on the path.
    procs = {
        tag: subprocess.Popen(
            [sys.executable, __file__, str(folder), str(folder), *common, "--worker"], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
            env={**os.environ, "PYTHONPATH": os.pathsep.join([str(folder.resolve()), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep)},
        )
        for tag, folder in (("old", args.old), ("new", args.new))
    }
    n = 0
    for tag, p in procs.items():
        assert p.stdout is not None
        line = p.stdout.readline()
        if not line.startswith("ready"):
            raise SystemExit(f"the {tag} build's worker failed to start (see above)")
        n = int(line.split()[1])
    best: dict[str, dict[int, list[float]]] = {tag: {} for tag in procs}
    names: dict[int, str] = {}
    t0 = time.perf_counter()
    for r in range(args.rounds):
        for k in range(n):
            for tag in ("old", "new") if (r + k) % 2 == 0 else ("new", "old"):
                p = procs[tag]
                assert p.stdin is not None and p.stdout is not None
                p.stdin.write(f"{k}\n")
                p.stdin.flush()
                name, *times = p.stdout.readline().split()
                names[k] = name
                got = [float(x) for x in times]
                best[tag][k] = [min(a, b) for a, b in zip(best[tag][k], got)] if k in best[tag] else got
    for p in procs.values():
        assert p.stdin is not None
        p.stdin.close()
        p.wait()
    print(f"estimate without edge detection, old {args.old} vs new {args.new}: fastest of {args.rounds} alternated runs per scene, "
          f"{args.scenes} scenes per part, light {args.light}, {args.threads} threads ({time.perf_counter() - t0:.0f} s)")
    print("| part | old ms | new ms | new / old | " + " | ".join(f"{s} new / old" for s in STAGES) + " |")
    print("|---|---|---|---|" + "---|" * len(STAGES))
    ratios = []
    for name in dict.fromkeys(names.values()):
        ks = [k for k in range(n) if names[k] == name]

        def med(j: int, tag: str, ks: list[int] = ks) -> float:
            return statistics.median(best[tag][k][j] for k in ks)

        def ratio(j: int, ks: list[int] = ks) -> float:
            return statistics.median(best["new"][k][j] / best["old"][k][j] if best["old"][k][j] else float("nan") for k in ks)

        ratios += [best["new"][k][0] / best["old"][k][0] for k in ks]
        print(f"| {name} | {med(0, 'old'):.0f} | {med(0, 'new'):.0f} | {ratio(0):.3f} | " + " | ".join(f"{ratio(j + 1):.3f}" for j in range(len(STAGES))) + " |")
    print(f"all scenes: new / old median {statistics.median(ratios):.3f} over {len(ratios)} scenes")
    return 0


if __name__ == "__main__":
    sys.exit(main())
