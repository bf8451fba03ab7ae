"""Run directories: trajectory optimisation of a task with logs, checkpoints and resume.

:func:`run` optimises a task for ``iters`` iterations into a run directory::

    RUN_DIR/
      run.json        task, scale, seed, dtype, config, requested iterations, versions
      init.npz        the initial parameters (their leaves, "p000", "p001", …)
      target.npz      the target (a copy of the cached one)
      checkpoint.npz  after every iteration: the iteration count, the parameter
                      leaves "p…", the flattened optax state leaves "o…", and the
                      loss and gradient-norm histories (plain arrays, no pickle)
      log.jsonl       one JSON line per iteration: iter, loss, grad_norm,
                      s_per_iter, wall_s, load (1-minute load average)
      best.npz        the iterate of lowest loss so far: its iteration (0: the
                      initial parameters; ``iterations``: the final ones), its
                      loss and its parameter leaves "p…"
      loss.png        the loss curve
      summary.json    initial, final and best loss, the final/initial ratio, wall
                      time, load; for scenes with cloth the implicit solves of the
                      final actions' rollout that ended above tolerance
                      (``cloth_unconverged_solves``; a RuntimeWarning when any)

The checkpoint is written atomically (a temporary file and a rename) after each
update, so an interrupted run (Ctrl-C, a kill) leaves a directory that
``run(..., resume=True)`` continues from the last completed iteration; the
resumed run computes the same numbers as an uninterrupted one (same compiled
functions, same inputs).  ``iters`` is the total number of iterations of the
run, also when resuming.  A non-finite loss or gradient stops the run before
that update (the summary's "stopped" message names the iteration), leaving the
directory resumable at the last finite iterate.

:func:`render` writes ``RUN_DIR/render.gif``: the initial and the optimised
trajectory side by side (particles, the rigid bodies and the cloths as shaded
meshes), drawn by :class:`Drawing`; ``render(..., best=True)`` draws the best
iterate instead of the final one (contact-rich losses need not decrease
monotonically, and the lowest-loss iterate is often the one a user wants).

Bad arguments raise :class:`RunError` before anything is written.
"""

from __future__ import annotations

import json
import os
import pathlib
import time
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np
import optax

from softmac_jax import tasks as _tasks
from softmac_jax.tasks.base import load_npz, save_npz_atomic

RUN_FORMAT = 1


class RunError(ValueError):
    """A bad argument or run directory (raised before anything is written)."""


# ---------------------------------------------------------------------------
# Flattening pytrees into .npz
# ---------------------------------------------------------------------------


def flatten_leaves(tree, prefix: str) -> dict:
    """``{prefix + "000": leaf, …}`` of a pytree's leaves (host arrays)."""
    return {f"{prefix}{i:03d}": np.asarray(leaf) for i, leaf in enumerate(jax.tree.leaves(tree))}


def unflatten_leaves(like, arrays: dict, prefix: str, what: str):
    """Rebuild a pytree shaped like ``like`` from ``arrays`` (see :func:`flatten_leaves`).

    Raises:
      RunError: the count, shape or dtype of a leaf differs.
    """
    ref, treedef = jax.tree.flatten(like)
    keys = sorted(k for k in arrays if k.startswith(prefix) and k[len(prefix):].isdigit())
    if len(keys) != len(ref):
        raise RunError(f"{what}: {len(keys)} stored arrays for {len(ref)} leaves")
    leaves = []
    for k, r in zip(keys, ref):
        a, r = np.asarray(arrays[k]), np.asarray(r)
        if a.shape != r.shape or a.dtype != r.dtype:
            raise RunError(f"{what}: {k} has {a.dtype}{list(a.shape)}, the task expects {r.dtype}{list(r.shape)}")
        leaves.append(jnp.asarray(a))
    return jax.tree.unflatten(treedef, leaves)


# ---------------------------------------------------------------------------
# Run directories
# ---------------------------------------------------------------------------


def _read_json(path: pathlib.Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise RunError(f"{path}: cannot read ({e})") from None


def _config_dict(task) -> dict:
    import dataclasses

    return {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(task.config).items()}


def check_arguments(task_name: str, scale: str, iters: int, seed: int, out, resume: bool) -> dict:
    """Validate a ``run`` request without touching the disk; returns the stored run.json on resume.

    Raises:
      RunError: unknown task or scale, negative iterations or seed, an out
        directory that holds another task's run (or any run, without
        ``resume``), or ``resume`` without a run to resume.
    """
    if task_name not in _tasks.REGISTRY:
        raise RunError(f"unknown task {task_name!r}; available: {', '.join(_tasks.names())}")
    cls = _tasks.REGISTRY[task_name]
    if scale not in cls.configs:
        raise RunError(f"unknown scale {scale!r} for task {task_name!r}; available: {', '.join(cls.configs)}")
    if isinstance(iters, bool) or not isinstance(iters, (int, np.integer)) or iters < 0:
        raise RunError(f"--iters must be an integer >= 0, got {iters!r}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise RunError(f"--seed must be an integer >= 0, got {seed!r}")
    out = pathlib.Path(out)
    meta_path = out / "run.json"
    if out.exists() and not out.is_dir():
        raise RunError(f"{out}: exists and is not a directory")
    if resume:
        if not meta_path.exists():
            raise RunError(f"{out}: no run to resume (no run.json); start it without --resume")
        meta = _read_json(meta_path)
        if meta.get("task") != task_name:
            raise RunError(f"{out}: is a run directory of task {meta.get('task')!r}, not {task_name!r}")
        for key, val in (("scale", scale), ("seed", seed)):
            if meta.get(key) != val:
                raise RunError(f"{out}: was run with {key}={meta.get(key)!r}, not {val!r}")
        return meta
    if meta_path.exists():
        meta = _read_json(meta_path)
        if meta.get("task") != task_name:
            raise RunError(f"{out}: is a run directory of task {meta.get('task')!r}, not {task_name!r}")
        raise RunError(f"{out}: already holds a run of {task_name!r}; continue it with --resume "
                       f"or choose another --out")
    if out.exists() and any(out.iterdir()):
        raise RunError(f"{out}: exists and is not empty (not a run directory); choose another --out")
    return {}


def _enable_precision(cls, scale: str, dtype) -> str:
    name = str(np.dtype(dtype or cls.configs[scale].dtype))
    if name == "float64" and not jax.config.jax_enable_x64:
        jax.config.update("jax_enable_x64", True)
    return name


def _write_log(path: pathlib.Path, lines: list) -> None:
    tmp = path.with_suffix(".jsonl.tmp")
    tmp.write_text("".join(json.dumps(x) + "\n" for x in lines))
    os.replace(tmp, path)


def _plot(run_dir: pathlib.Path, losses: list, task_name: str, scale: str) -> None:
    from softmac_jax import render

    if losses:
        render.plot_curve(np.arange(len(losses)), np.asarray(losses), run_dir / "loss.png", xlabel="iteration",
                          ylabel="loss", title=f"{task_name} ({scale})", marker="o", figsize=(5.0, 3.5))


def run(task_name: str, scale: str = "small", iters: Optional[int] = None, seed: int = 0, out=None,
        resume: bool = False, *, cache_dir=None, dtype=None, quiet: bool = False, progress=None) -> dict:
    """Optimise ``task_name`` at ``scale`` into the run directory ``out``.

    Args:
      task_name: a registered task (``softmac_jax.tasks.names()``).
      scale: "small", "paper" (or "tiny").
      iters: total optimiser iterations (default: the task's ``config.iters``).
      seed: particle-sampling seed of the task.
      out: run directory (default ``out/<task>-<scale>``).
      resume: continue the run stored in ``out``.
      cache_dir: target cache (default ``softmac_jax.tasks.base.default_cache_dir()``).
      dtype: override of the task's precision.
      quiet: no progress bar.
      progress: optional callable ``(iteration, record)`` after each iteration
        (tests use it to interrupt a run).
    Returns:
      the summary dict (also written to summary.json), with "interrupted": True
      when a KeyboardInterrupt stopped the run (the directory stays resumable),
      and "stopped" (a message, else None) when a loss or gradient was not
      finite: the run stops before that update, its checkpoint and log hold the
      completed iterations (resumable) and "final_loss" is the last finite loss.
    Raises:
      RunError: bad arguments (nothing is written).
    """
    cls = _tasks.REGISTRY.get(task_name)
    if iters is None and cls is not None and scale in cls.configs:
        iters = int(cls.configs[scale].iters)
    out = pathlib.Path(out if out is not None else f"out/{task_name}-{scale}")
    meta = check_arguments(task_name, scale, iters, seed, out, resume)
    dtype_name = _enable_precision(cls, scale, dtype)
    if resume and meta.get("dtype") != dtype_name:
        raise RunError(f"{out}: was run in {meta.get('dtype')}, not {dtype_name}")
    t_start = time.perf_counter()
    task = cls(scale, seed=seed, dtype=dtype_name)
    opt = task.optimizer()
    if resume:
        params0 = _load_init(task, out)
        target = {k: task.cast(v) for k, v in load_npz(out / "target.npz").items()}
        ck = load_npz(out / "checkpoint.npz")
        params = unflatten_leaves(params0, ck, "p", "checkpoint.npz")
        opt_state = unflatten_leaves(opt.init(params0), ck, "o", "checkpoint.npz")
        start = int(ck["iteration"])
        hist_loss, hist_gn = list(map(float, ck["loss"])), list(map(float, ck["grad_norm"]))
        lines = [x for x in _read_log(out / "log.jsonl") if x.get("iter", 1 << 30) < start]
        best = _read_best(out)
        if len(lines) != start:  # a line lost to an interrupt between checkpoint and log: rebuild from the history
            lines = [dict(iter=i, loss=hist_loss[i], grad_norm=hist_gn[i]) for i in range(start)]
    else:
        target = task.target(cache_dir)
        params0 = task.init_params()
        out.mkdir(parents=True, exist_ok=True)
        (out / "run.json").write_text(json.dumps(dict(
            format=RUN_FORMAT, task=task_name, scale=scale, seed=seed, dtype=dtype_name, iters=iters,
            config=_config_dict(task), n_particles=task.scene.mpm.n_particles, n_steps=task.n_steps,
            jax=jax.__version__, optax=optax.__version__), indent=1))
        save_npz_atomic(out / "init.npz", flatten_leaves(params0, "p"))
        save_npz_atomic(out / "target.npz", {k: np.asarray(v) for k, v in target.items()})
        params, opt_state = params0, opt.init(params0)
        start, hist_loss, hist_gn, lines = 0, [], [], []
        best = None
        (out / "best.npz").unlink(missing_ok=True)
        _save_checkpoint(out, 0, params, opt_state, hist_loss, hist_gn)
        _write_log(out / "log.jsonl", lines)
    meta = _read_json(out / "run.json")
    if iters != meta.get("iters"):
        meta["iters"] = iters
        (out / "run.json").write_text(json.dumps(meta, indent=1))
    interrupted = False
    stopped = None
    bar = None
    try:
        from tqdm import tqdm

        bar = tqdm(total=iters, initial=min(start, iters), desc=f"softmac run {task_name} ({scale})",
                   unit="it", disable=quiet)
        for i in range(start, iters):
            t0 = time.perf_counter()
            loss, grads = task.value_and_grad(params, target)
            gnorm = optax.global_norm(grads)
            loss, gnorm = float(loss), float(gnorm)
            if not (np.isfinite(loss) and np.isfinite(gnorm)):
                # no update, no checkpoint: the directory holds the last finite iterate
                what = "loss" if not np.isfinite(loss) else "gradient"
                stopped = (f"non-finite {what} at iteration {i} (loss {loss}, gradient norm {gnorm}); "
                           f"stopped before updating: {out} holds the {i} completed iterations "
                           f"(resume it with --resume, e.g. after changing the precision or the learning rate)")
                break
            if best is None or loss < best[1]:
                best = (i, loss)
                _save_best(out, i, loss, params)
            new_params, new_opt = task.update(params, opt_state, grads)
            jax.block_until_ready(new_params)
            dt = time.perf_counter() - t0
            hist_loss.append(loss)
            hist_gn.append(gnorm)
            _save_checkpoint(out, i + 1, new_params, new_opt, hist_loss, hist_gn)
            params, opt_state = new_params, new_opt
            rec = dict(iter=i, loss=loss, grad_norm=gnorm, s_per_iter=round(dt, 4),
                       wall_s=round(time.perf_counter() - t_start, 2), load=round(os.getloadavg()[0], 2))
            lines.append(rec)
            _write_log(out / "log.jsonl", lines)
            bar.set_postfix(loss=f"{loss:.4g}", gnorm=f"{gnorm:.3g}", s_it=f"{dt:.2f}")
            bar.update(1)
            if progress is not None:
                progress(i, rec)
    except KeyboardInterrupt:
        interrupted = True
    finally:
        if bar is not None:
            bar.close()
    _plot(out, hist_loss, task_name, scale)
    summary = dict(task=task_name, scale=scale, seed=seed, dtype=dtype_name, iterations=len(hist_loss),
                   interrupted=interrupted, stopped=stopped, initial_loss=hist_loss[0] if hist_loss else None,
                   wall_s=round(time.perf_counter() - t_start, 2), load=round(os.getloadavg()[0], 2))
    if stopped is not None:
        summary["final_loss"] = hist_loss[-1] if hist_loss else None
        summary.update(best_loss=best[1] if best else None, best_iteration=best[0] if best else None)
        (out / "summary.json").write_text(json.dumps(summary, indent=1))
    elif not interrupted:
        final = float(task.value_and_grad(params, target)[0])
        summary["final_loss"] = final
        if np.isfinite(final) and (best is None or final < best[1]):
            best = (len(hist_loss), final)
            _save_best(out, best[0], final, params)
        if hist_loss:
            summary["final_over_initial"] = final / hist_loss[0] if hist_loss[0] else None
        summary.update(best_loss=best[1] if best else None, best_iteration=best[0] if best else None)
        if task.scene.cloths:  # a forward run of the final actions (the target run's program): solver health
            final_state, _ = task.simulate(task.actions(task.scene, params), every=task.n_steps)
            summary["cloth_unconverged_solves"] = int(sum(np.sum(np.asarray(c.n_unconverged))
                                                          for c in final_state.cloths))
            _check_cloth_solves(final_state, f"{out} (final actions)")
        (out / "summary.json").write_text(json.dumps(summary, indent=1))
    return summary


def _read_log(path: pathlib.Path) -> list:
    if not path.exists():
        return []
    out = []
    for line in path.read_text().splitlines():
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            break
    return out


def _load_init(task, out: pathlib.Path):
    return unflatten_leaves(task.params_like(), load_npz(out / "init.npz"), "p", "init.npz")


def _save_best(out, iteration, loss, params):
    save_npz_atomic(out / "best.npz", {"iteration": np.asarray(iteration), "loss": np.asarray(loss, np.float64),
                                       **flatten_leaves(params, "p")})


def _read_best(out: pathlib.Path):
    """(iteration, loss) of ``best.npz``, or None (a run from before the file existed)."""
    if not (out / "best.npz").exists():
        return None
    b = load_npz(out / "best.npz")
    return int(b["iteration"]), float(b["loss"])


def _save_checkpoint(out, iteration, params, opt_state, hist_loss, hist_gn):
    save_npz_atomic(out / "checkpoint.npz", {
        "iteration": np.asarray(iteration), **flatten_leaves(params, "p"), **flatten_leaves(opt_state, "o"),
        "loss": np.asarray(hist_loss, np.float64), "grad_norm": np.asarray(hist_gn, np.float64)})


def load_run(run_dir, best: bool = False):
    """(task, run.json dict, initial params, optimised params, target) of a run directory.

    The optimised params are the last iterate's, or with ``best=True`` those of
    the lowest-loss iterate (``best.npz``).

    Raises:
      RunError: not a run directory, or ``best=True`` and no ``best.npz``.
    """
    run_dir = pathlib.Path(run_dir)
    if not (run_dir / "run.json").exists():
        raise RunError(f"{run_dir}: not a run directory (no run.json)")
    meta = _read_json(run_dir / "run.json")
    if meta.get("task") not in _tasks.REGISTRY:
        raise RunError(f"{run_dir}: unknown task {meta.get('task')!r}")
    cls = _tasks.REGISTRY[meta["task"]]
    _enable_precision(cls, meta["scale"], meta["dtype"])
    task = cls(meta["scale"], seed=int(meta["seed"]), dtype=meta["dtype"])
    params0 = _load_init(task, run_dir)
    name = "best.npz" if best else "checkpoint.npz"
    if not (run_dir / name).exists():
        raise RunError(f"{run_dir}: no {name} (best.npz is written from the first iteration on)")
    params = unflatten_leaves(params0, load_npz(run_dir / name), "p", name)
    target = {k: task.cast(v) for k, v in load_npz(run_dir / "target.npz").items()}
    return task, meta, params0, params, target




# ---------------------------------------------------------------------------
# Pictures
# ---------------------------------------------------------------------------


def _label(img: np.ndarray, text: str) -> np.ndarray:
    from PIL import Image, ImageDraw

    im = Image.fromarray(img)
    ImageDraw.Draw(im).text((6, 4), text, fill=(20, 20, 20))
    return np.asarray(im)


def _frame_every(n_steps: int, n_frames: int) -> int:
    every = max(1, n_steps // max(1, n_frames))
    while n_steps % every:
        every -= 1
    return every


class Drawing:
    """How the pictures of a task draw one render observation (host side).

    Args:
      task: the task (its scene gives the particle materials, the colliders'
        meshes, the cloths' faces and the floor; its decorations are drawn too).
      observations: a list of stacked render observations (each with leading
        (F,) axes) the camera frames (:meth:`frame_box`); None: the initial state.
      size: image height and width [px].
      camera: a ``render.Camera`` instead of the framing one.
    """

    def __init__(self, task, observations=None, size: int = 200, camera=None):
        from softmac_jax import render as rd
        from softmac_jax import scene as _scene
        from softmac_jax import sdf
        from softmac_jax.tasks import assets

        sc = task.scene
        self.task, self.size = task, int(size)
        cols = _scene.colliders(sc)
        self.shapes = [assets.shape_mesh(c) for c in cols]
        #: per collider: drawn cut away (the near half of a solid of revolution removed, so that the particles
        #: inside a bottle or a cup show)
        self.cut = [isinstance(c.shape, (sdf.Lathe, sdf.OpenCup)) for c in cols]
        self.cloth_faces = [np.asarray(c.faces) for c in sc.cloths]
        self.deco = [rd.Mesh(v, f, color=c, smooth=False) for v, f, c in task.decorations()]
        self.palette = rd.material_palette([_material_name(k) for k in sc.mpm.kinds])
        self.material = np.asarray(sc.mpm.particle_material)
        self.radius = 0.6 * float(np.mean(np.asarray(sc.mpm.particle_vol))) ** (1 / 3)
        floor_y = float(sc.mpm.origin[1] + sc.mpm.bound * sc.mpm.dx)
        if camera is None:
            if observations is None:
                first = jax.jit(task.render_observe)(sc, task.state0)  # one program, not op by op
                observations = [jax.tree.map(lambda a: np.asarray(a)[None], first)]
            lo, hi = self.frame_box(observations)
            camera = rd.default_camera(lo, hi, direction=task.camera_direction, margin=0.02)
            floor_y = min(floor_y, float(lo[1]))  # a cloth hanging below the MPM domain stays above the floor
        self.camera = camera
        self.floor = rd.Floor(height=floor_y, tile=0.1)

    def frame_box(self, observations):
        """(lo (3,), hi (3,)) [m] the pictures frame for ``observations`` (a list of stacked render observations).

        The box of the particles and the cloths over every frame and the
        colliders' meshes in their first pose, clipped to ``task.render_bounds()``.
        """
        from softmac_jax.tasks import assets

        pts = []
        for o in observations:
            pts.append(np.asarray(o["x"]).reshape(-1, 3))
            pts += [np.asarray(c).reshape(-1, 3) for c in o.get("cloths", ())]
        o = observations[0]
        pts += [assets.pose_vertices(v, np.asarray(o["pos"][k])[0], np.asarray(o["quat"][k])[0])
                for k, (v, _) in enumerate(self.shapes)]
        allp = np.concatenate([p for p in pts if len(p)])
        blo, bhi = self.task.render_bounds()
        return np.maximum(allp.min(0), blo), np.minimum(allp.max(0), bhi)

    def meshes(self, obs) -> list:
        """The ``render.Mesh`` list of one render observation: colliders (flat), cloths (smooth), decorations."""
        from softmac_jax import render as rd
        from softmac_jax.tasks import assets

        rigid = rd.MATERIAL_COLORS["rigid"]
        out = []
        for k, (v, f) in enumerate(self.shapes):
            pos, quat = np.asarray(obs["pos"][k]), np.asarray(obs["quat"][k])
            v = assets.pose_vertices(v, pos, quat)
            if self.cut[k]:
                f = cutaway_faces(v, f, pos, assets.quat_to_matrix_np(quat)[:, 1], self.camera)
            out.append(rd.Mesh(v, f, color=rigid, smooth=False))
        out += self.cloth_meshes(obs.get("cloths", ()))
        return out + self.deco

    def cloth_meshes(self, cloths) -> list:
        """Smooth-shaded (two-sided) meshes of per-cloth vertex positions (V, 3) (None: not drawn)."""
        from softmac_jax import render as rd

        if len(cloths) > len(self.cloth_faces):
            raise ValueError(f"cloths: {len(cloths)} vertex arrays for a scene of {len(self.cloth_faces)} cloths")
        rgb = rd.MATERIAL_COLORS["cloth"]
        return [rd.Mesh(np.asarray(x), f, color=rgb, smooth=True)
                for x, f in zip(cloths, self.cloth_faces) if x is not None]

    def draw(self, obs) -> np.ndarray:
        """(size, size, 3) uint8 image of one render observation (``Task.render_observe`` of one state)."""
        return self._image(obs.get("x"), self.meshes(obs))

    def draw_target(self, target) -> Optional[np.ndarray]:
        """Image of ``task.render_target(target)`` (particles, cloths, decorations); None when it is empty."""
        tgt = self.task.render_target(target)
        if not tgt:
            return None
        return self._image(tgt.get("x"), self.cloth_meshes(tgt.get("cloths", ())) + self.deco)

    def _image(self, x, meshes) -> np.ndarray:
        from softmac_jax import render as rd

        kw = {}
        if x is not None:
            kw = dict(material_ids=self.material, palette=self.palette, radius=self.radius)
            x = np.asarray(x)
        return rd.render_frame(x, meshes=meshes, camera=self.camera, size=(self.size, self.size),
                               floor=self.floor, **kw)


def cutaway_faces(vertices, faces, origin, axis, camera) -> np.ndarray:
    """The faces of a posed solid of revolution behind the plane through its axis that faces the camera.

    Args:
      vertices: (v, 3) posed vertices [m]; faces: (f, 3) vertex indices.
      origin: (3,) a point of the axis [m]; axis: (3,) its direction.
      camera: the ``render.Camera``.
    Returns:
      (k, 3) the faces whose centroid lies at or beyond that plane along the
      view direction (all faces when the camera looks along the axis).
    """
    v, f = np.asarray(vertices, float), np.asarray(faces)
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    fwd = camera.basis()[2]
    n = fwd - np.dot(fwd, a) * a
    if np.linalg.norm(n) < 1e-6:
        return f
    keep = (v[f].mean(1) - np.asarray(origin, float)) @ n >= 0.0
    return f[keep]


def render(run_dir, *, n_frames: int = 48, size: int = 200, fps: float = 12.0, best: bool = False) -> pathlib.Path:
    """Write ``RUN_DIR/render.gif``: initial | optimised trajectory (| target), side by side.

    An implicit cloth solve that did not converge in either trajectory is reported as a
    ``RuntimeWarning`` (``cloth.check_converged``).

    ``best=True``: the optimised panel is the lowest-loss iterate (``best.npz``,
    labelled with its iteration), and the files are ``render_best.gif`` and
    ``render_best_last.png``.

    Particles are drawn with their material colours, every collider (link
    geoms and static colliders) as a flat-shaded mesh in its pose (bottles and
    cups, solids of revolution, cut away along their axis: :func:`cutaway_faces`), every cloth
    as a smooth-shaded two-sided mesh from its vertex positions, plus the task's
    decorations (e.g. the squeeze palm); the target panel draws
    ``task.render_target`` (target particles and/or cloths).  Also writes
    ``RUN_DIR/render_last.png`` (the last frame).  Returns the GIF's path.

    Raises:
      RunError: not a run directory.
    """
    from softmac_jax import render as rd

    run_dir = pathlib.Path(run_dir)
    task, meta, p0, p1, target = load_run(run_dir, best=best)
    panel = f"best (it. {_read_best(run_dir)[0]})" if best else "optimised"
    every = _frame_every(task.n_steps, n_frames)
    runs = [task.simulate(task.actions(task.scene, p), every) for p in (p0, p1)]
    for (final, _), which in zip(runs, ("initial", panel)):
        _check_cloth_solves(final, f"{run_dir} ({which} trajectory)")
    obs = [jax.tree.map(np.asarray, o) for _, o in runs]
    drawing = Drawing(task, obs, size=size)
    static_target = drawing.draw_target(target)
    if static_target is not None:
        static_target = _label(static_target, "target")
    frames = []
    n = obs[0]["x"].shape[0]
    for i in range(n):
        row = [_label(drawing.draw(jax.tree.map(lambda a: a[i], o)), name)
               for o, name in zip(obs, ("initial", panel))]
        if static_target is not None:
            row.append(static_target)
        frames.append(np.concatenate(row, axis=1))
    stem = "render_best" if best else "render"
    gif = rd.write_gif(np.stack(frames), run_dir / f"{stem}.gif", fps=fps)
    rd.save_png(frames[-1], run_dir / f"{stem}_last.png")
    return gif


def _check_cloth_solves(state, what: str) -> None:
    """Warn (RuntimeWarning) if an implicit cloth solve of a rollout did not converge."""
    from softmac_jax import cloth

    for k, cs in enumerate(getattr(state, "cloths", ()) or ()):
        try:
            cloth.check_converged(cs)
        except cloth.ClothNotConvergedError as e:
            import warnings

            warnings.warn(f"{what}, cloth {k}: {e}", RuntimeWarning, stacklevel=3)


def _material_name(kind) -> str:
    from softmac_jax import mpm

    return {mpm.Material.ELASTIC: "elastic", mpm.Material.NEO_HOOKEAN: "elastic", mpm.Material.PLASTIC: "plasticine",
            mpm.Material.LIQUID: "liquid", mpm.Material.SAND: "sand"}[mpm.Material(kind)]


__all__ = ["RunError", "RUN_FORMAT", "Drawing", "cutaway_faces", "run", "check_arguments", "load_run", "render",
           "flatten_leaves", "unflatten_leaves"]
