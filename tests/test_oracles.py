"""Independent oracles (issue 16): closed-form constitutive laws, a numpy P2G node by
node, and mesh-SDF accuracy against trimesh's exact closest points.

Every reference here is written from the formulas (numpy, scipy, trimesh), not from
the library's code, and each test goes through the function users reach
(``mpm.constitutive``, ``mpm.stencil`` + ``mpm.p2g``, ``sdf.local_sdf`` on a
``sdf.mesh_sdf`` grid).  All in float64 (conftest enables x64).  Scenes are tiny and
each compiled program is shared by module-scoped fixtures.

Conventions the references follow (from the mpm module docstring):

* F~ = (I + dt C) F;  tau = P F^T (Kirchhoff stress);  mu = E / (2 (1 + nu)),
  lam = E nu / ((1 + nu)(1 - 2 nu)).
* von Mises: the yield surface is |dev tau_H| = tau_y with tau_H = 2 mu eps + lam tr(eps) I
  the Hencky stress of the log principal strain eps (Frobenius norm, so the uniaxial
  yield stress is sqrt(3/2) tau_y in 3D); the stress of the projected F is fixed corotated.
* Drucker-Prager (Klar et al. 2016): cone |dev tau_H| <= -alpha tr(tau_H) with
  alpha = sqrt(2/3) 2 sin(phi) / (3 - sin(phi)); tr(eps) >= 0 goes to the apex
  (F -> U V^T, tau = 0).
"""

from __future__ import annotations

import numpy as np
import jax
import jax.numpy as jnp
import pytest
import scipy.linalg
import trimesh

from softmac_jax import mpm, sdf
from softmac_jax.mpm import Material

RTOL = 1e-12  # float64 round-off budget of every closed-form comparison


def _rot(rng, d):
    """A random rotation (d, d), det +1 (QR of a Gaussian, sign-fixed)."""
    q, r = np.linalg.qr(rng.normal(size=(d, d)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


def _lame(E, nu):
    return E / (2 * (1 + nu)), E * nu / ((1 + nu) * (1 - 2 * nu))


def _from_log_strain(rng, eps):
    """F = U diag(exp(eps)) V^T with random rotations U, V."""
    d = len(eps)
    return _rot(rng, d) @ np.diag(np.exp(eps)) @ _rot(rng, d).T


def _dev_direction(rng, d):
    """A random unit deviatoric vector (sums to zero) in R^d."""
    a = rng.normal(size=d)
    a = a - a.mean()
    return a / np.linalg.norm(a)


# ---------------------------------------------------------------------------
# 1. Constitutive laws in closed form
# ---------------------------------------------------------------------------

MAT = dict(E=1e4, nu=0.3, rho=1e3)
YIELD = 200.0  # Pa: tau_y / (2 mu) = 0.026
PHI = 30.0  # deg
ETA = 80.0  # Pa s
DT = 1e-3


def _ref_corotated(F, mu, lam):
    R, _ = scipy.linalg.polar(F)  # F = R S, R orthogonal (det +1 for det F > 0)
    assert np.linalg.det(R) > 0
    J = np.linalg.det(F)
    return 2 * mu * (F - R) @ F.T + lam * J * (J - 1) * np.eye(len(F))


def _ref_neo_hookean(F, mu, lam):
    return mu * (F @ F.T - np.eye(len(F))) + lam * np.log(np.linalg.det(F)) * np.eye(len(F))


def _ref_von_mises(F, mu, lam, tau_y):
    U, s, Vt = np.linalg.svd(F)
    eps = np.log(s)
    dev = eps - eps.mean()
    r = tau_y / (2 * mu)
    n = np.linalg.norm(dev)
    if n > r:
        eps = eps - (n - r) * dev / n
    Fn = U @ np.diag(np.exp(eps)) @ Vt
    return Fn, _ref_corotated(Fn, mu, lam)


def _dp_alpha(phi_deg):
    s = np.sin(np.deg2rad(phi_deg))
    return np.sqrt(2 / 3) * 2 * s / (3 - s)


def _ref_drucker_prager(F, mu, lam, phi_deg):
    d = len(F)
    U, s, Vt = np.linalg.svd(F)
    eps = np.log(s)
    tr = eps.sum()
    dev = eps - tr / d
    n = np.linalg.norm(dev)
    if tr >= 0:  # tension: the apex
        eps = np.zeros(d)
    else:
        dgamma = n + (d * lam + 2 * mu) / (2 * mu) * tr * _dp_alpha(phi_deg)
        if dgamma > 0:
            eps = eps - dgamma * dev / n
    Fn = U @ np.diag(np.exp(eps)) @ Vt
    tau = U @ np.diag(2 * mu * eps + lam * eps.sum()) @ U.T  # Hencky Kirchhoff stress
    return Fn, tau


def _ref_liquid(F, C, lam, eta):
    d = len(F)
    J = np.linalg.det(F)
    visc = C + C.T - 2.0 / d * np.trace(C) * np.eye(d)
    return J ** (1.0 / d) * np.eye(d), lam * J * (J - 1) * np.eye(d) + eta * J * visc


def _model(dim, kinds, mat_of_particle):
    n = len(mat_of_particle)
    x = np.full((n, dim), 0.5)
    mats = [dict(kind=k, **MAT, yield_stress=YIELD, friction_angle=PHI, viscosity=ETA) for k in kinds]
    return mpm.make_model(dim=dim, n_grid=12, dt=DT, materials=mats, particle_x=x, particle_vol=1e-4,
                          particle_material=np.asarray(mat_of_particle), particle_shards=1)


_constitutive = jax.jit(mpm.constitutive)


def _cases(dim, rng):
    """(material, F~ target, C, label) cases: the trial F~ = (I + dt C) F is designed."""
    mu, lam = _lame(MAT["E"], MAT["nu"])
    r_vm = YIELD / (2 * mu)
    alpha = _dp_alpha(PHI)
    k_dp = (dim * lam + 2 * mu) / (2 * mu) * alpha  # cone: |dev eps| <= -k_dp tr eps
    cases = []
    for _ in range(2):
        cases.append((Material.ELASTIC, _from_log_strain(rng, rng.normal(0, 0.15, dim)), "elastic"))
        cases.append((Material.NEO_HOOKEAN, _from_log_strain(rng, rng.normal(0, 0.2, dim)), "neo-hookean"))
        cases.append((Material.LIQUID, np.eye(dim) * np.exp(rng.uniform(-0.05, 0.05))
                      + rng.normal(0, 0.03, (dim, dim)), "liquid"))
    for factor, label in ((3.0, "vm-yield"), (0.5, "vm-inside")):
        vol = rng.uniform(-0.05, 0.05)
        cases.append((Material.PLASTIC, _from_log_strain(rng, vol / dim + factor * r_vm * _dev_direction(rng, dim)),
                      label))
    tr = -0.06
    for factor, label in ((0.5, "dp-inside"), (2.5, "dp-outside")):
        cases.append((Material.SAND, _from_log_strain(rng, tr / dim + factor * k_dp * abs(tr)
                                                      * _dev_direction(rng, dim)), label))
    cases.append((Material.SAND, _from_log_strain(rng, 0.04 / dim + 0.05 * _dev_direction(rng, dim)), "dp-apex"))
    return cases


@pytest.fixture(scope="module", params=[2, 3], ids=["2d", "3d"])
def constitutive_run(request):
    """Every material in one model (the SVD path for ELASTIC), run once."""
    dim = request.param
    rng = np.random.default_rng(100 + dim)
    cases = _cases(dim, rng)
    kinds = tuple(Material)
    slot = [kinds.index(c[0]) for c in cases]
    model = _model(dim, kinds, slot)
    C = rng.normal(0, 3.0, (len(cases), dim, dim))
    Ft = np.stack([c[1] for c in cases])
    # F such that (I + dt C) F = F~ exactly up to round-off; the reference uses the product.
    F = np.linalg.solve(np.eye(dim) + DT * C, Ft)
    F_trial = F + DT * C @ F
    F_new, tau = _constitutive(model, jnp.asarray(F), jnp.asarray(C))
    return dict(dim=dim, cases=cases, C=C, F_trial=F_trial, F_new=np.asarray(F_new), tau=np.asarray(tau))


def _close(a, b, scale, what):
    err = np.max(np.abs(a - b)) / scale
    assert err <= RTOL, f"{what}: error {err:.2e} of the scale {scale:.3g} > {RTOL}"


def test_closed_form_elastic_neo_hookean_liquid(constitutive_run):
    """Fixed corotated (R from scipy's polar), Neo-Hookean and the liquid (F reset to
    J^(1/d) I, pressure -lam (J - 1), viscous eta J (C + C^T - 2/d tr C I)) at given F, C."""
    r = constitutive_run
    mu, lam = _lame(MAT["E"], MAT["nu"])
    seen = set()
    for i, (kind, _, label) in enumerate(r["cases"]):
        F, C = r["F_trial"][i], r["C"][i]
        if kind == Material.ELASTIC:
            Fn, tau = F, _ref_corotated(F, mu, lam)
        elif kind == Material.NEO_HOOKEAN:
            Fn, tau = F, _ref_neo_hookean(F, mu, lam)
        elif kind == Material.LIQUID:
            Fn, tau = _ref_liquid(F, C, lam, ETA)
            J = np.linalg.det(F)
            # pressure p = -tr(sigma)/d with sigma = tau / J: the bulk term -lam (J - 1)
            p = -np.trace(r["tau"][i]) / (r["dim"] * J)
            assert abs(p + lam * (J - 1)) <= RTOL * lam
            visc = ETA * J * (C + C.T - 2.0 / r["dim"] * np.trace(C) * np.eye(r["dim"]))
            assert np.linalg.norm(visc) > 0.1 * np.linalg.norm(tau)  # the viscous term matters here
        else:
            continue
        seen.add(label)
        _close(r["F_new"][i], Fn, 1.0, f"{label} F_new")
        _close(r["tau"][i], tau, np.max(np.abs(tau)) + mu, f"{label} tau")
    assert seen == {"elastic", "neo-hookean", "liquid"}


def test_von_mises_return_mapping(constitutive_run):
    """Past yield: the new F lands exactly on |dev tau_H| = tau_y (Hencky), keeps its
    rotations and its volumetric log strain; inside it is unchanged; tau is corotated."""
    r = constitutive_run
    mu, lam = _lame(MAT["E"], MAT["nu"])
    for i, (kind, _, label) in enumerate(r["cases"]):
        if kind != Material.PLASTIC:
            continue
        Ft = r["F_trial"][i]
        Fn_ref, tau_ref = _ref_von_mises(Ft, mu, lam, YIELD)
        _close(r["F_new"][i], Fn_ref, 1.0, f"{label} F_new")
        _close(r["tau"][i], tau_ref, np.max(np.abs(tau_ref)) + mu, f"{label} tau")
        eps_t = np.log(np.linalg.svd(Ft, compute_uv=False))
        eps_n = np.log(np.linalg.svd(r["F_new"][i], compute_uv=False))
        dev_n = eps_n - eps_n.mean()
        assert abs(eps_n.sum() - eps_t.sum()) <= 1e-13  # plastic flow is isochoric
        if label == "vm-yield":
            assert abs(2 * mu * np.linalg.norm(dev_n) - YIELD) <= RTOL * YIELD
        else:
            assert 2 * mu * np.linalg.norm(dev_n) < YIELD
            _close(r["F_new"][i], Ft, 1.0, "vm-inside unchanged")


def test_drucker_prager_return_mapping(constitutive_run):
    """Inside the cone: unchanged; outside: projected onto the cone |dev tau_H| = -alpha
    tr tau_H along the deviatoric direction, tr(eps) kept; tension: the apex (tau = 0)."""
    r = constitutive_run
    d = r["dim"]
    mu, lam = _lame(MAT["E"], MAT["nu"])
    alpha = _dp_alpha(PHI)
    seen = set()
    for i, (kind, _, label) in enumerate(r["cases"]):
        if kind != Material.SAND:
            continue
        seen.add(label)
        Ft = r["F_trial"][i]
        Fn_ref, tau_ref = _ref_drucker_prager(Ft, mu, lam, PHI)
        _close(r["F_new"][i], Fn_ref, 1.0, f"{label} F_new")
        _close(r["tau"][i], tau_ref, np.max(np.abs(tau_ref)) + mu, f"{label} tau")
        eps_t = np.log(np.linalg.svd(Ft, compute_uv=False))
        eps_n = np.log(np.linalg.svd(r["F_new"][i], compute_uv=False))
        tauH = 2 * mu * eps_n + lam * eps_n.sum()  # principal Hencky stresses
        dev_tau = np.linalg.norm(tauH - tauH.mean())
        if label == "dp-inside":
            assert dev_tau < -alpha * tauH.sum()
            _close(r["F_new"][i], Ft, 1.0, "dp-inside unchanged")
        elif label == "dp-outside":
            assert abs(dev_tau + alpha * tauH.sum()) <= RTOL * abs(tauH.sum())
            assert abs(eps_n.sum() - eps_t.sum()) <= 1e-13
        else:
            assert eps_t.sum() > 0
            _close(r["F_new"][i], scipy.linalg.polar(Ft)[0], 1.0, "apex F_new = R")
            _close(r["tau"][i], 0.0 * tau_ref, mu, "apex tau = 0")
    assert seen == {"dp-inside", "dp-outside", "dp-apex"}


@pytest.fixture(scope="module")
def elastic_only():
    """ELASTIC alone (the Newton-polar fast path, falling back to the SVD per substep)."""
    model = _model(3, (Material.ELASTIC,), [0] * 4)
    return model


@pytest.mark.parametrize("det_min", [0.5, 0.03], ids=["polar", "svd-fallback"])
def test_closed_form_corotated_fast_path(elastic_only, det_min):
    """The fast polar path and (det F~ < POLAR_DET_MIN for one particle) its SVD
    fallback give the closed-form corotated stress."""
    rng = np.random.default_rng(7)
    mu, lam = _lame(MAT["E"], MAT["nu"])
    Ft = np.stack([_from_log_strain(rng, rng.normal(0, 0.2, 3)) for _ in range(4)])
    Ft[0] = _from_log_strain(rng, np.log([det_min, 1.1, 0.95]))  # det F~ = 1.045 det_min
    C = np.zeros((4, 3, 3))
    F_new, tau = (np.asarray(a) for a in _constitutive(elastic_only, jnp.asarray(Ft), jnp.asarray(C)))
    for i in range(4):
        ref = _ref_corotated(Ft[i], mu, lam)
        _close(F_new[i], Ft[i], 1.0, "F_new")
        _close(tau[i], ref, np.max(np.abs(ref)) + mu, f"corotated tau #{i}")


# ---------------------------------------------------------------------------
# 2. P2G node by node against a numpy P2G
# ---------------------------------------------------------------------------

P2G_N = 50
P2G_GRID = {2: 16, 3: 10}
P2G_MATS = [dict(kind="elastic", E=1e5, nu=0.3, rho=1e3), dict(kind="neo_hookean", E=1e5, nu=0.3, rho=500.0),
            dict(kind="liquid", E=1e5, nu=0.3, rho=2e3)]


def _ref_tau(kind, F, mu, lam):
    if kind == "elastic":
        return _ref_corotated(F, mu, lam)
    if kind == "neo_hookean":
        return _ref_neo_hookean(F, mu, lam)
    return _ref_liquid(F, np.zeros_like(F), lam, 0.0)[1]


def _numpy_p2g(origin, dx, n_grid, dt, x, v, C, tau, mass, vol, impulse):
    """Quadratic B-spline APIC/MLS P2G written out per particle and node:
    m_i = sum_p w_ip m_p,  p_i = sum_p w_ip (m_p v_p + f_p dt + A_p (x_i - x_p)),
    A_p = -dt V_p (4 / dx^2) tau_p + m_p C_p.  Returns (prod(n_grid), d + 1)."""
    n, d = x.shape
    grid = np.zeros(tuple(n_grid) + (d + 1,))
    for p in range(n):
        xg = (x[p] - origin) / dx
        base = np.floor(xg - 0.5).astype(int)
        fx = xg - base
        w = np.stack([0.5 * (1.5 - fx) ** 2, 0.75 - (fx - 1.0) ** 2, 0.5 * (fx - 0.5) ** 2])  # (3, d)
        A = -dt * vol[p] * 4.0 / dx**2 * tau[p] + mass[p] * C[p]
        for off in np.ndindex(*(3,) * d):
            node = base + np.asarray(off)
            wip = np.prod([w[off[k], k] for k in range(d)])
            xi = origin + node * dx
            grid[tuple(node)][:d] += wip * (mass[p] * v[p] + impulse[p] + A @ (xi - x[p]))
            grid[tuple(node)][d] += wip * mass[p]
    return grid.reshape(-1, d + 1)


@pytest.fixture(scope="module", params=[2, 3], ids=["2d", "3d"])
def p2g_scene(request):
    d = request.param
    rng = np.random.default_rng(200 + d)
    ng = P2G_GRID[d]
    dx = 1.0 / ng
    origin = rng.uniform(-0.5, 0.5, d)  # node 0 off the world origin (not on a multiple of dx)
    x = origin + rng.uniform(2 * dx, (ng - 3) * dx, (P2G_N, d))  # the interior of the 3-node wall band
    vol = rng.uniform(0.5, 1.5, P2G_N) * (dx / 2) ** d
    mat = rng.integers(0, 3, P2G_N)
    group = rng.integers(-1, 2, P2G_N)
    model = mpm.make_model(dim=d, n_grid=ng, dt=1e-3, materials=P2G_MATS, particle_x=x, particle_vol=vol,
                           particle_material=mat, particle_group=group, n_groups=2, particle_shards=1,
                           domain_lo=origin)
    v = rng.normal(0, 1.0, (P2G_N, d))
    C = rng.normal(0, 5.0, (P2G_N, d, d))
    F = np.stack([_from_log_strain(rng, rng.normal(0, 0.15, d)) for _ in range(P2G_N)])
    action, f_ext = rng.normal(0, 300.0, (2, d)), rng.normal(0, 300.0, (P2G_N, d))  # [N]
    mu, lam = _lame(1e5, 0.3)
    tau = np.stack([_ref_tau(P2G_MATS[m]["kind"], F[p], mu, lam) for p, m in enumerate(mat)])
    mass = np.asarray([P2G_MATS[m]["rho"] for m in mat]) * vol
    impulse = (np.where((group >= 0)[:, None], action[np.maximum(group, 0)], 0.0) + f_ext) * 1e-3
    args = (origin, dx, (ng,) * d, 1e-3, x, v, C, tau, mass, vol, impulse)
    state = mpm.State(x=jnp.asarray(x), v=jnp.asarray(v), F=jnp.asarray(F), C=jnp.asarray(C))
    code_impulse = mpm.external_impulse(model, state, jnp.asarray(action), jnp.asarray(f_ext))
    return dict(model=model, state=state, tau=jnp.asarray(tau), impulse=code_impulse, ref=_numpy_p2g(*args),
                ref_args=args)


def _p2g(model, state, tau, impulse):
    return mpm.p2g(model, state, mpm.stencil(model, state.x), tau, impulse)


_p2g_jit = jax.jit(_p2g)


def _assert_grid_close(grid, ref, what):
    d = ref.shape[1] - 1
    for cols, name in ((slice(0, d), "momentum"), (slice(d, d + 1), "mass")):
        scale = np.max(np.abs(ref[:, cols]))
        err = np.max(np.abs(np.asarray(grid)[:, cols] - ref[:, cols])) / scale
        assert err <= RTOL, f"{what} {name}: max error {err:.2e} of the largest node value > {RTOL}"


def test_p2g_reference_is_sensitive(p2g_scene):
    """The APIC affine term, the stress term and the impulse each move the reference grid
    by far more than RTOL, so the comparisons below see each of them."""
    s = p2g_scene
    ref, a = s["ref"], list(s["ref_args"])
    d = ref.shape[1] - 1
    scale = np.max(np.abs(ref[:, :d]))
    for k, name in ((6, "C"), (7, "tau"), (10, "impulse")):
        b = list(a)
        b[k] = np.zeros_like(a[k])
        assert np.max(np.abs(_numpy_p2g(*b)[:, :d] - ref[:, :d])) > 1e-2 * scale, name
    # mass is conserved exactly by the partition of unity
    assert abs(ref[:, d].sum() - a[8].sum()) <= 1e-13 * a[8].sum()


#: 3D runs the default, "fused" and "gather" (its own cell bookkeeping); "scatter" and
#: "segment_sum" (3^d scatters, ~3 s of compilation each in 3D) run in 2D only.
P2G_3D_MODES = ("window", "fused", "gather")


@pytest.mark.parametrize("p2g_scene, mode", [(2, m) for m in mpm.P2G_MODES] + [(3, m) for m in P2G_3D_MODES],
                         indirect=["p2g_scene"], ids=[f"2d-{m}" for m in mpm.P2G_MODES] + [f"3d-{m}" for m in P2G_3D_MODES])
def test_p2g_node_by_node(p2g_scene, mode):
    """Every P2G formulation (the default "window" first) equals the numpy P2G at every node."""
    s = p2g_scene
    model = s["model"].replace(p2g_mode=mode)
    grid = _p2g_jit(model, s["state"], s["tau"], s["impulse"])
    _assert_grid_close(grid, s["ref"], mode)


@pytest.mark.parametrize("p2g_scene", [2], indirect=True, ids=["2d"])
def test_p2g_gather_overflow(p2g_scene, monkeypatch):
    """The gather P2G holds GATHER_CELL_CAPACITY particles per cell: with the capacity set
    to the fullest cell's count it is exact, one below that the whole grid is NaN (no
    silently dropped mass).  2D only (each capacity is a compilation)."""
    s = p2g_scene
    model = s["model"].replace(p2g_mode="gather")
    d = model.dim
    base = np.floor((np.asarray(s["state"].x) - np.asarray(model.origin)) / model.dx - 0.5).astype(int)
    _, counts = np.unique(base, axis=0, return_counts=True)
    fullest = int(counts.max())
    assert fullest >= 2
    for cap, exact in ((fullest, True), (fullest - 1, False)):
        monkeypatch.setitem(mpm.GATHER_CELL_CAPACITY, d, cap)
        # a new jitted function per capacity (the capacity is read when tracing)
        grid = np.asarray(jax.jit(lambda *a: _p2g(*a))(model, s["state"], s["tau"], s["impulse"]))
        if exact:
            _assert_grid_close(grid, s["ref"], f"gather (capacity {cap})")
        else:
            assert np.all(np.isnan(grid)), f"gather with capacity {cap} < {fullest}"


# ---------------------------------------------------------------------------
# 3. Mesh SDF accuracy against trimesh's exact closest points
# ---------------------------------------------------------------------------

SDF_DX = 0.01
SDF_MARGIN = 0.03


#: trimesh.proximity.closest_point takes two candidates whose squared distances differ by
#: less than tol.merge as tied and may return the farther: its distance exceeds the exact
#: one by at most tol.merge / d (one-sided).
TRIMESH_D2_TIE = trimesh.tol.merge


def _exact_sdf(mesh, x):
    """Signed distance (n,) and outward unit gradient (n, 3) from trimesh: closest point on
    the mesh, sign from ``contains`` (gradient = ±(x - c)/|x - c|); the distance is exact
    up to TRIMESH_D2_TIE / d."""
    c, dist, _ = trimesh.proximity.closest_point(mesh, x)
    sign = np.where(mesh.contains(x), -1.0, 1.0)
    grad = sign[:, None] * (x - c) / np.maximum(dist, 1e-300)[:, None]
    return sign * dist, grad


_local_sdf = jax.jit(sdf.local_sdf)
_LOOKUP_ROWS = 8192  # queries are padded to this many rows: one compilation per grid


def _lookup(grid, x):
    """(d (n,), n (n, 3)) of ``sdf.local_sdf(grid, x)`` as numpy."""
    assert len(x) <= _LOOKUP_ROWS
    xp = np.concatenate([x, np.broadcast_to(x[:1], (_LOOKUP_ROWS - len(x), 3))])
    d, n = _local_sdf(grid, jnp.asarray(xp))
    return np.asarray(d)[: len(x)], np.asarray(n)[: len(x)]


def _grid_points(grid, n, rng):
    lo = np.asarray(grid.lower)
    hi = lo + SDF_DX * (np.asarray(grid.dist.shape) - 1)
    return rng.uniform(lo + 1e-9, hi - 1e-9, (n, 3))


@pytest.fixture(scope="module")
def icosphere_sdf(tmp_path_factory):
    mesh = trimesh.creation.icosphere(subdivisions=3, radius=0.1)
    grid = sdf.mesh_sdf(mesh, dx=SDF_DX, margin=SDF_MARGIN, cache_dir=tmp_path_factory.mktemp("ico"))
    return mesh, grid


def test_mesh_sdf_icosphere_trilinear_bound(icosphere_sdf):
    """Distances at random points of the grid vs the exact ones within the trilinear bound.

    The icosphere K (vertices on |x| = R, faces at distances >= r_i from the centre) is
    convex and B(r_i) ⊂ K ⊂ B(R), so its signed distance d is convex and
    |x| - R <= d(x) <= |x| - r_i.  Trilinear interpolation I is a convex combination of the
    8 corner values, hence (Jensen) I d(x) >= d(x), and
    I d(x) - d(x) <= I|.|(x) - |x| + (R - r_i) <= dx^2/8 sum_k max_cell |d_kk |y|| + (R - r_i)
                  <= dx^2 / (4 rho) + (R - r_i),
    rho = |x| - sqrt(3) dx the smallest |y| over the cell (|y| has Hessian eigenvalues
    0, 1/|y|, 1/|y|): the dx^2-curvature term plus the facets' sagitta (4.5e-4 m here,
    the curvature term 5e-4 m at |x| = 0.05 m; a half-cell shift of the grid moves d by up
    to 0.87 dx = 8.7e-3 m).
    """
    mesh, grid = icosphere_sdf
    R = np.linalg.norm(mesh.vertices, axis=1).max()
    r_in = np.min(np.einsum("ij,ij->i", mesh.face_normals, mesh.triangles[:, 0]))
    x = _grid_points(grid, 3000, np.random.default_rng(300))
    x = x[np.linalg.norm(x, axis=1) > np.sqrt(3) * SDF_DX + 0.02]
    d_exact, _ = _exact_sdf(mesh, x)
    d, _ = _lookup(grid, x)
    err = d - d_exact
    bound = SDF_DX**2 / (4 * (np.linalg.norm(x, axis=1) - np.sqrt(3) * SDF_DX)) + (R - r_in)
    assert len(x) > 2000 and np.sum(d_exact < 0) > 100 and np.sum(d_exact > 0) > 1000
    slack = 1e-12 + TRIMESH_D2_TIE / np.maximum(np.abs(d_exact), 1e-4)  # the oracle's tie tolerance
    assert np.all(err >= -slack), f"interpolated distance below the exact one by {-err.min():.2e} m (convexity)"
    assert np.all(err <= bound), f"max error/bound {np.max(err / bound):.3f}"


def test_mesh_sdf_icosphere_normals(icosphere_sdf):
    """Outside normals (>= 2 cells from the surface) vs the exact gradient (x - c)/|x - c|.

    The unit gradient n of the distance to a convex polyhedron is continuous with
    |grad n| <= 1/d but kinked where the closest feature changes (face/edge/vertex), so
    its trilinear interpolation is first order: about sum_k (dx/4)(1/d) per axis (the
    kink error of linear interpolation, slope jump 1/d), doubled by the renormalisation,
    i.e. |n_I - n| <= 1.5 dx / (d - sqrt(3) dx).  The oracle's own direction is good to
    2 sqrt(TRIMESH_D2_TIE) / d (its closest point is within sqrt(tol) of the exact one,
    K being convex), added to the bound.
    """
    mesh, grid = icosphere_sdf
    x = _grid_points(grid, 3000, np.random.default_rng(301))
    d_exact, n_exact = _exact_sdf(mesh, x)
    keep = d_exact >= 2 * SDF_DX
    _, n = _lookup(grid, x[keep])
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, rtol=0, atol=1e-12)  # unit normals
    err = np.linalg.norm(np.asarray(n) - n_exact[keep], axis=1)
    bound = 1.5 * SDF_DX / (d_exact[keep] - np.sqrt(3) * SDF_DX) + 2 * np.sqrt(TRIMESH_D2_TIE) / d_exact[keep]
    assert keep.sum() > 500
    assert np.all(err <= bound), f"max normal error/bound {np.max(err / bound):.3f}"


@pytest.fixture(scope="module")
def box_mesh_sdf(tmp_path_factory):
    h = np.array([0.1, 0.05, 0.15])
    mesh = trimesh.creation.box(extents=2 * h)
    grid = sdf.mesh_sdf(mesh, dx=SDF_DX, margin=2 * SDF_MARGIN, cache_dir=tmp_path_factory.mktemp("box"))
    return h, mesh, grid


def _face_region(x, h, k, pad):
    """Points whose whole cell (±pad per axis) sees face k (side sign(x_k)) as the closest
    feature, outside or inside: there d(y) = |y_k| - h_k, linear."""
    a = np.abs(x)
    others = [j for j in range(3) if j != k]
    ok = a[:, k] >= pad
    for j in others:
        ok &= a[:, j] + pad <= h[j]  # the projection lands on the face
        ok &= (h[k] - a[:, k] + pad) <= (h[j] - a[:, j] - pad)  # inside: face k's plane is the nearest
    return ok


def test_mesh_sdf_box_faces_exact(box_mesh_sdf):
    """Where a cell sees one flat face, the SDF is linear and trilinear interpolation is
    exact: distances and normals to round-off at random points (and at points on the
    faces), against trimesh's closest points and the closed form |x_k| - h_k.  A grid
    whose samples and stored origin disagree by half a cell is off by 0.5 dx there."""
    h, mesh, grid = box_mesh_sdf
    rng = np.random.default_rng(302)
    x = _grid_points(grid, 4000, rng)
    on = rng.uniform(-1, 1, (600, 3)) * h
    k_on = rng.integers(0, 3, 600)
    on[np.arange(600), k_on] = np.sign(on[np.arange(600), k_on]) * h[k_on]  # on a face
    x = np.concatenate([x, on])
    d_exact, _ = _exact_sdf(mesh, x)
    d, n = _lookup(grid, x)
    total = 0
    for k in range(3):
        sel = _face_region(x, h, k, SDF_DX)
        total += sel.sum()
        closed = np.abs(x[sel, k]) - h[k]
        tie = 1e-12 + TRIMESH_D2_TIE / np.maximum(np.abs(closed), 1e-4)
        assert np.all(np.abs(d_exact[sel] - closed) <= tie)  # the oracle agrees, up to its tie tolerance
        np.testing.assert_allclose(d[sel], closed, rtol=0, atol=1e-12, err_msg=f"face {k} distance")
        e_k = np.zeros((sel.sum(), 3))
        e_k[:, k] = np.sign(x[sel, k])
        np.testing.assert_allclose(n[sel], e_k, rtol=0, atol=1e-12, err_msg=f"face {k} normal")
    assert total > 800 and np.sum(_face_region(on, h, 0, SDF_DX) | _face_region(on, h, 1, SDF_DX)
                                  | _face_region(on, h, 2, SDF_DX)) > 150


def test_mesh_sdf_box_edges_second_order(box_mesh_sdf):
    """Outside an edge of the box (whole cell in the edge's region, >= 4 cm from it) the
    SDF is the 2D distance rho to the edge line: d = rho, n = (x - c)/rho.  Trilinear
    interpolation error bounds, from its axis-wise dx^2/8 max |d_kk f|:
    0 <= I d - d <= dx^2/8 * tr(Hess d) = dx^2 / (8 rho_min) (Hessian eigenvalues 0, 0,
    1/rho; >= 0 by convexity), and |n_I - n| <= 2 * dx^2/8 * 2 * sqrt(4/3) / rho_min^2
    (|d_kk n| <= sqrt(4/3)/rho^2 on each of the two cross-section axes; 2 for the
    renormalisation), rho_min = rho - sqrt(2) dx.  Closed form and trimesh agree."""
    h, mesh, grid = box_mesh_sdf
    x = _grid_points(grid, 6000, np.random.default_rng(303))
    q = np.abs(x) - h
    out = q > SDF_DX  # whole cell beyond the face plane, per axis
    edge = (out.sum(axis=1) == 2) & np.all(out | (q < -SDF_DX), axis=1)
    x, q = x[edge], q[edge]
    rho = np.linalg.norm(np.maximum(q, 0), axis=1)
    far = rho >= 0.04
    x, q, rho = x[far], q[far], rho[far]
    n_exact = np.sign(x) * np.maximum(q, 0) / rho[:, None]
    d, n = _lookup(grid, x)
    rho_min = rho - np.sqrt(2) * SDF_DX
    err = d - rho
    assert len(x) > 100
    assert np.all(np.abs(_exact_sdf(mesh, x)[0] - rho) <= 1e-12 + TRIMESH_D2_TIE / rho)
    assert err.min() >= -1e-12 and np.all(err <= SDF_DX**2 / (8 * rho_min)), f"{np.max(err * 8 * rho_min) / SDF_DX**2}"
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, rtol=0, atol=1e-12)  # unit normals
    n_err = np.linalg.norm(n - n_exact, axis=1)
    n_bound = 2 * SDF_DX**2 / 8 * 2 * np.sqrt(4 / 3) / rho_min**2
    assert np.all(n_err <= n_bound), f"max normal error/bound {np.max(n_err / n_bound):.3f}"


def test_mesh_sdf_nodes_exact_small_box():
    """The grid's node distances of a 4 mm x 2 mm x 6 mm box (dx = 0.2 mm) equal the
    closed-form box SDF to round-off.  (Taking trimesh.proximity.closest_point's answer
    as is, nodes near the surface were off by up to 1.9e-5 m = 0.1 dx: its 1e-8 m² tie
    tolerance.)"""
    h = np.array([0.1, 0.05, 0.15]) * 0.02
    mesh = trimesh.creation.box(extents=2 * h)
    dx = 2e-4
    g = sdf.compute_sdf_grid(mesh.vertices, mesh.faces, dx, 3 * dx)
    axes = [g["lower"][i] + dx * np.arange(g["dist"].shape[i]) for i in range(3)]
    q = np.abs(np.stack(np.meshgrid(*axes, indexing="ij"), -1)) - h
    exact = np.linalg.norm(np.maximum(q, 0), axis=-1) + np.minimum(q.max(-1), 0)
    np.testing.assert_allclose(g["dist"], exact, rtol=0, atol=1e-15)
