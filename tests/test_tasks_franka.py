"""The "pour water with Franka" task (softmac_jax.tasks.pour_franka): build, hold by contact, gradients, descent."""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from softmac_jax import articulated, scene, tasks
from softmac_jax.tasks import pour_franka as pf


#: The tiny tests check compiled functions against themselves (gradient vs central differences
#: of the same program), so they compile at LLVM -O0 (as tests/test_tasks_cloth.py does).
FAST = dict(compiler_options={"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True})


@pytest.fixture(scope="module")
def tiny():
    return pf.PourFranka("tiny")


@pytest.fixture(scope="module")
def tiny_target(tiny):
    """A made-up target for the tiny gradient tests: the initial liquid moved 1 cm down and 5 mm
    along z, the bottle's start in the hand, and for the pose tracking the bottle's initial COM
    moved 5 mm up and its axis tipped by about 3° towards +x at every step.  (The forward-run
    target, ``tiny.target``, would compile one more program, the 8-step forward run, for nothing
    these tests check.)"""
    x = tiny.state0.mpm.x + jnp.asarray([0.0, -0.01, 0.005], tiny.dtype)
    bl = articulated.link_states(tiny.scene.bodies[1], tiny.state0.bodies[1])
    axis = bl.rot[0][:, 1] + jnp.asarray([0.05, 0.0, 0.0], tiny.dtype)
    t = tiny.n_steps
    return {"x": x, "rel0": pf.bottle_in_hand(tiny.scene, tiny.state0),
            "com": jnp.tile(bl.com[0] + jnp.asarray([0.0, 0.005, 0.0], tiny.dtype), (t, 1)),
            "axis": jnp.tile(axis / jnp.linalg.norm(axis), (t, 1))}


@pytest.fixture(scope="module")
def tiny_vg(tiny):
    """(params, target) -> (loss, gradient) of the tiny task, compiled once."""
    fn = jax.jit(lambda sc, s0, p, tg: jax.value_and_grad(lambda q: tiny.loss(q, tg, sc, s0))(p), **FAST)
    return lambda p, tg: fn(tiny.scene, tiny.state0, p, tg)


def test_registry_and_paper_scale_builds():
    assert "pour_franka" in tasks.names()
    task = tasks.make("pour_franka", scale="paper")
    assert task.scene.mpm.n_particles == 5000 and task.n_steps == 1500
    assert task.init_params().shape == (50, 7) and task.init_params().dtype == jnp.float64
    panda, bottle = task.scene.bodies
    assert panda.n_u == 9 and bottle.jnt_type == (articulated.FREE,)
    assert len(task.scene.body_pairs) == 1 and task.scene.body_pairs[0].b == 1


def test_grasp_pads_straddle_the_neck(tiny):
    """At q0 the two fingertip pads touch the groove from opposite sides, centred on the grasp point."""
    panda = tiny.scene.bodies[0]
    pos, _ = articulated.geom_poses(panda, tiny.state0.bodies[0])
    left, right = (np.asarray(pos[panda.geom_index(g)]) for g in ("left_pad4", "right_pad4"))
    rot = pf.hand_rotation()
    half = 0.0076  # pad half-thickness along the closing axis
    # pad centres: one groove radius plus a half-thickness from the bottle axis, on the hand's y axis
    for p, s in ((left, 1.0), (right, -1.0)):
        d = rot.T @ (p - np.asarray(pf.GRASP_POINT))
        assert abs(d[0]) < 1e-6 and abs(d[1] - s * (pf.NECK_RADIUS + half)) < 1e-4
        assert abs(d[2]) < 0.004  # the contact line lies within the pad (half-extent 8.25 mm)
    rel = np.asarray(pf.bottle_in_hand(tiny.scene, tiny.state0))
    np.testing.assert_allclose(rel, [-pf.GRASP_Y, 0.0, pf.GRASP_DEPTH], rtol=0, atol=1e-9)


def test_hold_by_contact_through_a_pour_tilt():
    """Tiny scale, 0.5 s: the bottle, held only by the pads' penalty contact, follows a lift and a
    143° wrist turn; the rollout is finite, the bottle's origin drifts less than 1.5 cm in the
    hand frame and the bottle really turns past 100°."""
    cfg = dataclasses.replace(pf.PourFranka.configs["tiny"], n_steps=500, steps_per_segment=50, loss_start=500,
                              loss_stride=10, pose_times=(0.02, 0.1, 0.45), lift=0.03, tilt=2.5,
                              points_per_geom=300)

    class Long(pf.PourFranka):
        configs = {"tiny": cfg}

    task = Long("tiny")
    sc = task.scene

    @functools.partial(jax.jit, **FAST)
    def run(sc, s0, acts):
        final, rel = scene.rollout(sc, s0, acts, observe=lambda s: pf.bottle_in_hand(sc, s))
        return final, rel

    final, rel = run(sc, task.state0, task.target_actions(sc))
    for leaf in jax.tree.leaves(final):
        assert np.all(np.isfinite(np.asarray(leaf)))
    rel0 = np.asarray(pf.bottle_in_hand(sc, task.state0))
    slip = np.linalg.norm(np.asarray(rel) - rel0, axis=-1)
    assert slip.max() < 0.015, slip.max()
    axis = np.asarray(articulated.link_states(sc.bodies[1], final.bodies[1]).rot[0])[:, 1]
    assert np.degrees(np.arccos(axis[1])) > 100.0


def test_tiny_gradient_matches_central_differences(tiny, tiny_target, tiny_vg):
    p = tiny.init_params()
    loss, g = tiny_vg(p, tiny_target)
    v = jnp.asarray(np.random.default_rng(0).normal(size=p.shape))
    eps = 1e-5
    fd = (float(tiny_vg(p + eps * v, tiny_target)[0]) - float(tiny_vg(p - eps * v, tiny_target)[0])) / (2 * eps)
    ad = float(jnp.vdot(g, v))
    assert np.isfinite(float(loss)) and abs(ad) > 0
    assert abs(ad - fd) <= 1e-4 * abs(fd), (ad, fd)


def test_tiny_iterations_lower_the_loss(tiny, tiny_target, tiny_vg):
    p = tiny.init_params()
    opt = tiny.init_opt_state(p)
    losses = []
    for _ in range(4):
        loss, g = tiny_vg(p, tiny_target)
        losses.append(float(loss))
        p, opt = tiny.update(p, opt, g)
    assert losses[-1] < losses[0], losses


def test_wrist_only_parameters_and_tank_fraction(tiny):
    """With ``free_joints=(6,)`` (the small scale's choice) the parameters are the wrist's targets
    alone and the other six joints keep the initial targets; ``fraction_in_tank`` counts the
    points inside the tank's inner radius between its floor and its rim."""
    import copy

    task = copy.copy(tiny)
    task.config = dataclasses.replace(tiny.config, free_joints=(6,))
    full0 = task.initial_targets()
    p = task.init_params()
    assert p.shape == (task.n_segments, 1)
    np.testing.assert_array_equal(np.asarray(task.full_targets(p)), full0)
    moved = np.asarray(task.full_targets(p + 0.3))
    np.testing.assert_allclose(moved[:, 6], full0[:, 6] + 0.3, rtol=0, atol=1e-15)
    np.testing.assert_array_equal(moved[:, :6], full0[:, :6])
    c = tiny.tank_center()
    pts = np.array([c + [0.0, 0.05, 0.0], c + [pf.TANK_RADIUS - 0.005, 0.1, 0.0],  # inside
                    c + [pf.TANK_RADIUS + 0.005, 0.05, 0.0], c + [0.0, pf.TANK_HEIGHT + 0.01, 0.0]])  # beside, above
    assert tiny.fraction_in_tank(pts) == 0.5


def test_ramp_weights_interpolate_between_segment_mid_times():
    """``ramp_weights`` (the small scale's piecewise-linear servo targets): each row sums to 1, the
    sequence passes through each segment's value at its mid-time, holds the first and the last
    value outside the mid-times and is linear in between."""
    n, s = 4, 3
    w = pf.ramp_weights(s, n)
    assert w.shape == (s * n, s)
    np.testing.assert_allclose(w.sum(1), 1.0, rtol=0, atol=1e-15)
    vals = np.array([1.0, 3.0, -1.0])
    seq = w @ vals
    # step i has time (i + 1) dt; segment k's mid-time is (k n + (n + 1) / 2) dt, between steps 2 and 3 of it
    np.testing.assert_allclose(seq[:2], 1.0)
    np.testing.assert_allclose(seq[-2:], -1.0)
    np.testing.assert_allclose(seq[2:6], [1.25, 1.75, 2.25, 2.75])
    np.testing.assert_allclose(seq[6:10], [2.5, 1.5, 0.5, -0.5])
