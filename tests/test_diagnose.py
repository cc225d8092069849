"""The error budget: boxes from the projected CAD model, IoU, PnP headroom, and a run on real LM-O."""
import json

import numpy as np
import pytest
from typer.testing import CliRunner

from sixd_infer.bop.diagnose import box_iou, diagnose, pnp_headroom, projected_box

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
    # per target: det heatmap, det diffusion (the detection's mask), gt heatmap, gt diffusion (no mask)
    assert [m is None for m in masks] == [False, False, True, True] * (len(masks) // 4) and masks[0].shape == (480, 640)
