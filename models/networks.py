"""Torch networks of 6D-Diff in plain torch.nn: the initializer and the transformer denoiser.

Initializer (paper Sec. 3.2): ResNet backbone (layer4 at stride 1, dilation 2) -> f_app
(B, C, R/16, R/16); two stride-2 deconvolutions + 1x1 conv -> N heatmaps (B, N, R/4, R/4).
Denoiser M_diff (paper Sec. 3.4): 1x1 conv C -> d + 2D sinusoidal encoding -> transformer
encoder (run once per ROI) -> f_enc (B, T, d); decoder over N keypoint tokens + one step token
with cross-attention to f_enc -> d0_hat (B, M, N, 2) (x0 parameterisation, normalised ROI coords).
"""
from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from sixd_infer.diffusion import cosine_alpha_bar

from .config import ModelConfig

# ImageNet statistics; the graphs take RGB in [0, 1] and normalise inside.
MEAN = (0.485, 0.456, 0.406)
STD = (0.229, 0.224, 0.225)


class BasicBlock(nn.Module):
    """ResNet basic block (He et al., CVPR 2016)."""

    def __init__(self, cin: int, cout: int, stride: int = 1, dilation: int = 1):
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride, padding=dilation, dilation=dilation, bias=False)
        self.bn1 = nn.BatchNorm2d(cout)
        self.conv2 = nn.Conv2d(cout, cout, 3, 1, padding=dilation, dilation=dilation, bias=False)
        self.bn2 = nn.BatchNorm2d(cout)
        self.down = None
        if stride != 1 or cin != cout:
            self.down = nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout))

    def forward(self, x):
        idt = x if self.down is None else self.down(x)
        y = F.relu(self.bn1(self.conv1(x)))
        return F.relu(self.bn2(self.conv2(y)) + idt)


class Backbone(nn.Module):
    """ResNet-18/34-style backbone; output stride 16 (layer4 dilated). (B,3,R,R) -> (B,C,R/16,R/16)."""

    def __init__(self, blocks, widths):
        super().__init__()
        w0 = widths[0]
        self.stem = nn.Sequential(nn.Conv2d(3, w0, 7, 2, 3, bias=False), nn.BatchNorm2d(w0),
                                  nn.ReLU(inplace=True), nn.MaxPool2d(3, 2, 1))
        layers, cin = [], w0
        for i, (n, w) in enumerate(zip(blocks, widths)):
            stride = 1 if i in (0, 3) else 2
            dil = 2 if i == 3 else 1
            blk = [BasicBlock(cin, w, stride, dil)] + [BasicBlock(w, w, 1, dil) for _ in range(n - 1)]
            layers.append(nn.Sequential(*blk))
            cin = w
        self.layers = nn.Sequential(*layers)
        self.out_channels = cin

    def forward(self, x):
        return self.layers(self.stem(x))


class Initializer(nn.Module):
    """ROI (B,3,R,R) RGB in [0,1] -> heatmaps (B,O*N,R/4,R/4), f_app (B,C,R/16,R/16).

    With O = cfg.n_objects > 1, channels [o*N, (o+1)*N) are object o's keypoint heatmaps.
    cfg.backbone: "resnet" (trained from scratch, cfg.blocks / cfg.widths) or an EfficientNet-Lite
    variant ("efficientnet_lite0", ImageNet weights loaded by `load_pretrained`).
    With cfg.size_head, `log_size(f_app)` (B,O) regresses each object's scale-invariant depth
    (CDPN's SITE, Li et al. ICCV 2019): log(f * D / (z * S)), the model diameter D mm at the
    object's depth z mm in px (focal f px) as a fraction of the ROI side S px.
    With cfg.mask_head, `forward_all`'s last output (B,R/4,R/4) gives each ROI's own object's visible
    pixels (logits) from the heatmaps' deconvolution features.
    """

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        if cfg.backbone == "resnet":
            self.backbone = Backbone(cfg.blocks, cfg.widths)
            mean, std = MEAN, STD
        else:
            from .efficientnet import INPUT_MEAN, INPUT_STD, EfficientNetLite
            self.backbone = EfficientNetLite(cfg.backbone, cfg.backbone_blocks)
            mean, std = (INPUT_MEAN,) * 3, (INPUT_STD,) * 3
        c, dc = self.backbone.out_channels, cfg.deconv_channels
        self.n_keypoints = cfg.n_keypoints
        self.head = nn.Sequential(
            nn.ConvTranspose2d(c, dc, 4, 2, 1, bias=False), nn.BatchNorm2d(dc), nn.ReLU(inplace=True),
            nn.ConvTranspose2d(dc, dc, 4, 2, 1, bias=False), nn.BatchNorm2d(dc), nn.ReLU(inplace=True),
            nn.Conv2d(dc, cfg.n_objects * cfg.n_keypoints, 1),
        )
        self.size_head = None
        if cfg.size_head:
            self.size_head = nn.Sequential(
                nn.Conv2d(c, 128, 3, 1, 1, bias=False), nn.BatchNorm2d(128), nn.ReLU(inplace=True),
                nn.Conv2d(128, 128, 3, 2, 1, bias=False), nn.BatchNorm2d(128), nn.ReLU(inplace=True),
                nn.AdaptiveAvgPool2d(1), nn.Flatten(), nn.Linear(128, cfg.n_objects))
        self.mask_head = None
        if cfg.mask_head:       # no BatchNorm: it trains on frozen features, eval-mode statistics
            self.mask_head = nn.Sequential(nn.Conv2d(dc, dc, 3, 1, 1), nn.ReLU(inplace=True),
                                           nn.Conv2d(dc, cfg.n_objects, 1))
        self.register_buffer("mean", torch.tensor(mean).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(std).view(1, 3, 1, 1), persistent=False)

    def forward(self, roi, obj=None):
        """obj None: every object's heatmaps (B,O*N,h,h); obj (B,) long: each ROI's own object's
        (B,N,h,h), computing only those channels (the last 1x1 conv's rows gathered per ROI)."""
        f_app = self.backbone((roi - self.mean) / self.std)
        if obj is None:
            return self.head(f_app), f_app
        y = self.head[:-1](f_app)
        return self.own_heatmaps(y, obj), f_app

    def own_heatmaps(self, y, obj):
        """Deconvolution features y (B,C,h,h), obj (B,) long -> (B,N,h,h) each ROI's own object's heatmaps
        (only those rows of the last 1x1 conv)."""
        conv = self.head[-1]
        b, c, h, w = y.shape
        wt = conv.weight.view(-1, self.n_keypoints, c)[obj]                      # (B,N,C)
        hm = torch.bmm(wt, y.flatten(2)) + conv.bias.view(-1, self.n_keypoints)[obj].unsqueeze(-1)
        return hm.view(b, self.n_keypoints, h, w)

    def forward_all(self, roi, obj):
        """Every output for each ROI's own object (obj (B,) long): heatmaps (B,N,h,h), f_app (B,C,s,s),
        log size (B,) or None, visible-mask logits (B,h,h) or None."""
        f_app = self.backbone((roi - self.mean) / self.std)
        y = self.head[:-1](f_app)
        hm = self.own_heatmaps(y, obj)                  # (in this order: the bundles' graphs' tensor order)
        ls = None if self.size_head is None else self.log_size(f_app, obj)
        return hm, f_app, ls, (None if self.mask_head is None else self.own_mask(y, obj))

    def own_mask(self, y, obj):
        """Deconvolution features y (B,C,h,h), obj (B,) long -> (B,h,h) each ROI's own object's mask logits."""
        m = self.mask_head(y)                                                   # (B,O,h,h)
        return m[torch.arange(m.shape[0]), obj]

    def log_size(self, f_app, obj=None):
        """(B,C,s,s) -> (B,O) log(f D / (z S)) per object, or (B,) each ROI's own object's (obj (B,))."""
        ls = self.size_head(f_app)
        return ls if obj is None else ls.gather(1, obj.view(-1, 1)).squeeze(1)

    def load_pretrained(self) -> bool:
        """ImageNet weights into an EfficientNet-Lite backbone; False for the from-scratch ResNet."""
        from .efficientnet import EfficientNetLite, load_pretrained
        if not isinstance(self.backbone, EfficientNetLite):
            return False
        load_pretrained(self.backbone)
        return True


def sinusoid(pos: torch.Tensor, dim: int) -> torch.Tensor:
    """Transformer sinusoidal embedding (Vaswani et al. 2017): (...,) -> (..., dim)."""
    half = dim // 2
    freq = torch.exp(-math.log(10000.0) * torch.arange(half, dtype=torch.float32, device=pos.device) / half)
    ang = pos.float().unsqueeze(-1) * freq
    return torch.cat([torch.sin(ang), torch.cos(ang)], dim=-1)


def positional_encoding_2d(h: int, w: int, dim: int) -> torch.Tensor:
    """2D sinusoidal encoding (DETR style): (h*w, dim), half the channels for y, half for x."""
    ys, xs = torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")
    return torch.cat([sinusoid(ys.flatten(), dim // 2), sinusoid(xs.flatten(), dim // 2)], dim=-1)


def attend(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, heads: int) -> torch.Tensor:
    """Scaled dot-product attention (Vaswani et al. 2017): q (B,S,D), k, v (B,L,D) -> (B,S,D)."""
    b, s, d = q.shape
    dh = d // heads
    q = q.reshape(b, s, heads, dh).transpose(1, 2)
    k = k.reshape(b, -1, heads, dh).transpose(1, 2)
    v = v.reshape(b, -1, heads, dh).transpose(1, 2)
    att = torch.softmax(q @ k.transpose(-1, -2) / math.sqrt(dh), dim=-1)
    return (att @ v).transpose(1, 2).reshape(b, s, d)


class FusedAttention(torch.autograd.Function):
    """`attend` in torch; exported as onnxruntime's fused com.microsoft MultiHeadAttention node."""

    @staticmethod
    def forward(ctx, q, k, v, heads: int):
        return attend(q, k, v, heads)

    @staticmethod
    def symbolic(g, q, k, v, heads: int):
        out = g.op("com.microsoft::MultiHeadAttention", q, k, v, num_heads_i=heads)
        out.setType(q.type())                       # same shape and dtype as the queries
        return out


class Attention(nn.Module):
    """Multi-head attention; in an ONNX export one fused MultiHeadAttention node per layer."""

    def __init__(self, d: int, heads: int):
        super().__init__()
        self.h, self.dh = heads, d // heads
        self.q = nn.Linear(d, d)
        self.kv = nn.Linear(d, 2 * d)
        self.o = nn.Linear(d, d)

    def forward(self, x, mem, kv=None):
        """x (B,S,d) queries, mem (B,L,d) keys/values; kv: self.kv(mem) (B,L,2d) when already computed."""
        d = x.shape[-1]
        q, kv = self.q(x), self.kv(mem) if kv is None else kv
        k, v = kv[..., :d], kv[..., d:]
        if torch.onnx.is_in_onnx_export():
            return self.o(FusedAttention.apply(q, k, v, self.h))
        return self.o(attend(q, k, v, self.h))


class EncoderLayer(nn.Module):
    def __init__(self, d: int, heads: int, ff: int):
        super().__init__()
        self.n1, self.att = nn.LayerNorm(d), Attention(d, heads)
        self.n2 = nn.LayerNorm(d)
        self.ff = nn.Sequential(nn.Linear(d, ff), nn.GELU(), nn.Linear(ff, d))

    def forward(self, x):
        y = self.n1(x)
        x = x + self.att(y, y)
        return x + self.ff(self.n2(x))


class DecoderLayer(nn.Module):
    """Self-attention among one sample's tokens, cross-attention to the ROI's f_enc, MLP."""

    def __init__(self, d: int, heads: int, ff: int):
        super().__init__()
        self.n1, self.self_att = nn.LayerNorm(d), Attention(d, heads)
        self.n2, self.cross = nn.LayerNorm(d), Attention(d, heads)
        self.n3 = nn.LayerNorm(d)
        self.ff = nn.Sequential(nn.Linear(d, ff), nn.GELU(), nn.Linear(ff, d))

    def forward(self, x, f_enc, kv=None):
        # x: (B, M, L, d) tokens of M sample sets; f_enc: (B, T, d), shared by the M sets;
        # kv: self.cross.kv(f_enc) (B, T, 2d) when computed once per ROI (then f_enc may be None).
        b, m, l, d = x.shape
        y = self.n1(x).reshape(b * m, l, d)
        x = x + self.self_att(y, y).reshape(b, m, l, d)
        x = x + self.cross(self.n2(x).reshape(b, m * l, d), f_enc, kv).reshape(b, m, l, d)
        return x + self.ff(self.n3(x))


def object_rows(table: torch.Tensor, obj) -> torch.Tensor:
    """Per-object embeddings: table (O,N,d), obj (B,) long or None (object 0) -> (B|1,N,d)."""
    return table[:1] if obj is None else table[obj]


class Encoder(nn.Module):
    """f_app (B,C,s,s) [, anchor (B,N,2)] [, obj (B,) long] -> f_enc (B, s*s [+ N], d).

    With cfg.condition == "heatmap_argmax", N anchor tokens (each keypoint's heatmap argmax in
    normalised ROI coords + a per-object, per-keypoint embedding) follow the s*s image tokens.
    """

    def __init__(self, cfg: ModelConfig, in_channels: int):
        super().__init__()
        self.use_anchor = cfg.condition == "heatmap_argmax"
        if self.use_anchor:
            self.anchor_in = nn.Linear(2, cfg.d_model)
            self.anchor_embed = nn.Parameter(torch.randn(cfg.n_objects, cfg.n_keypoints, cfg.d_model) * 0.02)
        self.proj = nn.Conv2d(in_channels, cfg.d_model, 1)
        self.register_buffer("pos", positional_encoding_2d(cfg.feat_size, cfg.feat_size, cfg.d_model),
                             persistent=False)
        self.layers = nn.ModuleList(EncoderLayer(cfg.d_model, cfg.n_heads, cfg.ff_dim)
                                    for _ in range(cfg.enc_layers))
        self.norm = nn.LayerNorm(cfg.d_model)

    def forward(self, f_app, anchor=None, obj=None):
        x = self.proj(f_app).flatten(2).transpose(1, 2) + self.pos
        if self.use_anchor:
            x = torch.cat([x, self.anchor_in(anchor) + object_rows(self.anchor_embed, obj)], dim=1)
        for layer in self.layers:
            x = layer(x)
        return self.norm(x)


class Step(nn.Module):
    """One denoiser evaluation: d_k (B,M,N,2), k (B,) float, f_enc (B,T,d) [, obj (B,) long]
    [, anchor (B,N,2)] -> d0_hat (B,M,N,2).

    The prediction is d0_hat = base + correction with base = d_k, so the low-noise steps start from
    the identity; with cfg.step_anchor, base = c d_k + (1 - c) anchor, c = sqrt(abar_k): the
    heatmap argmax where d_k is mostly MoC noise (k -> K), d_k where it is nearly d_0 (k -> 0).
    """

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        d = cfg.d_model
        self.d = d
        self.n_anchor = cfg.n_keypoints if cfg.condition == "heatmap_argmax" else 0
        if cfg.step_anchor and not self.n_anchor:
            raise ValueError('step_anchor needs condition "heatmap_argmax" (the anchor is its heatmap argmax)')
        self.step_anchor = cfg.step_anchor
        if self.step_anchor:    # sqrt(abar_k), k = 0..K, from the one statement of the schedule
            self.register_buffer("sqrt_abar_k", torch.from_numpy(np.sqrt(cosine_alpha_bar(cfg.diffusion_steps))).float(),
                                 persistent=False)
        self.inp = nn.Linear(2, d)
        self.kp_embed = nn.Parameter(torch.randn(cfg.n_objects, cfg.n_keypoints, d) * 0.02)
        self.t_mlp = nn.Sequential(nn.Linear(d, d), nn.GELU(), nn.Linear(d, d))
        self.layers = nn.ModuleList(DecoderLayer(d, cfg.n_heads, cfg.ff_dim) for _ in range(cfg.dec_layers))
        self.norm = nn.LayerNorm(d)
        self.out = nn.Linear(d, 2)
        nn.init.zeros_(self.out.weight)        # starts as the identity d0_hat = d_k
        nn.init.zeros_(self.out.bias)

    def cross_kv(self, f_enc):
        """The decoder's cross-attention keys and values, which depend on the ROI only:
        f_enc (B,T,d) -> (B, dec_layers, T, 2d)."""
        return torch.stack([layer.cross.kv(f_enc) for layer in self.layers], dim=1)

    def sqrt_abar(self, k: torch.Tensor) -> torch.Tensor:
        """sqrt(abar_k) (sixd_infer.diffusion.cosine_alpha_bar) for integer-valued k (B,) float -> (B,)."""
        return self.sqrt_abar_k[k.long()]

    def forward(self, d_k, k, f_enc, obj=None, cross_kv=None, anchor=None):
        """cross_kv: self.cross_kv(f_enc), computed once per ROI; f_enc may then be None unless the
        step is conditioned on anchor tokens. anchor: (B,N,2) heatmap argmax, needed with step_anchor."""
        b, m, n, _ = d_k.shape
        kp = self.inp(d_k) + object_rows(self.kp_embed, obj).unsqueeze(1)  # (B,M,N,d)
        if self.n_anchor:                                                # keypoint i sees its anchor token
            kp = kp + f_enc[:, f_enc.shape[1] - self.n_anchor:].unsqueeze(1)
        tk = self.t_mlp(sinusoid(k, self.d)).view(b, 1, 1, self.d).expand(b, m, 1, self.d)
        x = torch.cat([tk, kp], dim=2)                                   # (B,M,N+1,d)
        for i, layer in enumerate(self.layers):
            x = layer(x, f_enc, None if cross_kv is None else cross_kv[:, i])
        # x0 parameterisation with a residual: d0_hat = base + correction (base = d_k at k -> 0).
        base = d_k
        if self.step_anchor:
            c = self.sqrt_abar(k).view(b, 1, 1, 1)
            base = c * d_k + (1 - c) * anchor.unsqueeze(1)
        return base + self.out(self.norm(x[:, :, 1:]))


class Denoiser(nn.Module):
    """M_diff = Encoder (once per ROI) + Step (once per reverse step)."""

    def __init__(self, cfg: ModelConfig, in_channels: int):
        super().__init__()
        self.encoder = Encoder(cfg, in_channels)
        self.step = Step(cfg)

    def forward(self, d_k, k, f_app, anchor=None, obj=None):
        return self.step(d_k, k, self.encoder(f_app, anchor, obj), obj, anchor=anchor)


def build(cfg: ModelConfig) -> tuple[Initializer, Denoiser]:
    init = Initializer(cfg)
    return init, Denoiser(cfg, init.backbone.out_channels)


def select_heatmaps(heatmaps: torch.Tensor, obj: torch.Tensor, n: int) -> torch.Tensor:
    """(B,O*N,h,h) all objects' heatmaps, obj (B,) long -> (B,N,h,h) each ROI's own object's."""
    b, _, h, w = heatmaps.shape
    return heatmaps.view(b, -1, n, h, w)[torch.arange(b), obj]


def upgrade_state(state: dict) -> dict:
    """Checkpoints written before n_objects existed hold (N,d) embeddings; make them (1,N,d)."""
    return {k: (v.unsqueeze(0) if k.endswith(("anchor_embed", "kp_embed")) and v.dim() == 2 else v)
            for k, v in state.items()}
