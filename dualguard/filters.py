"""Safety filters on a value function: the least-restrictive filter and Shield's repair.

Both act on a single state ``x (nx,)`` and control ``u (nu,)``; the per-sample filter
inside the rollouts is the same rule on parts (:func:`dualguard.mppi.sampled_control`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from dualguard.grid import ValueGrid


def least_restrictive(model, guard: ValueGrid, x, u_nominal, threshold: float):
    """Eq. (10): ``u_nominal`` where ``V(x) > threshold``, else ``u*_safe(x)``.

    Outside the grid (unsafe: the outside value, a zero gradient) every control is
    ``u*_safe``, and the model's tie rule picks the top of each range; the grids of this
    project reach past the failure set, so a car gets there only after it has failed.

    Args:
        x: ``(nx,)``; u_nominal: ``(nu,)``.

    Returns:
        ``(u (nu,), active ())``.
    """
    v, grad = guard.value_and_grad(x)
    active = v <= threshold
    return jnp.where(active, model.optimal_safe_control(x, grad), u_nominal), active


_REPAIR_UNROLL = 16  # steps unrolled per loop iteration


def shield_repair(model, guard: ValueGrid, x, u, dt: float, gamma: float, steps: int, rate: float):
    """Shield-MPPI repair (Yin et al., RA-L 2023): gradient steps on the discrete CBF condition.

    While ``V(step(x, u)) < (1 - gamma) V(x)``, move ``u`` along
    ``d/du V(step(x, u))`` (direction normalised per control range, step ``rate`` of the
    range) and clip to the bounds.

    Returns:
        ``(u (nu,), repaired ())``.
    """
    lo, hi = (jnp.asarray(b) for b in model.control_bounds())
    span = hi - lo
    target = (1.0 - gamma) * guard.value(x)

    def one(u, _):
        x1, pullback = jax.vjp(lambda uu: model.step(x, uu, None, dt), u)
        v1, g1 = guard.value_and_grad(x1)
        (du,) = pullback(g1)
        direction = du * span
        direction = direction / (jnp.linalg.norm(direction) + 1e-9)
        new = jnp.clip(u + rate * span * direction, lo, hi)
        return jnp.where(v1 < target, new, u), None

    # Unrolled: as a rolled loop these few scalar steps made Shield-MPPI's plan 13-25 %
    # slower on a GPU (docs/benchmarks.md, "Calls chained as a controller makes them").
    repaired, _ = jax.lax.scan(one, u, None, length=steps, unroll=max(1, min(steps, _REPAIR_UNROLL)))
    return repaired, jnp.any(repaired != u)


def _band(guard: ValueGrid, band: float):
    """Gradients ``(n, ndim)`` of the ``n`` grid nodes with ``0 < V < band``, and their mask ``(*shape)``."""
    table = guard.field.node_values()
    values, grads = table[..., 0], table[..., 1:]
    near = (values > 0) & (values < band)
    return grads[near], near


def max_value_rate(guard: ValueGrid, model, band: float = 0.3) -> float:
    """Largest ``|dV/dt|`` any control and disturbance can cause near the zero level.

    The bound is ``sum_i |dV/dx_i| * max |f_i|`` over the grid nodes with ``0 < V < band``.
    """
    grads, near = _band(guard, band)
    if not len(grads):
        return 0.0
    partials = np.asarray(model.max_partials(jnp.asarray(guard.spec.nodes()[near], jnp.float32)))
    return float(np.max(np.sum(np.abs(grads) * partials, -1)))


def grid_error(guard: ValueGrid, band: float = 0.3) -> float:
    """The most ``V`` changes across half a grid cell near the zero level: ``max sum_i h_i/2 |dV/dx_i|``.

    A grid solution and its interpolated gradient are only right to about this much, so
    ``u*_safe`` read from them can let ``V`` slide down by up to this amount while the
    filter acts (measured: about 0.5 to 0.75 of it on 0.1 m and 0.05 m grids).
    """
    grads, _ = _band(guard, band)
    if not len(grads):
        return 0.0
    return float(np.max(0.5 * np.sum(np.abs(grads) * np.asarray(guard.spec.spacing), -1)))


def recommended_threshold(guard: ValueGrid, model, dt: float, band: float = 0.3) -> float:
    """The filter threshold that keeps a filtered run out of ``V < 0``: one step plus the grid error.

    Between filter checks the nominal control runs for ``dt``; in that time ``V`` falls
    by at most ``dt * max |dV/dt|`` (:func:`max_value_rate`). Once the filter acts,
    ``u*_safe`` keeps ``dV/dt >= 0`` only up to the numerical error of the grid solution
    (:func:`grid_error`), which comes on top. ``tests/test_safety_property.py`` checks the
    sum against adversarial disturbances.
    """
    return dt * max_value_rate(guard, model, band) + grid_error(guard, band)
