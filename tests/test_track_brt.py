"""A track's failure set and BRT: inside the track, monotone, converged, sensible on a
straight; fingerprints and stale files; the racing cost. Coarse grids keep it fast."""

import dataclasses
import json
import math

import jax.numpy as jnp
import numpy as np
import pytest

from dualguard import nav, racing, reach
from dualguard.dynamics import DubinsCar, KinematicBicycle
from dualguard.reach import SolverConfig
from dualguard.track import load_track, signed_distance
from dualguard.cache import cached_path
from dualguard.value_file import StaleValueFileError, fingerprint, save_value_file
from tools.cli import main

COARSE = racing.BrtSettings(resolution=0.1, headings=32)


@pytest.fixture(scope="module")
def oval():
    track = load_track("oval")
    grid, info = racing.solve_track_brt(track, COARSE, progress=False)
    return track, grid, info


def test_safe_set_lies_inside_the_track_and_converges(oval):
    track, grid, info = oval
    assert info["converged"] and info["max_change"] < COARSE.solver.tolerance
    spec = grid.spec
    failure = racing.failure_values(track, spec, COARSE.footprint)
    values = grid.values()
    assert np.all(values <= failure + 1e-5)  # V <= l: the safe set is inside the failure complement
    safe = values > 0
    nodes = spec.nodes()[safe]
    centre = nodes[:, :2] + COARSE.footprint.offset * np.stack([np.cos(nodes[:, 2]), np.sin(nodes[:, 2])], -1)
    clearance = np.asarray(signed_distance(track.to_jax(), jnp.asarray(centre, jnp.float32)))
    assert clearance.min() > COARSE.footprint.radius - 1e-3
    assert 0.3 < info["safe_fraction"] < 1.0


def test_tube_only_grows_with_the_horizon(oval):
    track, _, _ = oval
    horizons = (0.25, 0.75, 1.5)
    grids = [racing.solve_track_brt(track, dataclasses.replace(
        COARSE, solver=SolverConfig(max_horizon=h, tolerance=1e-9)), progress=False)[0].values() for h in horizons]
    for short, longer in zip(grids, grids[1:]):
        assert np.all(longer <= short + 1e-5)
        assert np.sum(longer <= 0) >= np.sum(short <= 0)
    assert np.sum(grids[-1] <= 0) > np.sum(grids[0] <= 0)


def test_on_a_straight_centred_and_aligned_is_safe_and_heading_into_a_wall_is_not(oval):
    track, grid, _ = oval
    i = int(np.argmin(np.abs(track.curvature)))  # a straight
    p, heading, normal = track.centerline[i], track.heading[i], track.normal[i]
    aligned = jnp.asarray([p[0], p[1], heading], jnp.float32)
    w = track.width_left[i]
    near_wall = p + normal * (w - COARSE.footprint.radius - 0.08)
    into_wall = jnp.asarray([near_wall[0], near_wall[1], heading + math.radians(75)], jnp.float32)
    assert float(grid.value(aligned)) > 0.1
    assert float(grid.value(into_wall)) < 0


def test_fingerprint_tracks_every_ingredient():
    track = load_track("rc_lab")
    base = racing.BrtSettings()
    variants = [
        dataclasses.replace(base, resolution=0.1),
        dataclasses.replace(base, headings=32),
        dataclasses.replace(base, model=KinematicBicycle(speed_range=(0.7, 1.2))),
        dataclasses.replace(base, model=KinematicBicycle(disturbance_max=(0.2, 0.1))),
        dataclasses.replace(base, footprint=racing.Footprint(radius=0.25)),
        dataclasses.replace(base, model=KinematicBicycle(wheelbase=0.25)),
        dataclasses.replace(base, model=KinematicBicycle(steer_range=(-0.4, 0.4))),
        dataclasses.replace(base, footprint=racing.Footprint(offset=0.1)),
        dataclasses.replace(base, pad=0.01),
        dataclasses.replace(base, solver=SolverConfig(accuracy="high")),
        dataclasses.replace(base, solver=SolverConfig(tolerance=1e-4)),
        dataclasses.replace(base, solver=SolverConfig(band=0.2)),
        dataclasses.replace(base, solver=SolverConfig(max_horizon=10.0)),
    ]
    prints = {racing.fingerprint_of(track, s) for s in [base, *variants]}
    assert len(prints) == len(variants) + 1
    assert racing.fingerprint_of(load_track("oval"), base) != racing.fingerprint_of(track, base)


def test_a_new_brt_algorithm_is_a_new_fingerprint(monkeypatch):
    """Code that changes how a BRT is built bumps reach.BRT_ALGORITHM, so BRTs cached by the
    old code are rebuilt rather than reused (racing and nav alike)."""
    import hj_reachability

    track, world = load_track("rc_lab"), nav.NavWorld.random(0, 5)
    spec = nav.grid_spec(world, (21, 21, 16))

    def prints():
        return (racing.fingerprint_of(track, racing.BrtSettings()),
                fingerprint(nav.brt_recipe(world, DubinsCar(), spec, SolverConfig())))

    before = prints()
    monkeypatch.setattr(reach, "BRT_ALGORITHM", reach.BRT_ALGORITHM + 1)
    after = prints()
    assert before[0] != after[0] and before[1] != after[1]
    monkeypatch.undo()
    assert prints() == before
    # So does another version of the solver library (the recipe names the installed one).
    assert reach.SOLVER_LIBRARY == f"hj-reachability {hj_reachability.__version__}"
    monkeypatch.setattr(reach, "SOLVER_LIBRARY", "hj-reachability 0.8.0")
    upgraded = prints()
    assert before[0] != upgraded[0] and before[1] != upgraded[1]


def test_the_planner_integrator_is_not_part_of_the_brt():
    """The HJ solve reads f, u*_safe and the worst disturbance, never the discrete step,
    so an RK4 planner reuses the Euler planner's BRT (for racing and for nav)."""
    track = load_track("rc_lab")
    rk4 = dataclasses.replace(racing.BrtSettings(), model=KinematicBicycle(integrator="rk4"))
    assert racing.fingerprint_of(track, rk4) == racing.fingerprint_of(track, racing.BrtSettings())
    world = nav.NavWorld.random(0, 5)
    spec = nav.grid_spec(world, (21, 21, 16))
    recipes = [nav.brt_recipe(world, DubinsCar(integrator=i), spec, SolverConfig()) for i in ("euler", "rk4")]
    assert fingerprint(recipes[0]) == fingerprint(recipes[1])
    assert "integrator" not in recipes[0]["model"] and recipes[0]["model"]["model"] == "DubinsCar"


def test_stale_file_is_refused_with_both_fingerprints(tmp_path, monkeypatch):
    monkeypatch.setenv("DUALGUARD_CACHE", str(tmp_path / "cache"))
    track = load_track("oval")
    path = tmp_path / "oval.npz"
    racing.track_brt(track, COARSE, path=path, progress=False, log=lambda m: None)
    other = dataclasses.replace(COARSE, pad=0.02)
    with pytest.raises(StaleValueFileError) as err:
        racing.track_brt(track, other, path=path, build=False)
    msg = str(err.value)
    assert racing.fingerprint_of(track, COARSE) in msg and racing.fingerprint_of(track, other) in msg
    assert "dualguard brt oval" in msg and f"--out {path} --rebuild" in msg
    # a stale file the caller named is rebuilt only when asked, saying why
    with pytest.raises(StaleValueFileError, match="pass --rebuild"):
        racing.track_brt(track, other, path=path, progress=False, log=lambda m: None)
    messages = []
    racing.track_brt(track, other, path=path, rebuild=True, progress=False, log=messages.append)
    assert any("does not match" in m for m in messages)


def test_without_building_the_cached_brt_is_read_or_the_fix_named(oval, tmp_path, monkeypatch):
    monkeypatch.setenv("DUALGUARD_CACHE", str(tmp_path))
    track, grid, info = oval
    with pytest.raises(FileNotFoundError, match="dualguard brt oval"):
        racing.track_brt(track, COARSE, build=False)
    save_value_file(cached_path(f"brt-{track.name}", COARSE.recipe(track)), grid, COARSE.recipe(track), info)
    vf = racing.track_brt(track, COARSE, build=False)
    assert vf.fingerprint == racing.fingerprint_of(track, COARSE)
    np.testing.assert_array_equal(vf.grid.values(), grid.values())


def test_a_grid_too_large_to_solve_is_refused_with_its_size():
    with pytest.raises(ValueError, match=r"oval at 0.001 m and 64 headings would have .* cells, more than"):
        racing.brt_grid(load_track("oval"), resolution=0.001)


def test_brt_command_reports_and_reuses(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("DUALGUARD_CACHE", str(tmp_path / "cache"))
    args = ["brt", "oval", "--resolution", "0.1", "--headings", "32", "--json"]
    assert main(args) == 0
    first = capsys.readouterr()
    assert "building the BRT of oval" in first.err
    report = json.loads(first.out)
    for key in ("grid_shape", "cells", "horizon", "max_change", "converged", "wall_time", "safe_fraction",
                "fingerprint"):
        assert key in report
    assert main(args) == 0
    captured = capsys.readouterr()
    assert "building the BRT of oval" not in captured.err and json.loads(captured.out)["fingerprint"] == report["fingerprint"]
    assert main(args + ["--disturbance", "0.2", "0.1"]) == 0
    assert json.loads(capsys.readouterr().out)["fingerprint"] != report["fingerprint"]


def test_brt_command_refuses_a_negative_disturbance(capsys):
    assert main(["brt", "oval", "--disturbance", "-0.1", "0.1"]) == 2
    assert "--disturbance: disturbance_max[0] must be finite and >= 0" in capsys.readouterr().err


def test_racing_cost_is_the_papers_13(oval):
    track, _, _ = oval
    setup_field = racing.track_field(track, racing.field_spec(racing.brt_grid(track, 0.1, 32)))
    task = racing.RacingTask(setup_field, v_max=1.4, k_c=2.0)
    i = 10
    p, normal = track.centerline[i], track.normal[i]
    heading = track.heading[i]
    # footprint centre 0.2 m left of the centre line
    c = p + 0.2 * normal - task.footprint.offset * np.array([np.cos(heading), np.sin(heading)])
    x = tuple(jnp.float32(v) for v in (c[0], c[1], heading))
    cost = float(task.stage_cost(x, (jnp.float32(1.0), jnp.float32(0.0))))
    assert cost == pytest.approx((1.4 - 1.0) ** 2 + 2.0 * 0.2, abs=0.02)
    margin = float(task.failure_margin(x))
    assert margin == pytest.approx(track.width_left[i] - 0.2 - task.footprint.radius, abs=0.02)


def test_an_unconverged_brt_is_loaded_with_a_warning(tmp_path, monkeypatch):
    monkeypatch.setenv("DUALGUARD_CACHE", str(tmp_path / "cache"))
    short = dataclasses.replace(COARSE, solver=SolverConfig(max_horizon=0.25))
    said = []
    setup = racing.load_setup("oval", short, log=said.append)
    assert setup.brt.info["converged"] is False
    assert any(line.startswith("warning: the BRT of oval did not converge by its 0.25 s horizon") for line in said)
    said.clear()
    racing.load_setup("oval", COARSE, log=said.append)
    assert not any("warning" in line for line in said)


def test_the_setup_filters_at_the_threshold_its_brt_needs(tmp_path, monkeypatch):
    """A library user gets the threshold ``--threshold auto`` uses (the generic 0.06 of
    default_planner was half of what rc_lab's BRT needs), unless they name their own."""
    from dualguard import filters

    monkeypatch.setenv("DUALGUARD_CACHE", str(tmp_path / "cache"))
    setup = racing.load_setup("oval", COARSE, log=lambda m: None)
    needed = filters.recommended_threshold(setup.guard, setup.base_config.model, setup.base_config.dt)
    assert setup.base_config.filter_threshold == round(needed, 4) != racing.default_planner().filter_threshold
    chosen = racing.load_setup("oval", COARSE, log=lambda m: None, filter_threshold=0.3, dt=0.04)
    assert chosen.base_config.filter_threshold == 0.3 and chosen.base_config.dt == 0.04


@pytest.mark.parametrize("settings", [
    racing.BrtSettings(), COARSE, racing.BrtSettings(resolution=0.07, headings=48, pad=0.01),
    racing.BrtSettings(model=KinematicBicycle(disturbance_max=(0.15, 0.2), speed_range=(0.5, 1.2)),
                       footprint=racing.Footprint(radius=0.22), solver=SolverConfig(accuracy="high", band=0.2)),
])
def test_settings_come_back_from_the_recipe_a_brt_file_stores(settings):
    for name in ("rc_lab", "oval"):
        track = load_track(name)
        back = racing.settings_from_recipe(json.loads(json.dumps(settings.recipe(track))))
        assert racing.fingerprint_of(track, back) == racing.fingerprint_of(track, settings)
        assert back.model == settings.model and back.headings == settings.headings


def test_a_recipe_of_something_else_gives_no_settings():
    with pytest.raises(ValueError, match="not the recipe of a track BRT \\(kind 'nav_brt'\\)"):
        racing.settings_from_recipe({"kind": "nav_brt"})
    recipe = racing.BrtSettings().recipe(load_track("oval"))
    del recipe["footprint"]
    with pytest.raises(ValueError, match="incomplete track BRT recipe \\(KeyError"):
        racing.settings_from_recipe(recipe)


def test_rebuild_hint_names_a_track_file_that_loads(tmp_path):
    import shlex

    from dualguard.track import tracks_dir

    copy = tmp_path / "my track.json"
    data = json.loads((tracks_dir() / "oval.json").read_text())
    copy.write_text(json.dumps(dict(data, name="mytrack")))
    args = shlex.split(racing.rebuild_hint(load_track(copy), COARSE))
    assert args[:2] == ["dualguard", "brt"] and load_track(args[2]).name == "mytrack"
    assert shlex.split(racing.rebuild_hint(load_track("oval"), COARSE))[2] == "oval"


@pytest.mark.parametrize("settings", [
    COARSE, racing.BrtSettings(resolution=0.07, headings=48, pad=0.02, solver=SolverConfig(accuracy="high"),
                               model=KinematicBicycle(disturbance_max=(0.15, 0.05)))])
def test_the_rebuild_hint_builds_the_brt_it_names(settings):
    """The hint, parsed as `dualguard brt` parses it, gives the fingerprint that was asked for
    (it left out --accuracy and --pad)."""
    import shlex

    import tyro

    from tools.brt_tool import BrtCommand

    track = load_track("oval")
    args = shlex.split(racing.rebuild_hint(track, settings))
    command = tyro.cli(BrtCommand, args=args[2:])
    assert racing.fingerprint_of(load_track(command.name), command.settings()) == racing.fingerprint_of(track, settings)


def test_the_rebuild_hint_names_settings_the_command_cannot_give(tmp_path):
    """A wheelbase, footprint or solver horizon off the defaults: the command it printed
    built another BRT (its fingerprint was not the one asked for)."""
    settings = dataclasses.replace(COARSE, model=KinematicBicycle(wheelbase=0.3),
                                   footprint=racing.Footprint(radius=0.15),
                                   solver=dataclasses.replace(COARSE.solver, max_horizon=3.0))
    hint = racing.rebuild_hint(load_track("oval"), settings, tmp_path / "b.npz")
    assert hint.startswith(f"racing.track_brt(track, settings, path={str(tmp_path / 'b.npz')!r}, rebuild=True) "
                           "in Python")
    assert "has no option for model.wheelbase, footprint.radius, solver.max_horizon)" in hint
    assert racing.rebuild_hint(load_track("oval"), COARSE, tmp_path / "b.npz").endswith(
        f"--out {tmp_path / 'b.npz'} --rebuild")


def test_minus_zero_is_the_setting_zero():
    track = load_track("oval")
    signed = racing.BrtSettings(pad=-0.0, model=KinematicBicycle(disturbance_max=(-0.0, 0.1)))
    plain = racing.BrtSettings(pad=0.0, model=KinematicBicycle(disturbance_max=(0.0, 0.1)))
    assert signed == plain and racing.fingerprint_of(track, signed) == racing.fingerprint_of(track, plain)


def test_a_footprint_that_fits_nowhere_is_refused_before_the_solve():
    wide = dataclasses.replace(COARSE, footprint=racing.Footprint(radius=3.0))
    with pytest.raises(ValueError, match="no node of the BRT grid puts the car's footprint .*radius 3 m.* on the track"):
        racing.solve_track_brt(load_track("oval"), wide, progress=False)


def test_equal_settings_given_as_ints_share_one_fingerprint():
    track = load_track("oval")
    given = racing.BrtSettings(resolution=0.1, headings=32, pad=0,
                               solver=SolverConfig(max_horizon=15, time_chunk=0.25, band=0.1),
                               footprint=racing.Footprint(radius=0.2, offset=0.1175))
    assert racing.fingerprint_of(track, given) == racing.fingerprint_of(track, COARSE)
    with pytest.raises(ValueError, match="pad must be a number, got 'none'"):
        racing.BrtSettings(pad="none")


def test_brt_slices_are_labelled_with_the_headings_asked_for(tmp_path, monkeypatch):
    """The BRT's headings run over [-180, 180): a slice asked for at 270 deg is the grid's
    -90 deg one, and is labelled 270, as asked."""
    from tools.brt_tool import brt_slices

    monkeypatch.setenv("DUALGUARD_CACHE", str(tmp_path / "cache"))
    slices = brt_slices(load_track("oval"), (0.0, 90.0, 180.0, 270.0, -45.0), COARSE, log=lambda m: None)
    assert list(slices) == ["heading 0 deg", "heading 90 deg", "heading 180 deg", "heading 270 deg",
                            "heading -45 deg"]
    spec_theta = racing.brt_grid(load_track("oval"), COARSE.resolution, COARSE.headings).coordinates(2)
    grid = racing.track_brt(load_track("oval"), COARSE, log=lambda m: None).grid.values()
    k = int(np.argmin(np.abs(spec_theta - (-math.pi / 2))))
    np.testing.assert_array_equal(slices["heading 270 deg"][2], grid[:, :, k])
