"""Scenes shared by the contact benchmarks (Table II ring, eq. 4 study).

The Table II scene (SoftMAC §V-B): liquid filling the lower half of a closed 2D
ring of inner radius r and wall thickness t on the unit square, shaken left and
right at a constant speed whose sign flips every ``period`` frames (starting at
the centre, so the ring moves +-speed * period * frame_dt / 2 about it).
One frame is ``substeps`` MPM substeps.  After every frame the runner records:

* ``n_in_wall``: particles with |x - c| > r (past the inner surface);
* ``n_past_mid``: particles with |x - c| > r + t/2 (past the wall's mid-line:
  the ring's SDF then pushes them outwards, they have escaped);
* ``n_through``: particles with |x - c| > r + t (outside the container);
* ``max_depth``: the deepest penetration |x - c| - r of a particle not past
  the mid-line [m];
* ``max_out``: the largest outward particle speed relative to the wall,
  (v_p - v_c) . n, over particles on the inner side in the contact band
  d < d_hat (n: the wall's normal, pointing into the liquid) [m/s];
  ``flip``: whether the frame is one of the first ``FLIP_FRAMES`` after a
  reversal (there the receding wall separates from the liquid at up to
  2 x speed, which is not a rebound; ``rebound_speed`` skips those frames);
* ``eq4_before`` / ``eq4_after``: the eq. 4 objective summed over the frame's
  substeps (forecast only, else 0).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from softmac_jax import contact, mpm, sdf

#: Frames after each reversal excluded from the rebound metric.
FLIP_FRAMES = 3


@dataclasses.dataclass(frozen=True)
class RingScene:
    """Parameters of the shaken-ring scene (SI units, 2D: per unit depth)."""

    n_grid: int = 128
    radius: float = 0.25  # inner radius r [m]
    per_cell: int = 3  # particles per cell and axis (3 x 3 = 9 per cell)
    E: float = 5e4  # liquid bulk: lambda = E nu / ((1 + nu)(1 - 2 nu)) [Pa]
    nu: float = 0.3
    rho: float = 1e3  # [kg/m^2]
    dt: float = 2.5e-4  # substep [s]
    substeps: int = 8  # substeps per frame (frame = 2 ms)
    friction: float = 0.0  # container friction mu
    center: tuple = (0.5, 0.5)

    @property
    def dx(self) -> float:
        return 1.0 / self.n_grid

    @property
    def frame_dt(self) -> float:
        return self.dt * self.substeps


def ring_particles(sc: RingScene):
    """Lattice particles filling the lower half of the disc, half a spacing off the wall."""
    c = np.asarray(sc.center)
    h = sc.dx / sc.per_cell
    x, vol = mpm.sample_box(c - sc.radius, c + sc.radius, sc.dx, sc.per_cell)
    keep = (np.linalg.norm(x - c, axis=1) < sc.radius - 0.5 * h) & (x[:, 1] < c[1])
    return x[keep], vol[keep]


def build_ring(sc: RingScene, thickness: float, dtype=jnp.float32, max_speed: float = 2.0, particle_shards=None):
    """(model, state0, collider, cstate0) of the ring scene.

    ``particle_shards``: None for ``mpm.make_model``'s default (the CPU devices
    for scenes of >= 2,048 particles per device; contact runs sharded too).
    """
    x, vol = ring_particles(sc)
    model = mpm.make_model(
        dim=2, n_grid=sc.n_grid, dt=sc.dt, materials=[dict(kind="liquid", E=sc.E, nu=sc.nu, rho=sc.rho)],
        particle_x=x, particle_vol=vol, dtype=dtype, cfl_limit=0.3,
        particle_v=np.tile([max_speed, 0.0], (len(x), 1)), particle_shards=particle_shards,
    )
    state = mpm.init_state(model, x)
    col = ring_collider(sc, thickness)
    cs = sdf.ColliderState.create(jnp.asarray(sc.center, dtype))
    return model, state, col, cs


def ring_collider(sc: RingScene, thickness: float):
    return sdf.Collider.create(sdf.ring(sc.radius, thickness), friction=sc.friction)


def cfl(sc: RingScene, speed: float) -> float:
    """(c + |v_shake|) dt / dx with c the liquid's sound speed."""
    c = mpm.wave_speed(mpm.Material.LIQUID, sc.E, sc.nu, sc.rho)
    return (c + speed) * sc.dt / sc.dx


def make_runner(model, sc: RingScene, config: contact.ContactConfig, n_frames: int):
    """jit(run(state, cstate, collider, speed, period, f0)) -> ((state, cstate), per-frame metrics).

    ``f0`` is the index of the first frame (to continue a run).
    """
    diag = config.kind == int(contact.ContactModel.FORECAST) and config.diagnostics

    def run(state, cs, collider, speed, period, f0):
        radius = collider.shape.inner_radius.astype(state.x.dtype)
        thick = collider.shape.thickness.astype(state.x.dtype)

        def sub(carry, _):
            s, c = carry
            s, _, aux = contact.step_with_info(model, s, (collider,), (c,), config)
            eq = (aux["eq4_before"], aux["eq4_after"]) if diag else (jnp.zeros(()), jnp.zeros(()))
            return (s, sdf.advance(c, model.dt)), eq

        def frame(carry, f):
            s, c = carry
            phase = (f + period // 2) // period
            sign = jnp.where(phase % 2 == 0, 1.0, -1.0).astype(s.x.dtype)
            flip = (phase > 0) & ((f + period // 2) % period < FLIP_FRAMES)
            c = c.replace(velocity=jnp.stack([sign * speed, jnp.zeros_like(speed)]).astype(s.x.dtype))
            (s, c), eq = jax.lax.scan(sub, (s, c), None, length=sc.substeps)
            rr = jnp.linalg.norm(s.x - c.position, axis=-1)
            d, n = sdf.collider_sdf(collider, c, s.x)
            vout = jnp.sum((s.v - c.velocity) * n, -1)
            band = (d < collider.d_hat) & (rr < radius + 0.5 * thick)
            out = dict(
                n_in_wall=jnp.sum(rr > radius),
                n_past_mid=jnp.sum(rr > radius + 0.5 * thick),
                n_through=jnp.sum(rr > radius + thick),
                max_depth=jnp.max(jnp.where(rr < radius + 0.5 * thick, rr - radius, -jnp.inf)),
                max_out=jnp.max(jnp.where(band, vout, -jnp.inf)),
                eq4_before=jnp.sum(eq[0]),
                eq4_after=jnp.sum(eq[1]),
                finite=jnp.all(jnp.isfinite(s.x)),
                flip=flip,
            )
            return (s, c), out

        (s, c), out = jax.lax.scan(frame, (state, cs), f0 + jnp.arange(n_frames))
        return (s, c), out

    return jax.jit(run)


def period_frames(sc: RingScene, speed: float, amplitude: float) -> int:
    """Frames between reversals so that the ring moves +-amplitude about the centre."""
    return max(2, int(round(2.0 * amplitude / (speed * sc.frame_dt))))


def rebound_speed(out: dict, skip: int = 5) -> float:
    """Largest outward relative speed in the band, frames >= skip, flips excluded [m/s]."""
    m = np.asarray(out["max_out"])[skip:]
    f = np.asarray(out["flip"])[skip:]
    m = m[~f]
    return float(np.max(m)) if m.size else float("nan")
