"""Renderer tests against analytic geometry (ray-box / ray-sphere), cv2.projectPoints, and GL vs numpy."""

import cv2
import numpy as np
import pytest
import trimesh

from sixd_infer.errors import SixdError
from sixd_models.render import GLRenderer, NumpyRenderer, load_mesh, make_renderer, mesh_from_trimesh

W, H = 640, 480
from sixd_infer.objects import LMO_K as K  # noqa: E402
DUCK = "/work/shared/data/lmo/models/obj_000009.ply"


@pytest.fixture(scope="module")
def gl():
    try:
        r = GLRenderer(W, H)
    except SixdError as e:
        pytest.skip(f"no EGL context: {e}")
    yield r
    r.close()


@pytest.fixture(scope="module")
def npr():
    return NumpyRenderer(W, H)


@pytest.fixture(params=["numpy", "gl"])
def renderer(request, npr):
    return npr if request.param == "numpy" else request.getfixturevalue("gl")


@pytest.fixture(scope="module")
def duck():
    return load_mesh(DUCK)


def rot(rvec):
    return cv2.Rodrigues(np.asarray(rvec, np.float64))[0]


def pixel_rays():
    """(H,W,3) camera-frame ray directions d with d_z = 1 through OpenCV pixel centres."""
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    return np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)


def ray_box_depth(R, t, half):
    """Analytic depth (H,W) mm of an axis-aligned box (model frame, half-size `half`) under pose R, t;
    0 where the ray misses (slab method in the model frame)."""
    d = pixel_rays() @ R  # = R^T d, rays in the model frame
    o = -R.T @ t
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (-half - o) / d, (half - o) / d
    tn = np.minimum(t1, t2).max(-1)
    tf = np.maximum(t1, t2).min(-1)
    return np.where((tn <= tf) & (tn > 0), tn, 0.0)  # d_z = 1 so the ray parameter is the depth


def ray_sphere_depth(c, r):
    """Analytic depth (H,W) mm of a sphere centre c (3,) mm radius r; also the normalised miss distance."""
    d = pixel_rays()
    dd = (d * d).sum(-1)
    b = d @ c
    disc = b * b - dd * (c @ c - r * r)
    s = (b - np.sqrt(np.maximum(disc, 0))) / dd
    closest = np.sqrt(np.maximum(c @ c - b * b / dd, 0)) / r  # ray-centre distance / r
    return np.where(disc > 0, s, 0.0), closest


def boundary(mask, width=1):
    k = np.ones((2 * width + 1, 2 * width + 1), np.uint8)
    m = mask.astype(np.uint8)
    return (cv2.dilate(m, k) - cv2.erode(m, k)).astype(bool)


def test_cube_front_face_depth(renderer):
    cube = mesh_from_trimesh(trimesh.creation.box((100, 100, 100)), color=(0.8, 0.2, 0.2), flat=True)
    out = renderer.render([(cube, np.eye(3), [0, 0, 600])], K)
    fg = out.depth > 0
    np.testing.assert_allclose(out.depth[fg], 550.0, atol=0.1)
    # analytic silhouette: square of half-side fx * 50 / 550 around (cx, cy)
    area = (2 * K[0, 0] * 50 / 550) * (2 * K[1, 1] * 50 / 550)
    assert abs(fg.sum() - area) < 2 * (K[0, 0] + K[1, 1]) * 100 / 550  # within one pixel perimeter
    assert (out.inst[fg] == 0).all() and (out.inst[~fg] == -1).all()
    assert (out.rgb[~fg] == 0).all() and out.rgb[fg][:, 0].mean() > out.rgb[fg][:, 1].mean()


def test_tilted_cube_matches_ray_casting(renderer):
    R, t = rot([0.4, -0.6, 0.25]), np.array([40.0, -30.0, 700.0])
    cube = mesh_from_trimesh(trimesh.creation.box((100, 100, 100)), color=(0.5, 0.5, 0.5), flat=True)
    out = renderer.render([(cube, R, t)], K)
    truth = ray_box_depth(R, t, 50.0)
    m_r, m_t = out.depth > 0, truth > 0
    diff = m_r ^ m_t
    assert not (diff & ~boundary(m_t)).any()  # silhouettes differ only on the boundary
    inner = m_t & ~boundary(m_t, 2)
    # depth exact where pixels are not on a cube edge (depth is C0 there, so it stays close anyway)
    assert np.abs(out.depth[inner] - truth[inner]).max() < 0.1


def test_sphere_depth(renderer):
    r, c = 50.0, np.array([-20.0, 15.0, 800.0])
    sphere = mesh_from_trimesh(trimesh.creation.icosphere(subdivisions=5, radius=r), color=(0.2, 0.6, 0.9))
    out = renderer.render([(sphere, np.eye(3), c)], K)
    truth, closest = ray_sphere_depth(c, r)
    inner = closest < 0.9
    assert inner.sum() > 1000
    assert np.abs(out.depth[inner] - truth[inner]).max() < 0.1
    assert abs(out.depth[out.depth > 0].min() - (c[2] - r)) < 0.1  # front-most point: z = c_z - r


def test_duck_vertices_project_into_mask(renderer, duck):
    R, t = rot([2.0, -0.7, 0.4]), np.array([35.0, -25.0, 650.0])
    out = renderer.render([(duck, R, t)], K)
    mask = out.inst == 0
    uv = cv2.projectPoints(duck.vertices.astype(np.float64), cv2.Rodrigues(R)[0], t, K, None)[0].reshape(-1, 2)
    z = duck.vertices @ R.T[:, 2] + t[2]
    ij = np.rint(uv).astype(int)
    rend_z = out.depth[ij[:, 1], ij[:, 0]]
    visible = np.abs(rend_z - z) < 1.0  # vertex is the closest surface at its pixel
    assert visible.mean() > 0.3
    assert mask[ij[visible, 1], ij[visible, 0]].mean() > 0.99
    grown = cv2.dilate(mask.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    assert grown[ij[:, 1], ij[:, 0]].mean() > 0.999  # every vertex lies on the silhouette (+-1 px)
    ys, xs = np.nonzero(mask)
    assert np.abs(np.array([xs.min(), ys.min(), xs.max(), ys.max()])
                  - np.array([*uv.min(0), *uv.max(0)])).max() <= 2
    # colours come from the PLY (yellow duck): red and green high, blue low
    assert out.rgb[mask][:, 0].mean() > 2 * out.rgb[mask][:, 2].mean()


def test_gl_and_numpy_agree(gl, npr, duck):
    box = mesh_from_trimesh(trimesh.creation.box((60, 40, 80)), color=(0.3, 0.8, 0.3), flat=True)
    objs = [(duck, rot([0.3, -1.0, 0.5]), [30, -20, 600]), (box, rot([1, 2, 3]), [60, 0, 520])]
    a, b = gl.render(objs, K), npr.render(objs, K)
    for i in range(2):
        ma, mb = a.inst == i, b.inst == i
        assert (ma & mb).sum() / (ma | mb).sum() > 0.98
        assert not ((ma ^ mb) & ~boundary(mb)).any()
    both = (a.inst == b.inst) & (a.inst >= 0)
    assert np.abs(a.depth[both] - b.depth[both]).max() < 0.01
    assert np.abs(a.rgb[both].astype(int) - b.rgb[both]).max() <= 2


def test_occlusion_and_truncation(renderer):
    cube = mesh_from_trimesh(trimesh.creation.box((100, 100, 100)), color=(1, 1, 1), flat=True)
    # front cube hides the middle of the back one; a third is half outside the left border
    x_left = -(K[0, 2]) * 800 / K[0, 0]
    objs = [(cube, np.eye(3), [60, 0, 900]), (cube, np.eye(3), [0, 0, 500]), (cube, np.eye(3), [x_left, 0, 800])]
    out = renderer.render(objs, K)
    assert out.inst[242, 325] == 1 and abs(out.depth[242, 325] - 450) < 0.1
    assert (out.inst == 0).sum() > 0 and (out.inst == 2).sum() > 0
    assert (out.inst[:, 0] == 2).any()
    _, n_all, bbox = renderer.full_mask_stats(cube, np.eye(3), [x_left, 0, 800], K, inst=out.inst, index=2)
    corners = np.array(np.meshgrid([-50, 50], [-50, 50], [-50, 50])).reshape(3, -1).T.astype(np.float64)
    uv = cv2.projectPoints(corners, np.zeros(3), np.array([x_left, 0, 800]), K, None)[0].reshape(-1, 2)
    assert n_all == (out.inst == 2).sum()
    assert bbox[0] < 0  # extends past the left border
    assert np.abs(np.array([bbox[0], bbox[1], bbox[0] + bbox[2] - 1, bbox[1] + bbox[3] - 1])
                  - np.array([*uv.min(0), *uv.max(0)])).max() <= 1.5
    _, n_all0, bbox0 = renderer.full_mask_stats(cube, np.eye(3), [60, 0, 900], K, inst=out.inst, index=0)
    assert n_all0 > (out.inst == 0).sum()  # occluded part counted in px_count_all
    assert abs(bbox0[2] - 2 * K[0, 0] * 50 / 850) <= 1.5


def test_near_plane_and_behind_camera(renderer, npr):
    cube = mesh_from_trimesh(trimesh.creation.box((100, 100, 100)), color=(1, 1, 1), flat=True)
    behind = renderer.render([(cube, np.eye(3), [0, 0, -300])], K)
    assert (behind.inst == -1).all() and (behind.depth == 0).all()
    # camera inside the cube's z-range: clipped at the near plane, the far face fills the view
    straddle = renderer.render([(cube, rot([0.0, 0.3, 0.0]), [20, 0, 30])], K)
    fg = straddle.depth > 0
    assert fg.mean() > 0.5 and np.isfinite(straddle.depth).all() and straddle.depth[fg].min() >= 10.0 - 1e-3
    ref = npr.render([(cube, rot([0.0, 0.3, 0.0]), [20, 0, 30])], K)
    both = fg & (ref.depth > 0)
    assert np.abs(straddle.depth[both] - ref.depth[both]).max() < 0.05


def test_load_mesh_errors(tmp_path):
    with pytest.raises(SixdError, match="not found"):
        load_mesh(tmp_path / "nope.ply")
    bad = tmp_path / "bad.ply"
    bad.write_text("this is not a ply")
    with pytest.raises(SixdError):
        load_mesh(bad)
    with pytest.raises(SixdError, match="backend"):
        make_renderer(W, H, "vulkan")


def test_load_mesh_fields(duck):
    assert duck.vertices.shape == (7912, 3) and duck.vertices.dtype == np.float32
    assert duck.faces.shape == (15820, 3) and duck.faces.dtype == np.int32
    assert duck.colors.shape == (7912, 3) and 0 <= duck.colors.min() and duck.colors.max() <= 1
    np.testing.assert_allclose(np.linalg.norm(duck.normals, axis=1), 1.0, atol=1e-4)


def test_surface_detail_is_fixed_to_the_object(renderer):
    """A white fronto-parallel square lit by ambient light only: each pixel's value is
    255 * (1 + a d(x)) at the model point x that its ray meets (back-projection), at two depths."""
    from sixd_models.render import Light, Material, surface_detail

    sq = mesh_from_trimesh(trimesh.Trimesh([[-60, -60, 0], [60, -60, 0], [60, 60, 0], [-60, 60, 0]],
                                           [[0, 1, 2], [0, 2, 3]], process=False), color=(0.7, 0.7, 0.7))
    mat = Material(detail=0.3, detail_mm=6.0, detail_seed=3)
    light = Light(ambient=1.0, diffuse=0.0)
    for z in (500.0, 1000.0):
        out = renderer.render([(sq, np.eye(3), [0, 0, z], mat)], K, light)
        vs, us = np.nonzero(out.inst == 0)
        x = np.stack([us, vs, np.ones_like(us)], 1) @ np.linalg.inv(K).T * z - [0, 0, z]  # model frame
        want = 255 * 0.7 * (1 + 0.3 * surface_detail(x, 6.0, mat.detail_offset))
        assert np.abs(out.rgb[vs, us, 0] - want).max() <= 2.0
        assert want.std() > 10            # the detail is there, not a constant
    plain = renderer.render([(sq, np.eye(3), [0, 0, 500])], K, light)
    assert (plain.rgb[plain.inst == 0, 0] == round(0.7 * 255)).all()   # detail 0: no change


def test_surface_detail_patterns_differ_by_seed():
    from sixd_models.render import Material, surface_detail

    x = np.random.default_rng(0).uniform(-50, 50, (2000, 3))
    a = surface_detail(x, 4.0, Material(detail_seed=1).detail_offset)
    b = surface_detail(x, 4.0, Material(detail_seed=2).detail_offset)
    assert -1 <= a.min() and a.max() <= 1 and abs(a.mean()) < 0.1
    assert abs(np.corrcoef(a, b)[0, 1]) < 0.2
