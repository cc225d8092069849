"""Metrics against hand-computed truth (and a brute-force nearest neighbour)."""
import json
import math
from pathlib import Path

import numpy as np
import pytest

from sixd_infer import metrics
from sixd_infer.metrics import add, add_or_adds, add_s, adi, auc, recall

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data"
LMO = SHARED / "lmo"


def rot(axis, deg):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    a = math.radians(deg)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(a) * K + (1 - math.cos(a)) * K @ K


@pytest.fixture
def cloud():
    return np.random.default_rng(0).uniform(-50, 50, (500, 3))


def test_identity_is_zero(cloud):
    R, t = rot([1, 2, 3], 40), np.array([10.0, -20.0, 800.0])
    assert add(R, t, R, t, cloud) == pytest.approx(0, abs=1e-9)
    assert adi(R, t, R, t, cloud) == pytest.approx(0, abs=1e-9)
    assert add_or_adds(R, t, R, t, cloud, symmetric=True) == pytest.approx(0, abs=1e-9)


def test_translation_offset_is_that_offset(cloud):
    R, t = rot([0, 1, 0], 25), np.array([0.0, 0.0, 700.0])
    off = np.array([3.0, 4.0, 0.0])  # |off| = 5 mm
    assert add(R, t + off, R, t, cloud) == pytest.approx(5.0, abs=1e-9)
    # a sparse model (points 100 mm apart): the nearest estimated point is the shifted one
    sparse = np.array([[0, 0, 0], [100, 0, 0], [0, 100, 0], [0, 0, 100]], float)
    assert adi(R, t + off, R, t, sparse) == pytest.approx(5.0, abs=1e-9)
    # on a dense model ADD-S can only be smaller
    assert adi(R, t + off, R, t, cloud) <= 5.0 + 1e-9


def test_add_s_of_symmetric_box_turned_by_its_symmetry():
    # a box 80 x 40 x 20 mm sampled on a grid: symmetric under 180 deg about z
    g = np.linspace(-1, 1, 9)
    box = np.array([[x * 40, y * 20, z * 10] for x in g for y in g for z in g])
    R_g, t_g = rot([1, 1, 0], 30), np.array([5.0, 0.0, 600.0])
    S = rot([0, 0, 1], 180)
    R_e, t_e = R_g @ S, t_g  # the estimate is the GT turned by the symmetry
    assert adi(R_e, t_e, R_g, t_g, box) == pytest.approx(0, abs=1e-9)
    e_add = add(R_e, t_e, R_g, t_g, box)
    # hand: ADD = mean 2 * sqrt(x^2 + y^2) over the grid
    assert e_add == pytest.approx(np.mean(2 * np.hypot(box[:, 0], box[:, 1])), rel=1e-12)
    assert e_add > 40
    assert add_or_adds(R_e, t_e, R_g, t_g, box, symmetric=True) == pytest.approx(0, abs=1e-9)
    assert add_or_adds(R_e, t_e, R_g, t_g, box, symmetric=False) == pytest.approx(e_add)
    assert add_s is adi


@pytest.mark.skipif(not LMO.is_dir(), reason="shared LM-O data not present")
def test_real_eggbox_turned_by_its_listed_symmetry():
    from sixd_infer.bop import load_model_points

    info = json.loads((LMO / "models" / "models_info.json").read_text())["10"]
    S = np.array(info["symmetries_discrete"][0], float).reshape(4, 4)
    pts = load_model_points(LMO / "models" / "obj_000010.ply")
    R_g, t_g = rot([0.3, -1, 0.2], 70), np.array([-40.0, 30.0, 900.0])
    R_e, t_e = R_g @ S[:3, :3], R_g @ S[:3, 3] + t_g
    d = info["diameter"]
    assert adi(R_e, t_e, R_g, t_g, pts) < 0.01 * d  # the symmetry is nearly exact
    assert add(R_e, t_e, R_g, t_g, pts) > 0.4 * d


def test_adi_matches_brute_force_and_bop_formulation(cloud):
    rng = np.random.default_rng(1)
    pts = cloud[:300]
    for _ in range(5):
        R_e, R_g = rot(rng.normal(size=3), rng.uniform(0, 180)), rot(rng.normal(size=3), 20)
        t_e, t_g = rng.normal(0, 20, 3) + [0, 0, 500], np.array([0, 0, 500.0])
        pe = pts @ R_e.T + t_e
        pg = pts @ R_g.T + t_g
        brute = np.sqrt(((pg[:, None, :] - pe[None, :, :]) ** 2).sum(-1)).min(1).mean()
        assert adi(R_e, t_e, R_g, t_g, pts) == pytest.approx(brute, rel=1e-10)
        # the numpy fallback used without scipy
        q = (pg - t_e) @ R_e
        assert metrics._nn_dist(pts, q).mean() == pytest.approx(brute, rel=1e-8)
        # ADD-S <= ADD always (the corresponding point is one candidate)
        assert adi(R_e, t_e, R_g, t_g, pts) <= add(R_e, t_e, R_g, t_g, pts) + 1e-9


def test_auc_of_a_known_error_list():
    # n = 5; finite errors <= 100: 10, 20, 50 (150 and inf fail). VOCap rectangles:
    # [0,10]*1/5 + [10,20]*2/5 + [20,50]*3/5 + [50,100]*3/5 = 2 + 4 + 18 + 30 = 54 -> 0.54
    assert auc([150, 10, np.inf, 50, 20]) == pytest.approx(0.54, abs=1e-12)
    # closed form (m * max - sum_{j<m} d_j) / (n * max)
    assert auc([150, 10, np.inf, 50, 20]) == pytest.approx((3 * 100 - 30) / 500)
    assert auc([0.0, 0.0, 0.0]) == pytest.approx(1.0)
    assert auc([np.inf, 101.0]) == 0.0
    assert math.isnan(auc([]))
    # max_mm scales thresholds: errors in cm with max 10
    assert auc([1.0, 2.0, 5.0, 15.0, np.inf], max_mm=10) == pytest.approx(0.54)
    # ties: [10, 10, 30] of n=4 -> (3*100 - 20) / 400
    assert auc([10, 10, 30, 200]) == pytest.approx(280 / 400)


def test_auc_against_threshold_sweep():
    # VOCap = exact area of the step curve acc(th) = #(e <= th)/n plus d_m / (n * max)
    rng = np.random.default_rng(3)
    e = np.concatenate([rng.uniform(0, 130, 60), [np.inf] * 5])
    th = np.linspace(0, 100, 200001)
    acc = np.searchsorted(np.sort(e), th, side="right") / e.size  # #(e <= th) / n
    trapezoid = getattr(np, "trapezoid", None) or np.trapz
    exact = trapezoid(acc, th) / 100
    dm = np.sort(e[e <= 100])[-1]
    assert auc(e) == pytest.approx(exact + dm / (e.size * 100), abs=1e-4)


def test_recall_is_strict():
    assert recall([9.99, 10.0, 10.01], diameter=100) == pytest.approx(1 / 3)
    assert recall([0.0, np.inf, np.nan, 5.0], diameter=100) == pytest.approx(0.5)
    assert recall([19.9, 20.0], diameter=100, frac=0.2) == pytest.approx(0.5)
    assert math.isnan(recall([], diameter=100))


def test_adi_is_the_definition_for_any_matrix(cloud):
    """A scaled, reflected or zero R is no rigid motion: ADD-S then follows its definition (nearest
    estimated point in the camera frame), not the R^T shortcut that would reward R = 0."""
    from scipy.spatial import cKDTree
    R_g, t = rot([0, 1, 1], 25), np.array([5.0, 0.0, 700.0])
    for R_e in (np.zeros((3, 3)), 1e-9 * np.eye(3), 2.0 * R_g, R_g @ np.diag([1.0, 1.0, -1.0])):
        est = cloud @ R_e.T + t
        ref = cKDTree(est).query(cloud @ R_g.T + t)[0].mean()
        assert adi(R_e, t, R_g, t, cloud) == pytest.approx(ref, rel=1e-9)
    assert adi(np.zeros((3, 3)), t, R_g, t, cloud) > 20.0         # R = 0 is far from a pose, not 0 mm
    assert metrics.is_rotation(R_g) and not metrics.is_rotation(R_g @ np.diag([1.0, 1.0, -1.0]))
    assert not metrics.is_rotation(np.full((3, 3), np.nan)) and not metrics.is_rotation(1.01 * R_g)
