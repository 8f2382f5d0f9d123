"""One car's samples split over several devices give the one-device plan, and the
commands that time it (`bench planner`, `eval`, `nav`) take it, by default (auto) where
each device keeps enough sample steps.

JAX fixes its CPU device count at start-up, so the split runs in fresh processes, whose
first command starts JAX's CPU with the devices it asks for.
"""

import json
import os
import pathlib
import subprocess
import sys

import jax
import pytest

from dualguard import mppi, placement
from dualguard.controllers import controller_config
from dualguard.dynamics import KinematicBicycle
from tools.cli import main
from tools.common import CommandError
from tools.devices import auto_sample_devices, refuse_kernel_split, sample_devices_for, usable_cores

ROOT = pathlib.Path(__file__).resolve().parents[1]


# One fresh process: `bench planner --sample-devices 2 1` first (it starts JAX's CPU as
# two devices), then the plans compared.
SCRIPT = r"""
import contextlib, io, json, sys
from tools.cli import main
bench_out = io.StringIO()
with contextlib.redirect_stdout(bench_out):
    bench_code = main(["bench", "planner", "--json", "--track", "oval", "--resolution", "0.2", "--headings", "16",
                       "--controllers", "obs_penalty,dualguard", "--samples", "16", "--horizons", "4",
                       "--repeats", "2", "--inner-steps", "2", "--sample-devices", "2", "1"])
import jax
import numpy as np
from dualguard import controllers, mppi, placement, racing
from dualguard.controller import Controller

setup = racing.load_setup("oval", racing.BrtSettings(resolution=0.2, headings=16), log=lambda m: None)
base = setup.base_config.with_(samples=64, horizon=8, record=False)
x0 = jax.numpy.asarray(setup.track.start_pose, jax.numpy.float32)
two = tuple(jax.devices()[:2])
out = {"devices": len(jax.devices()), "bench_code": bench_code,
       "bench_rows": [json.loads(line) for line in bench_out.getvalue().splitlines() if line.startswith("{")]}
for name in ("obs_penalty", "shield_mppi", "dualguard"):
    cfg = controllers.controller_config(name, base)
    one_step, split_step = placement.jit_plan(cfg), placement.jit_plan(cfg, control_to_host=True, sample_devices=two)
    a = mppi.init(cfg, jax.random.PRNGKey(3))
    b = placement.replicate(a, two)
    args = placement.replicate((x0, setup.guard, setup.task), two)
    car = Controller(cfg, setup.guard, setup.task, jax.random.PRNGKey(3), sample_devices=two)
    u_diff = cost_diff = car_diff = 0.0
    for _ in range(3):
        a, u_a, info_a = one_step(a, x0, setup.guard, setup.task)
        b, u_b, info_b = split_step(b, *args)
        car_diff = max(car_diff, float(np.abs(car(np.asarray(x0)) - np.asarray(u_b)).max()))
        u_diff = max(u_diff, float(np.abs(np.asarray(u_a) - np.asarray(u_b)).max()))
        cost_diff = max(cost_diff, float(np.abs(np.asarray(info_a.costs) - np.asarray(info_b.costs)).max()))
    hlo = split_step.lower(b, *args).compile().as_text()
    out[name] = {"u_diff": u_diff, "cost_diff": cost_diff, "car_diff": car_diff,
                 "car_devices": len(car.state.nominal.sharding.device_set),
                 "nominal_diff": float(np.abs(np.asarray(a.nominal) - np.asarray(b.nominal)).max()),
                 "u_devices": len(u_b.sharding.device_set), "u_memory": u_b.sharding.memory_kind,
                 "state_devices": len(b.nominal.sharding.device_set),
                 "half_rows": "f32[32,8" in hlo or "f32[32]" in hlo, "all_reduce": "all-reduce" in hlo}
try:
    placement.jit_plan(base.with_(samples=63), sample_devices=two)
except ValueError as err:
    out["uneven"] = str(err)
print(json.dumps(out))
"""


# Another fresh process: `eval`, `nav` and `bench planner` with the default
# --sample-devices (0, auto), eval first, at K x H that auto keeps on one device
# (250 x 100) and splits over two (500 x 100 for eval and bench, 1000 x 50 for nav).
AUTO_SCRIPT = r"""
import contextlib, io, json, sys
from tools.cli import main
eval_code = main(["eval", "--track", "oval", "--controllers", "dualguard", "--episodes", "1", "--laps", "1",
                  "--samples", "500", "--horizon", "100", "--time-limit", "0.1", "--resolution", "0.2",
                  "--headings", "16", "--out", sys.argv[1]])
nav_out = io.StringIO()
with contextlib.redirect_stdout(nav_out):
    nav_code = main(["nav", *sys.argv[2].split()])
bench_out = io.StringIO()
with contextlib.redirect_stdout(bench_out):
    bench_code = main(["bench", "planner", "--json", "--track", "oval", "--resolution", "0.2", "--headings", "16",
                       "--controllers", "dualguard", "--samples", "250", "500", "--horizons", "100",
                       "--repeats", "2", "--inner-steps", "0"])
import jax
print(json.dumps({"devices": len(jax.devices()), "eval_code": eval_code, "bench_code": bench_code,
                  "nav_code": nav_code, "nav": json.loads(nav_out.getvalue().strip().splitlines()[-1]),
                  "bench_rows": [json.loads(line) for line in bench_out.getvalue().splitlines()
                                 if line.startswith("{")]}))
"""

# The planar navigation of the auto process, which the test runs again on one device.
NAV_ARGS = ("--episodes 2 --samples 1000 --horizon 50 --steps 40 --resolution 41 41 24 "
            "--controllers dualguard --num-obstacles 12 --json")


def _fresh_process(tmp, script: str) -> dict:
    """Runs ``script`` in a fresh Python (JAX on the CPU, the cache under ``tmp``) with
    ``tmp / "eval"`` and :data:`NAV_ARGS` as its arguments; returns the JSON of its last line."""
    env = dict(os.environ, JAX_PLATFORMS="cpu", DUALGUARD_CACHE=str(tmp / "cache"))
    done = subprocess.run([sys.executable, "-c", script, str(tmp / "eval"), NAV_ARGS], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stderr[-3000:]
    return json.loads(done.stdout.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def two_devices(tmp_path_factory):
    """The fresh process's findings."""
    return _fresh_process(tmp_path_factory.mktemp("split"), SCRIPT)


@pytest.fixture(scope="module")
def auto_devices(tmp_path_factory):
    """The auto process's findings, its eval's output folder and its cache folder."""
    tmp = tmp_path_factory.mktemp("auto")
    return _fresh_process(tmp, AUTO_SCRIPT), tmp / "eval", tmp / "cache"


@pytest.mark.slow
def test_two_devices_plan_as_one(two_devices):
    """Each device rolls out half of the samples (its program holds 32-row arrays of the 64
    samples, and the update is all-reduced), yet the controls, every sample's cost and the
    warm start equal the one-device plan's over three chained calls, to the rounding of
    the sums over samples; a Controller split over the two gives the split plan's controls."""
    out = two_devices
    assert out["devices"] == 2
    for name in ("obs_penalty", "shield_mppi", "dualguard"):
        r = out[name]
        assert r["half_rows"] and r["all_reduce"], (name, r)
        assert r["u_diff"] <= 1e-5 and r["nominal_diff"] <= 1e-5 and r["cost_diff"] <= 1e-4, (name, r)
        assert r["u_devices"] == 2 and r["state_devices"] == 2 and r["u_memory"] == "pinned_host", (name, r)
        assert r["car_diff"] == 0 and r["car_devices"] == 2, (name, r)
    assert out["uneven"] == "63 samples do not split evenly over 2 devices"


@pytest.mark.slow
def test_bench_planner_times_the_split_planner(two_devices):
    """`bench planner --sample-devices 2 1` starts JAX's CPU as two devices (the most either
    count needs) and times, in turn in that one process, the plans split over both and
    those on one (rows say which)."""
    out = two_devices
    assert out["bench_code"] == 0 and out["devices"] == 2
    rows = out["bench_rows"]
    assert [(r["controller"], r["sample_devices"]) for r in rows] == [
        ("obs_penalty", 2), ("dualguard", 2), ("obs_penalty", 1), ("dualguard", 1)]
    assert all(r["median_ms"] > 0 and r["device_ms"] > 0 for r in rows)


@pytest.mark.slow
def test_auto_splits_where_each_device_keeps_enough_samples(auto_devices):
    """With the default --sample-devices (auto), `eval` starts the CPU with the devices
    auto gives K = 500, H = 100 on this machine's cores (two on the 2-core machine, 25,000
    sample steps each), times the planners split over them and runs the closed loop on
    one device; `bench planner` in that process then splits K = 500 as eval did and keeps
    K = 250 on one device (on the 2-core machine; on more cores, 12,500 each, two)."""
    out, folder, _ = auto_devices
    split = auto_sample_devices(500, 100, usable_cores())
    assert out["eval_code"] == 0 and out["bench_code"] == 0 and out["devices"] == split
    summary = json.loads((folder / "summary.json").read_text())
    config = summary["config"]
    assert summary["comp_time_devices"] == split and config["closed_loop_devices"] == 1
    assert config["options"]["sample_devices"] == 0
    small = auto_sample_devices(250, 100, usable_cores(), split)
    assert small == 1 or usable_cores() > 2
    assert [(r["samples"], r["sample_devices"]) for r in out["bench_rows"]] == [(250, small), (500, split)]


@pytest.mark.slow
def test_nav_times_split_planners_and_runs_the_same_episodes(auto_devices, monkeypatch, capsys):
    """`nav` in the auto process times K = 1000, H = 50 split over the devices auto picks,
    and its episodes are those of a run on one device (this process): crashes, goals,
    relative costs and margins alike."""
    jax.devices()  # this process's JAX starts as one device before nav could ask for more
    out, _, cache = auto_devices
    assert out["nav_code"] == 0
    split = out["nav"]
    assert split["config"]["comp_time_devices"] == auto_sample_devices(1000, 50, usable_cores(), out["devices"])
    monkeypatch.setenv("DUALGUARD_CACHE", str(cache))
    assert main(["nav", *NAV_ARGS.split()]) == 0
    one = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert one["config"]["comp_time_devices"] == 1
    for name, row in one["controllers"].items():
        timing = {"comp_time_ms", "comp_time_p90_ms"}
        assert {k: v for k, v in row.items() if k not in timing} == {
            k: v for k, v in split["controllers"][name].items() if k not in timing}, name


@pytest.mark.parametrize("samples, horizon, cores, split", [
    (250, 100, 2, 1), (500, 50, 2, 1), (500, 100, 2, 2), (1000, 50, 2, 2), (1000, 25, 2, 1), (1000, 100, 2, 2),
    (4000, 100, 2, 2), (1000, 100, 1, 1), (999, 100, 2, 1), (16, 8, 2, 1), (249, 101, 2, 1),
    # more than two cores: at most half of them, 12,500 sample steps each
    (250, 100, 4, 2), (250, 50, 16, 1), (750, 100, 4, 2), (1000, 100, 3, 2), (1000, 100, 8, 4),
    (1000, 100, 16, 8), (4000, 100, 16, 8), (750, 100, 16, 6), (999, 100, 16, 3),
])
def test_auto_sample_devices_leaves_each_device_enough_sample_steps(samples, horizon, cores, split):
    assert auto_sample_devices(samples, horizon, cores) == split


def test_auto_sample_devices_keeps_to_the_devices_there_are():
    assert auto_sample_devices(1000, 100, 16, devices=2) == 2
    assert auto_sample_devices(1000, 100, 16, devices=5) == 5
    assert auto_sample_devices(1000, 100, 2, devices=4) == 2
    assert auto_sample_devices(1000, 100, 16, devices=1) == 1


def test_auto_keeps_one_device_where_jax_started_with_one():
    """In a process whose JAX has one CPU device (this one), auto splits nothing, nor where
    splitting is not allowed (a kernel backend, --distributed)."""
    jax.devices()
    assert sample_devices_for(0, 4000, 100) is None and sample_devices_for(0, 4000, 100, may_split=False) is None
    assert sample_devices_for(1, 4000, 100) is None


def test_a_split_is_refused_where_the_planner_resolves_to_the_kernel():
    """`--backend auto` (eval) and nav's planner resolve to the Pallas kernel on a GPU,
    which only shows once JAX has started: a split of it is refused in one line, one
    device or the scan is not."""
    cpu = tuple(jax.devices("cpu")[:1])
    refuse_kernel_split(None, "nav's planner", "pallas", "leave --sample-devices at 0 or 1 here")
    refuse_kernel_split(cpu, "--backend auto", "scan", "pass --backend scan")
    with pytest.raises(CommandError, match=r"^--sample-devices splits the scan rollout; --backend auto resolves to "
                                           r"pallas on this cpu: pass --backend scan$"):
        refuse_kernel_split(cpu, "--backend auto", "pallas", "pass --backend scan")


def test_sample_split_refuses_bad_device_lists():
    base = controller_config("dualguard", mppi.MPPIConfig(model=KinematicBicycle(), samples=8, horizon=4))
    cpu = jax.devices("cpu")[0]
    with pytest.raises(ValueError, match="sample_devices is empty"):
        placement.jit_plan(base, sample_devices=())
    with pytest.raises(ValueError, match="sample_devices repeats a device"):
        placement.jit_plan(base, sample_devices=(cpu, cpu))
    with pytest.raises(ValueError, match="sample_devices splits the scan rollout; backend 'pallas_interpret'"):
        placement.jit_plan(base.with_(backend="pallas_interpret"), sample_devices=(cpu,))


@pytest.mark.parametrize("args, message", [
    (["bench", "planner", "--sample-devices", "2", "--samples", "15"],
     "--samples 15 does not split evenly over --sample-devices 2"),
    (["bench", "planner", "--sample-devices", "2", "--backends", "pallas_interpret"],
     "--sample-devices splits the scan rollout; --backends pallas_interpret runs on one device"),
    (["bench", "planner", "--sample-devices", "-1"], "--sample-devices must be 0 (auto) or more, got -1"),
    (["bench", "planner", "--sample-devices", "1", "3", "--samples", "16"],
     "--samples 16 does not split evenly over --sample-devices 3"),
    (["eval", "--sample-devices", "2", "--samples", "999"],
     "--samples 999 does not split evenly over --sample-devices 2"),
    (["eval", "--sample-devices", "2", "--backend", "pallas"],
     "--sample-devices splits the scan rollout; --backend pallas runs on one device"),
    (["eval", "--sample-devices", "2", "--distributed"], "not with --distributed"),
    (["eval", "--sample-devices", "-1"], "--sample-devices must be 0 (auto) or more, got -1"),
    (["nav", "--sample-devices", "-1"], "--sample-devices must be 0 (auto) or more, got -1"),
    (["nav", "--sample-devices", "2", "--samples", "251"],
     "--samples 251 does not split evenly over --sample-devices 2"),
])
def test_commands_refuse_sample_devices_they_cannot_use(capsys, args, message):
    """Refused in one line before any work (and before JAX would have to start with more
    devices, so also in a process where it already started)."""
    assert main(args) == 2
    assert message in capsys.readouterr().err


@pytest.mark.parametrize("command", [["bench", "planner"], ["eval"], ["nav"]])
def test_sample_devices_cannot_follow_the_start_of_jax_with_fewer(capsys, command):
    jax.devices()
    assert main(command + ["--sample-devices", "2"]) == 2
    assert ("--sample-devices must take effect before JAX starts; it started already, with 1 CPU device(s)"
            in capsys.readouterr().err)
