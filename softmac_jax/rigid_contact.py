"""Rigid–rigid penalty contact between two articulated systems (e.g. a hand holding a free bottle).

One *pair* couples the geoms ``a_geoms`` of system ``a`` (sampled by points) with one
geom ``b_geom`` of system ``b`` (queried through its signed distance).  Per step,
from the two systems' start-of-step :class:`~softmac_jax.articulated.LinkStates`:

1. **Samples.**  Each sampled geom carries ``N`` surface points fixed in its geom
   frame at build time (:func:`sample_surface`; boxes: a cell-centred grid on each
   face, spheres/ellipsoids: a Fibonacci sphere, capsules and cylinders: rings on
   the side plus hemispheres or sunflower discs on the caps) with area weights
   ``w_i`` summing to 1 over the geom (``w_i`` = the share of the geom's surface
   area the point stands for).  At run time they are posed by
   ``articulated.geom_poses``: ``x_i = p_g + R_g x_i^geom``.
2. **Distance.**  ``d_i, n_i = sdf.collider_sdf(shape_b, state_b, x_i)`` with
   ``state_b`` b's geom state (``articulated.geom_states``); ``n_i`` is b's
   outward normal, penetration ``δ_i = −d_i``.
3. **Normal force** on a at ``x_i``, along ``n_i``::

       f_n,i = k w_i ρ(δ_i) + c w_i ρ'(δ_i) max(−v_n,i, 0)

   with ``ρ`` the C¹ ramp of width ``w`` (``ramp_width``): ``ρ = 0`` for ``δ ≤ 0``,
   ``δ²/(2w)`` for ``0 < δ < w``, ``δ − w/2`` beyond; ``ρ' = clip(δ/w, 0, 1)``.
   ``v_rel = v_a(x_i) − v_b(x_i)`` is the relative velocity of the two material
   points at ``x_i`` (``articulated.point_velocity``, ``sdf.point_velocity``),
   ``v_n = v_rel · n_i`` (< 0: approaching): damping acts on approach only and only
   in contact.  So ``k`` [N/m] is the stiffness of the *whole* geom surface: a flat
   face of area ``A_f`` pressed uniformly into b (past the ramp) has stiffness
   ``k A_f / A`` (``A`` the geom's total area) and rests at ``δ = F/(k A_f/A) + w/2``
   under a load ``F``.  ``c`` [N·s/m] is spread the same way.
4. **Friction** (regularised Coulomb) on the tangential relative velocity
   ``v_t = v_rel − v_n n_i``::

       f_t,i = −μ f_n,i v_t / sqrt(|v_t|² + v_s²)

   (``v_s`` = ``slip_velocity``): viscous ``μ f_n / v_s`` below ``v_s``, Coulomb
   ``μ f_n`` above.  A body held by friction therefore *creeps*: held by a total
   normal force ``N`` against a load ``F < μN`` it slides steadily at
   ``v_s r / sqrt(1 − r²)``, ``r = F/(μN)``.
5. **Wrenches.**  ``F_i = f_n,i n_i + f_t,i`` acts on a's link at ``x_i`` and
   ``−F_i`` on b's link at the same point, so linear momentum and angular momentum
   about any point balance to round-off.  The per-geom sums (torque about each geom
   origin) go through ``articulated.geom_wrenches_to_f_ext``: the result is the
   articulated ``f_ext`` convention, (n_body, 6) world frame ``[force N, torque N·m
   about each link's COM]``; forces on geoms fixed in the world are dropped.

Stability.  The load is explicit in the articulated step (semi-implicit Euler).
With ``m`` the effective mass at the contact, ``1 / (1/m_body + |r × t|² / I)``
(r the lever from the body's COM, t the force direction; rotation makes it
smaller than the body's mass), the sum of the in-contact sample stiffnesses on
it must stay below ``m (2/dt)²`` and the friction's viscous slope
``μ N / v_s`` (N the total normal force) below ``2 m / dt``; past either the
contact oscillates with growing amplitude (bounded by the ramp and the friction
saturation, but not physical).  With the second bound the creep speed of a
friction hold cannot go below about ``g dt / 2``.  Measured figures are in
docs/rigid_contact.md.

The contact is one-sided: only a's samples are tested against b's surface (an
edge of b pressing into the middle of a's face between samples is not seen), and a
sample pushed through a thin b comes out on the other side's normal.  Give the
smaller or more detailed geoms (fingers, pads) as ``a``.

Scenes: ``scene.build(..., body_pairs=(BodyPair(...), ...))`` (see ``scene``).
"""

from __future__ import annotations

import dataclasses
from typing import Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from softmac_jax import articulated, sdf
from softmac_jax.types import pytree_dataclass, static_field

#: Geom types whose surface can be sampled (the ``a`` side of a pair).
SAMPLED_GEOM_TYPES = ("box", "sphere", "capsule", "cylinder", "ellipsoid")
#: Default width w of the normal force's C¹ ramp [m].
DEFAULT_RAMP_WIDTH = 1e-4


# ---------------------------------------------------------------------------
# Host-side spec
# ---------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class BodyPair:
    """Host-side spec of one rigid–rigid contact pair.

    Attributes:
      a:               scene index of the system whose geoms are sampled by points.
      a_geoms:         geom indices (in system a) that are sampled; types in
                       :data:`SAMPLED_GEOM_TYPES`.
      b:               scene index of the system whose geom's SDF is queried (≠ a).
      b_geom:          geom index in system b (any sdf shape).
      stiffness:       k [N/m] of each sampled geom's whole surface, spread over
                       its samples by area (a face of area A_f of a geom of area A
                       pressed flat has stiffness k A_f / A); ≥ 0.
      damping:         c [N·s/m] on the approach velocity, spread the same way; ≥ 0.
      friction:        Coulomb μ [-]; ≥ 0.
      slip_velocity:   v_s [m/s] of the regularised friction; > 0.
      points_per_geom: samples per geom (≥ 1; a box gets at least one per face,
                       so ≥ 6; the exact count is ``PairModel.n_samples``).
      ramp_width:      w [m] of the normal force's C¹ ramp; > 0.
    """

    a: int
    a_geoms: tuple
    b: int
    b_geom: int
    stiffness: float = 1e4
    damping: float = 0.0
    friction: float = 0.5
    slip_velocity: float = 1e-2
    points_per_geom: int = 64
    ramp_width: float = DEFAULT_RAMP_WIDTH


@pytree_dataclass
class PairParams:
    """Differentiable parameters of one pair.

    Attributes:
      stiffness:  () k [N/m].
      damping:    () c [N·s/m].
      friction:   () μ [-].
    """

    stiffness: jax.Array
    damping: jax.Array
    friction: jax.Array


@pytree_dataclass
class PairModel:
    """One pair, built by :func:`build_pair` (what a scene keeps).

    Attributes:
      a, b:           static, scene indices of the sampled and the queried system.
      a_geoms:        static, sampled geom indices in system a.
      b_geom:         static, queried geom index in system b.
      sample_geom:    static, (n_samples,) geom index (in system a) of each sample.
      sample_points:  (n_samples, 3) sample positions in their geom's frame [m].
      sample_weights: (n_samples,) area weights, summing to 1 over each geom.
      stiffness:      () k [N/m].
      damping:        () c [N·s/m].
      friction:       () μ [-].
      slip_velocity:  () v_s [m/s].
      ramp_width:     () w [m].
    """

    a: int = static_field()
    b: int = static_field()
    a_geoms: tuple = static_field()
    b_geom: int = static_field()
    sample_geom: tuple = static_field()
    sample_points: jax.Array = None  # type: ignore[assignment]
    sample_weights: jax.Array = None  # type: ignore[assignment]
    stiffness: jax.Array = None  # type: ignore[assignment]
    damping: jax.Array = None  # type: ignore[assignment]
    friction: jax.Array = None  # type: ignore[assignment]
    slip_velocity: jax.Array = None  # type: ignore[assignment]
    ramp_width: jax.Array = None  # type: ignore[assignment]

    @property
    def n_samples(self) -> int:
        return len(self.sample_geom)


# ---------------------------------------------------------------------------
# Surface samples (host, numpy)
# ---------------------------------------------------------------------------


def _fibonacci_sphere(n: int) -> np.ndarray:
    """(n, 3) nearly uniform unit vectors (equal-area spiral)."""
    i = np.arange(n) + 0.5
    y = 1.0 - 2.0 * i / n
    r = np.sqrt(np.maximum(0.0, 1.0 - y * y))
    phi = np.pi * (3.0 - np.sqrt(5.0)) * i
    return np.stack([r * np.cos(phi), y, r * np.sin(phi)], -1)


def _sunflower_disc(n: int) -> np.ndarray:
    """(n, 2) nearly uniform points on the unit disc (equal-area)."""
    i = np.arange(n) + 0.5
    r = np.sqrt(i / n)
    phi = np.pi * (3.0 - np.sqrt(5.0)) * i
    return np.stack([r * np.cos(phi), r * np.sin(phi)], -1)


def _grid_counts(n: float, a: float, b: float) -> tuple[int, int]:
    """(n_a, n_b) with n_a n_b ≈ n cells of near-square shape on an a × b rectangle."""
    na = max(1, int(round(np.sqrt(max(n, 1.0) * a / b))))
    nb = max(1, int(round(max(n, 1.0) / na)))
    return na, nb


def _ring_grid(n: float, radius: float, half_height: float) -> np.ndarray:
    """(m, 3) cell-centred points on the side of a y-axis cylinder."""
    nt, ny = _grid_counts(n, 2 * np.pi * radius, 2 * half_height)
    t = 2 * np.pi * (np.arange(nt) + 0.5) / nt
    y = -half_height + 2 * half_height * (np.arange(ny) + 0.5) / ny
    tt, yy = np.meshgrid(t, y, indexing="ij")
    return np.stack([radius * np.cos(tt), yy, radius * np.sin(tt)], -1).reshape(-1, 3)


def _box_samples(h: np.ndarray, n: int):
    area = [4 * h[1] * h[2], 4 * h[0] * h[2], 4 * h[0] * h[1]]
    total = 2 * sum(area)
    pts, wts = [], []
    for ax in range(3):
        u, v = [k for k in range(3) if k != ax]
        nu, nv = _grid_counts(n * area[ax] / total, h[u], h[v])
        gu = -h[u] + 2 * h[u] * (np.arange(nu) + 0.5) / nu
        gv = -h[v] + 2 * h[v] * (np.arange(nv) + 0.5) / nv
        uu, vv = np.meshgrid(gu, gv, indexing="ij")
        for sign in (1.0, -1.0):
            p = np.zeros((nu * nv, 3))
            p[:, ax], p[:, u], p[:, v] = sign * h[ax], uu.ravel(), vv.ravel()
            pts.append(p)
            wts.append(np.full(nu * nv, area[ax] / (nu * nv) / total))
    return np.concatenate(pts), np.concatenate(wts)


def _capsule_samples(r: float, hl: float, n: int):
    side, caps = 4 * np.pi * r * hl, 4 * np.pi * r * r
    total = side + caps
    ring = _ring_grid(n * side / total, r, hl)
    m = max(2, n - len(ring))
    sph = r * _fibonacci_sphere(m)
    sph[:, 1] += np.where(sph[:, 1] >= 0, hl, -hl)
    pts = np.concatenate([ring, sph])
    wts = np.concatenate([np.full(len(ring), side / len(ring)), np.full(m, caps / m)]) / total
    return pts, wts


def _cylinder_samples(r: float, hh: float, n: int):
    side, cap = 4 * np.pi * r * hh, np.pi * r * r
    total = side + 2 * cap
    ring = _ring_grid(n * side / total, r, hh)
    m = max(1, int(round((n - len(ring)) / 2)))
    disc = r * _sunflower_disc(m)
    caps = [np.stack([disc[:, 0], np.full(m, s * hh), disc[:, 1]], -1) for s in (1.0, -1.0)]
    pts = np.concatenate([ring] + caps)
    wts = np.concatenate([np.full(len(ring), side / len(ring)), np.full(2 * m, cap / m)]) / total
    return pts, wts


def _ellipsoid_samples(radii: np.ndarray, n: int):
    u = _fibonacci_sphere(max(n, 1))
    # area element of x = r ⊙ u relative to the unit sphere's: r_x r_y r_z |u / r|
    w = np.prod(radii) * np.linalg.norm(u / radii, axis=-1)
    return u * radii, w / w.sum()


def _rotate(q, x):
    w, v = q[0], np.asarray(q[1:])
    t = 2.0 * np.cross(v, x)
    return x + w * t + np.cross(v, t)


def sample_surface(model: articulated.ArticulatedModel, geom: int, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Host-side surface samples of one geom, in its geom frame (MuJoCo's).

    Args:
      model: the articulated model.
      geom: geom index, of a type in :data:`SAMPLED_GEOM_TYPES`.
      n: the number of samples asked for (boxes: at least one per face).

    Returns:
      points (m, 3) [m] in the geom frame (for capsules and cylinders the axis is
      the geom's z) and weights (m,) (the surface-area share of each point, sum 1).

    Raises:
      ValueError: a geom type that cannot be sampled.
    """
    t = model.geom_type[geom]
    s = model.geom_shape[geom]
    if t == "box":
        pts, wts = _box_samples(np.asarray(s.half_extents, float), n)
    elif t == "sphere":
        pts, wts = float(s.radius) * _fibonacci_sphere(n), np.full(n, 1.0 / n)
    elif t == "ellipsoid":
        pts, wts = _ellipsoid_samples(np.asarray(s.radii, float), n)
    elif t == "capsule":
        pts, wts = _capsule_samples(float(s.radius), float(s.half_length), n)
    elif t == "cylinder":
        pts, wts = _cylinder_samples(float(s.radius), float(s.half_height), n)
    else:
        raise ValueError(f"geom {geom} {model.geom_names[geom]!r} is a {t!r}: only {SAMPLED_GEOM_TYPES} "
                         f"geoms can be sampled (give it as the queried geom b_geom instead)")
    if t in articulated.Z_AXIS_GEOM_TYPES:  # sdf shape frame (axis +y) -> geom frame (axis +z)
        pts = np.stack([_rotate(articulated.SHAPE_FRAME_QUAT, p) for p in pts])
    return pts, wts


# ---------------------------------------------------------------------------
# Building a pair (host)
# ---------------------------------------------------------------------------


def _is_int(v) -> bool:
    return isinstance(v, (int, np.integer)) and not isinstance(v, bool)


def _number(name: str, v, positive: bool) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) or not np.isfinite(v):
        raise ValueError(f"{name}: must be a finite number, got {v!r}")
    if positive and not v > 0:
        raise ValueError(f"{name}: must be > 0, got {v!r}")
    if not positive and v < 0:
        raise ValueError(f"{name}: must be >= 0, got {v!r}")
    return float(v)


def build_pair(spec: BodyPair, bodies: Sequence[articulated.ArticulatedModel], name: str = "body_pair") -> PairModel:
    """Validate one :class:`BodyPair` against the scene's systems and sample its geoms.

    Args:
      spec: the pair.
      bodies: the scene's articulated models (``spec.a`` / ``spec.b`` index them).
      name: how errors name the pair (e.g. ``"body_pairs[0]"``).

    Returns:
      the :class:`PairModel` (arrays in system a's dtype).

    Raises:
      ValueError naming the field: not a BodyPair; a or b not a system index or
      a == b; a geom index out of range, repeated, or of a type that cannot be
      sampled; negative stiffness, damping or friction; slip_velocity or
      ramp_width ≤ 0; points_per_geom < 1; different dtypes of a and b.
    """
    if not isinstance(spec, BodyPair):
        raise ValueError(f"{name}: expected a rigid_contact.BodyPair, got {type(spec).__name__}")
    n = len(bodies)
    for f in ("a", "b"):
        v = getattr(spec, f)
        if not _is_int(v) or not 0 <= v < n:
            raise ValueError(f"{name}.{f}: must be the index of an articulated system (0..{n - 1}), got {v!r}")
    if spec.a == spec.b:
        raise ValueError(f"{name}.b: must differ from a (= {spec.a}); a system does not contact itself here")
    ma, mb = bodies[spec.a], bodies[spec.b]
    if ma.dtype != mb.dtype:
        raise ValueError(f"{name}.b: system {spec.b}'s dtype {mb.dtype} differs from system {spec.a}'s {ma.dtype}")
    geoms = tuple(spec.a_geoms) if isinstance(spec.a_geoms, (tuple, list)) else (spec.a_geoms,)
    if not geoms:
        raise ValueError(f"{name}.a_geoms: give at least one geom of system {spec.a}")
    for g in geoms:
        if not _is_int(g) or not 0 <= g < ma.n_geom:
            raise ValueError(f"{name}.a_geoms: {g!r} is not a geom index of system {spec.a} (0..{ma.n_geom - 1})")
    if len(set(geoms)) != len(geoms):
        raise ValueError(f"{name}.a_geoms: repeated geom indices {geoms}")
    if not _is_int(spec.b_geom) or not 0 <= spec.b_geom < mb.n_geom:
        raise ValueError(f"{name}.b_geom: {spec.b_geom!r} is not a geom index of system {spec.b} "
                         f"(0..{mb.n_geom - 1})")
    vals = {f: _number(f"{name}.{f}", getattr(spec, f), positive=False) for f in ("stiffness", "damping", "friction")}
    for f in ("slip_velocity", "ramp_width"):
        vals[f] = _number(f"{name}.{f}", getattr(spec, f), positive=True)
    if not _is_int(spec.points_per_geom) or spec.points_per_geom < 1:
        raise ValueError(f"{name}.points_per_geom: must be an integer >= 1, got {spec.points_per_geom!r}")
    pts, wts, owner = [], [], []
    for g in geoms:
        try:
            p, w = sample_surface(ma, g, int(spec.points_per_geom))
        except ValueError as e:
            raise ValueError(f"{name}.a_geoms: {e}") from None
        pts.append(p)
        wts.append(w)
        owner += [g] * len(p)
    dtype = ma.dtype
    return PairModel(a=int(spec.a), b=int(spec.b), a_geoms=tuple(int(g) for g in geoms), b_geom=int(spec.b_geom),
                     sample_geom=tuple(owner), sample_points=jnp.asarray(np.concatenate(pts), dtype),
                     sample_weights=jnp.asarray(np.concatenate(wts), dtype),
                     **{f: jnp.asarray(v, dtype) for f, v in vals.items()})


# ---------------------------------------------------------------------------
# Forces (traced)
# ---------------------------------------------------------------------------


def _ramp(x, w):
    """C¹ one-sided penalty ρ and its slope ρ': 0 (x ≤ 0), x²/2w (0 < x < w), x − w/2 (x ≥ w)."""
    xc = jnp.clip(x, 0.0, w)
    return jnp.where(x >= w, x - 0.5 * w, 0.5 * xc * xc / w), xc / w


def _links(model, x) -> articulated.LinkStates:
    if isinstance(x, articulated.LinkStates):
        return x
    if isinstance(x, articulated.ArticulatedState):
        return articulated.link_states(model, x)
    raise TypeError(f"expected an ArticulatedState or LinkStates, got {type(x).__name__}")


def sample_forces(pair: PairModel, model_a: articulated.ArticulatedModel, links_a,
                  model_b: articulated.ArticulatedModel, links_b) -> dict:
    """Per-sample contact of one pair (module docstring, steps 1–4).

    Args:
      pair: the :class:`PairModel`.
      model_a, links_a: system a and its LinkStates (or ArticulatedState).
      model_b, links_b: system b and its LinkStates (or ArticulatedState).

    Returns:
      dict of ``x`` (n_samples, 3) world sample positions [m], ``penetration``
      (n_samples,) δ = −d [m], ``normal`` (n_samples, 3) b's outward normal,
      ``normal_force`` (n_samples,) f_n ≥ 0 [N], ``force`` (n_samples, 3) the
      force on a at each sample [N] (b gets its opposite), world frame;
      and what the stability bounds (module docstring) need: ``stiffness``
      (n_samples,) the local normal stiffness k w ρ'(δ) [N/m] and
      ``friction_slope`` (n_samples,) ∂|f_t|/∂|v_t| = μ f_n v_s² / (|v_t|² + v_s²)^{3/2}
      [N·s/m] (their sums over the samples on one body are its K and C).
    """
    la, lb = _links(model_a, links_a), _links(model_b, links_b)
    gi = np.asarray(pair.sample_geom, int)
    pos, rot = articulated.geom_poses(model_a, la)
    p_loc = pair.sample_points.astype(pos.dtype)
    x = pos[gi] + jnp.einsum("nij,nj->ni", rot[gi], p_loc)
    owner = np.asarray(model_a.geom_body, int)[gi]
    va = articulated.point_velocity(la, np.maximum(owner, 0), x)
    va = jnp.where((owner >= 0)[:, None], va, 0.0)
    cb = articulated.geom_states(model_b, lb)[pair.b_geom]
    d, n = sdf.collider_sdf(model_b.geom_shape[pair.b_geom], cb, x)
    vb = sdf.point_velocity(cb, x)
    dtype = x.dtype
    w = pair.sample_weights.astype(dtype)
    rho, slope = _ramp(-d, pair.ramp_width.astype(dtype))
    vrel = va - vb
    vn = jnp.sum(vrel * n, -1)
    vt = vrel - vn[:, None] * n
    fn = pair.stiffness * w * rho + pair.damping * w * slope * jnp.maximum(-vn, 0.0)
    vs = pair.slip_velocity.astype(dtype)
    root = jnp.sqrt(jnp.sum(vt * vt, -1) + vs * vs)
    ft = -(pair.friction * fn / root)[:, None] * vt
    return dict(x=x, penetration=-d, normal=n, normal_force=fn, force=fn[:, None] * n + ft,
                stiffness=pair.stiffness * w * slope, friction_slope=pair.friction * fn * vs * vs / root ** 3)


def pair_wrenches(pair: PairModel, model_a: articulated.ArticulatedModel, links_a,
                  model_b: articulated.ArticulatedModel, links_b) -> tuple[jax.Array, jax.Array]:
    """The penalty wrenches of one pair on its two systems.

    Args:
      pair: the :class:`PairModel`.
      model_a, links_a: system a and its start-of-step LinkStates (or ArticulatedState).
      model_b, links_b: system b and its start-of-step LinkStates (or ArticulatedState).

    Returns:
      (f_a (model_a.n_body, 6), f_b (model_b.n_body, 6)): world frame, ``[force N,
      torque N·m about each link's COM]`` (the ``f_ext`` of ``articulated.step``),
      equal and opposite: total force zero and total torque about any point zero
      (geoms fixed in the world take no load).
    """
    la, lb = _links(model_a, links_a), _links(model_b, links_b)
    out = sample_forces(pair, model_a, la, model_b, lb)
    x, f = out["x"], out["force"]
    gi = np.asarray(pair.sample_geom, int)
    pos, _ = articulated.geom_poses(model_a, la)
    torque = jnp.cross(x - pos[gi], f)
    sel = np.zeros((model_a.n_geom, len(gi)))
    sel[gi, np.arange(len(gi))] = 1.0
    reac_a = jnp.asarray(sel, f.dtype) @ jnp.concatenate([f, torque], -1)
    pb = articulated.geom_states(model_b, lb)[pair.b_geom].position
    total = -jnp.concatenate([jnp.sum(f, 0), jnp.sum(jnp.cross(x - pb, f), 0)])
    reac_b = jnp.zeros((model_b.n_geom, 6), f.dtype).at[pair.b_geom].set(total)
    return (articulated.geom_wrenches_to_f_ext(model_a, la, reac_a),
            articulated.geom_wrenches_to_f_ext(model_b, lb, reac_b))


def scene_wrenches(pairs: Sequence[PairModel], bodies: Sequence[articulated.ArticulatedModel],
                   links: Sequence[articulated.LinkStates]) -> tuple:
    """Sum of every pair's wrenches per system: a tuple, per system, of an
    (n_body, 6) f_ext or None (in no pair)."""
    out: list[Optional[jax.Array]] = [None] * len(bodies)
    for p in pairs:
        fa, fb = pair_wrenches(p, bodies[p.a], links[p.a], bodies[p.b], links[p.b])
        for i, fi in ((p.a, fa), (p.b, fb)):
            out[i] = fi if out[i] is None else out[i] + fi
    return tuple(out)


# ---------------------------------------------------------------------------
# Parameters
# ---------------------------------------------------------------------------


def get_params(pair: PairModel) -> PairParams:
    """The differentiable parameters of one pair."""
    return PairParams(stiffness=pair.stiffness, damping=pair.damping, friction=pair.friction)


def apply_params(pair: PairModel, params: PairParams, name: str = "params") -> PairModel:
    """``pair`` with the values of ``params``.

    Raises:
      ValueError: a field that is not a scalar (named).
    """
    vals = {}
    for f in ("stiffness", "damping", "friction"):
        v = jnp.asarray(getattr(params, f))
        if v.shape != ():
            raise ValueError(f"{name}.{f}: expected shape (), got {v.shape}")
        vals[f] = v.astype(getattr(pair, f).dtype)
    return pair.replace(**vals)


__all__ = ["SAMPLED_GEOM_TYPES", "DEFAULT_RAMP_WIDTH", "BodyPair", "PairParams", "PairModel", "sample_surface",
           "build_pair", "sample_forces", "pair_wrenches", "scene_wrenches", "get_params", "apply_params"]
