"""Pull door: an elastic soft gripper driven by one group force pulls a hinged door to 45° (MPM → rigid).

SoftMAC's "pull door" (paper Fig. 7e; the reference's ``demo_door``).  The
system is underactuated: only the soft gripper is controlled, and the door
moves only through the contact forces the gripper exerts on its handle.

Scene (world y-up, metres; the reference's dimensions):

* **Door**: a hinge about y at (0.25, 0, 0.30); mass 0.01125 kg (the
  reference's), its COM at the slab's centre with the slab's inertia about it,
  so that the inertia about the hinge is m (0.5² + 0.025²) / 3 = 9.4e-4 kg·m².
  Collision geoms (boxes, door frame = world at angle 0): slab
  [0, 0.5] × [0, 0.3] × [0, 0.025], two standoffs 0.03 × 0.025 × 0.04 and a
  handle bar 0.03 × 0.2 × 0.025 at x 0.42–0.45, z 0.065–0.09 (world: the bar
  at x 0.67–0.70, z 0.365–0.39).  Friction 0.001.
* **Soft gripper**: elastic, a hook around the handle bar made of three boxes
  (the reference's): A (0.04 × 0.05 × 0.03) between slab and bar, B
  (0.03 × 0.05 × 0.07) and C (0.03 × 0.05 × 0.14) on either side of the bar;
  uniform random particles (seeded), 1200 + 2100 + 2100 at paper scale, all of
  the same mass (as in the reference, where every particle has the same code
  mass).  Total mass 0.33 kg, the reference's code mass (5400 × 6.1e-5 kg);
  wave speed the reference's (E = 50 Pa × 0.3 at ρ = 1 kg/m³): ρ = 0.33 kg /
  volume, E = 15 Pa × ρ / (1 kg/m³), ν = 0.2.
* No gravity (the reference's); forecast contact; slip walls.

Actions: one group force on every gripper particle, ``m_p a`` with ``a`` the
commanded acceleration [m/s²] of the gripper, piecewise constant over segments
(paper: 150 segments × 20 steps).  Only x and z are controlled (the reference
zeroes the y gradient): ``params`` is the (S, 2) array of (a_x, a_z) per
segment, 300 variables at paper scale.  Initial actions: a = (0, 0, 0.98)
m/s², the reference's a = (0, 0, 0.1) (its per-particle impulse 6e-4 a dt on
its particle mass 6.1e-5 kg is an acceleration of 9.84 a).

Loss: ``Σ_f (cos(θ_f / 2) − cos(π / 8))²`` over the frames of the last third
(paper: steps 2000, 2020, …, 3000), θ the hinge angle: the reference's
``(q_w − cos(π/8))²``, a target angle of 45° either way.  Adam, betas
(0.5, 0.999), lr 1 m/s² (the reference's 0.1 in its units); **no gradient
scaling** (the reference scales the MPM → rigid gradient by 1/40; here the
coupled gradient is exact, and Adam's per-coordinate normalisation makes its
overall size irrelevant).

Target: the 45° angle itself (no forward run needed).

Deviations from the reference code, and why:

* The door's inertia: the reference puts the COM on the hinge with the
  slab's inertia about its own centre (7.8e-6 kg·m² about y), 120× less than
  the slab's about the hinge; with it the explicit MPM → rigid coupling blew
  up here within 0.15 s (the door's effective mass at the handle, I / r² =
  4e-5 kg, against a 0.33 kg gripper).  The slab's true inertia keeps it stable.
* SI densities as described above (the reference's particle volume quirk);
  elastic moduli given directly (its ×0.3 factor folded in).
* Only (a_x, a_z) are variables, instead of zeroing the y gradient.
* No gradient scaling (see above).

Precision: float32 at every scale.  Its gradient agrees with the float64 one
to round-off at small scale (docs/tasks.md), and the descent runs in float32.

The small scale crops the grid around the door's sweep (dx = 1/64, the
reference's spacing), uses 1/5 of the particles, an MPM step of 1.5e-3 s and a
0.6 s episode (40 segments × 10 steps), loss over its last third (steps 270,
280, …, 400).  Its initial acceleration, (0, 2.2) m/s² ≈ 0.98 m/s² × (0.9 / 0.6)²,
moves the gripper in 0.6 s as far as 0.98 m/s² does in 0.9 s.  Adam lr
0.5 m/s², 20 iterations: enough for the door to reach 45° and be held there
over the last part of the loss window (fewer iterations only make it open
earlier, passing through 45°; docs/tasks.md).
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np

from softmac_jax import articulated_build as ab
from softmac_jax import contact, mpm, scene
from softmac_jax.tasks import assets
from softmac_jax.tasks.base import Task, TaskConfig, hold

HINGE = (0.25, 0.0, 0.30)
DOOR_MASS = 0.01125
#: Slab extents (x, y, z) [m]; the door's COM is the slab's centre, its inertia the slab's.
SLAB = (0.5, 0.3, 0.025)
GRIPPER_MASS = 0.33  # the reference's code mass: 5400 × 6.1e-5 kg
GRIPPER_E = 15.0  # the reference's effective E [Pa] at ρ = 1 kg/m³ (50 × 0.3)
TARGET_ANGLE = np.pi / 4
#: (centre, size, paper particle count) of the gripper's boxes, world frame [m].
GRIPPER_BOXES = (((0.685, 0.15, 0.345), (0.04, 0.05, 0.03), 1200),
                 ((0.65, 0.15, 0.365), (0.03, 0.05, 0.07), 2100),
                 ((0.72, 0.15, 0.40), (0.03, 0.05, 0.14), 2100))
#: (half extents, centre) of the door's boxes in the door frame (hinge at the origin) [m].
DOOR_BOXES = (((0.25, 0.15, 0.0125), (0.25, 0.15, 0.0125)),
              ((0.015, 0.0125, 0.02), (0.435, 0.2375, 0.045)),
              ((0.015, 0.0125, 0.02), (0.435, 0.0625, 0.045)),
              ((0.015, 0.1, 0.0125), (0.435, 0.15, 0.0775)))


@dataclasses.dataclass(frozen=True)
class DoorConfig(TaskConfig):
    """Per-scale numbers of :class:`Door` (see the module docstring).

    Attributes:
      dx:            MPM grid spacing [m]; crop: crop the grid around the door's sweep.
      particle_fraction: fraction of the reference's particle counts per box.
      dt:            MPM step [s] (= the rigid step).
      init_accel:    initial (a_x, a_z) [m/s²].
      door_mass_scale: factor on the door's mass (1: the reference's).
    """

    dx: float = 1 / 64
    crop: bool = False
    particle_fraction: float = 1.0
    dt: float = 1e-3
    init_accel: tuple = (0.0, 0.984)
    friction: float = 0.001
    door_mass_scale: float = 1.0
    band_capacity: float = 0.25


class Door(Task):
    """An elastic soft gripper pulls a hinged door to 45°."""

    name = "door"
    summary = "elastic soft gripper driven by one group force pulls a hinged door to 45 deg (MPM -> rigid)"
    configs = {
        "paper": DoorConfig(n_steps=3000, steps_per_segment=20, loss_start=2000, loss_stride=20, checkpoint=50,
                            lr=1.0, betas=(0.5, 0.999), iters=10),
        "small": DoorConfig(band_capacity=0.0, crop=True, particle_fraction=0.2, dt=1.5e-3, n_steps=400,
                            steps_per_segment=10, loss_start=270, loss_stride=10, checkpoint=20,
                            init_accel=(0.0, 2.2), lr=0.5, betas=(0.5, 0.999), iters=20),
        "tiny": DoorConfig(band_capacity=0.0, dx=1 / 32, crop=True, particle_fraction=0.02, dt=2e-3, n_steps=8,
                           steps_per_segment=2, loss_start=4, loss_stride=2, checkpoint="none", init_accel=(0.0, 20.0),
                           lr=0.5, betas=(0.5, 0.999), iters=3),
    }

    def build(self):
        c, dt = self.config, self.dtype
        rng_seed = self.seed
        xs, n_tot, vol_tot = [], 0, 0.0
        for k, (centre, size, n) in enumerate(GRIPPER_BOXES):
            n = max(8, int(round(n * c.particle_fraction)))
            lo, hi = np.subtract(centre, np.divide(size, 2)), np.add(centre, np.divide(size, 2))
            x, _ = assets.sample_box_random(lo, hi, n, seed=rng_seed * 7 + k)
            xs.append(x)
            n_tot += n
            vol_tot += float(np.prod(size))
        x = np.concatenate(xs)
        rho = GRIPPER_MASS / vol_tot
        bound = 3
        if c.crop:
            domain_lo, n_grid = assets.grid_around((0.30, 0.10, 0.30), (0.78, 0.20, 0.85), c.dx, bound)
        else:
            n = int(round(1 / c.dx))
            domain_lo, n_grid = (0.0, 0.0, 0.0), (n, n, n)
        model = mpm.make_model(
            dim=3, n_grid=n_grid, dx=c.dx, domain_lo=domain_lo, dt=c.dt,
            materials=[dict(kind="elastic", E=GRIPPER_E * rho, nu=0.2, rho=rho)],
            particle_x=x, particle_vol=vol_tot / n_tot, particle_group=np.zeros(n_tot, np.int32), n_groups=1,
            gravity=(0.0, 0.0, 0.0), walls="slip", bound=bound, dtype=dt)
        geoms = [ab.GeomSpec("box", size=h, pos=p, friction=c.friction, name=name)
                 for (h, p), name in zip(DOOR_BOXES, ("slab", "standoff_top", "standoff_bottom", "bar"))]
        m_door = DOOR_MASS * c.door_mass_scale
        a, b, d = SLAB
        inertia = m_door / 12 * np.array([b * b + d * d, a * a + d * d, a * a + b * b])
        door = ab.build_model(
            [ab.BodySpec(name="door", pos=HINGE, mass=m_door, inertia=tuple(inertia), ipos=(a / 2, b / 2, d / 2),
                         joints=[ab.JointSpec("hinge", axis=(0, 1, 0), name="hinge")], geoms=geoms)],
            gravity=(0.0, 0.0, 0.0), dt=c.dt, dtype=dt)
        cfg = contact.ContactConfig.create("forecast", band_capacity=c.band_capacity)
        return scene.build(model, mpm.init_state(model, x), bodies=[door], contact_model=cfg, substeps=1)

    def init_params(self):
        return self.cast(np.tile(np.asarray(self.config.init_accel, float), (self.n_segments, 1)))

    def actions(self, sc, params):
        m_p = mpm.particle_mass(sc.mpm)[0]
        a = hold(params, self.config.steps_per_segment)
        force = m_p * jnp.stack([a[:, 0], jnp.zeros_like(a[:, 0]), a[:, 1]], -1)
        return scene.SceneAction(mpm=force[:, None, :])

    def observe(self, sc, state):
        return {"angle": state.bodies[0].q[0]}

    def frame_loss(self, obs, target):
        return (jnp.cos(0.5 * obs["angle"]) - jnp.cos(0.5 * target["angle"])) ** 2

    def make_target(self) -> dict:
        return {"angle": np.asarray(TARGET_ANGLE)}

    def target_key(self) -> str:
        return "analytic-45deg"


__all__ = ["Door", "DoorConfig"]
