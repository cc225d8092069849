"""Offscreen rendering of BOP meshes: RGB (vertex colours, Lambert + ambient + Blinn-Phong specular),
exact metric depth (camera-frame z in mm) and instance maps.

Two backends with one API:
- `GLRenderer`: moderngl standalone EGL context (headless, works on Mesa llvmpipe).
- `NumpyRenderer`: pure numpy z-buffer rasterizer (no system packages); the test oracle.

Conventions (docs/CONVENTIONS.md): x_cam = R @ x_model + t, mm; OpenCV camera (x right, y down,
z forward); pixel (row v, col u) has its centre at (u, v), so a pixel is covered when its centre lies
inside the projected triangle. Depth 0 and instance -1 mean background. Geometry in front of the near
plane (z < `near` mm) is clipped, so objects behind or around the camera are safe.

Shading (both backends, per pixel), with L the unit direction from the surface towards the light and
V the unit direction towards the camera, n the interpolated normal flipped to face the camera:
    c = albedo * gain * (1 + detail * d(x)) * (ambient + diffuse * max(n.L, 0)) + specular * max(n.h, 0)^shininess,
    h = normalize(L + V); rgb = round(255 * clip(c, 0, 1)).
d(x) in [-1, 1] is fine surface detail fixed to the object (`surface_detail`): three octaves of value noise
(a lattice noise, after Perlin, SIGGRAPH 1985) at the model point x (mm), so its size in px shrinks with
depth as a real surface's does.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from sixd_infer.errors import SixdError

NEAR_MM = 10.0
FAR_MM = 100000.0


@dataclass
class Mesh:
    """Triangle mesh. vertices (V,3) float32 mm, faces (F,3) int32, colors (V,3) float32 in [0,1],
    normals (V,3) float32 unit (model frame)."""

    vertices: np.ndarray
    faces: np.ndarray
    colors: np.ndarray
    normals: np.ndarray
    name: str = ""

    @property
    def center(self) -> np.ndarray:
        """(3,) float64 mm: centre of the axis-aligned bounding box."""
        return 0.5 * (self.vertices.min(0).astype(np.float64) + self.vertices.max(0))

    @property
    def radius(self) -> float:
        """Largest distance (mm) of a vertex from `center`."""
        return float(np.linalg.norm(self.vertices - self.center, axis=1).max())


@dataclass
class Light:
    """Directional light. direction: (3,) camera frame, from the scene towards the light (normalised
    on use; default: from above and in front, y is down). ambient, diffuse: scalar intensities."""

    direction: tuple = (0.0, -0.5, -1.0)
    ambient: float = 0.35
    diffuse: float = 0.65


@dataclass
class Material:
    """Per-object shading: colour gain (3,) multiplies the vertex colours; specular >= 0 (white
    highlight strength), shininess: Blinn-Phong exponent; detail in [0, 1): relative amplitude of the
    surface detail (0: none), detail_mm: its coarsest wavelength in mm, detail_seed: its pattern."""

    color_gain: tuple = (1.0, 1.0, 1.0)
    specular: float = 0.0
    shininess: float = 20.0
    detail: float = 0.0
    detail_mm: float = 4.0
    detail_seed: int = 0

    @property
    def detail_offset(self) -> np.ndarray:
        """(3,) offset (noise cells) that makes each detail_seed a different pattern."""
        return np.random.default_rng([int(self.detail_seed), 5_813]).uniform(0.0, 4096.0, 3)


@dataclass
class RenderOutput:
    """rgb (H,W,3) uint8 (black background), depth (H,W) float32 camera z in mm (0 = background),
    inst (H,W) int16 index into the rendered object list (-1 = background)."""

    rgb: np.ndarray
    depth: np.ndarray
    inst: np.ndarray


def _make_mesh(vertices, faces, colors, normals, name="") -> Mesh:
    v = np.ascontiguousarray(vertices, np.float32)
    n = np.asarray(normals, np.float64)
    n = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    return Mesh(v, np.ascontiguousarray(faces, np.int32), np.ascontiguousarray(colors, np.float32),
                np.ascontiguousarray(n, np.float32), name)


def mesh_from_trimesh(tm, color=None, flat: bool = False, name: str = "") -> Mesh:
    """Mesh from a trimesh.Trimesh (units as given, mm expected). color: (3,) in [0,1] to paint the
    whole mesh uniformly; else the vertex colours (grey if none). flat: unmerge vertices so each face
    gets its own normal (cubes, cylinders)."""
    import trimesh

    if flat:
        tm = tm.copy()
        tm.unmerge_vertices()
    if color is not None:
        cols = np.tile(np.asarray(color, np.float32).reshape(1, 3), (len(tm.vertices), 1))
    elif getattr(tm.visual, "kind", None) == "vertex":
        cols = np.asarray(tm.visual.vertex_colors, np.float32)[:, :3] / 255.0
    elif getattr(tm.visual, "kind", None) == "texture":
        cols = np.asarray(tm.visual.to_color().vertex_colors, np.float32)[:, :3] / 255.0
    else:
        cols = np.full((len(tm.vertices), 3), 0.7, np.float32)
    if not isinstance(tm, trimesh.Trimesh):
        raise SixdError("mesh is not a triangle mesh")
    return _make_mesh(tm.vertices, tm.faces, cols, tm.vertex_normals, name)


def load_mesh(path) -> Mesh:
    """Load a BOP PLY (mm, per-vertex colours) as a Mesh. Raises SixdError if missing/unreadable."""
    import trimesh

    path = os.fspath(path)
    if not os.path.isfile(path):
        raise SixdError(f"mesh file not found: {path} (expected a BOP models/obj_XXXXXX.ply)")
    try:
        tm = trimesh.load(path, process=False)
    except Exception as e:  # noqa: BLE001 - any parser failure is a user-facing file problem
        raise SixdError(f"cannot read mesh {path}: {e}") from None
    if isinstance(tm, trimesh.Scene):
        tm = tm.to_geometry() if hasattr(tm, "to_geometry") else tm.dump(concatenate=True)
    if not isinstance(tm, trimesh.Trimesh) or len(tm.faces) == 0:
        raise SixdError(f"mesh {path} has no triangles; give a triangle mesh PLY")
    return mesh_from_trimesh(tm, name=os.path.basename(path))


def _parse_objects(objects):
    """Normalise [(mesh, R, t[, material])] -> list of (Mesh, R (3,3) f64, t (3,) f64, Material)."""
    out = []
    for o in objects:
        mesh, R, t = o[0], np.asarray(o[1], np.float64).reshape(3, 3), np.asarray(o[2], np.float64).reshape(3)
        mat = o[3] if len(o) > 3 and o[3] is not None else Material()
        out.append((mesh, R, t, mat))
    return out


def _light_vec(light: Light) -> np.ndarray:
    d = np.asarray(light.direction, np.float64)
    return d / max(np.linalg.norm(d), 1e-12)


def opencv_projection(K, width: int, height: int, near: float = NEAR_MM, far: float = FAR_MM) -> np.ndarray:
    """(4,4) GL clip matrix from OpenCV K (3,3) for camera-frame points (OpenCV axes, mm).
    Window x = u + 0.5, y = v + 0.5 where (u, v) = projection with K, so GL pixel centres (i + 0.5)
    coincide with OpenCV pixel centres (integer u); reading the framebuffer bottom-up gives row v."""
    K = np.asarray(K, np.float64)
    W, H = float(width), float(height)
    P = np.zeros((4, 4))
    P[0, 0] = 2 * K[0, 0] / W
    P[0, 1] = 2 * K[0, 1] / W
    P[0, 2] = 2 * (K[0, 2] + 0.5) / W - 1
    P[1, 1] = 2 * K[1, 1] / H
    P[1, 2] = 2 * (K[1, 2] + 0.5) / H - 1
    P[2, 2] = (far + near) / (far - near)
    P[2, 3] = -2 * far * near / (far - near)
    P[3, 2] = 1.0
    return P


_HASH_MUL = np.array([73856093, 19349663, 83492791], np.uint32)


def _hash3(q: np.ndarray) -> np.ndarray:
    """(N,3) int64 lattice cells -> (N,) float64 in [0, 1): an integer hash (uint32 arithmetic, the
    same as the GL shader's, so both backends draw the same pattern)."""
    u = (q & 0xFFFFFFFF).astype(np.uint32)
    h = (u[:, 0] * _HASH_MUL[0]) ^ (u[:, 1] * _HASH_MUL[1]) ^ (u[:, 2] * _HASH_MUL[2])
    h ^= h >> np.uint32(16)
    h *= np.uint32(0x7FEB352D)
    h ^= h >> np.uint32(15)
    h *= np.uint32(0x846CA68B)
    h ^= h >> np.uint32(16)
    return (h >> np.uint32(8)).astype(np.float64) / 16777216.0


def _value_noise(p: np.ndarray) -> np.ndarray:
    """(N,3) points in noise cells -> (N,) trilinear-smoothstep value noise in [0, 1]."""
    i = np.floor(p)
    f = p - i
    w = f * f * (3.0 - 2.0 * f)
    b = i.astype(np.int64)
    acc = np.zeros(len(p))
    for k in range(8):
        o = np.array([k & 1, (k >> 1) & 1, (k >> 2) & 1])
        ww = np.where(o == 1, w, 1.0 - w).prod(1)
        acc += _hash3(b + o) * ww
    return acc


def surface_detail(x: np.ndarray, wavelength_mm: float, offset) -> np.ndarray:
    """(N,3) model points (mm) -> (N,) detail in [-1, 1]: octaves at wavelength_mm, /2, /4 with
    weights 1, 1/2, 1/4 (normalised), centred and stretched 3x (std about 0.6), clipped."""
    p = np.asarray(x, np.float64) / float(wavelength_mm) + np.asarray(offset, np.float64)
    v = sum(0.5 ** o * _value_noise(p * 2.0 ** o) for o in range(3)) / 1.75
    return np.clip(3.0 * (2.0 * v - 1.0), -1.0, 1.0)


def mask_bbox(mask: np.ndarray) -> list[int]:
    """[x, y, w, h] of the True pixels of mask (H,W); [-1, -1, -1, -1] if empty (BOP)."""
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        return [-1, -1, -1, -1]
    return [int(xs.min()), int(ys.min()), int(xs.max() - xs.min()) + 1, int(ys.max() - ys.min()) + 1]


class _RendererBase:
    width: int
    height: int

    def render(self, objects, K, light: Light | None = None) -> RenderOutput:  # pragma: no cover
        raise NotImplementedError

    def render_mask(self, mesh: Mesh, R, t, K) -> np.ndarray:
        """(H,W) bool full (unoccluded) silhouette of one object."""
        return self.render([(mesh, R, t)], K).inst >= 0

    def full_mask_stats(self, mesh: Mesh, R, t, K, inst: np.ndarray | None = None, index: int = -1):
        """Unoccluded silhouette statistics of one object, including parts outside the image.

        Returns (mask (H,W) bool inside the image, px_count_all int = mask.sum(),
        bbox_obj [x, y, w, h] of the whole silhouette in image px, may extend past the borders;
        [-1, -1, -1, -1] if nothing projects). Regions outside the image are rendered with a
        shifted K (integer offsets, same pixel grid). inst, index: optional scene instance map
        (H,W) in which this object has id `index`; when no other object shows inside the object's
        projected bounding box and that box is inside the image, the silhouette is exactly
        inst == index and no extra render is needed."""
        W, H = self.width, self.height
        K = np.asarray(K, np.float64)
        R = np.asarray(R, np.float64).reshape(3, 3)
        t = np.asarray(t, np.float64).reshape(3)
        X = mesh.vertices.astype(np.float64) @ R.T + t
        front = X[:, 2] > NEAR_MM
        if front.all():
            uv = X @ K.T
            uv = uv[:, :2] / uv[:, 2:3]
            x0, y0 = int(np.floor(uv[:, 0].min())) - 2, int(np.floor(uv[:, 1].min())) - 2
            x1, y1 = int(np.ceil(uv[:, 0].max())) + 2, int(np.ceil(uv[:, 1].max())) + 2
            # cap the canvas (objects hugging the camera): at most 4x the image per side
            x0, y0, x1, y1 = max(x0, -2 * W), max(y0, -2 * H), min(x1, 3 * W), min(y1, 3 * H)
        else:  # straddles the near plane: silhouette unbounded, report the in-image part only
            x0, y0, x1, y1 = 0, 0, W - 1, H - 1
        inside = front.all() and x0 >= 0 and y0 >= 0 and x1 <= W - 1 and y1 <= H - 1
        if inside and inst is not None:
            win = inst[y0:y1 + 1, x0:x1 + 1]
            if not ((win >= 0) & (win != index)).any():
                m = inst == index
                return m, int(m.sum()), mask_bbox(m)
        in_mask = self.render_mask(mesh, R, t, K)
        if not front.any():
            return in_mask, int(in_mask.sum()), mask_bbox(in_mask)
        boxes = []  # (x_min, y_min, x_max, y_max) of each rendered piece, image px

        def add(m, ox, oy):
            if m.any():
                ys, xs = np.nonzero(m)
                boxes.append((xs.min() + ox, ys.min() + oy, xs.max() + ox, ys.max() + oy))

        add(in_mask, 0, 0)
        for ty in ([] if inside else range(y0, y1 + 1, H)):
            for tx in range(x0, x1 + 1, W):
                Ks = K.copy()
                Ks[0, 2] -= tx
                Ks[1, 2] -= ty
                add(self.render_mask(mesh, R, t, Ks), tx, ty)
        if not boxes:
            return in_mask, 0, [-1, -1, -1, -1]
        b = np.array(boxes)
        bx0, by0, bx1, by1 = int(b[:, 0].min()), int(b[:, 1].min()), int(b[:, 2].max()), int(b[:, 3].max())
        return in_mask, int(in_mask.sum()), [bx0, by0, bx1 - bx0 + 1, by1 - by0 + 1]

    def close(self):
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


# ----------------------------------------------------------------------------------------- numpy


def _clip_near(P: np.ndarray, near: float):
    """Clip triangles P (T,3,3) camera mm against z >= near.
    Returns (P' (T',3,3), src (T',) index into P, B (T',3,3) rows = barycentric coords of each new
    vertex w.r.t. the source triangle)."""
    z = P[:, :, 2]
    inside = z > near
    n_in = inside.sum(1)
    keep = np.nonzero(n_in == 3)[0]
    eye = np.broadcast_to(np.eye(3), (len(keep), 3, 3))
    outP, outS, outB = [P[keep]], [keep], [eye]
    for i in np.nonzero((n_in > 0) & (n_in < 3))[0]:
        poly_b = []  # Sutherland-Hodgman on one plane, in barycentric coordinates
        for a in range(3):
            b = (a + 1) % 3
            ea, eb = np.eye(3)[a], np.eye(3)[b]
            za, zb = z[i, a], z[i, b]
            if za > near:
                poly_b.append(ea)
            if (za > near) != (zb > near):
                s = (near - za) / (zb - za)
                poly_b.append(ea + s * (eb - ea))
        for k in range(1, len(poly_b) - 1):
            Bk = np.stack([poly_b[0], poly_b[k], poly_b[k + 1]])
            outP.append((Bk @ P[i])[None])
            outS.append(np.array([i]))
            outB.append(Bk[None])
    return np.concatenate(outP), np.concatenate(outS), np.concatenate(outB)


class NumpyRenderer(_RendererBase):
    """Pure numpy z-buffer rasterizer (perspective-correct barycentrics, pixel-centre coverage).
    About 15-30 ms per 640x480 frame at 10k faces."""

    def __init__(self, width: int, height: int, chunk: int = 2_000_000):
        self.width, self.height, self.chunk = int(width), int(height), int(chunk)

    def _raster(self, P: np.ndarray, K: np.ndarray, zbuf: np.ndarray, wid: np.ndarray, wbary: np.ndarray, tri_id0: int):
        """Rasterize camera-frame triangles P (T,3,3) into zbuf (H*W,) (inf = empty), writing the
        winning triangle id (tri_id0 + index) to wid and its perspective-correct barycentrics to
        wbary (H*W,3)."""
        W, H = self.width, self.height
        pr = P @ K.T
        z = P[:, :, 2]
        u, v = pr[:, :, 0] / z, pr[:, :, 1] / z
        umin = np.maximum(np.ceil(u.min(1)), 0).astype(np.int64)
        umax = np.minimum(np.floor(u.max(1)), W - 1).astype(np.int64)
        vmin = np.maximum(np.ceil(v.min(1)), 0).astype(np.int64)
        vmax = np.minimum(np.floor(v.max(1)), H - 1).astype(np.int64)
        area = (u[:, 1] - u[:, 0]) * (v[:, 2] - v[:, 0]) - (u[:, 2] - u[:, 0]) * (v[:, 1] - v[:, 0])
        ok = (umax >= umin) & (vmax >= vmin) & (np.abs(area) > 1e-12)
        idx = np.nonzero(ok)[0]
        if len(idx) == 0:
            return
        bw = umax[idx] - umin[idx] + 1
        cnt = bw * (vmax[idx] - vmin[idx] + 1)
        cum = np.cumsum(cnt)
        start = 0
        while start < len(idx):
            base = cum[start - 1] if start > 0 else 0
            end = int(np.searchsorted(cum, base + self.chunk, side="right"))
            end = max(end, start + 1)
            sl = slice(start, end)
            ti, c, w_ = idx[sl], cnt[sl], bw[sl]
            rep = np.repeat(np.arange(len(ti)), c)
            off = np.arange(int(c.sum())) - np.repeat(np.cumsum(c) - c, c)
            tr = ti[rep]
            pu = umin[tr] + off % w_[rep]
            pv = vmin[tr] + off // w_[rep]
            uu, vv = u[tr], v[tr]
            a = area[tr]
            l0 = ((uu[:, 1] - pu) * (vv[:, 2] - pv) - (uu[:, 2] - pu) * (vv[:, 1] - pv)) / a
            l1 = ((uu[:, 2] - pu) * (vv[:, 0] - pv) - (uu[:, 0] - pu) * (vv[:, 2] - pv)) / a
            l2 = 1.0 - l0 - l1
            ins = (l0 >= 0) & (l1 >= 0) & (l2 >= 0)
            tr, pu, pv = tr[ins], pu[ins], pv[ins]
            lam = np.stack([l0[ins], l1[ins], l2[ins]], 1)
            q = lam / z[tr]
            s = q.sum(1)
            depth = 1.0 / s
            pix = pv * W + pu
            order = np.lexsort((depth, pix))
            pix_o = pix[order]
            first = np.ones(len(order), bool)
            first[1:] = pix_o[1:] != pix_o[:-1]
            sel = order[first]
            pix_s, d_s = pix[sel], depth[sel]
            better = d_s < zbuf[pix_s]
            sel, pix_s = sel[better], pix_s[better]
            zbuf[pix_s] = d_s[better]
            wid[pix_s] = tri_id0 + tr[sel]
            wbary[pix_s] = q[sel] / s[sel, None]
            start = end

    def render(self, objects, K, light: Light | None = None) -> RenderOutput:
        """objects: [(mesh, R (3,3), t (3,) mm[, Material])]; K (3,3). See module doc for shading."""
        W, H = self.width, self.height
        K = np.asarray(K, np.float64)
        light = light or Light()
        objs = _parse_objects(objects)
        zbuf = np.full(H * W, np.inf)
        wid = np.full(H * W, -1, np.int64)
        wbary = np.zeros((H * W, 3))
        tri_src, tri_B, tri_obj, tri_off = [], [], [], 0
        for oi, (mesh, R, t, _) in enumerate(objs):
            X = mesh.vertices.astype(np.float64) @ R.T + t
            P, src, B = _clip_near(X[mesh.faces], NEAR_MM)
            if len(P) == 0:
                continue
            self._raster(P, K, zbuf, wid, wbary, tri_off)
            tri_src.append(src); tri_B.append(B); tri_obj.append(np.full(len(src), oi))
            tri_off += len(src)
        rgb = np.zeros((H * W, 3), np.uint8)
        depth = np.zeros(H * W, np.float32)
        inst = np.full(H * W, -1, np.int16)
        hit = np.nonzero(wid >= 0)[0]
        if len(hit):
            src_all, B_all, obj_all = np.concatenate(tri_src), np.concatenate(tri_B), np.concatenate(tri_obj)
            tid = wid[hit]
            # barycentrics w.r.t. the original (unclipped) face
            bo = np.einsum("ni,nij->nj", wbary[hit], B_all[tid])
            depth[hit] = zbuf[hit]
            inst[hit] = obj_all[tid]
            Lv = _light_vec(light)
            col = np.zeros((len(hit), 3))
            for oi, (mesh, R, t, mat) in enumerate(objs):
                sel = np.nonzero(obj_all[tid] == oi)[0]
                if len(sel) == 0:
                    continue
                f = mesh.faces[src_all[tid[sel]]]
                b = bo[sel][:, :, None]
                Xm = (b * mesh.vertices[f].astype(np.float64)).sum(1)
                X = Xm @ R.T + t
                n = (b * mesh.normals[f].astype(np.float64)).sum(1) @ R.T
                alb = (b * mesh.colors[f].astype(np.float64)).sum(1)
                Vd = -X / np.linalg.norm(X, axis=1, keepdims=True)
                nl = np.linalg.norm(n, axis=1, keepdims=True)
                n = np.where(nl > 1e-12, n / np.maximum(nl, 1e-12), Vd)
                n = np.where((n * Vd).sum(1, keepdims=True) < 0, -n, n)
                lam = np.maximum(n @ Lv, 0.0)[:, None]
                if mat.detail > 0:
                    alb = alb * (1.0 + mat.detail * surface_detail(Xm, mat.detail_mm, mat.detail_offset))[:, None]
                c = alb * np.asarray(mat.color_gain, np.float64) * (light.ambient + light.diffuse * lam)
                if mat.specular > 0:
                    h = Lv + Vd
                    h /= np.maximum(np.linalg.norm(h, axis=1, keepdims=True), 1e-12)
                    c += mat.specular * np.maximum((n * h).sum(1), 0.0)[:, None] ** mat.shininess
                col[sel] = c
            rgb[hit] = np.round(np.clip(col, 0, 1) * 255).astype(np.uint8)
        return RenderOutput(rgb.reshape(H, W, 3), depth.reshape(H, W), inst.reshape(H, W))

    def render_mask(self, mesh: Mesh, R, t, K) -> np.ndarray:
        W, H = self.width, self.height
        R = np.asarray(R, np.float64).reshape(3, 3)
        X = mesh.vertices.astype(np.float64) @ R.T + np.asarray(t, np.float64).reshape(3)
        P, _, _ = _clip_near(X[mesh.faces], NEAR_MM)
        zbuf = np.full(H * W, np.inf)
        if len(P):
            self._raster(P, np.asarray(K, np.float64), zbuf, np.full(H * W, -1, np.int64), np.zeros((H * W, 3)), 0)
        return np.isfinite(zbuf).reshape(H, W)


# -------------------------------------------------------------------------------------------- GL

_VS = """
#version 330
uniform mat3 R;
uniform vec3 t;
uniform mat4 P;
in vec3 in_pos;
in vec3 in_nrm;
in vec3 in_col;
out vec3 v_pos;
out vec3 v_nrm;
out vec3 v_col;
out vec3 v_obj;
void main() {
    vec3 pc = R * in_pos + t;
    v_pos = pc;
    v_obj = in_pos;
    v_nrm = R * in_nrm;
    v_col = in_col;
    gl_Position = P * vec4(pc, 1.0);
}
"""

_FS = """
#version 330
uniform vec3 light_dir;
uniform float ambient;
uniform float diffuse;
uniform vec3 gain;
uniform float specular;
uniform float shininess;
uniform float inst;
uniform float detail;
uniform float detail_mm;
uniform vec3 detail_off;
in vec3 v_pos;
in vec3 v_nrm;
in vec3 v_col;
in vec3 v_obj;
layout(location = 0) out vec4 f_rgb;
layout(location = 1) out vec2 f_zi;
float hash3(ivec3 q) {
    uvec3 u = uvec3(q);
    uint h = (u.x * 73856093u) ^ (u.y * 19349663u) ^ (u.z * 83492791u);
    h ^= h >> 16; h *= 0x7feb352du; h ^= h >> 15; h *= 0x846ca68bu; h ^= h >> 16;
    return float(h >> 8) / 16777216.0;
}
float vnoise(vec3 p) {
    vec3 i = floor(p);
    vec3 f = p - i;
    vec3 w = f * f * (3.0 - 2.0 * f);
    ivec3 b = ivec3(i);
    float acc = 0.0;
    for (int k = 0; k < 8; k++) {
        ivec3 o = ivec3(k & 1, (k >> 1) & 1, (k >> 2) & 1);
        vec3 ww = mix(1.0 - w, w, vec3(o));
        acc += hash3(b + o) * ww.x * ww.y * ww.z;
    }
    return acc;
}
void main() {
    vec3 V = normalize(-v_pos);
    vec3 n = length(v_nrm) > 1e-12 ? normalize(v_nrm) : V;
    if (dot(n, V) < 0.0) n = -n;
    float lam = max(dot(n, light_dir), 0.0);
    vec3 alb = v_col;
    if (detail > 0.0) {
        vec3 p = v_obj / detail_mm + detail_off;
        float v = (vnoise(p) + 0.5 * vnoise(2.0 * p) + 0.25 * vnoise(4.0 * p)) / 1.75;
        alb *= 1.0 + detail * clamp(3.0 * (2.0 * v - 1.0), -1.0, 1.0);
    }
    vec3 c = alb * gain * (ambient + diffuse * lam);
    if (specular > 0.0) {
        vec3 h = normalize(light_dir + V);
        c += vec3(specular * pow(max(dot(n, h), 0.0), shininess));
    }
    f_rgb = vec4(clamp(c, 0.0, 1.0), 1.0);
    f_zi = vec2(v_pos.z, inst + 1.0);
}
"""


class GLRenderer(_RendererBase):
    """moderngl standalone (EGL by default) offscreen renderer. Depth is the interpolated
    camera-frame z written to a float32 attachment (exact, not the non-linear depth buffer).
    Meshes are uploaded once and cached by identity (keep Mesh objects alive and unchanged)."""

    def __init__(self, width: int, height: int, backend: str | None = "egl"):
        try:
            import moderngl
        except ImportError as e:
            raise SixdError(f"GL renderer needs moderngl ({e}); use backend='numpy'") from None
        self.width, self.height = int(width), int(height)
        try:
            kw = {"backend": backend} if backend else {}
            self.ctx = moderngl.create_standalone_context(require=330, **kw)
        except Exception as e:  # noqa: BLE001 - driver-specific failures
            raise SixdError(f"cannot create an offscreen GL context ({e}); install Mesa EGL "
                            "(libegl1 libegl-mesa0 libgl1-mesa-dri) or use backend='numpy'") from None
        ctx = self.ctx
        self.prog = ctx.program(vertex_shader=_VS, fragment_shader=_FS)
        size = (self.width, self.height)
        self._rb_rgb = ctx.renderbuffer(size, 4)
        self._rb_zi = ctx.renderbuffer(size, 2, dtype="f4")
        self._rb_depth = ctx.depth_renderbuffer(size)
        self.fbo = ctx.framebuffer(color_attachments=[self._rb_rgb, self._rb_zi], depth_attachment=self._rb_depth)
        self._cache: dict[int, tuple] = {}

    def _vao(self, mesh: Mesh):
        key = id(mesh)
        hit = self._cache.get(key)
        if hit is not None and hit[0] is mesh:
            return hit[1]
        data = np.hstack([mesh.vertices, mesh.normals, mesh.colors]).astype("f4")
        vbo = self.ctx.buffer(data.tobytes())
        ibo = self.ctx.buffer(mesh.faces.astype("i4").tobytes())
        vao = self.ctx.vertex_array(self.prog, [(vbo, "3f 3f 3f", "in_pos", "in_nrm", "in_col")], ibo, index_element_size=4)
        if hit is not None:
            for obj in hit[1:]:
                obj.release()
        self._cache[key] = (mesh, vao, vbo, ibo)
        return vao

    def _draw(self, objs, K, light: Light):
        import moderngl

        ctx = self.ctx
        self.fbo.use()
        ctx.viewport = (0, 0, self.width, self.height)
        ctx.enable(moderngl.DEPTH_TEST)
        ctx.disable(moderngl.CULL_FACE | moderngl.BLEND)
        self.fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
        pr = self.prog
        pr["P"].write(opencv_projection(K, self.width, self.height).T.astype("f4").tobytes())
        Lv = _light_vec(light).astype("f4")
        pr["light_dir"].value = tuple(float(x) for x in Lv)
        pr["ambient"].value = float(light.ambient)
        pr["diffuse"].value = float(light.diffuse)
        for oi, (mesh, R, t, mat) in enumerate(objs):
            vao = self._vao(mesh)
            pr["R"].write(R.T.astype("f4").tobytes())
            pr["t"].value = tuple(float(x) for x in t)
            pr["gain"].value = tuple(float(x) for x in mat.color_gain)
            pr["specular"].value = float(mat.specular)
            pr["shininess"].value = float(mat.shininess)
            pr["inst"].value = float(oi)
            pr["detail"].value = float(mat.detail)
            if mat.detail > 0:
                pr["detail_mm"].value = float(mat.detail_mm)
                pr["detail_off"].value = tuple(float(x) for x in mat.detail_offset)
            vao.render(moderngl.TRIANGLES)

    def render(self, objects, K, light: Light | None = None) -> RenderOutput:
        """objects: [(mesh, R (3,3), t (3,) mm[, Material])]; K (3,3). See module doc for shading."""
        W, H = self.width, self.height
        light = light or Light()
        self._draw(_parse_objects(objects), np.asarray(K, np.float64), light)
        rgb = np.frombuffer(self.fbo.read(components=4, attachment=0), np.uint8).reshape(H, W, 4)[:, :, :3].copy()
        zi = np.frombuffer(self.fbo.read(components=2, attachment=1, dtype="f4"), np.float32).reshape(H, W, 2)
        depth = zi[:, :, 0].copy()
        inst = (np.rint(zi[:, :, 1]) - 1).astype(np.int16)
        return RenderOutput(rgb, depth, inst)

    def render_mask(self, mesh: Mesh, R, t, K) -> np.ndarray:
        self._draw(_parse_objects([(mesh, R, t)]), np.asarray(K, np.float64), Light())
        zi = np.frombuffer(self.fbo.read(components=2, attachment=1, dtype="f4"), np.float32).reshape(self.height, self.width, 2)
        return zi[:, :, 1] > 0.5

    def close(self):
        for hit in self._cache.values():
            for obj in hit[1:]:
                obj.release()
        self._cache.clear()
        if getattr(self, "ctx", None) is not None:
            self.ctx.release()
            self.ctx = None


def make_renderer(width: int, height: int, backend: str = "auto"):
    """Renderer of size width x height px. backend: 'gl' (moderngl EGL), 'numpy', or 'auto'
    (GL if an EGL context can be created, else numpy)."""
    if backend == "numpy":
        return NumpyRenderer(width, height)
    if backend == "gl":
        return GLRenderer(width, height)
    if backend == "auto":
        try:
            return GLRenderer(width, height)
        except SixdError:
            return NumpyRenderer(width, height)
    raise SixdError(f"unknown render backend {backend!r}; use 'auto', 'gl' or 'numpy'")
