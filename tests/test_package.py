"""The package installs as a wheel and finds its data (the MJCF models) when installed.

Builds a wheel of a copy of the project (``pip wheel --no-deps --no-build-isolation``,
so no network), installs it into a fresh virtual environment that sees the project's
dependencies (a ``.pth`` line pointing at this interpreter's site-packages, whose own
``.pth`` files, among them the editable install's hook, are then not processed) but not
the source tree, and loads the Panda from a working directory outside the repository.
"""

from __future__ import annotations

import importlib.util
import os
import shutil
import subprocess
import sys
import sysconfig
import textwrap
from pathlib import Path

import pytest

pytest.importorskip("mujoco")

ROOT = Path(__file__).resolve().parent.parent

CHECK = textwrap.dedent(
    """
    import sys
    from pathlib import Path
    import softmac_jax
    from softmac_jax import articulated as art, mjcf
    site = Path(sys.argv[1]).resolve()
    src = Path(softmac_jax.__file__).resolve()
    assert site in src.parents, f"imported {src}, not the installed wheel under {site}"
    path = mjcf.model_path("panda")
    assert site in path.resolve().parents and path.is_file(), path
    assert (path.parent / "README.md").is_file()
    model = mjcf.load_model("panda")
    state = art.step(model, art.init_state(model))
    print(model.n_body, model.n_geom, model.geom_names[0], state.q.shape[0])
    """
)


def _run(cmd, **kw):
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=300, **kw)
    assert out.returncode == 0, f"{cmd}\nstdout:\n{out.stdout}\nstderr:\n{out.stderr}"
    return out.stdout


@pytest.mark.skipif(
    importlib.util.find_spec("wheel") is None,
    reason="building a wheel without build isolation needs the `wheel` package (setuptools < 70.1)",
)
def test_wheel_installs_and_loads_the_panda_outside_the_repo(tmp_path):
    src = tmp_path / "src"  # a copy: building writes build/ and *.egg-info next to the sources
    src.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(ROOT / name, src / name)
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", "*.egg-info")
    shutil.copytree(ROOT / "softmac_jax", src / "softmac_jax", ignore=ignore)
    dist = tmp_path / "dist"
    pip = [sys.executable, "-m", "pip", "--disable-pip-version-check", "-q"]
    _run(pip + ["wheel", "--no-deps", "--no-build-isolation", "--no-index", "-w", str(dist), str(src)])
    (wheel,) = dist.glob("softmac_jax-*.whl")

    venv = tmp_path / "venv"
    _run([sys.executable, "-m", "venv", "--without-pip", str(venv)])
    py = venv / "bin" / "python"
    site = Path(_run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"]).strip())
    (site / "project_deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    _run(pip + ["--python", str(py), "install", "--no-deps", "--no-index", str(wheel)])

    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME", "VIRTUAL_ENV")}
    out = _run([str(py), "-c", CHECK, str(site)], cwd=elsewhere, env=env).split()
    assert out == ["11", "9", "hand_capsule", "9"], out
