"""Physics validation of the MLS-MPM against analytic solutions and published data.

Reduced-resolution versions of the cases in ``softmac_jax.validation`` (2D,
float64 unless stated); ``benchmarks/mpm_validation.py`` runs the finer,
longer versions and writes the plots.  Each scene is compiled and run once
per module (fixtures) and shared by the assertions on it.

Material is placed flush with the walls' rest position, one node into the
wall band (see the ``validation`` module docstring): a liquid column placed at
the validator's interior instead slumps one cell into each wall and keeps
+-20 % row-to-row pressure noise (measured in the benchmark).
"""

import jax.numpy as jnp
import numpy as np
import pytest

from softmac_jax import validation as V

# --- elastic bar -------------------------------------------------------------
# Issue figure: period within 1 % of 2L/c at >= 32 cells.  Measured (float64):
# 0.40 % at 16 cells, 0.103 % at 32, 0.026 % at 64 (second order).
BAR_PERIOD_RTOL = 0.01
# Issue figure: the error at least halves when dx halves (measured: /3.9).
BAR_REFINEMENT_FACTOR = 2.0

# --- hydrostatic column --------------------------------------------------------
# Issue figures.  Measured at 8 x 16 cells: worst row -1.65 % (the row just
# above the floor band), all others within 0.3 %; settled speed 3.3e-3 m/s
# (16 x 32 cells: -1.71 %, 3.8e-3 m/s).
HYDRO_PRESSURE_RTOL = 0.02
HYDRO_TOP_FRACTION = 0.2  # rows in the top fifth of the column are not checked
HYDRO_SETTLED_SPEED = 1e-2  # [m/s]

# --- dam break -----------------------------------------------------------------
# Issue figure: front speed over T* = t sqrt(g/H0) in [2, 3] within 15 % of
# Ritter's 2 sqrt(g H0).  Measured, square column: -3.5 / -4.8 / -3.6 % at
# 8 / 16 / 32 cells per column width.
DAM_FRONT_SPEED_RTOL = 0.15
# Martin & Moyce (1952), n^2 = 2 column (``validation.MARTIN_MOYCE``): the
# inviscid MPM front (no gate-opening time, no surface tension) runs ahead of
# the experiments.  Measured at 8 cells per column width: +11 to +12 % on
# average over each series, +20 % at most; the two experimental series (two
# column sizes) differ from each other by up to 10 %.
DAM_MM_MEAN_RTOL = 0.20
DAM_MM_MAX_RTOL = 0.25

# --- sand column collapse --------------------------------------------------------
# Published band of the normalised run-out (L_inf - L0) / L0 in the linear
# regime (a < 1.8): between the fits of Lube et al. 2005 (1.2 a) and
# Lajeunesse et al. 2005 (1.8 a); see ``validation.RUNOUT_LAWS``.  Measured
# (tested): a = 1 at 16 cells per column length: 1.49 a; a = 0.5 at 24: 1.42 a.  The run-out is not
# grid-converged (rate-independent Drucker-Prager flow): 1.26 / 1.49 / 1.72 /
# 1.93 / 2.23 at 8 / 16 / 24 / 32 / 48 cells; a = 0.5: 1.19 a / 1.42 a / 1.50 a
# at 16 / 24 / 32 cells (benchmarks/mpm_validation.py).
SAND_RUNOUT_BAND = (V.RUNOUT_LAWS["Lube et al. 2005"]["lam_lin"], V.RUNOUT_LAWS["Lajeunesse et al. 2005"]["lam_lin"])
SAND_REST_SPEED = 1e-2  # [m/s] max particle speed over one sqrt(H0/g) at rest


# ---------------------------------------------------------------------------
# Elastic bar
# ---------------------------------------------------------------------------


def test_zero_crossings_exact_zeros():
    t = np.arange(7.0)
    # a sign change through an exact zero counts once, at the zero
    np.testing.assert_allclose(V.zero_crossings(t[:5], [1.0, 0.0, -1.0, 0.0, 1.0]), [1.0, 3.0])
    # touching zero without changing sign is no crossing
    assert len(V.zero_crossings(t[:3], [1.0, 0.0, 1.0])) == 0
    # several exact zeros in a row: one crossing, interpolated across them
    np.testing.assert_allclose(V.zero_crossings(t[:4], [1.0, 0.0, 0.0, -1.0]), [1.5])
    # float32 signals, negative zero included
    u = np.array([2.0, -0.0, -2.0, 1.0], np.float32)
    np.testing.assert_allclose(V.zero_crossings(t[:4], u), [1.0, 2 + 2 / 3])


@pytest.fixture(scope="module")
def bars():
    return {n: V.elastic_bar(n) for n in (32, 64)}


def test_elastic_bar_period(bars):
    for n, r in bars.items():
        assert abs(r["rel_error"]) < BAR_PERIOD_RTOL, (n, r["rel_error"])


def test_elastic_bar_refinement(bars):
    e32, e64 = abs(bars[32]["rel_error"]), abs(bars[64]["rel_error"])
    assert e64 <= e32 / BAR_REFINEMENT_FACTOR, (e32, e64)


def test_elastic_bar_float32():
    r = V.elastic_bar(32, dtype=jnp.float32)
    assert r["dtype"] == "float32"
    assert r["u"].dtype == np.float32
    assert len(r["crossings"]) >= 3
    assert abs(r["rel_error"]) < BAR_PERIOD_RTOL, r["rel_error"]


# ---------------------------------------------------------------------------
# Hydrostatic column
# ---------------------------------------------------------------------------


@pytest.fixture(scope="module")
def hydro():
    return V.hydrostatic_column()


def test_hydrostatic_pressure_profile(hydro):
    rows = [r for r in hydro["rows"] if r["depth"] >= HYDRO_TOP_FRACTION and not r["in_band"]]
    assert len(rows) >= 10
    err = np.array([r["rel_error"] for r in rows])
    assert np.max(np.abs(err)) < HYDRO_PRESSURE_RTOL, err
    # the same against the current surface and row heights (compressibility
    # g H / c^2 = 0.5 % is below the tolerance)
    err_eu = np.array([r["rel_error_euler"] for r in rows])
    assert np.max(np.abs(err_eu)) < HYDRO_PRESSURE_RTOL, err_eu


def test_hydrostatic_settled(hydro):
    assert hydro["vmax_settled"] < HYDRO_SETTLED_SPEED
    # the column stays where it was placed (no slump into the wall bands)
    dx = hydro["dx"]
    assert hydro["y_min"] > hydro["floor"] - 0.1 * dx


# ---------------------------------------------------------------------------
# Dam break
# ---------------------------------------------------------------------------


@pytest.fixture(scope="module")
def dam():
    return V.dam_break(a_cells=16, n2=1)


def test_dam_break_front_speed(dam):
    assert dam["finite"]
    assert abs(dam["front_speed_ratio"] - 1.0) < DAM_FRONT_SPEED_RTOL, dam["front_speed_ratio"]


def test_dam_break_early_lag(dam):
    # the column must first accelerate: the front trails Ritter early on, and
    # never leads it
    assert dam["lag_t1"] > 0.1
    assert np.all(dam["Z"] <= dam["Z_ritter"] + 0.5 * dam["dx"] / dam["a"])
    assert dam["front_max"] < dam["domain_length"]  # the front never reached the far wall


def test_dam_break_martin_moyce():
    r = V.dam_break(a_cells=8, n2=2)
    cmp = V.martin_moyce_compare(r)
    assert set(cmp) == {"a=1.125in", "a=2.25in"}
    for name, c in cmp.items():
        assert len(c["T"]) >= 6, name
        assert abs(np.mean(c["rel"])) < DAM_MM_MEAN_RTOL, (name, c["rel"])
        assert np.max(np.abs(c["rel"])) < DAM_MM_MAX_RTOL, (name, c["rel"])


# ---------------------------------------------------------------------------
# Sand column collapse
# ---------------------------------------------------------------------------


# (aspect, cells along the column length): the column is >= 12 cells tall
# (a = 0.5 at 16 cells, 8 cells tall, gives 1.19 a, just below the band).
@pytest.fixture(scope="module", params=[(1.0, 16), (0.5, 24)], ids=lambda p: f"a={p[0]}")
def sand(request):
    aspect, n = request.param
    return V.sand_collapse(aspect=aspect, L_cells=n)


def test_sand_collapse_stable(sand):
    assert sand["finite"]
    assert sand["at_rest"], sand["vmax_history"]
    assert sand["vmax_history"][-1] < SAND_REST_SPEED
    # the deposit is lower than the column and spread along the floor
    assert sand["height"] < sand["aspect"]
    assert np.all(sand["x_final"][:, 1] > -sand["dx"])


def test_sand_collapse_runout_regression_pin(sand):
    """A regression pin, not a validation: the run-out is not grid-converged (it grows
    1.26 a -> 2.23 a from 8 to 48 cells per column length, see SAND_RUNOUT_BAND's
    comment), so lying in the published band at this resolution says the flow did not
    change, not that it is right."""
    a = sand["aspect"]
    lo, hi = SAND_RUNOUT_BAND
    assert lo * a <= sand["runout"] <= hi * a, (sand["runout"], lo * a, hi * a)
