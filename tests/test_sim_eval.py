"""The MJX racing environment and the evaluation: laps and lap times from a scripted drive,
a failure at the right place, the closed loop compiles once, and `eval` writes its files."""

import csv
import json
import logging
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dualguard.track import load_track, project, signed_distance
from sim import closed_loop, env as env_lib, events, plant as plant_lib
from tests.jaxprs import pallas_grids

LOOKAHEAD = 0.5


@pytest.fixture(scope="module")
def oval_env():
    track = load_track("oval")
    return track, env_lib.make_env(track, env_lib.EnvConfig(laps=2, time_limit=45.0))


def _pure_pursuit(env, track_xy, track_s, state, straight):
    """Steer at the centre-line point LOOKAHEAD ahead; with ``straight = 1`` do not steer."""
    x, y, theta, _ = env_lib.true_state(env, state)
    s, _ = project(env.geom, jnp.stack([x, y]))
    target_s = jnp.mod(s + LOOKAHEAD, env.track_length)
    seg = jnp.searchsorted(track_s, target_s) - 1
    target = track_xy[jnp.clip(seg, 0, track_xy.shape[0] - 1)]
    alpha = jnp.arctan2(target[1] - y, target[0] - x) - theta
    delta = jnp.arctan2(2 * env.plant.geometry.wheelbase * jnp.sin(alpha), LOOKAHEAD) * (1.0 - straight)
    return jnp.stack([jnp.float32(1.2), delta.astype(jnp.float32)])


@pytest.fixture(scope="module")
def scripted(oval_env):
    """Two scripted drives in one compiled loop: on the line, and straight on into the first corner."""
    track, env = oval_env
    xy = jnp.asarray(track.centerline, jnp.float32)
    s_nodes = jnp.asarray(track.s[:-1], jnp.float32)

    def step(state, straight):
        nxt = env_lib.step(env, state, _pure_pursuit(env, xy, s_nodes, state, straight))
        return nxt, (env_lib.true_state(env, nxt), plant_lib.footprint(env.plant, nxt.plant), ~state.done)

    def drives(straight):
        # The scan outside the vmapped step, as the closed loop has it: a vmapped scan
        # traces its MJX body again until its carry's batching settles.
        state = jax.vmap(lambda _: env_lib.reset(env, jax.random.PRNGKey(0)))(straight)
        final, records = jax.lax.scan(lambda s, _: jax.vmap(step)(s, straight), state, None, length=env.max_steps)
        return final, jax.tree_util.tree_map(lambda r: jnp.swapaxes(r, 0, 1), records)

    final, (states, corners, active) = jax.jit(drives)(jnp.array([0.0, 1.0], jnp.float32))
    return track, env, jax.tree_util.tree_map(np.asarray, (final, states, corners, active))


def test_scripted_drive_counts_laps_and_lap_times(scripted):
    track, env, (final, states, _, active) = scripted
    assert env_lib.reason_names(final.reason)[0] == "laps_completed"
    assert int(final.laps.laps[0]) == 2
    # Independent lap timing: unwrap the nearest centre-line vertex index of the trajectory.
    xy = states[0][active[0], :2]
    nearest = np.argmin(np.linalg.norm(xy[:, None, :] - track.centerline[None], axis=-1), axis=1)
    progress = np.unwrap(nearest / track.num_points * 2 * np.pi) / (2 * np.pi)
    crossings = np.nonzero(np.diff(np.floor(progress)) > 0)[0] + 1
    times = (crossings + 1) * env.control_dt
    expected = np.diff(np.concatenate([[0.0], times]))[:2]
    np.testing.assert_allclose(final.laps.lap_times[0], expected, atol=2 * env.control_dt)
    assert 10.0 < expected[0] < 25.0  # 20 m at about 1.2 m/s


def test_drive_off_the_track_fails_where_the_footprint_left(scripted):
    track, env, (final, _, corners, active) = scripted
    assert env_lib.reason_names(final.reason)[1] == "off_track"
    steps = int(active[1].sum())
    geom = track.to_jax()
    clear = np.asarray(signed_distance(geom, jnp.asarray(corners[1].reshape(-1, 2)))).reshape(-1, 4)
    first_out = int(np.argmax(clear.min(axis=1) < 0))
    assert first_out == steps - 1  # the episode ends on the first step the footprint is out
    assert float(final.event_time[1]) == pytest.approx((first_out + 1) * env.control_dt, abs=1e-5)
    worst = corners[1][first_out][np.argmin(clear[first_out])]
    np.testing.assert_allclose(final.event_xy[1], worst, atol=1e-5)
    assert abs(float(signed_distance(geom, jnp.asarray(final.event_xy[1])))) < 0.05  # on the boundary


def test_wrong_way_is_detected(oval_env):
    """The car started the other way round drives straight back along the track: the
    episode ends wrong way once it is wrong_way_distance (1 m) behind its best progress,
    there and then."""
    import dataclasses

    track, env = oval_env
    laps = events.lap_init(env.geom, jnp.asarray(env.start_pose[:2]), env.config.laps)
    back = jnp.asarray(track.centerline[-40], jnp.float32)  # 2 m behind the start
    laps = events.lap_update(env.geom, env.track_length, laps, back, 1.0)
    assert float(laps.distance) < -1.5

    def drive(env):
        state = env_lib.reset(env, jax.random.PRNGKey(0))
        return jax.lax.scan(lambda s, _: (env_lib.step(env, s, jnp.array([1.0, 0.0])), None), state, None,
                            length=150)[0]

    x, y, heading = env.start_pose
    final = jax.jit(drive)(dataclasses.replace(env, start_pose=(x, y, heading + np.pi)))
    assert env_lib.reason_names(final.reason) == ["wrong_way"] and int(final.laps.laps) == 0
    assert -1.1 < float(final.laps.distance) < -1.0 and 0.5 < float(final.event_time) < 2.0
    behind = np.asarray(final.event_xy) - np.asarray(env.start_pose[:2])
    assert 1.0 < np.linalg.norm(behind) < 1.2 and float(np.dot(behind, [np.cos(heading), np.sin(heading)])) < -1.0


@pytest.fixture(scope="module")
def oval_setup():
    """``oval``'s racing set-up with a coarse BRT (10 cm, 32 headings), built once."""
    from dualguard import racing

    return racing.load_setup("oval", racing.BrtSettings(resolution=0.1, headings=32), log=lambda m: None)


def test_a_large_closed_loop_batch_runs_the_planner_for_its_size(oval_env, oval_setup):
    """The closed loop of BATCH_CARS_FOR_WARPS DualGuard cars on one device traces its
    rollout kernel at 32 samples per program (``MPPIConfig.for_batch``), not a single
    car's 16: 64 samples make two programs a car, not four."""
    from dualguard import controllers, mppi

    _, env = oval_env
    setup = oval_setup
    cfg = controllers.controller_config("dualguard", setup.base_config.with_(
        samples=64, horizon=4, record=False, backend="pallas_interpret"))
    cars = mppi.BATCH_CARS_FOR_WARPS
    batch, keys, (env, guard, task) = closed_loop.mesh_placement(
        jax.devices()[:1], jax.random.split(jax.random.PRNGKey(0), cars), (env, setup.guard, setup.task))
    traced = closed_loop.run_placed.trace(cfg, 3, batch, env, guard, task, keys, None)
    assert cfg.program_samples == 16 and pallas_grids(traced.jaxpr.jaxpr) == [(cars, 2)]


def test_a_closed_loop_traces_its_control_step_once(oval_env, oval_setup, monkeypatch):
    """The loop sizes its record buffers from the step's shapes and then runs it: one
    trace of the step serves both (two traces cost about 2 s of tracing a loop), and the
    step is inlined where the loop is lowered."""
    from dualguard import controllers

    _, env = oval_env
    control_step, traced_steps = closed_loop.control_step, []

    def counted(*args):
        traced_steps.append(1)
        return control_step(*args)

    monkeypatch.setattr(closed_loop, "control_step", counted)
    cfg = controllers.controller_config("dualguard", oval_setup.base_config.with_(samples=8, horizon=3, record=False))
    batch, keys, (env, guard, task) = closed_loop.mesh_placement(
        jax.devices()[:1], jax.random.split(jax.random.PRNGKey(1), 2), (env, oval_setup.guard, oval_setup.task))
    traced = closed_loop.run_placed.trace(cfg, 2, batch, env, guard, task, keys, None)
    assert len(traced_steps) == 1
    # Inlined: a nested call of the step compiled to 41 more kernels a step on a GPU.
    assert "@control_steps" not in traced.lower().as_text()


@pytest.fixture(scope="module")
def towards_wall(oval_setup):
    """``(config, env, task, switches)`` of the headline's closed loop: the car starts
    turned 0.6 rad towards the wall and the task rewards speed alone (no centre-line
    term); one compiled loop runs MPPI without a safety term and DualGuard (traced
    switches)."""
    import dataclasses

    from dualguard import controllers, mppi

    setup = oval_setup
    env = env_lib.make_env(setup.track, env_lib.EnvConfig(laps=1, time_limit=4.0))
    x, y, heading = env.start_pose
    env = dataclasses.replace(env, start_pose=(x, y, heading + 0.6))
    speed_only = dataclasses.replace(setup.task, k_c=0.0)
    base = setup.base_config.with_(samples=32, horizon=20, record=False)
    switches = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), mppi.Switches.of(base.with_(name="plain")),
                                      mppi.Switches.of(controllers.controller_config("dualguard", base)))
    return base.with_(filter_samples=True), env, speed_only, switches


@pytest.mark.slow
def test_dualguard_keeps_the_mjx_car_on_the_track_where_the_plain_planner_leaves_it(oval_setup, towards_wall):
    """The headline, on the real plant (``towards_wall``): MPPI without a safety term
    drives straight off the oval; DualGuard, the same planner with both filters, stays
    on it for the whole 4 s, with the BRT's V above 0 at every step. Both run from the
    same key."""
    cfg, env, task, switches = towards_wall
    keys = jnp.tile(jax.random.split(jax.random.PRNGKey(0), 1), (2, 1))
    final, records = closed_loop.run(cfg, env, oval_setup.guard, task, keys, None, switches)
    assert env_lib.reason_names(final.reason) == ["off_track", "time_limit"]
    assert float(final.event_time[0]) < 2.0 and float(final.clearance[0]) < 0 < float(final.clearance[1])
    values = np.where(records.active, records.value, np.inf)
    assert values[1].min() > 0 and values[0].min() < 0
    assert float(final.laps.distance[1]) > 3.0  # it drove on (at 0.7 m/s at least), not merely slowly


def test_closed_loop_compiles_once_per_config(oval_setup, towards_wall, caplog):
    """Two runs of one config from other keys compile the loop once: the headline's loop
    (above in this file, so in one process the first run reuses it too)."""
    cfg, env, task, switches = towards_wall
    sizes = [closed_loop.run_placed._cache_size()]
    for seed in (0, 1):
        with jax.log_compiles(seed > 0), caplog.at_level(logging.WARNING):
            final, records = closed_loop.run(cfg, env, oval_setup.guard, task,
                                             jax.random.split(jax.random.PRNGKey(seed), 2), None, switches)
        sizes.append(closed_loop.run_placed._cache_size())
    # the first run compiles the loop (unless a test before it in this process did), the second reuses it
    assert sizes[1] >= 1 and sizes[1] - sizes[0] <= 1 and sizes[2] == sizes[1]
    assert not [r for r in caplog.records if "Compiling" in r.getMessage() and "run_placed" in r.getMessage()]
    assert records.state.shape == (2, env.max_steps, 4) and records.mismatch.shape == (2, env.max_steps, 3)
    assert np.all(np.isfinite(np.asarray(records.state)))


@pytest.mark.slow
def test_eval_writes_every_file_with_the_right_columns(tmp_path, monkeypatch, capsys):
    from tools.cli import main

    monkeypatch.setenv("DUALGUARD_CACHE", str(tmp_path / "cache"))
    out = tmp_path / "ev"
    args = ["eval", "--track", "oval", "--controllers", "dualguard,obs_penalty", "--episodes", "2", "--laps", "1",
            "--samples", "16", "--horizon", "8", "--time-limit", "1.0", "--resolution", "0.1", "--headings", "32",
            "--disturbance", "0.12", "0.08", "--out", str(out)]
    assert main(args) == 0
    text = capsys.readouterr().out
    assert "DualGuard MPPI" in text and "0.12/0.08 m/s disturbance bound" in text
    # the paper's timings are of K = 1000, H = 100: not beside this run's K = 16, H = 8
    assert "paper: CompTime" not in text and "(paper: 1.39x)" not in text
    assert "its timings are for K=1000, H=100, not shown beside this run's K=16, H=8" in text
    summary = json.loads((out / "summary.json").read_text())
    fields = {"episodes", "failures", "failure_rate", "rel_cost", "rel_cost_se", "rel_cost_episodes", "comp_time_ms",
              "speed_mps", "lap_time_s", "laps", "interventions", "min_value", "max_mismatch_mps"}
    assert set(summary["controllers"]) == {"dualguard", "obs_penalty"}
    for row in summary["controllers"].values():
        assert fields <= set(row) and row["episodes"] == 2
    config = summary["config"]
    assert config["seed"] == 0 and config["brt"]["fingerprint"] and config["versions"]["jax"]
    assert summary["disturbance_bound_mps"] == [0.12, 0.08] and config["model"]["disturbance_max"] == [0.12, 0.08]
    planner = config["planner"]
    assert (planner["samples"], planner["horizon"], planner["record"]) == (16, 8, False)
    assert planner["filter_threshold"] == config["threshold_used"] > 0
    with open(out / "summary.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert [r["controller"] for r in rows] == ["dualguard", "obs_penalty"] and fields <= set(rows[0])
    with np.load(out / "details.npz") as d:
        assert d["states"].shape[:2] == (2, 2) and d["states"].shape[-1] == 4
        assert d["controls"].shape[-1] == 2 and d["mismatch"].shape[-1] == 3
        assert json.loads(str(d["provenance"]))["options"]["track"] == "oval"
    for name in ("trajectories.png", "table.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # a folder holding a run is refused before any work, and so is a file
    before = (out / "summary.json").read_bytes()
    assert main(args) == 2 and "not empty; pass --force" in capsys.readouterr().err
    assert (out / "summary.json").read_bytes() == before
    assert main(args[:-1] + [str(out / "summary.csv")]) == 2 and "is a file" in capsys.readouterr().err
    # --force replaces the run's results and keeps the user's other files
    (out / "notes.txt").write_text("mine")
    assert main(args + ["--force", "--seed", "1"]) == 0
    assert json.loads((out / "summary.json").read_text())["config"]["seed"] == 1
    assert (out / "notes.txt").read_text() == "mine" and not list(out.glob(".*.tmp"))


def test_eval_config_refuses_bad_settings():
    from sim.evaluate import EvalConfig

    for bad, message in ((dict(controllers=("dual_guard",)), "unknown controller 'dual_guard'"),
                         (dict(episodes=0), "episodes must be a positive integer"),
                         (dict(backend="triton"), "unknown backend 'triton'; valid: auto, scan"),
                         (dict(controllers=("dualguard", "dualguard")), "controller named twice: dualguard"),
                         (dict(seed=2 ** 32), r"seed must be an integer in \[0, 2\*\*32\), got 4294967296"),
                         (dict(seed=-1), "seed must be an integer"),
                         (dict(seed=np.bool_(True)), "seed must be an integer"),
                         (dict(time_limit=-1.0), "time_limit must be positive"),
                         (dict(obs_noise=(float("nan"), 0.0, 0.0, 0.0)), "obs_noise needs 4 finite values")):
        with pytest.raises(ValueError, match=message):
            EvalConfig(**bad)
    assert type(EvalConfig(seed=np.int64(7)).seed) is int and EvalConfig(seed=np.uint32(7)).seed == 7
    if jax.default_backend() != "gpu":
        with pytest.raises(ValueError, match="backend 'pallas' needs a GPU"):
            EvalConfig(backend="pallas")


def _chassis(center, heading, length=0.34, width=0.19):
    """Corners ``(4, 2)`` counter-clockwise of a rectangle centred at ``center``."""
    t = np.array([np.cos(heading), np.sin(heading)])
    n = np.array([-t[1], t[0]])
    half = [(-1, -1), (1, -1), (1, 1), (-1, 1)]
    return np.array([center + a * 0.5 * length * t + b * 0.5 * width * n for a, b in half], np.float32)


def test_footprint_clearance_sees_a_wall_between_two_corners():
    """Chassis poses astride rc_lab's boundary: the clearance is below zero exactly where
    some point of the chassis is off the track (checked on a dense grid over the chassis),
    also where the inner wall of a bend cuts into a side with all four corners on track."""
    track = load_track("rc_lab")
    geom = track.to_jax()
    rng = np.random.default_rng(0)
    centers, headings = [], []
    for loop in (np.asarray(track.left_boundary), np.asarray(track.right_boundary)):
        i = rng.integers(0, len(loop), 200)
        tangent = np.roll(loop, -1, 0)[i] - np.roll(loop, 1, 0)[i]
        heading = np.arctan2(tangent[:, 1], tangent[:, 0])
        normal = np.stack([-np.sin(heading), np.cos(heading)], -1)  # either side of the wall
        side = rng.choice([-1.0, 1.0], 200)[:, None]
        # half of them along the wall with one side just across it, half anyhow near it
        along = np.arange(200) < 100
        offset = np.where(along[:, None], side * (0.095 - rng.uniform(-0.01, 0.02, (200, 1))),
                          rng.normal(0, 0.12, (200, 1)))
        centers.append(loop[i] + offset * normal)
        headings.append(np.where(along, heading, rng.uniform(-np.pi, np.pi, 200)))
    centers, headings = np.concatenate(centers), np.concatenate(headings)
    corners = np.stack([_chassis(c, h) for c, h in zip(centers, headings)])
    clearance, _ = jax.vmap(lambda c: events.footprint_clearance(geom, c))(jnp.asarray(corners))
    a, b = np.meshgrid(np.linspace(0, 1, 41), np.linspace(0, 1, 41))
    grid = (corners[:, None, 0] + a.reshape(-1, 1)[None] * (corners[:, None, 1] - corners[:, None, 0])
            + b.reshape(-1, 1)[None] * (corners[:, None, 3] - corners[:, None, 0]))
    dense = np.asarray(signed_distance(geom, jnp.asarray(grid, jnp.float32))).min(-1)
    corner_only = np.asarray(signed_distance(geom, jnp.asarray(corners))).min(-1)
    clearance = np.asarray(clearance)
    sure = np.abs(dense) > 2e-3  # a grid of 41 x 41 points resolves the chassis to about 1 mm
    np.testing.assert_array_equal(clearance[sure] < 0, dense[sure] < 0)
    cut_sides = sure & (dense < 0) & (corner_only > 0)
    assert cut_sides.sum() >= 3  # poses the corners alone would have let through
    np.testing.assert_allclose(clearance[cut_sides], dense[cut_sides], atol=3e-3)


def test_eval_refuses_a_bad_setting_before_the_brt_and_leaves_no_folder(tmp_path, monkeypatch, capsys):
    from tools.cli import main

    monkeypatch.setenv("DUALGUARD_CACHE", str(tmp_path / "cache"))
    out = tmp_path / "new" / "ev"
    assert main(["eval", "--track", "oval", "--time-limit", "-1", "--out", str(out)]) == 2
    assert "--time-limit must be positive" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []  # no BRT solved, no output folder made


def test_a_time_limit_under_one_control_period_is_refused_before_the_brt(tmp_path, monkeypatch, capsys):
    """1e-11 s is 0 control steps: it passed, loaded the BRT, compiled, and failed with an
    IndexError from zero-length record buffers."""
    from tools.cli import main

    monkeypatch.setenv("DUALGUARD_CACHE", str(tmp_path / "cache"))
    out = tmp_path / "ev"
    assert main(["eval", "--track", "oval", "--time-limit", "1e-11", "--out", str(out)]) == 2
    assert ("--time-limit must give at least one control step (0.02 s each; a part of one counts as one), "
            "got 1e-11") in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(ValueError, match="time_limit must give at least one control step"):
        env_lib.make_env(load_track("oval"), env_lib.EnvConfig(time_limit=1e-12))
    assert env_lib.episode_steps(env_lib.EnvConfig(time_limit=0.005), 0.02) == 1
    # The closed loop's own step count: 0 ran the whole episode instead.
    from dualguard import mppi
    from dualguard.dynamics import KinematicBicycle

    env = env_lib.make_env(load_track("oval"), env_lib.EnvConfig(time_limit=1.0))
    with pytest.raises(ValueError, match="num_steps must be a positive integer .* got 0"):
        closed_loop.run(mppi.MPPIConfig(model=KinematicBicycle()), env, None, None, jax.random.split(
            jax.random.PRNGKey(0), 1), 0)


def test_summary_leaves_out_the_step_on_which_an_episode_diverged():
    from sim.evaluate import summarize

    steps = 6
    active = np.array([[[True] * 4 + [False] * 2, [True] * steps]])  # (1 controller, 2 episodes, T)
    states = np.ones((1, 2, steps, 4))
    states[0, 0, 3] = np.nan  # episode 0 diverged on its last active step
    mismatch = np.full((1, 2, steps, 3), 0.05)
    mismatch[0, 0, 3] = np.inf
    details = {"reason": np.array([[events.UNSTABLE, events.TIME_LIMIT]]), "active": active,
               "costs": np.ones((1, 2, steps)), "states": states, "mismatch": mismatch,
               "values": np.where((np.arange(2)[:, None] == 0) & (np.arange(steps) == 3), 0.2, 0.5)[None],
               "filtered": np.zeros((1, 2, steps)),
               "sample_filtered": np.zeros((1, 2, steps)), "lap_times": np.full((1, 2, 1), np.nan),
               "laps": np.zeros((1, 2)), "clearance": np.ones((1, 2)), "event_time": np.array([[0.1, 0.2]]),
               "event_xy": np.array([[[1.0, 2.0], [np.nan, np.nan]]])}
    row = summarize(["dualguard"], details, {"dualguard": {"median_ms": 1.0, "p90_ms": 1.0}}, (0.1, 0.1),
                    0.02)["controllers"]["dualguard"]
    # V, cost and filter flags of that step are of the state it left: its V still counts
    assert row["speed_mps"] == 1.0 and row["min_value"] == 0.2
    assert row["max_mismatch_mps"] == row["p95_mismatch_mps"] == 0.05
    assert row["failures"] == 1 and row["failure_events"][0]["x"] == 1.0


def test_summary_columns_by_value():
    """Each column of the table from hand-made records, worked out here: two controllers,
    episode 0 completes 2 laps in 4 steps, episode 1 leaves the track after 2 (what the
    records hold after an episode ended must not count)."""
    from sim.evaluate import summarize

    dt, after = 0.02, 99.0  # `after`: a value recorded after the episode ended
    active = np.array([[True] * 4, [True, True, False, False]])[None].repeat(2, 0)
    states = np.zeros((2, 2, 4, 4))
    states[..., 3] = [[1.0, 1.0, 1.0, 1.0], [2.0, 2.0, after, after]]
    mismatch = np.full((2, 2, 4, 3), 0.05)
    mismatch[0, 0, 2] = (0.15, 0.0, 0.3)  # dualguard: one step past the 0.1 m/s bound
    mismatch[:, 1, 2:] = after
    details = {"reason": np.array([[events.LAPS_COMPLETED, events.OFF_TRACK]] * 2), "active": active,
               "costs": np.stack([np.ones((2, 4)), 2 * np.ones((2, 4))]), "states": states, "mismatch": mismatch,
               "values": np.array([[0.5, 0.4, 0.3, 0.6], [0.2, 0.7, -after, -after]])[None].repeat(2, 0),
               "filtered": np.array([[1, 0, 0, 1], [1, 1, 1, 1]], float)[None].repeat(2, 0),
               "sample_filtered": np.array([[0.1, 0.2, 0.3, 0.4], [0.5, 0.6, after, after]])[None].repeat(2, 0),
               "lap_times": np.array([[10.0, 12.0], [np.nan, np.nan]])[None].repeat(2, 0),
               "laps": np.array([[2.0, 0.0]] * 2), "clearance": np.array([[0.3, -0.1], [0.2, -0.2]]),
               "event_time": np.array([[0.08, 0.04]] * 2), "event_xy": np.array([[[0.0, 0.0], [1.0, 2.0]]] * 2)}
    timing = {n: {"median_ms": m, "p90_ms": 2 * m} for n, m in (("dualguard", 3.0), ("obs_penalty", 1.5))}
    rows = summarize(["dualguard", "obs_penalty"], details, timing, (0.1, 0.1), dt)["controllers"]
    dg, obs = rows["dualguard"], rows["obs_penalty"]
    for row in (dg, obs):
        assert (row["episodes"], row["failures"], row["failure_rate"]) == (2, 1, 0.5)
        assert row["lap_time_s"] == pytest.approx(11.0) and row["laps"] == pytest.approx(1.0)
        assert row["interventions"] == pytest.approx(4 / 6)  # 1 0 0 1 and 1 1 over the 6 running steps
        assert row["sample_interventions"] == pytest.approx(2.1 / 6)
        assert row["speed_mps"] == pytest.approx(8 / 6) and row["min_value"] == pytest.approx(0.2)
        assert row["outcomes"] == {"laps_completed": 1, "off_track": 1} and row["rel_cost_episodes"] == 1
        assert [(e["episode"], e["reason"], e["x"]) for e in row["failure_events"]] == [(1, "off_track", 1.0)]
    assert dg["comp_time_ms"] == 3.0 and obs["comp_time_p90_ms"] == 3.0
    assert dg["cost"] == pytest.approx(3 * dt) and obs["cost"] == pytest.approx(6 * dt)
    assert dg["rel_cost"] == 1.0 and obs["rel_cost"] == pytest.approx(2.0)  # episode 0 only
    assert dg["min_clearance_m"] == pytest.approx(-0.1) and obs["min_clearance_m"] == pytest.approx(-0.2)
    assert dg["max_mismatch_mps"] == pytest.approx(0.15) and dg["max_yaw_rate_mismatch"] == pytest.approx(0.3)
    # per-step worst of x and y over the 6 steps: five of 0.05, one of 0.15; its 95th percentile
    assert dg["p95_mismatch_mps"] == pytest.approx(0.05 + 0.75 * 0.10)
    assert dg["mismatch_exceeds_bound"] is True and obs["mismatch_exceeds_bound"] is False
    assert obs["max_mismatch_mps"] == pytest.approx(0.05)


def test_with_no_settled_step_the_mismatch_is_unmeasured_not_zero():
    """Every episode diverged on its first step: nothing was measured, so the mismatch is
    NaN and not within the bound (it read 0.000 and `mismatch_exceeds_bound` false, a
    perfect model beside a speed of nan), and the table says n/a for both."""
    from sim import report
    from sim.evaluate import summarize

    steps = 3
    active = np.zeros((1, 2, steps), bool)
    active[..., 0] = True
    details = {"reason": np.full((1, 2), events.UNSTABLE), "active": active, "costs": np.ones((1, 2, steps)),
               "states": np.full((1, 2, steps, 4), np.nan), "mismatch": np.full((1, 2, steps, 3), np.inf),
               "values": np.full((1, 2, steps), 0.5), "filtered": np.zeros((1, 2, steps)),
               "sample_filtered": np.zeros((1, 2, steps)), "lap_times": np.full((1, 2, 1), np.nan),
               "laps": np.zeros((1, 2)), "clearance": np.ones((1, 2)), "event_time": np.full((1, 2), 0.02),
               "event_xy": np.zeros((1, 2, 2))}
    summary = summarize(["obs_penalty"], details, {"obs_penalty": {"median_ms": 1.0, "p90_ms": 1.0}}, (0.1, 0.1),
                        0.02)
    row = summary["controllers"]["obs_penalty"]
    for field in ("speed_mps", "max_mismatch_mps", "p95_mismatch_mps", "max_yaw_rate_mismatch"):
        assert np.isnan(row[field]), field
    assert row["mismatch_exceeds_bound"] is None and row["failures"] == 2
    line = report.table_text(summary, 8, 5).splitlines()[2]
    assert "nan" not in line and line.split()[-1] == "n/a" and line.count("n/a") >= 4


def test_the_first_lap_drawn_ends_with_the_record_that_completed_it():
    """Record r is the state at (r + 1) dt: a 0.1 s lap at dt = 0.02 is records 0-4 (the
    trajectory plot drew record 5 of the next lap too)."""
    from sim import report

    d = {"lap_times": np.array([[[0.1, np.nan]]]), "dt": np.float32(0.02), "states": np.zeros((1, 1, 20, 4))}
    assert report._first_lap_end(d, 0, 1.0) == 5
    d["lap_times"][:] = np.nan
    assert report._first_lap_end(d, 0, 1.0) == 20


def test_a_diverged_episode_ends_unstable_where_the_car_last_was():
    from sim import randomize

    track = load_track("oval")
    fragile = randomize.RandomizationConfig(mass_scale=(1e-3, 1e-3), gain_scale=(50.0, 50.0))
    env = env_lib.make_env(track, env_lib.EnvConfig(laps=1, randomization=fragile))

    def run(key):
        state = env_lib.reset(env, key)
        return jax.lax.scan(lambda s, _: (env_lib.step(env, s, jnp.array([1.4, 0.4])), None), state, None,
                            length=20)[0]

    final = jax.jit(run)(jax.random.PRNGKey(0))
    assert int(final.reason) == events.UNSTABLE
    xy = np.asarray(final.event_xy)
    assert np.all(np.isfinite(xy)) and np.linalg.norm(xy - np.asarray(track.start_pose[:2])) < 1.0
    # The diverged position counts for no lap and no distance (it projects anywhere).
    assert int(final.laps.laps) == 0 and 0.0 <= float(final.laps.distance) < 1.0


def test_the_table_chart_marks_missing_values_not_zero_bars():
    """A controller that completed no lap has no lap time: n/a on the chart, no bar of 0 s."""
    import matplotlib.pyplot as plt

    from dualguard.controllers import CONTROLLER_NAMES
    from sim import report

    row = dict(failure_rate=0.0, rel_cost=1.0, comp_time_ms=5.0, speed_mps=1.2, lap_time_s=17.0, interventions=0.1)
    rows = {n: dict(row) for n in CONTROLLER_NAMES}
    rows["dualguard"].update(lap_time_s=None)
    rows["shield_mppi"].update(rel_cost=float("nan"))
    fig = report.table_figure({"controllers": rows})
    axes = {ax.get_title(): ax for ax in fig.axes}
    for title, missing in (("lap time (s)", "dualguard"), ("relative cost", "shield_mppi")):
        ax = axes[title]
        bars = [p for p in ax.patches if p.get_height() > 0]
        assert len(bars) == len(CONTROLLER_NAMES) - 1
        assert not any(abs(p.get_x() + p.get_width() / 2 - CONTROLLER_NAMES.index(missing)) < 0.1 for p in bars)
        assert [t.get_text() for t in ax.texts] == ["n/a"]
    assert len(axes["failure rate"].patches) == len(CONTROLLER_NAMES) and not axes["failure rate"].texts
    plt.close(fig)
    assert report.table_png({"controllers": rows}).startswith(b"\x89PNG")


@pytest.fixture(scope="module")
def edge_clearances():
    """``(track, clearances)``: ``clearances(pose (3,), steer)`` jitted (eager MJX took
    minutes) gives the chassis's and the whole outline's clearance and the outline's
    worst point for the car at rest at ``pose`` with its front wheels steered."""
    from mujoco import mjx

    track = load_track("oval")
    env = env_lib.make_env(track)
    plant = env.plant

    @jax.jit
    def clearances(pose, steer):
        state = plant_lib.reset(plant, pose, 0.0)
        qpos = state.data.qpos.at[jnp.array(plant.ids.steer_qpos)].set(plant_lib.ackermann(plant, steer))
        state = plant_lib.PlantState(data=mjx.forward(plant.mjx_model, state.data.replace(qpos=qpos)),
                                     speed_cmd=state.speed_cmd)
        chassis, _ = events.footprint_clearance(env.geom, plant_lib.footprint(plant, state))
        whole, xy = events.outline_clearance(env.geom, plant_lib.outline(plant, state))
        return chassis, whole, xy

    return track, clearances


@pytest.mark.parametrize("steer_deg, below_mm", [(0.0, 0.3), (-25.0, 10.0)])
def test_a_wheel_over_the_edge_is_off_track_though_the_chassis_is_not(edge_clearances, steer_deg, below_mm):
    """The car 2 mm inside the right edge of oval's straight by its chassis: its right
    wheels stick out past the chassis (0.5 mm going straight, 15 mm steered to full lock),
    and the failure check goes by the whole outline."""
    import math

    track, clearances = edge_clearances
    x0, y0, _ = track.start_pose
    pose = jnp.array([x0 + 1.0, y0 - float(track.width_right[0]) + 0.095 + 0.002, 0.0])
    chassis, whole, xy = clearances(pose, jnp.float32(math.radians(steer_deg)))
    assert float(chassis) == pytest.approx(0.002, abs=5e-4)
    assert float(whole) < -below_mm * 1e-3 and float(xy[1]) < float(pose[1])


def _summary_details(reasons, costs):
    """``summarize``'s details for ``reasons (C, N)`` and per-step ``costs (C, N)`` over 4 steps."""
    c, n, steps = *np.shape(reasons), 4
    return {"reason": np.asarray(reasons), "active": np.ones((c, n, steps), bool),
            "costs": np.repeat(np.asarray(costs, np.float64)[..., None], steps, -1),
            "states": np.ones((c, n, steps, 4)),
            "mismatch": np.zeros((c, n, steps, 3)), "values": np.ones((c, n, steps)),
            "filtered": np.zeros((c, n, steps), bool), "sample_filtered": np.zeros((c, n, steps)),
            "lap_times": np.full((c, n, 1), 3.0), "laps": np.ones((c, n)), "clearance": np.ones((c, n)),
            "event_time": np.zeros((c, n)), "event_xy": np.zeros((c, n, 2))}


def test_rel_cost_pairs_each_controller_with_the_reference_alone():
    """One controller's failure used to make RelCost n/a for all of them (the comparison
    was over the episodes every controller completed): each is now compared with the
    reference over the episodes both of them completed, and says over how many."""
    from sim import report
    from sim.evaluate import summarize

    names = ["obs_penalty", "brt_penalty", "dualguard"]
    done, off = events.LAPS_COMPLETED, events.OFF_TRACK
    reasons = [[off, done, done], [done, done, done], [done, done, off]]
    costs = [[9.0, 3.0, 9.0], [2.0, 6.0, 5.0], [1.0, 2.0, 4.0]]
    timing = {n: {"median_ms": 1.0, "p90_ms": 1.0} for n in names}
    summary = summarize(names, _summary_details(reasons, costs), timing, (0.1, 0.1), 0.02)
    rows = summary["controllers"]
    assert summary["rel_cost_reference"] == "dualguard"
    ratios = np.array([2.0, 3.0])  # brt_penalty over dualguard in episodes 0 and 1
    assert rows["brt_penalty"]["rel_cost"] == pytest.approx(ratios.mean())
    assert rows["brt_penalty"]["rel_cost_se"] == pytest.approx(ratios.std(ddof=1) / math.sqrt(2))
    assert rows["obs_penalty"]["rel_cost"] == pytest.approx(1.5) and math.isnan(rows["obs_penalty"]["rel_cost_se"])
    assert (rows["dualguard"]["rel_cost"], rows["dualguard"]["rel_cost_se"]) == (1.0, 0.0)
    assert [rows[n]["rel_cost_episodes"] for n in names] == [1, 2, 2]
    # the default single episode: one crash by obs_penalty leaves the others' RelCost
    single = summarize(names, _summary_details([[off], [done], [done]], [[1.0], [3.0], [2.0]]), timing, (0.1, 0.1),
                       0.02)["controllers"]
    assert single["brt_penalty"]["rel_cost"] == pytest.approx(1.5) and single["dualguard"]["rel_cost"] == 1.0
    assert math.isnan(single["obs_penalty"]["rel_cost"]) and single["obs_penalty"]["rel_cost_episodes"] == 0
    with_csv = list(csv.DictReader(report.summary_csv(summary).splitlines()))
    assert [r["rel_cost_episodes"] for r in with_csv] == ["1", "2", "2"]
    assert "both it and dualguard completed (obs_penalty 1, brt_penalty 2, dualguard 2)" in report.table_text(
        summary, 16, 8)


def test_the_papers_timings_are_shown_only_at_its_k_and_h():
    from sim import report
    from sim.evaluate import summarize

    names = ["obs_penalty", "dualguard"]
    timing = {"obs_penalty": {"median_ms": 2.0, "p90_ms": 2.0}, "dualguard": {"median_ms": 3.0, "p90_ms": 3.0}}
    summary = summarize(names, _summary_details([[events.LAPS_COMPLETED]] * 2, [[1.0], [1.0]]), timing, (0.1, 0.1),
                        0.02)
    paper = report.table_text(summary, 1000, 100)
    assert "paper: CompTime" in paper and "| 2.5" in paper and "1.50x (paper: 1.39x)" in paper
    assert "1000 samples x 100 steps" in paper
    for k, h in ((32, 20), (1000, 20), (32, 100)):
        text = report.table_text(summary, k, h)
        assert "paper: CompTime" not in text and "2.5" not in text and "1.39" not in text
        assert "CompTime DualGuard / obstacle penalty: 1.50x\n" in text
        assert f"its timings are for K=1000, H=100, not shown beside this run's K={k}, H={h}" in text
