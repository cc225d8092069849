"""The error budget: boxes from the projected CAD model, IoU, PnP headroom, and a run on real LM-O."""
import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from sixd_infer.bop.diagnose import (box_iou, by_visible_share, diagnose, pnp_headroom, projected_box, silhouette,
                                     visible_share)
from sixd_infer.errors import SixdError

K = np.array([[572.4, 0, 325.3], [0, 573.6, 242.0], [0, 0, 1]])


def test_projected_box_of_a_cube_is_analytic():
    cube = np.array([[x, y, z] for x in (-50, 50) for y in (-50, 50) for z in (-50, 50)], float)
    box = projected_box(cube, np.eye(3), np.array([0, 0, 1000.0]), K, 640, 480)
    # Nearest face (z = 950) spans +-50 mm: u = cx +- fx * 50 / 950.
    np.testing.assert_allclose(box, [325.3 - 572.4 * 50 / 950, 242.0 - 573.6 * 50 / 950,
                                     2 * 572.4 * 50 / 950, 2 * 573.6 * 50 / 950], atol=1e-9)
    clipped = projected_box(cube, np.eye(3), np.array([-600, 0, 1000.0]), K, 640, 480)
    assert clipped[0] == 0 and clipped[2] < box[2]


def test_box_iou():
    assert box_iou([0, 0, 10, 10], [0, 0, 10, 10]) == 1.0
    assert box_iou([0, 0, 10, 10], [5, 0, 10, 10]) == pytest.approx(50 / 150)
    assert box_iou([0, 0, 10, 10], [20, 20, 5, 5]) == 0.0


def test_pnp_headroom_falls_with_keypoint_error():
    rng = np.random.default_rng(0)
    kp = rng.uniform(-50, 50, (32, 3))
    R, t = np.eye(3), np.array([0, 0, 800.0])
    assert pnp_headroom(kp, kp, R, t, K, 0.0, rng, 100.0) == 1.0
    assert pnp_headroom(kp, kp, R, t, K, 0.5, rng, 100.0, trials=10) == 1.0
    assert pnp_headroom(kp, kp, R, t, K, 30.0, rng, 100.0, trials=10) < 0.5


def test_diagnose_on_real_photos(tiny_bundle, lmo_root, tmp_path):
    """The detector's boxes agree with boxes projected from the GT poses (independent truth for
    projected_box and for the GT instance matching); counts follow the targets file."""
    from sixd_cli.main import app
    dets = lmo_root / "detections" / "cosypose-maskrcnn-pbr_lmo-test.json"
    rep = diagnose(lmo_root, dets, [9], model_dir=tiny_bundle.parent, limit=3)
    s = rep[9]
    assert s["n_targets"] == 3 and s["detected"] == 100.0
    assert s["det_iou_median"] > 0.6
    for key in ("kp_err_px_det_heatmap", "kp_err_px_gt_diffusion"):
        assert s[key] > 0
    for b in ("det", "gt"):
        for m in ("heatmap", "diffusion"):
            assert 0 <= s[f"add_{b}_{m}"] <= 100 and 0 <= s[f"add_true_depth_{b}_{m}"] <= 100
            assert s[f"rot_err_deg_{b}_{m}"] is None or 0 <= s[f"rot_err_deg_{b}_{m}"] <= 180
    out = tmp_path / "d.json"
    r = CliRunner().invoke(app, ["diagnose", str(lmo_root), "--detections", str(dets), "--objects", "duck",
                                 "--model-dir", str(tiny_bundle.parent), "--limit", "1", "--json", str(out)])
    assert r.exit_code == 0, r.output
    assert json.loads(out.read_text())["9"]["n_targets"] == 1
    r = CliRunner().invoke(app, ["diagnose", str(lmo_root), "--detections", str(tmp_path / "none.json"),
                                 "--objects", "duck", "--model-dir", str(tiny_bundle.parent)])
    assert r.exit_code == 1 and "Traceback" not in r.output


def test_true_depth_and_true_rotation_columns_substitute_one_part_of_the_pose(lmo_root, monkeypatch):
    """A fake estimator answers the GT pose of the duck with one part spoiled: the rotation turned
    by 40 deg (then only the true-R column is right) or the depth 15 % too far (only true z). The
    detection's box comes with its mask (the file has them), the GT box without."""
    from types import SimpleNamespace
    import cv2
    from sixd_infer.bop import BopDataset
    from sixd_infer.bop import batch
    ds = BopDataset(lmo_root)
    first = sorted({(t.scene_id, t.im_id) for t in ds.targets() if t.obj_id == 9})[:2]
    gts = [g for k in first for g in ds.gt(*k, 9)]
    turn = cv2.Rodrigues(np.array([np.deg2rad(40.0), 0.0, 0.0]))[0]

    class Fake:
        def __init__(self, spoil):
            self.spoil = spoil
            self.objects = {9: SimpleNamespace(obj_name="duck", keypoints_3d=np.zeros((8, 3)))}

        def predict(self, img, K, box, obj, diffusion, seed, translation, mask=None):
            masks.append(mask)
            # the GT instance whose projected centre is nearest the box centre
            c = np.array([box[0] + box[2] / 2, box[1] + box[3] / 2])
            g = min(gts, key=lambda g: np.linalg.norm((K @ g.t)[:2] / g.t[2] - c))
            R, t = (g.R @ turn, g.t) if self.spoil == "R" else (g.R, g.t * 1.15)
            return SimpleNamespace(R=R, t=t, success=True, keypoints_2d=np.zeros((8, 2)))

    dets = lmo_root / "detections" / "cosypose-maskrcnn-pbr_lmo-test.json"
    masks = []
    for spoil, right in (("R", "add_true_rot"), ("z", "add_true_depth")):
        monkeypatch.setattr(batch, "object_estimators", lambda *a, **k: {9: Fake(spoil)})
        s = diagnose(lmo_root, dets, [9], limit=2)[9]
        (wrong,) = {"add_true_rot", "add_true_depth"} - {right}
        for b in ("gt", "det"):
            for m in ("heatmap", "diffusion"):
                assert s[f"add_{b}_{m}"] == 0.0 and s[f"{right}_{b}_{m}"] == 100.0, (spoil, b, m, s)
                assert s[f"{wrong}_{b}_{m}"] == 0.0, (spoil, b, m, s)
                # the signed depth bias: 100 ln(1.15) = +14.0 % when the depth is spoiled, 0 otherwise
                assert s[f"depth_bias_pct_{b}_{m}"] == pytest.approx(13.98 if spoil == "z" else 0.0, abs=0.01)
            # the detection's box came with its mask: one visible-share row per target, the same figures
            rows = s[f"visible_rows_det_{m}"]
            assert len(rows) == 2 and all(0 < r[0] <= 1 and r[1] == 0 for r in rows), rows
            assert [r[2] for r in rows] == [int(spoil == "z")] * 2
            assert [r[3] for r in rows] == pytest.approx([13.98 if spoil == "z" else 0.0] * 2, abs=0.01)
    # per target: det heatmap, det diffusion (the detection's mask), gt heatmap, gt diffusion (no mask)
    assert [m is None for m in masks] == [False, False, True, True] * (len(masks) // 4) and masks[0].shape == (480, 640)


def test_silhouette_of_a_square_is_analytic():
    """A 100 mm square facing the camera at 1 m, f = 500 px: a 50 x 50 px square of pixel centres,
    where the projection puts it; nothing when the mesh is behind the camera."""
    V = np.array([[-50, -50, 0], [50, -50, 0], [50, 50, 0], [-50, 50, 0]], float)
    F = np.array([[0, 1, 2], [0, 2, 3]])
    Kq = np.array([[500.0, 0, 320.0], [0, 500.0, 240.0], [0, 0, 1]])
    s = silhouette(V, F, Kq, np.eye(3), np.array([30.0, 0, 1000.0]), (480, 640))
    ys, xs = np.nonzero(s)
    # corners at u = 320 + 500 (30 +- 50) / 1000 = 310 .. 360, v = 215 .. 265; pixel u's centre is u + 0.5, and
    # OpenCV fills the pixels on the far edges too: one column and one row more than the 50 x 50 of the analytic area
    assert (xs.min(), ys.min()) == (310, 215) and xs.max() in (359, 360) and ys.max() in (264, 265)
    assert 2500 <= s.sum() <= 2601
    assert not silhouette(V, F, Kq, np.eye(3), np.array([0, 0, -1000.0]), (480, 640)).any()


def test_visible_share_and_its_bins():
    sil = np.zeros((10, 10), bool)
    sil[:, :4] = True
    mask = np.zeros_like(sil)
    mask[:5, :] = True                                   # covers half the silhouette, and more beside it
    assert visible_share(mask, sil) == pytest.approx(0.5)
    assert visible_share(mask, np.zeros_like(sil)) == 0.0
    rows = [(0.1, 0, 0, 20.0), (0.2, 0, 1, 10.0), (0.85, 1, 1, 1.0), (1.0, 1, 1, -1.0), (0.95, 0, 1, 3.0)]
    bins = by_visible_share(rows)
    assert [(b["v"], b["n"]) for b in bins] == [([0.0, 0.3], 2), ([0.8, 0.9], 1), ([0.9, 1.0], 2)]
    assert bins[0]["add"] == 0.0 and bins[0]["add_true_depth"] == 50.0 and bins[0]["depth_bias_pct"] == 15.0
    assert bins[2]["add"] == 50.0 and bins[2]["depth_bias_pct"] == 1.0


def test_silhouette_at_the_gt_pose_covers_cosypose_masks_on_real_photos(lmo_root):
    """Independent truth for the conventions (R, t, K, pixel centres): on the LM-O photographs CosyPose's mask of
    the driller lies inside the silhouette of the GT pose, and a transposed R fits it far worse."""
    from sixd_infer.bop import BopDataset
    from sixd_infer.bop.detections import load_detections, top_detections
    ds = BopDataset(lmo_root)
    dets = load_detections(lmo_root / "detections" / "cosypose-maskrcnn-pbr_lmo-test.json")
    V, F = ds.model_mesh(8)
    for im in ds.image_ids(2)[:3]:
        g, Kim = ds.gt(2, im, 8)[0], ds.K(2, im)
        m = top_detections(dets, 2, im, 8, 1)[0].mask.decode().astype(bool)
        s, wrong = silhouette(V, F, Kim, g.R, g.t, m.shape), silhouette(V, F, Kim, g.R.T, g.t, m.shape)
        assert (m & s).sum() / m.sum() > 0.97, im
        iou = lambda a: (m & a).sum() / (m | a).sum()
        assert iou(s) > iou(wrong) + 0.15, (im, iou(s), iou(wrong))
        assert visible_share(m, s) == pytest.approx(iou(s), abs=0.03)       # the mask is inside the silhouette


def test_the_size_head_bias_benchmark_on_photographs(lmo_root):
    """benchmarks/size_head_bias.py on 8 photographs: the shipped size head's depth from the projected
    models' boxes is within 25 % of the GT depth for every object measured and within 8 % for the median
    object (on all 100 photographs: 2-10 % too far; a wrong diameter, box or depth would be off by far
    more), pasting needs masks, and a bad --light is a one-line error."""
    import subprocess
    import sys
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    from size_head_bias import measure
    res = measure(lmo_root, limit=8)
    assert len(res) >= 4
    for n, bias, err, slope in res.values():
        assert n >= 3 and abs(bias) < 25 and 0 <= err < 25
    assert np.median([abs(v[1]) for v in res.values()]) < 8
    assert measure(lmo_root, objects=[9], limit=8) == {9: res[9]}            # one object's bundle alone
    with pytest.raises(SixdError, match="needs --detections"):
        measure(lmo_root, paste="mask", limit=1)
    r = subprocess.run([sys.executable, str(Path(__file__).resolve().parents[1] / "benchmarks" / "size_head_bias.py"),
                        str(lmo_root), "--light", "1,2"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and r.stderr.strip() == "error: --light takes 5 numbers: AMBIENT,DIFFUSE,X,Y,Z"
    r = subprocess.run([sys.executable, str(Path(__file__).resolve().parents[1] / "benchmarks" / "size_head_bias.py"),
                        str(lmo_root), "--objects", "duck"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and r.stderr.strip() == "error: --objects takes object ids, comma-separated: e.g. 5,8,9"
