"""Rebound metric: a liquid block and an elastic block dropped onto a static plane.

2D, unit square, n_grid = 64 (dx = 1/64), plane y <= 0.2 (``sdf.half_space``,
friction 0), a 0.2 x 0.1 m block at 2 x 2 particles per cell (rho = 1e3
kg/m^2) whose lowest particles start d_hat + 1 mm above the plane, moving
down at v0 (default 2 m/s), gravity 9.8 m/s^2; dt = 2e-4 s, 0.15 s.
Materials: liquid and elastic, both E = 2e5 Pa, nu = 0.3 (liquid sound speed
sqrt(lambda / rho) = 10.7 m/s).  A weakly compressible liquid stores the
impact in its pressure and springs back like an elastic bar, whatever the
contact model, in proportion to the Mach number v0 / c: at E = 2e4 Pa
(c = 3.4 m/s, v0 / c = 0.6) the forecast model's liquid rebounds at 0.36 v0
and the grid model's at 0.25 v0 (measured), so the liquid is made stiff
enough for the contact model's own rebound to show.

Per model (grid; particle at several stiffnesses per unit mass k [1/s^2];
forecast):

* rebound ratio: the largest upward centre-of-mass speed after the first
  contact, divided by v0 (0 if the centre of mass never moves up);
* energy gain: max over time of (KE + PE) / (KE + PE)(0) - 1, with
  PE = m g (y - y_plane); the strain energy is >= 0 and starts at 0, so a
  contact model that adds no energy keeps this <= 0 (up to the affine
  kinetic energy that KE, the particle kinetic energy, leaves out).

An elastic block bounces physically (its strain energy pushes it off), so
the <= 0.05 figure applies to the liquid; for the elastic block compare the
models with each other.

    python benchmarks/contact_rebound.py [--quick] [--v0 2]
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

from softmac_jax import contact, mpm, sdf  # noqa: E402

PLANE_Y = 0.2
D_HAT = sdf.DEFAULT_D_HAT
FORECAST_MAX = 0.05


def drop_scene(kind: str, v0: float, n_grid=64, per_cell=2, E=2e5, dt=2e-4, dtype=jnp.float32):
    """(model, state, collider, cstate) of a block about to hit the plane at v0."""
    dx = 1.0 / n_grid
    h = dx / per_cell
    y0 = PLANE_Y + D_HAT + 1e-3 - 0.5 * h
    x, vol = mpm.sample_box((0.4, y0), (0.6, y0 + 0.1), dx, per_cell)
    v = np.tile([0.0, -v0], (len(x), 1))
    model = mpm.make_model(dim=2, n_grid=n_grid, dt=dt, materials=[dict(kind=kind, E=E, nu=0.3, rho=1e3)],
                           particle_x=x, particle_vol=vol, particle_v=v, dtype=dtype, cfl_limit=0.3)
    col = sdf.Collider.create(sdf.half_space(2), friction=0.0)
    cs = sdf.ColliderState.create(jnp.asarray([0.5, PLANE_Y], dtype))
    return model, mpm.init_state(model, x, v), col, cs


def make_drop(model, col, cs, config, n_steps):
    """jit(run(state)) -> per-substep (com_vy, energy, in_contact)."""
    m = mpm.particle_mass(model)
    M = jnp.sum(m)
    g = -model.gravity[1]

    def run(state):
        def sub(s, _):
            s, _ = contact.step(model, s, (col,), (cs,), config)
            vy = jnp.sum(m * s.v[:, 1]) / M
            e = 0.5 * jnp.sum(m * jnp.sum(s.v**2, -1)) + g * jnp.sum(m * (s.x[:, 1] - PLANE_Y))
            touch = jnp.min(s.x[:, 1]) - PLANE_Y < col.d_hat
            return s, (vy, e, touch, jnp.all(jnp.isfinite(s.x)))

        e0 = 0.5 * jnp.sum(m * jnp.sum(state.v**2, -1)) + g * jnp.sum(m * (state.x[:, 1] - PLANE_Y))
        _, out = jax.lax.scan(sub, state, None, length=n_steps)
        return out, e0

    return jax.jit(run)


def metrics(out, e0, v0):
    vy, e, touch, finite = (np.asarray(a) for a in out)
    first = int(np.argmax(touch)) if touch.any() else len(vy)
    after = vy[first:]
    return dict(rebound_ratio=max(0.0, float(after.max()) / v0) if after.size else 0.0,
                energy_gain=float(e.max() / float(e0) - 1.0), finite=bool(finite.all()), first_contact_step=first)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--v0", type=float, default=2.0)
    ap.add_argument("--k", type=float, nargs="+", default=[1e4, 1e5, 1e6])
    ap.add_argument("--duration", type=float, default=0.15)
    args = ap.parse_args()
    if args.quick:
        args.k, args.duration = [1e5], 0.06
    name = "contact_rebound" + ("_quick" if args.quick else "")
    print(f"load {os.getloadavg()}")
    cfgs = {"grid": contact.ContactConfig.create("grid")}
    for k in args.k:
        cfgs[f"particle k={k:g}"] = contact.ContactConfig.create("particle", stiffness=k)
    cfgs["forecast"] = contact.ContactConfig.create("forecast")
    rows, curves = [], {}
    for kind in ("liquid", "elastic"):
        model, st, col, cs = drop_scene(kind, args.v0)
        n_steps = int(round(args.duration / float(model.dt)))
        for mname, cfg in cfgs.items():
            run = make_drop(model, col, cs, cfg, n_steps)
            jax.block_until_ready(run(st))
            t0 = time.perf_counter()
            out, e0 = jax.block_until_ready(run(st))
            r = dict(material=kind, model=mname, v0=args.v0, **metrics(out, e0, args.v0),
                     time_s=time.perf_counter() - t0, loadavg=os.getloadavg()[0])
            rows.append(r)
            curves[f"{kind}/{mname}"] = np.asarray(out[0]).tolist()
            print_table([r])
    print()
    print_table(rows, ["material", "model", "rebound_ratio", "energy_gain", "finite", "time_s"])
    fc = [r for r in rows if r["material"] == "liquid" and r["model"] == "forecast"][0]
    print(f"\nforecast liquid rebound ratio {fc['rebound_ratio']:.4f} (figure: <= {FORECAST_MAX})")
    write_json(name, dict(scene=dict(n_grid=64, plane_y=PLANE_Y, v0=args.v0, duration=args.duration, E=2e5,
                                     nu=0.3, rho=1e3, dt=2e-4, per_cell=4, dtype="float32"),
                          rows=rows, com_vy=curves))
    plot(curves, args.v0, float(model.dt), RESULTS / f"{name}.png")


def plot(curves, v0, dt, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(10, 3.8), sharey=True)
    for a, kind in zip(ax, ("liquid", "elastic")):
        for key, vy in curves.items():
            if key.startswith(kind + "/"):
                t = np.arange(1, len(vy) + 1) * dt
                a.plot(t, np.asarray(vy) / v0, label=key.split("/", 1)[1], lw=1)
        a.axhline(0.05, color="k", lw=0.5, ls=":")
        a.set_title(f"{kind} block dropped at v0 = {v0} m/s", fontsize=9)
        a.set_xlabel("t [s]")
        a.grid(alpha=0.3)
    ax[0].set_ylabel("centre-of-mass v_y / v0")
    ax[1].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
