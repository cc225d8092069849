"""Detector: whole photo -> per-object 2D boxes with scores, torch-free (CenterNet decode, OpenCV NMS).

    det = Detector.from_bundle(None)                 # the first detector bundle in the lookup dirs
    for d in det.detect(image_rgb, obj_ids=[9]):     # d.obj_id, d.bbox [x, y, w, h] px, d.score
        ...

The photo (H,W,3) uint8 RGB is letterboxed into the graph's input (scaled to fit, keeping its
aspect, zeros right and bottom); the graph gives the centre heatmap, its 3x3 max-pool peaks, box
sizes and sub-cell offsets (CenterNet, Zhou et al. 2019, "Objects as Points"). Peaks above the
score threshold become boxes in input px, mapped back to photo px by the inverse scale (exact in
edge coordinates: pixel u spans [u, u + 1)), clipped to the photo, then non-maximum suppression
per object (cv2.dnn.NMSBoxes).
"""
from __future__ import annotations

import time
from pathlib import Path

import cv2
import numpy as np

from .bop.inout import Detection
from .bundle import DetectorBundle, find_detector, load_detector_bundle
from .errors import SixdError
from .objects import obj_name
from .sessions import make_session

OUTPUTS = ("heatmap", "peak", "size", "offset")


def resize_into(image: np.ndarray, scale: float, width: int, height: int, ox: int = 0, oy: int = 0):
    """(H,W,3) uint8 -> ((height,width,3) uint8 canvas, sx, sy): the image resized by `scale` to
    (round(W scale), round(H scale)) px (INTER_AREA when shrinking, else bilinear), its pixel
    (ox, oy) put at the canvas origin (negative: the image starts inside the canvas), zeros elsewhere.
    sx, sy are the exact per-axis scales (new size / old size): canvas x = image x * sx - ox."""
    h, w = image.shape[:2]
    nw, nh = max(1, int(round(w * scale))), max(1, int(round(h * scale)))
    interp = cv2.INTER_AREA if scale < 1.0 else cv2.INTER_LINEAR
    small = image if (nw, nh) == (w, h) else cv2.resize(image, (nw, nh), interpolation=interp)
    canvas = np.zeros((height, width) + image.shape[2:], image.dtype)
    x0, y0 = max(ox, 0), max(oy, 0)                        # first source pixel
    cx, cy = max(-ox, 0), max(-oy, 0)                      # where it lands
    cw, ch = min(nw - x0, width - cx), min(nh - y0, height - cy)
    if cw > 0 and ch > 0:
        canvas[cy:cy + ch, cx:cx + cw] = small[y0:y0 + ch, x0:x0 + cw]
    return canvas, nw / w, nh / h


def letterbox(image: np.ndarray, width: int, height: int):
    """(H,W,3) uint8 -> ((height,width,3) canvas, sx, sy): scaled to fit, aspect kept, top-left aligned."""
    h, w = image.shape[:2]
    return resize_into(image, min(width / w, height / h), width, height)


def decode(heatmap: np.ndarray, peak: np.ndarray, size: np.ndarray, offset: np.ndarray, stride: int,
           score_threshold: float, top_k: int = 100) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One image's graph outputs heatmap, peak (O,h,w), size, offset (2,h,w) -> (channel (K,) int,
    score (K,), boxes (K,4) [x, y, w, h] input px): the peaks with score >= score_threshold, at most
    top_k per channel, best first."""
    o, i, j = np.nonzero(peak & (heatmap >= score_threshold))
    score = heatmap[o, i, j]
    order = np.lexsort((-score, o))                            # by channel, then best first
    o, i, j, score = o[order], i[order], j[order], score[order]
    rank = np.arange(len(o)) - np.searchsorted(o, o)           # place within its channel
    keep = rank < top_k
    o, i, j, score = o[keep], i[keep], j[keep], score[keep]
    best = np.argsort(-score, kind="stable")
    o, i, j, score = o[best], i[best], j[best], score[best]
    cx = (j + offset[0, i, j]) * stride
    cy = (i + offset[1, i, j]) * stride
    bw = np.maximum(size[0, i, j], 0.0) * stride
    bh = np.maximum(size[1, i, j], 0.0) * stride
    boxes = np.stack([cx - bw / 2, cy - bh / 2, bw, bh], axis=1).astype(np.float64).reshape(-1, 4)
    return o.astype(np.int64), score.astype(np.float64), boxes


def to_image_boxes(boxes: np.ndarray, sx: float, sy: float, width: int, height: int) -> np.ndarray:
    """(K,4) [x, y, w, h] input px -> photo px (divided by the letterbox scales), clipped to the
    width x height photo."""
    b = np.asarray(boxes, np.float64).reshape(-1, 4) / [sx, sy, sx, sy]
    x0 = np.clip(b[:, 0], 0, width)
    y0 = np.clip(b[:, 1], 0, height)
    x1 = np.clip(b[:, 0] + b[:, 2], 0, width)
    y1 = np.clip(b[:, 1] + b[:, 3], 0, height)
    return np.stack([x0, y0, x1 - x0, y1 - y0], axis=1)


class Detector:
    """The torch-free detector over one detector bundle; its session is built once."""

    def __init__(self, bundle: DetectorBundle, threads: int = 2, device: str = "cpu"):
        self.bundle = bundle
        m = bundle.manifest
        self.objects = {o.obj_id: o for o in m.objects}
        self.obj_ids = m.obj_ids
        self.width, self.height, self.stride = m.input_width, m.input_height, m.stride
        self.score_threshold, self.nms_iou, self.max_per_object = m.score_threshold, m.nms_iou, m.max_per_object
        self.session = make_session(bundle.graph, threads=threads, device=device)
        self._check_graph()

    @classmethod
    def from_bundle(cls, path: str | Path | None = None, model_dir: str | Path | None = None, threads: int = 2,
                    device: str = "cpu", obj_id: int | None = None, precision: str | None = None) -> "Detector":
        """By detector bundle folder, or (path None) the first detector bundle [finding obj_id] [of
        that precision, "fp32" or "int8"] in the lookup dirs: model_dir, $SIXD_MODEL_DIR, the shipped
        dir (bundle.find_detector)."""
        path = Path(path) if path is not None else find_detector(model_dir, obj_id, precision)
        return cls(load_detector_bundle(path), threads=threads, device=device)

    def _check_graph(self) -> None:
        ins = {i.name: i.shape for i in self.session.get_inputs()}
        outs = {o.name: o.shape for o in self.session.get_outputs()}
        h, w, n = self.height // self.stride, self.width // self.stride, len(self.obj_ids)
        want = {"heatmap": [n, h, w], "peak": [n, h, w], "size": [2, h, w], "offset": [2, h, w]}
        if list(ins) != ["image"] or ins["image"][1:] != [3, self.height, self.width] \
                or any(outs.get(k, [None])[1:] != v for k, v in want.items()):
            raise SixdError(f"bundle {self.bundle.path}: {self.bundle.graph.name} does not match the manifest "
                            f"(input {ins}, outputs {outs}); re-export it with `sixd export-detector`")

    def outputs(self, image: np.ndarray, timings: dict | None = None) -> tuple[dict, float, float]:
        """(H,W,3) uint8 RGB -> ({heatmap, peak, size, offset} of the graph for one image, sx, sy);
        timings: filled with the ms of prep and graph."""
        t0 = time.perf_counter()
        canvas, sx, sy = letterbox(image, self.width, self.height)
        x = np.ascontiguousarray(canvas.transpose(2, 0, 1)[None], dtype=np.float32) / 255.0
        t1 = time.perf_counter()
        res = self.session.run(list(OUTPUTS), {"image": x})
        if timings is not None:
            timings["prep"], timings["graph"] = (t1 - t0) * 1e3, (time.perf_counter() - t1) * 1e3
        return {k: v[0] for k, v in zip(OUTPUTS, res)}, sx, sy

    def detect(self, image: np.ndarray, obj_ids=None, max_per_obj: int | None = None,
               score_threshold: float | None = None, timings: dict | None = None) -> list[Detection]:
        """(H,W,3) uint8 RGB photo -> [Detection(obj_id, bbox (x, y, w, h) photo px, score, time s)],
        best first; obj_ids: only these BOP ids (default: every object of the bundle); max_per_obj:
        boxes kept per object after NMS (default: the manifest's). timings: filled with the ms of
        prep (letterbox, scaling), graph, post (decode, NMS) and total."""
        t0 = time.perf_counter()
        image = np.asarray(image)
        if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8 or min(image.shape[:2]) < 1:
            raise SixdError(f"image must be an (H, W, 3) uint8 RGB array, got {image.shape} {image.dtype}")
        wanted = self.obj_ids if obj_ids is None else [int(o) for o in obj_ids]
        unknown = [o for o in wanted if o not in self.objects]
        if unknown:
            raise SixdError(f"detector {self.bundle.path} finds {', '.join(f'{o.obj_name} ({o.obj_id})' for o in self.objects.values())}, "
                            f"not {', '.join(f'{obj_name(o)} ({o})' for o in unknown)}")
        thr = self.score_threshold if score_threshold is None else float(score_threshold)
        keep_n = self.max_per_object if max_per_obj is None else int(max_per_obj)
        out, sx, sy = self.outputs(image, timings)
        t1 = time.perf_counter()
        ch, score, boxes = decode(out["heatmap"], out["peak"], out["size"], out["offset"], self.stride, thr)
        boxes = to_image_boxes(boxes, sx, sy, image.shape[1], image.shape[0])
        found = []
        for oid in wanted:
            sel = np.flatnonzero(ch == self.obj_ids.index(oid))
            if not len(sel):
                continue
            idx = cv2.dnn.NMSBoxes(boxes[sel].tolist(), score[sel].tolist(), thr, self.nms_iou)
            idx = np.asarray(idx, np.int64).reshape(-1)[:keep_n]
            found += [(oid, boxes[sel[k]], score[sel[k]]) for k in idx]
        dt = time.perf_counter() - t0
        if timings is not None:
            timings["post"] = (time.perf_counter() - t1) * 1e3
            timings["total"] = dt * 1e3
        found.sort(key=lambda f: -f[2])
        return [Detection(o, tuple(float(v) for v in b), float(s), dt) for o, b, s in found]
