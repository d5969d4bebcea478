"""B2B-TL on real CAD: crease edges of the 10 IPD industrial parts, found in scenes of the same
edges under random poses with noise, 50 % occlusion and clutter, within 3 deg / 0.02 D
(symmetry-aware, with the symmetries the dataset declares)."""

from __future__ import annotations

import json

import numpy as np
import pytest

import ppf_meam as pm
from ppf_meam.evaluation import symmetric_pose_error, symmetry_transforms
from ppf_meam.mesh import crease_edges, load_mesh
from ppf_meam.synthetic import make_oriented_scene

from .conftest import DATA, data_dir

IPD_IDS = [0, 1, 4, 8, 10, 11, 14, 18, 19, 20]


@pytest.fixture(scope="module")
def models_info():
    root = data_dir("ipd_models")
    return root, json.loads((root / "models" / "models_info.json").read_text())


@pytest.mark.parametrize("obj_id", IPD_IDS)
def test_every_ipd_part_is_found_from_its_crease_edges(models_info, obj_id):
    root, info = models_info
    entry = info[str(obj_id)]
    d = float(entry["diameter"])
    mesh = load_mesh(root / "models" / f"obj_{obj_id:06d}.ply", units="mm")
    p, t = crease_edges(mesh, min_angle_deg=30.0, spacing=0.01 * d)
    model = pm.PPFModel.build(p, t, kind="boundary", units="mm", diameter=d, sampling_fraction=0.02)
    scene = make_oriented_scene(
        p, t, diameter=d, rng=np.random.default_rng(1000 + obj_id), n_instances=2,
        occlusion=0.5, occluders=3, noise=0.002, clutter_segments=30,
    )
    res = model.match(scene.points, scene.directions)
    symmetries = symmetry_transforms(entry)
    for k, truth in enumerate(scene.poses):
        errors = [symmetric_pose_error(det.pose, truth, symmetries) for det in res]
        assert any(r < 3.0 and tr < 0.02 * d for r, tr in errors), f"obj {obj_id} instance {k}: {errors}"


def test_symmetry_transforms_follow_the_bop_entry():
    entry = {"symmetries_discrete": [[-1, 0, 0, 0, 0, 1, 0, 0, 0, 0, -1, 0, 0, 0, 0, 1]], "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]}
    s = symmetry_transforms(entry, continuous_steps=4)
    assert s.shape == (8, 4, 4)
    assert np.allclose(s[0], np.eye(4))
    for m in s:
        assert np.allclose(m[:3, :3].T @ m[:3, :3], np.eye(3))
    truth = np.eye(4)
    flipped = truth @ s[1]
    assert symmetric_pose_error(flipped, truth, s)[0] < 1e-6


def test_data_folder_is_referenced_not_copied():
    assert DATA.name == "data" and DATA.parent.name == "shared"


def test_even_surface_samples_take_what_a_cad_mesh_gives_without_a_warning(caplog):
    # IPD object 1 yields fewer than 600 even samples; trimesh would warn once per call (once
    # per simulated scene). The samples are trimesh's own, and its logger's level comes back.
    import logging

    import trimesh

    from ppf_meam.mesh import even_surface_samples

    mesh = load_mesh(data_dir("ipd_models") / "models" / "obj_000001.ply", units="mm")
    level = logging.getLogger("trimesh").level
    with caplog.at_level(logging.WARNING):
        pts, face = even_surface_samples(mesh, 600, seed=0)
    assert not any("samples" in r.getMessage() for r in caplog.records)
    assert logging.getLogger("trimesh").level == level
    ref, ref_face = trimesh.sample.sample_surface_even(mesh, 600, seed=0)
    assert 0 < len(pts) < 600 and np.array_equal(pts, ref) and np.array_equal(face, ref_face)


def test_bop_symmetries_read_the_ipd_models_info(models_info):
    from ppf_meam.mesh import bop_symmetries

    root, info = models_info
    models = root / "models"
    assert len(bop_symmetries(models / "obj_000008.ply")["symmetries_discrete"]) == len(info["8"]["symmetries_discrete"])
    assert bop_symmetries(models / "obj_000014.ply")["symmetries_continuous"] == info["14"]["symmetries_continuous"]
    assert bop_symmetries(models / "obj_000000.ply") == {}
