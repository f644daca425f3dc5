"""Importing the package does no device work: no JAX array, so no backend, is made at import.

An array created at import (a module- or class-level `jnp` constant) starts a backend
before the user has had a chance to configure JAX (`jax_enable_x64`, the platform, the
memory fraction), and is made in whatever precision was set then. Each check runs in a
fresh interpreter, as nothing in this test session's own process can be un-imported.
"""

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

# Every JAX array is placed on a device, and the first one initialises the backends:
# `xla_bridge._backends` (jax 0.4.30 to 0.10.x at least) is empty until then. The
# check first proves that it sees an array being made, so that a jax that renamed the
# internal fails here instead of passing vacuously.
_PROBE = r"""
import importlib, json, pkgutil, sys
import jax
from jax._src import xla_bridge
assert isinstance(xla_bridge._backends, dict) and not xla_bridge._backends, "a backend before any import"
modules = []
for name in sys.argv[1:]:
    module = importlib.import_module(name)
    modules.append(name)
    if hasattr(module, "__path__"):
        # Every submodule too: a lazily imported one (the CLI, the offline builders)
        # must not create arrays either. `__main__` runs the CLI when imported: skipped.
        for info in pkgutil.walk_packages(module.__path__, name + "."):
            if not info.name.endswith(".__main__"):
                importlib.import_module(info.name)
                modules.append(info.name)
before = sorted(xla_bridge._backends)
import jax.numpy as jnp
jnp.zeros(())
after = sorted(xla_bridge._backends)
print(json.dumps({"modules": modules, "before": before, "after": after}))
"""


def _probe(*modules):
    run = subprocess.run(
        [sys.executable, "-c", _PROBE, *modules], cwd=ROOT, capture_output=True, text=True, timeout=300
    )
    assert run.returncode == 0, run.stderr[-3000:]
    return json.loads(run.stdout.strip().splitlines()[-1])


@pytest.mark.timeout(600)
def test_import_creates_no_array():
    out = _probe("momrisk_jax", "momrisk_jax.offline")
    assert {"momrisk_jax._moments", "momrisk_jax._cli", "momrisk_jax.offline._fit"} <= set(out["modules"]), out["modules"]
    assert out["before"] == [], f"importing momrisk_jax started the JAX backend(s) {out['before']}"
    # The probe sees an array when one is made (the internal it reads is live).
    assert out["after"], "xla_bridge._backends stayed empty after jnp.zeros: the probe is blind on this jax"
