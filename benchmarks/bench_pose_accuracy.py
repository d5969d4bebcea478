"""How close the right poses are: a setting's outputs beside the default's on the same bins.

For each part, the README's simulated bins (20 per part, 12 parts each, cached as
bench_paper_table.py's) go through ``estimate`` with the default configuration and with
``--surface`` (SurfaceRefinement fields, e.g. ``polish_weight=0``); for each output pose the
instance it matched (symmetry-aware MSSD below 0.1 D, each instance matched once, as
``ppf-meam evaluate`` matches them). Prints, per setting, how many of the outputs are right
(MSSD < 0.1 D) and, over the poses right under both, the median MSSD (fraction of D), the
median and mean rotation error (degrees, symmetry-aware) and the median translation error
(fraction of D), and the median time of the ``surface.polish`` stage.

    python benchmarks/bench_pose_accuracy.py --surface polish_weight=0 [--parts drilled_block,ridged_plate]
        [--light A] [--edges dled|canny] [--scenes 20] [--cache /tmp/ppf-meam-bins] [--threads 2]
"""

from __future__ import annotations

import argparse

import numpy as np
from bench_paper_table import PAPER_PARTS, cached_bins, detectors, estimator_config

from ppf_meam.estimator import EstimatorConfig, PoseEstimator
from ppf_meam.evaluation import matched_pose_errors, mssd_matrix, score_poses, symmetry_transforms
from ppf_meam.meam import build_meam_model


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--surface", required=True, help="SurfaceRefinement overrides, e.g. polish_weight=0")
    ap.add_argument("--parts", default=",".join(PAPER_PARTS))
    ap.add_argument("--light", default="A")
    ap.add_argument("--edges", default="dled", choices=("canny", "dled"))
    ap.add_argument("--scenes", type=int, default=20)
    ap.add_argument("--cache", default="/tmp/ppf-meam-bins")
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    settings = {"default": EstimatorConfig(), args.surface: estimator_config(args.surface)}
    for part in args.parts.split(","):
        ds = cached_bins(part, args.cache, args.scenes, 12, args.threads)
        mesh = ds.part_mesh()
        model = build_meam_model(mesh, num_threads=args.threads, progress=False)
        points, symmetries, d = np.asarray(mesh.sample(2000, seed=0)), symmetry_transforms(ds.info), model.diameter
        detector = detectors([args.edges])[args.edges]
        estimators = {k: PoseEstimator(model, edges=detector, surface=mesh, config=c, num_threads=args.threads) for k, c in settings.items()}
        # Per setting, one row per output pose: (MSSD / D, rotation deg, translation / D) from
        # the instance it matched (as `ppf-meam evaluate` matches them), NaN where it is wrong.
        rows: dict[str, list[tuple[float, float, float]]] = {k: [] for k in settings}
        polish: dict[str, list[float]] = {k: [] for k in settings}
        for i in range(min(args.scenes, len(ds))):
            rec = ds[i]
            scene = rec.scene(args.light)
            for k, est in estimators.items():
                e = est.estimate(scene)
                polish[k].append(e.timings_ms.get("surface.polish", 0.0))
                errors = mssd_matrix(e.poses_sensor, rec.T_sensor_model, points, symmetries)
                matched = score_poses(e.poses_sensor, rec.T_sensor_model, points, d, symmetries=symmetries, errors=errors).matched
                rows[k] += [(np.nan,) * 3 if x is None else x for x in matched_pose_errors(e.poses_sensor, rec.T_sensor_model, matched, errors, d, symmetries)]
        base = np.array(rows["default"])
        for k in settings:
            a = np.array(rows[k])
            right = ~np.isnan(a[:, 0])
            both = right & ~np.isnan(base[:, 0]) if len(a) == len(base) else right
            print(
                f"{part} {args.light} {args.edges} {k}: {right.sum()} of {len(a)} right; of the {both.sum()} right under both: median MSSD {np.median(a[both, 0]):.4f} D, "
                f"rotation {np.median(a[both, 1]):.2f} deg (mean {a[both, 1].mean():.2f}), translation {np.median(a[both, 2]):.4f} D; polish {np.median(polish[k]):.0f} ms",
                flush=True,
            )

if __name__ == "__main__":
    main()
