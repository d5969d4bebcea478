"""Whether two builds (or two settings) give the same poses: every pose `estimate` weighed on
the paper table's bins, not just its outputs.

A change meant only to make the estimate faster should leave every candidate's pose and score
as they were; the success-rate tables then stand without re-running them. Dump one build's
candidates, install (or overlay) the other, dump again, compare:

    python benchmarks/bench_same_poses.py dump OLD.npz [--parts ridged_plate,l_bracket,pipe_tee,drilled_block]
        [--scenes 20] [--light A] [--edges canny|dled] [--cache /tmp/ppf-meam-bins] [--threads 2]
        [--surface field=value,...] [--match field=value,...]
    python benchmarks/bench_same_poses.py compare OLD.npz NEW.npz

`dump` runs `estimate` on the first --scenes bins of each part (simulated into --cache if
missing) and saves, per scene, `Estimate.candidates` (poses model -> sensor and scores, best
first) and the output poses. `compare` prints, per part, how many scenes have every candidate
bit for bit, how many the same outputs, and for the others the largest move of a candidate of
the same rank (mm, deg) and of its score; it exits with 1 when any scene differs, so a script
can stop on it. Two dumps of different bins, lights or detectors are refused; different
--surface / --match settings are compared (and named).
"""

from __future__ import annotations

import argparse
import io
import json
import sys

import numpy as np
from bench_paper_table import PAPER_PARTS, cached_bins, detectors, estimator_config

from ppf_meam import __version__
from ppf_meam._atomic import write_bytes_atomic
from ppf_meam.estimator import PoseEstimator
from ppf_meam.evaluation import pose_error
from ppf_meam.meam import build_meam_model

#: What must agree between two dumps for their poses to be comparable (the settings may differ).
RUN_KEYS = ("parts", "scenes", "light", "edges", "bins", "cache")
SETTINGS = ("surface", "match")


def dump(args: argparse.Namespace) -> None:
    config = estimator_config(args.surface, args.match)
    (detector,) = detectors([args.edges]).values()
    arrays: dict[str, np.ndarray] = {}
    for name in args.parts.split(","):
        ds = cached_bins(name, args.cache, args.bins, 12, args.threads)
        mesh = ds.part_mesh()
        model = build_meam_model(mesh, num_threads=args.threads, progress=False)
        est = PoseEstimator(model, edges=detector, surface=mesh, num_threads=args.threads, config=config)
        n = min(args.scenes, len(ds))
        for i in range(n):
            rec = ds[i]
            scene = rec.scene(args.light)
            e = est.estimate(scene)
            arrays[f"{name}/{i}/candidates"] = np.array([c.pose for c in e.candidates], dtype=np.float64).reshape(-1, 4, 4)
            arrays[f"{name}/{i}/scores"] = np.array([c.score for c in e.candidates], dtype=np.float64)
            arrays[f"{name}/{i}/outputs"] = np.asarray(e.poses_sensor, dtype=np.float64).reshape(-1, 4, 4)
        print(f"{name}: {n} scenes, {sum(len(arrays[f'{name}/{i}/scores']) for i in range(n))} candidates", flush=True)
    run = {k: getattr(args, k) for k in (*RUN_KEYS, *SETTINGS)} | {"version": __version__}
    arrays["run"] = np.array(json.dumps(run))
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    write_bytes_atomic(args.out, buf.getvalue())
    print(f"wrote {args.out}")


def compare_scene(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> tuple[bool, bool, str]:
    """(every candidate bit for bit, same outputs bit for bit, what moved)."""
    same_outputs = a["outputs"].shape == b["outputs"].shape and np.array_equal(a["outputs"], b["outputs"])
    if a["candidates"].shape == b["candidates"].shape and np.array_equal(a["candidates"], b["candidates"]) and np.array_equal(a["scores"], b["scores"]):
        return True, same_outputs, ""
    n = min(len(a["scores"]), len(b["scores"]))
    # Per rank: (degrees, mm) between the two candidates, and their scores' difference.
    ca, cb = a["candidates"][:n], b["candidates"][:n]
    errors = np.array([pose_error(pa, pb) for pa, pb in zip(ca, cb)]).reshape(-1, 2)
    ds = np.abs(a["scores"][:n] - b["scores"][:n])
    changed = (ca != cb).any(axis=(1, 2)) | (ds > 0)
    first = int(np.argmax(changed)) if changed.any() else n
    what = (
        f"{len(a['scores'])} -> {len(b['scores'])} candidates, first change at rank {first + 1}; same rank: up to {errors[:, 1].max(initial=0):.4g} mm, "
        f"{errors[:, 0].max(initial=0):.4g} deg, score {ds.max(initial=0):.4g}; outputs {'the same' if same_outputs else 'differ'}"
    )
    return False, same_outputs, what


def load(path: str) -> tuple[dict, dict[str, dict[str, dict[str, np.ndarray]]]]:
    try:
        with np.load(path) as f:
            run = json.loads(str(f["run"]))
            scenes: dict[str, dict[str, dict[str, np.ndarray]]] = {}
            for key in f.files:
                if key == "run":
                    continue
                part, i, what = key.split("/")
                scenes.setdefault(part, {}).setdefault(i, {})[what] = f[key]
    except (OSError, KeyError, ValueError) as e:
        raise SystemExit(f"{path}: not a dump of bench_same_poses.py ({e})") from None
    return run, scenes


def named(path: str, run: dict) -> str:
    """A dump's path, version and the settings it was made with."""
    settings = ", ".join(f"--{k} {run[k]}" for k in SETTINGS if run[k])
    return f"{path} (version {run['version']}{', ' + settings if settings else ''})"


def compare(args: argparse.Namespace) -> int:
    (run_a, a), (run_b, b) = load(args.a), load(args.b)
    differ = {k: (run_a[k], run_b[k]) for k in RUN_KEYS if run_a.get(k) != run_b.get(k)}
    if differ:
        raise SystemExit(f"the two dumps are of different runs, not comparable: {differ}")
    print(f"{named(args.a, run_a)} against {named(args.b, run_b)}: light {run_a['light']}, {run_a['edges']} edges")
    print("| part | scenes | every candidate the same | outputs the same |")
    print("|---|---|---|---|")
    notes, changed = [], False
    for part in run_a["parts"].split(","):
        keys = sorted(a[part], key=int)
        same = same_out = 0
        for i in keys:
            all_same, out_same, what = compare_scene(a[part][i], b[part][i])
            same += all_same
            same_out += out_same
            if what:
                notes.append(f"- {part} scene {i}: {what}")
        changed |= same < len(keys)
        print(f"| {part} | {len(keys)} | {same} | {same_out} |")
    print("\n".join(notes))
    return 1 if changed else 0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="command", required=True)
    d = sub.add_parser("dump", help="estimate the bins and save every candidate")
    d.add_argument("out")
    d.add_argument("--parts", default=",".join(PAPER_PARTS))
    d.add_argument("--scenes", type=int, default=20, help="scenes estimated per part")
    d.add_argument("--bins", type=int, default=20, help="scenes per cached dataset (its folder name)")
    d.add_argument("--light", default="A")
    d.add_argument("--edges", choices=("canny", "dled"), default="canny")
    d.add_argument("--cache", default="/tmp/ppf-meam-bins")
    d.add_argument("--threads", type=int, default=2)
    d.add_argument("--surface", default="", help="SurfaceRefinement overrides, field=value,...")
    d.add_argument("--match", default="", help="MatchConfig overrides of the B2B-TL voting, field=value,...")
    c = sub.add_parser("compare", help="compare two dumps")
    c.add_argument("a")
    c.add_argument("b")
    args = ap.parse_args()
    if args.command == "dump":
        if args.scenes < 1:
            raise SystemExit("--scenes must be positive")
        dump(args)
    else:
        sys.exit(compare(args))


if __name__ == "__main__":
    main()
