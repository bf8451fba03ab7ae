"""Contact between MPM and rigid colliders: grid, particle-penalty and forecast.

Three interchangeable models (SoftMAC paper §III, Fig. 3), chosen by the static
``ContactConfig.kind``; each returns the reaction wrench on every collider so
that rigid (and cloth) dynamics can take it.

* ``GRID``: a boundary condition on grid velocities at the node positions,
  after gravity and before the domain walls.  With the collider's signed
  distance d, outward normal n, point velocity v_c and v_rel = v - v_c,
  v_n = v_rel . n: the approaching normal part is removed,
  v_t = v_rel - min(v_n, 0) n, Coulomb friction for v_n < 0
  (v_t <- v_t max(0, 1 + mu v_n / |v_t|)), and the result is blended with
  s = min(exp(-beta d), 1): v = v_c + (1 - s) v_rel + s v_t, on nodes with
  s > 0.1 or d <= 0 (the reference code's activation).
* ``PARTICLE``: a penalty spring on particles in the band d < d_hat, added as
  an impulse in P2G.  **Convention: the stiffness k is per unit mass**
  [1/s^2]: the force on particle p is f = -k m_p (d - d_hat) n (the spring
  starts d_hat outside the surface, as in the reference code), plus Coulomb
  friction |f_t| <= mu |f|, capped so that it does not reverse v_t in one
  substep.  (The reference code adds k |d - d_hat| dt per particle, not
  scaled by mass; with its particle masses that is a far stiffer spring.)
* ``FORECAST`` (paper §III-B): P2G; grid operation v_hat = p/m + dt g and the
  domain walls; a forecast G2P v_init = W^T v_hat; the particle boundary
  condition BC_p on particles with d <= d_hat (start-of-step positions):
  for approaching particles drop v_n and apply friction (eq. 6), blend with
  s (for d > 0), then "move to the nearest legal position": if
  x* = x + v dt penetrates (d* < 0), v -= (d*/dt) n(x*); this gives v_tgt.
  Then the grid velocities are corrected towards
  argmin_v ||W^T v - v_tgt||^2 (eq. 4) by ``iterations`` steps of gradient
  descent (eq. 5; one step by default) or of conjugate gradients, the walls
  are re-applied, and the final G2P runs on the corrected grid.
  The descent step (``normalize``, default) is mass-weighted and
  preconditioned by the node masses, v_i <- v_i - alpha (sum_p w_ip m_p r_p)
  / m_i with r = W^T v - v_tgt: the residual is transferred like a velocity,
  which makes alpha independent of the particle density (for equal masses it
  is eq. 5 with the step divided by sum_p w_ip).  The paper's and the
  reference code's un-normalised eq. 5 is ``normalize=False`` (the paper's
  alpha = 0.2, the code's 2.0).

Reaction wrench: the momentum the contact takes out of the particles in a
substep, divided by dt, is the force on the collider (world frame); the
torque is about the collider's ``position`` (its centre of mass).  For GRID
it is summed over the nodes the collider changed, for PARTICLE over the
penalised particles, for FORECAST it is the grid momentum change of the
correction (exactly the particles' momentum change): one collider takes it
all; with several, each particle's change is shared by its per-collider
target changes (a particle that no collider targeted goes to its nearest
collider).  Momentum is therefore balanced to round-off in every model.
Wrenches are (n_colliders, d + n_rot) with n_rot = 3 in 3D, 1 in 2D:
force [N] then torque [N m].

A scene with no colliders compiles no contact code (``step`` falls back to
``mpm.step``).
"""

from __future__ import annotations

import enum
import functools
import math
from typing import Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from softmac_jax import mpm
from softmac_jax import sdf
from softmac_jax.math import safe_div, safe_norm, sum_last
from softmac_jax.types import pytree_dataclass, static_field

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
    GRID = 0
    PARTICLE = 1
    FORECAST = 2


@pytree_dataclass
class ContactConfig:
    """Which contact model, and its parameters.

    Attributes:
      kind:          static ContactModel
      iterations:    static number of correction iterations (FORECAST)
      solver:        static "descent" (eq. 5, repeated) or "cg" (FORECAST)
      normalize:     static, divide the descent step by sum_p w_ip per node
      reapply_walls: static, re-apply the domain walls after the correction
      diagnostics:   static, also return the eq. 4 objective before/after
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
        if isinstance(kind, str):
            try:
                kind = ContactModel[kind.upper()]
            except KeyError:
                raise ValueError(f"kind: unknown contact model {kind!r}; use grid, particle or forecast") from None
        if solver not in ("descent", "cg"):
            raise ValueError(f"solver: 'descent' or 'cg', got {solver!r}")
        if iterations < 1:
            raise ValueError(f"iterations: must be >= 1, got {iterations}")
        if alpha is None:
            alpha = DEFAULT_ALPHA if normalize else DEFAULT_ALPHA_PLAIN
        if alpha <= 0:
            raise ValueError(f"alpha: must be > 0, got {alpha}")
        if stiffness < 0:
            raise ValueError(f"stiffness: must be >= 0, got {stiffness}")
        if not 0.0 <= band_capacity <= 1.0:
            raise ValueError(f"band_capacity: must be in [0, 1], got {band_capacity}")
        return ContactConfig(kind=int(ContactModel(kind)), iterations=int(iterations), solver=solver,
                             normalize=bool(normalize), reapply_walls=bool(reapply_walls),
                             diagnostics=bool(diagnostics), band_capacity=float(band_capacity), alpha=jnp.asarray(alpha), stiffness=jnp.asarray(stiffness))


# ---------------------------------------------------------------------------
# helpers
# ---------------------------------------------------------------------------


def _cross(dim, r, f):
    """Torque r x f: (n,) -> (n, 1) in 2D, (n, 3) in 3D."""
    if dim == 2:
        return (r[..., 0] * f[..., 1] - r[..., 1] * f[..., 0])[..., None]
    return jnp.cross(r, f)


def _wrench(dim, center, x, impulse, dt):
    """Force and torque about ``center`` of impulses (n, d) applied at x (n, d)."""
    f = impulse / dt
    tau = _cross(dim, x - center.astype(x.dtype), f)
    return jnp.concatenate([jnp.sum(f, 0), jnp.sum(tau, 0)])


def _frame(collider, cstate, x):
    d, n = sdf.collider_sdf(collider, cstate, x)
    vc = sdf.point_velocity(cstate, x)
    return d, n, vc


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


# ---------------------------------------------------------------------------
# the three models
# ---------------------------------------------------------------------------


def grid_contact(model: mpm.Model, colliders, cstates, v, mass):
    """GRID model on node velocities v (n_nodes, d); returns (v, wrenches)."""
    x = mpm.node_position(model, v.dtype)
    has_mass = mass > 0
    wrenches = []
    for col, cs in zip(colliders, cstates):
        d, n, vc = _frame(col, cs, x)
        s = _blend_s(col, d)
        active = has_mass & ((s > GRID_ACTIVE_S) | (d <= 0))
        v_rel = v - vc
        vn = sum_last(v_rel * n)
        vt = v_rel - jnp.minimum(vn, 0.0)[:, None] * n
        vt = _friction(vt, vn, jnp.asarray(col.friction, v.dtype))
        v_out = vc + (1.0 - s)[:, None] * v_rel + s[:, None] * vt
        v_new = jnp.where(active[:, None], v_out, v)
        wrenches.append(_wrench(model.dim, cs.position, x, mass[:, None] * (v - v_new), model.dt))
        v = v_new
    return v, jnp.stack(wrenches)


def particle_impulse(model: mpm.Model, state: mpm.State, colliders, cstates, config: ContactConfig):
    """PARTICLE model: penalty impulses (n, d) [N s] and wrenches."""
    x, v = state.x, state.v
    m = mpm.particle_mass(model)
    k = jnp.asarray(config.stiffness, x.dtype)
    dt = model.dt
    total = jnp.zeros_like(x)
    wrenches = []
    for col, cs in zip(colliders, cstates):
        d, n, vc = _frame(col, cs, x)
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
        wrenches.append(_wrench(model.dim, cs.position, x, -J, dt))
    return total, jnp.stack(wrenches)


def particle_targets(model: mpm.Model, x, v_init, colliders, cstates, bands=None):
    """BC_p of the forecast model: target velocities and per-collider changes.

    Args:
      x, v_init: (n, d) start-of-step positions [m] and forecast velocities [m/s].
      bands: optional list of (n,) bool per collider, the band test d <= d_hat
        (computed here when omitted).
    Returns (v_tgt (n, d), changes: list of (n, d) per collider, d (n_col, n)).
    """
    v = v_init
    changes, dists = [], []
    dt = model.dt
    for c, (col, cs) in enumerate(zip(colliders, cstates)):
        d, n, vc = _frame(col, cs, x)
        inband = d <= jnp.asarray(col.d_hat, x.dtype) if bands is None else bands[c]
        v_rel = v - vc
        vn = sum_last(v_rel * n)
        vt = _friction(v_rel - vn[:, None] * n, vn, jnp.asarray(col.friction, x.dtype))
        v_out = vc + vt
        s = _blend_s(col, d)[:, None]
        v_bl = s * v_out + (1.0 - s) * v
        v1 = jnp.where((inband & (vn < 0))[:, None], v_bl, v)
        d_star, n_star = sdf.collider_sdf(col, cs, x + dt * v1)
        push = jnp.where(inband & (d_star < 0), d_star / dt, 0.0)
        v2 = v1 - push[:, None] * n_star
        v_new = jnp.where(inband[:, None], v2, v)
        changes.append(v - v_new)
        dists.append(d)
        v = v_new
    return v, changes, jnp.stack(dists)


def _correct(model, st, v_hat, v_init, v_tgt, mass, config: ContactConfig):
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
        inv_m = jnp.where(mass > 0, 1.0 / jnp.where(mass > 0, mass, 1.0), 0.0)[:, None]
        Wr = lambda r: scatter(model, st, m_p * r)  # noqa: E731
        D = inv_m
    else:
        Wr = lambda r: scatter(model, st, r)  # noqa: E731
        D = 1.0
    r = v_init - v_tgt  # residual W^T v_hat - v_tgt
    if config.solver == "descent":
        v = v_hat
        for it in range(config.iterations):
            if it > 0:
                r = interpolate(model, st, v) - v_tgt
            v = v - alpha * D * Wr(r)
        return v
    # Preconditioned CG on the normal equations (W M W^T) delta = W M (v_tgt - W^T v_hat).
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


def _split_wrenches(model, x, m, dv, changes, dists, cstates, dt):
    """Per-collider wrenches from each particle's momentum change m dv (n, d).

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
    return jnp.stack([
        _wrench(model.dim, cs.position, x, -(share[c] * m)[:, None] * dv, dt) for c, cs in enumerate(cstates)
    ])


def _forecast_full(model, state, st, v_hat, mass, colliders, cstates, config):
    """FORECAST on every particle (any solver and iteration count)."""
    x = state.x
    v_init = interpolate(model, st, v_hat)
    v_tgt, changes, dists = particle_targets(model, x, v_init, colliders, cstates)
    v = _correct(model, st, v_hat, v_init, v_tgt, mass, config)
    delta = v - v_hat
    aux = {}
    if config.diagnostics:
        aux["eq4_before"] = jnp.sum((v_init - v_tgt) ** 2)
        aux["eq4_after"] = jnp.sum((interpolate(model, st, v) - v_tgt) ** 2)
    if len(colliders) == 1:
        xg = mpm.node_position(model, v.dtype)
        w = _wrench(model.dim, cstates[0].position, xg, -mass[:, None] * delta, model.dt)
        return v, w[None], aux
    dv = interpolate(model, st, delta)
    return v, _split_wrenches(model, x, mpm.particle_mass(model), dv, changes, dists, cstates, model.dt), aux


def _band_masks(colliders, cstates, x):
    """Per-collider band tests d <= d_hat (n,) and distances (n_col, n)."""
    bands, dists = [], []
    for col, cs in zip(colliders, cstates):
        d, _ = sdf.collider_sdf(col, cs, x)
        bands.append(d <= jnp.asarray(col.d_hat, x.dtype))
        dists.append(d)
    return bands, jnp.stack(dists)


def _forecast_band(model, state, st, v_hat, mass, colliders, cstates, config, bands, any_band, dists, capacity):
    """One descent step of FORECAST on the (at most ``capacity``) band particles.

    Exactly ``_forecast_full`` with one descent step: the residual
    W^T v_hat - v_tgt of eq. 4 is zero outside the band, so only band
    particles need the forecast G2P, BC_p and the residual scatter.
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
    v_tgt, changes, _ = particle_targets(model, xb, v_init, colliders, cstates, bands=bb)
    r = jnp.where(valid[:, None], v_init - v_tgt, 0.0)
    alpha = jnp.asarray(config.alpha, v_hat.dtype)
    if config.normalize:
        m_b = mpm.particle_mass(model)[idx][:, None]
        inv_m = jnp.where(mass > 0, 1.0 / jnp.where(mass > 0, mass, 1.0), 0.0)[:, None]
        delta = -alpha * inv_m * scatter(model, sub, m_b * r)
    else:
        delta = -alpha * scatter(model, sub, r)
    v = v_hat + delta
    aux = {}
    if config.diagnostics:
        aux["eq4_before"] = jnp.sum(r**2)
        res = interpolate(model, st, delta).at[idx_set].add(r, mode="drop")  # W^T v - v_tgt
        aux["eq4_after"] = jnp.sum(res**2)
    if len(colliders) == 1 and config.normalize:
        # The node impulses -m_i delta_i = alpha W (m_b r) sum to alpha sum_p m_p r_p,
        # and their moment to that of the particles (sum_i w_ip x_i = x_p for
        # quadratic B-splines): the wrench is computed on the band particles.
        w = _wrench(model.dim, cstates[0].position, xb, alpha * m_b * r, model.dt)
        return v, w[None], aux
    if len(colliders) == 1:
        xg = mpm.node_position(model, v.dtype)
        w = _wrench(model.dim, cstates[0].position, xg, -mass[:, None] * delta, model.dt)
        return v, w[None], aux
    dv = interpolate(model, st, delta)
    full_changes = [jnp.zeros_like(x).at[idx_set].set(c, mode="drop") for c in changes]
    return v, _split_wrenches(model, x, mpm.particle_mass(model), dv, full_changes, dists, cstates, model.dt), aux


def _compact(mask: jax.Array, size: int) -> jax.Array:
    """(size,) int32 indices of the True entries of mask (n,) in order, padded with n.

    ``jnp.nonzero(mask, size=size)`` without XLA:CPU's slow cumsum (a reduce
    window, ~110 us for 14k entries here, nonzero ~300 us): the prefix count
    is two small triangular matmuls over 64-blocks with constant triangles
    (~20 us; 128-blocks ~30 us, 256 ~70 us), exact in float32 below 2^24
    entries.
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
    """Static band buffer sizes (ascending) of the one-step forecast for n particles."""
    top = max(1, min(n, int(math.ceil(band_capacity * n))))
    sizes = {top}
    for k in range(1, BAND_TIERS):
        size = int(math.ceil(top / 2**k))
        if size >= BAND_MIN_BUFFER:
            sizes.add(size)
    return tuple(sorted(sizes))


def forecast_contact(model: mpm.Model, state: mpm.State, st, v_hat, mass, colliders, cstates, config):
    """FORECAST model on the walled grid velocities v_hat; returns (v, wrenches, aux).

    With one descent step and ``config.band_capacity`` > 0 the forecast works
    on the band particles only, gathered into the smallest static buffer that
    holds them (``band_buffer_sizes``: up to BAND_TIERS sizes, halving from
    ceil(band_capacity n)); the band work costs in proportion to the buffer.
    When more particles are in the band than the largest buffer holds, the
    step falls back to the all-particle path (``lax.switch``), so the result
    never depends on the buffers.  Under ``jax.vmap`` with a batched scene the
    switch index is batched and every branch runs: there ``band_capacity=0``
    (the all-particle path alone) is the cheaper choice.
    """
    one_step = config.solver == "descent" and config.iterations == 1
    if not (one_step and config.band_capacity > 0):
        return _forecast_full(model, state, st, v_hat, mass, colliders, cstates, config)
    n = state.x.shape[0]
    sizes = band_buffer_sizes(n, config.band_capacity)
    bands, dists = _band_masks(colliders, cstates, state.x)
    any_band = jnp.any(jnp.stack(bands), 0)

    branches = [functools.partial(_forecast_band, model, state, st, v_hat, mass, colliders, cstates, config,
                                  bands, any_band, dists, size) for size in sizes]
    if sizes[-1] < n:
        branches.append(functools.partial(_forecast_full, model, state, st, v_hat, mass, colliders, cstates, config))
    if len(branches) == 1:
        return branches[0]()
    count = jnp.sum(any_band.astype(jnp.int32))
    tier = jnp.sum((count > jnp.asarray(sizes, jnp.int32)).astype(jnp.int32))  # first buffer that fits
    return jax.lax.switch(tier, branches)


# ---------------------------------------------------------------------------
# one coupled MPM substep
# ---------------------------------------------------------------------------


def step(
    model: mpm.Model,
    state: mpm.State,
    colliders: Sequence[sdf.Collider] = (),
    cstates: Sequence[sdf.ColliderState] = (),
    config: Optional[ContactConfig] = None,
    action: Optional[jax.Array] = None,
):
    """One MPM substep with contact against posed rigid colliders.

    Args:
      model, state: the MPM model and state.
      colliders: tuple of ``sdf.Collider`` (shape, friction, d_hat, beta).
      cstates: tuple of ``sdf.ColliderState`` (pose and velocities), held
        fixed during the substep.
      config: ContactConfig (default: forecast, one normalised step).
      action: optional MPM control forces (n_groups, d) [N].
    Returns:
      (new state, wrenches (n_colliders, d + n_rot) [N, N m], aux dict).
      aux holds "eq4_before"/"eq4_after" when config.diagnostics.
    """
    colliders, cstates = tuple(colliders), tuple(cstates)
    if len(colliders) != len(cstates):
        raise ValueError(f"cstates: {len(cstates)} states for {len(colliders)} colliders")
    n_rot = 3 if model.dim == 3 else 1
    if not colliders:
        return mpm.step(model, state, action), jnp.zeros((0, model.dim + n_rot), state.x.dtype), {}
    config = config or ContactConfig.create()
    kind = ContactModel(config.kind)
    st = mpm.stencil(model, state.x)
    F_new, tau = mpm.constitutive(model, state.F, state.C)
    impulse = mpm.action_impulse(model, state, action)
    aux = {}
    if kind == ContactModel.PARTICLE:
        J, wrenches = particle_impulse(model, state, colliders, cstates, config)
        impulse = J if impulse is None else impulse + J
    grid = mpm.p2g(model, state, st, tau, impulse)
    v, mass = mpm.grid_momentum_to_velocity(model, grid)
    if kind == ContactModel.GRID:
        v, wrenches = grid_contact(model, colliders, cstates, v, mass)
        v = mpm.apply_walls(model, v)
    elif kind == ContactModel.PARTICLE:
        v = mpm.apply_walls(model, v)
    else:
        v = mpm.apply_walls(model, v)
        v, wrenches, aux = forecast_contact(model, state, st, v, mass, colliders, cstates, config)
        if config.reapply_walls:
            v = mpm.apply_walls(model, v)
    return mpm.g2p(model, state, st, v, F_new), wrenches, aux
