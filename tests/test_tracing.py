"""Tests of softmac_jax.tracing (issue 13): point–triangle geometry, the binned
nearest-face search and its overflow flags, the penetration state z, the cloth as a
collider (query / spread) and its gradients.

References are independent: the closest point is found exactly (rational arithmetic) by
enumerating the feasible candidates (plane projection, clamped edge projections) and
taking the nearest; the nearest face by brute force over all faces (numpy).
"""

from fractions import Fraction as Fr

import numpy as np
import pytest

import jax
import jax.numpy as jnp

from softmac_jax import mesh, tracing

# float64 geometry on O(1) coordinates: a few ulps of O(1) values, with margin.
GEOM_TOL = 1e-12
# Gradient vs central finite differences (issue figure).
GRAD_RTOL = 1e-5
FD_STEP = 1e-6


# ============================================================== numpy references


def ref_closest(p, a, b, c):
    """Closest point of triangle (a, b, c) to p, exactly (rational arithmetic on the
    float inputs): the candidates are the plane projection when it lies inside and the
    clamped projections on the three edges; the nearest is taken by exact comparison.
    Returns (distance, foot point, weights) rounded to float."""
    P, V = [Fr(float(t)) for t in p], [[Fr(float(t)) for t in v] for v in (a, b, c)]
    sub = lambda u, v: [x - y for x, y in zip(u, v)]  # noqa: E731
    dot = lambda u, v: sum(x * y for x, y in zip(u, v))  # noqa: E731
    cands = []
    ab, ac, ap = sub(V[1], V[0]), sub(V[2], V[0]), sub(P, V[0])
    d00, d01, d11 = dot(ab, ab), dot(ab, ac), dot(ac, ac)
    den = d00 * d11 - d01 * d01
    if den != 0:
        v = (d11 * dot(ap, ab) - d01 * dot(ap, ac)) / den
        w = (d00 * dot(ap, ac) - d01 * dot(ap, ab)) / den
        if v >= 0 and w >= 0 and v + w <= 1:
            cands.append([1 - v - w, v, w])
    for i, j in ((0, 1), (1, 2), (2, 0)):
        e = sub(V[j], V[i])
        ee = dot(e, e)
        t = min(max(dot(sub(P, V[i]), e) / ee, Fr(0)), Fr(1)) if ee != 0 else Fr(0)
        wts = [Fr(0)] * 3
        wts[i], wts[j] = 1 - t, t
        cands.append(wts)

    def foot(wts):
        return [sum(wts[k] * V[k][i] for k in range(3)) for i in range(3)]

    best = min(cands, key=lambda wts: dot(sub(P, foot(wts)), sub(P, foot(wts))))
    q = np.array([float(t) for t in foot(best)])
    return float(np.linalg.norm(np.asarray(p) - q)), q, np.array([float(t) for t in best])


def ref_distances(x, tri):
    """Float distances of points x (n, 3) to triangles tri (F, 3, 3), vectorised
    (plane projection when inside, else the nearest clamped edge projection)."""
    p = x[:, None, :]
    a, b, c = tri[None, :, 0], tri[None, :, 1], tri[None, :, 2]
    ab, ac, ap = b - a, c - a, p - a
    d00, d01, d11 = (ab * ab).sum(-1), (ab * ac).sum(-1), (ac * ac).sum(-1)
    den = d00 * d11 - d01 ** 2
    v = (d11 * (ap * ab).sum(-1) - d01 * (ap * ac).sum(-1)) / den
    w = (d00 * (ap * ac).sum(-1) - d01 * (ap * ab).sum(-1)) / den
    inside = (v >= 0) & (w >= 0) & (v + w <= 1)
    best = np.where(inside, np.linalg.norm(ap - v[..., None] * ab - w[..., None] * ac, axis=-1),
                    np.inf)
    for u0, u1 in ((a, b), (b, c), (c, a)):
        e = u1 - u0
        t = np.clip(((p - u0) * e).sum(-1) / (e * e).sum(-1), 0, 1)
        best = np.minimum(best, np.linalg.norm(p - u0 - t[..., None] * e, axis=-1))
    return best


def brute_nearest(x, tri, radius):
    """Nearest face (or -1 beyond radius) and distance of each particle (numpy)."""
    d = ref_distances(x, tri)
    k = np.argmin(d, 1)
    dmin = d[np.arange(len(x)), k]
    return np.where(dmin <= radius, k, -1), dmin


def _rotation(rng):
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    return q


# ================================================================== geometry


def _check_against_reference(tris, pts, check_weights=True):
    q, w, region = jax.jit(tracing.closest_point_triangle)(
        pts, tris[:, 0], tris[:, 1], tris[:, 2])
    q, w, region = map(np.asarray, (q, w, region))
    for i in range(len(pts)):
        d_ref, q_ref, w_ref = ref_closest(pts[i], *tris[i])
        assert abs(np.linalg.norm(pts[i] - q[i]) - d_ref) <= GEOM_TOL
        np.testing.assert_allclose(q[i], q_ref, atol=GEOM_TOL, rtol=0)
        if check_weights:
            np.testing.assert_allclose(w[i], w_ref, atol=GEOM_TOL, rtol=0)
    assert np.all(w >= 0)
    np.testing.assert_allclose(w.sum(-1), 1.0, rtol=0, atol=GEOM_TOL)
    np.testing.assert_allclose(np.einsum("nk,nki->ni", w, tris), q, rtol=0, atol=GEOM_TOL)
    return region


def test_closest_point_matches_reference_in_every_region():
    rng = np.random.default_rng(0)
    n = 800
    tris = rng.normal(size=(n, 3, 3))
    # points around each triangle: in its plane and off it, inside and outside
    cen = tris.mean(1)
    pts = cen + 1.5 * rng.normal(size=(n, 3)) * np.linalg.norm(tris[:, 0] - cen, axis=-1)[:, None]
    region = _check_against_reference(tris, pts)
    counts = np.bincount(region, minlength=7)
    assert np.all(counts >= 10), counts  # face, 3 vertices, 3 edges all exercised


def test_closest_point_on_constructed_regions():
    """Points built inside each Voronoi region of a fixed obtuse triangle."""
    rng = np.random.default_rng(1)
    R = _rotation(rng)
    a, b, c = (np.array(v) @ R.T for v in ([0.0, 0, 0], [1.0, 0, 0], [1.6, 0.4, 0]))
    n_hat = np.cross(b - a, c - a)
    n_hat /= np.linalg.norm(n_hat)
    tris, pts, expect = [], [], []
    for _ in range(40):
        h = rng.uniform(-0.5, 0.5)
        bary = rng.dirichlet([2, 2, 2])
        pts.append(bary @ np.stack([a, b, c]) + h * n_hat)  # face region
        expect.append(0)
        for k, (u, v) in enumerate(((b, c), (c, a), (a, b))):  # edge opposite k
            t = rng.uniform(0.1, 0.9)
            e = v - u
            out = np.cross(e, n_hat)
            out /= np.linalg.norm(out)
            if out @ ((a, b, c)[k] - u) > 0:
                out = -out
            pts.append(u + t * e + rng.uniform(0.05, 0.5) * out + h * n_hat)
            expect.append(tracing.REGION_EDGE + k)
        for k, v in enumerate((a, b, c)):  # vertex k: beyond both incident edges
            o1, o2 = (a, b, c)[(k + 1) % 3] - v, (a, b, c)[(k + 2) % 3] - v
            d = -(o1 / np.linalg.norm(o1) + o2 / np.linalg.norm(o2))
            pts.append(v + rng.uniform(0.05, 0.5) * d / np.linalg.norm(d) + h * n_hat)
            expect.append(tracing.REGION_VERTEX + k)
    pts = np.array(pts)
    tris = np.broadcast_to(np.stack([a, b, c]), (len(pts), 3, 3)).copy()
    region = _check_against_reference(tris, pts)
    np.testing.assert_array_equal(region, expect)


@pytest.mark.parametrize("kind", ["sliver", "short_edge", "needle"])
def test_closest_point_on_slivers(kind):
    rng = np.random.default_rng(2)
    n = 200
    tris, pts = [], []
    for _ in range(n):
        R = _rotation(rng)
        if kind == "sliver":  # a flat triangle, height 1e-3 of its base
            t = np.array([[0, 0, 0], [1, 0, 0], [rng.uniform(0.2, 0.8), 1e-3, 0]])
        elif kind == "short_edge":  # two vertices 1e-3 apart
            t = np.array([[0, 0, 0], [1, 0, 0], [1, 1e-3, 0]])
        else:  # obtuse needle: the apex beyond the base
            t = np.array([[0, 0, 0], [1, 0, 0], [1.5, 2e-3, 0]])
        t = t @ R.T + rng.normal(size=3)
        tris.append(t)
        pts.append(t.mean(0) + rng.normal(size=3) * rng.choice([1e-3, 1e-1, 1.0]))
    _check_against_reference(np.array(tris), np.array(pts))


def test_closest_point_on_degenerate_triangles():
    """Collinear and coincident vertices: the triangle is its longest edge; weights are
    not unique there, so only distance, foot point and the weights' consistency count."""
    rng = np.random.default_rng(3)
    tris, pts = [], []
    for _ in range(150):
        a, b = rng.normal(size=3), rng.normal(size=3)
        c = a + rng.choice([0.0, 0.3, 1.0, 1.7]) * (b - a)  # on the line, or coincident
        perm = rng.permutation(3)
        tris.append(np.stack([a, b, c])[perm])
        pts.append(a + rng.normal(size=3))
    _check_against_reference(np.array(tris), np.array(pts), check_weights=False)


def test_distance_gradient_is_finite_everywhere():
    tri = jnp.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
    pts = jnp.array([[0.2, 0.2, 0.0], [0.0, 0, 0], [0.5, 0.5, 0], [0.5, 0, 0], [2, 2, 0],
                     [0.2, 0.2, 1e-300]])
    degen = jnp.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0]])
    coinc = jnp.array([[0.0, 0, 0], [0, 0, 0], [0, 0, 0]])

    def f(p, t):
        return tracing.point_triangle_distance(p, t[0], t[1], t[2])[0]

    g = jax.jit(jax.vmap(jax.grad(f, argnums=(0, 1)), in_axes=(0, None)))
    for t in (tri, degen, coinc):
        gp, gt = g(pts, t)
        assert np.all(np.isfinite(gp)) and np.all(np.isfinite(gt))


# ======================================================== binned nearest faces

# One jitted function per entry point: a compilation is reused by every test that calls
# it with the same (static) model and shapes.
INIT = jax.jit(tracing.init)
UPDATE_MPM = jax.jit(tracing.update_after_mpm)
UPDATE_CLOTH = jax.jit(tracing.update_after_cloth)
QUERY = jax.jit(tracing.query)
FORECAST = jax.jit(tracing.query_forecast)
SPREAD = jax.jit(tracing.spread)


def _bumpy_disc(seed=0):
    rng = np.random.default_rng(seed)
    m = mesh.hex_disc(8, 0.125).transformed(1.5, (2.5, 2.0, 2.5))
    v = m.vertices.copy()
    v[:, 1] += 0.05 * rng.normal(size=len(v))
    return mesh.ClothMesh(v, m.faces)


def _band_cloud(v, n, radius, seed):
    rng = np.random.default_rng(seed)
    lo, hi = v.min(0) - radius, v.max(0) + radius
    return rng.uniform(lo, hi, size=(n, 3))


@pytest.fixture(scope="module")
def disc_case():
    m = _bumpy_disc()
    r = 0.08
    x = _band_cloud(m.vertices, 600, r, 1)
    tm = tracing.build(m, len(x), search_radius=r)
    return m, tm, x


def test_tortilla_mesh_is_the_facts_one():
    m = mesh.hex_disc(8, 0.125)
    assert (m.n_vertices, m.n_faces) == (217, 384)


def _assert_nearest(st, cloth, x, radius):
    f_ref, d_ref = brute_nearest(x, cloth.vertices[cloth.faces], radius)
    f = np.asarray(st.face)
    tri = cloth.vertices[cloth.faces]
    for i in np.flatnonzero(f != f_ref):  # only ties: a face at the same distance
        assert f[i] >= 0 and f_ref[i] >= 0, (i, f[i], f_ref[i], d_ref[i])
        assert abs(ref_distances(x[i:i + 1], tri[f[i]:f[i] + 1])[0, 0] - d_ref[i]) <= GEOM_TOL
    return f_ref


def test_binned_search_finds_the_brute_force_nearest_face(disc_case):
    m, tm, x = disc_case
    st = INIT(tm, jnp.asarray(m.vertices), jnp.asarray(x))
    assert tracing.flags(st) == 0
    f_ref = _assert_nearest(st, m, x, tm.search_radius)
    assert 200 < np.sum(f_ref >= 0) < len(x)  # most of the cloud is within reach
    # the same model on the disc folded over itself (two layers share cells)
    v = m.vertices.copy()
    fold = v[:, 0] > 2.5
    v[fold, 0] = 5.0 - v[fold, 0]
    v[fold, 1] += 0.1
    folded = mesh.ClothMesh(v, m.faces)
    xf = _band_cloud(folded.vertices, len(x), tm.search_radius, 2)
    st = INIT(tm, jnp.asarray(folded.vertices), jnp.asarray(xf))
    assert tracing.flags(st) == 0
    _assert_nearest(st, folded, xf, tm.search_radius)
    # cells much smaller than the faces (a face spans many cells)
    fine = tracing.build(m, len(x), search_radius=tm.search_radius, cell_size=0.12)
    assert fine.span >= 5 and fine.dims[0] < 5.0 / 0.12  # (and the cells wrap around)
    st = INIT(fine, jnp.asarray(m.vertices), jnp.asarray(x))
    assert tracing.flags(st) == 0
    _assert_nearest(st, m, x, tm.search_radius)


def test_overflow_flags_are_raised_exactly_when_over_capacity(disc_case):
    m, tm, x = disc_case
    X, xj = jnp.asarray(m.vertices), jnp.asarray(x)
    st = INIT(tm, X, xj)
    fullest = int(np.max(np.sum(np.asarray(st.bins) >= 0, 1)))
    assert fullest < tm.bin_capacity
    bins = jax.jit(tracing._build_bins)
    b, _, fl = bins(tm.replace(bin_capacity=fullest), X)
    assert int(fl) == 0
    np.testing.assert_array_equal(b, np.asarray(st.bins)[:, :fullest])
    assert int(bins(tm.replace(bin_capacity=fullest - 1), X)[2]) == tracing.TraceFlag.BIN_OVERFLOW
    # the band buffer: exact at its capacity, flagged one below
    band = np.asarray(st.band)
    in_band = int(np.sum(band < len(x)))
    lo, hi = m.vertices.min(0) - tm.search_radius, m.vertices.max(0) + tm.search_radius
    mask = np.all((x >= lo) & (x <= hi), 1)
    idx, count = jax.jit(tracing._compact, static_argnums=1)(jnp.asarray(mask), in_band)
    assert int(count) == in_band == mask.sum()
    np.testing.assert_array_equal(idx, np.flatnonzero(mask))
    st_band = INIT(tm.replace(band_capacity=in_band - 1), X, xj)
    assert tracing.flags(st_band) == tracing.TraceFlag.BAND_OVERFLOW
    # a cloth stretched beyond the grid layout's allowance
    assert tracing.flags(INIT(tm, X * 2.0 - 2.5, xj)) & tracing.TraceFlag.FACE_SPAN
    bigger = tracing.grow(tm.replace(bin_capacity=fullest - 1, band_capacity=in_band - 1),
                          tracing.TraceFlag.BIN_OVERFLOW | tracing.TraceFlag.BAND_OVERFLOW)
    assert bigger.bin_capacity == 2 * (fullest - 1)
    assert bigger.band_capacity == min(2 * (in_band - 1), len(x))


# ============================================================ penetration state


def _run_paths(tm, X, paths, forecast=False):
    """z and faces after each waypoint of per-particle paths (T, n, 3), mesh fixed
    (and, with forecast, the forecast distances of each move before it is traced)."""
    st = INIT(tm, X, jnp.asarray(paths[0]))
    zs, faces, fc = [np.asarray(st.z)], [np.asarray(st.face)], []
    for t in range(1, len(paths)):
        x0, x1 = jnp.asarray(paths[t - 1]), jnp.asarray(paths[t])
        if forecast:
            fc.append(np.asarray(FORECAST(tm, st, X, jnp.zeros_like(X), x0, x1).distance))
        st = UPDATE_MPM(tm, st, X, x0, x1)
        zs.append(np.asarray(st.z))
        faces.append(np.asarray(st.face))
    assert tracing.flags(st) == 0
    if forecast:
        return np.array(zs), np.array(faces), np.array(fc)
    return np.array(zs), np.array(faces)


def _n_flips(zs):
    return np.sum(np.abs(np.diff(zs.astype(int), axis=0)), 0)


def _vertex_normal(v, f, vid):
    """Angle-weighted normal of a vertex of a consistently wound mesh (numpy)."""
    nsum = np.zeros(3)
    for tri in f:
        if vid in tri:
            k = list(tri).index(vid)
            p0, p1, p2 = v[tri[k]], v[tri[(k + 1) % 3]], v[tri[(k + 2) % 3]]
            e1, e2 = p1 - p0, p2 - p0
            ang = np.arccos(e1 @ e2 / np.linalg.norm(e1) / np.linalg.norm(e2))
            nf = np.cross(v[tri[1]] - v[tri[0]], v[tri[2]] - v[tri[0]])
            nsum += ang * nf / np.linalg.norm(nf)
    return nsum / np.linalg.norm(nsum)


def _dome_height(x, z):
    return 0.3 * (x ** 2 + z ** 2) + 0.12 * x * z


def _crossing_paths(v, f, T):
    """Paths from +side to -side through face interiors, interior edge midpoints and
    interior vertices (6 faces each), along the normal and tilted; each path's middle
    waypoint lies exactly on the crossing point."""
    s = np.linspace(1.0, -1.0, T)
    paths = []
    for fi in (0, 7, 30, 55):
        nf = np.cross(v[f[fi][1]] - v[f[fi][0]], v[f[fi][2]] - v[f[fi][0]])
        paths.append(np.array([0.5, 0.3, 0.2]) @ v[f[fi]] + 0.02 * s[:, None] * nf / np.linalg.norm(nf))
    count = {}
    for tri in f:
        for k in range(3):
            e = tuple(sorted((tri[k], tri[(k + 1) % 3])))
            count[e] = count.get(e, 0) + 1
    for e in [e for e, c in count.items() if c == 2][::9][:6]:
        nrm = _vertex_normal(v, f, e[0]) + _vertex_normal(v, f, e[1])
        tilt = np.cross(nrm, v[e[1]] - v[e[0]])
        d = nrm / np.linalg.norm(nrm) + 0.5 * tilt / np.linalg.norm(tilt)
        paths.append(0.5 * (v[e[0]] + v[e[1]]) + 0.02 * s[:, None] * d)
    for vid in (0, 1, 3, 8, 12):
        nv = _vertex_normal(v, f, vid)
        tilt = np.cross(nv, [1.0, 0, 0])
        for d in (nv, nv + 0.7 * tilt / np.linalg.norm(tilt)):
            paths.append(v[vid] + 0.02 * s[:, None] * d)
    return np.stack(paths, 1)


def _gliding_paths(v, f, T, h):
    """Paths at distance ~h from the surface on both sides, in steps longer than h,
    over faces, edges and vertices (a row of vertices and edges included)."""
    rng = np.random.default_rng(4)
    paths = []
    for side in (1.0, -1.0):
        for _ in range(6):
            ang = rng.uniform(0, 2 * np.pi)
            t = np.linspace(0.0, 0.22, T)
            xz = rng.uniform(-0.1, 0.1, size=2) + t[:, None] * np.array([np.cos(ang), np.sin(ang)])
            surf = np.stack([xz[:, 0], _dome_height(xz[:, 0], xz[:, 1]), xz[:, 1]], 1)
            g = np.stack([-0.6 * xz[:, 0] - 0.12 * xz[:, 1], np.ones(T),
                          -0.6 * xz[:, 1] - 0.12 * xz[:, 0]], 1)
            paths.append(surf + side * h * g / np.linalg.norm(g, axis=1, keepdims=True))
    row = np.flatnonzero(np.abs(v[:, 0]) < 1e-12)
    row = row[np.argsort(v[row, 2])]
    nrm = np.array([_vertex_normal(v, f, i) for i in row])
    pts = np.concatenate([np.linspace(v[i], v[j], 6, endpoint=False) for i, j in zip(row[:-1], row[1:])])
    nrm = np.repeat(nrm[:-1], 6, 0)
    idx = np.linspace(0, len(pts) - 1, T).astype(int)
    for side in (1.0, -1.0):
        paths.append((pts + side * h * nrm)[idx])
    return np.stack(paths, 1)


@pytest.fixture(scope="module")
def dome():
    """A curved hexagonal disc (a dome: vertex fans are not flat), one tracing model for
    every particle set used with it, and the results of the path runs."""
    m = mesh.hex_disc(4, 0.1)
    v = m.vertices.copy()
    v[:, 1] = _dome_height(v[:, 0], v[:, 2])
    dome = mesh.ClothMesh(v, m.faces)
    T = 25
    cross = _crossing_paths(v, m.faces, 9)
    cross = np.concatenate([cross, np.repeat(cross[-1:], T - 9, 0)])  # then rest
    glide = _gliding_paths(v, m.faces, T, 0.006)
    paths = np.concatenate([cross, glide], 1)
    tm = tracing.build(dome, paths.shape[1], search_radius=0.05)
    return dict(mesh=dome, tm=tm, paths=paths, n_cross=cross.shape[1])


def test_z_flips_once_through_faces_edges_and_vertices(dome):
    tm, paths, nc = dome["tm"], dome["paths"], dome["n_cross"]
    X = jnp.asarray(dome["mesh"].vertices)
    zs, faces, fc = _run_paths(tm, X, paths, forecast=True)
    assert np.all(faces[:, :nc] >= 0)
    np.testing.assert_array_equal(_n_flips(zs[:, :nc]), 1)
    np.testing.assert_array_equal(zs[-1, :nc], 1)
    # the forecast of each move (before it is traced) has the sign the trace then gives
    off = np.abs(fc) > 1e-9  # not the waypoint on the cloth itself
    np.testing.assert_array_equal((fc < 0)[off], (zs[1:] == 1)[off])
    # and back: every particle returns to its legal side
    zs2, _ = _run_paths(tm, X, np.concatenate([paths, paths[::-1]]))
    np.testing.assert_array_equal(_n_flips(zs2[:, :nc]), 2)
    np.testing.assert_array_equal(zs2[-1], 0)
    np.testing.assert_array_equal(_n_flips(zs2[:, nc:]), 0)


def test_z_never_flips_alongside_the_surface(dome):
    tm, paths, nc = dome["tm"], dome["paths"], dome["n_cross"]
    v, f = dome["mesh"].vertices, dome["mesh"].faces
    glide = paths[:, nc:]
    # the paths really stay off the (piecewise-flat) mesh: sampled every 0.5 mm along
    # each segment, farther from it than half the sample spacing
    fine = np.concatenate([glide[:-1] + a * (glide[1:] - glide[:-1]) for a in np.linspace(0, 1, 20)])
    assert ref_distances(fine.reshape(-1, 3), v[f]).min(1).min() > 0.001
    steps = np.linalg.norm(np.diff(glide, axis=0), axis=-1)
    assert steps.min() > 0.0065  # longer than the distance: the reach gate is open
    zs, faces = _run_paths(tm, jnp.asarray(v), paths)
    assert np.all(faces[:, nc:] >= 0)
    np.testing.assert_array_equal(_n_flips(zs[:, nc:]), 0)


def test_a_jump_beyond_the_neighbourhood_is_flagged_not_traced(dome):
    tm, paths = dome["tm"], dome["paths"]
    X = jnp.asarray(dome["mesh"].vertices)
    x0 = jnp.asarray(paths[0])
    st = INIT(tm, X, x0)
    f0 = int(st.face[0])
    # particle 0 jumps across the dome, to 1 mm below a face far from its old one
    far = int(np.argmax(np.linalg.norm(dome["mesh"].vertices[tm.faces.array].mean(1)
                                       - np.asarray(x0[0]), axis=1)))
    assert far not in tm.nbr.array[f0]
    t = dome["mesh"].vertices[tm.faces.array[far]]
    nf = np.cross(t[1] - t[0], t[2] - t[0])
    x1 = x0.at[0].set(jnp.asarray(t.mean(0) - 1e-3 * nf / np.linalg.norm(nf)))
    x1 = x1.at[1].set(jnp.array([9.0, 9.0, 9.0]))  # particle 1 leaves reach: no flag
    st1 = UPDATE_MPM(tm, st, X, x0, x1)
    assert tracing.flags(st1) == tracing.TraceFlag.TRACE_LOST
    assert int(st1.face[0]) == far and int(st1.z[0]) == 0  # z kept
    assert int(st1.face[1]) == -1 and int(st1.z[1]) == 0
    np.testing.assert_array_equal(np.asarray(st1.face)[2:], np.asarray(st.face)[2:])


def test_z_flips_once_when_the_cloth_moves_past_particles():
    m = mesh.grid(8, 8, (0.7, 0.7), "xz")
    rng = np.random.default_rng(5)
    n = 60
    x = np.c_[rng.uniform(0.05, 0.65, n), np.full(n, -0.045), rng.uniform(0.05, 0.65, n)]
    x[:5, 0] = 0.73  # beside the rim (3 cm): the rim sweeps past, out of reach
    x[5:10] = m.vertices[[9, 10, 18, 27, 36]] + [0, -0.045, 0]  # under vertices
    tm = tracing.build(m, n, search_radius=0.05)
    X, xj = jnp.asarray(m.vertices), jnp.asarray(x)
    st = INIT(tm, X, xj)
    zs = [np.asarray(st.z)]
    for _ in range(8):  # the cloth moves down by 1 cm per step, through the particles
        Xn = X - jnp.array([0.0, 0.01, 0.0])
        st = UPDATE_CLOTH(tm, st, X, Xn, xj)
        X = Xn
        zs.append(np.asarray(st.z))
    zs = np.array(zs)
    assert tracing.flags(st) == 0
    np.testing.assert_array_equal(_n_flips(zs)[:5], 0)
    np.testing.assert_array_equal(_n_flips(zs)[5:], 1)
    np.testing.assert_array_equal(zs[-1, 5:], 1)
    # flags are sticky: a step that overstretches the cloth is remembered
    st = UPDATE_CLOTH(tm, st, X, 3.0 * X, xj)
    st = UPDATE_CLOTH(tm, st, 3.0 * X, X, xj)
    assert tracing.flags(st) & tracing.TraceFlag.FACE_SPAN


def _mobius_point(u, s, R=0.5):
    rad = R + s * np.cos(u / 2)
    return np.stack([rad * np.cos(u), rad * np.sin(u), s * np.sin(u / 2)], -1)


def _mobius_normal(u, s, eps=1e-6):
    du = (_mobius_point(u + eps, s) - _mobius_point(u - eps, s)) / (2 * eps)
    ds = (_mobius_point(u, s + eps) - _mobius_point(u, s - eps)) / (2 * eps)
    n = np.cross(du, ds)
    return n / np.linalg.norm(n, axis=-1, keepdims=True)


def test_z_on_the_mobius_strip_across_its_seam():
    m = mesh.mobius(40, 5, 0.5, 0.2)
    v = m.vertices
    du = 2 * np.pi / 40
    T = 30
    paths = []
    # alongside, across the seam (u = 2 pi = 0)
    for s0, h in ((0.025, 0.01), (-0.06, -0.01), (0.0, 0.01)):
        u = np.linspace(2 * np.pi - 4 * du, 2 * np.pi + 4 * du, T)
        paths.append(_mobius_point(u, s0) + h * _mobius_normal(u, s0))
    # through the seam: a seam edge midpoint, a seam vertex, faces next to the seam
    s = np.linspace(1.0, -1.0, T)
    for u0, s0 in ((0.0, 0.025), (0.0, 0.0), (-0.3 * du, 0.03), (0.3 * du, -0.07)):
        n0 = _mobius_normal(np.array([u0]), s0)[0]
        p0 = _mobius_point(np.array([u0]), s0)[0]
        if u0 == 0.0:  # the seam line is a column of mesh vertices and edges
            i = np.argmin(np.linalg.norm(v - p0, axis=1))
            p0 = v[i] if s0 == 0.0 else 0.5 * (v[i] + v[i + 1])
        paths.append(p0 + 0.02 * s[:, None] * n0)
    paths = np.stack(paths, 1)
    tm = tracing.build(m, paths.shape[1], search_radius=0.04)
    zs, faces = _run_paths(tm, jnp.asarray(v), paths)
    assert np.all(faces >= 0)
    np.testing.assert_array_equal(_n_flips(zs), [0, 0, 0, 1, 1, 1, 1])
    # the neighbourhoods of faces at the seam reach across it, with reversed windings
    f0 = 2 * 39 * 4  # first face of the last column (u just below 2 pi)
    nb = tm.nbr.array[f0]
    across = (nb >= 0) & (nb < 8)
    assert np.any(across) and np.any(tm.nbr_flip.array[f0][across] == -1)


def test_neighbourhoods_are_geometric_and_oriented():
    m = mesh.grid(10, 10, (0.9, 0.9), "xz")
    small = tracing.neighbourhoods(m.vertices, m.faces, 0.0)
    big = tracing.neighbourhoods(m.vertices, m.faces, 0.25)
    # radius 0: the centre face and the 12 faces touching it (interior grid face)
    assert max(np.sum(small[0] >= 0, 1)) == 13
    assert np.sum(big[0] >= 0, 1).max() > 13
    assert np.all(small[1][small[0] >= 0] == 1)  # the grid is consistently wound
    tri = m.vertices[m.faces]
    for c in (0, 50, 99):
        nb = big[0][c][big[0][c] >= 0]
        d = tracing._np_triangle_distance(np.repeat(tri[c][None], len(nb), 0), tri[nb])
        assert np.all(d <= 0.25)
        # and every face within the radius is in it (the grid's are edge-connected)
        others = np.setdiff1d(np.arange(len(tri)), nb)
        d_o = tracing._np_triangle_distance(np.repeat(tri[c][None], len(others), 0), tri[others])
        assert np.all(d_o > 0.25 - 1e-12)
    mob = mesh.mobius(12, 3)
    with pytest.raises(ValueError, match="not orientable"):
        tracing.neighbourhoods(mob.vertices, mob.faces, 10.0)


def test_bad_arguments_are_rejected():
    m = mesh.grid(4, 4, (0.3, 0.3), "xz")
    with pytest.raises(ValueError, match="search_radius"):
        tracing.build(m, 10, search_radius=0.0)
    with pytest.raises(ValueError, match="n_particles"):
        tracing.build(m, 0, search_radius=0.1)
    with pytest.raises(ValueError, match="faces"):
        tracing.build(mesh.ClothMesh(m.vertices, m.faces[:, :2]), 10, search_radius=0.1)
    tm = tracing.build(m, 10, search_radius=0.1)
    with pytest.raises(ValueError, match="expected 10 particles"):
        tracing.init(tm, jnp.asarray(m.vertices), jnp.zeros((11, 3)))


# ============================================================ collider queries


@pytest.fixture(scope="module")
def collider_case(dome):
    """Particles near the dome in face, edge and vertex regions on both sides (padded
    with far particles to the dome model's particle count)."""
    v, f, tm = dome["mesh"].vertices, dome["mesh"].faces, dome["tm"]
    rng = np.random.default_rng(6)
    pts = []
    for fi in rng.choice(len(f), 10, replace=False):
        t = v[f[fi]]
        nf = np.cross(t[1] - t[0], t[2] - t[0])
        pts.append(rng.dirichlet([3, 3, 3]) @ t + rng.choice([-1, 1]) * 0.01 * nf / np.linalg.norm(nf))
    rim = np.flatnonzero(np.abs(np.hypot(v[:, 0], v[:, 2]) - 0.4) < 1e-9)
    rim = rim[np.argsort(np.arctan2(v[rim, 0], v[rim, 2]))]
    for k in range(0, len(rim), 4):  # beyond the rim: vertex and edge regions
        i, j = rim[k], rim[(k + 1) % len(rim)]
        for p in (v[i], 0.5 * (v[i] + v[j])):
            out = np.array([p[0], 0.0, p[2]])
            pts.append(p + 0.015 * out / np.linalg.norm(out) + [0, 0.004, 0])
    n_valid = len(pts)
    pts += [[5.0, 5.0, 5.0 + k] for k in range(tm.n_particles - n_valid)]
    x0 = np.array(pts)
    st = INIT(tm, jnp.asarray(v), jnp.asarray(x0))
    vel = rng.normal(size=v.shape)
    return tm, st, v, vel, x0, n_valid


def test_query_distance_normal_velocity(collider_case):
    tm, st, v, vel, x0, nv = collider_case
    X, V, x = jnp.asarray(v), jnp.asarray(vel), jnp.asarray(x0)
    cq = QUERY(tm, st, X, V, x)
    valid = np.asarray(cq.valid)
    assert np.all(valid[:nv]) and not np.any(valid[nv:])
    faces, w = np.asarray(cq.face), np.asarray(cq.weights)
    regions = set()
    for i in range(nv):
        vid = tm.faces.array[faces[i]]
        d_ref, q_ref, w_ref = ref_closest(x0[i], *v[vid])
        assert abs(float(cq.distance[i]) - d_ref) <= GEOM_TOL  # z = 0: d > 0
        np.testing.assert_allclose(cq.point[i], q_ref, rtol=0, atol=GEOM_TOL)
        np.testing.assert_allclose(w[i], w_ref, rtol=0, atol=GEOM_TOL)
        np.testing.assert_allclose(cq.normal[i], (x0[i] - q_ref) / d_ref, rtol=0, atol=1e-10)
        np.testing.assert_allclose(cq.velocity[i], w_ref @ vel[vid], rtol=0, atol=GEOM_TOL)
        regions.add(int(np.sum(w_ref > 0)))
    assert regions == {1, 2, 3}  # vertex, edge and face regions all present
    # no face within reach: distance = search radius, and nothing else
    assert np.all(np.asarray(cq.face)[nv:] == -1)
    np.testing.assert_array_equal(np.asarray(cq.distance)[nv:], tm.search_radius)
    for fld in (cq.weights, cq.normal, cq.velocity):
        assert np.all(np.asarray(fld)[nv:] == 0)
    # a penetrated particle (z = 1): distance and normal flip
    cq1 = QUERY(tm, st.replace(z=st.z.at[0].set(1)), X, V, x)
    np.testing.assert_allclose(cq1.distance[0], -cq.distance[0])
    np.testing.assert_allclose(cq1.normal[0], -cq.normal[0])
    # the band query gives the same rows for the band particles
    qb, idx = tracing.query_band(tm, st, X, V, x)
    idx = np.asarray(idx)
    ok = idx < len(x0)
    assert ok.sum() >= nv
    np.testing.assert_allclose(np.asarray(qb.distance)[ok], np.asarray(cq.distance)[idx[ok]])
    np.testing.assert_allclose(np.asarray(qb.weights)[ok], w[idx[ok]])


def test_spread_balances_force_and_torque_with_the_interpolation_weights(collider_case):
    tm, st, v, vel, x0, nv = collider_case
    rng = np.random.default_rng(7)
    X, V = jnp.asarray(v), jnp.asarray(vel)
    cq = QUERY(tm, st, X, V, jnp.asarray(x0))
    force = jnp.asarray(rng.normal(size=x0.shape))
    f_in = np.asarray(force)[:nv]  # rows without a face give the cloth nothing
    fv = np.asarray(SPREAD(tm, cq.face, cq.weights, force))
    np.testing.assert_allclose(fv.sum(0), f_in.sum(0), rtol=0, atol=1e-13)
    point = np.asarray(cq.point)[:nv]
    for c in (np.zeros(3), rng.normal(size=3) * 10):
        tq_v = np.cross(v - c, fv).sum(0)
        tq_p = np.cross(point - c, f_in).sum(0)
        np.testing.assert_allclose(tq_v, tq_p, rtol=0, atol=1e-12 * (1 + np.abs(c).max()))
    # the spread is the transpose of the velocity interpolation (the same weights)
    rhs = float(jnp.sum(force * cq.velocity))
    assert abs(float(np.sum(fv * vel)) - rhs) <= 1e-12 * (1 + abs(rhs))
    # per particle: vertex k of its face receives weights[k] * force
    w = np.asarray(cq.weights)
    for i in range(nv):
        one = jnp.zeros_like(force).at[i].set(force[i])
        fi = np.asarray(SPREAD(tm, cq.face, cq.weights, one))
        vid = tm.faces.array[int(cq.face[i])]
        expect = np.zeros_like(fi)
        np.add.at(expect, vid, w[i][:, None] * np.asarray(force[i]))
        np.testing.assert_allclose(fi, expect, rtol=0, atol=1e-15)
    # the reference code's permuted weights (w1, w2, w0) break both identities
    fp = np.asarray(SPREAD(tm, cq.face, jnp.roll(cq.weights, -1, axis=1), force))
    np.testing.assert_allclose(fp.sum(0), f_in.sum(0), rtol=0, atol=1e-13)  # the force still sums
    tq_bad = np.cross(v, fp).sum(0) - np.cross(point, f_in).sum(0)
    assert np.abs(tq_bad).max() > 1e-3
    assert abs(float(np.sum(fp * vel)) - rhs) > 1e-3


def test_query_and_spread_gradients_match_finite_differences(collider_case):
    tm, st, v, vel, x0, nv = collider_case
    rng = np.random.default_rng(8)
    c = [jnp.asarray(rng.normal(size=s)) for s in ((len(x0),),) + (x0.shape,) * 4 + (v.shape,)]
    force = jnp.asarray(rng.normal(size=x0.shape))

    def loss(X, V, x):
        cq = tracing.query(tm, st, X, V, x)
        fv = tracing.spread(tm, cq.face, cq.weights, force * (1.0 + cq.distance[:, None]))
        cf = tracing.query_forecast(tm, st, X, V, x, x + 1e-3 * c[1])
        return (jnp.sum(c[0] * cq.distance) + jnp.sum(c[1] * cq.normal)
                + jnp.sum(c[2] * cq.velocity) + jnp.sum(c[3] * cq.point)
                + jnp.sum(c[4] * cq.weights) + jnp.sum(c[5] * fv)
                + jnp.sum(c[0] * cf.distance) + jnp.sum(c[2] * cf.normal))

    vg = jax.jit(jax.value_and_grad(loss, argnums=(0, 1, 2)))
    args = [jnp.asarray(v), jnp.asarray(vel), jnp.asarray(x0)]
    _, grads = vg(*args)
    for a in range(3):
        g = np.asarray(grads[a])
        assert np.all(np.isfinite(g))
        for d in rng.normal(size=(3,) + g.shape):
            plus = [arg + FD_STEP * d if k == a else arg for k, arg in enumerate(args)]
            minus = [arg - FD_STEP * d if k == a else arg for k, arg in enumerate(args)]
            fd = (float(vg(*plus)[0]) - float(vg(*minus)[0])) / (2 * FD_STEP)
            an = float(np.sum(g * d))
            assert abs(fd - an) <= GRAD_RTOL * max(abs(an), 1.0), (a, fd, an)


def test_tracing_carries_no_gradient_and_queries_keep_dtype(collider_case):
    tm, st, v, vel, x0, nv = collider_case
    X, x = jnp.asarray(v), jnp.asarray(x0)

    def traced(x, X):  # every leaf of the state after both updates, as floats
        s = tracing.update_after_mpm(tm, st, X, x, x * 1.001)
        s = tracing.update_after_cloth(tm, s, X, X * 1.001, x)
        return sum(jnp.sum(leaf.astype(x.dtype)) for leaf in jax.tree_util.tree_leaves(s))

    for g in jax.jit(jax.grad(traced, argnums=(0, 1)))(x, X):
        np.testing.assert_array_equal(g, 0.0)
    cq = QUERY(tm, st, X.astype(jnp.float32), jnp.asarray(vel, jnp.float32), x.astype(jnp.float32))
    for fld in (cq.distance, cq.normal, cq.velocity, cq.point, cq.weights):
        assert fld.dtype == jnp.float32
    assert SPREAD(tm, cq.face, cq.weights, jnp.ones_like(cq.point)).dtype == jnp.float32
    cq64 = QUERY(tm, st, X, jnp.asarray(vel), x)
    np.testing.assert_allclose(cq.distance, cq64.distance, rtol=0, atol=1e-6)
