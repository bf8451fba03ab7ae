"""The cloth as a collider of the MPM contact stage (SoftMAC §III-D, two-way coupling).

:class:`ClothCollider` implements the collider protocol of :mod:`softmac_jax.contact`
(``contact_query``, ``contact_query_particles``, ``contact_forecast_query``,
``contact_reaction``) for a triangle
mesh cloth whose penetration state is traced by :mod:`softmac_jax.tracing`, so the
GRID, PARTICLE and FORECAST models all take it like a rigid collider::

    col = cloth_collider.create(tm, mpm_model, friction=0.5, d_hat=5e-3, softness=200.0)
    cs = cloth_collider.init_state(col, cloth_state.x, cloth_state.v, mpm_state.x)
    # each MPM substep (cloth held at cs.x, cs.v):
    new, (f_cloth,) = contact.step(mpm_model, mpm_state, (col,), (cs,), config)
    cs = cloth_collider.substep_update(col, cs, mpm_state.x, new.x, new.v)
    # f_cloth: (n_vertices, 3) [N]; average over the K substeps -> cloth.step's f_ext
    # each cloth step (particles held at x):
    cs = cloth_collider.after_cloth_step(col, cs, new_cloth_state.x, new_cloth_state.v, x)

Queries.  A query at the **particles** (``x`` with ``trace_model.n_particles`` rows)
uses the traced nearest face and penetration state z: signed distance
``d = (1 - 2z)|x - q|`` (< 0 on the wrong side), normal toward the particle's legal
side, contact-point velocity ``v_c = sum_k w_k v_k`` of the face's vertices.  The
forecast test at ``x* = x + v dt`` keeps each particle's face and applies the side
test there (:func:`tracing.query_forecast`): a move that would cross gives d* < 0.

A query at the **grid nodes** (``mpm_model.n_nodes`` rows: the GRID model, and the
node reaction of the iterative FORECAST) has no traced state.  The rule is: a node's
legal side is the side it is on.  Distance ``|x - q|`` (>= 0), normal ``(x - q)/|x - q|``
from the foot point toward the node, so the contact removes the part of the node's
relative velocity that approaches the cloth from either side; nodes never report
penetration (the particles carry that through the traced models).

``traced=False`` replaces z by 0 in the particle queries too (unsigned distance,
normal from the cloth toward the particle): the "without tracing" baseline.

Reaction.  The per-point forces on the cloth ``f`` (m, 3) [N] at the query points go
to the three vertices of each point's face with the same barycentric weights as the
velocity interpolation (:func:`tracing.spread`): an (n_vertices, 3) array [N], the
``f_ext`` of ``cloth.step`` once averaged over the substeps.  Linear in ``f``; its sum
and torque about any point equal those of ``f`` applied at the contact points.

Sticky (``sticky=True``, the taco): the particle queries orient the normal against the
particle's relative velocity at the start of the substep (``ClothContactState.particle_v``),
so every particle within d_hat counts as approaching, and the friction coefficient is
:data:`STICKY_FRICTION`: both the normal and the tangential relative velocity are
removed, v -> v_c blended with s = exp(-beta d).  The forecast push (d* < 0) is kept.

Gradients: tracing (faces, z, the grid) is discrete and carries none; distances,
normals, weights, contact velocities and the vertex forces are differentiable w.r.t.
the vertex positions and velocities and the particle positions and velocities.

Particle subsets: the contact stage queries a band buffer (FORECAST with
``band_capacity`` > 0) through ``contact_query_particles(cstate, x, index)``, which
looks up each queried particle's traced face and z by its global index; any band
capacity works.  Restriction (checked by :func:`create`): an unsharded model
(``particle_shards == 1``).
Design notes and measurements: docs/cloth_contact.md.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

from softmac_jax import tracing
from softmac_jax.contact import ContactQuery
from softmac_jax.math import sum_last
from softmac_jax.types import pytree_dataclass, static_field

#: Friction coefficient of a sticky cloth: large enough that Coulomb's cone removes
#: any tangential relative velocity of an approaching point (finite, so no inf * 0).
STICKY_FRICTION = 1e8


@pytree_dataclass
class ClothContactState:
    """The cloth collider's state during one MPM substep.

    Attributes:
      trace: tracing.TraceState of the last update.
      x: (n_vertices, 3) cloth vertex positions [m] (held during the substeps).
      v: (n_vertices, 3) cloth vertex velocities [m/s].
      particle_v: (n_particles, 3) particle velocities at the start of the substep
        [m/s] (used by the sticky orientation only; zeros otherwise).
    """

    trace: Any
    x: jax.Array
    v: jax.Array
    particle_v: jax.Array


@pytree_dataclass
class ClothCollider:
    """A traced cloth mesh as a contact collider (see the module docstring).

    Attributes:
      trace_model: tracing.TraceModel (static tables).
      friction: () Coulomb coefficient mu.
      d_hat: () contact threshold [m] (< trace_model.search_radius).
      softness: () beta [1/m] of the blend s = min(exp(-beta d), 1).
      sticky: static, the sticky law (taco).
      traced: static, use the traced penetration state (False: unsigned distance).
      n_nodes: static, the MPM grid's node count (queries with that many rows are
        grid nodes); 0 if unknown (then every query not at the particles is one).
    """

    trace_model: Any
    friction: jax.Array
    d_hat: jax.Array
    softness: jax.Array
    sticky: bool = static_field(default=False)
    traced: bool = static_field(default=True)
    n_nodes: int = static_field(default=0)

    # -- protocol ---------------------------------------------------------------------

    def _mode(self, m: int) -> str:
        tm = self.trace_model
        if m == tm.n_particles:
            return "particles"
        if self.n_nodes and m != self.n_nodes:
            raise ValueError(f"ClothCollider: query at {m} points without particle indices, neither the "
                             f"{tm.n_particles} particles nor the {self.n_nodes} grid nodes (a subset of "
                             "the particles needs contact_query_particles)")
        return "nodes"

    def _particle_query(self, cstate, x, face, z, particle_v, index):
        z = z if self.traced else jnp.zeros_like(z)
        sel = self._near_rows(face)
        if sel is None:
            cq = tracing.query_faces(self.trace_model, cstate.x, cstate.v, x, face, z)
            normal = self._orient(cq, particle_v, x)
            distance, velocity, face_q, weights = cq.distance, cq.velocity, cq.face, cq.weights
        else:  # only the rows that have a face (at most the band's capacity), scattered back
            ii, ok = self._row_index(sel, x.shape[0])
            cq = tracing.query_faces(self.trace_model, cstate.x, cstate.v, x[ii], jnp.where(ok, face[ii], -1),
                                     z[ii])
            normal = self._orient(cq, particle_v[ii], x[ii])
            distance, normal, velocity, face_q, weights = self._expand(
                sel, x.shape[0], x.dtype, cq.distance, normal, cq.velocity, cq.face, cq.weights)
        extra = (face_q, weights) if index is None else (face_q, weights, index)
        return ContactQuery(x=x, distance=distance, normal=normal, velocity=velocity, extra=extra)

    def _orient(self, cq, particle_v, x):
        """The query's normal; sticky: turned against the particle's relative velocity."""
        if not self.sticky:
            return cq.normal
        vn = sum_last((particle_v.astype(x.dtype) - cq.velocity) * cq.normal)
        return jnp.where((jax.lax.stop_gradient(vn) > 0)[:, None], -cq.normal, cq.normal)

    def _near_rows(self, face):
        """(cap,) int32 rows of ``face`` (m,) that have a face (>= 0), padded with m, or
        None when m is no larger than the tracing band (nothing to save).

        Only particles in the tracing band carry a face, at most ``band_capacity`` of
        them, so a query over m distinct particles has at most that many such rows.
        """
        m, cap = face.shape[0], self.trace_model.band_capacity
        if m <= cap:
            return None
        return tracing.compact_indices(jax.lax.stop_gradient(face) >= 0, cap)

    @staticmethod
    def _row_index(sel, m):
        return jnp.minimum(sel, m - 1), sel < m

    def _expand(self, sel, m, dtype, distance, normal, velocity, face, weights):
        """Rows ``sel`` -> all m rows (the others: no face)."""
        tgt = jnp.where(sel < m, sel, m)

        def put(fill, v):
            return fill.at[tgt].set(v, mode="drop", unique_indices=True)

        r = jnp.asarray(self.trace_model.search_radius, dtype)
        z3 = jnp.zeros((m, 3), dtype)
        return (put(jnp.full((m,), r, dtype), distance), put(z3, normal), put(z3, velocity),
                put(jnp.full((m,), -1, jnp.int32), face), put(z3, weights))

    def contact_query(self, cstate: ClothContactState, x: jax.Array) -> ContactQuery:
        """Signed distance, normal, contact-point velocity at x (all particles or grid nodes)."""
        tm = self.trace_model
        ts = cstate.trace
        if self._mode(x.shape[0]) == "particles":
            return self._particle_query(cstate, x, ts.face, ts.z, cstate.particle_v, None)
        face = tracing.nearest_faces(tm, ts, cstate.x, x)
        cq = tracing.query_faces(tm, cstate.x, cstate.v, x, face, jnp.zeros(face.shape, jnp.int8))
        return ContactQuery(x=x, distance=cq.distance, normal=cq.normal, velocity=cq.velocity,
                            extra=(cq.face, cq.weights))

    def contact_query_particles(self, cstate: ClothContactState, x: jax.Array, index: jax.Array) -> ContactQuery:
        """The query at particles x (m, 3) whose global indices are ``index`` (m,) int32,
        distinct (a band buffer's subset or one shard's particles; the contact protocol's
        optional particle query, so FORECAST's band buffer works)."""
        tm = self.trace_model
        ts = cstate.trace
        n = tm.n_particles
        ii = jnp.minimum(index, n - 1)
        face = jnp.where(index < n, ts.face[ii], -1)
        return self._particle_query(cstate, x, face, ts.z[ii], cstate.particle_v[ii], index)

    def contact_forecast_query(self, cstate: ClothContactState, query: ContactQuery,
                               x_star: jax.Array) -> ContactQuery:
        """The query at advected points x* (n, 3) of ``query``'s particles (same faces)."""
        tm = self.trace_model
        face = query.extra[0]
        m = x_star.shape[0]
        if self.traced and (len(query.extra) == 3 or self._mode(m) == "particles"):
            index = query.extra[2] if len(query.extra) == 3 else jnp.arange(m, dtype=jnp.int32)
            sel = self._near_rows(face)
            if sel is not None:  # only the rows that have a face, scattered back
                ii, ok = self._row_index(sel, m)
                cq = tracing.query_forecast_rows(tm, cstate.trace, cstate.x, cstate.v, query.x[ii], x_star[ii],
                                                 jnp.where(ok, index[ii], tm.n_particles))
                distance, normal, velocity, face_q, weights = self._expand(
                    sel, m, x_star.dtype, cq.distance, cq.normal, cq.velocity, cq.face, cq.weights)
                return ContactQuery(x=x_star, distance=distance, normal=normal, velocity=velocity,
                                    extra=(face_q, weights) + query.extra[2:])
            cq = tracing.query_forecast_rows(tm, cstate.trace, cstate.x, cstate.v, query.x, x_star, index)
        else:
            cq = tracing.query_faces(tm, cstate.x, cstate.v, x_star, face, jnp.zeros(face.shape, jnp.int8))
        return ContactQuery(x=x_star, distance=cq.distance, normal=cq.normal, velocity=cq.velocity,
                            extra=(cq.face, cq.weights) + query.extra[2:])

    def contact_reaction(self, cstate: ClothContactState, query: ContactQuery, force: jax.Array) -> jax.Array:
        """(n_vertices, 3) vertex forces [N] of the forces (m, 3) on the cloth at the query points."""
        face, weights = query.extra[:2]
        return tracing.spread(self.trace_model, face, weights, force)


# ---------------------------------------------------------------------------------- API


def create(trace_model, mpm_model=None, *, friction=0.0, d_hat=5e-3, softness=0.0, sticky=False,
           traced=True, dtype=None) -> ClothCollider:
    """A cloth collider for the particles of ``trace_model`` (host).

    Args:
      trace_model: tracing.build(mesh, n_particles, search_radius=r) of the cloth.
      mpm_model: optional mpm.Model; gives the grid's node count (queries at the
        nodes are recognised by it, others rejected) and is checked unsharded.
      friction: Coulomb coefficient (ignored when sticky: STICKY_FRICTION).
      d_hat: contact threshold [m], 0 < d_hat < search_radius.
      softness: beta [1/m] of the blend s = min(exp(-beta d), 1) (0: s = 1).
      sticky: the sticky law (module docstring).
      traced: False for the unsigned-distance baseline.
      dtype: of the parameter leaves (default: JAX's default float).
    Raises:
      ValueError naming the offending argument.
    """
    r = trace_model.search_radius
    if not 0 < float(d_hat) < r:
        raise ValueError(f"d_hat: must be in (0, search_radius={r}), got {d_hat}")
    if float(friction) < 0 or float(softness) < 0:
        raise ValueError("friction and softness must be >= 0")
    n_nodes = 0
    if mpm_model is not None:
        if getattr(mpm_model, "particle_shards", 1) not in (None, 1):
            raise ValueError("mpm_model: the cloth collider needs an unsharded model (particle_shards=1)")
        if mpm_model.dim != 3:
            raise ValueError(f"mpm_model: the cloth collider is 3D, got dim={mpm_model.dim}")
        n_nodes = int(mpm_model.n_nodes)
        if n_nodes == trace_model.n_particles:
            raise ValueError("mpm_model: as many grid nodes as particles; queries would be ambiguous")
    dt = jnp.zeros((), dtype).dtype
    mu = STICKY_FRICTION if sticky else friction
    return ClothCollider(trace_model=trace_model, friction=jnp.asarray(mu, dt), d_hat=jnp.asarray(d_hat, dt),
                         softness=jnp.asarray(softness, dt), sticky=bool(sticky), traced=bool(traced),
                         n_nodes=n_nodes)


def init_state(collider: ClothCollider, cloth_x, cloth_v, x, particle_v=None) -> ClothContactState:
    """The collider state at the start: tracing initialised (z = 0 everywhere).

    Args:
      cloth_x, cloth_v: (n_vertices, 3) [m], [m/s]; x: (n_particles, 3) [m];
      particle_v: optional (n_particles, 3) [m/s] (sticky orientation).
    """
    ts = tracing.init(collider.trace_model, cloth_x, x)
    pv = jnp.zeros_like(x) if particle_v is None else particle_v
    return ClothContactState(trace=ts, x=cloth_x, v=cloth_v, particle_v=pv)


def substep_update(collider: ClothCollider, cstate: ClothContactState, x_old, x_new,
                   v_new=None) -> ClothContactState:
    """After an MPM substep (particles x_old -> x_new (n, 3); cloth fixed): trace z.

    ``v_new``: the particles' new velocities (n, 3) [m/s] (the next substep's
    ``particle_v``); kept as is when None.
    """
    ts = tracing.update_after_mpm(collider.trace_model, cstate.trace, cstate.x, x_old, x_new)
    pv = cstate.particle_v if v_new is None else v_new
    return cstate.replace(trace=ts, particle_v=pv)


def after_cloth_step(collider: ClothCollider, cstate: ClothContactState, cloth_x_new, cloth_v_new,
                     x) -> ClothContactState:
    """After a cloth step (mesh cstate.x -> cloth_x_new; particles fixed at x): grid
    rebuilt, z traced, the new positions/velocities held for the next substeps."""
    ts = tracing.update_after_cloth(collider.trace_model, cstate.trace, cstate.x, cloth_x_new, x)
    return cstate.replace(trace=ts, x=cloth_x_new, v=cloth_v_new)


def crossed(cstate: ClothContactState) -> jax.Array:
    """() int32: particles currently on their wrong side (z = 1)."""
    return jnp.sum(cstate.trace.z.astype(jnp.int32))


def flags(cstate: ClothContactState) -> "tracing.TraceFlag":
    """(host) The tracing's sticky overflow / lost-trace flags."""
    return tracing.flags(cstate.trace)
