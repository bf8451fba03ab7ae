"""Host-side model description and builder for :mod:`softmac_jax.articulated`.

Plain Python/numpy (nothing traced, no mujoco): :class:`BodySpec`,
:class:`JointSpec`, :class:`ActuatorSpec` and :class:`GeomSpec` describe
links, joints, actuators and collision geoms; :func:`build_model` validates
them and produces an :class:`~softmac_jax.articulated.ArticulatedModel`.
:mod:`softmac_jax.mjcf` fills the same specs from a compiled MuJoCo model.

Example (a pendulum with a capsule along its arm, y-up world)::

    from softmac_jax import articulated as art, articulated_build as ab

    arm = ab.BodySpec(
        name="arm", pos=(0, 1, 0), mass=1.0, inertia=(1e-2, 1e-3, 1e-2),
        ipos=(0, -0.25, 0), joints=[ab.JointSpec("hinge", axis=(0, 0, 1))],
        geoms=[ab.GeomSpec("capsule", size=(0.02, 0.25), pos=(0, -0.25, 0),
                           quat=(0.7071068, 0.7071068, 0, 0))],
    )
    model = ab.build_model([arm])
    state = art.step(model, art.init_state(model, q=[0.3]))
"""

from __future__ import annotations

import dataclasses
from typing import Sequence

from typing import Any

import jax.numpy as jnp
import numpy as np

from softmac_jax import sdf
from softmac_jax.articulated import (
    BALL,
    FREE,
    GEOM_TYPES,
    HINGE,
    INTEGRATORS,
    JOINT_NQ,
    JOINT_NV,
    JOINT_TYPES,
    SLIDE,
    ArticulatedModel,
    ArticulatedParams,
)

# ----------------------------------------------------------------------------
# Host-side specification (plain Python / numpy; no tracing)
# ----------------------------------------------------------------------------


@dataclasses.dataclass
class JointSpec:
    """One joint of a link (host-side description).

    Attributes:
      type:        "hinge", "slide", "ball" or "free".
      axis:        (3,) joint axis in the link frame (hinge, slide).
      pos:         (3,) anchor in the link frame [m] (hinge, slide, ball).
      range:       (2,) lower/upper limit [rad or m] (hinge, slide).
      limited:     whether the limit penalty is active.
      damping:     viscous damping per DoF [N·s/m or N·m·s/rad].
      armature:    rotor inertia added to the mass-matrix diagonal per DoF.
      stiffness:   joint spring [N/m or N·m/rad] (hinge, slide).
      springref:   spring rest position [m or rad] (hinge, slide).
      qpos0:       reference position (zero of hinge/slide displacement);
                   for free/ball the default pose (7,)/(4,).  None: MuJoCo's
                   default (0, or the link's own pose for a free joint).
      name:        optional name.
    """

    type: str = "hinge"
    axis: Sequence[float] = (0.0, 0.0, 1.0)
    pos: Sequence[float] = (0.0, 0.0, 0.0)
    range: Sequence[float] = (0.0, 0.0)
    limited: bool = False
    damping: float = 0.0
    armature: float = 0.0
    stiffness: float = 0.0
    springref: float = 0.0
    qpos0: Sequence[float] | float | None = None
    name: str = ""


@dataclasses.dataclass
class GeomSpec:
    """One collision geom of a link (host-side description).

    The geom frame is placed at ``pos``/``quat`` in the link frame.  Sizes
    follow MuJoCo's ``size`` convention for its types:

    ==========  =====================================  =================
    type        size                                   sdf shape
    ==========  =====================================  =================
    plane       (ignored; infinite)                    half-space z ≤ 0
    sphere      (radius,)                              sphere
    capsule     (radius, half-length), axis z          capsule
    cylinder    (radius, half-height), axis z          cylinder
    ellipsoid   (radius x, radius y, radius z)         ellipsoid
    box         (half x, half y, half z)               box
    mesh        (ignored; ``mesh`` gives the surface)  mesh SDF grid
    sdf         (ignored; ``shape`` is used as given)  ``shape``
    ==========  =====================================  =================

    For plane, capsule and cylinder the sdf shape (axis/normal +y) is rotated
    onto the geom's +z (:data:`~softmac_jax.articulated.SHAPE_FRAME_QUAT`);
    an "sdf" geom's shape uses the geom frame as its body frame.

    Attributes:
      type:      one of :data:`~softmac_jax.articulated.GEOM_TYPES`.
      size:      MuJoCo-style sizes [m] (see the table).
      pos:       (3,) geom origin in the link frame [m].
      quat:      (4,) geom orientation in the link frame (w, x, y, z).
      friction:  Coulomb friction coefficient μ ≥ 0.
      mesh:      ("mesh") (vertices (n, 3) [m] in the geom frame, faces (m, 3)).
      shape:     ("sdf") any :mod:`softmac_jax.sdf` 3D shape.
      name:      optional name.
    """

    type: str = "sphere"
    size: Sequence[float] = (0.05,)
    pos: Sequence[float] = (0.0, 0.0, 0.0)
    quat: Sequence[float] = (1.0, 0.0, 0.0, 0.0)
    friction: float = 1.0
    mesh: Any = None
    shape: Any = None
    name: str = ""


@dataclasses.dataclass
class BodySpec:
    """One link (host-side description).

    Attributes:
      name:     link name.
      parent:   index of the parent link in the list, -1 for the world.
      pos:      (3,) link frame origin in the parent frame [m].
      quat:     (4,) link frame orientation in the parent frame (w, x, y, z).
      mass:     [kg].
      inertia:  (3,) principal moments or (3, 3) tensor about the centre of
                mass, in the link frame [kg·m²].
      ipos:     (3,) centre of mass in the link frame [m].
      joints:   joints connecting the link to its parent (none: welded).
      geoms:    collision geoms fixed to the link.
    """

    name: str = ""
    parent: int = -1
    pos: Sequence[float] = (0.0, 0.0, 0.0)
    quat: Sequence[float] = (1.0, 0.0, 0.0, 0.0)
    mass: float = 1.0
    inertia: Sequence = (1.0, 1.0, 1.0)
    ipos: Sequence[float] = (0.0, 0.0, 0.0)
    joints: Sequence[JointSpec] = ()
    geoms: Sequence[GeomSpec] = ()


@dataclasses.dataclass
class ActuatorSpec:
    """One actuator on a hinge or slide joint, MuJoCo's affine form.

    ``l = gear q``, ``l̇ = gear q̇``,
    ``f = (gain[0] + gain[1] l + gain[2] l̇) u + bias[0] + bias[1] l + bias[2] l̇``,
    generalized force ``gear f``.  Use :func:`motor`, :func:`position_servo`,
    :func:`velocity_servo` for the common kinds.

    Attributes:
      joint:       name or index of the driven joint.
      gear:        transmission ratio.
      gain:        (3,) gain parameters.
      bias:        (3,) bias parameters.
      ctrlrange:   (2,) control clamp, used if ``ctrllimited``.
      forcerange:  (2,) force clamp [N or N·m], used if ``forcelimited``.
      name:        optional name.
    """

    joint: str | int = 0
    gear: float = 1.0
    gain: Sequence[float] = (1.0, 0.0, 0.0)
    bias: Sequence[float] = (0.0, 0.0, 0.0)
    ctrllimited: bool = False
    ctrlrange: Sequence[float] = (0.0, 0.0)
    forcelimited: bool = False
    forcerange: Sequence[float] = (0.0, 0.0)
    name: str = ""


def motor(joint, gear=1.0, **kw) -> ActuatorSpec:
    """Direct force/torque actuator: ``f = u``."""
    return ActuatorSpec(joint=joint, gear=gear, gain=(1.0, 0.0, 0.0), bias=(0.0, 0.0, 0.0), **kw)


def position_servo(joint, kp, kv=0.0, **kw) -> ActuatorSpec:
    """PD servo to target ``u``: ``f = kp (u − l) − kv l̇``."""
    return ActuatorSpec(joint=joint, gain=(kp, 0.0, 0.0), bias=(0.0, -kp, -kv), **kw)


def velocity_servo(joint, kv, **kw) -> ActuatorSpec:
    """Velocity servo to target ``u``: ``f = kv (u − l̇)``."""
    return ActuatorSpec(joint=joint, gain=(kv, 0.0, 0.0), bias=(0.0, 0.0, -kv), **kw)


# ----------------------------------------------------------------------------
# Builder
# ----------------------------------------------------------------------------


def _inertia_matrix(inertia, name):
    a = np.asarray(inertia, np.float64)
    if a.shape == (3,):
        a = np.diag(a)
    elif a.shape == (6,):  # MuJoCo fullinertia order xx yy zz xy xz yz
        xx, yy, zz, xy, xz, yz = a
        a = np.array([[xx, xy, xz], [xy, yy, yz], [xz, yz, zz]])
    if a.shape != (3, 3):
        raise ValueError(f"body {name!r}: inertia must have shape (3,), (6,) or (3, 3), got {a.shape}")
    return 0.5 * (a + a.T)


def _check_size(size, n, what):
    a = np.asarray(size, np.float64).reshape(-1)
    if a.size < n or not np.all(a[:n] > 0):
        raise ValueError(f"{what}: size needs {n} positive entries, got {list(a)}")
    return a[:n]


def geom_shape(spec: GeomSpec, dtype=None, mesh_sdf_kw: dict | None = None, what: str = "geom"):
    """The :mod:`softmac_jax.sdf` shape of one geom (sizes cast to ``dtype``).

    Raises:
      ValueError: unsupported type (named), bad sizes, missing mesh/shape.
    """
    dtype = jnp.zeros(()).dtype if dtype is None else jnp.dtype(dtype)
    t = spec.type

    def arr(x):
        return jnp.asarray(x, dtype)

    if t == "plane":
        return sdf.half_space(3)
    if t == "sphere":
        return sdf.sphere(arr(_check_size(spec.size, 1, what)[0]))
    if t == "capsule":
        r, h = _check_size(spec.size, 2, what)
        return sdf.capsule(arr(r), arr(h))
    if t == "cylinder":
        r, h = _check_size(spec.size, 2, what)
        return sdf.cylinder(arr(r), arr(h))
    if t == "ellipsoid":
        return sdf.ellipsoid(arr(_check_size(spec.size, 3, what)))
    if t == "box":
        return sdf.box(arr(_check_size(spec.size, 3, what)))
    if t == "mesh":
        if spec.mesh is None:
            raise ValueError(f"{what}: a mesh geom needs mesh=(vertices, faces)")
        return sdf.mesh_sdf(spec.mesh, dtype=dtype, **(mesh_sdf_kw or {}))
    if t == "sdf":
        if spec.shape is None or not hasattr(spec.shape, "local_sdf") or spec.shape.dim != 3:
            raise ValueError(f"{what}: an 'sdf' geom needs shape= a 3D softmac_jax.sdf shape")
        return spec.shape
    raise ValueError(f"{what}: unsupported geom type {t!r} (supported: {list(GEOM_TYPES)})")


def build_model(
    bodies: Sequence[BodySpec],
    actuators: Sequence[ActuatorSpec] = (),
    *,
    world_geoms: Sequence[GeomSpec] = (),
    gravity: Sequence[float] = (0.0, -9.81, 0.0),
    dt: float = 2e-3,
    integrator: str = "euler",
    dtype=None,
    mesh_sdf_kw: dict | None = None,
    limit_timeconst: float = 0.02,
    limit_dampratio: float = 1.0,
    limit_width: float | Sequence[float] = 1e-3,
    limit_stiffness: float | Sequence[float] = 0.0,
    limit_damping: float | Sequence[float] = 0.0,
) -> ArticulatedModel:
    """Build a model from host-side specs (no model file, no mujoco needed).

    Args:
      bodies: the links, parents before children.
      actuators: the actuators (order = the order of ``action``).
      world_geoms: collision geoms fixed in the world (pose in the world frame).
      gravity: (3,) [m/s²]; y-up by default.
      dt: time step [s].
      integrator: "euler", "implicit_pd" or "explicit".
      dtype: dtype of every parameter and geom size; None: JAX's default
        float (float64 under ``jax_enable_x64``).
      mesh_sdf_kw: keyword arguments of :func:`softmac_jax.sdf.mesh_sdf` for
        mesh geoms (grid spacing ``dx``, ``margin``, ``cache_dir``, ...).

    Geoms are numbered world geoms first, then each link's in link order.

    Joint-limit penalties (scalars or per joint; see :func:`limit_force`):
    time constant ``limit_timeconst`` and damping ratio ``limit_dampratio``
    relative to the joint's current diagonal inertia (MuJoCo's default
    ``solref`` is 0.02 s, 1), plus absolute ``limit_stiffness`` /
    ``limit_damping``, smoothed over ``limit_width``.

    Raises:
      ValueError: bad topology, unsupported joint or geom type, non-positive
        mass or inertia of a moving link, actuator on a missing or multi-DoF
        joint, bad geom sizes or friction, unknown integrator, a non-finite or
        non-positive dt, a non-finite gravity.
    """
    dtype = jnp.zeros(()).dtype if dtype is None else jnp.dtype(dtype)
    if integrator not in INTEGRATORS:
        raise ValueError(f"integrator: expected one of {INTEGRATORS}, got {integrator!r}")
    if not 0 < float(dt) < np.inf:
        raise ValueError(f"dt: must be finite and > 0, got {dt}")
    if not np.all(np.isfinite(np.asarray(gravity, float))):
        raise ValueError(f"gravity: must be finite, got {gravity}")
    nb = len(bodies)
    if nb == 0:
        raise ValueError("bodies: need at least one link")
    parent, names = [], []
    pos, quat, ipos, mass, inertia = [], [], [], [], []
    jt, jb, jq, jd, jlim, jnames = [], [], [], [], [], []
    jpos, jaxis, jstiff, jrange, qpos0, qspring, damp, arm = [], [], [], [], [], [], [], []
    nq = nv = 0
    moving = np.zeros(nb, bool)
    for b, body in enumerate(bodies):
        if not -1 <= body.parent < b:
            raise ValueError(f"body {body.name!r}: parent {body.parent} must be -1 or an earlier link")
        parent.append(int(body.parent))
        names.append(body.name or f"body{b}")
        pos.append(np.asarray(body.pos, float))
        qb = np.asarray(body.quat, float)
        quat.append(qb / np.linalg.norm(qb))
        ipos.append(np.asarray(body.ipos, float))
        mass.append(float(body.mass))
        inertia.append(_inertia_matrix(body.inertia, names[-1]))
        moving[b] = bool(body.joints) or (body.parent >= 0 and moving[body.parent])
        for js in body.joints:
            if js.type not in JOINT_TYPES:
                raise ValueError(f"joint {js.name!r}: unsupported joint type {js.type!r} (have {list(JOINT_TYPES)})")
            t = JOINT_TYPES[js.type]
            if t == FREE and (body.parent != -1 or len(body.joints) != 1):
                raise ValueError(f"joint {js.name!r}: a free joint must be the only joint of a child of the world")
            if t in (FREE, BALL) and (js.limited or js.stiffness):
                raise ValueError(f"joint {js.name!r}: limits and springs are supported on hinge/slide joints only")
            jt.append(t)
            jb.append(b)
            jq.append(nq)
            jd.append(nv)
            jlim.append(bool(js.limited))
            jnames.append(js.name or f"joint{len(jnames)}")
            ax = np.asarray(js.axis, float)
            if t in (HINGE, SLIDE):
                if np.linalg.norm(ax) == 0:
                    raise ValueError(f"joint {jnames[-1]!r}: zero axis")
                ax = ax / np.linalg.norm(ax)
            jaxis.append(ax)
            jpos.append(np.asarray(js.pos, float))
            jstiff.append(float(js.stiffness))
            rng = np.asarray(js.range, float)
            if js.limited and not rng[0] < rng[1]:
                raise ValueError(f"joint {jnames[-1]!r}: range must satisfy lower < upper, got {rng}")
            jrange.append(rng)
            if t == FREE:
                q0 = np.concatenate([body.pos, quat[-1]]) if js.qpos0 is None else np.asarray(js.qpos0, float)
                qs = q0
            elif t == BALL:
                q0 = np.array([1.0, 0, 0, 0]) if js.qpos0 is None else np.asarray(js.qpos0, float)
                qs = q0
            else:
                q0 = np.array([0.0 if js.qpos0 is None else float(js.qpos0)])
                qs = np.array([float(js.springref)])
            if q0.shape != (JOINT_NQ[t],):
                raise ValueError(f"joint {jnames[-1]!r}: qpos0 must have {JOINT_NQ[t]} entries")
            qpos0.append(q0)
            qspring.append(qs)
            damp += [float(js.damping)] * JOINT_NV[t]
            arm += [float(js.armature)] * JOINT_NV[t]
            nq += JOINT_NQ[t]
            nv += JOINT_NV[t]
    for b in range(nb):
        if not moving[b]:
            if mass[b] < 0:
                raise ValueError(f"body {names[b]!r}: negative mass {mass[b]}")
            continue
        if not mass[b] > 0:
            raise ValueError(f"body {names[b]!r}: mass must be positive, got {mass[b]}")
        ev = np.linalg.eigvalsh(inertia[b])
        if not ev[0] > 0:
            raise ValueError(f"body {names[b]!r}: inertia must be positive definite, eigenvalues {ev}")
        tol = 1e-9 * ev.sum()
        if ev[0] + ev[1] < ev[2] - tol:
            raise ValueError(f"body {names[b]!r}: inertia violates the triangle inequality, eigenvalues {ev}")
    if any(d < 0 for d in damp) or any(a < 0 for a in arm):
        raise ValueError("dof_damping/dof_armature: must be non-negative")
    # actuators
    a_dof, a_gear, a_gain, a_bias, a_cl, a_cr, a_fl, a_fr = [], [], [], [], [], [], [], []
    for k, act in enumerate(actuators):
        j = act.joint
        if isinstance(j, str):
            if j not in jnames:
                raise ValueError(f"actuator {act.name or k!r}: no joint named {j!r}")
            j = jnames.index(j)
        if not 0 <= j < len(jt):
            raise ValueError(f"actuator {act.name or k!r}: joint index {j} out of range")
        if jt[j] not in (HINGE, SLIDE):
            raise ValueError(f"actuator {act.name or k!r}: only hinge/slide joints can be actuated")
        a_dof.append(jd[j])
        a_gear.append(float(act.gear))
        a_gain.append(np.asarray(act.gain, float))
        a_bias.append(np.asarray(act.bias, float))
        a_cl.append(bool(act.ctrllimited))
        a_cr.append(np.asarray(act.ctrlrange, float))
        a_fl.append(bool(act.forcelimited))
        a_fr.append(np.asarray(act.forcerange, float))
        if act.forcelimited and not a_fr[-1][0] <= a_fr[-1][1]:
            raise ValueError(f"actuator {act.name or k!r}: forcerange lower > upper")
    nj, nu = len(jt), len(a_dof)
    g_body, g_type, g_name, g_shape, g_pos, g_quat, g_fric = [], [], [], [], [], [], []
    owned = [(-1, g) for g in world_geoms] + [(b, g) for b, body in enumerate(bodies) for g in body.geoms]
    for b, g in owned:
        k = len(g_body)
        what = f"geom {g.name or k!r}" + (f" of body {names[b]!r}" if b >= 0 else " (world)")
        if g.type not in GEOM_TYPES:
            raise ValueError(f"{what}: unsupported geom type {g.type!r} (supported: {list(GEOM_TYPES)})")
        if not float(g.friction) >= 0:
            raise ValueError(f"{what}: friction must be >= 0, got {g.friction}")
        gq = np.asarray(g.quat, float)
        if gq.shape != (4,) or not np.linalg.norm(gq) > 0:
            raise ValueError(f"{what}: quat must be a non-zero (4,) quaternion, got {g.quat}")
        g_body.append(b)
        g_type.append(g.type)
        g_name.append(g.name or f"geom{k}")
        g_shape.append(geom_shape(g, dtype, mesh_sdf_kw, what))
        g_pos.append(np.asarray(g.pos, float))
        g_quat.append(gq / np.linalg.norm(gq))
        g_fric.append(float(g.friction))
    ng = len(g_body)

    def arr(x, shape):
        return jnp.asarray(np.asarray(x, np.float64).reshape(shape), dtype)

    params = ArticulatedParams(
        body_pos=arr(pos, (nb, 3)),
        body_quat=arr(quat, (nb, 4)),
        body_ipos=arr(ipos, (nb, 3)),
        body_mass=arr(mass, (nb,)),
        body_inertia=arr(inertia, (nb, 3, 3)),
        jnt_pos=arr(jpos, (nj, 3)),
        jnt_axis=arr(jaxis, (nj, 3)),
        jnt_stiffness=arr(jstiff, (nj,)),
        jnt_range=arr(jrange, (nj, 2)),
        jnt_limit_timeconst=arr(np.broadcast_to(limit_timeconst, nj), (nj,)),
        jnt_limit_dampratio=arr(np.broadcast_to(limit_dampratio, nj), (nj,)),
        jnt_limit_stiffness=arr(np.broadcast_to(limit_stiffness, nj), (nj,)),
        jnt_limit_damping=arr(np.broadcast_to(limit_damping, nj), (nj,)),
        jnt_limit_width=arr(np.broadcast_to(limit_width, nj), (nj,)),
        qpos0=arr(np.concatenate(qpos0) if qpos0 else [], (nq,)),
        qpos_spring=arr(np.concatenate(qspring) if qspring else [], (nq,)),
        dof_damping=arr(damp, (nv,)),
        dof_armature=arr(arm, (nv,)),
        actuator_gear=arr(a_gear, (nu,)),
        actuator_gain=arr(a_gain, (nu, 3)),
        actuator_bias=arr(a_bias, (nu, 3)),
        actuator_ctrlrange=arr(a_cr, (nu, 2)),
        actuator_forcerange=arr(a_fr, (nu, 2)),
        geom_pos=arr(g_pos, (ng, 3)),
        geom_quat=arr(g_quat, (ng, 4)),
        geom_friction=arr(g_fric, (ng,)),
        gravity=arr(gravity, (3,)),
        dt=arr(dt, ()),
    )
    if not np.all(np.asarray(limit_width) > 0):
        raise ValueError(f"limit_width: must be positive, got {limit_width}")
    if not np.all(np.asarray(limit_timeconst) > 0):
        raise ValueError(f"limit_timeconst: must be positive, got {limit_timeconst}")
    model = ArticulatedModel(
        n_body=nb,
        n_joint=nj,
        n_q=nq,
        n_v=nv,
        n_u=nu,
        body_parent=tuple(parent),
        body_names=tuple(names),
        jnt_type=tuple(jt),
        jnt_body=tuple(jb),
        jnt_qadr=tuple(jq),
        jnt_dofadr=tuple(jd),
        jnt_limited=tuple(jlim),
        jnt_names=tuple(jnames),
        actuator_dof=tuple(a_dof),
        actuator_ctrllimited=tuple(a_cl),
        actuator_forcelimited=tuple(a_fl),
        integrator=integrator,
        params=params,
        n_geom=ng,
        geom_body=tuple(g_body),
        geom_type=tuple(g_type),
        geom_names=tuple(g_name),
        geom_shape=tuple(g_shape),
    )
    return model
