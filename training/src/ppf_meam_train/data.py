"""Training data: image sets on disk, their ground truth, and a torch dataset of random crops.

An *image set* is one scene shot under several lights: one well-lit image and darker shots of the
same view. Ground truth is the Canny edge map of the well-lit image with fixed thresholds
(:data:`GT_CANNY_LOW`, :data:`GT_CANNY_HIGH`: ``cv2.Canny(gray, 50, 100)``, the runtime's
``CannyEdges`` defaults), reused for every darker shot of the set, as in DLED (Liu et al. 2019).
For simulated datasets the simulator's geometric edges (``ground_truth="geometric"``: the scene's
``edges_camera.png``, outlines, depth jumps and creases, without the shadows and shading edges
that Canny of the well-lit image holds) are the other choice.

Two layouts are read (:func:`load_image_sets` tells them apart):

Captured sets::

    DIR/<set>/bright.png        the well-lit image (light name "bright")
    DIR/<set>/dark_<name>.png   darker shots of the same view (light name "dark_<name>")

    8- or 16-bit, gray or colour (converted to gray; 16-bit scaled by 1/257, so 12-bit data in
    16-bit files must first be scaled to 0-65535); .png, .jpg, .jpeg, .tif, .tiff or .bmp. The
    names ``bright`` and ``dark_`` and the suffixes are matched ignoring case ("Bright.PNG" is
    light "bright"; a dark shot's light name is its file's stem, "Dark_Q"). Every image of a set must have the same size, and a set folder with dark
    shots but no bright image, a truncated PNG or JPEG file, or a well-lit image without a
    single ground-truth edge pixel is refused.

Simulated datasets (``ppf_meam.simulation.simulate_dataset``)::

    DIR/dataset.json
    DIR/scenes/<NNNNNN>/image_<L>.png   L = A, B, C, D; A is the well-lit one
    DIR/scenes/<NNNNNN>/edges_camera.png  the geometric edges (255 = edge), for "geometric"

A folder whose sub-folders are simulated datasets (``DIR/<name>/dataset.json``) is read as all of
them. Nothing here imports ``ppf_meam``: the runtime package is not needed to read its datasets.
"""

from __future__ import annotations

import json
import logging
import os
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from .augment import DarkenConfig, darken, random_crop, random_flip

__all__ = [
    "GT_CANNY_HIGH",
    "GT_CANNY_LOW",
    "GROUND_TRUTHS",
    "IMAGE_SUFFIXES",
    "CropDataset",
    "ImageSet",
    "ground_truth",
    "load_image_sets",
    "to_input",
]

logger = logging.getLogger(__name__)

#: Hysteresis thresholds of the ground-truth Canny (3x3 Sobel, L1 gradient, 8-bit image).
GT_CANNY_LOW = 50
GT_CANNY_HIGH = 100
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp")
SIM_BRIGHT_LIGHT = "A"
#: Ground-truth rules: Canny of the well-lit image (any layout), or the simulator's geometric
#: edges (simulated datasets only).
GROUND_TRUTHS = ("canny", "geometric")


def ground_truth(bright: np.ndarray) -> np.ndarray:
    """Edge map (uint8, 0 or 255) of a well-lit 8-bit gray image: ``cv2.Canny(gray, 50, 100)``."""
    return cv2.Canny(bright, GT_CANNY_LOW, GT_CANNY_HIGH)


@dataclass(frozen=True)
class ImageSet:
    """One view under several lights. ``shots`` maps light name -> 2-D uint8 image (the shots
    used as inputs); ``reference`` is the well-lit image (light ``bright``, kept even when that
    light is not among the inputs) and ``edges`` its ground truth (uint8, 0 or 255)."""

    name: str
    bright: str
    shots: dict[str, np.ndarray] = field(repr=False)
    reference: np.ndarray = field(repr=False)
    edges: np.ndarray = field(repr=False)

    @property
    def shape(self) -> tuple[int, int]:
        return self.edges.shape  # type: ignore[return-value]

    @property
    def lights(self) -> list[str]:
        return sorted(self.shots)

    @staticmethod
    def from_shots(name: str, bright: str, shots: dict[str, np.ndarray], edges: np.ndarray | None = None) -> ImageSet:
        """The set of ``shots``; its ground truth ``edges`` (uint8, 0 or 255), or when None
        Canny of the well-lit shot."""
        if bright not in shots:
            raise ValueError(f"image set {name}: no well-lit shot {bright!r} among {sorted(shots)}")
        shapes = {k: v.shape for k, v in shots.items()}
        if len(set(shapes.values())) != 1:
            raise ValueError(f"image set {name}: shots differ in size: {shapes}")
        if edges is not None and edges.shape != shots[bright].shape:
            raise ValueError(f"image set {name}: its edge map is {edges.shape}, its shots {shots[bright].shape}")
        ref = shots[bright]
        edges = ground_truth(ref) if edges is None else edges
        if not edges.any():  # nothing to learn or score: blank, black or far too dark data
            hint = " (12-bit data in 16-bit files? 16-bit images are scaled by 1/257: scale such data to 0-65535 first)" if 0 < ref.max() <= 16 else ""
            raise ValueError(f"image set {name}: its ground truth has no edge pixels: the well-lit shot {bright!r} has values {ref.min()}-{ref.max()}{hint}")
        return ImageSet(name, bright, shots, ref, edges)


def _complete(data: bytes) -> bool:
    """Whether a PNG / JPEG file's image data ends as it should (OpenCV decodes a truncated JPEG
    with its missing rows grey; libjpeg only prints a warning): a PNG holds its IEND chunk, a
    JPEG an end-of-image marker after its first scan (entropy-coded data never holds one; a
    thumbnail in its header and trailers after it, as cameras append, do not count). The format
    is read from the file's signature, not its name (a PNG saved as .jpg is a PNG). Other
    formats: True."""
    if data.startswith(b"\x89PNG\r\n\x1a\n"):
        return b"IEND\xaeB`\x82" in data
    if data.startswith(b"\xff\xd8"):
        scan = data.find(b"\xff\xda")
        return scan >= 0 and data.find(b"\xff\xd9", scan) >= 0
    return True


def read_gray(path: str | os.PathLike[str]) -> np.ndarray:
    """An image file as 2-D uint8 gray (colour converted, 16-bit scaled by 1/257). Raises
    ``ValueError`` for an unreadable file, or a PNG / JPEG without its end marker (truncated)."""
    try:
        data = Path(path).read_bytes()
    except OSError as e:
        raise ValueError(f"cannot read image {path}: {e}") from e
    if not _complete(data):
        raise ValueError(f"image {path} is truncated or damaged: its image data has no end marker")
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ValueError(f"cannot read image {path}")
    if img.ndim == 3:
        code = cv2.COLOR_BGRA2GRAY if img.shape[2] == 4 else cv2.COLOR_BGR2GRAY
        img = cv2.cvtColor(img, code)
    if img.dtype == np.uint16:
        img = np.clip(np.rint(img / 257.0), 0, 255).astype(np.uint8)
    if img.dtype != np.uint8:
        raise ValueError(f"image {path}: expected 8- or 16-bit, got {img.dtype}")
    return img


def _image_files(folder: Path) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)


def _shot_files(folder: Path) -> dict[str, list[Path]]:
    """The captured shots' files in ``folder`` by light: ``bright.*`` (light "bright") and
    ``dark_*.*`` (light: the file's stem), matched ignoring case like the suffixes, so that
    ``Bright.PNG`` is the well-lit shot and ``dark_q.png`` and ``DARK_Q.jpg`` one light twice.
    Other files (notes, masks) are not shots."""
    shots: dict[str, list[Path]] = {}
    for p in _image_files(folder):
        key = p.stem.lower()
        if key == "bright" or key.startswith("dark_"):
            shots.setdefault(key, []).append(p)
    return {"bright" if k == "bright" else v[0].stem: v for k, v in shots.items()}


def _load_captured(root: Path, seen: set[str]) -> list[ImageSet]:
    sets = []
    for folder in sorted(p for p in root.iterdir() if p.is_dir()):
        files = _shot_files(folder)
        if not files:
            continue
        if "bright" not in files:
            raise ValueError(f"image set {folder}: no bright.png (the well-lit shot, for the ground truth) beside {sorted(p.name for f in files.values() for p in f)}")
        shots = {}
        for light, paths in files.items():
            if len(paths) > 1:
                raise ValueError(f"image set {folder}: two files for light {light!r}: {sorted(p.name for p in paths)}")
            shots[light] = read_gray(paths[0])
        seen.update(shots)
        sets.append(ImageSet.from_shots(f"{root.name}/{folder.name}", "bright", shots))
    return sets


def _load_simulated(root: Path, lights: tuple[str, ...] | None, truth: str, seen: set[str]) -> list[ImageSet]:
    info = json.loads((root / "dataset.json").read_text())
    if not str(info.get("format", "")).startswith("ppf-meam-sim/"):
        raise ValueError(f"{root}: dataset.json has format {info.get('format')!r}, not a ppf-meam simulated dataset")
    sets = []
    for folder in sorted(p for p in (root / "scenes").iterdir() if p.is_dir() and not p.name.startswith(".")):
        shots = {}
        for p in sorted(folder.glob("image_*.png")):
            light = p.stem.split("_", 1)[1]
            seen.add(light)
            if lights is None or light in lights or light == SIM_BRIGHT_LIGHT:
                shots[light] = read_gray(p)
        edges = None
        if truth == "geometric":
            if not (folder / "edges_camera.png").is_file():
                raise ValueError(f"{folder}: no edges_camera.png for the geometric ground truth (simulated by an earlier ppf-meam: simulate it again)")
            edges = np.where(read_gray(folder / "edges_camera.png") > 0, 255, 0).astype(np.uint8)
        sets.append(ImageSet.from_shots(f"{root.name}/{folder.name}", SIM_BRIGHT_LIGHT, shots, edges))
    return sets


def load_image_sets(
    paths: list[str | os.PathLike[str]] | str | os.PathLike[str], *, lights: tuple[str, ...] | None = None, ground_truth: str = "canny",
    require_lights: bool = True,
) -> list[ImageSet]:
    """Read every image set under ``paths`` (captured or simulated layouts, see the module
    docstring). ``lights`` keeps only those light names (the well-lit one is always read, for
    the ground truth). ``ground_truth``: one of :data:`GROUND_TRUTHS` ("geometric" reads the
    simulator's edge maps and refuses captured sets). Raises ``ValueError`` for a folder that
    holds neither layout, and (``require_lights``) for a light in ``lights`` that no set has."""
    if ground_truth not in GROUND_TRUTHS:
        raise ValueError(f"`ground_truth` must be one of {GROUND_TRUTHS}, got {ground_truth!r}")
    if isinstance(paths, (str, os.PathLike)):
        paths = [paths]
    sets: list[ImageSet] = []
    seen: set[str] = set()  # every light name in the data, to refuse a mistyped one in `lights`
    for p in map(Path, paths):
        if not p.is_dir():
            raise ValueError(f"data folder {p} does not exist")
        if (p / "dataset.json").is_file():
            found = _load_simulated(p, lights, ground_truth, seen)
        else:
            sims = sorted(c for c in p.iterdir() if (c / "dataset.json").is_file())
            if not sims and ground_truth == "geometric":
                raise ValueError(f"data folder {p}: the geometric ground truth needs simulated datasets (dataset.json); captured sets have no geometry")
            found = [s for c in sims for s in _load_simulated(c, lights, ground_truth, seen)] if sims else _load_captured(p, seen)
        if not found and (own := _shot_files(p)):
            raise ValueError(f"data folder {p} looks like an image set itself (it holds shots {', '.join(sorted(own))}): pass the folder above it")
        if not found:
            raise ValueError(
                f"data folder {p}: no image sets (expected <set>/bright.png + <set>/dark_*.png, or a simulated dataset with dataset.json)"
            )
        if lights is not None:
            found = [ImageSet(s.name, s.bright, {k: v for k, v in s.shots.items() if k in lights}, s.reference, s.edges) for s in found]
        sets.extend(found)
    unknown = sorted(set(lights or ()) - seen)
    if unknown and require_lights:
        raise ValueError(f"--lights: no shots of {', '.join(unknown)} in {', '.join(map(str, paths))}; its lights: {', '.join(sorted(seen))}")
    logger.info("read %d image sets from %s", len(sets), ", ".join(map(str, paths)))
    return sets


def to_input(gray: np.ndarray) -> np.ndarray:
    """Network input from an 8-bit gray image: float32 ``gray / 255`` (same shape)."""
    return gray.astype(np.float32) * np.float32(1.0 / 255.0)


class CropDataset(Dataset):
    """Random crops of image sets for training; item ``i`` is ``(input, target)``, each a
    float32 tensor ``(1, crop, crop)``: input = gray / 255, target = edges / 255 (0 or 1).

    One epoch visits every (set, light) pair and ``synthetic`` darkened copies of every set's
    well-lit image (:func:`~ppf_meam_train.augment.darken`), ``repeats`` times. Crop position,
    flips and darkening of item ``i`` in epoch ``e`` come from ``default_rng([seed, e, i])``, so
    a run is reproducible whatever the worker count and resumes exactly: call
    :meth:`set_epoch` before each epoch.
    """

    def __init__(
        self,
        sets: list[ImageSet],
        *,
        crop: int = 256,
        repeats: int = 1,
        synthetic: int = 2,
        darken_config: DarkenConfig = DarkenConfig(),
        flips: bool = True,
        seed: int = 0,
    ) -> None:
        if not sets:
            raise ValueError("`sets` is empty: no training images")
        if crop < 8 or repeats < 1 or synthetic < 0:
            raise ValueError(f"`crop` must be >= 8, `repeats` >= 1, `synthetic` >= 0; got {crop}, {repeats}, {synthetic}")
        small = [s.name for s in sets if min(s.shape) < crop]
        if small:
            # Edge-replicated padding makes up the rest: streaks the net learns as image.
            logger.warning("%d of %d image sets are smaller than the %d px crop (first: %s): their crops are padded by edge replication;"
                           " a smaller --crop trains on the images alone", len(small), len(sets), crop, small[0])
        self.sets = sets
        self.crop = crop
        self.darken_config = darken_config
        self.flips = flips
        self.seed = seed
        self.epoch = 0
        items: list[tuple[int, str | None]] = []
        for k, s in enumerate(sets):
            items += [(k, light) for light in s.lights]
            items += [(k, None)] * synthetic  # None: darkened copy of the well-lit shot
        if not items:
            raise ValueError("no training crops: the image sets have no shots of the chosen lights and `synthetic` is 0")
        self.items = items * repeats

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __len__(self) -> int:
        return len(self.items)

    def sample(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """Item ``i`` as uint8 arrays ``(gray, edges)`` of shape ``(crop, crop)``."""
        rng = np.random.default_rng([self.seed, self.epoch, i])
        k, light = self.items[i]
        s = self.sets[k]
        img, gt = random_crop((s.reference if light is None else s.shots[light], s.edges), self.crop, rng)
        if light is None:
            img = darken(np.ascontiguousarray(img), rng, self.darken_config)
        if self.flips:
            img, gt = random_flip((img, gt), rng)
        return np.ascontiguousarray(img), np.ascontiguousarray(gt)

    def __getitem__(self, i: int) -> tuple[torch.Tensor, torch.Tensor]:
        img, gt = self.sample(i)
        x = torch.from_numpy(to_input(img))[None]
        y = torch.from_numpy((gt > 0).astype(np.float32))[None]
        return x, y
