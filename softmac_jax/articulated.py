"""Reduced-coordinate articulated rigid bodies in pure JAX.

The rigid side of SoftMAC (paper §IV, eqs. 7–11): kinematic trees of links
connected by hinge, slide, ball and free joints, driven by generalized forces
(actuators) and by an external load per link (the MPM reaction force).

Algorithm (per step, all quantities in the world frame):

1. Forward kinematics over the tree (MuJoCo ``mj_kinematics`` conventions:
   hinge/slide/ball joints act in the parent-composed body frame about their
   anchor; a free joint sets the body pose directly).
2. Spatial (6-D, ``[angular; linear]``) quantities are expressed about the
   centre of mass of each kinematic tree, as MuJoCo does (``subtree_com`` of
   the tree root), which keeps float32 accurate on bodies far from the world
   origin.
3. Mass matrix by the composite-rigid-body algorithm (Featherstone, *Rigid
   Body Dynamics Algorithms*, 2008, ch. 6), written densely: composite
   inertias are subtree sums of link inertias, and
   ``M[j, i] = cdof_j · (I_c(body(i)) cdof_i)`` for ``body(j)`` an ancestor of
   ``body(i)``; plus the rotor inertia (armature) on the diagonal.
4. Bias forces (Coriolis, centrifugal, gyroscopic, gravity) by the recursive
   Newton–Euler algorithm (Featherstone ch. 5), also dense: with all motion
   vectors about the same point, a link's velocity is the sum of its ancestor
   DoFs' motions.  A free joint's three rotational DoFs use the velocity
   after its translational DoFs; a ball joint's three DoFs the velocity before
   it (MuJoCo ``mj_comVel``).
5. Generalized forces: joint springs and damping, actuators in MuJoCo's affine
   form ``f = (g0 + g1 l + g2 l̇) u + b0 + b1 l + b2 l̇`` (motor, position
   and velocity servos) with control and force ranges, joint limits as a
   smooth one-sided penalty, and the external load ``f_ext`` mapped through
   the link Jacobians.
6. ``M q̈ = f`` solved by a dense Cholesky (n_v ≤ ~20), then semi-implicit
   Euler: ``q̇' = q̇ + dt q̈``, ``q' = q ⊕ dt q̇'`` (quaternions integrated with
   the exponential map in the body frame).

Integrators (static ``model.integrator``):

* ``"euler"``: MuJoCo's ``Euler``: joint damping implicit,
  ``(M + dt D) q̈ = f``.  Matches ``mj_step`` with constraints disabled.
* ``"implicit_pd"``: also linearises the actuator and limit stiffness and
  damping: ``(M + dt (D + K_v) + dt² K_p) q̈ = f − dt K_p q̇`` with
  ``K_p = −∂f/∂q`` and ``K_v = −∂f/∂q̇`` (diagonal).  Stable for stiff servos
  where explicit Euler diverges.
* ``"explicit"``: ``M q̈ = f``.

Contract (the same for every engine of the package):

* :func:`step` ``(model, state, action=None, f_ext=None) -> state``:

  - ``action``: ``(n_u,)`` actuator controls (motor force/torque [N or N·m],
    or servo target [m or rad], per actuator; None: zeros);
  - ``f_ext``: ``(n_body, 6)`` external load per link, world frame,
    ``[force (N), torque (N·m) about the link's centre of mass]`` (MuJoCo
    ``xfrc_applied``; None: zeros).

* :func:`step_with_info` also returns the :class:`Dynamics` terms.
* :func:`rollout` scans :func:`step` with a gradient-checkpoint policy
  (:func:`softmac_jax.scan.checkpointed_scan`) and returns
  ``(final_state, observations)``.
* :func:`get_params` / :func:`apply_params`: the differentiable
  :class:`ArticulatedParams` (masses, inertias, geometry, damping, gains,
  limits, geom poses and friction, gravity, dt), for ``jax.grad``/optax.

Collision geometry (what MPM contact reads and writes).  Each link carries
collision geoms, MJX-style arrays: owning link (static), pose in the link
frame (``params.geom_pos``, ``params.geom_quat``), an :mod:`softmac_jax.sdf`
shape (``model.geom_shape``) and a friction coefficient
(``params.geom_friction``).

* :func:`geom_poses` gives each geom's world frame (MuJoCo
  ``geom_xpos``/``geom_xmat``).
* :func:`geom_states` gives one :class:`softmac_jax.sdf.ColliderState` per
  geom: position = the geom's world origin, velocity = the velocity of that
  point, angular velocity = the link's (world frame).  Geoms of MuJoCo types
  whose axis is z (capsule, cylinder, the plane's normal) are rotated into
  the sdf convention (axis +y) by :data:`SHAPE_FRAME_QUAT`.
* :func:`geom_colliders` gives the matching :class:`softmac_jax.sdf.Collider`
  tuple.
* :func:`geom_wrenches_to_f_ext` turns one reaction per geom, ``[force (N),
  torque (N·m) about the geom's collider position]``, into the ``f_ext`` of
  :func:`step` (torque about each link's COM).  This is the one place where
  a torque changes its reference point.

Links are numbered ``0 .. n_body-1`` in topological order (parents first);
MuJoCo's world body is not a link (parent index ``-1``); a geom fixed in the
world has owning link ``-1``.  Models are built by
:func:`softmac_jax.articulated_build.build_model` (programmatic) or
:mod:`softmac_jax.mjcf` (MJCF/URDF through MuJoCo's compiler).  World frame
y-up: the builder's default gravity is ``(0, -9.81, 0)``.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from softmac_jax import sdf
from softmac_jax.scan import checkpointed_scan
from softmac_jax.types import check_finite_params, pytree_dataclass, static_field

# MuJoCo's mjtJoint numbering.
FREE, BALL, SLIDE, HINGE = 0, 1, 2, 3
#: Joint type names (as in MJCF) -> type ids.
JOINT_TYPES = {"free": FREE, "ball": BALL, "slide": SLIDE, "hinge": HINGE}
#: Number of position coordinates per joint type.
JOINT_NQ = {FREE: 7, BALL: 4, SLIDE: 1, HINGE: 1}
#: Number of velocity coordinates (DoFs) per joint type.
JOINT_NV = {FREE: 6, BALL: 3, SLIDE: 1, HINGE: 1}
INTEGRATORS = ("euler", "implicit_pd", "explicit")
#: Geom types: MuJoCo's (sizes in MuJoCo's convention) and "sdf" (any
#: :mod:`softmac_jax.sdf` shape, placed with the geom frame as its body frame).
GEOM_TYPES = ("plane", "sphere", "capsule", "ellipsoid", "cylinder", "box", "mesh", "sdf")
#: Geom types whose MuJoCo axis (capsule, cylinder) or normal (plane) is the
#: geom's +z, where the sdf shape's is +y: their collider frame is the geom
#: frame rotated by :data:`SHAPE_FRAME_QUAT`.
Z_AXIS_GEOM_TYPES = ("plane", "capsule", "cylinder")
#: (w, x, y, z) rotation of +90° about x, taking the sdf shape's +y to the
#: geom's +z: collider orientation = geom orientation ⊗ SHAPE_FRAME_QUAT.
SHAPE_FRAME_QUAT = (float(np.cos(np.pi / 4)), float(np.sin(np.pi / 4)), 0.0, 0.0)


# ----------------------------------------------------------------------------
# Containers
# ----------------------------------------------------------------------------


@pytree_dataclass
class ArticulatedParams:
    """Every physical number of the model: the differentiable pytree.

    Attributes:
      body_pos:            (n_body, 3)  link origin in the parent frame [m]
      body_quat:           (n_body, 4)  link orientation in the parent frame
      body_ipos:           (n_body, 3)  centre of mass in the link frame [m]
      body_mass:           (n_body,)    mass [kg]
      body_inertia:        (n_body, 3, 3) inertia about the COM, link axes [kg·m²]
      jnt_pos:             (n_joint, 3) anchor in the link frame [m]
      jnt_axis:            (n_joint, 3) unit axis in the link frame
      jnt_stiffness:       (n_joint,)   spring stiffness (hinge/slide)
      jnt_range:           (n_joint, 2) limits [rad or m]
      jnt_limit_timeconst: (n_joint,)   penalty time constant τ [s] (inf: off)
      jnt_limit_dampratio: (n_joint,)   penalty damping ratio ζ
      jnt_limit_stiffness: (n_joint,)   extra absolute stiffness [N/m or N·m/rad]
      jnt_limit_damping:   (n_joint,)   extra absolute damping [N·s/m or N·m·s/rad]
      jnt_limit_width:     (n_joint,)   penalty smoothing length (> 0) [m or rad]
      qpos0:               (n_q,)       reference configuration
      qpos_spring:         (n_q,)       spring rest configuration
      dof_damping:         (n_v,)       viscous damping
      dof_armature:        (n_v,)       rotor inertia [kg·m² or kg]
      actuator_gear:       (n_u,)       transmission ratio
      actuator_gain:       (n_u, 3)     affine gain parameters
      actuator_bias:       (n_u, 3)     affine bias parameters
      actuator_ctrlrange:  (n_u, 2)     control clamp
      actuator_forcerange: (n_u, 2)     force clamp [N or N·m]
      geom_pos:            (n_geom, 3)  geom origin in its link's frame [m]
      geom_quat:           (n_geom, 4)  geom orientation in its link's frame
      geom_friction:       (n_geom,)    Coulomb friction coefficient μ [-]
      gravity:             (3,)         [m/s²]
      dt:                  ()           time step [s]

    A geom fixed in the world (owning link -1) has its pose in the world frame.
    """

    body_pos: jax.Array
    body_quat: jax.Array
    body_ipos: jax.Array
    body_mass: jax.Array
    body_inertia: jax.Array
    jnt_pos: jax.Array
    jnt_axis: jax.Array
    jnt_stiffness: jax.Array
    jnt_range: jax.Array
    jnt_limit_timeconst: jax.Array
    jnt_limit_dampratio: jax.Array
    jnt_limit_stiffness: jax.Array
    jnt_limit_damping: jax.Array
    jnt_limit_width: jax.Array
    qpos0: jax.Array
    qpos_spring: jax.Array
    dof_damping: jax.Array
    dof_armature: jax.Array
    actuator_gear: jax.Array
    actuator_gain: jax.Array
    actuator_bias: jax.Array
    actuator_ctrlrange: jax.Array
    actuator_forcerange: jax.Array
    geom_pos: jax.Array
    geom_quat: jax.Array
    geom_friction: jax.Array
    gravity: jax.Array
    dt: jax.Array


@pytree_dataclass
class ArticulatedModel:
    """Static topology, collision geoms and the parameter pytree.

    Attributes:
      n_body, n_joint, n_q, n_v, n_u, n_geom:  counts (static).
      body_parent:   (n_body,) parent link, -1 for the world (static).
      body_names:    (n_body,) names (static).
      jnt_type:      (n_joint,) FREE/BALL/SLIDE/HINGE (static).
      jnt_body:      (n_joint,) link of each joint (static).
      jnt_qadr:      (n_joint,) first index into q (static).
      jnt_dofadr:    (n_joint,) first index into q̇ (static).
      jnt_limited:   (n_joint,) limit penalty on (static).
      jnt_names:     (n_joint,) names (static).
      actuator_dof:  (n_u,) driven DoF (static).
      actuator_ctrllimited, actuator_forcelimited: (n_u,) flags (static).
      integrator:    "euler", "implicit_pd" or "explicit" (static).
      geom_body:     (n_geom,) owning link, -1 for a geom fixed in the world (static).
      geom_type:     (n_geom,) one of :data:`GEOM_TYPES` (static).
      geom_names:    (n_geom,) names (static).
      geom_shape:    (n_geom,) tuple of :mod:`softmac_jax.sdf` shapes in the sdf
                     convention (dynamic sizes [m]); see :func:`geom_states`.
      params:        :class:`ArticulatedParams` (dynamic).
    """

    n_body: int = static_field()
    n_joint: int = static_field()
    n_q: int = static_field()
    n_v: int = static_field()
    n_u: int = static_field()
    body_parent: tuple = static_field()
    body_names: tuple = static_field()
    jnt_type: tuple = static_field()
    jnt_body: tuple = static_field()
    jnt_qadr: tuple = static_field()
    jnt_dofadr: tuple = static_field()
    jnt_limited: tuple = static_field()
    jnt_names: tuple = static_field()
    actuator_dof: tuple = static_field()
    actuator_ctrllimited: tuple = static_field()
    actuator_forcelimited: tuple = static_field()
    integrator: str = static_field()
    params: ArticulatedParams = None  # type: ignore[assignment]
    n_geom: int = static_field(default=0)
    geom_body: tuple = static_field(default=())
    geom_type: tuple = static_field(default=())
    geom_names: tuple = static_field(default=())
    geom_shape: tuple = ()

    @property
    def dtype(self):
        return self.params.body_mass.dtype

    def body_index(self, name: str) -> int:
        """Index of the link called ``name``."""
        if name not in self.body_names:
            raise ValueError(f"body_names: no link named {name!r} (have {self.body_names})")
        return self.body_names.index(name)

    def geom_index(self, name: str) -> int:
        """Index of the geom called ``name``."""
        if name not in self.geom_names:
            raise ValueError(f"geom_names: no geom named {name!r} (have {self.geom_names})")
        return self.geom_names.index(name)


@pytree_dataclass
class ArticulatedState:
    """Generalized state.

    Attributes:
      q:   (n_q,) positions: hinge [rad], slide [m], ball quaternion (4),
           free [position (3) m, quaternion (4)] (MuJoCo ``qpos`` layout).
      qd:  (n_v,) velocities: hinge [rad/s], slide [m/s], ball angular
           velocity in the link frame (3), free [linear velocity of the link
           origin, world (3) m/s; angular velocity, link frame (3) rad/s]
           (MuJoCo ``qvel`` layout).
    """

    q: jax.Array
    qd: jax.Array


@pytree_dataclass
class LinkStates:
    """Per-link world-frame pose and velocity (what MPM contact reads).

    Attributes:
      pos:      (n_body, 3)    link frame origin [m]
      quat:     (n_body, 4)    link orientation, (w, x, y, z)
      rot:      (n_body, 3, 3) link-to-world rotation (columns: link axes)
      com:      (n_body, 3)    centre of mass [m]
      vel:      (n_body, 3)    linear velocity of the centre of mass [m/s]
      ang_vel:  (n_body, 3)    angular velocity [rad/s]
    """

    pos: jax.Array
    quat: jax.Array
    rot: jax.Array
    com: jax.Array
    vel: jax.Array
    ang_vel: jax.Array


@pytree_dataclass
class Kinematics:
    """Forward-kinematics outputs (world frame).

    Attributes:
      xpos:     (n_body, 3) link origins [m]
      xmat:     (n_body, 3, 3) link rotations
      xipos:    (n_body, 3) centres of mass [m]
      xanchor:  (n_joint, 3) joint anchors [m]
      xaxis:    (n_joint, 3) joint axes
    """

    xpos: jax.Array
    xmat: jax.Array
    xipos: jax.Array
    xanchor: jax.Array
    xaxis: jax.Array


@pytree_dataclass
class Dynamics:
    """Terms of ``M q̈ = f`` at one state (explicit, as MuJoCo's ``mj_forward``).

    Attributes:
      qacc:           (n_v,) explicit generalized acceleration
      mass_matrix:    (n_v, n_v) incl. armature
      qfrc_bias:      (n_v,) Coriolis, centrifugal and gravity (MuJoCo sign)
      qfrc_passive:   (n_v,) springs and damping
      qfrc_actuator:  (n_v,) actuators
      qfrc_limit:     (n_v,) joint-limit penalty
      qfrc_applied:   (n_v,) external load f_ext
      kp:             (n_v,) −∂f/∂q of actuators + limits (diagonal)
      kv:             (n_v,) −∂f/∂q̇ of actuators + limits (diagonal)
    """

    qacc: jax.Array
    mass_matrix: jax.Array
    qfrc_bias: jax.Array
    qfrc_passive: jax.Array
    qfrc_actuator: jax.Array
    qfrc_limit: jax.Array
    qfrc_applied: jax.Array
    kp: jax.Array
    kv: jax.Array


# ----------------------------------------------------------------------------
# Static topology tables (numpy, cached per topology)
# ----------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class _Topo:
    dof_body: np.ndarray  # (n_v,)
    dof_joint: np.ndarray  # (n_v,)
    anc: np.ndarray  # (n_body, n_body) anc[b, k]: k ancestor-or-self of b
    body_dof: np.ndarray  # (n_body, n_v): dof's body ancestor-or-self of b
    m_upper: np.ndarray  # (n_v, n_v) [j, i]: body(j) anc-or-self of body(i)
    m_strict: np.ndarray  # (n_v, n_v) [j, i]: body(j) strict ancestor of body(i)
    vel_before: np.ndarray  # (n_v, n_v) [i, j]: dof j moves the frame of dof i
    same_tree: np.ndarray  # (n_body, n_body)
    root: np.ndarray  # (n_body,)
    body_joints: tuple  # per link: tuple of joint ids


@functools.lru_cache(maxsize=64)
def _topo(body_parent: tuple, jnt_type: tuple, jnt_body: tuple, jnt_dofadr: tuple) -> _Topo:
    nb, nj = len(body_parent), len(jnt_type)
    nv = sum(JOINT_NV[t] for t in jnt_type)
    dof_body = np.zeros(nv, int)
    dof_joint = np.zeros(nv, int)
    dof_local = np.zeros(nv, int)
    for j in range(nj):
        for k in range(JOINT_NV[jnt_type[j]]):
            dof_body[jnt_dofadr[j] + k] = jnt_body[j]
            dof_joint[jnt_dofadr[j] + k] = j
            dof_local[jnt_dofadr[j] + k] = k
    anc = np.zeros((nb, nb), bool)
    root = np.zeros(nb, int)
    for b in range(nb):
        k = b
        while k >= 0:
            anc[b, k] = True
            root[b] = k
            k = body_parent[k]
    body_dof = anc[:, dof_body]
    m_upper = anc[dof_body][:, dof_body].T
    m_strict = m_upper & (dof_body[:, None] != dof_body[None, :])
    vel_before = np.zeros((nv, nv), bool)
    for i in range(nv):
        for j in range(nv):
            bi, bj = dof_body[i], dof_body[j]
            if bi != bj:
                vel_before[i, j] = anc[bi, bj]
            elif dof_joint[j] < dof_joint[i]:
                vel_before[i, j] = True
            elif dof_joint[j] == dof_joint[i] and jnt_type[dof_joint[i]] == FREE:
                vel_before[i, j] = dof_local[j] < 3 <= dof_local[i]
    same_tree = root[:, None] == root[None, :]
    body_joints = tuple(tuple(j for j in range(nj) if jnt_body[j] == b) for b in range(nb))
    return _Topo(dof_body, dof_joint, anc, body_dof, m_upper, m_strict, vel_before, same_tree, root, body_joints)


def _topology(model: ArticulatedModel) -> _Topo:
    return _topo(model.body_parent, model.jnt_type, model.jnt_body, model.jnt_dofadr)


# ----------------------------------------------------------------------------
# Small rotation helpers (quaternions are (w, x, y, z))
# ----------------------------------------------------------------------------


def _np_quat_to_mat(q):
    w, x, y, z = q
    return np.array(
        [
            [w * w + x * x - y * y - z * z, 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), w * w - x * x + y * y - z * z, 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z],
        ]
    )


def _quadratic_form_coefficients():
    """(4, 4, 3, 3) Q with R(q)_ij = Σ_ab Q_abij q_a q_b."""
    e = np.eye(4)
    q = np.zeros((4, 4, 3, 3))
    for a in range(4):
        q[a, a] = _np_quat_to_mat(e[a])
    for a in range(4):
        for b in range(a + 1, 4):
            q[a, b] = q[b, a] = 0.5 * (_np_quat_to_mat(e[a] + e[b]) - q[a, a] - q[b, b])
    return q


_QUAT_TO_MAT = _quadratic_form_coefficients()
_LEVI_CIVITA = np.zeros((3, 3, 3))
for _i, _j, _k in ((0, 1, 2), (1, 2, 0), (2, 0, 1)):
    _LEVI_CIVITA[_i, _j, _k], _LEVI_CIVITA[_i, _k, _j] = 1.0, -1.0


def _quat_to_mat(q):
    """Rotation matrices (..., 3, 3) of quaternions (..., 4) (unit or not:
    the quadratic form, as MuJoCo's ``mju_quat2Mat`` on a unit quaternion)."""
    c = jnp.asarray(_QUAT_TO_MAT, q.dtype)
    qq = (q[..., :, None] * q[..., None, :]).reshape(q.shape[:-1] + (16, 1, 1))
    return jnp.sum(c.reshape(16, 3, 3) * qq, axis=-3)


def _normalize4(q):
    return q / jnp.sqrt(jnp.sum(q * q, axis=-1, keepdims=True))


def _roll3(a, k):
    """``a[..., [(i + k) % 3 for i in range(3)]]`` as slices (fusible; no
    gather or scatter in the gradient)."""
    return jnp.concatenate([a[..., k:], a[..., :k]], -1)


def _cross(a, b):
    """Cross product, elementwise (fuses with its neighbours on XLA:CPU)."""
    return _roll3(a, 1) * _roll3(b, 2) - _roll3(a, 2) * _roll3(b, 1)


def _skew(r):
    """(..., 3, 3) matrices with ``skew(r) @ v = r × v``."""
    z = jnp.zeros_like(r[..., :1])
    x, y, w = r[..., 0:1], r[..., 1:2], r[..., 2:3]
    rows = [jnp.concatenate(c, -1) for c in ((z, -w, y), (w, z, -x), (-y, x, z))]
    return jnp.stack(rows, -2)


def _quat_mul(a, b):
    aw, av = a[..., :1], a[..., 1:]
    bw, bv = b[..., :1], b[..., 1:]
    return jnp.concatenate([aw * bw - jnp.sum(av * bv, -1, keepdims=True), aw * bv + bw * av + _cross(av, bv)], -1)


def _quat_exp(w):
    """Unit quaternion of the rotation vector ``w`` (gradient-safe at 0)."""
    th2 = jnp.sum(w * w, axis=-1)
    small = th2 < 1e-8
    th2s = jnp.where(small, 1.0, th2)
    th = jnp.sqrt(th2s)
    sinc_half = jnp.where(small, 0.5 - th2 / 48.0, jnp.sin(0.5 * th) / th)
    cos_half = jnp.where(small, 1.0 - th2 / 8.0, jnp.cos(0.5 * th))
    return jnp.concatenate([cos_half[..., None], sinc_half[..., None] * w], axis=-1)


def _cross_motion(v, u):
    """Spatial motion cross product ``v × u`` (both ``[ang; lin]``)."""
    w, vl = v[..., :3], v[..., 3:]
    return jnp.concatenate([_cross(w, u[..., :3]), _cross(w, u[..., 3:]) + _cross(vl, u[..., :3])], -1)


def _cross_force(v, f):
    """Spatial force cross product ``v ×* f``."""
    w, vl = v[..., :3], v[..., 3:]
    return jnp.concatenate([_cross(w, f[..., :3]) + _cross(vl, f[..., 3:]), _cross(w, f[..., 3:])], -1)


def _mat_to_quat(r):
    """Unit quaternions (w, x, y, z) of rotation matrices ``(..., 3, 3)``
    (Shepperd's method, branch-free; ``w ≥ 0`` where it is the largest)."""
    t = r[..., 0, 0] + r[..., 1, 1] + r[..., 2, 2]
    d = jnp.stack([t, r[..., 0, 0], r[..., 1, 1], r[..., 2, 2]], -1)
    k = jnp.argmax(d, axis=-1)
    s = jnp.sqrt(jnp.maximum(1.0 + 2.0 * jnp.max(d, -1) - t, 1e-12))  # 4 |q_k|·... ≥ 1
    w = jnp.stack(
        [
            jnp.stack([s * s, r[..., 2, 1] - r[..., 1, 2], r[..., 0, 2] - r[..., 2, 0], r[..., 1, 0] - r[..., 0, 1]], -1),
            jnp.stack([r[..., 2, 1] - r[..., 1, 2], s * s, r[..., 0, 1] + r[..., 1, 0], r[..., 0, 2] + r[..., 2, 0]], -1),
            jnp.stack([r[..., 0, 2] - r[..., 2, 0], r[..., 0, 1] + r[..., 1, 0], s * s, r[..., 1, 2] + r[..., 2, 1]], -1),
            jnp.stack([r[..., 1, 0] - r[..., 0, 1], r[..., 0, 2] + r[..., 2, 0], r[..., 1, 2] + r[..., 2, 1], s * s], -1),
        ],
        -2,
    )
    q = jnp.take_along_axis(w, k[..., None, None], axis=-2)[..., 0, :] / (2.0 * s[..., None])
    return q * jnp.where(q[..., :1] < 0, -1.0, 1.0)


def _is_range(idx):
    return idx.size > 0 and np.array_equal(idx, np.arange(idx[0], idx[0] + idx.size))


def _onehot(idx, n, dtype):
    sel = np.zeros((idx.size, n))
    sel[np.arange(idx.size), idx] = 1.0
    return jnp.asarray(sel, dtype)


@functools.partial(jax.custom_jvp, nondiff_argnums=(1,))
def _gather_rows(x, idx):
    return x[np.asarray(idx, int)]


@_gather_rows.defjvp
def _gather_rows_jvp(idx, primals, tangents):
    (x,), (t,) = primals, tangents
    sel = _onehot(np.asarray(idx, int), x.shape[0], t.dtype)
    return _gather_rows(x, idx), _lin(sel, t)


def _take(x, idx):
    """``x[idx]`` along axis 0 for a static index array (any shape).

    A static slice when contiguous, else a gather whose tangent (and so its
    transpose, the reverse-mode gradient) is a contraction with a constant
    one-hot matrix: the gather fuses into the forward kernels and the
    gradient has no scatter (XLA:CPU compiles scatters into slow loops).
    """
    idx = np.asarray(idx, int)
    flat = idx.reshape(-1)
    if flat.size == 0:
        return jnp.zeros(idx.shape + x.shape[1:], x.dtype)
    if _is_range(flat):
        out = x[flat[0] : flat[0] + flat.size]
    else:
        out = _gather_rows(x, tuple(int(i) for i in flat))
    return out.reshape(idx.shape + x.shape[1:])


def _put(n, idx, vals):
    """(n, ...) zeros with ``vals`` added at the static rows ``idx`` (the
    transpose of :func:`_take`)."""
    idx = np.asarray(idx, int).reshape(-1)
    if idx.size == n and np.array_equal(idx, np.arange(n)):
        return vals
    sel = np.zeros((idx.size, n))
    sel[np.arange(idx.size), idx] = 1.0
    return _lin(sel.T, vals)


def _diag(a):
    """Diagonal of a square matrix (no gather)."""
    return jnp.sum(a * jnp.eye(a.shape[-1], dtype=a.dtype), -1)


def _mm(a, b):
    """Batched small matmul ``a @ b`` as a broadcast multiply and a sum, which
    XLA:CPU fuses with its neighbours; a tiny ``dot`` is a kernel launch of
    its own and dominated the step time."""
    return jnp.sum(a[..., :, :, None] * b[..., None, :, :], axis=-2)


def _mv(a, v):
    """Batched ``a @ v`` (see :func:`_mm`)."""
    return jnp.sum(a * v[..., None, :], axis=-1)


def _lin(mat, x):
    """``mat @ x`` contracting ``x``'s leading axis with a constant matrix."""
    mat = jnp.asarray(mat, x.dtype)
    return jnp.sum(mat.reshape(mat.shape + (1,) * (x.ndim - 1)) * x[None], axis=1)


def _compose(a, b):
    """``a @ b`` for (..., 4, 4) transforms as broadcast multiply-adds, which
    XLA:CPU fuses (a chain of tiny dots is one kernel launch each)."""
    return sum(a[..., :, k : k + 1] * b[..., k : k + 1, :] for k in range(4))


def _homogeneous(rot, trans):
    """(..., 4, 4) rigid transforms from rotations (..., 3, 3) and translations (..., 3)."""
    top = jnp.concatenate([rot, trans[..., None]], -1)
    bottom = jnp.broadcast_to(jnp.eye(4, dtype=rot.dtype)[3], top.shape[:-2] + (1, 4))
    return jnp.concatenate([top, bottom], -2)


def _joint_transforms(model, q):
    """(n_joint, 4, 4) local transform of every joint at ``q``.

    Hinge and ball rotate about their anchor (``t = p − R p``), slide
    translates along its axis by ``q − qpos0``, free sets the pose ``q``.
    """
    p, dtype = model.params, model.dtype
    types = np.array(model.jnt_type)
    qa = np.array(model.jnt_qadr)
    eye = jnp.eye(3, dtype=dtype)
    hinge, slide = types == HINGE, types == SLIDE
    quat_j = (types == BALL) | (types == FREE)
    disp = jnp.where(hinge | slide, _take(q, qa) - _take(p.qpos0, qa), 0.0)
    angle = jnp.where(hinge, disp, 0.0)
    k = _skew(p.jnt_axis)
    rot = eye + jnp.sin(angle)[:, None, None] * k + (1.0 - jnp.cos(angle))[:, None, None] * _mm(k, k)
    if quat_j.any():
        off = np.where(types == FREE, 3, 0)
        idx = np.where(quat_j, qa + off, 0)[:, None] + np.arange(4)
        rq = _quat_to_mat(_normalize4(_take(q, idx)))
        rot = jnp.where(quat_j[:, None, None], rq, rot)
    trans = jnp.where(slide[:, None], p.jnt_axis * disp[:, None], p.jnt_pos - _mv(rot, p.jnt_pos))
    if (types == FREE).any():
        idx = np.where(types == FREE, qa, 0)[:, None] + np.arange(3)
        trans = jnp.where((types == FREE)[:, None], _take(q, idx), trans)
    return _homogeneous(rot, trans)


def kinematics(model: ArticulatedModel, q: jax.Array) -> Kinematics:
    """Forward kinematics (MuJoCo ``mj_kinematics`` conventions).

    Local transforms ``L_b = B_b J_b1 J_b2 …`` (link offset times its
    joints; a free joint replaces the offset) are formed for all links at
    once; only ``T_b = T_parent(b) L_b`` runs link by link.

    Args:
      model: the model.
      q: (n_q,) generalized positions.

    Returns:
      :class:`Kinematics` of every link and joint, world frame.
    """
    p, topo = model.params, _topology(model)
    dtype = model.dtype
    nb, nj = model.n_body, model.n_joint
    offset = _homogeneous(_quat_to_mat(_normalize4(p.body_quat)), p.body_pos)
    has_free = np.array([any(model.jnt_type[j] == FREE for j in topo.body_joints[b]) for b in range(nb)])
    if has_free.any():
        offset = jnp.where(has_free[:, None, None], jnp.eye(4, dtype=dtype), offset)
    pre = [None] * nj  # local frame of each link just before each of its joints
    local = offset
    if nj:
        jt = _joint_transforms(model, q)
        first = np.array([js[0] if js else 0 for js in topo.body_joints])
        has_joint = np.array([bool(js) for js in topo.body_joints])
        local = jnp.where(has_joint[:, None, None], _compose(offset, _take(jt, first)), offset)
    local = [local[b] for b in range(nb)]
    for b, js in enumerate(topo.body_joints):
        if js:
            pre[js[0]] = offset[b]
        for k in range(1, len(js)):  # several joints on one link: compose in order
            pre[js[k]] = local[b]
            local[b] = _compose(local[b], jt[js[k]])
    frames = []
    for b in range(nb):
        par = model.body_parent[b]
        frames.append(local[b] if par < 0 else _compose(frames[par], local[b]))
    world = jnp.stack(frames)
    xpos, xmat = world[:, :3, 3], world[:, :3, :3]
    xipos = xpos + _mv(xmat, p.body_ipos)
    if nj == 0:
        zero = jnp.zeros((0, 3), dtype)
        return Kinematics(xpos, xmat, xipos, zero, zero)
    jb = np.array(model.jnt_body)
    parent = np.array([model.body_parent[b] for b in jb])
    pre_local = jnp.stack(pre)
    parent_world = jnp.where((parent >= 0)[:, None, None], _take(world, np.maximum(parent, 0)), jnp.eye(4, dtype=dtype))
    pre_world = _compose(parent_world, pre_local)
    xanchor = pre_world[:, :3, 3] + _mv(pre_world[:, :3, :3], p.jnt_pos)
    xaxis = _mv(pre_world[:, :3, :3], p.jnt_axis)
    is_free = np.array(model.jnt_type) == FREE
    if is_free.any():
        xanchor = jnp.where(is_free[:, None], _take(xpos, jb), xanchor)
    return Kinematics(xpos, xmat, xipos, xanchor, xaxis)


def _tree_com(model, kin):
    """(n_body, 3) centre of mass of each link's kinematic tree."""
    topo = _topology(model)
    m = model.params.body_mass
    same = topo.same_tree.astype(float)
    mass = _lin(same, m)
    moment = _lin(same, m[:, None] * kin.xipos)
    root_pos = _take(kin.xpos, topo.root)
    pos_mass = mass > 0
    return jnp.where(pos_mass[:, None], moment / jnp.where(pos_mass, mass, 1.0)[:, None], root_pos)


def _com_inertia(model, kin, c):
    """(n_body, 6, 6) spatial inertias about the tree COM ``c``, world axes."""
    p = model.params
    m = p.body_mass
    i_com = _mm(_mm(kin.xmat, p.body_inertia), jnp.swapaxes(kin.xmat, -1, -2))
    r = kin.xipos - c
    rx = _skew(r)
    top_left = i_com - m[:, None, None] * _mm(rx, rx)
    top_right = m[:, None, None] * rx
    eye = jnp.broadcast_to(jnp.eye(3, dtype=m.dtype), rx.shape) * m[:, None, None]
    return jnp.concatenate(
        [jnp.concatenate([top_left, top_right], -1), jnp.concatenate([-top_right, eye], -1)], -2
    )


@functools.lru_cache(maxsize=64)
def _cdof_tables(jnt_type: tuple, jnt_body: tuple, n_body: int):
    """Static per-DoF selectors: source axis index into
    ``[xaxis (n_joint), link axes (3 n_body), world axes (3)]`` and whether
    the DoF rotates."""
    nj = len(jnt_type)
    src, rot, joint = [], [], []
    for j, t in enumerate(jnt_type):
        b = jnt_body[j]
        if t == FREE:
            src += [nj + 3 * n_body + k for k in range(3)]
            rot += [False] * 3
            joint += [j] * 3
        if t in (FREE, BALL):
            src += [nj + 3 * b + k for k in range(3)]
            rot += [True] * 3
            joint += [j] * 3
        elif t in (HINGE, SLIDE):
            src.append(j)
            rot.append(t == HINGE)
            joint.append(j)
    return np.array(src, int), np.array(rot, bool), np.array(joint, int)


def _cdof(model, kin, c):
    """(n_v, 6) motion of each DoF ``[ang; lin]`` about its tree COM."""
    dtype = model.dtype
    if model.n_v == 0:
        return jnp.zeros((0, 6), dtype)
    src, rot, joint = _cdof_tables(model.jnt_type, model.jnt_body, model.n_body)
    link_axes = jnp.swapaxes(kin.xmat, -1, -2).reshape(-1, 3)  # row 3b+k: axis k of link b
    table = jnp.concatenate([kin.xaxis, link_axes, jnp.eye(3, dtype=dtype)])
    axis = _take(table, src)
    dof_body = _topology(model).dof_body
    off = _take(c, dof_body) - _take(kin.xanchor, joint)
    ang = jnp.where(rot[:, None], axis, 0.0)
    lin = jnp.where(rot[:, None], _cross(axis, off), axis)
    return jnp.concatenate([ang, lin], -1)


# ----------------------------------------------------------------------------
# Generalized forces
# ----------------------------------------------------------------------------


def _one_dof_joints(model):
    """Static (joint ids, qpos addresses, dof addresses) of hinge/slide joints."""
    one = [j for j, t in enumerate(model.jnt_type) if t in (HINGE, SLIDE)]
    return (
        np.array(one, int),
        np.array([model.jnt_qadr[j] for j in one], int),
        np.array([model.jnt_dofadr[j] for j in one], int),
    )


def passive_force(model: ArticulatedModel, q: jax.Array, qd: jax.Array) -> jax.Array:
    """(n_v,) joint springs and viscous damping (MuJoCo ``qfrc_passive``)."""
    p = model.params
    f = -p.dof_damping * qd
    j, qa, da = _one_dof_joints(model)
    if j.size:
        spring = -_take(p.jnt_stiffness, j) * (_take(q, qa) - _take(p.qpos_spring, qa))
        f = f + _put(model.n_v, da, spring)
    return f


def _soft_relu(x, w):
    """C¹ one-sided penalty: 0 (x ≤ 0), x²/2w (0 < x < w), x − w/2 (x ≥ w)."""
    xc = jnp.clip(x, 0.0, w)
    return jnp.where(x >= w, x - 0.5 * w, 0.5 * xc * xc / w)


def limit_stiffness(model: ArticulatedModel, mass_diag: jax.Array):
    """(k, d) per joint: ``k = M_jj/τ² + k_abs``, ``d = 2 ζ M_jj/τ + d_abs``.

    With the diagonal inertia ``M_jj`` of the joint's DoF the penalty is a
    critically damped (ζ = 1) spring of time constant τ whatever the link
    masses, like MuJoCo's ``solref``.
    """
    p = model.params
    m_j = _take(mass_diag, np.array(model.jnt_dofadr, int))
    tau, zeta = p.jnt_limit_timeconst, p.jnt_limit_dampratio
    return m_j / (tau * tau) + p.jnt_limit_stiffness, 2.0 * zeta * m_j / tau + p.jnt_limit_damping


def limit_force(model: ArticulatedModel, q: jax.Array, qd: jax.Array, mass_diag: jax.Array):
    """Smooth one-sided joint-limit penalty.

    Per limited hinge/slide joint with penetration ``x`` beyond either limit,
    ``f = −k s(x) − d g(x) q̇`` (sign towards the interior), with the C¹
    ramp ``s`` of :func:`_soft_relu` of width ``w`` and its derivative
    ``g = clip(x/w, 0, 1)``; ``k, d`` from :func:`limit_stiffness`.  The
    gradient is finite everywhere.  At rest against a limit under a
    generalized force ``F`` the penetration is ``F/k + w/2``.

    Args:
      mass_diag: (n_v,) diagonal of the mass matrix at ``q``.

    Returns:
      (qfrc (n_v,), kp (n_v,), kv (n_v,)): force and its local stiffness
      ``−∂f/∂q`` and damping ``−∂f/∂q̇`` (used by ``implicit_pd``).
    """
    p, dtype = model.params, model.dtype
    lim = [j for j in range(model.n_joint) if model.jnt_limited[j]]
    zero = jnp.zeros(model.n_v, dtype)
    if not lim:
        return zero, zero, zero
    j = np.array(lim)
    qa = np.array([model.jnt_qadr[i] for i in lim])
    da = np.array([model.jnt_dofadr[i] for i in lim])
    k_all, d_all = limit_stiffness(model, mass_diag)
    k, d, w = _take(k_all, j), _take(d_all, j), _take(p.jnt_limit_width, j)
    rng, qj = _take(p.jnt_range, j), _take(q, qa)
    x_hi = qj - rng[:, 1]
    x_lo = rng[:, 0] - qj
    g = jnp.clip(x_hi / w, 0.0, 1.0) + jnp.clip(x_lo / w, 0.0, 1.0)
    f = -k * _soft_relu(x_hi, w) + k * _soft_relu(x_lo, w) - d * g * _take(qd, da)
    n = model.n_v
    return _put(n, da, f), _put(n, da, k * g), _put(n, da, d * g)


def actuator_force(model: ArticulatedModel, q: jax.Array, qd: jax.Array, action: jax.Array):
    """Actuator generalized forces (MuJoCo affine gain/bias, joint transmission).

    Returns:
      (qfrc (n_v,), kp (n_v,), kv (n_v,)): force, ``−∂f/∂q`` and ``−∂f/∂q̇``
      (zero where the force is clamped by its force range).
    """
    p, dtype = model.params, model.dtype
    zero = jnp.zeros(model.n_v, dtype)
    if model.n_u == 0:
        return zero, zero, zero
    dof = np.array(model.actuator_dof)
    dof_to_q = {model.jnt_dofadr[j]: model.jnt_qadr[j] for j in range(model.n_joint)}
    qadr = np.array([dof_to_q[d] for d in dof], int)
    gear = p.actuator_gear
    length, vel = gear * _take(q, qadr), gear * _take(qd, dof)
    u = action
    cl = np.array(model.actuator_ctrllimited)
    if cl.any():
        lo, hi = p.actuator_ctrlrange[:, 0], p.actuator_ctrlrange[:, 1]
        u = jnp.where(cl, jnp.clip(u, lo, hi), u)
    gn, bs = p.actuator_gain, p.actuator_bias
    gain = gn[:, 0] + gn[:, 1] * length + gn[:, 2] * vel
    force = gain * u + bs[:, 0] + bs[:, 1] * length + bs[:, 2] * vel
    dfdl = gn[:, 1] * u + bs[:, 1]
    dfdv = gn[:, 2] * u + bs[:, 2]
    fl = np.array(model.actuator_forcelimited)
    if fl.any():
        lo, hi = p.actuator_forcerange[:, 0], p.actuator_forcerange[:, 1]
        inside = (force > lo) & (force < hi)
        force = jnp.where(fl, jnp.clip(force, lo, hi), force)
        dfdl = jnp.where(fl & ~inside, 0.0, dfdl)
        dfdv = jnp.where(fl & ~inside, 0.0, dfdv)
    n = model.n_v
    return _put(n, dof, gear * force), _put(n, dof, -gear * gear * dfdl), _put(n, dof, -gear * gear * dfdv)


# ----------------------------------------------------------------------------
# Dynamics
# ----------------------------------------------------------------------------


def _check_inputs(model, action, f_ext):
    dtype = model.dtype
    if action is None:
        action = jnp.zeros((model.n_u,), dtype)
    elif jnp.shape(action) != (model.n_u,):
        raise ValueError(f"action: expected shape ({model.n_u},), got {jnp.shape(action)}")
    if f_ext is not None and jnp.shape(f_ext) != (model.n_body, 6):
        raise ValueError(f"f_ext: expected shape ({model.n_body}, 6), got {jnp.shape(f_ext)}")
    return action, f_ext


def _check_state(model, state):
    if jnp.shape(state.q) != (model.n_q,):
        raise ValueError(f"state.q: expected shape ({model.n_q},), got {jnp.shape(state.q)}")
    if jnp.shape(state.qd) != (model.n_v,):
        raise ValueError(f"state.qd: expected shape ({model.n_v},), got {jnp.shape(state.qd)}")


def _rigid_terms(model, kin, qd, f_ext):
    """Mass matrix, ``qfrc_bias`` and ``qfrc_applied`` (dense CRBA + RNEA)."""
    p, topo = model.params, _topology(model)
    dtype = model.dtype
    c = _tree_com(model, kin)
    cinert = _com_inertia(model, kin, c)
    cdof = _cdof(model, kin, c)
    dof_body = topo.dof_body
    # composite-rigid-body mass matrix
    subtree = topo.anc.T.astype(float)  # [k, b]: b in subtree of k
    crb = _lin(subtree, cinert)
    f_dof = _mv(_take(crb, dof_body), cdof)
    g = jnp.sum(cdof[:, None, :] * f_dof[None, :, :], -1)  # [j, i] = cdof_j · crb(body i) cdof_i
    mass = jnp.where(topo.m_upper, g, 0.0) + jnp.where(topo.m_strict, g, 0.0).T
    mass = mass + jnp.eye(model.n_v, dtype=dtype) * p.dof_armature
    # recursive Newton–Euler (dense over ancestors)
    vdof = cdof * qd[:, None]
    body_dof = topo.body_dof.astype(float)
    cvel = _lin(body_dof, vdof)
    cdof_dot = _cross_motion(_lin(topo.vel_before.astype(float), vdof), cdof)
    grav = jnp.concatenate([jnp.zeros(3, dtype), -p.gravity])
    cacc = grav + _lin(body_dof, cdof_dot * qd[:, None])
    iv = _mv(cinert, cvel)
    cfrc = _mv(cinert, cacc) + _cross_force(cvel, iv)
    qfrc_bias = jnp.sum(cdof * _take(_lin(subtree, cfrc), dof_body), axis=-1)
    if f_ext is None:
        return mass, qfrc_bias, jnp.zeros_like(qfrc_bias)
    force, torque = f_ext[:, :3], f_ext[:, 3:]
    fext = jnp.concatenate([torque + _cross(kin.xipos - c, force), force], -1)
    qfrc_applied = jnp.sum(cdof * _take(_lin(subtree, fext), dof_body), axis=-1)
    return mass, qfrc_bias, qfrc_applied


def mass_matrix(model: ArticulatedModel, q: jax.Array) -> jax.Array:
    """(n_v, n_v) joint-space inertia incl. armature (MuJoCo ``mj_fullM``)."""
    return _rigid_terms(model, kinematics(model, q), jnp.zeros(model.n_v, model.dtype), None)[0]


def dynamics(
    model: ArticulatedModel,
    state: ArticulatedState,
    action: jax.Array | None = None,
    f_ext: jax.Array | None = None,
) -> Dynamics:
    """All force terms and the explicit ``q̈`` at ``state`` (MuJoCo ``mj_forward``).

    Args:
      model: the model.
      state: positions and velocities.
      action: (n_u,) actuator controls (None: zeros).
      f_ext: (n_body, 6) ``[force N, torque N·m about the COM]`` per link,
        world frame (MuJoCo ``xfrc_applied``; None: zeros).

    Returns:
      :class:`Dynamics`.
    """
    _check_state(model, state)
    action, f_ext = _check_inputs(model, action, f_ext)
    q, qd = state.q, state.qd
    kin = kinematics(model, q)
    mass, bias, applied = _rigid_terms(model, kin, qd, f_ext)
    passive = passive_force(model, q, qd)
    act, kp_a, kv_a = actuator_force(model, q, qd, action)
    lim, kp_l, kv_l = limit_force(model, q, qd, _diag(mass))
    total = passive + act + lim + applied - bias
    qacc = _solve(mass, total)
    return Dynamics(
        qacc=qacc,
        mass_matrix=mass,
        qfrc_bias=bias,
        qfrc_passive=passive,
        qfrc_actuator=act,
        qfrc_limit=lim,
        qfrc_applied=applied,
        kp=kp_a + kp_l,
        kv=kv_a + kv_l,
    )


def _solve(a, b):
    if a.shape[0] == 0:
        return b
    chol = jnp.linalg.cholesky(a)
    return jax.scipy.linalg.cho_solve((chol, True), b)


def integrate_pos(model: ArticulatedModel, q: jax.Array, qd: jax.Array, dt) -> jax.Array:
    """``q ⊕ dt q̇``: additive for hinge/slide and free position, exponential
    map in the link frame for quaternions (MuJoCo ``mj_integratePos``)."""
    pieces = []
    for j in np.argsort(model.jnt_qadr):
        t, a, d = model.jnt_type[j], model.jnt_qadr[j], model.jnt_dofadr[j]
        if t in (HINGE, SLIDE):
            pieces.append(q[a : a + 1] + dt * qd[d : d + 1])
            continue
        if t == FREE:
            pieces.append(q[a : a + 3] + dt * qd[d : d + 3])
            a, d = a + 3, d + 3
        quat = _quat_mul(_normalize4(q[a : a + 4]), _quat_exp(dt * qd[d : d + 3]))
        pieces.append(_normalize4(quat))
    return jnp.concatenate(pieces) if pieces else q


def step_with_info(
    model: ArticulatedModel,
    state: ArticulatedState,
    action: jax.Array | None = None,
    f_ext: jax.Array | None = None,
) -> tuple[ArticulatedState, Dynamics]:
    """:func:`step` plus the :class:`Dynamics` terms at the start of the step.

    ``Dynamics.qacc`` is the explicit acceleration (MuJoCo's ``qacc``); the
    step itself uses the integrator's (semi-)implicit solve.
    """
    p = model.params
    dt = p.dt
    dyn = dynamics(model, state, action, f_ext)
    mass = dyn.mass_matrix
    eye = jnp.eye(model.n_v, dtype=model.dtype)
    force = dyn.qfrc_passive + dyn.qfrc_actuator + dyn.qfrc_limit - dyn.qfrc_bias + dyn.qfrc_applied
    if model.integrator == "euler":
        qacc = _solve(mass + eye * (dt * p.dof_damping), force)
    elif model.integrator == "implicit_pd":
        kp, kv = dyn.kp, dyn.kv
        h = mass + eye * (dt * (p.dof_damping + kv) + dt * dt * kp)
        qacc = _solve(h, force - dt * kp * state.qd)
    else:
        qacc = dyn.qacc
    qd = state.qd + dt * qacc
    return ArticulatedState(q=integrate_pos(model, state.q, qd, dt), qd=qd), dyn


def step(
    model: ArticulatedModel,
    state: ArticulatedState,
    action: jax.Array | None = None,
    f_ext: jax.Array | None = None,
) -> ArticulatedState:
    """Advance one time step ``model.params.dt`` (semi-implicit Euler).

    Args:
      model: the model.
      state: current state.
      action: (n_u,) actuator controls, one per actuator: a motor's force or
        torque [N or N·m], a position servo's target [m or rad], a velocity
        servo's target [m/s or rad/s] (None: zeros).
      f_ext: (n_body, 6) external load per link, world frame, ``[force (N)
        acting at the COM, torque (N·m) about the COM]`` (None: zeros).  Loads
        given at a geom's collider position (contact reactions) convert with
        :func:`geom_wrenches_to_f_ext`.

    Returns:
      The next :class:`ArticulatedState`.

    Raises:
      ValueError: action, f_ext or state with the wrong shape.
    """
    return step_with_info(model, state, action, f_ext)[0]


def _rollout_length(actions, f_ext, n_steps):
    lengths = {name: jnp.shape(x)[0] for name, x in (("actions", actions), ("f_ext", f_ext)) if x is not None}
    if n_steps is None:
        if not lengths:
            raise ValueError("n_steps: required when actions and f_ext are both None")
        n_steps = next(iter(lengths.values()))
    for name, t in lengths.items():
        if t != n_steps:
            raise ValueError(f"{name}: leading axis {t} differs from n_steps {n_steps} ({lengths})")
    return int(n_steps)


def rollout(
    model: ArticulatedModel,
    state: ArticulatedState,
    actions: jax.Array | None = None,
    f_ext: jax.Array | None = None,
    n_steps: int | None = None,
    *,
    checkpoint="none",
    observe=None,
):
    """:func:`step` scanned over ``T`` steps (not jitted: callers jit).

    Args:
      model: the model.
      state: initial state.
      actions: (T, n_u) controls per step, or None (zeros).
      f_ext: (T, n_body, 6) external loads per step (see :func:`step`), or None.
      n_steps: T; defaults to the leading axis of ``actions``/``f_ext``.
      checkpoint: gradient-checkpoint policy of
        :func:`softmac_jax.scan.checkpointed_scan`: "none", "step", an int K
        or "sqrt".
      observe: ``observe(state) -> pytree`` recorded after every step (e.g.
        ``lambda s: s`` for the whole trajectory); None records nothing.

    Returns:
      (final state, observations stacked with a leading (T,) axis, or None).

    Raises:
      ValueError: inconsistent lengths, or n_steps missing with no inputs.
    """
    n = _rollout_length(actions, f_ext, n_steps)

    def body(s, xs):
        a, f = xs
        s = step(model, s, a, f)
        return s, (None if observe is None else observe(s))

    return checkpointed_scan(body, state, (actions, f_ext), n, checkpoint)


# ----------------------------------------------------------------------------
# Outputs for coupling and diagnostics
# ----------------------------------------------------------------------------


def link_states(model: ArticulatedModel, state: ArticulatedState) -> LinkStates:
    """World-frame pose and velocity of every link at ``state``.

    Call it on the state returned by :func:`step`: these are the poses and
    velocities MPM holds constant during its next substeps.
    """
    _check_state(model, state)
    topo = _topology(model)
    kin = kinematics(model, state.q)
    c = _tree_com(model, kin)
    cdof = _cdof(model, kin, c)
    cvel = _lin(topo.body_dof.astype(float), cdof * state.qd[:, None])
    ang = cvel[:, :3]
    vel = cvel[:, 3:] + _cross(ang, kin.xipos - c)
    return LinkStates(pos=kin.xpos, quat=_mat_to_quat(kin.xmat), rot=kin.xmat, com=kin.xipos, vel=vel, ang_vel=ang)


def point_velocity(links: LinkStates, body, points: jax.Array) -> jax.Array:
    """Rigid velocity ``v_com + ω × (x − com)`` of world points on links.

    Args:
      links: :class:`LinkStates`.
      body: link index, int or integer array broadcastable to ``points[..., 0]``.
      points: (..., 3) world points [m].

    Returns:
      (..., 3) velocities [m/s].
    """
    return links.vel[body] + _cross(links.ang_vel[body], points - links.com[body])


# ----------------------------------------------------------------------------
# Collision geoms
# ----------------------------------------------------------------------------


def _link_frames(model, x):
    """(xpos, xmat, links or None) of every link from q, a state or LinkStates."""
    if isinstance(x, LinkStates):
        return x.pos, x.rot, x
    if isinstance(x, ArticulatedState):
        links = link_states(model, x)
        return links.pos, links.rot, links
    kin = kinematics(model, jnp.asarray(x, model.dtype))
    return kin.xpos, kin.xmat, None


def _as_links(model, state_or_links) -> LinkStates:
    if isinstance(state_or_links, LinkStates):
        return state_or_links
    if isinstance(state_or_links, ArticulatedState):
        return link_states(model, state_or_links)
    raise TypeError(f"state_or_links: expected ArticulatedState or LinkStates, got {type(state_or_links).__name__}")


def _geom_index(model):
    """Static (owning link clipped to >= 0, attached-to-a-link mask) per geom."""
    body = np.array(model.geom_body, int).reshape(-1)
    return np.maximum(body, 0), body >= 0


def _geom_world(model, xpos, xmat):
    """World origin (n_geom, 3) and rotation (n_geom, 3, 3) of every geom."""
    p = model.params
    b, attached = _geom_index(model)
    local = _quat_to_mat(_normalize4(p.geom_quat))
    lrot = _take(xmat, b)
    pos = jnp.where(attached[:, None], _take(xpos, b) + _mv(lrot, p.geom_pos), p.geom_pos)
    rot = jnp.where(attached[:, None, None], _mm(lrot, local), local)
    return pos, rot


def geom_poses(model: ArticulatedModel, q_or_state) -> tuple[jax.Array, jax.Array]:
    """World pose of every geom in MuJoCo's geom frame (``geom_xpos``, ``geom_xmat``).

    Args:
      model: the model.
      q_or_state: (n_q,) positions, an :class:`ArticulatedState` or
        :class:`LinkStates`.

    Returns:
      pos (n_geom, 3) geom origins [m] and rot (n_geom, 3, 3) geom-to-world
      rotations (columns: the geom's axes), world frame.  This is the geom
      frame, without the sdf shape-frame rotation of :func:`geom_states`.
    """
    dtype = model.dtype
    if model.n_geom == 0:
        return jnp.zeros((0, 3), dtype), jnp.zeros((0, 3, 3), dtype)
    xpos, xmat, _ = _link_frames(model, q_or_state)
    return _geom_world(model, xpos, xmat)


def geom_states(model: ArticulatedModel, state_or_links) -> tuple:
    """One :class:`softmac_jax.sdf.ColliderState` per geom (the contact input).

    * ``position``: the geom's world origin [m] (MuJoCo ``geom_xpos``), the
      collider's reference point;
    * ``orientation``: the sdf shape's body frame, ``q_geom ⊗ q_s`` with
      ``q_s`` = :data:`SHAPE_FRAME_QUAT` for the types in
      :data:`Z_AXIS_GEOM_TYPES` (the shape's +y axis/normal along the geom's
      +z), else identity;
    * ``velocity``: the velocity of the geom's origin [m/s], world frame;
    * ``angular_velocity``: the owning link's angular velocity [rad/s], world
      frame (zero for geoms fixed in the world).

    Args:
      model: the model.
      state_or_links: an :class:`ArticulatedState` or its :func:`link_states`
        (pass the same ``LinkStates`` to :func:`geom_wrenches_to_f_ext`).

    Returns:
      tuple of n_geom :class:`~softmac_jax.sdf.ColliderState`.
    """
    if model.n_geom == 0:
        return ()
    links = _as_links(model, state_or_links)
    p = model.params
    b, attached = _geom_index(model)
    pos, _ = _geom_world(model, links.pos, links.rot)
    fix = np.array([SHAPE_FRAME_QUAT if t in Z_AXIS_GEOM_TYPES else (1.0, 0.0, 0.0, 0.0) for t in model.geom_type])
    q_geom = _quat_mul(_normalize4(p.geom_quat), jnp.asarray(fix, p.geom_quat.dtype))
    quat = jnp.where(attached[:, None], _quat_mul(_take(links.quat, b), q_geom), q_geom)
    ang = jnp.where(attached[:, None], _take(links.ang_vel, b), 0.0)
    vel = _take(links.vel, b) + _cross(ang, pos - _take(links.com, b))
    vel = jnp.where(attached[:, None], vel, 0.0)
    return tuple(
        sdf.ColliderState(position=pos[i], orientation=quat[i], velocity=vel[i], angular_velocity=ang[i])
        for i in range(model.n_geom)
    )


def geom_colliders(
    model: ArticulatedModel, d_hat=sdf.DEFAULT_D_HAT, softness=sdf.DEFAULT_SOFTNESS
) -> tuple:
    """One :class:`softmac_jax.sdf.Collider` per geom: its shape and friction
    (``params.geom_friction``), with contact threshold ``d_hat`` [m] and
    softness ``softness`` [1/m] (scalars, the same for every geom)."""
    dtype = model.dtype
    return tuple(
        sdf.Collider.create(
            model.geom_shape[i],
            model.params.geom_friction[i],
            jnp.asarray(d_hat, dtype),
            jnp.asarray(softness, dtype),
        )
        for i in range(model.n_geom)
    )


def geom_wrenches_to_f_ext(model: ArticulatedModel, state_or_links, reactions) -> jax.Array:
    """Per-geom reactions → the per-link ``f_ext`` of :func:`step`.

    The one place where a torque moves between reference points: geom ``g``
    of link ``b`` with reaction ``[F_g, τ_g]`` (torque about the geom's
    collider position ``p_g``, :func:`geom_states`) adds ``F_g`` to the
    link's force and ``τ_g + (p_g − c_b) × F_g`` to its torque about the
    link's centre of mass ``c_b``.  Reactions on geoms fixed in the world are
    dropped (the world does not move).

    Args:
      model: the model.
      state_or_links: the :class:`ArticulatedState` or :class:`LinkStates`
        the geoms were posed with (:func:`geom_states`).
      reactions: n_geom entries of shape (6,) ``[force N, torque N·m]``,
        world frame (a tuple, as contact returns them, or an (n_geom, 6) array).

    Returns:
      (n_body, 6) ``[force N, torque N·m about the COM]`` per link, world frame.

    Raises:
      ValueError: wrong number or shape of reactions.
    """
    if isinstance(reactions, (tuple, list)):
        if len(reactions) != model.n_geom:
            raise ValueError(f"reactions: expected {model.n_geom} entries (one per geom), got {len(reactions)}")
        for i, r in enumerate(reactions):
            if jnp.shape(r) != (6,):
                raise ValueError(f"reactions[{i}]: expected shape (6,), got {jnp.shape(r)}")
        reactions = jnp.stack(reactions) if reactions else jnp.zeros((0, 6), model.dtype)
    r = jnp.asarray(reactions)
    if r.shape != (model.n_geom, 6):
        raise ValueError(f"reactions: expected shape ({model.n_geom}, 6), got {r.shape}")
    links = _as_links(model, state_or_links)
    if model.n_geom == 0:
        return jnp.zeros((model.n_body, 6), links.pos.dtype)
    b, attached = _geom_index(model)
    pos, _ = _geom_world(model, links.pos, links.rot)
    force = r[:, :3]
    torque = r[:, 3:] + _cross(pos - _take(links.com, b), force)
    sel = np.zeros((model.n_body, model.n_geom))
    sel[b[attached], np.flatnonzero(attached)] = 1.0
    return _lin(sel, jnp.concatenate([force, torque], -1))


def energy(model: ArticulatedModel, state: ArticulatedState):
    """(kinetic, potential) energy [J]: ``½ q̇ᵀ M q̇`` (incl. armature) and
    gravity plus joint springs."""
    mass = mass_matrix(model, state.q)
    kinetic = 0.5 * state.qd @ mass @ state.qd
    p = model.params
    kin = kinematics(model, state.q)
    potential = -jnp.sum(p.body_mass * (kin.xipos @ p.gravity))
    for j, t in enumerate(model.jnt_type):
        if t in (HINGE, SLIDE):
            a = model.jnt_qadr[j]
            potential = potential + 0.5 * p.jnt_stiffness[j] * (state.q[a] - p.qpos_spring[a]) ** 2
    return kinetic, potential


def init_state(model: ArticulatedModel, q=None, qd=None) -> ArticulatedState:
    """State at ``q`` (default ``qpos0``) and ``qd`` (default zeros)."""
    dtype = model.dtype
    q = model.params.qpos0 if q is None else jnp.asarray(q, dtype)
    qd = jnp.asarray(np.zeros(model.n_v) if qd is None else qd, dtype)
    state = ArticulatedState(q=q, qd=qd)
    _check_state(model, state)
    return state


def get_params(model: ArticulatedModel) -> ArticulatedParams:
    """The differentiable parameter pytree of ``model``."""
    return model.params


def apply_params(model: ArticulatedModel, params: ArticulatedParams) -> ArticulatedModel:
    """``model`` with its parameters replaced by ``params`` (same shapes, finite where concrete)."""
    check_finite_params(params)
    for f in dataclasses.fields(ArticulatedParams):
        a, b = getattr(model.params, f.name), getattr(params, f.name)
        if jnp.shape(a) != jnp.shape(b):
            raise ValueError(f"params.{f.name}: expected shape {jnp.shape(a)}, got {jnp.shape(b)}")
    return model.replace(params=params)


def cast(model: ArticulatedModel, dtype) -> ArticulatedModel:
    """``model`` with every parameter and geom shape size cast to ``dtype``."""
    to = functools.partial(jax.tree.map, lambda x: jnp.asarray(x, dtype))
    return model.replace(params=to(model.params), geom_shape=to(model.geom_shape))


def without_limits(model: ArticulatedModel) -> ArticulatedModel:
    """``model`` with every joint-limit penalty switched off (static change)."""
    return model.replace(jnt_limited=(False,) * model.n_joint)


def with_integrator(model: ArticulatedModel, integrator: str) -> ArticulatedModel:
    """``model`` with another integrator (see module docstring)."""
    if integrator not in INTEGRATORS:
        raise ValueError(f"integrator: expected one of {INTEGRATORS}, got {integrator!r}")
    return model.replace(integrator=integrator)


__all__ = [
    "FREE", "BALL", "SLIDE", "HINGE", "JOINT_TYPES", "JOINT_NQ", "JOINT_NV", "INTEGRATORS",
    "GEOM_TYPES", "Z_AXIS_GEOM_TYPES", "SHAPE_FRAME_QUAT",
    "ArticulatedParams", "ArticulatedModel", "ArticulatedState", "LinkStates", "Kinematics", "Dynamics",
    "kinematics", "mass_matrix", "dynamics", "passive_force", "actuator_force", "limit_force", "limit_stiffness",
    "integrate_pos", "step", "step_with_info", "rollout", "link_states", "point_velocity",
    "geom_poses", "geom_states", "geom_colliders", "geom_wrenches_to_f_ext", "energy", "init_state",
    "get_params", "apply_params", "cast", "without_limits", "with_integrator",
]
