"""Time of the detector and of the pose network's verification of its boxes (sixd_infer.verify) per
photograph, with a gate (only objects whose second box scores >= gate x the best) against verifying
every object (gate 0, the default), interleaved in one process on the same photographs.

    python benchmarks/bench_verify.py [--gate 0.7] [--dataset ../shared/data/lmo] [--images 100] [--threads 2]

Prints ms per photograph (median / p90) and the boxes verified, and the ratio of the two.
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from sixd_infer.bop import BopDataset
from sixd_infer.bop.batch import object_estimators
from sixd_infer.detector import Detector
from sixd_infer.images import read_rgb
from sixd_infer.verify import TOP_K, in_doubt, verify_detections

REAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "lmo"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dataset", type=Path, default=REAL)
    ap.add_argument("--images", type=int, default=100)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--gate", type=float, default=0.7)
    a = ap.parse_args()
    g = a.gate
    ds = BopDataset(a.dataset)
    paths = [ds.image_path(s, i) for s in ds.scene_ids() for i in ds.image_ids(s)][:a.images]
    images = [read_rgb(p) for p in paths]
    det = Detector.from_bundle(None, threads=a.threads)
    est = object_estimators(det.obj_ids, None, None, a.threads, "cpu")
    verify_detections(det.detect(images[0], max_per_obj=TOP_K), images[0], est, gate=0.0)   # warm-up
    t = {"detector": [], "verify, every object": [], f"verify, gate {g}": []}
    n = {"verify, every object": [], f"verify, gate {g}": []}
    for img in images:
        t0 = time.perf_counter()
        found = det.detect(img, max_per_obj=TOP_K)
        t["detector"].append((time.perf_counter() - t0) * 1e3)
        for name, gate in (("verify, every object", 0.0), (f"verify, gate {g}", g)):
            n[name].append(len(in_doubt(found, est, TOP_K, gate)[0]))
            t0 = time.perf_counter()
            verify_detections(found, img, est, gate=gate)
            t[name].append((time.perf_counter() - t0) * 1e3)
    print(f"{len(images)} photographs of {a.dataset}, {a.threads} threads; ms per photograph")
    print(f"{'stage':28s} {'median':>8s} {'p90':>8s} {'boxes verified (mean)':>22s} {'detector + it, median':>22s}")
    for name, v in t.items():
        tot = "" if name == "detector" else f"{np.median(np.add(t['detector'], v)):22.1f}"
        nb = f"{np.mean(n[name]):22.1f}" if name in n else " " * 22
        print(f"{name:28s} {np.median(v):8.1f} {np.percentile(v, 90):8.1f} {nb} {tot}")
    every, gated = np.median(t["verify, every object"]), np.median(t[f"verify, gate {g}"])
    print(f"verification time, every object / gated: {every / max(gated, 1e-9):.2f}x")


if __name__ == "__main__":
    main()
