"""softmac_jax: differentiable soft bodies (MLS-MPM) coupled two-way with articulated
rigid bodies and cloth, in pure JAX.  Re-implements SoftMAC (Liu et al., IROS 2024).

Every engine follows one contract (see the README's table)::

    state = engine.step(model, state, action=None, f_ext=None)
    final, observations = engine.rollout(model, state, actions, f_ext, checkpoint=..., observe=...)
    params = engine.get_params(model); model = engine.apply_params(model, params)

Modules (``import softmac_jax as sm`` gives ``sm.mpm``, ``sm.cloth``, ...):

  types        pytree dataclass helpers (static vs dynamic fields)
  math         gradient-safe math and the differentiable SVD used by MPM
  scan         checkpointed scans (none / every step / every K / nested sqrt(T))
  mpm          MLS-MPM engine (2D/3D): materials, walls, control groups, rollouts
  sdf          signed distance functions of colliders (analytic and mesh)
  articulated  reduced-coordinate articulated rigid bodies with collision geoms
  articulated_build, mjcf   host-side builders (programmatic; MJCF/URDF via MuJoCo)
  cloth        implicit triangle-mesh cloth (mesh: host-side mesh builders)
  contact      the MPM contact stage (grid, particle penalty, forecast models)
  tracing      penetration tracing of particles against cloth
  render       headless numpy renderer (PNG/GIF) and plots
  validation   MPM validation cases (elastic bar, hydrostatic column, dam break, sand)
  runtime      ``configure_cpu()``: the explicit XLA:CPU settings (never applied at import)

Import direction: types/math/scan -> engines (mpm, sdf, articulated, cloth) -> contact,
tracing -> scene -> tasks -> cli; render stands apart.  Importing the package changes no
JAX or XLA setting.
"""

from __future__ import annotations

import importlib

from softmac_jax import types, math, scan  # noqa: F401  (math shadows nothing: use sm.math)
from softmac_jax import mpm, sdf, articulated, articulated_build, cloth, mesh  # noqa: F401
from softmac_jax import contact  # noqa: F401
from softmac_jax.runtime import configure_cpu  # noqa: F401

__version__ = "0.1.0"

# Modules with heavier or optional dependencies load on first access.
_LAZY = ("render", "mjcf", "validation", "tracing", "scene", "tasks", "cli")


def __getattr__(name):
    if name in _LAZY:
        return importlib.import_module(f"softmac_jax.{name}")
    raise AttributeError(f"module 'softmac_jax' has no attribute {name!r}")


__all__ = ["types", "math", "scan", "mpm", "sdf", "articulated", "articulated_build", "cloth",
           "mesh", "contact", "configure_cpu", *_LAZY]
