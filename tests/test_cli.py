"""Tests of the ``softmac`` command: list, run (bad arguments, a tiny run, resume), render, demo."""

from __future__ import annotations

import json

import pytest

from softmac_jax import cli, tasks


def _snapshot(path):
    """{relative path: bytes} of every file under path (nothing written = equal snapshots)."""
    if not path.exists():
        return None
    return {str(p.relative_to(path)): p.read_bytes() for p in sorted(path.rglob("*")) if p.is_file()}


def test_list(capsys):
    assert cli.main(["list"]) == 0
    out = capsys.readouterr().out
    for name in tasks.names():
        assert name in out
    assert len(out.strip().splitlines()) == len(tasks.names())


@pytest.mark.parametrize("argv, message", [
    (["run", "nope"], "unknown task 'nope'; available"),
    (["run", "door", "--iters", "-1"], "--iters must be an integer >= 0"),
    (["run", "door", "--scale", "huge"], "unknown scale 'huge'"),
    (["run", "door", "--seed", "-2"], "--seed must be an integer >= 0"),
    (["run", "door", "--resume"], "no run to resume"),
])
def test_run_bad_arguments_write_nothing(tmp_path, capsys, argv, message):
    out = tmp_path / "run"
    assert cli.main(argv + ["--out", str(out), "--quiet", "--no-compile-cache"]) == 2
    assert message in capsys.readouterr().err
    assert not out.exists()


def test_run_dir_of_another_task_is_refused_unchanged(tmp_path, capsys):
    out = tmp_path / "door-run"
    out.mkdir()
    (out / "run.json").write_text(json.dumps(dict(task="door", scale="tiny", seed=0, dtype="float64")))
    (out / "log.jsonl").write_text('{"iter": 0, "loss": 1.0}\n')
    before = _snapshot(out)
    for extra in ([], ["--resume"]):
        assert cli.main(["run", "squeeze", "--scale", "tiny", "--out", str(out), "--quiet", "--no-compile-cache"]
                        + extra) == 2
        assert "is a run directory of task 'door', not 'squeeze'" in capsys.readouterr().err
        assert _snapshot(out) == before
    # the same task without --resume is refused too (it would overwrite the run)
    assert cli.main(["run", "door", "--scale", "tiny", "--out", str(out), "--quiet", "--no-compile-cache"]) == 2
    assert "--resume" in capsys.readouterr().err
    assert _snapshot(out) == before


def test_run_into_a_non_empty_directory_is_refused(tmp_path, capsys):
    out = tmp_path / "other"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    assert cli.main(["run", "door", "--scale", "tiny", "--out", str(out), "--quiet", "--no-compile-cache"]) == 2
    assert "not empty" in capsys.readouterr().err
    assert _snapshot(out) == {"notes.txt": b"mine"}


def test_run_resume_and_render_tiny(tmp_path, capsys, monkeypatch):
    """A tiny squeeze run (float64, as the task runs) through the command, resumed, then rendered."""
    monkeypatch.setenv("SOFTMAC_JAX_TASK_CACHE", str(tmp_path / "cache"))
    out = tmp_path / "sq"
    base = ["run", "squeeze", "--scale", "tiny", "--out", str(out), "--quiet", "--no-compile-cache"]
    assert cli.main(base + ["--iters", "2"]) == 0
    assert "squeeze (tiny): loss" in capsys.readouterr().out
    for f in ("run.json", "init.npz", "target.npz", "checkpoint.npz", "log.jsonl", "loss.png", "summary.json"):
        assert (out / f).exists(), f
    assert cli.main(base + ["--iters", "3", "--resume"]) == 0
    log = [json.loads(x) for x in (out / "log.jsonl").read_text().splitlines()]
    assert [x["iter"] for x in log] == [0, 1, 2]
    assert all({"loss", "grad_norm", "s_per_iter"} <= set(x) for x in log)
    assert cli.main(["render", str(out), "--frames", "4", "--size", "64", "--no-compile-cache"]) == 0
    assert (out / "render.gif").stat().st_size > 0
    assert cli.main(["render", str(tmp_path / "missing"), "--no-compile-cache"]) == 2
    assert "not a run directory" in capsys.readouterr().err


def test_demo_still_runs(tmp_path):
    assert cli.main(["demo", "--out", str(tmp_path), "--n-grid", "24", "--frames", "2", "--size", "48", "--quiet"]) == 0
    assert (tmp_path / "demo.gif").exists()


def test_run_stops_on_a_non_finite_loss(tmp_path, capsys, monkeypatch):
    """A NaN loss or gradient stops the run with exit code 3 and a message naming the iteration;
    the directory keeps the finite iterations and resumes."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from softmac_jax.tasks import door
    from softmac_jax.tasks.base import load_npz

    monkeypatch.setenv("SOFTMAC_JAX_TASK_CACHE", str(tmp_path / "cache"))
    calls = []

    def fake(self, params, target):  # finite at iteration 0, NaN gradient at iteration 1
        calls.append(1)
        bad = jnp.nan if len(calls) == 2 else 1.0
        return jnp.asarray(2.0 if len(calls) == 1 else 1.0), jax.tree.map(lambda a: jnp.full_like(a, bad), params)

    monkeypatch.setattr(door.Door, "value_and_grad", fake)  # the door's target is analytic: nothing compiles
    out = tmp_path / "door"
    base = ["run", "door", "--scale", "tiny", "--out", str(out), "--quiet", "--no-compile-cache", "--iters", "3"]
    assert cli.main(base) == 3
    err = capsys.readouterr().err
    assert "non-finite gradient at iteration 1" in err and "--resume" in err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["iterations"] == 1 and summary["final_loss"] == 2.0 and "iteration 1" in summary["stopped"]
    ck = load_npz(out / "checkpoint.npz")
    assert int(ck["iteration"]) == 1 and np.all(np.isfinite(ck["p000"]))
    assert [json.loads(x)["iter"] for x in (out / "log.jsonl").read_text().splitlines()] == [0]
    assert cli.main(base + ["--resume"]) == 0  # the third call is finite again
    assert [json.loads(x)["iter"] for x in (out / "log.jsonl").read_text().splitlines()] == [0, 1, 2]


def test_run_keeps_the_lowest_loss_iterate(tmp_path, monkeypatch):
    """best.npz holds the iterate of lowest loss (here iteration 1 of losses 3, 1, final 2;
    resumed: 4 at iteration 2, final 5), also across a resume; summary and
    load_run(best=True) report it."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from softmac_jax.tasks import door, runner
    from softmac_jax.tasks.base import load_npz

    monkeypatch.setenv("SOFTMAC_JAX_TASK_CACHE", str(tmp_path / "cache"))
    losses = iter([3.0, 1.0, 2.0, 4.0, 5.0])

    def fake(self, params, target):  # the door's target is analytic: nothing compiles
        return jnp.asarray(next(losses)), jax.tree.map(lambda a: jnp.ones_like(a), params)

    monkeypatch.setattr(door.Door, "value_and_grad", fake)
    out = tmp_path / "door"
    after = {}

    def grab(i, rec):  # the parameters after update i, as the checkpoint holds them
        after[i + 1] = {k: v for k, v in load_npz(out / "checkpoint.npz").items() if k.startswith("p")}

    s = runner.run("door", "tiny", 2, 0, out, quiet=True, progress=grab)  # losses 3, 1; final 2
    assert (s["best_loss"], s["best_iteration"]) == (1.0, 1)
    s = runner.run("door", "tiny", 3, 0, out, resume=True, quiet=True, progress=grab)  # loss 4 at iteration 2
    assert (s["best_loss"], s["best_iteration"]) == (1.0, 1) and s["final_loss"] == 5.0
    best = load_npz(out / "best.npz")
    assert int(best["iteration"]) == 1 and float(best["loss"]) == 1.0
    for k, v in after[1].items():
        np.testing.assert_array_equal(best[k], v)
    _, _, p0, p_best, _ = runner.load_run(out, best=True)
    np.testing.assert_array_equal(jax.tree.leaves(p_best)[0], after[1]["p000"])
    assert not np.array_equal(jax.tree.leaves(p_best)[0], jax.tree.leaves(p0)[0])


def test_render_warns_about_unconverged_cloth_solves():
    """The render's rollouts report a cloth solve that ended above tolerance (no silent divergence)."""
    import types
    import warnings

    import jax.numpy as jnp

    from softmac_jax import cloth, mesh
    from softmac_jax.tasks import runner

    cm = cloth.make_model(mesh.grid(3, 3, size=(0.1, 0.1), plane="xz"), k_stretch=10.0, k_bend=1e-3, density=0.2,
                          dt=1e-3)
    good = cloth.init_state(cm)
    state = types.SimpleNamespace(cloths=(good, good.replace(n_unconverged=jnp.asarray(3, good.n_unconverged.dtype))))
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        runner._check_cloth_solves(state, "run (initial trajectory)")
    assert len(w) == 1 and issubclass(w[0].category, RuntimeWarning)
    assert "cloth 1" in str(w[0].message) and "3 implicit solve" in str(w[0].message)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        runner._check_cloth_solves(types.SimpleNamespace(cloths=(good,)), "run")  # converged: silent
        runner._check_cloth_solves(types.SimpleNamespace(cloths=()), "run")  # no cloth: silent
