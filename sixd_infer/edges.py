"""Edge-based pose refinement: the mesh's outer contour at a pose, moved onto the photo's edges.

RAPID (Harris & Stennett, "RAPID - a video rate object tracker", BMVC 1990) in the form of
Drummond & Cipolla ("Real-time visual tracking of complex structures", PAMI 2002): sample points
along the outer silhouette of the mesh projected at the pose, search along each point's image
normal for the strongest edge whose gradient is parallel to that normal, and solve for the 6D
motion that moves the points onto those edges (Gauss-Newton on the normal distances, Tukey
weights, Levenberg damping, and a weak prior that holds the mesh near where it started), coarse
to fine over the search radius. The refined pose is kept unless less of its contour lies on edges
(by more than ACCEPT_MARGIN). Given the object's visible mask (a detection's), the edges are the mask's
outline instead of the photo's, first moved by a few px onto the photo's edges (outline_offset): a
Mask R-CNN mask is coarse and sits inside the object; clutter and the object's inner edges drop out.

numpy + cv2 only. Conventions: x_cam = R @ x_model + t, t in mm, pixels (u, v) as in OpenCV; the
image is (H, W, 3) uint8 RGB.

    model = EdgeModel.from_mesh(vertices_mm, faces)
    grad = image_gradients(image, pose_region(model, K, R, t))   # [, mask (H,W) bool]
    res = refine_pose(model, grad, K, R, t)            # EdgeResult: R, t, score_before, score_after
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from .errors import SixdError
from .pnp import project

# Defaults, chosen on the held-out renders (docs/EXPERIMENTS.md, "Edge refinement").
ITERATIONS = 5            # Gauss-Newton steps; the search radius shrinks linearly over them
FIRST_RADIUS = 0.08       # the first step's search radius, share of the object's projected size
LAST_RADIUS_PX = 3.0      # the last step's search radius px
MIN_RADIUS_PX = 4.0       # the first radius is never below this
STEP_PX = 2.0             # contour sample spacing px
COS_MIN = 0.7             # an edge counts where |gradient . normal| >= COS_MIN |gradient|
EDGE_PERCENTILE = 75.0    # ... and |gradient . normal| exceeds this percentile of the region's magnitude
NEAR_WEIGHT = 1.0         # an edge at offset s of radius r weighs (1 - NEAR_WEIGHT (s / (r + 1))^2) x its strength
SUBPIXEL = True           # bilinear samples along the normal and a parabola's vertex; False: nearest pixels
TUKEY_C = 4.685           # Tukey's biweight constant (95 % efficiency), in MAD-scaled px
DAMPING = 0.1             # Levenberg: diag(A) x DAMPING added to the normal equations
PRIOR = 0.2               # the prior's total weight, as a share of the matched edge points' count
PRIOR_POINTS = 32         # mesh vertices the prior holds near their pixels at the start
MIN_POINTS = 12           # fewer edge matches than this end the refinement
SCORE_RADIUS_PX = 2       # edge_score: an edge within this distance of a contour point
ACCEPT_MARGIN = -0.03     # the refined pose is kept unless its edge_score falls by more than 0.03
MASK_REACH = 4            # with a visible mask: its outline is moved by up to this many px onto the photo's edges


@dataclass(frozen=True)
class EdgeModel:
    """A mesh for contour extraction: vertices (V,3) mm, faces (F,3), face normals and centres (F,3),
    and its interior edges: adjacency (E,2) the two faces, adjacency_edges (E,2) the two vertices."""

    vertices: np.ndarray
    faces: np.ndarray
    face_normals: np.ndarray
    face_centers: np.ndarray
    adjacency: np.ndarray
    adjacency_edges: np.ndarray

    @classmethod
    def from_mesh(cls, vertices, faces) -> "EdgeModel":
        """From a closed triangle mesh: vertices (V,3) mm, faces (F,3) int vertex indices. Faces that
        share an edge are paired in sorted order of the edge (an edge of more than two faces pairs
        them in turn)."""
        v = np.asarray(vertices, np.float64)
        f = np.asarray(faces, np.int64)
        if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3 or len(f) < 4 \
                or not np.isfinite(v).all() or f.min() < 0 or f.max() >= len(v):
            raise SixdError("an edge model needs vertices (V,3) and faces (F,3) indexing them")
        tri = v[f]
        nrm = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)
        edges = np.sort(f[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
        key = edges[:, 0] * len(v) + edges[:, 1]
        order = np.argsort(key, kind="stable")
        same = np.flatnonzero(key[order][1:] == key[order][:-1])
        pairs = np.stack([order[same], order[same + 1]], 1)
        return cls(v, f, nrm, tri.mean(1), pairs // 3, edges[pairs[:, 0]])


def load_edge_model(path: str | Path) -> EdgeModel:
    """An edge model from an .npz with `vertices` (V,3) float mm and `faces` (F,3) int (a bundle's)."""
    try:
        with np.load(path, allow_pickle=False) as z:
            return EdgeModel.from_mesh(z["vertices"], z["faces"])
    except (OSError, KeyError, ValueError) as e:
        raise SixdError(f"edge model {path}: cannot read it ({e.__class__.__name__}); add it again with "
                        "`sixd configure BUNDLE --edge-models MODELS_DIR`") from None


@dataclass(frozen=True)
class Gradients:
    """Image gradients of a region: gxy (h,w,2) float32, the x and y derivatives (Sobel of the
    Gaussian-smoothed image, per pixel the colour channel of largest magnitude), the region's origin
    (x0, y0) px in the image, the edge threshold (EDGE_PERCENTILE of the region's magnitude), and
    where a mask was given, the px its outline was moved by onto the image's edges (outline_offset)."""

    gxy: np.ndarray
    x0: int
    y0: int
    threshold: float
    mask_offset: int | None = None


def signed_distance(mask: np.ndarray) -> np.ndarray:
    """(h,w) float32 px: each pixel centre's distance to the outline of the (h,w) bool mask, negative
    inside; the outline runs between pixels, so the pixels on either side of it are at -0.5 and +0.5."""
    m = mask.astype(np.uint8)
    d_out = cv2.distanceTransform(1 - m, cv2.DIST_L2, 3)          # outside: to the nearest mask pixel
    d_in = cv2.distanceTransform(m, cv2.DIST_L2, 3)               # inside: to the nearest outside pixel
    return np.where(m > 0, 0.5 - d_in, d_out - 0.5).astype(np.float32)


def outline_offset(magnitude: np.ndarray, sd: np.ndarray, reach: int) -> int:
    """The offset k px (|k| <= reach, outward positive) of the mask's outline moved onto the image's
    edges: the k for which the pixels next to the level line sd = k (|sd - k| <= 0.5, the pixels on its
    two sides) have the strongest mean gradient magnitude (h,w)."""
    best, k_best = -1.0, 0
    for k in range(-reach, reach + 1):
        on = np.abs(sd - k) <= 0.5 + 1e-3
        v = float(magnitude[on].mean()) if on.any() else -1.0
        if v > best:
            best, k_best = v, k
    return k_best


def smoothed_sobel(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The x and y derivatives (h,w,c) float32 of an (h,w[,c]) float32 array: Sobel (3x3) of its Gaussian
    smoothing (sigma 1 px), edges replicated."""
    g = cv2.GaussianBlur(a, (0, 0), 1.0, borderType=cv2.BORDER_REPLICATE)
    g = g.reshape(g.shape[0], g.shape[1], -1)
    return (cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3).reshape(g.shape),
            cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3).reshape(g.shape))


def image_gradients(image: np.ndarray, region=None, mask: np.ndarray | None = None) -> Gradients:
    """Gradients of the (H,W,3) uint8 image within region [x0, y0, x1, y1] px (clipped; None: all).
    mask (H,W) bool, the object's visible pixels (a detection's mask): the gradients are those of the
    mask instead, its outline first moved by outline_offset (up to MASK_REACH px) onto the image's
    edges, so that only the object's own outline counts, placed where the photo has it."""
    H, W = image.shape[:2]
    x0, y0, x1, y1 = (0, 0, W, H) if region is None else (
        int(np.clip(np.floor(region[0]), 0, W - 1)), int(np.clip(np.floor(region[1]), 0, H - 1)),
        int(np.clip(np.ceil(region[2]), 1, W)), int(np.clip(np.ceil(region[3]), 1, H)))
    x1, y1 = max(x1, x0 + 1), max(y1, y0 + 1)
    gx, gy = smoothed_sobel(image[y0:y1, x0:x1].astype(np.float32))
    mag = gx * gx + gy * gy
    ch = mag.argmax(-1)[..., None]
    if mask is not None:                           # the mask's outline, moved onto the photo's edges, is the edge map
        sd = signed_distance(np.asarray(mask[y0:y1, x0:x1], bool))
        magnitude = np.sqrt(np.take_along_axis(mag, ch, -1)[..., 0])
        offset = outline_offset(magnitude, sd, MASK_REACH) if MASK_REACH else 0
        mx, my = smoothed_sobel((sd <= offset).astype(np.float32))
        gxy = np.stack([mx[..., 0], my[..., 0]], -1)
        return Gradients(gxy, x0, y0, max(float(np.abs(gxy).max()), 1e-6) / 4, offset)
    gxy = np.stack([np.take_along_axis(gx, ch, -1)[..., 0], np.take_along_axis(gy, ch, -1)[..., 0]], -1)
    thr = float(np.sqrt(np.percentile(np.take_along_axis(mag, ch, -1), EDGE_PERCENTILE)))
    return Gradients(gxy, x0, y0, thr)


def pose_region(model: EdgeModel, K: np.ndarray, R: np.ndarray, t: np.ndarray, margin: float = 0.25):
    """[x0, y0, x1, y1] px: the mesh's projected box at the pose, grown by `margin` of its size on
    every side plus 8 px (the refinement's search reach)."""
    pv = project(model.vertices, R, t, K)
    lo, hi = pv.min(0), pv.max(0)
    pad = margin * (hi - lo).max() + 8
    return [lo[0] - pad, lo[1] - pad, hi[0] + pad, hi[1] + pad]


def contour_points(model: EdgeModel, R: np.ndarray, t: np.ndarray, K: np.ndarray, step_px: float = STEP_PX):
    """Points on the outer silhouette of the mesh at pose (R, t): model points X (P,3) mm, their
    pixels p (P,2) and outward unit normals n (P,2); None when the mesh is not all in front of the
    camera or projects to no silhouette. The contour generator (edges between a front- and a
    back-facing face) is sampled every step_px; a sample is on the outer silhouette when one side
    of it is outside every contour-generator line (a flood fill of the canvas from its corner)."""
    c = -R.T @ t                                   # camera centre in model coordinates
    front = np.einsum("ij,ij->i", model.face_normals, model.face_centers - c) < 0
    e = model.adjacency_edges[front[model.adjacency[:, 0]] != front[model.adjacency[:, 1]]]
    if len(e) == 0:
        return None
    A, B = model.vertices[e[:, 0]], model.vertices[e[:, 1]]
    if min((A @ R[2]).min(), (B @ R[2]).min()) + t[2] <= 1e-3:
        return None
    pa, pb = project(A, R, t, K), project(B, R, t, K)
    L = np.linalg.norm(pb - pa, axis=1)
    n = np.maximum(1, np.ceil(L / step_px).astype(np.int64))
    idx = np.repeat(np.arange(len(e)), n)
    frac = (np.arange(len(idx)) - (np.cumsum(n) - n)[idx] + 0.5) / n[idx]
    X = A[idx] + (B[idx] - A[idx]) * frac[:, None]
    p = pa[idx] + (pb[idx] - pa[idx]) * frac[:, None]
    d = (pb - pa)[idx] / np.maximum(L[idx], 1e-9)[:, None]
    nrm = np.stack([-d[:, 1], d[:, 0]], 1)
    lo = np.floor(np.minimum(pa.min(0), pb.min(0))) - 6
    hi = np.ceil(np.maximum(pa.max(0), pb.max(0))) + 7
    W, H = int(hi[0] - lo[0]), int(hi[1] - lo[1])
    if W * H > 16_000_000:
        return None
    canvas = np.zeros((H, W), np.uint8)
    cv2.polylines(canvas, list(np.round(np.stack([pa, pb], 1) - lo).astype(np.int32)), False, 1, lineType=cv2.LINE_8)
    cv2.floodFill(canvas, np.zeros((H + 2, W + 2), np.uint8), (0, 0), 2, flags=4)
    outside = canvas == 2

    def out(q):
        qi = np.round(q - lo).astype(np.int64)
        return outside[np.clip(qi[:, 1], 0, H - 1), np.clip(qi[:, 0], 0, W - 1)]

    a, b = out(p + 2 * nrm), out(p - 2 * nrm)
    keep = a != b
    nrm = np.where(b[:, None], -nrm, nrm)           # outward: towards the outside side
    return X[keep], p[keep], nrm[keep]


def bilinear(img: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """img (h,w[,c]) sampled at float pixel positions x, y (any shape), clamped to the image."""
    h, w = img.shape[:2]
    x = np.clip(x, 0, w - 1.001)
    y = np.clip(y, 0, h - 1.001)
    x0, y0 = x.astype(np.int64), y.astype(np.int64)
    fx, fy = x - x0, y - y0
    if img.ndim == 3:
        fx, fy = fx[..., None], fy[..., None]
    return ((img[y0, x0] * (1 - fx) + img[y0, x0 + 1] * fx) * (1 - fy)
            + (img[y0 + 1, x0] * (1 - fx) + img[y0 + 1, x0 + 1] * fx) * fy)


def edge_offsets(grad: Gradients, p: np.ndarray, nrm: np.ndarray, radius: int):
    """For points p (P,2) px with unit normals (P,2): the signed offset px along the normal to the
    strongest edge within `radius` px whose gradient is parallel to the normal (COS_MIN,
    EDGE_PERCENTILE), favouring near ones (NEAR_WEIGHT), placed to a fraction of a pixel by a
    parabola through the gradient along the normal (SUBPIXEL), and that edge's strength (0: none)."""
    h, w = grad.gxy.shape[:2]
    s = np.arange(-radius, radius + 1, dtype=np.float64)
    q = p[:, None, :] - [grad.x0, grad.y0] + s[None, :, None] * nrm[:, None, :]
    if not SUBPIXEL:
        q = np.rint(q)
    ok = (q[..., 0] >= 0) & (q[..., 0] <= w - 1) & (q[..., 1] >= 0) & (q[..., 1] <= h - 1)
    gq = bilinear(grad.gxy, q[..., 0], q[..., 1])
    ex, ey = gq[..., 0], gq[..., 1]
    dot = np.abs(ex * nrm[:, None, 0] + ey * nrm[:, None, 1])
    strong = ok & (dot >= COS_MIN * np.sqrt(ex * ex + ey * ey)) & (dot > grad.threshold)
    e = np.where(strong, dot, 0.0) * np.maximum(1 - NEAR_WEIGHT * (s / (max(radius, 1) + 1)) ** 2, 1e-3)[None]
    rows = np.arange(len(p))
    k = e.argmax(1)
    km, kp = np.maximum(k - 1, 0), np.minimum(k + 1, len(s) - 1)
    a, b, c = dot[rows, km], dot[rows, k], dot[rows, kp]
    den = a - 2 * b + c
    frac = np.where(SUBPIXEL & (k > 0) & (k < len(s) - 1) & (den < 0), 0.5 * (a - c) / np.where(den < 0, den, -1.0), 0.0)
    return s[k] + np.clip(frac, -0.5, 0.5), e[rows, k]


def normal_jacobian(X_cam: np.ndarray, nrm: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(P,6) d(n . pixel) / d(omega, v) for camera-frame points X_cam (P,3) mm under the motion
    x -> exp([omega]x) x + v (omega radians, v mm), with image directions nrm (P,2)."""
    x, y, z = X_cam[:, 0], X_cam[:, 1], X_cam[:, 2]
    du = np.stack([K[0, 0] / z, np.zeros_like(z), -K[0, 0] * x / z ** 2], 1)     # d u / d X_cam
    dv = np.stack([np.zeros_like(z), K[1, 1] / z, -K[1, 1] * y / z ** 2], 1)
    g = nrm[:, :1] * du + nrm[:, 1:] * dv                                          # (P,3)
    xg = np.stack([y * g[:, 2] - z * g[:, 1], z * g[:, 0] - x * g[:, 2], x * g[:, 1] - y * g[:, 0]], 1)
    return np.concatenate([xg, g], 1)                        # d/d omega of g . (omega x X) = X x g


def prior_points(model: EdgeModel) -> np.ndarray:
    """The PRIOR_POINTS (or so) mesh vertices the prior holds, (Q,3) mm."""
    return model.vertices[:: max(1, len(model.vertices) // PRIOR_POINTS)]


def prior_rows(X_cam: np.ndarray, anchors_px: np.ndarray, K: np.ndarray):
    """The prior's rows: the Jacobian (2Q,6) of the pixels of camera-frame points X_cam (Q,3) mm (x
    rows, then y rows) and the residuals (2Q,) px from their pixels now to anchors_px (Q,2)."""
    p = project(X_cam, np.eye(3), np.zeros(3), K)
    q = len(X_cam)
    axes = np.repeat(np.eye(2), q, axis=0)                   # x rows, then y rows
    return (normal_jacobian(np.concatenate([X_cam, X_cam]), axes, K),
            np.concatenate([anchors_px[:, 0] - p[:, 0], anchors_px[:, 1] - p[:, 1]]))


def solve_update(J: np.ndarray, r: np.ndarray, Jp: np.ndarray | None = None, rp: np.ndarray | None = None,
                 wp: float = 0.0, rounds: int = 3) -> np.ndarray:
    """The damped, Tukey-reweighted least-squares solution delta (6,) of J delta = r (P,6), (P,) px,
    with prior rows Jp delta = rp (Q,6), (Q,) of fixed weight wp each."""
    delta = np.zeros(J.shape[1])
    for _ in range(rounds):
        rr = r - J @ delta
        u = rr / (TUKEY_C * max(1.0, 1.4826 * float(np.median(np.abs(rr)))))
        w = np.where(np.abs(u) < 1, (1 - u * u) ** 2, 0.0)
        A, b = (J * w[:, None]).T @ J, (J * w[:, None]).T @ r
        if Jp is not None and wp > 0:
            A, b = A + wp * Jp.T @ Jp, b + wp * Jp.T @ rp
        delta = np.linalg.solve(A + np.diag(np.diag(A) * DAMPING + 1e-9), b)
    return delta


def edge_score(model: EdgeModel, grad: Gradients, K: np.ndarray, R: np.ndarray, t: np.ndarray,
               contour=None) -> float:
    """Share of the outer-contour points with a parallel edge within SCORE_RADIUS_PX (0 when none);
    contour: contour_points(model, R, t, K) when already computed."""
    c = contour_points(model, R, t, K) if contour is None else contour
    if c is None or len(c[0]) < MIN_POINTS:
        return 0.0
    return float(np.mean(edge_offsets(grad, c[1], c[2], SCORE_RADIUS_PX)[1] > 0))


@dataclass
class EdgeResult:
    """R (3,3), t (3,) mm after refinement (the input pose where it was not accepted), the
    edge_score before and after, whether the refined pose was taken, and the steps run."""

    R: np.ndarray
    t: np.ndarray
    score_before: float
    score_after: float
    accepted: bool
    steps: int


def refine_pose(model: EdgeModel, grad: Gradients, K: np.ndarray, R: np.ndarray, t: np.ndarray,
                iterations: int | None = None, first_radius: float | None = None) -> EdgeResult:
    """Move the pose (R (3,3), t (3,) mm) so that the mesh's outer contour lies on the image edges
    (module docstring); the refined pose is taken when its edge_score is at least the input's +
    ACCEPT_MARGIN (a negative margin: unless it falls by more than that).
    iterations, first_radius: None for ITERATIONS, FIRST_RADIUS."""
    iterations = ITERATIONS if iterations is None else int(iterations)
    first_radius = FIRST_RADIUS if first_radius is None else float(first_radius)
    R0, t0 = np.asarray(R, np.float64), np.asarray(t, np.float64).reshape(3)
    if t0[2] <= 0:
        return EdgeResult(R0, t0, 0.0, 0.0, False, 0)
    pv = project(model.vertices, R0, t0, K)
    size = float(np.sqrt(max(np.prod(pv.max(0) - pv.min(0)), 1.0)))
    Q = prior_points(model)
    anchors = project(Q, R0, t0, K)
    R1, t1, steps, s0 = R0, t0, 0, None
    for radius in np.linspace(max(MIN_RADIUS_PX, first_radius * size), LAST_RADIUS_PX, iterations):
        c = contour_points(model, R1, t1, K)
        if s0 is None:
            s0 = edge_score(model, grad, K, R0, t0, c)
        if c is None or len(c[0]) < MIN_POINTS:
            break
        X, p, nrm = c
        off, strength = edge_offsets(grad, p, nrm, int(round(radius)))
        hit = strength > 0
        if hit.sum() < MIN_POINTS:
            break
        Jp, rp = prior_rows(Q @ R1.T + t1, anchors, K)
        delta = solve_update(normal_jacobian(X[hit] @ R1.T + t1, nrm[hit], K), off[hit], Jp, rp,
                             PRIOR * hit.sum() / len(rp))
        dR = cv2.Rodrigues(delta[:3].reshape(3, 1))[0]
        R1, t1 = dR @ R1, dR @ t1 + delta[3:]
        steps += 1
        if t1[2] <= 0:
            return EdgeResult(R0, t0, s0, 0.0, False, steps)
    if steps == 0:
        return EdgeResult(R0, t0, s0 or 0.0, s0 or 0.0, False, 0)
    s1 = edge_score(model, grad, K, R1, t1)
    ok = s1 >= s0 + ACCEPT_MARGIN
    return EdgeResult(R1 if ok else R0, t1 if ok else t0, s0, s1, ok, steps)
