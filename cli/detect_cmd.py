"""`sixd detect IMAGE... | ROOT --out dets.json`: the project's detector over photos or a BOP split,
written in the BOP'22 detections schema."""
from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn
from rich.table import Table

from sixd_infer.errors import SixdError
from sixd_infer.verify import KEPT_SCALE

from .main import app, console, err_console, run_guarded

VERIFY_GATE_HELP = ("Verify an object's boxes only when its second scores at least this times its best; the "
                    f"others keep the detector's score x {KEPT_SCALE} (0: every object, the default; 0.7: 1.6x "
                    "faster, AP -2.5 on the LM-O photographs).")


def image_keys(paths: list[Path]) -> list[tuple[tuple[int, int], Path]]:
    """[((scene_id, image_id), path)] of photos given by path: scene_id from a BOP layout
    SCENE/rgb/IM.png (else 0), image_id the number in the file name when every file has one and
    the keys are distinct, else the position in the list (scene 0)."""
    keys = []
    for p in paths:
        scene = int(p.parent.parent.name) if p.parent.name == "rgb" and p.parent.parent.name.isdigit() else 0
        keys.append((scene, int(p.stem)) if p.stem.isdigit() else None)
    if any(k is None for k in keys) or len(set(keys)) != len(keys):
        keys = [(0, i) for i in range(len(paths))]
    return list(zip(keys, paths))


def split_images(root: Path, split: str = "test") -> list[tuple[tuple[int, int], Path]]:
    """[((scene_id, im_id), path)] of every image under ROOT/split/SCENE/rgb."""
    from sixd_infer.bop import BopDataset
    ds = BopDataset(root, split)
    out = [((s, i), ds.image_path(s, i)) for s in ds.scene_ids() for i in ds.image_ids(s)]
    if not out:
        raise SixdError(f"no images under {root / split}/SCENE/rgb")
    return out


def pose_verifiers(obj_ids, model_dir, threads: int, device: str) -> dict:
    """{obj_id: PoseEstimator} for the objects that have a pose bundle installed (sixd_infer.verify)."""
    from sixd_infer.bop.batch import object_estimators
    from sixd_infer.bundle import find_bundle

    have = []
    for o in obj_ids:
        try:
            find_bundle(o, None, model_dir)
            have.append(o)
        except SixdError:
            pass
    return object_estimators(have, model_dir, None, threads, device) if have else {}


def _detect(inputs, obj, out, overlay, model, model_dir, threads, device, score_threshold, max_per_obj, split,
            verify=True, verify_gate=0.0, int8=False, camera=None):
    import cv2
    import numpy as np

    from sixd_infer.bop.detections import write_detections
    from sixd_infer.detector import Detector
    from sixd_infer.verify import TOP_K, check_gate, verify_detections
    from sixd_infer.images import read_rgb
    from sixd_infer.objects import obj_name, resolve_obj
    from sixd_infer.overlay import draw_box

    cams = None                                  # (scene, im) -> K, for the pose's box refinement (verify)
    if len(inputs) == 1 and inputs[0].is_dir():
        jobs = split_images(inputs[0], split)
        from sixd_infer.bop import BopDataset
        ds = BopDataset(inputs[0], split)
        if camera is not None:
            raise SixdError(f"--camera is for image files: the BOP root {inputs[0]} has its own cameras "
                            "(scene_camera.json, camera.json)")
        try:
            cams = {k: ds.K(*k) for k, _ in jobs}
        except SixdError:
            cams = None
    else:
        for p in inputs:
            if p.is_dir():
                raise SixdError(f"{p} is a folder: give image files, or one BOP dataset root ({p}/{split}/SCENE/rgb)")
        jobs = image_keys(list(inputs))
        if camera is not None:
            from sixd_infer.bop import load_camera
            K = load_camera(camera)
            cams = {k: K for k, _ in jobs}
    if out.is_dir():
        raise SixdError(f"--out {out} is a folder: give a detections file path (dets.json)")
    if score_threshold is not None and not 0.0 <= score_threshold <= 1.0:
        raise SixdError(f"--score-threshold must be in [0, 1], got {score_threshold}")
    if max_per_obj is not None and max_per_obj < 1:
        raise SixdError(f"--max-per-obj must be >= 1, got {max_per_obj}")
    check_gate(verify_gate)
    if int8 and model is not None:
        raise SixdError("--int8 picks the int8 detector in the lookup dirs; with --model give that bundle's folder "
                        "and leave out --int8")
    ids = [resolve_obj(o) for o in obj] if obj else None
    det = Detector.from_bundle(model, model_dir, threads=threads, device=device,
                               obj_id=ids[0] if ids and model is None else None,
                               precision="int8" if int8 else None)
    verifiers = pose_verifiers(ids or det.obj_ids, model_dir, threads, device) if verify else {}
    if verify:
        unverified = [obj_name(o) for o in (ids or det.obj_ids) if o not in verifiers]
        if unverified:
            err_console.print(f"note: no pose bundle for {', '.join(unverified)}: their boxes keep the detector's "
                              "scores", highlight=False)
    if max_per_obj is None and verifiers:
        max_per_obj = TOP_K
    if overlay is not None:
        overlay.mkdir(parents=True, exist_ok=True)
    found, times, skipped = {}, [], 0
    with Progress(TextColumn("images"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(),
                  console=console, transient=True) as pg:
        task = pg.add_task("detect", total=len(jobs))
        for key, path in jobs:
            try:
                rgb = read_rgb(path)
            except SixdError as e:
                err_console.print(f"note: skipped {escape(str(e))}", highlight=False)
                skipped += 1
                continue
            dets = det.detect(rgb, obj_ids=ids, max_per_obj=max_per_obj, score_threshold=score_threshold)
            if verifiers and dets:
                dets = verify_detections(dets, rgb, verifiers, top_k=max_per_obj, gate=verify_gate,
                                         K=cams.get(key) if cams else None)
            times.append(dets[0].time if dets else None)
            found[key] = dets
            if overlay is not None:
                vis = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
                for d in dets:
                    vis = draw_box(vis, d.bbox, label=f"{obj_name(d.obj_id)} {d.score:.2f}")
                cv2.imwrite(str(overlay / f"{key[0]:06d}_{key[1]:06d}.png"), vis)
            pg.update(task, advance=1)
    n = write_detections(out, {k: v for k, v in found.items() if v})
    t = Table(title=escape(f"sixd detect -> {out}"))
    for c in ("object", "images with a box", "boxes"):
        t.add_column(c, justify="right")
    for oid in (ids or det.obj_ids):
        per = [sum(d.obj_id == oid for d in v) for v in found.values()]
        t.add_row(escape(obj_name(oid)), str(sum(p > 0 for p in per)), str(sum(per)))
    console.print(t)
    ms = [x * 1e3 for x in times if x is not None]
    console.print(f"{n} detections in {len(found)} images ({skipped} unreadable, skipped) written to "
                  f"{escape(str(out))}" + (f"; {np.median(ms):.1f} ms per image (median)" if ms else ""),
                  highlight=False)


@app.command()
def detect(
    inputs: List[Path] = typer.Argument(..., help="Image files, or one BOP dataset root (ROOT/test/SCENE/rgb)."),
    obj: Optional[List[str]] = typer.Option(None, "--obj", help="Only these objects (repeat; default: all the detector finds)."),
    out: Path = typer.Option(..., "--out", help="Detections file to write (BOP'22 list)."),
    overlay: Optional[Path] = typer.Option(None, "--overlay", help="Write each image with its boxes into this folder."),
    model: Optional[Path] = typer.Option(None, "--model", help="Detector bundle folder (default: found in the lookup dirs)."),
    model_dir: Optional[Path] = typer.Option(None, "--model-dir", help="Extra folder of bundles."),
    threads: int = typer.Option(2, "--threads", help="onnxruntime threads."),
    device: str = typer.Option("cpu", "--device", help="cpu or cuda."),
    score_threshold: Optional[float] = typer.Option(None, "--score-threshold", help="Default: the bundle's."),
    max_per_obj: Optional[int] = typer.Option(None, "--max-per-obj", help="Boxes per object and image (default: the bundle's)."),
    split: str = typer.Option("test", "--split", help="Split folder of a BOP root."),
    verify: bool = typer.Option(True, "--verify/--no-verify",
                                help="Re-score each object's best boxes (3 unless --max-per-obj) by its pose "
                                     "network's heatmap peaks, where a pose bundle is installed (default)."),
    verify_gate: float = typer.Option(0.0, "--verify-gate", help=VERIFY_GATE_HELP),
    int8: bool = typer.Option(False, "--int8", help="Use the int8 detector found in the lookup dirs (`sixd quantize "
                                                    "DETECTOR`; faster, accuracy in its manifest)."),
    camera: Optional[Path] = typer.Option(None, "--camera", help="BOP camera.json of the image files: the verified "
                                          "boxes are then refined by the pose (a BOP root's own cameras are used)."),
):
    """2D boxes of the known objects in photos, as a BOP'22 detections file (scene_id, image_id,
    category_id, bbox [x, y, w, h] px, score, time s). For a BOP root the ids come from
    ROOT/test/SCENE/rgb/IM.png; for files, scene_id is SCENE of a .../SCENE/rgb/ path (else 0) and
    image_id the number in the file name when every name has a distinct one, else the position
    in the argument list. Scores are the detector's times the pose network's mean heatmap peak
    (sixd_infer.verify) unless --no-verify, and with the camera known (a BOP root, or --camera) the
    verified boxes are refined by the pose; time is the detection's and the verification's."""
    run_guarded(_detect, inputs, obj, out, overlay, model, model_dir, threads, device, score_threshold, max_per_obj,
                split, verify, verify_gate, int8, camera)
