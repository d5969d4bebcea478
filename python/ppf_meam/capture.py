"""A captured scene from files: a camera file, an image and an organized cloud -> :class:`Scene`.

The camera file (JSON) holds what relates the image to the cloud; the simulator writes the
same file with every scene (``camera.json``, with its 3D sensor's intrinsics beside)::

    {
      "camera": {"K": [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], "dist": [k1, k2, p1, p2, k3],
                 "width": W, "height": H},   # the image's size, optional (checked when given)
      "T_cam_sensor": [[...4 x 4...]],   # sensor -> camera; left out: identity (registered cloud)
      "units": "mm",                     # the cloud's unit (mm, cm, m, um or in); left out: mm
      "roi": {"T_sensor_roi": [[...4 x 4...]], "half_extents": [hx, hy, hz]}   # optional
    }

``dist`` may be left out (no distortion). The image is any file OpenCV reads (8-bit gray or
colour; a 16-bit one is refused: scale it to 8 bits by the sensor's depth); the cloud a NumPy
``.npy`` file of shape (H, W, 3), sensor frame, NaN for no data.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field

import cv2
import numpy as np

from ._records import equal_by_value
from ._validate import InvalidInputError, as_input_file, as_intrinsics, as_rigid, length_unit
from .estimator import RegionOfInterest, Scene

__all__ = ["CameraFile", "read_camera_file", "read_image", "read_cloud", "load_capture"]


@equal_by_value
@dataclass(frozen=True)
class CameraFile:
    """A camera file's contents: ``K``, ``dist``, ``T_cam_sensor``, ``units``, ``roi`` (or
    None), ``size`` (the image's (height, width) where the file gives it, else None) and
    ``raw``, the whole JSON object (a simulated scene's also holds its sensor's)."""

    K: np.ndarray = field(repr=False)
    dist: np.ndarray = field(repr=False)
    T_cam_sensor: np.ndarray = field(repr=False)
    units: str
    roi: RegionOfInterest | None
    raw: dict = field(repr=False)
    size: tuple[int, int] | None = None


def read_camera_file(path: str | os.PathLike[str]) -> CameraFile:
    """Read a camera file (see the module's docstring); a missing, damaged or incomplete
    one raises :class:`~ppf_meam.InvalidInputError` naming the file and the entry."""
    p = as_input_file(path, "camera")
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
        except (TypeError, ValueError, OverflowError):  # OverflowError: an integer of hundreds of digits
            a = None
        if a is None or a.size != int(np.prod(shape)) or not np.isfinite(a).all():
            raise InvalidInputError(f"camera file {p}: {name} must be {' x '.join(map(str, shape))} finite numbers, got {value!r:.200}")
        return a.reshape(shape)

    cam = raw["camera"]
    try:
        units = length_unit(raw.get("units", "mm"), '"units" (the cloud\'s length unit)')
    except InvalidInputError as e:
        raise InvalidInputError(f"camera file {p}: {e}") from None
    size = None
    if cam.get("width") is not None or cam.get("height") is not None:
        w, h = cam.get("width"), cam.get("height")

        def pixels(x) -> int | None:  # 1280, 1280.0 or "1280", as other writers put it
            try:
                n = float(x)
            except (TypeError, ValueError, OverflowError):
                return None
            return int(n) if not isinstance(x, bool) and n.is_integer() and n > 0 else None

        width, height = pixels(w), pixels(h)
        if width is None or height is None:
            raise InvalidInputError(f'camera file {p}: "camera.width" and "camera.height" must both be positive whole numbers (pixels), got {w!r} and {h!r}')
        size = (height, width)
    roi = None
    if raw.get("roi") is not None:
        r = raw["roi"]
        if not isinstance(r, dict) or not {"T_sensor_roi", "half_extents"} <= set(r):
            raise InvalidInputError(f'camera file {p}: "roi" needs "T_sensor_roi" (4 x 4) and "half_extents" (3), got {r!r:.200}')
        T_roi, half = matrix(r["T_sensor_roi"], '"roi.T_sensor_roi"', (4, 4)), matrix(r["half_extents"], '"roi.half_extents"', (3,))
        try:
            roi = RegionOfInterest(T_roi, half)
        except InvalidInputError as e:
            raise InvalidInputError(f"camera file {p}: roi: {e}") from None
    T_given = matrix(raw.get("T_cam_sensor", np.eye(4).tolist()), '"T_cam_sensor"', (4, 4))
    K_given = matrix(cam["K"], '"camera.K"', (3, 3))
    try:
        T_cam_sensor = as_rigid(T_given, "T_cam_sensor")
        K = as_intrinsics(K_given, '"camera.K"')
    except InvalidInputError as e:
        raise InvalidInputError(f"camera file {p}: {e}") from None
    return CameraFile(
        K=K,
        dist=matrix(cam.get("dist", [0.0] * 5), '"camera.dist"', (5,)),
        T_cam_sensor=T_cam_sensor,
        units=units,
        roi=roi,
        raw=raw,
        size=size,
    )


def read_image(path: str | os.PathLike[str]) -> np.ndarray:
    """An image file as OpenCV reads it, unchanged (gray stays gray), less an alpha channel
    (a PNG saved with one: the picture is the colour)."""
    try:
        data = as_input_file(path, "image").read_bytes()
    except OSError as e:
        raise InvalidInputError(f"image {path}: cannot be read ({e.strerror or e})") from None
    # OpenCV decodes a JPEG cut short (a file read while the camera still writes it) with its
    # missing rows grey, and libjpeg only prints a warning: its end-of-image marker must follow
    # its first scan (entropy-coded data never holds one). A PNG cut short fails to decode.
    scan = data.find(b"\xff\xda")
    if data.startswith(b"\xff\xd8") and (scan < 0 or data.find(b"\xff\xd9", scan) < 0):
        raise InvalidInputError(f"image {path}: a JPEG cut short (no end-of-image marker after its image data); was it read while being written?")
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED) if data else None
    if img is None:
        raise InvalidInputError(f"image {path}: not an image OpenCV can read")
    if img.dtype.kind in "iu" and img.dtype != np.uint8:
        raise InvalidInputError(f"image {path}: {img.dtype} pixels; give an 8-bit image (a 16-bit camera's scaled down by its bit depth, "
                                f"e.g. (image >> 4).astype(np.uint8) for 12-bit data)")
    if img.ndim == 3 and img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2BGR)
    return img


def read_cloud(path: str | os.PathLike[str]) -> np.ndarray:
    """An organized cloud from a ``.npy`` file (no pickled objects)."""
    p = as_input_file(path, "cloud")
    try:
        with open(p, "rb") as f:
            head = f.read(6)
    except OSError as e:
        raise InvalidInputError(f"cloud {path}: cannot be read ({e.strerror or e})") from None
    if head and not head.startswith((b"\x93NUMPY", b"PK")):  # a .npy's magic; a .npz (a zip) is named below
        kind = "a PLY file" if head.startswith(b"ply") else "a PCD file" if head.startswith((b"# .PC", b"VERSIO")) else "not a NumPy .npy file"
        raise InvalidInputError(f"cloud {path}: {kind}; give the organized (H, W, 3) cloud as a .npy file (numpy.save)")
    try:
        cloud = np.load(p, allow_pickle=False)
    except OSError as e:
        raise InvalidInputError(f"cloud {path}: cannot be read ({e.strerror or e})") from None
    except EOFError:
        raise InvalidInputError(f"cloud {path}: empty, not a NumPy .npy array") from None
    except ValueError as e:
        raise InvalidInputError(f"cloud {path}: not a NumPy .npy array ({e})") from None
    except MemoryError as e:  # a damaged header that declares an array larger than memory
        raise InvalidInputError(f"cloud {path}: its header declares an array too large to load ({e}); is the file damaged?") from None
    if not isinstance(cloud, np.ndarray):
        raise InvalidInputError(f"cloud {path}: a .npz archive; give the (H, W, 3) array as a .npy file")
    return cloud


def load_capture(image: str | os.PathLike[str], cloud: str | os.PathLike[str], camera: str | os.PathLike[str]) -> Scene:
    """The :class:`Scene` of an image file, a cloud file and a camera file (see the module's
    docstring); every check of :class:`Scene` applies."""
    cam = read_camera_file(camera)
    img = read_image(image)
    if cam.size is not None and img.shape[:2] != cam.size:
        raise InvalidInputError(f"image {image} is {img.shape[1]} x {img.shape[0]} px, the camera file {camera} says {cam.size[1]} x {cam.size[0]}: "
                                f"K is for that size (a scaled or cropped image needs its own K)")
    return Scene(img, read_cloud(cloud), cam.K, cam.dist, cam.T_cam_sensor, units=cam.units, roi=cam.roi)
