"""Two-way MPM–cloth coupling in the coupled step F(s, a) (softmac_jax.scene, cloth_contact).

Tiny 3D scenes on a 12^3 grid (dx = 1/12 m), 50 particles, a 5 x 5-vertex cloth patch
(0.4 x 0.4 m, horizontal), float64 (the conftest enables x64), gravity off:

* throw: an elastic block (0.32 kg, one MPM control group) thrown down at 1 m/s onto
  a free cloth (0.64 kg, no attachment, no damping): linear momentum bookkeeping,
  a cloth loss w.r.t. the group forces (MPM -> cloth) vs central finite differences,
  vmap over two action sets;
* press: the cloth's four corners attached and driven down onto a resting block: an
  MPM loss w.r.t. the attachment targets (cloth -> MPM) vs central finite
  differences, no particle on the cloth's wrong side.

FD checks: no particle in another cell between the + and - runs at any step, and h
and h / 3 both agree.  Each scene compiles one function (forward with its vjp) that
also serves the FD evaluations; the throw compiles one vmapped forward.
"""

from __future__ import annotations

import functools

import numpy as np
import pytest

import jax
import jax.numpy as jnp

from softmac_jax import cloth, cloth_collider as cc, contact, mesh, mpm, scene, tracing

N_GRID = 12
DX = 1.0 / N_GRID
K = 2
DT = 1e-3
CLOTH_Y = 0.5
CONTACT = dict(friction=0.3, d_hat=0.02, softness=50.0)
MOMENTUM_TOL = 1e-6  # issue 14 (relative)
FD_TOL = 1e-6  # issue 14
FD_STEP = 1e-5  # relative to O(1) directions (targets in m, forces in N)
BATCH_TOL = 1e-6
SOLVER = cloth.SolverConfig(tol=1e-10, n_newton=10, n_cg=200, cg_rtol=1e-10, adjoint_rtol=1e-12, n_cg_adjoint=400)
CORNERS = (0, 4, 20, 24)
# Every program here is checked against itself (gradients vs central differences of the
# same compiled function, vmap vs the unbatched compile, momentum bookkeeping), so it
# compiles at LLVM -O0, several times faster to build (as tests/test_articulated.py does).
FAST = dict(compiler_options={"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True})


def _sheet(y=CLOTH_Y):
    g = mesh.grid(5, 5, size=(0.4, 0.4), plane="xz")
    v = np.asarray(g.vertices, float)
    return mesh.ClothMesh(v - v.mean(0) + np.array([0.5, y, 0.5]), np.asarray(g.faces))


def _block(top, v_y=0.0, groups=0):
    x, vol = mpm.sample_box((0.4, top - 0.08, 0.4), (0.6, top, 0.6), DX)
    v0 = np.zeros_like(x)
    v0[:, 1] = v_y
    kw = dict(particle_group=np.zeros(len(x), np.int32), n_groups=1) if groups else {}
    m = mpm.make_model(dim=3, n_grid=N_GRID, dt=DT, materials=[dict(kind="elastic", E=2e3, nu=0.3, rho=100.0)],
                       particle_x=x, particle_vol=vol, gravity=(0, 0, 0), particle_v=v0, particle_shards=1, **kw)
    return m, mpm.init_state(m, x, v0)


def _cloth(attach=()):
    return cloth.make_model(_sheet(), k_stretch=20.0, k_bend=1e-4, density=4.0, dt=K * DT, gravity=(0, 0, 0),
                            attach=attach, solver=SOLVER)


def _momentum(sc, s):
    return mpm.momentum(sc.mpm, s.mpm) + jnp.sum(sc.cloths[0].mass[:, None] * s.cloths[0].v, 0)


# ---------------------------------------------------------------------------
# builder
# ---------------------------------------------------------------------------


def test_build_cloth_contact_validates_and_params_round_trip():
    m, s0 = _block(CLOTH_Y + 0.1)
    cm = _cloth()
    sc, st = scene.build(m, s0, cloths=[cm], cloth_contact=scene.ClothContact(**CONTACT), substeps=K)
    assert sc.has_contact and sc.contacting_cloths == (0,)
    (col,) = [c for c in sc.cloth_colliders if c is not None]
    assert col.trace_model.search_radius == pytest.approx(CONTACT["d_hat"] + 2 * DX)  # the default
    assert len(st.cloth_contact) == 1 and int(cc.crossed(st.cloth_contact[0])) == 0
    # no contact: nothing built
    sc0, st0 = scene.build(m, s0, cloths=[cm], cloth_contact=[None], substeps=K)
    assert not sc0.has_contact and st0.cloth_contact == () and sc0.contacting_cloths == ()
    for bad, msg in ((dict(mu=0.3), r"cloth_contact\[0\]: unknown keys \['mu'\]"),
                     (dict(friction=-1.0), r"cloth_contact\[0\]: friction and softness must be >= 0"),
                     (dict(d_hat=0.0), r"cloth_contact\[0\].d_hat: must be > 0"),
                     (dict(d_hat=0.02, search_radius=0.01), r"cloth_contact\[0\].search_radius: must be > d_hat"),
                     (dict(d_hat=float("nan")), r"cloth_contact\[0\].d_hat: must be a finite number"),
                     ("sticky", r"cloth_contact\[0\]: expected a scene.ClothContact, a dict or None")):
        with pytest.raises(ValueError, match=msg):
            scene.build(m, s0, cloths=[cm], cloth_contact=[bad], substeps=K)
    with pytest.raises(ValueError, match=r"cloth_contact: 2 entries for 1 cloths"):
        scene.build(m, s0, cloths=[cm], cloth_contact=[None, None], substeps=K)
    sharded = m.replace(particle_shards=2)
    with pytest.raises(ValueError, match=r"cloth_contact\[0\]: mpm_model: the cloth collider needs an unsharded"):
        scene.build(sharded, s0, cloths=[cm], cloth_contact=[CONTACT], substeps=K)
    # params: friction, d_hat, softness of the cloth contact
    p = scene.get_params(sc)
    assert float(p.cloth_contact[0].friction) == pytest.approx(0.3)
    sc2 = scene.apply_params(sc, p.replace(cloth_contact=(p.cloth_contact[0].replace(softness=jnp.asarray(7.0)),)))
    assert float(sc2.cloth_colliders[0].softness) == 7.0
    assert jax.tree.structure(scene.get_params(sc2)) == jax.tree.structure(p)
    with pytest.raises(ValueError, match=r"params.cloth_contact\[0\].d_hat: expected shape \(\)"):
        scene.apply_params(sc, p.replace(cloth_contact=(p.cloth_contact[0].replace(d_hat=jnp.zeros(2)),)))
    with pytest.raises(ValueError, match=r"params.cloth_contact: 0 entries for 1 systems"):
        scene.apply_params(sc, p.replace(cloth_contact=()))


# ---------------------------------------------------------------------------
# problems: each compiled once (forward + vjp) for all its tests
# ---------------------------------------------------------------------------

THROW_T = 30
PRESS_T = 12
PRESS_SPEED = 0.5  # m/s, corners driven down


def _losses(sc, fin, rng):
    """(MPM loss, cloth loss): fixed random linear functionals of the final positions and velocities."""
    wx = jnp.asarray(rng.normal(size=fin.mpm.x.shape))
    wc = jnp.asarray(rng.normal(size=fin.cloths[0].x.shape))
    return jnp.stack([jnp.sum(fin.mpm.x * wx) + 0.1 * jnp.sum(fin.mpm.v * wx),
                      jnp.sum(fin.cloths[0].x * wc) + 0.1 * jnp.sum(fin.cloths[0].v * wc)])


def _problem(sc, st, make_action, T, seed):
    """jit(theta, cotangent) -> (losses (2,), observations, final state, vjp of the losses)."""
    def obs(s):
        return dict(cells=jnp.floor(s.mpm.x / DX - 0.5), crossed=cc.crossed(s.cloth_contact[0]),
                    momentum=_momentum(sc, s))

    def run(theta):
        fin, o = scene.rollout(sc, st, make_action(theta), observe=obs)
        return _losses(sc, fin, np.random.default_rng(seed)), (o, fin)

    @functools.partial(jax.jit, **FAST)
    def value_and_vjp(theta, ct):
        losses, pull, (o, fin) = jax.vjp(run, theta, has_aux=True)
        return losses, o, fin, pull(ct)[0]

    return value_and_vjp, jax.jit(jax.vmap(lambda th: run(th)[0]), **FAST)


@functools.cache
def throw_problem():
    """A block (one control group) thrown at a free cloth; theta: the group forces (T, 1, 3) [N]."""
    m, s0 = _block(CLOTH_Y + 0.1, v_y=-1.0, groups=1)
    cfg = contact.ContactConfig.create("forecast", band_capacity=0)  # one code path under vmap
    sc, st = scene.build(m, s0, cloths=[_cloth()], cloth_contact=[CONTACT], contact_model=cfg, substeps=K)
    f, batched = _problem(sc, st, lambda th: scene.SceneAction(mpm=th), THROW_T, 1)
    theta0 = jnp.tile(jnp.array([0.01, -0.02, 0.005]), (THROW_T, 1, 1))
    d = jnp.asarray(np.random.default_rng(2).normal(size=theta0.shape)) * 0.1
    return sc, st, f, batched, theta0, d


@functools.cache
def press_problem():
    """The cloth, moving down, its corners driven down onto a resting block; theta: the targets (T, 4, 3) [m]."""
    m, s0 = _block(CLOTH_Y + 0.008)  # top particle layer 12 mm below the cloth (d_hat 20 mm)
    cfg = contact.ContactConfig.create("forecast", band_capacity=0)
    cm = _cloth(attach=CORNERS)
    c_v = jnp.tile(jnp.array([0.0, -PRESS_SPEED, 0.0]), (cm.n_vertices, 1))  # the whole cloth moving down
    sc, st = scene.build(m, s0, cloths=[cm], cloth_states=[cloth.init_state(cm, v=c_v)], cloth_contact=[CONTACT],
                         contact_model=cfg, substeps=K)
    f, _ = _problem(sc, st, lambda th: scene.SceneAction(cloths=(th,)), PRESS_T, 3)
    c0 = jnp.asarray(_sheet().vertices)[jnp.asarray(CORNERS)]
    steps = jnp.arange(1, PRESS_T + 1)[:, None, None] * (K * DT)
    theta0 = c0[None] - PRESS_SPEED * steps * jnp.array([0.0, 1.0, 0.0])
    d = jnp.asarray(np.random.default_rng(4).normal(size=theta0.shape))
    return sc, st, f, theta0, d


def _check_gradient(f, theta0, d, i):
    """Directional derivative of loss i along d: vjp vs central FD at h and h / 3, with
    no particle in another cell between the + and - runs at any step."""
    ct = jnp.zeros(2).at[i].set(1.0)
    _, o, _, g = f(theta0, ct)
    g = float(jnp.sum(g * d))
    fds = []
    for h in (FD_STEP, FD_STEP / 3):
        lp, op, _, _ = f(theta0 + h * d, ct)
        lm, om, _, _ = f(theta0 - h * d, ct)
        assert bool(jnp.all(op["cells"] == om["cells"])), "a particle changed cell inside the FD window"
        assert int(jnp.max(op["crossed"])) == 0 and int(jnp.max(om["crossed"])) == 0
        fds.append(float((lp[i] - lm[i]) / (2 * h)))
    assert abs(g) > 1e-4  # the coupling path carries a real gradient
    print(f"directional derivative {g:.10e}, central FD {fds}, rel. errors {[abs(g - fd) / abs(fd) for fd in fds]}")
    for fd in fds:
        assert abs(g - fd) <= FD_TOL * abs(fd), (g, fds)
    return o


def test_block_thrown_at_free_cloth_momentum_bookkeeping():
    """(a) gravity off, no attachment, no damping, no wall reached: particles + cloth
    gain exactly the group forces' impulse; the cloth is pushed; nothing crosses it."""
    sc, st, f, _, theta0, _ = throw_problem()
    _, o, fin, _ = f(theta0, jnp.zeros(2))
    n = sc.mpm.n_particles
    impulse = np.cumsum(np.asarray(theta0[:, 0]) * n * K * DT, 0)  # (T, 3) sum of every substep's f dt
    P0 = np.asarray(_momentum(sc, st))
    drift = np.abs(np.asarray(o["momentum"]) - P0 - impulse).max() / np.linalg.norm(P0)
    assert drift <= MOMENTUM_TOL, drift
    p_cloth = np.asarray(jnp.sum(sc.cloths[0].mass[:, None] * fin.cloths[0].v, 0))
    assert -p_cloth[1] > 0.2 * np.linalg.norm(P0)  # the cloth took a fair share of it
    assert int(jnp.max(o["crossed"])) == 0 and int(cc.flags(fin.cloth_contact[0])) == 0
    assert float(jnp.min(fin.mpm.x[:, 1])) > float(jnp.min(fin.cloths[0].x[:, 1]))


def test_gradient_cloth_loss_wrt_particle_forces():
    """(4) MPM -> cloth: a cloth loss w.r.t. the particles' group forces vs central FD."""
    sc, st, f, _, theta0, d = throw_problem()
    _check_gradient(f, theta0, d, 1)


def test_gradient_mpm_loss_wrt_cloth_targets_and_press_never_crosses():
    """(3) cloth -> MPM: an MPM loss w.r.t. the cloth's attachment targets vs central
    FD; (d) with tracing no particle is ever on the wrong side of the pressed cloth,
    and the block was pressed."""
    sc, st, f, theta0, d = press_problem()
    o = _check_gradient(f, theta0, d, 0)
    _, _, fin, _ = f(theta0, jnp.zeros(2))
    assert int(jnp.max(o["crossed"])) == 0 and int(cc.flags(fin.cloth_contact[0])) == 0
    dy = float(jnp.mean(fin.mpm.x[:, 1] - st.mpm.x[:, 1]))
    assert dy < -0.2 * PRESS_SPEED * PRESS_T * K * DT, dy  # a fair part of the corners' travel


def test_vmap_over_two_action_sets_equals_separate_calls():
    """(e) the throw under jax.vmap over two force sequences equals two separate calls."""
    sc, st, f, batched, theta0, d = throw_problem()
    thetas = jnp.stack([theta0, theta0 + 3.0 * d])
    lb = batched(thetas)
    for lane in range(2):
        l1, _, _, _ = f(thetas[lane], jnp.zeros(2))
        np.testing.assert_allclose(lb[lane], l1, rtol=BATCH_TOL)
    assert float(jnp.abs(lb[0] - lb[1]).max()) > 1e-6  # the two lanes differ


def test_band_buffer_query_equals_all_particle_query():
    """FORECAST's band buffer queries the cloth by particle index (contact_query_particles):
    same substep as the all-particle path."""
    m, s0 = _block(CLOTH_Y + 0.07, v_y=-1.0)  # lower layer (25 of 50) 1 cm above the cloth
    sc, st = scene.build(m, s0, cloths=[_cloth()], cloth_contact=[CONTACT], substeps=K)
    col = sc.cloth_colliders[0]
    cs = st.cloth_contact[0]
    outs = []
    for cap in (0.5, 0.0):
        cfg = contact.ContactConfig.create("forecast", band_capacity=cap)
        outs.append(jax.jit(lambda s, cs: contact.step(m, s, (col,), (cs,), cfg), **FAST)(st.mpm, cs))
    (a, (fa,)), (b, (fb,)) = outs
    assert float(jnp.abs(fb).max()) > 1e-3  # there is contact
    np.testing.assert_allclose(a.v, b.v, rtol=0, atol=1e-12)
    np.testing.assert_allclose(fa, fb, rtol=0, atol=1e-10)


# ---------------------------------------------------------------------------
# (d) a scene without cloth contact is the two engines side by side
# ---------------------------------------------------------------------------


def test_scene_without_cloth_contact_equals_the_engines(monkeypatch):
    m, s0 = _block(CLOTH_Y + 0.008, v_y=0.3)
    cm = _cloth(attach=CORNERS)
    sc, st = scene.build(m, s0, cloths=[cm], substeps=K)
    T = 3
    targets = jnp.asarray(_sheet().vertices)[jnp.asarray(CORNERS)][None] + jnp.zeros((T, 1, 1))
    a = scene.SceneAction(cloths=(targets,))

    @functools.partial(jax.jit, **FAST)
    def both(st):
        ours = scene.rollout(sc, st, a)[0]
        ref_m = mpm.rollout(m, st.mpm, n_steps=T * K)[0]
        ref_c = cloth.rollout(cm, st.cloths[0], targets)[0]
        return ours, ref_m, ref_c

    ours, ref_m, ref_c = both(st)
    np.testing.assert_allclose(ours.mpm.x, ref_m.x, rtol=0, atol=1e-14)
    np.testing.assert_allclose(ours.cloths[0].x, ref_c.x, rtol=0, atol=1e-14)
    assert ours.cloth_contact == ()
    # no tracing / cloth-collider code is traced at all without cloth contact
    def boom(*_a, **_k):
        raise AssertionError("tracing code traced in a scene without cloth contact")
    for name in ("init", "update_after_mpm", "update_after_cloth", "query_faces", "nearest_faces", "spread"):
        monkeypatch.setattr(tracing, name, boom)
    for name in ("substep_update", "after_cloth_step", "init_state"):
        monkeypatch.setattr(cc, name, boom)
    jax.make_jaxpr(lambda s: scene.step(sc, s, scene.SceneAction(cloths=(targets[0],))))(st)
