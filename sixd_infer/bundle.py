"""Model bundles: a folder with initializer.onnx, encoder.onnx, step.onnx and manifest.json.

The manifest (`Manifest`, version 2) holds everything the runtime needs: the objects the network
serves (BOP id, name, 3D keypoints in mm, diameter, symmetries, 3D box), ROI and heatmap sizes,
the diffusion schedule and parameterisation, the MoC settings, how the translation is found, the
training recipe and the measured accuracy. It is written by `sixd export` / `sixd quantize`
through `Manifest.to_json` and read through `Manifest.from_json`, which validates every field
once; a bundle is untrusted input, so every file it names must be a plain name inside its folder.

One bundle may serve several objects: its graphs then take `obj` (B,) int64, each ROI's index
into `Manifest.objects`. Bundles of manifest version 1 are converted once, explicitly, by
`sixd upgrade BUNDLE` (`upgrade_v1`).

A detector bundle (`DetectorManifest`, format "sixd-detector") is a folder with one graph,
detector.onnx (whole image -> centre heatmaps, peak mask, box sizes, offsets), and its own
manifest; it lives in the same lookup folders as the pose bundles, is never taken for one
(`dir_index` lists pose bundles only, `detector_index` the detectors) and is found with no path
given by `find_detector`.
"""
from __future__ import annotations

import hashlib
import json
import os
import re
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from .errors import SixdError
from .objects import obj_name
from .roi import VIEWS, check_views

MANIFEST = "manifest.json"
BUNDLE_FORMAT = "sixd-bundle"
BUNDLE_VERSION = 2
GRAPHS = ("initializer", "encoder", "step")
PRECISIONS = ("fp32", "int8")
MODES = ("diffusion", "heatmap")
TRANSLATIONS = ("pnp", "size_head", "fused")
CONDITIONS = ("none", "heatmap_argmax")
SHIPPED_DIR = Path(__file__).resolve().parent / "bundles"
_FILE_RE = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.-]{0,120}$")
# Bounds on sizes read from a manifest (they size arrays and loops at run time).
LIMITS = {"roi_size": 1024, "n_keypoints": 1024, "n_samples": 64, "ddim_steps": 1000, "K": 10000,
          "n_kernels": 64, "n_iter": 200, "objects": 1000}
_MAX_MANIFEST_BYTES = 64 << 20
DETECTOR_FORMAT = "sixd-detector"
DETECTOR_VERSION = 1
DETECTOR_STRIDES = (4, 8, 16)
_SHA256_RE = re.compile(r"^[0-9a-f]{64}$")


def _bad(where: str, field_: str, what: str, export: str = "sixd export") -> SixdError:
    return SixdError(f"bundle {where}: manifest field {field_!r} {what}; re-export it with `{export}`")


def _num(d: dict, key: str, where: str, lo: float, hi: float, integer: bool = False, prefix: str = "",
         export: str = "sixd export"):
    v = d.get(key)
    ok_type = isinstance(v, int) if integer else isinstance(v, (int, float))
    if isinstance(v, bool) or not ok_type or not np.isfinite(v) or not (lo <= v <= hi):
        raise _bad(where, prefix + key, f"must be {'an integer' if integer else 'a number'} in [{lo}, {hi}], "
                                        f"got {str(v)[:40]!r}", export)
    return int(v) if integer else float(v)


def _dict(d, key: str, where: str, export: str = "sixd export") -> dict:
    v = d.get(key)
    if not isinstance(v, dict):
        raise _bad(where, key, f"must be an object, got {type(v).__name__}", export)
    return v


def _choice(d: dict, key: str, where: str, choices, export: str = "sixd export") -> str:
    v = d.get(key)
    if v not in choices:
        raise _bad(where, key, f"must be one of {', '.join(choices)}, got {str(v)[:40]!r}", export)
    return v


@dataclass(frozen=True)
class ObjectSpec:
    """One object a bundle serves: BOP id, name, keypoints_3d (N,3) mm, diameter mm, BOP symmetries,
    3D box {min_x, min_y, min_z, size_x, size_y, size_z} mm."""

    obj_id: int
    obj_name: str
    keypoints_3d: np.ndarray
    diameter: float
    symmetries_discrete: list = field(default_factory=list)
    symmetries_continuous: list = field(default_factory=list)
    bbox_3d: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["keypoints_3d"] = np.asarray(self.keypoints_3d).round(5).tolist()
        return d

    @classmethod
    def from_dict(cls, d, where: str, n_keypoints: int) -> "ObjectSpec":
        if not isinstance(d, dict):
            raise _bad(where, "objects", "must be a list of objects")
        oid = _num(d, "obj_id", where, 1, 10 ** 6, integer=True, prefix="objects.")
        name = d.get("obj_name", obj_name(oid))
        if not isinstance(name, str) or not re.fullmatch(r"[A-Za-z0-9_.-]{1,64}", name):
            raise _bad(where, "objects.obj_name", "must be a plain name (letters, digits, _ . -)")
        try:
            kp = np.asarray(d.get("keypoints_3d"), dtype=np.float64)
        except (TypeError, ValueError):
            kp = np.zeros((0,))
        if kp.shape != (n_keypoints, 3) or not np.all(np.isfinite(kp)):
            raise _bad(where, "objects.keypoints_3d", f"must be {n_keypoints} finite (x, y, z) mm")
        diameter = _num(d, "diameter", where, 1e-3, 1e6, prefix="objects.")
        box = d.get("bbox_3d")
        keys = ("min_x", "min_y", "min_z", "size_x", "size_y", "size_z")
        if not isinstance(box, dict) or any(not isinstance(box.get(k), (int, float)) for k in keys):
            raise _bad(where, "objects.bbox_3d", f"must give {', '.join(keys)} in mm")
        syms = d.get("symmetries_discrete", [])
        try:
            ok = isinstance(syms, list) and all(np.asarray(s, float).shape == (16,) for s in syms)
        except (TypeError, ValueError):
            ok = False
        if not ok or len(syms) > 1000:
            raise _bad(where, "objects.symmetries_discrete", "must be a list of 4x4 row-major matrices (16 numbers)")
        cont = d.get("symmetries_continuous", [])
        if not isinstance(cont, list):
            raise _bad(where, "objects.symmetries_continuous", "must be a list")
        return cls(oid, name, kp, diameter, [list(map(float, s)) for s in syms], cont,
                   {k: float(box[k]) for k in keys})


@dataclass
class Manifest:
    """The bundle contract, version 2. Graph interface:

    initializer: roi (B,3,R,R) float32 RGB [0,1] [, obj (B,) int64] -> heatmaps (B,N,R/4,R/4),
                 f_app (B,C,s,s) [, log_size (B,) when the network has a size head]
                 [, mask (B,R/4,R/4) visible-pixel probabilities when it has a mask head]
    encoder:     f_app [, anchor (B,N,2)] [, obj] -> f_enc (B,T,d), cross_kv (B,L,T,2d)
    step:        d_k (B,M,N,2), k (B,) float32, [f_enc,] cross_kv [, anchor (B,N,2)] [, obj] -> d0_hat (B,M,N,2)
    """

    objects: list[ObjectSpec]
    roi_size: int
    heatmap_size: int
    pad_ratio: float
    n_keypoints: int
    condition: str
    default_mode: str
    translation: str
    diffusion: dict                 # schedule, cosine_s, K, parameterisation, clip, ddim_steps, n_samples
    moc: dict                       # n_kernels, n_iter
    graphs: dict                    # name -> {"file", "sha256"}
    precision: dict                 # name -> "fp32" | "int8 ..." description
    model_config: dict = field(default_factory=dict)
    recipe: dict = field(default_factory=dict)
    accuracy: dict = field(default_factory=dict)     # obj_name -> measured figures, commands
    parity: dict = field(default_factory=dict)
    views: int = 1                  # test-time views of the heatmap path (roi.view_boxes); 1: the box alone
    diffusion_views: int = 1        # the diffusion path's: the views' median anchor and depth, one denoising
    edges: dict = field(default_factory=dict)   # edge refinement: {} none, else the record check_edges reads
    units: str = "mm"

    @property
    def obj_ids(self) -> list[int]:
        return [o.obj_id for o in self.objects]

    @property
    def precision_kind(self) -> str:
        """"int8" when a graph is int8 (a `sixd quantize` bundle), else "fp32"."""
        return "int8" if any(str(v).startswith("int8") for v in self.precision.values()) else "fp32"

    def obj(self, obj_id: int) -> ObjectSpec:
        for o in self.objects:
            if o.obj_id == obj_id:
                return o
        raise SixdError(f"this bundle serves {', '.join(f'{o.obj_name} ({o.obj_id})' for o in self.objects)}, "
                        f"not object {obj_name(obj_id)} ({obj_id})")

    def to_json(self) -> str:
        d = {"format": BUNDLE_FORMAT, "version": BUNDLE_VERSION, **asdict(self)}
        d["objects"] = [o.to_dict() for o in self.objects]
        return json.dumps(d, indent=1)

    @classmethod
    def from_json(cls, text: str, where: str = "?") -> "Manifest":
        """Parse and validate; a SixdError names the bundle and the first bad field."""
        try:
            d = json.loads(text)
        except (json.JSONDecodeError, RecursionError, ValueError) as e:
            raise SixdError(f"bundle {where}: {MANIFEST} is not valid JSON ({e.__class__.__name__})")
        if isinstance(d, dict) and d.get("format") == DETECTOR_FORMAT:
            raise SixdError(f"bundle {where}: a detector bundle ({DETECTOR_FORMAT}), not a pose bundle; "
                            "give a pose bundle folder from `sixd export`")
        if not isinstance(d, dict) or d.get("format") != BUNDLE_FORMAT:
            raise SixdError(f"bundle {where}: {MANIFEST} is not a sixd bundle manifest")
        if d.get("version") == 1:
            raise SixdError(f"bundle {where}: manifest version 1; convert it once with `sixd upgrade {where}`")
        if d.get("version") != BUNDLE_VERSION:
            raise SixdError(f"bundle {where}: manifest version {str(d.get('version'))[:20]!r} is not supported "
                            f"(this runtime reads {BUNDLE_VERSION})")
        L = LIMITS
        roi = _num(d, "roi_size", where, 16, L["roi_size"], integer=True)
        hm = _num(d, "heatmap_size", where, 1, L["roi_size"], integer=True)
        if roi % 16 or hm != roi // 4:
            raise _bad(where, "heatmap_size", f"must be roi_size / 4 with roi_size a multiple of 16 (roi_size {roi})")
        n = _num(d, "n_keypoints", where, 4, L["n_keypoints"], integer=True)
        objs = d.get("objects")
        if not isinstance(objs, list) or not 1 <= len(objs) <= L["objects"]:
            raise _bad(where, "objects", f"must be a list of 1 to {L['objects']} objects")
        objects = [ObjectSpec.from_dict(o, where, n) for o in objs]
        if len({o.obj_id for o in objects}) != len(objects):
            raise _bad(where, "objects", "lists an object twice")
        dif = _dict(d, "diffusion", where)
        if dif.get("schedule") != "cosine" or dif.get("parameterisation") != "x0":
            raise _bad(where, "diffusion", "must be the cosine schedule with the x0 parameterisation")
        diffusion = {"schedule": "cosine", "parameterisation": "x0",
                     "K": _num(dif, "K", where, 1, L["K"], integer=True, prefix="diffusion."),
                     "cosine_s": _num(dif, "cosine_s", where, 0.0, 1.0, prefix="diffusion."),
                     "clip": _num(dif, "clip", where, 0.1, 100.0, prefix="diffusion."),
                     "ddim_steps": _num(dif, "ddim_steps", where, 1, L["ddim_steps"], integer=True, prefix="diffusion."),
                     "n_samples": _num(dif, "n_samples", where, 1, L["n_samples"], integer=True, prefix="diffusion.")}
        moc = _dict(d, "moc", where)
        moc = {"n_kernels": _num(moc, "n_kernels", where, 1, L["n_kernels"], integer=True, prefix="moc."),
               "n_iter": _num(moc, "n_iter", where, 1, L["n_iter"], integer=True, prefix="moc.")}
        graphs = _dict(d, "graphs", where)
        for g in GRAPHS:
            e = graphs.get(g)
            if not isinstance(e, dict) or not isinstance(e.get("file"), str) or not _FILE_RE.match(e["file"]) \
                    or not isinstance(e.get("sha256"), str):
                raise _bad(where, f"graphs.{g}", "must give a plain file name inside the bundle and its sha256")
        precision = d.get("precision", {})
        if not isinstance(precision, dict):
            raise _bad(where, "precision", "must be an object")
        extra = {}
        for k in ("model_config", "recipe", "accuracy", "parity"):
            v = d.get(k, {})
            if not isinstance(v, dict):
                raise _bad(where, k, "must be an object")
            extra[k] = v
        views = d.get("views", 1)
        if views not in VIEWS or isinstance(views, bool):
            raise _bad(where, "views", f"must be one of {', '.join(map(str, VIEWS))}")
        dviews = d.get("diffusion_views", 1)
        if dviews not in VIEWS or isinstance(dviews, bool):
            raise _bad(where, "diffusion_views", f"must be one of {', '.join(map(str, VIEWS))}")
        edges = check_edges(d.get("edges", {}), where, {o.obj_id for o in objects})
        return cls(views=views, diffusion_views=dviews, edges=edges, objects=objects, roi_size=roi, heatmap_size=hm,
                   pad_ratio=_num(d, "pad_ratio", where, 1.0, 10.0), n_keypoints=n,
                   condition=_choice(d, "condition", where, CONDITIONS),
                   default_mode=_choice(d, "default_mode", where, MODES),
                   translation=_choice(d, "translation", where, TRANSLATIONS),
                   diffusion=diffusion, moc=moc, graphs={g: dict(graphs[g]) for g in GRAPHS},
                   precision={str(k): str(v) for k, v in precision.items()}, units="mm", **extra)


def check_edges(e, where: str, obj_ids: set) -> dict:
    """The manifest's `edges` record, validated: {} (no edge refinement) or {"refine": bool (on by
    default), "iterations": 1..100, "first_radius": (0, 1] (share of the object's projected size),
    "models": {BOP id: {"file", "sha256", "faces"}} (the meshes, .npz inside the bundle), "source": str}."""
    ex = "sixd configure BUNDLE --edge-models MODELS_DIR"
    if e == {}:
        return {}
    if not isinstance(e, dict):
        raise _bad(where, "edges", "must be an object", ex)
    if not isinstance(e.get("refine"), bool):
        raise _bad(where, "edges.refine", "must be true or false", ex)
    it = _num(e, "iterations", where, 1, 100, integer=True, prefix="edges.", export=ex)
    fr = _num(e, "first_radius", where, 1e-3, 1.0, prefix="edges.", export=ex)
    models = e.get("models")
    if not isinstance(models, dict) or not models:
        raise _bad(where, "edges.models", "must map object ids to mesh files", ex)
    out = {}
    for k, v in models.items():
        if not (isinstance(k, str) and k.isdigit() and int(k) in obj_ids):
            raise _bad(where, "edges.models", f"names {str(k)[:20]!r}, not an object of this bundle", ex)
        if not isinstance(v, dict) or not isinstance(v.get("file"), str) or not _FILE_RE.match(v["file"]) \
                or not isinstance(v.get("sha256"), str) or not _SHA256_RE.match(v["sha256"]):
            raise _bad(where, f"edges.models.{k}", "must give a plain file name inside the bundle and its sha256", ex)
        out[k] = {"file": v["file"], "sha256": v["sha256"],
                  "faces": _num(v, "faces", where, 4, 10 ** 7, integer=True, prefix=f"edges.models.{k}.", export=ex)}
    return {"refine": e["refine"], "iterations": it, "first_radius": fr, "models": out, "source": str(e.get("source", ""))[:500]}


@dataclass(frozen=True)
class DetectorObject:
    """One object a detector finds: BOP id and name; its index in the manifest is its channel."""

    obj_id: int
    obj_name: str


@dataclass
class DetectorManifest:
    """The detector bundle contract, version 1. Graph interface (CenterNet, Zhou et al. 2019):

    detector: image (B,3,H,W) float32 RGB [0,1], H x W = input_height x input_width (the photo
              letterboxed: scaled to fit, keeping its aspect, padded with zeros right and bottom)
              -> heatmap (B,O,h,w) centre scores after the sigmoid, h = H / stride, w = W / stride;
                 peak (B,O,h,w) bool, the heatmap equals its 3x3 max-pool (a local maximum);
                 size (B,2,h,w) box (w, h) in cells (stride px); offset (B,2,h,w) the centre's
                 sub-cell position (x, y) in cells. A box centre is ((j + dx) stride, (i + dy) stride)
                 input px, edges at pixel boundaries (pixel u spans [u, u + 1)).
    score_threshold: the lowest score the runtime reports; nms_iou: per-object NMS overlap;
    max_per_object: boxes per object and image kept by default.
    """

    objects: list[DetectorObject]
    input_width: int
    input_height: int
    stride: int
    score_threshold: float
    nms_iou: float
    max_per_object: int
    graph: dict                     # {"file", "sha256"}
    precision: str = "fp32"
    model_config: dict = field(default_factory=dict)
    recipe: dict = field(default_factory=dict)
    accuracy: dict = field(default_factory=dict)     # obj_name -> measured figures, commands
    parity: dict = field(default_factory=dict)

    @property
    def obj_ids(self) -> list[int]:
        return [o.obj_id for o in self.objects]

    def to_json(self) -> str:
        d = {"format": DETECTOR_FORMAT, "version": DETECTOR_VERSION, **asdict(self)}
        return json.dumps(d, indent=1)

    @classmethod
    def from_json(cls, text: str, where: str = "?") -> "DetectorManifest":
        """Parse and validate; a SixdError names the bundle and the first bad field."""
        ex = "sixd export-detector"
        try:
            d = json.loads(text)
        except (json.JSONDecodeError, RecursionError, ValueError) as e:
            raise SixdError(f"bundle {where}: {MANIFEST} is not valid JSON ({e.__class__.__name__})")
        if not isinstance(d, dict) or d.get("format") != DETECTOR_FORMAT:
            raise SixdError(f"bundle {where}: {MANIFEST} is not a sixd detector manifest")
        if d.get("version") != DETECTOR_VERSION:
            raise SixdError(f"bundle {where}: detector manifest version {str(d.get('version'))[:20]!r} is not "
                            f"supported (this runtime reads {DETECTOR_VERSION})")
        stride = _num(d, "stride", where, 1, 64, integer=True, export=ex)
        if stride not in DETECTOR_STRIDES:
            raise _bad(where, "stride", f"must be one of {DETECTOR_STRIDES}, got {stride}", ex)
        size = {}
        for k in ("input_width", "input_height"):
            size[k] = _num(d, k, where, 32, 4096, integer=True, export=ex)
            if size[k] % 16:
                raise _bad(where, k, f"must be a multiple of 16, got {size[k]}", ex)
        objs = d.get("objects")
        if not isinstance(objs, list) or not 1 <= len(objs) <= LIMITS["objects"]:
            raise _bad(where, "objects", f"must be a list of 1 to {LIMITS['objects']} objects", ex)
        objects = []
        for o in objs:
            if not isinstance(o, dict):
                raise _bad(where, "objects", "must be a list of objects", ex)
            oid = _num(o, "obj_id", where, 1, 10 ** 6, integer=True, prefix="objects.", export=ex)
            name = o.get("obj_name")
            if not isinstance(name, str) or not re.fullmatch(r"[A-Za-z0-9_.-]{1,64}", name):
                raise _bad(where, "objects.obj_name", "must be a plain name (letters, digits, _ . -)", ex)
            objects.append(DetectorObject(oid, name))
        if len({o.obj_id for o in objects}) != len(objects):
            raise _bad(where, "objects", "lists an object twice", ex)
        g = d.get("graph")
        if not isinstance(g, dict) or not isinstance(g.get("file"), str) or not _FILE_RE.match(g["file"]) \
                or not isinstance(g.get("sha256"), str) or not _SHA256_RE.match(g["sha256"]):
            raise _bad(where, "graph", "must give a plain file name inside the bundle and its sha256 (64 hex digits)", ex)
        extra = {}
        for k in ("model_config", "recipe", "accuracy", "parity"):
            v = d.get(k, {})
            if not isinstance(v, dict):
                raise _bad(where, k, "must be an object", ex)
            extra[k] = v
        return cls(objects=objects, input_width=size["input_width"], input_height=size["input_height"],
                   stride=stride, score_threshold=_num(d, "score_threshold", where, 0.0, 1.0, export=ex),
                   nms_iou=_num(d, "nms_iou", where, 0.0, 1.0, export=ex),
                   max_per_object=_num(d, "max_per_object", where, 1, 1000, integer=True, export=ex),
                   graph={"file": g["file"], "sha256": g["sha256"]},
                   precision=_choice(d, "precision", where, PRECISIONS, ex), **extra)


def upgrade_v1(d: dict) -> dict:
    """A version-1 manifest dict (one object, defaults implied) -> the version-2 dict, every default
    written out (pad_ratio 1.5, cosine_s 0.008, default_mode diffusion, condition none, PnP translation)."""
    obj = {k: d.get(k) for k in ("obj_id", "obj_name", "keypoints_3d", "diameter", "symmetries_discrete",
                                 "symmetries_continuous", "bbox_3d")}
    obj["symmetries_discrete"] = obj["symmetries_discrete"] or []
    obj["symmetries_continuous"] = obj["symmetries_continuous"] or []
    dif = dict(d.get("diffusion") or {})
    dif.setdefault("cosine_s", 0.008)
    acc = d.get("accuracy") or {}
    name = d.get("obj_name") or obj_name(int(d.get("obj_id", 0) or 0))
    return {"format": BUNDLE_FORMAT, "version": BUNDLE_VERSION, "objects": [obj],
            "roi_size": d.get("roi_size"), "heatmap_size": d.get("heatmap_size"),
            "pad_ratio": d.get("pad_ratio", 1.5), "n_keypoints": d.get("n_keypoints", len(d.get("keypoints_3d") or [])),
            "condition": d.get("condition", "none"), "default_mode": d.get("default_mode", "diffusion"),
            "translation": "pnp", "diffusion": dif, "moc": d.get("moc"), "graphs": d.get("graphs"),
            "precision": d.get("precision") or {g: "fp32" for g in GRAPHS},
            "model_config": d.get("model_config") or {}, "recipe": {**(d.get("recipe") or {}), "upgraded_from": 1},
            "accuracy": {name: acc} if acc else {}, "parity": d.get("parity_max_abs_diff") or {}, "units": "mm"}


@dataclass
class Bundle:
    """A validated bundle folder: its path and Manifest."""

    path: Path
    manifest: Manifest

    @property
    def obj_ids(self) -> list[int]:
        return self.manifest.obj_ids

    @property
    def precision(self) -> str:
        return self.manifest.precision_kind

    def graph(self, name: str) -> Path:
        return self.path / self.manifest.graphs[name]["file"]


def _inside(path: Path, root: Path) -> bool:
    try:
        path.resolve(strict=True).relative_to(root.resolve(strict=True))
        return True
    except (OSError, ValueError):
        return False


def _manifest_text(path: Path) -> str:
    """The text of a bundle folder's manifest.json: a plain file inside the folder, of bounded size."""
    mf = Path(path) / MANIFEST
    if not mf.is_file() or mf.is_symlink() or not _inside(mf, Path(path)):
        raise SixdError(f"bundle {path}: no {MANIFEST} in it (give a bundle folder from `sixd export`)")
    try:
        if mf.stat().st_size > _MAX_MANIFEST_BYTES:
            raise SixdError(f"bundle {path}: {MANIFEST} is larger than {_MAX_MANIFEST_BYTES >> 20} MB")
        return mf.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise SixdError(f"bundle {path}: cannot read {MANIFEST} ({e.__class__.__name__})")


def read_manifest(path: Path) -> Manifest:
    """The validated Manifest of the bundle folder `path` (no graph is opened)."""
    return Manifest.from_json(_manifest_text(path), str(path))


def read_detector_manifest(path: Path) -> DetectorManifest:
    """The validated DetectorManifest of the detector bundle folder `path` (no graph is opened)."""
    return DetectorManifest.from_json(_manifest_text(path), str(path))


def _is_detector(text: str) -> bool:
    """Whether a manifest's text declares the detector format (anything unparsable is not)."""
    try:
        d = json.loads(text)
    except (json.JSONDecodeError, RecursionError, ValueError):
        return False
    return isinstance(d, dict) and d.get("format") == DETECTOR_FORMAT


def is_detector_bundle(path: Path | str) -> bool:
    """Whether the folder holds a detector bundle (its manifest declares the detector format); a
    SixdError when it holds no readable manifest."""
    return _is_detector(_manifest_text(Path(path)))


def _check_member(path: Path, name: str, sha256: str, verify: bool, what: str, fix: str) -> None:
    """A file a manifest names: a regular file inside the bundle folder `path` whose sha256 matches
    (verify); else a SixdError saying `what` is wrong and how to `fix` it."""
    f = path / name
    if f.is_symlink() or not f.is_file() or not _inside(f, path):
        raise SixdError(f"bundle {path}: {what} is not a file inside the bundle; {fix}")
    if verify and hashlib.sha256(f.read_bytes()).hexdigest() != sha256:
        raise SixdError(f"bundle {path}: {f.name} does not match the manifest (sha256); {fix}")


def load_bundle(path: Path | str, verify: bool = True) -> Bundle:
    """Read and check a bundle folder: the manifest, and each graph a regular file inside the
    folder whose sha256 matches the manifest (verify)."""
    path = Path(path)
    if not path.is_dir():
        raise SixdError(f"model bundle {path} not found: give a bundle folder")
    m = read_manifest(path)
    for g in GRAPHS:
        _check_member(path, m.graphs[g]["file"], m.graphs[g]["sha256"], verify, f"graph {g}",
                      "re-export it with `sixd export`")
    for e in m.edges.get("models", {}).values():
        _check_member(path, e["file"], e["sha256"], verify, f"edge model {e['file']}",
                      "add it again with `sixd configure BUNDLE --edge-models MODELS_DIR`")
    return Bundle(path, m)


@dataclass
class DetectorBundle:
    """A validated detector bundle folder: its path and DetectorManifest."""

    path: Path
    manifest: DetectorManifest

    @property
    def obj_ids(self) -> list[int]:
        return self.manifest.obj_ids

    @property
    def graph(self) -> Path:
        return self.path / self.manifest.graph["file"]


def load_detector_bundle(path: Path | str, verify: bool = True) -> DetectorBundle:
    """Read and check a detector bundle folder: the manifest, and its graph a regular file inside
    the folder whose sha256 matches the manifest (verify)."""
    path = Path(path)
    if not path.is_dir():
        raise SixdError(f"detector bundle {path} not found: give a folder from `sixd export-detector`")
    m = read_detector_manifest(path)
    _check_member(path, m.graph["file"], m.graph["sha256"], verify, "the detector graph",
                  "re-export it with `sixd export-detector`")
    return DetectorBundle(path, m)


# ------------------------------------------------------------------------------------------ lookup


def model_dirs(extra: Path | str | None = None) -> list[Path]:
    """Where bundles are looked up by object: the given dir, $SIXD_MODEL_DIR (os.pathsep list), shipped.
    A SixdError when the given dir is not a folder, is a bundle itself, or holds no readable bundle (the
    lookup would quietly fall back to the others: the shipped models would answer for it)."""
    if extra:
        ex = Path(extra)
        if not ex.is_dir():
            raise SixdError(f"--model-dir {extra}: no such folder; give the folder that holds the bundles")
        pose, notes, dets = _scan(ex)
        if not pose and not dets:
            if (ex / MANIFEST).exists():
                raise SixdError(f"--model-dir {extra} is a bundle, not a folder of bundles: give the folder that "
                                f"holds it ({ex.absolute().parent})")
            why = f" ({notes[0]})" if notes else ""
            raise SixdError(f"--model-dir {extra} holds no readable bundle{why}: give the folder that holds the "
                            "bundles (`sixd export … --out FOLDER/NAME`)")
    dirs = [Path(extra)] if extra else []
    dirs += [Path(p) for p in os.environ.get("SIXD_MODEL_DIR", "").split(os.pathsep) if p]
    return dirs + [SHIPPED_DIR]


@dataclass(frozen=True)
class IndexEntry:
    path: Path
    obj_ids: tuple
    precision: str


_INDEX: dict[Path, tuple[list[IndexEntry], list[str], list[IndexEntry]]] = {}


def _scan(d: Path) -> tuple[list[IndexEntry], list[str], list[IndexEntry]]:
    """(pose bundles, notes on unreadable bundles, detector bundles) directly under folder d, read
    once per process and folder; a broken bundle is skipped with a note, never breaks the others."""
    key = Path(d).absolute()
    if key not in _INDEX:
        out, notes, dets = [], [], []
        if key.is_dir():
            for p in sorted(key.iterdir()):
                if p.is_dir() and (p / MANIFEST).exists():
                    try:
                        text = _manifest_text(p)
                        if _is_detector(text):
                            dm = DetectorManifest.from_json(text, str(p))
                            dets.append(IndexEntry(p, tuple(dm.obj_ids), dm.precision))
                            continue
                        m = Manifest.from_json(text, str(p))
                    except SixdError as e:
                        notes.append(str(e))
                        continue
                    out.append(IndexEntry(p, tuple(m.obj_ids), m.precision_kind))
        _INDEX[key] = (out, notes, dets)
    return _INDEX[key]


def dir_index(d: Path) -> tuple[list[IndexEntry], list[str]]:
    """(the readable pose bundles directly under folder d, notes on the unreadable ones), read once
    per process and folder; a broken bundle is skipped with a note, never breaks the others.
    Detector bundles are not pose bundles: they are listed by `detector_index`."""
    out, notes, _ = _scan(d)
    return out, notes


def detector_index(d: Path) -> list[IndexEntry]:
    """The readable detector bundles directly under folder d (broken ones are in dir_index's notes)."""
    return _scan(d)[2]


def clear_index() -> None:
    """Forget the bundle index (after writing bundles into a lookup folder)."""
    _INDEX.clear()


def list_bundles(model_dir: Path | str | None = None, precision: str | None = None) -> list[IndexEntry]:
    """The bundles that serve some object first (per object and precision) in the lookup dirs."""
    out, seen = [], set()
    for d in model_dirs(model_dir):
        for e in dir_index(d)[0]:
            new = {(o, e.precision) for o in e.obj_ids} - seen
            if new and precision in (None, e.precision):
                seen |= new
                out.append(e)
    return out


def check_precision(precision: str) -> str:
    """precision itself when it is one of PRECISIONS, else a SixdError naming them."""
    if precision not in PRECISIONS:
        raise SixdError(f"unknown precision {precision!r}: use one of {', '.join(PRECISIONS)}")
    return precision


def find_bundle(obj_id: int, precision: str | None = None, model_dir: Path | str | None = None) -> Path:
    """The bundle folder for a BOP object id: the first lookup dir that has a bundle serving it [of
    that precision] wins, and its fp32 bundle when it holds both and no precision is asked for."""
    if precision is not None:
        check_precision(precision)
    for d in model_dirs(model_dir):
        here = [e for e in dir_index(d)[0] if obj_id in e.obj_ids and precision in (None, e.precision)]
        if here:
            return min(here, key=lambda e: e.precision != "fp32").path
    int8 = precision == "int8"
    hint = "build one with `sixd quantize BUNDLE --out DIR --data SYNTH` and pass --model-dir" if int8 \
        else "pass a bundle folder (--model / --model-dir) or set SIXD_MODEL_DIR"
    raise SixdError(f"no {'int8 ' if int8 else ''}model bundle for object {obj_name(obj_id)} ({obj_id}) in "
                    f"{[str(d) for d in model_dirs(model_dir)]}: {hint}")


def list_detectors(model_dir: Path | str | None = None) -> list[IndexEntry]:
    """Every readable detector bundle in the lookup dirs, in lookup order."""
    return [e for d in model_dirs(model_dir) for e in detector_index(d)]


def find_detector(model_dir: Path | str | None = None, obj_id: int | None = None,
                  precision: str | None = None) -> Path:
    """The detector bundle folder found with no path given: the first lookup dir (the given dir,
    $SIXD_MODEL_DIR, the shipped dir) that has a detector [finding object obj_id] [of that
    precision] wins, and its fp32 detector when it holds both and no precision is asked for."""
    if precision is not None:
        check_precision(precision)
    for d in model_dirs(model_dir):
        here = [e for e in detector_index(d) if (obj_id is None or obj_id in e.obj_ids)
                and precision in (None, e.precision)]
        if here:
            return min(here, key=lambda e: e.precision != "fp32").path
    what = "" if obj_id is None else f" for object {obj_name(obj_id)} ({obj_id})"
    if precision == "int8":
        raise SixdError(f"no int8 detector is installed{what} (no int8 detector bundle in "
                        f"{[str(d) for d in model_dirs(model_dir)]}): build one with `sixd quantize DETECTOR "
                        "--out DIR --data SYNTH` and pass --model-dir, or leave out --int8")
    raise SixdError(f"no detector is installed{what} (no detector bundle in "
                    f"{[str(d) for d in model_dirs(model_dir)]}): pass --model-dir with one from "
                    "`sixd export-detector`, or set SIXD_MODEL_DIR")


def resolve_bundle(spec: str | int | Path, precision: str | None = None,
                   model_dir: Path | str | None = None) -> tuple[Path, int | None]:
    """(bundle folder, BOP object id or None): a Path or a string with a path separator is a folder,
    taken as it is (id None); anything else is an object name / id (`duck`, `9`, `obj_000009`)
    looked up with find_bundle, so a folder named like an object in the working directory never
    changes which bundle an object gets."""
    from .objects import resolve_obj
    if isinstance(spec, Path) or os.sep in str(spec) or (os.altsep and os.altsep in str(spec)):
        return Path(spec), None
    try:
        oid = resolve_obj(spec)
    except SixdError as e:
        raise SixdError(f"{e}; for a bundle folder give its path (./{spec})") from None
    return find_bundle(oid, precision, model_dir), oid


def bundle_path(spec: str | int | Path, precision: str | None = None, model_dir: Path | str | None = None) -> Path:
    """The bundle folder of resolve_bundle."""
    return resolve_bundle(spec, precision, model_dir)[0]


def configure_bundle(path: Path | str, *, views: int | None = None, default_mode: str | None = None,
                     translation: str | None = None, accuracy: dict | None = None,
                     diffusion_views: int | None = None, steps: int | None = None,
                     refine: bool | None = None, edges: dict | None = None) -> Manifest:
    """Change a bundle's runtime choices in its manifest, in place: the heatmap path's test-time views,
    the diffusion path's views and DDIM steps, the default mode, the translation, the accuracy record,
    the edge refinement's record (`edges`, its meshes already in the folder; it refines unless refine
    is False) and whether the refinement runs by default (None: kept). The graphs and meshes are
    checked (sha256) and kept; the result is validated as any manifest is."""
    for v in (views, diffusion_views):
        if v is not None:
            check_views(v)
    if steps is not None and (isinstance(steps, bool) or not isinstance(steps, int) or steps < 1):
        raise SixdError(f"--steps {steps}: DDIM steps must be a whole number of at least 1")
    if default_mode is not None and default_mode not in MODES:
        raise SixdError(f"default mode {default_mode!r}: use {' or '.join(MODES)}")
    if translation is not None and translation not in TRANSLATIONS:
        raise SixdError(f"translation {translation!r}: use one of {', '.join(TRANSLATIONS)}")
    b = load_bundle(path)
    d = json.loads(b.manifest.to_json())
    if translation not in (None, "pnp") and not b.manifest.model_config.get("size_head"):
        raise SixdError(f"bundle {path}: translation {translation!r} needs a size head, which this network has not")
    if edges is not None:
        d["edges"] = {**edges, "refine": refine is not False}
    if refine is not None and not d.get("edges"):
        raise SixdError(f"bundle {path} has no edge models: add them with `sixd configure {path} --edge-models "
                        "MODELS_DIR` first")
    if steps is not None and steps > d["diffusion"]["K"]:
        raise SixdError(f"--steps {steps}: more DDIM steps than the schedule's K = {d['diffusion']['K']}")
    changed = {k: v for k, v in (("views", views), ("diffusion_views", diffusion_views), ("default_mode", default_mode),
                                 ("translation", translation)) if v is not None}
    d.update(changed)
    if steps is not None:
        d["diffusion"]["ddim_steps"] = changed["ddim_steps"] = steps
    if edges is not None:
        changed["edges"] = f"{len(edges['models'])} meshes"
    if refine is not None:
        d["edges"]["refine"] = changed["refine"] = bool(refine)
    if accuracy is not None:
        d["accuracy"] = accuracy
        changed["accuracy"] = "replaced"
    if changed:                              # provenance: what `sixd configure` changed, in order
        d["recipe"] = {**d.get("recipe", {}), "configured": [*d.get("recipe", {}).get("configured", []), changed]}
    m = Manifest.from_json(json.dumps(d), str(path))
    for e in m.edges.get("models", {}).values() if edges is not None else ():
        _check_member(Path(path), e["file"], e["sha256"], True, f"edge model {e['file']}",
                      "write the mesh into the bundle first")
    (Path(path) / MANIFEST).write_text(m.to_json())
    clear_index()
    return m


def upgrade_bundle(path: Path | str) -> Path:
    """Rewrite a version-1 bundle's manifest as version 2, in place (the graphs are kept)."""
    path = Path(path)
    mf = path / MANIFEST
    try:
        d = json.loads(mf.read_text())
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as e:
        raise SixdError(f"bundle {path}: cannot read {MANIFEST} ({e.__class__.__name__})")
    if not isinstance(d, dict) or d.get("format") != BUNDLE_FORMAT:
        raise SixdError(f"bundle {path}: {MANIFEST} is not a sixd bundle manifest")
    if d.get("version") == BUNDLE_VERSION:
        return path
    if d.get("version") != 1:
        raise SixdError(f"bundle {path}: manifest version {d.get('version')!r} cannot be upgraded")
    m = Manifest.from_json(json.dumps(upgrade_v1(d)), str(path))
    mf.write_text(m.to_json())
    clear_index()
    return path
