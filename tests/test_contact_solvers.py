"""The FORECAST correction's other solvers (``solver="cg"``, several descent iterations,
``normalize=False``) and ``reapply_walls=False``: each lowers the eq. 4 objective, CG and
repeated descent monotonically in the iteration count, and the collider's reaction equals
minus the particles' momentum change (gravity off, walls not reached).  2D, float64."""
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from softmac_jax import contact, mpm, sdf

MOMENTUM_RTOL = 1e-10


@functools.lru_cache(maxsize=None)
def _scene():
    """A liquid block moving down onto a static box whose top is inside its lowest layer."""
    x, vol = mpm.sample_box((0.35, 0.30), (0.60, 0.45), 1.0 / 16, 2)
    model = mpm.make_model(dim=2, n_grid=16, dt=2e-4, materials=[dict(kind="liquid", E=2e3, nu=0.3, rho=1e3)],
                           particle_x=x, particle_vol=vol, gravity=(0.0, 0.0))
    rng = np.random.default_rng(0)
    v = jnp.asarray(rng.normal(scale=0.1, size=x.shape) + np.array([0.2, -1.0]))
    s = mpm.init_state(model, x, v)
    col = sdf.Collider.create(sdf.box(np.array([0.15, 0.1])), friction=0.3)
    cs = sdf.ColliderState.create(jnp.array([0.47, 0.21]), jnp.array([0.1]))
    return model, s, col, cs


def _run(**kw):
    model, s, col, cs = _scene()
    cfg = contact.ContactConfig.create("forecast", band_capacity=0.0, diagnostics=True, **kw)
    s1, (w,), aux = jax.jit(lambda st: contact.step_with_info(model, st, (col,), (cs,), cfg))(s)
    dp = mpm.momentum(model, s1) - mpm.momentum(model, s)
    return dict(before=float(aux["eq4_before"]), after=float(aux["eq4_after"]), force=np.asarray(w[:2]),
                dp=np.asarray(dp), dt=float(model.dt))


CASES = [dict(solver="cg", iterations=k) for k in (1, 3, 8)] + [dict(iterations=k) for k in (2, 4)] + [
    dict(iterations=3, normalize=False, alpha=0.2), dict(reapply_walls=False)]


@pytest.fixture(scope="module")
def runs():
    return {tuple(sorted(c.items())): _run(**c) for c in CASES + [dict()]}


@pytest.mark.parametrize("case", CASES, ids=lambda c: ",".join(f"{k}={v}" for k, v in c.items()))
def test_objective_lowered_and_momentum_balanced(runs, case):
    r = runs[tuple(sorted(case.items()))]
    assert r["before"] > 1e-6  # particles in the band, approaching
    # a descent: the paper's unnormalised step (alpha 0.2) lowers it least (to 0.57 here)
    assert r["after"] < (0.7 if case.get("normalize") is False else 0.4) * r["before"], r
    # the reaction (force on the box, [N]) is minus the particles' momentum change per dt
    np.testing.assert_allclose(r["force"] * r["dt"], -r["dp"], rtol=MOMENTUM_RTOL,
                               atol=MOMENTUM_RTOL * np.abs(r["dp"]).max())


def test_more_iterations_lower_the_objective_further(runs):
    cg = [runs[tuple(sorted(dict(solver="cg", iterations=k).items()))]["after"] for k in (1, 3, 8)]
    gd = [runs[tuple(sorted(d.items()))]["after"] for d in (dict(), dict(iterations=2), dict(iterations=4))]
    assert cg[0] > cg[1] > cg[2], cg
    assert gd[0] > gd[1] > gd[2], gd
    assert cg[2] <= gd[2], (cg, gd)  # CG's 8 iterations beat 4 descent steps


def test_reapply_walls_off_equals_on_away_from_the_walls(runs):
    """The block and box are 5 cells from every wall: re-applying the walls changes nothing."""
    on, off = runs[()], runs[(("reapply_walls", False),)]
    np.testing.assert_allclose(off["dp"], on["dp"], rtol=1e-13, atol=1e-15)
