"""How far the second stage's refinement moves a pose that is already right.

For each instance at least --min-visible seen by the sensor, its true pose is put through the
estimator's second stage (surface ICP from far off, then joint surface and boundary ICP,
half turns not tried) on the scene the estimator saw, and the script prints how far the ICP
turned it, its MSSD to the truth after, and how well it explains the image's edges before and
after (the second stage's image score). A refinement that moves right poses off makes the
truth lose to its half turn or to a wrong pose that the ICP left where the image likes it.

    python benchmarks/diag_refine_drift.py DATASET [--scenes 20] [--light A] [--edges canny|dled]
        [--targets joint|surface|own] [--align REACH] [--surface field=value,...] [--threads 2]

--targets surface drops the boundary term (the cloud's surface alone); own keeps only the
instance's own cloud points (the sensor's instance mask), so neighbours cannot pull it.
--align REACH moves each refined pose in the image plane onto the edges afterwards (the
estimator's in-image alignment, reach in D).
"""

from __future__ import annotations

import argparse
from dataclasses import replace

import numpy as np
from diag_pose_failures import recording_estimator
from scipy.spatial import cKDTree

from ppf_meam import _core
from ppf_meam.evaluation import mssd, pose_error


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dataset")
    ap.add_argument("--scenes", type=int, default=20)
    ap.add_argument("--light", default="A")
    ap.add_argument("--edges", choices=("canny", "dled"), default="canny")
    ap.add_argument("--targets", choices=("joint", "surface", "own"), default="joint")
    ap.add_argument("--align", type=float, default=0.0, help="in-image alignment reach after refining, in D (0: none)")
    ap.add_argument("--min-visible", type=float, default=0.5)
    ap.add_argument("--surface", default="", help="SurfaceRefinement overrides, e.g. image_weight=1")
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    r = recording_estimator(args.dataset, args.edges, args.surface, args.threads)
    ds, points, symmetries, est, seen, second_stage = r.ds, r.points, r.symmetries, r.est, r.seen, r.second_stage
    diameter = r.model.diameter
    none = np.zeros((0, 3), np.float32)
    rows = []
    for i in range(min(args.scenes, len(ds))):
        rec = ds[i]
        seen.clear()
        est.estimate(rec.scene(args.light))
        if "call" not in seen:
            continue
        detections, stage, sr = seen["call"]
        spts, snrm = stage.surface
        if args.targets == "surface":
            surface_only = replace(stage, targets=_core.RefineTargets(spts, snrm, none, none))
        if args.targets == "own":
            cloud, label = rec.cloud.reshape(-1, 3), rec.mask_sensor.reshape(-1)
            valid = np.isfinite(cloud).all(axis=1)
            owner = label[valid][cKDTree(cloud[valid]).query(spts)[1]]
        scores = lambda poses: est._image_edge_scores(np.asarray(poses), stage.scene, stage.edges, stage.edge_distance, sr.edge_tolerance_px)  # noqa: E731
        for j, truth in enumerate(rec.T_sensor_model):
            if rec.visib_sensor[j] < args.min_visible:
                continue
            on = surface_only if args.targets == "surface" else stage
            if args.targets == "own":
                mine = owner == j
                on = replace(stage, targets=_core.RefineTargets(np.ascontiguousarray(spts[mine]), np.ascontiguousarray(snrm[mine]), none, none))
            out = second_stage((replace(detections[0], pose=truth),), on, sr, with_turns=False)
            if not out:
                continue
            pose = out[0].pose
            if args.align > 0:
                pose = est._aligned_in_image(pose[None], stage.scene, stage.edges, stage.edge_distance, args.align)[0]
            before, after = scores([truth, pose])
            rows.append((before, after, pose_error(pose, truth)[0], mssd(pose, truth, points, symmetries) / diameter))
    a = np.array(rows)
    if not len(a):
        print("no instance refined")
        return
    drop = a[:, 0] - a[:, 1]
    print(
        f"{len(a)} instances ({args.edges}, light {args.light}, targets {args.targets}, align {args.align:g}, surface {args.surface or 'default'}): "
        f"image score median {np.median(a[:, 0]):.3f} at the truth, {np.median(a[:, 1]):.3f} refined "
        f"(fell by > 0.1 for {int((drop > 0.1).sum())}, > 0.2 for {int((drop > 0.2).sum())}); "
        f"turned > 2 deg {int((a[:, 2] > 2).sum())}, > 4 deg {int((a[:, 2] > 4).sum())} (median {np.median(a[:, 2]):.1f} deg); "
        f"MSSD > 0.1 D after: {int((a[:, 3] > 0.1).sum())}"
    )


if __name__ == "__main__":
    main()
