"""3D keypoints on the CAD surface by farthest point sampling (6D-Diff Sec. 3.1; PVNet, CVPR 2019)."""
from __future__ import annotations

import numpy as np
import trimesh


def farthest_point_sampling(points: np.ndarray, n: int) -> np.ndarray:
    """Greedy farthest point sampling. points (P,3) -> indices (n,) int64.

    Deterministic: starts from the point farthest from the centroid.
    """
    pts = np.asarray(points, dtype=np.float64)
    n = min(int(n), len(pts))
    idx = np.empty(n, dtype=np.int64)
    idx[0] = int(np.argmax(np.linalg.norm(pts - pts.mean(0), axis=1)))
    dist = np.linalg.norm(pts - pts[idx[0]], axis=1)
    for i in range(1, n):
        idx[i] = int(np.argmax(dist))
        dist = np.minimum(dist, np.linalg.norm(pts - pts[idx[i]], axis=1))
    return idx


def surface_keypoints(vertices: np.ndarray, faces: np.ndarray, n: int, n_surface: int = 20000,
                      seed: int = 0) -> np.ndarray:
    """N keypoints (n,3) mm on a mesh surface: FPS over n_surface area-uniform surface samples."""
    mesh = trimesh.Trimesh(vertices=vertices, faces=faces, process=False)
    pts, _ = trimesh.sample.sample_surface(mesh, n_surface, seed=seed)
    return np.asarray(pts[farthest_point_sampling(pts, n)], dtype=np.float64)
