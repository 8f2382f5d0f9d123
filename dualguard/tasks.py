"""Tasks: the cost the planner optimises and the failure set it must avoid.

A task is a pytree with three methods, all on *parts* (``x[0]``, ``x[1]``, ... as
arrays of one shape) and elementwise ``jnp`` ops, so one definition serves the
``lax.scan`` rollout on ``(K,)`` vectors and the fused GPU kernel on ``(block,)``
vectors:

* ``stage_cost(x, u)``: cost of reaching state ``x`` with control ``u``;
* ``terminal_cost(x)``: cost of the last state;
* ``failure_margin(x)``: ``> 0`` outside the failure set, ``<= 0`` inside (the
  obstacle penalty and crash checks use it).

Array leaves must be 1-D and read by ``leaf[i]`` or ``leaf[int_array]`` (inside the
kernel they are memory references, not arrays).
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np


def _static(**kw):
    return dataclasses.field(metadata=dict(static=True), **kw)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class NavigationTask:
    """Reach a goal among circular obstacles (the paper's planar navigation, Sec. IV).

    Attributes:
        goal: ``(2,)`` goal position.
        obstacle_x, obstacle_y, obstacle_r: ``(n_obs,)`` circle centres and radii.
        position_weight: weight of the squared distance to the goal per step.
        control_weight: weight of ``sum(u**2)`` per step.
        terminal_weight: weight of the squared distance to the goal at the horizon.
        car_radius: the car is a disc of this radius (0 = a point).
        arena: optional ``(x_min, y_min, x_max, y_max)`` walls; leaving them is failure too.
    """

    goal: jax.Array
    obstacle_x: jax.Array
    obstacle_y: jax.Array
    obstacle_r: jax.Array
    position_weight: float = _static(default=1.0)
    control_weight: float = _static(default=0.0)
    terminal_weight: float = _static(default=0.0)
    car_radius: float = _static(default=0.0)
    arena: tuple[float, float, float, float] | None = _static(default=None)

    @classmethod
    def create(cls, goal, obstacles, **weights) -> "NavigationTask":
        """``goal (2,)``; ``obstacles (n_obs, 3)`` rows ``(x, y, r)``; validates shapes and values."""
        goal = np.asarray(goal, np.float64)
        obstacles = np.asarray(obstacles, np.float64)
        if goal.shape != (2,) or not np.all(np.isfinite(goal)):
            raise ValueError(f"goal must be 2 finite numbers, got {goal.tolist()}")
        if obstacles.size == 0:
            raise ValueError("NavigationTask needs at least one obstacle")
        if obstacles.ndim != 2 or obstacles.shape[1] != 3:
            raise ValueError(f"obstacles must have shape (n_obs, 3), rows (x, y, r); got {obstacles.shape}")
        if not np.all(np.isfinite(obstacles)) or np.any(obstacles[:, 2] <= 0):
            raise ValueError("obstacles must be finite (x, y, r) rows with r > 0")
        arena = weights.pop("arena", None)
        if arena is not None:
            arena = tuple(float(v) for v in arena)
            if len(arena) != 4 or not all(map(math.isfinite, arena)) or arena[0] >= arena[2] or arena[1] >= arena[3]:
                raise ValueError(f"arena must be (x_min, y_min, x_max, y_max) with min < max, got {arena}")
            weights["arena"] = arena
        for k, v in weights.items():
            if k == "arena":
                continue
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{k} must be finite and >= 0, got {v!r}")
        f32 = lambda a: jnp.asarray(a, jnp.float32)
        return cls(f32(goal), f32(obstacles[:, 0]), f32(obstacles[:, 1]), f32(obstacles[:, 2]), **weights)

    @property
    def num_obstacles(self) -> int:
        return self.obstacle_x.shape[0]

    def failure_margin(self, x):
        margin = None
        for i in range(self.num_obstacles):
            d = jnp.sqrt((x[0] - self.obstacle_x[i]) ** 2 + (x[1] - self.obstacle_y[i]) ** 2)
            m = d - self.obstacle_r[i] - self.car_radius
            margin = m if margin is None else jnp.minimum(margin, m)
        if self.arena is not None:
            x_min, y_min, x_max, y_max = self.arena
            walls = jnp.minimum(jnp.minimum(x[0] - x_min, x_max - x[0]), jnp.minimum(x[1] - y_min, y_max - x[1]))
            margin = jnp.minimum(margin, walls - self.car_radius)
        return margin

    def goal_distance_sq(self, x):
        return (x[0] - self.goal[0]) ** 2 + (x[1] - self.goal[1]) ** 2

    def stage_cost(self, x, u):
        cost = self.position_weight * self.goal_distance_sq(x)
        if self.control_weight:
            cost = cost + self.control_weight * sum(ui * ui for ui in u)
        return cost

    def terminal_cost(self, x):
        return self.terminal_weight * self.goal_distance_sq(x)

    def obstacles(self) -> np.ndarray:
        """``(n_obs, 3)`` rows ``(x, y, r)``."""
        return np.stack([np.asarray(self.obstacle_x), np.asarray(self.obstacle_y), np.asarray(self.obstacle_r)], -1)
