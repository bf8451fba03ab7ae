"""Table II of SoftMAC (§V-B, Fig. 6): liquid in a shaken 2D ring, per contact model.

Scene (``_contact_scenes.RingScene``; the paper gives none of these, facts §7):
unit square, n_grid = 128 (dx = 1/128), closed ring of inner radius r = 0.25
centred at (0.5, 0.5), wall thickness 1/32 (4 cells) or 1/64 (2 cells); liquid
(E = 5e4 Pa, nu = 0.3, i.e. lambda = 2.9e4 Pa, sound speed 5.4 m/s, rho = 1e3
kg/m^2) filling the lower half of the disc at 3 x 3 particles per cell (14,300
particles, particle mass rho (dx/3)^2 = 6.78e-3 kg), gravity 9.8 m/s^2 down,
float32.  dt = 2.5e-4 s, 8 substeps per frame (2 ms); (c + v) dt / dx < 0.3.
The ring moves horizontally at a constant speed v whose sign flips so that it
travels +-0.1 m about the centre (period 2 * 0.1 / (v * 2 ms) frames between
flips: 50 at 2 m/s), for 1,100 frames.  Container friction mu = 0.

Models: grid; particle with stiffness per unit mass k (f = -k m_p (d - d_hat) n,
acceleration k (d_hat - d), particle mass 6.78e-3 kg) at two values in the
paper's 400 : 600 ratio playing its k = 400 / 600 roles (default 4e5 / 6e5
[1/s^2]; ``--k``); forecast (one normalised descent step, default alpha,
with diagnostics on in the per-run timings, off in the A/B timing).

Penetration counts at the last frame: "in wall" |x - c| > r (penetrated the
inner surface), "escaped" |x - c| > r + t/2 (past the wall's mid-line: the SDF
now pushes them out) and "through" |x - c| > r + t.  Rebound: the largest
outward speed relative to the wall of particles in the contact band, over all
frames except the 3 after each reversal (``_contact_scenes.rebound_speed``);
a run "rebounds" when it exceeds REBOUND_FACTOR x v.

Sharding: the model takes ``mpm.make_model``'s default ``particle_shards`` (two
shards on a 2-device CPU for 14,300 particles: ``contact.step`` runs its particle
stages sharded); ``--particle-shards 1`` runs on one device.  In float32 the two
differ by summation-order round-off, which the shaken liquid amplifies (the
quick scene: a few particles' counts after 100 frames).

Timing: every run's wall time, and forecast vs grid on the claim scene timed
A/B interleaved in this process (best of ``--repeat``, wall and process CPU
time, with the load average).

    python benchmarks/contact_table2.py [--quick] [--frames 1100] [--speeds 0.5 1 2]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from _common import RESULTS, print_table, write_json  # noqa: E402
from _contact_scenes import RingScene, build_ring, cfl, make_runner, period_frames, rebound_speed, ring_collider  # noqa: E402

from softmac_jax import contact  # noqa: E402

#: A run rebounds when a band particle leaves the wall faster than this times v.
REBOUND_FACTOR = 2.0
AMPLITUDE = 0.1  # [m]
THICKNESSES = (1 / 32, 1 / 64)


def configs(k_low: float, k_high: float):
    return {
        "grid": contact.ContactConfig.create("grid"),
        f"particle k={k_low:g}": contact.ContactConfig.create("particle", stiffness=k_low),
        f"particle k={k_high:g}": contact.ContactConfig.create("particle", stiffness=k_high),
        "forecast": contact.ContactConfig.create("forecast", diagnostics=True),
    }


def run_one(runner, state, cs, col, speed, period):
    t0, c0 = time.perf_counter(), time.process_time()
    s, out = jax.block_until_ready(runner(state, cs, col, jnp.float32(speed), jnp.int32(period), jnp.int32(0)))
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    out = {k: np.asarray(v) for k, v in out.items()}
    eq_b, eq_a = float(out["eq4_before"].sum()), float(out["eq4_after"].sum())
    return dict(
        in_wall=int(out["n_in_wall"][-1]),
        max_depth=float(out["max_depth"][-1]),
        escaped=int(out["n_past_mid"][-1]),
        through=int(out["n_through"][-1]),
        rebound_speed=rebound_speed(out),
        max_out_all=float(np.max(out["max_out"][5:])),
        eq4_decrease=(1.0 - eq_a / eq_b) if eq_b > 0 else None,
        finite=bool(out["finite"].all()),
        time_s=wall,
        cpu_s=cpu,
        loadavg=os.getloadavg()[0],
    )


def ab_timing(runners, state, cs, col, speed, period, repeat):
    """Interleaved best-of timing of the grid and forecast runners."""
    best = {k: [np.inf, np.inf] for k in runners}
    loads = []
    for _ in range(repeat):
        for k, r in runners.items():
            t0, c0 = time.perf_counter(), time.process_time()
            jax.block_until_ready(r(state, cs, col, jnp.float32(speed), jnp.int32(period), jnp.int32(0)))
            best[k][0] = min(best[k][0], time.perf_counter() - t0)
            best[k][1] = min(best[k][1], time.process_time() - c0)
            loads.append(os.getloadavg()[0])
    return best, loads


def plot(rows, speeds, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 4), sharey=True)
    for ax, key, title in ((axes[0], "in_wall", "|x - c| > r (in or past the wall)"),
                           (axes[1], "escaped", "|x - c| > r + t/2 (escaped)")):
        for model in dict.fromkeys(r["model"] for r in rows):
            for t, ls in zip(THICKNESSES, ("-", "--")):
                sel = [r for r in rows if r["model"] == model and abs(r["thickness"] - t) < 1e-12]
                sel.sort(key=lambda r: r["speed"])
                ax.plot([r["speed"] for r in sel], [r[key] + 0.5 for r in sel], ls, marker="o",
                        label=f"{model}, t=1/{round(1 / t)}")
        ax.set_yscale("log")
        ax.set_xlabel("shaking speed v [m/s]")
        ax.set_title(title, fontsize=9)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("particles at the last frame (+0.5)")
    axes[1].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    print(f"wrote {path}")


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="100 frames, v = 2 only, per_cell 2")
    ap.add_argument("--frames", type=int, default=1100, help="frames at the claim speed")
    ap.add_argument("--sweep-frames", type=int, default=None, help="frames at the other speeds (default --frames)")
    ap.add_argument("--speeds", type=float, nargs="+", default=[0.5, 1.0, 2.0])
    ap.add_argument("--claim-speed", type=float, default=2.0)
    ap.add_argument("--k", type=float, nargs=2, default=[4e5, 6e5], metavar=("K_LOW", "K_HIGH"),
                    help="particle-model stiffnesses per unit mass [1/s^2]")
    ap.add_argument("--timing-frames", type=int, default=100)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--per-cell", type=int, default=3)
    ap.add_argument("--tag", default="", help="suffix of the result files")
    ap.add_argument("--models", nargs="+", default=None, help="subset of grid, particle, forecast")
    ap.add_argument("--particle-shards", type=int, default=None,
                    help="mpm particle shards (default: make_model's choice; 1 = one device)")
    args = ap.parse_args()
    if args.quick:
        args.frames, args.speeds, args.claim_speed, args.per_cell = 100, [2.0], 2.0, 2
        args.timing_frames, args.repeat = 50, 2
    sweep_frames = args.sweep_frames or args.frames
    if args.claim_speed not in args.speeds:
        args.speeds.append(args.claim_speed)
    sc = RingScene(per_cell=args.per_cell)
    name = "contact_table2" + ("_quick" if args.quick else "") + (f"_{args.tag}" if args.tag else "")
    print(f"load {os.getloadavg()}")

    model, state, _, cs = build_ring(sc, THICKNESSES[0], max_speed=max(args.speeds), particle_shards=args.particle_shards)
    print(f"{model.n_particles} particles, dx = {sc.dx:.5f}, dt = {sc.dt}, {sc.substeps} substeps/frame, "
          f"CFL (c + v) dt/dx = {cfl(sc, max(args.speeds)):.3f}")
    cfgs = configs(*args.k)
    if args.models:
        cfgs = {k: c for k, c in cfgs.items() if k.split()[0] in args.models}
    col0 = ring_collider(sc, THICKNESSES[0])
    ex = (state, cs, col0, jnp.float32(1.0), jnp.int32(2), jnp.int32(0))
    horizons = {args.frames, sweep_frames}
    runners = {(k, h): make_runner(model, sc, c, h).lower(*ex).compile() for k, c in cfgs.items() for h in horizons}
    rows = []
    order = [args.claim_speed] + sorted(v for v in args.speeds if v != args.claim_speed)  # the claim first
    for speed in order:
        period = period_frames(sc, speed, AMPLITUDE)
        for t in THICKNESSES:
            col = ring_collider(sc, t)
            frames = args.frames if speed == args.claim_speed else sweep_frames
            for mname in cfgs:
                runner = runners[(mname, frames)]
                r = dict(model=mname, thickness=t, wall=f"1/{round(1 / t)}", speed=speed, period=period, frames=frames,
                         **run_one(runner, state, cs, col, speed, period))
                r["rebound"] = bool(r["rebound_speed"] > REBOUND_FACTOR * speed)
                rows.append(r)
                print_table([r], ["model", "wall", "speed", "frames", "in_wall", "max_depth", "escaped", "through", "rebound_speed",
                                  "rebound", "eq4_decrease", "time_s", "loadavg"])
                write_json(name + "_partial", dict(rows=rows))

    claim = [r for r in rows if r["speed"] == args.claim_speed]
    print(f"\nTable II at v = {args.claim_speed} m/s, {args.frames} frames:")
    print_table(claim, ["model", "wall", "in_wall", "max_depth", "escaped", "through", "rebound_speed", "rebound",
                        "eq4_decrease", "time_s", "cpu_s", "loadavg"])

    timing = None
    if "grid" in cfgs and "forecast" in cfgs:
        timing = time_ab(args, sc, model, state, cs, cfgs, ex)
    write_json(name, dict(scene=scene_record(args, sc, model, sweep_frames), rows=rows, timing=timing))
    if len(args.speeds) > 1:
        plot(rows, args.speeds, RESULTS / f"{name}.png")


def time_ab(args, sc, model, state, cs, cfgs, ex):
    period = period_frames(sc, args.claim_speed, AMPLITUDE)
    col = ring_collider(sc, THICKNESSES[1])
    tr = {k: make_runner(model, sc, cfgs[k].replace(diagnostics=False), args.timing_frames).lower(*ex).compile()
          for k in ("grid", "forecast")}
    best, loads = ab_timing(tr, state, cs, col, args.claim_speed, period, args.repeat)
    timing = dict(frames=args.timing_frames, repeat=args.repeat, loadavg=loads,
                  grid_wall_s=best["grid"][0], forecast_wall_s=best["forecast"][0],
                  grid_cpu_s=best["grid"][1], forecast_cpu_s=best["forecast"][1],
                  ratio_wall=best["forecast"][0] / best["grid"][0], ratio_cpu=best["forecast"][1] / best["grid"][1])
    print(f"\nforecast / grid (A/B interleaved, best of {args.repeat}, {args.timing_frames} frames): "
          f"wall {timing['ratio_wall']:.3f}, cpu {timing['ratio_cpu']:.3f} (load {np.mean(loads):.1f})")
    return timing


def scene_record(args, sc, model, sweep_frames):
    return dict(n_grid=sc.n_grid, radius=sc.radius, thicknesses=THICKNESSES, per_cell=sc.per_cell,
                 n_particles=model.n_particles, particle_mass=float(sc.rho * (sc.dx / sc.per_cell) ** 2),
                 E=sc.E, nu=sc.nu, rho=sc.rho, dt=sc.dt, substeps=sc.substeps, frames=args.frames,
                 sweep_frames=sweep_frames, amplitude=AMPLITUDE, friction=sc.friction, cfl=cfl(sc, max(args.speeds)),
                 stiffness_convention="per unit mass: f = -k m_p (d - d_hat) n [1/s^2]", k=args.k,
                rebound_factor=REBOUND_FACTOR, dtype="float32", particle_shards=model.particle_shards)


if __name__ == "__main__":
    main()
