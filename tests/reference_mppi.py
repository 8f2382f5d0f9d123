"""A plain NumPy loop of Algorithm 1, written independently of the JAX planner.

Used by the tests only: loops over samples and steps in float64, its own trilinear
interpolation (periodic in theta by index wrap-around), its own closed-form safe
control and its own Shield repair with the analytic Jacobian of the Euler step.
"""

from __future__ import annotations

import math

import numpy as np


def interp(spec, table, x):
    """Trilinear value and node-gradient interpolation; ``table (nx, ny, nt, 4)``."""
    i0, frac = [], []
    for a in range(3):
        p = (x[a] - spec.lo[a]) / spec.spacing[a]
        n = spec.shape[a]
        if spec.periodic[a]:
            p = p % n
            i = min(int(math.floor(p)), n - 1)
        else:
            if not (0.0 <= p <= n - 1) or not math.isfinite(p):
                return None
            i = min(int(math.floor(p)), n - 2)
        i0.append(i)
        frac.append(p - i)
    out = np.zeros(4)
    for bx in (0, 1):
        for by in (0, 1):
            for bt in (0, 1):
                w = ((frac[0] if bx else 1 - frac[0]) * (frac[1] if by else 1 - frac[1])
                     * (frac[2] if bt else 1 - frac[2]))
                it = (i0[2] + bt) % spec.shape[2]
                out += w * table[i0[0] + bx, i0[1] + by, it]
    return out


def lookup(spec, table, outside, x):
    r = interp(spec, table, x)
    if r is None:
        return outside, np.zeros(3)
    return r[0], r[1:]


def bicycle_f(x, u, L):
    return np.array([u[0] * math.cos(x[2]), u[0] * math.sin(x[2]), u[0] * math.tan(u[1]) / L])


def bicycle_step(x, u, dt, L):
    n = x + dt * bicycle_f(x, u, L)
    n[2] = (n[2] + math.pi) % (2 * math.pi) - math.pi
    return n


def bicycle_safe(x, g, model):
    lo, hi = model.steer_range
    delta = hi if g[2] >= 0 else lo
    bracket = g[0] * math.cos(x[2]) + g[1] * math.sin(x[2]) + g[2] * math.tan(delta) / model.wheelbase
    v = model.speed_range[1] if bracket >= 0 else model.speed_range[0]
    return np.array([v, delta])


def task_terms(task, x):
    """(stage state cost without control part, failure margin) of a NavigationTask."""
    gx, gy = np.asarray(task.goal, np.float64)
    cost = task.position_weight * ((x[0] - gx) ** 2 + (x[1] - gy) ** 2)
    obs = task.obstacles()
    margin = min(math.hypot(x[0] - o[0], x[1] - o[1]) - o[2] - task.car_radius for o in obs)
    if task.arena is not None:
        x0, y0, x1, y1 = task.arena
        margin = min(margin, min(x[0] - x0, x1 - x[0], x[1] - y0, y1 - x[1]) - task.car_radius)
    return cost, margin


def plan(config, nominal, x0, noise, guard, task):
    """Algorithm 1 for the kinematic bicycle and a NavigationTask; returns a dict of results."""
    model = config.model
    spec = guard.spec
    table = guard.field.node_values().astype(np.float64)
    outside = guard.field.outside[0]
    lo, hi = (np.asarray(b, np.float64) for b in model.control_bounds())
    k_samples, horizon, nu = noise.shape
    states = np.zeros((k_samples, horizon + 1, 3))
    controls = np.zeros((k_samples, horizon, nu))
    filtered = np.zeros((k_samples, horizon), bool)
    costs = np.zeros(k_samples)
    for k in range(k_samples):
        x = np.asarray(x0, np.float64).copy()
        states[k, 0] = x
        v_prev = lookup(spec, table, outside, x)[0]
        for t in range(horizon):
            u = np.clip(nominal[t] + noise[k, t], lo, hi)
            if config.filter_samples:
                v, g = lookup(spec, table, outside, x)
                if v <= config.filter_threshold:
                    u = bicycle_safe(x, g, model)
                    filtered[k, t] = True
            x = bicycle_step(x, u, config.dt, model.wheelbase)
            cost, margin = task_terms(task, x)
            cost += task.control_weight * float(np.sum(u ** 2))
            if config.cost_source == "obs" and margin <= 0:
                cost += config.penalty
            v_next = lookup(spec, table, outside, x)[0]
            if config.cost_source == "brt" and v_next <= 0:
                cost += config.penalty
            if config.cost_source == "shield":
                cost += config.shield_weight * max(0.0, (1 - config.shield_gamma) * v_prev - v_next)
            v_prev = v_next
            costs[k] += cost
            states[k, t + 1] = x
            controls[k, t] = u
        costs[k] += task.terminal_weight * ((x[0] - float(task.goal[0])) ** 2 + (x[1] - float(task.goal[1])) ** 2)
    beta = costs.min()
    w = np.exp(-(costs - beta) / config.temperature)
    w /= w.sum()
    new_nominal = np.clip(np.einsum("k,khu->hu", w, controls), lo, hi)
    u = new_nominal[0].copy()
    changed = False
    if config.cost_source == "shield" and config.repair_steps:
        u, changed = shield_repair(config, guard, x0, u)
    if config.filter_output:
        v, g = lookup(spec, table, outside, np.asarray(x0, np.float64))
        if v <= config.filter_threshold:
            u = bicycle_safe(np.asarray(x0, np.float64), g, model)
            changed = True
    return dict(states=states, controls=controls, filtered=filtered, costs=costs, weights=w,
                nominal=new_nominal, u=u, changed=changed)


def shield_repair(config, guard, x0, u):
    """Shield-MPPI's repair of ``u`` at ``x0``: ``(u, changed)``, with the analytic
    Jacobian of the bicycle's Euler step."""
    model = config.model
    spec = guard.spec
    table = guard.field.node_values().astype(np.float64)
    outside = guard.field.outside[0]
    lo, hi = (np.asarray(b, np.float64) for b in model.control_bounds())
    x0 = np.asarray(x0, np.float64)
    u = np.asarray(u, np.float64).copy()
    span = hi - lo
    target = (1 - config.shield_gamma) * lookup(spec, table, outside, x0)[0]
    changed = False
    for _ in range(config.repair_steps):
        x1 = bicycle_step(x0, u, config.dt, model.wheelbase)
        v1, g1 = lookup(spec, table, outside, x1)
        th = x0[2]
        jac = config.dt * np.array([[math.cos(th), 0.0], [math.sin(th), 0.0],
                                    [math.tan(u[1]) / model.wheelbase,
                                     u[0] / (model.wheelbase * math.cos(u[1]) ** 2)]])
        direction = (g1 @ jac) * span
        direction /= np.linalg.norm(direction) + 1e-9
        if v1 < target:
            new = np.clip(u + config.repair_rate * span * direction, lo, hi)
            changed |= bool(np.any(new != u))
            u = new
    return u, changed
