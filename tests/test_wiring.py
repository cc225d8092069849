"""Wiring through the public paths, on stub graphs whose outputs are known: the keypoints are the
mean over the M diffusion samples, the samples reach PnP's fallback, the pose score is the inlier
share, and `sixd diagnose` runs each of its columns in its own mode. Truth is the analytic
projection of the keypoints with a known pose."""
import hashlib
import json
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from sixd_cli.main import app
from sixd_infer import estimator
from sixd_infer.bop import BopDataset
from sixd_infer.bop.detections import load_detections, top_detections
from sixd_infer.bop.diagnose import projected_box
from sixd_infer.bundle import load_bundle
from sixd_infer.images import read_rgb
from sixd_infer.objects import LMO_K as K
from sixd_infer.pnp import project, rotation_error_deg
from sixd_infer.roi import roi_from_bbox

DUCK = Path(__file__).resolve().parent / "data" / "duck_manifest.json"   # a single-object v2 manifest
R_GT = cv2.Rodrigues(np.array([0.4, -0.7, 0.25]))[0]
T_GT = np.array([30.0, -20.0, 400.0])


class StubGraphs:
    """The three graphs as stubs: the initializer puts a Gaussian blob (sigma 1 cell) at `heat`
    (N,2), the step returns `d0` (M,N,2) whatever its input (normalised ROI coords); calls recorded."""

    def __init__(self, manifest: dict):
        self.n, self.roi, self.hm = manifest["n_keypoints"], manifest["roi_size"], manifest["heatmap_size"]
        self.condition = manifest["condition"]
        self.heat = np.zeros((self.n, 2))
        self.d0 = np.zeros((1, self.n, 2))
        self.steps = []
        self.anchors = []                                            # the encoder's anchor inputs

    def session(self, path, *args, **kw):
        name = Path(path).stem
        io = {"initializer": ({"roi": ["B", 3, self.roi, self.roi]},
                              {"heatmaps": ["B", self.n, self.hm, self.hm], "f_app": ["B", 8, 4, 4]}),
              "encoder": ({"f_app": ["B", 8, 4, 4], **({"anchor": ["B", self.n, 2]}
                                                       if self.condition == "heatmap_argmax" else {})},
                          {"f_enc": ["B", 16, 8]}),
              "step": ({"d_k": ["B", "M", self.n, 2], "k": ["B"], "f_enc": ["B", 16, 8]},
                       {"d0_hat": ["B", "M", self.n, 2]})}
        ins, outs = io[name]
        arg = lambda d: [SimpleNamespace(name=k, shape=v) for k, v in d.items()]
        return SimpleNamespace(get_inputs=lambda: arg(ins), get_outputs=lambda: arg(outs),
                               get_providers=lambda: ["CPUExecutionProvider"],
                               run=lambda names, feed: getattr(self, name)(feed))

    def initializer(self, feed):
        """Blobs at `heat` (N,2) for every ROI of the batch, or at heat[b] for ROI b when heat is (>=B,N,2)."""
        B = len(feed["roi"])
        heat = self.heat[:B] if self.heat.ndim == 3 and len(self.heat) >= B else \
            np.broadcast_to(self.heat, (B,) + self.heat.shape[-2:])
        c = (heat + 1.0) / 2.0 * self.hm - 0.5                       # cell coords of the blob centres
        g = np.arange(self.hm)
        hm = np.exp(-((g[None, None, None, :] - c[:, :, 0, None, None]) ** 2
                      + (g[None, None, :, None] - c[:, :, 1, None, None]) ** 2) / 2)
        return [hm.astype(np.float32), np.zeros((B, 8, 4, 4), np.float32)]

    def encoder(self, feed):
        if "anchor" in feed:
            self.anchors.append(np.array(feed["anchor"]))
        return [np.zeros((len(feed["f_app"]), 16, 8), np.float32)]

    def step(self, feed):
        self.steps.append((feed["d_k"].shape, float(feed["k"][0])))
        return [np.broadcast_to(self.d0, feed["d_k"].shape).astype(np.float32)]


@pytest.fixture(scope="module")
def stub_bundle(tmp_path_factory) -> Path:
    """A single-object duck manifest (from the per-object bundles shipped before lmo8) over
    placeholder graph files (PnP translation)."""
    b = tmp_path_factory.mktemp("models") / "duck_stub"
    b.mkdir()
    m = json.loads(DUCK.read_text())
    for g in ("initializer", "encoder", "step"):
        (b / f"{g}.onnx").write_bytes(g.encode())
        m["graphs"][g] = {"file": f"{g}.onnx", "sha256": hashlib.sha256(g.encode()).hexdigest()}
    m.update(translation="pnp", default_mode="heatmap")
    (b / "manifest.json").write_text(json.dumps(m))
    return b


@pytest.fixture
def stubs(stub_bundle, monkeypatch) -> StubGraphs:
    """Every session the estimator builds is a stub of this StubGraphs."""
    g = StubGraphs(json.loads((stub_bundle / "manifest.json").read_text()))
    monkeypatch.setattr(estimator, "make_session", g.session)
    monkeypatch.setattr(estimator, "AdaptiveSession", g.session)
    return g


def view(est):
    """(uv (N,2) px of the keypoints at the known pose, their box, its ROI, uv in normalised ROI coords)."""
    uv = project(est.kp3d, R_GT, T_GT, K)
    lo, hi = uv.min(0), uv.max(0)
    box = [*lo, *(hi - lo + 1)]
    roi = roi_from_bbox(box, est.roi_size, est.pad_ratio)
    return uv, box, roi, roi.image_to_norm(uv)


def assert_pose_is_the_truth(pose):
    assert pose.success, pose.reason
    assert rotation_error_deg(pose.R, R_GT) < 1e-3 and np.abs(pose.t - T_GT).max() < 0.05, (pose.R, pose.t)


def test_keypoints_are_the_mean_of_the_M_samples_and_a_perfect_fit_scores_1(stub_bundle, stubs):
    """Four sample sets, truth + offsets that cancel over M: the keypoints are the truth (sample 0
    alone is pixels off), the pose is the known pose, the score is 1 (all inliers, RMSE 0)."""
    est = estimator.PoseEstimator(load_bundle(stub_bundle), threads=1)
    uv, box, roi, n = view(est)
    rng = np.random.default_rng(0)
    off = rng.normal(0, 0.05, (4, est.bundle.manifest.n_keypoints, 2))
    stubs.d0 = n[None] + off - off.mean(0)
    img = np.zeros((480, 640, 3), np.uint8)
    pose = est.predict(img, K, box, diffusion=True, samples=4, steps=3)
    assert [s for s, _ in stubs.steps] == [(1, 4, len(uv), 2)] * 3              # 3 DDIM steps on M = 4 sets
    assert [k for _, k in stubs.steps] == [100.0, 67.0, 33.0]
    np.testing.assert_allclose(pose.samples_2d, roi.norm_to_image(stubs.d0), atol=1e-3)
    np.testing.assert_allclose(pose.keypoints_2d, uv, atol=1e-3)
    assert np.abs(roi.norm_to_image(stubs.d0[0]) - uv).max() > 2.0            # the first sample is not the mean
    assert_pose_is_the_truth(pose)
    assert pose.pnp_path == "fast" and pose.n_inliers == len(uv)
    assert pose.score == pytest.approx(1.0, abs=1e-6)


def test_the_score_is_the_inlier_share_when_the_fit_is_exact(stub_bundle, stubs):
    """Heatmap mode, 24 of 32 heatmap peaks on the truth and 8 shifted 20+ px: PnP keeps the 24,
    and the score is (inliers / N) / (1 + (RMSE / 2 px)^2) = 0.75."""
    est = estimator.PoseEstimator(load_bundle(stub_bundle), threads=1)
    uv, box, roi, n = view(est)
    stubs.heat = n.copy()
    stubs.heat[::4] += 0.4
    pose = est.predict(np.zeros((480, 640, 3), np.uint8), K, box, diffusion=False)
    assert not stubs.steps and pose.samples_2d is None
    np.testing.assert_allclose(np.delete(pose.keypoints_2d, np.s_[::4], 0), np.delete(uv, np.s_[::4], 0), atol=0.01)
    assert_pose_is_the_truth(pose)
    assert pose.n_inliers == 24
    assert pose.score == pytest.approx(0.75, abs=1e-4)


@pytest.mark.parametrize("batch", [False, True], ids=["predict", "predict_batch"])
def test_the_samples_reach_the_pnp_fallback(stub_bundle, stubs, batch):
    """Two sample sets, each right on alternate keypoints and 60+ px off on the others: their mean
    is wrong everywhere, so the fast path fails and only PnP's fallback, on the M x N sample points,
    finds the known pose; the sample spread PnP reports is half the gap between the two sets."""
    est = estimator.PoseEstimator(load_bundle(stub_bundle), threads=1)
    uv, box, roi, n = view(est)
    rng = np.random.default_rng(1)
    ang = rng.uniform(0, 2 * np.pi, len(n))
    off = 0.7 * np.stack([np.cos(ang), np.sin(ang)], 1)
    d0 = np.stack([n, n])
    d0[0, 1::2] += off[1::2]
    d0[1, 0::2] += off[0::2]
    stubs.d0 = d0
    img = np.zeros((480, 640, 3), np.uint8)
    if batch:
        pose = est.predict_batch(img, K, [box], diffusion=True, samples=2, steps=2)[0][0]
    else:
        pose = est.predict(img, K, box, diffusion=True, samples=2, steps=2)
    s = roi.norm_to_image(d0)
    assert np.linalg.norm(pose.keypoints_2d - uv, axis=1).min() > 10.0        # the mean: wrong everywhere
    assert pose.spread_px == pytest.approx(np.median(np.linalg.norm(s[0] - s[1], axis=1)) / 2, rel=1e-4)
    assert pose.pnp_path == "fallback" and pose.n_inliers == len(uv)
    assert_pose_is_the_truth(pose)


@pytest.mark.parametrize("from_manifest", [False, True], ids=["views=3", "bundle's views"])
def test_views_map_each_crop_back_through_its_own_roi_and_take_the_median(stub_bundle, stubs, tmp_path,
                                                                          from_manifest):
    """Three views of the box (roi.view_boxes: the box, 10 % larger, 10 % smaller): views 0 and 2 see
    the keypoints where they are, view 1 sees them 25 px off. Each view's keypoints go back to the
    image through its own ROI and the per-keypoint median is the truth; view 1 alone is not."""
    import shutil
    from sixd_infer.bundle import configure_bundle
    from sixd_infer.roi import view_boxes
    b = stub_bundle
    if from_manifest:                                   # the manifest's views are the default
        b = tmp_path / "duck3"
        shutil.copytree(stub_bundle, b)
        assert configure_bundle(b, views=3, diffusion_views=3).views == 3
    est = estimator.PoseEstimator(load_bundle(b), threads=1)
    uv, box, _, _ = view(est)
    rois = [roi_from_bbox(vb, est.roi_size, est.pad_ratio) for vb in view_boxes(box, 3)]
    assert rois[1].side == pytest.approx(1.1 * rois[0].side) and rois[2].side == pytest.approx(0.9 * rois[0].side)
    stubs.heat = np.stack([r.image_to_norm(uv + (25.0 if i == 1 else 0.0)) for i, r in enumerate(rois)])
    img = np.zeros((480, 640, 3), np.uint8)
    pose = est.predict(img, K, box, diffusion=False, **({} if from_manifest else {"views": 3}))
    assert pose.views == 3 and pose.to_dict()["views"] == 3
    np.testing.assert_allclose(pose.keypoints_2d, uv, atol=0.05)
    assert_pose_is_the_truth(pose)
    one = est.predict(img, K, box, diffusion=False, views=1)           # the box alone: view 0, the truth
    assert one.views == 1
    assert_pose_is_the_truth(one)
    # the diffusion path: one denoising, on the box's own ROI, anchored at the views' median
    stubs.d0 = rois[0].image_to_norm(uv)[None]
    dif = est.predict(img, K, box, diffusion=True, samples=2, steps=2, **({} if from_manifest else {"views": 3}))
    assert dif.views == 3 and dif.samples_2d.shape == (2, len(uv), 2) and len(stubs.steps) == 2
    assert len(stubs.anchors) == 1 and stubs.anchors[0].shape == (1, len(uv), 2)
    np.testing.assert_allclose(rois[0].norm_to_image(stubs.anchors[0][0]), uv, atol=0.05)
    assert_pose_is_the_truth(dif)
    stubs.heat = stubs.heat[1:2]                                       # every crop sees the shifted keypoints
    off = est.predict(img, K, box, diffusion=False, views=3)
    assert np.abs(off.keypoints_2d - uv).max() > 5.0
    est.predict(img, K, box, diffusion=True, views=3, samples=2, steps=2)
    assert np.abs(rois[0].norm_to_image(stubs.anchors[1][0]) - uv).max() > 5.0   # the anchor is the views'
    with pytest.raises(estimator.SixdError, match="views must be one of"):
        est.predict(img, K, box, diffusion=False, views=4)


def test_diagnose_runs_each_column_in_its_own_mode(stub_bundle, stubs, lmo_root, tmp_path, monkeypatch):
    """`sixd diagnose` on the first duck target of LM-O: the denoiser stub returns the GT keypoints
    of the GT box's ROI, the heatmap stub the same shifted by 0.2 (a tenth of the ROI side). The
    diffusion column through the GT box must be exact (0 px, ADD 100 %), the heatmap column 0.1 S
    px off; through the detector's box both are the same points in that box's ROI."""
    monkeypatch.delenv("SIXD_MODEL_DIR", raising=False)
    dets = lmo_root / "detections" / "cosypose-maskrcnn-pbr_lmo-test.json"
    ds = BopDataset(lmo_root)
    t = min((t for t in ds.targets() if t.obj_id == 9), key=lambda t: (t.scene_id, t.im_id))
    (g,) = ds.gt(t.scene_id, t.im_id, 9)
    Kt = ds.K(t.scene_id, t.im_id)
    h, w = read_rgb(ds.image_path(t.scene_id, t.im_id)).shape[:2]
    m = load_bundle(stub_bundle).manifest
    uv = project(m.objects[0].keypoints_3d, g.R, g.t, Kt)
    boxes = {"gt": projected_box(ds.model_points(9, max_points=2000), g.R, g.t, Kt, w, h),
             "det": top_detections(load_detections(dets), t.scene_id, t.im_id, 9, 1)[0].bbox}
    rois = {b: roi_from_bbox(v, m.roi_size, m.pad_ratio) for b, v in boxes.items()}
    n = rois["gt"].image_to_norm(uv)
    stubs.d0, stubs.heat = n[None], n + [0.2, 0.0]
    out = tmp_path / "d.json"
    r = CliRunner().invoke(app, ["diagnose", str(lmo_root), "--detections", str(dets), "--objects", "duck",
                                 "--model-dir", str(stub_bundle.parent), "--limit", "1", "--json", str(out)])
    assert r.exit_code == 0, r.output
    s = json.loads(out.read_text())["9"]
    assert s["n_targets"] == 1 and stubs.steps                                 # the denoiser ran
    assert s["kp_err_px_gt_diffusion"] == pytest.approx(0.0, abs=0.01)
    assert s["add_gt_diffusion"] == 100.0 and s["rot_err_deg_gt_diffusion"] < 0.01
    assert s["kp_err_px_gt_heatmap"] == pytest.approx(0.1 * rois["gt"].side, abs=0.02)
    for m, pos in (("diffusion", n), ("heatmap", stubs.heat)):
        err = np.median(np.linalg.norm(rois["det"].norm_to_image(pos) - uv, axis=1))
        assert s[f"kp_err_px_det_{m}"] == pytest.approx(err, abs=0.02), m
