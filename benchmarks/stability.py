"""Stability under stress: the largest stable substep per material, stiffness and Poisson sweeps,
a long run, and a randomised sweep of scenes (hypothesis).

Scene: a 2D block (0.4 x 0.3 m, 2 x 2 particles per cell on a 32^2 grid, dx = 1/32 m) released
5 cm above the slip floor under gravity.  A run is *stable* when every particle position and
velocity stays finite and the largest particle speed stays below ``SPEED_BOUND`` (ten times the
free-fall speed of the drop plus the initial speed): a blow-up is exponential, so it is far past
that bound within a few hundred substeps.

* ``dt_limit``: per material, bisection on the CFL number (c + v) dt / dx (c: ``mpm.wave_speed``,
  v: ``v_char``, the block top's free-fall speed to the floor) for the largest stable value over
  ``N_STEPS`` substeps; the default is 0.5 (``make_model``'s ``cfl_limit``, which it applies to c and
  to the initial speeds separately), and the figure to reach is default <= 0.8 x the measured limit.
* ``stiffness``: elastic, Neo-Hookean and plastic blocks with E from 1e2 to 1e7 Pa and nu up to
  0.49, each at the default CFL (c + v) dt / dx = 0.5: stable or not.
* ``long_run``: an elastic block for ``LONG_STEPS`` substeps (observed every 1,000): finite, and its
  energy (kinetic + gravitational) never above the start's.
* ``random``: ``N_RANDOM`` scenes drawn by hypothesis (material, E, nu, rho, yield stress,
  friction angle, viscosity, initial velocity, dt as a fraction of the CFL limit, block size and
  place).  Each is either rejected by ``mpm.make_model`` with a ValueError (recorded with its
  message) or run for ``N_RANDOM_STEPS`` substeps and must stay stable; a failure is shrunk by
  hypothesis to a minimal scene, which is recorded.

dt and the material parameters are traced leaves (``mpm.apply_params``), so each material's
rollout compiles once for the whole bisection and sweep.  The figures do not depend on the
machine's load (no timing).

    python benchmarks/stability.py [--quick | --smoke]
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from benchmarks._common import print_table, write_json  # noqa: E402
from softmac_jax import mpm  # noqa: E402

N_GRID = 32
DX = 1.0 / N_GRID
G = 9.8
DROP = 0.05
N_STEPS = 1000
LONG_STEPS = 100_000
N_RANDOM = 200
N_RANDOM_STEPS = 300
DEFAULT_CFL = 0.5

#: The representative material of each kind (SI units; 2D densities in kg/m^2 as the MPM uses).
MATERIALS = {
    "elastic": dict(kind="elastic", E=1e4, nu=0.3, rho=1e3),
    "neo_hookean": dict(kind="neo_hookean", E=1e4, nu=0.3, rho=1e3),
    "plastic": dict(kind="plastic", E=1e4, nu=0.3, rho=1e3, yield_stress=200.0),
    "liquid": dict(kind="liquid", E=1e4, nu=0.3, rho=1e3, viscosity=0.0),
    "sand": dict(kind="sand", E=1e5, nu=0.3, rho=1e3, friction_angle=30.0),
}


def block(size=(0.4, 0.3), corner=None, ppc=2):
    """Particle positions (n, 2) of a block on a ppc x ppc lattice per cell, and their volume."""
    w, h = size
    lo = np.array([0.5 - w / 2, 3 * DX + DROP]) if corner is None else np.asarray(corner, float)
    step = DX / ppc
    xs = np.arange(lo[0] + step / 2, lo[0] + w, step)
    ys = np.arange(lo[1] + step / 2, lo[1] + h, step)
    x = np.stack(np.meshgrid(xs, ys, indexing="ij"), -1).reshape(-1, 2)
    return x, step * step


def make(material: dict, x, vol, dt=1e-4, v0=(0.0, 0.0), dtype=None, on_cfl="warn"):
    """(model, state) of a block of ``material`` (errors of make_model propagate)."""
    v = np.broadcast_to(np.asarray(v0, float), x.shape)
    model = mpm.make_model(dim=2, n_grid=N_GRID, dt=dt, materials=[material], particle_x=x, particle_vol=vol,
                           particle_v=v, walls="slip", on_cfl=on_cfl, dtype=dtype)
    return model, mpm.init_state(model, x, jnp.asarray(v, model.dt.dtype))


def c_of(material: dict) -> float:
    m = mpm.Material[material["kind"].upper()]
    return mpm.wave_speed(m, material["E"], material["nu"], material["rho"])


def v_char(x, v0=(0.0, 0.0)) -> float:
    """Characteristic particle speed [m/s]: free fall of the block's top to the floor plus |v0|."""
    return math.sqrt(2 * G * float(np.max(x[:, 1]))) + float(np.linalg.norm(v0))


def speed_bound(x, v0) -> float:
    fall = float(np.max(x[:, 1]))
    return 10.0 * (math.sqrt(2 * G * fall) + float(np.linalg.norm(v0))) + 1.0


def runner(model, n_steps):
    """jit(f(params, state) -> (finite, max speed)) over n_steps substeps (compiled once)."""

    def run(params, state):
        m = mpm.apply_params(model, params)
        obs = lambda s: jnp.max(jnp.sqrt(jnp.sum(s.v * s.v, -1)))  # noqa: E731
        final, speeds = mpm.rollout(m, state, n_steps=n_steps, observe=obs)
        finite = jnp.all(jnp.isfinite(final.x)) & jnp.all(jnp.isfinite(final.v)) & jnp.all(jnp.isfinite(speeds))
        return finite, jnp.max(jnp.where(jnp.isfinite(speeds), speeds, jnp.inf))

    return jax.jit(run)


def with_dt(model, dt):
    p = mpm.get_params(model)
    return p.replace(dt=jnp.asarray(dt, p.dt.dtype))


def dt_limit(name: str, n_steps: int, iters: int) -> dict:
    mat = MATERIALS[name]
    x, vol = block()
    c = c_of(mat) + v_char(x)
    model, state = make(mat, x, vol, dt=DEFAULT_CFL * DX / c)
    run = runner(model, n_steps)
    bound = speed_bound(x, (0.0, 0.0))

    def stable(cfl):
        ok, vmax = run(with_dt(model, cfl * DX / c), state)
        return bool(ok) and float(vmax) < bound, float(vmax)

    lo, hi = DEFAULT_CFL, None
    ok_default, v_default = stable(DEFAULT_CFL)
    if not ok_default:
        lo, hi = 0.0, DEFAULT_CFL
    else:  # grow until unstable
        cfl = DEFAULT_CFL
        while cfl < 64:
            cfl *= 2
            if not stable(cfl)[0]:
                hi = cfl
                break
            lo = cfl
    if hi is not None:
        for _ in range(iters):
            mid = 0.5 * (lo + hi)
            if stable(mid)[0]:
                lo = mid
            else:
                hi = mid
    limit = lo
    return dict(material=name, wave_speed=c_of(mat), v_char=v_char(x), n_steps=n_steps, default_cfl=DEFAULT_CFL, default_stable=ok_default,
                default_vmax=v_default, cfl_limit=limit, cfl_unstable=hi, default_over_limit=DEFAULT_CFL / limit
                if limit > 0 else float("inf"), meets_0p8=bool(limit > 0 and DEFAULT_CFL <= 0.8 * limit),
                dt_default=DEFAULT_CFL * DX / c, dt_limit=limit * DX / c)


def stiffness_sweep(n_steps: int, Es, nus, kinds=None) -> list:
    x, vol = block()
    rows = []
    bound = speed_bound(x, (0.0, 0.0))
    for kind in kinds or ("elastic", "neo_hookean", "plastic"):
        base = dict(MATERIALS[kind])
        model, state = make(base, x, vol, dt=1e-4)
        run = runner(model, n_steps)
        for E in Es:
            for nu in nus:
                mat = dict(base, E=E, nu=nu)
                if kind == "plastic":
                    mat["yield_stress"] = 0.02 * E
                dt = DEFAULT_CFL * DX / (c_of(mat) + v_char(x))
                p = with_dt(model, dt)
                mp = p.materials
                mp = mp.replace(E=jnp.full_like(mp.E, E), nu=jnp.full_like(mp.nu, nu),
                                yield_stress=jnp.full_like(mp.yield_stress, mat.get("yield_stress", 0.0)))
                ok, vmax = run(p.replace(materials=mp), state)
                rows.append(dict(material=kind, E=E, nu=nu, dt=dt, stable=bool(ok) and float(vmax) < bound,
                                 vmax=float(vmax)))
    return rows


def long_run(n_steps: int, every: int = 1000) -> dict:
    mat = MATERIALS["elastic"]
    x, vol = block()
    c = c_of(mat) + v_char(x)
    model, state = make(mat, x, vol, dt=DEFAULT_CFL * DX / c)
    mass = mpm.particle_mass(model)

    def energy(s):
        return 0.5 * jnp.sum(mass * jnp.sum(s.v * s.v, -1)) + G * jnp.sum(mass * s.x[:, 1])

    @jax.jit
    def chunk(s):
        s, _ = mpm.rollout(model, s, n_steps=every)
        return s, energy(s), jnp.all(jnp.isfinite(s.x)) & jnp.all(jnp.isfinite(s.v))

    e0 = float(energy(state))
    es, finite, s = [], True, state
    for _ in range(n_steps // every):
        s, e, ok = chunk(s)
        es.append(float(e))
        finite = finite and bool(ok)
    # elastic energy is not counted: the bound is kinetic + gravitational <= its start value + the
    # elastic energy the block can store, which is small; a blow-up exceeds it by orders of magnitude.
    return dict(material="elastic", n_steps=n_steps, dt=float(model.dt), finite=finite, energy_start=e0,
                energy_max=max(es), energy_end=es[-1], energy_max_over_start=max(es) / e0, stable=finite and max(es) <= e0 + 1e-3 * abs(e0))


def random_sweep(n_examples: int, n_steps: int, kinds=None) -> dict:
    """Hypothesis draws scenes; each is rejected with a ValueError or must run stable."""
    from hypothesis import HealthCheck, given, settings
    from hypothesis import strategies as st

    x_ref, vol_ref = block(size=(0.25, 0.25))
    runs = {}
    records = []

    def runner_for(kind):
        if kind not in runs:
            mat = dict(MATERIALS[kind])
            model, _ = make(mat, x_ref, vol_ref, dt=1e-4)
            runs[kind] = (model, runner(model, n_steps))
        return runs[kind]

    scene = st.fixed_dictionaries(dict(
        kind=st.sampled_from(sorted(kinds or MATERIALS)),
        logE=st.floats(2.0, 7.0),
        nu=st.floats(0.0, 0.499),
        logrho=st.floats(1.0, 4.0),
        yield_frac=st.floats(1e-3, 0.1),
        friction_angle=st.floats(5.0, 45.0),
        viscosity=st.floats(0.0, 1.0),
        vx=st.floats(-5.0, 5.0), vy=st.floats(-5.0, 5.0),
        cfl=st.floats(0.05, 0.6),
        cx=st.floats(0.0, 1.0), cy=st.floats(0.0, 1.0),
    ))

    @settings(max_examples=n_examples, deadline=None, database=None, derandomize=True,
              suppress_health_check=list(HealthCheck))
    @given(scene)
    def check(p):
        kind = p["kind"]
        mat = dict(kind=kind, E=10 ** p["logE"], nu=p["nu"], rho=10 ** p["logrho"])
        if kind == "plastic":
            mat["yield_stress"] = p["yield_frac"] * mat["E"]
        if kind == "sand":
            mat["friction_angle"] = p["friction_angle"]
        if kind == "liquid":
            mat["viscosity"] = p["viscosity"]
        lo_x, hi_x = 3 * DX, 1 - 3 * DX - 0.25
        corner = (lo_x + p["cx"] * (hi_x - lo_x), 3 * DX + 0.01 + p["cy"] * (hi_x - 3 * DX))
        x = x_ref - x_ref.min(0) + np.asarray(corner) + DX / 4
        v0 = (p["vx"], p["vy"])
        c = c_of(mat)
        dt = p["cfl"] * DX / max(c, float(np.linalg.norm(v0)), 1e-9)
        rec = dict(p, dt=dt)
        try:
            make(mat, x, vol_ref, dt=dt, v0=v0, on_cfl="error")
        except ValueError as e:
            rec.update(outcome="rejected", message=str(e)[:200])
            records.append(rec)
            return
        model, run = runner_for(kind)
        params = with_dt(model, dt)
        mp = params.materials
        mp = mp.replace(**{k: jnp.full_like(getattr(mp, k), mat[k]) for k in
                           ("E", "nu", "rho", "yield_stress", "friction_angle", "viscosity") if k in mat})
        state = mpm.init_state(model, jnp.asarray(x, model.dt.dtype), jnp.asarray(np.broadcast_to(v0, x.shape),
                                                                                      model.dt.dtype))
        ok, vmax = run(params.replace(materials=mp), state)
        stable = bool(ok) and float(vmax) < speed_bound(x, v0)
        rec.update(outcome="stable" if stable else "UNSTABLE", vmax=float(vmax))
        records.append(rec)
        assert stable, rec

    failure = None
    try:
        check()
    except AssertionError as e:  # hypothesis re-raises the shrunk minimal example last
        failure = str(e)[:2000]
    first = next((i for i, r in enumerate(records) if r["outcome"] == "UNSTABLE"), None)
    explored = records if first is None else records[:first + 1]  # the rest is hypothesis shrinking
    counts = {k: sum(r["outcome"] == k for r in explored) for k in ("stable", "rejected", "UNSTABLE")}
    return dict(n_examples=len(explored), n_evaluated=len(records), first_failure_at=first, counts=counts,
                minimal_failure=failure,
                rejected_messages=sorted({r["message"].split(";")[0][:120] for r in records
                                          if r["outcome"] == "rejected"}),
                records=records)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer substeps, examples and sweep points")
    ap.add_argument("--smoke", action="store_true", help="one material, a few substeps (tests the schema only)")
    ap.add_argument("--out", default=None, help="result name (default stability[_quick|_smoke])")
    args = ap.parse_args(argv)
    q = args.quick or args.smoke
    n_steps = 50 if args.smoke else 200 if q else N_STEPS
    names = ("elastic",) if args.smoke else tuple(MATERIALS)
    rows = [dt_limit(name, n_steps, iters=1 if args.smoke else 4 if q else 8) for name in names]
    print_table(rows, ["material", "wave_speed", "cfl_limit", "default_cfl", "default_over_limit", "meets_0p8"])
    Es = (1e2, 1e7) if args.smoke else (1e2, 1e4, 1e7) if q else (1e2, 1e3, 1e4, 1e5, 1e6, 1e7)
    nus = (0.3, 0.49) if q else (0.0, 0.3, 0.45, 0.49)
    sweep = stiffness_sweep(n_steps, Es, nus, kinds=("elastic",) if args.smoke else None)
    n_unstable = sum(not r["stable"] for r in sweep)
    print(f"stiffness sweep: {len(sweep)} runs, {n_unstable} unstable")
    long = long_run(1000 if args.smoke else 2000 if q else LONG_STEPS)
    print(f"long run: {long['n_steps']} substeps, finite={long['finite']}, stable={long['stable']}")
    rnd = random_sweep(3 if args.smoke else 20 if q else N_RANDOM, 20 if args.smoke else 100 if q else N_RANDOM_STEPS,
                       kinds=names)
    print(f"random sweep: {rnd['n_examples']} scenes, {rnd['counts']}")
    if rnd["minimal_failure"]:
        print("minimal failing scene:", rnd["minimal_failure"][:500])
    summary = dict(all_defaults_meet_0p8=all(r["meets_0p8"] for r in rows),
                   min_cfl_limit=min(r["cfl_limit"] for r in rows),
                   stiffness_unstable=n_unstable, stiffness_runs=len(sweep),
                   long_run_stable=long["stable"], random_unstable=rnd["counts"]["UNSTABLE"],
                   random_rejected=rnd["counts"]["rejected"], random_scenes=rnd["n_examples"])
    write_json(args.out or ("stability_smoke" if args.smoke else "stability_quick" if q else "stability"),
               dict(quick=q, scene=dict(n_grid=N_GRID, dx=DX, drop=DROP, gravity=G), summary=summary,
                    dt_limit=rows, stiffness=sweep, long_run=long, random=rnd))
    print_table([summary])


if __name__ == "__main__":
    main()
