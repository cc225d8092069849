"""Pose error metrics, one formula per function (as bop_toolkit ``pose_error.py``).

Poses map model to camera: x_cam = R @ x_model + t; R (3, 3), t (3,) or (3, 1) in mm; model
points ``pts`` (N, 3) in mm. Errors are in mm.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

from .pnp import rotation_error_deg

try:  # scipy gives exact nearest neighbours fast; without it a chunked brute force is used
    from scipy.spatial import cKDTree as _KDTree
except ImportError:  # pragma: no cover - scipy is installed wherever the tests run
    _KDTree = None


def transform_pts(pts: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """R @ x + t for every row x of pts (N, 3) -> (N, 3)."""
    return np.asarray(pts, np.float64) @ np.asarray(R, np.float64).T + np.asarray(
        t, np.float64).reshape(1, 3)


def add(R_e, t_e, R_g, t_g, pts) -> float:
    """ADD (Hinterstoisser et al., ACCV 2012): mean_x ||(R_e x + t_e) - (R_g x + t_g)||, mm."""
    d = transform_pts(pts, R_e, t_e) - transform_pts(pts, R_g, t_g)
    return float(np.linalg.norm(d, axis=1).mean())


def re_sym(R_e, R_g, symmetries=()) -> float:
    """Rotation error (Hodan et al., ECCVW 2016, BOP's ``re``) up to discrete symmetries, degrees:
    min over S in {I} + symmetries of the geodesic angle between R_e and R_g S_R. symmetries: (4,4)
    model -> model transforms (models_info ``symmetries_discrete``); only their rotations count."""
    Rg = np.asarray(R_g, np.float64)
    return min([rotation_error_deg(R_e, Rg)] +
               [rotation_error_deg(R_e, Rg @ np.asarray(S, np.float64).reshape(4, 4)[:3, :3]) for S in symmetries])


def build_tree(pts: np.ndarray):
    """A nearest-neighbour index over model points (N, 3), reusable by :func:`adi`."""
    pts = np.asarray(pts, np.float64)
    if _KDTree is None:
        return pts
    # sliding-midpoint tree: 2-3x faster than the balanced default for far-off (wrong) poses
    return _KDTree(pts, leafsize=32, balanced_tree=False, compact_nodes=False)


def _nn_dist(index, query: np.ndarray) -> np.ndarray:
    if _KDTree is not None and isinstance(index, _KDTree):
        # threads pay off only for large queries (thread start-up ~1 ms)
        return index.query(query, k=1, workers=-1 if len(query) >= 5000 else 1)[0]
    ref = np.asarray(index.data if hasattr(index, "data") else index, np.float64)
    out = np.empty(len(query))
    ref_sq = (ref ** 2).sum(1)
    for i in range(0, len(query), 512):  # exact brute force, chunked to bound memory
        q = query[i:i + 512]
        d2 = (q ** 2).sum(1)[:, None] - 2.0 * q @ ref.T + ref_sq[None, :]
        out[i:i + 512] = np.sqrt(np.maximum(d2.min(1), 0.0))
    return out


def is_rotation(R, tol: float = 1e-3) -> bool:
    """R (3,3) finite with R^T R = I (max abs deviation <= tol) and det R = +1: a proper rotation."""
    R = np.asarray(R, np.float64)
    return bool(R.shape == (3, 3) and np.all(np.isfinite(R)) and np.abs(R.T @ R - np.eye(3)).max() <= tol
                and np.linalg.det(R) > 0)


def adi(R_e, t_e, R_g, t_g, pts, tree=None) -> float:
    """ADD-S / ADI (Hinterstoisser et al., ACCV 2012): mean over model points x of the distance
    from R_g x + t_g to the nearest estimated-pose point R_e y + t_e (y over the model), mm.

    Computed in the estimate's model frame (distances are rigid-invariant): nearest model point
    to R_e^T (R_g x + t_g - t_e), so one index over ``pts`` (``tree`` from :func:`build_tree`)
    serves every pose. Equals bop_toolkit's ``adi``.
    """
    R_e = np.asarray(R_e, np.float64)
    if not is_rotation(R_e):         # the model-frame shortcut needs R_e^-1 = R_e^T: the definition instead
        return float(_nn_dist(build_tree(transform_pts(pts, R_e, t_e)), transform_pts(pts, R_g, t_g)).mean())
    q = (transform_pts(pts, R_g, t_g) - np.asarray(t_e, np.float64).reshape(1, 3)) @ R_e
    if tree is None:
        tree = build_tree(pts)
    return float(_nn_dist(tree, q).mean())


add_s = adi


def add_or_adds(R_e, t_e, R_g, t_g, pts, symmetric: bool, tree=None) -> float:
    """ADD(-S): ADD-S (:func:`adi`) for a symmetric object, else ADD (:func:`add`), mm."""
    if symmetric:
        return adi(R_e, t_e, R_g, t_g, pts, tree)
    return add(R_e, t_e, R_g, t_g, pts)


def auc(errors_mm: Sequence[float], max_mm: float = 100.0) -> float:
    """Area under the accuracy-threshold curve for thresholds 0..max_mm, normalised to [0, 1]
    (Xiang et al., RSS 2018, PoseCNN; YCB-Video toolbox ``VOCap``).

    Errors above ``max_mm`` (or inf / nan: missing estimates) count as failures. As in VOCap,
    the curve takes on (d_{i-1}, d_i] the accuracy i/n reached at its right end, i.e. with the m
    finite sorted errors d_1 <= ... <= d_m <= max_mm out of n:
    AUC = (m * max_mm - sum_{j<m} d_j) / (n * max_mm). (The exact step-curve area is smaller by
    d_m / (n * max_mm) <= 1/n.) nan for an empty list.
    """
    e = np.asarray(errors_mm, np.float64).reshape(-1)
    n = e.size
    if n == 0:
        return float("nan")
    d = np.sort(e[np.isfinite(e) & (e <= max_mm)])
    if d.size == 0:
        return 0.0
    acc = np.arange(1, d.size + 1) / n
    mrec = np.concatenate(([0.0], d, [max_mm]))
    mpre = np.concatenate(([0.0], acc, [acc[-1]]))
    mpre = np.maximum.accumulate(mpre)
    i = np.nonzero(mrec[1:] != mrec[:-1])[0] + 1
    return float(((mrec[i] - mrec[i - 1]) * mpre[i]).sum() / max_mm)


def recall(errors: Sequence[float], diameter: float, frac: float = 0.1) -> float:
    """Fraction of errors strictly below frac * diameter (the ADD(-S) 0.1d criterion,
    Hinterstoisser et al. 2012), in [0, 1]; inf / nan count as failures; nan if empty."""
    e = np.asarray(errors, np.float64).reshape(-1)
    if e.size == 0:
        return float("nan")
    return float(np.mean(np.nan_to_num(e, nan=np.inf) < frac * float(diameter)))
