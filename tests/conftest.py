"""Shared test configuration.

64-bit types are enabled for the whole suite so that gradient tests can compare
against central finite differences in float64.  Library code never hard-codes a
dtype: float32 tests build float32 inputs explicitly and assert float32 outputs.

Two CPU devices, as ``softmac_jax.configure_cpu()`` asks for on a machine with >= 2
cores, so that the MPM particle sharding is tested
(tests/test_mpm_shard.py) whatever the core count.
"""

import gc
import os

import pytest

os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=2")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

#: An opt-in persistent XLA compilation cache: set this variable to a folder and the run's
#: processes (the pytest-xdist workers inherit it) share compiled programs through it. Off by
#: default (each run starts cold, as CI does).
CACHE_VAR = "SOFTMAC_TEST_XLA_CACHE"


def pytest_configure(config):
    # pytest-xdist's --dist loadfile hands out files largest-first by *test count* unless told
    # otherwise, which would put the few-test, slow files (tasks, notebooks) last and leave one
    # worker idle at the end; keep the collection order (slowest files first, see below).
    if hasattr(config.option, "loadscopereorder"):
        config.option.loadscopereorder = False
    path = os.environ.get(CACHE_VAR)
    if not path:
        return
    os.makedirs(path, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)  # small programs: not worth a file
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


@pytest.hookimpl(trylast=True)  # after pytest's own teardown (module-scoped fixtures are gone by then)
def pytest_runtest_teardown(item, nextitem):
    """After the last test of each file: drop JAX's compiled programs.

    Every XLA:CPU executable holds about 30 memory mappings for as long as a jit cache keeps
    it, and one pytest-xdist worker compiles well over a thousand programs in this suite; past
    the kernel's ``vm.max_map_count`` (65,530 by default) the next compilation aborts the
    process (seen three times in full-suite runs, on different tests).  Programs are not
    shared between files anyway, except by chance on the same worker.
    """
    if nextitem is None or nextitem.path != item.path or _n_mappings() > _MAX_MAPPINGS:
        jax.clear_caches()
        gc.collect()


#: Drop the compiled programs within a file too once the process holds this many mappings.
_MAX_MAPPINGS = 40_000


def _n_mappings() -> int:
    try:
        with open("/proc/self/maps", "rb") as f:
            return sum(1 for _ in f)
    except OSError:  # not Linux
        return 0


# The project's XLA:CPU settings (the YNN reduce flag on jaxlib 0.10.x; the device
# count above is left alone since XLA_FLAGS already sets it), as the CLI and the
# benchmarks apply them; importing softmac_jax itself changes nothing.
from softmac_jax.runtime import configure_cpu  # noqa: E402

configure_cpu()


#: The slowest files first (measured with --durations at HEAD), so that the two pytest-xdist
#: workers of ``--dist loadfile`` are not left with one long file at the end. Within a file the
#: order is unchanged; the sort is deterministic, so every worker collects the same order.
_SLOW_FIRST = ("test_tasks.py", "test_notebooks.py", "test_tasks_cloth.py", "test_tasks_franka.py", "test_scene.py",
               "test_scene_cloth.py", "test_float32.py", "test_cloth_collider.py", "test_contact.py", "test_cli.py",
               "test_cloth.py", "test_mpm.py", "test_articulated.py", "test_rigid_contact.py", "test_oracles.py",
               "test_contact_3d.py", "test_polar_path.py", "test_mpm_grads.py")


def pytest_collection_modifyitems(session, config, items):
    rank = {name: i for i, name in enumerate(_SLOW_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))


#: Set this variable to a file path and every test's process CPU time (user + system, all
#: threads, setup and teardown included) is appended to it as one JSON line: where the
#: suite's time goes, independent of the machine's load.
CPU_LOG_VAR = "SOFTMAC_TEST_CPU_LOG"


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
    path = os.environ.get(CPU_LOG_VAR)
    if not path:
        yield
        return
    import json
    import resource
    import time

    def cpu():
        r = resource.getrusage(resource.RUSAGE_SELF)
        return r.ru_utime + r.ru_stime

    if not _COMPILE_TIMES:
        jax.monitoring.register_event_duration_secs_listener(_record_compile_time)
        _COMPILE_TIMES["registered"] = 0.0
    before = dict(_COMPILE_TIMES)
    c0, t0 = cpu(), time.perf_counter()
    yield
    rec = {"test": item.nodeid, "cpu_s": round(cpu() - c0, 3), "wall_s": round(time.perf_counter() - t0, 3),
           "pid": os.getpid()}
    for key, name in _COMPILE_EVENTS.items():
        rec[key] = round(_COMPILE_TIMES.get(name, 0.0) - before.get(name, 0.0), 3)
    with open(path, "a") as f:
        f.write(json.dumps(rec) + "\n")


#: JAX's compile-stage duration events, summed per test in the CPU log (wall seconds).
_COMPILE_EVENTS = {"trace_s": "/jax/core/compile/jaxpr_trace_duration",
                   "lower_s": "/jax/core/compile/jaxpr_to_mlir_module_duration",
                   "compile_s": "/jax/core/compile/backend_compile_duration"}
_COMPILE_TIMES: dict = {}


def _record_compile_time(event, duration, **_):
    if event in _COMPILE_EVENTS.values():
        _COMPILE_TIMES[event] = _COMPILE_TIMES.get(event, 0.0) + duration
