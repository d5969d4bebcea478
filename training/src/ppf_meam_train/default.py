"""The recipe of the shipped default model ``dled_compact.onnx``, end to end in one call.

``ppf-meam-train make-default --out WORK [--model-out DIR]``:

1. simulate bins of the four built-in parts (``ppf_meam.simulation``), lights A, B, C, D:
   :data:`TRAIN_SPEC` scenes per part for training, :data:`VAL_SPEC` (other seeds) for
   validation during training, :data:`TEST_SPEC` (other seeds again) for the reported scores;
2. train the compact net with :data:`RECIPE` (ground truth: Canny 50/100 of light A); a run of
   the same recipe already in ``WORK/run`` is continued, or kept when finished, so the command
   can be re-run to re-evaluate and re-time;
3. export ``WORK/dled_compact.onnx`` from the last epoch, check onnxruntime parity;
4. evaluate DLED, fixed Canny and automatic Canny on the test scenes per light, time the model
   on a 1280 x 1024 frame, and write the model card ``WORK/dled_compact.md`` and
   ``WORK/metrics.json``;
5. with ``--model-out``, copy the model and card there.

The same package versions and thread count give the same data and the same training run (the
simulated data is the same whatever the thread count; the training run is not, as floating-point
sums are split differently between threads).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import platform
import time
from pathlib import Path
from typing import Any

from ._files import replaceable, write_bytes_atomic
from .augment import DarkenConfig
from .simdata import DEFAULT_PARTS, SimSpec, make_sim_data

__all__ = ["RECIPE", "TEST_SPEC", "TRAIN_SPEC", "VAL_SPEC", "make_default"]

logger = logging.getLogger(__name__)

TRAIN_SPEC = SimSpec(scenes=8, seed=1000)
VAL_SPEC = SimSpec(scenes=2, seed=2000)
#: Scenes never looked at while the recipe was chosen (the validation scenes were).
TEST_SPEC = SimSpec(scenes=2, seed=3000)
MODEL_NAME = "dled_compact"

#: TrainConfig fields of the default model (the rest: TrainConfig defaults).
RECIPE: dict[str, Any] = dict(
    variant="compact",
    net_kwargs={},
    epochs=160,
    batch=4,
    loss="bce+dice",
    optimizer="adam",
    lr=3e-3,
    lr_schedule="cosine",
    crop=256,
    repeats=4,
    synthetic=4,
    # Down to 1/120 of light A's exposure: light C is about 1/25 of A, D about 1/100.
    darken=DarkenConfig(exposure=(1.0 / 120.0, 1.0)),
    seed=0,
    val_every=20,
    # One torch thread: on a shared 2-core machine two OpenMP threads stall whenever another
    # process takes a core (epochs ran 30x slower); one thread is only ~1.35x slower when idle.
    threads=1,
)


def make_default(out: str | os.PathLike[str], *, model_out: str | os.PathLike[str] | None = None, threads: int = 2, progress: bool | None = None, command: str = "") -> dict[str, Any]:
    """Run the whole recipe into ``out``; returns the metrics dict (also ``out/metrics.json``).

    ``threads``: simulator and onnxruntime threads (training uses ``RECIPE["threads"]``)."""
    from .bench import bench_onnx
    from .data import load_image_sets
    from .evaluate import BASELINES, OnnxEdgeModel, evaluate_methods, format_table, results_to_json
    from .export import export_checkpoint, onnx_parity
    from .train import TrainConfig, load_checkpoint, train

    work = Path(out)
    # The folders checked now, not after the hour of training that would end at them.
    for folder, flag in ((work, "out"), (None if model_out is None else Path(model_out), "model_out")):
        if folder is not None and folder.exists() and not folder.is_dir():
            raise ValueError(f"`{flag}` {folder} is a file: give a folder")
    if model_out is not None:  # and the files the copy will replace there (a device or pipe would be)
        for name in (f"{MODEL_NAME}.onnx", f"{MODEL_NAME}.md"):
            replaceable(Path(model_out) / name, "model_out")
    t0 = time.monotonic()
    train_dirs = make_sim_data(work / "data" / "train", TRAIN_SPEC, num_threads=threads, progress=progress)
    val_dirs = make_sim_data(work / "data" / "val", VAL_SPEC, num_threads=threads, progress=progress)
    test_dirs = make_sim_data(work / "data" / "test", TEST_SPEC, num_threads=threads, progress=progress)
    t_data = time.monotonic() - t0

    run = work / "run"
    cfg = TrainConfig(data=tuple(map(str, train_dirs)), val=tuple(map(str, val_dirs)), out=str(run), progress=progress, command=command, **RECIPE)
    if _same_run(run / "checkpoint.pt", cfg):
        # The same recipe ran (or began) here: continue it; a finished run is only re-exported.
        cfg = dataclasses.replace(cfg, resume="auto")
        logger.info("continuing the run in %s (same recipe)", run)
    else:
        for name in ("checkpoint.pt", "best.pt", "log.jsonl"):
            (run / name).unlink(missing_ok=True)  # a fresh run, not mixed with an old one
    train(cfg)

    model = work / f"{MODEL_NAME}.onnx"
    ckpt = run / "checkpoint.pt"
    export_checkpoint(ckpt, model, extra={"data": f"simulated bins of {', '.join(DEFAULT_PARTS)}; lights A-D"})
    net, ck = load_checkpoint(ckpt)
    parity = onnx_parity(net, model)
    if parity >= 1e-4:
        raise RuntimeError(f"onnxruntime output differs from torch by {parity:.2e}")

    test_sets = load_image_sets(test_dirs)
    tol = (1.0, 2.0, 3.0)
    res = evaluate_methods(test_sets, {"dled": OnnxEdgeModel(model, threads=threads), **BASELINES}, tol)
    res_nothin = evaluate_methods(test_sets, {"dled": OnnxEdgeModel(model, threads=threads, thinning=False)}, tol)
    load = os.getloadavg()[0]
    rounds = []
    for _ in range(5):  # on a shared machine the best round is the one least disturbed
        rounds.append(bench_onnx(model, threads=threads))
        time.sleep(1.0)
    speed = min(rounds, key=lambda b: b.min_ms)
    history = ck["history"]
    metrics = {
        "model": model.name,
        "size_bytes": model.stat().st_size,
        "parameters": sum(p.numel() for p in net.parameters()),
        "net": net.config(),
        "recipe": {k: v for k, v in cfg.to_json().items() if k not in ("data", "val", "out", "command")},
        "train_spec": TRAIN_SPEC.__dict__,
        "val_spec": VAL_SPEC.__dict__,
        "test_spec": TEST_SPEC.__dict__,
        "epochs_done": ck["epoch"],
        "seconds": {"data": t_data, "train": sum(e["seconds"] for e in history)},
        "parity_max_abs_diff": parity,
        "onnxruntime_ms_per_1280x1024": {"threads": threads, "min": speed.min_ms, "median": speed.median_ms, "load_average_1min": load},
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} logical CPUs",
        "test": results_to_json(res),
        "test_dled_unthinned": results_to_json(res_nothin),
        "validation_last_epoch": history[-1].get("val", {}),
        "command": command,
    }
    write_bytes_atomic(work / "metrics.json", json.dumps(metrics, indent=1).encode())
    card = _model_card(metrics, format_table(res, tol), format_table(res_nothin, tol), history)
    write_bytes_atomic(work / f"{MODEL_NAME}.md", card.encode())
    logger.info("\n%s", format_table(res, tol))
    if model_out is not None:
        dest = Path(model_out)
        dest.mkdir(parents=True, exist_ok=True)
        for src in (model, work / f"{MODEL_NAME}.md"):
            write_bytes_atomic(dest / src.name, src.read_bytes(), name="model_out")
        logger.info("copied %s and its card to %s", model.name, dest)
    return metrics


def _same_run(checkpoint: Path, cfg: Any) -> bool:
    """Whether ``checkpoint`` was written by a run of the same configuration."""
    import torch

    from .train import check_crcs

    if not checkpoint.is_file():
        return False
    try:
        check_crcs(checkpoint)  # torch.load would take flipped bytes in the weights, and resume from them
        old = torch.load(checkpoint, map_location="cpu", weights_only=False).get("config", {})
    except Exception as e:  # noqa: BLE001 - a damaged checkpoint is not reused: the run starts afresh
        logger.warning("not continuing the run of %s: %s", checkpoint, e)
        return False
    ignore = ("command", "progress", "resume")
    try:
        # Through TrainConfig: a field added since that run (at its default) changes nothing.
        old = type(cfg).from_json({k: v for k, v in old.items() if k not in ignore}).to_json()
    except (TypeError, ValueError):  # a field removed since, or a value no longer allowed
        return False
    plain = lambda d: {k: v for k, v in json.loads(json.dumps(d)).items() if k not in ignore}
    return plain(old) == plain(cfg.to_json())


def _model_card(m: dict[str, Any], table: str, table_nothin: str, log: list[dict[str, Any]]) -> str:
    r = m["recipe"]
    shown = [e for e in log if e["epoch"] == 1 or e["epoch"] % 10 == 0 or "val_f2_mean" in e or e is log[-1]]
    curve = "\n".join(
        f"| {e['epoch']} | {e['train_loss']:.4f} | {e['seconds']:.1f} | " + (f"{e['val_f2_mean']:.3f}" if "val_f2_mean" in e else "") + " |" for e in shown
    )
    ms = m["onnxruntime_ms_per_1280x1024"]
    return f"""# DLED compact edge model (`{m['model']}`)

Learned edge detector for ppf-meam's 2D front end (DLED, Liu et al. ROBIO 2019), compact CPU variant
of the down / flat / up-convolution family (Simo-Serra et al. 2016). Written by
`ppf-meam-train make-default`; do not edit by hand.

## Interface

- input `image`: (N, 1, H, W) float32, gray / 255 in [0, 1]; H and W multiples of the stride (8):
  pad at the bottom and right (the runtime reflects; the scores below replicate the edge) and
  crop the output back;
- output `edge_logits`: (N, 16, H / 4, W / 4) float32, the logits before the net's last
  depth-to-space (`output_layout` logit_blocks, `output_block` 4): channel 4 dy + dx is the pixel
  (dy, dx) of each 4 x 4 cell (ONNX DepthToSpace mode CRD) and the edge probability is the
  sigmoid of the unshuffled map; binarise at 30 / 255 (DLED's e_thre: the runtime compares the
  logits with its logit, -2.015, while it unshuffles them), then thin;
- ONNX opset 18; `metadata_props`: variant, stride, net_config, threshold, output_layout,
  output_block, training_command, ..., content_sha256 (the file's sha256 with that value as 64
  zeros: a damaged file is refused when opened).

Network: `{json.dumps(m['net'])}`, {m['parameters']:,} parameters, {m['size_bytes'] / 1024:.0f} KB.
onnxruntime, {ms['threads']} threads, one 1280 x 1024 frame: {ms['min']:.1f} ms (min), {ms['median']:.1f} ms
(median of 30; the best of 5 rounds), on {m['machine']} (1-minute load average {ms['load_average_1min']:.1f} when
timed: other work on the machine slows it). torch vs onnxruntime max abs difference: {m['parity_max_abs_diff']:.1e}.

## Data

Simulated bins (`ppf_meam.simulation`, resin material, {m['train_spec']['parts_per_scene']} parts per bin) of
the four built-in parts (ridged_plate, l_bracket, pipe_tee, drilled_block), 1280 x 1024 camera images under
the light conditions A (well lit), B, C, D (darker):

- training: {m['train_spec']['scenes']} scenes per part (seeds {m['train_spec']['seed']} + part index), all four lights;
- validation: {m['val_spec']['scenes']} scenes per part (seeds {m['val_spec']['seed']} + part index), scored during
  training; the recipe (loss, epochs) was chosen on these, so they are not an independent test;
- test: {m['test_spec']['scenes']} scenes per part (seeds {m['test_spec']['seed']} + part index), used only for the table below.

Ground truth: `cv2.Canny(image_A, 50, 100)`, reused for B, C, D of the same scene.

## Training

{r['epochs']} epochs ({m['epochs_done']} done), batch {r['batch']}, {r['crop']} x {r['crop']} random crops with flips; per epoch
every (scene, light) pair plus {r['synthetic']} photometrically darkened copies of each light-A image (exposure
{r['darken']['exposure'][0]:.3g}-{r['darken']['exposure'][1]:.3g} log-uniform, illumination ramp up to +-{r['darken']['gradient']:.0%},
Brooks et al. shot + read noise, 8-bit quantisation), all that {r['repeats']} times with new crops. Loss `{r['loss']}`, optimiser
{r['optimizer']} (lr {r['lr']}, {r['lr_schedule']} schedule), {r['threads']} torch thread(s). The exported weights
are those of the last epoch (no selection on validation scores). Training took
{m['seconds']['train'] / 60:.1f} min (validation included) on {m['machine']}.

Every 10th epoch (seconds: that epoch's wall time, validation included):

| epoch | train loss | seconds | mean validation F @ 2 px (A-D) |
|---|---|---|---|
{curve}

## Test scenes

Precision / recall / F of edge pixels against the ground truth at 1, 2, 3 px tolerance (a pixel
matches when the other map has an edge pixel within that Euclidean distance; counts summed over
scenes). `dled`: this model, binarised at 30 / 255 and Zhang-Suen thinned. `canny`: fixed
`cv2.Canny(image, 50, 100)` on the same shot (the runtime's default; on light A it is the ground
truth itself, hence 1.0). `canny-auto`: Canny of the percentile-stretched (0.5-99.5 %) shot with
median-rule thresholds ((1 -/+ 0.33) x median). `canny-auto-blur`: the same after a Gaussian blur of
1.5 px standard deviation.

{table}

DLED without thinning (binarised only):

{table_nothin}

## Reproduce

From the repository root, with the runtime package and `training/` installed in one environment:

```
{m['command'] or 'ppf-meam-train make-default --out WORK --model-out python/ppf_meam/models'}
```
"""
