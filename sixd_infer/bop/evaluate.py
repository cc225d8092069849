"""Evaluation of a BOP results file with the paper's metrics: ADD(-S) recall at 0.1 d and the
PoseCNN AUC of ADD-S and of ADD(-S), per object and averaged over objects.

Protocol (bop_toolkit ``eval_calc_errors`` / ``pose_matching.match_poses``):

- Targets come from a BOP'19 targets file. A target (scene, im, obj, inst_count) is evaluated
  only when its image is on disk and has ground truth; the others are skipped and reported in
  ``meta`` (the shared LM-O subset holds 100 of the 200 test images).
- For each target the ``inst_count`` highest-scoring estimates of the object in the image are
  kept. They are matched greedily in decreasing score, each to the not yet matched GT instance of
  the object with the lowest error; for the recall a match needs error < 0.1 * diameter
  (strict), as bop_toolkit. For the AUCs the matched error (no threshold) of each of the
  ``inst_count`` instances is used; unmatched instances (missing estimates) count as failures.
- ADD(-S) is ADD-S for objects with symmetries (discrete or continuous) in models_info.json,
  ADD otherwise. Model points are the model file's vertices (all by default, as bop_toolkit
  uses the model's vertices; ``max_points`` subsamples them evenly in file order for speed).
- Percentages (0-100) throughout: recalls and AUCs; means are over objects.
"""
from __future__ import annotations

from pathlib import Path
from typing import Callable, Iterable, Sequence

import numpy as np

from .. import metrics
from ..errors import SixdError
from ..objects import obj_name, resolve_objs
from .inout import BopDataset, Estimate, Target
from .results import read_results


def match_errors(errors: np.ndarray, n_inst: int, threshold: float = np.inf) -> np.ndarray:
    """Greedy matching of estimates (rows, in decreasing score) to GT instances (columns).

    errors (n_est, n_gt) in mm. Only the first ``n_inst`` estimates take part (bop_toolkit keeps
    the inst_count best). Each in turn takes the unmatched GT with the lowest error, if that
    error is < threshold. Returns the matched errors, one per target instance (n_inst,), inf for
    instances no estimate matched.
    """
    errors = np.asarray(errors, np.float64)
    if errors.ndim != 2:
        raise ValueError(f"errors must be (n_est, n_gt), got shape {errors.shape}")
    out = np.full(n_inst, np.inf)
    used = np.zeros(errors.shape[1], bool)
    k = 0
    for row in errors[:n_inst]:
        cand = np.where(used | ~(row < threshold), np.inf, row)
        if cand.size == 0 or not np.isfinite(cand.min()):
            continue
        j = int(np.argmin(cand))
        used[j] = True
        out[k] = row[j]
        k += 1
    return out


def _as_estimates(results) -> tuple[list[Estimate], str]:
    if isinstance(results, (str, Path)):
        return read_results(results), str(results)
    return list(results), "<estimates>"


def evaluate(results: str | Path | Sequence[Estimate], dataset_root: str | Path,
             targets: str | Path | Sequence[Target] | None = None,
             objects: str | Iterable[str | int] | None = None,
             max_points: int | None = None,
             progress: Callable[[int, int], None] | None = None) -> dict:
    """Evaluate estimates (a results CSV path or Estimates) on a BOP dataset root.

    targets: a targets file or Targets (default: the root's test_targets_bop19.json).
    objects: names / ids to restrict to (``"duck,glue"`` or a list); default all in the targets.
    progress(done, total) is called after each target.
    Returns ``{"objects": {"9": {"name", "metric", "diameter", "n_targets", "n_correct",
    "n_missing", "add_s_01d", "auc_adds", "auc_add_s", "rot_lt30", "rot_err_median_deg"}},
    "mean": {"add_s_01d", "auc_adds", "auc_add_s", "rot_lt30", "n_objects", "n_targets"},
    "meta": {...counts and notes...}}``, in percent. rot_lt30: targets whose top estimate's
    rotation error (metrics.re_sym, up to the discrete symmetries) is under 30 deg; a missing
    estimate counts as a miss; rot_err_median_deg: the median of those errors (None: over half missing).
    """
    ds = BopDataset(dataset_root)
    info = ds.models_info
    ests, source = _as_estimates(results)
    if targets is None or isinstance(targets, (str, Path)):
        target_list = ds.targets(targets)
        targets_src = str(targets if targets is not None else ds.default_targets_path)
    else:
        target_list, targets_src = list(targets), "<targets>"
    wanted = resolve_objs(objects, known_ids=info)
    seen: set = set()
    for t in target_list:
        key = (t.scene_id, t.im_id, t.obj_id)
        if key in seen:
            raise SixdError(f"{targets_src}: target scene {key[0]} image {key[1]} object "
                            f"{key[2]} is listed twice")
        seen.add(key)

    notes: list[str] = []
    unknown_t = sorted({t.obj_id for t in target_list if t.obj_id not in info})
    if unknown_t:
        raise SixdError(f"{targets_src}: objects {unknown_t} are not in "
                        f"{ds.models_dir / 'models_info.json'}")
    if wanted is not None:
        target_list = [t for t in target_list if t.obj_id in wanted]
        missing_obj = [o for o in wanted if all(t.obj_id != o for t in target_list)]
        if missing_obj:
            notes.append("no targets for " + ", ".join(obj_name(o) for o in missing_obj))
    n_listed = len(target_list)
    no_image = [t for t in target_list if not ds.has_image(t.scene_id, t.im_id)]
    kept = [t for t in target_list if ds.has_image(t.scene_id, t.im_id)]
    no_gt = [t for t in kept if not ds.has_gt(t.scene_id, t.im_id)]
    kept = [t for t in kept if ds.has_gt(t.scene_id, t.im_id)]
    if no_image:
        n_im = len({(t.scene_id, t.im_id) for t in no_image})
        notes.append(f"skipped {len(no_image)} targets in {n_im} images not present under "
                     f"{ds.root / ds.split}")
    if no_gt:
        n_im = len({(t.scene_id, t.im_id) for t in no_gt})
        notes.append(f"skipped {len(no_gt)} targets in {n_im} images without ground truth")
    if not kept:
        raise SixdError(f"no target of {targets_src} can be evaluated: "
                        f"{len(no_image)} without image, {len(no_gt)} without ground truth")

    # estimates whose R is not a rotation (scaled, reflected, zero, NaN) are rejected, as BOP's
    # checks do: they would otherwise score under ADD-S, whose definition assumes a rigid motion
    bad_R = [e for e in ests if not metrics.is_rotation(e.R)]
    if bad_R:
        notes.append(f"rejected {len(bad_R)} estimates whose R is not a rotation (R^T R != I or det R != 1): "
                     "they count as missing")
        ests = [e for e in ests if metrics.is_rotation(e.R)]
    # estimates of each (scene, im, obj), best score first (stable: file order among ties)
    by_key: dict[tuple[int, int, int], list[Estimate]] = {}
    for e in ests:
        by_key.setdefault((e.scene_id, e.im_id, e.obj_id), []).append(e)
    for v in by_key.values():
        v.sort(key=lambda e: -e.score)
    unknown_e = sorted({k[2] for k in by_key if k[2] not in info})
    if unknown_e:
        notes.append(f"ignored estimates of objects not in models_info.json: {unknown_e}")
    target_keys = {(t.scene_id, t.im_id, t.obj_id) for t in kept}
    n_used = sum(min(len(by_key.get((t.scene_id, t.im_id, t.obj_id), [])), t.inst_count)
                 for t in kept)
    kept_images = {(t.scene_id, t.im_id) for t in kept}
    off_image = [k for k in by_key if k not in target_keys and k[:2] not in kept_images]
    off_obj = [k for k in by_key if k not in target_keys and k[:2] in kept_images]
    if off_image:
        notes.append(f"ignored {sum(len(by_key[k]) for k in off_image)} estimates in "
                     f"{len({k[:2] for k in off_image})} images without an evaluated target")
    if off_obj:
        notes.append(f"ignored {sum(len(by_key[k]) for k in off_obj)} estimates of objects "
                     "that are not a target in their image")
    n_extra = sum(len(by_key[k]) for k in target_keys if k in by_key) - n_used
    if n_extra:
        notes.append(f"ignored {n_extra} lower-scoring estimates beyond a target's inst_count")
    if ests and n_used == 0:
        notes.append("no estimate matches any evaluated target: wrong dataset or results file?")

    # per-target errors
    per_obj: dict[int, dict[str, list]] = {}
    trees: dict[int, object] = {}
    n_short_gt = 0
    for n_done, t in enumerate(kept, start=1):
        oi = info[t.obj_id]
        pts = ds.model_points(t.obj_id, max_points)
        if t.obj_id not in trees:
            trees[t.obj_id] = metrics.build_tree(pts)
        gts = ds.gt(t.scene_id, t.im_id, t.obj_id)
        if len(gts) < t.inst_count:
            n_short_gt += 1
        top = by_key.get((t.scene_id, t.im_id, t.obj_id), [])[: t.inst_count]
        e_used = np.full((len(top), len(gts)), np.inf)
        e_adds = np.full((len(top), len(gts)), np.inf)
        for i, e in enumerate(top):
            for j, g in enumerate(gts):
                e_adds[i, j] = metrics.adi(e.R, e.t, g.R, g.t, pts, trees[t.obj_id])
                e_used[i, j] = e_adds[i, j] if oi.symmetric else metrics.add(e.R, e.t, g.R, g.t, pts)
        acc = per_obj.setdefault(t.obj_id, {"used": [], "adds": [], "correct": [], "missing": [], "rot": []})
        rot = [min(metrics.re_sym(e.R, g.R, oi.symmetries_discrete) for g in gts) if gts else np.inf for e in top]
        acc["rot"].extend(rot + [np.inf] * (t.inst_count - len(rot)))
        acc["used"].extend(match_errors(e_used, t.inst_count))
        acc["adds"].extend(match_errors(e_adds, t.inst_count))
        acc["correct"].append(int(np.isfinite(
            match_errors(e_used, t.inst_count, 0.1 * oi.diameter)).sum()))
        acc["missing"].append(t.inst_count - len(top))
        if progress is not None:
            progress(n_done, len(kept))
    if n_short_gt:
        notes.append(f"{n_short_gt} targets have fewer GT instances than inst_count")

    objects_out: dict[str, dict] = {}
    for obj_id in sorted(per_obj):
        acc, oi = per_obj[obj_id], info[obj_id]
        n = len(acc["used"])
        objects_out[str(obj_id)] = {
            "name": obj_name(obj_id),
            "metric": "ADD-S" if oi.symmetric else "ADD",
            "diameter": oi.diameter,
            "n_targets": n,
            "n_correct": int(sum(acc["correct"])),
            "n_missing": int(sum(acc["missing"])),
            "add_s_01d": 100.0 * sum(acc["correct"]) / n,
            "auc_adds": 100.0 * metrics.auc(acc["adds"]),
            "auc_add_s": 100.0 * metrics.auc(acc["used"]),
            "rot_lt30": 100.0 * float(np.mean(np.array(acc["rot"]) < 30.0)),
            "rot_err_median_deg": float(np.median(acc["rot"])) if np.isfinite(np.median(acc["rot"])) else None,
        }
    keys = ("add_s_01d", "auc_adds", "auc_add_s", "rot_lt30")
    mean = {k: float(np.mean([o[k] for o in objects_out.values()])) for k in keys}
    mean["n_objects"] = len(objects_out)
    mean["n_targets"] = int(sum(o["n_targets"] for o in objects_out.values()))
    meta = {
        "results": source,
        "dataset": str(ds.root),
        "targets": targets_src,
        "n_targets_listed": int(sum(t.inst_count for t in target_list)),
        "n_target_entries_listed": n_listed,
        "n_targets_evaluated": mean["n_targets"],
        "n_images_evaluated": len({(t.scene_id, t.im_id) for t in kept}),
        "skipped_no_image": len(no_image),
        "skipped_no_gt": len(no_gt),
        "n_estimates": len(ests),
        "n_estimates_used": int(n_used),
        "n_estimates_not_rotation": len(bad_R),
        "model_points": {str(o): int(len(ds.model_points(o, max_points))) for o in sorted(per_obj)},
        "max_points": max_points,
        "notes": notes,
    }
    return {"objects": objects_out, "mean": mean, "meta": meta}
