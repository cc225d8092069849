"""The pose network's visible-mask head: its training target against analytic shapes and the renders'
own masks, training it alone on a frozen network, its ONNX output, and the runtime taking its mask
where a box comes without one."""
from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np
import pytest

from sixd_infer.roi import paste_grid, roi_from_bbox

torch = pytest.importorskip("torch")

from sixd_models.config import PRESETS, TrainConfig  # noqa: E402


def test_mask_target_is_each_cells_share_of_the_mask_less_the_occluders_half_plane():
    """A 40x30 px rectangle in a 200x160 image: on the 16x16 grid over its ROI each cell holds the share
    of its area inside (interior cells 1, exterior 0, the target's sum the rectangle's area in cells);
    an occluder's half-plane y > 95 zeroes the rows below it; pasted back to the image the grid is the
    rectangle again (IoU > 0.9)."""
    from sixd_models.datasets import mask_target
    mask = np.zeros((160, 200), np.uint8)
    mask[70:100, 80:120] = 255
    roi = roi_from_bbox([80.0, 70.0, 40.0, 30.0], 64, 1.5)        # side 60 px, 3.75 px a cell at 16
    tgt = mask_target(mask, roi, 16)
    cell = roi.side / 16
    assert tgt.sum() * cell * cell == pytest.approx(40 * 30, rel=0.03)
    centres = roi_from_bbox([80.0, 70.0, 40.0, 30.0], 16, 1.5).roi_to_image(
        np.stack(np.meshgrid(np.arange(16.0), np.arange(16.0)), -1))
    inside = ((centres[..., 0] > 80 + cell) & (centres[..., 0] < 120 - cell)
              & (centres[..., 1] > 70 + cell) & (centres[..., 1] < 100 - cell))
    outside = ((centres[..., 0] < 80 - cell) | (centres[..., 0] > 120 + cell)
               | (centres[..., 1] < 70 - cell) | (centres[..., 1] > 100 + cell))
    assert np.allclose(tgt[inside], 1.0, atol=1e-3) and np.allclose(tgt[outside], 0.0, atol=1e-3)
    back = paste_grid(roi, tgt, mask.shape) > 0.5
    truth = mask > 0
    assert (back & truth).sum() / (back | truth).sum() > 0.9
    cut = mask_target(mask, roi, 16, plane=np.array([0.0, 1.0, 95.0]))
    assert np.allclose(cut[centres[..., 1] > 95 + cell], 0.0, atol=1e-3)
    assert np.allclose(cut[inside & (centres[..., 1] < 95 - cell)], 1.0, atol=1e-3)


def test_sampler_mask_is_the_renders_visible_mask_and_the_dropout_hides_it(tiny_data):
    """The sampler's mask target, pasted back to the image, is the scene's mask_visib PNG of that
    instance (IoU > 0.8 without augmentation); the coarse dropout's rectangles are zero in it."""
    from sixd_models import datasets as ds
    cfg = replace(PRESETS["tiny"], mask_head=True)
    inst = ds.load_instances([tiny_data], 9, 0.3)
    assert all(i.mask is not None and i.mask.is_file() for i in inst)
    it = max(inst, key=lambda i: i.bbox[2] * i.bbox[3])
    s = ds.RoiSampler([it], np.zeros((cfg.n_keypoints, 3)), cfg, TrainConfig(), diameters=[100.0])
    b = s.sample(1, np.random.default_rng(0), augment=False)
    assert b["mask"].shape == (1, cfg.heatmap_size, cfg.heatmap_size)
    truth = cv2.imread(str(it.mask), cv2.IMREAD_GRAYSCALE) > 127
    back = paste_grid(roi_from_bbox(it.bbox, cfg.roi_size, cfg.pad_ratio), b["mask"][0], truth.shape) > 0.5
    assert (back & truth).sum() / (back | truth).sum() > 0.8
    # the dropout: every rectangle it paints is hidden in the target
    rng = np.random.default_rng(3)
    hits = 0
    for _ in range(40):
        cut: list = []
        ds.photometric_augment(np.zeros((64, 64, 3), np.uint8), rng, cut)
        hits += len(cut)
    assert hits > 0
    real = ds.photometric_augment

    def always_drop(roi, rng, cutouts=None):
        cutouts.append((0, 0, 32, 64))                                    # the ROI's left half hidden
        return real(roi, rng)
    import unittest.mock as um
    with um.patch.object(ds, "photometric_augment", always_drop):
        b2 = s.sample(1, np.random.default_rng(0))
    h = cfg.heatmap_size
    assert np.all(b2["mask"][0][:, : h // 2] == 0.0)


def test_mask_head_trains_alone_and_exports_and_the_runtime_refines_along_its_mask(tiny_run, tiny_data, lmo_root,
                                                                                 tmp_path):
    """--train-part mask-head from a network without one: only mask_head.* moves (the heatmaps and the
    size head stay the start's); its export has a `mask` output equal to torch's; the estimator takes
    that mask where a box has none when asked (the pose's refine record says "network"), not by default,
    and a given mask wins; `sixd train` refuses the part for a config without the head in one line."""
    from typer.testing import CliRunner

    from sixd_cli.main import app
    from sixd_export.onnx_export import export_bundle
    from sixd_infer import PoseEstimator
    from sixd_infer.bundle import load_bundle
    from sixd_infer.images import read_rgb
    from sixd_models import train as tr
    src = tr.load_checkpoint(tiny_run / "stage1.pt")
    cfg = replace(PRESETS["tiny"], mask_head=True)
    tc = replace(TrainConfig(**src["train_cfg"]), stage1_iters=3, lr=1e-2, train_part="mask-head")
    tr.stage1(tmp_path / "m", [tiny_data], 9, src["keypoints_3d"], cfg, tc, src["metas"],
              init_from=tiny_run / "stage1.pt")
    ck = tr.load_checkpoint(tmp_path / "m" / "stage1.pt")
    assert ck["recipe"]["frozen"].startswith("all but the mask head")
    start = src["initializer"]
    assert not [k for k, v in start.items() if v.dtype.is_floating_point and not torch.equal(ck["initializer"][k], v)]
    assert any(k.startswith("mask_head.") for k in ck["initializer"]) and not any(k.startswith("mask_head.")
                                                                                  for k in start)
    tr.stage2(tmp_path / "m", [tiny_data], replace(tc, stage2_iters=1, lr=0.0))
    ck2 = tr.load_checkpoint(tmp_path / "m" / "stage2.pt")
    ck2["initializer"]["mask_head.2.bias"] += 20.0          # 3 iterations teach nothing: a mask over the whole ROI
    tr.save_checkpoint(tmp_path / "m" / "stage2.pt", **ck2)
    export_bundle(tmp_path / "m" / "stage2.pt", tmp_path / "b")
    r = CliRunner().invoke(app, ["configure", str(tmp_path / "b"), "--edge-models", str(lmo_root / "models"),
                                 "--edge-faces", "800"])
    assert r.exit_code == 0, r.output
    m = load_bundle(tmp_path / "b").manifest
    assert "mask" in m.parity["1"] and max(r["mask"] for r in m.parity.values()) < 1e-4
    est = PoseEstimator(load_bundle(tmp_path / "b"))
    assert est.has_mask_head
    scene = tiny_data / "train" / "000000"
    import json
    gt = json.loads((scene / "scene_gt.json").read_text())
    info = json.loads((scene / "scene_gt_info.json").read_text())
    cam = json.loads((scene / "scene_camera.json").read_text())
    im = next(k for k in gt if any(a["obj_id"] == 9 for a in gt[k]))
    j = next(i for i, a in enumerate(gt[im]) if a["obj_id"] == 9)
    img = read_rgb(scene / "rgb" / f"{int(im):06d}.png")
    K = np.array(cam[im]["cam_K"]).reshape(3, 3)
    box = info[im][j]["bbox_visib"]
    (pose,), _ = est.predict_batch(img, K, [box], refine=True, own_masks=True)
    assert pose.refine["mask"] and pose.refine["mask_source"] == "network"
    # the mask is the first view's ROI window (every cell above 0.5), pasted where that window lies
    out = est.initialize_all(roi_from_bbox(box, est.roi_size, est.pad_ratio).crop(img)[None], est.object_index([9]))
    roi = roi_from_bbox(box, est.roi_size, est.pad_ratio)
    pasted = paste_grid(roi, out["mask"][0], img.shape[:2]) > 0.5
    ys, xs = np.nonzero(pasted)
    assert abs(xs.min() - max(roi.cx - roi.side / 2, 0)) <= 3 and abs(ys.max() - min(roi.cy + roi.side / 2,
                                                                                        img.shape[0] - 1)) <= 3
    assert not est.predict(img, K, box, refine=True).refine.get("mask")      # off by default
    given = cv2.imread(str(scene / "mask_visib" / f"{int(im):06d}_{j:06d}.png"), cv2.IMREAD_GRAYSCALE) > 127
    (p3,), _ = est.predict_batch(img, K, [box], refine=True, masks=[given], own_masks=True)
    assert p3.refine["mask"] and p3.refine["mask_source"] == "detection"
    r = CliRunner().invoke(app, ["train", str(tiny_data), "--models-dir", str(lmo_root / "models"), "--out",
                                 str(tmp_path / "c"), "--config", "tiny", "--stage", "1", "--batch", "2",
                                 "--stage1-iters", "1", "--obj", "duck", "--train-part", "mask-head"])
    assert r.exit_code != 0 and "no mask head" in r.output and "Traceback" not in r.output
    r = CliRunner().invoke(app, ["train", str(tiny_data), "--models-dir", str(lmo_root / "models"), "--out",
                                 str(tmp_path / "d"), "--config", "tiny", "--stage", "1", "--batch", "2",
                                 "--stage1-iters", "1", "--obj", "duck", "--mask-weight", "5"])
    assert r.exit_code != 0 and "--mask-weight 5.0" in r.output and "mask head" in r.output
