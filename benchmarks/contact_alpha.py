"""The eq. 4 objective of the forecast model: decrease per correction, vs alpha and iterations.

SoftMAC (§III-B, §V-B) corrects the grid velocities towards
argmin_v ||W^T v - v_tgt||^2 (eq. 4) by one gradient step (eq. 5,
alpha = 0.2), and reports an 83.1 % average decrease of the objective in its
2D test.  Here, on the Table II ring scene (``_contact_scenes``, wall 1/64,
shaken at 2 m/s), states are taken every ``--chunk`` frames of a default
forecast run, and on each state one substep is evaluated with diagnostics:

1. decrease 1 - after/before vs alpha, for the mass-normalised step
   (``normalize=True``: v_i -= alpha sum_p w_ip m_p r_p / m_i) and the plain
   eq. 5 (``normalize=False``), at 3 x 3 and 2 x 2 particles per cell;
2. decrease vs the number of correction iterations, descent (default alpha)
   and conjugate gradients (``solver="cg"``, mass-weighted objective);
3. for each iteration count, a ring run of ``--frames`` frames: penetration
   (in wall / escaped at the last frame), rebound speed, the mean decrease over
   all substeps, and the run's wall and process CPU time (one process, runs
   interleaved per count).

The reported "decrease" is the mean over states of the per-state relative
decrease (the paper's "on average"); the ratio of sums is also stored.

    python benchmarks/contact_alpha.py [--quick]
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
from _contact_scenes import RingScene, build_ring, make_runner, period_frames, rebound_speed  # noqa: E402

from softmac_jax import contact  # noqa: E402

SPEED = 2.0
THICKNESS = 1 / 64
AMPLITUDE = 0.1
ALPHAS_NORM = (0.25, 0.5, 0.75, 1.0, 1.25, 1.5, 1.75, 2.0)
ALPHAS_PLAIN = (0.02, 0.05, 0.1, 0.15, 0.2, 0.3, 0.5)
ITERATIONS = (1, 2, 4, 8)


def collect_states(sc, n_states, chunk):
    model, st, col, cs = build_ring(sc, THICKNESS, max_speed=SPEED)
    period = period_frames(sc, SPEED, AMPLITUDE)
    ex = (st, cs, col, jnp.float32(SPEED), jnp.int32(period), jnp.int32(0))
    runner = make_runner(model, sc, contact.ContactConfig.create("forecast"), chunk).lower(*ex).compile()
    states = []
    for i in range(n_states):
        (st, cs), _ = runner(st, cs, col, jnp.float32(SPEED), jnp.int32(period), jnp.int32(i * chunk))
        states.append((st, cs))
    return model, col, states


def one_step_decrease(model, col, states, config):
    f = jax.jit(lambda s, c, cfg: contact.step_with_info(model, s, (col,), (c,), cfg)[2])
    ratios, before, after = [], 0.0, 0.0
    for s, c in states:
        aux = f(s, c, config)
        b, a = float(aux["eq4_before"]), float(aux["eq4_after"])
        if b > 0:
            ratios.append(a / b)
            before, after = before + b, after + a
    return dict(decrease=1.0 - float(np.mean(ratios)), decrease_of_sums=1.0 - after / before,
                worst=1.0 - float(np.max(ratios)), n_states=len(ratios))


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--states", type=int, default=8)
    ap.add_argument("--chunk", type=int, default=25, help="frames between sampled states")
    ap.add_argument("--frames", type=int, default=300, help="frames of each ring run vs iterations")
    args = ap.parse_args()
    iters = ITERATIONS
    if args.quick:
        args.states, args.chunk, args.frames = 3, 10, 30
        iters = (1, 2)
    print(f"load {os.getloadavg()}")
    name = "contact_alpha" + ("_quick" if args.quick else "")

    alpha_rows = []
    densities = (3,) if args.quick else (3, 2)
    for pc in densities:
        sc = RingScene(per_cell=pc)
        model, col, states = collect_states(sc, args.states, args.chunk)
        for normalize, alphas in ((True, ALPHAS_NORM), (False, ALPHAS_PLAIN)):
            for a in alphas:
                cfg = contact.ContactConfig.create("forecast", alpha=a, normalize=normalize, diagnostics=True)
                r = dict(per_cell=pc * pc, normalize=normalize, alpha=a, **one_step_decrease(model, col, states, cfg))
                alpha_rows.append(r)
                print_table([r])
        if pc == 3:
            main_model, main_col, main_states, main_sc = model, col, states, sc

    iter_rows = []
    for solver in ("descent", "cg"):
        for it in iters:
            cfg = contact.ContactConfig.create("forecast", solver=solver, iterations=it, diagnostics=True)
            r = dict(solver=solver, iterations=it, **one_step_decrease(main_model, main_col, main_states, cfg))
            iter_rows.append(r)

    # ring runs vs iteration count (one process; counts interleaved descent/cg)
    sc = main_sc
    model, st, col, cs = build_ring(sc, THICKNESS, max_speed=SPEED)
    period = period_frames(sc, SPEED, AMPLITUDE)
    ex = (st, cs, col, jnp.float32(SPEED), jnp.int32(period), jnp.int32(0))
    for r in iter_rows:
        cfg = contact.ContactConfig.create("forecast", solver=r["solver"], iterations=r["iterations"], diagnostics=True)
        runner = make_runner(model, sc, cfg, args.frames).lower(*ex).compile()
        t0, c0 = time.perf_counter(), time.process_time()
        (_, _), out = jax.block_until_ready(runner(*ex))
        r["run_wall_s"], r["run_cpu_s"] = time.perf_counter() - t0, time.process_time() - c0
        r["loadavg"] = os.getloadavg()[0]
        out = {k: np.asarray(v) for k, v in out.items()}
        r["in_wall"], r["escaped"] = int(out["n_in_wall"][-1]), int(out["n_past_mid"][-1])
        r["rebound_speed"] = rebound_speed(out)
        r["run_decrease_of_sums"] = 1.0 - float(out["eq4_after"].sum() / out["eq4_before"].sum())
        print_table([r])

    print("\none-step decrease vs alpha (mean over states):")
    print_table(alpha_rows, ["per_cell", "normalize", "alpha", "decrease", "decrease_of_sums", "worst"])
    print("\nvs iterations:")
    print_table(iter_rows, ["solver", "iterations", "decrease", "in_wall", "escaped", "rebound_speed",
                            "run_decrease_of_sums", "run_cpu_s", "run_wall_s", "loadavg"])
    default = contact.ContactConfig.create("forecast")
    d_row = [r for r in alpha_rows if r["per_cell"] == 9 and r["normalize"] and abs(r["alpha"] - float(default.alpha)) < 1e-9]
    if d_row:
        print(f"\ndecrease at the default (normalised, alpha = {float(default.alpha)}): {d_row[0]['decrease']:.3f}")
    write_json(name, dict(scene=dict(speed=SPEED, thickness=THICKNESS, states=args.states, chunk=args.chunk,
                                     frames=args.frames, default_alpha=float(default.alpha)),
                          alpha=alpha_rows, iterations=iter_rows))
    plot(alpha_rows, iter_rows, RESULTS / f"{name}.png")


def plot(alpha_rows, iter_rows, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 3, figsize=(13, 3.8))
    for pc in sorted({r["per_cell"] for r in alpha_rows}):
        for norm, ls in ((True, "-"), (False, "--")):
            sel = [r for r in alpha_rows if r["per_cell"] == pc and r["normalize"] == norm]
            ax[0].plot([r["alpha"] for r in sel], [r["decrease"] for r in sel], ls, marker="o",
                       label=f"{'normalised' if norm else 'plain eq. 5'}, {pc}/cell")
    ax[0].set_xscale("log")
    ax[0].set_ylim(-1, 1)
    ax[0].axhline(0.831, color="k", lw=0.5, ls=":")
    ax[0].set_xlabel("alpha")
    ax[0].set_ylabel("eq. 4 decrease (one step)")
    ax[0].legend(fontsize=7)
    for solver in ("descent", "cg"):
        sel = [r for r in iter_rows if r["solver"] == solver]
        ax[1].plot([r["iterations"] for r in sel], [r["decrease"] for r in sel], marker="o", label=solver)
        ax[2].plot([r["run_cpu_s"] for r in sel], [r["in_wall"] + 0.5 for r in sel], marker="o", label=solver)
        for r in sel:
            ax[2].annotate(str(r["iterations"]), (r["run_cpu_s"], r["in_wall"] + 0.5), fontsize=7)
    ax[1].axhline(0.831, color="k", lw=0.5, ls=":")
    ax[1].set_xscale("log", base=2)
    ax[1].set_xlabel("iterations")
    ax[1].set_ylabel("eq. 4 decrease")
    ax[1].legend(fontsize=7)
    ax[2].set_yscale("log")
    ax[2].set_xlabel("run CPU time [s]")
    ax[2].set_ylabel("particles in the wall (+0.5), last frame")
    ax[2].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
