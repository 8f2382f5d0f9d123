"""One car's samples split over several devices give the one-device plan.

JAX fixes its CPU device count at start-up, so the split runs in a fresh process started
with two CPU devices (``jax_num_cpu_devices``).
"""

import json
import os
import pathlib
import subprocess
import sys

import jax
import pytest

from dualguard import mppi
from dualguard.controllers import controller_config
from dualguard.dynamics import KinematicBicycle
from tools.cli import main

ROOT = pathlib.Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def fresh_env(tmp_path_factory):
    """The environment of a fresh CPU process, with a BRT cache this file's runs share."""
    return dict(os.environ, JAX_PLATFORMS="cpu", DUALGUARD_CACHE=str(tmp_path_factory.mktemp("cache")))

SCRIPT = r"""
import json, sys
import jax
jax.config.update("jax_num_cpu_devices", 2)
import numpy as np
from dualguard import controllers, mppi, racing

setup = racing.load_setup("oval", racing.BrtSettings(resolution=0.2, headings=16), log=lambda m: None)
base = setup.base_config.with_(samples=64, horizon=8, record=False)
x0 = jax.numpy.asarray(setup.track.start_pose, jax.numpy.float32)
two = tuple(jax.devices()[:2])
out = {"devices": len(jax.devices())}
for name in ("obs_penalty", "shield_mppi", "dualguard"):
    cfg = controllers.controller_config(name, base)
    one_step, split_step = mppi.jit_plan(cfg), mppi.jit_plan(cfg, control_to_host=True, sample_devices=two)
    a = mppi.init(cfg, jax.random.PRNGKey(3))
    b = mppi.replicate(a, two)
    args = mppi.replicate((x0, setup.guard, setup.task), two)
    u_diff = cost_diff = 0.0
    for _ in range(3):
        a, u_a, info_a = one_step(a, x0, setup.guard, setup.task)
        b, u_b, info_b = split_step(b, *args)
        u_diff = max(u_diff, float(np.abs(np.asarray(u_a) - np.asarray(u_b)).max()))
        cost_diff = max(cost_diff, float(np.abs(np.asarray(info_a.costs) - np.asarray(info_b.costs)).max()))
    hlo = split_step.lower(b, *args).compile().as_text()
    out[name] = {"u_diff": u_diff, "cost_diff": cost_diff,
                 "nominal_diff": float(np.abs(np.asarray(a.nominal) - np.asarray(b.nominal)).max()),
                 "u_devices": len(u_b.sharding.device_set), "u_memory": u_b.sharding.memory_kind,
                 "state_devices": len(b.nominal.sharding.device_set),
                 "half_rows": f"f32[32,8" in hlo or f"f32[32]" in hlo, "all_reduce": "all-reduce" in hlo}
try:
    mppi.jit_plan(base.with_(samples=63), sample_devices=two)
except ValueError as err:
    out["uneven"] = str(err)
print(json.dumps(out))
"""


@pytest.mark.slow
def test_two_devices_plan_as_one(fresh_env):
    """Each device rolls out half of the samples (its program holds 32-row arrays of the 64
    samples, and the update is all-reduced), yet the controls, every sample's cost and the
    warm start equal the one-device plan's over three chained calls, to the rounding of
    the sums over samples."""
    done = subprocess.run([sys.executable, "-c", SCRIPT], cwd=ROOT, env=fresh_env, capture_output=True, text=True,
                          timeout=900)
    assert done.returncode == 0, done.stderr[-3000:]
    out = json.loads(done.stdout.strip().splitlines()[-1])
    assert out["devices"] == 2
    for name in ("obs_penalty", "shield_mppi", "dualguard"):
        r = out[name]
        assert r["half_rows"] and r["all_reduce"], (name, r)
        assert r["u_diff"] <= 1e-5 and r["nominal_diff"] <= 1e-5 and r["cost_diff"] <= 1e-4, (name, r)
        assert r["u_devices"] == 2 and r["state_devices"] == 2 and r["u_memory"] == "pinned_host", (name, r)
    assert out["uneven"] == "63 samples do not split evenly over 2 devices"


def test_sample_split_refuses_bad_device_lists():
    base = controller_config("dualguard", mppi.MPPIConfig(model=KinematicBicycle(), samples=8, horizon=4))
    cpu = jax.devices("cpu")[0]
    with pytest.raises(ValueError, match="sample_devices is empty"):
        mppi.jit_plan(base, sample_devices=())
    with pytest.raises(ValueError, match="sample_devices repeats a device"):
        mppi.jit_plan(base, sample_devices=(cpu, cpu))
    with pytest.raises(ValueError, match="sample_devices splits the scan rollout; backend 'pallas_interpret'"):
        mppi.jit_plan(base.with_(backend="pallas_interpret"), sample_devices=(cpu,))


def test_bench_planner_splits_the_samples_in_a_fresh_process(fresh_env):
    """`bench planner --sample-devices 2` starts JAX's CPU as two devices and times the
    split plan (rows say so)."""
    bench = [sys.executable, "-m", "tools.cli", "bench", "planner", "--json", "--track", "oval", "--resolution", "0.2",
             "--headings", "16", "--controllers", "obs_penalty,dualguard", "--samples", "16", "--horizons", "4",
             "--repeats", "2", "--inner-steps", "2", "--sample-devices", "2"]
    done = subprocess.run(bench, cwd=ROOT, env=fresh_env, capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stderr[-3000:]
    rows = [json.loads(line) for line in done.stdout.splitlines() if line.startswith("{")]
    assert [(r["controller"], r["sample_devices"]) for r in rows] == [("obs_penalty", 2), ("dualguard", 2)]
    assert all(r["median_ms"] > 0 and r["device_ms"] > 0 for r in rows)


@pytest.mark.parametrize("args, message", [
    (["--sample-devices", "2", "--samples", "15"], "--samples 15 does not split evenly over --sample-devices 2"),
    (["--sample-devices", "2", "--backends", "pallas_interpret"], "--sample-devices splits the scan rollout"),
    (["--sample-devices", "0"], "--sample-devices must be at least 1, got 0"),
])
def test_bench_planner_refuses_sample_devices_it_cannot_use(capsys, args, message):
    """Refused in one line before JAX would have to start with more devices (so also in a
    process where it already started)."""
    assert main(["bench", "planner", *args]) == 2
    assert message in capsys.readouterr().err


def test_sample_devices_cannot_follow_the_start_of_jax(capsys):
    jax.devices()
    assert main(["bench", "planner", "--sample-devices", "2"]) == 2
    assert "--sample-devices must take effect before JAX starts" in capsys.readouterr().err
