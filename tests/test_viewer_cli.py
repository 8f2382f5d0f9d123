"""``dualguard view --measure-seconds``: the live viewer's own measurement mode, and a
clean shutdown (no viewer thread outlives the command).

The rates themselves are benchmark figures (docs/benchmarks.md), not asserted here: a
shared CI machine's timing says nothing about the code. These tests check that the
viewer steps and redraws at all, and what it draws."""

from __future__ import annotations

import json
import threading

import pytest

from sim.viewer.server import check_port
from tools.cli import main
from tools.view_tool import ViewCommand


def _measure(capsys, **options) -> dict:
    assert ViewCommand(port=0, measure_seconds=2.0, **options).run() == 0
    return json.loads(capsys.readouterr().out.strip().splitlines()[-1])


def test_measure_mode_prints_rates_and_shuts_down(capsys):
    before = set(threading.enumerate())
    report = _measure(capsys, samples=64, horizon=20, controller="brt_penalty")
    assert (report["K"], report["H"], report["controller"]) == (64, 20, "brt_penalty")
    assert report["scene_updates_per_s"] > 0 and report["steps_per_s"] > 0 and report["planner_ms_median"] > 0
    assert report["drawn_rollouts"] == 64 and report["drawn_segments"] == 64 * 20
    left = [t.name for t in threading.enumerate() if t not in before and t.is_alive()]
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
