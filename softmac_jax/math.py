"""Gradient-safe math shared by the physics modules.

Everything here is NaN-free in value *and* gradient at the degenerate points
(zero vectors, zero denominators), using the double-``where`` idiom.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp


def sum_last(x: jax.Array, keepdims: bool = False) -> jax.Array:
    """Sum over a short last axis (<= 4) as explicit adds, else ``jnp.sum``.

    XLA:CPU ends a loop fusion at every reduce, so a 2- or 3-component
    ``jnp.sum(.., -1)`` splits an elementwise chain (an SDF, a contact rule)
    into many small kernels; written as adds it stays one fusion.
    """
    k = x.shape[-1]
    if k > 4:
        return jnp.sum(x, axis=-1, keepdims=keepdims)
    out = x[..., 0]
    for j in range(1, k):
        out = out + x[..., j]
    return out[..., None] if keepdims else out


def safe_norm(x: jax.Array, axis: int = -1, keepdims: bool = False, eps: float = 0.0):
    """Euclidean norm with a zero (not NaN) gradient at x = 0."""
    if axis in (-1, x.ndim - 1):
        sq = sum_last(x * x, keepdims=True)
    else:
        sq = jnp.sum(x * x, axis=axis, keepdims=True)
    nz = sq > 0
    sq_safe = jnp.where(nz, sq, 1.0)
    n = jnp.where(nz, jnp.sqrt(sq_safe), 0.0) + eps
    return n if keepdims else jnp.squeeze(n, axis=axis)


def safe_div(a: jax.Array, b: jax.Array, fill: float = 0.0):
    """a / b where b != 0, else ``fill``; gradient-safe."""
    nz = b != 0
    b_safe = jnp.where(nz, b, 1.0)
    return jnp.where(nz, a / b_safe, fill)


def safe_normalize(x: jax.Array, axis: int = -1, fallback=None):
    """x / |x|; where |x| = 0 returns ``fallback`` (default zeros)."""
    n = safe_norm(x, axis=axis, keepdims=True)
    nz = n > 0
    out = x / jnp.where(nz, n, 1.0)
    if fallback is None:
        fallback = jnp.zeros_like(x)
    return jnp.where(nz, out, fallback)


# ---------------------------------------------------------------------------
# Batched small-matrix SVD (2x2 closed form, 3x3 cyclic Jacobi + Givens QR)
# ---------------------------------------------------------------------------
#
# Both return the *signed* SVD  F = U diag(s) V^T  with U, V proper rotations
# (det = +1), s sorted so that |s_0| >= ... and only the last singular value
# may be negative (det F < 0: an inverted element).  The forward pass is
# branch-free and fully vectorised (elementwise ops over the batch), so it is
# fast on CPU (SIMD) and GPU alike.  No gradient flows through it: the
# derivatives of the functions built on it are given by ``isotropic_map``.


def _svd2(F):
    a, b = F[..., 0, 0], F[..., 0, 1]
    c, d = F[..., 1, 0], F[..., 1, 1]
    e, f = 0.5 * (a + d), 0.5 * (a - d)
    g, h = 0.5 * (c + b), 0.5 * (c - b)
    q = jnp.sqrt(e * e + h * h)
    r = jnp.sqrt(f * f + g * g)
    a1 = jnp.arctan2(g, f)
    a2 = jnp.arctan2(h, e)
    theta = 0.5 * (a2 - a1)
    phi = 0.5 * (a2 + a1)
    s = jnp.stack([q + r, q - r], axis=-1)

    def rot(t):
        ct, st = jnp.cos(t), jnp.sin(t)
        return jnp.stack([jnp.stack([ct, -st], -1), jnp.stack([st, ct], -1)], -2)

    return rot(phi), s, rot(-theta)


def _jacobi_sweeps(dtype) -> int:
    return 6 if jnp.finfo(dtype).bits > 32 else 4


# How the 3x3 SVD is laid out for XLA:CPU (measured, see
# benchmarks/mpm_throughput.py): every matrix entry is its own (n,) array
# (structure of arrays) and no small matmul/einsum is used, so the whole
# factorisation is elementwise code that XLA fuses.  XLA:CPU has no
# multi-output fusion: a cheap value used by several kernels is recomputed in
# each, and FMA contraction can make two recomputed copies differ by an ulp.
# So every discrete decision and every (cos, sin) pair is derived from the
# output of a division/sqrt (which XLA evaluates once and materialises), never
# from a recomputed cheap value: the rotation's skip test is folded into the
# division that gives tau, eigenvalues are materialised before they are
# compared for sorting, and the QR skip test reads the materialised rsqrt.


def _materialize(x, one):
    """x / one with one == 1 at runtime: exact, but XLA evaluates it once."""
    return x / one


def _svd3(F):
    dtype = F.dtype
    batch = F.shape[:-2]
    Ft = jnp.transpose(F.reshape(-1, 9))  # (9, n): entry rows are contiguous
    f = [[Ft[3 * i + j] for j in range(3)] for i in range(3)]
    one = jnp.where(f[0][0] == f[0][0], 1.0, 0.0).astype(dtype)  # 1 (0 on NaN rows)
    zero = jnp.zeros_like(one)
    ones = jnp.ones_like(one)
    # S = F^T F / tr(F^T F): the scale-free normalisation keeps every square
    # below in range (tiny and huge F alike).
    a = {(i, j): f[0][i] * f[0][j] + f[1][i] * f[1][j] + f[2][i] * f[2][j] for i in range(3) for j in range(i, 3)}
    tr = a[(0, 0)] + a[(1, 1)] + a[(2, 2)]
    inv_tr = 1.0 / jnp.where(tr > 0, tr, 1.0)
    a = {k: v * inv_tr for k, v in a.items()}
    V = [[ones if i == j else zero for j in range(3)] for i in range(3)]  # V[row][col]
    # Off-diagonals below eps^2 (relative to tr S = 1) are left alone.
    thr = jnp.finfo(dtype).eps ** 2

    def get(i, j):
        return a[(i, j) if i <= j else (j, i)]

    def put(i, j, val):
        a[(i, j) if i <= j else (j, i)] = val

    # Cyclic Jacobi on S with the small-angle rotation (|theta| <= pi/4):
    # cot(2 theta) = (a_qq - a_pp) / (2 a_pq), t = tan(theta) (Golub & Van
    # Loan, Algorithm 8.4.2).  A skipped rotation gives tau = +inf, t = 0.
    for _ in range(_jacobi_sweeps(dtype)):
        for p, q in ((0, 1), (0, 2), (1, 2)):
            r = 3 - p - q
            app, aqq, apq = get(p, p), get(q, q), get(p, q)
            apr, aqr = get(p, r), get(q, r)
            nz = jnp.abs(apq) > thr
            tau = jnp.where(nz, aqq - app, 1.0) / jnp.where(nz, 2.0 * apq, 0.0)
            t = jnp.where(tau >= 0, 1.0, -1.0) / (jnp.abs(tau) + jnp.sqrt(1.0 + tau * tau))
            c = jax.lax.rsqrt(1.0 + t * t)
            s = t * c
            put(p, p, app - t * apq)
            put(q, q, aqq + t * apq)
            put(p, q, zero)
            put(p, r, c * apr - s * aqr)
            put(q, r, s * apr + c * aqr)
            for k in range(3):
                vkp, vkq = V[k][p], V[k][q]
                V[k][p] = c * vkp - s * vkq
                V[k][q] = s * vkp + c * vkq

    # Sort the eigenvalues (materialised once, so that every kernel takes the
    # same decisions) in decreasing order, with the columns of V.
    lam = [_materialize(a[(k, k)], one) for k in range(3)]

    def swap(i, j):
        do = lam[i] < lam[j]
        lam[i], lam[j] = jnp.where(do, lam[j], lam[i]), jnp.where(do, lam[i], lam[j])
        for k in range(3):
            vi, vj = V[k][i], V[k][j]
            V[k][i], V[k][j] = jnp.where(do, vj, vi), jnp.where(do, vi, vj)

    swap(0, 1)
    swap(1, 2)
    swap(0, 1)
    detV = (
        V[0][0] * (V[1][1] * V[2][2] - V[1][2] * V[2][1])
        - V[0][1] * (V[1][0] * V[2][2] - V[1][2] * V[2][0])
        + V[0][2] * (V[1][0] * V[2][1] - V[1][1] * V[2][0])
    )
    flip = jnp.where(detV < 0, -1.0, 1.0)
    for k in range(3):
        V[k][2] = V[k][2] * flip

    # B = F V, then Givens QR: B = U R with R ~ diag(s) (upper triangular with
    # vanishing off-diagonals once V diagonalises F^T F).
    B = [[f[i][0] * V[0][j] + f[i][1] * V[1][j] + f[i][2] * V[2][j] for j in range(3)] for i in range(3)]
    U = [[ones if i == j else zero for j in range(3)] for i in range(3)]
    tiny = jnp.finfo(dtype).tiny * 1e3
    for i, j, col in ((0, 1, 0), (0, 2, 0), (1, 2, 1)):
        x, y = B[i][col], B[j][col]
        rr = x * x + y * y
        inv = jax.lax.rsqrt(jnp.where(rr > tiny, rr, jnp.inf))  # 0: skip
        ok = inv > 0
        c = jnp.where(ok, x * inv, 1.0)
        s = jnp.where(ok, y * inv, 0.0)
        for k in range(3):
            bi, bj = B[i][k], B[j][k]
            B[i][k] = c * bi + s * bj
            B[j][k] = -s * bi + c * bj
            ui, uj = U[k][i], U[k][j]
            U[k][i] = c * ui + s * uj
            U[k][j] = -s * ui + c * uj
    out = jnp.stack(
        [U[i][j] for i in range(3) for j in range(3)]
        + [B[0][0], B[1][1], B[2][2]]
        + [V[i][j] for i in range(3) for j in range(3)],
        axis=-1,
    )
    out = _materialize(out, jnp.where(jnp.isnan(out), 0.0, 1.0).astype(dtype))
    Um = out[:, :9].reshape(batch + (3, 3))
    sv = out[:, 9:12].reshape(batch + (3,))
    Vm = out[:, 12:].reshape(batch + (3, 3))
    return Um, sv, Vm


def svd(F: jax.Array):
    """Signed SVD of a batch of 2x2 or 3x3 matrices, no gradient.

    Args:
      F: (..., d, d) with d in {2, 3}.
    Returns:
      U (..., d, d), s (..., d), V (..., d, d) with ``F = U diag(s) V^T``,
      det U = det V = +1 and only ``s[..., -1]`` possibly negative.
    """
    F = jax.lax.stop_gradient(F)
    d = F.shape[-1]
    if d == 2:
        return _svd2(F)
    if d == 3:
        return _svd3(F)
    raise ValueError(f"svd: matrices must be 2x2 or 3x3, got {F.shape}")


def _diag_embed(s):
    d = s.shape[-1]
    return s[..., :, None] * jnp.eye(d, dtype=s.dtype)


def _divided_differences(s, f, jac):
    """A_ij = (f_j - f_i)/(s_j - s_i) and B_ij = (f_i + f_j)/(s_i + s_j).

    At (near-)equal singular values A takes its limit J_ii - J_ij, exact for
    isotropic (symmetric) spectral functions; B's denominator is clamped.
    s, f: (..., d); jac: (..., d, d) = df_i/ds_k.
    """
    eps = jnp.sqrt(jnp.finfo(s.dtype).eps) * jnp.maximum(1.0, jnp.max(jnp.abs(s), -1))
    eps = eps[..., None, None]
    ds = s[..., None, :] - s[..., :, None]  # s_j - s_i
    df = f[..., None, :] - f[..., :, None]
    close = jnp.abs(ds) <= eps
    lim = jnp.diagonal(jac, axis1=-2, axis2=-1)[..., :, None] - jac  # J_ii - J_ij
    A = jnp.where(close, lim, df / jnp.where(close, 1.0, ds))
    ss = s[..., None, :] + s[..., :, None]
    ss = jnp.where(jnp.abs(ss) <= eps, jnp.where(ss < 0, -eps, eps), ss)
    B = (f[..., None, :] + f[..., :, None]) / ss
    return A, B


def isotropic_map(fn, F: jax.Array, params):
    """Y_k = U diag(fn(s, params)_k) V^T for an isotropic spectral function.

    ``fn(s, p) -> (k, d)`` maps one particle's signed singular values ``s``
    (d,) and its parameters ``p`` (a pytree of scalars) to k diagonal vectors;
    it must be symmetric under permutations of s (isotropy).  The value uses
    :func:`svd`; the gradient is the analytic adjoint of the spectral
    function, written with divided differences so that it stays finite and
    exact at repeated singular values (F = I) and near-zero ones, where the
    textbook SVD adjoint divides by zero.

    Args:
      fn: python callable (static).
      F: (n, d, d) matrices.
      params: pytree whose leaves have leading dimension n.
    Returns:
      (n, k, d, d).
    """
    return _iso(fn, F, params)


# Products of batches of tiny matrices are written as broadcast sums: XLA:CPU
# fuses them, while einsum/dot_general on (n, 3, 3) batches calls a slow
# batched-matmul kernel.


def esum(x, axis: int = -1):
    """Sum over a short axis as explicit adds (a reduce there is a separate,
    slower library kernel on XLA:CPU, several times slower; explicit adds fuse)."""
    axis = axis % x.ndim
    out = None
    for i in range(x.shape[axis]):
        t = jax.lax.index_in_dim(x, i, axis, keepdims=False)
        out = t if out is None else out + t
    return out


def _udv(U, f, V):
    """U diag(f_k) V^T: U, V (n, d, d), f (n, k, d) -> (n, k, d, d)."""
    return esum(U[:, None, :, None, :] * f[:, :, None, None, :] * V[:, None, None, :, :], axis=-1)


def _ut_g_v(U, G, V):
    """U^T G_k V: (n, d, d), (n, k, d, d), (n, d, d) -> (n, k, d, d)."""
    GV = esum(G[:, :, :, :, None] * V[:, None, None, :, :], axis=3)  # (n, k, i, m)
    return esum(U[:, None, :, :, None] * GV[:, :, :, None, :], axis=2)


@partial(jax.custom_vjp, nondiff_argnums=(0,))
def _iso(fn, F, params):
    U, s, V = svd(F)
    fs = jax.vmap(fn)(s, params)  # (n, k, d)
    return _udv(U, fs, V)


def _iso_fwd(fn, F, params):
    U, s, V = svd(F)
    fs = jax.vmap(fn)(s, params)
    Y = _udv(U, fs, V)
    Y = _materialize(Y, jnp.where(jnp.isnan(Y), 0.0, 1.0).astype(Y.dtype))
    return Y, (U, s, V, fs, params)


def _iso_bwd(fn, res, G):
    U, s, V, fs, params = res
    Gt = _ut_g_v(U, G, V)  # U^T G_k V
    gdiag = jnp.diagonal(Gt, axis1=-2, axis2=-1)  # (n, k, d)
    _, vjp = jax.vjp(jax.vmap(fn), s, params)
    s_bar, p_bar = vjp(gdiag)
    jac = jax.vmap(jax.jacfwd(fn))(s, params)  # (n, k, d, d)
    A, B = _divided_differences(s[:, None, :], fs, jac)
    sym = Gt + jnp.swapaxes(Gt, -1, -2)
    skw = Gt - jnp.swapaxes(Gt, -1, -2)
    H = 0.5 * (A * sym + B * skw)
    d = s.shape[-1]
    off = 1.0 - jnp.eye(d, dtype=s.dtype)
    H = esum(H * off, axis=1) + _diag_embed(s_bar)
    UH = esum(U[:, :, :, None] * H[:, None, :, :], axis=2)
    F_bar = esum(UH[:, :, None, :] * V[:, None, :, :], axis=-1)
    return F_bar, p_bar


_iso.defvjp(_iso_fwd, _iso_bwd)


# ---------------------------------------------------------------------------
# Polar decomposition (rotation part) for det F > 0
# ---------------------------------------------------------------------------


def _polar_iterations(dtype) -> int:
    return 8 if jnp.finfo(dtype).bits > 32 else 5


def polar_rotation(F: jax.Array, n_iter: int | None = None):
    """Rotation R of the polar decomposition F = R S of matrices with det F > 0.

    2x2: closed form.  3x3: Newton's iteration X <- (g X + X^-T / g) / 2 with
    the determinant scaling g = |det X|^(-1/3) (Higham 1986), ``n_iter``
    iterations (default 5 in float32, 8 in float64), laid out as structure
    of arrays and materialised once per iteration for XLA:CPU.  Plain
    differentiable JAX: the gradient is that of the iterations (exact for
    what is computed, and of the converged R once converged), finite at
    repeated singular values (F = I).  Only meaningful where det F > 0: the
    caller checks ``det`` and ``change`` and falls back to :func:`svd`.

    Args:
      F: (n, d, d), d in {2, 3}.
    Returns:
      R (n, d, d); det (n,) = det F; change (n,) the largest entry change of
      the last iteration (0 for d = 2): the error of R is about change^2.
    """
    d = F.shape[-1]
    n = F.shape[0]
    dtype = F.dtype
    if d == 2:
        a, b, c, e = F[:, 0, 0], F[:, 0, 1], F[:, 1, 0], F[:, 1, 1]
        cs = jnp.stack([a + e, c - b], axis=-1)
        cs = safe_normalize(cs, fallback=jnp.asarray([1.0, 0.0], dtype))
        co, si = cs[:, 0], cs[:, 1]
        R = jnp.stack([jnp.stack([co, -si], -1), jnp.stack([si, co], -1)], -2)
        return R, a * e - b * c, jnp.zeros((n,), dtype)
    if d != 3:
        raise ValueError(f"polar_rotation: matrices must be 2x2 or 3x3, got {F.shape}")
    n_iter = _polar_iterations(dtype) if n_iter is None else int(n_iter)
    return _polar3(n_iter, F)


def _polar3_newton(n_iter: int, F: jax.Array):
    n = F.shape[0]
    dtype = F.dtype
    Ft = jnp.transpose(F.reshape(n, 9))
    one = jnp.where(jnp.isnan(Ft[0]), 0.0, 1.0).astype(dtype)
    X = [Ft[k] for k in range(9)]
    det0 = None
    change = jnp.zeros((n,), dtype)
    tiny = jnp.finfo(dtype).tiny * 1e6
    for it in range(n_iter):
        x = [[X[3 * i + j] for j in range(3)] for i in range(3)]
        cof = [
            [x[(i + 1) % 3][(j + 1) % 3] * x[(i + 2) % 3][(j + 2) % 3]
             - x[(i + 1) % 3][(j + 2) % 3] * x[(i + 2) % 3][(j + 1) % 3] for j in range(3)]
            for i in range(3)
        ]
        det = x[0][0] * cof[0][0] + x[0][1] * cof[0][1] + x[0][2] * cof[0][2]
        ok = det > tiny
        det_s = jnp.where(ok, det, 1.0)
        g = jnp.exp(jnp.log(det_s) * (-1.0 / 3.0))
        ab = _materialize(jnp.stack([0.5 * g, 0.5 / (g * det_s), det]), one[None])
        if it == 0:
            det0 = ab[2]
        ca, cb = ab[0], ab[1]
        Xn = _materialize(jnp.stack([ca * X[k] + cb * cof[k // 3][k % 3] for k in range(9)]), one[None])
        if it == n_iter - 1:
            change = _esum_list([jnp.abs(Xn[k] - X[k]) for k in range(9)], jnp.maximum)
        X = [Xn[k] for k in range(9)]
    R = jnp.transpose(jnp.stack(X)).reshape(n, 3, 3)
    return R, det0, change


def _cofactor3(F):
    """(n, 3, 3) cofactor matrix det(F) F^-T, as explicit products."""
    c = [[F[:, (i + 1) % 3, (j + 1) % 3] * F[:, (i + 2) % 3, (j + 2) % 3]
          - F[:, (i + 1) % 3, (j + 2) % 3] * F[:, (i + 2) % 3, (j + 1) % 3] for j in range(3)] for i in range(3)]
    return jnp.stack([jnp.stack(r, -1) for r in c], -2)


@partial(jax.custom_vjp, nondiff_argnums=(0,))
def _polar3(n_iter, F):
    return _polar3_newton(n_iter, F)


def _polar3_fwd(n_iter, F):
    R, det, change = _polar3_newton(n_iter, F)
    return (R, det, change), (F, R)


def _polar3_bwd(n_iter, res, cts):
    """Analytic adjoint of the polar rotation (no differentiation through the
    Newton iterations): with S = R^T F, dR = R [w]_x where
    (tr(S) I - S) w = axial(R^T dF - dF^T R); hence
    F_bar = R [y]_x, (tr(S) I - S) y = axial(R^T R_bar - R_bar^T R)."""
    F, R = res
    Rbar, detbar, _ = cts
    Rt = jnp.swapaxes(R, -1, -2)
    M = esum(Rt[:, :, :, None] * Rbar[:, None, :, :], axis=2)  # R^T R_bar
    a = jnp.stack([M[:, 2, 1] - M[:, 1, 2], M[:, 0, 2] - M[:, 2, 0], M[:, 1, 0] - M[:, 0, 1]], -1)
    S = esum(Rt[:, :, :, None] * F[:, None, :, :], axis=2)
    S = 0.5 * (S + jnp.swapaxes(S, -1, -2))
    tr = S[:, 0, 0] + S[:, 1, 1] + S[:, 2, 2]
    H = tr[:, None, None] * jnp.eye(3, dtype=F.dtype) - S
    cH = _cofactor3(H)  # symmetric: H^-1 = cof(H) / det(H)
    detH = H[:, 0, 0] * cH[:, 0, 0] + H[:, 0, 1] * cH[:, 0, 1] + H[:, 0, 2] * cH[:, 0, 2]
    ok = detH > 0
    y = esum(cH * a[:, None, :], axis=-1) * jnp.where(ok, 1.0 / jnp.where(ok, detH, 1.0), 0.0)[:, None]
    z = jnp.zeros_like(y[:, 0])
    Y = jnp.stack([jnp.stack([z, -y[:, 2], y[:, 1]], -1), jnp.stack([y[:, 2], z, -y[:, 0]], -1),
                   jnp.stack([-y[:, 1], y[:, 0], z], -1)], -2)
    Fbar = esum(R[:, :, :, None] * Y[:, None, :, :], axis=2)
    Fbar = Fbar + detbar[:, None, None] * _cofactor3(F)
    return (Fbar,)


_polar3.defvjp(_polar3_fwd, _polar3_bwd)


def _esum_list(xs, op):
    out = xs[0]
    for t in xs[1:]:
        out = op(out, t)
    return out
