"""Contact between MPM particles and colliders: a coupling stage of the MPM substep.

::

    contact.step(model, state, colliders, cstates, config=None, action=None, f_ext=None)
        -> (new mpm.State, reactions)
    contact.step_with_info(...) -> (new mpm.State, reactions, aux)

``contact.step`` is one MPM substep (``mpm.step``, same ``action`` (n_groups, d)
[N] and ``f_ext`` (n_particles, d) [N]) with contact against the colliders held
at their states ``cstates`` during the substep.  ``reactions`` is a tuple with
one entry per collider, in the collider's own form: for a rigid collider
(``sdf.Collider`` posed by ``sdf.ColliderState``) a (d + n_rot,) array
[force N, torque N m] (n_rot = 3 in 3D, 1 in 2D), world frame, the torque about
the collider's reference point ``ColliderState.position`` (whose velocity is
``ColliderState.velocity``).  The reaction is the momentum the contact takes out
of the particles in the substep divided by dt, so momentum is balanced to
round-off.  ``aux`` holds diagnostics (``"eq4_before"``/``"eq4_after"`` with
``ContactConfig.diagnostics``).  A scene with no colliders compiles no contact
code (plain ``mpm.step``, reactions ``()``).

Three interchangeable models (SoftMAC paper §III, Fig. 3), chosen by the
static ``ContactConfig.kind``:

* ``GRID``: a boundary condition on grid velocities at the node positions,
  after gravity and before the domain walls.  With the collider's signed
  distance d, outward normal n, point velocity v_c and v_rel = v - v_c,
  v_n = v_rel . n: the approaching normal part is removed,
  v_t = v_rel - min(v_n, 0) n, Coulomb friction for v_n < 0
  (v_t <- v_t max(0, 1 + mu v_n / |v_t|)), and the result is blended with
  s = min(exp(-beta d), 1): v = v_c + (1 - s) v_rel + s v_t, on nodes with
  s > GRID_ACTIVE_S or d <= 0.  The reaction is summed over the nodes the
  collider changed.
* ``PARTICLE``: a penalty spring on particles in the band d < d_hat, added as
  an impulse in P2G.  **The stiffness k is per unit mass** [1/s^2]: the force
  on particle p is f = -k m_p (d - d_hat) n (the spring starts d_hat outside
  the surface), plus Coulomb friction |f_t| <= mu |f|, capped so that it does
  not reverse v_t in one substep.  The reaction is minus the sum of the
  penalty forces.
* ``FORECAST`` (paper §III-B): P2G; grid operation v_hat = p/m + dt g and the
  domain walls; a forecast G2P v_init = W^T v_hat; the particle boundary
  condition BC_p on particles with d <= d_hat (start-of-step positions): for
  approaching particles drop v_n and apply friction (eq. 6), blend with s (for
  d > 0), then "move to the nearest legal position": if x* = x + v dt
  penetrates (d* < 0), v -= (d*/dt) n(x*); this gives v_tgt.  Then the grid
  velocities are corrected towards argmin_v ||W^T v - v_tgt||^2 (eq. 4) by
  ``iterations`` steps of gradient descent (eq. 5; one step by default) or of
  conjugate gradients, the walls are re-applied, and the final G2P runs on the
  corrected grid.  The descent step (``normalize``, default) is mass-weighted
  and preconditioned by the node masses, v_i <- v_i - alpha (sum_p w_ip m_p
  r_p) / m_i with r = W^T v - v_tgt: the residual is transferred like a
  velocity, which makes alpha independent of the particle density (for equal
  masses it is eq. 5 with the step divided by sum_p w_ip).  The paper's
  un-normalised eq. 5 is ``normalize=False`` (the paper's alpha = 0.2).  The
  reaction is the grid momentum change of the correction (exactly the
  particles' momentum change); with several colliders each particle's change
  is shared by its per-collider target changes (a particle no collider
  targeted goes to its nearest collider).

Colliders.  Each model talks to a collider only through a small protocol
(:func:`collider_interface`): a **query** at points x (n, d) (particles or grid
nodes) returns a :class:`ContactQuery` (signed distance, outward normal, the
velocity of the collider's surface point there, plus any data the collider
needs later), and a **reaction** turns the per-point forces the particles exert
on the collider at those query points into the collider's own reaction form
(it must be linear in the forces: sharded scenes sum per-shard reactions).
Rigid ``sdf.Collider`` s are built in.  Any other collider (e.g. a cloth mesh)
plugs in without changes here by being a pytree with ``friction``, ``d_hat``
and ``softness`` leaves and ``replace``, and two methods (a third optional)::

    collider.contact_query(cstate, x) -> ContactQuery
    collider.contact_reaction(cstate, query, force) -> reaction (any pytree)
    collider.contact_forecast_query(cstate, query, x_star) -> ContactQuery       (optional)
    collider.contact_query_particles(cstate, x, index) -> ContactQuery          (optional)

The last is the FORECAST model's "would the advected particle penetrate" test
at x* = x + v dt, given the query at the particles' positions x (a traced
collider such as a cloth needs where the particle started); without it,
``contact_query(cstate, x_star)`` is used.  ``contact_query_particles``, if
present, serves the queries at particles: ``index`` (m,) int32 are the global
indices of the queried particles (a band buffer's subset, or one shard's
particles under ``particle_shards``), so that a collider with per-particle state
can look it up; ``contact_query`` then only serves the grid nodes.
``query.x`` are the points the forces of ``contact_reaction`` act at ((n, d)
forces on the collider [N]).

Sharding: with ``model.particle_shards`` = k > 1 the particle stages run on
n/k particles per device through ``mpm.map_particle_shards`` (grid quantities
and reactions summed over the shards); the result equals k = 1 up to the
order of those sums.

Parameters: ``get_params(colliders, config)`` / ``apply_params(colliders,
config, params)`` read and write a :class:`Params` pytree (friction, d_hat,
softness per collider; penalty stiffness and alpha).  Measurements behind the
defaults are in ``docs/contact.md``.
"""

from __future__ import annotations

import enum
import functools
import math
from typing import Any, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from softmac_jax import mpm
from softmac_jax import sdf
from softmac_jax.math import safe_div, safe_norm, sum_last
from softmac_jax.types import check_finite_params, pytree_dataclass, static_field

#: Default forecast step of the mass-normalised descent.  The preconditioned
#: operator diag(m)^-1 W M W^T has eigenvalues in (0, 1] (1 for a residual
#: uniform over a node's particles), so any alpha < 2 descends; on the Table II
#: ring the one-step eq. 4 decrease peaks near 1.5 (benchmarks/contact_alpha.py).
DEFAULT_ALPHA = 1.5
#: Default step of the plain eq. 5 (normalize=False): the paper's 0.2.
DEFAULT_ALPHA_PLAIN = 0.2
#: Grid-model activation: nodes with s = exp(-beta d) above this (or d <= 0).
GRID_ACTIVE_S = 0.1


class ContactModel(enum.IntEnum):
    """Which contact model ``ContactConfig.kind`` selects (see the module docstring)."""

    GRID = 0
    PARTICLE = 1
    FORECAST = 2


@pytree_dataclass
class ContactConfig:
    """Which contact model, and its parameters (build with :meth:`create`).

    Attributes:
      kind:          static ContactModel
      iterations:    static number of correction iterations (FORECAST)
      solver:        static "descent" (eq. 5, repeated) or "cg" (FORECAST)
      normalize:     static, mass-normalised descent step (FORECAST)
      reapply_walls: static, re-apply the domain walls after the correction
      diagnostics:   static, also return the eq. 4 objective before/after in aux
      band_capacity: static, fraction of the particles the one-step forecast
                     gathers into its largest band buffer (smaller buffers
                     halve it, ``band_buffer_sizes``; 0: always all particles;
                     more band particles fall back to all, same result)
      alpha:         () step size of the descent (FORECAST)
      stiffness:     () penalty stiffness per unit mass k [1/s^2] (PARTICLE)
    """

    kind: int = static_field(default=int(ContactModel.FORECAST))
    iterations: int = static_field(default=1)
    solver: str = static_field(default="descent")
    normalize: bool = static_field(default=True)
    reapply_walls: bool = static_field(default=True)
    diagnostics: bool = static_field(default=False)
    band_capacity: float = static_field(default=0.25)
    alpha: jax.Array = 1.0
    stiffness: jax.Array = 1e4

    @staticmethod
    def create(kind="forecast", *, alpha=None, stiffness=1e4, iterations=1, solver="descent",
               normalize=True, reapply_walls=True, diagnostics=False, band_capacity=0.25):
        """A validated config; ``kind`` is a ContactModel or its name.

        alpha defaults to DEFAULT_ALPHA (normalised) or DEFAULT_ALPHA_PLAIN.

        Raises:
          ValueError naming the offending argument.
        """
        if isinstance(kind, str):
            try:
                kind = ContactModel[kind.upper()]
            except KeyError:
                raise ValueError(f"kind: unknown contact model {kind!r}; use grid, particle or forecast") from None
        if solver not in ("descent", "cg"):
            raise ValueError(f"solver: 'descent' or 'cg', got {solver!r}")
        if isinstance(iterations, bool) or not isinstance(iterations, (int, np.integer)) or iterations < 1:
            raise ValueError(f"iterations: must be an int >= 1, got {iterations!r}")
        if alpha is None:
            alpha = DEFAULT_ALPHA if normalize else DEFAULT_ALPHA_PLAIN
        if not (np.isfinite(alpha) and alpha > 0):
            raise ValueError(f"alpha: must be finite and > 0, got {alpha}")
        if not (np.isfinite(stiffness) and stiffness >= 0):
            raise ValueError(f"stiffness: must be finite and >= 0, got {stiffness}")
        if not 0.0 <= band_capacity <= 1.0:
            raise ValueError(f"band_capacity: must be in [0, 1], got {band_capacity}")
        return ContactConfig(kind=int(ContactModel(kind)), iterations=int(iterations), solver=solver,
                             normalize=bool(normalize), reapply_walls=bool(reapply_walls),
                             diagnostics=bool(diagnostics), band_capacity=float(band_capacity),
                             alpha=jnp.asarray(alpha), stiffness=jnp.asarray(stiffness))


# ---------------------------------------------------------------------------
# parameters
# ---------------------------------------------------------------------------


@pytree_dataclass
class Params:
    """Differentiable contact parameters of a scene (arrays only).

    Attributes:
      friction:  (n_col,) Coulomb coefficient mu of each collider
      d_hat:     (n_col,) contact threshold d_hat [m] of each collider
      softness:  (n_col,) beta [1/m] of the blend s = min(exp(-beta d), 1)
      stiffness: () penalty stiffness per unit mass k [1/s^2] (PARTICLE)
      alpha:     () forecast descent step (FORECAST)
    """

    friction: jax.Array
    d_hat: jax.Array
    softness: jax.Array
    stiffness: jax.Array
    alpha: jax.Array


_COLLIDER_PARAMS = ("friction", "d_hat", "softness")


def get_params(colliders: Sequence[Any], config: Optional[ContactConfig] = None) -> Params:
    """The contact parameters of ``colliders`` and ``config`` (default config if None)."""
    config = config or ContactConfig.create()
    colliders = tuple(colliders)

    def stack(name):
        if not colliders:
            return jnp.zeros((0,), jnp.asarray(config.alpha).dtype)
        return jnp.stack([jnp.asarray(getattr(c, name)) for c in colliders])

    return Params(**{k: stack(k) for k in _COLLIDER_PARAMS},
                  stiffness=jnp.asarray(config.stiffness), alpha=jnp.asarray(config.alpha))


def apply_params(colliders: Sequence[Any], config: Optional[ContactConfig], params: Params):
    """(colliders, config) with the values of ``params`` (from :func:`get_params`).

    Each leaf is cast to the dtype of the value it replaces.

    Raises:
      TypeError if ``params`` is not a :class:`Params`; ValueError naming the
      field whose shape does not match (per-collider fields (n_col,), the
      others ()).
    """
    if not isinstance(params, Params):
        raise TypeError(f"params: expected contact.Params (see contact.get_params), got {type(params).__name__}")
    check_finite_params(params)
    config = config or ContactConfig.create()
    colliders = tuple(colliders)
    n = len(colliders)
    for name in _COLLIDER_PARAMS:
        if jnp.shape(getattr(params, name)) != (n,):
            raise ValueError(f"params.{name}: expected shape ({n},) (one per collider), got {jnp.shape(getattr(params, name))}")
    for name in ("stiffness", "alpha"):
        if jnp.shape(getattr(params, name)) != ():
            raise ValueError(f"params.{name}: expected shape (), got {jnp.shape(getattr(params, name))}")

    def cast(new, old):
        return jnp.asarray(new).astype(jnp.asarray(old).dtype)

    cols = tuple(c.replace(**{k: cast(getattr(params, k)[i], getattr(c, k)) for k in _COLLIDER_PARAMS})
                 for i, c in enumerate(colliders))
    config = config.replace(stiffness=cast(params.stiffness, config.stiffness), alpha=cast(params.alpha, config.alpha))
    return cols, config


# ---------------------------------------------------------------------------
# the collider protocol
# ---------------------------------------------------------------------------


@pytree_dataclass
class ContactQuery:
    """What a collider reports at n query points (particles or grid nodes).

    Attributes:
      x:        (n, d) query points [m]
      distance: (n,) signed distance [m], negative inside the collider
      normal:   (n, d) unit outward normal at the closest surface point
      velocity: (n, d) velocity of the collider's surface point there [m/s]
      extra:    collider-specific data its reaction needs (None for rigid)
    """

    x: jax.Array
    distance: jax.Array
    normal: jax.Array
    velocity: jax.Array
    extra: Any = None


class RigidInterface:
    """The collider protocol of a rigid ``sdf.Collider`` posed by ``sdf.ColliderState``."""

    @staticmethod
    def query(collider, cstate, x: jax.Array, index: Optional[jax.Array] = None) -> ContactQuery:
        """Signed distance, normal and body-point velocity v + w x (x - p) at x (n, d).

        ``index``: (n,) global particle indices of the points, None for grid
        nodes (unused by a rigid collider).
        """
        d, n = sdf.collider_sdf(collider, cstate, x)
        return ContactQuery(x=x, distance=d, normal=n, velocity=sdf.point_velocity(cstate, x))

    @staticmethod
    def forecast_query(collider, cstate, query: ContactQuery, x_star: jax.Array) -> ContactQuery:
        """The query at the advected points x* (n, d) of ``query``'s points."""
        return RigidInterface.query(collider, cstate, x_star)

    @staticmethod
    def reaction(collider, cstate, query: ContactQuery, force: jax.Array) -> jax.Array:
        """(d + n_rot,) total force [N] and torque [N m] about ``cstate.position``
        of the forces (n, d) applied at the query points."""
        x = query.x
        tau = _cross(x.shape[-1], x - cstate.position.astype(x.dtype), force)
        return jnp.concatenate([jnp.sum(force, 0), jnp.sum(tau, 0)])


class _MethodInterface:
    """The protocol of a collider that implements it as methods."""

    @staticmethod
    def query(collider, cstate, x, index=None):
        qp = getattr(collider, "contact_query_particles", None)
        if index is not None and callable(qp):
            return qp(cstate, x, index)
        return collider.contact_query(cstate, x)

    @staticmethod
    def forecast_query(collider, cstate, query, x_star):
        fq = getattr(collider, "contact_forecast_query", None)
        return fq(cstate, query, x_star) if callable(fq) else collider.contact_query(cstate, x_star)

    @staticmethod
    def reaction(collider, cstate, query, force):
        return collider.contact_reaction(cstate, query, force)


def collider_interface(collider):
    """The protocol object (``query``, ``forecast_query``, ``reaction``) that serves ``collider``.

    ``sdf.Collider`` -> :class:`RigidInterface`; an object with
    ``contact_query`` and ``contact_reaction`` methods -> those methods.

    Raises:
      TypeError for anything else.
    """
    if isinstance(collider, sdf.Collider):
        return RigidInterface
    if callable(getattr(collider, "contact_query", None)) and callable(getattr(collider, "contact_reaction", None)):
        return _MethodInterface
    raise TypeError(f"colliders: {type(collider).__name__} is neither an sdf.Collider nor implements "
                    "contact_query / contact_reaction")


def _query(col, cs, x, index=None) -> ContactQuery:
    return collider_interface(col).query(col, cs, x, index)


def _reaction(col, cs, query, force):
    return collider_interface(col).reaction(col, cs, query, force)


# ---------------------------------------------------------------------------
# helpers
# ---------------------------------------------------------------------------


def _cross(dim, r, f):
    """Torque r x f: (n,) -> (n, 1) in 2D, (n, 3) in 3D."""
    if dim == 2:
        return (r[..., 0] * f[..., 1] - r[..., 1] * f[..., 0])[..., None]
    return jnp.cross(r, f)


def _blend_s(collider, d):
    beta = jnp.asarray(collider.softness, d.dtype)
    return jnp.minimum(jnp.exp(-beta * jnp.maximum(d, 0.0)), 1.0)


def _friction(vt, vn, mu):
    """v_t max(0, 1 + mu v_n / |v_t|) for v_n < 0 (Coulomb, eq. 6)."""
    vt_norm = safe_norm(vt)
    scale = jnp.maximum(0.0, 1.0 + mu * jnp.minimum(vn, 0.0) * safe_div(1.0, vt_norm))
    return vt * jnp.where(vt_norm > 0, scale, 1.0)[..., None]


def _window_weights(st: mpm.Stencil) -> jax.Array:
    """(n, 3, ..., 3) tensor-product stencil weights w_ip."""
    w = st.weights  # (3, n, d)
    d = w.shape[-1]
    W = None
    for k in range(d):
        wk = jnp.moveaxis(w[:, :, k], 0, -1).reshape((w.shape[1],) + (1,) * k + (3,) + (1,) * (d - 1 - k))
        W = wk if W is None else W * wk
    return W


def _window_dims(d: int):
    return tuple(range(1, d + 2))


def interpolate(model: mpm.Model, st: mpm.Stencil, q: jax.Array) -> jax.Array:
    """W^T q: grid field (n_nodes, k) -> particles (n, k), sum_i w_ip q_i.

    One gather of each particle's 3^d x k window (the stencil's base node is
    clipped into the grid, so windows never leave it).
    """
    d, k = model.dim, q.shape[-1]
    g = q.reshape(tuple(model.n_grid) + (k,))
    dnums = jax.lax.GatherDimensionNumbers(offset_dims=_window_dims(d), collapsed_slice_dims=(),
                                           start_index_map=tuple(range(d)))
    win = jax.lax.gather(g, st.base, dnums, slice_sizes=(3,) * d + (k,), mode=jax.lax.GatherScatterMode.CLIP)
    return jnp.sum(_window_weights(st)[..., None] * win, axis=tuple(range(1, d + 1)))


def scatter(model: mpm.Model, st: mpm.Stencil, r: jax.Array) -> jax.Array:
    """W r: particles (n, k) -> grid (n_nodes, k), sum_p w_ip r_p (one window scatter-add)."""
    d, k = model.dim, r.shape[-1]
    vals = _window_weights(st)[..., None] * r.reshape((r.shape[0],) + (1,) * d + (k,))
    g = jnp.zeros(tuple(model.n_grid) + (k,), r.dtype)
    dnums = jax.lax.ScatterDimensionNumbers(update_window_dims=_window_dims(d), inserted_window_dims=(),
                                            scatter_dims_to_operand_dims=tuple(range(d)))
    g = jax.lax.scatter_add(g, st.base, vals, dnums, mode=jax.lax.GatherScatterMode.CLIP)
    return g.reshape(model.n_nodes, k)


def _inv_mass(model, mass, shards):
    """(n_nodes, 1) 1 / m_i on non-empty nodes, 0 on empty ones (``mpm.empty_node_mass``).

    A node lighter than the threshold (a particle's far stencil corner: a product
    of three small weights) would otherwise overflow ``-1 / m_i²`` in the
    backward pass of float32 (inf · 0 = NaN gradients); ``mpm`` gives such a node
    no velocity, so it gets no correction either.
    """
    active = mass > mpm.empty_node_mass(model, mass.dtype, mpm.mean_particle_mass(model, shards))
    return jnp.where(active, 1.0 / jnp.where(active, mass, 1.0), 0.0)[:, None]


# ---------------------------------------------------------------------------
# GRID and PARTICLE
# ---------------------------------------------------------------------------


def _grid_contact(model: mpm.Model, colliders, cstates, v, mass):
    """GRID model on node velocities v (n_nodes, d); returns (v, reactions).

    Works on the whole (replicated) grid: its reactions need no shard sum.
    """
    x = mpm.node_position(model, v.dtype)
    has_mass = mass > 0
    reactions = []
    for col, cs in zip(colliders, cstates):
        q = _query(col, cs, x)
        d, n, vc = q.distance, q.normal, q.velocity
        s = _blend_s(col, d)
        active = has_mass & ((s > GRID_ACTIVE_S) | (d <= 0))
        v_rel = v - vc
        vn = sum_last(v_rel * n)
        vt = v_rel - jnp.minimum(vn, 0.0)[:, None] * n
        vt = _friction(vt, vn, jnp.asarray(col.friction, v.dtype))
        v_out = vc + (1.0 - s)[:, None] * v_rel + s[:, None] * vt
        v_new = jnp.where(active[:, None], v_out, v)
        reactions.append(_reaction(col, cs, q, mass[:, None] * (v - v_new) / model.dt))
        v = v_new
    return v, tuple(reactions)


def _particle_impulse(model: mpm.Model, state: mpm.State, colliders, cstates, config: ContactConfig, index):
    """PARTICLE model: penalty impulses (n, d) [N s] and this shard's reactions."""
    x, v = state.x, state.v
    m = mpm.particle_mass(model)
    k = jnp.asarray(config.stiffness, x.dtype)
    dt = model.dt
    total = jnp.zeros_like(x)
    reactions = []
    for col, cs in zip(colliders, cstates):
        q = _query(col, cs, x, index)
        d, n, vc = q.distance, q.normal, q.velocity
        c = d - jnp.asarray(col.d_hat, x.dtype)
        active = c < 0
        f_n = jnp.where(active, -k * m * c, 0.0)  # >= 0, along +n
        v_rel = v - vc
        vn = sum_last(v_rel * n)
        vt = v_rel - vn[:, None] * n
        vt_norm = safe_norm(vt)
        f_t_mag = jnp.minimum(jnp.asarray(col.friction, x.dtype) * f_n, m * vt_norm / dt)
        f = f_n[:, None] * n - (f_t_mag * safe_div(1.0, vt_norm))[:, None] * vt
        J = f * dt
        total = total + J
        reactions.append(_reaction(col, cs, q, -J / dt))
    return total, tuple(reactions)


# ---------------------------------------------------------------------------
# FORECAST
# ---------------------------------------------------------------------------


def _particle_targets(model: mpm.Model, x, v_init, colliders, cstates, index, bands=None):
    """BC_p of the forecast model: target velocities and per-collider changes.

    Args:
      x, v_init: (n, d) start-of-step positions [m] and forecast velocities [m/s].
      index: (n,) global particle indices of the rows of x.
      bands: optional list of (n,) bool per collider, the band test d <= d_hat
        (computed here when omitted).
    Returns (v_tgt (n, d), changes: list of (n, d) per collider, queries at x).
    """
    v = v_init
    changes, queries = [], []
    dt = model.dt
    for c, (col, cs) in enumerate(zip(colliders, cstates)):
        q = _query(col, cs, x, index)
        d, n, vc = q.distance, q.normal, q.velocity
        inband = d <= jnp.asarray(col.d_hat, x.dtype) if bands is None else bands[c]
        v_rel = v - vc
        vn = sum_last(v_rel * n)
        vt = _friction(v_rel - vn[:, None] * n, vn, jnp.asarray(col.friction, x.dtype))
        v_out = vc + vt
        s = _blend_s(col, d)[:, None]
        v_bl = s * v_out + (1.0 - s) * v
        v1 = jnp.where((inband & (vn < 0))[:, None], v_bl, v)
        q_star = collider_interface(col).forecast_query(col, cs, q, x + dt * v1)
        push = jnp.where(inband & (q_star.distance < 0), q_star.distance / dt, 0.0)
        v2 = v1 - push[:, None] * q_star.normal
        v_new = jnp.where(inband[:, None], v2, v)
        changes.append(v - v_new)
        queries.append(q)
        v = v_new
    return v, changes, queries


def _split_reactions(model, queries, m, dv, changes, dists, colliders, cstates):
    """This shard's reactions from each particle's momentum change m dv (n, d).

    A particle's change is shared by its per-collider target changes (the
    projection on their sum); a particle no collider targeted goes to its
    nearest collider.  The shares of a particle add up to one.
    """
    ch = jnp.stack(changes)  # (n_col, n, d) target changes (v_before - v_after)
    tot = jnp.sum(ch, 0)
    tot2 = jnp.sum(tot * tot, -1)
    share = safe_div(jnp.sum(ch * tot[None], -1), tot2[None])  # (n_col, n)
    nearest = jax.nn.one_hot(jnp.argmin(dists, 0), len(cstates), dtype=dv.dtype).T
    share = jnp.where(tot2[None] > 0, share, nearest)
    return tuple(_reaction(col, cs, q, -(share[c] * m)[:, None] * dv / model.dt)
                 for c, (col, cs, q) in enumerate(zip(colliders, cstates, queries)))


def _node_reaction(model, col, cs, mass, delta):
    """A single collider's reaction from the grid momentum change m_i delta_i of the correction."""
    xg = mpm.node_position(model, delta.dtype)
    return _reaction(col, cs, _query(col, cs, xg), -mass[:, None] * delta / model.dt)


def _band_queries(colliders, cstates, x, index):
    """Per-collider queries at x, band tests d <= d_hat (n,) and distances (n_col, n)."""
    queries = [_query(col, cs, x, index) for col, cs in zip(colliders, cstates)]
    bands = [q.distance <= jnp.asarray(col.d_hat, x.dtype) for col, q in zip(colliders, queries)]
    return queries, bands, jnp.stack([q.distance for q in queries])


def _one_step_full(model, state, st, v_hat, colliders, cstates, config, index):
    """This shard's part of one descent step on every particle: the residual
    scatter W (m r) (or W r), eq. 4 before, and what the reactions need."""
    x = state.x
    v_init = interpolate(model, st, v_hat)
    v_tgt, changes, queries = _particle_targets(model, x, v_init, colliders, cstates, index)
    r = v_init - v_tgt  # zero outside the bands
    m_p = mpm.particle_mass(model)[:, None]
    return _one_step_out(model, config, colliders, cstates, st, x, r, m_p, queries, changes, lambda a: a)


def _one_step_band(model, state, st, v_hat, colliders, cstates, config, index, bands, any_band, capacity):
    """``_one_step_full`` on the (at most ``capacity``) band particles only.

    The residual W^T v_hat - v_tgt of eq. 4 is zero outside the band, so only
    band particles need the forecast G2P, BC_p and the residual scatter.
    """
    x = state.x
    n = x.shape[0]
    idx_set = _compact(any_band, capacity)  # n: padding, dropped by sets
    valid = idx_set < n
    idx = jnp.minimum(idx_set, n - 1)  # padding gathers a real particle, masked below
    xb = x[idx]
    sub = mpm.stencil(model, xb)  # recomputed from xb: same values as gathering st, fewer kernels
    v_init = interpolate(model, sub, v_hat)
    # with one collider every buffered particle is in its band
    bb = [valid] if len(bands) == 1 else [b[idx] & valid for b in bands]
    v_tgt, changes, queries = _particle_targets(model, xb, v_init, colliders, cstates, index[idx], bands=bb)
    r = jnp.where(valid[:, None], v_init - v_tgt, 0.0)
    m_b = mpm.particle_mass(model)[idx][:, None]

    def to_all(a):  # band rows (capacity, d) -> all particles (n, d), zero elsewhere
        return jnp.zeros_like(x).at[idx_set].set(a, mode="drop")

    return _one_step_out(model, config, colliders, cstates, sub, xb, r, m_b, queries, changes, to_all)


def _one_step_out(model, config, colliders, cstates, st, x, r, m, queries, changes, to_all):
    """The per-shard outputs of a one-step branch (same structure for every branch)."""
    out = dict(Wr=scatter(model, st, m * r) if config.normalize else scatter(model, st, r),
               eq4_before=jnp.sum(r**2))
    if len(colliders) == 1 and config.normalize:
        # The node impulses -m_i delta_i = alpha W (m r) sum to alpha sum_p m_p r_p,
        # and their moment to that of the particles (sum_i w_ip x_i = x_p for
        # quadratic B-splines): the reaction is computed on the particles.
        alpha = jnp.asarray(config.alpha, r.dtype)
        out["reaction"] = _reaction(colliders[0], cstates[0], queries[0], alpha * m * r / model.dt)
    if len(colliders) > 1:
        out["changes"] = [to_all(c) for c in changes]
    if config.diagnostics:
        out["r"] = to_all(r)
    return out


def _forecast_one_step(model, state, st, v_hat, mass, colliders, cstates, config, shards):
    """FORECAST with one descent step (the default), on the band particles
    where ``config.band_capacity`` > 0; returns (v, reactions, aux).

    The band particles are gathered into the smallest static buffer that holds
    them (``band_buffer_sizes``: up to BAND_TIERS sizes, halving from
    ceil(band_capacity n)); when more are in the band than the largest buffer
    holds, the step falls back to all particles (``lax.switch``), so the result
    never depends on the buffers.  Under ``jax.vmap`` with a batched scene the
    switch index is batched and every branch runs: there ``band_capacity=0``
    (the all-particle path alone) is the cheaper choice.  With shards each
    shard picks its own buffer; the shard sums come after the switch.
    """
    x = state.x
    n = x.shape[0]
    need_queries = config.band_capacity > 0 or len(colliders) > 1
    index = shards.particle_index(n)
    queries, bands, dists = _band_queries(colliders, cstates, x, index) if need_queries else (None, None, None)
    full = functools.partial(_one_step_full, model, state, st, v_hat, colliders, cstates, config, index)
    if config.band_capacity > 0:
        sizes = band_buffer_sizes(n, config.band_capacity)
        any_band = jnp.any(jnp.stack(bands), 0)
        branches = [functools.partial(_one_step_band, model, state, st, v_hat, colliders, cstates, config,
                                      index, bands, any_band, size) for size in sizes]
        if sizes[-1] < n:
            branches.append(full)
        if len(branches) == 1:
            out = branches[0]()
        else:
            count = jnp.sum(any_band.astype(jnp.int32))
            tier = jnp.sum((count > jnp.asarray(sizes, jnp.int32)).astype(jnp.int32))  # first buffer that fits
            out = jax.lax.switch(tier, branches)
    else:
        out = full()
    alpha = jnp.asarray(config.alpha, v_hat.dtype)
    Wr = shards.psum(out["Wr"])
    delta = -alpha * _inv_mass(model, mass, shards) * Wr if config.normalize else -alpha * Wr
    v = v_hat + delta
    aux = {}
    if config.diagnostics:
        eq_after = jnp.sum((interpolate(model, st, delta) + out["r"]) ** 2)  # W^T v - v_tgt
        aux = dict(eq4_before=shards.psum(out["eq4_before"]), eq4_after=shards.psum(eq_after))
    if len(colliders) == 1:
        if config.normalize:
            return v, (shards.psum(out["reaction"]),), aux
        return v, (_node_reaction(model, colliders[0], cstates[0], mass, delta),), aux
    dv = interpolate(model, st, delta)
    reactions = _split_reactions(model, queries, mpm.particle_mass(model), dv, out["changes"], dists, colliders, cstates)
    return v, shards.psum(reactions), aux


def _correct(model, st, v_hat, v_init, v_tgt, mass, config: ContactConfig, shards):
    """Correct grid velocities towards argmin ||W^T v - v_tgt||^2 (eq. 4).

    With ``normalize`` the objective is mass-weighted, sum_p m_p |.|^2, and the
    descent step is preconditioned by the node masses:
    v_i <- v_i - alpha (sum_p w_ip m_p r_p) / m_i, i.e. the residual is
    transferred to the grid like a velocity (for equal particle masses this is
    the plain objective with the step divided by sum_p w_ip).
    """
    alpha = jnp.asarray(config.alpha, v_hat.dtype)
    if config.normalize:
        m_p = mpm.particle_mass(model)[:, None]
        Wr = lambda r: shards.psum(scatter(model, st, m_p * r))  # noqa: E731
        D = _inv_mass(model, mass, shards)
    else:
        Wr = lambda r: shards.psum(scatter(model, st, r))  # noqa: E731
        D = 1.0
    r = v_init - v_tgt  # residual W^T v_hat - v_tgt
    if config.solver == "descent":
        v = v_hat
        for it in range(config.iterations):
            if it > 0:
                r = interpolate(model, st, v) - v_tgt
            v = v - alpha * D * Wr(r)
        return v
    # Preconditioned CG on the normal equations (W M W^T) delta = W M (v_tgt - W^T v_hat);
    # grid vectors are replicated over the shards, so their dot products need no sum.
    b = -Wr(r)
    delta = jnp.zeros_like(v_hat)
    res = b
    z = D * res
    p = z
    rz = jnp.sum(res * z)
    for _ in range(config.iterations):
        Ap = Wr(interpolate(model, st, p))
        pAp = jnp.sum(p * Ap)
        a = safe_div(rz, pAp)
        delta = delta + a * p
        res = res - a * Ap
        z = D * res
        rz_new = jnp.sum(res * z)
        p = z + safe_div(rz_new, rz) * p
        rz = rz_new
    return v_hat + delta


def _forecast_iterative(model, state, st, v_hat, mass, colliders, cstates, config, shards):
    """FORECAST with several descent steps or CG, on every particle."""
    x = state.x
    v_init = interpolate(model, st, v_hat)
    v_tgt, changes, queries = _particle_targets(model, x, v_init, colliders, cstates, shards.particle_index(x.shape[0]))
    v = _correct(model, st, v_hat, v_init, v_tgt, mass, config, shards)
    delta = v - v_hat
    aux = {}
    if config.diagnostics:
        aux["eq4_before"] = shards.psum(jnp.sum((v_init - v_tgt) ** 2))
        aux["eq4_after"] = shards.psum(jnp.sum((interpolate(model, st, v) - v_tgt) ** 2))
    if len(colliders) == 1:
        return v, (_node_reaction(model, colliders[0], cstates[0], mass, delta),), aux
    dv = interpolate(model, st, delta)
    dists = jnp.stack([q.distance for q in queries])
    reactions = _split_reactions(model, queries, mpm.particle_mass(model), dv, changes, dists, colliders, cstates)
    return v, shards.psum(reactions), aux


def _compact(mask: jax.Array, size: int) -> jax.Array:
    """(size,) int32 indices of the True entries of mask (n,) in order, padded with n.

    ``jnp.nonzero(mask, size=size)`` without XLA:CPU's slow cumsum (a reduce
    window): the prefix count is two small triangular matmuls over 64-blocks
    with constant triangles, exact in float32 below 2^24 entries.
    """
    n = mask.shape[0]
    if n >= 2**24:
        pos = jnp.cumsum(mask.astype(jnp.int32)) - 1
    else:
        m = 64
        nb = -(-n // m)
        x = jnp.pad(mask.astype(jnp.float32), (0, nb * m - n)).reshape(nb, m)
        inner = x @ jnp.asarray(np.triu(np.ones((m, m), np.float32)))
        off = inner[:, -1] @ jnp.asarray(np.triu(np.ones((nb, nb), np.float32), 1))
        pos = (inner + off[:, None]).reshape(-1)[:n].astype(jnp.int32) - 1
    iota = jnp.arange(n, dtype=jnp.int32)
    tgt = jnp.where(mask & (pos < size), pos, size + iota)  # dropped: out of range, all distinct
    return jnp.full((size,), n, jnp.int32).at[tgt].set(iota, mode="drop",
                                                       unique_indices=True)


#: The one-step forecast's band buffers: the largest holds ``band_capacity`` n
#: particles, each smaller one half the next, down to BAND_MIN_BUFFER.
BAND_TIERS = 4
BAND_MIN_BUFFER = 256


def band_buffer_sizes(n: int, band_capacity: float) -> tuple:
    """Static band buffer sizes (ascending) of the one-step forecast for n particles
    (per shard in a sharded scene)."""
    top = max(1, min(n, int(math.ceil(band_capacity * n))))
    sizes = {top}
    for k in range(1, BAND_TIERS):
        size = int(math.ceil(top / 2**k))
        if size >= BAND_MIN_BUFFER:
            sizes.add(size)
    return tuple(sorted(sizes))


# ---------------------------------------------------------------------------
# one coupled MPM substep
# ---------------------------------------------------------------------------


def _step_local(model, state, action, f_ext, colliders, cstates, config, *, shards):
    """One contact substep on the particles of one shard (all of them when unsharded)."""
    kind = ContactModel(config.kind)
    st = mpm.stencil(model, state.x)
    F_new, tau = mpm.constitutive(model, state.F, state.C)
    impulse = mpm.external_impulse(model, state, action, f_ext)
    aux = {}
    if kind == ContactModel.PARTICLE:
        J, reactions = _particle_impulse(model, state, colliders, cstates, config,
                                         shards.particle_index(state.x.shape[0]))
        reactions = shards.psum(reactions)
        impulse = J if impulse is None else impulse + J
    grid = shards.psum(mpm.p2g(model, state, st, tau, impulse))
    v, mass = mpm.grid_momentum_to_velocity(model, grid, mpm.mean_particle_mass(model, shards))
    if kind == ContactModel.GRID:
        v, reactions = _grid_contact(model, colliders, cstates, v, mass)
        v = mpm.apply_walls(model, v)
    elif kind == ContactModel.PARTICLE:
        v = mpm.apply_walls(model, v)
    else:
        v = mpm.apply_walls(model, v)
        one_step = config.solver == "descent" and config.iterations == 1
        forecast = _forecast_one_step if one_step else _forecast_iterative
        v, reactions, aux = forecast(model, state, st, v, mass, colliders, cstates, config, shards)
        if config.reapply_walls:
            v = mpm.apply_walls(model, v)
    return mpm.g2p(model, state, st, v, F_new), (tuple(reactions), aux)


def _check_dims(model: mpm.Model, i: int, col, cs) -> None:
    """Trace-time check that a rigid collider and its state have the scene's dimension."""
    dim = getattr(col.shape, "dim", model.dim) if isinstance(col, sdf.Collider) else model.dim
    if dim != model.dim:
        raise ValueError(f"colliders[{i}]: a {dim}D collider in a {model.dim}D scene")
    if isinstance(cs, sdf.ColliderState) and cs.position.shape[-1:] != (model.dim,):
        raise ValueError(f"cstates[{i}].position: expected shape ({model.dim},) for a {model.dim}D scene, "
                         f"got {cs.position.shape}")


def step_with_info(
    model: mpm.Model,
    state: mpm.State,
    colliders: Sequence[Any] = (),
    cstates: Sequence[Any] = (),
    config: Optional[ContactConfig] = None,
    action: Optional[jax.Array] = None,
    f_ext: Optional[jax.Array] = None,
):
    """One MPM substep with contact, plus diagnostics.

    Args:
      model, state: the MPM model and state.
      colliders: tuple of colliders (``sdf.Collider``, or any collider
        implementing the protocol of the module docstring).
      cstates: tuple of their states (``sdf.ColliderState`` for rigid ones),
        held fixed during the substep.
      config: ContactConfig (default: forecast, one normalised step).
      action: optional (n_groups, d) force [N] on every particle of each group.
      f_ext: optional (n_particles, d) external force [N] per particle.
    Returns:
      (new state, reactions, aux): reactions a tuple with one entry per
      collider (rigid: (d + n_rot,) [force N, torque N m] about
      ``cstate.position``); aux a dict, with "eq4_before"/"eq4_after" (the
      eq. 4 objective) when ``config.diagnostics`` and the model is FORECAST.
    Raises:
      ValueError if the numbers of colliders and states differ or a control
      has the wrong shape; TypeError for an unsupported collider.
    """
    colliders, cstates = tuple(colliders), tuple(cstates)
    if len(colliders) != len(cstates):
        raise ValueError(f"cstates: {len(cstates)} states for {len(colliders)} colliders")
    mpm.check_state_shapes(model, state)
    mpm.check_controls(model, action, f_ext)
    if not colliders:
        return mpm.step(model, state, action, f_ext), (), {}
    for i, (col, cs) in enumerate(zip(colliders, cstates)):
        collider_interface(col)
        _check_dims(model, i, col, cs)
    config = config or ContactConfig.create()
    new_state, (reactions, aux) = mpm.map_particle_shards(
        model, _step_local, state, action, f_ext, colliders, cstates, config, particle_args=(1,))
    return new_state, reactions, aux


def step(
    model: mpm.Model,
    state: mpm.State,
    colliders: Sequence[Any] = (),
    cstates: Sequence[Any] = (),
    config: Optional[ContactConfig] = None,
    action: Optional[jax.Array] = None,
    f_ext: Optional[jax.Array] = None,
):
    """One MPM substep with contact against the colliders at ``cstates``.

    Same arguments as :func:`step_with_info`.

    Returns:
      (new mpm.State, reactions): a tuple with one reaction per collider
      (rigid: (d + n_rot,) [force N, torque N m], world frame, torque about
      ``cstate.position``).
    """
    new_state, reactions, _ = step_with_info(model, state, colliders, cstates, config, action, f_ext)
    return new_state, reactions
