"""Tests of softmac_jax.cloth / softmac_jax.mesh (issue 5).

Physics is checked against an independent numpy copy of the energy (SVD-based membrane,
hand-derived dihedral gradients) minimised with scipy L-BFGS, against analytic patch
tests, against conservation laws, and gradients against central finite differences in
float64.
"""

import dataclasses

import chex
import numpy as np
import pytest
import scipy.optimize

import jax
import jax.numpy as jnp

from softmac_jax import cloth, mesh

TACO_ATTACH = (181, 205, 169, 193, 0, 1, 4, 7, 13, 19, 28, 37, 49, 76, 109, 148, 193)

# float64 round-off on forces of O(1) N assembled from O(10) terms.
FORCE_ATOL = 1e-10
# Static equilibrium vs L-BFGS, relative to the displacement norm (issue figure).
EQUILIBRIUM_RTOL = 1e-6
# Gradient vs central finite difference (issue figure).
GRAD_RTOL = 1e-5
# Momentum drift over 1,000 steps relative to |P|: Newton residual 1e-10 m/s² per
# step times dt, summed, stays far below this; round-off alone is ~1e-13.
MOMENTUM_RTOL = 1e-9
# Tight solver settings for the float64 tests.
TIGHT = cloth.SolverConfig(n_newton=10, n_cg=200, tol=1e-10, cg_rtol=1e-6,
                           n_cg_adjoint=400, adjoint_rtol=1e-12)


def _taco_actions(model, n_steps, dtype):
    """Rim points 181 / 205 rise 4r and move inward (2 + π/2) r over ``n_steps``
    (the taco task's "choice 1" trajectory)."""
    a0 = np.asarray(model.rest_x)[list(TACO_ATTACH)]
    t = np.linspace(0, 1, n_steps + 1)[1:]
    r = 0.3 * 5 / (np.pi / 2 + 3)
    acts = np.repeat(a0[None], n_steps, 0)
    acts[:, 0, 0] -= (2 + np.pi / 2) * r * t
    acts[:, 1, 0] += (2 + np.pi / 2) * r * t
    acts[:, :2, 1] += 4 * r * t[:, None]
    return jnp.asarray(acts, dtype)


def _rollout_info(model, state, actions, f_ext=None):
    """(final state, (T, n, 3) positions, SolveInfo with (T,) leaves): a scan of
    ``step_with_info`` (``cloth.rollout`` records only what ``observe`` returns)."""
    def body(s, inp):
        s, info = cloth.step_with_info(model, s, *inp)
        return s, (s.x, info)

    final, (xs, info) = jax.lax.scan(body, state, (actions, f_ext))
    return final, xs, info


def tortilla_model(dtype, solver=cloth.SolverConfig()):
    return cloth.make_model(
        mesh.hex_disc(8, 0.125).transformed(1.5, (2.5, 2.0, 2.5)), k_stretch=5000.0,
        k_bend=1.5, density=1.0, gravity=(0, 0, 0), dt=2e-3, attach=TACO_ATTACH,
        solver=solver, dtype=dtype)


def towel_model(dtype, solver=cloth.SolverConfig(), **kw):
    kw = dict(dict(fixed=(0, 11)), **kw)
    return cloth.make_model(mesh.grid(12, 12, (0.5, 0.5), "xy"), k_stretch=1000.0,
                            k_bend=0.03, density=0.2, dt=2e-3, solver=solver,
                            dtype=dtype, **kw)


# ------------------------------------------------------------------ meshes, errors


def test_builders_match_the_task_meshes():
    disc = mesh.hex_disc(8, 0.125)
    assert (disc.n_vertices, disc.n_faces) == (217, 384)
    v = disc.vertices
    np.testing.assert_allclose(v[[169, 181, 193, 205]],
                               [[0, 0, 1], [1, 0, 0], [0, 0, -1], [-1, 0, 0]], rtol=0, atol=1e-12)
    np.testing.assert_allclose(v[[0, 1, 4, 7, 13, 19, 28, 37, 49, 76, 109, 148], 0], 0,
                               rtol=0, atol=1e-12)  # the fold hinge lies on the z axis
    towel = mesh.grid(12, 12, (0.5, 0.5))
    assert (towel.n_vertices, towel.n_faces) == (144, 242)
    np.testing.assert_allclose(towel.vertices[[0, 11], 1], 0.5, rtol=1e-15)  # top corners
    strip = mesh.mobius(20, 4)
    topo = mesh.build_topology(strip)
    # A closed strip: every vertex on one of the two boundary rows has degree 4 ...
    # and a Möbius strip has a single boundary loop of length 2 n_u.
    counts = {}
    for tri in strip.faces.tolist():
        for a, b in ((tri[0], tri[1]), (tri[1], tri[2]), (tri[2], tri[0])):
            counts[frozenset((a, b))] = counts.get(frozenset((a, b)), 0) + 1
    boundary = [e for e, c in counts.items() if c == 1]
    assert len(boundary) == 2 * 20
    assert len(topo.hinges) == len(counts) - len(boundary)


def test_load_mesh_roundtrip(tmp_path):
    m = mesh.hex_disc(3, 0.1)
    path = tmp_path / "disc.obj"
    with open(path, "w") as f:
        for p in m.vertices:
            f.write(f"v {p[0]:.17g} {p[1]:.17g} {p[2]:.17g}\n")
        for t in m.faces + 1:
            f.write(f"f {t[0]} {t[1]} {t[2]}\n")
    loaded = mesh.load_mesh(str(path), scale=2.0, translation=(1, 0, 0))
    np.testing.assert_allclose(loaded.vertices, 2 * m.vertices + [1, 0, 0], rtol=0, atol=1e-12)
    np.testing.assert_array_equal(loaded.faces, m.faces)


@pytest.mark.parametrize("vertices, faces, match", [
    ([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 1]],
     [[0, 1, 2], [0, 1, 3], [0, 1, 4]], "non-manifold"),
    ([[0, 0, 0], [1, 0, 0], [2, 0, 0]], [[0, 1, 2]], "degenerate"),
    ([[0, 0, 0], [1, 0, 0], [0, 1, 0], [5, 5, 5]], [[0, 1, 2]], "unreferenced"),
    ([[0, 0, 0], [1, np.nan, 0], [0, 1, 0]], [[0, 1, 2]], "non-finite"),
    ([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 3]], "indices"),
])
def test_bad_meshes_are_rejected(vertices, faces, match):
    with pytest.raises(ValueError, match=match):
        mesh.validate_mesh(np.asarray(vertices, float), np.asarray(faces))


@pytest.mark.parametrize("kw, match", [
    (dict(attach=(0, 99)), "attach"),
    (dict(fixed=(-1,)), "fixed"),
    (dict(k_stretch=0.0), "k_stretch"),
    (dict(k_bend=-1.0), "k_bend"),
    (dict(density=0.0), "density"),
    (dict(attach=(3,), fixed=(3,)), "both attached and fixed"),
])
def test_bad_parameters_are_rejected(kw, match):
    args = dict(k_stretch=10.0, k_bend=0.1, density=0.1)
    args.update(kw)
    with pytest.raises(ValueError, match=match):
        cloth.make_model(mesh.grid(3, 3, (1.0, 1.0)), **args)


def test_bad_step_inputs_are_rejected():
    model = cloth.make_model(mesh.grid(3, 3, (1.0, 1.0)), k_stretch=10.0, k_bend=0.1,
                             density=0.1, attach=(0,))
    state = cloth.init_state(model)
    with pytest.raises(ValueError, match="action"):
        cloth.step(model, state, jnp.zeros((2, 3)))
    with pytest.raises(ValueError, match="f_ext"):
        cloth.step(model, state, jnp.zeros((1, 3)), jnp.zeros((4, 3)))
    with pytest.raises(ValueError, match="x"):
        cloth.init_state(model, x=jnp.full((9, 3), jnp.nan))


# ------------------------------------------------------------------------ patch tests


@pytest.fixture(scope="module")
def patch():
    model = cloth.make_model(mesh.grid(5, 4, (0.4, 0.3), "xy"), k_stretch=300.0,
                             k_bend=0.2, density=0.1)
    grad = jax.jit(lambda m, x: cloth.elastic_gradient(m, x))
    bend = jax.jit(lambda m, x: jax.grad(cloth.bending_energy, 1)(m, x))
    return model, grad, bend


def test_uniform_stretch_gives_the_analytic_membrane_force(patch):
    model, grad, bend = patch
    s1, s2 = 1.1, 0.95
    x = model.rest_x * jnp.array([s1, s2, 1.0])
    f = -np.asarray(grad(model, x))
    v = np.asarray(model.rest_x)
    right, left = np.isclose(v[:, 0], 0.4), np.isclose(v[:, 0], 0.0)
    top, bottom = np.isclose(v[:, 1], 0.3), np.isclose(v[:, 1], 0.0)
    interior = ~(right | left | top | bottom)
    # Traction P = k (F − R) = k diag(s1 − 1, s2 − 1) [N/m] on the rest boundary.
    np.testing.assert_allclose(f[right, 0].sum(), -300.0 * (s1 - 1) * 0.3, rtol=1e-12)
    np.testing.assert_allclose(f[top, 1].sum(), -300.0 * (s2 - 1) * 0.4, rtol=1e-12)
    np.testing.assert_allclose(f[interior], 0.0, rtol=0, atol=FORCE_ATOL)
    np.testing.assert_allclose(f.sum(0), 0.0, rtol=0, atol=FORCE_ATOL)
    # A flat sheet, however stretched in plane, has no bending force.
    np.testing.assert_allclose(bend(model, x), 0.0, rtol=0, atol=FORCE_ATOL)


def test_rigid_motions_produce_no_elastic_force(patch):
    model, grad, _ = patch
    rot = jnp.asarray(scipy_rotation(0.7, [1.0, 2.0, -0.5]))
    bent = model.rest_x.at[:, 2].set(0.3 * model.rest_x[:, 0] ** 2)  # curved rest shape
    curved = cloth.make_model(mesh.ClothMesh(np.asarray(bent), model.faces),
                              k_stretch=300.0, k_bend=0.2, density=0.1)
    for m in (model, curved):
        x = m.rest_x @ rot.T + jnp.array([0.3, -1.0, 2.0])
        np.testing.assert_allclose(grad(m, x), 0.0, rtol=0, atol=FORCE_ATOL)
        assert float(jnp.abs(grad(m, m.rest_x * 1.05)).max()) > 1.0  # and it is active


def scipy_rotation(angle, axis):
    axis = np.asarray(axis) / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


# --------------------------------------------------- independent numpy energy + L-BFGS


def _np_energy_grad(x, ref):
    """Elastic + gravitational energy and gradient, numpy, written independently."""
    f, h = ref["faces"], ref["hinges"]
    g = np.zeros_like(x)
    ds = np.stack([x[f[:, 1]] - x[f[:, 0]], x[f[:, 2]] - x[f[:, 0]]], -1)
    F = ds @ ref["dm_inv"]
    u, s, vt = np.linalg.svd(F, full_matrices=False)
    e_mem = 0.5 * ref["k"] * np.sum(ref["area"] * np.sum((s - 1) ** 2, 1))
    dds = (ref["k"] * ref["area"])[:, None, None] * (F - u @ vt) @ np.swapaxes(ref["dm_inv"], 1, 2)
    np.add.at(g, f[:, 1], dds[..., 0])
    np.add.at(g, f[:, 2], dds[..., 1])
    np.add.at(g, f[:, 0], -dds[..., 0] - dds[..., 1])
    x0, x1, x2, x3 = (x[h[:, i]] for i in range(4))
    e, a, b = x1 - x0, x2 - x0, x3 - x1
    na, nb = np.cross(e, a), np.cross(b, e)
    le = np.linalg.norm(e, axis=1, keepdims=True)
    eh = e / le
    c = np.cross(na, nb)
    S, C = np.sum(eh * c, 1), np.sum(na * nb, 1)
    theta = np.arctan2(S, C)
    # chain rule by hand: S = ê·(na × nb), C = na·nb, na = e × a, nb = b × e
    gs_na, gs_nb = np.cross(nb, eh), np.cross(eh, na)
    gs_e = (c - eh * np.sum(eh * c, 1, keepdims=True)) / le
    gc_na, gc_nb = nb, na

    def through_normals(ge, g_na, g_nb):
        return (ge + np.cross(a, g_na) - np.cross(b, g_nb), -np.cross(e, g_na),
                np.cross(e, g_nb))

    s_e, s_a, s_b = through_normals(gs_e, gs_na, gs_nb)
    c_e, c_a, c_b = through_normals(0 * e, gc_na, gc_nb)
    den = (S * S + C * C)[:, None]
    t_e, t_a, t_b = ((C[:, None] * sg - S[:, None] * cg) / den
                     for sg, cg in ((s_e, c_e), (s_a, c_a), (s_b, c_b)))
    d = theta - ref["theta0"]
    e_bend = 0.5 * ref["kb"] * np.sum(ref["w"] * d * d)
    coef = (ref["kb"] * ref["w"] * d)[:, None]
    np.add.at(g, h[:, 0], coef * (-t_e - t_a))
    np.add.at(g, h[:, 1], coef * (t_e - t_b))
    np.add.at(g, h[:, 2], coef * t_a)
    np.add.at(g, h[:, 3], coef * t_b)
    e_grav = -np.sum(ref["mass"][:, None] * x * ref["gravity"])
    g -= ref["mass"][:, None] * ref["gravity"]
    return e_mem + e_bend + e_grav, g


def _np_dihedral(x, hinges):
    """Signed dihedral angles of the hinges (x0, x1, x2, x3), numpy (as in _np_energy_grad)."""
    x0, x1, x2, x3 = (x[hinges[:, i]] for i in range(4))
    e, a, b = x1 - x0, x2 - x0, x3 - x1
    na, nb = np.cross(e, a), np.cross(b, e)
    eh = e / np.linalg.norm(e, axis=1, keepdims=True)
    return np.arctan2(np.sum(eh * np.cross(na, nb), 1), np.sum(na * nb, 1))


def _np_reference(m: mesh.ClothMesh, k, kb, density, gravity, curved=False):
    """Reference tables built in numpy.  ``curved``: per-face rest frames (from the
    first edge and the face normal) and rest angles from the rest shape, for a curved
    rest mesh; otherwise one plane basis for the whole (flat) mesh and zero rest angles."""
    v, f = m.vertices, m.faces
    if curved:
        e1, e2 = v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]
        t1 = e1 / np.linalg.norm(e1, axis=1, keepdims=True)
        nrm = np.cross(e1, e2)
        t2 = np.cross(nrm / np.linalg.norm(nrm, axis=1, keepdims=True), t1)
        dm = np.stack([np.stack([np.sum(e * t, 1) for e in (e1, e2)], -1)
                       for t in (t1, t2)], 1)  # (F, 2 frame axes, 2 edges)
    else:
        # rest frames from a plane basis (a different construction from the library's)
        normal = np.cross(v[f[0, 1]] - v[f[0, 0]], v[f[0, 2]] - v[f[0, 0]])
        normal /= np.linalg.norm(normal)
        t1 = np.cross(normal, [0.3, 0.5, 0.7])
        t1 /= np.linalg.norm(t1)
        t2 = np.cross(normal, t1)
        p2 = np.stack([v @ t1, v @ t2], -1)
        dm = np.stack([p2[f[:, 1]] - p2[f[:, 0]], p2[f[:, 2]] - p2[f[:, 0]]], -1)
    area = 0.5 * np.abs(np.linalg.det(dm))
    edges = {}
    for tri in f.tolist():
        for i in range(3):
            a, b, o = tri[i], tri[(i + 1) % 3], tri[(i + 2) % 3]
            edges.setdefault((min(a, b), max(a, b)), []).append(o)
    hinges = np.array([(a, b, o[0], o[1]) for (a, b), o in edges.items() if len(o) == 2])
    el = np.linalg.norm(v[hinges[:, 1]] - v[hinges[:, 0]], axis=1)
    tri_area = lambda i, j, q: 0.5 * np.linalg.norm(np.cross(v[j] - v[i], v[q] - v[i]), axis=1)  # noqa: E731
    w = 3 * el**2 / (tri_area(hinges[:, 0], hinges[:, 1], hinges[:, 2])
                     + tri_area(hinges[:, 0], hinges[:, 1], hinges[:, 3]))
    mass = np.zeros(len(v))
    np.add.at(mass, f.ravel(), np.repeat(density * area / 3, 3))
    theta0 = _np_dihedral(v, hinges) if curved else np.zeros(len(hinges))
    return dict(faces=f, hinges=hinges, dm_inv=np.linalg.inv(dm), area=area, k=k, kb=kb,
                w=w, theta0=theta0, mass=mass, gravity=np.asarray(gravity))


def test_numpy_reference_gradient_is_consistent():
    m = mesh.grid(4, 3, (0.3, 0.2), "xz")
    ref = _np_reference(m, 40.0, 0.05, 0.2, (0, -9.8, 0))
    rng = np.random.default_rng(0)
    x = m.vertices + 0.02 * rng.standard_normal(m.vertices.shape)
    e, g = _np_energy_grad(x, ref)
    d = rng.standard_normal(x.shape)
    eps = 1e-6
    fd = (_np_energy_grad(x + eps * d, ref)[0] - _np_energy_grad(x - eps * d, ref)[0]) / (2 * eps)
    np.testing.assert_allclose(np.sum(g * d), fd, rtol=1e-7)
    model = cloth.make_model(m, k_stretch=40.0, k_bend=0.05, density=0.2)
    state = cloth.init_state(model, x=jnp.asarray(x))
    np.testing.assert_allclose(float(cloth.total_energy(model, state)), e, rtol=1e-12)


@pytest.mark.parametrize("case", ["hanging_two_corners", "cantilever"])
def test_static_equilibrium_matches_lbfgs(case):
    if case == "hanging_two_corners":
        m = mesh.grid(5, 5, (0.3, 0.3), "xy")
        pins, k, kb = (0, 4), 50.0, 0.01
    else:  # horizontal plate clamped along its top row: bending carries the load
        m = mesh.grid(5, 4, (0.3, 0.2), "xz")
        pins, k, kb = (0, 1, 2, 3, 4), 200.0, 0.002
    model = cloth.make_model(m, k_stretch=k, k_bend=kb, density=0.2, fixed=pins,
                             solver=TIGHT)
    eq = jax.jit(lambda s: cloth.equilibrium(model, s, None, None, n_steps=60,
                                             pseudo_dt=0.5))
    x_ours = np.asarray(eq(cloth.init_state(model)).x)

    ref = _np_reference(m, k, kb, 0.2, (0, -9.8, 0))
    free = np.setdiff1d(np.arange(m.n_vertices), pins)
    x_full = m.vertices.copy()

    def fun(z):
        x_full[free] = z.reshape(-1, 3)
        e, g = _np_energy_grad(x_full, ref)
        return e, g[free].ravel()

    res = scipy.optimize.minimize(fun, m.vertices[free].ravel(), jac=True,
                                  method="L-BFGS-B",
                                  options=dict(maxiter=20000, maxcor=50, ftol=1e-16,
                                               gtol=1e-13))
    x_ref = m.vertices.copy()
    x_ref[free] = res.x.reshape(-1, 3)
    disp = np.linalg.norm(x_ref - m.vertices)
    assert disp > 1e-2  # the load does deform the sheet
    assert np.linalg.norm(x_ours - x_ref) / disp <= EQUILIBRIUM_RTOL


# ---------------------------------------------------------------- conservation laws


def test_momentum_conserved_and_energy_not_growing_over_1000_steps():
    m = mesh.hex_disc(3, 0.1)
    model = cloth.make_model(m, k_stretch=100.0, k_bend=0.02, density=0.5,
                             gravity=(0, 0, 0), damping=0.0, solver=TIGHT)
    rng = np.random.default_rng(1)
    x0 = m.vertices * np.array([1.1, 1.0, 0.9]) + 0.01 * rng.standard_normal(m.vertices.shape)
    v0 = 0.3 * rng.standard_normal(m.vertices.shape) + np.array([0.2, -0.1, 0.05])
    state = cloth.init_state(model, x=jnp.asarray(x0), v=jnp.asarray(v0))

    def run(s):
        def body(s, _):
            s = cloth.step(model, s)
            return s, (jnp.sum(model.mass[:, None] * s.v, 0), cloth.total_energy(model, s))
        return jax.lax.scan(body, s, None, length=1000)[1]

    mom, energy = jax.jit(run)(state)
    p0 = np.sum(np.asarray(model.mass)[:, None] * v0, 0)
    e0 = float(cloth.total_energy(model, state))
    assert np.abs(np.asarray(mom) - p0).max() <= MOMENTUM_RTOL * np.linalg.norm(p0)
    assert float(jnp.max(energy)) <= e0 * (1 + 1e-12)
    # monotone decay: no step gains energy (every one of the 1,000 steps loses some)
    assert float(jnp.max(jnp.diff(jnp.concatenate([jnp.array([e0]), energy])))) <= 0
    assert float(energy[-1]) < e0  # backward Euler dissipates


# ------------------------------------------------------------- assembled Hessian


@pytest.mark.parametrize("case", ["plate_on_ground", "disc"])
def test_assembled_hessian_matches_autodiff(case):
    """Element-Hessian products (closed-form membrane blocks) and the products of their
    vertex-block assembly equal jvp-of-grad HVPs of g to float64 round-off, the
    Gauss–Newton bending variant equals membrane + k w ∇θ (∇θ · d), and the Jacobi
    preconditioner is 1/|diag H| on free rows."""
    if case == "plate_on_ground":  # some vertices below the ground: penalty active
        m, kw = mesh.grid(5, 4, (0.3, 0.2), "xz"), dict(fixed=(0,), ground_height=-0.01)
    else:
        m, kw = mesh.hex_disc(3, 0.1), {}
    model = cloth.make_model(m, k_stretch=200.0, k_bend=0.05, density=0.3, damping=0.5,
                             **kw)
    rng = np.random.default_rng(3)
    x = jnp.asarray(m.vertices + 0.03 * rng.standard_normal(m.vertices.shape))
    zero = jnp.zeros_like(x)
    p = cloth._Inputs(model, model.rest_x, zero, model.rest_x, zero)
    grad_g = lambda y: cloth._grad_objective(y, p)  # noqa: E731
    d = jnp.asarray(rng.standard_normal(x.shape))

    @jax.jit
    def products(x, d):  # one compilation for every product compared below
        eh, eh_gn = cloth.element_hessian(model, x), cloth.element_hessian(model, x, exact_bending=False)
        blocks = cloth.assemble_hessian(model, eh)
        grad_theta = jax.jacrev(lambda y: cloth.dihedral_angles(model, y))(x)  # (H, n, 3)
        kw_ = model.k_bend * model.hinge_weight
        return dict(
            ref=jax.jvp(grad_g, (x,), (d,))[1],
            elem=cloth.hessian_matvec(model, eh, d),
            blk_exact=cloth.block_matvec(model, blocks, d),
            blk_gn=cloth.block_matvec(model, cloth.assemble_hessian(model, eh_gn), d),
            elem_gn=cloth.hessian_matvec(model, eh_gn, d),
            bend_ref=jax.jvp(lambda y: jax.grad(cloth.bending_energy, 1)(model, y), (x,), (d,))[1],
            gn_ref=jnp.einsum("h,hia,h->ia", kw_, grad_theta, jnp.einsum("hjb,jb->h", grad_theta, d)),
            dense=jax.jacfwd(grad_g)(x),
            jacobi=cloth._jacobi(model, blocks),
        )

    r = products(x, d)
    ref = r["ref"]
    scale = float(jnp.abs(ref).max())
    np.testing.assert_allclose(r["elem"], ref, rtol=0, atol=1e-13 * scale)
    # the vertex-block (ELL) assembly the solver uses: same products
    np.testing.assert_allclose(r["blk_exact"], ref, rtol=0, atol=1e-13 * scale)
    gn_want = ref - r["bend_ref"] + r["gn_ref"]
    np.testing.assert_allclose(r["elem_gn"], gn_want, rtol=0, atol=1e-13 * scale)
    np.testing.assert_allclose(r["blk_gn"], gn_want, rtol=0, atol=1e-13 * scale)

    n = model.n_vertices
    dense = r["dense"].reshape(3 * n, 3 * n)
    free = np.asarray(cloth._free_mask(model, x.dtype))
    want = free / np.abs(np.diag(np.asarray(dense))).reshape(n, 3)
    np.testing.assert_allclose(r["jacobi"], want, rtol=1e-12)


# --------------------------------------------------- convergence and stress, float32


@pytest.fixture(scope="module")
def taco_rollout():
    """The tortilla folded by its rim points at the taco task's speed (200 steps)."""
    tort = tortilla_model(jnp.float32)
    acts = _taco_actions(tort, 200, jnp.float32)
    fin, xs, info = jax.jit(lambda s: _rollout_info(tort, s, acts))(cloth.init_state(tort))
    return tort, acts, fin, xs, info


def test_solver_converges_on_towel_and_tortilla_float32(taco_rollout):
    towel = towel_model(jnp.float32)
    fin_t, _, info_t = jax.jit(lambda s: _rollout_info(towel, s, jnp.zeros((200, 0, 3), jnp.float32)))(
        cloth.init_state(towel))
    tort, acts, fin_c, _, info_c = taco_rollout
    for fin, info, mdl in ((fin_t, info_t, towel), (fin_c, info_c, tort)):
        assert fin.x.dtype == jnp.float32
        assert bool(info.converged.all()), float(info.residual.max())
        assert int(info.n_newton.max()) <= mdl.solver.n_newton
        assert float(info.residual.max()) <= mdl.solver.tol
    # the cloth followed the moving rim points (their own rows are set by construction):
    # every neighbour moved at least 80 % as far, and no incident edge tore (<= 15 %)
    x_fin, x_rest = np.asarray(fin_c.x, np.float64), np.asarray(tort.rest_x, np.float64)
    for rim in (181, 205):
        nbrs = np.unique([v for f in tort.faces if rim in f for v in f if v != rim])
        moved = np.linalg.norm(x_fin - x_rest, axis=1)
        assert moved[rim] > 1.0  # the rim point did travel its (2 + π/2) r path
        assert moved[nbrs].min() >= 0.8 * moved[rim], (rim, moved[nbrs], moved[rim])
        stretch = (np.linalg.norm(x_fin[nbrs] - x_fin[rim], axis=1)
                   / np.linalg.norm(x_rest[nbrs] - x_rest[rim], axis=1))
        assert np.abs(stretch - 1).max() <= 0.15, stretch


def test_stress_towel_dropped_and_tortilla_folded(taco_rollout):
    rot = scipy_rotation(0.35, [1.0, 0.0, 0.3])
    towel_mesh = mesh.grid(12, 12, (0.5, 0.5), "xz")
    v = (towel_mesh.vertices - 0.25) @ rot.T + np.array([0.5, 0.35, 0.5])
    towel = cloth.make_model(mesh.ClothMesh(v, towel_mesh.faces), k_stretch=1000.0,
                             k_bend=0.03, density=0.2, ground_height=0.0,
                             dtype=jnp.float32)
    fin, xs = jax.jit(lambda s: cloth.rollout(towel, s, jnp.zeros((250, 0, 3), jnp.float32),
                                              observe=lambda s: s.x))(
        cloth.init_state(towel))
    tort, _, fin2, xs2, _ = taco_rollout
    for mdl, traj in ((towel, xs), (tort, xs2)):
        assert bool(jnp.isfinite(traj).all())
        ratio, dihedral = jax.jit(jax.vmap(lambda x: cloth.triangle_quality(mdl, x)))(traj[::10])
        assert float(ratio.min()) > 0.5, float(ratio.min())  # no collapsed triangle
        assert float(dihedral.max()) < 0.9 * np.pi  # no folded-over (inverted) hinge
    assert float(xs[:, :, 1].max(1).min()) < 0.05  # it did land ...
    assert float(xs[-1, :, 1].min()) > -0.01  # ... on the ground, not through it


# ------------------------------------------------------------------------ gradients


@pytest.fixture(scope="module")
def grad_scene():
    T = 50
    m = mesh.grid(5, 4, (0.3, 0.2), "xz")
    rng = np.random.default_rng(2)
    a0 = m.vertices[[0, 4]]
    t = np.linspace(0, 1, T)[:, None, None]
    acts = jnp.asarray(a0[None] + t * np.array([[0.05, 0.1, 0.0], [-0.05, 0.1, 0.02]]))
    fext = jnp.asarray(0.01 * rng.standard_normal((T, 20, 3)))
    w = jnp.asarray(rng.standard_normal((20, 3)))
    dirs = (jnp.asarray(rng.standard_normal(acts.shape)),
            jnp.asarray(rng.standard_normal(fext.shape)))
    return m, acts, fext, w, dirs


# The implicit adjoint is exact for the exact minimiser: converge tightly.  The unrolled
# gradient is exact for whatever is computed: a small fixed budget (tol = 0) suffices.
GRAD_SOLVERS = dict(
    implicit=TIGHT,
    unrolled=cloth.SolverConfig(n_newton=2, n_cg=20, tol=0.0, cg_rtol=0.0,
                                adjoint="unrolled"))


@pytest.mark.parametrize("adjoint", [
    "implicit",
    # compiling reverse mode through the nested Newton/CG scans is slow (minutes on a
    # loaded 2-core machine): marked slow, deselect with -m "not slow".
    pytest.param("unrolled", marks=pytest.mark.slow),
])
def test_gradients_match_finite_differences(grad_scene, adjoint):
    m, acts, fext, w, (da, df) = grad_scene
    model = cloth.make_model(m, k_stretch=200.0, k_bend=0.05, density=0.3, damping=0.5,
                             attach=(0, 4), fixed=(19,),
                             solver=GRAD_SOLVERS[adjoint])
    s0 = cloth.init_state(model)

    def loss(acts, fext, k):
        fin = cloth.rollout(model.replace(k_stretch=k), s0, acts, fext)[0]
        return jnp.sum(w * fin.x) + jnp.sum(fin.v ** 2)

    # One compilation: the finite differences use the value half of value_and_grad
    # (the same forward computation as the loss alone).
    value_and_grad = jax.jit(jax.value_and_grad(loss, argnums=(0, 1, 2)))
    f = lambda *a: value_and_grad(*a)[0]  # noqa: E731
    g = value_and_grad(acts, fext, model.k_stretch)[1]
    k, eps = model.k_stretch, 1e-6
    fd_a = (f(acts + eps * da, fext, k) - f(acts - eps * da, fext, k)) / (2 * eps)
    fd_f = (f(acts, fext + eps * df, k) - f(acts, fext - eps * df, k)) / (2 * eps)
    fd_k = (f(acts, fext, k * (1 + eps)) - f(acts, fext, k * (1 - eps))) / (2 * eps * k)
    for ad, fd in ((jnp.sum(g[0] * da), fd_a), (jnp.sum(g[1] * df), fd_f), (g[2], fd_k)):
        assert abs(float(ad) - float(fd)) <= GRAD_RTOL * abs(float(fd)), (float(ad), float(fd))


# ------------------------------------------------------------- contract (issue 12)


def _small_model(**kw):
    args = dict(k_stretch=50.0, k_bend=0.01, density=0.2, attach=(0,), solver=TIGHT)
    args.update(kw)
    return cloth.make_model(mesh.grid(3, 3, (0.2, 0.2), "xy"), **args)


def test_params_roundtrip_and_shape_errors():
    model = _small_model(ground_height=-1.0, damping=0.3)
    params = cloth.get_params(model)
    assert all(isinstance(a, jax.Array) for a in jax.tree.leaves(params))
    chex.assert_trees_all_close(cloth.get_params(cloth.apply_params(model, params)), params,
                                rtol=0, atol=0)
    doubled = jax.tree.map(lambda a: 2 * a, params)
    m2 = cloth.apply_params(model, doubled)
    chex.assert_trees_all_close(cloth.get_params(m2), doubled, rtol=0, atol=0)
    np.testing.assert_allclose(m2.mass, 2 * model.mass, rtol=1e-15)  # density drives mass
    assert (m2.faces_t, m2.attach, m2.solver) == (model.faces_t, model.attach, model.solver)
    for name, bad in (("gravity", jnp.zeros(2)), ("dt", jnp.zeros(1)),
                      ("ground_stiffness", jnp.zeros((2, 2)))):
        with pytest.raises(ValueError, match=f"params.{name}"):
            cloth.apply_params(model, params.replace(**{name: bad}))
    with pytest.raises(ValueError, match="ClothParams"):
        cloth.apply_params(model, {"k_stretch": 1.0})
    # the parameters are data, not compile-time constants: new values, no new trace
    @jax.jit
    @chex.assert_max_traces(n=1)
    def step_with(params, state):
        return cloth.step(cloth.apply_params(model, params), state, model.rest_x[:1])

    s0 = cloth.init_state(model)
    x_a = step_with(params, s0).x
    x_b = step_with(params.replace(k_stretch=3 * params.k_stretch, dt=0.5 * params.dt), s0).x
    assert float(jnp.abs(x_a - x_b).max()) > 0


def test_rollout_contract_observe_checkpoint_and_state_gradient():
    model = _small_model()
    s0 = cloth.init_state(model)
    T = 6
    acts = jnp.asarray(np.asarray(model.rest_x)[[0]][None]
                       + np.linspace(0, 0.02, T)[:, None, None] * np.array([1.0, 0.0, 0.5]))
    w = jnp.asarray(np.random.default_rng(4).standard_normal((model.n_vertices, 3)))

    def loss(s, policy):
        fin, obs = cloth.rollout(model, s, acts, checkpoint=policy,
                                 observe=lambda s: (s.x[4], s.residual))
        return jnp.sum(w * fin.x) + jnp.sum(fin.v ** 2), (fin, obs)

    (val, (fin, (x4, res))), grad = jax.jit(jax.value_and_grad(
        lambda s: loss(s, "none"), has_aux=True))(s0)
    chex.assert_shape((x4, res), ((T, 3), (T,)))
    np.testing.assert_array_equal(x4[-1], fin.x[4])
    assert float(res.max()) <= TIGHT.tol and float(fin.n_unconverged) == 0
    # the gradient w.r.t. a ClothState is a ClothState of float leaves (no int leaves)
    assert isinstance(grad, cloth.ClothState)
    assert all(jnp.issubdtype(a.dtype, jnp.floating) for a in jax.tree.leaves(grad))
    assert float(jnp.abs(grad.x).max()) > 0 and float(jnp.abs(grad.v).max()) > 0
    # a checkpoint policy changes what reverse mode stores, not the result (the
    # policies' gradients are tested with the MPM rollout, test_mpm.py)
    fin2, (x4_2, _) = jax.jit(lambda s: loss(s, "sqrt")[1])(s0)
    chex.assert_trees_all_close(fin2, fin, rtol=1e-13, atol=0)
    np.testing.assert_allclose(x4_2, x4, rtol=1e-13)
    # observe=None gives None; n_steps alone on a model without attachments
    free = _small_model(attach=())
    fin_f, obs_f = jax.jit(lambda s: cloth.rollout(free, s, n_steps=3))(cloth.init_state(free))
    assert obs_f is None and float(fin_f.x[:, 1].mean()) < float(free.rest_x[:, 1].mean())


def test_rollout_and_step_reject_bad_inputs():
    model = _small_model()
    s0 = cloth.init_state(model)
    with pytest.raises(ValueError, match="n_steps"):
        cloth.rollout(_small_model(attach=()), s0)
    with pytest.raises(ValueError, match="f_ext"):
        cloth.rollout(model, s0, jnp.zeros((4, 1, 3)), jnp.zeros((5, 9, 3)))
    with pytest.raises(ValueError, match="action"):
        cloth.step(model, s0)  # attachments need targets
    with pytest.raises(ValueError, match="action"):
        cloth.step(_small_model(attach=()), s0, jnp.zeros((1, 3)))  # none to take one
    with pytest.raises(ValueError, match="state.x"):
        cloth.step(model, s0.replace(x=s0.x[:4]), jnp.zeros((1, 3)))
    with pytest.raises(ValueError, match="project_psd"):
        _small_model(solver=cloth.SolverConfig(project_psd="sometimes"))


# Parameter-gradient checks: each ClothParams field (every component of gravity), x0
# and v0 against central differences.  FD step: 1e-5 relative (truncation ~1e-10); the
# solve tolerance 1e-10 m/s² then contributes ~1e-7 relative.
PARAM_GRAD_RTOL = 1e-5


def test_parameter_gradients_match_finite_differences():
    """A plate resting on the ground at its rest depth (penalty active throughout),
    two corners pulled up and apart, damping, a tilted gravity, random v0 and f_ext:
    every parameter group changes the final state."""
    T, kappa, g = 30, 2e3, 9.8
    m = mesh.grid(5, 4, (0.3, 0.2), "xz")
    rng = np.random.default_rng(5)
    x0 = (m.vertices + np.array([0.0, -g / kappa, 0.0])
          + 0.0005 * rng.standard_normal(m.vertices.shape) * np.array([1.0, 0.3, 1.0]))
    v0 = 0.02 * rng.standard_normal(m.vertices.shape)
    attach = (0, 4)
    t = np.linspace(0, 1, T)[:, None, None]
    acts = jnp.asarray(x0[list(attach)][None]
                       + t * np.array([[-0.02, 0.03, 0.0], [0.02, 0.03, 0.01]]))
    fext = jnp.asarray(0.002 * rng.standard_normal((T, 20, 3)))
    w = jnp.asarray(rng.standard_normal((20, 3)))
    model = cloth.make_model(m, k_stretch=200.0, k_bend=0.02, density=0.3, damping=2.0,
                             attach=attach, gravity=(0.3, -g, -0.2), ground_height=0.0,
                             ground_stiffness=kappa, dt=4e-3, solver=TIGHT)

    def loss(params, x0, v0):
        mdl = cloth.apply_params(model, params)
        fin, lowest = cloth.rollout(mdl, cloth.init_state(mdl, x=x0, v=v0), acts, fext,
                                    observe=lambda s: jnp.min(s.x[:, 1]))
        return jnp.sum(w * fin.x) + jnp.sum(fin.v ** 2), (fin.n_unconverged, lowest)

    value_and_grad = jax.jit(jax.value_and_grad(loss, argnums=(0, 1, 2), has_aux=True))
    f = lambda *a: float(value_and_grad(*a)[0][0])  # noqa: E731
    p0, x0, v0 = cloth.get_params(model), jnp.asarray(x0), jnp.asarray(v0)
    (val, (n_bad, lowest)), (g_p, g_x, g_v) = value_and_grad(p0, x0, v0)
    assert float(n_bad) == 0
    assert float(lowest.max()) < 0  # some vertex in ground contact at every step
    eps = 1e-5
    for name in cloth.ClothParams.__dataclass_fields__:
        base = np.asarray(getattr(p0, name))
        for idx in np.ndindex(base.shape):
            h = eps * max(abs(float(base[idx])), 1e-2)
            plus, minus = base.copy(), base.copy()
            plus[idx] += h
            minus[idx] -= h
            fd = (f(p0.replace(**{name: jnp.asarray(plus)}), x0, v0)
                  - f(p0.replace(**{name: jnp.asarray(minus)}), x0, v0)) / (2 * h)
            ad = float(np.asarray(getattr(g_p, name))[idx])
            # the parameter matters (a dropped dependence would give 0 == 0) ...
            assert abs(fd) * max(abs(float(base[idx])), 1e-2) > 1e-4 * abs(float(val)), (name, idx)
            # ... and its gradient matches, component by component
            assert abs(ad - fd) <= PARAM_GRAD_RTOL * abs(fd), (name, idx, ad, fd)
    for arg, grad in ((1, g_x), (2, g_v)):
        d = jnp.asarray(rng.standard_normal(x0.shape))
        args_p, args_m = [p0, x0, v0], [p0, x0, v0]
        args_p[arg] = args_p[arg] + 1e-6 * d
        args_m[arg] = args_m[arg] - 1e-6 * d
        fd = (f(*args_p) - f(*args_m)) / 2e-6
        ad = float(jnp.sum(grad * d))
        assert abs(ad - fd) <= PARAM_GRAD_RTOL * abs(fd), (arg, ad, fd)


# ------------------------------------------------------------------ buckling (issue 16)
#
# A 1 m × 2 cm strip (41 × 2 vertices, k_stretch 5e3 N/m, 0.2 kg/m², float64) pinned at
# both ends, the ends moved 20 % closer: at once with k_bend 1e-3 J, or over 100 steps
# with k_bend 1e-7 J.  The membrane is compressed, its Hessian indefinite, and the strip
# buckles; before the line search and the PSD projection every Newton solve failed
# from then on (residual 1e6-1e7 m/s²) and the strip flew metres away.

STRIP_ATTACH = (0, 41, 40, 81)  # the two vertices at each end
STRIP_SOLVER = cloth.SolverConfig(n_newton=30, n_cg=300, tol=1e-6, cg_rtol=1e-3)


def _strip(case, n_steps, solver=STRIP_SOLVER, n_move=100):
    m = mesh.grid(41, 2, (1.0, 0.02), "xz")
    model = cloth.make_model(m, k_stretch=5e3, k_bend=1e-3 if case == "sudden" else 1e-7,
                             density=0.2, attach=STRIP_ATTACH, solver=solver,
                             dtype=jnp.float64)
    inward = np.array([[0.1, 0, 0]] * 2 + [[-0.1, 0, 0]] * 2)
    frac = np.ones(n_steps) if case == "sudden" else np.clip(np.arange(1, n_steps + 1) / n_move, 0, 1)
    acts = jnp.asarray(m.vertices[list(STRIP_ATTACH)][None] + frac[:, None, None] * inward[None])
    return model, acts


@pytest.mark.parametrize("case, n_steps", [("sudden", 150), ("gradual", 200)])
def test_buckling_strip_stays_bounded_converged_and_dissipative(case, n_steps):
    model, acts = _strip(case, n_steps)

    def body(s, a):
        s, info = cloth.step_with_info(model, s, a)
        return s, (s.x, cloth.total_energy(model, s), info)

    fin, (xs, energy, info) = jax.jit(lambda s: jax.lax.scan(body, s, acts))(
        cloth.init_state(model))
    xs, energy = np.asarray(xs), np.asarray(energy)
    assert np.isfinite(xs).all()
    # bounded: between the rest ends, within 0.4 m of the rest plane (a 1 m strip
    # compressed to 0.8 m buckles by ~0.3 m) and near its width across
    assert xs[..., 0].min() >= -0.01 and xs[..., 0].max() <= 1.01
    assert np.abs(xs[..., 1]).max() <= 0.4 and np.abs(xs[..., 2] - 0.01).max() <= 0.1
    assert np.abs(xs[-1, :, 1]).max() > 0.05  # ... and it did buckle
    # converged at every step, and the final state says so
    assert bool(info.converged.all()), np.asarray(info.residual).max()
    assert float(fin.n_unconverged) == 0
    cloth.check_converged(fin)
    # every solve lowered the incremental potential; the energy never grew once the
    # ends stopped (at once: from the first step; gradually: after n_move = 100 steps)
    assert float(info.potential_change.max()) <= 0
    start = 0 if case == "sudden" else 100
    assert np.diff(energy[start:]).max() <= 0, np.diff(energy[start:]).max()


def test_each_newton_iteration_decreases_the_incremental_potential():
    """First step of the sudden strip (the jump inverts the end triangles): g after 2
    Newton iterations is below g after 1.  The full Newton step of the second iteration
    raises g (by ~8 J): the line search must halve it."""
    changes, halvings = [], []
    for n in (1, 2):
        model, acts = _strip("sudden", 1, dataclasses.replace(STRIP_SOLVER, n_newton=n))
        info = jax.jit(lambda s, a: cloth.step_with_info(model, s, a)[1])(
            cloth.init_state(model), acts[0])
        changes.append(float(info.potential_change))
        halvings.append(int(info.n_backtrack))
    assert changes[0] < 0 and changes[1] <= changes[0], changes
    assert halvings[1] > 0


def test_unconverged_solves_are_counted_and_reported():
    """Too small a budget for the sudden strip: the count of failed solves is carried
    to the rollout's final state, and check_converged raises (or warns)."""
    solver = dataclasses.replace(STRIP_SOLVER, n_newton=2)
    model, acts = _strip("sudden", 10, solver)
    s0 = cloth.init_state(model)
    fin, res = jax.jit(lambda s: cloth.rollout(model, s, acts, observe=lambda s: s.residual))(s0)
    n_bad = int(np.sum(np.asarray(res) > solver.tol))
    assert n_bad > 0 and float(fin.n_unconverged) == n_bad
    with pytest.raises(cloth.ClothNotConvergedError, match="above the solver tolerance"):
        cloth.check_converged(fin)
    with pytest.warns(RuntimeWarning, match="above the solver tolerance"):
        cloth.check_converged(fin, warn=True)
    cloth.check_converged(s0)  # an initial state is fine
    with pytest.raises(cloth.ClothNotConvergedError, match="not finite"):
        cloth.check_converged(s0.replace(x=s0.x.at[0, 0].set(jnp.nan)))


def test_projected_membrane_hessian_is_the_clamped_eigendecomposition():
    """Closed-form projection vs numpy: each face's f-space Hessian of k A/2 Σ(σ−1)²
    from jax.hessian of an SVD (independent of the closed forms), its eigenvalues
    clamped at 0 with numpy.linalg.eigh, mapped to the corners."""
    m = mesh.grid(5, 4, (0.3, 0.2), "xz")
    model = cloth.make_model(m, k_stretch=200.0, k_bend=0.05, density=0.3)
    rng = np.random.default_rng(6)
    x = m.vertices * np.array([0.8, 1.0, 1.15]) + 0.015 * rng.standard_normal(m.vertices.shape)
    ours = np.asarray(jax.jit(lambda x: cloth.element_hessian(model, x, project_psd=True).mem)(
        jnp.asarray(x)))
    exact = np.asarray(jax.jit(lambda x: cloth.element_hessian(model, x).mem)(jnp.asarray(x)))

    def psi(f6):  # f6 = (f1, f2) flattened column by column
        sig = jnp.linalg.svd(f6.reshape(2, 3).T, compute_uv=False)
        return 0.5 * jnp.sum((sig - 1.0) ** 2)

    hess = jax.jit(jax.vmap(jax.hessian(psi)))
    dm_inv, area = np.asarray(model.tri_dm_inv), np.asarray(model.tri_area)
    f = m.faces
    d = np.stack([x[f[:, 1]] - x[f[:, 0]], x[f[:, 2]] - x[f[:, 0]]], -1)  # (F, 3, 2)
    F = d @ dm_inv
    hf = np.asarray(hess(jnp.asarray(np.swapaxes(F, 1, 2).reshape(-1, 6))))
    lam, vec = np.linalg.eigh(hf)
    n_negative = int((lam < -1e-9).any(axis=1).sum())
    assert n_negative > 5  # compression made many faces indefinite
    hf_plus = np.einsum("fik,fk,fjk->fij", vec, np.maximum(lam, 0.0), vec)
    g = np.concatenate([-(dm_inv[:, :1] + dm_inv[:, 1:]), dm_inv], 1)  # (F, 3 corners, 2)
    gmap = np.einsum("fap,ij->fpiaj", g, np.eye(3)).reshape(-1, 6, 9)
    want = 200.0 * area[:, None, None] * np.einsum("fpa,fpq,fqb->fab", gmap, hf_plus, gmap)
    got = np.moveaxis(ours, -1, 0)
    scale = np.abs(want).max()
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-10 * scale)
    # and the exact blocks are the unclamped ones (so the projection changed them)
    want_exact = 200.0 * area[:, None, None] * np.einsum("fpa,fpq,fqb->fab", gmap, hf, gmap)
    np.testing.assert_allclose(np.moveaxis(exact, -1, 0), want_exact, rtol=0, atol=1e-10 * scale)
    assert np.abs(got - np.moveaxis(exact, -1, 0)).max() > 1e-3 * scale


# ------------------------------------------------------ physics oracles (issue 16)


def test_ground_rest_depth_is_g_over_kappa():
    """A sheet lying on a tilted ground plane, gravity along −n: every vertex settles at
    depth |g|/κ below it (the penalty κ m d balances m |g|; the membrane is unloaded)."""
    normal = np.array([0.3, 1.0, -0.2]) / np.linalg.norm([0.3, 1.0, -0.2])
    axis = np.cross([0.0, 1.0, 0.0], normal)
    rot = scipy_rotation(np.arccos(normal[1]), axis)
    flat = mesh.grid(5, 5, (0.3, 0.3), "xz")
    height, kappa, g = 0.1, 500.0, 9.81
    v = (flat.vertices - 0.15) @ rot.T + (height + 0.02) * normal  # 2 cm above the plane
    model = cloth.make_model(mesh.ClothMesh(v, flat.faces), k_stretch=300.0, k_bend=0.01,
                             density=0.2, gravity=tuple(-g * normal), ground_height=height,
                             ground_normal=tuple(normal), ground_stiffness=kappa,
                             solver=TIGHT)
    eq = jax.jit(lambda s: cloth.equilibrium(model, s, n_steps=40))(cloth.init_state(model))
    depth = height - np.asarray(eq.x) @ normal
    np.testing.assert_allclose(depth, g / kappa, rtol=1e-9)
    cloth.check_converged(eq)


def test_damping_decay_matches_the_closed_form():
    """A rigidly translating sheet (no elastic force, no gravity): implicit damping gives
    m (v' − v)/h = −c m v', i.e. v_n = v_0 (1 + c h)^-n, and e^{−c t} to O(c² h t)."""
    c, h, n = 3.0, 2e-3, 200
    model = cloth.make_model(mesh.hex_disc(3, 0.1), k_stretch=100.0, k_bend=0.02,
                             density=0.5, damping=c, gravity=(0, 0, 0), dt=h, solver=TIGHT)
    v0 = np.array([0.4, -0.2, 0.1])
    s0 = cloth.init_state(model, v=jnp.broadcast_to(jnp.asarray(v0), model.rest_x.shape))
    _, vs = jax.jit(lambda s: cloth.rollout(model, s, n_steps=n, observe=lambda s: s.v))(s0)
    vs = np.asarray(vs)
    want = v0 * (1 + c * h) ** -np.arange(1, n + 1)[:, None]
    np.testing.assert_allclose(vs, np.broadcast_to(want[:, None], vs.shape), rtol=1e-10,
                               atol=0)
    t = n * h
    ratio = vs[-1, 0, 0] / v0[0]
    assert abs(ratio / np.exp(-c * t) - 1) <= c * c * h * t  # leading term c² h t / 2


def test_curved_rest_shape_matches_the_reference_energy():
    """A saddle-shaped rest mesh (every hinge bent at rest): energy and forces
    at perturbed states against the numpy reference with per-face rest frames and rest
    angles measured on the rest shape."""
    flat = mesh.grid(6, 5, (0.3, 0.24), "xz")
    v = flat.vertices.copy()
    u, w = v[:, 0] - 0.15, v[:, 2] - 0.12
    v[:, 1] = 2.0 * u * u - 1.5 * w * w + 1.2 * u * w
    curved = mesh.ClothMesh(v, flat.faces)
    k, kb, rho = 80.0, 0.05, 0.2
    model = cloth.make_model(curved, k_stretch=k, k_bend=kb, density=rho)
    ref = _np_reference(curved, k, kb, rho, (0, -9.8, 0), curved=True)
    assert np.abs(ref["theta0"]).min() > 0.05  # every hinge is bent at rest
    np.testing.assert_allclose(np.sort(np.abs(np.asarray(model.hinge_angle))),
                               np.sort(np.abs(ref["theta0"])), rtol=1e-12)
    np.testing.assert_allclose(np.asarray(model.mass), ref["mass"], rtol=1e-12)
    energy_grad = jax.jit(lambda x: (
        cloth.total_energy(model, cloth.ClothState(x=x, v=jnp.zeros_like(x),
                                                   residual=jnp.zeros(()),
                                                   n_unconverged=jnp.zeros(()))),
        cloth.elastic_gradient(model, x) - model.mass[:, None] * model.gravity))
    rng = np.random.default_rng(7)
    for amp in (0.0, 0.005, 0.012):  # small enough that no θ − θ̄ wraps past ±π
        x = v + amp * rng.standard_normal(v.shape)
        e, grad = energy_grad(jnp.asarray(x))
        e_ref, g_ref = _np_energy_grad(x, ref)
        np.testing.assert_allclose(float(e), e_ref, rtol=1e-12)
        np.testing.assert_allclose(grad, g_ref, rtol=0, atol=1e-12 * np.abs(g_ref).max())
    # the rest shape is a minimum of the elastic energy: no elastic force there
    np.testing.assert_allclose(jax.jit(lambda x: cloth.elastic_gradient(model, x))(model.rest_x),
                               0.0, rtol=0, atol=FORCE_ATOL)
