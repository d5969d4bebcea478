"""`estimate` without edge detection, per stage, on simulated bins (1280 x 1024 image, 640 x 512
cloud, 12 parts): the issue's speed target is a median of 100 ms per scene on 2 cores.

Each scene's edges are found once, outside the timing; then the scene is estimated --repeats
times and its fastest run kept (the machine's speed drifts; the minimum is what the code costs).
Prints, per part, the median over scenes of those minima, in total and per stage, and the CPU
time of those runs (all threads of the process, the whole `estimate` call): on a machine shared
with other work it drifts less than the wall time, and over the wall time it says how well the
two cores are kept busy.

    python benchmarks/bench_estimate.py [--parts ridged_plate,l_bracket,pipe_tee,drilled_block]
        [--scenes 5] [--repeats 5] [--light A] [--cache /tmp/ppf-meam-bins] [--threads 2]
        [--surface field=value,...] [--match field=value,...] [--cloud-edges on|field=value,...]
        [--against-surface field=value,...] [--against-match field=value,...] [--against-cloud-edges ...]
        [--edges canny|dled] [--whole] [--against-blas-threads N]

--surface / --match time a SurfaceRefinement / MatchConfig change (as bench_paper_table.py's),
e.g. --surface focus_factor=0 without focused voting; --cloud-edges on adds the cloud's own
edges (CloudEdges). --against-surface / --against-match / --against-cloud-edges time a second
setting beside it: every scene runs both, alternately, --repeats times each, and
a last table gives the median over scenes of (second's fastest / first's fastest). The
machine's speed drifts by tens of per cent between minutes; that ratio does not.

--against-blas-threads N times the same setting beside itself with numpy's BLAS on N threads while
the estimate runs, where the estimate keeps it on one (what that saves: OpenBLAS's idle threads
spin and take a core from the vote).

--edges picks the detector whose edges the estimate works on (default canny); --whole times the
whole estimate, the detector run inside it (its "edges" stage) included: with --edges dled, the
full DLED PPF-MEAM estimate per scene.

The bins are the paper table's (bench_paper_table.py), simulated into --cache if missing.
"""

from __future__ import annotations

import argparse
import time
import types

import numpy as np
from threadpoolctl import ThreadpoolController
from bench_paper_table import PAPER_PARTS, cached_bins, estimator_config

import ppf_meam.estimator
from ppf_meam.estimator import CannyEdges, PoseEstimator, time_without_edges_ms
from ppf_meam.meam import build_meam_model

#: Stages shown, which make up `estimate` once the edges are known (match.total covers the
#: match.*); the total is time_without_edges_ms, whatever stages a setting adds.
STAGES = ("background", "cloud_edges", "boundary", "tangents", "match.total", "surface.normals", "surface.voting", "surface.refine", "surface.focus_voting", "surface.focus_refine", "surface.explore", "surface.spin", "surface.polish")


class FixedEdges:
    """An edge detector that hands back a map found beforehand (edge detection is not timed)."""

    def __init__(self, edges: np.ndarray) -> None:
        self.edges = edges

    def __call__(self, gray: np.ndarray) -> np.ndarray:
        return self.edges


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--parts", default=",".join(PAPER_PARTS))
    ap.add_argument("--scenes", type=int, default=5, help="scenes timed per part")
    ap.add_argument("--repeats", type=int, default=5, help="runs per scene; the fastest counts")
    ap.add_argument("--light", default="A")
    ap.add_argument("--cache", default="/tmp/ppf-meam-bins")
    ap.add_argument("--bins", type=int, default=20, help="scenes per cached dataset (its folder name)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--surface", default="", help="SurfaceRefinement overrides, field=value,...")
    ap.add_argument("--match", default="", help="MatchConfig overrides of the B2B-TL voting, field=value,...")
    ap.add_argument("--cloud-edges", default="", help="the cloud's own edges added to dark images' (on), or CloudEdges fields, e.g. dark_below=none")
    ap.add_argument("--against-cloud-edges", default="", help="... and the second setting's cloud edges")
    ap.add_argument("--against-surface", default="", help="a second setting timed beside the first, per scene: SurfaceRefinement overrides")
    ap.add_argument("--against-match", default="", help="... and MatchConfig overrides of the second setting")
    ap.add_argument("--against-blas-threads", type=int, default=0, help="... and the second setting's BLAS threads while it runs (the estimate's own: 1)")
    ap.add_argument("--edges", choices=("canny", "dled"), default="canny", help="the edge detector")
    ap.add_argument("--whole", action="store_true", help="time the whole estimate, edge detection included")
    args = ap.parse_args()
    if args.against_blas_threads < 0:
        raise SystemExit("--against-blas-threads must be a thread count (0: no second setting)")
    config = estimator_config(args.surface, args.match, args.cloud_edges)
    against = bool(args.against_surface or args.against_match or args.against_cloud_edges or args.against_blas_threads)
    blas_threads = [1, args.against_blas_threads or 1]  # per setting
    if args.against_blas_threads:
        blas = ThreadpoolController().select(user_api="blas")
        now = {"threads": 1}
        ppf_meam.estimator._blas_libraries = lambda: types.SimpleNamespace(limit=lambda limits: blas.limit(limits=now["threads"]))
    config_b = estimator_config(args.against_surface, args.against_match, args.against_cloud_edges) if against else None
    if args.scenes < 1 or args.repeats < 1:
        raise SystemExit("--scenes and --repeats must be positive")
    if args.edges == "dled":
        from ppf_meam.dled import DLED

        detector = DLED(num_threads=args.threads)
    else:
        detector = CannyEdges()
    stages = ("edges", *STAGES) if args.whole else STAGES
    what = f"whole estimate ({args.edges} edges included)" if args.whole else f"estimate without edge detection ({args.edges} edges)"
    print(f"{what}: fastest of {args.repeats} runs per scene, median over {args.scenes} scenes, light {args.light}, {args.threads} threads")
    print("| part | total ms | cpu ms | " + " | ".join(stages) + " | match.voting |")
    print("|---|---|---|" + "---|" * (len(stages) + 1))
    paired: list[str] = []
    for name in args.parts.split(","):
        ds = cached_bins(name, args.cache, args.bins, 12, args.threads)
        mesh = ds.part_mesh()
        model = build_meam_model(mesh, num_threads=args.threads, progress=False)
        ests = [PoseEstimator(model, surface=mesh, num_threads=args.threads, config=c) for c in ((config, config_b) if against else (config,))]
        best: list[list[dict[str, float]]] = [[] for _ in ests]
        for i in range(min(args.scenes, len(ds))):
            rec = ds[i]
            scene = rec.scene(args.light)
            edges = detector if args.whole else FixedEdges(detector(scene.gray()))
            runs: list[list[dict[str, float]]] = [[] for _ in ests]
            for _ in range(args.repeats):
                for est, r, threads in zip(ests, runs, blas_threads):  # alternated: both see the same drift
                    est.edges = edges
                    if args.against_blas_threads:
                        now["threads"] = threads
                    cpu = time.process_time()
                    t = est.estimate(scene).timings_ms
                    cpu = (time.process_time() - cpu) * 1e3
                    r.append({k: t.get(k, 0.0) for k in (*stages, "match.voting")} | {"total": time_without_edges_ms(t) + (t["edges"] if args.whole else 0.0), "cpu": cpu})
            for b, r in zip(best, runs):
                b.append(min(r, key=lambda x: x["total"]))
        med = {k: float(np.median([b[k] for b in best[0]])) for k in best[0][0]}
        print(f"| {name} | {med['total']:.0f} | {med['cpu']:.0f} | " + " | ".join(f"{med[k]:.0f}" for k in stages) + f" | {med['match.voting']:.0f} |", flush=True)
        if against:
            a, b = (float(np.median([x["total"] for x in runs_])) for runs_ in best)
            ratio = float(np.median([y["total"] / x["total"] for x, y in zip(*best)]))
            paired.append(f"| {name} | {a:.0f} | {b:.0f} | {ratio:.3f} |")
    if against:
        print(f"\nsecond setting (--against-surface {args.against_surface!r} --against-match {args.against_match!r} --against-cloud-edges {args.against_cloud_edges!r} --against-blas-threads {args.against_blas_threads}) beside the first, alternated per scene:")
        print("| part | first ms | second ms | second / first, median per scene |")
        print("|---|---|---|---|")
        print("\n".join(paired))


if __name__ == "__main__":
    main()
