"""3D contact against a quaternion-posed, moving and spinning collider: a mesh-SDF box
(trimesh, trilinear grid) and the analytic box of the same size.  Gradients of a loss of
the state and the reaction after two FORECAST substeps w.r.t. the collider's pose,
velocities and (analytic box) size vs central differences; the mesh collider agrees with
the analytic one where the grid is exact (box faces).  float64."""
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

from softmac_jax import contact, mpm, sdf

HALF = np.array([0.16, 0.06, 0.16])  # the block (0.2 wide) stays 2.5 cm inside the top face at any yaw
POS = np.array([0.5, 0.323, 0.5])  # top face 2.6 mm under the block's lowest particles, tilted
PHI = np.array([0.05, 0.3, -0.04])  # rotation vector of the collider's pose [rad]
VEL = np.array([0.1, 0.4, -0.05])
OMEGA = np.array([0.2, -0.5, 0.3])
N_SUB = 2
FD_H = 1e-6
GRAD_RTOL = 1e-5
# Gradient vs differences of the same compiled loss: LLVM -O0 builds them faster.
FAST = dict(compiler_options={"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True})


@functools.lru_cache(maxsize=None)
def _scene():
    x, vol = mpm.sample_box((0.40, 0.37, 0.40), (0.60, 0.47, 0.60), 1.0 / 16, 2)
    model = mpm.make_model(dim=3, n_grid=16, dt=2e-4, materials=[dict(kind="elastic", E=2e3, nu=0.3, rho=1e3)],
                           particle_x=x, particle_vol=vol, gravity=(0.0, -9.8, 0.0), particle_shards=1)
    rng = np.random.default_rng(1)
    v = jnp.asarray(rng.normal(scale=0.1, size=x.shape) + np.array([0.0, -1.0, 0.0]))
    box = trimesh.creation.box(extents=2 * HALF)
    mesh = sdf.mesh_sdf((np.asarray(box.vertices), np.asarray(box.faces)), dx=0.01, margin=0.05, use_cache=False)
    w = [jnp.asarray(rng.normal(size=s)) for s in (x.shape, x.shape, (6,))]
    return model, mpm.init_state(model, x, v), mesh, w


def _loss(theta, shape, model, s, w, cfg):
    """theta: position (3), rotation vector (3), velocity (3), angular velocity (3) [, half (3)]."""
    if theta.shape[0] > 12:
        shape = sdf.box(theta[12:15])
    col = sdf.Collider.create(shape, friction=0.4)
    cs = sdf.ColliderState.create(theta[0:3], sdf.quat_exp(theta[3:6]), theta[6:9], theta[9:12])
    for _ in range(N_SUB):
        s, (r,) = contact.step(model, s, (col,), (cs,), cfg)
        cs = sdf.advance(cs, model.dt)
    return jnp.sum(s.x * w[0]) + jnp.sum(s.v * w[1]) * 1e-2 + jnp.sum(r * w[2]) * 1e-3, r


@pytest.mark.parametrize("which", ["mesh", "box"])
def test_3d_collider_gradients_vs_central_differences(which):
    model, s, mesh, w = _scene()
    cfg = contact.ContactConfig.create("forecast", band_capacity=0.0)
    theta = np.concatenate([POS, PHI, VEL, OMEGA] + ([HALF] if which == "box" else []))
    shape = mesh if which == "mesh" else None
    vg = jax.jit(jax.value_and_grad(lambda t: _loss(t, shape, model, s, w, cfg), has_aux=True), **FAST)
    (val, r), g = vg(jnp.asarray(theta))

    def f(t):
        return vg(t)[0]
    assert float(jnp.linalg.norm(r[:3])) > 1.0  # in contact: a reaction of several newtons
    for i in range(len(theta)):
        e = np.zeros(len(theta))
        e[i] = FD_H
        fd = (float(f(jnp.asarray(theta + e))[0]) - float(f(jnp.asarray(theta - e))[0])) / (2 * FD_H)
        assert np.isfinite(fd)
        tol = GRAD_RTOL * max(abs(fd), 1e-3 * float(jnp.abs(g).max()))
        assert abs(float(g[i]) - fd) <= tol, (which, i, float(g[i]), fd)


def test_mesh_box_collider_matches_the_analytic_box():
    """Particles meet the mesh box only on its top face, where the trilinear SDF of a plane is
    exact: the two colliders give the same step and reaction up to the grid's round-off."""
    model, s, mesh, w = _scene()
    cfg = contact.ContactConfig.create("forecast", band_capacity=0.0)
    theta = jnp.asarray(np.concatenate([POS, PHI, VEL, OMEGA]))
    (lm, rm), (lb, rb) = (jax.jit(lambda t, sh=sh: _loss(t, sh, model, s, w, cfg), **FAST)(theta)
                          for sh in (mesh, sdf.box(HALF)))
    np.testing.assert_allclose(np.asarray(rm), np.asarray(rb), rtol=1e-6, atol=1e-6 * float(jnp.abs(rb).max()))
    np.testing.assert_allclose(float(lm), float(lb), rtol=1e-9)
