"""Time the edge refinement on the real LM-O photographs: the photo's edges against the detection's mask.

    python benchmarks/bench_refine.py [--root ../shared/data/lmo] [--bundle sixd_infer/bundles/lmo8] [--images 20]

For each target of the first N images that has a CosyPose detection (score >= 0.5), the GT pose pushed 4 % too
far is refined twice in one process, with the photo's edges (`edges.image_gradients(image, region)`) and
along the detection's mask (`..., mask)`), gradients + refine_pose timed together (the mask decoded outside the
timer, as `sixd bop` decodes it once per detection). Prints the median and p90 ms and the ratio, and the median
depth error after each (from 4 %), so the speed is read beside what it buys. One thread of numpy / OpenCV work.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from sixd_infer import edges  # noqa: E402
from sixd_infer.bop import BopDataset  # noqa: E402
from sixd_infer.bop.detections import load_detections  # noqa: E402
from sixd_infer.images import read_rgb  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--root", type=Path, default=REPO.parent / "shared" / "data" / "lmo")
    ap.add_argument("--bundle", type=Path, default=REPO / "sixd_infer" / "bundles" / "lmo8")
    ap.add_argument("--images", type=int, default=20)
    a = ap.parse_args()
    cv2.setNumThreads(1)
    ds = BopDataset(a.root)
    dets = load_detections(next((a.root / "detections").glob("*.json")))
    rec = json.loads((a.bundle / "manifest.json").read_text())["edges"]
    models = {int(o): edges.load_edge_model(a.bundle / m["file"]) for o, m in rec["models"].items()}
    times, errs = {"edges": [], "mask": []}, {"edges": [], "mask": []}
    for scene, im in sorted(k for k in dets if ds.has_image(*k))[: a.images]:
        img, K = read_rgb(ds.image_path(scene, im)), ds.K(scene, im)
        for g in ds.gt(scene, im):
            d = next((d for d in dets[(scene, im)] if d.obj_id == g.obj_id), None)
            if d is None or d.score < 0.5 or d.mask is None or g.obj_id not in models:
                continue
            m, mask = models[g.obj_id], d.mask.decode()
            t1 = g.t * 1.04
            for name, mk in (("edges", None), ("mask", mask)):
                t0 = time.perf_counter()
                res = edges.refine_pose(m, edges.image_gradients(img, edges.pose_region(m, K, g.R, t1), mk), K, g.R, t1)
                times[name].append((time.perf_counter() - t0) * 1e3)
                errs[name].append(100 * abs(np.log(res.t[2] / g.t[2])))
    n = len(times["edges"])
    print(f"{n} targets of {a.images} LM-O photographs, GT poses pushed 4 % too far, {a.bundle.name}'s meshes")
    print(f"{'refinement':<26}{'median ms':>10}{'p90 ms':>9}{'x edges':>9}{'depth error % (median)':>24}")
    base = float(np.median(times["edges"]))
    for name, label in (("edges", "the photo's edges"), ("mask", "along the detection's mask")):
        v = np.array(times[name])
        print(f"{label:<26}{np.median(v):>10.1f}{np.percentile(v, 90):>9.1f}{np.median(v) / base:>9.2f}"
              f"{np.median(errs[name]):>24.2f}")


if __name__ == "__main__":
    main()
