"""Farthest point sampling on the CAD surface."""
import numpy as np

from sixd_models.keypoints import farthest_point_sampling, surface_keypoints


def test_fps_greedy_choices_on_a_grid():
    g = np.linspace(-1, 1, 5)
    pts = np.array(np.meshgrid(g, g, g)).reshape(3, -1).T
    idx = farthest_point_sampling(pts, 10)
    assert len(set(idx.tolist())) == 10
    assert np.allclose(np.abs(pts[idx[0]]), 1.0)                     # a corner (farthest from centroid)
    assert np.allclose(pts[idx[1]], -pts[idx[0]])                     # then the opposite corner
    # Greedy invariant: each pick maximises the distance to those already picked.
    for i in range(2, 10):
        d = np.linalg.norm(pts[:, None] - pts[idx[:i]][None], axis=-1).min(1)
        assert np.isclose(d[idx[i]], d.max())


def test_fps_spread_beats_random(lmo_root):
    from sixd_models.render import load_mesh
    mesh = load_mesh(lmo_root / "models" / "obj_000009.ply")
    kp = surface_keypoints(mesh.vertices, mesh.faces, 32, n_surface=5000, seed=0)
    assert kp.shape == (32, 3)
    lo, hi = mesh.vertices.min(0), mesh.vertices.max(0)
    assert np.all(kp >= lo - 1e-3) and np.all(kp <= hi + 1e-3)
    d = np.linalg.norm(kp[:, None] - kp[None], axis=-1) + np.eye(32) * 1e9
    rnd = mesh.vertices[np.random.default_rng(0).choice(len(mesh.vertices), 32, replace=False)]
    dr = np.linalg.norm(rnd[:, None] - rnd[None], axis=-1) + np.eye(32) * 1e9
    assert d.min() > dr.min()                          # FPS keeps points apart
    assert np.array_equal(kp, surface_keypoints(mesh.vertices, mesh.faces, 32, n_surface=5000, seed=0))
