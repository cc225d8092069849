"""`sixd predict IMAGE --obj NAME [--bbox x,y,w,h] --camera FILE | --K fx,fy,cx,cy`; without --bbox the
box is the best box of that object from the installed detector (sixd_infer.detector)."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import cv2
import numpy as np
import typer
from rich.markup import escape
from rich.table import Table

from sixd_infer.errors import SixdError

from .main import app, console, err_console, run_guarded


def parse_floats(text: str, n: int, option: str) -> list[float]:
    try:
        vals = [float(v) for v in text.replace(" ", "").split(",") if v != ""]
    except ValueError:
        raise SixdError(f"{option} must be {n} comma-separated numbers, got {text!r}") from None
    if len(vals) != n:
        raise SixdError(f"{option} must be {n} comma-separated numbers, got {text!r}")
    return vals


def intrinsics(K_text: Optional[str], camera: Optional[Path], image_path: Path) -> np.ndarray:
    """K (3,3) from --K fx,fy,cx,cy or --camera (BOP camera.json, scene_camera entry or file)."""
    if K_text and camera:
        raise SixdError("give either --K or --camera, not both")
    if K_text:
        fx, fy, cx, cy = parse_floats(K_text, 4, "--K")
        return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], float)
    if camera:
        from sixd_infer.bop import load_camera
        im_id = int(image_path.stem) if image_path.stem.isdigit() else None
        return load_camera(camera, im_id=im_id)
    raise SixdError("no intrinsics: give --K fx,fy,cx,cy or --camera camera.json")


def _predict(image, obj, bbox, K_text, camera, model, model_dir, out, overlay, seed, diffusion, steps,
             samples, device, threads, int8, translation=None, views=None, refine=None, mask_path=None):
    from sixd_infer.estimator import PoseEstimator, check_inputs, check_options
    from sixd_infer.images import read_mask, read_rgb
    from sixd_infer.objects import resolve_obj
    from sixd_infer.overlay import draw_box, draw_mask, draw_pose
    from sixd_infer.roi import check_views

    oid = resolve_obj(obj) if obj is not None else None
    if oid is None and model is None:
        raise SixdError("give --obj NAME (e.g. duck) or --model BUNDLE_DIR")
    bb = parse_floats(bbox, 4, "--bbox") if bbox is not None else None
    img, note = read_rgb(image, with_note=True)
    if note:
        err_console.print(f"note: {escape(str(image))}: {note}", highlight=False)
    K = intrinsics(K_text, camera, image)
    if camera:
        from sixd_infer.bop import camera_size
        size = camera_size(camera)
        if size is not None and size != (img.shape[1], img.shape[0]):
            raise SixdError(f"image {image} is {img.shape[1]}x{img.shape[0]} px but {camera} is for "
                            f"{size[0]}x{size[1]}: give the camera of this image (or scale K with the image)")
    mask = None if mask_path is None else read_mask(mask_path, (img.shape[1], img.shape[0]))
    if bb is not None:
        check_inputs(img, K, bb)              # bad input fails before any model is loaded
    check_options(steps, samples, seed)
    if views is not None:
        check_views(views)   # before the detector runs
    est = PoseEstimator.from_bundle(Path(model) if model else oid, model_dir, threads=threads, device=device,
                                    precision="int8" if int8 else None)
    if oid is None:                           # --model without --obj: the bundle's own object
        oid = est.obj_id
    if oid not in est.objects:
        raise SixdError(f"bundle {est.bundle.path} serves objects {sorted(est.objects)}, not {oid}")
    if not est.check_refine(refine) and mask is not None:   # before the detector runs
        raise SixdError("--mask is for the edge refinement, which is off here: leave out --no-refine (or --mask)")
    detection = {"bbox": bb, "score": None, "source": "given"}
    if bb is None:
        detection = detect_box(img, image, oid, model_dir, threads, device, est, "int8" if int8 else None, K=K)
        bb = detection["bbox"]
        check_inputs(img, K, bb)
    pose = est.predict(img, K, bb, obj=oid, diffusion=diffusion, steps=steps, samples=samples, seed=seed,
                       translation=translation, views=views, refine=refine, mask=mask)
    spec = est.objects[pose.obj_id]
    show(pose)
    d = pose.to_dict()
    d["image"] = str(image)
    d["model"] = str(est.bundle.path)
    d["detection"] = detection
    if out:
        try:
            out.parent.mkdir(parents=True, exist_ok=True)
            out.write_text(json.dumps(d, indent=1))
        except OSError as e:
            raise SixdError(f"cannot write --out {out} ({e.strerror or e.__class__.__name__}): give a file path "
                            "in a writable folder") from None
        console.print(f"pose written to {escape(str(out))}", highlight=False)
    if overlay:
        vis = draw_pose(cv2.cvtColor(img, cv2.COLOR_RGB2BGR), pose.R, pose.t, K, spec.bbox_3d,
                        0.5 * spec.diameter, keypoints_2d=pose.keypoints_2d, label=f"{pose.obj_name} {pose.score:.2f}")
        label = "given box" if detection["score"] is None else f"detector {detection['score']:.2f}"
        vis = draw_box(vis, bb, color=(200, 200, 200), label=label)
        if mask is not None:
            vis = draw_mask(vis, mask)
        try:
            overlay.parent.mkdir(parents=True, exist_ok=True)
            ok = not overlay.is_dir() and cv2.imwrite(str(overlay), vis)
        except (OSError, cv2.error):
            ok = False
        if not ok:
            raise SixdError(f"cannot write overlay {overlay}: use a .png or .jpg path in a writable folder")
        console.print(f"overlay written to {escape(str(overlay))}", highlight=False)
    if not pose.success:
        from sixd_infer.estimator import has_estimate
        if not has_estimate(pose):
            raise SixdError(f"no pose: {pose.reason}")
        err_console.print(f"[yellow]warning:[/] PnP's checks failed ({escape(pose.reason)}): the pose above is a "
                          "best effort (success false, score 0 in the JSON); check it on the overlay",
                          highlight=False, soft_wrap=True)


def detect_box(img, image: Path, oid: int, model_dir, threads: int, device: str, est,
               precision: str | None = None, K: np.ndarray | None = None) -> dict:
    """{bbox, score, detector_score, detector_bbox, source: "detector", detector: its folder} of the best box of object
    oid in img: the first detector bundle [of that precision] that finds it gives its best boxes, the
    pose estimator est re-scores them and, given K, refines their boxes (sixd_infer.verify); a one-line SixdError when no detector is
    installed or it finds no such object."""
    from sixd_infer.bundle import find_detector
    from sixd_infer.detector import Detector
    from sixd_infer.objects import obj_name
    from sixd_infer.verify import TOP_K, verify_pairs

    try:
        path = find_detector(model_dir, oid, precision)
    except SixdError as e:                     # its message names the folders and how to install one
        raise SixdError(f"no box: {e}; or give --bbox x,y,w,h in px") from None
    det = Detector.from_bundle(path, threads=threads, device=device)
    found = det.detect(img, obj_ids=[oid], max_per_obj=TOP_K)
    if not found:
        raise SixdError(f"no {obj_name(oid)} found in {image}: the detector {path} has no box of it scoring >= "
                        f"{det.score_threshold}; give --bbox x,y,w,h in px")
    src, best = verify_pairs(found, img, {oid: est}, K=K)[0]
    raw = src.score
    console.print(f"box from the detector: {', '.join(f'{v:.1f}' for v in best.bbox)} (score {best.score:.3f}: "
                  f"detector {raw:.3f} x heatmap peaks, best of {len(found)}"
                  f"{', its box refined by the pose' if best.bbox != src.bbox else ''}; {best.time * 1e3:.1f} ms)",
                  highlight=False)
    return {"bbox": [float(v) for v in best.bbox], "score": float(best.score), "detector_score": float(raw),
            "detector_bbox": [float(v) for v in src.bbox], "source": "detector", "detector": str(path)}


def show(pose) -> None:
    t = Table(title=escape(f"{pose.obj_name} (obj {pose.obj_id})"), show_header=False)
    R = pose.R
    t.add_row("R", "\n".join("  ".join(f"{v:+.5f}" for v in row) for row in R))
    t.add_row("t (mm)", "  ".join(f"{v:.2f}" for v in pose.t))
    t.add_row("score", f"{pose.score:.3f}")
    t.add_row("mode", ("diffusion (MoC -> DDIM)" + (f", anchored at the median of {pose.views} views"
                                                    if pose.views > 1 else "")) if pose.samples_2d is not None else
              "heatmap argmax" + (f", median of {pose.views} views" if pose.views > 1 else ""))
    t.add_row("translation", {"pnp": "PnP", "size_head": "PnP ray, size-head depth",
                              "fused": "PnP ray, mean of PnP and size-head depth"}[pose.translation])
    t.add_row("PnP", f"{pose.pnp_path}, {pose.n_inliers} inliers, RMSE {pose.rmse_px:.2f} px"
              + ("" if pose.spread_px is None else f", sample spread {pose.spread_px:.2f} px"))
    if pose.refine is not None:
        r = pose.refine
        t.add_row("edges", f"{'refined' if r['accepted'] else 'kept (the refinement did not hold)'}: silhouette on "
                           f"edges {r['edge_score_before']:.0%} -> {r['edge_score_after']:.0%}, {r['steps']} steps"
                           + (f", along the mask's outline (moved {r['mask_offset_px']:+d} px onto the edges)"
                              if r.get("mask") else "")
                           + (f"; of the diffusion's and the heatmaps' poses, the {r['hypothesis']}'s kept (on the "
                              f"mask's outline {r['hypothesis_scores']['diffusion']:.0%} / "
                              f"{r['hypothesis_scores']['heatmap']:.0%})" if "hypothesis" in r else ""))
    t.add_row("time (ms)", ", ".join(f"{k} {v:.1f}" for k, v in pose.timings_ms.items()))
    console.print(t)


@app.command()
def predict(
    image: Path = typer.Argument(..., help="RGB image (png/jpg)."),
    obj: Optional[str] = typer.Option(None, "--obj", help="Object: name (duck), id (9) or obj_000009."),
    bbox: Optional[str] = typer.Option(None, "--bbox", help="Box x,y,w,h in px (default: the detector's best box)."),
    K: Optional[str] = typer.Option(None, "--K", help="Intrinsics fx,fy,cx,cy in px."),
    camera: Optional[Path] = typer.Option(None, "--camera", help="BOP camera.json or scene_camera entry."),
    model: Optional[str] = typer.Option(None, "--model", help="Bundle folder (default: found by --obj)."),
    model_dir: Optional[Path] = typer.Option(None, "--model-dir", help="Extra folder of bundles."),
    out: Optional[Path] = typer.Option(None, "--out", help="Write the pose as JSON."),
    overlay: Optional[Path] = typer.Option(None, "--overlay", help="Write an overlay image."),
    seed: int = typer.Option(0, "--seed", help="Seed of the diffusion samples."),
    diffusion: Optional[bool] = typer.Option(None, "--diffusion/--no-diffusion",
                                             help="Reverse diffusion, or heatmap argmax only (paper Variant A). "
                                                  "Default: the bundle's default_mode."),
    steps: Optional[int] = typer.Option(None, "--steps", help="DDIM steps (default: bundle's)."),
    samples: Optional[int] = typer.Option(None, "--samples", help="Sample sets M (default: bundle's)."),
    device: str = typer.Option("cpu", "--device", help="cpu or cuda."),
    threads: int = typer.Option(2, "--threads", help="onnxruntime threads."),
    int8: bool = typer.Option(False, "--int8", help="Use the object's int8 bundle and, with no --bbox, the int8 detector "
                                                    "(faster; accuracy in `sixd models` and the manifests)."),
    translation: Optional[str] = typer.Option(None, "--translation",
                                              help="pnp, size_head or fused (default: the bundle's choice)."),
    views: Optional[int] = typer.Option(None, "--views", help="1, 3, 7 or 11 views of the box (it, scaled "
                                        "+-10 %, shifted +-5 %), keypoints and depth combined by the median; on the "
                                        "diffusion path their keypoints anchor one denoising (default: the bundle's)."),
    refine: Optional[bool] = typer.Option(None, "--refine/--no-refine",
                                          help="Move the pose onto the photo's edges with the bundle's meshes "
                                               "(default: the bundle's choice)."),
    mask: Optional[Path] = typer.Option(None, "--mask", help="The object's visible pixels (an image of the photo's "
                                        "size, above 0 on the object): the refinement takes its edges from the "
                                        "mask's outline, moved onto the photo's edges."),
):
    """6D pose of one known object in a photo, from its box (--bbox, else the installed detector's best
    box of the object) and the camera intrinsics."""
    run_guarded(_predict, image, obj, bbox, K, camera, model, model_dir, out, overlay, seed, diffusion, steps,
                samples, device, threads, int8, translation, views, refine, mask)


def default_accuracy(manifest, obj_name: str, split: str) -> float | None:
    """ADD(-S) % at 0.1 d of the bundle's default path (its default mode, refined when the bundle
    refines by default and the record has that figure: along the detections' masks where the record's
    command has them, `edges_masks`) for one object and split, or None."""
    rec = (manifest.accuracy.get(obj_name) or {}).get(split, {})
    for key in ("edges_masks", "edges"):
        if manifest.edges.get("refine") and manifest.default_mode in rec.get(key, {}):
            return rec[key][manifest.default_mode].get("add_s_01d")
    return rec.get(manifest.default_mode, {}).get("add_s_01d")


def accuracy_summary(manifest, obj_name: str) -> str:
    """ADD(-S) at 0.1 d of the bundle's default path for one object on the real and the synthetic
    split, from its manifest's accuracy record."""
    vals = [default_accuracy(manifest, obj_name, k) for k in ("real_lmo", "synthetic")]
    return " / ".join("-" if v is None else f"{v:.1f}" for v in vals) if any(v is not None for v in vals) else "-"


@app.command("models")
def models_cmd(model_dir: Optional[Path] = typer.Option(None, "--model-dir", help="Extra folder of bundles.")):
    """List the objects that have a model bundle (shipped, $SIXD_MODEL_DIR, --model-dir), one row per
    object, and the detector bundles found there."""
    from rich.markup import escape

    from sixd_infer.bundle import dir_index, list_bundles, list_detectors, model_dirs, read_detector_manifest, read_manifest

    def go():
        t = Table(title="model bundles")
        for c in ("object", "id", "config", "precision", "default mode", "translation", "ADD(-S) % real / synthetic",
                  "path"):
            t.add_column(c)
        rows = []
        for e in list_bundles(model_dir):
            m = read_manifest(e.path)
            for o in m.objects:
                rows.append((o.obj_id, e.precision, o.obj_name, m, e.path))
        seen = set()
        for oid, prec, name, m, path in sorted(rows, key=lambda r: (r[0], r[1])):
            if (oid, prec) in seen:
                continue
            seen.add((oid, prec))
            v = m.views if m.default_mode == "heatmap" else m.diffusion_views
            mode = m.default_mode + (f" ({v} views)" if v > 1 else "")
            t.add_row(escape(name), str(oid), escape(str(m.model_config.get("name", "?"))), prec, mode,
                      m.translation, accuracy_summary(m, name), escape(str(path)))
        console.print(t)
        dets = list_detectors(model_dir)
        if dets:
            td = Table(title="detector bundles (the first fp32 one finds the boxes; --int8: int8)")
            td.add_column("objects", min_width=16)
            for c in ("input px", "precision", "score threshold", "top-1 recall % at IoU 0.5 (real; verified)", "path"):
                td.add_column(c)
            for e in dets:
                m = read_detector_manifest(e.path)
                cells = []
                for split in ("real_lmo", "real_lmo_verified"):
                    rec = [(m.accuracy.get(o.obj_name) or {}).get(split, {}).get("recall_top1_iou50")
                           for o in m.objects]
                    rec = [r for r in rec if isinstance(r, (int, float))]
                    cells.append(f"{sum(rec) / len(rec):.1f}" if rec else "-")
                td.add_row(escape(", ".join(o.obj_name for o in m.objects)), f"{m.input_width}x{m.input_height}",
                           m.precision, f"{m.score_threshold:g}", "; ".join(cells), escape(str(e.path)))
            console.print(td)
        for d in model_dirs(model_dir):
            for note in dir_index(d)[1]:
                err_console.print(f"note: skipped {escape(note)}", highlight=False)
    run_guarded(go)


@app.command("configure")
def configure_cmd(
    bundle: Path = typer.Argument(..., help="Pose bundle folder."),
    views: Optional[int] = typer.Option(None, "--views", help="Heatmap path's test-time views: 1, 3, 7 or 11."),
    default_mode: Optional[str] = typer.Option(None, "--default-mode", help="diffusion or heatmap."),
    translation: Optional[str] = typer.Option(None, "--translation", help="pnp, size_head or fused."),
    accuracy: Optional[Path] = typer.Option(None, "--accuracy", help="JSON accuracy record (measure_accuracy.py)."),
    diffusion_views: Optional[int] = typer.Option(None, "--diffusion-views",
                                                  help="Diffusion path's views (median anchor and depth): 1, 3, 7 or 11."),
    steps: Optional[int] = typer.Option(None, "--steps", help="Diffusion path's DDIM steps."),
    edge_models: Optional[Path] = typer.Option(None, "--edge-models",
                                               help="BOP models folder (obj_XXXXXX.ply): add the edge refinement's "
                                                    "meshes, decimated, to the bundle."),
    edge_faces: int = typer.Option(3000, "--edge-faces", help="Faces per decimated mesh (with --edge-models)."),
    refine: Optional[bool] = typer.Option(None, "--refine/--no-refine",
                                          help="Whether the edge refinement runs by default."),
):
    """Change a bundle's runtime choices (views, default mode, translation, accuracy record, edge
    refinement) in its manifest, in place; the graphs are checked and kept."""
    from rich.markup import escape

    from sixd_infer.bundle import configure_bundle
    from sixd_infer.bop.inout import read_json

    def go():
        acc = read_json(accuracy, "--accuracy") if accuracy is not None else None
        edges = None
        if edge_models is not None:
            from sixd_export.edge_models import write_edge_models
            if not edge_models.is_dir():
                raise SixdError(f"--edge-models {edge_models}: not a folder; give the BOP models folder")
            edges = write_edge_models(bundle, edge_models, faces=edge_faces)
        m = configure_bundle(bundle, views=views, default_mode=default_mode, translation=translation, accuracy=acc,
                             diffusion_views=diffusion_views, steps=steps, refine=refine, edges=edges)
        e = m.edges
        console.print(f"{escape(str(bundle))}: default mode {m.default_mode}, translation {m.translation}, "
                      f"views {m.views} (diffusion {m.diffusion_views}), {m.diffusion['ddim_steps']} DDIM steps, "
                      + (f"edge refinement {'on' if e['refine'] else 'off'} ({len(e['models'])} meshes)" if e
                         else "no edge refinement"), highlight=False)
    run_guarded(go)


@app.command("upgrade")
def upgrade_cmd(bundles: list[Path] = typer.Argument(..., help="Bundle folders with a version-1 manifest.")):
    """Rewrite version-1 bundle manifests as version 2, in place (graphs kept; defaults written out)."""
    from rich.markup import escape

    from sixd_infer.bundle import upgrade_bundle

    def go():
        for b in bundles:
            upgrade_bundle(b)
            console.print(f"{escape(str(b))}: manifest version 2")
    run_guarded(go)
