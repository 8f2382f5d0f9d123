"""The JAX planner against a NumPy loop of Algorithm 1, its backends, batching and validation."""

import dataclasses
import logging
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dualguard import kernels, mppi, placement
from dualguard.controller import Controller, pack_words, unpack_words
from dualguard.controllers import CONTROLLER_NAMES, controller_config, parse_controllers
from dualguard.dynamics import KinematicBicycle
from dualguard.filters import shield_repair
from dualguard.grid import GridSpec, ValueGrid
from dualguard.tasks import NavigationTask
from tests import jaxprs, reference_mppi

OBSTACLE = (1.0, 0.0, 0.5)


@pytest.fixture(scope="module")
def problem():
    """A synthetic value function around one disc: cheap, smooth, with a zero level to cross."""
    spec = GridSpec.from_bounds((-2.0, -2.0, -np.pi), (3.0, 2.0, np.pi), (26, 21, 24), (False, False, True))
    nodes = spec.nodes()
    d = np.hypot(nodes[..., 0] - OBSTACLE[0], nodes[..., 1] - OBSTACLE[1]) - OBSTACLE[2]
    bearing = np.arctan2(OBSTACLE[1] - nodes[..., 1], OBSTACLE[0] - nodes[..., 0])
    values = d - 0.35 - 0.25 * np.cos(nodes[..., 2] - bearing)
    guard = ValueGrid.from_values(spec, values)
    task = NavigationTask.create((2.5, 1.5), [OBSTACLE], position_weight=1.0, control_weight=0.1,
                                 terminal_weight=2.0, arena=(-2.0, -2.0, 3.0, 2.0))
    base = mppi.MPPIConfig(model=KinematicBicycle(disturbance_max=(0.0, 0.0)), samples=48, horizon=12, dt=0.05,
                           temperature=0.7, noise_std=(0.3, 0.4), filter_threshold=0.15, penalty=50.0,
                           shield_weight=20.0, initial_control=(1.1, 0.05), backend="scan")
    x0 = jnp.array([-0.2, -0.1, 0.05], jnp.float32)  # V(x0) ~ 0.1: inside the filter band
    return base, guard, task, x0


# Two starts: in the filter band (every sample filtered, the output filter acts) and
# further out (about half of the sample steps filtered, the rollouts spread apart).
STARTS = {"in_band": None, "mixed": (-0.5, -0.2, 0.05)}


def _comparison_inputs(problem, name, start):
    """``(config, state, x0, noise)`` of the comparison with the NumPy loop."""
    base, _, _, x0 = problem
    cfg = controller_config(name, base)
    state = mppi.init(cfg, jax.random.PRNGKey(3))
    state = dataclasses.replace(state, nominal=state.nominal + jnp.linspace(0, 0.2, cfg.horizon)[:, None])
    noise = mppi.sample_noise(cfg, jax.random.PRNGKey(7))
    x0 = x0 if STARTS[start] is None else jnp.asarray(STARTS[start], jnp.float32)
    return cfg, state, x0, noise


def _reference(cfg, state, x0, noise, guard, task):
    return reference_mppi.plan(cfg, np.asarray(state.nominal, np.float64), np.asarray(x0, np.float64),
                               np.asarray(noise, np.float64), guard, task)


@pytest.mark.parametrize("start", STARTS)
@pytest.mark.parametrize("name", CONTROLLER_NAMES)
def test_planner_matches_numpy_algorithm_1(problem, name, start):
    _, guard, task, _ = problem
    cfg, state, x0, noise = _comparison_inputs(problem, name, start)
    new_state, u, info = jax.jit(mppi.plan_with_noise, static_argnums=0)(cfg, state, x0, guard, task, noise)
    ref = _reference(cfg, state, x0, noise, guard, task)
    np.testing.assert_array_equal(np.asarray(info.filter_mask), ref["filtered"])
    np.testing.assert_allclose(np.asarray(info.rollouts), ref["states"], atol=2e-5)
    np.testing.assert_allclose(np.asarray(info.costs), ref["costs"], rtol=2e-5, atol=1e-3)
    np.testing.assert_allclose(np.asarray(info.weights), ref["weights"], rtol=1e-3, atol=1e-6)
    np.testing.assert_allclose(np.asarray(info.nominal), ref["nominal"], atol=1e-4)
    np.testing.assert_allclose(np.asarray(u), ref["u"], atol=1e-4)
    assert bool(info.output_filtered) == ref["changed"]
    np.testing.assert_allclose(np.asarray(new_state.nominal[:-1]), ref["nominal"][1:], atol=1e-4)


def test_reference_problem_exercises_every_switch(problem):
    """The comparison above is only meaningful if filters, penalties and repair act, on
    the inputs it compares: each switch is checked against the same plan without it."""
    _, guard, task, _ = problem

    def run(name, start, **changes):
        cfg, state, x0, noise = _comparison_inputs(problem, name, start)
        return _reference(cfg.with_(**changes), state, x0, noise, guard, task)

    in_band, mixed = run("dualguard", "in_band"), run("dualguard", "mixed")
    assert in_band["filtered"].all() and in_band["changed"]
    assert 0.2 < mixed["filtered"].mean() < 0.8 and not mixed["changed"]
    assert mixed["filtered"].any(1).sum() > mixed["filtered"].all(1).sum()  # samples differ in where
    assert np.ptp(mixed["states"][:, -1, :2], 0).min() > 0.05 and mixed["weights"].max() < 0.9
    assert run("obs_penalty_lrf", "in_band")["changed"]
    plain = run("obs_penalty", "in_band", cost_source="none")["costs"]
    for name in ("obs_penalty", "brt_penalty", "shield_mppi"):
        extra = run(name, "in_band", repair_steps=0)["costs"] - plain
        assert extra.min() >= -1e-9 and extra.max() > 1e-6 and np.ptp(extra) > 1e-6, name
    shield = run("shield_mppi", "in_band")
    unrepaired = run("shield_mppi", "in_band", repair_steps=0)
    assert shield["changed"] and not np.allclose(shield["u"], unrepaired["u"])


def test_shield_repair_matches_the_numpy_repair(problem):
    """The repair's gradient steps on the discrete CBF condition, against the NumPy
    loop's, at random states and controls: some stop partway inside the control box
    once the condition holds, some are left alone because it already held."""
    base, guard, _, _ = problem
    cfg = controller_config("shield_mppi", base)
    model = cfg.model
    lo, hi = (np.asarray(b) for b in model.control_bounds())
    rng = np.random.default_rng(0)
    repair = jax.jit(lambda x, u: shield_repair(model, guard, x, u, cfg.dt, cfg.shield_gamma, cfg.repair_steps,
                                               cfg.repair_rate))
    partway = untouched = 0
    for _ in range(150):
        x = np.array([rng.uniform(-1.5, 0.4), rng.uniform(-1, 1), rng.uniform(-np.pi, np.pi)], np.float32)
        u = rng.uniform(lo, hi).astype(np.float32)
        repaired, did = repair(jnp.asarray(x), jnp.asarray(u))
        expected, changed = reference_mppi.shield_repair(cfg, guard, x, u)
        np.testing.assert_allclose(np.asarray(repaired), expected, atol=1e-4)
        assert bool(did) == changed
        inside = np.all(expected > lo + 1e-3) and np.all(expected < hi - 1e-3)
        partway += changed and inside
        untouched += not changed
    assert partway >= 5 and untouched >= 5, (partway, untouched)


# The Pallas kernel itself on a GPU, its interpreter elsewhere (same code, same function).
FUSED = "pallas" if jax.default_backend() == "gpu" else "pallas_interpret"


@pytest.mark.parametrize("name, block", [(name, 16) for name in CONTROLLER_NAMES] + [("dualguard", 32)])
def test_fused_kernel_equals_scan(problem, name, block):
    """The fused rollout kernel computes what the scan computes, DualGuard's also with one
    thread per sample (block 32, as a large batch runs it)."""
    base, guard, task, x0 = problem
    cfg = controller_config(name, base.with_(samples=40, block=block))
    state = mppi.init(cfg, jax.random.PRNGKey(0))
    noise = mppi.sample_noise(cfg, jax.random.PRNGKey(1))
    scan = mppi.rollout(cfg, x0, state.nominal, noise, guard, task)
    fused = mppi.rollout(cfg.with_(backend=FUSED), x0, state.nominal, noise, guard, task)
    np.testing.assert_array_equal(np.asarray(fused.filtered), np.asarray(scan.filtered))
    np.testing.assert_allclose(np.asarray(fused.states), np.asarray(scan.states), atol=1e-5)
    np.testing.assert_allclose(np.asarray(fused.controls), np.asarray(scan.controls), atol=1e-6)
    np.testing.assert_allclose(np.asarray(fused.costs), np.asarray(scan.costs), rtol=1e-5)


def test_without_pallas_triton_auto_rolls_out_the_scan_and_pallas_is_refused(problem, monkeypatch):
    """JAX 0.11 deprecates Pallas's Triton backend, which the fused kernel compiles with.
    Where it is gone, ``auto`` on a GPU warns and rolls out the scan, and ``pallas`` is
    refused by name, by the option check and by the kernel itself."""
    base, guard, task, x0 = problem
    cfg = controller_config("dualguard", base)
    noise = mppi.sample_noise(cfg, jax.random.PRNGKey(1))
    nominal = mppi.init(cfg, jax.random.PRNGKey(0)).nominal
    assert mppi.pallas_triton_available()
    monkeypatch.setitem(sys.modules, "jax.experimental.pallas.triton", None)  # its import now fails
    assert not mppi.pallas_triton_available()
    refusal = r"backend 'pallas': this JAX \(.+\) has no Pallas Triton backend .+; use auto or scan"
    with pytest.raises(ValueError, match=refusal):
        mppi.rollout(cfg.with_(backend="pallas"), x0, nominal, noise, guard, task)
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    with pytest.raises(ValueError, match=refusal):
        mppi.check_backend("pallas")
    with pytest.warns(UserWarning, match="backend 'auto' rolls out with the scan"):
        fallback = mppi.rollout(cfg.with_(backend="auto"), x0, nominal, noise, guard, task)
    scan = mppi.rollout(cfg, x0, nominal, noise, guard, task)
    np.testing.assert_array_equal(np.asarray(fallback.costs), np.asarray(scan.costs))


def test_packed_inputs_roll_out_as_the_arrays_and_only_in_the_kernel(problem):
    """The nominal sequence and the noise read from one vector of words, at offsets, roll
    out as the same arrays given apart; the scan refuses such inputs by name."""
    base, guard, task, x0 = problem
    cfg = controller_config("dualguard", base.with_(samples=40, backend=FUSED))
    nominal = mppi.init(cfg, jax.random.PRNGKey(0)).nominal + jnp.linspace(0, 0.2, cfg.horizon)[:, None]
    noise = mppi.sample_noise(cfg, jax.random.PRNGKey(1))
    words = jnp.concatenate([jnp.arange(3, dtype=jnp.uint32), jax.lax.bitcast_convert_type(nominal.reshape(-1), jnp.uint32),
                             jax.lax.bitcast_convert_type(kernels.noise_layout(cfg, noise).reshape(-1), jnp.uint32)])
    packed = mppi.PackedInputs(words, nominal_at=3, noise_at=3 + nominal.size)
    given = mppi.rollout(cfg, x0, nominal, noise, guard, task)
    read = mppi.rollout(cfg, x0, None, packed, guard, task)
    for field in ("states", "controls", "costs", "filtered", "filtered_steps"):
        np.testing.assert_array_equal(np.asarray(getattr(read, field)), np.asarray(getattr(given, field)), err_msg=field)
    with pytest.raises(ValueError, match="packed rollout inputs are read by the fused kernel only"):
        mppi.rollout(cfg.with_(backend="scan"), x0, nominal, packed, guard, task)
    short = mppi.PackedInputs(words[:-1], packed.nominal_at, packed.noise_at)
    with pytest.raises(ValueError, match=r"the noise's 1152 words from word 27 do not fit in the 1178 words given"):
        mppi.rollout(cfg, x0, None, short, guard, task)
    with pytest.raises(ValueError, match=r"must be a 1-D uint32 vector, got float32\[1179\]"):
        mppi.rollout(cfg, x0, None, mppi.PackedInputs(words.astype(jnp.float32), 3, 27), guard, task)


def test_a_fused_controller_computes_nothing_for_the_kernel_before_it(problem):
    """With the fused kernel, a Controller hands the kernel its inputs as they are: every
    operand of the rollout is an argument of the call (the words hold the nominal sequence
    and the noise drawn a call ahead), where ``jit_plan``'s rollout gets noise drawn in
    the call."""
    base, guard, task, x0 = problem
    cfg = controller_config("dualguard", base.with_(samples=40, backend=FUSED))
    car = Controller(cfg, guard, task, jax.random.PRNGKey(5))
    [(program, rollout)] = jaxprs.pallas_calls(car._step.trace(car._words, x0, *car._args).jaxpr.jaxpr)
    assert set(rollout.invars) <= set(program.invars)
    assert rollout.invars[1] is program.invars[0], "the kernel reads the car's words in place"
    state = mppi.init(cfg, jax.random.PRNGKey(5))
    [(program, rollout)] = jaxprs.pallas_calls(placement.jit_plan(cfg).trace(state, x0, guard, task).jaxpr.jaxpr)
    assert not set(rollout.invars) <= set(program.invars)


@pytest.mark.parametrize("name, headings", [("obs_penalty", 1), ("dualguard", 2)])
def test_the_fused_step_takes_only_the_headings_sine_and_cosine(problem, name, headings):
    """The steering's tangent in the kernel is a series of multiply-adds, and a constant
    where the sample is filtered: the only sines and cosines are the heading's, in the
    model's step and (DualGuard) in u*_safe. On a GPU sin and cos branch to a slow path
    for large angles, and after the filter they would wait for the value lookup."""
    base, guard, task, x0 = problem
    cfg = controller_config(name, base.with_(backend=FUSED))
    state = mppi.init(cfg, jax.random.PRNGKey(5))
    [(_, rollout)] = jaxprs.pallas_calls(placement.jit_plan(cfg).trace(state, x0, guard, task).jaxpr.jaxpr)
    kernel = jaxprs.primitive_names(rollout.params["jaxpr"])
    assert (kernel.count("sin"), kernel.count("cos"), kernel.count("tan")) == (headings, headings, 0)


def test_vmap_over_cars_and_compile_once(problem):
    base, guard, task, _ = problem
    cfg = controller_config("dualguard", base)
    traces = []

    def plan(state, x):
        traces.append(1)
        return mppi.plan(cfg, state, x, guard, task)

    batched = jax.jit(jax.vmap(plan))
    keys = jax.random.split(jax.random.PRNGKey(0), 5)
    states = jax.vmap(lambda k: mppi.init(cfg, k))(keys)
    xs = jnp.array([[-0.3, -0.1, 0.0], [0.0, 1.0, 1.0], [2.0, -1.0, 3.0], [-1.0, 0.5, -2.0], [0.2, -1.2, 0.4]])
    for _ in range(3):
        states, u, info = batched(states, xs)
    assert len(traces) == 1
    assert u.shape == (5, 2) and info.rollouts.shape == (5, cfg.samples, cfg.horizon + 1, 3)
    single = mppi.plan(cfg, jax.tree_util.tree_map(lambda a: a[0], jax.vmap(lambda k: mppi.init(cfg, k))(keys)),
                       xs[0], guard, task)
    np.testing.assert_allclose(np.asarray(batched(jax.vmap(lambda k: mppi.init(cfg, k))(keys), xs)[1][0]),
                               np.asarray(single[1]), atol=1e-5)


def test_jit_plan_is_plan(problem):
    """The per-call executable computes plan's result, chained over steps; only its XLA
    options differ."""
    base, guard, task, x0 = problem
    cfg = controller_config("dualguard", base)
    step, reference = placement.jit_plan(cfg), jax.jit(mppi.plan, static_argnums=0)
    a = b = mppi.init(cfg, jax.random.PRNGKey(3))
    for _ in range(3):
        a, u_a, info_a = step(a, x0, guard, task)
        b, u_b, info_b = reference(cfg, b, x0, guard, task)
        np.testing.assert_array_equal(np.asarray(u_a), np.asarray(u_b))
        np.testing.assert_array_equal(np.asarray(info_a.costs), np.asarray(info_b.costs))
    np.testing.assert_array_equal(np.asarray(a.nominal), np.asarray(b.nominal))


def test_jit_plan_control_to_host(problem, caplog):
    """With ``control_to_host`` the control comes back in pinned host memory, the same
    values as the device build's, and the planner state and info stay on the device, so
    the state chains into the next call without compiling the plan again."""
    base, guard, task, x0 = problem
    cfg = controller_config("dualguard", base)
    on_host, on_device = placement.jit_plan(cfg, control_to_host=True), placement.jit_plan(cfg)
    a = b = mppi.init(cfg, jax.random.PRNGKey(3))
    for i in range(3):
        with jax.log_compiles(i > 0), caplog.at_level(logging.WARNING):
            a, u_a, info_a = on_host(a, x0, guard, task)
            b, u_b, info_b = on_device(b, x0, guard, task)
        assert not [r for r in caplog.records if "Compiling" in r.getMessage()], "a chained call compiled again"
        assert u_a.sharding.memory_kind == "pinned_host"
        assert u_b.sharding.memory_kind == "device"
        assert {leaf.sharding.memory_kind for leaf in jax.tree_util.tree_leaves((a, info_a))} == {"device"}
        np.testing.assert_array_equal(np.asarray(u_a), np.asarray(u_b))
        np.testing.assert_array_equal(np.asarray(info_a.costs), np.asarray(info_b.costs))


def test_jit_plan_compiles_once_per_config(problem, caplog):
    """Asking again for an equal config's plan (a timing run after a closed loop, a second
    ``eval`` in one process) gives the function already compiled; a different config
    gets its own."""
    base, guard, task, x0 = problem
    first = placement.jit_plan(controller_config("dualguard", base))
    first(mppi.init(controller_config("dualguard", base), jax.random.PRNGKey(0)), x0, guard, task)
    again = controller_config("dualguard", base)
    with jax.log_compiles(), caplog.at_level(logging.WARNING):
        placement.jit_plan(again)(mppi.init(again, jax.random.PRNGKey(1)), x0, guard, task)
    assert not [r for r in caplog.records if "Compiling" in r.getMessage()], "an equal config compiled again"
    assert placement.jit_plan(again) is first
    assert placement.jit_plan(again.with_(samples=again.samples + 1)) is not first
    assert placement.jit_plan(again, control_to_host=True) is not first


def test_timed_plan_chains_the_state(problem):
    """The timing harness calls a plan as a controller does: from the state the last call
    returned, reading ``u`` on the host."""
    from sim.timing import ChainedPlan, read_control

    base, guard, task, x0 = problem
    cfg = controller_config("dualguard", base)
    step = placement.jit_plan(cfg, control_to_host=True)
    timed = ChainedPlan(step, mppi.init(cfg, jax.random.PRNGKey(5)), (x0, guard, task), read_control)
    state = mppi.init(cfg, jax.random.PRNGKey(5))
    for _ in range(3):
        state, u, _ = step(state, x0, guard, task)
        u_timed = timed()
        assert isinstance(u_timed, np.ndarray)
        np.testing.assert_array_equal(u_timed, np.asarray(u))
    np.testing.assert_array_equal(np.asarray(timed.state.nominal), np.asarray(state.nominal))
    np.testing.assert_array_equal(np.asarray(timed.state.key), np.asarray(state.key))


@pytest.mark.parametrize("name, backend", [(name, "scan") for name in ("obs_penalty", "shield_mppi", "dualguard")]
                         + [(name, FUSED) for name in ("obs_penalty", "dualguard")])
def test_controller_plans_as_jit_plan(problem, name, backend, caplog):
    """Each Controller call is ``jit_plan``'s call from the car's own state: the same ``u``
    (as a NumPy array), next state and info, to float32 rounding (bitwise on the CPU; a GPU
    may fuse the packed executable's sums differently); the state chains, and a chained
    call compiles nothing. With the fused kernel the car draws each call's perturbations
    at the end of the call before, into its words: they are the ones ``jit_plan`` draws
    (its weights then agree to 1e-4: exp(-S / lambda) scales the costs' rounding, which
    differs where XLA fuses the kernel's steps with other operations)."""
    base, guard, task, x0 = problem
    cfg = controller_config(name, base.with_(backend=backend))
    step = placement.jit_plan(cfg, control_to_host=True)
    car = Controller(cfg, guard, task, jax.random.PRNGKey(5))
    assert car.info is None
    for i in range(3):
        state, u, info = step(car.state, x0, guard, task)
        with jax.log_compiles(i > 0), caplog.at_level(logging.WARNING):
            u_car = car(np.asarray(x0))
        assert not [r for r in caplog.records if "Compiling" in r.getMessage()], "a chained call compiled again"
        assert isinstance(u_car, np.ndarray) and u_car.shape == (2,)
        np.testing.assert_allclose(u_car, np.asarray(u), rtol=0, atol=1e-5)
        np.testing.assert_array_equal(np.asarray(car.state.key), np.asarray(state.key))
        np.testing.assert_allclose(np.asarray(car.state.nominal), np.asarray(state.nominal), rtol=0, atol=1e-5)
        for field in ("costs", "weights", "filter_fraction", "value", "nominal"):
            np.testing.assert_allclose(np.asarray(getattr(car.info, field)), np.asarray(getattr(info, field)),
                                       rtol=1e-5 if backend == "scan" else 1e-4, atol=1e-6, err_msg=field)
        for field in ("output_filtered", "state_ok", "finite_samples"):
            assert getattr(car.info, field).dtype == getattr(info, field).dtype, field
            assert getattr(car.info, field) == getattr(info, field), field
        x0 = x0 + jnp.asarray([0.02, 0.01, 0.03])
    assert car.info.output_filtered == (name != "obs_penalty"), "the problem's start lies in the filter band"


def test_a_polling_controller_plans_as_a_blocking_one(problem):
    """``poll=True`` waits for ``u`` by polling its readiness: bitwise the controls and
    states of the blocking wait over chained calls. The default polls on a GPU and blocks
    on the CPU (a spin would take a core from XLA's threads)."""
    base, guard, task, x0 = problem
    cfg = controller_config("dualguard", base)
    cars = {poll: Controller(cfg, guard, task, jax.random.PRNGKey(3), poll=poll) for poll in (False, True)}
    default = Controller(cfg, guard, task, jax.random.PRNGKey(3)).poll
    assert default is (jax.default_backend() != "cpu") and cars[True].poll is True
    for _ in range(3):
        u = {poll: car(x0) for poll, car in cars.items()}
        np.testing.assert_array_equal(u[True], u[False])
        np.testing.assert_array_equal(np.asarray(cars[True].state.nominal), np.asarray(cars[False].state.nominal))
        x0 = x0 + jnp.asarray([0.02, 0.01, 0.03])


def test_packed_words_round_trip_and_refuse_what_they_cannot_hold(problem):
    base, guard, task, _ = problem
    tree = {"a": jnp.arange(6, dtype=jnp.float32).reshape(2, 3) - 2.5, "b": jnp.asarray([7, 2**32 - 1], jnp.uint32),
            "c": jnp.asarray(-3, jnp.int32), "d": jnp.asarray([True, False])}
    words = pack_words(tree)
    assert words.shape == (11,) and words.dtype == jnp.uint32
    back = unpack_words(words, jax.eval_shape(lambda: tree))
    for name in tree:
        assert back[name].dtype == tree[name].dtype
        np.testing.assert_array_equal(np.asarray(back[name]), np.asarray(tree[name]))
    refusal = r"the planner state's \.key is key<fry>; a Controller packs 32-bit and bool leaves only \(pass a raw key"
    with pytest.raises(ValueError, match=refusal):
        Controller(base, guard, task, jax.random.key(0))
    with jax.enable_x64(True):  # the plan info then holds 64-bit floats, refused before any call
        with pytest.raises(ValueError, match=r"the plan info's \.filter_fraction is float64; a Controller packs"):
            Controller(base, guard, task, jax.random.PRNGKey(0))


@pytest.mark.parametrize("name", CONTROLLER_NAMES)
def test_nan_state_is_flagged_and_keeps_the_warm_start(problem, name):
    """No filter or repair acts on a state it knows nothing about: its value is the
    outside value and its gradient zero, which would pick a corner of the control box."""
    base, guard, task, x0 = problem
    cfg = controller_config(name, base)
    state, _, _ = mppi.plan(cfg, mppi.init(cfg, jax.random.PRNGKey(0)), x0, guard, task)
    _, u, info = mppi.plan(cfg, state, jnp.array([np.nan, 0.0, 0.0]), guard, task)
    assert not bool(info.state_ok) and not bool(info.output_filtered)
    assert int(info.finite_samples) == 0 and float(info.filter_fraction) == 0.0
    np.testing.assert_array_equal(np.asarray(u), np.asarray(state.nominal[0]))


@pytest.mark.parametrize("name", ["obs_penalty", "dualguard"])
def test_nan_state_keeps_the_warm_start_where_the_task_cost_stays_finite(problem, name):
    """The racing cost reads a track field, which gives its finite outside value at a NaN
    position, so every sample's cost was finite: the planner averaged rollouts from
    nowhere, sent their mean (DualGuard: full speed, full steer) and shifted it into the
    warm start. Now no sample counts, and the warm start is kept whole."""
    from dualguard.grid import GridField
    from dualguard.racing import RacingTask

    base, guard, _, x0 = problem
    plane = GridSpec.from_bounds((-2.0, -2.0), (3.0, 2.0), (11, 9), (False, False))
    field = GridField.from_channels(plane, np.stack([np.ones(plane.shape), np.zeros(plane.shape)], -1), (-1.0, 10.0))
    task = RacingTask(field)
    cfg = controller_config(name, base)
    state, _, _ = mppi.plan(cfg, mppi.init(cfg, jax.random.PRNGKey(0)), x0, guard, task)
    next_state, u, info = mppi.plan(cfg, state, jnp.array([np.nan, 0.0, 0.0]), guard, task)
    assert not bool(info.state_ok) and not bool(info.output_filtered)
    assert int(info.finite_samples) == 0 and float(np.asarray(info.weights).sum()) == 0.0
    np.testing.assert_array_equal(np.asarray(u), np.asarray(state.nominal[0]))
    np.testing.assert_array_equal(np.asarray(info.nominal), np.asarray(state.nominal))
    np.testing.assert_array_equal(np.asarray(next_state.nominal[:-1]), np.asarray(state.nominal[1:]))


def test_weights_ignore_non_finite_costs():
    w, n = mppi.softmax_weights(jnp.array([1.0, jnp.nan, 2.0, jnp.inf]), 1.0)
    assert int(n) == 2 and float(w[1]) == 0.0 and float(w[3]) == 0.0
    assert float(w.sum()) == pytest.approx(1.0)
    w, n = mppi.softmax_weights(jnp.array([jnp.nan, jnp.nan]), 1.0)
    assert int(n) == 0 and float(w.sum()) == 0.0


def test_bad_inputs_raise_clear_errors(problem):
    base, guard, task, x0 = problem
    cfg = controller_config("dualguard", base)
    state = mppi.init(cfg, jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match=r"state x must have shape \(3,\)"):
        mppi.plan(cfg, state, jnp.zeros(4), guard, task)
    with pytest.raises(ValueError, match="needs a value grid"):
        mppi.plan(cfg, state, x0, None, task)
    with pytest.raises(ValueError, match="nominal has shape"):
        mppi.plan(cfg.with_(horizon=5), state, x0, guard, task)
    with pytest.raises(ValueError, match="unknown controller 'dual_guard'; valid: obs_penalty"):
        controller_config("dual_guard", base)
    with pytest.raises(ValueError, match="unknown controller 'nope'"):
        parse_controllers("dualguard,nope")
    with pytest.raises(ValueError, match="controller 'dualguard' named twice"):
        parse_controllers("dualguard, obs_penalty,dualguard")
    with pytest.raises(ValueError, match="noise_std needs 2"):
        base.with_(noise_std=(0.1,))
    with pytest.raises(ValueError, match="noise_std must be 2 numbers, got None"):
        base.with_(noise_std=None)
    with pytest.raises(ValueError, match="temperature must be at least 1.18e-38"):
        base.with_(temperature=1e-39)
    assert float(mppi.softmax_weights(jnp.array([3.0, 1.0, 2.0]), base.with_(temperature=2e-38).temperature)[0][1]) == 1
    with pytest.raises(ValueError, match="unknown cost_source"):
        base.with_(cost_source="cbf")
    with pytest.raises(ValueError, match="initial_control"):
        base.with_(initial_control=(3.0, 0.0))
    with pytest.raises(ValueError, match="block must be a power of two"):
        base.with_(block=24)
    with pytest.raises(ValueError, match=r"noise must have shape \(samples, horizon, nu\)"):
        mppi.plan_with_noise(cfg, state, x0, guard, task, jnp.zeros((cfg.samples // 2, cfg.horizon, 2)))
    with pytest.raises(ValueError, match=r"obstacles must have shape \(n_obs, 3\)"):
        NavigationTask.create((0.0, 0.0), np.ones((3, 2)))


def test_config_given_lists_stays_hashable(problem):
    """Configs are static jit arguments: lists and NumPy numbers are stored as tuples of floats."""
    base, guard, task, x0 = problem
    model = type(base.model)(**{k: (list(v) if isinstance(v, tuple) else v)
                                for k, v in base.model.params().items() if k != "model"})
    cfg = base.with_(model=model, noise_std=list(base.noise_std), initial_control=np.asarray(base.initial_control))
    assert cfg == base and hash(cfg) == hash(base)
    jax.jit(mppi.plan, static_argnums=0)(cfg, mppi.init(cfg, jax.random.PRNGKey(0)), x0, guard, task)


def test_samples_per_program_default_to_the_sample_filter(problem):
    """Two threads per sample (16 per program) where the filter's value lookup runs
    every step, one (32) where it does not; an explicit block wins."""
    base = problem[0]
    assert controller_config("dualguard", base).program_samples == 16
    assert {controller_config(n, base).program_samples for n in CONTROLLER_NAMES if n != "dualguard"} == {32}
    assert controller_config("obs_penalty", base.with_(block=8)).program_samples == 8


def test_a_large_batch_runs_the_sample_filter_one_thread_per_sample(problem):
    """From BATCH_CARS_FOR_WARPS cars a device the filtered kernel takes 32 samples per
    program; below it, without the filter, or with an explicit block nothing changes."""
    base = problem[0]
    dualguard = controller_config("dualguard", base)
    many = mppi.BATCH_CARS_FOR_WARPS
    assert [dualguard.for_batch(n).program_samples for n in (1, many - 1, many, 8 * many)] == [16, 16, 32, 32]
    assert dualguard.for_batch(1) is dualguard
    assert dualguard.with_(block=8).for_batch(many).program_samples == 8
    assert {controller_config(n, base).for_batch(many).program_samples for n in CONTROLLER_NAMES} == {32}
    for cars in (0, 2.5):
        with pytest.raises(ValueError, match="cars must be a positive integer"):
            dualguard.for_batch(cars)


@pytest.mark.parametrize("backend", ["scan", FUSED])
def test_traced_switches_reproduce_every_static_controller(problem, backend):
    """One compiled planner with traced switches computes what each static controller does."""
    base, guard, task, x0 = problem
    base = base.with_(samples=32, block=16, backend=backend)
    state = mppi.init(base, jax.random.PRNGKey(3))
    noise = mppi.sample_noise(base, jax.random.PRNGKey(7))
    capable = base.with_(filter_samples=True)  # the sample filter may be switched on
    traced = jax.jit(lambda sw: mppi.plan_with_noise(capable, state, x0, guard, task, noise, sw))
    for name in CONTROLLER_NAMES:
        cfg = controller_config(name, base)
        _, u_static, info_static = mppi.plan_with_noise(cfg, state, x0, guard, task, noise)
        _, u_traced, info_traced = traced(mppi.Switches.of(cfg))
        np.testing.assert_allclose(np.asarray(u_traced), np.asarray(u_static), atol=1e-5, err_msg=name)
        np.testing.assert_allclose(np.asarray(info_traced.costs), np.asarray(info_static.costs), rtol=1e-5,
                                   err_msg=name)
        np.testing.assert_array_equal(np.asarray(info_traced.filter_mask), np.asarray(info_static.filter_mask))
        assert bool(info_traced.output_filtered) == bool(info_static.output_filtered), name
    # Without the capability the traced sample-filter switch has nothing to switch on.
    _, _, info = jax.jit(lambda sw: mppi.plan_with_noise(base, state, x0, guard, task, noise, sw))(
        mppi.Switches.of(controller_config("dualguard", base)))
    assert not np.any(np.asarray(info.filter_mask))


@pytest.mark.parametrize("backend", ["scan", FUSED])
def test_without_recording_the_plan_is_the_same(problem, backend):
    base, guard, task, x0 = problem
    cfg = controller_config("dualguard", base.with_(samples=32, block=16, backend=backend))
    state = mppi.init(cfg, jax.random.PRNGKey(3))
    noise = mppi.sample_noise(cfg, jax.random.PRNGKey(7))
    _, u_rec, info_rec = mppi.plan_with_noise(cfg, state, x0, guard, task, noise)
    _, u, info = mppi.plan_with_noise(cfg.with_(record=False), state, x0, guard, task, noise)
    assert info.rollouts is None and info.filter_mask is None
    np.testing.assert_allclose(np.asarray(u), np.asarray(u_rec), atol=1e-6)
    assert float(info.filter_fraction) == pytest.approx(float(np.mean(np.asarray(info_rec.filter_mask))))
    assert float(info.filter_fraction) > 0


def test_a_sample_of_weight_zero_leaves_no_nan_in_the_plan(problem):
    base, guard, task, x0 = problem
    cfg = controller_config("obs_penalty", base)
    noise = mppi.sample_noise(cfg, jax.random.PRNGKey(1)).at[5, 3, 0].set(jnp.nan)
    _, u, info = mppi.plan_with_noise(cfg, mppi.init(cfg, jax.random.PRNGKey(0)), x0, guard, task, noise)
    assert int(info.finite_samples) == cfg.samples - 1 and float(info.weights[5]) == 0.0
    assert np.all(np.isfinite(np.asarray(info.nominal))) and np.all(np.isfinite(np.asarray(u)))


def test_config_numbers_of_any_numeric_type_are_stored_as_python_numbers(problem):
    base = problem[0]
    cfg = base.with_(filter_threshold=np.array(0.1), dt=jnp.float32(0.05), samples=np.int64(48), horizon=np.int32(12))
    assert cfg == base.with_(filter_threshold=0.1, dt=float(np.float32(0.05)), samples=48, horizon=12)
    assert type(cfg.samples) is int and type(cfg.filter_threshold) is float
    hash(cfg)
    for bad, message in ((dict(samples=True), "samples must be a positive integer"),
                         (dict(temperature="hot"), "temperature must be a number"),
                         (dict(penalty=np.ones(2)), "penalty must be a number")):
        with pytest.raises(ValueError, match=message):
            base.with_(**bad)
