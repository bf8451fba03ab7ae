"""Penetration-tracing benchmark (issue 13): particles against the tortilla, float32.

The tortilla of the taco task (``mesh.hex_disc(8, 0.125)`` scaled x1.5 at y = 2: 217
vertices, 384 faces), search radius 0.05 m (the task's d_hat 0.025 plus margin).  For
each total particle count, ``--near`` of them lie in the contact band (within 0.8 r of
the disc) and the rest above it, out of the band.  Timed, each as one jitted call:

  rebuild     the face grid alone (``_build_bins``, part of after_cloth)
  after_mpm   ``update_after_mpm``: band, binned search, side test, z update
  after_cloth ``update_after_cloth``: grid rebuild + the same on the moved mesh
  query_band  ``query_band``: distance, normal, contact velocity, weights of the band
  spread      ``spread`` of one force per band row back to the vertices
  env_step    one cloth step in one jitted call: ``--substeps`` x (query_band, spread,
              after_mpm) in a lax.scan, then after_cloth
  per_substep env_step / substeps: the tracing and collider work of one MPM substep

The cost must stay flat in the total particle count (only the band particles search).

Run from the repo root:  python benchmarks/tracing.py [--quick] [--out NAME]
Writes benchmarks/results/<NAME>.json (default tracing.json) and prints a table.
"""

from __future__ import annotations

import argparse
import math
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import softmac_jax  # noqa: E402

softmac_jax.configure_cpu()  # before the first JAX computation

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from benchmarks._common import print_table, timeit, write_json  # noqa: E402
from softmac_jax import mesh, tracing  # noqa: E402

RADIUS = 0.05  # search radius [m]
DTYPE = jnp.float32


def tortilla():
    return mesh.hex_disc(8, 0.125).transformed(1.5, (2.5, 2.0, 2.5))


def particles(n_total, n_near, rng):
    """n_near particles in the band of the flat disc, the rest above it (out of band)."""
    rad = 1.5 * np.sqrt(rng.uniform(0, 1, n_total))
    ang = rng.uniform(0, 2 * np.pi, n_total)
    y = np.where(np.arange(n_total) < n_near, 2.0 + rng.uniform(-0.8, 0.8, n_total) * RADIUS,
                 rng.uniform(2.2, 3.0, n_total))
    return np.stack([2.5 + rad * np.sin(ang), y, 2.5 + rad * np.cos(ang)], 1)


def _small(st):
    return st.face, st.z, st.flags


def case(m, n_total, n_near, substeps, repeat, rng, capacity_multiplier):
    band = min(n_total, int(math.ceil(1.25 * n_near)))
    tm = tracing.build(m, n_total, search_radius=RADIUS, band_capacity=band,
                       capacity_multiplier=capacity_multiplier)
    X = jnp.asarray(m.vertices, DTYPE)
    V = jnp.zeros_like(X)
    x = jnp.asarray(particles(n_total, n_near, rng), DTYPE)
    x_new = x + jnp.asarray(rng.normal(size=x.shape) * 1e-4, DTYPE)  # one substep's move
    X_new = X + jnp.asarray(rng.normal(size=X.shape) * 1e-3, DTYPE)  # one cloth step's
    st = jax.jit(tracing.init)(tm, X, x)
    assert tracing.flags(st) == 0, tracing.flags(st)
    n_band = int(np.sum(np.asarray(st.band) < n_total))

    # Components, each one jitted call returning only small outputs (so that XLA
    # drops the copy of the state's grid a standalone call would otherwise return).
    f_bins = jax.jit(lambda tm, X: tracing._build_bins(tm, X)[2])
    f_mpm = jax.jit(lambda tm, st, X, x, xn: _small(tracing.update_after_mpm(tm, st, X, x, xn)))
    f_cloth = jax.jit(lambda tm, st, X, Xn, x: _small(tracing.update_after_cloth(tm, st, X, Xn, x)))
    f_query = jax.jit(lambda tm, st, X, V, x: tracing.query_band(tm, st, X, V, x)[0].distance)
    f_spread = jax.jit(tracing.spread)
    cq, _ = jax.jit(tracing.query_band)(tm, st, X, V, x)
    force = jnp.ones_like(cq.point)

    # One cloth step with its MPM substeps, as a simulation runs it: per substep the
    # collider query and the reaction spread on the band, then the particles' move is
    # traced; then the cloth moves and the grid is rebuilt.
    drift = jnp.asarray(rng.normal(size=(substeps,) + x.shape) * 1e-4, DTYPE)

    @jax.jit
    def env_step(st, X, X_new, x):
        def body(carry, dx):
            st, x, f = carry
            cq, _ = tracing.query_band(tm, st, X, V, x)
            f = f + tracing.spread(tm, cq.face, cq.weights, cq.normal)
            st = tracing.update_after_mpm(tm, st, X, x, x + dx)
            return (st, x + dx, f), None

        (st, x, f), _ = jax.lax.scan(body, (st, x, jnp.zeros_like(X)), drift)
        return tracing.update_after_cloth(tm, st, X, X_new, x), f

    def block(out):
        jax.block_until_ready(out)

    t = dict(
        rebuild=timeit(lambda: block(f_bins(tm, X)), repeat=repeat),
        after_mpm=timeit(lambda: block(f_mpm(tm, st, X, x, x_new)), repeat=repeat),
        after_cloth=timeit(lambda: block(f_cloth(tm, st, X, X_new, x)), repeat=repeat),
        query_band=timeit(lambda: block(f_query(tm, st, X, V, x)), repeat=repeat),
        spread=timeit(lambda: block(f_spread(tm, cq.face, cq.weights, force)), repeat=repeat),
        env_step=timeit(lambda: block(env_step(st, X, X_new, x)), repeat=repeat),
    )
    t = {k: 1e3 * v for k, v in t.items()}  # ms
    t["per_substep"] = t["env_step"] / substeps
    return dict(n_total=n_total, n_near=n_near, n_in_band=n_band, band_capacity=band,
                bin_capacity=tm.bin_capacity, cells=int(np.prod(tm.dims)),
                cell_size=tm.cell_size, n_nbr=tm.n_nbr, **{f"{k}_ms": v for k, v in t.items()})


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="tiny sizes, one repeat (smoke run)")
    ap.add_argument("--near", type=int, nargs="+", default=[1000, 10000],
                    help="particles in the band (each crossed with every --totals >= it)")
    ap.add_argument("--totals", type=int, nargs="+", default=[1000, 10000, 100000])
    ap.add_argument("--substeps", type=int, default=10, help="MPM substeps per cloth step")
    ap.add_argument("--capacity-multiplier", type=float, default=2.0)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--out", default="tracing", help="results file name (benchmarks/results/NAME.json)")
    args = ap.parse_args()
    if args.quick:
        args.near, args.totals, args.repeat = [50], [100, 400], 1
    m = tortilla()
    rng = np.random.default_rng(0)
    rows = []
    for near in args.near:
        for total in args.totals:
            if total >= near:
                rows.append(case(m, total, near, args.substeps, args.repeat, rng,
                                 args.capacity_multiplier))
                print_table(rows[-1:])
    print()
    print_table(rows, ["n_total", "n_near", "n_in_band", "bin_capacity", "rebuild_ms", "after_mpm_ms",
                       "after_cloth_ms", "query_band_ms", "spread_ms", "env_step_ms", "per_substep_ms"])
    write_json(args.out, dict(
        mesh=dict(name="tortilla", n_vertices=m.n_vertices, n_faces=m.n_faces),
        search_radius=RADIUS, dtype=str(np.dtype(DTYPE)), substeps=args.substeps,
        capacity_multiplier=args.capacity_multiplier, quick=args.quick, rows=rows))


if __name__ == "__main__":
    main()
