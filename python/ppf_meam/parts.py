"""Built-in parts made by the project's own code, so demos and tests need no data files."""

from __future__ import annotations

import numpy as np
import trimesh

__all__ = ["l_bracket"]


def l_bracket(*, long_arm: float = 80.0, short_arm: float = 50.0, width: float = 20.0, thickness: float = 12.0) -> trimesh.Trimesh:
    """An L-shaped bracket prism (millimetres), unequal arms so it has no rotational symmetry.

    The L lies in the xy plane with its outer corner at the origin, the long arm along +x and
    the short arm along +y, extruded by ``thickness`` along +z; the mesh is centred on its
    bounding box. Watertight.
    """
    if not (long_arm > width and short_arm > width and width > 0 and thickness > 0):
        raise ValueError("l_bracket: arms must be longer than `width`, and all sizes positive")
    a, b, w = long_arm, short_arm, width
    outline = np.array([[0, 0], [a, 0], [a, w], [w, w], [w, b], [0, b]], dtype=np.float64)
    # Two rectangles of the L, two triangles each (counter-clockwise).
    faces = np.array([[0, 1, 2], [0, 2, 3], [0, 3, 4], [0, 4, 5]])
    mesh = trimesh.creation.extrude_triangulation(outline, faces, thickness)
    mesh.apply_translation(-mesh.bounds.mean(axis=0))
    return mesh
