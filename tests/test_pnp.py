"""sixd_infer.pnp against independent truth: synthetic poses, a least-squares oracle, real T-LESS data."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from sixd_infer.errors import SixdError
from sixd_infer.pnp import PoseResult, project, rotation_error_deg, solve_multi, solve_pnp

from sixd_infer.objects import LMO_K as K_LMO  # noqa: E402
T_LMO = np.array([50.0, -30.0, 900.0])
DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def _rotation(rng) -> np.ndarray:
    return cv2.Rodrigues(rng.normal(size=3))[0]


def _scene(rng, n=128, noise_px=0.0, outlier_frac=0.0):
    """A typical LM-O view: keypoints uniform in a 100 mm box, centre at (50, -30, 900) mm."""
    R = _rotation(rng)
    X = rng.uniform(-50, 50, (n, 3))
    uv = project(X, R, T_LMO, K_LMO) + rng.normal(0, noise_px, (n, 2))
    out = rng.permutation(n)[: int(round(outlier_frac * n))]
    uv[out] = uv.mean(axis=0) + rng.uniform(-120, 120, (len(out), 2))
    inl = np.ones(n, bool)
    inl[out] = False
    return R, T_LMO.copy(), X, uv, inl


def _oracle(uv, X, K, R, t):
    """Least squares on the true inliers, started at the true pose: the best any robust solver can do."""
    rvec, tvec = cv2.solvePnPRefineLM(X, uv, K, None, cv2.Rodrigues(R)[0], t.reshape(3, 1).copy(),
                                      (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-15))
    return cv2.Rodrigues(rvec)[0], tvec.reshape(3)


# --- helpers --------------------------------------------------------------------------------------


def test_project_matches_cv2_and_rotation_error_is_exact_near_zero():
    rng = np.random.default_rng(0)
    R = _rotation(rng)
    X = rng.uniform(-50, 50, (20, 3))
    ref = cv2.projectPoints(X, cv2.Rodrigues(R)[0], T_LMO, K_LMO, None)[0].reshape(-1, 2)
    assert np.allclose(project(X, R, T_LMO, K_LMO), ref, atol=1e-9)
    for deg in (1e-9, 1e-4, 3.0, 90.0, 179.5):
        D = cv2.Rodrigues(np.array([0.3, -0.5, 0.81]) / np.linalg.norm([0.3, -0.5, 0.81]) * np.radians(deg))[0]
        assert rotation_error_deg(R, R @ D) == pytest.approx(deg, rel=1e-6)


# --- single instance --------------------------------------------------------------------------------


def test_exact_projections_recover_the_pose_to_float64_precision():
    # Measured: worst 7.5e-14 deg and 2.6e-12 mm over 50 random rotations (LM converges to ~1e-13).
    rng = np.random.default_rng(1)
    for _ in range(10):
        R, t, X, uv, _ = _scene(rng)
        res = solve_pnp(uv, X, K_LMO, diameter_mm=173.0)
        assert isinstance(res, PoseResult) and res.success and res.path == "fast", res.reason
        assert res.n_inliers == 128 and res.inliers.all()
        assert rotation_error_deg(R, res.R) < 1e-6
        assert np.linalg.norm(res.t - t) < 1e-6
        assert res.rmse_px < 1e-6 and res.reason == "" and res.spread_px is None


def test_noise_and_half_outliers_match_the_outlier_free_oracle():
    # 1 px noise + 50 % gross outliers. The issue asked < 0.5 deg / < 2 mm per pose; that is below the
    # statistical limit here: least squares on the 64 true inliers from the true pose (the oracle) has a
    # median error of ~0.55 deg / ~2.6 mm (100 trials; max 1.3 deg / 13 mm). So assert what a robust solver
    # can do: land on the oracle's answer (the outliers cost nothing), and the oracle-level medians.
    rng = np.random.default_rng(3)
    err_r, err_t, same = [], [], 0
    for _ in range(20):
        R, t, X, uv, inl = _scene(rng, noise_px=1.0, outlier_frac=0.5)
        res = solve_pnp(uv, X, K_LMO, diameter_mm=173.0)
        assert res.success, res.reason
        Ro, to = _oracle(uv[inl], X[inl], K_LMO, R, t)
        d_r, d_t = rotation_error_deg(Ro, res.R), np.linalg.norm(to - res.t)
        assert d_r < 0.5 and d_t < 3.0
        same += d_r < 0.01 and d_t < 0.05
        assert abs(res.n_inliers - 64) <= 6
        err_r.append(rotation_error_deg(R, res.R))
        err_t.append(np.linalg.norm(res.t - t))
    assert same >= 17  # identical to the oracle in (nearly) every trial
    assert np.median(err_r) < 0.8 and np.median(err_t) < 4.0
    assert max(err_r) < 1.5 and max(err_t) < 15.0


def _corrupted_mean(rng, m=5, bad_frac=0.4):
    """Each sample set is right on 60 % of the keypoints and grossly wrong on the rest, so the mean
    is right only where all 5 are right (~8 % of keypoints): the fast path on the mean must fail."""
    R, t, X, uv, _ = _scene(rng)
    samples = uv[None] + rng.normal(0, 1.0, (m, len(X), 2))
    bad = rng.random((m, len(X))) < bad_frac
    samples[bad] = uv.mean(axis=0) + rng.uniform(-120, 120, (int(bad.sum()), 2))
    return R, t, X, samples.mean(axis=0), samples


def test_fast_path_failure_is_detected_and_the_fallback_recovers():
    rng = np.random.default_rng(5)
    for _ in range(3):
        R, t, X, mean, samples = _corrupted_mean(rng)
        fast = solve_pnp(mean, X, K_LMO, samples_2d=samples, use_fallback=False)
        assert not fast.success and fast.path == "failed" and "too few inliers" in fast.reason
        res = solve_pnp(mean, X, K_LMO, samples_2d=samples, diameter_mm=173.0)
        assert res.success and res.path == "fallback", res.reason
        assert rotation_error_deg(R, res.R) < 1.0 and np.linalg.norm(res.t - t) < 6.0
        assert res.n_inliers >= 120 and res.rmse_px < 2.5
        # spread: median RMS distance of a keypoint's 5 samples to their mean (outlier samples inflate it)
        assert res.spread_px is not None and res.spread_px > 10.0


def test_spread_of_tight_samples_is_their_noise_level():
    rng = np.random.default_rng(6)
    R, t, X, uv, _ = _scene(rng)
    samples = uv[None] + rng.normal(0, 0.5, (5, 128, 2))
    res = solve_pnp(samples.mean(axis=0), X, K_LMO, samples_2d=samples)
    assert res.success and res.path == "fast"
    # RMS 2D distance to the mean of 5 draws of N(0, 0.5^2 I): 0.5 * sqrt(2 * 4/5) ~ 0.63 px
    assert 0.5 < res.spread_px < 0.75


def test_implausible_depth_for_the_diameter_fails_with_a_reason():
    rng = np.random.default_rng(7)
    R, t, X, uv, _ = _scene(rng)
    near = solve_pnp(uv, X / 1000.0, K_LMO, diameter_mm=173.0)  # 3D points in metres by mistake
    assert not near.success and "implausibly near" in near.reason
    far = solve_pnp(uv, X, K_LMO, diameter_mm=0.173)  # diameter in metres by mistake
    assert not far.success and "implausibly far" in far.reason


def test_pure_noise_fails_with_a_reason():
    rng = np.random.default_rng(8)
    X = rng.uniform(-50, 50, (128, 3))
    uv = rng.uniform([100, 100], [500, 400], (128, 2))
    res = solve_pnp(uv, X, K_LMO, samples_2d=uv[None] + rng.normal(0, 30, (5, 128, 2)))
    assert not res.success and res.path == "failed" and res.reason
    assert np.isfinite(res.R).all() and np.isfinite(res.t).all()


@pytest.mark.parametrize("case", ["three_points", "collinear_3d", "coincident_3d", "nan_2d", "inf_3d",
                                  "zero_focal", "nan_K", "shape", "nan_samples", "image_line", "text"])
def test_degenerate_inputs_give_a_failure_result_not_an_exception(case):
    rng = np.random.default_rng(9)
    R, t, X, uv, _ = _scene(rng, n=20)
    K = K_LMO.copy()
    samples = None
    if case == "three_points":
        X, uv = X[:3], uv[:3]
    elif case == "collinear_3d":
        X = np.outer(np.linspace(-50, 50, 20), [1.0, 2.0, 0.5])
        uv = project(X, R, t, K)
    elif case == "coincident_3d":
        X = np.repeat(X[:3], 7, axis=0)[:20]
    elif case == "nan_2d":
        uv[4, 1] = np.nan
    elif case == "inf_3d":
        X[2, 0] = np.inf
    elif case == "zero_focal":
        K[0, 0] = 0.0
    elif case == "nan_K":
        K[1, 2] = np.nan
    elif case == "shape":
        uv = uv[:, :1]
    elif case == "nan_samples":
        samples = np.repeat(uv[None], 5, axis=0)
        samples[2, 3, 0] = np.nan
    elif case == "image_line":  # planar points whose plane contains the camera centre
        X = np.c_[rng.uniform(-50, 50, (20, 2)), np.zeros(20)]
        R = cv2.Rodrigues(np.array([np.pi / 2, 0.0, 0.0]))[0]
        t = np.array([0.0, 0.0, 900.0])
        uv = project(X, R, t, K)
    elif case == "text":
        uv = [["a", "b"]] * 20
    res = solve_pnp(uv, X, K, samples_2d=samples)
    assert not res.success and res.path == "failed" and res.reason, res
    if samples is None:  # solve_multi takes no samples
        assert solve_multi(uv, X, K) == []


def test_invalid_parameters_raise_sixd_error():
    rng = np.random.default_rng(10)
    _, _, X, uv, _ = _scene(rng, n=10)
    with pytest.raises(SixdError):
        solve_pnp(uv, X, K_LMO, threshold_px=0.0)
    with pytest.raises(SixdError):
        solve_multi(uv, X, K_LMO, max_instances=0)


# --- several instances ------------------------------------------------------------------------------


def test_multi_finds_two_synthetic_instances_and_ignores_a_symmetric_flip():
    rng = np.random.default_rng(11)
    X = rng.uniform(-50, 50, (300, 3))
    R1, R2 = _rotation(rng), _rotation(rng)
    t1, t2 = np.array([-120.0, 0.0, 900.0]), np.array([130.0, 20.0, 950.0])
    flip = R1 @ cv2.Rodrigues(np.array([0.0, np.pi, 0.0]))[0]  # 180 deg about the model y axis
    uv = np.concatenate([project(X[:120], R1, t1, K_LMO), project(X[120:220], R2, t2, K_LMO),
                         project(X[220:260], flip, t1, K_LMO)])  # 40 flipped points on instance 1's pixels
    uv = uv + rng.normal(0, 0.5, uv.shape)
    uv = np.concatenate([uv, rng.uniform([0, 0], [640, 480], (40, 2))])
    out = solve_multi(uv, X, K_LMO, max_instances=4)
    assert len(out) == 2
    for (R, t), r in zip([(R1, t1), (R2, t2)], out):
        assert rotation_error_deg(R, r.R) < 0.5 and np.linalg.norm(r.t - t) < 5.0
        assert r.path == "multi" and r.success and r.inliers.shape == (300,)
    assert out[0].inliers[:120].mean() > 0.95 and out[1].inliers[120:220].mean() > 0.95


def _tless():
    d = DATA / "pnp_tless"
    if not (d / "tless.txt").exists():
        pytest.skip(f"real T-LESS correspondences not found at {d} (see ../shared/data/SOURCES.md)")
    c = np.loadtxt(d / "tless.txt")  # u v X Y Z per line
    K = np.loadtxt(d / "tless_intrinsics.txt")  # 3x3
    gt = np.loadtxt(d / "tless_poses.txt").reshape(-1, 3, 4)  # one row-major 3x4 [R|t] (mm) per line
    assert c.shape == (1886, 5) and K.shape == (3, 3) and gt.shape == (2, 3, 4)
    return c[:, :2], c[:, 2:], K, gt


def _match(out, gt):
    """For each GT pose the (rot deg, t mm) of the closest returned pose."""
    return [min(((rotation_error_deg(g[:, :3], r.R), float(np.linalg.norm(g[:, 3] - r.t))) for r in out),
                key=lambda e: e[0] / 10 + e[1] / 20) for g in gt]


def test_tless_two_instances_found():
    uv, X, K, gt = _tless()
    out = solve_multi(uv, X, K, max_instances=3)
    (r0, t0), (r1, t1) = _match(out, gt)
    # Measured (OpenCV 5.1): GT1 2.8 deg / 14.6 mm (304 points), GT0 9.6 deg / 19.2 mm (211 points), and a
    # third pose (77 points, 46 % footprint coverage) right of GT0 where no GT instance is annotated.
    assert r1 < 10.0 and t1 < 20.0
    # GT0 meets the 10 deg / 20 mm with the default settings (OpenCV's RANSAC is deterministic for
    # fixed input), but only just: its correspondences support a ridge of poses (see the next test), so
    # other RANSAC settings land at 8.8 deg / 26.5 mm or 13 deg / 11.5 mm.
    assert r0 < 10.0 and t0 < 20.0
    # no slot is spent on the 180-degree flip of GT1 (240 correspondences support it)
    assert all(min(rotation_error_deg(g[:, :3], r.R) for g in gt) < 60.0 or r.n_inliers < 100 for r in out)
    centres = [r.t for r in out]
    assert all(np.linalg.norm(a - b) > 50.0 for i, a in enumerate(centres) for b in centres[i + 1:])
    assert len(out) <= 3 and out[0].n_inliers >= out[-1].n_inliers


def test_tless_instance0_accuracy_is_limited_by_the_data():
    # The pose that best explains GT0's own correspondences (LM from the GT pose on its points within
    # 4 px, re-selected until stable) is itself ~7 deg / ~30 mm from GT: the correspondences are biased.
    uv, X, K, gt = _tless()
    R, t = gt[0][:, :3], gt[0][:, 3]
    for _ in range(20):
        m = np.linalg.norm(project(X, R, t, K) - uv, axis=1) < 4.0
        R, t = _oracle(uv[m], X[m], K, R, t)
    assert rotation_error_deg(gt[0][:, :3], R) > 5.0 and np.linalg.norm(t - gt[0][:, 3]) > 20.0
