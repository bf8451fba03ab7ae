"""Load articulated models from MJCF or URDF through MuJoCo's compiler.

The ``mujoco`` package (C bindings, not MJX) is imported lazily, only here:
it compiles the file into the kinematic tree, inertias, joints, actuators and
geoms (``mujoco.MjModel``), which :func:`from_mjmodel` turns into host-side
specs for :func:`softmac_jax.articulated_build.build_model`.

Geoms become the model's collision geoms (MPM colliders): by default every
geom, MuJoCo types plane, sphere, capsule, cylinder, ellipsoid, box and mesh
(a mesh through :func:`softmac_jax.sdf.mesh_sdf` of its compiled vertices and
faces); the ``geoms`` argument of :func:`from_mjmodel` selects a subset.  The
geom frame is MuJoCo's (``geom_pos``/``geom_quat``), so
:func:`softmac_jax.articulated.geom_poses` equals MuJoCo's
``geom_xpos``/``geom_xmat``.  MuJoCo's own rigid–rigid contacts and equality
constraints are not part of this engine.

The project's models ship inside the package (``softmac_jax/models``):
:func:`load_model` by name, :func:`model_path` for the file.
"""

from __future__ import annotations

import importlib.resources
from pathlib import Path
from typing import Callable, Collection, Union

import numpy as np

from softmac_jax import articulated as art
from softmac_jax import articulated_build as ab

_TYPE_NAMES = {0: "free", 1: "ball", 2: "slide", 3: "hinge"}
#: The models shipped with the package (``softmac_jax/models/<name>.xml``).
MODEL_NAMES = ("glass", "gripper", "door", "panda")
#: MuJoCo geom types this engine turns into sdf shapes (``mjtGeom`` names).
_GEOM_NAMES = {
    "mjGEOM_PLANE": "plane",
    "mjGEOM_SPHERE": "sphere",
    "mjGEOM_CAPSULE": "capsule",
    "mjGEOM_ELLIPSOID": "ellipsoid",
    "mjGEOM_CYLINDER": "cylinder",
    "mjGEOM_BOX": "box",
    "mjGEOM_MESH": "mesh",
}
GeomFilter = Union[str, Collection[str], Callable[..., bool]]


def _mujoco():
    try:
        import mujoco
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ImportError("loading MJCF/URDF needs the `mujoco` package (pip install mujoco)") from e
    return mujoco


def compile_mjmodel(source: str | Path):
    """``mujoco.MjModel`` from a file path or an XML string."""
    mujoco = _mujoco()
    if isinstance(source, Path) or not str(source).lstrip().startswith("<"):
        return mujoco.MjModel.from_xml_path(str(source))
    return mujoco.MjModel.from_xml_string(str(source))


def _check_supported(m):
    mujoco = _mujoco()
    if m.neq:
        types = sorted({int(t) for t in m.eq_type})
        raise ValueError(f"eq_type: equality constraints are not supported (model has {m.neq}, types {types})")
    if m.ntendon:
        raise ValueError(f"ntendon: tendons are not supported (model has {m.ntendon})")
    if m.nflex if hasattr(m, "nflex") else 0:
        raise ValueError("nflex: flexes are not supported")
    if np.any(m.dof_frictionloss > 0):
        raise ValueError("dof_frictionloss: dry joint friction is not supported")
    if np.any(m.body_gravcomp != 0):
        raise ValueError("body_gravcomp: gravity compensation is not supported")
    if m.opt.density > 0 or m.opt.viscosity > 0:
        raise ValueError("opt.density/opt.viscosity: fluid forces are not supported")
    if np.any(m.jnt_actfrclimited):
        raise ValueError("jnt_actfrclimited: joint actuator force ranges are not supported")
    for j in range(m.njnt):
        if int(m.jnt_type[j]) not in _TYPE_NAMES:
            raise ValueError(f"jnt_type: unsupported joint type {int(m.jnt_type[j])} (joint {j})")
    for k in range(m.nu):
        name = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_ACTUATOR, k) or str(k)
        if int(m.actuator_trntype[k]) != int(mujoco.mjtTrn.mjTRN_JOINT):
            raise ValueError(f"actuator_trntype: actuator {name!r} must use a joint transmission")
        if int(m.actuator_dyntype[k]) != int(mujoco.mjtDyn.mjDYN_NONE):
            raise ValueError(f"actuator_dyntype: actuator {name!r} has activation dynamics (unsupported)")
        if int(m.actuator_gaintype[k]) not in (int(mujoco.mjtGain.mjGAIN_FIXED), int(mujoco.mjtGain.mjGAIN_AFFINE)):
            raise ValueError(f"actuator_gaintype: actuator {name!r} needs a fixed or affine gain")
        if int(m.actuator_biastype[k]) not in (int(mujoco.mjtBias.mjBIAS_NONE), int(mujoco.mjtBias.mjBIAS_AFFINE)):
            raise ValueError(f"actuator_biastype: actuator {name!r} needs no or an affine bias")
        if np.any(m.actuator_gear[k, 1:] != 0):
            raise ValueError(f"actuator_gear: actuator {name!r} may only use gear[0]")


def _geom_selector(m, geoms: GeomFilter):
    """Predicate ``keep(geom_id)`` from the ``geoms`` argument of :func:`from_mjmodel`."""
    mujoco = _mujoco()
    if callable(geoms):
        return lambda g: bool(geoms(m, g))
    if geoms == "all":
        return lambda g: True
    if geoms == "none":
        return lambda g: False
    if isinstance(geoms, str):
        raise ValueError(f"geoms: expected 'all', 'none', a collection of geom names or a predicate, got {geoms!r}")
    wanted = set(geoms)
    have = {mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) for g in range(m.ngeom)}
    missing = sorted(wanted - have)
    if missing:
        raise ValueError(f"geoms: no geom named {missing} in the model")
    return lambda g: mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) in wanted


def _geom_spec(m, g, name) -> ab.GeomSpec:
    """Host-side spec of MuJoCo geom ``g``; ValueError for an unsupported type."""
    mujoco = _mujoco()
    mj_type = mujoco.mjtGeom(int(m.geom_type[g])).name
    if mj_type not in _GEOM_NAMES:
        raise ValueError(
            f"geom_type: geom {name!r} has type {mj_type} (unsupported; supported: "
            f"{sorted(_GEOM_NAMES)}; pass geoms= to leave it out)"
        )
    mesh = None
    if _GEOM_NAMES[mj_type] == "mesh":
        k = int(m.geom_dataid[g])
        v0, nv = int(m.mesh_vertadr[k]), int(m.mesh_vertnum[k])
        f0, nf = int(m.mesh_faceadr[k]), int(m.mesh_facenum[k])
        mesh = (np.array(m.mesh_vert[v0 : v0 + nv], np.float64), np.array(m.mesh_face[f0 : f0 + nf], np.int64))
    return ab.GeomSpec(
        type=_GEOM_NAMES[mj_type],
        size=m.geom_size[g].copy(),
        pos=m.geom_pos[g].copy(),
        quat=m.geom_quat[g].copy(),
        friction=float(m.geom_friction[g, 0]),
        mesh=mesh,
        name=name,
    )


def from_mjmodel(
    m,
    *,
    dtype=None,
    integrator: str = "euler",
    limits: bool = True,
    geoms: GeomFilter = "all",
    mesh_sdf_kw: dict | None = None,
    **build_kw,
) -> art.ArticulatedModel:
    """Convert a compiled ``mujoco.MjModel`` into an :class:`ArticulatedModel`.

    Args:
      m: the MuJoCo model.
      dtype: parameter dtype; None: JAX's default float (float64 under
        ``jax_enable_x64``).
      integrator: "euler" (as MuJoCo's), "implicit_pd" or "explicit".
      limits: keep the joints' limits (as smooth penalties; MuJoCo's own limits
        are constraints, which this engine does not have).
      geoms: which MuJoCo geoms become collision geoms: "all" (default),
        "none", a collection of geom names, or a predicate
        ``geoms(m, geom_id) -> bool`` (e.g. ``lambda m, g: m.geom_group[g] == 3``
        for models whose visual geoms are in another group, or
        ``lambda m, g: m.geom_contype[g] or m.geom_conaffinity[g]`` for
        MuJoCo's own colliders).  Kept geoms keep MuJoCo's order, name
        (``geom<id>`` if unnamed), pose, size and sliding friction
        ``geom_friction[:, 0]``.
      mesh_sdf_kw: keyword arguments of :func:`softmac_jax.sdf.mesh_sdf` for
        mesh geoms (``dx``, ``margin``, ``cache_dir``, ...).
      **build_kw: forwarded to :func:`softmac_jax.articulated_build.build_model`
        (limit parameters).

    Raises:
      ValueError: unsupported model features (equality constraints, tendons,
        non-joint or dynamic actuators, a kept geom of an unsupported type such
        as an hfield, ...), bad masses or inertias, unknown geom names.
    """
    mujoco = _mujoco()
    _check_supported(m)
    keep = _geom_selector(m, geoms)

    def name(obj, i, default):
        return mujoco.mj_id2name(m, obj, i) or default

    def body_geoms(b):
        start, count = int(m.body_geomadr[b]), int(m.body_geomnum[b])
        ids = range(start, start + count) if start >= 0 else ()
        return [_geom_spec(m, g, name(mujoco.mjtObj.mjOBJ_GEOM, g, f"geom{g}")) for g in ids if keep(g)]

    bodies = []
    for b in range(1, m.nbody):
        rot = np.zeros(9)
        mujoco.mju_quat2Mat(rot, m.body_iquat[b])
        rot = rot.reshape(3, 3)
        inertia = rot @ np.diag(m.body_inertia[b]) @ rot.T
        joints = []
        for j in range(m.body_jntadr[b], m.body_jntadr[b] + m.body_jntnum[b]):
            t = int(m.jnt_type[j])
            qa, da = m.jnt_qposadr[j], m.jnt_dofadr[j]
            q0 = m.qpos0[qa : qa + art.JOINT_NQ[t]]
            joints.append(
                ab.JointSpec(
                    type=_TYPE_NAMES[t],
                    axis=m.jnt_axis[j].copy(),
                    pos=m.jnt_pos[j].copy(),
                    range=m.jnt_range[j].copy(),
                    limited=bool(limits and m.jnt_limited[j] and t in (2, 3)),
                    damping=float(m.dof_damping[da]),
                    armature=float(m.dof_armature[da]),
                    stiffness=float(m.jnt_stiffness[j]),
                    springref=float(m.qpos_spring[qa]) if t in (2, 3) else 0.0,
                    qpos0=q0.copy() if t in (0, 1) else float(q0[0]),
                    name=name(mujoco.mjtObj.mjOBJ_JOINT, j, f"joint{j}"),
                )
            )
        bodies.append(
            ab.BodySpec(
                name=name(mujoco.mjtObj.mjOBJ_BODY, b, f"body{b}"),
                parent=int(m.body_parentid[b]) - 1,
                pos=m.body_pos[b].copy(),
                quat=m.body_quat[b].copy(),
                mass=float(m.body_mass[b]),
                inertia=inertia,
                ipos=m.body_ipos[b].copy(),
                joints=joints,
                geoms=body_geoms(b),
            )
        )
    actuators = []
    for k in range(m.nu):
        aff_gain = int(m.actuator_gaintype[k]) == int(mujoco.mjtGain.mjGAIN_AFFINE)
        aff_bias = int(m.actuator_biastype[k]) == int(mujoco.mjtBias.mjBIAS_AFFINE)
        gain = m.actuator_gainprm[k, :3].copy() if aff_gain else np.array([m.actuator_gainprm[k, 0], 0.0, 0.0])
        bias = m.actuator_biasprm[k, :3].copy() if aff_bias else np.zeros(3)
        actuators.append(
            ab.ActuatorSpec(
                joint=int(m.actuator_trnid[k, 0]),
                gear=float(m.actuator_gear[k, 0]),
                gain=gain,
                bias=bias,
                ctrllimited=bool(m.actuator_ctrllimited[k]),
                ctrlrange=m.actuator_ctrlrange[k].copy(),
                forcelimited=bool(m.actuator_forcelimited[k]),
                forcerange=m.actuator_forcerange[k].copy(),
                name=name(mujoco.mjtObj.mjOBJ_ACTUATOR, k, f"actuator{k}"),
            )
        )
    return ab.build_model(
        bodies,
        actuators,
        world_geoms=body_geoms(0),
        gravity=m.opt.gravity.copy(),
        dt=float(m.opt.timestep),
        integrator=integrator,
        dtype=dtype,
        mesh_sdf_kw=mesh_sdf_kw,
        **build_kw,
    )


def load_mjcf(source: str | Path, **kw) -> art.ArticulatedModel:
    """Compile an MJCF/URDF file (or XML string) and convert it; see :func:`from_mjmodel`."""
    return from_mjmodel(compile_mjmodel(source), **kw)


def model_path(name: str) -> Path:
    """Path of one of the package's models: "glass", "gripper", "door", "panda".

    The files ship as package data (``softmac_jax/models``), so this works from
    an installed wheel as well as from a source checkout.
    """
    if name not in MODEL_NAMES:
        raise ValueError(f"name: no model {name!r} (have {MODEL_NAMES})")
    path = Path(str(importlib.resources.files("softmac_jax") / "models" / f"{name}.xml"))
    if not path.is_file():
        raise ValueError(f"name: model file {path} is missing from the installed package")
    return path


def load_model(name: str, **kw) -> art.ArticulatedModel:
    """One of the package's models by name (see :func:`model_path`), converted
    by :func:`from_mjmodel` with keyword arguments ``kw``.

    All four are y-up (gravity along −y); see ``softmac_jax/models/README.md``.
    """
    return load_mjcf(model_path(name), **kw)
