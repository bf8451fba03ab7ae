"""Two-way MPM–cloth coupling in the coupled step F(s, a) (softmac_jax.scene, cloth_contact).

Tiny 3D scenes on a 12^3 grid (dx = 1/12 m), 50 particles, a 5 x 5-vertex cloth patch
(0.4 x 0.4 m, horizontal), float64 (the conftest enables x64), gravity off:

* throw: an elastic block (0.32 kg) thrown down at 1 m/s onto a free cloth (0.16 kg,
  no attachment, no damping): total linear momentum is conserved;
* press: the cloth's four corners attached and driven down onto a resting block
  (0.32 kg, one MPM control group): gradients of an MPM loss w.r.t. the attachment
  targets (cloth -> MPM) and of a cloth loss w.r.t. the group's forces (MPM -> cloth)
  vs central finite differences, with no particle changing cell inside the FD window
  and no particle on the cloth's wrong side; vmap over two action sets.

One compiled unbatched function (losses and their Jacobian) and one compiled
two-lane batched forward (the FD pairs and the vmap check) serve the press tests.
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
    return cloth.make_model(_sheet(), k_stretch=20.0, k_bend=1e-4, density=1.0, dt=K * DT, gravity=(0, 0, 0),
                            attach=attach, solver=SOLVER)


def _momentum(sc, s):
    return mpm.momentum(sc.mpm, s.mpm) + jnp.sum(sc.cloths[0].mass[:, None] * s.cloths[0].v, 0)


# ---------------------------------------------------------------------------
# builder
# ---------------------------------------------------------------------------


def test_build_cloth_contact_validates_and_params_round_trip():
    m, s0 = _block(CLOTH_Y - 0.01)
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
# (a) momentum: a block thrown at a free cloth
# ---------------------------------------------------------------------------


def test_block_thrown_at_free_cloth_conserves_momentum_and_never_crosses():
    """Gravity off, no attachment, no damping, no wall reached: particles + cloth keep
    their total linear momentum; FORECAST with its default band buffer (the cloth's
    particle queries by index); the cloth is pushed and no particle crosses it."""
    m, s0 = _block(CLOTH_Y + 0.1, v_y=-1.0)
    sc, st = scene.build(m, s0, cloths=[_cloth()], cloth_contact=[CONTACT], contact_model="forecast", substeps=K)
    assert sc.contact.band_capacity > 0
    T = 40
    obs = lambda s: (_momentum(sc, s), cc.crossed(s.cloth_contact[0]))  # noqa: E731
    fin, (P, crossed) = jax.jit(lambda s: scene.rollout(sc, s, n_steps=T, observe=obs))(st)
    P0 = np.asarray(_momentum(sc, st))
    drift = np.abs(np.asarray(P) - P0).max() / np.linalg.norm(P0)
    assert drift <= MOMENTUM_TOL, drift
    p_cloth = np.asarray(jnp.sum(sc.cloths[0].mass[:, None] * fin.cloths[0].v, 0))
    assert -p_cloth[1] > 0.2 * np.linalg.norm(P0)  # the cloth took a fair share of it
    assert int(jnp.max(crossed)) == 0 and int(cc.flags(fin.cloth_contact[0])) == 0
    assert float(jnp.min(fin.mpm.x[:, 1])) > float(jnp.min(fin.cloths[0].x[:, 1]))
