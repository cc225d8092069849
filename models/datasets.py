"""Training ROIs from BOP-format scenes: dynamic zoom-in crops, projected keypoints, heatmap targets."""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from sixd_infer.bop.inout import read_json
from sixd_infer.errors import SixdError
from sixd_infer.images import read_rgb
from sixd_infer.objects import obj_name
from sixd_infer.pnp import project
from sixd_infer.roi import Roi, roi_from_bbox

from .config import ModelConfig, TrainConfig


@dataclass
class Instance:
    image: Path
    K: np.ndarray        # (3,3)
    R: np.ndarray        # (3,3) model -> camera
    t: np.ndarray        # (3,) mm
    bbox: np.ndarray     # (4,) visible-part box [x, y, w, h] px
    obj: int = 0         # index into the network's object list
    mask: Path | None = None   # its visible mask (BOP mask_visib PNG), where the scene has one


def scene_dirs(root: Path) -> list[Path]:
    """Every folder under root that holds a scene_gt.json (a BOP scene)."""
    return sorted(p.parent for p in Path(root).rglob("scene_gt.json"))


def canonical_pose(R: np.ndarray, t: np.ndarray, symmetries) -> tuple[np.ndarray, np.ndarray]:
    """Among the poses equivalent under the discrete symmetries (BOP models_info 4x4 row-major
    lists, t in mm), the one whose rotation is closest to the identity (max trace of R S_R), so that
    a symmetric object's keypoint labels are a function of its appearance (as in GDR-Net)."""
    best, bt = R, t
    for s in symmetries:
        S = np.asarray(s, float).reshape(4, 4)
        Rs = R @ S[:3, :3]
        if np.trace(Rs) > np.trace(best) + 1e-9:
            best, bt = Rs, R @ S[:3, 3] + t
    return best, bt


def load_instances(roots, obj_ids, min_visib: float = 0.3, symmetries: dict | None = None) -> list[Instance]:
    """All annotated instances of the BOP ids obj_ids (an int or a list; Instance.obj is the index
    in that list) with visib_fract >= min_visib under the given roots. symmetries: {obj_id: BOP
    symmetries_discrete}; those objects' poses are replaced by their canonical_pose."""
    ids = [int(obj_ids)] if np.isscalar(obj_ids) else [int(o) for o in obj_ids]
    index = {o: i for i, o in enumerate(ids)}
    out = []
    for root in roots:
        for sd in scene_dirs(Path(root)):
            gt = json.loads((sd / "scene_gt.json").read_text())
            info = json.loads((sd / "scene_gt_info.json").read_text())
            cam = json.loads((sd / "scene_camera.json").read_text())
            for im, anns in gt.items():
                img = sd / "rgb" / f"{int(im):06d}.png"
                if not img.exists():
                    img = img.with_suffix(".jpg")
                K = np.array(cam[im]["cam_K"], dtype=np.float64).reshape(3, 3)
                for j, (a, inf) in enumerate(zip(anns, info[im])):
                    if a["obj_id"] not in index or inf["visib_fract"] < min_visib or inf["bbox_visib"][2] <= 1:
                        continue
                    R, t = np.array(a["cam_R_m2c"], float).reshape(3, 3), np.array(a["cam_t_m2c"], float)
                    if symmetries and symmetries.get(a["obj_id"]):
                        R, t = canonical_pose(R, t, symmetries[a["obj_id"]])
                    mask = sd / "mask_visib" / f"{int(im):06d}_{j:06d}.png"
                    out.append(Instance(img, K, R, t, np.array(inf["bbox_visib"], float), index[a["obj_id"]],
                                        mask if mask.is_file() else None))
    missing = sorted(set(ids) - {ids[i.obj] for i in out})
    if missing:
        raise SixdError(f"no training instances of object(s) {missing} under {list(map(str, roots))}: "
                        "generate data with `sixd synth` first")
    return out


def dynamic_zoom_in(bbox_xywh, size: int, rng: np.random.Generator, pad_ratio: float = 1.5,
                    scale: float = 0.25, shift: float = 0.25) -> Roi:
    """Training-time dynamic zoom-in (Li et al., CDPN, ICCV 2019): random shift and scale of the box.

    Centre moves by up to +-shift * (w, h); the side is multiplied by a factor in [1-scale, 1+scale].
    """
    x, y, w, h = (float(v) for v in bbox_xywh)
    base = roi_from_bbox(bbox_xywh, size, pad_ratio)
    dx, dy = rng.uniform(-shift, shift, 2) * np.array([w, h])
    f = rng.uniform(1 - scale, 1 + scale)
    return Roi(cx=base.cx + dx, cy=base.cy + dy, side=base.side * f, size=int(size))


def gaussian_heatmaps(kp_norm: np.ndarray, h: int, sigma: float) -> np.ndarray:
    """(N,2) normalised ROI coords -> (N,h,h) Gaussian targets with peak 1, sigma in cells."""
    c = (kp_norm + 1.0) / 2.0 * h - 0.5                     # cell coordinates
    g = np.arange(h, dtype=np.float32)
    gx = np.exp(-((g[None, :] - c[:, :1]) ** 2) / (2 * sigma ** 2))
    gy = np.exp(-((g[None, :] - c[:, 1:]) ** 2) / (2 * sigma ** 2))
    return (gy[:, :, None] * gx[:, None, :]).astype(np.float32)


def color_jitter(roi: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Random brightness, contrast, per-channel gain and saturation on a (R,R,3) uint8 ROI."""
    x = roi.astype(np.float32)
    gray = x.mean(axis=2, keepdims=True)
    x = gray + (x - gray) * rng.uniform(0.6, 1.4)
    x = (x - x.mean()) * rng.uniform(0.7, 1.3) + x.mean() + rng.uniform(-30, 30)
    x = x * rng.uniform(0.85, 1.15, size=3)
    return np.clip(x, 0, 255).astype(np.uint8)


def _motion_blur(x: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    n = int(rng.integers(3, 8))
    k = np.zeros((n, n), np.float32)
    k[n // 2] = 1.0 / n
    M = cv2.getRotationMatrix2D(((n - 1) / 2, (n - 1) / 2), float(rng.uniform(0, 180)), 1.0)
    k = cv2.warpAffine(k, M, (n, n))
    return cv2.filter2D(x, -1, k / max(k.sum(), 1e-6))


def _dropout(x: np.ndarray, rng: np.random.Generator, cutouts: list | None = None) -> np.ndarray:
    """Coarse dropout: 1-3 rectangles of 10-35 % of the side, random colour or noise (each
    (x0, y0, w, h) ROI px appended to cutouts when given)."""
    R = x.shape[0]
    x = x.copy()
    for _ in range(int(rng.integers(1, 4))):
        w, h = (rng.uniform(0.1, 0.35, 2) * R).astype(int) + 1
        x0, y0 = int(rng.integers(0, R - w + 1)), int(rng.integers(0, R - h + 1))
        if cutouts is not None:
            cutouts.append((x0, y0, w, h))
        x[y0:y0 + h, x0:x0 + w] = (rng.integers(0, 256, (h, w, 3)) if rng.random() < 0.5
                                   else rng.integers(0, 256, 3)).astype(np.uint8)
    return x


def photometric_augment(roi: np.ndarray, rng: np.random.Generator, cutouts: list | None = None) -> np.ndarray:
    """Photometric augmentation of a (R,R,3) uint8 RGB ROI, as the BOP winners (CosyPose, GDRNPP)
    apply it with p = 0.8: colour jitter, gamma, blur (Gaussian / motion / down-up sampling),
    sharpening, sensor noise, JPEG artefacts, grayscale, invert and coarse dropout (its rectangles,
    (x0, y0, w, h) ROI px, appended to cutouts when given: they hide the object)."""
    if rng.random() > 0.8:
        return roi
    x = color_jitter(roi, rng)
    if rng.random() < 0.3:
        lut = (255.0 * (np.arange(256) / 255.0) ** rng.uniform(0.6, 1.6)).astype(np.uint8)
        x = cv2.LUT(x, lut)
    r = rng.random()
    if r < 0.25:
        x = cv2.GaussianBlur(x, (0, 0), float(rng.uniform(0.4, 1.6)))
    elif r < 0.4:
        x = _motion_blur(x, rng)
    elif r < 0.55:
        R = x.shape[0]
        s = int(R * rng.uniform(0.35, 0.8))
        x = cv2.resize(cv2.resize(x, (s, s), interpolation=cv2.INTER_AREA), (R, R), interpolation=cv2.INTER_LINEAR)
    elif r < 0.7:
        blur = cv2.GaussianBlur(x, (0, 0), 1.0)
        x = cv2.addWeighted(x, 1.0 + rng.uniform(0.3, 1.0), blur, -rng.uniform(0.3, 1.0), 0)
    if rng.random() < 0.35:
        x = np.clip(x + rng.normal(0, rng.uniform(2, 12), x.shape), 0, 255).astype(np.uint8)
    if rng.random() < 0.3:
        ok, enc = cv2.imencode(".jpg", x, [cv2.IMWRITE_JPEG_QUALITY, int(rng.integers(25, 90))])
        x = cv2.imdecode(enc, cv2.IMREAD_UNCHANGED) if ok else x
    if rng.random() < 0.1:
        x = np.repeat(cv2.cvtColor(x, cv2.COLOR_RGB2GRAY)[:, :, None], 3, axis=2)
    if rng.random() < 0.05:
        x = 255 - x
    if rng.random() < 0.3:
        x = _dropout(x, rng, cutouts)
    return np.ascontiguousarray(x)


def surface_augment(crop: np.ndarray, mask: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A new surface for the object's pixels of a (R,R,3) uint8 ROI (mask (R,R) bool, its visible
    pixels), one of three forms alike often: fine luminance noise (sd 3-20 grey levels, Gaussian-filtered
    at 0.5-1.2 px: grain finer than the renders' vertex colours have), its inside smoothed (Gaussian,
    sigma 0.8-2 px) or its inside sharpened (unsharp masking, amount 0.8-3 at sigma 1-2.5 px: the crisp
    print and edges of a real object); smoothing and sharpening keep the outline (the mask eroded by 2 px)."""
    x = crop.astype(np.float32)
    form = rng.random()
    if form < 1 / 3:
        n = cv2.GaussianBlur(rng.standard_normal(mask.shape).astype(np.float32), (0, 0), float(rng.uniform(0.5, 1.2)))
        n *= float(rng.uniform(3, 20)) / max(float(n.std()), 1e-6)
        x[mask] += n[mask][:, None]
    else:
        inner = cv2.erode(mask.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
        if form < 2 / 3:
            x[inner] = cv2.GaussianBlur(x, (0, 0), float(rng.uniform(0.8, 2.0)))[inner]
        else:
            blur = cv2.GaussianBlur(x, (0, 0), float(rng.uniform(1.0, 2.5)))
            x[inner] += float(rng.uniform(0.8, 3.0)) * (x[inner] - blur[inner])
    return np.clip(x, 0, 255).astype(np.uint8)


def occlusion_cut(bbox_xywh, rng: np.random.Generator, from_below: float = 0.6,
                  cut: tuple[float, float] = (0.15, 0.55)) -> tuple[np.ndarray, np.ndarray]:
    """A straight-edged occluder over part of a visible box [x,y,w,h] px, as objects standing in
    front of it hide a part (on a table, mostly the lower part): the half-plane n.p > c with unit
    normal n pointing into the occluder (from below with p = from_below, else any direction) and c
    cutting a fraction in `cut` of the box's extent along n.
    -> (the box of what stays visible [x,y,w,h] px, the half-plane (nx, ny, c))."""
    x, y, w, h = (float(v) for v in bbox_xywh)
    a = (np.pi / 2 + rng.uniform(-np.pi / 6, np.pi / 6) if rng.random() < from_below
         else rng.uniform(-np.pi, np.pi))
    n = np.array([np.cos(a), np.sin(a)])
    corners = np.array([[x, y], [x + w, y], [x + w, y + h], [x, y + h]])
    s = corners @ n
    c = s.max() - rng.uniform(*cut) * (s.max() - s.min())
    # the box of the rectangle clipped to n.p <= c (Sutherland-Hodgman against one edge)
    keep = []
    for i in range(4):
        p, q = corners[i], corners[(i + 1) % 4]
        sp, sq = p @ n - c, q @ n - c
        if sp <= 0:
            keep.append(p)
        if sp * sq < 0:
            keep.append(p + (q - p) * sp / (sp - sq))
    k = np.array(keep)
    lo, hi = k.min(0), k.max(0)
    return np.array([lo[0], lo[1], hi[0] - lo[0], hi[1] - lo[1]]), np.array([n[0], n[1], c])


def paste_occluder(crop: np.ndarray, roi: Roi, plane: np.ndarray, texture: np.ndarray,
                   rng: np.random.Generator) -> np.ndarray:
    """Paint texture (R,R,3) uint8 over the ROI pixels whose image position p has n.p > c
    (plane (nx, ny, c), image px), with a 1-px soft edge and the texture's brightness scaled by
    0.6-1.2 (the occluder's own shading) -> (R,R,3) uint8."""
    m = plane_cover(roi, plane)[..., None]
    occ = np.clip(texture.astype(np.float32) * rng.uniform(0.6, 1.2), 0, 255)
    return (crop * (1.0 - m) + occ * m).astype(np.uint8)


def plane_cover(roi: Roi, plane: np.ndarray) -> np.ndarray:
    """(S,S) share in [0, 1] of each pixel of roi (S = roi.size) that the half-plane n.p > c covers
    (plane (nx, ny, c), image px), with a 1-px soft edge."""
    g = np.arange(roi.size, dtype=np.float64)
    uv = roi.roi_to_image(np.stack(np.meshgrid(g, g), axis=-1))            # (S,S,2) image px
    d = (uv @ plane[:2] - plane[2]) * roi.scale                             # signed distance, ROI px
    return np.clip(d + 0.5, 0.0, 1.0)


def mask_target(mask: np.ndarray, roi: Roi, side: int, plane: np.ndarray | None = None) -> np.ndarray:
    """(H,W) uint8 visible mask (255 inside) -> (side,side) float32 share of each cell of roi's window on
    a side x side grid that is the object's visible part (less what a pasted occluder's half-plane
    covers): the mask head's target, at the heatmaps' resolution."""
    cells = Roi(cx=roi.cx, cy=roi.cy, side=roi.side, size=side)
    m = cells.crop(mask.astype(np.float32) / 255.0)
    if plane is not None:
        m = m * (1.0 - plane_cover(cells, plane))
    return m.astype(np.float32)


def log_size(K: np.ndarray, t: np.ndarray, diameter: float, roi_side: float) -> float:
    """Scale-invariant depth target (CDPN's SITE): log(f D / (z S)), f = sqrt(fx fy) px, D mm,
    z = t[2] mm, S the ROI side in image px."""
    return float(np.log(np.sqrt(K[0, 0] * K[1, 1]) * diameter / (t[2] * roi_side)))


def read_gray(path: Path) -> np.ndarray:
    """(H,W) uint8 of a grayscale image file (a BOP mask_visib PNG); a SixdError when unreadable."""
    m = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if m is None:
        raise SixdError(f"cannot read {path}: regenerate the scene with `sixd synth`")
    return m


class ImageReader:
    """read_rgb(path) -> (H,W,3) uint8 RGB (gray: (H,W) uint8 grayscale), kept in memory after the
    first read when `cache`."""

    def __init__(self, cache: bool = True, gray: bool = False):
        self.cache: dict[Path, np.ndarray] | None = {} if cache else None
        self.gray = gray

    def __getstate__(self) -> dict:
        """Pickled (to a batch process) without the images read so far."""
        return {"cache": None if self.cache is None else {}, "gray": self.gray}

    def __call__(self, path: Path) -> np.ndarray:
        img = self.cache.get(path) if self.cache is not None else None
        if img is None:
            img = read_gray(path) if self.gray else read_rgb(path)
            if self.cache is not None:
                self.cache[path] = img
        return img


class RoiSampler:
    """Random training batches: ROI (B,3,R,R) in [0,1], heatmaps (B,N,h,h), keypoints (B,N,2)
    normalised, obj (B,) int64 object index. Objects are drawn uniformly, then an instance of it.

    keypoints_3d: (O,N,3) mm, one set per object (or (N,3) for one object)."""

    def __init__(self, instances: list[Instance], keypoints_3d: np.ndarray, cfg: ModelConfig,
                 tcfg: TrainConfig, cache_images: bool = True, diameters=None):
        self.inst, self.cfg, self.tcfg = instances, cfg, tcfg
        # (O,) model diameters mm, for the depth target; default: the keypoints' extent
        kp = np.asarray(keypoints_3d, np.float64).reshape(-1, cfg.n_keypoints, 3)
        self.diameters = (np.asarray(diameters, np.float64) if diameters is not None else
                          np.array([np.linalg.norm(k.max(0) - k.min(0)) for k in kp]))
        self.kp3d = np.asarray(keypoints_3d, np.float64).reshape(-1, cfg.n_keypoints, 3)
        objs = np.array([i.obj for i in instances])
        self.by_obj = [np.flatnonzero(objs == o) for o in range(len(self.kp3d))]
        self.image = ImageReader(cache_images)
        # visible masks: the mask head's targets (cached) and --surface's regions (read each time where the
        # mask head does not cache them: 36 k cached masks would take 11 GB)
        self.masks = ImageReader(cache_images, gray=True) if cfg.mask_head else None
        self.surface_masks = (self.masks or ImageReader(False, gray=True)) if tcfg.surface > 0 else None
        if (cfg.mask_head or tcfg.surface > 0) and not all(i.mask is not None for i in instances):
            raise SixdError(f"{'the mask head trains on' if cfg.mask_head else '--surface changes'} visible masks: "
                            "some training scenes have no mask_visib/ PNGs (render them with `sixd synth`)")

    def sample(self, batch: int, rng: np.random.Generator, augment: bool = True) -> dict:
        cfg, R = self.cfg, self.cfg.roi_size
        rois = np.empty((batch, R, R, 3), np.uint8)
        kps = np.empty((batch, cfg.n_keypoints, 2), np.float32)
        sizes = np.empty(batch, np.float32)
        masks = np.empty((batch, cfg.heatmap_size, cfg.heatmap_size), np.float32) if self.masks else None
        pools = [p for p in self.by_obj if len(p)]
        picks = [pools[o][rng.integers(len(pools[o]))] for o in rng.integers(0, len(pools), batch)]
        for b, i in enumerate(picks):
            it = self.inst[i]
            box, plane = it.bbox, None
            if augment and self.tcfg.occlude > 0 and rng.random() < self.tcfg.occlude:   # 0: the old draws
                box, plane = occlusion_cut(it.bbox, rng)          # the detector then sees the visible part
            if augment:
                roi = dynamic_zoom_in(box, R, rng, cfg.pad_ratio, self.tcfg.dzi_scale, self.tcfg.dzi_shift)
            else:
                roi = roi_from_bbox(box, R, cfg.pad_ratio)
            crop = roi.crop(self.image(it.image))
            if augment and self.surface_masks is not None and rng.random() < self.tcfg.surface:   # 0: the old draws
                crop = surface_augment(crop, roi.crop(self.surface_masks(it.mask)) > 127, rng)
            if plane is not None:
                crop = paste_occluder(crop, roi, plane, self._texture(rng, R), rng)
            cut: list = []
            rois[b] = photometric_augment(crop, rng, cut) if augment else crop
            kps[b] = roi.image_to_norm(project(self.kp3d[it.obj], it.R, it.t, it.K))
            sizes[b] = log_size(it.K, it.t, self.diameters[it.obj], roi.side)
            if masks is not None:
                masks[b] = mask_target(self.masks(it.mask), roi, cfg.heatmap_size, plane)
                f = cfg.heatmap_size / R
                for x0, y0, w, h in cut:                          # the dropout's rectangles hide it too
                    masks[b, int(y0 * f):int(np.ceil((y0 + h) * f)), int(x0 * f):int(np.ceil((x0 + w) * f))] = 0.0
        heat = np.stack([gaussian_heatmaps(k, cfg.heatmap_size, cfg.heatmap_sigma) for k in kps])
        x = rois.astype(np.float32).transpose(0, 3, 1, 2) / 255.0
        obj = np.array([self.inst[i].obj for i in picks], np.int64)
        out = {"roi": np.ascontiguousarray(x), "heatmaps": heat, "keypoints": kps, "obj": obj, "log_size": sizes}
        return out if masks is None else {**out, "mask": masks}

    def _texture(self, rng: np.random.Generator, size: int) -> np.ndarray:
        """(size,size,3) uint8: a random square of a random training image (its objects, clutter and
        background), 0.5-1.5 times the size, for an occluder's surface."""
        return texture_patch(self.image(self.inst[int(rng.integers(len(self.inst)))].image), rng, size)


def texture_patch(img: np.ndarray, rng: np.random.Generator, size: int) -> np.ndarray:
    """(size,size,3) uint8: a random square of img (H,W,3) of side 0.5-1.5 times size px (at most the
    image's), resized to size: an occluder's surface for paste_occluder."""
    H, W = img.shape[:2]
    s = int(min(H, W, size * rng.uniform(0.5, 1.5)))
    x0, y0 = int(rng.integers(0, W - s + 1)), int(rng.integers(0, H - s + 1))
    return cv2.resize(img[y0:y0 + s, x0:x0 + s], (size, size), interpolation=cv2.INTER_LINEAR)


def object_meta(models_dir: str | Path, obj_id: int) -> dict:
    """Name, diameter (mm), symmetries and 3D box of an object from a BOP models_info.json
    (what a model bundle's manifest records about its object)."""
    models_dir = Path(models_dir)
    info_path = models_dir / "models_info.json"
    if not info_path.is_file():
        raise SixdError(f"{info_path} not found: give a BOP models folder (obj_XXXXXX.ply + models_info.json)")
    info = read_json(info_path, "models_info.json").get(str(obj_id))
    if info is None:
        raise SixdError(f"object {obj_id} is not in {info_path}")
    return {"obj_id": obj_id, "obj_name": obj_name(obj_id), "diameter": float(info["diameter"]),
            "symmetries_discrete": info.get("symmetries_discrete", []),
            "symmetries_continuous": info.get("symmetries_continuous", []),
            "bbox_3d": {k: float(info[k]) for k in ("min_x", "min_y", "min_z", "size_x", "size_y", "size_z")},
            "model_path": str(models_dir / f"obj_{obj_id:06d}.ply")}

