"""`sixd diagnose DATASET --detections FILE`: the error budget (detection, keypoints, PnP) per object."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn
from rich.table import Table

from .main import app, console, run_guarded


@app.command()
def diagnose(
    dataset: Path = typer.Argument(..., help="BOP dataset root with ground truth (camera.json, models/, test/)."),
    detections: Path = typer.Option(..., "--detections", help="Detections: BOP'22 list or CDPN/GDR dict JSON."),
    objects: Optional[str] = typer.Option(None, "--objects", help="Names or ids, comma separated (default: all with a bundle)."),
    model_dir: Optional[Path] = typer.Option(None, "--model-dir", help="Folder of bundles."),
    limit: Optional[int] = typer.Option(None, "--limit", help="Only the first N images."),
    json_out: Optional[Path] = typer.Option(None, "--json", help="Write the figures to this JSON file."),
    seed: int = typer.Option(0, "--seed"),
    device: str = typer.Option("cpu", "--device", help="cpu or cuda."),
    threads: int = typer.Option(2, "--threads", help="onnxruntime threads."),
    int8: bool = typer.Option(False, "--int8", help="Use the objects' int8 bundles."),
    translation: Optional[str] = typer.Option(None, "--translation",
                                              help="pnp, size_head or fused (default: the bundle's choice)."),
):
    """Run each target from the detection box and from the GT box, in heatmap and diffusion mode:
    detection rate and IoU, median keypoint error (px), ADD(-S) at 0.1 d, and PnP headroom (the ADD
    that PnP reaches on GT keypoints with noise of the measured size)."""
    from sixd_infer.bop.batch import select_objects
    from sixd_infer.bop.diagnose import VIS_BINS, by_visible_share
    from sixd_infer.bop.diagnose import diagnose as run

    def go():
        ids = select_objects(objects, model_dir, "int8" if int8 else None)
        with Progress(TextColumn("targets"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(),
                      console=console, transient=True) as pg:
            task = pg.add_task("diagnose", total=None)
            rep = run(dataset, detections, ids, model_dir=model_dir, limit=limit, seed=seed, threads=threads,
                      device=device, precision="int8" if int8 else None, translation=translation,
                      progress=lambda i, n: pg.update(task, completed=i, total=n))
        t = Table(title=f"error budget on {dataset}")
        t.add_column("figure")
        for s in rep.values():
            t.add_column(s["name"], justify="right")
        rows = [("targets", "n_targets"), ("detected %", "detected"), ("IoU det/GT", "det_iou_median")]
        for b in ("det", "gt"):
            for m in ("heatmap", "diffusion"):
                rows += [(f"kp px {b} {m[:4]}", f"kp_err_px_{b}_{m}"), (f"ADD % {b} {m[:4]}", f"add_{b}_{m}"),
                         (f"rot deg {b} {m[:4]}", f"rot_err_deg_{b}_{m}"), (f"depth % {b} {m[:4]}", f"depth_err_pct_{b}_{m}"),
                         (f"depth bias % {b} {m[:4]}", f"depth_bias_pct_{b}_{m}"),
                         (f"ADD % true z {b} {m[:4]}", f"add_true_depth_{b}_{m}"),
                         (f"ADD % true R {b} {m[:4]}", f"add_true_rot_{b}_{m}")]
        rows += [(f"PnP room % {m[:4]}", f"pnp_headroom_{m}") for m in ("heatmap", "diffusion")]
        f = lambda v: "-" if v is None else f"{v:g}"
        for label, key in rows:
            t.add_row(label, *(f(s[key]) for s in rep.values()))
        console.print(t)
        console.print("det / gt: from the detector's box / the projected-CAD GT box; heat / diff: heatmap argmax / "
                      "diffusion; kp px: median keypoint error, image px; ADD %: ADD(-S) at 0.1 d; PnP room: ADD(-S) "
                      "% of PnP on GT keypoints + noise of the measured error; rot deg / depth %: median rotation error and "
                      "|z - z_gt| / z_gt; depth bias %: the median of 100 ln(z / z_gt), > 0 when the poses are too far; ADD % true z: the same poses moved along their ray to the true depth; ADD % true R: their t with the true "
                      "rotation.")
        pooled = {m: [r for s in rep.values() for r in s[f"visible_rows_det_{m}"]] for m in ("heatmap", "diffusion")}
        if any(pooled.values()):
            v = Table(title="by visible share, all objects (the detection's box and mask)")
            v.add_column("v")
            for m in ("heatmap", "diffusion"):
                for c in ("n", "ADD", "ADD z*", "bias"):
                    v.add_column(f"{c} {m[0]}", justify="right")
            bins = {m: {tuple(b["v"]): b for b in by_visible_share(pooled[m])} for m in pooled}
            for lo, hi in zip(VIS_BINS[:-1], VIS_BINS[1:]):
                cells = []
                for m in ("heatmap", "diffusion"):
                    b = bins[m].get((lo, hi))
                    cells += ["-"] * 4 if b is None else [str(b["n"]), f"{b['add']:g}", f"{b['add_true_depth']:g}",
                                                          f"{b['depth_bias_pct']:+g}"]
                v.add_row(f"{lo:.1f}-{hi:.1f}", *cells)
            console.print(v)
            console.print("v: visible share |mask & silhouette| / |silhouette| at the pose from the detection's box (the "
                          "dataset's mesh at that pose); h / d: heatmap / diffusion; ADD: ADD(-S) % at 0.1 d; ADD z*: at "
                          "the true depth; bias: median 100 ln(z / z_gt) %. Per target in the JSON (visible_rows_det_*).")
        if json_out is not None:
            json_out.write_text(json.dumps({str(k): v for k, v in rep.items()}, indent=1) + "\n")
            console.print(f"wrote {json_out}")
    run_guarded(go)
