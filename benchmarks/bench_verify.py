"""Time of the detector and of the pose network's verification of its boxes (sixd_infer.verify) per
photograph, with a gate (only objects whose second box scores >= gate x the best) against verifying
every object (gate 0, the default), and verifying every object with the boxes refined by the pose (the camera
known, as `sixd detect ROOT`, `sixd bop` and `sixd predict` run it), interleaved in one process on the same photographs; with several
--detector bundles (e.g. the same weights exported at two input sizes), each on every photograph in turn,
the first the baseline of the ratios.

    python benchmarks/bench_verify.py [--detector DIR ...] [--gate 0.7] [--dataset ../shared/data/lmo]
                                      [--images 100] [--threads 2]

Prints ms per photograph (median / p90), the boxes verified, and the ratios.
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
    ap.add_argument("--detector", type=Path, action="append", default=None,
                    help="detector bundle folder (repeat to compare; default: the shipped one)")
    ap.add_argument("--images", type=int, default=100)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--gate", type=float, default=0.7)
    a = ap.parse_args()
    g = a.gate
    ds = BopDataset(a.dataset)
    keys = [(s, i) for s in ds.scene_ids() for i in ds.image_ids(s)][:a.images]
    images = [read_rgb(ds.image_path(*k)) for k in keys]
    Ks = [ds.K(*k) for k in keys]
    dets = [Detector.from_bundle(p, threads=a.threads) for p in (a.detector or [None])]
    est = object_estimators(dets[0].obj_ids, None, None, a.threads, "cpu")
    stages = ("detector", "verify, every object", f"verify, gate {g}", "verify + refine, every")
    t = {(k, s): [] for k in range(len(dets)) for s in stages}
    n = {(k, s): [] for k in range(len(dets)) for s in stages[1:]}
    for det in dets:                                                         # warm-up
        verify_detections(det.detect(images[0], max_per_obj=TOP_K), images[0], est, gate=0.0)
    for j, img in enumerate(images):
        for k, det in enumerate(dets):
            t0 = time.perf_counter()
            found = det.detect(img, max_per_obj=TOP_K)
            t[k, "detector"].append((time.perf_counter() - t0) * 1e3)
            for name, gate, K in zip(stages[1:], (0.0, g, 0.0), (None, None, Ks[j])):
                n[k, name].append(len(in_doubt(found, est, TOP_K, gate)[0]))
                t0 = time.perf_counter()
                verify_detections(found, img, est, gate=gate, K=K)
                t[k, name].append((time.perf_counter() - t0) * 1e3)
    print(f"{len(images)} photographs of {a.dataset}, {a.threads} threads; ms per photograph")
    print(f"{'detector (input px)':34s} {'stage':22s} {'median':>8s} {'p90':>8s} {'boxes verified':>15s} "
          f"{'detector + it':>14s} {'x baseline':>11s}")
    # per photograph: the detector's time, and the detector's plus each verification's
    total = {(k, s): np.add(t[k, "detector"], 0 if s == "detector" else t[k, s]) for k, s in t}
    for k, det in enumerate(dets):
        label = f"{det.bundle.path.name} ({det.width}x{det.height})"
        for name in stages:
            nb = f"{np.mean(n[k, name]):15.1f}" if name in stages[1:] else " " * 15
            tot = f"{np.median(total[k, name]):14.1f}" if name != "detector" else " " * 14
            ratio = np.median(total[k, name]) / max(np.median(total[0, name]), 1e-9)
            print(f"{label:34s} {name:22s} {np.median(t[k, name]):8.1f} {np.percentile(t[k, name], 90):8.1f} {nb} "
                  f"{tot} {ratio:10.2f}x")
    every, gated = np.median(t[0, stages[1]]), np.median(t[0, stages[2]])
    print(f"verification time, every object / gated ({dets[0].bundle.path.name}): {every / max(gated, 1e-9):.2f}x")


if __name__ == "__main__":
    main()
