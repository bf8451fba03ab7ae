"""The task interface: a scene, an action parameterisation, a loss, an optimiser, a target.

A :class:`Task` is built at one *scale* (``"tiny"`` for tests, ``"small"`` for a
clear loss decrease on a laptop CPU in minutes, ``"paper"`` for the SoftMAC
reference's particle counts and episode lengths) and a *seed* (the random
particle sampling of its soft bodies).  It holds, host side:

* ``scene``, ``state0``: the coupled scene and its initial state
  (:func:`softmac_jax.scene.build`);
* ``config``: its frozen per-scale numbers (a :class:`TaskConfig` subclass).

Subclasses implement the hooks

* ``build() -> (scene, state0)``;
* ``init_params() -> params``: the optimisation variables (a pytree of arrays,
  e.g. piecewise-constant segment values);
* ``actions(scene, params) -> scene.SceneAction`` with a leading (T,) axis;
* ``observe(scene, state) -> pytree`` at a loss frame and
  ``frame_loss(obs, target) -> ()``;
* ``target_actions(scene) -> SceneAction`` (the documented hand-made action
  sequence whose forward run makes the target) and
  ``target_from_state(scene, state) -> dict`` (what is kept of its last state);
  or ``make_target()`` itself for a target that needs no forward run;
* optionally ``optimizer()`` (default: Adam with the config's learning rate and
  betas, after global-norm clipping when ``config.clip_norm`` is set) and
  ``project(params)`` (applied after every update; default: identity).

The loss is the sum of ``frame_loss`` over ``loss_frames`` (coupled-step counts
``loss_start, loss_start + loss_stride, …, ≤ n_steps``), accumulated inside one
scan over the T coupled steps (``lax.cond`` evaluates the frame loss only at the
loss frames), with the config's gradient-checkpoint policy.

Compiled functions (:meth:`Task.value_and_grad`, :meth:`Task.update`,
:meth:`Task.simulate`) take the scene as an argument, never as a closed-over
constant, and are shared between equal tasks (same class, scale, seed, dtype and
config), so that rebuilding a task does not recompile.

Targets are cached as ``.npz`` (no pickle) under a cache directory, named by a
hash of the task, scale, seed, dtype, config and target actions, and rebuilt when
missing (:meth:`Task.target`).
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import os
import pathlib
import tempfile
from typing import Any, ClassVar, Mapping, Optional

import jax
import jax.numpy as jnp
import numpy as np
import optax

from softmac_jax import articulated, scene
from softmac_jax.scan import checkpointed_scan

#: The scales every task defines.
SCALES = ("tiny", "small", "paper")


@dataclasses.dataclass(frozen=True)
class TaskConfig:
    """Numbers every task has (subclasses add their own; all fields hashable).

    Attributes:
      n_steps:           T, coupled steps of the episode.
      steps_per_segment: coupled steps a piecewise-constant action segment lasts.
      loss_start:        first loss frame (coupled steps done).
      loss_stride:       coupled steps between loss frames.
      checkpoint:        gradient-checkpoint policy of the rollout (see ``scan``).
      dtype:             "float32" or "float64" (the task's default precision).
      lr:                Adam learning rate.
      betas:             Adam (b1, b2).
      clip_norm:         global-norm gradient clipping before Adam (None: off).
      iters:             default number of optimisation iterations.
    """

    n_steps: int = 100
    steps_per_segment: int = 10
    loss_start: int = 100
    loss_stride: int = 10
    checkpoint: Any = "none"
    dtype: str = "float32"
    lr: float = 1e-2
    betas: tuple = (0.9, 0.999)
    clip_norm: Optional[float] = None
    iters: int = 20


def default_cache_dir() -> pathlib.Path:
    """``$SOFTMAC_JAX_TASK_CACHE`` if set, else ``~/.cache/softmac_jax/tasks``."""
    env = os.environ.get("SOFTMAC_JAX_TASK_CACHE")
    return pathlib.Path(env) if env else pathlib.Path.home() / ".cache" / "softmac_jax" / "tasks"


def save_npz_atomic(path, arrays: Mapping[str, Any]) -> pathlib.Path:
    """Write ``arrays`` to ``path`` (.npz) through a temporary file and a rename."""
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name + ".", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            np.savez(f, **{k: np.asarray(v) for k, v in arrays.items()})
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path


def load_npz(path) -> dict:
    """The arrays of an .npz file as a dict (``allow_pickle=False``)."""
    with np.load(path, allow_pickle=False) as f:
        return {k: f[k] for k in f.files}


def hold(segments: jax.Array, steps_per_segment: int) -> jax.Array:
    """(S, ...) segment values held for ``steps_per_segment`` steps each -> (S · n, ...).

    The gradient of a segment is the sum of its steps' gradients (the reference
    code takes the mean; Adam is invariant to that constant factor).
    """
    return jnp.repeat(segments, int(steps_per_segment), axis=0)


def body_links(sc: scene.Scene, state: scene.SceneState) -> tuple:
    """``articulated.link_states`` of every articulated system of the scene."""
    return tuple(articulated.link_states(m, s) for m, s in zip(sc.bodies, state.bodies))


class Task:
    """One manipulation task at one scale (see the module docstring).

    Args:
      scale: one of the task's scales (``"tiny"``, ``"small"``, ``"paper"``).
      seed: seed of the random particle sampling (>= 0).
      dtype: float dtype of the scene and the parameters (default: the
        config's; float64 needs ``jax_enable_x64``).
    Raises:
      ValueError: unknown scale, bad seed, float64 without x64.
    """

    name: ClassVar[str] = ""
    summary: ClassVar[str] = ""
    configs: ClassVar[Mapping[str, TaskConfig]] = {}
    #: Bump when the target generation changes (invalidates cached targets).
    target_version: ClassVar[int] = 1

    def __init__(self, scale: str = "small", *, seed: int = 0, dtype=None):
        if scale not in self.configs:
            raise ValueError(f"scale: task {self.name!r} has scales {tuple(self.configs)}, got {scale!r}")
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ValueError(f"seed: must be an integer >= 0, got {seed!r}")
        self.scale, self.seed = scale, int(seed)
        self.config = self.configs[scale]
        self.dtype = jnp.dtype(dtype or self.config.dtype)
        if self.dtype == jnp.float64 and not jax.config.jax_enable_x64:
            raise ValueError(f"dtype: {self.name} at scale {scale!r} runs in float64; enable jax_enable_x64 first")
        self.scene, self.state0 = self.build()

    # -- identity (equal tasks share compiled functions) ----------------------------

    def _key(self):
        return (type(self), self.scale, self.seed, self.dtype.name, self.config)

    def __hash__(self):
        return hash(self._key())

    def __eq__(self, other):
        return isinstance(other, Task) and self._key() == other._key()

    def __repr__(self):
        return f"{type(self).__name__}(scale={self.scale!r}, seed={self.seed}, dtype={self.dtype.name})"

    # -- hooks ------------------------------------------------------------------

    def build(self):
        """``(scene, state0)`` of the task (host side)."""
        raise NotImplementedError

    def init_params(self):
        """The initial optimisation variables (pytree of arrays of ``self.dtype``)."""
        raise NotImplementedError

    def params_like(self):
        """A pytree with the structure, shapes and dtypes of :meth:`init_params` (its values unused)."""
        return self.init_params()

    def actions(self, sc: scene.Scene, params) -> scene.SceneAction:
        """The SceneAction sequence (leading (T,) axes) of ``params``."""
        raise NotImplementedError

    def observe(self, sc: scene.Scene, state: scene.SceneState):
        """What the loss reads at a loss frame (default: the particle positions)."""
        return {"x": state.mpm.x}

    def frame_loss(self, obs, target) -> jax.Array:
        """() loss of one loss frame."""
        raise NotImplementedError

    @property
    def track_frames(self) -> tuple:
        """Coupled-step counts after which :meth:`track_loss` is added (default: none)."""
        return ()

    def track_loss(self, obs, target, k) -> jax.Array:
        """() per-step term added after coupled step ``k + 1`` for ``k + 1`` in :attr:`track_frames`
        (e.g. a pose-tracking term; ``k`` a traced step index)."""
        raise NotImplementedError

    def target_actions(self, sc: scene.Scene) -> scene.SceneAction:
        """The hand-made action sequence whose forward run makes the target."""
        raise NotImplementedError

    def target_from_state(self, sc: scene.Scene, state: scene.SceneState) -> dict:
        """What is kept of the target run's last state (default: particle positions)."""
        return {"x": state.mpm.x}

    def optimizer(self) -> optax.GradientTransformation:
        """Adam (config lr, betas), after global-norm clipping if ``config.clip_norm``."""
        c = self.config
        adam = optax.adam(c.lr, b1=c.betas[0], b2=c.betas[1])
        return adam if c.clip_norm is None else optax.chain(optax.clip_by_global_norm(c.clip_norm), adam)

    def project(self, params):
        """Projection applied after every optimiser update (default: identity)."""
        return params

    #: Direction from the scene towards the camera of the pictures.
    camera_direction: ClassVar[tuple] = (0.55, 0.6, 1.0)

    def render_bounds(self):
        """(lo (3,), hi (3,)) the pictures never frame beyond [m].

        Default: the MPM domain, grown to hold every cloth's rest box widened by
        half its largest side on each side (room for the cloth to move).
        """
        m = self.scene.mpm
        lo = np.asarray(m.origin, float)
        hi = lo + m.dx * (np.asarray(m.n_grid, float) - 1)
        for c in self.scene.cloths:
            x = np.asarray(c.rest_x, float)
            clo, chi = x.min(0), x.max(0)
            pad = 0.5 * float(np.max(chi - clo))
            lo, hi = np.minimum(lo, clo - pad), np.maximum(hi, chi + pad)
        return lo, hi

    def decorations(self) -> list:
        """Extra meshes drawn in pictures only: (vertices, faces, rgb) tuples (default: none)."""
        return []

    # -- derived ------------------------------------------------------------------

    @property
    def n_steps(self) -> int:
        return int(self.config.n_steps)

    @property
    def n_segments(self) -> int:
        return self.n_steps // int(self.config.steps_per_segment)

    @property
    def loss_frames(self) -> tuple:
        """Coupled-step counts after which the frame loss is taken."""
        c = self.config
        return tuple(range(int(c.loss_start), self.n_steps + 1, int(c.loss_stride)))

    def cast(self, x):
        """``x`` as an array of the task's dtype."""
        return jnp.asarray(x, self.dtype)

    # -- loss ---------------------------------------------------------------------

    def loss(self, params, target, sc: Optional[scene.Scene] = None, state0=None) -> jax.Array:
        """() the task loss of ``params``: the frame losses summed over ``loss_frames``, plus
        :meth:`track_loss` summed over :attr:`track_frames` (one scan).

        ``sc``/``state0`` default to the task's own (pass them explicitly inside
        a jitted function so that they are arguments, not constants).
        """
        sc = self.scene if sc is None else sc
        state0 = self.state0 if state0 is None else state0
        actions = self.actions(sc, params)
        weights = np.zeros(self.n_steps)
        weights[np.asarray(self.loss_frames, int) - 1] = 1.0
        remat = self.config.checkpoint != "none" and sc.substeps > 1
        zero = jnp.zeros((), self.dtype)
        if not self.track_frames:
            def body(carry, xs):
                st, acc = carry
                a, w = xs
                st = scene.step(sc, st, a, remat_substeps=remat)
                term = jax.lax.cond(w > 0, lambda s: self.frame_loss(self.observe(sc, s), target).astype(zero.dtype),
                                    lambda s: zero, st)
                return (st, acc + term), None

            xs = (actions, jnp.asarray(weights, self.dtype))
        else:
            w_track = np.zeros(self.n_steps)
            w_track[np.asarray(self.track_frames, int) - 1] = 1.0

            def body(carry, xs):
                st, acc = carry
                a, wf, wt, k = xs
                st = scene.step(sc, st, a, remat_substeps=remat)

                def term(s):  # both terms in one branch: one observation
                    obs = self.observe(sc, s)
                    return (wf * self.frame_loss(obs, target) + wt * self.track_loss(obs, target, k)).astype(zero.dtype)

                return (st, acc + jax.lax.cond(wf + wt > 0, term, lambda s: zero, st)), None

            xs = (actions, jnp.asarray(weights, self.dtype), jnp.asarray(w_track, self.dtype), jnp.arange(self.n_steps))
        (_, total), _ = checkpointed_scan(body, (state0, zero), xs, self.n_steps, self.config.checkpoint)
        return total

    def value_and_grad(self, params, target):
        """(loss, gradient w.r.t. params), compiled once per equal task."""
        return _value_and_grad(self, self.scene, self.state0, params, target)

    def value(self, params, target):
        """The loss alone (compiled separately from :meth:`value_and_grad`)."""
        return _value(self, self.scene, self.state0, params, target)

    def update(self, params, opt_state, grads):
        """One optimiser update followed by :meth:`project`: (params, opt_state)."""
        return _update(self, params, opt_state, grads)

    def init_opt_state(self, params):
        return self.optimizer().init(params)

    # -- forward runs ---------------------------------------------------------------

    def render_observe(self, sc: scene.Scene, state: scene.SceneState) -> dict:
        """What the pictures draw of one state.

        Returns:
          ``{"x": (n, 3) particle positions [m], "pos": per collider (order of
          ``scene.colliders``) its (3,) position [m], "quat": per collider its (4,)
          orientation, "cloths": per cloth of the scene its (n_vertices, 3) vertex
          positions [m]}``.  Subclasses may add keys (call ``super()``).
        """
        cst = scene.collider_states(sc, body_links(sc, state))
        return {"x": state.mpm.x,
                "pos": tuple(c.position for c in cst),
                "quat": tuple(c.orientation for c in cst),
                "cloths": tuple(c.x for c in state.cloths)}

    def render_target(self, target) -> dict:
        """What the target panel of the pictures draws (host arrays).

        Returns a dict with, when the target has them, ``"x"``: (n, 3) particle
        positions [m] (from ``target["x"]``) and ``"cloths"``: per cloth of the
        scene its (n_vertices, 3) vertex positions [m] or None (from
        ``target["cloth_x"]``, the first cloth's).  An empty dict: no target panel.
        """
        out = {}
        if "x" in target:
            out["x"] = np.asarray(target["x"])
        if "cloth_x" in target and self.scene.cloths:
            out["cloths"] = (np.asarray(target["cloth_x"]),) + (None,) * (len(self.scene.cloths) - 1)
        return out

    def simulate(self, actions: scene.SceneAction, every: int = 1):
        """Forward run of ``actions``: (final state, render observations at steps 0, every, 2·every, …).

        ``n_steps`` must be a multiple of ``every``.
        """
        if self.n_steps % int(every):
            raise ValueError(f"every: {every} does not divide n_steps={self.n_steps}")
        return _simulate(self, int(every), self.scene, self.state0, actions)

    def make_target(self) -> dict:
        """The target, from a forward run of :meth:`target_actions` (host arrays)."""
        final, _ = self.simulate(self.target_actions(self.scene), every=self.n_steps)
        return {k: np.asarray(v) for k, v in self.target_from_state(self.scene, final).items()}

    def target_key(self) -> str:
        """Hash naming the cached target (task, scale, seed, dtype, config, target actions)."""
        h = hashlib.sha256()
        h.update(repr((self.name, self.target_version, self.scale, self.seed, self.dtype.name, self.config)).encode())
        try:
            acts = self.target_actions(self.scene)
        except NotImplementedError:
            acts = None
        for leaf in jax.tree.leaves(acts):
            a = np.ascontiguousarray(np.asarray(leaf))
            h.update(str((a.shape, a.dtype.str)).encode())
            h.update(a.tobytes())
        return h.hexdigest()

    def target_path(self, cache_dir=None) -> pathlib.Path:
        cache = pathlib.Path(cache_dir) if cache_dir is not None else default_cache_dir()
        return cache / f"{self.name}-{self.scale}-seed{self.seed}-{self.dtype.name}-{self.target_key()[:16]}.npz"

    def target(self, cache_dir=None) -> dict:
        """The target (dict of arrays of the task's dtype), from the cache or built and cached."""
        path, key = self.target_path(cache_dir), self.target_key()
        if path.exists():
            data = load_npz(path)
            if str(data.pop("_key", "")) == key:
                return {k: self.cast(v) for k, v in data.items()}
        tgt = self.make_target()
        save_npz_atomic(path, {**tgt, "_key": np.asarray(key)})
        return {k: self.cast(v) for k, v in tgt.items()}


@functools.partial(jax.jit, static_argnums=0)
def _value_and_grad(task, sc, state0, params, target):
    return jax.value_and_grad(lambda p: task.loss(p, target, sc, state0))(params)


@functools.partial(jax.jit, static_argnums=0)
def _value(task, sc, state0, params, target):
    return task.loss(params, target, sc, state0)


@functools.partial(jax.jit, static_argnums=0)
def _update(task, params, opt_state, grads):
    updates, opt_state = task.optimizer().update(grads, opt_state, params)
    return task.project(optax.apply_updates(params, updates)), opt_state


@functools.partial(jax.jit, static_argnums=(0, 1))
def _simulate(task, every, sc, state0, actions):
    n_win = task.n_steps // every
    windows = jax.tree.map(lambda a: a.reshape((n_win, every) + a.shape[1:]), actions)

    def body(st, a):
        st, _ = scene.rollout(sc, st, a)
        return st, task.render_observe(sc, st)

    final, obs = jax.lax.scan(body, state0, windows)
    first = task.render_observe(sc, state0)
    obs = jax.tree.map(lambda a, b: jnp.concatenate([a[None], b]), first, obs)
    return final, obs


__all__ = ["SCALES", "TaskConfig", "Task", "hold", "body_links", "default_cache_dir", "save_npz_atomic", "load_npz"]
