"""Point-pair-feature models: build, save, load, and match against scenes.

A model is built from points with directions: surface normals (``kind="surface"``, Drost's
S2S features, for point-cloud-only scenes) or boundary tangent lines (``kind="boundary"``,
PPF-MEAM's B2B-TL features). Points may be grouped into appearance models (views): pairs are
only formed inside one view, and a voting peak names its view.
"""

from __future__ import annotations

import logging
import os
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any, Literal

import numpy as np

from . import _core
from ._atomic import replaceable
from ._records import equal_by_value
from ._validate import LENGTH_UNITS, InvalidInputError, as_directions, as_input_file, as_path, as_points, as_pose, as_threads, check_fields, flag, fraction, in_range, length_unit, positive, whole
from ._version import __version__

__all__ = ["PPFModel", "MatchConfig", "Detection", "MatchResult", "ModelFileError"]

logger = logging.getLogger(__name__)

ModelFileError = _core.ModelFileError

FeatureKind = Literal["surface", "boundary"]


#: The most poses one match (or estimate) may return.
MAX_RESULTS = 10_000
#: The most alpha bins (360 / d_angle, rounded) a vote suppressing duplicate votes takes (the
#: core keeps a bit per bin).
MAX_SUPPRESSED_ALPHA_BINS = 128


@dataclass(frozen=True)
class MatchConfig:
    """How :meth:`PPFModel.match` searches. Lengths are fractions of the model diameter D.

    Attributes
    ----------
    ref_fraction : float
        P_ref: share of the (sampled) scene points used as reference points, (0, 1].
    referred_fraction : float
        P_referred: share of the points within D of a reference point it is paired with.
    spread_keys : bool
        Also look up the neighbouring feature bin when a value lies near a bin border.
    spread_alpha : bool
        Also vote in the neighbouring alpha bin when the angle lies near its bin border.
    suppress_duplicate_votes : bool
        One vote per (feature key, scene alpha bin) per reference point.
    peak_fraction, max_peaks_per_reference
        Each reference point yields its best accumulator cell and others with at least
        ``peak_fraction`` of its votes, at most ``max_peaks_per_reference`` in all.
    sign_tolerance_deg : float
        Boundary models: a pair orients its reference tangent line towards its partner, and
        a match votes only for the frame sign the scene and model pair agree on, unless either
        line is within this angle (degrees) of perpendicular to the pair; then it votes for
        both signs. 90 = always both.
    max_entries_per_key : int
        Read at most this many of a feature key's table entries, evenly spread (0 = all): the
        coplanar pairs of a flat-faced part's surface model share a few keys, vote for every
        place on a face, and take most of the voting time.
    scene_sampling_fraction : float
        Voxel size of the voting scene; 0 = the model's own sampling.
    refine_sampling_fraction : float
        Voxel size of the scene used for verification and ICP; 0 = every point.
    verify_distance : float
        Verification distance delta: a model point is explained by a scene point this close.
    max_direction_angle_deg : float
        ... whose direction agrees within this angle (180 = no check).
    verify_points : int
        Model points used per candidate in the first, coarse verification.
    cluster_translation, cluster_rotation_deg
        Two candidates are one cluster when closer than both (geodesic rotation angle;
        the translation at most 10 D).
    max_clusters : int
        Clusters that go on to instance selection.
    max_results : int
        Top K poses returned (at most ``MAX_RESULTS``, 10000).
    min_score : float
        Poses scoring below are dropped.
    instance_score_fraction : float
        After the first instance, further ones must score at least this share of it.
    refine : bool
        ICP on the selected poses (point-to-plane for surface models, point-to-point for boundary).
    icp_max_iterations, icp_distance
        ICP iteration cap and correspondence distance (at most 10 D).
    """

    ref_fraction: float = 0.2
    referred_fraction: float = 1.0
    spread_keys: bool = False
    spread_alpha: bool = True
    suppress_duplicate_votes: bool = True
    peak_fraction: float = 0.9
    max_peaks_per_reference: int = 3
    sign_tolerance_deg: float = 5.0
    max_entries_per_key: int = 0
    scene_sampling_fraction: float = 0.0
    refine_sampling_fraction: float = 0.01
    verify_distance: float = 0.01
    max_direction_angle_deg: float = 15.0
    verify_points: int = 500
    cluster_translation: float = 0.1
    cluster_rotation_deg: float = 12.0
    max_clusters: int = 64
    max_results: int = 5
    min_score: float = 0.05
    instance_score_fraction: float = 0.5
    refine: bool = True
    icp_max_iterations: int = 30
    icp_distance: float = 0.05

    def __post_init__(self) -> None:
        check_fields(self, fraction, ("ref_fraction", "referred_fraction", "verify_distance"))
        check_fields(self, fraction, ("peak_fraction", "scene_sampling_fraction", "refine_sampling_fraction", "min_score", "instance_score_fraction"), allow_zero=True)
        check_fields(self, in_range, ("cluster_translation", "icp_distance"), 1e-6, 10, owner="MatchConfig")  # fractions of D, as the core takes them
        for name, highest in (("max_direction_angle_deg", 180), ("cluster_rotation_deg", 180), ("sign_tolerance_deg", 90)):
            check_fields(self, in_range, (name,), 0, highest)  # degrees
        for name, lowest in (("max_peaks_per_reference", 1), ("verify_points", 1), ("max_clusters", 1), ("max_entries_per_key", 0)):
            check_fields(self, whole, (name,), lowest)
        # The ICP runs its steps until they settle (a few tens): 10^5 took 26 s an estimate, 10^9 days.
        check_fields(self, whole, ("icp_max_iterations",), 1, 1000)
        # A bin holds hundreds of parts at most; the estimator asks the vote for a few times K.
        check_fields(self, whole, ("max_results",), 1, MAX_RESULTS)
        check_fields(self, flag, ("spread_keys", "spread_alpha", "suppress_duplicate_votes", "refine"))

    @classmethod
    def for_estimator(cls, **changes: Any) -> MatchConfig:
        """The estimator's B2B-TL vote (``EstimatorConfig().match``), with ``changes`` (field=value).

        A bare ``MatchConfig()`` is the engine's default, for :meth:`PPFModel.match` on clean
        point sets (P_referred 1, verification at 0.01 D). The estimator votes with P_ref =
        P_referred = 0.2, as the paper's Object 4, and verifies at 0.03 D, because a sensor's
        edges lie 1-3 mm off the true outline. To change one field of the estimator's vote,
        start from this one: ``EstimatorConfig(match=MatchConfig.for_estimator(ref_fraction=0.1))``.
        (Looking features up in neighbouring bins, ``spread_keys``, costs 2-4x the voting time
        and gained nothing on the simulated bins.)
        """
        unknown = sorted(set(changes) - {f.name for f in fields(cls)})
        if unknown:
            raise InvalidInputError(f"MatchConfig has no field {', '.join(map(repr, unknown))}")
        return cls(**{"ref_fraction": 0.2, "referred_fraction": 0.2, "verify_distance": 0.03, **changes})


@equal_by_value
@dataclass(frozen=True)
class Detection:
    """One found instance.

    Attributes
    ----------
    pose : (4, 4) float64
        Model -> scene transform.
    score : float
        Share of the view's model points explained by scene points (distance and direction),
        in [0, 1]; stable denominator: the number of model points of that view. (From the
        estimator's second stage: the score it ranked the pose by, before the outputs' polish;
        see :class:`~ppf_meam.estimator.SurfaceRefinement`.)
    votes : int
        Votes of the best voting peak of the pose's cluster.
    cluster_votes : int
        Votes summed over the cluster.
    view : int
        Appearance model (view) the pose was found with (for a pose from the estimator's
        surface voting: the view the sensor sees at that pose).
    icp_fitness, icp_rmse, icp_iterations
        ICP's outcome (zeros without refinement; after the outputs' polish, its fit and the
        steps of every ICP the pose went through).
    turn_margin : float
        Set by :class:`~ppf_meam.estimator.PoseEstimator`'s second stage: how much better the
        pose explains the image's edges than its best half turn about an axis of the part's
        tightest box (one that is not a symmetry of the part), in edge-score units; below
        ``SurfaceRefinement.clear_margin`` the pose's score is discounted. Near 0 the part may
        as well lie turned over or end for end: its sides look alike from where the sensor is.
        NaN without the second stage, or for a part with no such turn.
    turn_confidence : float
        Set by the second stage too: how sure it is of the pose's side, the factor its score
        carries for it, in [``SurfaceRefinement.blind_toss_confidence``, 1]. 1 where the view
        decides the side (the image prefers the pose to its half turns by at least
        ``clear_margin``, its telling surface faces the sensor, the image shows its telling
        edges), about 0.5 for a coin toss, lower for a blind one (nothing in view tells the
        side). A robot that must not pick a part upside down picks only poses at 1 (or asks
        for them: ``SurfaceRefinement(min_turn_confidence=1)``). NaN without the second stage.
    """

    pose: np.ndarray = field(repr=False)
    score: float
    votes: int
    cluster_votes: int
    view: int
    icp_fitness: float
    icp_rmse: float
    icp_iterations: int
    turn_margin: float = float("nan")
    turn_confidence: float = float("nan")


@dataclass(frozen=True)
class MatchResult:
    """Detections best first (possibly none), plus what the search saw and how long it took
    (``timings_ms``, which ``==`` leaves out: the same match run twice gives equal results)."""

    detections: tuple[Detection, ...]
    candidates: int
    clusters: int
    scene_points_voting: int
    timings_ms: dict[str, float] = field(compare=False)

    def __len__(self) -> int:
        return len(self.detections)

    def __iter__(self):  # type: ignore[no-untyped-def]
        return iter(self.detections)

    def __getitem__(self, i: int) -> Detection:
        return self.detections[i]

    @property
    def poses(self) -> np.ndarray:
        """(K, 4, 4) float64 poses, best first."""
        if not self.detections:
            return np.zeros((0, 4, 4))
        return np.stack([d.pose for d in self.detections])


class PPFModel:
    """A point-pair-feature model of one object; immutable once built.

    Build with :meth:`build`, store with :meth:`save`, read with :meth:`load`, find instances
    with :meth:`match`.
    """

    __slots__ = ("_m",)

    def __init__(self, native: _core.PpfModel) -> None:
        if not isinstance(native, _core.PpfModel):
            raise InvalidInputError("PPFModel is made with PPFModel.build(...) or PPFModel.load(path)")
        try:  # files of earlier versions hold the units as given ("MM"): read in any case, as elsewhere
            length_unit(native.units)
        except InvalidInputError:  # its checksum holds, its units do not read: written by another program
            raise ModelFileError(f"the model file's units {native.units!r} are not a length unit (one of {sorted(LENGTH_UNITS)}, any case)") from None
        self._m = native

    @classmethod
    def build(
        cls,
        points: np.ndarray,
        directions: np.ndarray,
        *,
        kind: FeatureKind,
        units: str,
        views: np.ndarray | None = None,
        view_directions: np.ndarray | None = None,
        diameter: float | None = None,
        tau_d: float = 0.07,
        d_angle_deg: float = 3.6,
        sampling_fraction: float | None = None,
        num_threads: int | None = None,
    ) -> PPFModel:
        """Build a model from points with unit directions.

        Parameters
        ----------
        points : (N, 3) float
            Model points in the model frame, in ``units``.
        directions : (N, 3) float
            Outward surface normals (``kind="surface"``) or tangent lines (``"boundary"``,
            sign irrelevant).
        kind : {"surface", "boundary"}
        units : str
            Length unit of the coordinates, e.g. ``"mm"``; scenes must use the same one.
        views : (N,) int, optional
            Appearance model (view) of each point; pairs are formed only between points that
            share a view. Default: one view.
        view_directions : (V, 3) float, optional
            With ``views``: the direction (model frame) from the part towards the camera of
            each view id. A pose's verification uses the view seen from the sensor's side.
            Views without points are dropped and the rest numbered in order.
        diameter : float, optional
            Object diameter D (``units``); default: the largest distance between two points.
        tau_d : float
            Distance step d_dist = tau_d * D (paper: 0.07).
        d_angle_deg : float
            Angle step and alpha bin width in degrees (paper: 3.6).
        sampling_fraction : float, optional
            The points are voxel-sampled at ``sampling_fraction * D`` (0 = use points as
            given); points of several views in one voxel become one model point in all of them.
            Default 0.04 for surface models and 0.02 for boundary models (edge points lie on
            lines, so a finer sampling costs far fewer points than on a surface).
        num_threads : int, optional
            Worker threads (default all cores); the model is the same for any count.
        """
        if kind not in ("surface", "boundary"):
            raise InvalidInputError(f"`kind` must be \"surface\" or \"boundary\", got {kind!r}")
        units = length_unit(units)
        pts = as_points(points, "points")
        dirs = as_directions(directions, "directions", pts.shape[0])
        v = None
        if views is not None:
            va = np.asarray(views)
            if va.shape != (pts.shape[0],) or not np.issubdtype(va.dtype, np.integer) or (va.size and va.min() < 0):
                raise InvalidInputError(f"`views` must be ({pts.shape[0]},) non-negative ints, got shape {va.shape} dtype {va.dtype}")
            v = np.ascontiguousarray(va, dtype=np.uint32)
            if view_directions is None:
                raise InvalidInputError("`view_directions` must be given with `views`: one (3,) direction per view id")
            given = as_points(view_directions, "view_directions").astype(np.float64)
            if given.ndim != 2 or given.shape[1] != 3 or (va.size and given.shape[0] <= va.max()):
                raise InvalidInputError(f"`view_directions` must be (V, 3) with a row for every view id (largest {va.max() if va.size else 0}), got shape {given.shape}")
            vd = np.ascontiguousarray(given, dtype=np.float32)
        elif view_directions is not None:
            raise InvalidInputError("`view_directions` needs `views`")
        else:
            vd = None
        d = None if diameter is None else positive(diameter, "diameter")
        if sampling_fraction is None:
            sampling_fraction = 0.04 if kind == "surface" else 0.02
        native = _core.PpfModel.build(
            pts, dirs, v, vd, kind, positive(tau_d, "tau_d"), positive(d_angle_deg, "d_angle_deg"),
            fraction(sampling_fraction, "sampling_fraction", allow_zero=True), d, units,
            as_threads(num_threads), __version__,
        )
        if native.n_entries == 0:
            # No pair of points lies within D of another at a distance the table keys: a
            # model that could never match (a diameter far below the points' spread, or one point).
            raise InvalidInputError(f"`points` make no point pairs ({native.n_points} points kept at sampling_fraction {sampling_fraction}, diameter {native.diameter:g} {units}): give more points, a smaller sampling_fraction or the part's true diameter")
        logger.info("built %r", native)
        return cls(native)

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> PPFModel:
        """Read a model file. Raises ModelFileError for a foreign, damaged or newer file and
        FileNotFoundError when there is none."""
        p = as_input_file(path, "path")
        if not p.is_file():
            raise FileNotFoundError(f"`path`: no model file at {p}")
        return cls(_core.PpfModel.load(p))

    def to_bytes(self) -> bytes:
        """The model file's bytes, as :meth:`save` writes them (checksummed)."""
        return self._m.to_bytes()

    @classmethod
    def from_bytes(cls, data: bytes) -> PPFModel:
        """A model from :meth:`to_bytes`' bytes (or a model file's); damaged, foreign or newer
        ones raise ModelFileError."""
        if not isinstance(data, (bytes, bytearray, memoryview)):
            raise InvalidInputError(f"`data` must be bytes (a model file's), got {type(data).__name__}")
        return cls(_core.PpfModel.from_bytes(bytes(data)))

    def __reduce__(self):
        # Pickles (multiprocessing, a process pool) as its model file's bytes: the same model back.
        return (PPFModel.from_bytes, (self.to_bytes(),))

    def save(self, path: str | os.PathLike[str]) -> None:
        """Write the model atomically (temporary file beside ``path``, then rename); a folder
        that does not exist raises FileNotFoundError naming it."""
        p = replaceable(as_path(path, "path"), "path")
        if not p.parent.is_dir():
            raise FileNotFoundError(f"`path`: no folder {p.parent} to write {p.name} in")
        self._m.save(p)

    def match(
        self,
        points: np.ndarray,
        directions: np.ndarray,
        config: MatchConfig | None = None,
        *,
        num_threads: int | None = None,
    ) -> MatchResult:
        """Find instances of the model in a scene.

        Parameters
        ----------
        points : (N, 3) float
            Scene points in the model's unit (e.g. valid points of an organized cloud), in the
            sensor frame: a model of several views verifies each pose with the view seen from
            the origin.
        directions : (N, 3) float
            Their normals (surface models, facing the sensor) or tangents (boundary models).
        config : MatchConfig, optional
        num_threads : int, optional
            Worker threads (default all cores); the result is the same for any count.

        Returns
        -------
        MatchResult
            Up to ``config.max_results`` detections, best first; empty when nothing is found.
        """
        cfg = MatchConfig() if config is None else config  # {} ran with the defaults
        if not isinstance(cfg, MatchConfig):
            raise InvalidInputError(f"`config` must be a MatchConfig, got {type(cfg).__name__}")
        pts = as_points(points, "points")
        dirs = as_directions(directions, "directions", pts.shape[0])
        raw = self._m.detect(pts, dirs, **asdict(cfg), num_threads=as_threads(num_threads))
        dets = tuple(
            Detection(
                pose=raw["poses"][i], score=float(raw["scores"][i]), votes=int(raw["votes"][i]),
                cluster_votes=int(raw["cluster_votes"][i]), view=int(raw["views"][i]),
                icp_fitness=float(raw["icp_fitness"][i]), icp_rmse=float(raw["icp_rmse"][i]),
                icp_iterations=int(raw["icp_iterations"][i]),
            )
            for i in range(len(raw["scores"]))
        )
        return MatchResult(dets, int(raw["candidates"]), int(raw["clusters"]), int(raw["scene_points_voting"]), dict(raw["timings_ms"]))

    kind = property(lambda self: self._m.kind, doc='"surface" or "boundary".')
    diameter = property(lambda self: self._m.diameter, doc="Diameter D in the model's unit.")
    units = property(lambda self: length_unit(self._m.units), doc="Length unit of the model (its name in lower case).")
    tau_d = property(lambda self: self._m.tau_d)
    d_angle_deg = property(lambda self: self._m.d_angle_deg)
    sampling_fraction = property(lambda self: self._m.sampling_fraction)
    n_points = property(lambda self: self._m.n_points, doc="Sampled model points (each once, however many views show it).")
    n_views = property(lambda self: self._m.n_views)
    n_entries = property(lambda self: self._m.n_entries, doc="Hash table entries.")
    library_version = property(lambda self: self._m.library_version, doc="ppf-meam version that built it.")
    points = property(lambda self: self._m.points, doc="(N, 3) float32 sampled model points.")
    directions = property(lambda self: self._m.directions, doc="(N, 3) float32 unit directions.")
    centre = property(lambda self: np.array(self._m.centre), doc="(3,) centre of the points' bounding box, where the views look at.")
    view_directions = property(lambda self: self._m.view_directions, doc="(V, 3) float32 direction from the part towards each view's camera.")

    def view_points(self, view: int) -> np.ndarray:
        """Ids (into :attr:`points`) of the points view ``view`` shows, ascending."""
        if isinstance(view, bool) or not isinstance(view, (int, np.integer)) or not 0 <= view < self.n_views:
            raise InvalidInputError(f"`view` must be an int in [0, {self.n_views}), got {view!r}")
        return self._m.view_points(int(view))

    def seen_view(self, T_viewer_model: np.ndarray) -> int:
        """The view whose camera direction is nearest to a viewer at the origin of the frame
        ``T_viewer_model`` (4x4) maps the model into: the sensor for a model -> sensor pose."""
        return int(self._m.seen_view(as_pose(T_viewer_model, "T_viewer_model")))

    def __repr__(self) -> str:
        return repr(self._m).replace("PpfModel", "PPFModel", 1)
