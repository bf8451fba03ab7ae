"""Plasticine's permanent set against the von Mises yield stress (closed form), 2D, float64.

A free square block (no gravity) starts with a uniform isochoric stretch
F0 = diag(lam, 1/lam) of its reference shape, whose deviatoric Hencky strain has norm
sqrt(2) ln lam.  The first return mapping leaves an elastic part of norm
eps_y = tau_y / (2 mu) (``mpm.Materials.yield_stress``); the block then springs back by
that elastic part only, so its width ends at exp(-eps_y / sqrt(2)) of the start, where an
elastic block (or a plastic one loaded below yield) returns fully, to 1 / lam.  The width
is the standard deviation of the particles' x, averaged over the second half of the run
(the block oscillates about its new rest shape)."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from softmac_jax import mpm

E, NU = 3e3, 0.3
MU = E / (2 * (1 + NU))
N_SUB = 4000  # 0.8 s: about 3.5 periods of the block's fundamental mode
WIDTH_ATOL = 3e-3  # on the width ratio: 10 % of the smallest predicted change (3 %)


def _mean_width(kind, ln_lam, tau_y=None):
    x, vol = mpm.sample_box((0.4, 0.4), (0.6, 0.6), 1.0 / 48, 2)
    mat = dict(kind=kind, E=E, nu=NU, rho=1e3)
    if tau_y is not None:
        mat["yield_stress"] = tau_y
    model = mpm.make_model(dim=2, n_grid=48, dt=2e-4, materials=[mat], particle_x=x, particle_vol=vol,
                           gravity=(0.0, 0.0))
    lam = np.exp(ln_lam)
    s0 = mpm.init_state(model, x)
    s0 = s0.replace(F=jnp.broadcast_to(jnp.diag(jnp.array([lam, 1.0 / lam])), s0.F.shape))
    _, w = jax.jit(lambda s: mpm.rollout(model, s, n_steps=N_SUB, observe=lambda st: jnp.std(st.x[:, 0])))(s0)
    return float(np.mean(np.asarray(w)[N_SUB // 2:])) / float(np.std(x[:, 0]))


@pytest.mark.parametrize("tau_y", [100.0, 200.0])
def test_permanent_set_follows_the_yield_stress(tau_y):
    ln_lam = 0.1  # sqrt(2) ln lam = 0.141 > eps_y = 0.043 and 0.087: both yield
    eps_y = tau_y / (2 * MU)
    got = _mean_width("plastic", ln_lam, tau_y)
    assert abs(got - np.exp(-eps_y / np.sqrt(2))) <= WIDTH_ATOL, (got, np.exp(-eps_y / np.sqrt(2)))
    assert got - np.exp(-ln_lam) > 0.03  # far from the full elastic return (0.905)


def test_below_yield_and_elastic_blocks_return_fully():
    assert abs(_mean_width("plastic", 0.02, 100.0) - np.exp(-0.02)) <= WIDTH_ATOL  # 0.028 < eps_y 0.043
    assert abs(_mean_width("elastic", 0.1) - np.exp(-0.1)) <= WIDTH_ATOL
