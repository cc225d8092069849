"""A CenterNet 2D detector (Zhou et al. 2019, "Objects as Points") on the ImageNet EfficientNet-Lite0.

The whole photo, letterboxed to cfg.input_width x cfg.input_height (RGB in [0, 1], normalised
inside the network as the pose graphs do), goes through the EfficientNet-Lite trunk to stride 16
(models.efficientnet), a light FPN-style neck to stride 8 (the stride-16 features upsampled 2x
and added to a lateral 1x1 of the stride-8 block), and three heads on the stride-8 map:
  heatmap (B,O,h,w) logits of each object's box centres (focal loss on Gaussian targets),
  size    (B,2,h,w) box (w, h) in cells (L1 at the centres, weight 0.1),
  offset  (B,2,h,w) the centre's sub-cell position (x, y) in cells (L1 at the centres),
with h = H / 8, w = W / 8. Boxes are [x, y, w, h] in input px with edges at pixel boundaries
(pixel u spans [u, u + 1)); a box centre c lies in cell floor(c / 8) at offset c / 8 - floor(c / 8).
"""
from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from sixd_infer.errors import SixdError

from .efficientnet import INPUT_MEAN, INPUT_STD, EfficientNetLite, load_pretrained

STRIDE = 8
# The EfficientNet-Lite0 blocks (0-based) that end each output stride: 2 (stride 4, 24 ch),
# 4 (stride 8, 40 ch), 10 (stride 16, 112 ch), 15 (stride 16 dilated, 320 ch).
STRIDE8_BLOCK = 4


@dataclass(frozen=True)
class DetectorConfig:
    """Detector sizes. input_width / input_height: the graph's fixed input in px (multiples of 16;
    320 x 240 is a 640 x 480 photo at half size); backbone_blocks: the EfficientNet-Lite blocks kept
    (11: to stride 16, 112 channels, as the pose config `lite`; None: all 16, the stride-32 stages
    dilated, 320 channels, twice the FLOPs); n_objects: heatmap channels, one per object."""

    name: str = "lite"
    input_width: int = 320
    input_height: int = 240
    backbone: str = "efficientnet_lite0"
    backbone_blocks: int | None = 11
    neck_channels: int = 96
    head_channels: int = 64
    n_objects: int = 1
    min_overlap: float = 0.7            # CenterNet's Gaussian radius: a box moved within it keeps this IoU

    def __post_init__(self):
        if self.input_width % 16 or self.input_height % 16 or min(self.input_width, self.input_height) < 32:
            raise SixdError(f"detector input {self.input_width}x{self.input_height}: both sides must be multiples "
                            "of 16 and at least 32")
        if self.backbone_blocks is not None and self.backbone_blocks <= STRIDE8_BLOCK + 1:
            raise SixdError(f"backbone_blocks {self.backbone_blocks}: keep more than {STRIDE8_BLOCK + 1} blocks "
                            "(the neck needs a stride-16 block)")

    @property
    def stride(self) -> int:
        return STRIDE

    @property
    def output_size(self) -> tuple[int, int]:
        """(h, w) cells of the heads' maps."""
        return self.input_height // STRIDE, self.input_width // STRIDE


PRESETS: dict[str, DetectorConfig] = {
    # ImageNet EfficientNet-Lite0 to stride 16 (11 blocks, 112 channels), 320 x 240 input: 40 x 30
    # cells; 1.36 GFLOP per image (all 16 blocks: 2.71)
    "lite": DetectorConfig(),
    # tests: 64 x 48 input, the trunk to its first stride-16 block, narrow neck and heads
    "tiny": DetectorConfig(name="tiny", input_width=64, input_height=48, backbone_blocks=6, neck_channels=16,
                           head_channels=16),
}


def get_detector_config(name_or_path: str) -> DetectorConfig:
    """A preset by name, or a DetectorConfig from a JSON file (keys override the ``lite`` preset)."""
    if name_or_path in PRESETS:
        return PRESETS[name_or_path]
    path = Path(name_or_path)
    if not path.is_file():
        raise SixdError(f"unknown detector config {name_or_path!r}: use one of {sorted(PRESETS)} or a JSON file")
    return detector_config_from_dict(json.loads(path.read_text()))


def detector_config_from_dict(d: dict) -> DetectorConfig:
    names = {f.name for f in fields(DetectorConfig)}
    return replace(PRESETS["lite"], **{k: v for k, v in d.items() if k in names})


def _conv_bn(cin: int, cout: int, k: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, k, 1, k // 2, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


def _head(cin: int, mid: int, cout: int, bias: float = 0.0) -> nn.Sequential:
    h = nn.Sequential(nn.Conv2d(cin, mid, 3, 1, 1), nn.ReLU(inplace=True), nn.Conv2d(mid, cout, 1))
    nn.init.constant_(h[-1].bias, bias)
    return h


class CenterNet(nn.Module):
    """image (B,3,H,W) RGB in [0,1] -> heatmap logits (B,O,H/8,W/8), size (B,2,..), offset (B,2,..)."""

    def __init__(self, cfg: DetectorConfig):
        super().__init__()
        self.cfg = cfg
        self.backbone = EfficientNetLite(cfg.backbone, cfg.backbone_blocks)
        c8 = self.backbone._blocks[STRIDE8_BLOCK]._bn2.num_features
        c16, n = self.backbone.out_channels, cfg.neck_channels
        self.lateral16 = _conv_bn(c16, n, 1)
        self.lateral8 = _conv_bn(c8, n, 1)
        self.fuse = _conv_bn(n, n, 3)
        # CenterNet's prior: heatmap bias -2.19, every cell starts at score 0.1
        self.heatmap = _head(n, cfg.head_channels, cfg.n_objects, bias=-2.19)
        self.size = _head(n, cfg.head_channels, 2)
        self.offset = _head(n, cfg.head_channels, 2)
        self.register_buffer("mean", torch.full((1, 3, 1, 1), INPUT_MEAN), persistent=False)
        self.register_buffer("std", torch.full((1, 3, 1, 1), INPUT_STD), persistent=False)

    def features(self, image: torch.Tensor) -> torch.Tensor:
        """(B,3,H,W) [0,1] -> the neck's stride-8 map (B,neck_channels,H/8,W/8)."""
        bb = self.backbone
        x = F.relu6(bb._bn0(bb._conv_stem((image - self.mean) / self.std)))
        c8 = None
        for i, block in enumerate(bb._blocks):
            x = block(x)
            if i == STRIDE8_BLOCK:
                c8 = x
        up = F.interpolate(self.lateral16(x), scale_factor=2.0, mode="nearest")
        return self.fuse(self.lateral8(c8) + up)

    def forward(self, image: torch.Tensor):
        p = self.features(image)
        return self.heatmap(p), self.size(p), self.offset(p)

    def load_pretrained(self) -> None:
        """The ImageNet weights of the PyPI wheel into the trunk (models.efficientnet.load_pretrained)."""
        load_pretrained(self.backbone)


# ------------------------------------------------------------------------------------ targets


def gaussian_radius(h: float, w: float, min_overlap: float = 0.7) -> float:
    """CornerNet / CenterNet radius (cells) of a box h x w cells: the smallest of the three corner
    displacements at which the moved box still has IoU min_overlap with the box."""
    b1 = h + w
    c1 = w * h * (1 - min_overlap) / (1 + min_overlap)
    r1 = (b1 + math.sqrt(max(b1 ** 2 - 4 * c1, 0.0))) / 2
    b2 = 2 * (h + w)
    c2 = (1 - min_overlap) * w * h
    r2 = (b2 + math.sqrt(max(b2 ** 2 - 16 * c2, 0.0))) / 2
    a3, b3, c3 = 4 * min_overlap, -2 * min_overlap * (h + w), (min_overlap - 1) * w * h
    r3 = (b3 + math.sqrt(max(b3 ** 2 - 4 * a3 * c3, 0.0))) / 2
    return min(r1, r2, r3)


def draw_gaussian(heat: np.ndarray, cx: int, cy: int, radius: int) -> None:
    """Max-splat a Gaussian of sigma (2 radius + 1) / 6 with peak 1 at cell (cx, cy) into heat (h,w)."""
    d = 2 * radius + 1
    sigma = d / 6.0
    g = np.arange(-radius, radius + 1, dtype=np.float32)
    k = np.exp(-(g[None, :] ** 2 + g[:, None] ** 2) / (2 * sigma * sigma))
    h, w = heat.shape
    x0, x1 = max(cx - radius, 0), min(cx + radius + 1, w)
    y0, y1 = max(cy - radius, 0), min(cy + radius + 1, h)
    if x1 <= x0 or y1 <= y0:
        return
    patch = k[y0 - cy + radius:y1 - cy + radius, x0 - cx + radius:x1 - cx + radius]
    np.maximum(heat[y0:y1, x0:x1], patch, out=heat[y0:y1, x0:x1])


def centernet_targets(boxes: np.ndarray, labels: np.ndarray, cfg: DetectorConfig, max_objects: int = 32) -> dict:
    """Boxes (K,4) [x, y, w, h] input px and labels (K,) object indices -> heatmap (O,h,w) float32,
    ind (M,) int64 flat cell index, size (M,2) and offset (M,2) in cells, mask (M,) float32 (M =
    max_objects; the largest boxes are kept when there are more)."""
    h, w = cfg.output_size
    heat = np.zeros((cfg.n_objects, h, w), np.float32)
    ind = np.zeros(max_objects, np.int64)
    size = np.zeros((max_objects, 2), np.float32)
    off = np.zeros((max_objects, 2), np.float32)
    mask = np.zeros(max_objects, np.float32)
    boxes = np.asarray(boxes, np.float64).reshape(-1, 4)
    order = np.argsort(-(boxes[:, 2] * boxes[:, 3]), kind="stable")[:max_objects]
    for m, k in enumerate(order):
        bw, bh = boxes[k, 2] / STRIDE, boxes[k, 3] / STRIDE
        c = np.array([boxes[k, 0] / STRIDE + bw / 2, boxes[k, 1] / STRIDE + bh / 2])
        cell = np.clip(np.floor(c).astype(int), 0, [w - 1, h - 1])
        r = max(0, int(gaussian_radius(math.ceil(bh), math.ceil(bw), cfg.min_overlap)))
        draw_gaussian(heat[int(labels[k])], int(cell[0]), int(cell[1]), r)
        ind[m] = cell[1] * w + cell[0]
        size[m] = (bw, bh)
        off[m] = c - cell
        mask[m] = 1.0
    return {"heatmap": heat, "ind": ind, "size": size, "offset": off, "mask": mask}


# ------------------------------------------------------------------------------------ losses


def focal_loss(logits: torch.Tensor, target: torch.Tensor, alpha: float = 2.0, beta: float = 4.0) -> torch.Tensor:
    """CenterNet's penalty-reduced pixel-wise focal loss (CornerNet eq. 1) on (B,O,h,w) logits and
    Gaussian targets (peak 1 at the centres), summed and divided by the number of centres."""
    x = logits.float()
    pos = target.eq(1).float()
    log_p, log_1p = F.logsigmoid(x), F.logsigmoid(-x)
    p = torch.sigmoid(x)
    pos_loss = (log_p * (1 - p) ** alpha * pos).sum()
    neg_loss = (log_1p * p ** alpha * (1 - target) ** beta * (1 - pos)).sum()
    return -(pos_loss + neg_loss) / pos.sum().clamp(min=1.0)


def gather_cells(maps: torch.Tensor, ind: torch.Tensor) -> torch.Tensor:
    """(B,C,h,w) maps at flat cell indices ind (B,M) -> (B,M,C)."""
    b, c = maps.shape[:2]
    flat = maps.float().reshape(b, c, -1)
    return flat.gather(2, ind.unsqueeze(1).expand(b, c, ind.shape[1])).transpose(1, 2)


def reg_l1(pred: torch.Tensor, ind: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """L1 of the (B,2,h,w) regression map at the centres against target (B,M,2), mean over centres."""
    m = mask.unsqueeze(-1)
    return (torch.abs(gather_cells(pred, ind) - target) * m).sum() / (2 * m.sum()).clamp(min=1.0)


def detector_loss(out, batch: dict, size_weight: float = 0.1, offset_weight: float = 1.0) -> tuple[torch.Tensor, dict]:
    """CenterNet's loss: focal + size_weight L1(size) + offset_weight L1(offset) -> (loss, parts)."""
    hm, size, off = out
    parts = {"heatmap": focal_loss(hm, batch["heatmap"]),
             "size": reg_l1(size, batch["ind"], batch["size"], batch["mask"]),
             "offset": reg_l1(off, batch["ind"], batch["offset"], batch["mask"])}
    return parts["heatmap"] + size_weight * parts["size"] + offset_weight * parts["offset"], \
        {k: float(v.detach()) for k, v in parts.items()}


def to_dict(cfg: DetectorConfig) -> dict:
    return asdict(cfg)
