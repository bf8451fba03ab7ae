"""Helpers shared by the benchmark scripts: environment record, timing, JSON out."""

from __future__ import annotations

import json
import os
import platform
import time
from pathlib import Path
from typing import Any, Callable

import softmac_jax

#: Where results go: ``$SOFTMAC_BENCH_RESULTS`` if set (the suite's runs), else ``benchmarks/results``.
RESULTS = Path(os.environ.get("SOFTMAC_BENCH_RESULTS") or Path(__file__).resolve().parent / "results")

#: The benchmarks run with the project's XLA:CPU settings (see softmac_jax.runtime);
#: every result records what was applied in its environment block.
CPU_CONFIG = softmac_jax.configure_cpu()


def environment() -> dict[str, Any]:
    """Versions and device, recorded with every benchmark result."""
    import jax
    import jaxlib

    dev = jax.devices()[0]
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return dict(
        jax=jax.__version__,
        jaxlib=jaxlib.__version__,
        device=f"{dev.platform}:{getattr(dev, 'device_kind', '')}",
        n_devices=len(jax.devices()),
        cpu=cpu,
        n_cpu=os.cpu_count(),
        python=platform.python_version(),
        xla_flags=os.environ.get("XLA_FLAGS", ""),
        cpu_config=dict(ynn_flag=CPU_CONFIG.ynn_flag, n_devices=CPU_CONFIG.n_devices,
                        reasons=list(CPU_CONFIG.reasons)),
        loadavg=os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
        time=time.strftime("%Y-%m-%dT%H:%M:%S"),
    )


def timeit(fn: Callable[[], Any], repeat: int = 3, warmup: int = 1) -> float:
    """Best wall time in seconds of ``fn()`` (which must block until done)."""
    for _ in range(warmup):
        fn()
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def write_json(name: str, payload: dict[str, Any]) -> Path:
    RESULTS.mkdir(parents=True, exist_ok=True)
    path = RESULTS / f"{name}.json"
    payload = dict(environment=environment(), **payload)
    path.write_text(json.dumps(payload, indent=2, default=float))
    print(f"wrote {path}")
    return path


def print_table(rows: list[dict[str, Any]], columns: list[str] | None = None) -> None:
    """Print rows (dicts) as an aligned text table."""
    if not rows:
        return
    columns = columns or list(dict.fromkeys(k for r in rows for k in r))  # every row's keys, first-seen order
    fmt = lambda v: f"{v:.4g}" if isinstance(v, float) else str(v)  # noqa: E731
    width = {c: max(len(c), *(len(fmt(r.get(c, ""))) for r in rows)) for c in columns}
    print("  ".join(c.ljust(width[c]) for c in columns))
    print("  ".join("-" * width[c] for c in columns))
    for r in rows:
        print("  ".join(fmt(r.get(c, "")).ljust(width[c]) for c in columns))
