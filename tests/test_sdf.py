"""Tests of softmac_jax.sdf: analytic and mesh signed distances, poses, kinematics."""

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

from softmac_jax import sdf

# Central differences in float64 with step FD_STEP: truncation ~ h² |d'''| ≈ 1e-12 · 1e2
# and round-off ~ eps/h ≈ 1e-10, far below the tolerance.
FD_STEP = 1e-6
FD_RTOL = 1e-6
# Analytic shapes are exact closed forms: values agree to round-off.
EXACT_ATOL = 1e-12
# Normal vs normalised autodiff gradient of d, analytic shapes: round-off only.
NORMAL_GRAD_ATOL = 1e-9
# Float32 outputs: a few ulps of O(0.1 m) quantities.
F32_ATOL = 1e-6


def _rng(seed=0):
    return np.random.default_rng(seed)


def _random_state(dim, seed=0, scale=0.3):
    r = _rng(seed)
    if dim == 3:
        q = r.normal(size=4)
        q /= np.linalg.norm(q)
        return sdf.ColliderState.create(
            r.uniform(-scale, scale, 3), q, r.normal(size=3), r.normal(size=3)
        )
    return sdf.ColliderState.create(
        r.uniform(-scale, scale, 2), [r.uniform(-np.pi, np.pi)], r.normal(size=2),
        [r.normal()],
    )


GLASS_KW = dict(bottom_radius=0.05, top_radius=0.06, height=0.15, wall=0.5 / 64)

SHAPES = {
    "half_space3": sdf.half_space(3),
    "box3": sdf.box([0.1, 0.05, 0.15]),
    "sphere3": sdf.sphere(0.1),
    "capsule3": sdf.capsule(0.05, 0.1),
    "cylinder3": sdf.cylinder(0.08, 0.12),
    "cup3": sdf.open_cup(0.06, 0.15, 0.01),
    "lathe3": sdf.lathe(sdf.thin_glass_profile(**GLASS_KW)),
    "half_space2": sdf.half_space(2),
    "box2": sdf.box([0.1, 0.05]),
    "circle2": sdf.sphere(0.1, dim=2),
    "capsule2": sdf.capsule(0.05, 0.1, dim=2),
    "ring2": sdf.ring(0.25, 1.0 / 32),
    "cup2": sdf.open_cup(0.06, 0.15, 0.01, dim=2),
}


N_PTS = 64  # every batched evaluation uses this many points: one compile per shape


def _dn_impl(shape, state, x):
    """(N, 1 + dim): d and n side by side."""
    d, n = sdf.collider_sdf(shape, state, x)
    return jnp.concatenate([d[:, None], n], axis=-1)


_dn = jax.jit(_dn_impl)


@jax.jit
def _derivs(shape, state, x):
    """Autodiff derivatives of (d, n) w.r.t. the query point and the pose."""
    # One reverse-mode pass for point and pose (reverse mode is where a single-where
    # guard would leak NaN); jx[:, 0] is ∇d at each point.
    def f(p, pos, ori):
        return _dn_impl(shape, state.replace(position=pos, orientation=ori), p)

    jp, jpos, jori = jax.jacrev(f, argnums=(0, 1, 2))(x, state.position, state.orientation)
    idx = jnp.arange(x.shape[0])
    return dict(jx=jp[idx, :, idx, :], position=jpos, orientation=jori)


def _identity(dim):
    return sdf.ColliderState.create(jnp.zeros(dim))


def _eval(shape, x, state=None):
    """d (m,), n (m, dim) through the jitted evaluator, padding to N_PTS rows."""
    x = jnp.asarray(x, float)
    m = x.shape[0]
    assert m <= N_PTS
    xp = jnp.concatenate([x, jnp.broadcast_to(x[:1], (N_PTS - m, x.shape[1]))])
    out = _dn(shape, _identity(shape.dim) if state is None else state, xp)[:m]
    return out[:, 0], out[:, 1:]


def _eval_full(shape, x):
    """d, n for any number of body-frame points (one compile per shape and count)."""
    out = _dn(shape, _identity(shape.dim), jnp.asarray(x, float))
    return out[:, 0], out[:, 1:]


N_MESH = 1024  # points per mesh-vs-analytic comparison


def _sample_points(shape, n=N_PTS, seed=1):
    """Query points spread around the shape (inside, near and outside)."""
    r = _rng(seed)
    x = r.uniform(-0.3, 0.3, (n, shape.dim))
    if isinstance(shape, (sdf.OpenCup, sdf.Lathe)):
        x[:, 1] = r.uniform(-0.05, 0.2, n)
        x[:, 0] *= 0.3
        if shape.dim == 3:
            x[:, 2] *= 0.3
    return jnp.asarray(x)


# ---------------------------------------------------------------------------------------
# analytic values at known points
# ---------------------------------------------------------------------------------------

KNOWN = [
    # (shape key, body-frame point, expected d, expected normal)
    ("half_space3", [0.3, 0.2, -0.1], 0.2, [0, 1, 0]),
    ("half_space3", [0.3, -0.05, -0.1], -0.05, [0, 1, 0]),
    ("box3", [0.2, 0.0, 0.0], 0.1, [1, 0, 0]),
    ("box3", [0.0, -0.04, 0.0], -0.01, [0, -1, 0]),
    ("box3", [0.13, 0.09, 0.0], 0.05, [0.6, 0.8, 0]),  # edge region
    ("box3", [0.0, 0.0, 0.0], -0.05, [0, 1, 0]),  # centre: nearest face ±y
    ("sphere3", [0.0, 0.0, 0.3], 0.2, [0, 0, 1]),
    ("sphere3", [0.03, 0.04, 0.0], -0.05, [0.6, 0.8, 0]),
    ("capsule3", [0.0, 0.3, 0.0], 0.15, [0, 1, 0]),
    ("capsule3", [0.0, 0.05, 0.02], -0.03, [0, 0, 1]),
    ("capsule3", [0.03, -0.14, 0.0], 0.0, [0.6, -0.8, 0]),
    ("cylinder3", [0.0, 0.2, 0.0], 0.08, [0, 1, 0]),
    ("cylinder3", [0.06, 0.0, 0.08], 0.02, [0.6, 0, 0.8]),
    ("cylinder3", [0.11, 0.16, 0.0], 0.05, [0.6, 0.8, 0]),  # rim region
    ("cylinder3", [0.07, 0.0, 0.0], -0.01, [1, 0, 0]),
    # cup: r_in 0.06, r_out 0.07, bottom 0..0.01, rim at 0.15
    ("cup3", [0.0, 0.05, 0.0], 0.04, [0, 1, 0]),  # in the cavity, above the bottom
    ("cup3", [0.0, -0.02, 0.0], 0.02, [0, -1, 0]),  # below the bottom
    ("cup3", [0.0, 0.005, 0.0], -0.005, [0, -1, 0]),  # inside the bottom slab (tie: ±y)
    ("cup3", [0.0, 0.08, 0.05], 0.01, [0, 0, -1]),  # inside the cavity near the wall
    ("cup3", [0.0, 0.08, 0.0675], -0.0025, [0, 0, 1]),  # inside the wall, outer side
    ("cup3", [0.065, 0.2, 0.0], 0.05, [0, 1, 0]),  # above the rim
    ("cup3", [0.0, 0.1, 0.1], 0.03, [0, 0, 1]),  # outside the wall
    ("box2", [0.0, 0.2], 0.15, [0, 1]),
    ("box2", [-0.13, -0.09], 0.05, [-0.6, -0.8]),
    ("box2", [0.09, 0.0], -0.01, [1, 0]),
    ("circle2", [0.0, -0.3], 0.2, [0, -1]),
    ("capsule2", [0.08, 0.0], 0.03, [1, 0]),
    ("capsule2", [0.0, -0.2], 0.05, [0, -1]),
    ("half_space2", [1.0, 0.5], 0.5, [0, 1]),
    # ring: r_in 0.25, t 1/32
    ("ring2", [0.0, 0.1], 0.15, [0, -1]),  # inside the container: outward = towards centre
    ("ring2", [0.3, 0.4], 0.5 - 0.25 - 1 / 32, [0.6, 0.8]),  # outside the ring
    ("ring2", [0.26, 0.0], -0.01, [-1, 0]),  # in the wall, inner side
    ("ring2", [-0.28, 0.0], -(0.25 + 1 / 32 - 0.28), [-1, 0]),  # in the wall, outer side
    ("cup2", [0.0, 0.05], 0.04, [0, 1]),
    ("cup2", [-0.1, 0.1], 0.03, [-1, 0]),
    ("cup2", [-0.065, 0.16], 0.01, [0, 1]),
]


@pytest.mark.parametrize("key,x,d_exp,n_exp", KNOWN)
def test_known_values(key, x, d_exp, n_exp):
    shape = SHAPES[key]
    d, n = _eval(shape, [x])
    np.testing.assert_allclose(d[0], d_exp, rtol=0, atol=EXACT_ATOL)
    np.testing.assert_allclose(n[0], np.asarray(n_exp) / np.linalg.norm(n_exp),
                               rtol=0, atol=EXACT_ATOL)


def test_lathe_glass_values():
    """Thin-glass lathe: thickness of the wall and the bottom, distances outside."""
    prof = sdf.thin_glass_profile(**GLASS_KW)
    shape = SHAPES["lathe3"]
    wall = GLASS_KW["wall"]
    # Mid-wall point at mid height: depth = wall/2, normal ⊥ the tapered wall.
    y = 0.075
    slope = (0.06 - 0.05) / 0.15
    r_out = 0.05 + slope * y
    mid = r_out - 0.5 * wall * np.sqrt(1 + slope**2)
    d, n = _eval(shape, [[mid, y, 0.0], [0.0, -0.01, 0.0], [0.0, 0.5 / 64, 0.0]])
    np.testing.assert_allclose(d[0], -0.5 * wall, rtol=0, atol=EXACT_ATOL)
    np.testing.assert_allclose(d[1], 0.01, rtol=0, atol=EXACT_ATOL)
    np.testing.assert_allclose(d[2], -0.5 / 64, rtol=0, atol=EXACT_ATOL)  # bottom: 1/64 thick
    np.testing.assert_allclose(n[1], [0, -1, 0], rtol=0, atol=EXACT_ATOL)
    assert prof.shape == (6, 2)


# ---------------------------------------------------------------------------------------
# normals, pose invariance, gradients
# ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("key", sorted(SHAPES))
def test_normal_is_gradient(key):
    shape = SHAPES[key]
    x = _sample_points(shape)
    _, n = _eval(shape, x)
    g = _derivs(shape, _identity(shape.dim), x)["jx"][:, 0]
    np.testing.assert_allclose(np.linalg.norm(n, axis=-1), 1.0, rtol=0, atol=1e-12)
    np.testing.assert_allclose(n, g / np.linalg.norm(g, axis=-1, keepdims=True),
                               rtol=0, atol=NORMAL_GRAD_ATOL)


@pytest.mark.parametrize("key", sorted(SHAPES))
def test_pose_invariance(key):
    shape = SHAPES[key]
    dim = shape.dim
    x_local = _sample_points(shape)
    d0, n0 = _eval(shape, x_local)
    s1 = _random_state(dim, seed=3)
    x1 = sdf.to_world(s1, x_local)
    d1, n1 = _eval(shape, x1, s1)
    np.testing.assert_allclose(d1, d0, rtol=0, atol=1e-12)
    np.testing.assert_allclose(n1, sdf.to_world_dir(s1, n0), rtol=0, atol=1e-12)
    # Move body and points together by a second rigid motion: d unchanged, n rotated.
    s2 = _random_state(dim, seed=4)
    p2, r2 = s2.position, sdf.rotation_matrix(s2)
    if dim == 3:
        orient = sdf.quat_mul(s2.orientation, s1.orientation)
    else:
        orient = s2.orientation + s1.orientation
    s12 = s1.replace(position=p2 + r2 @ s1.position, orientation=orient)
    d2, n2 = _eval(shape, x1 @ r2.T + p2, s12)
    np.testing.assert_allclose(d2, d1, rtol=0, atol=1e-12)
    np.testing.assert_allclose(n2, n1 @ r2.T, rtol=0, atol=1e-12)


def _fd_jacobian(f, z, h=FD_STEP):
    """Central-difference Jacobian of f: (k,) → (n, …) w.r.t. z (k,); (n, …, k)."""
    cols = []
    for k in range(z.shape[0]):
        e = jnp.zeros_like(z).at[k].set(h)
        cols.append((f(z + e) - f(z - e)) / (2 * h))
    return jnp.stack(cols, axis=-1)


def _assert_rel(a, b, rtol=FD_RTOL):
    a, b = np.asarray(a), np.asarray(b)
    err = np.abs(a - b).max()
    scale = max(np.abs(b).max(), 1.0)
    assert err <= rtol * scale, f"max error {err:.3e} (scale {scale:.3e})"


def _check_gradients(shape, state, x):
    """d and n: gradients w.r.t. query point and pose vs central differences."""
    ad = _derivs(shape, state, x)
    fdx = jnp.stack(
        [(_dn(shape, state, x + FD_STEP * e) - _dn(shape, state, x - FD_STEP * e))
         / (2 * FD_STEP) for e in jnp.eye(shape.dim)], axis=-1)
    _assert_rel(ad["jx"], fdx)
    for name in ("position", "orientation"):
        f = lambda z, name=name: _dn(shape, state.replace(**{name: z}), x)  # noqa
        _assert_rel(ad[name], _fd_jacobian(f, getattr(state, name)))


@pytest.mark.parametrize("key", sorted(SHAPES))
def test_gradients_vs_finite_differences(key):
    shape = SHAPES[key]
    state = _random_state(shape.dim, seed=5)
    x = sdf.to_world(state, _sample_points(shape, seed=6))
    _check_gradients(shape, state, x)


def test_size_parameter_gradients():
    """Sizes are dynamic leaves: d/d(radius), d/d(thickness) match differences."""
    x = jnp.asarray([[0.27, 0.05], [0.1, -0.2], [0.0, 0.3]])
    st = sdf.ColliderState.create(jnp.zeros(2))

    def f(z):
        return sdf.collider_sdf(sdf.ring(z[0], z[1]), st, x)[0]

    z0 = jnp.asarray([0.25, 1 / 32])
    _assert_value_jacobian(f, z0)

    def g(z):
        return sdf.collider_sdf(sdf.open_cup(z[0], z[1], z[2]), st3, x3)[0]

    st3 = sdf.ColliderState.create(jnp.zeros(3))
    x3 = _sample_points(SHAPES["cup3"])
    z0 = jnp.asarray([0.06, 0.15, 0.01])
    _assert_value_jacobian(g, z0)


def _assert_value_jacobian(f, z0):
    """jacrev(f) vs central differences of f, both from one compiled program."""
    both = jax.jit(lambda z: (f(z), jax.jacrev(f)(z)))
    _assert_rel(both(z0)[1], _fd_jacobian(lambda z: both(z)[0], z0))


DEGENERATE = [
    ("sphere3", [0.0, 0.0, 0.0]),
    ("circle2", [0.0, 0.0]),
    ("box3", [0.0, 0.0, 0.0]),
    ("box3", [0.1, 0.05, 0.0]),  # on an edge
    ("box3", [0.1, 0.05, 0.15]),  # on a corner
    ("box2", [0.1, 0.05]),
    ("capsule3", [0.0, 0.05, 0.0]),  # on the axis
    ("capsule2", [0.0, 0.0]),
    ("cylinder3", [0.0, 0.0, 0.0]),  # on the axis
    ("cylinder3", [0.08, 0.12, 0.0]),  # on the rim edge
    ("ring2", [0.0, 0.0]),  # centre
    ("ring2", [0.25 + 1 / 64, 0.0]),  # medial circle of the wall
    ("cup3", [0.0, 0.1, 0.0]),  # axis, in the cavity
    ("cup3", [0.0, 0.0, 0.0]),  # axis, on the bottom face
    ("cup3", [0.07, 0.15, 0.0]),  # outer rim corner
    ("cup2", [0.06, 0.01]),  # inner corner
    ("lathe3", [0.0, 0.0, 0.0]),
    ("half_space3", [0.0, 0.0, 0.0]),
]


@pytest.mark.parametrize("key,x", DEGENERATE)
def test_nan_free_gradients_at_degenerate_points(key, x):
    shape = SHAPES[key]
    state = _identity(shape.dim)
    xs = jnp.broadcast_to(jnp.asarray(x, float), (N_PTS, shape.dim))
    d, n = _eval(shape, xs)
    ad = _derivs(shape, state, xs)
    for leaf in jax.tree.leaves((d, n, ad)):
        assert np.all(np.isfinite(leaf))
    np.testing.assert_allclose(np.linalg.norm(n, axis=-1), 1.0, rtol=0, atol=1e-12)


def test_float32_in_float32_out():
    for key in ("cup3", "ring2"):
        shape = SHAPES[key]
        st = _random_state(shape.dim, seed=7)
        st = jax.tree.map(lambda a: a.astype(jnp.float32), st)
        x32 = sdf.to_world(st, _sample_points(shape).astype(jnp.float32))
        dn32 = _dn(shape, st, x32)
        assert dn32.dtype == jnp.float32
        dn64 = _dn(shape, jax.tree.map(lambda a: a.astype(jnp.float64), st),
                   x32.astype(jnp.float64))
        np.testing.assert_allclose(dn32[:, 0], dn64[:, 0], rtol=0, atol=F32_ATOL)
        g = _grad_d(shape, st, x32)
        for leaf in jax.tree.leaves(g):
            assert leaf.dtype == jnp.float32 and np.all(np.isfinite(leaf))


@jax.jit
def _grad_d(shape, state, x):
    return jax.grad(lambda s, p: jnp.sum(sdf.collider_sdf(shape, s, p)[0]),
                    argnums=(0, 1))(state, x)


# ---------------------------------------------------------------------------------------
# kinematics
# ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("dim", [2, 3])
def test_point_velocity_matches_advance(dim):
    """v + ω × r equals the time derivative of a body-fixed point under advance."""
    st = _random_state(dim, seed=8)
    x_local = jnp.asarray(_rng(9).uniform(-0.5, 0.5, (20, dim)))
    x0 = sdf.to_world(st, x_local)
    h = 1e-5
    adv = jax.jit(sdf.advance)
    xp = sdf.to_world(adv(st, h), x_local)
    xm = sdf.to_world(adv(st, -h), x_local)
    # Central difference of the exact constant-(v, ω) motion: error O(h² |ω|² |r|).
    np.testing.assert_allclose((xp - xm) / (2 * h), sdf.point_velocity(st, x0),
                               rtol=0, atol=1e-8)


def test_advance_quaternion_and_zero_rotation():
    st = _random_state(3, seed=10)
    s1 = sdf.advance(st, 0.3)
    np.testing.assert_allclose(np.linalg.norm(s1.orientation), 1.0, rtol=0, atol=1e-14)
    # Rotation by ω dt about a world axis composes on the left.
    w = np.asarray(st.angular_velocity)
    th = np.linalg.norm(w) * 0.3
    k = w / np.linalg.norm(w)
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    rod = np.eye(3) + np.sin(th) * kx + (1 - np.cos(th)) * kx @ kx
    np.testing.assert_allclose(sdf.rotation_matrix(s1), rod @ sdf.rotation_matrix(st),
                               rtol=0, atol=1e-12)
    # ω = 0: identity, and finite (correct) derivatives through quat_exp at 0.
    s0 = st.replace(angular_velocity=jnp.zeros(3))
    np.testing.assert_allclose(sdf.advance(s0, 0.1).orientation, st.orientation,
                               rtol=0, atol=1e-15)
    jac = jax.jit(jax.jacfwd(lambda w: sdf.advance(st.replace(angular_velocity=w), 0.1)
                             .orientation))(jnp.zeros(3))
    q = st.orientation
    # d/dω (exp(ω dt/2 as pure quaternion) ⊗ q) at 0 = (dt/2) [0; e_i] ⊗ q.
    expected = jnp.stack([0.05 * sdf.quat_mul(jnp.concatenate([jnp.zeros(1), e]), q)
                          for e in jnp.eye(3)], axis=-1)
    np.testing.assert_allclose(jac, expected, rtol=0, atol=1e-12)


# ---------------------------------------------------------------------------------------
# mesh SDFs
# ---------------------------------------------------------------------------------------

MESH_DX = 0.01  # coarse test grids keep the host build to a few seconds


@pytest.fixture(scope="module")
def ico_sdf(tmp_path_factory):
    mesh = trimesh.creation.icosphere(subdivisions=2, radius=0.1)  # facets ≤ 1.2e-3 in
    return sdf.mesh_sdf(mesh, dx=MESH_DX, cache_dir=tmp_path_factory.mktemp("c1"))


@pytest.fixture(scope="module")
def box_mesh():
    return trimesh.creation.box(extents=[0.2, 0.1, 0.3])


@pytest.fixture(scope="module")
def box_sdf(box_mesh, tmp_path_factory):
    return sdf.mesh_sdf(box_mesh, dx=MESH_DX, cache_dir=tmp_path_factory.mktemp("c2"))


def _in_grid(grid, x):
    d, _ = _eval_full(grid, x)
    return np.asarray(d) < sdf.NO_CONTACT_DISTANCE / 2


def test_mesh_sdf_sphere_within_one_cell(ico_sdf):
    x = jnp.asarray(_rng(11).uniform(-0.12, 0.12, (N_MESH, 3)))
    assert _in_grid(ico_sdf, x).all()
    d_m, n_m = _eval_full(ico_sdf, x)
    d_a, n_a = _eval_full(SHAPES["sphere3"], x)
    assert np.abs(d_m - d_a).max() < MESH_DX
    # Normals away from the centre (where the direction is undefined).
    far = np.linalg.norm(x, axis=-1) > 0.03
    cos = np.sum(np.asarray(n_m) * np.asarray(n_a), axis=-1)[far]
    assert cos.min() > 0.95
    # Inside/outside agree wherever the facets are not in between (sagitta < 2e-3 m).
    clear = np.abs(np.asarray(d_a)) > 2e-3
    assert np.all(np.sign(d_m)[clear] == np.sign(d_a)[clear])


def test_mesh_sdf_box_within_one_cell(box_sdf):
    x = jnp.asarray(_rng(12).uniform(-1, 1, (N_MESH, 3)) * np.array([0.13, 0.08, 0.18]))
    assert _in_grid(box_sdf, x).all()
    d_m, n_m = _eval_full(box_sdf, x)
    d_a, n_a = _eval_full(SHAPES["box3"], x)
    assert np.abs(d_m - d_a).max() < MESH_DX
    # Normals agree one cell away from the box's edges and medial planes.
    xa = np.abs(np.asarray(x))
    h = np.array([0.1, 0.05, 0.15])
    q = xa - h
    outside_face = (np.sum(q > -MESH_DX, axis=-1) == 1) & (np.max(q, -1) > MESH_DX)
    cos = np.sum(np.asarray(n_m) * np.asarray(n_a), axis=-1)[outside_face]
    assert outside_face.sum() > 100 and cos.min() > 1 - 1e-9


def test_mesh_sdf_outside_box_is_no_contact(box_sdf):
    st = _random_state(3, seed=13)
    x = sdf.to_world(st, jnp.asarray([[1.0, 0.0, 0.0], [0.0, -0.5, 0.2]]))
    d, n = _eval(box_sdf, x, st)
    np.testing.assert_array_equal(d, sdf.NO_CONTACT_DISTANCE)
    np.testing.assert_allclose(n, sdf.to_world_dir(st, jnp.asarray([[0.0, 1, 0]] * 2)),
                               rtol=0, atol=1e-12)
    # No gradient of d at all, and n (= R e_y) depends on the orientation only.
    xs = jnp.broadcast_to(x[:1], (N_PTS, 3))
    ad = _derivs(box_sdf, st, xs)
    for k in ("jx", "position"):
        np.testing.assert_array_equal(ad[k], 0.0)
    np.testing.assert_array_equal(ad["orientation"][:, 0], 0.0)
    # The sampled box reaches at least `margin` ≥ 0.01 m beyond the mesh: d ≥ d̂ there.
    lower = np.asarray(box_sdf.lower)
    assert np.all(lower <= np.array([-0.1, -0.05, -0.15]) - 0.01 + 1e-12)
    assert float(jnp.min(box_sdf.dist[0])) >= 0.01 - 1e-12


def test_mesh_sdf_gradients(box_sdf):
    state = _random_state(3, seed=14)
    x_local = _sample_points(SHAPES["box3"], seed=15) * 0.5
    _check_gradients(box_sdf, state, sdf.to_world(state, x_local))


def test_closest_point_backends_agree():
    """The JAX brute-force closest points equal trimesh's (which has ~1e-6 slack)."""
    mesh = sdf.thin_glass_mesh(sections=16, **GLASS_KW)
    pts = _rng(17).uniform(-0.08, 0.17, (500, 3))
    c_t, d_t, _ = sdf._closest_points(mesh, pts, method="trimesh")
    c_j, d_j, tri = sdf._closest_points(mesh, pts, method="jax")
    np.testing.assert_allclose(d_j, d_t, rtol=0, atol=2e-6)
    assert np.all(d_j <= d_t + 1e-12)  # never farther than trimesh's answer
    np.testing.assert_allclose(np.linalg.norm(c_j - pts, axis=1), d_j, rtol=0, atol=1e-12)


def test_mesh_sdf_cache_round_trip(box_mesh, tmp_path, monkeypatch):
    first = sdf.mesh_sdf(box_mesh, dx=0.02, cache_dir=tmp_path)
    files = list(tmp_path.glob("*.npz"))
    assert len(files) == 1
    v, f = np.asarray(box_mesh.vertices), np.asarray(box_mesh.faces)
    assert files[0].name == sdf.cache_key(v, f, 0.02, 0.06, "gradient") + ".npz"
    with np.load(files[0], allow_pickle=False) as z:  # plain arrays, no pickle
        assert sorted(z.files) == ["dist", "dx", "lower", "normal"]
        assert all(z[k].dtype != object for k in z.files)

    def fail(*a, **k):
        raise AssertionError("the second build must load the cache")

    monkeypatch.setattr(sdf, "compute_sdf_grid", fail)
    second = sdf.mesh_sdf(box_mesh, dx=0.02, cache_dir=tmp_path)
    for a, b in zip(jax.tree.leaves(first), jax.tree.leaves(second)):
        np.testing.assert_array_equal(a, b)
    # A different resolution is a different key (and would recompute).
    with pytest.raises(AssertionError, match="must load"):
        sdf.mesh_sdf(box_mesh, dx=0.025, cache_dir=tmp_path)
    # The environment variable redirects the default cache directory.
    monkeypatch.setenv("SOFTMAC_JAX_SDF_CACHE", str(tmp_path))
    assert sdf.default_cache_dir() == tmp_path
    third = sdf.mesh_sdf(box_mesh, dx=0.02)
    np.testing.assert_array_equal(third.dist, first.dist)


def test_mesh_from_stl_file(box_mesh, box_sdf, tmp_path):
    path = os.path.join(tmp_path, "box.stl")
    box_mesh.export(path)
    grid = sdf.mesh_sdf_from_file(path, dx=MESH_DX, use_cache=False)
    # STL stores float32 vertices: equal up to that rounding.
    np.testing.assert_allclose(grid.dist, box_sdf.dist, rtol=0, atol=1e-6)


def test_default_grid_spacing():
    dx, margin = sdf.default_grid_spacing(np.array([[0, 0, 0], [0.4, 0.1, 0.2]]))
    assert dx == pytest.approx(0.005) and margin == pytest.approx(0.015)
    dx, margin = sdf.default_grid_spacing(np.array([[0, 0, 0], [2.0, 0.1, 0.2]]))
    assert dx == pytest.approx(0.01) and margin == pytest.approx(0.03)


def test_thin_glass_mesh_and_sdf(tmp_path):
    mesh = sdf.thin_glass_mesh(sections=32, **GLASS_KW)
    assert mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0
    np.testing.assert_allclose(mesh.bounds, [[-0.06, 0, -0.06], [0.06, 0.15, 0.06]],
                               rtol=0, atol=1e-12)
    dx = 0.006
    grid = sdf.mesh_sdf(mesh, dx=dx, cache_dir=tmp_path)
    x = jnp.asarray(_rng(16).uniform(-1, 1, (N_MESH, 3)) * np.array([0.07, 0.09, 0.07])
                    + np.array([0, 0.075, 0]))
    d_m, _ = _eval_full(grid, x)
    d_a, _ = _eval_full(SHAPES["lathe3"], x)
    assert _in_grid(grid, x).all()
    assert np.abs(d_m - d_a).max() < dx
    # The thin wall is resolved: a mid-wall point is inside, the cavity outside.
    d, _ = _eval(grid, [[0.0, 0.075, 0.0511], [0.0, 0.075, 0.0]])
    assert d[0] < 0 < d[1]


# ---------------------------------------------------------------------------------------
# container, entry point and input validation
# ---------------------------------------------------------------------------------------


def test_collider_container_is_a_differentiable_pytree():
    cols = (
        sdf.Collider.create(sdf.ring(0.25, 1 / 32), friction=0.1),
        sdf.Collider.create(sdf.half_space(2), friction=0.5, d_hat=1e-3, softness=100.0),
    )
    assert float(cols[0].d_hat) == sdf.DEFAULT_D_HAT
    assert float(cols[0].softness) == sdf.DEFAULT_SOFTNESS
    states = tuple(sdf.ColliderState.create(jnp.asarray([0.5, 0.5])) for _ in cols)
    x = jnp.asarray([[0.5, 0.2], [0.74, 0.5]])

    @jax.jit
    def total(cols, states, x):
        out = 0.0
        for c, s in zip(cols, states):
            d, _ = sdf.collider_sdf(c, s, x)
            out = out + c.friction * jnp.sum(jnp.exp(-c.softness * (d - c.d_hat)))
        return out

    g = jax.grad(total)(cols, states, x)
    assert float(g[0].friction) != 0.0 and float(g[1].softness) != 0.0
    assert float(g[0].shape.thickness) != 0.0
    leaves = jax.tree.leaves(cols)
    assert len(leaves) == 2 + 3 + 3  # ring sizes, then μ, d̂, β per collider


def test_input_validation():
    with pytest.raises(ValueError, match="radius"):
        sdf.sphere(-1.0)
    with pytest.raises(ValueError, match="half_extents"):
        sdf.box([0.1, 0.2, 0.3, 0.4])
    with pytest.raises(ValueError, match="dim"):
        sdf.half_space(4)
    with pytest.raises(ValueError, match="orientation"):
        sdf.ColliderState.create(jnp.zeros(3), orientation=jnp.zeros(1))
    with pytest.raises(ValueError, match="friction"):
        sdf.Collider.create(sdf.sphere(0.1), friction=-0.1)
    with pytest.raises(ValueError, match="2D"):
        sdf.collider_sdf(sdf.sphere(0.1), sdf.ColliderState.create(jnp.zeros(2)),
                         jnp.zeros((1, 2)))
    with pytest.raises(ValueError, match="wall"):
        sdf.thin_glass_profile(wall=0.2)


# ---------------------------------------------------------------------------------------
# ellipsoid: closed-form approximation with exact sign, its error bounds
# ---------------------------------------------------------------------------------------

ELLIPSOID_RADII = (0.1, 0.04, 0.07)  # r_max / r_min = 2.5


def _ellipsoid_exact(r, x):
    """Exact signed distance to the ellipsoid Σ x_i²/r_i² = 1 (numpy, float64).

    The closest point is y_i = r_i² x_i / (r_i² + t) with the root t of
    Σ (r_i x_i / (r_i² + t))² = 1: t > 0 outside, −r_min² < t < 0 inside (the root
    nearest 0 on that side, which is the closest point for the points used here);
    found by bisection to round-off.
    """
    r = np.asarray(r, np.float64)
    out = []
    for p in np.asarray(x, np.float64):
        f = lambda t: np.sum((r * p / (r * r + t)) ** 2) - 1.0  # noqa: E731
        k0 = np.linalg.norm(p / r)
        lo, hi = (0.0, 1.0) if k0 > 1 else (-np.min(r * r) * (1 - 1e-15), 0.0)
        while k0 > 1 and f(hi) > 0:
            hi *= 2.0
        for _ in range(200):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if f(mid) > 0 else (lo, mid)
        y = r * r * p / (r * r + 0.5 * (lo + hi))
        out.append(np.sign(k0 - 1.0) * np.linalg.norm(p - y))
    return np.array(out)


def _ellipsoid_probe_points(r, n, depth_frac, seed):
    """Points at signed offsets s ∈ ±depth_frac·r_min along the outward surface normal."""
    rng = _rng(seed)
    u = rng.normal(size=(n, 3))
    y = u / np.linalg.norm(u / r, axis=1, keepdims=True)  # on the surface
    nrm = y / r**2
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    s = rng.uniform(-1.0, 1.0, (n, 1)) * depth_frac * np.min(r)
    return y, nrm, y + s * nrm


def test_ellipsoid_sign_and_surface_are_exact():
    r = np.asarray(ELLIPSOID_RADII)
    shape = sdf.ellipsoid(r)
    y, nrm, _ = _ellipsoid_probe_points(r, N_PTS, 0.0, seed=21)
    d, n = _eval(shape, y)
    np.testing.assert_allclose(d, 0.0, rtol=0, atol=EXACT_ATOL)  # on the surface: zero
    np.testing.assert_allclose(n, nrm, rtol=0, atol=EXACT_ATOL)  # the exact outward normal
    grad = jax.vmap(jax.grad(lambda p: sdf.local_sdf(shape, p)[0]))(jnp.asarray(y))
    np.testing.assert_allclose(grad, nrm, rtol=0, atol=NORMAL_GRAD_ATOL)  # ∇d = n on the surface
    for scale, sign in ((0.5, -1), (0.999, -1), (1.001, 1), (3.0, 1)):
        d, _ = _eval(shape, y * scale)
        assert np.all(np.sign(d) == sign), scale


def test_ellipsoid_error_bounds_vs_exact_distance():
    """Documented bounds: r_min/r_max ≤ d/d* ≤ r_max/r_min everywhere, and
    |d − d*| ≤ d*² r_max / (2 r_min²) for |d*| ≤ r_min/10."""
    r = np.asarray(ELLIPSOID_RADII)
    shape = sdf.ellipsoid(r)
    ratio_lo, ratio_hi = r.min() / r.max(), r.max() / r.min()
    for depth_frac, seed in ((0.9, 22), (0.1, 23), (0.01, 24)):  # deep inside/far out, near
        _, _, x = _ellipsoid_probe_points(r, N_PTS, depth_frac, seed)
        exact = _ellipsoid_exact(r, x)
        d, _ = _eval(shape, x)
        d = np.asarray(d)
        assert np.all(np.sign(d) == np.sign(exact))
        ratio = d / exact
        assert np.all((ratio >= ratio_lo) & (ratio <= ratio_hi)), (ratio.min(), ratio.max())
        if depth_frac <= 0.1:
            assert np.all(np.abs(d - exact) <= exact**2 * r.max() / (2 * r.min() ** 2) + 1e-15)
    far = jnp.asarray(_rng(25).normal(size=(N_PTS, 3)))  # up to ~10 r_max away
    ratio = np.asarray(_eval(shape, far)[0]) / _ellipsoid_exact(r, far)
    assert np.all((ratio >= ratio_lo) & (ratio <= ratio_hi))
    sph = sdf.ellipsoid([0.1, 0.1, 0.1])  # a sphere: exact
    np.testing.assert_allclose(_eval(sph, far)[0], _eval(sdf.sphere(0.1), far)[0], rtol=0, atol=EXACT_ATOL)


def test_ellipsoid_gradients_and_centre():
    """Gradients w.r.t. point, pose and radii match central differences; the centre
    gives −r_min and NaN-free gradients; 2D ellipses work the same way."""
    for radii in (ELLIPSOID_RADII, (0.1, 0.05)):
        shape = sdf.ellipsoid(radii)
        state = _random_state(shape.dim, seed=26)
        x = sdf.to_world(state, _sample_points(shape, seed=27))
        _check_gradients(shape, state, x)
        centre = jnp.zeros((N_PTS, shape.dim))
        d, n = _eval(shape, centre)
        np.testing.assert_allclose(d, -min(radii), rtol=0, atol=EXACT_ATOL)
        for leaf in jax.tree.leaves((d, n, _derivs(shape, _identity(shape.dim), centre))):
            assert np.all(np.isfinite(leaf))
    x3 = _sample_points(sdf.ellipsoid(ELLIPSOID_RADII), seed=28)
    st3 = sdf.ColliderState.create(jnp.zeros(3))
    _assert_value_jacobian(lambda z: sdf.collider_sdf(sdf.ellipsoid(z), st3, x3)[0], jnp.asarray(ELLIPSOID_RADII))


def test_ellipsoid_validation():
    with pytest.raises(ValueError, match="radii"):
        sdf.ellipsoid([0.1, 0.0, 0.1])
    with pytest.raises(ValueError, match="len\\(radii\\)"):
        sdf.ellipsoid([0.1, 0.1, 0.1, 0.1])
    assert sdf.ellipsoid([1, 2, 3]).radii.dtype == jnp.zeros(()).dtype  # JAX's default float


def test_rotated_box_position_gradient_under_jit_matches_fd():
    """The box's inside distance max(q) once lost its reverse mode under jit on XLA:CPU
    (a rotated box's position gradient came out wrong); jitted gradient vs central FD."""
    shape = sdf.box(jnp.array([0.1, 0.05, 0.08]))
    x = jnp.asarray(np.random.default_rng(0).uniform(-0.06, 0.06, (200, 3)))
    w = jnp.arange(200.0)

    def f(p, q):
        d, _ = sdf.collider_sdf(shape, sdf.ColliderState.create(p, q), x)
        return jnp.sum(w * d**2)

    p0, q0 = jnp.array([0.01, 0.02, -0.01]), jnp.array([0.9, 0.2, 0.3, 0.1])
    g = jax.jit(jax.grad(f))(p0, q0)
    h = 1e-6
    fd = np.array([(f(p0 + h * e, q0) - f(p0 - h * e, q0)) / (2 * h) for e in np.eye(3)])
    np.testing.assert_allclose(np.asarray(g), fd, rtol=1e-7, atol=0)
