"""``ppf-meam evaluate``: run an estimator over a simulated dataset, light by light, and report
the paper's figures (success rate = true positives / output poses, recall of instances at least
50 % visible, time per scene) as tables shaped like the paper's Tables I–IV, in JSON and
Markdown, with an overlay picture per scene and a summary plot.

Correctness is automatic (DESIGN.md §4): a pose is a true positive when its symmetry-aware MSSD
to a distinct ground-truth instance is below 0.1 D (:func:`ppf_meam.evaluation.score_poses`).
Beside it, each cell reports the success rate when a pose also counts as right where its visible
surface matches an instance's (BOP's VSD below 0.3, tau = 0.1 D; :func:`ppf_meam.evaluation.vsd`):
what the sensor's view can judge. The gap between the two is the share of poses that only a view
from elsewhere could tell apart (a plate lying ridges down turned about its normal, a block seen
from the side turned end for end).
"""

from __future__ import annotations

import json
import logging
import os
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np
import trimesh

from ._atomic import write_bytes_atomic
from ._records import finite_or_null
from ._validate import InvalidInputError, as_intrinsics, as_path, as_pose, whole
from .estimator import EdgeDetector, Estimate, EstimatorConfig, PoseEstimator, _eight_bit, check_model_fits
from .mesh import describe_symmetries
from .evaluation import SuccessRates, _rigid_stack, match_greedy, matched_pose_errors, mssd_matrix, score_poses, symmetry_transforms, vsd
from .model import MAX_RESULTS, PPFModel

__all__ = ["RANK_COLOURS_BGR", "VSD_TAU", "VSD_DELTA", "VSD_THRESHOLD", "SensorDepth", "SceneResult", "Cell", "EvaluationReport", "evaluate_dataset", "draw_overlay", "summary_plot"]

logger = logging.getLogger(__name__)

#: The paper's rank colours, best pose first: red, green, blue, yellow, magenta (OpenCV BGR).
RANK_COLOURS_BGR: tuple[tuple[int, int, int], ...] = ((0, 0, 255), (0, 200, 0), (255, 0, 0), (0, 255, 255), (255, 0, 255))


@dataclass(frozen=True)
class SceneResult:
    """One scene under one light with one edge detector."""

    scene: int
    light: str
    detector: str
    true_positives: int
    outputs: int
    recalled: int
    visible_instances: int
    time_ms: float
    timings_ms: dict[str, float] = field(repr=False)
    matched: tuple[int, ...] = field(repr=False)
    scores: tuple[float, ...] = field(repr=False)
    #: Each pose's :attr:`~ppf_meam.model.Detection.turn_margin` (None where NaN).
    turn_margins: tuple[float | None, ...] = field(default=(), repr=False)
    #: True positives under MSSD or VSD (see the module docs), and each pose's instance or -1.
    vsd_true_positives: int = 0
    vsd_matched: tuple[int, ...] = field(default=(), repr=False)
    #: Each pose's :attr:`~ppf_meam.model.Detection.turn_confidence` (None where NaN).
    turn_confidences: tuple[float | None, ...] = field(default=(), repr=False)
    #: :attr:`~ppf_meam.estimator.Estimate.cloud_edges_added` and ``brightness``: whether the
    #: cloud's own edges were added (CloudEdges) and the image brightness that decided it
    #: (and whether the second stage weighed the image's contrast; None where not measured).
    cloud_edges_added: bool = False
    brightness: float | None = None
    #: How far each right pose (under MSSD) is from its instance: (MSSD / D, rotation error
    #: in degrees, translation error / D), symmetry-aware; None for a wrong pose.
    pose_errors: tuple[tuple[float, float, float] | None, ...] = field(default=(), repr=False)


@dataclass(frozen=True)
class Cell(SuccessRates):
    """Totals of one (detector, light) cell of the table."""

    detector: str
    light: str
    scenes: int
    true_positives: int
    outputs: int
    recalled: int
    visible_instances: int
    median_time_ms: float
    vsd_true_positives: int = 0
    #: Over the right poses (under MSSD): median MSSD / D and median rotation error in degrees
    #: (None without right poses).
    median_right_mssd: float | None = None
    median_right_rotation_deg: float | None = None

    @property
    def vsd_success_rate(self) -> float:
        return self.vsd_true_positives / self.outputs if self.outputs else 0.0


@dataclass(frozen=True)
class EvaluationReport:
    """All scene results of one part, and the table they make."""

    part: str
    diameter: float
    top_k: int
    results: tuple[SceneResult, ...]
    #: The symmetries the poses were judged with, in a few words (see describe_symmetries).
    symmetries: str = ""

    def cells(self) -> list[Cell]:
        keys = list(dict.fromkeys((r.detector, r.light) for r in self.results))
        out = []
        for det, light in keys:
            rs = [r for r in self.results if r.detector == det and r.light == light]
            right = np.array([e for r in rs for e in r.pose_errors if e is not None]).reshape(-1, 3)
            out.append(
                Cell(
                    det, light, len(rs), sum(r.true_positives for r in rs), sum(r.outputs for r in rs),
                    sum(r.recalled for r in rs), sum(r.visible_instances for r in rs), float(np.median([r.time_ms for r in rs])),
                    sum(r.vsd_true_positives for r in rs),
                    float(np.median(right[:, 0])) if len(right) else None, float(np.median(right[:, 1])) if len(right) else None,
                )
            )
        return out

    def to_json(self) -> dict:
        return {
            "part": self.part,
            "diameter": self.diameter,
            "top_k": self.top_k,
            "symmetries": self.symmetries,
            # A cell with no pose output has no success rate (null), not one of 0.
            "cells": [asdict(c) | {"success_rate": c.success_rate if c.outputs else None, "vsd_success_rate": c.vsd_success_rate if c.outputs else None,
                                   "recall": c.recall} for c in self.cells()],
            "scenes": [asdict(r) for r in self.results],
        }

    def to_markdown(self) -> str:
        """The paper's table: one row per edge detector, one column per light condition."""
        cells = self.cells()
        lights = list(dict.fromkeys(c.light for c in cells))
        dets = list(dict.fromkeys(c.detector for c in cells))
        by = {(c.detector, c.light): c for c in cells}
        head = (
            f"**{self.part}** (top {self.top_k} poses per scene; success rate = TP / output poses under MSSD, and under MSSD or VSD "
            "too (what the sensor's view can judge); recall of instances >= 50 % visible; the right poses' median rotation error "
            "and median MSSD (fraction of D); median time per scene"
            + (f"; symmetries: {self.symmetries}" if self.symmetries else "") + ")\n\n"
        )
        lines = ["| method | " + " | ".join(f"light {x}" for x in lights) + " |", "|---|" + "---|" * len(lights)]
        for d in dets:
            row = []
            for x in lights:
                c = by.get((d, x))
                if c is None:
                    row.append("")
                    continue
                accuracy = "" if c.median_right_rotation_deg is None else f", right poses {c.median_right_rotation_deg:.1f} deg / {c.median_right_mssd:.3f} D"
                rates = (f"{100 * c.success_rate:.1f} % ({c.true_positives}/{c.outputs}), with VSD {100 * c.vsd_success_rate:.0f} %" if c.outputs
                         else "no pose output (0/0)")
                row.append(f"{rates}, recall {100 * c.recall:.0f} %{accuracy}, {c.median_time_ms:.0f} ms")
            lines.append(f"| {d} | " + " | ".join(row) + " |")
        return head + "\n".join(lines) + "\n"


def draw_overlay(image: np.ndarray, mesh: trimesh.Trimesh, poses_camera: np.ndarray, K: np.ndarray, dist: np.ndarray, *, thickness: int = 2) -> np.ndarray:
    """The image (BGR) with each pose's projected model outline drawn in its rank colour (a
    pose with part of the model behind the camera, or projecting far outside the image, is not
    drawn)."""
    image = np.asarray(image)
    if not (image.dtype == np.uint8 or np.issubdtype(image.dtype, np.floating)) or not (image.ndim == 2 or (image.ndim == 3 and image.shape[2] == 3)) or 0 in image.shape:
        raise InvalidInputError(f"`image` must be a gray or BGR image (uint8, or float in [0, 1] as a Scene takes it), got shape {image.shape} {image.dtype}")
    image = _eight_bit(image)
    poses = _rigid_stack(poses_camera, "poses_camera")
    K = as_intrinsics(K, "K")
    dist = np.asarray(dist, dtype=np.float64).ravel()
    if dist.size not in (0, 4, 5, 8, 12, 14) or not np.isfinite(dist).all():
        raise InvalidInputError(f"`dist` must be 0, 4, 5, 8, 12 or 14 finite distortion coefficients (OpenCV's), got {dist.size}")
    thickness = whole(thickness, "thickness", 1, 50)
    out = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR) if image.ndim == 2 else image.copy()
    h, w = out.shape[:2]
    # Worst rank first, so the best pose is drawn on top.
    for rank in range(min(len(poses), len(RANK_COLOURS_BGR)) - 1, -1, -1):
        T = poses[rank]
        pc = mesh.vertices @ T[:3, :3].T + T[:3, 3]
        if (pc[:, 2] <= 0).any():
            continue
        uv, _ = cv2.projectPoints(pc.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, dist)
        uv = uv.reshape(-1, 2)
        if not (np.isfinite(uv).all() and np.abs(uv).max() < 2**26):  # a vertex just in front of the camera: int32 with 2 fractional bits wraps
            continue
        mask = np.zeros((h, w), np.uint8)
        tri = np.round(uv[mesh.faces] * 4).astype(np.int32)  # 2 fractional bits
        # One call per triangle: fillPoly over many overlapping ones would cut holes (even-odd).
        for t in tri:
            cv2.fillConvexPoly(mask, t, 255, lineType=cv2.LINE_8, shift=2)
        contours, _ = cv2.findContours(mask, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_SIMPLE)
        cv2.drawContours(out, contours, -1, RANK_COLOURS_BGR[rank], thickness, lineType=cv2.LINE_AA)
    return out


def summary_plot(reports: Sequence[EvaluationReport], *, width: int = 900, bar_height: int = 320) -> np.ndarray:
    """A bar chart (BGR image) of success rate per part x light, one bar colour per detector."""
    width, bar_height = whole(width, "width", 300, 10_000), whole(bar_height, "bar_height", 100, 10_000)
    cells = [(r.part, c) for r in reports for c in r.cells()]
    dets = list(dict.fromkeys(c.detector for _, c in cells))
    groups = list(dict.fromkeys((p, c.light) for p, c in cells))
    colours = [(60, 60, 220), (60, 170, 60), (200, 120, 40), (40, 200, 220)]
    margin_l, margin_b, top = 60, 90, 40
    img = np.full((bar_height + margin_b + top, width, 3), 255, np.uint8)
    plot_w = width - margin_l - 20
    gw = plot_w / max(1, len(groups))
    bw = gw * 0.8 / max(1, len(dets))
    for pct in range(0, 101, 20):
        y = int(top + bar_height * (1 - pct / 100))
        cv2.line(img, (margin_l, y), (width - 20, y), (220, 220, 220), 1)
        cv2.putText(img, f"{pct}%", (5, y + 5), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    by = {(p, c.light, c.detector): c for p, c in cells}
    for g, (part, light) in enumerate(groups):
        x0 = margin_l + g * gw + gw * 0.1
        for k, det in enumerate(dets):
            c = by.get((part, light, det))
            if c is None or not c.outputs:  # no pose output: no rate to draw (not one of 0)
                continue
            y = int(top + bar_height * (1 - c.success_rate))
            cv2.rectangle(img, (int(x0 + k * bw), y), (int(x0 + (k + 1) * bw) - 2, top + bar_height), colours[k % len(colours)], -1)
        cv2.putText(img, light, (int(margin_l + g * gw + gw / 2 - 5), top + bar_height + 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
        if g == 0 or groups[g - 1][0] != part:
            cv2.putText(img, part, (int(margin_l + g * gw), top + bar_height + 40), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    for k, det in enumerate(dets):
        x = margin_l + 10 + k * 180
        cv2.rectangle(img, (x, top + bar_height + 58), (x + 14, top + bar_height + 72), colours[k % len(colours)], -1)
        cv2.putText(img, det, (x + 20, top + bar_height + 71), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, "success rate (TP / output poses)", (margin_l, 25), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 0), 1, cv2.LINE_AA)
    return img


#: VSD's depth tolerance tau (0.1 D, as MSSD's threshold) and visibility tolerance delta
#: (fractions of D), and the error below which a pose counts as right under VSD.
VSD_TAU, VSD_DELTA, VSD_THRESHOLD = 0.1, 0.05, 0.3


class SensorDepth:
    """The part alone rendered into the sensor's pixel grid (NaN = no surface), drawn only in
    the window its bounding box projects to."""

    def __init__(self, mesh: trimesh.Trimesh, K: np.ndarray, width: int, height: int, threads: int) -> None:
        self.mesh, self.K, self.width, self.height, self.threads = mesh, np.asarray(K, dtype=np.float64), width, height, threads
        self.corners = trimesh.bounds.corners(mesh.bounds)

    def __call__(self, pose: np.ndarray) -> np.ndarray:
        from .simulation.camera import Camera
        from .simulation.pile import ray_scene
        from .simulation.render import render_geometry

        pose = as_pose(pose, "pose")
        out = np.full((self.height, self.width), np.nan, np.float32)
        c = self.corners @ pose[:3, :3].T + pose[:3, 3]
        if np.all(c[:, 2] > 0):
            uv = (c @ self.K.T)[:, :2] / c[:, 2:3]
            x0, y0 = np.maximum(np.floor(uv.min(axis=0)).astype(int) - 1, 0)
            x1, y1 = np.minimum(np.ceil(uv.max(axis=0)).astype(int) + 2, [self.width, self.height])
        else:  # the box reaches behind the sensor: its projection bounds nothing, draw it all
            x0, y0, x1, y1 = 0, 0, self.width, self.height
        if x1 <= x0 or y1 <= y0:
            return out
        K = self.K.copy()
        K[0, 2] -= x0
        K[1, 2] -= y0
        v = self.mesh.vertices @ pose[:3, :3].T + pose[:3, 3]
        window = Camera(K, np.zeros(5), int(x1 - x0), int(y1 - y0), np.eye(4))
        out[y0:y1, x0:x1] = render_geometry(ray_scene(v, self.mesh.faces, np.zeros(len(self.mesh.faces)), self.threads), window, num_threads=self.threads).depth
        return out


def _vsd_matches(
    poses: np.ndarray, truths: np.ndarray, shape_errors: np.ndarray, scene_depth: np.ndarray, render, truth_depth: dict, centre: np.ndarray, diameter: float
) -> tuple[int, ...]:
    """Each pose's instance when a pose counts as right under MSSD (``shape_errors``, the
    (poses, instances) MSSD matrix; below 0.1 D) or under VSD
    (below ``VSD_THRESHOLD``), greedy in rank order as for MSSD alone; -1 for none. Only
    instances whose centre lies within D of the pose's are compared, and a pose is rendered
    only when MSSD alone does not already make it right."""
    est_depth: dict[int, np.ndarray] = {}

    def error(k: int, i: int) -> float | None:
        # MSSD-right pairs (below 1) rank before VSD-right ones (1 to 2): a pose takes the
        # instance MSSD gives it when it can, so no pose right under MSSD alone is lost.
        by_shape = shape_errors[k, i] / (0.1 * diameter)
        if by_shape < 1:
            return by_shape
        ck = poses[k][:3, :3] @ centre + poses[k][:3, 3]
        ci = truths[i][:3, :3] @ centre + truths[i][:3, 3]
        if np.linalg.norm(ck - ci) > diameter:
            return None  # too far apart to share a visible surface; not worth rendering
        if k not in est_depth:
            est_depth[k] = render(poses[k])
        if i not in truth_depth:
            truth_depth[i] = render(truths[i])
        return 1.0 + vsd(est_depth[k], truth_depth[i], scene_depth, tau=VSD_TAU * diameter, delta=VSD_DELTA * diameter) / VSD_THRESHOLD

    return match_greedy(len(poses), len(truths), error, 2.0)


def evaluate_dataset(
    dataset,
    model: PPFModel,
    *,
    detectors: Mapping[str, EdgeDetector],
    lights: Sequence[str] | None = None,
    part: str | None = None,
    symmetries: np.ndarray | None = None,
    top_k: int = 5,
    estimator_config=None,
    overlay_dir: str | os.PathLike[str] | None = None,
    scenes: Sequence[int] | None = None,
    num_threads: int | None = None,
    progress: bool | None = None,
) -> EvaluationReport:
    """Estimate every scene of ``dataset`` (a :class:`~ppf_meam.simulation.SimDataset`) under
    each light with each edge detector and score the top ``top_k`` poses.

    ``lights``: the conditions to use (default: all the dataset has). ``symmetries``: the
    part's (S, 4, 4) symmetry transforms (default: from the dataset's ``dataset.json``).
    ``overlay_dir``: write
    ``{detector}_{light}_{scene:06d}.png`` there, the top poses drawn in rank colours.
    """
    from tqdm import tqdm

    if not detectors:
        raise InvalidInputError("`detectors` must name at least one edge detector")
    top_k = whole(top_k, "top_k", 1, MAX_RESULTS)
    if len(dataset) == 0:
        raise InvalidInputError(f"`dataset` {dataset.root} has no scenes")
    lights = list(lights) if lights is not None else list(dataset.info.get("lights", []))  # a mapping's keys: each once
    if len(set(lights)) != len(lights):  # each scene was counted once per mention
        raise InvalidInputError(f"`lights` names a light more than once: {lights}")
    mesh = dataset.part_mesh()
    check_model_fits(model, mesh.extents, "the dataset's part")
    points = np.asarray(mesh.sample(2000, seed=0)) if len(mesh.faces) else mesh.vertices
    if symmetries is None:
        judged_with = describe_symmetries(dataset.info)
        symmetries = symmetry_transforms(dataset.info)
    else:
        judged_with = f"{len(symmetries)} transforms, identity included (given)"
    cfg = estimator_config or EstimatorConfig()
    cfg = replace(cfg, match=replace(cfg.match, max_results=top_k))
    estimators = {name: PoseEstimator(model, edges=det, config=cfg, surface=mesh, num_threads=num_threads) for name, det in detectors.items()}
    out_dir = Path(overlay_dir) if overlay_dir is not None else None
    if out_dir is not None:
        out_dir.mkdir(parents=True, exist_ok=True)
    results = []
    indices = list(scenes) if scenes is not None else list(range(len(dataset)))
    for i in tqdm(indices, desc="evaluating", unit="scene", disable=None if progress is None else not progress):
        rec = dataset[i]
        missing = [x for x in lights if x not in rec.images]
        if missing:
            raise InvalidInputError(f"`lights`: scene {i} of {dataset.root} has no image for {missing} (it has {sorted(rec.images)})")
        render = SensorDepth(mesh, rec.sensor_K, rec.cloud.shape[1], rec.cloud.shape[0], num_threads or 0)
        truth_depth: dict[int, np.ndarray] = {}  # rendered once per scene, for every light and detector
        for light in lights:
            scene = rec.scene(light)
            for name, est in estimators.items():
                e: Estimate = est.estimate(scene)
                shape_errors = mssd_matrix(e.poses_sensor, rec.T_sensor_model, points, symmetries)
                s = score_poses(e.poses_sensor, rec.T_sensor_model, points, model.diameter, symmetries=symmetries, visibility=rec.visib_sensor, errors=shape_errors)
                by_vsd = _vsd_matches(e.poses_sensor, rec.T_sensor_model, shape_errors, rec.cloud[..., 2], render, truth_depth, mesh.bounds.mean(axis=0), model.diameter)
                total = e.time_without_edges_ms + e.timings_ms.get("edges", 0.0)
                results.append(
                    SceneResult(i, light, name, s.true_positives, s.outputs, s.recalled, s.visible_instances, total, dict(e.timings_ms), s.matched,
                                tuple(float(d.score) for d in e.match.detections),
                                tuple(None if np.isnan(d.turn_margin) else float(d.turn_margin) for d in e.match.detections),
                                sum(m >= 0 for m in by_vsd), by_vsd,
                                tuple(None if np.isnan(d.turn_confidence) else float(d.turn_confidence) for d in e.match.detections),
                                e.cloud_edges_added, e.brightness,
                                matched_pose_errors(e.poses_sensor, rec.T_sensor_model, s.matched, shape_errors, model.diameter, symmetries))
                )
                if out_dir is not None:
                    png = cv2.imencode(".png", draw_overlay(rec.images[light], mesh, e.poses_camera, rec.camera_K, rec.camera_dist))[1]
                    write_bytes_atomic(out_dir / f"{name}_{light}_{i:06d}.png", png.tobytes())
    return EvaluationReport(part or str(dataset.info.get("part", "part")), model.diameter, top_k, tuple(results), judged_with)


def write_report(reports: Sequence[EvaluationReport], out: str | os.PathLike[str]) -> dict[str, Path]:
    """``results.json``, ``results.md`` and ``summary.png`` in ``out`` (each written atomically).
    ``results.json`` is strict JSON: a number that is not finite is written as null."""
    if isinstance(reports, EvaluationReport) or not isinstance(reports, Sequence) or not reports or not all(isinstance(r, EvaluationReport) for r in reports):
        raise InvalidInputError(f"`reports` must be a non-empty list of EvaluationReport (from evaluate_dataset), got {reports!r:.100}")
    root = as_path(out, "out")
    try:
        root.mkdir(parents=True, exist_ok=True)
    except (FileExistsError, NotADirectoryError):
        raise InvalidInputError(f"`out`: {root} must be a folder (a file is in the way)") from None
    paths = {"json": root / "results.json", "markdown": root / "results.md", "plot": root / "summary.png"}
    write_bytes_atomic(paths["json"], json.dumps(finite_or_null([r.to_json() for r in reports]), indent=1, allow_nan=False).encode())
    write_bytes_atomic(paths["markdown"], "\n".join(r.to_markdown() for r in reports).encode())
    write_bytes_atomic(paths["plot"], cv2.imencode(".png", summary_plot(reports))[1].tobytes())
    return paths
