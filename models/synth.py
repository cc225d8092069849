"""Synthetic BOP-format training data: rendered objects on random backgrounds.

`generate` writes one BOP scene folder `out_dir/train/{scene_id:06d}/` (rgb/, depth/, mask_visib/,
scene_camera.json, scene_gt.json, scene_gt_info.json) and `out_dir/camera.json`.
Each image depends only on (seed, scene_id, im_id), so runs are reproducible and can be split.

Realism levers, sampled per image: procedural backgrounds (multi-scale value noise, gradients,
stripes, checkers, random rectangles / ellipses / polygons / lines; or photos from a folder),
random light direction / ambient / diffuse, per-object colour jitter and specular, random
distractor shapes (boxes, spheres, cylinders, capsules, cones), some placed between the camera and an
object to occlude it, Gaussian blur, sensor noise, brightness / contrast / white-balance jitter.
"""

from __future__ import annotations

import json
import os
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

from sixd_infer.errors import SixdError
from sixd_infer.objects import LMO_K

from .render import (Light, Material, Mesh, RenderOutput, _light_vec, _parse_objects, load_mesh, make_renderer, mask_bbox,
                     mesh_from_trimesh)


# Fast PNG settings (zlib level 1, SUB filter; Huffman-only for the noisy RGB): ~3x faster than defaults.
_SUB = [cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_SUB] if hasattr(cv2, "IMWRITE_PNG_FILTER") else []
_PNG = [cv2.IMWRITE_PNG_COMPRESSION, 1] + _SUB
_PNG_RGB = _PNG + [cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_HUFFMAN_ONLY]
_IMG_EXT = (".jpg", ".jpeg", ".png", ".bmp", ".webp")


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """(3,3) rotation uniform on SO(3) (normalised Gaussian quaternion, Shoemake 1992)."""
    q = rng.standard_normal(4)
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


POSES = ("uniform", "tabletop")


def axis_rotation(axis: int, angle: float) -> np.ndarray:
    """(3,3) rotation by angle (radians) about the coordinate axis 0 (x), 1 (y) or 2 (z)."""
    c, s = np.cos(angle), np.sin(angle)
    i, j = [a for a in range(3) if a != axis]
    R = np.eye(3)
    R[i, i], R[i, j], R[j, i], R[j, j] = c, -s, s, c
    return R


def camera_from_table(elevation: float, roll: float) -> np.ndarray:
    """(3,3) rotation table -> camera for a camera looking at a table plane (table z up) from
    `elevation` radians above it (0: level, pi/2: straight down), rotated by `roll` radians about
    its optical axis. Camera frame: OpenCV (x right, y down, z forward)."""
    up = np.array([0.0, -np.cos(elevation), -np.sin(elevation)])   # table z in the camera frame
    x = np.array([1.0, 0.0, 0.0])                                  # table x: level, to the right
    return axis_rotation(2, roll) @ np.stack([x, np.cross(up, x), up], axis=1)


class TabletopPoses:
    """Object rotations as on a table seen from the upper hemisphere, the way LINEMOD-style data is
    photographed (and BOP's PBR renders are made): each object rests upright as modelled (model z
    up; LINEMOD models were scanned standing on their marker board) with probability p_upright, or
    in one of its quasi-static stable poses (trimesh.poses.compute_stable_poses, drawn by their
    probability), turned about the table normal uniformly; a fraction p_uniform of the rotations
    stays uniform on SO(3) for coverage. Camera: elevation uniform in `elevation_deg`, roll normal
    with sd `roll_deg`, shared by the objects of one image."""

    def __init__(self, meshes: dict, p_upright: float = 0.5, p_uniform: float = 0.15,
                 elevation_deg=(10.0, 85.0), roll_deg: float = 10.0):
        import trimesh
        self.p_upright, self.p_uniform = p_upright, p_uniform
        self.elevation = np.radians(elevation_deg)
        self.roll = np.radians(roll_deg)
        self.rest = {}
        for o, m in meshes.items():
            T, prob = trimesh.poses.compute_stable_poses(trimesh.Trimesh(m.vertices, m.faces, process=False),
                                                         n_samples=1)
            self.rest[o] = (np.asarray(T)[:, :3, :3], np.asarray(prob) / np.sum(prob))

    def camera(self, rng: np.random.Generator) -> np.ndarray:
        """(3,3) table -> camera rotation for one image."""
        roll = float(np.clip(rng.normal(0, self.roll), -3 * self.roll, 3 * self.roll))
        return camera_from_table(float(rng.uniform(*self.elevation)), roll)

    def rotation(self, rng: np.random.Generator, obj: int, cam: np.ndarray) -> np.ndarray:
        """(3,3) model -> camera rotation of object obj under the image's camera rotation cam."""
        u = rng.random()
        if u < self.p_uniform:
            return random_rotation(rng)
        if u < self.p_uniform + self.p_upright:
            rest = np.eye(3)
        else:
            Rs, prob = self.rest[obj]
            rest = Rs[rng.choice(len(prob), p=prob)]
        return cam @ axis_rotation(2, rng.uniform(0, 2 * np.pi)) @ rest


# ----------------------------------------------------------------------------------- backgrounds


class BackgroundSampler:
    """Random (H,W,3) uint8 RGB backgrounds: procedural, or photos from `image_dir` (a fraction
    `photo_fraction` of the time), and photo textures for clutter (`texture`)."""

    def __init__(self, width: int, height: int, image_dir=None, photo_fraction: float = 0.5):
        self.W, self.H = int(width), int(height)
        self.photo_fraction = float(photo_fraction)
        self._textures: list[np.ndarray] | None = None
        self.w, self.h = max(2, self.W // 4), max(2, self.H // 4)  # procedural base resolution
        ys, xs = np.mgrid[0:self.h, 0:self.w].astype(np.float32) * 4
        self.xs, self.ys = xs, ys
        self.files = []
        if image_dir is not None:
            d = Path(image_dir)
            if not d.is_dir():
                raise SixdError(f"background folder not found: {d}")
            self.files = sorted(str(p) for p in d.rglob("*") if p.suffix.lower() in _IMG_EXT)
            if not self.files:
                raise SixdError(f"no images ({', '.join(_IMG_EXT)}) in background folder {d}")

    def _colors(self, rng, n):
        return rng.random((n, 3)).astype(np.float32)

    def value_noise(self, rng, octaves=None) -> np.ndarray:
        """(H/4,W/4) float32 in [0,1]: sum of bicubic-upsampled random grids (value noise, fBm)."""
        octaves = octaves or int(rng.integers(1, 5))
        base = int(rng.integers(2, 12))
        acc = np.zeros((self.h, self.w), np.float32)
        amp, tot = 1.0, 0.0
        for o in range(octaves):
            c = base * 2 ** o
            g = rng.random((max(2, c * self.H // self.W), c)).astype(np.float32)
            acc += amp * cv2.resize(g, (self.w, self.h), interpolation=cv2.INTER_CUBIC)
            tot += amp
            amp *= float(rng.uniform(0.35, 0.7))
        acc /= tot
        lo, hi = acc.min(), acc.max()
        return (acc - lo) / max(hi - lo, 1e-6)

    def _pattern(self, rng) -> np.ndarray:
        """(H/4,W/4) float32 in [0,1]: gradient, stripes or checkers along a random direction (periods
        in full-resolution px)."""
        a = rng.uniform(0, np.pi)
        u = np.float32(np.cos(a)) * self.xs + np.float32(np.sin(a)) * self.ys
        kind = rng.integers(3)
        if kind == 0:
            return (u - u.min()) / max(float(u.max() - u.min()), 1e-6)
        period = float(rng.uniform(16, 160))
        if kind == 1:
            s = 0.5 + 0.5 * np.sin(u * np.float32(2 * np.pi / period))
            return s if rng.random() < 0.5 else (s > 0.5).astype(np.float32)
        w = -np.float32(np.sin(a)) * self.xs + np.float32(np.cos(a)) * self.ys
        return ((np.floor(u / period) + np.floor(w / period)) % 2).astype(np.float32)

    def procedural(self, rng) -> np.ndarray:
        """Base texture made at 1/4 resolution and upsampled (cheap, smooth), then sharp shapes."""
        kind = rng.integers(4)
        c = self._colors(rng, 3)
        if kind == 0:  # flat colour
            img = np.broadcast_to(c[0], (self.h, self.w, 3))
        elif kind == 1:  # coloured value noise (2 colours) or per-channel noise
            if rng.random() < 0.5:
                n = self.value_noise(rng)[:, :, None]
                img = c[0] * (1 - n) + c[1] * n
            else:
                img = np.stack([self.value_noise(rng) for _ in range(3)], -1)
        else:  # gradient / stripes / checkers
            p = self._pattern(rng)[:, :, None]
            img = c[0] * (1 - p) + c[1] * p
        if rng.random() < 0.5:  # shading-like modulation
            m = self.value_noise(rng, octaves=2)[:, :, None]
            img = img * (1 - 0.5 * float(rng.random()) * m)
        img = np.clip(img * 255, 0, 255).astype(np.uint8)
        img = cv2.resize(img, (self.W, self.H), interpolation=cv2.INTER_LINEAR)
        self._shapes(rng, img, int(rng.integers(0, 25)))
        return img

    def _shapes(self, rng, img, n):
        """Draw n random filled rectangles / ellipses / polygons / thick lines in place."""
        W, H = self.W, self.H
        for _ in range(n):
            col = tuple(int(x) for x in rng.integers(0, 256, 3))
            k = rng.integers(4)
            cx, cy = int(rng.integers(0, W)), int(rng.integers(0, H))
            s = int(rng.integers(8, max(W, H) // 3))
            if k == 0:
                cv2.rectangle(img, (cx - s // 2, cy - s // 3), (cx + s // 2, cy + s // 3), col, -1)
            elif k == 1:
                cv2.ellipse(img, (cx, cy), (s // 2, max(2, int(s * rng.uniform(0.2, 0.6)))),
                            float(rng.uniform(0, 180)), 0, 360, col, -1)
            elif k == 2:
                pts = (np.array([cx, cy]) + rng.integers(-s, s, (int(rng.integers(3, 7)), 2))).astype(np.int32)
                cv2.fillPoly(img, [pts], col)
            else:
                cv2.line(img, (cx, cy), (int(rng.integers(0, W)), int(rng.integers(0, H))), col, int(rng.integers(1, 12)))

    def photo(self, rng) -> np.ndarray:
        path = self.files[int(rng.integers(len(self.files)))]
        im = cv2.imread(path, cv2.IMREAD_COLOR)
        if im is None:
            raise SixdError(f"cannot read background image {path}")
        h, w = im.shape[:2]
        s = rng.uniform(0.15, 1.0)  # random crop with the output aspect ratio: textures at many scales
        cw = max(1, int(min(w, h * self.W / self.H) * s))
        ch = max(1, int(cw * self.H / self.W))
        x0, y0 = int(rng.integers(0, w - cw + 1)), int(rng.integers(0, h - ch + 1))
        im = cv2.resize(im[y0:y0 + ch, x0:x0 + cw], (self.W, self.H), interpolation=cv2.INTER_AREA)
        if rng.random() < 0.5:
            im = im[:, ::-1]
        if rng.random() < 0.5:
            im = im[::-1]
        return np.ascontiguousarray(im[:, :, ::-1])

    def texture(self, rng, w: int, h: int) -> np.ndarray:
        """(h,w,3) uint8 RGB: a random crop (2-60 % of the side) of a photo from the folder, or a
        procedural texture when there is none. Photos are read once, at most 640 px on a side."""
        if not self.files:
            return cv2.resize(self.procedural(rng), (w, h), interpolation=cv2.INTER_AREA)
        if self._textures is None:
            self._textures = []
            for path in self.files:
                im = cv2.imread(path, cv2.IMREAD_COLOR)
                if im is None:
                    raise SixdError(f"cannot read background image {path}")
                f = 640.0 / max(im.shape[:2])
                if f < 1:
                    im = cv2.resize(im, None, fx=f, fy=f, interpolation=cv2.INTER_AREA)
                self._textures.append(np.ascontiguousarray(im[:, :, ::-1]))
        im = self._textures[int(rng.integers(len(self._textures)))]
        H, W = im.shape[:2]
        s = rng.uniform(0.02, 0.6)
        cw = max(2, int(W * s))
        ch = max(2, min(H, int(cw * h / max(w, 1))))
        x0, y0 = int(rng.integers(0, W - cw + 1)), int(rng.integers(0, H - ch + 1))
        return cv2.resize(im[y0:y0 + ch, x0:x0 + cw], (w, h), interpolation=cv2.INTER_LINEAR)

    def __call__(self, rng) -> np.ndarray:
        if self.files and rng.random() < self.photo_fraction:
            return self.photo(rng)
        return self.procedural(rng)


# ------------------------------------------------------------------------------------ distractors


def distractor_library(rng: np.random.Generator, n: int = 32) -> list[Mesh]:
    """n random primitive meshes (box, sphere/ellipsoid, cylinder, capsule, cone) with max extent 1
    (scale them through R), colours uniform or two-tone, meant to be tinted by Material.color_gain."""
    import trimesh

    out = []
    for i in range(n):
        k = i % 5
        if k == 0:
            tm = trimesh.creation.box(extents=rng.uniform(0.2, 1.0, 3))
        elif k == 1:
            tm = trimesh.creation.icosphere(subdivisions=2, radius=0.5)
            tm.apply_scale(rng.uniform(0.4, 1.0, 3))
        elif k == 2:
            tm = trimesh.creation.cylinder(radius=rng.uniform(0.1, 0.5), height=rng.uniform(0.3, 1.0), sections=24)
        elif k == 3:
            tm = trimesh.creation.capsule(height=rng.uniform(0.2, 0.6), radius=rng.uniform(0.1, 0.25), count=[12, 12])
        else:
            tm = trimesh.creation.cone(radius=rng.uniform(0.2, 0.5), height=rng.uniform(0.4, 1.0), sections=24)
        out.append(_unit_white_mesh(tm, rng, flat=k in (0, 2, 4), name=f"distractor{i}"))
    return out


def _unit_white_mesh(tm, rng: np.random.Generator, flat: bool, name: str) -> Mesh:
    """A distractor Mesh from a trimesh: centred, scaled to max extent 1 (scale it through R), white,
    two-tone (split by a random plane) half the time; tinted later by Material.color_gain."""
    tm.apply_translation(-tm.bounds.mean(0))
    tm.apply_scale(1.0 / tm.extents.max())
    mesh = mesh_from_trimesh(tm, color=(1.0, 1.0, 1.0), flat=flat, name=name)
    if rng.random() < 0.5:
        c2 = rng.uniform(0.2, 1.0, 3).astype(np.float32)
        side = mesh.vertices @ rng.standard_normal(3).astype(np.float32) > 0
        mesh.colors[side] = c2
    return mesh


def confuser_mesh(mesh: Mesh, target: Mesh, min_faces: int = 2000) -> Mesh:
    """A look-alike in a target object's colours: the distractor mesh (centred, max extent 1) subdivided
    until it has at least min_faces faces, each vertex coloured as the target's vertex nearest to it once
    the target too is centred and scaled to max extent 1. The target's colour layout on another shape,
    as the things of an object's colour that a detector takes for it on LM-O's table (a dark blue pot for
    the holepuncher, red-brown cards for the ape and the cat)."""
    from scipy.spatial import cKDTree
    import trimesh

    v, f = mesh.vertices.astype(np.float64), mesh.faces
    attrs = {"normals": mesh.normals.astype(np.float64)}
    while len(f) < min_faces:
        v, f, attrs = trimesh.remesh.subdivide(v, f, vertex_attributes=attrs)
    tv = target.vertices.astype(np.float64)
    tv = (tv - 0.5 * (tv.min(0) + tv.max(0))) / max(float(np.ptp(tv, axis=0).max()), 1e-9)
    _, nearest = cKDTree(tv).query(v - 0.5 * (v.min(0) + v.max(0)))
    colors, name = np.ascontiguousarray(target.colors[nearest]), f"confuser:{mesh.name}:{target.name}"
    if f is mesh.faces:                    # dense enough already: share its geometry, only the colours are new
        return Mesh(mesh.vertices, mesh.faces, colors, mesh.normals, name)
    n = attrs["normals"] / np.maximum(np.linalg.norm(attrs["normals"], axis=1, keepdims=True), 1e-12)
    return Mesh(v.astype(np.float32), f.astype(np.int32), colors, n.astype(np.float32), name)


def _confuse(rng, distractors, meshes, p: float, cache: dict):
    """The distractors [(mesh, sR, t, Material)], each turned with probability p into a look-alike of a
    target object drawn from meshes (`confuser_mesh`), with a target's material jitter (its colours are
    the look-alike's own); cache: (id of a library mesh, obj id) -> Mesh, filled as needed (the library
    lives as long as the cache)."""
    objs = sorted(meshes)
    out = []
    for mesh, sR, t, mat in distractors:
        if rng.random() < p:
            o = objs[int(rng.integers(len(objs)))]
            key = (id(mesh), o)
            if key not in cache:
                cache[key] = confuser_mesh(mesh, meshes[o])
            mesh, mat = cache[key], _sample_material(rng)
        out.append((mesh, sR, t, mat))
    return out


MESH_SUFFIXES = (".obj", ".stl", ".ply", ".off", ".glb")


def mesh_distractor_library(folder, rng: np.random.Generator, n: int = 96, max_faces: int = 60_000) -> list[Mesh]:
    """Up to n meshes drawn from the mesh files under folder (any depth; .obj .stl .ply .off .glb, read
    by trimesh): real object shapes as distractors and clutter beside the primitives (for example
    pybullet_data's 1,000 random_urdfs and its robot links, README), each made as the primitives are
    (`_unit_white_mesh`). Files that do not read as a non-empty triangle mesh of at most max_faces
    faces are skipped. Raises SixdError when none is usable."""
    import trimesh

    folder = Path(folder)
    if not folder.is_dir():
        raise SixdError(f"distractor mesh folder {folder} not found; give a folder of .obj/.stl/.ply files")
    files = sorted(p for p in folder.rglob("*") if p.suffix.lower() in MESH_SUFFIXES and p.is_file())
    out = []
    for i in rng.permutation(len(files)):
        if len(out) >= n:
            break
        try:
            tm = trimesh.load(files[i], force="mesh", process=True)
        except Exception:  # noqa: BLE001 - a file trimesh cannot read is skipped, as documented
            continue
        if not isinstance(tm, trimesh.Trimesh) or len(tm.faces) == 0 or len(tm.faces) > max_faces \
                or tm.extents.max() <= 0:
            continue
        out.append(_unit_white_mesh(tm, rng, flat=False, name=f"mesh:{files[i].name}"))
    if not out:
        raise SixdError(f"no usable mesh under {folder} (looked for {', '.join(MESH_SUFFIXES)} files)")
    return out


# ------------------------------------------------------------------------------------- generator


def _sample_light(rng, up=None) -> Light:
    """Random directional light. up: (3,) table normal in the camera frame for tabletop scenes
    (light from above the table, as from a ceiling, and a brighter ambient), None: any direction."""
    if up is None:
        d = rng.standard_normal(3)
        d[2] = -abs(d[2]) - 0.3  # towards the camera side
        return Light(direction=tuple(d / np.linalg.norm(d)), ambient=float(rng.uniform(0.15, 0.55)),
                     diffuse=float(rng.uniform(0.4, 1.0)))
    d = np.asarray(up, np.float64) + rng.normal(0, 0.6, 3)
    d[2] = -abs(d[2]) - 0.1
    return Light(direction=tuple(d / np.linalg.norm(d)), ambient=float(rng.uniform(0.3, 0.65)),
                 diffuse=float(rng.uniform(0.35, 0.9)))


def _harsh_light(rng) -> Light:
    """A hard directional light from any side of the camera's hemisphere, grazing included (its
    direction's z uniform in [-1, 0): towards the camera side), ambient 0.03-0.3, diffuse 0.7-1.3
    (a sum above 1 saturates the lit side, as an overexposed photo does)."""
    a = rng.uniform(0, 2 * np.pi)
    z = -rng.uniform(0.02, 1.0)
    r = np.sqrt(1 - z * z)
    return Light(direction=(float(r * np.cos(a)), float(r * np.sin(a)), float(z)),
                 ambient=float(rng.uniform(0.03, 0.3)), diffuse=float(rng.uniform(0.7, 1.3)))


def _with_detail(rng, targets, p: float):
    """targets [(obj_id, R, t, Material)] with, for each with probability p, surface detail added to its
    Material: amplitude U(0.1, 0.35), coarsest wavelength log-uniform in 1.5-12 mm, a random pattern."""
    out = []
    for o, R, t, m in targets:
        if rng.random() < p:
            m = replace(m, detail=float(rng.uniform(0.1, 0.35)),
                        detail_mm=float(np.exp(rng.uniform(np.log(1.5), np.log(12.0)))),
                        detail_seed=int(rng.integers(1 << 30)))
        out.append((o, R, t, m))
    return out


def _sample_material(rng) -> Material:
    gain = rng.uniform(0.8, 1.2) * (1 + rng.normal(0, 0.06, 3))
    spec = float(rng.uniform(0.0, 0.35)) if rng.random() < 0.5 else 0.0
    return Material(color_gain=tuple(np.clip(gain, 0.3, 2.0)), specular=spec, shininess=float(rng.uniform(5, 60)))


def _translation_for(rng, K, W, H, z, margin, mesh: Mesh, R):
    """t (3,) mm so that the mesh bbox centre is at depth z and projects inside the image
    (uniform in [margin, size - margin] px)."""
    u = rng.uniform(margin * W, (1 - margin) * W - 1)
    v = rng.uniform(margin * H, (1 - margin) * H - 1)
    return _translation_at(K, u, v, z, mesh, R)


def _translation_at(K, u, v, z, mesh: Mesh, R):
    """t (3,) mm putting the mesh bbox centre at depth z mm on the ray of pixel (u, v)."""
    return np.linalg.solve(K, np.array([u, v, 1.0])) * z - R @ mesh.center


def _translation_near(rng, K, W, H, zmin, zmax, margin, mesh: Mesh, R, c_a, r_a):
    """t (3,) mm placing the mesh bbox centre in front of or behind the centre c_a (3,) mm of an
    object of radius r_a mm: depth c_a z +- 0.5-1.5 (r_a + r), image offset 0.2-0.8 (r_a + r)
    projected, so that the two overlap in the image (an occluder and its occludee)."""
    rr = r_a + mesh.radius
    z = float(np.clip(c_a[2] + rng.choice([-1.0, 1.0]) * rng.uniform(0.5, 1.5) * rr, zmin, zmax))
    p = K @ c_a
    ang = rng.uniform(0, 2 * np.pi)
    rho = rng.uniform(0.2, 0.8) * rr * K[0, 0] / z
    u = np.clip(p[0] / p[2] + rho * np.cos(ang), margin * W, (1 - margin) * W - 1)
    v = np.clip(p[1] / p[2] + rho * np.sin(ang), margin * H, (1 - margin) * H - 1)
    return _translation_at(K, u, v, z, mesh, R)


def _postprocess(rng, img: np.ndarray, noise_bank: np.ndarray) -> np.ndarray:
    """Blur, brightness / contrast / white balance (one LUT) and Gaussian noise on (H,W,3) uint8."""
    H, W = img.shape[:2]
    if rng.random() < 0.6:
        img = cv2.GaussianBlur(img, (0, 0), float(rng.uniform(0.3, 1.4)))
    a = rng.uniform(0.75, 1.25) * rng.uniform(0.92, 1.08, 3)
    b = rng.uniform(-25, 25)
    lut = np.clip(np.arange(256)[:, None] * a[None, :] + b, 0, 255).astype(np.uint8).reshape(256, 1, 3)
    img = cv2.LUT(img, lut)
    sigma = float(rng.uniform(0, 7))
    if sigma > 0.3:
        oy, ox = int(rng.integers(0, noise_bank.shape[0] - H + 1)), int(rng.integers(0, noise_bank.shape[1] - W + 1))
        out = cv2.scaleAdd(noise_bank[oy:oy + H, ox:ox + W], sigma, img.astype(np.float32))
        img = np.clip(out, 0, 255, out=out).astype(np.uint8)
    return img


def generate(models_dir, obj_ids: list[int], n_images: int, out_dir, seed: int = 0, K=None,
             width: int = 640, height: int = 480, dist_range_mm=(500.0, 1300.0), objects_per_image=(1, 1),
             n_distractors=(0, 3), backend: str = "auto", scene_id: int = 0, progress=None,
             backgrounds_dir=None, min_visib_fract: float = 0.1, center_margin: float = 0.05,
             split: str = "train", poses: str = "uniform", cluster: float = 0.0, clutter=(0, 0),
             photo_fraction: float = 0.5, occluders: float = 0.0, distractor_meshes=None,
             table: float = 0.0, confusers: float = 0.0, harsh_light: float = 0.0,
             detail: float = 0.0, shadows: float = 0.0, plain_clutter: float = 0.0) -> dict:
    """Render n_images synthetic BOP images of the objects obj_ids (BOP ids, models_dir/obj_XXXXXX.ply).

    K: (3,3) intrinsics (default LM-O), image width x height px. dist_range_mm: (min, max) depth of
    the object centre, mm. objects_per_image, n_distractors: inclusive (min, max) counts; targets are
    drawn from obj_ids with replacement. backend: 'auto' | 'gl' | 'numpy'. progress: callable
    (done, total) or None. backgrounds_dir: optional folder of photos used for half the backgrounds.
    min_visib_fract: resample a scene (up to 10 times) while some target is less visible than this.
    center_margin: object centres project into [margin, 1 - margin] x image size.
    poses: 'uniform' (rotations uniform on SO(3), light from anywhere) or 'tabletop'
    (TabletopPoses: resting on a table seen from above, light from above).
    cluster: probability that each target after the first is placed overlapping one placed before
    it, nearer or farther by 0.5-1.5 times their radii, so that targets occlude each other as in
    LM-O (0: targets anywhere in the image; the output is then as before, byte for byte).
    clutter: inclusive (min, max) count of extra photo-textured shapes per image placed beside and
    behind the targets at about their depth, touching or partly covering them (the cluttered tables of
    LM-O); each is shaded under the scene's light and textured in the image plane by a crop of a
    background photo (`_sample_clutter`). (0, 0): none, and the output is as before, byte for byte.
    photo_fraction: share of the backgrounds that are photos from backgrounds_dir (0.5 before).
    occluders: probability that each target gets a photo-textured shape in front of it, below its centre
    in the image, hiding its lower part as the things in front of an object on a table do
    (`_sample_front_occluders`). 0: none, and the output is as before, byte for byte.
    distractor_meshes: optional folder of mesh files (`mesh_distractor_library`) whose shapes join the
    primitives as distractors and clutter; None: primitives only, the output as before, byte for byte.
    table: probability (needs poses='tabletop') that an image's targets rest on one table plane, drawn in
    perspective under them with a photo, procedural or marker-board texture (`_table_plane`; the
    background photo stays above its horizon and beyond 4 m): the targets move along their rays until
    each one's lowest point touches the plane (`_rest_on_table`; about 9 in 10 can), and the plane
    hides what other shapes it cuts. 0: no table, and the output is as before, byte for byte.
    confusers: probability that each distractor becomes a look-alike of one of the objects (its shape,
    the object's colour layout: `confuser_mesh`), the false positives a detector meets on a real table.
    0: none, and the output is as before, byte for byte.
    harsh_light: probability that an image's light is a hard one from any side (`_harsh_light`: little
    ambient, a strong directional term up to grazing, overexposed where it is strongest), so that a
    network learns an object's extent apart from its shading. 0: the output is as before, byte for byte.
    detail: probability that each target gets fine surface detail fixed to its surface (`_with_detail`:
    value noise of amplitude 0.1-0.35 and coarsest wavelength 1.5-12 mm, which shrinks in px with depth
    as a real surface's texture does, unlike the scanned vertex colours' few mm), so that a network
    cannot read the density of an object's detail as its depth. Drawn from a stream of its own, so the
    scenes are those of detail 0; 0: the output is as before, byte for byte.
    shadows: probability that an image's shapes cast shadows from its directional light onto one another,
    onto themselves and onto the table plane (`cast_shadows`: a shadow map from the light's side, soft-edged,
    taking 55-95 % of the direct light), as every real object on a lit table has and a PBR render draws.
    Drawn from a stream of its own, so the scenes are those of shadows 0; 0: the output is as before, byte
    for byte.
    plain_clutter: probability that each clutter shape and front occluder keeps a plain colour (a random tint
    of its white or two-tone albedo, under the scene's light) instead of a photo texture, as the painted and
    plastic things that stand beside and in front of LM-O's objects are. Drawn from a stream of its own,
    so the scenes are those of plain_clutter 0; 0: the output is as before, byte for byte.

    Writes out_dir/camera.json and out_dir/train/{scene_id:06d}/ (BOP layout; depth uint16 mm,
    depth_scale 1). scene_gt_info: bbox_obj from the full silhouette (may extend past the image),
    px_count_all = full-silhouette pixels inside the image, bbox_visib / px_count_visib from
    mask_visib, visib_fract = px_count_visib / px_count_all.
    Returns {"scene_dir", "n_images", "n_instances", "seconds", "images_per_s"}."""
    obj_ids = [int(o) for o in obj_ids]
    if not obj_ids:
        raise SixdError("no objects given; pass at least one BOP object id")
    if n_images < 1:
        raise SixdError(f"n_images must be >= 1, got {n_images}")
    lo, hi = (int(x) for x in objects_per_image)
    dlo, dhi = (int(x) for x in n_distractors)
    if not (1 <= lo <= hi) or not (0 <= dlo <= dhi):
        raise SixdError(f"bad count ranges objects_per_image={objects_per_image}, n_distractors={n_distractors}")
    if poses not in POSES:
        raise SixdError(f"unknown poses {poses!r}; use one of {', '.join(POSES)}")
    if not 0.0 <= float(cluster) <= 1.0:
        raise SixdError(f"cluster must be a probability in [0, 1], got {cluster}")
    clo, chi = (int(x) for x in clutter)
    if not 0 <= clo <= chi:
        raise SixdError(f"bad clutter range {clutter}; give (min, max) with 0 <= min <= max")
    if not 0.0 <= float(photo_fraction) <= 1.0:
        raise SixdError(f"photo_fraction must be in [0, 1], got {photo_fraction}")
    if not 0.0 <= float(occluders) <= 1.0:
        raise SixdError(f"occluders must be a probability in [0, 1], got {occluders}")
    if not 0.0 <= float(table) <= 1.0:
        raise SixdError(f"table must be a probability in [0, 1], got {table}")
    if not 0.0 <= float(confusers) <= 1.0:
        raise SixdError(f"confusers must be a probability in [0, 1], got {confusers}")
    if not 0.0 <= float(harsh_light) <= 1.0:
        raise SixdError(f"harsh_light must be a probability in [0, 1], got {harsh_light}")
    if not 0.0 <= float(detail) <= 1.0:
        raise SixdError(f"detail must be a probability in [0, 1], got {detail}")
    if not 0.0 <= float(shadows) <= 1.0:
        raise SixdError(f"shadows must be a probability in [0, 1], got {shadows}")
    if not 0.0 <= float(plain_clutter) <= 1.0:
        raise SixdError(f"plain_clutter must be a probability in [0, 1], got {plain_clutter}")
    if table > 0 and poses != "tabletop":
        raise SixdError("a table plane needs --poses tabletop (the camera must look down at a table)")
    zmin, zmax = (float(x) for x in dist_range_mm)
    if not (0 < zmin <= zmax):
        raise SixdError(f"bad dist_range_mm {dist_range_mm}; give (min, max) in mm, min > 0")
    K = LMO_K.copy() if K is None else np.asarray(K, np.float64).reshape(3, 3)
    W, H = int(width), int(height)
    models_dir = Path(models_dir)
    meshes = {o: load_mesh(models_dir / f"obj_{o:06d}.ply") for o in sorted(set(obj_ids))}
    prior = TabletopPoses(meshes) if poses == "tabletop" else None

    out_dir = Path(out_dir)
    scene_dir = out_dir / split / f"{scene_id:06d}"
    for sub in ("rgb", "depth", "mask_visib"):
        (scene_dir / sub).mkdir(parents=True, exist_ok=True)
    with open(out_dir / "camera.json", "w") as f:
        json.dump({"cx": float(K[0, 2]), "cy": float(K[1, 2]), "depth_scale": 1.0, "fx": float(K[0, 0]),
                   "fy": float(K[1, 1]), "height": H, "width": W}, f, indent=2)

    renderer = make_renderer(W, H, backend)
    g = np.random.default_rng([seed, scene_id, 1_000_003])
    library = distractor_library(g)
    noise_bank = g.standard_normal((H + 64, W + 64, 3)).astype(np.float32)
    if distractor_meshes is not None:
        library += mesh_distractor_library(distractor_meshes, np.random.default_rng([seed, scene_id, 2_000_003]))
    backgrounds = BackgroundSampler(W, H, backgrounds_dir, photo_fraction)
    confuser_cache: dict = {}
    if table > 0 or shadows > 0:
        vs, us = np.mgrid[0:H, 0:W].astype(np.float64)
        rays = np.stack([us, vs, np.ones_like(us)], -1) @ np.linalg.inv(K).T

    scene_camera, scene_gt, scene_gt_info = {}, {}, {}
    n_inst = 0
    t0 = time.time()
    pool = ThreadPoolExecutor(max_workers=2)
    pending = []
    try:
        for im_id in range(n_images):
            rng = np.random.default_rng([seed, scene_id, im_id])
            for _attempt in range(10):
                cam = prior.camera(rng) if prior is not None else None
                targets = _sample_targets(rng, meshes, obj_ids, lo, hi, K, W, H, zmin, zmax, center_margin,
                                          prior, cam, cluster)
                plane_d = None
                if table > 0 and rng.random() < table:
                    targets, plane_d = _rest_on_table(targets, meshes, cam[:, 2])
                distractors = _sample_distractors(rng, library, targets, dlo, dhi, K, W, H, zmin, zmax)
                if confusers > 0:
                    distractors = _confuse(rng, distractors, meshes, float(confusers), confuser_cache)
                clutter_objs = _sample_clutter(rng, library, meshes, targets, clo, chi, K) if chi > 0 else []
                if occluders > 0:
                    clutter_objs += _sample_front_occluders(rng, library, meshes, targets, float(occluders), K)
                light = _sample_light(rng, None if cam is None else cam[:, 2])
                if harsh_light > 0 and rng.random() < harsh_light:
                    light = _harsh_light(rng)
                if detail > 0:
                    targets = _with_detail(np.random.default_rng([seed, scene_id, im_id, 4_000_037]), targets, detail)
                textured = list(range(len(clutter_objs)))
                if plain_clutter > 0 and clutter_objs:
                    clutter_objs, textured = _plain_clutter(np.random.default_rng([seed, scene_id, im_id, 6_000_029]),
                                                            clutter_objs, float(plain_clutter))
                objs = [(meshes[o], R, t, m) for o, R, t, m in targets] + distractors + clutter_objs
                out = renderer.render(objs, K, light)
                infos = []
                for i, (o, R, t, _) in enumerate(targets):
                    visib = out.inst == i
                    _, n_all, bbox_obj = renderer.full_mask_stats(meshes[o], R, t, K, inst=out.inst, index=i)
                    n_vis = int(visib.sum())
                    infos.append({"bbox_obj": bbox_obj, "bbox_visib": mask_bbox(visib), "px_count_all": n_all,
                                  "px_count_valid": n_vis, "px_count_visib": n_vis,
                                  "visib_fract": float(min(1.0, n_vis / n_all)) if n_all > 0 else 0.0})
                if min(x["visib_fract"] for x in infos) >= min_visib_fract:
                    break
            img = backgrounds(rng)
            if plane_d is not None:
                prgb, pz = _table_plane(rng, rays, cam[:, 2], cam[:, 0], cam[:, 1], plane_d,
                                        _table_texture(rng, backgrounds), light)
                hidden = (out.inst >= len(targets)) & (pz > 0) & (pz < out.depth)    # shapes the table cuts
                out = RenderOutput(out.rgb, np.where(hidden | (out.inst < 0), pz, out.depth).astype(np.float32),
                                   np.where(hidden, -1, out.inst).astype(out.inst.dtype))
                bg = (out.inst < 0) & (pz > 0)
            if shadows > 0:
                srng = np.random.default_rng([seed, scene_id, im_id, 5_000_011])
                if srng.random() < shadows:
                    w = cast_shadows(renderer, objs, K, light, out.depth, rays, srng)
                    amb = renderer.render([(m_, R_, t_, replace(mt, specular=0.0)) for m_, R_, t_, mt in _parse_objects(objs)],
                                          K, replace(light, diffuse=0.0)).rgb
                    ws = w[..., None]
                    out = RenderOutput(np.clip(np.rint(out.rgb * (1 - ws) + amb * ws), 0, 255).astype(np.uint8),
                                       out.depth, out.inst)
                    if plane_d is not None:
                        lam = max(float(cam[:, 2] @ _light_vec(light)), 0.0)
                        f = (light.ambient + light.diffuse * lam * (1 - w)) / max(light.ambient + light.diffuse * lam, 1e-9)
                        prgb = np.clip(np.rint(prgb * f[..., None]), 0, 255).astype(np.uint8)
            if plane_d is not None:
                img[bg] = prgb[bg]
            fg = out.inst >= 0
            img[fg] = out.rgb[fg]
            if clutter_objs:
                _texture_clutter(rng, img, out, backgrounds, [len(objs) - len(clutter_objs) + j for j in textured])
            img = _postprocess(rng, img, noise_bank)
            depth = np.clip(np.rint(out.depth), 0, 65535).astype(np.uint16)
            name = f"{im_id:06d}"
            jobs = [(scene_dir / "rgb" / f"{name}.png", np.ascontiguousarray(img[:, :, ::-1]), _PNG_RGB),
                    (scene_dir / "depth" / f"{name}.png", depth, _PNG)]
            jobs += [(scene_dir / "mask_visib" / f"{name}_{i:06d}.png", (out.inst == i).astype(np.uint8) * 255, _PNG)
                     for i in range(len(targets))]
            pending.append(pool.submit(_write_pngs, jobs))
            if len(pending) > 8:
                pending.pop(0).result()
            scene_camera[str(im_id)] = {"cam_K": [float(x) for x in K.reshape(-1)], "depth_scale": 1.0}
            scene_gt[str(im_id)] = [{"cam_R_m2c": [float(x) for x in R.reshape(-1)],
                                     "cam_t_m2c": [float(x) for x in t], "obj_id": int(o)} for o, R, t, _ in targets]
            scene_gt_info[str(im_id)] = infos
            n_inst += len(targets)
            if progress is not None:
                progress(im_id + 1, n_images)
        for p in pending:
            p.result()
    finally:
        pool.shutdown(wait=True)
        renderer.close()
    for fname, d in (("scene_camera.json", scene_camera), ("scene_gt.json", scene_gt),
                     ("scene_gt_info.json", scene_gt_info)):
        _write_json(scene_dir / fname, d)
    dt = time.time() - t0
    return {"scene_dir": str(scene_dir), "n_images": n_images, "n_instances": n_inst, "seconds": dt,
            "images_per_s": n_images / max(dt, 1e-9)}


def _sample_targets(rng, meshes, obj_ids, lo, hi, K, W, H, zmin, zmax, margin, poses=None, cam=None,
                    cluster: float = 0.0):
    """[(obj_id, R (3,3), t (3,) mm, Material)]; centres kept apart to limit interpenetration.
    poses: a TabletopPoses and cam its (3,3) camera rotation for this image, or None (uniform).
    cluster: probability of placing a target so that it overlaps an earlier one in the image."""
    k = int(rng.integers(lo, hi + 1))
    out, centres = [], []
    for _ in range(k):
        o = int(obj_ids[int(rng.integers(len(obj_ids)))])
        mesh = meshes[o]
        anchor = centres[int(rng.integers(len(centres)))] if cluster > 0 and centres and rng.random() < cluster \
            else None
        for _try in range(30):
            R = random_rotation(rng) if poses is None else poses.rotation(rng, o, cam)
            if anchor is None:
                t = _translation_for(rng, K, W, H, rng.uniform(zmin, zmax), margin, mesh, R)
            else:
                t = _translation_near(rng, K, W, H, zmin, zmax, margin, mesh, R, *anchor)
            c = R @ mesh.center + t
            if all(np.linalg.norm(c - c2) > 0.8 * (mesh.radius + r2) for c2, r2 in centres):
                break
        centres.append((c, mesh.radius))
        out.append((o, R, t, _sample_material(rng)))
    return out


def _sample_distractors(rng, library, targets, lo, hi, K, W, H, zmin, zmax):
    """[(mesh, s * R, t, Material)]: random primitives of size s mm; about half are occluders put
    in front of a target, partly covering it."""
    out = []
    for _ in range(int(rng.integers(lo, hi + 1))):
        mesh = library[int(rng.integers(len(library)))]
        R = random_rotation(rng)
        mat = Material(color_gain=tuple(rng.uniform(0.05, 1.0, 3)), specular=float(rng.uniform(0, 0.3)),
                       shininess=float(rng.uniform(5, 60)))
        if rng.random() < 0.5:  # occluder in front of a target
            _, Rt, tt, _ = targets[int(rng.integers(len(targets)))]
            ct = tt  # close enough to the object centre for placement
            z = ct[2] * rng.uniform(0.45, 0.85)
            p = K @ ct
            r_px = 100.0 * K[0, 0] / ct[2]
            u, v = p[:2] / p[2] + rng.normal(0, 0.7 * r_px, 2)
            s = rng.uniform(40, 120) * z / ct[2]
        else:
            z = rng.uniform(0.6 * zmin, 1.3 * zmax)
            u, v = rng.uniform(0, W), rng.uniform(0, H)
            s = rng.uniform(40, 220)
        t = np.linalg.solve(K, np.array([u, v, 1.0])) * z
        out.append((mesh, s * R, t, mat))
    return out


def _sample_clutter(rng, library, meshes, targets, lo, hi, K):
    """[(mesh, s * R, t, Material)]: random primitives of size s = 40-220 mm, each beside one target
    at 0.9-1.3 times its depth and 0.3-1.2 (r_target + s/2) from its centre in the image, so that
    it touches, backs or partly covers it. White albedo: `_texture_clutter` gives it a photo texture."""
    out = []
    for _ in range(int(rng.integers(lo, hi + 1))):
        mesh = library[int(rng.integers(len(library)))]
        R = random_rotation(rng)
        o, Rt, tt, _ = targets[int(rng.integers(len(targets)))]
        c = Rt @ meshes[o].center + tt
        z = c[2] * rng.uniform(0.9, 1.3)
        s = rng.uniform(40, 220)
        a = rng.uniform(0, 2 * np.pi)
        d = rng.uniform(0.3, 1.2) * (meshes[o].radius + s / 2) * K[0, 0] / c[2]
        p = K @ c
        u, v = p[:2] / p[2] + d * np.array([np.cos(a), np.sin(a)])
        t = np.linalg.solve(K, np.array([u, v, 1.0])) * z
        g = float(rng.uniform(0.7, 1.3))
        spec = float(rng.uniform(0.0, 0.4)) if rng.random() < 0.5 else 0.0
        out.append((mesh, s * R, t, Material(color_gain=(g, g, g), specular=spec, shininess=float(rng.uniform(5, 60)))))
    return out


def _sample_front_occluders(rng, library, meshes, targets, p: float, K):
    """[(mesh, s * R, t, Material)]: with probability p per target, a primitive in front of it (its centre
    at 0.55-0.85 times the target's depth), centred 0.5-1.3 projected target radii r below the target's
    centre in the image (within 35 degrees of straight down), 1-2 r across: it hides the target's lower
    part, as the objects standing in front of it on a table do. White albedo: `_texture_clutter` gives it
    a photo texture."""
    out = []
    for o, Rt, tt, _ in targets:
        if rng.random() >= p:
            continue
        mesh = library[int(rng.integers(len(library)))]
        c = Rt @ meshes[o].center + tt
        z = c[2] * rng.uniform(0.55, 0.85)
        r_px = meshes[o].radius * K[0, 0] / c[2]
        a = np.pi / 2 + rng.uniform(-0.61, 0.61)           # image v points down
        d = rng.uniform(0.5, 1.3) * r_px
        p_c = K @ c
        u, v = p_c[:2] / p_c[2] + d * np.array([np.cos(a), np.sin(a)])
        s = rng.uniform(1.0, 2.0) * r_px * z / K[0, 0]     # max extent, mm
        t = np.linalg.solve(K, np.array([u, v, 1.0])) * z
        g = float(rng.uniform(0.7, 1.3))
        out.append((mesh, s * random_rotation(rng), t, Material(color_gain=(g, g, g), specular=float(rng.uniform(0, 0.3)),
                                                               shininess=float(rng.uniform(5, 60)))))
    return out


def _plain_clutter(rng, clutter_objs, p: float):
    """(clutter_objs with, for each with probability p, its Material's colour gain a random tint U(0.05, 1) per
    channel, [indices of the others]: the shapes `_texture_clutter` is to give a photo texture)."""
    out, textured = [], []
    for j, (m, R, t, mat) in enumerate(clutter_objs):
        if rng.random() < p:
            mat = replace(mat, color_gain=tuple(float(x) for x in rng.uniform(0.05, 1.0, 3)))
        else:
            textured.append(j)
        out.append((m, R, t, mat))
    return out, textured


def _rest_on_table(targets, meshes, up: np.ndarray):
    """(targets moved along their camera rays so that each one's lowest point touches one table plane,
    the plane's offset d mm), or (targets, None) when the targets' median height is not below the camera.
    The plane is {X : up . X = d}, up (3,) the table normal in the camera frame (towards the camera), d the
    median over the targets of their lowest points' heights up . X (mm, < 0: the camera is above the
    table). A target's centre keeps its pixel; its depth scales by lam = (d - min_v up . R v) / (up . t),
    clipped to [0.6, 1.6] (a target that cannot rest within that floats or stands in front of the plane,
    which is drawn behind every target)."""
    lows = [float(np.min((meshes[o].vertices @ R.T) @ up)) for o, R, _t, _m in targets]
    d = float(np.median([lo + float(up @ t) for lo, (_o, _R, t, _m) in zip(lows, targets)]))
    if d >= 0:
        return targets, None
    out = []
    for lo, (o, R, t, m) in zip(lows, targets):
        h = float(up @ t)
        lam = float(np.clip((d - lo) / h, 0.6, 1.6)) if h < 0 else 1.0
        out.append((o, R, lam * t, m))
    return out, d


def _marker_board(rng, size: int = 512) -> np.ndarray:
    """(size,size,3) uint8: a board of random black and white square cells, the look of the
    fiducial boards that LINEMOD-style objects are photographed on (5-16 px cells), in a random grey range."""
    cell = int(rng.integers(5, 17))
    n = size // cell + 1
    bits = rng.random((n, n)) < 0.5
    lo, hi = float(rng.uniform(0, 60)), float(rng.uniform(170, 255))
    img = np.where(np.kron(bits, np.ones((cell, cell), bool))[:size, :size], hi, lo).astype(np.uint8)
    return np.repeat(img[:, :, None], 3, axis=2)


def _table_texture(rng, backgrounds: "BackgroundSampler") -> np.ndarray:
    """(h,w,3) uint8 RGB texture for a table plane: a photo crop, a procedural background or a marker board."""
    u = rng.random()
    if u < 0.3:
        return _marker_board(rng)
    if u < 0.75 and backgrounds.files:
        return backgrounds.texture(rng, 512, 512)
    return backgrounds.procedural(rng)


def cast_shadows(renderer, objects, K, light: Light, depth: np.ndarray, rays: np.ndarray, rng,
                 penumbra_px=(0.7, 2.5), strength=(0.55, 0.95)) -> np.ndarray:
    """(H,W) float32 in [0, 1]: the share of the directional light's direct term that the shapes `objects`
    [(mesh, R, t[, Material])] (camera frame, mm) take from each pixel whose surface point is known
    (depth (H,W) camera z mm > 0; rays (H,W,3) K^-1 [u, v, 1]). A shadow map (Williams, SIGGRAPH 1978):
    the shapes rendered by `renderer` from a pinhole 50 bounding radii away along the light's direction
    (nearly the directional light's parallel rays), a point shadowed where the map holds something nearer
    to the light than itself by more than 3 of the map's texels; then its edge softened by a Gaussian of
    sigma U(penumbra_px) px and its strength U(strength) (light that other sources bring)."""
    objs = _parse_objects(objects)
    H, W = depth.shape
    w = np.zeros((H, W), np.float32)
    if not objs:
        return w
    L = _light_vec(light)
    cen = np.array([R @ m.center + t for m, R, t, _ in objs])
    c0 = cen.mean(0)
    rs = float(max(np.linalg.norm(c - c0) + np.linalg.norm(R, 2) * m.radius          # R may carry a scale
                   for c, (m, R, _, _) in zip(cen, objs)))
    dist = 50.0 * rs
    C = c0 + dist * L
    zl = -L
    a = np.array([1.0, 0.0, 0.0]) if abs(zl[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    xl = np.cross(a, zl)
    xl /= np.linalg.norm(xl)
    Rl = np.stack([xl, np.cross(zl, xl), zl])                  # camera frame -> light frame (rows)
    f = 0.5 * min(W, H) * dist / (1.05 * rs)
    Kl = np.array([[f, 0.0, 0.5 * (W - 1)], [0.0, f, 0.5 * (H - 1)], [0.0, 0.0, 1.0]])
    zmap = renderer.render([(m, Rl @ R, Rl @ (t - C), mt) for m, R, t, mt in objs], Kl, Light()).depth
    vis = depth > 0
    X = (rays[vis] * depth[vis, None] - C) @ Rl.T
    z = np.maximum(X[:, 2], 1e-6)                              # a far table point may lie behind the light's pinhole
    u = np.rint(Kl[0, 0] * X[:, 0] / z + Kl[0, 2]).astype(np.int64)
    v = np.rint(Kl[1, 1] * X[:, 1] / z + Kl[1, 2]).astype(np.int64)
    inside = (u >= 0) & (u < W) & (v >= 0) & (v < H) & (X[:, 2] > 0)
    zm = np.zeros(len(X))
    zm[inside] = zmap[v[inside], u[inside]]
    texel = dist / f
    w[vis] = ((zm > 0) & (zm < X[:, 2] - 3.0 * texel)).astype(np.float32)
    w = cv2.GaussianBlur(w, (0, 0), float(rng.uniform(*penumbra_px)))
    return (w * float(rng.uniform(*strength))).astype(np.float32)


def _table_plane(rng, rays: np.ndarray, up: np.ndarray, ex: np.ndarray, ey: np.ndarray, d: float,
                 tex: np.ndarray, light: Light, far_mm: float = 4000.0):
    """The table plane {X : up . X = d} seen through the camera: (rgb (H,W,3) uint8, depth (H,W) float32 mm,
    0 where no plane), textured in table coordinates (ex, ey: the table's axes in the camera frame),
    at 1-4 mm a texel, mirrored tiles, under the scene's light (Lambert, no shadows). rays (H,W,3):
    K^-1 [u, v, 1] for every pixel. Pixels whose ray meets the plane beyond far_mm (or never) get none."""
    den = rays @ up
    with np.errstate(divide="ignore", invalid="ignore"):
        z = np.where(den < -1e-9, d / den, 0.0)
    z[(z <= 0) | (z > far_mm)] = 0.0
    X = rays * z[..., None]
    th, tw = tex.shape[:2]
    mm = float(rng.uniform(1.0, 4.0))
    a = float(rng.uniform(0, 2 * np.pi))
    ca, sa = np.cos(a), np.sin(a)
    tx, ty = X @ ex, X @ ey
    px = (ca * tx - sa * ty) / mm + rng.uniform(0, 2 * tw)
    py = (sa * tx + ca * ty) / mm + rng.uniform(0, 2 * th)

    def mirror(q, n):
        q = np.mod(q, 2 * n)
        return np.where(q < n, q, 2 * n - 1 - q).astype(np.float32)

    rgb = cv2.remap(tex, mirror(px, tw), mirror(py, th), cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    L = np.asarray(light.direction, np.float64)
    L = L / max(np.linalg.norm(L), 1e-12)
    shade = (light.ambient + light.diffuse * max(float(up @ L), 0.0)) * rng.uniform(0.8, 1.2, 3)
    rgb = np.clip(rgb.astype(np.float32) * shade.astype(np.float32), 0, 255).astype(np.uint8)
    return rgb, z.astype(np.float32)


def _texture_clutter(rng, img: np.ndarray, out, backgrounds: "BackgroundSampler", indices) -> None:
    """In place on img (H,W,3) uint8: the pixels of each rendered object in `indices` become their
    shading (out.rgb of a white-albedo object, /255) times a photo texture fitted to the object's box."""
    for i in indices:
        m = out.inst == i
        if not m.any():
            continue
        x, y, w, h = mask_bbox(m)
        tex = backgrounds.texture(rng, w, h).astype(np.float32)
        sub = m[y:y + h, x:x + w]
        shade = out.rgb[y:y + h, x:x + w][sub].astype(np.float32) / 255.0
        img[y:y + h, x:x + w][sub] = np.clip(tex[sub] * shade, 0, 255).astype(np.uint8)


def _write_pngs(jobs):
    for path, arr, params in jobs:
        if not cv2.imwrite(str(path), arr, params):
            raise SixdError(f"cannot write {path}")


def _write_json(path: Path, d: dict):
    tmp = path.with_suffix(".json.tmp")
    with open(tmp, "w") as f:
        f.write("{\n" + ",\n".join(f"  {json.dumps(k)}: {json.dumps(v)}" for k, v in d.items()) + "\n}\n")
    os.replace(tmp, path)


def coarse_mask(mask: np.ndarray, bbox, side: int = 28) -> np.ndarray:
    """(H,W) bool mask as Mask R-CNN predicts it (He et al. ICCV 2017): its box [x, y, w, h] px resampled
    to side x side (area), back to the box bilinearly, kept above 0.5; outside the box empty."""
    x, y, w, h = (int(v) for v in bbox)
    x0, y0, x1, y1 = max(x, 0), max(y, 0), min(x + w, mask.shape[1]), min(y + h, mask.shape[0])
    out = np.zeros(mask.shape, bool)
    if x1 > x0 and y1 > y0:
        small = cv2.resize(mask[y0:y1, x0:x1].astype(np.float32), (side, side), interpolation=cv2.INTER_AREA)
        out[y0:y1, x0:x1] = cv2.resize(small, (x1 - x0, y1 - y0), interpolation=cv2.INTER_LINEAR) > 0.5
    return out


def write_test_files(out_dir, models_dir, split: str = "test", min_visib_fract: float = 0.1) -> dict:
    """Make a generated split usable by `sixd bop` / `sixd eval` as a held-out test set.

    Writes out_dir/test_targets_bop19.json (instances with visib_fract >= min_visib_fract),
    out_dir/detections_gt.json (BOP'22 detections from the GT visible boxes, score 1),
    out_dir/detections_gt_masks.json (the same with each visible mask as a Mask R-CNN gives it:
    coarse_mask, as BOP'22 RLE) and links out_dir/models -> models_dir. Returns counts.
    """
    from sixd_infer.bop.inout import Rle
    out_dir, models_dir = Path(out_dir), Path(models_dir).resolve()
    targets, dets, masked = [], [], []
    for sd in sorted((out_dir / split).iterdir()):
        if not (sd / "scene_gt.json").is_file():
            continue
        gt = json.loads((sd / "scene_gt.json").read_text())
        info = json.loads((sd / "scene_gt_info.json").read_text())
        for im in sorted(gt, key=int):
            count: dict[int, int] = {}
            for j, (a, inf) in enumerate(zip(gt[im], info[im])):
                if inf["visib_fract"] >= min_visib_fract and inf["bbox_visib"][2] > 0:
                    count[a["obj_id"]] = count.get(a["obj_id"], 0) + 1
                    dets.append({"scene_id": int(sd.name), "image_id": int(im), "category_id": a["obj_id"],
                                 "score": 1.0, "bbox": inf["bbox_visib"], "time": 0.0})
                    mp = sd / "mask_visib" / f"{int(im):06d}_{j:06d}.png"
                    if mp.is_file():
                        r = Rle.encode(coarse_mask(cv2.imread(str(mp), cv2.IMREAD_GRAYSCALE) > 127, inf["bbox_visib"]))
                        masked.append({**dets[-1], "segmentation": {"size": [r.height, r.width],
                                                                    "counts": list(r.counts)}})
            targets += [{"scene_id": int(sd.name), "im_id": int(im), "obj_id": o, "inst_count": n}
                        for o, n in sorted(count.items())]
    (out_dir / "test_targets_bop19.json").write_text(json.dumps(targets))
    (out_dir / "detections_gt.json").write_text(json.dumps(dets))
    if len(masked) == len(dets):
        (out_dir / "detections_gt_masks.json").write_text(json.dumps(masked))
    link = out_dir / "models"
    if not link.exists():
        link.symlink_to(models_dir, target_is_directory=True)
    return {"n_targets": len(targets), "n_detections": len(dets)}
