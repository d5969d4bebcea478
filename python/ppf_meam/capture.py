"""A captured scene from files: a camera file, an image and an organized cloud -> :class:`Scene`.

The camera file (JSON) holds what relates the image to the cloud; the simulator writes the
same file with every scene (``camera.json``, with its 3D sensor's intrinsics beside)::

    {
      "camera": {"K": [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], "dist": [k1, k2, p1, p2, k3]},
      "T_cam_sensor": [[...4 x 4...]],   # sensor -> camera; left out: identity (registered cloud)
      "units": "mm",                     # the cloud's unit; left out: mm
      "roi": {"T_sensor_roi": [[...4 x 4...]], "half_extents": [hx, hy, hz]}   # optional
    }

``dist`` may be left out (no distortion). The image is any file OpenCV reads (8-bit gray or
colour); the cloud a NumPy ``.npy`` file of shape (H, W, 3), sensor frame, NaN for no data.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field

import cv2
import numpy as np

from ._validate import InvalidInputError, as_path, as_rigid
from .estimator import RegionOfInterest, Scene

__all__ = ["CameraFile", "read_camera_file", "read_image", "read_cloud", "load_capture"]


@dataclass(frozen=True)
class CameraFile:
    """A camera file's contents: ``K``, ``dist``, ``T_cam_sensor``, ``units``, ``roi`` (or
    None), and ``raw``, the whole JSON object (a simulated scene's also holds its sensor's)."""

    K: np.ndarray = field(repr=False)
    dist: np.ndarray = field(repr=False)
    T_cam_sensor: np.ndarray = field(repr=False)
    units: str
    roi: RegionOfInterest | None
    raw: dict = field(repr=False)


def read_camera_file(path: str | os.PathLike[str]) -> CameraFile:
    """Read a camera file (see the module's docstring); a missing, damaged or incomplete
    one raises :class:`~ppf_meam.InvalidInputError` naming the file and the entry."""
    p = as_path(path, "camera")
    try:
        raw = json.loads(p.read_text())
    except OSError as e:
        raise InvalidInputError(f"camera file {p}: cannot be read ({e.strerror or e})") from None
    except (json.JSONDecodeError, UnicodeDecodeError, RecursionError) as e:
        raise InvalidInputError(f"camera file {p}: not valid JSON ({type(e).__name__}: {e})") from None

    def describe(x) -> str:
        return f"keys {sorted(x)}" if isinstance(x, dict) else f"a JSON {type(x).__name__}"

    if not isinstance(raw, dict) or not isinstance(raw.get("camera"), dict) or "K" not in raw["camera"]:
        raise InvalidInputError(f'camera file {p}: needs a "camera" object with "K" (3 x 3 intrinsics), got {describe(raw)}')

    def matrix(value, name: str, shape: tuple[int, ...]) -> np.ndarray:
        try:
            a = np.array(value, dtype=np.float64)
        except (TypeError, ValueError):
            a = None
        if a is None or a.size != int(np.prod(shape)) or not np.isfinite(a).all():
            raise InvalidInputError(f"camera file {p}: {name} must be {' x '.join(map(str, shape))} finite numbers, got {value!r:.200}")
        return a.reshape(shape)

    cam = raw["camera"]
    units = raw.get("units", "mm")
    if not isinstance(units, str):
        raise InvalidInputError(f'camera file {p}: "units" must be a unit name such as "mm", got {units!r}')
    roi = None
    if raw.get("roi") is not None:
        r = raw["roi"]
        if not isinstance(r, dict) or not {"T_sensor_roi", "half_extents"} <= set(r):
            raise InvalidInputError(f'camera file {p}: "roi" needs "T_sensor_roi" (4 x 4) and "half_extents" (3), got {r!r:.200}')
        try:
            roi = RegionOfInterest(matrix(r["T_sensor_roi"], '"roi.T_sensor_roi"', (4, 4)), matrix(r["half_extents"], '"roi.half_extents"', (3,)))
        except InvalidInputError as e:
            raise InvalidInputError(f"camera file {p}: roi: {e}") from None
    T_given = matrix(raw.get("T_cam_sensor", np.eye(4).tolist()), '"T_cam_sensor"', (4, 4))
    try:
        T_cam_sensor = as_rigid(T_given, "T_cam_sensor")
    except InvalidInputError as e:
        raise InvalidInputError(f"camera file {p}: {e}") from None
    return CameraFile(
        K=matrix(cam["K"], '"camera.K"', (3, 3)),
        dist=matrix(cam.get("dist", [0.0] * 5), '"camera.dist"', (5,)),
        T_cam_sensor=T_cam_sensor,
        units=units,
        roi=roi,
        raw=raw,
    )


def read_image(path: str | os.PathLike[str]) -> np.ndarray:
    """An image file as OpenCV reads it, unchanged (gray stays gray), less an alpha channel
    (a PNG saved with one: the picture is the colour)."""
    img = cv2.imread(str(as_path(path, "image")), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise InvalidInputError(f"image {path}: missing, or not an image OpenCV can read")
    if img.ndim == 3 and img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2BGR)
    return img


def read_cloud(path: str | os.PathLike[str]) -> np.ndarray:
    """An organized cloud from a ``.npy`` file (no pickled objects)."""
    try:
        cloud = np.load(as_path(path, "cloud"), allow_pickle=False)
    except OSError as e:
        raise InvalidInputError(f"cloud {path}: cannot be read ({e.strerror or e})") from None
    except EOFError:
        raise InvalidInputError(f"cloud {path}: empty, not a NumPy .npy array") from None
    except ValueError as e:
        raise InvalidInputError(f"cloud {path}: not a NumPy .npy array ({e})") from None
    if not isinstance(cloud, np.ndarray):
        raise InvalidInputError(f"cloud {path}: a .npz archive; give the (H, W, 3) array as a .npy file")
    return cloud


def load_capture(image: str | os.PathLike[str], cloud: str | os.PathLike[str], camera: str | os.PathLike[str]) -> Scene:
    """The :class:`Scene` of an image file, a cloud file and a camera file (see the module's
    docstring); every check of :class:`Scene` applies."""
    cam = read_camera_file(camera)
    return Scene(read_image(image), read_cloud(cloud), cam.K, cam.dist, cam.T_cam_sensor, units=cam.units, roi=cam.roi)
