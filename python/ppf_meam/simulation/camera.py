"""Pinhole cameras with OpenCV distortion: pixel rays and projection.

Camera frame as in OpenCV: x right, y down, z forward. ``T_world_cam`` maps camera coordinates
to world coordinates. Lengths in millimetres.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import cv2
import numpy as np

from .._records import equal_by_value
from .._validate import InvalidInputError

__all__ = ["Camera", "look_at"]


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray = np.array([0.0, -1.0, 0.0])) -> np.ndarray:
    """T_world_cam of a camera at ``eye`` whose optical axis (+z) points at ``target``, with
    ``up`` (world) appearing as up in the image (the camera's y axis points down)."""
    z = np.asarray(target, float) - np.asarray(eye, float)
    z /= np.linalg.norm(z)
    y = -np.asarray(up, float)
    y = y - z * (y @ z)
    if np.linalg.norm(y) < 1e-9:
        raise InvalidInputError("`up` must not be parallel to the viewing direction")
    y /= np.linalg.norm(y)
    x = np.cross(y, z)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, eye
    return T


@equal_by_value
@dataclass(frozen=True)
class Camera:
    """Intrinsics ``K`` (3x3), distortion (k1, k2, p1, p2, k3), image size, and pose.

    Attributes
    ----------
    K : (3, 3) float64
    dist : (5,) float64
    width, height : int
        Pixels.
    T_world_cam : (4, 4) float64
        Camera -> world.
    """

    K: np.ndarray = field(repr=False)
    dist: np.ndarray = field(repr=False)
    width: int
    height: int
    T_world_cam: np.ndarray = field(repr=False)

    def __post_init__(self) -> None:
        K = np.asarray(self.K, dtype=np.float64)
        if K.shape != (3, 3) or K[0, 0] <= 0 or K[1, 1] <= 0 or K[2, 2] != 1:
            raise InvalidInputError(f"`K` must be a calibrated 3x3 intrinsic matrix (fx, fy > 0, K[2,2] = 1), got {K.tolist()}")
        d = np.asarray(self.dist, dtype=np.float64).ravel()
        if d.shape != (5,):
            raise InvalidInputError(f"`dist` must hold 5 coefficients (k1, k2, p1, p2, k3), got {d.shape}")
        if self.width < 1 or self.height < 1:
            raise InvalidInputError(f"image size must be positive, got {self.width} x {self.height}")
        T = np.asarray(self.T_world_cam, dtype=np.float64)
        if T.shape != (4, 4) or not np.allclose(T[:3, :3].T @ T[:3, :3], np.eye(3), atol=1e-6):
            raise InvalidInputError("`T_world_cam` must be a 4x4 rigid transform")
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "dist", d)
        object.__setattr__(self, "T_world_cam", T)

    @property
    def T_cam_world(self) -> np.ndarray:
        return np.linalg.inv(self.T_world_cam)

    def scaled(self, factor: float) -> Camera:
        """The same camera with the image scaled by ``factor`` (intrinsics follow)."""
        K = self.K.copy()
        K[:2] *= factor
        K[:2, 2] = (self.K[:2, 2] + 0.5) * factor - 0.5
        return Camera(K, self.dist, int(round(self.width * factor)), int(round(self.height * factor)), self.T_world_cam)

    @cached_property
    def _pixel_directions(self) -> np.ndarray:
        u, v = np.meshgrid(np.arange(self.width, dtype=np.float64), np.arange(self.height, dtype=np.float64))
        uv = np.stack([u.ravel(), v.ravel()], axis=1).reshape(-1, 1, 2)
        xy = cv2.undistortPoints(uv, self.K, self.dist, criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 20, 1e-9)).reshape(-1, 2)
        d = np.concatenate([xy, np.ones((xy.shape[0], 1))], axis=1)
        d = d / np.linalg.norm(d, axis=1, keepdims=True)
        d = d.reshape(self.height, self.width, 3)
        d.setflags(write=False)
        return d

    def pixel_directions(self) -> np.ndarray:
        """(H, W, 3) unit ray directions in the camera frame through each pixel centre,
        distortion removed (computed once per camera, read-only)."""
        return self._pixel_directions

    @cached_property
    def _rays_world(self) -> tuple[np.ndarray, np.ndarray]:
        # einsum, not @: numpy's BLAS would start its own threads beside the caller's pool.
        d = np.einsum("nj,ij->ni", self.pixel_directions().reshape(-1, 3), self.T_world_cam[:3, :3])
        o = np.broadcast_to(self.T_world_cam[:3, 3], d.shape)
        o, d = np.ascontiguousarray(o, dtype=np.float32), np.ascontiguousarray(d, dtype=np.float32)
        o.setflags(write=False)
        d.setflags(write=False)
        return o, d

    def rays_world(self) -> tuple[np.ndarray, np.ndarray]:
        """(origins (N, 3), directions (N, 3)) float32 of all pixel rays in the world frame,
        row-major (computed once per camera, read-only)."""
        return self._rays_world

    def project(self, points_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixel coordinates (N, 2) (with distortion) and depths z (N,) of world points."""
        T = self.T_cam_world
        pc = np.asarray(points_world, dtype=np.float64) @ T[:3, :3].T + T[:3, 3]
        rvec, _ = cv2.Rodrigues(np.eye(3))
        uv, _ = cv2.projectPoints(pc.reshape(-1, 1, 3), rvec, np.zeros(3), self.K, self.dist)
        return uv.reshape(-1, 2), pc[:, 2]
