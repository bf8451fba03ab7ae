"""Collision geoms on articulated links against MuJoCo (C bindings) as the oracle.

* world poses of every geom vs ``geom_xpos``/``geom_xmat`` (Panda, and a random tree
  with every supported geom type on hinge, slide, ball and free joints, plus world geoms);
* the collider state of each geom: velocity of its origin and angular velocity vs
  ``mj_objectVelocity(mjOBJ_GEOM, flg_local=0)``, orientation = geom frame ⊗ shape frame;
* reactions applied at geom points through ``geom_wrenches_to_f_ext`` vs ``mj_applyFT``
  with the same forces and points (generalized force and ``qacc``);
* the shape conventions (sizes, the z-axis of capsules/cylinders/planes, the mesh frame):
  MuJoCo's ray casts hit our sdf's zero level set, with MuJoCo's surface normal;
* the MJCF geom filter, unsupported geom types, the programmatic builder's geoms, dtype
  and the y-up Panda.

Float64 throughout, compiled at the default XLA optimisation level (as users compile).
"""

from __future__ import annotations

import numpy as np
import pytest

import jax
import jax.numpy as jnp

mujoco = pytest.importorskip("mujoco")

from softmac_jax import articulated as art  # noqa: E402
from softmac_jax import articulated_build as ab  # noqa: E402
from softmac_jax import mjcf, sdf  # noqa: E402

POSE_TOL = 1e-12  # issue 12: geom world poses, absolute [m] / [-] (rounding: ~1e-15 seen)
VEL_TOL = 1e-11  # relative to the sample's largest velocity (rounding-limited)
QACC_TOL = 1e-10  # issue 12: relative, qacc and generalized force from mj_applyFT
SURFACE_TOL = 1e-9  # |d| of our analytic sdf at MuJoCo's ray hit points [m]
NORMAL_TOL = 1e-7  # our normal vs MuJoCo's at the hit (ray-solve rounding)
MESH_DX = 4e-3  # mesh-SDF grid spacing [m] for the test mesh (~0.1 m across)
N_SAMPLES = 4


# ----------------------------------------------------------------------------
# Models
# ----------------------------------------------------------------------------


def _fmt(v):
    return " ".join(f"{x:.9g}" for x in np.ravel(v))


def _quat(rng):
    q = rng.normal(size=4)
    return q / np.linalg.norm(q)


def _inertial(rng):
    d = rng.uniform(0.1, 0.2, size=3)
    return (
        f'<inertial pos="{_fmt(rng.uniform(-0.05, 0.05, 3))}" quat="{_fmt(_quat(rng))}" '
        f'mass="{rng.uniform(0.5, 2.0):.6g}" diaginertia="{_fmt(d)}"/>'
    )


def _geom(rng, name, gtype):
    """One geom of ``gtype`` at a random pose; sizes in MuJoCo's convention."""
    pose = f'pos="{_fmt(rng.uniform(-0.1, 0.1, 3))}" quat="{_fmt(_quat(rng))}"'
    size = {
        "sphere": rng.uniform(0.02, 0.05, 1),
        "capsule": rng.uniform(0.02, 0.05, 2),
        "cylinder": rng.uniform(0.02, 0.05, 2),
        "ellipsoid": rng.uniform(0.02, 0.06, 3),
        "box": rng.uniform(0.02, 0.05, 3),
    }
    common = f'name="{name}" contype="0" conaffinity="0" friction="{rng.uniform(0.2, 1.0):.4g}"'
    if gtype == "mesh":
        return f'<geom {common} type="mesh" mesh="blob" {pose}/>'
    if gtype == "capsule_fromto":  # MuJoCo converts fromto into pos, quat and half-length
        ends = rng.uniform(-0.1, 0.1, 6)
        return f'<geom {common} type="capsule" fromto="{_fmt(ends)}" size="0.03"/>'
    return f'<geom {common} type="{gtype}" size="{_fmt(size[gtype])}" {pose}/>'


def random_geom_tree_xml(seed: int) -> str:
    """A hinge-slide-ball chain and a free body with a hinged child, each link carrying
    geoms of several types (every supported type appears, the capsule also through
    ``fromto``), a box and a plane fixed in the world, and an asymmetric convex mesh
    whose centroid is off its asset origin (MuJoCo re-centres and re-orients it)."""
    rng = np.random.default_rng(seed)
    verts = rng.normal(size=(14, 3)) * [0.04, 0.025, 0.05] + [0.02, -0.01, 0.03]

    def body(name, joint, geoms, inner=""):
        return (
            f'<body name="{name}" pos="{_fmt(rng.uniform(-0.3, 0.3, 3))}" quat="{_fmt(_quat(rng))}">'
            f"{_inertial(rng)}{joint}"
            + "".join(_geom(rng, f"{name}_{t}", t) for t in geoms)
            + inner
            + "</body>"
        )

    def joint(jtype, name):
        return f'<joint name="{name}" type="{jtype}" axis="{_fmt(rng.normal(size=3))}" pos="{_fmt(rng.uniform(-0.1, 0.1, 3))}"/>'

    c2 = body("c2", joint("ball", "j2"), ["ellipsoid", "mesh"])
    c1 = body("c1", joint("slide", "j1"), ["box", "cylinder"], c2)
    c0 = body("c0", joint("hinge", "j0"), ["sphere", "capsule"], c1)
    f1 = body("f1", joint("hinge", "fj1"), ["capsule_fromto", "ellipsoid", "box"])
    free = (
        f'<body name="f0" pos="0.4 0.6 0.2">{_inertial(rng)}<freejoint name="fj"/>'
        + "".join(_geom(rng, f"f0_{t}", t) for t in ("mesh", "cylinder", "sphere"))
        + f1
        + "</body>"
    )
    world = (
        f'<geom name="floor" type="plane" size="1 1 0.1" pos="{_fmt(rng.uniform(-0.1, 0.1, 3))}" '
        f'quat="{_fmt(_quat(rng))}" contype="0" conaffinity="0"/>' + _geom(rng, "world_box", "box")
    )
    return (
        '<mujoco model="geoms"><option timestep="0.002" gravity="0 -9.81 0"/>'
        f'<asset><mesh name="blob" vertex="{_fmt(verts)}"/></asset>'
        f"<worldbody>{world}{c0}{free}</worldbody>"
        '<actuator><motor joint="j0"/><position joint="fj1" kp="20"/></actuator></mujoco>'
    )


def _mj(source):
    m = mjcf.compile_mjmodel(source)
    m.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_CONSTRAINT)
    return m


@pytest.fixture(scope="module")
def mesh_cache(tmp_path_factory):
    return dict(dx=MESH_DX, cache_dir=tmp_path_factory.mktemp("sdf_cache"))


@pytest.fixture(scope="module", params=["panda", "random0"])
def case(request, mesh_cache):
    """(name, MjModel, our model (float64 by default), samples, MuJoCo references)."""
    name = request.param
    if name == "panda":
        m = _mj(mjcf.model_path("panda"))
    else:
        m = _mj(random_geom_tree_xml(int(name[-1])))
    model = mjcf.from_mjmodel(m, limits=False, mesh_sdf_kw=mesh_cache)
    rng = np.random.default_rng(17)
    samples = [_random_sample(m, rng) for _ in range(N_SAMPLES)]
    refs = [_mj_reference(m, *s) for s in samples]
    return name, m, model, samples, refs


def _random_sample(m, rng):
    """q, q̇ and per geom a world contact-point offset, a force and a pure torque."""
    q = m.qpos0.copy()
    for j in range(m.njnt):
        t, a = m.jnt_type[j], m.jnt_qposadr[j]
        if t == mujoco.mjtJoint.mjJNT_FREE:
            q[a : a + 3] += rng.normal(size=3) * 0.3
            q[a + 3 : a + 7] = _quat(rng)
        elif t == mujoco.mjtJoint.mjJNT_BALL:
            q[a : a + 4] = _quat(rng)
        elif m.jnt_type[j] == mujoco.mjtJoint.mjJNT_SLIDE:
            q[a] = rng.uniform(0.0, 0.04) if m.jnt_limited[j] else rng.uniform(-0.5, 0.5)
        else:
            q[a] = rng.uniform(-1.0, 1.0)
    offset = rng.normal(size=(m.ngeom, 3)) * 0.05
    force = rng.normal(size=(m.ngeom, 3))
    torque = rng.normal(size=(m.ngeom, 3)) * 0.1
    return q, rng.normal(size=m.nv), offset, force, torque


def _mj_reference(m, q, qd, offset, force, torque):
    d = mujoco.MjData(m)
    d.qpos[:], d.qvel[:] = q, qd
    mujoco.mj_forward(m, d)
    vel = np.zeros((m.ngeom, 6))
    for g in range(m.ngeom):
        mujoco.mj_objectVelocity(m, d, mujoco.mjtObj.mjOBJ_GEOM, g, vel[g], 0)
    xpos, xmat = d.geom_xpos.copy(), d.geom_xmat.reshape(-1, 3, 3).copy()
    qfrc = np.zeros(m.nv)
    for g in range(m.ngeom):  # force at the contact point, a pure torque; world geoms add nothing
        mujoco.mj_applyFT(m, d, force[g], torque[g], xpos[g] + offset[g], int(m.geom_bodyid[g]), qfrc)
    d.qfrc_applied[:] = qfrc
    mujoco.mj_forward(m, d)
    return dict(xpos=xpos, xmat=xmat, ang=vel[:, :3], vel=vel[:, 3:], qfrc=qfrc, qacc=d.qacc.copy())


def _probe_one(model, q, qd, offset, force, torque):
    """Geom poses, collider states, and the dynamics under per-geom reactions
    ``[F, τ + (x − p) × F]`` about each collider's position p (F applied at x = p + offset)."""
    state = art.ArticulatedState(q=q, qd=qd)
    links = art.link_states(model, state)
    pos, rot = art.geom_poses(model, q)
    cs = art.geom_states(model, links)
    p = jnp.stack([c.position for c in cs])
    reactions = tuple(jnp.concatenate([force[g], torque[g] + jnp.cross(offset[g], force[g])]) for g in range(model.n_geom))
    f_ext = art.geom_wrenches_to_f_ext(model, links, reactions)
    dyn = art.dynamics(model, state, None, f_ext)
    return dict(
        pos=pos,
        rot=rot,
        c_pos=p,
        c_quat=jnp.stack([c.orientation for c in cs]),
        c_vel=jnp.stack([c.velocity for c in cs]),
        c_ang=jnp.stack([c.angular_velocity for c in cs]),
        qfrc=dyn.qfrc_applied,
        qacc=dyn.qacc,
    )


_probe = jax.jit(jax.vmap(_probe_one, in_axes=(None, 0, 0, 0, 0, 0)))


@pytest.fixture(scope="module")
def probed(case):
    name, m, model, samples, refs = case
    batch = [np.stack([s[k] for s in samples]) for k in range(5)]
    return name, m, model, jax.device_get(_probe(model, *batch)), refs


# ----------------------------------------------------------------------------
# Poses, collider states, reactions vs MuJoCo
# ----------------------------------------------------------------------------


def test_geoms_follow_mujoco_order_and_names(case):
    name, m, model, _, _ = case
    assert model.n_geom == m.ngeom
    assert model.geom_body == tuple(int(b) - 1 for b in m.geom_bodyid)
    names = tuple(mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) or f"geom{g}" for g in range(m.ngeom))
    assert model.geom_names == names
    np.testing.assert_array_equal(np.asarray(model.params.geom_friction), m.geom_friction[:, 0])
    if name == "random0":  # every supported MuJoCo type, on links and in the world
        assert set(model.geom_type) == {"plane", "sphere", "capsule", "cylinder", "ellipsoid", "box", "mesh"}
        assert -1 in model.geom_body


def test_geom_world_poses_match_mujoco(probed):
    name, _, model, out, refs = probed
    assert out["pos"].dtype == np.float64 and model.dtype == jnp.float64  # default dtype under x64
    for i, r in enumerate(refs):
        assert np.max(np.abs(out["pos"][i] - r["xpos"])) <= POSE_TOL, name
        assert np.max(np.abs(out["rot"][i] - r["xmat"])) <= POSE_TOL, name
        np.testing.assert_array_equal(out["c_pos"][i], out["pos"][i])  # the collider's reference point


def test_collider_orientation_is_geom_frame_times_shape_frame(probed):
    _, _, model, out, _ = probed
    fix = np.asarray(sdf.quat_to_matrix(jnp.asarray(art.SHAPE_FRAME_QUAT)))
    for i in range(N_SAMPLES):
        mats = np.asarray(sdf.quat_to_matrix(jnp.asarray(out["c_quat"][i])))
        for g, t in enumerate(model.geom_type):
            expected = out["rot"][i][g] @ (fix if t in art.Z_AXIS_GEOM_TYPES else np.eye(3))
            assert np.max(np.abs(mats[g] - expected)) <= POSE_TOL, (g, t)


def test_geom_point_velocities_match_mj_object_velocity(probed):
    name, _, _, out, refs = probed
    for i, r in enumerate(refs):
        scale = max(np.abs(r["vel"]).max(), np.abs(r["ang"]).max())
        assert np.max(np.abs(out["c_vel"][i] - r["vel"])) <= VEL_TOL * scale, name
        assert np.max(np.abs(out["c_ang"][i] - r["ang"])) <= VEL_TOL * scale, name


def test_geom_reactions_match_mj_apply_ft(probed):
    """The same forces at the same points (and the same pure torques): the same
    generalized force and the same qacc as mj_applyFT into qfrc_applied."""
    name, _, _, out, refs = probed
    for i, r in enumerate(refs):
        assert np.linalg.norm(out["qfrc"][i] - r["qfrc"]) <= QACC_TOL * np.linalg.norm(r["qfrc"]), name
        assert np.linalg.norm(out["qacc"][i] - r["qacc"]) <= QACC_TOL * np.linalg.norm(r["qacc"]), name


def test_reactions_on_world_geoms_are_dropped_and_array_form_is_accepted(case):
    _, _, model, samples, _ = case
    state = art.ArticulatedState(q=jnp.asarray(samples[0][0]), qd=jnp.asarray(samples[0][1]))
    reactions = np.random.default_rng(0).normal(size=(model.n_geom, 6))
    as_tuple = art.geom_wrenches_to_f_ext(model, state, tuple(reactions))
    as_array = art.geom_wrenches_to_f_ext(model, state, reactions)
    np.testing.assert_array_equal(as_tuple, as_array)
    world = np.array(model.geom_body) < 0
    moved = art.geom_wrenches_to_f_ext(model, state, np.where(world[:, None], 1e3, reactions))
    np.testing.assert_array_equal(moved, as_array)
    with pytest.raises(ValueError, match="reactions"):
        art.geom_wrenches_to_f_ext(model, state, reactions[:-1])


# ----------------------------------------------------------------------------
# Shape conventions: MuJoCo's ray casts land on our zero level set
# ----------------------------------------------------------------------------


def _ray_hits(m, d, g, rng, n_rays=12):
    """(hit points, MuJoCo normals) of rays from outside at geom g's centre."""
    pos, mat = d.geom_xpos[g], d.geom_xmat[g]
    is_plane = m.geom_type[g] == mujoco.mjtGeom.mjGEOM_PLANE
    hits, normals = [], []
    for _ in range(20 * n_rays):
        if len(hits) == n_rays:
            break
        u = rng.normal(size=3)
        u /= np.linalg.norm(u)
        if is_plane:  # from the plane's front side (geom +z), towards it
            z = mat.reshape(3, 3)[:, 2]
            u = u if u @ z > 0.2 else u - (u @ z - 0.5) * z
            u /= np.linalg.norm(u)
        target = pos + rng.normal(size=3) * 0.005
        start = target + 0.5 * u
        vec = -u
        normal = np.zeros(3)
        if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH:
            dist = mujoco.mj_rayMesh(m, d, g, start, vec, normal)
        else:
            dist = mujoco.mju_rayGeom(pos, mat, m.geom_size[g], start, vec, int(m.geom_type[g]), normal)
        if dist >= 0:
            hits.append(start + dist * vec)
            normals.append(normal.copy())
    assert len(hits) == n_rays, f"geom {g}: the rays missed"
    return np.array(hits), np.array(normals)


def test_shape_conventions_match_mujoco_surfaces(case, mesh_cache):
    """Sizes, the z axis of capsule/cylinder/plane (our sdf's +y), the box and
    ellipsoid axes and the mesh frame: every MuJoCo ray hit is on our surface."""
    name, m, model, samples, _ = case
    rng = np.random.default_rng(3)
    d = mujoco.MjData(m)
    d.qpos[:] = samples[1][0]
    mujoco.mj_forward(m, d)
    cs = art.geom_states(model, art.ArticulatedState(q=jnp.asarray(d.qpos), qd=jnp.zeros(m.nv)))
    for g in range(m.ngeom):
        x, n_mj = _ray_hits(m, d, g, rng)
        dist, n = jax.device_get(sdf.collider_sdf(model.geom_shape[g], cs[g], jnp.asarray(x)))
        t = model.geom_type[g]
        if t == "mesh":  # a sampled grid: within a cell of the surface, normals roughly agree
            assert np.max(np.abs(dist)) <= mesh_cache["dx"], (name, g, dist)
            assert np.min(np.sum(n * n_mj, -1)) > 0.5, (name, g)
            continue
        assert np.max(np.abs(dist)) <= SURFACE_TOL, (name, g, t, dist)
        assert np.max(np.abs(n - n_mj)) <= NORMAL_TOL, (name, g, t)


# ----------------------------------------------------------------------------
# MJCF options and errors; the programmatic builder; y-up and dtype
# ----------------------------------------------------------------------------


def test_mjcf_geom_filter():
    m = mjcf.compile_mjmodel(mjcf.model_path("panda"))
    assert mjcf.from_mjmodel(m, geoms="none").n_geom == 0
    pads = mjcf.from_mjmodel(m, geoms=["left_pad1", "right_pad4"])
    assert pads.geom_names == ("left_pad1", "right_pad4")
    assert pads.geom_body == (pads.body_index("left_finger"), pads.body_index("right_finger"))
    caps = mjcf.from_mjmodel(m, geoms=lambda mm, g: mm.geom_type[g] == mujoco.mjtGeom.mjGEOM_CAPSULE)
    assert caps.geom_names == ("hand_capsule",) and caps.geom_type == ("capsule",)
    with pytest.raises(ValueError, match="no geom named"):
        mjcf.from_mjmodel(m, geoms=["no_such_geom"])


def test_task_geoms_are_in_the_models():
    """The geoms the tasks collide with (door slab, gripper fingers, glass, Panda hand
    and finger pads) are on the right links, with MuJoCo's sizes."""
    door = mjcf.load_model("door")
    slab = door.geom_index("slab")
    assert door.geom_type[slab] == "box" and door.geom_body[slab] == door.body_index("door")
    np.testing.assert_allclose(door.geom_shape[slab].half_extents, [0.25, 0.15, 0.0125])
    grip = mjcf.load_model("gripper")
    for f in ("finger1", "finger2"):
        g = grip.geom_index(f)
        assert grip.geom_type[g] == "cylinder" and grip.geom_body[g] == grip.body_index(f)
    glass = mjcf.load_model("glass")
    assert glass.geom_type == ("cylinder",) and glass.geom_body == (0,)
    panda = mjcf.load_model("panda")
    hand = panda.geom_index("hand_capsule")
    assert panda.geom_body[hand] == panda.body_index("hand")
    assert float(panda.geom_shape[hand].radius) == 0.04 and float(panda.geom_shape[hand].half_length) == 0.06
    for side in ("left", "right"):
        for k in range(1, 5):
            g = panda.geom_index(f"{side}_pad{k}")
            assert panda.geom_type[g] == "box" and panda.geom_body[g] == panda.body_index(f"{side}_finger")


def test_unsupported_geom_type_is_named():
    xml = (
        '<mujoco><asset><hfield name="h" nrow="3" ncol="3" size="1 1 0.1 0.1"/></asset><worldbody>'
        '<geom name="ground" type="hfield" hfield="h"/>'
        '<body name="a"><joint name="j"/><geom name="ball" size="0.1"/></body></worldbody></mujoco>'
    )
    with pytest.raises(ValueError, match="mjGEOM_HFIELD"):
        mjcf.load_mjcf(xml)
    model = mjcf.load_mjcf(xml, geoms=["ball"])  # leaving it out loads
    assert model.geom_type == ("sphere",)
    with pytest.raises(ValueError, match="'torus'"):
        ab.build_model([ab.BodySpec(joints=[ab.JointSpec("hinge")], geoms=[ab.GeomSpec("torus")])])
    with pytest.raises(ValueError, match="size"):
        ab.build_model([ab.BodySpec(joints=[ab.JointSpec("hinge")], geoms=[ab.GeomSpec("box", size=(0.1, 0.1))])])


def test_builder_geoms_match_mjcf():
    """The same link and geoms built programmatically and from MJCF agree: shapes,
    poses, friction; an 'sdf' geom uses its shape's own frame."""
    quat = np.array([0.9, 0.1, -0.3, 0.2])
    quat /= np.linalg.norm(quat)
    xml = (
        '<mujoco><option gravity="0 -9.81 0"/><worldbody><body name="link" pos="0.1 0.2 0.3">'
        '<joint name="j" type="hinge" axis="0 0 1"/><inertial pos="0 0 0" mass="1" diaginertia="1 1 1"/>'
        f'<geom name="cap" type="capsule" size="0.02 0.1" pos="0.05 0 0" quat="{_fmt(quat)}" friction="0.4"/>'
        '<geom name="ell" type="ellipsoid" size="0.03 0.02 0.05"/></body></worldbody></mujoco>'
    )
    ref = mjcf.load_mjcf(xml)
    link = ab.BodySpec(
        name="link", pos=(0.1, 0.2, 0.3), inertia=(1, 1, 1), joints=[ab.JointSpec("hinge", name="j")],
        geoms=[
            ab.GeomSpec("capsule", size=(0.02, 0.1), pos=(0.05, 0, 0), quat=quat, friction=0.4, name="cap"),
            ab.GeomSpec("ellipsoid", size=(0.03, 0.02, 0.05), name="ell"),
            ab.GeomSpec("sdf", shape=sdf.open_cup(0.03, 0.08, 0.005), pos=(0, 0.1, 0), name="cup"),
        ],
    )
    built = ab.build_model([link])
    assert built.geom_type == ("capsule", "ellipsoid", "sdf") and built.geom_names == ("cap", "ell", "cup")
    for a, b in zip(jax.tree.leaves(built.geom_shape[:2]), jax.tree.leaves(ref.geom_shape)):
        np.testing.assert_allclose(a, b, rtol=1e-15)
    np.testing.assert_allclose(built.params.geom_pos[:2], ref.params.geom_pos, rtol=0, atol=1e-15)
    # The MJCF text carries the quaternion to 9 significant digits (_fmt): 5e-10 at most.
    np.testing.assert_allclose(built.params.geom_quat[:2], ref.params.geom_quat, rtol=0, atol=1e-9)
    np.testing.assert_allclose(built.params.geom_friction[:2], ref.params.geom_friction)
    cup = art.geom_states(built, art.init_state(built))[2]
    np.testing.assert_allclose(cup.position, [0.1, 0.3, 0.3], rtol=0, atol=1e-15)
    np.testing.assert_allclose(cup.orientation, [1, 0, 0, 0], rtol=0, atol=1e-15)  # no shape-frame rotation
    cols = art.geom_colliders(built, d_hat=1e-3)
    assert cols[2].shape is built.geom_shape[2] and float(cols[0].friction) == pytest.approx(0.4)
    assert float(cols[1].d_hat) == 1e-3


def test_y_up_and_default_dtype():
    """Builder and MJCF default to JAX's default float (float64 here); the Panda is y-up:
    gravity −y and joint1 (the robot's vertical axis) along world +y at qpos0."""
    built = ab.build_model([ab.BodySpec(joints=[ab.JointSpec("hinge")], geoms=[ab.GeomSpec("box", size=(1, 1, 1))])])
    assert built.dtype == jnp.float64 and built.geom_shape[0].half_extents.dtype == jnp.float64
    np.testing.assert_array_equal(built.params.gravity, [0.0, -9.81, 0.0])
    panda = mjcf.load_model("panda")
    assert panda.dtype == jnp.float64
    np.testing.assert_array_equal(panda.params.gravity, [0.0, -9.81, 0.0])
    kin = art.kinematics(panda, panda.params.qpos0)
    np.testing.assert_allclose(kin.xaxis[0], [0.0, 1.0, 0.0], rtol=0, atol=1e-15)
    assert float(kin.xpos[panda.body_index("hand")][1]) > 0.5  # the arm stands up along +y
    for name in mjcf.MODEL_NAMES:
        assert float(mjcf.load_model(name, geoms="none").params.gravity[1]) < 0, name


def _geom_loss(params, model, q, qd, reactions, w):
    """A scalar of everything the coupling reads and writes: collider poses and
    velocities, and the f_ext the reactions become."""
    model = art.apply_params(model, params)
    state = art.ArticulatedState(q=q, qd=qd)
    links = art.link_states(model, state)
    cs = art.geom_states(model, links)
    f_ext = art.geom_wrenches_to_f_ext(model, links, tuple(reactions))
    feats = jnp.stack([jnp.concatenate([c.position, c.orientation, c.velocity, c.angular_velocity]) for c in cs])
    return jnp.sum(w[0] * feats) + jnp.sum(w[1] * f_ext)


_geom_loss_and_grad = jax.jit(jax.value_and_grad(_geom_loss, argnums=(0, 2, 3, 4)))


def test_geom_gradients_vs_finite_differences(mesh_cache):
    """Gradients w.r.t. geom poses and link parameters, q, q̇ and the reactions
    (random tree with every geom type), against central differences."""
    m = _mj(random_geom_tree_xml(0))
    model = mjcf.from_mjmodel(m, limits=False, mesh_sdf_kw=mesh_cache)
    rng = np.random.default_rng(9)
    q, qd = _random_sample(m, rng)[:2]
    reactions = rng.normal(size=(model.n_geom, 6))
    w = (rng.normal(size=(model.n_geom, 13)), rng.normal(size=(model.n_body, 6)))
    params = art.get_params(model)
    _, grads = _geom_loss_and_grad(params, model, q, qd, reactions, w)
    eps = 1e-6

    def loss(p, q_, qd_, r_):
        return float(_geom_loss_and_grad(p, model, q_, qd_, r_, w)[0])

    def check(ad, fd):
        assert abs(ad - fd) <= 1e-6 * max(1.0, abs(fd)), (ad, fd)

    for field in ("geom_pos", "geom_quat", "body_pos", "body_ipos"):
        v = rng.normal(size=np.shape(getattr(params, field)))
        shift = lambda s, f=field: params.replace(**{f: getattr(params, f) + s * v})  # noqa: E731
        fd = (loss(shift(eps), q, qd, reactions) - loss(shift(-eps), q, qd, reactions)) / (2 * eps)
        check(float(np.sum(np.asarray(getattr(grads[0], field)) * v)), fd)
    for k, (x, g) in enumerate(((q, grads[1]), (qd, grads[2]), (reactions, grads[3]))):
        v = rng.normal(size=np.shape(x))
        args_p = [q, qd, reactions]
        args_m = [q, qd, reactions]
        args_p[k], args_m[k] = x + eps * v, x - eps * v
        fd = (loss(params, *args_p) - loss(params, *args_m)) / (2 * eps)
        check(float(np.sum(np.asarray(g) * v)), fd)
