"""Torch side of the pipeline benchmark (sixd_export.bench): random-weight bundles of a model preset
and the torch eager baseline that runs a checkpoint through the runtime's own pipeline code.

torch is imported inside the functions, so importing this module leaves the benchmark's
onnxruntime-only memory figures untouched.
"""
from __future__ import annotations

import copy
import hashlib
import json
import os
import sys
from dataclasses import asdict
from pathlib import Path
from typing import Callable

import numpy as np

from sixd_models.datasets import object_meta
from sixd_infer.errors import SixdError

Progress = Callable[[str], None]


# ------------------------------------------------------------------------------- random bundles
def random_bundle(preset: str, cache_dir: Path | str, models_dir: Path | str, obj_id: int = 9, seed: int = 0,
                  progress: Progress | None = None) -> tuple[Path, Path]:
    """An untrained (random-weight) bundle of a model preset, built once into cache_dir (needs torch).

    The checkpoint has the format of sixd_models.train (model_cfg, initializer, denoiser, obj_ids,
    keypoints_3d (1,N,3), metas, recipe, ...); keypoints by FPS on the object's PLY, meta from models_info.json. The folder
    name carries a hash of the config, so a changed preset rebuilds. -> (bundle dir, checkpoint path).
    """
    from sixd_models.config import PRESETS, TrainConfig, get_config, to_dict   # no torch import

    if preset not in PRESETS:
        raise SixdError(f"unknown --config {preset!r}: use one of {sorted(PRESETS)}")
    cfg = get_config(preset)
    cfg_d = to_dict(cfg)
    # the last item names the export form (sub-pixel head, fused attention, cross_kv): a new form rebuilds
    tag = hashlib.sha1(json.dumps([cfg_d, obj_id, seed, "subpixel+mha+cross_kv+obj+v2"], sort_keys=True).encode()).hexdigest()[:8]
    root = Path(cache_dir) / f"random_{preset}_obj{obj_id}_{tag}"
    ck_path, bdir = root / "stage2.pt", root / "bundle"
    if ck_path.is_file() and (bdir / "manifest.json").is_file():
        return bdir, ck_path                    # cached: torch is not imported
    torch_threads_passive()
    import torch
    from sixd_export.onnx_export import export_bundle
    from sixd_models.keypoints import surface_keypoints
    from sixd_models.networks import build
    from sixd_models.render import load_mesh

    root.mkdir(parents=True, exist_ok=True)
    if progress:
        progress(f"building an untrained {preset} bundle in {root} (once)")
    meta = object_meta(Path(models_dir), obj_id)
    mesh = load_mesh(meta["model_path"])
    kp = surface_keypoints(mesh.vertices, mesh.faces, cfg.n_keypoints)
    torch.manual_seed(seed)
    init, den = build(cfg)
    init.eval()
    den.eval()
    ck = {"model_cfg": cfg_d, "initializer": init.state_dict(), "denoiser": den.state_dict(),
          "keypoints_3d": kp[None], "metas": [meta], "obj_ids": [obj_id], "recipe": {"untrained": True, "seed": seed},
          "train_cfg": asdict(TrainConfig()), "iteration": 0, "wall_s": 0.0}
    tmp = ck_path.with_suffix(".tmp")
    torch.save(ck, tmp)
    tmp.replace(ck_path)
    export_bundle(ck_path, bdir)
    return bdir, ck_path


def int8_bundle(bundle_dir: Path | str, calib_data: Path | str, n_calib: int = 32,
                progress: Progress | None = None) -> Path:
    """`sixd quantize` of a bundle into a sibling folder, built once per (initializer, calibration set)."""
    from sixd_export.quantize import quantize_bundle
    bundle_dir = Path(bundle_dir)
    m = json.loads((bundle_dir / "manifest.json").read_text())
    key = [m["graphs"]["initializer"]["sha256"], str(Path(calib_data).resolve()), int(n_calib)]
    out = bundle_dir.parent / f"{bundle_dir.name}_int8_{hashlib.sha1(json.dumps(key).encode()).hexdigest()[:8]}"
    if not (out / "manifest.json").is_file():
        if progress:
            progress(f"building the int8 variant in {out} (once)")
        quantize_bundle(bundle_dir, out, [Path(calib_data)], n_calib)
    return out


# ------------------------------------------------------------------------------ torch baseline
def torch_threads_passive() -> str:
    """OMP_WAIT_POLICY=PASSIVE for torch's OpenMP threads unless the user set it (read when torch loads).

    The runtime's onnxruntime sessions run with thread spinning off; torch's OpenMP threads spin by
    default, which on a machine that is busy with other work (or beside onnxruntime's threads in
    this process) made tiny graphs 100x slower here. Passive waiting is the like-for-like baseline.
    -> the policy in effect ("default" if torch was imported before and the variable is unset).
    """
    if "torch" not in sys.modules:
        os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    return os.environ.get("OMP_WAIT_POLICY", "default")


class TorchSession:
    """Torch eager stand-in for an onnxruntime session of one graph: ``run(None, feeds) -> [arrays]``.

    graph: "initializer" | "encoder" | "step", modules from the checkpoint (eval, inference_mode).
    """

    def __init__(self, graph: str, init, den, torch, device: str = "cpu", encoder_outputs=("f_enc",)):
        self.graph, self.torch, self.device = graph, torch, device

        def initializer(f):              # the ONNX initializer's outputs: heatmaps, f_app [, log_size] [, mask]
            if f.get("obj") is None:
                hm, f_app = init(f["roi"], None)
                return (hm, f_app) if init.size_head is None else (hm, f_app, init.log_size(f_app, None))
            hm, f_app, ls, mask = init.forward_all(f["roi"], f["obj"])
            return (hm, f_app) + (() if ls is None else (ls,)) + (() if mask is None else (torch.sigmoid(mask),))

        def encoder(f):                  # the ONNX encoder's outputs: f_enc [, cross_kv once per ROI]
            f_enc = den.encoder(f["f_app"], f.get("anchor"), f.get("obj"))
            return (f_enc, den.step.cross_kv(f_enc)) if "cross_kv" in encoder_outputs else (f_enc,)
        self.fn = {"initializer": initializer, "encoder": encoder,
                   "step": lambda f: (den.step(f["d_k"], f["k"], f.get("f_enc"), f.get("obj"),
                                               cross_kv=f.get("cross_kv"), anchor=f.get("anchor")),)}[graph]

    def run(self, _outputs, feeds: dict) -> list[np.ndarray]:
        t = self.torch
        with t.inference_mode():
            out = self.fn({k: t.from_numpy(np.ascontiguousarray(v)).to(self.device) for k, v in feeds.items()})
            return [o.cpu().numpy() for o in out]


def torch_estimator(est, checkpoint: Path | str, threads: int = 2, device: str = "cpu"):
    """A copy of a PoseEstimator whose three graphs run in torch eager from `checkpoint` (needs torch).

    device "cuda" runs them on the GPU when torch has one (else the CPU)."""
    torch_threads_passive()
    import torch
    from sixd_models.train import checkpoint_objects, load_checkpoint, models_from_checkpoint
    torch.set_num_threads(int(threads))
    ck = load_checkpoint(Path(checkpoint))
    if "denoiser" not in ck:
        raise SixdError(f"{checkpoint} is a stage-1 checkpoint; the torch baseline needs stage2.pt")
    cfg, init, den = models_from_checkpoint(ck)
    ids = [o for o, _, _ in checkpoint_objects(ck)]
    if ids != est.bundle.obj_ids:
        raise SixdError(f"checkpoint {checkpoint} serves objects {ids}, bundle {est.bundle.path} {est.bundle.obj_ids}")
    if cfg.n_keypoints != len(est.kp3d) or cfg.roi_size != est.roi_size:
        raise SixdError(f"checkpoint {checkpoint} does not match bundle {est.bundle.path} "
                        f"(N {cfg.n_keypoints} vs {len(est.kp3d)}, R {cfg.roi_size} vs {est.roi_size})")
    dev = "cuda" if device == "cuda" and torch.cuda.is_available() else "cpu"
    init, den = init.to(dev), den.to(dev)
    te = copy.copy(est)
    te.sessions = {g: TorchSession(g, init, den, torch, dev, est.encoder_outputs)
                   for g in ("initializer", "encoder", "step")}
    te.torch_device = dev
    return te
