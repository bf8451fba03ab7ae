"""Bad input found by trying the builders and steps as a new user would (issue 16).

Each case must raise a ``ValueError`` that names the offending field, at model build
(host-side checks) or at trace time (shape checks: ``jax.eval_shape``, nothing is
compiled).  The cases the issue lists (negative / NaN wall friction, NaN viscosity,
NaN alpha or stiffness, particle groups below -1, an action on a model without
control groups, a state of another model) are in ``test_mpm.py::test_bad_input_raises``,
``test_mpm.py::test_bad_state_and_action_shapes`` and ``test_contact.py``; these are
the further gaps, each of which was accepted silently before (a NaN volume or
velocity, an infinite dt, a fractional iteration count truncated, a 3D collider
failing with a broadcasting error deep inside a 2D step, a NaN ground height).
"""

from __future__ import annotations

import numpy as np
import pytest

import jax
import jax.numpy as jnp

from softmac_jax import cloth, contact, mesh, mpm, sdf

X, VOL = mpm.sample_box((0.4, 0.4), (0.6, 0.6), 1 / 16, 2)
N = len(X)


def _mpm_kwargs(**over):
    kw = dict(dim=2, n_grid=16, dt=1e-3, materials=[dict(kind="elastic", E=1e3)], particle_x=X, particle_vol=VOL)
    kw.update(over)
    return kw


MPM_MODEL_CASES = {
    "vol_nan": (dict(particle_vol=np.nan), "particle_vol: contains NaN"),
    "vol_inf_one": (dict(particle_vol=np.r_[np.full(N - 1, 1e-3), np.inf]), "particle_vol: contains NaN or inf"),
    "v_nan": (dict(particle_v=np.full((N, 2), np.nan)), "particle_v: contains NaN"),
    "v_inf_one": (dict(particle_v=np.where(np.arange(N)[:, None] == N - 1, np.inf, np.zeros((N, 2)))),
                  "particle_v: contains NaN or inf"),
    "dt_inf": (dict(dt=np.inf), "dt: must be finite"),
    "dt_nan": (dict(dt=np.nan), "dt: must be finite"),
    "domain_size_inf": (dict(domain_size=np.inf), "dx: must be finite"),
    "domain_lo_nan": (dict(domain_lo=(np.nan, 0.0)), "domain_lo: must be finite"),
}


@pytest.mark.parametrize("case", list(MPM_MODEL_CASES))
def test_mpm_make_model_rejects(case):
    over, match = MPM_MODEL_CASES[case]
    with pytest.raises(ValueError, match=match):
        mpm.make_model(**_mpm_kwargs(**over))


def test_mpm_init_state_rejects_non_finite_and_bad_rank():
    model = mpm.make_model(**_mpm_kwargs())
    bad_x = np.array(X)
    bad_x[3, 1] = np.nan
    with pytest.raises(ValueError, match="x: contains NaN or inf"):
        mpm.init_state(model, bad_x)
    with pytest.raises(ValueError, match="v: contains NaN or inf"):
        mpm.init_state(model, X, np.full((N, 2), np.inf))
    with pytest.raises(ValueError, match="x: expected shape"):
        mpm.init_state(model, np.ravel(X))
    # traced inputs are not checked (no host round trip under jit / grad): tracing succeeds
    out = jax.eval_shape(lambda x: mpm.init_state(model, x).F, jnp.asarray(X))
    assert out.shape == (N, 2, 2)
    assert np.array_equal(np.asarray(mpm.init_state(model, X).x), np.asarray(X, np.asarray(model.dt).dtype))


@pytest.mark.parametrize("iterations", [2.5, True, "2"])
def test_contact_config_rejects_a_non_integer_iteration_count(iterations):
    with pytest.raises(ValueError, match="iterations: must be an int"):
        contact.ContactConfig.create("forecast", iterations=iterations)


def test_contact_step_rejects_a_collider_of_another_dimension():
    model = mpm.make_model(**_mpm_kwargs())
    s = mpm.init_state(model, X)
    cfg = contact.ContactConfig.create("forecast")
    plane2, plane3 = (sdf.Collider.create(sdf.half_space(d), friction=0.1) for d in (2, 3))
    at2, at3 = sdf.ColliderState.create(jnp.asarray([0.5, 0.2])), sdf.ColliderState.create(jnp.asarray([0.5, 0.2, 0.5]))
    with pytest.raises(ValueError, match=r"colliders\[1\]: a 3D collider in a 2D scene"):
        jax.eval_shape(lambda st: contact.step(model, st, (plane2, plane3), (at2, at3), cfg), s)
    with pytest.raises(ValueError, match=r"cstates\[0\]\.position: expected shape \(2,\)"):
        jax.eval_shape(lambda st: contact.step(model, st, (plane2,), (at3,), cfg), s)
    out, (w,) = jax.eval_shape(lambda st: contact.step(model, st, (plane2,), (at2,), cfg), s)
    assert out.x.shape == (N, 2) and w.shape == (3,)


def _cloth(**over):
    kw = dict(k_stretch=10.0, k_bend=1e-4, density=0.1)
    kw.update(over)
    return cloth.make_model(mesh.grid(4, 4, (0.2, 0.2), plane="xz"), **kw)


CLOTH_CASES = {
    "ground_height_nan": (dict(ground_height=np.nan), "ground_height: must be finite"),
    "ground_height_inf": (dict(ground_height=-np.inf), "ground_height: must be finite"),
    "tol_nan": (dict(solver=cloth.SolverConfig(tol=np.nan)), r"solver\.tol: must be finite and >= 0"),
    "tol_negative": (dict(solver=cloth.SolverConfig(tol=-1.0)), r"solver\.tol"),
    "cg_rtol_negative": (dict(solver=cloth.SolverConfig(cg_rtol=-1e-3)), r"solver\.cg_rtol"),
    "adjoint_rtol_nan": (dict(solver=cloth.SolverConfig(adjoint_rtol=np.nan)), r"solver\.adjoint_rtol"),
    "n_cg_adjoint_zero": (dict(solver=cloth.SolverConfig(n_cg_adjoint=0)), r"solver\.n_cg_adjoint"),
}


@pytest.mark.parametrize("case", list(CLOTH_CASES))
def test_cloth_make_model_rejects(case):
    over, match = CLOTH_CASES[case]
    with pytest.raises(ValueError, match=match):
        _cloth(**over)


def test_valid_inputs_still_build():
    """The checks leave valid edge values alone: tolerance 0 (fixed iteration counts), a
    ground at any finite height, an iteration count given as a numpy integer."""
    assert _cloth(ground_height=-1.0, solver=cloth.SolverConfig(tol=0.0, cg_rtol=0.0)).ground
    assert contact.ContactConfig.create("forecast", iterations=np.int64(3)).iterations == 3
    assert mpm.make_model(**_mpm_kwargs(particle_v=np.zeros((N, 2)), domain_lo=(0.0, 0.0))).n_particles == N


# --- sdf colliders and the articulated builder (added after the audit's "still accepted" list)

@pytest.mark.parametrize("field,value", [("friction", np.nan), ("softness", np.nan), ("d_hat", np.inf),
                                         ("friction", -0.1)])
def test_sdf_collider_rejects_non_finite_or_negative(field, value):
    kw = dict(friction=0.3, d_hat=5e-3, softness=666.0) | {field: value}
    with pytest.raises(ValueError, match=field):
        sdf.Collider.create(sdf.sphere(0.1), **kw)


def test_sdf_collider_state_rejects_a_non_finite_position():
    with pytest.raises(ValueError, match="position"):
        sdf.ColliderState.create(jnp.array([0.5, np.nan, 0.5]))


@pytest.mark.parametrize("kw", [dict(dt=np.nan), dict(dt=0.0), dict(dt=np.inf), dict(gravity=(0.0, np.nan, 0.0))],
                         ids=["dt-nan", "dt-zero", "dt-inf", "gravity-nan"])
def test_articulated_build_rejects_bad_dt_and_gravity(kw):
    from softmac_jax import articulated_build as ab

    body = ab.BodySpec(name="b", mass=1.0, inertia=(0.1, 0.1, 0.1), joints=[ab.JointSpec(type="hinge")])
    with pytest.raises(ValueError, match=next(iter(kw))):
        ab.build_model([body], **kw)


def test_apply_params_rejects_concrete_nan_and_inf():
    """mpm, contact, cloth and articulated ``apply_params`` name a concrete non-finite leaf;
    inside ``jit`` (traced leaves) nothing is checked."""
    from softmac_jax import articulated as art
    from softmac_jax import articulated_build as ab

    model = mpm.make_model(**_mpm_kwargs())
    p = mpm.get_params(model)
    with pytest.raises(ValueError, match=r"params\.materials\.E"):
        mpm.apply_params(model, p.replace(materials=p.materials.replace(E=p.materials.E * np.nan)))
    with pytest.raises(ValueError, match=r"params\.dt"):
        mpm.apply_params(model, p.replace(dt=jnp.asarray(np.inf)))
    jax.eval_shape(lambda q: mpm.apply_params(model, q).dt, p)  # traced: no check, no error
    cols = (sdf.Collider.create(sdf.sphere(0.1, dim=2), friction=0.3),)
    cp = contact.get_params(cols, contact.ContactConfig.create())
    with pytest.raises(ValueError, match=r"params\.alpha"):
        contact.apply_params(cols, contact.ContactConfig.create(), cp.replace(alpha=jnp.asarray(np.nan)))
    cm = cloth.make_model(mesh.grid(3, 3, size=(0.1, 0.1), plane="xz"), k_stretch=10.0, k_bend=1e-3, density=0.2,
                          dt=1e-3)
    clp = cloth.get_params(cm)
    with pytest.raises(ValueError, match=r"params\.k_stretch"):
        cloth.apply_params(cm, clp.replace(k_stretch=clp.k_stretch * np.nan))
    am = ab.build_model([ab.BodySpec(name="b", mass=1.0, inertia=(0.1, 0.1, 0.1), joints=[ab.JointSpec()])])
    ap = art.get_params(am)
    with pytest.raises(ValueError, match=r"params\.dt"):
        art.apply_params(am, ap.replace(dt=ap.dt * np.inf))
