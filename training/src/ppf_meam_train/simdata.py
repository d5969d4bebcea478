"""Simulated training and validation data from the runtime package's bin simulator.

Only this module needs ``ppf_meam`` (``pip install ppf-meam``, or the repository root); it is
imported when data is made, never by the rest of the training code.
"""

from __future__ import annotations

import json
import logging
import os
from dataclasses import dataclass
from pathlib import Path

__all__ = ["SimSpec", "make_sim_data"]

logger = logging.getLogger(__name__)

DEFAULT_PARTS = ("ridged_plate", "l_bracket", "pipe_tee", "drilled_block")


@dataclass(frozen=True)
class SimSpec:
    """Scenes per part, parts per scene, lights and the seed offset of one split."""

    scenes: int
    seed: int
    parts_per_scene: int = 12
    lights: tuple[str, ...] = ("A", "B", "C", "D")
    material: str = "resin"


def _matches(folder: Path, part: str, spec: SimSpec, seed: int) -> bool:
    info_path = folder / "dataset.json"
    if not info_path.is_file():
        return False
    from ppf_meam.simulation import Bin
    from ppf_meam.simulation.dataset import bin_of

    info = json.loads(info_path.read_text())
    return (
        info.get("part") == part and info.get("scenes") == spec.scenes and info.get("seed") == seed
        and info.get("parts_per_scene") == spec.parts_per_scene and sorted(info.get("lights", {})) == sorted(spec.lights)
        and info.get("material") == spec.material and bin_of(info) == Bin()
    )


def make_sim_data(out: str | os.PathLike[str], spec: SimSpec, *, parts: tuple[str, ...] = DEFAULT_PARTS, num_threads: int = 0, progress: bool | None = None) -> list[Path]:
    """Simulate ``spec.scenes`` bins of each built-in part into ``out/<part>`` (seed
    ``spec.seed + k`` for the k-th part); a folder already holding the same dataset is kept.
    Returns the dataset folders."""
    try:
        from ppf_meam.parts import builtin_part
        from ppf_meam.simulation.dataset import simulate_dataset
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise RuntimeError("making simulated data needs the runtime package ppf-meam (pip install the repository root)") from e
    folders = []
    for k, part in enumerate(parts):
        folder = Path(out) / part
        seed = spec.seed + k
        if _matches(folder, part, spec, seed):
            logger.info("kept %s (same part, scenes, seed)", folder)
        else:
            logger.info("simulating %d scenes of %s into %s (seed %d)", spec.scenes, part, folder, seed)
            simulate_dataset(
                builtin_part(part), folder, part_name=part, scenes=spec.scenes, parts_per_scene=spec.parts_per_scene,
                lights=spec.lights, seed=seed, material=spec.material, num_threads=num_threads, progress=progress,
            )
        folders.append(folder)
    return folders
