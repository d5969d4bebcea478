"""Pose errors and pose correctness, with the object's symmetries taken into account (BOP
conventions: MSSD, symmetries from ``models_info``)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from ._validate import InvalidInputError, as_matrix, as_rigid, positive

__all__ = ["pose_error", "symmetry_transforms", "symmetric_pose_error", "mssd", "mssd_matrix", "vsd", "match_greedy", "SuccessRates", "PoseScore", "score_poses", "matched_pose_errors"]


def pose_error(estimate: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    """(geodesic rotation error in degrees, translation error) between two 4x4 rigid poses."""
    return _pose_error(as_rigid(estimate, "estimate"), as_rigid(truth, "truth"))


def _pose_error(estimate: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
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
        axis = as_matrix(sym.get("axis") if isinstance(sym, Mapping) else None, "symmetries_continuous axis", (3,))
        if not np.linalg.norm(axis) > 0:
            raise InvalidInputError(f"`symmetries_continuous`: an axis of length 0 ({axis.tolist()})")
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
    estimate, truth = as_rigid(estimate, "estimate"), as_rigid(truth, "truth")
    for S in symmetries:
        e = _pose_error(estimate, truth @ S)
        if e[0] < best[0]:
            best = e
    return best


def mssd(estimate: np.ndarray, truth: np.ndarray, points: np.ndarray, symmetries: Sequence[np.ndarray] | np.ndarray | None = None) -> float:
    """BOP's maximum symmetry-aware surface distance: min over symmetries S of the largest
    distance between ``points`` under ``estimate`` and under ``truth @ S``."""
    pts = np.asarray(points, dtype=np.float64)
    pe = pts @ estimate[:3, :3].T + estimate[:3, 3]
    syms = [np.eye(4)] if symmetries is None else symmetries
    best = np.inf
    for S in syms:
        T = truth @ S
        pt = pts @ T[:3, :3].T + T[:3, 3]
        best = min(best, float(np.linalg.norm(pe - pt, axis=1).max()))
    return best


def vsd(estimate_depth: np.ndarray, truth_depth: np.ndarray, scene_depth: np.ndarray, *, tau: float, delta: float) -> float:
    """BOP's visible surface discrepancy (Hodan et al., ECCV 2016; BOP 2019 visibility), in [0, 1].

    The depth maps (same size, NaN = no surface) are the part alone rendered at the estimated
    and the true pose, and the scene as the sensor saw it. A pixel of a rendered part is
    visible where the scene has no depth or the part lies at most ``delta`` behind it; the
    estimate is also visible where the truth is. The error is the share of pixels visible in
    either that are not visible in both with depths within ``tau`` of each other. It judges
    only what the sensor sees: a pose the view cannot tell from the truth (a box turned end
    for end, its holes out of sight) scores as the truth. Unlike BOP it compares z-depths,
    not distances along the pixel rays (the same within a few per cent near the optical
    axis), with one ``tau`` and threshold rather than BOP 2019's averages over several."""
    for name, v in (("tau", tau), ("delta", delta)):
        if not (np.isfinite(v) and v >= 0):
            raise InvalidInputError(f"`{name}` must be a length >= 0, got {v!r}")
    e, t, sc = (np.asarray(a, dtype=np.float64) for a in (estimate_depth, truth_depth, scene_depth))
    if not (e.shape == t.shape == sc.shape):
        raise InvalidInputError(f"depth maps must share one shape, got {e.shape}, {t.shape}, {sc.shape}")
    no_scene = ~np.isfinite(sc)
    with np.errstate(invalid="ignore"):
        vis_t = np.isfinite(t) & (no_scene | (t - sc <= delta))
        vis_e = np.isfinite(e) & (no_scene | (e - sc <= delta) | vis_t)
        agree = vis_t & vis_e & (np.abs(e - t) < tau)
    union = np.count_nonzero(vis_t | vis_e)
    return 1.0 - np.count_nonzero(agree) / union if union else 1.0


def mssd_matrix(estimates: np.ndarray, truths: np.ndarray, points: np.ndarray, symmetries: Sequence[np.ndarray] | np.ndarray | None = None) -> np.ndarray:
    """:func:`mssd` of every estimate (rows) to every truth (columns)."""
    return np.array([[mssd(P, T, points, symmetries) for T in truths] for P in estimates]).reshape(len(estimates), len(truths))


def match_greedy(n_estimates: int, n_truths: int, error, threshold: float) -> tuple[int, ...]:
    """Estimates in rank order each take the not yet matched truth with the lowest
    ``error(k, i)`` below ``threshold`` (``error`` may return None: not a candidate).
    Returns the truth of each estimate, or -1."""
    matched: list[int] = []
    used: set[int] = set()
    for k in range(n_estimates):
        errs = [(e, i) for i in range(n_truths) if i not in used and (e := error(k, i)) is not None and e < threshold]
        if errs:
            i = min(errs)[1]
            used.add(i)
            matched.append(i)
        else:
            matched.append(-1)
    return tuple(matched)


class SuccessRates:
    """The paper's success rate and the recall, for anything that counts ``true_positives``,
    ``outputs``, ``recalled`` and ``visible_instances``; 0 when the denominator is 0."""

    true_positives: int
    outputs: int
    recalled: int
    visible_instances: int

    @property
    def success_rate(self) -> float:
        return self.true_positives / self.outputs if self.outputs else 0.0

    @property
    def recall(self) -> float:
        return self.recalled / self.visible_instances if self.visible_instances else 0.0


@dataclass(frozen=True)
class PoseScore(SuccessRates):
    """Correctness of one scene's output poses.

    ``true_positives`` / ``outputs`` is the paper's success rate; ``recall`` counts instances
    at least ``min_visibility`` visible that some output pose matched."""

    true_positives: int
    outputs: int
    recalled: int
    visible_instances: int
    matched: tuple[int, ...]


def score_poses(
    estimates: np.ndarray,
    truths: np.ndarray,
    points: np.ndarray,
    diameter: float,
    *,
    symmetries: Sequence[np.ndarray] | np.ndarray | None = None,
    visibility: np.ndarray | None = None,
    threshold: float = 0.1,
    min_visibility: float = 0.5,
    errors: np.ndarray | None = None,
) -> PoseScore:
    """Match output poses (best first) to ground-truth instances: a pose is a true positive
    when its MSSD to a not yet matched instance is below ``threshold * diameter`` (the nearest
    such instance is taken). ``matched[k]`` is the instance of pose k, or -1. ``errors``: the
    (poses, instances) matrix of :func:`mssd_matrix`, when the caller already has it."""
    diameter = positive(diameter, "diameter")
    err = mssd_matrix(estimates, truths, points, symmetries) if errors is None else errors
    matched = match_greedy(len(estimates), len(truths), lambda k, i: err[k, i], threshold * diameter)
    used = {i for i in matched if i >= 0}
    vis = np.ones(len(truths)) if visibility is None else np.asarray(visibility, dtype=np.float64).ravel()
    if len(vis) != len(truths):
        raise InvalidInputError(f"`visibility` needs one value per instance: {len(truths)}, got {len(vis)}")
    visible = {i for i in range(len(truths)) if vis[i] >= min_visibility}
    return PoseScore(
        true_positives=sum(m >= 0 for m in matched), outputs=len(matched),
        recalled=len(visible & used), visible_instances=len(visible), matched=matched,
    )


def matched_pose_errors(
    estimates: np.ndarray, truths: np.ndarray, matched: Sequence[int], shape_errors: np.ndarray, diameter: float, symmetries: Sequence[np.ndarray] | np.ndarray | None = None
) -> tuple[tuple[float, float, float] | None, ...]:
    """How far each pose is from the instance it matched (``matched[k]``, -1 for none, as
    :func:`score_poses` gives): (MSSD / ``diameter``, rotation error in degrees, translation
    error / ``diameter``), symmetry-aware; None for a pose that matched none. ``shape_errors``:
    the (poses, instances) matrix of :func:`mssd_matrix`."""
    syms = np.eye(4)[None] if symmetries is None else symmetries
    diameter = positive(diameter, "diameter")
    out: list[tuple[float, float, float] | None] = []
    for k, i in enumerate(matched):
        if i < 0:
            out.append(None)
            continue
        rot, trans = symmetric_pose_error(estimates[k], truths[i], syms)
        out.append((float(shape_errors[k, i]) / diameter, rot, trans / diameter))
    return tuple(out)
