"""Property: a filtered rollout never enters V < 0, whatever the nominal controls and the
admissible disturbance.

Threshold (:func:`dualguard.filters.recommended_threshold`): between two filter checks
the nominal control acts for one step ``dt``, during which ``V`` can fall by at most
``dt * max |dV/dt|`` near the zero level (0.06 here). Once the filter acts, ``u*_safe``
keeps ``dV/dt >= 0`` only up to the numerical error of the grid solution, so the most
``V`` changes across half a grid cell comes on top (0.11 on this 0.1 m grid). The one-step
term alone is not enough: adversarial runs then slide to ``V`` of about -0.07, which
:func:`test_one_step_bound_alone_is_not_enough` keeps visible. The checks use adversarial
disturbances (the worst case from the value gradient) as well as random ones.
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import assume, given
from hypothesis import strategies as st

from dualguard import filters
from dualguard.dynamics import KinematicBicycle
from dualguard.grid import GridSpec, ValueGrid
from dualguard.reach import SolverConfig, solve_brt
from dualguard.tasks import NavigationTask

DT = 0.02
STEPS = 200


@pytest.fixture(scope="module")
def world():
    model = KinematicBicycle(disturbance_max=(0.1, 0.1))
    spec = GridSpec.from_bounds((-2.2, -2.2, -math.pi), (2.2, 2.2, math.pi), (45, 45, 36), (False, False, True))
    task = NavigationTask.create((0.0, 0.0), [(0.3, -0.2, 0.45)], arena=(-2.0, -2.0, 2.0, 2.0))
    nodes = spec.nodes()
    failure = np.asarray(task.failure_margin(tuple(jnp.asarray(nodes[..., i], jnp.float32) for i in range(3))))
    values, report = solve_brt(model, spec, failure, SolverConfig(max_horizon=10.0), progress=False)
    assert report.converged
    guard = ValueGrid.from_values(spec, values)
    threshold = filters.recommended_threshold(guard, model, DT)
    lo, hi = (jnp.asarray(b) for b in model.control_bounds())
    dmax = jnp.asarray(model.disturbance_max)

    def min_value(x0, nominal, noise, adversarial, threshold=threshold):
        def step(x, inputs):
            u_nom, d_rand = inputs
            u, _ = filters.least_restrictive(model, guard, x, u_nom, threshold)
            _, grad = guard.value_and_grad(x)
            d = jnp.where(adversarial, model.worst_disturbance(x, grad), d_rand * dmax)
            nxt = model.step(x, u, d, DT)
            return nxt, guard.value(nxt)

        _, vs = jax.lax.scan(step, x0, (lo + (hi - lo) * nominal, noise))
        return jnp.min(vs)

    return guard, threshold, model, jax.jit(min_value), jax.jit(jax.vmap(min_value, (0, 0, 0, None, None)))


@given(
    start=st.tuples(st.floats(-1.8, 1.8), st.floats(-1.8, 1.8), st.floats(-math.pi, math.pi)),
    seed=st.integers(0, 2**31 - 1),
    adversarial=st.booleans(),
    bang_bang=st.booleans(),
)
def test_filtered_rollout_never_enters_the_brt(world, start, seed, adversarial, bang_bang):
    guard, threshold, _, min_value, _ = world
    x0 = jnp.asarray(start, jnp.float32)
    assume(float(guard.value(x0)) > threshold)
    rng = np.random.default_rng(seed)
    nominal = rng.uniform(0, 1, (STEPS, 2))
    if bang_bang:  # the nastiest nominal: full speed, full lock, switching rarely
        nominal = np.repeat(rng.integers(0, 2, (STEPS // 25, 2)), 25, axis=0).astype(float)
    noise = rng.uniform(-1, 1, (STEPS, 2))
    assert float(min_value(x0, jnp.asarray(nominal, jnp.float32), jnp.asarray(noise, jnp.float32),
                           jnp.asarray(adversarial))) >= 0.0


def test_threshold_is_meaningful(world):
    """The threshold must be well below the largest value, or the property is vacuous."""
    guard, threshold, *_ = world
    assert 0.02 < threshold < 0.5 * float(guard.values().max())


def _batch(n, seed):
    """``n`` random starts above a threshold of 0 with random and bang-bang nominal controls."""
    rng = np.random.default_rng(seed)
    starts = np.stack([rng.uniform(-1.8, 1.8, n), rng.uniform(-1.8, 1.8, n), rng.uniform(-math.pi, math.pi, n)], -1)
    nominal = rng.uniform(0, 1, (n, STEPS, 2))
    half = n // 2
    nominal[half:] = np.repeat(rng.integers(0, 2, (n - half, STEPS // 25, 2)), 25, axis=1)
    noise = rng.uniform(-1, 1, (n, STEPS, 2))
    return tuple(jnp.asarray(a, jnp.float32) for a in (starts, nominal, noise))


def test_many_adversarial_rollouts_stay_out(world):
    """2000 adversarial rollouts from every start above the recommended threshold."""
    guard, threshold, _, _, batch_min = world
    starts, nominal, noise = _batch(2000, seed=7)
    above = np.asarray(jax.vmap(guard.value)(starts)) > threshold
    assert above.sum() > 1000
    lowest = np.asarray(batch_min(starts, nominal, noise, True, threshold))[above]
    assert lowest.min() >= 0.0


def test_one_step_bound_alone_is_not_enough(world):
    """Without the grid-error term the same check fails: the term is needed, not padding."""
    guard, _, model, _, batch_min = world
    one_step = DT * filters.max_value_rate(guard, model)
    starts, nominal, noise = _batch(2000, seed=7)
    above = np.asarray(jax.vmap(guard.value)(starts)) > one_step
    lowest = np.asarray(batch_min(starts, nominal, noise, True, one_step))[above]
    assert lowest.min() < 0.0
