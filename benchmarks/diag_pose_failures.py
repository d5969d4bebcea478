"""Where the wrong poses of a simulated bin come from: the voting or the second stage.

For each scene (light A, Canny unless told) it prints how many of the voted candidates handed to the
second stage are right, how many of the final top poses are right, and for every wrong top
pose: its MSSD to the nearest instance, the instance whose centre is nearest (its visible
fraction, centre distance and rotation error), and the score that instance's true pose gets
when put through the same second stage (higher than the wrong pose's: a search problem; lower:
a scoring problem), how well each explains the image's edges (the second stage's image
score, unrefined), and how different the wrong and the true pose look to the sensor: BOP's visible surface
discrepancy (:func:`ppf_meam.evaluation.vsd`, with the scene's occlusions, tau = 0.1 D), as
``ppf-meam evaluate`` takes it. A wrong pose below 0.3 is one the sensor's view cannot tell from
the truth: a box seen from the side, with its holes out of sight, is the same box turned end
for end. For the ridged plate and the drilled block it also counts the parts whose side the
view decides (bench_turn_bound.py's rule: at least half visible, the deciding face at a cosine
of at least 0.3 to the camera) by whether a right pose of them was output, was among the
candidates only (a ranking problem) or was not found (a search problem).

    python benchmarks/diag_pose_failures.py DATASET [--scenes 6] [--light A] [--edges canny|dled] [--surface field=value,...] [--threads 2]

DATASET: a simulated dataset folder (e.g. from `ppf-meam simulate` or the bench_paper_table
cache, /tmp/ppf-meam-bins/pipe_tee_20x12).
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass, field, replace
from typing import Any

import cv2
import numpy as np
from bench_paper_table import estimator_config
from bench_turn_bound import ONE_SIDED, decidable

from ppf_meam.dled import DLED
from ppf_meam.estimator import CannyEdges, PoseEstimator
from ppf_meam.evaluate import VSD_DELTA, VSD_TAU, VSD_THRESHOLD, SensorDepth
from ppf_meam.evaluation import mssd, symmetric_pose_error, symmetry_transforms, vsd
from ppf_meam.meam import build_meam_model
from ppf_meam.simulation.dataset import SimDataset



def _rotation_axis(R: np.ndarray) -> np.ndarray:
    """Unit axis of a rotation matrix (any unit vector for the identity)."""
    w, v = np.linalg.eig(R)
    a = np.real(v[:, np.argmin(np.abs(w - 1))])
    return a / np.linalg.norm(a) * (1 if a[np.argmax(np.abs(a))] > 0 else -1)


@dataclass
class RecordingEstimator:
    """A simulated dataset's part, its model and an estimator whose second stage keeps what it
    was given (``seen``: the first call of a scene as ``"call"``, every candidate it refined
    as ``"candidates"``), so that other poses can be put through the same second stage
    (``second_stage``, the estimator's own). Clear ``seen`` before each scene."""

    ds: SimDataset
    mesh: Any
    model: Any
    points: np.ndarray
    symmetries: Any
    est: PoseEstimator
    second_stage: Any
    seen: dict = field(default_factory=dict)


def recording_estimator(dataset: str, edges: str, surface: str, threads: int) -> RecordingEstimator:
    """See :class:`RecordingEstimator`; ``edges``: canny or dled (the shipped model),
    ``surface``: SurfaceRefinement overrides as bench_paper_table's --surface."""
    ds = SimDataset(dataset)
    mesh = ds.part_mesh()
    model = build_meam_model(mesh, num_threads=threads)
    detector = DLED(num_threads=threads) if edges == "dled" else CannyEdges()
    est = PoseEstimator(model, edges=detector, surface=mesh, config=estimator_config(surface), num_threads=threads)
    r = RecordingEstimator(ds, mesh, model, np.asarray(mesh.sample(2000, seed=0)), symmetry_transforms(ds.info), est, est._refine_on_surface)

    def recording(detections, stage, sr, **options):
        # The first call of a scene holds the voted candidates; focused voting adds its own.
        r.seen.setdefault("call", (detections, stage, sr))
        r.seen.setdefault("candidates", []).extend(detections)
        return r.second_stage(detections, stage, sr, **options)

    est._refine_on_surface = recording
    return r


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dataset")
    ap.add_argument("--scenes", type=int, default=6)
    ap.add_argument("--light", default="A")
    ap.add_argument("--edges", choices=("canny", "dled"), default="canny", help="the edge detector (dled: the shipped model)")
    ap.add_argument("--surface", default="", help="SurfaceRefinement overrides, e.g. image_weight=1")
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    # Keep what the second stage was given, to rescore true poses through it.
    r = recording_estimator(args.dataset, args.edges, args.surface, args.threads)
    ds, mesh, model, points, symmetries, est, seen, second_stage = r.ds, r.mesh, r.model, r.points, r.symmetries, r.est, r.seen, r.second_stage
    diameter = model.diameter

    def second_stage_of(detection):
        """What ``detection`` becomes through the second stage of the scene just estimated
        (None: dropped)."""
        _, stage, sr = seen["call"]
        out = second_stage((detection,), stage, sr)
        return out[0] if out else None

    centre = mesh.centroid
    totals = {"candidates": 0, "right candidates": 0, "top": 0, "right top": 0, "wrong but alike": 0}
    one_sided = ONE_SIDED.get(ds.info.get("part"))
    decided = {"output": 0, "candidate only": 0, "not found": 0}
    for i in range(min(args.scenes, len(ds))):
        rec = ds[i]
        truths = rec.T_sensor_model
        scene = rec.scene(args.light)
        render = SensorDepth(mesh, rec.sensor_K, rec.cloud.shape[1], rec.cloud.shape[0], args.threads)
        seen.clear()
        e = est.estimate(scene)
        edge_distance = cv2.distanceTransform(np.where(e.edges, 0, 255).astype(np.uint8), cv2.DIST_L2, 3)

        def right(P: np.ndarray) -> bool:
            return min(mssd(P, T, points, symmetries) for T in truths) < 0.1 * diameter

        cands = seen.get("candidates", ())
        n_right_c = sum(right(d.pose) for d in cands)
        n_right = sum(right(P) for P in e.poses_sensor)
        for k, v in (("candidates", len(cands)), ("right candidates", n_right_c), ("top", len(e)), ("right top", n_right)):
            totals[k] += v
        print(f"scene {i}: right candidates {n_right_c}/{len(cands)}, right top poses {n_right}/{len(e)}")
        for d in e.match.detections:
            if right(d.pose):
                continue
            err = min(mssd(d.pose, T, points, symmetries) for T in truths) / diameter
            c = d.pose[:3, :3] @ centre + d.pose[:3, 3]
            dc = [np.linalg.norm(c - (T[:3, :3] @ centre + T[:3, 3])) for T in truths]
            j = int(np.argmin(dc))
            rot, _ = symmetric_pose_error(d.pose, truths[j], symmetries)
            rescored = second_stage_of(replace(d, pose=truths[j]))
            true_score = true_turn = true_moved = float("nan")
            if rescored is not None:
                true_score, true_turn = rescored.score, rescored.turn_confidence
                true_moved = mssd(rescored.pose, truths[j], points, symmetries) / diameter
            # How well each explains the image's edges: about equal = the image cannot tell
            # them apart (a scoring problem), the truth far higher = a search problem.
            edge_pose, edge_truth = est._image_edge_scores(np.array([d.pose, truths[j]]), scene, e.edges, edge_distance, est.config.surface.edge_tolerance_px)
            # The turn's axis in the model frame, and whether the instance shows the sensor its
            # model +z side (a plate's ridges, say).
            axis = _rotation_axis(truths[j][:3, :3].T @ d.pose[:3, :3])
            up = truths[j][:3, :3] @ [0.0, 0.0, 1.0]
            towards = -(truths[j][:3, :3] @ centre + truths[j][:3, 3])
            facing = float(up @ towards / np.linalg.norm(towards))
            discrepancy = vsd(render(d.pose), render(truths[j]), rec.cloud[..., 2], tau=VSD_TAU * diameter, delta=VSD_DELTA * diameter)
            totals["wrong but alike"] += int(discrepancy < VSD_THRESHOLD)
            print(
                f"  wrong: score {d.score:.3f} (turn confidence {d.turn_confidence:.2f}), MSSD {err:.2f} D; nearest instance {j} (visible {rec.visib_sensor[j]:.2f}) "
                f"centre {dc[j] / diameter:.2f} D away, turned {rot:.0f} deg about model axis {np.round(axis, 2).tolist()}; "
                f"its +z faces the sensor by {facing:+.2f}; its true pose rescored {true_score:.3f} "
                f"(turn confidence {true_turn:.2f}, refined {true_moved:.3f} D from the truth); "
                f"image edge score {edge_pose:.2f} against the truth's {edge_truth:.2f}; "
                f"VSD {discrepancy:.2f}"
            )
        if one_sided is not None:
            # The parts whose side the view decides (bench_turn_bound's rule): found and output,
            # found among the candidates only (a ranking problem), or not found (a search one).
            for T_cam, v, T in zip(rec.T_cam_model, rec.visib_camera, truths):
                if decidable(T_cam, v, 0.5, 0.3, one_sided=one_sided):
                    found = [mssd(P, T, points, symmetries) < 0.1 * diameter for P in [*e.poses_sensor, *(c.pose for c in e.candidates)]]
                    decided["output" if any(found[: len(e)]) else "candidate only" if any(found) else "not found"] += 1
    print(totals)
    if one_sided is not None:
        print(f"parts whose side the view decides (>= 50 % visible, deciding face at cosine >= 0.3), right pose: {decided}")


if __name__ == "__main__":
    main()
