"""The coupled system F(s, a): MPM soft bodies, articulated rigid bodies, cloth.

One coupled step (SoftMAC eqs. 7–8) of length ``K · mpm.dt``::

    s_M', F = F'_M(s_M, s_D)          K MPM substeps, manipulators as moving boundaries
    s_D'    = F'_D(s_D, a_D, F)       one articulated / cloth step with that load

1. the manipulators' collider states are read from their current states (every
   rigid link's collision geoms; static colliders keep theirs);
2. ``K`` MPM substeps with contact (``contact.step``); the reactions of the
   colliders are **averaged over the K substeps** (the mean force and the mean
   torque, each about the collider's reference point);
3. each articulated system takes one ``articulated.step`` with its action, the
   user's wrench and the averaged reactions moved to its links' centres of mass
   (``articulated.geom_wrenches_to_f_ext``); each cloth one ``cloth.step``, a
   contacting cloth with its averaged vertex reactions as ``f_ext``.

Rigid–rigid contact (``build(..., body_pairs=...)``, ``rigid_contact.BodyPair`` per
pair): once per coupled step, from the same start-of-step link states as item 1,
each pair's penalty wrenches (``rigid_contact.pair_wrenches``: a's sampled geoms
against b's geom SDF, normal penalty, approach damping, regularised Coulomb
friction; equal and opposite) are added to the two systems' ``f_ext`` of item 3.
The load is explicit in the articulated step (stability bounds in
``rigid_contact``).  ``SceneParams.body_pairs`` carries each pair's stiffness,
damping and friction.

Within the K substeps the manipulators are either held at their start-of-step pose
(``pose_mode="hold"``, what the SoftMAC reference code does) or advanced
kinematically from their start-of-step velocities (``pose_mode="advance"``,
``sdf.advance``: p += v dt, q = exp(ω dt) ⊗ q).  The collider velocities are the
start-of-step ones in both modes, and every substep's torque is taken about the
collider's start-of-step reference point (the point
``articulated.geom_wrenches_to_f_ext`` expects): with the semi-implicit rigid step,
linear momentum and angular momentum about any fixed axis then balance exactly
between particles and bodies in both modes.

``jax.vjp`` / ``jax.grad`` of :func:`rollout` give the coupled gradients of eqs.
9–11: there is no hand-written chain rule between the engines, no gradient
scaling, and the torque is kept whole (the reference code applies one force at
one point and drops the torque component parallel to it).

Cloth contact (``build(..., cloth_contact=...)``, :class:`ClothContact` per cloth):
each contacting cloth is a ``cloth_collider.ClothCollider`` (a traced mesh,
``tracing``) appended after the rigid colliders.  Within a step it is held at its
start-of-step positions and velocities; after every substep its penetration state
is traced (``cloth_collider.substep_update``); its reaction, (n_vertices, 3) vertex
forces [N] averaged over the K substeps, is the cloth's ``f_ext`` (no other load is
added to it); after the cloth step the tracing follows the moved mesh
(``cloth_collider.after_cloth_step``).  ``SceneState.cloth_contact`` carries the
tracing states; ``cloth_collider.crossed`` / ``flags`` read them.

What a scene does not have is skipped at trace time (Python ``if`` on static
structure): no articulated geom, no static collider and no contacting cloth means
no contact pass (plain ``mpm.step`` substeps); no cloth contact means no tracing
code; no cloth means no cloth code; no body pair means no rigid–rigid contact
code; a single material is ``mpm``'s own business.

Actions (:class:`SceneAction`, one entry per kind, None: none):

* ``mpm``:     (n_groups, d) force [N] on every particle of each MPM control group,
               applied in each of the K substeps (the soft grippers);
* ``bodies``:  per articulated system, (n_u,) actuator controls (motor torques or
               forces, servo targets);
* ``wrench``:  per articulated system, (n_body, 6) world-frame wrench
               [force N, torque N·m about each link's COM] (free-body actions);
* ``cloths``:  per cloth, (n_attach, 3) attachment targets at t + dt [m].

Piecewise-constant actions over segments are built by :func:`hold_actions`.

Friction is single-sourced: a link geom's μ is ``ArticulatedParams.geom_friction``
(from the MJCF or the builder), a static collider's is its ``sdf.Collider.friction``.
The scene stores only the per-body contact threshold d̂ and softness β
(:class:`BodyContact`); the contact model and its stiffness / α are the scene's one
``contact.ContactConfig``.  A contacting cloth's μ, d̂ and β are its collider's
(:class:`ClothContactParams`).  :func:`get_params` / :func:`apply_params` cover
every one of these numbers (:class:`SceneParams`).

Torque reference points: contact reactions are about each collider's
``ColliderState.position`` (a geom's world origin), ``SceneAction.wrench`` and
``articulated.step``'s f_ext about each link's COM; the one conversion is
``articulated.geom_wrenches_to_f_ext``.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from softmac_jax import articulated, cloth, contact, mpm, rigid_contact, sdf
from softmac_jax import cloth_collider as cloth_col
from softmac_jax import mesh as mesh_lib
from softmac_jax import tracing
from softmac_jax.scan import Policy, checkpointed_scan
from softmac_jax.types import pytree_dataclass, static_field

#: Manipulator poses within one coupled step (see the module docstring).
POSE_MODES = ("hold", "advance")
#: The default pose mode: the one closer to the K = 1 reference on the door and
#: pour scenes (benchmarks/coupled.py; figures in docs/coupled.md).
DEFAULT_POSE_MODE = "advance"


# ---------------------------------------------------------------------------
# Containers
# ---------------------------------------------------------------------------


@pytree_dataclass
class BodyContact:
    """Contact parameters of one articulated system's geoms against MPM.

    Attributes:
      d_hat:     () contact threshold d̂ [m]
      softness:  () β [1/m] of the blend s = min(exp(−β d), 1)
    """

    d_hat: jax.Array
    softness: jax.Array


@dataclasses.dataclass(frozen=True)
class ClothContact:
    """Host-side spec of one cloth's two-way contact with the MPM particles.

    Attributes:
      friction:      Coulomb coefficient μ (ignored when sticky).
      d_hat:         contact threshold d̂ [m], 0 < d_hat < search_radius.
      softness:      β [1/m] of the blend s = min(exp(−β d), 1) (0: s = 1).
      sticky:        the sticky law (the taco; ``cloth_collider``).
      traced:        use the traced penetration state (False: unsigned distance,
                     the "without tracing" baseline).
      search_radius: tracing search radius r [m]; None: ``d_hat + 2 dx`` of the
                     MPM grid (room for one update's particle or cloth motion).
    """

    friction: float = 0.0
    d_hat: float = sdf.DEFAULT_D_HAT
    softness: float = 0.0
    sticky: bool = False
    traced: bool = True
    search_radius: Optional[float] = None


@pytree_dataclass
class ClothContactParams:
    """Differentiable parameters of one cloth's MPM contact.

    Attributes:
      friction:  () μ (``cloth_collider.STICKY_FRICTION`` for a sticky cloth).
      d_hat:     () contact threshold d̂ [m].
      softness:  () β [1/m].
    """

    friction: jax.Array
    d_hat: jax.Array
    softness: jax.Array


@pytree_dataclass
class Scene:
    """Static structure and parameters of a coupled scene (build with :func:`build`).

    Attributes:
      mpm:            mpm.Model (its dt is the MPM substep).
      bodies:         tuple of articulated.ArticulatedModel, each with its geoms.
      body_contact:   tuple of :class:`BodyContact`, one per articulated system
                      (friction: each geom's ``params.geom_friction``).
      statics:        tuple of sdf.Collider that never move.
      static_states:  tuple of sdf.ColliderState of the static colliders.
      cloths:         tuple of cloth.ClothModel.
      cloth_colliders: tuple, per cloth: its ``cloth_collider.ClothCollider``
                      against the MPM particles, or None (no contact).
      contact:        contact.ContactConfig of every MPM–collider pair.
      substeps:       static, MPM substeps K per coupled step.
      pose_mode:      static, "hold" or "advance" (see the module docstring).
      body_pairs:     tuple of ``rigid_contact.PairModel`` (rigid–rigid contact).
    """

    mpm: mpm.Model
    bodies: tuple = ()
    body_contact: tuple = ()
    statics: tuple = ()
    static_states: tuple = ()
    cloths: tuple = ()
    cloth_colliders: tuple = ()
    contact: Any = None
    substeps: int = static_field(default=1)
    pose_mode: str = static_field(default=DEFAULT_POSE_MODE)
    body_pairs: tuple = ()

    @property
    def dt(self):
        """() length of one coupled step [s]."""
        return self.mpm.dt * self.substeps

    @property
    def has_contact(self) -> bool:
        """Whether the MPM substeps run a contact pass (static structure)."""
        return bool(self.statics) or any(b.n_geom for b in self.bodies) or bool(self.contacting_cloths)

    @property
    def contacting_cloths(self) -> tuple:
        """Indices of the cloths in contact with the particles (static structure)."""
        return tuple(j for j, c in enumerate(self.cloth_colliders) if c is not None)


@pytree_dataclass
class SceneState:
    """State of every subsystem.

    Attributes:
      mpm:    mpm.State.
      bodies: tuple of articulated.ArticulatedState, one per articulated system.
      cloths: tuple of cloth.ClothState, one per cloth.
      cloth_contact: tuple of ``cloth_collider.ClothContactState``, one per
              contacting cloth (order of ``Scene.contacting_cloths``): the
              tracing state and the cloth held during the substeps.
    """

    mpm: mpm.State
    bodies: tuple = ()
    cloths: tuple = ()
    cloth_contact: tuple = ()


@pytree_dataclass
class SceneAction:
    """Action of one coupled step (leading (T,) axis on every leaf in a rollout).

    Attributes:
      mpm:     (n_groups, d) force [N] on every particle of each MPM control
               group, applied in every substep, or None.
      bodies:  tuple, per articulated system: (n_u,) actuator controls or None.
      wrench:  tuple, per articulated system: (n_body, 6) world-frame wrench
               [force N, torque N·m about each link's COM], or None.
      cloths:  tuple, per cloth: (n_attach, 3) attachment targets [m], or None.

    Tuples may be shorter than the scene's systems (missing entries: None).
    """

    mpm: Optional[jax.Array] = None
    bodies: tuple = ()
    wrench: tuple = ()
    cloths: tuple = ()


@pytree_dataclass
class SceneParams:
    """Every differentiable parameter of a scene (arrays only).

    Attributes:
      mpm:           mpm.Params (materials, dt, gravity, particle volumes, wall friction).
      bodies:        tuple of articulated.ArticulatedParams (incl. geom friction).
      body_contact:  tuple of :class:`BodyContact` (d̂, β per articulated system).
      contact:       contact.Params of the static colliders (friction, d̂, β per
                     static collider) and the config (penalty stiffness, α).
      cloths:        tuple of cloth.ClothParams.
      cloth_contact: tuple of :class:`ClothContactParams`, one per contacting cloth.
      body_pairs:    tuple of ``rigid_contact.PairParams`` (stiffness, damping,
                     friction), one per rigid–rigid pair.
    """

    mpm: Any
    bodies: tuple = ()
    body_contact: tuple = ()
    contact: Any = None
    cloths: tuple = ()
    cloth_contact: tuple = ()
    body_pairs: tuple = ()


# ---------------------------------------------------------------------------
# Colliders of a scene
# ---------------------------------------------------------------------------


def colliders(scene: Scene) -> tuple:
    """Every collider of the scene, in contact order: statics, then each body's geoms."""
    out = tuple(scene.statics)
    for model, bc in zip(scene.bodies, scene.body_contact):
        out = out + articulated.geom_colliders(model, bc.d_hat, bc.softness)
    return out


def collider_states(scene: Scene, links: Sequence[articulated.LinkStates]) -> tuple:
    """``sdf.ColliderState`` of every collider (order of :func:`colliders`).

    Args:
      links: per articulated system, its ``articulated.link_states``.
    """
    out = tuple(scene.static_states)
    for model, ls in zip(scene.bodies, links):
        out = out + tuple(articulated.geom_states(model, ls))
    return out


def _cloth_colliders(scene: Scene, state: SceneState) -> tuple:
    """(colliders, states) of the contacting cloths, appended after the rigid ones.

    Each state holds its cloth at the start-of-step positions and velocities of
    ``state.cloths`` (the values ``after_cloth_step`` stored; read here so that the
    gradient w.r.t. a cloth state flows through the cloth state).
    """
    js = scene.contacting_cloths
    cols = tuple(scene.cloth_colliders[j] for j in js)
    cst = tuple(cs.replace(x=state.cloths[j].x, v=state.cloths[j].v) for j, cs in zip(js, state.cloth_contact))
    return cols, cst


def _split_reactions(scene: Scene, reactions: tuple):
    """(per-body tuples of geom reactions, per-cloth f_ext or None) from the flat tuple."""
    k, per_body = len(scene.statics), []
    for model in scene.bodies:
        per_body.append(tuple(reactions[k:k + model.n_geom]))
        k += model.n_geom
    per_cloth = [None] * len(scene.cloths)
    for i, j in enumerate(scene.contacting_cloths):
        per_cloth[j] = reactions[k + i]
    return per_body, per_cloth


# ---------------------------------------------------------------------------
# F(s, a)
# ---------------------------------------------------------------------------


def _mpm_only(scene: Scene, ms: mpm.State, force) -> mpm.State:
    if scene.substeps == 1:
        return mpm.step(scene.mpm, ms, force)
    return jax.lax.fori_loop(0, scene.substeps, lambda _, s: mpm.step(scene.mpm, s, force), ms)


def _mpm_phase(scene: Scene, state: SceneState, links, force, remat: bool):
    """K MPM substeps with contact: (mpm state, reactions averaged over the
    substeps, the contacting cloths' collider states after the substeps)."""
    rigid = colliders(scene)
    cloth_cols, cloth_cst = _cloth_colliders(scene, state)
    cols, cst0 = rigid + cloth_cols, collider_states(scene, links) + cloth_cst
    ms = state.mpm
    n_static, n_rigid, dt = len(scene.statics), len(rigid), scene.mpm.dt

    def substep(carry, _):
        ms, cst, acc = carry
        new, reactions = contact.step(scene.mpm, ms, cols, cst, scene.contact, force)
        reactions = tuple(reactions)
        if scene.pose_mode == "advance":
            # torque about the start-of-step reference point: tau_0 = tau_k + (p_k - p_0) x F
            reactions = reactions[:n_static] + tuple(
                r.at[3:].add(jnp.cross(c.position - c0.position, r[:3]))
                for r, c, c0 in zip(reactions[n_static:n_rigid], cst[n_static:n_rigid], cst0[n_static:n_rigid])
            ) + reactions[n_rigid:]
            cst = cst[:n_static] + tuple(sdf.advance(c, dt) for c in cst[n_static:n_rigid]) + cst[n_rigid:]
        if cloth_cols:  # the particles moved: trace z (the cloth is held)
            cst = cst[:n_rigid] + tuple(cloth_col.substep_update(c, cs, ms.x, new.x, new.v)
                                        for c, cs in zip(cloth_cols, cst[n_rigid:]))
        acc = jax.tree.map(jnp.add, acc, reactions)
        return (new, cst, acc), None

    if remat:
        substep = jax.checkpoint(substep)
    shapes = jax.eval_shape(lambda: contact.step(scene.mpm, ms, cols, cst0, scene.contact, force)[1])
    zeros = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), tuple(shapes))
    (ms, cst, acc), _ = jax.lax.scan(substep, (ms, cst0, zeros), None, length=scene.substeps)
    return ms, jax.tree.map(lambda a: a / scene.substeps, acc), tuple(cst[n_rigid:])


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
        memory for large K, one more forward pass).
    Returns:
      SceneState at t + K·dt_mpm.
    Raises:
      ValueError: an action of the wrong shape or for a system the scene lacks.
    """
    action = SceneAction() if action is None else action
    _check_action(scene, action)
    links = tuple(articulated.link_states(m, s) for m, s in zip(scene.bodies, state.bodies))
    per_pair = rigid_contact.scene_wrenches(scene.body_pairs, scene.bodies, links) if scene.body_pairs else ()
    ccs = ()
    if scene.has_contact:
        ms, reactions, ccs = _mpm_phase(scene, state, links, action.mpm, remat_substeps)
        per_body, per_cloth = _split_reactions(scene, reactions)
    else:
        ms = _mpm_only(scene, state.mpm, action.mpm)
        per_body, per_cloth = [()] * len(scene.bodies), [None] * len(scene.cloths)
    bodies = []
    for i, (model, st) in enumerate(zip(scene.bodies, state.bodies)):
        f_ext = articulated.geom_wrenches_to_f_ext(model, links[i], per_body[i]) if per_body[i] else None
        w = _entry(action.wrench, i)
        if w is not None:
            f_ext = w if f_ext is None else f_ext + w
        w = _entry(per_pair, i)
        if w is not None:
            f_ext = w if f_ext is None else f_ext + w
        bodies.append(articulated.step(model, st, _entry(action.bodies, i), f_ext))
    cloths = tuple(cloth.step(model, st, _entry(action.cloths, j), per_cloth[j])
                   for j, (model, st) in enumerate(zip(scene.cloths, state.cloths)))
    # the mesh moved: grid rebuilt, z traced, the new cloth held for the next substeps
    ccs = tuple(cloth_col.after_cloth_step(scene.cloth_colliders[j], cs, cloths[j].x, cloths[j].v, ms.x)
                for j, cs in zip(scene.contacting_cloths, ccs))
    return SceneState(mpm=ms, bodies=tuple(bodies), cloths=cloths, cloth_contact=ccs)


def _check_action(scene: Scene, action: SceneAction) -> None:
    """Static shape checks of one step's action (clear errors at trace time)."""
    if not isinstance(action, SceneAction):
        raise TypeError(f"action: expected a SceneAction, got {type(action).__name__}")
    for name, seq, n in (("bodies", action.bodies, len(scene.bodies)), ("wrench", action.wrench, len(scene.bodies)),
                         ("cloths", action.cloths, len(scene.cloths))):
        if len(seq) > n:
            raise ValueError(f"action.{name}: {len(seq)} entries for {n} systems of the scene")
    if action.mpm is not None:
        if scene.mpm.n_groups == 0:
            raise ValueError("action.mpm: the MPM model has no control groups (make_model n_groups=0)")
        want = (scene.mpm.n_groups, scene.mpm.dim)
        if jnp.shape(action.mpm) != want:
            raise ValueError(f"action.mpm: expected shape {want} (n_groups, dim), got {jnp.shape(action.mpm)}")
    for i, w in enumerate(action.wrench):
        if w is not None and jnp.shape(w) != (scene.bodies[i].n_body, 6):
            raise ValueError(f"action.wrench[{i}]: expected shape ({scene.bodies[i].n_body}, 6), got {jnp.shape(w)}")
    for i, u in enumerate(action.bodies):
        if u is not None and jnp.shape(u) != (scene.bodies[i].n_u,):
            raise ValueError(f"action.bodies[{i}]: expected shape ({scene.bodies[i].n_u},) (n_u), got {jnp.shape(u)}")
    for j, a in enumerate(action.cloths):
        if a is not None and jnp.shape(a) != (scene.cloths[j].n_attach, 3):
            raise ValueError(f"action.cloths[{j}]: expected shape ({scene.cloths[j].n_attach}, 3), got {jnp.shape(a)}")


def rollout(scene: Scene, state: SceneState, actions: Optional[SceneAction] = None,
            n_steps: Optional[int] = None, *, checkpoint: Policy = "none", observe=None):
    """``n_steps`` coupled steps through ``scan.checkpointed_scan``.

    Args:
      scene, state: as for :func:`step`.
      actions: SceneAction whose array leaves carry a leading (T,) axis, or None.
      n_steps: T (default: the leading axis of the actions).
      checkpoint: "none", "step", an int K or "sqrt" (see ``scan``); with any
        policy but "none" and K > 1 substeps, each MPM substep is also
        rematerialised.
      observe: optional ``f(state) -> pytree`` recorded after every step.
    Returns:
      (final SceneState, observations stacked with a leading (T,) axis, or None).
    Raises:
      ValueError: neither actions nor n_steps, or leaves of different lengths.
    """
    leaves = jax.tree.leaves(actions)
    if n_steps is None:
        if not leaves:
            raise ValueError("rollout: give n_steps or actions")
        n_steps = int(leaves[0].shape[0])
    for a in leaves:
        if jnp.ndim(a) == 0 or a.shape[0] != n_steps:
            raise ValueError(f"actions: every leaf needs a leading axis of {n_steps}, got shape {jnp.shape(a)}")
    remat = checkpoint != "none" and scene.substeps > 1

    def body(s, a):
        s = step(scene, s, a, remat_substeps=remat)
        return s, (observe(s) if observe is not None else None)

    return checkpointed_scan(body, state, actions if leaves else None, n_steps, checkpoint)


def hold_actions(segments: SceneAction, steps_per_segment: int) -> SceneAction:
    """Piecewise-constant actions: each of S segment values held for ``steps_per_segment`` steps.

    Args:
      segments: SceneAction whose leaves have a leading (S,) axis (the
        optimisation variables, e.g. the reference's 150 segments x 20 steps).
      steps_per_segment: steps per segment (static).
    Returns:
      SceneAction with leading (S · steps_per_segment,) axes, for :func:`rollout`
      (differentiable: the gradient of a segment is the sum over its steps).
    """
    n = int(steps_per_segment)
    if n < 1:
        raise ValueError(f"steps_per_segment: must be >= 1, got {steps_per_segment!r}")
    return jax.tree.map(lambda a: jnp.repeat(a, n, axis=0), segments)


# ---------------------------------------------------------------------------
# Parameters
# ---------------------------------------------------------------------------


def get_params(scene: Scene) -> SceneParams:
    """Every differentiable parameter of ``scene`` as one :class:`SceneParams`."""
    return SceneParams(mpm=mpm.get_params(scene.mpm),
                       bodies=tuple(articulated.get_params(b) for b in scene.bodies),
                       body_contact=tuple(scene.body_contact),
                       contact=contact.get_params(scene.statics, scene.contact),
                       cloths=tuple(cloth.get_params(c) for c in scene.cloths),
                       cloth_contact=tuple(ClothContactParams(friction=c.friction, d_hat=c.d_hat, softness=c.softness)
                                           for c in scene.cloth_colliders if c is not None),
                       body_pairs=tuple(rigid_contact.get_params(p) for p in scene.body_pairs))


def apply_params(scene: Scene, params: SceneParams) -> Scene:
    """``scene`` with the values of ``params`` (from :func:`get_params`).

    Raises:
      TypeError: ``params`` is not a SceneParams.  ValueError naming the field
      whose count or shape does not match (through each engine's apply_params).
    """
    if not isinstance(params, SceneParams):
        raise TypeError(f"params: expected scene.SceneParams (see scene.get_params), got {type(params).__name__}")
    for name, got, want in (("bodies", params.bodies, scene.bodies), ("body_contact", params.body_contact, scene.bodies),
                            ("cloths", params.cloths, scene.cloths),
                            ("cloth_contact", params.cloth_contact, scene.contacting_cloths),
                            ("body_pairs", params.body_pairs, scene.body_pairs)):
        if len(got) != len(want):
            raise ValueError(f"params.{name}: {len(got)} entries for {len(want)} systems")
    contacts = []
    for i, (new, old) in enumerate(zip(params.body_contact, scene.body_contact)):
        vals = {}
        for f in ("d_hat", "softness"):
            v = jnp.asarray(getattr(new, f))
            if v.shape != ():
                raise ValueError(f"params.body_contact[{i}].{f}: expected shape (), got {v.shape}")
            vals[f] = v.astype(jnp.asarray(getattr(old, f)).dtype)
        contacts.append(BodyContact(**vals))
    cloth_cols = list(scene.cloth_colliders)
    for i, (j, new) in enumerate(zip(scene.contacting_cloths, params.cloth_contact)):
        old, vals = cloth_cols[j], {}
        for f in ("friction", "d_hat", "softness"):
            v = jnp.asarray(getattr(new, f))
            if v.shape != ():
                raise ValueError(f"params.cloth_contact[{i}].{f}: expected shape (), got {v.shape}")
            vals[f] = v.astype(getattr(old, f).dtype)
        cloth_cols[j] = old.replace(**vals)
    statics, config = contact.apply_params(scene.statics, scene.contact, params.contact)
    return scene.replace(
        mpm=mpm.apply_params(scene.mpm, params.mpm),
        bodies=tuple(articulated.apply_params(b, p) for b, p in zip(scene.bodies, params.bodies)),
        body_contact=tuple(contacts), statics=tuple(statics), contact=config,
        cloths=tuple(cloth.apply_params(c, p) for c, p in zip(scene.cloths, params.cloths)),
        cloth_colliders=tuple(cloth_cols),
        body_pairs=tuple(rigid_contact.apply_params(p, q, f"params.body_pairs[{i}]")
                         for i, (p, q) in enumerate(zip(scene.body_pairs, params.body_pairs))))


# ---------------------------------------------------------------------------
# Building a scene (host side)
# ---------------------------------------------------------------------------


def _contact_config(c):
    if c is None:
        return contact.ContactConfig.create()
    if isinstance(c, str):
        try:
            return contact.ContactConfig.create(c)
        except ValueError as e:
            raise ValueError(f"contact_model: {e}") from None
    if isinstance(c, contact.ContactConfig):
        return c
    raise ValueError(f"contact_model: expected a model name ('grid', 'particle', 'forecast') or a "
                     f"contact.ContactConfig, got {type(c).__name__}")


def _check_dt(name: str, dt, mpm_dt: float, k: int):
    dt = float(dt)
    if abs(dt - k * mpm_dt) > 1e-6 * dt:
        raise ValueError(f"{name}: its time step {dt:g} s must be substeps x mpm dt = {k} x {mpm_dt:g} s "
                         f"= {k * mpm_dt:g} s")


@jax.jit
def _nearest_distances(cols: tuple, cstates: tuple, x: jax.Array) -> jax.Array:
    """(n_col,) smallest signed distance of each collider over the points x (host-side check)."""
    return jnp.stack([jnp.min(sdf.collider_sdf(c, cs, x)[0]) for c, cs in zip(cols, cstates)])


_geom_states = jax.jit(articulated.geom_states)


def _check_inside(what: Sequence[str], model: mpm.Model, cols: tuple, cstates: tuple):
    """Every collider must come within one cell of some MPM node: else it never touches a particle."""
    if not cols:
        return
    dmin = np.asarray(_nearest_distances(tuple(cols), tuple(cstates), mpm.node_position(model, model.dt.dtype)))
    for name, d, cs in zip(what, dmin, cstates):
        if not d <= model.dx:
            lo = np.asarray(model.origin, float)
            hi = lo + model.dx * (np.asarray(model.n_grid, float) - 1)
            p = np.asarray(cs.position, float).round(4).tolist()
            raise ValueError(f"{name}: lies outside the MPM domain [{lo.tolist()}, {hi.tolist()}] (reference point "
                             f"{p}, nearest grid node {d:.4g} m away); check its pose and the y-up convention")


def _body_contact(i: int, bc, dtype) -> BodyContact:
    if isinstance(bc, BodyContact):
        bc = dict(d_hat=bc.d_hat, softness=bc.softness)
    if not isinstance(bc, dict):
        raise ValueError(f"body_contact[{i}]: expected a dict (d_hat, softness) or BodyContact, got {type(bc).__name__}")
    unknown = set(bc) - {"d_hat", "softness"}
    if unknown:
        raise ValueError(f"body_contact[{i}]: unknown keys {sorted(unknown)} (use d_hat, softness; friction is "
                         f"each geom's own, ArticulatedParams.geom_friction)")
    vals = dict(d_hat=bc.get("d_hat", sdf.DEFAULT_D_HAT), softness=bc.get("softness", sdf.DEFAULT_SOFTNESS))
    for name, v in vals.items():
        if not np.isfinite(float(v)) or float(v) < 0:
            raise ValueError(f"body_contact[{i}].{name}: must be finite and >= 0, got {v!r}")
    return BodyContact(**{k: jnp.asarray(v, dtype) for k, v in vals.items()})


_CLOTH_CONTACT_KEYS = tuple(f.name for f in dataclasses.fields(ClothContact))


def _cloth_contact_spec(j: int, spec) -> Optional[ClothContact]:
    """The validated ClothContact of cloths[j] (None: no contact)."""
    if spec is None:
        return None
    name = f"cloth_contact[{j}]"
    if isinstance(spec, dict):
        unknown = set(spec) - set(_CLOTH_CONTACT_KEYS)
        if unknown:
            raise ValueError(f"{name}: unknown keys {sorted(unknown)} (use {', '.join(_CLOTH_CONTACT_KEYS)})")
        spec = ClothContact(**spec)
    if not isinstance(spec, ClothContact):
        raise ValueError(f"{name}: expected a scene.ClothContact, a dict or None, got {type(spec).__name__}")
    for f in ("friction", "d_hat", "softness"):
        v = getattr(spec, f)
        if isinstance(v, bool) or not isinstance(v, (int, float, np.floating, np.integer)) or not np.isfinite(v):
            raise ValueError(f"{name}.{f}: must be a finite number, got {v!r}")
    if spec.friction < 0 or spec.softness < 0:
        raise ValueError(f"{name}: friction and softness must be >= 0, got {spec.friction!r}, {spec.softness!r}")
    if not spec.d_hat > 0:
        raise ValueError(f"{name}.d_hat: must be > 0, got {spec.d_hat!r}")
    r = spec.search_radius
    if r is not None and not (np.isfinite(float(r)) and float(r) > spec.d_hat):
        raise ValueError(f"{name}.search_radius: must be > d_hat = {spec.d_hat:g} m, got {r!r}")
    return spec


def _cloth_collider(j: int, spec: ClothContact, cm, mpm_model: mpm.Model, dtype):
    """(host) The tracing model and ClothCollider of cloths[j] against the particles."""
    r = spec.d_hat + 2.0 * float(mpm_model.dx) if spec.search_radius is None else float(spec.search_radius)
    rest = mesh_lib.ClothMesh(np.asarray(cm.rest_x, np.float64), np.asarray(cm.faces, np.int64))
    tm = tracing.build(rest, mpm_model.n_particles, search_radius=r)
    try:
        return cloth_col.create(tm, mpm_model, friction=spec.friction, d_hat=spec.d_hat, softness=spec.softness,
                                sticky=spec.sticky, traced=spec.traced, dtype=dtype)
    except ValueError as e:
        raise ValueError(f"cloth_contact[{j}]: {e}") from None


def build(mpm_model: mpm.Model, mpm_state: Optional[mpm.State] = None, *,
          bodies: Sequence = (), body_states: Sequence = (), body_contact: Sequence = (),
          statics: Sequence = (), static_states: Sequence = (),
          cloths: Sequence = (), cloth_states: Sequence = (), cloth_contact=(),
          contact_model=None, substeps: Optional[int] = None, pose_mode: str = DEFAULT_POSE_MODE,
          body_pairs: Sequence = ()):
    """Validate and assemble a coupled scene; returns ``(scene, initial SceneState)``.

    Args:
      mpm_model: the MPM model (its ``dt`` is the substep; ``mpm.make_model``
        already checked the CFL bound of its fastest material).
      mpm_state: initial MPM state (``mpm.init_state``); default: the model's
        particles at rest is not known here, so it is required.
      bodies: articulated models (with their geoms), 3D scenes only.
      body_states: their initial states (default ``articulated.init_state``).
      body_contact: per body, a dict with ``d_hat`` [m] and/or ``softness`` β
        [1/m] of its MPM–geom pairs (default ``sdf.DEFAULT_D_HAT``,
        ``sdf.DEFAULT_SOFTNESS``); friction is each geom's own
        (``params.geom_friction``, from the MJCF or the builder).
      statics: static colliders (``sdf.Collider``: shape, friction, d̂, β);
        static_states: their ``sdf.ColliderState`` poses.
      cloths: cloth models; cloth_states: their initial states (default rest).
      cloth_contact: per cloth, a :class:`ClothContact`, a dict of its fields or
        None (that cloth does not touch the particles); one spec or dict alone
        applies to every cloth; empty (default): no cloth contact.  Each
        contacting cloth gets a tracing model (``tracing.build`` on its rest
        mesh) and a ``cloth_collider.ClothCollider``, and its initial
        ``ClothContactState`` (z = 0: every particle on its legal side).
      contact_model: "grid", "particle", "forecast" or a ContactConfig (default
        forecast), one for every pair of the scene.
      substeps: MPM substeps K per coupled step (default: the rigid/cloth time
        step over the MPM one; 1 for an MPM-only scene).
      pose_mode: "hold" or "advance" (default :data:`DEFAULT_POSE_MODE`).
      body_pairs: ``rigid_contact.BodyPair`` specs of rigid–rigid contact between
        the articulated systems (3D scenes; indices into ``bodies``).
    Raises:
      ValueError naming the offending argument: unknown contact model or pose
      mode; a body or cloth time step that is not ``substeps`` MPM substeps; a
      bad ``cloth_contact`` entry (unknown key, negative value, search radius not
      above d̂, a sharded MPM model); a
      geom or static collider that comes nowhere near the MPM domain; a cloth
      with no faces; dtypes that differ from the MPM model's; mismatched counts
      or shapes; a bad ``body_pairs`` entry (``body_pairs[i].<field>``: a == b,
      an index out of range, a geom that cannot be sampled, a negative
      stiffness, damping or friction, slip_velocity <= 0, points_per_geom < 1, a
      2D scene).  TypeError for a static collider contact cannot use.
    """
    if mpm_state is None:
        raise ValueError("mpm_state: give the initial MPM state (mpm.init_state)")
    if jnp.shape(mpm_state.x) != (mpm_model.n_particles, mpm_model.dim):
        raise ValueError(f"mpm_state.x: expected shape {(mpm_model.n_particles, mpm_model.dim)}, "
                         f"got {jnp.shape(mpm_state.x)}")
    if pose_mode not in POSE_MODES:
        raise ValueError(f"pose_mode: expected one of {POSE_MODES}, got {pose_mode!r}")
    config = _contact_config(contact_model)
    bodies, cloths, statics = tuple(bodies), tuple(cloths), tuple(statics)
    body_pairs = tuple(body_pairs)
    if body_pairs and mpm_model.dim != 3:
        raise ValueError(f"body_pairs: rigid-rigid contact needs a 3D scene, got a {mpm_model.dim}D MPM model")
    if (bodies or cloths) and mpm_model.dim != 3:
        raise ValueError(f"mpm_model.dim: articulated bodies and cloths need a 3D MPM model, got {mpm_model.dim}D")
    dtype = mpm_model.dt.dtype
    for name, seq, get in (("bodies", bodies, lambda b: b.dtype), ("cloths", cloths, lambda c: c.dt.dtype)):
        for i, x in enumerate(seq):
            if get(x) != dtype:
                raise ValueError(f"{name}[{i}]: dtype {get(x)} differs from the MPM model's {dtype} "
                                 f"(e.g. articulated.cast(model, dtype))")
    mpm_dt = float(mpm_model.dt)
    if substeps is None:
        dts = [float(b.params.dt) for b in bodies] + [float(c.dt) for c in cloths]
        substeps = max(1, int(round(dts[0] / mpm_dt))) if dts else 1
    if isinstance(substeps, bool) or int(substeps) != substeps or substeps < 1:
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
    pairs = tuple(_body_contact(i, bc, dtype) for i, bc in enumerate(body_contact))
    if len(static_states) != len(statics):
        raise ValueError(f"static_states: {len(static_states)} states for {len(statics)} static colliders")
    for s, (col, cs) in enumerate(zip(statics, static_states)):
        contact.collider_interface(col)
        if not isinstance(cs, sdf.ColliderState) or cs.dim != mpm_model.dim:
            raise ValueError(f"static_states[{s}]: expected a {mpm_model.dim}D sdf.ColliderState")
    _check_inside([f"statics[{s}]" for s in range(len(statics))], mpm_model, statics, tuple(static_states))
    for i, (b, st, bc) in enumerate(zip(bodies, body_states, pairs)):
        names = [f"bodies[{i}] geom {g} {b.geom_names[g]!r} ({b.geom_type[g]})" for g in range(b.n_geom)]
        if b.n_geom:
            _check_inside(names, mpm_model, articulated.geom_colliders(b, bc.d_hat, bc.softness), _geom_states(b, st))
    if isinstance(cloth_contact, (ClothContact, dict)):
        cloth_contact = (cloth_contact,) * len(cloths)
    cloth_contact = tuple(cloth_contact)
    if cloth_contact and len(cloth_contact) != len(cloths):
        raise ValueError(f"cloth_contact: {len(cloth_contact)} entries for {len(cloths)} cloths (None: no contact)")
    specs = [_cloth_contact_spec(j, c) for j, c in enumerate(cloth_contact)] or [None] * len(cloths)
    cloth_cols = tuple(None if sp is None else _cloth_collider(j, sp, cloths[j], mpm_model, dtype)
                       for j, sp in enumerate(specs))
    for j, cs in enumerate(cloth_states):
        if specs[j] is not None and jnp.shape(cs.x) != (cloths[j].n_vertices, 3):
            raise ValueError(f"cloth_states[{j}].x: expected shape {(cloths[j].n_vertices, 3)}, got {jnp.shape(cs.x)}")
    # one compiled program per cloth instead of hundreds of eager dispatches (the tracing's grid build)
    ccs = tuple(jax.jit(cloth_col.init_state)(cloth_cols[j], cloth_states[j].x, cloth_states[j].v, mpm_state.x, mpm_state.v)
                for j in range(len(cloths)) if cloth_cols[j] is not None)
    rigid_pairs = tuple(rigid_contact.build_pair(p, bodies, f"body_pairs[{i}]") for i, p in enumerate(body_pairs))
    scene = Scene(mpm=mpm_model, bodies=bodies, body_contact=pairs, statics=statics,
                  static_states=tuple(static_states), cloths=cloths, cloth_colliders=cloth_cols, contact=config,
                  substeps=substeps, pose_mode=pose_mode, body_pairs=rigid_pairs)
    return scene, SceneState(mpm=mpm_state, bodies=body_states, cloths=cloth_states, cloth_contact=ccs)


__all__ = ["POSE_MODES", "DEFAULT_POSE_MODE", "BodyContact", "ClothContact", "ClothContactParams", "Scene", "SceneState", "SceneAction", "SceneParams",
           "colliders", "collider_states", "step", "rollout", "hold_actions", "get_params", "apply_params", "build"]
