"""Penetration tracing of MPM particles against a cloth mesh (SoftMAC §III-D, Fig. 4).

A cloth is an open, possibly non-orientable surface: it has no inside, so its signed
distance is built from two parts, as in the paper:

* the **unsigned distance** ``|d|`` to the nearest face, with the foot point and its
  barycentric weights (:func:`closest_point_triangle`, exact in every Voronoi region:
  face, three edges, three vertices), found per particle with a uniform grid of the
  cloth's faces rebuilt every cloth step (fixed bin capacity chosen on the host,
  overflow reported in the state, never a silent miss); only particles inside the
  *contact band* (the cloth's bounding box grown by ``search_radius``) search, gathered
  into a fixed-capacity buffer, so the cost grows with the particles near the cloth;
* a binary **penetration state** ``z`` per particle (0: on the side it came from,
  1: crossed), traced through the simulation.  After every change of the particle
  positions (:func:`update_after_mpm`) or of the mesh (:func:`update_after_cloth`) the
  particle's side of the *locally oriented* surface is recomputed, and ``z`` flips
  exactly when that side changed.  The side is the sign of ``(x - q) . N`` with ``q``
  the foot point and ``N`` the angle-weighted pseudonormal of the feature ``q`` lies on
  (face normal, edge: sum of the two face normals, vertex: angle-weighted sum of the
  fan's normals), all in one local orientation: host-precomputed orientation flags
  relate every face to its neighbourhood (faces within a geometric radius, reached
  breadth-first over shared edges) and every vertex's fan, so a Möbius strip works.
  The pseudonormal sign is exact next to edges and vertices, so a particle moving
  through an edge or a vertex shared by several faces flips once; a flip also needs
  the surface to be within reach (``|d| <= `` the relative motion of the update), so
  motion alongside the surface never flips.

The signed distance is ``d = (1 - 2 z) |x - q|`` and the normal toward the particle's
legal side ``n = (1 - 2 z) (x - q) / |x - q|``.  :func:`query` gives them with the
contact point's velocity (the barycentric mix of the three vertex velocities), and
:func:`spread` sends per-particle forces back to the vertices with exactly the same
weights (its transpose).  The tracing itself is discrete and carries no gradient; the
distances, normals, weights, velocities and spread forces do (w.r.t. the vertex
positions and velocities and the particle positions).

Usage (one cloth, n particles)::

    tm = tracing.build(mesh, n_particles, search_radius=0.05)       # host, once
    ts = tracing.init(tm, cloth_x, x)                               # z = 0 everywhere
    # each MPM substep (cloth fixed):
    cq, idx = tracing.query_band(tm, ts, cloth_x, cloth_v, x)       # the collider
    cf = tracing.query_forecast(tm, ts, cloth_x, cloth_v, x, x + v * dt, idx)
    f_ext = tracing.spread(tm, cq.face, cq.weights, f_on_cloth)     # (n_vertices, 3)
    ts = tracing.update_after_mpm(tm, ts, cloth_x, x, x_new)
    # each cloth step (particles fixed):
    ts = tracing.update_after_cloth(tm, ts, cloth_x, cloth_x_new, x)
    tracing.flags(ts)                                               # host check

Shapes: ``cloth_x``, ``cloth_v`` (n_vertices, 3) [m], [m/s]; ``x`` (n_particles, 3) [m].
Design notes, costs and the differences from the reference code: docs/tracing.md.
"""

from __future__ import annotations

import enum
import itertools
import math as pymath
from collections import deque
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from softmac_jax.math import safe_norm, safe_normalize, sum_last
from softmac_jax.types import pytree_dataclass, static_field

# Region codes of :func:`closest_point_triangle`: the foot point lies in the face's
# interior, on vertex k (1 + k) or on the edge opposite vertex k (4 + k).
REGION_FACE = 0
REGION_VERTEX = 1
REGION_EDGE = 4


class TraceFlag(enum.IntFlag):
    """Bits of ``TraceState.flags`` (sticky: OR-ed over every update since init).

    BIN_OVERFLOW:  a grid bin held more faces than ``bin_capacity`` (faces missed).
    FACE_SPAN:     a face's grown box spanned more cells than its insertion block
                   (the cloth stretched beyond ``stretch``; faces missed).
    BAND_OVERFLOW: more particles in the contact band than ``band_capacity``
                   (particles not searched: treated as far from the cloth).
    TRACE_LOST:    a particle within reach of the surface whose nearest face moved
                   outside its previous face's neighbourhood (its z was kept).
    """

    BIN_OVERFLOW = 1
    FACE_SPAN = 2
    BAND_OVERFLOW = 4
    TRACE_LOST = 8


class _Table:
    """A read-only numpy array usable as static pytree metadata (hashed by content)."""

    __slots__ = ("array", "_hash")

    def __init__(self, array):
        a = np.array(array, copy=True)
        a.setflags(write=False)
        self.array = a
        self._hash = hash((a.shape, a.dtype.str, a.tobytes()))

    def __hash__(self):
        return self._hash

    def __eq__(self, other):
        return (isinstance(other, _Table) and self._hash == other._hash
                and self.array.shape == other.array.shape
                and np.array_equal(self.array, other.array))

    def __repr__(self):
        return f"_Table(shape={self.array.shape}, dtype={self.array.dtype})"


@pytree_dataclass
class TraceModel:
    """Static tables and sizes of the tracing of one cloth (built by :func:`build`).

    Attributes (all static; a changed value recompiles):
      n_vertices, n_faces, n_particles: counts.
      search_radius: r [m]; faces farther than r from a particle are not found, and the
                     contact band is the cloth's bounding box grown by r.
      cell_size:     grid cell edge h [m].
      dims:          (3,) grid cells per axis; cell indices wrap modulo dims.
      span:          cells per axis of a face's insertion block.
      bin_capacity:  faces per grid cell.
      band_capacity: particles searched per update.
      faces:         (n_faces, 3) vertex indices.
      adj, adj_flip: (n_faces, 3) face across the edge opposite each corner (-1: a
                     boundary edge) and its winding relative to this face (+1
                     consistent, -1 reversed, 0 boundary).
      corner_sign:   (n_faces, 3) winding of each face relative to the reference
                     orientation of the fan of the vertex at that corner.
      nbr, nbr_flip: (n_faces, n_nbr) each face's neighbourhood (itself first, padded
                     with -1) and the windings relative to it (+1 / -1, 0 padding).
      stretch:       the edge stretch the grid layout allows before FACE_SPAN.
    """

    n_vertices: int = static_field()
    n_faces: int = static_field()
    n_particles: int = static_field()
    search_radius: float = static_field()
    cell_size: float = static_field()
    dims: tuple = static_field()
    span: int = static_field()
    bin_capacity: int = static_field()
    band_capacity: int = static_field()
    faces: _Table = static_field()
    adj: _Table = static_field()
    adj_flip: _Table = static_field()
    corner_sign: _Table = static_field()
    nbr: _Table = static_field()
    nbr_flip: _Table = static_field()
    stretch: float = static_field(default=1.25)

    @property
    def n_cells(self) -> int:
        return int(np.prod(self.dims))

    @property
    def n_nbr(self) -> int:
        return int(self.nbr.array.shape[1])


@pytree_dataclass
class TraceState:
    """Per-particle tracing state (and the cloth's face grid) after the last update.

    Attributes:
      face:   (n_particles,) int32 nearest face, -1 where no face is within
              ``search_radius`` (or the particle is outside the contact band).
      z:      (n_particles,) int8 penetration state: 1 if the particle crossed the
              surface (an odd number of times) since it came within reach.
      side:   (n_particles,) int8 the particle's side (+1 / -1) w.r.t. its nearest
              face's own winding (0 where face = -1).
      band:   (band_capacity,) int32 the particles searched (band members in order,
              padded with n_particles).
      bins:   (n_cells, bin_capacity) int32 faces per grid cell (-1 padding).
      origin: (3,) grid origin [m].
      flags:  () int32 :class:`TraceFlag` bits, sticky.
    """

    face: jax.Array
    z: jax.Array
    side: jax.Array
    band: jax.Array
    bins: jax.Array
    origin: jax.Array
    flags: jax.Array


@pytree_dataclass
class ClothQuery:
    """The cloth as a collider, seen from m particles (see :func:`query`).

    Attributes:
      distance: (m,) signed distance [m], < 0 where the particle is on its wrong side;
                ``search_radius`` where no face is within reach.
      normal:   (m, 3) unit normal toward the particle's legal side (0 if invalid).
      velocity: (m, 3) velocity of the contact point [m/s] (0 if invalid).
      point:    (m, 3) contact (foot) point on the cloth [m] (the particle if invalid).
      weights:  (m, 3) barycentric weights of the contact point on its face's vertices.
      face:     (m,) int32 the face, -1 if none.
      valid:    (m,) bool, a face is within reach.
    """

    distance: jax.Array
    normal: jax.Array
    velocity: jax.Array
    point: jax.Array
    weights: jax.Array
    face: jax.Array
    valid: jax.Array


# ============================================================================ geometry


def _dot(u, v):
    return sum_last(u * v)


def _cross(u, v):
    return jnp.stack([u[..., 1] * v[..., 2] - u[..., 2] * v[..., 1],
                      u[..., 2] * v[..., 0] - u[..., 0] * v[..., 2],
                      u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]], -1)


def _guard(cond, den):
    """den where cond, else 1 (a denominator only used where cond holds)."""
    return jnp.where(cond, den, 1.0)


def closest_point_triangle(p, a, b, c):
    """Closest point of triangles (a, b, c) to points p, with barycentric weights.

    Voronoi-region classification by the signs of edge projections and of the
    barycentric areas (as in Ericson, Real-Time Collision Detection §5.1.5), with the
    areas computed from cross products (better conditioned on slivers than the
    dot-product form) and edge parameters from direct edge lengths.  Degenerate
    triangles (area below ``(64 eps)^2`` of the longest edge squared) reduce to their
    longest edge.  Branch-free and gradient-safe (every division is guarded), and
    broadcast over leading dimensions.

    Args:
      p, a, b, c: (..., 3) broadcast-compatible points and vertices [m].
    Returns:
      q: (..., 3) closest point; w: (..., 3) weights, ``q = w0 a + w1 b + w2 c``,
      w >= 0, sum 1; region: (...,) int32 (REGION_FACE, REGION_VERTEX + k for vertex
      k, REGION_EDGE + k for the edge opposite vertex k).
    """
    ab, ac, bc = b - a, c - a, c - b
    ap, bp, cp = p - a, p - b, p - c
    d1, d2 = _dot(ab, ap), _dot(ac, ap)
    d3, d4 = _dot(ab, bp), _dot(ac, bp)
    d5, d6 = _dot(ab, cp), _dot(ac, cp)
    n = _cross(ab, ac)
    va = _dot(n, _cross(bp, cp))  # barycentric areas x |n|^2
    vb = _dot(n, _cross(cp, ap))
    vc = _dot(n, _cross(ap, bp))
    lab, lac, lbc = _dot(ab, ab), _dot(ac, ac), _dot(bc, bc)
    in_a = (d1 <= 0) & (d2 <= 0)
    in_b = ~in_a & (d3 >= 0) & (d4 <= d3)
    in_ab = ~in_a & ~in_b & (vc <= 0) & (d1 >= 0) & (d3 <= 0)
    rest = ~(in_a | in_b | in_ab)
    in_c = rest & (d6 >= 0) & (d5 <= d6)
    in_ac = rest & ~in_c & (vb <= 0) & (d2 >= 0) & (d6 <= 0)
    in_bc = rest & ~in_c & ~in_ac & (va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0)
    in_f = rest & ~(in_c | in_ac | in_bc)

    # Degenerate triangle (checked first: it guards the divisions below).
    lmax = jnp.maximum(jnp.maximum(lab, lac), lbc)
    tol = (64.0 * jnp.finfo(lmax.dtype).eps) ** 2
    degen = _dot(n, n) <= tol * lmax * lmax
    ok = ~degen
    t_ab = jnp.clip(d1 / _guard(in_ab & ok, lab), 0.0, 1.0)
    t_ac = jnp.clip(d2 / _guard(in_ac & ok, lac), 0.0, 1.0)
    t_bc = jnp.clip(_dot(bp, bc) / _guard(in_bc & ok, lbc), 0.0, 1.0)
    pa, pb, pc = jnp.maximum(va, 0.0), jnp.maximum(vb, 0.0), jnp.maximum(vc, 0.0)
    s = _guard(in_f & ok, pa + pb + pc)
    ia, ib, ic = pa / s, pb / s, pc / s

    one, zero = jnp.ones_like(d1), jnp.zeros_like(d1)

    def pick(*cases, default):
        out = default
        for m, val in cases:
            out = jnp.where(m, val, out)
        return out

    w0 = pick((in_a, one), (in_b, zero), (in_ab, 1 - t_ab), (in_c, zero), (in_ac, 1 - t_ac),
              (in_bc, zero), default=ia)
    w1 = pick((in_a, zero), (in_b, one), (in_ab, t_ab), (in_c, zero), (in_ac, zero),
              (in_bc, 1 - t_bc), default=ib)
    w2 = pick((in_a, zero), (in_b, zero), (in_ab, zero), (in_c, one), (in_ac, t_ac),
              (in_bc, t_bc), default=ic)
    region = pick((in_a, 1), (in_b, 2), (in_ab, 6), (in_c, 3), (in_ac, 5), (in_bc, 4),
                  default=0).astype(jnp.int32)

    # A degenerate triangle is its longest edge.
    use_ab = (lab >= lac) & (lab >= lbc)
    use_ac = ~use_ab & (lac >= lbc)
    use_bc = ~use_ab & ~use_ac
    te = jnp.clip(jnp.where(use_ab, d1, jnp.where(use_ac, d2, _dot(bp, bc)))
                  / _guard(degen & (lmax > 0), jnp.where(use_ab, lab, jnp.where(use_ac, lac, lbc))),
                  0.0, 1.0)
    e0 = jnp.where(use_bc, zero, 1 - te)
    e1 = jnp.where(use_ab, te, jnp.where(use_bc, 1 - te, zero))
    e2 = jnp.where(use_ab, zero, te)
    e_end = jnp.where(use_ab, jnp.where(te <= 0, 1, jnp.where(te >= 1, 2, 6)),
                      jnp.where(use_ac, jnp.where(te <= 0, 1, jnp.where(te >= 1, 3, 5)),
                                jnp.where(te <= 0, 2, jnp.where(te >= 1, 3, 4))))
    w0, w1, w2 = (jnp.where(degen, e, w) for e, w in ((e0, w0), (e1, w1), (e2, w2)))
    region = jnp.where(degen, e_end, region).astype(jnp.int32)

    # Materialise the weights and the region once (a division, which XLA:CPU does not
    # duplicate into its consumers): recomputed copies of the comparisons above could
    # otherwise take different branches at ties (FMA contraction), and q would not be
    # the point the weights describe.
    packed = jnp.stack([w0, w1, w2, region.astype(w0.dtype)], -1)
    packed = packed / jnp.where(jnp.isnan(packed), 0.0, 1.0).astype(packed.dtype)
    w = packed[..., :3]
    q = w[..., 0:1] * a + w[..., 1:2] * b + w[..., 2:3] * c
    return q, w, packed[..., 3].astype(jnp.int32)


def point_triangle_distance(p, a, b, c):
    """Unsigned distance from p to triangles (a, b, c), with foot point and weights.

    Returns:
      dist (...,) [m], q (..., 3), w (..., 3): see :func:`closest_point_triangle`.
      The gradient of dist is finite everywhere (zero at p on the triangle).
    """
    q, w, _ = closest_point_triangle(p, a, b, c)
    return safe_norm(p - q), q, w


# ================================================================ host-side topology


def _np_point_triangle(p, a, b, c):
    """(numpy, host) squared distances of points p to triangles, all (k, 3)."""
    ab, ac, ap = b - a, c - a, p - a
    d00, d01, d11 = (ab * ab).sum(-1), (ab * ac).sum(-1), (ac * ac).sum(-1)
    d20, d21 = (ap * ab).sum(-1), (ap * ac).sum(-1)
    den = d00 * d11 - d01 ** 2
    ok = den > 0
    den = np.where(ok, den, 1.0)
    v = (d11 * d20 - d01 * d21) / den
    w = (d00 * d21 - d01 * d20) / den
    inside = ok & (v >= 0) & (w >= 0) & (v + w <= 1)
    q = a + v[:, None] * ab + w[:, None] * ac
    best = np.where(inside, ((p - q) ** 2).sum(-1), np.inf)
    for u0, u1 in ((a, b), (b, c), (c, a)):
        best = np.minimum(best, _np_point_segment(p, u0, u1))
    return best


def _np_point_segment(p, a, b):
    e = b - a
    t = np.clip(((p - a) * e).sum(-1) / np.maximum((e * e).sum(-1), 1e-300), 0.0, 1.0)
    return ((p - a - t[:, None] * e) ** 2).sum(-1)


def _np_segment_segment(p1, q1, p2, q2):
    """(numpy, host) squared distances between segments [p1, q1] and [p2, q2]."""
    d1, d2, r = q1 - p1, q2 - p2, p1 - p2
    a, e = (d1 * d1).sum(-1), (d2 * d2).sum(-1)
    b, c, f = (d1 * d2).sum(-1), (d1 * r).sum(-1), (d2 * r).sum(-1)
    den = a * e - b * b
    s = np.where(den > 1e-14 * a * e, np.clip((b * f - c * e) / np.where(den > 0, den, 1.0), 0, 1), 0.0)
    t = (b * s + f) / np.maximum(e, 1e-300)
    s = np.where(t < 0, np.clip(-c / np.maximum(a, 1e-300), 0, 1),
                 np.where(t > 1, np.clip((b - c) / np.maximum(a, 1e-300), 0, 1), s))
    t = np.clip(t, 0, 1)
    return ((p1 + s[:, None] * d1 - p2 - t[:, None] * d2) ** 2).sum(-1)


def _np_triangle_distance(t0, t1):
    """(numpy, host) distances between triangles t0[i] and t1[i], both (k, 3, 3)."""
    best = np.full(t0.shape[0], np.inf)
    for i in range(3):
        best = np.minimum(best, _np_point_triangle(t0[:, i], t1[:, 0], t1[:, 1], t1[:, 2]))
        best = np.minimum(best, _np_point_triangle(t1[:, i], t0[:, 0], t0[:, 1], t0[:, 2]))
        for j in range(3):
            best = np.minimum(best, _np_segment_segment(t0[:, i], t0[:, (i + 1) % 3],
                                                        t1[:, j], t1[:, (j + 1) % 3]))
    return np.sqrt(best)


def _close_pairs(tris, radius):
    """(host) {(f, g): distance} for the face pairs within ``radius`` of each other."""
    cen = tris.mean(1)
    crad = np.linalg.norm(tris - cen[:, None], axis=-1).max(1)
    pf, pg = [], []
    for s0 in range(0, len(tris), 1024):  # centroid pre-test, in row blocks
        d = np.linalg.norm(cen[s0:s0 + 1024, None] - cen[None], axis=-1)
        i, j = np.nonzero(d <= radius + crad[s0:s0 + 1024, None] + crad[None] + 1e-12)
        pf.append(i + s0)
        pg.append(j)
    pf, pg = np.concatenate(pf), np.concatenate(pg)
    dist = _np_triangle_distance(tris[pf], tris[pg])
    keep = dist <= radius
    return {(int(f), int(g)): float(d) for f, g, d in zip(pf[keep], pg[keep], dist[keep])}


def face_adjacency(faces):
    """(host) Face across the edge opposite each corner, and its relative winding.

    Returns:
      adj (n_faces, 3) int32 (-1 on boundary edges), flip (n_faces, 3) int8: +1 if
      the neighbour runs the shared edge the other way (consistent winding), -1 if
      the same way (reversed), 0 on the boundary.
    """
    f = np.asarray(faces, np.int64)
    adj = -np.ones(f.shape, np.int32)
    flip = np.zeros(f.shape, np.int8)
    edges: dict = {}
    for g, tri in enumerate(f.tolist()):
        for k in range(3):
            u, v = tri[(k + 1) % 3], tri[(k + 2) % 3]
            edges.setdefault((min(u, v), max(u, v)), []).append((g, k, u))
    for lst in edges.values():
        if len(lst) == 2:
            (g, k, u1), (h, j, u2) = lst
            s = -1 if u1 == u2 else 1
            adj[g, k], adj[h, j] = h, g
            flip[g, k] = flip[h, j] = s
    return adj, flip


def _corner_signs(faces, adj, flip):
    """Winding of each face relative to its vertex fans' reference orientations."""
    f = np.asarray(faces, np.int64)
    sign = np.zeros(f.shape, np.int8)
    corners: dict = {}
    for g, tri in enumerate(f.tolist()):
        for k, v in enumerate(tri):
            corners.setdefault(v, []).append((g, k))
    for v, lst in corners.items():
        for g0, k0 in lst:  # one BFS per connected fan (bow-tie vertices have several)
            if sign[g0, k0]:
                continue
            sign[g0, k0] = 1
            queue = deque([(g0, k0)])
            while queue:
                g, k = queue.popleft()
                for e in ((k + 1) % 3, (k + 2) % 3):  # the two edges through v
                    h = adj[g, e]
                    if h < 0:
                        continue
                    j = int(np.flatnonzero(f[h] == v)[0])
                    if not sign[h, j]:
                        sign[h, j] = sign[g, k] * flip[g, e]
                        queue.append((h, j))
    return sign


def neighbourhoods(vertices, faces, radius, adj=None, flip=None):
    """(host) Per face, the faces within ``radius`` reached over shared edges.

    Breadth-first from each face over shared edges, keeping a face only if its
    distance to the centre face (rest shape) is at most ``radius``; the winding of each
    kept face relative to the centre comes from the first path that reaches it.

    Returns:
      nbr (n_faces, k) int32 (the centre first, padded with -1), sign (n_faces, k) int8.
    Raises:
      ValueError: if a neighbourhood is not orientable (``radius`` too large for the
        mesh, e.g. wrapping around a Möbius strip).
    """
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    if adj is None or flip is None:
        adj, flip = face_adjacency(f)
    close = _close_pairs(v[f], radius)
    lists, signs = [], []
    for c in range(len(f)):
        sign = {c: 1}
        order, queue = [c], deque([c])
        while queue:
            g = queue.popleft()
            for k in range(3):
                h = int(adj[g, k])
                if h >= 0 and h not in sign and (c, h) in close:
                    sign[h] = sign[g] * int(flip[g, k])
                    order.append(h)
                    queue.append(h)
        for g in order:
            for k in range(3):
                h = int(adj[g, k])
                if h in sign and sign[h] != sign[g] * flip[g, k]:
                    raise ValueError(f"neighbourhood of face {c} (radius {radius}) is not "
                                     "orientable: use a smaller neighbourhood_radius")
        lists.append(order)
        signs.append([sign[g] for g in order])
    k = max(map(len, lists))
    nbr = -np.ones((len(f), k), np.int32)
    sg = np.zeros((len(f), k), np.int8)
    for i, (o, s) in enumerate(zip(lists, signs)):
        nbr[i, :len(o)] = o
        sg[i, :len(s)] = s
    return nbr, sg


def _grid_keys_np(tris, origin, r, h, dims, span):
    """(host) The cells each face is inserted in (same rule as :func:`_build_bins`)."""
    r = r * (1.0 + 1e-4)
    lo = np.floor((tris.min(1) - r - origin) / h).astype(np.int64)
    hi = np.floor((tris.max(1) + r - origin) / h).astype(np.int64)
    off = np.asarray(list(itertools.product(range(span), repeat=3)), np.int64)
    cells = lo[:, None, :] + off[None]  # (F, S^3, 3)
    ok = np.all(cells <= hi[:, None, :], -1)
    centre = (origin + (cells + 0.5) * h).reshape(-1, 3)
    t = np.repeat(tris, off.shape[0], axis=0)
    d2 = _np_point_triangle(centre, t[:, 0], t[:, 1], t[:, 2]).reshape(ok.shape)
    ok &= d2 <= (r + 0.5 * np.sqrt(3.0) * h) ** 2
    w = np.mod(cells, np.asarray(dims))
    key = (w[..., 0] * dims[1] + w[..., 1]) * dims[2] + w[..., 2]
    return key[ok], bool(np.any(hi - lo >= span))


def build(mesh, n_particles: int, *, search_radius: float, neighbourhood_radius=None,
          cell_size=None, bin_capacity=None, band_capacity=None, capacity_multiplier=2.0,
          stretch=1.25, max_cells_per_axis=32) -> TraceModel:
    """Build the tracing tables of one cloth mesh on the host.

    Args:
      mesh: a :class:`softmac_jax.mesh.ClothMesh` (or anything with ``vertices``
        (n_vertices, 3) and ``faces`` (n_faces, 3)); its vertices are the rest shape.
      n_particles: number of MPM particles traced.
      search_radius: r [m]; at least the contact band d_hat plus the largest
        particle or cloth motion of one update.
      neighbourhood_radius: [m] faces within it (rest shape) form a face's local
        patch; default the mean edge length.
      cell_size: grid cell edge [m]; default a third of (stretch x longest edge +
        2 r), so a face's grown box spans at most 4 cells per axis.
      bin_capacity: faces per cell; default capacity_multiplier x the fullest cell of
        the rest shape.
      band_capacity: particles searched per update; default n_particles.
      capacity_multiplier: headroom of the default bin capacity (folds stack layers).
      stretch: edge stretch allowed before FACE_SPAN is raised.
      max_cells_per_axis: cap on the grid's cells per axis (cells wrap around).
    Raises:
      ValueError: on invalid meshes or arguments.
    """
    from softmac_jax import mesh as mesh_mod

    v = np.asarray(mesh.vertices, np.float64)
    f = np.asarray(mesh.faces, np.int64)
    mesh_mod.validate_mesh(v, f)
    r = float(search_radius)
    if not r > 0:
        raise ValueError(f"search_radius: must be > 0, got {search_radius}")
    if n_particles < 1:
        raise ValueError(f"n_particles: must be >= 1, got {n_particles}")
    elen = np.linalg.norm(v[f[:, [1, 2, 0]]] - v[f], axis=-1)
    rad = float(np.mean(elen)) if neighbourhood_radius is None else float(neighbourhood_radius)
    if not rad >= 0:
        raise ValueError(f"neighbourhood_radius: must be >= 0, got {neighbourhood_radius}")
    ext = float(stretch) * float(elen.max()) + 2.0 * r
    h = ext / 3.0 if cell_size is None else float(cell_size)
    if not h > 0:
        raise ValueError(f"cell_size: must be > 0, got {cell_size}")
    span = int(pymath.ceil(ext / h)) + 1
    diag = float(np.linalg.norm(v.max(0) - v.min(0)))
    per_axis = min(max(int(pymath.ceil((float(stretch) * diag + 2 * r) / h)) + 1, span),
                   max(int(max_cells_per_axis), span))
    dims = (per_axis,) * 3
    if bin_capacity is None:
        keys, _ = _grid_keys_np(v[f], v.min(0) - r, r, h, dims, span)
        fullest = int(np.bincount(keys).max())
        bin_capacity = max(4, int(pymath.ceil(float(capacity_multiplier) * fullest)))
    band_capacity = int(n_particles if band_capacity is None else min(band_capacity, n_particles))
    if band_capacity < 1 or int(bin_capacity) < 1:
        raise ValueError("band_capacity and bin_capacity must be >= 1")
    adj, flip = face_adjacency(f)
    nbr, nsign = neighbourhoods(v, f, rad, adj, flip)
    return TraceModel(
        n_vertices=int(v.shape[0]), n_faces=int(f.shape[0]), n_particles=int(n_particles),
        search_radius=r, cell_size=h, dims=dims, span=span, bin_capacity=int(bin_capacity),
        band_capacity=band_capacity, faces=_Table(f.astype(np.int32)), adj=_Table(adj),
        adj_flip=_Table(flip), corner_sign=_Table(_corner_signs(f, adj, flip)),
        nbr=_Table(nbr), nbr_flip=_Table(nsign), stretch=float(stretch))


def grow(model: TraceModel, flags) -> TraceModel:
    """(host) A model with more room where ``flags`` reports an overflow.

    BIN_OVERFLOW doubles ``bin_capacity``, BAND_OVERFLOW doubles ``band_capacity`` (at
    most n_particles), FACE_SPAN adds a cell to the insertion block.  Rebuild the state
    with :func:`init` (JAX-MD's allocate / update / reallocate pattern).
    """
    fl = TraceFlag(int(flags))
    changes: dict[str, Any] = {}
    if fl & TraceFlag.BIN_OVERFLOW:
        changes["bin_capacity"] = 2 * model.bin_capacity
    if fl & TraceFlag.BAND_OVERFLOW:
        changes["band_capacity"] = min(2 * model.band_capacity, model.n_particles)
    if fl & TraceFlag.FACE_SPAN:
        changes["span"] = model.span + 1
        changes["dims"] = tuple(max(d, model.span + 1) for d in model.dims)
    return model.replace(**changes)


def flags(state: TraceState) -> TraceFlag:
    """(host) The state's sticky :class:`TraceFlag` bits."""
    return TraceFlag(int(np.asarray(jax.device_get(state.flags))))


# ===================================================================== device side


def _faces(model):
    return jnp.asarray(model.faces.array)


def _face_vertices(model, cloth_x):
    """(n_faces, 3, 3): the vertices of every face."""
    return cloth_x[_faces(model)]


def _bbox(model, cloth_x):
    X = jax.lax.stop_gradient(cloth_x)
    return jnp.min(X, 0) - model.search_radius, jnp.max(X, 0) + model.search_radius


def _cell_key(model, origin, p):
    """Linear (wrapped) cell index of points p (..., 3)."""
    cell = jnp.floor((p - origin) / model.cell_size).astype(jnp.int32)
    d = model.dims
    w = jnp.mod(cell, jnp.asarray(d, jnp.int32))
    return (w[..., 0] * d[1] + w[..., 1]) * d[2] + w[..., 2]


def _dist2(p, a, b, c):
    """Squared distance from p to triangles (a, b, c), each a tuple of 3 component
    arrays (broadcast).  One output, so XLA:CPU fuses it into a single loop with its
    gathers; the region logic is that of :func:`closest_point_triangle` in the plain
    dot-product form (accurate enough to rank faces; the chosen face is then
    recomputed with :func:`closest_point_triangle`)."""
    ab = [b[i] - a[i] for i in range(3)]
    ac = [c[i] - a[i] for i in range(3)]
    ap = [p[i] - a[i] for i in range(3)]
    dot = lambda u, v: u[0] * v[0] + u[1] * v[1] + u[2] * v[2]  # noqa: E731
    d1, d2 = dot(ab, ap), dot(ac, ap)
    e00, e01, e11 = dot(ab, ab), dot(ab, ac), dot(ac, ac)
    d3, d4 = d1 - e00, d2 - e01  # (ab, ac) . (p - b)
    d5, d6 = d1 - e01, d2 - e11  # (ab, ac) . (p - c)
    vc, vb, va = d1 * d4 - d3 * d2, d5 * d2 - d1 * d6, d3 * d6 - d5 * d4
    in_a = (d1 <= 0) & (d2 <= 0)
    in_b = (d3 >= 0) & (d4 <= d3)
    in_ab = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
    in_c = (d6 >= 0) & (d5 <= d6)
    in_ac = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
    in_bc = (va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0)
    den = va + vb + vc
    inv = 1.0 / jnp.where(den > 0, den, 1.0)
    v, w = vb * inv, vc * inv
    t = (d4 - d3) / jnp.where(in_bc, d4 - d3 + d5 - d6, 1.0)
    v, w = jnp.where(in_bc, 1.0 - t, v), jnp.where(in_bc, t, w)
    t = d2 / jnp.where(in_ac, e11, 1.0)
    v, w = jnp.where(in_ac, 0.0, v), jnp.where(in_ac, t, w)
    v, w = jnp.where(in_c, 0.0, v), jnp.where(in_c, 1.0, w)
    t = d1 / jnp.where(in_ab, e00, 1.0)
    v, w = jnp.where(in_ab, t, v), jnp.where(in_ab, 0.0, w)
    v, w = jnp.where(in_b, 1.0, v), jnp.where(in_b, 0.0, w)
    v, w = jnp.where(in_a, 0.0, v), jnp.where(in_a, 0.0, w)
    r = [ap[i] - v * ab[i] - w * ac[i] for i in range(3)]
    return dot(r, r)


def _soa(tri):
    """(F, 3, 3) -> 9 component rows (9, F): vertex k, component i at row 3 k + i."""
    return jnp.transpose(tri.reshape(-1, 9))


def _build_bins(model, cloth_x):
    """The face grid of the mesh cloth_x: (bins, origin, flags).

    Every face goes into the cells of the block covering its box grown by r whose
    centre lies within r + h sqrt(3)/2 of the face (so a particle within r of the
    face lies in one of them), listed per cell in face order.
    """
    X = jax.lax.stop_gradient(cloth_x)
    tri = _face_vertices(model, X)
    r = model.search_radius * (1.0 + 1e-4)  # round-off margin at the band's edge
    origin = jnp.min(X, 0) - model.search_radius
    h, S, d = model.cell_size, model.span, model.dims
    lo = jnp.floor((jnp.min(tri, 1) - r - origin) / h).astype(jnp.int32)
    hi = jnp.floor((jnp.max(tri, 1) + r - origin) / h).astype(jnp.int32)
    off = jnp.asarray(list(itertools.product(range(S), repeat=3)), jnp.int32)
    cells = lo[:, None, :] + off[None]  # (F, S^3, 3)
    centre = origin + (cells.astype(X.dtype) + 0.5) * h
    t = _soa(tri)[:, :, None]
    d2 = _dist2([centre[..., i] for i in range(3)], t[0:3], t[3:6], t[6:9])
    ok = jnp.all(cells <= hi[:, None, :], -1) & (d2 <= (r + 0.5 * float(np.sqrt(3.0)) * h) ** 2)
    w = jnp.mod(cells, jnp.asarray(d, jnp.int32))
    n_cells, F = model.n_cells, model.n_faces
    key = jnp.where(ok, (w[..., 0] * d[1] + w[..., 1]) * d[2] + w[..., 2], n_cells).reshape(-1)
    face_id = jnp.broadcast_to(jnp.arange(F, dtype=jnp.int32)[:, None], ok.shape).reshape(-1)
    if (n_cells + 1) * F < 2 ** 31:  # one int32 sort of key * F + face (faster than argsort)
        comb = jnp.sort(key * F + face_id)
        key_s, face_s = comb // F, comb % F
    else:
        order = jnp.argsort(key, stable=True)
        key_s, face_s = key[order], face_id[order]
    count = jnp.zeros((n_cells + 1,), jnp.int32).at[key].add(1)
    start = jnp.cumsum(count) - count
    pos = jnp.arange(key.shape[0], dtype=jnp.int32) - start[key_s]
    cap = model.bin_capacity
    bins = jnp.full((n_cells, cap), -1, jnp.int32).at[key_s, pos].set(face_s, mode="drop")
    fl = jnp.where(jnp.any((key_s < n_cells) & (pos >= cap)), int(TraceFlag.BIN_OVERFLOW), 0)
    fl = fl | jnp.where(jnp.any(hi - lo >= S), int(TraceFlag.FACE_SPAN), 0)
    return bins, origin, fl.astype(jnp.int32)


def _prefix_count(mask):
    """Inclusive prefix count of a bool (n,) as int32 (blocked matmuls: XLA:CPU's
    cumsum of a long vector is a slow reduce-window)."""
    n = mask.shape[0]
    if n >= 2 ** 24:
        return jnp.cumsum(mask.astype(jnp.int32))
    m = 64
    nb = -(-n // m)
    x = jnp.pad(mask.astype(jnp.float32), (0, nb * m - n)).reshape(nb, m)
    inner = x @ jnp.asarray(np.triu(np.ones((m, m), np.float32)))
    tot = inner[:, -1]
    off = jnp.cumsum(tot) - tot
    return (inner + off[:, None]).reshape(-1)[:n].astype(jnp.int32)


def _compact(mask, size):
    """(size,) int32 indices of mask's True entries in order (padded with n), count."""
    n = mask.shape[0]
    pos = _prefix_count(mask) - 1
    iota = jnp.arange(n, dtype=jnp.int32)
    tgt = jnp.where(mask & (pos < size), pos, size + iota)
    idx = jnp.full((size,), n, jnp.int32).at[tgt].set(iota, mode="drop", unique_indices=True)
    return idx, jnp.sum(mask.astype(jnp.int32))


def compact_indices(mask, size: int):
    """(size,) int32 indices of the True entries of mask (n,) in order, padded with n
    (entries past ``size`` are dropped); no gradient (discrete)."""
    return _compact(jax.lax.stop_gradient(mask), size)[0]


def _nearest(model, bins, origin, tri, p):
    """Nearest binned face of points p (m, 3): (face (m,) or -1, squared distance)."""
    cand = bins[_cell_key(model, origin, p)]  # (m, C)
    ok = cand >= 0
    c = jnp.where(ok, cand, 0)
    t = [row[c] for row in _soa(tri)]
    d2 = _dist2([p[:, i:i + 1] for i in range(3)], t[0:3], t[3:6], t[6:9])
    d2 = jnp.where(ok, d2, jnp.inf)
    j = jnp.argmin(d2, -1)
    d2min = jnp.take_along_axis(d2, j[:, None], -1)[:, 0]
    face = jnp.take_along_axis(cand, j[:, None], -1)[:, 0]
    near = d2min <= model.search_radius ** 2
    return jnp.where(near, face, -1), d2min


def _face_normals(tri):
    return safe_normalize(_cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]))


def _vertex_pseudonormals(model, tri, fn):
    """(n_vertices, 3) angle-weighted normals, each in its fan's reference winding."""
    ang = []
    for k in range(3):
        e1 = tri[:, (k + 1) % 3] - tri[:, k]
        e2 = tri[:, (k + 2) % 3] - tri[:, k]
        ang.append(jnp.arctan2(safe_norm(_cross(e1, e2)), _dot(e1, e2)))
    ang = jnp.stack(ang, 1)  # (F, 3)
    cs = jnp.asarray(model.corner_sign.array, tri.dtype)
    contrib = (cs * ang)[..., None] * fn[:, None, :]
    return jnp.zeros((model.n_vertices, 3), tri.dtype).at[_faces(model).reshape(-1)].add(
        contrib.reshape(-1, 3))


def _side(model, tri, fn, vn, face, p, q, region):
    """+1 / -1: the side of p w.r.t. face's winding, by the pseudonormal at q."""
    fsafe = jnp.maximum(face, 0)
    k_e = jnp.clip(region - REGION_EDGE, 0, 2)
    k_v = jnp.clip(region - REGION_VERTEX, 0, 2)
    adj = jnp.asarray(model.adj.array)[fsafe, k_e]
    aflip = jnp.asarray(model.adj_flip.array, tri.dtype)[fsafe, k_e]
    n_face = fn[fsafe]
    n_edge = n_face + aflip[:, None] * fn[jnp.maximum(adj, 0)]
    vid = _faces(model)[fsafe, k_v]
    csign = jnp.asarray(model.corner_sign.array, tri.dtype)[fsafe, k_v]
    n_vert = csign[:, None] * vn[vid]
    N = jnp.where((region >= REGION_EDGE)[:, None], n_edge,
                  jnp.where((region >= REGION_VERTEX)[:, None], n_vert, n_face))
    return jnp.where(_dot(p - q, N) >= 0, 1, -1).astype(jnp.int8)


def _reach(disp, X):
    """The largest distance from the surface at which a move of length disp may have
    crossed it (disp plus round-off)."""
    return disp * (1 + 1e-6) + jnp.finfo(X.dtype).eps * 16 * (1.0 + jnp.max(jnp.abs(X)))


def _retrace(model, state, cloth_x, x, disp, bins, origin, fl):
    """Search the band, recompute sides, flip z where the side changed within reach."""
    n = x.shape[0]
    X = jax.lax.stop_gradient(cloth_x)
    x = jax.lax.stop_gradient(x)
    lo, hi = _bbox(model, X)
    inband = jnp.all((x >= lo) & (x <= hi), -1)
    idx, count = _compact(inband, model.band_capacity)
    fl = fl | jnp.where(count > model.band_capacity, int(TraceFlag.BAND_OVERFLOW), 0)
    slot = idx < n
    ii = jnp.minimum(idx, n - 1)
    p = x[ii]
    tri = _face_vertices(model, X)
    face, _ = _nearest(model, bins, origin, tri, p)
    face = jnp.where(slot, face, -1)
    near = face >= 0
    t = tri[jnp.maximum(face, 0)]
    q, _, region = closest_point_triangle(p, t[:, 0], t[:, 1], t[:, 2])
    fn = _face_normals(tri)
    s_cur = _side(model, tri, fn, _vertex_pseudonormals(model, tri, fn), face, p, q, region)

    f_prev = jnp.where(slot, state.face[ii], -1)
    z_prev, s_prev = state.z[ii], state.side[ii]
    row = jnp.asarray(model.nbr.array)[jnp.maximum(f_prev, 0)]  # (B, K)
    hit = row == face[:, None]
    found = jnp.any(hit, -1)
    o = jnp.sum(jnp.where(hit, jnp.asarray(model.nbr_flip.array, jnp.int8)[jnp.maximum(f_prev, 0)], 0),
                -1).astype(jnp.int8)
    reach = safe_norm(p - q) <= _reach(disp[ii] if jnp.ndim(disp) else disp, X)
    had = (f_prev >= 0) & near
    flip = had & found & reach & (s_prev != o * s_cur)
    lost = had & ~found & reach
    z_new = jnp.where(had, z_prev ^ flip.astype(jnp.int8), 0).astype(jnp.int8)
    s_new = jnp.where(near, s_cur, 0).astype(jnp.int8)
    fl = fl | jnp.where(jnp.any(lost), int(TraceFlag.TRACE_LOST), 0)

    tgt = jnp.where(slot, idx, n)
    return TraceState(
        face=jnp.full((n,), -1, jnp.int32).at[tgt].set(face, mode="drop"),
        z=jnp.zeros((n,), jnp.int8).at[tgt].set(z_new, mode="drop"),
        side=jnp.zeros((n,), jnp.int8).at[tgt].set(s_new, mode="drop"),
        band=idx, bins=bins, origin=origin, flags=(state.flags | fl).astype(jnp.int32))


def init(model: TraceModel, cloth_x, x) -> TraceState:
    """Initial tracing state: nearest faces found, z = 0 (every side is legal).

    Args:
      cloth_x: (n_vertices, 3) cloth positions [m]; x: (n_particles, 3) particles [m].
    """
    n = x.shape[0]
    if n != model.n_particles or cloth_x.shape[0] != model.n_vertices:
        raise ValueError(f"init: expected {model.n_particles} particles and "
                         f"{model.n_vertices} vertices, got {n} and {cloth_x.shape[0]}")
    bins, origin, fl = _build_bins(model, cloth_x)
    empty = TraceState(face=jnp.full((n,), -1, jnp.int32), z=jnp.zeros((n,), jnp.int8),
                       side=jnp.zeros((n,), jnp.int8),
                       band=jnp.full((model.band_capacity,), n, jnp.int32), bins=bins,
                       origin=origin, flags=jnp.zeros((), jnp.int32))
    return _retrace(model, empty, cloth_x, x, jnp.zeros((), x.dtype), bins, origin, fl)


def update_after_mpm(model: TraceModel, state: TraceState, cloth_x, x_old, x_new) -> TraceState:
    """Trace the particles' move x_old -> x_new against the fixed mesh cloth_x.

    Args:
      cloth_x: (n_vertices, 3) the mesh of the last update [m] (its grid is reused).
      x_old, x_new: (n_particles, 3) positions before / after the MPM substep [m].
    """
    disp = safe_norm(jax.lax.stop_gradient(x_new - x_old))
    return _retrace(model, state, cloth_x, x_new, disp, state.bins, state.origin,
                    jnp.zeros((), jnp.int32))


def update_after_cloth(model: TraceModel, state: TraceState, cloth_x_old, cloth_x_new, x) -> TraceState:
    """Trace the mesh's move cloth_x_old -> cloth_x_new past fixed particles x.

    Rebuilds the face grid on cloth_x_new.  The reach of the move is the largest
    vertex displacement.

    Args:
      cloth_x_old, cloth_x_new: (n_vertices, 3) the mesh before / after the cloth step.
      x: (n_particles, 3) particle positions [m].
    """
    disp = jnp.max(safe_norm(jax.lax.stop_gradient(cloth_x_new - cloth_x_old)))
    bins, origin, fl = _build_bins(model, cloth_x_new)
    return _retrace(model, state, cloth_x_new, x, disp, bins, origin, fl)


def query_faces(model: TraceModel, cloth_x, cloth_v, x, face, z) -> ClothQuery:
    """The cloth as a collider at particles x (m, 3) with given faces (m,) and z (m,).

    Differentiable w.r.t. cloth_x, cloth_v and x; face and z are discrete.
    """
    face = jax.lax.stop_gradient(face)
    valid = face >= 0
    vid = _faces(model)[jnp.maximum(face, 0)]  # (m, 3)
    t = cloth_x[vid]
    q, w, _ = closest_point_triangle(x, t[:, 0], t[:, 1], t[:, 2])
    sgn = (1 - 2 * jax.lax.stop_gradient(z).astype(x.dtype))[:, None]
    fallback = _face_normals(t)  # only where the particle is exactly on the cloth
    nrm = sgn * safe_normalize(x - q, fallback=fallback)
    vel = sum_last(jnp.swapaxes(w[..., None] * cloth_v[vid], -1, -2))
    r = jnp.asarray(model.search_radius, x.dtype)
    vmask = valid[:, None]
    return ClothQuery(
        distance=jnp.where(valid, sgn[:, 0] * safe_norm(x - q), r),
        normal=jnp.where(vmask, nrm, 0.0), velocity=jnp.where(vmask, vel, 0.0),
        point=jnp.where(vmask, q, x), weights=jnp.where(vmask, w, 0.0),
        face=jnp.where(valid, face, -1).astype(jnp.int32), valid=valid)


def _rows(state, x, index):
    """(x, face, z, side) of the queried particles: all, or ``index`` (n = padding)."""
    if index is None:
        return x, state.face, state.z, state.side
    n = x.shape[0]
    ii = jnp.minimum(index, n - 1)
    return x[ii], jnp.where(index < n, state.face[ii], -1), state.z[ii], state.side[ii]


def query(model: TraceModel, state: TraceState, cloth_x, cloth_v, x, index=None) -> ClothQuery:
    """The cloth as a collider at the particles (n_particles rows, or len(index)).

    Args:
      state: the state of the last update, made with these x and cloth_x.
      cloth_x, cloth_v: (n_vertices, 3) positions [m] and velocities [m/s].
      x: (n_particles, 3) particle positions [m].
      index: optional (m,) int32 particles to query (n_particles: an invalid row).
    """
    xr, face, z, _ = _rows(state, x, index)
    return query_faces(model, cloth_x, cloth_v, xr, face, z)


def query_band(model: TraceModel, state: TraceState, cloth_x, cloth_v, x):
    """:func:`query` on the band particles only (``band_capacity`` rows).

    Returns:
      (ClothQuery with band_capacity rows, index (band_capacity,) int32 into the
      particles, n_particles on padding rows, which are invalid).
    """
    return query(model, state, cloth_x, cloth_v, x, state.band), state.band


def query_forecast(model: TraceModel, state: TraceState, cloth_x, cloth_v, x, x_new,
                   index=None) -> ClothQuery:
    """The cloth as a collider at moved positions x_new, before the move is traced.

    Each particle keeps its current face (no new search); its side at x_new is the
    side test of :func:`update_after_mpm` on that face, so a move that crosses the
    locally oriented surface gives ``distance < 0`` and the normal toward the legal
    side (the forecast contact model's "would penetrate" test).  Moves must be short
    next to the faces (one substep).

    Args:
      x, x_new: (n_particles, 3) positions of the last update and forecast ones [m].
      index: optional (m,) int32 particles to query (n_particles: an invalid row).
    """
    xr, face, z, side = _rows(state, x, index)
    xn = x_new if index is None else x_new[jnp.minimum(index, x.shape[0] - 1)]
    return _forecast(model, cloth_x, cloth_v, xr, xn, face, z, side)


def query_forecast_rows(model: TraceModel, state: TraceState, cloth_x, cloth_v, x_rows, x_new_rows,
                        index) -> ClothQuery:
    """:func:`query_forecast` for already gathered particles (a band buffer or a shard).

    Args:
      x_rows, x_new_rows: (m, 3) positions of the last update and forecast ones [m]
        of the particles ``index``.
      index: (m,) int32 global particle indices (n_particles or more: an invalid row).
    """
    face, z, side = _state_rows(model, state, index)
    return _forecast(model, cloth_x, cloth_v, x_rows, x_new_rows, face, z, side)


def _state_rows(model, state, index):
    """(face, z, side) of the particles ``index`` (m,) (n_particles or more: face -1)."""
    n = model.n_particles
    ii = jnp.minimum(index, n - 1)
    return jnp.where(index < n, state.face[ii], -1), state.z[ii], state.side[ii]


def _forecast(model, cloth_x, cloth_v, xr, xn, face, z, side):
    X = jax.lax.stop_gradient(cloth_x)
    p = jax.lax.stop_gradient(xn)
    tri = _face_vertices(model, X)
    t = tri[jnp.maximum(face, 0)]
    q, _, region = closest_point_triangle(p, t[:, 0], t[:, 1], t[:, 2])
    fn = _face_normals(tri)
    s_new = _side(model, tri, fn, _vertex_pseudonormals(model, tri, fn), face, p, q, region)
    reach = safe_norm(p - q) <= _reach(safe_norm(p - jax.lax.stop_gradient(xr)), X)
    flip = (face >= 0) & reach & (s_new != side)
    return query_faces(model, cloth_x, cloth_v, xn, face, z ^ flip.astype(jnp.int8))


def nearest_faces(model: TraceModel, state: TraceState, cloth_x, p):
    """Nearest face within ``search_radius`` of arbitrary points p (m, 3), untraced.

    Uses the face grid of the last update (built on ``cloth_x``); -1 where no face is
    within reach.  For query points that carry no penetration state (e.g. grid
    nodes); no gradient (discrete).
    """
    X = jax.lax.stop_gradient(cloth_x)
    face, _ = _nearest(model, state.bins, state.origin, _face_vertices(model, X),
                       jax.lax.stop_gradient(p))
    return face


def spread(model: TraceModel, face, weights, force):
    """Per-particle forces at the contact points -> per-vertex forces (n_vertices, 3).

    The transpose of the velocity interpolation: vertex k of the particle's face gets
    ``weights[k] * force``, so the forces sum to ``sum(force)`` and their torque about
    any point equals that of the forces applied at the contact points.

    Args:
      face: (m,) int32 faces (-1: no contact, contributes nothing).
      weights: (m, 3) barycentric weights (``ClothQuery.weights``).
      force: (m, 3) force on the cloth at each contact point [N] (or impulse [N s]).
    """
    face = jax.lax.stop_gradient(face)
    valid = (face >= 0)[:, None, None]
    vid = _faces(model)[jnp.maximum(face, 0)]  # (m, 3)
    contrib = jnp.where(valid, weights[..., None] * force[:, None, :], 0.0)
    return jnp.zeros((model.n_vertices, 3), force.dtype).at[vid.reshape(-1)].add(
        contrib.reshape(-1, 3))
