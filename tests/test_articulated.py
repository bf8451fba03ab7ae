"""softmac_jax.articulated against MuJoCo (C bindings) as the oracle.

Groups (issue 4): 1 forward kinematics, 2 mass matrix and bias forces,
3 qacc for random states/controls/wrenches (constraints off), 4 a 1000-step
trajectory vs ``mj_step``, 5 gradients vs central finite differences,
6 stiff-PD stability and a finite gradient through an active limit,
7 energy conservation to the integrator's order; plus the coupling interface
(link poses/velocities), the parameter pytree and bad-input errors.

Compiled functions are module-level ``jax.jit`` objects, so each model
topology and dtype compiles once for the whole module.
"""

from __future__ import annotations

import dataclasses
import functools
import re
from pathlib import Path

import chex
import numpy as np
import pytest

import jax
import jax.flatten_util
import jax.numpy as jnp

mujoco = pytest.importorskip("mujoco")

from softmac_jax import articulated as art  # noqa: E402
from softmac_jax import articulated_build as ab  # noqa: E402
from softmac_jax import mjcf  # noqa: E402

MODELS_DIR = Path(mjcf.model_path("panda")).parent  # the package's models (package data)

# Tolerances (relative, ‖ours − MuJoCo‖ / ‖MuJoCo‖ per sample).
QACC_TOL = {"float64": 1e-10, "float32": 1e-4}  # issue 4; float64 is rounding-limited (~1e-14 seen)
KIN_TOL = {"float64": 1e-12, "float32": 1e-5}  # poses: a few float32 ulps through a 10-link chain
TRAJ_TOL = 1e-9  # 1000 steps of float64 rounding (1e-14 seen)
# Directional derivatives vs central differences in float64 with eps 1e-6, relative
# to |fd| plus the difference's round-off floor FD_NOISE / eps.
GRAD_TOL = 1e-6
FD_EPS = 1e-6
# Parameter gradients, one component at a time: the step is FD_EPS * max(|theta_i|,
# PARAM_STEP_FLOOR) (relative: the door's hinge inertia is 7.8e-6 kg m^2, where an
# absolute 1e-6 step errs by 1.6e-2), the tolerance PARAM_RTOL |fd_i| + FD_NOISE
# max(|loss|, 1) / step_i (loss round-off ~50 eps over the 20-step sums).
PARAM_STEP_FLOOR = 1e-2
PARAM_RTOL = 1e-5
FD_NOISE = 1e-14
TASK_MODELS = ("glass", "gripper", "door", "panda")
# The comparisons with MuJoCo (_probe, _rollout) compile at XLA's default level, as
# users get it.  Programs checked only against themselves (gradients vs central
# differences of the same compiled loss, the rollout contract's equalities, the
# energy drift) compile at LLVM -O0, where they build 3-6x faster: a miscompiled
# derivative there fails its FD check rather than hiding.
FAST = dict(compiler_options={"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True})
N_SAMPLES = 6


# ----------------------------------------------------------------------------
# Helpers
# ----------------------------------------------------------------------------


def _random_quat(rng):
    q = rng.normal(size=4)
    return q / np.linalg.norm(q)


def _fmt(v):
    return " ".join(f"{x:.6g}" for x in np.ravel(v))


def _inertial(rng):
    d = rng.uniform(0.1, 0.2, size=3)  # A + B >= C
    return (
        f'<inertial pos="{_fmt(rng.uniform(-0.1, 0.1, 3))}" quat="{_fmt(_random_quat(rng))}" '
        f'mass="{rng.uniform(0.5, 2.0):.6g}" diaginertia="{_fmt(d)}"/>'
    )


def _joint(rng, jtype, name):
    ax = rng.normal(size=3)
    return (
        f'<joint name="{name}" type="{jtype}" axis="{_fmt(ax)}" pos="{_fmt(rng.uniform(-0.1, 0.1, 3))}" '
        f'damping="{rng.uniform(0, 0.5):.4g}" armature="{rng.uniform(0, 0.05):.4g}" '
        + (f'stiffness="{rng.uniform(0, 2):.4g}" springref="{rng.uniform(-0.5, 0.5):.4g}" ' if jtype != "ball" else "")
        + (f'range="{-rng.uniform(0.5, 1):.4g} {rng.uniform(0.5, 1):.4g}"' if jtype != "ball" else "")
        + "/>"
    )


def _body(rng, name, inner):
    return (
        f'<body name="{name}" pos="{_fmt(rng.uniform(-0.3, 0.3, 3))}" quat="{_fmt(_random_quat(rng))}">'
        f"{_inertial(rng)}{inner}</body>"
    )


def random_tree_xml(seed: int) -> str:
    """Three random trees in one model: a 5-link hinge/slide chain, a branched
    tree with a ball root and two-joint links, and a free-floating tree;
    actuators of every affine kind."""
    rng = np.random.default_rng(seed)
    chain = ""
    for k in reversed(range(5)):
        chain = _body(rng, f"c{k}", _joint(rng, rng.choice(["hinge", "slide"]), f"cj{k}") + chain)
    leaf = _body(rng, "b3", _joint(rng, "hinge", "bj3"))
    two = _body(rng, "b1", _joint(rng, "hinge", "bj1a") + _joint(rng, "slide", "bj1b") + leaf)
    two2 = _body(rng, "b2", _joint(rng, "slide", "bj2a") + _joint(rng, "hinge", "bj2b"))
    branched = _body(rng, "b0", _joint(rng, "ball", "bj0") + two + two2)
    free = (
        f'<body name="f0" pos="0.5 0.2 1">{_inertial(rng)}<freejoint name="fj"/>'
        + _body(rng, "f1", _joint(rng, "hinge", "fj1"))
        + _body(rng, "f2", _joint(rng, "hinge", "fj2") + _body(rng, "f3", _joint(rng, "slide", "fj3")))
        + "</body>"
    )
    actuators = (
        '<motor joint="cj0" gear="1.7"/>'
        '<position joint="cj2" kp="30" kv="2" forcerange="-3 3"/>'
        '<velocity joint="bj1a" kv="4" ctrlrange="-0.5 0.5"/>'
        '<general joint="fj1" gaintype="affine" gainprm="2 0.5 0.3" biastype="affine" biasprm="0.1 -3 -0.2"/>'
        '<position joint="bj3" kp="10" gear="0.5" ctrlrange="-1 1"/>'
    )
    return (
        '<mujoco model="random"><compiler autolimits="true"/><option timestep="0.002" integrator="Euler"/>'
        f'<worldbody>{chain}{branched}{free}</worldbody><actuator>{actuators}</actuator></mujoco>'
    )


def _mj(source):
    m = mjcf.compile_mjmodel(source)
    m.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_CONSTRAINT)
    return m


def _random_inputs(m, rng):
    q = m.qpos0.copy()
    for j in range(m.njnt):
        t, a = m.jnt_type[j], m.jnt_qposadr[j]
        if t == mujoco.mjtJoint.mjJNT_FREE:
            q[a : a + 3] += rng.normal(size=3) * 0.3
            q[a + 3 : a + 7] = _random_quat(rng)
        elif t == mujoco.mjtJoint.mjJNT_BALL:
            q[a : a + 4] = _random_quat(rng)
        else:
            q[a] = rng.uniform(-1.0, 1.0)
    return q, rng.normal(size=m.nv), rng.normal(size=m.nu), rng.normal(size=(m.nbody - 1, 6))


def _mj_reference(m, q, qd, u, w):
    d = mujoco.MjData(m)
    d.qpos[:], d.qvel[:], d.ctrl[:], d.xfrc_applied[1:] = q, qd, u, w
    mujoco.mj_forward(m, d)
    mass = np.zeros((m.nv, m.nv))
    mujoco.mj_fullM(m, d, mass)
    vel = np.zeros((m.nbody - 1, 6))
    for b in range(1, m.nbody):
        mujoco.mj_objectVelocity(m, d, mujoco.mjtObj.mjOBJ_BODY, b, vel[b - 1], 0)
    return dict(
        xpos=d.xpos[1:].copy(),
        xmat=d.xmat[1:].reshape(-1, 3, 3).copy(),
        xipos=d.xipos[1:].copy(),
        mass=mass,
        bias=d.qfrc_bias.copy(),
        qacc=d.qacc.copy(),
        ang_vel=vel[:, :3],
        vel=vel[:, 3:],
        qd=np.asarray(qd, np.float64).copy(),
    )


def _probe_one(model, q, qd, u, w):
    state = art.ArticulatedState(q=q, qd=qd)
    kin = art.kinematics(model, q)
    dyn = art.dynamics(model, state, u, w)
    links = art.link_states(model, state)
    return dict(
        xpos=kin.xpos,
        xmat=kin.xmat,
        xipos=kin.xipos,
        mass=dyn.mass_matrix,
        bias=dyn.qfrc_bias,
        qacc=dyn.qacc,
        ang_vel=links.ang_vel,
        vel=links.vel,
        quat=links.quat,
    )


_probe = jax.jit(jax.vmap(_probe_one, in_axes=(None, 0, 0, 0, 0)))


def _rel(a, b):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return np.linalg.norm(a - b) / max(np.linalg.norm(b), 1e-300)


@pytest.fixture(scope="module", params=TASK_MODELS + ("random0",))
def case(request):
    """(name, MjModel, samples, MuJoCo references) for one model."""
    name = request.param
    if name.startswith("random"):
        m = _mj(random_tree_xml(int(name[-1])))
    else:
        m = _mj(MODELS_DIR / f"{name}.xml")
    rng = np.random.default_rng(7)
    samples = [_random_inputs(m, rng) for _ in range(N_SAMPLES)]
    refs = [_mj_reference(m, *s) for s in samples]
    return name, m, samples, refs


@pytest.fixture(scope="module", params=["float64", "float32"])
def probed(case, request):
    """Our outputs for the case's samples, in one dtype."""
    name, m, samples, refs = case
    dtype = jnp.dtype(request.param)
    model = mjcf.from_mjmodel(m, dtype=dtype, limits=False)
    batch = [jnp.asarray(np.stack([s[k] for s in samples]), dtype) for k in range(4)]
    out = jax.device_get(_probe(model, *batch))
    return name, request.param, out, refs


# ----------------------------------------------------------------------------
# 1–3: kinematics, mass matrix, bias, qacc (and link velocities) vs mj_forward
# ----------------------------------------------------------------------------


def _max_rel(out, refs, key, floor=None):
    """Worst relative error over the samples; ``floor(ref)`` bounds the
    denominator from below where the reference may vanish."""
    errs = []
    for i, r in enumerate(refs):
        a, b = np.asarray(out[key][i], np.float64), r[key]
        den = max(np.linalg.norm(b), floor(r) if floor else 0.0, 1e-300)
        errs.append(np.linalg.norm(a - b) / den)
    return max(errs)


def _force_scale(ref):
    """Natural size of a generalized force: ‖M‖ (‖q̇‖² + g) (the door's bias
    vanishes exactly: its COM is on the hinge axis)."""
    return np.linalg.norm(ref["mass"]) * (np.linalg.norm(ref["qd"]) ** 2 + 9.81)


def _vel_scale(ref):
    """Natural size of a link COM velocity: ‖ω‖ times the links' largest COM distance
    from the origin.  The door's COM velocity vanishes exactly (its COM is on the
    hinge axis), so a relative error against it alone divides round-off (1e-18 m/s
    seen) by zero."""
    return np.linalg.norm(ref["ang_vel"]) * np.max(np.linalg.norm(ref["xipos"], axis=-1))


def test_forward_kinematics(probed):
    name, dt, out, refs = probed
    assert out["xpos"].dtype == jnp.dtype(dt)
    for key in ("xpos", "xmat", "xipos"):
        assert _max_rel(out, refs, key) <= KIN_TOL[dt], (name, dt, key)


def test_mass_matrix_and_bias(probed):
    name, dt, out, refs = probed
    assert _max_rel(out, refs, "mass") <= QACC_TOL[dt], (name, dt)
    assert _max_rel(out, refs, "bias", _force_scale) <= QACC_TOL[dt], (name, dt)


def test_qacc(probed):
    name, dt, out, refs = probed
    assert out["qacc"].dtype == jnp.dtype(dt)
    assert _max_rel(out, refs, "qacc") <= QACC_TOL[dt], (name, dt)


def test_link_velocities_and_quat(probed):
    """The coupling interface: COM velocity and angular velocity of each link
    (``mj_objectVelocity``), and the quaternion of ``rot``."""
    name, dt, out, refs = probed
    assert _max_rel(out, refs, "vel", _vel_scale) <= QACC_TOL[dt], (name, dt)
    assert _max_rel(out, refs, "ang_vel") <= QACC_TOL[dt], (name, dt)
    for i, r in enumerate(refs):
        mats = np.stack([np.zeros(9)] * len(r["xmat"]))
        for b, quat in enumerate(np.asarray(out["quat"][i], np.float64)):
            mujoco.mju_quat2Mat(mats[b], quat)
        assert _rel(mats.reshape(-1, 3, 3), r["xmat"]) <= KIN_TOL[dt] * 10


# ----------------------------------------------------------------------------
# 4: 1000-step trajectory vs mj_step
# ----------------------------------------------------------------------------

def _states(s):
    """Rollout observation: the whole state (stacked trajectory)."""
    return s


_rollout = jax.jit(functools.partial(art.rollout, observe=_states))


@pytest.mark.parametrize("name", TASK_MODELS)
def test_trajectory_vs_mj_step(name):
    m = _mj(MODELS_DIR / f"{name}.xml")
    model = mjcf.from_mjmodel(m, dtype=jnp.float64, limits=False)
    rng = np.random.default_rng(3)
    steps = 1000
    qd0 = rng.normal(size=m.nv) * 0.5
    u0 = rng.normal(size=m.nu) * 0.3 + (m.qpos0[: m.nu] if name == "panda" else 0.0)
    ctrl = u0 + 0.1 * np.sin(np.arange(steps)[:, None] * 0.01 + np.arange(m.nu))
    wrench = rng.normal(size=(steps, m.nbody - 1, 6)) * 0.01
    _assert_trajectory_matches_mj_step(m, model, qd0, ctrl, wrench)


def _assert_trajectory_matches_mj_step(m, model, qd0, ctrl, wrench):
    """Our rollout vs ``mj_step`` from rest pose with velocities qd0, controls ctrl (T, nu) and
    link wrenches (T, nbody - 1, 6): (q, qd) per step within TRAJ_TOL of each column's scale."""
    d = mujoco.MjData(m)
    d.qvel[:] = qd0
    ref = np.zeros((len(ctrl), m.nq + m.nv))
    for t in range(len(ctrl)):
        d.ctrl[:], d.xfrc_applied[1:] = ctrl[t], wrench[t]
        mujoco.mj_step(m, d)
        ref[t] = np.concatenate([d.qpos, d.qvel])
    _, traj = _rollout(model, art.init_state(model, qd=qd0), ctrl, wrench)
    ours = np.concatenate([traj.q, traj.qd], axis=1)
    scale = np.maximum(np.abs(ref).max(axis=0), 1e-12)
    assert np.max(np.abs(ours - ref) / scale) <= TRAJ_TOL


@pytest.mark.parametrize("seed", [1, 2])
def test_random_tree_trajectory_vs_mj_step(seed):
    """Random trees (hinge/slide chain, a ball-rooted branched tree, a free-floating tree,
    every actuator kind) of other seeds than the probes' over 500 ``mj_step`` steps with
    random controls and link wrenches: the ball and free joints' quaternions included."""
    m = _mj(random_tree_xml(seed))
    model = mjcf.from_mjmodel(m, dtype=jnp.float64, limits=False)
    rng = np.random.default_rng(10 + seed)
    steps = 500
    qd0 = rng.normal(size=m.nv) * 0.5
    ctrl = rng.normal(size=m.nu) * 0.3 + 0.1 * np.sin(np.arange(steps)[:, None] * 0.02 + np.arange(m.nu))
    wrench = rng.normal(size=(steps, m.nbody - 1, 6)) * 0.01
    assert np.any(m.jnt_type == mujoco.mjtJoint.mjJNT_BALL) and np.any(m.jnt_type == mujoco.mjtJoint.mjJNT_FREE)
    _assert_trajectory_matches_mj_step(m, model, qd0, ctrl, wrench)


# ----------------------------------------------------------------------------
# 5: gradients vs central finite differences (float64)
# ----------------------------------------------------------------------------

GRAD_STEPS = 20


def _traj_loss(params, model, ctrl, wrench, q0, qd0, weights):
    model = art.apply_params(model, params)
    _, traj = art.rollout(model, art.ArticulatedState(q=q0, qd=qd0), ctrl, wrench, observe=_states)
    return jnp.sum(weights[0] * traj.q) + jnp.sum(weights[1] * traj.qd)


# gradients w.r.t. (params, ctrl, wrench, q0, qd0): one compile per model
_loss_and_grad = jax.jit(jax.value_and_grad(_traj_loss, argnums=(0, 2, 3, 4, 5)), **FAST)


def _check_directional_derivatives(model, args, weights, rng, which=(1, 2, 3, 4), n_dir=2):
    """AD directional derivatives vs central differences for args[k], k in which
    (args = [params, ctrl, wrench, q0, qd0])."""
    args = [args[0]] + [np.asarray(a) for a in args[1:]]  # host arithmetic below: no eager compiles
    value, grads = _loss_and_grad(args[0], model, *args[1:], weights)
    grads = jax.device_get(grads)
    floor = FD_NOISE * max(abs(float(value)), 1.0) / FD_EPS

    def loss(a):
        return float(_loss_and_grad(a[0], model, *a[1:], weights)[0])

    for k in which:
        g = grads[k]
        if g.size == 0:
            continue
        assert np.all(np.isfinite(g))
        for _ in range(n_dir):
            v = rng.normal(size=g.shape)
            v /= np.linalg.norm(v)
            plus = [a + FD_EPS * v if i == k else a for i, a in enumerate(args)]
            minus = [a - FD_EPS * v if i == k else a for i, a in enumerate(args)]
            fd = (loss(plus) - loss(minus)) / (2 * FD_EPS)
            ad = float(np.sum(g * v))
            assert abs(ad - fd) <= GRAD_TOL * abs(fd) + floor, (k, ad, fd)
    return grads


def _check_param_gradients(model, args, weights):
    """Every component of every ArticulatedParams leaf: AD vs central differences
    (step and tolerance per component, see PARAM_RTOL), through the compiled
    _loss_and_grad.  Returns {leaf name: max |gradient|} so that a caller can
    check which groups took part."""
    args = [args[0]] + [np.asarray(a) for a in args[1:]]
    value, grads = _loss_and_grad(args[0], model, *args[1:], weights)
    flat, unravel = jax.flatten_util.ravel_pytree(args[0])
    flat, g_flat = np.asarray(flat), np.asarray(jax.flatten_util.ravel_pytree(grads[0])[0])
    names = np.concatenate([[f.name] * np.size(getattr(args[0], f.name)) for f in dataclasses.fields(args[0])])
    assert len(names) == len(flat)  # ravel_pytree follows the field order
    h = FD_EPS * np.maximum(np.abs(flat), PARAM_STEP_FLOOR)
    vals = np.zeros((2, len(flat)))
    for i in range(len(flat)):
        for k, sgn in enumerate((1.0, -1.0)):
            t = flat.copy()
            t[i] += sgn * h[i]
            vals[k, i] = float(_loss_and_grad(unravel(t), model, *args[1:], weights)[0])
    fd = (vals[0] - vals[1]) / (2 * h)
    tol = PARAM_RTOL * np.abs(fd) + FD_NOISE * max(abs(float(value)), 1.0) / h
    bad = np.abs(g_flat - fd) > tol
    assert not bad.any(), [(n, g, f) for n, g, f in zip(names[bad], g_flat[bad], fd[bad])]
    return {str(n): float(np.abs(g_flat[names == n]).max()) for n in dict.fromkeys(names)}


# Parameter groups whose gradients the per-component check sees non-zero (pose,
# joint axis, damping, armature, stiffness, actuator gains, gravity on the
# gripper; inertia and the limit parameters on the door in its stop).
GRIPPER_GROUPS = ("body_quat", "body_mass", "jnt_axis", "jnt_stiffness", "dof_damping", "dof_armature",
                  "actuator_gear", "actuator_gain", "actuator_bias", "gravity", "dt")
DOOR_GROUPS = ("body_inertia", "jnt_axis", "jnt_stiffness", "jnt_range", "jnt_limit_timeconst",
               "jnt_limit_dampratio", "jnt_limit_stiffness", "jnt_limit_damping", "jnt_limit_width",
               "dof_damping", "dof_armature", "dt")


@pytest.mark.parametrize("name", ("glass", "gripper", "panda"))  # door: test_gradient_through_active_limit
def test_gradients_vs_finite_differences(name):
    m = _mj(MODELS_DIR / f"{name}.xml")
    model = mjcf.from_mjmodel(m, dtype=jnp.float64, limits=False)
    rng = np.random.default_rng(11)
    t_steps = GRAD_STEPS
    args = [
        art.get_params(model),
        rng.normal(size=(t_steps, m.nu)) * 0.3 + (m.qpos0[: m.nu] if name == "panda" else 0.0),
        rng.normal(size=(t_steps, m.nbody - 1, 6)) * 0.1,
        _random_inputs(m, rng)[0],
        rng.normal(size=m.nv) * 0.5,
    ]
    weights = (rng.normal(size=(t_steps, m.nq)), rng.normal(size=(t_steps, m.nv)))
    grads = _check_directional_derivatives(model, args, weights, rng)
    for leaf in jax.tree.leaves(grads[0]):
        assert np.all(np.isfinite(leaf))
    if name == "gripper":  # the small model: every parameter component vs FD
        seen = _check_param_gradients(model, args, weights)
        for group in GRIPPER_GROUPS:  # ... and these groups did take part
            assert seen[group] > 0, group


def test_mass_gradient_identifies_parameters():
    """jax.grad through the parameter pytree: x = (u/m) dt² n(n+1)/2 for
    semi-implicit Euler from rest, so ∂x/∂m = −x/m."""
    model = mjcf.load_model("gripper", dtype=jnp.float64, limits=False)  # same program as above
    t_steps = GRAD_STEPS
    w_q = np.zeros((t_steps, 2))
    w_q[-1, 0] = 1.0
    ctrl = np.tile([0.5, -0.5], (t_steps, 1))
    x, grads = _loss_and_grad(art.get_params(model), model, ctrl, np.zeros((t_steps, 3, 6)), np.zeros(2),
                              np.zeros(2), (w_q, np.zeros((t_steps, 2))))
    dt = float(model.params.dt)
    assert float(x) == pytest.approx(0.5 / 1.0 * dt**2 * t_steps * (t_steps + 1) / 2, rel=1e-12)
    assert float(grads[0].body_mass[1]) == pytest.approx(-float(x) / 1.0, rel=1e-9)
    assert float(grads[0].body_mass[2]) == 0.0
    assert float(grads[0].dt) == pytest.approx(2 * float(x) / dt, rel=1e-9)


# ----------------------------------------------------------------------------
# 6: stiff PD stability; gradient through an active joint limit
# ----------------------------------------------------------------------------


def _stiff_gripper(integrator):
    finger = dict(mass=0.03, inertia=(1e-5, 1e-5, 1e-5))
    bodies = [
        ab.BodySpec(name="palm", mass=0.1, inertia=(1e-3, 1e-3, 1e-3)),
        ab.BodySpec(name="left", parent=0, pos=(0, 0.05, 0), joints=[ab.JointSpec("slide", axis=(0, 1, 0), name="l")], **finger),
        ab.BodySpec(name="right", parent=0, pos=(0, -0.05, 0), joints=[ab.JointSpec("slide", axis=(0, -1, 0), name="r")], **finger),
    ]
    acts = [ab.position_servo("l", kp=2000.0, kv=50.0), ab.position_servo("r", kp=2000.0, kv=50.0)]
    # gravity along -z, across the y-sliding fingers, as before the builder's default became y-up
    return ab.build_model(bodies, acts, gravity=(0, 0, -9.81), dt=2e-3, integrator=integrator, dtype=jnp.float32)


def test_stiff_pd_implicit_is_stable_explicit_diverges():
    target = np.array([0.02, 0.02], np.float32)
    ctrl = np.tile(target, (500, 1))
    implicit = _stiff_gripper("implicit_pd")
    final, _ = _rollout(implicit, art.init_state(implicit), ctrl, None)
    assert final.q.dtype == jnp.float32
    # kp·Δx balances gravity on y-sliding fingers? gravity is along -z: no static offset
    np.testing.assert_allclose(final.q, target, rtol=0, atol=1e-4)
    assert float(np.max(np.abs(final.qd))) < 1e-3
    explicit = _stiff_gripper("euler")  # joint damping only is implicit: the servo is explicit
    final_e, _ = _rollout(explicit, art.init_state(explicit), ctrl, None)
    assert not bool(np.all(np.abs(np.asarray(final_e.q)) < 1.0))  # diverged (or overflowed)


def _door_with_stop(integrator):
    model = mjcf.load_model("door", dtype=jnp.float64, integrator=integrator)
    params = art.get_params(model).replace(jnt_range=jnp.asarray(np.array([[-0.3, 0.3]])))  # params are data
    return art.apply_params(model, params)


@pytest.mark.parametrize("integrator", ["euler", "implicit_pd"])
def test_door_rests_in_soft_stop(integrator):
    """Pushed into its stop by a torque τ the door rests at range + τ/k + w/2."""
    model = _door_with_stop(integrator)
    torque, steps = 2e-4, 1000
    wrench = np.zeros((steps, 1, 6))
    wrench[:, 0, 4] = torque
    final, _ = _rollout(model, art.init_state(model), np.zeros((steps, 0)), wrench)
    m = mjcf.compile_mjmodel(MODELS_DIR / "door.xml")
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    m_jj = np.zeros((1, 1))
    mujoco.mj_fullM(m, d, m_jj)
    tau = float(model.params.jnt_limit_timeconst[0])
    k = m_jj[0, 0] / tau**2  # default penalty: M_jj / τ²
    width = float(model.params.jnt_limit_width[0])
    np.testing.assert_allclose(float(final.q[0]), 0.3 + torque / k + 0.5 * width, rtol=1e-3)
    assert abs(float(final.qd[0])) < 1e-3


def _damped_spring_slide(integrator):
    """One slide joint (m = 0.5 kg, armature 0.1 kg, damping 3 N s/m, spring 40 N/m),
    a motor, no gravity: every term of the step is a scalar."""
    body = ab.BodySpec(name="cart", mass=0.5, inertia=(1e-3, 1e-3, 1e-3),
                       joints=[ab.JointSpec("slide", axis=(1, 0, 0), damping=3.0, armature=0.1, stiffness=40.0,
                                            name="x")])
    return ab.build_model([body], [ab.motor("x")], gravity=(0, 0, 0), dt=0.01, integrator=integrator,
                          dtype=jnp.float64)


@pytest.mark.parametrize("integrator", ["explicit", "euler"])
def test_scalar_integrators_match_their_recurrences(integrator):
    """``"explicit"``: M q'' = f; ``"euler"``: (M + dt D) q'' = f (MuJoCo's implicit
    damping), then q' += dt q'', q += dt q', on a 1-DoF damped spring driven by a
    motor: 100 steps against the numpy recurrence (round-off only), and the two
    integrators differ (by 2.9 % of the largest |q| here)."""
    m, d, k, dt, n = 0.6, 3.0, 40.0, 0.01, 100
    u = 2.0 * np.sin(0.3 * np.arange(n))
    ref = {}
    for name in ("explicit", "euler"):
        q, qd, qs = 0.05, -0.2, []
        for t in range(n):
            f = u[t] - d * qd - k * q
            qd = qd + dt * f / (m + (dt * d if name == "euler" else 0.0))
            q = q + dt * qd
            qs.append(q)
        ref[name] = np.array(qs)
    model = _damped_spring_slide(integrator)
    _, traj = _rollout(model, art.init_state(model, q=[0.05], qd=[-0.2]), u[:, None], None)
    np.testing.assert_allclose(np.asarray(traj.q[:, 0]), ref[integrator], rtol=0, atol=1e-13)
    other = ref["euler" if integrator == "explicit" else "explicit"]
    assert np.max(np.abs(other - ref[integrator])) > 0.01 * np.max(np.abs(ref[integrator]))


def test_gradient_through_active_limit():
    """The door hits its stop during the rollout: gradients are finite and
    match central differences (inputs along random directions, every parameter
    component, the limit parameters included); a stiffer stop means less penetration."""
    model = _door_with_stop("euler")
    rng = np.random.default_rng(5)
    t_steps = GRAD_STEPS
    wrench = np.zeros((t_steps, 1, 6))
    wrench[:, 0, 4] = 2e-4
    args = [art.get_params(model), np.zeros((t_steps, 0)), wrench, np.array([0.29]), np.array([2.0])]
    w_q = np.zeros((t_steps, 1))
    w_q[-1, 0] = 1.0
    weights = (w_q, np.zeros((t_steps, 1)))
    angle, grads = _loss_and_grad(*args[:1], model, *args[1:], weights)
    assert float(angle) > 0.3 + float(model.params.jnt_limit_width[0])  # deep in the stop
    _check_directional_derivatives(model, args, weights, rng, which=(2, 3, 4), n_dir=3)
    for leaf in jax.tree.leaves(grads[0]):
        assert np.all(np.isfinite(leaf))
    seen = _check_param_gradients(model, args, weights)  # every parameter component vs FD
    for group in DOOR_GROUPS:
        assert seen[group] > 0, group
    assert float(grads[0].jnt_limit_stiffness[0]) < 0
    assert float(grads[0].jnt_limit_timeconst[0]) > 0


# ----------------------------------------------------------------------------
# 7: energy conservation to first order
# ----------------------------------------------------------------------------

ENERGY_STEPS = 500


def _energy_traj_one(model, state):
    e0 = sum(art.energy(model, state))
    final, traj = art.rollout(model, state, jnp.zeros((ENERGY_STEPS, 0), model.dtype), None, observe=_states)
    kin, pot = jax.vmap(art.energy, in_axes=(None, 0))(model, traj)
    return final, e0, kin + pot


_energy_traj = jax.jit(_energy_traj_one, **FAST)


def _max_energy_error(model, state, dt, chunks):
    model = model.replace(params=model.params.replace(dt=jnp.asarray(dt, model.dtype)))
    errs, e0 = [], None
    for _ in range(chunks):
        state, e_start, e = _energy_traj(model, state)
        e0 = e_start if e0 is None else e0
        errs.append(float(np.max(np.abs(np.asarray(e) - float(e0)))))
    return max(errs) / abs(float(e0))


def test_energy_pendulum_first_order():
    bodies = [
        ab.BodySpec(name="bob", pos=(0, 0, 1), mass=1.0, inertia=(1e-3, 1e-3, 1e-3), ipos=(0.5, 0, 0),
                    joints=[ab.JointSpec("hinge", axis=(0, 1, 0))])
    ]
    model = ab.build_model(bodies, gravity=(0, 0, -9.81), dtype=jnp.float64)
    state = art.init_state(model, q=[0.3], qd=[2.0])
    err1 = _max_energy_error(model, state, 2e-3, 1)  # 1 s
    err2 = _max_energy_error(model, state, 1e-3, 2)  # 1 s at half the step
    assert err1 < 2e-2
    assert 1.6 < err1 / err2 < 2.5, (err1, err2)


def test_energy_free_body_tumbling_first_order():
    bodies = [ab.BodySpec(name="box", mass=2.0, inertia=(0.1, 0.2, 0.3), joints=[ab.JointSpec("free")])]
    model = ab.build_model(bodies, gravity=(0, 0, 0), dtype=jnp.float64)
    qd = np.array([0.3, -0.2, 0.1, 0.2, 3.0, 0.2])  # near the unstable intermediate axis: tumbles
    state = art.init_state(model, qd=qd)
    err1 = _max_energy_error(model, state, 2e-3, 1)
    err2 = _max_energy_error(model, state, 1e-3, 2)
    assert err1 < 2e-2
    assert 1.6 < err1 / err2 < 2.5, (err1, err2)


# ----------------------------------------------------------------------------
# Builder, parameters, coupling interface, errors
# ----------------------------------------------------------------------------


def test_programmatic_glass_matches_mjcf():
    ref = mjcf.load_model("glass", dtype=jnp.float64, geoms="none")  # links only (geoms: test_geoms.py)
    body = ab.BodySpec(name="glass", pos=(0.70, 0.3149, 0.50), mass=2.2687, inertia=(0.0343, 0.0100, 0.0343),
                       joints=[ab.JointSpec("free", name="glass_free")])
    built = ab.build_model([body], gravity=(0, -9.8, 0), dt=1e-3, dtype=jnp.float64)
    assert built.jnt_type == ref.jnt_type and built.body_parent == ref.body_parent
    for a, b in zip(jax.tree.leaves(built.params), jax.tree.leaves(ref.params)):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-15)


def test_wrench_convention_and_point_velocity():
    """A constant pure force at the COM accelerates the glass without spinning
    it (MuJoCo's xfrc_applied convention); the rigid velocity field is
    v_com + ω × r.  Reuses the compiled trajectory and probe programs."""
    m = _mj(MODELS_DIR / "glass.xml")
    model = mjcf.from_mjmodel(m, dtype=jnp.float64, limits=False)
    steps, force = 1000, np.array([1.0, 2.0, 3.0])
    qd0 = np.array([0.1, 0.2, 0.3, 0.0, 0.0, 0.0])
    wrench = np.zeros((steps, 1, 6))
    wrench[:, 0, :3] = force
    final, _ = _rollout(model, art.init_state(model, qd=qd0), np.zeros((steps, 0)), wrench)
    tile = lambda x: np.tile(np.asarray(x)[None], (N_SAMPLES,) + (1,) * np.ndim(x))  # noqa: E731
    out = jax.device_get(_probe(model, tile(final.q), tile(final.qd), np.zeros((N_SAMPLES, 0)), tile(wrench[0])))
    mass = float(model.params.body_mass[0])
    expected = qd0[:3] + steps * float(model.params.dt) * (force / mass + np.asarray(model.params.gravity))
    np.testing.assert_allclose(out["vel"][0, 0], expected, rtol=1e-12)
    np.testing.assert_allclose(out["ang_vel"][0, 0], 0.0, rtol=0, atol=1e-14)
    links = art.LinkStates(
        pos=out["xpos"][0], quat=out["quat"][0], rot=out["xmat"][0], com=out["xipos"][0],
        vel=out["vel"][0], ang_vel=np.array([[0.0, 0.0, 2.0]]),
    )
    x = links.com[0] + np.array([[0.1, 0.0, 0.0]])
    np.testing.assert_allclose(art.point_velocity(links, 0, x)[0], links.vel[0] + np.array([0.0, 0.2, 0.0]))


def test_bad_inputs():
    ok = ab.BodySpec(name="a", joints=[ab.JointSpec("hinge", name="h")])
    with pytest.raises(ValueError, match="joint type"):
        ab.build_model([ab.BodySpec(joints=[ab.JointSpec("screw")])])
    with pytest.raises(ValueError, match="mass"):
        ab.build_model([ab.BodySpec(mass=0.0, joints=[ab.JointSpec("hinge")])])
    with pytest.raises(ValueError, match="inertia"):
        ab.build_model([ab.BodySpec(inertia=(1.0, -1.0, 1.0), joints=[ab.JointSpec("hinge")])])
    with pytest.raises(ValueError, match="no joint named"):
        ab.build_model([ok], [ab.motor("missing")])
    with pytest.raises(ValueError, match="integrator"):
        ab.build_model([ok], integrator="rk4")
    model = ab.build_model([ok], [ab.motor("h")], dtype=jnp.float64)
    state = art.init_state(model)
    with pytest.raises(ValueError, match="action"):  # the argument was called ctrl
        art.step(model, state, np.zeros(2))
    with pytest.raises(ValueError, match="f_ext"):  # the argument was called wrench
        art.step(model, state, np.zeros(1), np.zeros((1, 3)))
    with pytest.raises(ValueError, match="state.q"):
        art.step(model, art.ArticulatedState(q=np.zeros(2), qd=np.zeros(1)), np.zeros(1))
    eq = (
        '<mujoco><worldbody><body name="a"><joint name="j1"/><geom size="0.1"/></body>'
        '<body name="b"><joint name="j2"/><geom size="0.1"/></body></worldbody>'
        '<equality><joint joint1="j1" joint2="j2"/></equality></mujoco>'
    )
    with pytest.raises(ValueError, match="eq_type"):
        mjcf.load_mjcf(eq)
    tendon = (
        '<mujoco><worldbody><body name="a"><joint name="j1"/><geom size="0.1"/></body></worldbody>'
        '<tendon><fixed name="t"><joint joint="j1" coef="1"/></fixed></tendon></mujoco>'
    )
    with pytest.raises(ValueError, match="tendon"):
        mjcf.load_mjcf(tendon)


# ----------------------------------------------------------------------------
# The engine contract (issue 12): rollout, step_with_info, modules
# ----------------------------------------------------------------------------


def test_rollout_contract():
    """observe=None records nothing; n_steps without inputs; a checkpoint policy
    (K = 3 over 7 steps: segments and a remainder) gives the same final state and
    gradient as none (the policies themselves: tests of scan in test_mpm);
    inconsistent lengths are rejected."""
    model = mjcf.load_model("gripper", dtype=jnp.float64, limits=False)
    state = art.init_state(model, qd=[0.1, -0.2])
    actions = np.tile([0.5, -0.3], (7, 1))

    def final_q(a, policy):
        final, obs = art.rollout(model, state, a, None, checkpoint=policy)
        assert obs is None
        return jnp.sum(final.q)

    vg = jax.jit(jax.value_and_grad(final_q), static_argnums=1, **FAST)
    ref = vg(actions, "none")
    for policy in (3,):
        val, grad = vg(actions, policy)
        np.testing.assert_allclose(val, ref[0], rtol=1e-14)
        np.testing.assert_allclose(grad, ref[1], rtol=1e-12)
    final, traj = jax.jit(functools.partial(art.rollout, n_steps=4, observe=_states), **FAST)(model, state)
    chex.assert_shape((traj.q, traj.qd), ((4, model.n_q), (4, model.n_v)))
    chex.assert_trees_all_equal(jax.tree.map(lambda a: a[-1], traj), final)
    with pytest.raises(ValueError, match="n_steps"):
        art.rollout(model, state)
    with pytest.raises(ValueError, match="f_ext"):
        art.rollout(model, state, actions, np.zeros((6, model.n_body, 6)))
    both = jax.jit(lambda mo, s, a: (art.step_with_info(mo, s, a), art.step(mo, s, a)), **FAST)
    (nxt, info), plain = both(model, state, actions[0])
    chex.assert_trees_all_equal(nxt, plain)
    chex.assert_shape(info.qacc, (model.n_v,))


def test_no_import_cycle_and_public_names_only():
    """articulated imports neither the builder nor mjcf (anywhere in the file); mjcf
    and the builder use no private name of articulated."""
    import ast

    imported = set()
    for node in ast.walk(ast.parse(Path(art.__file__).read_text())):
        if isinstance(node, ast.ImportFrom):
            imported.add(node.module)
            imported.update(f"{node.module}.{a.name}" for a in node.names)
        elif isinstance(node, ast.Import):
            imported.update(a.name for a in node.names)
    assert not {n for n in imported if "articulated_build" in n or "mjcf" in n}, imported
    for mod in (mjcf, ab):
        text = Path(mod.__file__).read_text()
        assert "art._" not in text and "from softmac_jax.articulated import _" not in text, mod.__name__
    for name in ("_JOINT_NAMES", "_NQ", "_NV", "_np_quat_to_mat"):
        assert not re.search(rf"\b{name}\b", Path(ab.__file__).read_text() + Path(mjcf.__file__).read_text()), name
