"""Rigid–rigid penalty contact (softmac_jax.rigid_contact) and its scene integration.

Small articulated systems from ``articulated_build`` (free joints, slides), float64 (the
conftest enables x64):

* momentum: a free box + hinged capsule arm (sampled) against a free box (queried),
  random poses and velocities in contact;
* static rest: a free 1 kg box on a fixed box, penetration m g / (k A_f / A) + w/2;
* friction: a free 0.2 kg box pinched by two pads on slide joints pressed with N = 5 N:
  creep at the regularised law's v_s r / sqrt(1 − r²) when 2 μ N > m g, acceleration
  g − 2 μ N / m when not;
* gradient of a 30-step sliding rollout w.r.t. stiffness, friction and the initial
  velocity vs central finite differences;
* scene: validation errors, scene step == direct articulated steps with the pair
  wrenches, no pairs == pairs with zero parameters (bit for bit).
"""

from __future__ import annotations

import numpy as np
import pytest

import jax
import jax.numpy as jnp

from softmac_jax import articulated as art
from softmac_jax import articulated_build as ab
from softmac_jax import contact, mpm, rigid_contact as rc, scene, sdf

DT = 1e-3
G = 9.81
MOMENTUM_TOL = 1e-12  # relative to the largest per-sample force; round-off (~1e-16) is what is seen
REST_TOL = 2e-3  # relative, penetration after 1 s (approach-only damping leaves a slow ring-down)
CREEP_TOL = 0.02  # relative, steady creep speed vs v_s r / sqrt(1 - r^2)
SLIP_ACC_TOL = 0.01  # relative, acceleration vs g - 2 mu N / m (v / v_s > 20 over the fit window)
FD_TOL = 1e-5
FD_STEP = 1e-6


def _free_box(name, pos, half, mass, quat=(1, 0, 0, 0), extra_geoms=(), dt=DT, gravity=(0, -G, 0), children=(),
              dtype=None):
    h = np.asarray(half, float)
    inertia = mass / 3.0 * np.array([h[1] ** 2 + h[2] ** 2, h[0] ** 2 + h[2] ** 2, h[0] ** 2 + h[1] ** 2])
    root = ab.BodySpec(name=name, pos=tuple(pos), quat=tuple(quat), mass=mass, inertia=tuple(inertia),
                       joints=[ab.JointSpec("free")],
                       geoms=[ab.GeomSpec("box", size=tuple(h), friction=0.5)] + list(extra_geoms))
    return ab.build_model([root, *children], dt=dt, gravity=gravity, dtype=dtype)


def _fixed_box(half, pos=(0, 0, 0), dt=DT, dtype=None):
    return ab.build_model([ab.BodySpec(name="base", mass=0.0)],
                          world_geoms=[ab.GeomSpec("box", size=tuple(half), pos=tuple(pos))], dt=dt, dtype=dtype)


def _totals(f, links):
    """(total force, total torque about the world origin) of an f_ext on links."""
    force = jnp.sum(f[:, :3], 0)
    torque = jnp.sum(f[:, 3:] + jnp.cross(links.com, f[:, :3]), 0)
    return force, torque


# ---------------------------------------------------------------------------
# 1. momentum balance
# ---------------------------------------------------------------------------


def test_wrenches_balance_linear_and_angular_momentum():
    arm = ab.BodySpec(name="arm", parent=0, pos=(0.06, 0, 0), mass=0.3, inertia=(1e-4, 1e-3, 1e-3),
                      ipos=(0.04, 0, 0), joints=[ab.JointSpec("hinge", axis=(0, 0, 1))],
                      geoms=[ab.GeomSpec("capsule", size=(0.015, 0.04), pos=(0.04, 0, 0), quat=(0.7071068, 0, 0.7071068, 0)),
                             ab.GeomSpec("sphere", size=(0.02,), pos=(0.09, 0, 0))])
    hand = _free_box("hand", (0, 0, 0), (0.03, 0.03, 0.03), 1.0, children=[arm])
    bottle = _free_box("bottle", (0, 0, 0), (0.08, 0.08, 0.08), 0.5)
    pair = rc.build_pair(rc.BodyPair(a=0, a_geoms=(0, 1, 2), b=1, b_geom=0, stiffness=3e4, damping=50.0,
                                     friction=0.8, slip_velocity=0.05, points_per_geom=48), [hand, bottle])

    @jax.jit
    def balance(qa, qda, qb, qdb):
        la = art.link_states(hand, art.ArticulatedState(q=qa, qd=qda))
        lb = art.link_states(bottle, art.ArticulatedState(q=qb, qd=qdb))
        fa, fb = rc.pair_wrenches(pair, hand, la, bottle, lb)
        sf = rc.sample_forces(pair, hand, la, bottle, lb)
        (Fa, Ta), (Fb, Tb) = _totals(fa, la), _totals(fb, lb)
        fmax = jnp.max(jnp.abs(sf["force"]))
        ft = sf["force"] - jnp.sum(sf["force"] * sf["normal"], -1, keepdims=True) * sf["normal"]
        return Fa + Fb, Ta + Tb, fmax, jnp.sum(sf["normal_force"] > 0), jnp.max(jnp.abs(ft)), Fa, Ta

    rng = np.random.default_rng(0)
    for _ in range(5):
        qb = np.concatenate([rng.normal(0, 0.3, 3), rng.normal(size=4)])
        qb[3:] /= np.linalg.norm(qb[3:])
        # hand centre just inside a face of the bottle: a few samples penetrate
        rb = np.asarray(sdf.quat_to_matrix(jnp.asarray(qb[3:])))
        face = rng.integers(3)
        offset = np.zeros(3)
        offset[face] = 0.08 + 0.03 - 0.004
        qq = rng.normal(size=4) * 0.1 + np.array([1, 0, 0, 0])
        qa = np.concatenate([qb[:3] + rb @ offset, qq / np.linalg.norm(qq), [rng.normal(0, 0.5)]])
        qda, qdb = rng.normal(0, 0.5, 7), rng.normal(0, 0.5, 6)
        dF, dT, fmax, n_on, ft_max, Fa, Ta = balance(qa, qda, qb, qdb)
        assert int(n_on) > 0 and float(ft_max) > 1e-3 * float(fmax)  # in contact, with friction
        assert float(jnp.max(jnp.abs(Fa))) > 0.1 * float(fmax) and float(jnp.max(jnp.abs(Ta))) > 0
        assert float(jnp.max(jnp.abs(dF))) <= MOMENTUM_TOL * float(fmax)
        assert float(jnp.max(jnp.abs(dT))) <= MOMENTUM_TOL * float(fmax) * (1 + np.abs(qa[:3]).max())


def test_sampled_world_geom_takes_no_load():
    """A geom fixed in the world as the sampled side: its system gets no load, the queried free box
    gets minus the sum of the sample forces (upward here) and their torque about its COM."""
    table = _fixed_box((0.2, 0.1, 0.2))
    box = _free_box("box", (0.03, 0.1 + 0.05 - 1e-3, -0.02), (0.05,) * 3, 1.0)
    pair = rc.build_pair(rc.BodyPair(a=0, a_geoms=(0,), b=1, b_geom=0, stiffness=1e4, friction=0.5,
                                     points_per_geom=600), [table, box])

    @jax.jit
    def run(sb):
        la, lb = art.link_states(table, art.init_state(table)), art.link_states(box, sb)
        sf = rc.sample_forces(pair, table, la, box, lb)
        fa, fb = rc.pair_wrenches(pair, table, la, box, lb)
        return fa, fb, sf, lb.com[0]

    fa, fb, sf, com = run(art.init_state(box, qd=[0.1, -0.05, 0.0, 0.0, 0.2, 0.0]))
    f = sf["force"]
    assert int(jnp.sum(sf["normal_force"] > 0)) > 0 and float(fb[0, 1]) > 0
    np.testing.assert_array_equal(np.asarray(fa), 0.0)
    np.testing.assert_allclose(fb[0, :3], -jnp.sum(f, 0), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(fb[0, 3:], -jnp.sum(jnp.cross(sf["x"] - com, f), 0), rtol=1e-10, atol=1e-12)


# ---------------------------------------------------------------------------
# 2. static rest
# ---------------------------------------------------------------------------


@pytest.mark.parametrize("dtype", [jnp.float64, jnp.float32])
def test_box_rests_at_analytic_penetration(dtype):
    """Also float32 (the runtime default): the dtype is kept and the penetration within the same bound
    (2e-4 relative seen in float32, 1e-13 in float64)."""
    k, c, half, mass = 6e4, 200.0, 0.05, 1.0
    box = _free_box("box", (0, 0.1 + half, 0), (half,) * 3, mass, dtype=dtype)
    table = _fixed_box((0.2, 0.1, 0.2), dtype=dtype)
    pair = rc.build_pair(rc.BodyPair(a=0, a_geoms=(0,), b=1, b_geom=0, stiffness=k, damping=c,
                                     points_per_geom=96), [box, table])
    w, p = np.asarray(pair.sample_weights, float), np.asarray(pair.sample_points, float)
    frac = w[p[:, 1] < -half + 1e-6].sum()  # the bottom face's share of the area: 1/6
    assert abs(frac - 1 / 6) < 1e-6
    pred = mass * G / (k * frac) + 0.5 * rc.DEFAULT_RAMP_WIDTH
    sb = art.init_state(table)

    @jax.jit
    def settle(sa):
        def body(s, _):
            fa, _ = rc.pair_wrenches(pair, box, s, table, sb)
            return art.step(box, s, None, fa), None
        s = jax.lax.scan(body, sa, None, length=1000)[0]
        return s, rc.sample_forces(pair, box, s, table, sb)

    s, sf = settle(art.init_state(box))
    # the diagnostics of the bounds: the in-contact stiffness is the bottom face's k/6 (past the ramp),
    # the friction slope mu f_n / v_s at rest (v_t = 0), i.e. mu m g / v_s in all
    assert abs(float(jnp.sum(sf["stiffness"])) - k * frac) <= 1e-6 * k * frac
    assert abs(float(jnp.sum(sf["friction_slope"])) - 0.5 * mass * G / 1e-2) <= 1e-3 * 0.5 * mass * G / 1e-2
    fa, fb = jax.eval_shape(lambda s: rc.pair_wrenches(pair, box, s, table, sb), s)  # traced only (no eager ops)
    assert fa.dtype == fb.dtype == s.q.dtype == dtype and pair.sample_points.dtype == dtype
    pen = 0.1 - (float(s.q[1]) - half)
    assert abs(pen - pred) <= REST_TOL * pred, (pen, pred)
    assert np.abs(np.asarray(s.qd)).max() < 1e-4


# ---------------------------------------------------------------------------
# 3. friction hold and slip
# ---------------------------------------------------------------------------

PAD_HALF = (0.01, 0.02, 0.02)
HELD_HALF = (0.02, 0.1, 0.02)
HELD_MASS = 0.2
PRESS = 5.0  # N per pad
PAD_K = 4e4  # whole pad; the inner face is 1/4 of its area


def _pinch(friction, slip_velocity, steps=200):
    """(y of the held box per step, its y velocity per step) pinched with PRESS by two pads."""
    k_face = PAD_K * 0.25
    pen0 = PRESS / k_face + 0.5 * rc.DEFAULT_RAMP_WIDTH
    xc = HELD_HALF[0] + PAD_HALF[0] - pen0
    pads = ab.build_model(
        [ab.BodySpec(name=n, pos=(s * xc, 0, 0), mass=0.1, inertia=(1e-4,) * 3,
                     joints=[ab.JointSpec("slide", axis=(1, 0, 0), damping=20.0)],
                     geoms=[ab.GeomSpec("box", size=PAD_HALF)]) for n, s in (("left", -1), ("right", 1))],
        [ab.motor(0), ab.motor(1)], dt=DT)
    held = _free_box("held", (0, 0, 0), HELD_HALF, HELD_MASS)
    pair = rc.build_pair(rc.BodyPair(a=0, a_geoms=(0, 1), b=1, b_geom=0, stiffness=PAD_K, damping=20.0,
                                     friction=0.5, slip_velocity=0.05, points_per_geom=64), [pads, held])
    return pads, held, pair, k_face


@pytest.fixture(scope="module")
def pinch():
    pads, held, pair, k_face = _pinch(0.5, 0.05)
    u = jnp.asarray([PRESS, -PRESS])

    @jax.jit
    def run(friction, slip_velocity):
        pr = pair.replace(friction=friction, slip_velocity=slip_velocity)

        def body(carry, _):
            sa, sb = carry
            fa, fb = rc.pair_wrenches(pr, pads, sa, held, sb)
            sa, sb = art.step(pads, sa, u, fa), art.step(held, sb, None, fb)
            return (sa, sb), (sb.q[1], sb.qd[1], sa.q)

        return jax.lax.scan(body, (art.init_state(pads), art.init_state(held)), None, length=200)[1]

    return run, pair, k_face


def test_pinch_holds_with_analytic_creep(pinch):
    run, pair, k_face = pinch
    mu, vs = 0.5, 0.05
    y, vy, qpads = (np.asarray(a) for a in run(jnp.asarray(mu), jnp.asarray(vs)))
    r = HELD_MASS * G / (2 * mu * PRESS)  # 0.39: held
    creep = vs * r / np.sqrt(1 - r * r)  # 0.0213 m/s
    assert abs(-vy[100:].mean() - creep) <= CREEP_TOL * creep, (-vy[100:].mean(), creep)
    slip = -y[-1]  # over 0.2 s
    assert slip < 1.05 * creep * 0.2, slip  # 4.5 mm bound
    assert np.abs(qpads).max() < 1e-4  # the pads stayed put (normal force = PRESS)


def test_pinch_slides_with_analytic_acceleration(pinch):
    run, pair, k_face = pinch
    mu, vs = 0.15, 0.01
    y, vy, _ = (np.asarray(a) for a in run(jnp.asarray(mu), jnp.asarray(vs)))
    acc = -(vy[199] - vy[99]) / (100 * DT)
    pred = G - 2 * mu * PRESS / HELD_MASS  # 2.31 m/s^2
    assert abs(acc - pred) <= SLIP_ACC_TOL * pred, (acc, pred)


# ---------------------------------------------------------------------------
# 4. gradient of a rollout in contact
# ---------------------------------------------------------------------------


def test_rollout_gradient_matches_finite_differences():
    half = 0.05
    box = _free_box("box", (0, 0.1 + half - 2e-4, 0), (half,) * 3, 1.0)
    table = _fixed_box((0.3, 0.1, 0.3))
    pair = rc.build_pair(rc.BodyPair(a=0, a_geoms=(0,), b=1, b_geom=0, stiffness=5e4, damping=100.0,
                                     friction=0.4, slip_velocity=0.05, points_per_geom=24), [box, table])
    sb = art.init_state(table)

    def loss(theta):
        k, mu, vx = theta
        pr = pair.replace(stiffness=k, friction=mu)
        s0 = art.init_state(box, qd=jnp.stack([vx, -0.1 * vx, 0.0 * vx, 0.0, 0.0, 0.0]))

        def body(s, _):
            fa, _ = rc.pair_wrenches(pr, box, s, table, sb)
            return art.step(box, s, None, fa), None

        s = jax.lax.scan(body, s0, None, length=30)[0]
        return s.q[0] + 3.0 * s.q[1] + 0.1 * s.qd[0]

    theta = jnp.asarray([5e4, 0.4, 0.3])
    val_grad = jax.jit(jax.value_and_grad(loss))  # one compilation serves the FD evaluations too
    _, g = val_grad(theta)
    for i in range(3):
        h = FD_STEP * float(abs(theta[i]))
        e = jnp.zeros(3).at[i].set(h)
        fd = (float(val_grad(theta + e)[0]) - float(val_grad(theta - e)[0])) / (2 * h)
        assert abs(float(g[i]) - fd) <= FD_TOL * abs(fd), (i, float(g[i]), fd)


# ---------------------------------------------------------------------------
# 5. scene integration
# ---------------------------------------------------------------------------


def _scene_parts():
    x, vol = mpm.sample_box([0.26, 0.26, 0.26], [0.36, 0.36, 0.36], 1 / 8)
    m = mpm.make_model(dim=3, n_grid=8, dt=DT, materials=[dict(kind="elastic", E=1e3, nu=0.3, rho=100.0)],
                       particle_x=x, particle_vol=vol, gravity=(0, 0, 0), bound=2, particle_shards=1)
    box = _free_box("box", (0.6, 0.5 + 0.05 - 2e-4, 0.6), (0.05,) * 3, 1.0)
    table = _fixed_box((0.2, 0.05, 0.2), pos=(0.6, 0.45, 0.6))
    return m, mpm.init_state(m, x), box, table


@pytest.fixture(scope="module")
def scene_parts():
    return _scene_parts()


def test_build_rejects_bad_pairs(scene_parts):
    m, ms, box, table = scene_parts
    ok = dict(a=0, a_geoms=(0,), b=1, b_geom=0)

    def build(**kw):
        return scene.build(m, ms, bodies=[box, table], body_pairs=[rc.BodyPair(**{**ok, **kw})])

    for kw, field in ((dict(b=0), r"body_pairs\[0\]\.b"), (dict(a=2), r"body_pairs\[0\]\.a"),
                      (dict(b=-1), r"body_pairs\[0\]\.b"), (dict(a_geoms=(1,)), r"body_pairs\[0\]\.a_geoms"),
                      (dict(a_geoms=()), r"body_pairs\[0\]\.a_geoms"), (dict(b_geom=3), r"body_pairs\[0\]\.b_geom"),
                      (dict(stiffness=-1.0), r"body_pairs\[0\]\.stiffness"),
                      (dict(damping=-1.0), r"body_pairs\[0\]\.damping"),
                      (dict(friction=-0.1), r"body_pairs\[0\]\.friction"),
                      (dict(slip_velocity=0.0), r"body_pairs\[0\]\.slip_velocity"),
                      (dict(points_per_geom=0), r"body_pairs\[0\]\.points_per_geom"),
                      (dict(stiffness=float("nan")), r"body_pairs\[0\]\.stiffness")):
        with pytest.raises(ValueError, match=field):
            build(**kw)
    with pytest.raises(ValueError, match=r"body_pairs\[0\]: expected a rigid_contact.BodyPair"):
        scene.build(m, ms, bodies=[box, table], body_pairs=[dict(ok)])
    with pytest.raises(ValueError, match=r"body_pairs\[0\]\.a_geoms: .*'plane'"):
        plane = ab.build_model([ab.BodySpec(name="p", mass=0.0)], world_geoms=[ab.GeomSpec("plane")], dt=DT)
        scene.build(m, ms, bodies=[plane, box], body_pairs=[rc.BodyPair(a=0, a_geoms=(0,), b=1, b_geom=0)])
    x2, vol2 = mpm.sample_box([0.26, 0.26], [0.36, 0.36], 1 / 8)
    m2 = mpm.make_model(dim=2, n_grid=8, dt=DT, materials=[dict(kind="elastic", E=1e3, nu=0.3, rho=100.0)],
                        particle_x=x2, particle_vol=vol2, gravity=(0, 0), bound=2, particle_shards=1)
    with pytest.raises(ValueError, match="body_pairs: rigid-rigid contact needs a 3D scene"):
        scene.build(m2, mpm.init_state(m2, x2), body_pairs=[rc.BodyPair(**ok)])


def test_scene_step_adds_pair_wrenches(scene_parts):
    m, ms, box, table = scene_parts
    spec = rc.BodyPair(a=0, a_geoms=(0,), b=1, b_geom=0, stiffness=5e4, damping=50.0, friction=0.5,
                       slip_velocity=0.05, points_per_geom=24)
    cfg = contact.ContactConfig.create("particle")  # the cheapest to compile; the particles are far away
    s0_box = art.init_state(box, qd=[0.2, -0.05, 0, 0, 0, 0.5])
    sc, st = scene.build(m, ms, bodies=[box, table], body_states=[s0_box, art.init_state(table)],
                         contact_model=cfg, body_pairs=[spec])
    sc0, st0 = scene.build(m, ms, bodies=[box, table], body_states=[s0_box, art.init_state(table)],
                           contact_model=cfg)
    n = 20
    roll = jax.jit(lambda sc, st: scene.rollout(sc, st, n_steps=n, observe=lambda s: s.bodies[0].q)[1])
    qs = np.asarray(roll(sc, st))
    # direct: the pair's wrenches on the box (the particles are far away: no MPM reaction)
    pair, sa, sb = sc.body_pairs[0], s0_box, art.init_state(table)
    direct = []
    step = jax.jit(lambda sa: art.step(box, sa, None, rc.pair_wrenches(pair, box, sa, table, sb)[0]))
    for _ in range(n):
        sa = step(sa)
        direct.append(np.asarray(sa.q))
    np.testing.assert_allclose(qs, np.stack(direct), rtol=0, atol=1e-12)
    assert qs[-1, 1] > s0_box.q[1] - 3e-3 and abs(qs[-1, 0] - qs[0, 0]) > 1e-3  # on the table (sunk < 3 mm), sliding
    # no pairs == pairs with zero parameters, bit for bit; params round trip
    p = scene.get_params(sc)
    assert len(p.body_pairs) == 1 and float(p.body_pairs[0].stiffness) == 5e4
    zeros = rc.PairParams(stiffness=jnp.asarray(0.0), damping=jnp.asarray(0.0), friction=jnp.asarray(0.0))
    sz = scene.apply_params(sc, p.replace(body_pairs=(zeros,)))
    assert [float(getattr(sz.body_pairs[0], f)) for f in ("stiffness", "damping", "friction")] == [0.0, 0.0, 0.0]
    # (only the pair replaced: the same compiled rollout; a whole apply_params scene retraces)
    qz = np.asarray(roll(sc.replace(body_pairs=(rc.apply_params(sc.body_pairs[0], zeros),)), st))
    q0 = np.asarray(roll(sc0, st0))
    np.testing.assert_array_equal(qz, q0)
    assert q0[-1, 1] < qs[-1, 1] - 1e-3  # without contact the box falls further
    with pytest.raises(ValueError, match=r"params.body_pairs: 0 entries for 1"):
        scene.apply_params(sc, p.replace(body_pairs=()))
    assert roll._cache_size() == 2  # pairs, no pairs
    with pytest.raises(ValueError, match=r"params.body_pairs\[0\].friction: expected shape \(\)"):
        scene.apply_params(sc, p.replace(body_pairs=(p.body_pairs[0].replace(friction=jnp.zeros(2)),)))
