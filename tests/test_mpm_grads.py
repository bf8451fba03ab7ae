"""MPM gradients the other tests leave out: w.r.t. the initial positions, deformation
gradients F0 and affine velocities C0 (2D), and a 3D rollout's gradient w.r.t. its
initial velocities and Young's modulus, each against central finite differences in
float64 (conftest enables x64) at a step where no particle changes cell."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from softmac_jax import mpm

# Absolute step along O(1) random directions (x0 [m], F0, C0 [1/s], v0 [m/s]).  The x0
# difference converges as h^2 (measured: 1.2e-5 relative at 1e-5, 9e-8 at 1e-6); round-off
# is ~eps |L| / h = 4e-8 of the derivative at 1e-6.
FD_H = 1e-6
GRAD_RTOL = 1e-6
N_SUB = 20

# LLVM -O0 builds these self-checked programs faster (gradient vs differences of the same loss).
FAST = dict(compiler_options={"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True})


def _scene(dim, kind, n_grid):
    dx = 1.0 / n_grid
    lo, hi = (0.35,) * dim, (0.55,) * dim
    x, vol = mpm.sample_box(lo, hi, dx, 2, jitter=0.3, seed=dim)
    mat = dict(kind=kind, E=3e3, nu=0.3, rho=1e3)
    if kind == "plastic":
        mat["yield_stress"] = 40.0
    model = mpm.make_model(dim=dim, n_grid=n_grid, dt=2e-4, materials=[mat], particle_x=x, particle_vol=vol,
                           gravity=(0.0, -9.8) + (0.0,) * (dim - 2), particle_shards=1)
    rng = np.random.default_rng(dim)
    v0 = rng.normal(scale=0.3, size=x.shape)
    w = rng.normal(size=x.shape)
    return model, jnp.asarray(x), jnp.asarray(v0), jnp.asarray(w)


def _loss_and_bases(model, s0, w):
    """A loss of the final positions, velocities and F, and every particle's stencil base per substep."""
    final, bases = mpm.rollout(model, s0, n_steps=N_SUB, observe=lambda s: mpm.stencil(model, s.x).base)
    loss = jnp.sum(final.x * w) + 0.1 * jnp.sum(final.v * w) + jnp.sum(final.F ** 2)
    return loss, bases


def _check(f, g, direction, what, h=FD_H):
    """f(h) -> (loss, bases); g: autodiff gradient; a central difference along direction."""
    (lp, bp), (lm, bm), (_, b0) = f(h), f(-h), f(0.0)
    assert bool(jnp.all(bp == b0)) and bool(jnp.all(bm == b0)), f"{what}: a particle changed cell"
    fd = (float(lp) - float(lm)) / (2 * h)
    ad = float(jnp.sum(g * direction))
    assert abs(fd) > 1e-6, f"{what}: derivative too small to test ({fd})"
    assert abs(ad - fd) <= GRAD_RTOL * abs(fd), f"{what}: autodiff {ad:.10g} vs FD {fd:.10g}"


@pytest.mark.parametrize("kind", ["elastic", "plastic"])
def test_gradient_wrt_initial_x_F_C_2d(kind):
    """d loss / d (x0, F0, C0) of a 20-substep 2D rollout vs central differences."""
    model, x0, v0, w = _scene(2, kind, 24)
    n, d = x0.shape
    rng = np.random.default_rng(7)
    F0 = jnp.eye(d) + 0.02 * jnp.asarray(rng.normal(size=(n, d, d)))  # a mildly deformed start
    C0 = 0.5 * jnp.asarray(rng.normal(size=(n, d, d)))

    def state(x, F, C):
        return mpm.init_state(model, x0, v0).replace(x=x, F=F, C=C)

    run = jax.jit(lambda x, F, C: _loss_and_bases(model, state(x, F, C), w), **FAST)
    grads = jax.jit(jax.grad(lambda x, F, C: _loss_and_bases(model, state(x, F, C), w)[0], argnums=(0, 1, 2)),
                    **FAST)(x0, F0, C0)
    # the x0 direction skips the particles within 1e-4 m of a stencil-base change
    # (x / dx at a half-integer), where a step of FD_H |u| could move them across
    frac = np.asarray(x0) / float(model.dx) - 0.5
    safe = np.all(np.abs(frac - np.round(frac)) * float(model.dx) > 1e-4, -1)
    dirs = [jnp.asarray(rng.normal(size=(n, d)) * safe[:, None]), jnp.asarray(rng.normal(size=(n, d, d))),
            jnp.asarray(rng.normal(size=(n, d, d)))]
    args = (x0, F0, C0)
    for k, (name, g, u) in enumerate(zip(("x0", "F0", "C0"), grads, dirs)):
        def f(h, k=k, u=u):
            a = list(args)
            a[k] = a[k] + h * u
            return run(*a)

        _check(f, g, u, f"{kind} {name}")


def test_gradient_3d_rollout_wrt_v0_and_E():
    """A 3D elastic block (12^3 grid): d loss / d v0 and d loss / d E vs central differences."""
    model, x0, v0, w = _scene(3, "elastic", 12)
    p0 = mpm.get_params(model)

    def loss(v, E):
        m = mpm.apply_params(model, p0.replace(materials=p0.materials.replace(E=E)))
        return _loss_and_bases(m, mpm.init_state(m, x0, v), w)

    run = jax.jit(loss, **FAST)
    E0 = p0.materials.E
    g_v, g_E = jax.jit(jax.grad(lambda v, E: loss(v, E)[0], argnums=(0, 1)), **FAST)(v0, E0)
    u = jnp.asarray(np.random.default_rng(3).normal(size=v0.shape))
    _check(lambda h: run(v0 + h * u, E0), g_v, u, "3D v0")
    # relative step along E itself: 1e-4 E (E enters smoothly; round-off ~eps |L| / 1e-4)
    _check(lambda h: run(v0, E0 + h * E0), g_E, E0, "3D E", h=1e-4)
