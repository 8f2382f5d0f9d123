"""Sharded evaluation: the same seeds give the same results on 1 and on 4 devices.

JAX fixes its device count at start-up, so each run is a fresh process; the CPU is
split into 4 devices with ``--xla_force_host_platform_device_count=4``.
"""

import json
import os
import pathlib
import subprocess
import sys

import numpy as np
import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]

SCRIPT = r"""
import sys
import jax, numpy as np
from dualguard import controllers, mppi, racing
from sim import closed_loop, env as env_lib

setup = racing.load_setup("oval", racing.BrtSettings(resolution=0.1, headings=32), log=lambda m: None)
env = env_lib.make_env(setup.track, env_lib.EnvConfig(laps=1, obs_noise=(0.01, 0.01, 0.01, 0.01)))
base = setup.base_config.with_(samples=16, horizon=8, record=False, filter_samples=True)
names = ("dualguard", "obs_penalty", "shield_mppi")
switches = jax.tree_util.tree_map(lambda *xs: np.concatenate([np.stack([np.asarray(x) for x in xs])] * 2),
                                  *[mppi.Switches.of(controllers.controller_config(n, base)) for n in names])
keys = jax.random.split(jax.random.PRNGKey(7), 6)  # 6 episodes: not a multiple of 4 devices
final, records = closed_loop.run(base, env, setup.guard, setup.task, keys, 40, switches)
np.savez(sys.argv[1], devices=len(jax.devices()), state=records.state, control=records.control,
         cost=records.cost, reason=final.reason, laps=final.laps.distance)
"""


def _run(tmp_path, devices: int) -> dict:
    out = tmp_path / f"run{devices}.npz"
    env = dict(os.environ, JAX_PLATFORMS="cpu", DUALGUARD_CACHE=str(tmp_path / "cache"),
               XLA_FLAGS=f"--xla_force_host_platform_device_count={devices}")
    subprocess.run([sys.executable, "-c", SCRIPT, str(out)], cwd=ROOT, env=env, check=True, timeout=900)
    with np.load(out) as z:
        return dict(z)


@pytest.mark.slow
def test_one_and_four_devices_give_identical_results(tmp_path):
    one, four = _run(tmp_path, 1), _run(tmp_path, 4)
    assert int(one["devices"]) == 1 and int(four["devices"]) == 4
    for key in ("state", "control", "cost", "reason", "laps"):
        np.testing.assert_array_equal(four[key], one[key], err_msg=key)
    assert one["state"].shape == (6, 40, 4)


@pytest.mark.slow
def test_bench_sim_shards_the_physics_over_two_devices(tmp_path):
    """The physics-only run places the environment on every device of its mesh (it was
    left on the first one, and two devices failed with incompatible devices)."""
    env = dict(os.environ, JAX_PLATFORMS="cpu", DUALGUARD_CACHE=str(tmp_path / "cache"),
               XLA_FLAGS="--xla_force_host_platform_device_count=2")
    args = ["bench", "sim", "--json", "--planners", "none", "--cars", "4", "--devices", "2", "--steps", "2",
            "--repeats", "1", "--track", "oval", "--resolution", "0.1", "--headings", "32"]
    done = subprocess.run([sys.executable, "-m", "tools.cli", *args], cwd=ROOT, env=env, capture_output=True,
                          text=True, timeout=900)
    assert done.returncode == 0, done.stderr[-2000:]
    row = json.loads(done.stdout.strip().splitlines()[-1])
    assert (row["cars"], row["devices"], row["steps"]) == (4, 2, 2) and row["car_seconds_per_second"] > 0


def test_padding_fills_any_device_count_from_one_episode():
    from sim.closed_loop import pad_batch

    keys = np.arange(6).reshape(3, 2)
    np.testing.assert_array_equal(pad_batch(keys, 3), keys)
    np.testing.assert_array_equal(pad_batch(keys, 8)[:, 0], [0, 2, 4, 0, 2, 4, 0, 2])
    assert pad_batch(keys[:1], 8).shape == (8, 2)  # one episode on eight devices (was 2 rows)
