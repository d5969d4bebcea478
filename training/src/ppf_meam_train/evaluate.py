"""Edge quality of DLED (ONNX or checkpoint) and the Canny baselines, per light condition.

Methods compared on every shot of every image set against the set's ground truth (Canny 50/100
of the well-lit shot):

``dled``
    the network's probability, binarised at 30 / 255 and Zhang-Suen thinned;
``canny``
    ``cv2.Canny(shot, 50, 100)``: the runtime's fixed thresholds, not re-tuned per light;
``canny-auto``
    Canny of the percentile-stretched shot with median-rule thresholds
    (:func:`~ppf_meam_train.metrics.canny_auto`);
``canny-auto-blur``
    the same after a Gaussian blur of 1.5 px standard deviation (a stronger baseline on noisy,
    dark shots; 1.5 px was the best of 0, 1, 1.5, 2 on the simulated validation scenes).
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence

import numpy as np

from .data import ImageSet, to_input
from .metrics import E_THRE, EdgeCounts, binarize, canny_auto, canny_fixed, edge_counts, thin

__all__ = ["BASELINES", "OnnxEdgeModel", "evaluate_methods", "format_table", "results_to_json"]

EdgeFn = Callable[[np.ndarray], np.ndarray]
BASELINES: dict[str, EdgeFn] = {
    "canny": canny_fixed,
    "canny-auto": canny_auto,
    "canny-auto-blur": lambda g: canny_auto(g, blur=1.5),
}


class OnnxEdgeModel:
    """An exported edge model in onnxruntime: ``prob(gray)`` float32 map, ``__call__(gray)``
    the binarised, thinned boolean edge map. Pads to the model's stride (edge replication)."""

    def __init__(self, path: str | os.PathLike[str], *, threads: int = 2, threshold: float = E_THRE, thinning: bool = True) -> None:
        from .export import onnx_session

        self.session = onnx_session(path, threads=threads)  # ValueError for a missing, damaged or foreign file
        self.metadata = self.session.get_modelmeta().custom_metadata_map
        self.stride = int(self.metadata.get("stride", "1"))
        self.threshold = threshold
        self.thinning = thinning

    def prob(self, gray: np.ndarray) -> np.ndarray:
        from .export import probability_of

        h, w = gray.shape
        x = to_input(gray)
        ph, pw = (-h) % self.stride, (-w) % self.stride
        if ph or pw:
            x = np.pad(x, ((0, ph), (0, pw)), mode="edge")
        return probability_of(self.session.run(None, {"image": x[None, None]})[0], self.metadata)[0, 0, :h, :w]

    def __call__(self, gray: np.ndarray) -> np.ndarray:
        e = binarize(self.prob(gray), self.threshold)
        return thin(e) if self.thinning else e


def evaluate_methods(sets: Sequence[ImageSet], methods: dict[str, EdgeFn], tolerances: tuple[float, ...] = (1.0, 2.0, 3.0)) -> dict[str, dict[str, dict[float, EdgeCounts]]]:
    """``result[method][light][tol]``: match counts summed over the sets."""
    out: dict[str, dict[str, dict[float, EdgeCounts]]] = {m: {} for m in methods}
    for s in sets:
        gt = s.edges > 0
        for light in s.lights:
            img = s.shots[light]
            for name, fn in methods.items():
                per = out[name].setdefault(light, {t: EdgeCounts() for t in tolerances})
                for t, c in edge_counts(fn(img), gt, tolerances).items():
                    per[t] += c
    return {m: dict(sorted(r.items())) for m, r in out.items()}


def results_to_json(results: dict[str, dict[str, dict[float, EdgeCounts]]]) -> dict:
    return {m: {light: {f"{t:g}": c.as_dict() for t, c in per.items()} for light, per in r.items()} for m, r in results.items()}


def format_table(results: dict[str, dict[str, dict[float, EdgeCounts]]], tolerances: tuple[float, ...] = (1.0, 2.0, 3.0)) -> str:
    """A markdown table: one row per method and light, F (P / R) per tolerance."""
    head = "| method | light | " + " | ".join(f"F @ {t:g} px (P / R)" for t in tolerances) + " |"
    rows = [head, "|" + "---|" * (2 + len(tolerances))]
    for m, r in results.items():
        for light, per in r.items():
            cells = [f"{per[t].f:.3f} ({per[t].precision:.2f} / {per[t].recall:.2f})" for t in tolerances]
            rows.append(f"| {m} | {light} | " + " | ".join(cells) + " |")
    return "\n".join(rows)
