"""Training loop: CPU, one GPU, or DistributedDataParallel under ``torchrun``.

When ``WORLD_SIZE`` is set (``torchrun``), every process joins ``torch.distributed`` (``nccl``
on GPUs, ``gloo`` on CPUs), draws its share of each epoch through a ``DistributedSampler`` and
averages gradients with the others; only rank 0 validates and writes checkpoints and logs.

Output folder::

    OUT/config.json       the run's :class:`TrainConfig` and command line
    OUT/checkpoint.pt     the latest epoch (network, optimiser, scheduler, history); --resume
    OUT/best.pt           the epoch with the best mean validation F at 2 px (or the latest,
                          without validation data)
    OUT/log.jsonl         one JSON line per epoch: train loss, learning rate, seconds, and
                          validation precision / recall / F per light and tolerance

Every file is written to a temporary name and renamed, so a crash never leaves a torn file. A
fresh run refuses an OUT that holds a run; a resumed one refuses settings (:data:`RESUME_SAME`)
other than its checkpoint's, and fewer epochs than it has.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import pickle
import time
import zipfile
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from torch import nn
from torch.utils.data import DataLoader
from torch.utils.data.distributed import DistributedSampler

from ._files import atomic_target, write_bytes_atomic
from .augment import DarkenConfig
from .data import GROUND_TRUTHS, CropDataset, ImageSet, load_image_sets, to_input
from .losses import get_loss
from .metrics import E_THRE, EdgeCounts, binarize, edge_counts, thin
from .nets import EdgeNet, build_net, pad_to_stride

__all__ = ["CHECKPOINT_FORMAT", "TrainConfig", "check_crcs", "evaluate_sets", "load_checkpoint", "predict", "save_checkpoint", "train"]

logger = logging.getLogger(__name__)

CHECKPOINT_FORMAT = "ppf-meam-train/1"
OPTIMIZERS = ("adadelta", "adam")
DEFAULT_LR = {"adadelta": 1.0, "adam": 1e-3}
#: Options (flag -> TrainConfig field) a resumed run must share with its checkpoint's: they shape
#: the optimisation and the crops. --epochs may grow; data folders, validation and run options
#: (threads, device, ...) may change. The network itself is compared separately.
RESUME_SAME = {
    "--variant": "variant", "--batch": "batch", "--loss": "loss", "--optimizer": "optimizer", "--lr": "lr", "--lr-schedule": "lr_schedule",
    "--weight-decay": "weight_decay", "--crop": "crop", "--repeats": "repeats", "--synthetic": "synthetic", "--exposure": "darken.exposure",
    "--gradient": "darken.gradient", "flips (--no-flips)": "flips", "--lights": "lights", "--ground-truth": "ground_truth", "--seed": "seed",
}
RUN_FILES = ("checkpoint.pt", "best.pt", "log.jsonl")


@dataclass(frozen=True)
class TrainConfig:
    """Everything a training run depends on (paper defaults where the paper gives one).

    data, val:
        Folders of image sets (see :mod:`ppf_meam_train.data`); ``val`` may be empty.
    variant, net_kwargs:
        Network (see :mod:`ppf_meam_train.nets`).
    epochs, batch, loss, optimizer, lr:
        The paper: 50 epochs of batch 1, plain MSE, Adadelta with lr 1.0, rho 0.95, eps 1e-7
        (Keras' values; torch's defaults differ). ``lr = None``: 1.0 for Adadelta, 1e-3 for Adam.
    lr_schedule:
        ``"constant"`` (the paper) or ``"cosine"`` (decay to 0 over the run, per step).
    crop, repeats, synthetic, darken, flips:
        Crops per epoch: every (set, light) pair plus ``synthetic`` darkened copies of each
        well-lit image, ``repeats`` times; ``crop`` must be a multiple of the net's stride.
    lights:
        Light names to train on (None = all); the well-lit shot is always read for the truth.
    ground_truth:
        ``"canny"`` (Canny of the well-lit shot, the paper's) or ``"geometric"`` (the
        simulator's edge maps; simulated data only), for training and validation alike.
    val_every, val_max_sets:
        Validate every this many epochs (0 = never) on at most this many sets (0 = all).
    init:
        Start from these weights instead of random ones: a checkpoint of this package
        (``.pt``) or an exported compact model (``.onnx``, e.g. the runtime's shipped
        ``dled_compact.onnx``; see :func:`~ppf_meam_train.export.load_onnx_net`), holding the
        network this run builds. Fine-tuning the default
        model on a plant's own captured image sets starts here. A resumed run (``resume``)
        continues from its checkpoint instead.
    """

    data: tuple[str, ...]
    out: str
    val: tuple[str, ...] = ()
    variant: str = "compact"
    net_kwargs: dict[str, Any] = field(default_factory=dict)
    epochs: int = 50
    batch: int = 1
    loss: str = "mse"
    optimizer: str = "adadelta"
    lr: float | None = None
    lr_schedule: str = "constant"
    weight_decay: float = 0.0
    crop: int = 256
    repeats: int = 1
    synthetic: int = 2
    darken: DarkenConfig = DarkenConfig()
    flips: bool = True
    lights: tuple[str, ...] | None = None
    ground_truth: str = "canny"
    seed: int = 0
    workers: int = 0
    threads: int = 0
    device: str = "auto"
    val_every: int = 1
    val_max_sets: int = 0
    max_minutes: float = 0.0
    resume: str | None = None
    init: str | None = None
    progress: bool | None = None
    command: str = ""

    def __post_init__(self) -> None:
        if not self.data:
            raise ValueError("`data`: give at least one training data folder")
        if self.epochs < 1 or self.batch < 1:
            raise ValueError(f"`epochs` and `batch` must be >= 1, got {self.epochs}, {self.batch}")
        if self.optimizer not in OPTIMIZERS:
            raise ValueError(f"`optimizer` must be one of {OPTIMIZERS}, got {self.optimizer!r}")
        if self.lr_schedule not in ("constant", "cosine"):
            raise ValueError(f"`lr_schedule` must be 'constant' or 'cosine', got {self.lr_schedule!r}")
        if self.device not in ("auto", "cpu", "cuda"):
            raise ValueError(f"`device` must be 'auto', 'cpu' or 'cuda', got {self.device!r}")
        get_loss(self.loss)
        # (math.isfinite: NaN fails every comparison, and would pass as "not below 0".)
        if self.lr is not None and not (math.isfinite(self.lr) and self.lr >= 0):  # 0: the weights stay (a check of --init)
            raise ValueError(f"`lr` must be a finite number >= 0 (or None, the optimizer's default), got {self.lr}")
        if not (math.isfinite(self.weight_decay) and self.weight_decay >= 0):
            raise ValueError(f"`weight_decay` must be a finite number >= 0, got {self.weight_decay}")
        if not (math.isfinite(self.max_minutes) and self.max_minutes >= 0):
            raise ValueError(f"`max_minutes` must be a finite number >= 0 (0 = no budget), got {self.max_minutes}")
        for name in ("seed", "workers", "threads", "val_every", "val_max_sets"):
            if getattr(self, name) < 0:
                raise ValueError(f"`{name}` must be >= 0, got {getattr(self, name)}")
        if self.ground_truth not in GROUND_TRUTHS:
            raise ValueError(f"`ground_truth` must be one of {GROUND_TRUTHS}, got {self.ground_truth!r}")

    def to_json(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["darken"] = dataclasses.asdict(self.darken)
        return d

    @staticmethod
    def from_json(d: dict[str, Any]) -> TrainConfig:
        d = dict(d)
        dk = d.pop("darken", None)
        for k in ("data", "val"):
            d[k] = tuple(d.get(k, ()))
        if d.get("lights") is not None:
            d["lights"] = tuple(d["lights"])
        if dk is not None:
            d["darken"] = DarkenConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in dk.items()})
        return TrainConfig(**d)


class _Logits(nn.Module):
    """Wraps a net so that ``forward`` gives logits: DDP syncs gradients only through forward."""

    def __init__(self, net: EdgeNet) -> None:
        super().__init__()
        self.net = net

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net.logits(x)


def save_checkpoint(path: str | os.PathLike[str], state: dict[str, Any]) -> None:
    """Write a checkpoint dict atomically (temporary file + rename)."""
    with atomic_target(path) as tmp:
        torch.save({"format": CHECKPOINT_FORMAT, **state}, tmp)


def check_crcs(path: str | os.PathLike[str]) -> None:
    """``ValueError`` when a zip member of a checkpoint fails its CRC: torch.load does not check
    them, and would load flipped bytes in the weights. Not a zip file: left to torch.load."""
    try:
        with zipfile.ZipFile(path) as z:
            bad = z.testzip()
    except (OSError, zipfile.BadZipFile):
        return
    if bad is not None:
        raise ValueError(f"checkpoint {path} is damaged: its part {bad} fails its CRC check")


def load_checkpoint(path: str | os.PathLike[str], map_location: str | torch.device = "cpu") -> tuple[EdgeNet, dict[str, Any]]:
    """The network of a checkpoint (eval mode, on ``map_location``) and the whole checkpoint
    dict. ``ValueError`` for a missing, damaged or foreign file."""
    check_crcs(path)
    try:
        ckpt = torch.load(os.fspath(path), map_location=map_location, weights_only=False)
    except (OSError, RuntimeError, EOFError, pickle.UnpicklingError) as e:
        raise ValueError(f"cannot read checkpoint {path}: {' '.join(str(e).split())}") from e  # torch's messages run over lines
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT or not isinstance(ckpt.get("net"), dict) or "model" not in ckpt:
        raise ValueError(f"{path} is not a {CHECKPOINT_FORMAT} checkpoint")
    cfg = dict(ckpt["net"])
    try:
        net = build_net(cfg.pop("variant"), **cfg)
        net.load_state_dict(ckpt["model"])
    except (KeyError, TypeError, ValueError, RuntimeError) as e:
        raise ValueError(f"checkpoint {path} holds no network this version builds: {' '.join(str(e).split())}") from e
    if not all(torch.isfinite(t).all() for t in net.state_dict().values() if t.is_floating_point()):  # batch norm's statistics too
        raise ValueError(f"checkpoint {path} holds non-finite weights (its training diverged)")
    return net.eval(), ckpt


@torch.no_grad()
def predict(net: EdgeNet, gray: np.ndarray, device: torch.device | str = "cpu") -> np.ndarray:
    """Edge probability (float32, same shape) of one 2-D uint8 image; pads to the net's stride."""
    x = torch.from_numpy(to_input(gray))[None, None].to(device)
    x, (h, w) = pad_to_stride(x, net.stride)
    was_training = net.training
    net.eval()
    y = net(x)[0, 0, :h, :w].float().cpu().numpy()
    net.train(was_training)
    return y


def evaluate_sets(
    net: EdgeNet,
    sets: Sequence[ImageSet],
    *,
    device: torch.device | str = "cpu",
    tolerances: tuple[float, ...] = (1.0, 2.0, 3.0),
    threshold: float = E_THRE,
    thinning: bool = True,
) -> dict[str, dict[float, EdgeCounts]]:
    """Match counts per light name and tolerance of the binarised (and thinned) prediction of
    every shot against its set's ground truth."""
    out: dict[str, dict[float, EdgeCounts]] = {}
    for s in sets:
        gt = s.edges > 0
        for light, img in s.shots.items():
            e = binarize(predict(net, img, device), threshold)
            if thinning:
                e = thin(e)
            per = out.setdefault(light, {t: EdgeCounts() for t in tolerances})
            for t, c in edge_counts(e, gt, tolerances).items():
                per[t] += c
    return dict(sorted(out.items()))


def counts_to_json(counts: dict[str, dict[float, EdgeCounts]]) -> dict[str, dict[str, dict[str, float]]]:
    return {light: {f"{t:g}": c.as_dict() for t, c in per.items()} for light, per in counts.items()}


def _mean_f(counts: dict[str, dict[float, EdgeCounts]], tol: float = 2.0) -> float:
    fs = [per[tol].f for per in counts.values() if tol in per]
    return float(np.mean(fs)) if fs else 0.0


def _setup_distributed(config: TrainConfig) -> tuple[int, int, torch.device]:
    """(rank, world size, device); joins the process group when launched by torchrun."""
    want_cuda = config.device == "cuda" or (config.device == "auto" and torch.cuda.is_available())
    if want_cuda and not torch.cuda.is_available():
        raise RuntimeError("`device` 'cuda' asked for, but torch sees no CUDA device")
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if "WORLD_SIZE" not in os.environ:
        return 0, 1, torch.device("cuda" if want_cuda else "cpu")
    local = int(os.environ.get("LOCAL_RANK", "0"))
    if want_cuda:
        torch.cuda.set_device(local)
        device = torch.device("cuda", local)
    else:
        device = torch.device("cpu")
    if not dist.is_initialized():
        dist.init_process_group(backend="nccl" if want_cuda else "gloo")
    return dist.get_rank(), world, device


def _make_optimizer(net: nn.Module, config: TrainConfig) -> torch.optim.Optimizer:
    lr = DEFAULT_LR[config.optimizer] if config.lr is None else config.lr
    if config.optimizer == "adadelta":
        return torch.optim.Adadelta(net.parameters(), lr=lr, rho=0.95, eps=1e-7, weight_decay=config.weight_decay)
    return torch.optim.Adam(net.parameters(), lr=lr, weight_decay=config.weight_decay)


def _initial_net(path: str) -> EdgeNet:
    """The network of a checkpoint (``.pt``) or an exported model (``.onnx``)."""
    if not Path(path).is_file():
        raise ValueError(f"`init`: no file {path}")
    if Path(path).suffix.lower() == ".onnx":
        from .export import load_onnx_net

        return load_onnx_net(path)
    return load_checkpoint(path)[0]


def _saved_run(config: TrainConfig, out: Path, net: EdgeNet, device: torch.device) -> tuple[Path, dict[str, Any]] | None:
    """The checkpoint (path, dict) a resumed run continues, or None for a fresh run; refuses an
    output folder that cannot take the run, and a resume with other settings than the saved run's."""
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out} is a file: give a folder for the run")
    if config.resume is None:
        old = [n for n in RUN_FILES if (out / n).exists()]
        if old:
            raise ValueError(f"--out {out} already holds a run ({', '.join(old)}): pass --resume to continue it, or give another --out")
        return None
    path = out / "checkpoint.pt" if config.resume in ("", "auto") else Path(config.resume)
    _, ckpt = load_checkpoint(path, map_location=device)
    missing = sorted({"epoch", "optimizer", "scheduler", "torch_rng", "history", "best"} - set(ckpt))
    if missing:
        raise ValueError(f"--resume: {path} holds weights but not a run's state (no {', '.join(missing)}): start from its weights with --init")
    if ckpt["net"] != net.config():
        raise ValueError(f"--resume: checkpoint {path} holds network {ckpt['net']}, this run builds {net.config()}")

    def settings(cfg: dict[str, Any]) -> dict[str, Any]:
        cfg = json.loads(json.dumps(cfg))  # tuples as lists
        if cfg.get("lr", 0) is None:
            cfg["lr"] = DEFAULT_LR.get(cfg.get("optimizer", ""))
        d = {}
        for flag, key in RESUME_SAME.items():
            name, _, sub = key.partition(".")
            if name in cfg and (not sub or sub in cfg[name]):  # a field added since that run: not compared
                d[flag] = cfg[name][sub] if sub else cfg[name]
        return d

    saved, here = settings(ckpt.get("config", {})), settings(config.to_json())
    differ = [f"{flag}: {here[flag]} here, {v} in the run" for flag, v in saved.items() if v != here[flag]]
    if differ:
        raise ValueError(
            f"--resume: {path} was trained with other settings: {'; '.join(differ)}. Resume with the run's settings (only --epochs may grow) or train into another --out"
        )
    if ckpt["epoch"] > config.epochs:
        raise ValueError(f"--resume: the run in {path} already has {ckpt['epoch']} epochs, more than --epochs {config.epochs}: give a larger --epochs to train longer")
    return path, ckpt


def train(config: TrainConfig, *, train_sets: list[ImageSet] | None = None, val_sets: list[ImageSet] | None = None) -> EdgeNet:
    """Train (or resume) a network as ``config`` says; returns it (eval mode, unwrapped).

    ``train_sets`` / ``val_sets`` replace reading ``config.data`` / ``config.val`` (tests)."""
    rank, world, device = _setup_distributed(config)
    if config.threads > 0:
        torch.set_num_threads(config.threads)
    out = Path(config.out)
    torch.manual_seed(config.seed)
    net = build_net(config.variant, **config.net_kwargs)
    if config.crop % net.stride:
        raise ValueError(f"`crop` {config.crop} must be a multiple of the network's stride {net.stride}")
    # The output folder, the checkpoint and the starting weights before the data: a wrong one fails at once.
    saved = _saved_run(config, out, net, device)
    if saved is not None and saved[1]["epoch"] == config.epochs:
        logger.warning("the run in %s already has its %d epochs: nothing to train (give a larger --epochs to train longer)", saved[0], config.epochs)
        net.load_state_dict(saved[1]["model"])
        return net.to(device).eval()
    if config.init is not None and saved is None:
        start = _initial_net(config.init)
        if start.config() != net.config():
            raise ValueError(f"`init`: {config.init} holds network {start.config()}, this run builds {net.config()}")
        net.load_state_dict(start.state_dict())
        logger.info("starting from the weights of %s", config.init)
    if rank == 0:
        out.mkdir(parents=True, exist_ok=True)
    if train_sets is None:
        train_sets = load_image_sets(list(config.data), lights=config.lights, ground_truth=config.ground_truth)
    if val_sets is None:
        # The lights are the training data's: validation scores those of them it has.
        val_sets = load_image_sets(list(config.val), lights=config.lights, ground_truth=config.ground_truth, require_lights=False) if config.val else []
    if config.val_max_sets:
        val_sets = val_sets[: config.val_max_sets]

    net.to(device)
    loss_fn = get_loss(config.loss)
    optimizer = _make_optimizer(net, config)
    ds = CropDataset(train_sets, crop=config.crop, repeats=config.repeats, synthetic=config.synthetic, darken_config=config.darken, flips=config.flips, seed=config.seed)
    # One sampler for every case: with world size 1 it is a seeded per-epoch shuffle.
    sampler = DistributedSampler(ds, num_replicas=world, rank=rank, shuffle=True, seed=config.seed)
    loader = DataLoader(ds, batch_size=config.batch, sampler=sampler, num_workers=config.workers, pin_memory=device.type == "cuda", drop_last=False)
    steps_per_epoch = len(loader)
    total_steps = steps_per_epoch * config.epochs
    scheduler = torch.optim.lr_scheduler.LambdaLR(
        optimizer, (lambda s: 0.5 * (1 + math.cos(math.pi * min(s, total_steps) / total_steps))) if config.lr_schedule == "cosine" else (lambda s: 1.0)
    )

    start_epoch, history, best = 0, [], {"epoch": -1, "val_f2_mean": -1.0}
    if saved is not None:
        path, ckpt = saved
        net.load_state_dict(ckpt["model"])
        optimizer.load_state_dict(ckpt["optimizer"])
        scheduler.load_state_dict(ckpt["scheduler"])
        torch.set_rng_state(ckpt["torch_rng"].cpu())
        start_epoch, history, best = ckpt["epoch"], ckpt["history"], ckpt["best"]
        logger.info("resumed from %s after epoch %d", path, start_epoch)

    model: nn.Module = _Logits(net)
    if world > 1:
        model = nn.parallel.DistributedDataParallel(model, device_ids=[device.index] if device.type == "cuda" else None)
    if rank == 0:
        write_bytes_atomic(out / "config.json", json.dumps({"config": config.to_json(), "net": net.config(), "world_size": world}, indent=1).encode())
        logger.info(
            "training %s (%s) on %d crops/epoch x %d epochs, batch %d x %d process(es), %s on %s",
            config.variant, net.config(), len(ds), config.epochs, config.batch, world, config.loss, device,
        )

    from tqdm import tqdm

    t_start = time.monotonic()
    for epoch in range(start_epoch, config.epochs):
        t0 = time.monotonic()
        ds.set_epoch(epoch)
        sampler.set_epoch(epoch)
        model.train()
        total, n = torch.zeros((), dtype=torch.float64, device=device), 0  # summed on the device: no sync per step
        bar = tqdm(loader, desc=f"epoch {epoch + 1}/{config.epochs}", unit="batch", disable=True if rank else (None if config.progress is None else not config.progress), leave=False)
        for x, y in bar:
            x, y = x.to(device, non_blocking=True), y.to(device, non_blocking=True)
            optimizer.zero_grad(set_to_none=True)
            loss = loss_fn(model(x), y)
            loss.backward()
            optimizer.step()
            scheduler.step()
            total += loss.detach().double()
            n += 1
            if n % 20 == 0:
                bar.set_postfix(loss=f"{total.item() / n:.4f}")
        bar.close()
        train_loss = total.item() / max(n, 1)
        if world > 1:
            t = torch.tensor([train_loss], dtype=torch.float64, device=device)
            dist.all_reduce(t)
            train_loss = t.item() / world
        if not math.isfinite(train_loss):  # the weights are lost too: nothing worth a checkpoint
            lr = config.lr if config.lr is not None else DEFAULT_LR[config.optimizer]
            raise RuntimeError(f"training diverged: the loss is {train_loss} in epoch {epoch + 1} (a learning rate too high? --lr {lr:g}); the last"
                               " checkpoint is kept: start a run with a lower --lr from its weights with --init CHECKPOINT and another --out")
        record: dict[str, Any] = {"epoch": epoch + 1, "train_loss": train_loss, "lr": optimizer.param_groups[0]["lr"], "seconds": 0.0}
        stop = False
        if rank == 0:
            if val_sets and config.val_every and ((epoch + 1) % config.val_every == 0 or epoch + 1 == config.epochs):
                counts = evaluate_sets(net, val_sets, device=device)
                record["val"] = counts_to_json(counts)
                record["val_f2_mean"] = _mean_f(counts)
            record["seconds"] = time.monotonic() - t0
            history.append(record)
            # Without validation data the latest epoch is the best; with it, only validated epochs count.
            improved = record["val_f2_mean"] > best["val_f2_mean"] if "val_f2_mean" in record else not val_sets
            if improved:
                best = {"epoch": epoch + 1, "val_f2_mean": record.get("val_f2_mean", -1.0)}
            state = {
                "net": net.config(), "model": net.state_dict(), "optimizer": optimizer.state_dict(), "scheduler": scheduler.state_dict(),
                "torch_rng": torch.get_rng_state(), "epoch": epoch + 1, "history": history, "best": best,
                "config": config.to_json(), "command": config.command,
            }
            save_checkpoint(out / "checkpoint.pt", state)
            if improved:
                save_checkpoint(out / "best.pt", state)
            # The whole history, atomically: a run resumed from an earlier checkpoint (best.pt)
            # logs its epochs once, and a kill mid-write leaves the last complete log.
            write_bytes_atomic(out / "log.jsonl", "".join(json.dumps(r) + "\n" for r in history).encode())
            val = " ".join(f"{light}:{per['2']['f']:.3f}" for light, per in record.get("val", {}).items())
            logger.info("epoch %d/%d: loss %.5f, %.1f s%s", epoch + 1, config.epochs, train_loss, record["seconds"], f", val F@2px {val}" if val else "")
            elapsed = (time.monotonic() - t_start) / 60.0
            per_epoch = elapsed / (epoch + 1 - start_epoch)
            stop = bool(config.max_minutes) and elapsed + per_epoch > config.max_minutes and epoch + 1 < config.epochs
            if stop:
                logger.warning("stopping after epoch %d: the next would pass --max-minutes %.1f", epoch + 1, config.max_minutes)
        if world > 1:
            flag = torch.tensor([int(stop)], device=device)
            dist.broadcast(flag, 0)
            stop = bool(flag.item())
        if stop:
            break
    if world > 1:
        dist.barrier()
    return net.eval()
