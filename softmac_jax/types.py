"""Pytree containers shared by every physics module.

The rule:

* **static** (``static_field``): counts, grid resolution, topology/index tables (as
  tuples), solver iteration counts, feature flags, enums. Hashable; changing one
  recompiles by design.
* **dynamic** (plain fields): anything that may be differentiated, vmapped or tuned
  (E, nu, friction, dt, masses, positions). Stored as ``jax.Array``.

Containers are frozen stdlib dataclasses registered with
``jax.tree_util.register_dataclass``; use ``obj.replace(field=value)`` to update.
"""

from __future__ import annotations

import dataclasses
from typing import Any, TypeVar

import jax

T = TypeVar("T")


def static_field(**kwargs: Any) -> Any:
    """A dataclass field that is pytree metadata (static under ``jax.jit``)."""
    return dataclasses.field(metadata=dict(static=True), **kwargs)


def _replace(self: T, **changes: Any) -> T:
    return dataclasses.replace(self, **changes)


def pytree_dataclass(cls: type[T]) -> type[T]:
    """Frozen dataclass + ``jax.tree_util.register_dataclass`` + ``.replace``.

    Fields made with :func:`static_field` become static metadata; all others are
    pytree leaves.
    """
    cls = dataclasses.dataclass(frozen=True)(cls)
    jax.tree_util.register_dataclass(cls)
    cls.replace = _replace  # type: ignore[attr-defined]
    return cls


def check_finite_params(params: Any, name: str = "params") -> None:
    """Raise ValueError naming the first leaf of ``params`` (a pytree) that holds NaN or
    inf.  Only concrete leaves are checked (host-side); traced ones (inside ``jit`` or
    ``grad``) pass, so the check costs nothing in a compiled step."""
    import numpy as np

    for path, leaf in jax.tree_util.tree_flatten_with_path(params)[0]:
        if isinstance(leaf, jax.core.Tracer):
            continue
        a = np.asarray(leaf)
        if np.issubdtype(a.dtype, np.inexact) and not np.isfinite(a).all():
            raise ValueError(f"{name}{jax.tree_util.keystr(path)}: contains NaN or inf")
