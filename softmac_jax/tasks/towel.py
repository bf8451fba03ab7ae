"""Push towel: an elastic soft gripper pushes a hanging towel into a rotated pose (MPM → cloth).

SoftMAC's "push towel" (paper Fig. 7f; the reference's ``soft_cloth/demo_hit``).
The towel is not actuated: it moves only through the contact forces the soft
gripper exerts on it.

Scene (world y-up, metres; the reference's dimensions):

* **Towel**: a 0.5 m × 0.5 m sheet of 12 × 12 vertices (242 faces, 432 DoFs,
  the reference's ``towel.obj`` topology; :func:`~softmac_jax.tasks.assets.towel_mesh`)
  hanging in the x–y plane at z = 0.42, x ∈ [0.25, 0.75], y ∈ [0.22, 0.72]; its
  two top corners (vertices 0 and 11) are fixed.  Implicit cloth with the
  reference's k_stretch 1000, k_bend 0.03, area density 0.2, gravity −9.8
  along y, a cloth step of 2e-3 s.
* **Soft gripper**: elastic, no gravity; two prongs (cylinders r 0.02 m,
  length 0.04 m, axis along z) at (0.46, 0.35, 0.47) and (0.54, 0.35, 0.47)
  and a bar 0.12 × 0.04 × 0.04 m at (0.5, 0.35, 0.51) behind them (the
  reference's), uniform random particles (seeded), 2000 + 2000 + 1000 at paper
  scale.  Total mass the reference's code mass, 0.305 kg (5000 × (dx/2)²,
  dx = 1/64), and its wave speed (E = 500 Pa × 0.3 at ρ = 1): ρ = 0.305 kg /
  volume, E = 150 Pa × ρ / (1 kg/m³), ν = 0.2.
* Cloth–MPM contact (``scene.ClothContact``): friction 10, d̂ = 5e-3 m, β = 666
  (the reference's), not sticky, traced; forecast contact model; slip walls.

Actions: one acceleration a [m/s²] commanded to every prong particle (force
m_p a on each; the reference's per-particle impulse 6e-4 a dt on its
particle mass 6.1e-5 kg is an acceleration of 9.84 a), piecewise constant
over segments (paper: one segment per coupled step, 100 × 3 = 300 variables,
the reference's).  ``params = {"xy": (S, 2), "z": (S,)}``.  Initial actions: a
constant push toward the towel, a_z = −40 m/s² (paper) and −60 m/s² (small)
(the reference starts from a checkpoint of an earlier run it does not ship,
its fallback is a_z = −8 × 9.84 = −79 m/s²).

Loss: Σ_v |x_v − x*_v|² over the towel's vertices at the final frame only
(the reference's).  Adam, betas (0.9, 0.999), lr 0.8 m/s² for (a_x, a_y) and
8 m/s² for a_z (the reference's 0.08 and 0.8 in its units); constant (the
reference's) except at the small scale, see below.

Target (made here, cached): the towel at the end of a forward run of the
hand-made "push and brake" sequence: a_z = −``target_accel`` for the first
half of the episode and +``target_accel`` for the second, a_x = a_y = 0: the
gripper swings the towel's lower part toward −z, rotating it about its top
edge (:meth:`Towel.towel_angle` measures the rotation; the reference's
analytic target is a 36° rotation about the top edge).

Deviations from the reference code, and why:

* The cloth is this package's implicit cloth (DiffClothAI is not public);
  gravity −9.8 (the reference leaves DiffClothAI's default, not public).  The
  towel starts flat (the reference's ``towel.obj`` is pre-draped, with folds
  of 5 cm depth; the flat sheet is its ``towel_flat.obj``).
* The target is a forward run of a documented hand-made action sequence
  (the reference's ``towel_target_45.npy`` is not shipped; its ``set_target``
  rotates the towel analytically by 36°, a pose the towel need not reach at
  rest at the final frame).
* No clamp of the cloth gradient norm (the reference clamps it): the coupled
  gradient is exact.  The reference's element-wise clip of the gradient to
  ±1 before Adam is kept at the small scale only (``clip_value``, below); the
  paper scale runs without it.
* Correct barycentric weights in the cloth contact (softmac_facts §4.3).
* Precision: float64 (the reference's cloth runs in float64).

The small scale crops the grid around the gripper's sweep (dx = 1/64, the
reference's spacing), samples 400 particles, an MPM substep of 5e-4 s with 4
substeps per cloth step (2 ms, the reference's) and a 0.1 s episode (50 steps,
10 segments of 5), target acceleration 100 m/s².  Its initial push,
a_z = −60 m/s², swings the towel part of the way to the target's rotation
(−40 m/s², the paper scale's, much less; the reference's fallback −79 m/s²
about as far as the target already, leaving the optimisation little to do
for the rotation).  Its learning rates are half the reference's, 0.4 m/s²
(a_x, a_y) and 4 m/s² (a_z), and decay along a cosine to 0.1 of that over
the 20 updates: the final-frame loss's gradient changes by orders of
magnitude from one iterate to the next (see the clip below), and with
full-size constant steps the loss rises again after its lowest value and
its course differs from run to run in round-off (docs/tasks_cloth.md).
Every gradient component is clipped to ±1 before Adam (``clip_value``, the
reference's clip): the gradient with respect to the first three segments'
a_z (the push before and at the prongs' impact on the towel) changes sign
and size by orders of magnitude under parameter changes far below a
learning-rate step, while the loss itself varies smoothly at the scale of
a step; unclipped, one such component dominates Adam's moments for many
updates and carries the other segments with it.  The clip bounds what one
gradient can add to the moments; it does not make that gradient's sign
reliable (docs/tasks_cloth.md).

The tiny scale uses a 4 × 4 towel, a few dozen particles, the prongs starting 3 mm from the towel with an
initial speed toward it.
"""

from __future__ import annotations

import dataclasses
from typing import Optional

import jax.numpy as jnp
import numpy as np
import optax

from softmac_jax import cloth, contact, mpm, scene
from softmac_jax.tasks import assets
from softmac_jax.tasks.base import Task, TaskConfig, hold

TOWEL_SIZE = 0.5
TOWEL_TOP_LEFT = (0.25, 0.72, 0.42)
PRONG_RADIUS = 0.02
PRONG_HALF_LENGTH = 0.02
PRONGS = ((0.46, 0.35, 0.47), (0.54, 0.35, 0.47))
BAR_CENTRE = (0.5, 0.35, 0.51)
BAR_SIZE = (0.12, 0.04, 0.04)
GRIPPER_MASS = 5000 * (1 / 128) ** 2  # the reference's code mass: 5000 × (dx/2)², dx = 1/64
GRIPPER_E = 150.0  # the reference's effective E [Pa] at ρ = 1 kg/m³ (500 × 0.3)


@dataclasses.dataclass(frozen=True)
class TowelConfig(TaskConfig):
    """Per-scale numbers of :class:`Towel` (see the module docstring).

    Attributes:
      n_towel:       vertices per towel side (12: the reference's 242 faces).
      towel_z:       the towel's plane [m] (the prong tips are at z = 0.45).
      dx:            MPM grid spacing [m]; crop: crop the grid around the gripper's sweep.
      particle_fraction: fraction of the reference's 2000 + 2000 + 1000 particles.
      dt:            MPM substep [s]; substeps: K per cloth step.
      init_accel:    initial (a_x, a_y, a_z) [m/s²] of the prongs.
      init_speed:    initial velocity of the gripper toward −z [m/s].
      target_accel:  |a_z| of the hand-made push-and-brake target sequence [m/s²].
      lr_z:          Adam learning rate of a_z (``lr``: of a_x, a_y).
      lr_decay:      None: constant learning rates (the reference's); a number α: both decay
                     along a cosine from their value to α × it over ``iters`` updates (the
                     config's; held at α × after).
      clip_value:    None: no element-wise clipping; a number c: every gradient component is
                     clipped to [−c, c] before Adam (the reference's, c = 1; ``clip_norm``, the
                     global-norm clip, comes first when both are set).
      k_stretch, k_bend, cloth_density, cloth_gravity: the towel's.
      friction, d_hat, softness, search_radius: the cloth contact's.
      cloth_tol, cloth_newton, cloth_cg, adjoint_rtol: implicit cloth solver.
    """

    n_towel: int = 12
    towel_z: float = 0.42
    dx: float = 1 / 64
    crop: bool = False
    particle_fraction: float = 1.0
    dt: float = 2e-4
    substeps: int = 10
    init_accel: tuple = (0.0, 0.0, -40.0)
    init_speed: float = 0.0
    target_accel: float = 100.0
    lr_z: float = 8.0
    lr_decay: Optional[float] = None
    clip_value: Optional[float] = None
    k_stretch: float = 1000.0
    k_bend: float = 0.03
    cloth_density: float = 0.2
    cloth_gravity: float = -9.8
    friction: float = 10.0
    d_hat: float = 5e-3
    softness: float = 666.0
    search_radius: float = 0.03
    cloth_tol: float = 1e-6
    cloth_newton: int = 6
    cloth_cg: int = 60
    adjoint_rtol: float = 1e-10


class Towel(Task):
    """An elastic soft gripper pushes a hanging towel into a rotated pose."""

    name = "towel"
    summary = "elastic soft gripper driven by particle forces pushes a hanging towel into a rotated pose (MPM -> cloth)"
    configs = {
        "paper": TowelConfig(dtype="float64", n_steps=100, steps_per_segment=1, loss_start=100, loss_stride=1,
                             checkpoint=10, lr=0.8, lr_z=8.0, iters=40),
        "small": TowelConfig(dtype="float64", crop=True, particle_fraction=0.08, dt=5e-4, substeps=4, n_steps=50,
                             steps_per_segment=5, loss_start=50, loss_stride=1, checkpoint="none",
                             init_accel=(0.0, 0.0, -60.0), lr=0.4, lr_z=4.0, lr_decay=0.1, clip_value=1.0, iters=20),
        "tiny": TowelConfig(dtype="float64", n_towel=4, towel_z=0.447, dx=1 / 32, crop=True,
                            particle_fraction=0.008, dt=1e-3, substeps=2, n_steps=4, steps_per_segment=2,
                            loss_start=4, loss_stride=1, checkpoint="none", init_accel=(0.0, 0.0, -100.0),
                            init_speed=0.5, target_accel=300.0, search_radius=0.04, cloth_tol=1e-9,
                            cloth_newton=8, adjoint_rtol=1e-12, lr=0.8, lr_z=8.0, iters=3),
    }

    # -- scene ----------------------------------------------------------------------------

    def build(self):
        c, dt = self.config, self.dtype
        counts = [max(4, int(round(n * c.particle_fraction))) for n in (2000, 2000, 1000)]
        parts = [assets.sample_cylinder_axis_random(p, PRONG_RADIUS, PRONG_HALF_LENGTH, 2, n, seed=self.seed * 7 + k)[0]
                 for k, (p, n) in enumerate(zip(PRONGS, counts[:2]))]
        lo = np.subtract(BAR_CENTRE, np.divide(BAR_SIZE, 2))
        parts.append(assets.sample_box_random(lo, lo + np.asarray(BAR_SIZE), counts[2], seed=self.seed * 7 + 2)[0])
        x = np.concatenate(parts)
        group = np.full(len(x), -1, np.int32)
        group[:counts[0] + counts[1]] = 0
        vol = 2 * np.pi * PRONG_RADIUS**2 * 2 * PRONG_HALF_LENGTH + float(np.prod(BAR_SIZE))
        rho = GRIPPER_MASS / vol
        bound = 3
        if c.crop:
            domain_lo, n_grid = assets.grid_around((0.40, 0.29, 0.12), (0.60, 0.41, 0.56), c.dx, bound)
        else:
            n = int(round(1 / c.dx))
            domain_lo, n_grid = (0.0, 0.0, 0.0), (n, n, n)
        v0 = np.zeros_like(x)
        v0[:, 2] = -c.init_speed
        model = mpm.make_model(
            dim=3, n_grid=n_grid, dx=c.dx, domain_lo=domain_lo, dt=c.dt,
            materials=[dict(kind="elastic", E=GRIPPER_E * rho, nu=0.2, rho=rho)],
            particle_x=x, particle_v=v0, particle_vol=vol / len(x), particle_group=group, n_groups=1,
            gravity=(0.0, 0.0, 0.0), walls="slip", bound=bound, dtype=dt, particle_shards=1)
        towel = assets.towel_mesh(c.n_towel, TOWEL_SIZE, (TOWEL_TOP_LEFT[0], TOWEL_TOP_LEFT[1], c.towel_z))
        solver = cloth.SolverConfig(n_newton=c.cloth_newton, n_cg=c.cloth_cg, tol=c.cloth_tol,
                                    adjoint_rtol=c.adjoint_rtol, n_cg_adjoint=max(100, 2 * c.cloth_cg))
        cm = cloth.make_model(towel, k_stretch=c.k_stretch, k_bend=c.k_bend, density=c.cloth_density,
                              gravity=(0.0, c.cloth_gravity, 0.0), dt=c.dt * c.substeps,
                              fixed=(0, c.n_towel - 1), solver=solver, dtype=dt)
        cc = scene.ClothContact(friction=c.friction, d_hat=c.d_hat, softness=c.softness, sticky=False, traced=True,
                                search_radius=c.search_radius)
        cfg = contact.ContactConfig.create("forecast", band_capacity=0)
        return scene.build(model, mpm.init_state(model, x, v0), cloths=[cm], cloth_contact=[cc],
                           contact_model=cfg, substeps=c.substeps)

    # -- actions ----------------------------------------------------------------------------

    def init_params(self):
        a = np.asarray(self.config.init_accel, float)
        s = self.n_segments
        return {"xy": self.cast(np.tile(a[:2], (s, 1))), "z": self.cast(np.full(s, a[2]))}

    def _accel_actions(self, sc, accel):
        m_p = mpm.particle_mass(sc.mpm)[0]
        return scene.SceneAction(mpm=(m_p * accel)[:, None, :])

    def actions(self, sc, params):
        n = self.config.steps_per_segment
        accel = jnp.concatenate([hold(params["xy"], n), hold(params["z"], n)[:, None]], -1)
        return self._accel_actions(sc, accel)

    def optimizer(self):
        c = self.config
        if c.lr_decay is None:
            sched = lambda lr: lr  # noqa: E731
        else:
            sched = lambda lr: optax.cosine_decay_schedule(lr, int(c.iters), alpha=c.lr_decay)  # noqa: E731
        adam = lambda lr: optax.adam(sched(lr), b1=c.betas[0], b2=c.betas[1])  # noqa: E731
        opt = optax.multi_transform({"xy": adam(c.lr), "z": adam(c.lr_z)}, {"xy": "xy", "z": "z"})
        if c.clip_value is not None:
            opt = optax.chain(optax.clip(c.clip_value), opt)
        return opt if c.clip_norm is None else optax.chain(optax.clip_by_global_norm(c.clip_norm), opt)

    # -- loss -------------------------------------------------------------------------------

    def observe(self, sc, state):
        return {"cloth_x": state.cloths[0].x}

    def frame_loss(self, obs, target):
        return jnp.sum((obs["cloth_x"] - target["cloth_x"]) ** 2)

    def target_actions(self, sc):
        n, a = self.n_steps, self.config.target_accel
        accel = np.zeros((n, 3))
        accel[: n // 2, 2] = -a
        accel[n // 2:, 2] = a
        return self._accel_actions(sc, self.cast(accel))

    def target_from_state(self, sc, state):
        return {"cloth_x": state.cloths[0].x}

    def towel_angle(self, cloth_x) -> float:
        """Rotation [deg] of the towel about its top edge (x axis): + when its bottom moved toward −z."""
        x = np.asarray(cloth_x, float)
        n = self.config.n_towel
        d = x[-n:].mean(0) - x[:n].mean(0)
        return float(np.degrees(np.arctan2(-d[2], -d[1])))


__all__ = ["Towel", "TowelConfig"]
