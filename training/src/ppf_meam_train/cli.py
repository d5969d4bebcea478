"""``ppf-meam-train``: train, export, evaluate and time DLED edge networks."""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import shlex
import sys

__all__ = ["main"]


def _tolerances(text: str) -> tuple[float, ...]:
    """argparse type: comma-separated positive distances in px."""
    try:
        values = tuple(float(t) for t in text.split(",") if t.strip())
    except ValueError:
        values = ()
    if not values or not all(math.isfinite(v) and v > 0 for v in values):
        raise argparse.ArgumentTypeError(f"takes comma-separated positive numbers (px), got {text!r}")
    return values


def _range(text: str) -> tuple[float, float]:
    try:
        low, high = (float(t) for t in text.split(","))
    except ValueError:  # not two parts, or not numbers
        raise argparse.ArgumentTypeError(f"takes LOW,HIGH (two numbers, e.g. 0.008333,1), got {text!r}") from None
    if not (math.isfinite(low) and math.isfinite(high)):
        raise argparse.ArgumentTypeError(f"takes two finite numbers, got {text!r}")
    return low, high


def _at_least(lowest: int):
    """argparse type: a whole number of at least ``lowest`` (the parser's error names the flag)."""

    def whole(text: str) -> int:
        try:
            n = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be a whole number, got {text!r}") from None
        if n < lowest:
            raise argparse.ArgumentTypeError(f"must be at least {lowest}, got {n}")
        return n

    return whole


def _probability(text: str) -> float:
    """argparse type: a number in (0, 1)."""
    try:
        v = float(text)
    except ValueError:
        v = float("nan")
    if not 0 < v < 1:
        raise argparse.ArgumentTypeError(f"must be a number in (0, 1), got {text!r}")
    return v


_ARGV: list[str] = []


def _command_line() -> str:
    """The command line of this run, recorded in checkpoints and exported models."""
    return " ".join(shlex.quote(a) for a in ["ppf-meam-train", *_ARGV])


def _add_train_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("network and optimisation (defaults: the paper's)")
    g.add_argument("--variant", default="compact", choices=("compact", "paper"), help="network (default compact; paper = 23-layer Simo-Serra net, GPU-class)")
    g.add_argument("--width", type=int, default=None, help="compact: channels at 1/4 resolution (default 16)")
    g.add_argument("--width8", type=int, default=None, help="compact: channels at 1/8 resolution (default 24)")
    g.add_argument("--pre4", type=int, default=None, help="compact: 3x3 flat convs at 1/4 before the down conv (default 0)")
    g.add_argument("--flat8", type=int, default=None, help="compact: 3x3 flat convs at 1/8 resolution (default 2)")
    g.add_argument("--flat4", type=int, default=None, help="compact: 3x3 flat convs at 1/4 after the up step (default 1)")
    g.add_argument("--head-kernel", type=int, default=None, choices=(1, 3), help="compact: kernel of the last conv (default 1)")
    g.add_argument("--no-local-norm", action="store_true", help="compact: do not divide the stem response by the local brightness")
    g.add_argument("--epochs", type=int, default=50, help="passes over the crops (default 50)")
    g.add_argument("--batch", type=int, default=1, help="crops per step and process (default 1)")
    g.add_argument("--loss", default="mse", choices=("mse", "bce", "dice", "bce+dice"), help="mse (paper), bce (class-balanced), dice, bce+dice (default mse)")
    g.add_argument("--optimizer", default="adadelta", choices=("adadelta", "adam"), help="adadelta: rho 0.95, eps 1e-7 (default); adam")
    g.add_argument("--lr", type=float, default=None, help="learning rate (default 1.0 for adadelta, 1e-3 for adam)")
    g.add_argument("--lr-schedule", default="constant", choices=("constant", "cosine"), help="constant (default) or cosine decay to 0 over the run")
    g.add_argument("--weight-decay", type=float, default=0.0)
    d = p.add_argument_group("data and augmentation")
    d.add_argument("--crop", type=int, default=256, help="square crop side in px, a multiple of the net's stride (default 256)")
    d.add_argument("--repeats", type=int, default=1, help="passes over every (set, light) pair per epoch, each with new crops (default 1)")
    d.add_argument("--synthetic", type=int, default=2, help="darkened copies of each well-lit image per pass (default 2; 0 = off)")
    d.add_argument("--exposure", type=_range, default=(1 / 40, 1.0), help="darkening exposure factor range, log-uniform (default 0.025,1)")
    d.add_argument("--gradient", type=float, default=0.5, help="largest relative illumination change centre -> side (default 0.5)")
    d.add_argument("--no-flips", action="store_true", help="no random horizontal / vertical flips")
    d.add_argument("--lights", default=None, help="comma-separated light names to use (default all)")
    d.add_argument("--ground-truth", default="canny", choices=("canny", "geometric"), help="canny of the well-lit image (default, the paper's) or the simulator's geometric edges (simulated data only)")
    r = p.add_argument_group("run")
    r.add_argument("--seed", type=_at_least(0), default=0)
    r.add_argument("--workers", type=_at_least(0), default=0, help="data loader worker processes (default 0: in the training process)")
    r.add_argument("--threads", type=_at_least(0), default=0, help="torch CPU threads per process (default: torch's choice)")
    r.add_argument("--device", default="auto", choices=("auto", "cpu", "cuda"), help="auto = CUDA when available (default)")
    r.add_argument("--val-every", type=_at_least(0), default=1, help="validate every N epochs (default 1; 0 = never)")
    r.add_argument("--val-max-sets", type=_at_least(0), default=0, help="validate on at most this many image sets (default 0 = all)")
    r.add_argument("--init", default=None, help="start from these weights: a checkpoint (.pt) or an exported compact model (.onnx, e.g. the shipped default), same network")
    r.add_argument("--max-minutes", type=float, default=0.0, help="stop at an epoch boundary before passing this wall-clock budget (default 0 = none)")
    r.add_argument("--progress", action=argparse.BooleanOptionalAction, default=None, help="progress bar (default: when stderr is a terminal)")


def _train_config(a: argparse.Namespace, **over):
    from .augment import DarkenConfig
    from .train import TrainConfig

    names = ("width", "width8", "pre4", "flat8", "flat4", "head_kernel")
    kw = {k: getattr(a, k) for k in names if getattr(a, k) is not None}
    if a.no_local_norm:
        kw["local_norm"] = False
    if kw and a.variant != "compact":
        raise ValueError("--width, --width8, --pre4, --flat8, --flat4, --head-kernel and --no-local-norm apply to --variant compact only")
    fields = dict(
        data=tuple(a.data), out=a.out, val=tuple(a.val or ()), variant=a.variant, net_kwargs=kw, epochs=a.epochs, batch=a.batch,
        loss=a.loss, optimizer=a.optimizer, lr=a.lr, lr_schedule=a.lr_schedule, weight_decay=a.weight_decay, crop=a.crop,
        repeats=a.repeats, synthetic=a.synthetic, darken=DarkenConfig(exposure=tuple(a.exposure), gradient=a.gradient), flips=not a.no_flips,
        lights=tuple(a.lights.split(",")) if a.lights else None, ground_truth=a.ground_truth, seed=a.seed, workers=a.workers, threads=a.threads, device=a.device,
        val_every=a.val_every, val_max_sets=a.val_max_sets, max_minutes=a.max_minutes, init=a.init, progress=a.progress, command=_command_line(),
    )
    fields.update(over)
    return TrainConfig(**fields)


def _cmd_train(a: argparse.Namespace) -> int:
    from .train import train

    train(_train_config(a, resume=a.resume))
    return 0


def _cmd_export(a: argparse.Namespace) -> int:
    from .export import export_checkpoint, load_onnx_net, onnx_parity, reexport_onnx
    from .train import load_checkpoint

    from_onnx = str(a.checkpoint).endswith(".onnx")
    export = reexport_onnx if from_onnx else export_checkpoint
    path = export(a.checkpoint, a.out, opset=a.opset, layout=a.layout)
    if a.check:
        net = load_onnx_net(a.checkpoint) if from_onnx else load_checkpoint(a.checkpoint)[0]
        diff = onnx_parity(net, path)
        logging.getLogger("ppf_meam_train").info("torch vs onnxruntime: max abs difference %.2e", diff)
        if not diff < 1e-4:  # NaN too
            print(f"parity check failed: max abs difference {diff:.2e}, not below 1e-4", file=sys.stderr)
            return 1
    return 0


def _cmd_evaluate(a: argparse.Namespace) -> int:
    from .data import load_image_sets
    from .evaluate import BASELINES, OnnxEdgeModel, evaluate_methods, format_table, results_to_json

    tol = a.tolerances
    methods = {}  # the models first: a wrong file fails before the data is read
    if a.onnx:
        methods["dled"] = OnnxEdgeModel(a.onnx, threads=a.threads, threshold=a.threshold, thinning=not a.no_thinning)
    if a.checkpoint:
        from .metrics import binarize, thin
        from .train import load_checkpoint, predict

        net, _ = load_checkpoint(a.checkpoint)

        def dled_torch(gray):
            e = binarize(predict(net, gray), a.threshold)
            return e if a.no_thinning else thin(e)

        methods["dled-torch"] = dled_torch
    if not a.no_baselines:
        methods.update(BASELINES)
    if not methods:
        raise ValueError("nothing to evaluate: give --onnx or --checkpoint, or drop --no-baselines")
    sets = load_image_sets(a.data, lights=tuple(a.lights.split(",")) if a.lights else None, ground_truth=a.ground_truth)
    res = evaluate_methods(sets, methods, tol)
    print(json.dumps(results_to_json(res), indent=1) if a.json else format_table(res, tol))
    return 0


def _cmd_bench(a: argparse.Namespace) -> int:
    from .bench import bench_onnx

    r = bench_onnx(a.onnx, height=a.height, width=a.width, threads=a.threads, runs=a.runs)
    print(json.dumps(r.__dict__) if a.json else r)
    return 0


def _cmd_make_default(a: argparse.Namespace) -> int:
    from .default import make_default

    make_default(a.out, model_out=a.model_out, threads=a.threads, progress=a.progress, command=_command_line())
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="ppf-meam-train", description="Train, export, evaluate and time DLED edge networks for ppf-meam.")
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = p.add_subparsers(dest="command", required=True)

    t = sub.add_parser("train", help="train a network on image-set folders", description=(
        "Train on folders of captured image sets (DIR/<set>/bright.png + dark_*.png) or simulated datasets "
        "(ppf-meam simulate; light A is the well-lit one). Ground truth: Canny(well-lit, 50, 100), or --ground-truth geometric. Under torchrun "
        "(WORLD_SIZE set) every process trains its share with DistributedDataParallel; rank 0 writes OUT."))
    t.add_argument("data", nargs="+", help="training data folders")
    t.add_argument("--val", nargs="+", default=(), help="validation data folders (F-score per light each epoch); put DATA before it")
    t.add_argument("--out", required=True, help="output folder: checkpoint.pt, best.pt, log.jsonl, config.json")
    t.add_argument("--resume", nargs="?", const="auto", default=None, metavar="CKPT", help="continue from CKPT (default OUT/checkpoint.pt)")
    _add_train_options(t)
    t.set_defaults(func=_cmd_train)

    e = sub.add_parser("export", help="export a checkpoint (or an exported model, again) to ONNX", description=(
        "Write an ONNX model: input 'image' (N,1,H,W) float32 gray/255; output 'edge_logits' (N,b*b,H/b,W/b), the logits before the "
        "net's last depth-to-space (layout logit_blocks, the default where the net has one: the runtime unshuffles and thresholds "
        "them), or 'edges' (N,1,H,W) probability (layout probability); N, H, W dynamic, H and W multiples of the stride in the "
        "metadata. Written atomically. CHECKPOINT may be an exported .onnx: its weights and training record, exported again."))
    e.add_argument("checkpoint", help="a training checkpoint (.pt) or a model exported by ppf-meam-train (.onnx)")
    e.add_argument("out", help="output .onnx file")
    e.add_argument("--opset", type=int, default=18, help="ONNX opset, >= 17 (default 18)")
    e.add_argument("--layout", choices=("logit_blocks", "probability"), default=None, help="the output's layout (default: logit_blocks where the net ends in a depth-to-space)")
    e.add_argument("--check", action=argparse.BooleanOptionalAction, default=True, help="compare with onnxruntime, fail at max abs diff >= 1e-4 (default on)")
    e.set_defaults(func=_cmd_export)

    v = sub.add_parser("evaluate", help="edge P / R / F per light of DLED and Canny baselines", description=(
        "Precision, recall and F at pixel tolerances against Canny(well-lit, 50, 100) (or --ground-truth geometric). DLED output is binarised at "
        "--threshold and Zhang-Suen thinned; baselines: canny (fixed 50/100) and canny-auto (median rule)."))
    v.add_argument("data", nargs="+", help="data folders (either layout)")
    v.add_argument("--onnx", help="exported model")
    v.add_argument("--checkpoint", help="training checkpoint (runs in torch)")
    v.add_argument("--tolerances", type=_tolerances, default=(1.0, 2.0, 3.0), help="comma-separated, px (default 1,2,3)")
    v.add_argument("--threshold", type=_probability, default=30 / 255, help="binarisation of the probability (default 30/255)")
    v.add_argument("--no-thinning", action="store_true")
    v.add_argument("--no-baselines", action="store_true")
    v.add_argument("--lights", default=None, help="comma-separated light names (default all)")
    v.add_argument("--ground-truth", default="canny", choices=("canny", "geometric"), help="score against canny of the well-lit image (default) or the simulator's geometric edges")
    v.add_argument("--threads", type=_at_least(1), default=2, help="onnxruntime threads (default 2)")
    v.add_argument("--json", action="store_true", help="machine-readable output")
    v.set_defaults(func=_cmd_evaluate)

    b = sub.add_parser("bench", help="time an ONNX model per frame in onnxruntime")
    b.add_argument("onnx")
    b.add_argument("--height", type=_at_least(1), default=1024)
    b.add_argument("--width", type=_at_least(1), default=1280)
    b.add_argument("--threads", type=_at_least(1), default=2, help="intra-op threads (default 2)")
    b.add_argument("--runs", type=_at_least(1), default=30)
    b.add_argument("--json", action="store_true")
    b.set_defaults(func=_cmd_bench)

    m = sub.add_parser("make-default", help="simulate data, train, export and evaluate the default compact model", description=(
        "Reproduce the shipped model: simulate the four built-in parts (needs the ppf-meam package), train the compact "
        "net with the recipe in ppf_meam_train.default, export OUT/dled_compact.onnx, evaluate on held-out scenes and "
        "write the model card OUT/dled_compact.md. Existing identical datasets in OUT/data are reused."))
    m.add_argument("--out", required=True, help="work folder (data, run, model, card)")
    m.add_argument("--model-out", default=None, help="also copy the model and card into this folder")
    m.add_argument("--threads", type=_at_least(1), default=2, help="torch and onnxruntime threads (default 2)")
    m.add_argument("--progress", action=argparse.BooleanOptionalAction, default=None)
    m.set_defaults(func=_cmd_make_default)
    return p


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    _ARGV[:] = argv
    a = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(name)s: %(message)s", datefmt="%H:%M:%S")
    quiet_rank = int(os.environ.get("RANK", "0")) != 0  # under torchrun, rank 0 speaks for all
    logging.getLogger("ppf_meam_train").setLevel(logging.DEBUG if a.verbose else logging.WARNING if quiet_rank else logging.INFO)
    try:
        return a.func(a)
    except (ValueError, OSError, RuntimeError) as e:
        if a.verbose:
            raise
        print(f"ppf-meam-train {a.command}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
