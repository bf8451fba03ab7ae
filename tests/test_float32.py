"""The float32 mode users get: JAX's default precision, x64 off (issue 16).

The suite enables x64 for the whole pytest run (``conftest.py``), so the configuration
users get by default never ran there: x64 off, every model built without a ``dtype``
argument (so at JAX's default float32), integer defaults int32 and Python scalars weakly
float32.  The suite's float32 tests pass ``dtype=float32`` explicitly inside an x64
process.  Here a separate process with ``JAX_ENABLE_X64=0`` runs this file as a
script: each module's rollout and a
gradient on a tiny scene (``mpm``, ``contact``, ``cloth``, ``articulated``, the
``softmac demo`` scene), with every model built at JAX's default dtype (no ``dtype``
argument) after ``softmac_jax.configure_cpu()``, as a user's script does.  The test
then runs the same functions in this (x64) process, where the default is float64, and
asserts: float32 outputs and gradients in the child (float64 here), finite, and
agreement with float64 to float32 round-off (tolerances below).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np

# Tolerances, float32 (child) vs float64 (this process), per case: each final state
# array relative to its own largest entry (the worst one), the loss relative, the
# gradient as ||g32 - g64|| / ||g64||.  float32's unit round-off is 6e-8; 20-50 steps
# amplify it by ~1e1-1e3.  Each bound is ~10x the error measured on this machine
# (docs/issue16_status.md).
TOL = {
    "mpm_contact": dict(state=dict(x=5e-6, v=5e-6, F=1e-5, reaction=5e-4), loss=1e-5, grad=5e-4),
    "cloth": dict(state=dict(x=1e-4, v=1e-4), loss=1e-5, grad=1e-4),
    "articulated": dict(state=dict(q=1e-5, qd=1e-5), loss=2e-6, grad=5e-5),
    "demo": dict(state=dict(x=5e-6, v=3e-4, F=1e-4), loss=1e-6),  # forward only, as the demo runs
}
CHILD_TIMEOUT_S = 300
N_DEMO = 20
#: Compiler options of the cases' ``jax.jit``: XLA's default in the child (what users
#: get); the float64 reference in this process compiles at LLVM -O0 (builds several times
#: faster; a miscompiled reference fails the comparison, it cannot hide anything).
JIT_OPTIONS: dict = {}
REFERENCE_JIT_OPTIONS = dict(compiler_options={"xla_backend_optimization_level": 0,
                                               "xla_llvm_disable_expensive_passes": True})


# ---------------------------------------------------------------------------
# the cases (run in both processes; nothing here names a dtype)
# ---------------------------------------------------------------------------


def _jit(f):
    import jax

    return jax.jit(f, **JIT_OPTIONS)


def _result(state: dict, loss, grads=()):
    """Plain-data summary: the floating dtypes seen, each named state array, the loss
    and the flat gradient."""
    import jax

    g_leaves = jax.tree.leaves(grads)
    arrays = list(state.values()) + g_leaves + [loss]
    flat_grad = np.concatenate([np.ravel(np.asarray(a, np.float64)) for a in g_leaves] + [np.zeros(0)])
    return dict(dtypes=sorted({str(a.dtype) for a in arrays if np.issubdtype(a.dtype, np.floating)}),
                state={k: np.asarray(a, np.float64).tolist() for k, a in state.items()}, loss=float(loss),
                grad=flat_grad.tolist())


def _mpm_scene():
    from softmac_jax import mpm

    dx = 1 / 16
    blobs = [mpm.sample_box((lo, 0.25), (lo + 0.12, 0.37), dx, 2)[0] for lo in (0.2, 0.4, 0.6)]
    x = np.concatenate(blobs)
    mat = np.repeat(np.arange(3, dtype=np.int32), [len(b) for b in blobs])
    model = mpm.make_model(dim=2, n_grid=16, dt=1e-3, particle_x=x, particle_vol=(dx / 2) ** 2,
                           materials=[dict(kind="elastic", E=3e3, nu=0.3), dict(kind="plastic", E=3e3, yield_stress=50.0),
                                      dict(kind="liquid", E=3e3, nu=0.3, viscosity=0.1)],
                           particle_material=mat, particle_group=mat, n_groups=3,
                           walls="friction", wall_friction=0.3)
    rng = np.random.default_rng(0)
    v0 = rng.normal(size=x.shape) * 0.3 + np.array([0.0, -0.5])
    return model, x, v0, rng


def case_mpm_contact():
    """20 MPM substeps with forecast contact against a tilted floor (contact.step in a
    lax.scan), three materials, control-group actions and per-particle forces;
    gradient w.r.t. every mpm.Params and contact.Params leaf, the initial velocities
    and the actions."""
    import jax
    import jax.numpy as jnp

    from softmac_jax import contact, mpm, sdf

    model, x, v0, rng = _mpm_scene()
    col = sdf.Collider.create(sdf.half_space(2), friction=0.2)
    cs = sdf.ColliderState.create(jnp.asarray([0.5, 0.23]), orientation=jnp.asarray([0.1]))
    cfg = contact.ContactConfig.create("forecast", band_capacity=0.0)  # all particles: no buffer switch
    acts = rng.normal(size=(20, 3, 2)) * 0.05
    f_ext = rng.normal(size=x.shape) * 1e-3
    w = rng.normal(size=x.shape)

    def loss(mp, cp, v, a):
        mdl = mpm.apply_params(model, mp)
        cols, c = contact.apply_params((col,), cfg, cp)

        def sub(s, a_t):
            s, (r,) = contact.step(mdl, s, cols, (cs,), c, a_t, f_ext)
            return s, r

        s, r = jax.lax.scan(sub, mpm.init_state(mdl, x, v), a)
        return jnp.sum(w * s.x) + 0.1 * jnp.sum(w * s.v) + 1e-3 * jnp.sum(r[-1]), dict(x=s.x, v=s.v, F=s.F,
                                                                                    reaction=r[-1])

    dt_ = model.dt.dtype
    (val, fin), g = _jit(jax.value_and_grad(loss, argnums=(0, 1, 2, 3), has_aux=True))(
        mpm.get_params(model), contact.get_params((col,), cfg), jnp.asarray(v0, dt_), jnp.asarray(acts, dt_))
    return _result(fin, val, g)


def case_cloth():
    """cloth.rollout (implicit), 30 steps of a 5 x 5 sheet held at two corners that
    move; gradient w.r.t. the attachment targets and every ClothParams leaf."""
    import jax
    import jax.numpy as jnp

    from softmac_jax import cloth, mesh

    msh = mesh.grid(5, 5, (0.2, 0.2), plane="xz")
    model = cloth.make_model(msh, k_stretch=50.0, k_bend=1e-3, density=0.2, damping=0.5, attach=(0, 4))
    rest = np.asarray(model.rest_x)
    t = np.arange(1, 31)[:, None, None] * 0.002
    targets = rest[[0, 4]][None] + t * np.array([[[0.0, 0.3, 0.0]], [[0.0, 0.0, 0.2]]]).reshape(1, 2, 3)
    w = np.random.default_rng(1).normal(size=rest.shape)

    s0 = cloth.init_state(model)

    def loss(params, a):
        fin, _ = cloth.rollout(cloth.apply_params(model, params), s0, a)
        return jnp.sum(w * fin.x) + 0.1 * jnp.sum(w * fin.v), fin

    (val, fin), g = _jit(jax.value_and_grad(loss, argnums=(0, 1), has_aux=True))(
        cloth.get_params(model), jnp.asarray(targets, model.rest_x.dtype))
    assert float(np.max(np.asarray(fin.n_unconverged))) == 0  # every solve converged
    return _result(dict(x=fin.x, v=fin.v), val, g)


def case_articulated():
    """articulated.rollout, 50 steps of a hinge-slide chain on a free base with two
    motors; gradient w.r.t. the controls, the initial velocity and every parameter."""
    import jax
    import jax.numpy as jnp

    from softmac_jax import articulated as art
    from softmac_jax import articulated_build as ab

    bodies = [
        ab.BodySpec(name="base", pos=(0, 1.0, 0), mass=2.0, inertia=(0.02, 0.03, 0.04), joints=[ab.JointSpec("free")]),
        ab.BodySpec(name="arm", parent=0, pos=(0.1, 0, 0), mass=0.5, inertia=(1e-3, 2e-3, 2e-3), ipos=(0.1, 0, 0),
                    joints=[ab.JointSpec("hinge", axis=(0, 0, 1), damping=0.01, name="h")]),
        ab.BodySpec(name="tip", parent=1, pos=(0.2, 0, 0), mass=0.2, inertia=(1e-4, 1e-4, 1e-4),
                    joints=[ab.JointSpec("slide", axis=(1, 0, 0), stiffness=5.0, name="s")]),
    ]
    model = ab.build_model(bodies, [ab.motor("h"), ab.motor("s", gear=2.0)], dt=2e-3)
    rng = np.random.default_rng(2)
    ctrl = rng.normal(size=(50, model.n_u)) * 0.2
    qd0 = rng.normal(size=model.n_v) * 0.5
    wq, wv = rng.normal(size=model.n_q), rng.normal(size=model.n_v)

    def loss(params, u, qd):
        mdl = art.apply_params(model, params)
        fin, _ = art.rollout(mdl, art.init_state(mdl, qd=qd), u)
        return jnp.sum(wq * fin.q) + 0.1 * jnp.sum(wv * fin.qd), dict(q=fin.q, qd=fin.qd)

    dt_ = model.params.dt.dtype
    (val, fin), g = _jit(jax.value_and_grad(loss, argnums=(0, 1, 2), has_aux=True))(
        art.get_params(model), jnp.asarray(ctrl, dt_), jnp.asarray(qd0, dt_))
    return _result(fin, val, g)


def case_demo():
    """The ``softmac demo`` scene (3D, plasticine slab + elastic cube on a friction
    floor) at n_grid 24, N_DEMO substeps of mpm.rollout, forward as the demo runs it."""
    from softmac_jax import cli, mpm

    model, state = cli.demo_scene(n_grid=24)
    fin, _ = _jit(lambda s: mpm.rollout(model, s, n_steps=N_DEMO))(state)
    return _result(dict(x=fin.x, v=fin.v, F=fin.F), fin.x[:, 1].mean())


CASES = {"mpm_contact": case_mpm_contact, "cloth": case_cloth, "articulated": case_articulated, "demo": case_demo}


# ---------------------------------------------------------------------------
# the test
# ---------------------------------------------------------------------------


def _start_child():
    env = {k: v for k, v in os.environ.items() if k not in ("JAX_ENABLE_X64", "XLA_FLAGS")}
    env["JAX_ENABLE_X64"] = "0"
    return subprocess.Popen([sys.executable, __file__], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=env)


def _child_result(proc):
    out, err = proc.communicate(timeout=CHILD_TIMEOUT_S)
    assert proc.returncode == 0, err[-4000:]
    return json.loads(out.strip().splitlines()[-1])


def test_float32_default_mode_matches_float64(monkeypatch):
    import jax

    assert jax.config.jax_enable_x64  # this process: the suite's float64
    proc = _start_child()  # runs beside the float64 references computed here
    try:
        monkeypatch.setattr(sys.modules[__name__], "JIT_OPTIONS", REFERENCE_JIT_OPTIONS)
        refs = {name: fn() for name, fn in CASES.items()}
        child = _child_result(proc)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert child["x64"] is False and child["default_dtype"] == "float32"
    for name, ref in refs.items():
        got = child["cases"][name]
        assert got["dtypes"] == ["float32"], (name, got["dtypes"])  # state, loss and gradient all float32
        assert ref["dtypes"] == ["float64"], (name, ref["dtypes"])
        g32, g64 = np.asarray(got["grad"]), np.asarray(ref["grad"])
        assert np.all(np.isfinite(g32)) and np.isfinite(got["loss"]), name
        tol = TOL[name]
        err_state = {}  # each state array relative to its own largest entry
        for key, a64 in ref["state"].items():
            a32, a64 = np.asarray(got["state"][key]), np.asarray(a64)
            assert a32.shape == a64.shape and np.all(np.isfinite(a32)), (name, key)
            err_state[key] = np.max(np.abs(a32 - a64)) / np.max(np.abs(a64))
        err_loss = abs(got["loss"] - ref["loss"]) / abs(ref["loss"])
        err_grad = np.linalg.norm(g32 - g64) / max(np.linalg.norm(g64), 1e-300)
        print(f"[float32] {name}: " + ", ".join(f"{k} {e:.2e}" for k, e in err_state.items())
              + f", loss {err_loss:.2e}, grad {err_grad:.2e}")
        assert set(err_state) == set(tol["state"]), name
        for key, e in err_state.items():
            assert e <= tol["state"][key], (name, key, e)
        assert err_loss <= tol["loss"], (name, err_loss)
        if "grad" in tol:
            assert np.linalg.norm(g64) > 0, name
            assert err_grad <= tol["grad"], (name, err_grad)


if __name__ == "__main__":  # the child: JAX's default precision
    import softmac_jax

    softmac_jax.configure_cpu()
    import jax
    import jax.numpy as jnp

    out = dict(x64=bool(jax.config.jax_enable_x64), default_dtype=str(jnp.zeros(()).dtype),
               cases={name: fn() for name, fn in CASES.items()})
    print(json.dumps(out))
