"""PoseEstimator: ROI -> heatmaps -> MoC -> M seeded samples -> DDIM -> mean -> PnP, torch-free.

    est = PoseEstimator.from_bundle("duck")
    pose = est.predict(image_rgb, K, bbox_xywh)      # pose.R (3,3), pose.t (3,) mm
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .bundle import GRAPHS, LIMITS, TRANSLATIONS, Bundle, ObjectSpec, load_bundle, resolve_bundle
from .diffusion import cosine_alpha_bar, ddim_sample
from .edges import image_gradients, load_edge_model, pose_region, refine_pose
from .errors import SixdError
from .moc import fit_moc, heatmap_argmax, sample_moc
from .objects import resolve_obj
from .pnp import solve_pnp
from .roi import check_views, paste_grid, roi_from_bbox, to_network_input, view_boxes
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
    translation: str = "pnp"          # how t was found: "pnp", "size_head" or "fused" (PnP's ray, other depth)
    views: int = 1                    # test-time views whose keypoints and depths were combined
    refine: dict | None = None        # edge refinement: accepted, edge scores before/after, steps; None: not run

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
                "translation": self.translation, "views": self.views, "refine": self.refine,
                "timings_ms": {k: round(v, 3) for k, v in self.timings_ms.items()}}


def check_inputs(image: np.ndarray, K: np.ndarray, bbox) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Validate once at the boundary: image (H,W,3) uint8, K (3,3) with positive focal lengths,
    bbox [x,y,w,h] px of positive size overlapping the image."""
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise SixdError(f"image must be an (H, W, 3) uint8 RGB array, got {image.shape} {image.dtype}")
    try:
        K = np.asarray(K, dtype=np.float64)
        bb = np.asarray(bbox, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise SixdError("K and bbox must be numbers: K a 3x3 matrix, bbox x,y,w,h in px") from None
    if K.shape != (3, 3) or not np.all(np.isfinite(K)):
        raise SixdError("K must be a finite 3x3 intrinsics matrix")
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise SixdError(f"K has a zero or negative focal length (fx={K[0, 0]}, fy={K[1, 1]}): check --K / --camera")
    if bb.shape != (4,) or not np.all(np.isfinite(bb)):
        raise SixdError(f"bbox must be 4 finite numbers x,y,w,h in px, got {bb.tolist()}")
    h, w = image.shape[:2]
    if bb[2] < 2 or bb[3] < 2:
        raise SixdError(f"bbox {bb.tolist()} has {'negative' if min(bb[2], bb[3]) < 0 else 'zero'} size: "
                        "give --bbox x,y,w,h with w, h >= 2 px")
    if bb[0] >= w or bb[1] >= h or bb[0] + bb[2] <= 0 or bb[1] + bb[3] <= 0:
        raise SixdError(f"bbox {bb.tolist()} lies outside the {w}x{h} image: give --bbox x,y,w,h in image px")
    return image, K, bb


def check_options(steps: int | None, samples: int | None, seed: int = 0) -> None:
    """DDIM steps and sample sets, when given, within [1, bundle.LIMITS]; the seed a non-negative integer."""
    if steps is not None and not 1 <= steps <= LIMITS["ddim_steps"]:
        raise SixdError(f"--steps must be in 1..{LIMITS['ddim_steps']}, got {steps}")
    if samples is not None and not 1 <= samples <= LIMITS["n_samples"]:
        raise SixdError(f"--samples must be in 1..{LIMITS['n_samples']}, got {samples}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise SixdError(f"--seed must be an integer >= 0, got {seed!r}")


class PoseEstimator:
    """The torch-free 6D-Diff runtime over one bundle, which may serve several objects; sessions
    are built once. `obj_id` is the object predict() uses when not told (the one asked for in
    from_bundle, else the bundle's first)."""

    def __init__(self, bundle: Bundle, threads: int = 2, device: str = "cpu", obj_id: int | None = None):
        self.bundle = bundle
        m = bundle.manifest
        self.objects = {o.obj_id: o for o in m.objects}
        self.index = {o.obj_id: i for i, o in enumerate(m.objects)}
        self.obj_id = m.objects[0].obj_id if obj_id is None else m.obj(obj_id).obj_id
        self.roi_size, self.pad_ratio = m.roi_size, m.pad_ratio
        dif = m.diffusion
        self.abar = cosine_alpha_bar(dif["K"], dif["cosine_s"])
        self.clip = dif["clip"]
        self.default_steps, self.default_samples = dif["ddim_steps"], dif["n_samples"]
        # "diffusion" (heatmaps -> MoC -> DDIM -> PnP) or "heatmap" (argmax -> PnP), chosen per bundle by
        # accuracy measured on held-out synthetic data; predict(diffusion=True/False) overrides it.
        self.default_mode = m.default_mode
        self.translation = m.translation
        self.n_kernels, self.moc_iters = m.moc["n_kernels"], m.moc["n_iter"]
        self.condition = m.condition
        # the transformer graphs pick 1 or `threads` threads per input shape (AdaptiveSession); the
        # CNN always gains from every thread
        adaptive = threads > 1 and device == "cpu"
        # edge refinement (edges.py): the bundle's meshes, read when an object is first refined
        self.refine_default = bool(m.edges.get("refine"))
        self.edge_models: dict = {}
        self.sessions = {g: AdaptiveSession(bundle.graph(g), threads) if adaptive and g != "initializer"
                         else make_session(bundle.graph(g), threads=threads, device=device)
                         for g in GRAPHS}
        self._check_graphs()

    # the default object's figures (the single-object API)
    @property
    def spec(self) -> ObjectSpec:
        return self.objects[self.obj_id]

    @property
    def obj_name(self) -> str:
        return self.spec.obj_name

    @property
    def kp3d(self) -> np.ndarray:
        return self.spec.keypoints_3d

    @property
    def diameter(self) -> float:
        return self.spec.diameter

    @classmethod
    def from_bundle(cls, path_or_obj: str | int | Path, model_dir: str | Path | None = None, threads: int = 2,
                    device: str = "cpu", precision: str | None = None) -> "PoseEstimator":
        """By bundle folder (a Path, or a string with a path separator), or by object (`duck`, `9`,
        `obj_000009`) [and precision "fp32" | "int8"], looked up with bundle.find_bundle."""
        path, oid = resolve_bundle(path_or_obj, precision, model_dir)
        return cls(load_bundle(path), threads=threads, device=device, obj_id=oid)

    def _check_graphs(self) -> None:
        ins = {i.name: i.shape for i in self.sessions["initializer"].get_inputs()}
        outs = [o.name for o in self.sessions["initializer"].get_outputs()]
        shapes = {o.name: o.shape for o in self.sessions["initializer"].get_outputs()}
        n = self.bundle.manifest.n_keypoints
        multi = len(self.objects) > 1
        self.feeds_obj = {g: "obj" in {i.name for i in self.sessions[g].get_inputs()} for g in GRAPHS}
        if ("roi" not in ins or ins["roi"][2:] != [self.roi_size, self.roi_size] or outs[:2] != ["heatmaps", "f_app"]
                or shapes["heatmaps"][1] != n or (multi and not self.feeds_obj["initializer"])):
            raise SixdError(f"bundle {self.bundle.path}: initializer.onnx does not match the manifest "
                            f"(roi {ins.get('roi')}, outputs {outs}); re-export the bundle")
        self.has_size_head = "log_size" in outs
        self.init_outputs = outs
        # a visible-mask head: the refinement's mask where a box comes without one
        self.has_mask_head = "mask" in outs and shapes["mask"][1:] == shapes["heatmaps"][2:]
        if self.translation != "pnp" and not self.has_size_head:
            raise SixdError(f"bundle {self.bundle.path}: the manifest asks for the size head but initializer.onnx "
                            "has no log_size output; re-export the bundle")
        enc_in = {i.name for i in self.sessions["encoder"].get_inputs()} - {"obj"}
        if enc_in != ({"f_app", "anchor"} if self.condition == "heatmap_argmax" else {"f_app"}):
            raise SixdError(f"bundle {self.bundle.path}: encoder.onnx inputs {sorted(enc_in)} do not match the "
                            f"manifest's condition {self.condition!r}; re-export the bundle")
        step_in = {i.name: i.shape for i in self.sessions["step"].get_inputs()}
        # the step takes d_k, k [, obj] and encoder outputs by name: f_enc and/or cross_kv
        self.encoder_outputs = [o.name for o in self.sessions["encoder"].get_outputs()]
        # anchor: the heatmap argmax, which a step that starts from it (step_anchor) takes as well
        self.step_anchor = "anchor" in step_in
        self.step_from_encoder = [s for s in step_in if s not in ("d_k", "k", "obj", "anchor")]
        if self.step_anchor and self.condition != "heatmap_argmax":
            raise SixdError(f"bundle {self.bundle.path}: step.onnx takes the heatmap argmax but the manifest's "
                            f"condition is {self.condition!r}; re-export the bundle")
        if ({"d_k", "k"} - set(step_in) or not set(self.step_from_encoder) <= set(self.encoder_outputs)
                or self.encoder_outputs[0] != "f_enc" or step_in["d_k"][2] != n):
            raise SixdError(f"bundle {self.bundle.path}: step.onnx does not match the manifest; re-export the bundle")

    def with_obj(self, graph: str, feed: dict, obj_index: np.ndarray) -> dict:
        """feed plus obj (B,) int64 when the graph takes the object index."""
        if self.feeds_obj[graph]:
            feed["obj"] = obj_index
        return feed

    def object_index(self, obj_ids) -> np.ndarray:
        """(B,) int64 indices into the bundle's object list, for BOP ids the bundle serves."""
        return np.array([self.index[int(o)] for o in obj_ids], np.int64)

    def check_translation(self, translation: str | None) -> str:
        """translation, or the bundle's choice for None; a SixdError for one the bundle cannot do."""
        translation = translation or self.translation
        if translation not in TRANSLATIONS or (translation != "pnp" and not self.has_size_head):
            raise SixdError(f"translation {translation!r}: this bundle offers "
                            f"{', '.join(TRANSLATIONS) if self.has_size_head else 'pnp only'}")
        return translation

    def encode(self, heatmaps: np.ndarray, f_app: np.ndarray, obj_index: np.ndarray,
               anchor: np.ndarray | None = None) -> dict:
        """The per-ROI inputs of the step graph, by name: the encoder graph's outputs it takes (f_enc
        and/or cross_kv) [and the heatmap argmax `anchor` (B,N,2) when it starts from it; `anchor`
        given (normalised ROI coords) replaces the heatmaps' own]."""
        feed = self.encoder_feed(heatmaps, f_app, obj_index, anchor)
        out = dict(zip(self.encoder_outputs, self.sessions["encoder"].run(None, feed)))
        step = {name: out[name] for name in self.step_from_encoder}
        if self.step_anchor:
            step["anchor"] = feed["anchor"]
        return step

    def encoder_feed(self, heatmaps: np.ndarray, f_app: np.ndarray, obj_index: np.ndarray,
                     anchor: np.ndarray | None = None) -> dict:
        """Inputs of the encoder graph: f_app [, the anchor (B,N,2) when conditioned: `anchor` if given,
        else the heatmap argmax] [, obj]."""
        feed = {"f_app": f_app}
        if self.condition == "heatmap_argmax":
            feed["anchor"] = np.asarray(heatmap_argmax(heatmaps) if anchor is None else anchor, np.float32)
        return self.with_obj("encoder", feed, obj_index)

    # --- stages -----------------------------------------------------------------------------
    def initialize(self, rois: np.ndarray, obj_index: np.ndarray, timings: dict | None = None):
        """(B,R,R,3) uint8 RGB ROIs of objects obj_index (B,) -> heatmaps (B,N,h,h), f_app (B,C,s,s),
        log_size (B,) or None (the initializer graph)."""
        out = self.initialize_all(rois, obj_index, timings)
        return out["heatmaps"], out["f_app"], out.get("log_size")

    def initialize_all(self, rois: np.ndarray, obj_index: np.ndarray, timings: dict | None = None) -> dict:
        """Every output of the initializer graph by name: heatmaps, f_app [, log_size (B,)] [, mask (B,h,h)
        visible-pixel probabilities on the heatmaps' grid]."""
        t0 = time.perf_counter()
        out = self.sessions["initializer"].run(None, self.with_obj("initializer", {"roi": to_network_input(rois)},
                                                                obj_index))
        if timings is not None:
            timings["initializer"] = (time.perf_counter() - t0) * 1e3
        return dict(zip(self.init_outputs, out))

    def denoise(self, heatmaps: np.ndarray, f_app: np.ndarray, obj_index: np.ndarray, *, anchor=None,
                steps: int | None = None, samples: int | None = None, seed: int = 0, timings: dict | None = None):
        """The reverse diffusion of B ROIs: heatmaps (B,N,h,h) -> MoC -> M seeded samples -> DDIM
        (conditioned on f_app and the anchor: the heatmaps' argmax, or `anchor` (B,N,2) when given)
        -> mean keypoints (B,N,2), samples (B,M,N,2), in normalised ROI coords."""
        tm = timings if timings is not None else {}
        t1 = time.perf_counter()
        moc = fit_moc(heatmaps, n_kernels=self.n_kernels, n_iter=self.moc_iters)
        d_K, mu = sample_moc(moc, samples or self.default_samples, np.random.default_rng(seed), clip=self.clip)
        t2 = time.perf_counter()
        tm["moc"] = (t2 - t1) * 1e3
        enc = self.encode(heatmaps, f_app, obj_index, anchor)
        t3 = time.perf_counter()
        tm["encoder"] = (t3 - t2) * 1e3
        step = self.sessions["step"]
        d0 = ddim_sample(lambda d, k: step.run(None, self.with_obj("step", {"d_k": d, "k": k, **enc}, obj_index))[0],
                         d_K, mu, self.abar, steps or self.default_steps, self.clip)
        tm["ddim"] = (time.perf_counter() - t3) * 1e3
        return d0.mean(axis=1), d0

    def keypoints(self, rois: np.ndarray, obj_index: np.ndarray | None = None, *, diffusion: bool | None = None,
                  steps: int | None = None, samples: int | None = None, seed: int = 0, timings: dict | None = None):
        """(B,R,R,3) uint8 RGB ROIs of objects obj_index (B,) (indices into the bundle's objects;
        default: the default object) -> mean keypoints (B,N,2), samples (B,M,N,2) or None,
        log_size (B,) or None; keypoints in normalised ROI coords."""
        tm = timings if timings is not None else {}
        if obj_index is None:
            obj_index = np.full(len(rois), self.index[self.obj_id], np.int64)
        if diffusion is None:
            diffusion = self.default_mode == "diffusion"
        hm, f_app, log_size = self.initialize(rois, obj_index, tm)
        if not diffusion:
            t1 = time.perf_counter()
            kp = heatmap_argmax(hm)
            tm["keypoints"] = (time.perf_counter() - t1) * 1e3
            return kp, None, log_size
        kp, d0 = self.denoise(hm, f_app, obj_index, steps=steps, samples=samples, seed=seed, timings=tm)
        return kp, d0, log_size

    def predict(self, image: np.ndarray, K: np.ndarray, bbox, *, obj: int | str | None = None,
                diffusion: bool | None = None, steps: int | None = None, samples: int | None = None,
                seed: int = 0, translation: str | None = None, views: int | None = None,
                refine: bool | None = None, mask: np.ndarray | None = None) -> Pose:
        """6D pose of an object in an (H,W,3) uint8 **RGB** image (OpenCV reads BGR: convert first),
        given K (3,3) and its box [x,y,w,h] px.

        obj: the object (name or BOP id; default: the estimator's obj_id). diffusion: True runs the
        reverse diffusion, False the heatmap argmax (Variant A), None the bundle's default_mode.
        translation: "pnp" (t from PnP), "size_head" (PnP's t moved along its ray to the size head's
        depth) or "fused" (to the geometric mean of both depths); None: the bundle's choice.
        views: test-time views of the heatmap path (roi.view_boxes: the box and jittered copies; their
        keypoints, in image px, and size-head depths combined by the median); None: the bundle's views.
        refine: True moves the pose onto the image's edges (edges.py, the bundle's meshes), False leaves
        the network's pose; None: the bundle's choice. mask: (H,W) bool, the object's visible pixels
        (a segmenter's), for the refinement: only the edges along its outline count.
        """
        poses, tm = self.predict_batch(image, K, [bbox], None if obj is None else [obj], diffusion=diffusion,
                                       steps=steps, samples=samples, seed=seed, translation=translation, views=views,
                                       refine=refine, masks=[mask])
        poses[0].timings_ms = dict(tm)
        return poses[0]

    def check_refine(self, refine: bool | None) -> bool:
        """Whether to run the edge refinement: the bundle's choice unless told; a SixdError where told
        to and the bundle has no meshes."""
        if refine is None:
            return self.refine_default
        if refine and not self.bundle.manifest.edges:
            raise SixdError(f"bundle {self.bundle.path} has no edge models to refine with: add them with "
                            "`sixd configure BUNDLE --edge-models MODELS_DIR`, or leave out --refine")
        return bool(refine)

    def edge_model(self, oid: int):
        """The EdgeModel of object oid from the bundle's meshes (read once), or None."""
        if oid not in self.edge_models:
            e = self.bundle.manifest.edges.get("models", {}).get(str(oid))
            self.edge_models[oid] = None if e is None else load_edge_model(self.bundle.path / e["file"])
        return self.edge_models[oid]

    def refine(self, image: np.ndarray, pose: Pose, mask: np.ndarray | None = None) -> Pose:
        """The pose moved so that its mesh's outer contour lies on the image's edges (edges.refine_pose),
        in place; pose.refine records it. mask (H,W) bool: the object's visible pixels (a detection's
        mask), whose outline, moved onto the image's edges, is then the edge map (edges.image_gradients).
        Poses without an estimate or a mesh are left alone."""
        model = self.edge_model(pose.obj_id)
        if model is None or not has_estimate(pose):
            return pose
        e = self.bundle.manifest.edges
        grad = image_gradients(image, pose_region(model, pose.K, pose.R, pose.t), mask)
        res = refine_pose(model, grad, pose.K, pose.R, pose.t, iterations=e["iterations"],
                          first_radius=e["first_radius"])
        pose.R, pose.t = res.R, res.t
        pose.refine = {"accepted": res.accepted, "edge_score_before": round(res.score_before, 4),
                       "edge_score_after": round(res.score_after, 4), "steps": res.steps,
                       "mask": mask is not None,
                       **({} if grad.mask_offset is None else {"mask_offset_px": grad.mask_offset})}
        return pose

    def check_views(self, views: int | None, diffusion: bool) -> int:
        """The views to run: the bundle's for the path (views, diffusion_views) unless told."""
        if views is None:
            m = self.bundle.manifest
            return m.diffusion_views if diffusion else m.views
        return check_views(views)

    def predict_batch(self, image: np.ndarray, K: np.ndarray, boxes, objs=None, *, diffusion: bool | None = None,
                      steps: int | None = None, samples: int | None = None, seed: int = 0,
                      translation: str | None = None, views: int | None = None,
                      refine: bool | None = None, masks=None, own_masks: bool = False) -> tuple[list, dict]:
        """All boxes of one image, of any objects of the bundle (objs: one name/id per box; default:
        the estimator's obj_id), as one batch through the graphs (views crops per box), then PnP per
        box [and the edge refinement per pose; masks: one (H,W) bool visible mask or None per box,
        which the refinement uses; own_masks: where a box has none and the network has a mask head,
        its own mask (the box's first view, above 0.5); off by default (a mask head trained on lmo8's
        features measured lower than the photo's edges alone: docs/EXPERIMENTS.md)].

        -> (list of Pose, timings in ms of the whole batch: roi, initializer, moc, encoder, ddim, pnp
        [, refine], total).
        """
        tm: dict = {}
        t0 = time.perf_counter()
        check_options(steps, samples, seed)
        translation = self.check_translation(translation)
        refine = self.check_refine(refine)
        if diffusion is None:
            diffusion = self.default_mode == "diffusion"
        V = self.check_views(views, diffusion)
        checked = [check_inputs(image, K, b) for b in boxes]
        if not checked:
            return [], tm
        oids = [self.obj_id] * len(checked) if objs is None else [resolve_obj(o, self.objects) for o in objs]
        if len(oids) != len(checked):
            raise SixdError(f"{len(checked)} boxes but {len(oids)} objects: give one object per box")
        masks = check_masks(masks, len(checked), checked[0][0].shape[:2])
        image, K = checked[0][0], checked[0][1]
        rois = [roi_from_bbox(vb, self.roi_size, self.pad_ratio) for _, _, bb in checked
                for vb in (view_boxes(bb, V) if V > 1 else [bb])]
        crops = np.stack([r.crop(image) for r in rois])
        tm["roi"] = (time.perf_counter() - t0) * 1e3
        idx = self.object_index([o for o in oids for _ in range(V)])
        out = self.initialize_all(crops, idx, tm)
        hm, f_app, ls = out["heatmaps"], out["f_app"], out.get("log_size")
        t1 = time.perf_counter()
        kp = heatmap_argmax(hm)                       # (B*V,N,2), each view in its own ROI's coords
        n, first = len(checked), np.arange(len(checked)) * V
        kp_img, z = [], []                            # per box: the views' median keypoints px and depth mm
        for o, f in zip(oids, first):
            v = slice(f, f + V)
            zv = None if ls is None else np.array([size_head_depth(float(q), K, self.objects[o].diameter, r.side)
                                                   for r, q in zip(rois[v], ls[v])])
            k_med, z_med = combine_views(np.stack([r.norm_to_image(k) for r, k in zip(rois[v], kp[v])]), zv)
            kp_img.append(k_med)
            z.append(z_med)
        smp_img, kp_heat = [None] * n, list(kp_img)
        if not diffusion:
            tm["keypoints"] = (time.perf_counter() - t1) * 1e3
        else:
            # one reverse diffusion per box, on its own ROI, anchored at the views' median keypoints
            # (one view: its argmax, already computed)
            anchor = kp[first] if V == 1 else np.stack([rois[f].image_to_norm(k) for f, k in zip(first, kp_img)])
            kp0, d0 = self.denoise(hm[first], f_app[first], idx[first], anchor=anchor, steps=steps,
                                   samples=samples, seed=seed, timings=tm)
            kp_img = [rois[f].norm_to_image(k) for f, k in zip(first, kp0)]
            smp_img = [rois[f].norm_to_image(d) for f, d in zip(first, d0)]
        t1 = time.perf_counter()
        poses = []
        for i, (o, c) in enumerate(zip(oids, checked)):
            poses.append(self._solve(o, kp_img[i], smp_img[i], z[i], K, c[2], {}, t1, translation))
            poses[-1].views = V
        tm["pnp"] = (time.perf_counter() - t1) * 1e3
        if refine:
            t1 = time.perf_counter()
            source = ["detection" if m is not None else None for m in masks]
            if self.has_mask_head and own_masks:
                for i in range(n):
                    if masks[i] is None:
                        m = paste_grid(rois[first[i]], out["mask"][first[i]], image.shape[:2]) > 0.5
                        masks[i], source[i] = (m, "network") if m.any() else (None, None)
            for i, (p, m) in enumerate(zip(poses, masks)):
                self.refine(image, p, m)
                if m is not None:
                    p.refine["mask_source"] = source[i]
                if m is not None and diffusion:
                    # along a mask the edge score tells a better pose from a worse one: the heatmaps' pose,
                    # refined too, is kept where its silhouette lies more on the mask's outline
                    alt = self._solve(oids[i], kp_heat[i], None, z[i], K, checked[i][2], {}, t1, translation)
                    alt.views = V
                    self.refine(image, alt, m)
                    a, b = refined_score(p), refined_score(alt)
                    keep = alt if b > a else p
                    keep.refine.update(mask_source=source[i], hypothesis="heatmap" if b > a else "diffusion",
                                       hypothesis_scores={"diffusion": round(a, 4), "heatmap": round(b, 4)})
                    poses[i] = keep
            tm["refine"] = (time.perf_counter() - t1) * 1e3
        tm["total"] = (time.perf_counter() - t0) * 1e3
        return poses, tm

    def _solve(self, oid: int, kp_img, smp_img, z_head, K, bb, tm, t0, translation) -> Pose:
        """PnP on keypoints kp_img (N,2) px [samples smp_img (M,N,2) px], then the depth: z_head mm
        (the size head's) or PnP's, as `translation` says."""
        t = time.perf_counter()
        spec = self.objects[oid]
        res = solve_pnp(kp_img, spec.keypoints_3d, K, samples_2d=smp_img, diameter_mm=spec.diameter)
        tvec = np.asarray(res.t, float).reshape(3)
        if translation != "pnp" and tvec[2] > 0:
            # fused: the geometric mean of the two depths (equal weights in log depth); a pose that
            # failed PnP's checks keeps its ray at the size head's depth (its best effort)
            tvec = rescale_depth(tvec, float(np.sqrt(z_head * tvec[2])) if translation == "fused" and res.success
                                 else z_head)
        tm["pnp"] = (time.perf_counter() - t) * 1e3
        tm["total"] = (time.perf_counter() - t0) * 1e3
        n = len(spec.keypoints_3d)
        score = 0.0
        if res.success:
            score = (res.n_inliers / n) / (1.0 + (res.rmse_px / 2.0) ** 2)
        return Pose(oid, spec.obj_name, np.asarray(res.R, float), tvec,
                    float(score), bool(res.success), bb.tolist(), K, kp_img, smp_img, res.path, int(res.n_inliers),
                    float(res.rmse_px), res.spread_px, res.reason, tm, translation)


def refined_score(pose) -> float:
    """The edge score of a refined pose as it stands (after the refinement where it was taken)."""
    r = pose.refine or {}
    return float(r.get("edge_score_after" if r.get("accepted") else "edge_score_before", -1.0))


def check_masks(masks, n: int, shape: tuple[int, int]) -> list:
    """masks (None, or one (H,W) mask or None per box) -> n bool masks or None, each the image's size."""
    if masks is None:
        return [None] * n
    if len(masks) != n:
        raise SixdError(f"{n} boxes but {len(masks)} masks: give one mask (or None) per box")
    out = []
    for m in masks:
        if m is not None:
            m = np.asarray(m)
            if m.shape != tuple(shape):
                raise SixdError(f"a mask of {m.shape[1] if m.ndim > 1 else '?'}x{m.shape[0]} px for an image of "
                                f"{shape[1]}x{shape[0]} px: give the mask of this image (its size)")
            m = m.astype(bool)
            if not m.any():
                m = None                               # an empty mask tells nothing: the edges alone
        out.append(m)
    return out


def combine_views(kp_img: np.ndarray, z: np.ndarray | None) -> tuple[np.ndarray, float | None]:
    """Keypoints (V,N,2) px and size-head depths (V,) mm of V views of one box -> the per-keypoint,
    per-coordinate median (N,2) px and the median depth mm (None when there is no size head)."""
    return np.median(kp_img, axis=0), None if z is None else float(np.median(z))


def size_head_depth(log_size: float, K: np.ndarray, diameter: float, roi_side: float) -> float:
    """Depth z mm from the size head (CDPN's scale-invariant depth, Li et al. ICCV 2019):
    z = f D / (exp(log_size) S), f = sqrt(fx fy) px, D the diameter mm, S the ROI side px."""
    return float(np.sqrt(K[0, 0] * K[1, 1]) * diameter / (np.exp(log_size) * roi_side))


def has_estimate(pose) -> bool:
    """True when pose.R, pose.t hold an estimate (PnP's checks may still have failed: success False),
    not a placeholder: R a finite rotation and t in front of the camera."""
    R, t = np.asarray(pose.R, float), np.asarray(pose.t, float)
    return bool(np.isfinite(R).all() and np.isfinite(t).all() and t[2] > 0
                and abs(np.linalg.det(R) - 1.0) < 1e-3)


def rescale_depth(t: np.ndarray, z: float) -> np.ndarray:
    """t (3,) mm moved along its own viewing ray to depth z mm (its projection is unchanged)."""
    return t * (z / t[2]) if t[2] > 1e-6 and z > 0 else t
