"""Sharded evaluation: the same seeds give the same results on one device and on four,
those of a two-process job (``eval --distributed``) of two devices each.

JAX fixes its device count at start-up, so each run is a fresh process; the CPU is
split into devices with ``--xla_force_host_platform_device_count``.
"""

import json
import os
import pathlib
import socket
import subprocess
import sys

import numpy as np
import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]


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


EVAL = ["eval", "--track", "oval", "--controllers", "obs_penalty,shield_mppi", "--episodes", "3", "--laps", "1",
        "--samples", "16", "--horizon", "8", "--time-limit", "0.8", "--resolution", "0.2", "--headings", "16",
        "--obs-noise", "0.01", "0.01", "0.01", "0.01"]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_a_two_process_job_of_four_devices_gives_the_one_device_results(tmp_path):
    """`eval --distributed`: two processes of two CPU devices each, joined over localhost,
    give bitwise the episodes of one process on one device. The 6 episodes (3 of each
    controller, one compiled loop of traced switches) are not a multiple of the 4
    devices, so the batch is padded. Process 0 alone times, prints and writes; process 1
    writes nothing. (MJX placed its model on the job's first device, another process's,
    and process 1 failed.)"""
    port = _free_port()
    env = dict(os.environ, JAX_PLATFORMS="cpu", DUALGUARD_CACHE=str(tmp_path / "cache"))
    job_env = dict(env, XLA_FLAGS="--xla_force_host_platform_device_count=2",
                   JAX_COORDINATOR_BIND_ADDRESS=f"127.0.0.1:{port}")
    job = ["--distributed", "--coordinator", f"127.0.0.1:{port}", "--num-processes", "2"]
    runs = {"one": (EVAL + ["--out", str(tmp_path / "one")], env),
            **{f"p{i}": (EVAL + job + ["--process-id", str(i), "--out", str(tmp_path / f"p{i}")], job_env)
               for i in (0, 1)}}
    procs = {name: subprocess.Popen([sys.executable, "-m", "tools.cli", *args], cwd=ROOT, env=run_env,
                                    stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for name, (args, run_env) in runs.items()}
    try:
        done = {name: p.communicate(timeout=900) for name, p in procs.items()}
    finally:
        for p in procs.values():
            p.kill()
    for name, p in procs.items():
        assert p.returncode == 0, (name, done[name][1][-3000:])
    assert "Shield-MPPI" in done["p0"][0] and not done["p1"][0], done["p1"][0]
    assert "[Gloo]" not in done["p0"][0], "Gloo's connection line went to stdout, with the table"
    assert "timing each planner" in done["p0"][1] and "timing each planner" not in done["p1"][1]
    assert not (tmp_path / "p1").exists()
    with np.load(tmp_path / "one" / "details.npz") as one, np.load(tmp_path / "p0" / "details.npz") as job_run:
        assert one["states"].shape[:2] == (2, 3) and one["active"].sum() > 6 * 10
        for key in set(one.files) - {"provenance"}:
            np.testing.assert_array_equal(job_run[key], one[key], err_msg=key)
    summaries = [json.loads((tmp_path / name / "summary.json").read_text()) for name in ("one", "p0")]
    assert [s["config"]["closed_loop_devices"] for s in summaries] == [1, 4]
    rows = [{name: {k: v for k, v in row.items() if not k.startswith("comp_time")}
             for name, row in s["controllers"].items()} for s in summaries]
    assert rows[0] == rows[1] and set(rows[0]) == {"obs_penalty", "shield_mppi"}


def test_a_job_nothing_describes_is_refused_with_the_options_to_pass(tmp_path):
    env = dict(os.environ, JAX_PLATFORMS="cpu", DUALGUARD_CACHE=str(tmp_path / "cache"))
    for var in ("JAX_COORDINATOR_ADDRESS", "SLURM_JOB_ID", "OMPI_MCA_orte_hnp_uri", "OMPI_MCA_ess_base_jobid"):
        env.pop(var, None)
    done = subprocess.run([sys.executable, "-m", "tools.cli", *EVAL, "--distributed", "--out", str(tmp_path / "ev")],
                          cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 2, done.stderr[-2000:]
    assert "dualguard: error: --distributed: JAX could not tell the job (" in done.stderr
    assert "Pass --coordinator HOST:PORT, --num-processes N and --process-id I" in done.stderr
    assert not (tmp_path / "ev").exists() and not done.stdout


@pytest.mark.parametrize("args, message", [
    (["--coordinator", "127.0.0.1:1234"], "eval without --distributed takes no --coordinator"),
    (["--num-processes", "2", "--process-id", "1"], "eval without --distributed takes no --num-processes or "
                                                    "--process-id (they describe a multi-process job)"),
    (["--distributed", "--coordinator", "localhost"], "--coordinator must be HOST:PORT (a port 1-65535), got 'localhost'"),
    (["--distributed", "--coordinator", "h:70000"], "--coordinator must be HOST:PORT (a port 1-65535), got 'h:70000'"),
    (["--distributed", "--num-processes", "0"], "--num-processes must be at least 1, got 0"),
    (["--distributed", "--num-processes", "2", "--process-id", "2"],
     "--process-id must be 0 or more and below --num-processes 2, got 2"),
    (["--distributed", "--process-id", "-1"], "--process-id must be 0 or more, got -1"),
    (["--distributed"], "--distributed must take effect before JAX starts; it started already"),
])
def test_eval_refuses_a_job_it_cannot_join(capsys, tmp_path, args, message):
    """In one line before any work; the job's own options first, then (this process
    having started JAX) the late join."""
    import jax

    from tools.cli import main

    jax.devices()
    assert main(["eval", *args, "--out", str(tmp_path / "ev")]) == 2
    captured = capsys.readouterr()
    assert f"dualguard: error: {message}" in captured.err and not captured.out
    assert not (tmp_path / "ev").exists()
