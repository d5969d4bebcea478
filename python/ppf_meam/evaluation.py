"""Pose errors and pose correctness, with the object's symmetries taken into account (BOP
conventions: MSSD, symmetries from ``models_info``)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from ._validate import RIGID_TOLERANCE, InvalidInputError, as_matrix, as_points, as_rigid, fraction, is_number, positive, whole

#: At most this many samples per continuous symmetry (0.1 deg apart): the scoring's time grows
#: with them.
MAX_CONTINUOUS_STEPS = 3600

__all__ = ["pose_error", "symmetry_transforms", "symmetric_pose_error", "mssd", "mssd_matrix", "vsd", "match_greedy", "SuccessRates", "PoseScore", "score_poses", "matched_pose_errors"]


def _rigid_stack(a: Any, name: str, *, at_least: int = 0) -> np.ndarray:
    """(N, 4, 4) float64 rigid transforms, checked at once (a scene's poses, or hundreds of
    symmetries): InvalidInputError naming ``name`` and the first that is not one."""
    try:
        m = np.array(a, dtype=np.float64)
    except (TypeError, ValueError, OverflowError):
        raise InvalidInputError(f"`{name}` must be an (N, 4, 4) array of rigid transforms, got {type(a).__name__}") from None
    if m.size == 0:  # none: [] as well as a (0, 4, 4) array
        m = m.reshape(0, 4, 4)
    if m.ndim != 3 or m.shape[1:] != (4, 4) or len(m) < at_least:
        raise InvalidInputError(f"`{name}` must be an (N, 4, 4) array of rigid transforms{f', N >= {at_least}' if at_least else ''}, got shape {m.shape}")
    if not np.isfinite(m).all():
        raise InvalidInputError(f"`{name}` holds NaN or inf")
    R = m[:, :3, :3]
    off = np.abs(np.swapaxes(R, 1, 2) @ R - np.eye(3)).max(axis=(1, 2), initial=0.0)
    bad = np.flatnonzero((np.abs(m[:, 3] - [0, 0, 0, 1]).max(axis=1, initial=0.0) > 1e-9) | (np.linalg.det(R) <= 0) | (off > RIGID_TOLERANCE))
    if bad.size:
        raise InvalidInputError(f"`{name}`: transform {bad[0]} is not rigid (a rotation and a translation, last row 0 0 0 1)")
    return m


def _symmetry_stack(symmetries: Any) -> np.ndarray:
    return np.eye(4)[None] if symmetries is None else _rigid_stack(symmetries, "symmetries", at_least=1)


def _model_points(points: Any) -> np.ndarray:
    as_points(points, "points")  # the shape, a point at least, finite
    return np.asarray(points, dtype=np.float64)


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
    sampled every 360 / ``continuous_steps`` degrees (2 to MAX_CONTINUOUS_STEPS), combined
    with the discrete ones.
    """
    if not isinstance(info, Mapping):
        raise InvalidInputError(f"`info` must be a BOP models_info entry (a mapping), got {type(info).__name__}")
    steps = whole(continuous_steps, "continuous_steps", 2, MAX_CONTINUOUS_STEPS)
    given, turns = info.get("symmetries_discrete", []), info.get("symmetries_continuous", [])
    if not isinstance(given, (list, tuple)) or not isinstance(turns, (list, tuple)):
        raise InvalidInputError(f"`info`: symmetries_discrete and symmetries_continuous must be lists, got {type(given).__name__} and {type(turns).__name__}")
    try:
        flat = np.array(given, dtype=np.float64) if len(given) else np.zeros((0, 16))
        if flat.shape[1:] not in ((16,), (4, 4)):  # 8 or 32 numbers would reshape into other transforms
            raise ValueError
        flat = flat.reshape(len(given), 4, 4)
    except (TypeError, ValueError, OverflowError):
        raise InvalidInputError(f"`info`: each of symmetries_discrete must be 16 numbers (a 4 x 4 transform), got {given!r:.200}") from None
    discrete = [np.eye(4), *_rigid_stack(flat, "symmetries_discrete")]
    cont: list[np.ndarray] = [np.eye(4)]
    for sym in turns:
        axis = as_matrix(sym.get("axis") if isinstance(sym, Mapping) else None, "symmetries_continuous axis", (3,))
        if not np.linalg.norm(axis) > 0:
            raise InvalidInputError(f"`symmetries_continuous`: an axis of length 0 ({axis.tolist()})")
        offset = as_matrix(sym.get("offset", [0.0, 0.0, 0.0]), "symmetries_continuous offset", (3,))
        for k in range(1, steps):
            R = Rotation.from_rotvec(axis / np.linalg.norm(axis) * (2 * np.pi * k / steps)).as_matrix()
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
    for S in _rigid_stack(symmetries, "symmetries", at_least=1):
        e = _pose_error(estimate, truth @ S)
        if e[0] < best[0]:
            best = e
    return best


def mssd(estimate: np.ndarray, truth: np.ndarray, points: np.ndarray, symmetries: Sequence[np.ndarray] | np.ndarray | None = None) -> float:
    """BOP's maximum symmetry-aware surface distance: min over symmetries S of the largest
    distance between ``points`` under ``estimate`` and under ``truth @ S`` (None: no
    symmetries)."""
    return _mssd(as_rigid(estimate, "estimate"), as_rigid(truth, "truth"), _model_points(points), _symmetry_stack(symmetries))


def _mssd(estimate: np.ndarray, truth: np.ndarray, pts: np.ndarray, syms: np.ndarray) -> float:
    pe = pts @ estimate[:3, :3].T + estimate[:3, 3]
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
    # tau 0 would judge every pixel a discrepancy (depths agree within it strictly).
    tau = positive(tau, "tau")
    if not (is_number(delta) and np.isfinite(delta) and delta >= 0):
        raise InvalidInputError(f"`delta` must be a length >= 0, got {delta!r}")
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
    """:func:`mssd` of every estimate (rows) to every truth (columns): (N, 4, 4) poses each."""
    estimates, truths = _rigid_stack(estimates, "estimates"), _rigid_stack(truths, "truths")
    pts, syms = _model_points(points), _symmetry_stack(symmetries)
    return np.array([[_mssd(P, T, pts, syms) for T in truths] for P in estimates]).reshape(len(estimates), len(truths))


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
    diameter, threshold = positive(diameter, "diameter"), positive(threshold, "threshold")
    min_visibility = fraction(min_visibility, "min_visibility", allow_zero=True)
    estimates, truths = _rigid_stack(estimates, "estimates"), _rigid_stack(truths, "truths")
    err = mssd_matrix(estimates, truths, points, symmetries) if errors is None else np.asarray(errors, dtype=np.float64)
    if err.shape != (len(estimates), len(truths)):
        raise InvalidInputError(f"`errors` must be the ({len(estimates)}, {len(truths)}) matrix of mssd_matrix, got shape {err.shape}")
    matched = match_greedy(len(estimates), len(truths), lambda k, i: err[k, i], threshold * diameter)
    used = {i for i in matched if i >= 0}
    vis = np.ones(len(truths)) if visibility is None else np.asarray(visibility, dtype=np.float64).ravel()
    if len(vis) != len(truths) or not np.isfinite(vis).all():
        raise InvalidInputError(f"`visibility` needs one finite value per instance: {len(truths)}, got {vis.tolist()!r:.200}")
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
