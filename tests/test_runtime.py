"""The package has no import-time side effects; configure_cpu() is the explicit switch."""

import json
import os
import subprocess
import sys

import pytest

_PROBE = r"""
import json, os, sys
before = os.environ.get("XLA_FLAGS", "")
import jax
n_cfg_before = jax.config.jax_num_cpu_devices
import softmac_jax
after = os.environ.get("XLA_FLAGS", "")
out = dict(before=before, after=after, n_cfg_before=n_cfg_before,
           n_cfg_after=jax.config.jax_num_cpu_devices)
if len(sys.argv) > 1:
    cfg = softmac_jax.configure_cpu(int(sys.argv[1]))
    out.update(ynn=cfg.ynn_flag, emitters=cfg.fusion_emitters_flag, n_devices=cfg.n_devices, reasons=list(cfg.reasons),
               flags=os.environ.get("XLA_FLAGS", ""))
    jax.numpy.zeros(1).block_until_ready()
    again = softmac_jax.configure_cpu()
    out.update(late_reasons=list(again.reasons))
out["devices"] = len(jax.devices())
print(json.dumps(out))
"""


def _run(*args, env_extra=None):
    env = {k: v for k, v in os.environ.items()
           if k not in ("XLA_FLAGS", "JAX_NUM_CPU_DEVICES", "SOFTMAC_CPU_DEVICES", "SOFTMAC_KEEP_XLA_FLAGS")}
    env.update(env_extra or {})
    r = subprocess.run([sys.executable, "-c", _PROBE, *args], capture_output=True, text=True, env=env,
                       timeout=120)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout.strip().splitlines()[-1])


def test_import_changes_no_setting():
    out = _run()
    assert out["after"] == out["before"] == ""
    assert out["n_cfg_after"] == out["n_cfg_before"]
    assert out["devices"] == 1


def test_configure_cpu_sets_devices_and_reports_when_late():
    out = _run("2")
    assert out["n_devices"] == 2 and out["devices"] == 2
    if out["ynn"]:
        assert "--xla_cpu_experimental_ynn_fusion_type=-reduce" in out["flags"]
    else:
        assert any("YNN" in r or "jaxlib" in r for r in out["reasons"])
    assert out["emitters"] == ("--xla_cpu_use_fusion_emitters=false" in out["flags"])
    assert out["emitters"] or any("fusion-emitters" in r for r in out["reasons"])
    # after a computation created the backend, a second call changes nothing and says why
    assert any("backend already exists" in r for r in out["late_reasons"])


def test_configure_cpu_respects_user_choice():
    out = _run("2", env_extra={"XLA_FLAGS": "--xla_force_host_platform_device_count=3"})
    assert out["n_devices"] is None and out["devices"] == 3
    assert any("device count is already set" in r for r in out["reasons"])


def test_configure_cpu_rejects_bad_count():
    from softmac_jax.runtime import configure_cpu

    with pytest.raises(ValueError, match="n_devices"):
        configure_cpu(0)
