"""The benchmark commands run and print one JSON object per variant with the promised
fields (tiny sizes: these check the commands, the figures come from docs/benchmarks.md)."""

import json
import os
import subprocess
import sys

import pytest

from tools.cli import main


@pytest.fixture
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("DUALGUARD_CACHE", str(tmp_path / "cache"))
    return tmp_path


def _rows(capsys):
    return [json.loads(line) for line in capsys.readouterr().out.splitlines() if line.startswith("{")]


@pytest.mark.slow
def test_bench_planner_json(cache, capsys):
    assert main(["bench", "planner", "--json", "--track", "oval", "--resolution", "0.2", "--headings", "16",
                 "--controllers", "obs_penalty,dualguard", "--samples", "8", "16", "--horizons", "4",
                 "--repeats", "3", "--inner-steps", "2", "--compare-graphs", "--waits", "outputs", "host", "pinned",
                 "controller", "controller_blocking"]) == 0
    rows = _rows(capsys)
    # A Controller's call has no CUDA-graph variant.
    waits = ("host", "outputs", "pinned", "controller", "controller_blocking")
    assert sorted((r["controller"], r["samples"], r["horizon"], r["backend"], r["cuda_graphs"], r["wait"])
                  for r in rows) == sorted(
        (c, k, 4, "scan", g, w) for c in ("obs_penalty", "dualguard") for k in (8, 16) for g in (False, True)
        for w in waits if not (g and w.startswith("controller")))
    for r in rows:
        assert r["median_ms"] > 0 and r["p90_ms"] >= r["median_ms"] and r["device_ms"] > 0
        assert r["xla_cpu_threads"] == r["cpu_cores"]
        # device_ms is the median of chain_repeats chains of inner_steps plans, per plan.
        assert r["inner_steps"] == 2 and r["chain_repeats"] == 3 and r["repeats"] == 3
        assert r["burst"] == 10


def test_bench_planner_compares_blocks_on_the_kernel(cache, capsys):
    """--blocks gives one row per samples-per-program on a Pallas backend, and the scan
    backend (which has no programs) one row, with no block."""
    assert main(["bench", "planner", "--json", "--track", "oval", "--resolution", "0.2", "--headings", "16",
                 "--controllers", "dualguard", "--samples", "16", "--horizons", "2", "--repeats", "1",
                 "--inner-steps", "0", "--backends", "scan", "pallas_interpret", "--blocks", "8", "16"]) == 0
    rows = _rows(capsys)
    assert sorted((r["backend"], r["block"] or 0) for r in rows) == [
        ("pallas_interpret", 8), ("pallas_interpret", 16), ("scan", 0)]
    assert all(r["inner_steps"] == 0 and "device_ms" not in r and "chain_repeats" not in r for r in rows)
    assert main(["bench", "planner", "--json", "--blocks", "24"]) == 2
    assert "--blocks takes powers of two, got 24" in capsys.readouterr().err



@pytest.mark.parametrize("args, message", [
    (["--repeats", "0"], "--repeats must be at least 1, got 0"),
    (["--burst", "0"], "--burst must be at least 1, got 0"),
    (["--inner-steps", "-1"], "--inner-steps must be at least 0, got -1"),
    (["--samples", "16", "0"], "--samples must be at least 1, got 0"),
    (["--horizons", "0"], "--horizons must be at least 1, got 0"),
    (["--horizons"], "--horizons needs at least one value"),
])
def test_bench_planner_refuses_bad_counts_before_any_work(capsys, args, message):
    """Each bad count is one line naming the option, before the task's value grid loads
    (the other options are small, so a missed check runs briefly and returns 0)."""
    small = ["--task", "nav", "--controllers", "obs_penalty", "--samples", "8", "--horizons", "2",
             "--repeats", "1", "--inner-steps", "1"]
    assert main(["bench", "planner", *small, *args]) == 2
    captured = capsys.readouterr()
    assert f"dualguard: error: {message}" in captured.err and not captured.out, captured.err

@pytest.mark.parametrize("args, message", [
    (["planner", "--task", "nav", "--backends", "pallas"], "--backends: backend 'pallas' needs a GPU (JAX runs on cpu)"),
    (["sim", "--planners", "dualguard", "--backend", "pallas"], "--backend: backend 'pallas' needs a GPU (JAX runs on cpu)"),
])
def test_bench_refuses_the_compiled_kernel_without_a_gpu_before_any_work(cache, capsys, args, message):
    """Triton compiles only for a GPU: the planner bench said so only after building the
    task's value grid, as 'Only interpret mode is supported on CPU backend'."""
    import jax

    if jax.default_backend() == "gpu":
        pytest.skip("the compiled kernel runs here")
    assert main(["bench", *args]) == 2
    captured = capsys.readouterr()
    assert f"dualguard: error: {message}; use auto or scan, or pallas_interpret" in captured.err, captured.err
    assert "BRT" not in captured.err and not list(cache.rglob("*.npz"))


@pytest.mark.parametrize("command", [["planner"], ["brt"],
                                     ["sim", "--planners", "none", "--cars", "2", "--steps", "1"]])
@pytest.mark.parametrize("args, message", [
    (["--resolution", "0"], "--resolution must be a positive number of metres, got 0.0"),
    (["--headings", "1"], "--headings must be an integer >= 4, got 1"),
])
def test_bench_refuses_bad_brt_grids_naming_the_option(cache, capsys, command, args, message):
    """As `eval` does, before any track or BRT work (the errors named the library's
    fields, and `bench sim` with physics alone ran on)."""
    assert main(["bench", *command, "--json", *args]) == 2
    captured = capsys.readouterr()
    assert captured.err.strip().splitlines()[-1] == f"dualguard: error: {message}" and not captured.out, captured.err


@pytest.mark.parametrize("args, given", [
    (["--track", "oval"], "--track"),
    (["--resolution", "0.1", "--headings", "32"], "--resolution or --headings"),
])
def test_bench_planner_nav_refuses_racing_options(capsys, args, given):
    """--task nav plans in the `dualguard nav` world: the racing options did nothing there."""
    assert main(["bench", "planner", "--task", "nav", "--json", *args]) == 2
    captured = capsys.readouterr()
    assert f"dualguard: error: --task nav takes no {given} (" in captured.err and not captured.out, captured.err


def test_bench_planner_nav_uses_the_auto_threshold_of_nav(cache, capsys, monkeypatch):
    """The filter threshold is the one `dualguard nav --threshold auto` picks from the
    BRT (it was a fixed 0.1). A small nav BRT stands in for the default grid."""
    from dualguard import filters, nav
    from tools.nav_tool import NavCommand

    small = NavCommand(resolution=(31, 31, 16))
    guard, info = small._guard(nav.NavWorld.random(small.seed, small.num_obstacles), nav.default_model(), print)
    monkeypatch.setattr(NavCommand, "_guard", lambda self, world, model, log: (guard, info))
    assert main(["bench", "planner", "--task", "nav", "--json", "--controllers", "dualguard", "--samples", "8",
                 "--horizons", "2", "--repeats", "1", "--inner-steps", "0"]) == 0
    (row,) = _rows(capsys)
    expected = round(filters.recommended_threshold(guard, nav.default_model(), 0.02), 4)
    assert row["task"] == "nav" and expected != 0.1 and row["filter_threshold"] == expected


_THREADS_SCRIPT = """
import json, os, pathlib, sys
from tools.devices import size_xla_cpu_pool
if int(sys.argv[1]):
    size_xla_cpu_pool(int(sys.argv[1]))
import jax.numpy as jnp
(jnp.ones((256, 256)) @ jnp.ones((256, 256))).block_until_ready()
threads = [((t / "comm").read_text().strip(), sorted(os.sched_getaffinity(int(t.name))))
           for t in pathlib.Path("/proc/self/task").iterdir()]
print(json.dumps(threads))
"""


def _fresh_python(*args: str) -> subprocess.CompletedProcess:
    """``python args`` in a new process on the CPU (JAX not started yet)."""
    return subprocess.run([sys.executable, *args], capture_output=True, text=True,
                          env=dict(os.environ, JAX_PLATFORMS="cpu"), timeout=120)


def _threads(n: int) -> list:
    run = _fresh_python("-c", _THREADS_SCRIPT, str(n))
    assert run.returncode == 0, run.stderr
    return json.loads(run.stdout.splitlines()[-1])


needs_affinity = pytest.mark.skipif(not hasattr(os, "sched_setaffinity"), reason="needs CPU affinity (Linux)")


@needs_affinity
def test_xla_cpu_threads_sizes_the_pool_and_pins_nothing(capsys):
    """`size_xla_cpu_pool(1)`: XLA's CPU pool has one worker thread, and every thread of
    the process may still run on every allowed core. Without it the pool has one thread
    per allowed core."""
    allowed = sorted(os.sched_getaffinity(0))
    default, one = _threads(0), _threads(1)
    pool = lambda threads: [name for name, _ in threads if "XLAEigen" in name]  # noqa: E731
    assert len(pool(default)) == len(allowed), default
    assert len(pool(one)) == 1, one
    assert all(cores == allowed for _, cores in one), one
    # Once JAX has started in a process, the option can no longer take effect there.
    import jax

    jax.devices()
    for command in (["bench", "planner"], ["eval"]):
        assert main(command + ["--xla-cpu-threads", "1"]) == 2
        assert "--xla-cpu-threads must take effect before JAX starts" in capsys.readouterr().err


@needs_affinity
def test_xla_cpu_threads_rejects_bad_counts(capsys):
    """More threads than allowed cores, or a negative count, is refused before JAX starts
    (in a fresh process); --cpu-cores and --xla-cpu-threads together are refused."""
    allowed = len(os.sched_getaffinity(0))
    for bad in (allowed + 1, -1):
        run = _fresh_python("-m", "tools.cli", "bench", "planner", "--xla-cpu-threads", str(bad))
        assert run.returncode == 2, run.stderr
        assert f"--xla-cpu-threads must be between 1 and {allowed}, got {bad}" in run.stderr
    assert main(["bench", "planner", "--cpu-cores", "1", "--xla-cpu-threads", "1"]) == 2
    assert "give --cpu-cores or --xla-cpu-threads, not both" in capsys.readouterr().err


def test_bench_brt_json(cache, capsys):
    assert main(["bench", "brt", "--json", "--tracks", "oval", "--resolution", "0.2", "--headings", "16"]) == 0
    (row,) = _rows(capsys)
    assert row["track"] == "oval" and row["backend"] == "cpu" and row["converged"] is True
    assert row["cells"] == row["grid_shape"][0] * row["grid_shape"][1] * 16
    assert row["seconds"] > 0 and row["cold_seconds"] > 0


@pytest.mark.slow
def test_bench_sim_json(cache, capsys):
    """Physics alone: one row, and no BRT built or read for it. The constant command
    drives both cars off the oval within about 100 of the 400 steps: the loop stops
    there, as the planner's does (it ran all 400 steps, and the row counted only 200 of them)."""
    assert main(["bench", "sim", "--json", "--track", "oval", "--resolution", "0.2", "--headings", "16",
                 "--planners", "none", "--cars", "2", "--steps", "400", "--repeats", "1"]) == 0
    captured = capsys.readouterr()
    (row,) = [json.loads(line) for line in captured.out.splitlines() if line.startswith("{")]
    assert row["cars"] == 2 and row["planner"] == "none" and row["devices"] == 1
    assert row["ended_cars"] == 2 and row["rollout"] is None and row["block"] is None
    steps_run = row["car_seconds"] / 0.02
    assert steps_run == pytest.approx(round(steps_run)) and row["loop_steps"] < 400
    assert row["loop_steps"] < steps_run <= 2 * row["loop_steps"]  # the loop ran as long as the longer car
    assert row["car_seconds_per_second"] == pytest.approx(row["car_seconds"] / row["seconds"])
    assert row["physics_steps_per_second"] == pytest.approx(steps_run * 5 / row["seconds"])
    assert 0 < row["compile_seconds"] < row["first_call_seconds"]
    assert "BRT" not in captured.err and not list(cache.rglob("brt-*.npz"))


@pytest.fixture(scope="module")
def early_end(tmp_path_factory):
    """``(row, placements)``: `bench sim` of 2 cars for 400 steps with a planner of K = 4,
    H = 2 on the oval, both off the track well before the end (the reviewer's setting),
    and how often inputs were placed on the devices. The planner runs the fused kernel
    (interpreted) at 2 samples per program, so the run checks `--backend` and `--blocks`
    too."""
    import contextlib
    import io

    from sim import closed_loop

    placements = []
    place = closed_loop.mesh_placement
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("DUALGUARD_CACHE", str(tmp_path_factory.mktemp("cache")))
        mp.setattr(closed_loop, "mesh_placement", lambda *a: placements.append(1) or place(*a))
        out = io.StringIO()
        with contextlib.redirect_stdout(out):
            assert main(["bench", "sim", "--json", "--track", "oval", "--resolution", "0.2", "--headings", "16",
                         "--planners", "obs_penalty", "--samples", "4", "--horizon", "2", "--cars", "2",
                         "--steps", "400", "--repeats", "2", "--backend", "pallas_interpret", "--blocks", "2"]) == 0
    (row,) = [json.loads(line) for line in out.getvalue().splitlines() if line.startswith("{")]
    return row, placements


def test_bench_sim_counts_only_the_car_seconds_simulated(early_end):
    """The closed loop stops once every car has ended: the row counts the steps the cars
    ran (it counted 2 x 400 x 0.02 = 16 car-seconds never simulated) and says both ended."""
    row, _ = early_end
    assert row["ended_cars"] == 2 and row["steps"] == 400
    assert row["rollout"] == "pallas_interpret" and row["block"] == 2 and row["loop_steps"] < 400
    steps_run = row["car_seconds"] / 0.02
    assert 2 <= steps_run < 2 * 400 and steps_run == pytest.approx(round(steps_run))
    assert row["car_seconds_per_second"] == pytest.approx(row["car_seconds"] / row["seconds"])
    assert row["physics_steps_per_second"] == pytest.approx(steps_run * 5 / row["seconds"])


def test_bench_sim_times_planner_runs_as_physics_runs(early_end):
    """The planner's inputs are placed once, outside the timed calls, as the physics
    loop's are (each timed call placed them again and copied every record back), and the
    first call is reported as what it is."""
    row, placements = early_end
    assert len(placements) == 1
    assert 0 < row["compile_seconds"] < row["first_call_seconds"] and row["seconds"] < row["first_call_seconds"]


@pytest.mark.slow
def test_bench_sim_prints_a_table_without_json(cache, capsys):
    assert main(["bench", "sim", "--track", "oval", "--planners", "none", "--cars", "2", "--steps", "2",
                 "--repeats", "1"]) == 0
    header, rule, row = capsys.readouterr().out.splitlines()
    assert header.split()[:6] == ["impl", "planner", "block", "cars", "devices", "car-s/s"] and set(rule) <= {"-", " "}
    assert row.split()[:5] == ["jax", "none", "-", "2", "1"]


def test_bench_brt_refuses_bad_repeats_and_no_tracks(capsys):
    """Checked before the first solve (a missed check would solve and return 0)."""
    small = ["bench", "brt", "--json", "--tracks", "oval", "--resolution", "0.2", "--headings", "16"]
    for args, message in ((["--repeats", "1"], "--repeats must be at least 2, got 1"),
                          (["--tracks"], "--tracks needs at least one value")):
        assert main(small + args) == 2
        captured = capsys.readouterr()
        assert f"dualguard: error: {message}" in captured.err and not captured.out


_SIM = ["bench", "sim", "--json", "--track", "oval", "--resolution", "0.2", "--headings", "16",
        "--planners", "none", "--cars", "2", "--steps", "2", "--repeats", "1"]


@pytest.mark.parametrize("args, message", [
    (["--devices", "0"], "--devices must be at least 1, got 0"),
    (["--cars", "0"], "--cars must be at least 1, got 0"),
    (["--steps", "0"], "--steps must be at least 1, got 0"),
    (["--repeats", "0"], "--repeats must be at least 1, got 0"),
    (["--planners", "fastest"], "--planners: unknown 'fastest'; valid: none, "),
    (["--planners", "dualguard", "--cars", "128", "--planner-cars-max", "64"],
     "nothing to run: every --cars count (128) is above the planners' limit of 64 cars (--planner-cars-max)"),
])
def test_bench_sim_refuses_bad_options_before_any_work(capsys, args, message):
    assert main(_SIM + args) == 2
    captured = capsys.readouterr()
    assert f"dualguard: error: {message}" in captured.err and not captured.out, captured.err


@pytest.mark.parametrize("args, message", [
    (["--planners", "dualguard", "--blocks", "16"],
     "--blocks needs the fused kernel (--backend pallas, or auto on a GPU); the scan backend has no programs"),
    (["--planners", "none", "--backend", "pallas_interpret", "--blocks", "16"],
     "--blocks needs a planner run (--planners has only 'none')"),
    (["--planners", "dualguard", "--backend", "pallas_interpret", "--blocks", "12"],
     "--blocks takes powers of two, got 12"),
])
def test_bench_sim_refuses_blocks_it_cannot_use(capsys, args, message):
    """On the CPU (auto: the scan), blocks would give rows that differ in nothing but their label."""
    assert main([a for a in _SIM if a not in ("--planners", "none")] + args) == 2
    captured = capsys.readouterr()
    assert f"dualguard: error: {message}" in captured.err and not captured.out, captured.err


def test_bench_sim_refuses_more_devices_than_visible(capsys):
    """The rows would say more devices than the run was spread over."""
    import jax

    n = len(jax.devices())
    assert main(_SIM + ["--devices", str(n + 1)]) == 2
    assert f"dualguard: error: --devices {n + 1} is more than the {n} visible device(s)" in capsys.readouterr().err


def test_bench_sim_refuses_when_no_device_count_divides_the_cars(capsys, monkeypatch):
    """3 cars on 2 (faked) devices: every pair is skipped, so the command says so (it
    printed nothing and returned 0)."""
    import jax

    two = jax.devices()[:1] * 2
    monkeypatch.setattr(jax, "devices", lambda *args, **kwargs: two)
    assert main(_SIM + ["--cars", "3", "--devices", "2"]) == 2
    assert ("dualguard: error: nothing to run: no --devices count (2) divides a --cars count (3)"
            in capsys.readouterr().err)


def test_variants_are_timed_in_turn():
    """Round-robin timing: every round calls each variant once, so a drift in machine speed
    reaches all of them (timing one variant after another would not)."""
    from sim.timing import time_interleaved

    calls = []
    seconds = time_interleaved({"a": lambda: calls.append("a"), "b": lambda: calls.append("b")}, repeats=3,
                               warmup=1)
    assert calls == ["a", "b"] + ["a", "b"] * 3
    assert {k: len(v) for k, v in seconds.items()} == {"a": 3, "b": 3}
    assert all(t >= 0 for v in seconds.values() for t in v)


def test_bursts_time_calls_of_one_variant_in_a_row():
    """With burst > 1 each turn makes one untimed call of a variant, then times a burst of it:
    five timed calls in bursts of two are three turns per variant, the last one shorter."""
    from sim.timing import time_interleaved

    calls = []
    seconds = time_interleaved({"a": lambda: calls.append("a"), "b": lambda: calls.append("b")}, repeats=5,
                               warmup=0, burst=2)
    assert calls == ["a"] * 3 + ["b"] * 3 + ["a"] * 3 + ["b"] * 3 + ["a"] * 2 + ["b"] * 2
    assert {k: len(v) for k, v in seconds.items()} == {"a": 5, "b": 5}
    with pytest.raises(ValueError, match="burst must be at least 1, got 0"):
        time_interleaved({"a": lambda: None}, repeats=1, burst=0)
