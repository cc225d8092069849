"""Synthetic generator tests: BOP schema, masks vs gt_info, reprojection vs bbox, reproducibility."""

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from sixd_infer.errors import SixdError
from sixd_models.render import load_mesh
from sixd_models.synth import LMO_K, generate, random_rotation

MODELS = "/work/shared/data/lmo/models"


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    out = tmp_path_factory.mktemp("synth")
    res = generate(MODELS, [9, 1], 4, out, seed=3, objects_per_image=(1, 3), n_distractors=(1, 3))
    return out, res


def load(path):
    with open(path) as f:
        return json.load(f)


def test_layout_and_schema(scene):
    out, res = scene
    sd = out / "train" / "000000"
    assert res["n_images"] == 4 and res["scene_dir"] == str(sd)
    cam = load(out / "camera.json")
    assert cam["width"] == 640 and cam["height"] == 480 and cam["depth_scale"] == 1.0
    assert cam["fx"] == pytest.approx(572.4114) and cam["cy"] == pytest.approx(242.04899)
    sc, gt, info = load(sd / "scene_camera.json"), load(sd / "scene_gt.json"), load(sd / "scene_gt_info.json")
    assert sorted(sc) == sorted(gt) == sorted(info) == ["0", "1", "2", "3"]
    n = 0
    for k in gt:
        np.testing.assert_allclose(np.array(sc[k]["cam_K"]).reshape(3, 3), LMO_K)
        assert sc[k]["depth_scale"] == 1.0
        assert len(gt[k]) == len(info[k]) and 1 <= len(gt[k]) <= 3
        for g, i in zip(gt[k], info[k]):
            assert g["obj_id"] in (1, 9)
            R = np.array(g["cam_R_m2c"]).reshape(3, 3)
            np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)
            assert np.linalg.det(R) == pytest.approx(1.0)
            assert 400 < g["cam_t_m2c"][2] < 1400
            assert set(i) >= {"bbox_obj", "bbox_visib", "px_count_all", "px_count_visib", "visib_fract"}
        n += len(gt[k])
    assert res["n_instances"] == n
    rgb = cv2.imread(str(sd / "rgb" / "000000.png"), cv2.IMREAD_UNCHANGED)
    depth = cv2.imread(str(sd / "depth" / "000000.png"), cv2.IMREAD_UNCHANGED)
    assert rgb.shape == (480, 640, 3) and rgb.dtype == np.uint8
    assert depth.shape == (480, 640) and depth.dtype == np.uint16


def test_masks_match_gt_info_and_depth(scene):
    out, _ = scene
    sd = out / "train" / "000000"
    gt, info = load(sd / "scene_gt.json"), load(sd / "scene_gt_info.json")
    for k in gt:
        depth = cv2.imread(str(sd / "depth" / f"{int(k):06d}.png"), cv2.IMREAD_UNCHANGED).astype(float)
        masks = [cv2.imread(str(sd / "mask_visib" / f"{int(k):06d}_{j:06d}.png"), cv2.IMREAD_UNCHANGED) > 0
                 for j in range(len(gt[k]))]
        for j, (g, i) in enumerate(zip(gt[k], info[k])):
            m = masks[j]
            assert m.sum() == i["px_count_visib"]
            assert 0.0 <= i["visib_fract"] <= 1.0 and i["px_count_visib"] <= i["px_count_all"]
            assert i["visib_fract"] == pytest.approx(i["px_count_visib"] / max(i["px_count_all"], 1))
            if m.any():
                ys, xs = np.nonzero(m)
                assert i["bbox_visib"] == [xs.min(), ys.min(), xs.max() - xs.min() + 1, ys.max() - ys.min() + 1]
                # masked depth: the object's own surface, within its bounding sphere around the centre
                assert (depth[m] > 0).all()
                assert np.abs(depth[m] - g["cam_t_m2c"][2]).max() < 200
            for j2 in range(j):  # visible masks are disjoint
                assert not (m & masks[j2]).any()


def test_reprojection_inside_bbox_obj(scene):
    out, _ = scene
    sd = out / "train" / "000000"
    gt, info, sc = load(sd / "scene_gt.json"), load(sd / "scene_gt_info.json"), load(sd / "scene_camera.json")
    meshes = {o: load_mesh(f"{MODELS}/obj_{o:06d}.ply") for o in (1, 9)}
    for k in gt:
        K = np.array(sc[k]["cam_K"]).reshape(3, 3)
        for g, i in zip(gt[k], info[k]):
            R, t = np.array(g["cam_R_m2c"]).reshape(3, 3), np.array(g["cam_t_m2c"])
            v = meshes[g["obj_id"]].vertices.astype(np.float64)
            uv = cv2.projectPoints(v, cv2.Rodrigues(R)[0], t, K, None)[0].reshape(-1, 2)
            x, y, w, h = i["bbox_obj"]
            assert w > 0 and h > 0
            assert uv[:, 0].min() >= x - 1.5 and uv[:, 0].max() <= x + w + 0.5
            assert uv[:, 1].min() >= y - 1.5 and uv[:, 1].max() <= y + h + 0.5
            # and the bbox is tight: within 2 px of the projected-vertex extent
            assert abs(uv[:, 0].min() - x) <= 2 and abs(uv[:, 0].max() - (x + w - 1)) <= 2


def test_same_seed_same_images(scene, tmp_path):
    out, _ = scene
    generate(MODELS, [9, 1], 2, tmp_path / "a", seed=3, objects_per_image=(1, 3), n_distractors=(1, 3))
    generate(MODELS, [9, 1], 2, tmp_path / "b", seed=4, objects_per_image=(1, 3), n_distractors=(1, 3))
    for im in ("000000", "000001"):
        ref = (out / "train/000000/rgb" / f"{im}.png").read_bytes()
        assert (tmp_path / "a/train/000000/rgb" / f"{im}.png").read_bytes() == ref  # prefix of the same run
        assert (tmp_path / "b/train/000000/rgb" / f"{im}.png").read_bytes() != ref
    assert load(tmp_path / "a/train/000000/scene_gt.json")["1"] == load(out / "train/000000/scene_gt.json")["1"]


def test_numpy_backend_runs(tmp_path):
    res = generate(MODELS, [9], 1, tmp_path, seed=0, backend="numpy", n_distractors=(0, 0))
    info = load(tmp_path / "train/000000/scene_gt_info.json")["0"][0]
    assert res["n_images"] == 1 and info["visib_fract"] == pytest.approx(1.0) and info["px_count_all"] > 100


def test_random_rotation_uniform():
    rng = np.random.default_rng(0)
    Rs = np.stack([random_rotation(rng) for _ in range(2000)])
    np.testing.assert_allclose(np.einsum("nij,nkj->nik", Rs, Rs), np.broadcast_to(np.eye(3), Rs.shape), atol=1e-9)
    assert np.abs(Rs.mean(0)).max() < 0.05  # E[R] = 0 for the Haar measure


def test_bad_input(tmp_path):
    with pytest.raises(SixdError, match="not found"):
        generate(tmp_path, [9], 1, tmp_path / "o")
    with pytest.raises(SixdError):
        generate(MODELS, [], 1, tmp_path / "o")
    with pytest.raises(SixdError):
        generate(MODELS, [9], 1, tmp_path / "o", dist_range_mm=(0, 10))


def test_test_split_files_match_the_ground_truth(tmp_path):
    """A generated test split has targets and GT-box detections that the BOP reader accepts."""
    from sixd_infer.bop import BopDataset, load_detections
    from sixd_models.synth import generate, write_test_files
    models = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "lmo" / "models"
    if not models.is_dir():
        pytest.skip("LM-O models not found")
    generate(models, [9], 3, tmp_path, seed=11, backend="numpy", split="test", n_distractors=(0, 0))
    c = write_test_files(tmp_path, models)
    ds = BopDataset(tmp_path)
    tg = ds.targets()
    dets = load_detections(tmp_path / "detections_gt.json")
    assert len(tg) == c["n_targets"] == 3
    info = json.loads((tmp_path / "test" / "000000" / "scene_gt_info.json").read_text())
    for t in tg:
        (d,) = dets[(t.scene_id, t.im_id)]
        assert list(d.bbox) == info[str(t.im_id)][0]["bbox_visib"]
        assert len(ds.gt(t.scene_id, t.im_id, 9)) == 1
    assert ds.object_info(9).diameter > 100
    # the same boxes with Mask R-CNN-like masks: the visible mask at 28x28 in its box, near the GT mask
    masked = load_detections(tmp_path / "detections_gt_masks.json")
    for t in tg:
        (d,), (m,) = dets[(t.scene_id, t.im_id)], masked[(t.scene_id, t.im_id)]
        assert m.bbox == d.bbox and m.mask is not None and d.mask is None
        gt = cv2.imread(str(tmp_path / "test" / "000000" / "mask_visib" / f"{t.im_id:06d}_000000.png"), 0) > 127
        got = m.mask.decode()
        x, y, w, h = (int(v) for v in d.bbox)
        assert not got[:, :x].any() and not got[:y].any() and not got[:, x + w:].any() and not got[y + h:].any()
        assert (got & gt).sum() / (got | gt).sum() > 0.85 and (got != gt).any()    # coarser, not the same


def test_background_extraction_keeps_only_sample_photos(tmp_path):
    import zipfile
    from sixd_models.backgrounds import extract
    whl = tmp_path / "x.whl"
    with zipfile.ZipFile(whl, "w") as z:
        z.writestr("skimage/data/coffee.png", b"png")
        z.writestr("skimage/data/phantom.png", b"tiny synthetic")
        z.writestr("skimage/data/README.txt", b"text")
        z.writestr("skimage/io/logo.png", b"not data")
    got = extract(whl, tmp_path / "bg")
    assert [p.name for p in got] == ["coffee.png"] and (tmp_path / "bg" / "coffee.png").read_bytes() == b"png"


def test_camera_from_table_maps_the_table_normal_to_the_view():
    """Looking level, the table normal is image-up (-y); looking straight down, it points at the camera."""
    from sixd_models.synth import camera_from_table
    for e, up in ((0.0, [0, -1, 0]), (np.pi / 2, [0, 0, -1]), (np.pi / 6, [0, -np.cos(np.pi / 6), -0.5])):
        R = camera_from_table(e, 0.0)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0)
        np.testing.assert_allclose(R[:, 2], up, atol=1e-12)
    # a roll turns the image about the optical axis: level view, 90 deg roll puts table-up on +-x
    assert abs(camera_from_table(0.0, np.pi / 2)[0, 2]) == pytest.approx(1.0)


def test_tabletop_poses_rest_on_the_table():
    """Upright draws keep model z along the table normal; stable-pose draws put a face of a box on
    the table (one box axis along the normal); uniform draws do not."""
    pytest.importorskip("networkx")            # trimesh's stable poses: a training extra
    import trimesh
    from sixd_models.render import mesh_from_trimesh
    from sixd_models.synth import TabletopPoses
    box = mesh_from_trimesh(trimesh.creation.box((30.0, 50.0, 80.0)), color=(0.5, 0.5, 0.5))
    rng = np.random.default_rng(0)
    upright = TabletopPoses({1: box}, p_upright=1.0, p_uniform=0.0)
    resting = TabletopPoses({1: box}, p_upright=0.0, p_uniform=0.0)
    anywhere = TabletopPoses({1: box}, p_upright=0.0, p_uniform=1.0)
    for _ in range(20):
        cam = upright.camera(rng)
        up = cam[:, 2]
        assert up[2] < 0 and up[1] < 0     # camera above the table, table-up is image-up
        np.testing.assert_allclose(upright.rotation(rng, 1, cam) @ [0, 0, 1], up, atol=1e-9)
        R = resting.rotation(rng, 1, cam)
        assert np.abs(R.T @ up).max() == pytest.approx(1.0, abs=1e-6)
    off = [np.abs(anywhere.rotation(rng, 1, cam).T @ cam[:, 2]).max() for _ in range(50)]
    assert min(off) < 0.9


def test_tabletop_scenes_and_bad_pose_mode(tmp_path):
    pytest.importorskip("networkx")
    res = generate(MODELS, [9, 1], 2, tmp_path, seed=4, objects_per_image=(2, 2), n_distractors=(0, 1),
                   poses="tabletop")
    gt = load(tmp_path / "train/000000/scene_gt.json")
    assert res["n_instances"] == 4 and all(len(v) == 2 for v in gt.values())
    with pytest.raises(SixdError, match="unknown poses"):
        generate(MODELS, [9], 1, tmp_path / "o", poses="sideways")


def _overlaps_an_earlier_target(boxes) -> list[bool]:
    """For each target after the first: does its full-silhouette box (bbox_obj) meet an earlier one's?"""
    def meet(a, b):
        return a[0] < b[0] + b[2] and b[0] < a[0] + a[2] and a[1] < b[1] + b[3] and b[1] < a[1] + a[3]
    return [any(meet(boxes[i], boxes[j]) for j in range(i)) for i in range(1, len(boxes))]


def test_cluster_places_targets_over_each_other_and_zero_changes_nothing(scene, tmp_path):
    kw = dict(seed=3, objects_per_image=(1, 3), n_distractors=(1, 3))
    generate(MODELS, [9, 1], 2, tmp_path / "c0", cluster=0.0, **kw)
    assert (tmp_path / "c0/train/000000/rgb/000001.png").read_bytes() == \
        (scene[0] / "train/000000/rgb/000001.png").read_bytes()      # cluster 0: the images as before
    stats = {}
    for c in (0.0, 1.0):
        generate(MODELS, [9, 1, 5], 8, tmp_path / f"k{c}", seed=5, objects_per_image=(3, 3), n_distractors=(0, 0),
                 cluster=c)
        info = load(tmp_path / f"k{c}/train/000000/scene_gt_info.json")
        over = [o for im in info.values() for o in _overlaps_an_earlier_target([x["bbox_obj"] for x in im])]
        visib = [x["visib_fract"] for im in info.values() for x in im]
        stats[c] = (np.mean(over), np.mean(visib))
    assert stats[1.0][0] >= 0.8 and stats[1.0][0] > stats[0.0][0] + 0.3, stats    # boxes meet
    assert stats[1.0][1] < stats[0.0][1] - 0.05, stats                             # and hide each other
    with pytest.raises(SixdError, match="cluster"):
        generate(MODELS, [9], 1, tmp_path / "o", cluster=1.5)


def test_texture_clutter_is_shading_times_the_photo(tmp_path):
    """_texture_clutter: a clutter object's pixels = its white-albedo shading / 255 x a photo texture;
    other pixels untouched. The only background photo is one flat colour, so the texture is that colour."""
    from sixd_models.render import RenderOutput
    from sixd_models.synth import BackgroundSampler, _texture_clutter
    (tmp_path / "bg").mkdir()
    cv2.imwrite(str(tmp_path / "bg/flat.png"), np.full((50, 80, 3), (40, 120, 200), np.uint8))   # BGR
    bgs = BackgroundSampler(64, 48, tmp_path / "bg", photo_fraction=1.0)
    assert (bgs(np.random.default_rng(0)) == (200, 120, 40)).all()                  # photo_fraction 1: the photo, RGB
    inst = np.full((48, 64), -1, np.int16)
    inst[10:20, 5:30], inst[30:40, 40:60] = 0, 1
    rgb = np.zeros((48, 64, 3), np.uint8)
    rgb[inst == 0], rgb[inst == 1] = 90, 255
    img = np.full((48, 64, 3), 7, np.uint8)
    img[inst >= 0] = rgb[inst >= 0]
    _texture_clutter(np.random.default_rng(1), img, RenderOutput(rgb, np.zeros((48, 64), np.float32), inst), bgs, [1])
    assert (img[inst == 1] == (200, 120, 40)).all()                                 # full shading: the texture
    assert (img[inst == 0] == 90).all() and (img[inst < 0] == 7).all()              # object 0 (a target) untouched
    rgb[inst == 1] = 128
    img[inst == 1] = 128
    _texture_clutter(np.random.default_rng(1), img, RenderOutput(rgb, np.zeros((48, 64), np.float32), inst), bgs, [1])
    assert np.abs(img[inst == 1].astype(int) - np.array([200, 120, 40]) * 128 / 255).max() <= 1


def test_clutter_sits_beside_the_targets_and_zero_changes_nothing(scene, tmp_path):
    kw = dict(seed=3, objects_per_image=(1, 3), n_distractors=(1, 3))
    generate(MODELS, [9, 1], 2, tmp_path / "c0", clutter=(0, 0), photo_fraction=0.5, **kw)
    assert (tmp_path / "c0/train/000000/rgb/000001.png").read_bytes() == \
        (scene[0] / "train/000000/rgb/000001.png").read_bytes()      # clutter 0: the images as before
    generate(MODELS, [9], 3, tmp_path / "k", seed=5, n_distractors=(0, 0), clutter=(4, 4))
    gt, info = load(tmp_path / "k/train/000000/scene_gt.json"), load(tmp_path / "k/train/000000/scene_gt_info.json")
    near = []
    for im in gt:
        assert len(gt[im]) == 1                                        # clutter is not a target
        depth = cv2.imread(str(tmp_path / f"k/train/000000/depth/{int(im):06d}.png"), cv2.IMREAD_UNCHANGED)
        mask = cv2.imread(str(tmp_path / f"k/train/000000/mask_visib/{int(im):06d}_000000.png"), 0) > 0
        assert mask.sum() == info[im][0]["px_count_visib"]
        other = (depth > 0) & ~mask                                    # clutter pixels
        z = gt[im][0]["cam_t_m2c"][2]
        near.append(other.sum() > 200 and 0.6 * z < np.median(depth[other]) < 1.5 * z)
    assert np.mean(near) >= 2 / 3, near
    with pytest.raises(SixdError, match="clutter"):
        generate(MODELS, [9], 1, tmp_path / "o", clutter=(3, 1))
    with pytest.raises(SixdError, match="photo_fraction"):
        generate(MODELS, [9], 1, tmp_path / "o", photo_fraction=2.0)


def test_front_occluders_hide_the_lower_part_and_zero_changes_nothing(scene, tmp_path):
    """occluders=1: every target gets a shape nearer the camera than itself that covers pixels of its
    full silhouette, more of them below its projected centre than above; occluders=0: the images as before."""
    kw = dict(seed=3, objects_per_image=(1, 3), n_distractors=(1, 3))
    generate(MODELS, [9, 1], 2, tmp_path / "o0", occluders=0.0, **kw)
    assert (tmp_path / "o0/train/000000/rgb/000001.png").read_bytes() == \
        (scene[0] / "train/000000/rgb/000001.png").read_bytes()
    generate(MODELS, [8], 4, tmp_path / "f", seed=2, n_distractors=(0, 0), occluders=1.0, min_visib_fract=0.0)
    d = tmp_path / "f/train/000000"
    gt, info, cam = load(d / "scene_gt.json"), load(d / "scene_gt_info.json"), load(tmp_path / "f/camera.json")
    below, hidden = [], []
    for im in gt:
        t = np.array(gt[im][0]["cam_t_m2c"])
        v_c = cam["fy"] * t[1] / t[2] + cam["cy"]
        depth = cv2.imread(str(d / f"depth/{int(im):06d}.png"), cv2.IMREAD_UNCHANGED).astype(float)
        mask = cv2.imread(str(d / f"mask_visib/{int(im):06d}_000000.png"), 0) > 0
        x, y, w, h = info[im][0]["bbox_obj"]
        win = np.zeros_like(mask)
        win[max(y, 0):y + h, max(x, 0):x + w] = True
        front = win & ~mask & (depth > 0) & (depth < t[2])         # nearer than the target, inside its box
        rows = np.nonzero(front)[0]
        below.append(len(rows) > 0 and np.mean(rows > v_c) > 0.5)
        hidden.append(info[im][0]["visib_fract"] < 0.98)
    assert np.mean(below) >= 0.75 and np.mean(hidden) >= 0.75, (below, hidden)
    with pytest.raises(SixdError, match="occluders"):
        generate(MODELS, [9], 1, tmp_path / "x", occluders=1.5)


def test_distractor_meshes_join_the_library_and_none_changes_nothing(scene, tmp_path, monkeypatch):
    """A folder of mesh files: each usable one becomes a centred, unit-extent distractor mesh; unreadable
    and empty files are skipped; the renders change; None leaves the images as before, byte for byte."""
    import trimesh
    from sixd_models.synth import mesh_distractor_library
    d = tmp_path / "meshes" / "sub"
    d.mkdir(parents=True)
    trimesh.creation.torus(major_radius=30.0, minor_radius=10.0).apply_translation([500, 0, 0]).export(d / "torus.stl")
    trimesh.creation.annulus(r_min=5.0, r_max=20.0, height=40.0).export(d.parent / "ring.obj")
    (d / "broken.ply").write_text("not a mesh")
    (d / "notes.txt").write_text("ignored")
    lib = mesh_distractor_library(tmp_path / "meshes", np.random.default_rng(0))
    assert sorted(m.name for m in lib) == ["mesh:ring.obj", "mesh:torus.stl"]
    for m in lib:
        ext = m.vertices.max(0) - m.vertices.min(0)
        assert abs(ext.max() - 1.0) < 1e-5 and np.abs((m.vertices.max(0) + m.vertices.min(0)) / 2).max() < 1e-5
    kw = dict(seed=3, objects_per_image=(1, 3), n_distractors=(1, 3))
    generate(MODELS, [9, 1], 2, tmp_path / "n0", distractor_meshes=None, **kw)
    ref = (scene[0] / "train/000000/rgb/000001.png").read_bytes()
    assert (tmp_path / "n0/train/000000/rgb/000001.png").read_bytes() == ref
    import sixd_models.synth as S
    seen, orig = [], S._sample_distractors

    def spy(rng, library, *a):
        seen.append({m.name for m in library})
        return orig(rng, library, *a)
    monkeypatch.setattr(S, "_sample_distractors", spy)
    generate(MODELS, [9, 1], 2, tmp_path / "m", distractor_meshes=tmp_path / "meshes", **kw)
    assert seen and all({"mesh:ring.obj", "mesh:torus.stl"} < names for names in seen)   # beside the 32 primitives
    assert (tmp_path / "m/train/000000/rgb/000001.png").read_bytes() != ref
    with pytest.raises(SixdError, match="no usable mesh"):
        mesh_distractor_library(tmp_path / "meshes", np.random.default_rng(0), max_faces=10)
    with pytest.raises(SixdError, match="not found"):
        generate(MODELS, [9], 1, tmp_path / "o", distractor_meshes=tmp_path / "missing")


def test_cli_synth_distractor_meshes_flag(tmp_path, monkeypatch):
    """`sixd synth --distractor-meshes DIR` renders with the meshes; a missing folder is a one-line error;
    `--confusers P` reaches the generator, and one outside [0, 1] is a one-line error."""
    pytest.importorskip("torch")          # `sixd synth` asks for the training extra, which the torch-free run lacks
    import trimesh
    from typer.testing import CliRunner
    from sixd_cli.main import app
    (tmp_path / "m").mkdir()
    trimesh.creation.torus(major_radius=30.0, minor_radius=10.0).export(tmp_path / "m" / "torus.stl")
    base = ["synth", MODELS, "--obj", "duck", "--n", "1", "--distractors", "2", "--backend", "numpy"]
    r = CliRunner().invoke(app, base + ["--out", str(tmp_path / "a"), "--distractor-meshes", str(tmp_path / "m")])
    assert r.exit_code == 0 and (tmp_path / "a/train/000000/rgb/000000.png").exists(), r.output
    r = CliRunner().invoke(app, base + ["--out", str(tmp_path / "b"), "--distractor-meshes", str(tmp_path / "nope")])
    assert r.exit_code != 0 and "not found" in r.output and "Traceback" not in r.output, r.output
    import sixd_models.synth as S
    seen, orig = [], S._confuse
    monkeypatch.setattr(S, "_confuse", lambda rng, ds, *a: seen.append(a[-2]) or orig(rng, ds, *a))
    r = CliRunner().invoke(app, base + ["--out", str(tmp_path / "c"), "--confusers", "0.5"])
    assert r.exit_code == 0 and seen and set(seen) == {0.5}, r.output
    r = CliRunner().invoke(app, base + ["--out", str(tmp_path / "d"), "--confusers", "2"])
    assert r.exit_code != 0 and "confusers must be a probability" in r.output and "Traceback" not in r.output, r.output


def test_confuser_mesh_carries_the_targets_colour_layout():
    """A look-alike takes, at each of its vertices, the colour of the target's vertex nearest to it once both
    are centred at unit extent: a sphere coloured from a box painted red on its -x half and blue on its +x
    half is red where x < 0 and blue where x > 0; it is subdivided to min_faces and keeps its shape."""
    import trimesh
    from sixd_models.render import mesh_from_trimesh
    from sixd_models.synth import confuser_mesh
    box = trimesh.creation.box(extents=(200.0, 80.0, 60.0))
    box.apply_translation((1000.0, -50.0, 20.0))                   # off centre and in mm: normalised before the lookup
    box = trimesh.remesh.subdivide_to_size(box.vertices, box.faces, max_edge=10.0)
    target = mesh_from_trimesh(trimesh.Trimesh(*box, process=False), color=(1.0, 0.0, 0.0), name="target")
    target.colors[target.vertices[:, 0] > 1000.0] = (0.0, 0.0, 1.0)
    sphere = mesh_from_trimesh(trimesh.creation.icosphere(subdivisions=1, radius=0.5), color=(1, 1, 1), name="s")
    c = confuser_mesh(sphere, target, min_faces=1000)
    assert len(c.faces) >= 1000 and len(sphere.faces) < 1000 and c.name == "confuser:s:target"
    np.testing.assert_allclose(c.vertices.min(0), sphere.vertices.min(0), atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(c.normals, axis=1), 1.0, atol=1e-5)
    x = c.vertices[:, 0]
    assert (c.colors[x < -0.05] == (1, 0, 0)).all() and (c.colors[x > 0.05] == (0, 0, 1)).all()
    dense = confuser_mesh(c, target, min_faces=1000)             # dense enough: the same geometry, new colours
    assert dense.vertices is c.vertices and dense.faces is c.faces and (dense.colors == c.colors).all()


def test_confusers_paint_the_distractors_in_the_objects_colours_and_zero_changes_nothing(scene, tmp_path):
    """confusers=1 with the duck alone: the distractors' pixels take the duck's colours (their median
    chromaticity within 0.12 of the duck's, L1), where the default distractors' random colours are not
    (> 0.2); 0: the images as before, byte for byte."""
    kw = dict(seed=3, objects_per_image=(1, 3), n_distractors=(1, 3))
    generate(MODELS, [9, 1], 2, tmp_path / "c0", confusers=0.0, **kw)
    assert (tmp_path / "c0/train/000000/rgb/000001.png").read_bytes() == \
        (scene[0] / "train/000000/rgb/000001.png").read_bytes()

    def chroma_gap(p):
        """Mean over 4 images of the L1 distance between the median chromaticity (rgb / sum) of the
        distractors' pixels and that of the duck's."""
        generate(MODELS, [9], 4, tmp_path / str(p), seed=11, n_distractors=(4, 4), confusers=p, min_visib_fract=0.0)
        d, gaps = tmp_path / str(p) / "train/000000", []
        for im in range(4):
            rgb = cv2.imread(str(d / f"rgb/{im:06d}.png"))[:, :, ::-1].astype(float)
            depth = cv2.imread(str(d / f"depth/{im:06d}.png"), cv2.IMREAD_UNCHANGED)
            duck = cv2.imread(str(d / f"mask_visib/{im:06d}_000000.png"), 0) > 0
            chroma = rgb / np.maximum(rgb.sum(-1, keepdims=True), 1.0)
            gaps.append(np.abs(np.median(chroma[(depth > 0) & ~duck], 0) - np.median(chroma[duck], 0)).sum())
        return np.mean(gaps)
    duckish, random = chroma_gap(1.0), chroma_gap(0.0)
    assert duckish < 0.12 and random > 0.2, (duckish, random)
    with pytest.raises(SixdError, match="confusers"):
        generate(MODELS, [9], 1, tmp_path / "x", confusers=1.5)


def test_table_plane_carries_the_targets_and_zero_changes_nothing(scene, tmp_path):
    """table=1: the background pixels' depths back-project onto one plane (fitted here), most targets'
    lowest model points lie on it (they rest, they do not float or sink), and a marker board is black and
    white cells; table=0: the images as before."""
    pytest.importorskip("networkx")            # trimesh's stable poses (tabletop): a training extra
    from sixd_models.synth import _marker_board
    kw = dict(seed=3, objects_per_image=(1, 3), n_distractors=(1, 3))
    generate(MODELS, [9, 1], 2, tmp_path / "t0", table=0.0, poses="uniform", **kw)
    assert (tmp_path / "t0/train/000000/rgb/000001.png").read_bytes() == \
        (scene[0] / "train/000000/rgb/000001.png").read_bytes()
    generate(MODELS, [9, 1, 5], 4, tmp_path / "t", seed=6, objects_per_image=(3, 3), n_distractors=(0, 0),
             poses="tabletop", table=1.0, min_visib_fract=0.0)
    d = tmp_path / "t/train/000000"
    gt, cam = load(d / "scene_gt.json"), load(tmp_path / "t/camera.json")
    Kinv = np.linalg.inv(np.array([[cam["fx"], 0, cam["cx"]], [0, cam["fy"], cam["cy"]], [0, 0, 1.0]]))
    meshes = {o: load_mesh(f"{MODELS}/obj_{o:06d}.ply") for o in (1, 5, 9)}
    rested, lows = 0, []
    for im in gt:
        depth = cv2.imread(str(d / f"depth/{int(im):06d}.png"), cv2.IMREAD_UNCHANGED).astype(float)
        masks = [cv2.imread(str(d / f"mask_visib/{int(im):06d}_{i:06d}.png"), 0) > 0 for i in range(len(gt[im]))]
        bg = (depth > 0) & ~np.any(masks, axis=0)
        vs, us = np.nonzero(bg)
        if len(us) < 1000:                      # no table in this image (a target could not rest on it)
            continue
        P = (np.stack([us, vs, np.ones_like(us)], 1) @ Kinv.T) * depth[vs, us][:, None]
        c = P.mean(0)
        n = np.linalg.svd(P - c, full_matrices=False)[2][-1]          # the fitted plane's normal
        n = n if n @ c < 0 else -n                                     # pointing towards the camera
        assert np.percentile(np.abs((P - c) @ n), 90) < 3.0           # one plane (depths rounded to mm)
        for g, m in zip(gt[im], masks):
            R, t = np.array(g["cam_R_m2c"]).reshape(3, 3), np.array(g["cam_t_m2c"])
            lows.append(np.min((meshes[g["obj_id"]].vertices @ R.T + t - c) @ n))
        rested += 1
    assert rested >= 3 and np.mean(np.abs(lows) < 4.0) >= 0.75, lows       # most rest on the plane
    board = _marker_board(np.random.default_rng(0))
    assert board.shape == (512, 512, 3) and len(np.unique(board)) == 2
    with pytest.raises(SixdError, match="tabletop"):
        generate(MODELS, [9], 1, tmp_path / "x", table=0.5, poses="uniform")
    with pytest.raises(SixdError, match="table"):
        generate(MODELS, [9], 1, tmp_path / "y", table=2.0, poses="tabletop")


def test_cli_synth_min_per_image(tmp_path):
    """`sixd synth --min-per-image K --per-image N` draws K..N targets an image (K = N: exactly N); K outside
    1..N is a one-line error."""
    pytest.importorskip("torch")
    import json
    from typer.testing import CliRunner
    from sixd_cli.main import app
    base = ["synth", MODELS, "--obj", "duck", "--obj", "ape", "--n", "2", "--distractors", "0", "--backend", "numpy"]
    r = CliRunner().invoke(app, base + ["--out", str(tmp_path / "a"), "--per-image", "3", "--min-per-image", "3"])
    assert r.exit_code == 0, r.output
    gt = json.loads((tmp_path / "a/train/000000/scene_gt.json").read_text())
    assert [len(v) for v in gt.values()] == [3, 3]
    r = CliRunner().invoke(app, base + ["--out", str(tmp_path / "b"), "--per-image", "2", "--min-per-image", "3"])
    assert r.exit_code != 0 and "--min-per-image must be between 1 and --per-image" in r.output, r.output
    assert "Traceback" not in r.output


def test_harsh_light_shades_the_objects_harder_and_zero_changes_nothing(scene, tmp_path):
    """harsh_light=1: hard lights from any side (ambient <= 0.3, unit directions towards the camera side),
    under which the objects' own pixels spread more (their luminance's coefficient of variation, mean
    of 6 images, at least 1.3x the default light's); 0: the images as before, byte for byte."""
    from sixd_models.synth import _harsh_light
    kw = dict(seed=3, objects_per_image=(1, 3), n_distractors=(1, 3))
    generate(MODELS, [9, 1], 2, tmp_path / "h0", harsh_light=0.0, **kw)
    assert (tmp_path / "h0/train/000000/rgb/000001.png").read_bytes() == \
        (scene[0] / "train/000000/rgb/000001.png").read_bytes()
    rng = np.random.default_rng(0)
    for _ in range(50):
        L = _harsh_light(rng)
        assert L.ambient <= 0.3 and 0.7 <= L.diffuse <= 1.3
        assert np.linalg.norm(L.direction) == pytest.approx(1.0) and L.direction[2] < 0

    def spread(p):
        generate(MODELS, [9, 1], 6, tmp_path / str(p), seed=11, objects_per_image=(2, 2), n_distractors=(0, 0),
                 harsh_light=p, min_visib_fract=0.3)
        d, cv = tmp_path / str(p) / "train/000000", []
        for im in range(6):
            lum = cv2.imread(str(d / f"rgb/{im:06d}.png"), cv2.IMREAD_GRAYSCALE).astype(float)
            for i in range(2):
                m = cv2.erode((cv2.imread(str(d / f"mask_visib/{im:06d}_{i:06d}.png"), 0) > 0).astype(np.uint8),
                              np.ones((3, 3), np.uint8)) > 0
                if m.sum() > 100:
                    cv.append(lum[m].std() / max(lum[m].mean(), 1.0))
        return np.mean(cv)
    hard, soft = spread(1.0), spread(0.0)
    assert hard > 1.3 * soft, (hard, soft)
    with pytest.raises(SixdError, match="harsh_light"):
        generate(MODELS, [9], 1, tmp_path / "x", harsh_light=-0.1)


def test_detail_keeps_the_scenes_and_adds_fine_texture_on_the_targets(tmp_path):
    """detail=1: the same scenes (GT, masks, every pixel away from the targets) as detail 0, with more fine
    texture on the targets' own pixels (mean absolute difference of Gaussians, sigma 1 and 6 px, inside
    their eroded masks higher, 1.05x at least: detail 0 gives 1.0 exactly);
    out of range is an error."""
    kw = dict(seed=5, objects_per_image=(2, 2), n_distractors=(1, 1), min_visib_fract=0.3, backend="numpy",
              dist_range_mm=(500.0, 700.0))
    generate(MODELS, [9, 8], 2, tmp_path / "d0", detail=0.0, **kw)
    generate(MODELS, [9, 8], 2, tmp_path / "d1", detail=1.0, **kw)
    a, b = tmp_path / "d0/train/000000", tmp_path / "d1/train/000000"
    assert (a / "scene_gt.json").read_text() == (b / "scene_gt.json").read_text()
    lap = {0: [], 1: []}
    for im in range(2):
        ga, gb = (cv2.imread(str(d / f"rgb/{im:06d}.png"), cv2.IMREAD_GRAYSCALE).astype(np.float32) for d in (a, b))
        near = np.zeros(ga.shape, bool)
        for i in range(2):
            ma = cv2.imread(str(a / f"mask_visib/{im:06d}_{i:06d}.png"), 0) > 0
            assert (ma == (cv2.imread(str(b / f"mask_visib/{im:06d}_{i:06d}.png"), 0) > 0)).all()
            near |= cv2.dilate(ma.astype(np.uint8), np.ones((9, 9), np.uint8)) > 0
            m = cv2.erode(ma.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
            for k, g in ((0, ga), (1, gb)):
                dog = cv2.GaussianBlur(g, (0, 0), 1.0) - cv2.GaussianBlur(g, (0, 0), 6.0)
                lap[k].append(np.abs(dog)[m].mean())
        assert (ga[~near] == gb[~near]).all()
    assert np.mean(lap[1]) > 1.05 * np.mean(lap[0]), lap
    with pytest.raises(SixdError, match="detail"):
        generate(MODELS, [9], 1, tmp_path / "x", detail=1.5)


def test_cli_synth_detail_reaches_the_renderer(tmp_path):
    """`sixd synth --detail 1` changes the targets' pixels and not the scene; --detail 2 is a one-line error."""
    pytest.importorskip("torch")
    import json
    from typer.testing import CliRunner
    from sixd_cli.main import app
    base = ["synth", MODELS, "--obj", "duck", "--n", "1", "--distractors", "0", "--backend", "numpy", "--seed", "4"]
    for d in ("0", "1"):
        r = CliRunner().invoke(app, base + ["--out", str(tmp_path / d), "--detail", d])
        assert r.exit_code == 0, r.output
    a, b = (tmp_path / d / "train/000000" for d in ("0", "1"))
    assert json.loads((a / "scene_gt.json").read_text()) == json.loads((b / "scene_gt.json").read_text())
    m = cv2.imread(str(a / "mask_visib/000000_000000.png"), 0) > 0
    far = cv2.dilate(m.astype(np.uint8), np.ones((9, 9), np.uint8)) == 0
    ia, ib = (cv2.imread(str(d / "rgb/000000.png")).astype(int) for d in (a, b))
    assert np.abs(ia - ib)[m].mean() > 2 and (ia[far] == ib[far]).all()
    r = CliRunner().invoke(app, base + ["--out", str(tmp_path / "x"), "--detail", "2"])
    assert r.exit_code != 0 and "detail" in r.output and "Traceback" not in r.output, r.output


def test_cast_shadows_match_rays_traced_to_the_light():
    """cast_shadows against rays traced to the light (independent truth, the slab test of a ray against an
    axis-aligned box, Kay & Kajiya SIGGRAPH 1986): a 120 x 80 x 10 mm plate 200 mm in front of a wall at
    z = 1000 mm, lit from up-right of the camera; a wall point is shadowed exactly when its ray towards the
    light meets the plate. Hard edges and full strength here, so the map is 0 or 1; at least
    99 % of the pixels away (> 1.5 px) from the true shadow's edge agree, and the shadow is there (> 400 px)."""
    import trimesh
    from sixd_models.render import Light, NumpyRenderer, mesh_from_trimesh
    from sixd_models.synth import cast_shadows
    W, H = 160, 120
    K = np.array([[400.0, 0, 79.5], [0, 400.0, 59.5], [0, 0, 1]])
    tm = trimesh.creation.box(extents=(120, 80, 10))
    plate = mesh_from_trimesh(tm)
    t = np.array([10.0, -5.0, 800.0])
    light = Light(direction=(0.25, -0.3, -1.0))
    vs, us = np.mgrid[0:H, 0:W].astype(np.float64)
    rays = np.stack([us, vs, np.ones_like(us)], -1) @ np.linalg.inv(K).T
    depth = np.full((H, W), 1000.0, np.float32)
    w = cast_shadows(NumpyRenderer(W, H), [(plate, np.eye(3), t)], K, light, depth, rays,
                     np.random.default_rng(0), penumbra_px=(1e-3, 1e-3), strength=(1.0, 1.0))
    L = np.asarray(light.direction) / np.linalg.norm(light.direction)
    X = (rays * 1000.0).reshape(-1, 3)
    lo, hi = t - np.array([60.0, 40.0, 5.0]), t + np.array([60.0, 40.0, 5.0])
    with np.errstate(divide="ignore", invalid="ignore"):
        a, b = (lo - X) / L, (hi - X) / L
    near, far = np.minimum(a, b).max(1), np.maximum(a, b).min(1)
    truth = ((near <= far) & (far > 0)).reshape(H, W)
    dist_in = cv2.distanceTransform(truth.astype(np.uint8), cv2.DIST_L2, 3)
    dist_out = cv2.distanceTransform((~truth).astype(np.uint8), cv2.DIST_L2, 3)
    away = np.maximum(dist_in, dist_out) > 1.5
    assert truth.sum() > 400 and set(np.unique(w)) <= {0.0, 1.0}
    assert ((w > 0.5) == truth)[away].mean() >= 0.99
    assert cast_shadows(NumpyRenderer(W, H), [], K, light, depth, rays, np.random.default_rng(0)).max() == 0
    unit = mesh_from_trimesh(trimesh.creation.box(extents=(1, 1, 1)))       # scaled through R, as the distractors are
    w2 = cast_shadows(NumpyRenderer(W, H), [(unit, np.diag([120.0, 80.0, 10.0]), t)], K, light, depth, rays,
                      np.random.default_rng(0), penumbra_px=(1e-3, 1e-3), strength=(1.0, 1.0))
    assert ((w2 > 0.5) == truth)[away].mean() >= 0.99


def test_shadows_darken_the_same_scenes_and_zero_changes_nothing(scene, tmp_path):
    """shadows=1: the same scenes (GT, masks) as shadows 0, no pixel brighter, some darker (a table under
    the targets, where their shadows fall); shadows=0: the images as before, byte for byte; out of range is
    an error; `sixd synth --shadows` reaches it."""
    pytest.importorskip("torch")
    from typer.testing import CliRunner
    from sixd_cli.main import app
    generate(MODELS, [9, 1], 2, tmp_path / "s0", seed=3, objects_per_image=(1, 3), n_distractors=(1, 3),
             shadows=0.0)
    assert (tmp_path / "s0/train/000000/rgb/000001.png").read_bytes() == \
        (scene[0] / "train/000000/rgb/000001.png").read_bytes()
    base = ["synth", MODELS, "--obj", "duck", "--obj", "driller", "--n", "2", "--per-image", "2", "--distractors",
            "1", "--backend", "numpy", "--seed", "4", "--poses", "tabletop", "--table", "1.0"]
    for s in ("0", "1"):
        r = CliRunner().invoke(app, base + ["--out", str(tmp_path / s), "--shadows", s])
        assert r.exit_code == 0, r.output
    a, b = (tmp_path / s / "train/000000" for s in ("0", "1"))
    assert (a / "scene_gt.json").read_text() == (b / "scene_gt.json").read_text()
    dark = 0
    for im in range(2):
        assert all((cv2.imread(str(a / f"mask_visib/{im:06d}_{i:06d}.png")) ==
                    cv2.imread(str(b / f"mask_visib/{im:06d}_{i:06d}.png"))).all() for i in range(2))
        ia, ib = (cv2.imread(str(d / f"rgb/{im:06d}.png")).astype(int) for d in (a, b))
        assert (ib <= ia + 12).all()       # the sensor noise is added after the shading: a little either way
        dark += int(((ia - ib).mean(-1) > 20).sum())
    assert dark > 200, dark
    r = CliRunner().invoke(app, base + ["--out", str(tmp_path / "x"), "--shadows", "1.5"])
    assert r.exit_code != 0 and "shadows" in r.output and "Traceback" not in r.output, r.output
    r = CliRunner().invoke(app, base + ["--out", str(tmp_path / "y"), "--plain-clutter", "2"])   # reaches generate
    assert r.exit_code != 0 and "plain_clutter" in r.output and "Traceback" not in r.output, r.output


def test_plain_clutter_tints_the_shapes_it_keeps_from_the_photo_textures(scene, tmp_path):
    """_plain_clutter: p = 1 tints every shape (its colour gain a new U(0.05, 1) tint) and leaves none to
    photo-texture, p = 0 changes nothing and textures all; through generate the scenes (GT, masks) are
    those of 0, the images differ, and 0 gives the images as before, byte for byte."""
    from sixd_models.render import Material
    from sixd_models.synth import _plain_clutter
    objs = [(None, np.eye(3), np.zeros(3), Material(color_gain=(1.1, 1.1, 1.1))) for _ in range(5)]
    same, tex = _plain_clutter(np.random.default_rng(0), objs, 0.0)
    assert tex == [0, 1, 2, 3, 4] and all(a[3] == b[3] for a, b in zip(same, objs))
    plain, tex = _plain_clutter(np.random.default_rng(0), objs, 1.0)
    assert tex == [] and all(0.05 <= g <= 1.0 for o in plain for g in o[3].color_gain)
    assert len({o[3].color_gain for o in plain}) == 5
    generate(MODELS, [9, 1], 2, tmp_path / "p0", seed=3, objects_per_image=(1, 3), n_distractors=(1, 3),
             plain_clutter=0.0)
    assert (tmp_path / "p0/train/000000/rgb/000001.png").read_bytes() == \
        (scene[0] / "train/000000/rgb/000001.png").read_bytes()
    kw = dict(seed=5, objects_per_image=(2, 2), n_distractors=(0, 0), clutter=(4, 4), backend="numpy",
              backgrounds_dir=None, photo_fraction=0.0)
    generate(MODELS, [9, 8], 2, tmp_path / "a", plain_clutter=0.0, **kw)
    generate(MODELS, [9, 8], 2, tmp_path / "b", plain_clutter=1.0, **kw)
    a, b = tmp_path / "a/train/000000", tmp_path / "b/train/000000"
    assert (a / "scene_gt.json").read_text() == (b / "scene_gt.json").read_text()
    assert (a / "mask_visib/000000_000000.png").read_bytes() == (b / "mask_visib/000000_000000.png").read_bytes()
    assert (a / "rgb/000000.png").read_bytes() != (b / "rgb/000000.png").read_bytes()
    with pytest.raises(SixdError, match="plain_clutter"):
        generate(MODELS, [9], 1, tmp_path / "x", plain_clutter=2.0)
