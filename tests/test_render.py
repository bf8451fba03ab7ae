"""Tests of the headless renderer: projection, z-buffer, rasterisation, shading, I/O.

Images are compared through properties that follow from the camera model (where a
point lands, how many pixels a sphere covers, which colour wins a pixel), not
through stored reference images.
"""

import math

import imageio.v3 as iio
import jax.numpy as jnp
import numpy as np
import pytest

from softmac_jax import render as R

# One 8-bit level of sRGB rounding, plus one for the linear <-> sRGB round trip.
COLOR_TOL = 2
# A disc sampled at pixel centres: its area-equivalent radius and its centroid
# deviate from the continuous values by well under a pixel.
RADIUS_TOL_PX = 1.0
CENTRE_TOL_PX = 0.5

WHITE = (1.0, 1.0, 1.0)
BLACK = (0.0, 0.0, 0.0)
RED = (1.0, 0.0, 0.0)
BLUE = (0.0, 0.0, 1.0)


def _covered(img, background=BLACK):
    bg = np.round(np.asarray(background) * 255).astype(np.uint8)
    return np.any(img != bg, axis=-1)


def _centroid(mask):
    """Centroid of the covered pixel centres, in continuous (row, col) coords."""
    ii, jj = np.nonzero(mask)
    return ii.mean() + 0.5, jj.mean() + 0.5


def _srgb_u8(lin):
    return np.round(R._to_srgb(np.asarray(lin)) * 255).astype(int)


def _front_camera(**kw):
    return R.Camera(eye=(0.0, 0.0, 3.0), target=(0.0, 0.0, 0.0), up=(0, 1, 0), **kw)


@pytest.mark.parametrize("orthographic", [False, True])
def test_particle_at_target_lands_at_centre_with_projected_radius(orthographic):
    h = w = 101
    radius = 0.1
    cam = _front_camera(fov_y=40.0, orthographic=orthographic, ortho_height=1.5)
    img = R.render_frame(np.zeros((1, 3)), particle_colors=WHITE, radius=radius,
                         camera=cam, size=(h, w), background=BLACK)
    assert img.shape == (h, w, 3) and img.dtype == np.uint8
    mask = _covered(img)
    ci, cj = _centroid(mask)
    assert abs(ci - h / 2) < CENTRE_TOL_PX and abs(cj - w / 2) < CENTRE_TOL_PX
    if orthographic:
        expected = radius * h / 1.5
    else:
        f = 0.5 * h / math.tan(math.radians(20.0))
        expected = f * radius / math.sqrt(3.0**2 - radius**2)
    assert abs(math.sqrt(mask.sum() / math.pi) - expected) < RADIUS_TOL_PX
    row = mask[h // 2]
    assert abs(row.sum() - 2 * expected) <= 2 * RADIUS_TOL_PX


def test_project_points_matches_pinhole_model():
    cam = _front_camera(fov_y=60.0)
    h, w = 80, 120
    cols, rows, depth = R.project_points(cam, np.array([[0.3, -0.2, 1.0]]), (h, w))
    f = 0.5 * h / math.tan(math.radians(30.0))
    np.testing.assert_allclose(depth, [2.0])
    np.testing.assert_allclose(cols, [w / 2 + f * 0.3 / 2.0])
    np.testing.assert_allclose(rows, [h / 2 + f * 0.2 / 2.0])


def test_near_particle_occludes_far_one_regardless_of_order():
    cam = _front_camera(fov_y=40.0)
    pos = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 0.0]])  # red near, blue far
    cols = np.array([RED, BLUE])
    rad = np.array([0.1, 0.3])
    kw = dict(camera=cam, size=(64, 64), background=BLACK, light_dir=(0, 0, 1),
              ambient=1.0)
    img = R.render_frame(pos, particle_colors=cols, radius=rad, **kw)
    flip = R.render_frame(pos[::-1], particle_colors=cols[::-1], radius=rad[::-1], **kw)
    np.testing.assert_array_equal(img, flip)
    centre = img[32, 32].astype(int)
    assert centre[0] > 200 and centre[2] < 20  # the near red particle wins
    blue = (img[..., 2] > 200) & (img[..., 0] < 20)
    assert blue.sum() > 100  # the far particle's rim stays visible around it


def test_splat_zbuffer_matches_brute_force_reference():
    rng = np.random.default_rng(0)
    n, h, w = 24, 48, 64
    pos = rng.uniform(-0.6, 0.6, (n, 3))
    rad = rng.uniform(0.05, 0.25, n)
    colors = rng.integers(0, 256, (n, 3)).astype(np.uint8)
    colors[:, 0] = np.arange(n) * 10 + 5  # red channel encodes the particle id
    cam = _front_camera(fov_y=45.0)
    img = R.render_frame(pos, particle_colors=colors, radius=rad, camera=cam,
                         size=(h, w), background=BLACK, particle_shading="flat")
    cx, cy, z = R.project_points(cam, pos, (h, w))
    f = cam.focal(h)
    rpx = f * rad / np.sqrt(z**2 - rad**2)
    best = np.full((h, w), np.inf)
    owner = np.full((h, w), -1)
    jj, ii = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    for k in range(n):  # reference: one particle at a time
        d2 = ((jj - cx[k]) ** 2 + (ii - cy[k]) ** 2) / rpx[k] ** 2
        dep = np.where(d2 <= 1, z[k] - rad[k] * np.sqrt(np.clip(1 - d2, 0, 1)), np.inf)
        better = dep < best
        best[better], owner[better] = dep[better], k
    got = np.where(_covered(img), (img[..., 0].astype(int) - 5) // 10, -1)
    agree = np.mean(got == owner)
    assert agree > 0.995, agree  # only pixels on a disc rim may round differently


def test_triangle_covers_expected_pixels():
    # Orthographic, 10 px per metre: world (X, Y) -> col 10 + 10 X, row 10 - 10 Y.
    cam = _front_camera(orthographic=True, ortho_height=2.0)
    verts = np.array([[-1.0, -1.0, 0.0], [1.0, -1.0, 0.0], [-1.0, 1.0, 0.0]])
    img = R.render_frame(None, meshes=[(verts, np.array([[0, 1, 2]]), WHITE)],
                         camera=cam, size=(20, 20), background=BLACK)
    ii, jj = np.meshgrid(np.arange(20), np.arange(20), indexing="ij")
    expected = jj <= ii  # pixel centres on or below the diagonal X + Y = 0
    np.testing.assert_array_equal(_covered(img), expected)


def test_mesh_crossing_the_near_plane_matches_analytic_floor():
    # A 100 m ground quad under the camera passes behind it; its rasterisation must
    # agree with the per-pixel ray-plane floor of the same extent and colour.
    cam = R.Camera(eye=(0.0, 1.0, 0.0), target=(0.0, 0.0, -3.0), fov_y=60.0)
    half, grey = 50.0, (0.7, 0.7, 0.7)
    quad_v = np.array([[-half, 0, -half], [half, 0, -half], [half, 0, half],
                       [-half, 0, half]])
    quad_f = np.array([[0, 1, 2], [0, 2, 3]])
    kw = dict(camera=cam, size=(60, 80), background=BLACK, light_dir=(0.3, 1, 0.2))
    mesh = R.render_frame(None, meshes=[(quad_v, quad_f, grey)], **kw)
    floor = R.render_frame(None, floor=R.Floor(extent=((-half, -half), (half, half)),
                                               tile=0.0, color=grey), **kw)
    assert _covered(mesh).sum() > 0.5 * mesh.shape[0] * mesh.shape[1]
    assert np.mean(_covered(mesh) == _covered(floor)) > 0.99  # horizon row may differ
    both = _covered(mesh) & _covered(floor)
    np.testing.assert_allclose(mesh[both], floor[both], rtol=0, atol=COLOR_TOL)


def test_mesh_and_particles_share_the_zbuffer():
    cam = _front_camera(fov_y=40.0)
    quad_v = np.array([[-1, -1, 0.0], [1, -1, 0.0], [1, 1, 0.0], [-1, 1, 0.0]])
    quad_f = np.array([[0, 1, 2], [0, 2, 3]])
    pos = np.array([[-0.4, 0.0, 0.5], [0.4, 0.0, -0.5]])  # in front / behind
    img = R.render_frame(pos, particle_colors=np.array([RED, RED]), radius=0.15,
                         meshes=[(quad_v, quad_f, BLUE)], camera=cam, size=(64, 64),
                         background=BLACK, light_dir=(0, 0, 1), ambient=1.0)
    cols = R.project_points(cam, pos, (64, 64))[0]
    left, right = img[32, int(cols[0])], img[32, int(cols[1])]
    assert left[0] > 200 and left[2] < 20  # particle in front of the quad
    assert right[2] > 200 and right[0] < 20  # particle hidden behind the quad


def test_lambert_shading_follows_the_light():
    cam = _front_camera(orthographic=True, ortho_height=2.0)
    albedo = np.array([0.8, 0.6, 0.4])
    verts = np.array([[-1, -1, 0.0], [1, -1, 0.0], [1, 1, 0.0], [-1, 1, 0.0]])
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    ambient = 0.25
    kw = dict(meshes=[(verts, faces, albedo)], camera=cam, size=(16, 16),
              ambient=ambient)
    facing = R.render_frame(None, light_dir=(0, 0, 1), **kw)
    grazing = R.render_frame(None, light_dir=(1, 0, 0), **kw)
    oblique = R.render_frame(None, light_dir=(1, 0, 1), **kw)
    lin = R._to_linear(albedo)
    np.testing.assert_allclose(facing[8, 8], _srgb_u8(lin), rtol=0, atol=COLOR_TOL)
    np.testing.assert_allclose(grazing[8, 8], _srgb_u8(ambient * lin), rtol=0, atol=COLOR_TOL)
    cos45 = ambient + (1 - ambient) * math.cos(math.pi / 4)
    np.testing.assert_allclose(oblique[8, 8], _srgb_u8(cos45 * lin), rtol=0, atol=COLOR_TOL)
    # A sphere lit from +x is brighter on its right half than on its left.
    img = R.render_frame(np.zeros((1, 3)), particle_colors=WHITE, radius=0.8,
                         camera=cam, size=(32, 32), light_dir=(1, 0, 0),
                         background=BLACK, ambient=ambient).astype(float)
    lum = img.sum(-1)
    assert lum[:, 20:].sum() > 1.3 * lum[:, :12].sum()
    assert np.unravel_index(np.argmax(lum), lum.shape)[1] > 20  # highlight at +x
    # Pixel (16, 16) has its centre 0.5 px right of the disc centre (radius 12.8 px),
    # so the impostor normal there has n_x = 0.5 / 12.8 towards the light.
    shade = ambient + (1 - ambient) * 0.5 / 12.8
    np.testing.assert_allclose(img[16, 16], _srgb_u8([shade] * 3), rtol=0, atol=COLOR_TOL)


def test_smooth_normals_vary_flat_normals_do_not():
    cam = _front_camera(orthographic=True, ortho_height=2.0)
    # A tent: two faces meeting at a ridge along x = 0, bent towards the camera.
    verts = np.array([[-1, -1, 0.0], [0, -1, 0.5], [1, -1, 0.0],
                      [-1, 1, 0.0], [0, 1, 0.5], [1, 1, 0.0]])
    faces = np.array([[0, 1, 4], [0, 4, 3], [1, 2, 5], [1, 5, 4]])
    kw = dict(camera=cam, size=(32, 32), light_dir=(0.3, 0.2, 1.0))
    flat_mesh = R.Mesh(verts, faces, WHITE, smooth=False)
    flat = R.render_frame(None, meshes=[flat_mesh], **kw)
    smooth = R.render_frame(None, meshes=[R.Mesh(verts, faces, WHITE)], **kw)
    left_flat = flat[4:28, 2:14, 0].astype(int)
    assert np.ptp(left_flat) <= 1  # one face, one normal, one shade
    assert np.ptp(smooth[16, 2:14, 0].astype(int)) > 5  # interpolated normals vary


def test_wireframe_darkens_only_pixels_near_edges():
    cam = _front_camera(orthographic=True, ortho_height=2.0)  # 20 px per metre
    verts = np.array([[-0.9, -0.9, 0.0], [0.9, -0.9, 0.0], [-0.9, 0.9, 0.0]])
    kw = dict(camera=cam, size=(40, 40), background=BLACK, light_dir=(0, 0, 1))
    face = np.array([[0, 1, 2]])
    plain = R.render_frame(None, meshes=[R.Mesh(verts, face, WHITE)], **kw)
    wire = R.render_frame(None, meshes=[R.Mesh(verts, face, WHITE, wireframe=True,
                                               line_px=2.0)], **kw)
    covered = _covered(plain)
    np.testing.assert_array_equal(_covered(wire), covered)
    dark = covered & (wire[..., 0] < plain[..., 0])
    # Screen distance of each pixel centre to the nearest edge, in pixels.
    ii, jj = np.meshgrid(np.arange(40) + 0.5, np.arange(40) + 0.5, indexing="ij")
    x, y = (jj - 20) / 20, (20 - ii) / 20
    dist = 20 * np.minimum.reduce([x + 0.9, y + 0.9, (0 - x - y) / math.sqrt(2)])
    assert np.all(dist[dark] < 1.0 + 1e-9) and np.all(dist[covered & ~dark] >= 1.0)
    assert dark.sum() > 0.2 * covered.sum()


def test_floor_and_shadow():
    cam = R.Camera(eye=(0.0, 2.0, 2.0), target=(0.0, 0.0, 0.0))
    floor = R.Floor(height=0.0, tile=0.0, color=(0.8, 0.8, 0.8))
    ambient = 0.3
    kw = dict(radius=0.15, camera=cam, size=(96, 96), floor=floor,
              light_dir=(0, 1, 0), ambient=ambient, particle_colors=RED)
    img = R.render_frame(np.array([[0.0, 0.5, 0.0]]), shadows=True, **kw)
    lin = R._to_linear(np.array(0.8))
    (cs, cl), (rs, rl), _ = R.project_points(cam, np.array([[0, 0, 0], [0.6, 0, 0]]),
                                             (96, 96))
    shadowed = img[int(rs), int(cs)]
    lit = img[int(rl), int(cl)]
    np.testing.assert_allclose(shadowed, _srgb_u8([ambient * lin] * 3), rtol=0, atol=COLOR_TOL)
    np.testing.assert_allclose(lit, _srgb_u8([lin] * 3), rtol=0, atol=COLOR_TOL)
    no_shadow = R.render_frame(np.array([[0.0, 0.5, 0.0]]), shadows=False, **kw)
    np.testing.assert_allclose(no_shadow[int(rs), int(cs)], lit, rtol=0, atol=COLOR_TOL)


def test_2d_mode_places_particle_at_expected_pixel():
    cam = R.default_camera((0.0, 0.0), (1.0, 1.0), margin=0.0)
    assert cam.orthographic
    liquid = R.MATERIAL_NAMES.index("liquid")
    img = R.render_frame(np.array([[0.255, 0.745]]), material_ids=np.array([liquid]),
                         radius=0.02, camera=cam, size=(100, 100), background=WHITE)
    mask = _covered(img, WHITE)
    ci, cj = _centroid(mask)
    # x = 0.255 -> col 25.5 (pixel 25); y = 0.745 -> row 100 (1 - 0.745) = 25.5.
    assert abs(ci - 25.5) < CENTRE_TOL_PX and abs(cj - 25.5) < CENTRE_TOL_PX
    assert abs(math.sqrt(mask.sum() / math.pi) - 2.0) < RADIUS_TOL_PX
    expected = np.round(R.PALETTE[liquid] * 255)
    np.testing.assert_allclose(img[25, 25], expected, rtol=0, atol=COLOR_TOL)  # flat disc


def test_material_palette_maps_kinds_and_enums():
    import enum

    class Kind(enum.IntEnum):
        PLASTIC = 2
        NEO_HOOKEAN = 1

    pal = R.material_palette([Kind.PLASTIC, "liquid", Kind.NEO_HOOKEAN, "sand"])
    names = ["plasticine", "liquid", "elastic", "sand"]
    np.testing.assert_allclose(pal, [R.MATERIAL_COLORS[n] for n in names], rtol=1e-6)
    got = R.material_colors(np.array([3, 0, 1]), pal)
    np.testing.assert_allclose(got, pal[[3, 0, 1]])
    with pytest.raises(ValueError, match="kinds"):
        R.material_palette(["jelly"])


def test_default_camera_frames_the_box():
    lo, hi = np.array([0.0, 0.0, 0.0]), np.array([1.0, 0.5, 2.0])
    corners = np.array([[x, y, z] for x in (0, 1) for y in (0, 0.5) for z in (0, 2)])
    for h, w in [(100, 100), (100, 200), (200, 100)]:
        cam = R.default_camera(lo, hi, aspect=w / h)
        cols, rows, depth = R.project_points(cam, corners, (h, w))
        assert np.all(depth > 0)
        assert np.all((cols > 0) & (cols < w) & (rows > 0) & (rows < h))
        c, r, _ = R.project_points(cam, [0.5 * (lo + hi)], (h, w))
        np.testing.assert_allclose([c[0], r[0]], [w / 2, h / 2], rtol=0, atol=1e-9)


def test_accepts_jax_arrays_and_supersampling():
    rng = np.random.default_rng(1)
    x = rng.uniform(0, 1, (500, 3))
    mid = rng.integers(0, len(R.MATERIAL_NAMES), 500)
    cam = R.default_camera((0, 0, 0), (1, 1, 1))
    ref = R.render_frame(x, material_ids=mid, radius=0.02, camera=cam, size=(40, 50))
    got = R.render_frame(jnp.asarray(x, jnp.float32), material_ids=jnp.asarray(mid),
                         radius=jnp.float32(0.02), camera=cam, size=(40, 50))
    assert got.shape == (40, 50, 3)
    assert np.mean(np.any(got != ref, -1)) < 0.01  # float32 input: rim pixels only
    aa = R.render_frame(x, material_ids=mid, radius=0.02, camera=cam, size=(40, 50),
                        ssaa=2)
    assert aa.shape == (40, 50, 3) and aa.dtype == np.uint8
    # ssaa=2 is the 80 x 100 frame averaged over 2 x 2 blocks in linear light
    # (that frame is rounded to 8 bits before the average here: 1 level allowed)
    big = R.render_frame(x, material_ids=mid, radius=0.02, camera=cam, size=(80, 100))
    lin = R._to_linear(big / 255.0).reshape(40, 2, 50, 2, 3).mean(axis=(1, 3))
    np.testing.assert_allclose(aa.astype(int), _srgb_u8(lin), rtol=0, atol=1)
    assert np.mean(np.any(np.abs(aa.astype(int) - ref) > 1, -1)) > 0.05  # and it did smooth the edges


def test_write_gif_frame_count_and_size(tmp_path):
    cam = R.default_camera((0.0, 0.0), (1.0, 1.0))
    frames = [R.render_frame(np.array([[0.1 + 0.15 * t, 0.5]]), radius=0.05,
                             camera=cam, size=(48, 64)) for t in range(5)]
    path = R.write_gif(frames, tmp_path / "sub" / "anim.gif", fps=10)
    back = iio.imread(path, index=None)
    assert back.shape[:3] == (5, 48, 64)
    png = R.save_png(frames[0], tmp_path / "frame.png")
    np.testing.assert_array_equal(iio.imread(png)[..., :3], frames[0])


def test_render_frames_uses_one_camera():
    traj = np.stack([np.array([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]]) + 0.1 * t
                     for t in range(3)])
    frames = R.render_frames(traj, size=(32, 32), radius=0.05)
    assert len(frames) == 3 and all(f.shape == (32, 32, 3) for f in frames)
    assert not np.array_equal(frames[0], frames[2])  # the particles moved


def test_plot_curve_writes_png(tmp_path):
    x = np.arange(10)
    path = R.plot_curve(x, [x**2, x**1.5], tmp_path / "loss.png", "iteration", "loss",
                        "test", labels=["a", "b"], logy=True)
    img = iio.imread(path)
    assert img.shape[:2] == (480, 720)
    single = R.plot_curve(jnp.arange(4.0), jnp.arange(4.0), tmp_path / "one.png")
    assert single.exists()


def test_bad_inputs_raise_clear_errors():
    cam = _front_camera()
    with pytest.raises(ValueError, match="particles"):
        R.render_frame(np.zeros((3, 4)), camera=cam)
    with pytest.raises(ValueError, match="material_ids"):
        R.render_frame(np.zeros((2, 3)), material_ids=np.array([0, 99]), camera=cam)
    with pytest.raises(ValueError, match="particle_colors"):
        R.render_frame(np.zeros((2, 3)), particle_colors=np.zeros((3, 3)), camera=cam)
    with pytest.raises(ValueError, match="radius"):
        R.render_frame(np.zeros((2, 3)), radius=-1.0, camera=cam)
    with pytest.raises(ValueError, match="radius"):
        R.render_frame(np.zeros((2, 3)), radius=np.ones(3), camera=cam)
    with pytest.raises(ValueError, match="faces"):
        R.render_frame(None, meshes=[(np.zeros((3, 3)), np.array([[0, 1, 3]]))],
                       camera=cam)
    with pytest.raises(ValueError, match="up"):
        R.Camera(eye=(0, 0, 1), target=(0, 0, 0), up=(0, 0, 1))
    with pytest.raises(ValueError, match="bounds"):
        R.default_camera((0, 0, 0), (1, 1))
    with pytest.raises(ValueError, match="frames"):
        R.write_gif(np.zeros((0, 4, 4, 3), np.uint8), "/tmp/never.gif")


# ------------------------------------------------------------ cloths in the run pictures
#
# A hand-built task scene (no cloth contact, so no tracing state and no rollout):
# a 0.6 m square cloth hanging in the plane z = 0.5, one particle in front of it and
# one behind it, and a static box below it.  An orthographic camera looking along
# -z at 50 px/m maps world (X, Y) to col 50 X, row 50 (1 - Y).

CLOTH_LO, CLOTH_HI = 0.2, 0.8  # the sheet's x and y extent [m]
FRONT, BEHIND = (0.35, 0.5, 0.7), (0.65, 0.5, 0.3)  # particle centres [m]
BOX_CENTRE, BOX_HALF = (0.5, 0.1, 0.5), (0.1, 0.04, 0.04)
PX_PER_M, SIZE = 50, 50


def _px(x, y):
    """(row, col) of the pixel containing world (x, y) in the front view."""
    return int(PX_PER_M * (1.0 - y)), int(PX_PER_M * x)


def _lambert_u8(rgb, normal):
    """sRGB uint8 of albedo ``rgb`` lit by the runner's default light (render_frame's)."""
    light = np.array([0.35, 1.0, 0.55])
    light /= np.linalg.norm(light)
    shade = 0.3 + 0.7 * max(float(np.dot(normal, light)), 0.0)
    return _srgb_u8(R._to_linear(np.asarray(rgb)) * shade)


@pytest.fixture(scope="module")
def cloth_drawing():
    from softmac_jax import cloth, mesh, mpm, scene, sdf
    from softmac_jax.tasks import base, runner

    class ClothScene(base.Task):
        name = "render-cloth-test"
        configs = {"tiny": base.TaskConfig()}

        def build(self):
            x = np.array([FRONT, BEHIND])
            model = mpm.make_model(dim=3, n_grid=(14, 14, 14), dx=0.1, domain_lo=(-0.1, -0.1, -0.1), dt=1e-3,
                                   materials=[dict(kind="elastic", E=100.0, nu=0.2, rho=1.0)], particle_x=x,
                                   particle_vol=(0.05 / 0.6) ** 3, gravity=(0.0, 0.0, 0.0), bound=2,
                                   dtype="float64")
            sheet = mesh.grid(4, 4, size=(CLOTH_HI - CLOTH_LO,) * 2, plane="xy")
            sheet = mesh.ClothMesh(sheet.vertices + np.array([CLOTH_LO, CLOTH_LO, 0.5]), sheet.faces)
            cm = cloth.make_model(sheet, k_stretch=100.0, k_bend=0.01, density=0.1, dt=1e-3, dtype="float64")
            box = sdf.Collider.create(sdf.box(BOX_HALF), 0.5)
            return scene.build(model, mpm.init_state(model, x), cloths=[cm], statics=[box],
                               static_states=[sdf.ColliderState.create(jnp.asarray(BOX_CENTRE))], substeps=1)

    task = ClothScene("tiny", dtype="float64")
    front = R.Camera(eye=(0.5, 0.5, 3.0), target=(0.5, 0.5, 0.5), orthographic=True,
                     ortho_height=SIZE / PX_PER_M)
    drawing = runner.Drawing(task, size=SIZE, camera=front)
    obs = jax_tree_np(task.render_observe(task.scene, task.state0))
    return task, drawing, obs


def jax_tree_np(tree):
    import jax

    return jax.tree.map(np.asarray, tree)


def test_render_observation_carries_every_cloths_vertices(cloth_drawing):
    task, _, obs = cloth_drawing
    rest = np.asarray(task.scene.cloths[0].rest_x)
    assert len(obs["cloths"]) == 1 and obs["cloths"][0].shape == (16, 3)
    np.testing.assert_array_equal(obs["cloths"][0], rest)
    np.testing.assert_allclose(obs["pos"][0], BOX_CENTRE)  # the static box's pose
    moved = task.state0.replace(cloths=(task.state0.cloths[0].replace(x=task.state0.cloths[0].x + 0.1),))
    np.testing.assert_allclose(np.asarray(task.render_observe(task.scene, moved)["cloths"][0]), rest + 0.1,
                               rtol=0, atol=1e-12)  # read from the state, not the rest mesh
    from softmac_jax.tasks import runner

    framed = runner.Drawing(task, size=SIZE)  # its camera frames the initial state
    cols, rows, depth = R.project_points(framed.camera, np.concatenate([obs["cloths"][0], obs["x"]]), (SIZE, SIZE))
    assert np.all(depth > 0) and np.all((cols > 0) & (cols < SIZE) & (rows > 0) & (rows < SIZE))


def test_drawn_cloth_covers_its_pixels_in_the_cloth_colour_and_sorts_with_particles(cloth_drawing):
    task, drawing, obs = cloth_drawing
    img = drawing.draw(obs).astype(int)
    bare = drawing.draw({**obs, "cloths": ()}).astype(int)
    ii, jj = np.meshgrid(np.arange(SIZE) + 0.5, np.arange(SIZE) + 0.5, indexing="ij")
    x, y = jj / PX_PER_M, 1.0 - ii / PX_PER_M
    sheet = (x >= CLOTH_LO) & (x <= CLOTH_HI) & (y >= CLOTH_LO) & (y <= CLOTH_HI)
    r_px = drawing.radius * PX_PER_M
    in_front = (jj - PX_PER_M * FRONT[0]) ** 2 + (ii - PX_PER_M * (1 - FRONT[1])) ** 2 <= (r_px + 1) ** 2
    changed = np.any(img != bare, -1)
    assert not np.any(changed & ~sheet)  # the cloth changes nothing outside its square
    cloth_u8 = _lambert_u8(R.MATERIAL_COLORS["cloth"], (0.0, 0.0, 1.0))  # normal towards the eye
    visible = sheet & ~in_front
    assert visible.sum() > 0.8 * sheet.sum()
    np.testing.assert_allclose(img[visible], np.broadcast_to(cloth_u8, img[visible].shape), rtol=0, atol=COLOR_TOL)
    # The particle in front of the cloth is drawn over it; the one behind is hidden by it.
    fi, fj = _px(*FRONT[:2])
    bi, bj = _px(*BEHIND[:2])
    np.testing.assert_array_equal(img[fi, fj], bare[fi, fj])
    assert np.abs(img[fi, fj] - cloth_u8).max() > 20
    np.testing.assert_allclose(img[bi, bj], cloth_u8, rtol=0, atol=COLOR_TOL)
    assert np.abs(bare[bi, bj] - cloth_u8).max() > 20 and np.any(bare[bi, bj] != bare[0, 0])
    # The static box is a shaded mesh in its pose (its +z face, flat-shaded, below the sheet).
    ki, kj = _px(BOX_CENTRE[0], BOX_CENTRE[1])
    np.testing.assert_allclose(img[ki, kj], _lambert_u8(R.MATERIAL_COLORS["rigid"], (0.0, 0.0, 1.0)),
                               rtol=0, atol=COLOR_TOL)


def test_cloth_is_two_sided_and_the_target_panel_draws_a_target_cloth(cloth_drawing):
    from softmac_jax.tasks import runner

    task, drawing, obs = cloth_drawing
    back = R.Camera(eye=(0.5, 0.5, -3.0), target=(0.5, 0.5, 0.5), orthographic=True,
                    ortho_height=SIZE / PX_PER_M)
    seen = runner.Drawing(task, size=SIZE, camera=back).draw({**obs, "x": obs["x"] + 10.0})  # particles out of view
    ci, cj = _px(0.5, 0.5)  # mirrored view: the sheet's centre stays at the image centre
    np.testing.assert_allclose(seen[ci, cj], _lambert_u8(R.MATERIAL_COLORS["cloth"], (0.0, 0.0, -1.0)),
                               rtol=0, atol=COLOR_TOL)  # its back face, lit by the ambient term only
    # A cloth target (the towel's "cloth_x"): the panel draws that cloth and no particles.
    shift = np.array([0.1, 0.0, 0.0])
    tgt = drawing.draw_target({"cloth_x": obs["cloths"][0] + shift}).astype(int)
    alone = drawing._image(None, drawing.cloth_meshes((obs["cloths"][0] + shift,)))
    np.testing.assert_array_equal(tgt, alone)
    cloth_u8 = _lambert_u8(R.MATERIAL_COLORS["cloth"], (0.0, 0.0, 1.0))
    np.testing.assert_allclose(tgt[_px(*FRONT[:2])], cloth_u8, rtol=0, atol=COLOR_TOL)  # no particle drawn
    np.testing.assert_allclose(tgt[_px(CLOTH_HI + 0.05, 0.5)], cloth_u8, rtol=0, atol=COLOR_TOL)  # moved +x
    assert task.render_target({"other": np.zeros(3)}) == {} and drawing.draw_target({}) is None


def test_cutaway_shows_the_particles_inside_a_cup():
    from softmac_jax import sdf
    from softmac_jax.tasks import assets, runner

    v, f = assets.shape_mesh(sdf.open_cup(0.3, 0.5, 0.05))  # axis +y through the origin, bottom at y = 0
    v = v + np.array([0.0, -0.25, 0.0])
    cam = _front_camera(orthographic=True, ortho_height=1.0)  # 40 px/m at 40 px; looks along -z
    cut = runner.cutaway_faces(v, f, (0.0, -0.25, 0.0), (0.0, 1.0, 0.0), cam)
    centroid_z = v[cut].mean(1)[:, 2]
    assert np.all(centroid_z <= 1e-12)  # only the half behind the axis plane facing the camera
    assert 0.4 * len(f) < len(cut) < 0.6 * len(f)
    kw = dict(particle_colors=RED, radius=0.1, camera=cam, size=(40, 40), background=BLACK, light_dir=(0, 0, 1),
              ambient=1.0)
    inside = np.array([[0.0, 0.0, 0.0]])
    closed = R.render_frame(inside, meshes=[(v, f, BLUE)], **kw)
    opened = R.render_frame(inside, meshes=[(v, cut, BLUE)], **kw)
    np.testing.assert_array_equal(closed[20, 20], [0, 0, 255])  # hidden by the cup's front wall
    np.testing.assert_array_equal(opened[20, 20], [255, 0, 0])  # seen through the cut
    np.testing.assert_array_equal(opened[20, 28], [0, 0, 255])  # beside it (x = 0.21 m): the back inner wall
    along = runner.cutaway_faces(v, f, (0.0, -0.25, 0.0), (0.0, 0.0, 1.0), cam)  # looking along the axis
    assert len(along) == len(f)
