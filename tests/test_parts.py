"""Built-in procedural parts: closed, consistently wound, sized as asked, deterministic."""

from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from ppf_meam import InvalidInputError
from ppf_meam.parts import (
    BUILTIN_SYMMETRIES,
    BUILTIN_PARTS,
    builtin_part,
    drilled_block,
    l_bracket,
    pipe_tee,
    ridged_plate,
)

NAMES = ["ridged_plate", "l_bracket", "pipe_tee", "drilled_block"]


def _crease_edges(mesh: trimesh.Trimesh, min_angle_deg: float = 30.0) -> np.ndarray:
    """(E, 2, 3) endpoints of the edges whose two faces' normals differ by more than the angle."""
    sharp = np.degrees(mesh.face_adjacency_angles) > min_angle_deg
    return mesh.vertices[mesh.face_adjacency_edges[sharp]]


def _tee_volume(R: float, r: float, length: float, top: float) -> float:
    """Exact volume of the union of a cylinder (axis x) and a branch (axis z) ending at ``top``."""
    t = np.linspace(-np.pi / 2, np.pi / 2, 20001)  # y = r sin t over the branch's disc
    f = 2 * r * r * np.cos(t) ** 2 * (top - np.sqrt(R * R - (r * np.sin(t)) ** 2))
    return math.pi * R * R * length + float(np.sum((f[1:] + f[:-1]) / 2 * np.diff(t)))


# --------------------------------------------------------------------------- all parts


def test_builtin_names():
    assert sorted(BUILTIN_PARTS) == sorted(NAMES)
    assert all(callable(c) for c in BUILTIN_PARTS.values())


@pytest.mark.parametrize("name", NAMES)
def test_builtin_part_is_a_closed_centred_solid(name):
    mesh = builtin_part(name)
    assert isinstance(mesh, trimesh.Trimesh)
    assert mesh.is_watertight
    assert mesh.is_winding_consistent
    assert mesh.is_volume
    assert mesh.volume > 0
    assert mesh.body_count == 1
    assert 0 < len(mesh.faces) < 20_000
    np.testing.assert_allclose(mesh.bounds.mean(axis=0), 0.0, atol=1e-9)
    # no degenerate or duplicated faces
    assert mesh.area_faces.min() > 1e-6
    assert len(np.unique(np.sort(mesh.faces, axis=1), axis=0)) == len(mesh.faces)


@pytest.mark.parametrize("name", NAMES)
def test_builtin_part_is_deterministic_and_fresh(name):
    a, b = builtin_part(name), builtin_part(name)
    assert a is not b
    np.testing.assert_array_equal(a.vertices, b.vertices)
    np.testing.assert_array_equal(a.faces, b.faces)
    a.apply_translation([5.0, 0.0, 0.0])  # changing one copy leaves later ones alone
    np.testing.assert_array_equal(builtin_part(name).vertices, b.vertices)


def test_builtin_part_unknown_name():
    with pytest.raises(ValueError, match="name") as info:
        builtin_part("gear")
    for valid in NAMES:
        assert valid in str(info.value)
    assert "'gear'" in str(info.value)
    with pytest.raises(ValueError, match="name"):
        builtin_part(None)  # type: ignore[arg-type]


# --------------------------------------------------------------------------- l_bracket


def test_l_bracket_volume_and_size():
    m = l_bracket(long_arm=80, short_arm=50, width=20, thickness=12)
    assert m.is_watertight
    np.testing.assert_allclose(m.extents, [80, 50, 12])
    assert m.volume == pytest.approx((80 + 50 - 20) * 20 * 12)


# --------------------------------------------------------------------------- ridged_plate


def test_ridged_plate_defaults():
    m = ridged_plate()
    np.testing.assert_allclose(m.extents, [60, 40, 4 + 3])
    # plate plus ridges of total length 1.3 * 60 + 0.5 * 40 mm, 3 x 3 mm in section
    assert m.volume == pytest.approx(60 * 40 * 4 + 3 * 3 * (1.3 * 60 + 0.5 * 40), rel=1e-9)
    # all faces are axis-aligned: the only creases are the 90 deg edges of plate and ridges
    normals = np.abs(m.face_normals)
    assert np.allclose(np.sort(normals, axis=1), [0, 0, 1])


@pytest.mark.parametrize(
    "kw",
    [{}, {"length": 90, "width": 50, "thickness": 6, "ridge_width": 4, "ridge_height": 2.5}, {"length": 30, "width": 30, "thickness": 2}],
)
def test_ridged_plate_ridges_stand_ridge_height_above_the_plate(kw):
    m = ridged_plate(**kw)
    L, W = kw.get("length", 60), kw.get("width", 40)
    t, h, w = kw.get("thickness", 4), kw.get("ridge_height", 3), kw.get("ridge_width", 3)
    np.testing.assert_allclose(m.extents, [L, W, t + h])
    z0 = m.bounds[0, 2]
    up = m.face_normals[:, 2] > 0.999
    levels = np.unique(np.round(m.triangles_center[up, 2] - z0, 9))
    np.testing.assert_allclose(levels, [t, t + h])  # plate top, ridge tops
    top_area = m.area_faces[up & np.isclose(m.triangles_center[:, 2] - z0, t + h)].sum()
    assert top_area == pytest.approx(w * (1.3 * L + 0.5 * W))
    down = m.face_normals[:, 2] < -0.999
    np.testing.assert_allclose(m.triangles_center[down, 2], z0)  # flat bottom
    assert m.area_faces[down].sum() == pytest.approx(L * W)
    assert m.is_watertight and m.is_winding_consistent
    assert m.volume == pytest.approx(L * W * t + w * h * (1.3 * L + 0.5 * W))


def test_ridged_plate_has_no_rotational_symmetry():
    m = ridged_plate()
    tree = cKDTree(m.vertices)
    for axis in np.eye(3):  # the 180 deg turns that map the plate's box onto itself
        R = trimesh.transformations.rotation_matrix(math.pi, axis)[:3, :3]
        gap, _ = tree.query(m.vertices @ R.T)
        assert gap.max() > 1.0, f"ridged plate looks symmetric under a 180 deg turn about {axis}"
    # the bare plate (no ridges) would be symmetric: the test above is not vacuous
    box = trimesh.creation.box(extents=[60, 40, 4])
    gap, _ = cKDTree(box.vertices).query(box.vertices * [-1, -1, 1])
    assert gap.max() < 1e-9


@pytest.mark.parametrize(
    "kw, name",
    [
        ({"length": 0}, "length"),
        ({"width": -1}, "width"),
        ({"thickness": float("nan")}, "thickness"),
        ({"ridge_height": 0}, "ridge_height"),
        ({"ridge_width": "3"}, "ridge_width"),
        ({"ridge_width": 11}, "ridge_width"),  # > 0.25 * min(60, 40)
    ],
)
def test_ridged_plate_bad_sizes(kw, name):
    with pytest.raises(ValueError, match=f"`{name}`"):
        ridged_plate(**kw)


def test_sizes_are_keyword_only():
    for f in (ridged_plate, pipe_tee, drilled_block):
        with pytest.raises(TypeError):
            f(10.0)


# --------------------------------------------------------------------------- pipe_tee


def test_pipe_tee_defaults_hollow():
    m = pipe_tee()
    np.testing.assert_allclose(m.extents, [70, 24, 32 + 12])
    assert m.euler_number == -2  # genus 2: three open ends joined inside
    exact = _tee_volume(12, 8, 70, 32) - _tee_volume(9, 5, 70, 32)
    assert m.volume == pytest.approx(exact, rel=0.01)
    # the main axis sits at z = -(branch_length - main_diameter / 2) / 2
    ends = m.vertices[np.isclose(np.abs(m.vertices[:, 0]), 35)]
    np.testing.assert_allclose(ends[:, 2].mean(), -(32 - 12) / 2, atol=1e-9)
    np.testing.assert_allclose(np.sort(np.unique(np.round(np.hypot(ends[:, 1], ends[:, 2] + 10), 9))), [9, 12])


def test_pipe_tee_solid_and_custom_sizes():
    m = pipe_tee(main_diameter=30, main_length=80, branch_diameter=20, branch_length=40, wall_thickness=None, segments=64)
    assert m.is_watertight and m.is_winding_consistent and m.volume > 0
    assert m.euler_number == 2
    np.testing.assert_allclose(m.extents, [80, 30, 40 + 15])
    assert m.volume == pytest.approx(_tee_volume(15, 10, 80, 40), rel=0.005)


@pytest.mark.parametrize("wall", [3.0, None])
def test_pipe_tee_creases_are_only_its_real_edges(wall):
    """Edges above 30 deg lie on the pipe ends, the branch end or the pipe/branch junction."""
    m = pipe_tee(wall_thickness=wall)
    e = _crease_edges(m) - [0.0, 0.0, -(32 - 12) / 2]  # main axis on z = 0
    on_end = np.isclose(np.abs(e[:, :, 0]), 35).all(axis=1)
    on_top = np.isclose(e[:, :, 2], 32).all(axis=1)

    def on_junction(R, r):
        return (np.isclose(np.hypot(e[..., 0], e[..., 1]), r) & np.isclose(np.hypot(e[..., 1], e[..., 2]), R)).all(axis=1)

    ok = on_end | on_top | on_junction(12, 8)
    if wall is not None:
        ok |= on_junction(9, 5)
    assert ok.all(), f"{int((~ok).sum())} unexpected sharp edges"
    assert on_junction(12, 8).sum() >= 48  # the junction is a crease all around


@pytest.mark.parametrize(
    "kw, name",
    [
        ({"main_diameter": 0}, "main_diameter"),
        ({"branch_diameter": 23}, "branch_diameter"),  # > 0.9 * 24
        ({"main_length": 15}, "main_length"),  # < 1.25 * 16
        ({"branch_length": 12}, "branch_length"),  # <= 24 / 2
        ({"wall_thickness": 8}, "wall_thickness"),  # >= 16 / 2
        ({"wall_thickness": -1}, "wall_thickness"),
        ({"segments": 30}, "segments"),
        ({"segments": 16}, "segments"),
        ({"segments": 48.0}, "segments"),
    ],
)
def test_pipe_tee_bad_sizes(kw, name):
    with pytest.raises(ValueError, match=f"`{name}`"):
        pipe_tee(**kw)


# --------------------------------------------------------------------------- drilled_block


def _polygon_area(r: float, n: int) -> float:
    return n / 2 * r * r * math.sin(2 * math.pi / n)


def test_drilled_block_defaults():
    m = drilled_block()
    np.testing.assert_allclose(m.extents, [50, 30, 20])
    holes = [(-13.0, 2.0, 10.0), (6.0, -6.0, 6.0), (17.0, 6.0, 4.0)]
    assert m.euler_number == 2 - 2 * len(holes)  # genus 3
    exact = (50 * 30 - sum(math.pi * (d / 2) ** 2 for _x, _y, d in holes)) * 20
    assert m.volume == pytest.approx(exact, rel=0.01)
    polygonal = (50 * 30 - sum(_polygon_area(d / 2, 48) for _x, _y, d in holes)) * 20
    assert m.volume == pytest.approx(polygonal, rel=1e-9)
    for x, y, d in holes:  # each hole's wall: vertices on its circle, top and bottom
        on = np.isclose(np.hypot(m.vertices[:, 0] - x, m.vertices[:, 1] - y), d / 2)
        assert on.sum() == 2 * 48
        np.testing.assert_allclose(np.unique(np.round(m.vertices[on, 2], 9)), [-10, 10])


def test_drilled_block_custom_holes_and_no_holes():
    m = drilled_block(length=40, width=40, height=10, holes=[(0, 0, 20), (-16, 16, 3)], segments=64)
    assert m.is_watertight and m.is_winding_consistent
    assert m.euler_number == -2
    assert m.volume == pytest.approx((1600 - _polygon_area(10, 64) - _polygon_area(1.5, 64)) * 10, rel=1e-9)
    plain = drilled_block(holes=())
    assert plain.is_watertight and plain.volume == pytest.approx(50 * 30 * 20)


def test_drilled_block_has_no_rotational_symmetry():
    m = drilled_block()
    tree = cKDTree(m.vertices)
    for axis in np.eye(3):
        R = trimesh.transformations.rotation_matrix(math.pi, axis)[:3, :3]
        gap, _ = tree.query(m.vertices @ R.T)
        assert gap.max() > 1.0


def test_drilled_block_creases_are_box_edges_and_hole_rims():
    m = drilled_block()
    e = _crease_edges(m)
    on_box = (np.isclose(np.abs(e), [25, 15, 10]).sum(axis=2) >= 2).all(axis=1)
    rim = np.zeros(len(e), dtype=bool)
    for x, y, d in [(-13.0, 2.0, 10.0), (6.0, -6.0, 6.0), (17.0, 6.0, 4.0)]:
        rim |= (np.isclose(np.abs(e[..., 2]), 10) & np.isclose(np.hypot(e[..., 0] - x, e[..., 1] - y), d / 2)).all(axis=1)
    assert (on_box | rim).all()
    assert rim.sum() == 2 * 3 * 48


@pytest.mark.parametrize(
    "kw, name",
    [
        ({"length": 0}, "length"),
        ({"height": float("inf")}, "height"),
        ({"holes": [(0, 0)]}, r"holes\[0\]"),
        ({"holes": [(0, 0, -2)]}, r"holes\[0\]"),
        ({"holes": [(24, 0, 4)]}, r"holes\[0\]"),  # through the side
        ({"holes": [(0, 0, 8), (5, 0, 4)]}, r"holes\[0\]"),  # overlapping
        ({"holes": 5}, "holes"),
        ({"segments": 10}, "segments"),
    ],
)
def test_drilled_block_bad_input(kw, name):
    with pytest.raises(ValueError, match=name):
        drilled_block(**kw)


@pytest.mark.parametrize(
    "factory, kw, says",
    [
        # Each gave an open mesh, an AssertionError, trimesh's "Height must be nonzero!" or a
        # part whose feature vanished, or a plain ValueError.
        (l_bracket, {"width": 1e-9}, r"`width` must be a length in \[0.01, 100000\] mm, got 1e-09"),
        (l_bracket, {"thickness": 1e-9}, r"`thickness` must be a length in \[0.01, 100000\] mm"),
        (l_bracket, {"long_arm": 1e300}, r"`long_arm` must be a length in \[0.01, 100000\] mm"),
        (l_bracket, {"width": float("nan")}, r"`width` must be a length"),
        (l_bracket, {"long_arm": 20.000001}, r"`long_arm` - `width` \(1e-06 mm\) must be at least 0.05 mm, 1/1000 of `short_arm`"),
        (l_bracket, {"long_arm": 50_000.0}, r"`thickness` \(12 mm\) must be at least 50 mm, 1/1000 of `long_arm`"),
        (ridged_plate, {"ridge_height": 0.001}, r"`ridge_height` must be a length in \[0.01, 100000\] mm"),
        (ridged_plate, {"length": 90_000.0, "width": 60_000.0}, r"`ridge_width` \(3 mm\) must be at least 90 mm, 1/1000 of `length`.*vanishes"),
        (pipe_tee, {"main_length": 1e15}, r"`main_length` must be a length in \[0.01, 100000\] mm"),
        (pipe_tee, {"main_length": 70_000.0}, r"`wall_thickness` \(3 mm\) must be at least 70 mm"),
        (pipe_tee, {"wall_thickness": 1e-9}, r"`wall_thickness` must be a length in \[0.01, 100000\] mm"),
        (pipe_tee, {"wall_thickness": 7.99}, r"the branch's bore \(`branch_diameter` - 2 `wall_thickness`\) \(0.02 mm\) must be at least 0.07 mm"),
        (pipe_tee, {"branch_length": 12.001}, r"the branch above the main pipe .* must be at least 0.07 mm"),
        (drilled_block, {"length": 1e15}, r"`length` must be a length in \[0.01, 100000\] mm"),
        (drilled_block, {"height": 1e-9}, r"`height` must be a length"),
        (drilled_block, {"holes": [(0.0, 0.0, 100.0)]}, r"`holes\[0\]` .* leaves -35 mm to the block's side"),  # a hole wider than the block
        (drilled_block, {"holes": [(0.0, 0.0, 0.01)], "length": 20_000.0}, r"`holes\[0\]`'s diameter \(0.01 mm\) must be at least 20 mm"),
        (drilled_block, {"holes": [(0.0, 0.0, 1e-300)]}, r"`holes\[0\]`'s diameter"),
        # An int beyond any float raised OverflowError.
        (l_bracket, {"width": 10**400}, r"`width` must be a length in \[0.01, 100000\] mm"),
        (drilled_block, {"holes": [(0, 0, 10**400)]}, r"`holes\[0\]` must be an \(x, y, diameter\) triple of finite numbers"),
    ],
)
def test_extreme_sizes_are_refused_up_front_naming_the_size_and_its_range(factory, kw, says):
    with pytest.raises(InvalidInputError, match=says):
        factory(**kw)


def test_realistic_extremes_still_make_watertight_parts():
    for mesh in (l_bracket(long_arm=2000.0, short_arm=1500.0, width=300.0, thickness=2.0), ridged_plate(length=0.5, width=0.4, thickness=0.05, ridge_width=0.03, ridge_height=0.01),
                 pipe_tee(main_diameter=1000.0, main_length=20_000.0, branch_diameter=600.0, branch_length=800.0, wall_thickness=20.0),
                 drilled_block(length=5000.0, width=3000.0, height=100.0, holes=[(0.0, 0.0, 10.0)]), drilled_block(length=1e5, width=1e5, height=100.0, holes=()),
                 # A feature at exactly the least size, as a difference that rounds below it (10 - 9.99 was refused).
                 l_bracket(long_arm=10.0, short_arm=10.0, width=9.99, thickness=0.01)):
        assert mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0


def test_a_mesh_that_comes_out_open_is_refused_with_its_sizes(monkeypatch):
    import ppf_meam.parts as parts

    def open_box(*args, **kwargs):
        box = trimesh.creation.box()
        return trimesh.Trimesh(box.vertices, box.faces[:-1], process=False)

    monkeypatch.setattr(parts, "_box_lattice_solid", open_box)
    with pytest.raises(InvalidInputError, match=r"ridged_plate: the sizes length=70.0 make no watertight mesh"):
        ridged_plate(length=70.0)
    monkeypatch.setattr(parts, "_rect_partition_with_holes", lambda *a, **k: (_ for _ in ()).throw(AssertionError("a flipped triangle")))
    with pytest.raises(InvalidInputError, match=r"drilled_block: the sizes its defaults make no watertight mesh \(a flipped triangle\)"):
        drilled_block()


@pytest.mark.parametrize("name", sorted(BUILTIN_SYMMETRIES))
def test_declared_symmetries_are_the_parts_half_turns(name):
    mesh = builtin_part(name)
    samples = mesh.sample(4000, seed=0)
    tree = cKDTree(mesh.sample(40000, seed=1))
    declared = [np.asarray(m).reshape(4, 4) for m in BUILTIN_SYMMETRIES[name]]
    for S in declared:
        d, _ = tree.query(samples @ S[:3, :3].T + S[:3, 3])
        assert d.max() < 1.0, (name, d.max())
    # Every half turn about a coordinate axis that maps the part onto itself is declared.
    for axis in np.eye(3):
        R = 2 * np.outer(axis, axis) - np.eye(3)
        d, _ = tree.query(samples @ R.T)
        if d.max() < 1.0:
            assert any(np.allclose(S[:3, :3], R) for S in declared), (name, axis)
