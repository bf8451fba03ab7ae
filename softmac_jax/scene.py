"""The coupled system F(s, a): MPM soft bodies, articulated rigid bodies, cloth.

One coupled step (SoftMAC eqs. 7–8) of length ``K · mpm.dt``:

1. the manipulators' collider states are read from their current states (the
   rigid links' collision geoms; static colliders keep theirs);
2. ``K`` MPM substeps with contact (``contact.step``), the manipulators acting as
   moving boundaries; their reactions are averaged over the substeps;
3. each articulated system takes one ``articulated.step`` with its action and the
   averaged reactions (moved to its links' COMs), each cloth one ``cloth.step``.

Within the K substeps the manipulators are either held at their start-of-step pose
(``pose_mode="hold"``, what the SoftMAC reference code does) or advanced
kinematically from their start-of-step velocities (``pose_mode="advance"``).

``jax.vjp`` / ``jax.grad`` of :func:`rollout` give the coupled gradients of eqs.
9–11: there is no hand-written chain rule between the engines.

What a scene does not have is skipped at trace time: no articulated system and no
static collider means no contact pass (plain ``mpm.step``), no cloth means no cloth
step.

Shapes: ``SceneState.mpm`` is an ``mpm.State``; ``bodies[i]`` an
``articulated.ArticulatedState``; ``cloths[j]`` a ``cloth.ClothState``.
``SceneAction`` holds one entry per subsystem (see its docstring).
"""

from __future__ import annotations

from typing import Any, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from softmac_jax import articulated, cloth, contact, mpm, sdf
from softmac_jax.scan import Policy, checkpointed_scan
from softmac_jax.types import pytree_dataclass, static_field

POSE_MODES = ("hold", "advance")


@pytree_dataclass
class Scene:
    """Static structure and parameters of a coupled scene (build with :func:`build`).

    Attributes:
      mpm:            mpm.Model (its dt is the MPM substep).
      bodies:         tuple of articulated.ArticulatedModel (each with its geoms).
      body_contact:   per body, (d_hat [m], softness β [1/m]) of its MPM–geom
                      pairs (friction is each geom's ``params.geom_friction``).
      statics:        tuple of sdf.Collider that never move.
      static_states:  tuple of sdf.ColliderState of the static colliders.
      cloths:         tuple of cloth.ClothModel.
      contact:        contact.ContactConfig shared by every pair of the scene.
      substeps:       static, MPM substeps K per coupled step.
      pose_mode:      static, "hold" or "advance" (see the module docstring).
    """

    mpm: mpm.Model
    bodies: tuple = ()
    body_contact: tuple = ()
    statics: tuple = ()
    static_states: tuple = ()
    cloths: tuple = ()
    contact: Any = None
    substeps: int = static_field(default=1)
    pose_mode: str = static_field(default="hold")

    @property
    def dt(self):
        """() length of one coupled step [s]."""
        return self.mpm.dt * self.substeps

    @property
    def has_contact(self) -> bool:
        return bool(self.statics) or any(b.n_geom for b in self.bodies)


@pytree_dataclass
class SceneState:
    """State of every subsystem.

    Attributes:
      mpm:    mpm.State.
      bodies: tuple of articulated.ArticulatedState, one per articulated system.
      cloths: tuple of cloth.ClothState, one per cloth.
    """

    mpm: mpm.State
    bodies: tuple = ()
    cloths: tuple = ()


@pytree_dataclass
class SceneAction:
    """Action of one coupled step; None entries mean "no action".

    Attributes:
      mpm:     (n_groups, d) force on every particle of each MPM control group [N],
               held over the K substeps (the soft grippers), or None.
      bodies:  tuple, per articulated system: (n_u,) actuator controls or None.
      wrench:  tuple, per articulated system: (n_body, 6) world-frame wrench
               [force N, torque N·m about each link's COM] applied by the user
               (free-body wrench actions), or None.
      cloths:  tuple, per cloth: (n_attach, 3) attachment targets [m], or None.
    """

    mpm: Optional[jax.Array] = None
    bodies: tuple = ()
    wrench: tuple = ()
    cloths: tuple = ()


# ---------------------------------------------------------------------------
# Colliders of a scene
# ---------------------------------------------------------------------------


def colliders(scene: Scene) -> tuple:
    """Every collider of the scene, in contact order: statics, then each body's geoms."""
    out = tuple(scene.statics)
    for model, (d_hat, softness) in zip(scene.bodies, scene.body_contact):
        out = out + articulated.geom_colliders(model, d_hat, softness)
    return out


def collider_states(scene: Scene, state: SceneState) -> tuple:
    """``sdf.ColliderState`` of every collider (order of :func:`colliders`) at ``state``."""
    out = tuple(scene.static_states)
    for model, st in zip(scene.bodies, state.bodies):
        out = out + tuple(articulated.geom_states(model, st))
    return out


def _split_reactions(scene: Scene, reactions: tuple):
    """Per-body tuples of geom reactions from the flat reaction tuple."""
    k = len(scene.statics)
    per_body = []
    for model in scene.bodies:
        per_body.append(tuple(reactions[k:k + model.n_geom]))
        k += model.n_geom
    return per_body


def _advance_moving(scene: Scene, cstates: tuple) -> tuple:
    n_static = len(scene.statics)
    dt = scene.mpm.dt
    return cstates[:n_static] + tuple(sdf.advance(c, dt) for c in cstates[n_static:])


# ---------------------------------------------------------------------------
# F(s, a)
# ---------------------------------------------------------------------------


def _mpm_phase(scene: Scene, state: SceneState, action: SceneAction, remat: bool):
    """K MPM substeps with contact; returns (mpm state, averaged reactions)."""
    k = scene.substeps
    if not scene.has_contact:
        ms = mpm.rollout(scene.mpm, state.mpm, n_steps=k, actions=None if action.mpm is None else
                         jnp.broadcast_to(action.mpm, (k,) + jnp.shape(action.mpm)))[0]
        return ms, ()
    cols = colliders(scene)
    cst0 = collider_states(scene, state)

    def substep(carry, _):
        ms, cst, acc = carry
        ms, reactions = contact.step(scene.mpm, ms, cols, cst, scene.contact, action.mpm)
        acc = jax.tree.map(jnp.add, acc, tuple(reactions))
        if scene.pose_mode == "advance":
            cst = _advance_moving(scene, cst)
        return (ms, cst, acc), None

    if remat:
        substep = jax.checkpoint(substep)
    zeros = jax.tree.map(jnp.zeros_like, jax.eval_shape(
        lambda: tuple(contact.step(scene.mpm, state.mpm, cols, cst0, scene.contact, action.mpm)[1])))
    zeros = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), zeros)
    (ms, _, acc), _ = jax.lax.scan(substep, (state.mpm, cst0, zeros), None, length=k)
    return ms, jax.tree.map(lambda a: a / k, acc)


def _entry(seq, i):
    return seq[i] if i < len(seq) else None


def step(scene: Scene, state: SceneState, action: Optional[SceneAction] = None, *,
         remat_substeps: bool = False) -> SceneState:
    """One coupled step F(s, a) of length ``scene.dt`` (eqs. 7–8).

    Args:
      scene: the scene (:func:`build`).
      state: SceneState at time t.
      action: SceneAction of this step (None: no action anywhere).
      remat_substeps: rematerialise each MPM substep in the backward pass (less
        memory for large K).
    Returns:
      SceneState at t + K·dt_mpm.
    """
    action = SceneAction() if action is None else action
    ms, reactions = _mpm_phase(scene, state, action, remat_substeps)
    per_body = _split_reactions(scene, reactions) if scene.has_contact else [()] * len(scene.bodies)
    bodies = []
    for i, (model, st) in enumerate(zip(scene.bodies, state.bodies)):
        f_ext = articulated.geom_wrenches_to_f_ext(model, st, per_body[i]) if per_body[i] else None
        w = _entry(action.wrench, i)
        if w is not None:
            f_ext = w if f_ext is None else f_ext + w
        bodies.append(articulated.step(model, st, _entry(action.bodies, i), f_ext))
    cloths = [cloth.step(model, st, _entry(action.cloths, j))
              for j, (model, st) in enumerate(zip(scene.cloths, state.cloths))]
    return SceneState(mpm=ms, bodies=tuple(bodies), cloths=tuple(cloths))


def rollout(scene: Scene, state: SceneState, actions: Optional[SceneAction] = None,
            n_steps: Optional[int] = None, *, checkpoint: Policy = "none", observe=None):
    """``n_steps`` coupled steps through ``scan.checkpointed_scan``.

    Args:
      scene, state: as for :func:`step`.
      actions: SceneAction whose array leaves carry a leading (T,) axis, or None.
      n_steps: T (default: the leading axis of the actions).
      checkpoint: "none", "step", an int K or "sqrt" (see ``scan``).
      observe: optional ``f(state) -> pytree`` recorded after every step.
    Returns:
      (final SceneState, stacked observations or None).
    """
    leaves = jax.tree.leaves(actions)
    if n_steps is None:
        if not leaves:
            raise ValueError("rollout: give n_steps or actions")
        n_steps = int(leaves[0].shape[0])
    for a in leaves:
        if a.shape[0] != n_steps:
            raise ValueError(f"actions: every leaf needs a leading axis of {n_steps}, got shape {a.shape}")
    remat = checkpoint != "none"

    def body(s, a):
        s = step(scene, s, a, remat_substeps=remat)
        return s, (observe(s) if observe is not None else None)

    return checkpointed_scan(body, state, actions if leaves else None, n_steps, checkpoint)


# ---------------------------------------------------------------------------
# Building a scene (host side)
# ---------------------------------------------------------------------------


def _contact_config(c):
    if c is None:
        return contact.ContactConfig.create()
    if isinstance(c, str):
        return contact.ContactConfig.create(c)
    if isinstance(c, contact.ContactConfig):
        return c
    raise ValueError(f"contact: expected a model name ('grid', 'particle', 'forecast') or a "
                     f"ContactConfig, got {type(c).__name__}")


def _domain(model: mpm.Model):
    lo = np.asarray(model.origin, float)
    return lo, lo + model.dx * (np.asarray(model.n_grid, float) - 1)


def _check_dt(name: str, dt, mpm_dt: float, k: int):
    dt = float(dt)
    if abs(dt - k * mpm_dt) > 1e-6 * dt:
        raise ValueError(f"{name}: its time step {dt:g} s must be substeps x mpm dt = {k} x {mpm_dt:g} s")


def build(mpm_model: mpm.Model, mpm_state: Optional[mpm.State] = None, *,
          bodies: Sequence = (), body_states: Sequence = (), body_contact: Sequence = (),
          statics: Sequence = (), static_states: Sequence = (),
          cloths: Sequence = (), cloth_states: Sequence = (),
          contact_model=None, substeps: Optional[int] = None, pose_mode: str = "hold"):
    """Validate and assemble a coupled scene; returns ``(scene, initial SceneState)``.

    Args:
      mpm_model: the MPM model (its ``dt`` is the substep).
      mpm_state: initial MPM state (``mpm.init_state``).
      bodies: articulated models (with their geoms).
      body_states: their initial states (default ``articulated.init_state``).
      body_contact: per body, a dict with ``d_hat`` [m] and/or ``softness`` β
        [1/m] of its MPM–geom pairs (default ``sdf.DEFAULT_D_HAT``,
        ``sdf.DEFAULT_SOFTNESS``); friction is each geom's own
        (``params.geom_friction``, from the MJCF or the builder).
      statics: ``sdf.Collider`` of static colliders; static_states: their poses.
      cloths: cloth models; cloth_states: their initial states (default rest).
      contact_model: "grid", "particle", "forecast" or a ContactConfig (default
        forecast).
      substeps: MPM substeps per coupled step (default: the rigid/cloth time step
        over the MPM one; 1 for an MPM-only scene).
      pose_mode: "hold" or "advance".
    Raises:
      ValueError naming the offending argument: unknown contact model or pose
      mode, a time step that is not ``substeps`` MPM substeps, a geom or static
      collider outside the MPM domain, a cloth with no faces, mismatched counts.
    """
    if mpm_state is None:
        raise ValueError("mpm_state: give the initial MPM state (mpm.init_state)")
    if pose_mode not in POSE_MODES:
        raise ValueError(f"pose_mode: expected one of {POSE_MODES}, got {pose_mode!r}")
    config = _contact_config(contact_model)
    bodies, cloths, statics = tuple(bodies), tuple(cloths), tuple(statics)
    if (bodies or cloths) and mpm_model.dim != 3:
        raise ValueError(f"mpm_model.dim: articulated bodies and cloths need a 3D MPM model, got {mpm_model.dim}D")
    if len(static_states) != len(statics):
        raise ValueError(f"static_states: {len(static_states)} states for {len(statics)} static colliders")
    mpm_dt = float(mpm_model.dt)
    if substeps is None:
        dts = [float(b.params.dt) for b in bodies] + [float(c.dt) for c in cloths]
        substeps = max(1, int(round(dts[0] / mpm_dt))) if dts else 1
    if int(substeps) != substeps or substeps < 1:
        raise ValueError(f"substeps: must be an integer >= 1, got {substeps!r}")
    substeps = int(substeps)
    for i, b in enumerate(bodies):
        _check_dt(f"bodies[{i}]", b.params.dt, mpm_dt, substeps)
    for j, c in enumerate(cloths):
        if len(c.faces_t) == 0:
            raise ValueError(f"cloths[{j}]: the cloth has no faces")
        _check_dt(f"cloths[{j}]", c.dt, mpm_dt, substeps)
    body_states = tuple(body_states) or tuple(articulated.init_state(b) for b in bodies)
    if len(body_states) != len(bodies):
        raise ValueError(f"body_states: {len(body_states)} states for {len(bodies)} bodies")
    cloth_states = tuple(cloth_states) or tuple(cloth.init_state(c) for c in cloths)
    if len(cloth_states) != len(cloths):
        raise ValueError(f"cloth_states: {len(cloth_states)} states for {len(cloths)} cloths")
    body_contact = tuple(body_contact) or ({},) * len(bodies)
    if len(body_contact) != len(bodies):
        raise ValueError(f"body_contact: {len(body_contact)} entries for {len(bodies)} bodies")
    pairs = []
    for i, bc in enumerate(body_contact):
        unknown = set(bc) - {"d_hat", "softness"}
        if unknown:
            raise ValueError(f"body_contact[{i}]: unknown keys {sorted(unknown)} (use d_hat, softness)")
        d_hat, softness = bc.get("d_hat", sdf.DEFAULT_D_HAT), bc.get("softness", sdf.DEFAULT_SOFTNESS)
        for name, v in (("d_hat", d_hat), ("softness", softness)):
            if not np.isfinite(float(v)) or float(v) < 0:
                raise ValueError(f"body_contact[{i}].{name}: must be finite and >= 0, got {v!r}")
        dtype = bodies[i].dtype
        pairs.append((jnp.asarray(d_hat, dtype), jnp.asarray(softness, dtype)))
    lo, hi = _domain(mpm_model)
    for i, (b, st) in enumerate(zip(bodies, body_states)):
        for g, cs in enumerate(articulated.geom_states(b, st)):
            if isinstance(b.geom_shape[g], sdf.HalfSpace):
                continue
            p = np.asarray(cs.position, float)
            if np.any(p < lo) or np.any(p > hi):
                raise ValueError(f"bodies[{i}]: geom {g} at {p.round(4).tolist()} lies outside the MPM "
                                 f"domain [{lo.tolist()}, {hi.tolist()}]")
    for s, cs in enumerate(static_states):
        if isinstance(statics[s].shape, sdf.HalfSpace):
            continue
        p = np.asarray(cs.position, float)
        if p.shape != lo.shape or np.any(p < lo) or np.any(p > hi):
            raise ValueError(f"static_states[{s}]: collider at {p.tolist()} lies outside the MPM domain")
    scene = Scene(mpm=mpm_model, bodies=bodies, body_contact=tuple(pairs), statics=statics,
                  static_states=tuple(static_states), cloths=cloths, contact=config,
                  substeps=substeps, pose_mode=pose_mode)
    return scene, SceneState(mpm=mpm_state, bodies=body_states, cloths=cloth_states)
