"""Cloth benchmark (issue 5): towel (144 V) and tortilla (217 V), float32, this CPU.

Measures
  * one step in a scanned 200-step rollout (target <= 1 ms), with the default solver
    (Gauss-Newton bending term in the forward Newton Hessian) and with the exact one,
  * the gradient of a loss on the final state through 200 steps, for both adjoints
    ("implicit" custom_vjp and "unrolled"; target <= 2 s),
  * time against accuracy of the implicit solve: for fixed Newton / CG budgets (tol = 0
    so every iteration runs) and for the default, tolerance-driven solver (with the
    Gauss-Newton and with the exact bending Hessian), the per-step time, the residual
    |∇g|/m [m/s²] and the position error [m] of one step against a float64, tightly
    converged solve from the same states ("equilibrium error" of the backward-Euler
    system).

Run from the repo root:  python benchmarks/cloth.py [--quick]
Writes benchmarks/results/cloth.json and cloth.png.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)  # for the float64 references only

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from benchmarks._common import RESULTS, print_table, timeit, write_json  # noqa: E402
from softmac_jax import cloth, mesh  # noqa: E402

TACO_ATTACH = (181, 205, 169, 193, 0, 1, 4, 7, 13, 19, 28, 37, 49, 76, 109, 148, 193)
TIGHT = cloth.SolverConfig(n_newton=12, n_cg=300, tol=1e-9, cg_rtol=1e-8)


def scene(name, dtype, solver):
    """(model, actions (T, n_attach, 3), f_ext (T, n, 3)) of the task-like scenes."""
    T = 200
    if name == "towel":  # hanging by its two top corners, pushed at its centre
        mdl = cloth.make_model(mesh.grid(12, 12, (0.5, 0.5), "xy"), k_stretch=1000.0,
                               k_bend=0.03, density=0.2, fixed=(0, 11), solver=solver,
                               dtype=dtype)
        acts = jnp.zeros((T, 0, 3), dtype)
        f = np.zeros((T, 144, 3))
        f[:100, [65, 66, 77, 78], 2] = -0.02  # a push along -z [N], as the gripper's
        return mdl, acts, jnp.asarray(f, dtype)
    mdl = cloth.make_model(mesh.hex_disc(8, 0.125).transformed(1.5, (2.5, 2.0, 2.5)),
                           k_stretch=5000.0, k_bend=1.5, density=1.0, gravity=(0, 0, 0),
                           attach=TACO_ATTACH, solver=solver, dtype=dtype)
    a0 = np.asarray(mdl.rest_x, np.float64)[list(TACO_ATTACH)]
    t = np.linspace(0, 1, T + 1)[1:]
    r = 0.3 * 5 / (np.pi / 2 + 3)
    acts = np.repeat(a0[None], T, 0)
    acts[:, 0, 0] -= (2 + np.pi / 2) * r * t
    acts[:, 1, 0] += (2 + np.pi / 2) * r * t
    acts[:, :2, 1] += 4 * r * t[:, None]
    return mdl, jnp.asarray(acts, dtype), jnp.zeros((T, 217, 3), dtype)


def rollout_info(mdl, s0, acts, f):
    """(final, (T, n, 3) positions, SolveInfo per step): a scan of step_with_info."""
    def body(s, inp):
        s, info = cloth.step_with_info(mdl, s, *inp)
        return s, (s.x, info)

    final, (xs, info) = jax.lax.scan(body, s0, (acts, f))
    return final, xs, info


def bench_rollout(name, solver, repeat):
    mdl, acts, f = scene(name, jnp.float32, solver)
    s0 = cloth.init_state(mdl)
    roll = jax.jit(lambda s, a, f: cloth.rollout(mdl, s, a, f))
    t0 = time.perf_counter()
    jax.block_until_ready(roll(s0, acts, f))
    compile_s = time.perf_counter() - t0
    sec = timeit(lambda: jax.block_until_ready(roll(s0, acts, f)), repeat=repeat)
    _, _, info = jax.jit(lambda s, a, f: rollout_info(mdl, s, a, f))(s0, acts, f)
    return dict(step_ms=1e3 * sec / acts.shape[0], compile_s=compile_s,
                newton_mean=float(info.n_newton.mean()), cg_mean=float(info.n_cg.mean()),
                residual_max=float(info.residual.max()),
                converged=bool(info.converged.all()))


def bench_grad(name, adjoint, repeat):
    solver = dataclasses.replace(cloth.SolverConfig(), adjoint=adjoint)
    mdl, acts, f = scene(name, jnp.float32, solver)
    s0 = cloth.init_state(mdl)
    w = jnp.asarray(np.random.default_rng(0).standard_normal((mdl.n_vertices, 3)), jnp.float32)

    def loss(acts, f):
        fin = cloth.rollout(mdl, s0, acts, f, checkpoint="step")[0]
        return jnp.sum(w * fin.x)

    g = jax.jit(jax.grad(loss, argnums=(0, 1)))
    t0 = time.perf_counter()
    jax.block_until_ready(g(acts, f))
    compile_s = time.perf_counter() - t0
    sec = timeit(lambda: jax.block_until_ready(g(acts, f)), repeat=repeat)
    ga, gf = g(acts, f)
    finite = bool(jnp.isfinite(ga).all() & jnp.isfinite(gf).all())
    return dict(grad_200_s=sec, compile_s=compile_s, finite=finite)


def bench_accuracy(name, budgets, n_samples, repeat):
    """One-step error of fixed (n_newton, n_cg) budgets vs a float64 tight solve."""
    ref_mdl, acts, f = scene(name, jnp.float64, TIGHT)
    _, xs, _ = jax.jit(lambda s: rollout_info(ref_mdl, s, acts, f))(cloth.init_state(ref_mdl))
    vs = jnp.concatenate([jnp.zeros_like(xs[:1]), jnp.diff(xs, axis=0)]) / ref_mdl.dt
    idx = np.linspace(10, acts.shape[0] - 2, n_samples).astype(int)
    states = [cloth.init_state(ref_mdl, x=xs[i], v=vs[i]) for i in idx]
    one = jax.jit(lambda s, a, fe: cloth.step(ref_mdl, s, a, fe).x)
    refs = [one(s, acts[i + 1], f[i + 1]) for s, i in zip(states, idx)]
    rows = []
    configs = [(f"{n_newton}x{n_cg}", cloth.SolverConfig(n_newton=n_newton, n_cg=n_cg,
                                                         tol=0.0, cg_rtol=0.0))
               for n_newton, n_cg in budgets]
    configs += [("default", cloth.SolverConfig()),
                ("default, exact bending", cloth.SolverConfig(gauss_newton_bending=False))]
    for label, solver in configs:
        mdl, acts32, f32 = scene(name, jnp.float32, solver)
        step = jax.jit(lambda s, a, fe: cloth.step_with_info(mdl, s, a, fe))
        errs, res = [], []
        for s, i, xr in zip(states, idx, refs):
            s32 = cloth.init_state(mdl, x=s.x.astype(jnp.float32), v=s.v.astype(jnp.float32))
            out, info = step(s32, acts32[i + 1], f32[i + 1])
            errs.append(float(jnp.abs(out.x.astype(jnp.float64) - xr).max()))
            res.append(float(info.residual))
        roll = jax.jit(lambda s: cloth.rollout(mdl, s, acts32, f32))
        s0 = cloth.init_state(mdl)
        sec = timeit(lambda: jax.block_until_ready(roll(s0)), repeat=repeat)
        rows.append(dict(mesh=name, solver=label, step_ms=1e3 * sec / acts.shape[0],
                         residual=float(np.mean(res)), x_err_max=float(np.max(errs))))
    return rows


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="fewer budgets and repeats")
    args = ap.parse_args()
    repeat = 1 if args.quick else 3
    budgets = ([(1, 10), (2, 20)] if args.quick else
               [(1, 5), (1, 10), (1, 20), (1, 40), (2, 10), (2, 20), (3, 20), (4, 40)])
    load0 = os.getloadavg()[0]
    rows, acc = [], []
    for name in ("towel", "tortilla"):
        r = dict(mesh=name, **bench_rollout(name, cloth.SolverConfig(), repeat))
        print(r, flush=True)
        # the forward Newton Hessian's bending term: Gauss-Newton (default) vs exact
        ex = bench_rollout(name, cloth.SolverConfig(gauss_newton_bending=False), repeat)
        print(name, "exact bending Hessian", ex, flush=True)
        r.update(step_ms_exact_bending=ex["step_ms"], newton_mean_exact_bending=ex["newton_mean"],
                 cg_mean_exact_bending=ex["cg_mean"])
        for adjoint in ("implicit", "unrolled"):
            g = bench_grad(name, adjoint, repeat)
            print(name, adjoint, g, flush=True)
            r[f"grad_{adjoint}_s"] = g["grad_200_s"]
            r[f"grad_{adjoint}_finite"] = g["finite"]
            r[f"grad_{adjoint}_compile_s"] = g["compile_s"]
        rows.append(r)
        acc += bench_accuracy(name, budgets, 3 if args.quick else 8, repeat)
        print(acc[-len(budgets):], flush=True)
    print("\nstep and gradient (float32, default SolverConfig)")
    print_table(rows, ["mesh", "step_ms", "newton_mean", "cg_mean", "residual_max",
                       "converged", "grad_implicit_s", "grad_unrolled_s", "compile_s",
                       "step_ms_exact_bending", "newton_mean_exact_bending"])
    print("\ntime vs accuracy of the implicit solve (tol = 0: fixed budgets)")
    print_table(acc)
    load1 = os.getloadavg()[0]
    print(f"\nload average: {load0:.2f} at start, {load1:.2f} at end")
    write_json("cloth", dict(default_solver=dataclasses.asdict(cloth.SolverConfig()),
                             rows=rows, accuracy=acc, loadavg_start=load0,
                             loadavg_end=load1, quick=args.quick))
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(6, 4))
        for name, mk in (("towel", "o"), ("tortilla", "s")):
            pts = [a for a in acc if a["mesh"] == name and "x" in a["solver"]]
            ax.loglog([p["step_ms"] for p in pts], [max(p["x_err_max"], 1e-12) for p in pts],
                      mk + "-", label=name)
            for p in pts:
                ax.annotate(p["solver"], (p["step_ms"], p["x_err_max"]), fontsize=7)
            dflt = [a for a in acc if a["mesh"] == name and a["solver"] == "default"]
            ax.loglog([p["step_ms"] for p in dflt], [p["x_err_max"] for p in dflt], mk,
                      mfc="none", ms=10, label=f"{name}, default (tol-driven)")
        ax.set_xlabel("time per step [ms] (float32, scanned rollout)")
        ax.set_ylabel("one-step position error vs float64 solve [m]")
        ax.legend()
        ax.grid(True, which="both", alpha=0.3)
        fig.tight_layout()
        fig.savefig(RESULTS / "cloth.png", dpi=120)
        print(f"wrote {RESULTS / 'cloth.png'}")
    except Exception as exc:  # plotting is optional
        print("plot skipped:", exc)


if __name__ == "__main__":
    main()
