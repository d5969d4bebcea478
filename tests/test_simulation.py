"""The bin simulator: exact geometry, calibrated projection, lights, piles, determinism."""

from __future__ import annotations

import hashlib
import logging
import re

import numpy as np
import pytest
import trimesh

from ppf_meam import InvalidInputError
from ppf_meam.parts import l_bracket
from ppf_meam.simulation import Bin, Camera, PileError, default_rig, drop_parts, look_at, simulate_scene
from ppf_meam.simulation.dataset import SimDataset, bin_of, simulate_dataset
from ppf_meam.simulation.pile import bin_sized, ray_scene
from ppf_meam.simulation.scene import check_bin_in_view
from ppf_meam.simulation.render import render_geometry


def down_camera(x: float = 0.0, height: float = 1000.0, fx: float = 1700.0, dist=(0, 0, 0, 0, 0)) -> Camera:
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])  # looking straight down, image y = world -y
    T[:3, 3] = [x, 0.0, height]
    K = np.array([[fx, 0, 319.5], [0, fx, 239.5], [0, 0, 1.0]])
    return Camera(K, np.array(dist, float), 640, 480, T)


@pytest.fixture(scope="module")
def scene():
    return simulate_scene(l_bracket(), 10, rng=np.random.default_rng(5), num_threads=2)


def test_plane_depth_is_exact():
    plane = trimesh.Trimesh([[-2000, -2000, 0], [2000, -2000, 0], [2000, 2000, 0], [-2000, 2000, 0]], [[0, 1, 2], [0, 2, 3]])
    rs = ray_scene(plane.vertices, plane.faces, np.zeros(2))
    for cam in (down_camera(height=1000.0), down_camera(height=812.5, dist=(-0.1, 0.05, 0.001, -0.001, 0.0))):
        g = render_geometry(rs, cam)
        assert np.isfinite(g.depth).all()
        assert np.abs(g.depth - cam.T_world_cam[2, 3]).max() < 0.01
        assert np.abs(g.points[..., 2]).max() < 0.01


def test_z_buffer_rendering_agrees_with_bvh_ray_casting():
    """Camera rays and shadow rays share an origin, so the renderer resolves them through a
    z-buffer of the scene; it must give the per-ray BVH cast's answers."""
    from ppf_meam.parts import pipe_tee

    pile = drop_parts(pipe_tee(), 8, rng=np.random.default_rng(3), num_threads=2)
    world = ray_scene(*pile.world_triangles(), 2)
    cam = default_rig().sensor
    o, d = cam.rays_world()
    fast = world.cast_from(o[0], d, 1e9, 2)
    slow = world.cast(o, d, 1e9, 2)
    same = (fast[2] == slow[2]) & (np.nan_to_num(np.abs(fast[0] - slow[0]), nan=0.0, posinf=1e9) < 0.01)
    assert same.mean() > 0.999, same.mean()
    both = same & (fast[2] >= 0)
    assert np.median(np.abs(np.sum(fast[1][both] * slow[1][both], axis=1))) > 0.9999
    hit = fast[2] >= 0
    points = np.ascontiguousarray((o[0] + d * fast[0][:, None])[hit], dtype=np.float32)
    light = np.array([600.0, 0.0, 900.0], np.float32)
    towards = points - light
    length = np.linalg.norm(towards, axis=1)
    shadow_fast = world.occluded_from(light, points, 0.05, 2)
    shadow_slow = world.occluded(np.ascontiguousarray(np.broadcast_to(light, points.shape)), (towards / length[:, None]).astype(np.float32), (length - 0.05).astype(np.float32), 2)
    assert 0.05 < shadow_slow.mean() < 0.95
    assert (shadow_fast == shadow_slow).mean() > 0.999


def test_extrinsic_offset_moves_pixels_as_predicted():
    # A thin plate, so that no side face widens the silhouette of the offset view.
    box = trimesh.creation.box(extents=(20, 20, 0.02))
    rs = ray_scene(box.vertices, box.faces, np.zeros(len(box.faces)))
    a, b = down_camera(0.0), down_camera(60.0)
    ca = np.argwhere(render_geometry(rs, a).instance == 0).mean(axis=0)
    cb = np.argwhere(render_geometry(rs, b).instance == 0).mean(axis=0)
    # 1000 mm away: a camera moved +60 mm in x sees it 60 * fx / 1000 px further left.
    assert abs((cb[1] - ca[1]) - (-60.0 * 1700.0 / 1000.0)) < 1.0
    assert abs(cb[0] - ca[0]) < 0.5
    # Camera.project agrees with the rendering.
    uv, z = b.project(np.array([[0.0, 0.0, 0.0]]))
    assert abs(uv[0, 0] - cb[1]) < 1.0 and abs(z[0] - 1000.0) < 1e-6


def test_model_points_project_onto_their_instance_mask(scene):
    part = scene.pile.part
    pts, face = trimesh.sample.sample_surface_even(part, 3000, seed=1)
    normals = part.face_normals[face]
    K, dist = scene.rig.camera.K, scene.rig.camera.dist
    import cv2

    verts, tris, inst = scene.pile.world_triangles()
    world = ray_scene(verts, tris, inst)
    eye = scene.rig.camera.T_world_cam[:3, 3]
    hits = total = 0
    for i, T in enumerate(scene.pile.poses):
        p = pts @ T[:3, :3].T + T[:3, 3]
        n = normals @ T[:3, :3].T
        to = eye - p
        d = np.linalg.norm(to, axis=1)
        u = to / d[:, None]
        visible = (np.sum(n * u, axis=1) > 0.2) & ~world.occluded((p + n * 0.05).astype(np.float32), u.astype(np.float32), (d - 1).astype(np.float32), 0)
        Tc = scene.T_cam_model[i]
        pc = pts[visible] @ Tc[:3, :3].T + Tc[:3, 3]
        uv, _ = cv2.projectPoints(pc, np.zeros(3), np.zeros(3), K, dist)
        uv = np.round(uv.reshape(-1, 2)).astype(int)
        ok = (uv[:, 0] >= 0) & (uv[:, 0] < 1280) & (uv[:, 1] >= 0) & (uv[:, 1] < 1024)
        m = scene.mask_camera[uv[ok, 1], uv[ok, 0]]
        hits += int((m == i).sum())
        total += int(ok.sum())
    assert total > 1000
    assert hits / total > 0.95, hits / total


def test_images_darken_from_a_to_d(scene):
    means = [scene.images[c].mean() for c in "ABCD"]
    assert means[0] > means[1] > means[2] > means[3], means
    assert 60 < means[0] < 200
    assert all(img.dtype == np.uint8 and img.shape == (1024, 1280) for img in scene.images.values())


def test_geometric_edges_outline_every_part_and_do_not_depend_on_the_light(scene):
    import cv2

    e, m = scene.edges_camera, scene.mask_camera
    assert e.dtype == bool and e.shape == m.shape
    # Every boundary between two instances (a part's outline on the bin or on another part)
    # has an edge within a pixel ...
    boundary = np.zeros_like(e)
    boundary[:, :-1] |= m[:, :-1] != m[:, 1:]
    boundary[:-1] |= m[:-1] != m[1:]
    near = cv2.dilate(e.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    assert boundary.sum() > 1000 and np.mean(near[boundary]) > 0.98, np.mean(near[boundary])
    # ... the bracket's creases show inside its outline too, and they are lines, not regions
    # (a face seen at a grazing angle is no edge).
    inner = e & (cv2.erode(m.astype(np.float32), np.ones((5, 5), np.uint8)) == cv2.dilate(m.astype(np.float32), np.ones((5, 5), np.uint8))) & (m >= 0)
    assert inner.sum() > 0.1 * boundary.sum() and e.mean() < 0.02, (inner.sum(), e.mean())
    # Geometry alone: the same pile under another light has the same edges.
    dark = simulate_scene(l_bracket(), 10, rng=np.random.default_rng(5), lights=("D",), num_threads=2)
    np.testing.assert_array_equal(dark.edges_camera, e)
    # Bad settings are named.
    from ppf_meam.simulation.render import geometric_edges

    for kwargs, named in ((dict(crease_deg=0.0), "crease_deg"), (dict(depth_jump=float("nan")), "depth_jump"), (dict(depth_jump=-1.0), "depth_jump")):
        with pytest.raises(InvalidInputError, match=named):
            geometric_edges(render_geometry(ray_scene(l_bracket().vertices, l_bracket().faces, np.zeros(len(l_bracket().faces))), down_camera()), **kwargs)
    with pytest.raises(InvalidInputError, match="geom"):
        geometric_edges(np.zeros((4, 4)))


def test_sensor_cloud_is_organized_with_missing_data(scene):
    c = scene.cloud
    assert c.shape == (512, 640, 3) and c.dtype == np.float32
    valid = np.isfinite(c).all(axis=2)
    assert 0.5 < valid.mean() < 0.999  # shadows and steep faces leave holes
    # Sensor frame: z is the distance along the optical axis, about 1000 mm to the floor.
    assert 800 < np.nanmedian(c[..., 2]) < 1020


def test_no_two_parts_interpenetrate(scene):
    pile = scene.pile
    pts, face = trimesh.sample.sample_surface_even(pile.part, 800, seed=2)
    inward = -pile.part.face_normals[face]
    for i in range(pile.n_parts):
        T = pile.poses[i]
        p = (pts + inward * 0.3) @ T[:3, :3].T + T[:3, 3]
        for j in range(pile.n_parts):
            if i == j:
                continue
            m = pile.part_mesh(j)
            if np.any(p.max(axis=0) < m.bounds[0]) or np.any(p.min(axis=0) > m.bounds[1]):
                continue
            rs = ray_scene(m.vertices, m.faces, np.zeros(len(m.faces)))
            c = rs.crossings(p.astype(np.float32), np.tile(np.float32([0.3, 0.5, 0.81]), (len(p), 1)), 0, 0)
            assert (c % 2 == 0).all(), f"part {i} is inside part {j} at {int((c % 2 == 1).sum())} samples"


def test_parts_rest_in_the_bin(scene):
    z = np.array([scene.pile.part_mesh(i).bounds[0, 2] for i in range(scene.pile.n_parts)])
    assert (z > -0.01).all()
    assert (scene.visib_camera >= 0).all() and (scene.visib_camera <= 1).all() and scene.visib_camera.max() > 0.9


def _digest(root) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(root.rglob("*")) if p.is_file()}


def test_same_seed_same_bytes_whatever_the_threads(tmp_path):
    a = simulate_dataset(l_bracket(), tmp_path / "a", part_name="l_bracket", scenes=2, parts_per_scene=4, lights=("A", "C"), seed=3, num_threads=1)
    b = simulate_dataset(l_bracket(), tmp_path / "b", part_name="l_bracket", scenes=2, parts_per_scene=4, lights=("A", "C"), seed=3, num_threads=2)
    da, db = _digest(a.root), _digest(b.root)
    assert da == db and len(da) >= 2 * 6 + 2
    rec = a[1]
    assert set(rec.images) == {"A", "C"} and rec.cloud.shape == (512, 640, 3)
    assert rec.T_sensor_model.shape == (4, 4, 4) and np.allclose(rec.T_cam_model[0], rec.T_cam_sensor @ rec.T_sensor_model[0])
    assert rec.edges_camera.shape == (1024, 1280) and rec.edges_camera.dtype == bool and rec.edges_camera.any()
    # A damaged edge map is refused; a scene of an earlier version, without one, still loads.
    edge_file = a.root / "scenes" / "000001" / "edges_camera.png"
    edge_file.write_bytes(edge_file.read_bytes()[:40])
    with pytest.raises(InvalidInputError, match="edges_camera"):
        SimDataset(a.root)[1]
    edge_file.unlink()
    assert SimDataset(a.root)[1].edges_camera is None
    c = simulate_dataset(l_bracket(), tmp_path / "c", part_name="l_bracket", scenes=1, parts_per_scene=4, lights=("A",), seed=4, num_threads=2)
    assert _digest(c.root)["scenes/000000/image_A.png"] != da["scenes/000000/image_A.png"]


def test_a_pile_that_cannot_fit_says_so():
    with pytest.raises(PileError, match="placed"):
        drop_parts(l_bracket(), 40, rng=np.random.default_rng(0), bin=Bin(inner_width=100, inner_depth=100, wall_height=30))
    with pytest.raises(PileError, match="does not fit"):
        drop_parts(l_bracket(), 1, rng=np.random.default_rng(0), bin=Bin(inner_width=20, inner_depth=20))


def test_a_larger_bin_holds_the_pile_and_one_the_views_cannot_hold_is_refused(tmp_path):
    import subprocess
    import sys

    # Bars 300 mm long, 4 to a bin 560 x 420 mm: the dataset records the bin, its region of
    # interest is the bin's inside, and every part lies in it.
    bar = trimesh.creation.box(extents=(300.0, 24.0, 16.0))
    ds = simulate_dataset(bar, tmp_path / "big", part_name="bar", scenes=1, parts_per_scene=4, lights=("A",), bin=bin_sized("560x420"), num_threads=2)
    assert (ds.info["bin"]["inner_width"], ds.info["bin"]["inner_depth"]) == (560.0, 420.0)
    assert ds.bin == Bin(inner_width=560, inner_depth=420)
    # A dataset from before the bin was recorded was made in the default one; a damaged entry is refused.
    assert bin_of({}) == Bin()
    with pytest.raises(InvalidInputError, match="damaged `bin`"):
        bin_of({"bin": {"inner_width": -1}})
    rec = ds[0]
    np.testing.assert_allclose(rec.roi.half_extents[:2], (277.0, 207.0))
    T_world_model = np.einsum("ij,njk->nik", default_rig().sensor.T_world_cam, rec.T_sensor_model)
    centres = T_world_model[:, :3, 3]
    assert np.all(np.abs(centres[:, 0]) < 280) and np.all(np.abs(centres[:, 1]) < 210) and np.all(centres[:, 2] > 0)
    # A bin wider than the sensor and the camera see is refused before anything is written,
    # with the largest of its proportions that fits.
    with pytest.raises(InvalidInputError, match=r"`bin`.*at most \d+ x \d+ mm fits") as refused:
        simulate_dataset(bar, tmp_path / "huge", part_name="bar", scenes=1, bin=Bin(inner_width=900, inner_depth=700))
    assert not (tmp_path / "huge").exists()
    w, d = (float(x) for x in re.search(r"at most (\d+) x (\d+) mm", str(refused.value)).groups())
    assert 600 < w < 700 and abs(w / d - 900 / 700) < 0.01
    check_bin_in_view(Bin(inner_width=w, inner_depth=d), default_rig())
    # The camera sees less than the sensor, and its lens draws the corners in: a bin whose
    # corners it sees but not the middle of its side walls' rims is refused too.
    with pytest.raises(InvalidInputError, match="`bin`"):
        check_bin_in_view(Bin(inner_width=649, inner_depth=490), default_rig())
    with pytest.raises(ValueError, match="WIDTHxDEPTH"):
        bin_sized("560")
    with pytest.raises(ValueError, match="inner_depth"):
        bin_sized("560x0")
    with pytest.raises(InvalidInputError, match="`bin` must be a Bin"):
        simulate_dataset(bar, tmp_path / "x", part_name="bar", scenes=1, bin=(560, 420))
    # The command line says what is wrong with its --bin, and exits with 2.
    for given, said in (("560by420", "--bin"), ("900x700", "at most")):
        r = subprocess.run(
            [sys.executable, "-m", "ppf_meam.cli", "simulate", "--part", "drilled_block", "--bin", given, "--out", str(tmp_path / "cli")], capture_output=True, text=True, timeout=300
        )
        assert r.returncode == 2 and said in r.stderr, r.stderr


def test_bad_simulator_input():
    with pytest.raises(InvalidInputError, match="n_parts"):
        drop_parts(l_bracket(), 0, rng=np.random.default_rng(0))
    with pytest.raises(InvalidInputError, match="part"):
        drop_parts(trimesh.Trimesh(), 3, rng=np.random.default_rng(0))
    with pytest.raises(InvalidInputError, match="lights"):
        simulate_scene(l_bracket(), 2, rng=np.random.default_rng(0), lights=("Z",))
    with pytest.raises(InvalidInputError, match="K"):
        Camera(np.zeros((3, 3)), np.zeros(5), 10, 10, np.eye(4))
    with pytest.raises(InvalidInputError, match="wall_height"):
        Bin(wall_height=-1)
    with pytest.raises(InvalidInputError, match="inner_width"):
        Bin(inner_width=True)
    with pytest.raises(FileNotFoundError, match="root"):
        SimDataset("/nonexistent/dataset")
    # Raw AttributeErrors / TypeErrors deep inside before.
    rng = np.random.default_rng(0)
    for kw, named in [({"rng": 0}, "`rng` must be a numpy Generator"), ({"rig": "x"}, "`rig` must be a Rig"), ({"bin": (400, 300)}, "`bin` must be a Bin"),
                      ({"material": ["resin"]}, "`material`"), ({"lights": None}, "`lights`"), ({"lights": "AB"}, "`lights`"),
                      ({"lights": ("A", "A")}, "names a condition more than once")]:
        with pytest.raises(InvalidInputError, match=named):
            simulate_scene(l_bracket(), 2, **{"rng": rng, **kw})


def test_default_rig_extrinsic_is_a_few_cm():
    rig = default_rig()
    t = np.linalg.norm(rig.T_cam_sensor[:3, 3])
    assert 30 < t < 100
    assert np.allclose(look_at(np.array([0, 0, 1.0]), np.zeros(3), up=np.array([0, 1.0, 0]))[:3, 2], [0, 0, -1])


def test_ridges_show_in_the_image_but_not_in_the_sensor_depth():
    """The paper's Object 1 effect: 3 mm ridges are edges in the well-lit 2D image, but the
    3D sensor measures little of their height, while it measures the parts' surfaces well."""
    import cv2

    from ppf_meam.mesh import crease_edges
    from ppf_meam.parts import ridged_plate

    part = ridged_plate()
    sc = simulate_scene(part, 6, rng=np.random.default_rng(11), lights=("A", "C"), num_threads=2)
    p, _ = crease_edges(part, min_angle_deg=30.0, spacing=0.5)
    top = part.bounds[1, 2]
    ridge = p[np.abs(p[:, 2] - top) < 1e-3]
    verts, tris, inst = sc.pile.world_triangles()
    world = ray_scene(verts, tris, inst)

    def seen(points_model, camera, T):
        w = points_model @ T[:3, :3].T + T[:3, 3]
        eye = camera.T_world_cam[:3, 3]
        to = eye - w
        d = np.linalg.norm(to, axis=1)
        ok = ~world.occluded((w + to / d[:, None] * 0.3).astype(np.float32), (to / d[:, None]).astype(np.float32), (d - 1.0).astype(np.float32), 0)
        return w[ok]

    # 2D: ridge edges on Canny edges (+-2 px) of A, and far fewer under C.
    kernel = np.ones((5, 5), np.uint8)
    hits = {}
    for light in "AC":
        edges = cv2.dilate(cv2.Canny(sc.images[light], 50, 100), kernel) > 0
        uv = np.concatenate([sc.rig.camera.project(seen(ridge, sc.rig.camera, T))[0] for T in sc.pile.poses])
        uv = np.round(uv).astype(int)
        ok = (uv[:, 0] >= 0) & (uv[:, 0] < 1280) & (uv[:, 1] >= 0) & (uv[:, 1] < 1024)
        hits[light] = edges[uv[ok, 1], uv[ok, 0]].mean()
        assert ok.sum() > 200
    assert hits["A"] > 0.7, hits
    assert hits["C"] < 0.5 * hits["A"], hits

    # 3D: the measured ridge height, as a share of the true 3 mm, at visible ridge-top edges.
    sensor = sc.rig.sensor
    T_s = sensor.T_cam_world
    ratios = []
    for T in sc.pile.poses:
        n_w = T[:3, :3] @ np.array([0.0, 0.0, 1.0])
        if n_w[2] < 0.5:  # plates lying face-down or on edge show no ridge-top to the sensor
            continue
        pts = seen(ridge, sensor, T)
        uv, _ = sensor.project(pts)
        uv = np.round(uv).astype(int)
        ok = (uv[:, 0] >= 0) & (uv[:, 0] < sensor.width) & (uv[:, 1] >= 0) & (uv[:, 1] < sensor.height)
        pts, uv = pts[ok], uv[ok]
        z_meas = sc.cloud[uv[:, 1], uv[:, 0], 2]
        ps = pts @ T_s[:3, :3].T + T_s[:3, 3]
        n_s = T_s[:3, :3] @ n_w
        ray = ps / np.linalg.norm(ps, axis=1, keepdims=True)
        base = ps - 3.0 * n_s
        t_plane = (base @ n_s) / (ray @ n_s)
        z_plane = t_plane * ray[:, 2]
        good = np.isfinite(z_meas)
        ratios.append(((z_plane - z_meas) / (z_plane - ps[:, 2]))[good])
    r = np.concatenate(ratios)
    assert len(r) > 50
    assert np.median(r) < 0.35, np.median(r)
    # The surfaces themselves: cloud points of each part lie on its true surface.
    from scipy.spatial import cKDTree

    dists = []
    for i, T in enumerate(sc.T_sensor_model):
        on = (sc.mask_sensor == i) & np.isfinite(sc.cloud).all(axis=2)
        if on.sum() < 20:
            continue
        surf, _ = trimesh.sample.sample_surface_even(part, 20000, seed=0)
        dists.append(cKDTree(surf @ T[:3, :3].T + T[:3, 3]).query(sc.cloud[on])[0])
    assert np.median(np.concatenate(dists)) < 1.0


def test_simulate_cli_writes_a_readable_dataset(tmp_path):
    import subprocess
    import sys

    out = tmp_path / "bins"
    r = subprocess.run(
        [sys.executable, "-m", "ppf_meam.cli", "simulate", "--part", "drilled_block", "--scenes", "1", "--parts", "3", "--lights", "A,D", "--out", str(out), "--seed", "2"],
        capture_output=True, text=True, timeout=600,
    )
    assert r.returncode == 0, r.stderr
    ds = SimDataset(out)
    assert len(ds) == 1 and ds.info["part"] == "drilled_block" and set(ds[0].images) == {"A", "D"}
    assert ds.part_mesh().is_watertight
    mesh = tmp_path / "part.stl"
    l_bracket().export(mesh)
    r = subprocess.run([sys.executable, "-m", "ppf_meam.cli", "simulate", "--part", str(mesh), "--out", str(tmp_path / "x")], capture_output=True, text=True)
    assert r.returncode == 2 and "--units" in r.stderr


def test_open_meshes_are_warned_about(caplog):
    open_box = trimesh.creation.box(extents=(30, 20, 10))
    open_box.update_faces(np.arange(len(open_box.faces)) != 0)
    with caplog.at_level(logging.WARNING):
        drop_parts(open_box, 1, rng=np.random.default_rng(0))
        drop_parts(open_box, 1, rng=np.random.default_rng(1))  # the same mesh again: said once
    assert caplog.text.count("not watertight") == 1


@pytest.mark.parametrize("rel, units", [("ipd_models/models/obj_000004.ply", "mm"), ("tless_models/obj_05.stl", "mm")])
def test_cad_models_from_the_shared_data_can_be_piled_and_rendered(rel, units):
    from ppf_meam.mesh import load_mesh

    from .conftest import data_dir

    folder, name = rel.split("/", 1)
    mesh = load_mesh(data_dir(folder) / name, units=units)
    sc = simulate_scene(mesh, 4, rng=np.random.default_rng(0), lights=("A",), num_threads=2)
    assert sc.pile.n_parts == 4
    for i in range(4):
        if sc.visib_camera[i] > 0.1:
            assert (sc.mask_camera == i).any()
    assert np.isfinite(sc.cloud).all(axis=2).mean() > 0.5


def test_a_bop_models_folders_symmetries_go_into_the_dataset(tmp_path):
    # A mesh file in a BOP models folder brings its models_info.json entry's symmetries, and
    # `ppf-meam simulate` writes them into dataset.json, where the evaluation takes them.
    import json
    import subprocess
    import sys

    from ppf_meam.evaluation import symmetry_transforms
    from ppf_meam.mesh import bop_symmetries

    folder = tmp_path / "models"
    folder.mkdir()
    l_bracket().export(folder / "obj_000003.ply")
    flip = [-1.0, 0, 0, 0, 0, -1.0, 0, 0, 0, 0, 1.0, 0, 0, 0, 0, 1.0]
    (folder / "models_info.json").write_text(json.dumps({"3": {"diameter": 70.0, "symmetries_discrete": [flip]}, "4": {"symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]}}))
    assert bop_symmetries(folder / "obj_000003.ply") == {"symmetries_discrete": [flip]}
    assert bop_symmetries(folder / "obj_000004.ply") == {"symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]}
    assert bop_symmetries(folder / "obj_000009.ply") == {} and bop_symmetries(tmp_path / "part.ply") == {}
    r = subprocess.run(
        [sys.executable, "-m", "ppf_meam.cli", "simulate", "--part", str(folder / "obj_000003.ply"), "--units", "mm", "--scenes", "1", "--parts", "2", "--lights", "A", "--out", str(tmp_path / "bins")],
        capture_output=True, text=True, timeout=600,
    )
    assert r.returncode == 0, r.stderr
    ds = SimDataset(tmp_path / "bins")
    assert ds.info["symmetries_discrete"] == [flip] and len(symmetry_transforms(ds.info)) == 2
    # Continuous ones too; and bad ones are refused before a scene is simulated.
    ds = simulate_dataset(l_bracket(), tmp_path / "c", part_name="x", scenes=1, parts_per_scene=2, lights=("A",), symmetries=bop_symmetries(folder / "obj_000004.ply"))
    assert ds.info["symmetries_continuous"] == [{"axis": [0.0, 0.0, 1.0], "offset": [0.0, 0.0, 0.0]}] and len(symmetry_transforms(ds.info)) == 360
    for bad in ({"symmetries_discrete": [[1.0, 0.0]]}, {"symmetries_continuous": [{"offset": [0, 0, 0]}]}, {"symmetries_discrete": [[float("nan")] * 16]}, {"turns": []}, [flip]):
        with pytest.raises(InvalidInputError, match="symmetries"):
            simulate_dataset(l_bracket(), tmp_path / "bad", part_name="x", scenes=1, symmetries=bad)
    assert not (tmp_path / "bad").exists()
    (folder / "models_info.json").write_text("{not json")
    with pytest.raises(InvalidInputError, match="models_info.json"):
        bop_symmetries(folder / "obj_000003.ply")


def test_a_damaged_or_mixed_up_dataset_is_refused_by_file_and_entry(tmp_path):
    import json
    import shutil

    import cv2

    root = tmp_path / "d"
    simulate_dataset(l_bracket(), root, part_name="l_bracket", scenes=2, parts_per_scene=2, lights=("A",), seed=1, num_threads=2)
    old_image = (root / "scenes" / "000000" / "image_A.png").read_bytes()
    # Simulated again into the same folder, with fewer scenes: none of the old ones stay.
    ds = simulate_dataset(l_bracket(), root, part_name="l_bracket", scenes=1, parts_per_scene=2, lights=("A",), seed=2, num_threads=2)
    assert len(ds) == 1 and sorted(p.name for p in (root / "scenes").iterdir()) == ["000000"]
    assert (root / "scenes" / "000000" / "image_A.png").read_bytes() != old_image
    shutil.copytree(root / "scenes" / "000000", root / "scenes" / "000000 copy")  # not a scene folder's name
    assert len(SimDataset(root)) == 1
    shutil.copytree(root / "scenes" / "000000", root / "scenes" / "000003")
    with pytest.raises(InvalidInputError, match=r"lists 1 scenes, .* holds 2 scene folders .*mixed with another dataset"):
        SimDataset(root)
    shutil.rmtree(root / "scenes" / "000003")

    info_file = root / "dataset.json"
    info = json.loads(info_file.read_text())
    for damaged, match in ((b"{", "not valid JSON"), (b"[]", "holds format 'a JSON list'"),
                           (json.dumps({k: v for k, v in info.items() if k != "lights"}).encode(), "must name its light conditions")):
        info_file.write_bytes(damaged)
        with pytest.raises(InvalidInputError, match=match):
            SimDataset(root)
    info_file.write_text(json.dumps(info))

    scene = root / "scenes" / "000000"
    files = {name: (scene / name).read_bytes() for name in ("gt.json", "cloud.npy", "mask_sensor.png")}
    gt = json.loads(files["gt.json"])
    for name, data, match in (
        ("gt.json", json.dumps(gt[:1]), r"mask_\w+\.png marks instance 1, gt.json has 1"),
        ("gt.json", json.dumps([{**gt[0], "T_sensor_model": np.diag([3.0, 3, 3, 1]).tolist()}, gt[1]]), "instance 0: `T_sensor_model` must be a 4x4 rigid transform"),
        ("gt.json", json.dumps([gt[0], {k: v for k, v in gt[1].items() if k != "T_cam_model"}]), "instance 1 has no T_cam_model"),
        ("gt.json", json.dumps([{**gt[0], "visib_sensor": float("nan")}, gt[1]]), "visib_sensor, a visible fraction in"),
        ("gt.json", json.dumps({"instances": gt}), "must be a list of instances"),
        ("cloud.npy", None, r"cloud.npy is 100 x 100, camera.json's sensor 640 x 512"),
        ("mask_sensor.png", None, r"mask_sensor.png must be a 640 x 512 16-bit one-channel mask"),
    ):
        if name == "cloud.npy":
            np.save(scene / name, np.zeros((100, 100, 3), np.float32))
        elif name == "mask_sensor.png":
            cv2.imwrite(str(scene / name), np.zeros((512, 640, 3), np.uint8))
        else:
            (scene / name).write_text(data)
        with pytest.raises(InvalidInputError, match=match):
            SimDataset(root)[0]
        (scene / name).write_bytes(files[name])
    assert len(SimDataset(root)[0].T_sensor_model) == 2
