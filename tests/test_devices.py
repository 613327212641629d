"""Scaling past one device, on CPU: two forced host devices
(XLA_FLAGS=--xla_force_host_platform_device_count=2, set before JAX starts,
hence subprocesses). Training spreads its envs over both with Brax's pmap;
the sweep shards its grid with jax.sharding and must equal one device."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

# two-device runs in fresh processes (train.py training, a sweep), 25-30 s together
pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "XLA_FLAGS": f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count=2",
       "PYTHONPATH": str(ROOT)}

SWEEP = """
import jax, json
from dronegates_jax.evaluation import rollout as evaluation
from dronegates_jax.evaluation.scripted import steer_to_prediction
import dronegates_jax as dg
p = dg.EnvParams()
pol = lambda o: steer_to_prediction(o, p)
kw = dict(drone_mults=[1.0, 2.0, 3.0], gate_mults=[1.0, 2.0])
two = evaluation.sweep_speed(pol, p, jax.random.PRNGKey(0), options=evaluation.SweepOptions(num_episodes=32), **kw)
one = evaluation.sweep_speed(pol, p, jax.random.PRNGKey(0),
                             options=evaluation.SweepOptions(num_episodes=32, devices=jax.devices()[:1]), **kw)
print(json.dumps({"devices": jax.device_count(), "two": two, "one": one}))
"""


def test_sweep_sharded_over_two_devices_equals_one():
    res = subprocess.run([sys.executable, "-c", SWEEP], capture_output=True, text=True, env=ENV, timeout=600)
    assert res.returncode == 0, res.stderr[-2000:]
    out = json.loads(res.stdout.strip().splitlines()[-1])
    assert out["devices"] == 2
    assert [r["success_rate"] for r in out["two"]] == [r["success_rate"] for r in out["one"]]
    assert [r["mean_return"] for r in out["two"]] == [r["mean_return"] for r in out["one"]]


def test_train_on_two_devices(tmp_path):
    cmd = [sys.executable, str(ROOT / "train.py"), "--devices", "2", "--num-envs", "256", "--timesteps", "20000",
           "--episodes", "128", "--epochs", "2", "--out", str(tmp_path / "run"), "--cache", "off"]
    res = subprocess.run(cmd, capture_output=True, text=True, env=ENV, timeout=900, cwd=tmp_path)
    assert res.returncode == 0, res.stderr[-2000:]
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["env_steps"] >= 20_000 and summary["episodes"] == 128
    config = json.loads((tmp_path / "run" / "config.json").read_text())
    assert config["train"]["devices"] == 2
