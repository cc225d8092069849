"""Measure a bundle's ADD(-S) at 0.1 d on a held-out synthetic split and the real LM-O photographs,
in both modes and every translation, and write the accuracy record that `sixd export --accuracy`
and `sixd quantize --accuracy` put into the manifest (OUT, keyed by object name; the means and
the settings chosen on the synthetic split go to OUT with suffix .summary.json).

    python benchmarks/measure_accuracy.py BUNDLE --synthetic data/synth_test --out acc.json [--int8]

Each measurement is what these commands give (written into the record beside the figures):
    sixd bop ROOT --detections DETS --out r.csv --model-dir DIR [--no-diffusion|--diffusion] --translation T
    sixd eval r.csv --dataset ROOT --json e.json
Synthetic: GT visible boxes (`detections_gt.json` of `sixd synth --split test`); real: the BOP'22
default CosyPose detections of ../shared/data/lmo. The record keeps, per object and split, the
figures of the bundle's own translation (chosen on the synthetic split, see --choose) under
"heatmap" / "diffusion", and every translation's under "by_translation"; the heatmap path runs the
bundle's test-time views (manifest `views`, recorded as "heatmap_views"), the diffusion path its
`diffusion_views` and DDIM steps (recorded as "diffusion_views", "ddim_steps"). These records are the
network's own poses: where the bundle refines on edges by default they are measured with `--no-refine`.
A bundle with edge refinement also gets the default path's records, in its default mode: "edges" (the
photo's edges alone: synthetic `detections_gt.json`, real `--no-masks`) and "edges_masks" (along each
detection's mask: synthetic `detections_gt_masks.json` of `sixd synth --split test`, real the CosyPose masks).
"""
from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

from sixd_infer.bop.batch import run_bop
from sixd_infer.bop.evaluate import evaluate
from sixd_infer.bundle import TRANSLATIONS, load_bundle

REAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "lmo"
REAL_DETS = "detections/cosypose-maskrcnn-pbr_lmo-test.json"


EDGES_DESC = "edges (the bundle's meshes), on by default"
MASKS_DESC = ("edges along each detection's visible mask (its outline moved onto the photo's edges), the diffusion and "
              "the heatmap poses both refined, the one more on the mask kept; on by default where the detections have masks")


def measure(bundle: Path, root: Path, dets: Path, diffusion: bool | None, translation: str | None, int8: bool,
            refine: bool = False, masks: bool = True) -> dict:
    """{obj_name: eval figures} and the mean, for one split, mode and translation (None: the bundle's)."""
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "r.csv"
        run_bop(root, dets, out, model_dir=bundle.parent, diffusion=diffusion, translation=translation,
                precision="int8" if int8 else "fp32", refine=refine, masks=masks)
        e = evaluate(out, root)
    return {o["name"]: {k: o[k] for k in ("add_s_01d", "auc_add_s", "n_targets", "n_missing")}
            for o in e["objects"].values()} | {"_mean": e["mean"]["add_s_01d"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("bundle", type=Path)
    ap.add_argument("--synthetic", type=Path, required=True, help="held-out `sixd synth --split test` root")
    ap.add_argument("--synthetic-desc", default="held-out synthetic split")
    ap.add_argument("--real", type=Path, default=REAL)
    ap.add_argument("--real-detections", type=Path, default=None,
                    help=f"the real split's detections (default: REAL/{REAL_DETS}, with masks)")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--int8", action="store_true", help="the bundle is an int8 variant")
    ap.add_argument("--translations", default=",".join(TRANSLATIONS))
    a = ap.parse_args()
    b = load_bundle(a.bundle)
    names = [o.obj_name for o in b.manifest.objects]
    has_size = b.manifest.model_config.get("size_head", False)
    trs = [t for t in a.translations.split(",") if t == "pnp" or has_size]
    real_dets = a.real_detections or a.real / REAL_DETS
    splits = {"synthetic": (a.synthetic, a.synthetic / "detections_gt.json", a.synthetic_desc + ", GT visible boxes"),
              "real_lmo": (a.real, real_dets, "the 100 real LM-O photographs in ../shared/data/lmo, "
                                                      "BOP'22 default CosyPose detections")}
    figures = {}
    for split, (root, dets, _) in splits.items():
        for mode in ("heatmap", "diffusion"):
            for tr in trs:
                figures[(split, mode, tr)] = r = measure(a.bundle, root, dets, mode == "diffusion", tr, a.int8)
                print(f"{split:9s} {mode:9s} {tr:9s} mean {r['_mean']:5.1f}  " +
                      " ".join(f"{n} {r[n]['add_s_01d']:.1f}" for n in names if n in r), flush=True)
    # the translation and the mode are chosen on the synthetic split alone (mean over objects)
    best_tr = max(trs, key=lambda t: figures[("synthetic", "heatmap", t)]["_mean"] +
                  figures[("synthetic", "diffusion", t)]["_mean"])
    best_mode = max(("heatmap", "diffusion"), key=lambda m: figures[("synthetic", m, best_tr)]["_mean"])
    flag = " --int8" if a.int8 else ""
    refines = bool(b.manifest.edges.get("refine"))
    own = " --no-refine" if refines else ""
    # the default path (the bundle's mode, translation and refinement) where the bundle refines on edges
    default_path = {}           # (split, key) -> (figures, command), in the bundle's default mode
    default_mode = b.manifest.default_mode
    if refines:
        masked = {"synthetic": a.synthetic / "detections_gt_masks.json", "real_lmo": real_dets}
        for split, (root, dets, _) in splits.items():
            for key, d, use_masks, extra in (("edges", dets, False, " --no-masks" if split == "real_lmo" else ""),
                                             ("edges_masks", masked[split], True, "")):
                if not d.exists():
                    print(f"{split:9s} {key}: {d} is not there; not measured", flush=True)
                    continue
                r = measure(a.bundle, root, d, None, None, a.int8, refine=True, masks=use_masks)
                default_path[(split, key)] = (r, f"sixd bop {root} --detections {d} --out r.csv{extra}{flag}; "
                                                 f"sixd eval r.csv --dataset {root}")
                print(f"{split:9s} {key:12s} {default_mode:9s} mean {r['_mean']:5.1f}  " +
                      " ".join(f"{n} {r[n]['add_s_01d']:.1f}" for n in names if n in r), flush=True)
    # int8 kernels differ by CPU (onnxruntime's u8s8 paths without VNNI saturate), so the record says where
    from sixd_export.bench import machine_info
    mi = machine_info()
    cpu = {"model": mi["cpu"], "simd": mi["simd"], "onnxruntime": mi["versions"]["onnxruntime"]}
    acc = {}
    for n in names:
        acc[n] = {}
        for split, (root, dets, desc) in splits.items():
            rec = {"data": desc, "command": f"sixd bop {root} --detections {dets} --out r.csv [--no-diffusion|--diffusion]"
                                            f" --translation {best_tr}{own}{flag}; sixd eval r.csv --dataset {root}",
                   "translation": best_tr, "heatmap_views": b.manifest.views,
                   "diffusion_views": b.manifest.diffusion_views, "ddim_steps": b.manifest.diffusion["ddim_steps"],
                   "cpu": cpu}
            for mode in ("heatmap", "diffusion"):
                if n in figures[(split, mode, best_tr)]:
                    rec[mode] = figures[(split, mode, best_tr)][n]
            rec["by_translation"] = {f"{mode}/{t}": round(figures[(split, mode, t)][n]["add_s_01d"], 2)
                                     for mode in ("heatmap", "diffusion") for t in trs if n in figures[(split, mode, t)]}
            for key in ("edges", "edges_masks"):
                if (split, key) in default_path and n in default_path[(split, key)][0]:
                    r, cmd = default_path[(split, key)]
                    rec[key] = {default_mode: r[n], "command": cmd, "refine": EDGES_DESC if key == "edges" else MASKS_DESC}
            acc[n][split] = rec
    summary = {f"{s}/{m}/{t}": round(float(v["_mean"]), 2) for (s, m, t), v in figures.items()}
    summary |= {f"{s}/{k}": round(float(v[0]["_mean"]), 2) for (s, k), v in default_path.items()}
    a.out.write_text(json.dumps(acc, indent=1))
    side = a.out.with_suffix(".summary.json")
    side.write_text(json.dumps({"chosen": {"translation": best_tr, "default_mode": best_mode}, "means": summary}, indent=1))
    print(f"chosen on the synthetic split: translation {best_tr}, default mode {best_mode}; written {a.out}, {side}")


if __name__ == "__main__":
    main()
