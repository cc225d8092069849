"""`sixd bop DATASET_ROOT [--detections FILE] --out RESULTS.csv`: batch over a BOP test split (boxes
from the detections file, else from the installed detector)."""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import numpy as np
import typer
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Table

from .detect_cmd import VERIFY_GATE_HELP
from .main import app, console, err_console, run_guarded


@app.command()
def bop(
    dataset: Path = typer.Argument(..., help="BOP dataset root (camera.json, models/, test/)."),
    detections: Optional[Path] = typer.Option(None, "--detections",
                                              help="Detections: BOP'22 list or CDPN/GDR dict JSON (default: run "
                                                   "the installed detector on each image)."),
    out: Path = typer.Option(..., "--out", help="Results CSV (BOP format)."),
    targets: Optional[Path] = typer.Option(None, "--targets", help="Default: the root's test_targets_bop19.json."),
    objects: Optional[str] = typer.Option(None, "--objects", help="Names or ids, comma separated (default: all with a bundle)."),
    model_dir: Optional[Path] = typer.Option(None, "--model-dir", help="Folder of bundles."),
    limit: Optional[int] = typer.Option(None, "--limit", help="Only the first N images."),
    resume: bool = typer.Option(False, "--resume", help="Continue an interrupted run of the same file."),
    vis: Optional[Path] = typer.Option(None, "--vis", help="Write overlays (estimate green, GT orange) here."),
    seed: int = typer.Option(0, "--seed"),
    diffusion: Optional[bool] = typer.Option(None, "--diffusion/--no-diffusion",
                                             help="Reverse diffusion, or heatmap argmax only (paper Variant A). "
                                                  "Default: the bundle's default_mode."),
    steps: Optional[int] = typer.Option(None, "--steps"),
    samples: Optional[int] = typer.Option(None, "--samples"),
    device: str = typer.Option("cpu", "--device"),
    threads: int = typer.Option(2, "--threads"),
    int8: bool = typer.Option(False, "--int8", help="Use the objects' int8 bundles and, with no --detections, the int8 "
                                                    "detector (sixd quantize variants)."),
    translation: Optional[str] = typer.Option(None, "--translation",
                                              help="pnp, size_head or fused (default: the bundle's choice)."),
    views: Optional[int] = typer.Option(None, "--views", help="1, 3, 7 or 11 views of each box, keypoints and "
                                        "depth combined by the median; on the diffusion path their keypoints anchor "
                                        "one denoising (default: the bundle's)."),
    drop_failed: bool = typer.Option(False, "--drop-failed",
                                     help="Write no row for a pose that fails PnP's checks (default: write its "
                                          "best-effort pose with a near-zero score; BOP counts a missing one as wrong)."),
    verify: bool = typer.Option(True, "--verify/--no-verify",
                                help="Without --detections: re-score each object's best 3 detector boxes by the "
                                     "pose network's heatmap peaks (default), or take the detector's best box."),
    verify_gate: float = typer.Option(0.0, "--verify-gate", help=VERIFY_GATE_HELP),
    refine: Optional[bool] = typer.Option(None, "--refine/--no-refine",
                                          help="Move each pose onto the photo's edges with the bundle's meshes "
                                               "(default: the bundle's choice)."),
    masks: bool = typer.Option(True, "--masks/--no-masks",
                               help="Where the detections file has masks (BOP'22 segmentation), the refinement takes its "
                                    "edges from each mask's outline, moved onto the photo's edges (default), or "
                                    "from the photo alone."),
    own_masks: bool = typer.Option(False, "--own-masks/--no-own-masks",
                                   help="Where a box has no mask, the refinement follows the mask of the pose "
                                        "network's mask head (bundles that have one), not the photo's edges alone "
                                        "(default off: measured lower, docs/EXPERIMENTS.md)."),
):
    """Estimate every target of a BOP split from detections (a file, or the installed detector run per
    image, its time in the BOP time column); rows are flushed image by image."""
    from sixd_infer.bop.batch import run_bop
    from sixd_infer.objects import obj_name

    def go():
        with Progress(TextColumn("images"), BarColumn(), MofNCompleteColumn(), TextColumn("{task.fields[rate]}"),
                      TimeElapsedColumn(), TimeRemainingColumn(), console=console) as pg:
            task = pg.add_task("bop", total=None, rate="")

            def cb(i, total, s):
                el = pg.tasks[0].elapsed or 1e-9
                pg.update(task, completed=i, total=total, rate=f"{i / el:.2f} img/s")
            s = run_bop(dataset, detections, out, targets_path=targets, objects=objects, model_dir=model_dir,
                        limit=limit, resume=resume, vis_dir=vis, diffusion=diffusion, steps=steps,
                        samples=samples, seed=seed, threads=threads, device=device,
                        precision="int8" if int8 else None, translation=translation, drop_failed=drop_failed,
                        views=views, verify=verify, verify_gate=verify_gate, refine=refine, masks=masks, own_masks=own_masks,
                        progress=cb)
        for m in s.messages:
            err_console.print(f"[yellow]note:[/] {escape(m)}", highlight=False, soft_wrap=True)
        t = Table(title=escape(f"sixd bop -> {out}"))
        for c in ("images", "resumed", "skipped", "targets", "estimates", "no detection", "failed poses"):
            t.add_column(c, justify="right")
        # skipped: unreadable, or not of camera.json's size (each named in a note above; redone by --resume)
        t.add_row(*map(str, (s.n_images, s.n_images_resumed, s.n_unreadable + s.n_wrong_size, s.n_targets,
                             s.n_estimates, s.n_no_detection,
                             f"{s.n_failed} ({s.n_failed_written} written, low score)" if s.n_failed_written
                             else s.n_failed)))
        console.print(t)
        tt = Table(title="per-stage time, ms (median / p90)")
        tt.add_column("object")
        stages = ["roi", "initializer", "moc", "encoder", "ddim", "keypoints", "pnp", "refine", "total"]
        table = s.timing_table()
        present = [st for st in stages if any(st in v for v in table.values())]
        for st in present:
            tt.add_column(st, justify="right")
        for o, v in sorted(table.items()):
            tt.add_row(obj_name(o), *(f"{v[st][0]:.1f} / {v[st][1]:.1f}" if st in v else "-" for st in present))
        console.print(tt)
        if s.detector_ms:
            console.print(f"detector: {np.median(s.detector_ms):.1f} / {np.percentile(s.detector_ms, 90):.1f} ms "
                          "per image (median / p90)", highlight=False)
    run_guarded(go)
