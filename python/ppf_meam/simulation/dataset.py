"""Simulated datasets on disk, in a BOP-like layout, and their reader.

::

    DIR/dataset.json                 what made it: part, units (mm), light knobs, seed, count,
                                     bin (its sizes, mm), symmetries_discrete / _continuous
                                     (BOP style: built-in parts', or those given)
    DIR/models/part.ply              the part's mesh (mm)
    DIR/scenes/000000/camera.json    2D camera and 3D sensor: K, dist, size; T_cam_sensor; roi
                                     (the bin's inside: T_sensor_roi, half_extents)
    DIR/scenes/000000/gt.json        per instance: T_sensor_model, T_cam_model (4x4, model ->
                                     frame), visib_sensor, visib_camera (visible fractions)
    DIR/scenes/000000/image_A.png    8-bit gray camera image per light condition
    DIR/scenes/000000/cloud.npy      organized float32 (H, W, 3) cloud, sensor frame, NaN = none
    DIR/scenes/000000/mask_camera.png, mask_sensor.png
                                     uint16 instance masks: 0 = no part, i + 1 = instance i
    DIR/scenes/000000/edges_camera.png
                                     8-bit, 255 = the camera image's geometric edge (outlines,
                                     depth jumps, creases; render.geometric_edges); absent in
                                     datasets of earlier versions

Each scene folder is written to a temporary folder and renamed, so a scene is there whole or
not at all; ``dataset.json`` is written last.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
from collections.abc import Iterable, Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import trimesh

from .._atomic import write_bytes_atomic
from .._records import equal_by_value
from .._validate import InvalidInputError, as_intrinsics, as_matrix, as_path, as_rigid, as_threads, is_number, whole
from ..parts import BUILTIN_SYMMETRIES
from ..estimator import RegionOfInterest, Scene
from ..capture import read_camera_file, read_cloud, read_image
from ..mesh import find_symmetries, load_mesh
from .render import LIGHT_CONDITIONS
from .pile import Bin
from .scene import SimulatedScene, bin_roi

__all__ = ["SceneRecord", "bin_of", "simulate_dataset", "write_scene", "write_dataset_info", "load_scene", "SimDataset", "DATASET_FORMAT"]

logger = logging.getLogger(__name__)

DATASET_FORMAT = "ppf-meam-sim/1"


def _cam_json(c) -> dict:
    return {"K": c.K.tolist(), "dist": c.dist.tolist(), "width": c.width, "height": c.height}


def write_scene(root: str | os.PathLike[str], index: int, scene: SimulatedScene) -> Path:
    """Write one scene under ``root/scenes/{index:06d}`` atomically; returns its folder."""
    root = Path(root)
    final = root / "scenes" / f"{index:06d}"
    tmp = root / "scenes" / f".{index:06d}.tmp-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    try:
        rig = scene.rig
        roi = bin_roi(scene.pile.bin, rig.sensor.T_cam_world)
        cam = {
            "camera": _cam_json(rig.camera), "sensor": _cam_json(rig.sensor), "T_cam_sensor": rig.T_cam_sensor.tolist(), "units": "mm",
            "roi": roi.to_json(),
        }
        (tmp / "camera.json").write_text(json.dumps(cam, indent=1))
        gt = [
            {
                "instance": i,
                "T_sensor_model": scene.T_sensor_model[i].tolist(),
                "T_cam_model": scene.T_cam_model[i].tolist(),
                "visib_sensor": float(scene.visib_sensor[i]),
                "visib_camera": float(scene.visib_camera[i]),
            }
            for i in range(len(scene.T_sensor_model))
        ]
        (tmp / "gt.json").write_text(json.dumps(gt, indent=1))
        for name, img in scene.images.items():
            if not cv2.imwrite(str(tmp / f"image_{name}.png"), img):
                raise OSError(f"could not write image_{name}.png in {tmp}")
        np.save(tmp / "cloud.npy", scene.cloud)
        for name, m in (("mask_camera", scene.mask_camera), ("mask_sensor", scene.mask_sensor)):
            cv2.imwrite(str(tmp / f"{name}.png"), (m + 1).astype(np.uint16))
        if scene.edges_camera is not None and not cv2.imwrite(str(tmp / "edges_camera.png"), np.where(scene.edges_camera, 255, 0).astype(np.uint8)):
            raise OSError(f"could not write edges_camera.png in {tmp}")
        if final.exists():
            shutil.rmtree(final)
        tmp.rename(final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return final


def _symmetry_entry(part_name: str, symmetries: Mapping[str, Any] | None, part: trimesh.Trimesh) -> dict:
    """``symmetries`` (BOP style) as dataset.json holds them, checked, with where they came
    from (``symmetries_source``: the mapping's own, else ``"given"``). None: a built-in
    part's (``"built-in"``), or those :func:`~ppf_meam.mesh.find_symmetries` finds on
    ``part`` (``"found"``): a mesh without them would be scored as if it had none."""
    if symmetries is None:
        if part_name in BUILTIN_SYMMETRIES:
            return {"symmetries_discrete": BUILTIN_SYMMETRIES[part_name], "symmetries_source": "built-in"}
        symmetries = {**find_symmetries(part), "symmetries_source": "found"}
    if not isinstance(symmetries, Mapping) or set(symmetries) - {"symmetries_discrete", "symmetries_continuous", "symmetries_source"}:
        raise InvalidInputError(f"`symmetries` must be a mapping of symmetries_discrete / symmetries_continuous (BOP style), got {symmetries!r:.200}")
    source = symmetries.get("symmetries_source", "given")
    if not isinstance(source, str):
        raise InvalidInputError(f"`symmetries`: symmetries_source must be a string, got {source!r}")
    try:
        out: dict = {"symmetries_discrete": [np.asarray(m, dtype=np.float64).reshape(16).tolist() for m in symmetries.get("symmetries_discrete", [])]}
        cont = [{"axis": np.asarray(c["axis"], dtype=np.float64).reshape(3).tolist(), "offset": np.asarray(c.get("offset", [0, 0, 0]), dtype=np.float64).reshape(3).tolist()} for c in symmetries.get("symmetries_continuous", [])]
    except (ValueError, TypeError, KeyError) as e:
        raise InvalidInputError(f"`symmetries`: each discrete one is 16 numbers (a 4x4 matrix), each continuous one an axis (3) and an offset (3): {e}") from None
    if not np.isfinite([x for m in out["symmetries_discrete"] for x in m] + [x for c in cont for x in c["axis"] + c["offset"]]).all():
        raise InvalidInputError("`symmetries` must be finite numbers")
    if cont:
        out["symmetries_continuous"] = cont
    out["symmetries_source"] = source
    return out


def write_dataset_info(
    root: str | os.PathLike[str], *, part: trimesh.Trimesh, part_name: str, n_scenes: int, seed: int, lights: Iterable[str], n_parts: int, material: str,
    symmetries: Mapping[str, Any] | None = None, bin: Bin | None = None,
) -> None:
    """Write the part mesh and ``dataset.json`` (last, atomically). ``symmetries``: BOP-style
    ``symmetries_discrete`` / ``symmetries_continuous`` (default: a built-in part's); ``bin``:
    the bin's size, for the record (default: the default bin's)."""
    root = Path(root)
    (root / "models").mkdir(parents=True, exist_ok=True)
    part.export(root / "models" / "part.ply")
    info = {
        "format": DATASET_FORMAT,
        "part": part_name,
        "units": "mm",
        "scenes": n_scenes,
        "parts_per_scene": n_parts,
        "seed": seed,
        "material": material,
        "lights": {k: list(LIGHT_CONDITIONS[k]) for k in lights},
        "bin": asdict(bin or Bin()),
        # BOP-style symmetries, so evaluation knows them.
        **_symmetry_entry(part_name, symmetries, part),
    }
    write_bytes_atomic(root / "dataset.json", json.dumps(info, indent=1).encode())


@equal_by_value
@dataclass(frozen=True)
class SceneRecord:
    """One scene read back. Images by light condition; poses model -> sensor / camera."""

    images: dict[str, np.ndarray] = field(repr=False)
    cloud: np.ndarray = field(repr=False)
    camera_K: np.ndarray = field(repr=False)
    camera_dist: np.ndarray = field(repr=False)
    sensor_K: np.ndarray = field(repr=False)
    T_cam_sensor: np.ndarray = field(repr=False)
    T_sensor_model: np.ndarray = field(repr=False)
    T_cam_model: np.ndarray = field(repr=False)
    visib_sensor: np.ndarray = field(repr=False)
    visib_camera: np.ndarray = field(repr=False)
    mask_camera: np.ndarray = field(repr=False)
    mask_sensor: np.ndarray = field(repr=False)
    path: Path
    roi: RegionOfInterest | None = None
    edges_camera: np.ndarray | None = field(default=None, repr=False)

    def scene(self, light: str) -> Scene:
        """The estimator's input for this scene under ``light``: its image, cloud, camera and
        region of interest (mm)."""
        if light not in self.images:
            raise InvalidInputError(f"`light`: scene {self.path} has no image for {light!r} (it has {sorted(self.images)})")
        return Scene(self.images[light], self.cloud, self.camera_K, self.camera_dist, self.T_cam_sensor, units="mm", roi=self.roi)


def _gt_entries(f: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """gt.json's poses (model -> sensor, model -> camera) and visible fractions, each checked:
    InvalidInputError naming the file, the instance and the entry."""
    file = f / "gt.json"
    try:
        gt = json.loads(file.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError, RecursionError) as e:
        raise InvalidInputError(f"`folder`: damaged scene metadata in {file}: {e}") from None
    if not isinstance(gt, list) or not all(isinstance(g, dict) for g in gt):
        raise InvalidInputError(f"`folder`: {file} must be a list of instances (objects), got {gt!r:.200}")

    def poses(key: str) -> np.ndarray:
        out = np.zeros((len(gt), 4, 4))
        for i, g in enumerate(gt):
            if key not in g:
                raise InvalidInputError(f"`folder`: {file}: instance {i} has no {key} (a 4 x 4 pose)")
            try:
                out[i] = as_rigid(g[key], key)
            except InvalidInputError as e:
                raise InvalidInputError(f"`folder`: {file}: instance {i}: {e}") from None
        return out

    def visible(key: str) -> np.ndarray:
        v = [g.get(key) for g in gt]
        if not all(is_number(x) and 0 <= x <= 1 for x in v):
            raise InvalidInputError(f"`folder`: {file}: every instance needs {key}, a visible fraction in [0, 1], got {v!r:.200}")
        return np.array(v, dtype=np.float64)

    return poses("T_sensor_model"), poses("T_cam_model"), visible("visib_sensor"), visible("visib_camera")


def _image_size(cam: dict, name: str, file: Path) -> tuple[int, int]:
    """(height, width) of camera.json's ``name`` entry (the camera or the sensor)."""
    c = cam.get(name)
    w, h = (c.get("width"), c.get("height")) if isinstance(c, dict) else (None, None)
    if not (isinstance(w, int) and isinstance(h, int) and not isinstance(w, bool) and not isinstance(h, bool) and w > 0 and h > 0):
        raise InvalidInputError(f'`folder`: {file} needs "{name}" with a positive whole "width" and "height", got {c!r:.200}')
    return h, w


def load_scene(folder: str | os.PathLike[str]) -> SceneRecord:
    """Read a scene folder written by :func:`write_scene`; its files are checked against each
    other (sizes, instance counts), so a damaged or mixed-up scene is refused, not scored."""
    f = as_path(folder, "folder")
    if not (f / "gt.json").is_file() or not (f / "camera.json").is_file():
        raise FileNotFoundError(f"`folder`: {f} is not a simulated scene (no gt.json / camera.json)")
    cam = read_camera_file(f / "camera.json")
    camera_size, sensor_size = _image_size(cam.raw, "camera", f / "camera.json"), _image_size(cam.raw, "sensor", f / "camera.json")
    try:
        sensor_K = as_intrinsics(as_matrix(cam.raw["sensor"].get("K"), '"sensor.K"', (3, 3)), '"sensor.K"')
    except InvalidInputError as e:
        raise InvalidInputError(f"`folder`: {f / 'camera.json'}: {e}") from None
    T_sensor_model, T_cam_model, visib_sensor, visib_camera = _gt_entries(f)
    images = {p.stem.split("_", 1)[1]: read_image(p) for p in sorted(f.glob("image_*.png"))}
    masks = {}
    for name, size in (("mask_camera", camera_size), ("mask_sensor", sensor_size)):
        m = cv2.imread(str(f / f"{name}.png"), cv2.IMREAD_UNCHANGED)
        if m is None:
            raise InvalidInputError(f"`folder`: missing or damaged {name}.png in {f}")
        if m.shape != size or m.dtype != np.uint16:
            raise InvalidInputError(f"`folder`: {f / name}.png must be a {size[1]} x {size[0]} 16-bit one-channel mask (camera.json's size), got shape {m.shape} {m.dtype}")
        masks[name] = m.astype(np.int32) - 1
        if masks[name].max() >= len(T_sensor_model):
            raise InvalidInputError(f"`folder`: {f / name}.png marks instance {masks[name].max()}, gt.json has {len(T_sensor_model)}")
    for light, img in images.items():
        if img.shape[:2] != camera_size:
            raise InvalidInputError(f"`folder`: {f}/image_{light}.png is {img.shape[1]} x {img.shape[0]}, camera.json's camera {camera_size[1]} x {camera_size[0]}")
    cloud = read_cloud(f / "cloud.npy")
    if cloud.shape[:2] != sensor_size:
        raise InvalidInputError(f"`folder`: {f}/cloud.npy is {cloud.shape[1]} x {cloud.shape[0]}, camera.json's sensor {sensor_size[1]} x {sensor_size[0]}")
    edges = None
    if (f / "edges_camera.png").is_file():
        edge_image = cv2.imread(str(f / "edges_camera.png"), cv2.IMREAD_UNCHANGED)
        if edge_image is None or edge_image.shape != camera_size:
            raise InvalidInputError(f"`folder`: damaged edges_camera.png in {f} (a one-channel image of camera.json's size expected)")
        edges = edge_image > 0
    return SceneRecord(
        images=images,
        cloud=cloud,
        camera_K=cam.K,
        camera_dist=cam.dist,
        sensor_K=sensor_K,
        T_cam_sensor=cam.T_cam_sensor,
        T_sensor_model=T_sensor_model,
        T_cam_model=T_cam_model,
        visib_sensor=visib_sensor,
        visib_camera=visib_camera,
        mask_camera=masks["mask_camera"],
        mask_sensor=masks["mask_sensor"],
        path=f,
        roi=cam.roi,
        edges_camera=edges,
    )


def _scene_folders(root: Path) -> list[Path]:
    """``root``'s scene folders in index order: those named by their index (write_scene's);
    others (a temporary one, a stray copy) are not scenes."""
    folders = root / "scenes"
    return sorted(p for p in folders.iterdir() if p.is_dir() and len(p.name) == 6 and p.name.isdigit()) if folders.is_dir() else []


def bin_of(info: Mapping[str, Any]) -> Bin:
    """The bin a dataset's parts were dropped into, from its ``dataset.json`` contents (the
    default bin for datasets from before the bin was recorded, which were all made in it)."""
    if "bin" not in info:
        return Bin()
    try:
        return Bin(**info["bin"])
    except (TypeError, InvalidInputError) as e:
        raise InvalidInputError(f"dataset.json: a damaged `bin` entry ({info['bin']!r:.200}): {e}") from None


class SimDataset:
    """A simulated dataset folder: ``len(ds)`` scenes, ``ds[i]`` a :class:`SceneRecord`,
    ``ds.info`` the ``dataset.json`` contents, ``ds.bin`` its :class:`Bin`, ``ds.part_mesh()``
    the part."""

    def __init__(self, root: str | os.PathLike[str]) -> None:
        self.root = Path(root)
        info = self.root / "dataset.json"
        if not info.is_file():
            raise FileNotFoundError(f"`root`: no dataset.json in {self.root} (not a simulated dataset, or still being written)")
        try:
            self.info = json.loads(info.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError, RecursionError) as e:
            raise InvalidInputError(f"`root`: {info} is damaged (not valid JSON: {e})") from None
        if not isinstance(self.info, dict) or self.info.get("format") != DATASET_FORMAT:
            got = self.info.get("format") if isinstance(self.info, dict) else f"a JSON {type(self.info).__name__}"
            raise InvalidInputError(f"`root`: {self.root} holds format {got!r}, expected {DATASET_FORMAT!r}")
        lights, count = self.info.get("lights"), self.info.get("scenes")
        if not isinstance(lights, dict) or not lights or set(lights) - set(LIGHT_CONDITIONS):
            raise InvalidInputError(f"`root`: {info} must name its light conditions (\"lights\", a non-empty mapping of {sorted(LIGHT_CONDITIONS)}), got {lights!r:.200}")
        self._scenes = _scene_folders(self.root)
        if [p.name for p in self._scenes] != [f"{i:06d}" for i in range(count if isinstance(count, int) else -1)]:
            raise InvalidInputError(f"`root`: {info} lists {count!r} scenes, {self.root / 'scenes'} holds {len(self._scenes)} scene folders"
                                    f" ({', '.join(p.name for p in self._scenes[:5])}{', ...' if len(self._scenes) > 5 else ''}): damaged, or mixed with another dataset")

    @property
    def bin(self) -> Bin:
        return bin_of(self.info)

    def __len__(self) -> int:
        return len(self._scenes)

    def __getitem__(self, i: int) -> SceneRecord:
        return load_scene(self._scenes[i])

    def part_mesh(self) -> trimesh.Trimesh:
        return load_mesh(self.root / "models" / "part.ply")


def simulate_dataset(
    part: trimesh.Trimesh,
    out: str | os.PathLike[str],
    *,
    part_name: str,
    scenes: int,
    parts_per_scene: int = 12,
    lights: tuple[str, ...] = ("A", "B", "C", "D"),
    seed: int = 0,
    material: str = "resin",
    num_threads: int | None = None,
    progress: bool | None = None,
    symmetries: Mapping[str, Any] | None = None,
    bin: Bin | None = None,
) -> SimDataset:
    """Simulate ``scenes`` bins of ``part`` (mm) into ``out``; deterministic for a seed
    whatever the thread count (scene i draws from ``default_rng([seed, i])``). ``progress``:
    a progress bar on stderr (None = only when stderr is a terminal). ``symmetries``: the
    part's, BOP style, for the evaluation (default: a built-in part's, or those
    :func:`ppf_meam.mesh.find_symmetries` finds on ``part``; see
    :func:`ppf_meam.mesh.part_symmetries` for a BOP models folder's). ``bin``: the bin the
    parts are dropped into (default :class:`~ppf_meam.simulation.pile.Bin`'s 400 x 300 mm;
    a larger one for long parts, up to what the sensor and the camera see whole).
    ``num_threads``: None for all cores (0 too, as :func:`simulate_scene`)."""
    from tqdm import tqdm

    from .scene import check_bin_in_view, default_rig, light_names, simulate_scene

    num_threads = as_threads(num_threads, zero_is_all=True)
    scenes = whole(scenes, "scenes", 1, 10**6)
    lights = light_names(lights)  # before the folder is made
    if not isinstance(part_name, str) or not part_name.strip():
        raise InvalidInputError(f"`part_name` must be the part's name (a non-empty string), got {part_name!r}")
    seed = whole(seed, "seed", 0, 2**63 - 1)  # numpy's generators take no negative seed
    if bin is not None and not isinstance(bin, Bin):
        raise InvalidInputError(f"`bin` must be a Bin or None, got {type(bin).__name__}")
    bin = bin or Bin()
    root = Path(out)
    symmetries = _symmetry_entry(part_name, symmetries, part)  # checked (or found) before the first scene
    rig = default_rig()
    check_bin_in_view(bin, rig)
    root.mkdir(parents=True, exist_ok=True)
    # A dataset there is replaced: unreadable while the scenes are written (its dataset.json
    # goes first, the new one comes last), and none of its scenes left beyond the new count.
    (root / "dataset.json").unlink(missing_ok=True)
    for i in tqdm(range(scenes), desc="simulating", unit="scene", disable=None if progress is None else not progress):
        sc = simulate_scene(part, parts_per_scene, rng=np.random.default_rng([seed, i]), lights=lights, material=material, rig=rig, bin=bin, num_threads=num_threads)
        write_scene(root, i, sc)
    for old in _scene_folders(root)[scenes:]:
        shutil.rmtree(old)
    write_dataset_info(
        root, part=part, part_name=part_name, n_scenes=scenes, seed=seed, lights=lights, n_parts=parts_per_scene, material=material, symmetries=symmetries, bin=bin
    )
    return SimDataset(root)
