"""The pure, jitted functions of the live loop and the settings that key them.

``plan_step`` (one planner call plus the chosen plan rolled out, compiled per
:class:`PlannerSettings`) and ``env_step`` / ``env_reset`` (one control period of the
MJX car, compiled once) are functions over pytrees; the loop thread only calls them.
Their outputs carry exactly what the viewer draws (:class:`PlanFrame`, :class:`CarFrame`).
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax

from dualguard import controllers, mppi, placement
from dualguard.racing import RacingTask
from sim import env as env_lib


def committed(tree):
    """``tree`` placed on the default device.

    jit caches a compiled function per argument placement: a freshly built array
    (uncommitted) and a jit output (committed) would compile the same step twice, so
    every argument the loop passes is committed, the warm-up's as well.
    """
    return jax.device_put(tree, jax.devices()[0])


@dataclasses.dataclass(frozen=True)
class PlannerSettings:
    """Everything the GUI can change that needs a new compiled planner.

    Attributes:
        controller: controller name (see :mod:`dualguard.controllers`).
        samples: ``K``.
        horizon: ``H`` (steps of the config's ``dt``).
        temperature: ``lambda``.
        k_c: weight of the centre-line distance in the cost.
        v_max: target speed of the cost (m/s).
        penalty: cost per violating step of the ``obs`` / ``brt`` penalty controllers.
        shield_weight: weight of Shield-MPPI's CBF cost.
        threshold: the filters act where ``V <= threshold``.
    """

    controller: str = "dualguard"
    samples: int = 1000
    horizon: int = 100
    temperature: float = 0.5
    k_c: float = 0.5
    v_max: float = 1.4
    penalty: float = 500.0
    shield_weight: float = 500.0
    threshold: float = 0.06

    def __post_init__(self):
        if self.controller not in controllers.CONTROLLERS:
            raise ValueError(f"unknown controller {self.controller!r}; valid: {', '.join(controllers.CONTROLLER_NAMES)}")
        for name in ("samples", "horizon"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"{name} must be a positive integer, got {v!r}")
        for name in ("temperature", "v_max", "penalty", "shield_weight"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be positive and finite, got {v!r}")
        if not (math.isfinite(self.k_c) and self.k_c >= 0):
            raise ValueError(f"k_c must be >= 0, got {self.k_c!r}")
        if not math.isfinite(self.threshold):
            raise ValueError(f"threshold must be finite, got {self.threshold!r}")

    def config(self, base: mppi.MPPIConfig) -> mppi.MPPIConfig:
        """``base`` with these settings and the controller's switches (recording every
        sample: the viewer draws them)."""
        return controllers.controller_config(self.controller, base.with_(
            samples=self.samples, horizon=self.horizon, temperature=float(self.temperature),
            penalty=float(self.penalty), shield_weight=float(self.shield_weight),
            filter_threshold=float(self.threshold), record=True))

    def task(self, task: RacingTask) -> RacingTask:
        return dataclasses.replace(task, k_c=float(self.k_c), v_max=float(self.v_max))

    def describe(self) -> str:
        return (f"{controllers.LABELS[self.controller]}, K={self.samples}, H={self.horizon}, "
                f"lambda={self.temperature:g}")


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class PlanFrame:
    """What the viewer draws of one planning step.

    Attributes:
        rollouts: ``(K, H + 1, 3)`` sampled states.
        costs: ``(K,)``.
        filter_mask: ``(K, H)`` steps where the sample filter replaced the control.
        nominal: ``(H + 1, 3)`` the chosen plan rolled through the model.
        value: ``()`` ``V`` at the observed state.
        output_filtered: ``()`` the output filter (or Shield repair) changed ``u``.
    """

    rollouts: jax.Array
    costs: jax.Array
    filter_mask: jax.Array
    nominal: jax.Array
    value: jax.Array
    output_filtered: jax.Array


@functools.partial(jax.jit, static_argnums=0, compiler_options=placement.PER_CALL_COMPILER_OPTIONS)
def plan_step(config: mppi.MPPIConfig, planner: mppi.PlannerState, obs, guard, task):
    """One planner call from observation ``obs (4,)``: ``(planner, u (2,), PlanFrame)``."""
    x = obs[:3]
    planner, u, info = mppi.plan(config, planner, x, guard, task)
    nominal = mppi.nominal_trajectory(config, x, info.nominal, guard)
    return planner, u, PlanFrame(info.rollouts, info.costs, info.filter_mask, nominal, info.value,
                                 info.output_filtered)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class CarFrame:
    """The small part of an ``EnvState`` the viewer reads every step.

    Attributes:
        state: ``(4,)`` true ``(x, y, theta, v)``.
        qpos: ``(nq,)`` MJX joint positions (pose, steering, wheel spin).
        step, done, reason: ``()`` episode progress (``reason`` indexes ``sim.events.REASONS``).
        laps, lap_times, last_crossing: lap progress.
        event_xy, event_time: where and when the episode ended badly (NaN otherwise).
    """

    state: jax.Array
    qpos: jax.Array
    step: jax.Array
    done: jax.Array
    reason: jax.Array
    laps: jax.Array
    lap_times: jax.Array
    last_crossing: jax.Array
    event_xy: jax.Array
    event_time: jax.Array


def car_frame(env: env_lib.Env, state: env_lib.EnvState) -> CarFrame:
    return CarFrame(env_lib.true_state(env, state), state.plant.data.qpos, state.step, state.done, state.reason,
                    state.laps.laps, state.laps.lap_times, state.laps.last_crossing, state.event_xy,
                    state.event_time)


@jax.jit
def env_step(env: env_lib.Env, state: env_lib.EnvState, u, key):
    """One control period of the MJX car: ``(state, obs (4,), CarFrame)``."""
    nxt = env_lib.step(env, state, u)
    return nxt, env_lib.observe(env, nxt, key), car_frame(env, nxt)


@jax.jit
def env_reset(env: env_lib.Env, key):
    """A fresh episode: ``(state, obs (4,), CarFrame)``."""
    k_reset, k_obs = jax.random.split(key)
    state = env_lib.reset(env, k_reset)
    return state, env_lib.observe(env, state, k_obs), car_frame(env, state)
