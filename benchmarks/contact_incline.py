"""Inclined plane: a block sliding on a tilted plane, a = g (sin theta - mu cos theta).

2D, unit square, n_grid = 64; plane through (0.5, 0.4) tilted by theta
(``sdf.half_space`` rotated, friction mu); an elastic block (E = 5e4 Pa,
nu = 0.3, rho = 1e3 kg/m^2, 0.1 x 0.04 m at 2 x 2 particles per cell) starts at
rest d_hat + 0.5 mm above the plane; dt = 2e-4 s.  The downhill velocity of
the centre of mass is fitted by a straight line over t in [T0, T1] (after the
block has settled on the plane); its slope is compared with
a = g (sin theta - mu cos theta) for the forecast model's friction (and, for
reference, the grid and particle models).

    python benchmarks/contact_incline.py [--quick]
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from _common import RESULTS, print_table, write_json  # noqa: E402

from softmac_jax import contact, mpm, sdf  # noqa: E402

T0, T1 = 0.05, 0.25  # fit window [s]
G = 9.8
RTOL = 0.05


def incline_scene(theta: float, mu: float, n_grid=64, dt=2e-4, dtype=jnp.float32):
    dx = 1.0 / n_grid
    p = np.array([0.5, 0.4])
    c, s = math.cos(theta), math.sin(theta)
    R = np.array([[c, -s], [s, c]])
    xl, vol = mpm.sample_box((0.10, sdf.DEFAULT_D_HAT + 5e-4), (0.20, sdf.DEFAULT_D_HAT + 5e-4 + 0.04), dx, 2)
    x = p + xl @ R.T
    model = mpm.make_model(dim=2, n_grid=n_grid, dt=dt, materials=[dict(kind="elastic", E=5e4, nu=0.3, rho=1e3)],
                           particle_x=x, particle_vol=vol, dtype=dtype, cfl_limit=0.3)
    col = sdf.Collider.create(sdf.half_space(2), friction=mu)
    cs = sdf.ColliderState.create(jnp.asarray(p, dtype), jnp.asarray([theta], dtype))
    downhill = -np.array([c, s])
    return model, mpm.init_state(model, x), col, cs, downhill


def downhill_velocity(model, st, col, cs, downhill, config, n_steps):
    m = mpm.particle_mass(model)
    e = jnp.asarray(downhill, st.x.dtype)

    def sub(s, _):
        s, _ = contact.step(model, s, (col,), (cs,), config)
        return s, jnp.sum(m[:, None] * s.v * e) / jnp.sum(m)

    return jax.jit(lambda s: jax.lax.scan(sub, s, None, length=n_steps)[1])(st)


def fit_acceleration(v, dt):
    t = np.arange(1, len(v) + 1) * dt
    sel = (t >= T0) & (t <= T1)
    return float(np.polyfit(t[sel], np.asarray(v)[sel], 1)[0])


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    thetas = (30.0,) if args.quick else (20.0, 30.0, 40.0)
    mus = (0.0, 0.2) if args.quick else (0.0, 0.1, 0.2, 0.3)
    models = ("forecast",) if args.quick else ("forecast", "grid", "particle")
    name = "contact_incline" + ("_quick" if args.quick else "")
    print(f"load {os.getloadavg()}")
    rows, curves = [], {}
    for th in thetas:
        for mu in mus:
            a_ref = G * (math.sin(math.radians(th)) - mu * math.cos(math.radians(th)))
            if a_ref <= 0:
                continue
            model, st, col, cs, e = incline_scene(math.radians(th), mu)
            n = int(round(T1 / float(model.dt)))
            for kind in models:
                cfg = contact.ContactConfig.create(kind, stiffness=1e6)
                v = np.asarray(downhill_velocity(model, st, col, cs, e, cfg, n))
                a = fit_acceleration(v, float(model.dt))
                r = dict(model=kind, theta_deg=th, mu=mu, a_expected=a_ref, a_measured=a, rel_err=a / a_ref - 1.0)
                rows.append(r)
                curves[f"{kind} theta={th:g} mu={mu:g}"] = v.tolist()
                print_table([r])
    print()
    print_table(rows)
    fc = [r for r in rows if r["model"] == "forecast"]
    worst = max(abs(r["rel_err"]) for r in fc)
    print(f"\nforecast: worst |a / a_expected - 1| = {worst:.4f} (figure: <= {RTOL})")
    write_json(name, dict(scene=dict(n_grid=64, E=5e4, nu=0.3, rho=1e3, dt=2e-4, fit_window=[T0, T1],
                                     particle_stiffness=1e6, dtype="float32"), rows=rows, worst_forecast=worst))
    plot(rows, curves, RESULTS / f"{name}.png")


def plot(rows, curves, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(10, 3.8))
    for key, v in curves.items():
        if key.startswith("forecast"):
            t = np.arange(1, len(v) + 1) * 2e-4
            ax[0].plot(t, v, lw=1, label=key)
    ax[0].axvspan(T0, T1, color="0.9")
    ax[0].set_xlabel("t [s]")
    ax[0].set_ylabel("downhill COM velocity [m/s] (forecast)")
    ax[0].legend(fontsize=6)
    for kind, mk in (("forecast", "o"), ("grid", "s"), ("particle", "^")):
        sel = [r for r in rows if r["model"] == kind]
        if sel:
            ax[1].plot([r["a_expected"] for r in sel], [r["a_measured"] for r in sel], mk, label=kind, alpha=0.8)
    lim = max(r["a_expected"] for r in rows) * 1.1
    ax[1].plot([0, lim], [0, lim], "k-", lw=0.5)
    ax[1].fill_between([0, lim], [0, lim * (1 - RTOL)], [0, lim * (1 + RTOL)], color="0.85")
    ax[1].set_xlabel("g (sin theta - mu cos theta) [m/s^2]")
    ax[1].set_ylabel("fitted acceleration [m/s^2]")
    ax[1].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
