"""The notebooks in notebooks/: they run top to bottom at the tiny scale, their own
checks hold, and the repository copies carry no outputs.

Each notebook is executed in a fresh ``python3`` kernel (this interpreter's
ipykernel) by nbclient with ``SOFTMAC_NOTEBOOK_SCALE=tiny``, working directory a
temporary folder.  A notebook's first code cell is its parameters cell (tag
``parameters``) and reads that variable; its physics and gradient checks are
``assert`` statements in cells tagged ``asserts`` (e.g. the gradient against a
central finite difference, the loss after optimisation against the initial one),
so a failing check is a failing cell, reported with the cell's source.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")
pytest.importorskip("ipykernel")

NOTEBOOK_DIR = Path(__file__).resolve().parents[1] / "notebooks"
NOTEBOOKS = sorted(NOTEBOOK_DIR.glob("*.ipynb"))
SCALE_VAR = "SOFTMAC_NOTEBOOK_SCALE"
CELL_TIMEOUT_S = 600  # per cell; a tiny notebook's slowest cell (the first compilation) takes far less
# tests/conftest.py sets this device count for the suite; the notebooks call
# softmac_jax.configure_cpu() themselves, which leaves XLA_FLAGS alone when it is set.
CONFTEST_XLA_FLAGS = "--xla_force_host_platform_device_count=2"


def _read(path: Path):
    return nbformat.read(path, as_version=4)


def _tagged(nb, tag: str):
    return [c for c in nb.cells if tag in c.get("metadata", {}).get("tags", [])]


def _kernel_env() -> dict:
    env = dict(os.environ)
    env[SCALE_VAR] = "tiny"
    env["MPLBACKEND"] = "Agg"
    if env.get("XLA_FLAGS") == CONFTEST_XLA_FLAGS:
        del env["XLA_FLAGS"]  # let the notebook's configure_cpu() apply the project's settings
    # the kernel must import this checkout's softmac_jax even without an editable install
    repo = str(NOTEBOOK_DIR.parent)
    env["PYTHONPATH"] = repo + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return env


def test_notebooks_present():
    names = {p.name for p in NOTEBOOKS}
    for want in ("quickstart.ipynb", "rigid_to_mpm.ipynb", "mpm_to_rigid.ipynb", "fit_material.ipynb", "mpm_to_cloth.ipynb", "cloth_to_mpm.ipynb"):
        assert want in names, f"notebooks/{want} missing (have {sorted(names)})"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_notebook_outputs_stripped_and_structure(path):
    nb = _read(path)
    nbformat.validate(nb)
    code = [c for c in nb.cells if c.cell_type == "code"]
    assert code, f"{path.name}: no code cells"
    for i, c in enumerate(code):
        assert c.get("outputs", []) == [], f"{path.name}: code cell {i} has outputs (strip them)"
        assert c.get("execution_count") is None, f"{path.name}: code cell {i} has an execution_count"
    first = code[0]
    assert "parameters" in first.metadata.get("tags", []), f"{path.name}: first code cell is not tagged 'parameters'"
    assert SCALE_VAR in first.source, f"{path.name}: the parameters cell does not read {SCALE_VAR}"
    checks = _tagged(nb, "asserts")
    assert checks and all("assert " in c.source for c in checks), f"{path.name}: no 'asserts' cell with assert statements"
    assert nb.metadata.get("kernelspec", {}).get("name") == "python3", f"{path.name}: kernelspec is not python3"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_notebook_runs_tiny_and_its_checks_hold(path, tmp_path):
    nb = _read(path)
    client = nbclient.NotebookClient(nb, timeout=CELL_TIMEOUT_S, kernel_name="python3",
                                     resources={"metadata": {"path": str(tmp_path)}})
    # a CellExecutionError names the cell (an assert cell: the failed physics or gradient check)
    client.execute(env=_kernel_env())
    ran = [c for c in nb.cells if c.cell_type == "code"]
    assert all(c.execution_count is not None for c in ran), f"{path.name}: some cells did not run"
    errors = [o for c in ran for o in c.outputs if o.get("output_type") == "error"]
    assert not errors, f"{path.name}: {errors[0].get('ename')}: {errors[0].get('evalue')}"
    # the parameters cell really switched to the tiny scale
    text = "".join(o.get("text", "") for c in ran for o in c.outputs if o.get("output_type") == "stream")
    assert "scale: tiny" in text, f"{path.name}: the notebook did not print 'scale: tiny'"
