"""Differentiable MLS-MPM (Hu et al. 2018) in 2D and 3D.

One substep (``step``) is the moving-least-squares MPM of Hu et al., "A moving
least squares material point method with displacement discontinuity and
two-way rigid body coupling" (SIGGRAPH 2018), with APIC affine velocities
(Jiang et al. 2015) and quadratic B-spline weights on a dense grid:

1. ``stencil``:      base node and weights of each particle's 3^d stencil;
2. ``constitutive``: trial deformation F~ = (I + dt C) F, plastic return
   mapping, Kirchhoff stress tau;
3. ``p2g``:          grid mass m_i = sum_p w_ip m_p and momentum
   p_i = sum_p w_ip (m_p v_p + f_p dt + A_p (x_i - x_p)) with the MLS affine
   term A_p = -dt V_p (4/dx^2) tau_p + m_p C_p (eq. 1 of the SoftMAC paper);
4. ``grid_velocity``: v_i = p_i/m_i + dt g on nodes with mass, domain walls
   (eq. 2);
5. ``g2p``:          v_p = sum_i w_ip v_i, C_p = (4/dx^2) sum_i w_ip v_i (x)
   (x_i - x_p), x_p += dt v_p (eq. 3).

The step contract (shared with the cloth and articulated engines)::

    step(model, state, action=None, f_ext=None) -> State
    rollout(model, state, actions=None, f_ext=None, n_steps=None, *,
            checkpoint="none", observe=None) -> (final State, observations)

* ``action``: (n_groups, d) force [N] applied to *every* particle of each
  control group (``Model.particle_group``; particles of group -1 get none).
* ``f_ext``: (n_particles, d) external force [N] on each particle.
* Both enter P2G as the impulse f_p dt, added together.

Contact with colliders (``softmac_jax.contact``) is a coupling stage built
from the same stages; it runs sharded like ``step`` through
:func:`map_particle_shards`.

Materials (per particle, several in one scene):

* ``ELASTIC``: fixed corotated, tau = 2 mu (F - R) F^T + lam J (J - 1) I
  (Stomakhin et al. 2012).
* ``NEO_HOOKEAN``: tau = mu (F F^T - I) + lam log(J) I.
* ``PLASTIC``: von Mises return mapping in log principal strain
  (eps_hat = eps - mean eps; project when |eps_hat| > tau_y / (2 mu), i.e. onto
  |dev tau_H| = tau_y with the Frobenius norm: uniaxial yield at sqrt(3/2) tau_y in 3D),
  fixed-corotated stress on the projected F (as in the SoftMAC taco task).
* ``LIQUID``: weakly compressible, mu = 0, tau = lam J (J - 1) I plus an
  optional deviatoric viscous stress eta J (C + C^T - 2/d tr C I);
  F is reset to J^(1/d) I.
* ``SAND``: Drucker-Prager return mapping in log strain with Hencky (StVK)
  stress (Klar et al., "Drucker-Prager elastoplasticity for sand animation",
  SIGGRAPH 2016), no hardening, no cohesion.

The SVD-based materials use ``softmac_jax.math.isotropic_map``, whose
gradient stays finite and exact at repeated singular values (F = I).  A scene
whose only SVD material is ``ELASTIC`` takes R from a Newton polar
decomposition (``math.polar_rotation``, analytic adjoint) instead, falling back
to the signed SVD for the whole substep (``lax.cond``) when some det F is small
or R is unconverged.

Parameters: ``get_params(model)`` returns a :class:`Params` pytree (material
parameters, dt, gravity, particle volumes, wall friction) and
``apply_params(model, params)`` puts it back, so that gradients (and optax)
can work on physical parameters.  Static structure (dimension, grid size,
walls, material kinds, sharding) lives in ``Model``'s static fields; changing
one recompiles.

Particle sharding: ``Model.particle_shards`` = k > 1 splits the particles over
k local devices inside ``step`` (``shard_map``): each device scatters its
particles into its own copy of the grid, the copies are summed (``psum``) and
every device updates the whole grid.  The result equals k = 1 up to the order
of that sum.  On XLA:CPU this is how one substep uses several cores (see
``default_particle_shards``).

Units: SI (m, s, kg, Pa).  In 2D, "volume" is area [m^2] and densities are
[kg/m^2]; stresses then carry [N/m].  Measurements behind the implementation
choices are in ``docs/mpm.md``.
"""

from __future__ import annotations

import dataclasses
import enum
from functools import partial
import itertools
import math
import warnings
from typing import Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from softmac_jax.math import esum as _esum
from softmac_jax.math import isotropic_map, polar_rotation, safe_div, safe_norm
from softmac_jax.scan import Policy, checkpointed_scan
from softmac_jax.types import check_finite_params, pytree_dataclass, static_field


class Material(enum.IntEnum):
    """Constitutive model of a material slot."""

    ELASTIC = 0
    NEO_HOOKEAN = 1
    PLASTIC = 2
    LIQUID = 3
    SAND = 4


class Wall(enum.IntEnum):
    """Domain boundary condition on one face of the box."""

    STICKY = 0  # all velocity components zeroed in the wall band
    SLIP = 1  # outward normal component zeroed
    FRICTION = 2  # slip + Coulomb friction on the tangential part


_SVD_KINDS = (Material.ELASTIC, Material.PLASTIC, Material.SAND)
#: Empty-node threshold per float width (32/64 bits), relative to the mean
#: particle mass: nodes lighter than this are empty (no velocity, no gravity).
#: Dividing momentum by nearly-empty node masses gives NaN gradients in float32
#: on fine grids; the momentum such a node holds is dropped, so the threshold
#: stays far below the round-off of any physical figure (docs/mpm.md).
EMPTY_NODE_MASS_RATIO = {32: 1e-6, 64: 1e-12}
#: Singular values are floored here inside the log-strain return mappings.
LOG_STRAIN_SIGMA_MIN = 0.05
#: Floor of J = det F in the liquid and Neo-Hookean stresses.
LIQUID_J_MIN = 1e-3
#: Fixed-corotated particles use a Newton polar decomposition (much cheaper than
#: the SVD on CPU) while every det F_trial exceeds POLAR_DET_MIN and the last
#: Newton step changed no entry by more than POLAR_CHANGE_TOL (the error of R is
#: about its square); otherwise the whole substep falls back to the signed SVD
#: (inverted or nearly singular elements need its signed singular values).
POLAR_DET_MIN = 0.05
POLAR_CHANGE_TOL = {32: 3e-4, 64: 1e-7}
#: P2G formulations (``Model.p2g_mode``); all give the same grid up to round-off.
P2G_MODES = ("window", "scatter", "segment_sum", "fused", "gather")
#: Mesh axis name of the particle shards (``map_particle_shards``).
SHARD_AXIS = "particles"
#: ``default_particle_shards`` shards a scene only with at least this many
#: particles per device (below it the extra grid copy and sum cost more than
#: the split saves; measurements in docs/mpm.md).
SHARD_MIN_PARTICLES = 2048
#: Particles per cell the "gather" P2G can hold (2 per cell per axis at rest);
#: a fuller cell makes that P2G return NaN rather than drop mass silently.
GATHER_CELL_CAPACITY = {2: 16, 3: 32}


@pytree_dataclass
class MaterialParams:
    """Differentiable material parameters, one entry per material slot.

    Attributes:
      E:              (n_mat,) Young's modulus [Pa]
      nu:             (n_mat,) Poisson ratio, in (-1, 0.5)
      rho:            (n_mat,) density [kg/m^d]
      yield_stress:   (n_mat,) von Mises yield stress tau_y [Pa] (PLASTIC): the
                      bound on the Frobenius norm |dev tau_H| of the deviatoric
                      Hencky stress tau_H = 2 mu eps + lam tr(eps) I, so the
                      uniaxial yield stress is sqrt(3/2) tau_y in 3D (sqrt(2) tau_y in 2D)
      friction_angle: (n_mat,) Drucker-Prager friction angle [deg] (SAND)
      viscosity:      (n_mat,) dynamic viscosity [Pa s] (LIQUID)
    """

    E: jax.Array
    nu: jax.Array
    rho: jax.Array
    yield_stress: jax.Array
    friction_angle: jax.Array
    viscosity: jax.Array


@pytree_dataclass
class Model:
    """Static grid/scene description plus differentiable parameters.

    Build with :func:`make_model` (validated); the differentiable leaves are
    read and replaced together with :func:`get_params` / :func:`apply_params`.

    Attributes:
      dim:            static, 2 or 3
      n_grid:         static, nodes per axis (d,)
      dx:             static, grid spacing [m]
      origin:         static, world position of node 0 (d,) [m]
      bound:          static, width of the wall band in nodes
      walls:          static, Wall per face: (lo_0, hi_0, lo_1, hi_1, ...)
      kinds:          static, Material of each slot (n_mat,)
      n_groups:       static, number of control groups (0: no actions)
      empty_mass_ratio: static, nodes lighter than this times the mean particle
                      mass are empty (None: 1e-6 in float32, 1e-12 in float64)
      p2g_mode:       static, P2G formulation (same result up to round-off):
                      "window" (default, fastest on CPU): one scatter-add of a
                      3^d x (d+1) window per particle; "scatter": 3^d
                      ``.at[].add`` on flattened node indices; "segment_sum":
                      3^d ``jax.ops.segment_sum``; "fused": one scatter of all
                      n 3^d stencil rows; "gather": every node gathers from a
                      cell-sorted particle list (static capacity per cell,
                      ``GATHER_CELL_CAPACITY``)
      particle_shards: static, number k of local devices ``step`` splits the
                      particles over (1: no sharding; n must be a multiple of
                      k); see ``default_particle_shards``
      dt:             () substep [s]
      gravity:        (d,) [m/s^2]
      wall_friction:  () Coulomb coefficient of FRICTION walls
      materials:      MaterialParams, one entry per material slot
      particle_material: (n,) int32 slot of each particle
      particle_vol:   (n,) initial volume V_p [m^d]
      particle_group: (n,) int32 control group of each particle (-1: none)
    """

    dim: int = static_field()
    n_grid: tuple = static_field()
    dx: float = static_field()
    origin: tuple = static_field()
    bound: int = static_field()
    walls: tuple = static_field()
    kinds: tuple = static_field()
    n_groups: int = static_field()
    empty_mass_ratio: Optional[float] = static_field(default=None)
    p2g_mode: str = static_field(default="window")
    particle_shards: int = static_field(default=1)
    dt: jax.Array = None
    gravity: jax.Array = None
    wall_friction: jax.Array = None
    materials: MaterialParams = None
    particle_material: jax.Array = None
    particle_vol: jax.Array = None
    particle_group: jax.Array = None

    @property
    def n_nodes(self) -> int:
        return int(np.prod(self.n_grid))

    @property
    def n_particles(self) -> int:
        return int(self.particle_vol.shape[0])


@pytree_dataclass
class Params:
    """The differentiable physical parameters of a ``Model`` (arrays only).

    ``get_params(model)`` reads them, ``apply_params(model, params)`` writes
    them back (shape-checked), so that ``jax.grad`` or an optax optimiser can
    work on this pytree alone.

    Attributes:
      materials:     MaterialParams, (n_mat,) per field
      dt:            () substep [s]
      gravity:       (d,) gravitational acceleration [m/s^2]
      particle_vol:  (n,) initial particle volumes V_p [m^d] (masses are rho V_p)
      wall_friction: () Coulomb coefficient of the FRICTION walls
    """

    materials: MaterialParams
    dt: jax.Array
    gravity: jax.Array
    particle_vol: jax.Array
    wall_friction: jax.Array


@pytree_dataclass
class State:
    """Per-substep particle state.

    Attributes:
      x: (n, d) positions [m]
      v: (n, d) velocities [m/s]
      F: (n, d, d) deformation gradients (elastic part for plastic materials)
      C: (n, d, d) APIC affine velocity matrices [1/s]
    """

    x: jax.Array
    v: jax.Array
    F: jax.Array
    C: jax.Array


@pytree_dataclass
class Stencil:
    """Quadratic B-spline stencil of every particle (recomputed each substep).

    Attributes:
      base:    (n, d) int32 lowest stencil node per axis
      fx:      (n, d) particle position relative to ``base`` in cells, in [0.5, 1.5)
      weights: (3, n, d) 1-D weights per stencil offset and axis
    """

    base: jax.Array
    fx: jax.Array
    weights: jax.Array


# ---------------------------------------------------------------------------
# Parameters
# ---------------------------------------------------------------------------


def lame(params: MaterialParams):
    """Lame parameters (mu, lam) [Pa] of each slot from E and nu."""
    E, nu = params.E, params.nu
    return E / (2.0 * (1.0 + nu)), E * nu / ((1.0 + nu) * (1.0 - 2.0 * nu))


def particle_mass(model: Model) -> jax.Array:
    """(n,) particle masses m_p = rho V_p [kg]."""
    return model.materials.rho[model.particle_material] * model.particle_vol


def get_params(model: Model) -> Params:
    """The model's differentiable parameters as one :class:`Params` pytree."""
    return Params(materials=model.materials, dt=model.dt, gravity=model.gravity,
                  particle_vol=model.particle_vol, wall_friction=model.wall_friction)


def apply_params(model: Model, params: Params) -> Model:
    """The model with the parameters of ``params`` (from :func:`get_params`).

    Every leaf must have the shape of the model's (materials (n_mat,), dt (),
    gravity (d,), particle_vol (n,), wall_friction ()); leaves are cast to the
    model's float dtype.

    Raises:
      TypeError if ``params`` is not a :class:`Params`; ValueError naming the
      field whose shape does not match, or a concrete leaf holding NaN or inf.
    """
    if not isinstance(params, Params):
        raise TypeError(f"params: expected mpm.Params (see mpm.get_params), got {type(params).__name__}")
    dtype = model.dt.dtype

    def check(name, value, ref):
        value = jnp.asarray(value)
        if value.shape != ref.shape:
            raise ValueError(f"params.{name}: expected shape {ref.shape}, got {value.shape}")
        return value.astype(dtype)

    if not isinstance(params.materials, MaterialParams):
        raise TypeError(f"params.materials: expected mpm.MaterialParams, got {type(params.materials).__name__}")
    check_finite_params(params)
    mats = {f: check(f"materials.{f}", getattr(params.materials, f), getattr(model.materials, f))
            for f in ("E", "nu", "rho", "yield_stress", "friction_angle", "viscosity")}
    return model.replace(
        materials=MaterialParams(**mats),
        dt=check("dt", params.dt, model.dt),
        gravity=check("gravity", params.gravity, model.gravity),
        particle_vol=check("particle_vol", params.particle_vol, model.particle_vol),
        wall_friction=check("wall_friction", params.wall_friction, model.wall_friction),
    )


def wave_speed(kind: Material, E: float, nu: float, rho: float) -> float:
    """Fastest elastic wave speed [m/s] of a material (for the CFL bound)."""
    mu = E / (2 * (1 + nu))
    lam = E * nu / ((1 + nu) * (1 - 2 * nu))
    if kind == Material.LIQUID:
        return math.sqrt(max(lam, 0.0) / rho)
    return math.sqrt((lam + 2 * mu) / rho)


# ---------------------------------------------------------------------------
# Stages of one substep
# ---------------------------------------------------------------------------


def _offsets(dim: int):
    return list(itertools.product(range(3), repeat=dim))


def stencil(model: Model, x: jax.Array) -> Stencil:
    """Base node, fractional offsets and 1-D weights for positions x (n, d)."""
    origin = jnp.asarray(model.origin, x.dtype)
    xg = (x - origin) / model.dx
    base = jnp.floor(xg - 0.5).astype(jnp.int32)
    hi = jnp.asarray(model.n_grid, jnp.int32) - 3
    base = jnp.clip(base, 0, hi)
    fx = xg - base
    w = jnp.stack([0.5 * (1.5 - fx) ** 2, 0.75 - (fx - 1.0) ** 2, 0.5 * (fx - 0.5) ** 2])
    return Stencil(base=base, fx=fx, weights=w)


def _strides(n_grid) -> np.ndarray:
    """Row-major strides (d,) of the flat node index."""
    return np.cumprod((1,) + tuple(n_grid[::-1]))[:-1][::-1]


def _node_terms(model: Model, st: Stencil):
    """Yield (flat node index (n,), weight (n,), x_i - x_p (n, d)) per offset."""
    strides = _strides(model.n_grid)
    for off in _offsets(model.dim):
        off_a = np.asarray(off)
        w = st.weights[off[0], :, 0]
        for k in range(1, model.dim):
            w = w * st.weights[off[k], :, k]
        idx = jnp.sum((st.base + off_a) * jnp.asarray(strides, jnp.int32), axis=-1)
        dpos = (off_a - st.fx) * model.dx
        yield idx, w, dpos


def _stencil_weights(st: Stencil) -> jax.Array:
    """(n, 3, ..., 3) tensor-product weights w_ip over the 3^d stencil.

    Computed from the particle-major fx (n, d), not from ``st.weights``
    (3, n, d), whose layout costs XLA:CPU transposes in this product and its
    cotangent, and materialised (computed once): its consumers, the P2G values
    and the G2P sums, otherwise recompute the products for each of their
    elements.
    """
    fx = st.fx
    d = fx.shape[-1]
    W = None
    for k in range(d):
        f = fx[:, k : k + 1]
        wk = jnp.concatenate([0.5 * (1.5 - f) ** 2, 0.75 - (f - 1.0) ** 2, 0.5 * (f - 0.5) ** 2], axis=-1)
        W = _bcast_axis(wk, k, d) if W is None else W * _bcast_axis(wk, k, d)
    return _materialize(W)


def _bcast_axis(wk: jax.Array, k: int, d: int) -> jax.Array:
    """(n, 3) -> (n, 1, .., 3, .., 1) with the 3 at stencil axis k."""
    return wk.reshape((-1,) + (1,) * k + (3,) + (1,) * (d - 1 - k))


def _offset_grids(d: int, dtype):
    """d arrays (3, ..., 3): the stencil offset o_k of every stencil node."""
    o = np.indices((3,) * d)
    return [jnp.asarray(o[k], dtype) for k in range(d)]


def _window_dnums(d: int):
    return dict(
        update_window_dims=tuple(range(1, d + 2)),
        inserted_window_dims=(),
        scatter_dims_to_operand_dims=tuple(range(d)),
    )


def _per_particle_params(model: Model):
    mu, lam = lame(model.materials)
    m = model.particle_material
    p = model.materials
    return dict(
        mu=mu[m],
        lam=lam[m],
        tau_y=p.yield_stress[m],
        phi=p.friction_angle[m],
        eta=p.viscosity[m],
        kind=jnp.asarray(np.asarray(model.kinds, np.int32))[m],
    )


def _materialize(x: jax.Array) -> jax.Array:
    """x, computed once: XLA:CPU fuses cheap producers into every consumer
    (recomputing them per consumer element) but evaluates a reused division
    once; x / 1 with a same-shaped runtime 1 is exact (NaN stays NaN)."""
    one = jnp.where(jnp.isnan(x), 0.0, 1.0).astype(x.dtype)
    return x / one


def _prod(terms):
    out = terms[0]
    for t in terms[1:]:
        out = out * t
    return out


def _corotated_diag(s, mu, lam):
    d = s.shape[-1]
    J = _prod([s[k] for k in range(d)])
    cof = jnp.stack([_prod([s[k] for k in range(d) if k != i]) for i in range(d)])
    return 2.0 * mu * (s - 1.0) + lam * (J - 1.0) * cof


def _von_mises(s, mu, tau_y):
    eps = jnp.log(jnp.maximum(s, LOG_STRAIN_SIGMA_MIN))
    eps_hat = eps - _esum(eps) / eps.shape[-1]
    n = safe_norm(eps_hat)
    dgamma = n - tau_y / (2.0 * mu)
    yielded = dgamma > 0
    eps_new = eps - jnp.where(yielded, dgamma, 0.0) * safe_div(eps_hat, n)
    return jnp.where(yielded, jnp.exp(eps_new), s)


def _drucker_prager(s, mu, lam, phi_deg):
    d = s.shape[-1]
    eps = jnp.log(jnp.maximum(s, LOG_STRAIN_SIGMA_MIN))
    tr = _esum(eps)
    eps_hat = eps - tr / d
    n = safe_norm(eps_hat)
    sin_phi = jnp.sin(jnp.deg2rad(phi_deg))
    alpha = math.sqrt(2.0 / 3.0) * 2.0 * sin_phi / (3.0 - sin_phi)
    dgamma = n + (d * lam + 2.0 * mu) / (2.0 * mu) * tr * alpha
    expand = tr >= 0
    proj = jnp.exp(eps - jnp.maximum(dgamma, 0.0) * safe_div(eps_hat, n))
    s_new = jnp.where(expand, jnp.ones_like(s), jnp.where(dgamma > 0, proj, s))
    return s_new


def _hencky_diag(s, mu, lam):
    eps = jnp.log(jnp.maximum(s, LOG_STRAIN_SIGMA_MIN))
    return (2.0 * mu * eps + lam * _esum(eps)) / jnp.maximum(s, LOG_STRAIN_SIGMA_MIN)


def _make_spectral_fn(kinds_present: tuple, need_f: bool):
    """Spectral function s -> [diag(P)] (+ [diag(F_new)]) for the SVD kinds."""

    def fn(s, p):
        mu, lam = p["mu"], p["lam"]
        outs_P, outs_F = [], []
        conds = []
        for kind in kinds_present:
            if kind == Material.ELASTIC:
                s_new = s
                P = _corotated_diag(s, mu, lam)
            elif kind == Material.PLASTIC:
                s_new = _von_mises(s, mu, p["tau_y"])
                P = _corotated_diag(s_new, mu, lam)
            else:  # SAND
                s_new = _drucker_prager(s, mu, lam, p["phi"])
                P = _hencky_diag(s_new, mu, lam)
            conds.append(p["kind"] == int(kind))
            outs_P.append(P)
            outs_F.append(s_new)
        P, S = outs_P[-1], outs_F[-1]
        for c, Pk, Sk in zip(conds[:-1], outs_P[:-1], outs_F[:-1]):
            P = jnp.where(c, Pk, P)
            S = jnp.where(c, Sk, S)
        return jnp.stack([P, S]) if need_f else P[None]

    return fn


def _corotated_tau(F: jax.Array, p: dict) -> jax.Array:
    """Fixed-corotated Kirchhoff stress 2 mu (F - R) F^T + lam (J - 1) J I (n, d, d).

    R from :func:`polar_rotation`; if any particle has det F <= POLAR_DET_MIN
    or an unconverged R, every particle takes the signed-SVD path instead
    (``lax.cond``: only one branch runs; under ``vmap`` both do).
    """
    d = F.shape[-1]
    eye = jnp.eye(d, dtype=F.dtype)
    mu, lam = p["mu"], p["lam"]
    R, J, change = polar_rotation(F)
    tol = POLAR_CHANGE_TOL[32 if jnp.finfo(F.dtype).bits <= 32 else 64]
    ok = jnp.all(J > POLAR_DET_MIN) & jnp.all(change <= tol)

    def fast():
        FRt = _esum((F - R)[:, :, None, :] * F[:, None, :, :], axis=-1)
        return (2.0 * mu)[:, None, None] * FRt + (lam * (J - 1.0) * J)[:, None, None] * eye

    def slow():
        fn = _make_spectral_fn((Material.ELASTIC,), False)
        P = isotropic_map(fn, F, p)[:, 0]
        return _esum(P[:, :, None, :] * F[:, None, :, :], axis=-1)

    return jax.lax.cond(ok, fast, slow)


def constitutive(model: Model, F: jax.Array, C: jax.Array):
    """Trial deformation, return mapping and Kirchhoff stress.

    Args:
      F: (n, d, d) deformation gradient at the start of the substep.
      C: (n, d, d) APIC affine velocity matrices [1/s].
    Returns:
      F_new (n, d, d) after the return mapping, tau (n, d, d) Kirchhoff
      stress [Pa] (symmetric).
    """
    d = model.dim
    eye = jnp.eye(d, dtype=F.dtype)
    # Small products as broadcast sums: they fuse on CPU, einsum/dot_general
    # of (n, 3, 3) batches does not.
    F_trial = F + model.dt * _esum(C[:, :, :, None] * F[:, None, :, :], axis=2)
    p = _per_particle_params(model)
    kinds = tuple(dict.fromkeys(Material(k) for k in model.kinds))
    svd_kinds = tuple(k for k in _SVD_KINDS if k in kinds)
    F_out, tau_out = [], []
    conds = []
    if svd_kinds == (Material.ELASTIC,):
        F_out.append(F_trial)
        tau_out.append(_corotated_tau(F_trial, p))
        conds.append(p["kind"] == int(Material.ELASTIC))
    elif svd_kinds:
        need_f = any(k != Material.ELASTIC for k in svd_kinds)
        fn = _make_spectral_fn(svd_kinds, need_f)
        Y = isotropic_map(fn, F_trial, p)
        P = Y[:, 0]
        F_svd = Y[:, 1] if need_f else F_trial
        F_out.append(F_svd)
        tau_out.append(_esum(P[:, :, None, :] * F_svd[:, None, :, :], axis=-1))
        conds.append(jnp.isin(p["kind"], jnp.asarray([int(k) for k in svd_kinds])))
    if Material.NEO_HOOKEAN in kinds:
        J = jnp.maximum(jnp.linalg.det(F_trial), LIQUID_J_MIN)
        FFt = _esum(F_trial[:, :, None, :] * F_trial[:, None, :, :], axis=-1)
        tau = p["mu"][:, None, None] * (FFt - eye) + (p["lam"] * jnp.log(J))[:, None, None] * eye
        F_out.append(F_trial)
        tau_out.append(tau)
        conds.append(p["kind"] == int(Material.NEO_HOOKEAN))
    if Material.LIQUID in kinds:
        J = jnp.maximum(jnp.linalg.det(F_trial), LIQUID_J_MIN)
        tau = (p["lam"] * J * (J - 1.0))[:, None, None] * eye
        visc = C + jnp.swapaxes(C, -1, -2)
        visc = visc - (2.0 / d) * jnp.trace(C, axis1=-2, axis2=-1)[:, None, None] * eye
        tau = tau + (p["eta"] * J)[:, None, None] * visc
        F_out.append(J[:, None, None] ** (1.0 / d) * eye)
        tau_out.append(tau)
        conds.append(p["kind"] == int(Material.LIQUID))
    F_new, tau = F_out[-1], tau_out[-1]
    for c, Fk, tk in zip(conds[:-1], F_out[:-1], tau_out[:-1]):
        F_new = jnp.where(c[:, None, None], Fk, F_new)
        tau = jnp.where(c[:, None, None], tk, tau)
    tau = 0.5 * (tau + jnp.swapaxes(tau, -1, -2))
    return _materialize(F_new), _materialize(tau)


def p2g(model: Model, state: State, st: Stencil, tau: jax.Array, impulse: Optional[jax.Array] = None):
    """Particle-to-grid transfer (eq. 1).

    Args:
      tau: (n, d, d) Kirchhoff stress [Pa].
      impulse: optional (n, d) external impulse per particle [N s].
    Returns:
      (n_nodes, d + 1): grid momentum [kg m/s] in columns :d, mass [kg] in d.
    The formulation is ``model.p2g_mode`` (all agree up to round-off).
    """
    mode = model.p2g_mode
    if mode == "scatter":
        return _p2g_scatter(model, state, st, tau, impulse)
    if mode not in P2G_MODES:
        raise ValueError(f"p2g_mode: unknown P2G formulation {mode!r}; use one of {P2G_MODES}")
    d = model.dim
    if mode == "window":
        q4, A4 = _p2g_coefficients(model, state, st, tau, impulse)
        return _window_p2g(tuple(model.n_grid), q4, A4, _stencil_weights(st), st.base)
    vals = _p2g_values(model, state, st, tau, impulse)
    n = vals.shape[0]
    rows = vals.reshape(n, 3**d, d + 1)
    idx = _stencil_node_index(model, st)  # (n, 3^d)
    if mode == "fused":
        g = jnp.zeros((model.n_nodes, d + 1), vals.dtype)
        return g.at[idx.reshape(-1)].add(rows.reshape(-1, d + 1))
    if mode == "segment_sum":
        g = None
        for k in range(3**d):
            t = jax.ops.segment_sum(rows[:, k], idx[:, k], num_segments=model.n_nodes)
            g = t if g is None else g + t
        return g
    return _p2g_gather(model, st, rows)


def _stencil_node_index(model: Model, st: Stencil) -> jax.Array:
    """(n, 3^d) int32 flat index of every stencil node (row-major offsets)."""
    d = model.dim
    strides = _strides(model.n_grid)
    flat_base = jnp.sum(st.base * jnp.asarray(strides, jnp.int32), axis=-1)
    off = np.indices((3,) * d).reshape(d, -1).T @ strides
    return flat_base[:, None] + jnp.asarray(off, jnp.int32)[None, :]


def _p2g_coefficients(model: Model, state: State, st: Stencil, tau: jax.Array, impulse):
    """Per-particle P2G coefficients q4 (n, d + 1), A4 (n, d + 1, d); see _p2g_values."""
    m = particle_mass(model)
    scale = -model.dt * 4.0 / (model.dx * model.dx)
    affine = (scale * model.particle_vol)[:, None, None] * tau + m[:, None, None] * state.C
    mv = m[:, None] * state.v
    if impulse is not None:
        mv = mv + impulse
    q = mv - model.dx * _esum(affine * st.fx[:, None, :], axis=-1)
    q4 = _materialize(jnp.concatenate([q, m[:, None]], axis=-1))
    A4 = _materialize(jnp.concatenate([model.dx * affine, jnp.zeros_like(affine[:, :1])], axis=1))
    return q4, A4


def _expand(q4: jax.Array, A4: jax.Array, W: jax.Array) -> jax.Array:
    """(n, 3, ..., 3, c) window values W_o (q4 + A4 o) of every stencil node o."""
    d = A4.shape[-1]
    lead = (slice(None),) + (None,) * d
    lin = q4[lead]
    for k, Ok in enumerate(_offset_grids(d, q4.dtype)):
        lin = lin + A4[lead + (slice(None), k)] * Ok[..., None]
    return W[..., None] * lin


def _window_rows(g: jax.Array, n_grid: tuple, base: jax.Array):
    """Yield (offset o, rows g[base + o] (n, c)) for the 3^d stencil nodes of g (n_nodes, c)."""
    d = len(n_grid)
    strides = _strides(n_grid)
    flat = jnp.sum(base * jnp.asarray(strides, jnp.int32), axis=-1)
    for off in _offsets(d):
        yield off, g[flat + int(np.dot(off, strides))]


def _window_cotangents(n_grid: tuple, gbar: jax.Array, q4, A4, W, base):
    """Cotangents of (q4, A4, W) for the window values W_o (q4 + A4 o) scattered to
    the grid, from the grid cotangent gbar (n_nodes, c): 3^d row gathers and
    explicit sums (their autodiff transpose is a slow window gather plus
    short reductions on XLA:CPU)."""
    d = len(n_grid)
    n = W.shape[0]
    Wf = W.reshape(n, 3**d)
    qbar = None
    Abar = [None] * d
    Wbar = []
    for j, (off, g) in enumerate(_window_rows(gbar, n_grid, base)):
        wg = Wf[:, j : j + 1] * g
        qbar = wg if qbar is None else qbar + wg
        lin = q4
        for k in range(d):
            if off[k]:
                t = wg if off[k] == 1 else 2.0 * wg
                Abar[k] = t if Abar[k] is None else Abar[k] + t
                lin = lin + float(off[k]) * A4[:, :, k]
        Wbar.append(_esum(g * lin, axis=-1))
    Abar = jnp.stack([a if a is not None else jnp.zeros_like(qbar) for a in Abar], axis=-1)
    return qbar, Abar, jnp.stack(Wbar, axis=-1).reshape(W.shape)


def _scatter_window(n_grid: tuple, vals: jax.Array, base: jax.Array) -> jax.Array:
    d = len(n_grid)
    g = jnp.zeros(tuple(n_grid) + (vals.shape[-1],), vals.dtype)
    g = jax.lax.scatter_add(g, base, vals, jax.lax.ScatterDimensionNumbers(**_window_dnums(d)))
    return g.reshape(-1, vals.shape[-1])


@partial(jax.custom_vjp, nondiff_argnums=(0,))
def _window_p2g(n_grid: tuple, q4, A4, W, base):
    """Grid (n_nodes, c) = sum_p scatter of W_o (q4 + A4 o): one window scatter-add."""
    return _scatter_window(n_grid, _expand(q4, A4, W), base)


def _window_p2g_fwd(n_grid, q4, A4, W, base):
    return _window_p2g(n_grid, q4, A4, W, base), (q4, A4, W, base)


def _window_p2g_bwd(n_grid, res, gbar):
    q4, A4, W, base = res
    qbar, Abar, Wbar = _window_cotangents(n_grid, gbar, q4, A4, W, base)
    return qbar, Abar, Wbar, None


_window_p2g.defvjp(_window_p2g_fwd, _window_p2g_bwd)


def _p2g_values(model: Model, state: State, st: Stencil, tau: jax.Array, impulse):
    """(n, 3, ..., 3, d + 1) contribution of every particle to its stencil nodes.

    Node o (offset) of particle p receives w_op (m_p v_p + A_p (x_o - x_p), m_p)
    with x_o - x_p = (o - fx_p) dx, written as w_op (q_p + dx A_p o) with
    q_p = m_p v_p - dx A_p fx_p, so that the 3^d (d + 1) values are cheap
    elementwise expressions of a few per-particle coefficients.
    """
    # Per-particle coefficients (n, d + 1) and (n, d + 1, d), the mass channel
    # having q = m and no affine part, materialised once (x / 1 with a runtime 1
    # is exact and XLA evaluates a reused division once) so that the expansion
    # to 3^d (d + 1) values does not recompute the stress per value.
    q4, A4 = _p2g_coefficients(model, state, st, tau, impulse)
    return _expand(q4, A4, _stencil_weights(st))


def _p2g_scatter(model: Model, state: State, st: Stencil, tau: jax.Array, impulse):
    """The plain formulation: 3^d scatter-adds of (n, d + 1) rows."""
    m = particle_mass(model)
    vol = model.particle_vol
    scale = -model.dt * 4.0 / (model.dx * model.dx)
    affine = (scale * vol)[:, None, None] * tau + m[:, None, None] * state.C
    mv = m[:, None] * state.v
    if impulse is not None:
        mv = mv + impulse
    grid = jnp.zeros((model.n_nodes, model.dim + 1), state.x.dtype)
    for idx, w, dpos in _node_terms(model, st):
        mom = mv + jnp.einsum("nij,nj->ni", affine, dpos)
        vals = w[:, None] * jnp.concatenate([mom, m[:, None]], axis=-1)
        grid = grid.at[idx].add(vals)
    return grid


def _p2g_gather(model: Model, st: Stencil, rows: jax.Array) -> jax.Array:
    """Gather P2G: every node sums the rows of the particles whose stencil covers it.

    Particles are sorted by base cell; node i reads, for each offset o, the
    particles of cell i - o (at most ``GATHER_CELL_CAPACITY`` of them).  The
    grid is NaN if a cell holds more.
    """
    d = model.dim
    n = rows.shape[0]
    cap = GATHER_CELL_CAPACITY[d]
    strides = _strides(model.n_grid)
    cell = jnp.sum(st.base * jnp.asarray(strides, jnp.int32), axis=-1)
    order = jnp.argsort(cell)
    cell_sorted = cell[order]
    nodes = jnp.arange(model.n_nodes, dtype=jnp.int32)
    start = jnp.searchsorted(cell_sorted, nodes, side="left").astype(jnp.int32)
    count = jnp.searchsorted(cell_sorted, nodes, side="right").astype(jnp.int32) - start
    overflow = jnp.max(count) > cap
    ij = node_index(model)
    slot = jnp.arange(cap, dtype=jnp.int32)
    g = jnp.zeros((model.n_nodes, d + 1), rows.dtype)
    for k, off in enumerate(itertools.product(range(3), repeat=d)):
        src = ij - jnp.asarray(off, jnp.int32)
        inside = jnp.all(src >= 0, axis=-1)
        c = jnp.sum(jnp.maximum(src, 0) * jnp.asarray(strides, jnp.int32), axis=-1)
        valid = inside[:, None] & (slot[None, :] < count[c][:, None])  # (n_nodes, cap)
        pos = jnp.minimum(start[c][:, None] + slot[None, :], n - 1)
        r = rows[order[pos], k]  # (n_nodes, cap, d + 1)
        g = g + jnp.sum(jnp.where(valid[..., None], r, 0.0), axis=1)
    return jnp.where(overflow, jnp.nan, g)


def sort_by_cell(model: Model, state: State):
    """Reorder particles by the flat index of their stencil base cell.

    Particles sharing cells become contiguous, which makes the P2G scatter
    and the G2P gathers touch memory in order.  Physics is unchanged (the
    particle set is the same); every per-particle array of the model and the
    state is permuted.  Re-sort every few hundred substeps as particles mix.

    Returns:
      (model, state, perm) with ``new[i] = old[perm[i]]`` (perm (n,) int32;
      ``jnp.argsort(perm)`` undoes it).
    """
    st = stencil(model, state.x)
    strides = _strides(model.n_grid)
    key = jnp.sum(st.base * jnp.asarray(strides, jnp.int32), axis=-1)
    perm = jnp.argsort(key, stable=True).astype(jnp.int32)
    state = jax.tree_util.tree_map(lambda a: a[perm], state)
    model = model.replace(
        particle_material=model.particle_material[perm],
        particle_vol=model.particle_vol[perm],
        particle_group=model.particle_group[perm],
    )
    return model, state, perm


def node_index(model: Model) -> jax.Array:
    """(n_nodes, d) int32 integer coordinates of every grid node."""
    flat = jax.lax.iota(jnp.int32, model.n_nodes)
    out = []
    for k in reversed(range(model.dim)):
        out.append(flat % model.n_grid[k])
        flat = flat // model.n_grid[k]
    return jnp.stack(out[::-1], axis=-1)


def node_position(model: Model, dtype=None) -> jax.Array:
    """(n_nodes, d) world positions of the grid nodes [m]."""
    dtype = dtype or model.dt.dtype
    return node_index(model).astype(dtype) * model.dx + jnp.asarray(model.origin, dtype)


def empty_node_mass(model: Model, dtype, mean_mass: Optional[jax.Array] = None) -> jax.Array:
    """() node mass [kg] at or below which a node is empty (no velocity, no correction).

    ``EMPTY_NODE_MASS_RATIO`` for ``dtype``'s width (or ``model.empty_mass_ratio``)
    times the mean particle mass ``mean_mass`` (default: that of the model's
    particles).  Every division by a node mass (here and in ``contact``) is
    guarded by it: below it, ``1 / m_i`` and its derivative ``-1 / m_i²``
    overflow float32 (the derivative at m_i < 2e-19 kg).
    """
    ratio = model.empty_mass_ratio
    if ratio is None:
        ratio = EMPTY_NODE_MASS_RATIO[32 if jnp.finfo(dtype).bits <= 32 else 64]
    return ratio * (jnp.mean(particle_mass(model)) if mean_mass is None else mean_mass)


def grid_momentum_to_velocity(model: Model, grid: jax.Array, mean_mass: Optional[jax.Array] = None):
    """v_i = p_i / m_i + dt g on nodes with mass; zero on empty nodes.

    A node is empty below ``EMPTY_NODE_MASS_RATIO`` (or
    ``model.empty_mass_ratio``) times the mean particle mass ``mean_mass``
    (default: that of the model's particles; inside
    :func:`map_particle_shards` pass ``mean_particle_mass(model, shards)``).

    Returns (v (n_nodes, d) [m/s], m (n_nodes,) [kg]).
    """
    d = model.dim
    mass = grid[:, d]
    active = mass > empty_node_mass(model, grid.dtype, mean_mass)
    inv = jnp.where(active, 1.0 / jnp.where(active, mass, 1.0), 0.0)
    v = grid[:, :d] * inv[:, None]
    v = v + jnp.where(active[:, None], model.dt * model.gravity, 0.0)
    return v, mass


def apply_walls(model: Model, v: jax.Array) -> jax.Array:
    """Domain boundary conditions on grid velocities (n_nodes, d).

    Each face acts on its slab of ``model.bound`` node layers only: the slab
    is sliced out, updated and written back in place (a dynamic-update-slice),
    faces in the order x-, x+, y-, y+ (z-, z+), so edges and corners see every
    face they touch (much cheaper than one masked pass over the whole grid).
    """
    d = model.dim
    shape = tuple(model.n_grid)
    vs = v.reshape(shape + (d,))
    b = model.bound
    for k in range(d):
        keep = jnp.asarray(1.0 - np.eye(d)[k], v.dtype)  # zero the normal component
        for side in (0, 1):
            kind = Wall(model.walls[2 * k + side])
            sl = [slice(None)] * d
            sl[k] = slice(0, b) if side == 0 else slice(shape[k] - b, shape[k])
            sl = tuple(sl)
            slab = vs[sl]
            if kind == Wall.STICKY:
                vs = vs.at[sl].set(jnp.zeros_like(slab))
                continue
            vn = slab[..., k : k + 1]
            out = vn < 0 if side == 0 else vn > 0
            vt = slab * keep
            if kind == Wall.FRICTION:
                vt_norm = safe_norm(vt, keepdims=True)
                scale = jnp.maximum(0.0, 1.0 - model.wall_friction * jnp.abs(vn) * safe_div(1.0, vt_norm))
                vt = vt * scale
            vs = vs.at[sl].set(jnp.where(out, vt, slab))
    return vs.reshape(v.shape)


def grid_velocity(model: Model, grid: jax.Array, mean_mass: Optional[jax.Array] = None) -> jax.Array:
    """Grid operation (eq. 2): momentum -> velocity, gravity, walls (grid: (n_nodes, d + 1))."""
    v, _ = grid_momentum_to_velocity(model, grid, mean_mass)
    return apply_walls(model, v)


def g2p_velocity(model: Model, st: Stencil, grid_v: jax.Array):
    """Interpolate grid velocities: returns (v_p (n, d), C_p (n, d, d)).

    3^d row gathers accumulated in one fused loop (faster on CPU than one
    windowed gather of the 3^d x d block per particle).  The VJP is written
    by hand (``_window_g2p``): one window scatter-add for the grid cotangent
    instead of the 3^d row scatters autodiff would emit.
    """
    return _window_g2p(tuple(model.n_grid), float(model.dx), grid_v, _stencil_weights(st), st.fx, st.base)


def _g2p_forward(n_grid, dx, grid_v, W, fx, base):
    d = len(n_grid)
    n = W.shape[0]
    Wf = W.reshape(n, 3**d)
    # B = sum_o w_o v_o (x_o - x_p)^T = dx (sum_o w_o v_o o^T - v fx^T): the
    # offsets o are static, so the first sum only takes the o_k = 1, 2 terms.
    v = None
    M = [None] * d
    for j, (off, g) in enumerate(_window_rows(grid_v, n_grid, base)):
        wv = Wf[:, j : j + 1] * g
        v = wv if v is None else v + wv
        for k in range(d):
            if off[k]:
                t = wv if off[k] == 1 else 2.0 * wv
                M[k] = t if M[k] is None else M[k] + t
    B = jnp.stack(M, axis=-1) - v[:, :, None] * fx[:, None, :]
    return v, B * (4.0 / dx)


@partial(jax.custom_vjp, nondiff_argnums=(0, 1))
def _window_g2p(n_grid, dx, grid_v, W, fx, base):
    return _g2p_forward(n_grid, dx, grid_v, W, fx, base)


def _window_g2p_fwd(n_grid, dx, grid_v, W, fx, base):
    v, C = _g2p_forward(n_grid, dx, grid_v, W, fx, base)
    return (v, C), (grid_v, W, fx, base, v)


def _window_g2p_bwd(n_grid, dx, res, cts):
    grid_v, W, fx, base, v = res
    vbar, Cbar = cts
    s = 4.0 / dx
    # dL/dg_o = w_o (q + A o) with q = vbar - s Cbar fx, A = s Cbar: the P2G window pattern.
    # Materialised: otherwise XLA:CPU recomputes q, A (and the upstream
    # cotangent chain behind Cbar) for each of the 3^d d expanded values.
    A = _materialize(s * Cbar)
    q = _materialize(vbar - _esum(A * fx[:, None, :], axis=-1))
    d = len(n_grid)
    if d == 3:  # padded to 4 floats per row: XLA:CPU scatters those much faster than 3
        q4 = jnp.concatenate([q, jnp.zeros_like(q[:, :1])], axis=-1)
        A4 = jnp.concatenate([A, jnp.zeros_like(A[:, :1])], axis=1)
        gbar = _scatter_window(n_grid, _expand(q4, A4, W), base)[:, :d]
    else:
        gbar = _scatter_window(n_grid, _expand(q, A, W), base)
    _, _, Wbar = _window_cotangents(n_grid, grid_v, q, A, W, base)
    fxbar = -_esum(A * v[:, :, None], axis=1)
    return gbar, Wbar, fxbar, None


_window_g2p.defvjp(_window_g2p_fwd, _window_g2p_bwd)


def g2p(model: Model, state: State, st: Stencil, grid_v: jax.Array, F_new: jax.Array) -> State:
    """Grid-to-particle transfer and advection (eq. 3)."""
    v, C = g2p_velocity(model, st, grid_v)
    return State(x=state.x + model.dt * v, v=v, F=F_new, C=C)


def action_impulse(model: Model, state: State, action: Optional[jax.Array]):
    """Per-particle impulse [N s] from a per-group force action (n_groups, d) [N].

    None when there is no action (or the model has no control groups).
    """
    if action is None or model.n_groups == 0:
        return None
    action = jnp.asarray(action, state.x.dtype)
    if action.shape != (model.n_groups, model.dim):
        raise ValueError(f"action: expected shape {(model.n_groups, model.dim)}, got {action.shape}")
    g = model.particle_group
    f = jnp.where((g >= 0)[:, None], action[jnp.maximum(g, 0)], 0.0)
    return f * model.dt


def external_impulse(model: Model, state: State, action: Optional[jax.Array] = None,
                     f_ext: Optional[jax.Array] = None):
    """Impulse (n, d) [N s] of the group action and the per-particle f_ext over dt.

    Args:
      action: optional (n_groups, d) force [N] on every particle of each group.
      f_ext: optional (n, d) external force [N] per particle (n: the particles
        of ``state``, i.e. of one shard inside :func:`map_particle_shards`).
    Returns:
      (action force + f_ext) dt, or None when both are absent.
    """
    impulse = action_impulse(model, state, action)
    if f_ext is None:
        return impulse
    f_ext = jnp.asarray(f_ext, state.x.dtype)
    if f_ext.shape != state.x.shape:
        raise ValueError(f"f_ext: expected shape {state.x.shape} (n_particles, dim), got {f_ext.shape}")
    j = f_ext * model.dt
    return j if impulse is None else impulse + j


def check_controls(model: Model, action: Optional[jax.Array] = None, f_ext: Optional[jax.Array] = None) -> None:
    """Raise ValueError if ``action`` is not (n_groups, d) or ``f_ext`` not (n_particles, d)."""
    if action is not None and model.n_groups == 0:
        raise ValueError(f"action: the model has no control groups (n_groups=0), so an action of shape "
                         f"{jnp.shape(action)} would be ignored; give particle_group/n_groups to make_model, "
                         f"or pass action=None")
    if action is not None and jnp.shape(action) != (model.n_groups, model.dim):
        raise ValueError(f"action: expected shape {(model.n_groups, model.dim)}, got {jnp.shape(action)}")
    if f_ext is not None and jnp.shape(f_ext) != (model.n_particles, model.dim):
        raise ValueError(f"f_ext: expected shape {(model.n_particles, model.dim)} (n_particles, dim), "
                         f"got {jnp.shape(f_ext)}")


def check_state_shapes(model: Model, state: State) -> None:
    """Raise ValueError if ``state``'s arrays do not match ``model`` (checked at trace time, free).

    x, v: (n_particles, d); F, C: (n_particles, d, d).
    """
    n, d = model.n_particles, model.dim
    for name, shape in (("x", (n, d)), ("v", (n, d)), ("F", (n, d, d)), ("C", (n, d, d))):
        got = jnp.shape(getattr(state, name))
        if got != shape:
            raise ValueError(f"state.{name}: expected shape {shape} for this model ({n} particles, {d}D), "
                             f"got {got} (a state built for another model?)")


def step(model: Model, state: State, action: Optional[jax.Array] = None,
         f_ext: Optional[jax.Array] = None) -> State:
    """Advance the MPM state by one substep ``model.dt``.

    Args:
      model: static grid and parameters.
      state: particle state.
      action: optional (n_groups, d) force [N] on every particle of each
        control group.
      f_ext: optional (n_particles, d) external force [N] on each particle.
        Both are added as the impulse f dt in P2G.
    Returns:
      the new State.

    With ``model.particle_shards`` = k > 1 the particle stages run on n/k
    particles per local device (:func:`map_particle_shards`) and the k grids
    are summed; the result equals k = 1 up to the order of that sum.
    """
    check_state_shapes(model, state)
    check_controls(model, action, f_ext)
    out, _ = map_particle_shards(model, _step_local, state, action, f_ext, particle_args=(1,))
    return out


def _step_local(model: Model, state: State, action, f_ext, *, shards: "ParticleShards"):
    st = stencil(model, state.x)
    F_new, tau = constitutive(model, state.F, state.C)
    grid = shards.psum(p2g(model, state, st, tau, external_impulse(model, state, action, f_ext)))
    grid_v = grid_velocity(model, grid, mean_mass=mean_particle_mass(model, shards))
    return g2p(model, state, st, grid_v, F_new), None


@dataclasses.dataclass(frozen=True)
class ParticleShards:
    """How the particles are split, as seen by a function run by :func:`map_particle_shards`.

    Attributes:
      k:         number of shards (1: not sharded, the function sees every particle)
      axis_name: the shard_map axis (``SHARD_AXIS``), None when k = 1
    """

    k: int = 1
    axis_name: Optional[str] = None

    def psum(self, tree):
        """Sum a pytree over the shards (the identity when k = 1)."""
        return tree if self.k == 1 else jax.lax.psum(tree, self.axis_name)

    def particle_index(self, n_local: int) -> jax.Array:
        """(n_local,) int32 global indices of this shard's particles (shards are contiguous)."""
        local = jnp.arange(n_local, dtype=jnp.int32)
        if self.k == 1:
            return local
        return local + jax.lax.axis_index(self.axis_name).astype(jnp.int32) * n_local


def mean_particle_mass(model: Model, shards: Optional[ParticleShards] = None) -> jax.Array:
    """() mean particle mass [kg] over all particles (over every shard inside
    :func:`map_particle_shards`): the reference of the empty-node threshold."""
    m = particle_mass(model)
    if shards is None or shards.k == 1:
        return jnp.mean(m)
    return shards.psum(jnp.sum(m)) / (m.shape[0] * shards.k)


def map_particle_shards(model: Model, fn, state: State, *args, particle_args: Sequence[int] = ()):
    """Run a particle-parallel function over ``model.particle_shards`` local devices.

    ``fn(model, state, *args, shards=ParticleShards) -> (particle_out, shared_out)``
    is written for the particles it is given: with k = ``model.particle_shards``
    > 1 it runs once per device (``jax.shard_map``) on n/k particles (the
    per-particle fields of ``model``, the ``state`` and the ``args`` listed in
    ``particle_args`` are split along their first axis; every other argument is
    replicated).  Grid quantities it scatters must be summed with
    ``shards.psum`` before they are used, so that every device holds the same
    grid; ``shared_out`` must be the same on every device (sum per-shard
    contributions with ``shards.psum``).  ``particle_out`` (per-particle
    leaves) is gathered back in particle order.  With k = 1, ``fn`` is simply
    called with ``shards=ParticleShards()`` (its psum is the identity).

    No collective (psum) may sit inside a branch (``lax.cond``/``switch``)
    whose index differs between shards.

    Args:
      model: the MPM model (its ``particle_shards`` decides the split).
      fn: the per-shard function (static).
      state: the particle state, split over the shards.
      *args: further arguments (pytrees; None allowed).
      particle_args: indices into ``args`` of per-particle arguments
        (leading axis n_particles), split like the state.
    Returns:
      (particle_out, shared_out) as returned by ``fn`` on the whole scene.
    Raises:
      ValueError if the particles do not split into k equal shards or k
      exceeds the local devices.
    """
    k = model.particle_shards
    if k <= 1:
        return fn(model, state, *args, shards=ParticleShards())
    from jax.sharding import Mesh, PartitionSpec

    if model.n_particles % k:
        raise ValueError(f"particle_shards: {model.n_particles} particles do not split into {k} equal shards")
    mesh = Mesh(np.asarray(_shard_devices(k)), (SHARD_AXIS,))
    part, rep = PartitionSpec(SHARD_AXIS), PartitionSpec()
    model_spec = jax.tree_util.tree_map(lambda _: rep, model).replace(
        particle_material=part, particle_vol=part, particle_group=part)
    state_spec = jax.tree_util.tree_map(lambda _: part, state)
    split = set(int(i) for i in particle_args)
    arg_specs = tuple(jax.tree_util.tree_map(lambda _: part if i in split else rep, a) for i, a in enumerate(args))
    shards = ParticleShards(k=k, axis_name=SHARD_AXIS)
    out_shape = jax.eval_shape(lambda m, s, *a: fn(m, s, *a, shards=ParticleShards()), model, state, *args)
    out_specs = (jax.tree_util.tree_map(lambda _: part, out_shape[0]), jax.tree_util.tree_map(lambda _: rep, out_shape[1]))
    f = jax.shard_map(lambda m, s, *a: fn(m, s, *a, shards=shards), mesh=mesh,
                      in_specs=(model_spec, state_spec) + arg_specs, out_specs=out_specs, check_vma=False)
    return f(model, state, *args)


def _shard_devices(k: int):
    devices = jax.local_devices()
    if k > len(devices):
        raise ValueError(f"particle_shards: {k} shards but only {len(devices)} local devices ({devices[0].platform})")
    return devices[:k]


def default_particle_shards(n_particles: int) -> int:
    """Shards ``make_model`` picks by default.

    The number of local CPU devices, reduced until n splits evenly into shards
    of at least ``SHARD_MIN_PARTICLES``; 1 on a GPU or with a single device.
    How many CPU devices JAX has is decided before JAX starts: by
    ``softmac_jax.configure_cpu()`` (which asks for ``min(cores, 2)``), by
    ``jax.config.update("jax_num_cpu_devices", n)``, or by XLA's
    ``--xla_force_host_platform_device_count``; JAX's default is one.
    """
    devices = jax.local_devices()
    k = len(devices)
    if k < 2 or devices[0].platform != "cpu":
        return 1
    while k > 1 and (n_particles % k or n_particles // k < SHARD_MIN_PARTICLES):
        k -= 1
    return k


def rollout(
    model: Model,
    state: State,
    actions: Optional[jax.Array] = None,
    f_ext: Optional[jax.Array] = None,
    n_steps: Optional[int] = None,
    *,
    checkpoint: Policy = "none",
    observe=None,
):
    """Run substeps of :func:`step` with ``softmac_jax.scan.checkpointed_scan``.

    Args:
      actions: optional (T, n_groups, d) per-substep group forces [N].
      f_ext: optional (T, n_particles, d) per-substep particle forces [N].
      n_steps: number of substeps; defaults to T of ``actions`` / ``f_ext``
        (required when both are None; must equal T otherwise).
      checkpoint: gradient-checkpoint policy: "none", "step", an int K
        (every K substeps) or "sqrt" (nested sqrt(T)); see ``scan.py``.
      observe: optional ``f(state) -> pytree`` recorded after every substep.
    Returns:
      (final state, observations stacked with a leading (n_steps,) axis, or
      None when ``observe`` is None).
    """
    n_steps = _rollout_length(n_steps, actions=actions, f_ext=f_ext)

    def body(s, xs):
        a, f = xs
        s = step(model, s, a, f)
        return s, (observe(s) if observe is not None else None)

    return checkpointed_scan(body, state, (actions, f_ext), n_steps, checkpoint)


def _rollout_length(n_steps: Optional[int], **xs) -> int:
    """n_steps, or the common leading length of the given per-step inputs."""
    lengths = {k: int(jnp.shape(v)[0]) for k, v in xs.items() if v is not None}
    if n_steps is None:
        if not lengths:
            raise ValueError("rollout: give n_steps or per-step inputs (" + ", ".join(xs) + ")")
        n_steps = next(iter(lengths.values()))
    for k, t in lengths.items():
        if t != n_steps:
            raise ValueError(f"{k}: leading axis {t} does not match n_steps={n_steps}")
    return int(n_steps)


# ---------------------------------------------------------------------------
# Diagnostics
# ---------------------------------------------------------------------------


def momentum(model: Model, state: State) -> jax.Array:
    """(d,) total linear momentum [kg m/s]."""
    return jnp.sum(particle_mass(model)[:, None] * state.v, axis=0)


def angular_momentum(model: Model, state: State, about=None) -> jax.Array:
    """Total angular momentum including the APIC affine part.

    L = sum_p m_p (x_p - c) x v_p + m_p (dx^2/4) eps : C_p^T  (Jiang et al.
    2015; D_p = dx^2/4 I for quadratic B-splines).  Returns () in 2D, (3,) in 3D.
    """
    m = particle_mass(model)
    r = state.x - (0.0 if about is None else jnp.asarray(about, state.x.dtype))
    D = model.dx * model.dx / 4.0
    C = state.C
    if model.dim == 2:
        orb = r[:, 0] * state.v[:, 1] - r[:, 1] * state.v[:, 0]
        aff = D * (C[:, 1, 0] - C[:, 0, 1])
        return jnp.sum(m * (orb + aff))
    orb = jnp.cross(r, state.v)
    aff = D * jnp.stack([C[:, 2, 1] - C[:, 1, 2], C[:, 0, 2] - C[:, 2, 0], C[:, 1, 0] - C[:, 0, 1]], -1)
    return jnp.sum(m[:, None] * (orb + aff), axis=0)


def kinetic_energy(model: Model, state: State) -> jax.Array:
    """() particle kinetic energy 1/2 sum m v^2 [J] (excluding the affine part)."""
    return 0.5 * jnp.sum(particle_mass(model) * jnp.sum(state.v**2, -1))


def check_state(model: Model, state: State) -> dict:
    """Host-side health report: NaNs and particles outside the wall band."""
    x = np.asarray(state.x)
    lo, hi = interior_bounds(model.origin, model.n_grid, model.dx, model.bound)
    finite = all(np.all(np.isfinite(np.asarray(a))) for a in (state.x, state.v, state.F, state.C))
    outside = int(np.sum(np.any((x < lo) | (x > hi), axis=-1)))
    return dict(finite=bool(finite), n_outside=outside)


# ---------------------------------------------------------------------------
# Host-side scene building and validation
# ---------------------------------------------------------------------------


def sample_box(lo, hi, dx: float, per_cell_axis: int = 2, jitter: float = 0.0, seed: int = 0):
    """Particles on a regular lattice filling the box [lo, hi] (host, numpy).

    Spacing dx / per_cell_axis, offset by half a spacing from the faces;
    optional uniform jitter as a fraction of the spacing.  Returns
    (x (n, d), vol (n,)) with vol = spacing^d.
    """
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    h = dx / per_cell_axis
    counts = np.maximum(1, np.round((hi - lo) / h).astype(int))
    axes = [lo[k] + (np.arange(counts[k]) + 0.5) * (hi[k] - lo[k]) / counts[k] for k in range(len(lo))]
    x = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, len(lo))
    if jitter:
        rng = np.random.default_rng(seed)
        x = x + rng.uniform(-0.5, 0.5, x.shape) * jitter * h
    cell = np.prod((hi - lo) / counts)
    return x, np.full(x.shape[0], cell)


def sample_ball(center, radius: float, dx: float, per_cell_axis: int = 2):
    """Lattice particles inside a ball (disc in 2D): (x (n, d), vol (n,))."""
    c = np.asarray(center, float)
    x, vol = sample_box(c - radius, c + radius, dx, per_cell_axis)
    keep = np.sum((x - c) ** 2, -1) <= radius**2
    return x[keep], vol[keep]


def interior_bounds(origin, n_grid, dx: float, bound: int):
    """Where particles may be: [(bound - 1) dx, (n - bound) dx] from the origin.

    The walls act on the nodes 0 .. bound-1 and n-bound .. n-1, so material at
    rest against a wall sits about one node inside the band; this interval
    admits that and keeps every stencil (base .. base+2) on the grid for
    bound >= 2.  Returns (lo (d,), hi (d,)) [m].
    """
    o = np.asarray(origin, float)
    return o + (bound - 1) * dx, o + (np.asarray(n_grid) - bound) * dx


def _as_walls(walls, dim):
    if isinstance(walls, (str, Wall, int)):
        walls = [walls] * (2 * dim)
    walls = list(walls)
    if len(walls) != 2 * dim:
        raise ValueError(f"walls: need {2 * dim} entries (lo/hi per axis), got {len(walls)}")
    out = []
    for w in walls:
        if isinstance(w, str):
            try:
                w = Wall[w.upper()]
            except KeyError:
                raise ValueError(f"walls: unknown wall type {w!r}; use sticky, slip or friction") from None
        out.append(Wall(w))
    return tuple(out)


def make_model(
    *,
    dim: int,
    n_grid,
    dt: float,
    materials: Sequence[dict],
    particle_x,
    particle_vol,
    particle_material=None,
    particle_v=None,
    particle_group=None,
    n_groups: int = 0,
    domain_lo=0.0,
    domain_size: Optional[float] = None,
    dx: Optional[float] = None,
    gravity=None,
    walls="slip",
    wall_friction: float = 0.0,
    bound: int = 3,
    cfl_limit: float = 0.5,
    on_cfl: str = "error",
    dtype=None,
    particle_shards: Optional[int] = None,
) -> Model:
    """Build and validate a ``Model`` on the host.

    Args:
      dim: 2 or 3.
      n_grid: nodes per axis (int or (d,)); each >= 8.
      dt: substep [s].
      materials: one dict per slot: ``kind`` (Material or name) and any of
        E [Pa], nu, rho [kg/m^d], yield_stress [Pa], friction_angle [deg],
        viscosity [Pa s].
      particle_x: (n, d) initial positions [m] (validated against the walls).
      particle_vol: (n,) or scalar initial particle volume [m^d].
      particle_material: (n,) slot per particle (default all 0).
      particle_v: (n, d) initial velocities, only used for the CFL check.
      particle_group: (n,) control group per particle, -1 for none.
      n_groups: number of control groups (actions have shape (n_groups, d)).
      domain_lo: world position of grid node 0 (scalar or (d,)) [m].
      dx / domain_size: grid spacing, or the domain's edge length
        (dx = domain_size / n_grid); default domain_size 1.
      gravity: (d,) [m/s^2]; default -9.8 along y (axis 1).
      walls: one Wall (or name) for all faces, or 2d entries (lo, hi per axis).
      wall_friction: Coulomb coefficient for FRICTION walls.
      bound: wall band width in nodes (>= 2); particles must lie in
        interior_bounds(...) = [(bound - 1) dx, (n - bound) dx] from domain_lo.
      cfl_limit: bound on c dt / dx (c: the fastest wave speed) and on
        |v| dt / dx for the initial velocities.
      on_cfl: "error" (default) or "warn" when the bound is exceeded.
      dtype: float dtype of the dynamic leaves (default: JAX's default float).
      particle_shards: local devices ``step`` splits the particles over
        (default ``default_particle_shards(n)``: the CPU devices for scenes of
        >= SHARD_MIN_PARTICLES per device, else 1).  Results agree with
        particle_shards=1 up to the round-off of the grid sum's order.

    Raises:
      ValueError naming the offending field.
    """
    if dim not in (2, 3):
        raise ValueError(f"dim: must be 2 or 3, got {dim}")
    n_grid = tuple(int(n) for n in np.broadcast_to(np.asarray(n_grid), (dim,)))
    if min(n_grid) < 8:
        raise ValueError(f"n_grid: need at least 8 nodes per axis, got {n_grid}")
    if bound < 2 or 2 * bound + 3 > min(n_grid):
        raise ValueError(f"bound: wall band of {bound} nodes does not fit a grid of {n_grid}")
    if dx is None:
        dx = (1.0 if domain_size is None else float(domain_size)) / max(n_grid)
    dx = float(dx)
    if not dx > 0:
        raise ValueError(f"dx: must be > 0, got {dx}")
    if not (math.isfinite(float(dt)) and dt > 0):
        raise ValueError(f"dt: must be finite and > 0, got {dt}")
    if not math.isfinite(dx):
        raise ValueError(f"dx: must be finite, got {dx}")
    if on_cfl not in ("error", "warn"):
        raise ValueError(f"on_cfl: 'error' or 'warn', got {on_cfl!r}")
    origin = tuple(float(o) for o in np.broadcast_to(np.asarray(domain_lo, float), (dim,)))
    if not np.all(np.isfinite(origin)):
        raise ValueError(f"domain_lo: must be finite, got {list(origin)}")
    dtype = dtype or jnp.zeros(()).dtype

    x = np.asarray(particle_x, float)
    if x.ndim != 2 or x.shape[1] != dim:
        raise ValueError(f"particle_x: expected shape (n, {dim}), got {x.shape}")
    n = x.shape[0]
    if n == 0:
        raise ValueError("particle_x: no particles")
    if not np.all(np.isfinite(x)):
        raise ValueError("particle_x: contains NaN or inf")
    vol = np.broadcast_to(np.asarray(particle_vol, float), (n,)) if np.ndim(particle_vol) == 0 else np.asarray(particle_vol, float)
    if vol.shape != (n,):
        raise ValueError(f"particle_vol: expected shape ({n},), got {vol.shape}")
    if not np.all(np.isfinite(vol)):
        raise ValueError("particle_vol: contains NaN or inf")
    if np.any(vol <= 0):
        raise ValueError("particle_vol: volumes must be > 0")
    mat = np.zeros(n, np.int32) if particle_material is None else np.asarray(particle_material)
    if mat.shape != (n,):
        raise ValueError(f"particle_material: expected shape ({n},), got {mat.shape}")
    if len(materials) == 0:
        raise ValueError("materials: need at least one material")
    if mat.min() < 0 or mat.max() >= len(materials):
        raise ValueError(f"particle_material: slots must be in [0, {len(materials)}), got range [{mat.min()}, {mat.max()}]")
    grp = np.full(n, -1, np.int32) if particle_group is None else np.asarray(particle_group, np.int32)
    if grp.shape != (n,):
        raise ValueError(f"particle_group: expected shape ({n},), got {grp.shape}")
    if isinstance(n_groups, bool) or not isinstance(n_groups, (int, np.integer)) or n_groups < 0:
        raise ValueError(f"n_groups: must be an int >= 0, got {n_groups!r}")
    if grp.max() >= n_groups:
        raise ValueError(f"particle_group: group {grp.max()} >= n_groups={n_groups}")
    if grp.min() < -1:
        raise ValueError(f"particle_group: groups are -1 (none) or in [0, n_groups), got {grp.min()}")
    if not (math.isfinite(float(wall_friction)) and float(wall_friction) >= 0):
        raise ValueError(f"wall_friction: must be finite and >= 0, got {wall_friction}")

    lo_ok, hi_ok = interior_bounds(origin, n_grid, dx, bound)
    outside = np.any((x < lo_ok) | (x > hi_ok), axis=-1)
    if np.any(outside):
        i = int(np.argmax(outside))
        raise ValueError(
            f"particle_x: {int(outside.sum())} particles outside the domain interior "
            f"[{lo_ok.tolist()}, {hi_ok.tolist()}] (domain minus the {bound}-node wall band), e.g. #{i} at {x[i].tolist()}"
        )

    kinds, cols = [], {k: [] for k in ("E", "nu", "rho", "yield_stress", "friction_angle", "viscosity")}
    defaults = dict(E=1e4, nu=0.2, rho=1e3, yield_stress=1e3, friction_angle=30.0, viscosity=0.0)
    c_max = 0.0
    for i, spec in enumerate(materials):
        spec = dict(spec)
        kind = spec.pop("kind", Material.ELASTIC)
        if isinstance(kind, str):
            try:
                kind = Material[kind.upper()]
            except KeyError:
                raise ValueError(f"materials[{i}].kind: unknown material {kind!r}") from None
        kind = Material(kind)
        unknown = set(spec) - set(defaults)
        if unknown:
            raise ValueError(f"materials[{i}]: unknown fields {sorted(unknown)}")
        vals = {**defaults, **spec}
        for k, val in spec.items():
            if not np.all(np.isfinite(np.asarray(val, float))):
                raise ValueError(f"materials[{i}].{k}: must be finite, got {val}")
        if not vals["E"] > 0:
            raise ValueError(f"materials[{i}].E: Young's modulus must be > 0, got {vals['E']}")
        if not -1.0 < vals["nu"] < 0.5:
            raise ValueError(f"materials[{i}].nu: Poisson ratio must be in (-1, 0.5), got {vals['nu']}")
        if kind == Material.LIQUID and not vals["nu"] > 0:
            raise ValueError(
                f"materials[{i}].nu: a liquid's bulk modulus is lam = E nu / ((1 + nu)(1 - 2 nu)) (mu = 0), "
                f"so nu must be in (0, 0.5); got {vals['nu']}"
            )
        if not vals["rho"] > 0:
            raise ValueError(f"materials[{i}].rho: density must be > 0, got {vals['rho']}")
        if kind == Material.PLASTIC and not vals["yield_stress"] > 0:
            raise ValueError(f"materials[{i}].yield_stress: must be > 0, got {vals['yield_stress']}")
        if kind == Material.SAND and not 0 < vals["friction_angle"] < 90:
            raise ValueError(f"materials[{i}].friction_angle: must be in (0, 90) degrees, got {vals['friction_angle']}")
        if vals["viscosity"] < 0:
            raise ValueError(f"materials[{i}].viscosity: must be >= 0, got {vals['viscosity']}")
        kinds.append(kind)
        for k in cols:
            cols[k].append(float(vals[k]))
        if np.any(mat == i):
            c_max = max(c_max, wave_speed(kind, vals["E"], vals["nu"], vals["rho"]))

    cfl = c_max * dt / dx
    msgs = []
    if cfl > cfl_limit:
        msgs.append(f"dt: CFL number c dt / dx = {cfl:.3g} exceeds {cfl_limit} (wave speed c = {c_max:.4g} m/s, dx = {dx:.4g} m); use dt <= {cfl_limit * dx / c_max:.3g} s")
    if gravity is None:
        gravity = np.zeros(dim)
        gravity[1] = -9.8
    gravity = np.asarray(gravity, float)
    if gravity.shape != (dim,):
        raise ValueError(f"gravity: expected shape ({dim},), got {gravity.shape}")
    if not np.all(np.isfinite(gravity)):
        raise ValueError(f"gravity: must be finite, got {gravity.tolist()}")
    if particle_v is not None:
        v = np.asarray(particle_v, float)
        if v.shape != x.shape:
            raise ValueError(f"particle_v: expected shape {x.shape}, got {v.shape}")
        if not np.all(np.isfinite(v)):
            raise ValueError("particle_v: contains NaN or inf")
        vcfl = float(np.max(np.linalg.norm(v, axis=-1))) * dt / dx
        if vcfl > cfl_limit:
            msgs.append(f"dt: particle CFL |v| dt / dx = {vcfl:.3g} exceeds {cfl_limit}")
    # Gravity-driven speeds: a particle reaches sqrt(2 |g| h) falling the height h from its start to
    # the far interior wall along g; the same bound applies to that speed.
    g_norm = float(np.linalg.norm(gravity))
    if g_norm > 0:
        g_hat = gravity / g_norm
        lo_b = np.asarray(origin) + (bound - 1) * dx
        hi_b = np.asarray(origin) + (np.asarray(n_grid) - bound) * dx
        far = np.where(g_hat > 0, hi_b, lo_b)
        h_fall = max(0.0, float(np.max((far[None, :] - x) @ g_hat)))
        v_fall = math.sqrt(2.0 * g_norm * h_fall)
        fcfl = v_fall * dt / dx
        if fcfl > cfl_limit:
            msgs.append(f"dt: free-fall CFL sqrt(2 |g| h) dt / dx = {fcfl:.3g} exceeds {cfl_limit} (a particle "
                        f"falling h = {h_fall:.4g} m to the domain's far wall along gravity reaches "
                        f"{v_fall:.4g} m/s; dx = {dx:.4g} m); use dt <= {cfl_limit * dx / v_fall:.3g} s")
    for msg in msgs:
        if on_cfl == "error":
            raise ValueError(msg)
        warnings.warn(msg, stacklevel=2)
    n = x.shape[0]
    if particle_shards is None:
        particle_shards = default_particle_shards(n)
    elif isinstance(particle_shards, bool) or not isinstance(particle_shards, (int, np.integer)) or particle_shards < 1:
        raise ValueError(f"particle_shards: must be an int >= 1, got {particle_shards!r}")
    elif n % particle_shards:
        raise ValueError(f"particle_shards: {n} particles do not split into {particle_shards} equal shards")
    else:
        _shard_devices(int(particle_shards))
    arr = lambda a: jnp.asarray(a, dtype)  # noqa: E731
    return Model(
        dim=dim,
        n_grid=n_grid,
        dx=dx,
        origin=origin,
        bound=int(bound),
        walls=_as_walls(walls, dim),
        kinds=tuple(int(k) for k in kinds),
        n_groups=int(n_groups),
        dt=arr(dt),
        gravity=arr(gravity),
        wall_friction=arr(wall_friction),
        materials=MaterialParams(**{k: arr(v) for k, v in cols.items()}),
        particle_material=jnp.asarray(mat, jnp.int32),
        particle_vol=arr(vol),
        particle_group=jnp.asarray(grp, jnp.int32),
        particle_shards=int(particle_shards),
    )


def init_state(model: Model, x, v=None) -> State:
    """Undeformed state at positions x (n, d) with velocities v (default 0).

    Raises:
      ValueError: x or v of the wrong shape, or (when given as concrete arrays,
        not traced) containing NaN or inf.
    """
    dtype = model.dt.dtype
    x = jnp.asarray(x, dtype)
    if x.ndim != 2 or x.shape != (model.n_particles, model.dim):
        raise ValueError(f"x: expected shape ({model.n_particles}, {model.dim}), got {x.shape}")
    n, d = x.shape
    v = jnp.zeros_like(x) if v is None else jnp.asarray(v, dtype)
    if v.shape != x.shape:
        raise ValueError(f"v: expected shape {x.shape}, got {v.shape}")
    for name, a in (("x", x), ("v", v)):
        if not isinstance(a, jax.core.Tracer) and not np.isfinite(np.asarray(a)).all():  # host check, no compile
            raise ValueError(f"{name}: contains NaN or inf")
    eye = jnp.broadcast_to(jnp.eye(d, dtype=dtype), (n, d, d))
    return State(x=x, v=v, F=eye, C=jnp.zeros((n, d, d), dtype))

