"""Pose errors, with the object's symmetries taken into account (BOP conventions)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

__all__ = ["pose_error", "symmetry_transforms", "symmetric_pose_error"]


def pose_error(estimate: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    """(geodesic rotation error in degrees, translation error) between two 4x4 poses."""
    dR = estimate[:3, :3].T @ truth[:3, :3]
    # Through the quaternion: precise near 0, unlike arccos of the trace.
    angle = np.degrees(Rotation.from_matrix(dR).magnitude())
    return float(angle), float(np.linalg.norm(estimate[:3, 3] - truth[:3, 3]))


def symmetry_transforms(info: Mapping[str, Any], *, continuous_steps: int = 360) -> np.ndarray:
    """Model-frame symmetry transforms (S, 4, 4) of a BOP ``models_info`` entry, identity first.

    Discrete symmetries are taken as given; each continuous one (axis through offset) is
    sampled every 360 / ``continuous_steps`` degrees, combined with the discrete ones.
    """
    discrete = [np.eye(4)] + [np.asarray(m, dtype=np.float64).reshape(4, 4) for m in info.get("symmetries_discrete", [])]
    cont: list[np.ndarray] = [np.eye(4)]
    for sym in info.get("symmetries_continuous", []):
        axis = np.asarray(sym["axis"], dtype=np.float64)
        offset = np.asarray(sym.get("offset", [0.0, 0.0, 0.0]), dtype=np.float64)
        for k in range(1, continuous_steps):
            R = Rotation.from_rotvec(axis / np.linalg.norm(axis) * (2 * np.pi * k / continuous_steps)).as_matrix()
            T = np.eye(4)
            T[:3, :3] = R
            T[:3, 3] = offset - R @ offset
            cont.append(T)
    return np.stack([c @ d for c in cont for d in discrete])


def symmetric_pose_error(estimate: np.ndarray, truth: np.ndarray, symmetries: Sequence[np.ndarray] | np.ndarray) -> tuple[float, float]:
    """Smallest (rotation deg, translation) error over ``truth @ S`` for the symmetries S.

    The pair with the smallest rotation error is returned (translations of symmetric poses
    differ only when a symmetry's axis is off the model origin).
    """
    best = (np.inf, np.inf)
    for S in symmetries:
        e = pose_error(estimate, truth @ S)
        if e[0] < best[0]:
            best = e
    return best
