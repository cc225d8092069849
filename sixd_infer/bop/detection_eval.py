"""2D detection accuracy on a BOP split against the GT boxes of the projected CAD models.

Per object, over the targets of the split (test_targets_bop19.json: image, object, inst_count):
  - top-n recall at IoU >= thr: the n = inst_count highest-scoring detections of the object in the
    image are matched to its GT boxes (best first, each to the unmatched GT box it overlaps most);
    recall = matched / inst_count, summed over targets (n = 1 for LM-O: the top-1 recall);
  - AP at IoU thr (PASCAL VOC 2010+ all-point interpolation, Everingham et al. 2010): every
    detection of the object in the target images, best first over the split, is a true positive
    when it takes an unmatched GT box of its image with IoU >= thr, else a false positive; the
    GT count is the number of GT instances of the object in those images. Detections in images
    where the object is not a target are not counted.
GT boxes are the model's vertices projected with the GT pose, clipped to the image
(diagnose.projected_box), the same boxes `sixd diagnose` compares the detections with.
"""
from __future__ import annotations

from collections import defaultdict
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from ..errors import SixdError
from ..objects import obj_name
from .detections import load_detections
from .diagnose import box_iou, projected_box
from .inout import BopDataset, Detection, ImageKey


def match(boxes: Sequence, gt_boxes: Sequence, iou_thr: float = 0.5) -> tuple[list[bool], list[float]]:
    """Detections boxes (in score order, best first) against GT boxes, all [x, y, w, h]: each
    detection takes the unmatched GT box it overlaps most when that IoU >= iou_thr ->
    (true positive per detection, its IoU with the GT box it overlaps most, matched or not)."""
    used = [False] * len(gt_boxes)
    tp, best = [], []
    for b in boxes:
        ious = [box_iou(b, g) for g in gt_boxes]
        best.append(max(ious, default=0.0))
        free = [(v, i) for i, v in enumerate(ious) if not used[i] and v >= iou_thr]
        if free:
            used[max(free)[1]] = True
        tp.append(bool(free))
    return tp, best


def average_precision(scores: Sequence[float], tp: Sequence[bool], n_gt: int) -> float:
    """AP of detections (score, true positive) against n_gt GT boxes: the area under the precision
    envelope over recall (VOC 2010+ all-point interpolation); 0 when n_gt is 0."""
    if n_gt <= 0:
        return 0.0
    order = np.argsort(-np.asarray(scores, float), kind="stable")
    hit = np.asarray(tp, bool)[order]
    ctp, cfp = np.cumsum(hit), np.cumsum(~hit)
    rec = np.concatenate([[0.0], ctp / n_gt, [1.0]])
    prec = np.concatenate([[0.0], ctp / np.maximum(ctp + cfp, 1), [0.0]])
    prec = np.maximum.accumulate(prec[::-1])[::-1]               # the envelope: best precision to the right
    step = np.flatnonzero(rec[1:] != rec[:-1])
    return float(np.sum((rec[step + 1] - rec[step]) * prec[step + 1]))


def evaluate_detections(dataset_root, detections: str | Path | Mapping[ImageKey, list[Detection]],
                        objects: Sequence[int] | None = None, iou_thr: float = 0.5,
                        targets_path=None) -> dict:
    """{obj_id: {name, n_targets, n_instances, n_gt, n_detections, recall_top1 %, ap %,
    median_iou_top1 (of the targets with a detection)}} and "mean" (the means of recall_top1 and ap over the objects) for a
    detections file (or loaded detections) on a BOP split with ground truth."""
    ds = BopDataset(dataset_root)
    dets = load_detections(detections) if isinstance(detections, (str, Path)) else detections
    targets = [t for t in ds.targets(targets_path) if (objects is None or t.obj_id in objects)
               and ds.has_image(t.scene_id, t.im_id) and ds.has_gt(t.scene_id, t.im_id)]
    if not targets:
        raise SixdError(f"no targets with images and ground truth under {ds.root}"
                        + ("" if objects is None else f" for objects {list(objects)}"))
    size = ds.image_size
    per = defaultdict(lambda: {"n_targets": 0, "n_instances": 0, "hits": 0, "n_gt": 0, "ious": [],
                               "scores": [], "tp": []})
    for t in sorted(targets, key=lambda t: (t.scene_id, t.im_id, t.obj_id)):
        K = ds.K(t.scene_id, t.im_id)
        if size is None:
            from ..images import read_rgb
            h, w = read_rgb(ds.image_path(t.scene_id, t.im_id)).shape[:2]
        else:
            w, h = size
        pts = ds.model_points(t.obj_id)
        gts = [projected_box(pts, g.R, g.t, K, w, h) for g in ds.gt(t.scene_id, t.im_id, t.obj_id)]
        mine = sorted((d for d in dets.get((t.scene_id, t.im_id), []) if d.obj_id == t.obj_id), key=lambda d: -d.score)
        p = per[t.obj_id]
        p["n_targets"] += 1
        p["n_instances"] += t.inst_count
        p["n_gt"] += len(gts)
        tp_top, iou_top = match([d.bbox for d in mine[:t.inst_count]], gts, iou_thr)
        p["hits"] += sum(tp_top)
        if iou_top:
            p["ious"].append(iou_top[0])
        tp_all, _ = match([d.bbox for d in mine], gts, iou_thr)
        p["scores"] += [d.score for d in mine]
        p["tp"] += tp_all
    out = {}
    for o, p in sorted(per.items()):
        out[o] = {"name": obj_name(o), "n_targets": p["n_targets"], "n_instances": p["n_instances"], "n_gt": p["n_gt"],
                  "n_detections": len(p["scores"]),
                  "recall_top1": round(100.0 * p["hits"] / max(p["n_instances"], 1), 1),
                  "ap": round(100.0 * average_precision(p["scores"], p["tp"], p["n_gt"]), 1),
                  "median_iou_top1": round(float(np.median(p["ious"])), 3) if p["ious"] else None}
    out["mean"] = {k: round(float(np.mean([v[k] for v in out.values()])), 1) for k in ("recall_top1", "ap")}
    return out
