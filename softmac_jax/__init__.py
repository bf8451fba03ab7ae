"""softmac_jax: differentiable soft bodies (MLS-MPM) coupled with articulated rigid
bodies and cloth, in pure JAX.  Re-implements SoftMAC (Liu et al., IROS 2024).

Modules:
  types        pytree dataclass helpers (static vs dynamic fields)
  math         gradient-safe math and the differentiable SVD used by MPM
  scan         checkpointed scans (none / every step / every K / nested sqrt(T))
  mpm          MLS-MPM core (2D/3D), materials, walls, rollouts
  sdf          signed distance functions of colliders (analytic and mesh)
  contact      MPM contact models (grid, particle penalty, forecast)
  articulated  reduced-coordinate articulated rigid bodies (articulated_build:
               programmatic builder; mjcf: lazy MuJoCo-based MJCF loader)
  cloth        implicit triangle-mesh cloth (mesh: host-side mesh builders)
  render       headless numpy renderer (PNG/GIF) and plots (_raster: kernels)
  validation   MPM validation cases (elastic bar, hydrostatic column, dam break,
               sand collapse) shared by tests and benchmarks
  cli          the ``softmac`` command

Physics modules import only types/math/scan and each other downwards
(contact -> mpm, sdf); nothing imports render or cli.
"""

from softmac_jax import _xla_flags

_xla_flags.apply()  # XLA:CPU options (see _xla_flags); before any backend is created
_xla_flags.apply_cpu_devices()  # CPU devices for mpm particle sharding (see _xla_flags)

__version__ = "0.1.0"
