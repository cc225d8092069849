"""Edge refinement (sixd_infer.edges): contours against analytic silhouettes, the refinement against
known poses on drawn and real images, the bundle's meshes and the wiring through predict / bop."""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import trimesh

from sixd_infer import edges
from sixd_infer.errors import SixdError
from sixd_infer.pnp import project

from conftest import REPO

K = np.array([[600.0, 0, 320], [0, 600.0, 240], [0, 0, 1]])
LMO8 = REPO / "sixd_infer" / "bundles" / "lmo8"


def rot(axis, deg):
    return cv2.Rodrigues(np.asarray(axis, float).reshape(3, 1) / np.linalg.norm(axis) * np.radians(deg))[0]


def draw(mesh: trimesh.Trimesh, R, t, seed=0, size=(480, 640), ss=4):
    """A drawn photo: the mesh's faces filled far to near (painter's order), flat Lambert shading
    under a light from the camera's upper left, on a smoothed noise background; drawn ss times
    larger and averaged down (pixel u of the photo is ss u + (ss - 1) / 2 there)."""
    rng = np.random.default_rng(seed)
    bg = cv2.GaussianBlur(rng.uniform(40, 200, (*size, 3)).astype(np.float32), (0, 0), 6)
    big = cv2.resize(np.clip(bg, 0, 255).astype(np.uint8), (size[1] * ss, size[0] * ss), interpolation=cv2.INTER_NEAREST)
    X = mesh.vertices @ R.T + t
    p = project(mesh.vertices, R, t, K) * ss + (ss - 1) / 2
    n = mesh.face_normals @ R.T
    shade = np.clip(n @ np.array([-0.4, -0.5, -0.77]), 0.15, 1.0)
    vis = np.einsum("ij,ij->i", n, mesh.triangles_center @ R.T + t) < 0
    for f in np.argsort(-X[mesh.faces].mean(1)[:, 2]):
        if vis[f]:
            c = (np.array([220.0, 170, 60]) * shade[f]).tolist()
            cv2.fillConvexPoly(big, np.round(p[mesh.faces[f]] * 16).astype(np.int32), c, lineType=cv2.LINE_8, shift=4)
    return cv2.resize(big, (size[1], size[0]), interpolation=cv2.INTER_AREA)


def test_edge_model_pairs_the_faces_that_share_an_edge_as_trimesh_does():
    mesh = trimesh.creation.icosphere(subdivisions=2)
    m = edges.EdgeModel.from_mesh(mesh.vertices, mesh.faces)
    ours = {tuple(sorted(p)) for p in m.adjacency}
    assert ours == {tuple(sorted(p)) for p in mesh.face_adjacency}
    for (a, b), (u, v) in zip(m.adjacency, m.adjacency_edges):      # the shared edge is in both faces
        assert {u, v} <= set(mesh.faces[a]) and {u, v} <= set(mesh.faces[b])
    assert np.allclose(m.face_normals, mesh.face_normals, atol=1e-9)
    with pytest.raises(SixdError, match="vertices"):
        edges.EdgeModel.from_mesh(mesh.vertices, mesh.faces + len(mesh.vertices))


def test_contour_points_lie_on_a_spheres_analytic_silhouette_with_outward_normals():
    """A sphere of radius r at distance d on the optical axis projects to a circle of radius
    f r / sqrt(d^2 - r^2) px about the principal point."""
    r, d = 50.0, 600.0
    mesh = trimesh.creation.icosphere(subdivisions=4, radius=r)
    m = edges.EdgeModel.from_mesh(mesh.vertices, mesh.faces)
    X, p, nrm = edges.contour_points(m, np.eye(3), np.array([0, 0, d]), K)
    assert len(p) > 100
    radial = p - K[:2, 2]
    rho = np.linalg.norm(radial, axis=1)
    expect = K[0, 0] * r / np.sqrt(d * d - r * r)
    assert np.abs(rho - expect).max() < 0.01 * expect          # the faceted sphere: within 1 %
    assert np.min(np.einsum("ij,ij->i", nrm, radial / rho[:, None])) > 0.95
    assert np.allclose(np.linalg.norm(X, axis=1), r, rtol=0.01)
    assert edges.contour_points(m, np.eye(3), np.array([0, 0, -d]), K) is None     # behind the camera


def test_edge_offsets_find_a_drawn_edge_and_ignore_a_perpendicular_one():
    img = np.full((100, 100, 3), 40, np.uint8)
    img[:, 60:] = 200                                   # a vertical edge at x = 59.5
    g = edges.image_gradients(img)
    p = np.array([[55.0, 50.0], [55.0, 20.0]])
    off, strength = edges.edge_offsets(g, p, np.array([[1.0, 0.0], [1.0, 0.0]]), 8)
    assert np.all(np.abs(off - 4.5) <= 0.5) and np.all(strength > 0)
    off, strength = edges.edge_offsets(g, p, np.array([[0.0, 1.0], [0.0, 1.0]]), 8)   # normal along the edge
    assert np.all(strength == 0)


def reprojection_px(m, R, t, R_gt, t_gt) -> float:
    """Mean distance px between the mesh's vertices projected at two poses."""
    return float(np.linalg.norm(project(m.vertices, R, t, K) - project(m.vertices, R_gt, t_gt, K),
                                axis=1).mean())


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_refine_pose_recovers_a_drawn_box_from_a_perturbed_pose(seed):
    """A box drawn at a known pose (drawn 4x larger and averaged down, so its edges lie where the
    projection says); the pose perturbed by 5 degrees, 4 % in depth and a few px sideways: the depth
    comes back to within 1 %, the centre's projection to within 1 px, the mesh's projection
    nearer the truth, and the edge score rises. (A silhouette fixes the rotation only in part: a
    few degrees about some axes barely change a box's outline.)"""
    rng = np.random.default_rng(seed)
    mesh = trimesh.creation.box(extents=[90.0, 60.0, 40.0])
    mesh = trimesh.Trimesh(*trimesh.remesh.subdivide_to_size(mesh.vertices, mesh.faces, 12.0))
    R = rot([1, 0, 0], 35) @ rot([0, 1, 0], 40) @ rot([0, 0, 1], rng.uniform(0, 360))
    t = np.array([rng.uniform(-60, 60), rng.uniform(-40, 40), 650.0])
    img = draw(mesh, R, t, seed)
    m = edges.EdgeModel.from_mesh(mesh.vertices, mesh.faces)
    R1 = rot(rng.normal(size=3), 5.0) @ R
    t1 = t * 1.04 + np.array([3.0, -2.0, 0])
    res = edges.refine_pose(m, edges.image_gradients(img, edges.pose_region(m, K, R1, t1)), K, R1, t1)
    assert res.accepted and res.score_after > res.score_before
    e0, e1 = reprojection_px(m, R1, t1, R, t), reprojection_px(m, res.R, res.t, R, t)
    assert e1 < 1.6 and e1 < e0 / 2, (e0, e1)
    assert abs(res.t[2] / t[2] - 1) < 0.01, res.t - t
    c0, c1 = project(np.array([t, res.t]), np.eye(3), np.zeros(3), K)
    assert np.linalg.norm(c1 - c0) < 1.0
    ang = np.degrees(np.arccos(np.clip((np.trace(res.R.T @ R) - 1) / 2, -1, 1)))
    assert ang <= 5.1, ang
    # at the true pose the refinement stays there
    still = edges.refine_pose(m, edges.image_gradients(img), K, R, t)
    assert reprojection_px(m, still.R, still.t, R, t) < 0.5


def test_refine_pose_keeps_the_input_where_it_finds_nothing_better():
    mesh = trimesh.creation.box(extents=[90.0, 60.0, 40.0])
    m = edges.EdgeModel.from_mesh(mesh.vertices, mesh.faces)
    blank = np.full((480, 640, 3), 128, np.uint8)            # no edges at all
    R, t = rot([1, 2, 3], 40), np.array([0, 0, 600.0])
    res = edges.refine_pose(m, edges.image_gradients(blank), K, R, t)
    assert not res.accepted and np.array_equal(res.R, R) and np.array_equal(res.t, t)
    res = edges.refine_pose(m, edges.image_gradients(blank), K, R, np.array([0, 0, -600.0]))
    assert not res.accepted and res.steps == 0


def shipped_edge_model(obj_id: int):
    e = json.loads((LMO8 / "manifest.json").read_text()).get("edges")
    if not e:
        pytest.skip("the shipped lmo8 has no edge models")
    return edges.load_edge_model(LMO8 / e["models"][str(obj_id)]["file"])


def test_refine_pose_brings_perturbed_gt_poses_back_on_real_lmo_photographs(lmo_root):
    """Real photographs, independent truth: the GT poses of the well-visible targets of 5 LM-O
    images, pushed 4 % too far (the network's typical depth error), refined with the shipped
    meshes: the median depth error halves (measured: 3.9 -> 2.0 %), and 70 % of them come nearer."""
    from sixd_infer.bop import BopDataset
    ds = BopDataset(lmo_root)
    gt = json.loads((lmo_root / "test" / "000002" / "scene_gt.json").read_text())
    cam = json.loads((lmo_root / "test" / "000002" / "scene_camera.json").read_text())
    before, after = [], []
    for im in sorted(gt, key=int)[:5]:
        img = cv2.cvtColor(cv2.imread(str(ds.image_path(2, int(im)))), cv2.COLOR_BGR2RGB)
        Kc = np.array(cam[im]["cam_K"]).reshape(3, 3)
        for a in gt[im]:
            if a["obj_id"] not in (1, 5, 6, 9, 12):          # the objects LM-O hides least in scene 2
                continue
            R, t = np.array(a["cam_R_m2c"]).reshape(3, 3), np.array(a["cam_t_m2c"])
            m = shipped_edge_model(a["obj_id"])
            t1 = t * 1.04
            res = edges.refine_pose(m, edges.image_gradients(img, edges.pose_region(m, Kc, R, t1)), Kc, R, t1)
            before.append(abs(np.log(t1[2] / t[2])))
            after.append(abs(np.log(res.t[2] / t[2])))
    assert len(after) >= 15
    assert np.median(after) < 0.025 and np.mean(np.array(after) < np.array(before)) >= 0.7, (
        np.round(after, 3))


def test_the_shipped_bundle_carries_its_meshes_checked_by_sha256(tmp_path):
    import shutil
    from sixd_infer.bundle import load_bundle
    e = json.loads((LMO8 / "manifest.json").read_text()).get("edges")
    if not e:
        pytest.skip("the shipped lmo8 has no edge models")
    b = load_bundle(LMO8)
    assert b.manifest.edges["refine"] is True and set(b.manifest.edges["models"]) == {str(o) for o in b.obj_ids}
    for rec in b.manifest.edges["models"].values():
        m = edges.load_edge_model(LMO8 / rec["file"])
        assert len(m.faces) == rec["faces"] and 1000 <= len(m.faces) <= 5000
    bad = tmp_path / "lmo8"
    shutil.copytree(LMO8, bad)
    f = bad / e["models"]["9"]["file"]
    f.write_bytes(f.read_bytes() + b"x")
    with pytest.raises(SixdError, match="sha256"):
        load_bundle(bad)
    d = json.loads((bad / "manifest.json").read_text())
    d["edges"]["models"]["99"] = d["edges"]["models"]["9"]
    (bad / "manifest.json").write_text(json.dumps(d))
    with pytest.raises(SixdError, match="edges.models"):
        load_bundle(bad)


def test_configure_adds_edge_models_and_turns_the_refinement_off_and_on(tmp_path, lmo_root):
    pytest.importorskip("fast_simplification")
    import shutil
    from typer.testing import CliRunner
    from sixd_cli.main import app
    from sixd_infer.bundle import read_manifest
    b = tmp_path / "b"
    shutil.copytree(LMO8, b)
    for f in b.glob("edges_*.npz"):
        f.unlink()
    d = json.loads((b / "manifest.json").read_text())
    d.pop("edges", None)
    (b / "manifest.json").write_text(json.dumps(d))
    r = CliRunner().invoke(app, ["configure", str(b), "--no-refine"])
    assert r.exit_code != 0 and "no edge models" in r.output
    r = CliRunner().invoke(app, ["configure", str(b), "--edge-models", str(lmo_root / "models"), "--edge-faces", "800"])
    assert r.exit_code == 0, r.output
    m = read_manifest(b)
    assert m.edges["refine"] and all(600 <= v["faces"] <= 800 for v in m.edges["models"].values())
    r = CliRunner().invoke(app, ["configure", str(b), "--no-refine"])
    assert r.exit_code == 0 and read_manifest(b).edges["refine"] is False
    r = CliRunner().invoke(app, ["configure", str(b), "--edge-models", str(tmp_path / "none")])
    assert r.exit_code != 0 and "--edge-models" in r.output and "Traceback" not in r.output


def test_predict_refines_by_default_and_not_with_no_refine(lmo_root, tmp_path):
    """The wiring: the shipped example through the public command, with and without --no-refine,
    both within 0.1 d of the truth; the JSON says what the refinement did."""
    from typer.testing import CliRunner
    from sixd_cli.main import app
    from sixd_infer.bop import load_model_points, load_models_info
    from sixd_infer.metrics import add_or_adds
    if not json.loads((LMO8 / "manifest.json").read_text()).get("edges"):
        pytest.skip("the shipped lmo8 has no edge models")
    ex = REPO / "examples" / "eggbox"
    gt = json.loads((ex / "gt.json").read_text())
    pts = load_model_points(lmo_root / "models" / "obj_000010.ply")
    info = load_models_info(lmo_root / "models" / "models_info.json")[10]
    out = {}
    for flag in ([], ["--no-refine"]):
        o = tmp_path / f"p{len(flag)}.json"
        r = CliRunner().invoke(app, ["predict", str(ex / "000000.png"), "--obj", "eggbox", "--camera",
                                     str(ex / "camera.json"), "--bbox", ",".join(map(str, gt["bbox"])),
                                     "--out", str(o), *flag])
        assert r.exit_code == 0, r.output
        assert ("silhouette on edges" in r.output) == (not flag)      # the printed table says what it did
        out[len(flag)] = json.loads(o.read_text())
        err = add_or_adds(np.array(out[len(flag)]["R"]).reshape(3, 3), np.array(out[len(flag)]["t"]),
                          np.array(gt["R"]).reshape(3, 3), np.array(gt["t"]), pts, True)
        assert err < 0.1 * info.diameter
    assert out[0]["refine"]["steps"] > 0 and "refine" in out[0]["timings_ms"]
    assert out[1]["refine"] is None and "refine" not in out[1]["timings_ms"]
    assert out[0]["keypoints_2d"] == out[1]["keypoints_2d"]      # the network's keypoints, either way
    if out[0]["refine"]["accepted"]:
        assert out[0]["t"] != out[1]["t"]


def test_refine_on_a_bundle_without_meshes_is_a_one_line_error(tiny_bundle):
    from typer.testing import CliRunner
    from sixd_cli.main import app
    ex = REPO / "examples" / "eggbox"
    r = CliRunner().invoke(app, ["predict", str(ex / "000000.png"), "--model", str(tiny_bundle), "--camera",
                                 str(ex / "camera.json"), "--bbox", "10,280,140,145", "--refine"])
    assert r.exit_code != 0 and "no edge models" in r.output and "Traceback" not in r.output
