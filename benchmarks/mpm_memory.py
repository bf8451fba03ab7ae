"""Peak host memory of reverse-mode MPM rollouts under each checkpoint policy.

Scene: an elastic (fixed-corotated, polar path) cube of ~10k particles falling onto
the floor of a 32^3 grid in 3D, float32; loss = sum of the final positions and
velocities squared; ``jax.grad`` w.r.t. the initial velocities and the material parameters (``mpm.Params.materials``) through
``mpm.rollout(..., checkpoint=policy)`` of 2,000 substeps.

Each policy runs in its own subprocess (so one policy's buffers never count
towards another's) which records

* XLA's compiled ``memory_analysis()`` of the jitted gradient (temp /
  argument / output bytes: what the buffers need, known before running);
* the peak resident set size (``ru_maxrss``, and ``VmHWM``) after compiling
  and after running the gradient once, including the JAX runtime and the
  compiler (a baseline of a few hundred MB, also recorded);
* the wall time of the gradient.

A policy whose compiled temp size exceeds ``--max-run-gib`` is compiled but not
run (plain reverse mode over 2,000 substeps needs tens of GB).

Usage:  python benchmarks/mpm_memory.py [--quick] [--steps T] [--policies none step 100 sqrt]
                                      [--compile-only] [--out NAME]
Writes benchmarks/results/mpm_memory.json and prints a table.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

GIB = 1024**3
TARGET_GIB = 2.0


def _vm_hwm_bytes() -> int | None:
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return None


def _maxrss_bytes() -> int:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024  # Linux: KiB


def _parse_policy(p: str):
    return int(p) if p.isdigit() else p


def child(policy, n_steps: int, n_particles: int, n_grid: int, max_run_gib: float) -> dict:
    """Runs in the subprocess: compile (and run) one policy, return figures."""
    from benchmarks import _common  # noqa: F401  (softmac_jax.configure_cpu(), before JAX starts)

    import jax
    import jax.numpy as jnp
    import numpy as np

    from softmac_jax import mpm

    base_rss = _maxrss_bytes()
    dx = 1.0 / n_grid
    side_n = round(n_particles ** (1 / 3))  # particles per axis, 2 per cell
    side = side_n * dx / 2
    lo = np.array([0.5 - side / 2, 0.25, 0.5 - side / 2])
    x, vol = mpm.sample_box(lo, lo + side, dx, 2)
    model = mpm.make_model(dim=3, n_grid=n_grid, dt=2e-4, particle_x=x, particle_vol=vol,
                           materials=[dict(kind="elastic", E=1e4, nu=0.3, rho=1e3)], dtype=np.float32)
    v0 = jnp.zeros(x.shape, jnp.float32).at[:, 1].set(-1.0)
    x0 = jnp.asarray(x, jnp.float32)

    def loss(v0, materials):
        mdl = mpm.apply_params(model, mpm.get_params(model).replace(materials=materials))
        s = mpm.rollout(mdl, mpm.init_state(mdl, x0, v0), n_steps=n_steps, checkpoint=policy)[0]
        return jnp.sum(s.x**2) + jnp.sum(s.v**2)

    grad = jax.jit(jax.grad(loss, argnums=(0, 1)))
    t0 = time.perf_counter()
    compiled = grad.lower(v0, model.materials).compile()
    compile_s = time.perf_counter() - t0
    ma = compiled.memory_analysis()
    mem = {}
    if ma is not None:
        for k in ("temp_size_in_bytes", "argument_size_in_bytes", "output_size_in_bytes",
                  "alias_size_in_bytes", "generated_code_size_in_bytes"):
            mem[k] = int(getattr(ma, k, 0) or 0)
    out = dict(policy=str(policy), n_steps=n_steps, n_particles=int(x.shape[0]), n_grid=n_grid,
               particle_shards=model.particle_shards, child_n_devices=len(jax.devices()),
               compile_s=compile_s, baseline_rss_gib=base_rss / GIB, rss_after_compile_gib=_maxrss_bytes() / GIB,
               xla_temp_gib=mem.get("temp_size_in_bytes", 0) / GIB, xla=mem)
    if max_run_gib < 0:
        out.update(ran=False, note="compile only")
        return out
    if mem.get("temp_size_in_bytes", 0) / GIB > max_run_gib:
        out.update(ran=False, note=f"not run: XLA temp buffers exceed --max-run-gib={max_run_gib}")
        return out
    t0 = time.perf_counter()
    g = compiled(v0, model.materials)
    jax.block_until_ready(g)
    run_s = time.perf_counter() - t0
    finite = bool(all(np.all(np.isfinite(np.asarray(a))) for a in jax.tree.leaves(g)))
    hwm = _vm_hwm_bytes()
    out.update(ran=True, run_s=run_s, peak_rss_gib=_maxrss_bytes() / GIB,
               vm_hwm_gib=(hwm / GIB if hwm else None), grad_finite=finite)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="200 substeps, 2k particles (smoke run)")
    ap.add_argument("--steps", type=int, default=None)
    ap.add_argument("--particles", type=int, default=None)
    ap.add_argument("--grid", type=int, default=32)
    ap.add_argument("--policies", nargs="+", default=["none", "step", "100", "sqrt"])
    ap.add_argument("--max-run-gib", type=float, default=8.0,
                    help="compile but do not run a policy whose XLA temp buffers exceed this")
    ap.add_argument("--compile-only", action="store_true",
                    help="only compile: XLA memory_analysis and the compile-time RSS, no run")
    ap.add_argument("--out", default=None, help="JSON name under benchmarks/results (default mpm_memory[_quick])")
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    steps = args.steps or (200 if args.quick else 2000)
    particles = args.particles or (2000 if args.quick else 10000)

    if args.child is not None:
        max_run = -1.0 if args.compile_only else args.max_run_gib
        res = child(_parse_policy(args.child), steps, particles, args.grid, max_run)
        print("RESULT " + json.dumps(res))
        return

    from benchmarks._common import environment, print_table, write_json

    rows = []
    for policy in args.policies:
        cmd = [sys.executable, __file__, "--child", policy, "--steps", str(steps), "--particles", str(particles),
               "--grid", str(args.grid), "--max-run-gib", str(args.max_run_gib)]
        if args.compile_only:
            cmd.append("--compile-only")
        t0 = time.perf_counter()
        proc = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, env=dict(os.environ))
        lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
        if proc.returncode != 0 or not lines:
            tail = (proc.stderr or proc.stdout).strip().splitlines()[-3:]
            row = dict(policy=policy, n_steps=steps, ran=False, note=f"subprocess failed (rc={proc.returncode}): {' | '.join(tail)}")
        else:
            row = json.loads(lines[-1][len("RESULT "):])
        row["subprocess_s"] = time.perf_counter() - t0
        row["loadavg_1m"] = os.getloadavg()[0]
        rows.append(row)
        print(f"{policy}: {row.get('peak_rss_gib', row.get('note'))}", flush=True)

    ran = [r for r in rows if r.get("ran")]
    best = min(ran, key=lambda r: r["peak_rss_gib"]) if ran else None
    payload = dict(
        scene=dict(dim=3, material="elastic (fixed corotated)", dtype="float32", n_grid=args.grid,
                   n_particles=rows[0].get("n_particles", particles), n_steps=steps),
        target_gib=TARGET_GIB,
        best_policy=best["policy"] if best else None,
        best_peak_rss_gib=best["peak_rss_gib"] if best else None,
        meets_target=bool(best and best["peak_rss_gib"] <= TARGET_GIB),
        rows=rows,
    )
    write_json(args.out or ("mpm_memory_quick" if args.quick else "mpm_memory"), payload)
    print(f"environment: {environment()}")
    print_table(rows, ["policy", "n_steps", "n_particles", "particle_shards", "xla_temp_gib", "baseline_rss_gib", "rss_after_compile_gib",
                       "peak_rss_gib", "compile_s", "run_s", "grad_finite", "loadavg_1m"])
    if best:
        print(f"best: {best['policy']} peak RSS {best['peak_rss_gib']:.3f} GiB (target <= {TARGET_GIB} GiB)")


if __name__ == "__main__":
    main()
