"""Export a detector checkpoint to a detector bundle: detector.onnx + manifest.json, parity-checked.

  detector: image (B,3,H,W) float32 RGB [0,1] -> heatmap (B,O,h,w) after the sigmoid, peak (B,O,h,w)
            bool (heatmap == its 3x3 max-pool), size (B,2,h,w) and offset (B,2,h,w) in cells
The top-K decode, the map back to photo px and the NMS run in numpy / OpenCV (sixd_infer.detector).
"""
from __future__ import annotations

import copy
import warnings
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
from torch.nn import functional as F

from sixd_infer.bundle import MANIFEST, DetectorManifest, DetectorObject, clear_index
from sixd_infer.detector import OUTPUTS
from sixd_infer.errors import SixdError
from sixd_models.detector_train import detector_from_checkpoint
from sixd_models.train import load_checkpoint

from .onnx_export import PARITY_TOL, ExportError, sha256

GRAPH_FILE = "detector.onnx"


class DetectorGraph(torch.nn.Module):
    """The exported graph: sigmoid heatmap, its 3x3 max-pool peak mask, sizes, offsets."""

    def __init__(self, net):
        super().__init__()
        self.net = net

    def forward(self, image):
        logits, size, offset = self.net(image)
        heat = torch.sigmoid(logits)
        peak = F.max_pool2d(heat, 3, stride=1, padding=1) == heat
        return heat, peak, size, offset


def torch_outputs(net, x: np.ndarray) -> dict[str, np.ndarray]:
    """The graph's outputs computed by torch (fp32) on (B,3,H,W) float32 input."""
    with torch.no_grad():
        return {k: v.numpy() for k, v in zip(OUTPUTS, DetectorGraph(net)(torch.from_numpy(x)))}


def parity(net, path: Path, cfg, batches=(1, 2), seed: int = 0) -> dict:
    """Max abs difference torch vs onnxruntime of heatmap, size and offset, and the share of cells
    whose peak flag differs, per batch size, on random images."""
    import onnxruntime as ort
    so = ort.SessionOptions()
    so.intra_op_num_threads = 2
    sess = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
    g = np.random.default_rng(seed)
    rep = {}
    for b in batches:
        x = g.random((b, 3, cfg.input_height, cfg.input_width), dtype=np.float32)
        ref = torch_outputs(net, x)
        got = dict(zip(OUTPUTS, sess.run(list(OUTPUTS), {"image": x})))
        r = {k: float(np.abs(got[k].astype(np.float64) - ref[k]).max()) for k in ("heatmap", "size", "offset")}
        r["peak_mismatch"] = float(np.mean(got["peak"] != ref["peak"]))
        rep[str(b)] = r
    return rep


def write_graph(net, cfg, path: Path, export_batch: int = 2) -> None:
    """torch.onnx.export of the detector graph (of a copy: the exporter folds BatchNorms in place)."""
    x = torch.rand(export_batch, 3, cfg.input_height, cfg.input_width)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(DetectorGraph(copy.deepcopy(net)), (x,), str(path), dynamo=False, input_names=["image"],
                          output_names=list(OUTPUTS), dynamic_axes={n: {0: "B"} for n in ("image",) + OUTPUTS},
                          opset_version=17, do_constant_folding=True)


def export_detector(checkpoint: Path, out_dir: Path, accuracy: dict | None = None, score_threshold: float = 0.1,
                    nms_iou: float = 0.5, max_per_object: int = 10, export_batch: int = 2,
                    input_size: tuple[int, int] | None = None) -> DetectorManifest:
    """Write detector.onnx and manifest.json of a detector checkpoint (`sixd train-detector`);
    fail if onnxruntime differs from torch by more than 1e-4 (or flags other peaks than 0.1 % of
    the cells, ties at the 3x3 maximum). accuracy: {obj_name: measured figures}. input_size:
    (width, height) px of the graph's input if not the trained one (the network is fully
    convolutional, so the same weights run at any multiple of 16; a larger input sees the photo's
    objects larger, which the training's scale augmentation covers up to its upper bound); the
    recipe records the trained input."""
    checkpoint, out_dir = Path(checkpoint), Path(out_dir)
    if not checkpoint.is_file():
        raise SixdError(f"checkpoint {checkpoint} not found: train with `sixd train-detector` first")
    ck = load_checkpoint(checkpoint)
    if "detector" not in ck:
        raise SixdError(f"{checkpoint} is not a detector checkpoint (give RUN/detector.pt from `sixd train-detector`)")
    if not (0.0 <= score_threshold <= 1.0 and 0.0 <= nms_iou <= 1.0 and 1 <= max_per_object <= 1000):
        raise SixdError("score threshold and NMS IoU must lie in [0, 1], boxes per object in 1..1000")
    cfg, net = detector_from_checkpoint(ck)
    trained = (cfg.input_width, cfg.input_height)
    if input_size is not None:
        cfg = replace(cfg, input_width=int(input_size[0]), input_height=int(input_size[1]))
    net = net.float().to(memory_format=torch.contiguous_format)
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / GRAPH_FILE
    write_graph(net, cfg, path, export_batch)
    rep = parity(net, path, cfg)
    worst = max(v for r in rep.values() for k, v in r.items() if k != "peak_mismatch")
    peaks = max(r["peak_mismatch"] for r in rep.values())
    if not (worst <= PARITY_TOL and peaks <= 1e-3):
        path.unlink(missing_ok=True)
        raise ExportError(f"ONNX parity check failed: max abs diff {worst:.2e} > {PARITY_TOL:.0e} or peak flags "
                          f"differ in {100 * peaks:.2f} % of cells ({rep})")
    recipe = ck.get("recipe") or {}
    manifest = DetectorManifest(
        objects=[DetectorObject(int(o), str(n)) for o, n in zip(ck["obj_ids"], ck["obj_names"])],
        input_width=cfg.input_width, input_height=cfg.input_height, stride=cfg.stride,
        score_threshold=float(score_threshold), nms_iou=float(nms_iou), max_per_object=int(max_per_object),
        graph={"file": GRAPH_FILE, "sha256": sha256(path)}, precision="fp32",
        model_config={**ck["model_cfg"], "input_width": cfg.input_width, "input_height": cfg.input_height},
        recipe={"train_cfg": ck["train_cfg"], "iters": ck["iteration"], "wall_s": round(ck.get("wall_s", 0.0), 1),
                "n_train_images": ck.get("n_images"), "n_train_boxes": ck.get("n_boxes"),
                "checkpoint": str(checkpoint), **recipe, "trained_input": list(trained)},
        accuracy=accuracy or {}, parity=rep)
    (out_dir / MANIFEST).write_text(manifest.to_json())
    clear_index()
    return manifest
