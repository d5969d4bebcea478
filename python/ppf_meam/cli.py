"""Command line: ``ppf-meam demo``."""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import tempfile
from dataclasses import asdict
from pathlib import Path

from ._version import __version__


def _whole_number(text: str, lowest: int, highest: int | None = None) -> int:
    """A whole number of at least ``lowest`` (and at most ``highest``), for argparse (the
    parser's error names the flag)."""
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a whole number, got {text!r}") from None
    if n < lowest or (highest is not None and n > highest):
        raise argparse.ArgumentTypeError(f"must be at least {lowest}{'' if highest is None else f' and at most {highest}'}, got {n}")
    return n


def _count(text: str) -> int:
    """argparse type: a whole number of at least 1."""
    return _whole_number(text, 1)


def _top(text: str) -> int:
    """argparse type: poses per scene, 1 to the most a match returns."""
    from .model import MAX_RESULTS

    return _whole_number(text, 1, MAX_RESULTS)


def _seed(text: str) -> int:
    """argparse type: a random seed, a whole number of at least 0 (as numpy takes it)."""
    return _whole_number(text, 0)


def _threads(text: str) -> int | None:
    """argparse type: a thread count, 0 for all cores (None, as the library takes it)."""
    return None if text.strip() == "0" else _count(text)


def _threads_argument(p: argparse.ArgumentParser) -> None:
    p.add_argument("--threads", type=_threads, default=None, help="worker threads (default, or 0: all cores)")


def _output_file(path: str, flag: str) -> None:
    """Refuse, before any work, an output file that cannot be written: a folder, a device or
    pipe, or one in a folder that is not there."""
    from ._atomic import replaceable
    from ._validate import InvalidInputError

    out = Path(path)
    if out.is_dir() or not out.parent.is_dir():
        raise InvalidInputError(f"`{flag}`: {path} must be a file in an existing folder")
    replaceable(out, flag)
    _writable_folder(out.parent, flag)


def _writable_folder(folder: Path, flag: str) -> None:
    """Refuse a folder the run may not write in: found now, not after its seconds (a file is
    made there and removed, closed first as the atomic writes close theirs)."""
    from ._validate import InvalidInputError

    try:
        with tempfile.NamedTemporaryFile(dir=folder, prefix=".ppf-meam-probe-"):
            pass
    except OSError as e:
        raise InvalidInputError(f"`{flag}`: cannot write in {folder} ({e.strerror or e})") from None


def _distinct_files(outputs: dict[str, str | None], inputs: dict[str, str | None]) -> None:
    """Refuse outputs that would replace one of the command's inputs, or each other."""
    from ._validate import InvalidInputError

    def identity(p: Path) -> object:
        # The same file by any name (a link, a hard link, another path): its device and inode;
        # an output not there yet, its resolved path.
        try:
            st = os.stat(p)
            return (st.st_dev, st.st_ino)
        except OSError:
            return p.resolve()

    seen = {identity(Path(p)): flag for flag, p in inputs.items() if p and Path(p).is_file()}
    for flag, p in outputs.items():
        if not p:
            continue
        other = seen.setdefault(identity(Path(p)), flag)
        if other != flag:
            raise InvalidInputError(f"`{flag}`: {p} is the `{other}` file: the results would replace it; give another path")


def _output_folder(path: str, flag: str) -> None:
    """Make the output folder now (a run's results are not lost to a bad path at its end)."""
    from ._validate import InvalidInputError

    try:
        Path(path).mkdir(parents=True, exist_ok=True)
    except OSError as e:  # a file in the way, a read-only parent
        raise InvalidInputError(f"`{flag}`: cannot make the folder {path}: {e.strerror or e}") from e
    _writable_folder(Path(path), flag)


def _part_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--part", required=True, help="built-in part name or a mesh file (STL/PLY/OBJ; give --units)")
    p.add_argument("--units", default=None, help="length unit of a mesh file: mm, cm, m, um or in")


def _estimator_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--top", type=_top, default=5, help="poses per scene (default 5, as the paper)")
    _threads_argument(p)
    p.add_argument("--surface", default="", help="second-stage settings, field=value,... of SurfaceRefinement (e.g. explore_places=0,coarse_icp_points=250: faster, a little less accurate), or off: no second stage (far faster, far less accurate)")
    p.add_argument("--match", default="", help="B2B-TL voting settings, field=value,... of MatchConfig (e.g. ref_fraction=0.1; max_results is --top)")
    p.add_argument("--background-planes", type=_count, default=None, metavar="N", help="drop the N largest planes of the cloud (the floor, the bin's walls) before matching: for a camera file without a roi (default: none)")
    p.add_argument("--cloud-edges", default="", help="add the cloud's own edges (depth steps, creases) to the image's: on (to dark images: median gray over the parts below 0.3 of full scale), or CloudEdges fields (e.g. dark_below=none: to every image); off by default, as the paper")


def _estimator_config(args: argparse.Namespace, parser: argparse.ArgumentParser):
    """The EstimatorConfig that --surface, --match, --cloud-edges and --background-planes ask
    for (a bad one: the parser's error, naming the flag)."""
    from dataclasses import replace

    from ._validate import InvalidInputError
    from .estimator import EstimatorConfig

    config = EstimatorConfig()
    for flag, settings in (("--surface", {"surface": args.surface}), ("--match", {"match": args.match}), ("--cloud-edges", {"cloud_edges": args.cloud_edges})):
        try:
            config = config.with_settings(**settings)
        except InvalidInputError as e:
            parser.error(f"{flag}: {e}")
    if args.background_planes is not None:
        config = replace(config, background_planes=args.background_planes)
    return config


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="ppf-meam", description="6D pose estimation of parts in bins (DLED PPF-MEAM).")
    parser.add_argument("--version", action="version", version=__version__)
    parser.add_argument("-v", "--verbose", action="store_true", help="log progress to stderr")
    sub = parser.add_subparsers(dest="command", required=True)
    bdemo = sub.add_parser(
        "demo",
        help="the main job on built-in data: simulated bins, MEAM model, poses under lights A/B/C",
        description="Simulates a few bins of a built-in part (default: the L bracket), builds its MEAM model, estimates poses with DLED and with Canny under lights A, B and C, "
        "prints the paper's success-rate table and writes results and overlay pictures into --out. "
        "Needs no data files.",
    )
    bdemo.add_argument("--part", default="l_bracket", help="built-in part: l_bracket (default), ridged_plate, pipe_tee, drilled_block")
    bdemo.add_argument("--scenes", type=_count, default=3, help="bins to simulate (default 3)")
    bdemo.add_argument("--parts", type=_count, default=10, help="parts per bin (default 10)")
    bdemo.add_argument("--lights", default="A,B,C", help="light conditions (default A,B,C)")
    bdemo.add_argument("--out", default="ppf-meam-demo", help="output folder (default ./ppf-meam-demo)")
    bdemo.add_argument("--seed", type=_seed, default=0, help="random seed (default 0)")
    _threads_argument(bdemo)
    bdemo.add_argument("--cloud-edges", action="store_true", help="add the cloud's own edges (depth steps, creases) to a dark image's (CloudEdges; off by default, as the paper)")
    demo = sub.add_parser(
        "engine-demo",
        help="the matching engine alone on point sets with known poses",
        description="Builds boundary (B2B-TL) and surface (S2S) models of the built-in L bracket (mm), "
        "matches scenes of several instances with 50%% occlusion, noise and clutter, and prints "
        "pose errors (true pose known) and timings. Needs no data files.",
    )
    demo.add_argument("--scenes", type=_count, default=3, help="scenes per model kind (default 3)")
    demo.add_argument("--instances", type=_count, default=3, help="instances per scene (default 3)")
    demo.add_argument("--seed", type=_seed, default=0, help="random seed (default 0)")
    _threads_argument(demo)
    demo.add_argument("--json", action="store_true", help="print the rows as JSON at the end")
    sim = sub.add_parser(
        "simulate",
        help="render synthetic bins of a part: 3D sensor cloud, 2D images under light conditions, ground truth",
        description="Drops parts into a bin and renders, per scene, the structured-light sensor's organized "
        "cloud (mm, sensor frame) and 8-bit camera images under the light conditions (knobs left/right: "
        "A 6/24, B 6/0, C 0/1, D 0/0.25), with ground-truth poses, visible fractions and instance masks, "
        "into a BOP-like folder (see docs/simulator.md).",
    )
    _part_arguments(sim)
    sim.add_argument("--scenes", type=_count, default=10, help="number of scenes (default 10)")
    sim.add_argument("--parts", type=_count, default=12, help="parts per scene (default 12)")
    sim.add_argument("--lights", default="A,B,C,D", help="light conditions, comma-separated (default A,B,C,D)")
    sim.add_argument("--material", default="resin", help="resin, painted_metal or bare_metal (default resin)")
    sim.add_argument("--out", required=True, help="output folder")
    sim.add_argument("--seed", type=_seed, default=0, help="random seed (default 0)")
    sim.add_argument("--bin", default=None, metavar="WxD", help="the bin's inside, width x depth in mm (default 400x300; larger for long parts, up to what the sensor and camera see)")
    _threads_argument(sim)
    build = sub.add_parser(
        "build",
        help="build a MEAM boundary model of a part and save it",
        description="Renders the part from --views viewpoints spread over the sphere, takes each view's "
        "silhouette, depth-jump and crease edges as one edge appearance model, and stores their B2B-TL "
        "pairs in one hash table (the paper's MEAM). Lengths in mm.",
    )
    _part_arguments(build)
    build.add_argument("--views", type=_count, default=26, help="viewpoints (default 26)")
    build.add_argument("--out", required=True, help="model file to write (e.g. part.ppfm)")
    _threads_argument(build)
    ev = sub.add_parser(
        "evaluate",
        help="estimate poses in a simulated dataset and report the paper's success rate per light",
        description="Runs PPF-MEAM on every scene of DATASET (written by `ppf-meam simulate`) under each light "
        "condition with each edge detector, scores the top --top poses (true positive: symmetry-aware MSSD "
        "below 0.1 D to a distinct instance; each cell also gives the rate when a pose whose visible surface "
        "matches an instance's, BOP's VSD below 0.3, counts as right too), and writes results.json, results.md (a table shaped like the "
        "paper's), summary.png and, with --overlays, one picture per scene with the poses in rank colours "
        "(red, green, blue, yellow, magenta).",
    )
    ev.add_argument("dataset", help="dataset folder")
    ev.add_argument("--model", default=None, help="model file from `ppf-meam build` (default: build one from the dataset's part)")
    ev.add_argument("--edges", default="canny", help="edge detectors, comma-separated: dled, canny (default canny)")
    ev.add_argument("--lights", default=None, help="light conditions, comma-separated (default: all in the dataset)")
    ev.add_argument("--scenes", type=_count, default=None, help="use only the first N scenes")
    ev.add_argument("--out", required=True, help="folder for the results")
    ev.add_argument("--overlays", action="store_true", help="write an overlay picture per scene")
    _estimator_arguments(ev)
    ev.add_argument("--json", action="store_true", help="print the table cells as JSON")
    est = sub.add_parser(
        "estimate",
        help="poses of a part in one captured scene: image, cloud and camera file -> poses (JSON)",
        description="Estimates the part's poses in one scene: an image file (8-bit gray or colour), its organized cloud "
        "(.npy, (H, W, 3) float32 in the sensor frame, NaN for no data) and a camera file (JSON: the camera's K and "
        "dist, T_cam_sensor, the cloud's units, an optional region of interest; see README, Captured scenes). Prints "
        "the poses best first; --out writes them as JSON (model -> sensor and model -> camera, score, turn "
        "confidence, timings), --overlay the image with them drawn in rank colours. No pose found: an empty list, "
        "exit status 0.",
    )
    _part_arguments(est)
    est.add_argument("--model", default=None, help="model file from `ppf-meam build` of this part (default: build one, a few seconds)")
    est.add_argument("--image", required=True, help="the 2D camera's image")
    est.add_argument("--cloud", required=True, help="the organized cloud, .npy")
    est.add_argument("--camera", required=True, help="the camera file, .json")
    est.add_argument("--edges", default="dled", choices=EDGE_DETECTORS, help="edge detector (default dled)")
    est.add_argument("--out", default=None, help="write the poses here as JSON")
    est.add_argument("--overlay", default=None, help="write the image with the poses drawn here (PNG)")
    _estimator_arguments(est)
    chk = sub.add_parser(
        "check-calibration",
        help="does a capture's camera file fit? the cloud's depth steps against the image's edges",
        description="Projects the organized cloud's depth steps (parts' outlines over the floor and each other) into "
        "the image with the camera file's K, dist and T_cam_sensor, and measures how far they land from the image's "
        "edges, and which shift in the image would fit them best. Exit status 0 when the calibration fits within "
        "about 2 px, 1 when it looks off, 2 for input it cannot read. With --fit FILE it fits T_cam_sensor so that the "
        "steps land on the edges and writes the camera file with the fitted T_cam_sensor to FILE (exit 0), or "
        "writes nothing when the fit does not fit either (exit 1).",
    )
    chk.add_argument("--image", required=True, help="the 2D camera's image")
    chk.add_argument("--cloud", required=True, help="the organized cloud, .npy")
    chk.add_argument("--camera", required=True, help="the camera file, .json")
    chk.add_argument("--edges", default="canny", choices=EDGE_DETECTORS, help="edge detector (default canny; dled for a dark image)")
    chk.add_argument("--search", type=_count, default=None, help="largest shift tried, pixels (default 8; 16 with --fit)")
    chk.add_argument("--fit", default=None, metavar="FILE", help="fit T_cam_sensor and write the camera file with it here (.json)")
    _threads_argument(chk)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING)
    from ._validate import InvalidInputError
    from .model import ModelFileError
    from .simulation.pile import PileError

    try:
        return _run(args, parser)
    except (InvalidInputError, ModelFileError, PileError, OSError) as e:
        # Bad input, a damaged file, a pile that does not fit, a missing or unwritable path:
        # one line naming what is wrong, exit status 2 (a traceback is for the library's own bugs).
        hint = " (fewer --parts, or a larger --bin)" if isinstance(e, PileError) else ""
        print(f"ppf-meam {args.command}: {e}{hint}", file=sys.stderr)
        return 2


def _run(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    """The command ``args`` asks for; its exit status."""
    if args.command == "demo":
        from .demo import run_bin_demo
        from .parts import BUILTIN_PARTS

        if args.part not in BUILTIN_PARTS:
            parser.error(f"--part must be a built-in part ({', '.join(sorted(BUILTIN_PARTS))}), got {args.part!r}")
        _output_folder(args.out, "--out")
        run_bin_demo(
            args.out, part=args.part, scenes=args.scenes, parts_per_scene=args.parts, lights=tuple(x.strip() for x in args.lights.split(",") if x.strip()),
            seed=args.seed, num_threads=args.threads, cloud_edges=args.cloud_edges, report=print,
        )
        return 0
    if args.command == "engine-demo":
        from .demo import run_engine_demo

        rows = run_engine_demo(scenes=args.scenes, instances=args.instances, seed=args.seed, num_threads=args.threads, report=print)
        if args.json:
            print(json.dumps([asdict(r) for r in rows], indent=1))
        found = sum(r.found for r in rows)
        total = sum(r.instances for r in rows)
        print(f"found {found} of {total} instances")
        return 0
    if args.command == "build":
        _output_file(args.out, "--out")  # before the build's seconds
        _distinct_files({"--out": args.out}, {"--part": args.part})
    if args.command == "simulate":
        _output_folder(args.out, "--out")  # before the symmetry search and the renders
    if args.command in ("simulate", "build", "estimate"):
        from .mesh import load_mesh
        from .parts import BUILTIN_PARTS, builtin_part

        if args.part in BUILTIN_PARTS:
            part = builtin_part(args.part)
        else:
            if args.units is None:
                parser.error(f"--part {args.part!r} is not a built-in part ({', '.join(sorted(BUILTIN_PARTS))}); for a mesh file give its --units")
            try:
                part = load_mesh(args.part, units=args.units)
            except (OSError, ValueError) as e:  # a missing or unreadable file, a bad unit (InvalidInputError is a ValueError)
                parser.error(f"--part: {e}")
    if args.command == "build":
        from .meam import MEAMParams, build_meam_model

        model = build_meam_model(part, params=MEAMParams(n_views=args.views), num_threads=args.threads)
        model.save(args.out)
        print(f"{args.part}: {model.n_points} points in {model.n_views} views, {model.n_entries} table entries -> {args.out}")
        return 0
    if args.command == "evaluate":
        return _evaluate(args, parser)
    if args.command == "estimate":
        return _estimate(args, parser, part)
    if args.command == "check-calibration":
        return _check_calibration(args, parser)
    if args.command == "simulate":
        from .mesh import describe_symmetries, part_symmetries
        from .simulation.dataset import simulate_dataset
        from .simulation.pile import bin_sized

        # The evaluation needs the part's symmetries: a BOP models folder's, or found on the mesh.
        symmetries = None
        if args.part not in BUILTIN_PARTS:
            symmetries = part_symmetries(args.part, part)
            print(f"{args.part}: symmetries {describe_symmetries(symmetries)}")
        try:
            bin = None if args.bin is None else bin_sized(args.bin)
        except ValueError as e:
            parser.error(f"--bin: {e}")
        ds = simulate_dataset(
            part, args.out, part_name=args.part, scenes=args.scenes, parts_per_scene=args.parts,
            lights=tuple(x.strip() for x in args.lights.split(",") if x.strip()), seed=args.seed,
            material=args.material, num_threads=args.threads, symmetries=symmetries, bin=bin,
        )
        print(f"wrote {len(ds)} scenes to {ds.root}")
        return 0
    return 2


#: The edge detectors the commands take by name (`--edges`).
EDGE_DETECTORS = ("canny", "dled")


def _edge_detector(name: str, threads: int | None):
    """``--edges``' detector: DLED with the command's thread count, or fixed Canny."""
    from .dled import DLED
    from .estimator import CannyEdges

    return DLED(num_threads=threads) if name == "dled" else CannyEdges()


def _model_file(path: str):
    """``--model``'s model (a missing file named by the flag; a damaged one refused by the loader)."""
    from ._validate import InvalidInputError
    from .model import PPFModel

    if not Path(path).is_file():
        raise InvalidInputError(f"`--model`: no model file at {path}")
    return PPFModel.load(path)


def _evaluate(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    from ._validate import InvalidInputError
    from .evaluate import evaluate_dataset, write_report
    from .meam import build_meam_model
    from .simulation.dataset import SimDataset

    config = _estimator_config(args, parser)
    names = [x.strip() for x in args.edges.split(",") if x.strip()]
    unknown = [x for x in names if x not in EDGE_DETECTORS]
    if unknown or not names:
        parser.error(f"--edges: unknown detector(s) {unknown}; choose from {sorted(EDGE_DETECTORS)}")
    try:
        ds = SimDataset(args.dataset)
    except FileNotFoundError as e:
        raise InvalidInputError(f"DATASET {args.dataset}: {e}") from None
    model = _model_file(args.model) if args.model else None
    _output_folder(args.out, "--out")
    if model is None:
        model = build_meam_model(ds.part_mesh(), num_threads=args.threads)
    lights = [x.strip() for x in args.lights.split(",")] if args.lights else None
    scenes = range(min(args.scenes, len(ds))) if args.scenes is not None else None
    report = evaluate_dataset(
        ds, model, detectors={n: _edge_detector(n, args.threads) for n in names}, lights=lights, top_k=args.top, scenes=scenes,
        overlay_dir=f"{args.out}/overlays" if args.overlays else None, num_threads=args.threads, estimator_config=config,
    )
    paths = write_report([report], args.out)
    print(report.to_markdown())
    if args.json:
        print(json.dumps(report.to_json()["cells"], indent=1))
    print(f"wrote {', '.join(str(p) for p in paths.values())}")
    return 0


def _estimate(args: argparse.Namespace, parser: argparse.ArgumentParser, part) -> int:
    from dataclasses import replace

    import cv2

    from ._atomic import write_bytes_atomic
    from .capture import load_capture
    from .estimator import PoseEstimator
    from .evaluate import draw_overlay
    from .meam import build_meam_model

    config = _estimator_config(args, parser)
    config = replace(config, match=replace(config.match, max_results=args.top))
    for path, flag in ((args.out, "--out"), (args.overlay, "--overlay")):
        if path:
            _output_file(path, flag)  # before the estimate's seconds
    _distinct_files({"--out": args.out, "--overlay": args.overlay},
                    {"--image": args.image, "--cloud": args.cloud, "--camera": args.camera, "--model": args.model, "--part": args.part})
    scene = load_capture(args.image, args.cloud, args.camera)
    if scene.roi is None and config.background_planes == 0:
        print(f"ppf-meam estimate: {args.camera} has no roi: the whole cloud is searched, the floor and the bin's walls too (slower, "
              f"and a pose may land on them); give the bin's inside as its roi, or --background-planes 2", file=sys.stderr)
    model = _model_file(args.model) if args.model else build_meam_model(part, num_threads=args.threads, progress=False)
    edges = _edge_detector(args.edges, args.threads)
    result = PoseEstimator(model, edges=edges, config=config, surface=part, num_threads=args.threads).estimate(scene)
    out = result.to_json()
    if not out["poses"]:
        print("no pose found" + (f": {result.empty_reason}" if result.empty_reason else ""))
    for p in out["poses"]:
        x, y, z = (p["T_sensor_model"][k][3] for k in range(3))
        print(f"{p['rank']}: score {p['score']:.3f}, turn confidence {p['turn_confidence'] if p['turn_confidence'] is None else round(p['turn_confidence'], 2)}, "
              f"at ({x:.1f}, {y:.1f}, {z:.1f}) {scene.units} in the sensor frame")
    print(f"{result.timings_ms.get('edges', 0.0) + result.time_without_edges_ms:.0f} ms")
    files = []
    if args.out:
        out["part"], out["edges"], out["units"] = args.part, args.edges, scene.units
        files.append((args.out, (json.dumps(out, indent=1) + "\n").encode()))
    if args.overlay:
        # In the format the file's name asks for (PNG where it names none OpenCV writes).
        ext = Path(args.overlay).suffix.lower()
        ext = ext if ext in (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff") else ".png"
        ok, encoded = cv2.imencode(ext, draw_overlay(scene.image, part, result.poses_camera, scene.K, scene.dist))
        if not ok:
            print(f"ppf-meam estimate: could not encode the overlay for {args.overlay}", file=sys.stderr)
            return 2
        files.append((args.overlay, encoded.tobytes()))
    for target, data in files:
        write_bytes_atomic(target, data)
    return 0


def _check_calibration(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    from ._atomic import write_bytes_atomic
    from .calibration import MAX_SEARCH_PX, check_calibration, fit_calibration
    from .capture import load_capture, read_camera_file

    if args.search is not None and args.search > MAX_SEARCH_PX:
        parser.error(f"--search must be at most {MAX_SEARCH_PX} px, got {args.search}")
    if args.fit is not None:
        _output_file(args.fit, "--fit")
    scene = load_capture(args.image, args.cloud, args.camera)
    edges = _edge_detector(args.edges, args.threads)
    if args.fit is None:
        check = check_calibration(scene, edges, search_px=8 if args.search is None else args.search)
        print(check.summary())
        return 0 if check.consistent else 1
    fit = fit_calibration(scene, edges, search_px=16 if args.search is None else args.search)
    print(fit.summary(scene.units))
    if not fit.fits:
        return 1
    camera = dict(read_camera_file(args.camera).raw, T_cam_sensor=fit.T_cam_sensor.tolist())
    write_bytes_atomic(args.fit, (json.dumps(camera, indent=2) + "\n").encode())
    print(f"wrote {args.fit}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
