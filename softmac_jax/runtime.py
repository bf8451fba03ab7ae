"""Explicit runtime configuration of JAX's CPU backend (nothing here runs at import).

``import softmac_jax`` changes no global JAX or XLA setting.  On a CPU machine
you may opt in to the settings this project is tuned and benchmarked with by
calling :func:`configure_cpu` **before the first JAX computation** (before JAX
creates its CPU backend)::

    import softmac_jax
    softmac_jax.configure_cpu()          # first thing in a script or notebook

It does three things:

* **CPU devices.** It asks JAX for ``n_devices`` CPU devices (default
  ``min(cores, 2)``; ``jax_num_cpu_devices``).  On XLA:CPU one device does not
  spread one MPM substep over several cores well; splitting the particles over
  several CPU devices (``mpm.Model.particle_shards``, which ``mpm.make_model``
  picks from the number of local devices) does.  Code that never shards runs on
  the first device as before.
* **YNNPACK reductions off** (jaxlib 0.10.x only): it adds
  ``--xla_cpu_experimental_ynn_fusion_type=-reduce`` to ``XLA_FLAGS``.  jaxlib
  0.10's XLA:CPU hands reductions to YNNPACK by default, which was much slower
  than XLA's own loops for the short reductions of the MPM transfers (see
  ``docs/mpm.md``).  Other jaxlib releases may not know the flag (an unknown XLA
  flag aborts the process), so it is only added on 0.10.x.
* **XLA:CPU's MLIR fusion emitters off** (jaxlib 0.10.x only): it adds
  ``--xla_cpu_use_fusion_emitters=false``, so fusions are compiled by XLA's
  classic LLVM IR emitters.  The compiled programs compute the same values
  up to round-off (bit for bit on MPM rollouts; ulp-level differences
  elsewhere, which a chaotic optimisation can amplify) and run about as fast,
  but compile in roughly 40 % less time, which is most of the wall time of small scenes and of
  the test suite (``docs/mpm.md``).

None is applied when a JAX backend already exists (the call then returns the
reason in :class:`CpuConfig`), when the user already chose (``XLA_FLAGS`` sets the
flag or ``--xla_force_host_platform_device_count``, or ``JAX_NUM_CPU_DEVICES`` is
set), or when ``SOFTMAC_KEEP_XLA_FLAGS`` is set.  ``SOFTMAC_CPU_DEVICES=n``
overrides the default device count.  The ``softmac`` command and the benchmarks
call it; the test suite sets its own device count (``tests/conftest.py``).
"""

from __future__ import annotations

import dataclasses
import os

YNN_FLAG = "--xla_cpu_experimental_ynn_fusion_type=-reduce"
FUSION_EMITTERS_FLAG = "--xla_cpu_use_fusion_emitters=false"


@dataclasses.dataclass(frozen=True)
class CpuConfig:
    """What :func:`configure_cpu` did.

    Attributes:
      ynn_flag:  whether the YNN reduce flag was added to ``XLA_FLAGS``.
      fusion_emitters_flag: whether the fusion-emitters flag was added to ``XLA_FLAGS``.
      n_devices: the CPU device count requested from JAX (None: not changed).
      reasons:   why a setting was left alone (empty when both were applied).
    """

    ynn_flag: bool
    n_devices: int | None
    reasons: tuple[str, ...]
    fusion_emitters_flag: bool = False


def _jaxlib_version() -> str:
    try:
        from importlib.metadata import version

        return version("jaxlib")
    except Exception:  # noqa: BLE001
        return ""


def backend_exists() -> bool:
    """Whether JAX has already created a backend (settings then come too late)."""
    try:
        from jax._src import xla_bridge

        return bool(getattr(xla_bridge, "_backends", None))
    except Exception:  # noqa: BLE001
        return False


def _device_count(n_devices) -> int:
    env = os.environ.get("SOFTMAC_CPU_DEVICES")
    if n_devices is None and env:
        try:
            n_devices = int(env)
        except ValueError:
            raise ValueError(f"SOFTMAC_CPU_DEVICES: expected an integer, got {env!r}") from None
    if n_devices is None:
        n_devices = min(os.cpu_count() or 1, 2)
    if int(n_devices) != n_devices or n_devices < 1:
        raise ValueError(f"n_devices: must be an integer >= 1, got {n_devices!r}")
    return int(n_devices)


def _add_flag(flag: str, key: str, what: str, user_flags: str, reasons: list, declined) -> bool:
    """Append a jaxlib-0.10.x XLA flag to ``XLA_FLAGS`` unless declined (the reason given), the
    user's ``XLA_FLAGS`` already names ``key``, or jaxlib is another release; say why in ``reasons``."""
    if declined:
        reasons.append(declined)
    elif key in user_flags:
        reasons.append(f"XLA_FLAGS already sets {key}")
    elif not _jaxlib_version().startswith("0.10."):
        reasons.append(f"jaxlib {_jaxlib_version()!r} is not 0.10.x: {what} not added")
    else:
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + flag).strip()
        return True
    return False


def configure_cpu(n_devices: int | None = None, *, ynn_reduce: bool = False,
                  fusion_emitters: bool = False) -> CpuConfig:
    """Apply the project's XLA:CPU settings; call before the first JAX computation.

    Args:
      n_devices: CPU devices to ask JAX for (default: ``$SOFTMAC_CPU_DEVICES`` or
        ``min(cores, 2)``).
      ynn_reduce: keep YNNPACK's reduce fusions (default False: switch them off
        on jaxlib 0.10.x).
      fusion_emitters: keep XLA:CPU's MLIR fusion emitters (default False: switch
        them off on jaxlib 0.10.x, for shorter compilations).

    Returns:
      :class:`CpuConfig` saying what was applied and why anything was not.

    Raises:
      ValueError: a device count below 1 or not an integer.
    """
    n = _device_count(n_devices)
    reasons = []
    if os.environ.get("SOFTMAC_KEEP_XLA_FLAGS"):
        return CpuConfig(False, None, ("SOFTMAC_KEEP_XLA_FLAGS is set",))
    if backend_exists():
        return CpuConfig(False, None, ("a JAX backend already exists: call configure_cpu() before any JAX computation",))
    flags = os.environ.get("XLA_FLAGS", "")
    ynn = _add_flag(YNN_FLAG, "xla_cpu_experimental_ynn_fusion_type", "YNN flag", flags, reasons,
                    "ynn_reduce=True keeps YNNPACK's reduce fusions" if ynn_reduce else None)
    emitters = _add_flag(FUSION_EMITTERS_FLAG, "xla_cpu_use_fusion_emitters", "fusion-emitters flag", flags, reasons,
                         "fusion_emitters=True keeps XLA:CPU's MLIR fusion emitters" if fusion_emitters else None)
    devices = None
    if os.environ.get("JAX_NUM_CPU_DEVICES") or "xla_force_host_platform_device_count" in flags:
        reasons.append("the CPU device count is already set by the environment")
    else:
        import jax

        jax.config.update("jax_num_cpu_devices", n)
        devices = n
    return CpuConfig(ynn, devices, tuple(reasons), emitters)
