"""Synthetic scenes made of a model's own points: instances under random poses with noise,
occlusion and clutter. For demos, tests and benchmarks of the matching engine (the bin
simulator with rendering is a separate module)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from ._records import equal_by_value
from ._validate import InvalidInputError, as_directions, as_generator, as_points, fraction, in_range, is_number, positive, whole

__all__ = ["SyntheticScene", "random_pose", "make_oriented_scene"]


@equal_by_value
@dataclass(frozen=True)
class SyntheticScene:
    """Scene points with directions, and the ground-truth model -> scene pose per instance."""

    points: np.ndarray = field(repr=False)
    directions: np.ndarray = field(repr=False)
    poses: np.ndarray = field(repr=False)
    n_points: int = 0


def random_pose(rng: np.random.Generator, translation: np.ndarray) -> np.ndarray:
    """A uniformly random rotation with the given translation, as a 4x4 float64."""
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=rng).as_matrix()
    T[:3, 3] = translation
    return T


def make_oriented_scene(
    points: np.ndarray,
    directions: np.ndarray,
    *,
    diameter: float,
    rng: np.random.Generator,
    n_instances: int = 3,
    occlusion: float = 0.5,
    noise: float = 0.002,
    direction_noise_deg: float = 2.0,
    clutter_segments: int = 30,
    spacing: float | None = None,
    kind: str = "boundary",
    occluders: int = 1,
) -> SyntheticScene:
    """Place ``n_instances`` copies of the points under random poses, side by side 1.3 D apart.

    Each copy loses the share ``occlusion`` of its points: with ``occluders=1`` those beyond a
    random plane through its centre (one large occluder), otherwise those nearest to
    ``occluders`` random occluder centres (several smaller ones, as in a pile). It then gets Gaussian position noise ``noise * D`` and direction noise; clutter is added
    as random straight segments (boundary kind: points along them with their direction;
    surface kind: small random planar patches) sampled at ``spacing`` (default D / 50).
    """
    as_directions(directions, "directions", len(as_points(points, "points")))  # checked; used as given (float64 stays float64)
    pts = np.asarray(points, dtype=np.float64)
    dirs = np.asarray(directions, dtype=np.float64)
    as_generator(rng)
    diameter = positive(diameter, "diameter")
    whole(n_instances, "n_instances", 1, 1000)
    whole(occluders, "occluders", 0, len(pts))
    whole(clutter_segments, "clutter_segments", 0, 100_000)
    occlusion = fraction(occlusion, "occlusion", allow_zero=True)
    if occlusion >= 1:
        raise InvalidInputError(f"`occlusion` must be below 1 (the share of each copy's points hidden), got {occlusion!r}")
    for name, value in (("noise", noise), ("direction_noise_deg", direction_noise_deg)):
        if not (is_number(value) and np.isfinite(value) and value >= 0):
            raise InvalidInputError(f"`{name}` must be a number >= 0, got {value!r}")
    if kind not in ("boundary", "surface"):
        raise InvalidInputError(f"`kind` must be \"boundary\" or \"surface\", got {kind!r}")
    # At least D / 1000: a finer clutter sampling takes gigabytes.
    spacing = diameter / 50 if spacing is None else in_range(spacing, "spacing", diameter / 1000, diameter)
    centre = (pts.min(axis=0) + pts.max(axis=0)) / 2
    out_p, out_d, poses = [], [], []
    for k in range(n_instances):
        T = random_pose(rng, np.array([1.3 * diameter * k, 0.0, 2.0 * diameter]))
        R, t = T[:3, :3], T[:3, 3]
        T[:3, 3] = t - R @ centre  # the copy's centre lands at t
        p = pts @ R.T + T[:3, 3]
        d = dirs @ R.T
        if occluders <= 1:
            axis = Rotation.random(random_state=rng).apply([1.0, 0.0, 0.0])
            s = (p - t) @ axis
        else:
            centres = p[rng.choice(len(p), size=occluders, replace=False)]
            s = -np.min(np.linalg.norm(p[:, None, :] - centres[None], axis=2), axis=1)
        keep = s <= np.quantile(s, 1.0 - occlusion) if occlusion > 0 else np.ones(len(p), bool)
        p, d = p[keep], d[keep]
        p = p + rng.normal(0.0, noise * diameter, p.shape)
        d = d + rng.normal(0.0, np.deg2rad(direction_noise_deg), d.shape)
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        out_p.append(p)
        out_d.append(d)
        poses.append(T)
    lo = np.array([-0.7 * diameter, -0.7 * diameter, 1.3 * diameter])
    hi = np.array([1.3 * diameter * max(n_instances - 1, 0) + 0.7 * diameter, 0.7 * diameter, 2.7 * diameter])
    for _ in range(clutter_segments):
        a = rng.uniform(lo, hi)
        u = Rotation.random(random_state=rng).apply([1.0, 0.0, 0.0])
        length = rng.uniform(0.1, 0.5) * diameter
        n = max(int(length / spacing), 2)
        s = np.linspace(0.0, length, n)[:, None]
        if kind == "boundary":
            out_p.append(a + s * u)
            out_d.append(np.repeat(u[None], n, axis=0))
        else:
            v = np.cross(u, Rotation.random(random_state=rng).apply([0.0, 1.0, 0.0]))
            v /= np.linalg.norm(v)
            grid = (s * u)[:, None, :] + (s * v)[None, :, :]
            normal = np.cross(u, v)
            out_p.append((a + grid).reshape(-1, 3))
            out_d.append(np.repeat(normal[None], n * n, axis=0))
    P = np.concatenate(out_p).astype(np.float32)
    D = np.concatenate(out_d).astype(np.float32)
    order = rng.permutation(len(P))
    return SyntheticScene(points=P[order], directions=D[order], poses=np.stack(poses), n_points=len(P))
