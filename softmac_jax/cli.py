"""Command-line entry point: ``softmac <command>``.

Commands:
  demo     an elastic cube dropped on a plasticine slab (3D MLS-MPM), written
           as a GIF (and its last frame as a PNG).
  list     the manipulation tasks, one line each.
  run      trajectory optimisation of a task into a run directory:
           softmac run TASK [--scale small|paper] [--iters N] [--seed S]
           [--out DIR] [--resume]  (a progress bar with loss, gradient norm
           and s/iter; log.jsonl, loss.png, checkpoint.npz every iteration;
           Ctrl-C leaves a directory that --resume continues; a non-finite
           loss or gradient stops the run with exit code 3, resumable).
  render   softmac render RUN_DIR: a GIF of the initial and the optimised
           trajectory side by side (RUN_DIR/render.gif).
  bench    the benchmark suite (a source checkout's benchmarks/ folder):
           softmac bench [--quick] [--only NAME ...] [--out DIR] [--list].
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path


def demo_scene(n_grid: int = 32, dt: float = 5e-4):
    """The demo's 3D scene: (model, state).

    An elastic cube (fixed corotated, E = 2e4 Pa) of side 0.2 m starts 0.2 m
    above a plasticine slab (von Mises, E = 5e4 Pa, tau_y = 300 Pa) resting on
    a friction floor in the unit box, with gravity.
    """
    import numpy as np

    from softmac_jax import mpm

    dx = 1.0 / n_grid
    bound = 3  # wall band [nodes]
    floor = bound * dx
    slab_x, slab_v = mpm.sample_box([0.15, floor + 0.25 * dx, 0.15], [0.85, floor + 0.12, 0.85], dx)
    cube_x, cube_v = mpm.sample_box([0.4, 0.42, 0.4], [0.6, 0.62, 0.6], dx)
    x = np.concatenate([slab_x, cube_x])
    vol = np.concatenate([slab_v, cube_v])
    mat = np.concatenate([np.zeros(len(slab_x), np.int32), np.ones(len(cube_x), np.int32)])
    v0 = np.zeros_like(x)
    v0[len(slab_x):, 1] = -1.0
    model = mpm.make_model(
        dim=3,
        n_grid=n_grid,
        dt=dt,
        materials=[
            dict(kind="plastic", E=5e4, nu=0.3, rho=1000.0, yield_stress=300.0),
            dict(kind="elastic", E=2e4, nu=0.25, rho=1000.0),
        ],
        particle_x=x,
        particle_vol=vol,
        particle_material=mat,
        particle_v=v0,
        walls=["slip", "slip", "friction", "slip", "slip", "slip"],
        bound=bound,
        wall_friction=0.5,
    )
    return model, mpm.init_state(model, x, v0)


def run_demo(out: Path, n_grid: int, frames: int, fps: float, size: int, quiet: bool = False) -> dict:
    import jax
    import numpy as np
    from tqdm import tqdm

    from softmac_jax import mpm, render

    model, state = demo_scene(n_grid)
    frame_dt = 1.0 / fps
    substeps = max(1, int(round(frame_dt / float(model.dt))))
    advance = jax.jit(lambda s: mpm.rollout(model, s, n_steps=substeps)[0])
    palette = {0: render.MATERIAL_COLORS["plasticine"], 1: render.MATERIAL_COLORS["elastic"]}
    camera = render.default_camera([0.15, 0.05, 0.15], [0.85, 0.6, 0.85], direction=(0.9, 0.6, 1.3), margin=0.0)
    floor = render.Floor(height=model.bound * model.dx, tile=0.1, extent=((0.0, 0.0), (1.0, 1.0)))
    radius = 0.5 * model.dx
    mat = np.asarray(model.particle_material)
    imgs = []
    t0 = time.perf_counter()
    for _ in tqdm(range(frames), desc="softmac demo", unit="frame", disable=quiet):
        imgs.append(render.render_frame(np.asarray(state.x), material_ids=mat, palette=palette, radius=radius,
                                        camera=camera, size=(size, size), floor=floor))
        state = advance(state)
    health = mpm.check_state(model, state)
    if not health["finite"]:
        raise RuntimeError("demo: the simulation produced non-finite values")
    out.mkdir(parents=True, exist_ok=True)
    gif = render.write_gif(np.stack(imgs), out / "demo.gif", fps=fps)
    png = render.save_png(imgs[-1], out / "demo_last.png")
    return dict(gif=str(gif), png=str(png), n_particles=model.n_particles, substeps=frames * substeps,
                wall_s=time.perf_counter() - t0)


def _task_list() -> str:
    from softmac_jax import tasks

    width = max(len(n) for n in tasks.names())
    return "\n".join(f"{n:<{width}}  {tasks.get(n).summary}" for n in tasks.names())


def _enable_compile_cache(path: Path) -> None:
    """Persistent XLA compilation cache: a resumed run or a render does not recompile."""
    import jax

    path.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 2.0)


def _cache_root() -> Path:
    import os

    env = os.environ.get("SOFTMAC_JAX_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "softmac_jax"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="softmac", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    sub.add_parser("list", help="list the manipulation tasks")
    r = sub.add_parser("run", help="optimise a task's actions (trajectory optimisation with optax)")
    r.add_argument("task", help="task name (see softmac list)")
    r.add_argument("--scale", default="small", help="small (minutes on a CPU, default), paper (the reference's "
                   "sizes) or tiny (smoke tests)")
    r.add_argument("--iters", type=int, default=None, help="total optimiser iterations (default: the task's)")
    r.add_argument("--seed", type=int, default=0, help="seed of the particle sampling (default 0)")
    r.add_argument("--out", type=Path, default=None, help="run directory (default out/TASK-SCALE)")
    r.add_argument("--resume", action="store_true", help="continue the run in --out")
    r.add_argument("--cache", type=Path, default=None, help="target cache (default ~/.cache/softmac_jax/tasks)")
    r.add_argument("--no-compile-cache", action="store_true", help="do not use the persistent XLA cache")
    r.add_argument("--quiet", action="store_true", help="no progress bar")
    v = sub.add_parser("render", help="GIF of the initial and the optimised trajectory of a run")
    v.add_argument("run_dir", type=Path, help="a run directory of softmac run")
    v.add_argument("--frames", type=int, default=48, help="frames per trajectory (default 48)")
    v.add_argument("--size", type=int, default=200, help="panel size in pixels (default 200)")
    v.add_argument("--best", action="store_true", help="draw the lowest-loss iterate (best.npz) instead of the "
                   "last one, into render_best.gif")
    v.add_argument("--no-compile-cache", action="store_true", help="do not use the persistent XLA cache")
    d = sub.add_parser("demo", help="elastic cube dropped on a plasticine slab (3D), written as a GIF")
    d.add_argument("--out", type=Path, default=Path("out/demo"), help="output folder (default out/demo)")
    d.add_argument("--n-grid", type=int, default=32, help="grid nodes per axis (default 32)")
    d.add_argument("--frames", type=int, default=48, help="number of GIF frames (default 48)")
    d.add_argument("--fps", type=float, default=40.0, help="frames per simulated second (default 40)")
    d.add_argument("--size", type=int, default=320, help="image size in pixels (default 320)")
    d.add_argument("--quiet", action="store_true", help="no progress bar")
    b = sub.add_parser("bench", help="run the benchmark suite (JSON + PNG + table; needs a source checkout)",
                       add_help=False)
    b.add_argument("bench_args", nargs=argparse.REMAINDER, help="arguments of the suite (see softmac bench -h)")
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["bench"]:  # everything after "bench" belongs to the suite's own parser
        return _bench(argv[1:])
    args = parser.parse_args(argv)
    if args.command == "list":
        print(_task_list())
        return 0
    from softmac_jax.runtime import configure_cpu

    configure_cpu()  # the project's XLA:CPU settings, before the first JAX computation
    if args.command in ("run", "render"):
        return _run_or_render(args)
    if args.command == "demo":
        info = run_demo(args.out, args.n_grid, args.frames, args.fps, args.size, args.quiet)
        print(f"wrote {info['gif']} and {info['png']} ({info['n_particles']} particles, "
              f"{info['substeps']} substeps, {info['wall_s']:.1f} s)")
    return 0


def _bench(argv) -> int:
    root = Path(__file__).resolve().parent.parent
    if not (root / "benchmarks" / "suite.py").exists():
        print("softmac bench: error: the benchmark suite lives in a source checkout's benchmarks/ folder "
              f"(not found beside {Path(__file__).resolve().parent}); clone the repository and install it "
              "with pip install -e .", file=sys.stderr)
        return 2
    if str(root) not in sys.path:
        sys.path.insert(0, str(root))
    from benchmarks import suite

    return suite.main(argv)


def _run_or_render(args) -> int:
    from softmac_jax.tasks import runner

    if args.command == "run":
        out = args.out if args.out is not None else Path(f"out/{args.task}-{args.scale}")
        try:  # every check before anything is written (or compiled)
            iters = args.iters
            if iters is None:
                from softmac_jax import tasks

                if args.task in tasks.REGISTRY and args.scale in tasks.get(args.task).configs:
                    iters = tasks.get(args.task).configs[args.scale].iters
            runner.check_arguments(args.task, args.scale, iters, args.seed, out, args.resume)
        except runner.RunError as e:
            print(f"softmac run: error: {e}", file=sys.stderr)
            return 2
        if not args.no_compile_cache:
            _enable_compile_cache(_cache_root() / "xla")
        summary = runner.run(args.task, args.scale, iters, args.seed, out, args.resume, cache_dir=args.cache,
                             quiet=args.quiet)
        if summary["interrupted"]:
            print(f"interrupted after {summary['iterations']} iterations; continue with: softmac run {args.task} "
                  f"--scale {args.scale} --seed {args.seed} --out {out} --resume --iters {iters}", file=sys.stderr)
            return 130
        if summary.get("stopped"):
            print(f"softmac run: error: {summary['stopped']}", file=sys.stderr)
            return 3
        ratio = summary.get("final_over_initial")
        print(f"{args.task} ({args.scale}): loss {summary['initial_loss']:.4g} -> {summary['final_loss']:.4g}"
              + (f" ({ratio:.3f} of the initial)" if ratio is not None else "")
              + f" in {summary['iterations']} iterations, {summary['wall_s']:.0f} s"
              + (f"; lowest {summary['best_loss']:.4g} at iteration {summary['best_iteration']} (best.npz)"
                 if summary.get("best_iteration") not in (None, summary["iterations"]) else "")
              + f"; wrote {out}")
        return 0
    try:
        if not args.no_compile_cache:
            _enable_compile_cache(_cache_root() / "xla")
        gif = runner.render(args.run_dir, n_frames=args.frames, size=args.size, best=args.best)
    except runner.RunError as e:
        print(f"softmac render: error: {e}", file=sys.stderr)
        return 2
    print(f"wrote {gif}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
