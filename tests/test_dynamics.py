"""The models' closed forms against brute force, and their validation."""

import itertools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dualguard.dynamics import TAN_SERIES_MAX, DubinsCar, KinematicBicycle, model_from_params, tan_series, wrap_angle


def _brute_force_safe(model, x, grad, n=61):
    """max over a control grid of min over the disturbance box corners of grad . f."""
    lo, hi = model.control_bounds()
    controls = np.stack(np.meshgrid(*[np.linspace(l, h, n) for l, h in zip(lo, hi)], indexing="ij"), -1)
    controls = controls.reshape(-1, model.nu)
    dmax = np.asarray(model.disturbance_max)
    corners = np.asarray([np.asarray(c) * dmax for c in itertools.product((-1.0, 1.0), repeat=model.nd)])
    f = jax.vmap(jax.vmap(lambda u, d: model.f(jnp.asarray(x), u, d), (None, 0)), (0, None))
    values = np.asarray(f(jnp.asarray(controls, jnp.float32), jnp.asarray(corners, jnp.float32))) @ grad
    return float(values.min(axis=1).max())


@pytest.mark.parametrize("model", [KinematicBicycle(), DubinsCar(disturbance_max=(0.1, 0.05))])
def test_safe_control_and_worst_disturbance_match_brute_force(model):
    rng = np.random.default_rng(0)
    for _ in range(12):
        x = np.array([*rng.normal(size=2), rng.uniform(-np.pi, np.pi)], np.float32)
        grad = rng.normal(size=3).astype(np.float32)
        u = model.optimal_safe_control(jnp.asarray(x), jnp.asarray(grad))
        d = model.worst_disturbance(jnp.asarray(x), jnp.asarray(grad))
        closed = float(np.dot(grad, model.f(jnp.asarray(x), u, d)))
        assert closed == pytest.approx(float(model.hamiltonian(jnp.asarray(x), jnp.asarray(grad))), abs=1e-5)
        assert closed == pytest.approx(_brute_force_safe(model, x, grad), abs=1e-4)  # the optimum is a corner
        lo, hi = model.control_bounds()
        assert np.all(np.asarray(u) >= lo - 1e-6) and np.all(np.asarray(u) <= hi + 1e-6)


def test_tan_series_is_within_an_ulp_of_tan_up_to_45_degrees():
    x = np.linspace(-TAN_SERIES_MAX, TAN_SERIES_MAX, 400001).astype(np.float32)
    x = x[x != 0]
    exact = np.tan(x.astype(np.float64))
    ulps = np.abs(np.asarray(jax.jit(tan_series)(jnp.asarray(x)), np.float64) - exact) / np.spacing(
        np.abs(exact).astype(np.float32))
    assert ulps.max() <= 1.5, f"{ulps.max():.2f} ulp at x = {x[ulps.argmax()]}"
    assert float(tan_series(jnp.float32(0.0))) == 0.0


@pytest.mark.parametrize("steer_deg", [25.0, 60.0])
def test_the_filtered_drive_is_the_drive_of_the_filtered_control(steer_deg):
    """What the planner's step reads of a sampled control, filtered where the sample is:
    the speed and tan(steering) of ``where(filtered, u*_safe, u)``, its tangent taken
    before the filter (a series within +-45 degrees, sin / cos beyond)."""
    model = KinematicBicycle(steer_range=(-math.radians(steer_deg), math.radians(steer_deg)))
    rng = np.random.default_rng(3)
    n = 4096
    (v_lo, delta_lo), (v_hi, delta_hi) = model.control_bounds()
    u = tuple(jnp.asarray(rng.uniform(lo, hi, n), jnp.float32) for lo, hi in ((v_lo, v_hi), (delta_lo, delta_hi)))
    x = tuple(jnp.asarray(rng.normal(size=n), jnp.float32) for _ in range(3))
    grad = tuple(jnp.asarray(rng.normal(size=n), jnp.float32) for _ in range(3))
    filtered = jnp.asarray(rng.uniform(size=n) < 0.5)
    u_safe = model.safe_control_parts(x, grad)
    v, tan_delta = model.filtered_drive_parts(filtered, u_safe, u)
    chosen = tuple(np.where(filtered, a, b) for a, b in zip(u_safe, u))
    np.testing.assert_array_equal(v, chosen[0])
    np.testing.assert_allclose(tan_delta, np.tan(chosen[1].astype(np.float64)), rtol=3e-7, atol=0)
    ends = {np.float32(math.tan(d)) for d in model.steer_range}
    assert set(np.unique(np.asarray(tan_delta)[np.asarray(filtered)])) <= ends
    if steer_deg > 45:
        np.testing.assert_array_equal(model.boxed_drive_parts(u)[1], model.drive_parts(u)[1])


def test_rk4_is_more_accurate_than_euler():
    exact_model = KinematicBicycle(integrator="rk4")
    x0, u = jnp.array([0.0, 0.0, 0.3]), jnp.array([1.4, math.radians(25)])
    fine = x0
    for _ in range(1000):
        fine = exact_model.step(fine, u, None, 0.1 / 1000)
    euler = KinematicBicycle().step(x0, u, None, 0.1)
    rk4 = exact_model.step(x0, u, None, 0.1)
    assert float(jnp.linalg.norm(rk4 - fine)) < 1e-3 * float(jnp.linalg.norm(euler - fine))


def test_step_wraps_heading():
    x = KinematicBicycle().step(jnp.array([0.0, 0.0, math.pi - 0.01]), jnp.array([1.4, 0.4]), None, 0.1)
    assert -math.pi <= float(x[2]) < math.pi
    assert float(wrap_angle(jnp.float32(3 * math.pi))) == pytest.approx(-math.pi, abs=1e-5)


def test_params_round_trip():
    m = KinematicBicycle(wheelbase=0.3, disturbance_max=(0.05, 0.2), integrator="rk4")
    assert model_from_params(m.params()) == m
    d = DubinsCar(speed=1.5)
    assert model_from_params(d.params()) == d


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(wheelbase=0.0), "wheelbase"),
        (dict(speed_range=(1.0, 0.5)), "speed_range"),
        (dict(speed_range=(-1.0, 1.0)), "positive"),
        (dict(steer_range=(-2.0, 2.0)), "steer_range"),
        (dict(disturbance_max=(0.1,)), "disturbance_max"),
        (dict(disturbance_max=(0.1, float("nan"))), "disturbance_max"),
        (dict(integrator="midpoint"), "integrator"),
        (dict(speed_range=(0.7,)), "speed_range needs 2 entries"),
        (dict(disturbance_max=0.1), "disturbance_max must be 2 numbers"),
        (dict(wheelbase="0.3"), "wheelbase must be a number"),
    ],
)
def test_bad_bicycle_parameters(kwargs, message):
    with pytest.raises(ValueError, match=message):
        KinematicBicycle(**kwargs)


def test_unknown_model_name():
    with pytest.raises(ValueError, match="valid: DubinsCar, KinematicBicycle"):
        model_from_params({"model": "Unicycle"})


def test_unknown_parameter_is_refused_not_dropped():
    with pytest.raises(ValueError, match=r"unknown KinematicBicycle parameters \['wheelbase_m'\]"):
        model_from_params({"model": "KinematicBicycle", "wheelbase_m": 0.5})
