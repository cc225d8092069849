"""BOP detections: the BOP'22 list ``[{scene_id, image_id, category_id, score, bbox [x,y,w,h], time?,
segmentation?}]`` or the CDPN / GDR-Net / ZebraPose dict ``{"scene/im": [{obj_id, bbox_est [x,y,w,h],
score, time?}]}``; both load into ``{(scene_id, im_id): [Detection, ...]}``.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Mapping, Sequence

from ..errors import SixdError
from .inout import Detection, ImageKey, Rle, Target, _floats, _int_key, read_json

# --------------------------------------------------------------------------- detections
def _parse_detection(d, where: str, obj_key: str, bbox_keys: Sequence[str]) -> Detection:
    if not isinstance(d, dict):
        raise SixdError(f"{where}: expected an object")
    if obj_key not in d or "score" not in d:
        raise SixdError(f"{where}: needs '{obj_key}' and 'score'")
    bbox = next((d[k] for k in bbox_keys if k in d), None)
    if bbox is None:
        raise SixdError(f"{where}: needs a box ({' or '.join(bbox_keys)}, [x, y, w, h] px)")
    box = _floats(bbox, 4, where, "bbox [x, y, w, h]")
    if box[2] < 0 or box[3] < 0:
        raise SixdError(f"{where}: bbox [x, y, w, h] has a negative width or height, got {bbox!r}")
    try:
        score = float(d["score"])
        time = None if d.get("time") is None else float(d["time"])
    except (TypeError, ValueError):
        raise SixdError(f"{where}: score and time must be numbers") from None
    mask = None if d.get("segmentation") is None else parse_rle(d["segmentation"], where)
    return Detection(_int_key(d[obj_key], where), tuple(float(x) for x in box), score, time, mask)


def coco_counts(text: str) -> list[int]:
    """The run lengths of a COCO compressed RLE string (pycocotools' rleFrString: 5 bits a character
    from '0', a continuation bit, runs after the second stored as differences to the run two before)."""
    counts, p = [], 0
    while p < len(text):
        x, k, more = 0, 0, True
        while more:
            c = ord(text[p]) - 48
            x |= (c & 0x1F) << (5 * k)
            more = bool(c & 0x20)
            p, k = p + 1, k + 1
            if not more and c & 0x10:
                x |= -1 << (5 * k)
        counts.append(x + (counts[-2] if len(counts) > 2 else 0))
    return counts


def parse_rle(seg, where: str) -> Rle:
    """A detection's segmentation: {"size": [h, w], "counts": [runs] or a COCO compressed string}."""
    size = seg.get("size") if isinstance(seg, dict) else None
    counts = seg.get("counts") if isinstance(seg, dict) else None
    if not (isinstance(size, (list, tuple)) and len(size) == 2 and isinstance(counts, (list, str))):
        raise SixdError(f"{where}: segmentation must be an RLE mask {{size: [h, w], counts: [...]}}; "
                        "remove the segmentation to use the boxes alone")
    try:
        h, w = int(size[0]), int(size[1])
        runs = coco_counts(counts) if isinstance(counts, str) else [int(c) for c in counts]
    except (TypeError, ValueError):
        raise SixdError(f"{where}: segmentation size and counts must be integers") from None
    if h <= 0 or w <= 0 or min(runs, default=0) < 0:
        raise SixdError(f"{where}: segmentation has a negative size or run: the mask is broken; remove the "
                        "segmentation to use the boxes alone")
    if sum(runs) != h * w:
        raise SixdError(f"{where}: segmentation counts sum to {sum(runs)}, not {h} x {w} px: the mask is broken; "
                        "remove the segmentation to use the boxes alone")
    return Rle(h, w, tuple(runs))


def load_detections(path: str | Path) -> dict[ImageKey, list[Detection]]:
    """{(scene_id, im_id): [Detection, ...] sorted by decreasing score} of a detections file.

    Accepts the BOP'22 list (scene_id, image_id, category_id, score, bbox, time?, segmentation?)
    and the CDPN / GDR-Net / ZebraPose dict ("scene/im" -> [{obj_id, bbox_est, score, time?}]).
    A BOP'22 segmentation (RLE) is kept as the detection's mask.
    """
    data = read_json(path, "detections file")
    out: dict[ImageKey, list[Detection]] = {}
    if isinstance(data, list):
        for i, d in enumerate(data):
            where = f"{path} entry {i}"
            if not isinstance(d, dict) or "scene_id" not in d or "image_id" not in d:
                raise SixdError(f"{where}: BOP'22 detections need scene_id, image_id, "
                                "category_id, score, bbox")
            det = _parse_detection(d, where, "category_id", ("bbox",))
            key = (_int_key(d["scene_id"], where), _int_key(d["image_id"], where))
            out.setdefault(key, []).append(det)
    elif isinstance(data, dict):
        for k, dets in data.items():
            where = f"{path} key {k!r}"
            parts = str(k).replace("\\", "/").split("/")
            if len(parts) != 2:
                raise SixdError(f"{where}: keys must be 'scene_id/im_id'")
            key = (_int_key(parts[0], where), _int_key(parts[1], where))
            if not isinstance(dets, list):
                raise SixdError(f"{where}: expected a list of detections")
            for i, d in enumerate(dets):
                det = _parse_detection(d, f"{where} item {i}", "obj_id", ("bbox_est", "bbox"))
                out.setdefault(key, []).append(det)
    else:
        raise SixdError(f"{path}: detections must be a BOP'22 list or a 'scene/im' dict")
    for dets in out.values():
        dets.sort(key=lambda d: -d.score)  # stable: file order among equal scores
    return out


def detections_to_bop22(detections: Mapping[ImageKey, Sequence[Detection]]) -> list[dict]:
    """{(scene_id, im_id): [Detection]} -> the BOP'22 list [{scene_id, image_id, category_id, score,
    bbox [x, y, w, h] px, time s}], images in key order, detections in their order; an image's
    time is the largest of its detections' (BOP: one time per image, for all its detections)."""
    out = []
    for (scene, im) in sorted(detections):
        dets = detections[(scene, im)]
        t = max((d.time for d in dets if d.time is not None), default=None)
        for d in dets:
            out.append({"scene_id": int(scene), "image_id": int(im), "category_id": int(d.obj_id),
                        "score": float(d.score), "bbox": [float(v) for v in d.bbox],
                        "time": -1.0 if t is None else float(t),
                        **({} if d.mask is None else {"segmentation": {"size": [d.mask.height, d.mask.width],
                                                                        "counts": list(d.mask.counts)}})})
    return out


def write_detections(path: str | Path, detections: Mapping[ImageKey, Sequence[Detection]]) -> int:
    """Write detections as a BOP'22 detections file (what :func:`load_detections` reads back);
    -> the number written. SixdError when the path cannot be written."""
    import json
    import os
    path = Path(path)
    rows = detections_to_bop22(detections)
    if path.is_dir():
        raise SixdError(f"--out {path} is a folder: give a detections file path (dets.json)")
    tmp = path.with_name(path.name + ".tmp")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp.write_text(json.dumps(rows))
        os.replace(tmp, path)
    except OSError as e:
        raise SixdError(f"cannot write detections {path} ({e.strerror or e.__class__.__name__}): give a file path "
                        "in a writable folder") from None
    return len(rows)


def top_detections(detections: Mapping[ImageKey, list[Detection]], scene_id: int, im_id: int,
                   obj_id: int, n: int) -> list[Detection]:
    """The ``n`` highest-scoring detections of ``obj_id`` in image (scene, im) (maybe fewer)."""
    dets = detections.get((int(scene_id), int(im_id)), [])
    return sorted((d for d in dets if d.obj_id == int(obj_id)), key=lambda d: -d.score)[:n]


@dataclass
class DetectionCheck:
    """How a detections file lines up with a target list (see :func:`check_detections`)."""

    n_detections: int
    unknown_images: list[ImageKey] = field(default_factory=list)
    unknown_objects: dict[int, int] = field(default_factory=dict)  # obj_id -> count
    targets_without_detection: list[Target] = field(default_factory=list)

    def messages(self) -> list[str]:
        """One line per problem, for the user."""
        msgs = []
        if self.unknown_objects:
            ids = ", ".join(f"{o} ({n}x)" for o, n in sorted(self.unknown_objects.items()))
            msgs.append(f"ignored detections of objects not in models_info.json: {ids}")
        if self.unknown_images:
            eg = ", ".join(f"{s}/{i}" for s, i in self.unknown_images[:3])
            msgs.append(f"ignored detections in {len(self.unknown_images)} images that are not "
                        f"in the targets (e.g. {eg})")
        if self.targets_without_detection:
            msgs.append(f"{len(self.targets_without_detection)} targets have no detection of "
                        "their object (they count as failures)")
        return msgs


def check_detections(detections: Mapping[ImageKey, list[Detection]], targets: Sequence[Target],
                     known_obj_ids: Iterable[int] | None = None,
                     source: str = "detections") -> DetectionCheck:
    """Compare detections with targets. Raises SixdError when no detection lies in any target
    image (a detections file of another dataset or split); otherwise returns the problems."""
    known = None if known_obj_ids is None else set(int(o) for o in known_obj_ids)
    target_images = {(t.scene_id, t.im_id) for t in targets}
    n = sum(len(v) for v in detections.values())
    check = DetectionCheck(n)
    check.unknown_images = sorted(k for k in detections if k not in target_images)
    if known is not None:
        for dets in detections.values():
            for d in dets:
                if d.obj_id not in known:
                    check.unknown_objects[d.obj_id] = check.unknown_objects.get(d.obj_id, 0) + 1
    if targets and n and len(check.unknown_images) == len(detections):
        eg_d = ", ".join(f"{s}/{i}" for s, i in sorted(detections)[:3])
        eg_t = ", ".join(f"{t.scene_id}/{t.im_id}" for t in targets[:3])
        raise SixdError(f"{source}: no detection lies in a target image (detections for "
                        f"{eg_d}..., targets for {eg_t}...): wrong dataset or split?")
    have = {(k[0], k[1], d.obj_id) for k, dets in detections.items() for d in dets}
    check.targets_without_detection = [t for t in targets
                                       if (t.scene_id, t.im_id, t.obj_id) not in have]
    return check


