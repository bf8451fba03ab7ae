"""Particle sharding of the MPM substep (``Model.particle_shards``).

With k shards, ``mpm.step`` runs the particle stages on n/k particles per
device and sums the k grids (psum); the result must equal the unsharded step
up to the reordering of the grid sum, and so must every gradient (the psum's
transpose is a psum of the grid cotangent).  The suite runs with two CPU
devices (tests/conftest.py), as the package does by default on a 2-core CPU.

Scene: a 3D block of Neo-Hookean and liquid particles (no SVD: quick to
compile; 16^3 grid, 216 particles) with two control groups, float64; the
sharded model is the same model with ``particle_shards=2`` forced (the automatic choice only shards scenes of
>= ``mpm.SHARD_MIN_PARTICLES`` per device).
"""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from softmac_jax import mpm
from softmac_jax.mpm import Material

N_STEPS = 20
# Sharded vs unsharded: the same arithmetic but the grid is summed in another
# order (two partial grids, then their sum): float64 round-off, amplified a
# little by N_STEPS = 20 substeps of elastic dynamics.
STATE_ATOL = 1e-12
GRAD_RTOL = 1e-10

pytestmark = pytest.mark.skipif(len(jax.local_devices()) < 2, reason="needs 2 local devices (tests/conftest.py sets 2)")


def _scene(n_groups=2):
    x, vol = mpm.sample_box([0.4] * 3, [0.6] * 3, 1.0 / 16, 2, jitter=0.5, seed=3)
    rng = np.random.default_rng(3)
    mat = rng.permutation(len(x)) % 2
    grp = (np.arange(len(x)) % 3) - 1  # groups -1, 0, 1
    v = 0.3 * rng.normal(size=x.shape)
    model = mpm.make_model(dim=3, n_grid=16, dt=2e-4, materials=[dict(kind=Material.NEO_HOOKEAN, E=1e3), dict(kind=Material.LIQUID, E=1e3)],
                           particle_x=x, particle_vol=vol, particle_material=mat, particle_group=grp,
                           n_groups=n_groups, particle_v=v, particle_shards=1)
    return model, mpm.init_state(model, x, v)


MODEL1, STATE = _scene()
MODEL2 = MODEL1.replace(particle_shards=2)
ACTIONS = jnp.asarray(np.random.default_rng(4).normal(size=(N_STEPS, 2, 3)) * 1e-3)


@jax.jit
def _roll(model, state, actions):
    return mpm.rollout(model, state, actions)[0]


def _loss(params, v0, actions, model, checkpoint):
    model = mpm.apply_params(model, params)
    final = mpm.rollout(model, STATE.replace(v=v0), actions, checkpoint=checkpoint)[0]
    w = jnp.sin(jnp.arange(final.x.size, dtype=final.x.dtype)).reshape(final.x.shape)
    return jnp.sum(w * final.x) + jnp.sum(final.F[:, 0, 0])


_grad = jax.jit(jax.grad(_loss, argnums=(0, 1, 2)), static_argnames=("checkpoint",))


def test_sharded_rollout_equals_unsharded():
    a = _roll(MODEL1, STATE, ACTIONS)
    b = _roll(MODEL2, STATE, ACTIONS)
    chex.assert_trees_all_close((b.x, b.v, b.F, b.C), (a.x, a.v, a.F, a.C), rtol=0, atol=STATE_ATOL)
    # the particles did move (the comparison is not of a trivial state)
    assert float(jnp.max(jnp.abs(a.x - STATE.x))) > 1e-4


def test_sharded_gradients_equal_unsharded():
    """Gradients w.r.t. material parameters, initial velocities and actions,
    through a nested-sqrt checkpointed rollout."""
    ga = _grad(mpm.get_params(MODEL1), STATE.v, ACTIONS, MODEL1, "sqrt")
    gb = _grad(mpm.get_params(MODEL2), STATE.v, ACTIONS, MODEL2, "sqrt")
    for name, a, b in zip(("params", "v0", "actions"), ga, gb):
        for la, lb in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
            scale = max(float(jnp.max(jnp.abs(la))), 1e-300)
            np.testing.assert_allclose(lb, la, rtol=0, atol=GRAD_RTOL * scale, err_msg=name)
    for g in (ga[0].materials.E, ga[1], ga[2]):  # the compared gradients are not trivially zero
        assert float(jnp.max(jnp.abs(g))) > 1e-9


N_F_EXT = 5
F_EXT = jnp.asarray(np.random.default_rng(5).normal(size=(N_F_EXT, MODEL1.n_particles, 3)) * 1e-3)


def _f_ext_loss(f_ext, model):
    final = mpm.rollout(model, STATE, ACTIONS[:N_F_EXT], f_ext)[0]
    w = jnp.cos(jnp.arange(final.x.size, dtype=final.x.dtype)).reshape(final.x.shape)
    return jnp.sum(w * final.x) + jnp.sum(w * final.v)


_f_ext_value_and_grad = jax.jit(jax.value_and_grad(_f_ext_loss))


def test_sharded_f_ext_equals_unsharded():
    """Per-particle forces are split with the particles (and their gradient gathered back)."""
    va, ga = _f_ext_value_and_grad(F_EXT, MODEL1)
    vb, gb = _f_ext_value_and_grad(F_EXT, MODEL2)
    np.testing.assert_allclose(float(vb), float(va), rtol=STATE_ATOL)
    scale = float(jnp.max(jnp.abs(ga)))
    assert scale > 1e-9 and ga.shape == F_EXT.shape
    np.testing.assert_allclose(gb, ga, rtol=0, atol=GRAD_RTOL * scale)


def test_sharded_step_under_vmap():
    """A batch of two scenes (different initial velocities), sharded inside vmap."""
    vs = jnp.stack([STATE.v, -STATE.v])
    batched = jax.jit(jax.vmap(lambda v: mpm.rollout(MODEL2, STATE.replace(v=v), n_steps=10)[0].x))(vs)
    # one compilation for both scenes (a jax.jit per loop iteration compiled twice)
    unbatched = jax.jit(lambda v: mpm.rollout(MODEL1, STATE.replace(v=v), n_steps=10)[0].x)
    for i in range(2):
        np.testing.assert_allclose(batched[i], unbatched(vs[i]), rtol=0, atol=STATE_ATOL)


def test_default_particle_shards():
    k = len(jax.local_devices())
    n_min = mpm.SHARD_MIN_PARTICLES
    assert mpm.default_particle_shards(k * n_min) == k
    assert mpm.default_particle_shards(k * n_min - k) == 1  # shards too small
    assert mpm.default_particle_shards(2 * n_min + 1) == 1  # odd: does not split
    assert MODEL1.particle_shards == 1


def test_bad_particle_shards():
    x, vol = mpm.sample_box([0.4] * 3, [0.6] * 3, 1.0 / 16, 2)
    kw = dict(dim=3, n_grid=16, dt=2e-4, materials=[dict(kind="elastic", E=1e3)])
    with pytest.raises(ValueError, match="particle_shards"):
        mpm.make_model(particle_x=x[:-1], particle_vol=vol[:-1], particle_shards=2, **kw)  # 215 particles
    kw["particle_vol"] = vol
    with pytest.raises(ValueError, match="particle_shards"):
        mpm.make_model(particle_x=x, particle_shards=0, **kw)
    with pytest.raises(ValueError, match="particle_shards"):
        mpm.make_model(particle_x=x, particle_shards=len(jax.local_devices()) + 2, **kw)
