"""Gradient accuracy against horizon: float32 vs float64, per material, MPM alone.

Scene: a 2D block (0.25 x 0.25 m, 2 x 2 particles per cell on a 64^2 grid, dx = 1/64 m, dt = 2e-4 s)
released 5 cm above the slip floor under gravity (the block drops, lands and, for the liquid,
splashes).  Loss at horizon T: ``L = sum_p w_p . x_p(T)`` with a fixed random unit weight field w
(a generic linear read-out of the final positions); gradient w.r.t. the initial velocities v0
(n, 2).  For each material and T the same loss and gradient are computed in float32 and float64
(one process with x64 on; the float32 model is built with ``dtype=float32``) and compared:
cosine similarity and relative error ``|g32 - g64| / |g64|``, and the float64 gradient norm
(explosion or vanishing with T).

One compilation per (material, dtype): the rollout always runs ``T_max`` substeps and the loss
reads the observed positions at a traced index T - 1, so every horizon reuses it (the backward
pass through the substeps after T carries zero cotangent).  Gradient checkpointing "sqrt" bounds
the memory; the checkpoint policy does not change the gradient beyond round-off, so it is not a
dimension of this benchmark (peak memory against horizon per policy: ``mpm_memory.py``).

No timing: the figures do not depend on the machine's load.

    python benchmarks/grad_horizon.py [--quick]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from benchmarks._common import print_table, write_json  # noqa: E402
from softmac_jax import mpm  # noqa: E402

N_GRID = 64
DX = 1.0 / N_GRID
DT = 2e-4
HORIZONS = (10, 100, 500, 1000, 2000, 3000, 4000)
MATERIALS = {
    "elastic": dict(kind="elastic", E=1e4, nu=0.3, rho=1e3),
    "neo_hookean": dict(kind="neo_hookean", E=1e4, nu=0.3, rho=1e3),
    "plastic": dict(kind="plastic", E=1e4, nu=0.3, rho=1e3, yield_stress=200.0),
    "liquid": dict(kind="liquid", E=1e4, nu=0.3, rho=1e3, viscosity=0.0),
    "sand": dict(kind="sand", E=1e5, nu=0.3, rho=1e3, friction_angle=30.0),
}


def block():
    w = 0.25
    step = DX / 2
    lo = np.array([0.5 - w / 2, 3 * DX + 0.05])
    xs = np.arange(lo[0] + step / 2, lo[0] + w, step)
    ys = np.arange(lo[1] + step / 2, lo[1] + w, step)
    return np.stack(np.meshgrid(xs, ys, indexing="ij"), -1).reshape(-1, 2), step * step


def grad_fn(material: dict, dtype, t_max: int):
    x, vol = block()
    model = mpm.make_model(dim=2, n_grid=N_GRID, dt=DT, materials=[material], particle_x=x, particle_vol=vol,
                           walls="slip", dtype=dtype)
    w = np.random.default_rng(0).normal(size=x.shape)
    w = jnp.asarray(w / np.linalg.norm(w), dtype)
    x0 = jnp.asarray(x, dtype)

    def loss(v0, t_index):
        s0 = mpm.init_state(model, x0, v0)
        _, xs = mpm.rollout(model, s0, n_steps=t_max, checkpoint="sqrt", observe=lambda s: s.x)
        return jnp.sum(w * xs[t_index])

    g = jax.jit(jax.value_and_grad(loss))
    return g, jnp.zeros(x.shape, dtype)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="horizons 10, 100, 500; elastic and liquid")
    ap.add_argument("--out", default=None, help="result name (default grad_horizon[_quick])")
    args = ap.parse_args(argv)
    horizons = (10, 100, 500) if args.quick else HORIZONS
    names = ("elastic", "liquid") if args.quick else tuple(MATERIALS)
    t_max = max(horizons)
    rows = []
    for name in names:
        f64, v64 = grad_fn(MATERIALS[name], jnp.float64, t_max)
        f32, v32 = grad_fn(MATERIALS[name], jnp.float32, t_max)
        for T in horizons:
            l64, g64 = f64(v64, T - 1)
            l32, g32 = f32(v32, T - 1)
            a, b = np.asarray(g64, np.float64).ravel(), np.asarray(g32, np.float64).ravel()
            finite = bool(np.all(np.isfinite(b)))
            n64 = float(np.linalg.norm(a))
            cos = float(a @ b / (n64 * np.linalg.norm(b))) if finite and n64 > 0 else float("nan")
            rel = float(np.linalg.norm(b - a) / n64) if finite and n64 > 0 else float("inf")
            rows.append(dict(material=name, T=T, time_s=T * DT, loss64=float(l64), loss32=float(l32),
                             grad_norm64=n64, grad_norm32=float(np.linalg.norm(b)), cosine=cos, rel_error=rel,
                             finite32=finite))
            print(f"{name:12s} T={T:5d} cos={cos:.6f} rel={rel:.3g} |g64|={n64:.4g}", flush=True)
    print_table(rows, ["material", "T", "cosine", "rel_error", "grad_norm64", "finite32"])
    usable = {}
    for name in names:
        ok = [r["T"] for r in rows if r["material"] == name and r["cosine"] >= 0.99]
        bad = [r["T"] for r in rows if r["material"] == name and not r["cosine"] >= 0.99]
        usable[name] = dict(last_T_cosine_ge_0p99=max(ok) if ok else None,
                            first_T_cosine_lt_0p99=min(bad) if bad else None)
    summary = {f"{k}.last_usable_T": v["last_T_cosine_ge_0p99"] for k, v in usable.items()}
    write_json(args.out or ("grad_horizon_quick" if args.quick else "grad_horizon"),
               dict(quick=args.quick, scene=dict(n_grid=N_GRID, dx=DX, dt=DT, n_particles=int(block()[0].shape[0]),
                                                 loss="sum w . x(T), w fixed random unit", wrt="v0 (n, 2)",
                                                 checkpoint="sqrt"),
                    materials=MATERIALS, rows=rows, usable=usable, summary=summary))


if __name__ == "__main__":
    main()
