"""Squeeze plasticine: a two-finger prismatic gripper squeezes an elasto-plastic block (rigid → MPM).

SoftMAC's "squeeze plasticine" (paper Fig. 7c; the reference's ``demo_grip``).

Scene (world y-up, metres; the reference's dimensions):

* **Gripper**: two vertical cylinder fingers (r 0.05 m, height 0.2 m, centres
  at y = 0.2) at x = 0.35 and 0.65, z = 0.5, each on a prismatic joint along x
  (mass 1 kg, unit inertia, no limit), driven by one motor force [N] each.  The
  reference's palm (a box welded to the world above the fingers) has no MPM
  contact there; it is left out of the articulated model (it would only be a
  collider) and drawn in pictures.  Finger friction 0.001 (the reference's
  config value).
* **Plasticine**: a block x, z ∈ [0.42, 0.58], height 0.156 m, standing on a
  sticky floor (the reference's ``ground_friction`` ≥ 10), von Mises plastic
  (E = 3000 Pa, ν = 0.2, τ_y = 30 Pa), uniform random particles (seeded).
* Forecast contact, MPM substep 2e-4 s (paper; 5e-4 s small) and a rigid step
  of 1e-3 s (the reference's env step), so K = 5 (paper) or 2 (small)
  substeps per coupled step.

Actions: the two joint forces, piecewise constant over segments (paper: 40
segments × 10 steps = 80 variables, the reference's); ``params`` is the (S, 2)
array of segment forces [N] (finger 1 closes with +f, finger 2 with −f).
Initial actions: a constant closing force (±0.3 N paper, the reference's
"choice 2"; ±0.5 N small).

Loss: the Chamfer distance (:func:`~softmac_jax.tasks.losses.chamfer`, means)
between the plasticine and the target, summed over the frames of the last
quarter of the episode (paper: coupled steps 300, 304, …, 400 = MPM frames
1500, 1520, …, 2000, the reference's).  Adam, betas (0.5, 0.999), lr 0.1
(the reference's).

Target (made here, cached): the plasticine at the end of a forward run with the
hand-made closing sequence "push, then brake": finger forces ±f_t for the first
half of the episode and ∓f_t for the second (f_t = 0.9 N paper, 2.5 N small),
so the fingers come to rest squeezing the block by about 1.5 cm per side.

Deviations from the reference code, and why:

* Plastic model: von Mises return mapping with τ_y = 30 Pa (the reference's
  config value; its grip code clamps the singular values to [1 − 2e-3,
  1 + 3e-3] instead and leaves τ_y unused).
* Density 10 kg/m³ instead of the reference's code density 1: with ρ = 1 its
  E = 3000 Pa gives a wave speed of 58 m/s and CFL 0.74 at its dt; ρ = 10
  gives CFL 0.23 (paper dt) and 0.29 (small) and the block still holds its
  weight elastically (ρ g h ≈ 15 Pa < τ_y).
* Chamfer as means over the clouds (the reference sums).
* Friction is the configured 0.001 (the reference's HEAD silently uses 0).
* The target is made here (the reference ships an opaque array).
* Precision: float64 (the reference asserts float64 too).  In float32 the
  gradient of this scene is NaN for every segment before the fingers touch
  the block (measured at small scale; the same scene with an elastic block, or
  the plastic block yielding without contact, has finite float32 gradients).

The small scale crops the grid around the block and fingers (dx = 1/32) with
1,000 particles, a 1 cm gap and a 0.2 s episode.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from softmac_jax import articulated_build as ab
from softmac_jax import articulated, contact, mpm, scene, sdf
from softmac_jax.tasks import assets, losses
from softmac_jax.tasks.base import Task, TaskConfig, hold

FINGER_RADIUS = 0.05
FINGER_HALF_HEIGHT = 0.1
FINGER_Y = 0.2
BLOCK_HALF = 0.08  # x and z half-width of the block [m]
BLOCK_HEIGHT = 0.156


@dataclasses.dataclass(frozen=True)
class SqueezeConfig(TaskConfig):
    """Per-scale numbers of :class:`Squeeze` (see the module docstring).

    Attributes:
      dx:            MPM grid spacing [m].
      crop:          crop the grid around the block and fingers (else the unit cube).
      n_particles:   plasticine particles.
      dt:            MPM substep [s].
      substeps:      K, MPM substeps per rigid step.
      gap:           initial gap between each finger's surface and the block [m].
      rho:           plasticine density [kg/m³].
      init_force:    initial closing force of the optimisation [N].
      target_force:  closing force of the hand-made target sequence [N].
      init_speed:    initial closing speed of the fingers [m/s] (tiny scale: in
                     contact within its few steps).
    """

    dx: float = 1 / 64
    crop: bool = False
    n_particles: int = 10000
    dt: float = 2e-4
    substeps: int = 5
    gap: float = 0.02
    rho: float = 10.0
    E: float = 3000.0
    nu: float = 0.2
    yield_stress: float = 30.0
    finger_mass: float = 1.0
    friction: float = 0.001
    init_force: float = 0.3
    target_force: float = 0.9
    init_speed: float = 0.0
    band_capacity: float = 0.25


class Squeeze(Task):
    """Two-finger prismatic gripper squeezes a plasticine block into a target shape."""

    name = "squeeze"
    summary = "two-finger gripper squeezes a plasticine block into a target shape (rigid -> MPM)"
    configs = {
        "paper": SqueezeConfig(dtype="float64", n_steps=400, steps_per_segment=10, loss_start=300, loss_stride=4,
                               checkpoint=10, lr=0.1, betas=(0.5, 0.999), iters=15),
        "small": SqueezeConfig(band_capacity=0.0, dtype="float64", dx=1 / 32, crop=True, n_particles=1000, dt=5e-4,
                               substeps=2, gap=0.01, n_steps=200, steps_per_segment=10, loss_start=150,
                               loss_stride=5, checkpoint="none", lr=0.2, betas=(0.5, 0.999), init_force=0.5,
                               target_force=2.5, iters=20),
        "tiny": SqueezeConfig(band_capacity=0.0, dtype="float64", dx=1 / 16, crop=True, n_particles=64, dt=1e-3,
                              substeps=2, gap=0.002, n_steps=8, steps_per_segment=2, loss_start=4, loss_stride=2,
                              checkpoint="none", lr=0.1, betas=(0.5, 0.999), init_force=1.0, target_force=3.0,
                              init_speed=0.5, iters=3),
    }

    def build(self):
        c, dt = self.config, self.dtype
        floor = 3 / 64  # the reference's floor height: 3 cells of dx = 1/64
        block_lo = np.array([0.5 - BLOCK_HALF, floor, 0.5 - BLOCK_HALF])
        block_hi = np.array([0.5 + BLOCK_HALF, floor + BLOCK_HEIGHT, 0.5 + BLOCK_HALF])
        x, vol = assets.sample_box_random(block_lo, block_hi, c.n_particles, seed=self.seed)
        bound = 3
        if c.crop:
            lo = np.array([0.5 - BLOCK_HALF - c.gap - 2 * FINGER_RADIUS, floor, 0.5 - FINGER_RADIUS - 0.03])
            hi = np.array([0.5 + BLOCK_HALF + c.gap + 2 * FINGER_RADIUS, FINGER_Y + FINGER_HALF_HEIGHT,
                           0.5 + FINGER_RADIUS + 0.03])
            hi = np.maximum(hi, block_hi + c.dx)
            lo = np.minimum(lo, block_lo - c.dx)
            domain_lo, n_grid = assets.grid_around(lo, hi, c.dx, bound)
            domain_lo = (domain_lo[0], floor - bound * c.dx, domain_lo[2])  # floor band below the block
            n_grid = (n_grid[0], int(np.ceil((hi[1] - domain_lo[1]) / c.dx)) + bound + 1, n_grid[2])
        else:
            n = int(round(1 / c.dx))
            domain_lo, n_grid = (0.0, floor - bound * c.dx, 0.0), (n, n, n)
        model = mpm.make_model(
            dim=3, n_grid=n_grid, dx=c.dx, domain_lo=domain_lo, dt=c.dt,
            materials=[dict(kind="plastic", E=c.E, nu=c.nu, rho=c.rho, yield_stress=c.yield_stress)],
            particle_x=x, particle_vol=vol, walls=["slip", "slip", "sticky", "slip", "slip", "slip"],
            bound=bound, dtype=dt)
        half = BLOCK_HALF + c.gap + FINGER_RADIUS
        fingers = [ab.BodySpec(name=f"finger{i + 1}", pos=(0.5 + s * half, FINGER_Y, 0.5), mass=c.finger_mass,
                               inertia=(1.0, 1.0, 1.0), joints=[ab.JointSpec("slide", axis=(1, 0, 0),
                                                                            name=f"finger{i + 1}_slide")],
                               geoms=[ab.GeomSpec("sdf", shape=sdf.cylinder(FINGER_RADIUS, FINGER_HALF_HEIGHT),
                                                  friction=c.friction, name=f"finger{i + 1}")])
                   for i, s in enumerate((-1.0, 1.0))]
        gripper = ab.build_model(fingers, [ab.motor(0), ab.motor(1)], gravity=(0.0, -9.8, 0.0),
                                 dt=c.dt * c.substeps, dtype=dt)
        qd = np.array([c.init_speed, -c.init_speed])
        return scene.build(model, mpm.init_state(model, x), bodies=[gripper],
                           body_states=[articulated.init_state(gripper, qd=qd)],
                           contact_model=contact.ContactConfig.create("forecast", band_capacity=c.band_capacity),
                           substeps=c.substeps)

    def init_params(self):
        f = self.config.init_force
        return self.cast(np.tile([f, -f], (self.n_segments, 1)))

    def actions(self, sc, params):
        return scene.SceneAction(bodies=(hold(params, self.config.steps_per_segment),))

    def frame_loss(self, obs, target):
        return losses.chamfer(obs["x"], target["x"])

    def target_actions(self, sc):
        f, n = self.config.target_force, self.n_steps
        u = np.zeros((n, 2))
        u[: n // 2] = [f, -f]
        u[n // 2:] = [-f, f]
        return scene.SceneAction(bodies=(self.cast(u),))

    def decorations(self):
        """The palm (no MPM contact): drawn only, as (vertices, faces, rgb)."""
        import trimesh

        m = trimesh.creation.box(extents=(0.6, 0.3, 0.15))
        m.apply_translation((0.5, 0.45, 0.5))
        return [(np.asarray(m.vertices), np.asarray(m.faces), (0.55, 0.57, 0.62))]


__all__ = ["Squeeze", "SqueezeConfig"]
