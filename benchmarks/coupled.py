"""The coupled system F(s, a) (issue 14 "Figures to reach"), float64 where FD is involved.

Sections (each a block of the JSON and a printed table):

* ``mpm_only``: an MPM-only scene through ``scene.rollout`` vs ``mpm.rollout`` of
  the same substeps (forward, jitted, best of N): target ≤ 1.02×.
* ``stages``: one coupled step split by stage, for the pour scene (MPM substeps
  alone, the contact pass = contact substeps minus plain substeps, the rigid
  step: link kinematics, geom states, wrench conversion, articulated step) and
  the taco scene (MPM, cloth contact, tracing: the per-substep z updates and the
  after-cloth-step rebuild, the cloth step).
* ``grad_error``: directional derivatives of a loss vs central finite
  differences of our F, float64, on the door (door-angle loss w.r.t. the soft
  gripper's group forces, MPM → rigid) and the pour (glass height and tilt plus
  the liquid's centre of mass w.r.t. the glass wrench, rigid ↔ MPM) scenes: ours (autodiff
  of F), the reference code's forward scheme (pose held, the averaged wrench
  as one force at P = com + (F × τ)/|F|², i.e. the torque component parallel
  to F dropped) differentiated exactly, and that scheme with the reference's
  hand-chained shortcuts (∂q'/∂F dropped: only the next velocities see the
  force; door: the MPM → rigid pose gradient scaled by 1/40); also ours with
  the pose held ("ours_hold"), to separate holding from the rest.  The FD step
  (1e-5) is checked to move no particle to another cell and to agree with h/3
  (``fd_clean``).
* ``pose_modes``: "hold" vs "advance" with K substeps against the K = 1
  reference (rigid step = MPM substep) on the door and pour scenes: rigid
  state and particle RMS position errors at every coupled step (end, max,
  relative to the reference's motion, and their sum as a score).
* ``batch``: ``jax.vmap`` over 1 … 64 small door scenes (different ball
  velocities and gripper forces), scenes/s, plot ``coupled_batch.png``:
  target ≥ 3× at batch 8 vs 1; with several local devices (``configure_cpu``
  gives two on CPU) also the same batch sharded over them (``jax.sharding``).

Run from the repo root: ``python benchmarks/coupled.py [--quick] [--only SECTION ...]
[--out NAME]`` (``--quick``: tiny sizes, writes ``coupled_quick.json``; the full run
writes ``coupled.json``; ``--out`` another name).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks._common import RESULTS, print_table, timeit, write_json  # noqa: E402

import jax  # noqa: E402
from jax.sharding import Mesh, NamedSharding, PartitionSpec  # noqa: E402

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402

from softmac_jax import articulated as art  # noqa: E402
from softmac_jax import articulated_build as ab  # noqa: E402
from softmac_jax import contact, mpm, scene, sdf  # noqa: E402

F64 = jnp.float64


# ---------------------------------------------------------------------------
# scenes
# ---------------------------------------------------------------------------

DOOR_HINGE = np.array([0.3, 0.5, 0.62])


def door_scene(n_grid=16, K=4, dt=1e-3, pose_mode="hold", v_ball=1.0, dtype=F64, band_capacity=0.0):
    """A soft ball (elastic, ≈ 1 kg) thrown at a hinged door (1 kg slab, hinge axis y), gravity off.

    The ball is one MPM control group (the soft gripper's group force action)."""
    dx = 1.0 / n_grid
    c = np.array([0.55, 0.5, 0.48])
    x, vol = mpm.sample_ball(c, 0.1, dx)
    v0 = np.zeros_like(x)
    v0[:, 2] = v_ball
    m = mpm.make_model(dim=3, n_grid=n_grid, dt=dt, materials=[dict(kind="elastic", E=2e3, nu=0.3, rho=250.0)],
                       particle_x=x, particle_vol=vol, gravity=(0, 0, 0), particle_group=np.zeros(len(x), np.int32),
                       n_groups=1, particle_v=v0, particle_shards=1, dtype=dtype)
    h = np.array([0.2, 0.15, 0.03])
    mass = 1.0
    inertia = mass / 12 * np.array([4 * (h[1] ** 2 + h[2] ** 2), 4 * (h[0] ** 2 + h[2] ** 2), 4 * (h[0] ** 2 + h[1] ** 2)])
    door = ab.build_model([ab.BodySpec(name="door", pos=tuple(DOOR_HINGE), mass=mass, inertia=tuple(inertia),
                                       ipos=(h[0], 0, 0), joints=[ab.JointSpec(type="hinge", axis=(0, 1, 0))],
                                       geoms=[ab.GeomSpec(type="box", size=tuple(h), pos=(h[0], 0, 0), friction=0.3)])],
                          [ab.motor(0)], gravity=(0, 0, 0), dt=K * dt, dtype=dtype)
    cfg = contact.ContactConfig.create("forecast", band_capacity=band_capacity)
    return scene.build(m, mpm.init_state(m, x, v0), bodies=[door], contact_model=cfg, substeps=K,
                       pose_mode=pose_mode)


def pour_scene(n_grid=32, K=5, dt=1e-3, pose_mode="hold", dtype=F64, band_capacity=0.0):
    """A free glass (tapered lathe, ≈ 1.5 kg) holding a liquid (≈ 1 kg), gravity on.

    Returns (scene, state, hover wrench (1, 6)): the wrench that carries the
    weight of glass and liquid."""
    dx = 1.0 / n_grid
    prof = sdf.thin_glass_profile(bottom_radius=0.09, top_radius=0.11, height=0.18, wall=0.02, bottom=0.02)
    com_offset = 0.07  # link origin (COM) above the bottom's outer face
    pos = np.array([0.5, 0.3, 0.5])
    bottom_y = pos[1] - com_offset
    x, vol = mpm.sample_box([0.5 - 0.08, bottom_y + 0.03, 0.5 - 0.08], [0.5 + 0.08, bottom_y + 0.11, 0.5 + 0.08], dx)
    rho_xz = np.hypot(x[:, 0] - 0.5, x[:, 2] - 0.5)
    keep = rho_xz < 0.06
    x = x[keep]
    vol = np.asarray(vol) if np.ndim(vol) == 0 else np.asarray(vol)[keep]
    m = mpm.make_model(dim=3, n_grid=n_grid, dt=dt, materials=[dict(kind="liquid", E=1e4, nu=0.3, rho=1e3)],
                       particle_x=x, particle_vol=vol, particle_shards=1, dtype=dtype)
    m_liquid = float(jnp.sum(mpm.particle_mass(m)))
    m_glass = 1.5
    glass = ab.build_model([ab.BodySpec(name="glass", pos=tuple(pos), mass=m_glass, inertia=(0.012, 0.010, 0.012),
                                        joints=[ab.JointSpec(type="free")],
                                        geoms=[ab.GeomSpec(type="sdf", shape=sdf.lathe(jnp.asarray(prof, dtype)),
                                                           pos=(0, -com_offset, 0), friction=0.1)])],
                           gravity=(0, -9.8, 0), dt=K * dt, dtype=dtype)
    cfg = contact.ContactConfig.create("forecast", band_capacity=band_capacity)
    sc, st = scene.build(m, mpm.init_state(m, x), bodies=[glass], contact_model=cfg, substeps=K, pose_mode=pose_mode)
    hover = jnp.zeros((1, 6), dtype).at[0, 1].set((m_glass + m_liquid) * 9.8)
    return sc, st, hover


# ---------------------------------------------------------------------------
# the reference code's scheme (for comparison only)
# ---------------------------------------------------------------------------


def _scale_grad(tree, s):
    """Identity in the forward pass, gradient scaled by s."""
    return jax.tree.map(lambda x: x * s + jax.lax.stop_gradient(x * (1 - s)), tree)


def reference_step(sc, state, action, *, shortcuts: bool, ext_grad_scale: float = 1.0):
    """One coupled step as the SoftMAC reference code does it (pose held).

    The averaged wrench (F, τ) of each body becomes one force at
    P = com + (F × τ)/|F|²: the torque about the COM is τ − (τ·F̂)F̂ (skipped
    if every |component| < 1e-10).  ``shortcuts``: the next position does not
    see the force (only the velocity half of the next state does), and the
    gradient into the collider poses read by MPM is scaled by
    ``ext_grad_scale``."""
    action = scene.SceneAction() if action is None else action
    links = tuple(art.link_states(m, s) for m, s in zip(sc.bodies, state.bodies))
    if shortcuts and ext_grad_scale != 1.0:
        links = _scale_grad(links, ext_grad_scale)
    held = sc.replace(pose_mode="hold")
    ms, reactions = scene._mpm_phase(held, state, links, action.mpm, False)
    per_body, _ = scene._split_reactions(sc, reactions)
    bodies = []
    for i, (model, st) in enumerate(zip(sc.bodies, state.bodies)):
        links_i = art.link_states(model, st)
        f = art.geom_wrenches_to_f_ext(model, links_i, per_body[i])
        force, tau = f[:, :3], f[:, 3:]
        f2 = jnp.sum(force * force, -1, keepdims=True)
        big = jnp.any(jnp.abs(f) >= 1e-10, -1, keepdims=True)
        tau_perp = tau - force * jnp.sum(tau * force, -1, keepdims=True) / jnp.where(big, f2, 1.0)
        f = jnp.where(big, jnp.concatenate([force, tau_perp], -1), 0.0)
        w = scene._entry(action.wrench, i)
        if w is not None:
            f = f + w
        u = scene._entry(action.bodies, i)
        nxt = art.step(model, st, u, f)
        if shortcuts:
            nxt = nxt.replace(q=art.step(model, st, u, jax.lax.stop_gradient(f)).q)
        bodies.append(nxt)
    return scene.SceneState(mpm=ms, bodies=tuple(bodies), cloths=state.cloths)


def reference_rollout(sc, state, actions, *, shortcuts: bool, ext_grad_scale: float = 1.0, observe=None):
    def body(s, a):
        s = reference_step(sc, s, a, shortcuts=shortcuts, ext_grad_scale=ext_grad_scale)
        return s, (observe(s) if observe is not None else None)

    return jax.lax.scan(body, state, actions)


# ---------------------------------------------------------------------------
# sections
# ---------------------------------------------------------------------------


def _block(x):
    return jax.block_until_ready(x)


def bench_mpm_only(quick: bool):
    n_grid, lo, hi = (16, 0.3, 0.6) if quick else (32, 0.3, 0.7)
    T, repeat = (5, 2) if quick else (100, 5)
    dx = 1.0 / n_grid
    x, vol = mpm.sample_box([lo] * 3, [hi] * 3, dx)
    m = mpm.make_model(dim=3, n_grid=n_grid, dt=1e-3, materials=[dict(kind="elastic", E=1e4, nu=0.3, rho=1e3)],
                       particle_x=x, particle_vol=vol, dtype=jnp.float32, particle_shards=1)
    s0 = mpm.init_state(m, x)
    rows = []
    for K in (1, 5):
        sc, st = scene.build(m, s0, substeps=K)
        f_scene = jax.jit(lambda s: scene.rollout(sc, s, n_steps=T)[0].mpm.x)
        f_mpm = jax.jit(lambda s: mpm.rollout(m, s, n_steps=T * K)[0].x)
        err = float(jnp.max(jnp.abs(f_scene(st) - f_mpm(s0))))
        # interleave to share the machine's load between the two
        t_s = timeit(lambda: _block(f_scene(st)), repeat=repeat)
        t_m = timeit(lambda: _block(f_mpm(s0)), repeat=repeat)
        t_s = min(t_s, timeit(lambda: _block(f_scene(st)), repeat=repeat, warmup=0))
        rows.append(dict(K=K, n_particles=len(x), n_grid=n_grid, substeps=T * K, scene_s=t_s, mpm_s=t_m,
                         ratio=t_s / t_m, max_abs_diff=err))
    return rows


def bench_stages(quick: bool):
    n_grid, K, repeat = (16, 5, 2) if quick else (32, 5, 5)
    sc, st, hover = pour_scene(n_grid=n_grid, K=K, dtype=jnp.float32)
    model = sc.bodies[0]
    cols = scene.colliders(sc)
    act = scene.SceneAction(wrench=(hover.astype(jnp.float32),))

    def mpm_k(ms):
        return jax.lax.fori_loop(0, K, lambda _, s: mpm.step(sc.mpm, s), ms)

    def contact_k(ms, cst):
        return jax.lax.fori_loop(0, K, lambda _, s: contact.step(sc.mpm, s, cols, cst, sc.contact)[0], ms)

    reac = tuple(jnp.zeros(6, jnp.float32) for _ in range(model.n_geom))

    def rigid(bs):
        links = art.link_states(model, bs)
        cst = art.geom_states(model, links)
        f = art.geom_wrenches_to_f_ext(model, links, reac) + hover
        return art.step(model, bs, None, f), cst

    cst = scene.collider_states(sc, tuple(art.link_states(m_, s) for m_, s in zip(sc.bodies, st.bodies)))
    fs = dict(mpm=(jax.jit(mpm_k), (st.mpm,)), contact_substeps=(jax.jit(contact_k), (st.mpm, cst)),
              rigid=(jax.jit(rigid), (st.bodies[0],)), coupled_step=(jax.jit(lambda s: scene.step(sc, s, act)), (st,)))
    t = {k: timeit(lambda f=f, a=a: _block(f(*a)), repeat=repeat) for k, (f, a) in fs.items()}
    row = dict(scene="pour", n_particles=sc.mpm.n_particles, n_grid=n_grid, K=K,
               mpm_ms=1e3 * t["mpm"], contact_ms=1e3 * (t["contact_substeps"] - t["mpm"]), rigid_ms=1e3 * t["rigid"],
               tracing_ms=0.0, cloth_ms=0.0, coupled_step_ms=1e3 * t["coupled_step"])
    return [row, _taco_stages(quick, repeat)]


def _taco_stages(quick: bool, repeat: int) -> dict:
    """One coupled step of the taco scene (cloth -> MPM, traced cloth contact) split by stage.

    mpm: K plain MPM substeps; contact: K contact substeps against the held cloth
    collider minus the plain ones; tracing: K ``cloth_collider.substep_update``
    calls plus one ``after_cloth_step`` (the grid rebuild and the z update after
    the cloth moved); cloth: one ``cloth.step`` with the attachment targets and a
    vertex load.  float32, the task's small scale (tiny with --quick).
    """
    from softmac_jax import cloth
    from softmac_jax import cloth_collider as ccol
    from softmac_jax import tasks

    task = tasks.make("taco", "tiny" if quick else "small", dtype=jnp.float32)
    sc, st = task.scene, task.state0
    K = sc.substeps
    j = sc.contacting_cloths[0]
    col, cs0 = sc.cloth_colliders[j], st.cloth_contact[0]
    cm, cst = sc.cloths[j], st.cloths[j]
    act = task.actions(sc, task.init_params())
    a0 = jax.tree.map(lambda x: x[0], act)
    cloth_act = a0.cloths[j] if a0.cloths else None
    held = cs0.replace(x=cst.x, v=cst.v)

    def mpm_k(ms):
        return jax.lax.fori_loop(0, K, lambda _, s: mpm.step(sc.mpm, s), ms)

    def contact_k(ms):
        return jax.lax.fori_loop(0, K, lambda _, s: contact.step(sc.mpm, s, (col,), (held,), sc.contact)[0], ms)

    def tracing_k(ms):
        def body(_, c):
            return ccol.substep_update(col, c, ms.x, ms.x + 1e-4, ms.v)
        c = jax.lax.fori_loop(0, K, body, held)
        return ccol.after_cloth_step(col, c, cst.x + 1e-4, cst.v, ms.x)

    f_load = jnp.zeros_like(cst.x)

    def cloth_1(c):
        return cloth.step(cm, c, cloth_act, f_load)

    fs = dict(mpm=(jax.jit(mpm_k), (st.mpm,)), contact_substeps=(jax.jit(contact_k), (st.mpm,)),
              tracing=(jax.jit(tracing_k), (st.mpm,)), cloth=(jax.jit(cloth_1), (cst,)),
              coupled_step=(jax.jit(lambda s: scene.step(sc, s, a0)), (st,)))
    t = {k: timeit(lambda f=f, a=a: _block(f(*a)), repeat=repeat) for k, (f, a) in fs.items()}
    return dict(scene="taco", n_particles=sc.mpm.n_particles, n_grid=max(sc.mpm.n_grid), K=K,
                mpm_ms=1e3 * t["mpm"], contact_ms=1e3 * (t["contact_substeps"] - t["mpm"]), rigid_ms=0.0,
                tracing_ms=1e3 * t["tracing"], cloth_ms=1e3 * t["cloth"], coupled_step_ms=1e3 * t["coupled_step"])


def _fd_check(vg, x0, dirs, h, dx):
    """Central FD of vg's loss along each direction; ``clean``: no particle changed cell
    (at any step) between the two runs, and h/3 gives the same derivative to 1e-6 (no
    contact switch inside the FD interval)."""
    out = []
    for d in dirs:
        fds, same = [], True
        for hh in (h, h / 3):
            (lp, cp), _ = vg(x0 + hh * d)
            (lm, cm), _ = vg(x0 - hh * d)
            fds.append(float((lp - lm) / (2 * hh)))
            same = same and bool(jnp.all(cp == cm))
        out.append(dict(fd=fds[0], clean=same and abs(fds[0] - fds[1]) <= 1e-6 * abs(fds[0])))
    return out


def _grad_case(name, sc, st, loss_of_state, make_action, x0, h, dirs, ref_scale):
    dx = sc.mpm.dx

    def cells(s):
        return jnp.floor(s.mpm.x / dx - 0.5)

    def ours(x):
        fin, c = scene.rollout(sc, st, make_action(x), observe=cells)
        return loss_of_state(fin), c

    def ref(x, shortcuts, scale):
        fin, c = reference_rollout(sc, st, make_action(x), shortcuts=shortcuts, ext_grad_scale=scale, observe=cells)
        return loss_of_state(fin), c

    held = sc.replace(pose_mode="hold")

    def ours_hold(x):
        fin, c = scene.rollout(held, st, make_action(x), observe=cells)
        return loss_of_state(fin), c

    fns = dict(ours=ours, ours_hold=ours_hold, ref_exact=lambda x: ref(x, False, 1.0),
               ref_code=lambda x: ref(x, True, ref_scale))
    vgs = {k: jax.jit(jax.value_and_grad(f, has_aux=True)) for k, f in fns.items()}
    base = _fd_check(vgs["ours"], x0, dirs, h, dx)
    base_ref = _fd_check(vgs["ref_exact"], x0, dirs, h, dx)
    rows = []
    for k, vg in vgs.items():
        _, g = vg(x0)
        for i, d in enumerate(dirs):
            ad = float(jnp.sum(g * d))
            fd = base[i]["fd"]
            row = dict(scene=name, scheme=k, direction=i, fd_ours=fd, ad=ad,
                       rel_err_vs_fd_ours=abs(ad - fd) / max(abs(fd), 1e-300),
                       fd_clean=base[i]["clean"] and base_ref[i]["clean"])
            if k.startswith("ref"):
                row["rel_err_vs_fd_ref"] = abs(ad - base_ref[i]["fd"]) / max(abs(base_ref[i]["fd"]), 1e-300)
            rows.append(row)
    return rows


def bench_grad_error(quick: bool):
    rng = np.random.default_rng(0)
    rows = []
    # door: door-angle loss w.r.t. the gripper's group forces (MPM -> rigid)
    n_grid, K, S, per = (16, 2, 2, 10) if quick else (16, 4, 4, 5)
    sc, st = door_scene(n_grid=n_grid, K=K, pose_mode=scene.DEFAULT_POSE_MODE)
    a0 = jnp.zeros((S, 1, 3)).at[:, 0, 2].set(0.02)
    dirs = [jnp.asarray(rng.normal(size=a0.shape)) for _ in range(2 if quick else 3)]
    rows += _grad_case("door", sc, st, lambda s: 100 * (s.bodies[0].q[0] + 0.1) ** 2,
                       lambda a: scene.SceneAction(mpm=scene.hold_actions(a, per)), a0, 1e-5, dirs, 1 / 40)
    # pour: glass height and tilt + liquid centre of mass w.r.t. the glass wrench (rigid <-> MPM)
    n_grid, K, S, per = (16, 2, 2, 3) if quick else (32, 5, 4, 5)
    sc, st, hover = pour_scene(n_grid=n_grid, K=K, pose_mode=scene.DEFAULT_POSE_MODE)
    mp = mpm.particle_mass(sc.mpm)
    w0 = jnp.zeros((S, 1, 6)).at[:, 0, 5].set(0.3) + hover

    def pour_loss(s):  # glass height and tilt (quaternion z), liquid centre of mass (x, y)
        com = jnp.sum(mp[:, None] * s.mpm.x, 0) / jnp.sum(mp)
        return s.bodies[0].q[1] + 0.5 * s.bodies[0].q[6] + com[0] + com[1]

    dirs = [jnp.asarray(rng.normal(size=w0.shape)) for _ in range(2 if quick else 3)]
    rows += _grad_case("pour", sc, st, pour_loss, lambda w: scene.SceneAction(wrench=(scene.hold_actions(w, per),)),
                       w0, 1e-5, dirs, 1.0)
    return rows


def _trajectory_error(make, n_ref_steps, K, rigid, actions=None):
    """Errors of K-substep runs ("hold", "advance") against the K = 1 run, at
    every coupled step: rigid state (``rigid(state)``) and particle positions.

    Relative figures divide by the reference's own motion (rigid: the largest
    change of ``rigid`` from its start; particles: the RMS displacement at the
    end).  ``score`` = max rigid relative error + max particle relative error."""
    def run(K, mode):
        sc, st = make(K=K, pose_mode=mode)[:2]
        acts = None if actions is None else actions(n_ref_steps // K)
        _, obs = jax.jit(lambda s: scene.rollout(sc, s, acts, n_steps=n_ref_steps // K,
                                                 observe=lambda s: (rigid(s), s.mpm.x)))(st)
        return st, obs

    st1, (r1, x1) = run(1, "hold")
    r1, x1 = r1[K - 1::K], x1[K - 1::K]
    rig_scale = float(jnp.max(jnp.linalg.norm(r1 - rigid(st1), axis=-1)))
    x_scale = float(jnp.sqrt(jnp.mean(jnp.sum((x1[-1] - st1.mpm.x) ** 2, -1))))
    out = {}
    for mode in scene.POSE_MODES:
        _, (rk, xk) = run(K, mode)
        rig = jnp.linalg.norm(rk - r1, axis=-1)
        prms = jnp.sqrt(jnp.mean(jnp.sum((xk - x1) ** 2, -1), -1))
        out[mode] = dict(rigid_err_end=float(rig[-1]), rigid_err_max=float(jnp.max(rig)),
                         rigid_rel_max=float(jnp.max(rig)) / rig_scale,
                         particle_rms_end_m=float(prms[-1]), particle_rms_max_m=float(jnp.max(prms)),
                         particle_rel_max=float(jnp.max(prms)) / x_scale)
        out[mode]["score"] = out[mode]["rigid_rel_max"] + out[mode]["particle_rel_max"]
    return out


def bench_pose_modes(quick: bool):
    rows = []
    T, n_grid = (40, 16) if quick else (200, 32)
    hover = pour_scene(n_grid=n_grid, K=1)[2]
    w = hover.at[0, 5].set(0.3)

    def pour_actions(n):
        return scene.SceneAction(wrench=(jnp.broadcast_to(w, (n, 1, 6)),))

    cases = dict(door=(lambda **k: door_scene(n_grid=n_grid, **k), lambda s: s.bodies[0].q, None),
                 pour=(lambda **k: pour_scene(n_grid=n_grid, **k), lambda s: s.bodies[0].q, pour_actions))
    for K in ((4,) if quick else (5, 10)):
        for name, (make, rigid, actions) in cases.items():
            res = _trajectory_error(make, T, K, rigid, actions)
            for mode, r in res.items():
                rows.append(dict(scene=name, K=K, pose_mode=mode, steps_ref=T, **r))
    return rows


def bench_batch(quick: bool):
    sizes = (1, 2, 8) if quick else (1, 2, 4, 8, 16, 32, 64)
    T, repeat = (2, 1) if quick else (20, 3)
    sc, st = door_scene(n_grid=16, K=2, dtype=jnp.float32)
    devices = jax.local_devices()
    rows = []
    rng = np.random.default_rng(0)
    for B in sizes:
        v = jnp.asarray(1.0 + 0.2 * rng.random(B), jnp.float32)
        a = jnp.asarray(0.01 * rng.normal(size=(B, T, 1, 3)), jnp.float32)

        def one(vb, ab_):
            s0 = st.replace(mpm=st.mpm.replace(v=st.mpm.v * vb))
            return scene.rollout(sc, s0, scene.SceneAction(mpm=ab_))[0].bodies[0].q

        f = jax.jit(jax.vmap(one))
        t0 = time.perf_counter()
        _block(f(v, a))
        compile_s = time.perf_counter() - t0
        t = timeit(lambda: _block(f(v, a)), repeat=repeat)
        row = dict(batch=B, steps=T, seconds=t, scenes_per_s=B / t, compile_s=compile_s)
        # the same batch split over the local devices (jax.sharding), where it divides evenly
        n_dev = len(devices)
        if n_dev > 1 and B % n_dev == 0:
            shard = NamedSharding(Mesh(np.asarray(devices), ("scenes",)), PartitionSpec("scenes"))
            v_sh, a_sh = jax.device_put((v, a), shard)
            _block(f(v_sh, a_sh))
            t_sh = timeit(lambda: _block(f(v_sh, a_sh)), repeat=repeat)
            row.update(seconds_sharded=t_sh, scenes_per_s_sharded=B / t_sh, devices=n_dev)
        rows.append(row)
    base = rows[0]["scenes_per_s"]
    for r in rows:
        r["speedup_vs_1"] = r["scenes_per_s"] / base
        if "scenes_per_s_sharded" in r:
            r["speedup_sharded_vs_1"] = r["scenes_per_s_sharded"] / base
    return rows


def plot_batch(rows, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    b = [r["batch"] for r in rows]
    fig, ax = plt.subplots(figsize=(5, 3.5))
    ax.plot(b, [r["scenes_per_s"] for r in rows], "o-", label="vmap")
    sh = [r for r in rows if "scenes_per_s_sharded" in r]
    if sh:
        ax.plot([r["batch"] for r in sh], [r["scenes_per_s_sharded"] for r in sh], "s-",
                label=f"vmap, sharded over {sh[0]['devices']} devices")
    ax.plot(b, [rows[0]["scenes_per_s"] * x for x in b], "k:", lw=0.8, label="linear")
    ax.set_xscale("log", base=2)
    ax.set_yscale("log")
    ax.set_xlabel("scenes per batch")
    ax.set_ylabel("scenes / s")
    ax.set_title(f"door scene, {rows[0]['steps']} coupled steps, CPU")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    print(f"wrote {path}")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="tiny sizes, to check that the script runs")
    ap.add_argument("--out", default=None, help="result name (default coupled / coupled_quick)")
    ap.add_argument("--only", nargs="*", default=None,
                    help="sections to run (mpm_only stages grad_error pose_modes batch)")
    args = ap.parse_args(argv)
    sections = dict(mpm_only=bench_mpm_only, stages=bench_stages, grad_error=bench_grad_error,
                    pose_modes=bench_pose_modes, batch=bench_batch)
    out = {}
    for name, fn in sections.items():
        if args.only and name not in args.only:
            continue
        t0 = time.perf_counter()
        rows = fn(args.quick)
        print(f"\n== {name} ({time.perf_counter() - t0:.0f} s)")
        print_table(rows)
        out[name] = rows
    tag = args.out or ("coupled_quick" if args.quick else "coupled")
    if "batch" in out:
        plot_batch(out["batch"], RESULTS / f"{tag}_batch.png")
    write_json(tag, dict(quick=args.quick, default_pose_mode=scene.DEFAULT_POSE_MODE, **out))


if __name__ == "__main__":
    main()
