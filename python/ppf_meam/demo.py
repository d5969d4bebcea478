"""The built-in demos. Need nothing outside the package.

- :func:`run_bin_demo` (``ppf-meam demo``): simulate a few bins of a built-in part, build its
  MEAM model, estimate poses under lights A / B / C with DLED and with Canny, print the paper's
  table and write the overlays.
- :func:`run_engine_demo` (``ppf-meam engine-demo``): the matching engine alone, S2S and
  B2B-TL, on point sets with known poses (no rendering)."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import numpy as np

from ._validate import InvalidInputError, as_path, whole
from .mesh import crease_edges
from .model import MatchConfig, PPFModel
from .parts import l_bracket
from .evaluation import pose_error
from .synthetic import make_oriented_scene

__all__ = ["run_bin_demo", "run_engine_demo", "DemoRow"]

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class DemoRow:
    kind: str
    scene: int
    instances: int
    found: int
    worst_rotation_deg: float
    worst_translation: float
    match_ms: float


def _match_to_truth(poses: np.ndarray, truths: np.ndarray, tol_deg: float, tol_t: float) -> list[tuple[float, float]]:
    """Best error per ground-truth instance among the returned poses (each pose used once)."""
    used: set[int] = set()
    errors = []
    for T in truths:
        best = None
        for i, P in enumerate(poses):
            if i in used:
                continue
            r, t = pose_error(P, T)
            if r <= tol_deg and t <= tol_t and (best is None or t < best[2]):
                best = (i, r, t)
        if best is not None:
            used.add(best[0])
            errors.append((best[1], best[2]))
    return errors


def _check_report(report: object) -> None:
    if not callable(report):
        raise InvalidInputError(f"`report` must be a function taking a line of text, got {type(report).__name__}")


def run_engine_demo(
    *, scenes: int = 3, instances: int = 3, seed: int = 0, num_threads: int | None = None, report: Callable[[str], None] = logger.info
) -> list[DemoRow]:
    """Build surface and boundary models of the built-in L bracket and match synthetic scenes.

    Each line of the human-readable account goes to ``report`` (the log by default; the CLI
    prints it)."""
    scenes, instances = whole(scenes, "scenes", 1, 1000), whole(instances, "instances", 1, 100)
    _check_report(report)
    mesh = l_bracket()
    d = float(np.linalg.norm(mesh.extents))
    rng = np.random.default_rng(whole(seed, "seed", 0, 2**63 - 1))
    edge_p, edge_t = crease_edges(mesh, min_angle_deg=30.0, spacing=0.01 * d)
    surf_p, face = mesh.sample(6000, return_index=True, seed=seed)
    surf_n = mesh.face_normals[face]
    rows: list[DemoRow] = []
    models: list[tuple[Literal["boundary", "surface"], tuple[np.ndarray, np.ndarray]]] = [("boundary", (edge_p, edge_t)), ("surface", (surf_p, surf_n))]
    for kind, (p, n) in models:
        t0 = time.perf_counter()
        model = PPFModel.build(p, n, kind=kind, units="mm", diameter=d, num_threads=num_threads)
        build_ms = (time.perf_counter() - t0) * 1e3
        report(f"{kind:8s} model: {model.n_points} points, {model.n_entries} table entries, built in {build_ms:.0f} ms")
        for s in range(scenes):
            scene = make_oriented_scene(
                p, n, diameter=d, rng=rng, n_instances=instances, kind=kind, occlusion=0.5, occluders=3,
                clutter_segments=30 if kind == "boundary" else 10,
            )
            # Flat faces make many surface pairs share a key; a coarser voting scene keeps
            # the surface demo quick (the boundary model needs no such help).
            cfg = MatchConfig(max_results=instances, scene_sampling_fraction=0.0 if kind == "boundary" else 0.06)
            res = model.match(scene.points, scene.directions, cfg, num_threads=num_threads)
            errs = _match_to_truth(res.poses, scene.poses, 5.0, 0.05 * d)
            row = DemoRow(kind, s, instances, len(errs), max((e[0] for e in errs), default=float("nan")), max((e[1] for e in errs), default=float("nan")), res.timings_ms["total"])
            rows.append(row)
            report(
                f"  scene {s}: {scene.n_points:5d} points, found {row.found}/{instances} within 5 deg / 0.05 D, "
                f"worst error {row.worst_rotation_deg:.2f} deg / {row.worst_translation:.2f} mm, "
                f"match {row.match_ms:.0f} ms (voting {res.timings_ms['voting']:.0f}, ICP {res.timings_ms['refinement']:.0f})"
            )
    return rows


def run_bin_demo(
    out: str,
    *,
    part: str = "l_bracket",
    scenes: int = 3,
    parts_per_scene: int = 10,
    lights: tuple[str, ...] = ("A", "B", "C"),
    seed: int = 0,
    num_threads: int | None = None,
    cloud_edges: bool = False,
    report: Callable[[str], None] = logger.info,
):
    """Simulate ``scenes`` bins of a built-in part into ``out``/dataset, build its MEAM model,
    evaluate DLED and Canny under ``lights`` (with the cloud's own edges added to dark images',
    :class:`~ppf_meam.estimator.CloudEdges`, when ``cloud_edges``) and write results and
    overlays to ``out``. Returns the :class:`~ppf_meam.evaluate.EvaluationReport`."""
    from pathlib import Path

    from .dled import DLED, default_model_path
    from .estimator import CannyEdges, CloudEdges, EstimatorConfig
    from .evaluate import evaluate_dataset, write_report
    from .meam import build_meam_model
    from .parts import builtin_part
    from .simulation.dataset import simulate_dataset

    _check_report(report)
    root = as_path(out, "out")
    mesh = builtin_part(part)
    t0 = time.perf_counter()
    ds = simulate_dataset(mesh, root / "dataset", part_name=part, scenes=scenes, parts_per_scene=parts_per_scene, lights=lights, seed=seed, num_threads=num_threads or 0)
    report(f"simulated {scenes} bins of {parts_per_scene} x {part} under lights {', '.join(lights)} in {time.perf_counter() - t0:.0f} s -> {ds.root}")
    t0 = time.perf_counter()
    model = build_meam_model(mesh, num_threads=num_threads)
    report(f"MEAM model: {model.n_views} views, {model.n_points} edge points, {model.n_entries} table entries, built in {time.perf_counter() - t0:.1f} s")
    detectors: dict = {}
    if default_model_path().is_file():
        detectors["DLED PPF-MEAM"] = DLED(num_threads=num_threads)
    detectors["PPF-MEAM (Canny)"] = CannyEdges()
    config = None
    if cloud_edges:
        detectors = {f"{name} + cloud edges": d for name, d in detectors.items()}
        config = EstimatorConfig(cloud_edges=CloudEdges())
    rep = evaluate_dataset(ds, model, detectors=detectors, lights=lights, part=part, overlay_dir=root / "overlays", estimator_config=config, num_threads=num_threads)
    paths = write_report([rep], root)
    report(rep.to_markdown())
    report(f"results: {paths['markdown']}, {paths['json']}, {paths['plot']}; overlays (poses in rank colours red, green, blue, yellow, magenta): {root / 'overlays'}")
    return rep
