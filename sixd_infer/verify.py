"""Detections verified by the pose network: each object's best boxes of a photo go through the
pose bundle's initializer (one view of the box, no PnP), and a box's score becomes

    score = detector score x mean over the N keypoints of the heatmap's peak (each clipped to [0, 1])

so that a box the pose network cannot place keypoints in (another object, background) falls behind
one it can.

Given the camera K, each object's best verified box is also refined by the pose the same network gives it: R from PnP
on the heatmaps' argmax, t along PnP's ray at the size head's depth, and the object's 3D keypoints
projected at that pose give a whole-object box; the box becomes

    box = REFINE x detector's box + (1 - REFINE) x that projected box      (corners averaged)

Chosen on the mean top-1 recall of the four held-out render splits (ttc_test, tl_test, tm_test, tcf_test;
the shipped detector, boxes ranked as above; docs/EXPERIMENTS.md, "Boxes refined by the pose"):
REFINE 1 (the detector's box) 89.19, 0.75 89.88, 0.6 89.69, 0.5 89.35 %; the box of the 2D argmax
keypoints instead of the pose's, 89.34 at 0.75. Without K, or for a bundle without a size head, the
boxes are the detector's.

With a gate g > 0 an object's boxes are verified only when the order is in doubt: its second box
scores at least g times its best; a best box far ahead of the rest, or a lone box, keeps the
detector's score times KEPT_SCALE and costs nothing. The scale puts a kept box on the verified
boxes' scale (detector x peak, the peak about 0.34 on the held-out renders), so that the boxes of all
objects and photographs rank together for AP. Measured at g = 0.7 on the photographs (docs/EXPERIMENTS.md, "Tried,
not made the default: a verification gate"): 13 boxes verified instead of 24, top-1 recall 61.3 ->
61.1 %, AP 58.0 -> 55.5 % (45.5 with the kept scores unscaled). So the default is 0: every object is
verified.

On the LM-O photographs the shipped detector's best box of an object lies elsewhere (IoU < 0.1) for
16-72 % of the targets, and for 6-53 % one of its lower boxes is right: the network that knows the
object's appearance in detail tells them apart better than the detector's centre heatmap.
"""
from __future__ import annotations

import time
from collections import defaultdict
from typing import Mapping, Sequence

import numpy as np

from .bop.inout import Detection
from .errors import SixdError
from .estimator import rescale_depth, size_head_depth
from .moc import heatmap_argmax
from .pnp import project, solve_pnp
from .roi import roi_from_bbox

TOP_K = 3          # boxes verified per object and photo; the detector's boxes below them are dropped
KEPT_SCALE = 0.4   # a gated (kept) box's score x this: chosen on the mean AP of three held-out render splits
                   # (ttc_test, tl_test, tm_test; gate 0.7): 0.3 79.0, 0.4 79.5, 0.5 79.5, unscaled 77.4 %
REFINE = 0.75      # the detector's share of a refined box (the module's docstring gives the measurements)


def check_gate(gate: float) -> None:
    """SixdError unless 0 <= gate <= 1 (0: verify every object; 1: only exact ties)."""
    if not (isinstance(gate, (int, float)) and 0.0 <= gate <= 1.0):
        raise SixdError(f"--verify-gate must be in [0, 1] (0: verify every object, 0.7: the measured gate), got {gate}")


def _initialize(est, image: np.ndarray, boxes: Sequence, objs: Sequence[int]):
    """The initializer on the ROIs of boxes [x, y, w, h] px of objects objs (BOP ids) in an (H,W,3) uint8
    RGB image: (rois, heatmaps (B,N,h,h), log_size (B,) or None)."""
    rois = [roi_from_bbox(b, est.roi_size, est.pad_ratio) for b in boxes]
    hm, _, ls = est.initialize(np.stack([r.crop(image) for r in rois]), est.object_index(list(objs)))
    return rois, hm, ls


def peak_confidence(hm: np.ndarray) -> np.ndarray:
    """(B,) in [0, 1]: the mean over the N keypoints of each heatmap's maximum, heatmaps hm (B,N,h,h)."""
    return np.clip(hm.reshape(hm.shape[0], hm.shape[1], -1).max(axis=-1), 0.0, 1.0).mean(axis=1)


def heatmap_confidence(est, image: np.ndarray, boxes: Sequence, objs: Sequence[int]) -> np.ndarray:
    """(B,) in [0, 1]: for B boxes [x, y, w, h] px of objects objs (BOP ids) in an (H,W,3) uint8 RGB
    image, the mean over keypoints of each heatmap's maximum (1: every keypoint found at full
    strength). est: a PoseEstimator serving those objects."""
    return peak_confidence(_initialize(est, image, boxes, objs)[1])


def pose_box(est, obj: int, roi, heatmaps: np.ndarray, log_size: float, K: np.ndarray,
             width: int, height: int) -> np.ndarray | None:
    """[x, y, w, h] px, clipped to the image: the object's 3D keypoints projected at the pose one ROI's
    heatmaps (N,h,h) give (R: PnP's fast path on their argmax, no fallback (3-8 ms), also where the pose fails
    PnP's checks; t: PnP's direction at the size head's depth, mm); None when PnP gives no pose in front of
    the camera."""
    spec = est.objects[obj]
    res = solve_pnp(roi.norm_to_image(heatmap_argmax(heatmaps[None])[0]), spec.keypoints_3d, K,
                    diameter_mm=spec.diameter, use_fallback=False)
    t = np.asarray(res.t, float).reshape(3)
    if not np.isfinite(t).all() or t[2] <= 0:
        return None
    t = rescale_depth(t, size_head_depth(float(log_size), K, spec.diameter, roi.side))
    uv = project(spec.keypoints_3d, res.R, t, K)
    if not np.isfinite(uv).all():
        return None
    x0, y0 = np.clip(uv.min(0), 0, [width, height])
    x1, y1 = np.clip(uv.max(0), 0, [width, height])
    return np.array([x0, y0, x1 - x0, y1 - y0]) if x1 > x0 and y1 > y0 else None


def blend_boxes(a, b, weight: float) -> tuple[float, float, float, float]:
    """[x, y, w, h]: weight x box a + (1 - weight) x box b, their corners averaged."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    p0 = weight * a[:2] + (1 - weight) * b[:2]
    p1 = weight * (a[:2] + a[2:]) + (1 - weight) * (b[:2] + b[2:])
    return tuple(float(v) for v in (*p0, *(p1 - p0)))


def in_doubt(detections: Sequence[Detection], verified_ids, top_k: int = TOP_K,
             gate: float = 0.0) -> tuple[list[Detection], list[Detection]]:
    """(boxes to verify, boxes kept as the detector scored them): per object of verified_ids, its top_k
    detections go to verification when its second box scores >= gate x its best (gate 0: always);
    otherwise they are kept, as are all the detections of the other objects."""
    by_obj: dict[int, list[Detection]] = defaultdict(list)
    for d in sorted(detections, key=lambda d: -d.score):
        by_obj[d.obj_id].append(d)
    todo, kept = [], []
    for o, ds in by_obj.items():
        if o not in verified_ids:
            kept += ds
            continue
        second = ds[1].score if len(ds) > 1 else 0.0
        (todo if gate <= 0 or second >= gate * ds[0].score else kept).extend(ds[:top_k])
    return todo, kept


def verify_pairs(detections: Sequence[Detection], image: np.ndarray, estimators: Mapping[int, object],
                 top_k: int = TOP_K, gate: float = 0.0, kept_scale: float = KEPT_SCALE, K: np.ndarray | None = None,
                 refine: float = REFINE) -> list[tuple[Detection, Detection]]:
    """[(the detector's detection, the verified one)], best verified first: `verify_detections`'s work."""
    t0 = time.perf_counter()
    todo, kept = in_doubt(detections, estimators, top_k, gate)
    jobs: dict[int, list[Detection]] = defaultdict(list)        # id(estimator) -> its objects' boxes
    for d in todo:
        jobs[id(estimators[d.obj_id])].append(d)
    h, w = image.shape[:2]
    scored = []
    for job in jobs.values():
        est = estimators[job[0].obj_id]
        rois, hm, ls = _initialize(est, image, [d.bbox for d in job], [d.obj_id for d in job])
        conf = peak_confidence(hm)
        best: dict[int, int] = {}                   # obj -> its best verified box in this job
        for j, (d, c) in enumerate(zip(job, conf)):
            if d.obj_id not in best or d.score * c > job[best[d.obj_id]].score * conf[best[d.obj_id]]:
                best[d.obj_id] = j
        for j, (d, c) in enumerate(zip(job, conf)):
            box = d.bbox
            if K is not None and ls is not None and refine < 1.0 and best[d.obj_id] == j:
                pb = pose_box(est, d.obj_id, rois[j], hm[j], float(ls[j]), K, w, h)
                box = d.bbox if pb is None else blend_boxes(d.bbox, pb, refine)
            scored.append((d, box, float(d.score * c)))
    dt = time.perf_counter() - t0
    out = [(d, Detection(d.obj_id, box, s, (d.time or 0.0) + dt)) for d, box, s in scored]
    out += [(d, Detection(d.obj_id, d.bbox, d.score * (kept_scale if d.obj_id in estimators else 1.0),
                          (d.time or 0.0) + dt)) for d in kept]
    return sorted(out, key=lambda p: -p[1].score)


def verify_detections(detections: Sequence[Detection], image: np.ndarray, estimators: Mapping[int, object],
                      top_k: int = TOP_K, gate: float = 0.0, kept_scale: float = KEPT_SCALE,
                      K: np.ndarray | None = None, refine: float = REFINE) -> list[Detection]:
    """Each object's top_k detections (by score) re-scored as the module says when they are in doubt
    (`in_doubt`), best first; one batch per pose estimator. With the camera K (3,3) px each object's best
    box is refined by the pose (`pose_box`, `blend_boxes`, refine: the detector's share; 1: unrefined). The boxes
    the gate keeps score the detector's x kept_scale and keep their boxes; objects without an estimator
    keep the detector's scores. time: the detector's time plus this verification's (s)."""
    return [v for _, v in verify_pairs(detections, image, estimators, top_k, gate, kept_scale, K, refine)]
