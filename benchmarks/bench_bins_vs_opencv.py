"""OpenCV's PPF3DDetector (Drost, surface PPF on the point cloud) on the same simulated bins as
``bench_paper_table.py``: success rate (TP / output poses, top 5, symmetry-aware MSSD < 0.1 D)
and time per scene, beside ppf-meam's PPF-MEAM (Canny, light A) on the same scenes.

OpenCV gets the part's surface samples with normals as its model (trained once per part,
timed) and, per scene, the sensor cloud inside the bin's region of interest with normals from
``ppf_meam.estimate_normals_organized``. Its sampling follows its own sample
(``relativeSamplingStep = relativeDistanceStep = 0.05``, 30 angles); the scene's sampling grid is
scaled from the scene's bounding box to the model's step (see bench_bunny_vs_opencv.py), 1/5 of
the sampled scene points are reference points, and its ICP refines the 5 best-voted poses.

Needs opencv-contrib in an environment of its own (its ``cv2`` replaces opencv-python-headless)::

    python -m venv /tmp/cv && /tmp/cv/bin/pip install opencv-contrib-python-headless numpy scipy trimesh tqdm onnxruntime
    /tmp/cv/bin/pip install --no-deps .
    /tmp/cv/bin/python benchmarks/bench_bins_vs_opencv.py [--scenes 5] [--cache /tmp/ppf-meam-bins]
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "RAYON_NUM_THREADS"):
    os.environ.setdefault(_v, "2")

import argparse  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402


def main() -> None:
    import cv2

    import ppf_meam as pm
    from ppf_meam.estimator import CannyEdges
    from ppf_meam.evaluate import evaluate_dataset
    from ppf_meam.evaluation import score_poses, symmetry_transforms
    from ppf_meam.meam import build_meam_model
    from ppf_meam.simulation.dataset import SimDataset

    if not hasattr(cv2, "ppf_match_3d_PPF3DDetector"):
        raise SystemExit("this cv2 has no ppf_match_3d: install opencv-contrib-python-headless (see the docstring)")
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", type=int, default=5)
    ap.add_argument("--cache", default="/tmp/ppf-meam-bins")
    ap.add_argument("--parts", default="ridged_plate,l_bracket,pipe_tee,drilled_block")
    ap.add_argument("--tag", default="20x12", help="dataset folder suffix in --cache (default 20x12)")
    args = ap.parse_args()
    rows = []
    for name in args.parts.split(","):
        ds = SimDataset(Path(args.cache) / f"{name}_{args.tag}")
        mesh = ds.part_mesh()
        d = float(np.linalg.norm(mesh.extents))
        syms = symmetry_transforms(ds.info)
        pts, face = mesh.sample(4000, return_index=True, seed=0)
        model = np.hstack([pts, mesh.face_normals[face]]).astype(np.float32)
        t0 = time.perf_counter()
        det = cv2.ppf_match_3d_PPF3DDetector(0.05, 0.05, 30)
        det.trainModel(model)
        train_s = time.perf_counter() - t0
        icp = cv2.ppf_match_3d_ICP(100, 0.005, 2.5, 8)
        eval_pts = mesh.sample(2000, seed=0)
        tp = outputs = 0
        times = []
        n = min(args.scenes, len(ds))
        for i in range(n):
            rec = ds[i]
            cloud = rec.cloud.copy()
            if rec.roi is not None:
                cloud[~rec.roi.contains(cloud)] = np.nan
            t0 = time.perf_counter()
            normals = pm.estimate_normals_organized(cloud, max_distance=0.05 * d, num_threads=2)
            p, nrm = pm.organized_to_points(cloud, normals)
            scene = np.hstack([p, nrm]).astype(np.float32)
            diag_s = float(np.linalg.norm(p.max(axis=0) - p.min(axis=0)))
            cells = max(1, round(20 * diag_s / float(np.linalg.norm(model[:, :3].max(axis=0) - model[:, :3].min(axis=0)))))
            results = det.match(scene, 1.0 / 5.0, 1.0 / (cells + 0.5))
            results = sorted(results, key=lambda r: -r.numVotes)[:5]
            if results:
                _, results = icp.registerModelToScene(model, scene, results)
            times.append((time.perf_counter() - t0) * 1e3)
            poses = np.array([r.pose for r in results]).reshape(-1, 4, 4)
            s = score_poses(poses, rec.T_sensor_model, eval_pts, d, symmetries=syms, visibility=rec.visib_sensor)
            tp += s.true_positives
            outputs += s.outputs
        print(f"{name}: OpenCV {tp}/{outputs} right, {np.median(times):.0f} ms per scene (training {train_s:.1f} s)", flush=True)
        ours = build_meam_model(mesh, num_threads=2)
        rep = evaluate_dataset(ds, ours, detectors={"canny": CannyEdges()}, lights=["A"], scenes=range(n), num_threads=2, progress=False)
        c = rep.cells()[0]
        rows.append((name, n, tp, outputs, float(np.median(times)), train_s, c))
        print(f"{name}: ppf-meam {c.true_positives}/{c.outputs} right, {c.median_time_ms:.0f} ms per scene", flush=True)
    print("\n| part | scenes | OpenCV PPF3DDetector success | OpenCV ms / scene | OpenCV training s | ppf-meam PPF-MEAM (Canny, A) success | ppf-meam ms / scene |")
    print("|---|---|---|---|---|---|---|")
    for name, n, tp, out, ms, tr, c in rows:
        rate = 100 * tp / out if out else 0.0
        print(f"| {name} | {n} | {rate:.1f} % ({tp}/{out}) | {ms:.0f} | {tr:.1f} | {100 * c.success_rate:.1f} % ({c.true_positives}/{c.outputs}) | {c.median_time_ms:.0f} |")


if __name__ == "__main__":
    main()
