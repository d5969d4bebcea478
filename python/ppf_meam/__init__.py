"""ppf-meam: 6D pose estimation of industrial parts piled in a bin (DLED PPF-MEAM).

The engine: point pair features on surface normals (S2S) or boundary tangent lines (B2B-TL),
voting over appearance models, verification, clustering and ICP, in a Rust core.
"""

from ._core import InternalError, InvalidInputError, ModelFileError
from ._version import __version__
from .model import Detection, MatchConfig, MatchResult, PPFModel
from .pointcloud import (
    ICPResult,
    estimate_normals,
    estimate_normals_organized,
    estimate_tangents,
    icp,
    organized_to_points,
    voxel_downsample,
)

__all__ = [
    "__version__",
    "Detection",
    "ICPResult",
    "InternalError",
    "InvalidInputError",
    "MatchConfig",
    "MatchResult",
    "ModelFileError",
    "PPFModel",
    "estimate_normals",
    "estimate_normals_organized",
    "estimate_tangents",
    "icp",
    "organized_to_points",
    "voxel_downsample",
]
