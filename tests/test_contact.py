"""Tests of softmac_jax.contact: gradients, reaction wrenches, pruning, reduced experiments.

All scenes are tiny 2D ones in float64 (conftest enables x64).
"""

import functools
import math

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from softmac_jax import contact, mpm, sdf
from softmac_jax.types import pytree_dataclass

MODELS = ("grid", "particle", "forecast")
# Central differences in float64: step FD_STEP gives truncation ~h^2 |f'''| and
# round-off ~eps |f| / h, both far below GRAD_RTOL for these O(1) losses.
FD_STEP = 1e-6
GRAD_RTOL = 1e-5
# Momentum balance in float64: sums of ~1e2 terms of O(1e-2) kg m/s.
MOMENTUM_ATOL = 1e-13
# Reduced experiments (see the benchmarks for the full ones).
REBOUND_MAX = 0.05  # forecast rebound ratio (issue figure)
ENERGY_GAIN_MAX = 1e-3  # relative gain of kinetic + gravitational energy a contact model may show at impact
INCLINE_RTOL = 0.05  # a = g (sin theta - mu cos theta) within 5 %


def _block_model(n_grid=16, lo=(0.35, 0.30), hi=(0.60, 0.45), per_cell=2, E=2e3, dt=2e-4,
                 kind="liquid", gravity=(0.0, -9.8), bound=3):
    x, vol = mpm.sample_box(lo, hi, 1.0 / n_grid, per_cell)
    model = mpm.make_model(dim=2, n_grid=n_grid, dt=dt, materials=[dict(kind=kind, E=E, nu=0.3, rho=1e3)],
                           particle_x=x, particle_vol=vol, gravity=gravity, bound=bound)
    return model, x


# ---------------------------------------------------------------------------
# gradients vs central finite differences
# ---------------------------------------------------------------------------

N_GRAD_STEPS = 2
# The box sits under the block's lower edge, rotated, moving and spinning, so
# that some particles are in its band and others not (3 <= band < all:
# test_scene_is_in_contact); which friction/blend/push case each band particle
# takes is not asserted.
BOX_POS = np.array([0.47, 0.20])
BOX_ANGLE = 0.15
BOX_V = np.array([0.3, 0.4])
BOX_W = 0.7
BOX_HALF = np.array([0.12, 0.115])
# The making-and-breaking sweep: an unrotated box (half height 0.1) rising at
# 0.5 m/s, its top from 3 cells below the block to 2 cells inside.
SWEEP_HALF = np.array([0.12, 0.1])
SWEEP_PY = np.linspace(0.12, 0.23, 45)


def _scene_loss(theta, v_base, dv0, half, wx, wv, ww, model, x, cfg):
    """Linear functional of the state (and the last wrench) after N_GRAD_STEPS
    contact substeps.  theta = (position (2,), angle, velocity (2,), angular
    velocity, particle-velocity scale along dv0)."""
    col = sdf.Collider.create(sdf.box(half), friction=0.4)
    cs = sdf.ColliderState.create(theta[0:2], theta[2:3], theta[3:5], theta[5:6])
    s = mpm.init_state(model, x, v_base + theta[6] * dv0)
    for _ in range(N_GRAD_STEPS):
        s, w = contact.step(model, s, (col,), (cs,), cfg)
        cs = sdf.advance(cs, model.dt)
    return jnp.sum(s.x * wx) + jnp.sum(s.v * wv) + jnp.sum(jnp.stack(w) * ww)


# One compilation per contact model: value and gradient of _scene_loss for a
# batch of scenes (the finite-difference points and the sweep together).
_scene_value_and_grad = jax.jit(
    jax.vmap(jax.value_and_grad(_scene_loss), in_axes=(0, 0, 0, 0, 0, 0, 0, None, None, None)))


@pytest.fixture(scope="module", params=MODELS)
def grad_case(request):
    """For one contact model: the gradient at theta and the loss at theta +- FD_STEP e_i
    (the finite-difference scene), and the gradients along the sweep."""
    kind = request.param
    model, x = _block_model()
    n = x.shape[0]
    rng = np.random.default_rng(0)
    v0 = np.tile([0.2, -1.0], (n, 1))
    dv0 = rng.normal(size=x.shape)
    wts = rng.normal(size=x.shape)
    # The forecast on its band path (the gradient scene has 4-5 band particles, the
    # sweep up to 8: the default capacity's 10-particle buffer was always taken).
    # band_capacity=1 makes that path the only one: under vmap a band-buffer
    # switch would compile and run its all-particle fallback too.  The tiers and
    # the fallback: test_band_buffer_*.
    cfg = contact.ContactConfig.create(kind, stiffness=3e4, band_capacity=1.0)
    theta = np.concatenate([BOX_POS, [BOX_ANGLE], BOX_V, [BOX_W], [0.0]])
    n_th = theta.size
    thetas = np.concatenate([theta[None], theta + FD_STEP * np.eye(n_th), theta - FD_STEP * np.eye(n_th)])
    n_fd = len(thetas)
    sweep = np.zeros((len(SWEEP_PY), n_th))
    sweep[:, 0], sweep[:, 1], sweep[:, 4], sweep[:, 6] = 0.47, SWEEP_PY, 0.5, -1.0

    def rows(a, k):
        return np.broadcast_to(a, (k,) + np.shape(a))

    batch = (
        np.concatenate([thetas, sweep]),
        np.concatenate([rows(v0, n_fd), rows(np.zeros_like(v0), len(sweep))]),
        np.concatenate([rows(dv0, n_fd), rows(np.tile([0.0, 1.0], (n, 1)), len(sweep))]),
        np.concatenate([rows(BOX_HALF, n_fd), rows(SWEEP_HALF, len(sweep))]),
        np.concatenate([rows(wts, n_fd), rows(np.tile([0.0, 1.0], (n, 1)), len(sweep))]),
        np.concatenate([rows(0.1 * wts, n_fd), rows(np.zeros_like(wts), len(sweep))]),
        np.concatenate([rows(np.zeros((1, 3)), n_fd), rows(np.ones((1, 3)), len(sweep))]),
    )
    val, g = _scene_value_and_grad(*map(jnp.asarray, batch), model, jnp.asarray(x), cfg)
    val, g = np.asarray(val), np.asarray(g)
    fd = (val[1:1 + n_th] - val[1 + n_th:n_fd]) / (2 * FD_STEP)
    col = sdf.Collider.create(sdf.box(BOX_HALF), friction=0.4)
    return kind, dict(theta=theta, grad=g[0], fd=fd, sweep_grad=g[n_fd:], model=model, x=x, col=col)


def test_scene_is_in_contact(grad_case):
    """Sanity: the gradient scene really touches the box (some band particles)."""
    kind, case = grad_case
    theta, x, col = case["theta"], case["x"], case["col"]
    cs = sdf.ColliderState.create(theta[0:2], theta[2:3], theta[3:5], theta[5:6])
    d, _ = sdf.collider_sdf(col, cs, jnp.asarray(x))
    n_band = int(jnp.sum(d < col.d_hat))
    assert 3 <= n_band < x.shape[0], n_band


@pytest.mark.parametrize("name,index", [("position_x", 0), ("position_y", 1), ("angle", 2), ("velocity_x", 3),
                                        ("velocity_y", 4), ("angular_velocity", 5), ("particle_v0", 6)])
def test_gradient_matches_finite_differences(grad_case, name, index):
    kind, case = grad_case
    g, fd = case["grad"], case["fd"]
    assert np.isfinite(g[index])
    np.testing.assert_allclose(g[index], fd[index], rtol=GRAD_RTOL, atol=GRAD_RTOL * np.abs(g).max(),
                               err_msg=f"{kind} d loss / d {name}")


def test_gradient_finite_across_contact_making_and_breaking(grad_case):
    """Sweep the box from far below to deep under the block: every gradient (w.r.t.
    the box height and the particles' initial vertical velocity) is finite."""
    kind, case = grad_case
    gp, gv = case["sweep_grad"][:, 1], case["sweep_grad"][:, 6]
    assert np.all(np.isfinite(gp)) and np.all(np.isfinite(gv)), kind
    assert np.max(np.abs(gp)) > 0  # contact did happen somewhere in the sweep


# ---------------------------------------------------------------------------
# reaction wrench: momentum taken from the particles = impulse on the colliders
# ---------------------------------------------------------------------------


# One contact substep, compiled once per (colliders, config statics) and shared
# by the momentum-balance and band-buffer tests.
_step = jax.jit(contact.step_with_info)


@functools.lru_cache(maxsize=None)
def _momentum_scene():
    model, x = _block_model(gravity=(0.0, 0.0), lo=(0.35, 0.35), hi=(0.65, 0.55))
    rng = np.random.default_rng(1)
    v = rng.normal(scale=0.5, size=x.shape) + np.array([0.0, -1.0])
    s = mpm.init_state(model, jnp.asarray(x), jnp.asarray(v))
    s = jax.jit(mpm.step)(model, s)  # non-zero C and stress
    cols = (sdf.Collider.create(sdf.sphere(0.1, dim=2), friction=0.3),
            sdf.Collider.create(sdf.box([0.08, 0.08]), friction=0.5))
    css = (sdf.ColliderState.create([0.42, 0.27], [0.0], [0.2, 0.5], [1.0]),
           sdf.ColliderState.create([0.62, 0.30], [0.4], [-0.3, 0.1], [-2.0]))
    return model, s, cols, css


@pytest.mark.parametrize("kind", MODELS)
@pytest.mark.parametrize("n_col", [1, 2])
def test_reaction_balances_particle_momentum(kind, n_col):
    model, s, cols, css = _momentum_scene()
    cols, css = cols[:n_col], css[:n_col]
    cfg = contact.ContactConfig.create(kind, stiffness=5e4)
    s1, w, _ = _step(model, s, cols, css, cfg)
    w = jnp.stack(w)
    chex.assert_shape(w, (n_col, 3))  # one (force (2,), torque (1,)) reaction per collider in 2D
    dp = mpm.momentum(model, s1) - mpm.momentum(model, s)
    impulse = jnp.sum(w[:, :2], 0) * model.dt
    assert float(jnp.linalg.norm(impulse)) > 1e-4  # there is contact
    np.testing.assert_allclose(np.asarray(dp), -np.asarray(impulse), rtol=0, atol=MOMENTUM_ATOL)
    if n_col == 1:  # angular momentum about the collider's centre (APIC transfers it exactly)
        c = css[0].position
        dL = mpm.angular_momentum(model, s1, c) - mpm.angular_momentum(model, s, c)
        np.testing.assert_allclose(float(dL), -float(w[0, 2] * model.dt), rtol=0, atol=MOMENTUM_ATOL)


# Two colliders whose bands (3 particles each) do not overlap: each one's force
# with both present is its force alone to 1.5 % (sphere) / 0.16 % (box) of its
# size, and the two forces add up to the sum of the forces alone (measured: equal
# in float64).
SPLIT_SHARE_RTOL = 0.05
SPLIT_SUM_RTOL = 1e-12


def test_forecast_wrench_shares_split_between_colliders():
    """The falling block pushes both colliders down; with disjoint bands each
    collider's share is about the force it gets alone, and the shares sum to the
    forces alone (the balance with the particles: test_reaction_balances_*)."""
    model, s, cols, css = _momentum_scene()
    cfg = contact.ContactConfig.create("forecast", stiffness=5e4)  # the balance test's compilations
    x = jnp.asarray(s.x)
    bands = [np.asarray(sdf.collider_sdf(c, cs, x)[0] < c.d_hat) for c, cs in zip(cols, css)]
    assert bands[0].sum() >= 3 and bands[1].sum() >= 3 and not np.any(bands[0] & bands[1])
    w = np.asarray(jnp.stack(_step(model, s, cols, css, cfg)[1]))
    alone = np.concatenate([np.asarray(jnp.stack(_step(model, s, cols[k:k + 1], css[k:k + 1], cfg)[1]))
                            for k in range(2)])
    assert np.all(w[:, 1] < 0), w  # both pushed down
    for k in range(2):
        f, f1 = w[k, :2], alone[k, :2]
        assert np.linalg.norm(f - f1) <= SPLIT_SHARE_RTOL * np.linalg.norm(f1), (k, f, f1)
    total, total1 = w[:, :2].sum(0), alone[:, :2].sum(0)
    assert np.linalg.norm(total - total1) <= SPLIT_SUM_RTOL * np.linalg.norm(total1), (total, total1)


@pytest.mark.parametrize("n,p,size", [(14300, 0.06, 3575), (1000, 0.5, 300), (64, 1.0, 64), (200, 0.0, 10)])
def test_compact_equals_nonzero(n, p, size):
    """The matmul-prefix band compaction equals numpy's nonzero, padded with n (and
    truncated when more than ``size`` entries are set)."""
    mask = np.random.default_rng(n).random(n) < p
    got = np.asarray(jax.jit(lambda m: contact._compact(m, size))(jnp.asarray(mask)))
    ref = np.full(size, n)
    nz = np.nonzero(mask)[0][:size]
    ref[: len(nz)] = nz
    np.testing.assert_array_equal(got, ref)


@pytest.mark.parametrize("capacity", [0.25])  # buffers 2, 4, 8, 15 for 3 band particles: the second is taken (asserted)
def test_band_buffer_tiers_equal_all_particle_forecast(monkeypatch, capacity):
    """With several band buffer sizes (down to 1/8 of the largest), the buffer the
    switch picks (the second, asserted) gives the all-particle result."""
    monkeypatch.setattr(contact, "BAND_MIN_BUFFER", 1)
    model, s, cols, css = _momentum_scene()
    n = model.n_particles
    sizes = contact.band_buffer_sizes(n, capacity)
    assert len(sizes) == 4
    # the reference through the shared _step; the tiered step traced afresh, under the patch
    s_a, w_a, _ = _step(model, s, cols[:1], css[:1],
                        contact.ContactConfig.create("forecast", band_capacity=0.0, diagnostics=True))
    cfg = contact.ContactConfig.create("forecast", band_capacity=capacity)
    tiers = []  # the lax.switch index the forecast traced, returned with the step
    switch = jax.lax.switch

    def recording_switch(index, branches, *args):
        tiers.append(index)
        return switch(index, branches, *args)

    monkeypatch.setattr(jax.lax, "switch", recording_switch)
    (s_b, w_b, _), tier = jax.jit(lambda st: (contact.step_with_info(model, st, cols[:1], css[:1], cfg), tiers[-1]))(s)
    monkeypatch.setattr(jax.lax, "switch", switch)
    assert len(tiers) == 1 and int(tier) == 1, (sizes, int(tier))  # 3 band particles: the 4-particle buffer
    np.testing.assert_allclose(np.asarray(s_b.v), np.asarray(s_a.v), rtol=0, atol=1e-13)
    np.testing.assert_allclose(np.asarray(w_b), np.asarray(w_a), rtol=1e-12, atol=1e-9)


@pytest.mark.parametrize("n_col,capacity", [(1, 1.0), (2, 1.0), (1, 0.01)])  # 0.01: overflow -> fallback
def test_band_buffer_equals_all_particle_forecast(n_col, capacity):
    model, s, cols, css = _momentum_scene()
    f = lambda cfg: _step(model, s, cols[:n_col], css[:n_col], cfg)  # noqa: E731
    s_a, w_a, aux_a = f(contact.ContactConfig.create("forecast", band_capacity=0.0, diagnostics=True))
    s_b, w_b, aux_b = f(contact.ContactConfig.create("forecast", band_capacity=capacity, diagnostics=True))
    np.testing.assert_allclose(np.asarray(s_b.v), np.asarray(s_a.v), rtol=0, atol=1e-13)
    np.testing.assert_allclose(np.asarray(w_b), np.asarray(w_a), rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(float(aux_b["eq4_after"]), float(aux_a["eq4_after"]), rtol=1e-12)


# ---------------------------------------------------------------------------
# particle sharding: sharded == unsharded with colliders
# ---------------------------------------------------------------------------

# Sharded vs unsharded: the same arithmetic, the grid and reaction sums taken in
# another order (two partial sums, then their sum): float64 round-off of one
# substep, relative to the largest entry.
SHARD_RTOL = 1e-12
SHARD_CASES = [("grid", 2, {}), ("particle", 2, {}), ("forecast", 1, {}), ("forecast", 2, {}),
               ("forecast", 2, dict(band_capacity=0.0)), ("forecast", 1, dict(iterations=2, normalize=False))]
needs_two_devices = pytest.mark.skipif(len(jax.local_devices()) < 2, reason="needs 2 local devices (conftest sets 2)")


def _f_ext(model):
    """Per-particle external forces [N], ~ the particles' weight."""
    m = mpm.particle_mass(model)
    return jnp.asarray(np.random.default_rng(7).normal(size=(model.n_particles, 2))) * 9.8 * m[:, None]


def _assert_close_rel(a, b, rtol, what):
    a, b = np.asarray(a), np.asarray(b)
    np.testing.assert_allclose(a, b, rtol=0, atol=rtol * max(np.abs(b).max(), 1e-300), err_msg=what)


@needs_two_devices
@pytest.mark.parametrize("kind,n_col,extra", SHARD_CASES)
def test_sharded_contact_step_equals_unsharded(kind, n_col, extra):
    """contact.step with model.particle_shards = 2 (particle stages on 30 + 30
    particles, grid and reactions summed over the shards) equals the unsharded
    step, with an external force per particle; momentum still balances:
    dp = (sum f_ext - sum reaction forces) dt."""
    model, s, cols, css = _momentum_scene()
    cols, css = cols[:n_col], css[:n_col]
    cfg = contact.ContactConfig.create(kind, stiffness=5e4, diagnostics=True, **extra)
    f_ext = _f_ext(model)
    s1, r1, aux1 = _step(model, s, cols, css, cfg, None, f_ext)
    s2, r2, aux2 = _step(model.replace(particle_shards=2), s, cols, css, cfg, None, f_ext)
    for name in ("x", "v", "F", "C"):
        _assert_close_rel(getattr(s2, name), getattr(s1, name), SHARD_RTOL, name)
    _assert_close_rel(jnp.stack(r2), jnp.stack(r1), SHARD_RTOL, "reactions")
    assert sorted(aux1) == sorted(aux2)
    for k in aux1:
        _assert_close_rel(aux2[k], aux1[k], SHARD_RTOL, k)
    w = jnp.stack(r1)
    assert float(jnp.linalg.norm(w[:, :2])) > 1e-3  # there is contact
    dp = mpm.momentum(model, s1) - mpm.momentum(model, s)
    expected = (jnp.sum(f_ext, 0) - jnp.sum(w[:, :2], 0)) * model.dt
    np.testing.assert_allclose(np.asarray(dp), np.asarray(expected), rtol=0, atol=MOMENTUM_ATOL)


def _smooth_colliders():
    """The momentum scene's sphere and, instead of its box, a tilted moving
    half-space: SDFs without a max reduction.  (The box SDF's distance inside
    is a max over axes, whose reverse mode XLA:CPU can miscompile when it
    recomputes the compared values in different fusions: jit and eager
    gradients then differ; see docs/contact.md.)"""
    _, _, cols, css = _momentum_scene()
    plane = sdf.Collider.create(sdf.half_space(2), friction=0.5)
    ps = sdf.ColliderState.create([0.62, 0.36], [0.4], [-0.3, 0.1], [-2.0])
    return (cols[0], plane), (css[0], ps)


def _shard_loss(v, cs_pos, model, s, cols, css, cfg, wx, wr):
    css = tuple(c.replace(position=p) for c, p in zip(css, cs_pos))
    s1, r = contact.step(model, s.replace(v=v), cols, css, cfg)
    return jnp.sum(wx * s1.x) + jnp.sum(wx * s1.v) + jnp.sum(wr * jnp.stack(r))


_shard_grad = jax.jit(jax.value_and_grad(_shard_loss, argnums=(0, 1)))


@needs_two_devices
@pytest.mark.parametrize("kind", MODELS)
def test_sharded_contact_gradients_equal_unsharded(kind):
    """Gradients w.r.t. the particle velocities and the collider positions
    through a sharded contact step (psum transposes) equal the unsharded ones."""
    model, s, _, _ = _momentum_scene()
    cols, css = _smooth_colliders()
    cfg = contact.ContactConfig.create(kind, stiffness=5e4, band_capacity=1.0)  # one band buffer: one branch to compile
    rng = np.random.default_rng(9)
    wx = jnp.asarray(rng.normal(size=s.x.shape))
    wr = jnp.asarray(rng.normal(size=(2, 3)))
    pos = tuple(c.position for c in css)
    a = _shard_grad(s.v, pos, model, s, cols, css, cfg, wx, wr)
    b = _shard_grad(s.v, pos, model.replace(particle_shards=2), s, cols, css, cfg, wx, wr)
    for la, lb in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        _assert_close_rel(lb, la, SHARD_RTOL, kind)
    assert float(jnp.max(jnp.abs(a[1][1][0]))) > 0  # the collider position matters


# ---------------------------------------------------------------------------
# contact parameters: get_params / apply_params, gradients vs central FD
# ---------------------------------------------------------------------------

# Which parameters each model depends on continuously (the others must have a
# zero gradient: d_hat only enters GRID not at all and FORECAST through the band
# test, softness not PARTICLE, stiffness only PARTICLE, alpha only FORECAST).
PARAM_COMPONENTS = [("friction", 0), ("friction", 1), ("d_hat", 0), ("d_hat", 1), ("softness", 0),
                    ("softness", 1), ("stiffness", None), ("alpha", None)]
ENTERS = {"grid": {"friction", "softness"}, "particle": {"friction", "d_hat", "stiffness"},
          "forecast": {"friction", "softness", "alpha"}}
# Relative FD step of each parameter: small enough that no particle (or node)
# crosses a band or activation threshold (checked: the FD of a parameter that
# enters only through such a test is exactly 0).
PARAM_FD_REL = 1e-4
EPS = np.finfo(np.float64).eps
N_PARAM_STEPS = 2


def _params_loss(cp, model, s, cols, css, cfg, wx, wr):
    cols, cfg = contact.apply_params(cols, cfg, cp)
    r = None
    for _ in range(N_PARAM_STEPS):
        s, r = contact.step(model, s, cols, css, cfg)
        css = tuple(sdf.advance(c, model.dt) for c in css)
    return jnp.sum(wx * s.x) + 0.1 * jnp.sum(wx * s.v) + jnp.sum(wr * jnp.stack(r))


_params_value_and_grad = jax.jit(jax.vmap(jax.value_and_grad(_params_loss),
                                          in_axes=(0, None, None, None, None, None, None, None)))


def _perturbed(p0, h_rel):
    """The nominal params, then +h and -h along each PARAM_COMPONENTS entry (stacked)."""
    rows, steps = [p0], []
    for name, i in PARAM_COMPONENTS:
        val = getattr(p0, name)
        h = h_rel * float(val if i is None else val[i])
        e = jnp.ones(()) if i is None else jnp.zeros(val.shape).at[i].set(1.0)
        steps.append(h)
        for sign in (1.0, -1.0):
            rows.append(p0.replace(**{name: val + sign * h * e}))
    return jax.tree.map(lambda *a: jnp.stack(a), *rows), steps


@pytest.mark.parametrize("kind", MODELS)
def test_contact_params_gradient_vs_fd(kind):
    """d loss / d (friction, d_hat, softness per collider, stiffness, alpha) vs
    central differences, float64, each component to GRAD_RTOL."""
    model, s, _, _ = _momentum_scene()
    cols, css = _smooth_colliders()
    cfg = contact.ContactConfig.create(kind, stiffness=5e4, band_capacity=1.0)
    p0 = contact.get_params(cols, cfg)
    assert p0.friction.shape == (2,) and p0.stiffness.shape == ()
    # A softer blend than the default beta = 666 / m, so that the GRID model's
    # activation shell (s > 0.1: d < 2.3 / beta) reaches nodes with mass; wider
    # bands; friction low enough that the contacts slide (a sticking contact,
    # v_t = 0, does not depend on mu).
    p0 = p0.replace(softness=jnp.asarray([40.0, 60.0]), d_hat=jnp.asarray([0.02, 0.03]),
                    friction=jnp.asarray([0.05, 0.02]))
    rng = np.random.default_rng(5)
    wx = jnp.asarray(rng.normal(size=s.x.shape))
    wr = jnp.asarray(rng.normal(size=(2, 3))) * 1e-3  # reactions ~ 1e3 N: terms of similar size
    batch, steps = _perturbed(p0, PARAM_FD_REL)
    val, g = _params_value_and_grad(batch, model, s, cols, css, cfg, wx, wr)
    val = np.asarray(val)
    for j, ((name, i), h) in enumerate(zip(PARAM_COMPONENTS, steps)):
        fd = (val[1 + 2 * j] - val[2 + 2 * j]) / (2 * h)
        gj = getattr(g, name)[0]
        ad = float(gj if i is None else gj[i])
        what = f"{kind} d loss / d {name}[{i}]"
        assert np.isfinite(ad) and np.isfinite(fd), what
        if name in ENTERS[kind]:
            # resolvable: the FD's round-off eps |loss| / h is far below the tolerance
            assert EPS * abs(val[0]) / abs(h) < 0.1 * GRAD_RTOL * abs(fd), f"{what}: too small to test ({fd})"
            assert abs(ad - fd) <= GRAD_RTOL * abs(fd), f"{what}: autodiff {ad:.10g} vs FD {fd:.10g}"
        else:
            assert ad == 0.0 and fd == 0.0, f"{what}: expected no dependence, autodiff {ad}, FD {fd}"


def test_contact_params_round_trip_and_shape_errors():
    model, s, cols, css = _momentum_scene()
    cfg = contact.ContactConfig.create("particle", stiffness=5e4)
    p = contact.get_params(cols, cfg)
    cols2, cfg2 = contact.apply_params(cols, cfg, p.replace(friction=p.friction * 2, alpha=p.alpha + 1))
    assert float(cols2[1].friction) == 2 * float(cols[1].friction) and float(cfg2.alpha) == float(cfg.alpha) + 1
    assert cfg2.kind == cfg.kind and cols2[0].shape is cols[0].shape
    for field, bad in (("friction", p.friction[:1]), ("d_hat", jnp.zeros((2, 1))), ("stiffness", jnp.zeros(2)),
                       ("alpha", jnp.zeros(1))):
        with pytest.raises(ValueError, match=f"params.{field}"):
            contact.apply_params(cols, cfg, p.replace(**{field: bad}))
    with pytest.raises(TypeError, match="params"):
        contact.apply_params(cols, cfg, mpm.get_params(model))


# ---------------------------------------------------------------------------
# the collider protocol: a collider plugged in through contact_query / contact_reaction
# ---------------------------------------------------------------------------


@pytree_dataclass
class _AnchoredCollider:
    """A rigid shape served through the method protocol whose reaction is not a
    wrench but per-anchor forces (n_anchor, d), spread with weights the query
    computed, as a cloth collider spreads its reaction to its vertices."""

    shape: object
    anchors: jax.Array  # (n_anchor, d) body points [m], relative to cstate.position
    friction: jax.Array
    d_hat: jax.Array
    softness: jax.Array

    def contact_query(self, cstate, x):
        d, n = sdf.collider_sdf(self.shape, cstate, x)
        r = x[:, None, :] - (cstate.position + self.anchors)[None]
        w = jax.nn.one_hot(jnp.argmin(jnp.sum(r * r, -1), -1), self.anchors.shape[0], dtype=x.dtype)
        return contact.ContactQuery(x=x, distance=d, normal=n, velocity=sdf.point_velocity(cstate, x), extra=w)

    def contact_reaction(self, cstate, query, force):
        return query.extra.T @ force  # (n_anchor, d)

    def contact_forecast_query(self, cstate, query, x_star):
        assert query.x.shape == x_star.shape  # the query at the start points comes along
        return self.contact_query(cstate, x_star)


@pytest.mark.parametrize("kind", ["grid", "forecast"])  # node queries; particle queries (PARTICLE's too)
def test_protocol_collider_gives_the_rigid_result(kind):
    """A collider implementing the protocol as methods changes nothing in the
    contact models: same state as the built-in rigid collider of the same shape,
    and its own reaction form, whose sum is the rigid reaction's force."""
    model, s, cols, css = _momentum_scene()
    rigid = cols[1]
    anchors = jnp.asarray([[-0.03, 0.08], [0.03, 0.08], [0.0, -0.1]])
    mine = _AnchoredCollider(rigid.shape, anchors, rigid.friction, rigid.d_hat, rigid.softness)
    cfg = contact.ContactConfig.create(kind, stiffness=5e4)
    s_r, (w_r,), _ = _step(model, s, (rigid,), css[1:], cfg)
    s_m, (f_m,), _ = _step(model, s, (mine,), css[1:], cfg)
    np.testing.assert_array_equal(np.asarray(s_m.v), np.asarray(s_r.v))
    assert f_m.shape == (3, 2)
    np.testing.assert_allclose(np.asarray(jnp.sum(f_m, 0)), np.asarray(w_r[:2]), rtol=1e-12, atol=1e-12)
    assert float(jnp.max(jnp.abs(f_m))) > 0  # there is contact
    with pytest.raises(TypeError, match="colliders"):
        contact.step(model, s, (object(),), css[1:], cfg)


@pytree_dataclass
class _IndexedCollider:
    """A rigid shape whose particle queries look the points up by their global
    particle index in a table (as a collider with per-particle state does)."""

    shape: object
    table: jax.Array  # (n_particles, d) the particle positions at the start of the substep
    friction: jax.Array
    d_hat: jax.Array
    softness: jax.Array

    def _rigid(self):
        return sdf.Collider(self.shape, self.friction, self.d_hat, self.softness)

    def contact_query(self, cstate, x):
        return contact.RigidInterface.query(self._rigid(), cstate, x)

    def contact_query_particles(self, cstate, x, index):
        return contact.RigidInterface.query(self._rigid(), cstate, self.table[index])

    def contact_reaction(self, cstate, query, force):
        return contact.RigidInterface.reaction(self._rigid(), cstate, query, force)


@pytest.mark.parametrize("kind", ["particle", "forecast"])
@pytest.mark.parametrize("shards", [1, 2])
def test_particle_queries_get_global_indices(kind, shards):
    """contact_query_particles receives the global indices of the queried
    particles (the band buffer's subset; one shard's particles when sharded):
    looking the positions up by index gives the rigid result."""
    if shards > len(jax.local_devices()):
        pytest.skip("needs 2 local devices")
    model, s, cols, css = _momentum_scene()
    model = model.replace(particle_shards=shards)
    rigid = cols[1]
    mine = _IndexedCollider(rigid.shape, s.x, rigid.friction, rigid.d_hat, rigid.softness)
    cfg = contact.ContactConfig.create(kind, stiffness=5e4, band_capacity=0.5)
    s_r, (w_r,), _ = _step(model, s, (rigid,), css[1:], cfg)
    s_m, (w_m,), _ = _step(model, s, (mine,), css[1:], cfg)
    np.testing.assert_array_equal(np.asarray(s_m.v), np.asarray(s_r.v))
    np.testing.assert_array_equal(np.asarray(w_m), np.asarray(w_r))
    assert float(jnp.linalg.norm(w_r)) > 0


# ---------------------------------------------------------------------------
# no colliders: no contact code
# ---------------------------------------------------------------------------


@pytest.mark.parametrize("kind", MODELS)
def test_no_colliders_compiles_plain_mpm_step(kind):
    model, x = _block_model()
    s = mpm.init_state(model, jnp.asarray(x))
    cfg = contact.ContactConfig.create(kind)
    a = jax.make_jaxpr(lambda st: contact.step(model, st, (), (), cfg))(s)
    b = jax.make_jaxpr(lambda st: (mpm.step(model, st), ()))(s)
    assert str(a) == str(b)
    _, w, aux = jax.eval_shape(lambda st: contact.step_with_info(model, st, (), (), cfg), s)
    assert w == () and aux == {}


# ---------------------------------------------------------------------------
# config validation
# ---------------------------------------------------------------------------


@pytest.mark.parametrize("kw,field", [
    (dict(kind="mesh"), "kind"),
    (dict(solver="newton"), "solver"),
    (dict(iterations=0), "iterations"),
    (dict(alpha=0.0), "alpha"),
    (dict(alpha=-1.0), "alpha"),
    (dict(stiffness=-1.0), "stiffness"),
    (dict(band_capacity=1.5), "band_capacity"),
])
def test_config_validation(kw, field):
    with pytest.raises(ValueError, match=field):
        contact.ContactConfig.create(**kw)


def test_step_rejects_mismatched_states():
    model, x = _block_model()
    s = mpm.init_state(model, jnp.asarray(x))
    col = sdf.Collider.create(sdf.half_space(2), friction=0.0)
    with pytest.raises(ValueError, match="cstates"):
        contact.step(model, s, (col,), (), contact.ContactConfig.create())


def test_float32_in_float32_out():
    x, vol = mpm.sample_box((0.35, 0.30), (0.60, 0.45), 1 / 16, 2)
    model = mpm.make_model(dim=2, n_grid=16, dt=2e-4, materials=[dict(kind="elastic", E=2e3)],
                           particle_x=x, particle_vol=vol, dtype=jnp.float32)
    s = mpm.init_state(model, x, np.tile([0.0, -1.0], (len(x), 1)))
    col = sdf.Collider.create(sdf.half_space(2), friction=0.3)
    cs = sdf.ColliderState.create(jnp.asarray([0.5, 0.30], jnp.float32))
    for kind in MODELS:
        cfg = contact.ContactConfig.create(kind)
        # output dtypes are fixed at trace time: tracing (eval_shape) gives exactly those of a run
        s1, (w,) = jax.eval_shape(lambda st: contact.step(model, st, (col,), (cs,), cfg), s)
        assert s1.x.dtype == jnp.float32 and s1.v.dtype == jnp.float32 and w.dtype == jnp.float32


# ---------------------------------------------------------------------------
# reduced experiments (full versions: benchmarks/contact_*.py)
# ---------------------------------------------------------------------------


def _run_substeps(model, state, col, cs, cfg, n, observe):
    def sub(s, _):
        s, _ = contact.step(model, s, (col,), (cs,), cfg)
        return s, observe(s)

    return jax.jit(lambda s: jax.lax.scan(sub, s, None, length=n))(state)


# Reduced Table II: n_grid 64, wall 2 cells, 2 x 2 particles per cell, 40 frames
# of 4 substeps shaken at 2 m/s (the first reversal, at frame 25, included).  Penetration depth allowed for forecast (the
# one-step correction leaves particles a fraction of a cell inside).
RING_DEPTH_MAX = 0.25 / 64


def test_reduced_table2_forecast_keeps_the_liquid_in():
    n_grid, r, t, c = 64, 0.25, 2 / 64, np.array([0.5, 0.5])
    x, vol = mpm.sample_box(c - r, c + r, 1 / n_grid, 2)
    keep = (np.linalg.norm(x - c, axis=1) < r - 1 / 256) & (x[:, 1] < c[1])
    x, vol = x[keep], vol[keep]
    model = mpm.make_model(dim=2, n_grid=n_grid, dt=5e-4, materials=[dict(kind="liquid", E=5e4, nu=0.3, rho=1e3)],
                           particle_x=x, particle_vol=vol, cfl_limit=0.3)
    col = sdf.Collider.create(sdf.ring(r, t), friction=0.0)
    cfg = contact.ContactConfig.create("forecast", band_capacity=1.0)
    n_frames, substeps, period = 40, 4, 50

    def frame(carry, f):
        s, cs = carry
        sign = jnp.where(((f + period // 2) // period) % 2 == 0, 1.0, -1.0)
        cs = cs.replace(velocity=jnp.stack([2.0 * sign, 0.0]))

        def sub(cc, _):
            s, cs = cc
            s, _ = contact.step(model, s, (col,), (cs,), cfg)
            return (s, sdf.advance(cs, model.dt)), None

        (s, cs), _ = jax.lax.scan(sub, (s, cs), None, length=substeps)
        return (s, cs), jnp.max(jnp.linalg.norm(s.x - cs.position, axis=-1))

    cs0 = sdf.ColliderState.create(jnp.asarray(c))
    (s, cs), rmax = jax.jit(lambda s: jax.lax.scan(frame, (s, cs0), jnp.arange(n_frames)))(mpm.init_state(model, x))
    rr = np.linalg.norm(np.asarray(s.x) - np.asarray(cs.position), axis=1)
    assert np.all(np.isfinite(rr))
    assert int(np.sum(rr > r + t / 2)) == 0  # nothing escaped past the wall's mid-line
    assert float(np.max(rmax)) - r < RING_DEPTH_MAX  # and no particle ever went deeper


# What each contact model must do with the dropped block (figures measured at
# n_grid 64, dt 2e-4, float64): the lowest particle enters the band (it starts
# 1e-3 above it), the mass-averaged vertical velocity ends above -STOPPED_VY v0
# (free fall ends at -1.3 v0 and -1.15 v0) and no particle goes deeper than
# DROP_DEPTH_MAX below the plane (free fall: 0.13 and 0.058 below).  Measured
# deepest: forecast 2.7e-5 (liquid), grid 9.5e-4, particle 1.35e-2 (the
# stiffness-1e5 penalty lets the front row in by most of a cell, dx = 1/64).
STOPPED_VY = 0.1
DROP_DEPTH_MAX = {"forecast": 2.5e-4, "grid": 4e-3, "particle": 1 / 64}


def _drop(kind_material, cfg, n_steps=300, v0=2.0):
    """A block falling at v0 onto a frictionless plane 1e-3 above its band.
    Returns the largest upward mass-averaged velocity / v0, the largest relative
    gain of (kinetic + gravitational) energy, and the per-step mass-averaged
    vertical velocity / v0 and lowest particle height above the plane."""
    n_grid, dx, plane_y = 64, 1 / 64, 0.2
    y0 = plane_y + sdf.DEFAULT_D_HAT + 1e-3 - dx / 4
    x, vol = mpm.sample_box((0.4, y0), (0.6, y0 + 0.1), dx, 2)
    v = np.tile([0.0, -v0], (len(x), 1))
    model = mpm.make_model(dim=2, n_grid=n_grid, dt=2e-4, materials=[dict(kind=kind_material, E=2e5, nu=0.3, rho=1e3)],
                           particle_x=x, particle_vol=vol, particle_v=v, cfl_limit=0.3)
    col = sdf.Collider.create(sdf.half_space(2), friction=0.0)
    cs = sdf.ColliderState.create(jnp.asarray([0.5, plane_y]))
    m = mpm.particle_mass(model)

    def energy(s):
        return 0.5 * jnp.sum(m * jnp.sum(s.v**2, -1)) + 9.8 * jnp.sum(m * (s.x[:, 1] - plane_y))

    s0 = mpm.init_state(model, x, v)
    _, (vy, e, low) = _run_substeps(model, s0, col, cs, cfg, n_steps,
                                    lambda s: (jnp.sum(m * s.v[:, 1]) / jnp.sum(m), energy(s),
                                               jnp.min(s.x[:, 1]) - plane_y))
    vy = np.asarray(vy) / v0
    return float(np.max(vy)), float(np.max(np.asarray(e)) / float(energy(s0)) - 1.0), vy, np.asarray(low)


def _assert_stopped_above_plane(vy, low, model_name):
    assert low.min() <= sdf.DEFAULT_D_HAT, ("never reached the band", low.min())
    assert vy[-1] >= -STOPPED_VY, ("still falling", vy[-1])
    assert low.min() >= -DROP_DEPTH_MAX[model_name], ("went through the plane", low.min())


def test_reduced_rebound_forecast_liquid():
    ratio, gain, vy, low = _drop("liquid", contact.ContactConfig.create("forecast", band_capacity=1.0))
    _assert_stopped_above_plane(vy, low, "forecast")
    assert abs(vy[-1]) <= STOPPED_VY, vy[-1]  # stopped, not bounced
    assert ratio <= REBOUND_MAX, ratio
    assert gain <= ENERGY_GAIN_MAX, gain


@pytest.mark.parametrize("kind", ["grid", "particle"])
def test_reduced_rebound_models_add_no_energy(kind):
    _, gain, vy, low = _drop("elastic", contact.ContactConfig.create(kind, stiffness=1e5), n_steps=150)
    _assert_stopped_above_plane(vy, low, kind)
    assert gain <= ENERGY_GAIN_MAX, gain


def test_reduced_incline_follows_coulomb():
    theta, mu, dt = math.radians(30.0), 0.2, 2e-4
    p = np.array([0.5, 0.4])
    R = np.array([[math.cos(theta), -math.sin(theta)], [math.sin(theta), math.cos(theta)]])
    xl, vol = mpm.sample_box((0.10, sdf.DEFAULT_D_HAT + 5e-4), (0.20, sdf.DEFAULT_D_HAT + 5e-4 + 0.04), 1 / 64, 2)
    x = p + xl @ R.T
    model = mpm.make_model(dim=2, n_grid=64, dt=dt, materials=[dict(kind="elastic", E=5e4, nu=0.3, rho=1e3)],
                           particle_x=x, particle_vol=vol, cfl_limit=0.3)
    col = sdf.Collider.create(sdf.half_space(2), friction=mu)
    cs = sdf.ColliderState.create(jnp.asarray(p), jnp.asarray([theta]))
    e = -jnp.asarray(R[:, 0])
    m = mpm.particle_mass(model)
    _, v = _run_substeps(model, mpm.init_state(model, x), col, cs, contact.ContactConfig.create("forecast", band_capacity=1.0), 750,
                         lambda s: jnp.sum(m[:, None] * s.v * e) / jnp.sum(m))
    t = np.arange(1, 751) * dt
    sel = t >= 0.04
    a = np.polyfit(t[sel], np.asarray(v)[sel], 1)[0]
    a_ref = 9.8 * (math.sin(theta) - mu * math.cos(theta))
    assert abs(a / a_ref - 1.0) <= INCLINE_RTOL, (a, a_ref)


@pytest.mark.parametrize("kw, match", [
    (dict(alpha=float("nan")), "alpha: must be finite"),
    (dict(alpha=-1.0), "alpha"),
    (dict(stiffness=float("nan")), "stiffness: must be finite"),
    (dict(stiffness=float("inf")), "stiffness: must be finite"),
    (dict(stiffness=-1.0), "stiffness"),
])
def test_contact_config_rejects_non_finite_and_negative(kw, match):
    with pytest.raises(ValueError, match=match):
        contact.ContactConfig.create("forecast", **kw)
