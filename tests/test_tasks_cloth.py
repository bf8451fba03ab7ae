"""Tests of the cloth tasks (softmac_jax.tasks.taco, softmac_jax.tasks.towel).

Gradient tests run at the ``tiny`` scale in float64 (conftest enables x64).  Each
task's loss-and-gradient is compiled once and shared by its tests (the FD values
reuse it), and its forward rollout once (the target run and a static run).  Both are
checked against themselves (gradient vs central differences of the same compiled
function), so they compile at LLVM -O0, several times faster to build (as
tests/test_scene_cloth.py does); ``Task.update`` is the task's own.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from softmac_jax import scene, tasks
from softmac_jax.tasks import assets
from softmac_jax.tasks.taco import RADIUS, project_increments

TASKS = ("taco", "towel")
#: The reference's sizes (facts §5.5, §5.6): particles, coupled steps, MPM dx, episode [s],
#: optimisation variables, cloth vertices / faces.
PAPER = {"taco": (10000, 200, 5 / 64, 0.4, 800, 217, 384), "towel": (5000, 100, 1 / 64, 0.2, 300, 144, 242)}
FD_RTOL = 1e-4
FD_STEP = 1e-5
FAST = dict(compiler_options={"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True})


def test_assets_meshes():
    """The tortilla and towel have the reference's sizes, control points and hinge line."""
    m = assets.tortilla_mesh()
    assert (m.n_vertices, m.n_faces) == (217, 384)
    rim = assets.hex_disc_rim_points(8)
    assert rim == {"+z": 169, "+x": 181, "-z": 193, "-x": 205}
    np.testing.assert_allclose(m.vertices[181], (4.0, 2.0, 2.5), rtol=0, atol=1e-12)
    np.testing.assert_allclose(m.vertices[205], (1.0, 2.0, 2.5), rtol=0, atol=1e-12)
    line = assets.hex_disc_centre_line(8)
    assert len(line) == 17 and {0, 1, 4, 7, 13, 19, 28, 37, 49, 76, 109, 148, 169, 193} <= set(line)
    np.testing.assert_allclose(m.vertices[list(line), 0], 2.5, rtol=0, atol=1e-12)
    t = assets.towel_mesh()
    assert (t.n_vertices, t.n_faces) == (144, 242)
    np.testing.assert_allclose(t.vertices[[0, 11]], [(0.25, 0.72, 0.42), (0.75, 0.72, 0.42)], rtol=0, atol=1e-12)
    with pytest.raises(ValueError, match="n_rings"):
        assets.hex_disc_rim_points(3)


@pytest.mark.parametrize("name", TASKS)
def test_paper_scale_builds_with_the_reference_sizes(name):
    task = tasks.make(name, "paper")
    n, t, dx, dur, n_var, nv, nf = PAPER[name]
    assert task.scene.mpm.n_particles == n and task.n_steps == t
    assert float(task.scene.mpm.dx) == pytest.approx(dx)
    assert task.n_steps * task.scene.dt == pytest.approx(dur)
    assert task.scene.cloths[0].n_vertices == nv and len(task.scene.cloths[0].faces_t) == nf
    assert task.scene.contacting_cloths == (0,)
    n_free = sum(int(np.size(a)) for a in jax.tree.leaves(task.params_like()))
    assert n_free == n_var
    acts = jax.eval_shape(lambda p: task.actions(task.scene, p), task.params_like())
    assert all(a.shape[0] == t for a in jax.tree.leaves(acts))


# ---------------------------------------------------------------------------
# The taco's projection
# ---------------------------------------------------------------------------


def _reference_projection(delta, max_step, radius):
    """The reference's projection written per step in numpy: δ (T, 2, 2) -> cumulative offsets (T, 2, 2)."""
    d = np.clip(np.asarray(delta, float), -max_step, max_step)
    off = np.cumsum(d, 0)
    out = off.copy()
    for t in range(len(d)):
        for k, sign in ((0, 1.0), (1, -1.0)):
            dy = min(max(off[t, k, 1], -radius), radius)
            bound = np.sqrt(radius**2 - dy**2) - radius
            out[t, k, 1] = dy
            out[t, k, 0] = min(off[t, k, 0], bound) if sign > 0 else max(off[t, k, 0], -bound)
    return out


def test_taco_projection_matches_the_reference():
    rng = np.random.default_rng(0)
    delta = rng.normal(0.0, 0.012, (200, 2, 2)) + np.array([[-0.004, 0.006], [0.004, 0.006]])
    got = np.cumsum(np.asarray(project_increments(jnp.asarray(delta), 1, 0.01, RADIUS)), 0)
    want = _reference_projection(delta, 0.01, RADIUS)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)
    # the clamps are active in this draw, and every point ends inside the circle about the centre
    assert np.any(np.abs(delta) > 0.01) and np.any(got != np.cumsum(np.clip(delta, -0.01, 0.01), 0))
    r_plus = np.hypot(RADIUS + got[:, 0, 0], got[:, 0, 1])
    r_minus = np.hypot(-RADIUS + got[:, 1, 0], got[:, 1, 1])
    assert np.all((RADIUS + got[:, 0, 0] <= 0) | (r_plus <= RADIUS + 1e-12))
    assert np.all((-RADIUS + got[:, 1, 0] >= 0) | (r_minus <= RADIUS + 1e-12))
    # feasible increments are kept as they are
    small = rng.uniform(-1e-3, 1e-3, (50, 2, 2)) * np.array([[[-1.0, 1.0], [1.0, 1.0]]])
    small[:, 0, 0] = -np.abs(small[:, 0, 0])
    small[:, 1, 0] = np.abs(small[:, 1, 0])
    np.testing.assert_allclose(np.asarray(project_increments(jnp.asarray(small), 1, 0.01, RADIUS)), small,
                               rtol=0, atol=1e-15)


def test_taco_projection_over_segments_keeps_every_step_inside():
    """With segments of n steps the segment-end offsets are clamped; every step in between stays feasible."""
    rng = np.random.default_rng(1)
    n = 5
    delta = rng.normal(0.0, 0.1, (20, 2, 2))
    proj = project_increments(jnp.asarray(delta), n, 0.08, RADIUS)
    off = np.cumsum(np.repeat(np.asarray(proj), n, 0), 0)
    np.testing.assert_allclose(off[n - 1::n], _reference_projection(delta * n, 0.08 * n, RADIUS),
                               rtol=0, atol=1e-12)
    assert np.all(np.abs(off[..., 1]) <= RADIUS + 1e-12)
    assert np.all(off[:, 0, 0] <= np.sqrt(RADIUS**2 - off[:, 0, 1] ** 2) - RADIUS + 1e-12)
    assert np.all(off[:, 1, 0] >= RADIUS - np.sqrt(RADIUS**2 - off[:, 1, 1] ** 2) - 1e-12)


# ---------------------------------------------------------------------------
# Tiny scale: forward, gradient, optimisation (float64)
# ---------------------------------------------------------------------------


@functools.partial(jax.jit, **FAST)
def _rollout(sc, s0, actions):
    return scene.rollout(sc, s0, actions)[0]


@pytest.fixture(scope="module", params=TASKS)
def tiny(request):
    """(task, target, loss-and-gradient, forward rollout, target run's final state)."""
    task = tasks.make(request.param, "tiny", dtype="float64")
    final = _rollout(task.scene, task.state0, task.target_actions(task.scene))
    target = {k: task.cast(v) for k, v in task.target_from_state(task.scene, final).items()}
    vg = jax.jit(jax.value_and_grad(lambda p, t, sc, s0: task.loss(p, t, sc, s0)), **FAST)
    return task, target, lambda p: vg(p, target, task.scene, task.state0), final


def test_tiny_target_is_a_finite_coupled_run(tiny):
    """The target run is finite, its cloth solves converged, and the cloth and particles interacted."""
    task, target, _, final = tiny
    for leaf in jax.tree.leaves(final):
        assert np.all(np.isfinite(np.asarray(leaf, float)))
    assert float(final.cloths[0].n_unconverged) == 0
    if task.name == "taco":
        np.testing.assert_array_equal(np.asarray(target["x"]), np.asarray(final.mpm.x))
        # the folding cloth carried fillings upward (sticky contact): against a static run
        static = _rollout(task.scene, task.state0, task.actions(task.scene, task.init_params()))
        lift = np.asarray(final.mpm.x[:, 1] - static.mpm.x[:, 1])
        assert lift.max() > 1e-3, lift.max()
    else:
        np.testing.assert_array_equal(np.asarray(target["cloth_x"]), np.asarray(final.cloths[0].x))
        # the gripper pushed the towel toward -z (gravity alone moves it in the x-y plane only)
        dz = np.asarray(final.cloths[0].x[:, 2] - task.state0.cloths[0].x[:, 2])
        assert dz.min() < -1e-4


def test_tiny_gradient_matches_central_differences(tiny):
    task, _, value_and_grad, _ = tiny
    p0 = task.init_params()
    leaves, treedef = jax.tree.flatten(p0)
    rng = np.random.default_rng(3)
    d = jax.tree.unflatten(treedef, [jnp.asarray(rng.normal(size=a.shape)) * (1.0 + jnp.abs(a)) for a in leaves])
    scale = 0.02 if task.name == "taco" else 1.0  # taco: increments of ~2 cm per step
    d = jax.tree.map(lambda a: scale * a, d)
    loss, g = value_and_grad(p0)
    slope = sum(float(jnp.vdot(a, b)) for a, b in zip(jax.tree.leaves(g), jax.tree.leaves(d)))
    assert np.isfinite(float(loss)) and abs(slope) > 0, "the tiny scene must have a non-zero gradient"
    shift = lambda s: jax.tree.map(lambda a, b: a + s * FD_STEP * b, p0, d)  # noqa: E731
    value = lambda p: float(value_and_grad(p)[0])  # noqa: E731  (no second compilation)
    fd = (value(shift(1.0)) - value(shift(-1.0))) / (2 * FD_STEP)
    assert abs(fd - slope) <= FD_RTOL * abs(slope), (fd, slope)


def test_tiny_iterations_lower_the_loss(tiny):
    task, _, value_and_grad, _ = tiny
    params = task.init_params()
    opt_state = task.init_opt_state(params)
    history = []
    for _ in range(3):
        loss, g = value_and_grad(params)
        history.append(float(loss))
        params, opt_state = task.update(params, opt_state, g)
    final = float(value_and_grad(params)[0])
    assert final < history[0], (history, final)
    if task.name == "taco":  # the update ends with the projection
        np.testing.assert_array_equal(np.asarray(task.project(params)), np.asarray(params))


def test_tiny_actions(tiny):
    task = tiny[0]
    acts = task.actions(task.scene, task.init_params())
    assert isinstance(acts, scene.SceneAction)
    n = task.config.steps_per_segment
    if task.name == "taco":
        pos = np.asarray(acts.cloths[0])
        assert pos.shape == (task.n_steps, 2, 3)
        np.testing.assert_allclose(pos, np.broadcast_to(task.start_positions(), pos.shape), rtol=0, atol=0)
    else:
        a = np.asarray(acts.mpm)
        assert a.shape == (task.n_steps, 1, 3)
        np.testing.assert_array_equal(a.reshape((-1, n) + a.shape[1:]), np.repeat(a[::n, None], n, axis=1))


def test_towel_small_optimizer_clips_each_component_to_one_before_adam():
    """The small towel's optimiser is Adam on the gradient clipped element-wise to ±1 (the reference's clip)."""
    from types import SimpleNamespace

    cfg = tasks.get("towel").configs["small"]
    assert cfg.clip_value == 1.0
    opt = tasks.get("towel").optimizer(SimpleNamespace(config=cfg))  # only reads the config
    rng = np.random.default_rng(4)
    params = {"xy": jnp.zeros((10, 2)), "z": jnp.full(10, -60.0)}
    grads = [{"xy": jnp.asarray(rng.normal(0, 3, (10, 2))), "z": jnp.asarray(rng.normal(0, 30, 10))} for _ in range(3)]
    assert max(float(jnp.abs(g["z"]).max()) for g in grads) > 10  # components far beyond the clip
    clipped = [jax.tree.map(lambda a: jnp.clip(a, -1.0, 1.0), g) for g in grads]
    ref_cfg = dataclasses.replace(cfg, clip_value=None)
    ref = tasks.get("towel").optimizer(SimpleNamespace(config=ref_cfg))

    def run(o, gs):
        p, st = params, o.init(params)
        for g in gs:
            u, st = o.update(g, st, p)
            p = optax.apply_updates(p, u)
        return p

    got, want, raw = run(opt, grads), run(ref, clipped), run(ref, grads)
    for k in params:
        np.testing.assert_allclose(np.asarray(got[k]), np.asarray(want[k]), rtol=0, atol=1e-12)
    assert float(jnp.abs(got["z"] - raw["z"]).max()) > 1e-3  # the clip changes the iterates
