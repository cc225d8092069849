"""Model and training configurations as plain data (dataclasses, JSON-serialisable).

Presets: ``paper`` (the 6D-Diff paper's sizes), ``small`` (CPU training, the shipped models) and
``tiny`` (tests). ``get_config(name_or_path)`` accepts a preset name or a JSON file.
"""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, fields, replace
from functools import lru_cache
from pathlib import Path


@dataclass(frozen=True)
class ModelConfig:
    """Network and method sizes.

    roi_size: ROI side R in px; heatmaps are R/4 x R/4; f_app is R/16 x R/16 x widths[-1].
    """

    name: str = "small"
    roi_size: int = 128
    n_keypoints: int = 32
    pad_ratio: float = 1.5              # ROI side = pad_ratio * max(bbox w, h)
    blocks: tuple[int, ...] = (1, 1, 1, 1)
    widths: tuple[int, ...] = (32, 64, 128, 256)
    deconv_channels: int = 64
    d_model: int = 128
    n_heads: int = 4
    enc_layers: int = 2
    dec_layers: int = 2
    ff_dim: int = 256
    n_kernels: int = 9                  # U, Cauchy kernels per keypoint
    moc_iters: int = 15
    diffusion_steps: int = 100          # K
    ddim_steps: int = 10
    n_samples: int = 5                  # M
    clip: float = 1.5                   # |d| clip in normalised ROI coords, train and test
    heatmap_sigma: float = 1.0          # Gaussian target sigma, heatmap cells
    # "heatmap_argmax": the denoiser also sees each keypoint's heatmap argmax as an encoder token
    # (the paper's "heatmaps as condition" variant); "none": f_app only (the paper's full method).
    condition: str = "heatmap_argmax"
    # The step's d0 prediction starts from the heatmap argmax: d0_hat = c d_k + (1 - c) anchor +
    # correction, c = sqrt(abar_k) (networks.Step); needs condition "heatmap_argmax". False: d_k + correction.
    step_anchor: bool = False
    # Objects served by one network (GDR-Net style): a shared backbone and denoiser, per-object
    # heatmap channels, depth outputs and keypoint embeddings; the export writes one bundle for all.
    n_objects: int = 1
    # "resnet" (from scratch, blocks/widths) or "efficientnet_lite0|1|2" (ImageNet-pretrained, to
    # stride 16; backbone_blocks keeps the first n MBConv blocks, None all of them).
    backbone: str = "resnet"
    backbone_blocks: int | None = None
    # A scale-invariant depth head beside the heatmaps (see networks.Initializer.log_size).
    size_head: bool = False
    # A visible-mask head beside the heatmaps: (B,R/4,R/4) logits of the object's visible pixels in
    # the ROI (Mask R-CNN's mask branch, He et al. ICCV 2017, on the heatmaps' deconvolution features),
    # for the edge refinement where a detection has no mask (see networks.Initializer.own_mask).
    mask_head: bool = False

    @property
    def heatmap_size(self) -> int:
        return self.roi_size // 4

    @property
    def feat_size(self) -> int:
        return self.roi_size // 16


@lru_cache(maxsize=1)
def native_bf16() -> bool:
    """Whether bf16 autocast pays on this CPU: x86 AMX-BF16 in /proc/cpuinfo (1.6-2.1x fp32 a training
    step on a Xeon). AVX512-BF16 alone does not: on a 2-core AMD EPYC with it, a `lite` step measured
    0.72-0.86x fp32 and a detector step 1.03-1.19x (benchmarks/bench_train_step.py); without either,
    torch emulates bf16 (~10x slower)."""
    try:
        flags = set(Path("/proc/cpuinfo").read_text().split())
    except OSError:
        return False
    return "amx_bf16" in flags


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation settings for both stages."""

    batch_size: int = 32
    stage1_iters: int = 6000
    stage2_iters: int = 3000
    lr: float = 1e-3
    weight_decay: float = 1e-4
    stage2_samples: int = 5             # M samples per ROI in the diffusion loss
    # The denoiser's loss on d0_hat: "mse" (the posterior mean, as DDPM) or "l1" (the posterior
    # median: robust to the keypoints that the features cannot place, which MSE pulls towards the mean)
    stage2_loss: str = "mse"
    checkpoint_every: int = 250
    log_every: int = 25
    min_visib_fract: float = 0.3
    dzi_scale: float = 0.25             # dynamic zoom-in: side *= 1 +- dzi_scale
    dzi_shift: float = 0.25             # centre shift, fraction of the box size
    seed: int = 0
    threads: int = 2
    # torch.autocast bfloat16: 1.6-2.1x fp32 with AMX; about 10x slower than fp32 where the CPU has
    # no bf16 instructions (emulated; measured on a 2-core AVX2 EPYC), so the default follows the CPU
    bf16: bool = field(default_factory=native_bf16)
    freeze_blocks: int = 3              # pretrained backbones: stem + the first n blocks stay frozen
                                        # (sixd train's default: the backbone's stride-4 stage, 3 for Lite0)
    size_weight: float = 10.0           # weight of the depth head's L1 loss on log size
    # probability that a training ROI gets a straight-edged occluder over 15-55 % of its box, textured
    # by a piece of another training image, and the ROI from the box of what stays visible (as a
    # detector sees an occluded object; datasets.occlusion_cut); the targets stay the whole object's
    occlude: float = 0.0
    # probability that a training ROI's object pixels (its visible mask) get a new surface: fine noise,
    # a smoothing or a sharpening (datasets.surface_augment), so that the detail inside an object says nothing of its
    # depth (on smooth vertex-colour renders it did: finer detail read as farther, docs/EXPERIMENTS.md)
    surface: float = 0.0
    # fraction of each stage-2 batch drawn at the last step k = K (pure MoC samples around the heatmap
    # argmax), the only step a one-step DDIM sampler (ddim_steps 1) runs; the rest k ~ U{1..K}
    stage2_last_fraction: float = 0.0
    # stage 1's trainable part: "all", "size-head" (the depth head alone, on the frozen backbone's
    # features: the heatmaps, hence the keypoints and rotations, stay those of the start exactly) or
    # "mask-head" (the visible-mask head alone, on the frozen deconvolution features)
    train_part: str = "all"
    mask_weight: float = 1.0            # weight of the mask head's binary cross-entropy
    device: str = "cpu"                 # where the networks train: "cpu" or "cuda" (torch's CUDA build)
    # processes that draw training batches (spawned; each keeps its own image cache): 1 draws them in a
    # background thread of the training process, as before; more feed a GPU (batch i then comes from
    # its own seed [seed, stage, i], so a resumed run draws what an unbroken one would)
    workers: int = 1


# ImageNet-pretrained EfficientNet-Lite0 to stride 16 (its first 11 blocks, 112 channels),
# 64 keypoints, ROI 128, a depth head: the CPU models shipped since pretrained features.
_LITE = ModelConfig(name="lite", roi_size=128, n_keypoints=64, backbone="efficientnet_lite0", backbone_blocks=11,
                    deconv_channels=64, size_head=True)

PRESETS: dict[str, ModelConfig] = {
    "paper": ModelConfig(
        name="paper", roi_size=256, n_keypoints=128, blocks=(3, 4, 6, 3),
        widths=(64, 128, 256, 512), deconv_channels=256, d_model=128, n_heads=8,
        enc_layers=3, dec_layers=3, ff_dim=512, condition="none",
    ),
    "small": ModelConfig(),
    "lite": _LITE,
    # lite on the wider, deeper EfficientNet-Lite2 to stride 16 (its first 15 blocks, 120 channels; 1.2x
    # lite's step here); its stride-4 stage is blocks 0-3, which sixd train freezes by default
    "lite2": replace(_LITE, name="lite2", backbone="efficientnet_lite2", backbone_blocks=15),
    # lite with a visible-mask head (trained alone on lite's frozen features: --train-part mask-head)
    "lite-mask": replace(_LITE, name="lite-mask", mask_head=True),
    "tiny": ModelConfig(
        name="tiny", roi_size=64, n_keypoints=8, widths=(8, 16, 16, 32), deconv_channels=16,
        d_model=32, n_heads=2, enc_layers=1, dec_layers=1, ff_dim=64, n_kernels=3, moc_iters=5,
        diffusion_steps=20, ddim_steps=4, n_samples=3,
    ),
}


def get_config(name_or_path: str) -> ModelConfig:
    """A preset by name, or a ModelConfig from a JSON file (keys override the ``small`` preset)."""
    if name_or_path in PRESETS:
        return PRESETS[name_or_path]
    path = Path(name_or_path)
    if not path.is_file():
        from sixd_infer.errors import SixdError
        raise SixdError(f"unknown config {name_or_path!r}: use one of {sorted(PRESETS)} or a JSON file")
    return config_from_dict(json.loads(path.read_text()))


def config_from_dict(d: dict) -> ModelConfig:
    names = {f.name for f in fields(ModelConfig)}
    kw = {k: (tuple(v) if isinstance(v, list) else v) for k, v in d.items() if k in names}
    return replace(PRESETS["small"], **kw)


def to_dict(cfg) -> dict:
    return asdict(cfg)
