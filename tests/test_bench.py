"""The benchmark suite (``softmac bench``): its JSON schema and table, never its timings."""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from benchmarks import suite  # noqa: E402


def test_every_part_is_a_script_with_a_quick_form():
    for name, part in suite.PARTS.items():
        path = ROOT / "benchmarks" / part.script
        assert path.exists(), name
        assert "--quick" in path.read_text(), f"{name}: no --quick option"
        assert part.title and (part.figures is None or callable(part.figures))
    assert any(p.in_quick for p in suite.PARTS.values())


def test_unknown_part_is_refused(tmp_path):
    with pytest.raises(ValueError, match="unknown benchmark part.*nope.*available"):
        suite.run(quick=True, only=["nope"], out_dir=tmp_path / "x")
    assert not (tmp_path / "x").exists()


def test_suite_json_schema_on_the_stability_part(tmp_path, monkeypatch):
    """One real part (the stability benchmark in its smoke form) through the suite: the suite JSON
    carries every field the docs table shows, the part's own JSON its summary, and a failing part
    is recorded as failed without stopping the suite."""
    monkeypatch.setitem(suite.PARTS, "stability", dataclasses.replace(suite.PARTS["stability"], quick=("--smoke",)))
    monkeypatch.setitem(suite.PARTS, "broken", suite.Part("stability.py", "a part that fails",
                                                          quick=("--no-such-option",)))
    rec = suite.run(quick=True, only=["stability", "broken"], out_dir=tmp_path, log=lambda *a: None)
    on_disk = json.loads((tmp_path / "suite_quick.json").read_text())
    assert on_disk == json.loads(json.dumps(rec, default=float))
    assert set(suite.SUITE_FIELDS) <= set(rec)
    assert rec["quick"] is True and rec["n_failed"] == 1
    for key in ("jax", "device", "cpu", "n_cpu", "time", "loadavg"):
        assert key in rec["environment"], key
    ok, broken = rec["parts"]
    for p in rec["parts"]:
        assert set(suite.PART_FIELDS) <= set(p)
    assert ok["status"] == "ok" and ok["returncode"] == 0 and ok["results"] == ["stability_smoke.json"]
    assert broken["status"] == "failed" and broken["returncode"] != 0 and broken["results"] == []
    payload = json.loads((tmp_path / "stability_smoke.json").read_text())
    for key in ("environment", "summary", "dt_limit", "stiffness", "long_run", "random"):
        assert key in payload, key
    s = payload["summary"]
    # the smoke run's physics: the elastic block is stable at the default CFL and a little above
    assert s["min_cfl_limit"] >= 0.5 and s["stiffness_unstable"] == 0 and s["long_run_stable"] is True
    assert s["random_unstable"] == 0 and s["random_scenes"] == 3
    assert ok["figures"]["min_cfl_limit"] == s["min_cfl_limit"]
    text, md = suite.table(rec), suite.markdown_table(rec)
    assert "stability" in text and "failed" in text
    assert md.count("\n| ") == 1 + 2 and "min_cfl_limit" in md  # header row + one row per part


def test_softmac_bench_command(capsys):
    from softmac_jax import cli

    assert cli.main(["bench", "--list"]) == 0
    out = capsys.readouterr().out
    assert all(name in out for name in suite.PARTS)
    assert cli.main(["bench", "--only", "nope"]) == 2
    assert "unknown benchmark part(s) nope" in capsys.readouterr().err
