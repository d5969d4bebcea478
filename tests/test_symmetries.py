"""A part's rotational symmetries found on its mesh, against known ones (built-in parts,
simple solids, IPD's BOP annotations)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh

from ppf_meam import InvalidInputError
from ppf_meam.evaluation import symmetry_transforms
from ppf_meam.mesh import find_symmetries, load_mesh, part_symmetries
from ppf_meam.parts import BUILTIN_SYMMETRIES, builtin_part

from .conftest import data_dir


def _same_set(found: dict, known: dict, diameter: float, *, deg: float = 1.5, shift: float = 0.01) -> None:
    """Every transform of each set (continuous ones sampled every degree) has one of the other
    within ``deg`` and ``shift * diameter`` (BOP lists may hold the identity, as the sets do)."""
    a, b = symmetry_transforms(found), symmetry_transforms(known)

    def covered(X: np.ndarray, Y: np.ndarray) -> bool:
        for T in X:
            cos = (np.einsum("ij,nij->n", T[:3, :3], Y[:, :3, :3]) - 1) / 2
            ok = (np.degrees(np.arccos(np.clip(cos, -1, 1))) < deg) & (np.linalg.norm(Y[:, :3, 3] - T[:3, 3], axis=1) < shift * diameter)
            if not ok.any():
                return False
        return True

    assert covered(a, b) and covered(b, a), (len(a), len(b))


def test_the_built_in_parts_symmetries_are_found():
    for name, known in BUILTIN_SYMMETRIES.items():
        mesh = builtin_part(name)
        _same_set(find_symmetries(mesh), {"symmetries_discrete": known}, float(np.linalg.norm(mesh.extents)))


def test_simple_solids_have_their_symmetry_groups():
    box = trimesh.creation.box(extents=(60.0, 40.0, 20.0))
    assert len(find_symmetries(box)["symmetries_discrete"]) == 3  # the three half turns
    hexagon = trimesh.creation.cylinder(radius=20.0, height=15.0, sections=6)
    assert len(find_symmetries(hexagon)["symmetries_discrete"]) == 11  # 5 turns, 6 flips
    tube = trimesh.creation.cylinder(radius=15.0, height=60.0, sections=96)
    tube.apply_translation([5.0, -3.0, 2.0])
    s = find_symmetries(tube)
    (axis,) = [c["axis"] for c in s["symmetries_continuous"]]
    assert abs(abs(axis[2]) - 1) < 1e-3 and np.allclose(s["symmetries_continuous"][0]["offset"][:2], [5.0, -3.0], atol=0.2)
    assert len(s["symmetries_discrete"]) == 1  # end for end, up to a turn about the axis
    # A block on one corner breaks the box's half turns; a small one (under 5 % of the
    # surface: a detail) does not.
    def with_block(size: float) -> trimesh.Trimesh:
        block = trimesh.creation.box(extents=(size, size, size), transform=trimesh.transformations.translation_matrix([30 - size / 2, 20 - size / 2, 10 + size / 2]))
        return trimesh.util.concatenate([box, block])

    assert find_symmetries(with_block(14.0)) == {}
    assert len(find_symmetries(with_block(3.0)).get("symmetries_discrete", [])) == 3
    assert find_symmetries(with_block(3.0), share=1.0) == {}

def test_the_ipd_parts_symmetries_match_their_bop_annotations():
    models = data_dir("ipd_models") / "models"
    info = json.loads((models / "models_info.json").read_text())
    for key in info:
        path = models / f"obj_{int(key):06d}.ply"
        mesh = load_mesh(path)
        symmetries = part_symmetries(path, mesh)
        assert symmetries.pop("symmetries_source") == "models_info.json"
        _same_set(find_symmetries(mesh), symmetries, float(np.linalg.norm(mesh.extents)))


def test_a_mesh_without_annotations_gets_its_found_symmetries(tmp_path):
    part = builtin_part("pipe_tee")
    part.export(tmp_path / "obj_000003.ply")
    symmetries = part_symmetries(tmp_path / "obj_000003.ply", part)
    assert symmetries["symmetries_source"] == "found" and len(symmetries["symmetries_discrete"]) == 1


def test_bad_arguments_are_refused_by_name():
    mesh = builtin_part("l_bracket")
    for kwargs, named in (({"tolerance": 0.0}, "tolerance"), ({"share": 1.5}, "share"), ({"max_order": 1}, "max_order"), ({"samples": True}, "samples")):
        with pytest.raises(InvalidInputError, match=named):
            find_symmetries(mesh, **kwargs)
    with pytest.raises(InvalidInputError, match="mesh"):
        find_symmetries("part.stl")  # type: ignore[arg-type]
    broken = mesh.copy()
    broken.vertices[0] = np.nan
    with pytest.raises(InvalidInputError, match="non-finite vertices"):
        find_symmetries(broken)


def test_the_t_less_parts_get_the_symmetries_the_docs_report():
    models = data_dir("tless_models")
    expected = {"04": (0, 1), "05": (1, 0), "06": (1, 0), "07": (1, 0), "13": (0, 0), "19": (1, 0), "21": (0, 0), "23": (1, 0), "25": (0, 0), "30": (3, 0)}
    for obj, (discrete, continuous) in expected.items():
        s = find_symmetries(load_mesh(models / f"obj_{obj}.stl"))
        assert (len(s.get("symmetries_discrete", [])), len(s.get("symmetries_continuous", []))) == (discrete, continuous), obj


def test_a_dataset_records_its_symmetries_and_where_they_came_from(tmp_path):
    from ppf_meam.mesh import describe_symmetries
    from ppf_meam.simulation.dataset import simulate_dataset

    tee = builtin_part("pipe_tee")
    common = {"scenes": 1, "parts_per_scene": 2, "lights": ("A",), "num_threads": 2, "progress": False}
    found = simulate_dataset(tee, tmp_path / "found", part_name="my_tee", **common).info
    assert found["symmetries_source"] == "found" and len(found["symmetries_discrete"]) == 1
    assert describe_symmetries(found) == "1 discrete, 0 continuous (found)"
    assert simulate_dataset(tee, tmp_path / "builtin", part_name="pipe_tee", **common).info["symmetries_source"] == "built-in"
    given = simulate_dataset(tee, tmp_path / "given", part_name="my_tee", symmetries={}, **common).info
    assert given["symmetries_source"] == "given" and given["symmetries_discrete"] == []
    with pytest.raises(InvalidInputError, match="symmetries_source"):
        simulate_dataset(tee, tmp_path / "bad", part_name="my_tee", symmetries={"symmetries_source": 3}, **common)
