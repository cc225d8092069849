"""The size head's depth bias per object, from ground-truth boxes: where the photographs' depth goes.

For each target of a BOP split: the box of the model projected at its GT pose (with `--detections`,
only the targets whose best detection overlaps it at IoU >= 0.5; `--det-box`: that detection's box), one view, no jitter, through the bundle's initializer;
the size head's depth z = f D / (exp(log_size) S) against the GT depth. Printed per object: targets,
median depth bias 100 ln(z / z_gt) (> 0: too far), median |error|, and the slope of the predicted
log-size on the true one.

`--paste mask|silhouette` first replaces the object's pixels by its own rendering at the GT pose
(vertex colours, under `--light AMBIENT,DIFFUSE,X,Y,Z`, scaled to the photo's mean colour there): inside
the GT silhouette and the (7 px dilated) detection mask (`mask`: what the photo shows of it), or the
whole silhouette (`silhouette`: the parts other things hide drawn too). What changes between the rows
is the object's appearance alone, so the bias it removes is the appearance's (docs/EXPERIMENTS.md,
stop 43). Needs the `train` extra (the renderer) for `--paste`.

    python benchmarks/size_head_bias.py ../shared/data/lmo
    python benchmarks/size_head_bias.py ../shared/data/lmo --model-dir RUN/b --objects 5,8,9   # a pilot's bundle
    python benchmarks/size_head_bias.py ../shared/data/lmo --paste mask \
        --detections ../shared/data/lmo/detections/cosypose-maskrcnn-pbr_lmo-test.json --light 0.2,0.9,0,-1,-0.3
"""

from __future__ import annotations

import argparse
import sys

import cv2
import numpy as np

from sixd_infer.bop.batch import object_estimators
from sixd_infer.bop.detections import load_detections, top_detections
from sixd_infer.bop.diagnose import box_iou, projected_box
from sixd_infer.bop.inout import BopDataset
from sixd_infer.errors import SixdError
from sixd_infer.estimator import size_head_depth
from sixd_infer.images import read_rgb
from sixd_infer.roi import roi_from_bbox

LMO8 = [1, 5, 6, 8, 9, 10, 11, 12]


def pasted(img, out, k, mask):
    """img (H,W,3) uint8 with GT instance k's pixels replaced by its rendering `out` (the image's annotated
    objects drawn together, so that they hide each other), within its silhouette [and mask (H,W) bool]."""
    region = out.inst == k
    if mask is not None:
        region &= mask
    if not region.any():
        return img
    src = out.rgb[region].astype(np.float32)
    gain = img[region].reshape(-1, 3).mean(0) / np.maximum(src.mean(0), 1.0)
    res = img.copy()
    res[region] = np.clip(src * gain, 0, 255).astype(np.uint8)
    return res


def measure(root, detections=None, paste=None, light=None, model_dir=None, det_box=False, objects=LMO8,
            limit: int | None = None) -> dict:
    """{obj_id: (n, bias %, |error| %, slope)} over the split's targets [of its first `limit` images]
    (see the module docstring); objects with fewer than 3 targets are left out."""
    ds = BopDataset(root)
    dets = load_detections(detections) if detections else None
    if det_box and dets is None:
        raise SixdError("--det-box needs --detections")
    if paste == "mask" and dets is None:
        raise SixdError("--paste mask needs --detections (their masks say what the photo shows)")
    est = object_estimators(objects, model_dir, None, threads=2)
    renderer = meshes = None
    if paste:
        from sixd_models.render import Light, load_mesh, make_renderer
        meshes = {o: load_mesh(ds.model_path(o)) for o in objects}
        a, d, *direction = light or (0.35, 0.65, 0.0, -0.5, -1.0)
        light = Light(direction=tuple(direction), ambient=a, diffuse=d)
    rows, key, img, drawn = [], None, None, None
    targets = sorted((t for t in ds.targets() if t.obj_id in est and ds.has_image(t.scene_id, t.im_id)),
                     key=lambda t: (t.scene_id, t.im_id))
    if limit is not None:
        keep = sorted({(t.scene_id, t.im_id) for t in targets})[:limit]
        targets = [t for t in targets if (t.scene_id, t.im_id) in keep]
    for t in targets:
        if key != (t.scene_id, t.im_id):
            key = (t.scene_id, t.im_id)
            img, drawn = read_rgb(ds.image_path(*key)), None
        K, e = ds.K(*key), est[t.obj_id]
        gts = [g for g in ds.gt(*key) if g.obj_id in est]
        k = next(i for i, g in enumerate(gts) if g.obj_id == t.obj_id)
        g = gts[k]
        box = projected_box(ds.model_points(t.obj_id, max_points=2000), g.R, g.t, K, img.shape[1], img.shape[0])
        det = top_detections(dets, *key, t.obj_id, 1) if dets is not None else []
        if dets is not None and (not det or box_iou(det[0].bbox, box) < 0.5):
            continue
        if det_box:
            box = det[0].bbox
        if box[2] < 4 or box[3] < 4:
            continue
        view = img
        if paste:
            m = None
            if paste == "mask":
                if det[0].mask is None:
                    continue
                m = cv2.dilate(det[0].mask.decode().astype(np.uint8), np.ones((7, 7), np.uint8)) > 0
            if drawn is None:                             # one rendering of the image's objects
                renderer = renderer or make_renderer(img.shape[1], img.shape[0])
                drawn = renderer.render([(meshes[q.obj_id], q.R, q.t) for q in gts], K, light)
            view = pasted(img, drawn, k, m)
        r = roi_from_bbox(box, e.roi_size, e.pad_ratio)
        _, _, ls = e.initialize(r.crop(view)[None], e.object_index([t.obj_id]))
        if ls is None:
            raise SixdError(f"the bundle of object {t.obj_id} has no size head")
        z = size_head_depth(float(ls[0]), K, ds.object_info(t.obj_id).diameter, r.side)
        rows.append((t.obj_id, float(ls[0]), float(np.log(z / g.t[2]))))
    a = np.array(rows).reshape(-1, 3)
    res = {}
    for o in objects:
        b = a[a[:, 0] == o]
        if len(b) >= 3:
            true_ls = b[:, 1] + b[:, 2]                   # log_size is -ln z + const: the GT's, by the error
            res[o] = (len(b), 100 * float(np.median(b[:, 2])), 100 * float(np.median(np.abs(b[:, 2]))),
                      float(np.polyfit(true_ls, b[:, 1], 1)[0]))
    return res


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("root", help="BOP split root (test_targets_bop19.json, test/, models/)")
    p.add_argument("--detections", help="BOP'22 detections: their best box per target (and masks for --paste mask)")
    p.add_argument("--paste", choices=["mask", "silhouette"], help="replace the object's pixels by its rendering")
    p.add_argument("--light", help="AMBIENT,DIFFUSE,X,Y,Z of the pasted rendering (camera frame, towards the light)")
    p.add_argument("--det-box", action="store_true", help="the detection's box instead of the projected model's")
    p.add_argument("--model-dir", help="bundles folder (default: the shipped ones)")
    p.add_argument("--objects", default=",".join(map(str, LMO8)), help="object ids, comma-separated (default: LM-O's 8)")
    a = p.parse_args(argv)
    try:
        light = None if a.light is None else [float(v) for v in a.light.split(",")]
        if light is not None and len(light) != 5:
            raise SixdError("--light takes 5 numbers: AMBIENT,DIFFUSE,X,Y,Z")
        if not all(v.strip().isdigit() for v in a.objects.split(",")):
            raise SixdError("--objects takes object ids, comma-separated: e.g. 5,8,9")
        objects = [int(v) for v in a.objects.split(",")]
        res = measure(a.root, a.detections, a.paste, light, a.model_dir, a.det_box, objects)
    except (SixdError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print("| object | targets | depth bias % | median abs error % | slope (predicted on true log-size) |")
    print("|---|---|---|---|---|")
    for o, (n, bias, err, slope) in res.items():
        print(f"| {o} | {n} | {bias:+.2f} | {err:.2f} | {slope:.3f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
