"""Tests of softmac_jax.mpm: conservation, free fall, gradients, robustness,
validation, checkpointing and compilation reuse.

Every test shares a few compiled functions (module-level, keyed by the model's
static structure), so the suite compiles each substep formulation once:

* ``_fwd2``  float64 2D rollout of ``N_FD`` substeps on the five-blob scene;
* ``_fwd3``  float64 3D rollout of ``N_FD`` substeps on a mixed-material block;
* ``_grad2`` float64 2D gradient of a linear loss of the final state;
* ``_run32`` float32 2D value-and-gradient of up to ``T32`` substeps, with the
  number of active substeps a traced argument (steps past it are skipped by
  ``lax.cond``), shared by the float32 free-fall, 1,000-substep gradient,
  stress and hypothesis tests.

Scenes are tiny (2D: 24^2 grid, 180 particles; 3D: 16^3 grid, 216 particles)
and every scene of one kind has the same static structure (same grid, walls,
five material slots, five control groups), so new parameter values, positions,
velocities, dt or gravity never recompile.
"""

from __future__ import annotations

import dataclasses
import warnings

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from softmac_jax import mpm
from softmac_jax.mpm import Material

KINDS = tuple(Material)
N_KINDS = len(KINDS)

# --- tolerances -------------------------------------------------------------
# P2G sums n * 3^d products of O(1) terms: round-off ~ a few eps = 2.2e-16.
P2G_MASS_RTOL = 1e-14
P2G_MOMENTUM_RTOL = 1e-13
# Angular momentum (incl. the APIC affine term) over 100 substeps in float64:
# the brief's bound; the lead measured ~2e-14.
ANGULAR_RTOL = 1e-12
# Linear momentum over 100 substeps in float64 (round-off only), relative to
# sum m |v|.
LINEAR_RTOL = 1e-12
# Free-fall centre of mass vs the discrete recurrence, relative to |x_cm|:
# float64 round-off of 100 substeps; float32 ~ sqrt(T) eps accumulation.
FREEFALL_RTOL64 = 1e-12
FREEFALL_RTOL32 = 1e-5
# ... and what a coarse float32 empty-node threshold (1e-3 of a particle mass,
# the pitfalls.md value) allows: measured 2.7e-4 (fringe-node momentum dropped).
FREEFALL_RTOL32_DROPPED = 1e-3
FREEFALL_LAG32_MIN = 1e-4  # ... and that the lag shows (the default threshold: 6.9e-8)
# Gradients vs central finite differences, float64, relative to |FD|.
GRAD_RTOL = 1e-5
# Checkpointed vs plain reverse mode: same arithmetic, reordered by XLA only.
CHECKPOINT_RTOL = 1e-12

N_FD = 50  # substeps of the float64 rollouts (the brief asks >= 50)
T32 = 1000  # substeps of the float32 rollouts (steps past n_active are skipped)

# --- the shared 2D scene ----------------------------------------------------
N_GRID2 = 24
DX2 = 1.0 / N_GRID2
HALF = 0.0625  # blob half width: 3 cells, 6 x 6 particles
LOW_CENTRES = ((0.27, 0.21), (0.5, 0.21), (0.73, 0.21), (0.38, 0.52), (0.62, 0.52))
HIGH_CENTRES = ((0.27, 0.45), (0.5, 0.45), (0.73, 0.45), (0.38, 0.66), (0.62, 0.66))
WALLS2 = ("slip", "slip", "friction", "sticky")
BASE_MATERIALS = (
    dict(kind=Material.ELASTIC, E=5e3, nu=0.3, rho=1e3),
    dict(kind=Material.NEO_HOOKEAN, E=5e3, nu=0.3, rho=1e3),
    dict(kind=Material.PLASTIC, E=5e3, nu=0.3, rho=1e3, yield_stress=20.0),
    dict(kind=Material.LIQUID, E=5e3, nu=0.3, rho=1e3, viscosity=5.0),
    dict(kind=Material.SAND, E=5e3, nu=0.3, rho=1e3, friction_angle=30.0),
)


def _blobs(centres, jitter=0.3, seed=0):
    xs = [mpm.sample_box(np.subtract(c, HALF), np.add(c, HALF), DX2, 2, jitter=jitter, seed=seed + k)[0] for k, c in enumerate(centres)]
    blob = np.concatenate([np.full(len(x), k, np.int32) for k, x in enumerate(xs)])
    return np.concatenate(xs), blob


X_LOW, BLOB = _blobs(LOW_CENTRES)
X_HIGH, _ = _blobs(HIGH_CENTRES)
N2 = len(X_LOW)
VOL2 = (DX2 / 2) ** 2


def _velocities(x, blob, centres, seed=0, fall=-1.0, noise=0.5, spin=5.0):
    rng = np.random.default_rng(seed)
    c = np.asarray(centres)[blob]
    r = x - c
    v = noise * rng.normal(size=x.shape) + spin * np.stack([-r[:, 1], r[:, 0]], -1)
    v[:, 1] += fall
    return v


def _model2(materials=BASE_MATERIALS, x=X_LOW, material=BLOB, dt=1e-3, gravity=(0.0, -9.8), dtype=None, **kw):
    return mpm.make_model(
        dim=2, n_grid=N_GRID2, dt=dt, materials=list(materials), particle_x=x, particle_vol=VOL2,
        particle_material=material, particle_group=BLOB, n_groups=N_KINDS, walls=WALLS2,
        wall_friction=0.3, gravity=gravity, dtype=dtype, **kw,
    )


def _loss_weights(n, dim, seed, dtype=np.float64):
    rng = np.random.default_rng(seed)
    return dict(x=jnp.asarray(rng.normal(size=(n, dim)), dtype), v=jnp.asarray(rng.normal(size=(n, dim)), dtype),
                F=jnp.asarray(rng.normal(size=(n, dim, dim)), dtype))


def _loss(state, w):
    """Linear functional of the final state (all of x, v, F enter)."""
    return jnp.sum(w["x"] * state.x) + 0.1 * jnp.sum(w["v"] * state.v) + jnp.sum(w["F"] * state.F)


def _with(state, F=None):
    return state if F is None else state.replace(F=F)


def _with_materials(model, materials):
    """The model with new material parameters (the rest of its Params unchanged)."""
    return mpm.apply_params(model, mpm.get_params(model).replace(materials=materials))


# --- compiled functions shared by all tests ---------------------------------


@jax.jit
def _fwd2(model, state, actions):
    return mpm.rollout(model, state, actions)[0]


@jax.jit
def _fwd3(model, state):
    return mpm.rollout(model, state, n_steps=N_FD)[0]


def _loss2(params, v0, actions, model, x0, w):
    model = mpm.apply_params(model, params)
    return _loss(mpm.rollout(model, mpm.init_state(model, x0, v0), actions)[0], w)


_grad2 = jax.jit(jax.grad(_loss2, argnums=(0, 1, 2)))


def _masked_rollout(model, state, actions, n_active):
    """mpm.step for the first n_active of actions.shape[0] substeps; also
    returns the centre of mass after every substep."""
    m = mpm.particle_mass(model)

    def body(s, inp):
        i, a = inp
        s = jax.lax.cond(i < n_active, lambda s: mpm.step(model, s, a), lambda s: s, s)
        return s, jnp.sum(m[:, None] * s.x, 0) / jnp.sum(m)

    return jax.lax.scan(body, state, (jnp.arange(actions.shape[0]), actions))


def _loss32(params, v0, actions, model, x0, F0, w, n_active):
    model = _with_materials(model, params)
    state = _with(mpm.init_state(model, x0, v0), F0)
    final, com = _masked_rollout(model, state, actions, n_active)
    return _loss(final, w), (final, com)


_run32 = jax.jit(jax.value_and_grad(_loss32, argnums=(0, 1, 2), has_aux=True))
# The forward alone (final state, centre of mass per substep), for a test that
# needs no gradient on a model whose static structure differs from _run32's.
_fwd32 = jax.jit(_masked_rollout)


def _run_f32(model, x0, v0, n_active, F0=None, actions=None, seed=0):
    """Float32 run through the shared compiled function: ((loss, (final, com)), grads)."""
    f32 = jnp.float32
    actions = jnp.zeros((T32, N_KINDS, 2), f32) if actions is None else jnp.asarray(actions, f32)
    F0 = jnp.broadcast_to(jnp.eye(2, dtype=f32), (N2, 2, 2)) if F0 is None else jnp.asarray(F0, f32)
    w = _loss_weights(N2, 2, seed, np.float32)
    return _run32(model.materials, jnp.asarray(v0, f32), actions, model, jnp.asarray(x0, f32), F0, w, jnp.int32(n_active))


def _finite(tree):
    return all(bool(jnp.all(jnp.isfinite(a))) for a in jax.tree.leaves(tree) if jnp.issubdtype(a.dtype, jnp.floating))


# --- 3D scene ---------------------------------------------------------------
N_GRID3 = 16
DX3 = 1.0 / N_GRID3


def _scene3(seed=0, gravity=(0.0, 0.0, 0.0)):
    x, vol = mpm.sample_box([0.4] * 3, [0.6] * 3, DX3, 2, jitter=0.5, seed=seed)
    rng = np.random.default_rng(seed)
    mat = rng.permutation(len(x)) % N_KINDS
    v = 0.3 * rng.normal(size=x.shape)
    model = mpm.make_model(dim=3, n_grid=N_GRID3, dt=2e-4, materials=[dict(kind=k, E=1e3) for k in KINDS],
                           particle_x=x, particle_vol=vol, particle_material=mat, gravity=gravity, particle_v=v)
    return model, mpm.init_state(model, x, v)


# ===========================================================================
# Conservation
# ===========================================================================


def _random_particle_state(model, x, seed):
    """Positions x with random v, C and F."""
    rng = np.random.default_rng(seed)
    n, d = model.n_particles, model.dim
    s = mpm.init_state(model, x, rng.normal(size=(n, d)))
    return s.replace(C=jnp.asarray(rng.normal(size=(n, d, d))), F=jnp.asarray(np.eye(d) + 0.2 * rng.normal(size=(n, d, d))))


@jax.jit
def _p2g_totals(model, state, tau, impulse):
    """(grid mass, grid momentum, grid angular momentum about the origin)."""
    grid = mpm.p2g(model, state, mpm.stencil(model, state.x), tau, impulse)
    xi = mpm.node_position(model)
    d = model.dim
    gp = grid[:, :d]
    if d == 2:
        L = jnp.sum(xi[:, 0] * gp[:, 1] - xi[:, 1] * gp[:, 0])
    else:
        L = jnp.sum(jnp.cross(xi, gp), 0)
    return jnp.sum(grid[:, d]), jnp.sum(gp, 0), L


@pytest.mark.parametrize("dim", (2, 3))
def test_p2g_conserves_mass_momentum_and_angular_momentum(dim):
    """Grid totals after P2G equal the particle totals: mass, momentum (+ the
    impulse) and angular momentum incl. the APIC affine term (the MLS stress
    term adds no net force and, tau being symmetric, no torque)."""
    if dim == 2:
        model, x = _model2(material=np.arange(N2) % N_KINDS), X_LOW
    else:
        model, s3 = _scene3()
        x = np.asarray(s3.x)
    rng = np.random.default_rng(1)
    state = _random_particle_state(model, x, 2)
    tau = rng.normal(size=(model.n_particles, dim, dim)) * 1e3
    tau = jnp.asarray(tau + np.swapaxes(tau, -1, -2))
    imp = rng.normal(size=(model.n_particles, dim)) * 1e-4
    gm, gp, L_grid = _p2g_totals(model, state, tau, jnp.asarray(imp))
    m = np.asarray(mpm.particle_mass(model))
    xs, vs = np.asarray(state.x), np.asarray(state.v)
    assert abs(float(gm) - m.sum()) <= P2G_MASS_RTOL * m.sum()
    p_ref = np.sum(m[:, None] * vs, 0) + imp.sum(0)
    scale = float(np.sum(m * np.linalg.norm(vs, axis=-1)))
    assert np.max(np.abs(np.asarray(gp) - p_ref)) <= P2G_MOMENTUM_RTOL * scale
    if dim == 2:
        L_imp = np.sum(xs[:, 0] * imp[:, 1] - xs[:, 1] * imp[:, 0])
    else:
        L_imp = np.sum(np.cross(xs, imp), 0)
    L_ref = np.asarray(mpm.angular_momentum(model, state)) + L_imp
    assert np.max(np.abs(np.asarray(L_grid) - L_ref)) <= P2G_MOMENTUM_RTOL * scale


def _conservation_errors(model, state, run, n_chunks):
    L0, P0 = mpm.angular_momentum(model, state), mpm.momentum(model, state)
    s = state
    for _ in range(n_chunks):
        s = run(s)
    m = mpm.particle_mass(model)
    r = np.asarray(state.x - jnp.sum(m[:, None] * state.x, 0) / jnp.sum(m))
    L_scale = float(np.sum(np.asarray(m) * np.linalg.norm(r, axis=-1) * np.linalg.norm(np.asarray(state.v), axis=-1)))
    P_scale = float(jnp.sum(m * jnp.linalg.norm(state.v, axis=-1)))
    eL = float(jnp.max(jnp.abs(mpm.angular_momentum(model, s) - L0))) / L_scale
    eP = float(jnp.max(jnp.abs(mpm.momentum(model, s) - P0))) / P_scale
    return s, eL, eP


def _assert_away_from_walls(model, s):
    """No particle's stencil reached the wall band (so walls did not act)."""
    xg = (np.asarray(s.x) - np.asarray(model.origin)) / model.dx
    base = np.floor(xg - 0.5)
    assert base.min() >= model.bound and (base + 2).max() < np.min(model.n_grid) - model.bound


def test_momentum_conservation_2d():
    """All five materials (mixed in every blob), jittered, random velocities and
    spins, no gravity: linear and angular momentum (with the affine term)
    conserved over 100 substeps.  The blobs' stencils stay off the wall band."""
    x, _ = _blobs(HIGH_CENTRES[:3] + ((0.38, 0.25), (0.62, 0.25)), jitter=0.5, seed=3)
    mat = np.random.default_rng(0).permutation(N2) % N_KINDS
    v = _velocities(x, BLOB, HIGH_CENTRES, seed=4, fall=0.0, noise=0.3, spin=2.0)
    model = _model2(x=x, material=mat, gravity=(0.0, 0.0), particle_v=v)
    acts = jnp.zeros((N_FD, N_KINDS, 2))
    s, eL, eP = _conservation_errors(model, mpm.init_state(model, x, v), lambda s: _fwd2(model, s, acts), 100 // N_FD)
    _assert_away_from_walls(model, s)
    assert mpm.check_state(model, s)["finite"]
    assert eL <= ANGULAR_RTOL, eL
    assert eP <= LINEAR_RTOL, eP


def test_momentum_conservation_3d():
    model, state = _scene3()
    s, eL, eP = _conservation_errors(model, state, lambda s: _fwd3(model, s), 100 // N_FD)
    _assert_away_from_walls(model, s)
    assert eL <= ANGULAR_RTOL, eL
    assert eP <= LINEAR_RTOL, eP


# ===========================================================================
# Free fall
# ===========================================================================


def _recurrence(x0, v0, g, dt, n):
    """Symplectic Euler: v_k = v_{k-1} + g dt, x_k = x_{k-1} + dt v_k, so
    x_n = x0 + n dt v0 + g dt^2 n (n + 1) / 2."""
    return x0 + n * dt * v0 + g * dt * dt * n * (n + 1) / 2.0


def _check_freefall(model, state, s, n, rtol):
    m = np.asarray(mpm.particle_mass(model), np.float64)
    com = lambda x: np.sum(m[:, None] * np.asarray(x, np.float64), 0) / m.sum()  # noqa: E731
    vcm0 = np.sum(m[:, None] * np.asarray(state.v, np.float64), 0) / m.sum()
    dt, g = float(model.dt), np.asarray(model.gravity, np.float64)
    x0 = com(state.x)
    ref = _recurrence(x0, vcm0, g, dt, n)
    got = com(s.x)
    err = np.max(np.abs(got - ref)) / np.max(np.abs(got))
    assert err <= rtol, err
    # (The recurrence is the continuous x0 + v0 t + g t^2 / 2 plus g dt t / 2: the
    # check above is the check against the continuous motion with that offset.)
    return err, got - ref


def test_free_fall_matches_symplectic_euler_2d():
    x = X_HIGH
    v = _velocities(x, BLOB, HIGH_CENTRES, seed=5, fall=0.0, noise=0.2, spin=2.0)
    model = _model2(x=x, material=np.arange(N2) % N_KINDS, particle_v=v)
    state = mpm.init_state(model, x, v)
    s = state
    acts = jnp.zeros((N_FD, N_KINDS, 2))
    for _ in range(2):
        s = _fwd2(model, s, acts)
    _assert_away_from_walls(model, s)
    _check_freefall(model, state, s, 2 * N_FD, FREEFALL_RTOL64)


def test_free_fall_matches_symplectic_euler_3d():
    model, state = _scene3(seed=1, gravity=(0.0, -9.8, 0.0))
    s = _fwd3(model, _fwd3(model, state))
    _assert_away_from_walls(model, s)
    _check_freefall(model, state, s, 2 * N_FD, FREEFALL_RTOL64)


@pytest.fixture(scope="module")
def freefall32():
    """1,000 float32 substeps (dt = 1e-4) of the five blobs in free fall."""
    x = X_HIGH
    v = _velocities(x, BLOB, HIGH_CENTRES, seed=6, fall=0.0, noise=0.05, spin=1.0)
    model = _model2(x=x, material=np.arange(N2) % N_KINDS, dt=1e-4, dtype=np.float32)
    (_, (final, com)), _ = _run_f32(model, x, v, T32)
    assert final.x.dtype == jnp.float32 and com.dtype == jnp.float32
    _assert_away_from_walls(model, final)
    return model, mpm.init_state(model, x, v), final


def test_free_fall_float32_coarse_threshold(freefall32):
    """With a coarse float32 empty-node threshold (1e-3 of the mean particle
    mass) fringe nodes lose their momentum and gravity: the centre of mass lags
    the recurrence (falls less) by ~3e-4 relative, where the default threshold
    gives 7e-8 (test_free_fall_float32_recurrence)."""
    model, s0, _ = freefall32
    model = model.replace(empty_mass_ratio=1e-3)  # static: a new compilation, forward only
    final, _ = _fwd32(model, s0, jnp.zeros((T32, N_KINDS, 2), jnp.float32), jnp.int32(T32))
    assert final.x.dtype == jnp.float32
    err, lag = _check_freefall(model, s0, final, T32, FREEFALL_RTOL32_DROPPED)
    assert err >= FREEFALL_LAG32_MIN, err  # the lag is there ...
    assert lag[1] > 0, lag  # ... and the centre of mass is above the recurrence (gravity lost)


def test_free_fall_float32_recurrence(freefall32):
    """The brief's bound: float32 centre of mass within 1e-5 of the recurrence
    (default float32 threshold 1e-6; measured 6.9e-8)."""
    _check_freefall(*freefall32, T32, FREEFALL_RTOL32)


# ===========================================================================
# Gradients vs central finite differences (float64, 50 substeps)
# ===========================================================================

# Step of the central differences (relative for parameters; absolute, along O(1)
# random directions, for v0 [m/s] and forces [N]).  The loss is O(30) and its
# derivatives 1e-4..1, so round-off (~eps |L| / h) dominates below h ~ 1e-5;
# at 1e-4 the measured FD-vs-autodiff error is <= 3.4e-8 for every material.
FD_H = 1e-4


@pytest.fixture(scope="module")
def grad_scene():
    model = _model2()
    v0 = jnp.asarray(_velocities(X_LOW, BLOB, LOW_CENTRES))
    rng = np.random.default_rng(11)
    acts = jnp.asarray(rng.normal(size=(N_FD, N_KINDS, 2)))  # force per particle [N] ~ 25 % of its weight (4.2 N)
    w = _loss_weights(N2, 2, 12)
    x0 = jnp.asarray(X_LOW)
    g_params, g_v0, g_acts = _grad2(mpm.get_params(model), v0, acts, model, x0, w)

    def loss(params=None, v=None, a=None):
        mdl = mpm.apply_params(model, mpm.get_params(model) if params is None else params)
        s = mpm.init_state(mdl, x0, v0 if v is None else v)
        return float(_loss(_fwd2(mdl, s, acts if a is None else a), w))

    return dict(model=model, v0=v0, acts=acts, grads=(g_params, g_v0, g_acts), loss=loss)


def _central(f, h):
    return (f(h) - f(-h)) / (2.0 * h)


def _assert_grad(ad, fd, what):
    assert np.isfinite(ad) and np.isfinite(fd), what
    assert abs(fd) > 1e-8, f"{what}: derivative too small to test ({fd})"
    assert abs(ad - fd) <= GRAD_RTOL * abs(fd), f"{what}: autodiff {ad:.10g} vs FD {fd:.10g} (rel {abs(ad - fd) / abs(fd):.2e})"


PARAM_OF = {Material.PLASTIC: "yield_stress", Material.SAND: "friction_angle", Material.LIQUID: "viscosity"}


@pytest.mark.parametrize("kind", KINDS, ids=[k.name.lower() for k in KINDS])
def test_gradient_vs_fd(grad_scene, kind):
    """Directional derivatives w.r.t. the blob's initial velocities, its E (and
    yield stress / friction angle / viscosity) and its control forces."""
    k = int(kind)
    g_params, g_v0, g_acts = grad_scene["grads"]
    loss, v0, acts, model = grad_scene["loss"], grad_scene["v0"], grad_scene["acts"], grad_scene["model"]
    rng = np.random.default_rng(100 + k)
    mask = jnp.asarray(BLOB == k)[:, None]
    dv = jnp.where(mask, jnp.asarray(rng.normal(size=v0.shape)), 0.0)
    _assert_grad(float(jnp.sum(g_v0 * dv)), _central(lambda h: loss(v=v0 + h * dv), FD_H), f"{kind.name} v0")
    da = jnp.zeros_like(acts).at[:, k].set(jnp.asarray(rng.normal(size=(N_FD, 2))))
    _assert_grad(float(jnp.sum(g_acts * da)), _central(lambda h: loss(a=acts + h * da), FD_H), f"{kind.name} action")
    for name in ("E",) + ((PARAM_OF[kind],) if kind in PARAM_OF else ()):
        val = float(getattr(model.materials, name)[k])
        unit = jnp.zeros(N_KINDS).at[k].set(val)  # relative perturbation of the slot

        def f(h, name=name, unit=unit):
            mats = model.materials.replace(**{name: getattr(model.materials, name) + h * unit})
            return loss(params=mpm.get_params(model).replace(materials=mats))

        _assert_grad(float(getattr(g_params.materials, name)[k] * val), _central(f, FD_H), f"{kind.name} {name}")


# Every group of mpm.Params (materials, dt, gravity, particle volumes, wall
# friction): per component, central differences with a relative step
# PARAMS_FD_REL, at which no particle changes cell anywhere in the rollout
# (checked: the stencil base of every particle at every substep is the same
# at +h and -h as at the nominal parameters).  Measured FD-vs-autodiff error at
# 1e-4: <= 1.4e-7 relative (float64).
PARAMS_FD_REL = 1e-4
PARAM_GROUP_COMPONENTS = (
    [(f"materials.{name}", k) for k in range(N_KINDS) for name in ("E", "nu", "rho")]
    + [("materials.yield_stress", int(Material.PLASTIC)), ("materials.friction_angle", int(Material.SAND)),
       ("materials.viscosity", int(Material.LIQUID))]
    + [("dt", None), ("gravity", 0), ("gravity", 1), ("wall_friction", None)]
    # the lowest particle of each blob (the ones that reach the friction floor)
    + [("particle_vol", int(np.argmin(np.where(BLOB == k, X_LOW[:, 1], np.inf)))) for k in range(N_KINDS)]
)


def _get_path(tree, path):
    for name in path.split("."):
        tree = getattr(tree, name)
    return tree


def _set_path(tree, path, value):
    head, _, rest = path.partition(".")
    return tree.replace(**{head: _set_path(getattr(tree, head), rest, value) if rest else value})


@pytest.mark.parametrize("group", ["materials", "dt", "gravity", "wall_friction", "particle_vol"])
def test_params_gradient_vs_fd(grad_scene, group):
    """d loss / d mpm.Params, each component of each parameter group."""
    model, v0, acts = grad_scene["model"], grad_scene["v0"], grad_scene["acts"]
    g_params = grad_scene["grads"][0]
    assert isinstance(g_params, mpm.Params)
    p0 = mpm.get_params(model)
    x0 = jnp.asarray(X_LOW)
    w = _loss_weights(N2, 2, 12)
    _, bases0 = _fwd_bases(p0, model, x0, v0, acts, w)
    for path, i in [c for c in PARAM_GROUP_COMPONENTS if c[0].split(".")[0] == group]:
        val = _get_path(p0, path)
        ref = float(val if i is None else val[i]) or float(jnp.linalg.norm(p0.gravity))  # gravity[0] = 0
        h = PARAMS_FD_REL * abs(ref)
        e = jnp.ones(()) if i is None else jnp.zeros(val.shape).at[i].set(1.0)
        (fp, bp), (fm, bm) = (_fwd_bases(_set_path(p0, path, val + sgn * h * e), model, x0, v0, acts, w)
                              for sgn in (1.0, -1.0))
        assert bool(jnp.all(bp == bases0)) and bool(jnp.all(bm == bases0)), f"{path}[{i}]: a particle changed cell"
        gi = _get_path(g_params, path)
        _assert_grad(float(gi if i is None else gi[i]), (float(fp) - float(fm)) / (2 * h), f"{path}[{i}]")


@jax.jit
def _fwd_bases(params, model, x0, v0, actions, w):
    """Loss of the _grad2 rollout and every particle's stencil base after every substep."""
    model = mpm.apply_params(model, params)
    final, bases = mpm.rollout(model, mpm.init_state(model, x0, v0), actions,
                               observe=lambda s: mpm.stencil(model, s.x).base)
    return _loss(final, w), bases


def test_apply_params_checks_shapes_and_type():
    model = _model2()
    p = mpm.get_params(model)
    assert mpm.apply_params(model, p).materials.E.shape == (N_KINDS,)
    bad = {"materials.E": jnp.zeros(N_KINDS + 1), "dt": jnp.zeros(1), "gravity": jnp.zeros(3),
           "particle_vol": jnp.zeros(N2 - 1), "wall_friction": jnp.zeros(2)}
    for path, value in bad.items():
        with pytest.raises(ValueError, match=f"params.{path}"):
            mpm.apply_params(model, _set_path(p, path, value))
    with pytest.raises(TypeError, match="params"):
        mpm.apply_params(model, model.materials)
    # the leaves follow the model's dtype
    m32 = _model2(dtype=np.float32)
    assert mpm.apply_params(m32, mpm.get_params(model)).dt.dtype == jnp.float32


# ===========================================================================
# Float32: 1,000-substep gradients, stress, hypothesis scenes
# ===========================================================================


def test_float32_gradient_1000_substeps_finite():
    model = _model2(dtype=np.float32)
    v = _velocities(X_LOW, BLOB, LOW_CENTRES, seed=7)
    acts = np.random.default_rng(8).normal(size=(T32, N_KINDS, 2))  # [N] per particle
    (val, (final, _)), grads = _run_f32(model, X_LOW, v, T32, actions=acts)
    assert final.x.dtype == jnp.float32
    assert _finite(final) and _finite(grads) and np.isfinite(float(val))
    assert np.all((np.asarray(final.x) > 0) & (np.asarray(final.x) < 1))  # still on the grid
    assert all(float(jnp.max(jnp.abs(g))) > 0 for g in (grads[1], grads[2]))


def _cfl_materials(c_frac=0.999, dt=1e-3, nu=0.3, rho=1e3):
    """Materials whose wave speed puts c dt / dx at c_frac * 0.5 (the CFL limit)."""
    c = c_frac * 0.5 * DX2 / dt
    mats = []
    for spec in BASE_MATERIALS:
        spec = dict(spec, nu=nu, rho=rho)
        if spec["kind"] == Material.LIQUID:  # c^2 = lam / rho
            E = rho * c * c * (1 + nu) * (1 - 2 * nu) / nu
        else:  # c^2 = (lam + 2 mu) / rho
            E = rho * c * c * (1 + nu) * (1 - 2 * nu) / (1 - nu)
        mats.append(dict(spec, E=E))
    return mats


@pytest.mark.parametrize("case", ["impact", "compression"])
def test_stress_cfl_limit(case):
    """Every material (one blob each), float32, wave speed at the CFL limit
    (c dt/dx = 0.5), 300 substeps: an impact into the floor and the walls at
    |v| dt/dx = 0.5, or an initial compression to J = 0.09 (F = 0.3 I) pushed
    into the floor by control forces of 50 g."""
    dt = 1e-3
    mats = _cfl_materials(dt=dt)
    x = X_LOW
    F0 = None
    acts = None
    if case == "impact":
        speed = 0.999 * 0.5 * DX2 / dt
        direction = np.asarray([[0.0, -1.0], [-0.6, -0.8], [0.6, -0.8], [-0.8, -0.6], [0.8, -0.6]])[BLOB]
        v = speed * direction
    else:
        v = np.zeros_like(x)
        F0 = np.broadcast_to(0.3 * np.eye(2), (N2, 2, 2))
        acts = np.zeros((T32, N_KINDS, 2))
        acts[:, :, 1] = -50.0 * 1e3 * VOL2 * 9.8  # 50 g on every particle, into the floor
    model = _model2(materials=mats, x=x, dt=dt, particle_v=v, dtype=np.float32)
    for spec in mats:  # really at the limit: c from the bulk and shear moduli K, G
        E, nu, rho = spec["E"], spec["nu"], spec["rho"]
        K, G = E / (3 * (1 - 2 * nu)), E / (2 * (1 + nu))
        c = np.sqrt((K - 2 * G / 3 if spec["kind"] == Material.LIQUID else K + 4 * G / 3) / rho)
        assert 0.49 < c * dt / DX2 <= 0.5
        assert mpm.wave_speed(spec["kind"], E, nu, rho) == pytest.approx(c, rel=1e-12)
    with pytest.raises(ValueError, match="dt: CFL number"):  # make_model's own CFL check agrees
        _model2(materials=mats, x=x, dt=1.02 * dt, dtype=np.float32)
    (val, (final, _)), grads = _run_f32(model, x, v, 300, F0=F0, actions=acts)
    rep = mpm.check_state(model, final)
    assert rep["finite"], rep
    assert _finite(grads) and np.isfinite(float(val))


@settings(max_examples=6, deadline=None, derandomize=True, database=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
@given(
    logE=st.floats(3.0, 5.0), nu=st.floats(-0.3, 0.45), logrho=st.floats(2.5, 3.5),
    log_yield=st.floats(1.0, 3.0), phi=st.floats(15.0, 45.0), visc=st.floats(0.0, 10.0),
    cfl=st.floats(0.05, 0.5), speed=st.floats(0.0, 0.45), seed=st.integers(0, 2**16),
)
def test_hypothesis_scenes_finite(logE, nu, logrho, log_yield, phi, visc, cfl, speed, seed):
    """Random valid scenes: 500 float32 substeps, finite state and gradient."""
    rng = np.random.default_rng(seed)
    # A liquid (mu = 0) needs lam > 0, i.e. nu > 0 (make_model rejects nu <= 0 for it).
    mats = [dict(spec, E=10**logE * rng.uniform(0.5, 2.0), nu=nu if spec["kind"] != Material.LIQUID else max(nu, 0.05),
                 rho=10**logrho, yield_stress=10**log_yield, friction_angle=phi, viscosity=visc)
            for spec in BASE_MATERIALS]
    c = max(mpm.wave_speed(m["kind"], m["E"], m["nu"], m["rho"]) for m in mats)
    dt = min(cfl * DX2 / c, 2e-3)
    v = _velocities(X_LOW, BLOB, LOW_CENTRES, seed=seed, fall=0.0, noise=1.0, spin=0.0)
    v = v / np.max(np.linalg.norm(v, axis=-1)) * speed * DX2 / dt
    model = _model2(materials=mats, dt=dt, particle_v=v, dtype=np.float32)
    acts = rng.normal(size=(T32, N_KINDS, 2)) * 10**logrho * VOL2 * 9.8  # ~ particle weights [N]
    (val, (final, _)), grads = _run_f32(model, X_LOW, v, 500, actions=acts, seed=seed % 7)
    assert mpm.check_state(model, final)["finite"]
    assert _finite(grads) and np.isfinite(float(val))


# ===========================================================================
# Sparse particles on a fine grid (float32)
# ===========================================================================

N_SPARSE = 6  # substeps (128^3 float32 fwd+bwd is ~1 s per substep here)


def _sparse_scene(empty_mass_ratio=None):
    n = 128
    dx = 1.0 / n
    x, vol = mpm.sample_box([0.47, 0.5, 0.47], [0.53, 0.56, 0.53], dx, 2, jitter=0.4, seed=3)
    model = mpm.make_model(dim=3, n_grid=n, dt=2e-4, materials=[dict(kind=Material.NEO_HOOKEAN, E=1e4)],
                           particle_x=x, particle_vol=vol, dtype=np.float32)
    if empty_mass_ratio is not None:
        model = model.replace(empty_mass_ratio=empty_mass_ratio)
    v = np.random.default_rng(3).normal(size=x.shape) * 0.5
    return model, jnp.asarray(x, jnp.float32), jnp.asarray(v, jnp.float32)


def _sparse_loss(v0, model, x0):
    s = mpm.rollout(model, mpm.init_state(model, x0, v0), n_steps=N_SPARSE, checkpoint="step")[0]
    return jnp.sum(s.x**2) + jnp.sum(s.v**2)


_sparse_grad = jax.jit(jax.grad(_sparse_loss))


def test_float32_gradient_finite_sparse_128():
    """A 7.7-cell block (3,375 particles) on a 128^3 grid, float32: the default
    empty-node threshold (1e-6 of the mean particle mass) keeps gradients finite.
    Measured on this scene: with empty_mass_ratio = 0 (any node with mass > 0
    active) every gradient entry is NaN already after this test's N_SPARSE = 6
    substeps (and after 10); 1e-12 and 1e-6 stay finite (40 substeps at 1e-12)."""
    model, x, v = _sparse_scene()
    g = _sparse_grad(v, model, x)
    assert g.dtype == jnp.float32
    assert _finite(g) and float(jnp.max(jnp.abs(g))) > 0


# ===========================================================================
# Checkpoint policies and compilation reuse
# ===========================================================================

N_CK = 20  # substeps: K = 3 leaves a remainder segment (6 x 3 + 2); sqrt: 4 x 5
CK_POLICIES = ("none", "step", 3, "sqrt")


def _ck_scene(E=3e3):
    """Neo-Hookean block (no SVD: cheap to compile four times), two control groups."""
    x, vol = mpm.sample_box([0.35, 0.35], [0.6, 0.55], 1.0 / 16, 2, jitter=0.3, seed=5)
    grp = (x[:, 0] > 0.47).astype(np.int32)
    model = mpm.make_model(dim=2, n_grid=16, dt=1e-3, particle_x=x, particle_vol=vol,
                           materials=[dict(kind=Material.NEO_HOOKEAN, E=E)], particle_group=grp, n_groups=2)
    v = np.random.default_rng(5).normal(size=x.shape) * 0.5
    acts = np.random.default_rng(6).normal(size=(N_CK, 2, 2)) * 1e-3
    return model, jnp.asarray(x), jnp.asarray(v), jnp.asarray(acts)


# One trace per checkpoint policy, whatever the values (a retrace raises).
@chex.assert_max_traces(n=len(CK_POLICIES))
def _ck_loss(params, v0, acts, model, x0, policy):
    model = _with_materials(model, params)
    s = mpm.rollout(model, mpm.init_state(model, x0, v0), acts, checkpoint=policy)[0]
    return jnp.sum(s.x**2) + jnp.sum(s.v * s.v) + jnp.sum(s.F)


_ck_grad = jax.jit(jax.grad(_ck_loss, argnums=(0, 1, 2)), static_argnames="policy")


@pytest.fixture(scope="module")
def ck_reference():
    model, x, v, acts = _ck_scene()
    return (model, x, v, acts), _ck_grad(model.materials, v, acts, model, x, policy="none")


@pytest.mark.parametrize("policy", CK_POLICIES[1:])
def test_checkpoint_policies_agree(ck_reference, policy):
    (model, x, v, acts), ref = ck_reference
    got = _ck_grad(model.materials, v, acts, model, x, policy=policy)
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(ref)):
        scale = float(jnp.max(jnp.abs(b)))
        assert float(jnp.max(jnp.abs(a - b))) <= CHECKPOINT_RTOL * max(scale, 1e-30), policy


def test_second_call_does_not_recompile(ck_reference):
    """New values of every dynamic leaf (params, velocities, actions, dt, a
    model rebuilt by make_model) reuse the compiled gradient."""
    (model, x, v, acts), _ = ck_reference
    _ck_grad(model.materials, v, acts, model, x, policy="none")  # compiled by the fixture
    cache_before = _ck_grad._cache_size()
    model2, x2, v2, acts2 = _ck_scene(E=4e3)
    model2 = model2.replace(dt=model2.dt * 0.5)
    with jax.log_compiles(True):
        g = _ck_grad(model2.materials, 2 * v2, -acts2, model2, x2, policy="none")
        g = _ck_grad(model.materials.replace(E=model.materials.E * 1.1), v, acts, model, x + 1e-3, policy="none")
    assert _finite(g)
    assert _ck_grad._cache_size() == cache_before


@pytest.mark.parametrize("dim", [2, 3])
def test_hand_written_transfer_vjps_match_autodiff(dim):
    """The custom VJPs of the window P2G and of G2P equal plain autodiff (the
    "scatter" P2G, and G2P written with per-offset row gathers) to round-off,
    w.r.t. positions, velocities, C and stress (float64)."""
    n_grid = 12
    dx = 1.0 / n_grid
    rng = np.random.default_rng(dim)
    x, vol = mpm.sample_box([0.3] * dim, [0.55] * dim, dx, per_cell_axis=2, jitter=0.3)
    model = mpm.make_model(dim=dim, n_grid=n_grid, dt=1e-4, materials=[dict(kind="elastic", E=1e3, nu=0.3, rho=1e3)],
                           particle_x=x, particle_vol=vol, walls="slip", bound=2)
    n = len(x)
    v = jnp.asarray(rng.normal(size=(n, dim)))
    C = jnp.asarray(rng.normal(size=(n, dim, dim)))
    tau = jnp.asarray(rng.normal(size=(n, dim, dim)) * 10.0)
    Wg = jnp.asarray(rng.normal(size=(model.n_nodes, dim + 1)))
    xj = jnp.asarray(x)

    def p2g_loss(x, v, C, tau, mode):
        m = model.replace(p2g_mode=mode)
        st = mpm.stencil(m, x)
        state = mpm.State(x=x, v=v, F=jnp.broadcast_to(jnp.eye(dim), C.shape), C=C)
        return jnp.sum(Wg * mpm.p2g(m, state, st, tau))

    gv = jnp.asarray(rng.normal(size=(model.n_nodes, dim)))
    Wv = jnp.asarray(rng.normal(size=(n, dim)))
    WC = jnp.asarray(rng.normal(size=(n, dim, dim)))

    def g2p_ref(x, gv):
        st = mpm.stencil(model, x)
        v_p, B = None, None
        for idx, w, dpos in mpm._node_terms(model, st):
            wv = w[:, None] * gv[idx]
            v_p = wv if v_p is None else v_p + wv
            o = wv[:, :, None] * dpos[:, None, :]
            B = o if B is None else B + o
        return v_p, B * (4.0 / dx**2)

    def g2p_new(x, gv):
        return mpm.g2p_velocity(model, mpm.stencil(model, x), gv)

    def g2p_value_and_grad(fn, x, gv):
        # (v_p, B) and the gradient of sum(Wv v_p) + sum(WC B) w.r.t. (x, gv)
        out, pullback = jax.vjp(fn, x, gv)
        return out, pullback((Wv, WC))

    @jax.jit
    def everything(x, v, C, tau, gv):  # one compilation for all the comparisons below
        p2g = jax.grad(p2g_loss, argnums=(0, 1, 2, 3))
        return (p2g(x, v, C, tau, "window"), p2g(x, v, C, tau, "scatter"),
                g2p_value_and_grad(g2p_new, x, gv), g2p_value_and_grad(g2p_ref, x, gv))

    ga, gb, (out_new, ga2), (out_ref, gb2) = everything(xj, v, C, tau, gv)
    for a, b in zip(ga, gb):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-10, atol=1e-10 * float(jnp.abs(b).max()))
    for a, b in zip(out_new, out_ref):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-12, atol=1e-12 * float(jnp.abs(b).max()))
    for a, b in zip(ga2, gb2):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-10, atol=1e-10 * float(jnp.abs(b).max()))


def test_sort_by_cell_is_a_permutation_with_the_same_physics():
    """Sorting particles by cell (all five materials, control groups) changes
    only their order: after 20 substeps the unsorted trajectories agree to
    round-off (float64) and the base cells come out non-decreasing."""
    model = _model2()
    rng = np.random.default_rng(5)
    v0 = _velocities(X_LOW, BLOB, LOW_CENTRES)
    state = mpm.init_state(model, X_LOW, v0)
    shuffle = rng.permutation(model.n_particles)
    model_s = model.replace(particle_material=model.particle_material[shuffle], particle_vol=model.particle_vol[shuffle],
                            particle_group=model.particle_group[shuffle])
    state_s = jax.tree_util.tree_map(lambda a: a[shuffle], state)
    model_o, state_o, perm = mpm.sort_by_cell(model_s, state_s)
    st = mpm.stencil(model_o, state_o.x)
    key = np.asarray(st.base[:, 0]) * model.n_grid[1] + np.asarray(st.base[:, 1])
    assert np.all(np.diff(key) >= 0)
    acts = jnp.asarray(rng.normal(size=(20, model.n_groups, 2)) * 1e-3)
    ref = _fwd2(model, state, acts)  # one compilation: the two models share their structure
    got = _fwd2(model_o, state_o, acts)
    undo = np.argsort(shuffle[np.asarray(perm)])
    for a, b in ((got.x, ref.x), (got.v, ref.v), (got.F, ref.F), (got.C, ref.C)):
        np.testing.assert_allclose(np.asarray(a)[undo], np.asarray(b), rtol=0, atol=1e-12 * max(1.0, float(jnp.abs(b).max())))


def _walls_reference(n_grid, bound, walls, mu, v):
    """Per-node numpy reference of the domain walls: faces in the order x-, x+,
    y-, (z-, z+); sticky zeroes the node, slip drops the outward normal
    component, friction also scales the tangential one by max(0, 1 - mu |v_n| / |v_t|)."""
    v = np.array(v, np.float64).reshape(tuple(n_grid) + (len(n_grid),))
    for node in np.ndindex(*n_grid):
        for f, kind in enumerate(walls):
            k, side = divmod(f, 2)
            if not (node[k] < bound if side == 0 else node[k] >= n_grid[k] - bound):
                continue
            u = v[node]
            if kind == "sticky":
                v[node] = 0.0
                continue
            vn = u[k]
            if (vn < 0) if side == 0 else (vn > 0):
                vt = u.copy()
                vt[k] = 0.0
                if kind == "friction":
                    nt = np.linalg.norm(vt)
                    vt *= max(0.0, 1.0 - mu * abs(vn) / nt) if nt > 0 else 1.0
                v[node] = vt
    return v.reshape(-1, len(n_grid))


@pytest.mark.parametrize("dim", [2, 3])
def test_apply_walls_matches_per_node_reference(dim):
    """The slab-wise walls equal a per-node loop over faces, for every wall kind
    (edges and corners included, where several faces act in turn)."""
    walls = ("slip", "friction", "sticky", "friction", "slip", "sticky")[: 2 * dim]
    n_grid = 10 if dim == 2 else 8
    x, vol = mpm.sample_box([0.4] * dim, [0.6] * dim, 1.0 / n_grid, 2)
    model = mpm.make_model(dim=dim, n_grid=n_grid, dt=1e-4, materials=[dict(kind="elastic", E=1e3)], particle_x=x,
                           particle_vol=vol, walls=list(walls), wall_friction=0.4, bound=2, dtype=jnp.float64)
    v = np.random.default_rng(dim).normal(size=(model.n_nodes, dim))
    got = jax.jit(lambda v: mpm.apply_walls(model, v))(jnp.asarray(v))
    ref = _walls_reference(model.n_grid, model.bound, walls, 0.4, v)
    np.testing.assert_allclose(np.asarray(got), ref, rtol=1e-14, atol=1e-15)


# ===========================================================================
# Validation: every bad input raises a ValueError naming the field
# ===========================================================================


_X_OK, _VOL_OK = mpm.sample_box([0.4, 0.4], [0.6, 0.6], 1.0 / 16, 2)
N_OK = len(_X_OK)


def _ok_kwargs(**over):
    x, vol = _X_OK, _VOL_OK
    kw = dict(dim=2, n_grid=16, dt=1e-3, materials=[dict(kind="elastic", E=1e3)], particle_x=x, particle_vol=vol)
    kw.update(over)
    return kw


def _mat(**kw):
    return [dict(dict(kind="elastic", E=1e3), **kw)]


BAD_INPUTS = {
    "E_zero": (dict(materials=_mat(E=0.0)), r"materials\[0\]\.E"),
    "E_negative": (dict(materials=_mat(E=-5.0)), r"materials\[0\]\.E"),
    "nu_half": (dict(materials=_mat(nu=0.5)), r"materials\[0\]\.nu"),
    "nu_minus_one": (dict(materials=_mat(nu=-1.0)), r"materials\[0\]\.nu"),
    "nu_large": (dict(materials=_mat(nu=0.7)), r"materials\[0\]\.nu"),
    "rho_zero": (dict(materials=_mat(rho=0.0)), r"materials\[0\]\.rho"),
    "rho_negative": (dict(materials=_mat(rho=-1.0)), r"materials\[0\]\.rho"),
    "yield_stress": (dict(materials=_mat(kind="plastic", yield_stress=0.0)), r"materials\[0\]\.yield_stress"),
    "friction_angle": (dict(materials=_mat(kind="sand", friction_angle=95.0)), r"materials\[0\]\.friction_angle"),
    "viscosity": (dict(materials=_mat(kind="liquid", viscosity=-1.0)), r"materials\[0\]\.viscosity"),
    "liquid_nu": (dict(materials=_mat(kind="liquid", nu=0.0)), r"materials\[0\]\.nu"),
    "unknown_kind": (dict(materials=_mat(kind="jelly")), r"materials\[0\]\.kind"),
    "unknown_field": (dict(materials=_mat(youngs=1.0)), r"materials\[0\]"),
    "no_materials": (dict(materials=[]), "materials"),
    "outside_domain": (dict(particle_x=[[1.5, 0.5]], particle_vol=1e-3), "particle_x"),
    "negative_position": (dict(particle_x=[[-0.1, 0.5]], particle_vol=1e-3), "particle_x"),
    "in_wall_band": (dict(particle_x=[[0.5, 0.1]], particle_vol=1e-3), "particle_x"),  # band: y < 3/16
    "nan_position": (dict(particle_x=[[np.nan, 0.5]], particle_vol=1e-3), "particle_x"),
    "grid_too_small": (dict(n_grid=7), "n_grid"),
    "grid_axis_too_small": (dict(n_grid=(16, 6)), "n_grid"),
    "bound_too_wide": (dict(bound=7), "bound"),
    "dim": (dict(dim=4), "dim"),
    "dt_zero": (dict(dt=0.0), "dt"),
    "x_shape": (dict(particle_x=np.zeros((4, 3)) + 0.5, particle_vol=1e-3), "particle_x"),
    "vol_shape": (dict(particle_vol=np.ones(3) * 1e-3), "particle_vol"),
    "vol_negative": (dict(particle_vol=-1e-3), "particle_vol"),
    "material_shape": (dict(particle_material=np.zeros(3, np.int32)), "particle_material"),
    "material_slot": (dict(particle_material=np.ones(N_OK, np.int32)), "particle_material"),
    "group_shape": (dict(particle_group=np.zeros(3, np.int32), n_groups=1), "particle_group"),
    "group_range": (dict(particle_group=np.ones(N_OK, np.int32), n_groups=1), "particle_group"),
    "v_shape": (dict(particle_v=np.zeros((N_OK, 3))), "particle_v"),
    "gravity_shape": (dict(gravity=[0.0, -9.8, 0.0]), "gravity"),
    "walls_count": (dict(walls=["slip"] * 3), "walls"),
    "walls_name": (dict(walls="bouncy"), "walls"),
    "on_cfl": (dict(on_cfl="ignore"), "on_cfl"),
    "cfl_wave_speed": (dict(dt=1e-2, materials=_mat(E=1e6)), "dt: CFL"),
    "cfl_particle_speed": (dict(particle_v=np.full((N_OK, 2), 100.0)), "dt: particle CFL"),
    # at rest and c dt / dx = 0.05, but gravity alone takes a particle ~2 cells per substep
    "cfl_free_fall": (dict(dt=3e-2, materials=_mat(E=10.0)), "dt: free-fall CFL"),
    "gravity_nan": (dict(gravity=[0.0, np.nan]), "gravity: must be finite"),
    "viscosity_nan": (dict(materials=_mat(kind="liquid", viscosity=np.nan)), r"materials\[0\]\.viscosity: must be finite"),
    "E_inf": (dict(materials=_mat(E=np.inf)), r"materials\[0\]\.E: must be finite"),
    "yield_nan": (dict(materials=_mat(kind="plastic", yield_stress=np.nan)), r"materials\[0\]\.yield_stress"),
    "wall_friction_negative": (dict(walls="friction", wall_friction=-0.1), "wall_friction"),
    "wall_friction_nan": (dict(walls="friction", wall_friction=np.nan), "wall_friction"),
    "group_below_minus_one": (dict(particle_group=np.full(N_OK, -2, np.int32), n_groups=1), "particle_group"),
    "n_groups_negative": (dict(n_groups=-1), "n_groups"),
}


@pytest.mark.parametrize("case", list(BAD_INPUTS))
def test_bad_input_raises(case):
    over, match = BAD_INPUTS[case]
    with pytest.raises(ValueError, match=match):
        mpm.make_model(**_ok_kwargs(**over))


def test_ok_kwargs_are_valid():
    model = mpm.make_model(**_ok_kwargs())
    assert model.n_particles == N_OK and model.dim == 2


@pytest.mark.parametrize("case", ["cfl_wave_speed", "cfl_particle_speed", "cfl_free_fall"])
def test_cfl_warns_with_on_cfl_warn(case):
    over, match = BAD_INPUTS[case]
    with pytest.warns(UserWarning, match=match):
        model = mpm.make_model(**_ok_kwargs(on_cfl="warn", **over))
    assert model.n_particles == N_OK


def test_valid_scene_does_not_warn():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        mpm.make_model(**_ok_kwargs(particle_v=np.zeros((N_OK, 2))))


def test_bad_state_and_action_shapes():
    kw = _ok_kwargs()
    model = mpm.make_model(**dict(kw, particle_group=np.zeros(N_OK, np.int32), n_groups=2))
    x = kw["particle_x"]
    with pytest.raises(ValueError, match="x: expected shape"):
        mpm.init_state(model, x[:10])
    with pytest.raises(ValueError, match="x: expected shape"):
        mpm.init_state(model, np.zeros((N_OK, 3)))
    with pytest.raises(ValueError, match="v: expected shape"):
        mpm.init_state(model, x, np.zeros((N_OK, 3)))
    state = mpm.init_state(model, x)
    for bad in (jnp.zeros((3, 2)), jnp.zeros((2, 3)), jnp.zeros(2)):
        with pytest.raises(ValueError, match="action: expected shape"):
            jax.eval_shape(mpm.step, model, state, bad)
    out = jax.eval_shape(mpm.step, model, state, jnp.zeros((2, 2)))
    chex.assert_shape([out.x, out.v], (N_OK, 2))  # the step's contract: State in, State of the same shapes out
    chex.assert_shape([out.F, out.C], (N_OK, 2, 2))
    chex.assert_type([out.x, out.v, out.F, out.C], state.x.dtype)
    # an action given to a model without control groups is an error, not silently ignored
    plain = mpm.make_model(**kw)
    with pytest.raises(ValueError, match="action: the model has no control groups"):
        jax.eval_shape(mpm.step, plain, mpm.init_state(plain, x), jnp.zeros((1, 2)))
    # a state of another model: a ValueError naming the field, not a broadcasting error deep inside
    other = mpm.init_state(plain, x)
    for name, bad in (("x", other.x[:-1]), ("v", other.v[:, :1]), ("F", other.F[:, :1]), ("C", other.C[:-1])):
        with pytest.raises(ValueError, match=f"state.{name}: expected shape"):
            jax.eval_shape(mpm.step, plain, dataclasses.replace(other, **{name: bad}))
    with pytest.raises(ValueError, match="n_steps"):
        mpm.rollout(model, state)
    with pytest.raises(ValueError, match="checkpoint policy"):
        jax.eval_shape(lambda s: mpm.rollout(model, s, n_steps=4, checkpoint="never"), state)


# ===========================================================================
# External forces per particle (f_ext)
# ===========================================================================

# The same impulses f dt reach P2G by either route: equal to round-off.
F_EXT_ATOL = 1e-13


@jax.jit
def _roll_controls(model, state, actions, f_ext):
    return mpm.rollout(model, state, actions, f_ext)[0]


def test_f_ext_equals_the_group_action_it_spreads():
    """f_ext = action[group] per particle gives the group-action rollout, and
    action + f_ext add up (the impulse (a + f) dt)."""
    model, x, v, acts = _ck_scene()
    state = mpm.init_state(model, x, v)
    grp = np.asarray(model.particle_group)
    spread = jnp.asarray(np.where((grp >= 0)[None, :, None], np.asarray(acts)[:, np.maximum(grp, 0)], 0.0))
    extra = jnp.asarray(np.random.default_rng(3).normal(size=spread.shape) * 1e-3)
    a = _roll_controls(model, state, acts, None)
    b = _roll_controls(model, state, None, spread)
    c = _roll_controls(model, state, acts, extra)
    d = _roll_controls(model, state, None, spread + extra)
    chex.assert_trees_all_close(b, a, rtol=0, atol=F_EXT_ATOL)  # every State field: x, v, F, C
    chex.assert_trees_all_close(d, c, rtol=0, atol=F_EXT_ATOL)
    assert float(jnp.max(jnp.abs(c.x - a.x))) > 1e-9  # the extra force did something


def test_f_ext_momentum_is_the_impulse():
    """Away from the walls one substep changes the momentum by (sum f + M g) dt."""
    model, x, v, acts = _ck_scene()
    state = mpm.init_state(model, x, v)
    f = jnp.asarray(np.random.default_rng(4).normal(size=state.x.shape))
    s1 = _roll_controls(model, state, None, f[None])
    dp = mpm.momentum(model, s1) - mpm.momentum(model, state)
    m = mpm.particle_mass(model)
    scale = float(jnp.sum(m * jnp.linalg.norm(state.v, axis=-1)))
    expected = (jnp.sum(f, 0) + jnp.sum(m) * model.gravity) * model.dt
    np.testing.assert_allclose(dp, expected, rtol=0, atol=LINEAR_RTOL * scale)


def test_f_ext_shapes_are_checked():
    model, x, v, acts = _ck_scene()
    state = mpm.init_state(model, x, v)
    n = model.n_particles
    for bad in (jnp.zeros((n - 1, 2)), jnp.zeros((n, 3)), jnp.zeros(n)):
        with pytest.raises(ValueError, match="f_ext: expected shape"):
            jax.eval_shape(lambda s, f: mpm.step(model, s, None, f), state, bad)
    with pytest.raises(ValueError, match="f_ext"):
        mpm.rollout(model, state, acts, jnp.zeros((N_CK + 1, n, 2)))
    with pytest.raises(ValueError, match="actions"):
        mpm.rollout(model, state, acts, n_steps=N_CK - 1)
    out = jax.eval_shape(lambda s: mpm.rollout(model, s, f_ext=jnp.zeros((3, n, 2)), observe=lambda t: t.x[0]), state)
    chex.assert_shape(out[1], (3, 2))  # one observation per step
    chex.assert_trees_all_equal_shapes_and_dtypes(out[0], state)  # the final state has the initial one's structure
