"""Training stages on the tiny config: targets, checkpoints, resume, the forward process batch."""
import json
from dataclasses import replace

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from sixd_models.config import PRESETS, TrainConfig  # noqa: E402
from sixd_models.datasets import gaussian_heatmaps, project  # noqa: E402


def test_gaussian_heatmap_peak_at_keypoint():
    h = 16
    kp = np.array([[(5 + 0.5) / h * 2 - 1, (9 + 0.5) / h * 2 - 1]])    # cell (row 9, col 5) centre
    hm = gaussian_heatmaps(kp, h, 1.0)
    assert np.unravel_index(hm[0].argmax(), hm[0].shape) == (9, 5)
    assert abs(hm[0].max() - 1.0) < 1e-6


def test_sampler_keypoints_match_projection(tiny_data):
    """Keypoints the sampler returns are the GT projections mapped into the ROI."""
    from sixd_infer.roi import roi_from_bbox
    from sixd_models.datasets import RoiSampler, load_instances
    inst = load_instances([tiny_data], 9, 0.0)
    kp3 = np.random.default_rng(0).normal(size=(8, 3)) * 20
    s = RoiSampler(inst, kp3, PRESETS["tiny"], TrainConfig())
    b = s.sample(3, np.random.default_rng(0), augment=False)
    assert b["roi"].shape == (3, 3, 64, 64) and b["heatmaps"].shape == (3, 8, 16, 16)
    # Recompute one sample independently.
    rng = np.random.default_rng(0)
    i = rng.integers(0, len(inst), 3)[0]
    it = inst[i]
    roi = roi_from_bbox(it.bbox, 64, 1.5)
    uv = project(kp3, it.R, it.t, it.K)
    assert np.allclose(b["keypoints"][0], 2 * (uv - (roi.cx, roi.cy)) / roi.side, atol=1e-5)


def test_checkpoint_resume_continues(tiny_run, tiny_data, lmo_root):
    from sixd_models import train as tr
    log = [json.loads(x) for x in (tiny_run / "log.jsonl").read_text().splitlines()]
    assert [r["iter"] for r in log if r["stage"] == 1] == [1, 2, 3, 4]
    ck = tr.load_checkpoint(tiny_run / "stage1.pt")
    assert ck["iteration"] == 4
    # Resume with a larger budget: picks up at iteration 4, not 0.
    tc = replace(TrainConfig(**ck["train_cfg"]), stage1_iters=5)
    cfg = PRESETS["tiny"]
    import shutil
    run2 = tiny_run.parent / "resume_copy"
    shutil.copytree(tiny_run, run2)
    tr.stage1(run2, [tiny_data], 9, ck["keypoints_3d"], cfg, tc, ck["meta"])
    log2 = [json.loads(x) for x in (run2 / "log.jsonl").read_text().splitlines()]
    assert [r["iter"] for r in log2 if r["stage"] == 1] == [1, 2, 3, 4, 5]
    assert tr.load_checkpoint(run2 / "stage1.pt")["iteration"] == 5


def test_diffusion_batch_at_k_equals_K_is_the_moc_sample(tiny_run, tiny_data):
    """The training forward process at k = K gives exactly the MoC samples the runtime starts from."""
    from sixd_infer.diffusion import cosine_alpha_bar, forward_sample
    from sixd_infer.moc import fit_moc, sample_moc
    from sixd_models.datasets import RoiSampler, load_instances
    from sixd_models.train import load_checkpoint, models_from_checkpoint
    ck = load_checkpoint(tiny_run / "stage2.pt")
    cfg, init, den = models_from_checkpoint(ck)
    abar = cosine_alpha_bar(cfg.diffusion_steps)
    s = RoiSampler(load_instances([tiny_data], 9, 0.0), ck["keypoints_3d"], cfg, TrainConfig())
    b = s.sample(2, np.random.default_rng(0))
    with torch.no_grad():
        hm, _ = init(torch.from_numpy(b["roi"]))
    moc = fit_moc(hm.numpy(), n_kernels=cfg.n_kernels, n_iter=cfg.moc_iters)
    d_K, mu = sample_moc(moc, 3, np.random.default_rng(1), clip=cfg.clip)
    d0 = b["keypoints"][:, None]
    assert np.allclose(forward_sample(d0, mu, d_K - mu, abar[-1]), d_K, atol=1e-6)
    assert np.allclose(forward_sample(d0, mu, d_K - mu, abar[0]), np.broadcast_to(d0, d_K.shape), atol=1e-6)
