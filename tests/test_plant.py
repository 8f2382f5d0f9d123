"""MJX plant: agreement with C MuJoCo, kinematic tracking, batching, randomisation.

Compiled functions are module fixtures shared by all tests (one batched reset, one
batched rollout with and one without params, one partial-jitted step, one observe), so
the whole module compiles five MJX programs.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from mujoco import mjx

from sim import plant as P
from sim import randomize as R

T = 100  # control steps (2 s) in the shared scenario
DEG = math.pi / 180


def _count_traces(fn, counter):
    @functools.wraps(fn)
    def wrapped(*args):
        counter.append(1)
        return fn(*args)

    return wrapped


def _rollout(plant, states, us, params):
    """``states (B,)``, ``us (T, B, 2)``, ``params (B,)`` or None -> (final, obs (T, B, 4))."""
    def body(s, u):
        s = jax.vmap(P.step, in_axes=(None, 0, 0, None if params is None else 0))(
            plant, s, u, params)
        return s, jax.vmap(P.observe, in_axes=(None, 0))(plant, s)

    return jax.lax.scan(body, states, us)


@pytest.fixture(scope="module")
def plant():
    return P.load_plant()


@pytest.fixture(scope="module")
def traces():
    return {"reset": [], "rollout": []}


@pytest.fixture(scope="module")
def batch_reset(traces):
    return jax.jit(jax.vmap(_count_traces(P.reset, traces["reset"]), in_axes=(None, 0, 0)))


@pytest.fixture(scope="module")
def rollout(traces):
    return jax.jit(_count_traces(_rollout, traces["rollout"]))


def _scenario_controls() -> np.ndarray:
    """``(T, 3, 2)``: car 0 sweeps V and delta, car 1 holds a 15 deg turn, car 2 steps
    its speed 0.7 -> 1.4 m/s straight, then turns at -25 deg after 0.5 s."""
    t = np.arange(T) * 0.02
    us = np.zeros((T, 3, 2))
    us[:, 0] = np.c_[1.05 + 0.35 * np.sin(2 * np.pi * t / 1.3), 0.4 * np.sin(2 * np.pi * t / 0.9)]
    us[:, 1] = (1.0, 15 * DEG)
    us[:, 2] = np.c_[np.full(T, 1.4), np.where(t < 0.5, 0.0, -25 * DEG)]
    return us


SCENARIO_POSES = np.array([[0.0, 0.0, 0.3], [1.0, -2.0, 2.0], [-3.0, 1.0, -2.5]])
SCENARIO_SPEEDS = np.array([0.8, 1.0, 0.7])


@pytest.fixture(scope="module")
def scenario(plant, batch_reset, rollout):
    states = batch_reset(plant, jnp.asarray(SCENARIO_POSES), jnp.asarray(SCENARIO_SPEEDS))
    us = _scenario_controls()
    _, obs = rollout(plant, states, jnp.asarray(us), None)
    return {"states": states, "us": us, "obs": np.asarray(obs)}


def _c_observe(d: mujoco.MjData) -> np.ndarray:
    """Independent reference of ``P.observe`` from C MuJoCo data."""
    rot = np.zeros(9)
    mujoco.mju_quat2Mat(rot, d.qpos[3:7])
    rot = rot.reshape(3, 3)
    return np.array([d.qpos[0], d.qpos[1], math.atan2(rot[1, 0], rot[0, 0]), rot[:, 0] @ d.qvel[:3]])


def _c_rollout(plant, d: mujoco.MjData, us: np.ndarray) -> np.ndarray:
    """Steps C MuJoCo under ``us (T, 2)`` with the plant's actuation; returns obs (T, 4)."""
    obs = []
    ctrl_of = {}
    for u in us:
        key = tuple(u)
        if key not in ctrl_of:
            v, delta = np.asarray(P.clamp_control(plant, jnp.asarray(u, jnp.float32)))
            ctrl_of[key] = np.asarray(P.actuation(plant, v, delta))
        d.ctrl[:] = ctrl_of[key]
        for _ in range(plant.n_substeps):
            mujoco.mj_step(plant.mj_model, d)
        obs.append(_c_observe(d))
    return np.array(obs)


def _c_start(plant, pose, speed) -> mujoco.MjData:
    """C MuJoCo data at the plant's resting pose (the same construction as ``P.reset``)."""
    m = plant.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = plant.geometry.rest_qpos
    d.qpos[:2] = pose[:2]
    tilt = d.qpos[3:7].copy()
    mujoco.mju_mulQuat(d.qpos[3:7], np.array([math.cos(pose[2] / 2), 0, 0, math.sin(pose[2] / 2)]), tilt)
    d.qvel[:3] = speed * np.array([math.cos(pose[2]), math.sin(pose[2]), 0.0])
    d.qvel[list(plant.ids.wheel_dof)] = speed / plant.geometry.wheel_radius
    return d


def _fit_radius(xy: np.ndarray) -> float:
    """Radius of the least-squares (Kasa) circle through points ``(N, 2)``."""
    a = np.c_[2 * xy[:, 0], 2 * xy[:, 1], np.ones(len(xy))]
    c, *_ = np.linalg.lstsq(a, (xy**2).sum(1), rcond=None)
    return float(np.sqrt(c[2] + c[0] ** 2 + c[1] ** 2))


def _settle_time(speed: np.ndarray, target: float, dt: float) -> float:
    """Time after which ``speed`` stays within 5 % of ``target``."""
    outside = np.nonzero(np.abs(speed - target) > 0.05 * target)[0]
    return 0.0 if outside.size == 0 else (outside[-1] + 1) * dt


def test_model_has_four_tyre_ground_contacts(plant):
    m = plant.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = plant.geometry.rest_qpos
    mujoco.mj_forward(m, d)
    assert d.ncon == 4
    ground = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "ground")
    tyres = {mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, n) for n in P.TYRE_GEOMS}
    assert {frozenset((c.geom1, c.geom2)) for c in d.contact} == {frozenset((ground, t)) for t in tyres}
    assert 1.5 <= m.body_subtreemass[plant.ids.car_body] <= 2.5
    g = plant.geometry
    assert g.wheelbase == pytest.approx(0.235)
    assert 0.16 <= g.track <= 0.18
    assert g.wheel_radius == pytest.approx(0.033)
    assert (g.chassis[1] - g.chassis[0], g.chassis[3] - g.chassis[2]) == pytest.approx((0.34, 0.19))


@pytest.mark.slow
def test_mjx_matches_c_mujoco(plant, scenario):
    for i in range(3):
        d = _c_start(plant, SCENARIO_POSES[i], SCENARIO_SPEEDS[i])
        ref = _c_rollout(plant, d, scenario["us"][:, i])
        got = scenario["obs"][:, i]
        assert np.abs(got[:, :2] - ref[:, :2]).max() < 1e-3
        yaw_err = np.angle(np.exp(1j * (got[:, 2] - ref[:, 2])))
        assert np.abs(yaw_err).max() < 2e-3
        assert np.abs(got[:, 3] - ref[:, 3]).max() < 1e-2


def test_reset_matches_c_construction(plant, scenario):
    data = jax.tree.map(lambda x: x[1], scenario["states"].data)
    d = _c_start(plant, SCENARIO_POSES[1], SCENARIO_SPEEDS[1])
    np.testing.assert_allclose(np.asarray(data.qpos), d.qpos, atol=1e-6)
    np.testing.assert_allclose(np.asarray(data.qvel), d.qvel, atol=1e-5)


@pytest.mark.parametrize("speed", [0.7, 1.0, 1.4])
def test_turning_radius_matches_kinematic_c(plant, speed):
    for deg in (5, 10, 15, 20, 25):
        delta = deg * DEG
        d = _c_start(plant, np.zeros(3), speed)
        obs = _c_rollout(plant, d, np.tile([speed, delta], (200, 1)))
        radius = _fit_radius(obs[100:, :2])
        expected = plant.geometry.wheelbase / math.tan(delta)
        assert abs(radius / expected - 1) < 0.10, (speed, deg, radius, expected)


def test_turning_radius_matches_kinematic_mjx(plant, scenario):
    obs = scenario["obs"]
    L = plant.geometry.wheelbase
    assert _fit_radius(obs[50:, 1, :2]) == pytest.approx(L / math.tan(15 * DEG), rel=0.10)
    assert _fit_radius(obs[60:, 2, :2]) == pytest.approx(L / math.tan(25 * DEG), rel=0.10)
    yaw_rate = np.diff(np.unwrap(obs[60:, 2, 2])) / 0.02
    assert np.all(yaw_rate < 0)


@pytest.mark.parametrize("v0,v1,deg", [(0.7, 1.4, 0), (1.4, 0.7, 0), (0.7, 1.4, 20), (1.0, 0.7, -25)])
def test_speed_settles_within_0p3s_c(plant, v0, v1, deg):
    d = _c_start(plant, np.zeros(3), v0)
    obs = _c_rollout(plant, d, np.tile([v1, deg * DEG], (50, 1)))
    assert _settle_time(obs[:, 3], v1, 0.02) <= 0.3


def test_speed_settles_within_0p3s_mjx(scenario):
    speed = scenario["obs"][:25, 2, 3]
    assert _settle_time(speed, 1.4, 0.02) <= 0.3


def test_reset_is_at_rest_on_the_ground(plant, scenario):
    """No bounce: over the first 0.2 s the chassis height moves by well under a mm."""
    z = np.asarray(scenario["states"].data.qpos[:, 2])
    np.testing.assert_allclose(z, plant.geometry.rest_qpos[2], atol=1e-7)
    d = _c_start(plant, np.zeros(3), 1.0)
    heights = []
    for _ in range(10):
        d.ctrl[:] = np.asarray(P.actuation(plant, 1.0, 0.0))
        for _ in range(plant.n_substeps):
            mujoco.mj_step(plant.mj_model, d)
        heights.append(d.qpos[2])
    assert np.ptp(np.array(heights + [d.qpos[2]])) < 2e-4
    assert abs(_c_observe(d)[3] - 1.0) < 0.01


def test_batch_shapes_and_compile_once(plant, batch_reset, rollout, traces, scenario):
    states = batch_reset(plant, jnp.asarray(SCENARIO_POSES) + 0.5, jnp.asarray(SCENARIO_SPEEDS))
    final, obs = rollout(plant, states, jnp.asarray(scenario["us"][::-1]), None)
    assert len(traces["reset"]) == 1
    assert len(traces["rollout"]) == 1
    assert obs.shape == (T, 3, 4)
    assert final.data.qpos.shape == (3, plant.mj_model.nq)
    assert final.speed_cmd.shape == (3,)
    assert final.data._impl.contact.geom.shape == (3, 4, 2)
    assert np.isfinite(np.asarray(obs)).all()
    fp = jax.vmap(P.footprint, in_axes=(None, 0))(plant, final)
    assert fp.shape == (3, 4, 2)
    assert np.asarray(jax.vmap(P.healthy, in_axes=(None, 0))(plant, final)).all()


def test_two_loads_of_one_model_compile_once(plant):
    """Plants are keyed by their model's saved bytes, not by the ``MjModel`` object: a
    second load of the same MJCF reuses what the first compiled (a second ``eval`` in one
    process), and a different model compiles its own."""
    from models import model_path

    calls = []
    mass = jax.jit(_count_traces(lambda p: p.mjx_model.body_mass.sum(), calls))
    mass(plant)
    again = P.load_plant()
    np.testing.assert_array_equal(np.asarray(mass(again)), np.asarray(mass(plant)))
    assert len(calls) == 1
    assert again.host == plant.host and hash(again.host) == hash(plant.host) and again.mj_model is not plant.mj_model
    ballast = '<worldbody><body name="ballast" pos="5 5 1"><geom type="sphere" size="0.05" mass="1"/></body>'
    other = P.load_plant(xml=model_path("rc_car.xml").read_text().replace("<worldbody>", ballast, 1))
    assert other.host != plant.host
    assert float(mass(other)) == pytest.approx(float(mass(plant)) + 1.0)
    assert len(calls) == 2


def test_partial_jit_step_matches_pytree_plant(plant, scenario):
    """``jit(partial(step, plant))`` (model as constants) agrees with the pytree path."""
    calls = []
    step = jax.jit(jax.vmap(_count_traces(functools.partial(P.step, plant), calls)))
    states = scenario["states"]
    u = jnp.asarray(scenario["us"][0])
    first = step(states, u)
    second = step(first, u + 0.01)
    assert len(calls) == 1
    obs = jax.vmap(P.observe, in_axes=(None, 0))(plant, first)
    np.testing.assert_allclose(np.asarray(obs), scenario["obs"][0], atol=1e-5)
    assert np.isfinite(np.asarray(second.data.qpos)).all()


@pytest.fixture(scope="module")
def observe_pose(plant):
    data = mjx.make_data(plant.mj_model)

    @jax.jit
    def fn(pose):
        q = jnp.asarray(plant.geometry.rest_qpos, jnp.float32)
        quat = jnp.array([jnp.cos(pose[2] / 2), 0.0, 0.0, jnp.sin(pose[2] / 2)])
        d = data.replace(qpos=q.at[:2].set(pose[:2]).at[3:7].set(quat))
        return P.observe(plant, d), P.footprint(plant, d)

    return fn


@given(x=st.floats(-50, 50), y=st.floats(-50, 50), theta=st.floats(-math.pi, math.pi))
def test_observe_and_footprint_geometry(plant, observe_pose, x, y, theta):
    obs, fp = observe_pose(jnp.array([x, y, theta], jnp.float32))
    obs, fp = np.asarray(obs, float), np.asarray(fp, float)
    assert obs[:2] == pytest.approx([x, y], abs=1e-4)
    assert -math.pi < obs[2] <= math.pi
    assert abs(np.angle(np.exp(1j * (obs[2] - theta)))) < 1e-5
    x0, x1, y0, y1 = plant.geometry.chassis
    c, s = math.cos(theta), math.sin(theta)
    body = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])
    expected = body @ np.array([[c, s], [-s, c]]) + [x, y]
    np.testing.assert_allclose(fp, expected, atol=2e-4)


def test_observe_and_footprint_at_known_pose(plant, scenario):
    """Car 1 starts at (1, -2, 2 rad) with 1 m/s: check the reset state directly."""
    data = jax.tree.map(lambda x: x[1], scenario["states"].data)
    obs = np.asarray(P.observe(plant, data))
    np.testing.assert_allclose(obs, [1.0, -2.0, 2.0, 1.0], atol=1e-5)
    fp = np.asarray(P.footprint(plant, data))
    c, s = math.cos(2.0), math.sin(2.0)
    rear_right = np.array([1.0, -2.0]) + np.array([[c, -s], [s, c]]) @ [-0.0525, -0.095]
    np.testing.assert_allclose(fp[0], rear_right, atol=1e-4)
    np.testing.assert_allclose(np.linalg.norm(fp[1] - fp[0]), 0.34, atol=1e-4)
    np.testing.assert_allclose(np.linalg.norm(fp[2] - fp[1]), 0.19, atol=1e-4)


def test_observe_yaw_at_pi_is_pi(plant):
    data = mjx.make_data(plant.mj_model).replace(qpos=jnp.asarray(plant.geometry.rest_qpos))
    data = data.replace(qpos=data.qpos.at[3:7].set(jnp.array([0.0, 0.0, 0.0, 1.0])))
    assert float(P.observe(plant, data)[2]) == pytest.approx(math.pi)
    assert bool(P.healthy(plant, data))


def test_healthy_flags_nan_and_rollover(plant):
    data = mjx.make_data(plant.mj_model).replace(qpos=jnp.asarray(plant.geometry.rest_qpos))
    assert not bool(P.healthy(plant, data.replace(qvel=data.qvel.at[0].set(jnp.nan))))
    upside_down = data.replace(qpos=data.qpos.at[3:7].set(jnp.array([0.0, 1.0, 0.0, 0.0])))
    assert not bool(P.healthy(plant, upside_down))


@given(delta=st.floats(-25 * DEG, 25 * DEG))
def test_ackermann_shares_one_turning_centre(plant, delta):
    left, right = np.asarray(P.ackermann(plant, jnp.asarray(delta)), float)
    L, w = plant.geometry.wheelbase, plant.geometry.track
    if abs(delta) < 1e-6:
        assert abs(left) < 1e-6 and abs(right) < 1e-6
        return
    # Distance along the rear axle from the centre to the turning centre, per wheel.
    icr = L / math.tan(delta)
    assert L / math.tan(left) + w / 2 == pytest.approx(icr, rel=1e-4)
    assert L / math.tan(right) - w / 2 == pytest.approx(icr, rel=1e-4)


def test_step_clamps_controls(plant):
    u = P.clamp_control(plant, jnp.array([3.0, -1.0]))
    np.testing.assert_allclose(np.asarray(u), [1.4, -25 * DEG], rtol=1e-6)
    u = P.clamp_control(plant, jnp.array([0.0, 1.0]))
    np.testing.assert_allclose(np.asarray(u), [0.7, 25 * DEG], rtol=1e-6)


def test_step_drives_the_clamped_command(plant, rollout, scenario):
    """Commands outside the limits (car 0 three times too fast, car 1 below the minimum
    speed, every steering angle tripled) drive the car as the clamped ones do, and the
    speed command and actuator targets the step keeps are the clamped ones, not merely
    cut by the actuators' own ranges."""
    us = np.array(scenario["us"])
    wild = us.copy()
    wild[:, 0, 0] *= 3.0
    wild[:, 1, 0] = 0.1
    wild[:, :, 1] *= 3.0
    clamped = np.stack([np.clip(wild[..., 0], 0.7, 1.4), np.clip(wild[..., 1], -25 * DEG, 25 * DEG)], axis=-1)
    assert np.abs(wild - clamped).max() > 1.0
    final_wild, obs_wild = rollout(plant, scenario["states"], jnp.asarray(wild), None)
    final, obs = rollout(plant, scenario["states"], jnp.asarray(clamped, jnp.float32), None)
    np.testing.assert_allclose(np.asarray(final_wild.speed_cmd), clamped[-1, :, 0], rtol=1e-6)
    np.testing.assert_array_equal(np.asarray(final_wild.data.ctrl), np.asarray(final.data.ctrl))
    np.testing.assert_array_equal(np.asarray(obs_wild), np.asarray(obs))


def _batch(params: R.PlantParams, n: int = 3) -> R.PlantParams:
    return jax.tree.map(lambda x: jnp.broadcast_to(x, (n,)), params)


def test_nominal_params_reproduce_unrandomised_exactly(plant, rollout, scenario):
    us = jnp.asarray(scenario["us"])
    _, obs = rollout(plant, scenario["states"], us, _batch(R.nominal_params()))
    np.testing.assert_array_equal(np.asarray(obs), scenario["obs"])
    sampled = jax.vmap(R.sample_params, in_axes=(None, 0))(
        R.RandomizationConfig(), jax.random.split(jax.random.key(0), 3))
    _, obs = rollout(plant, scenario["states"], us, sampled)
    np.testing.assert_array_equal(np.asarray(obs), scenario["obs"])


def test_randomisation_changes_the_dynamics(plant, rollout, scenario):
    """Car 0: speed lag; car 1: heavier and weaker motors; car 2: slippery ground."""
    one = jnp.ones(3)
    params = R.PlantParams(
        friction_scale=jnp.array([1.0, 1.0, 0.25]),
        mass_scale=jnp.array([1.0, 1.5, 1.0]),
        gain_scale=jnp.array([1.0, 0.3, 1.0]),
        lag_tau=jnp.array([0.2, 0.0, 0.0]) * one,
    )
    _, obs = rollout(plant, scenario["states"], jnp.asarray(scenario["us"]), params)
    obs, nominal = np.asarray(obs), scenario["obs"]
    assert np.isfinite(obs).all()
    # A 0.2 s lag on car 0's speed sweep delays and damps its speed.
    assert np.abs(obs[:, 0, 3] - nominal[:, 0, 3]).max() > 0.05
    # Car 1 starts at 1.0 m/s (its command): mass and gain matter while it turns in.
    assert np.abs(obs[:, 1, :2] - nominal[:, 1, :2]).max() > 1e-3
    # Car 2 accelerates slower on the slippery ground, then slides wide in its turn.
    assert _settle_time(obs[:25, 2, 3], 1.4, 0.02) > _settle_time(nominal[:25, 2, 3], 1.4, 0.02)
    assert _fit_radius(obs[60:, 2, :2]) > 1.1 * _fit_radius(nominal[60:, 2, :2])


def test_sample_params_ranges_and_vmap():
    config = R.RandomizationConfig(friction_scale=(0.6, 1.2), mass_scale=(0.8, 1.3),
                                   gain_scale=(0.7, 1.1), lag_tau=(0.0, 0.1))
    keys = jax.random.split(jax.random.key(1), 256)
    params = jax.jit(jax.vmap(functools.partial(R.sample_params, config)))(keys)
    for name in ("friction_scale", "mass_scale", "gain_scale", "lag_tau"):
        values = np.asarray(getattr(params, name))
        lo, hi = getattr(config, name)
        assert values.shape == (256,)
        assert values.min() >= lo and values.max() <= hi
        assert values.std() > 0.2 * (hi - lo)
    again = jax.vmap(R.sample_params, in_axes=(None, 0))(config, keys)
    np.testing.assert_array_equal(np.asarray(again.mass_scale), np.asarray(params.mass_scale))


def test_a_start_state_is_the_reset_as_constants(plant, rollout, traces, scenario):
    """``P.start_state`` (where ``sim.env`` starts an episode) is ``P.reset``'s pytree,
    leaf for leaf in shape and dtype, with its coordinates; what C MuJoCo's mj_forward
    derives agrees with MJX's, and the cars then drive the 2 s scenario as from
    ``P.reset`` (the same compiled rollout). Traced with the plant itself traced, it adds
    no operation: a loop that starts from it compiles no mjx.forward."""
    starts = [P.start_state(plant, tuple(pose), speed) for pose, speed in zip(SCENARIO_POSES, SCENARIO_SPEEDS)]
    states = jax.tree.map(lambda *leaves: jnp.stack(leaves), *starts)
    ref, got = (jax.tree_util.tree_flatten_with_path(s)[0] for s in (scenario["states"], states))
    assert [path for path, _ in ref] == [path for path, _ in got]
    for (path, a), (_, b) in zip(ref, got):
        assert (np.shape(a), jnp.result_type(a)) == (np.shape(b), jnp.result_type(b)), jax.tree_util.keystr(path)
    data, ref_data = states.data, scenario["states"].data
    for name in ("qpos", "qvel", "ctrl", "xpos", "xquat", "geom_xpos"):
        np.testing.assert_allclose(np.asarray(getattr(data, name)), np.asarray(getattr(ref_data, name)),
                                   atol=1e-6, err_msg=name)
    # The first step's warm start: the two solvers' accelerations, within their tolerance
    # (0.002 apart on the CPU, 0.14 on a GPU, of up to 5.3 rad/s^2 in the wheels' spin).
    warm, ref_warm = np.asarray(data.qacc_warmstart), np.asarray(ref_data.qacc_warmstart)
    assert np.abs(warm - ref_warm).max() < 0.05 * np.abs(ref_warm).max()
    traced = len(traces["rollout"])
    _, obs = rollout(plant, states, jnp.asarray(scenario["us"]), None)
    np.testing.assert_allclose(np.asarray(obs), scenario["obs"], atol=2e-4)
    assert len(traces["rollout"]) == traced, "the constants' shapes and dtypes are the reset's: nothing retraced"
    pose, speed = tuple(SCENARIO_POSES[1]), SCENARIO_SPEEDS[1]
    assert not jax.make_jaxpr(lambda p: P.start_state(p, pose, speed))(plant).eqns
    assert len(jax.make_jaxpr(lambda p: P.reset(p, jnp.asarray(pose), speed))(plant).eqns) > 100
