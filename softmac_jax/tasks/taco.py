"""Make taco: two rim points of a cloth tortilla fold it over plastic fillings (cloth → MPM).

SoftMAC's "make taco" (paper Fig. 7d; the reference's ``soft_cloth/demo_taco``).

Scene (world y-up; the reference's units, an MPM domain [0, 5]³, dx = 5/64 at
paper scale):

* **Tortilla**: a horizontal disc of radius 1.5 centred at (2.5, 2.0, 2.5),
  made of concentric hexagonal rings (:func:`~softmac_jax.tasks.assets.tortilla_mesh`:
  8 rings, 217 vertices, 384 faces, 651 DoFs at paper scale, the reference's
  ``tortilla.obj``).  Implicit cloth (:mod:`softmac_jax.cloth`) with the
  reference's k_stretch 5000, k_bend 1.5, area density 1.0, no gravity, a
  cloth step of 2e-3.  The centre line (the z axis of the disc, x = 0, with the
  ±z rim points) is fixed: it is the fold's hinge.  The two **control points**
  are the ±x rim vertices (181 and 205 at paper scale), position-controlled
  cloth attachments.
* **Fillings**: a cylinder of radius 1.25 and height 0.2 whose bottom is 5e-3
  above the tortilla, von Mises plastic (the reference's E = 5000, ν = 0.2,
  τ_y = 60 at code density 1), gravity −5 along y.  Its total mass is the
  reference's code mass (10000 particles × (dx/2)², dx = 5/64: 15.3) and its
  wave speed and yield strain the reference's: ρ = that mass / the cylinder's
  volume, E = 5000 ρ, τ_y = 60 ρ.  Uniform random particles (seeded).
* Cloth–MPM contact (``scene.ClothContact``): sticky, β = 666, d̂ = 0.025 (the
  reference's), traced; forecast contact model; slip walls.

Actions: the ±x control points move in the vertical x–y plane.  ``params`` is
the (S, 2, 2) array of per-step increments δ = (Δx, Δy) of the two control
points [length per coupled step], piecewise constant over segments of
``steps_per_segment`` coupled steps (paper: 200 segments of one step, the
reference's 4 × 200 = 800 variables).  The attachment targets are
``a₀ + cumulative sum of δ``.  Initial actions: static (δ = 0, the reference's
"choice 0").

Projection after each update (:meth:`Taco.project`, the reference's): δ is
clipped to ±``max_step`` (0.01 per 2 ms step at paper scale), then the
cumulative offsets (Δx, Δy) of both points are clamped, coordinate by
coordinate, to Δy ∈ [−R, R], Δx₁ ≤ √(R² − Δy₁²) − R (the +x point) and
Δx₂ ≥ R − √(R² − Δy₂²) (the −x point), R = 1.5: each control point stays inside
the circle of radius R about the tortilla's centre in the x–y plane (the fold
cannot stretch the cloth across the hinge).  δ is then re-derived from the
clamped offsets.  The clamped region is convex, so clamping the offsets at the
segment ends keeps every step of a segment inside it.

Loss: the Chamfer distance (:func:`~softmac_jax.tasks.losses.chamfer`, means)
between the fillings and the target, summed over the frames of the last tenth
of the episode (paper: coupled steps 180, 181, …, 200 = MPM frames 1800, 1810,
…, 2000, the reference's).  Adam, betas (0.9, 0.999), lr 5e-4 (the
reference's).  The small scale uses lr 4e-3 (its fewer iterations and longer
steps), betas (0.5, 0.999) and global-norm clipping at 10 before Adam
(``optax.clip_by_global_norm``): the gradient norm of this scene jumps by
orders of magnitude between iterations, and with the reference's b1 = 0.9 the
momentum carried the loss back up after its best iteration (docs/tasks_cloth.md).

Target (made here, cached): the fillings at the end of a forward run of the
reference's hand-made fold (its "choice 1", which most likely made its target
file): with r = 0.3 · 5 / (π/2 + 3), both control points rise by 4 r = 1.31
and move inward by (2 + π/2) r = 1.17, linearly over the episode.

Deviations from the reference code, and why:

* The cloth is this package's implicit cloth (the reference's DiffClothAI is
  not public); its k_stretch [N/m], k_bend [J] and density [kg/m²] take the
  reference's numbers.
* All 17 centre-line vertices are fixed (the reference attaches 15 of them, as
  static position targets, plus the two control points; its vertex numbering
  differs from ``mesh.hex_disc`` off the rim).
* The increments are piecewise constant over segments at the small and tiny
  scales (one per step at paper scale, as in the reference); the reference's
  δ₀ = 0 is not imposed (our attachment target is the position at the end of
  each step).  After the offsets are clamped, a re-derived δ may exceed
  ``max_step`` (the reference clamps in the same order).
* The reference's clamp of the cloth action-gradient norm into [0.05, 4 dim]
  is not used (no gradient scaling).
* Correct barycentric weights in the cloth contact (the reference permutes
  them, softmac_facts §4.3); Chamfer as a mean (the reference sums).
* Densities as described above (the reference's particle volume (dx/2)²).
* The target is made here (the reference ships an opaque array).
* Precision: float64 (the reference's cloth runs in float64).

The small scale crops the grid around the fold (dx = 5/32), samples 600
particles, an MPM substep of 1e-3 with 4 substeps per cloth step (4e-3) and a
40-step episode (0.16), with softer fillings (E = 2000 ρ, τ_y = 40 ρ) so that
the longer substep satisfies the CFL bound.  The tiny scale uses a 4-ring
tortilla (61 vertices, 96 faces) and a few dozen particles.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np

from softmac_jax import cloth, contact, mpm, scene
from softmac_jax.tasks import assets, losses
from softmac_jax.tasks.base import Task, TaskConfig, hold

DOMAIN = 5.0
CENTER = (2.5, 2.0, 2.5)
RADIUS = 1.5
FILLING_RADIUS = 1.25
FILLING_HEIGHT = 0.2
FILLING_GAP = 5e-3
#: The reference's code mass of the fillings: 10000 particles × (dx/2)², dx = 5/64.
FILLING_MASS = 10000 * (DOMAIN / 64 / 2) ** 2
#: The reference's "choice 1" fold: r = 0.3 · 5 / (π/2 + 3).
FOLD_R = 0.3 * DOMAIN / (np.pi / 2 + 3)
FOLD_RISE = 4 * FOLD_R
FOLD_INWARD = (2 + np.pi / 2) * FOLD_R


@dataclasses.dataclass(frozen=True)
class TacoConfig(TaskConfig):
    """Per-scale numbers of :class:`Taco` (see the module docstring).

    Attributes:
      n_rings:       rings of the tortilla mesh (even; 8: the reference's 384 faces).
      dx:            MPM grid spacing; crop: crop the grid around the fold.
      n_particles:   filling particles.
      dt:            MPM substep; substeps: K per cloth step (cloth dt = K dt).
      E, nu, yield_stress: the fillings' moduli at code density 1 (scaled by ρ).
      k_stretch, k_bend, cloth_density: the tortilla's.
      gravity:       the fillings' gravity along y.
      friction, d_hat, softness, search_radius: the cloth contact's.
      max_step:      bound of |δ| per coupled step (the projection's clip).
      fold_fraction: fraction of the reference's fold made by the target run.
      cloth_tol, cloth_newton, cloth_cg, adjoint_rtol: implicit cloth solver.
    """

    n_rings: int = 8
    dx: float = DOMAIN / 64
    crop: bool = False
    n_particles: int = 10000
    dt: float = 2e-4
    substeps: int = 10
    E: float = 5000.0
    nu: float = 0.2
    yield_stress: float = 60.0
    k_stretch: float = 5000.0
    k_bend: float = 1.5
    cloth_density: float = 1.0
    gravity: float = -5.0
    friction: float = 1.0
    d_hat: float = 0.025
    softness: float = 666.0
    search_radius: float = 0.1
    max_step: float = 0.01
    fold_fraction: float = 1.0
    cloth_tol: float = 1e-6
    cloth_newton: int = 6
    cloth_cg: int = 60
    adjoint_rtol: float = 1e-10


class Taco(Task):
    """Two rim points of a cloth tortilla fold it over plastic fillings."""

    name = "taco"
    summary = "two rim points of a cloth tortilla fold it over plastic fillings (cloth -> MPM)"
    configs = {
        "paper": TacoConfig(dtype="float64", n_steps=200, steps_per_segment=1, loss_start=180, loss_stride=1,
                            checkpoint=10, lr=5e-4, betas=(0.9, 0.999), iters=25),
        "small": TacoConfig(dtype="float64", dx=DOMAIN / 32, crop=True, n_particles=600, dt=1e-3, substeps=4,
                            E=2000.0, yield_stress=40.0, n_steps=40, steps_per_segment=5, loss_start=36,
                            loss_stride=1, checkpoint="none", max_step=0.08, search_radius=0.15, lr=4e-3,
                            betas=(0.5, 0.999), clip_norm=10.0, iters=20),
        "tiny": TacoConfig(dtype="float64", n_rings=4, dx=DOMAIN / 16, crop=True, n_particles=40, dt=1e-3,
                           substeps=2, E=1000.0, yield_stress=40.0, n_steps=4, steps_per_segment=2, loss_start=3,
                           loss_stride=1, checkpoint="none", max_step=0.1, search_radius=0.15, fold_fraction=0.3,
                           cloth_tol=1e-9, cloth_newton=8, adjoint_rtol=1e-12, lr=1e-2, iters=3),
    }

    # -- scene ----------------------------------------------------------------------------

    @property
    def control_points(self) -> tuple:
        """(+x rim, −x rim) vertex indices of the tortilla."""
        rim = assets.hex_disc_rim_points(self.config.n_rings)
        return rim["+x"], rim["-x"]

    def build(self):
        c, dt = self.config, self.dtype
        y0 = CENTER[1] + FILLING_GAP
        x, _ = assets.sample_cylinder_random((CENTER[0], 0.0, CENTER[2]), FILLING_RADIUS, y0, y0 + FILLING_HEIGHT,
                                             c.n_particles, seed=self.seed)
        vol = np.pi * FILLING_RADIUS**2 * FILLING_HEIGHT
        rho = FILLING_MASS / vol
        bound = 3
        if c.crop:
            lo = (CENTER[0] - RADIUS - 0.1, CENTER[1] - 0.6, CENTER[2] - RADIUS - 0.1)
            hi = (CENTER[0] + RADIUS + 0.1, CENTER[1] + 1.6, CENTER[2] + RADIUS + 0.1)
            domain_lo, n_grid = assets.grid_around(lo, hi, c.dx, bound)
        else:
            n = int(round(DOMAIN / c.dx))
            domain_lo, n_grid = (0.0, 0.0, 0.0), (n, n, n)
        model = mpm.make_model(
            dim=3, n_grid=n_grid, dx=c.dx, domain_lo=domain_lo, dt=c.dt,
            materials=[dict(kind="plastic", E=c.E * rho, nu=c.nu, rho=rho, yield_stress=c.yield_stress * rho)],
            particle_x=x, particle_vol=vol / c.n_particles, gravity=(0.0, c.gravity, 0.0), walls="slip",
            bound=bound, dtype=dt, particle_shards=1)
        tortilla = assets.tortilla_mesh(c.n_rings, RADIUS, CENTER)
        solver = cloth.SolverConfig(n_newton=c.cloth_newton, n_cg=c.cloth_cg, tol=c.cloth_tol,
                                    adjoint_rtol=c.adjoint_rtol, n_cg_adjoint=max(100, 2 * c.cloth_cg))
        cm = cloth.make_model(tortilla, k_stretch=c.k_stretch, k_bend=c.k_bend, density=c.cloth_density,
                              gravity=(0.0, 0.0, 0.0), dt=c.dt * c.substeps, attach=self.control_points,
                              fixed=assets.hex_disc_centre_line(c.n_rings), solver=solver, dtype=dt)
        cc = scene.ClothContact(friction=c.friction, d_hat=c.d_hat, softness=c.softness, sticky=True, traced=True,
                                search_radius=c.search_radius)
        cfg = contact.ContactConfig.create("forecast", band_capacity=0)
        return scene.build(model, mpm.init_state(model, x), cloths=[cm], cloth_contact=[cc], contact_model=cfg,
                           substeps=c.substeps)

    def start_positions(self) -> np.ndarray:
        """(2, 3) initial positions of the two control points."""
        return np.asarray(self.scene.cloths[0].rest_x)[list(self.control_points)]

    # -- actions ----------------------------------------------------------------------------

    def init_params(self):
        return self.cast(np.zeros((self.n_segments, 2, 2)))

    def offsets(self, params):
        """(T, 2, 2) cumulative offsets (Δx, Δy) of the two control points after each step."""
        return jnp.cumsum(hold(params, self.config.steps_per_segment), axis=0)

    def actions(self, sc, params):
        off = self.offsets(params)
        a0 = sc.cloths[0].rest_x[jnp.asarray(self.control_points)]
        pos = a0[None] + jnp.concatenate([off, jnp.zeros_like(off[..., :1])], -1)
        return scene.SceneAction(cloths=(pos,))

    def project(self, params):
        """The reference's projection (module docstring) of (S, 2, 2) segment increments."""
        return project_increments(params, self.config.steps_per_segment, self.config.max_step, RADIUS)

    # -- loss -------------------------------------------------------------------------------

    def frame_loss(self, obs, target):
        return losses.chamfer(obs["x"], target["x"])

    def target_actions(self, sc):
        c, n = self.config, self.n_steps
        frac = np.arange(1, n + 1)[:, None] / n * c.fold_fraction
        a0 = self.start_positions()
        pos = np.repeat(a0[None], n, axis=0)
        pos[:, 0, 0] -= FOLD_INWARD * frac[:, 0]
        pos[:, 1, 0] += FOLD_INWARD * frac[:, 0]
        pos[:, :, 1] += FOLD_RISE * frac
        return scene.SceneAction(cloths=(self.cast(pos),))

    def render_bounds(self):
        return np.array([0.8, 1.4, 0.8]), np.array([4.2, 3.6, 4.2])


def project_increments(delta, steps_per_segment: int, max_step: float, radius: float):
    """The taco's projection of per-segment increments (S, 2, 2) (see the module docstring).

    Point 0 is the +x control point, point 1 the −x one; the last axis is (Δx, Δy).
    """
    n = int(steps_per_segment)
    delta = jnp.clip(delta, -max_step, max_step)
    off = jnp.cumsum(delta * n, axis=0)  # offsets at the segment ends
    dy = jnp.clip(off[..., 1], -radius, radius)
    reach = jnp.sqrt(jnp.maximum(radius**2 - dy**2, 0.0)) - radius
    dx = jnp.stack([jnp.minimum(off[:, 0, 0], reach[:, 0]), jnp.maximum(off[:, 1, 0], -reach[:, 1])], -1)
    off = jnp.stack([dx, dy], -1)
    prev = jnp.concatenate([jnp.zeros_like(off[:1]), off[:-1]], 0)
    return (off - prev) / n


__all__ = ["Taco", "TacoConfig", "project_increments"]
