"""``dualguard view --measure-seconds``: the live viewer's own measurement mode, and a
clean shutdown (no viewer thread outlives the command).

The rates themselves are benchmark figures (docs/benchmarks.md), not asserted here: a
shared CI machine's timing says nothing about the code. These tests check that the
viewer steps and redraws at all, and what it draws."""

from __future__ import annotations

import json
import threading

import pytest
from tqdm import TMonitor

from sim.viewer.server import check_port, url
from tools.cli import main
from tools.view_tool import ViewCommand


def _measure(capsys, **options) -> dict:
    assert ViewCommand(port=0, measure_seconds=2.0, **options).run() == 0
    return json.loads(capsys.readouterr().out.strip().splitlines()[-1])


@pytest.mark.slow
def test_measure_mode_prints_rates_and_shuts_down(capsys):
    before = set(threading.enumerate())
    report = _measure(capsys, samples=64, horizon=20, controller="brt_penalty")
    assert (report["K"], report["H"], report["controller"]) == (64, 20, "brt_penalty")
    assert report["scene_updates_per_s"] > 0 and report["steps_per_s"] > 0 and report["planner_ms_median"] > 0
    assert report["drawn_rollouts"] == 64 and report["drawn_segments"] == 64 * 20
    assert (report["done"], report["reason"]) == (False, "running"), "says whether the episode ended meanwhile"
    # tqdm's monitor is one daemon thread per process, started by the first progress bar
    # (the BRT's build when the cache is empty) and kept until exit: not the viewer's.
    left = [t.name for t in threading.enumerate()
            if t not in before and t.is_alive() and not isinstance(t, TMonitor)]
    assert not left, f"threads left running after the command returned: {left}"


@pytest.mark.slow
def test_k1000_thins_the_drawn_rollouts(capsys):
    """K = 1000 (H = 100): 200 of the sampled rollouts are drawn, each in 50 segments of two steps."""
    report = _measure(capsys, samples=1000, horizon=100)
    assert report["K"] == 1000 and report["drawn_rollouts"] == 200
    assert report["drawn_segments"] == 200 * 50 and report["scene_updates_per_s"] > 0, report


def test_an_unknown_host_is_refused_for_every_port(capsys):
    """It hung with --port 0: viser retried port after port on a host it cannot bind."""
    for port in (0, 8085):
        with pytest.raises(ValueError, match="--host '999.1.1.1' cannot be resolved"):
            check_port("999.1.1.1", port)
    assert main(["view", "--host", "999.1.1.1", "--port", "0"]) == 2
    assert "dualguard: error: --host '999.1.1.1' cannot be resolved" in capsys.readouterr().err


def test_an_address_of_another_machine_is_refused_as_such(capsys):
    """192.0.2.1 (reserved for documentation) is no address of this machine: the error
    says so, not that the port is in use."""
    for port in (0, 8085):
        with pytest.raises(ValueError, match="--host '192.0.2.1' is not an address of this machine"):
            check_port("192.0.2.1", port)
    assert main(["view", "--host", "192.0.2.1", "--port", "8085"]) == 2
    err = capsys.readouterr().err
    assert "dualguard: error: --host '192.0.2.1' is not an address of this machine" in err and "in use" not in err


@pytest.mark.parametrize("option, value, message", [
    ("--samples", "0", "--samples must be a positive integer, got 0"),
    ("--horizon", "-3", "--horizon must be a positive integer, got -3"),
    ("--temperature", "0", "--temperature must be positive and finite, got 0.0"),
    ("--k-c", "-1", "--k-c must be >= 0, got -1.0"),
    ("--draw-rollouts", "0", "--draw-rollouts must be a positive integer, got 0"),
    ("--max-fps", "0", "--max-fps must be positive, got 0.0"),
    ("--speed", "0", "--speed must be positive, got 0.0"),
    ("--laps", "0", "--laps must be a positive integer, got 0"),
    ("--measure-seconds", "0", "--measure-seconds must be positive, got 0.0"),
])
def test_bad_options_are_refused_before_any_brt_work(monkeypatch, capsys, option, value, message):
    """`view --track oval --samples 0` built the BRT (minutes, uncached) before refusing 0."""
    from sim.viewer import app

    def no_brt(*_args, **_kw):
        raise AssertionError("the BRT was loaded before the options were checked")

    monkeypatch.setattr(app, "load_live_setup", no_brt)
    assert main(["view", "--track", "oval", "--port", "0", option, value]) == 2
    assert capsys.readouterr().err.strip() == f"dualguard: error: {message}"


def test_the_gui_shows_the_speed_and_drawn_rollouts_the_loop_uses():
    """Started with --speed 0.05 --draw-rollouts 5000, the GUI showed 0.1 and 1000."""
    from sim.viewer import app, render, steps

    setup = app.load_live_setup("rc_lab", log=lambda m: None)
    settings = steps.PlannerSettings(controller="brt_penalty", samples=64, horizon=20, v_max=setup.task.v_max,
                                     penalty=setup.base_config.penalty,
                                     shield_weight=setup.base_config.shield_weight,
                                     threshold=app.auto_threshold(setup))
    options = app.LiveOptions(settings=settings, port=0, speed=0.05, draw=render.DrawSettings(max_drawn=5000),
                              verbose=False)
    viewer = app.LiveViewer(setup, options, log=lambda m: None).start()
    try:
        assert (viewer.gui.speed.value, viewer.gui.max_drawn.value) == (0.05, 5000)
        assert (viewer.loop.speed, viewer.renderer.draw.max_drawn) == (0.05, 5000)
        assert viewer.gui.settings() == viewer.loop.settings
    finally:
        viewer.stop()


class _Served:
    """The two calls ``server.url`` makes of a viser server."""

    def __init__(self, host: str):
        self.host = host

    def get_host(self) -> str:
        return self.host

    def get_port(self) -> int:
        return 8080


@pytest.mark.parametrize("host, expected", [
    ("::1", "http://[::1]:8080"), ("::", "http://[::1]:8080"), ("fe80::1%eth0", "http://[fe80::1%25eth0]:8080"),
    ("0.0.0.0", "http://127.0.0.1:8080"), ("127.0.0.1", "http://127.0.0.1:8080"),
    ("localhost", "http://localhost:8080"),
])
def test_the_url_brackets_an_ipv6_host(host, expected):
    """`view --host ::1` printed http://::1:PORT, which no browser or curl opens."""
    assert url(_Served(host)) == expected
