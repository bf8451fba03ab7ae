"""Signed distance functions of rigid colliders, analytic and mesh-based, in 2D and 3D.

Every collider is a *shape* (static kind = its Python class, dynamic size parameters as
pytree leaves) placed in the world by a :class:`ColliderState` (position, orientation,
linear and angular velocity).  The contact models call one function::

    d, n = collider_sdf(shape_or_collider, state, x)   # x (n, dim) world points [m]

which maps ``x`` into the body frame, ``x_l = Rᵀ (x − p)``, evaluates the shape's signed
distance ``d`` (negative inside the solid) and outward unit normal ``n_l`` there, and
returns ``n = R n_l`` in the world frame.  For the analytic shapes ``n`` is the exact
gradient of ``d`` wherever ``d`` is differentiable (everywhere off the medial axis and
off the surface; the ellipsoid, below, is the one approximate shape); everything is
differentiable in the query point, the pose and the size parameters, with NaN-free
gradients at the degenerate points (centre of a sphere, the axis of a cylinder, box
edges), via the double-``where`` helpers of :mod:`softmac_jax.math`.

Conventions
-----------
* Body frame: +y is "up".  Half-spaces have the plane ``y = 0`` through the body origin
  and the outward normal +y; capsules, cylinders, cups and lathes have their axis along y.
* 3D orientation is a unit quaternion ``(w, x, y, z)`` (renormalised wherever it is
  used); 2D orientation is an angle ``(1,)`` [rad], counter-clockwise.
* Linear and angular velocity are world-frame: ``(3,)`` in 3D, ``(1,)`` (the z
  component) in 2D.  ``velocity`` is the velocity of the body origin ``position`` (the
  collider's reference point, about which contact reports its torque), and
  ``point_velocity`` is ``v + ω × (x − p)``; in 2D ``ω × r = ω (−r_y, r_x)``.
* Output dtype follows the query points ``x``: parameters and pose are cast to
  ``x.dtype``.

Analytic shapes
---------------
Box: ``q = |x| − h``, ``d = |max(q, 0)| + min(max_i q_i, 0)`` (the standard exact box
distance).  Sphere/circle ``|x| − r``; capsule ``|x − clamp(x_y, ±l) e_y| − r``.

Ellipsoid (ellipse in 2D) of radii ``r``: the exact distance has no closed form, so
:class:`Ellipsoid` uses the closed-form first-order estimate ``d = k0 (k0 − 1) / k1``
with ``k0 = |x / r|`` and ``k1 = |x / r²|`` (one Newton step of the level-set function
``k0 − 1``; Quílez).  Its zero set and sign are exact (``d < 0`` exactly inside, ``d = 0``
exactly on the surface).  With ``r_min``/``r_max`` the smallest/largest radius and
``d*`` the exact signed distance: everywhere ``r_min/r_max ≤ d/d* ≤ r_max/r_min``;
near the surface ``|d − d*| ≤ d*² r_max / (2 r_min²)`` to second order in ``d*`` (and
checked numerically for ``|d*| ≤ r_min / 10``); exact for a sphere.
Its normal is ``normalize(x / r²)``, the exact outward normal on the surface (the
normalised gradient of the level-set function, not ``∇d`` off the surface).

Shapes of revolution (cylinder, open cup, lathe) evaluate an exact 2D polygon distance in
the meridian half-plane ``(ρ, y)``, ``ρ = |(x, z)|`` (in 2D ``ρ = |x|``, which makes the
same profile a mirror-symmetric 2D shape): the nearest point of a solid of revolution lies
in the query's meridian half-plane, so the 2D distance *is* the 3D distance.  Profile edges
lying on the axis (``ρ = 0``) are not surfaces and are skipped for the distance (kept for
the even–odd inside test).  The 2D ring (annulus) is
``d = | |x| − (r_in + t/2) | − t/2``.

Mesh SDFs (3D)
--------------
The signed distance of a triangle mesh is sampled once on the host on a regular
body-frame grid covering the bounding box plus a margin (default spacing
``dx = min(0.01, L/80)``, ``L`` the largest bounding-box extent, margin
``max(3 dx, 0.01)``).  The sign (inside negative) is the side of the closest triangle's
plane where the closest point lies strictly inside a triangle, and the generalised
winding number (Jacobson et al., SIGGRAPH 2013) where it lies on an edge or a vertex.
Normals are, by default, the exact distance gradient ``±(x − c)/|x − c|`` (``c`` the
closest surface point), falling back to the closest face's normal on the surface; the
closest face's normal everywhere is available as ``normals="face"``.  The gradient choice
agrees with ``d`` (moving along ``n`` changes ``d`` at rate 1) and is continuous around
convex edges and rims, where the closest face's normal jumps between faces.  The lookup
interpolates ``d`` and ``n`` trilinearly and renormalises ``n``.  Outside the sampled box
there is **no contact**: ``d = NO_CONTACT_DISTANCE`` (1e10 m) and ``n = R e_y`` with zero
gradients.  Because the box extends at least ``margin ≥ 0.01 m`` beyond the mesh, any
contact threshold ``d̂ < 0.01 m`` (default 5e-3 m) never sees the jump at the box
boundary.  Grids are cached as ``.npz`` (plain arrays, loaded with ``allow_pickle=False``)
named by the sha256 of the format version, vertices, faces, spacing, margin and normal
mode, under ``$SOFTMAC_JAX_SDF_CACHE`` or ``~/.cache/softmac_jax/sdf``.

References: C. Ericson, *Real-Time Collision Detection* (2005) §5.1 (closest points);
I. Quílez, "2D/3D distance functions" (box, capsule, polygon SDFs); A. Jacobson,
L. Kavan, O. Sorkine-Hornung, "Robust inside-outside segmentation using generalized
winding numbers", SIGGRAPH 2013; M. Liu et al., SoftMAC, IROS 2024.
"""

from __future__ import annotations

import hashlib
import os
import pathlib
import tempfile
import warnings
from typing import Any, Union

import jax
import jax.numpy as jnp
import numpy as np

from softmac_jax.math import safe_div, safe_norm, safe_normalize
from softmac_jax.types import pytree_dataclass, static_field

#: Signed distance reported outside a mesh SDF's sampled box [m]: "no contact".
NO_CONTACT_DISTANCE = 1e10
#: Default contact threshold d̂ [m] (SoftMAC's value).
DEFAULT_D_HAT = 5e-3
#: Default softness β [1/m] of the blend s = min(exp(−β d), 1) (SoftMAC's value).
DEFAULT_SOFTNESS = 666.0
#: Version tag hashed into mesh-SDF cache keys; bump when the grid algorithm changes.
_CACHE_VERSION = "softmac_jax.sdf.v2"

# -----------------------------------------------------------------------------------
# Collider state and rigid-body kinematics
# -----------------------------------------------------------------------------------


@pytree_dataclass
class ColliderState:
    """Pose and velocity of one rigid collider (all dynamic).

    Attributes:
      position:          (dim,)  body origin in the world frame [m]
      orientation:       (4,)    3D: unit quaternion (w, x, y, z) body → world;
                         (1,)    2D: rotation angle [rad], counter-clockwise
      velocity:          (dim,)  linear velocity of the body origin [m/s]
      angular_velocity:  (3,)    3D: world-frame angular velocity [rad/s];
                         (1,)    2D: angular velocity about z [rad/s]
    """

    position: jax.Array
    orientation: jax.Array
    velocity: jax.Array
    angular_velocity: jax.Array

    @property
    def dim(self) -> int:
        return self.position.shape[-1]

    @staticmethod
    def create(position, orientation=None, velocity=None, angular_velocity=None):
        """A collider state; omitted fields are the identity pose / zero velocity.

        Args:
          position:          (dim,) [m], dim ∈ {2, 3}
          orientation:       (4,) quaternion (w, x, y, z) in 3D, (1,) angle [rad] in 2D
          velocity:          (dim,) [m/s]
          angular_velocity:  (3,) in 3D, (1,) in 2D [rad/s]
        """
        position = jnp.asarray(position)
        if position.ndim != 1 or position.shape[0] not in (2, 3):
            raise ValueError(
                f"position must have shape (2,) or (3,), got {position.shape}"
            )
        dim = position.shape[0]
        if not isinstance(position, jax.core.Tracer) and not np.isfinite(np.asarray(position)).all():
            raise ValueError(f"position: contains NaN or inf ({np.asarray(position)})")
        nrot, nang = (4, 3) if dim == 3 else (1, 1)
        if not jnp.issubdtype(position.dtype, jnp.floating):
            position = position * 1.0  # integers → JAX's default float
        dtype = position.dtype
        if orientation is None:
            orientation = jnp.zeros(nrot, dtype).at[0].set(1.0 if dim == 3 else 0.0)
        if velocity is None:
            velocity = jnp.zeros(dim, dtype)
        if angular_velocity is None:
            angular_velocity = jnp.zeros(nang, dtype)
        orientation = jnp.asarray(orientation, dtype).reshape(-1)
        velocity = jnp.asarray(velocity, dtype)
        angular_velocity = jnp.asarray(angular_velocity, dtype).reshape(-1)
        for name, arr, n in (
            ("orientation", orientation, nrot),
            ("velocity", velocity, dim),
            ("angular_velocity", angular_velocity, nang),
        ):
            if arr.shape != (n,):
                raise ValueError(
                    f"{name} must have shape ({n},) in {dim}D, got {arr.shape}"
                )
        return ColliderState(position, orientation, velocity, angular_velocity)


def quat_normalize(q: jax.Array) -> jax.Array:
    """(…, 4) quaternion scaled to unit length; the identity where q = 0."""
    ident = jnp.zeros_like(q).at[..., 0].set(1.0)
    return safe_normalize(q, fallback=ident)


def quat_mul(a: jax.Array, b: jax.Array) -> jax.Array:
    """Hamilton product a ⊗ b of (…, 4) quaternions (w, x, y, z)."""
    aw, av = a[..., :1], a[..., 1:]
    bw, bv = b[..., :1], b[..., 1:]
    w = aw * bw - jnp.sum(av * bv, axis=-1, keepdims=True)
    v = aw * bv + bw * av + jnp.cross(av, bv)
    return jnp.concatenate([w, v], axis=-1)


def quat_exp(phi: jax.Array) -> jax.Array:
    """Unit quaternion of the rotation vector phi (…, 3) [rad]; smooth at phi = 0."""
    th2 = jnp.sum(phi * phi, axis=-1, keepdims=True)
    small = th2 < 1e-8
    th = jnp.sqrt(jnp.where(small, 1.0, th2))
    # sin(θ/2)/θ and cos(θ/2), Taylor-expanded near θ = 0 (double where).
    s = jnp.where(small, 0.5 - th2 / 48.0, jnp.sin(0.5 * th) / th)
    c = jnp.where(small, 1.0 - th2 / 8.0, jnp.cos(0.5 * th))
    return jnp.concatenate([c, s * phi], axis=-1)


def quat_to_matrix(q: jax.Array) -> jax.Array:
    """(…, 3, 3) rotation matrix of a (…, 4) quaternion (w, x, y, z), renormalised."""
    w, x, y, z = jnp.moveaxis(quat_normalize(q), -1, 0)
    rows = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]
    return jnp.stack([jnp.stack(r, axis=-1) for r in rows], axis=-2)


def angle_to_matrix(theta: jax.Array) -> jax.Array:
    """(2, 2) rotation matrix of a (1,) angle [rad]."""
    c, s = jnp.cos(theta[0]), jnp.sin(theta[0])
    return jnp.stack([jnp.stack([c, -s]), jnp.stack([s, c])])


def rotation_matrix(state: ColliderState) -> jax.Array:
    """(dim, dim) body → world rotation of ``state``."""
    if state.dim == 3:
        return quat_to_matrix(state.orientation)
    return angle_to_matrix(state.orientation)


def _pose(state: ColliderState, dtype) -> tuple[jax.Array, jax.Array]:
    return state.position.astype(dtype), rotation_matrix(state).astype(dtype)


def to_local(state: ColliderState, x: jax.Array) -> jax.Array:
    """World points (…, dim) [m] → body-frame points Rᵀ (x − p) (…, dim) [m]."""
    p, r = _pose(state, x.dtype)
    return _vecmat(x - p, r)


def to_world(state: ColliderState, x_local: jax.Array) -> jax.Array:
    """Body-frame points (…, dim) [m] → world points p + R x_l (…, dim) [m]."""
    p, r = _pose(state, x_local.dtype)
    return _vecmat(x_local, r.T) + p


def to_world_dir(state: ColliderState, n: jax.Array) -> jax.Array:
    """Body-frame directions (…, dim) → world directions R n (…, dim)."""
    return _vecmat(n, rotation_matrix(state).astype(n.dtype).T)


def _vecmat(x: jax.Array, m: jax.Array) -> jax.Array:
    """x @ m for points x (..., d) and a small (d, d) matrix, as explicit
    broadcast sums: a tiny dot_general is a slow library call on XLA:CPU
    (about 40 % of a 2D ring SDF evaluation here), elementwise code fuses."""
    d = m.shape[0]
    out = x[..., 0:1] * m[0]
    for k in range(1, d):
        out = out + x[..., k : k + 1] * m[k]
    return out


def point_velocity(state: ColliderState, x: jax.Array) -> jax.Array:
    """Velocity (…, dim) [m/s] of the body-fixed point at world x (…, dim) [m].

    v + ω × (x − p); in 2D ω × r = ω (−r_y, r_x).
    """
    dtype = x.dtype
    r = x - state.position.astype(dtype)
    v = state.velocity.astype(dtype)
    w = state.angular_velocity.astype(dtype)
    if state.dim == 3:
        return v + jnp.cross(jnp.broadcast_to(w, r.shape), r)
    return v + w[0] * jnp.stack([-r[..., 1], r[..., 0]], axis=-1)


def advance(state: ColliderState, dt) -> ColliderState:
    """Kinematic pose update over dt [s] at constant (v, ω).

    p ← p + v dt; 3D: q ← exp(ω dt) ⊗ q (world-frame ω, left multiplication,
    renormalised); 2D: θ ← θ + ω dt.  Velocities are unchanged.
    """
    p = state.position + state.velocity * dt
    if state.dim == 3:
        dq = quat_exp(state.angular_velocity * dt)
        q = quat_normalize(quat_mul(dq, state.orientation))
    else:
        q = state.orientation + state.angular_velocity * dt
    return state.replace(position=p, orientation=q)


# -----------------------------------------------------------------------------------
# Shapes
# -----------------------------------------------------------------------------------


def _unit(dim: int, axis: int, like: jax.Array) -> jax.Array:
    """Unit vector e_axis broadcast to like's leading shape (…, dim)."""
    e = jnp.eye(dim, dtype=like.dtype)[axis]
    return jnp.broadcast_to(e, like.shape[:-1] + (dim,))


def _check_dim(dim: int, allowed=(2, 3), field: str = "dim") -> int:
    if dim not in allowed:
        raise ValueError(f"{field} must be one of {allowed}, got {dim}")
    return int(dim)


def _scalar(value, field: str, positive: bool = True) -> jax.Array:
    """A dynamic scalar size parameter; validated when concrete."""
    arr = jnp.asarray(value)
    if arr.shape != ():
        raise ValueError(f"{field} must be a scalar, got shape {arr.shape}")
    if positive and not isinstance(arr, jax.core.Tracer) and not float(arr) > 0:
        raise ValueError(f"{field} must be > 0, got {float(arr)}")
    return arr if jnp.issubdtype(arr.dtype, jnp.floating) else arr * 1.0


def _box_sdf(h: jax.Array, x: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Exact box distance and outward normal; h (dim,) half extents, x (…, dim)."""
    sgn = jnp.where(x >= 0, 1.0, -1.0).astype(x.dtype)
    q = jnp.abs(x) - h
    qpos = jnp.maximum(q, 0.0)
    outside = jnp.any(q > 0, axis=-1)
    # max(q) written as a one-hot selection: same value, and its reverse mode is the
    # selection's transpose (XLA:CPU miscompiled the gradient of the max reduction
    # under jit for a rotated box, see docs/contact.md).
    pick = jax.nn.one_hot(jnp.argmax(q, axis=-1), x.shape[-1], dtype=x.dtype)
    qmax = jnp.sum(q * pick, axis=-1)
    d = jnp.where(outside, safe_norm(qpos), qmax)
    n_in = pick * sgn
    n_out = sgn * safe_normalize(qpos)
    return d, jnp.where(outside[..., None], n_out, n_in)


def _polygon_sdf(poly: jax.Array, q: jax.Array, skip_axis: bool):
    """Exact signed distance (negative inside) and outward normal of a closed polygon.

    Args:
      poly:       (m, 2) vertices, either orientation; edge i joins vertex i to
                  vertex i+1 mod m
      q:          (…, 2) query points
      skip_axis:  ignore edges with both end points on ρ = poly[:, 0] = 0 for the
                  distance (a lathe profile's axis edge is not a surface)
    Returns:
      d (…,), n (…, 2); on the boundary n is the closest edge's outward normal.
    """
    a = poly
    b = jnp.roll(poly, -1, axis=0)
    e = b - a  # (m, 2)
    w = q[..., None, :] - a  # (…, m, 2)
    t = jnp.clip(safe_div(jnp.sum(w * e, -1), jnp.sum(e * e, -1)), 0.0, 1.0)
    diff = w - t[..., None] * e  # closest edge point → q
    dist2 = jnp.sum(diff * diff, axis=-1)
    if skip_axis:
        on_axis = (a[:, 0] == 0) & (b[:, 0] == 0)
        dist2 = jnp.where(on_axis, jnp.inf, dist2)
    k = jnp.argmin(dist2, axis=-1)
    dk = jnp.take_along_axis(diff, k[..., None, None], axis=-2)[..., 0, :]
    # Even-odd rule with a ray towards +ρ.
    ay, by = a[:, 1], b[:, 1]
    straddle = (ay > q[..., 1:2]) != (by > q[..., 1:2])
    xcross = a[:, 0] + safe_div((q[..., 1:2] - ay) * e[:, 0], e[:, 1])
    crossings = jnp.sum(straddle & (q[..., 0:1] < xcross), axis=-1)
    sgn = jnp.where(crossings % 2 == 1, -1.0, 1.0).astype(q.dtype)
    dn = safe_norm(dk)
    # Outward edge normal: (e_y, −e_x) for a counter-clockwise polygon.
    area2 = jnp.sum(a[:, 0] * b[:, 1] - b[:, 0] * a[:, 1])
    orient = jnp.where(area2 >= 0, 1.0, -1.0).astype(q.dtype)
    en = orient * safe_normalize(jnp.stack([e[:, 1], -e[:, 0]], axis=-1))
    en_k = en[k]
    n = jnp.where(dn[..., None] > 0, sgn[..., None] * safe_normalize(dk), en_k)
    return sgn * dn, n


def _meridian(x: jax.Array):
    """(ρ, y) meridian coordinates and the unit radial direction (…, dim).

    3D: ρ = |(x, z)|, radial = (x, 0, z)/ρ (fallback +x on the axis); 2D: ρ = |x|,
    radial = (sign x, 0) (fallback +x).
    """
    dim = x.shape[-1]
    if dim == 3:
        xz = x * jnp.asarray([1.0, 0.0, 1.0], x.dtype)
        rho = safe_norm(xz)
        radial = safe_normalize(xz, fallback=_unit(3, 0, x))
    else:
        rho = jnp.abs(x[..., 0])
        radial = jnp.stack([jnp.where(x[..., 0] >= 0, 1.0, -1.0), 0.0 * x[..., 0]], -1)
        radial = radial.astype(x.dtype)
    return jnp.stack([rho, x[..., 1]], axis=-1), radial


def _from_meridian(n2: jax.Array, radial: jax.Array) -> jax.Array:
    """Meridian normal (…, 2) = (n_ρ, n_y) → body-frame normal (…, dim)."""
    ey = _unit(radial.shape[-1], 1, radial)
    return n2[..., :1] * radial + n2[..., 1:] * ey


@pytree_dataclass
class HalfSpace:
    """Solid half-space (3D) or half-plane (2D) y ≤ 0 in the body frame; normal +y.

    Attributes:
      dim:  static, 2 or 3
    """

    dim: int = static_field()

    def local_sdf(self, x):
        return x[..., 1], _unit(self.dim, 1, x)


@pytree_dataclass
class Box:
    """Axis-aligned box (rectangle in 2D) centred on the body origin.

    Attributes:
      half_extents:  (dim,)  half side lengths [m]
      dim:           static, 2 or 3
    """

    half_extents: jax.Array
    dim: int = static_field()

    def local_sdf(self, x):
        return _box_sdf(self.half_extents.astype(x.dtype), x)


@pytree_dataclass
class Sphere:
    """Sphere (3D) or disc (2D) centred on the body origin.

    Attributes:
      radius:  ()  [m]
      dim:     static, 2 or 3
    """

    radius: jax.Array
    dim: int = static_field()

    def local_sdf(self, x):
        d = safe_norm(x) - self.radius.astype(x.dtype)
        return d, safe_normalize(x, fallback=_unit(self.dim, 1, x))


@pytree_dataclass
class Capsule:
    """Capsule (2D stadium): points within ``radius`` of the segment |y| ≤ half_length
    on the body y axis.

    Attributes:
      radius:       ()  [m]
      half_length:  ()  half length of the core segment [m]
      dim:          static, 2 or 3
    """

    radius: jax.Array
    half_length: jax.Array
    dim: int = static_field()

    def local_sdf(self, x):
        hl = self.half_length.astype(x.dtype)
        ey = _unit(self.dim, 1, x)
        diff = x - jnp.clip(x[..., 1:2], -hl, hl) * ey
        d = safe_norm(diff) - self.radius.astype(x.dtype)
        return d, safe_normalize(diff, fallback=_unit(self.dim, 0, x))


@pytree_dataclass
class Ellipsoid:
    """Ellipsoid (3D) or ellipse (2D) centred on the body origin, semi-axes along the
    body axes.  Closed-form approximate distance with exact sign (module docstring).

    Attributes:
      radii:  (dim,)  semi-axis lengths [m]
      dim:    static, 2 or 3
    """

    radii: jax.Array
    dim: int = static_field()

    def local_sdf(self, x):
        r = self.radii.astype(x.dtype)
        k0 = safe_norm(x / r)
        k1 = safe_norm(x / (r * r))
        centre = k1 == 0
        d = jnp.where(centre, -jnp.min(r), k0 * (k0 - 1.0) / jnp.where(centre, 1.0, k1))
        return d, safe_normalize(x / (r * r), fallback=_unit(self.dim, 1, x))


@pytree_dataclass
class Cylinder:
    """Solid cylinder (3D) with its axis on body y, centred on the body origin.

    Attributes:
      radius:       ()  [m]
      half_height:  ()  [m]
      dim:          static, 3
    """

    radius: jax.Array
    half_height: jax.Array
    dim: int = static_field(default=3)

    def local_sdf(self, x):
        q, radial = _meridian(x)
        h = jnp.stack([self.radius, self.half_height]).astype(x.dtype)
        d, n2 = _box_sdf(h, q)
        return d, _from_meridian(n2, radial)


@pytree_dataclass
class Ring:
    """Closed 2D ring (annulus) centred on the body origin: solid where
    inner_radius ≤ |x| ≤ inner_radius + thickness.

    Attributes:
      inner_radius:  ()  [m]
      thickness:     ()  wall thickness [m]
      dim:           static, 2
    """

    inner_radius: jax.Array
    thickness: jax.Array
    dim: int = static_field(default=2)

    def local_sdf(self, x):
        half_t = 0.5 * self.thickness.astype(x.dtype)
        s = safe_norm(x) - (self.inner_radius.astype(x.dtype) + half_t)
        sgn = jnp.where(s >= 0, 1.0, -1.0).astype(x.dtype)
        radial = safe_normalize(x, fallback=_unit(2, 1, x))
        return jnp.abs(s) - half_t, sgn[..., None] * radial


def cup_profile(inner_radius, height, thickness) -> jax.Array:
    """(6, 2) counter-clockwise meridian profile (ρ, y) of an open cup.

    Outer radius inner_radius + thickness, bottom slab 0 ≤ y ≤ thickness, wall up to
    y = height, open top; the edge on the axis closes the polygon.
    """
    r_in = jnp.asarray(inner_radius)
    t = jnp.asarray(thickness)
    h = jnp.asarray(height)
    r_out = r_in + t
    z = 0.0 * r_in
    return jnp.stack(
        [
            jnp.stack([z, z]),
            jnp.stack([r_out, z]),
            jnp.stack([r_out, h]),
            jnp.stack([r_in, h]),
            jnp.stack([r_in, t]),
            jnp.stack([z, t]),
        ]
    )


@pytree_dataclass
class OpenCup:
    """Thin-shell open cup: cylindrical wall + flat bottom, open top, axis on body y.

    Body origin at the centre of the bottom's outer face; the solid is
    {ρ ≤ r_in + t, 0 ≤ y ≤ height} minus {ρ < r_in, y > t} with ρ the distance to the
    axis.  In 2D it is the mirror-symmetric "U" cross-section (ρ = |x|).

    Attributes:
      inner_radius:  ()  radius of the cavity [m]
      height:        ()  outer height, bottom face to rim [m]
      thickness:     ()  wall and bottom thickness [m]
      dim:           static, 2 or 3
    """

    inner_radius: jax.Array
    height: jax.Array
    thickness: jax.Array
    dim: int = static_field(default=3)

    def local_sdf(self, x):
        prof = cup_profile(self.inner_radius, self.height, self.thickness)
        return _lathe_sdf(prof.astype(x.dtype), x)


def _lathe_sdf(profile: jax.Array, x: jax.Array):
    q, radial = _meridian(x)
    d, n2 = _polygon_sdf(profile, q, skip_axis=True)
    return d, _from_meridian(n2, radial)


@pytree_dataclass
class Lathe:
    """Solid of revolution about body y of a closed meridian profile polygon.

    The profile lies in the half-plane ρ ≥ 0 (columns ρ, y); edges on the axis
    (both ends at ρ = 0 exactly) close the polygon but are not surfaces.  In 2D the
    shape is the profile mirrored about x = 0.  Exact distance (up to the polygon).

    Attributes:
      profile:  (m, 2)  meridian polygon (ρ, y) [m], either orientation
      dim:      static, 2 or 3
    """

    profile: jax.Array
    dim: int = static_field(default=3)

    def local_sdf(self, x):
        return _lathe_sdf(self.profile.astype(x.dtype), x)


@pytree_dataclass
class MeshSDF:
    """A body-frame signed-distance grid of a triangle mesh (3D); see the module doc.

    Samples sit on the nodes lower + dx·(i, j, k), 0 ≤ i < nx etc.  Build with
    :func:`mesh_sdf`.

    Attributes:
      dist:    (nx, ny, nz)     signed distance at the nodes [m], negative inside
      normal:  (nx, ny, nz, 3)  unit outward normal at the nodes (body frame)
      lower:   (3,)             body-frame position of node (0, 0, 0) [m]
      dx:      ()               node spacing [m]
      dim:     static, 3
    """

    dist: jax.Array
    normal: jax.Array
    lower: jax.Array
    dx: jax.Array
    dim: int = static_field(default=3)

    def local_sdf(self, x):
        return _trilinear_lookup(self, x)


Shape = Union[HalfSpace, Box, Sphere, Capsule, Ellipsoid, Cylinder, Ring, OpenCup, Lathe, MeshSDF]


def _trilinear_lookup(grid: MeshSDF, x: jax.Array):
    dtype = x.dtype
    res = jnp.asarray(grid.dist.shape)
    g = (x - grid.lower.astype(dtype)) / grid.dx.astype(dtype)  # (…, 3) node units
    inside = jnp.all((g >= 0) & (g <= (res - 1).astype(dtype)), axis=-1)
    g = jnp.clip(g, 0.0, (res - 1).astype(dtype))
    i0 = jnp.clip(jnp.floor(g).astype(jnp.int32), 0, res - 2)
    f = g - i0.astype(dtype)
    dist = grid.dist.reshape(-1)
    normal = grid.normal.reshape(-1, 3)
    strides = jnp.asarray([res[1] * res[2], res[2], 1])
    d = jnp.zeros(x.shape[:-1], dtype)
    n = jnp.zeros(x.shape, dtype)
    for corner in range(8):
        off = jnp.asarray([(corner >> 2) & 1, (corner >> 1) & 1, corner & 1])
        wk = jnp.prod(jnp.where(off == 1, f, 1.0 - f), axis=-1)
        flat = jnp.sum((i0 + off) * strides, axis=-1)
        d = d + wk * dist[flat].astype(dtype)
        n = n + wk[..., None] * normal[flat].astype(dtype)
    ey = _unit(3, 1, x)
    n = safe_normalize(n, fallback=ey)
    d = jnp.where(inside, d, jnp.asarray(NO_CONTACT_DISTANCE, dtype))
    n = jnp.where(inside[..., None], n, ey)
    return d, n


# -- shape constructors (host side; validate concrete values) ------------------------


def half_space(dim: int = 3) -> HalfSpace:
    """Half-space y ≤ 0 (body frame), normal +y; half-plane in 2D."""
    return HalfSpace(dim=_check_dim(dim))


def box(half_extents) -> Box:
    """Box of half extents (dim,) [m]; dim = len(half_extents) ∈ {2, 3}."""
    h = jnp.asarray(half_extents)
    if h.ndim != 1:
        raise ValueError(f"half_extents must be a vector (dim,), got shape {h.shape}")
    dim = _check_dim(h.shape[0], field="len(half_extents)")
    if not isinstance(h, jax.core.Tracer) and not bool(jnp.all(h > 0)):
        raise ValueError(f"half_extents must be > 0, got {h}")
    return Box(half_extents=h * 1.0, dim=dim)


def sphere(radius, dim: int = 3) -> Sphere:
    """Sphere (disc in 2D) of radius [m]."""
    return Sphere(radius=_scalar(radius, "radius"), dim=_check_dim(dim))


def capsule(radius, half_length, dim: int = 3) -> Capsule:
    """Capsule along body y: core segment |y| ≤ half_length [m], radius [m]."""
    return Capsule(
        radius=_scalar(radius, "radius"),
        half_length=_scalar(half_length, "half_length"),
        dim=_check_dim(dim),
    )


def ellipsoid(radii) -> Ellipsoid:
    """Ellipsoid of semi-axes radii (dim,) [m] along the body axes; dim = len(radii)
    ∈ {2, 3} (an ellipse in 2D).  Approximate distance, exact sign (module docstring)."""
    r = jnp.asarray(radii)
    if r.ndim != 1:
        raise ValueError(f"radii must be a vector (dim,), got shape {r.shape}")
    dim = _check_dim(r.shape[0], field="len(radii)")
    if not isinstance(r, jax.core.Tracer) and not bool(jnp.all(r > 0)):
        raise ValueError(f"radii must be > 0, got {r}")
    return Ellipsoid(radii=r * 1.0, dim=dim)


def cylinder(radius, half_height) -> Cylinder:
    """3D cylinder along body y, radius [m], half height [m]."""
    return Cylinder(
        radius=_scalar(radius, "radius"),
        half_height=_scalar(half_height, "half_height"),
    )


def ring(inner_radius, thickness) -> Ring:
    """2D closed ring: inner radius [m], wall thickness [m]."""
    return Ring(
        inner_radius=_scalar(inner_radius, "inner_radius"),
        thickness=_scalar(thickness, "thickness"),
    )


def open_cup(inner_radius, height, thickness, dim: int = 3) -> OpenCup:
    """Open cup (see :class:`OpenCup`); requires height > thickness."""
    cup = OpenCup(
        inner_radius=_scalar(inner_radius, "inner_radius"),
        height=_scalar(height, "height"),
        thickness=_scalar(thickness, "thickness"),
        dim=_check_dim(dim),
    )
    if not isinstance(cup.height, jax.core.Tracer) and not float(cup.height) > float(
        cup.thickness
    ):
        raise ValueError("height must exceed thickness")
    return cup


def lathe(profile, dim: int = 3) -> Lathe:
    """Solid of revolution of a meridian polygon (m, 2) = (ρ, y) with ρ ≥ 0 [m]."""
    p = jnp.asarray(profile) * 1.0
    if p.ndim != 2 or p.shape[1] != 2 or p.shape[0] < 3:
        raise ValueError(f"profile must have shape (m ≥ 3, 2), got {p.shape}")
    if not isinstance(p, jax.core.Tracer) and bool(jnp.any(p[:, 0] < 0)):
        raise ValueError("profile radii (column 0) must be ≥ 0")
    return Lathe(profile=p, dim=_check_dim(dim))


# -----------------------------------------------------------------------------------
# Collider container and the entry point
# -----------------------------------------------------------------------------------


@pytree_dataclass
class Collider:
    """A rigid collider's shape and contact parameters (the model part; the pose
    lives in :class:`ColliderState`).  Scenes hold a tuple of these.

    Attributes:
      shape:     a shape pytree (static kind = its class, dynamic sizes)
      friction:  ()  Coulomb friction coefficient μ [-]
      d_hat:     ()  contact threshold d̂ [m] (default 5e-3)
      softness:  ()  β [1/m] of s = min(exp(−β d), 1) (default 666)
    """

    shape: Any
    friction: jax.Array
    d_hat: jax.Array
    softness: jax.Array

    @property
    def dim(self) -> int:
        return self.shape.dim

    @staticmethod
    def create(shape, friction, d_hat=DEFAULT_D_HAT, softness=DEFAULT_SOFTNESS):
        """Collider of ``shape`` with friction μ ≥ 0, d̂ ≥ 0 [m], β ≥ 0 [1/m]."""
        if not hasattr(shape, "local_sdf"):
            raise ValueError(f"shape must be an sdf shape, got {type(shape)}")
        vals = {}
        named = (("friction", friction), ("d_hat", d_hat), ("softness", softness))
        for name, v in named:
            vals[name] = _scalar(v, name, positive=False)
            if not isinstance(vals[name], jax.core.Tracer) and not 0 <= float(vals[name]) < np.inf:
                raise ValueError(f"{name} must be finite and ≥ 0, got {float(vals[name])}")
        return Collider(shape=shape, **vals)


def local_sdf(shape, x_local: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Body-frame signed distance (…,) [m] and outward unit normal (…, dim)."""
    if x_local.shape[-1] != shape.dim:
        raise ValueError(
            f"x has dimension {x_local.shape[-1]} but the shape is {shape.dim}D"
        )
    return shape.local_sdf(x_local)


def collider_sdf(shape, state: ColliderState, x: jax.Array):
    """Signed distance and world-frame outward normal of a posed collider.

    Args:
      shape:  a shape, or a :class:`Collider` (its shape is used)
      state:  :class:`ColliderState` of matching dimension
      x:      (…, dim) world query points [m], floating
    Returns:
      d (…,) [m], negative inside the solid (NO_CONTACT_DISTANCE outside a mesh
      grid); n (…, dim) unit outward normal, world frame.  dtype of x.
    """
    if isinstance(shape, Collider):
        shape = shape.shape
    if state.dim != shape.dim:
        raise ValueError(f"state is {state.dim}D but the shape is {shape.dim}D")
    d, n_local = local_sdf(shape, to_local(state, x))
    return d, to_world_dir(state, n_local)


# -----------------------------------------------------------------------------------
# Mesh SDF construction (host, numpy + trimesh) and cache
# -----------------------------------------------------------------------------------


def default_cache_dir() -> pathlib.Path:
    """``$SOFTMAC_JAX_SDF_CACHE`` if set, else ``~/.cache/softmac_jax/sdf``."""
    env = os.environ.get("SOFTMAC_JAX_SDF_CACHE")
    if env:
        return pathlib.Path(env)
    return pathlib.Path.home() / ".cache" / "softmac_jax" / "sdf"


def default_grid_spacing(vertices) -> tuple[float, float]:
    """Reference rule: dx = min(0.01, L/80), margin = max(3 dx, 0.01) [m].

    L is the largest bounding-box extent of the (n, 3) vertices.
    """
    v = np.asarray(vertices, dtype=np.float64)
    extent = float(np.max(v.max(axis=0) - v.min(axis=0)))
    dx = min(0.01, extent / 80.0)
    return dx, max(3.0 * dx, 0.01)


def load_mesh(path) -> "trimesh.Trimesh":  # noqa: F821
    """Load an OBJ/STL/PLY file as one trimesh.Trimesh (scenes are concatenated)."""
    import trimesh

    mesh = trimesh.load(str(path), force="mesh")
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise ValueError(f"path {path} holds no triangle mesh")
    return mesh


def _as_vertices_faces(mesh) -> tuple[np.ndarray, np.ndarray]:
    if isinstance(mesh, tuple):
        v, f = mesh
    else:
        v, f = mesh.vertices, mesh.faces
    v = np.ascontiguousarray(v, dtype=np.float64)
    f = np.ascontiguousarray(f, dtype=np.int64)
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
        raise ValueError(
            "mesh must have vertices (n, 3) and faces (m ≥ 1, 3), "
            f"got {v.shape}, {f.shape}"
        )
    return v, f


def cache_key(vertices, faces, dx: float, margin: float, normals: str) -> str:
    """sha256 hex digest of the SDF-grid inputs (format version included)."""
    h = hashlib.sha256(_CACHE_VERSION.encode())
    h.update(np.ascontiguousarray(vertices, dtype="<f8").tobytes())
    h.update(np.ascontiguousarray(faces, dtype="<i8").tobytes())
    h.update(np.asarray([dx, margin], dtype="<f8").tobytes())
    h.update(normals.encode())
    return h.hexdigest()


def _winding_number(points: np.ndarray, tris: np.ndarray, chunk: int = 2048):
    """Generalised winding number (n,) of points (n, 3) w.r.t. triangles (m, 3, 3)."""
    out = np.empty(len(points))
    for s in range(0, len(points), chunk):
        p = points[s : s + chunk, None, None, :]
        abc = tris[None] - p  # (c, m, 3, 3)
        a, b, c = abc[:, :, 0], abc[:, :, 1], abc[:, :, 2]
        la, lb, lc = (np.linalg.norm(u, axis=-1) for u in (a, b, c))
        det = np.einsum("cmi,cmi->cm", a, np.cross(b, c))
        den = (
            la * lb * lc
            + np.einsum("cmi,cmi->cm", a, b) * lc
            + np.einsum("cmi,cmi->cm", b, c) * la
            + np.einsum("cmi,cmi->cm", c, a) * lb
        )
        out[s : s + chunk] = np.sum(np.arctan2(det, den), axis=1) / (2.0 * np.pi)
    return out


def _outside_by_pseudo_normal(mesh, pts, closest, tri) -> np.ndarray:
    """1.0 outside, 0.0 inside, NaN undecided, from angle-weighted pseudo-normals.

    The sign of (x − c)·N with N the pseudo-normal of the closest feature (face normal,
    sum of the two face normals at an edge, angle-weighted normal at a vertex) is exact
    for closed manifold meshes (Bærentzen & Aanæs, IEEE TVCG 2005).
    """
    import trimesh

    faces = mesh.faces
    fn = mesh.face_normals
    tris = mesh.triangles
    bary = trimesh.triangles.points_to_barycentric(tris[tri], closest)
    # Edge normals; trimesh orders a face's edges (v0v1, v1v2, v2v0), i.e. opposite
    # vertices 2, 0, 1.
    fue = mesh.faces_unique_edges
    edge_n = np.zeros((len(mesh.edges_unique), 3))
    np.add.at(edge_n, fue.reshape(-1), np.repeat(fn, 3, axis=0))
    # Angle-weighted vertex normals.
    ang = trimesh.triangles.angles(tris)  # (m, 3) corner angles
    vert_n = np.zeros((len(mesh.vertices), 3))
    weighted = (ang[..., None] * fn[:, None, :]).reshape(-1, 3)
    np.add.at(vert_n, faces.reshape(-1), weighted)
    eps = 1e-7
    small = bary < eps
    nsmall = small.sum(axis=1)
    pn = fn[tri].copy()
    # Edge: exactly one barycentric coordinate ~0 (the opposite vertex).
    opp_to_edge = np.array([1, 2, 0])  # vertex k ~ 0  →  local edge index
    e_rows = np.where(nsmall == 1)[0]
    if len(e_rows):
        k = np.argmax(small[e_rows], axis=1)
        pn[e_rows] = edge_n[fue[tri[e_rows], opp_to_edge[k]]]
    # Vertex: two coordinates ~0; the remaining one is the vertex.
    v_rows = np.where(nsmall >= 2)[0]
    if len(v_rows):
        k = np.argmax(bary[v_rows], axis=1)
        pn[v_rows] = vert_n[faces[tri[v_rows], k]]
    r = pts - closest
    dot = np.einsum("ij,ij->i", r, pn)
    scale = np.linalg.norm(r, axis=1) * np.linalg.norm(pn, axis=1)
    out = (dot > 0).astype(np.float64)
    out[np.abs(dot) <= 1e-6 * scale] = np.nan  # also catches points on the surface
    return out


def _closest_points_trimesh(mesh, pts: np.ndarray, chunk: int = 16384):
    """Exact closest points among trimesh's candidate triangles (rtree culling), in chunks.

    ``trimesh.proximity.closest_point`` itself treats two candidates whose squared
    distances differ by less than ``tol.merge`` (1e-8 m²) as tied and may return the
    farther one, off by up to 1e-8 m² / d (1e-4 m on the surface); here the nearest
    candidate is taken exactly (float64, the first of exact ties).  The candidates
    (``trimesh.proximity.nearby_faces``) hold every triangle within the nearest vertex's
    distance, so they contain the closest one.
    """
    import trimesh

    tris = np.asarray(mesh.triangles, dtype=np.float64)
    out = []
    for s in range(0, len(pts), chunk):
        p = pts[s : s + chunk]
        cand = trimesh.proximity.nearby_faces(mesh, p)
        counts = np.asarray([len(c) for c in cand])
        flat = np.concatenate(cand).astype(np.int64)
        rows = np.repeat(np.arange(len(p)), counts)
        cp = trimesh.triangles.closest_point(tris[flat], p[rows])
        d2 = np.sum((cp - p[rows]) ** 2, axis=-1)
        best = np.minimum.reduceat(d2, np.concatenate([[0], np.cumsum(counts)[:-1]]))
        hit = np.flatnonzero(d2 == best[rows])
        first = hit[np.unique(rows[hit], return_index=True)[1]]  # one per point, in order
        out.append((cp[first], np.sqrt(d2[first]), flat[first]))
    return tuple(np.concatenate([o[i] for o in out]) for i in range(3))


def _closest_on_triangles(p, a, b, c):
    """Closest points (…, 3) on triangles (a, b, c) to p (Ericson 2005, §5.1.5).

    Works on numpy or jax.numpy arrays (broadcasting); no gradients needed.
    """
    xp = jnp if isinstance(p, jax.Array) else np
    dot = lambda u, v: xp.sum(u * v, axis=-1, keepdims=True)  # noqa: E731
    ab, ac, ap, bp, cp = b - a, c - a, p - a, p - b, p - c
    d1, d2, d3, d4, d5, d6 = dot(ab, ap), dot(ac, ap), dot(ab, bp), dot(ac, bp), \
        dot(ab, cp), dot(ac, cp)
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2

    def div(u, v):
        return u / xp.where(v == 0, 1.0, v)

    den = va + vb + vc
    out = a + ab * div(vb, den) + ac * div(vc, den)  # face interior
    out = xp.where((va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0),
                   b + (c - b) * div(d4 - d3, (d4 - d3) + (d5 - d6)), out)  # edge bc
    out = xp.where((vb <= 0) & (d2 >= 0) & (d6 <= 0), a + ac * div(d2, d2 - d6), out)
    out = xp.where((d6 >= 0) & (d5 <= d6), c, out)
    out = xp.where((vc <= 0) & (d1 >= 0) & (d3 <= 0), a + ab * div(d1, d1 - d3), out)
    out = xp.where((d3 >= 0) & (d4 <= d3), b, out)
    return xp.where((d1 <= 0) & (d2 <= 0), a, out)


def _candidate_triangles(tris: np.ndarray, pts: np.ndarray, k: int, chunk: int = 256):
    """Indices (n, k) of the k nearest triangles of each point, brute force in JAX.

    Runs in JAX's default precision (float32 unless x64 is on); the caller refines
    the k candidates in float64, so near-ties only need to land among the k.
    """
    npad = -len(pts) % chunk
    p = jnp.asarray(np.concatenate([pts, np.zeros((npad, 3))])).reshape(-1, chunk, 3)
    idx = _candidates_jit(p, jnp.asarray(tris), k)
    return np.asarray(idx).reshape(-1, k)[: len(pts)]


@jax.jit
def _candidates_jit_impl(p, tris, k_onehot):
    k = k_onehot.shape[0]
    a, b, c = (tris[None, :, i] for i in range(3))

    def one(pc):
        q = pc[:, None, :]
        d2 = jnp.sum((_closest_on_triangles(q, a, b, c) - q) ** 2, axis=-1)
        return jax.lax.top_k(-d2, k)[1]

    return jax.lax.map(one, p)


def _candidates_jit(p, tris, k):
    return _candidates_jit_impl(p, tris, jnp.zeros(k))


def _closest_points(mesh, pts: np.ndarray, method: str = "auto"):
    """(closest (n, 3), distance (n,), triangle (n,)) of points to the mesh, float64.

    method "jax": brute force over all triangles in JAX (top-4 candidates, refined
    exactly in numpy float64); "trimesh": trimesh.proximity.closest_point (rtree
    culling); "auto": "jax" when 1e8 ≤ points × faces ≤ 4e9 (large grids of small
    meshes, where trimesh's culling keeps many candidates and was 2× slower on the
    thin glass), else "trimesh" (no compile for small jobs, culling for big meshes).
    """
    tris = np.asarray(mesh.triangles, dtype=np.float64)
    if method == "auto":
        method = "jax" if 1e8 <= len(pts) * len(tris) <= 4e9 else "trimesh"
    if method == "trimesh":
        return _closest_points_trimesh(mesh, pts)
    k = min(4, len(tris))
    cand = _candidate_triangles(tris, pts, k)  # (n, k)
    t = tris[cand]  # (n, k, 3, 3)
    q = pts[:, None, :]
    cp = _closest_on_triangles(q, t[..., 0, :], t[..., 1, :], t[..., 2, :])
    d2 = np.sum((cp - q) ** 2, axis=-1)
    j = np.argmin(d2, axis=1)
    rows = np.arange(len(pts))
    return cp[rows, j], np.sqrt(d2[rows, j]), cand[rows, j]


def compute_sdf_grid(
    vertices, faces, dx: float, margin: float, normals: str = "gradient"
):
    """Sample a mesh's signed distance on a regular grid (host, float64).

    Args:
      vertices: (n, 3) [m];  faces: (m, 3) int, outward (counter-clockwise) winding
      dx: node spacing [m];  margin: extra extent beyond the bounding box [m]
      normals: "gradient" (±(x − c)/|x − c|, face normal on the surface) or "face"
    Returns:
      dict of numpy arrays: dist (nx, ny, nz), normal (nx, ny, nz, 3), lower (3,), dx ()
    """
    import trimesh

    if normals not in ("gradient", "face"):
        raise ValueError(f"normals must be 'gradient' or 'face', got {normals!r}")
    if not dx > 0 or not margin >= 0:
        raise ValueError(f"need dx > 0 and margin ≥ 0, got dx={dx}, margin={margin}")
    mesh = trimesh.Trimesh(vertices=vertices, faces=faces, process=False)
    if not mesh.is_watertight:
        warnings.warn("mesh is not watertight; inside/outside may be unreliable")
    if mesh.is_winding_consistent and mesh.volume < 0:
        mesh.invert()  # inward-facing winding: flip so face normals point outward
    lo, hi = mesh.bounds
    centre = 0.5 * (lo + hi)
    # (the small slack keeps an exact multiple of dx from rounding up a node)
    res = np.ceil((hi - lo + 2.0 * margin) / dx - 1e-4).astype(np.int64) + 1
    lower = centre - 0.5 * (res - 1) * dx
    axes = [lower[i] + dx * np.arange(res[i]) for i in range(3)]
    pts = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)

    closest, dist, tri = _closest_points(mesh, pts)
    fn = mesh.face_normals[tri]
    outside = _outside_by_pseudo_normal(mesh, pts, closest, tri)
    # Ambiguous (closest point on the surface, or (x − c) nearly tangent there):
    # generalised winding number.
    undecided = np.isnan(outside)
    if np.any(undecided):
        outside[undecided] = _winding_number(pts[undecided], mesh.triangles) < 0.5
    outside = outside.astype(bool)
    sign = np.where(outside, 1.0, -1.0)
    sdist = sign * dist
    if normals == "face":
        nrm = fn
    else:
        on_surface = dist <= 1e-6 * dx
        safe = np.where(on_surface, 1.0, dist)[:, None]
        nrm = np.where(on_surface[:, None], fn, sign[:, None] * (pts - closest) / safe)
    shape = tuple(int(r) for r in res)
    return dict(
        dist=sdist.reshape(shape),
        normal=nrm.reshape(shape + (3,)),
        lower=lower,
        dx=np.asarray(dx, dtype=np.float64),
    )


def mesh_sdf(
    mesh,
    *,
    dx: float | None = None,
    margin: float | None = None,
    normals: str = "gradient",
    cache_dir=None,
    use_cache: bool = True,
    dtype=None,
) -> MeshSDF:
    """Build (or load from the cache) the body-frame SDF grid of a triangle mesh.

    Args:
      mesh:       trimesh.Trimesh, or a tuple (vertices (n, 3) [m], faces (m, 3))
      dx:         node spacing [m]; default min(0.01, L/80)
      margin:     extent beyond the bounding box [m]; default max(3 dx, 0.01)
      normals:    "gradient" (default) or "face" (closest face's normal everywhere)
      cache_dir:  directory of the .npz cache; default :func:`default_cache_dir`
      use_cache:  read/write the cache
      dtype:      dtype of the stored JAX arrays; default JAX's default float
    Returns:
      MeshSDF.
    """
    v, f = _as_vertices_faces(mesh)
    dx = default_grid_spacing(v)[0] if dx is None else float(dx)
    margin = max(3.0 * dx, 0.01) if margin is None else float(margin)
    grid = None
    path = None
    if use_cache:
        cdir = pathlib.Path(cache_dir) if cache_dir is not None else default_cache_dir()
        path = cdir / f"{cache_key(v, f, dx, margin, normals)}.npz"
        if path.exists():
            with np.load(path, allow_pickle=False) as z:
                grid = {k: z[k] for k in ("dist", "normal", "lower", "dx")}
    if grid is None:
        grid = compute_sdf_grid(v, f, dx, margin, normals)
        if path is not None:
            _atomic_savez(path, grid)
    dtype = jnp.zeros(()).dtype if dtype is None else dtype
    return MeshSDF(**{k: jnp.asarray(a, dtype) for k, a in grid.items()})


def _atomic_savez(path: pathlib.Path, arrays: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".npz.tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            np.savez(fh, **arrays)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def mesh_sdf_from_file(path, **kwargs) -> MeshSDF:
    """:func:`mesh_sdf` of the mesh stored at path (OBJ/STL/PLY)."""
    return mesh_sdf(load_mesh(path), **kwargs)


# -----------------------------------------------------------------------------------
# Procedural thin glass (for the "pour into a thin glass" experiment)
# -----------------------------------------------------------------------------------


def thin_glass_profile(
    bottom_radius: float = 0.05,
    top_radius: float = 0.06,
    height: float = 0.15,
    wall: float = 0.5 / 64,
    bottom: float = 1.0 / 64,
) -> np.ndarray:
    """(6, 2) counter-clockwise meridian profile (ρ, y) [m] of a tapered thin glass.

    Outer wall from (bottom_radius, 0) to (top_radius, height); the inner wall is the
    outer one offset inward by ``wall`` measured normal to the wall; the bottom slab
    is ``bottom`` thick; flat rim; origin at the centre of the bottom's outer face.
    Defaults: wall = half a cell and bottom = one cell of a 64³ grid on [0, 1]³.
    """
    for name, val in (
        ("bottom_radius", bottom_radius),
        ("top_radius", top_radius),
        ("height", height),
        ("wall", wall),
        ("bottom", bottom),
    ):
        if not val > 0:
            raise ValueError(f"{name} must be > 0, got {val}")
    slope = (top_radius - bottom_radius) / height  # dρ/dy of the wall
    w_h = wall * np.sqrt(1.0 + slope**2)  # horizontal offset giving normal thickness
    r_in_bottom = bottom_radius - w_h + slope * bottom
    if bottom >= height or r_in_bottom <= 0 or top_radius - w_h <= 0:
        raise ValueError("glass too thin-bottomed or too narrow for this wall")
    return np.array(
        [
            [0.0, 0.0],
            [bottom_radius, 0.0],
            [top_radius, height],
            [top_radius - w_h, height],
            [r_in_bottom, bottom],
            [0.0, bottom],
        ]
    )


def lathe_mesh(profile, sections: int = 64) -> "trimesh.Trimesh":  # noqa: F821
    """Watertight trimesh of a meridian profile (m, 2) = (ρ, y) revolved about +y.

    The profile must start and end on the axis (ρ = 0) so that the surface closes.
    """
    import trimesh

    prof = np.asarray(profile, dtype=np.float64)
    if prof[0, 0] != 0 or prof[-1, 0] != 0:
        raise ValueError("profile must start and end on the axis (ρ = 0)")
    # trimesh revolves (ρ, h) about its z axis; map z → y with a proper rotation.
    nxt = np.roll(prof, -1, axis=0)
    if np.sum(prof[:, 0] * nxt[:, 1] - nxt[:, 0] * prof[:, 1]) < 0:  # clockwise
        prof = prof[::-1]
    mesh = trimesh.creation.revolve(prof, sections=int(sections))
    rot = np.array([[1, 0, 0, 0], [0, 0, 1, 0], [0, -1, 0, 0], [0, 0, 0, 1]], float)
    mesh.apply_transform(rot)
    mesh.merge_vertices()
    if mesh.volume < 0:
        mesh.invert()
    if not mesh.is_watertight:
        raise ValueError("revolved profile is not watertight")
    return mesh


def thin_glass_mesh(sections: int = 64, **profile_kwargs):
    """Watertight trimesh of :func:`thin_glass_profile` (axis +y, origin at the
    bottom's outer centre)."""
    return lathe_mesh(thin_glass_profile(**profile_kwargs), sections=sections)
