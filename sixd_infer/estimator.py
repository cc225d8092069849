"""PoseEstimator: ROI -> heatmaps -> MoC -> M seeded samples -> DDIM -> mean -> PnP, torch-free.

    est = PoseEstimator.from_bundle("duck")
    pose = est.predict(image_rgb, K, bbox_xywh)      # pose.R (3,3), pose.t (3,) mm
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .bundle import Bundle, load_bundle
from .diffusion import cosine_alpha_bar, ddim_sample
from .errors import SixdError
from .moc import fit_moc, heatmap_argmax, sample_moc
from .pnp import solve_pnp
from .roi import Roi, roi_from_bbox, to_network_input
from .sessions import AdaptiveSession, make_session


@dataclass
class Pose:
    """One estimate. R (3,3) model->camera, t (3,) mm, keypoints_2d (N,2) image px."""

    obj_id: int
    obj_name: str
    R: np.ndarray
    t: np.ndarray
    score: float
    success: bool
    bbox: list
    K: np.ndarray
    keypoints_2d: np.ndarray
    samples_2d: np.ndarray | None
    pnp_path: str
    n_inliers: int
    rmse_px: float
    spread_px: float | None
    reason: str
    timings_ms: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return {"obj_id": self.obj_id, "obj_name": self.obj_name, "success": self.success,
                "mode": "heatmap" if self.samples_2d is None else "diffusion",
                "R": [float(v) for v in self.R.reshape(-1)], "t": [float(v) for v in self.t.reshape(-1)],
                "score": float(self.score), "bbox": [float(v) for v in self.bbox],
                "K": [float(v) for v in self.K.reshape(-1)],
                "keypoints_2d": np.round(self.keypoints_2d, 3).tolist(),
                "pnp": {"path": self.pnp_path, "n_inliers": int(self.n_inliers), "rmse_px": float(self.rmse_px),
                        "sample_spread_px": None if self.spread_px is None else float(self.spread_px),
                        "reason": self.reason},
                "timings_ms": {k: round(v, 3) for k, v in self.timings_ms.items()}}


def check_inputs(image: np.ndarray, K: np.ndarray, bbox) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Validate once at the boundary: image (H,W,3) uint8, K (3,3) with positive focal lengths,
    bbox [x,y,w,h] px of positive size overlapping the image."""
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise SixdError(f"image must be an (H, W, 3) uint8 RGB array, got {image.shape} {image.dtype}")
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)):
        raise SixdError("K must be a finite 3x3 intrinsics matrix")
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise SixdError(f"K has a zero or negative focal length (fx={K[0, 0]}, fy={K[1, 1]}): check --K / --camera")
    bb = np.asarray(bbox, dtype=np.float64).reshape(-1)
    if bb.shape != (4,) or not np.all(np.isfinite(bb)):
        raise SixdError("bbox must be 4 numbers x,y,w,h in px")
    h, w = image.shape[:2]
    if bb[2] < 2 or bb[3] < 2:
        raise SixdError(f"bbox {bb.tolist()} has zero size: give --bbox x,y,w,h with w, h >= 2 px")
    if bb[0] >= w or bb[1] >= h or bb[0] + bb[2] <= 0 or bb[1] + bb[3] <= 0:
        raise SixdError(f"bbox {bb.tolist()} lies outside the {w}x{h} image: give --bbox x,y,w,h in image px")
    return image, K, bb


def check_options(steps: int | None, samples: int | None) -> None:
    """DDIM steps and sample sets, when given, are positive."""
    if steps is not None and steps < 1:
        raise SixdError("--steps must be >= 1")
    if samples is not None and samples < 1:
        raise SixdError("--samples must be >= 1")


class PoseEstimator:
    """The torch-free 6D-Diff runtime for one object's bundle. Sessions are built once."""

    def __init__(self, bundle: Bundle, threads: int = 2, device: str = "cpu"):
        self.bundle = bundle
        m = bundle.manifest
        self.obj_id, self.obj_name = bundle.obj_id, bundle.obj_name
        self.kp3d = bundle.keypoints_3d
        self.diameter = float(m["diameter"])
        self.roi_size, self.pad_ratio = int(m["roi_size"]), float(m.get("pad_ratio", 1.5))
        dif = m["diffusion"]
        if dif.get("parameterisation") != "x0" or dif.get("schedule") != "cosine":
            raise SixdError(f"bundle {bundle.path}: diffusion {dif.get('schedule')}/{dif.get('parameterisation')} "
                            "is not supported by this runtime (need cosine/x0)")
        self.abar = cosine_alpha_bar(int(dif["K"]), float(dif.get("cosine_s", 0.008)))
        self.clip = float(dif["clip"])
        self.default_steps, self.default_samples = int(dif["ddim_steps"]), int(dif["n_samples"])
        # "diffusion" (heatmaps -> MoC -> DDIM -> PnP) or "heatmap" (argmax -> PnP), chosen per bundle by
        # accuracy measured on held-out synthetic data; predict(diffusion=True/False) overrides it.
        self.default_mode = m.get("default_mode", "diffusion")
        self.n_kernels, self.moc_iters = int(m["moc"]["n_kernels"]), int(m["moc"]["n_iter"])
        self.condition = m.get("condition", "none")
        if self.condition not in ("none", "heatmap_argmax"):
            raise SixdError(f"bundle {bundle.path}: denoiser condition {self.condition!r} is not supported")
        # the transformer graphs pick 1 or `threads` threads per input shape (AdaptiveSession); the
        # CNN always gains from every thread
        adaptive = threads > 1 and device == "cpu"
        self.sessions = {g: AdaptiveSession(bundle.graph(g), threads) if adaptive and g != "initializer"
                         else make_session(bundle.graph(g), threads=threads, device=device)
                         for g in ("initializer", "encoder", "step")}
        self._check_graphs()

    @classmethod
    def from_bundle(cls, path_or_name: str | Path, model_dir: str | Path | None = None, threads: int = 2,
                    device: str = "cpu", precision: str | None = None) -> "PoseEstimator":
        """By bundle folder, or by object name/id [and precision "fp32" | "int8"] (bundle.find_bundle)."""
        return cls(load_bundle(path_or_name, model_dir, precision=precision), threads=threads, device=device)

    def _check_graphs(self) -> None:
        ins = {i.name: i.shape for i in self.sessions["initializer"].get_inputs()}
        outs = {o.name: o.shape for o in self.sessions["initializer"].get_outputs()}
        n = len(self.kp3d)
        if "roi" not in ins or ins["roi"][2:] != [self.roi_size, self.roi_size] or outs.get("heatmaps", [0, 0])[1] != n:
            raise SixdError(f"bundle {self.bundle.path}: initializer.onnx does not match the manifest "
                            f"(roi {ins.get('roi')}, heatmaps {outs.get('heatmaps')}); re-export the bundle")
        enc_in = {i.name for i in self.sessions["encoder"].get_inputs()}
        if enc_in != ({"f_app", "anchor"} if self.condition == "heatmap_argmax" else {"f_app"}):
            raise SixdError(f"bundle {self.bundle.path}: encoder.onnx inputs {sorted(enc_in)} do not match the "
                            f"manifest's condition {self.condition!r}; re-export the bundle")
        step_in = {i.name: i.shape for i in self.sessions["step"].get_inputs()}
        # the step takes d_k, k and encoder outputs by name: f_enc, and cross_kv in bundles that
        # compute the cross-attention keys/values once per ROI (older bundles: f_enc alone)
        self.encoder_outputs = [o.name for o in self.sessions["encoder"].get_outputs()]
        self.step_from_encoder = [s for s in step_in if s not in ("d_k", "k")]
        if ({"d_k", "k"} - set(step_in) or not set(self.step_from_encoder) <= set(self.encoder_outputs)
                or self.encoder_outputs[0] != "f_enc" or step_in["d_k"][2] != n):
            raise SixdError(f"bundle {self.bundle.path}: step.onnx does not match the manifest; re-export the bundle")

    def encode(self, heatmaps: np.ndarray, f_app: np.ndarray) -> dict:
        """The encoder graph's outputs that the step graph takes, by name (f_enc and/or cross_kv)."""
        out = dict(zip(self.encoder_outputs, self.sessions["encoder"].run(None, self.encoder_feed(heatmaps, f_app))))
        return {name: out[name] for name in self.step_from_encoder}

    def encoder_feed(self, heatmaps: np.ndarray, f_app: np.ndarray) -> dict:
        """Inputs of the encoder graph: f_app, plus the heatmap argmax (B,N,2) when the bundle is conditioned."""
        feed = {"f_app": f_app}
        if self.condition == "heatmap_argmax":
            feed["anchor"] = heatmap_argmax(heatmaps).astype(np.float32)
        return feed

    # --- stages -----------------------------------------------------------------------------
    def keypoints(self, rois: np.ndarray, *, diffusion: bool | None = None, steps: int | None = None,
                  samples: int | None = None, seed: int = 0, timings: dict | None = None):
        """(B,R,R,3) uint8 RGB ROIs -> mean keypoints (B,N,2) and samples (B,M,N,2), normalised coords."""
        tm = timings if timings is not None else {}
        if diffusion is None:
            diffusion = self.default_mode == "diffusion"
        t0 = time.perf_counter()
        hm, f_app = self.sessions["initializer"].run(None, {"roi": to_network_input(rois)})
        t1 = time.perf_counter()
        tm["initializer"] = (t1 - t0) * 1e3
        if not diffusion:
            kp = heatmap_argmax(hm)
            tm["keypoints"] = (time.perf_counter() - t1) * 1e3
            return kp, None
        moc = fit_moc(hm, n_kernels=self.n_kernels, n_iter=self.moc_iters)
        d_K, mu = sample_moc(moc, samples or self.default_samples, np.random.default_rng(seed), clip=self.clip)
        t2 = time.perf_counter()
        tm["moc"] = (t2 - t1) * 1e3
        enc = self.encode(hm, f_app)
        t3 = time.perf_counter()
        tm["encoder"] = (t3 - t2) * 1e3
        step = self.sessions["step"]
        d0 = ddim_sample(lambda d, k: step.run(None, {"d_k": d, "k": k, **enc})[0],
                         d_K, mu, self.abar, steps or self.default_steps, self.clip)
        tm["ddim"] = (time.perf_counter() - t3) * 1e3
        return d0.mean(axis=1), d0

    def predict(self, image: np.ndarray, K: np.ndarray, bbox, *, diffusion: bool | None = None, steps: int | None = None,
                samples: int | None = None, seed: int = 0) -> Pose:
        """6D pose of the bundle's object in an (H,W,3) uint8 RGB image, given K (3,3) and a box [x,y,w,h] px.

        diffusion: True runs the reverse diffusion, False the heatmap argmax (Variant A), None the
        bundle's default_mode.
        """
        image, K, bb = check_inputs(image, K, bbox)
        check_options(steps, samples)
        tm: dict = {}
        t0 = time.perf_counter()
        roi = roi_from_bbox(bb, self.roi_size, self.pad_ratio)
        crop = roi.crop(image)[None]
        tm["roi"] = (time.perf_counter() - t0) * 1e3
        kp, smp = self.keypoints(crop, diffusion=diffusion, steps=steps, samples=samples, seed=seed, timings=tm)
        return self._solve(roi, kp[0], None if smp is None else smp[0], K, bb, tm, t0)

    def predict_batch(self, image: np.ndarray, K: np.ndarray, boxes, *, diffusion: bool | None = None,
                      steps: int | None = None, samples: int | None = None, seed: int = 0) -> tuple[list, dict]:
        """All boxes of one image as one batch through the graphs, then PnP per box.

        -> (list of Pose, timings in ms of the whole batch: roi, initializer, moc, encoder, ddim, pnp, total).
        """
        tm: dict = {}
        t0 = time.perf_counter()
        check_options(steps, samples)
        checked = [check_inputs(image, K, b) for b in boxes]
        if not checked:
            return [], tm
        image, K = checked[0][0], checked[0][1]
        rois = [roi_from_bbox(bb, self.roi_size, self.pad_ratio) for _, _, bb in checked]
        crops = np.stack([r.crop(image) for r in rois])
        tm["roi"] = (time.perf_counter() - t0) * 1e3
        kp, smp = self.keypoints(crops, diffusion=diffusion, steps=steps, samples=samples, seed=seed, timings=tm)
        t1 = time.perf_counter()
        poses = [self._solve(r, kp[i], None if smp is None else smp[i], K, c[2], {}, t1)
                 for i, (r, c) in enumerate(zip(rois, checked))]
        tm["pnp"] = (time.perf_counter() - t1) * 1e3
        tm["total"] = (time.perf_counter() - t0) * 1e3
        return poses, tm

    def _solve(self, roi: Roi, kp_norm, samples_norm, K, bb, tm, t0) -> Pose:
        t = time.perf_counter()
        kp_img = roi.norm_to_image(kp_norm)
        smp_img = None if samples_norm is None else roi.norm_to_image(samples_norm)
        res = solve_pnp(kp_img, self.kp3d, K, samples_2d=smp_img, diameter_mm=self.diameter)
        tm["pnp"] = (time.perf_counter() - t) * 1e3
        tm["total"] = (time.perf_counter() - t0) * 1e3
        n = len(self.kp3d)
        score = 0.0
        if res.success:
            score = (res.n_inliers / n) / (1.0 + (res.rmse_px / 2.0) ** 2)
        return Pose(self.obj_id, self.obj_name, np.asarray(res.R, float), np.asarray(res.t, float).reshape(3),
                    float(score), bool(res.success), bb.tolist(), K, kp_img, smp_img, res.path, int(res.n_inliers),
                    float(res.rmse_px), res.spread_px, res.reason, tm)
