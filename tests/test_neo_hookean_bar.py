"""A Neo-Hookean bar at large stretch against its closed form (2D, float64).

A bar (0.2 × 0.04 m, no gravity) is pulled at both end caps by forces ±f ramped smoothly
over 1.6 s and held for 0.8 s.  Away from the caps the stress is uniaxial: with
tau = mu (F F^T - I) + lam ln(J) I and F = diag(l, t), the transverse stress vanishes,
mu (t^2 - 1) + lam ln(l t) = 0, and the nominal stress is P_xx = tau_xx / l = f / H.
f is chosen for l = 1.5; the middle section's stretch and transverse contraction,
averaged over the hold, must match l and t(l) (t = 0.825).  The same force on a
fixed-corotated bar gives another stretch, so the check tells the laws apart."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import brentq

from softmac_jax import mpm

E, NU = 3e3, 0.3
MU = E / (2 * (1 + NU))
LAM = E * NU / ((1 + NU) * (1 - 2 * NU))
L, H, CAP = 0.2, 0.04, 0.015
LO = np.array([0.3, 0.48])
T_RAMP, T_HOLD = 8000, 4000
STRETCH = 1.5
TOL = 2e-3  # measured: 2.5e-4 (stretch), 2.3e-4 (transverse)


def _transverse(l):
    return brentq(lambda t: MU * (t * t - 1) + LAM * np.log(l * t), 0.2, 1.5)


def _nominal_stress(l):
    return (MU * (l * l - 1) + LAM * np.log(l * _transverse(l))) / l


def _pull(kind):
    x, vol = mpm.sample_box(LO, LO + [L, H], 1.0 / 64, 2)
    grp = np.full(len(x), -1, np.int32)
    grp[x[:, 0] < LO[0] + CAP] = 0
    grp[x[:, 0] > LO[0] + L - CAP] = 1
    model = mpm.make_model(dim=2, n_grid=64, dt=2e-4, materials=[dict(kind=kind, E=E, nu=NU, rho=1e3)],
                           particle_x=x, particle_vol=vol, gravity=(0.0, 0.0), particle_group=grp, n_groups=2)
    f = _nominal_stress(STRETCH) * H  # [N per unit thickness]
    s = np.clip(np.arange(T_RAMP + T_HOLD) / T_RAMP, 0.0, 1.0)
    ramp = s * s * (3 - 2 * s)
    acts = np.zeros((len(ramp), 2, 2))
    acts[:, 0, 0] = -f * ramp / np.sum(grp == 0)  # the action is a force on every particle of a group
    acts[:, 1, 0] = f * ramp / np.sum(grp == 1)
    left = (x[:, 0] > LO[0] + 0.06) & (x[:, 0] < LO[0] + 0.075)
    right = (x[:, 0] > LO[0] + 0.125) & (x[:, 0] < LO[0] + 0.14)
    mid = (x[:, 0] > LO[0] + 0.08) & (x[:, 0] < LO[0] + 0.12)
    d0, h0 = x[right, 0].mean() - x[left, 0].mean(), np.std(x[mid, 1])

    def obs(st):
        return jnp.stack([(jnp.mean(st.x[right, 0]) - jnp.mean(st.x[left, 0])) / d0, jnp.std(st.x[mid, 1]) / h0])

    _, o = jax.jit(lambda s0, a: mpm.rollout(model, s0, a, observe=obs))(mpm.init_state(model, x), jnp.asarray(acts))
    return np.asarray(o)[T_RAMP + 1000:].mean(0)


def test_neo_hookean_bar_stretch_and_contraction_match_the_closed_form():
    stretch, transverse = _pull("neo_hookean")
    assert abs(stretch - STRETCH) <= TOL, stretch
    assert abs(transverse - _transverse(STRETCH)) <= TOL, (transverse, _transverse(STRETCH))


def test_the_corotated_bar_stretches_otherwise():
    stretch, _ = _pull("elastic")
    assert abs(stretch - STRETCH) > 10 * TOL, stretch
