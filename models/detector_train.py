"""Training of the CenterNet detector (models.detector) on `sixd synth` BOP scenes, with checkpoints
and resume.

Data: every image of the scenes under the data roots, with the boxes of the trained objects from
scene_gt_info.json (bbox_visib, the visible part, or bbox_obj clipped to the image) whose
visib_fract >= min_visib_fract; objects of other ids and less visible ones are background.
Augmentation: a random scale about the letterbox scale (log-uniform in scale_range) and a random
crop / placement of the scaled photo in the input (no flips: the objects are chiral), boxes
clipped to the input and dropped when less than min_box_fraction of them stays inside; then the
BOP-style photometric augmentation of the pose networks (models.datasets.photometric_augment).
Without augmentation the geometry is the runtime's letterbox (sixd_infer.detector.letterbox).
"""
from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Callable

import cv2
import numpy as np
import torch

from sixd_infer.detector import resize_into
from sixd_infer.errors import SixdError
from sixd_infer.objects import obj_name

from .datasets import ImageReader, photometric_augment, scene_dirs
from .config import native_bf16
from .detector import CenterNet, DetectorConfig, centernet_targets, detector_config_from_dict, detector_loss
from .train import (BN_CALIBRATION_BATCHES, _autocast, check_bundle_fits, _log, _lr, _optimise, _train_mode, batch_stream,
                    load_checkpoint, prepare_training, recalibrate_batchnorm, resumed_recipe, save_checkpoint,
                    to_device, train_device)

CHECKPOINT = "detector.pt"
Progress = Callable[[str, int, int, float], None]   # (stage, iteration, total, loss)


@dataclass(frozen=True)
class DetectorTrainConfig:
    """Optimisation and augmentation settings of the detector."""

    batch_size: int = 16
    iters: int = 8000
    lr: float = 5e-4
    weight_decay: float = 1e-4
    checkpoint_every: int = 250
    log_every: int = 25
    min_visib_fract: float = 0.1
    box: str = "visib"                  # "visib": bbox_visib (visible part); "obj": bbox_obj clipped to the image
    scale_range: tuple = (0.6, 1.6)     # random scale about the letterbox scale (log-uniform)
    min_box_fraction: float = 0.4       # a box cut by the crop is kept when this much of it stays inside
    max_objects: int = 32
    size_weight: float = 0.1
    offset_weight: float = 1.0
    seed: int = 0
    threads: int = 2
    bf16: bool = field(default_factory=native_bf16)   # autocast bf16 where native (models.config)
    freeze_blocks: int = 3              # the trunk's stem + the first n blocks stay frozen (ImageNet)
    device: str = "cpu"                 # "cpu" or "cuda" (models.config.TrainConfig)
    workers: int = 1                    # batch-drawing processes (models.config.TrainConfig)


@dataclass
class ImageBoxes:
    """One training photo: its path, boxes (K,4) [x, y, w, h] px, labels (K,) object indices."""

    image: Path
    boxes: np.ndarray
    labels: np.ndarray


def load_image_boxes(roots, obj_ids: list[int], min_visib: float = 0.1, box: str = "visib") -> list[ImageBoxes]:
    """Every image under the roots' BOP scenes with the boxes of obj_ids (label = index in obj_ids)
    whose visib_fract >= min_visib; images without such a box are kept as negatives."""
    if box not in ("visib", "obj"):
        raise SixdError(f"box {box!r}: use visib or obj")
    index = {int(o): i for i, o in enumerate(obj_ids)}
    out = []
    for root in roots:
        for sd in scene_dirs(Path(root)):
            info_path = sd / "scene_gt_info.json"
            if not info_path.is_file():
                raise SixdError(f"{sd} has no scene_gt_info.json (boxes): generate the data with `sixd synth`")
            gt = json.loads((sd / "scene_gt.json").read_text())
            info = json.loads(info_path.read_text())
            for im, anns in gt.items():
                img = sd / "rgb" / f"{int(im):06d}.png"
                if not img.exists():
                    img = img.with_suffix(".jpg")
                boxes, labels = [], []
                for a, inf in zip(anns, info.get(im, [])):
                    b = inf["bbox_visib"] if box == "visib" else inf["bbox_obj"]
                    if a["obj_id"] in index and inf["visib_fract"] >= min_visib and b[2] > 1 and b[3] > 1:
                        boxes.append(b)
                        labels.append(index[a["obj_id"]])
                out.append(ImageBoxes(img, np.array(boxes, np.float64).reshape(-1, 4), np.array(labels, np.int64)))
    counts = np.bincount(np.concatenate([i.labels for i in out] or [np.zeros(0, np.int64)]), minlength=len(index))
    missing = [o for o, i in index.items() if counts[i] == 0]
    if missing:
        raise SixdError(f"no training boxes of object(s) {missing} under {list(map(str, roots))}: "
                        "generate data with `sixd synth` first")
    return out


def clip_boxes(boxes: np.ndarray, width: int, height: int, min_fraction: float) -> tuple[np.ndarray, np.ndarray]:
    """(K,4) [x, y, w, h] px -> (boxes clipped to the width x height input, kept (K,) bool): a box
    is kept when at least min_fraction of its area and 2 px of each side stay inside."""
    b = np.asarray(boxes, np.float64).reshape(-1, 4)
    x0, y0 = np.clip(b[:, 0], 0, width), np.clip(b[:, 1], 0, height)
    x1, y1 = np.clip(b[:, 0] + b[:, 2], 0, width), np.clip(b[:, 1] + b[:, 3], 0, height)
    cb = np.stack([x0, y0, x1 - x0, y1 - y0], 1)
    area = b[:, 2] * b[:, 3]
    keep = (cb[:, 2] >= 2) & (cb[:, 3] >= 2) & (cb[:, 2] * cb[:, 3] >= min_fraction * np.maximum(area, 1e-9))
    return cb, keep


def augment_square(x: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """photometric_augment (written for square ROIs) on an (H,W,3) image: reflect-padded to a
    square, augmented, cut back."""
    h, w = x.shape[:2]
    s = max(h, w)
    sq = cv2.copyMakeBorder(x, 0, s - h, 0, s - w, cv2.BORDER_REFLECT_101) if s != min(h, w) else x
    return np.ascontiguousarray(photometric_augment(sq, rng)[:h, :w])


class DetectionSampler:
    """Random training batches: image (B,3,H,W) float32 in [0,1], and the CenterNet targets
    heatmap (B,O,h,w), ind (B,M), size (B,M,2), offset (B,M,2), mask (B,M)."""

    def __init__(self, images: list[ImageBoxes], cfg: DetectorConfig, tcfg: DetectorTrainConfig,
                 cache_images: bool = False):
        self.images, self.cfg, self.tcfg = images, cfg, tcfg
        self.image = ImageReader(cache_images)

    def view(self, it: ImageBoxes, rng: np.random.Generator, augment: bool = True):
        """One photo in the input: ((H,W,3) uint8, boxes (K,4) input px, labels (K,))."""
        cfg, tc = self.cfg, self.tcfg
        img = self.image(it.image)
        h, w = img.shape[:2]
        base = min(cfg.input_width / w, cfg.input_height / h)
        ox = oy = 0
        scale = base
        if augment:
            lo, hi = np.log(tc.scale_range[0]), np.log(tc.scale_range[1])
            scale = base * float(np.exp(rng.uniform(lo, hi)))
            nw, nh = int(round(w * scale)), int(round(h * scale))
            # a crop of a larger image, or a smaller one placed anywhere inside the input
            ox = int(rng.integers(0, nw - cfg.input_width + 1)) if nw >= cfg.input_width \
                else -int(rng.integers(0, cfg.input_width - nw + 1))
            oy = int(rng.integers(0, nh - cfg.input_height + 1)) if nh >= cfg.input_height \
                else -int(rng.integers(0, cfg.input_height - nh + 1))
        x, sx, sy = resize_into(img, scale, cfg.input_width, cfg.input_height, ox, oy)
        boxes = it.boxes * [sx, sy, sx, sy] - [ox, oy, 0, 0]
        boxes, keep = clip_boxes(boxes, cfg.input_width, cfg.input_height, tc.min_box_fraction if augment else 0.0)
        if augment:
            x = augment_square(x, rng)
        return x, boxes[keep], it.labels[keep]

    def sample(self, batch: int, rng: np.random.Generator, augment: bool = True) -> dict:
        cfg = self.cfg
        imgs = np.empty((batch, cfg.input_height, cfg.input_width, 3), np.uint8)
        targets = []
        for b, i in enumerate(rng.integers(0, len(self.images), batch)):
            imgs[b], boxes, labels = self.view(self.images[i], rng, augment)
            targets.append(centernet_targets(boxes, labels, cfg, self.tcfg.max_objects))
        out = {k: np.stack([t[k] for t in targets]) for k in targets[0]}
        out["image"] = np.ascontiguousarray(imgs.transpose(0, 3, 1, 2), dtype=np.float32) / 255.0
        return out


def check_resumable_detector(ck: dict, ids: list[int], cfg: DetectorConfig, path: Path) -> None:
    """Refuse to continue a detector checkpoint made for other objects (BOP ids, in order) or another config."""
    if [int(o) for o in ck.get("obj_ids", [])] != ids:
        raise SixdError(f"{path} was trained for objects {ck.get('obj_ids')}, not {ids}: "
                        "give the same --obj list in the same order, or another --out")
    theirs, ours = detector_config_from_dict(ck["model_cfg"]), replace(cfg, n_objects=len(ids))
    if theirs != ours:
        diff = [k for k, v in asdict(ours).items() if asdict(theirs).get(k) != v]
        raise SixdError(f"{path} was trained with detector config {theirs.name!r}, which differs from {ours.name!r} "
                        f"in {', '.join(diff)}: give the run's own --config, or another --out")


def detector_from_checkpoint(ck: dict) -> tuple[DetectorConfig, CenterNet]:
    """(cfg, network in eval mode) of a detector checkpoint."""
    cfg = detector_config_from_dict(ck["model_cfg"])
    net = CenterNet(cfg)
    net.load_state_dict(ck["detector"])
    return cfg, net.eval()


def _from_bundle(net, path: Path, ids: list[int], cfg: DetectorConfig) -> dict:
    """Load a detector bundle's weights (its graph mapped back to torch) into net; the same objects
    in the same order and the same config required. -> the recipe of what it came from."""
    from sixd_export.onnx_import import import_detector_bundle
    theirs, src, manifest = import_detector_bundle(path)
    check_bundle_fits(f"detector bundle {path}", "detects", [o.obj_id for o in manifest.objects],
                      replace(theirs, n_objects=cfg.n_objects), ids, cfg)
    net.load_state_dict(src.state_dict())
    return {**(manifest.recipe or {}), "bundle": str(path), "imported_from": "onnx graph"}


def train_detector(run_dir: Path, data_roots, obj_ids, cfg: DetectorConfig, tcfg: DetectorTrainConfig,
                   progress: Progress | None = None, recipe: dict | None = None, init_from: Path | None = None) -> Path:
    """Train the detector for the BOP ids obj_ids (heatmap channel = index in the list); writes
    run_dir/detector.pt every checkpoint_every iterations and at the end, and continues from it
    when it is there (same objects and config, else a SixdError). init_from: a detector bundle
    folder whose weights start a new run (instead of the ImageNet backbone)."""
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(tcfg.threads)
    torch.manual_seed(tcfg.seed)
    ids = [int(o) for o in obj_ids]
    cfg = replace(cfg, n_objects=len(ids))
    ck_path = run_dir / CHECKPOINT
    ck = load_checkpoint(ck_path) if ck_path.exists() else None
    if ck is not None:
        check_resumable_detector(ck, ids, cfg, ck_path)
    net = CenterNet(cfg)
    recipe = dict(recipe or {})
    if ck is None and init_from is not None:
        recipe["init_from_recipe"] = _from_bundle(net, Path(init_from), ids, cfg)
        if "pretrained" in recipe["init_from_recipe"]:      # the lineage's ImageNet weights, not loaded again
            recipe["pretrained"] = recipe["init_from_recipe"]["pretrained"]
    elif ck is None:
        net.load_pretrained()
        recipe["pretrained"] = f"{cfg.backbone} ImageNet ({cfg.backbone.replace('_', '-')}-pytorch-model)"
    it0, wall0 = (ck["iteration"], ck.get("wall_s", 0.0)) if ck is not None else (0, 0.0)
    images = load_image_boxes(data_roots, ids, tcfg.min_visib_fract, tcfg.box)
    n_boxes = np.bincount(np.concatenate([i.labels for i in images]), minlength=len(ids)).tolist()
    sampler = DetectionSampler(images, cfg, tcfg)
    rng = np.random.default_rng([tcfg.seed, 3, it0])
    dev = train_device(tcfg.device)
    calib = ([sampler.sample(tcfg.batch_size, rng)["image"] for _ in range(BN_CALIBRATION_BATCHES)]
             if ck is None and init_from is not None else [])
    batches = batch_stream(sampler, tcfg, rng, 3, it0)
    try:
        net, frozen, opt = prepare_training(net, tcfg, recipe)
        if ck is not None:
            net.load_state_dict(ck["detector"])
            opt.load_state_dict(ck["opt"])
            recipe = resumed_recipe(ck, recipe, tcfg.iters)
        if calib:
            recalibrate_batchnorm(net, [(torch.from_numpy(x).to(dev),) for x in calib])
        _train_mode(net, frozen)
        t0, total = time.time(), tcfg.iters
        for it in range(it0, total):
            for g in opt.param_groups:
                g["lr"] = _lr(tcfg.lr, it, total)
            b = to_device(next(batches), dev)
            x = b["image"].contiguous(memory_format=torch.channels_last)
            with _autocast(tcfg):
                out = net(x)
            loss, parts = detector_loss(out, b, tcfg.size_weight, tcfg.offset_weight)
            _optimise(opt, loss)
            wall = wall0 + time.time() - t0
            if progress:
                progress("detector", it + 1, total, loss.item())
            if (it + 1) % tcfg.log_every == 0:
                _log(run_dir, {"stage": "detector", "iter": it + 1, "loss": loss.item(), **parts,
                               "lr": opt.param_groups[0]["lr"], "wall_s": wall})
            if (it + 1) % tcfg.checkpoint_every == 0 or it + 1 == total:
                save_checkpoint(ck_path, detector=net.state_dict(), opt=opt.state_dict(), iteration=it + 1,
                                model_cfg=asdict(cfg), train_cfg=asdict(tcfg), obj_ids=ids,
                                obj_names=[obj_name(o) for o in ids], recipe=recipe, wall_s=wall,
                                n_images=len(images), n_boxes=n_boxes)
    finally:
        batches.close()
    return ck_path
