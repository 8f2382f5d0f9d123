"""The planar-navigation demo end to end (tiny settings) and its bad-input handling."""

import hashlib
import json

import jax
import numpy as np
import pytest

from tools.cli import main

FIELDS = {"crash_rate", "goal_rate", "rel_cost", "rel_cost_se", "rel_cost_episodes", "comp_time_ms", "episodes",
          "crashes", "timeout_rate", "interventions", "min_margin"}

# Options that keep a run short, should a check be missing and the command go on.
TINY = ["nav", "--episodes", "1", "--samples", "8", "--horizon", "5", "--steps", "5", "--json",
        "--controllers", "dualguard"]


@pytest.fixture
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("DUALGUARD_CACHE", str(tmp_path / "cache"))
    return tmp_path


def _obstacles(path):
    path.write_text(json.dumps({"x": [0.0, 2.5], "y": [0.0, -2.0], "r": [1.0, 0.6]}))
    return path


def test_nav_json_with_obstacle_file(cache, capsys):
    obstacles = _obstacles(cache / "obstacles.json")
    out = cache / "nav.json"
    args = ["nav", "--episodes", "2", "--samples", "32", "--horizon", "15", "--steps", "60", "--json",
            "--controllers", "dualguard,obs_penalty", "--obstacles", str(obstacles),
            "--resolution", "41", "41", "24", "--out", str(out)]
    assert main(args) == 0
    first = capsys.readouterr()
    assert "solving the navigation BRT" in first.err
    report = json.loads(first.out.strip().splitlines()[-1])
    assert set(report["controllers"]) == {"dualguard", "obs_penalty"}
    for row in report["controllers"].values():
        assert FIELDS <= set(row) and row["episodes"] == 2
        assert 0.0 <= row["crash_rate"] <= 1.0 and row["comp_time_ms"] > 0
    assert report["config"]["brt"]["converged"] is True
    assert report["config"]["threshold_used"] > 0
    # --num-obstacles is of the random field: not recorded beside an obstacle file
    assert "num_obstacles" not in report["config"] and report["config"]["resolution"] == [41, 41, 24]
    assert json.loads(out.read_text()) == report
    # an existing --out is refused before any work, and kept
    assert main(args) == 2
    assert f"{out}: file exists; pass --force to overwrite" in capsys.readouterr().err
    assert json.loads(out.read_text()) == report
    # the BRT is cached: a second run does not solve again
    assert main([*args, "--force"]) == 0
    assert "solving the navigation BRT" not in capsys.readouterr().err
    assert json.loads(out.read_text())["controllers"].keys() == report["controllers"].keys()


def _value_file(cache, obstacles, shape=(31, 31, 16)):
    """A (crude) external value grid of ``obstacles``: l itself, on ``shape`` nodes."""
    from dualguard import nav

    world = nav.NavWorld.from_file(obstacles)
    spec = nav.grid_spec(world, shape)
    values = nav.failure_values(world, spec)
    xs, ys, ts = (spec.coordinates(a) for a in range(3))
    np.savez(cache / "grid.npz", values=values, x=xs, y=ys, theta=ts)
    return cache / "grid.npz"


def test_nav_with_external_value_grid(cache, capsys):
    obstacles = _obstacles(cache / "obstacles.json")
    grid = _value_file(cache, obstacles)
    assert main(["nav", "--episodes", "1", "--samples", "16", "--horizon", "10", "--steps", "20", "--json",
                 "--controllers", "dualguard", "--obstacles", str(obstacles), "--value-file",
                 str(grid), "--threshold", "0.1"]) == 0
    report = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert report["config"]["brt"]["source"].endswith("grid.npz")
    assert report["config"]["brt"]["sha256"] == hashlib.sha256(grid.read_bytes()).hexdigest()
    # the config records what was used: no BRT resolution or pad, no random field's size
    assert not {"resolution", "pad", "num_obstacles"} & set(report["config"])
    assert report["config"]["value_file"] == str(grid) and report["config"]["obstacles"] == str(obstacles)


def test_nav_missing_value_file_is_one_clear_line(cache, capsys):
    obstacles = _obstacles(cache / "obstacles.json")
    assert main([*TINY, "--obstacles", str(obstacles), "--value-file", "/nonexistent/v.npz"]) == 2
    err = capsys.readouterr().err
    assert "no such value grid file" in err and "Traceback" not in err


@pytest.mark.parametrize(
    "extra, message",
    [
        ([], "--value-file needs the --obstacles it was computed for"),
        (["--obstacles", "OBS", "--resolution", "41", "41", "16"], "--resolution is not used with --value-file"),
        (["--obstacles", "OBS", "--pad", "0.1"], "--pad is not used with --value-file"),
        (["--obstacles", "OBS", "--num-obstacles", "3"], "--num-obstacles is not used with --obstacles"),
    ],
)
def test_nav_refuses_options_a_value_file_or_obstacle_file_leaves_unused(cache, capsys, extra, message):
    """A value file was used against the random field of --seed when --obstacles was left
    out, and --resolution, --pad and --num-obstacles were ignored and recorded as if used."""
    obstacles = _obstacles(cache / "obstacles.json")
    grid = _value_file(cache, obstacles, (11, 11, 8))
    extra = [str(obstacles) if a == "OBS" else a for a in extra]
    assert main([*TINY, "--threshold", "0.1", "--value-file", str(grid), *extra]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1 and "Traceback" not in err


def test_nav_refuses_num_obstacles_with_an_obstacle_file_before_the_solve(cache, capsys):
    obstacles = _obstacles(cache / "obstacles.json")
    assert main([*TINY, "--obstacles", str(obstacles), "--num-obstacles", "3", "--resolution", "21", "21", "8"]) == 2
    err = capsys.readouterr().err
    assert "--num-obstacles is not used with --obstacles; leave it out" in err and err.count("\n") == 1
    assert not (cache / "cache").exists()
    # the default value, given or not, is no conflict
    assert main([*TINY, "--obstacles", str(obstacles), "--num-obstacles", "25", "--resolution", "21", "21", "8"]) == 0


def test_nav_rel_cost_pairs_each_controller_with_the_reference_alone():
    """One controller's crash used to make every rel. cost n/a (it was over the episodes
    every controller finished): each is now compared with the reference over the episodes
    both finished, and the row says over how many."""
    from dualguard import nav
    from tools.nav_tool import _report

    def result(crashed, reached, cost):
        n = len(cost)
        return nav.EpisodeResult(np.asarray(crashed), np.asarray(reached), np.full(n, 10), np.asarray(cost, float),
                                 np.ones(n), np.zeros(n, int), np.zeros((n, 2, 3)))

    results = {"obs_penalty": result([True, False, False], [False, True, True], [9.0, 3.0, 9.0]),
               "brt_penalty": result([False] * 3, [True] * 3, [2.0, 6.0, 5.0]),
               "dualguard": result([False] * 3, [True, True, False], [1.0, 2.0, 4.0])}  # a timeout in episode 2
    timing = {n: {"median_ms": 1.0, "p90_ms": 1.0} for n in results}
    report = _report(list(results), results, timing, {})
    rows = report["controllers"]
    assert report["config"]["rel_cost_reference"] == "dualguard"
    assert rows["brt_penalty"]["rel_cost"] == pytest.approx(2.5)
    assert rows["brt_penalty"]["rel_cost_se"] == pytest.approx(np.std([2.0, 3.0], ddof=1) / np.sqrt(2))
    assert rows["obs_penalty"]["rel_cost"] == pytest.approx(1.5) and np.isnan(rows["obs_penalty"]["rel_cost_se"])
    assert (rows["dualguard"]["rel_cost"], rows["dualguard"]["rel_cost_se"]) == (1.0, 0.0)
    assert [rows[n]["rel_cost_episodes"] for n in results] == [1, 2, 2]


def test_episodes_draw_apart_from_a_random_world_of_the_same_seed():
    """`dualguard nav --seed S` builds the random world and the episodes from S: drawn from
    one stream, every start and goal coordinate was an obstacle coordinate again (both
    draw uniformly over the same square)."""
    from dualguard import nav
    from dualguard.grid import ValueGrid

    world = nav.NavWorld.random(5, 6)
    spec = nav.grid_spec(world, (11, 11, 8))
    everywhere = ValueGrid.from_values(spec, np.ones(spec.shape))
    starts, goals = nav.sample_episodes(world, everywhere, 20, 5)
    obstacle_coords = set(world.obstacles[:, :2].astype(np.float32).ravel().tolist())
    drawn = set(starts[:, :2].ravel().tolist()) | set(goals.ravel().tolist())
    assert not drawn & obstacle_coords
    again = nav.sample_episodes(world, everywhere, 20, 5)
    np.testing.assert_array_equal(again[0], starts)
    assert not np.array_equal(nav.sample_episodes(world, everywhere, 20, 6)[0], starts)


def test_episodes_end_on_a_crash_or_at_the_goal():
    """`run_episodes` itself (the command tests only bound its rates to [0, 1]): a car
    0.2 m from a disc and facing it cannot turn away (2 m/s, turning radius 0.67 m) and
    crashes; one with the goal 0.5 m ahead reaches it; one in open space does neither.
    The planner has no safety term, so only the episode logic decides."""

    from dualguard import mppi, nav
    from dualguard.dynamics import DubinsCar
    from dualguard.grid import ValueGrid

    world = nav.NavWorld(np.array([[0.0, 0.0, 0.5]]), 5.0, "one disc")
    spec = nav.grid_spec(world, (11, 11, 8))
    unused = ValueGrid.from_values(spec, np.ones(spec.shape))
    cfg = mppi.MPPIConfig(model=DubinsCar(), samples=16, horizon=5, dt=0.05, noise_std=(1.0,), backend="scan")
    starts = np.array([[-0.7, 0.0, 0.0], [-3.0, 3.0, 0.0], [-3.0, -3.0, 0.0]], np.float32)
    goals = np.array([[4.0, 4.0], [-2.5, 3.0], [4.0, -4.0]], np.float32)
    out = nav.run_episodes(cfg, unused, world, starts, goals, num_steps=20)
    crashed, reached, steps = (np.asarray(a) for a in (out.crashed, out.reached, out.steps))
    np.testing.assert_array_equal(crashed, [True, False, False])
    np.testing.assert_array_equal(reached, [False, True, False])
    assert steps[0] <= 3 and steps[1] <= 6 and steps[2] == 20
    margins = np.asarray(out.min_margin)
    assert margins[0] <= 0 < margins[2]
    # Frozen where it ended: the crashed car stays at its first state inside the disc.
    trajectory = np.asarray(out.trajectory[0])
    inside = np.hypot(trajectory[1:, 0], trajectory[1:, 1]) <= 0.5
    assert inside[steps[0] - 1] and np.all(trajectory[steps[0]:] == trajectory[steps[0]])
    np.testing.assert_array_equal(np.asarray(out.interventions), 0)


def test_a_large_batch_of_episodes_runs_the_planner_for_its_size():
    """``run_episodes`` gives its planner ``MPPIConfig.for_batch`` of the episodes, as the
    racing closed loop does: BATCH_CARS_FOR_WARPS DualGuard episodes trace the rollout
    kernel at 32 samples per program (two programs for 64 samples), one episode at 16."""
    from dualguard import controllers, mppi, nav
    from dualguard.grid import ValueGrid
    from tests.jaxprs import pallas_grids

    world = nav.NavWorld(np.array([[0.0, 0.0, 0.5]]), 5.0, "one disc")
    spec = nav.grid_spec(world, (11, 11, 8))
    guard = ValueGrid.from_values(spec, np.ones(spec.shape))
    base = mppi.MPPIConfig(model=nav.default_model(), samples=64, horizon=4, noise_std=(1.0,),
                           backend="pallas_interpret", filter_threshold=0.1)
    cfg = controllers.controller_config("dualguard", base)
    for episodes, grid in ((mppi.BATCH_CARS_FOR_WARPS, (mppi.BATCH_CARS_FOR_WARPS, 2)), (1, (4,))):
        starts, goals = np.zeros((episodes, 3), np.float32), np.ones((episodes, 2), np.float32)
        keys = jax.random.split(jax.random.PRNGKey(0), episodes)
        traced = nav.run_batch.trace(cfg, 3, 0.1, False, starts, goals, keys, guard, world.task((0.0, 0.0)))
        assert pallas_grids(traced.jaxpr.jaxpr) == [grid], episodes


def test_too_cluttered_an_arena_names_what_it_was_built_from(cache):
    from dualguard import nav
    from dualguard.grid import ValueGrid

    obstacles = _obstacles(cache / "obstacles.json")
    for world in (nav.NavWorld.from_file(obstacles), nav.NavWorld.random(3, 4)):
        spec = nav.grid_spec(world, (11, 11, 8))
        nowhere = ValueGrid.from_values(spec, np.full(spec.shape, -1.0))  # no start has V > 0.3
        with pytest.raises(RuntimeError) as err:
            nav.sample_episodes(world, nowhere, 1, 7)
        assert str(err.value).startswith(f"{world.source}: could not place 1 start/goal pairs with episode seed 7")
        assert "the arena is too cluttered" in str(err.value)
    assert str(obstacles) in nav.NavWorld.from_file(obstacles).source
    assert nav.NavWorld.random(3, 4).source == "random(seed=3, num_obstacles=4)"


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--controllers", "dualguard,fast"], "unknown controller 'fast'"),
        (["--threshold", "high"], "--threshold must be 'auto' or a number"),
        (["--obstacles", "/nonexistent/obs.json"], "cannot read obstacle file"),
        (["--episodes", "0"], "must be positive"),
    ],
)
def test_nav_bad_input_is_one_clear_line(cache, capsys, extra, message):
    assert main(["nav", "--steps", "5", *extra]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err


@pytest.mark.parametrize(
    "content, message",
    [
        ("5", "the top level must be a JSON object, got 5"),
        ("[[1, 2, 0.5]]", "the top level must be a JSON object, got [[1"),
        ('{"x": 1, "y": 2, "r": 3}', "'x', 'y' and 'r' must be lists of numbers"),
        ('{"x": [1, 2], "y": [2], "r": [3]}', "the x, y and r lists differ in length"),
        ('{"obstacles": [[1, 2, 0.5]], "half_size": "big"}', "'half_size' must be a number, got 'big'"),
        ('{"obstacles": "abc"}', "'obstacles' must be a list of [x, y, r] number triples"),
        ('{"obstacles": [[1, 2], [3, 4, 5]]}', "'obstacles' must be a list of [x, y, r] number triples"),
        ('{"obstacles": [["1", 2, 0.5]]}', "'obstacles' must be a list of [x, y, r] number triples"),
        ('{"obstacles": [[1, 2, 0.5]], "half_size": 1' + "0" * 400 + "}", "half_size must be finite"),
        ('{"radius": 1}', "no key 'obstacles' nor keys 'x', 'y', 'r'"),
    ],
)
def test_nav_badly_shaped_obstacle_file_names_the_file(cache, capsys, content, message):
    path = cache / "obstacles.json"
    path.write_text(content)
    assert main(["nav", "--steps", "5", "--obstacles", str(path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"{path}: " in err and message in err and "Traceback" not in err
    if "half_size must be finite" not in message:
        assert '{"obstacles": [[x, y, r], ...]}' in err  # says what is expected


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--resolution", "0", "0", "0"], "--resolution must be three node counts (x, y, theta), each >= 2"),
        (["--resolution", "1", "1", "1"], "each >= 2, got (1, 1, 1)"),
        (["--pad", "-1"], "--pad must be a finite number >= 0, got -1.0"),
        (["--pad", "nan"], "--pad must be a finite number >= 0, got nan"),
        (["--num-obstacles", "-1"], "--num-obstacles must be >= 1, got -1"),
        (["--num-obstacles", "0"], "--num-obstacles must be >= 1, got 0"),
        (["--temperature", "0"], "temperature must be positive and finite, got 0.0"),
        (["--noise-std", "nan"], "noise_std needs 1 finite values >= 0"),
        (["--seed", "-1"], "--seed must be an integer in [0, 2**32), got -1"),
    ],
)
def test_nav_bad_numeric_options_fail_before_the_solve(cache, capsys, extra, message):
    assert main([*TINY, "--resolution", "21", "21", "8", *extra]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err
    assert not (cache / "cache").exists()  # nothing was solved or cached


def test_nav_resolution_has_an_upper_bound(cache, capsys, monkeypatch):
    from dualguard import nav, reach

    assert nav.check_resolution((101, 101, 64)) == (101, 101, 64)  # the default fits the real bound
    monkeypatch.setattr(reach, "MAX_GRID_NODES", 3000)  # so that a missing check still runs only a tiny solve
    assert main([*TINY, "--resolution", "21", "21", "8"]) == 2
    err = capsys.readouterr().err
    assert "--resolution 21 x 21 x 8 is 3,528 grid nodes, more than the limit of 3,000" in err
    assert not (cache / "cache").exists()


def test_nav_library_refuses_bad_resolution_and_obstacle_count():
    from dualguard import nav

    world = nav.NavWorld.random(0, 3)
    for bad in [(0, 0, 0), (1, 41, 16), (41, 41)]:
        with pytest.raises(ValueError, match="resolution must be three node counts"):
            nav.grid_spec(world, bad)
    with pytest.raises(ValueError, match=r"resolution 1000 x 1000 x 100 is 100,000,000 grid nodes, more than"):
        nav.grid_spec(world, (1000, 1000, 100))
    with pytest.raises(ValueError, match="num_obstacles must be an integer >= 1, got -1"):
        nav.NavWorld.random(0, -1)


@pytest.mark.parametrize("where", ["file_as_folder", "folder"])
def test_nav_unwritable_out_fails_before_the_run(cache, capsys, where):
    blocker = cache / "blocker"
    blocker.write_text("")
    out = blocker / "nav.json" if where == "file_as_folder" else cache
    assert main([*TINY, "--resolution", "21", "21", "8", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert f"{out}: " in err and "Traceback" not in err
    assert not (cache / "cache").exists()  # it failed before the BRT solve


def test_out_check_leaves_nothing_behind(tmp_path):
    from tools.common import check_writable

    out = tmp_path / "new" / "deeper" / "nav.json"
    assert check_writable(out) == out
    assert list(tmp_path.iterdir()) == []  # neither a probe file nor the missing folders


def test_nav_value_file_must_cover_the_arena(cache, capsys):
    from dualguard import nav

    xs = ys = np.linspace(0.0, 1.0, 11)
    ts = np.linspace(-np.pi, np.pi, 8, endpoint=False)
    path = cache / "small.npz"
    np.savez(path, values=np.ones((11, 11, 8)), x=xs, y=ys, theta=ts)
    obstacles = _obstacles(cache / "obstacles.json")
    assert main([*TINY, "--threshold", "0.1", "--obstacles", str(obstacles), "--value-file", str(path)]) == 2
    err = capsys.readouterr().err
    assert f"{path}: value grid covers x [0, 1], y [0, 1], but the arena is x, y in [-5, 5]" in err
    world = nav.NavWorld.random(0, 3)
    nav.check_grid_covers(world, nav.grid_spec(world, (11, 11, 8)), path)  # the BRT grid itself covers it


def test_an_arena_size_given_as_an_int_is_the_same_arena():
    from dualguard import nav
    from dualguard.reach import SolverConfig
    from dualguard.value_file import fingerprint

    obstacles = np.array([[1.0, 0.0, 0.5]])
    prints = {fingerprint(nav.brt_recipe(w, nav.default_model(), nav.grid_spec(w, (11, 11, 8)), SolverConfig()))
              for w in (nav.NavWorld(obstacles, 5), nav.NavWorld(obstacles, 5.0))}
    assert len(prints) == 1
    with pytest.raises(ValueError, match="half_size must be a number, got True"):
        nav.NavWorld(obstacles, True)


def test_an_unconverged_nav_brt_is_used_with_a_warning(cache, capsys):
    """As eval warns for a track's BRT: 16 headings of the default arena stop changing
    sign too slowly for the solver's horizon, and the run says so on stderr."""
    args = ["nav", "--episodes", "1", "--samples", "16", "--horizon", "5", "--steps", "5", "--json",
            "--controllers", "dualguard", "--resolution", "41", "41", "16"]
    assert main(args) == 0
    captured = capsys.readouterr()
    report = json.loads(captured.out.strip().splitlines()[-1])
    assert report["config"]["brt"]["converged"] is False
    assert "warning: the navigation BRT did not converge by its" in captured.err
