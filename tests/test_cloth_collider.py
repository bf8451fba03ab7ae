"""Tests of softmac_jax.cloth_collider: the traced cloth as a collider of every
contact model.  Tiny 3D scenes in float64 (conftest enables x64)."""
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from softmac_jax import cloth, cloth_collider as cc, contact, mesh, mpm, tracing

MODELS = ("grid", "particle", "forecast")
# Momentum in float64: sums of ~1e2 terms of O(1e-3) kg m/s.
MOMENTUM_ATOL = 1e-13
FD_STEP = 1e-6
GRAD_RTOL = 1e-5
N_GRID = 12
DT = 2e-4
CLOTH_Y = 0.4
D_HAT = 0.03
R_SEARCH = 0.05


def _sheet(n=6, y=CLOTH_Y):
    m = mesh.grid(n, n, size=(0.5, 0.5), plane="xz")
    return mesh.ClothMesh(np.asarray(m.vertices) + np.array([0.25, y, 0.25]), np.asarray(m.faces))


@functools.lru_cache(maxsize=None)
def _scene(gravity=(0.0, 0.0, 0.0)):
    """A block whose lowest particle layer lies inside the contact band above the cloth."""
    x, vol = mpm.sample_box((0.38, CLOTH_Y + 0.001, 0.38), (0.62, CLOTH_Y + 0.1, 0.62), 1.0 / N_GRID, 2)
    model = mpm.make_model(dim=3, n_grid=N_GRID, dt=DT, materials=[dict(kind="elastic", E=2e3, nu=0.3, rho=1e3)],
                           particle_x=x, particle_vol=vol, gravity=gravity)
    sheet = _sheet()
    tm = tracing.build(sheet, len(x), search_radius=R_SEARCH)
    rng = np.random.default_rng(0)
    v = rng.normal(scale=0.2, size=x.shape) + np.array([0.1, -0.8, 0.05])
    cx = jnp.asarray(sheet.vertices) + 0.004 * jnp.asarray(rng.normal(size=sheet.vertices.shape))
    cv = jnp.asarray(rng.normal(scale=0.3, size=sheet.vertices.shape))
    return model, tm, jnp.asarray(x), jnp.asarray(v), cx, cv


def _collider(kind, tm, model, friction=0.3, sticky=False):
    return cc.create(tm, model, friction=friction, d_hat=D_HAT, softness=30.0, sticky=sticky)


def _config(kind):
    return contact.ContactConfig.create(kind, band_capacity=0, stiffness=3e4)


_step = jax.jit(contact.step, static_argnums=())


def _angmom_particles(model, s, c):
    return mpm.angular_momentum(model, s, c)


@pytest.mark.parametrize("kind", MODELS)
def test_vertex_forces_sum_to_particle_impulse(kind):
    model, tm, x, v, cx, cv = _scene()
    col = _collider(kind, tm, model)
    s = mpm.init_state(model, x, v)
    cs = cc.init_state(col, cx, cv, x, v)
    s1, (f,) = _step(model, s, (col,), (cs,), _config(kind))
    assert f.shape == (tm.n_vertices, 3)
    dp = mpm.momentum(model, s1) - mpm.momentum(model, s)
    J = jnp.sum(f, 0) * DT
    assert float(jnp.linalg.norm(J)) > 1e-5  # there is contact
    np.testing.assert_allclose(np.asarray(dp), -np.asarray(J), rtol=0, atol=MOMENTUM_ATOL)


@pytest.mark.parametrize("kind", MODELS)
def test_vertex_torque_equals_particle_angular_impulse(kind):
    """Frictionless: every contact force is along x - q, so its torque is the same at
    the particle (or node) and at the foot point the vertices receive it through."""
    model, tm, x, v, cx, cv = _scene()
    col = _collider(kind, tm, model, friction=0.0)
    s = mpm.init_state(model, x, v)
    cs = cc.init_state(col, cx, cv, x, v)
    s1, (f,) = _step(model, s, (col,), (cs,), _config(kind))
    c = jnp.array([0.5, 0.3, 0.45])
    dL = _angmom_particles(model, s1, c) - _angmom_particles(model, s, c)
    tau = jnp.sum(jnp.cross(cx - c, f), 0) * DT
    assert float(jnp.linalg.norm(tau)) > 1e-7
    np.testing.assert_allclose(np.asarray(dL), -np.asarray(tau), rtol=0, atol=MOMENTUM_ATOL)


def test_spread_weights_equal_interpolation_weights():
    """<spread(f), v_vertices> = sum_p f_p . v_c,p (the reaction is the adjoint of the
    contact-velocity interpolation; a permutation of the weights fails it)."""
    model, tm, x, v, cx, cv = _scene()
    col = _collider("particle", tm, model)
    cs = cc.init_state(col, cx, cv, x, v)
    q = col.contact_query(cs, x)
    f = jnp.asarray(np.random.default_rng(3).normal(size=x.shape))
    F = col.contact_reaction(cs, q, f)
    valid = q.extra[0] >= 0
    assert int(valid.sum()) > 10
    np.testing.assert_allclose(float(jnp.sum(F * cv)), float(jnp.sum(jnp.where(valid[:, None], f * q.velocity, 0))),
                               rtol=1e-13)
    np.testing.assert_allclose(np.asarray(F.sum(0)), np.asarray(jnp.where(valid[:, None], f, 0).sum(0)), rtol=0, atol=1e-13)


@pytest.mark.parametrize("kind", ["particle", "forecast"])
def test_momentum_of_particles_and_cloth_balanced(kind):
    """K substeps, the averaged vertex forces as cloth.step's f_ext, then one cloth
    step: particles + cloth gain exactly the gravity impulse (free cloth, no damping)."""
    g = (0.0, -9.8, 0.0)
    model, tm, x, v, cx, cv = _scene(g)
    K = 4
    cm = cloth.make_model(_sheet(), k_stretch=50.0, k_bend=1e-4, density=0.2, dt=K * DT, gravity=g,
                          solver=cloth.SolverConfig(tol=1e-10, n_newton=8, n_cg=200, cg_rtol=1e-12))
    col = _collider(kind, tm, model)
    s = mpm.init_state(model, x, v)
    cst = cloth.init_state(cm, cx, cv)
    cs = cc.init_state(col, cst.x, cst.v, s.x, s.v)
    p0 = mpm.momentum(model, s) + jnp.sum(cm.mass[:, None] * cst.v, 0)
    fsum = jnp.zeros_like(cx)
    for _ in range(K):
        s_new, (f,) = _step(model, s, (col,), (cs,), _config(kind))
        cs = cc.substep_update(col, cs, s.x, s_new.x, s_new.v)
        fsum, s = fsum + f, s_new
    assert float(jnp.abs(fsum).max()) > 0
    cst = jax.jit(cloth.step)(cm, cst, None, fsum / K)
    cs = cc.after_cloth_step(col, cs, cst.x, cst.v, s.x)
    p1 = mpm.momentum(model, s) + jnp.sum(cm.mass[:, None] * cst.v, 0)
    M = jnp.sum(mpm.particle_mass(model)) + jnp.sum(cm.mass)
    np.testing.assert_allclose(np.asarray(p1 - p0), np.asarray(M * jnp.asarray(g) * K * DT), rtol=0, atol=1e-10)


def _loss(kind, theta_x, theta_v, theta_p, du):
    """Linear functional after two contact substeps of the particles and the vertex forces."""
    model, tm, x, v, cx, cv = _scene()
    col = _collider(kind, tm, model)
    cxx, cvv, vp = cx + theta_x * du[0], cv + theta_v * du[1], v + theta_p * du[2]
    cs = cc.init_state(col, jax.lax.stop_gradient(cx), cvv, x, vp)
    cs = cs.replace(x=cxx)  # tracing on the unperturbed mesh (discrete), geometry on cxx
    s = mpm.init_state(model, x, vp)
    out = 0.0
    for _ in range(2):
        s_new, (f,) = contact.step(model, s, (col,), (cs,), _config(kind))
        cs = cc.substep_update(col, cs, s.x, s_new.x, s_new.v)
        out = out + jnp.sum(f * du[3]) * 1e-3
        s = s_new
    return out + jnp.sum(s.v * du[4]) + jnp.sum(s.x * du[5]) * 10.0


@pytest.mark.parametrize("kind", MODELS)
def test_gradients_vs_central_differences(kind):
    model, tm, x, v, cx, cv = _scene()
    rng = np.random.default_rng(7)
    shapes = [cx.shape, cv.shape, v.shape, cx.shape, v.shape, v.shape]
    du = tuple(jnp.asarray(rng.normal(size=sh)) for sh in shapes)
    du = (du[0] * 1e-3,) + du[1:]  # mesh perturbation direction small next to the faces
    # one compilation: the FD values are the loss output of the same value-and-gradient program
    vg = jax.jit(jax.value_and_grad(lambda t: _loss(kind, t[0], t[1], t[2], du)))
    _, g = vg(jnp.zeros(3))
    for i in range(3):
        e = np.zeros(3)
        e[i] = FD_STEP
        fd = (vg(jnp.asarray(e))[0] - vg(jnp.asarray(-e))[0]) / (2 * FD_STEP)
        np.testing.assert_allclose(float(g[i]), float(fd), rtol=GRAD_RTOL, atol=1e-9 * (1 + abs(float(fd))))
        assert abs(float(g[i])) > 1e-6


@pytest.mark.parametrize("kind", ["particle", "forecast"])
def test_block_dropped_on_pinned_cloth_does_not_pass_through(kind):
    """A falling block on a cloth patch pinned at its four corners: no particle ever
    on its wrong side, and none below the cloth's lowest vertex."""
    g = (0.0, -9.8, 0.0)
    x, vol = mpm.sample_box((0.4, CLOTH_Y + 0.03, 0.4), (0.6, CLOTH_Y + 0.13, 0.6), 1.0 / N_GRID, 2)
    model = mpm.make_model(dim=3, n_grid=N_GRID, dt=DT, materials=[dict(kind="elastic", E=5e3, nu=0.3, rho=200.0)],
                           particle_x=x, particle_vol=vol, gravity=g)
    n = 6
    sheet = _sheet(n)
    tm = tracing.build(sheet, len(x), search_radius=R_SEARCH)
    K = 10
    cm = cloth.make_model(sheet, k_stretch=2e3, k_bend=1e-3, density=0.3, dt=K * DT, gravity=g, damping=1.0,
                          fixed=(0, n - 1, n * (n - 1), n * n - 1))
    col = cc.create(tm, model, friction=0.3, d_hat=0.01, softness=100.0)
    cfg = contact.ContactConfig.create(kind, band_capacity=0, stiffness=2e5)
    s = mpm.init_state(model, jnp.asarray(x), jnp.tile(jnp.array([0.0, -1.0, 0.0]), (len(x), 1)))
    cst = cloth.init_state(cm)
    cs = cc.init_state(col, cst.x, cst.v, s.x, s.v)

    @jax.jit
    def frame(carry, _):
        s, cst, cs = carry

        def sub(c, _):
            s, cs, fs = c
            s_new, (f,) = contact.step(model, s, (col,), (cs,), cfg)
            return (s_new, cc.substep_update(col, cs, s.x, s_new.x, s_new.v), fs + f), cc.crossed(cs)

        (s, cs, fs), cr = jax.lax.scan(sub, (s, cs, jnp.zeros_like(cst.x)), None, length=K)
        cst = cloth.step(cm, cst, None, fs / K)
        cs = cc.after_cloth_step(col, cs, cst.x, cst.v, s.x)
        below = jnp.sum(s.x[:, 1] < jnp.min(cst.x[:, 1]))
        return (s, cst, cs), (jnp.maximum(jnp.max(cr), cc.crossed(cs)), below, jnp.min(s.x[:, 1]))

    (s, cst, cs), (crossed, below, ymin) = jax.lax.scan(frame, (s, cst, cs), None, length=25)
    assert int(cc.flags(cs)) == 0, cc.flags(cs)
    assert int(jnp.max(crossed)) == 0, np.asarray(crossed)
    assert int(jnp.max(below)) == 0
    # the block did reach the cloth and push it down
    assert float(jnp.min(cst.x[:, 1])) < CLOTH_Y - 1e-3
    assert float(jnp.max(jnp.abs(s.v))) < 10.0


def test_untraced_query_is_unsigned_and_create_validates():
    model, tm, x, v, cx, cv = _scene()
    col = cc.create(tm, model, d_hat=D_HAT, traced=False)
    cs = cc.init_state(col, cx, cv, x)
    cs = cs.replace(trace=cs.trace.replace(z=jnp.ones_like(cs.trace.z)))
    q = col.contact_query(cs, x)
    assert float(jnp.min(q.distance)) >= 0
    with pytest.raises(ValueError, match="d_hat"):
        cc.create(tm, model, d_hat=R_SEARCH)
    with pytest.raises(ValueError, match="neither"):
        col.contact_query(cs, x[:7])


# Two programs compared with each other (not with an oracle): LLVM -O0 builds them faster.
FAST = dict(compiler_options={"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True})


def test_query_on_the_band_rows_equals_the_full_query():
    """With a tracing band smaller than the particle count, the collider evaluates its
    queries (and the forecast query) on the rows that have a face only and scatters them
    back: the FORECAST contact step, the vertex forces and their gradients w.r.t. the
    particle and vertex velocities equal the all-rows evaluation."""
    model, tm, x, v, cx, cv = _scene()
    n = len(x)
    in_band = int(jnp.sum(cc.init_state(_collider("forecast", tm, model), cx, cv, x, v).trace.band < n))
    assert 10 < in_band < n - 10
    tm_b = tm.replace(band_capacity=in_band + 2)
    cols = [_collider("forecast", t, model) for t in (tm, tm_b)]
    cfg = _config("forecast")
    rng = np.random.default_rng(5)
    wv, wf = (jnp.asarray(rng.normal(size=s)) for s in (x.shape, cx.shape))

    def loss(col, v, cv):
        s = mpm.init_state(model, x, v)
        s1, (f,) = contact.step(model, s, (col,), (cc.init_state(col, cx, cv, x, v),), cfg)
        return jnp.sum(s1.v * wv) + jnp.sum(f * wf), (s1.v, f)

    outs = [jax.jit(jax.value_and_grad(functools.partial(loss, c), argnums=(0, 1), has_aux=True), **FAST)(v, cv)
            for c in cols]
    (_, (_, f_full)), _ = outs[0]
    assert float(jnp.abs(f_full).max()) > 1e-3  # there is contact
    for a, b in zip(jax.tree.leaves(outs[0]), jax.tree.leaves(outs[1])):
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-12, atol=1e-13)
