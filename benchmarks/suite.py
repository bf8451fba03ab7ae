"""The benchmark suite behind ``softmac bench``: every benchmark script as one part, one summary.

Each part is one of the scripts of this folder, run in its own Python process (its own XLA
settings and memory; one part failing does not stop the others), with the result directory set
through ``SOFTMAC_BENCH_RESULTS`` so that a ``--quick`` run never overwrites the full results in
``benchmarks/results/``.  After the parts ran, the suite reads the JSON files each wrote and writes

* ``suite.json`` (or ``suite_quick.json``): the environment (machine, JAX version, date, load),
  and per part its status, return code, wall time, result files and headline figures;
* a summary table on stdout (part, status, seconds, figures).

``docs/benchmarks.md`` shows the latest full figures; :func:`markdown_table` renders its table from
a suite JSON.

    python -m benchmarks.suite [--quick] [--only NAME ...] [--out DIR] [--list]
    softmac bench [--quick] [--only NAME ...] [--out DIR] [--list]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Callable, Optional

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent

#: Fields every part record of the suite JSON carries (the docs table shows these).
PART_FIELDS = ("name", "title", "status", "returncode", "wall_s", "loadavg_start", "loadavg_end",
               "results", "figures", "argv")
#: Fields of the suite JSON's top level.
SUITE_FIELDS = ("suite", "quick", "environment", "parts", "total_wall_s", "n_failed")


@dataclasses.dataclass(frozen=True)
class Part:
    """One benchmark script of the suite.

    Attributes:
      script: file name in ``benchmarks/``.
      title: one line for the table.
      quick: extra arguments of a ``--quick`` suite run (a few seconds to a minute).
      full: extra arguments of a full run.
      in_quick: whether ``--quick`` runs it at all (some have no cheap form).
      figures: f(results: {file stem: payload}) -> {figure: value} (headline numbers).
    """

    script: str
    title: str
    quick: tuple = ("--quick",)
    full: tuple = ()
    in_quick: bool = True
    figures: Optional[Callable[[dict], dict]] = None


def _rows(payload, key):
    v = payload.get(key, [])
    return v if isinstance(v, list) else []


def _fig_throughput(res: dict) -> dict:
    out = {}
    for payload in res.values():
        for r in _rows(payload, "jax_rows"):
            if r.get("fwd_particle_substeps_per_s"):
                k = f"{r.get('scene')}/{r.get('dtype')}/{r.get('p2g_mode')} fwd particle-substeps/s"
                out[k] = r["fwd_particle_substeps_per_s"]
        for r in _rows(payload, "ratios"):
            if isinstance(r, dict):
                for k, v in r.items():
                    if isinstance(v, (int, float)) and "ratio" in k:
                        out[f"{r.get('scene', '')} {k}"] = v
    return out


def _fig_summary(res: dict) -> dict:
    out = {}
    for stem, payload in res.items():
        s = payload.get("summary")
        if isinstance(s, dict):
            for k, v in s.items():
                if isinstance(v, (int, float, bool, str)):
                    out[k] = v
                elif isinstance(v, dict):
                    for k2, v2 in v.items():
                        if isinstance(v2, (int, float, bool, str)):
                            out[f"{k}.{k2}"] = v2
    return out


def _fig_coupled(res: dict) -> dict:
    out = {}
    for payload in res.values():
        mo = payload.get("mpm_only")
        if isinstance(mo, dict) and "ratio" in mo:
            out["scene/mpm ratio (MPM-only)"] = mo["ratio"]
        for r in _rows(payload, "grad_error"):
            k = f"{r['scene']} {r['scheme']} grad rel err (max)"
            out[k] = max(out.get(k, 0.0), float(r.get("rel_err_vs_fd_ours", 0.0)))
        for r in _rows(payload, "batch"):
            if r.get("batch") == 8 and "speedup" in r:
                out["batch 8 speed-up"] = r["speedup"]
    return out


def _fig_tracing(res: dict) -> dict:
    out = {}
    for payload in res.values():
        for key in ("cost", "rows"):
            for r in _rows(payload, key):
                if "overhead_ratio" in r:
                    out[f"{r.get('kind', '')} n={r.get('n_particles')} overhead/MPM substep"] = r["overhead_ratio"]
    return out


def _fig_memory(res: dict) -> dict:
    out = {}
    for payload in res.values():
        for r in _rows(payload, "rows"):
            if r.get("peak_rss_gib") is not None:
                out[f"{r.get('policy')} T={r.get('n_steps')} peak GiB"] = r["peak_rss_gib"]
    return out


def _fig_rows_finite(res: dict) -> dict:
    n = sum(len(_rows(p, "rows")) for p in res.values())
    return {"rows": n} if n else {}


#: The parts, in the order they run.
PARTS = {
    "stability": Part("stability.py", "largest stable dt per material, stiffness sweep, long run, random scenes",
                      figures=_fig_summary),
    "grad_horizon": Part("grad_horizon.py", "float32 vs float64 gradient against horizon, per material",
                         figures=_fig_summary, in_quick=False),
    "mpm_validation": Part("mpm_validation.py", "MPM vs analytic/experimental: bar period, hydrostatic, dam break, "
                           "sand", figures=_fig_summary),
    "mpm_throughput": Part("mpm_throughput.py", "MPM substep throughput (JAX vs Taichi/Warp peers)",
                           quick=("--quick", "--no-peers"), figures=_fig_throughput),
    "mpm_memory": Part("mpm_memory.py", "peak memory of the gradient vs checkpoint policy",
                       quick=("--quick",), figures=_fig_memory),
    "coupled": Part("coupled.py", "coupled F(s, a): MPM-only overhead, stages, gradient error, batching",
                    quick=("--quick", "--only", "mpm_only", "grad_error"), figures=_fig_coupled),
    "tracing": Part("tracing.py", "penetration tracing cost vs particles near the cloth", figures=_fig_tracing),
    "cloth": Part("cloth.py", "implicit cloth step and gradient", figures=_fig_rows_finite, in_quick=False),
    "cloth_contact": Part("cloth_contact.py", "Fig. 2b towel on plasticine, Moebius strip, contact cost",
                          figures=_fig_tracing, in_quick=False),
    "articulated": Part("articulated.py", "articulated step and gradient vs MuJoCo", figures=_fig_rows_finite,
                        in_quick=False),
    "contact_table2": Part("contact_table2.py", "Table II ring in a shaking container, three contact models",
                           figures=_fig_rows_finite, in_quick=False),
    "contact_rebound": Part("contact_rebound.py", "rebound of a dropped block per contact model",
                            figures=_fig_rows_finite, in_quick=False),
    "contact_incline": Part("contact_incline.py", "block on an incline vs Coulomb friction",
                            figures=_fig_rows_finite, in_quick=False),
    "contact_alpha": Part("contact_alpha.py", "forecast contact's alpha sweep", figures=_fig_rows_finite,
                          in_quick=False),
    "contact_glass": Part("contact_glass.py", "liquid in a moving glass per contact model",
                          figures=_fig_rows_finite, in_quick=False),
    "render_speed": Part("render_speed.py", "headless renderer frames per second", figures=_fig_rows_finite,
                         in_quick=False),
    "rigid_contact": Part("rigid_contact.py", "rigid-rigid contact: rest, pinch hold/slip, Panda hold vs analytic, "
                          "cost", quick=("--quick", "--only", "rest", "pinch"), figures=_fig_summary),
}


def environment() -> dict:
    """The machine and versions (without importing JAX in this process)."""
    code = ("import json, benchmarks._common as c; print(json.dumps(c.environment()))")
    try:
        out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300,
                             env=dict(os.environ, PYTHONPATH=str(ROOT)))
        return json.loads(out.stdout.strip().splitlines()[-1])
    except Exception as e:  # noqa: BLE001  (recorded, the suite goes on)
        return dict(error=f"environment: {e}")


def _load():
    return os.getloadavg()[0] if hasattr(os, "getloadavg") else None


def run_part(name: str, part: Part, quick: bool, out_dir: Path, log=print) -> dict:
    """Run one part's script in a subprocess; returns its record (see PART_FIELDS)."""
    argv = list(part.quick if quick else part.full)
    cmd = [sys.executable, str(HERE / part.script)] + argv
    before = {p: p.stat().st_mtime for p in out_dir.glob("*.json")}
    env = dict(os.environ, SOFTMAC_BENCH_RESULTS=str(out_dir), PYTHONPATH=str(ROOT))
    load0, t0 = _load(), time.perf_counter()
    log(f"[bench] {name}: {' '.join(cmd[1:])}")
    proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    (out_dir / f"{name}.log").write_text(proc.stdout + "\n--- stderr ---\n" + proc.stderr)
    written = sorted(p for p in out_dir.glob("*.json")
                     if p.name not in ("suite.json", "suite_quick.json") and before.get(p) != p.stat().st_mtime)
    results = {}
    for p in written:
        try:
            results[p.stem] = json.loads(p.read_text())
        except json.JSONDecodeError:
            pass
    figures = {}
    if part.figures is not None and results:
        try:
            figures = part.figures(results)
        except Exception as e:  # noqa: BLE001
            figures = {"figures_error": repr(e)}
    status = "ok" if proc.returncode == 0 and written else ("no result" if proc.returncode == 0 else "failed")
    return dict(name=name, title=part.title, status=status, returncode=proc.returncode, wall_s=round(wall, 2),
                loadavg_start=load0, loadavg_end=_load(), results=[p.name for p in written], figures=figures,
                argv=argv)


def run(quick: bool = False, only=None, out_dir=None, log=print) -> dict:
    """Run the suite; returns the suite record and writes it as JSON into ``out_dir``.

    Args:
      quick: the parts' quick forms, only the parts with ``in_quick``.
      only: names of parts to run (default: all of the mode).
      out_dir: result directory (default ``benchmarks/results`` for a full run,
        ``benchmarks/results/quick`` for ``--quick``).
    Raises:
      ValueError: an unknown part name.
    """
    names = list(only) if only else [n for n, p in PARTS.items() if p.in_quick or not quick]
    unknown = [n for n in names if n not in PARTS]
    if unknown:
        raise ValueError(f"unknown benchmark part(s) {', '.join(unknown)}; available: {', '.join(PARTS)}")
    out_dir = Path(out_dir) if out_dir is not None else HERE / "results" / ("quick" if quick else "")
    out_dir.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    env = environment()
    parts = [run_part(n, PARTS[n], quick, out_dir, log) for n in names]
    record = dict(suite="softmac_jax benchmarks", quick=quick, environment=env, parts=parts,
                  total_wall_s=round(time.perf_counter() - t0, 2),
                  n_failed=sum(p["status"] != "ok" for p in parts))
    path = out_dir / ("suite_quick.json" if quick else "suite.json")
    path.write_text(json.dumps(record, indent=2, default=float))
    log(f"[bench] wrote {path}")
    return record


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def table(record: dict, max_figures: int = 4) -> str:
    """The summary table (text) of a suite record."""
    lines = [f"{'part':16s} {'status':9s} {'s':>8s}  figures"]
    for p in record["parts"]:
        figs = "; ".join(f"{k} = {_fmt(v)}" for k, v in list(p["figures"].items())[:max_figures])
        lines.append(f"{p['name']:16s} {p['status']:9s} {p['wall_s']:8.1f}  {figs}")
    env = record.get("environment", {})
    lines.append(f"total {record['total_wall_s']:.1f} s; jax {env.get('jax')} on {env.get('device')} "
                 f"({env.get('cpu')}, {env.get('n_cpu')} cores), {env.get('time')}")
    return "\n".join(lines)


def markdown_table(record: dict) -> str:
    """The suite record as the Markdown table of ``docs/benchmarks.md``."""
    env = record.get("environment", {})
    out = [f"Machine: {env.get('cpu')} ({env.get('n_cpu')} cores), {env.get('device')}, jax {env.get('jax')}, "
           f"python {env.get('python')}, {env.get('time')}.", "",
           "| part | status | wall s | load (start) | headline figures |", "|---|---|---|---|---|"]
    for p in record["parts"]:
        figs = "<br>".join(f"{k} = {_fmt(v)}" for k, v in p["figures"].items())
        out.append(f"| {p['name']} | {p['status']} | {p['wall_s']:.0f} | {_fmt(p['loadavg_start'])} | {figs} |")
    return "\n".join(out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="softmac bench", description="Run the benchmark suite (JSON + PNG + table).")
    ap.add_argument("--quick", action="store_true", help="the quick forms of the cheap parts (a few minutes)")
    ap.add_argument("--only", nargs="+", default=None, metavar="NAME", help="parts to run (see --list)")
    ap.add_argument("--out", type=Path, default=None, help="result directory")
    ap.add_argument("--list", action="store_true", help="list the parts and exit")
    args = ap.parse_args(argv)
    if args.list:
        for n, p in PARTS.items():
            print(f"{n:16s} {'quick ' if p.in_quick else '      '}{p.title}")
        return 0
    try:
        record = run(args.quick, args.only, args.out)
    except ValueError as e:
        print(f"softmac bench: error: {e}", file=sys.stderr)
        return 2
    print(table(record))
    return 1 if record["n_failed"] else 0


if __name__ == "__main__":
    sys.exit(main())
