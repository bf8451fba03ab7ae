"""Tests of softmac_jax.math: safe helpers, the signed small-matrix SVD and the
isotropic-function map with its custom adjoint.

The SVD is checked for reconstruction, orthogonality, proper rotations, sorting
and the sign convention on random, repeated (F = I, two equal values),
near-zero and inverted matrices in 2D and 3D, float32 and float64.
``isotropic_map`` is checked against a direct fixed-corotated formula (R from
numpy's LAPACK SVD) and its gradient against central finite differences in
float64, including at F = I and at two equal singular values.  mpm's
fixed-corotated stress (polar fast path and SVD fallback, the branch taken
asserted) is checked against scipy.linalg.polar and its gradient against
central differences.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from softmac_jax import math as smath
from softmac_jax.math import isotropic_map, svd

DIMS = (2, 3)
DTYPES = (np.float32, np.float64)
# Reconstruction / orthogonality / determinant errors, relative to |F|: the 2x2
# closed form and the 3x3 Jacobi (6 sweeps in float64, 4 in float32) measured
# <= 1.5e-15 / 7.3e-7 (a few ulps of eps = 2.2e-16 / 1.2e-7); 10x margin.
SVD_RTOL = {np.float64: 1e-14, np.float32: 5e-6}
# Singular values vs numpy's LAPACK SVD, relative to |F| (measured <= 6.4e-16 / 3e-7).
SV_RTOL = {np.float64: 1e-14, np.float32: 5e-6}
# The 3x3 SVD diagonalises F^T F, whose eigenvalues resolve singular values only
# down to ~sqrt(eps) |F|: a singular value of 1e-9 |F| comes out with an error
# ~1e-9 |F| in float64 (measured 8.7e-10).  Cases with a singular value in
# (0, sqrt(eps) |F|) are held to this looser bound (finite, and accurate to
# well below any deformation the MPM can resolve).
NEAR_SINGULAR_RTOL = {np.float64: 10 * np.sqrt(np.finfo(np.float64).eps), np.float32: 5e-6}
# Central differences in float64 at FD_STEP: truncation ~ h^2 |f'''| ~ 1e-12,
# round-off ~ eps |f| / h ~ 1e-10 (|f| ~ 1e2 here), well below FD_RTOL.
FD_STEP = 1e-6
FD_RTOL = 1e-7
# isotropic_map value vs the direct formula (both exact up to round-off).
ISO_RTOL = {np.float64: 1e-11, np.float32: 2e-5}


def _rot(dim, rng):
    q, r = np.linalg.qr(rng.normal(size=(dim, dim)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


def _with_sv(s, rng):
    """U diag(s) V^T with random proper rotations U, V."""
    d = len(s)
    return _rot(d, rng) @ np.diag(s) @ _rot(d, rng).T


def _cases(dim, seed=0):
    """Named batches of matrices (n, d, d) in float64."""
    rng = np.random.default_rng(seed)
    eye = np.eye(dim)
    ones = np.ones(dim)
    cases = {
        "random": rng.normal(size=(64, dim, dim)),
        "near_identity": eye + 1e-3 * rng.normal(size=(16, dim, dim)),
        "identity": np.broadcast_to(eye, (4, dim, dim)).copy(),
        "scaled_rotation": np.stack([1.7 * _rot(dim, rng) for _ in range(8)]),
        "two_equal": np.stack([_with_sv(np.r_[2.0, 2.0, 0.5][:dim] if dim == 3 else [1.3, 1.3], rng) for _ in range(8)]),
        "two_equal_low": np.stack([_with_sv(np.r_[2.0, 0.7, 0.7][:dim] if dim == 3 else [0.7, 0.7], rng) for _ in range(8)]),
        "zero": np.zeros((2, dim, dim)),
        "rank_one": np.stack([np.outer(rng.normal(size=dim), rng.normal(size=dim)) for _ in range(8)]),
        "near_zero": np.stack([_with_sv(np.r_[1.0, 1e-9, 0.0][:dim] if dim == 3 else [1.0, 1e-9], rng) for _ in range(8)]),
        "tiny": 1e-10 * rng.normal(size=(4, dim, dim)),
        "inverted": np.stack([_with_sv(np.r_[1.5, 0.8, -0.3][:dim] if dim == 3 else [1.2, -0.4], rng) for _ in range(8)]),
        "reflection": np.broadcast_to(np.diag(np.r_[ones[:-1], -1.0]), (2, dim, dim)).copy(),
        "inverted_equal": np.stack([_with_sv(np.r_[1.0, 1.0, -1.0][:dim] if dim == 3 else [1.0, -1.0], rng) for _ in range(4)]),
    }
    return cases


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("dim", DIMS)
def test_svd_properties(dim, dtype):
    cases = _cases(dim)
    names = list(cases)
    F64 = np.concatenate([cases[k] for k in names])
    label = np.concatenate([[k] * len(cases[k]) for k in names])
    F = jnp.asarray(F64, dtype)
    U, s, V = jax.jit(svd)(F)
    assert U.dtype == s.dtype == V.dtype == dtype
    U, s, V = (np.asarray(a, np.float64) for a in (U, s, V))
    Fd = np.asarray(F, np.float64)
    scale = np.maximum(np.linalg.norm(Fd, axis=(1, 2)), np.finfo(dtype).tiny)
    ref = np.linalg.svd(Fd, compute_uv=False)
    near_singular = np.any((ref > 0) & (ref < np.sqrt(np.finfo(np.float64).eps) * scale[:, None]), -1)
    tol = np.where(near_singular, NEAR_SINGULAR_RTOL[dtype], SVD_RTOL[dtype])
    sv_tol = np.where(near_singular, NEAR_SINGULAR_RTOL[dtype], SV_RTOL[dtype])
    eye = np.eye(dim)

    rec = np.einsum("nij,nj,nkj->nik", U, s, V)
    err = np.linalg.norm(rec - Fd, axis=(1, 2)) / scale
    assert np.all(err <= tol), (label[err > tol], err.max())
    for Q, name in ((U, "U"), (V, "V")):
        orth = np.linalg.norm(np.einsum("nji,njk->nik", Q, Q) - eye, axis=(1, 2))
        assert np.all(orth <= SVD_RTOL[dtype]), (name, label[np.argmax(orth)], orth.max())
        det = np.linalg.det(Q)
        assert np.all(np.abs(det - 1.0) <= SVD_RTOL[dtype]), (name, label[np.argmax(np.abs(det - 1))])
    # Sorted by magnitude; only the last value may be negative, with det F's sign.
    slack = (tol * scale)[:, None]
    assert np.all(s[:, :-1] >= -slack), label[np.any(s[:, :-1] < -slack, -1)]
    mag = np.abs(s)
    assert np.all(mag[:, :-1] >= mag[:, 1:] - slack)
    bad = np.any(np.abs(mag - ref) > (sv_tol * scale)[:, None], -1)
    assert not np.any(bad), label[bad]
    detF = np.linalg.det(Fd)
    clear = np.abs(detF) > 1e-3 * scale**dim
    assert np.all(np.sign(s[clear, -1]) == np.sign(detF[clear]))
    inv = np.isin(label, ["inverted", "reflection", "inverted_equal"])
    assert np.all(s[inv, -1] < 0)
    assert np.all(np.isfinite(U)) and np.all(np.isfinite(V)) and np.all(np.isfinite(s))


def test_svd_rejects_bad_size():
    with pytest.raises(ValueError, match="2x2 or 3x3"):
        svd(jnp.zeros((3, 4, 4)))


def test_svd_has_no_gradient():
    F = jnp.asarray(np.random.default_rng(1).normal(size=(4, 2, 2)))
    g = jax.jit(jax.grad(lambda F: jnp.sum(svd(F)[1])))(F)
    assert np.all(np.asarray(g) == 0.0)


# ---------------------------------------------------------------------------
# isotropic_map: fixed-corotated first Piola-Kirchhoff stress
# ---------------------------------------------------------------------------


def _corotated_spectral(s, p):
    """diag of P for fixed corotated: 2 mu (s - 1) + lam (J - 1) cof(s)."""
    d = s.shape[-1]
    J = jnp.prod(s)
    cof = jnp.stack([jnp.prod(jnp.stack([s[k] for k in range(d) if k != i])) for i in range(d)])
    return (2.0 * p["mu"] * (s - 1.0) + p["lam"] * (J - 1.0) * cof)[None]


def _corotated_direct(F, mu, lam):
    """P = 2 mu (F - R) + lam (J - 1) J F^-T with R = U V^T from numpy's LAPACK SVD
    (float64 on the host: an independent reference, and no eager JAX compilations)."""
    F, mu, lam = (np.asarray(a, np.float64) for a in (F, mu, lam))
    U, _, Vt = np.linalg.svd(F)
    R = U @ Vt
    J = np.linalg.det(F)
    FinvT = np.swapaxes(np.linalg.inv(F), -1, -2)
    return 2.0 * mu[:, None, None] * (F - R) + (lam * (J - 1.0) * J)[:, None, None] * FinvT


def _params(n, dtype, seed=0):
    rng = np.random.default_rng(seed)
    return dict(mu=jnp.asarray(rng.uniform(50, 150, n), dtype), lam=jnp.asarray(rng.uniform(20, 200, n), dtype))


def _positive_cases(dim, seed=0):
    """Matrices with det > 0 (where R = U V^T is the rotation of the polar decomposition)."""
    rng = np.random.default_rng(seed)
    eye = np.eye(dim)
    F = eye + 0.3 * rng.normal(size=(32, dim, dim))
    F = F[np.linalg.det(F) > 0.1]
    two = [_with_sv(np.r_[1.4, 1.4, 0.6][:dim] if dim == 3 else [1.4, 1.4], rng) for _ in range(4)]
    return np.concatenate([F, np.broadcast_to(eye, (2, dim, dim)), two])


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("dim", DIMS)
def test_isotropic_map_value_matches_direct(dim, dtype):
    F64 = _positive_cases(dim)
    F = jnp.asarray(F64, dtype)
    p = _params(len(F), dtype)
    Y = jax.jit(lambda F, p: isotropic_map(_corotated_spectral, F, p))(F, p)
    assert Y.shape == (len(F), 1, dim, dim) and Y.dtype == dtype
    ref = _corotated_direct(F64, p["mu"], p["lam"])
    err = np.abs(np.asarray(Y[:, 0], np.float64) - np.asarray(ref))
    scale = np.abs(np.asarray(ref)).max()
    assert err.max() <= ISO_RTOL[dtype] * scale, err.max() / scale


def _fd_directional(f, x, dx, h=FD_STEP):
    return (f(x + h * dx) - f(x - h * dx)) / (2 * h)


def _iso_loss(F, p, W):
    return jnp.sum(W * isotropic_map(_corotated_spectral, F, p))


# Compiled once per shape and shared by all gradient cases: the finite
# differences use the value half of the same value_and_grad (one compilation,
# the same forward computation as the loss alone).
_iso_value_and_grad = jax.jit(jax.value_and_grad(_iso_loss, argnums=(0, 1)))


def _iso_loss_jit(F, p, W):
    return _iso_value_and_grad(F, p, W)[0]


def _iso_grad_jit(F, p, W):
    return _iso_value_and_grad(F, p, W)[1]


@pytest.mark.parametrize("dim", DIMS)
@pytest.mark.parametrize("where", ["random", "identity", "two_equal", "inverted"])
def test_isotropic_map_gradient_vs_fd(dim, where):
    rng = np.random.default_rng(7)
    n = 6
    if where == "random":
        F = np.eye(dim) + 0.3 * rng.normal(size=(n, dim, dim))
    elif where == "identity":
        F = np.broadcast_to(np.eye(dim), (n, dim, dim)).copy()
    elif where == "two_equal":
        F = np.stack([_with_sv(np.r_[1.3, 1.3, 0.8][:dim] if dim == 3 else [1.3, 1.3], rng) for _ in range(n)])
    else:
        F = np.stack([_with_sv(np.r_[1.2, 0.9, -0.5][:dim] if dim == 3 else [1.1, -0.5], rng) for _ in range(n)])
    F = jnp.asarray(F)
    p = _params(n, np.float64)
    W = jnp.asarray(rng.normal(size=(n, 1, dim, dim)))
    gF, gp = _iso_grad_jit(F, p, W)
    assert np.all(np.isfinite(np.asarray(gF)))
    for trial in range(3):
        dF = jnp.asarray(rng.normal(size=F.shape))
        fd = _fd_directional(lambda F: _iso_loss_jit(F, p, W), F, dF)
        ad = jnp.sum(gF * dF)
        assert abs(ad - fd) <= FD_RTOL * max(abs(fd), 1.0), (trial, float(ad), float(fd))
    dmu = jnp.asarray(rng.normal(size=n))
    fd = _fd_directional(lambda m: _iso_loss_jit(F, dict(p, mu=m), W), p["mu"], dmu)
    ad = jnp.sum(gp["mu"] * dmu)
    assert abs(ad - fd) <= FD_RTOL * max(abs(fd), 1.0)


def test_isotropic_map_gradient_at_identity_is_linear_elasticity():
    """At F = I the corotated stress is linear elasticity, dP = mu (dF + dF^T) + lam tr(dF) I,
    so the VJP of W is mu (W + W^T) + lam tr(W) I exactly (no divided-difference limit error)."""
    dim, n = 3, 6
    rng = np.random.default_rng(4)
    F = jnp.broadcast_to(jnp.eye(dim), (n, dim, dim))
    p = _params(n, np.float64)
    W = jnp.asarray(rng.normal(size=(n, 1, dim, dim)))
    g, _ = _iso_grad_jit(F, p, W)
    W0 = W[:, 0]
    tr = jnp.trace(W0, axis1=-2, axis2=-1)
    ref = p["mu"][:, None, None] * (W0 + jnp.swapaxes(W0, -1, -2)) + (p["lam"] * tr)[:, None, None] * jnp.eye(dim)
    np.testing.assert_allclose(np.asarray(g), np.asarray(ref), rtol=1e-12, atol=1e-10)


# ---------------------------------------------------------------------------
# safe helpers
# ---------------------------------------------------------------------------


def test_safe_helpers_finite_at_zero():
    @jax.jit
    def probes(z, b, x):  # one compilation (op-by-op eager differentiation compiled each op)
        return (jax.grad(lambda x: jnp.sum(smath.safe_norm(x)))(z),
                jax.grad(lambda x: jnp.sum(smath.safe_normalize(x)))(z),
                jax.grad(lambda b: smath.safe_div(1.0, b))(b), smath.safe_norm(x))

    g_norm, g_normalize, g, norm = probes(jnp.zeros((2, 3)), 0.0, jnp.asarray([3.0, 4.0]))
    assert np.all(np.asarray(g_norm) == 0)
    assert np.all(np.isfinite(np.asarray(g_normalize)))
    assert g == 0.0
    np.testing.assert_allclose(norm, 5.0)


# ---------------------------------------------------------------------------
# polar_rotation (the fixed-corotated fast path of mpm.constitutive)
# ---------------------------------------------------------------------------
# R vs U V^T of numpy's SVD on det > 0 cases (incl. F = I, two equal singular
# values), relative to |R| = 1: measured ~1e-15 / ~2e-7; converged flag
# ("change" of the last Newton step) below mpm's tolerance on every case.
POLAR_ATOL = {np.float64: 1e-13, np.float32: 2e-6}


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("dim", DIMS)
def test_polar_rotation_matches_svd(dim, dtype):
    from softmac_jax.mpm import POLAR_CHANGE_TOL

    F64 = _positive_cases(dim)
    R, det, change = jax.jit(smath.polar_rotation)(jnp.asarray(F64, dtype))
    U, _, Vt = np.linalg.svd(F64)
    ref = U @ Vt
    assert R.dtype == dtype
    assert np.abs(np.asarray(R, np.float64) - ref).max() <= POLAR_ATOL[dtype]
    np.testing.assert_allclose(np.asarray(det), np.linalg.det(F64), rtol=1e-5 if dtype == np.float32 else 1e-12)
    assert np.asarray(change).max() <= POLAR_CHANGE_TOL[32 if dtype == np.float32 else 64]


@pytest.mark.parametrize("dim", DIMS)
def test_polar_rotation_gradient_vs_fd(dim):
    rng = np.random.default_rng(11)
    F = jnp.asarray(_positive_cases(dim, seed=3))
    W = jnp.asarray(rng.normal(size=F.shape))
    value_and_grad = jax.jit(jax.value_and_grad(lambda F: jnp.sum(W * smath.polar_rotation(F)[0])))
    loss = lambda F: value_and_grad(F)[0]  # noqa: E731  (one compilation for loss and gradient)
    g = value_and_grad(F)[1]
    assert np.all(np.isfinite(np.asarray(g)))
    for _ in range(3):
        dF = jnp.asarray(rng.normal(size=F.shape))
        fd = _fd_directional(loss, F, dF)
        ad = jnp.sum(g * dF)
        assert abs(ad - fd) <= FD_RTOL * max(abs(fd), 1.0), (float(ad), float(fd))


# mpm's fixed-corotated Kirchhoff stress vs scipy.linalg.polar (float64): tau is
# O(10) here; measured max error <= 1.3e-15 relative to max |tau| (2D and 3D,
# both branches).  Gradients of sum(W tau) vs central differences along random
# directions: measured <= 1.8e-9 relative (truncation + round-off at FD_STEP);
# the two paths' gradients where both apply: <= 2.1e-15 relative to the largest.
TAU_RTOL = 1e-13
TAU_GRAD_RTOL = 1e-7
PATHS_GRAD_RTOL = 1e-12


def _tau_reference(F, mu, lam):
    """tau = 2 mu (F - R) F^T + lam (J - 1) J I with R the rotation closest to F:
    scipy's polar factor where det F > 0; R = I for the diagonal inverted F
    (its signed SVD is I diag(F) I)."""
    import scipy.linalg

    d = F.shape[-1]
    out = []
    for Fi, m, l in zip(F, mu, lam):
        J = np.linalg.det(Fi)
        if J > 0:
            R = scipy.linalg.polar(Fi)[0]
        else:
            assert np.allclose(Fi, np.diag(np.diag(Fi)), rtol=0, atol=0) and np.all(np.diag(Fi)[:-1] > 0)
            R = np.eye(d)
        out.append(2 * m * (Fi - R) @ Fi.T + l * (J - 1) * J * np.eye(d))
    return np.stack(out)


@pytest.mark.parametrize("dim", DIMS)
def test_corotated_polar_path_equals_svd_path(dim, monkeypatch):
    """mpm's fixed-corotated stress on both branches: the polar branch (every
    det F > POLAR_DET_MIN) and the SVD fallback (one det F < 0), each checked
    to have run, against scipy's polar decomposition (value) and central
    differences (gradient), and against each other where both apply."""
    from softmac_jax import mpm

    F = jnp.asarray(_positive_cases(dim))
    n = len(F)
    p = dict(mu=jnp.full((n,), 3.0), lam=jnp.full((n,), 5.0), kind=jnp.zeros((n,), jnp.int32))
    F_bad = F.at[0].set(jnp.diag(jnp.asarray([1.0] * (dim - 1) + [-0.5])))  # forces the fallback
    rng = np.random.default_rng(2)
    W = jnp.asarray(rng.normal(size=F.shape))

    fn = mpm._make_spectral_fn((mpm.Material.ELASTIC,), False)

    def svd_tau(F):  # tau = P F^T with P from the SVD-based isotropic_map
        return jnp.einsum("nij,nkj->nik", isotropic_map(fn, F, p)[:, 0], F)

    # Which branch _corotated_tau takes: its lax.cond predicate, recorded while
    # values_and_grads is traced and returned with the values.
    preds = []
    cond = jax.lax.cond

    def recording_cond(pred, *args, **kw):
        preds.append(pred)
        return cond(pred, *args, **kw)

    @jax.jit
    def values_and_grads(F):
        # One compilation for both paths: jax.vjp gives each value together
        # with the gradient of sum(W * value).
        with monkeypatch.context() as mp:
            mp.setattr(jax.lax, "cond", recording_cond)
            tau, pull_fast = jax.vjp(lambda F: mpm._corotated_tau(F, p), F)
        took_polar = preds[-1]
        ref, pull_ref = jax.vjp(svd_tau, F)
        return tau, ref, pull_fast(W)[0], pull_ref(W)[0], took_polar

    assert len(preds) == 0
    assert bool(values_and_grads(F)[4]) and not bool(values_and_grads(F_bad)[4])
    assert len(preds) == 1  # one trace for both

    loss = lambda F: jnp.sum(W * values_and_grads(F)[0])  # noqa: E731  (same compilation)
    for Fx in (F, F_bad):
        tau, svd_ref, g_fast, g_svd, _ = values_and_grads(Fx)
        ref = _tau_reference(np.asarray(Fx), np.asarray(p["mu"]), np.asarray(p["lam"]))
        scale = np.abs(ref).max()
        np.testing.assert_allclose(np.asarray(tau), ref, rtol=TAU_RTOL, atol=TAU_RTOL * scale)
        np.testing.assert_allclose(np.asarray(svd_ref), ref, rtol=TAU_RTOL, atol=TAU_RTOL * scale)
        for _ in range(3):
            dF = jnp.asarray(rng.normal(size=F.shape))
            fd = float(_fd_directional(loss, Fx, dF))
            ad = float(jnp.sum(g_fast * dF))
            assert abs(ad - fd) <= TAU_GRAD_RTOL * abs(fd), (ad, fd)
        g_scale = float(jnp.abs(g_svd).max())
        np.testing.assert_allclose(np.asarray(g_fast), np.asarray(g_svd), rtol=PATHS_GRAD_RTOL, atol=PATHS_GRAD_RTOL * g_scale)
