"""The elastic-only fast path (Newton polar rotation) and its signed-SVD fallback inside
a rollout.  A scene whose only SVD material is ELASTIC takes the polar path; an unused
plastic material forces the SVD path for the same particles, the oracle here.  A block
thrown onto the floor at 2 m/s (min det F ~ 0.25) gives the same loss and gradient on
both, with the fallback never taken (default threshold) and taken in about half of the
substeps (threshold raised to 0.9 det F), so the per-substep switch is exercised.  2D,
float64."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from softmac_jax import mpm

N_SUB = 300


def _models():
    x, vol = mpm.sample_box((0.3, 0.15), (0.5, 0.35), 1.0 / 32, 2)
    elastic = dict(kind="elastic", E=2e3, nu=0.3, rho=1e3)
    kw = dict(dim=2, n_grid=32, dt=2e-4, particle_x=x, particle_vol=vol, gravity=(0.0, -9.8))
    polar = mpm.make_model(materials=[elastic], **kw)
    svd = mpm.make_model(materials=[elastic, dict(kind="plastic", E=2e3, nu=0.3, rho=1e3, yield_stress=50.0)],
                         particle_material=np.zeros(len(x), np.int32), **kw)
    return polar, svd, x


def _loss(model, x, v):
    final, det_min = mpm.rollout(model, mpm.init_state(model, x, v), n_steps=N_SUB,
                                 observe=lambda s: jnp.min(jnp.linalg.det(s.F)))
    return jnp.sum(final.x ** 2) + jnp.sum(final.v ** 2), det_min


@pytest.fixture(scope="module")
def svd_oracle():
    polar, svd, x = _models()
    v0 = jnp.tile(jnp.array([0.5, -2.0]), (len(x), 1))
    (ls, _), gs = jax.jit(jax.value_and_grad(lambda v: _loss(svd, x, v), has_aux=True))(v0)
    return polar, x, v0, float(ls), np.asarray(gs)


@pytest.mark.parametrize("det_min", [None, 0.9], ids=["polar-throughout", "switching"])
def test_polar_path_and_fallback_equal_the_svd_path(monkeypatch, svd_oracle, det_min):
    polar, x, v0, ls, gs = svd_oracle
    if det_min is not None:
        monkeypatch.setattr(mpm, "POLAR_DET_MIN", det_min)  # read at trace time
    threshold = mpm.POLAR_DET_MIN
    (lp, dets), gp = jax.jit(jax.value_and_grad(lambda v: _loss(polar, x, v), has_aux=True))(v0)
    below = int(np.sum(np.asarray(dets) <= threshold))
    if det_min is None:
        assert below == 0  # the default threshold: the fast path in every substep
    else:
        assert 0.2 * N_SUB < below < 0.8 * N_SUB, below  # both branches taken along the rollout
    np.testing.assert_allclose(float(lp), ls, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(gp), gs, rtol=1e-9, atol=1e-9 * float(np.abs(gs).max()))
