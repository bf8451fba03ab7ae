"""Tests of softmac_jax.tasks: losses, every task's scales, gradients, optimisation, resume.

Gradient tests run at the ``tiny`` scale in float64 (conftest enables x64).  Each
task's compiled loss-and-gradient is shared by the tests of that task (equal
tasks share compiled functions), so a task costs one compilation.
"""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from softmac_jax import scene, tasks
from softmac_jax.tasks import losses, runner
from softmac_jax.tasks.base import load_npz

TASKS = ("squeeze", "pour", "door")
#: The reference's sizes (facts §5): particles, coupled steps, MPM dx, optimisation variables.
PAPER = {"pour": (5000, 3000, 1 / 64, 900), "squeeze": (10000, 400, 1 / 64, 80), "door": (5400, 3000, 1 / 64, 300)}
FD_RTOL = 1e-4
#: Central-difference step relative to (1 + |param|).  The door's tiny loss is mostly its
#: constant part (slope 1e-7 on a loss of 0.017), so round-off needs a larger step there:
#: measured relative FD error 1.7e-7 at 1e-4, 5e-6 at 1e-5, 1.3e-4 at 1e-6 (round-off), 7.7
#: at 1e-3 (a contact kink within the step).
FD_STEP = {"door": 1e-4}


# ---------------------------------------------------------------------------
# Chamfer
# ---------------------------------------------------------------------------


def test_chamfer_chunked_equals_dense():
    """The chunked search is exact: value and gradient equal the dense n × m computation (round-off)."""
    rng = np.random.default_rng(0)
    x, y = jnp.asarray(rng.normal(size=(300, 3))), jnp.asarray(rng.normal(size=(257, 3)) + 0.3)
    for red in ("mean", "sum"):
        f_c = jax.value_and_grad(lambda a, b: losses.chamfer(a, b, chunk=64, reduction=red), argnums=(0, 1))
        f_d = jax.value_and_grad(lambda a, b: losses.chamfer_dense(a, b, reduction=red), argnums=(0, 1))
        (vc, gc), (vd, gd) = f_c(x, y), f_d(x, y)
        assert abs(float(vc) - float(vd)) <= 1e-13 * abs(float(vd))
        for a, b in zip(gc, gd):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-12, atol=1e-15)


def test_chamfer_10k_memory_safe_and_exact():
    """10k × 10k in float32: the compiled value-and-gradient needs far less than an n × m matrix,
    and the nearest distances match a brute-force numpy check on sampled points."""
    rng = np.random.default_rng(1)
    n = 10_000
    x = jnp.asarray(rng.uniform(size=(n, 3)), jnp.float32)
    y = jnp.asarray(rng.uniform(size=(n, 3)), jnp.float32)
    f = jax.jit(jax.value_and_grad(lambda a, b: losses.chamfer(a, b), argnums=(0, 1)))
    mem = f.lower(x, y).compile().memory_analysis()
    dense = n * n * 4  # one float32 n × m distance matrix
    if mem is not None:
        assert mem.temp_size_in_bytes < dense / 8
    val, (gx, gy) = f(x, y)
    assert np.isfinite(float(val)) and np.all(np.isfinite(np.asarray(gx))) and np.all(np.isfinite(np.asarray(gy)))
    d = np.asarray(jax.jit(losses.nearest_sq_dist)(x, y))
    xs, ys = np.asarray(x, np.float64), np.asarray(y, np.float64)
    for i in rng.choice(n, 40, replace=False):
        exact = np.min(np.sum((ys - xs[i]) ** 2, -1))
        assert abs(d[i] - exact) <= 1e-6 * max(exact, 1e-6)
    assert abs(float(val) - (d.mean() + np.asarray(losses.nearest_sq_dist(y, x)).mean())) < 1e-6 * float(val)


def test_chamfer_errors():
    with pytest.raises(ValueError, match="reduction"):
        losses.chamfer(jnp.zeros((3, 3)), jnp.zeros((3, 3)), reduction="max")
    with pytest.raises(ValueError, match="clouds"):
        losses.chamfer(jnp.zeros((3, 3)), jnp.zeros((3, 2)))


# ---------------------------------------------------------------------------
# Registry and scales
# ---------------------------------------------------------------------------


def test_registry():
    assert set(TASKS) <= set(tasks.names())
    for name in tasks.names():
        cls = tasks.get(name)
        assert cls.name == name and cls.summary and set(cls.configs) == set(tasks.SCALES)
    with pytest.raises(ValueError, match="unknown task 'nope'; available"):
        tasks.get("nope")
    with pytest.raises(ValueError, match="scale"):
        tasks.make("door", "huge")
    with pytest.raises(ValueError, match="seed"):
        tasks.make("door", "tiny", seed=-1)


@pytest.mark.parametrize("name", TASKS)
def test_paper_scale_builds_with_the_reference_sizes(name):
    task = tasks.make(name, "paper")
    n, t, dx, n_var = PAPER[name]
    assert task.scene.mpm.n_particles == n
    assert task.n_steps * task.scene.substeps * float(task.scene.mpm.dt) == pytest.approx(
        {"pour": 3.0, "squeeze": 0.4, "door": 3.0}[name])
    assert task.n_steps == t and task.scene.mpm.dx == pytest.approx(dx)
    assert sum(int(np.size(a)) for a in jax.tree.leaves(task.params_like())) == n_var
    acts = jax.eval_shape(lambda p: task.actions(task.scene, p), task.params_like())
    assert all(a.shape[0] == t for a in jax.tree.leaves(acts))


@pytest.mark.parametrize("name", TASKS)
def test_small_scale_forward_is_finite(name):
    task = tasks.make(name, "small")  # in the task's own precision
    if name == "pour":  # the glass and liquid weight as a constant wrench (init_params' dry run costs more)
        w = float(task.scene.bodies[0].params.body_mass[0] + jnp.sum(task.scene.mpm.materials.rho[0]
                                                                      * task.scene.mpm.particle_vol)) * 9.8
        p = task.params_like()
        params = {"force": p["force"].at[:, 1].set(w), "torque": p["torque"]}
    else:
        params = task.init_params()
    final, obs = task.simulate(task.actions(task.scene, params), every=task.n_steps)
    for leaf in jax.tree.leaves(final):
        assert np.all(np.isfinite(np.asarray(leaf)))
    assert obs["x"].shape == (2, task.scene.mpm.n_particles, 3)


# ---------------------------------------------------------------------------
# Gradients and optimisation at the tiny scale (float64)
# ---------------------------------------------------------------------------


@pytest.fixture(scope="module", params=TASKS)
def tiny(request, tmp_path_factory):
    task = tasks.make(request.param, "tiny", dtype="float64")
    cache = tmp_path_factory.mktemp(f"cache-{request.param}")
    return task, task.target(cache), cache


def test_tiny_gradient_matches_central_differences(tiny):
    task, target, _ = tiny
    p0 = task.init_params()
    loss, g = task.value_and_grad(p0, target)
    leaves, treedef = jax.tree.flatten(p0)
    rng = np.random.default_rng(3)
    d = jax.tree.unflatten(treedef, [jnp.asarray(rng.normal(size=a.shape)) * (1.0 + jnp.abs(a)) for a in leaves])
    slope = sum(float(jnp.vdot(a, b)) for a, b in zip(jax.tree.leaves(g), jax.tree.leaves(d)))
    assert abs(slope) > 0, "the tiny scene must have a non-zero gradient (contact within its few steps)"
    h = FD_STEP.get(task.name, 1e-6)
    shift = lambda s: jax.tree.map(lambda a, b: a + s * h * b, p0, d)  # noqa: E731
    value = lambda p: float(task.value_and_grad(p, target)[0])  # noqa: E731  (no second compilation)
    fd = (value(shift(1.0)) - value(shift(-1.0))) / (2 * h)
    assert abs(fd - slope) <= FD_RTOL * abs(slope), (fd, slope)
    assert np.isfinite(float(loss))


def test_tiny_iterations_lower_the_loss(tiny):
    task, target, _ = tiny
    params = task.init_params()
    opt_state = task.init_opt_state(params)
    history = []
    for _ in range(3):
        loss, g = task.value_and_grad(params, target)
        history.append(float(loss))
        params, opt_state = task.update(params, opt_state, g)
    final = float(task.value_and_grad(params, target)[0])
    assert final < history[0], (history, final)


def test_resume_equals_uninterrupted(tiny, tmp_path):
    task, _, cache = tiny
    kw = dict(cache_dir=cache, dtype="float64", quiet=True)
    full = runner.run(task.name, "tiny", 4, 0, tmp_path / "full", **kw)

    def stop(i, rec):
        if i == 1:
            raise KeyboardInterrupt

    part = runner.run(task.name, "tiny", 4, 0, tmp_path / "part", progress=stop, **kw)
    assert part["interrupted"] and part["iterations"] == 2
    assert json.loads((tmp_path / "part" / "run.json").read_text())["task"] == task.name
    resumed = runner.run(task.name, "tiny", 4, 0, tmp_path / "part", resume=True, **kw)
    assert resumed["iterations"] == 4 and not resumed["interrupted"]
    a, b = load_npz(tmp_path / "full" / "checkpoint.npz"), load_npz(tmp_path / "part" / "checkpoint.npz")
    assert set(a) == set(b) and int(b["iteration"]) == 4
    for k in a:
        np.testing.assert_allclose(np.asarray(b[k], float), np.asarray(a[k], float), rtol=1e-6, atol=1e-12)
    assert abs(resumed["final_loss"] - full["final_loss"]) <= 1e-6 * abs(full["final_loss"])
    log = [json.loads(x) for x in (tmp_path / "part" / "log.jsonl").read_text().splitlines()]
    assert [x["iter"] for x in log] == [0, 1, 2, 3]
    assert (tmp_path / "part" / "loss.png").exists()


def test_target_is_cached_and_rebuilt_when_missing(tiny):
    task, target, cache = tiny
    path = task.target_path(cache)
    assert path.exists()
    stored = load_npz(path)
    for k, v in target.items():
        np.testing.assert_array_equal(np.asarray(stored[k]), np.asarray(v))
    path.unlink()
    again = task.target(cache)
    assert path.exists()
    for k, v in target.items():
        np.testing.assert_allclose(np.asarray(again[k]), np.asarray(v), rtol=0, atol=0)


def test_actions_are_piecewise_constant(tiny):
    task, _, _ = tiny
    acts = task.actions(task.scene, task.init_params())
    assert isinstance(acts, scene.SceneAction)
    n = task.config.steps_per_segment
    for a in jax.tree.leaves(acts):
        a = np.asarray(a)
        assert a.shape[0] == task.n_steps
        np.testing.assert_array_equal(a.reshape((-1, n) + a.shape[1:]), np.repeat(a[::n, None], n, axis=1))


# ---------------------------------------------------------------------------
# Pour: pose tracking and the in-bowl measure
# ---------------------------------------------------------------------------


def test_pour_fraction_in_bowl():
    """Inside the bowl's outer surface and below its rim counts; above the rim, beside the bowl, below it not."""
    from softmac_jax.tasks import pour

    c = np.asarray(pour.BOWL_POS)
    inside = c + np.array([[0.0, -0.07, 0.0], [0.1, 0.0, 0.0], [0.0, 0.06, 0.125], [0.08, -0.04, 0.08]])
    outside = c + np.array([[0.0, 0.08, 0.0], [0.16, 0.0, 0.0], [0.0, -0.09, 0.0], [0.11, -0.07, 0.0]])
    assert pour.fraction_in_bowl(inside) == 1.0
    assert pour.fraction_in_bowl(outside) == 0.0
    assert pour.fraction_in_bowl(np.concatenate([inside, outside[:2]])) == pytest.approx(4 / 6)


@pytest.mark.parametrize("tiny", ["pour"], indirect=True)  # the module's pour fixture (not built again)
def test_pour_target_holds_the_glass_trajectory(tiny):
    """The target stores the controller run's glass COM and unit axis after every step; tracking
    covers the waypoints and every loss frame."""
    task, target, _ = tiny
    assert task.name == "pour"
    t = task.n_steps
    assert target["com"].shape == (t, 3) and target["axis"].shape == (t, 3)
    np.testing.assert_allclose(np.linalg.norm(np.asarray(target["axis"]), axis=-1), 1.0, rtol=0, atol=1e-12)
    # the tiny target trajectory barely starts within 8 steps of 2 ms: the glass is still near its start
    from softmac_jax.tasks import pour

    assert np.max(np.abs(np.asarray(target["com"]) - np.asarray(pour.GLASS_POS))) < 5e-3
    assert task.track_frames == tuple(sorted(set(task.config.track_frames) | set(task.loss_frames)))
    assert set(task.loss_frames) <= set(task.track_frames)
