"""BOP file IO: dataset roots, detections, and the results CSV.

Formats follow bop_toolkit ``docs/bop_datasets_format.md`` (Hodan et al., BOP benchmark):

- Dataset root: ``camera.json``, ``models/models_info.json`` + ``models/obj_XXXXXX.ply`` (mm),
  ``<split>/SCENE/{rgb/IM.png, scene_camera.json, scene_gt.json}``, ``test_targets_bop19.json``.
- Detections: the BOP'22 list ``[{scene_id, image_id, category_id, score, bbox [x,y,w,h], time?,
  segmentation?}]`` or the CDPN / GDR-Net / ZebraPose dict ``{"scene/im": [{obj_id, bbox_est
  [x,y,w,h], score, time?}]}``; both load into ``{(scene_id, im_id): [Detection, ...]}``.
- Results CSV: header ``scene_id,im_id,obj_id,score,R,t,time``; R is 9 values row-major, t is 3
  values in mm, both space-separated; ``time`` (s) is the same for every row of one image.

All user-facing failures raise :class:`SixdError` naming the file (and line where there is one).
"""
from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Mapping, Sequence

import numpy as np

from .errors import SixdError

RESULTS_HEADER = "scene_id,im_id,obj_id,score,R,t,time"
IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".tif")

ImageKey = tuple[int, int]  # (scene_id, im_id)


# --------------------------------------------------------------------------- records
@dataclass(frozen=True)
class Detection:
    """One 2D detection. bbox = (x, y, w, h) in image px; time: detector time of the image (s)."""

    obj_id: int
    bbox: tuple[float, float, float, float]
    score: float
    time: float | None = None


@dataclass(frozen=True)
class Target:
    """One BOP'19 target: ``inst_count`` visible instances of ``obj_id`` in image (scene, im)."""

    scene_id: int
    im_id: int
    obj_id: int
    inst_count: int


@dataclass(frozen=True)
class GtPose:
    """A ground-truth instance: x_cam = R @ x_model + t, R (3, 3), t (3,) in mm."""

    obj_id: int
    R: np.ndarray
    t: np.ndarray


@dataclass
class Estimate:
    """One results-CSV row: pose of ``obj_id`` in image (scene, im); R (3, 3), t (3,) mm, time s."""

    scene_id: int
    im_id: int
    obj_id: int
    score: float
    R: np.ndarray
    t: np.ndarray
    time: float = -1.0


@dataclass(frozen=True)
class ObjectInfo:
    """models_info.json entry. diameter in mm; symmetries_discrete: (4, 4) model->model, t in mm."""

    obj_id: int
    diameter: float
    symmetries_discrete: tuple[np.ndarray, ...] = ()
    symmetries_continuous: tuple[dict, ...] = ()

    @property
    def symmetric(self) -> bool:
        """True when the object has any symmetry (then ADD-S is its ADD(-S) error)."""
        return bool(self.symmetries_discrete or self.symmetries_continuous)


# --------------------------------------------------------------------------- JSON helpers
def read_json(path: str | Path, what: str = "JSON file"):
    """Parsed JSON of ``path``; SixdError naming the file when it is missing or invalid."""
    path = Path(path)
    if not path.is_file():
        raise SixdError(f"{what} not found: {path}")
    try:
        with open(path, encoding="utf-8") as f:
            return json.load(f)
    except json.JSONDecodeError as e:
        raise SixdError(f"{path}:{e.lineno}: invalid JSON ({e.msg}, column {e.colno})") from None
    except (OSError, UnicodeDecodeError) as e:
        raise SixdError(f"cannot read {what} {path}: {e}") from None


def _floats(values, n: int, where: str, name: str) -> np.ndarray:
    try:
        arr = np.asarray(values, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise SixdError(f"{where}: {name} must be {n} numbers, got {values!r}") from None
    if arr.size != n or not np.all(np.isfinite(arr)):
        raise SixdError(f"{where}: {name} must be {n} finite numbers, got {values!r}")
    return arr


def _int_key(key, where: str) -> int:
    try:
        return int(key)
    except (TypeError, ValueError):
        raise SixdError(f"{where}: expected an integer id, got {key!r}") from None


# --------------------------------------------------------------------------- cameras
def camera_from_dict(d, im_id: int | None = None, source: str = "camera") -> np.ndarray:
    """K (3, 3) float64 from any of the camera JSON shapes :func:`load_camera` accepts."""
    if isinstance(d, list):
        arr = np.asarray(d, dtype=np.float64) if d else np.zeros(0)
        if arr.size == 9:
            return _check_K(arr.reshape(3, 3), source)
        raise SixdError(f"{source}: a camera given as a list must be 9 numbers (K row-major)")
    if not isinstance(d, dict):
        raise SixdError(f"{source}: not a camera description (expected a JSON object)")
    if "cam_K" in d:  # one scene_camera.json entry
        return _check_K(_floats(d["cam_K"], 9, source, "cam_K").reshape(3, 3), source)
    if "K" in d:  # happypose-style {"K": [[...], [...], [...]], "resolution": [h, w]}
        return _check_K(_floats(d["K"], 9, source, "K").reshape(3, 3), source)
    if all(k in d for k in ("fx", "fy", "cx", "cy")):  # BOP camera.json
        try:
            fx, fy, cx, cy = (float(d[k]) for k in ("fx", "fy", "cx", "cy"))
        except (TypeError, ValueError):
            raise SixdError(f"{source}: fx, fy, cx, cy must be numbers") from None
        return _check_K(np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], np.float64), source)
    # a whole scene_camera.json: {"im_id": {"cam_K": ...}}
    entries = {k: v for k, v in d.items() if isinstance(v, dict) and "cam_K" in v}
    if entries and len(entries) == len(d):
        if im_id is not None:
            key = str(int(im_id))
            if key not in entries:
                raise SixdError(f"{source}: no entry for image {im_id} "
                                f"({len(entries)} images, e.g. {', '.join(list(entries)[:5])})")
            return camera_from_dict(entries[key], None, f"{source} image {key}")
        Ks = [camera_from_dict(v, None, f"{source} image {k}") for k, v in entries.items()]
        if all(np.allclose(K, Ks[0]) for K in Ks):
            return Ks[0]
        raise SixdError(f"{source}: intrinsics differ between images; give the image id")
    raise SixdError(f"{source}: no intrinsics found (expected fx/fy/cx/cy, cam_K, K, "
                    "or a scene_camera.json mapping image ids to {cam_K})")


def _check_K(K: np.ndarray, source: str) -> np.ndarray:
    if not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0 or not np.allclose(K[2], [0, 0, 1]):
        raise SixdError(f"{source}: invalid intrinsics K={K.tolist()} "
                        "(need fx, fy > 0 and last row 0 0 1)")
    return K


def load_camera(path: str | Path, im_id: int | None = None) -> np.ndarray:
    """K (3, 3) float64 from a BOP ``camera.json`` ({fx, fy, cx, cy, ...}), one scene_camera entry
    ({cam_K, ...}), a whole ``scene_camera.json`` (pass ``im_id`` when intrinsics differ), a
    {"K": 3x3} object or a plain list of 9 numbers."""
    return camera_from_dict(read_json(path, "camera file"), im_id, str(path))


def load_scene_camera(path: str | Path) -> dict[int, np.ndarray]:
    """{im_id: K (3, 3)} of a BOP scene_camera.json."""
    data = read_json(path, "scene_camera.json")
    if not isinstance(data, dict):
        raise SixdError(f"{path}: expected an object mapping image ids to {{cam_K, ...}}")
    return {_int_key(k, str(path)): camera_from_dict(v, None, f"{path} image {k}")
            for k, v in data.items()}


# --------------------------------------------------------------------------- models
def load_models_info(path: str | Path) -> dict[int, ObjectInfo]:
    """{obj_id: ObjectInfo} of a BOP models_info.json (diameter mm, symmetries)."""
    data = read_json(path, "models_info.json")
    if not isinstance(data, dict):
        raise SixdError(f"{path}: expected an object mapping object ids to model info")
    out: dict[int, ObjectInfo] = {}
    for k, v in data.items():
        obj_id = _int_key(k, str(path))
        where = f"{path} object {obj_id}"
        if not isinstance(v, dict) or "diameter" not in v:
            raise SixdError(f"{where}: missing 'diameter'")
        try:
            diameter = float(v["diameter"])
        except (TypeError, ValueError):
            raise SixdError(f"{where}: diameter must be a number") from None
        if not (diameter > 0 and math.isfinite(diameter)):
            raise SixdError(f"{where}: diameter must be positive, got {v['diameter']!r}")
        syms = tuple(_floats(s, 16, where, "symmetries_discrete entry").reshape(4, 4)
                     for s in v.get("symmetries_discrete", []) or [])
        cont = []
        for s in v.get("symmetries_continuous", []) or []:
            if not isinstance(s, dict) or "axis" not in s:
                raise SixdError(f"{where}: symmetries_continuous entries need 'axis' and 'offset'")
            cont.append({"axis": _floats(s["axis"], 3, where, "axis"),
                         "offset": _floats(s.get("offset", [0, 0, 0]), 3, where, "offset")})
        out[obj_id] = ObjectInfo(obj_id, diameter, syms, tuple(cont))
    return out


def subsample_points(pts: np.ndarray, max_points: int | None) -> np.ndarray:
    """Deterministic subsample: ``max_points`` rows evenly spaced in file order (all if fewer)."""
    if max_points is None or len(pts) <= max_points:
        return pts
    if max_points < 1:
        raise SixdError(f"max_points must be >= 1, got {max_points}")
    idx = np.unique(np.linspace(0, len(pts) - 1, int(max_points)).round().astype(np.int64))
    return pts[idx]


def load_model_points(path: str | Path, max_points: int | None = None) -> np.ndarray:
    """Vertices (N, 3) float64 in mm of a model file (PLY, OBJ, ...), optionally subsampled."""
    import trimesh

    path = Path(path)
    if not path.is_file():
        raise SixdError(f"model file not found: {path}")
    try:
        geom = trimesh.load(str(path), process=False)
    except Exception as e:  # trimesh raises many types for broken files
        raise SixdError(f"cannot read model {path}: {e}") from None
    if isinstance(geom, trimesh.Scene):
        parts = [np.asarray(g.vertices) for g in geom.geometry.values() if hasattr(g, "vertices")]
        verts = np.concatenate(parts) if parts else np.zeros((0, 3))
    else:
        verts = np.asarray(getattr(geom, "vertices", np.zeros((0, 3))))
    verts = np.asarray(verts, dtype=np.float64).reshape(-1, 3)
    if len(verts) == 0:
        raise SixdError(f"model {path} has no vertices")
    return subsample_points(verts, max_points)


# --------------------------------------------------------------------------- GT and targets
def load_scene_gt(path: str | Path) -> dict[int, list[GtPose]]:
    """{im_id: [GtPose, ...]} of a BOP scene_gt.json (R row-major, t mm)."""
    data = read_json(path, "scene_gt.json")
    if not isinstance(data, dict):
        raise SixdError(f"{path}: expected an object mapping image ids to GT lists")
    out: dict[int, list[GtPose]] = {}
    for k, insts in data.items():
        im_id = _int_key(k, str(path))
        where = f"{path} image {im_id}"
        if not isinstance(insts, list):
            raise SixdError(f"{where}: expected a list of instances")
        poses = []
        for i, g in enumerate(insts):
            if not isinstance(g, dict) or not {"obj_id", "cam_R_m2c", "cam_t_m2c"} <= set(g):
                raise SixdError(f"{where} instance {i}: needs obj_id, cam_R_m2c, cam_t_m2c")
            poses.append(GtPose(_int_key(g["obj_id"], where),
                                _floats(g["cam_R_m2c"], 9, where, "cam_R_m2c").reshape(3, 3),
                                _floats(g["cam_t_m2c"], 3, where, "cam_t_m2c")))
        out[im_id] = poses
    return out


def load_targets(path: str | Path) -> list[Target]:
    """Targets of a BOP'19 targets file ([{scene_id, im_id, obj_id, inst_count}]), file order."""
    data = read_json(path, "targets file")
    if not isinstance(data, list):
        raise SixdError(f"{path}: expected a list of {{scene_id, im_id, obj_id, inst_count}}")
    out = []
    for i, t in enumerate(data):
        where = f"{path} entry {i}"
        if not isinstance(t, dict) or not {"scene_id", "im_id", "obj_id"} <= set(t):
            raise SixdError(f"{where}: needs scene_id, im_id, obj_id (and inst_count)")
        n = _int_key(t.get("inst_count", 1), where)
        if n < 1:
            raise SixdError(f"{where}: inst_count must be >= 1, got {n}")
        out.append(Target(_int_key(t["scene_id"], where), _int_key(t["im_id"], where),
                          _int_key(t["obj_id"], where), n))
    return out


# --------------------------------------------------------------------------- dataset root
class BopDataset:
    """A BOP dataset root. Files are read lazily and cached.

    >>> ds = BopDataset("../shared/data/lmo")
    >>> ds.image_path(2, 3), ds.K(2, 3), ds.gt(2, 3), ds.models_info[9].diameter
    """

    def __init__(self, root: str | Path, split: str = "test"):
        self.root = Path(root)
        self.split = split
        if not self.root.is_dir():
            raise SixdError(f"dataset root not found: {self.root}")
        if not (self.root / split).is_dir():
            raise SixdError(f"{self.root} is not a BOP dataset root: no '{split}/' folder")
        self._models_info: dict[int, ObjectInfo] | None = None
        self._scene_gt: dict[int, dict[int, list[GtPose]] | None] = {}
        self._scene_cam: dict[int, dict[int, np.ndarray] | None] = {}
        self._images: dict[int, dict[int, Path]] = {}
        self._points: dict[tuple[int, int | None], np.ndarray] = {}
        self._camera_K: np.ndarray | None = None

    # paths
    @property
    def default_targets_path(self) -> Path:
        return self.root / "test_targets_bop19.json"

    @property
    def models_dir(self) -> Path:
        return self.root / "models"

    def scene_dir(self, scene_id: int) -> Path:
        return self.root / self.split / f"{int(scene_id):06d}"

    def model_path(self, obj_id: int) -> Path:
        return self.models_dir / f"obj_{int(obj_id):06d}.ply"

    # models
    @property
    def models_info(self) -> dict[int, ObjectInfo]:
        if self._models_info is None:
            self._models_info = load_models_info(self.models_dir / "models_info.json")
        return self._models_info

    def object_info(self, obj_id: int) -> ObjectInfo:
        info = self.models_info.get(int(obj_id))
        if info is None:
            raise SixdError(f"object {obj_id} is not in {self.models_dir / 'models_info.json'} "
                            f"(objects: {', '.join(map(str, sorted(self.models_info)))})")
        return info

    def model_points(self, obj_id: int, max_points: int | None = None) -> np.ndarray:
        """Model vertices (N, 3) mm of ``obj_id``; cached per (obj, max_points)."""
        key = (int(obj_id), max_points)
        if key not in self._points:
            full = self._points.get((int(obj_id), None))
            if full is None:
                full = load_model_points(self.model_path(obj_id))
                self._points[(int(obj_id), None)] = full
            self._points[key] = subsample_points(full, max_points)
        return self._points[key]

    # scenes and images
    def scene_ids(self) -> list[int]:
        return sorted(int(p.name) for p in (self.root / self.split).iterdir()
                      if p.is_dir() and p.name.isdigit())

    def _image_index(self, scene_id: int) -> dict[int, Path]:
        scene_id = int(scene_id)
        if scene_id not in self._images:
            index: dict[int, Path] = {}
            rgb = self.scene_dir(scene_id) / "rgb"
            if rgb.is_dir():
                for p in rgb.iterdir():
                    if p.suffix.lower() in IMAGE_EXTS and p.stem.isdigit():
                        index[int(p.stem)] = p
            self._images[scene_id] = index
        return self._images[scene_id]

    def image_ids(self, scene_id: int) -> list[int]:
        """Ids of the images present on disk in ``SCENE/rgb``."""
        return sorted(self._image_index(scene_id))

    def has_image(self, scene_id: int, im_id: int) -> bool:
        return int(im_id) in self._image_index(scene_id)

    def image_path(self, scene_id: int, im_id: int) -> Path:
        p = self._image_index(scene_id).get(int(im_id))
        if p is None:
            raise SixdError(f"image {im_id} of scene {scene_id} not found in "
                            f"{self.scene_dir(scene_id) / 'rgb'}")
        return p

    # cameras
    @property
    def camera_K(self) -> np.ndarray | None:
        """K of the root's camera.json, or None when there is none."""
        if self._camera_K is None and (self.root / "camera.json").is_file():
            self._camera_K = load_camera(self.root / "camera.json")
        return self._camera_K

    def K(self, scene_id: int, im_id: int) -> np.ndarray:
        """K (3, 3) of one image: its scene_camera.json entry, else the root's camera.json."""
        scene_id = int(scene_id)
        if scene_id not in self._scene_cam:
            p = self.scene_dir(scene_id) / "scene_camera.json"
            self._scene_cam[scene_id] = load_scene_camera(p) if p.is_file() else None
        cams = self._scene_cam[scene_id]
        if cams is not None and int(im_id) in cams:
            return cams[int(im_id)]
        if self.camera_K is not None:
            return self.camera_K
        raise SixdError(f"no intrinsics for image {im_id} of scene {scene_id}: not in "
                        f"{self.scene_dir(scene_id) / 'scene_camera.json'} and no camera.json")

    # ground truth
    def _gt_scene(self, scene_id: int) -> dict[int, list[GtPose]] | None:
        scene_id = int(scene_id)
        if scene_id not in self._scene_gt:
            p = self.scene_dir(scene_id) / "scene_gt.json"
            self._scene_gt[scene_id] = load_scene_gt(p) if p.is_file() else None
        return self._scene_gt[scene_id]

    def has_gt(self, scene_id: int, im_id: int) -> bool:
        gt = self._gt_scene(scene_id)
        return gt is not None and int(im_id) in gt

    def gt(self, scene_id: int, im_id: int, obj_id: int | None = None) -> list[GtPose]:
        """GT instances of an image (of ``obj_id`` only if given); [] when there is no GT."""
        gt = self._gt_scene(scene_id)
        poses = [] if gt is None else gt.get(int(im_id), [])
        return [g for g in poses if obj_id is None or g.obj_id == int(obj_id)]

    # targets
    def targets(self, path: str | Path | None = None) -> list[Target]:
        """Targets of ``path`` (default: the root's test_targets_bop19.json)."""
        p = Path(path) if path is not None else self.default_targets_path
        if path is None and not p.is_file():
            raise SixdError(f"no targets file {p}; pass one with --targets")
        return load_targets(p)


# --------------------------------------------------------------------------- detections
def _parse_detection(d, where: str, obj_key: str, bbox_keys: Sequence[str]) -> Detection:
    if not isinstance(d, dict):
        raise SixdError(f"{where}: expected an object")
    if obj_key not in d or "score" not in d:
        raise SixdError(f"{where}: needs '{obj_key}' and 'score'")
    bbox = next((d[k] for k in bbox_keys if k in d), None)
    if bbox is None:
        raise SixdError(f"{where}: needs a box ({' or '.join(bbox_keys)}, [x, y, w, h] px)")
    box = _floats(bbox, 4, where, "bbox [x, y, w, h]")
    try:
        score = float(d["score"])
        time = None if d.get("time") is None else float(d["time"])
    except (TypeError, ValueError):
        raise SixdError(f"{where}: score and time must be numbers") from None
    return Detection(_int_key(d[obj_key], where), tuple(float(x) for x in box), score, time)


def load_detections(path: str | Path) -> dict[ImageKey, list[Detection]]:
    """{(scene_id, im_id): [Detection, ...] sorted by decreasing score} of a detections file.

    Accepts the BOP'22 list (scene_id, image_id, category_id, score, bbox, time?, segmentation?)
    and the CDPN / GDR-Net / ZebraPose dict ("scene/im" -> [{obj_id, bbox_est, score, time?}]).
    Masks are not kept.
    """
    data = read_json(path, "detections file")
    out: dict[ImageKey, list[Detection]] = {}
    if isinstance(data, list):
        for i, d in enumerate(data):
            where = f"{path} entry {i}"
            if not isinstance(d, dict) or "scene_id" not in d or "image_id" not in d:
                raise SixdError(f"{where}: BOP'22 detections need scene_id, image_id, "
                                "category_id, score, bbox")
            det = _parse_detection(d, where, "category_id", ("bbox",))
            key = (_int_key(d["scene_id"], where), _int_key(d["image_id"], where))
            out.setdefault(key, []).append(det)
    elif isinstance(data, dict):
        for k, dets in data.items():
            where = f"{path} key {k!r}"
            parts = str(k).replace("\\", "/").split("/")
            if len(parts) != 2:
                raise SixdError(f"{where}: keys must be 'scene_id/im_id'")
            key = (_int_key(parts[0], where), _int_key(parts[1], where))
            if not isinstance(dets, list):
                raise SixdError(f"{where}: expected a list of detections")
            for i, d in enumerate(dets):
                det = _parse_detection(d, f"{where} item {i}", "obj_id", ("bbox_est", "bbox"))
                out.setdefault(key, []).append(det)
    else:
        raise SixdError(f"{path}: detections must be a BOP'22 list or a 'scene/im' dict")
    for dets in out.values():
        dets.sort(key=lambda d: -d.score)  # stable: file order among equal scores
    return out


def top_detections(detections: Mapping[ImageKey, list[Detection]], scene_id: int, im_id: int,
                   obj_id: int, n: int) -> list[Detection]:
    """The ``n`` highest-scoring detections of ``obj_id`` in image (scene, im) (maybe fewer)."""
    dets = detections.get((int(scene_id), int(im_id)), [])
    return sorted((d for d in dets if d.obj_id == int(obj_id)), key=lambda d: -d.score)[:n]


@dataclass
class DetectionCheck:
    """How a detections file lines up with a target list (see :func:`check_detections`)."""

    n_detections: int
    unknown_images: list[ImageKey] = field(default_factory=list)
    unknown_objects: dict[int, int] = field(default_factory=dict)  # obj_id -> count
    targets_without_detection: list[Target] = field(default_factory=list)

    def messages(self) -> list[str]:
        """One line per problem, for the user."""
        msgs = []
        if self.unknown_objects:
            ids = ", ".join(f"{o} ({n}x)" for o, n in sorted(self.unknown_objects.items()))
            msgs.append(f"ignored detections of objects not in models_info.json: {ids}")
        if self.unknown_images:
            eg = ", ".join(f"{s}/{i}" for s, i in self.unknown_images[:3])
            msgs.append(f"ignored detections in {len(self.unknown_images)} images that are not "
                        f"in the targets (e.g. {eg})")
        if self.targets_without_detection:
            msgs.append(f"{len(self.targets_without_detection)} targets have no detection of "
                        "their object (they count as failures)")
        return msgs


def check_detections(detections: Mapping[ImageKey, list[Detection]], targets: Sequence[Target],
                     known_obj_ids: Iterable[int] | None = None,
                     source: str = "detections") -> DetectionCheck:
    """Compare detections with targets. Raises SixdError when no detection lies in any target
    image (a detections file of another dataset or split); otherwise returns the problems."""
    known = None if known_obj_ids is None else set(int(o) for o in known_obj_ids)
    target_images = {(t.scene_id, t.im_id) for t in targets}
    n = sum(len(v) for v in detections.values())
    check = DetectionCheck(n)
    check.unknown_images = sorted(k for k in detections if k not in target_images)
    if known is not None:
        for dets in detections.values():
            for d in dets:
                if d.obj_id not in known:
                    check.unknown_objects[d.obj_id] = check.unknown_objects.get(d.obj_id, 0) + 1
    if targets and n and len(check.unknown_images) == len(detections):
        eg_d = ", ".join(f"{s}/{i}" for s, i in sorted(detections)[:3])
        eg_t = ", ".join(f"{t.scene_id}/{t.im_id}" for t in targets[:3])
        raise SixdError(f"{source}: no detection lies in a target image (detections for "
                        f"{eg_d}..., targets for {eg_t}...): wrong dataset or split?")
    have = {(k[0], k[1], d.obj_id) for k, dets in detections.items() for d in dets}
    check.targets_without_detection = [t for t in targets
                                       if (t.scene_id, t.im_id, t.obj_id) not in have]
    return check


# --------------------------------------------------------------------------- results CSV
def _fmt(x: float) -> str:
    return repr(float(x))  # shortest string that round-trips exactly


def format_results_row(scene_id: int, im_id: int, obj_id: int, score: float, R, t,
                       time: float) -> str:
    """One results-CSV line (with newline). R (3, 3) row-major, t (3,) mm, time s."""
    R = np.asarray(R, dtype=np.float64).reshape(9)
    t = np.asarray(t, dtype=np.float64).reshape(3)
    return (f"{int(scene_id)},{int(im_id)},{int(obj_id)},{_fmt(score)},"
            f"{' '.join(map(_fmt, R))},{' '.join(map(_fmt, t))},{_fmt(time)}\n")


def _parse_row(line: str, where: str) -> Estimate:
    parts = line.strip().split(",")
    if len(parts) != 7:
        raise SixdError(f"{where}: malformed results row: expected 7 comma-separated fields "
                        f"({RESULTS_HEADER}), got {len(parts)}: {line.strip()[:80]!r}")
    try:
        scene_id, im_id, obj_id = (int(p) for p in parts[:3])
        score = float(parts[3])
        R = np.array(parts[4].split(), dtype=np.float64)
        t = np.array(parts[5].split(), dtype=np.float64)
        time = float(parts[6])
    except ValueError:
        raise SixdError(f"{where}: malformed results row: non-numeric field in "
                        f"{line.strip()[:80]!r}") from None
    if R.size != 9 or t.size != 3:
        raise SixdError(f"{where}: malformed results row: R needs 9 values and t 3, "
                        f"got {R.size} and {t.size}")
    if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t)) and math.isfinite(score)
            and math.isfinite(time)):
        raise SixdError(f"{where}: malformed results row: non-finite value")
    return Estimate(scene_id, im_id, obj_id, score, R.reshape(3, 3), t, time)


def _parse_results_lines(lines: Sequence[str], path: Path,
                          check_times: bool) -> list[tuple[int, Estimate]]:
    """(0-based line index, Estimate) of every row; lines[0] must be the header."""
    if not lines or lines[0].strip().replace(" ", "") != RESULTS_HEADER:
        got = lines[0].strip()[:80] if lines else "an empty file"
        raise SixdError(f"{path}:1: expected the header '{RESULTS_HEADER}', got {got!r}")
    out: list[tuple[int, Estimate]] = []
    times: dict[ImageKey, tuple[float, int]] = {}
    for idx in range(1, len(lines)):
        line = lines[idx]
        if not line.strip():
            continue
        lineno = idx + 1
        est = _parse_row(line, f"{path}:{lineno}")
        if check_times:
            key = (est.scene_id, est.im_id)
            first = times.setdefault(key, (est.time, lineno))
            if first[0] != est.time:
                raise SixdError(f"{path}:{lineno}: time {est.time} differs from {first[0]} on "
                                f"line {first[1]}; all rows of image {key[0]}/{key[1]} must "
                                "share one time")
        out.append((idx, est))
    return out


def read_results(path: str | Path, check_times: bool = True) -> list[Estimate]:
    """Estimates of a BOP results CSV, in file order. SixdError names file and line of a
    malformed row (and, with ``check_times``, of a time differing within one image)."""
    path = Path(path)
    if not path.is_file():
        raise SixdError(f"results file not found: {path}")
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise SixdError(f"cannot read results file {path}: {e}") from None
    return [e for _, e in _parse_results_lines(text.splitlines(), path, check_times)]


PROGRESS_MAGIC = "sixd-results-progress v1"


def progress_path(path: str | Path) -> Path:
    """The progress journal kept beside a results CSV while a run is unfinished."""
    path = Path(path)
    return path.with_name(path.name + ".progress")


class ResultsWriter:
    """Appends rows to a BOP results CSV, one image at a time, crash-safe.

    :meth:`write_image` writes all rows of one image with one unbuffered write, fsyncs, then
    appends ``scene im n_rows end_byte`` to a progress journal (``RESULTS.csv.progress``) and
    fsyncs that. A run killed at any moment thus leaves a journal naming only images whose rows
    are all on disk.

    ``resume=True`` continues an existing file: the CSV is cut back to the end of the last
    journaled image (dropping a half-written line and any rows of an unfinished image, which is
    then redone) and :attr:`done` holds the (scene_id, im_id) to skip, including images that got
    no rows (no detection, failed poses). Without a journal (a file from elsewhere, or after
    :meth:`finish`) text after the last newline is cut off together with the other rows of its
    image, and images with rows are done. :attr:`repaired` says what was cut. Without ``resume``
    an existing non-empty file is an error unless ``overwrite=True``. Call :meth:`finish` when
    the run has covered every image: it removes the journal, leaving the plain BOP CSV.
    """

    def __init__(self, path: str | Path, resume: bool = False, overwrite: bool = False):
        self.path = Path(path)
        self.progress_path = progress_path(self.path)
        self.done: set[ImageKey] = set()
        self.n_rows_existing = 0  # rows kept from an earlier run
        self.repaired: str | None = None  # what resume cut off, for the user
        exists = self.path.is_file() and self.path.stat().st_size > 0
        if exists and not resume and not overwrite:
            raise SixdError(f"results file {self.path} exists; pass --resume to continue it "
                            "or remove it")
        if not self.path.parent.is_dir():
            raise SixdError(f"folder of results file does not exist: {self.path.parent}")
        journal: list[tuple[ImageKey, int, int]] = []
        if exists and resume:
            journal = self._repair()
        else:
            self._truncate(0)
            self._append(self.path, (RESULTS_HEADER + "\n").encode())
        self._size = self.path.stat().st_size
        # (re)write the journal so that it matches the CSV as it is now
        text = PROGRESS_MAGIC + "\n" + "".join(
            f"{s} {i} {n} {end}\n" for (s, i), n, end in journal)
        tmp = self.progress_path.with_name(self.progress_path.name + ".tmp")
        tmp.write_text(text, encoding="utf-8")
        os.replace(tmp, self.progress_path)
        self._journal = open(self.progress_path, "ab", buffering=0)
        self._f = open(self.path, "ab", buffering=0)

    # -- resume
    def _read_journal(self, csv_size: int):
        """Journal entries [((scene, im), n_rows, end_byte)], or None when absent / invalid."""
        try:
            raw = self.progress_path.read_bytes()
        except OSError:
            return None
        lines = raw[: raw.rfind(b"\n") + 1].decode("utf-8", "replace").split("\n")[:-1]
        if not lines or lines[0] != PROGRESS_MAGIC:
            return None
        out = []
        for ln in lines[1:]:
            try:
                s, i, n, end = (int(x) for x in ln.split())
            except ValueError:
                return None
            out.append(((s, i), n, end))
        if out and out[-1][2] > csv_size:
            return None  # the journal is ahead of the CSV: not this file's journal
        return out

    def _repair(self) -> list[tuple[ImageKey, int, int]]:
        raw = self.path.read_bytes()
        journal = self._read_journal(len(raw))
        if journal is not None:
            end = journal[-1][2] if journal else len((RESULTS_HEADER + "\n").encode())
            lines = raw[:end].decode("utf-8", "replace").split("\n")
            ok = end <= len(raw) and lines[-1] == ""
            if ok:
                rows = _parse_results_lines(lines[:-1], self.path, check_times=True)
                ok = len(rows) == sum(n for _, n, _ in journal)
            if ok:
                if end < len(raw):
                    n_cut = raw[end:].count(b"\n") + (not raw.endswith(b"\n"))
                    self.repaired = (f"cut {n_cut} rows of an unfinished image "
                                     f"({len(raw) - end} bytes) after the last finished image")
                    self._truncate(end)
                self.n_rows_existing = len(rows)
                self.done = {key for key, _, _ in journal}
                return journal
            self.repaired = "ignored a progress journal that does not match the file"
        return self._repair_without_journal(raw)

    def _repair_without_journal(self, raw: bytes) -> list[tuple[ImageKey, int, int]]:
        cut = raw.rfind(b"\n") + 1  # bytes after the last newline are a half-written line
        partial = raw[cut:]
        try:
            lines = raw[:cut].decode("utf-8").split("\n")[:-1]
        except UnicodeDecodeError:
            raise SixdError(f"{self.path}: not a text results file; cannot resume") from None
        note = [self.repaired] if self.repaired else []
        if not lines:  # the header itself was cut: start over
            self._truncate(0)
            self._append(self.path, (RESULTS_HEADER + "\n").encode())
            self.repaired = "; ".join(note + ["dropped a half-written header"])
            return []
        rows = _parse_results_lines(lines, self.path, check_times=True)
        offsets = np.cumsum([0] + [len(ln.encode("utf-8")) + 1 for ln in lines])
        if partial:
            # The image of the half-written line is unfinished. Its id is known only when the
            # scene and image fields are complete (two commas); else assume the last image.
            head = partial.decode("utf-8", "replace").split(",")
            key = None
            if len(head) >= 3:
                try:
                    key = (int(head[0]), int(head[1]))
                except ValueError:
                    key = None
            if key is None and rows:
                key = (rows[-1][1].scene_id, rows[-1][1].im_id)
            keep_bytes, n_drop = cut, 0
            while rows and (rows[-1][1].scene_id, rows[-1][1].im_id) == key:
                keep_bytes = int(offsets[rows[-1][0]])
                rows.pop()
                n_drop += 1
            if key is not None and any((e.scene_id, e.im_id) == key for _, e in rows):
                raise SixdError(f"{self.path}: rows of image {key[0]}/{key[1]} are not "
                                "contiguous; cannot resume safely (remove them by hand)")
            self._truncate(keep_bytes)
            note.append("cut a half-written last line"
                        + (f" and {n_drop} earlier rows of its image" if n_drop else "")
                        + (f"; image {key[0]}/{key[1]} will be redone" if key else ""))
            self.repaired = "; ".join(note)
        self.n_rows_existing = len(rows)
        # rebuild the journal from the rows: per image its row count and last byte
        agg: dict[ImageKey, list[int]] = {}
        for idx, e in rows:
            entry = agg.setdefault((e.scene_id, e.im_id), [0, 0])
            entry[0] += 1
            entry[1] = int(offsets[idx + 1])
        journal = sorted(((k, n, end) for k, (n, end) in agg.items()), key=lambda j: j[2])
        self.done = {k for k, _, _ in journal}
        return journal

    # -- low level
    @staticmethod
    def _append(path: Path, data: bytes) -> None:
        with open(path, "ab", buffering=0) as f:
            ResultsWriter._write_all(f, data)

    @staticmethod
    def _write_all(f, data: bytes) -> None:
        view = memoryview(data)
        while view:
            view = view[f.write(view):]
        os.fsync(f.fileno())

    def _truncate(self, n_bytes: int) -> None:
        with open(self.path, "ab") as f:
            f.truncate(n_bytes)
            f.flush()
            os.fsync(f.fileno())

    # -- API
    def write_image(self, scene_id: int, im_id: int, estimates: Sequence[Estimate],
                    time: float | None = None) -> None:
        """Write all rows of image (scene, im) at once, fsync, and journal it as done.

        ``time`` (s) is written on every row; if None, the estimates' own (equal) time is used.
        An empty ``estimates`` writes no row but still marks the image done.
        """
        key = (int(scene_id), int(im_id))
        if key in self.done:
            raise SixdError(f"{self.path}: image {key[0]}/{key[1]} is already in the results")
        if time is None:
            times = {float(e.time) for e in estimates}
            if len(times) > 1:
                raise SixdError(f"estimates of image {key[0]}/{key[1]} have different times "
                                f"{sorted(times)}; pass one time for the image")
            time = times.pop() if times else -1.0
        rows = []
        for e in estimates:
            if (int(e.scene_id), int(e.im_id)) != key:
                raise SixdError(f"estimate of image {e.scene_id}/{e.im_id} passed for image "
                                f"{key[0]}/{key[1]}")
            rows.append(format_results_row(key[0], key[1], e.obj_id, e.score, e.R, e.t, time))
        data = "".join(rows).encode("utf-8")
        if data:
            self._write_all(self._f, data)
            self._size += len(data)
        self._write_all(self._journal, f"{key[0]} {key[1]} {len(rows)} {self._size}\n".encode())
        self.done.add(key)

    def finish(self) -> None:
        """Close and remove the progress journal: the run covered every image."""
        self.close()
        try:
            self.progress_path.unlink()
        except FileNotFoundError:
            pass

    def close(self) -> None:
        for f in (getattr(self, "_f", None), getattr(self, "_journal", None)):
            if f is not None and not f.closed:
                f.close()

    def __enter__(self) -> "ResultsWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def write_results(path: str | Path, estimates: Sequence[Estimate], overwrite: bool = True) -> None:
    """Write a whole results CSV, grouping rows by image (each image's own time is kept)."""
    groups: dict[ImageKey, list[Estimate]] = {}
    for e in estimates:
        groups.setdefault((int(e.scene_id), int(e.im_id)), []).append(e)
    w = ResultsWriter(path, resume=False, overwrite=overwrite)
    try:
        for (s, i), ests in groups.items():
            w.write_image(s, i, ests)
    finally:
        w.close()
    w.finish()


def object_meta(models_dir: str | Path, obj_id: int) -> dict:
    """Name, diameter (mm), symmetries and 3D box of an object from a BOP models_info.json
    (what a model bundle's manifest records about its object)."""
    from .objects import obj_name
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
