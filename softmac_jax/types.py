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
