"""Float32 gradients of contact scenes: no NaN from nearly empty grid nodes, agreement with float64.

The forecast contact model divides its grid correction by the node masses.  A
particle whose stencil corner is a product of three small B-spline weights puts
a node mass far below float32's range of ``1 / m²`` (2e-19 kg) on that corner:
the backward pass of ``1 / m_i`` then overflows (``-1 / m_i²`` = inf, inf · 0 =
NaN).  The pour task's gradient went NaN from its second iteration that way.
The fix (``mpm.empty_node_mass``): the contact correction treats the nodes that
``mpm`` treats as empty (below ``EMPTY_NODE_MASS_RATIO`` of the mean particle
mass) as empty too.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from softmac_jax import contact, mpm, sdf

DX = 1 / 16
#: Stencil fraction x/dx - base of the lone particle on every axis: the far node's weight
#: 0.5 (fx - 0.5)² = 5e-7, its corner node's 1.25e-19 of the particle mass.
FX = 0.501


def _lone_particle_scene(dtype, empty_mass_ratio=None):
    """One 3D elastic particle falling onto a plane, in the contact band, its far stencil
    corner node holding 3.1e-20 kg (the particle: 0.244 kg)."""
    x = (np.array([[6.0, 4.0, 6.0]]) + FX) * DX
    vol = np.array([(DX / 2) ** 3 * 8.0])
    model = mpm.make_model(dim=3, n_grid=12, dx=DX, dt=1e-3, materials=[dict(kind="elastic", E=1e3, nu=0.3, rho=1e3)],
                           particle_x=x, particle_vol=vol, walls="slip", bound=2, dtype=dtype)
    if empty_mass_ratio is not None:
        model = model.replace(empty_mass_ratio=empty_mass_ratio)
    state = mpm.init_state(model, x, np.array([[0.3, -1.0, 0.2]]))
    plane = sdf.Collider.create(sdf.half_space(3), friction=0.4, d_hat=0.8 * DX)
    cs = sdf.ColliderState.create(jnp.asarray([0.5, x[0, 1] - 0.5 * DX, 0.5], dtype))
    return model, state, plane, cs


def _grad(dtype, empty_mass_ratio=None):
    model, state, plane, cs = _lone_particle_scene(dtype, empty_mass_ratio)
    cfg = contact.ContactConfig.create("forecast")
    w_v = jnp.asarray([0.7, -1.3, 0.4], dtype)
    w_x = jnp.asarray([-0.2, 0.9, 1.1], dtype)

    def loss(x, v):
        s, (r,) = contact.step(model, state.replace(x=x, v=v), (plane,), (cs,), cfg)
        return jnp.sum(s.v * w_v) + 10.0 * jnp.sum(s.x * w_x) + 1e-2 * jnp.sum(r)

    return jax.jit(jax.value_and_grad(loss, argnums=(0, 1)))(state.x, state.v), model, state


def test_lone_particle_corner_node_is_below_float32_range():
    """The scene does what it claims: a node mass > 0 whose 1/m² overflows float32."""
    model, state, _, _ = _lone_particle_scene(jnp.float32)
    st = mpm.stencil(model, state.x)
    F_new, tau = mpm.constitutive(model, state.F, state.C)
    mass = np.asarray(mpm.p2g(model, state, st, tau)[:, 3])
    m_p = float(mpm.particle_mass(model)[0])
    lightest = mass[mass > 0].min()
    assert 0 < lightest < 1e-19 and m_p == pytest.approx(DX**3 * 1e3, rel=1e-6)
    assert not np.isfinite(np.float32(1.0) / np.float32(lightest) ** 2)
    assert lightest < float(mpm.empty_node_mass(model, jnp.float32))


def test_float32_contact_gradient_is_finite_and_matches_float64():
    """Before the fix the float32 gradient was inf/NaN (checked: 'x' and 'v' both non-finite);
    now it is finite and within float32 round-off of the float64 one (both with float32's
    empty-node threshold: float64's own keeps nodes of 1e-12..1e-6 particle masses, a 3e-3
    relative change of this one-particle gradient)."""
    ratio = mpm.EMPTY_NODE_MASS_RATIO[32]
    (l32, g32), _, _ = _grad(jnp.float32)
    (l64, g64), _, _ = _grad(jnp.float64, ratio)
    for a in g32:
        assert np.all(np.isfinite(np.asarray(a)))
    assert float(l32) == pytest.approx(float(l64), rel=1e-5)
    a = np.concatenate([np.ravel(x) for x in g32]).astype(np.float64)
    b = np.concatenate([np.ravel(x) for x in g64])
    assert np.linalg.norm(a - b) <= 1e-4 * np.linalg.norm(b)
    assert np.linalg.norm(b) > 0
