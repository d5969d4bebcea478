"""Time an exported edge model in onnxruntime (CPU, explicit thread counts)."""

from __future__ import annotations

import os
import time
from dataclasses import dataclass

import numpy as np

__all__ = ["BenchResult", "bench_onnx"]


@dataclass(frozen=True)
class BenchResult:
    """Milliseconds per frame: the minimum and the median over ``runs`` timed runs."""

    model: str
    height: int
    width: int
    threads: int
    runs: int
    min_ms: float
    median_ms: float

    def __str__(self) -> str:
        return (
            f"{os.path.basename(self.model)}: {self.width}x{self.height} frame, {self.threads} thread(s): "
            f"min {self.min_ms:.2f} ms, median {self.median_ms:.2f} ms over {self.runs} runs"
        )


def bench_onnx(path: str | os.PathLike[str], *, height: int = 1024, width: int = 1280, threads: int = 2, runs: int = 30, warmup: int = 5) -> BenchResult:
    """Run the model ``warmup + runs`` times on a random ``(1, 1, height, width)`` frame; any
    model with one 4-D float input (``ValueError`` for another, or a file that is none, or a
    frame that is not a multiple of the stride an export of this package names)."""
    from .export import onnx_session

    sess = onnx_session(path, threads=threads, sequential=True, exported=False)
    inputs = sess.get_inputs()
    if len(inputs) != 1 or inputs[0].type != "tensor(float)" or len(inputs[0].shape) != 4:
        raise ValueError(f"{path}: bench feeds one (1, 1, H, W) float32 frame, the model takes {[(i.name, i.type, i.shape) for i in inputs]}")
    stride = sess.get_modelmeta().custom_metadata_map.get("stride", "1")
    if stride.isdigit() and int(stride) > 1 and (height % int(stride) or width % int(stride)):
        # The runtime pads a frame to the stride: a frame that is not a multiple times another net.
        raise ValueError(f"`height` x `width` {height} x {width}: {path} takes multiples of its stride {stride} (the runtime pads to them); give such a frame")
    x = np.random.default_rng(0).random((1, 1, height, width), dtype=np.float32)
    name = inputs[0].name
    for _ in range(warmup):
        sess.run(None, {name: x})
    times = []
    for _ in range(runs):
        t = time.perf_counter()
        sess.run(None, {name: x})
        times.append((time.perf_counter() - t) * 1000.0)
    return BenchResult(os.fspath(path), height, width, threads, runs, float(np.min(times)), float(np.median(times)))
