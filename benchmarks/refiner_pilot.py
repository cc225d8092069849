"""A pilot of a learned render-and-compare translation refiner (DeepIM, Li et al. ECCV 2018; CosyPose's
refiner, Labbe et al. ECCV 2020), t only: does a network that sees a pose hypothesis beside the photo
read the depth of hidden objects better than the size head? (docs/EXPERIMENTS.md, stop 49: it does not; stop 50:
nor with the model's render as well, which a warm-started run leaves unused.)

Input: the ROI around a hypothesis (R_h, t_h), centred at the projection of t_h, side SIDE_K f D / z_h
(D the model's diameter), 128 px, and the hypothesis's silhouette in it (the bundle's edge meshes, filled
by OpenCV, anti-aliased): 4 channels; with `gen --render`, also the LM-O model itself drawn at the hypothesis
in that ROI (its vertex colours under a fixed light, moderngl; MegaPose's and DeepIM's rendered half): 7 channels,
so that the network can compare the visible part's texture at scale, not only the outline. Network: ImageNet
EfficientNet-Lite0 to stride 16 (its stem given a fourth, zero-initialised input channel; with 7 channels the
render's stem weights start as the negated RGB weights, a difference image), a 1x1 conv to 64, flattened, two
linear layers, one (3,) output per object: v = (2 (u_g - u_h) / side, 2 (v_g - v_h) / side, ln(z_h / z_g)),
u the projection of t (CosyPose's parametrisation); t_new = z_h e^(-v_z) K^-1 (u_h + v_xy side / 2, 1).
`train --init CKPT` starts from another run's checkpoint, stem channels it lacks at zero.
Training pairs: GT poses of training renders perturbed (ln z ~ N(0, 0.04) or U(+-0.15); centre N(0, 0.04)
or U(+-0.12) of f D / z; rotation |N(0, 12 deg)| or U(0, 45 deg) about a random axis), the stage-1
data's occluder paste (p 0.3) and photometric augmentation, written once to .npy files.

    python benchmarks/refiner_pilot.py gen OUT --seed 1 --part 0 --parts 2 /work/data/tt9 /work/data/tt9c /work/data/tl /work/data/tto
    python benchmarks/refiner_pilot.py gen OUT7 --render --seed 3 --part 0 --parts 2 ROOTS...   # 7 channels
    python benchmarks/refiner_pilot.py train RUN --iters 5000 OUT            # batch 32, AdamW 3e-4, cosine
    python benchmarks/refiner_pilot.py train RUN7 --iters 5000 --init RUN/ckpt.pt --lr 1.5e-4 OUT7
    python benchmarks/refiner_pilot.py train RUN4 --iters 5000 --init RUN/ckpt.pt --lr 1.5e-4 --channels 4 OUT7  # control
    python benchmarks/refiner_pilot.py apply SPLIT IN.csv RUN/ckpt.pt OUT.csv --iters 2 [--depth-only]
    python benchmarks/refiner_pilot.py stat SPLIT A.csv [B.csv ...]          # depth / centre errors against GT
    python benchmarks/refiner_pilot.py bop RUN/ckpt.pt SPLIT --detections D.json --out r.csv   # `sixd bop` with
        # the refiner run on each pose's t before the edge refinement (the default path's place for it)
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

from sixd_infer.bop.inout import BopDataset, load_models_info
from sixd_infer.bop.results import read_results, write_results
from sixd_infer.edges import load_edge_model
from sixd_infer.images import read_rgb
from sixd_infer.pnp import project, rotation_error_deg
from sixd_infer.roi import Roi

OBJS = [1, 5, 6, 8, 9, 10, 11, 12]
SIZE = 128
SIDE_K = 1.3
SCALE = np.array([0.1, 0.1, 0.05], np.float32)       # the targets' normalisation in the loss
ROOT = Path(__file__).resolve().parents[1]
BUNDLE = ROOT / "sixd_infer" / "bundles" / "lmo8"
MODELS = ROOT.parent / "shared" / "data" / "lmo" / "models"


def load_meshes():
    """{obj_id: EdgeModel} of the bundle's decimated meshes, {obj_id: diameter mm}."""
    info = load_models_info(MODELS / "models_info.json")
    return ({o: load_edge_model(BUNDLE / f"edges_obj_{o:06d}.npz") for o in OBJS}, {o: info[o].diameter for o in OBJS})


def hyp_roi(K, t, diameter) -> Roi:
    """The ROI of a hypothesis t (3,) mm: centred at its projection, side SIDE_K f D / z px."""
    f = float(np.sqrt(K[0, 0] * K[1, 1]))
    uvw = K @ t
    return Roi(cx=float(uvw[0] / uvw[2]), cy=float(uvw[1] / uvw[2]), side=SIDE_K * f * diameter / float(t[2]), size=SIZE)


class HypothesisRenderer:
    """The LM-O models (full PLYs, vertex colours) drawn at a hypothesis in its ROI: (SIZE,SIZE,3) uint8 RGB,
    black background, the renderer's default light (moderngl EGL; the numpy renderer where EGL is missing)."""

    def __init__(self):
        from sixd_models.render import load_mesh, make_renderer
        self.meshes = {o: load_mesh(MODELS / f"obj_{o:06d}.ply") for o in OBJS}
        self.renderer = make_renderer(SIZE, SIZE)

    def __call__(self, obj_id, K, R, t, roi: Roi) -> np.ndarray:
        A = np.vstack([roi.affine(), [0.0, 0.0, 1.0]])                                # image -> ROI px
        return self.renderer.render([(self.meshes[obj_id], R, t)], A @ K).rgb


def silhouette_roi(mesh, K, R, t, roi: Roi) -> np.ndarray:
    """(SIZE,SIZE) uint8 0-255 silhouette of the mesh at (R, t) in roi (cv2.fillPoly, 1/16 px, anti-aliased;
    empty where a vertex is not in front of the camera)."""
    uv = project(mesh.vertices, R, t, K)
    img = np.zeros((SIZE, SIZE), np.uint8)
    if np.isfinite(uv).all():
        tri = np.round(roi.image_to_roi(uv)[mesh.faces] * 16).astype(np.int32)
        cv2.fillPoly(img, list(tri), 255, lineType=cv2.LINE_AA, shift=4)
    return img


def targets(K, t_h, t_g, roi: Roi) -> np.ndarray:
    """v (3,) that takes t_h to t_g (the inverse of `apply`)."""
    uh, ug = K @ t_h, K @ t_g
    uh, ug = uh[:2] / uh[2], ug[:2] / ug[2]
    return np.array([*(2 * (ug - uh) / roi.side), np.log(t_h[2] / t_g[2])], np.float32)


def apply(K, t_h, v, roi: Roi) -> np.ndarray:
    """t (3,) mm after the correction v (3,)."""
    uh = K @ t_h
    u = uh[:2] / uh[2] + np.asarray(v[:2]) * roi.side / 2
    return t_h[2] / np.exp(v[2]) * np.linalg.solve(K, np.array([u[0], u[1], 1.0]))


def perturb(rng, R, t, K, diameter):
    s = float(np.sqrt(K[0, 0] * K[1, 1])) * diameter / t[2]
    dz = rng.normal(0, 0.04) if rng.random() < 0.7 else rng.uniform(-0.15, 0.15)
    duv = rng.normal(0, 0.04, 2) * s if rng.random() < 0.7 else rng.uniform(-0.12, 0.12, 2) * s
    ang = abs(rng.normal(0, 12)) if rng.random() < 0.7 else rng.uniform(0, 45)
    ax = rng.normal(size=3)
    uvw = K @ t
    u = uvw[:2] / uvw[2] + duv
    th = t[2] * np.exp(dz) * np.linalg.solve(K, np.array([u[0], u[1], 1.0]))
    return cv2.Rodrigues(ax / np.linalg.norm(ax) * np.deg2rad(ang))[0] @ R, th


def generate(a):
    from sixd_models.datasets import load_instances, occlusion_cut, paste_occluder, photometric_augment, texture_patch
    meshes, diam = load_meshes()
    by_img: dict = {}
    for it in load_instances([Path(r) for r in a.roots], OBJS, min_visib=0.15):
        by_img.setdefault(it.image, []).append(it)
    everyone = sorted(by_img)
    imgs = everyone[a.part::a.parts]
    rng = np.random.default_rng(a.seed * 100 + a.part)
    n = sum(len(by_img[i]) for i in imgs)
    render = HypothesisRenderer() if a.render else None
    a.out.mkdir(parents=True, exist_ok=True)
    X = np.lib.format.open_memmap(a.out / f"x{a.part}.npy", "w+", np.uint8, (n, SIZE, SIZE, 7 if render else 4))
    Y, O, k = np.zeros((n, 3), np.float32), np.zeros(n, np.int64), 0
    for ii, path in enumerate(imgs):
        img = read_rgb(path)
        for it in by_img[path]:
            o = OBJS[it.obj]
            Rh, th = perturb(rng, it.R, it.t, it.K, diam[o])
            roi = hyp_roi(it.K, th, diam[o])
            crop = roi.crop(img)
            if rng.random() < 0.3:
                _, plane = occlusion_cut(it.bbox, rng)
                src = read_rgb(everyone[int(rng.integers(len(everyone)))]) if rng.random() < 0.5 else img
                crop = paste_occluder(crop, roi, plane, texture_patch(src, rng, SIZE), rng)
            X[k, :, :, :3] = photometric_augment(crop, rng)
            X[k, :, :, 3] = silhouette_roi(meshes[o], it.K, Rh, th, roi)
            if render:
                X[k, :, :, 4:] = render(o, it.K, Rh, th, roi)
            Y[k], O[k] = targets(it.K, th, it.t, roi), it.obj
            k += 1
        if ii % 500 == 0:
            print(a.part, ii, len(imgs), k, flush=True)
    X.flush()
    np.save(a.out / f"y{a.part}.npy", Y[:k])
    np.save(a.out / f"o{a.part}.npy", O[:k])


def network(pretrained: bool = True, channels: int = 4):
    import torch
    import torch.nn as nn
    from sixd_models.efficientnet import EfficientNetLite, load_pretrained

    rgb_m, rgb_s = [0.485, 0.456, 0.406], [0.229, 0.224, 0.225]          # ImageNet's; the silhouette's 0.5
    mean = torch.tensor((rgb_m + [0.5] + rgb_m)[:channels]).view(1, channels, 1, 1)
    std = torch.tensor((rgb_s + [0.5] + rgb_s)[:channels]).view(1, channels, 1, 1)

    class Refiner(nn.Module):
        """(B,C,128,128) RGB + silhouette [+ the hypothesis's render RGB] in [0, 1], obj (B,) index -> (B,3) v / SCALE."""

        def __init__(self):
            super().__init__()
            self.channels = channels
            self.trunk = EfficientNetLite("efficientnet_lite0", n_blocks=11)
            if pretrained:
                load_pretrained(self.trunk)
            w = self.trunk._conv_stem.weight.data
            stem = nn.Conv2d(channels, w.shape[0], 3, 2, padding=1, bias=False)
            stem.weight.data.zero_()
            stem.weight.data[:, :3] = w
            if channels == 7:               # from ImageNet, the stem first sees photo - render (a difference image)
                stem.weight.data[:, 4:] = -w
            self.trunk._conv_stem = stem
            self.reduce = nn.Sequential(nn.Conv2d(self.trunk.out_channels, 64, 1), nn.BatchNorm2d(64), nn.ReLU(inplace=True))
            self.fc = nn.Sequential(nn.Linear(64 * 8 * 8, 256), nn.ReLU(inplace=True), nn.Linear(256, 3 * len(OBJS)))

        def forward(self, x, obj):
            y = self.reduce(self.trunk((x - mean) / std)).flatten(1)
            return self.fc(y).view(-1, len(OBJS), 3)[torch.arange(len(obj)), obj]

    return Refiner()


def train(a):
    import torch
    import torch.nn.functional as F
    torch.set_num_threads(2)
    torch.manual_seed(0)
    X, Y, O = [], [], []
    for d in a.data:
        for p in sorted(Path(d).glob("y*.npy")):
            y = np.load(p)
            X.append(np.load(p.with_name("x" + p.name[1:]), mmap_mode="r")[:len(y)])
            Y.append(y)
            O.append(np.load(p.with_name("o" + p.name[1:])))
    if a.channels:                                             # the first C channels only (a control)
        X = [x[..., :a.channels] for x in X]
    channels = {x.shape[-1] for x in X}
    if len(channels) != 1:
        raise SystemExit(f"the data mix {sorted(channels)} channels; give pairs of one kind")
    print("samples", sum(len(y) for y in Y), flush=True)
    net = network(channels=channels.pop())
    opt = torch.optim.AdamW(net.parameters(), lr=a.lr, weight_decay=1e-4)
    a.run.mkdir(parents=True, exist_ok=True)
    ck, start = a.run / "ckpt.pt", 0
    if ck.exists():                                            # resume
        s = torch.load(ck, weights_only=False)
        net.load_state_dict(s["net"]); opt.load_state_dict(s["opt"]); start = s["it"]
    elif a.init:                                               # another run's weights; new stem channels zero
        sd = torch.load(a.init, weights_only=False)["net"]
        w, k = sd["trunk._conv_stem.weight"], net.trunk._conv_stem.weight.shape[1]
        sd["trunk._conv_stem.weight"] = torch.cat([w, w.new_zeros(w.shape[0], k - w.shape[1], *w.shape[2:])], 1)
        net.load_state_dict(sd)
    rng, scale = np.random.default_rng(start + 1), torch.from_numpy(SCALE)
    net.train()
    log, t0, run = open(a.run / "log.jsonl", "a"), time.time(), []
    for it in range(start, a.iters):
        lr = a.lr * (it + 1) / 200 if it < 200 else a.lr / 2 * (1 + math.cos(math.pi * it / a.iters))
        for g in opt.param_groups:
            g["lr"] = lr
        parts = rng.integers(len(X), size=32)
        xs, ys, os_ = [], [], []
        for p in np.unique(parts):
            idx = np.sort(rng.integers(len(Y[p]), size=int((parts == p).sum())))
            xs.append(np.asarray(X[p][idx])); ys.append(Y[p][idx]); os_.append(O[p][idx])
        x = torch.from_numpy(np.concatenate(xs)).permute(0, 3, 1, 2).float() / 255.0
        loss = F.smooth_l1_loss(net(x, torch.from_numpy(np.concatenate(os_))),
                                torch.from_numpy(np.concatenate(ys)) / scale, beta=0.5)
        opt.zero_grad(); loss.backward(); opt.step()
        run.append(loss.item())
        if (it + 1) % 50 == 0:
            rec = {"it": it + 1, "loss": float(np.mean(run)), "lr": lr, "s_per_it": (time.time() - t0) / 50}
            print(json.dumps(rec), flush=True); log.write(json.dumps(rec) + "\n"); log.flush()
            run, t0 = [], time.time()
        if (it + 1) % 500 == 0 or it + 1 == a.iters:
            torch.save({"net": net.state_dict(), "opt": opt.state_dict(), "it": it + 1}, ck.with_suffix(".tmp"))
            ck.with_suffix(".tmp").replace(ck)


def load_refiner(ckpt):
    """The trained refiner of a `train` checkpoint, in eval mode, on 2 threads."""
    import torch
    torch.set_num_threads(2)
    sd = torch.load(ckpt, weights_only=False)["net"]
    net = network(pretrained=False, channels=int(sd["trunk._conv_stem.weight"].shape[1]))
    net.load_state_dict(sd)
    if net.channels == 7:
        net.render = HypothesisRenderer()
    return net.eval()


def refine_step(net, meshes, diam, image, K, poses, depth_only: bool = False) -> list:
    """One refiner step for the poses [(R, t mm, obj_id)] of image (H,W,3) RGB -> their new t, one batch."""
    import torch
    rois = [hyp_roi(K, t, diam[o]) for _, t, o in poses]
    x = np.stack([np.dstack([r.crop(image), silhouette_roi(meshes[o], K, R, t, r)]
                            + ([net.render(o, K, R, t, r)] if net.channels == 7 else []))
                  for (R, t, o), r in zip(poses, rois)])
    with torch.no_grad():
        v = net(torch.from_numpy(x).permute(0, 3, 1, 2).float() / 255.0,
                torch.tensor([OBJS.index(o) for _, _, o in poses])).numpy()
    v = (v * SCALE).astype(np.float64)
    if depth_only:
        v[:, :2] = 0
    return [apply(K, t, vj, r) for (_, t, _), vj, r in zip(poses, v, rois)]


def refine_results(a):
    ds, (meshes, diam), net = BopDataset(a.split), load_meshes(), load_refiner(a.ckpt)
    ests = read_results(a.inp, check_times=False)
    groups: dict = {}
    for i, e in enumerate(ests):
        groups.setdefault((e.scene_id, e.im_id), []).append(i)
    new = list(ests)
    for (s, im), idx in groups.items():
        img, K = read_rgb(ds.image_path(s, im)), ds.K(s, im)
        ts = [ests[i].t.astype(np.float64) for i in idx]
        for _ in range(a.iters):
            ts = refine_step(net, meshes, diam, img, K, [(ests[i].R, t, ests[i].obj_id) for i, t in zip(idx, ts)],
                             a.depth_only)
        for i, t in zip(idx, ts):
            new[i] = replace(ests[i], t=t)
    write_results(a.out, new)


def bop_with_refiner(ckpt: str, sixd_args: list[str]) -> None:
    """`sixd bop SIXD_ARGS` with PoseEstimator.refine preceded by the refiner (env REFINER_ITERS, default 1)."""
    import sixd_infer.estimator as es
    from sixd_cli.main import app
    net, (meshes, diam) = load_refiner(ckpt), load_meshes()
    iters, edges = int(os.environ.get("REFINER_ITERS", "1")), es.PoseEstimator.refine

    def refine(self, image, pose, mask=None):
        t = np.asarray(pose.t, np.float64)
        if np.isfinite(t).all() and t[2] > 1:
            for _ in range(iters):
                t = refine_step(net, meshes, diam, image, pose.K, [(pose.R, t, int(pose.obj_id))])[0]
            pose.t = t
        return edges(self, image, pose, mask)

    es.PoseEstimator.refine = refine
    sys.argv = ["sixd", "bop", *sixd_args]
    app()


def stat(a):
    ds = BopDataset(a.split)
    for path in a.csv:
        rows = []
        for e in read_results(path, check_times=False):
            gts = [g for g in ds.gt(e.scene_id, e.im_id) if g.obj_id == e.obj_id]
            if not gts:
                continue
            g = min(gts, key=lambda g: np.linalg.norm(g.t - e.t))
            K = ds.K(e.scene_id, e.im_id)
            pe, pg = K @ e.t, K @ g.t
            rot = rotation_error_deg(e.R, g.R)
            rows.append((e.obj_id, 100 * np.log(e.t[2] / g.t[2]), np.linalg.norm(pe[:2] / pe[2] - pg[:2] / pg[2]), rot))
        r = np.array(rows)
        good = r[:, 3] < 30
        per = " ".join(f"{o}:{np.median(r[m, 1]):+.1f}/{np.median(np.abs(r[m, 1])):.1f}"
                       for o in OBJS if (m := good & (r[:, 0] == o)).any())
        print(f"{path}: n {len(r)}, 100 ln(z/z_gt) |median| {np.median(np.abs(r[:, 1])):.2f} bias {np.median(r[:, 1]):+.2f}; "
              f"rotation < 30 deg: n {good.sum()}, |median| {np.median(np.abs(r[good, 1])):.2f} bias {np.median(r[good, 1]):+.2f}, "
              f"centre {np.median(r[good, 2]):.2f} px; per object bias/|error|: {per}")


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    g = sub.add_parser("gen"); g.add_argument("out", type=Path); g.add_argument("roots", nargs="+")
    g.add_argument("--seed", type=int, default=1); g.add_argument("--part", type=int, default=0); g.add_argument("--parts", type=int, default=1)
    g.add_argument("--render", action="store_true", help="add the model drawn at the hypothesis: 7 channels")
    t = sub.add_parser("train"); t.add_argument("run", type=Path); t.add_argument("data", nargs="+"); t.add_argument("--iters", type=int, default=5000)
    t.add_argument("--lr", type=float, default=3e-4); t.add_argument("--init", help="a checkpoint to start from (not resumed)")
    t.add_argument("--channels", type=int, choices=(4, 7), help="train on the pairs' first C channels only")
    p = sub.add_parser("apply"); p.add_argument("split"); p.add_argument("inp"); p.add_argument("ckpt"); p.add_argument("out")
    p.add_argument("--iters", type=int, default=2); p.add_argument("--depth-only", action="store_true")
    s = sub.add_parser("stat"); s.add_argument("split"); s.add_argument("csv", nargs="+")
    b = sub.add_parser("bop"); b.add_argument("ckpt"); b.add_argument("sixd_args", nargs=argparse.REMAINDER)
    a = ap.parse_args()
    if a.cmd == "bop":
        return bop_with_refiner(a.ckpt, a.sixd_args)
    {"gen": generate, "train": train, "apply": refine_results, "stat": stat}[a.cmd](a)


if __name__ == "__main__":
    main()
