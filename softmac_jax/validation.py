"""Physics validation cases for the MPM: analytic solutions and published data.

Host-side scene builders and measurements shared by ``tests/test_mpm_physics.py``
(reduced resolutions) and ``benchmarks/mpm_validation.py`` (finer, longer runs,
plots).  All scenes are 2D (plane strain); each driver jits one rollout and
returns plain numpy results (dicts of floats and arrays, JSON-friendly).

Cases:

* ``elastic_bar``: free-free bar with nu = 0 (wave speed c = sqrt(E/rho); in
  2D plane strain with nu = 0 the lateral direction decouples, so the bar is
  the 1-D rod of the textbook solution), started in its first axial mode
  v = v0 cos(pi x / L).  Period T = 2 L / c.
* ``hydrostatic_column``: weakly compressible liquid settling in a box under
  gravity; pressure p = -tr(tau) / (d J) per depth row against rho g (H - y).
* ``dam_break``: collapse of a liquid column on a dry frictionless floor.
  Ritter (1892): the front of a dam break on a dry bed moves at 2 sqrt(g H0).
  Experiments: Martin & Moyce (1952), "Part IV. An experimental study of the
  collapse of liquid columns on a rigid horizontal plane", Phil. Trans. R.
  Soc. Lond. A 244, 312-324 (``MARTIN_MOYCE``).
* ``sand_collapse``: granular column collapse on a rough floor; run-out
  against the planar experimental scaling (``RUNOUT_LAWS``).

Wall placement.  A domain wall acts on the grid nodes of its band (``bound``
nodes), so material at rest against a wall sits one node *into* the band
(``mpm.interior_bounds``: [(bound - 1) dx, (n - bound) dx] from the origin).
The scenes place material flush with that rest position
(``placement="rest"``); ``placement="interior"`` puts it one node further in,
where it first slumps about one cell into every wall it touches (for a liquid
column a small dam break that spoils the hydrostatic pressure; see
``docs/mpm.md``).

Units: SI with the 2D convention of ``mpm``: volumes are areas [m^2],
densities [kg/m^2], stresses and pressures [N/m] (rho = 1000 reads as water
per metre of depth).
"""

from __future__ import annotations

import math
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np

from softmac_jax import mpm

G = 9.8  # gravitational acceleration of every scene [m/s^2]

# Martin & Moyce (1952), Phil. Trans. R. Soc. Lond. A 244, 312-324, Fig. 3:
# surge-front position Z = z/a against T = t sqrt(2 g / a) for a column of base
# a and height n^2 a with n^2 = 2, at two column sizes, as digitised in PySPH's
# dam-break example data (source details in docs/mpm.md).
MARTIN_MOYCE = {
    "n2": 2,
    "a=1.125in": np.array(
        [[0.849, 1.245], [1.212, 1.443], [1.602, 1.884], [2.283, 2.689], [2.950, 3.728],
         [3.598, 4.528], [3.905, 4.999], [4.592, 5.841], [4.961, 6.271], [5.316, 6.717]]
    ),
    "a=2.25in": np.array(
        [[0.832, 1.217], [1.219, 1.474], [1.997, 2.292], [2.547, 2.995], [3.345, 4.134],
         [4.034, 4.944], [4.418, 5.881], [5.091, 6.980], [5.685, 7.945], [6.306, 8.966],
         [6.822, 9.986], [7.439, 10.963], [8.031, 11.977], [8.633, 13.005], [9.237, 13.970]]
    ),
}

# Planar granular column collapse, run-out (L_inf - L0) / L0 = lam_lin a for
# a < a0 and lam_pow a^(2/3) above (a = H0 / L0):
# * Lube, Huppert, Sparks & Freundt (2005), "Collapses of two-dimensional
#   granular columns", Phys. Rev. E 72, 041301: 1.2 a for a < 1.8,
#   1.9 a^(2/3) for a > 2.8 (sand, rice, sugar; quasi-2D channel).
# * Lajeunesse, Monnier & Homsy (2005), "Granular slumping on a horizontal
#   surface", Phys. Fluids 17, 103302: 1.8 a for a < 3, 2.3 a^(2/3) above
#   (glass beads), coefficients as compiled by Lagree, Staron & Popinet (2011),
#   J. Fluid Mech. 686, 378, Sec. 3.1 (read from that secondary compilation,
#   not from the original paper; as compiled, its two branches do not meet at
#   a = 3: 5.4 vs 4.8).
# The two fits bound the published experimental spread in the linear regime.
# (Lube et al. 2004, J. Fluid Mech. 508, 175, is the axisymmetric collapse,
# (r_inf - r0) / r0 = 1.24 a for a < 1.7; not used for these planar scenes.)
RUNOUT_LAWS = {
    "Lube et al. 2005": dict(lam_lin=1.2, a0=1.8, lam_pow=1.9, a1=2.8),
    "Lajeunesse et al. 2005": dict(lam_lin=1.8, a0=3.0, lam_pow=2.3, a1=3.0),
}


def runout_law(name: str, a):
    """Normalised run-out (L_inf - L0) / L0 of the fit ``RUNOUT_LAWS[name]``.

    The linear fit for a <= a0, the power law for a >= a1, NaN in between
    (the fits do not cover the crossover).
    """
    p = RUNOUT_LAWS[name]
    a = np.asarray(a, float)
    out = np.where(a <= p["a0"], p["lam_lin"] * a, np.nan)
    return np.where(a >= p["a1"], p["lam_pow"] * a ** (2.0 / 3.0), out)


# ---------------------------------------------------------------------------
# Helpers
# ---------------------------------------------------------------------------


def zero_crossings(t, u) -> np.ndarray:
    """Times where u(t) changes sign, linearly interpolated.

    Robust to samples that are exactly 0.0 (a float32 displacement can be):
    zeros are skipped and the crossing is interpolated between the nonzero
    samples on either side, so a sign change through an exact zero counts
    once and a touch of zero without a sign change counts not at all.

    Args:
      t: (n,) sample times [s].
      u: (n,) signal.
    Returns:
      (k,) crossing times [s].
    """
    t = np.asarray(t, float)
    u = np.asarray(u, float)
    nz = u != 0.0
    tt, uu = t[nz], u[nz]
    i = np.nonzero(np.signbit(uu[1:]) != np.signbit(uu[:-1]))[0]
    return tt[i] + uu[i] * (tt[i + 1] - tt[i]) / (uu[i] - uu[i + 1])


def _period_from_crossings(tc) -> float:
    """Period from successive zero crossings t_k ~ t0 + k T / 2 (+-s alternating).

    The alternating term absorbs a constant offset of the signal, which moves
    upward and downward crossings in opposite directions; without it the
    straight-line slope over an even number of crossings is biased.
    """
    tc = np.asarray(tc, float)
    k = np.arange(len(tc))
    if len(tc) < 3:
        return float(2.0 * (tc[-1] - tc[0]) / max(len(tc) - 1, 1))
    A = np.stack([np.ones_like(tc), k, (-1.0) ** k], axis=1)
    coef = np.linalg.lstsq(A, tc, rcond=None)[0]
    return float(2.0 * coef[1])


def _lame_from_wave_speed(rho: float, c: float, nu: float = 0.25):
    """E giving a liquid of density rho the wave speed c (lam = rho c^2)."""
    lam = rho * c * c
    return lam * (1 + nu) * (1 - 2 * nu) / nu, nu


def _build(*, n_grid, dx, dt, material, x, vol, walls, wall_friction=0.0, gravity=(0.0, -G), bound=3, dtype=None):
    """Model and undeformed state; x may reach one node into the wall bands
    (the walls' rest position, which ``mpm.make_model`` admits)."""
    n_grid = np.asarray(n_grid)
    lo_ok, hi_ok = mpm.interior_bounds((0.0, 0.0), n_grid, dx, bound)
    tol = 1e-9 * dx
    x = np.clip(x, lo_ok, hi_ok) if np.all((x > lo_ok - tol) & (x < hi_ok + tol)) else x
    model = mpm.make_model(
        dim=2, n_grid=tuple(int(n) for n in n_grid), dx=dx, dt=dt, materials=[material],
        particle_x=x, particle_vol=vol, gravity=list(gravity),
        walls=walls, wall_friction=wall_friction, bound=bound, dtype=dtype,
    )
    return model, mpm.init_state(model, x)


def _rollout_fn(model, n_steps: int, observe):
    return jax.jit(lambda s: mpm.rollout(model, s, n_steps=n_steps, observe=observe))


def _speed_max(s):
    return jnp.max(jnp.sqrt(jnp.sum(s.v * s.v, axis=-1)))


# ---------------------------------------------------------------------------
# 1. Elastic bar
# ---------------------------------------------------------------------------


def elastic_bar(
    n_cells: int = 32,
    *,
    length: float = 1.0,
    height_cells: int = 4,
    E: float = 1e4,
    rho: float = 1e3,
    ppc: int = 2,
    cfl: float = 0.3,
    n_periods: float = 2.2,
    strain: float = 1e-3,
    dtype=None,
) -> dict:
    """First axial mode of a free-free bar (nu = 0, no gravity, no walls touched).

    The bar [0, L] x [0, h] starts undeformed with v_x = v0 cos(pi x / L),
    v0 = strain * c, and the APIC matrices set to the velocity gradient.  The
    mean x-displacement of the left quarter oscillates as sin(2 pi t / T);
    its zero crossings (``zero_crossings``) fall every T/2; a least-squares
    fit t_k = t0 + k T / 2 + s (-1)^k gives the period (s absorbs a constant
    offset of the displacement, which shifts alternate crossings).

    Args:
      n_cells: cells along the bar (dx = length / n_cells).
      length: L [m]; height_cells: bar height in cells.
      E [Pa], rho [kg/m^2]: c = sqrt(E / rho).
      ppc: particles per cell per axis; cfl: c dt / dx.
      n_periods: simulated time in periods; strain: mode amplitude v0 / c.
    Returns:
      dict with period, period_exact = 2 L / c, rel_error = T / T_exact - 1,
      crossings [s], t [s], u [m] (mean displacement of the left quarter),
      dx, dt, n_particles, n_steps.
    """
    dx = length / n_cells
    c = math.sqrt(E / rho)
    margin = 3 + 4  # wall band + free cells: the bar never reaches a wall
    n_grid = (n_cells + 2 * margin, height_cells + 2 * margin)
    lo = np.array([margin * dx, margin * dx])
    x, vol = mpm.sample_box(lo, lo + [length, height_cells * dx], dx, ppc)
    xi = (x[:, 0] - lo[0]) / length
    v0 = strain * c
    v = np.zeros_like(x)
    v[:, 0] = v0 * np.cos(np.pi * xi)
    dt = cfl * dx / c
    model, state = _build(
        n_grid=n_grid, dx=dx, dt=dt, material=dict(kind="elastic", E=E, nu=0.0, rho=rho),
        x=x, vol=vol, walls="slip", gravity=(0.0, 0.0), dtype=dtype,
    )
    C = np.zeros((len(x), 2, 2))
    C[:, 0, 0] = -v0 * np.pi / length * np.sin(np.pi * xi)
    state = state.replace(v=jnp.asarray(v, state.x.dtype), C=jnp.asarray(C, state.x.dtype))

    period_exact = 2.0 * length / c
    n_steps = int(math.ceil(n_periods * period_exact / dt))
    left = jnp.asarray(xi < 0.25)
    x0 = state.x[:, 0]
    n_left = float(np.sum(xi < 0.25))

    def observe(s):
        return jnp.sum(jnp.where(left, s.x[:, 0] - x0, 0.0)) / n_left

    _, u = _rollout_fn(model, n_steps, observe)(state)
    u = np.asarray(u)
    t = dt * np.arange(1, n_steps + 1)
    tc = zero_crossings(t, u)
    if len(tc) < 3:
        raise RuntimeError(f"elastic_bar: only {len(tc)} zero crossings in {n_periods} periods (need 3)")
    period = _period_from_crossings(tc)
    return dict(
        n_cells=n_cells, dx=dx, dt=dt, length=length, wave_speed=c, n_particles=len(x), n_steps=n_steps,
        period=float(period), period_exact=period_exact, rel_error=float(period / period_exact - 1.0),
        crossings=tc, t=t, u=u, dtype=str(state.x.dtype),
    )


# ---------------------------------------------------------------------------
# 2. Hydrostatic column
# ---------------------------------------------------------------------------


def hydrostatic_column(
    *,
    width_cells: int = 8,
    height_cells: int = 16,
    dx: float = 0.0125,
    c: float = 20.0,
    rho: float = 1e3,
    viscosity: float = 50.0,
    ppc: int = 2,
    cfl: float = 0.4,
    t_settle: float = 2.0,
    t_average: float = 0.25,
    walls="slip",
    placement: str = "rest",
    dtype=None,
) -> dict:
    """Liquid column settling from rest (unstressed, J = 1) in a box.

    The column fills the box between the side walls and stands on the floor,
    flush with the walls' rest position (``placement="rest"``) or with the
    validator's interior (``"interior"``), symmetric about the box centre;
    ``"one-sided"``: the left edge at the interior (one node away from the
    band), the right edge and the floor at rest.
    The viscosity damps the acoustic mode (the stress it adds vanishes at
    rest).  After ``t_settle`` the pressure p = -tr(tau) / (d J) of every
    particle, tau from ``mpm.constitutive``, is averaged over ``t_average``
    (several acoustic periods 4 H / c) and over each depth row.

    A depth row is a cell row of the initial particle lattice (``ppc``
    particle rows).  The particle pressure carries sub-cell alternating
    modes that the grid does not see (null space of the quadratic B-spline
    transfer with ppc^2 particles per node; sizes in docs/mpm.md); cell-row
    means cancel them.  Its reference is the mean of
    rho g (H - y) over its particles in the initial configuration (H the block
    top), i.e. the weight of liquid above per unit width, so the
    compressibility (g H / c^2) does not enter.  Rows whose
    particles lie in the floor's wall band are reported but flagged
    (``in_band``): their stress acts mostly on clamped band nodes, so
    equilibrium does not fix it.

    Returns:
      dict with rows (list of dicts: y0, depth (fraction of H from the top),
      p, p_ref, rel_error, rel_error_interior (side-band particles excluded),
      y, p_ref_euler, rel_error_euler, in_band), vmax_settled (max particle
      speed over the averaging window), vmax_history, t_history, H, dt, ...
    """
    b = 3
    sides = {"rest": ("rest",) * 3, "interior": ("interior",) * 3, "one-sided": ("interior", "rest", "rest")}
    if placement not in sides:
        raise ValueError(f"placement: one of {sorted(sides)}, got {placement!r}")
    left, right, floor = sides[placement]
    off = {"rest": b - 1, "interior": b}
    E, nu = _lame_from_wave_speed(rho, c)
    # a right boundary at rest sits at (nx - b) dx, one at the interior at the
    # last interior node (nx - 1 - b) dx; both at (off_left + W) dx.
    nx = off[left] + width_cells + (b if right == "rest" else b + 1)
    ny = off[floor] + height_cells + 4 + b + 1
    lo = np.array([off[left] * dx, off[floor] * dx])
    hi = lo + np.array([width_cells * dx, height_cells * dx])
    x, vol = mpm.sample_box(lo, hi, dx, ppc)
    dt = cfl * dx / c
    model, state = _build(
        n_grid=(nx, ny), dx=dx, dt=dt, x=x, vol=vol, walls=walls, dtype=dtype,
        material=dict(kind="liquid", E=E, nu=nu, rho=rho, viscosity=viscosity),
    )
    n_avg = int(round(t_average / dt))
    n_chunks = int(round(t_settle / t_average))

    def observe(s):
        _, tau = mpm.constitutive(model, s.F, s.C)
        J = jnp.linalg.det(s.F)
        return _speed_max(s), -jnp.trace(tau, axis1=-2, axis2=-1) / (2.0 * J)

    run = _rollout_fn(model, n_avg, observe)
    vhist = []
    for _ in range(n_chunks + 1):
        state, (vmax, p) = run(state)
        vhist.append(np.asarray(vmax))
    p_mean = np.asarray(jnp.mean(p, axis=0))
    vmax_settled = float(np.max(vhist[-1]))
    vhist = np.concatenate(vhist)

    xs = np.asarray(state.x)
    h = dx / ppc
    H = hi[1]
    y0 = x[:, 1]
    lattice_row = np.round((y0 - lo[1]) / h - 0.5).astype(int)
    top = lattice_row == lattice_row.max()
    H_surf = float(np.mean(xs[top, 1]) + 0.5 * h)  # current surface: top particle row + h/2
    row_id = lattice_row // ppc  # depth rows are cell rows (ppc particle rows each)
    side_in = (x[:, 0] >= b * dx) & (x[:, 0] <= (nx - 1 - b) * dx)
    rows = []
    for r in range(row_id.max() + 1):
        m = row_id == r
        yr0 = float(np.mean(y0[m]))
        p_ref = rho * G * (H - yr0)
        pr = float(np.mean(p_mean[m]))
        pi = float(np.mean(p_mean[m & side_in]))
        yr = float(np.mean(xs[m, 1]))
        p_eu = rho * G * (H_surf - yr)
        rows.append(dict(
            y0=yr0, depth=(H - yr0) / (H - lo[1]), p=pr, p_ref=p_ref, rel_error=pr / p_ref - 1.0,
            rel_error_interior=pi / p_ref - 1.0, y=yr, p_ref_euler=p_eu, rel_error_euler=pr / p_eu - 1.0,
            in_band=bool(yr0 < b * dx),
        ))
    return dict(
        rows=rows, vmax_settled=vmax_settled, vmax_history=vhist, t_history=dt * np.arange(1, len(vhist) + 1),
        H=H, H_surface=H_surf, floor=float(lo[1]), dx=dx, dt=dt, wave_speed=c, viscosity=viscosity,
        compressibility=G * (H - lo[1]) / c**2, n_particles=len(x), n_steps=n_avg * (n_chunks + 1),
        placement=placement, x_range=(float(xs[:, 0].min()), float(xs[:, 0].max())), y_min=float(xs[:, 1].min()),
    )


# ---------------------------------------------------------------------------
# 3. Dam break
# ---------------------------------------------------------------------------


def dam_break(
    *,
    a_cells: int = 16,
    n2: int = 1,
    H0: float = 0.1,
    c: Optional[float] = None,
    rho: float = 1e3,
    ppc: int = 2,
    cfl: float = 0.4,
    t_star_end: float = 3.0,
    length: Optional[float] = None,
    dtype=None,
) -> dict:
    """Collapse of a liquid column (base a, height H0 = n2 a) on a dry floor.

    Inviscid weakly compressible liquid (Mach 0.1 at the Ritter front speed
    by default: c = 20 sqrt(g H0)), slip (frictionless) walls, the column
    flush with the left wall's and the floor's rest position.  The front is
    the rightmost particle plus half a particle spacing, measured from the
    wall's rest position.

    Returns:
      dict with t [s], t_star = t sqrt(g / H0), T_mm = t sqrt(2 g / a) (Martin
      & Moyce's time), Z = z / a (front), Z_ritter = 1 + 2 n2 t_star,
      front_speed_ratio (least-squares slope of z over T* in [2, 3] divided by
      2 sqrt(g H0)), lag_t1 = 1 - Z / Z_ritter at T* = 1 (position lag),
      lag_t1_displacement = 1 - (Z - 1) / (Z_ritter - 1) at T* = 1, ...
    """
    b = 3
    off = b - 1
    dx = H0 / (a_cells * n2)
    a = a_cells * dx
    if c is None:
        c = 20.0 * math.sqrt(G * H0)
    if length is None:
        length = 1.0 + 2.0 * n2 * t_star_end + 1.0  # Ritter's front at t_star_end, plus a column
    E, nu = _lame_from_wave_speed(rho, c)
    nx = off + int(math.ceil(length * a_cells)) + b + 1
    ny = off + a_cells * n2 + 4 + b + 1
    lo = np.array([off * dx, off * dx])
    x, vol = mpm.sample_box(lo, lo + [a, H0], dx, ppc)
    dt = cfl * dx / c
    model, state = _build(
        n_grid=(nx, ny), dx=dx, dt=dt, x=x, vol=vol, walls="slip", dtype=dtype,
        material=dict(kind="liquid", E=E, nu=nu, rho=rho, viscosity=0.0),
    )
    t_ref = math.sqrt(H0 / G)
    n_steps = int(math.ceil(t_star_end * t_ref / dt))
    state, xf = _rollout_fn(model, n_steps, lambda s: jnp.max(s.x[:, 0]))(state)
    t = dt * np.arange(1, n_steps + 1)
    z = np.asarray(xf) + 0.5 * dx / ppc - lo[0]
    t_star = t / t_ref
    Z = z / a
    win = (t_star >= 2.0) & (t_star <= 3.0)
    speed = np.polyfit(t[win], z[win], 1)[0] if np.any(win) else float("nan")
    i1 = min(int(np.searchsorted(t_star, 1.0)), len(t) - 1)
    Z_r = 1.0 + 2.0 * n2 * t_star
    health = mpm.check_state(model, state)
    return dict(
        a=a, H0=H0, n2=n2, a_cells=a_cells, dx=dx, dt=dt, wave_speed=c, n_particles=len(x), n_steps=n_steps,
        t=t, t_star=t_star, T_mm=t * math.sqrt(2 * G / a), Z=Z, Z_ritter=Z_r,
        front_speed=float(speed), ritter_speed=2.0 * math.sqrt(G * H0),
        front_speed_ratio=float(speed / (2.0 * math.sqrt(G * H0))),
        lag_t1=float(1.0 - Z[i1] / Z_r[i1]), lag_t1_displacement=float(1.0 - (Z[i1] - 1.0) / (Z_r[i1] - 1.0)),
        finite=health["finite"],
        front_max=float(np.max(z)), domain_length=(nx - b - off) * dx,
    )


def martin_moyce_compare(result: dict) -> dict:
    """Z of a ``dam_break`` result at the Martin & Moyce (n^2 = 2) sample times.

    Returns {series: dict(T, Z_exp, Z_mpm, rel)} for the times the run covers.
    """
    if result["n2"] != MARTIN_MOYCE["n2"]:
        raise ValueError(f"martin_moyce_compare: needs an n2={MARTIN_MOYCE['n2']} column, got {result['n2']}")
    out = {}
    for k, data in MARTIN_MOYCE.items():
        if k == "n2":
            continue
        T, Ze = data[:, 0], data[:, 1]
        keep = T <= result["T_mm"][-1]
        Zm = np.interp(T[keep], result["T_mm"], result["Z"])
        out[k] = dict(T=T[keep], Z_exp=Ze[keep], Z_mpm=Zm, rel=Zm / Ze[keep] - 1.0)
    return out


# ---------------------------------------------------------------------------
# 4. Sand column collapse
# ---------------------------------------------------------------------------


def sand_collapse(
    *,
    aspect: float = 1.0,
    L_cells: int = 16,
    L0: float = 0.1,
    E: float = 2e5,
    nu: float = 0.3,
    rho: float = 1600.0,
    friction_angle: float = 30.0,
    floor: str = "friction",
    wall_friction: Optional[float] = None,
    ppc: int = 2,
    cfl: float = 0.4,
    rest_speed: float = 1e-2,
    t_max: Optional[float] = None,
    dtype=None,
) -> dict:
    """Planar collapse of a sand column (length L0, height aspect L0) against a wall.

    Drucker-Prager sand (no cohesion) released from rest, unstressed, against
    a slip back wall (a symmetry plane) on a floor with Coulomb friction
    (default coefficient tan(friction_angle), a rough base).  The run stops
    once the maximum particle speed over a chunk of sqrt(H0 / g) stays below
    ``rest_speed`` (or at ``t_max``, default 20 sqrt(H0 / g)).

    Returns:
      dict with runout = (L_inf - L0) / L0, height = H_inf / L0, at_rest,
      t_rest [s], vmax_history (per chunk), x_final (n, 2) [m] relative to
      the walls' rest position, finite, law values at this aspect, ...
    """
    b = 3
    off = b - 1
    dx = L0 / L_cells
    H0 = aspect * L0
    H_cells = int(round(H0 / dx))
    H0 = H_cells * dx
    if wall_friction is None:
        wall_friction = math.tan(math.radians(friction_angle))
    length = 2.0 + 2.0 * max(float(runout_law("Lajeunesse et al. 2005", aspect)), 1.0)
    nx = off + int(math.ceil(length * L_cells)) + b + 1
    ny = off + H_cells + 3 + b + 1
    lo = np.array([off * dx, off * dx])
    x, vol = mpm.sample_box(lo, lo + [L0, H0], dx, ppc)
    c = mpm.wave_speed(mpm.Material.SAND, E, nu, rho)
    dt = cfl * dx / c
    model, state = _build(
        n_grid=(nx, ny), dx=dx, dt=dt, x=x, vol=vol, walls=["slip", "slip", floor, "slip"],
        wall_friction=wall_friction, dtype=dtype,
        material=dict(kind="sand", E=E, nu=nu, rho=rho, friction_angle=friction_angle),
    )
    t_ref = math.sqrt(H0 / G)
    if t_max is None:
        t_max = 20.0 * t_ref
    n_chunk = int(math.ceil(t_ref / dt))
    run = _rollout_fn(model, n_chunk, _speed_max)
    vhist, t, at_rest = [], 0.0, False
    while t < t_max:
        state, vmax = run(state)
        t += n_chunk * dt
        vhist.append(float(np.max(vmax)))
        if len(vhist) >= 3 and vhist[-1] < rest_speed:
            at_rest = True
            break
    xs = np.asarray(state.x) - lo
    h = dx / ppc
    L_inf = float(xs[:, 0].max() + 0.5 * h)
    H_inf = float(xs[:, 1].max() + 0.5 * h)
    health = mpm.check_state(model, state)
    return dict(
        aspect=aspect, L0=L0, H0=H0, L_cells=L_cells, dx=dx, dt=dt, wave_speed=c, n_particles=len(x),
        n_steps=n_chunk * len(vhist), friction_angle=friction_angle, wall_friction=wall_friction, floor=floor,
        runout=(L_inf - L0) / L0, height=H_inf / L0, at_rest=at_rest, t_rest=t, vmax_history=np.asarray(vhist),
        x_final=xs, finite=health["finite"],
        laws={k: float(runout_law(k, aspect)) for k in RUNOUT_LAWS},
    )
