"""Model bundles: a folder with initializer.onnx, encoder.onnx, step.onnx and manifest.json.

The manifest holds everything the runtime needs: object id/name, 3D keypoints (mm), diameter,
symmetries, ROI and heatmap sizes, the diffusion schedule and parameterisation, the MoC settings,
the training recipe and the measured accuracy.
"""
from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import SixdError
from .objects import obj_name, resolve_obj

MANIFEST = "manifest.json"
BUNDLE_FORMAT = "sixd-bundle"
BUNDLE_VERSION = 1
GRAPHS = ("initializer", "encoder", "step")
PRECISIONS = ("fp32", "int8")
SHIPPED_DIR = Path(__file__).resolve().parent / "bundles"


@dataclass
class Bundle:
    path: Path
    manifest: dict

    @property
    def obj_id(self) -> int:
        return int(self.manifest["obj_id"])

    @property
    def obj_name(self) -> str:
        return self.manifest.get("obj_name") or obj_name(self.obj_id)

    @property
    def precision(self) -> str:
        """"int8" when the manifest's "precision" names an int8 graph (a `sixd quantize` bundle), else "fp32"."""
        p = self.manifest.get("precision") or {}
        return "int8" if any(str(v).startswith("int8") for v in p.values()) else "fp32"

    @property
    def keypoints_3d(self) -> np.ndarray:
        """(N,3) float64 mm."""
        return np.asarray(self.manifest["keypoints_3d"], dtype=np.float64)

    def graph(self, name: str) -> Path:
        return self.path / self.manifest["graphs"][name]["file"]


def model_dirs(extra: Path | str | None = None) -> list[Path]:
    """Where bundles are looked up by name: the given dir, $SIXD_MODEL_DIR (os.pathsep list), shipped."""
    dirs = [Path(extra)] if extra else []
    dirs += [Path(p) for p in os.environ.get("SIXD_MODEL_DIR", "").split(os.pathsep) if p]
    return dirs + [SHIPPED_DIR]


def _read_manifest(path: Path) -> dict:
    try:
        m = json.loads((path / MANIFEST).read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise SixdError(f"bundle {path}: cannot read {MANIFEST} ({e.__class__.__name__}); re-export it with `sixd export`")
    if m.get("format") != BUNDLE_FORMAT:
        raise SixdError(f"bundle {path}: {MANIFEST} is not a sixd bundle manifest; re-export it with `sixd export`")
    if m.get("version") != BUNDLE_VERSION:
        raise SixdError(f"bundle {path}: manifest version {m.get('version')} is not supported (need {BUNDLE_VERSION})")
    return m


def _dir_bundles(d: Path) -> list[Bundle]:
    """The readable bundles directly under one folder, by name."""
    out = []
    if d.is_dir():
        for p in sorted(d.iterdir()):
            if (p / MANIFEST).is_file():
                try:
                    out.append(Bundle(p, _read_manifest(p)))
                except SixdError:
                    continue
    return out


def list_bundles(model_dir: Path | str | None = None, precision: str | None = None) -> list[Bundle]:
    """Every readable bundle in the lookup dirs, the first one per (object, precision) winning;
    precision "fp32" | "int8" keeps only those."""
    out, seen = [], set()
    for d in model_dirs(model_dir):
        for b in _dir_bundles(d):
            if (b.obj_id, b.precision) not in seen and precision in (None, b.precision):
                seen.add((b.obj_id, b.precision))
                out.append(b)
    return out


def check_precision(precision: str) -> str:
    """precision itself when it is one of PRECISIONS, else a SixdError naming them."""
    if precision not in PRECISIONS:
        raise SixdError(f"unknown precision {precision!r}: use one of {', '.join(PRECISIONS)}")
    return precision


def find_bundle(name_or_path: str | Path, model_dir: Path | str | None = None, precision: str | None = None) -> Path:
    """A bundle folder from a path (taken as it is), or from an object name / id (`duck`, `9`,
    `obj_000009`): the first lookup dir that has a bundle of the object [of that precision, "fp32"
    or "int8"] wins, and its fp32 bundle when it holds both and no precision is asked for."""
    p = Path(name_or_path)
    if p.is_dir():
        return p
    if str(name_or_path).endswith(("/", MANIFEST)) or os.sep in str(name_or_path):
        raise SixdError(f"model bundle {name_or_path} not found: give a bundle folder or an object name")
    oid = resolve_obj(name_or_path)
    if precision is not None:
        check_precision(precision)
    for d in model_dirs(model_dir):
        here = [b for b in _dir_bundles(d) if b.obj_id == oid and precision in (None, b.precision)]
        if here:
            return min(here, key=lambda b: b.precision != "fp32").path
    int8 = precision == "int8"
    hint = "build one with `sixd quantize BUNDLE --out DIR --data SYNTH` and pass --model-dir" if int8 \
        else "pass a bundle folder (--model / --model-dir) or set SIXD_MODEL_DIR"
    raise SixdError(f"no {'int8 ' if int8 else ''}model bundle for object {obj_name(oid)} ({oid}) in "
                    f"{[str(d) for d in model_dirs(model_dir)]}: {hint}")


def load_bundle(name_or_path: str | Path, model_dir: Path | str | None = None, verify: bool = True,
                precision: str | None = None) -> Bundle:
    """Read and check a bundle: manifest keys, the three ONNX files present and matching their sha256."""
    path = find_bundle(name_or_path, model_dir, precision)
    m = _read_manifest(path)
    for key in ("obj_id", "keypoints_3d", "diameter", "roi_size", "heatmap_size", "diffusion", "graphs", "moc"):
        if key not in m:
            raise SixdError(f"bundle {path}: manifest lacks {key!r}; re-export it with `sixd export`")
    b = Bundle(path, m)
    for g in GRAPHS:
        if g not in m["graphs"]:
            raise SixdError(f"bundle {path}: manifest names no {g} graph; re-export it with `sixd export`")
        f = b.graph(g)
        if not f.is_file():
            raise SixdError(f"bundle {path}: {f.name} is missing; re-export it with `sixd export`")
        if verify and hashlib.sha256(f.read_bytes()).hexdigest() != m["graphs"][g].get("sha256"):
            raise SixdError(f"bundle {path}: {f.name} does not match the manifest (sha256); re-export the bundle")
    if len(m["keypoints_3d"]) != m.get("n_keypoints", len(m["keypoints_3d"])):
        raise SixdError(f"bundle {path}: manifest keypoint count mismatch")
    return b
