"""MPM physics validation: the long versions of tests/test_mpm_physics.py, with plots.

Runs the cases of ``softmac_jax.validation`` (2D, float64) at several
resolutions and writes ``benchmarks/results/mpm_validation.json`` plus PNGs:

* ``mpm_validation_bar.png``: elastic bar period error vs dx / L;
* ``mpm_validation_hydrostatic.png``: pressure per depth row vs rho g (H - y)
  for the rest placement (two resolutions) and the validator-interior
  placement, and the max speed while settling;
* ``mpm_validation_dam_break.png``: front Z = z/a vs T* (square column,
  refinement, Ritter) and vs Martin & Moyce's T for the n^2 = 2 column with
  their data (Phil. Trans. R. Soc. A 244, 1952, Fig. 3);
* ``mpm_validation_sand.png``: run-out vs aspect ratio with the Lube et al.
  (2005) and Lajeunesse et al. (2005) fits, resolution study, deposits.

Usage: ``python benchmarks/mpm_validation.py [--quick]`` from the repo root
(--quick: the test resolutions only, a smoke run; its files end in ``_quick``).
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from benchmarks._common import RESULTS, print_table, write_json  # noqa: E402
from softmac_jax import validation as V  # noqa: E402

F64 = jnp.float64


def _timed(fn, **kw):
    t0 = time.perf_counter()
    r = fn(dtype=F64, **kw)
    r["wall_s"] = time.perf_counter() - t0
    return r


def _sub(a, n=400):
    a = np.asarray(a)
    step = max(1, len(a) // n)
    return a[::step].tolist()


def run_bar(quick):
    cells = (16, 32) if quick else (16, 32, 64, 128)
    res = [_timed(V.elastic_bar, n_cells=n) for n in cells]  # noqa: E501
    rows = []
    for i, r in enumerate(res):
        ratio = abs(res[i - 1]["rel_error"]) / abs(r["rel_error"]) if i else float("nan")
        rows.append(dict(case="bar", n_cells=r["n_cells"], dx_over_L=r["dx"] / r["length"], period_rel_error=r["rel_error"],
                         refinement_ratio=ratio, n_particles=r["n_particles"], n_steps=r["n_steps"], wall_s=r["wall_s"]))
    print_table(rows)
    return res, rows


def run_hydro(quick):
    cases = [dict(label="rest 8x16", kw=dict())]
    if not quick:
        cases += [
            dict(label="rest 16x32", kw=dict(width_cells=16, height_cells=32, dx=0.00625)),
            dict(label="interior 8x16", kw=dict(placement="interior")),
            dict(label="one-sided 8x16", kw=dict(placement="one-sided")),
        ]
    res = []
    rows = []
    for c in cases:
        r = _timed(V.hydrostatic_column, **c["kw"])
        r["label"] = c["label"]
        res.append(r)
        chk = [x for x in r["rows"] if x["depth"] >= 0.2 and not x["in_band"]]
        e = np.array([x["rel_error"] for x in chk])
        ee = np.array([x["rel_error_euler"] for x in chk])
        ei = np.array([x["rel_error_interior"] for x in chk])
        rows.append(dict(case="hydrostatic", label=c["label"], max_rel_err=float(np.max(np.abs(e))),
                         max_rel_err_euler=float(np.max(np.abs(ee))), max_rel_err_no_side_band=float(np.max(np.abs(ei))),
                         vmax_settled=r["vmax_settled"], n_particles=r["n_particles"], n_steps=r["n_steps"], wall_s=r["wall_s"]))
    print_table(rows)
    return res, rows


def run_dam(quick):
    sq = [_timed(V.dam_break, a_cells=n, n2=1) for n in ((16,) if quick else (8, 16, 32))]
    mm = [] if quick else [_timed(V.dam_break, a_cells=n, n2=2) for n in (8, 16)]
    rows = []
    for r in sq + mm:
        row = dict(case="dam_break", n2=r["n2"], a_cells=r["a_cells"], front_speed_ratio=r["front_speed_ratio"],
                   lag_at_Tstar1=r["lag_t1"], lag_disp_Tstar1=r["lag_t1_displacement"], n_particles=r["n_particles"], n_steps=r["n_steps"], wall_s=r["wall_s"])
        if r["n2"] == 2:
            cmp = V.martin_moyce_compare(r)
            for k, v in cmp.items():
                row[f"MM {k} mean rel"] = float(np.mean(v["rel"]))
                row[f"MM {k} max rel"] = float(np.max(np.abs(v["rel"])))
            r["martin_moyce"] = cmp
        rows.append(row)
    print_table(rows, ["case", "n2", "a_cells", "front_speed_ratio", "lag_at_Tstar1", "lag_disp_Tstar1", "n_particles", "n_steps", "wall_s"])
    for row in rows:
        extra = {k: v for k, v in row.items() if k.startswith("MM")}
        if extra:
            print(f"  n2=2, a_cells={row['a_cells']}: " + ", ".join(f"{k} {v:+.3f}" for k, v in extra.items()))
    return sq, mm, rows


def run_sand(quick):
    if quick:
        specs = [dict(aspect=1.0, L_cells=16)]
    else:
        specs = [dict(aspect=a, L_cells=16) for a in (0.5, 1.0, 2.0, 3.0)]
        specs += [dict(aspect=1.0, L_cells=n) for n in (8, 24, 32)]
        specs += [dict(aspect=0.5, L_cells=n) for n in (24, 32)]
        specs += [dict(aspect=1.0, L_cells=16, floor="sticky")]
    res = [_timed(V.sand_collapse, **s) for s in specs]
    rows = [dict(case="sand", aspect=r["aspect"], L_cells=r["L_cells"], floor=r["floor"], runout=r["runout"],
                 runout_over_a=r["runout"] / r["aspect"], lube=r["laws"]["Lube et al. 2005"],
                 lajeunesse=r["laws"]["Lajeunesse et al. 2005"], height=r["height"], t_rest=r["t_rest"],
                 at_rest=r["at_rest"], n_particles=r["n_particles"], wall_s=r["wall_s"]) for r in res]
    print_table(rows)
    return res, rows


def plot_all(bar, hydro, dam_sq, dam_mm, sand, suffix=""):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    RESULTS.mkdir(parents=True, exist_ok=True)
    paths = []

    # bar
    fig, ax = plt.subplots(1, 2, figsize=(10, 4))
    h = np.array([r["dx"] / r["length"] for r in bar])
    e = np.array([abs(r["rel_error"]) for r in bar])
    ax[0].loglog(h, e, "o-", label="MLS-MPM |T/T0 - 1|")
    ax[0].loglog(h, 0.1 * h, "k--", label="0.1 dx/L (first order)")
    ax[0].loglog(h, e[0] * (h / h[0]) ** 2, "k:", label="second order")
    ax[0].axhline(0.01, color="r", lw=0.8, label="1 % (issue)")
    ax[0].set_xlabel("dx / L")
    ax[0].set_ylabel("period error")
    ax[0].legend(fontsize=8)
    ax[0].set_title("free-free bar, first axial mode (2D, nu = 0)")
    r = bar[min(1, len(bar) - 1)]
    ax[1].plot(r["t"] / r["period_exact"], r["u"] * 1e3)
    for tc in r["crossings"]:
        ax[1].axvline(tc / r["period_exact"], color="0.7", lw=0.5)
    ax[1].set_xlabel("t / (2L/c)")
    ax[1].set_ylabel("left-quarter mean displacement [mm]")
    ax[1].set_title(f"{r['n_cells']} cells")
    fig.tight_layout()
    paths.append(RESULTS / f"mpm_validation_bar{suffix}.png")
    fig.savefig(paths[-1], dpi=120)
    plt.close(fig)

    # hydrostatic
    fig, ax = plt.subplots(1, 2, figsize=(10, 4.5))
    for r in hydro:
        d = np.array([x["depth"] for x in r["rows"]])
        p = np.array([x["p"] for x in r["rows"]])
        pr = np.array([x["p_ref"] for x in r["rows"]])
        ax[0].plot(p / pr.max(), d, "o-", ms=3, label=r["label"])
        ax[1].semilogy(r["t_history"], r["vmax_history"], lw=0.8, label=r["label"])
    ax[0].plot([0, 1], [0, 1], "k--", label="rho g (H - y)")
    ax[0].axhline(0.2, color="0.6", lw=0.6)
    ax[0].invert_yaxis()
    ax[0].set_xlabel("p / (rho g H)")
    ax[0].set_ylabel("depth / H (reference configuration)")
    ax[0].legend(fontsize=8)
    ax[0].set_title("hydrostatic column: mean pressure per cell row")
    ax[1].axhline(1e-2, color="k", ls=":", lw=1.0, label="1e-2 m/s (issue)")
    ax[1].set_xlabel("t [s]")
    ax[1].set_ylabel("max particle speed [m/s]")
    ax[1].legend(fontsize=8)
    fig.tight_layout()
    paths.append(RESULTS / f"mpm_validation_hydrostatic{suffix}.png")
    fig.savefig(paths[-1], dpi=120)
    plt.close(fig)

    # dam break
    fig, ax = plt.subplots(1, 2 if dam_mm else 1, figsize=(10 if dam_mm else 5.5, 4.5), squeeze=False)
    ax = ax[0]
    for r in dam_sq:
        ax[0].plot(r["t_star"], r["Z"], label=f"MPM, a = {r['a_cells']} cells")
    r = dam_sq[-1]
    ax[0].plot(r["t_star"], r["Z_ritter"], "k--", label="Ritter: 1 + 2 T*")
    ax[0].axvspan(2, 3, color="0.9")
    ax[0].set_xlabel("T* = t sqrt(g / H0)")
    ax[0].set_ylabel("Z = z / a")
    ax[0].set_title("dam break, square column (n^2 = 1)")
    ax[0].legend(fontsize=8)
    if dam_mm:
        for r in dam_mm:
            ax[1].plot(r["T_mm"], r["Z"], label=f"MPM, a = {r['a_cells']} cells")
        ax[1].plot(dam_mm[-1]["T_mm"], 1 + 2 * dam_mm[-1]["T_mm"], "k--", label="Ritter: 1 + 2 T")
        for k, mk in (("a=1.125in", "s"), ("a=2.25in", "^")):
            d = V.MARTIN_MOYCE[k]
            ax[1].plot(d[:, 0], d[:, 1], mk, mfc="none", label=f"Martin & Moyce 1952, {k}")
        ax[1].set_xlim(0, dam_mm[-1]["T_mm"][-1])
        ax[1].set_xlabel("T = t sqrt(2 g / a)")
        ax[1].set_ylabel("Z = z / a")
        ax[1].set_title("dam break, n^2 = 2 column vs Martin & Moyce (1952)")
        ax[1].legend(fontsize=7)
    fig.tight_layout()
    paths.append(RESULTS / f"mpm_validation_dam_break{suffix}.png")
    fig.savefig(paths[-1], dpi=120)
    plt.close(fig)

    # sand
    fig, ax = plt.subplots(1, 2, figsize=(10, 4.5))
    aa = np.linspace(0.1, 4.0, 200)
    for k, st in zip(V.RUNOUT_LAWS, ("k-", "k--")):
        ax[0].plot(aa, V.runout_law(k, aa), st, label=k)
    for floor, mk in (("friction", "o"), ("sticky", "x")):
        for n, col in ((8, "C2"), (16, "C0"), (24, "C1"), (32, "C3")):
            pts = [(r["aspect"], r["runout"]) for r in sand if r["L_cells"] == n and r["floor"] == floor]
            if pts:
                pts = np.array(pts)
                ax[0].plot(pts[:, 0], pts[:, 1], mk, color=col, label=f"MPM {floor}, L0 = {n} cells")
    ax[0].set_xlabel("a = H0 / L0")
    ax[0].set_ylabel("(L_inf - L0) / L0")
    ax[0].set_title("granular column collapse (2D, Drucker-Prager 30 deg)")
    ax[0].legend(fontsize=7)
    for r in sand:
        if r["floor"] == "friction" and (r["L_cells"] == 16 or r["aspect"] == 1.0):
            xs = r["x_final"] / r["L0"]
            dxb = 0.5 * r["dx"] / r["L0"]
            edges = np.arange(0.0, xs[:, 0].max() + dxb, dxb)
            k = np.digitize(xs[:, 0], edges)
            top = np.array([xs[k == i, 1].max() for i in range(1, len(edges)) if np.any(k == i)])
            xc = np.array([0.5 * (edges[i - 1] + edges[i]) for i in range(1, len(edges)) if np.any(k == i)])
            ax[1].plot(xc, top + dxb / 2, lw=1, label=f"a = {r['aspect']:g}, {r['L_cells']} cells")
    ax[1].set_aspect("equal")
    ax[1].set_xlabel("x / L0")
    ax[1].set_ylabel("deposit surface y / L0")
    ax[1].set_title("final deposits")
    ax[1].legend(fontsize=6)
    fig.tight_layout()
    paths.append(RESULTS / f"mpm_validation_sand{suffix}.png")
    fig.savefig(paths[-1], dpi=120)
    plt.close(fig)
    for p in paths:
        print(f"wrote {p}")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="test resolutions only (smoke run)")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    bar, bar_rows = run_bar(args.quick)
    hydro, hydro_rows = run_hydro(args.quick)
    dam_sq, dam_mm, dam_rows = run_dam(args.quick)
    sand, sand_rows = run_sand(args.quick)
    plot_all(bar, hydro, dam_sq, dam_mm, sand, "_quick" if args.quick else "")

    def slim(r):
        out = {}
        for k, v in r.items():
            if k in ("x_final",):
                continue
            if isinstance(v, np.ndarray):
                out[k] = _sub(v) if v.ndim == 1 else None
            elif k == "martin_moyce":
                out[k] = {s: {kk: np.asarray(vv).tolist() for kk, vv in d.items()} for s, d in v.items()}
            else:
                out[k] = v
        return out

    payload = dict(
        quick=args.quick,
        total_wall_s=time.perf_counter() - t0,
        summary=dict(bar=bar_rows, hydrostatic=hydro_rows, dam_break=dam_rows, sand=sand_rows),
        bar=[slim(r) for r in bar],
        hydrostatic=[slim(r) for r in hydro],
        dam_break=[slim(r) for r in dam_sq + dam_mm],
        sand=[slim(r) for r in sand],
        martin_moyce=dict(source="Martin & Moyce 1952, Phil. Trans. R. Soc. A 244, 312-324, Fig. 3 (n^2 = 2), "
                                 "as digitised in pypr/pysph pysph/examples/db_exp_data.py",
                          data={k: np.asarray(v).tolist() for k, v in V.MARTIN_MOYCE.items() if k != "n2"}),
        runout_laws=V.RUNOUT_LAWS,
    )
    write_json("mpm_validation" + ("_quick" if args.quick else ""), payload)


if __name__ == "__main__":
    main()
