"""XLA:CPU options set before JAX creates its CPU backend (imported by the package).

YNNPACK reduce fusions: jaxlib 0.10.2's XLA:CPU hands reductions to YNNPACK by
default, and on this project's 2-core Xeon those were ~20x slower than XLA's own
loops (a (64000, 27, 3) -> (64000, 3) sum: 23.9 ms vs 1.1 ms; the MPM
forward+backward at 64^3 / 64k particles lost ~25 % of its time in them).  We
remove them with ``--xla_cpu_experimental_ynn_fusion_type=-reduce``.

CPU devices: XLA:CPU's intra-op threading of one device gained nothing for the
MPM substep on the 2-core machine (one core: 32 ms, two: 35 ms per 3D 64^3 /
64k-particle substep), while splitting the particles over two CPU devices
(``mpm.Model.particle_shards``) ran it 1.36x faster.  So JAX is asked for
``min(cores, 2)`` CPU devices (``jax_num_cpu_devices``; override with the
environment variable ``SOFTMAC_CPU_DEVICES``).  Code that never shards runs on
the first device as before.  Skipped when ``JAX_NUM_CPU_DEVICES`` or
``--xla_force_host_platform_device_count`` is set, or a backend exists.

The YNN flag is only added when: the jaxlib version is the benchmarked 0.10.x (other releases may
not know the flag, and an unknown XLA flag aborts the process), the user has not
set that flag, and ``SOFTMAC_KEEP_XLA_FLAGS`` is unset.  It has no effect if a
JAX backend was already initialised before ``import softmac_jax``; then
:func:`applied` says so.
"""

from __future__ import annotations

import os

FLAG = "--xla_cpu_experimental_ynn_fusion_type=-reduce"
_state = {"applied": False, "reason": ""}


def _jaxlib_version():
    try:
        from importlib.metadata import version

        return version("jaxlib")
    except Exception:  # noqa: BLE001
        return ""


def apply() -> None:
    flags = os.environ.get("XLA_FLAGS", "")
    if os.environ.get("SOFTMAC_KEEP_XLA_FLAGS"):
        _state["reason"] = "SOFTMAC_KEEP_XLA_FLAGS is set"
        return
    if "xla_cpu_experimental_ynn_fusion_type" in flags:
        _state["reason"] = "XLA_FLAGS already sets the YNN fusion types"
        return
    if not _jaxlib_version().startswith("0.10."):
        _state["reason"] = f"jaxlib {_jaxlib_version()!r} is not the benchmarked 0.10.x"
        return
    if _backend_exists():
        _state["reason"] = "a JAX backend was initialised before import softmac_jax"
        return
    os.environ["XLA_FLAGS"] = (flags + " " + FLAG).strip()
    _state["applied"] = True


def _backend_exists() -> bool:
    try:
        from jax._src import xla_bridge

        return bool(getattr(xla_bridge, "_backends", None))
    except Exception:  # noqa: BLE001
        return False


def apply_cpu_devices() -> None:
    if os.environ.get("SOFTMAC_KEEP_XLA_FLAGS") or os.environ.get("JAX_NUM_CPU_DEVICES"):
        return
    if "xla_force_host_platform_device_count" in os.environ.get("XLA_FLAGS", ""):
        return
    if _backend_exists():
        return
    n = os.environ.get("SOFTMAC_CPU_DEVICES")
    try:
        n = int(n) if n else min(os.cpu_count() or 1, 2)
    except ValueError:
        raise ValueError(f"SOFTMAC_CPU_DEVICES: expected an integer, got {n!r}") from None
    if n < 1:
        raise ValueError(f"SOFTMAC_CPU_DEVICES: must be >= 1, got {n}")
    import jax

    jax.config.update("jax_num_cpu_devices", n)


def applied() -> tuple[bool, str]:
    """(whether the flag was added, why not otherwise)."""
    return _state["applied"], _state["reason"]
