"""Error budget of a BOP split with ground truth: where the accuracy is lost.

For every target (one instance per target: the GT instance the detection overlaps most) the
pipeline runs twice, from the detector's box and from the ground-truth box (the projected CAD
model's box), each in heatmap mode and in diffusion mode (refined as the bundle says, along the
detection's mask where the file has one), and records:
  - detection: found or not, IoU of the detection box with the GT box;
  - keypoints: per-keypoint image-px error against the GT projection of the 3D keypoints;
  - pose: ADD(-S) at 0.1 d (BOP's ADD for asymmetric, ADI for symmetric objects), the rotation
    error (deg, the closest symmetric equivalent), the depth error |z - z_gt| / z_gt (%) and the
    ADD(-S) the same pose would have with its t moved along its ray to the true depth.
Where the detection has a mask, the pose from its box also gets its visible share v = |mask & silhouette| /
|silhouette| (the silhouette: the dataset's mesh at that pose; BOP's visib_fract with the mask as the visible
pixels), and ``by_visible_share`` bins ADD, ADD at the true depth and the depth bias by v: the loss of
partly hidden objects, which the per-object medians hide.
The gap between the two boxes is what the detector costs; the keypoint error on real photographs
against the same figure on a synthetic split is the domain gap; PnP's share is the difference
between the ADD of PnP on the predicted keypoints and the ADD a keypoint error of that size allows
(see ``pnp_headroom``).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import cv2
import numpy as np

from ..errors import SixdError
from ..metrics import add_or_adds, build_tree
from ..pnp import project, rotation_error_deg, solve_pnp
from ..estimator import has_estimate, rescale_depth
from ..images import read_rgb
from .detections import load_detections, top_detections
from .inout import BopDataset

MODES = ("heatmap", "diffusion")
BOXES = ("det", "gt")
VIS_BINS = (0.0, 0.3, 0.5, 0.7, 0.8, 0.9, 1.0)     # visible-share bin edges; the last bin includes 1


def projected_box(pts: np.ndarray, R: np.ndarray, t: np.ndarray, K: np.ndarray, width: int, height: int) -> np.ndarray:
    """[x, y, w, h] px of the model points (P,3) mm projected with pose (R, t mm) and K, clipped to the image."""
    uv = project(pts, R, t, K)
    x0, y0 = np.clip(uv.min(0), 0, [width, height])
    x1, y1 = np.clip(uv.max(0), 0, [width, height])
    return np.array([x0, y0, x1 - x0, y1 - y0], float)


def box_iou(a, b) -> float:
    """Intersection over union of two [x, y, w, h] boxes."""
    ix = max(0.0, min(a[0] + a[2], b[0] + b[2]) - max(a[0], b[0]))
    iy = max(0.0, min(a[1] + a[3], b[1] + b[3]) - max(a[1], b[1]))
    inter = ix * iy
    union = a[2] * a[3] + b[2] * b[3] - inter
    return float(inter / union) if union > 0 else 0.0


def silhouette(vertices: np.ndarray, faces: np.ndarray, K: np.ndarray, R: np.ndarray, t: np.ndarray,
               shape: tuple[int, int]) -> np.ndarray:
    """(H,W) bool: the pixels the mesh (vertices (V,3) mm, faces (F,3)) covers at pose (R, t mm), each face
    filled by OpenCV at 1/4 px precision (pixel centres inside, and those on a face's far edges); all False
    where a vertex is not in front of the camera."""
    cam = vertices @ np.asarray(R, float).T + np.asarray(t, float).reshape(3)
    out = np.zeros(shape, np.uint8)
    if cam[:, 2].min() <= 1e-6:
        return out.astype(bool)
    uv = project(cam, np.eye(3), np.zeros(3), K) - 0.5   # pixel u spans [u, u + 1): its centre is at u + 0.5
    cv2.fillPoly(out, list(np.round(uv[faces] * 4).astype(np.int32)), 1, lineType=cv2.LINE_8, shift=2)
    return out.astype(bool)


def visible_share(mask: np.ndarray, sil: np.ndarray) -> float:
    """|mask & sil| / |sil| for (H,W) bool arrays: the share of a pose's silhouette that a visible mask
    covers (BOP's visib_fract with the mask for the visible pixels); 0 for an empty silhouette."""
    n = int(np.count_nonzero(sil))
    return float(np.count_nonzero(mask & sil)) / n if n else 0.0


def by_visible_share(rows, edges=VIS_BINS) -> list[dict]:
    """rows: (v, correct, correct at the true depth, 100 ln(z / z_gt)) per target -> one dict per
    non-empty bin [lo, hi) of v (the last one closed): n, ADD %, ADD % at the true depth, median depth bias %."""
    a = np.asarray(rows, float).reshape(-1, 4)
    out = []
    for i, (lo, hi) in enumerate(zip(edges[:-1], edges[1:])):
        m = (a[:, 0] >= lo) & ((a[:, 0] <= hi) if i == len(edges) - 2 else (a[:, 0] < hi))
        if m.any():
            out.append({"v": [lo, hi], "n": int(m.sum()), "add": round(100.0 * a[m, 1].mean(), 1),
                        "add_true_depth": round(100.0 * a[m, 2].mean(), 1),
                        "depth_bias_pct": round(float(np.median(a[m, 3])), 2)})
    return out


def pnp_headroom(kp3d: np.ndarray, pts: np.ndarray, R: np.ndarray, t: np.ndarray, K: np.ndarray, err_px: float,
                 rng: np.random.Generator, diameter: float, trials: int = 5, symmetric: bool = False,
                 tree=None) -> float:
    """Fraction of trials where PnP on the GT projections of kp3d (N,3) plus isotropic Gaussian noise
    of median norm err_px (px) is within 0.1 d by ADD (ADD-S if symmetric) on the model points pts
    (P,3): what PnP could reach with a keypoint error of that size and no outliers."""
    uv = project(kp3d, R, t, K)
    sigma = err_px / 1.1774                      # median of a 2D Gaussian's norm = 1.1774 sigma
    ok = 0
    for _ in range(trials):
        res = solve_pnp(uv + rng.normal(0, sigma, uv.shape), kp3d, K, diameter_mm=diameter)
        if res.success:
            ok += add_or_adds(res.R, res.t, R, t, pts, symmetric, tree) < 0.1 * diameter
    return ok / trials


@dataclass
class ObjectBudget:
    obj_id: int
    name: str
    n_targets: int = 0
    n_detected: int = 0
    iou: list = field(default_factory=list)
    kp_err: dict = field(default_factory=lambda: {(b, m): [] for b in BOXES for m in MODES})    # median px per target
    correct: dict = field(default_factory=lambda: {(b, m): [] for b in BOXES for m in MODES})   # bool per target
    headroom: dict = field(default_factory=lambda: {m: [] for m in MODES})                       # GT box
    rot_err: dict = field(default_factory=lambda: {(b, m): [] for b in BOXES for m in MODES})   # deg
    depth_err: dict = field(default_factory=lambda: {(b, m): [] for b in BOXES for m in MODES})  # % of z_gt
    depth_bias: dict = field(default_factory=lambda: {(b, m): [] for b in BOXES for m in MODES})  # 100 log(z/z_gt)
    correct_true_depth: dict = field(default_factory=lambda: {(b, m): [] for b in BOXES for m in MODES})
    correct_true_rot: dict = field(default_factory=lambda: {(b, m): [] for b in BOXES for m in MODES})
    visible: dict = field(default_factory=lambda: {m: [] for m in MODES})   # det box with a mask: by_visible_share rows

    def summary(self) -> dict:
        """Percentages and medians; ADD over all targets (a missed detection counts as wrong)."""
        pct = lambda v, n: round(100.0 * float(np.sum(v)) / max(n, 1), 1)
        med = lambda v: round(float(np.median(v)), 2) if len(v) else None
        out = {"name": self.name, "n_targets": self.n_targets,
               "detected": pct([1] * self.n_detected, self.n_targets),
               "det_iou_median": med(self.iou)}
        for b in BOXES:
            for m in MODES:
                out[f"kp_err_px_{b}_{m}"] = med(self.kp_err[(b, m)])
                out[f"add_{b}_{m}"] = pct(self.correct[(b, m)], self.n_targets)
                out[f"rot_err_deg_{b}_{m}"] = med(self.rot_err[(b, m)])
                out[f"depth_err_pct_{b}_{m}"] = med(self.depth_err[(b, m)])
                out[f"depth_bias_pct_{b}_{m}"] = med(self.depth_bias[(b, m)])
                out[f"add_true_depth_{b}_{m}"] = pct(self.correct_true_depth[(b, m)], self.n_targets)
                out[f"add_true_rot_{b}_{m}"] = pct(self.correct_true_rot[(b, m)], self.n_targets)
        for m in MODES:
            out[f"pnp_headroom_{m}"] = pct(self.headroom[m], len(self.headroom[m]))
        for m in MODES:
            out[f"visible_share_median_det_{m}"] = med([r[0] for r in self.visible[m]])
            out[f"visible_rows_det_{m}"] = [[round(r[0], 4), int(r[1]), int(r[2]), round(r[3], 3)] for r in self.visible[m]]
        return out


def diagnose(dataset_root, detections_path, objects: list[int], *, model_dir=None, limit: int | None = None,
             seed: int = 0, threads: int = 2, device: str = "cpu", precision: str | None = None,
             translation: str | None = None, progress: Callable[[int, int], None] | None = None) -> dict:
    """{obj_id: ObjectBudget.summary()} over the targets of the split's test_targets_bop19.json
    (precision "fp32" | "int8", translation as in PoseEstimator.predict)."""
    from .batch import object_estimators
    ds = BopDataset(dataset_root)
    dets = load_detections(detections_path)
    est = object_estimators(objects, model_dir, precision, threads=threads, device=device)
    targets = [t for t in ds.targets() if t.obj_id in est and ds.has_image(t.scene_id, t.im_id)
               and ds.has_gt(t.scene_id, t.im_id)]
    images = sorted({(t.scene_id, t.im_id) for t in targets})
    if limit is not None:
        kept = set(images[:limit])
        targets = [t for t in targets if (t.scene_id, t.im_id) in kept]
    if not targets:
        raise SixdError(f"no targets with images and ground truth for objects {objects} under {ds.root}")
    budgets = {o: ObjectBudget(o, est[o].objects[o].obj_name) for o in objects}
    pts = {o: ds.model_points(o, max_points=2000) for o in objects}
    trees = {o: build_tree(pts[o]) for o in objects}
    rng = np.random.default_rng(seed)
    key, img = None, None
    for i, t in enumerate(sorted(targets, key=lambda t: (t.scene_id, t.im_id))):
        e, bud, info = est[t.obj_id], budgets[t.obj_id], ds.object_info(t.obj_id)
        kp3d = e.objects[t.obj_id].keypoints_3d
        if key != (t.scene_id, t.im_id):                 # each image is read once
            key = (t.scene_id, t.im_id)
            img = read_rgb(ds.image_path(*key))
        K = ds.K(t.scene_id, t.im_id)
        gts = ds.gt(t.scene_id, t.im_id, t.obj_id)
        gt_boxes = [projected_box(pts[t.obj_id], g.R, g.t, K, img.shape[1], img.shape[0]) for g in gts]
        det = top_detections(dets, t.scene_id, t.im_id, t.obj_id, 1)
        bud.n_targets += 1
        if det:
            ious = [box_iou(det[0].bbox, b) for b in gt_boxes]
            gi = int(np.argmax(ious))
            bud.n_detected += 1
            bud.iou.append(ious[gi])
        else:
            gi = 0
        g, boxes = gts[gi], {"gt": gt_boxes[gi], "det": det[0].bbox if det else None}
        # Keypoint error against the closest symmetric-equivalent GT pose (ADD-S spirit).
        gt_uvs = [project(kp3d, g.R, g.t, K)] + [project(kp3d, g.R @ S[:3, :3], g.R @ S[:3, 3] + g.t, K)
                                                   for S in info.symmetries_discrete]
        for b in BOXES:
            for m in MODES:
                if boxes[b] is None or boxes[b][2] < 2 or boxes[b][3] < 2:
                    bud.correct[(b, m)].append(False)
                    continue
                mask = det[0].mask.decode() if b == "det" and det[0].mask is not None else None   # refines along it
                pose = e.predict(img, K, boxes[b], obj=t.obj_id, diffusion=(m == "diffusion"), seed=seed,
                                 translation=translation, mask=mask)
                err = min(float(np.median(np.linalg.norm(pose.keypoints_2d - uv, axis=1))) for uv in gt_uvs)
                bud.kp_err[(b, m)].append(err)
                usable = has_estimate(pose)      # as sixd bop writes it: a failed pose's best effort too
                ok = usable and add_or_adds(pose.R, pose.t, g.R, g.t, pts[t.obj_id], info.symmetric,
                                                  trees[t.obj_id]) < 0.1 * info.diameter
                bud.correct[(b, m)].append(bool(ok))
                if usable:
                    bud.rot_err[(b, m)].append(min(rotation_error_deg(pose.R, g.R @ S[:3, :3])
                                                   for S in [np.eye(4)] + list(info.symmetries_discrete)))
                    bud.depth_err[(b, m)].append(100.0 * abs(pose.t[2] - g.t[2]) / g.t[2])
                    bias = 100.0 * float(np.log(pose.t[2] / g.t[2]))                     # > 0: too far
                    bud.depth_bias[(b, m)].append(bias)
                    t_true = rescale_depth(pose.t, g.t[2])
                    ok_z = bool(add_or_adds(pose.R, t_true, g.R, g.t, pts[t.obj_id], info.symmetric,
                                            trees[t.obj_id]) < 0.1 * info.diameter)
                    bud.correct_true_depth[(b, m)].append(ok_z)
                    bud.correct_true_rot[(b, m)].append(bool(add_or_adds(
                        g.R, pose.t, g.R, g.t, pts[t.obj_id], info.symmetric, trees[t.obj_id]) < 0.1 * info.diameter))
                    if mask is not None:
                        sil = silhouette(*ds.model_mesh(t.obj_id), K, pose.R, pose.t, mask.shape)
                        bud.visible[m].append((visible_share(mask.astype(bool), sil), bool(ok), ok_z, bias))
                else:
                    bud.correct_true_depth[(b, m)].append(False)
                    bud.correct_true_rot[(b, m)].append(False)
                if b == "gt":
                    bud.headroom[m].append(pnp_headroom(kp3d, pts[t.obj_id], g.R, g.t, K, err, rng, info.diameter,
                                                         symmetric=info.symmetric, tree=trees[t.obj_id]))
        if progress:
            progress(i + 1, len(targets))
    return {o: b.summary() for o, b in budgets.items() if b.n_targets}
