"""The paper's Tables I–IV on simulated bins: success rate (TP / output poses), recall and time
per scene for each built-in part under each light, plus MEAM against a single merged edge
model, model build times, the estimate's per-stage times without edge detection, and how right
the poses are whose turn margin (how much better they explain the image than their best half
turn) is at least 0.15, and those whose turn confidence (Detection.turn_confidence) is 1.

    python benchmarks/bench_paper_table.py [--scenes 20] [--parts-per-scene 12] [--lights A,B,C,D]
        [--detectors canny,dled] [--dled-model FILE.onnx] [--evaluate-scenes N] [--cache /tmp/ppf-meam-bins] [--out bench-results] [--threads 2]
        [--seed 2026] [--surface field=value,...] [--match field=value,...]

Datasets are simulated once into --cache (seed --seed + part index) and reused. The README's
tables use the default seed; tune settings on other bins (e.g. ``--seed 5000 --scenes 60
--lights A``, simulated under the given lights only) and confirm on the table's bins.

``--parts`` also takes mesh files in millimetres (e.g. ``../shared/data/ipd_models/models/
obj_000000.ply``): parts the settings were never chosen on. A BOP models folder's file brings
its symmetries (models_info.json); any other file is taken to have none. ``--bin 560x420``
drops the parts into a larger bin (inside, mm; default 400x300), for parts too long to pile
``--parts-per-scene`` to the default one.
"""

from __future__ import annotations

import argparse
import time
import zlib
from pathlib import Path

import numpy as np

from ppf_meam import InvalidInputError
from ppf_meam.estimator import CannyEdges, EstimatorConfig, time_without_edges_ms
from ppf_meam.evaluate import evaluate_dataset, write_report
from ppf_meam.meam import build_meam_model
from ppf_meam.mesh import describe_symmetries, load_mesh, part_symmetries
from ppf_meam.parts import BUILTIN_PARTS, builtin_part
from ppf_meam.simulation import Bin, PileError
from ppf_meam.simulation.pile import bin_sized
from ppf_meam.simulation.dataset import SimDataset, simulate_dataset

PAPER_PARTS = ("ridged_plate", "l_bracket", "pipe_tee", "drilled_block")
#: Poses whose turn margin (Detection.turn_margin) reaches this are reported apart.
TURN_MARGIN = 0.15


def detectors(names: list[str], dled_model: str | None = None) -> dict:
    out = {}
    for n in names:
        if n == "canny":
            out[n] = CannyEdges()
        elif n == "dled":
            from ppf_meam.dled import DLED

            out[n] = DLED(dled_model)
        else:
            raise SystemExit(f"unknown detector {n!r}")
    return out


TABLE_SEED = 2026
ALL_LIGHTS = ("A", "B", "C", "D")


def part_stem(name: str) -> str:
    """The name of a built-in part, or a mesh file's stem; an unknown name exits."""
    if name in BUILTIN_PARTS:
        return name
    if Path(name).is_file():
        return Path(name).stem
    raise SystemExit(f"unknown part {name!r}: neither a built-in part ({', '.join(sorted(BUILTIN_PARTS))}) nor a mesh file")


def part_named(name: str) -> tuple[str, object]:
    """``(name, mesh)`` of a built-in part, or of a mesh file in millimetres (named by its
    file's stem)."""
    stem = part_stem(name)
    return stem, builtin_part(name) if name in BUILTIN_PARTS else load_mesh(name, units="mm")


def cached_bins(
    name: str, cache: str, scenes: int, parts_per_scene: int, threads: int, *, seed: int = TABLE_SEED, lights: tuple[str, ...] = ALL_LIGHTS, bin: Bin | None = None
) -> SimDataset:
    """The simulated bins of a built-in part (or a mesh file, see :func:`part_named`) in
    ``cache``, simulated there first if missing (``seed`` + the part's index in PAPER_PARTS,
    so every benchmark sees the same bins; a mesh file's offset comes from its name), in
    ``bin`` (None: the default one)."""
    stem = part_stem(name)
    suffix = ("" if seed == TABLE_SEED else f"_seed{seed}") + ("" if tuple(lights) == ALL_LIGHTS else "_" + "".join(lights))
    suffix += "" if bin is None or bin == Bin() else f"_bin{bin.inner_width:g}x{bin.inner_depth:g}"
    root = Path(cache) / f"{stem}_{scenes}x{parts_per_scene}{suffix}"
    try:
        ds = SimDataset(root)
    except FileNotFoundError:
        pass
    else:
        if ds.bin != (bin or Bin()):
            raise InvalidInputError(f"{root} holds bins of another size ({ds.bin}): give another --cache")
        return ds
    if name in PAPER_PARTS:
        seed += PAPER_PARTS.index(name)
    elif name in BUILTIN_PARTS:
        seed += len(PAPER_PARTS) + sorted(BUILTIN_PARTS).index(name)
    else:
        seed += len(PAPER_PARTS) + len(BUILTIN_PARTS) + zlib.crc32(stem.encode()) % 1000
    mesh = part_named(name)[1]
    symmetries = None
    if name not in BUILTIN_PARTS:
        symmetries = part_symmetries(name, mesh)
        print(f"{stem}: symmetries {describe_symmetries(symmetries)}", flush=True)
    return simulate_dataset(
        mesh, root, part_name=stem, scenes=scenes, parts_per_scene=parts_per_scene, lights=tuple(lights), seed=seed, num_threads=threads, symmetries=symmetries, bin=bin
    )


def estimator_config(surface: str, match: str = "", cloud_edges: str = "") -> EstimatorConfig | None:
    """The default EstimatorConfig with SurfaceRefinement fields set from ``surface``, the
    voting's MatchConfig fields from ``match`` (each ``a=1,b=0.5``) and the cloud's edges
    from ``cloud_edges`` (``on``, ``off`` or CloudEdges fields); see
    :meth:`EstimatorConfig.with_settings`. None when none is given. A bad setting exits with
    its message."""
    if not surface and not match and not cloud_edges:
        return None
    config = EstimatorConfig()
    for flag, settings in (("--surface", {"surface": surface}), ("--match", {"match": match}), ("--cloud-edges", {"cloud_edges": cloud_edges})):
        try:
            config = config.with_settings(**settings)
        except InvalidInputError as e:
            raise SystemExit(f"{flag}: {e}") from None
    return config


def share_right(right: np.ndarray, selected: np.ndarray) -> str:
    return f"{100 * right[selected].mean():.0f} %" if selected.any() else "-"


def stage_medians(report, light: str) -> dict[str, float]:
    rows = [r.timings_ms for r in report.results if r.light == light]
    keys = sorted({k for r in rows for k in r})
    return {k: float(np.median([r.get(k, 0.0) for r in rows])) for k in keys}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", type=int, default=20)
    ap.add_argument("--parts-per-scene", type=int, default=12)
    ap.add_argument("--lights", default="A,B,C,D")
    ap.add_argument("--detectors", default="canny")
    ap.add_argument("--parts", default=",".join(PAPER_PARTS))
    ap.add_argument("--cache", default="/tmp/ppf-meam-bins")
    ap.add_argument("--out", default="bench-results")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--seed", type=int, default=TABLE_SEED, help=f"bins' seed (part index added); {TABLE_SEED} = the README's tables")
    ap.add_argument("--no-merged", action="store_true", help="skip the merged-model comparison")
    ap.add_argument("--bin", default=None, metavar="WxD", help="the bin's inside in mm (default 400x300)")
    ap.add_argument("--dled-model", default=None, help="the DLED detector's .onnx (default: the shipped model)")
    ap.add_argument("--evaluate-scenes", type=int, default=None, help="evaluate only the first N scenes of each dataset")
    ap.add_argument("--surface", default="", help="SurfaceRefinement overrides, e.g. free_space_weight=0,rounds=2")
    ap.add_argument("--match", default="", help="MatchConfig overrides of the B2B-TL voting, e.g. max_entries_per_key=200")
    ap.add_argument("--cloud-edges", default="", help="the cloud's own edges added to dark images' (on), or CloudEdges fields, e.g. dark_below=none (every image), jump_fraction=0.03")
    args = ap.parse_args()
    config = estimator_config(args.surface, args.match, args.cloud_edges)
    try:
        bin = None if args.bin is None else bin_sized(args.bin)
    except ValueError as e:
        raise SystemExit(f"--bin: {e}") from None
    lights = args.lights.split(",")
    dets = detectors(args.detectors.split(","), args.dled_model)
    reports, merged_rows = [], []
    # The table's bins carry every light; other seeds are simulated under the lights asked for.
    lights_made = ALL_LIGHTS if args.seed == TABLE_SEED else tuple(lights)
    for given in args.parts.split(","):
        name, part = part_named(given)
        try:
            ds = cached_bins(given, args.cache, args.scenes, args.parts_per_scene, args.threads, seed=args.seed, lights=lights_made, bin=bin)
        except PileError as e:
            raise SystemExit(f"{name}: {e} (a part this big needs fewer --parts-per-scene, or a larger --bin)") from None
        except InvalidInputError as e:
            raise SystemExit(f"{name}: {e}") from None
        t0 = time.perf_counter()
        model = build_meam_model(part, num_threads=args.threads)
        build_s = time.perf_counter() - t0
        only = range(min(args.evaluate_scenes, len(ds))) if args.evaluate_scenes else None
        rep = evaluate_dataset(ds, model, detectors=dets, lights=lights, part=name, scenes=only, estimator_config=config, num_threads=args.threads)
        reports.append(rep)
        print(rep.to_markdown())
        print(f"{name}: MEAM build {build_s:.1f} s ({model.n_views} views, {model.n_points} points, {model.n_entries} entries)")
        st = stage_medians(rep, lights[0])
        no_edges = time_without_edges_ms(st)
        print(f"{name}: estimate without edge detection, median per stage under {lights[0]} (ms): "
              + ", ".join(f"{key} {v:.0f}" for key, v in st.items()) + f"; sum without edges {no_edges:.0f}")
        # How far the second stage's turn margin tells right poses from wrong ones.
        first = next(iter(dets))
        rows = [r for r in rep.results if r.light == lights[0] and r.detector == first]
        margins = np.array([m if m is not None else np.nan for r in rows for m in r.turn_margins], dtype=float)
        right = np.array([k >= 0 for r in rows for k in r.matched], dtype=bool)
        sure = np.array([c is not None and c >= 1.0 for r in rows for c in r.turn_confidences], dtype=bool)
        for what, selected in ((f"turn margin >= {TURN_MARGIN}", margins >= TURN_MARGIN), ("turn confidence 1", sure)):
            if len(selected) == len(right) and len(right):
                print(f"{name}: poses with {what} under {lights[0]} ({first}): {selected.sum()} of {len(right)}, "
                      f"{share_right(right, selected)} right; the others {share_right(right, ~selected)} right")
        if not args.no_merged:
            t0 = time.perf_counter()
            merged = build_meam_model(part, num_threads=args.threads, merged=True)
            mbuild = time.perf_counter() - t0
            first = next(iter(dets))
            mrep = evaluate_dataset(ds, merged, detectors={first: dets[first]}, lights=[lights[0]], part=name, scenes=only, estimator_config=config, num_threads=args.threads)
            c_meam = next(c for c in rep.cells() if c.light == lights[0] and c.detector == first)
            c_merged = mrep.cells()[0]
            v_meam = stage_medians(rep, lights[0]).get("match.voting", 0.0)
            v_merged = stage_medians(mrep, lights[0]).get("match.voting", 0.0)
            merged_rows.append((name, c_meam, c_merged, v_meam, v_merged, build_s, mbuild))
    out = write_report(reports, args.out)
    print(f"wrote {', '.join(str(p) for p in out.values())}")
    if merged_rows:
        print("\n| part | MEAM success | merged success | MEAM voting ms | merged voting ms | MEAM build s | merged build s |")
        print("|---|---|---|---|---|---|---|")
        for name, a, b, va, vb, ba, bb in merged_rows:
            print(f"| {name} | {100 * a.success_rate:.1f} % ({a.true_positives}/{a.outputs}) | {100 * b.success_rate:.1f} % ({b.true_positives}/{b.outputs}) | {va:.0f} | {vb:.0f} | {ba:.1f} | {bb:.1f} |")


if __name__ == "__main__":
    main()
