"""Command-line entry point: ``softmac <command>``.

Commands:
  demo   an elastic cube dropped on a plasticine slab (3D MLS-MPM), written
         as a GIF (and its last frame as a PNG).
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


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="softmac", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    d = sub.add_parser("demo", help="elastic cube dropped on a plasticine slab (3D), written as a GIF")
    d.add_argument("--out", type=Path, default=Path("out/demo"), help="output folder (default out/demo)")
    d.add_argument("--n-grid", type=int, default=32, help="grid nodes per axis (default 32)")
    d.add_argument("--frames", type=int, default=48, help="number of GIF frames (default 48)")
    d.add_argument("--fps", type=float, default=40.0, help="frames per simulated second (default 40)")
    d.add_argument("--size", type=int, default=320, help="image size in pixels (default 320)")
    d.add_argument("--quiet", action="store_true", help="no progress bar")
    args = parser.parse_args(argv)
    from softmac_jax.runtime import configure_cpu

    configure_cpu()  # the project's XLA:CPU settings, before the first JAX computation
    if args.command == "demo":
        info = run_demo(args.out, args.n_grid, args.frames, args.fps, args.size, args.quiet)
        print(f"wrote {info['gif']} and {info['png']} ({info['n_particles']} particles, "
              f"{info['substeps']} substeps, {info['wall_s']:.1f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
