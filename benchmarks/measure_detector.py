"""Detection accuracy of a BOP detections file on the real LM-O photographs (or any BOP split with
ground truth): per object, the top-1 recall at IoU >= 0.5 and AP at IoU 0.5 against the GT boxes of
the projected CAD models (sixd_infer.bop.detection_eval), and the median detector time per image
that the file records.

    python benchmarks/measure_detector.py ../shared/data/lmo/detections/cosypose-maskrcnn-pbr_lmo-test.json
    sixd detect ../shared/data/lmo --out dets.json && python benchmarks/measure_detector.py dets.json \
        --accuracy-out acc.json          # then: sixd export-detector RUN/detector.pt --out DIR --accuracy acc.json
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from sixd_infer.bop.detection_eval import evaluate_detections
from sixd_infer.bop.inout import read_json
from sixd_infer.objects import resolve_objs

REAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "lmo"


def file_time_ms(path: Path) -> float | None:
    """Median per-image time (ms) a BOP'22 detections file records, or None when it records none."""
    data = read_json(path, "detections file")
    per = {}
    for d in data if isinstance(data, list) else []:
        if isinstance(d, dict) and isinstance(d.get("time"), (int, float)) and d["time"] >= 0:
            per[(d.get("scene_id"), d.get("image_id"))] = d["time"]
    return float(np.median(list(per.values())) * 1e3) if per else None


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("detections", type=Path, help="BOP'22 detections file (or a CDPN/GDR dict).")
    ap.add_argument("--dataset", type=Path, default=REAL, help="BOP root with GT (default: ../shared/data/lmo).")
    ap.add_argument("--objects", default=None, help="Names or ids, comma separated (default: every target object).")
    ap.add_argument("--iou", type=float, default=0.5)
    ap.add_argument("--json", type=Path, default=None, help="Write the figures here.")
    ap.add_argument("--accuracy-out", type=Path, default=None,
                    help="Write {obj_name: {SPLIT: {...}}} for `sixd export-detector --accuracy`; an existing "
                         "file keeps its other splits.")
    ap.add_argument("--split", default="real_lmo", help="The record's split name (default real_lmo).")
    ap.add_argument("--command", default=None, help="How the detections were made, for the record.")
    a = ap.parse_args(argv)
    res = evaluate_detections(a.dataset, a.detections, resolve_objs(a.objects), iou_thr=a.iou)
    ms = file_time_ms(a.detections)
    print(f"{a.detections.name} on {a.dataset} (GT boxes of the projected models, IoU >= {a.iou})")
    print(f"| object | targets | detections | top-1 recall % | AP % | median IoU (top-1) |")
    print("|---|---|---|---|---|---|")
    for o, r in res.items():
        if o == "mean":
            continue
        iou = "-" if r["median_iou_top1"] is None else f"{r['median_iou_top1']:.2f}"
        print(f"| {r['name']} | {r['n_targets']} | {r['n_detections']} | {r['recall_top1']:.1f} | {r['ap']:.1f} | {iou} |")
    print(f"| **mean** | | | **{res['mean']['recall_top1']:.1f}** | **{res['mean']['ap']:.1f}** | |")
    if ms is not None:
        print(f"detector time recorded in the file: {ms:.1f} ms per image (median)")
    out = {"detections": str(a.detections), "dataset": str(a.dataset), "iou": a.iou, "time_ms_median": ms,
           "objects": {str(k): v for k, v in res.items()}}
    if a.json:
        a.json.write_text(json.dumps(out, indent=1))
    if a.accuracy_out:
        cmd = (a.command + " && " if a.command else "") + \
            f"python benchmarks/measure_detector.py {a.detections} --dataset {a.dataset}"
        rec = json.loads(a.accuracy_out.read_text()) if a.accuracy_out.is_file() else {}
        for o, r in res.items():
            if o != "mean":
                rec.setdefault(r["name"], {})[a.split] = {
                    "recall_top1_iou50": r["recall_top1"], "ap50": r["ap"], "median_iou_top1": r["median_iou_top1"],
                    "n_targets": r["n_targets"], "time_ms_median": ms, "command": cmd}
        a.accuracy_out.write_text(json.dumps(rec, indent=1))
    return out


if __name__ == "__main__":
    main()
