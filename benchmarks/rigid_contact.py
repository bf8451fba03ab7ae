"""Rigid–rigid penalty contact (softmac_jax.rigid_contact) against analytic figures, and its cost.

Parts (float64 for the physics figures, the runtime default float32 for the cost):

* ``rest``: a free 1 kg cube (half 5 cm, 96 samples, the bottom face 1/6 of the area) on a
  fixed box, dt = 1e-3 s, 1 s with damping c = 2 sqrt(k_f m) (k_f = k/6, the face's
  stiffness): penetration vs m g / k_f + w/2.  Then undamped, 2 s, at k_f / (m (2/dt)^2)
  from 0.1 to 2: the explicit bound; reported: the largest penetration over the last
  second vs the first, the highest lift-off [m] and whether the state stayed finite.
* ``pinch``: a free 0.2 kg box pinched between two 0.1 kg pads on slide joints pressed by
  motors with N = 5 N each (the tests' scene), 0.2 s: held (mu = 0.5, 2 mu N = 5 N > m g)
  creep speed vs v_s r / sqrt(1 - r^2), r = m g / (2 mu N); sliding (mu = 0.15) acceleration
  vs g - 2 mu N / m; then the hold's v_s swept across the friction bound 2 mu N dt / (m v_s) < 2.
* ``panda``: the Panda at its home pose (hand down), fingertip pads (all 8 pad boxes, one
  pair) closing with the finger servos (target 0, kp 350) on a free 0.1 kg box
  (half 2 x 2 x 4 cm) under gravity, 0.8 s: measured total normal force per finger, creep of the
  box relative to the hand over 0.2..0.45 s vs the analytic creep at that force, and when the box
  starts to spin (|omega| > 0.1 rad/s: the explicit contact's flutter), per (mu, v_s, k, c).
* ``cost``: jitted ``pair_wrenches`` per call vs the number of samples, one Panda + box step
  with and without the pair (the pair computing both systems' link states again, as a direct
  loop does), the Panda pair from given LinkStates (what a scene step adds) and the Panda's
  ``link_states`` for scale (float32), with the load average.

    python benchmarks/rigid_contact.py [--quick]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402

from _common import RESULTS, print_table, timeit, write_json  # noqa: E402

from softmac_jax import articulated as art  # noqa: E402
from softmac_jax import articulated_build as ab  # noqa: E402
from softmac_jax import mjcf  # noqa: E402
from softmac_jax import rigid_contact as rc  # noqa: E402

G = 9.81
F64 = jnp.float64


def _load():
    return os.getloadavg()[0]


def _free_box(name, pos, half, mass, dt, quat=(1, 0, 0, 0), dtype=F64):
    h = np.asarray(half, float)
    inertia = mass / 3.0 * np.array([h[1] ** 2 + h[2] ** 2, h[0] ** 2 + h[2] ** 2, h[0] ** 2 + h[1] ** 2])
    return ab.build_model([ab.BodySpec(name=name, pos=tuple(pos), quat=tuple(quat), mass=mass, inertia=tuple(inertia),
                                       joints=[ab.JointSpec("free")], geoms=[ab.GeomSpec("box", size=tuple(h))])],
                          dt=dt, dtype=dtype)


def _fixed_box(half, dt, dtype=F64):
    return ab.build_model([ab.BodySpec(name="base", mass=0.0)], world_geoms=[ab.GeomSpec("box", size=tuple(half))],
                          dt=dt, dtype=dtype)


def _two_body_rollout(pair, ma, mb, n, ua=None, observe=None):
    """jitted (pair, sa, sb) -> per-step observations of a coupled direct rollout."""
    def run(pair, sa, sb):
        def body(c, _):
            sa, sb = c
            fa, fb = rc.pair_wrenches(pair, ma, sa, mb, sb)
            sa, sb = art.step(ma, sa, ua, fa), art.step(mb, sb, None, fb)
            return (sa, sb), observe(pair, sa, sb)
        return jax.lax.scan(body, (sa, sb), None, length=n)[1]
    return jax.jit(run)


# ---------------------------------------------------------------------------


def rest(quick: bool) -> dict:
    dt, half, mass = 1e-3, 0.05, 1.0
    box = _free_box("box", (0, 0.1 + half, 0), (half,) * 3, mass, dt)
    table = _fixed_box((0.2, 0.1, 0.2), dt)
    bound = mass * (2 / dt) ** 2  # the face's stiffness bound k_f < m (2/dt)^2
    obs = lambda pair, sa, sb: 0.1 - (sa.q[1] - half)  # noqa: E731  penetration
    spec = rc.BodyPair(a=0, a_geoms=(0,), b=1, b_geom=0, points_per_geom=96)
    pair = rc.build_pair(spec, [box, table])
    frac = float(np.asarray(pair.sample_weights)[np.asarray(pair.sample_points)[:, 1] < -half + 1e-9].sum())
    rows = []
    run1 = _two_body_rollout(pair, box, table, 1000, observe=obs)
    for kf in ([1e4, 1e5] if quick else [3e3, 1e4, 1e5, 1e6]):
        k = kf / frac
        c = 2 * np.sqrt(kf * mass) / frac
        pen = np.asarray(run1(pair.replace(stiffness=jnp.asarray(k), damping=jnp.asarray(c)), art.init_state(box),
                              art.init_state(table)))
        pred = _rest_penetration(mass * G, kf, rc.DEFAULT_RAMP_WIDTH)
        rows.append(dict(case="damped", k_face=kf, k_face_over_bound=kf / bound, penetration=float(pen[-1]),
                         analytic=pred, rel_err=float(abs(pen[-1] - pred) / pred)))
    # the bound needs the linear part of the ramp: w = 1e-8 m, far below m g / k_f (>= 1.2e-6 m here)
    run2 = _two_body_rollout(pair, box, table, 2000, observe=obs)
    w_sweep = 1e-8
    for ratio in ([0.5, 1.5] if quick else [0.1, 0.5, 0.9, 0.99, 1.01, 1.1, 1.5, 2.0]):
        kf = ratio * bound
        pen = np.asarray(run2(pair.replace(stiffness=jnp.asarray(kf / frac), damping=jnp.asarray(0.0),
                                           ramp_width=jnp.asarray(w_sweep)),
                              art.init_state(box), art.init_state(table)))
        fin = bool(np.all(np.isfinite(pen)))
        rows.append(dict(case="undamped", k_face=kf, k_face_over_bound=ratio, finite=fin,
                         max_pen_first_s=float(np.nanmax(pen[:1000])), max_pen_last_s=float(np.nanmax(pen[1000:])),
                         max_lift_m=float(-np.nanmin(pen)), static_pen=_rest_penetration(mass * G, kf, w_sweep)))
    return dict(dt=dt, mass=mass, face_fraction=frac, bound_k_face=bound, sweep_ramp_width=w_sweep, rows=rows)


def _rest_penetration(load, k, w):
    """δ with k ρ(δ) = load for the C¹ ramp: sqrt(2 w load / k) inside the ramp, load / k + w / 2 past it."""
    return float(np.sqrt(2 * w * load / k)) if load / k < 0.5 * w else load / k + 0.5 * w


PAD_HALF, HELD_HALF, HELD_MASS, PRESS, PAD_K = (0.01, 0.02, 0.02), (0.02, 0.1, 0.02), 0.2, 5.0, 4e4


def pinch(quick: bool) -> dict:
    dt = 1e-3
    k_face = PAD_K * 0.25
    xc = HELD_HALF[0] + PAD_HALF[0] - (PRESS / k_face + 0.5 * rc.DEFAULT_RAMP_WIDTH)
    pads = ab.build_model(
        [ab.BodySpec(name=n, pos=(s * xc, 0, 0), mass=0.1, inertia=(1e-4,) * 3,
                     joints=[ab.JointSpec("slide", axis=(1, 0, 0), damping=20.0)],
                     geoms=[ab.GeomSpec("box", size=PAD_HALF)]) for n, s in (("left", -1), ("right", 1))],
        [ab.motor(0), ab.motor(1)], dt=dt)
    held = _free_box("held", (0, 0, 0), HELD_HALF, HELD_MASS, dt)
    pair = rc.build_pair(rc.BodyPair(a=0, a_geoms=(0, 1), b=1, b_geom=0, stiffness=PAD_K, damping=20.0,
                                     points_per_geom=64), [pads, held])
    run = _two_body_rollout(pair, pads, held, 200, ua=jnp.asarray([PRESS, -PRESS]),
                            observe=lambda p, sa, sb: (sb.q[1], sb.qd[1]))
    rows = []

    def go(mu, vs):
        y, vy = (np.asarray(a) for a in run(pair.replace(friction=jnp.asarray(mu), slip_velocity=jnp.asarray(vs)),
                                            art.init_state(pads), art.init_state(held)))
        return y, vy

    for mu, vs in [(0.5, 0.05)] + ([] if quick else [(0.5, 0.02), (0.5, 0.014), (0.5, 0.011), (0.5, 0.008),
                                                     (1.0, 0.05)]):
        y, vy = go(mu, vs)
        r = HELD_MASS * G / (2 * mu * PRESS)
        creep = vs * r / np.sqrt(1 - r * r)
        fin = bool(np.all(np.isfinite(vy)))
        rows.append(dict(case="hold", mu=mu, slip_velocity=vs, friction_bound=2 * mu * PRESS * dt / (HELD_MASS * vs),
                         finite=fin, creep=float(-vy[100:].mean()) if fin else None,
                         creep_std=float(vy[100:].std()) if fin else None, analytic=float(creep),
                         slip_0_2s_m=float(-y[-1]) if fin else None))
    for mu, vs in [(0.15, 0.01)] + ([] if quick else [(0.1, 0.01), (0.15, 0.05)]):
        y, vy = go(mu, vs)
        i0, i1 = (99, 199) if mu >= 0.15 else (49, 149)  # mu = 0.1: before the pads reach the box's end
        acc = -(vy[i1] - vy[i0]) / ((i1 - i0) * dt)
        pred = G - 2 * mu * PRESS / HELD_MASS
        # the regularised law's own ODE dv/dt = g - (2 mu N / m) v / sqrt(v^2 + v_s^2), fine RK4 steps
        v, t, vt = 0.0, 0.0, {}
        f = lambda v: G - 2 * mu * PRESS / HELD_MASS * v / np.sqrt(v * v + vs * vs)  # noqa: E731
        h = dt / 20
        for j in range(20 * (i1 + 1)):
            k1 = f(v); k2 = f(v + 0.5 * h * k1); k3 = f(v + 0.5 * h * k2); k4 = f(v + h * k3)  # noqa: E702
            v += h * (k1 + 2 * k2 + 2 * k3 + k4) / 6
            if (j + 1) % 20 == 0:
                vt[(j + 1) // 20 - 1] = v
        ode = (vt[i1] - vt[i0]) / ((i1 - i0) * dt)
        rows.append(dict(case="slide", mu=mu, slip_velocity=vs, window_s=[(i0 + 1) * dt, (i1 + 1) * dt],
                         acceleration=float(acc), analytic=pred, rel_err=float(abs(acc - pred) / pred),
                         regularised_ode=float(ode), rel_err_ode=float(abs(acc - ode) / ode)))
    return dict(dt=dt, press_N=PRESS, held_mass=HELD_MASS, pad_face_stiffness=k_face, rows=rows)


HOME = np.array([0, 0, 0, -1.57079, 0, 1.57079, -0.7853])


def panda_scene(dtype=F64, mu=1.0, vs=0.3, k=1e5, c=20.0, settle=250):
    """(panda, box, pair, panda state, box state, ctrl): the box placed between the settled fingertips."""
    panda = mjcf.load_model("panda", dtype=dtype)
    dt = float(panda.params.dt)
    open_q = 0.02
    u_open = jnp.asarray(np.concatenate([HOME, [open_q, open_q]]), dtype)
    s = art.init_state(panda, q=np.concatenate([HOME, [open_q, open_q]]))
    s = jax.jit(lambda s: jax.lax.fori_loop(0, settle, lambda _, s: art.step(panda, s, u_open), s))(s)
    ls = art.link_states(panda, s)
    pos, _ = art.geom_poses(panda, ls)
    hand = panda.body_index("hand")
    centre = 0.5 * (np.asarray(pos[panda.geom_index("left_pad4")]) + np.asarray(pos[panda.geom_index("right_pad4")]))
    axis = np.asarray(ls.rot[hand])[:, 1]  # the fingers slide along the hand's y
    diff = np.asarray(pos[panda.geom_index("left_pad4")]) - np.asarray(pos[panda.geom_index("right_pad4")])
    half_w = 0.5 * abs(float(axis @ diff)) - 0.0076  # pad4's inner face (half thickness 7.6 mm)
    quat = np.asarray(ls.quat[hand])
    # the box's axes are the hand's: x = hand x, y = hand y (the pinch), z = hand z (down); its top
    # 2.5 cm above the fingertip pads' centre, below the hand's capsule (which is not in the pair)
    centre = centre + 0.015 * np.asarray(ls.rot[hand])[:, 2]
    h = np.array([0.02, half_w, 0.04])
    inertia = 0.1 / 3 * np.array([h[1] ** 2 + h[2] ** 2, h[0] ** 2 + h[2] ** 2, h[0] ** 2 + h[1] ** 2])
    box = ab.build_model([ab.BodySpec(name="bottle", pos=tuple(centre), quat=tuple(quat), mass=0.1,
                                      inertia=tuple(inertia), joints=[ab.JointSpec("free")],
                                      geoms=[ab.GeomSpec("box", size=tuple(h))])], dt=dt, dtype=dtype)
    pads = tuple(panda.geom_index(f"{side}_pad{i}") for side in ("left", "right") for i in range(1, 5))
    pair = rc.build_pair(rc.BodyPair(a=0, a_geoms=pads, b=1, b_geom=0, stiffness=k, damping=c, friction=mu,
                                     slip_velocity=vs, points_per_geom=64), [panda, box])
    u_close = jnp.asarray(np.concatenate([HOME, [0.0, 0.0]]), dtype)
    return panda, box, pair, s, art.init_state(box), u_close, half_w


def panda_hold(quick: bool) -> dict:
    rows = []
    cases = [(1.0, 0.3, 1e5, 20.0)]
    if not quick:
        cases += [(1.0, 0.6, 1e5, 20.0), (1.0, 0.2, 1e5, 20.0), (1.0, 0.3, 3e4, 20.0), (1.0, 0.3, 1e5, 200.0),
                  (1.0, 0.3, 3e5, 20.0), (0.5, 0.3, 1e5, 20.0)]
    panda, box, pair, sp, sb, u, half_w = panda_scene()
    dt = float(panda.params.dt)
    hand = panda.body_index("hand")
    left = jnp.asarray([panda.geom_body[g] == panda.body_index("left_finger") for g in pair.sample_geom])
    n_steps = 400

    def observe(p, sa, sb):
        la, lb = art.link_states(panda, sa), art.link_states(box, sb)
        fn = rc.sample_forces(p, panda, la, box, lb)["normal_force"]
        return (lb.com[0] - la.pos[hand], jnp.max(jnp.abs(lb.ang_vel[0])),
                jnp.sum(jnp.where(left, fn, 0.0)), jnp.sum(jnp.where(left, 0.0, fn)))

    run = _two_body_rollout(pair, panda, box, n_steps, ua=u, observe=observe)
    for mu, vs, k, c in cases:
        p = pair.replace(friction=jnp.asarray(mu), slip_velocity=jnp.asarray(vs), stiffness=jnp.asarray(k),
                         damping=jnp.asarray(c))
        rel, wmax, nl, nr = (np.asarray(a) for a in run(p, sp, sb))
        fin = bool(np.all(np.isfinite(rel)))
        bad = np.flatnonzero(~(wmax < 0.1))  # the box starts to spin (or NaN)
        onset = int(bad[0]) if len(bad) else None
        w = slice(100, 225)  # 0.2 .. 0.45 s
        ok = fin and (onset is None or onset > 225)
        n_mean = float(0.5 * (nl[w].mean() + nr[w].mean())) if ok else None
        r = 0.1 * G / (2 * mu * n_mean) if ok else None
        creep = float(vs * r / np.sqrt(1 - r * r)) if ok and r < 1 else None
        meas = float(np.linalg.norm(rel[224] - rel[99]) / (125 * dt)) if ok else None
        rows.append(dict(mu=mu, slip_velocity=vs, stiffness=k, damping=c, finite=fin,
                         spin_onset_s=None if onset is None else (onset + 1) * dt,
                         normal_force_per_finger=n_mean, creep=meas, analytic_creep=creep,
                         slip_0_8s_m=float(np.linalg.norm(rel[-1] - rel[0])) if fin else None))
    return dict(dt=dt, box_mass=0.1, box_half=[0.02, half_w, 0.04], n_samples=pair.n_samples,
                spin_threshold_rad_s=0.1, duration_s=n_steps * dt, rows=rows)


def cost(quick: bool) -> dict:
    rows = []
    dt = 1e-3
    f32 = jnp.float32
    box = _free_box("box", (0, 0.1495, 0), (0.05,) * 3, 1.0, dt, dtype=f32)
    table = _fixed_box((0.2, 0.1, 0.2), dt, dtype=f32)
    sa, sb = art.init_state(box), art.init_state(table)
    for n in ([96, 1536] if quick else [24, 96, 384, 1536, 6144]):
        pair = rc.build_pair(rc.BodyPair(a=0, a_geoms=(0,), b=1, b_geom=0, points_per_geom=n), [box, table])
        f = jax.jit(lambda p, sa: rc.pair_wrenches(p, box, sa, table, sb))
        t = timeit(lambda: jax.block_until_ready(f(pair, sa)), repeat=20)
        rows.append(dict(what="pair_wrenches box-on-box", n_samples=pair.n_samples, us_per_call=t * 1e6,
                         loadavg=_load()))
    panda, pbox, pair, sp, spb, u, _ = panda_scene(dtype=f32, settle=10)
    for with_pair in (False, True):
        def step(sa, sb, pair=pair, with_pair=with_pair):
            if with_pair:
                fa, fb = rc.pair_wrenches(pair, panda, sa, pbox, sb)
            else:
                fa = fb = None
            return art.step(panda, sa, u, fa), art.step(pbox, sb, None, fb)
        f = jax.jit(lambda sa, sb: jax.lax.fori_loop(0, 100, lambda _, c: step(*c), (sa, sb)))
        t = timeit(lambda: jax.block_until_ready(f(sp, spb)), repeat=5)
        rows.append(dict(what=f"panda + box step, {'with' if with_pair else 'without'} the pair",
                         n_samples=pair.n_samples if with_pair else 0, us_per_call=t / 100 * 1e6, loadavg=_load()))
    # what a scene step adds: the pair from the link states it already has (scene.step computes them once)
    la, lb = art.link_states(panda, sp), art.link_states(pbox, spb)
    f = jax.jit(lambda p, la, lb: rc.pair_wrenches(p, panda, la, pbox, lb))
    t = timeit(lambda: jax.block_until_ready(f(pair, la, lb)), repeat=20)
    rows.append(dict(what="pair_wrenches panda pads on box, from LinkStates", n_samples=pair.n_samples,
                     us_per_call=t * 1e6, loadavg=_load()))
    f = jax.jit(lambda x: x + 1)
    x0 = jnp.zeros(3, f32)
    t = timeit(lambda: jax.block_until_ready(f(x0)), repeat=20)
    rows.append(dict(what="a trivial jitted call (dispatch, for scale)", n_samples=0, us_per_call=t * 1e6,
                     loadavg=_load()))
    f = jax.jit(lambda sa: art.link_states(panda, sa))
    t = timeit(lambda: jax.block_until_ready(f(sp)), repeat=20)
    rows.append(dict(what="articulated.link_states panda (for scale)", n_samples=0, us_per_call=t * 1e6,
                     loadavg=_load()))
    return dict(dtype="float32", rows=rows)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--only", nargs="*", default=None, help="subset of: rest pinch panda cost")
    args = ap.parse_args()
    parts = dict(rest=rest, pinch=pinch, panda=panda_hold, cost=cost)
    out = {}
    for name, fn in parts.items():
        if args.only and name not in args.only:
            continue
        t0, l0 = time.perf_counter(), _load()
        out[name] = fn(args.quick)
        out[name]["wall_s"], out[name]["loadavg_start"], out[name]["loadavg_end"] = time.perf_counter() - t0, l0, _load()
        print(f"== {name} ({out[name]['wall_s']:.1f} s, load {l0:.1f} -> {_load():.1f})")
        cols = list(dict.fromkeys(k for r in out[name]["rows"] for k in r))
        print_table(out[name]["rows"], cols)
    name = "rigid_contact_quick" if args.quick else "rigid_contact"
    prev = RESULTS / f"{name}.json"
    if args.only and prev.exists():  # a partial run keeps the other parts' last results
        old = json.loads(prev.read_text())
        out = {**{k: v for k, v in old.items() if k in parts}, **out}
    summary = {}
    if "rest" in out:
        damped = [r for r in out["rest"]["rows"] if r["case"] == "damped"]
        summary["rest max rel err"] = max(r["rel_err"] for r in damped)
    if "pinch" in out:
        h = out["pinch"]["rows"][0]
        summary["hold creep / analytic"] = h["creep"] / h["analytic"] if h["creep"] is not None else None
        s = [r for r in out["pinch"]["rows"] if r["case"] == "slide"][0]
        summary["slide acc rel err"] = s["rel_err"]
    if "panda" in out:
        p = out["panda"]["rows"][0]
        summary["panda creep / analytic"] = p["creep"] / p["analytic_creep"] if p["creep"] else None
        summary["panda spin onset [s]"] = p["spin_onset_s"]
    write_json(name, dict(summary=summary, **out))


if __name__ == "__main__":
    main()
