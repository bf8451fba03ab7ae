"""Taichi (CPU backend) peer for the 3D MLS-MPM cube-drop benchmark.

Implements the scene of ``benchmarks/peers/_scene.py`` (MLS-MPM, Hu et al. 2018; quadratic
B-splines, APIC, fixed corotated elasticity; R from a scaled Newton polar iteration, because
Taichi 1.7.4 cannot differentiate ``ti.svd``, which stays available to the forward-only run as
``polar="svd"``) and measures

* forward throughput (particle-substeps/s over ``substeps_fwd`` substeps after warm-up), with the
  P2G scatter loop either serialised (``ti.loop_config(serialize=True)``) or parallel with atomics;
  the stress (polar decomposition) always runs in its own parallel kernel before it (measured
  3D 64^3 / 64k, 2026-12-15: serial scatter 2.64 M particle-substeps/s with the stress split out vs
  1.99 M with the stress inside the serialised loop; parallel atomics 1.37 vs 1.34 M);
* forward + backward wall time of ``substeps_bwd`` substeps for loss = mean final y, in the
  DiffTaichi pattern: particle fields x, v, C, F stored for every substep, the grid cleared and
  recomputed per substep in the backward sweep, kernels differentiated with ``kernel.grad``
  (the stress is computed in its own kernel there, to keep adjoint compile times in check);
* physics outputs to cross-check the JAX implementation.

Re-entrancy: ``ti.init`` is process-global, so ``run`` by default runs each configuration in a
fresh subprocess (``python -m benchmarks.peers.taichi_cube_drop --worker JSON`` from the repo
root) and reads back its JSON result; ``run(..., isolate=False)`` runs in this process after
``ti.reset()``. Taichi's offline kernel cache is left at its default (on), so the compile time of a
second invocation is mostly a cache load.

Run ``python -m benchmarks.peers.taichi_cube_drop [--quick]`` from the repo root for a table,
``... --gradcheck`` for a float64 finite-difference check of the adjoint.
"""

# no `from __future__ import annotations`: Taichi reads kernel annotations as objects

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

if __package__ in (None, ""):  # run as a script: make `benchmarks` importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from benchmarks.peers import _scene  # noqa: E402

ENGINE = "taichi"
_REPO = Path(__file__).resolve().parents[2]
_MARK = "@@RESULT@@"


POLAR_ITERS = 6  # scaled Newton iterations; exact to float64 round-off for |F - I| ~ 1 (checked)


def _make_sim(ti, sc: dict, n_grid: int, n_slots: int, *, serial: bool, grad: bool, fp,
              polar: str):
    """Build fields and kernels for one simulation.

    Particle fields have a leading slot axis of size n_slots: the forward-only simulation
    ping-pongs between 2 slots, the differentiable one keeps n_slots = substeps + 1.
    """
    n = sc["x0"].shape[0]
    npfp = np.float64 if fp == ti.f64 else np.float32
    dx, inv_dx = sc["dx"], float(n_grid)
    p_vol, p_mass, mu, lam = sc["p_vol"], sc["p_mass"], sc["mu"], sc["lam"]
    dt, bound = _scene.DT, _scene.BOUND
    m_empty = _scene.EMPTY_MASS_FRACTION * p_mass
    gravity = ti.Vector(list(_scene.GRAVITY), dt=fp)
    stress_k = -dt * p_vol * 4.0 * inv_dx * inv_dx
    c_k = 4.0 * inv_dx * inv_dx

    x = ti.Vector.field(3, fp, shape=(n_slots, n), needs_grad=grad)
    v = ti.Vector.field(3, fp, shape=(n_slots, n), needs_grad=grad)
    C = ti.Matrix.field(3, 3, fp, shape=(n_slots, n), needs_grad=grad)
    F = ti.Matrix.field(3, 3, fp, shape=(n_slots, n), needs_grad=grad)
    grid_p = ti.Vector.field(3, fp, shape=(n_grid,) * 3, needs_grad=grad)  # momentum, kg m/s
    grid_m = ti.field(fp, shape=(n_grid,) * 3, needs_grad=grad)  # kg
    grid_v = ti.Vector.field(3, fp, shape=(n_grid,) * 3, needs_grad=grad)  # m/s
    loss = ti.field(fp, shape=(), needs_grad=grad)
    loss_w = ti.field(fp, shape=(n,))  # loss = sum_p loss_w[p] y_p (benchmark: 1/n, mean y)
    loss_w.fill(1.0 / n)

    @ti.func
    def polar_rotation(M):
        """Rotation R of the polar decomposition M = R S (det M > 0)."""
        R = M
        if ti.static(polar == "svd"):  # Sifakis SVD: forward only, Taichi cannot differentiate it
            U, _, V = ti.svd(M, fp)
            R = U @ V.transpose()
        else:  # scaled Newton iteration R <- (g R + R^-T / g) / 2, g = |det R|^(-1/3)
            for _ in ti.static(range(POLAR_ITERS)):
                g = ti.abs(R.determinant()) ** (-1.0 / 3.0)
                R = 0.5 * (g * R + R.inverse().transpose() / g)
        return R

    @ti.kernel
    def clear_grid():
        for I in ti.grouped(grid_m):
            grid_p[I] = ti.Vector.zero(fp, 3)
            grid_m[I] = 0.0
            grid_v[I] = ti.Vector.zero(fp, 3)
            if ti.static(grad):
                grid_p.grad[I] = ti.Vector.zero(fp, 3)
                grid_m.grad[I] = 0.0
                grid_v.grad[I] = ti.Vector.zero(fp, 3)

    @ti.func
    def affine_of(s, t, p):
        """F[t] := (I + dt C[s]) F[s]; returns the APIC-MLS affine momentum matrix (kg/s)."""
        new_F = (ti.Matrix.identity(fp, 3) + dt * C[s, p]) @ F[s, p]
        F[t, p] = new_F
        J = new_F.determinant()
        tau = 2.0 * mu * (new_F - polar_rotation(new_F)) @ new_F.transpose() + (
            lam * J * (J - 1.0)
        ) * ti.Matrix.identity(fp, 3)
        return stress_k * tau + p_mass * C[s, p]

    @ti.func
    def scatter(s, p, affine):
        Xp = x[s, p] * inv_dx
        base = ti.cast(Xp - 0.5, ti.i32)
        fx = Xp - base
        w = [0.5 * (1.5 - fx) ** 2, 0.75 - (fx - 1.0) ** 2, 0.5 * (fx - 0.5) ** 2]
        mv = p_mass * v[s, p]
        for i, j, k in ti.static(ti.ndrange(3, 3, 3)):
            offset = ti.Vector([i, j, k])
            dpos = (offset - fx) * dx
            weight = w[i][0] * w[j][1] * w[k][2]
            grid_p[base + offset] += weight * (mv + affine @ dpos)
            grid_m[base + offset] += weight * p_mass

    # The stress is computed in its own (parallel) kernel into a scratch field, the scatter loop
    # after it: serialising a fused loop would serialise the polar decomposition too (25 % slower
    # forward), and Taichi's reverse-mode pass on one fused P2G kernel (6 unrolled Newton steps +
    # 27 unrolled scatters) took ~400 s to compile here; split, each adjoint kernel compiles in seconds.
    affine_f = ti.Matrix.field(3, 3, fp, shape=(n,), needs_grad=grad)

    @ti.kernel
    def stress(s: ti.i32, t: ti.i32):
        for p in range(n):
            affine_f[p] = affine_of(s, t, p)

    @ti.kernel
    def p2g_split(s: ti.i32, t: ti.i32):
        ti.loop_config(serialize=serial)
        for p in range(n):
            scatter(s, p, affine_f[p])

    @ti.kernel
    def grid_op():
        for I in ti.grouped(grid_m):
            m = grid_m[I]
            v_out = ti.Vector.zero(fp, 3)
            if m > m_empty:
                v_out = grid_p[I] / m + dt * gravity
                for d in ti.static(range(3)):
                    if I[d] < bound and v_out[d] < 0:
                        v_out[d] = 0.0
                    if I[d] > n_grid - bound and v_out[d] > 0:
                        v_out[d] = 0.0
            grid_v[I] = v_out

    @ti.kernel
    def g2p(s: ti.i32, t: ti.i32):
        for p in range(n):
            Xp = x[s, p] * inv_dx
            base = ti.cast(Xp - 0.5, ti.i32)
            fx = Xp - base
            w = [0.5 * (1.5 - fx) ** 2, 0.75 - (fx - 1.0) ** 2, 0.5 * (fx - 0.5) ** 2]
            new_v = ti.Vector.zero(fp, 3)
            new_C = ti.Matrix.zero(fp, 3, 3)
            for i, j, k in ti.static(ti.ndrange(3, 3, 3)):
                offset = ti.Vector([i, j, k])
                dpos = (offset - fx) * dx
                weight = w[i][0] * w[j][1] * w[k][2]
                g_v = grid_v[base + offset]
                new_v += weight * g_v
                new_C += (c_k * weight) * g_v.outer_product(dpos)
            v[t, p] = new_v
            C[t, p] = new_C
            x[t, p] = x[s, p] + dt * new_v

    @ti.kernel
    def compute_loss(t: ti.i32):
        for p in range(n):
            loss[None] += loss_w[p] * x[t, p][1]

    @ti.kernel
    def clear_scratch_grad():
        for p in range(n):
            affine_f.grad[p] = ti.Matrix.zero(fp, 3, 3)

    def substep(s, t):
        clear_grid()
        stress(s, t)
        p2g_split(s, t)
        grid_op()
        g2p(s, t)

    def substep_grad(s, t):
        clear_grid()  # recompute this substep's grid, then run the adjoint kernels in reverse
        clear_scratch_grad()
        stress(s, t)
        p2g_split(s, t)
        grid_op()
        g2p.grad(s, t)
        grid_op.grad()
        p2g_split.grad(s, t)
        stress.grad(s, t)

    def set_initial(v0=None):
        """Every slot := x0, v = v0 (default 0), C = 0, F = I."""
        x.from_numpy(np.broadcast_to(sc["x0"], (n_slots, n, 3)).astype(npfp))
        if v0 is None:
            v.fill(0)
        else:
            v.from_numpy(np.broadcast_to(v0, (n_slots, n, 3)).astype(npfp))
        C.fill(0)
        F.from_numpy(np.broadcast_to(np.eye(3), (n_slots, n, 3, 3)).astype(npfp))

    return dict(x=x, v=v, C=C, F=F, loss=loss, substep=substep, substep_grad=substep_grad,
                compute_loss=compute_loss, set_initial=set_initial, clear_grid=clear_grid,
                loss_w=loss_w)


def _clear_particle_grads(sim):
    for name in ("x", "v", "C", "F"):
        sim[name].grad.fill(0)
    sim["loss"].grad.fill(0)


def run_here(n_grid: int, n_side: int, *, substeps_fwd: int = 200, substeps_bwd: int = 100,
             serial_p2g: bool = True, dtype: str = "float32", backward: bool = True,
             substeps_physics: int = 1000, polar: str = "newton",
             ad_advanced_optimization: bool = False) -> dict:
    """Run one configuration in this process (calls ``ti.reset()`` and ``ti.init``)."""
    import taichi as ti

    if dtype not in ("float32", "float64"):
        raise ValueError(f"dtype must be 'float32' or 'float64', got {dtype!r}")
    if polar not in ("newton", "svd"):
        raise ValueError(f"polar must be 'newton' or 'svd', got {polar!r}")
    if substeps_physics and substeps_physics < 100:
        raise ValueError(f"substeps_physics must be 0 or >= 100, got {substeps_physics}")
    fp = ti.f32 if dtype == "float32" else ti.f64
    sc = _scene.scene(n_grid, n_side)
    x0 = sc["x0"]
    n = x0.shape[0]
    ti.reset()
    ti.init(arch=ti.cpu, default_fp=fp, log_level=ti.ERROR)
    out = dict(engine=ENGINE, version=".".join(map(str, ti.__version__)), n_particles=n,
               n_grid=n_grid, dtype=dtype, serial_p2g=serial_p2g, polar=polar,
               ad_advanced_optimization=ad_advanced_optimization,
               n_threads=os.cpu_count())

    # (a) forward throughput and physics outputs, on a 2-slot ping-pong simulation
    sim = _make_sim(ti, sc, n_grid, 2, serial=serial_p2g, grad=False, fp=fp, polar=polar)
    sim["set_initial"]()
    step = sim["substep"]
    t0 = time.perf_counter()
    step(0, 1)
    ti.sync()
    out["fwd_compile_s"] = time.perf_counter() - t0  # first substep: compile + one substep
    k = 1
    if substeps_physics:
        for _ in range(k, 100):
            step(k % 2, (k + 1) % 2)
            k += 1
        out["com_100"] = sim["x"].to_numpy()[k % 2].astype(np.float64).mean(0).tolist()
    else:
        for _ in range(3):  # warm-up
            step(k % 2, (k + 1) % 2)
            k += 1
    ti.sync()
    load0 = os.getloadavg()[0]
    t0 = time.perf_counter()
    for _ in range(substeps_fwd):
        step(k % 2, (k + 1) % 2)
        k += 1
    ti.sync()
    elapsed = time.perf_counter() - t0
    out["fwd_s"] = elapsed
    out["fwd_particle_substeps_per_s"] = n * substeps_fwd / elapsed
    out["loadavg"] = load0
    if substeps_physics:
        while k < substeps_physics:
            step(k % 2, (k + 1) % 2)
            k += 1
        out["com_1000"] = sim["x"].to_numpy()[k % 2].astype(np.float64).mean(0).tolist()
        out["mean_J_1000"], out["min_J_1000"] = _scene.det_stats(sim["F"].to_numpy()[k % 2])
        out["physics_substeps"] = k
    else:
        out.update(com_100=None, com_1000=None, mean_J_1000=None, min_J_1000=None)

    # (b) forward + backward of substeps_bwd substeps, loss = mean final y
    out["fwd_bwd_100_s"] = out["dloss_dv0y"] = None
    if backward:
        # Taichi's CHI-IR "advanced optimization" passes take ~4x longer on the adjoint kernels
        # (measured here, 32^3: ~160 s vs ~38 s CPU to compile all of them); LLVM still
        # optimises the generated code. The forward-only kernels above keep the default.
        ti.lang.impl.current_cfg().advanced_optimization = ad_advanced_optimization
        T = substeps_bwd
        dsim = _make_sim(ti, sc, n_grid, T + 1, serial=serial_p2g, grad=True, fp=fp, polar="newton")

        def fwd_bwd(steps):
            dsim["set_initial"]()
            _clear_particle_grads(dsim)
            for s in range(steps):
                dsim["substep"](s, s + 1)
            dsim["loss"][None] = 0.0
            dsim["compute_loss"](steps)
            dsim["loss"].grad[None] = 1.0
            dsim["compute_loss"].grad(steps)
            for s in reversed(range(steps)):
                dsim["substep_grad"](s, s + 1)
            ti.sync()

        t0 = time.perf_counter()
        fwd_bwd(1)  # compile every kernel and its adjoint
        out["fwd_bwd_compile_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        fwd_bwd(T)
        out["fwd_bwd_100_s"] = time.perf_counter() - t0
        out["fwd_bwd_substeps"] = T
        out["loss"] = float(dsim["loss"][None])
        out["dloss_dv0y"] = float(dsim["v"].grad.to_numpy()[0, :, 1].astype(np.float64).sum())
    out["loadavg_end"] = os.getloadavg()[0]
    ti.reset()
    return out


def gradient_check(n_grid: int = 32, n_side: int = 20, steps: int = 20, eps: float = 1e-5,
                   seed: int = 0) -> dict:
    """Float64 check of the adjoint against a central finite difference, in this process.

    Loss = sum_p w_p y_p(T) with random weights w (so stress and APIC terms matter, unlike the
    momentum-like benchmark loss), initial velocity v0 ~ 0.1 m/s random; compares
    <dL/dv0, d> with (L(v0 + eps d) - L(v0 - eps d)) / (2 eps) for a random direction d.
    Returns dict(ad, fd, rel_err).
    """
    import taichi as ti

    sc = _scene.scene(n_grid, n_side)
    n = sc["x0"].shape[0]
    rng = np.random.default_rng(seed)
    w = rng.standard_normal(n) / n
    v0, d = 0.1 * rng.standard_normal((n, 3)), rng.standard_normal((n, 3))
    ti.reset()
    ti.init(arch=ti.cpu, default_fp=ti.f64, log_level=ti.ERROR)
    ti.lang.impl.current_cfg().advanced_optimization = False
    sim = _make_sim(ti, sc, n_grid, steps + 1, serial=True, grad=True, fp=ti.f64, polar="newton")
    sim["loss_w"].from_numpy(w)

    def loss_of(v_init, grad):
        sim["set_initial"](v_init)
        _clear_particle_grads(sim)
        for s in range(steps):
            sim["substep"](s, s + 1)
        sim["loss"][None] = 0.0
        sim["compute_loss"](steps)
        if grad:
            sim["loss"].grad[None] = 1.0
            sim["compute_loss"].grad(steps)
            for s in reversed(range(steps)):
                sim["substep_grad"](s, s + 1)
        return float(sim["loss"][None])

    loss_of(v0, True)
    ad = float((sim["v"].grad.to_numpy()[0] * d).sum())
    fd = (loss_of(v0 + eps * d, False) - loss_of(v0 - eps * d, False)) / (2 * eps)
    ti.reset()
    return dict(ad=ad, fd=fd, rel_err=abs(ad - fd) / max(abs(fd), 1e-300))


def run(n_grid: int, n_side: int, *, substeps_fwd: int = 200, substeps_bwd: int = 100,
        serial_p2g: bool = True, dtype: str = "float32", backward: bool = True,
        substeps_physics: int = 1000, polar: str = "newton",
        ad_advanced_optimization: bool = False, isolate: bool = True,
        timeout_s: float = 1800.0) -> dict:
    """Run the cube-drop benchmark once in Taichi's CPU backend.

    Args:
      n_grid: grid nodes per axis N (dx = 1/N m).
      n_side: particles per cube axis (n_side^3 particles, 2 per cell per axis).
      substeps_fwd: substeps timed for forward throughput (after 100 warm-up substeps).
      substeps_bwd: substeps of the timed forward + backward (loss = mean final y, m).
      serial_p2g: serialise the P2G particle loop (else parallel with atomic adds).
      dtype: "float32" or "float64" for every field.
      backward: also time forward + backward and compute dloss_dv0y.
      substeps_physics: length of the physics run (1000; 0 skips com/J outputs, keys set None).
      polar: how the forward-only simulation gets R: "newton" (scaled Newton polar iteration,
        POLAR_ITERS steps, also used by the differentiable simulation) or "svd" (``ti.svd``,
        which Taichi 1.7.4 cannot differentiate: "auto_diff.cpp: Not supported").
      ad_advanced_optimization: Taichi's ``advanced_optimization`` for the differentiable
        simulation's kernels (off by default: compiling them with it took ~4x longer).
      isolate: run in a fresh subprocess (default; Taichi's runtime is process-global).
      timeout_s: subprocess timeout in seconds.

    Returns:
      dict with engine, version, n_particles, n_grid, fwd_particle_substeps_per_s,
      fwd_compile_s (s, first substep incl. compile), fwd_bwd_100_s (s), com_100, com_1000
      (centre of mass after 100/1000 substeps, m), mean_J_1000, min_J_1000 (det F after 1000
      substeps), dloss_dv0y (s; sum over particles of dL/dv_{0,y}), plus loadavg and details.
    """
    kw = dict(substeps_fwd=substeps_fwd, substeps_bwd=substeps_bwd, serial_p2g=serial_p2g,
              dtype=dtype, backward=backward, substeps_physics=substeps_physics, polar=polar,
              ad_advanced_optimization=ad_advanced_optimization)
    if not isolate:
        return run_here(n_grid, n_side, **kw)
    args = json.dumps(dict(n_grid=n_grid, n_side=n_side, **kw))
    proc = subprocess.run(
        [sys.executable, "-m", "benchmarks.peers.taichi_cube_drop", "--worker", args],
        cwd=_REPO, capture_output=True, text=True, timeout=timeout_s,
    )
    for line in proc.stdout.splitlines():
        if line.startswith(_MARK):
            return json.loads(line[len(_MARK):])
    raise RuntimeError(f"taichi worker failed (rc={proc.returncode}):\n{proc.stdout[-2000:]}\n"
                       f"{proc.stderr[-4000:]}")


def main(argv: list[str]) -> None:
    if argv[:1] == ["--worker"]:
        res = run_here(**json.loads(argv[1]))
        print(_MARK + json.dumps(res), flush=True)
        return
    if "--gradcheck" in argv:
        print(gradient_check())
        return
    quick = "--quick" in argv
    configs = [(32, 20), (64, 40)]
    rows = []
    for n_grid, n_side in configs:
        for serial in (True, False):
            res = run(n_grid, n_side, serial_p2g=serial,
                      substeps_fwd=50 if quick else 200, substeps_bwd=10 if quick else 100,
                      substeps_physics=0 if (quick or (not serial and n_grid >= 64)) else 1000)
            rows.append(res)
            print(json.dumps(res), flush=True)
    from benchmarks._common import print_table, write_json

    write_json("peers_taichi_cube_drop" + ("_quick" if quick else ""), dict(rows=rows))

    print_table(
        [dict(res, p2g="serial" if res["serial_p2g"] else "parallel",
              Mps=res["fwd_particle_substeps_per_s"] / 1e6) for res in rows],
        ["engine", "n_grid", "n_particles", "p2g", "Mps", "fwd_compile_s", "fwd_bwd_100_s",
         "dloss_dv0y", "mean_J_1000", "min_J_1000", "loadavg"],
    )


if __name__ == "__main__":
    main(sys.argv[1:])
