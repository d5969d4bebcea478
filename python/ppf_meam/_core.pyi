"""Native module of ppf-meam (Rust, pyo3). Use the documented wrappers in ppf_meam instead."""

from os import PathLike
from collections.abc import Sequence
from typing import Any, final

import numpy as np
import numpy.typing as npt

__all__ = [
    "MODEL_FORMAT_VERSION",
    "InternalError",
    "InvalidInputError",
    "ModelFileError",
    "PpfModel",
    "RayScene",
    "RefineTargets",
    "SurfaceSamples",
    "edges_from_blocks",
    "expose",
    "icp",
    "normals_knn",
    "normals_organized",
    "organized_edges",
    "tangents",
    "thin_edges",
    "voxel_downsample",
    "window_average_depth",
    "_panic_for_tests",
]

MODEL_FORMAT_VERSION: int

class InvalidInputError(ValueError): ...
class ModelFileError(ValueError): ...
class InternalError(RuntimeError): ...

def _panic_for_tests(worker: bool, num_threads: int = 2) -> int: ...

@final
class PpfModel:
    @staticmethod
    def build(
        points: npt.NDArray[np.float32],
        directions: npt.NDArray[np.float32],
        views: npt.NDArray[np.uint32] | None,
        view_directions: npt.NDArray[np.float32] | None,
        kind: str,
        tau_d: float,
        d_angle_deg: float,
        sampling_fraction: float,
        diameter: float | None,
        units: str,
        num_threads: int,
        library_version: str,
    ) -> PpfModel: ...
    @staticmethod
    def load(path: str | PathLike[str]) -> PpfModel: ...
    def to_bytes(self) -> bytes: ...
    @staticmethod
    def from_bytes(data: bytes) -> PpfModel: ...
    def save(self, path: str | PathLike[str]) -> None: ...
    @property
    def kind(self) -> str: ...
    @property
    def diameter(self) -> float: ...
    @property
    def units(self) -> str: ...
    @property
    def tau_d(self) -> float: ...
    @property
    def d_angle_deg(self) -> float: ...
    @property
    def sampling_fraction(self) -> float: ...
    @property
    def n_points(self) -> int: ...
    @property
    def n_views(self) -> int: ...
    @property
    def n_entries(self) -> int: ...
    @property
    def n_keys(self) -> int: ...
    @property
    def library_version(self) -> str: ...
    @property
    def format_version(self) -> int: ...
    @property
    def points(self) -> npt.NDArray[np.float32]: ...
    @property
    def directions(self) -> npt.NDArray[np.float32]: ...
    @property
    def centre(self) -> tuple[float, float, float]: ...
    @property
    def view_directions(self) -> npt.NDArray[np.float32]: ...
    def view_points(self, view: int) -> npt.NDArray[np.uint32]: ...
    def seen_view(self, pose: npt.NDArray[np.float64]) -> int: ...
    def detect(
        self,
        points: npt.NDArray[np.float32],
        directions: npt.NDArray[np.float32],
        *,
        ref_fraction: float,
        referred_fraction: float,
        spread_keys: bool,
        spread_alpha: bool,
        suppress_duplicate_votes: bool,
        peak_fraction: float,
        max_peaks_per_reference: int,
        sign_tolerance_deg: float,
        max_entries_per_key: int,
        scene_sampling_fraction: float,
        refine_sampling_fraction: float,
        verify_distance: float,
        max_direction_angle_deg: float,
        verify_points: int,
        cluster_translation: float,
        cluster_rotation_deg: float,
        max_clusters: int,
        max_results: int,
        min_score: float,
        instance_score_fraction: float,
        refine: bool,
        icp_max_iterations: int,
        icp_distance: float,
        num_threads: int,
    ) -> dict[str, Any]: ...
    def edge_scores(
        self,
        poses: npt.NDArray[np.float64],
        camera_matrix: npt.NDArray[np.float64],
        dist: npt.NDArray[np.float64],
        edges: npt.NDArray[np.bool_],
        edge_distance: npt.NDArray[np.float32],
        tolerance_px: float,
        num_threads: int,
    ) -> npt.NDArray[np.float64]: ...
    def align_in_image(
        self,
        poses: npt.NDArray[np.float64],
        camera_matrix: npt.NDArray[np.float64],
        dist: npt.NDArray[np.float64],
        edges: npt.NDArray[np.bool_],
        edge_distance: npt.NDArray[np.float32],
        reach: float,
        max_steps: int,
        num_threads: int,
    ) -> npt.NDArray[np.float64]: ...
    def refine_poses(
        self,
        samples: SurfaceSamples,
        targets: RefineTargets,
        starts: npt.NDArray[np.float64],
        *,
        coarse: bool,
        rounds: int,
        coarse_distance: float,
        fine_distance: float,
        boundary_distance: float,
        max_shift: float,
        max_turn_deg: float,
        max_icp_points: int,
        coarse_icp_points: int | None,
        translation_tolerance: float,
        rotation_tolerance_deg: float,
        num_threads: int,
        coarse_icp_patience: int = 0,
        image: tuple[npt.NDArray[np.float64], npt.NDArray[np.float64], npt.NDArray[np.float64], npt.NDArray[np.bool_], npt.NDArray[np.float32], float, float] | None = None,
    ) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64], npt.NDArray[np.float64], npt.NDArray[np.int64]]: ...

@final
class SurfaceSamples:
    def __new__(cls, points: npt.NDArray[np.float32], normals: npt.NDArray[np.float32]) -> SurfaceSamples: ...

@final
class RefineTargets:
    def __new__(
        cls,
        surface_points: npt.NDArray[np.float32],
        surface_normals: npt.NDArray[np.float32],
        boundary_points: npt.NDArray[np.float32],
        boundary_tangents: npt.NDArray[np.float32],
    ) -> RefineTargets: ...

def voxel_downsample(points: npt.NDArray[np.float32], voxel_size: float, num_threads: int) -> npt.NDArray[np.int64]: ...
def normals_organized(
    cloud: npt.NDArray[np.float32], window: int, max_distance: float, viewpoint: tuple[float, float, float], num_threads: int
) -> npt.NDArray[np.float32]: ...
def organized_edges(
    points: npt.NDArray[np.float32], normals: npt.NDArray[np.float32], depth: npt.NDArray[np.float32], jump: float, crease_cos: float, silhouettes: bool, num_threads: int
) -> npt.NDArray[np.bool_]: ...
def normals_knn(
    points: npt.NDArray[np.float32], k: int, viewpoint: tuple[float, float, float] | None, num_threads: int
) -> npt.NDArray[np.float32]: ...
def window_average_depth(
    depth: npt.NDArray[np.float32], sigma_px: float, step: float, min_support: float, num_threads: int
) -> npt.NDArray[np.float32]: ...
def tangents(
    points: npt.NDArray[np.float32], k: int, inlier_distance: float, min_inlier_fraction: float, num_threads: int
) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.float32]]: ...
def icp(
    source: npt.NDArray[np.float32],
    source_directions: npt.NDArray[np.float32],
    target: npt.NDArray[np.float32],
    target_directions: npt.NDArray[np.float32],
    init: npt.NDArray[np.float64],
    kind: str,
    method: str,
    max_iterations: int,
    max_correspondence_distance: float,
    mad_factor: float,
    max_direction_angle_deg: float,
    translation_tolerance: float,
    rotation_tolerance_deg: float,
    num_threads: int,
) -> tuple[npt.NDArray[np.float64], float, float, int, bool]: ...
def thin_edges(image: npt.NDArray[np.uint8] | npt.NDArray[np.bool_]) -> npt.NDArray[np.bool_]: ...
def edges_from_blocks(
    blocks: npt.NDArray[np.float32], block: int, threshold: float, height: int, width: int, thin: bool, num_threads: int
) -> npt.NDArray[np.bool_]: ...

def expose(
    radiance: npt.NDArray[np.float32], electrons_per_unit: float, read_noise_electrons: float, gain: float, seed: int, num_threads: int
) -> npt.NDArray[np.uint8]: ...

@final
class RayScene:
    def __new__(
        cls, vertices: npt.NDArray[np.float32], triangles: npt.NDArray[np.uint32], instances: npt.NDArray[np.uint32], num_threads: int
    ) -> RayScene: ...
    def cast(
        self, origins: npt.NDArray[np.float32], directions: npt.NDArray[np.float32], max_distance: float, num_threads: int
    ) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32], npt.NDArray[np.int32], npt.NDArray[np.int64]]: ...
    def cast_from(
        self, origin: Sequence[float], directions: npt.NDArray[np.float32], max_distance: float, num_threads: int
    ) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32], npt.NDArray[np.int32], npt.NDArray[np.int64]]: ...
    def occluded_from(
        self, eye: Sequence[float], targets: npt.NDArray[np.float32], tolerance: float, num_threads: int
    ) -> npt.NDArray[np.bool_]: ...
    def point_light_radiance(
        self,
        light: Sequence[float],
        reference_distance: float,
        irradiance_per_unit: float,
        points: npt.NDArray[np.float32],
        normals: npt.NDArray[np.float32],
        view_dirs: npt.NDArray[np.float32],
        material: npt.NDArray[np.uint32],
        materials: npt.NDArray[np.float32],
        own_surface_tolerance: float,
        num_threads: int,
    ) -> npt.NDArray[np.float32]: ...
    def occluded(
        self, origins: npt.NDArray[np.float32], directions: npt.NDArray[np.float32], distances: npt.NDArray[np.float32], num_threads: int
    ) -> npt.NDArray[np.bool_]: ...
    def crossings(
        self, origins: npt.NDArray[np.float32], directions: npt.NDArray[np.float32], instance: int, num_threads: int
    ) -> npt.NDArray[np.uint32]: ...
    @property
    def n_triangles(self) -> int: ...
