"""Pour water: a free 6-DoF glass driven by world-frame wrenches pours liquid into a bowl (rigid → MPM).

SoftMAC's "pour water" (paper Fig. 7a; the reference's ``demo_pour``).

Scene (world y-up, metres; the reference's dimensions):

* **Glass**: a free body at (0.70, 0.3149, 0.50), mass 2.2687 kg, inertia
  diag (0.0343, 0.0100, 0.0343) kg·m² about its COM (the reference's).  Its
  collision geom is a wine glass made here as a surface of revolution
  (:func:`glass_profile`, an ``sdf.lathe``): base disc r 0.071 m, stem r 0.01 m,
  a cup whose inner radius grows to 0.079 m and narrows to 0.062 m at the rim
  0.151 m above the COM, wall 7.5 mm (the reference's ``glass.obj`` numbers).
  Friction 0.1.
* **Bowl**: static (the reference disables its dynamics), centre
  (0.34, 0.1274, 0.50), a lathe (:func:`bowl_profile`): inner radius 0.06 m at
  the bottom to 0.128 m at the rim, outer radius up to 0.15 m, 1–2 cm wall.
  Friction 1.0.
* **Liquid** in the glass, at rest, filled to 2 cm above the COM (the
  reference's fill level), weakly compressible (``mpm`` LIQUID).  Its total
  mass is the reference's code mass, 0.305 kg (5000 particles × (dx/2)²), and
  its wave speed the reference's, √(λ/ρ) = 2.47 m/s: ρ = 0.305 kg / fill
  volume, E = 22 Pa × ρ / (1 kg/m³), ν = 0.2.
* Forecast contact; slip walls; gravity −9.8 along y.

Actions: the glass's world-frame wrench [force (3) N, torque (3) N·m about its
COM] (``SceneAction.wrench``), piecewise constant over segments (paper: 150
segments × 20 steps, force and torque each (150, 3) = 900 variables, the
reference's).  ``params = {"force": (S, 3), "torque": (S, 3)}``.  Initial
actions: the *hover* wrench, from a dry run with the glass held in place:
minus the contact reaction of the liquid on the glass (averaged per segment)
plus the glass's weight (the reference's ``adjust_action_with_ext_force``).

Loss, summed over the frames of the last third of the episode (paper: steps
2000, 2020, …, 3000, the reference's): ``Chamfer(liquid, target) +
w_pose (y_glass − 0.4)² + w_vel (|v_glass|² + 0.1 |ω_glass|²)`` with the
reference's weights divided by its 5000 particles (Chamfer here is a mean, the
reference sums): w_pose = 1e5 / 5000 = 20 [1/m²], w_vel = 1 / 5000.  Adam,
betas (0, 0.999), lr 1e-2 for the force and 3e-3 for the torque (the
reference's; small scale: 0.15 and 0.045, for its fewer iterations).

Pose tracking (not the reference's; small and tiny scales, off at the paper
scale: ``w_track = w_axis = 0``): at the ``track_frames`` waypoints and at every
loss frame, :meth:`Pour.track_loss` adds ``w_track |c − c*_k|² + w_axis
|a − a*_k|²``, where c is the glass's COM, a its axis (local +y in the
world) and c*_k, a*_k the target run's after the same step k (stored in the
target).  This extends the reference's pose term (the height of the glass at
the loss frames) to the target run's whole pose, at a few waypoints before the
loss window as well.

Target (made here, cached): the liquid at the end of a forward run in which the
glass's wrench comes from a PD controller (gains in :class:`PourConfig`) that
tracks a documented hand-made pose trajectory (:meth:`Pour.target_pose`):
hold, then move the glass up and towards the bowl to (0.52, 0.40, 0.50),
then tilt it by 120° about +z over the bowl, then hold.  The target holds the
liquid's final positions ``x``, the wrenches the controller applied
``wrench`` and the glass's COM ``com`` and axis ``axis`` after every step.

Deviations from the reference code, and why:

* The glass and bowl are exact lathe SDFs of procedural profiles (the
  reference samples its OBJ meshes on grids); the liquid starts at rest in the
  glass (the reference loads a pre-settled state file).
* Friction is the configured 0.1 / 1.0 (the reference's HEAD silently uses 0).
* The reference's earlier tilt term on |q_w| (removed there in Feb 2024) is
  not used; Chamfer as a mean (see above).
* The target is made here by a pose-tracking controller (the reference ships
  an opaque array whose generation is not in the repository).
* Pose tracking at the small and tiny scales (above).  Why: from the hover
  start the reference's loss (Chamfer + height + velocity) leads the optimiser
  to carry the full glass over the bowl, barely tilted (the Chamfer falls
  because the liquid moves towards the target, the height term is met), and
  nothing is poured: a local minimum.  The waypoints give the descent the
  target run's tilt ahead of the loss window, when the liquid still has time to
  fall into the bowl.  Its weights keep the Chamfer part
  of the descent (w_track equals the height weight; the axis term is at most
  4 w_axis per frame).  The initial actions and the optimiser stay the
  reference's kind (hover, Adam).
* Precision: float64 at every scale.  The liquid's gradient w.r.t. the
  torque segments does not survive float32 over the episode (the force
  segments' does), and Adam normalises each coordinate, so a wrong-signed
  torque gradient is a wrong step of full size; float64 gives the descent
  direction (the measurement is in docs/tasks.md).

The small scale crops the grid around glass and bowl (dx = 1/32), uses 500
particles (about 14 per cell of the filled glass), an MPM step of 3e-3 s and a
1.35 s episode (30 segments × 15 steps): the glass moves over 0.05–0.45 s,
tilts until 0.8 s, and the loss frames are steps 360, 370, …, 450 (1.08–1.35 s).
Adam lr 0.15 N (force) and 0.045 N·m (torque), 8 iterations.  Pose tracking
at steps 75, 150, 210, 270, 330 and the loss frames, w_track = 20 [1/m²],
w_axis = 0.2.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import optax

from softmac_jax import articulated, contact, mpm, scene, sdf
from softmac_jax import articulated_build as ab
from softmac_jax.tasks import assets, losses
from softmac_jax.tasks.base import Task, TaskConfig, body_links, hold

GLASS_POS = (0.70, 0.3149, 0.50)
GLASS_MASS = 2.2687
GLASS_INERTIA = (0.0343, 0.0100, 0.0343)
BOWL_POS = (0.34, 0.1274, 0.50)
LIQUID_MASS = 0.305  # the reference's code mass: 5000 × (dx/2)², ρ = 1
LIQUID_WAVE_SPEED_E = 22.0  # the reference's E [Pa] at ρ = 1 kg/m³
FILL_TOP = 0.02  # liquid surface above the glass COM [m]
TARGET_HEIGHT = 0.4

#: Inner cup curve (ρ, y) of the glass [m], COM frame, from the cavity bottom to the rim.
_GLASS_INNER = np.array([(0.0, -0.085), (0.030, -0.080), (0.050, -0.065), (0.065, -0.040), (0.075, -0.010),
                         (0.079, 0.030), (0.078, 0.070), (0.072, 0.110), (0.062, 0.151)])
GLASS_WALL = 0.0075


def glass_profile(wall: float = GLASS_WALL) -> np.ndarray:
    """(m, 2) meridian polygon (ρ, y) [m] of the wine glass, COM frame, axis y."""
    inner = _GLASS_INNER
    t = np.gradient(inner, axis=0)
    n = np.stack([t[:, 1], -t[:, 0]], -1)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    outer = inner[1:] + wall * n[1:]
    base = np.array([(0.0, -0.235), (0.071, -0.235), (0.071, -0.225), (0.010, -0.215), (0.010, -0.100)])
    rim = np.array([(inner[-1, 0] + wall, inner[-1, 1])])
    outer = np.concatenate([outer[:-1], rim])
    return np.concatenate([base, outer, inner[::-1]])


def bowl_profile() -> np.ndarray:
    """(m, 2) meridian polygon (ρ, y) [m] of the bowl, about its centre, axis y."""
    outer = [(0.0, -0.087), (0.08, -0.087), (0.125, -0.045), (0.145, 0.01), (0.15, 0.067)]
    inner = [(0.128, 0.067), (0.12, 0.01), (0.10, -0.04), (0.06, -0.077), (0.0, -0.077)]
    return np.array(outer + inner)


def _trapezoid(y, x):
    return float(np.sum(0.5 * (y[1:] + y[:-1]) * np.diff(x)))


def glass_inner_radius(y) -> np.ndarray:
    """Inner radius of the glass cavity [m] at heights y (COM frame)."""
    return np.interp(y, _GLASS_INNER[:, 1], _GLASS_INNER[:, 0])


def sample_liquid(n: int, seed: int = 0, margin: float = 0.006):
    """(x_local (n, 3), fill volume [m³]): uniform particles in the glass cavity up to FILL_TOP.

    ``margin`` keeps the particles off the wall.
    """
    rng = np.random.default_rng(seed)
    y0 = _GLASS_INNER[0, 1] + margin
    rmax = _GLASS_INNER[:, 0].max()
    pts = []
    while sum(len(p) for p in pts) < n:
        c = rng.uniform([-rmax, y0, -rmax], [rmax, FILL_TOP, rmax], (4 * n, 3))
        keep = np.hypot(c[:, 0], c[:, 2]) < glass_inner_radius(c[:, 1]) - margin
        pts.append(c[keep])
    x = np.concatenate(pts)[:n]
    ys = np.linspace(y0, FILL_TOP, 400)
    r = np.maximum(glass_inner_radius(ys) - margin, 0.0)
    return x, float(_trapezoid(np.pi * r**2, ys))


@dataclasses.dataclass(frozen=True)
class PourConfig(TaskConfig):
    """Per-scale numbers of :class:`Pour` (see the module docstring).

    Attributes:
      dx:           MPM grid spacing [m]; crop: crop the grid around glass and bowl.
      n_particles:  liquid particles.
      dt:           MPM step [s] (= the rigid step: one substep per coupled step).
      lr_torque:    Adam learning rate of the torque (``lr``: of the force).
      w_pose, w_vel: loss weights (module docstring).
      pose_times:   (hold end, move end, tilt end) of the target trajectory [s].
      tilt:         final tilt of the target trajectory [rad] about +z.
      kp, kd:       translational PD gains of the target controller [N/m, N·s/m].
      kp_rot, kd_rot: rotational PD gains [N·m/rad, N·m·s/rad].
      track_frames: coupled-step counts before the loss window at which only the
                    pose-tracking term is taken (waypoints).
      w_track, w_axis: weights of the pose-tracking term (module docstring)
                    [1/m², 1]; 0 turns it off.
    """

    dx: float = 1 / 64
    crop: bool = False
    n_particles: int = 5000
    dt: float = 1e-3
    lr_torque: float = 3e-3
    w_pose: float = 20.0
    w_vel: float = 2e-4
    pose_times: tuple = (0.2, 1.0, 1.6)
    move_to: tuple = (0.52, 0.40, 0.50)
    tilt: float = 2.0 * np.pi / 3
    kp: float = 600.0
    kd: float = 80.0
    kp_rot: float = 8.0
    kd_rot: float = 1.0
    band_capacity: float = 0.25
    track_frames: tuple = ()
    w_track: float = 0.0
    w_axis: float = 0.0


class Pour(Task):
    """A free glass driven by world-frame wrenches pours liquid into a bowl."""

    name = "pour"
    target_version = 2  # the target holds the controller run's glass trajectory
    summary = "free 6-DoF glass driven by wrenches pours liquid into a bowl (rigid -> MPM)"
    configs = {
        "paper": PourConfig(n_steps=3000, steps_per_segment=20, loss_start=2000, loss_stride=20, checkpoint=50,
                            lr=1e-2, lr_torque=3e-3, betas=(0.0, 0.999), iters=20, dtype="float64"),
        "small": PourConfig(band_capacity=0.0, dx=1 / 32, crop=True, n_particles=500, dt=3e-3, n_steps=450,
                            steps_per_segment=15, loss_start=360, loss_stride=10, checkpoint=25, lr=0.15,
                            lr_torque=0.045, betas=(0.0, 0.999), pose_times=(0.05, 0.45, 0.8), iters=8,
                            dtype="float64", track_frames=(75, 150, 210, 270, 330), w_track=20.0, w_axis=0.2),
        "tiny": PourConfig(band_capacity=0.0, dx=1 / 16, crop=True, n_particles=64, dt=2e-3, n_steps=8,
                           steps_per_segment=2, loss_start=4, loss_stride=2, checkpoint="none", lr=4e-2,
                           lr_torque=1.2e-2, betas=(0.0, 0.999), pose_times=(0.002, 0.008, 0.016), iters=3,
                           dtype="float64", track_frames=(2,), w_track=20.0, w_axis=0.2),
    }

    # -- scene ---------------------------------------------------------------------

    def build(self):
        c, dt = self.config, self.dtype
        xl, vol_fill = sample_liquid(c.n_particles, self.seed)
        x = xl + np.asarray(GLASS_POS)
        rho = LIQUID_MASS / vol_fill
        bound = 3
        if c.crop:
            domain_lo, n_grid = assets.grid_around((0.15, 0.047, 0.30), (0.85, 0.62, 0.70), c.dx, bound)
        else:
            n = int(round(1 / c.dx))
            domain_lo, n_grid = (0.0, 0.0, 0.0), (n, n, n)
        model = mpm.make_model(
            dim=3, n_grid=n_grid, dx=c.dx, domain_lo=domain_lo, dt=c.dt,
            materials=[dict(kind="liquid", E=LIQUID_WAVE_SPEED_E * rho, nu=0.2, rho=rho)],
            particle_x=x, particle_vol=vol_fill / c.n_particles, walls="slip", bound=bound, dtype=dt)
        glass = ab.build_model(
            [ab.BodySpec(name="glass", pos=GLASS_POS, mass=GLASS_MASS, inertia=GLASS_INERTIA,
                         joints=[ab.JointSpec("free", name="glass_free")],
                         geoms=[ab.GeomSpec("sdf", shape=sdf.lathe(jnp.asarray(glass_profile(), dt)), friction=0.1,
                                            name="glass")])],
            gravity=(0.0, -9.8, 0.0), dt=c.dt, dtype=dt)
        bowl = sdf.Collider.create(sdf.lathe(jnp.asarray(bowl_profile(), dt)), jnp.asarray(1.0, dt))
        bowl_state = sdf.ColliderState.create(jnp.asarray(BOWL_POS, dt))
        cfg = contact.ContactConfig.create("forecast", band_capacity=c.band_capacity)
        return scene.build(model, mpm.init_state(model, x), bodies=[glass], statics=[bowl],
                           static_states=[bowl_state], contact_model=cfg, substeps=1)

    # -- parameters and actions -------------------------------------------------------

    def hover_wrench(self) -> np.ndarray:
        """(T, 6) per-step wrench that holds the glass still (dry run, glass held in place)."""
        w = _hover(self, self.scene, self.state0)
        return np.asarray(w)

    def init_params(self):
        w = self.hover_wrench().reshape(self.n_segments, self.config.steps_per_segment, 6).mean(axis=1)
        return {"force": self.cast(w[:, :3]), "torque": self.cast(w[:, 3:])}

    def params_like(self):
        z = self.cast(np.zeros((self.n_segments, 3)))
        return {"force": z, "torque": z}

    def actions(self, sc, params):
        n = self.config.steps_per_segment
        w = jnp.concatenate([hold(params["force"], n), hold(params["torque"], n)], axis=-1)
        return scene.SceneAction(wrench=(w[:, None, :],))

    def optimizer(self):
        c = self.config
        adam = lambda lr: optax.adam(lr, b1=c.betas[0], b2=c.betas[1])  # noqa: E731
        opt = optax.multi_transform({"force": adam(c.lr), "torque": adam(c.lr_torque)},
                                    {"force": "force", "torque": "torque"})
        return opt if c.clip_norm is None else optax.chain(optax.clip_by_global_norm(c.clip_norm), opt)

    # -- loss -------------------------------------------------------------------------

    def observe(self, sc, state):
        links = articulated.link_states(sc.bodies[0], state.bodies[0])
        return {"x": state.mpm.x, "com": links.com[0], "axis": links.rot[0][:, 1], "vel": links.vel[0],
                "ang_vel": links.ang_vel[0]}

    def frame_loss(self, obs, target):
        """The reference's frame loss: Chamfer + height term + velocity term (no pose tracking)."""
        c = self.config
        return (losses.chamfer(obs["x"], target["x"])
                + losses.height_term(obs["com"][1], TARGET_HEIGHT, c.w_pose)
                + c.w_vel * losses.velocity_term(obs["vel"], obs["ang_vel"], 0.1))

    def track_loss(self, obs, target, k):
        """Pose-tracking term after coupled step k + 1: ``w_track |com − com*_k|² + w_axis |a − a*_k|²``.

        com*, a*: the target run's glass COM [m] and axis (its local +y in the
        world) after each step (``target["com"]``, ``target["axis"]``, (T, 3)).
        """
        c = self.config
        d = obs["com"] - target["com"][k]
        e = obs["axis"] - target["axis"][k]
        return c.w_track * jnp.sum(d * d) + c.w_axis * jnp.sum(e * e)

    @property
    def tracking(self) -> bool:
        c = self.config
        return c.w_track > 0 or c.w_axis > 0

    @property
    def track_frames(self) -> tuple:
        """Coupled-step counts after which the pose-tracking term is taken (waypoints and loss frames)."""
        if not self.tracking:
            return ()
        return tuple(sorted(set(int(k) for k in self.config.track_frames) | set(self.loss_frames)))

    # -- target -----------------------------------------------------------------------

    def target_pose(self, t):
        """Hand-made glass pose at times t [s]: (position (…, 3), tilt about +z (…,) [rad]).

        Hold until ``pose_times[0]``, move to ``move_to`` (smooth step) until
        ``pose_times[1]``, tilt to ``tilt`` until ``pose_times[2]``, hold.
        """
        c = self.config
        t0, t1, t2 = c.pose_times

        def smooth(u):
            u = jnp.clip(u, 0.0, 1.0)
            return u * u * (3.0 - 2.0 * u)

        s = smooth((t - t0) / (t1 - t0))
        p = jnp.asarray(GLASS_POS, self.dtype) + s[..., None] * (jnp.asarray(c.move_to, self.dtype)
                                                                 - jnp.asarray(GLASS_POS, self.dtype))
        return p, c.tilt * smooth((t - t1) / (t2 - t1))

    def target_actions(self, sc):
        """The target run's wrenches are produced by the controller: see :meth:`make_target`."""
        raise NotImplementedError

    def make_target(self) -> dict:
        """The controller run's final liquid ``x`` (n, 3), its wrenches (T, 6) and the glass's
        COM ``com`` (T, 3) and axis ``axis`` (T, 3) after every step."""
        final, (wrenches, com, axis) = _pd_run(self, self.scene, self.state0)
        return {"x": np.asarray(final.mpm.x), "wrench": np.asarray(wrenches), "com": np.asarray(com),
                "axis": np.asarray(axis)}

    def fraction_in_bowl(self, x) -> float:
        """Fraction of the particles at ``x`` (n, 3) inside the bowl's cavity (below its rim)."""
        return fraction_in_bowl(x)


def fraction_in_bowl(x) -> float:
    """Fraction of the points ``x`` (n, 3) [m] in the bowl: inside its outer surface, below its rim."""
    x = np.asarray(x, float) - np.asarray(BOWL_POS)
    outer = bowl_profile()[:5]  # (ρ, y) from the bottom centre up to the rim
    rho = np.hypot(x[:, 0], x[:, 2])
    inside = (x[:, 1] > outer[0, 1]) & (x[:, 1] < outer[-1, 1]) & (rho < np.interp(x[:, 1], outer[:, 1], outer[:, 0]))
    return float(np.mean(inside))


def _quat_tilt_z(theta):
    """(…, 4) quaternion (w, x, y, z) of a rotation by theta about +z."""
    z = jnp.zeros_like(theta)
    return jnp.stack([jnp.cos(theta / 2), z, z, jnp.sin(theta / 2)], -1)


def _rotation_error(q_target, q):
    """World-frame rotation vector taking q to q_target (small-angle exact to first order)."""
    qi = q * jnp.asarray([1.0, -1.0, -1.0, -1.0], q.dtype)
    e = sdf.quat_mul(q_target, qi)
    sign = jnp.where(e[0] < 0, -1.0, 1.0)
    return 2.0 * sign * e[1:]


@functools.partial(jax.jit, static_argnums=0)
def _pd_run(task, sc, state0):
    """Forward run with the PD controller tracking :meth:`Pour.target_pose`.

    Returns (final state, ((T, 6) wrenches, (T, 3) glass COM, (T, 3) glass axis after each step)).
    """
    c = task.config
    m = sc.bodies[0].params.body_mass[0]
    g = -sc.bodies[0].params.gravity
    weight = (m + jnp.sum(mpm.particle_mass(sc.mpm))) * g
    times = (jnp.arange(task.n_steps) + 1) * sc.dt

    def body(st, t):
        links = articulated.link_states(sc.bodies[0], st.bodies[0])
        p_t, th = task.target_pose(t)
        f = weight + c.kp * (p_t - links.com[0]) - c.kd * links.vel[0]
        tau = c.kp_rot * _rotation_error(_quat_tilt_z(th), links.quat[0]) - c.kd_rot * links.ang_vel[0]
        w = jnp.concatenate([f, tau])
        st = scene.step(sc, st, scene.SceneAction(wrench=(w[None],)))
        after = articulated.link_states(sc.bodies[0], st.bodies[0])
        return st, (w, after.com[0], after.rot[0][:, 1])

    return jax.lax.scan(body, state0, times)


@functools.partial(jax.jit, static_argnums=0)
def _hover(task, sc, state0):
    """(T, 6) hover wrench: the liquid's averaged contact wrench on the held glass, negated, plus the weight."""
    links = body_links(sc, state0)
    cols, cst = scene.colliders(sc), scene.collider_states(sc, links)
    n_static = len(sc.statics)
    glass = sc.bodies[0]
    weight = -glass.params.body_mass[0] * glass.params.gravity

    def body(ms, _):
        def sub(carry, _):
            ms, acc = carry
            ms, r = contact.step(sc.mpm, ms, cols, cst, sc.contact)
            return (ms, jax.tree.map(jnp.add, acc, tuple(r[n_static:]))), None

        zero = tuple(jnp.zeros(6, task.dtype) for _ in range(glass.n_geom))
        (ms, acc), _ = jax.lax.scan(sub, (ms, zero), None, length=sc.substeps)
        f_ext = articulated.geom_wrenches_to_f_ext(glass, links[0], tuple(a / sc.substeps for a in acc))
        return ms, jnp.concatenate([weight, jnp.zeros(3, task.dtype)]) - f_ext[0]

    _, w = jax.lax.scan(body, state0.mpm, None, length=task.n_steps)
    return w


__all__ = ["Pour", "PourConfig", "glass_profile", "bowl_profile", "sample_liquid", "glass_inner_radius",
           "fraction_in_bowl"]
