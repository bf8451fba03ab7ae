"""Implicit, differentiable triangle-mesh cloth.

Written from the physics (the cloth engine SoftMAC couples to is not public).

Contract (the same for every engine of the package)::

    state = cloth.step(model, state, action=None, f_ext=None)
    state, info = cloth.step_with_info(model, state, action, f_ext)
    final, observations = cloth.rollout(model, state, actions, f_ext, n_steps,
                                        checkpoint="none", observe=None)
    params = cloth.get_params(model); model = cloth.apply_params(model, params)

* ``action``: (n_attach, 3) target positions [m] at t + dt of the attachment vertices
  (``model.attach``, one row per entry; repeated vertices average their rows).  None
  when the model has no attachments.
* ``f_ext``: (n_vertices, 3) external force on each vertex over the step [N] (e.g. the
  MPM contact reaction averaged over the MPM substeps), or None.
* ``state.x`` / ``state.v``: (n_vertices, 3) positions [m] / velocities [m/s];
  ``model.faces``: (n_faces, 3) int vertex indices.
* ``state.residual`` / ``state.n_unconverged``: the last solve's residual [m/s²] and the
  number of steps so far whose solve did not converge (floats).  Host-side drivers call
  :func:`check_converged` on the states they get back.

Model (per step of length ``h = dt``):

* **Membrane**: co-rotational (as-rigid-as-possible) triangle strain,
  ``E_m = k_stretch/2 · Σ_f A_f ||F_f − R_f||²_F = k_stretch/2 · Σ_f A_f Σ_i (σ_i − 1)²``
  with ``F_f`` the 3×2 deformation gradient in the triangle's rest frame, ``R_f`` its
  polar rotation and ``σ_i`` its singular values, evaluated in closed form,
  ``Σ(σ_i − 1)² = tr C − 2 sqrt(tr C + 2 sqrt(det C)) + 2`` with ``C = FᵀF`` (no SVD).
  A continuum model that does not soften under compression; ``k_stretch`` is a
  membrane stiffness [N/m]: uniaxial traction = ``k_stretch · (stretch − 1)``
  (zero Poisson ratio).
* **Bending**: discrete shells (Grinspun et al., SCA 2003),
  ``E_b = k_bend/2 · Σ_e 3|ē|²/(Ā_1 + Ā_2) · (θ_e − θ̄_e)²`` over interior edges, with
  the signed dihedral angle ``θ_e`` of the hinge (x0, x1, x2, x3) taken between
  triangles (x0, x1, x2) and (x1, x0, x3), which are consistently oriented whatever the
  stored winding (non-orientable meshes such as a Möbius strip work); ``θ̄_e`` is the
  rest shape's angle.  ``k_bend`` [J].
* **Mass** lumped from the area density: ``m_i = ρ · Σ_{f ∋ i} A_f / 3`` [kg].
* **Damping**: mass-proportional, force ``−c m_i v_i`` with ``c = damping`` [1/s],
  treated implicitly.
* **Gravity** ``g`` [m/s²], **external forces** ``f_ext`` [N] per vertex, and an optional
  **ground** half-space ``n · x ≥ ground_height`` enforced by the penalty
  ``κ/2 Σ m_i max(0, ground_height − n · x_i)²`` (``κ = ground_stiffness`` [1/s²]; a
  vertex resting on it sinks ``|g·n|/κ``).
* **Attachment** vertices follow the action (position control); **fixed** vertices
  keep their position.  There is no self-collision and no cloth–cloth contact.

Time integration is backward Euler written as a minimisation (Martin et al. 2011,
"variational implicit Euler"): ``x_{n+1} = argmin_x g(x)`` with the incremental
potential

    g(x) = Σ m/(2h²)|x − x_n − h v_n|² + Σ c m/(2h)|x − x_n|² + E(x) − Σ (f_ext + m g)·x

over the free vertices, then ``v_{n+1} = (x_{n+1} − x_n)/h``.  The minimisation is a
damped Newton method with at most ``n_newton`` iterations:

* each iteration solves ``H dx = −∇g`` with at most ``n_cg`` Jacobi-preconditioned
  conjugate-gradient iterations, ``H`` assembled from per-element blocks into 3×3
  vertex-pair blocks (a CG product is one gather and one fused multiply-add loop);
* the membrane blocks are projected to positive semi-definite (their eigenvalues, known
  in closed form, clamped at 0) and the bending blocks use their Gauss–Newton term
  ``k_b w ∇θ∇θᵀ`` (PSD), so ``H`` is positive definite and the CG step is a descent
  direction even where the cloth is compressed and buckles (g is then not convex);
* a bounded backtracking line search halves the step until g decreases (an Armijo
  test; where the change of g is at round-off level, as near convergence in float32,
  the decrease is judged from the directional derivatives at both ends instead).

The residual ``∇g`` is always exact, so these choices change how fast Newton converges,
not what it converges to.  Every loop is bounded.  A solve that ends above the
tolerance is reported: :class:`SolveInfo` per step, and in the state itself
(``ClothState.n_unconverged`` counts such steps along a rollout; host-side drivers call
:func:`check_converged`).

Gradients (``SolverConfig.adjoint``):

* ``"implicit"`` (default): a ``custom_vjp`` implementing the implicit-function theorem at
  the solution: one CG solve of ``H λ = ∂L/∂x_{n+1}`` with the exact assembled Hessian
  at the returned x (symmetric, so the transposed system is the same) and one VJP of the
  residual w.r.t. the inputs.  Exact for the exact minimiser, i.e. as exact as the
  forward and adjoint solves are converged.
* ``"unrolled"``: reverse-mode through the fixed-count Newton/CG/line-search scans: exact
  for what is computed, whatever the convergence, at a higher cost.

Measurements behind the defaults and the design history are in ``docs/cloth.md``.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from softmac_jax import mesh as mesh_lib
from softmac_jax.math import safe_div, safe_norm
from softmac_jax.scan import Policy, checkpointed_scan
from softmac_jax.types import check_finite_params, pytree_dataclass, static_field


@dataclasses.dataclass(frozen=True)
class SolverConfig:
    """Static settings of the implicit solve (hashable; changing one recompiles).

    Attributes:
      n_newton: maximum Newton iterations per step.
      n_cg:     maximum CG iterations per Newton iteration (and for the adjoint solve).
      tol:      Newton stops when the RMS of the mass-scaled residual ``|∇g_i| / m_i``
                is below ``tol`` [m/s²] (a force imbalance per unit mass; a position
                error of about ``dt² · tol`` per step).  The default suits float32,
                whose round-off floor on the towel is 0.1–0.2 m/s²; use ~1e-8
                in float64 when converged solves are needed (gradient checks).
      cg_rtol:  CG stops when its residual falls below ``cg_rtol`` times its right-hand
                side (inexact Newton forcing term) [-].
      adjoint:  "implicit" (custom_vjp at the solution) or "unrolled".
      n_cg_adjoint: maximum CG iterations of the implicit adjoint solve.
      adjoint_rtol: relative residual at which the adjoint CG stops [-] (the default
                suits float32; the float64 gradient checks use 1e-12).
      gauss_newton_bending: the forward Newton iterations use only the Gauss–Newton
                term k_b w ∇θ∇θᵀ of the bending Hessian (PSD, rank one per hinge,
                cheaper to build and to apply).  With False the exact bending blocks
                are used, and they are not projected: H may then be indefinite where
                the cloth is strongly bent.  The residual, hence the converged
                solution, and the implicit adjoint (exact Hessian) are unaffected; the
                unrolled adjoint differentiates the iterations as computed.
      project_psd: how the forward Newton system is kept positive definite where
                compression makes the exact membrane blocks indefinite (the cloth
                buckles): "auto" solves with the exact blocks and, when CG meets
                negative curvature, re-solves with every membrane block projected to
                PSD (its negative eigenvalues, known in closed form, clamped at 0);
                "always" projects in every iteration (robust, but only linearly
                convergent where g is not convex); "never" keeps the exact blocks
                (CG then stops at negative curvature).
      n_line_search: maximum step halvings of the backtracking line search per
                Newton iteration (0: always take the full Newton step).  When no
                halving decreases g the iterate is kept and the solve stops,
                reported as not converged.
    """

    n_newton: int = 4
    n_cg: int = 40
    tol: float = 0.5
    cg_rtol: float = 1e-2
    adjoint: str = "implicit"
    n_cg_adjoint: int = 100
    adjoint_rtol: float = 1e-4
    gauss_newton_bending: bool = True
    project_psd: str = "auto"
    n_line_search: int = 8


@pytree_dataclass
class ClothModel:
    """Cloth mesh, material and solver settings.

    Attributes:
      rest_x:           (n_vertices, 3) rest positions [m].
      tri_dm_inv:       (n_faces, 2, 2) inverse rest edge matrices in triangle frames [1/m].
      tri_area:         (n_faces,) rest triangle areas [m²].
      vert_area:        (n_vertices,) lumped rest area per vertex [m²].
      hinge_weight:     (n_hinges,) 3|ē|²/(Ā1+Ā2) [-].
      hinge_angle:      (n_hinges,) rest dihedral angles [rad].
      k_stretch:        () membrane stiffness [N/m].
      k_bend:           () bending stiffness [J].
      density:          () area density [kg/m²].
      damping:          () mass-proportional damping rate [1/s].
      gravity:          (3,) gravitational acceleration [m/s²].
      dt:               () time step [s].
      ground_height:    () ground plane offset along ``ground_normal`` [m].
      ground_stiffness: () ground penalty κ per unit mass [1/s²].
      n_vertices:       number of vertices (static).
      faces_t:          faces as a tuple of int triples (static).
      hinges_t:         hinge quadruples as a tuple (static).
      attach:           attachment vertex per action row, may repeat (static).
      fixed:            vertices held where they are (static).
      ground:           whether the ground half-space is active (static).
      ground_normal:    unit normal of the ground (static).
      solver:           SolverConfig (static).
    """

    rest_x: jax.Array
    tri_dm_inv: jax.Array
    tri_area: jax.Array
    vert_area: jax.Array
    hinge_weight: jax.Array
    hinge_angle: jax.Array
    k_stretch: jax.Array
    k_bend: jax.Array
    density: jax.Array
    damping: jax.Array
    gravity: jax.Array
    dt: jax.Array
    ground_height: jax.Array
    ground_stiffness: jax.Array
    n_vertices: int = static_field()
    faces_t: tuple = static_field()
    hinges_t: tuple = static_field()
    attach: tuple = static_field(default=())
    fixed: tuple = static_field(default=())
    ground: bool = static_field(default=False)
    ground_normal: tuple = static_field(default=(0.0, 1.0, 0.0))
    solver: SolverConfig = static_field(default=SolverConfig())

    @property
    def faces(self) -> np.ndarray:
        """(n_faces, 3) int32 vertex indices of the triangles."""
        return np.asarray(self.faces_t, np.int32).reshape(-1, 3)

    @property
    def hinges(self) -> np.ndarray:
        """(n_hinges, 4) int32 hinge quadruples (x0, x1, x2, x3)."""
        return np.asarray(self.hinges_t, np.int32).reshape(-1, 4)

    @property
    def n_attach(self) -> int:
        return len(self.attach)

    @property
    def mass(self) -> jax.Array:
        """(n_vertices,) lumped vertex masses [kg]."""
        return self.density * self.vert_area


@pytree_dataclass
class ClothState:
    """Per-step cloth state.

    Attributes:
      x: (n_vertices, 3) vertex positions [m].
      v: (n_vertices, 3) vertex velocities [m/s].
      residual: () RMS of |∇g_i| / m_i of the implicit solve that produced this state
        [m/s²] (0 for an initial state).  Not differentiated (stop_gradient).
      n_unconverged: () number of steps so far whose solve ended above
        ``SolverConfig.tol`` (a float, not an int, so that ``jax.grad`` and ``jax.vjp``
        over a ClothState need no ``allow_int``; 0 for an initial state).  A rollout
        carries it to its final state: check it with :func:`check_converged`.
    """

    x: jax.Array
    v: jax.Array
    residual: jax.Array
    n_unconverged: jax.Array


class SolveInfo(NamedTuple):
    """Diagnostics of one implicit solve.

    Attributes:
      residual:  () RMS of |∇g_i| / m_i over free vertices at the returned x [m/s²].
      n_newton:  () Newton iterations used (int32).
      n_cg:      () CG iterations used over all Newton iterations (int32).
      n_backtrack: () line-search step halvings over all Newton iterations (int32).
      n_projected: () Newton iterations solved with the PSD-projected membrane blocks
        (int32; see ``SolverConfig.project_psd``).
      potential_change: () g(returned x) − g(initial guess) [J]; <= 0 up to round-off
        (the line search only accepts steps that decrease g).
      converged: () whether residual <= tol (bool).
    """

    residual: jax.Array
    n_newton: jax.Array
    n_cg: jax.Array
    n_backtrack: jax.Array
    n_projected: jax.Array
    potential_change: jax.Array
    converged: jax.Array


class ClothNotConvergedError(RuntimeError):
    """Raised by :func:`check_converged` when some implicit solve did not converge."""


def check_converged(state: ClothState, *, warn: bool = False) -> None:
    """Host-side check that every implicit solve behind ``state`` converged.

    Call it on the state a rollout (or a driver loop of :func:`step`) returns, outside
    ``jit``.  Works on batched (vmapped) states too: every entry is checked.

    Args:
      state: ClothState (concrete arrays).
      warn: issue a ``RuntimeWarning`` instead of raising.

    Raises:
      ClothNotConvergedError: ``state.n_unconverged > 0`` or the state is not finite
        (unless ``warn``).
    """
    n_bad = float(np.sum(np.asarray(state.n_unconverged)))
    finite = bool(np.isfinite(np.asarray(state.x)).all() & np.isfinite(np.asarray(state.v)).all())
    if n_bad == 0 and finite:
        return
    msg = (f"cloth: {int(n_bad)} implicit solve(s) ended above the solver tolerance "
           f"(last residual {float(np.max(np.asarray(state.residual))):.3g} m/s²)"
           + ("" if finite else "; the state is not finite")
           + ": raise SolverConfig.n_newton / n_cg, reduce dt, or loosen tol")
    if warn:
        import warnings

        warnings.warn(msg, RuntimeWarning, stacklevel=2)
        return
    raise ClothNotConvergedError(msg)


@pytree_dataclass
class ClothParams:
    """The differentiable physical parameters of a :class:`ClothModel`.

    Attributes:
      k_stretch:        () membrane stiffness [N/m].
      k_bend:           () bending stiffness [J].
      density:          () area density [kg/m²].
      damping:          () mass-proportional damping rate [1/s].
      gravity:          (3,) gravitational acceleration [m/s²].
      dt:               () time step [s].
      ground_height:    () ground plane offset along ``ground_normal`` [m].
      ground_stiffness: () ground penalty κ per unit mass [1/s²].
    """

    k_stretch: jax.Array
    k_bend: jax.Array
    density: jax.Array
    damping: jax.Array
    gravity: jax.Array
    dt: jax.Array
    ground_height: jax.Array
    ground_stiffness: jax.Array


_PARAM_FIELDS = tuple(f.name for f in dataclasses.fields(ClothParams))


def get_params(model: ClothModel) -> ClothParams:
    """The differentiable parameter pytree of ``model`` (for optax / jax.grad)."""
    return ClothParams(**{name: getattr(model, name) for name in _PARAM_FIELDS})


def apply_params(model: ClothModel, params: ClothParams) -> ClothModel:
    """``model`` with its physical parameters replaced by ``params``.

    Raises:
      ValueError: ``params`` is not a ClothParams, a field's shape differs from the
        model's, or a concrete field holds NaN or inf (the message names the field).
    """
    if not isinstance(params, ClothParams):
        raise ValueError(f"params: expected a ClothParams, got {type(params).__name__}")
    check_finite_params(params)
    new = {}
    for name in _PARAM_FIELDS:
        old, val = getattr(model, name), getattr(params, name)
        if jnp.shape(val) != jnp.shape(old):
            raise ValueError(f"params.{name}: expected shape {jnp.shape(old)}, "
                             f"got {jnp.shape(val)}")
        new[name] = jnp.asarray(val, old.dtype)
    return model.replace(**new)


# ------------------------------------------------------------------------ building


def _positive(name, value):
    a = np.asarray(value, np.float64)
    if a.shape != () or not np.isfinite(a) or a <= 0:
        raise ValueError(f"{name}: must be a positive finite scalar, got {value!r}")


def _vertex_indices(name, idx, n):
    idx = tuple(int(i) for i in np.asarray(idx, np.int64).reshape(-1))
    bad = [i for i in idx if i < 0 or i >= n]
    if bad:
        raise ValueError(f"{name}: vertex indices out of range [0, {n}): {bad[:10]}")
    return idx


def make_model(
    mesh: mesh_lib.ClothMesh,
    *,
    k_stretch: float,
    k_bend: float,
    density: float,
    damping: float = 0.0,
    gravity=(0.0, -9.8, 0.0),
    dt: float = 2e-3,
    attach=(),
    fixed=(),
    ground_height: float | None = None,
    ground_normal=(0.0, 1.0, 0.0),
    ground_stiffness: float = 1e6,
    solver: SolverConfig = SolverConfig(),
    dtype=None,
) -> ClothModel:
    """Build a ClothModel on the host (validates the mesh and every parameter).

    Args:
      mesh: rest mesh (:mod:`softmac_jax.mesh`), also the default initial state.
      k_stretch: membrane stiffness [N/m] (> 0).
      k_bend: bending stiffness [J] (> 0).
      density: area density [kg/m²] (> 0).
      damping: mass-proportional damping rate [1/s] (>= 0).
      gravity: (3,) [m/s²].
      dt: time step [s] (> 0).
      attach: vertex index of each action row (position-controlled); may repeat, the
        targets of repeated rows are averaged.
      fixed: vertices that keep their position.
      ground_height: if given, enables the ground half-space ``n·x >= ground_height`` [m].
      ground_normal: (3,) ground normal (normalised here).
      ground_stiffness: penalty κ [1/s²] (> 0).
      solver: SolverConfig.
      dtype: float dtype of the arrays (default: JAX's default float).

    Raises:
      ValueError: bad mesh (see :func:`softmac_jax.mesh.validate_mesh`), non-positive
        stiffness/density/dt, negative damping, indices out of range, a vertex both
        attached and fixed, a non-finite ground height, or solver tolerances that are
        negative or not finite.
    """
    topo = mesh_lib.build_topology(mesh)
    n = mesh.n_vertices
    for name, val in (("k_stretch", k_stretch), ("k_bend", k_bend), ("density", density),
                      ("dt", dt), ("ground_stiffness", ground_stiffness)):
        _positive(name, val)
    if not np.isfinite(damping) or damping < 0:
        raise ValueError(f"damping: must be finite and >= 0, got {damping!r}")
    grav = np.asarray(gravity, np.float64)
    if grav.shape != (3,) or not np.isfinite(grav).all():
        raise ValueError(f"gravity: expected a finite (3,) vector, got {gravity!r}")
    attach = _vertex_indices("attach", attach, n)
    fixed = _vertex_indices("fixed", fixed, n)
    both = sorted(set(attach) & set(fixed))
    if both:
        raise ValueError(f"attach/fixed: vertices both attached and fixed: {both[:10]}")
    if solver.adjoint not in ("implicit", "unrolled"):
        raise ValueError(f"solver.adjoint: 'implicit' or 'unrolled', got {solver.adjoint!r}")
    if solver.n_newton < 1 or solver.n_cg < 1:
        raise ValueError("solver: n_newton and n_cg must be >= 1")
    if solver.project_psd not in ("auto", "always", "never"):
        raise ValueError(f"solver.project_psd: 'auto', 'always' or 'never', "
                         f"got {solver.project_psd!r}")
    if solver.n_line_search < 0:
        raise ValueError(f"solver.n_line_search: must be >= 0, got {solver.n_line_search}")
    if solver.n_cg_adjoint < 1:
        raise ValueError(f"solver.n_cg_adjoint: must be >= 1, got {solver.n_cg_adjoint}")
    for name in ("tol", "cg_rtol", "adjoint_rtol"):
        val = getattr(solver, name)
        if not (np.isfinite(val) and val >= 0):
            raise ValueError(f"solver.{name}: must be finite and >= 0, got {val!r}")
    if ground_height is not None and not np.isfinite(ground_height):
        raise ValueError(f"ground_height: must be finite (or None for no ground), got {ground_height!r}")
    gn = np.asarray(ground_normal, np.float64)
    if gn.shape != (3,) or not np.linalg.norm(gn) > 0:
        raise ValueError(f"ground_normal: expected a non-zero (3,) vector, got {ground_normal!r}")
    gn = tuple(float(c) for c in gn / np.linalg.norm(gn))

    dt_ = jnp.zeros((), dtype).dtype if dtype is None else jnp.dtype(dtype)
    arr = lambda a: jnp.asarray(np.asarray(a, np.float64), dt_)  # noqa: E731
    return ClothModel(
        rest_x=arr(mesh.vertices), tri_dm_inv=arr(topo.tri_dm_inv),
        tri_area=arr(topo.tri_area), vert_area=arr(topo.vert_area),
        hinge_weight=arr(topo.hinge_weight), hinge_angle=arr(topo.hinge_angle),
        k_stretch=arr(k_stretch), k_bend=arr(k_bend), density=arr(density),
        damping=arr(damping), gravity=arr(grav), dt=arr(dt),
        ground_height=arr(0.0 if ground_height is None else ground_height),
        ground_stiffness=arr(ground_stiffness),
        n_vertices=n,
        faces_t=tuple(map(tuple, np.asarray(mesh.faces).tolist())),
        hinges_t=tuple(map(tuple, topo.hinges.tolist())),
        attach=attach, fixed=fixed, ground=ground_height is not None,
        ground_normal=gn, solver=solver)


def init_state(model: ClothModel, x=None, v=None) -> ClothState:
    """Initial state: rest positions (or ``x``) and zero (or ``v``) velocities, with
    ``residual = n_unconverged = 0``.

    Raises:
      ValueError: wrong shape or non-finite values.
    """
    x = model.rest_x if x is None else jnp.asarray(x, model.rest_x.dtype)
    v = jnp.zeros_like(x) if v is None else jnp.asarray(v, model.rest_x.dtype)
    for name, a in (("x", x), ("v", v)):
        if a.shape != (model.n_vertices, 3):
            raise ValueError(f"{name}: expected shape ({model.n_vertices}, 3), got {a.shape}")
        if not isinstance(a, jax.core.Tracer) and not bool(jnp.isfinite(a).all()):
            raise ValueError(f"{name}: non-finite values")
    zero = jnp.zeros((), x.dtype)
    return ClothState(x=x, v=v, residual=zero, n_unconverged=zero)


# ------------------------------------------------------------------------ energies
#
# Element energies are written on edge vectors (no gathers), so their gradients are
# element-local; forces are assembled with a gather over a per-vertex incidence table
# instead of the scatter-add that autodiff would produce for the transpose of a gather
# (scatter-add is the slow operation on XLA:CPU).  Hessian-vector products are then
# forward-mode derivatives of that assembled gradient: gathers only.


def _cross(a, b):
    """Cross product of vectors stored as component triples of equal-shape arrays."""
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _sub(a, b):
    return (a[0] - b[0], a[1] - b[1], a[2] - b[2])


def _safe_sqrt(s):
    pos = s > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, s, 1.0)), 0.0)


def _membrane_terms(d1, d2, dm_inv, area, k):
    """Per-face k/2 A_f Σ_i (σ_i − 1)² and its round-off scale k/2 A_f (tr C + 2 s + 2)
    (the magnitude of the summands of the closed form) from the edge vectors
    d1 = x1 − x0, d2 = x2 − x0 (component triples of (n_faces,) arrays)."""
    m00, m01, m10, m11 = dm_inv[:, 0, 0], dm_inv[:, 0, 1], dm_inv[:, 1, 0], dm_inv[:, 1, 1]
    f1 = tuple(u * m00 + w * m10 for u, w in zip(d1, d2))
    f2 = tuple(u * m01 + w * m11 for u, w in zip(d1, d2))
    tr = _dot(f1, f1) + _dot(f2, f2)
    c = _cross(f1, f2)
    sdet = _safe_sqrt(_dot(c, c))  # σ1 σ2
    s = jnp.sqrt(tr + 2.0 * sdet)
    ka = 0.5 * k * area
    return ka * (tr - 2.0 * s + 2.0), ka * (tr + 2.0 * s + 2.0)


def _membrane_from_edges(d1, d2, dm_inv, area, k):
    """Σ_f k/2 A_f Σ_i (σ_i − 1)² from the edge vectors (see :func:`_membrane_terms`)."""
    return jnp.sum(_membrane_terms(d1, d2, dm_inv, area, k)[0])


def _dihedral_from_edges(e, a, b):
    """Signed dihedral angle between triangles (x0, x1, x2) and (x1, x0, x3) from
    e = x1 − x0, a = x2 − x0, b = x3 − x1 (component triples)."""
    na = _cross(e, a)
    nb = _cross(b, e)  # = (−e) × b
    s = _dot(_cross(na, nb), e) / _safe_sqrt(_dot(e, e))
    return jnp.arctan2(s, _dot(na, nb))


def _bending_terms(e, a, b, rest_angle, weight, k):
    """Per-hinge k_b/2 w (θ − θ̄)², θ − θ̄ wrapped to [−π, π]."""
    d = _dihedral_from_edges(e, a, b) - rest_angle
    d = d - 2 * jnp.pi * jnp.round(d / (2 * jnp.pi))
    return 0.5 * k * weight * d * d


def _bending_from_edges(e, a, b, rest_angle, weight, k):
    return jnp.sum(_bending_terms(e, a, b, rest_angle, weight, k))


def _take(x, idx):
    """x[idx] for a constant, in-range numpy index array (no index normalisation)."""
    return x.at[jnp.asarray(idx)].get(mode="promise_in_bounds")


def _comp(v):
    return (v[..., 0], v[..., 1], v[..., 2])


def _edges(model: ClothModel, x: jax.Array):
    """Edge vectors as component triples: ((d1, d2), (e, a, b) or None)."""
    xf = _take(x, model.faces)  # (F, 3, 3)
    x0, x1, x2 = _comp(xf[:, 0]), _comp(xf[:, 1]), _comp(xf[:, 2])
    mem = (_sub(x1, x0), _sub(x2, x0))
    if not model.hinges_t:
        return mem, None
    xh = _take(x, model.hinges)  # (H, 4, 3)
    y0, y1, y2, y3 = (_comp(xh[:, i]) for i in range(4))
    return mem, (_sub(y1, y0), _sub(y2, y0), _sub(y3, y1))


@functools.lru_cache(maxsize=32)
def _incidence(faces_t: tuple, hinges_t: tuple, n: int) -> np.ndarray:
    """(n, max_valence) indices into the stacked per-corner force slots of every
    triangle corner and hinge vertex touching each vertex; padding points at a final
    zero slot."""
    f = np.asarray(faces_t, np.int64).reshape(-1, 3)
    h = np.asarray(hinges_t, np.int64).reshape(-1, 4)
    owners = np.concatenate([f.T.ravel(), h.T.ravel()])  # slot s belongs to owners[s]
    order = np.argsort(owners, kind="stable")
    counts = np.bincount(owners, minlength=n)
    table = np.full((n, max(int(counts.max()), 1)), len(owners), np.int64)
    start = np.concatenate([[0], np.cumsum(counts)[:-1]])
    for i in range(n):
        table[i, : counts[i]] = order[start[i]: start[i] + counts[i]]
    return table.astype(np.int32)


def membrane_energy(model: ClothModel, x: jax.Array) -> jax.Array:
    """Co-rotational membrane energy k/2 Σ A ||F − R||² [J]."""
    (d1, d2), _ = _edges(model, x)
    return _membrane_from_edges(d1, d2, model.tri_dm_inv, model.tri_area, model.k_stretch)


def dihedral_angles(model: ClothModel, x: jax.Array) -> jax.Array:
    """(n_hinges,) signed dihedral angles [rad] (0 when flat)."""
    _, bend = _edges(model, x)
    return _dihedral_from_edges(*bend)


def bending_energy(model: ClothModel, x: jax.Array) -> jax.Array:
    """Discrete-shell bending energy k_b/2 Σ w (θ − θ̄)² [J]."""
    if not model.hinges_t:
        return jnp.zeros((), x.dtype)
    _, bend = _edges(model, x)
    return _bending_from_edges(*bend, model.hinge_angle, model.hinge_weight, model.k_bend)


def elastic_energy(model: ClothModel, x: jax.Array) -> jax.Array:
    """Membrane + bending energy [J]."""
    return membrane_energy(model, x) + bending_energy(model, x)


def _membrane_gradient(d1, d2, dm_inv, area, k):
    """Closed-form ∂E_m/∂(x0, x1, x2) from edge vectors (component triples)."""
    m00, m01, m10, m11 = dm_inv[:, 0, 0], dm_inv[:, 0, 1], dm_inv[:, 1, 0], dm_inv[:, 1, 1]
    f1 = tuple(u * m00 + w * m10 for u, w in zip(d1, d2))
    f2 = tuple(u * m01 + w * m11 for u, w in zip(d1, d2))
    tr = _dot(f1, f1) + _dot(f2, f2)
    c = _cross(f1, f2)
    d = _safe_sqrt(_dot(c, c))
    s = jnp.sqrt(tr + 2.0 * d)
    ka = k * area
    a1, a2 = ka * (1.0 - 1.0 / s), safe_div(ka, d * s)
    q1, q2 = _cross(f2, c), _cross(c, f1)  # d·∂d/∂f1, d·∂d/∂f2
    g_f1 = tuple(a1 * u - a2 * w for u, w in zip(f1, q1))
    g_f2 = tuple(a1 * u - a2 * w for u, w in zip(f2, q2))
    g1 = tuple(u * m00 + w * m01 for u, w in zip(g_f1, g_f2))
    g2 = tuple(u * m10 + w * m11 for u, w in zip(g_f1, g_f2))
    g0 = tuple(-(u + w) for u, w in zip(g1, g2))
    return g0, g1, g2


def _bending_gradient(e, a, b, rest_angle, weight, k, angle_scale=None):
    """Closed-form ∂E_b/∂(x0, x1, x2, x3) (Bridson et al. 2003 dihedral gradient), or
    ``angle_scale · ∂θ/∂(x0, x1, x2, x3)`` if ``angle_scale`` (n_hinges,) is given."""
    na, nb = _cross(e, a), _cross(b, e)
    le = _safe_sqrt(_dot(e, e))
    if angle_scale is None:
        theta = jnp.arctan2(_dot(_cross(na, nb), e) / le, _dot(na, nb))
        dth = theta - rest_angle
        dth = dth - 2 * jnp.pi * jnp.round(dth / (2 * jnp.pi))
        coef = k * weight * dth
    else:
        coef = angle_scale
    ua = tuple(-coef * u / _dot(na, na) for u in na)
    ub = tuple(-coef * u / _dot(nb, nb) for u in nb)
    ea, eb = _dot(_sub(a, e), e) / le, _dot(b, e) / le  # (x2 − x1)·ê, (x3 − x1)·ê
    fa, fb = _dot(a, e) / le, eb + le  # (x2 − x0)·ê, (x3 − x0)·ê
    g2 = tuple(le * u for u in ua)
    g3 = tuple(le * u for u in ub)
    g0 = tuple(ea * u + eb * w for u, w in zip(ua, ub))
    g1 = tuple(-(fa * u + fb * w) for u, w in zip(ua, ub))
    return g0, g1, g2, g3


def _element_gradients(model: ClothModel, x: jax.Array):
    """Per-corner element gradients ((3, F, 3) membrane, (4, H, 3) bending or None)."""
    (d1, d2), bend = _edges(model, x)
    vec = lambda c: jnp.stack(c, -1)  # noqa: E731
    g_mem = jnp.stack([vec(g) for g in _membrane_gradient(
        d1, d2, model.tri_dm_inv, model.tri_area, model.k_stretch)])
    g_bend = None
    if bend is not None:
        g_bend = jnp.stack([vec(g) for g in _bending_gradient(
            *bend, model.hinge_angle, model.hinge_weight, model.k_bend)])
    return g_mem, g_bend


def elastic_gradient(model: ClothModel, x: jax.Array) -> jax.Array:
    """(n_vertices, 3) ∂E/∂x of the elastic energy [N], assembled without scatters.

    The element gradients are computed under a ``lax.cond`` on ``x`` being finite (NaN
    otherwise, as they would be): the cond materialises them, which XLA:CPU would
    otherwise fuse into the assembly gather and recompute per gathered entry."""
    grads = _cond_or_fill(jnp.isfinite(x).all(), lambda x: _element_gradients(model, x), x,
                          jnp.nan)
    return _assemble(model, *grads)


def _cond_or_fill(pred, f, x, fill):
    """f(x) where ``pred``, else f's output shapes filled with ``fill``, through a
    ``lax.cond``: the cond materialises f's outputs, which XLA:CPU would otherwise
    fuse into a consuming gather and recompute per gathered entry."""
    filled = lambda x: jax.tree.map(lambda a: jnp.full(a.shape, fill, a.dtype),  # noqa: E731
                                    jax.eval_shape(f, x))
    return jax.lax.cond(pred, f, filled, x)


def elastic_forces(model: ClothModel, x: jax.Array) -> jax.Array:
    """(n_vertices, 3) elastic forces −∂E/∂x [N]."""
    return -elastic_gradient(model, x)


def _ground_depth(model, x):
    return jax.nn.relu(model.ground_height - x @ jnp.asarray(model.ground_normal, x.dtype))


def ground_energy(model: ClothModel, x: jax.Array) -> jax.Array:
    """Ground penalty κ/2 Σ m max(0, h − n·x)² [J] (0 if the ground is off)."""
    if not model.ground:
        return jnp.zeros((), x.dtype)
    depth = _ground_depth(model, x)
    return 0.5 * model.ground_stiffness * jnp.sum(model.mass * depth * depth)


def _ground_gradient(model, x):
    if not model.ground:
        return jnp.zeros_like(x)
    n = jnp.asarray(model.ground_normal, x.dtype)
    return -(model.ground_stiffness * model.mass * _ground_depth(model, x))[:, None] * n


def total_energy(model: ClothModel, state: ClothState) -> jax.Array:
    """Kinetic + elastic + ground + gravitational energy [J]."""
    m = model.mass
    kin = 0.5 * jnp.sum(m[:, None] * state.v**2)
    pot = -jnp.sum(m[:, None] * state.x * model.gravity)
    return kin + elastic_energy(model, state.x) + ground_energy(model, state.x) + pot


# -------------------------------------------------------------- assembled Hessian
#
# The Newton and adjoint linear systems use the Hessian of g assembled from per-element
# blocks: each triangle's 9×9 (closed form) and each hinge's 12×12 block of ∂²E
# (forward-mode derivatives of the closed-form hinge gradient along its 9 edge
# coordinates), computed once per Newton iteration.  The adjoint uses them exact; the
# forward Newton iterations use the PSD-projected membrane blocks and the Gauss–Newton
# bending term (SolverConfig).  Blocks are stored structure-of-arrays, elements on the
# last axis, and every small contraction is written as an unrolled sum (on XLA:CPU a
# reduction over a short axis is much slower than the same multiply-adds fused into one
# elementwise loop).  The solver then gathers them once into 3×3 blocks per pair of
# vertices sharing an element (:func:`assemble_hessian`), so that a product H d is one
# gather of d and one fused multiply-add loop.  :func:`hessian_matvec` is the
# element-wise product (a reference, and the unrolled adjoint's product).  The
# diagonal gives the Jacobi preconditioner.


class ElementHessian(NamedTuple):
    """Hessian of the incremental potential g at some x, per element.

    Attributes:
      mem:    (9, 9, n_faces) membrane blocks ∂²E/∂x_col ∂x_row, rows and columns
              ordered (corner, component) [N/m].
      bend:   (12, 12, n_hinges) bending blocks, likewise (zero-size without hinges)
              [N/m].
      diag:   (n_vertices, 1) inertia + damping term m (1/h² + c/h) [N/m].
      ground: (n_vertices, 1) active ground-penalty stiffness κ m (times n nᵀ) [N/m].
    """

    mem: jax.Array
    bend: jax.Array
    diag: jax.Array
    ground: jax.Array


def _local_jacobian(grad_fn, z):
    """(n_z, n_out, E) ∂(flattened grad_fn outputs)/∂z_j from one jvp per local
    coordinate; z is a tuple of component triples of (E,) arrays."""
    flat = [c for v in z for c in v]
    n_z = len(flat)
    eye = jnp.eye(n_z, dtype=flat[0].dtype)

    def jvp(t):
        ts = [t[j] * jnp.ones_like(flat[j]) for j in range(n_z)]
        tz = tuple(tuple(ts[3 * i: 3 * i + 3]) for i in range(len(z)))
        out = jax.jvp(grad_fn, (z,), (tz,))[1]
        return jnp.stack([c for v in out for c in v])

    return jax.vmap(jvp)(eye)


def _membrane_hessian(d1, d2, dm_inv, area, k, project=False):
    """(9, 9, n_faces) closed-form ∂²E_m/∂(x0, x1, x2)² from edge vectors, exact or
    (``project``: a Python bool, or a traced bool selecting at run time) projected to
    positive semi-definite.

    With f = (f1, f2) the columns of F, c = f1 × f2, d = |c|, s = sqrt(tr C + 2 d),
    q = ∂(d²/2)/∂f = (f2 × c, c × f1), Q = ∂q/∂f and w = f + q/d, the Hessian in f is
    ``k A [(1 − 1/s) I + w wᵀ/s³ + q qᵀ/(d³ s) − Q/(d s)]`` (the 1/d terms are dropped
    on a collapsed triangle, d <= eps tr C, where c is round-off).  Its eigensystem is
    known in closed form: with n = c/d, R = F (FᵀF)^(-1/2) and σ_1, σ_2 the singular
    values, it is ``k A [I − (2/s) t tᵀ − S⁻¹ ⊗ n nᵀ]`` (S = (FᵀF)^(1/2)): eigenvalue
    ``1 − 2/(σ1 + σ2)`` on the in-plane twist t = (n × R)/√2, ``1 − 1/σ_i`` on the
    out-of-plane modes n v_iᵀ (v_i the right singular vectors) and 1 on the three other
    in-plane modes.  Compression makes the twist and out-of-plane eigenvalues negative;
    the projection clamps them at 0: ``k A [I − min(1, 2/s) t tᵀ − M ⊗ n nᵀ]`` with
    ``M = V diag(min(1, 1/σ_i)) Vᵀ`` (on a collapsed triangle ``max(0, 1 − 1/s) I +
    f fᵀ/s³``).  The f-space Hessian maps to the corners through
    ∂f_α/∂x_a = G[a, α] I with G = (−1ᵀ Dm⁻¹; Dm⁻¹), a congruence, so PSD is kept.
    Written with broadcasts over small leading axes (elements last), so that XLA emits
    a few vectorised loops instead of one per entry."""
    dt = dm_inv.dtype
    e1, e2 = jnp.stack(d1), jnp.stack(d2)  # (3, F)
    f1 = e1 * dm_inv[:, 0, 0] + e2 * dm_inv[:, 1, 0]
    f2 = e1 * dm_inv[:, 0, 1] + e2 * dm_inv[:, 1, 1]
    f11, f22, f12 = _dot(f1, f1), _dot(f2, f2), _dot(f1, f2)
    tr = f11 + f22
    c = jnp.stack(_cross(f1, f2))
    d = _safe_sqrt(_dot(c, c))
    inv_s = 1.0 / jnp.sqrt(tr + 2.0 * d)
    # 1/d, dropped where d is at round-off level (c is then noise and q qᵀ/d³ would
    # be ~1/eps); the gradient's a2 q term is bounded there.
    big = d > jnp.finfo(dt).eps * tr
    inv_d = jnp.where(big, 1.0 / jnp.where(big, d, 1.0), 0.0)
    ka = k * area
    outer = lambda a, b: a[:, None] * b[None, :]  # noqa: E731
    eye6 = jnp.asarray(np.eye(6), dt)[:, :, None]
    if project is not True:
        q = jnp.concatenate([jnp.stack(_cross(f2, c)), jnp.stack(_cross(c, f1))])  # (6, F)
        w = jnp.concatenate([f1, f2]) + q * inv_d
        i3 = jnp.asarray(np.eye(3), dt)[:, :, None]
        q12 = 2.0 * outer(f1, f2) - outer(f2, f1) - f12 * i3  # ∂q1/∂f2
        dq = jnp.concatenate([
            jnp.concatenate([f22 * i3 - outer(f2, f2), q12], 1),
            jnp.concatenate([q12.transpose(1, 0, 2), f11 * i3 - outer(f1, f1)], 1)])
        hf = (ka * (1.0 - inv_s) * eye6
              + ka * inv_s ** 3 * outer(w, w) + ka * inv_d ** 3 * inv_s * outer(q, q)
              - ka * inv_d * inv_s * dq)
    if project is not False:  # True, or a traced bool: both, then a select
        hf_psd = _membrane_hessian_psd(f1, f2, f11, f22, f12, c, d, inv_d, inv_s, big, ka,
                                       eye6, outer)
        hf = hf_psd if project is True else jnp.where(project, hf_psd, hf)
    hf = hf.reshape(2, 3, 2, 3, -1)  # [α, i, β, j, face]
    g12 = dm_inv.transpose(1, 2, 0)  # (corner 1..2, α, F)
    g = jnp.concatenate([-(g12[:1] + g12[1:]), g12])  # (3 corners, 2, F)
    # mem[b, j, a, i] = Σ_{α, β} G[a, α] G[b, β] hf[α, i, β, j]
    mem = sum(g[:, be][:, None, None, None] * g[:, al][None, None, :, None]
              * hf[al, :, be, :].transpose(1, 0, 2)[None, :, None, :]
              for al in range(2) for be in range(2))
    return mem.reshape(9, 9, -1)  # [column (b, j), row (a, i), face]


def _psd2(b11, b12, b22):
    """Entries of the PSD projection (eigenvalues clamped at 0) of symmetric 2×2
    matrices [[b11, b12], [b12, b22]] (arrays), guarded for reverse mode."""
    half = 0.5 * (b11 - b22)
    rad = _safe_sqrt(half * half + b12 * b12)
    mean = 0.5 * (b11 + b22)
    lam1, lam2 = mean + rad, mean - rad
    # mixed signs: lam1 v1 v1ᵀ with v1 v1ᵀ = (B − lam2 I) / (lam1 − lam2)
    c = lam1 * jnp.where(rad > 0, 0.5 / jnp.where(rad > 0, rad, 1.0), 0.0)
    mixed = (c * (b11 - lam2), c * b12, c * (b22 - lam2))
    psd, nsd = lam2 >= 0, lam1 <= 0
    zero = jnp.zeros_like(b11)
    return tuple(jnp.where(psd, e, jnp.where(nsd, zero, mx))
                 for e, mx in zip((b11, b12, b22), mixed))


def _membrane_hessian_psd(f1, f2, f11, f22, f12, c, d, inv_d, inv_s, big, ka, eye6,
                          outer):
    """(6, 6, n_faces) PSD-projected f-space membrane Hessian (see
    :func:`_membrane_hessian`): the in-plane twist coefficient 2/s capped at 1, the
    out-of-plane 2×2 block ``k A (I − S⁻¹)`` with its eigenvalues clamped at 0.  Every
    division is guarded so that reverse mode through it (the unrolled adjoint) stays
    finite, e.g. at the rest state where C = I."""
    n = c * inv_d
    # R = F S⁻¹ with S⁻¹ = adj(C + d I) / (d s)
    sinv = ((f22 + d) * inv_d * inv_s, -f12 * inv_d * inv_s, (f11 + d) * inv_d * inv_s)
    r1 = f1 * sinv[0] + f2 * sinv[1]
    r2 = f1 * sinv[1] + f2 * sinv[2]
    t = jnp.concatenate([jnp.stack(_cross(n, r1)), jnp.stack(_cross(n, r2))])  # √2 t
    coef_t = 0.5 * ka * jnp.minimum(2.0 * inv_s, 1.0)
    o11, o12, o22 = _psd2(ka * (1.0 - sinv[0]), -ka * sinv[1], ka * (1.0 - sinv[2]))
    nn = outer(n, n)  # (3, 3, F)
    inplane = ka * (jnp.asarray(np.eye(3), nn.dtype)[:, :, None] - nn)
    hf = (jnp.concatenate([jnp.concatenate([inplane + o11 * nn, o12 * nn], 1),
                           jnp.concatenate([o12 * nn, inplane + o22 * nn], 1)])
          - coef_t * outer(t, t))
    f = jnp.concatenate([f1, f2])
    collapsed = ka * (jnp.maximum(0.0, 1.0 - inv_s) * eye6 + inv_s ** 3 * outer(f, f))
    return jnp.where(big, hf, collapsed)


def element_hessian(model: ClothModel, x: jax.Array, exact_bending: bool = True,
                    project_psd: bool = False) -> ElementHessian:
    """Per-element Hessian of g at x.  The membrane part is exact, or with
    ``project_psd`` (a bool, or a traced bool) projected to positive semi-definite
    (:func:`_membrane_hessian`);
    the bending part is exact, or with ``exact_bending=False`` its Gauss–Newton term
    k w ∇θ ∇θᵀ only (positive semi-definite, rank one per hinge, stored as the
    (12, n_hinges) factor sqrt(k w) ∇θ)."""
    mdl = model
    (d1, d2), bend = _edges(mdl, x)
    mem = _membrane_hessian(d1, d2, mdl.tri_dm_inv, mdl.tri_area, mdl.k_stretch,
                            project=project_psd)
    if bend is not None and not exact_bending:
        u = _bending_gradient(*bend, mdl.hinge_angle, mdl.hinge_weight, mdl.k_bend,
                              angle_scale=jnp.sqrt(mdl.k_bend * mdl.hinge_weight))
        bend_h = jnp.stack([c for v in u for c in v])  # (12, H)
    elif bend is not None:
        g_bend = lambda z: _bending_gradient(*z, mdl.hinge_angle,  # noqa: E731
                                             mdl.hinge_weight, mdl.k_bend)
        jz = _local_jacobian(g_bend, bend)  # (9, 12, H); e = x1 − x0, a = x2 − x0, b = x3 − x1
        je, ja, jb = jz[:3], jz[3:6], jz[6:]
        bend_h = jnp.concatenate([-(je + ja), je - jb, ja, jb])
    else:
        bend_h = jnp.zeros((12, 12, 0), x.dtype)
    m = mdl.mass[:, None]
    h = mdl.dt
    diag = m * (1.0 / (h * h) + mdl.damping / h)
    if mdl.ground:
        n = jnp.asarray(mdl.ground_normal, x.dtype)
        ground = jnp.where(x @ n < mdl.ground_height, mdl.ground_stiffness * mdl.mass,
                           0.0)[:, None]
    else:
        ground = jnp.zeros_like(diag)
    return ElementHessian(mem=mem, bend=bend_h, diag=diag, ground=ground)


def _assemble(model: ClothModel, y_mem, y_bend):
    """Per-vertex sums of per-corner values: y_mem (3, n_faces, ...) and y_bend
    (4, n_hinges, ...) -> (n_vertices, ...), a gather-sum over :func:`_incidence`."""
    tail = y_mem.shape[2:]
    slots = [y_mem.reshape((-1,) + tail)]
    if y_bend is not None:
        slots.append(y_bend.reshape((-1,) + tail))
    slots.append(jnp.zeros((1,) + tail, y_mem.dtype))
    slots = jnp.concatenate(slots)
    table = _incidence(model.faces_t, model.hinges_t, model.n_vertices)
    per_vertex = _take(slots, np.ascontiguousarray(table.T))  # (max_valence, n, ...)
    return sum(per_vertex[k] for k in range(table.shape[1]))


def _per_element(d, idx_t):
    """(3·n_corners, E) coordinates of d (n, 3) at the corners idx_t (n_corners, E)."""
    return _take(d, idx_t).transpose(0, 2, 1).reshape(-1, idx_t.shape[1])


def _rows_to_corners(y, n_corners):
    """(3·n_corners, E) -> (n_corners, E, 3)."""
    return y.reshape(n_corners, 3, -1).transpose(0, 2, 1)


def hessian_matvec(model: ClothModel, hess: ElementHessian, d: jax.Array) -> jax.Array:
    """(n_vertices, 3) H d for the Hessian of g (all rows, no prescribed-row masking)."""
    df = _per_element(d, np.ascontiguousarray(model.faces.T))
    y_mem = _rows_to_corners(sum(hess.mem[j] * df[j] for j in range(9)), 3)
    y_bend = None
    if hess.bend.shape[-1]:
        dh = _per_element(d, np.ascontiguousarray(model.hinges.T))
        if hess.bend.ndim == 2:  # Gauss–Newton factor
            y_bend = _rows_to_corners(hess.bend * sum(hess.bend[j] * dh[j]
                                                      for j in range(12)), 4)
        else:
            y_bend = _rows_to_corners(sum(hess.bend[j] * dh[j] for j in range(12)), 4)
    out = _assemble(model, y_mem, y_bend) + hess.diag * d
    if model.ground:
        n = jnp.asarray(model.ground_normal, d.dtype)
        out = out + hess.ground * (d @ n)[:, None] * n
    return out


@functools.lru_cache(maxsize=32)
def _block_structure(faces_t: tuple, hinges_t: tuple, n: int):
    """Host tables of the vertex-block (ELL) layout of the assembled Hessian.

    Returns (nbr, (mem_table, mem_ranges), (bend_table, bend_rows_a, bend_rows_b,
    bend_ranges)):
      nbr:        (K, n) column vertex of block slot k of row vertex i; slot 0 is i
                  itself, then the other vertices sharing an element with i by
                  decreasing number of shared elements; unused slots repeat i (their
                  blocks are zero).
      mem_table:  (S_m, 3, 3, n) indices into [0, mem (9, 9, F).ravel()] of the
                  membrane contributions to entry (row component c, column component
                  j) of each block; padding points at the leading zero.
      bend_table: (S_b, 3, 3, n) likewise into [0, mem, bend (12, 12, H).ravel()].
      bend_rows_a, bend_rows_b: (S_b, n) rows 1 + 4 h + corner into [0, u (4 H, 3)]
                  of the row / column corners' Gauss–Newton factors u of the same
                  contributions (a block is Σ u_a u_bᵀ).
      *_ranges:   K (start, stop) ranges of the table rows summed into each slot.
    """
    f = np.asarray(faces_t, np.int64).reshape(-1, 3)
    h = np.asarray(hinges_t, np.int64).reshape(-1, 4)
    nf, nh = len(f), len(h)
    contrib = ({}, {})  # membrane, bending: (i, j) -> [(corner a, corner b, element)]
    for cb, elems in zip(contrib, (f, h)):
        for e, el in enumerate(elems):
            for a, i in enumerate(el):
                for b, j in enumerate(el):
                    cb.setdefault((int(i), int(j)), []).append((a, b, e))
    count = lambda i, j: sum(len(cb.get((i, j), ())) for cb in contrib)  # noqa: E731
    pairs = set(contrib[0]) | set(contrib[1])
    rows = [[] for _ in range(n)]
    for i, j in pairs:
        if i != j:
            rows[i].append((-count(i, j), j))
    cols = [[i] + [j for _, j in sorted(r)] for i, r in enumerate(rows)]
    K = max(len(c) for c in cols)
    nbr = np.array([c + [c[0]] * (K - len(c)) for c in cols], np.int64).T  # (K, n)

    def tables(cb, nl, n_e, off):
        depth = np.zeros(K, np.int64)
        for i, c in enumerate(cols):
            for k, j in enumerate(c):
                depth[k] = max(depth[k], len(cb.get((i, j), ())))
        starts = np.concatenate([[0], np.cumsum(depth)])
        table = np.zeros((int(starts[-1]), 3, 3, n), np.int64)
        ra = np.zeros((int(starts[-1]), n), np.int64)
        rb = np.zeros_like(ra)
        for i, c in enumerate(cols):
            for k, j in enumerate(c):
                for m, (a, b, e) in enumerate(cb.get((i, j), ())):
                    row = starts[k] + m
                    ra[row, i], rb[row, i] = 1 + e * (nl // 3) + a, 1 + e * (nl // 3) + b
                    for ci in range(3):
                        for cj in range(3):
                            # element value [column (b, cj), row (a, ci), e]
                            table[row, ci, cj, i] = (1 + off + ((3 * b + cj) * nl + 3 * a + ci)
                                                     * n_e + e)
        ranges = tuple((int(starts[k]), int(starts[k + 1])) for k in range(K))
        return table.astype(np.int32), ra.astype(np.int32), rb.astype(np.int32), ranges

    tm, _, _, rm = tables(contrib[0], 9, nf, 0)
    tb, ra, rb, rbr = tables(contrib[1], 12, nh, 81 * nf)
    return nbr.astype(np.int32), (tm, rm), (tb, ra, rb, rbr)


def assemble_hessian(model: ClothModel, hess: ElementHessian) -> jax.Array:
    """(3, 3, K, n_vertices) vertex blocks of the assembled Hessian of g:
    ``blocks[c, j, k, i] = ∂²g / ∂x_{i,c} ∂x_{nbr[k, i], j}`` (:func:`_block_structure`),
    a gather-sum of the element blocks done once per Newton iteration, so that a CG
    product is one gather of d and one fused multiply-add loop.  Gauss–Newton bending
    blocks u_a u_bᵀ are formed from gathered rows of u (3 values per corner rather
    than 9 gathered entries per block)."""
    nbr, (tm, rm), (tb, ra, rb, rbr) = _block_structure(model.faces_t, model.hinges_t,
                                                        model.n_vertices)
    dtype = hess.mem.dtype
    n = model.n_vertices
    zero = jnp.zeros((3, 3, n), dtype)
    gn = hess.bend.ndim == 2
    parts = [jnp.zeros((1,), dtype), hess.mem.reshape(-1)]
    if not gn:
        parts.append(hess.bend.reshape(-1))
    vals = jnp.concatenate(parts)
    gm = _take(vals, tm)  # (S_m, 3, 3, n)
    slots = [sum((gm[m] for m in range(a, b)), zero) for a, b in rm]
    if hess.bend.shape[-1] and gn:
        u = jnp.concatenate([jnp.zeros((1, 3), dtype),
                             hess.bend.reshape(4, 3, -1).transpose(2, 0, 1).reshape(-1, 3)])
        ua, ub = _take(u, ra), _take(u, rb)  # (S_b, n, 3)
        slots = [sl + jnp.stack([jnp.stack([sum((ua[m, :, c] * ub[m, :, j] for m in range(a, b)),
                                                zero[0, 0]) for j in range(3)])
                                 for c in range(3)])
                 for sl, (a, b) in zip(slots, rbr)]
    elif hess.bend.shape[-1]:
        gb = _take(vals, tb)
        slots = [sl + sum((gb[m] for m in range(a, b)), zero) for sl, (a, b) in zip(slots, rbr)]
    diag = hess.diag[:, 0] * jnp.asarray(np.eye(3), dtype)[:, :, None]
    if model.ground:
        nrm = np.asarray(model.ground_normal)
        diag = diag + hess.ground[:, 0] * jnp.asarray(np.outer(nrm, nrm), dtype)[:, :, None]
    slots[0] = slots[0] + diag
    return jnp.stack(slots, axis=2)


def block_matvec(model: ClothModel, blocks: jax.Array, d: jax.Array) -> jax.Array:
    """(n_vertices, 3) H d from the vertex blocks of :func:`assemble_hessian`."""
    nbr = _block_structure(model.faces_t, model.hinges_t, model.n_vertices)[0]
    dg = _take(d, nbr)  # (K, n, 3)
    return jnp.stack([sum(blocks[c, j, k] * dg[k, :, j] for k in range(nbr.shape[0])
                          for j in range(3)) for c in range(3)], -1)


def _element_diagonal(model: ClothModel, hess: ElementHessian) -> jax.Array:
    """(n_vertices, 3) max(|diag H|, tiny) from the element blocks."""
    def corner_diag(hm, n_c):  # -> (n_c, E, 3)
        if hm.ndim == 2:  # Gauss–Newton factor u: diagonal u²
            return _rows_to_corners(hm * hm, n_c)
        idx = np.arange(3 * n_c)
        return _rows_to_corners(hm[idx, idx], n_c)

    y_bend = corner_diag(hess.bend, 4) if hess.bend.shape[-1] else None
    diag = _assemble(model, corner_diag(hess.mem, 3), y_bend) + hess.diag
    if model.ground:
        n = jnp.asarray(model.ground_normal, diag.dtype)
        diag = diag + hess.ground * n * n
    return jnp.maximum(jnp.abs(diag), jnp.finfo(diag.dtype).tiny)


def _jacobi(model: ClothModel, blocks: jax.Array) -> jax.Array:
    """(n_vertices, 3) inverse magnitudes of the Hessian's diagonal, 0 on prescribed
    rows: the Jacobi preconditioner."""
    diag = jnp.stack([blocks[c, c, 0] for c in range(3)], -1)
    tiny = jnp.finfo(diag.dtype).tiny
    return _free_mask(model, diag.dtype) / jnp.maximum(jnp.abs(diag), tiny)

# ---------------------------------------------------------------- implicit solve


class _Inputs(NamedTuple):
    """Differentiable inputs of one implicit solve."""

    model: ClothModel
    x_n: jax.Array
    v_n: jax.Array
    x_presc: jax.Array
    f_ext: jax.Array


def _free_mask(model: ClothModel, dtype) -> jax.Array:
    free = np.ones((model.n_vertices, 1))
    free[list(model.attach) + list(model.fixed)] = 0.0
    return jnp.asarray(free, dtype)


def _grad_objective(x: jax.Array, p: _Inputs) -> jax.Array:
    """∇g(x) [N] of the backward-Euler incremental potential (module docstring)."""
    m = p.model.mass[:, None]
    h = p.model.dt
    return (m / (h * h) * (x - p.x_n - h * p.v_n) + p.model.damping / h * m * (x - p.x_n)
            + elastic_gradient(p.model, x) + _ground_gradient(p.model, x)
            - p.f_ext - m * p.model.gravity)


def _residual(x: jax.Array, p: _Inputs) -> jax.Array:
    """R(x) = 0 at the solution: ∇g on free rows, x − x_presc on prescribed rows."""
    free = _free_mask(p.model, x.dtype)
    return free * _grad_objective(x, p) + (1 - free) * (x - p.x_presc)


def _potential(x: jax.Array, p: _Inputs):
    """(g(x) up to an x-independent constant [J], its round-off scale [J]): the
    incremental potential (module docstring), for the line search.  The inertia, damping
    and load terms are written on the step's displacement u = x − x_n (exact where x and
    x_n are close), and the scale sums the magnitudes of every summand: a change of g
    below a few eps times the scale is round-off."""
    mdl = p.model
    m = mdl.mass[:, None]
    h = mdl.dt
    free = _free_mask(mdl, x.dtype)
    u = x - p.x_n
    y = u - h * p.v_n
    kin = free * (m / (2 * h * h)) * y * y
    damp = free * (mdl.damping * m / (2 * h)) * u * u
    lin = -free * (p.f_ext + m * mdl.gravity) * u
    (d1, d2), bend = _edges(mdl, x)
    mem, mem_scale = _membrane_terms(d1, d2, mdl.tri_dm_inv, mdl.tri_area, mdl.k_stretch)
    e_kin, e_damp, e_ground = jnp.sum(kin), jnp.sum(damp), ground_energy(mdl, x)
    g = e_kin + e_damp + jnp.sum(lin) + jnp.sum(mem) + e_ground
    scale = e_kin + e_damp + jnp.sum(jnp.abs(lin)) + jnp.sum(mem_scale) + e_ground
    if bend is not None:
        eb = jnp.sum(_bending_terms(*bend, mdl.hinge_angle, mdl.hinge_weight, mdl.k_bend))
        g, scale = g + eb, scale + eb
    return g, scale


def _element_hessian_where(pred, model, x, exact_bending, project_psd=False):
    """:func:`element_hessian` where ``pred``, zeros elsewhere, through a ``lax.cond``.
    Besides skipping work, the cond materialises the element blocks, which XLA:CPU
    would otherwise fuse into the assembly gather and recompute there per gathered
    entry in scalar code."""
    return _cond_or_fill(pred, lambda x: element_hessian(model, x, exact_bending,
                                                         project_psd), x, 0)


def _linear_system(p, hess, assembled=True):
    """(matvec d -> H d on all rows, Jacobi preconditioner r -> P r masked to the free
    rows) from the element Hessians: assembled once here into vertex blocks, or with
    ``assembled=False`` applied element-wise (for the unrolled adjoint: reverse mode
    through the assembly gather is a large scatter-add, slow on XLA:CPU)."""
    if not assembled:
        pinv = _free_mask(p.model, hess.mem.dtype) / _element_diagonal(p.model, hess)
        return lambda d: hessian_matvec(p.model, hess, d), lambda r: pinv * r
    blocks = assemble_hessian(p.model, hess)
    pinv = _jacobi(p.model, blocks)
    return lambda d: block_matvec(p.model, blocks, d), lambda r: pinv * r


def _accel_rms(r, p):
    free = _free_mask(p.model, r.dtype)
    nfree = jnp.maximum(jnp.sum(free), 1.0)
    return jnp.sqrt(jnp.sum((free * r / p.model.mass[:, None]) ** 2) / nfree)


def _loop(cond, body, init, max_iter: int, differentiable: bool):
    """Bounded loop: a masked fixed-count scan if differentiable, else a while_loop."""
    if differentiable:
        def f(c, _):
            new = body(c)
            keep = cond(c)
            return jax.tree.map(lambda a, b: jnp.where(keep, a, b), new, c), None
        return jax.lax.scan(f, init, None, length=max_iter)[0]

    def cond_w(c):
        return cond(c[0]) & (c[1] < max_iter)

    return jax.lax.while_loop(cond_w, lambda c: (body(c[0]), c[1] + 1), (init, 0))[0]


def _pcg(matvec, b, precond, n_iter, rtol, differentiable):
    """Preconditioned CG for A y = b, A SPD on the free rows, ``precond`` an SPD
    approximation of A⁻¹ (zero on prescribed rows); stops on negative curvature
    (keeping the last iterate) or when |r| <= rtol |b|.  b and the range of
    ``precond`` lie in the free rows, hence so does every search direction: ``matvec``
    need only be right on such vectors.  Returns (y, iterations, whether negative
    curvature was met)."""
    dot = lambda u, w: jnp.dot(u.reshape(-1), w.reshape(-1))  # noqa: E731
    bb = dot(b, b)
    z = precond(b)
    init = (jnp.zeros_like(b), b, z, dot(b, z), bb, jnp.array(False), jnp.int32(0))

    def cond(c):
        return (~c[5]) & (c[4] > rtol * rtol * bb)

    def body(c):
        y, r, pdir, rz, _, _, it = c
        ap = matvec(pdir)
        pap = dot(pdir, ap)
        ok = pap > 0
        alpha = jnp.where(ok, safe_div(rz, pap), 0.0)
        y = y + alpha * pdir
        r = r - alpha * ap
        z = precond(r)
        rz_new = dot(r, z)
        beta = safe_div(rz_new, rz)
        return y, r, z + beta * pdir, rz_new, dot(r, r), ~ok, it + 1

    out = _loop(cond, body, init, n_iter, differentiable)
    return out[0], out[6], out[5]


# Line-search constants: sufficient-decrease fraction of the Armijo test, and the
# round-off allowance (in units of eps times the potential's scale) below which a
# change of g is not trusted and the decrease is judged from directional derivatives.
_ARMIJO = 1e-4
_ROUNDOFF = 64.0


def _line_search(p, evaluate, x, r, g, scale, dx, differentiable):
    """Backtracking on g along dx: the first step α in 1, 1/2, ..., 2^-n_line_search
    with g(x + α dx) − g(x) <= c α ∇g·dx, or, where that change is within round-off
    (|Δg| <= ROUNDOFF eps scale), with its trapezoid estimate from the directional
    derivatives α (∇g(x) + ∇g(x + α dx))·dx / 2 <= c α ∇g·dx.  Returns
    ((x, ∇g, g, scale) at the accepted point, or the input point if none is accepted;
    accepted (bool); halvings used (int32))."""
    n_ls = p.model.solver.n_line_search
    dot = lambda u, w: jnp.sum(u * w)  # noqa: E731
    eps = jnp.finfo(x.dtype).eps
    d0 = dot(r, dx)
    slope = jnp.minimum(d0, 0.0)

    def trial(alpha):
        xt = x + alpha * dx
        rt, gt, st = evaluate(xt)
        dg = gt - g
        armijo = dg <= _ARMIJO * alpha * slope
        roundoff = jnp.abs(dg) <= _ROUNDOFF * eps * jnp.maximum(scale, st)
        trapezoid = 0.5 * alpha * (d0 + dot(rt, dx)) <= _ARMIJO * alpha * slope
        ok = jnp.isfinite(gt) & (armijo | (roundoff & trapezoid))
        return (xt, rt, gt, st), ok

    first, ok = trial(jnp.ones((), x.dtype))
    if n_ls == 0:
        return first, jnp.array(True), jnp.int32(0)

    def halve(c):
        _, _, alpha, j = c
        alpha = 0.5 * alpha
        pt, ok = trial(alpha)
        return pt, ok, alpha, j + 1

    init = (first, ok, jnp.ones((), x.dtype), jnp.int32(0))
    if differentiable:  # fixed count, skipped by a cond once accepted
        def body(c, _):
            return jax.lax.cond(c[1], lambda c: c, halve, c), None
        pt, ok, _, j = jax.lax.scan(body, init, None, length=n_ls)[0]
    else:
        pt, ok, _, j = jax.lax.while_loop(lambda c: (~c[1]) & (c[3] < n_ls), halve, init)
    pt = jax.tree.map(lambda a, b: jnp.where(ok, a, b), pt, (x, r, g, scale))
    return pt, ok, j


def _newton(p: _Inputs, x0: jax.Array, differentiable: bool):
    """Damped Newton–CG on g.  Iteration k holds x_k with its residual (free rows of
    ∇g) and potential; it stops if the residual is below tol, k equals n_newton or the
    previous line search failed; otherwise it solves for the Newton step and
    line-searches along it.  With ``project_psd="auto"`` an iteration whose CG meets
    negative curvature takes no step but has the next loop pass solve again with the
    projected membrane blocks (one loop body, so reverse mode compiles one copy of the
    solve).  The reported residual is that of the returned x."""
    cfg = p.model.solver
    free = _free_mask(p.model, x0.dtype)
    auto = cfg.project_psd == "auto"
    exact_bending = not cfg.gauss_newton_bending

    def evaluate(x):
        g, scale = _potential(x, p)
        return free * _grad_objective(x, p), g, scale

    def hessian(x, done, project):
        if not auto:
            project = cfg.project_psd == "always"
        return _element_hessian_where(~done, p.model, x, exact_bending, project)

    def cond(c):
        return ~c[-2]

    def body(c):
        x, r, g, scale, k, kcg, kls, kproj, project, stalled, _, _ = c
        res = _accel_rms(r, p)
        done = (res <= cfg.tol) | (k >= cfg.n_newton) | stalled

        def solve_(hess):
            hvp, precond = _linear_system(p, hess, assembled=not differentiable)
            return _pcg(lambda d: free * hvp(d), -r, precond, cfg.n_cg, cfg.cg_rtol,
                        differentiable)

        none = lambda _: (jnp.zeros_like(x), jnp.int32(0), jnp.array(False))  # noqa: E731
        dx, it, neg = jax.lax.cond(done, none, solve_, hessian(x, done, project))
        retry = (neg & ~project & ~done) if auto else jnp.array(False)
        skip = done | retry
        keep = lambda dx: ((x, r, g, scale), jnp.array(True), jnp.int32(0))  # noqa: E731
        search = lambda dx: _line_search(p, evaluate, x, r, g, scale, dx,  # noqa: E731
                                         differentiable)
        (x, r, g, scale), ok, nb = jax.lax.cond(skip, keep, search, dx)
        used_proj = ~done & (project if auto else cfg.project_psd == "always")
        return (x, r, g, scale, k + jnp.where(skip, 0, 1), kcg + it, kls + nb,
                kproj + jnp.where(used_proj, 1, 0), retry, stalled | ~ok, done, res)

    r0, g0, s0 = evaluate(x0)
    zi, zb = jnp.int32(0), jnp.array(False)
    init = (x0, r0, g0, s0, zi, zi, zi, zi, zb, zb, zb, jnp.zeros((), x0.dtype))
    n_pass = (2 * cfg.n_newton if auto else cfg.n_newton) + 1
    x, _, g, _, k, kcg, kls, kproj, _, _, _, res = _loop(cond, body, init, n_pass,
                                                          differentiable)
    return x, SolveInfo(residual=res, n_newton=k, n_cg=kcg, n_backtrack=kls,
                        n_projected=kproj, potential_change=g - g0,
                        converged=res <= cfg.tol)


@jax.custom_vjp
def _solve_implicit(p: _Inputs, x0: jax.Array):
    return _newton(p, x0, differentiable=False)


def _solve_implicit_fwd(p, x0):
    x, info = _newton(p, x0, differentiable=False)
    return (x, info), (x, p)


def _solve_implicit_bwd(res, cts):
    x, p = res
    ct = cts[0]
    cfg = p.model.solver
    free = _free_mask(p.model, x.dtype)
    hvp, precond = _linear_system(p, _element_hessian_where(jnp.any(ct != 0), p.model, x,
                                                            True))
    lam_f = _pcg(lambda d: free * hvp(d), free * ct, precond,
                 cfg.n_cg_adjoint, cfg.adjoint_rtol, differentiable=False)[0]
    lam = lam_f + (1 - free) * (ct - hvp(lam_f))
    p_bar = jax.vjp(lambda q: _residual(x, q), p)[1](-lam)[0]
    return p_bar, jnp.zeros_like(x)


_solve_implicit.defvjp(_solve_implicit_fwd, _solve_implicit_bwd)


def solve(p: _Inputs, x0: jax.Array):
    """x_{n+1} and SolveInfo, with the gradient rule of ``p.model.solver.adjoint``."""
    if p.model.solver.adjoint == "unrolled":
        return _newton(p, x0, differentiable=True)
    return _solve_implicit(p, x0)


# ------------------------------------------------------------------------- stepping


def prescribed_positions(model: ClothModel, state: ClothState, action) -> jax.Array:
    """(n_vertices, 3) positions with attachment targets and fixed vertices applied;
    targets of repeated attachment rows are averaged."""
    x = state.x
    if action is None:
        if model.attach:
            raise ValueError(f"action: the model has {model.n_attach} attachment rows, "
                             f"expected shape ({model.n_attach}, 3), got None")
        return x
    action = jnp.asarray(action, x.dtype)
    if action.shape != (model.n_attach, 3):
        raise ValueError(f"action: expected shape ({model.n_attach}, 3), got {action.shape}")
    uniq, inv, cnt = np.unique(np.asarray(model.attach), return_inverse=True,
                               return_counts=True)
    if not model.attach:
        return x
    tgt = jnp.zeros((len(uniq), 3), x.dtype).at[inv].add(action) / cnt[:, None]
    return x.at[uniq].set(tgt)


def step_with_info(model: ClothModel, state: ClothState, action=None, f_ext=None):
    """One implicit backward-Euler step; returns (new ClothState, SolveInfo).

    Args:
      model: ClothModel.
      state: ClothState at time t.
      action: (n_attach, 3) target positions of the attachment rows at t + dt [m]
        (None when the model has no attachments).
      f_ext: (n_vertices, 3) external forces over the step [N], or None.

    Returns:
      (state at t + dt, SolveInfo).  The new state's ``residual`` is the solve's and
      its ``n_unconverged`` is the input's plus one if the solve did not converge.

    Raises:
      ValueError: ``action`` or ``f_ext`` of the wrong shape, or an action given to a
        model without attachments.
    """
    x_n, v_n = state.x, state.v
    for name, a in (("state.x", x_n), ("state.v", v_n)):
        if jnp.shape(a) != (model.n_vertices, 3):
            raise ValueError(f"{name}: expected shape ({model.n_vertices}, 3), "
                             f"got {jnp.shape(a)}")
    f_ext = jnp.zeros_like(x_n) if f_ext is None else jnp.asarray(f_ext, x_n.dtype)
    if f_ext.shape != x_n.shape:
        raise ValueError(f"f_ext: expected shape {x_n.shape}, got {f_ext.shape}")
    x_presc = prescribed_positions(model, state, action)
    free = _free_mask(model, x_n.dtype)
    h = model.dt
    x0 = free * (x_n + h * v_n + h * h * model.gravity) + (1 - free) * x_presc
    x, info = solve(_Inputs(model, x_n, v_n, x_presc, f_ext), x0)
    failed = jnp.where(info.converged, 0.0, 1.0).astype(x.dtype)
    new = ClothState(x=x, v=(x - x_n) / h,
                     residual=jax.lax.stop_gradient(info.residual.astype(x.dtype)),
                     n_unconverged=jax.lax.stop_gradient(
                         jnp.asarray(state.n_unconverged, x.dtype) + failed))
    return new, info


def step(model: ClothModel, state: ClothState, action=None, f_ext=None) -> ClothState:
    """One implicit backward-Euler step (see :func:`step_with_info`)."""
    return step_with_info(model, state, action, f_ext)[0]


def rollout(model: ClothModel, state: ClothState, actions=None, f_ext=None,
            n_steps: int | None = None, *, checkpoint: Policy = "none", observe=None):
    """``n_steps`` steps of :func:`step` through :func:`softmac_jax.scan.checkpointed_scan`
    (not jitted: callers jit).

    Args:
      actions: (T, n_attach, 3) attachment targets per step [m], or None (a model
        without attachments).
      f_ext: (T, n_vertices, 3) external forces per step [N], or None.
      n_steps: number of steps; defaults to the T of ``actions`` / ``f_ext``.
      checkpoint: gradient-checkpoint policy: "none", "step", an int K or "sqrt"
        (see :mod:`softmac_jax.scan`).
      observe: optional ``f(state) -> pytree`` recorded after every step.

    Returns:
      (final ClothState, observations stacked with a leading (T,) axis, or None).
      ``final.n_unconverged`` counts the steps whose solve did not converge
      (:func:`check_converged`).

    Raises:
      ValueError: no way to tell the number of steps, or inputs whose leading axes
        disagree with it.
    """
    dtype = state.x.dtype
    actions = None if actions is None else jnp.asarray(actions, dtype)
    f_ext = None if f_ext is None else jnp.asarray(f_ext, dtype)
    lengths = {name: a.shape[0] for name, a in (("actions", actions), ("f_ext", f_ext))
               if a is not None}
    if n_steps is None:
        if not lengths:
            raise ValueError("rollout: give n_steps, actions or f_ext")
        n_steps = next(iter(lengths.values()))
    for name, t in lengths.items():
        if t != n_steps:
            raise ValueError(f"{name}: expected a leading axis of n_steps = {n_steps}, got {t}")

    def body(s, inp):
        s = step(model, s, *inp)
        return s, (observe(s) if observe is not None else None)

    return checkpointed_scan(body, state, (actions, f_ext), n_steps, checkpoint)


def equilibrium(model: ClothModel, state: ClothState, action=None, f_ext=None,
                n_steps: int = 50, pseudo_dt: float = 0.5) -> ClothState:
    """Static equilibrium by quasi-static pseudo-time steps (velocity reset to 0 before
    each implicit step of length ``pseudo_dt`` [s]); returns the state with v = 0."""
    mdl = model.replace(dt=jnp.asarray(pseudo_dt, model.dt.dtype),
                        damping=jnp.zeros_like(model.damping))

    def body(s, _):
        s = step(mdl, s.replace(v=jnp.zeros_like(s.v)), action, f_ext)
        return s, None

    s = jax.lax.scan(body, state, None, length=n_steps)[0]
    return s.replace(v=jnp.zeros_like(s.v))


def triangle_quality(model: ClothModel, x: jax.Array):
    """(area ratio (n_faces,), |dihedral| (n_hinges,)) for inversion checks."""
    f = model.faces
    n = jnp.cross(x[f[:, 1]] - x[f[:, 0]], x[f[:, 2]] - x[f[:, 0]])
    ratio = 0.5 * safe_norm(n) / model.tri_area
    return ratio, jnp.abs(dihedral_angles(model, x))
