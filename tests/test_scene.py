"""The coupled system F(s, a) (softmac_jax.scene): composition, bookkeeping, gradients, batching.

Tiny 3D scenes on a 16^3 grid (dx = 1/16 m), a few hundred particles, float64 (the
conftest enables x64), gravity off where momentum is counted:

* a free rigid box (1 kg, box geom) pushing an elastic block (1 kg, 216 particles);
* a soft elastic ball (~1 kg, 136 particles, one MPM control group) thrown at a
  hinged door (1 kg slab, hinge axis y, one box geom, a motor on the hinge).

Gradients are checked against central finite differences along random directions
with a step that moves no particle to another cell (observed in both FD runs:
floor(x/dx - 0.5) at every step); each compiled ``value_and_grad`` also serves the
FD evaluations (one compilation per scene).
"""

from __future__ import annotations

import functools
import re
from pathlib import Path

import numpy as np
import pytest

import chex
import jax
import jax.numpy as jnp
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from softmac_jax import articulated as art
from softmac_jax import articulated_build as ab
from softmac_jax import cloth, contact, mesh, mpm, scene, sdf

DX = 1.0 / 16
HINGE = np.array([0.3, 0.5, 0.62])
DOOR_HALF = np.array([0.2, 0.15, 0.03])
MOMENTUM_TOL = 1e-6  # issue 14 (round-off, ~1e-16, is seen)
FD_TOL = 1e-6  # issue 14 (1e-8 .. 1e-11 seen with FD_STEP)
FD_STEP = 1e-5  # relative to O(1) actions / parameter scales; 1e-4 crossed a contact switch on the door
BATCH_TOL = 1e-6


# ---------------------------------------------------------------------------
# scenes
# ---------------------------------------------------------------------------


def box_block(K=2, box_x=0.43, v_box=0.3, friction=0.3, dtype=None, pose_mode="hold"):
    """Free 1 kg box (half extents 3 x 6 x 6 cm) moving +x into a 1 kg elastic block; gravity off."""
    x, vol = mpm.sample_box([0.45, 0.4, 0.4], [0.65, 0.6, 0.6], DX)
    m = mpm.make_model(dim=3, n_grid=16, dt=1e-3, materials=[dict(kind="elastic", E=2e3, nu=0.3, rho=125.0)],
                       particle_x=x, particle_vol=vol, gravity=(0, 0, 0), particle_shards=1, dtype=dtype)
    body = ab.build_model([ab.BodySpec(name="box", pos=(box_x, 0.5, 0.5), mass=1.0, inertia=(0.01, 0.01, 0.01),
                                       joints=[ab.JointSpec(type="free")],
                                       geoms=[ab.GeomSpec(type="box", size=(0.03, 0.06, 0.06), friction=friction)])],
                          gravity=(0, 0, 0), dt=K * 1e-3, dtype=dtype)
    bs = art.init_state(body, qd=np.array([v_box, 0, 0, 0, 0, 0.0]))
    cfg = contact.ContactConfig.create("forecast", band_capacity=0.0)
    return scene.build(m, mpm.init_state(m, x), bodies=[body], body_states=[bs], contact_model=cfg, substeps=K,
                       pose_mode=pose_mode)


def door_model(K, dt, dtype=None, damping=0.0):
    h = DOOR_HALF
    inertia = np.array([4 * (h[1] ** 2 + h[2] ** 2), 4 * (h[0] ** 2 + h[2] ** 2), 4 * (h[0] ** 2 + h[1] ** 2)]) / 12
    return ab.build_model([ab.BodySpec(name="door", pos=tuple(HINGE), mass=1.0, inertia=tuple(inertia),
                                       ipos=(h[0], 0, 0), joints=[ab.JointSpec(type="hinge", axis=(0, 1, 0),
                                                                               damping=damping)],
                                       geoms=[ab.GeomSpec(type="box", size=tuple(h), pos=(h[0], 0, 0),
                                                          friction=0.3, name="slab")])],
                          [ab.motor(0)], gravity=(0, 0, 0), dt=K * dt, dtype=dtype)


def door_ball(K=2, dt=2e-3, v_ball=1.0, dtype=None, damping=0.0, pose_mode="hold"):
    """An elastic ball (radius 0.1 m, ~1 kg, one control group) thrown +z at a hinged door; gravity off."""
    x, vol = mpm.sample_ball([0.55, 0.5, 0.48], 0.1, DX)
    v0 = np.zeros_like(x)
    v0[:, 2] = v_ball
    m = mpm.make_model(dim=3, n_grid=16, dt=dt, materials=[dict(kind="elastic", E=2e3, nu=0.3, rho=250.0)],
                       particle_x=x, particle_vol=vol, gravity=(0, 0, 0), particle_group=np.zeros(len(x), np.int32),
                       n_groups=1, particle_v=v0, particle_shards=1, dtype=dtype)
    cfg = contact.ContactConfig.create("forecast", band_capacity=0.0)
    return scene.build(m, mpm.init_state(m, x, v0), bodies=[door_model(K, dt, dtype, damping)], contact_model=cfg,
                       substeps=K, pose_mode=pose_mode)


def _cells(s):
    return jnp.floor(s.mpm.x / DX - 0.5)


def _fd(f, x0, d, h=FD_STEP):
    """Central difference of ``f(x) -> (loss, cells)`` along d, and whether it is clean:
    every particle stayed in its cell (at every step) between the two runs, and the
    difference with h / 3 agrees (no contact switch inside the FD interval: band entry,
    approach test, penetration push; seen on the door at h = 1e-4, 7e-4 off)."""
    def central(h):
        lp, cp = f(x0 + h * d)
        lm, cm = f(x0 - h * d)
        return float((lp - lm) / (2 * h)), bool(jnp.all(cp == cm))

    fd, same = central(h)
    fd3, same3 = central(h / 3)
    return fd, same and same3 and _rel(fd3, fd) <= FD_TOL


def _rel(a, b):
    return abs(a - b) / max(abs(b), 1e-300)


# ---------------------------------------------------------------------------
# builder
# ---------------------------------------------------------------------------


def test_build_validates_with_clear_errors():
    sc, st = box_block()
    m, s0 = sc.mpm, st.mpm
    body = sc.bodies[0]
    with pytest.raises(ValueError, match="contact_model: kind: unknown contact model 'magic'"):
        scene.build(m, s0, bodies=[body], contact_model="magic", substeps=2)
    with pytest.raises(ValueError, match=r"bodies\[0\]: its time step 0.002 s must be substeps x mpm dt = 3 x"):
        scene.build(m, s0, bodies=[body], substeps=3)
    far = art.init_state(body, q=np.array([0.5, 3.0, 0.5, 1, 0, 0, 0]))  # z-up thinking: 3 m "up"
    with pytest.raises(ValueError, match=r"bodies\[0\] geom 0 'geom0' \(box\): lies outside the MPM domain"):
        scene.build(m, s0, bodies=[body], body_states=[far], substeps=2)
    col = sdf.Collider.create(sdf.sphere(0.05), 0.5)
    with pytest.raises(ValueError, match=r"statics\[0\]: lies outside the MPM domain"):
        scene.build(m, s0, statics=[col], static_states=[sdf.ColliderState.create(jnp.array([0.5, -2.0, 0.5]))])
    with pytest.raises(ValueError, match="pose_mode"):
        scene.build(m, s0, bodies=[body], substeps=2, pose_mode="freeze")
    with pytest.raises(ValueError, match=r"body_contact\[0\]: unknown keys \['friction'\]"):
        scene.build(m, s0, bodies=[body], substeps=2, body_contact=[dict(friction=0.3)])
    with pytest.raises(ValueError, match=r"bodies\[0\]: dtype float32 differs"):
        scene.build(m, s0, bodies=[art.cast(body, jnp.float32)], substeps=2)
    with pytest.raises(ValueError, match="mpm_state"):
        scene.build(m, None)
    sheet = cloth.make_model(mesh.grid(4, 4, (0.2, 0.2), plane="xz"), k_stretch=10.0, k_bend=1e-4, density=0.1,
                             dt=2e-3)
    with pytest.raises(ValueError, match=r"cloths\[0\]: the cloth has no faces"):
        scene.build(m, s0, bodies=[body], cloths=[sheet.replace(faces_t=())], substeps=2)
    # a geom partly outside the domain is fine (a long door), a valid scene builds
    ok, _ = scene.build(m, s0, bodies=[body], substeps=2)
    assert ok.substeps == 2 and ok.has_contact


def test_actions_and_rollout_inputs_are_checked():
    sc, st = door_ball()
    with pytest.raises(ValueError, match=r"action.mpm: expected shape \(1, 3\)"):
        scene.step(sc, st, scene.SceneAction(mpm=jnp.zeros((2, 3))))
    with pytest.raises(ValueError, match=r"action.wrench\[0\]: expected shape \(1, 6\)"):
        scene.step(sc, st, scene.SceneAction(wrench=(jnp.zeros(6),)))
    with pytest.raises(ValueError, match=r"action.bodies: 2 entries for 1 systems"):
        scene.step(sc, st, scene.SceneAction(bodies=(None, None)))
    with pytest.raises(ValueError, match="leading axis of 3"):
        scene.rollout(sc, st, scene.SceneAction(mpm=jnp.zeros((3, 1, 3)), bodies=(jnp.zeros((4, 1)),)))
    with pytest.raises(ValueError, match="n_steps"):
        scene.rollout(sc, st)


def test_hold_actions_piecewise_constant():
    seg = scene.SceneAction(mpm=jnp.arange(6.0).reshape(2, 1, 3), wrench=(jnp.ones((2, 1, 6)),))
    full = scene.hold_actions(seg, 3)
    chex.assert_shape(full.mpm, (6, 1, 3))
    chex.assert_shape(full.wrench[0], (6, 1, 6))
    np.testing.assert_array_equal(full.mpm[:3], jnp.broadcast_to(seg.mpm[0], (3, 1, 3)))
    np.testing.assert_array_equal(full.mpm[3:], jnp.broadcast_to(seg.mpm[1], (3, 1, 3)))
    g = jax.grad(lambda a: jnp.sum(scene.hold_actions(scene.SceneAction(mpm=a), 3).mpm * jnp.arange(6.0)[:, None, None]))(seg.mpm)
    np.testing.assert_allclose(g[:, 0, 0], [0 + 1 + 2, 3 + 4 + 5])  # a segment's gradient: the sum over its steps
    with pytest.raises(ValueError, match="steps_per_segment"):
        scene.hold_actions(seg, 0)


def test_params_round_trip_and_friction_single_source():
    sc, st = door_ball()
    p = scene.get_params(sc)
    assert jax.tree.structure(scene.get_params(scene.apply_params(sc, p))) == jax.tree.structure(p)
    # the geom's friction lives in ArticulatedParams: the collider reads it from there
    p2 = p.replace(bodies=(p.bodies[0].replace(geom_friction=jnp.array([0.7])),),
                   body_contact=(p.body_contact[0].replace(softness=jnp.asarray(100.0)),),
                   mpm=p.mpm.replace(materials=p.mpm.materials.replace(E=jnp.array([3e3]))))
    sc2 = scene.apply_params(sc, p2)
    (col,) = scene.colliders(sc2)
    assert float(col.friction) == 0.7 and float(col.softness) == 100.0
    assert float(sc2.mpm.materials.E[0]) == 3e3
    with pytest.raises(ValueError, match=r"params.body_contact\[0\].d_hat: expected shape \(\)"):
        scene.apply_params(sc, p.replace(body_contact=(p.body_contact[0].replace(d_hat=jnp.zeros(2)),)))
    with pytest.raises(ValueError, match="params.geom_friction"):
        scene.apply_params(sc, p.replace(bodies=(p.bodies[0].replace(geom_friction=jnp.zeros(3)),)))
    with pytest.raises(ValueError, match=r"params.bodies: 0 entries for 1 systems"):
        scene.apply_params(sc, p.replace(bodies=()))
    # a static collider's friction is its sdf.Collider's, in contact.Params
    stat = sdf.Collider.create(sdf.half_space(), 0.4)
    sc3, _ = scene.build(sc.mpm, st.mpm, statics=[stat],
                         static_states=[sdf.ColliderState.create(jnp.array([0.5, 0.2, 0.5]))])
    assert float(scene.get_params(sc3).contact.friction[0]) == pytest.approx(0.4)


# ---------------------------------------------------------------------------
# composition: MPM-only scenes are mpm's substeps
# ---------------------------------------------------------------------------


def test_mpm_only_scene_is_mpm_rollout():
    x, vol = mpm.sample_box([0.4, 0.3, 0.4], [0.6, 0.5, 0.6], DX)
    grp = (x[:, 0] > 0.5).astype(np.int32)
    m = mpm.make_model(dim=3, n_grid=16, dt=1e-3, materials=[dict(kind="elastic", E=2e3, nu=0.3, rho=250.0)],
                       particle_x=x, particle_vol=vol, particle_group=grp, n_groups=2, particle_shards=1)
    s0 = mpm.init_state(m, x)
    K, T = 3, 4
    sc, st = scene.build(m, s0, substeps=K)
    assert not sc.has_contact
    forces = jnp.asarray(np.random.default_rng(0).normal(size=(T, 2, 3)) * 1e-3)
    a = scene.SceneAction(mpm=forces)

    @jax.jit
    def both(st, s0):
        ours = scene.rollout(sc, st, a)[0].mpm
        ref = mpm.rollout(m, s0, jnp.repeat(forces, K, axis=0))[0]
        return ours, ref

    ours, ref = both(st, s0)
    for f in ("x", "v", "F", "C"):
        np.testing.assert_allclose(getattr(ours, f), getattr(ref, f), rtol=0, atol=1e-14)
    # trace-time skipping: one scene step of K = 1 is one mpm.step, nothing more
    sc1, st1 = scene.build(m, s0, substeps=1)
    n_scene = len(jax.make_jaxpr(lambda s: scene.step(sc1, s, scene.SceneAction(mpm=forces[0])))(st1).eqns)
    n_mpm = len(jax.make_jaxpr(lambda s: mpm.step(m, s, forces[0]))(s0).eqns)
    assert n_scene == n_mpm


# ---------------------------------------------------------------------------
# the two coupled scenes, each compiled once (value_and_grad) for all its tests
# ---------------------------------------------------------------------------

BOX_K, BOX_T = 2, 20
DOOR_K, DOOR_T = 2, 25
N_THETA = 5  # door parameters: E, softness beta, geom friction, door mass (relative), ball speed scale


@functools.cache
def box_problem():
    """Box pushing the block ("hold" poses): an MPM loss of the per-step box wrench (T, 1, 6);
    aux = (cells per step, particle momentum per step, box momentum per step)."""
    sc, st = box_block(K=BOX_K, box_x=0.43, v_box=0.3, friction=0.3, pose_mode="hold")
    mp = mpm.particle_mass(sc.mpm)
    w_dir = jnp.asarray([1.0, 0.5, 0.2])
    m_box = sc.bodies[0].params.body_mass[0]

    def observe(s):
        return _cells(s), mpm.momentum(sc.mpm, s.mpm), m_box * s.bodies[0].qd[:3]

    def loss(w):
        fin, aux = scene.rollout(sc, st, scene.SceneAction(wrench=(w,)), observe=observe)
        v, x = fin.mpm.v, fin.mpm.x
        L = jnp.sum(mp * (v @ w_dir)) + jnp.sum(mp * jnp.sum(v**2, -1)) + 10 * jnp.sum(mp * (x[:, 1] - 0.45) ** 2)
        return L, aux

    return sc, st, jax.jit(jax.value_and_grad(loss, has_aux=True))


def _door_params(p0, th):
    mats = p0.mpm.materials.replace(E=p0.mpm.materials.E * (1 + th[0]))
    bc = p0.body_contact[0].replace(softness=p0.body_contact[0].softness * (1 + th[1]))
    bp = p0.bodies[0].replace(geom_friction=p0.bodies[0].geom_friction * (1 + th[2]),
                              body_mass=p0.bodies[0].body_mass * (1 + th[3]))
    return p0.replace(mpm=p0.mpm.replace(materials=mats), body_contact=(bc,), bodies=(bp,))


@functools.cache
def door_problem():
    """Ball and door (the default pose mode): a door-angle loss of (group forces (T, 1, 3),
    theta (N_THETA,)); aux = (cells, particle and door angular momentum about the hinge
    axis per step, final door q, final particle x)."""
    sc, st = door_ball(K=DOOR_K, pose_mode=scene.DEFAULT_POSE_MODE)
    p0 = scene.get_params(sc)
    door = sc.bodies[0]

    def loss(a, th):
        s = scene.apply_params(sc, _door_params(p0, th))
        s0 = st.replace(mpm=st.mpm.replace(v=st.mpm.v * (1 + th[4])))

        def observe(x):
            l_mpm = mpm.angular_momentum(s.mpm, x.mpm, about=HINGE)[1]
            l_door = art.mass_matrix(s.bodies[0], x.bodies[0].q)[0, 0] * x.bodies[0].qd[0]
            return _cells(x), l_mpm, l_door

        fin, (cells, l_mpm, l_door) = scene.rollout(s, s0, scene.SceneAction(mpm=a), observe=observe)
        return 100 * (fin.bodies[0].q[0] + 0.1) ** 2, (cells, l_mpm, l_door, fin.bodies[0].q, fin.mpm.x)

    del door
    return sc, st, loss, jax.jit(jax.value_and_grad(loss, argnums=(0, 1), has_aux=True))


# ---------------------------------------------------------------------------
# momentum bookkeeping (gravity off, float64)
# ---------------------------------------------------------------------------


def test_box_pushing_block_conserves_linear_momentum():
    sc, st, vg = box_problem()
    (_, (_, p_mpm, p_box)), _ = vg(jnp.zeros((BOX_T, 1, 6)))  # no wrench: an isolated system
    total0 = np.asarray(mpm.momentum(sc.mpm, st.mpm) + sc.bodies[0].params.body_mass[0] * st.bodies[0].qd[:3])
    total = np.asarray(p_mpm + p_box)
    drift = np.max(np.abs(total - total0)) / np.linalg.norm(total0)
    assert drift <= MOMENTUM_TOL, drift
    # contact happened: the box handed a good part of its momentum to the block
    assert p_mpm[-1, 0] > 0.2 * total0[0], (p_mpm[-1], total0)
    assert p_box[-1, 0] < 0.8 * total0[0]


def test_ball_hitting_door_angular_momentum_about_hinge():
    """The hinge's reaction has no moment about its own axis: the door's angular
    momentum about the axis changes by exactly the angular impulse the particles
    lose about that axis (APIC angular momentum, with the affine part)."""
    sc, st, _, vg = door_problem()
    (_, (_, l_mpm, l_door, q, _)), _ = vg(jnp.zeros((DOOR_T, 1, 3)), jnp.zeros(N_THETA))
    l_mpm0 = float(mpm.angular_momentum(sc.mpm, st.mpm, about=HINGE)[1])
    gained = np.asarray(l_door)  # the door starts at rest
    lost = l_mpm0 - np.asarray(l_mpm)
    assert abs(gained[-1]) > 0.3 * abs(l_mpm0), (gained[-1], l_mpm0)  # a real hit
    err = np.max(np.abs(gained - lost)) / abs(gained[-1])
    assert err <= MOMENTUM_TOL, err
    assert abs(float(q[0])) > 1e-3  # the door turned


# ---------------------------------------------------------------------------
# coupled gradients vs central finite differences (float64)
# ---------------------------------------------------------------------------


def test_gradient_mpm_loss_wrt_rigid_wrench_actions():
    """(1) rigid -> MPM: a loss on the block w.r.t. the box's per-step wrench (force and torque)."""
    _, _, vg = box_problem()
    w0 = jnp.zeros((BOX_T, 1, 6)).at[:, 0, 0].set(2.0).at[:, 0, 3:].set(jnp.array([0.01, 0.02, 0.03]))
    _, g = vg(w0)
    assert float(jnp.max(jnp.abs(g[..., :3]))) > 1e-4  # the forces matter ...
    assert float(jnp.max(jnp.abs(g[..., 3:]))) > 1e-7  # ... and so do the torques

    def at(w):
        (L, (cells, _, _)), _ = vg(w)
        return L, cells

    rng = np.random.default_rng(0)
    dirs = [jnp.asarray(rng.normal(size=w0.shape)) for _ in range(2)]
    dirs.append(jnp.zeros(w0.shape).at[..., 3:].set(jnp.asarray(rng.normal(size=(BOX_T, 1, 3)))))  # torques alone
    for d in dirs:
        fd, same = _fd(at, w0, d)
        assert same, "a particle changed cell or a contact switched inside the FD interval"
        assert _rel(float(jnp.sum(g * d)), fd) <= FD_TOL, (float(jnp.sum(g * d)), fd)


def test_gradient_door_angle_wrt_particle_forces_and_parameters():
    """(2) MPM -> rigid: a door-angle loss w.r.t. the ball's group forces (the door
    itself is not actuated; no gradient scaling), and (5) the same loss w.r.t. a
    material (E), a contact (softness beta) and rigid (geom friction, door mass)
    parameter."""
    _, _, _, vg = door_problem()
    a0 = jnp.zeros((DOOR_T, 1, 3)).at[:, 0, 2].set(0.05)
    th0 = jnp.zeros(N_THETA)
    _, (ga, gt) = vg(a0, th0)

    def at(a, th):
        (L, aux), _ = vg(a, th)
        return L, aux[0]

    rng = np.random.default_rng(1)
    for _ in range(2):
        d = jnp.asarray(rng.normal(size=a0.shape))
        fd, same = _fd(lambda a: at(a, th0), a0, d)
        assert same, "a particle changed cell or a contact switched inside the FD interval"
        assert _rel(float(jnp.sum(ga * d)), fd) <= FD_TOL, (float(jnp.sum(ga * d)), fd)
    for i, name in enumerate(("E", "softness", "geom_friction", "body_mass")):
        e = jnp.zeros(N_THETA).at[i].set(1.0)
        fd, same = _fd(lambda th: at(a0, th), th0, e)
        assert same, name
        assert abs(float(gt[i])) > 1e-5, name
        assert _rel(float(gt[i]), fd) <= FD_TOL, (name, float(gt[i]), fd)


# ---------------------------------------------------------------------------
# batching: vmap over traced values, and the batch sharded over two devices
# ---------------------------------------------------------------------------


def test_vmap_and_sharded_batch_equal_single_scenes():
    """Door scenes differing in gripper forces, E, softness, friction, door mass and
    initial ball speed: the vmapped batch, and the same batch sharded over two CPU
    devices, equal the separate calls."""
    _, _, loss, vg = door_problem()
    B = 4
    rng = np.random.default_rng(2)
    a = jnp.asarray(0.02 * rng.normal(size=(B, DOOR_T, 1, 3)))
    th = jnp.asarray(0.3 * rng.uniform(-1, 1, size=(B, N_THETA)))
    single = [vg(a[b], th[b])[0] for b in range(B)]  # (loss, aux) of each scene alone
    batched = jax.jit(jax.vmap(loss))
    out = batched(a, th)
    assert abs(float(single[0][1][3][0] - single[1][1][3][0])) > 1e-4  # the scenes do differ

    def check(out):
        for b in range(B):
            for got, want in zip(jax.tree.leaves(out), jax.tree.leaves(single[b])):
                scale = float(jnp.max(jnp.abs(want))) or 1.0
                np.testing.assert_allclose(got[b], want, rtol=BATCH_TOL, atol=BATCH_TOL * scale)

    check(out)
    devices = jax.devices()
    assert len(devices) >= 2
    shard = NamedSharding(Mesh(np.asarray(devices[:2]), ("batch",)), PartitionSpec("batch"))
    a_sh, th_sh = jax.device_put((a, th), shard)
    out_sh = batched(a_sh, th_sh)
    assert len(out_sh[0].sharding.device_set) == 2
    check(out_sh)


# ---------------------------------------------------------------------------
# long horizon in float32
# ---------------------------------------------------------------------------


def test_float32_gradient_through_1000_coupled_steps(capsys):
    """1,000 coupled steps (K = 1, 2 s) of the ball and a damped door: the float32
    gradient w.r.t. 20 piecewise-constant gripper forces is finite; its cosine
    similarity to float64 is reported (0.9999999999 seen)."""
    T, per = 1000, 50

    def make(dtype):
        sc, st = door_ball(K=1, dt=2e-3, v_ball=0.5, damping=0.05, dtype=dtype)

        def loss(a):
            fin, _ = scene.rollout(sc, st, scene.SceneAction(mpm=scene.hold_actions(a, per)), checkpoint="step")
            return (fin.bodies[0].q[0] + 0.3) ** 2 + jnp.mean(fin.mpm.x[:, 2])

        return jax.jit(jax.grad(loss))

    grads = {}
    for dtype in (jnp.float32, jnp.float64):
        g = make(dtype)(jnp.zeros((T // per, 1, 3), dtype))
        assert g.dtype == dtype
        grads[dtype] = np.asarray(g, np.float64).ravel()
    g32, g64 = grads[jnp.float32], grads[jnp.float64]
    assert np.all(np.isfinite(g32)) and np.linalg.norm(g64) > 0
    cos = float(g32 @ g64 / (np.linalg.norm(g32) * np.linalg.norm(g64)))
    with capsys.disabled():
        print(f"\n[scene] float32 vs float64 gradient through {T} coupled steps: cosine {cos:.10f}, "
              f"relative difference {np.linalg.norm(g32 - g64) / np.linalg.norm(g64):.2e}")
    assert cos > 0.99


# ---------------------------------------------------------------------------
# the documentation's batching example runs (two CPU devices)
# ---------------------------------------------------------------------------


def test_docs_batching_example_runs():
    text = (Path(__file__).resolve().parents[1] / "docs" / "coupled.md").read_text()
    blocks = re.findall(r"<!-- example: batch -->\s*```python\n(.*?)```", text, re.S)
    assert len(blocks) == 1, "docs/coupled.md must hold one '<!-- example: batch -->' python block"
    namespace: dict = {}
    exec(compile(blocks[0], "docs/coupled.md", "exec"), namespace)
    out = namespace["out"]
    assert len(out.sharding.device_set) == jax.device_count() == 2
    assert np.all(np.diff(np.asarray(out)) > 0)  # a harder push moves the block further
