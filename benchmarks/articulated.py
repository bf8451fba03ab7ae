"""Articulated rigid-body engine speed (issue 4 "Figures to reach").

For each model (Panda first; the task models glass, gripper, door too unless
``--quick``), in float32 on this CPU:

* forward: µs per step of a jitted rollout (``art.rollout``, no
  observations), best of ``repeat`` runs, and its compile time;
* gradient: ms per ``jax.grad`` of a loss on a 100-step rollout w.r.t. the
  actions, the external loads ``f_ext`` and the initial state, and its
  compile time;
* MuJoCo C on the same MJCF in the same run: µs per ``mj_step`` in a Python
  loop and through ``mujoco.rollout`` (the C rollout, no Python per step);
* MJX only if ``mujoco.mjx`` is importable (it is not installed here; we do
  not install it).

Targets (Panda, float32): ≤ 40 µs/step, ≤ 50 ms per 100-step gradient,
≤ 30 s compile of that gradient.  Each is reported as wall time and as this
process's CPU time: on the shared, overloaded 2-core machine the CPU time is
the better estimate of a quiet machine's wall time (the MuJoCo columns, taken
in the same run, show how loaded the machine was).

Run from the repo root: ``python benchmarks/articulated.py [--quick | --smoke]``.
Writes ``benchmarks/results/articulated.json`` and prints a table
(``--smoke``: a few steps of the Panda to check the script runs; prints only).
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from benchmarks._common import print_table, timeit, write_json  # noqa: E402  (timeit: MuJoCo rows)
from softmac_jax import articulated as art  # noqa: E402
from softmac_jax import mjcf  # noqa: E402

TARGETS = dict(us_per_step=40.0, grad_ms=50.0, grad_compile_s=30.0)


def _controls(model, steps):
    """Smooth, in-range controls: position targets around qpos0 (Panda),
    small forces otherwise."""
    t = np.arange(steps)[:, None] * 0.01
    if model.n_u == 0:
        return np.zeros((steps, 0), np.float32)
    base = np.asarray(model.params.qpos0)[np.array(model.actuator_dof)] if model.n_u == model.n_q else 0.0
    return (base + 0.05 * np.sin(t + np.arange(model.n_u))).astype(np.float32)


def _timeit_cpu(fn, repeat):
    """(best wall s, best process-CPU s) of ``fn()``; on a loaded machine the
    CPU time is the better estimate of the quiet-machine wall time."""
    fn()
    wall, cpu = float("inf"), float("inf")
    for _ in range(repeat):
        w0, c0 = time.perf_counter(), time.process_time()
        fn()
        wall, cpu = min(wall, time.perf_counter() - w0), min(cpu, time.process_time() - c0)
    return wall, cpu


def _loss(model, actions, f_ext, q0, qd0):
    state = art.ArticulatedState(q=q0, qd=qd0)
    _, traj = art.rollout(model, state, actions, f_ext, observe=lambda s: s)
    return jnp.mean(traj.q**2) + 0.1 * jnp.mean(traj.qd**2)


def bench_jax(name, roll_steps, grad_steps, repeat):
    model = mjcf.load_model(name, dtype=jnp.float32)
    state = art.init_state(model)
    actions = _controls(model, roll_steps)
    f_ext = np.zeros((roll_steps, model.n_body, 6), np.float32)
    roll = jax.jit(lambda m, s, u, w: art.rollout(m, s, u, w)[0])
    t0 = time.perf_counter()
    roll_c = roll.lower(model, state, actions, f_ext).compile()
    fwd_compile = time.perf_counter() - t0
    fwd, fwd_cpu = _timeit_cpu(lambda: roll_c(model, state, actions, f_ext).q.block_until_ready(), repeat)
    out = roll_c(model, state, actions, f_ext)
    assert bool(jnp.all(jnp.isfinite(out.q))), f"{name}: non-finite rollout"

    grad = jax.jit(jax.grad(_loss, argnums=(1, 2, 3, 4)))
    g_args = (model, actions[:grad_steps], f_ext[:grad_steps], state.q, state.qd)
    t0, c0 = time.perf_counter(), time.process_time()
    grad_c = grad.lower(*g_args).compile()
    grad_compile, grad_compile_cpu = time.perf_counter() - t0, time.process_time() - c0
    grad_t, grad_cpu = _timeit_cpu(lambda: jax.block_until_ready(grad_c(*g_args)), repeat)
    finite = all(bool(jnp.all(jnp.isfinite(g))) for g in grad_c(*g_args))
    return dict(
        model=name,
        n_body=model.n_body,
        n_v=model.n_v,
        us_per_step=fwd / roll_steps * 1e6,
        cpu_us_per_step=fwd_cpu / roll_steps * 1e6,
        fwd_compile_s=fwd_compile,
        grad_steps=grad_steps,
        grad_ms=grad_t * 1e3,
        cpu_grad_ms=grad_cpu * 1e3,
        grad_compile_s=grad_compile,
        cpu_grad_compile_s=grad_compile_cpu,
        grad_finite=finite,
    )


def bench_mujoco(name, steps, repeat):
    import mujoco
    from mujoco import rollout as mj_rollout

    m = mjcf.compile_mjmodel(mjcf.model_path(name))
    d = mujoco.MjData(m)
    model = mjcf.from_mjmodel(m)
    ctrl = _controls(model, steps).astype(np.float64)

    def loop():
        mujoco.mj_resetData(m, d)
        for t in range(steps):
            d.ctrl[:] = ctrl[t]
            mujoco.mj_step(m, d)

    loop_t = timeit(loop, repeat=repeat)
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    mujoco.mj_resetData(m, d)
    state0 = np.zeros(mujoco.mj_stateSize(m, spec))
    mujoco.mj_getState(m, d, state0, spec)
    ctrl_b = ctrl[None] if m.nu else None
    roll_t = timeit(lambda: mj_rollout.rollout(m, d, state0[None], ctrl_b, nstep=steps), repeat=repeat)
    return dict(mj_step_loop_us=loop_t / steps * 1e6, mj_rollout_us=roll_t / steps * 1e6)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="Panda only, fewer repeats")
    ap.add_argument("--smoke", action="store_true", help="Panda, a few steps, one repeat; writes nothing")
    args = ap.parse_args()
    names = ["panda"] if args.quick or args.smoke else ["panda", "glass", "gripper", "door"]
    roll_steps, grad_steps, repeat = (200, 100, 3) if args.quick else (2000, 100, 7)
    if args.smoke:
        roll_steps, grad_steps, repeat = 10, 5, 1
    have_mjx = importlib.util.find_spec("mujoco.mjx") is not None
    rows = []
    for name in names:
        row = bench_jax(name, roll_steps, grad_steps, repeat)
        row.update(bench_mujoco(name, roll_steps, repeat))
        row["loadavg"] = os.getloadavg()[0]
        rows.append(row)
        print(f"{name}: done (load {row['loadavg']:.1f})", flush=True)
    panda = rows[0]
    cpu_key = dict(us_per_step="cpu_us_per_step", grad_ms="cpu_grad_ms", grad_compile_s="cpu_grad_compile_s")
    figures = {
        k: dict(
            measured_wall=panda[k],
            measured_process_cpu=panda[cpu_key[k]],
            target=v,
            reached_wall=bool(panda[k] <= v),
            reached_cpu=bool(panda[cpu_key[k]] <= v),
        )
        for k, v in TARGETS.items()
    }
    payload = dict(
        dtype="float32",
        roll_steps=roll_steps,
        grad_steps=grad_steps,
        rows=rows,
        panda_figures=figures,
        mjx="not installed (not timed)" if not have_mjx else "installed but not timed by this script",
        note="Timings on a shared 2-core machine; see loadavg per row.",
    )
    if not args.smoke:
        write_json("articulated", payload)
    cols = ["model", "n_v", "us_per_step", "cpu_us_per_step", "fwd_compile_s", "grad_ms", "cpu_grad_ms",
            "grad_compile_s", "cpu_grad_compile_s", "mj_step_loop_us", "mj_rollout_us", "loadavg"]
    print_table(rows, cols)
    for k, f in figures.items():
        print(
            f"panda {k}: wall {f['measured_wall']:.4g} ({'reached' if f['reached_wall'] else 'MISSED'}), "
            f"process CPU {f['measured_process_cpu']:.4g} ({'reached' if f['reached_cpu'] else 'MISSED'}); "
            f"target <= {f['target']}"
        )


if __name__ == "__main__":
    main()
