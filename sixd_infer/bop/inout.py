"""BOP dataset IO: records, cameras, models, ground truth, targets and dataset roots.

Formats follow bop_toolkit ``docs/bop_datasets_format.md`` (Hodan et al., BOP benchmark):
a dataset root holds ``camera.json``, ``models/models_info.json`` + ``models/obj_XXXXXX.ply`` (mm),
``<split>/SCENE/{rgb/IM.png, scene_camera.json, scene_gt.json}``, ``test_targets_bop19.json``.
All user-facing failures raise :class:`SixdError` naming the file (and line where there is one).
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np

from ..errors import SixdError

RESULTS_HEADER = "scene_id,im_id,obj_id,score,R,t,time"
IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".tif")

ImageKey = tuple[int, int]  # (scene_id, im_id)



# --------------------------------------------------------------------------- records
@dataclass(frozen=True)
class Rle:
    """A binary mask, run-length encoded as COCO and BOP do: counts alternate 0-runs and 1-runs (the
    first a 0-run, maybe empty) over the pixels in column-major order; height x width px."""

    height: int
    width: int
    counts: tuple[int, ...]

    def decode(self) -> np.ndarray:
        """(height, width) bool."""
        runs = np.asarray(self.counts, np.int64)
        flat = np.repeat(np.arange(len(runs)) % 2 == 1, runs)
        return flat.reshape(self.width, self.height).T

    @classmethod
    def encode(cls, mask: np.ndarray) -> "Rle":
        """From an (H,W) bool mask."""
        flat = np.asarray(mask, bool).T.reshape(-1)
        change = np.flatnonzero(flat[1:] != flat[:-1]) + 1
        bounds = np.concatenate([[0], change, [flat.size]])
        runs = np.diff(bounds).tolist()
        if flat.size and flat[0]:
            runs = [0] + runs
        return cls(int(mask.shape[0]), int(mask.shape[1]), tuple(int(r) for r in runs))


@dataclass(frozen=True)
class Detection:
    """One 2D detection. bbox = (x, y, w, h) in image px; time: detector time of the image (s);
    mask: its visible pixels where the detector gives them (a BOP'22 file's segmentation)."""

    obj_id: int
    bbox: tuple[float, float, float, float]
    score: float
    time: float | None = None
    mask: Rle | None = field(default=None, compare=False, repr=False)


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


def camera_size(path: str | Path) -> tuple[int, int] | None:
    """(width, height) px a camera file states (BOP camera.json width/height, happypose resolution
    [h, w]), or None when it gives none."""
    d = read_json(path, "camera file")
    if not isinstance(d, dict):
        return None
    try:
        if "width" in d and "height" in d:
            return int(d["width"]), int(d["height"])
        if isinstance(d.get("resolution"), list) and len(d["resolution"]) == 2:
            return int(d["resolution"][1]), int(d["resolution"][0])
    except (TypeError, ValueError):
        raise SixdError(f"{path}: width/height must be integers") from None
    return None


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


def _load_geometry(path: str | Path):
    """The trimesh geometry (a Trimesh, PointCloud or Scene) of a model file; SixdError when unreadable."""
    import trimesh

    path = Path(path)
    if not path.is_file():
        raise SixdError(f"model file not found: {path}")
    try:
        return trimesh.load(str(path), process=False)
    except Exception as e:  # trimesh raises many types for broken files
        raise SixdError(f"cannot read model {path}: {e}") from None


def load_model_points(path: str | Path, max_points: int | None = None) -> np.ndarray:
    """Vertices (N, 3) float64 in mm of a model file (PLY, OBJ, ...), optionally subsampled."""
    import trimesh

    geom = _load_geometry(path)
    if isinstance(geom, trimesh.Scene):
        parts = [np.asarray(g.vertices) for g in geom.geometry.values() if hasattr(g, "vertices")]
        verts = np.concatenate(parts) if parts else np.zeros((0, 3))
    else:
        verts = np.asarray(getattr(geom, "vertices", np.zeros((0, 3))))
    verts = np.asarray(verts, dtype=np.float64).reshape(-1, 3)
    if len(verts) == 0:
        raise SixdError(f"model {path} has no vertices")
    return subsample_points(verts, max_points)


def load_model_mesh(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (V, 3) float64 mm and triangles (F, 3) int64 of a model file (a scene's meshes merged)."""
    import trimesh

    geom = _load_geometry(path)
    if isinstance(geom, trimesh.Scene):
        geom = geom.dump(concatenate=True)
    faces = np.asarray(getattr(geom, "faces", np.zeros((0, 3))), np.int64).reshape(-1, 3)
    if len(faces) == 0:
        raise SixdError(f"model {path} has no triangles: give a mesh, not a point cloud")
    return np.asarray(geom.vertices, np.float64).reshape(-1, 3), faces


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
        self._meshes: dict[int, tuple[np.ndarray, np.ndarray]] = {}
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

    def model_mesh(self, obj_id: int) -> tuple[np.ndarray, np.ndarray]:
        """Vertices (V,3) mm and faces (F,3) of ``obj_id``'s model; cached per object."""
        if int(obj_id) not in self._meshes:
            self.object_info(obj_id)
            self._meshes[int(obj_id)] = load_model_mesh(self.model_path(obj_id))
        return self._meshes[int(obj_id)]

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

    @cached_property
    def image_size(self) -> tuple[int, int] | None:
        """(width, height) px that the root's camera.json states, or None when it gives none."""
        p = self.root / "camera.json"
        return camera_size(p) if p.is_file() else None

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


