"""Bounds for a batch of states sharded over several (CPU) devices equal the single-device ones."""

import os
import subprocess
import sys
import textwrap
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

# Runs in a fresh interpreter: the device count is fixed when JAX starts.
SCRIPT = textwrap.dedent(
    """
    import jax
    jax.config.update("jax_enable_x64", True)
    import numpy as np
    from jax.sharding import Mesh, NamedSharding, PartitionSpec
    import momrisk_jax as mr

    devices = jax.devices()
    assert len(devices) == 4, devices
    problem = mr.load_problem(r"{path}")
    model = mr.advanced.RiskModel(problem, 12, method="paper")
    states = np.random.default_rng(0).uniform(problem.state.low, problem.state.high, size=(64, 2))
    # The model is an argument, replicated; the states are sharded along the batch.
    f = jax.jit(jax.vmap(lambda m, s: m.bounds(s), in_axes=(None, 0)))

    single = f(model, jax.device_put(states, devices[0]))
    mesh = Mesh(np.array(devices), ("batch",))
    sharded_states = jax.device_put(states, NamedSharding(mesh, PartitionSpec("batch")))
    sharded = f(model, sharded_states)
    assert len(sharded.lower.sharding.device_set) == 4, sharded.lower.sharding
    assert {{s.data.shape for s in sharded.upper.addressable_shards}} == {{(16,)}}
    for a, b in zip((sharded.lower, sharded.upper), (single.lower, single.upper)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert 0.0 < float(np.asarray(single.upper).mean()) < 1.0
    print("ok")
    """
)


def test_sharded_batch_equals_single_device():
    env = dict(os.environ)
    env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=4").strip()
    env["JAX_PLATFORMS"] = "cpu"
    script = SCRIPT.format(path=ROOT / "examples/problems/example1_state.toml")
    result = subprocess.run(
        [sys.executable, "-c", script], env=env, cwd=ROOT, capture_output=True, text=True, timeout=300
    )
    assert result.returncode == 0, result.stderr[-4000:]
    assert result.stdout.strip().endswith("ok")
