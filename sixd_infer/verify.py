"""Detections verified by the pose network: each object's best boxes of a photo go through the
pose bundle's initializer (one view of the box, no PnP), and a box's score becomes

    score = detector score x mean over the N keypoints of the heatmap's peak (each clipped to [0, 1])

so that a box the pose network cannot place keypoints in (another object, background) falls behind
one it can. The boxes are the detector's; only their scores, and so their order, change.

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
from .roi import roi_from_bbox

TOP_K = 3          # boxes verified per object and photo; the detector's boxes below them are dropped
KEPT_SCALE = 0.4   # a gated (kept) box's score x this: chosen on the mean AP of three held-out render splits
                   # (ttc_test, tl_test, tm_test; gate 0.7): 0.3 79.0, 0.4 79.5, 0.5 79.5, unscaled 77.4 %


def check_gate(gate: float) -> None:
    """SixdError unless 0 <= gate <= 1 (0: verify every object; 1: only exact ties)."""
    if not (isinstance(gate, (int, float)) and 0.0 <= gate <= 1.0):
        raise SixdError(f"--verify-gate must be in [0, 1] (0: verify every object, 0.7: the measured gate), got {gate}")


def heatmap_confidence(est, image: np.ndarray, boxes: Sequence, objs: Sequence[int]) -> np.ndarray:
    """(B,) in [0, 1]: for B boxes [x, y, w, h] px of objects objs (BOP ids) in an (H,W,3) uint8 RGB
    image, the mean over keypoints of each heatmap's maximum (1: every keypoint found at full
    strength). est: a PoseEstimator serving those objects."""
    rois = [roi_from_bbox(b, est.roi_size, est.pad_ratio) for b in boxes]
    hm, _, _ = est.initialize(np.stack([r.crop(image) for r in rois]), est.object_index(list(objs)))
    return np.clip(hm.reshape(len(rois), hm.shape[1], -1).max(axis=-1), 0.0, 1.0).mean(axis=1)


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


def verify_detections(detections: Sequence[Detection], image: np.ndarray, estimators: Mapping[int, object],
                      top_k: int = TOP_K, gate: float = 0.0, kept_scale: float = KEPT_SCALE) -> list[Detection]:
    """Each object's top_k detections (by score) re-scored as the module says when they are in doubt
    (`in_doubt`), best first; one batch per pose estimator. The boxes the gate keeps score the
    detector's x kept_scale; objects without an estimator keep the detector's scores. time: the
    detector's time plus this verification's (s)."""
    t0 = time.perf_counter()
    todo, kept = in_doubt(detections, estimators, top_k, gate)
    jobs: dict[int, list[Detection]] = defaultdict(list)        # id(estimator) -> its objects' boxes
    for d in todo:
        jobs[id(estimators[d.obj_id])].append(d)
    scored = []
    for job in jobs.values():
        conf = heatmap_confidence(estimators[job[0].obj_id], image, [d.bbox for d in job], [d.obj_id for d in job])
        scored += [(d, float(d.score * c)) for d, c in zip(job, conf)]
    dt = time.perf_counter() - t0
    out = [Detection(d.obj_id, d.bbox, s, (d.time or 0.0) + dt) for d, s in scored]
    out += [Detection(d.obj_id, d.bbox, d.score * (kept_scale if d.obj_id in estimators else 1.0), (d.time or 0.0) + dt)
            for d in kept]
    return sorted(out, key=lambda d: -d.score)
