"""Loss terms of the manipulation tasks: Chamfer distance, pose and velocity terms.

Chamfer distance (SoftMAC's definition, squared distances, both directions)::

    CD(X, Y) = 1/|X| Σ_i min_j |x_i − y_j|² + 1/|Y| Σ_j min_i |x_i − y_j|²

This module computes it **exactly** and memory-safely: the nearest neighbour of
every point is found by a chunked brute-force search (``jax.lax.map`` over
chunks of ``chunk`` query points, each chunk against the whole other cloud:
``chunk × m × 3`` floats live at a time, never an ``n × m`` matrix), and the
distance is then recomputed from the gathered nearest points,
``|x_i − y_{j(i)}|²``.  The search has no gradient (its outputs are integer
indices); the recomputed distance carries the exact derivative of the min
wherever the nearest neighbour is unique, i.e. almost everywhere (the reference
code does the same: argmin without gradient).  Reverse mode stores only the
(n,) and (m,) indices and the gathered points: memory O(n + m), so 10k × 10k
clouds are cheap in memory (about 2 × 10⁸ distance evaluations per call).

The reference code *sums* over points; the means used here make the loss
independent of the particle count (so that the ``small`` and ``paper`` scales
of a task have comparable values).  At a fixed particle count the two differ by
a constant factor, which Adam ignores (it is invariant to a global scale of the
loss, up to its ε).

Pose and velocity terms (SoftMAC's pour): :func:`height_term`
``w (y − y*)²`` on a body's height and :func:`velocity_term`
``|v|² + w_ω |ω|²`` on its linear and angular velocity.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from softmac_jax.math import sum_last

#: Query points per chunk of the nearest-neighbour search (chunk × m × 3 floats
#: in flight: 256 × 10,000 × 3 × 4 B ≈ 31 MB in float32).
DEFAULT_CHUNK = 256


def nearest_index(x: jax.Array, y: jax.Array, chunk: int = DEFAULT_CHUNK) -> jax.Array:
    """Index of the nearest point of ``y`` for every point of ``x`` (exact, no gradient).

    Args:
      x: (n, d) query points.
      y: (m, d) points searched.
      chunk: query points per chunk (static); memory is O(chunk · m).
    Returns:
      (n,) int32 indices into ``y`` (the smallest index among exact ties).
    """
    x = jax.lax.stop_gradient(x)
    y = jax.lax.stop_gradient(y)
    n = x.shape[0]
    chunk = max(1, min(int(chunk), n))
    n_chunks = -(-n // chunk)
    pad = n_chunks * chunk - n
    xp = jnp.concatenate([x, jnp.broadcast_to(x[:1], (pad,) + x.shape[1:])]) if pad else x

    def search(xc):
        d2 = sum_last((xc[:, None, :] - y[None, :, :]) ** 2)
        return jnp.argmin(d2, axis=1).astype(jnp.int32)

    idx = jax.lax.map(search, xp.reshape((n_chunks, chunk) + x.shape[1:]))
    return idx.reshape(-1)[:n]


def nearest_sq_dist(x: jax.Array, y: jax.Array, chunk: int = DEFAULT_CHUNK) -> jax.Array:
    """(n,) squared distance from each point of ``x`` to the nearest point of ``y``.

    Differentiable in ``x`` and ``y`` (through the gathered nearest point).
    """
    idx = nearest_index(x, y, chunk)
    return sum_last((x - y[idx]) ** 2)


def chamfer(x: jax.Array, y: jax.Array, *, chunk: int = DEFAULT_CHUNK, reduction: str = "mean") -> jax.Array:
    """Chamfer distance between point clouds x (n, d) and y (m, d) [m²].

    Args:
      x, y: point clouds (same d).
      chunk: query points per chunk of the exact nearest-neighbour search.
      reduction: "mean" (default: mean over each cloud, summed over the two
        directions) or "sum" (the reference code's sums).
    Returns:
      () the Chamfer distance, exact (chunked brute force; module docstring).
    Raises:
      ValueError: mismatched dimensions, empty clouds or an unknown reduction.
    """
    if x.ndim != 2 or y.ndim != 2 or x.shape[1] != y.shape[1]:
        raise ValueError(f"chamfer: expected clouds (n, d) and (m, d), got {x.shape} and {y.shape}")
    if x.shape[0] == 0 or y.shape[0] == 0:
        raise ValueError("chamfer: empty point cloud")
    if reduction not in ("mean", "sum"):
        raise ValueError(f"chamfer: reduction must be 'mean' or 'sum', got {reduction!r}")
    a = nearest_sq_dist(x, y, chunk)
    b = nearest_sq_dist(y, x, chunk)
    if reduction == "sum":
        return jnp.sum(a) + jnp.sum(b)
    return jnp.mean(a) + jnp.mean(b)


def chamfer_dense(x: jax.Array, y: jax.Array, reduction: str = "mean") -> jax.Array:
    """The same Chamfer distance from the full n × m distance matrix (for tests, small clouds)."""
    d2 = jnp.sum((x[:, None, :] - y[None, :, :]) ** 2, axis=-1)
    a, b = jnp.min(d2, axis=1), jnp.min(d2, axis=0)
    if reduction == "sum":
        return jnp.sum(a) + jnp.sum(b)
    return jnp.mean(a) + jnp.mean(b)


def height_term(y: jax.Array, y_target, weight) -> jax.Array:
    """``weight · (y − y_target)²``: keeps a body at a height [m] (SoftMAC's pour pose term)."""
    return weight * (y - y_target) ** 2


def velocity_term(v: jax.Array, w: jax.Array, angular_weight=0.1) -> jax.Array:
    """``|v|² + angular_weight · |ω|²`` of a body's linear (3,) [m/s] and angular (3,) [rad/s] velocity."""
    return jnp.sum(v * v) + angular_weight * jnp.sum(w * w)


__all__ = ["DEFAULT_CHUNK", "nearest_index", "nearest_sq_dist", "chamfer", "chamfer_dense",
           "height_term", "velocity_term"]
