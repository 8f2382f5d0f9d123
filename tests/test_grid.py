"""Grid interpolation against scipy, outside/NaN handling, and the kernel-reference path."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.interpolate import RegularGridInterpolator

from dualguard.grid import GridField, GridSpec, ValueGrid


@pytest.fixture(scope="module")
def grid():
    spec = GridSpec.from_bounds((-2.0, -1.0, -np.pi), (2.0, 1.5, np.pi), (23, 17, 20), (False, False, True))
    rng = np.random.default_rng(0)
    values = rng.normal(size=spec.shape)
    return spec, values, ValueGrid.from_values(spec, values)


def _scipy_reference(spec, channel_values, points):
    """RegularGridInterpolator with the periodic axis closed by repeating its first node."""
    axes = [spec.coordinates(a) for a in range(3)]
    axes[2] = np.append(axes[2], axes[2][0] + 2 * np.pi)
    closed = np.concatenate([channel_values, channel_values[:, :, :1]], axis=2)
    wrapped = points.copy()
    wrapped[:, 2] = (points[:, 2] - spec.lo[2]) % (2 * np.pi) + spec.lo[2]
    return RegularGridInterpolator(axes, closed)(wrapped)


def test_value_and_gradient_match_scipy(grid):
    spec, values, vg = grid
    rng = np.random.default_rng(1)
    pts = np.stack([rng.uniform(-2, 2, 500), rng.uniform(-1, 1.5, 500), rng.uniform(-9, 9, 500)], -1)
    v, g = vg.value_and_grad(jnp.asarray(pts, jnp.float32))
    table = vg.field.node_values()
    np.testing.assert_allclose(np.asarray(v), _scipy_reference(spec, values, pts), atol=2e-5)
    for a in range(3):
        np.testing.assert_allclose(np.asarray(g[:, a]), _scipy_reference(spec, table[..., 1 + a], pts), atol=2e-4)


def test_single_query_equals_batched(grid):
    """One query point takes a dynamic slice instead of the batch's gather: the same
    values, at the grid's edges, across the periodic seam, outside and at NaN."""
    spec, values, vg = grid
    rng = np.random.default_rng(2)
    pts = np.stack([rng.uniform(-2.5, 2.5, 40), rng.uniform(-1.5, 2.0, 40), rng.uniform(-9, 9, 40)], -1)
    pts = np.concatenate([pts, [[-2.0, -1.0, -np.pi], [2.0, 1.5, np.pi], [0.3, 0.2, np.nan]]]).astype(np.float32)
    v, g = vg.value_and_grad(jnp.asarray(pts))
    single = jax.jit(vg.value_and_grad)
    for i, p in enumerate(pts):
        v1, g1 = single(jnp.asarray(p))
        assert v1.shape == () and g1.shape == (3,)
        np.testing.assert_allclose(np.asarray(v1), np.asarray(v[i]), rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(np.asarray(g1), np.asarray(g[i]), rtol=1e-6, atol=1e-6)


def test_node_gradient_is_central_difference(grid):
    spec, values, vg = grid
    g = vg.field.node_values()[..., 1:]
    i, j, k = 5, 7, 0  # k = 0 wraps around the periodic axis
    assert g[i, j, k, 0] == pytest.approx((values[i + 1, j, k] - values[i - 1, j, k]) / (2 * spec.spacing[0]), rel=1e-5)
    assert g[i, j, k, 2] == pytest.approx((values[i, j, 1] - values[i, j, -1]) / (2 * spec.spacing[2]), rel=1e-5)


def test_node_gradient_at_every_node_against_a_loop(grid):
    """Every node, ends included, against differences written out one node at a time:
    central inside, one-sided at the ends of ordinary axes, wrapped on the periodic one."""
    spec, values, vg = grid
    g = vg.field.node_values()[..., 1:]
    values = np.asarray(values, np.float64)
    expected = np.zeros(values.shape + (3,))
    for node in np.ndindex(values.shape):
        for a in range(3):
            n, h = spec.shape[a], spec.spacing[a]
            step = lambda d: node[:a] + (node[a] + d,) + node[a + 1:]
            wrap = lambda d: node[:a] + ((node[a] + d) % n,) + node[a + 1:]
            if spec.periodic[a]:
                expected[node + (a,)] = (values[wrap(1)] - values[wrap(-1)]) / (2 * h)
            elif node[a] == 0:
                expected[node + (a,)] = (values[step(1)] - values[node]) / h
            elif node[a] == n - 1:
                expected[node + (a,)] = (values[node] - values[step(-1)]) / h
            else:
                expected[node + (a,)] = (values[step(1)] - values[step(-1)]) / (2 * h)
    np.testing.assert_allclose(g, expected, rtol=1e-5, atol=1e-5)


def test_outside_and_nan_are_unsafe_and_finite(grid):
    spec, values, vg = grid
    pts = jnp.array([[5.0, 0.0, 0.0], [0.0, -3.0, 0.0], [np.nan, 0.0, 0.0], [0.0, 0.0, np.nan], [0.0, 0.0, np.inf]])
    v, g = vg.value_and_grad(pts)
    assert np.all(np.isfinite(np.asarray(v))) and np.all(np.isfinite(np.asarray(g)))
    assert np.all(np.asarray(v) == pytest.approx(min(values.min(), 0) - 1.0))
    assert np.all(np.asarray(g) == 0)


@pytest.mark.parametrize("channels", [None, (1, 2), (0, 2), (2,), (1, 2, 3)])
def test_reference_table_path_equals_array_path(grid, channels):
    """Inside a Pallas kernel the table is a memory reference: a power-of-two run of
    contiguous channels is read as one row per corner, any other selection as scalar
    loads; both interpolate as the array path does."""
    from jax.experimental import pallas as pl

    spec, _, vg = grid
    rng = np.random.default_rng(2)
    pts = jnp.asarray(np.stack([rng.uniform(-2.5, 2.5, 64), rng.uniform(-1.5, 2, 64), rng.uniform(-4, 4, 64)]),
                      jnp.float32)
    n = 4 if channels is None else len(channels)

    def kernel(table_ref, pts_ref, out_ref):
        field = GridField(table_ref, vg.field.spec, vg.field.channels, vg.field.outside)
        out = field.lookup_parts([pts_ref[a, :] for a in range(3)], channels)
        for c in range(n):
            out_ref[c, :] = out[c]

    got = pl.pallas_call(kernel, out_shape=jax.ShapeDtypeStruct((n, 64), jnp.float32), interpret=True)(
        vg.field.table, pts)
    want = jnp.stack(vg.field.lookup_parts([pts[a] for a in range(3)], channels))
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-6, atol=1e-6)
    assert np.any(np.asarray(got) != np.asarray(got)[:, :1]), "the queries spread over cells and the outside"


def test_two_dimensional_field_with_channels():
    spec = GridSpec.from_bounds((0.0, 0.0), (1.0, 2.0), (11, 21))
    xs, ys = np.meshgrid(spec.coordinates(0), spec.coordinates(1), indexing="ij")
    field = GridField.from_channels(spec, np.stack([xs + 2 * ys, xs * ys], -1), outside=(-1.0, 0.0))
    out = field.lookup(jnp.array([[0.25, 0.5], [2.0, 0.5]]))
    assert float(out[0, 0]) == pytest.approx(1.25, abs=1e-6)
    assert list(np.asarray(out[1])) == [-1.0, 0.0]


@pytest.mark.parametrize(
    "build, message",
    [
        (lambda s: ValueGrid.from_values(s, np.zeros((3, 3, 3))), "shape"),
        (lambda s: ValueGrid.from_values(s, np.full(s.shape, np.nan)), "NaN"),
        (lambda s: ValueGrid.from_values(s, np.full(s.shape, 1e39)), "exceed float32's range"),
        (lambda s: ValueGrid.from_values(s, np.zeros(s.shape), outside_value=0.5), "negative"),
        (lambda s: GridSpec((0.0,), (0.0,), (4,), (False,)), "spacing"),
        (lambda s: GridSpec((0.0, 0.0), (1.0,), (4, 4), (False, False)), "disagree"),
        (lambda s: GridSpec((0.0, 0.0), (1.0, 1.0), (10.7, 5), (False, False)), "shape must be integers"),
        (lambda s: GridSpec((0.0,), (1.0,), (5,), ("no",)), "periodic must be booleans"),
    ],
)
def test_bad_grids(build, message):
    spec = GridSpec.from_bounds((0, 0, -np.pi), (1, 1, np.pi), (4, 4, 8), (False, False, True))
    with pytest.raises(ValueError, match=message):
        build(spec)


def test_query_dimension_mismatch(grid):
    _, _, vg = grid
    with pytest.raises(ValueError, match="last axis 2"):
        vg.value_and_grad(jnp.zeros((5, 2)))
    for wrong in (jnp.zeros(2), jnp.zeros((5, 4))):
        with pytest.raises(ValueError, match=f"last axis {wrong.shape[-1]}, grid has 3 dims"):
            vg.value(wrong)


def test_a_query_on_the_last_node_is_inside():
    """``(x - lo) / spacing`` rounds a hair past ``n - 1`` in float32 on many grids; the
    end nodes are inside ([lo, hi] inclusive), not the unsafe outside value."""
    spec = GridSpec.from_bounds((-4.56, -4.56, -np.pi), (9.38, 9.38, np.pi), (220, 220, 8), (False, False, True))
    vg = ValueGrid.from_values(spec, np.ones(spec.shape))
    hi, lo = spec.hi[0], spec.lo[0]
    corners = jnp.array([[hi, lo, 0.0], [lo, hi, 0.0], [hi, hi, 1.0], [lo, lo, -1.0]])
    np.testing.assert_array_equal(np.asarray(vg.value(corners)), 1.0)
    assert float(vg.value(jnp.array([hi + 1e-3, lo, 0.0]))) < 0  # a millimetre past it is outside
