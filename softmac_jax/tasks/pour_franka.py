"""Pour water with Franka: a Panda arm holding a free bottle by contact pours liquid into a tank (rigid → MPM).

SoftMAC's "pour water with Franka" (paper Fig. 7b: 7-DoF control of the arm,
SGD).  The reference code has no script for it (only the bottle's mesh
dimensions survive, softmac_facts §5.7); this scene is designed here.

Scene (world y-up, metres):

* **Panda**: the package model (``mjcf.load_model("panda")``, Menagerie's
  kinematics, inertias and position servos), base at the origin.  Its collision
  geoms here are the hand's capsule and the fingertip pads ``left_pad4`` /
  ``right_pad4`` (box half-sizes 8.75 × 7.6 × 8.25 mm); the other pads never
  touch the bottle in this grasp, and no arm link comes near the liquid or the
  tank, so no arm capsules are added.  The geoms are MPM colliders (forecast
  contact) and the sampled side of the hand–bottle contact.  The time step is
  the MPM step (``config.dt``).
* **Bottle**: a free body (its own articulated system, free joint), a lathe
  (:func:`bottle_profile`) from the reference's ``bottle.obj`` dimensions
  (cylinder r_out 0.0725 / r_in 0.0625, y −0.173…0.204, neck r 0.041 / 0.028)
  **scaled by 0.8** (:data:`BOTTLE_SCALE`): the Panda's pads open to 0.08 m and
  the unscaled neck is 0.082 m across.  The neck carries two rings (a support
  collar below and a lip ring above, r 0.0355 m) with a groove of r 0.0328 m
  between them that just fits the pads: the pads close on the groove and the
  rings rest on the pads' faces, so the bottle's weight along its axis and the
  gravity torque of the tilt are carried by normal contact (form closure), not
  by friction alone (see *Deviations*).  Mass 0.3 kg, COM at the body frame's
  origin, inertia of a thin cylinder shell (:data:`BOTTLE_INERTIA`), MPM
  friction 0.1.
* **Grasp**: the hand approaches horizontally (its z axis at −30° yaw from
  the world's +x), the bottle axis is the hand's x axis (world +y) and the
  fingers close along the hand's y axis.  The grasp configuration ``q0`` is
  solved by a small damped Gauss–Newton IK on ``articulated.kinematics``
  (:func:`solve_ik`); the fingers start touching the groove and their servo
  targets are ``squeeze`` metres closed past contact, held fixed for the whole
  episode (they are not optimised), so that the pads press on the neck.
* **Hold by contact** (``rigid_contact.BodyPair``): the pads and the hand
  capsule are sampled by points against the bottle's SDF (penalty stiffness,
  damping, regularised Coulomb friction in :class:`PourFrankaConfig`); the
  wrenches are explicit in the articulated step.  Nothing welds the bottle to
  the hand.
* **Tank**: a static open cylindrical tank (lathe, :func:`tank_profile`),
  inner radius 0.11 m, wall 0.16 m high on the domain's floor, its axis 0.03 m
  from the bottle's along the hand's y axis (under the mouth once the wrist
  has turned); MPM friction 0.5.
* **Liquid** in the bottle, at rest, weakly compressible (``mpm`` LIQUID, wave
  speed 2.47 m/s as in ``pour``), mass 0.08 kg.  Slip walls, gravity −9.81.

Actions: the servo targets of the 7 arm joints [rad], piecewise constant over
segments (``tasks.base.hold``), or with ``ramp`` (off at every scale) piecewise
linear through the segments' values at their mid-times
(:func:`ramp_weights`); the two finger targets are fixed (closed by
``squeeze`` past contact).  ``params`` (S, len(free_joints)): the targets of
the optimised joints (``free_joints``: all seven at the paper and tiny scales,
the wrist, joint 7, alone at the small scale); the other joints keep their
initial targets (:meth:`PourFranka.full_targets`).  Initial actions: the grasp
pose held, with the servo offsets that hold the arm and the bottle's weight
against gravity (:meth:`PourFranka.hold_targets`), or, with ``init_tilt`` ≠ 0
(small scale), the hand-made trajectory with the wrist turned by ``init_tilt``
instead of ``tilt``, sampled at the segments' mid-times.

Loss, summed over the frames of the last part of the episode:
``Chamfer(liquid, target) + w_hold |p_b − p_b0|²`` with ``p_b`` the bottle's
origin in the hand frame (``p_b0`` at the start): the second term keeps the
bottle in the hand (its weight ``w_hold`` per scale in :class:`PourFrankaConfig`).
Pose tracking (small and tiny scales; off at the paper scale): after each of
``track_frames``, :meth:`PourFranka.track_loss` adds ``w_track |c − c*_k|² +
w_axis |a − a*_k|²``, c the bottle's COM, a its axis (local +y in the world),
c*_k, a*_k the target run's after the same step k (stored in the target).
Optimiser: SGD (``optax.sgd``, the paper's choice for this task) after
global-norm gradient clipping (``optax.clip_by_global_norm``).

Target (made here, cached): the liquid at the end of a forward run of a
documented hand-made joint trajectory (:meth:`PourFranka.reference_q`): hold
the grasp, then move the joints (smooth step) to the IK pose ``lift`` higher
(and ``move`` further along the hand's y axis; 0 by default), then turn the
wrist (joint 7) by ``tilt`` (2.5 rad) so that the mouth goes down over the
tank, then hold; the servo targets are those joint angles plus the gravity
offsets.  The target keeps the liquid's final positions, the bottle's start in
the hand and, for the pose tracking, the bottle's COM and axis after every step.

Deviations (none of this is in the reference code, which lacks the task):

* The bottle is scaled by 0.8 so that its neck fits the Panda's 8 cm opening.
* The neck's groove and its two rings are added to the §5.7 profile: with a
  line contact of the cylindrical neck on the flat pads, friction alone holds
  the tilt's gravity torque only through a lever of one neck radius, and the
  regularised friction's stability bound (explicit step: μN/v_s < 2m/dt)
  lets the hold creep at a rate of order g·dt·L/(2 r²) rad/s (L the COM's
  distance from the grasp, r the neck radius); with the rings
  the load is carried by normal contact.
* The shoulder, neck height and ring sizes are chosen here (§5.7 gives only the
  radii and the height range), and so are the masses and the tank.
* Time step 1e-3 s at all scales, pad penalty k = 1e6 N/m: at 2e-3 s a
  stiffness that carries the tilt diverges (the explicit bound m (2/dt)²), and
  at 1e-3 s k = 2e6 N/m holds the bottle but makes the forward map chaotic
  (the bottle rocks and spins in the hand; nearby action sequences part
  exponentially, and so does the gradient); k = 5e5 N/m lets the bottle slip
  out after the tilt.
* The tank stands under the bottle's start (its rim below the bottle's
  bottom): moving the bottle along the fingers' closing axis loads the two
  finger servos (together 2 × 350 N/m) with its inertia.
* Small scale: the wrist alone is optimised, and the loss has the pose-tracking
  term (as ``pour``'s small scale, here on the bottle).  Why: at this scale the
  Chamfer loss is rough in the actions (structure at the 1e-4…1e-2 rad scale),
  and its gradient is largest on the hold and lift segments of the shoulder
  and elbow joints, where a step along it breaks the hold; the wrist's is the
  smallest.  The bottle's axis at the segment ends depends on the wrist's
  targets through the arm and the grasp, not through the liquid, and gives the
  descent the target run's turn.  Its weights make
  the tracking part of the gradient the larger.
* Small scale, the optimiser: SGD's rate drops from ``lr`` to a tenth of it
  after the first update (``lr_steps``; the paper's SGD has one rate).  The
  first clipped step (norm ≤ ``lr`` × ``clip_norm`` = 2 rad over the 12
  targets) gives the wrist most of the target's turn; steps of that size later
  overshoot, the loss oscillates and where the run ends depends on round-off
  and on the seed.
* Small scale: the Chamfer term's gradient is not used (``chamfer_grad``; its
  value counts in the loss): after one step its gradient can be orders of
  magnitude larger than the other terms' (presumably the liquid's chaotic part)
  and then sets the clipped step's direction.  The descent follows the
  tracking and hold terms; the Chamfer loss is what it is judged by.
* Precision: float64 (as ``pour``; the liquid's gradients).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np
import optax

from softmac_jax import articulated, contact, mjcf, mpm, rigid_contact, scene, sdf
from softmac_jax import articulated_build as ab
from softmac_jax.tasks import assets, losses
from softmac_jax.tasks.base import Task, TaskConfig, hold

#: Scale of the reference bottle (its neck must fit the Panda's 0.08 m opening).
BOTTLE_SCALE = 0.8
#: Neck groove radius, ring radius [m] (scaled bottle).
NECK_RADIUS = 0.041 * BOTTLE_SCALE
NECK_BORE = 0.028 * BOTTLE_SCALE
RING_RADIUS = 0.0355
#: Pad half-extent along the bottle axis (``left_pad4`` half-size x) and the groove's clearance [m].
PAD_HALF = 0.00875
GROOVE_CLEARANCE = 0.0001
#: Grasp point (groove centre) on the bottle axis, bottle frame [m].
GRASP_Y = 0.118
BOTTLE_MASS = 0.3
LIQUID_MASS = 0.08
LIQUID_WAVE_SPEED_E = 22.0  # E [Pa] per kg/m³ of density: wave speed 2.47 m/s (as pour)
#: Bottle inertia about its COM [kg m²]: thin cylinder shell r 0.054, length 0.30.
BOTTLE_INERTIA = (BOTTLE_MASS * (0.054**2 / 2 + 0.30**2 / 12), BOTTLE_MASS * 0.054**2,
                  BOTTLE_MASS * (0.054**2 / 2 + 0.30**2 / 12))
#: World position of the grasp point at the start [m] and the hand's approach yaw [rad].
GRASP_POINT = (0.55, 0.45, 0.0)
APPROACH_YAW = -np.pi / 6
#: Distance of the tank's axis from the grasp point along the hand's y axis [m].
TANK_OFFSET = 0.03
TANK_BASE_Y = 0.02
#: Inner radius and wall height of the tank [m].
TANK_RADIUS = 0.11
TANK_HEIGHT = 0.16
#: Depth of the groove centre along the hand's z axis (pads' contact line) [m].
GRASP_DEPTH = 0.105
#: IK seed of the grasp (found once by restarts; the IK refines it).
_IK_SEED = (0.11, -0.162, -0.302, -2.565, 2.264, 2.128, -1.853)
#: Finger pad geoms and the hand capsule kept from the package model.
PANDA_GEOMS = ("hand_capsule", "left_pad4", "right_pad4")
N_ARM = 7


def bottle_profile(scale: float = BOTTLE_SCALE) -> np.ndarray:
    """(m, 2) closed meridian polygon (ρ, y) [m] of the bottle, body frame, axis +y.

    Body: the reference cylinder (r_out 0.0725, r_in 0.0625, bottom at −0.173,
    1 cm base) up to a shoulder; neck r 0.041 outside / 0.028 bore up to 0.204;
    all scaled by ``scale``; then the groove and rings (module docstring) at
    their absolute sizes around :data:`GRASP_Y`.
    """
    s = float(scale)
    r_o, r_i, y_bot, y_top = 0.0725 * s, 0.0625 * s, -0.173 * s, 0.204 * s
    base, y_sh0, y_sh1 = 0.010 * s, 0.060 * s, 0.115 * s
    r_n, r_b = 0.041 * s, 0.028 * s
    g0 = GRASP_Y - PAD_HALF - GROOVE_CLEARANCE
    g1 = GRASP_Y + PAD_HALF + GROOVE_CLEARANCE
    ring = 0.005
    outer = [(0.0, y_bot), (r_o, y_bot), (r_o, y_sh0), (RING_RADIUS, min(y_sh1, g0 - ring)),
             (RING_RADIUS, g0), (r_n, g0), (r_n, g1), (RING_RADIUS, g1), (RING_RADIUS, g1 + ring),
             (r_n, g1 + ring), (r_n, y_top)]
    inner = [(r_b, y_top), (r_b, y_sh1), (r_i, y_sh0 - 0.01 * s), (r_i, y_bot + base), (0.0, y_bot + base)]
    return np.array(outer + inner)


def bottle_inner_radius(y, scale: float = BOTTLE_SCALE) -> np.ndarray:
    """Inner radius of the bottle's cavity [m] at heights y (body frame)."""
    prof = bottle_profile(scale)
    inner = prof[-5:][::-1]  # from the bottom up
    return np.interp(y, inner[:, 1], inner[:, 0], left=0.0, right=0.0)


def tank_profile() -> np.ndarray:
    """(m, 2) meridian polygon (ρ, y) [m] of the open tank, origin at its base centre."""
    return np.array([(0.0, 0.0), (TANK_RADIUS + 0.01, 0.0), (TANK_RADIUS + 0.01, TANK_HEIGHT),
                     (TANK_RADIUS, TANK_HEIGHT), (TANK_RADIUS, 0.01), (0.0, 0.01)])


def sample_liquid(n: int, fill_top: float, seed: int = 0, margin: float = 0.005):
    """(x_local (n, 3), fill volume [m³]): uniform particles in the bottle's cavity up to ``fill_top``."""
    prof = bottle_profile()
    y0 = prof[-1, 1] + margin
    r_i = 0.0625 * BOTTLE_SCALE - margin
    rng = np.random.default_rng(seed)
    pts = []
    while sum(len(p) for p in pts) < n:
        c = rng.uniform([-r_i, y0, -r_i], [r_i, fill_top, r_i], (4 * n, 3))
        pts.append(c[np.hypot(c[:, 0], c[:, 2]) < r_i])
    return np.concatenate(pts)[:n], float(np.pi * r_i**2 * (fill_top - y0))


def hand_rotation(yaw: float = APPROACH_YAW) -> np.ndarray:
    """(3, 3) hand frame of the grasp (columns x, y, z): x = world +y (bottle axis), z horizontal at ``yaw``."""
    z = np.array([np.cos(yaw), 0.0, np.sin(yaw)])
    x = np.array([0.0, 1.0, 0.0])
    return np.stack([x, np.cross(z, x), z], 1)


@dataclasses.dataclass(frozen=True)
class PourFrankaConfig(TaskConfig):
    """Per-scale numbers of :class:`PourFranka` (see the module docstring).

    Attributes:
      dx:             MPM grid spacing [m] (the grid is cropped around bottle path and tank).
      n_particles:    liquid particles.
      dt:             MPM step = articulated step [s] (one substep per coupled step).
      fill_top:       liquid surface in the bottle frame [m].
      squeeze:        finger servo targets closed past contact [m].
      pair_stiffness, pair_damping, pair_friction, slip_velocity, points_per_geom:
                      the hand–bottle ``rigid_contact.BodyPair``.
      bottle_friction, tank_friction: MPM friction of the bottle and the tank.
      pose_times:     (hold end, move end, tilt end) of the hand-made trajectory [s].
      lift, move:     the trajectory's rise [m] and travel along the hand's y axis [m].
      tilt:           the trajectory's wrist turn (joint 7) [rad].
      w_hold:         weight of the hold term [1/m²].
      init_tilt:      wrist turn [rad] of the initial actions (0: the grasp pose held).
      clip_norm:      global-norm clipping of the gradient before SGD (None: off).
      clip_value:     element-wise clipping of the gradient to ±clip_value before SGD (None: off).
      free_joints:    the arm joints (0-based) whose servo targets are optimised; the
                      others keep their initial targets (all seven by default).
      track_frames:   coupled-step counts after which the pose-tracking term is taken.
      w_track, w_axis: weights of the pose-tracking term [1/m², 1]; 0 turns it off.
      lr_steps:       ((update, factor), ...): the SGD rate is multiplied by ``factor`` from
                      that update on (``optax.piecewise_constant_schedule``; () constant).
      ramp:           servo targets interpolated linearly between the segments' mid-times
                      (held before the first and after the last) instead of held per segment.
      chamfer_grad:   False: the Chamfer term counts in the loss's value but not in its
                      gradient (``lax.stop_gradient``; the hold and tracking terms keep theirs).
    """

    dx: float = 1 / 64
    n_particles: int = 5000
    dt: float = 1e-3
    fill_top: float = -0.02
    squeeze: float = 0.025
    pair_stiffness: float = 1e6
    pair_damping: float = 100.0
    pair_friction: float = 1.0
    slip_velocity: float = 0.05
    points_per_geom: int = 300
    bottle_friction: float = 0.1
    tank_friction: float = 0.5
    pose_times: tuple = (0.1, 0.45, 1.0)
    lift: float = 0.03
    move: float = 0.0
    tilt: float = 2.5
    w_hold: float = 10.0
    init_tilt: float = 0.0
    band_capacity: float = 0.25
    free_joints: tuple = (0, 1, 2, 3, 4, 5, 6)
    track_frames: tuple = ()
    w_track: float = 0.0
    w_axis: float = 0.0
    lr_steps: tuple = ()
    ramp: bool = False
    chamfer_grad: bool = True
    clip_value: Optional[float] = None


class PourFranka(Task):
    """A Panda holding a free bottle by contact pours liquid into a tank (joint servo targets, SGD)."""

    name = "pour_franka"
    target_version = 2  # the target holds the target run's bottle pose per step
    summary = "Panda arm holding a free bottle by contact pours liquid into a tank (rigid -> MPM)"
    configs = {
        "paper": PourFrankaConfig(n_steps=1500, steps_per_segment=30, loss_start=1200, loss_stride=20,
                                  checkpoint=50, lr=0.2, clip_norm=1.0, iters=40, dtype="float64"),
        "small": PourFrankaConfig(dx=1 / 48, n_particles=600, n_steps=1200, steps_per_segment=100,
                                  loss_start=1000, loss_stride=20, checkpoint=100, lr=0.01, clip_norm=200.0,
                                  lr_steps=((1, 0.1),), pose_times=(0.03, 0.15, 0.4),
                                  init_tilt=1.5, band_capacity=0.0, iters=8, dtype="float64", free_joints=(6,),
                                  track_frames=tuple(range(100, 1201, 100)), w_track=50.0, w_axis=50.0, ramp=False,
                                  chamfer_grad=False),
        "tiny": PourFrankaConfig(dx=1 / 16, n_particles=64, n_steps=8, steps_per_segment=2, loss_start=4,
                                 loss_stride=2, checkpoint="none", lr=0.2, clip_norm=1.0, points_per_geom=60,
                                 pose_times=(0.001, 0.004, 0.008), lift=0.01, tilt=0.2, band_capacity=0.0,
                                 iters=3, dtype="float64", track_frames=(4,), w_track=20.0, w_axis=0.2),
    }

    # -- scene ---------------------------------------------------------------------

    def panda(self):
        """The Panda (package model) with :data:`PANDA_GEOMS`, time step ``config.dt``."""
        m = mjcf.compile_mjmodel(mjcf.model_path("panda"))
        m.opt.timestep = self.config.dt
        return mjcf.from_mjmodel(m, dtype=self.dtype, geoms=PANDA_GEOMS)

    def grasp_frame(self, offset=(0.0, 0.0, 0.0)):
        """(hand origin (3,), hand rotation (3, 3)) with the grasp point at ``GRASP_POINT + offset``."""
        rot = hand_rotation()
        p = np.asarray(GRASP_POINT) + np.asarray(offset, float) - GRASP_DEPTH * rot[:, 2]
        return p, rot

    def tank_center(self) -> np.ndarray:
        """World position of the tank's base centre [m]."""
        p = np.asarray(GRASP_POINT) + TANK_OFFSET * hand_rotation()[:, 1]
        return np.array([p[0], TANK_BASE_Y, p[2]])

    def keyframes(self):
        """(q_grasp, q_over, q_pour): (7,) arm joint angles of the hand-made trajectory [rad]."""
        return _keyframes(self.dtype.name, self.config.lift, self.config.move, self.config.tilt)

    def build(self):
        c, dt = self.config, self.dtype
        rot = hand_rotation()
        bottle_pos = np.asarray(GRASP_POINT) - np.array([0.0, GRASP_Y, 0.0])
        xl, vol_fill = sample_liquid(c.n_particles, c.fill_top, self.seed)
        x = xl + bottle_pos
        rho = LIQUID_MASS / vol_fill
        # the grid: bottle at the start and over the tank (tilted), and the tank
        tank = self.tank_center()
        pts = [tank - np.array([TANK_RADIUS + 0.015, 0.0, TANK_RADIUS + 0.015]),
               tank + np.array([TANK_RADIUS + 0.015, TANK_HEIGHT + 0.01, TANK_RADIUS + 0.015])]
        r_b = 0.0725 * BOTTLE_SCALE
        over = np.asarray(GRASP_POINT) + np.array([0.0, c.lift, 0.0]) + c.move * rot[:, 1]
        for start, tilt in ((np.asarray(GRASP_POINT), 0.0), (over, c.tilt)):
            for th in np.linspace(0.0, tilt, 6):
                u = np.cos(th) * rot[:, 0] + np.sin(th) * rot[:, 1]
                v = -np.sin(th) * rot[:, 0] + np.cos(th) * rot[:, 1]
                for s in (-0.138 - GRASP_Y, 0.204 * BOTTLE_SCALE - GRASP_Y):
                    for w in (v, -v, rot[:, 2], -rot[:, 2]):
                        pts.append(start + s * u + r_b * w)
        lo, hi = np.min(pts, axis=0), np.max(pts, axis=0)
        lo[1] = TANK_BASE_Y
        bound = 3
        domain_lo, n_grid = assets.grid_around(lo, hi, c.dx, bound)
        model = mpm.make_model(
            dim=3, n_grid=n_grid, dx=c.dx, domain_lo=domain_lo, dt=c.dt, gravity=(0.0, -9.81, 0.0),
            materials=[dict(kind="liquid", E=LIQUID_WAVE_SPEED_E * rho, nu=0.2, rho=rho)],
            particle_x=x, particle_vol=vol_fill / c.n_particles, walls="slip", bound=bound, dtype=dt)
        panda = self.panda()
        bottle = ab.build_model(
            [ab.BodySpec(name="bottle", pos=tuple(bottle_pos), mass=BOTTLE_MASS, inertia=BOTTLE_INERTIA,
                         joints=[ab.JointSpec("free", name="bottle_free")],
                         geoms=[ab.GeomSpec("sdf", shape=sdf.lathe(jnp.asarray(bottle_profile(), dt)),
                                            friction=c.bottle_friction, name="bottle")])],
            gravity=(0.0, -9.81, 0.0), dt=c.dt, dtype=dt)
        q0 = np.concatenate([np.asarray(self.keyframes()[0]), [self.finger_contact()] * 2])
        tank_col = sdf.Collider.create(sdf.lathe(jnp.asarray(tank_profile(), dt)), jnp.asarray(c.tank_friction, dt))
        pads = tuple(panda.geom_index(g) for g in PANDA_GEOMS)
        pair = rigid_contact.BodyPair(a=0, a_geoms=pads, b=1, b_geom=0, stiffness=c.pair_stiffness,
                                      damping=c.pair_damping, friction=c.pair_friction,
                                      slip_velocity=c.slip_velocity, points_per_geom=c.points_per_geom)
        cfg = contact.ContactConfig.create("forecast", band_capacity=c.band_capacity)
        return scene.build(model, mpm.init_state(model, x), bodies=[panda, bottle],
                           body_states=[articulated.init_state(panda, q0), articulated.init_state(bottle)],
                           statics=[tank_col], static_states=[sdf.ColliderState.create(jnp.asarray(tank, dt))],
                           contact_model=cfg, substeps=1, body_pairs=(pair,))

    def finger_contact(self) -> float:
        """Finger slide position [m] at which ``*_pad4`` touches the groove."""
        return NECK_RADIUS + 2e-5  # the pad's inner face is 2e-5 m inside the finger frame's origin

    def finger_targets(self) -> np.ndarray:
        """(2,) fixed finger servo targets [m]: ``squeeze`` past contact (ctrlrange [0, 0.04])."""
        return np.full(2, max(0.0, self.finger_contact() - self.config.squeeze))

    # -- parameters and actions -------------------------------------------------------

    def hold_targets(self, q_arm) -> np.ndarray:
        """(…, 7) arm servo targets that hold the arm, at rest at ``q_arm`` (…, 7), with the
        bottle and liquid's weight hanging from the hand (gravity offsets ``τ_g / k_p``)."""
        sc = self.scene
        mass = sc.bodies[1].params.body_mass[0] + jnp.sum(mpm.particle_mass(sc.mpm))
        fq = jnp.asarray(np.full(2, self.finger_contact()), self.dtype)
        return np.asarray(_hold_targets(sc.bodies[0], mass, fq, jnp.asarray(q_arm, self.dtype)))

    def reference_q(self, t, tilt=None):
        """(…, 7) hand-made arm joint trajectory at times t [s] (module docstring), with the
        wrist turn ``tilt`` [rad] (default ``config.tilt``)."""
        t0, t1, t2 = self.config.pose_times
        c = self.config
        qg, qo, qp = (np.asarray(k) for k in _keyframes(self.dtype.name, c.lift, c.move,
                                                         c.tilt if tilt is None else float(tilt)))
        t = np.asarray(t, float)[..., None]
        s1 = _smooth((t - t0) / (t1 - t0))
        s2 = _smooth((t - t1) / (t2 - t1))
        return qg + s1 * (qo - qg) + s2 * (qp - qo)

    def initial_targets(self) -> np.ndarray:
        """(S, 7) arm servo targets of the initial actions (module docstring), all joints."""
        c = self.config
        if c.init_tilt == 0.0:
            return np.tile(self.hold_targets(self.keyframes()[0]), (self.n_segments, 1))
        n = int(c.steps_per_segment)
        t_mid = (np.arange(self.n_segments) * n + 0.5 * (n + 1)) * c.dt
        return self.hold_targets(self.reference_q(t_mid, c.init_tilt))

    def init_params(self):
        return self.cast(self.initial_targets()[:, list(self.config.free_joints)])

    def params_like(self):
        return self.cast(np.zeros((self.n_segments, len(self.config.free_joints))))

    def full_targets(self, params) -> jax.Array:
        """(S, 7) arm servo targets of ``params`` (S, len(free_joints)): the free joints'
        columns from ``params``, the others the initial targets."""
        free = list(self.config.free_joints)
        if len(free) == N_ARM and free == list(range(N_ARM)):
            return params
        base = jnp.asarray(self._base, params.dtype)
        return base.at[:, jnp.asarray(free)].set(params)

    def __init__(self, scale: str = "small", *, seed: int = 0, dtype=None):
        super().__init__(scale, seed=seed, dtype=dtype)
        self._base = self.initial_targets()

    def actions(self, sc, params):
        n = self.config.steps_per_segment
        full = self.full_targets(params)
        if self.config.ramp:
            arm = jnp.asarray(ramp_weights(self.n_segments, n), full.dtype) @ full
        else:
            arm = hold(full, n)
        fingers = jnp.broadcast_to(jnp.asarray(self.finger_targets(), arm.dtype), (arm.shape[0], 2))
        return scene.SceneAction(bodies=(jnp.concatenate([arm, fingers], -1), None))

    def optimizer(self):
        c = self.config
        lr = optax.piecewise_constant_schedule(c.lr, dict(c.lr_steps)) if c.lr_steps else c.lr
        parts = [optax.clip(c.clip_value)] if c.clip_value is not None else []
        parts += [optax.clip_by_global_norm(c.clip_norm)] if c.clip_norm is not None else []
        return optax.chain(*parts, optax.sgd(lr)) if parts else optax.sgd(lr)

    # -- loss -------------------------------------------------------------------------

    def observe(self, sc, state):
        bl = articulated.link_states(sc.bodies[1], state.bodies[1])
        return {"x": state.mpm.x, "rel": bottle_in_hand(sc, state), "com": bl.com[0], "axis": bl.rot[0][:, 1]}

    def frame_loss(self, obs, target):
        d = obs["rel"] - target["rel0"]
        ch = losses.chamfer(obs["x"], target["x"])
        if not self.config.chamfer_grad:
            ch = jax.lax.stop_gradient(ch)
        return ch + self.config.w_hold * jnp.sum(d * d)

    def track_loss(self, obs, target, k):
        """Pose-tracking term after coupled step k + 1: ``w_track |c − c*_k|² + w_axis |a − a*_k|²``.

        c: the bottle's COM [m], a: its axis (local +y in the world); c*_k, a*_k:
        the target run's after the same step (``target["com"]``, ``target["axis"]``, (T, 3)).
        """
        c = self.config
        d = obs["com"] - target["com"][k]
        e = obs["axis"] - target["axis"][k]
        return c.w_track * jnp.sum(d * d) + c.w_axis * jnp.sum(e * e)

    @property
    def tracking(self) -> bool:
        c = self.config
        return bool(c.track_frames) and (c.w_track > 0 or c.w_axis > 0)

    @property
    def track_frames(self) -> tuple:
        """``config.track_frames`` when the tracking term is on, else ()."""
        return tuple(self.config.track_frames) if self.tracking else ()

    # -- target -----------------------------------------------------------------------

    def target_actions(self, sc):
        t = (np.arange(self.n_steps) + 1) * self.config.dt
        arm = self.hold_targets(self.reference_q(t))
        fingers = np.broadcast_to(self.finger_targets(), (self.n_steps, 2))
        return scene.SceneAction(bodies=(self.cast(np.concatenate([arm, fingers], -1)), None))

    def target_from_state(self, sc, state):
        return {"x": state.mpm.x, "rel0": bottle_in_hand(sc, self.state0)}

    def make_target(self) -> dict:
        """The target run's final liquid ``x`` (n, 3), the bottle's start in the hand ``rel0``
        (3,) and the bottle's COM ``com`` (T, 3) and axis ``axis`` (T, 3) after every step."""
        final, (com, axis) = _pose_run(self, self.scene, self.state0, self.target_actions(self.scene))
        out = {k: np.asarray(v) for k, v in self.target_from_state(self.scene, final).items()}
        return {**out, "com": np.asarray(com), "axis": np.asarray(axis)}

    def fraction_in_tank(self, x) -> float:
        """Fraction of the points ``x`` (n, 3) [m] inside the tank: within its inner radius,
        above its floor and below its rim."""
        c = self.tank_center()
        x = np.asarray(x, float)
        r = np.hypot(x[..., 0] - c[0], x[..., 2] - c[2])
        inside = (r < TANK_RADIUS) & (x[..., 1] > c[1]) & (x[..., 1] < c[1] + TANK_HEIGHT)
        return float(np.mean(inside))

    def loss_terms(self, params, target) -> dict:
        """The loss's parts for ``params`` (forward run, host floats): ``chamfer`` and ``hold``
        summed over the loss frames, ``track`` over ``config.track_frames`` (0 without tracking)."""
        out = _loss_terms(self, self.scene, self.state0, params, target)
        return {k: float(v) for k, v in out.items()}


@functools.partial(jax.jit, static_argnums=0)
def _pose_run(task, sc, state0, actions):
    def obs(s):
        bl = articulated.link_states(sc.bodies[1], s.bodies[1])
        return bl.com[0], bl.rot[0][:, 1]

    return scene.rollout(sc, state0, actions, observe=obs)


@functools.partial(jax.jit, static_argnums=0)
def _loss_terms(task, sc, state0, params, target):
    frames = np.zeros(task.n_steps, bool)
    frames[np.asarray(task.loss_frames, int) - 1] = True
    tracks = np.zeros(task.n_steps, bool)
    if task.tracking:
        tracks[np.asarray(task.config.track_frames, int) - 1] = True

    def obs(s):
        return task.observe(sc, s)

    _, o = scene.rollout(sc, state0, task.actions(sc, params), observe=obs)
    idx = np.nonzero(frames)[0]
    ch = sum(losses.chamfer(o["x"][i], target["x"]) for i in idx)
    d = o["rel"][idx] - target["rel0"]
    hold_term = task.config.w_hold * jnp.sum(d * d)
    tr = jnp.zeros((), task.dtype)
    for i in np.nonzero(tracks)[0]:
        tr = tr + task.track_loss(jax.tree.map(lambda a: a[i], o), target, int(i))
    return {"chamfer": ch, "hold": hold_term, "track": tr}


def ramp_weights(n_segments: int, steps_per_segment: int) -> np.ndarray:
    """(S · n, S) weights of the piecewise-linear action sequence through the segment values.

    Step i (time (i + 1) dt) gets the linear interpolation between the values of
    the segments whose mid-times ((k n + (n + 1) / 2) dt) bracket it; steps
    before the first mid-time hold the first value, steps after the last the last.
    """
    n, s = int(steps_per_segment), int(n_segments)
    mid = np.arange(s) * n + 0.5 * (n + 1)
    t = np.arange(s * n) + 1.0
    return np.stack([np.interp(t, mid, np.eye(s)[k]) for k in range(s)], -1)


def _smooth(u):
    u = np.clip(u, 0.0, 1.0)
    return u * u * (3.0 - 2.0 * u)


def bottle_in_hand(sc: scene.Scene, state: scene.SceneState) -> jax.Array:
    """(3,) the bottle's origin in the Panda hand's frame [m] (its drift is the grasp's slip)."""
    panda, bottle = sc.bodies
    hl = articulated.link_states(panda, state.bodies[0])
    bl = articulated.link_states(bottle, state.bodies[1])
    h = panda.body_index("hand")
    return hl.rot[h].T @ (bl.pos[0] - hl.pos[h])


def slip(task: PourFranka, actions: scene.SceneAction) -> np.ndarray:
    """(T + 1,) distance [m] of the bottle's origin in the hand frame from its start, per step."""
    rel = np.asarray(_rel_traj(task, task.scene, task.state0, actions))
    return np.linalg.norm(rel - rel[0], axis=-1)


@functools.partial(jax.jit, static_argnums=0)
def _rel_traj(task, sc, state0, actions):
    _, rel = scene.rollout(sc, state0, actions, observe=lambda s: bottle_in_hand(sc, s))
    return jnp.concatenate([bottle_in_hand(sc, state0)[None], rel])


@jax.jit
def _hold_targets(panda, mass, fq, q_arm):
    weight = -mass * panda.params.gravity
    h = panda.body_index("hand")
    kp = panda.params.actuator_gain[:N_ARM, 0]

    def one(qa):
        q = jnp.concatenate([qa, fq])
        st = articulated.init_state(panda, q)
        links = articulated.link_states(panda, st)
        rot = links.rot[h]
        # the bottle's COM hangs at the grasp point minus GRASP_Y along the hand's x axis
        grasp = links.pos[h] + GRASP_DEPTH * rot[:, 2]
        com = grasp - GRASP_Y * rot[:, 0]
        f_ext = jnp.zeros((panda.n_body, 6), q.dtype).at[h, :3].set(weight)
        f_ext = f_ext.at[h, 3:].set(jnp.cross(com - links.com[h], weight))
        dyn = articulated.dynamics(panda, st, None, f_ext)
        need = dyn.qfrc_bias - dyn.qfrc_applied - dyn.qfrc_limit
        return qa + need[:N_ARM] / kp

    flat = q_arm.reshape(-1, N_ARM)
    return jax.vmap(one)(flat).reshape(q_arm.shape)


def solve_ik(model: articulated.ArticulatedModel, body: int, pos, rot, q_seed, q_fingers, iters: int = 60):
    """Arm joint angles placing link ``body`` at ``pos`` (3,) with rotation ``rot`` (3, 3).

    Damped Gauss–Newton on ``articulated.kinematics`` (jax.jacfwd), with a
    penalty keeping the joints 0.1 rad inside their ranges and steps of at most
    0.3 rad.  Returns ((7,) angles, () residual norm).
    """
    dtype = model.dtype
    jr = model.params.jnt_range[:N_ARM]
    lo, hi = jr[:, 0] + 0.1, jr[:, 1] - 0.1
    pos, rot = jnp.asarray(pos, dtype), jnp.asarray(rot, dtype)
    qf = jnp.asarray(q_fingers, dtype)

    def residual(qa):
        k = articulated.kinematics(model, jnp.concatenate([qa, qf]))
        lim = jnp.maximum(qa - hi, 0.0) + jnp.maximum(lo - qa, 0.0)
        return jnp.concatenate([k.xpos[body] - pos, 0.3 * (k.xmat[body] - rot).reshape(-1), 3.0 * lim])

    def it(_, qa):
        e, jac = residual(qa), jax.jacfwd(residual)(qa)
        dq = jnp.linalg.solve(jac.T @ jac + 1e-3 * jnp.eye(N_ARM, dtype=dtype), -jac.T @ e)
        return qa + dq * jnp.minimum(1.0, 0.3 / (jnp.linalg.norm(dq) + 1e-12))

    q = jax.lax.fori_loop(0, iters, it, jnp.asarray(q_seed, dtype))
    return q, jnp.linalg.norm(residual(q))


_solve_ik = jax.jit(solve_ik, static_argnums=(1, 6))


@functools.lru_cache(maxsize=8)
def _keyframes(dtype: str, lift: float, move: float, tilt: float):
    panda = mjcf.load_model("panda", dtype=jnp.dtype(dtype), geoms="none")
    h = panda.body_index("hand")
    qf = np.full(2, NECK_RADIUS)
    rot = hand_rotation()
    p0 = np.asarray(GRASP_POINT) - GRASP_DEPTH * rot[:, 2]
    qg, e0 = _solve_ik(panda, h, p0, rot, np.asarray(_IK_SEED), qf, 60)
    p1 = p0 + np.array([0.0, lift, 0.0]) + move * rot[:, 1]
    qo, e1 = _solve_ik(panda, h, p1, rot, qg, qf, 60)
    for name, e in (("grasp", e0), ("over the tank", e1)):
        if not float(e) < 1e-5:
            raise ValueError(f"pose_times/lift/move: the IK of the {name} pose did not converge (residual {float(e):.3g})")
    qg, qo = np.asarray(qg, np.float64), np.asarray(qo, np.float64)
    qp = qo.copy()
    qp[6] += tilt
    return qg, qo, qp


__all__ = ["PourFranka", "PourFrankaConfig", "bottle_profile", "tank_profile", "sample_liquid", "hand_rotation",
           "bottle_in_hand", "slip", "solve_ik", "ramp_weights", "BOTTLE_SCALE"]
