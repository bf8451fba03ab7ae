"""Two-way MPM-cloth contact (issue 13): Fig. 2b, forecast without tracing, Möbius, cost.

Every scene is composed by hand from public functions: per cloth step, K MPM substeps
of ``contact.step`` against the cloth collider (``cloth_collider``) with the tracing
update after each (``cloth_collider.substep_update``), the vertex forces averaged over
the substeps as ``cloth.step``'s f_ext, then ``cloth_collider.after_cloth_step``.

* ``towel`` (Fig. 2b): a towel (``mesh.grid``) dragged down by its four corners
  (cloth attachments) at constant speed onto a plasticine block (MPM PLASTIC).
  Variants: forecast / particle model with tracing, and both without tracing
  (unsigned distance, ``traced=False``).  Per frame: particles on the wrong side by the
  tracing (z = 1) and, independently, particles above the towel's surface under its
  footprint (the towel as a height field over the x-z plane), and those outside the
  footprint; the plasticine's height loss and its squash (height of the same block
  settling with no towel minus its final height).  PNG of the counts, one GIF per
  variant.  The defaults are the setting picked by the sweep (``--sweep``: drag speed x
  penalty stiffness x d_hat, at a given towel stiffness and corner drop).
* ``mobius``: a Möbius strip (``mesh.mobius``, laid horizontal) pressed down at
  constant speed into a plasticine block (all vertices attached): crossed particles.
* ``cost``: float32, the tortilla (``mesh.hex_disc(8, 0.125)``, 384 faces): one MPM
  substep (``mpm.step``) vs one substep with contact against the cloth plus the tracing
  update, and the per-cloth-step update amortised over K, at 1k / 10k / 100k particles
  of which the same number (1k or 10k) lie near the cloth.

Run from the repo root:  python benchmarks/cloth_contact.py [--quick] [--only towel,mobius,cost]
    [--speed 1 --stiffness 3e3 --k-stretch 2000 --d-hat 0.01 --drop 0.15]
  or the towel sweep (no GIFs; appends to cloth_contact_sweep.json):
    python benchmarks/cloth_contact.py --sweep --speeds 0.5,1,2,4 --stiffnesses 1e3,3e4 --k-stretch 2000 [--variants]
Writes benchmarks/results/cloth_contact_{towel,mobius,cost}.json, cloth_contact_crossed.png and
cloth_contact_<variant>.gif (not with --quick).
"""

from __future__ import annotations

import argparse
import itertools
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import softmac_jax  # noqa: E402

softmac_jax.configure_cpu()  # before the first JAX computation

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from benchmarks._common import RESULTS, print_table, timeit, write_json  # noqa: E402
from softmac_jax import cloth, cloth_collider, contact, mesh, mpm, render, tracing  # noqa: E402

# ------------------------------------------------------------------------ the towel scene
N_GRID = 32
DT = 5e-4  # MPM substep [s]
K = 4  # substeps per cloth step (cloth dt 2 ms, the reference's env dt)
TOWEL_N = 12
TOWEL_SIZE = 0.5
TOWEL_Y = 0.28
DRAG_SPEED = 1.0  # towel corners [m/s], downward (Fig. 2b setting, from the sweep)
TOWEL_DROP = 0.15  # towel corner drop [m] (75 cloth steps at DRAG_SPEED)
MOBIUS_SPEED = 0.5  # Moebius strip [m/s], downward
BLOCK_LO, BLOCK_HI = (0.36, 0.1, 0.36), (0.64, 0.25, 0.64)
PLASTICINE = dict(kind="plastic", E=3e4, nu=0.3, rho=1e3, yield_stress=3e3)
D_HAT = 0.01
SEARCH_RADIUS = 0.04
STIFFNESS = 3e4  # penalty per unit mass [1/s^2] (particle model; Moebius and cost)
TOWEL_STIFFNESS = 3e3  # the towel's penalty [1/s^2] (Fig. 2b setting: soft enough to pass through untraced)
TOWEL_K_STRETCH = 2000.0  # towel membrane stiffness (cloth.make_model k_stretch), stiff enough to squash


def plasticine_block(lo, hi, gravity=(0.0, -9.8, 0.0)):
    x, vol = mpm.sample_box(lo, hi, 1.0 / N_GRID, 2)
    model = mpm.make_model(dim=3, n_grid=N_GRID, dt=DT, materials=[PLASTICINE], particle_x=x,
                           particle_vol=vol, gravity=gravity, walls="slip", particle_shards=1)
    return model, x


def coupled_frame(model, cm, col, cfg):
    """One cloth step of the coupled loop: K contact substeps, then the cloth step."""

    def frame(s, cst, cs, action):
        def sub(c, _):
            s, cs, fsum = c
            s_new, (f,) = contact.step(model, s, (col,), (cs,), cfg)
            cs = cloth_collider.substep_update(col, cs, s.x, s_new.x, s_new.v)
            return (s_new, cs, fsum + f), cloth_collider.crossed(cs)

        (s, cs, fsum), cr = jax.lax.scan(sub, (s, cs, jnp.zeros_like(cst.x)), None, length=K)
        cst = cloth.step(cm, cst, action, fsum / K)
        cs = cloth_collider.after_cloth_step(col, cs, cst.x, cst.v, s.x)
        return s, cst, cs, jnp.maximum(jnp.max(cr), cloth_collider.crossed(cs))

    return jax.jit(frame)


def above_surface(px, cx, faces, eps=1e-3):
    """(above, outside): particles above the cloth seen as a height field over x-z (the
    highest layer whose projection contains the particle), by more than ``eps``: the wrong
    side of a towel pressed down; and particles outside the cloth's x-z footprint (no
    face's projection contains them: squeezed out past the rim, neither side)."""
    t = cx[faces]  # (F, 3, 3)
    a, b, c = t[:, 0][None], t[:, 1][None], t[:, 2][None]
    p = px[:, None, :]
    e0, e1, e2 = b - a, c - a, p - a
    det = e0[..., 0] * e1[..., 2] - e0[..., 2] * e1[..., 0]
    det = np.where(np.abs(det) < 1e-12, np.nan, det)
    u = (e2[..., 0] * e1[..., 2] - e2[..., 2] * e1[..., 0]) / det
    v = (e0[..., 0] * e2[..., 2] - e0[..., 2] * e2[..., 0]) / det
    inside = (u >= 0) & (v >= 0) & (u + v <= 1)
    y = a[..., 1] + u * e0[..., 1] + v * e1[..., 1]
    ytop = np.max(np.where(inside, y, -np.inf), 1)
    under = np.any(inside, 1)
    return int(np.sum(under & (px[:, 1] > ytop + eps))), int(np.sum(~under))


_ALONE = {}


def block_alone_top(n_frames):
    """99th-percentile height [m] of the plasticine block after n_frames cloth steps with no
    towel (its own settling under gravity): the reference for the towel's squash."""
    if n_frames not in _ALONE:
        model, x = plasticine_block(BLOCK_LO, BLOCK_HI)
        s = mpm.init_state(model, jnp.asarray(x, jnp.float32))
        run = jax.jit(lambda s: jax.lax.scan(lambda s, _: (mpm.step(model, s), None), s, None,
                                             length=n_frames * K)[0])
        _ALONE[n_frames] = float(np.percentile(np.asarray(run(s).x)[:, 1], 99))
    return _ALONE[n_frames]


def run_towel(kind, traced, n_frames, gif_every, out_gif=None, speed=DRAG_SPEED, stiffness=TOWEL_STIFFNESS,
              d_hat=D_HAT, k_stretch=TOWEL_K_STRETCH):
    """One towel run: corners dragged down at ``speed`` [m/s] for ``n_frames`` cloth steps."""
    model, x = plasticine_block(BLOCK_LO, BLOCK_HI)
    m = mesh.grid(TOWEL_N, TOWEL_N, size=(TOWEL_SIZE, TOWEL_SIZE), plane="xz")
    off = 0.5 - TOWEL_SIZE / 2
    m = m.transformed(1.0, (off, TOWEL_Y, off))
    corners = (0, TOWEL_N - 1, TOWEL_N * (TOWEL_N - 1), TOWEL_N * TOWEL_N - 1)
    cm = cloth.make_model(m, k_stretch=k_stretch, k_bend=2e-3, density=0.3, damping=2.0, dt=K * DT,
                          attach=corners)
    tm = tracing.build(m, len(x), search_radius=SEARCH_RADIUS)
    col = cloth_collider.create(tm, model, friction=0.5, d_hat=d_hat, softness=200.0, traced=traced)
    cfg = contact.ContactConfig.create(kind, band_capacity=0, stiffness=stiffness)
    s = mpm.init_state(model, jnp.asarray(x, jnp.float32))
    cst = cloth.init_state(cm)
    cs = cloth_collider.init_state(col, cst.x, cst.v, s.x, s.v)
    frame = coupled_frame(model, cm, col, cfg)
    x0 = np.asarray(cst.x)[list(corners)]
    top0 = float(np.percentile(np.asarray(s.x)[:, 1], 99))
    crossed, above, outside, frames = [], [], [], []
    t0 = time.perf_counter()
    for i in range(n_frames):
        action = jnp.asarray(x0 - np.array([0.0, speed * (i + 1) * K * DT, 0.0]), jnp.float32)
        s, cst, cs, cr = frame(s, cst, cs, action)
        px, cx = np.asarray(s.x), np.asarray(cst.x)
        crossed.append(int(cr))
        a, o = above_surface(px, cx, np.asarray(m.faces))
        above.append(a)
        outside.append(o)
        if out_gif is not None and i % gif_every == 0:
            frames.append((px, cx))
    wall = time.perf_counter() - t0
    top1 = float(np.percentile(np.asarray(s.x)[:, 1], 99))
    alone = block_alone_top(n_frames)
    if out_gif is not None and frames:
        cam = render.default_camera(np.array([0.2, 0.05, 0.2]), np.array([0.8, 0.4, 0.8]), direction=(0.9, 0.5, 1.0))
        imgs = [render.render_frame(px, (0.85, 0.45, 0.25), radius=0.006, camera=cam, size=(160, 160),
                                    meshes=[(cx, np.asarray(m.faces), (0.3, 0.5, 0.9))]) for px, cx in frames]
        render.write_gif(np.stack(imgs), out_gif, fps=12)
    return dict(kind=kind, traced=traced, speed=speed, stiffness=stiffness, d_hat=d_hat, k_stretch=k_stretch,
                n_particles=len(x), n_frames=n_frames, max_crossed=max(crossed), final_crossed=crossed[-1],
                max_above=max(above), final_above=above[-1], max_outside=max(outside), top_height_start=top0,
                top_height_end=top1,
                height_loss=top0 - top1, top_height_alone=alone, squash=alone - top1,
                corner_drop=speed * n_frames * K * DT,
                nonfinite=int(not np.all(np.isfinite(np.asarray(s.x)))), loadavg=os.getloadavg()[0],
                flags=int(cloth_collider.flags(cs)), wall_s=wall, crossed=crossed, above=above, outside=outside)


def run_mobius(kind, n_frames):
    model, x = plasticine_block((0.3, 0.1, 0.3), (0.7, 0.22, 0.7))
    mb = mesh.mobius(48, 5, radius=0.15, width=0.08)
    v = np.asarray(mb.vertices)[:, [0, 2, 1]] + np.array([0.5, 0.3, 0.5])  # ring horizontal
    mb = mesh.ClothMesh(v, mb.faces)
    allv = tuple(range(len(v)))
    cm = cloth.make_model(mb, k_stretch=80.0, k_bend=2e-3, density=0.3, dt=K * DT, attach=allv)
    tm = tracing.build(mb, len(x), search_radius=SEARCH_RADIUS)
    col = cloth_collider.create(tm, model, friction=0.5, d_hat=D_HAT, softness=200.0)
    cfg = contact.ContactConfig.create(kind, band_capacity=0, stiffness=STIFFNESS)
    s = mpm.init_state(model, jnp.asarray(x, jnp.float32))
    cst = cloth.init_state(cm)
    cs = cloth_collider.init_state(col, cst.x, cst.v, s.x, s.v)
    frame = coupled_frame(model, cm, col, cfg)
    crossed = []
    for i in range(n_frames):
        action = jnp.asarray(v - np.array([0.0, MOBIUS_SPEED * (i + 1) * K * DT, 0.0]), jnp.float32)
        s, cst, cs, cr = frame(s, cst, cs, action)
        crossed.append(int(cr))
    low = float(np.min(np.asarray(cst.x)[:, 1]))
    return dict(kind=kind, n_particles=len(x), n_faces=int(len(mb.faces)), n_frames=n_frames,
                max_crossed=max(crossed), strip_lowest_y=low, block_top_y=0.22,
                flags=int(cloth_collider.flags(cs)), crossed=crossed)


# --------------------------------------------------------------------------------- cost
COST_RADIUS = 0.05


def run_cost(n_total, n_near, kind, reps, band_capacity=0.0):
    """float32 times [ms] of one MPM substep and its cloth-contact overhead.

    ``band_capacity``: the contact config's (0: the forecast pass on every particle,
    the choice under ``vmap``; the default 0.25: on the band particles only)."""
    rng = np.random.default_rng(0)
    disc = mesh.hex_disc(8, 0.125).transformed(1.0, (1.5, 1.0, 1.5))
    rad = 1.0 * np.sqrt(rng.uniform(0, 1, n_total))
    ang = rng.uniform(0, 2 * np.pi, n_total)
    y = np.where(np.arange(n_total) < n_near, 1.0 + rng.uniform(-0.8, 0.8, n_total) * COST_RADIUS,
                 rng.uniform(1.2, 2.5, n_total))
    x = np.stack([1.5 + rad * np.sin(ang), y, 1.5 + rad * np.cos(ang)], 1)
    model = mpm.make_model(dim=3, n_grid=64, dt=2e-4, domain_size=3.0,
                           materials=[dict(kind="elastic", E=1e4, nu=0.3, rho=1e3)], particle_x=x,
                           particle_vol=(3.0 / 64 / 2) ** 3, particle_shards=1)
    tm = tracing.build(disc, n_total, search_radius=COST_RADIUS, band_capacity=max(n_near * 2, 256))
    col = cloth_collider.create(tm, model, friction=0.5, d_hat=0.025, softness=200.0)
    cfg = contact.ContactConfig.create(kind, band_capacity=band_capacity, stiffness=STIFFNESS)
    s = mpm.init_state(model, jnp.asarray(x, jnp.float32))
    cx = jnp.asarray(disc.vertices, jnp.float32)
    cv = jnp.zeros_like(cx).at[:, 1].set(-0.1)
    cs = cloth_collider.init_state(col, cx, cv, s.x, s.v)
    plain = jax.jit(lambda s: mpm.step(model, s))

    @jax.jit
    def coupled(s, cs):
        s_new, (f,) = contact.step(model, s, (col,), (cs,), cfg)
        return s_new, cloth_collider.substep_update(col, cs, s.x, s_new.x, s_new.v), f

    @jax.jit
    def after(cs, s):
        return cloth_collider.after_cloth_step(col, cs, cs.x + 1e-3, cs.v, s.x)

    block = jax.block_until_ready
    t_mpm = timeit(lambda: block(plain(s)), repeat=reps)
    t_cpl = timeit(lambda: block(coupled(s, cs)), repeat=reps)
    t_aft = timeit(lambda: block(after(cs, s)), repeat=reps)
    over = t_cpl - t_mpm + t_aft / K
    return dict(kind=kind, band_capacity=band_capacity, n_particles=n_total, n_near=n_near,
                loadavg=os.getloadavg()[0], mpm_substep_ms=1e3 * t_mpm,
                contact_substep_ms=1e3 * t_cpl, after_cloth_ms=1e3 * t_aft,
                overhead_per_substep_ms=1e3 * over, overhead_ratio=over / t_mpm)


SWEEP_KEYS = ("kind", "traced", "speed", "stiffness", "d_hat", "k_stretch", "n_frames", "corner_drop",
              "max_crossed", "final_crossed", "max_above", "final_above", "max_outside", "height_loss", "squash",
              "flags", "nonfinite", "wall_s", "loadavg")


def _floats(text):
    return [float(t) for t in text.split(",") if t]


def _frames_for(drop, speed):
    return max(1, int(round(drop / (speed * K * DT))))


def run_sweep(args):
    """Towel runs over drag speed x penalty stiffness x d_hat (same corner drop), no GIFs.

    Rows are appended to cloth_contact_sweep.json (a row with the same variant and setting
    is replaced), so a sweep can be run in pieces."""
    path = RESULTS / "cloth_contact_sweep.json"
    rows = []
    if path.exists() and not args.quick:
        import json

        rows = json.load(open(path)).get("sweep", [])
    def key(r):
        return tuple(r[k] for k in ("kind", "traced", "speed", "stiffness", "d_hat", "k_stretch", "n_frames"))

    for speed in _floats(args.speeds):
        for stiffness in _floats(args.stiffnesses):
            for d_hat in _floats(args.d_hats):
                for tag in args.variants.split(","):
                    kind, tr = tag.split("_")
                    n = 2 if args.quick else _frames_for(args.drop, speed)
                    r = run_towel(kind, tr == "traced", n, gif_every=0, speed=speed, stiffness=stiffness,
                                  d_hat=d_hat, k_stretch=args.k_stretch)
                    r = {k: r[k] for k in SWEEP_KEYS} | {k: r[k] for k in ("crossed", "above", "outside")}
                    rows = [q for q in rows if key(q) != key(r)] + [r]
                    print(tag, {k: r[k] for k in SWEEP_KEYS}, flush=True)
                    if not args.quick:
                        write_json("cloth_contact_sweep", dict(sweep=rows))
    print_table([{k: r.get(k) for k in SWEEP_KEYS} for r in rows],
                ["kind", "traced", "speed", "stiffness", "d_hat", "n_frames", "max_crossed", "max_above",
                 "final_above", "height_loss", "squash", "flags"])
    return rows


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="a few frames, small cost sizes, writes nothing")
    ap.add_argument("--only", default="towel,mobius,cost")
    ap.add_argument("--frames", type=int, default=None,
                    help="towel cloth steps (2 ms each); default: --drop / (--speed x 2 ms)")
    ap.add_argument("--drop", type=float, default=TOWEL_DROP, help="towel corner drop [m] (sets the frame count)")
    ap.add_argument("--speed", type=float, default=DRAG_SPEED, help="towel corner drag speed [m/s]")
    ap.add_argument("--stiffness", type=float, default=TOWEL_STIFFNESS,
                    help="towel penalty stiffness per unit mass [1/s^2] (particle model)")
    ap.add_argument("--d-hat", type=float, default=D_HAT, help="contact band d_hat [m]")
    ap.add_argument("--k-stretch", type=float, default=TOWEL_K_STRETCH, help="towel membrane stiffness")
    ap.add_argument("--variants", default="forecast_traced,particle_traced,particle_untraced,forecast_untraced")
    ap.add_argument("--sweep", action="store_true", help="towel sweep over --speeds x --stiffnesses x --d-hats")
    ap.add_argument("--speeds", default="0.5,1,2,4")
    ap.add_argument("--stiffnesses", default=str(TOWEL_STIFFNESS))
    ap.add_argument("--d-hats", default=str(D_HAT))
    args = ap.parse_args()
    if args.sweep:
        run_sweep(args)
        return
    parts = set(args.only.split(","))
    out = {}
    n_frames = 3 if args.quick else (args.frames or _frames_for(args.drop, args.speed))
    if "towel" in parts:
        rows = []
        for tag in args.variants.split(","):
            kind, tr = tag.split("_")
            traced = tr == "traced"
            gif = None if args.quick else RESULTS / f"cloth_contact_{tag}.gif"
            r = run_towel(kind, traced, n_frames, gif_every=max(1, n_frames // 20), out_gif=gif, speed=args.speed,
                          stiffness=args.stiffness, d_hat=args.d_hat, k_stretch=args.k_stretch)
            rows.append(r)
            print(tag, {k: v for k, v in r.items() if k not in ("crossed", "above", "outside")}, flush=True)
        out["towel"] = rows
        if not args.quick:
            write_json("cloth_contact_towel", dict(towel=rows))
        print_table([{k: v for k, v in r.items() if k not in ("crossed", "above", "outside")} for r in rows],
                    ["kind", "traced", "speed", "stiffness", "max_crossed", "max_above", "final_above",
                     "height_loss", "squash", "flags", "wall_s"])
        if not args.quick:
            t = np.arange(1, n_frames + 1) * K * DT
            names = [f"{r['kind']}, {'traced' if r['traced'] else 'unsigned'}" for r in rows]
            render.plot_curve(t, [r["above"] for r in rows] + [r["crossed"] for r in rows if r["traced"]],
                              RESULTS / "cloth_contact_crossed.png", xlabel="time [s]",
                              ylabel="particles on the wrong side",
                              title=f"Fig. 2b: towel dragged at {args.speed:g} m/s, k = {args.stiffness:g}/s^2",
                              labels=[f"{n}: above the towel" for n in names]
                              + [f"{n}: z = 1" for n, r in zip(names, rows) if r["traced"]])
    if "mobius" in parts:
        rows = [run_mobius(kind, 3 if args.quick else 100) for kind in ("forecast", "particle")]
        out["mobius"] = rows
        if not args.quick:
            write_json("cloth_contact_mobius", dict(mobius=rows))
        print_table([{k: v for k, v in r.items() if k != "crossed"} for r in rows])
    if "cost" in parts:
        sizes = [(1000, 1000)] if args.quick else [(10000, 1000), (1000, 1000), (100000, 1000), (10000, 10000)]
        out["cost"] = []
        for (n, m), band in itertools.product(sizes, (0.0, 0.25)):
            out["cost"].append(run_cost(n, m, "forecast", 2 if args.quick else 5, band))
            print(out["cost"][-1], flush=True)
            if not args.quick:
                write_json("cloth_contact_cost", dict(cost=out["cost"]))
        print_table(out["cost"])


if __name__ == "__main__":
    main()
