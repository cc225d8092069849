"""Batch over a BOP test split with a detector's boxes, writing a BOP results CSV image by image.

The boxes come from a detections file, or (no file) from the project's detector, run on each image
inside the image's timed work, so that the BOP `time` column includes detection as BOP asks."""
from __future__ import annotations

import hashlib
import time
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from ..bundle import TRANSLATIONS, find_bundle, list_bundles, load_bundle
from ..errors import SixdError
from ..images import read_rgb
from ..objects import obj_name, resolve_obj
from ..verify import TOP_K, check_gate, verify_detections
from .detections import check_detections, load_detections, top_detections
from .inout import BopDataset, Estimate
from .results import ResultsWriter


@dataclass
class BatchSummary:
    n_images: int = 0                 # images processed in this run
    n_images_resumed: int = 0         # images already in the file (skipped)
    n_targets: int = 0                # targets (object, image) covered by this run's images
    n_estimates: int = 0              # rows written
    n_no_detection: int = 0           # targets without any detection of their object
    n_failed: int = 0                 # detections whose pose failed PnP's checks (or had a bad box)
    n_failed_written: int = 0         # of those, written anyway with a near-zero score (a best-effort pose)
    n_unreadable: int = 0             # images that could not be read (skipped, not marked done)
    n_wrong_size: int = 0             # images whose size differs from camera.json's (skipped, not marked done)
    messages: list[str] = field(default_factory=list)
    timings_ms: dict = field(default_factory=lambda: defaultdict(lambda: defaultdict(list)))  # obj -> stage -> [ms]
    detector_ms: list = field(default_factory=list)    # per image, when the project's detector gives the boxes
    complete: bool = False

    def timing_table(self) -> dict:
        """{obj_id: {stage: (median, p90)}} in ms."""
        return {o: {s: (float(np.median(v)), float(np.percentile(v, 90))) for s, v in st.items()}
                for o, st in self.timings_ms.items()}


def select_objects(objects: str | None, model_dir, precision: str | None = None) -> list[int]:
    """Object ids from a comma list of names/ids, or every object that has a bundle of that precision."""
    if objects:
        return [resolve_obj(o) for o in objects.split(",") if o.strip()]
    ids = sorted({o for b in list_bundles(model_dir, precision) for o in b.obj_ids})
    if not ids:
        raise SixdError("no model bundles found: pass --objects and --model-dir")
    return ids


def object_estimators(ids, model_dir=None, precision: str | None = None, threads: int = 2,
                      device: str = "cpu") -> dict:
    """{obj_id: PoseEstimator}, one estimator (one set of sessions) per bundle, shared by the
    objects it serves."""
    from ..estimator import PoseEstimator
    paths = {o: find_bundle(o, precision, model_dir) for o in ids}
    built = {p: PoseEstimator(load_bundle(p), threads=threads, device=device) for p in dict.fromkeys(paths.values())}
    return {o: built[p] for o, p in paths.items()}


def run_bop(dataset_root, detections_path, out_csv, *, targets_path=None, objects: str | None = None,
            model_dir=None, limit: int | None = None, resume: bool = False, vis_dir=None, diffusion: bool | None = None,
            steps: int | None = None, samples: int | None = None, seed: int = 0, threads: int = 2,
            device: str = "cpu", precision: str | None = None, translation: str | None = None,
            drop_failed: bool = False, views: int | None = None, verify: bool = True, verify_gate: float = 0.0,
            refine: bool | None = None, masks: bool = True, own_masks: bool = False, progress: Callable[[int, int, BatchSummary], None] | None = None) -> BatchSummary:
    """Run every target of a BOP split; returns a summary. Rows are flushed image by image.
    A detection whose pose fails PnP's checks still gets a row when it has an estimate (R, t in
    front of the camera), scored detection score x 1e-6, so it ranks below every checked pose:
    BOP counts a missing estimate as wrong (drop_failed: write no row for it). views: test-time
    views of the heatmap path (None: each bundle's). refine: the edge refinement (None: each bundle's);
    masks: the refinement uses the detections' masks where the file has them (False: the edges alone);
    own_masks: where a box has no mask, the pose network's mask head gives one (bundles that have it; off
    by default).
    detections_path None: the boxes come from the detector bundle found in the lookup dirs
    (bundle.find_detector), run per image, each object's best boxes verified by its pose bundle
    (sixd_infer.verify; verify False: the detector's scores alone; verify_gate g: only the objects
    whose second box scores >= g x their best, `verify.in_doubt`)."""
    from ..detector import Detector
    from ..estimator import check_inputs, check_options, has_estimate
    from ..overlay import draw_pose

    check_options(steps, samples, seed)    # once here: inside the loop a SixdError means a bad detection box
    check_gate(verify_gate)
    if translation is not None and translation not in TRANSLATIONS:
        raise SixdError(f"--translation {translation!r}: use one of {', '.join(TRANSLATIONS)}")
    ds = BopDataset(dataset_root)
    dets = load_detections(detections_path) if detections_path is not None else None   # bad input fails first
    ids = select_objects(objects, model_dir, precision)
    detector = Detector.from_bundle(None, model_dir, threads=threads, device=device, precision=precision) \
        if dets is None else None
    estimators = object_estimators(ids, model_dir, precision, threads, device)
    for e in estimators.values():          # bad --views fail here, before any row
        e.check_views(views, e.default_mode == "diffusion" if diffusion is None else diffusion)
        e.check_refine(refine)
    all_targets = ds.targets(targets_path)
    targets = [t for t in all_targets if t.obj_id in estimators]
    summary = BatchSummary()
    missing_imgs = {(t.scene_id, t.im_id) for t in targets if not ds.has_image(t.scene_id, t.im_id)}
    if missing_imgs:
        summary.messages.append(f"{len(missing_imgs)} target images are not on disk under {ds.root}; skipped")
    targets = [t for t in targets if (t.scene_id, t.im_id) not in missing_imgs]
    if not targets:
        raise SixdError(f"no targets of objects {ids} with images under {dataset_root}")
    if dets is not None:
        chk = check_detections(dets, targets, known_obj_ids=ds.models_info.keys(), source=str(detections_path))
        summary.messages += chk.messages()
    else:
        unseen = sorted({t.obj_id for t in targets} - set(detector.obj_ids))
        if unseen:
            summary.messages.append(f"the detector {detector.bundle.path} does not find objects "
                                    f"{', '.join(obj_name(o) for o in unseen)}: their targets have no detection")
    by_image: dict[tuple[int, int], list] = defaultdict(list)
    for t in targets:
        by_image[(t.scene_id, t.im_id)].append(t)
    images = sorted(by_image)
    if limit is not None:
        images = images[:max(0, int(limit))]
    if vis_dir:
        Path(vis_dir).mkdir(parents=True, exist_ok=True)
    bundles = sorted({str(e.bundle.path) for e in estimators.values()})
    source = {"detections_sha256": hashlib.sha256(Path(detections_path).read_bytes()).hexdigest()} if dets is not None \
        else {"detector": str(detector.bundle.path), "detector_sha256": detector.bundle.manifest.graph["sha256"],
              "verify": bool(verify), **({"verify_gate": float(verify_gate)} if verify and verify_gate > 0 else {})}
    settings = {**source, "objects": sorted(estimators), "bundles": bundles,
                "graphs_sha256": sorted({e.bundle.manifest.graphs["initializer"]["sha256"] for e in estimators.values()}),
                "diffusion": diffusion, "steps": steps, "samples": samples, "seed": seed,
                "precision": precision, "translation": translation, "views": views, "refine": refine,
                "bundle_refine": sorted({e.refine_default for e in estimators.values()}),
                "bundle_views": sorted({e.bundle.manifest.views for e in estimators.values()}), "drop_failed": bool(drop_failed),
                "targets": str(targets_path) if targets_path else None}
    size = ds.image_size                  # (width, height) of camera.json, read before any row is written
    use_masks = bool(masks) and dets is not None and any(d.mask is not None for v in dets.values() for d in v)
    if use_masks and size is not None:
        bad = next((d.mask for v in dets.values() for d in v
                    if d.mask is not None and (d.mask.width, d.mask.height) != size), None)
        if bad is not None:
            raise SixdError(f"{detections_path}: a detection's mask is {bad.width}x{bad.height} px but the images are "
                            f"{size[0]}x{size[1]} (camera.json): give that split's detections, or --no-masks")
    settings["masks"] = use_masks
    # where a box has no mask, the pose network's own mask head gives one (bundles that have it)
    settings["own_masks"] = bool(own_masks) and any(e.has_mask_head for e in estimators.values())
    writer = ResultsWriter(out_csv, resume=resume, settings=settings)
    if writer.repaired:
        summary.messages.append(f"resume: {writer.repaired}")
    try:
        todo = [k for k in images if k not in writer.done]
        summary.n_images_resumed = len(images) - len(todo)
        for n_done, (scene, im) in enumerate(todo):
            t_img = time.perf_counter()
            try:
                rgb = read_rgb(ds.image_path(scene, im))
            except SixdError as e:                       # an unreadable image: skipped, never the whole run
                summary.n_unreadable += 1
                summary.messages.append(f"skipped: {e}")
                continue
            if size is not None and (rgb.shape[1], rgb.shape[0]) != size:   # K would not fit its pixels
                summary.n_wrong_size += 1
                summary.messages.append(f"skipped: image {ds.image_path(scene, im)} is {rgb.shape[1]}x{rgb.shape[0]} "
                                        f"px but {ds.root / 'camera.json'} is for {size[0]}x{size[1]}")
                continue
            K = ds.K(scene, im)
            rows, vis, det_time = [], (cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR) if vis_dir else None), 0.0
            image_dets = dets
            if detector is not None:                     # timed with the image (t_img), not added again
                wanted = sorted({tg.obj_id for tg in by_image[(scene, im)]} & set(detector.obj_ids))
                n_max = max(tg.inst_count for tg in by_image[(scene, im)])
                t_det = time.perf_counter()
                found = detector.detect(rgb, obj_ids=wanted, max_per_obj=max(n_max, TOP_K if verify else 1)) \
                    if wanted else []
                if verify and found:
                    found = verify_detections(found, rgb, estimators, gate=verify_gate, K=K)
                summary.detector_ms.append((time.perf_counter() - t_det) * 1e3)
                image_dets = {(scene, im): found}
            jobs: dict[int, list] = defaultdict(list)          # id(estimator) -> [(obj_id, detection)]
            for tg in by_image[(scene, im)]:
                summary.n_targets += 1
                top = top_detections(image_dets, scene, im, tg.obj_id, tg.inst_count)
                if not top:
                    summary.n_no_detection += 1
                    continue
                est = estimators[tg.obj_id]
                if vis is not None:
                    spec = est.objects[tg.obj_id]
                    for g in ds.gt(scene, im, tg.obj_id):
                        vis = draw_pose(vis, g.R, g.t, K, spec.bbox_3d, 0.5 * spec.diameter, color=(255, 128, 0))
                for d in top:
                    if detector is None:                 # a file's detector time, spent elsewhere
                        det_time = max(det_time, d.time or 0.0)
                    try:
                        check_inputs(rgb, K, d.bbox)
                    except SixdError:
                        summary.n_failed += 1
                        continue
                    jobs[id(est)].append((tg.obj_id, d))
            for key, job in jobs.items():
                est = estimators[job[0][0]]
                # every detection of the image that this bundle serves, of any object, in one batch
                poses, tm = est.predict_batch(rgb, K, [d.bbox for _, d in job], [o for o, _ in job],
                                              diffusion=diffusion, steps=steps, samples=samples, seed=seed,
                                              translation=translation, views=views, refine=refine,
                                              masks=[d.mask.decode() if use_masks and d.mask is not None else None
                                                     for _, d in job], own_masks=bool(own_masks))
                for (oid, d), pose in zip(job, poses):
                    for s_, v in tm.items():
                        summary.timings_ms[oid][s_].append(v / len(job))
                    if not pose.success:
                        summary.n_failed += 1
                        if drop_failed or not has_estimate(pose):
                            continue
                        summary.n_failed_written += 1
                    rows.append(Estimate(scene, im, oid, float(d.score * max(pose.score, 1e-6)), pose.R, pose.t))
                    if vis is not None:
                        spec = est.objects[oid]
                        vis = draw_pose(vis, pose.R, pose.t, K, spec.bbox_3d, 0.5 * spec.diameter, color=(0, 255, 0),
                                        label=obj_name(oid))
            elapsed = time.perf_counter() - t_img + det_time
            writer.write_image(scene, im, rows, time=elapsed)
            summary.n_estimates += len(rows)
            summary.n_images += 1
            if vis is not None:
                cv2.imwrite(str(Path(vis_dir) / f"{scene:06d}_{im:06d}.png"), vis)
            if progress:
                progress(n_done + 1, len(todo), summary)
        summary.complete = True
    finally:
        if summary.complete and limit is None:
            writer.finish()
        else:
            writer.close()
    return summary
