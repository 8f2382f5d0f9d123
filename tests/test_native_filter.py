"""The CPU rollout's compiled kernels (``dualguard.native``: the sample filter and the
lookup of ``V``) against XLA's lookup: the same filtered controls and flags, the same
values, the same plans, batched by ``vmap``, and the errors of their build and of the
settings they do not serve."""

from __future__ import annotations

import functools
import json
import math
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dualguard import controllers, mppi, native, racing
from dualguard.dynamics import DubinsCar, KinematicBicycle
from dualguard.grid import GridField, GridSpec, ValueGrid
from tools.cli import main

MODEL = KinematicBicycle()
THRESHOLD = 0.05


def _guard(seed: int = 0, shape=(23, 17, 12)) -> ValueGrid:
    """A smooth value function crossing zero, with noise, on a small (x, y, theta) grid."""
    spec = GridSpec(lo=(-1.0, -0.5, -math.pi), spacing=(0.1, 0.12, 2 * math.pi / shape[2]), shape=shape,
                    periodic=(False, False, True))
    axes = np.meshgrid(*[spec.lo[a] + spec.spacing[a] * np.arange(shape[a]) for a in range(3)], indexing="ij")
    rng = np.random.default_rng(seed)
    values = (0.3 * np.sin(2 * axes[0] + 1) + 0.2 * np.cos(3 * axes[1]) + 0.1 * np.sin(axes[2] + seed)
              + 0.05 * rng.standard_normal(shape))
    return ValueGrid.from_values(spec, values, outside_value=-2.0)


def _samples(n: int, seed: int = 1):
    """States over the grid and past its edges (theta over several turns), NaN and inf
    among them, and controls inside the bounds."""
    rng = np.random.default_rng(seed)
    x = rng.uniform(-1.3, 1.6, n).astype(np.float32)
    y = rng.uniform(-0.8, 1.8, n).astype(np.float32)
    th = rng.uniform(-3 * math.pi, 3 * math.pi, n).astype(np.float32)
    x[:5], y[5:10], th[10:15], th[15:18] = np.nan, np.inf, np.nan, -np.inf
    lo, hi = MODEL.control_bounds()
    u = [rng.uniform(lo[i], hi[i], n).astype(np.float32) for i in range(2)]
    return (jnp.asarray(x), jnp.asarray(y), jnp.asarray(th)), tuple(jnp.asarray(v) for v in u)


def _xla_filter(guard, x, u):
    """The reference: XLA's lookup, ``u*_safe`` and select, and V, grad V and the bracket
    whose signs decide ``u*_safe`` (to leave out exact ties)."""
    v, grad = guard.value_and_grad_parts(x)
    filtered = v <= THRESHOLD
    u_safe = MODEL.safe_control_parts(x, grad)
    lo, hi = MODEL.steer_range
    turn = jnp.where(grad[2] >= 0, grad[2] * math.tan(hi), grad[2] * math.tan(lo)) / MODEL.wheelbase
    bracket = grad[0] * jnp.cos(x[2]) + grad[1] * jnp.sin(x[2]) + turn
    return tuple(jnp.where(filtered, us, ui) for us, ui in zip(u_safe, u)), filtered, v, grad[2], bracket


def test_kernel_filters_as_the_xla_lookup():
    guard = _guard()
    x, u = _samples(20_000)
    (speed, steer), filtered = jax.jit(lambda x, u: native.sample_filter(MODEL, guard, THRESHOLD, x, u))(x, u)
    (ref_speed, ref_steer), ref_filtered, v, g_theta, bracket = _xla_filter(guard, x, u)
    # Away from ties (V at the threshold; for a filtered state inside the grid, a zero
    # bracket or heading gradient) every decision must agree: float32 rounding of another
    # summation order may only move a tie. Outside the grid both read the outside value
    # and a zero gradient exactly.
    inside = v != -2.0
    tie = (jnp.abs(v - THRESHOLD) < 1e-5) | (ref_filtered & inside & ((jnp.abs(g_theta) < 1e-5)
                                                                     | (jnp.abs(bracket) < 1e-5)))
    clear = ~np.asarray(tie)
    assert clear.mean() > 0.99 and not np.asarray(inside).all()
    np.testing.assert_array_equal(np.asarray(filtered)[clear], np.asarray(ref_filtered)[clear])
    np.testing.assert_array_equal(np.asarray(speed)[clear], np.asarray(ref_speed)[clear])
    np.testing.assert_array_equal(np.asarray(steer)[clear], np.asarray(ref_steer)[clear])
    # The cases that matter all occur: filtered and kept samples, outside and non-finite ones.
    ref_filtered = np.asarray(ref_filtered)
    assert 0.1 < ref_filtered.mean() < 0.9
    assert np.asarray(filtered)[:18].all()  # NaN/inf states read the (unsafe) outside value
    assert (np.asarray(speed) != np.asarray(u[0])).any() and (np.asarray(speed)[~ref_filtered]
                                                            == np.asarray(u[0])[~ref_filtered]).all()


def test_value_kernel_reads_as_the_xla_lookup():
    guard = _guard()
    x, _ = _samples(20_000)
    value = np.asarray(jax.jit(lambda x: native.value_lookup(guard, x))(x))
    ref = np.asarray(guard.value_parts(x))
    outside = ref == -2.0
    assert 0.05 < outside.mean() < 0.9 and outside[:18].all()  # off the grid and non-finite states
    np.testing.assert_array_equal(value[outside], ref[outside])
    np.testing.assert_allclose(value, ref, rtol=0, atol=1e-6)
    assert np.ptp(ref[~outside]) > 0.5  # a varied field, not a constant


@pytest.mark.parametrize("target, what", [(native.VALUE_TARGET, "value lookup"),
                                          (native.FILTER_TARGET, "sample filter")])
def test_kernels_refuse_a_table_off_their_grid_and_inputs_of_other_sizes(target, what):
    """The kernels' own checks, past the Python wrappers that never break them: a table
    one corner short of its grid, and a state array of another size than the first."""
    guard = _guard()
    attributes = (native._grid_attributes(guard) if target == native.VALUE_TARGET
                  else native._filter_attributes(MODEL, guard, THRESHOLD))
    native.load()
    kernel = native._kernel(target, attributes)
    parts = [jnp.zeros(6, jnp.float32)] * (3 if target == native.VALUE_TARGET else 5)
    table = guard.field.table
    assert kernel(table, *parts)[0].shape == (6,)  # the well-formed call runs
    with pytest.raises(jax.errors.JaxRuntimeError, match=f"{what}: the value table does not match its grid"):
        jax.block_until_ready(kernel(table[:-4], *parts))
    with pytest.raises(jax.errors.JaxRuntimeError, match=f"{what}: its input arrays differ in size"):
        jax.block_until_ready(kernel(table, *parts[:-1], jnp.zeros(5, jnp.float32)))


def test_vmapped_value_kernel_runs_all_lanes_and_a_table_per_lane():
    guards = [_guard(seed) for seed in range(3)]
    (x, y, th), _ = _samples(600)
    xs = (x.reshape(3, 200), y.reshape(3, 200), th.reshape(3, 200))
    shared = jax.jit(jax.vmap(lambda x: native.value_lookup(guards[0], x)))(xs)
    stacked = jax.tree.map(lambda *t: jnp.stack(t), *guards)
    per_lane = jax.jit(jax.vmap(native.value_lookup))(stacked, xs)
    for lane in range(3):
        x_lane = tuple(a[lane] for a in xs)
        np.testing.assert_array_equal(shared[lane], native.value_lookup(guards[0], x_lane))
        np.testing.assert_array_equal(per_lane[lane], native.value_lookup(guards[lane], x_lane))
    assert not np.array_equal(per_lane[1], shared[1])


def test_vmapped_kernel_runs_all_lanes_and_a_table_per_lane():
    guards = [_guard(seed) for seed in range(3)]
    (x, y, th), u = _samples(600)
    xs = (x.reshape(3, 200), y.reshape(3, 200), th.reshape(3, 200))
    us = tuple(c.reshape(3, 200) for c in u)
    shared = jax.jit(jax.vmap(lambda x, u: native.sample_filter(MODEL, guards[0], THRESHOLD, x, u)))(xs, us)
    stacked = jax.tree.map(lambda *t: jnp.stack(t), *guards)
    per_lane = jax.jit(jax.vmap(lambda g, x, u: native.sample_filter(MODEL, g, THRESHOLD, x, u)))(stacked, xs, us)
    for lane in range(3):
        x_lane, u_lane = tuple(a[lane] for a in xs), tuple(a[lane] for a in us)
        for guard, batched in ((guards[0], shared), (guards[lane], per_lane)):
            (speed, steer), filtered = native.sample_filter(MODEL, guard, THRESHOLD, x_lane, u_lane)
            np.testing.assert_array_equal(batched[0][0][lane], speed)
            np.testing.assert_array_equal(batched[0][1][lane], steer)
            np.testing.assert_array_equal(batched[1][lane], filtered)
    # An unbatched control broadcasts over the lanes.
    one_u = tuple(c[0] for c in us)
    broadcast = jax.vmap(lambda x: native.sample_filter(MODEL, guards[0], THRESHOLD, x, one_u))(xs)
    np.testing.assert_array_equal(broadcast[1][2], native.sample_filter(
        MODEL, guards[0], THRESHOLD, tuple(a[2] for a in xs), one_u)[1])


@pytest.fixture(scope="module")
def oval():
    """The oval's racing setup at a coarse grid (its BRT from the cache, or solved once)."""
    return racing.load_setup("oval", racing.BrtSettings(resolution=0.2, headings=16), log=lambda m: None)


@pytest.mark.parametrize("name, reads", [("dualguard", (True, False)), ("brt_penalty", (False, True)),
                                         ("shield_mppi", (False, True)), ("traced", (True, True))])
def test_plans_with_the_kernel_equal_plans_with_xla(oval, name, reads):
    """Chained plans on either lookup agree, for each read the kernels take over: the
    sample filter (dualguard), the BRT and Shield costs' ``V``, and all of them at once
    with traced switches (the closed loop's batch of controllers)."""
    setup = oval
    x0 = jnp.asarray(setup.track.start_pose, jnp.float32)
    switches = None
    if name == "traced":
        name, switches = "dualguard", mppi.Switches.of(controllers.controller_config("shield_mppi", setup.base_config))
    plans = {}
    for kind in ("xla", "native"):
        cfg = controllers.controller_config(name, setup.base_config.with_(samples=256, horizon=30,
                                                                         backend="scan", lookup_kernel=kind))
        expected = reads if kind == "native" else (False, False)
        assert mppi.native_lookups(cfg, setup.guard, switches) == expected
        step = jax.jit(functools.partial(mppi.plan, cfg))
        state, out = mppi.init(cfg, jax.random.PRNGKey(3)), []
        for _ in range(4):
            state, u, info = step(state, x0 + jnp.asarray([0.05, 0.0, 0.1]), setup.guard, setup.task, switches)
            out.append((np.asarray(u), float(info.filter_fraction), np.asarray(state.nominal), np.asarray(info.costs)))
        plans[kind] = out
    if reads[0] and switches is None:
        assert any(f > 0 for _, f, _, _ in plans["xla"])  # the filter acted
    for (u_x, f_x, n_x, c_x), (u_n, f_n, n_n, c_n) in zip(plans["xla"], plans["native"]):
        np.testing.assert_allclose(u_n, u_x, atol=1e-5)
        np.testing.assert_allclose(n_n, n_x, atol=1e-5)
        np.testing.assert_allclose(c_n, c_x, rtol=1e-5)
        assert abs(f_n - f_x) < 1e-3


def test_a_table_past_32_bit_offsets_stays_on_xla():
    """The kernels offset into the table with 32-bit integers (their own check fails the
    call at run time): a grid whose table has more floats is read by XLA under auto and
    refused up front, with the size, under native. Its table is abstract here (8 GiB)."""
    assert native.table_floats(_guard().spec) == _guard().field.table.size  # the kernels' layout, as built

    def guard_of(headings):
        spec = GridSpec(lo=(0.0, 0.0, -math.pi), spacing=(0.01, 0.01, 2 * math.pi / headings),
                        shape=(1024, 1024, headings), periodic=(False, False, True))
        table = jax.ShapeDtypeStruct((native.table_floats(spec),), jnp.float32)
        return ValueGrid(GridField(table, spec, 4, (-1.0, 0.0, 0.0, 0.0)))

    largest, too_large = guard_of(510), guard_of(511)  # 2^31 - 2^22 and 2^31 floats
    assert native.supports_grid(largest) and not native.supports_grid(too_large)
    cfg = mppi.MPPIConfig(model=MODEL, filter_samples=True, lookup_kernel="auto")
    assert mppi.native_lookups(cfg, too_large) == (False, False)
    with pytest.raises(ValueError, match=r"reads value tables of at most 2147483647 floats \(32-bit offsets\); "
                                         r"this grid of \(1024, 1024, 511\) nodes needs 2147483648: use "
                                         r"lookup_kernel='xla' or a coarser grid"):
        mppi.native_lookups(cfg.with_(lookup_kernel="native"), too_large)


def test_settings_the_kernel_does_not_serve_are_refused():
    with pytest.raises(ValueError, match="unknown lookup_kernel 'gpu'; valid: auto, xla, native"):
        mppi.MPPIConfig(model=MODEL, lookup_kernel="gpu")
    with pytest.raises(ValueError, match="serves the kinematic bicycle, not DubinsCar"):
        mppi.MPPIConfig(model=DubinsCar(), noise_std=(0.3,), lookup_kernel="native")
    planar = GridSpec(lo=(0.0, 0.0, 0.0), spacing=(0.1, 0.1, 0.1), shape=(4, 4, 4), periodic=(False, False, False))
    flat_guard = ValueGrid.from_values(planar, np.ones((4, 4, 4)))
    cfg = mppi.MPPIConfig(model=MODEL, filter_samples=True, lookup_kernel="native")
    for reading in (cfg, cfg.with_(filter_samples=False, cost_source="brt")):
        with pytest.raises(ValueError, match="periodic in theta only"):
            mppi.native_lookups(reading, flat_guard)
    assert mppi.native_lookups(cfg.with_(filter_samples=False), flat_guard) == (False, False)  # reads no grid
    assert mppi.native_lookups(cfg.with_(lookup_kernel="auto"), flat_guard) == (False, False)
    assert mppi.native_lookups(cfg.with_(lookup_kernel="xla"), _guard()) == (False, False)
    assert mppi.native_lookups(cfg.with_(lookup_kernel="auto"), _guard()) == (True, False)
    assert mppi.native_lookups(cfg.with_(lookup_kernel="auto", cost_source="shield"), _guard()) == (True, True)
    # The Dubins car's filter stays on XLA; its costs' V is read by the kernel.
    dubins = mppi.MPPIConfig(model=DubinsCar(), noise_std=(0.3,), filter_samples=True, cost_source="brt")
    assert mppi.native_lookups(dubins, _guard()) == (False, True)


def test_build_errors_name_the_compiler_and_leave_no_file(tmp_path):
    with pytest.raises(native.NativeBuildError, match="could not run"):
        native.build(cxx=str(tmp_path / "no-such-compiler"), directory=tmp_path / "lib")
    failing = tmp_path / "cc.sh"
    failing.write_text("#!/bin/sh\necho 'fatal: out of paper' >&2\nexit 3\n")
    failing.chmod(0o755)
    with pytest.raises(native.NativeBuildError, match=r"failed on native_filter.cc \(exit 3\): fatal: out of paper"):
        native.build(cxx=str(failing), directory=tmp_path / "lib")
    assert list((tmp_path / "lib").iterdir()) == []


def test_a_built_kernel_is_reused(tmp_path):
    path = native.build(directory=tmp_path)
    stamp = path.stat().st_mtime_ns
    assert native.build(directory=tmp_path) == path and path.stat().st_mtime_ns == stamp
    assert [p.name for p in tmp_path.iterdir()] == [path.name]


def test_without_a_compiler_auto_falls_back_and_native_says_why(tmp_path):
    """A fresh process with no working compiler and no built kernel: ``auto`` plans on
    XLA's lookup after one warning, ``native`` raises the build's error."""
    script = (
        "import warnings; warnings.simplefilter('always')\n"
        "from dualguard import mppi, native\n"
        "from dualguard.dynamics import KinematicBicycle\n"
        "from tests.test_native_filter import _guard\n"
        "cfg = mppi.MPPIConfig(model=KinematicBicycle(), filter_samples=True)\n"
        "print('auto', mppi.native_lookups(cfg, _guard()), mppi.native_lookups(cfg, _guard()))\n"
        "try:\n"
        "    mppi.native_lookups(cfg.with_(lookup_kernel='native'), _guard())\n"
        "except native.NativeBuildError as err:\n"
        "    print('native', err)\n")
    env = dict(os.environ, CXX="/bin/false", DUALGUARD_NATIVE_DIR=str(tmp_path), JAX_PLATFORMS="cpu")
    run = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=env,
                         cwd=os.path.dirname(os.path.dirname(__file__)))
    assert run.returncode == 0, run.stderr
    lines = run.stdout.splitlines()
    assert lines[0] == "auto (False, False) (False, False)"
    assert lines[1].startswith("native /bin/false failed on native_filter.cc (exit 1)")
    assert run.stderr.count("with XLA's lookup instead of the compiled kernels") == 1


def test_bench_rows_say_which_lookup_ran(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("DUALGUARD_CACHE", str(tmp_path / "cache"))
    assert main(["bench", "planner", "--json", "--track", "oval", "--resolution", "0.2", "--headings", "16",
                 "--controllers", "obs_penalty,brt_penalty,dualguard", "--samples", "16", "--horizons", "4",
                 "--repeats", "2", "--inner-steps", "0", "--sample-devices", "1", "--lookup-kernels", "xla",
                 "native"]) == 0
    rows = [json.loads(line) for line in capsys.readouterr().out.splitlines() if line.startswith("{")]
    assert sorted((r["controller"], r["lookup_kernel"] or "-") for r in rows) == [
        ("brt_penalty", "native"), ("brt_penalty", "xla"), ("dualguard", "native"), ("dualguard", "xla"),
        ("obs_penalty", "-"), ("obs_penalty", "-")]


def test_the_scalar_loop_filters_as_the_xla_lookup(tmp_path):
    """The kernels built without AVX2 (the loop a CPU without it compiles) pass the
    lookup tests above, in a fresh process that builds them."""
    script = (
        "from dualguard import native\n"
        "native._vector_flags = lambda: []\n"
        "from tests.test_native_filter import test_kernel_filters_as_the_xla_lookup as check\n"
        "from tests.test_native_filter import test_value_kernel_reads_as_the_xla_lookup as check_value\n"
        "check()\n"
        "check_value()\n"
        "print(native.load().name)\n")
    env = dict(os.environ, DUALGUARD_NATIVE_DIR=str(tmp_path), JAX_PLATFORMS="cpu")
    run = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=env,
                         cwd=os.path.dirname(os.path.dirname(__file__)))
    assert run.returncode == 0, run.stderr
    assert [p.name for p in tmp_path.iterdir()] == [run.stdout.split()[-1]]
