"""Render a shipped example `examples/NAME/` with the project's own renderer (never an LM-O photo).

    python examples/make_example.py --obj eggbox --models ../shared/data/lmo/models [--poses tabletop]

Renders held-out synthetic scenes (seed 20261213, unseen by training), keeps the first fully
visible instance of the object at 600-1000 mm, and writes 000000.png, camera.json (BOP) and
gt.json (R row-major, t mm, bbox [x, y, w, h] px of the visible object).
"""
from __future__ import annotations

import argparse
import json
import shutil
import tempfile
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--obj", default="duck", help="LM-O object name or id")
    ap.add_argument("--models", type=Path, default=Path(__file__).resolve().parents[2] / "shared/data/lmo/models")
    ap.add_argument("--out", type=Path, default=None, help="default: examples/NAME")
    ap.add_argument("--seed", type=int, default=20261213)
    ap.add_argument("--poses", default="tabletop", help="uniform or tabletop (the shipped models' training poses)")
    a = ap.parse_args()
    from sixd_infer.objects import obj_name, resolve_obj
    from sixd_models.synth import generate
    oid = resolve_obj(a.obj)
    out = a.out or Path(__file__).resolve().parent / obj_name(oid)
    with tempfile.TemporaryDirectory() as tmp:
        generate(a.models, [oid], 12, tmp, seed=a.seed, dist_range_mm=(600, 1000), n_distractors=(1, 2), poses=a.poses)
        sd = Path(tmp) / "train" / "000000"
        gt, info = (json.loads((sd / f).read_text()) for f in ("scene_gt.json", "scene_gt_info.json"))
        im = next(k for k in sorted(gt, key=int) if info[k][0]["visib_fract"] > 0.95)
        out.mkdir(parents=True, exist_ok=True)
        shutil.copy(sd / "rgb" / f"{int(im):06d}.png", out / "000000.png")
        shutil.copy(Path(tmp) / "camera.json", out / "camera.json")
        g = gt[im][0]
        (out / "gt.json").write_text(json.dumps({
            "obj_id": oid, "obj_name": obj_name(oid), "R": g["cam_R_m2c"], "t": g["cam_t_m2c"],
            "bbox": info[im][0]["bbox_visib"], "source": f"sixd synth --poses {a.poses}, seed {a.seed}, image {im}"}, indent=1))
        print(f"example from image {im}: bbox {info[im][0]['bbox_visib']}")


if __name__ == "__main__":
    main()
