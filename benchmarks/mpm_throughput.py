"""MLS-MPM throughput: forward particle-substeps/s and forward+backward time, with peers.

Scenes (the cube drop of ``benchmarks/peers/_scene.py``): an elastic cube (fixed corotated,
E = 5e3 Pa, nu = 0.2, rho = 1000 kg/m^3) on a regular lattice of 2 particles per cell per axis,
falling under gravity in [0, 1]^d with slip walls 3 nodes thick, dt = 1e-4 s:

* ``3d_64``: 64^3 grid, 40^3 = 64,000 particles (the issue's headline figure);
* ``3d_32``: 32^3 grid, 20^3 = 8,000 particles;
* ``2d_128``: 128^2 grid, 122^2 = 14,884 particles.

Models take ``mpm.make_model``'s default ``particle_shards`` (the particles split
over the CPU devices that ``softmac_jax.configure_cpu()``, called by ``_common``,
asks for, for scenes of >= 2,048 particles per device); the ``window/unsharded`` and ``scatter/unsharded`` rows
run the same model on one device (the latter is the plain formulation as one
would write it).  For every P2G formulation (``Model.p2g_mode``: window,
scatter, segment_sum, fused, gather) it
times the forward pass (a jitted ``mpm.rollout`` of ``FWD_STEPS`` substeps, best of a few runs)
and, for the default formulation and the plain 27-scatter one, forward + backward of
``BWD_STEPS`` substeps (``jax.grad`` of the mean final y w.r.t. the initial velocities through
``rollout(checkpoint="step")``), in float32 and float64.  Particle order (float32, window):
the lattice order (already cell-coherent), a random order, and that random order after
``mpm.sort_by_cell`` (rows ``window/shuffled`` and ``window/sorted``).  The Taichi (and Warp, if installed)
peers of ``benchmarks/peers/`` run the same 3D scenes in the same invocation; the ratios and a
physics cross-check (centre of mass after 100 and 1000 substeps, mean/min det F after 1000,
sum of dloss/dv0_y) are printed.  Every run records the load average (other processes share
this machine's cores: compare rows taken together, not across invocations).

Run from the repository root: ``python benchmarks/mpm_throughput.py [--quick] [--no-peers] [--scenes ..] [--out NAME]``.
Writes ``benchmarks/results/mpm_throughput[_quick].json`` (or NAME.json) and ``.png``.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from benchmarks._common import RESULTS, environment, print_table, write_json  # noqa: E402
from softmac_jax import mpm  # noqa: E402

SCENES = {"3d_64": (3, 64, 40), "3d_32": (3, 32, 20), "2d_128": (2, 128, 122)}
CUBE_LOWER_Y = 0.4  # m
# "gather" reads n_nodes x 3^d x capacity particle slots per substep: only run it on small grids.
GATHER_MAX_NODES = 40_000


def build(dim: int, n_grid: int, n_side: int, dtype, mode: str = "window"):
    """(model, state) of the cube drop: lattice lo + (i + 0.5) dx/2, n_side per axis."""
    dx = 1.0 / n_grid
    side = n_side * dx / 2
    lo = np.full(dim, 0.5 - side / 2)
    lo[1] = CUBE_LOWER_Y
    x, vol = mpm.sample_box(lo, lo + side, dx)
    model = mpm.make_model(
        dim=dim, n_grid=n_grid, dt=1e-4, materials=[dict(kind="elastic", E=5e3, nu=0.2, rho=1000.0)],
        particle_x=x, particle_vol=vol, walls="slip", bound=3, dtype=dtype,
    )
    return model.replace(p2g_mode=mode), mpm.init_state(model, x)


def _best(fn, repeat: int) -> float:
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        best = min(best, time.perf_counter() - t0)
    return best


def forward(model, state, steps: int, repeat: int) -> dict:
    roll = jax.jit(lambda m, s: mpm.rollout(m, s, n_steps=steps)[0])
    t0 = time.perf_counter()
    jax.block_until_ready(roll(model, state))
    compile_s = time.perf_counter() - t0
    t = _best(lambda: roll(model, state), repeat)
    n = model.n_particles
    return dict(fwd_s=t, fwd_steps=steps, fwd_particle_substeps_per_s=n * steps / t,
                fwd_compile_s=compile_s, fwd_loadavg=os.getloadavg()[0])


def forward_backward(model, state, steps: int, repeat: int) -> dict:
    def loss(v0):
        final, _ = mpm.rollout(model, state.replace(v=v0), n_steps=steps, checkpoint="step")
        return jnp.mean(final.x[:, 1])

    vg = jax.jit(jax.value_and_grad(loss))
    t0 = time.perf_counter()
    val, g = jax.block_until_ready(vg(state.v))
    compile_s = time.perf_counter() - t0
    t = _best(lambda: vg(state.v), repeat)
    return dict(fwd_bwd_s=t, fwd_bwd_steps=steps, fwd_bwd_compile_s=compile_s, loss=float(val),
                dloss_dv0y=float(np.sum(np.asarray(g, np.float64)[:, 1])), fwd_bwd_finite=bool(np.all(np.isfinite(np.asarray(g)))),
                fwd_bwd_loadavg=os.getloadavg()[0])


def physics(model, state) -> dict:
    """Centre of mass after 100 and 1000 substeps, mean/min det F after 1000 (3D)."""
    r100 = jax.jit(lambda m, s: mpm.rollout(m, s, n_steps=100)[0])
    r900 = jax.jit(lambda m, s: mpm.rollout(m, s, n_steps=900)[0])
    s100 = r100(model, state)
    s1000 = r900(model, s100)
    J = np.linalg.det(np.asarray(s1000.F, np.float64))
    return dict(com_100=np.asarray(s100.x, np.float64).mean(0).tolist(),
                com_1000=np.asarray(s1000.x, np.float64).mean(0).tolist(),
                mean_J_1000=float(J.mean()), min_J_1000=float(J.min()))


def run_peer(name: str, n_grid: int, n_side: int, quick: bool) -> dict | None:
    try:
        if name == "taichi":
            from benchmarks.peers import taichi_cube_drop as peer
        else:
            from benchmarks.peers import warp_cube_drop as peer
    except Exception as e:  # noqa: BLE001 - peers are optional
        print(f"[{name}] not available: {e}")
        return None
    try:
        return peer.run(n_grid, n_side, substeps_fwd=50 if quick else 200, substeps_bwd=10 if quick else 100,
                        serial_p2g=True, dtype="float32", backward=True, substeps_physics=0 if quick else 1000)
    except Exception as e:  # noqa: BLE001
        print(f"[{name}] failed: {e}")
        return dict(engine=name, error=str(e)[-500:])


def plot(rows, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fwd = [r for r in rows if r.get("fwd_particle_substeps_per_s")]
    fig, ax = plt.subplots(figsize=(10, 4.5))
    labels = [f"{r['engine']}\n{r['scene']} {r['dtype']}\n{r.get('p2g_mode', '')}" for r in fwd]
    vals = [r["fwd_particle_substeps_per_s"] / 1e6 for r in fwd]
    colors = ["tab:orange" if r["engine"] != "jax" else ("tab:blue" if r.get("p2g_mode") == "window" else "tab:gray") for r in fwd]
    ax.bar(range(len(fwd)), vals, color=colors)
    ax.set_xticks(range(len(fwd)))
    ax.set_xticklabels(labels, fontsize=6, rotation=90)
    ax.set_ylabel("forward [M particle-substeps/s]")
    ax.set_title("MLS-MPM cube drop, CPU (higher is better)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    print(f"wrote {path}")


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small step counts, 3d_32 and 2d only, no physics run")
    ap.add_argument("--no-peers", action="store_true", help="skip the Taichi/Warp peers")
    ap.add_argument("--scenes", default=None, help="comma-separated subset of " + ",".join(SCENES))
    ap.add_argument("--modes", default=",".join(mpm.P2G_MODES), help="P2G formulations to time")
    ap.add_argument("--out", default=None, help="result name (default mpm_throughput[_quick])")
    args = ap.parse_args(argv)
    quick = args.quick
    jax.config.update("jax_enable_x64", True)  # float64 rows; float32 rows build float32 inputs
    scenes = args.scenes.split(",") if args.scenes else (["3d_32", "2d_128"] if quick else list(SCENES))
    modes = args.modes.split(",")
    fwd_steps, bwd_steps, repeat = (10, 5, 1) if quick else (100, 100, 3)
    env = environment()
    print(f"jax {env['jax']} on {env['device']} ({env['cpu']}, {env['n_cpu']} cores), load {os.getloadavg()}")
    rows = []
    for scene in scenes:
        dim, n_grid, n_side = SCENES[scene]
        for dtype in (jnp.float32, jnp.float64):
            dname = jnp.dtype(dtype).name
            for mode in modes:
                model, state = build(dim, n_grid, n_side, dtype, mode)
                if mode == "gather" and model.n_nodes > GATHER_MAX_NODES:
                    rows.append(dict(engine="jax", scene=scene, dtype=dname, p2g_mode=mode, n_particles=model.n_particles,
                                     note=f"skipped: {model.n_nodes} nodes > {GATHER_MAX_NODES}"))
                    continue
                if dname == "float64" and mode not in ("window", "scatter"):
                    continue
                row = dict(engine="jax", scene=scene, dtype=dname, p2g_mode=mode, n_particles=model.n_particles,
                           particle_shards=model.particle_shards)
                row.update(forward(model, state, fwd_steps, repeat))
                if mode in ("window", "scatter"):
                    row.update(forward_backward(model, state, bwd_steps, 1 if quick else 2))
                if mode == "window" and dname == "float32" and dim == 3 and not quick:
                    row.update(physics(model, state))
                print({k: (round(v, 4) if isinstance(v, float) else v) for k, v in row.items() if not isinstance(v, list)})
                rows.append(row)
                if mode in ("window", "scatter") and model.particle_shards > 1:
                    # The same on one device (mpm.Model.particle_shards = 1).
                    m1 = model.replace(particle_shards=1)
                    row = dict(engine="jax", scene=scene, dtype=dname, p2g_mode=f"{mode}/unsharded",
                               n_particles=model.n_particles, particle_shards=1)
                    row.update(forward(m1, state, fwd_steps, repeat))
                    row.update(forward_backward(m1, state, bwd_steps, 1 if quick else 2))
                    print({k: (round(v, 4) if isinstance(v, float) else v) for k, v in row.items()})
                    rows.append(row)
            if dname == "float32" and "window" in modes:
                # Particle order: the lattice above is already cell-coherent; a random
                # order (particles mixed by the flow) and the same after mpm.sort_by_cell.
                model, state = build(dim, n_grid, n_side, dtype, "window")
                shuf = np.random.default_rng(0).permutation(model.n_particles)
                model = model.replace(particle_material=model.particle_material[shuf],
                                      particle_vol=model.particle_vol[shuf], particle_group=model.particle_group[shuf])
                state = jax.tree_util.tree_map(lambda a: a[shuf], state)
                for order in ("shuffled", "sorted"):
                    if order == "sorted":
                        t0 = time.perf_counter()
                        model, state, _ = jax.block_until_ready(jax.jit(mpm.sort_by_cell)(model, state))
                        sort_s = time.perf_counter() - t0
                    row = dict(engine="jax", scene=scene, dtype=dname, p2g_mode=f"window/{order}",
                               n_particles=model.n_particles, particle_shards=model.particle_shards)
                    row.update(forward(model, state, fwd_steps, repeat))
                    if order == "sorted":
                        row["sort_s_incl_compile"] = sort_s
                    print({k: (round(v, 4) if isinstance(v, float) else v) for k, v in row.items()})
                    rows.append(row)
    peers = []
    if not args.no_peers:
        for scene in scenes:
            dim, n_grid, n_side = SCENES[scene]
            if dim != 3:
                continue
            for name in ("taichi", "warp"):
                res = run_peer(name, n_grid, n_side, quick)
                if res is None:
                    continue
                res = dict(res, scene=scene, dtype="float32", engine=name)
                if res.get("fwd_bwd_100_s") is not None:
                    res["fwd_bwd_s"] = res["fwd_bwd_100_s"]
                    res["fwd_bwd_steps"] = 10 if quick else 100
                peers.append(res)
                print({k: v for k, v in res.items() if k in ("engine", "scene", "fwd_particle_substeps_per_s", "fwd_bwd_100_s", "error")})

    cols = ["engine", "scene", "dtype", "p2g_mode", "particle_shards", "n_particles", "fwd_particle_substeps_per_s", "fwd_bwd_s",
            "fwd_bwd_steps", "fwd_loadavg", "note"]
    print_table(rows + peers, cols)
    ratios = []
    for p in peers:
        if "error" in p:
            continue
        for r in rows:
            if r["scene"] == p["scene"] and r["dtype"] == "float32" and r.get("fwd_particle_substeps_per_s"):
                ratio = dict(scene=p["scene"], peer=p["engine"], p2g_mode=r["p2g_mode"],
                             fwd_ratio_jax_over_peer=r["fwd_particle_substeps_per_s"] / p["fwd_particle_substeps_per_s"])
                if r.get("fwd_bwd_s") and p.get("fwd_bwd_s") and r["fwd_bwd_steps"] == p["fwd_bwd_steps"]:
                    ratio["fwd_bwd_ratio_jax_over_peer"] = r["fwd_bwd_s"] / p["fwd_bwd_s"]
                ratios.append(ratio)
    if ratios:
        print("\nJAX / peer (forward: >1 means JAX faster; fwd+bwd time: <1 means JAX faster)")
        print_table(ratios)
        checks = []
        for p in peers:
            jr = [r for r in rows if r["scene"] == p["scene"] and r["dtype"] == "float32" and r["p2g_mode"] == "window"]
            if not jr or "error" in p:
                continue
            for key in ("com_100", "com_1000", "mean_J_1000", "min_J_1000", "dloss_dv0y"):
                a, b = jr[0].get(key), p.get(key)
                if a is None or b is None:
                    continue
                diff = float(np.max(np.abs(np.asarray(a) - np.asarray(b))))
                checks.append(dict(scene=p["scene"], peer=p["engine"], quantity=key, jax=str(np.round(a, 7).tolist()),
                                   peer_value=str(np.round(b, 7).tolist()), max_abs_diff=diff))
        if checks:
            print("\nPhysics cross-check (independent engines, float32)")
            print_table(checks)
    else:
        checks = []
    name = args.out or ("mpm_throughput_quick" if quick else "mpm_throughput")
    write_json(name, dict(quick=quick, fwd_steps=fwd_steps, bwd_steps=bwd_steps, jax_rows=rows, peers=peers,
                          ratios=ratios, physics_check=checks))
    plot(rows + peers, RESULTS / f"{name}.png")


if __name__ == "__main__":
    main()
