"""ppf-meam (S2S surface matcher) vs OpenCV's Drost PPF detector on the real Stanford bunny scans.

What is measured
----------------
The 8 Stanford bunny range scans (bun000 ... top2, organized 400x512 grids, metres) are matched
against the ``bun_zipper.ply`` reconstruction by two point-pair-feature pipelines, on 2 cores:

* **ppf-meam**: ``PPFModel.build(kind="surface", units="m")`` (default sampling 0.04 D) and
  ``model.match`` with the default ``MatchConfig`` (20 % of the sampled scene points as
  reference points, verification, clustering, point-to-plane ICP inside ``match``).
* **OpenCV**: ``cv2.ppf_match_3d_PPF3DDetector`` (Drost et al. 2010, opencv_contrib
  ``surface_matching``) followed by ``cv2.ppf_match_3d_ICP``.

Both get *identical input*: the model is the mesh's 34,834 referenced vertices with the mesh's
vertex normals (each library subsamples them itself), and every scene is the scan's valid
points with normals from ``ppf_meam.estimate_normals_organized`` (5 mm, 5x5 window, oriented
to the scanner).  Normal estimation is timed once per scan and added to both pipelines'
end-to-end time, because both need it.

Per scan and method the script runs every stage exactly once and records:

* ``match``  - the detector call without ICP (ours: wall time of ``model.match`` minus its
  ``timings_ms['refinement']``; OpenCV: ``detector.match``, incl. building the (N, 6) array),
* ``ICP``    - ours: ``timings_ms['refinement']``; OpenCV: ``ICP.registerModelToScene``,
* ``end-to-end`` = normals + match + ICP,
* the error of the top pose (OpenCV: most votes) against the ``bun.conf`` registration
  (``inv(T_model_scan)``), after ICP and, for reference, before it (ours: an extra, untimed
  ``match`` with ``refine=False``). A scan counts as correct when the geodesic rotation error is
  <= 5 deg and the translation error <= 0.05 D (D = 0.198 m, ppf-meam's model diameter).

plus the model build / training time, and CPU-time / wall-time of the match stage (which shows
how many cores a stage actually used). The table gives medians and totals over the 8 scans and
OpenCV/ours ratios (> 1 means ppf-meam is faster).

OpenCV parameters and why
-------------------------
* ``PPF3DDetector(relativeSamplingStep=0.05, relativeDistanceStep=0.05, numAngles=30)`` - the
  values of OpenCV's own sample (``ppf_load_match.cpp``). OpenCV samples the model on a grid of
  ``int(1/0.05) = 20`` cells per bounding-box axis: 1,324 model points, close to ppf-meam's
  1,183 (0.04 D voxels). ``relativeSamplingStep=0.025`` (40 cells per axis) gives 5,394 model
  points, i.e. 16.6x as many pairs; its training had not finished after 23 minutes (1.4 GB
  resident) on one core, far beyond this benchmark's 10-minute budget, so it is not used.
* Scene sampling. ``match(scene, relativeSceneSampleStep, relativeSceneDistance)`` quantizes the
  scene on a grid of ``int(1/relativeSceneDistance)`` cells per axis of the *scene's own*
  bounding box, not the model's. To give the scene the model's absolute sampling step, the cell
  count is scaled by the ratio of the bounding-box diagonals:
  ``n = round(20 * scene_diag / model_diag)`` and ``relativeSceneDistance = 1 / (n + 0.5)``
  (the +0.5 protects the ``int(1/x)`` in OpenCV from rounding down). The scans give 18-22 cells.
  Using the model's 0.05 unchanged, or scaling by the largest extent instead of the diagonal,
  gave the same correctness (8/8 after ICP) in trials.
* ``relativeSceneSampleStep``: every ``int(1/x)``-th sampled scene point is a reference point.
  Two settings are reported side by side, both 8/8 correct after ICP in trials (1/10 as well):
  ``1/5`` = the same 20 % reference-point share as ppf-meam's default, and ``1/40`` = OpenCV's
  sample, about 6x faster and, with ICP, as correct on these scans.
* ``ICP(iterations=100, tolerence=0.005, rejectionScale=2.5, numLevels=8)`` on the 2 best-voted
  poses against the full model and full scene, as in OpenCV's sample; the best-voted pose stays
  the reported one.

Things to know about OpenCV's implementation (opencv_contrib 4.x / 5.x ``ppf_match_3d.cpp``):

* ``trainModel`` ignores ``relativeDistanceStep``: the distance step is
  ``relativeSamplingStep * bbox diagonal``.
* ``setSearchParams`` is not exposed to Python, so pose clustering uses its defaults: the position
  threshold is ``relativeSamplingStep`` taken as an *absolute* length (0.05 m = 0.25 D here) and
  the rotation threshold, computed from the angle step in radians as if it were degrees, is about
  30 rad, i.e. no rotation check. Top poses before ICP are therefore typically 6-12 deg off.
* Training and matching are single-threaded in the pip wheels (built with the pthreads parallel
  framework, not OpenMP; the ``#pragma omp`` loops do not run in parallel), so
  ``cv2.setNumThreads(2)`` does not speed them up; the CPU/wall row shows it.

How to run
----------
::

    pip install . opencv-contrib-python-headless
    # opencv-contrib-python-headless and opencv-python-headless both install the `cv2` module;
    # if the latter is present (e.g. pulled in by another package), replace it:
    pip uninstall -y opencv-python-headless
    pip install --force-reinstall --no-deps opencv-contrib-python-headless
    python benchmarks/bench_bunny_vs_opencv.py [--json] [--data DIR]

The data are expected in ``../shared/data/stanford_bunny_scans`` next to the repository
(``data/*.ply``, ``data/bun.conf``, ``reconstruction/bun_zipper.ply``). The process pins itself to
2 CPUs. Expected run time: about 2-3 minutes, most of it OpenCV's training and matching.
``--json`` prints one JSON document (settings, per-scan rows, summaries) instead of the table.
"""

from __future__ import annotations

import os

# Two cores for everything, before numpy / OpenCV / Rayon start their thread pools.
for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "RAYON_NUM_THREADS"):
    os.environ.setdefault(_v, "2")
if hasattr(os, "sched_setaffinity"):
    try:
        os.sched_setaffinity(0, sorted(os.sched_getaffinity(0))[:2])
    except OSError:
        pass

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

THREADS = 2
DEFAULT_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "stanford_bunny_scans"

ROT_TOL_DEG = 5.0
TRANS_TOL_D = 0.05

CV_SAMPLING_STEP = 0.05
CV_DISTANCE_STEP = 0.05
CV_NUM_ANGLES = 30
CV_SCENE_REF_STEPS = (("1/5", 1.0 / 5.0), ("1/40", 1.0 / 40.0))
CV_ICP = dict(iterations=100, tolerence=0.005, rejectionScale=2.5, numLevels=8)
CV_ICP_POSES = 2


def _fail(msg: str) -> None:
    print(f"bench_bunny_vs_opencv: {msg}", file=sys.stderr)
    sys.exit(2)


def _import_libs():  # type: ignore[no-untyped-def]
    try:
        import ppf_meam as pm
        from ppf_meam import datasets
        from ppf_meam.evaluation import pose_error
    except ImportError as e:
        _fail(f"cannot import ppf_meam ({e}); install it with `pip install .` from the repository root")
    try:
        import cv2
    except ImportError as e:
        _fail(f"cannot import cv2 ({e}); `pip install opencv-contrib-python-headless`")
    if not hasattr(cv2, "ppf_match_3d_PPF3DDetector"):
        _fail(
            f"cv2 {cv2.__version__} has no ppf_match_3d (not the contrib build). Run "
            "`pip uninstall -y opencv-python-headless && pip install --force-reinstall --no-deps "
            "opencv-contrib-python-headless`"
        )
    return pm, datasets, pose_error, cv2


class _Clock:
    """Wall and process-CPU time of a block, in seconds."""

    def __enter__(self) -> _Clock:
        self.w0, self.c0 = time.perf_counter(), time.process_time()
        return self

    def __exit__(self, *exc: object) -> None:
        self.wall = time.perf_counter() - self.w0
        self.cpu = time.process_time() - self.c0


def _bbox_diag(p: np.ndarray) -> float:
    return float(np.linalg.norm(p.max(0) - p.min(0)))


def _summary(rows: list[dict], n_scans: int) -> dict:
    def col(k: str) -> list[float]:
        return [r[k] for r in rows if r.get(k) is not None]

    out: dict = {}
    for k in ("match_s", "icp_s", "e2e_s"):
        v = col(k)
        out[k.replace("_s", "")] = {"median_s": statistics.median(v) if v else None, "total_s": sum(v) if v else None}
    mw, mc = sum(col("match_s")), sum(col("match_cpu_s"))
    out["match_cpu_per_wall"] = mc / mw if mw > 0 else None
    out["correct"] = sum(1 for r in rows if r["correct"])
    out["correct_before_icp"] = sum(1 for r in rows if r["correct_before_icp"])
    out["scans"] = n_scans
    rot = [r["rot_err_deg"] for r in rows if r["rot_err_deg"] is not None]
    tr = [r["trans_err_D"] for r in rows if r["trans_err_D"] is not None]
    out["median_rot_err_deg"] = statistics.median(rot) if rot else None
    out["median_trans_err_D"] = statistics.median(tr) if tr else None
    out["errors"] = [f"{r['scan']}: {r['error']}" for r in rows if r.get("error")]
    return out


def run(data: Path) -> dict:
    pm, datasets, pose_error, cv2 = _import_libs()
    cv2.setNumThreads(THREADS)
    load_before = os.getloadavg()[0] if hasattr(os, "getloadavg") else None

    mesh = data / "reconstruction" / "bun_zipper.ply"
    conf = data / "data" / "bun.conf"
    scans = [data / "data" / n for n in datasets.BUNNY_SCANS]
    missing = [str(p) for p in [mesh, conf, *scans] if not p.is_file()]
    if missing:
        _fail(
            f"Stanford bunny data not found under {data} (missing: {', '.join(missing[:3])}"
            f"{' ...' if len(missing) > 3 else ''}). Put the 'bunny' archive of the Stanford 3D "
            "Scanning Repository there (data/*.ply, data/bun.conf, reconstruction/bun_zipper.ply) "
            "or pass --data DIR."
        )

    log = lambda msg: print(msg, file=sys.stderr, flush=True)  # noqa: E731
    mp, mn = datasets.load_mesh_vertices(mesh, drop_unreferenced=True)
    reg = datasets.load_bunny_registration(conf)
    viewpoint = tuple(datasets.bunny_sensor_origin())

    # ---- model building -------------------------------------------------------------------
    log("ppf-meam: building the model ...")
    with _Clock() as c_ours:
        model = pm.PPFModel.build(mp, mn, kind="surface", units="m", num_threads=THREADS)
    D = float(model.diameter)
    no_refine = pm.MatchConfig(refine=False)

    model_pc = np.ascontiguousarray(np.hstack([mp, mn]), dtype=np.float32)
    model_diag = _bbox_diag(model_pc[:, :3])
    lo, hi = model_pc[:, :3].min(0), model_pc[:, :3].max(0)
    cv_model_points = int(
        cv2.ppf_match_3d.samplePCByQuantization(
            model_pc, (float(lo[0]), float(hi[0])), (float(lo[1]), float(hi[1])), (float(lo[2]), float(hi[2])), CV_SAMPLING_STEP, 0
        ).shape[0]
    )
    log(f"OpenCV: training PPF3DDetector({CV_SAMPLING_STEP}, {CV_DISTANCE_STEP}, {CV_NUM_ANGLES}) on {cv_model_points} sampled points (single-threaded, ~1 min) ...")
    detector = cv2.ppf_match_3d_PPF3DDetector(CV_SAMPLING_STEP, CV_DISTANCE_STEP, CV_NUM_ANGLES)
    with _Clock() as c_cv:
        detector.trainModel(model_pc)
    icp = cv2.ppf_match_3d_ICP(CV_ICP["iterations"], CV_ICP["tolerence"], CV_ICP["rejectionScale"], CV_ICP["numLevels"])
    cells_model = int(1.0 / CV_SAMPLING_STEP)

    def judge(pose: np.ndarray | None, truth: np.ndarray) -> tuple[float | None, float | None, bool]:
        if pose is None:
            return None, None, False
        r, t = pose_error(pose, truth)
        return r, t / D, bool(r <= ROT_TOL_DEG and t <= TRANS_TOL_D * D)

    ours_rows: list[dict] = []
    cv_rows: dict[str, list[dict]] = {label: [] for label, _ in CV_SCENE_REF_STEPS}
    normals_s: list[float] = []
    for path in scans:
        name = path.name
        truth = np.linalg.inv(reg[name])
        cloud = datasets.load_range_scan(path)
        with _Clock() as c_n:
            normals = pm.estimate_normals_organized(cloud, max_distance=0.005, window=2, viewpoint=viewpoint, num_threads=THREADS)
            pts, nrm = pm.organized_to_points(cloud, normals)
        normals_s.append(c_n.wall)

        # ---- ours ---------------------------------------------------------------------------
        with _Clock() as c_m:
            res = model.match(pts, nrm, num_threads=THREADS)
        icp_s = res.timings_ms.get("refinement", 0.0) / 1e3
        r, t, ok = judge(res[0].pose if len(res) else None, truth)
        raw = model.match(pts, nrm, no_refine, num_threads=THREADS)  # untimed, correctness before ICP
        _, _, ok0 = judge(raw[0].pose if len(raw) else None, truth)
        ours_rows.append(dict(
            scan=name, scene_points=int(len(pts)), normals_s=c_n.wall, match_s=c_m.wall - icp_s, match_cpu_s=c_m.cpu,
            icp_s=icp_s, e2e_s=c_n.wall + c_m.wall, detections=len(res), score=float(res[0].score) if len(res) else None,
            rot_err_deg=r, trans_err_D=t, correct=ok, correct_before_icp=ok0,
            timings_ms={k: float(v) for k, v in res.timings_ms.items()},
        ))
        log(f"{name}: {len(pts)} pts, normals {c_n.wall * 1e3:.0f} ms | ppf-meam {c_m.wall * 1e3:.0f} ms, "
            f"err {r if r is None else round(r, 2)} deg {t if t is None else round(t, 4)} D")

        # ---- OpenCV -------------------------------------------------------------------------
        cells_scene = max(1, int(round(cells_model * _bbox_diag(pts) / model_diag)))
        rel_scene_dist = 1.0 / (cells_scene + 0.5)
        for label, ref_step in CV_SCENE_REF_STEPS:
            row: dict = dict(scan=name, scene_cells=cells_scene, relativeSceneDistance=rel_scene_dist, relativeSceneSampleStep=ref_step,
                             normals_s=c_n.wall, match_s=None, match_cpu_s=None, icp_s=None, e2e_s=None, poses=0,
                             top_votes=None, rot_err_deg=None, trans_err_D=None, correct=False, correct_before_icp=False, error=None)
            try:
                with _Clock() as c_m:
                    scene_pc = np.ascontiguousarray(np.hstack([pts, nrm]), dtype=np.float32)
                    results = detector.match(scene_pc, ref_step, rel_scene_dist)
                row.update(match_s=c_m.wall, match_cpu_s=c_m.cpu, poses=len(results))
                if results:
                    row["top_votes"] = int(results[0].numVotes)
                    _, _, row["correct_before_icp"] = judge(np.array(results[0].pose), truth)
                    with _Clock() as c_i:
                        _, refined = icp.registerModelToScene(model_pc, scene_pc, list(results[:CV_ICP_POSES]))
                    row["icp_s"] = c_i.wall
                    r, t, ok = judge(np.array(refined[0].pose), truth)
                    row.update(rot_err_deg=r, trans_err_D=t, correct=ok, icp_residual=float(refined[0].residual))
                else:
                    row["icp_s"] = 0.0
                row["e2e_s"] = c_n.wall + row["match_s"] + row["icp_s"]
            except cv2.error as e:  # keep going; reported in the table
                row["error"] = str(e).strip().splitlines()[-1]
            cv_rows[label].append(row)
            log(f"    OpenCV ref {label}: match {row['match_s'] or 0:.2f} s, ICP {row['icp_s'] or 0:.2f} s, "
                f"err {row['rot_err_deg'] if row['rot_err_deg'] is None else round(row['rot_err_deg'], 2)} deg"
                f"{'  ERROR ' + row['error'] if row['error'] else ''}")

    n = len(scans)
    methods = {"ppf-meam": dict(build_s=c_ours.wall, build_cpu_s=c_ours.cpu, model_points=int(model.n_points), **_summary(ours_rows, n))}
    for label, _ in CV_SCENE_REF_STEPS:
        methods[f"OpenCV ref {label}"] = dict(build_s=c_cv.wall, build_cpu_s=c_cv.cpu, model_points=cv_model_points, **_summary(cv_rows[label], n))
    return dict(
        settings=dict(
            threads=THREADS, cpus=sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
            python=platform.python_version(), numpy=np.__version__, ppf_meam_version=pm.__version__, opencv_version=cv2.__version__,
            load_average_1min=dict(before=load_before, after=os.getloadavg()[0] if hasattr(os, "getloadavg") else None),
            data=str(data), model_vertices=int(len(mp)), model_diameter_m=D,
            tolerance=dict(rot_deg=ROT_TOL_DEG, trans_D=TRANS_TOL_D),
            ppf_meam=dict(kind="surface", sampling_fraction=float(model.sampling_fraction), tau_d=float(model.tau_d),
                          d_angle_deg=float(model.d_angle_deg), match_config="MatchConfig() defaults"),
            opencv=dict(relativeSamplingStep=CV_SAMPLING_STEP, relativeDistanceStep=CV_DISTANCE_STEP, numAngles=CV_NUM_ANGLES,
                        relativeSceneSampleStep={label: s for label, s in CV_SCENE_REF_STEPS},
                        relativeSceneDistance="1/(round(20*scene_diag/model_diag)+0.5)", icp=CV_ICP, icp_poses=CV_ICP_POSES),
        ),
        normals=dict(median_s=statistics.median(normals_s), total_s=sum(normals_s)),
        methods=methods,
        scans=dict(ours=ours_rows, **{f"opencv_ref_{label}": rows for label, rows in cv_rows.items()}),
    )


def _fmt_table(out: dict) -> str:
    m = out["methods"]
    names = list(m)
    ours = m["ppf-meam"]

    def s(v: float | None, unit: str) -> str:
        if v is None:
            return "-"
        return f"{v * 1e3:.0f} ms" if unit == "ms" else f"{v:.2f} s"

    def ratio(a: float | None, b: float | None) -> str:
        return "-" if a is None or not b else f"{a / b:.1f}x"

    rows: list[tuple[str, list[str], list[str]]] = []  # label, values per method, ratio per OpenCV method

    def add(label: str, get, unit: str, with_ratio: bool = True) -> None:  # type: ignore[no-untyped-def]
        vals = [get(m[k]) for k in names]
        rows.append((label, [s(v, unit) for v in vals], [ratio(v, vals[0]) if with_ratio else "" for v in vals[1:]]))

    add("model build / training", lambda x: x["build_s"], "s")
    rows.append(("  model points (sampled)", [str(m[k]["model_points"]) for k in names], ["" for _ in names[1:]]))
    add("match median (excl. ICP)", lambda x: x["match"]["median_s"], "ms")
    add("match total", lambda x: x["match"]["total_s"], "s")
    rows.append(("  match CPU time / wall", [f"{m[k]['match_cpu_per_wall']:.2f}" if m[k]["match_cpu_per_wall"] else "-" for k in names], ["" for _ in names[1:]]))
    add("ICP median", lambda x: x["icp"]["median_s"], "ms")
    add("ICP total", lambda x: x["icp"]["total_s"], "s")
    add("end-to-end median", lambda x: x["e2e"]["median_s"], "ms")
    add("end-to-end total", lambda x: x["e2e"]["total_s"], "s")
    add("build + end-to-end total", lambda x: x["build_s"] + (x["e2e"]["total_s"] or 0.0), "s")
    tol = f"<= {ROT_TOL_DEG:g} deg, {TRANS_TOL_D:g} D"
    rows.append((f"correct top pose ({tol})", [f"{m[k]['correct']}/{m[k]['scans']}" for k in names], ["" for _ in names[1:]]))
    rows.append(("  correct before ICP", [f"{m[k]['correct_before_icp']}/{m[k]['scans']}" for k in names], ["" for _ in names[1:]]))
    rows.append(("median rotation error", [f"{m[k]['median_rot_err_deg']:.2f} deg" if m[k]["median_rot_err_deg"] is not None else "-" for k in names], ["" for _ in names[1:]]))
    rows.append(("median translation error", [f"{m[k]['median_trans_err_D']:.4f} D" if m[k]["median_trans_err_D"] is not None else "-" for k in names], ["" for _ in names[1:]]))

    header = ["", names[0]]
    for k in names[1:]:
        header += [k, "OpenCV/ours"]
    lines = []
    for label, vals, rats in rows:
        cells = [label, vals[0]]
        for v, r in zip(vals[1:], rats):
            cells += [v, r]
        lines.append(cells)
    widths = [max(len(r[i]) for r in [header, *lines]) for i in range(len(header))]
    fmt = lambda cells: "  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(cells, widths)))  # noqa: E731
    st = out["settings"]
    title = (f"Stanford bunny, {ours['scans']} real range scans, {st['threads']} threads on CPUs {st['cpus']} "
             f"(ppf-meam {st['ppf_meam_version']}, OpenCV {st['opencv_version']}); normals (shared, in end-to-end): "
             f"median {out['normals']['median_s'] * 1e3:.0f} ms/scan")
    la = st["load_average_1min"]
    if la["before"] is not None:
        title += f"\n1-min load average before/after: {la['before']:.2f}/{la['after']:.2f} (other work on these CPUs skews the times)"
    text = [title, "", fmt(header), fmt(["-" * w for w in widths]), *map(fmt, lines)]
    errs = [f"{k}: {e}" for k in names for e in m[k]["errors"]]
    if errs:
        text += ["", "errors:", *errs]
    text += ["", "OpenCV/ours > 1: ppf-meam is faster. OpenCV's PPF training and matching run on one thread."]
    return "\n".join(text)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", action="store_true", help="print one JSON document instead of the table")
    ap.add_argument("--data", type=Path, default=DEFAULT_DATA, help=f"bunny data folder (default: {DEFAULT_DATA})")
    args = ap.parse_args(argv)
    out = run(args.data)
    print(json.dumps(out, indent=2) if args.json else _fmt_table(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
