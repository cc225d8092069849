"""PnP for the runtime: a fast RANSAC path, a Progressive-X-style fallback, and multi-instance PnP.

numpy + cv2 only. Conventions: x_cam = R @ x_model + t, t in mm, pixels (u, v) as in OpenCV.

    res = solve_pnp(points_2d, points_3d, K, samples_2d=samples)     # PoseResult
    poses = solve_multi(points_2d, points_3d, K, max_instances=3)    # list[PoseResult]

Data problems (fewer than 4 points, NaN, collinear points, K with a zero focal length, a pose
that fails the checks) never raise: they give ``PoseResult(success=False, path="failed",
reason=...)``. Invalid *parameters* (threshold <= 0, ...) are caller bugs and raise SixdError.

References: Barath & Matas, "Progressive-X: Efficient, Anytime, Multi-Model Fitting Algorithm",
ICCV 2019 (propose -> validate -> optimise, Tanimoto similarity of preference vectors);
Torr & Zisserman, "MLESAC", CVIU 2000 (the truncated-quadratic MSAC cost).
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .errors import SixdError

# Defaults chosen by measurement (benchmarks/bench_pnp.py --sweep;
# synthetic LM-O-like views, N=128, noise sigma 0.5-3 px per axis, 0-70 % outliers, error in excess
# of least squares on the true inliers): with LM refinement AP3P, P3P, EPnP and SQPnP minimal
# samples are equally accurate; AP3P/P3P samples (4 points) are the cheapest per RANSAC iteration
# (EPnP/SQPnP 3-10x slower at 50 % outliers). The threshold should be ~3-4 sigma: 6 px matched the
# oracle for sigma <= 2 px (4 px lost 0.24 deg on average at sigma = 2, 8 px admits near outliers).
MINIMAL_SOLVER = cv2.SOLVEPNP_AP3P
THRESHOLD_PX = 6.0  # single instance (mean keypoints)
MULTI_THRESHOLD_PX = 4.0  # solve_multi: Progressive-X's 6D-pose default, right for pnp_tless
FAST_ITERATIONS = 150  # finds a pose with >= 42 % inliers at 99 %; harder inputs go to the fallback
SAMPLE_ITERATIONS = 100  # per sample set in the fallback (proposals only: scored and refined after)
FALLBACK_ITERATIONS = 1000  # RANSAC on the union of all correspondences in the fallback
MULTI_ITERATIONS = 2000
CONFIDENCE = 0.99  # the fast path may miss (1 %): failure detection + fallback catch it
MULTI_CONFIDENCE = 0.999
_LM_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-14)


@dataclass
class PoseResult:
    """One PnP estimate.

    R (3,3) float64 model->camera; t (3,) mm. When no pose could be computed at all, R = I and
    t = 0; when a pose was computed but failed the checks it is kept (success False) for
    inspection. ``inliers`` (N,) bool over the input keypoints (for the fallback: keypoints with
    at least one of their M sample points within the threshold); ``n_inliers``
    its count; ``rmse_px`` the RMS reprojection error over the correspondences the pose was
    refined on; ``spread_px`` the spread of the M sample sets (median over keypoints of the RMS
    distance of a keypoint's samples to their mean), None without samples.
    """

    R: np.ndarray
    t: np.ndarray
    success: bool
    path: str  # solve_pnp: "fast" | "fallback" | "failed"; solve_multi: "multi"
    n_inliers: int
    inliers: np.ndarray
    rmse_px: float
    reason: str = ""
    spread_px: float | None = None


# ----------------------------------------------------------------------------------------------
# Geometry helpers


def project(points_3d: np.ndarray, R: np.ndarray, t: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pinhole projection u = K (R X + t) / z. points_3d (N,3) mm -> (N,2) px (inf behind the camera)."""
    X = np.asarray(points_3d, np.float64) @ np.asarray(R, np.float64).T + np.asarray(t, np.float64).reshape(1, 3)
    uvw = X @ np.asarray(K, np.float64).T
    z = uvw[:, 2:3]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = uvw[:, :2] / z
    uv[(z[:, 0] <= 0) | ~np.isfinite(uv).all(axis=1)] = np.inf
    return uv


def rotation_error_deg(R1: np.ndarray, R2: np.ndarray) -> float:
    """Geodesic angle between two rotations, degrees.

    theta = atan2(|vee(D - D^T)| / 2, (tr D - 1) / 2) with D = R1^T R2: the same angle as
    arccos((tr D - 1) / 2) but accurate to ~1e-14 rad near 0 (arccos resolves only ~1e-8 rad).
    """
    D = np.asarray(R1, np.float64).T @ np.asarray(R2, np.float64)
    s = 0.5 * np.linalg.norm([D[2, 1] - D[1, 2], D[0, 2] - D[2, 0], D[1, 0] - D[0, 1]])
    c = 0.5 * (np.trace(D) - 1.0)
    return float(np.degrees(np.arctan2(s, c)))


def _residuals(points_2d, points_3d, R, t, K) -> np.ndarray:
    """Reprojection error per correspondence, px (inf for points behind the camera)."""
    return np.linalg.norm(project(points_3d, R, t, K) - points_2d, axis=1)


def _msac_cost(res: np.ndarray, thr: float) -> float:
    """MSAC cost (Torr & Zisserman 2000): sum_i min(r_i^2, thr^2)."""
    return float(np.minimum(res, thr) @ np.minimum(res, thr))


def _preference(res: np.ndarray, thr: float) -> np.ndarray:
    """Soft preference of each point for a model: 1 - min(r, thr)^2 / thr^2, in [0, 1].

    It is the MSAC cost turned into a vote (1 - cost/thr^2), so scoring and validation agree.
    """
    return 1.0 - np.minimum(res, thr) ** 2 / thr**2


def _tanimoto(p: np.ndarray, q: np.ndarray) -> float:
    """Tanimoto similarity <p,q> / (|p|^2 + |q|^2 - <p,q>) of two preference vectors (Progressive-X)."""
    pq = float(p @ q)
    den = float(p @ p + q @ q) - pq
    return pq / den if den > 0 else 0.0


def _degenerate_reason(points_2d: np.ndarray, points_3d: np.ndarray) -> str:
    """'' when the correspondences can determine a pose; else why not.

    Rank tests on the scatter matrices (eigenvalue ratio 1e-12, i.e. singular values 1e-6).
    Coplanar 3D points are fine (EPnP/SQPnP/AP3P handle planes) unless their image is a line.
    """
    if len(points_3d) < 4:
        return f"need at least 4 correspondences, got {len(points_3d)}"
    if len({r.tobytes() for r in points_3d}) < 4:
        return "fewer than 4 distinct 3D points"
    for pts, what in ((points_3d, "3D points are collinear (degenerate)"),
                      (points_2d, "2D points are collinear (degenerate: the 3D points' plane passes through "
                                  "the camera centre)")):
        c = pts - pts.mean(axis=0)
        ev = np.linalg.eigvalsh(c.T @ c)[::-1]  # descending, = squared singular values
        if ev[0] <= 1e-18 or ev[1] <= 1e-12 * ev[0]:
            return what
    return ""


def _check_inputs(points_2d, points_3d, K, samples_2d):
    """Arrays as float64 plus '' or the reason they cannot be used (never raises)."""
    try:
        p2 = np.asarray(points_2d, np.float64)
        p3 = np.asarray(points_3d, np.float64)
        Km = np.asarray(K, np.float64)
        smp = None if samples_2d is None else np.asarray(samples_2d, np.float64)
    except (TypeError, ValueError) as e:
        return None, None, None, None, f"inputs are not numeric arrays ({e})"
    if p2.ndim != 2 or p2.shape[1] != 2:
        return p2, p3, Km, smp, f"points_2d must be (N, 2), got {p2.shape}"
    if p3.ndim != 2 or p3.shape[1] != 3:
        return p2, p3, Km, smp, f"points_3d must be (N, 3), got {p3.shape}"
    if len(p2) != len(p3):
        return p2, p3, Km, smp, f"{len(p2)} 2D points but {len(p3)} 3D points"
    if Km.shape != (3, 3) or not np.isfinite(Km).all():
        return p2, p3, Km, smp, "K must be a finite 3x3 matrix"
    if Km[0, 0] <= 0 or Km[1, 1] <= 0 or Km[2, 2] == 0 or np.any(Km[2, :2] != 0):
        return (p2, p3, Km, smp,
                f"K is not a valid intrinsics matrix (fx={Km[0, 0]}, fy={Km[1, 1]}, K[2]={Km[2].tolist()})")
    if Km[2, 2] != 1.0:
        Km = Km / Km[2, 2]
    if not (np.isfinite(p2).all() and np.isfinite(p3).all()):
        return p2, p3, Km, smp, "points contain NaN or inf"
    if smp is not None:
        if smp.ndim == 2 and smp.shape == p2.shape:
            smp = smp[None]
        if smp.ndim != 3 or smp.shape[1:] != p2.shape:
            return p2, p3, Km, smp, f"samples_2d must be (M, {len(p2)}, 2), got {smp.shape}"
        if not np.isfinite(smp).all():
            return p2, p3, Km, smp, "samples_2d contains NaN or inf"
    return p2, p3, Km, smp, _degenerate_reason(p2, p3)


def _sample_spread(samples: np.ndarray | None) -> float | None:
    """Median over keypoints of the RMS distance of the M samples to their mean, px."""
    if samples is None or len(samples) < 2:
        return None if samples is None else 0.0
    d2 = ((samples - samples.mean(axis=0, keepdims=True)) ** 2).sum(axis=2)  # (M, N)
    return float(np.median(np.sqrt(d2.mean(axis=0))))


# ----------------------------------------------------------------------------------------------
# Building blocks on cv2


def _ransac(p2, p3, K, thr, iterations, flags=MINIMAL_SOLVER, confidence=CONFIDENCE):
    """cv2.solvePnPRansac -> (R, t) or None. The final inlier fit is cv2's (EPnP for P3P/AP3P)."""
    if len(p3) < 4:
        return None
    try:
        ok, rvec, tvec, inl = cv2.solvePnPRansac(
            np.ascontiguousarray(p3), np.ascontiguousarray(p2), K, None, iterationsCount=int(iterations),
            reprojectionError=float(thr), confidence=confidence, flags=flags)
    except cv2.error:
        return None
    if not ok or inl is None or not np.isfinite(rvec).all() or not np.isfinite(tvec).all():
        return None
    return cv2.Rodrigues(rvec)[0], tvec.reshape(3)


def _refine_lm(p2, p3, K, R, t):
    """cv2.solvePnPRefineLM (Levenberg-Marquardt on the squared reprojection error) from (R, t)."""
    if len(p3) < 4:
        return R, t
    rvec = cv2.Rodrigues(np.asarray(R, np.float64))[0]
    tvec = np.asarray(t, np.float64).reshape(3, 1).copy()
    try:
        rvec, tvec = cv2.solvePnPRefineLM(np.ascontiguousarray(p3), np.ascontiguousarray(p2), K, None,
                                          rvec, tvec, _LM_CRITERIA)
    except cv2.error:
        return R, t
    if not (np.isfinite(rvec).all() and np.isfinite(tvec).all()):
        return R, t
    return cv2.Rodrigues(rvec)[0], tvec.reshape(3)


def _refine_on_inliers(p2, p3, K, R, t, thr, rounds=2):
    """LM on the inliers of (R, t), re-selecting inliers after each round (stops when stable).

    Returns R, t, residuals (all points), inlier mask.
    """
    res = _residuals(p2, p3, R, t, K)
    inl = res < thr
    for _ in range(rounds):
        if inl.sum() < 4:
            break
        R2, t2 = _refine_lm(p2[inl], p3[inl], K, R, t)
        res2 = _residuals(p2, p3, R2, t2, K)
        if _msac_cost(res2, thr) > _msac_cost(res, thr):  # LM must not make the robust cost worse
            break
        R, t, res = R2, t2, res2
        new = res < thr
        if np.array_equal(new, inl):
            break
        inl = new
    return R, t, res, res < thr


def _pose_problem(R, t, p2_inl, p3_inl, K, rmse, n_inl, min_inliers, max_rmse, diameter_mm) -> str:
    """'' when the pose passes the checks, else the reason (failure detection of the fast path)."""
    if R is None or not (np.isfinite(R).all() and np.isfinite(t).all()):
        return "no finite pose"
    if n_inl < min_inliers:
        return f"too few inliers ({n_inl} < {min_inliers})"
    if not np.isfinite(rmse) or rmse > max_rmse:
        return f"reprojection RMSE {rmse:.2f} px over {max_rmse:.2f} px"
    z = p3_inl @ R[2] + t[2]
    if t[2] <= 0 or np.any(z <= 0):
        return "object behind the camera"
    if _degenerate_reason(p2_inl, p3_inl):
        return "inliers are degenerate: " + _degenerate_reason(p2_inl, p3_inl)
    if diameter_mm is not None and diameter_mm > 0:
        f = 0.5 * (K[0, 0] + K[1, 1])
        if t[2] < diameter_mm:
            return f"implausibly near: depth {t[2]:.1f} mm < the object's diameter {diameter_mm:.1f} mm"
        size_px = f * diameter_mm / t[2]
        extent_px = float(np.linalg.norm(np.ptp(p2_inl, axis=0)))
        if size_px < 0.5 * extent_px or size_px < 1.0:
            return (f"implausibly far: depth {t[2]:.0f} mm makes the object {size_px:.1f} px wide "
                    f"but its inliers span {extent_px:.1f} px")
    return ""


def _no_pose(n: int, reason: str, spread=None) -> PoseResult:
    return PoseResult(np.eye(3), np.zeros(3), False, "failed", 0, np.zeros(n, bool), float("inf"), reason, spread)


# ----------------------------------------------------------------------------------------------
# Single instance


def solve_pnp(points_2d, points_3d, K, samples_2d=None, threshold_px: float = THRESHOLD_PX,
              diameter_mm: float | None = None, *, min_inliers: int = 6, min_inlier_ratio: float = 0.25,
              max_rmse_px: float | None = None, iterations: int = FAST_ITERATIONS,
              fallback_iterations: int = FALLBACK_ITERATIONS, flags: int = MINIMAL_SOLVER,
              use_fallback: bool = True) -> PoseResult:
    """Pose of one object from N 2D-3D correspondences.

    points_2d (N,2) px (the mean keypoints), points_3d (N,3) mm, K (3,3); samples_2d (M,N,2) px,
    the individual diffusion sample sets, used by the fallback and for ``spread_px``.
    Fast path: cv2.solvePnPRansac (``flags`` minimal solver, ``threshold_px``) + LM on inliers.
    It fails when inliers < max(min_inliers, min_inlier_ratio*N), inlier RMSE > max_rmse_px
    (default 0.6 * threshold: a uniform scatter inside the threshold disc has RMSE 0.71 *
    threshold), the object is behind the camera, nearer than its diameter or too far to span its
    inliers, or the output is not finite. Then the Progressive-X-style fallback runs (see
    ``_fallback``). Never raises for bad data.
    """
    if not (np.isfinite(threshold_px) and threshold_px > 0):
        raise SixdError(f"threshold_px must be a positive number of pixels, got {threshold_px}")
    p2, p3, K, smp, problem = _check_inputs(points_2d, points_3d, K, samples_2d)
    n = 0 if p2 is None or p2.ndim != 2 else len(p2)
    if problem:
        return _no_pose(n, problem)
    spread = _sample_spread(smp)
    thr = float(threshold_px)
    max_rmse = 0.6 * thr if max_rmse_px is None else float(max_rmse_px)
    need = max(int(min_inliers), int(np.ceil(min_inlier_ratio * n)), 4)
    try:
        fast = _fast(p2, p3, K, thr, iterations, flags)
        R, t, res, inl = fast if fast is not None else (None, None, None, np.zeros(n, bool))
        rmse = float(np.sqrt(np.mean(res[inl] ** 2))) if inl.any() else float("inf")
        why = _pose_problem(R, t, p2[inl], p3[inl], K, rmse, int(inl.sum()), need, max_rmse, diameter_mm)
        if not why:
            return PoseResult(R, t, True, "fast", int(inl.sum()), inl, rmse, "", spread)
        if not use_fallback:
            return _failed(R, t, inl, rmse, "fast path: " + why, spread)
        fb = _fallback(p2, p3, K, smp, thr, fallback_iterations, flags, prior=None if R is None else (R, t))
        if fb is None:
            return _failed(R, t, inl, rmse, f"fast path: {why}; fallback: no hypothesis", spread)
        Rf, tf, inl_kp, rmse_f, p2u, p3u, inl_u = fb
        why_f = _pose_problem(Rf, tf, p2u[inl_u], p3u[inl_u], K, rmse_f, int(inl_kp.sum()), need, max_rmse,
                              diameter_mm)
        if not why_f:
            return PoseResult(Rf, tf, True, "fallback", int(inl_kp.sum()), inl_kp, rmse_f, "", spread)
        return _failed(Rf, tf, inl_kp, rmse_f, f"fast path: {why}; fallback: {why_f}", spread)
    except (cv2.error, np.linalg.LinAlgError) as e:  # defensive: cv2 can throw on odd numerics
        return _no_pose(n, f"numerical failure in PnP: {e}".splitlines()[0], spread)


def _failed(R, t, inl, rmse, reason, spread) -> PoseResult:
    if R is None or not (np.isfinite(R).all() and np.isfinite(t).all()):
        R, t = np.eye(3), np.zeros(3)
    return PoseResult(np.asarray(R, np.float64), np.asarray(t, np.float64), False, "failed", int(inl.sum()),
                      inl, float(rmse), reason, spread)


def _fast(p2, p3, K, thr, iterations, flags):
    """RANSAC + LM on inliers; (R, t, residuals, inlier mask) or None."""
    hyp = _ransac(p2, p3, K, thr, iterations, flags)
    if hyp is None:
        return None
    return _refine_on_inliers(p2, p3, K, *hyp, thr)


def _fallback(p2, p3, K, samples, thr, iterations, flags, prior=None):
    """Progressive-X-style single-instance fallback.

    Correspondences: the M*N sample keypoints, each paired with its 3D keypoint (without
    samples: the N mean keypoints, i.e. a longer RANSAC). Hypotheses: the fast path's pose
    (``prior``), RANSAC on each sample set alone, and RANSAC on the union of all M*N. Each is
    scored on all M*N correspondences with the MSAC cost; the best is refined by LM on its
    inliers. Returns (R, t, keypoint inlier mask (N,), RMSE over the
    refined-on correspondences, union 2D, union 3D, union inlier mask) or None.
    """
    n = len(p2)
    sets = [p2] if samples is None else list(samples)
    p2u = np.concatenate(sets, axis=0)
    p3u = np.tile(p3, (len(sets), 1))
    hyps = [] if prior is None else [prior]
    for s in sets if samples is not None else []:
        h = _ransac(s, p3, K, thr, SAMPLE_ITERATIONS, flags)
        if h is not None:
            hyps.append(h)
    h = _ransac(p2u, p3u, K, thr, iterations, flags, MULTI_CONFIDENCE)
    if h is not None:
        hyps.append(h)
    if not hyps:
        return None
    costs = [_msac_cost(_residuals(p2u, p3u, R, t, K), thr) for R, t in hyps]
    R, t = hyps[int(np.argmin(costs))]
    R, t, res, inl_u = _refine_on_inliers(p2u, p3u, K, R, t, thr, rounds=3)
    rmse = float(np.sqrt(np.mean(res[inl_u] ** 2))) if inl_u.any() else float("inf")
    inl_kp = inl_u.reshape(len(sets), n).any(axis=0)
    return R, t, inl_kp, rmse, p2u, p3u, inl_u


# ----------------------------------------------------------------------------------------------
# Several instances from one correspondence set (Progressive-X style: propose -> validate -> optimise)


@dataclass
class _Model:
    R: np.ndarray
    t: np.ndarray
    res: np.ndarray  # (N,) residuals px on all points


def _hull_contains(hull_pts: np.ndarray, q: np.ndarray) -> np.ndarray:
    """(Q,) bool: q (Q,2) inside or on the convex hull of hull_pts (H,2)."""
    if len(hull_pts) < 3:
        return np.zeros(len(q), bool)
    h = cv2.convexHull(np.ascontiguousarray(hull_pts, np.float32), clockwise=False).reshape(-1, 2).astype(np.float64)
    if len(h) < 3:
        return np.zeros(len(q), bool)
    a, b = h, np.roll(h, -1, axis=0)
    e = b - a  # hull edges; q is inside when it lies on the same side of every edge
    cross = e[None, :, 0] * (q[:, 1:2] - a[None, :, 1]) - e[None, :, 1] * (q[:, 0:1] - a[None, :, 0])
    return np.all(cross >= 0, axis=1) | np.all(cross <= 0, axis=1)


def _hull_area(pts: np.ndarray) -> float:
    """Area px^2 of the convex hull of pts (K,2); 0 for fewer than 3 points."""
    if len(pts) < 3:
        return 0.0
    return float(cv2.contourArea(cv2.convexHull(np.ascontiguousarray(pts, np.float32))))


def _coverage(inlier_px: np.ndarray, points_3d: np.ndarray, R, t, K) -> float:
    """Share of the object's image footprint (hull of all its projected 3D points) that the
    hull of the inlier pixels covers, in [0, 1]. A pose fitted to a small patch of the object
    (ill-conditioned, often far too near or far) covers little of the footprint it implies."""
    uv = project(points_3d, R, t, K)
    uv = uv[np.isfinite(uv).all(axis=1)]
    foot = _hull_area(uv)
    return _hull_area(inlier_px) / foot if foot > 0 else 0.0


def _diameter(points_3d: np.ndarray, max_points: int = 600) -> float:
    """Largest pairwise distance of the 3D points, mm (on an even subsample of max_points)."""
    p = points_3d[:: max(1, len(points_3d) // max_points)]
    return float(np.sqrt(((p[:, None] - p[None]) ** 2).sum(-1).max()))


def _assign(models: list[_Model], thr: float) -> np.ndarray:
    """Label each point with the model that reprojects it best (-1: none within thr)."""
    if not models:
        return np.full(0, -1)
    res = np.stack([m.res for m in models])
    lab = np.argmin(res, axis=0)
    lab[res[lab, np.arange(res.shape[1])] >= thr] = -1
    return lab


def _optimise(models, p2, p3, K, thr, rounds=10):
    """Alternate: assign every point to its best model, refit each model by LM on its own points."""
    lab = _assign(models, thr)
    for _ in range(rounds):
        for j, m in enumerate(models):
            own = lab == j
            if own.sum() >= 4:
                R, t = _refine_lm(p2[own], p3[own], K, m.R, m.t)
                res = _residuals(p2, p3, R, t, K)
                if _msac_cost(res[own], thr) <= _msac_cost(m.res[own], thr):
                    m.R, m.t, m.res = R, t, res
        new = _assign(models, thr)
        if np.array_equal(new, lab):
            break
        lab = new
    return lab


def solve_multi(points_2d, points_3d, K, max_instances: int = 5, threshold_px: float = MULTI_THRESHOLD_PX, *,
                min_inliers: int | None = None, max_similarity: float = 0.5, max_overlap: float = 0.5,
                min_coverage: float = 0.2, min_separation: float = 0.5, diameter_mm: float | None = None,
                iterations: int = MULTI_ITERATIONS, max_rejections: int = 3,
                flags: int = MINIMAL_SOLVER) -> list[PoseResult]:
    """Up to ``max_instances`` poses of one object from one correspondence set (Progressive-X style).

    points_2d (N,2) px, points_3d (N,3) mm, K (3,3). Loop (Barath & Matas 2019):

    * propose: RANSAC (``flags``, ``threshold_px``) on the points that no kept pose explains and
      no rejected proposal took, then LM on its inliers;
    * validate: stop when it explains fewer than ``min_inliers`` new points (default 2 % of N,
      at least 6): no new instance. Reject it when its inlier pixels' hull covers less than
      ``min_coverage`` of the image footprint its pose implies (a fit to a small patch of the
      object), when the Tanimoto similarity of its preference vector to a kept pose's exceeds
      ``max_similarity`` (a duplicate), or when more than ``max_overlap`` of its inlier pixels
      fall inside a kept instance's visible footprint (hull of its points) -- one pixel sees one
      surface -- or its object centre (centre of the 3D points' box) lies closer than
      ``min_separation`` * diameter to a kept one's -- two rigid objects cannot interpenetrate
      (``diameter_mm`` defaults to the 3D points' largest pairwise distance). Either way it is a
      second explanation of the same object (e.g. a symmetric flip); the better supported wins;
    * optimise: assign every point to the kept pose that reprojects it best (within the
      threshold) and refit each pose by LM on its own points, until the labels settle.

    Stops at ``max_instances`` or after ``max_rejections`` rejections in a row. Returns
    PoseResults with path "multi", best supported first; ``inliers`` (N,) are the points
    assigned to that pose, ``rmse_px`` their RMS reprojection error. [] when nothing is found or
    the input is unusable (bad data never raises).
    """
    if not (np.isfinite(threshold_px) and threshold_px > 0):
        raise SixdError(f"threshold_px must be a positive number of pixels, got {threshold_px}")
    if int(max_instances) < 1:
        raise SixdError(f"max_instances must be >= 1, got {max_instances}")
    p2, p3, K, _, problem = _check_inputs(points_2d, points_3d, K, None)
    if problem:
        return []
    thr = float(threshold_px)
    n = len(p2)
    need = max(6, int(np.ceil(0.02 * n)) if min_inliers is None else int(min_inliers))
    diam = _diameter(p3) if diameter_mm is None else float(diameter_mm)
    centre = 0.5 * (p3.min(axis=0) + p3.max(axis=0))
    kept: list[_Model] = []
    pool = np.ones(n, bool)  # points proposals may still be drawn from
    rejections = 0
    try:
        while len(kept) < max_instances and rejections < max_rejections:
            cand = pool.copy()
            for m in kept:
                cand &= m.res >= thr
            if cand.sum() < need:
                break
            hyp = _ransac(p2[cand], p3[cand], K, thr, iterations, flags, MULTI_CONFIDENCE)
            if hyp is None:
                break
            R, t, _, _ = _refine_on_inliers(p2[cand], p3[cand], K, *hyp, thr)
            prop = _Model(R, t, _residuals(p2, p3, R, t, K))
            support = (prop.res < thr) & cand
            if support.sum() < need:
                break  # no new instance
            verdict = _validate(prop, kept, p2, p3, K, thr, min_coverage, max_similarity, max_overlap,
                                centre, min_separation * diam)
            if verdict == "new":
                kept.append(prop)
                rejections = 0
                _optimise(kept, p2, p3, K, thr)
                continue
            if isinstance(verdict, int) and (prop.res < thr).sum() > (_assign(kept, thr) == verdict).sum():
                kept[verdict] = prop  # the better-supported explanation of that object wins
                _optimise(kept, p2, p3, K, thr)
            pool &= ~support
            rejections += 1
        if not kept:
            return []
        lab = _optimise(kept, p2, p3, K, thr)
    except (cv2.error, np.linalg.LinAlgError):
        return []
    out = []
    for j, m in enumerate(kept):
        own = lab == j
        if own.sum() < need or m.t[2] <= 0 or np.any(p3[own] @ m.R[2] + m.t[2] <= 0):
            continue
        rmse = float(np.sqrt(np.mean(m.res[own] ** 2)))
        out.append(PoseResult(m.R, m.t, True, "multi", int(own.sum()), own, rmse, "", None))
    out.sort(key=lambda r: -r.n_inliers)
    return out


def _validate(prop: _Model, kept: list[_Model], p2, p3, K, thr, min_coverage, max_similarity, max_overlap,
              centre, min_separation_mm):
    """'new' (a new instance), 'reject', or the index of the kept instance it is another
    explanation of: its inlier pixels lie inside that instance's visible footprint, or the two
    object centres are closer than ``min_separation_mm`` (the objects would interpenetrate)."""
    inl = prop.res < thr
    if _coverage(p2[inl], p3, prop.R, prop.t, K) < min_coverage:
        return "reject"
    pref = _preference(prop.res, thr)
    if any(_tanimoto(pref, _preference(m.res, thr)) > max_similarity for m in kept):
        return "reject"
    lab = _assign(kept, thr)
    for j, m in enumerate(kept):
        inside = _hull_contains(p2[lab == j], p2[inl])
        if inside.size and inside.mean() > max_overlap:
            return j
        if np.linalg.norm((prop.R - m.R) @ centre + prop.t - m.t) < min_separation_mm:
            return j
    return "new"
